"""Killed processes: `kill -9` of a run's process at a random moment, then its run folder checked
as its users read it (tools.runcheck: tlogs by pymavlink, TUM by evo, EuRoC by our reader and
evo, run.rrd by `rerun rrd verify`, JSON, YAML, PNG), and the folder must not look complete
(no manifest.json). The parameter store under the state root is killed in the middle of a
stream of PARAM_SETs and must load, holding a value that was set.

    python -m tools.bench.kill [--kills 10] [--seed 1] [--jobs sim,bridge,autopilot,fly,record,params]

Each kill waits until the run has written something (its first file), then a seeded random
delay within the job's window, so the kill lands anywhere from start-up to the end of the run.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.links import free_port
from tools.procs import stop

ROOT = Path(__file__).resolve().parents[2]
SFLY = [sys.executable, "-m", "tools.cli"]
ENV = dict(os.environ, PYTHONUNBUFFERED="1", RERUN_ANALYTICS="0")
SETTLE_S = 60.0            # at most this long for a job to write its first file


@dataclass
class KillResult:
    job: str
    delay_s: float                   # after the first file appeared
    folder_complete: bool            # must be False: the run was killed
    files: int
    unreadable: list[str] = field(default_factory=list)
    records: dict = field(default_factory=dict)
    exited_first: bool = False       # the process ended before the kill (the window was too long)
    note: str = ""

    @property
    def ok(self) -> bool:
        return not self.folder_complete and not self.unreadable and not self.exited_first


def _spawn(args: list[str], log: Path) -> subprocess.Popen:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:        # the child has its own copy of the descriptor
        return subprocess.Popen(SFLY + args, cwd=ROOT, env=ENV, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)


def _first_file(folder: Path) -> bool:
    return folder.is_dir() and any(p.is_file() and p.stat().st_size > 0 for p in folder.rglob("*"))


def _reap(*procs: subprocess.Popen) -> None:
    for p in procs:
        stop(p, signal.SIGTERM, 20.0)


def _wait_first_file(folder: Path, procs) -> bool:
    deadline = time.monotonic() + SETTLE_S
    while time.monotonic() < deadline:
        if _first_file(folder):
            return True
        if any(p.poll() is not None for p in procs):
            return False
        time.sleep(0.02)
    return False


# jobs: (command lines for a run folder, which process is killed, the window of the kill in s)
def _job_sim(out: Path, tmp: Path):
    return [["sim", "--gcs", "none", "--speed", "0", "--duration", "90", "--state-root", "none", "--out", str(out)]], 0, 8.0


def _job_fly(out: Path, tmp: Path):
    return [["fly", "--nav", "mocap", "--out", str(out)]], 0, 8.0


def _job_record(out: Path, tmp: Path):
    return [["record", "--short", "--no-vo", "--out", str(out)]], 0, 20.0


def _pair(out: Path, tmp: Path):
    port = free_port()
    bridge = ["bridge", "--autopilot", f"tcpin:127.0.0.1:{port}", "--speed", "0", "--duration", "90",
              "--out", str(out / "bridge")]
    autopilot = ["autopilot", "--sim", f"tcp:127.0.0.1:{port}", "--fly-plan", "--state-root", "none",
                 "--gcs", f"udpout:127.0.0.1:{free_port(2)}", "--out", str(out / "autopilot")]
    return [bridge, autopilot]


def _job_bridge(out: Path, tmp: Path):
    return _pair(out, tmp), 0, 8.0


def _job_autopilot(out: Path, tmp: Path):
    return _pair(out, tmp), 1, 8.0


JOBS = {"sim": _job_sim, "bridge": _job_bridge, "autopilot": _job_autopilot, "fly": _job_fly,
        "record": _job_record}


def kill_once(job: str, tmp: Path, rng: random.Random) -> KillResult:
    from tools.runcheck import check_folder
    out = tmp / "run"
    cmds, victim, window_s = JOBS[job](out, tmp)
    procs = []
    for i, c in enumerate(cmds):
        procs.append(_spawn(c, tmp / f"proc{i}.log"))
        if i == 0 and len(cmds) > 1:
            time.sleep(0.5)                     # the bridge listening before the autopilot connects
    watched = out / "autopilot" if job == "autopilot" else (out / "bridge" if job == "bridge" else out)
    try:
        if not _wait_first_file(watched, procs):
            logs = " | ".join((tmp / f"proc{i}.log").read_text()[-300:] for i in range(len(cmds)))
            return KillResult(job, 0.0, False, 0, exited_first=True, note=f"no file written: {logs}")
        delay = rng.uniform(0.0, window_s)
        time.sleep(delay)
        p = procs[victim]
        exited = p.poll() is not None
        if not exited:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
    finally:
        _reap(*procs)
    folder = watched
    r = check_folder(folder)
    return KillResult(job, round(delay, 3), r.complete, len(r.files),
                      [f"{c.path}: {c.error}" for c in r.files if not c.ok],
                      {c.path: c.records for c in r.files if c.records is not None}, exited_first=exited)


# ---------------------------------------------------------------------------------- parameters
def kill_params_once(tmp: Path, rng: random.Random) -> KillResult:
    """`sfly sim` with a state root and a GCS streaming PARAM_SETs; killed mid-stream."""
    from pymavlink import mavutil
    from autopilot.params import ParamStore
    port = free_port(2)
    root = tmp / "state"
    p = _spawn(["sim", "--gcs", f"udpin:127.0.0.1:{port}", "--state-root", str(root), "--duration", "120"],
               tmp / "sim.log")
    sent: list[float] = []
    delay = rng.uniform(0.5, 4.0)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        t_end = time.monotonic() + SETTLE_S
        hb = None
        while hb is None and time.monotonic() < t_end and p.poll() is None:
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if hb is None:
            return KillResult("params", 0.0, False, 0, exited_first=True,
                              note="no HEARTBEAT: " + (tmp / "sim.log").read_text()[-300:])
        t_kill = time.monotonic() + delay
        k = 0
        while time.monotonic() < t_kill:
            v = 1.0 + (k % 97) * 0.01
            gcs.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", v, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            sent.append(v)
            k += 1
            gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.01)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        gcs.close()
        _reap(p)
    path = root / "vehicle1" / "params.json"
    bad = []
    value = None
    try:
        json.loads(path.read_text())
        store = ParamStore(path=path)
        value = store.get("MPC_XY_VEL_MAX")
        if store._corrupt:                      # noqa: SLF001 (the store's own verdict)
            bad.append("params.json: the store found it corrupt")
        if not any(abs(value - s) < 1e-6 for s in sent):
            bad.append(f"params.json: MPC_XY_VEL_MAX = {value}, never sent")
    except (OSError, ValueError) as exc:
        bad.append(f"params.json: {exc}")
    leftovers = [q.name for q in path.parent.glob("*.tmp")] if path.parent.is_dir() else []
    return KillResult("params", round(delay, 3), False, 1, bad, {"param_sets": len(sent), "value": value,
                                                                "tmp_files_left": len(leftovers)})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.kill", description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=10, help="kills per job (default 10)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", default=",".join([*JOBS, "params"]))
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    jobs = args.jobs.split(",")
    unknown = [j for j in jobs if j not in JOBS and j != "params"]
    if unknown:
        ap.error(f"unknown job {unknown[0]!r} (jobs: {', '.join([*JOBS, 'params'])})")
    print(f"{'job':10s} kills  ok  folder left complete  unreadable files  ended before the kill   files read  "
          f"delays s")
    failed = 0
    for job in jobs:
        results = []
        for _ in range(args.kills):
            with tempfile.TemporaryDirectory(prefix=f"sfly-kill-{job}-") as d:
                r = kill_params_once(Path(d), rng) if job == "params" else kill_once(job, Path(d), rng)
            results.append(r)
            for u in r.unreadable:
                print(f"  {job}: after {r.delay_s:.2f} s: {u}")
            if r.note:
                print(f"  {job}: {r.note}")
        ok = sum(r.ok for r in results)
        failed += len(results) - ok
        delays = sorted(r.delay_s for r in results)
        print(f"{job:10s} {len(results):5d} {ok:3d} {sum(r.folder_complete for r in results):21d} "
              f"{sum(len(r.unreadable) for r in results):17d} {sum(r.exited_first for r in results):22d} "
              f"{sum(r.files for r in results):12d}  {delays[0]:.2f}..{delays[-1]:.2f}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
