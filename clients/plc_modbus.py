#!/usr/bin/env python3
"""portloc's Modbus TCP face from a PLC's side, with pymodbus 3.x.

Triggers a locate of a bay's newest capture and reads the result block, as a
PLC program would:

    python3 clients/plc_modbus.py --host 127.0.0.1 --port 5020 --bay 7 --request-id 42

prints the result block as JSON. Importable: `trigger`, `read_result`,
`wait_result` and `decode_result` are what the CI test (.ci/plc-modbus) uses.

Register map (0-based; holding registers 4xxxx = 40001 + address, input
registers 3xxxx = 30001 + address). 32-bit values are two registers, high
word first; signed values are two's complement.
  HR 0 command (1 = locate), HR 1 bay (plc_number), HR 2 max_age_s,
  HR 3 tolerance in 0.01 mm, HR 4-8 reserved (0), HR 9 request_id (last).
  IR 100-123 the result block (mirrored at HR 100-123).
"""

import argparse
import json
import struct
import sys
import time

HR_COMMAND = 0
HR_REQUEST_ID = 9
IR_RESULT = 100
RESULT_LEN = 24
COMMAND_LOCATE = 1

STATUS = {
    0: "found",
    1: "port not found",
    -1: "internal error",
    -2: "no capture, or too old",
    -3: "unknown bay",
    -4: "busy (request ignored)",
    -5: "timeout",
    -6: "storage unavailable",
    -7: "invalid command",
}
STATE = {0: "idle", 1: "busy", 2: "done"}


def s16(w):
    return w - 0x10000 if w & 0x8000 else w


def u32(hi, lo):
    return (hi << 16) | lo


def s32(hi, lo):
    v = u32(hi, lo)
    return v - 0x100000000 if v & 0x80000000 else v


def f32(hi, lo):
    return struct.unpack(">f", struct.pack(">HH", hi, lo))[0]


def decode_result(r):
    """The 24 registers of IR 100-123 as a dict (mm, not µm)."""
    assert len(r) == RESULT_LEN, len(r)
    status = s16(r[2])
    return {
        "response_id": r[0],
        "state": STATE.get(r[1], r[1]),
        "status": status,
        "status_text": STATUS.get(status, "unknown"),
        "heartbeat": r[3],
        "sequence": u32(r[4], r[5]),
        "x_mm": s32(r[6], r[7]) / 1000.0,
        "y_mm": s32(r[8], r[9]) / 1000.0,
        "z_mm": s32(r[10], r[11]) / 1000.0,
        "radius_mm": s32(r[12], r[13]) / 1000.0,
        "confidence": r[14] / 1000.0,
        "uncertainty_mm": r[15] / 1000.0,
        "elapsed_ms": r[16],
        "capture_age_s": r[17],
        "probe_i32": u32(r[20], r[21]),
        "probe_f32": f32(r[22], r[23]),
    }


def trigger(client, bay, request_id, max_age_s=0, tolerance_cmm=0):
    """One FC 16 write of the whole command block, request_id last in it."""
    values = [COMMAND_LOCATE, bay, max_age_s, tolerance_cmm, 0, 0, 0, 0, 0, request_id]
    rr = client.write_registers(HR_COMMAND, values)
    if rr.isError():
        raise RuntimeError(f"write refused: {rr}")


def read_result(client, holding=False):
    """The result block in one read (FC 04, or FC 03 of its mirror)."""
    read = client.read_holding_registers if holding else client.read_input_registers
    rr = read(IR_RESULT, count=RESULT_LEN)
    if rr.isError():
        raise RuntimeError(f"read refused: {rr}")
    return decode_result(rr.registers)


def wait_result(client, request_id, timeout_s=30.0, poll_s=0.002):
    """Polls until the block answers `request_id` with state done."""
    deadline = time.monotonic() + timeout_s
    while True:
        r = read_result(client)
        if r["response_id"] == request_id and r["state"] == "done":
            return r
        if time.monotonic() > deadline:
            raise TimeoutError(f"request {request_id} not done: {r}")
        time.sleep(poll_s)


def main():
    from pymodbus.client import ModbusTcpClient

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=5020)
    ap.add_argument("--bay", type=int, required=True, help="the bay's plc_number")
    ap.add_argument("--request-id", type=int, required=True, help="1-65535, new for each locate")
    ap.add_argument("--max-age-s", type=int, default=0, help="0: any age")
    ap.add_argument("--tolerance-cmm", type=int, default=0, help="0.01 mm; 0: the bay's")
    a = ap.parse_args()
    c = ModbusTcpClient(a.host, port=a.port)
    if not c.connect():
        sys.exit(f"cannot connect to {a.host}:{a.port}")
    try:
        trigger(c, a.bay, a.request_id, a.max_age_s, a.tolerance_cmm)
        r = wait_result(c, a.request_id)
        print(json.dumps(r, indent=2))
        sys.exit(0 if r["status"] == 0 else 3)
    finally:
        c.close()


if __name__ == "__main__":
    main()
