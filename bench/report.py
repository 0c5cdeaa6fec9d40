"""Reads the raw outputs of bench/run and prints its table; writes the
scaling plot (hand-written SVG). Usage: report.py OUT_DIR WORK_DIR --svg PATH"""
import argparse
import json
import math
import os
import re


def jload(path):
    with open(path) as f:
        return json.loads(f.read().strip().splitlines()[-1])


def engine_us(path):
    m = re.search(r"median ([0-9.]+) us", open(path).read())
    return float(m.group(1))


def stage_sums(path):
    """{stage: (sum_s, count)} of portloc_locate_stage_seconds in a /metrics text."""
    out = {}
    for line in open(path):
        m = re.match(r'portloc_locate_stage_seconds_(sum|count)\{stage="(\w+)"\} ([0-9.e+-]+)', line)
        if m:
            s, c = out.get(m.group(2), (0.0, 0.0))
            if m.group(1) == "sum":
                s = float(m.group(3))
            else:
                c = float(m.group(3))
            out[m.group(2)] = (s, c)
    return out


def stage_means_ms(before, after):
    """Mean ms per stage between two /metrics snapshots."""
    a, b = stage_sums(before), stage_sums(after)
    res = {}
    for k, (s1, c1) in b.items():
        s0, c0 = a.get(k, (0.0, 0.0))
        if c1 > c0:
            res[k] = (s1 - s0) / (c1 - c0) * 1000
    return res


def samples(path):
    body = json.load(open(path))
    return sum(len(l["angle_deg"]) for l in body["scan"]["layers"])


def fit_loglog(xs, ys):
    lx = [math.log(x) for x in xs]
    ly = [math.log(y) for y in ys]
    n = len(lx)
    mx, my = sum(lx) / n, sum(ly) / n
    b = sum((a - mx) * (c - my) for a, c in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)
    return b, math.exp(my - b * mx)


def svg(points, fits, path):
    """points: {name: [(samples, us)]}, fits: {name: (exponent, coef)}"""
    W, H, L, R, T, B = 640, 420, 70, 20, 40, 55
    allx = [x for p in points.values() for x, _ in p]
    ally = [y for p in points.values() for _, y in p]
    x0, x1 = math.log10(min(allx) / 1.3), math.log10(max(allx) * 1.3)
    y0, y1 = math.log10(min(ally) / 1.5), math.log10(max(ally) * 1.5)
    px = lambda x: L + (math.log10(x) - x0) / (x1 - x0) * (W - L - R)
    py = lambda y: H - B - (math.log10(y) - y0) / (y1 - y0) * (H - T - B)
    colors = {"engine (fit)": "#1f77b4", "serde floor": "#d62728"}
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">',
           f'<rect width="{W}" height="{H}" fill="white"/>',
           f'<text x="{W/2}" y="22" text-anchor="middle" font-size="14">portloc: cost against samples (log-log), scaled paper captures</text>']
    # grid: decades and 2, 5
    for e in range(math.floor(x0), math.ceil(x1) + 1):
        for m in (1, 2, 5):
            v = m * 10 ** e
            if x0 <= math.log10(v) <= x1:
                out.append(f'<line x1="{px(v):.1f}" y1="{T}" x2="{px(v):.1f}" y2="{H-B}" stroke="#ddd"/>')
                out.append(f'<text x="{px(v):.1f}" y="{H-B+16}" text-anchor="middle">{v:g}</text>')
    for e in range(math.floor(y0), math.ceil(y1) + 1):
        for m in (1, 2, 5):
            v = m * 10 ** e
            if y0 <= math.log10(v) <= y1:
                out.append(f'<line x1="{L}" y1="{py(v):.1f}" x2="{W-R}" y2="{py(v):.1f}" stroke="#ddd"/>')
                lab = f"{v/1000:g} ms" if v >= 1000 else f"{v:g} µs"
                out.append(f'<text x="{L-6}" y="{py(v)+4:.1f}" text-anchor="end">{lab}</text>')
    out.append(f'<rect x="{L}" y="{T}" width="{W-L-R}" height="{H-T-B}" fill="none" stroke="#333"/>')
    out.append(f'<text x="{(L+W-R)/2}" y="{H-12}" text-anchor="middle">samples in the request</text>')
    ly = T + 18
    for name, pts in points.items():
        c = colors.get(name, "#333")
        b, a = fits[name]
        xa, xb = min(x for x, _ in pts), max(x for x, _ in pts)
        out.append(f'<line x1="{px(xa):.1f}" y1="{py(a * xa ** b):.1f}" x2="{px(xb):.1f}" y2="{py(a * xb ** b):.1f}" stroke="{c}" stroke-dasharray="5,3"/>')
        for x, y in pts:
            out.append(f'<circle cx="{px(x):.1f}" cy="{py(y):.1f}" r="4" fill="{c}"/>')
        out.append(f'<circle cx="{L+14}" cy="{ly-4}" r="4" fill="{c}"/>')
        out.append(f'<text x="{L+24}" y="{ly}">{name}: cost ∝ samples^{b:.2f}</text>')
        ly += 18
    # a slope-1 reference through the engine's smallest workload: linear cost
    pts = sorted(points["engine (fit)"])
    (xa, ya), xb = pts[0], pts[-1][0]
    out.append(f'<line x1="{px(xa):.1f}" y1="{py(ya):.1f}" x2="{px(xb):.1f}" y2="{py(ya * xb / xa):.1f}" stroke="#999" stroke-dasharray="1,3"/>')
    out.append(f'<text x="{L+24}" y="{ly}" fill="#666">dotted: linear (exponent 1) from the smallest workload</text>')
    out.append("</svg>")
    with open(path, "w") as f:
        f.write("\n".join(out) + "\n")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("work")
    ap.add_argument("--svg")
    a = ap.parse_args()
    o = lambda n: os.path.join(a.out, n)
    floor = jload(o("floor.json"))
    w1, w16 = jload(o("wrk1.json")), jload(o("wrk16.json"))
    fit_us, paper_us = engine_us(o("engine_fit.txt")), engine_us(o("engine_paper.txt"))
    peer_ms = jload(o("peer.json"))["median_ms"]
    peer_method_ms = jload(o("peer_method.json"))["median_ms"]
    hwm_mb = int(open(o("vmhwm_kb")).read()) / 1024
    body_mb = floor["bytes"] / 2**20
    post_us = w1["p50_us"]
    tput = w16["requests"] / (w16["duration_us"] / 1e6)
    rss_cap = 64 + 4 * 16 * body_mb

    rows = []  # (figure, value, target, met)
    def row(name, value, target="", met=None):
        rows.append((name, value, target, "" if met is None else ("yes" if met else "NO")))
    runs = ", ".join(f"{u/1000:.2f}" for u in floor.get("floor_us_runs", []))
    row("serde floor: serde_json into LocateRequest, median per body", f"{floor['floor_us']/1000:.2f} ms" + (f" (median of {runs})" if runs else ""))
    row("  same through serde_path_to_error (the decode before)", f"{floor['tracked_us']/1000:.2f} ms")
    row("  api::decode_json (the plain serde decode, the fallback)", f"{floor['decode_us']/1000:.2f} ms")
    if "fast_us" in floor:
        row("  api::decode_locate (layers by api::fastjson: the service)", f"{floor['fast_us']/1000:.2f} ms", "", None)
    row("POST /v1/locate (fit), 1 keep-alive client, p50", f"{post_us/1000:.2f} ms (p99 {w1['p99_us']/1000:.2f} ms)")
    row("  ratio to the floor", f"{post_us/floor['floor_us']:.2f} x", "<= 1.3 x", post_us <= 1.3 * floor["floor_us"])
    row("POST /v1/locate (fit), 16 clients, p50", f"{w16['p50_us']/1000:.2f} ms (p99 {w16['p99_us']/1000:.2f} ms)")
    if os.path.exists(o("metrics1.txt")):
        st1 = stage_means_ms(o("metrics0.txt"), o("metrics1.txt"))
        st16 = stage_means_ms(o("metrics1.txt"), o("metrics16.txt"))
        order = ["read", "wait", "decode", "engine", "encode", "record"]
        fmt = lambda st: ", ".join(f"{k} {st[k]:.2f}" for k in order if k in st)
        row("  server stages, mean ms, 1 client (encode runs beside the engine)", fmt(st1))
        row("  server stages, mean ms, 16 clients", fmt(st16))
        if "record" in st1:
            row("the result record (to JSON values + INSERT), mean, 1 client", f"{st1['record']:.2f} ms")
    if os.path.exists(o("wrk1_fsync.json")):
        fs_us = jload(o("wrk1_fsync.json"))["p50_us"]
        row("  the same with [results] fsync = true, median", f"{fs_us/1000:.2f} ms ({(fs_us-post_us)/1000:+.2f} ms)")
    if os.path.exists(o("wrk1_cbor.json")):
        cbor_us = jload(o("wrk1_cbor.json"))["p50_us"]
        row("ciborium floor: the same request as CBOR into LocateRequest, median", f"{floor['cbor_floor_us']/1000:.2f} ms ({floor['cbor_bytes']/2**20:.2f} MB body)")
        row("  api::decode_cbor, minicbor-serde (the service, application/cbor)", f"{floor['cbor_decode_us']/1000:.2f} ms")
        row("POST /v1/locate (fit) as CBOR, 1 client, median", f"{cbor_us/1000:.2f} ms")
        row("  ratio to the JSON floor", f"{cbor_us/floor['floor_us']:.2f} x")
        row("  ratio to POST /v1/locate as JSON", f"{cbor_us/post_us:.2f} x")
        row("  speed-up over the peer", f"{peer_ms*1000/cbor_us:.1f} x")
    row("peer paper_scipy.py, end to end (parse + locate), median", f"{peer_ms:.1f} ms")
    row("  speed-up of POST /v1/locate over it", f"{peer_ms*1000/post_us:.1f} x", ">= 10 x", peer_ms * 1000 >= 10 * post_us)
    row("engine alone, method fit, median", f"{fit_us/1000:.3f} ms", "<= 1 ms", fit_us <= 1000)
    row("engine alone, method paper, median", f"{paper_us/1000:.3f} ms", "<= 0.2 ms", paper_us <= 200)
    row("peer's locate() alone (its method, parse excluded), median", f"{peer_method_ms:.2f} ms")
    row("  engine (paper) vs the peer's method alone", f"{peer_method_ms*1000/paper_us:.0f} x", ">= 100 x", peer_method_ms * 1000 >= 100 * paper_us)
    row("  engine (fit) vs the peer's method alone", f"{peer_method_ms*1000/fit_us:.1f} x", ">= 100 x", peer_method_ms * 1000 >= 100 * fit_us)
    codes = w16.get("codes", {})
    ok = codes.get("200", w16["requests"] - w16["non2xx"])
    shed = codes.get("503", 0)
    other = sum(v for k, v in codes.items() if k not in ("200", "503"))
    secs = w16["duration_us"] / 1e6
    row("200s per second, 16 clients (wrk -t2 -c16)", f"{ok/secs:.0f} /s (503s apart: {shed/secs:.1f} /s; other {other}, socket errors {w16['errors'] - w16['non2xx']})")
    row("  1.0 x floor equivalent: bodies/s serde alone parses, 2 threads", f"{floor['floor_per_s_2t']:.0f} /s (1 thread: {floor['floor_per_s_1t']:.0f} /s)")
    row("  ratio", f"{tput/floor['floor_per_s_2t']:.2f} of the floor")
    if os.path.exists(o("store.json")):
        st = jload(o("store.json"))
        row("data-directory growth per stored locate, before the compact form", "1246 KiB (the issue's figure, not measured here)")
        row("  now, while the server runs", f"{st['growth_kib_per_locate']} KiB", "<= 128 KiB", st["growth_kib_per_locate"] <= 128)
        for key, label in (("steady_growth_kib_per_locate", "  now, steady state"), ("stopped_growth_kib_per_locate", "  now, after a clean stop")):
            if key in st:
                row(label, f"{st[key]} KiB")
    row("peak RSS of the server under that load (VmHWM)", f"{hwm_mb:.0f} MB", f"<= {rss_cap:.0f} MB (64 + 4 x 16 x {body_mb:.2f})", hwm_mb <= rss_cap)

    # scaling
    names = [("rot1", "1x rotations"), ("rot2", "2x rotations"), ("rot4", "4x rotations"), ("rot8", "8x rotations"),
             ("spr180", "0.5x samples/rotation"), ("spr720", "2x samples/rotation")]
    pts_e, pts_f = [], []
    for key, label in names:
        n = samples(os.path.join(a.work, key + ".json"))
        e = engine_us(o(f"scale_{key}.txt"))
        fl = jload(o(f"scale_floor_{key}.json"))["floor_us"]
        pts_e.append((n, e, label))
        pts_f.append((n, fl, label))
    be, ae = fit_loglog([p[0] for p in pts_e], [p[1] for p in pts_e])
    bf, af = fit_loglog([p[0] for p in pts_f], [p[1] for p in pts_f])
    row("cost exponent vs samples, engine (fit), log-log least squares", f"{be:.2f}", "~1 (linear)", 0.8 <= be <= 1.2)
    row("cost exponent vs samples, serde floor", f"{bf:.2f}")

    w = max(len(r[0]) for r in rows)
    print(f"\n{'figure':<{w}} | {'value':<40} | {'target':<32} | met")
    print(f"{'-'*w}-+-{'-'*40}-+-{'-'*32}-+----")
    for r in rows:
        print(f"{r[0]:<{w}} | {r[1]:<40} | {r[2]:<32} | {r[3]}")
    print("\nscaled workloads (engine alone, method fit; floor = serde_json alone):")
    print(f"{'workload':<24} {'samples':>8} {'engine':>10} {'floor':>10}")
    for (n, e, label), (_, fl, _) in zip(pts_e, pts_f):
        print(f"{label:<24} {n:>8} {e/1000:>8.2f}ms {fl/1000:>8.2f}ms")
    if a.svg:
        svg({"engine (fit)": [(p[0], p[1]) for p in pts_e], "serde floor": [(p[0], p[1]) for p in pts_f]},
            {"engine (fit)": (be, ae), "serde floor": (bf, af)}, a.svg)
        print(f"\nplot: {a.svg}")


if __name__ == "__main__":
    main()
