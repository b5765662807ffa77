"""Where `sfly record --vehicles N`'s time goes: a short team recording, timed by stage.

    python -m tools.bench.record [--vehicles 3] [--duration 30] [--workers N] [--short] [--seed 1] [--keep DIR]

Records the default team survey cut to `--duration` simulated seconds per vehicle (the take-off
and the first lanes: the views and heights of the real run), or with `--short` the short survey
of the test fixture, into a temporary folder, each vehicle in its own process as `sfly record`
does, and prints per vehicle and in total:

- wall time, and the CPU time of its loop (every thread of its process);
- the stages, wall and CPU seconds, per simulated second and per cam0 frame: render (ray casting),
  sensor (exposure, saturation, noise), VO (the onboard VO, its keyframes' extra ORB corners and
  records), physics + FCU (JSBSim, the bridge and the autopilot at 1 kHz: the simulation step
  less the cameras and their sinks), write (the hand-over to the EuRoC writer's queue, and its
  close), rrd (run.rrd), encode (PNG encoding on the writer's thread, overlapping the rest);
- what a full default recording (3 vehicles, `--flight` seconds each, 180 s of survey + take-off)
  would take on an idle machine with this machine's cores: the vehicles' CPU per simulated
  second times their simulated time, shared over the cores (never less than one vehicle alone);
- the data written per vehicle and per simulated second.

The machine may be shared with other jobs: the CPU times say what a stage costs, the wall
times what it took here and now.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

STAGES = ("render", "sensor", "vo", "physics_fcu", "write", "rrd", "encode (writer thread)")


def _size(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def main(argv=None) -> int:
    from companion.survey import TEAM_SHORT, TeamSurvey
    from tools.record import TEAM_START_S, record_team

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds per vehicle (default 30)")
    ap.add_argument("--workers", type=int, help="vehicle processes at once (default: one per vehicle)")
    ap.add_argument("--short", action="store_true", help="the short survey (the test fixture's), to its end")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--flight", type=float, default=TEAM_START_S + 180.0 + 1.5,
                    help="simulated seconds per vehicle of the full recording, for the estimate")
    ap.add_argument("--keep", help="record into this folder and keep it (default: a temporary one, removed)")
    args = ap.parse_args(argv)

    tmp = None
    if args.keep:
        out = Path(args.keep)
    else:
        tmp = tempfile.mkdtemp(prefix="sfly-bench-record-")
        out = Path(tmp) / "rec"
    try:
        t0, c0 = time.monotonic(), os.times()
        r = record_team(out, seed=args.seed, vehicles=args.vehicles, workers=args.workers,
                        duration_s=None if args.short else args.duration,
                        survey=TEAM_SHORT if args.short else TeamSurvey())
        wall = time.monotonic() - t0
        c1 = os.times()
        child_cpu = (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system)
        cores = os.cpu_count() or 1
        print(f"{args.vehicles} vehicles, {r['workers']} processes at once, {r['render_threads']} render thread(s) "
              f"each, {cores} cores; wall {wall:.1f} s, CPU of the vehicles' processes {child_cpu:.1f} s "
              f"(load average now {os.getloadavg()[0]:.1f})")
        total = {k: [0.0, 0.0] for k in STAGES}
        sim_total = frames_total = cpu_total = 0.0
        per_sim_cpu = []
        for s in r["vehicles"]:
            t = s["timing"]
            sim, frames = s["sim_time_s"], s["camera_frames"].get("cam0", 0)
            sim_total += sim
            frames_total += frames
            cpu_total += t["loop_cpu_s"]
            per_sim_cpu.append(t["loop_cpu_s"] / sim)
            size = _size(out / s["vehicle"])
            print(f"\n{s['vehicle']}: {sim:.1f} s simulated, {frames} cam0 frames, "
                  f"{sum(s['camera_frames'].values()) - frames} stereo frames, "
                  f"{s['vo']['keyframes_written'] if s['vo'] else 0} VO keyframes; set-up {t['setup_s']:.1f} s, "
                  f"loop {t['loop_s']:.1f} s wall, {t['loop_cpu_s']:.1f} s CPU "
                  f"({t['loop_cpu_s'] / sim:.2f} CPU s per simulated s); {size / 1e6:.0f} MB "
                  f"({size / 1e6 / sim:.1f} MB per simulated s)")
            print(f"  {'stage':<24s} {'wall s':>8s} {'cpu s':>8s} {'cpu/sim s':>10s} {'cpu ms/frame':>13s}")
            for k in STAGES:
                w, c = t["stages_wall_cpu_s"].get(k, (0.0, 0.0))
                total[k][0] += w
                total[k][1] += c
                print(f"  {k:<24s} {w:8.1f} {c:8.1f} {c / sim:10.3f} {1e3 * c / max(frames, 1):13.1f}")
        print(f"\nall vehicles: {sim_total:.1f} s simulated, {int(frames_total)} cam0 frames, "
              f"{cpu_total:.1f} s CPU in the loops")
        print(f"  {'stage':<24s} {'cpu s':>8s} {'share':>6s} {'cpu/sim s':>10s} {'cpu ms/frame':>13s}")
        for k in STAGES:
            c = total[k][1]
            print(f"  {k:<24s} {c:8.1f} {100 * c / cpu_total:5.0f}% {c / sim_total:10.3f} "
                  f"{1e3 * c / max(frames_total, 1):13.1f}")
        rate = cpu_total / sim_total
        full = 3 * args.flight * rate
        est = max(full / cores, args.flight * max(per_sim_cpu))
        print(f"\nestimate for the default recording (3 vehicles x {args.flight:.0f} s simulated at "
              f"{rate:.2f} CPU s per simulated s, + ~10 s of set-up): {full:.0f} s of CPU, "
              f"{est + 10:.0f} s wall on {cores} idle cores (target 900 s)")
        size = _size(out)
        print(f"data: {size / 1e6:.0f} MB for {sim_total:.0f} simulated s ({size / 1e6 / sim_total:.1f} MB/s of flight): "
              f"the default recording ~{size / sim_total * 3 * args.flight / 1e9:.1f} GB")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
