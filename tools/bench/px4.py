"""PX4 SITL flying the FireFly through `sfly bridge` (issue 20), measured.

    python -m tools.bench.px4 --px4 PX4-Autopilot/build/px4_sitl_default [--case CASE ...]
                              [--out DIR] [--json] [--speed 0]

Each case (`tools.px4sitl`: hover on motion capture and on GPS, a mission, motor 1 stopped by
PX4's failure injection, motor 1 cut in the physics) runs PX4 and the bridge anew; `rotor-ours`
flies our FCU through the same hover and cut. Prints a table (or, with --json, one JSON object
a line). PX4's ports are fixed: one run at a time on a host (tests/test_px4.py runs each case
in a network namespace of its own).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path


def main(argv=None) -> int:
    from tools.px4sitl import CASES, Px4Error, rotor_ours, run_case
    ap = argparse.ArgumentParser(prog="python -m tools.bench.px4", description=__doc__.splitlines()[0])
    ap.add_argument("--px4", default=os.environ.get("PX4_SITL_DIR"), help="PX4 SITL build (default $PX4_SITL_DIR)")
    ap.add_argument("--case", action="append", choices=CASES + ("rotor-ours",),
                    help="a case (repeatable; default all, and rotor-ours)")
    ap.add_argument("--out", help="where the runs go (default: a temporary folder)")
    ap.add_argument("--speed", type=float, default=0.0, help="the bridge's pace (0: lockstep as fast as it goes)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    root = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="sfly-bench-px4-"))
    rows = []
    for case in a.case or list(CASES) + ["rotor-ours"]:
        try:
            r = rotor_ours() if case == "rotor-ours" else run_case(a.px4, root / case, case, speed=a.speed)
        except Px4Error as exc:
            print(f"px4 bench: {case}: {exc}", file=sys.stderr)
            return 1
        rows.append(r)
        if a.json:
            print(json.dumps(r), flush=True)
    if not a.json:
        keys = ("hover_height_rms_m", "hover_xy_rms_m", "worst_tilt_deg", "height_loss_m", "xy_drift_m",
                "airborne_at_land_s", "corner_miss_m", "mission_s")
        for r in rows:
            figs = ", ".join(f"{k} {_fmt(r[k])}" for k in keys if k in r)
            print(f"{r['case']:12} {figs}")
        print(f"runs in {root}")
    return 0


def _fmt(v):
    if isinstance(v, list):
        return "[" + " ".join(f"{x:.2f}" for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


if __name__ == "__main__":
    raise SystemExit(main())
