"""Vision-in-the-loop flight: the real-time factor of the whole closed loop (physics, FCU,
rendering cam0, VO, EKF, NMPC, all in one thread as `sfly fly --nav vision` runs them) and the
per-call costs of the VO (one frame), the EKF propagation (one IMU sample) and the EKF update
(one VO pose, with the re-propagation of the samples after its stamp) inside that loop.

    python -m tools.bench.vision_flight [--trajectory short|loops] [--seed 1] [--budget-ms 10]
                                        [--one-core] [--out DIR]
    python -m tools.bench.vision_flight --realtime [--serial] [--trajectory loops] [--out DIR]

The wall time of the loop is split into what the parts took (render, VO, EKF, NMPC) and the
rest (bridge, FCU, MAVLink, the other nodes). Per-call figures are wall time in the loop;
the VO's CPU time of the process is printed beside it (other load on the machine inflates
the wall figures, not the CPU ones). `--one-core` pins the process to one CPU (the renderer's
threads included), the companion's budget on the paper's single onboard core.

`--realtime` flies the loop as the hardware would (tools.realtime_flight): the bridge, the FCU
and the companion in three processes on the wall clock, joined by the HIL link (TCP, or with
`--serial` a virtual serial pair at 921,600 baud), the companion's MAVLink link and the frame
link, and prints the share of HIL exchanges and of frames on time (targets 99.9 % and 99 %),
the worst delays, and the navigation and tracking figures. Default there: `loops` (5 minutes).
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np


def _stats(xs, k: float) -> str:
    if not len(xs):
        return "-"
    a = np.asarray(xs, dtype=float) * k
    return f"{a.mean():8.2f} {np.median(a):8.2f} {np.percentile(a, 99):8.2f} {a.max():8.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.vision_flight", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trajectory", help="short (24 m, ~40 s; the default) or loops (372 m, ~280 s; the default "
                    "with --realtime)")
    ap.add_argument("--realtime", action="store_true", help="three processes on the wall clock (see above)")
    ap.add_argument("--serial", action="store_true", help="--realtime: the HIL link over a virtual serial pair")
    ap.add_argument("--duration", type=float, help="--realtime: stop at this simulated time, s")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--budget-ms", type=float, default=10.0, help="NMPC budget before the PID flies the step")
    ap.add_argument("--one-core", action="store_true", help="pin the process to one CPU")
    ap.add_argument("--out", help="keep the run folder here (default: none written)")
    args = ap.parse_args(argv)
    if args.realtime:
        return _realtime(args)
    args.trajectory = args.trajectory or "short"
    if args.one_core and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        try:
            import numba
            numba.set_num_threads(1)
        except Exception:                       # numba's threading layer may be fixed already
            pass
    import logging
    logging.basicConfig(level=logging.ERROR)
    from tools.fly import FlyOptions, run_flight

    c0 = time.process_time()
    f = run_flight(Path(args.out) if args.out else None,
                   FlyOptions(nav="vision", trajectory=args.trajectory, seed=args.seed, budget_ms=args.budget_ms))
    cpu_s = time.process_time() - c0
    r = f.results
    st = f.nav_node.stats
    v = f.sim.vehicles[0]
    wall = r["wall_time_s"]
    sim_s = r["sim_time_s"]
    render = v.cameras.render_s if v.cameras is not None else 0.0
    vo = float(np.sum(st.vo_wall_s))
    prop = float(np.sum(st.propagate_wall_s))
    upd = float(np.sum(st.update_wall_s))
    ctl = float(np.sum(getattr(f.node.controller, "solve_times_s", []) or []))
    rest = wall - render - vo - prop - upd - ctl
    print(f"vision flight '{args.trajectory}': {sim_s:.1f} s simulated in {wall:.1f} s wall "
          f"(real-time factor {sim_s / wall:.2f}; process CPU {cpu_s:.1f} s), cores {os.cpu_count()}"
          f"{', pinned to one' if args.one_core else ''}")
    print(f"  frames {st.frames_processed} ({st.frames_processed / max(sim_s, 1e-9):.1f}/s), IMU samples "
          f"{st.imu_samples} ({st.imu_samples / max(sim_s, 1e-9):.0f}/s), VO poses to the EKF {len(st.update_wall_s)}")
    print("  wall time of the loop by part:")
    for name, s in (("render cam0 (bridge)", render), ("VO", vo), ("EKF propagate", prop), ("EKF update", upd),
                    ("NMPC / PID", ctl), ("rest (physics, FCU, MAVLink)", rest)):
        print(f"    {name:30s} {s:8.1f} s  {100 * s / wall:5.1f} %  ({s / max(sim_s, 1e-9):.3f} s per simulated s)")
    print("  per call (wall)                  mean   median      p99      max")
    print(f"    VO frame (ms)              {_stats(st.vo_wall_s, 1e3)}")
    print(f"    VO frame CPU (ms)          {_stats(st.vo_cpu_s, 1e3)}")
    print(f"    EKF propagate (us)         {_stats(st.propagate_wall_s, 1e6)}")
    print(f"    EKF update (us)            {_stats(st.update_wall_s, 1e6)}")
    nav = r.get("navigation", {})
    if "final_drift_m" in nav:
        print(f"  navigation: final drift {nav['final_drift_m']:.3f} m over {nav['path_length_m']:.0f} m, "
              f"RMS ATE {nav['ate_rmse_m']:.3f} m, scale error {nav.get('scale_error_final_pct', float('nan')):+.2f} %, "
              f"VO lost {nav['vo_losses']} times")
    return 0


def _realtime(args) -> int:
    import json
    import tempfile
    from tools import realtime_flight
    traj = args.trajectory or "loops"
    with tempfile.TemporaryDirectory(prefix="sfly-rt-") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        r = realtime_flight.run(out, trajectory=traj, seed=args.seed, duration_s=args.duration, serial=args.serial)
    print(realtime_flight.summary_line(r))
    print(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
