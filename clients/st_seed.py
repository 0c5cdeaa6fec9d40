#!/usr/bin/env python3
"""Seed data for .ci/schemathesis: a capture, a locate of it (a result) and a
job, on the server under test, so that the {id} routes answer 200 as well as
404. Writes a schemathesis.toml whose dictionaries hold those ids; the
{id}/{slug} path parameters draw from them in 70 % of the cases.

usage: st_seed.py BASE_URL OUT_TOML   (stdlib only)
"""
import json
import math
import sys
import time
import urllib.error
import urllib.request

base, out = sys.argv[1], sys.argv[2]


def call(method, path, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(
        base + path, data=data, method=method, headers={"content-type": "application/json"}
    )
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


# a flat wall 305 mm in front of the sensor: stored fine, located as port-not-found
layers = []
for z in range(144, 202, 4):
    a = [float(x) for x in range(150, 211, 2)]
    layers.append(
        {
            "z_mm": float(z),
            "angle_deg": a,
            "distance_mm": [round(305 / math.cos(math.radians(x - 180)), 2) for x in a],
        }
    )
scan = {
    "sensor": {"x_mm": 302.0, "y_mm": 305.0, "yaw_deg": 90.0, "angle_direction": "cw"},
    "layers": layers,
}
st, cap = call("POST", "/v1/captures", scan)
assert st == 201, (st, cap)
st, loc = call("POST", "/v1/locate", {"capture_id": cap["id"]})
result_ids = [loc["result_id"]] if isinstance(loc, dict) and loc.get("result_id") else []
st, job = call("POST", "/v1/jobs", {"positions": [{"label": "p0", "capture_id": cap["id"]}]})
assert st in (200, 202), (st, job)
status = None
for _ in range(100):
    st, j = call("GET", "/v1/jobs/" + job["id"])
    status = j.get("status") if isinstance(j, dict) else None
    if status in ("succeeded", "failed", "cancelled"):
        break
    time.sleep(0.1)
st, results = call("GET", "/v1/results?limit=5")
if st == 200 and isinstance(results, dict):
    for r in results.get("items") or results.get("results") or []:
        if isinstance(r, dict) and r.get("id") and r["id"] not in result_ids:
            result_ids.append(r["id"])


def toml_list(values):
    return "[" + ", ".join(json.dumps(v) for v in values) + "]"


slugs = ["port-not-found", "invalid-json", "invalid-body", "validation-failed", "not-found", "too-many-requests"]
dicts = {"capture_ids": [cap["id"]], "job_ids": [job["id"]], "slugs": slugs}
ops = [
    (r"^/v1/captures/\{id\}", "path.id", "capture_ids"),
    (r"^/v1/jobs/\{id\}", "path.id", "job_ids"),
    (r"^/problems/", "path.slug", "slugs"),
]
if result_ids:
    dicts["result_ids"] = result_ids
    ops.append((r"^/v1/results/\{id\}", "path.id", "result_ids"))

cfg = "# written by .ci/schemathesis (clients/st_seed.py): ids that exist on the server under test\n"
for name, values in dicts.items():
    cfg += f"[dictionaries.{name}]\nvalues = {toml_list(values)}\n"
for regex, param, d in ops:
    cfg += (
        f"\n[[operations]]\ninclude-path-regex = {json.dumps(regex)}\n"
        f'parameters = {{ "{param}" = {{ dictionary = "{d}", probability = 0.7 }} }}\n'
    )
with open(out, "w") as f:
    f.write(cfg)
print(f"seed: capture {cap['id']}, job {job['id']} ({status}), {len(result_ids)} result id(s)")
