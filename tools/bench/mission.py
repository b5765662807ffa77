"""The SFLY mission end to end (issue 19), measured.

    python -m tools.bench.mission [--vehicles 3] [--survey short|full] [--seed 1] [--out DIR]
                                  [--baseline] [--one-core]

Runs `sfly mission` (tools.mission) and prints: wall time and real-time factor on this
machine's cores, per-vehicle final drift (the onboard estimate in its first local frame against
the truth) with global updates, global pose error (RMS, after the one rigid alignment of the map
frame to the world, the same for every vehicle), the map's and CAO's figures, and each vehicle's
distance to its CAO pose when the landing was commanded.

`--baseline` runs the same mission again without the ground station (each vehicle on its VO and
filter alone: it explores, holds, lands) and prints the drift without global updates beside.
`--one-core` runs it again with every process on one core (sched_setaffinity, inherited by the
vehicles' and the ground station's processes): the cores' share, the mission's wall time on all
cores against one. (Running the vehicles one after the other is not an option: their clocks meet
at the ground station, which waits for every vehicle.)
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path


def _run(out: Path, o) -> dict:
    from tools.mission import run_mission
    return run_mission(out, o)


def main(argv=None) -> int:
    from tools.mission import MissionOptions, summary_line
    ap = argparse.ArgumentParser(prog="python -m tools.bench.mission", description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--survey", default="short")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", help="where the runs go (default: a temporary folder)")
    ap.add_argument("--baseline", action="store_true", help="also the mission without the ground station")
    ap.add_argument("--one-core", action="store_true", help="also with every process on one core")
    ap.add_argument("--processes-per-vehicle", type=int, default=1,
                    help="1 (default): each vehicle in one process; 2: sim half + FCU, companion; 3: bridge, FCU, companion")
    a = ap.parse_args(argv)
    root = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="sfly-bench-mission-"))
    o = MissionOptions(vehicles=a.vehicles, survey=a.survey, seed=a.seed, gcs_url=None,
                       processes_per_vehicle=a.processes_per_vehicle)
    s = _run(root / "mission", o)
    print(summary_line(s))
    print(f"wall {s['wall_time_s']:.0f} s for {s['sim_time_s']:.0f} s simulated ({s['real_time_factor']:.3f}x, "
          f"{s['vehicle_sim_seconds']:.0f} vehicle-seconds, {s['cores']} cores)")
    base = None
    if a.baseline:
        base = _run(root / "baseline", dataclasses.replace(o, ground=False))
        print(f"baseline (no ground station): wall {base['wall_time_s']:.0f} s")
    print(f"{'vehicle':8} {'drift with':>11} {'without':>8} {'global RMS':>11} {'to CAO pose':>12} "
          f"{'localised':>10} {'path m':>7} {'EKF resets':>10}")
    for name, v in sorted(s["per_vehicle"].items()):
        b = (base or {}).get("per_vehicle", {}).get(name, {})

        def f(x, scale=1.0, unit=""):
            return f"{x * scale:.2f}{unit}" if isinstance(x, (int, float)) else "-"
        print(f"{name:8} {f(v.get('final_drift_local_m')):>11} {f(b.get('final_drift_local_m')):>8} "
              f"{f(v.get('global_pose_error_rms_m')):>11} {f(v.get('cao_pose_error_m')):>12} "
              f"{str(v.get('localised')) + '/' + str(v.get('keyframes_sent')):>10} {f(v.get('path_length_m')):>7} "
              f"{str(v.get('ekf_resets')):>10}")
    print(f"global pose error RMS {s.get('global_pose_error_rms_m', float('nan')):.3f} m, "
          f"max {s.get('global_pose_error_max_m', float('nan')):.3f} m")
    m = s.get("map") or {}
    print(f"map: {m.get('keyframes')} keyframes, components {m.get('components')}, closures {m.get('closures')}, "
          f"final build {m.get('wall_s')} s")
    c = s.get("cao") or {}
    if c:
        print(f"CAO: visible {100 * c['visible_share']:.1f} % (start {100 * c['start_visible_share']:.1f} %), "
              f"J {c['J']:.4g}, {c['evaluations']} evaluations, order {c['order']}")
    if a.one_core:
        import os
        cores = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(cores)})
        try:
            one = _run(root / "one-core", o)
        finally:
            os.sched_setaffinity(0, cores)
        print(f"on one core: wall {one['wall_time_s']:.0f} s against {s['wall_time_s']:.0f} s on {len(cores)} "
              f"({one['wall_time_s'] / s['wall_time_s']:.2f}x)")
    (root / "bench.json").write_text(json.dumps({"mission": s, "baseline": base}, indent=1, default=str) + "\n")
    print(f"runs in {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
