"""Independent reader of the REACT bus: eclipse-zenoh + msgpack, decoding by field name.

Usage: interop_sub.py ENDPOINT RIG
Prints one JSON line per message type (SensorFrame, FlapCommand, FlapSetpoint) with the
decoded fields and their Python types, then exits. Exit 1 on timeout or a contract breach.
"""
import json
import sys
import time

import msgpack
import zenoh

endpoint, rig = sys.argv[1], sys.argv[2]
want = {f"react/{rig}/sensors": "SensorFrame", f"react/{rig}/cmd": "FlapCommand", f"react/{rig}/setpoint": "FlapSetpoint"}

# The field contract of ARCHITECTURE.md, with the Python type each field must decode to.
contract = {
    "SensorFrame": {"seq": int, "t_ns": int, "pressure_pa": list, "drag_n": float, "flap_power_w": list,
                    "flap_voltage_v": list, "flap_angle_rad": (list, type(None)), "u_inf_mps": float,
                    "rho_kgm3": float, "nu_m2s": float},
    "FlapCommand": {"seq": int, "t_ns": int, "action": list, "controller": str, "policy_version": int, "compute_us": float},
    "FlapSetpoint": {"seq": int, "t_ns": int, "action": list, "angle_rad": list, "limited": bool, "reason": str},
}

conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")

seen = {}
with zenoh.open(conf) as session:
    sub = session.declare_subscriber(f"react/{rig}/**")
    print(json.dumps({"ready": True}), flush=True)
    deadline = time.monotonic() + 20.0
    while len(seen) < len(want) and time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.005)
            continue
        key = str(sample.key_expr)
        if key not in want or want[key] in seen:
            continue
        msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        if not isinstance(msg, dict):
            print(f"{key}: payload is not a map with named fields", file=sys.stderr)
            sys.exit(1)
        kind = want[key]
        for field, typ in contract[kind].items():
            if field not in msg:
                print(f"{kind}: missing field {field}", file=sys.stderr)
                sys.exit(1)
            if not isinstance(msg[field], typ):
                print(f"{kind}.{field}: {type(msg[field]).__name__} is not {typ}", file=sys.stderr)
                sys.exit(1)
        seen[kind] = msg
        print(json.dumps({"type": kind, "msg": msg}), flush=True)

if len(seen) < len(want):
    print(f"timed out; saw {sorted(seen)}", file=sys.stderr)
    sys.exit(1)
