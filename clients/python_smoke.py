#!/usr/bin/env python3
"""Smoke test of the Python client generated from openapi/openapi.json
(openapi-python-client) against a live portloc: run by .ci/python-client.

usage: python_smoke.py BASE_URL

Everything goes through the generated package `portloc_client`: request
bodies are its models, responses are parsed by it. The client raises on any
status the spec does not document, and every parsed model is checked for
fields the server sent but the spec does not name (`additional_properties`).
A response the spec leaves untyped (schema `{}`) is a spec gap. Any gap or
mismatch fails the run (exit 1); each step prints one line.
"""
import json
import math
import sys
import time
from pathlib import Path

import attrs

from portloc_client import Client
from portloc_client.api.captures import create_capture, get_capture
from portloc_client.api.jobs import create_job, get_job
from portloc_client.api.locate import locate
from portloc_client.errors import UnexpectedStatus
from portloc_client.models import (
    AngleDirectionDto,
    CaptureCreated,
    CaptureOut,
    JobAccepted,
    JobPosition,
    JobRequest,
    LayerDto,
    LocateRequest,
    LocateResponse,
    Problem,
    ScanDto,
    SensorDto,
)
from portloc_client.types import Unset

BASE = sys.argv[1]
problems: list[str] = []


def step(name: str, ok: bool, detail: str) -> None:
    print(f"{'ok  ' if ok else 'FAIL'} {name}: {detail}", flush=True)
    if not ok:
        problems.append(f"{name}: {detail}")


def undocumented(obj, path="$"):
    """Fields the server sent that the spec does not name, anywhere in a parsed model."""
    out = []
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out += undocumented(v, f"{path}[{i}]")
    elif attrs.has(type(obj)):
        extra = getattr(obj, "additional_properties", None)
        if extra:
            out += [f"{path}.{k}" for k in extra]
        for f in attrs.fields(type(obj)):
            if f.name != "additional_properties":
                out += undocumented(getattr(obj, f.name), f"{path}.{f.name}")
    return out


def typed(name: str, parsed, model) -> bool:
    """The parsed response is the documented model, with nothing undocumented in it."""
    if not isinstance(parsed, model):
        step(name, False, f"expected {model.__name__}, the client parsed {type(parsed).__name__}: {parsed!r:.200}")
        return False
    extra = undocumented(parsed)
    if extra:
        step(name, False, f"{model.__name__} carries fields the spec does not declare: {', '.join(extra[:10])}")
        return False
    return True


def call(name: str, fn, **kw):
    try:
        return fn.sync_detailed(client=client, **kw)
    except UnexpectedStatus as e:
        step(name, False, f"undocumented status {e.status_code}: {e.content[:300]!r}")
    except (KeyError, TypeError, ValueError) as e:
        step(name, False, f"the client could not parse the response: {type(e).__name__}: {e}")
    return None


def flat_wall_scan() -> ScanDto:
    """29 layers z = 144..200 step 2, one rotation each, a sample every degree;
    a flat wall 305 mm in front of a clockwise sensor at (302, 305) yaw 90:
    a sample at angle a travels along bearing 90 - a and meets the wall y = 0
    at 305 / -cos(a) when cos(a) < 0. No port: no hole in the wall."""
    layers = []
    for i in range(29):
        z = 144.0 + 2 * i
        angles, dists = [], []
        for k in range(360):
            a = float(k)
            c = math.cos(math.radians(a))
            r = 305.0 / -c if c < 0 else None
            if r is not None and r > 6000.0:
                r = None  # the A1's range: no return
            angles.append(a)
            dists.append(None if r is None else round(r + 0.3 * math.sin(7 * k + i), 2))
        layers.append(LayerDto(z_mm=z, angle_deg=angles, distance_mm=dists))
    sensor = SensorDto(x_mm=302.0, y_mm=305.0, yaw_deg=90.0, angle_direction=AngleDirectionDto.CW)
    return ScanDto(sensor=sensor, layers=layers)


def is_problem(name: str, parsed, status: int, slug: str) -> bool:
    if not typed(name, parsed, Problem):
        return False
    if parsed.status != status or parsed.type_ != f"/problems/{slug}":
        step(name, False, f"expected {status} /problems/{slug}, got {parsed.status} {parsed.type_}: {parsed.detail}")
        return False
    return True


client = Client(base_url=BASE, raise_on_unexpected_status=True, timeout=30.0)
scan = flat_wall_scan()
samples = sum(len(l.angle_deg) for l in scan.layers)

# 1. create a capture
r = call("create capture", create_capture, body=scan)
if r is None:
    sys.exit(1)
cap = r.parsed
if not typed("create capture", cap, CaptureCreated):
    sys.exit(1)
step(
    "create capture",
    r.status_code == 201 and cap.layers == 29 and cap.samples == samples,
    f"{r.status_code} {cap.id}: {cap.layers} layers, {cap.samples} samples, sha256 {cap.sha256[:12]}…, "
    f"Location {r.headers.get('location')}",
)

# 2. read it back
r = call("get capture", get_capture, id=cap.id)
if r is not None and typed("get capture", r.parsed, CaptureOut):
    back = r.parsed
    step(
        "get capture",
        back.id == cap.id and len(back.scan.layers) == 29,
        f"{r.status_code} {back.id}: {len(back.scan.layers)} layers, sensor ({back.scan.sensor.x_mm}, "
        f"{back.scan.sensor.y_mm}) yaw {back.scan.sensor.yaw_deg} {back.scan.sensor.angle_direction.value}",
    )

# 3. an unknown capture: the documented 404 problem
r = call("get unknown capture", get_capture, id="cap_does_not_exist")
if r is not None and is_problem("get unknown capture", r.parsed, 404, "not-found"):
    step("get unknown capture", True, f"{r.status_code} {r.parsed.type_}: {r.parsed.detail}")

# 4. locate the scan inline: a flat wall, so the documented port-not-found problem
r = call("locate inline", locate, body=LocateRequest(scan=scan))
if r is not None and is_problem("locate inline", r.parsed, 422, "port-not-found"):
    p = r.parsed
    step(
        "locate inline",
        not isinstance(p.reason, Unset) and bool(p.reason),
        f"{r.status_code} {p.type_} reason {p.reason!r}: {p.detail}",
    )

# 5. locate the capture by id: the same answer
r = call("locate capture_id", locate, body=LocateRequest(capture_id=cap.id, tolerance_mm=5.0))
if r is not None and is_problem("locate capture_id", r.parsed, 422, "port-not-found"):
    p = r.parsed
    step("locate capture_id", bool(p.reason), f"{r.status_code} {p.type_} reason {p.reason!r}")

# 6. a bad value: the documented validation problem, with a pointer
r = call("locate bad tolerance", locate, body=LocateRequest(capture_id=cap.id, tolerance_mm=-1.0))
if r is not None and is_problem("locate bad tolerance", r.parsed, 422, "validation-failed"):
    p = r.parsed
    step("locate bad tolerance", p.pointer == "/tolerance_mm", f"{r.status_code} {p.type_} at {p.pointer}: {p.detail}")

# 7. a scan with a port (the fuzz seed fuzz/corpus/decode_locate/tiny-port-fit.json):
#    the documented 200 LocateResponse, every field of it declared
seed = Path(__file__).resolve().parent.parent / "fuzz/corpus/decode_locate/tiny-port-fit.json"
req = LocateRequest.from_dict(json.loads(seed.read_text()))
r = call("locate port", locate, body=req)
if r is not None and typed("locate port", r.parsed, LocateResponse):
    l = r.parsed
    c = l.center_mm
    step(
        "locate port",
        r.status_code == 200 and abs(c.x - 305) < 3 and abs(c.z - 170) < 3,
        f"{r.status_code} centre ({c.x:.2f}, {c.y:.2f}, {c.z:.2f}) r {l.radius_mm:.2f} mm, "
        f"confidence {l.confidence:.3f}, {len(l.edge_points)} edge points, method {l.method.value}",
    )

# 8. a job with one position, polled to succeeded
r = call(
    "create job",
    create_job,
    body=JobRequest(positions=[JobPosition(label="front", capture_id=cap.id)]),
    idempotency_key=f"python-smoke-{cap.id}",
)
if r is not None and typed("create job", r.parsed, JobAccepted):
    job = r.parsed
    step("create job", r.status_code in (200, 202), f"{r.status_code} {job.id} {job.status}, Location {r.headers.get('location')}")
    deadline = time.monotonic() + 60
    status, parsed = None, None
    while time.monotonic() < deadline:
        g = call("poll job", get_job, id=job.id)
        if g is None:
            break
        parsed = g.parsed
        # the documented model has a `status`; an untyped (schema {}) answer is a dict
        status = parsed.get("status") if isinstance(parsed, dict) else getattr(parsed, "status", None)
        status = getattr(status, "value", status)
        if status in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(0.2)
    if parsed is not None:
        if isinstance(parsed, (dict, list)) or parsed is None:
            step(
                "poll job",
                False,
                f"reached {status!r}, but GET /v1/jobs/{{id}} 200 has no schema in the spec: the client returns an "
                f"untyped {type(parsed).__name__}, not a Job model",
            )
        elif typed("poll job", parsed, type(parsed)):
            step("poll job", status == "succeeded", f"{job.id} {status} ({type(parsed).__name__})")

print(f"python client: {'all steps passed' if not problems else f'{len(problems)} problem(s)'}")
sys.exit(1 if problems else 0)
