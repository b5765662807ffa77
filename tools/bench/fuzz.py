"""The fuzzing of issue 21 at length (tests/test_fuzz.py runs the same checks for ~30 s):

    python -m tools.bench.fuzz [--frames 1000000] [--seconds 20] [--seed 0]

Every parser of outside bytes (tools/fuzzing.py: MAVLink with signing off and on, the frame link,
the ground link and its payloads, scenario TOML, EuRoC folders, parameter files, mission files) on
seeded inputs for --seconds of wall time each, then the vehicle link for --frames fuzzed frames
with signing off and --frames with it on, half of them in hostile streams (no intact frame).

Prints per parser the inputs run, how many it refused (an error raised, a frame counted and
dropped), the exceptions that escaped it and the properties that failed (0 of each expected), the
slowest call and the time; its counters summed; for the vehicle link the state check: streams whose
vehicle ended in the state the good messages alone gave (armed, mode, parameters, missions, key).
"""
from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path
from random import Random

from tools import fuzzing

STREAM_FRAMES = 1000           # frames of one vehicle-link stream


def checks(folder: Path) -> list[tuple[str, object]]:
    """(name, check(rng) -> Tally) for every parser, each one input batch of the size the tests use."""
    return [
        ("MAVLink signing off", lambda r: fuzzing.check_mavlink(r, r.randint(1, 60), signing=False)),
        ("MAVLink signing on", lambda r: fuzzing.check_mavlink(r, r.randint(1, 60), signing=True)),
        ("frame link", lambda r: fuzzing.check_framelink(r, r.randint(1, 40))),
        ("ground link", lambda r: fuzzing.check_groundlink(r, r.randint(1, 30))),
        ("ground-link payloads", lambda r: fuzzing.check_ground_payloads(r, 20)),
        ("scenario TOML", lambda r: fuzzing.check_scenarios(r, 20, folder)),
        ("EuRoC folders", lambda r: fuzzing.check_euroc(r, 1, folder)),
        ("parameter files", lambda r: fuzzing.check_params(r, 20, folder)),
        ("mission files", lambda r: fuzzing.check_missions(r, 20, folder)),
    ]


class Run:
    """One parser's figures over many seeds: its Tally, escaped exceptions and failed properties."""

    def __init__(self, name: str):
        self.tally = fuzzing.Tally(name)
        self.escaped: dict[str, int] = {}
        self.failed: dict[str, int] = {}
        self.first: dict[str, str] = {}
        self.seconds = 0.0
        self.batches = 0

    def once(self, check, seed: int) -> None:
        self.batches += 1
        t0 = time.perf_counter()
        try:
            self.tally.merge(check(Random(seed)))
        except fuzzing.PropertyFailed as exc:
            self._note(self.failed, str(exc)[:100], f"seed {seed}: {exc}")
        except Exception as exc:                                 # noqa: BLE001 (what escaped is the finding)
            where = traceback.extract_tb(exc.__traceback__)[-1]
            self._note(self.escaped, f"{type(exc).__name__} at {Path(where.filename).name}:{where.lineno}",
                       f"seed {seed}: {type(exc).__name__}: {exc}")
        self.seconds += time.perf_counter() - t0

    def _note(self, where: dict, key: str, text: str) -> None:
        where[key] = where.get(key, 0) + 1
        self.first.setdefault(key, text[:300])

    def row(self) -> str:
        t = self.tally
        return (f"{t.name:22s} {t.inputs:9d} {t.refused:9d} {sum(self.escaped.values()):8d} "
                f"{sum(self.failed.values()):7d} {1e3 * t.worst_call_s:9.1f} {self.seconds:8.1f}")

    def details(self) -> list[str]:
        counters = sorted(self.tally.counters.items())
        out = ["    " + ", ".join(f"{k} {v}" for k, v in counters)] if counters else []
        out += [f"    {n} x {k}: {self.first[k]}" for k, n in {**self.escaped, **self.failed}.items()]
        return out


HEADER = f"{'parser':22s} {'inputs':>9s} {'refused':>9s} {'escaped':>8s} {'failed':>7s} {'worst ms':>9s} {'s':>8s}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000, help="vehicle-link frames per signing mode")
    ap.add_argument("--seconds", type=float, default=20.0, help="wall time per parser")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    a = ap.parse_args(argv)
    logging.disable(logging.CRITICAL)                            # the parsers log every refusal
    warnings.simplefilter("ignore")                              # numpy's overflow warnings on absurd waypoints
    folder = Path(tempfile.mkdtemp(prefix="sfly-fuzz-"))
    runs = []
    try:
        print(HEADER)
        for name, check in checks(folder):
            run = Run(name)
            seed = a.seed
            while run.seconds < a.seconds:
                run.once(check, seed)
                seed += 1
            runs.append(run)
            print(run.row(), *run.details(), sep="\n", flush=True)
        for signing in (False, True):
            run = Run(f"vehicle link {'signed' if signing else 'unsigned'}")
            seed = a.seed
            while run.tally.inputs < a.frames and run.batches < 2 * a.frames // STREAM_FRAMES + 2:
                root = Path(tempfile.mkdtemp(dir=folder))
                run.once(lambda r, root=root, hostile=bool(seed % 2): fuzzing.check_vehicle_link(
                    r, STREAM_FRAMES, signing=signing, state_root=root, hostile=hostile), seed)
                shutil.rmtree(root)
                seed += 1
            runs.append(run)
            good = run.batches - sum(run.escaped.values()) - sum(run.failed.values())
            print(run.row(), *run.details(), sep="\n")
            c = run.tally.counters
            print(f"    state check: {good} of {run.batches} streams ended in the state the good messages alone "
                  f"gave; the state changed in {c.get('changed', 0)} of them, {c.get('hostile_changed', 0)} of the "
                  f"{c.get('hostile', 0)} hostile ones (every frame damaged within its CRC)", flush=True)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    bad = sum(sum(r.escaped.values()) + sum(r.failed.values()) for r in runs)
    print(f"{sum(r.tally.inputs for r in runs)} inputs, {bad} exceptions escaped or properties failed")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
