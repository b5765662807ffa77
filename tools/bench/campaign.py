"""Campaign throughput: the same 8-cell campaign (`sfly sim`, one vehicle, 20 simulated seconds,
no cameras) with 1 and with 2 workers on the embedded Dask LocalCluster, and the per-cell
overhead of the scheduler and the cell's process against the run itself.

    python -m tools.bench.campaign [--cells 8] [--duration 20]

Target (issue 22): 2 workers within 10 % of twice the throughput of one on two cores. Beside it,
the machine's own ceiling: the same cells' commands as plain processes (no Dask, no campaign),
one at a time and two at a time, with the campaign's environment (one BLAS thread a cell). On a
machine whose two cores do not each keep their one-process speed with both busy (a VM's shared
caches and memory bandwidth), no scheduler can beat that ratio; the campaign's is then compared
with it.
"""
from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run(folder: Path, cells: int, duration_s: float, workers: int) -> dict:
    f = folder / f"w{workers}.toml"
    f.write_text(f'job = "sim"\nargs = ["--vehicles", "1", "--duration", "{duration_s:g}"]\n'
                 f'[matrix]\nseed = {list(range(1, cells + 1))}\n')
    out = folder / f"w{workers}"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "tools.cli", "campaign", str(f), "--out", str(out),
                        "--workers", str(workers)], cwd=ROOT, capture_output=True, text=True)
    wall = time.monotonic() - t0
    if r.returncode != 0:
        raise SystemExit(f"campaign with {workers} workers failed: {(r.stderr or r.stdout).strip()[-300:]}")
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    recs = [json.loads(p.read_text()) for p in (out / "cells").glob("*.json")]
    phase = max(r["ended_unix_s"] for r in recs) - min(r["started_unix_s"] for r in recs)
    cell = [float(x["cell_wall_s"]) for x in rows]
    own = [float(x["wall_time_s"]) for x in rows]                # the run's own loop, from its summary
    return {"workers": workers, "wall_s": wall, "cells_per_min": 60.0 * cells / wall, "phase_s": phase,
            "phase_cells_per_min": 60.0 * cells / phase,
            "cell_s": statistics.median(cell), "run_s": statistics.median(own),
            "overhead_s": statistics.median(c - o for c, o in zip(cell, own))}


def bare(folder: Path, cells: int, duration_s: float, parallel: int) -> float:
    """Cells per minute of the same commands run as plain processes, `parallel` at a time."""
    import os
    env = dict(os.environ, PYTHONUNBUFFERED="1", RERUN_ANALYTICS="0", OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmds = [[sys.executable, "-m", "tools.cli", "sim", "--vehicles", "1", "--duration", f"{duration_s:g}",
             "--seed", str(seed), "--out", str(folder / f"bare{parallel}" / str(seed)), "--state-root", "none"]
            for seed in range(1, cells + 1)]
    running: list[subprocess.Popen] = []
    t0 = time.monotonic()
    while cmds or running:
        while cmds and len(running) < parallel:
            running.append(subprocess.Popen(cmds.pop(0), cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL))
        for p in list(running):
            if p.poll() is not None:
                if p.returncode != 0:
                    raise SystemExit(f"a bare cell failed ({p.returncode}): {' '.join(p.args)}")
                running.remove(p)
        time.sleep(0.02)
    return 60.0 * cells / (time.monotonic() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.campaign", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", type=int, default=8)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per cell (default 20)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="sfly-bench-campaign-") as d:
        res = [run(Path(d), args.cells, args.duration, w) for w in (1, 2)]
        ceiling = [bare(Path(d), args.cells, args.duration, k) for k in (1, 2)]
    print(f"{args.cells} cells of sfly sim --duration {args.duration:g} (one vehicle, no cameras)")
    print("workers  wall s  cells/min  cells' phase s  cells/min in it  cell median s  its run s  overhead per cell s")
    for r in res:
        print(f"{r['workers']:7d} {r['wall_s']:7.1f} {r['cells_per_min']:10.2f} {r['phase_s']:15.1f} "
              f"{r['phase_cells_per_min']:16.2f} {r['cell_s']:14.2f} {r['run_s']:10.2f} {r['overhead_s']:20.2f}")
    ratio = res[1]["cells_per_min"] / res[0]["cells_per_min"]
    phase = res[1]["phase_cells_per_min"] / res[0]["phase_cells_per_min"]
    print(f"throughput 2 workers / 1 worker: {ratio:.2f}x end to end (the command's start, the cluster's, the "
          f"report: {res[0]['wall_s'] - res[0]['phase_s']:.1f} s either way), {phase:.2f}x while the cells run "
          f"(target at least 1.8x: within 10 % of 2x); "
          f"overhead per cell {res[0]['overhead_s']:.2f} s against its run's {res[0]['run_s']:.2f} s "
          f"(process start-up, imports, the run folder's closing, Dask)")
    top = ceiling[1] / ceiling[0]
    print(f"the machine's ceiling, the same commands as plain processes: {ceiling[0]:.2f} cells/min one at a time, "
          f"{ceiling[1]:.2f} two at a time: {top:.2f}x; the campaign's 2 workers reach {100 * ratio / top:.0f} % of it "
          f"end to end, {100 * phase / top:.0f} % while the cells run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
