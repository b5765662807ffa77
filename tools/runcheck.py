"""`sfly check RUN...`: is a run folder complete, and is every file in it readable?

Each file is read by the tool its users read it with: .tlog by pymavlink, .tum by evo, a EuRoC
data set by our reader (companion.euroc) and evo, run.rrd by `rerun rrd verify`, JSON, YAML and
PNG by their parsers. A folder is complete when its manifest.json (common.files, written last)
is there and every file it lists has its size. A run killed at any moment leaves a folder that
is not complete and whose files all read to their last whole record: what this checks.

    sfly check runs/a runs/b          # quiet when every folder is complete and readable
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import SflyError
from common.files import MANIFEST, is_complete


@dataclass
class FileCheck:
    path: str                       # relative to the run folder
    kind: str
    records: int | None = None      # messages, poses, rows, frames; None where it means nothing
    error: str = ""
    note: str = ""

    @property
    def ok(self) -> bool:
        return not self.error


@dataclass
class FolderCheck:
    folder: Path
    complete: bool
    why: str
    files: list[FileCheck] = field(default_factory=list)

    @property
    def readable(self) -> bool:
        return all(f.ok for f in self.files)

    def line(self) -> str:
        bad = [f for f in self.files if not f.ok]
        state = "complete" if self.complete else f"NOT complete ({self.why.removeprefix(f'{self.folder}: ')})"
        text = f"{self.folder}: {state}; {len(self.files) - len(bad)} of {len(self.files)} files readable"
        if bad:
            text += "; unreadable: " + "; ".join(f"{f.path} ({f.error})" for f in bad)
        return text


def _tlog(path: Path) -> int:
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(path), robust_parsing=False)
    n = 0
    try:
        while True:
            m = log.recv_msg()
            if m is None:
                break
            if m.get_type() != "BAD_DATA":
                n += 1
    finally:
        log.close()
    return n


def _tum(path: Path) -> int:
    from tools.recorder import read_tum
    ours = len(read_tum(path))
    if ours == 0:
        return 0                                  # a header alone (e.g. a VO that never aligned): evo has nothing to read
    from evo.tools import file_interface
    traj = file_interface.read_tum_trajectory_file(str(path))
    if traj.num_poses != ours:
        raise ValueError(f"evo reads {traj.num_poses} poses, we read {ours}")
    return ours


def _euroc(mav0: Path) -> int | str:
    from companion.euroc import GT_DIR, IMU_DIR, EurocReader
    if not any(p.is_dir() and (p.name.startswith("cam") or p.name in (IMU_DIR, GT_DIR)) for p in mav0.iterdir()):
        return "no sensor yet: the writer stopped before its first"      # nothing was recorded
    r = EurocReader(mav0)
    n = sum(1 for cam in r.cameras for _ in r.frames(cam))
    if (mav0 / "imu0").is_dir():
        n += len(r.imu_arrays()[0])
    gt = mav0 / GT_DIR / "data.csv"
    if gt.is_file():
        rows = len(r.groundtruth_arrays()["t_ns"])
        n += rows
        if rows:
            from evo.tools import file_interface
            traj = file_interface.read_euroc_csv_trajectory(str(gt))
            if traj.num_poses != rows:
                raise ValueError(f"evo reads {traj.num_poses} ground-truth rows, we read {rows}")
    return n


def rerun_exe() -> str:
    """The rerun CLI (rerun-sdk's, beside this interpreter first)."""
    exe = shutil.which("rerun", path=os.path.dirname(sys.executable)) or shutil.which("rerun")
    if exe is None:
        raise ValueError("the rerun CLI is not installed (pip install rerun-sdk)")
    return exe


def rerun_verify(path: Path, footers: bool = True) -> str:
    """'' when `rerun rrd verify` accepts the file, else its error."""
    r = subprocess.run([rerun_exe(), "rrd", "verify", "--check-footers", str(footers).lower(), str(path)],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, RERUN_ANALYTICS="0"))
    if r.returncode == 0:
        return ""
    lines = [ln.strip() for ln in (r.stderr or r.stdout).splitlines() if ln.strip()]
    return "; ".join(lines)[:300] or "failed"


def _rrd(path: Path, complete: bool) -> str:
    """A recording's footer (its index) is written when it is closed: a complete run's must be
    there; a killed run's recording must read without it (as the viewer reads a stream)."""
    err = rerun_verify(path, footers=True)
    if not err:
        return ""
    if complete or rerun_verify(path, footers=False):
        raise ValueError(f"rerun rrd verify: {err}")
    return "no footer: never closed, read as a stream"


def _png(path: Path) -> None:
    from PIL import Image
    with Image.open(path) as im:
        im.load()


def _yaml(path: Path) -> None:
    import yaml
    yaml.safe_load(path.read_text(encoding="utf-8"))


CHECKS = {".tlog": ("tlog", _tlog), ".tum": ("TUM", _tum),
          ".json": ("JSON", lambda p: json.loads(p.read_text(encoding="utf-8")) and None),
          ".png": ("PNG", _png), ".yaml": ("YAML", _yaml)}


def check_folder(folder: Path) -> FolderCheck:
    folder = Path(folder)
    if not folder.is_dir():
        raise SflyError(f"{folder}: no such run folder")
    complete, why = is_complete(folder)
    out = FolderCheck(folder, complete, why)
    euroc = sorted(p for p in folder.rglob("mav0") if p.is_dir())
    for mav0 in euroc:
        out.files.append(_run(folder, mav0, "EuRoC", _euroc))
    for p in sorted(folder.rglob("*")):
        if not p.is_file() or p.name == MANIFEST or p.name.endswith(".tmp"):
            continue
        if any(m in p.parents for m in euroc) and p.suffix in (".png", ".yaml", ".csv"):
            continue                               # read by the EuRoC check
        if p.suffix == ".rrd":
            out.files.append(_run(folder, p, "Rerun", lambda q: _rrd(q, complete)))
            continue
        kind = CHECKS.get(p.suffix)
        if kind is not None:
            out.files.append(_run(folder, p, *kind))
    return out


def _run(folder: Path, p: Path, kind: str, fn) -> FileCheck:
    c = FileCheck(p.relative_to(folder).as_posix(), kind)
    try:
        n = fn(p)
        c.records = n if isinstance(n, int) and not isinstance(n, bool) else None
        c.note = n if isinstance(n, str) else ""
    except Exception as exc:                      # noqa: BLE001 (what a reader raises is the finding)
        c.error = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
    return c


def cmd_check(args) -> int:
    worst = 0
    for f in args.folders:
        r = check_folder(Path(f))
        if not (r.complete and r.readable) or args.files:
            print(r.line())
        if args.files:
            for c in r.files:
                n = "" if c.records is None else f" {c.records} records"
                note = f" ({c.note})" if c.note else ""
                print(f"  {c.path}: {c.kind}{n}{note}{'' if c.ok else ' UNREADABLE: ' + c.error}")
        worst = max(worst, 0 if r.complete and r.readable else (1 if r.readable else 2))
    return worst


def register(sub) -> None:
    p = sub.add_parser("check", help="is a run folder complete (its manifest.json) and is every file readable",
                       description=__doc__.split("\n\n")[0] + " Exit 0: complete and readable; 1: readable "
                                   "but not complete (a run that did not finish); 2: a file does not read.")
    p.add_argument("folders", nargs="+", help="run folders")
    p.add_argument("--files", action="store_true", help="a line per folder and per file, also when all is well")
    p.set_defaults(func=cmd_check)
