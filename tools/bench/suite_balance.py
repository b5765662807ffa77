"""How the default suite's time falls on its workers: `python -m tools.bench.suite_balance FILE`
over the JSON lines `SFLY_TEST_TIMES=FILE python -m pytest ...` writes (tests/conftest.py).

Prints each worker's busy time and span, the xdist groups' totals and the slowest tests, so that
the suite's wall time can be told apart from its work (a pinned group on one worker, or work)."""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("times", type=Path, help="the SFLY_TEST_TIMES file")
    ap.add_argument("--top", type=int, default=20)
    a = ap.parse_args(argv)
    rows = [json.loads(line) for line in a.times.read_text().splitlines() if line.strip()]
    if any(r["worker"] != "main" for r in rows):   # (files written before the controller's copies were left out)
        rows = [r for r in rows if r["worker"] != "main"]
    if not rows:
        print(f"{a.times}: no rows")
        return 1
    busy, first, last = defaultdict(float), {}, {}
    per_test = defaultdict(float)
    per_module = defaultdict(float)
    worker_of = {}
    for r in rows:
        w = r["worker"]
        busy[w] += r["s"]
        first[w] = min(first.get(w, r["start"]), r["start"])
        last[w] = max(last.get(w, 0.0), r["start"] + r["s"])
        per_test[r["test"]] += r["s"]
        per_module[r["test"].split("::")[0]] += r["s"]
        worker_of[r["test"]] = w
    t0 = min(first.values())
    print(f"{len(per_test)} tests, {sum(busy.values()):.0f} s of work, wall {max(last.values()) - t0:.0f} s")
    for w in sorted(busy):
        print(f"  {w}: busy {busy[w]:.0f} s, from {first[w] - t0:.0f} s to {last[w] - t0:.0f} s")
    print("modules (work, worker):")
    mods = sorted(per_module.items(), key=lambda kv: -kv[1])
    for m, s in mods[:a.top]:
        ws = sorted({worker_of[t] for t in per_test if t.startswith(m + "::")})
        print(f"  {s:7.0f} s  {m}  {','.join(ws)}")
    print("tests:")
    for t, s in sorted(per_test.items(), key=lambda kv: -kv[1])[:a.top]:
        print(f"  {s:7.0f} s  {t}  {worker_of[t]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
