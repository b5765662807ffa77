"""Visual odometry: speed (frames/s on one core at 752x480, mean and worst frame) and accuracy
(evo: ATE after Sim(3) alignment, RPE translation per 10 m) on the named sequences.

    python -m tools.bench.vo [--sequences hover,slow,...] [--seed 1] [--cache DIR]

Each sequence (tools/sequences.py) is recorded with `sfly record --mono --sequence NAME` once
and kept in the cache (default ~/.cache/sfly-hil/sequences); delete it to record anew.
Speed is CPU time of the process per frame (OpenCV on one thread; image decoding not
counted), so other load on the machine does not inflate it; wall time is printed beside it.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from tools.sequences import SEQUENCES

TARGET_FPS = 100.0
TARGET_RPE_PCT = 1.0


def dataset(name: str, seed: int, cache: Path) -> Path:
    out = cache / f"{name}-seed{seed}"
    if not (out / "mav0" / "cam0" / "data.csv").is_file():
        import shutil
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "tools.cli", "record", "--mono", "--seed", str(seed), "--sequence",
                            name, "--out", str(out)], capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"recording {name} failed: {r.stderr.strip()}")
        print(f"  (recorded {name} in {time.monotonic() - t0:.0f} s)", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", default=",".join(SEQUENCES))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cache", default=os.path.expanduser("~/.cache/sfly-hil/sequences"))
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    from tools.vo import evaluate, run_vo
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    print(f"{'sequence':<14s} {'frames':>6s} {'posed':>6s} {'lost':>4s} {'reloc':>5s} {'kf':>4s} {'fps cpu':>8s} "
          f"{'fps wall':>8s} {'worst ms':>8s} {'ATE m':>7s} {'ATE %':>6s} {'RPE10m %':>9s} {'path m':>7s}")
    all_cpu = []
    for name in args.sequences.split(","):
        seq = SEQUENCES[name]
        folder = dataset(name, args.seed, cache)
        run = run_vo(folder)
        wall, cpu = np.array(run.frame_s), np.array(run.frame_cpu_s)
        all_cpu.append(cpu)
        e = evaluate(folder, run.results)
        s = run.summary
        rpe = e.get("rpe_mean_pct", float("nan"))
        print(f"{name:<14s} {s['frames']:>6d} {100 * e['posed_fraction']:>5.0f}% {s['losses']:>4d} "
              f"{s['relocalisations']:>5d} {s['keyframes']:>4d} {1 / cpu.mean():>8.0f} {1 / wall.mean():>8.0f} "
              f"{1e3 * cpu.max():>8.1f} {e.get('ate_rmse_m', float('nan')):>7.3f} "
              f"{e.get('ate_pct_of_path', float('nan')):>6.2f} {rpe:>9.2f} {e.get('path_m', 0):>7.1f}"
              f"{'' if seq.nominal else '   (failure case)'}", flush=True)
    cpu = np.concatenate(all_cpu)
    print(f"all frames: {1 / cpu.mean():.0f} frames/s on one core (target {TARGET_FPS:.0f}), p99 "
          f"{1e3 * np.percentile(cpu, 99):.1f} ms, worst {1e3 * cpu.max():.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
