"""The closed loop's results to the bit: a digest of each vehicle's ground truth and motor
commands on fixed scenarios, to compare before and after a change that must not move them.

    python -m tools.bench.loop_digest [--save FILE] [--check FILE] [--duration 12]

Five lockstep scenarios in one process (no GCS): one vehicle at 1 kHz and at 250 Hz HIL, three
vehicles at 1 kHz and at 250 Hz, and one vehicle losing motor 2 at 6 s. Each vehicle's truth
(every sample: t, position, attitude) and motor commands (t, u1..un) are hashed as float64
bytes. `--save` writes the digests, `--check` compares with a saved file (exit 1 on a
difference, naming the scenario and vehicle).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import numpy as np


def scenarios(duration_s: float):
    from common.config import FailureStep, Scenario
    base = dataclasses.replace(Scenario(), duration_s=duration_s)
    yield "1 vehicle 1 kHz", dataclasses.replace(base, vehicles=1, hil_rate_hz=1000)
    yield "1 vehicle 250 Hz", dataclasses.replace(base, vehicles=1, hil_rate_hz=250)
    yield "3 vehicles 1 kHz", dataclasses.replace(base, vehicles=3, hil_rate_hz=1000)
    yield "3 vehicles 250 Hz", dataclasses.replace(base, vehicles=3, hil_rate_hz=250)
    yield "motor 2 cut at 6 s", dataclasses.replace(base, vehicles=1, hil_rate_hz=1000, seed=3,
                                                    failures=(FailureStep(6.0, 2, "off"),))


def digests(duration_s: float) -> dict:
    from tools.sim import Simulation
    out = {}
    for name, sc in scenarios(duration_s):
        sim = Simulation(sc, gcs_url=None, speed=0, state_root=None)
        sim.run(sc.duration_s)
        per = {}
        for v in sim.vehicles:
            h = hashlib.sha256()
            truth = np.ascontiguousarray(v.record.truth_array(), dtype=np.float64)
            motors = np.ascontiguousarray(np.asarray(v.record.motors), dtype=np.float64)
            h.update(truth.tobytes())
            h.update(motors.tobytes())
            per[f"vehicle {v.sysid}"] = {"sha256": h.hexdigest(), "truth_rows": len(truth),
                                         "final_ned_m": [float(x) for x in truth[-1, 1:4]] if len(truth) else None}
        sim.finish()
        out[name] = per
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=12.0, help="simulated seconds per scenario")
    ap.add_argument("--save", type=Path, help="write the digests to this JSON file")
    ap.add_argument("--check", type=Path, help="compare with the digests in this JSON file")
    args = ap.parse_args(argv)
    got = digests(args.duration)
    for name, per in got.items():
        for v, d in per.items():
            print(f"{name:<20s} {v}: {d['sha256'][:16]} ({d['truth_rows']} truth rows)")
    if args.save:
        args.save.write_text(json.dumps({"duration_s": args.duration, "digests": got}, indent=2) + "\n")
    if args.check:
        ref = json.loads(args.check.read_text())
        if ref["duration_s"] != args.duration:
            print(f"loop_digest: {args.check} was made over {ref['duration_s']} s, not {args.duration}", file=sys.stderr)
            return 2
        bad = [(n, v) for n, per in ref["digests"].items() for v, d in per.items()
               if got.get(n, {}).get(v, {}).get("sha256") != d["sha256"]]
        for n, v in bad:
            print(f"loop_digest: {n}, {v}: different from {args.check}", file=sys.stderr)
        if bad:
            return 1
        print(f"loop_digest: identical to {args.check} in every scenario")
    return 0


if __name__ == "__main__":
    sys.exit(main())
