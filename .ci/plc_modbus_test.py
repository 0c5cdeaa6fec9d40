"""The Modbus TCP face driven by a real Modbus client (pymodbus 3.x) against a
live portloc: bays and captures made over REST, then what a PLC does.

Run by .ci/plc-modbus with: BASE (http://127.0.0.1:port), MODBUS (host:port),
FIXTURES (tests/fixtures), BIN (the portloc binary, for the allow-list
server). Every check is an assert; the figures are printed and written to
target/plc-latency.json.
"""

import gzip
import json
import os
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "clients"))
import plc_modbus as plc  # noqa: E402
from pymodbus.client import ModbusTcpClient  # noqa: E402

BASE = os.environ["BASE"]
MHOST, MPORT = os.environ["MODBUS"].rsplit(":", 1)
MPORT = int(MPORT)
FIX = os.environ["FIXTURES"]
BIN = os.environ["BIN"]
passed = []


def step(name):
    passed.append(name)
    print(f"ok  {name}", flush=True)


def http(method, path, body=None, ctype="application/json", base=BASE):
    data = None if body is None else (body if isinstance(body, bytes) else json.dumps(body).encode())
    req = urllib.request.Request(base + path, data=data, method=method)
    if data is not None:
        req.add_header("content-type", ctype)
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            raw = r.read()
            return r.status, (json.loads(raw) if raw[:1] in (b"{", b"[") else raw)
    except urllib.error.HTTPError as e:
        raw = e.read()
        return e.code, (json.loads(raw) if raw[:1] == b"{" else raw)


def fixture_scan(name):
    path = os.path.join(FIX, name)
    raw = gzip.open(path).read() if name.endswith(".gz") else open(path, "rb").read()
    return json.loads(raw)["scan"]


def client():
    c = ModbusTcpClient(MHOST, port=MPORT, timeout=5)
    assert c.connect(), "cannot connect to the Modbus face"
    return c


def eventually(what, check, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while True:
        v = check()
        if v:
            return v
        assert time.monotonic() < deadline, f"timed out waiting until {what}"
        time.sleep(0.01)


def plc_results():
    code, page = http("GET", "/v1/results?limit=1000")
    assert code == 200, page
    return [r for r in page["items"] if r["source"] == "plc"]


# --- the bays and their captures, over REST --------------------------------
paper = fixture_scan("paper-front-s0.json")
settings = {
    "sensor": paper["sensor"],
    "port": {"window_deg": [152.0, 208.0], "radius_mm": 20.0},
    "reference": {"window_deg": [170.0, 190.0], "ideal_deg": 180.0},
    "tolerance_mm": 5.0,
}
truth = json.load(open(os.path.join(FIX, "paper-front-s0.truth.json")))
for bay_id, plc_number in [("bay-7", 7), ("bay-8", 8), ("bay-9", 9)]:
    code, b = http("PUT", f"/v1/bays/{bay_id}", dict(settings, plc_number=plc_number))
    assert code == 201, b
code, cap = http("POST", "/v1/captures?bay=bay-7", paper)
assert code == 201, cap
code, cap8 = http("POST", "/v1/captures?bay=bay-8", fixture_scan("no-port.json.gz"))
assert code == 201, cap8
capture_made = time.monotonic()
step("bays 7, 8 (no port) and 9 (no capture) made over REST")

c = client()

# --- probes, word order -----------------------------------------------------
r = plc.read_result(c)
assert r["probe_i32"] == 0x01020304, hex(r["probe_i32"])
assert r["probe_f32"] == 1.0, r["probe_f32"]
assert r["state"] == "idle" and r["response_id"] == 0, r
step("probes: 0x01020304 and 1.0, high word first; idle at start")

# --- heartbeat ---------------------------------------------------------------
h0 = plc.read_result(c)["heartbeat"]
eventually("the heartbeat moves", lambda: plc.read_result(c)["heartbeat"] != h0, 5)
step("heartbeat counts")

# --- a found port ------------------------------------------------------------
plc.trigger(c, 7, 1)
r = plc.wait_result(c, 1)
assert r["status"] == 0, r
err = sum((r[k + "_mm"] - truth["center_mm"][k]) ** 2 for k in "xyz") ** 0.5
assert err < 1.0, (err, r)
assert 0.9 < r["confidence"] <= 1.0 and abs(r["radius_mm"] - truth["radius_mm"]) < 0.5, r
assert r["sequence"] == 1, r
rest = plc_results()
assert len(rest) == 1 and rest[0]["capture_id"] == cap["id"] and rest[0]["outcome"] == "found", rest
code, stored = http("GET", f"/v1/results/{rest[0]['id']}")
assert stored["request"]["bay"] == "bay-7" and stored["request"]["plc"]["request_id"] == 1, stored["request"]
assert abs(stored["response"]["center_mm"]["x"] - r["x_mm"]) < 0.001, (stored["response"]["center_mm"], r)
code, svg = http("GET", f"/v1/results/{rest[0]['id']}/plot.svg")
assert code == 200 and b"<svg" in svg
step(f"found: {err:.3f} mm from the truth, stored as source plc and plotted")

# --- the mirror --------------------------------------------------------------
a, b = plc.read_result(c), plc.read_result(c, holding=True)
a.pop("heartbeat"), b.pop("heartbeat")
assert a == b, (a, b)
step("HR 100-123 mirrors IR 100-123")

# --- a repeated request_id never runs again ---------------------------------
seq = plc.read_result(c)["sequence"]
plc.trigger(c, 7, 1)
c2 = client()  # a reconnecting PLC that rewrites its block
plc.trigger(c2, 7, 1)
c2.close()
r = plc.read_result(c)
assert r["sequence"] == seq and r["state"] == "done" and r["status"] == 0, r
assert len(plc_results()) == 1, "a rewrite stored a second locate"
step("a repeated request_id (also after a reconnect) does not run again")

# --- port not found, unknown bay, no capture, stale capture, invalid --------
plc.trigger(c, 8, 2)
r = plc.wait_result(c, 2)
assert r["status"] == 1 and r["x_mm"] == 0, r
plc.trigger(c, 99, 3)
assert plc.wait_result(c, 3)["status"] == -3
plc.trigger(c, 9, 4)
assert plc.wait_result(c, 4)["status"] == -2
# the capture must be older than max_age_s = 1: time has to pass
time.sleep(max(0.0, capture_made + 1.5 - time.monotonic()))
plc.trigger(c, 7, 5, max_age_s=1)
r = plc.wait_result(c, 5)
assert r["status"] == -2, r
plc.trigger(c, 7, 6, max_age_s=3600)
assert plc.wait_result(c, 6)["status"] == 0
rr = c.write_registers(0, [2, 7, 0, 0, 0, 0, 0, 0, 0, 7])  # command 2 does not exist
assert not rr.isError()
assert plc.wait_result(c, 7)["status"] == -7
step("port not found (1), unknown bay (-3), no capture (-2), too old (-2), invalid command (-7)")

# --- a new request_id while busy --------------------------------------------
saw_busy = False
for attempt in range(10):
    rid = 100 + 2 * attempt
    plc.trigger(c, 7, rid)
    plc.trigger(c, 7, rid + 1)
    r = plc.read_result(c)
    if r["response_id"] == rid + 1 and r["status"] == -4:
        saw_busy = True
        done = plc.wait_result(c, rid)
        assert done["status"] == 0, done
        break
    plc.wait_result(c, rid + 1) if r["response_id"] == rid + 1 else plc.wait_result(c, rid)
assert saw_busy, "never saw a busy answer"
step(f"a new id while busy gets -4 and the running locate goes on (attempt {attempt + 1})")

# --- exceptions 01 and 02 ----------------------------------------------------
rr = c.read_coils(0, count=1)
assert rr.isError() and rr.exception_code == 1, rr
rr = c.read_input_registers(0, count=1)
assert rr.isError() and rr.exception_code == 2, rr
rr = c.write_register(100, 5)
assert rr.isError() and rr.exception_code == 2, rr
rr = c.read_input_registers(120, count=10)
assert rr.isError() and rr.exception_code == 2, rr
step("exception 01 for FC 01, exception 02 outside the map and for a write to the result block")
c.close()

# --- half a frame, and a client that vanishes --------------------------------
s = socket.create_connection((MHOST, MPORT))
s.sendall(b"\x00\x01\x00")  # three bytes of a seven-byte MBAP header
s.close()
hold = socket.create_connection((MHOST, MPORT))
hold.sendall(b"\x00\x02\x00\x00\x00")  # half sent, and held open
c = client()
assert plc.read_result(c)["probe_i32"] == 0x01020304
c.close()
hold.close()
step("half a frame, held or dropped, holds no worker; the server answers others")

# --- the connection limit (8) -------------------------------------------------
def request_answered(sock):
    sock.sendall(struct.pack(">HHHBBHH", 9, 0, 6, 1, 4, 100, 1))
    sock.settimeout(5)
    try:
        return len(sock.recv(64)) > 0
    except (ConnectionResetError, socket.timeout):
        return False


held = []
for _ in range(8):
    k = socket.create_connection((MHOST, MPORT))
    assert request_answered(k)
    held.append(k)
ninth = socket.create_connection((MHOST, MPORT))
assert not request_answered(ninth), "a ninth connection was served"
ninth.close()
for k in held:
    k.close()


def fresh_client_served():
    try:
        k = socket.create_connection((MHOST, MPORT))
        ok = request_answered(k)
        k.close()
        return ok
    except OSError:
        return False


eventually("a slot is free again", fresh_client_served)
step("the ninth connection is closed at once; slots come back")

# --- latency: trigger to done, against the same locate over REST --------------
c = client()
plc_ms, rest_ms = [], []
for i in range(200):
    rid = 1000 + i
    t = time.perf_counter()
    plc.trigger(c, 7, rid)
    r = plc.wait_result(c, rid, poll_s=0.0002)
    plc_ms.append((time.perf_counter() - t) * 1000)
    assert r["status"] == 0, r
c.close()
for i in range(200):
    t = time.perf_counter()
    code, v = http("POST", "/v1/locate", {"bay": "bay-7", "capture_id": cap["id"]})
    rest_ms.append((time.perf_counter() - t) * 1000)
    assert code == 200, v


def p(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


fig = {
    "modbus_trigger_to_done_ms": {"median": statistics.median(plc_ms), "p99": p(plc_ms, 0.99)},
    "rest_locate_ms": {"median": statistics.median(rest_ms), "p99": p(rest_ms, 0.99)},
    "n": 200,
}
os.makedirs("target", exist_ok=True)
json.dump(fig, open("target/plc-latency.json", "w"), indent=2)
print(json.dumps(fig, indent=2))
step("200 triggers and 200 REST locates of the paper capture timed")

# --- metrics -----------------------------------------------------------------
code, text = http("GET", "/metrics")
text = text.decode() if isinstance(text, bytes) else str(text)
for name in [
    "portloc_modbus_requests_total",
    "portloc_modbus_results_total",
    "portloc_modbus_connections_total",
    'portloc_modbus_connections_refused_total{reason="limit"}',
    'portloc_plc_locates_total{status="found"}',
]:
    assert name in text, name
step("/metrics counts requests, statuses, connections and refusals")

# --- the host allow-list: a second server that allows only 10.9.9.0/24 --------
with tempfile.TemporaryDirectory() as d:
    free = []
    for _ in range(2):
        sk = socket.socket()
        sk.bind(("127.0.0.1", 0))
        free.append(sk)
    hp, mp = (sk.getsockname()[1] for sk in free)
    for sk in free:
        sk.close()
    srv = subprocess.Popen(
        [BIN, "serve", "--addr", f"127.0.0.1:{hp}", "--data-dir", d,
         "--modbus-addr", f"127.0.0.1:{mp}", "--modbus-allow-hosts", "10.9.9.0/24"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        base2 = f"http://127.0.0.1:{hp}"

        def up():
            try:
                return http("GET", "/healthz", base=base2)[0] == 200
            except OSError:
                return False

        eventually("the second server is up", up, 60)
        k = socket.create_connection(("127.0.0.1", mp))
        assert not request_answered(k), "a host off the allow-list was served"
        k.close()
        code, text = http("GET", "/metrics", base=base2)
        assert 'portloc_modbus_connections_refused_total{reason="host"} 1' in text.decode(), text
    finally:
        srv.terminate()
        srv.wait(30)
step("a host off the allow-list is closed at once and counted")

print(f"plc-modbus: {len(passed)} steps passed")
