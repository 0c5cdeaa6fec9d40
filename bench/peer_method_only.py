"""Times only the peer's locate() call (the method alone, parse excluded).

Usage: python3 bench/peer_method_only.py PEER.py FILE [--repeat N]
Imports the peer script by path, unmodified, decodes the body once, and
prints {"median_ms": ...} over N calls of locate() with the options the
peer's own main() would pass.
"""
import argparse
import importlib.util
import json
import time


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("peer")
    ap.add_argument("request")
    ap.add_argument("--repeat", type=int, default=20)
    a = ap.parse_args()
    spec = importlib.util.spec_from_file_location("peer", a.peer)
    peer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(peer)
    body = json.loads(open(a.request, "rb").read())
    scan = body.get("scan", body)
    kw = {}
    if "port" in body and "window_deg" in body["port"]:
        kw["window"] = tuple(body["port"]["window_deg"])
    if "reference" in body:
        kw["ref_window"] = tuple(body["reference"]["window_deg"])
        kw["ref_ideal"] = body["reference"].get("ideal_deg", 180.0)
    times = []
    for _ in range(a.repeat):
        t = time.perf_counter()
        peer.locate(scan, **kw)
        times.append(time.perf_counter() - t)
    times.sort()
    print(json.dumps({"median_ms": 1e3 * times[len(times) // 2], "runs": len(times)}))


if __name__ == "__main__":
    main()
