"""`sfly campaign FILE --out DIR [--workers N] [--scheduler ADDRESS]`: many seeded runs at once,
on this machine or a Dask cluster, with statistics.

FILE (TOML) names a job (an sfly sub-command) and a matrix of cells over its options, scenario
keys and parameters; every cell is an ordinary run folder, DIR/runs/<cell>/, made by its own
process on a Dask worker (an embedded LocalCluster by default, or the scheduler at ADDRESS).
Stages with files between them:

    plan     FILE -> DIR/campaign.json (the campaign as read, its cells, a digest) and
             DIR/scenarios/<cell>.toml for cells that change scenario keys or parameters
    run      each cell -> DIR/runs/<cell>/ (its manifest.json says it is complete; a cell whose
             folder is complete is not run again) and DIR/runs/<cell>.log, DIR/cells/<cell>.json
             (exit code, wall time, the command)
    collect  -> DIR/results.csv (one row a cell: its matrix values, its outcome, every number of
             its run's summary) and DIR/results.parquet when pyarrow is there
    report   -> DIR/report.html (statistics per figure, plots over the matrix), self-contained

The campaign file (docs/campaigns.md has it all):

    job = "sim"                                   # sim, fly, record, cao, map, mission
    args = ["--vehicles", "1", "--duration", "20"]
    timeout_s = 1800                              # a cell running longer is stopped, recorded as such
    scenario = "base.toml"                        # the scenario scenario.* and param.* keys change
    figures = ["v1.max_altitude_m"]               # plotted in the report (default: the first that vary)
    [matrix]                                      # the product of these lists
    seed = [1, 2, 3, 4]                           # an option of the job: --seed 1 ...
    "scenario.hil_rate_hz" = [250, 1000]          # a scenario key
    "param.MPC_XY_VEL_MAX" = [4.0, 8.0]           # a parameter (the scenario's [params])
    [[cells]]                                     # and explicit cells, each a table of the same keys
    seed = 9
"""
from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import itertools
import json
import logging
import math
import os
import re
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from common.errors import SflyError
from common.files import atomic_write, is_complete

log = logging.getLogger(__name__)

JOBS = ("sim", "fly", "record", "cao", "map", "mission")
FORMAT = "sfly-campaign/1"
KNOWN_KEYS = {"job", "args", "matrix", "cells", "timeout_s", "scenario", "figures", "name"}
WALL_FIGURES = re.compile(r"(^|\.)(wall|real_time|render_wall|seconds|timing|rtf|encode|cpu)", re.I)


class CampaignError(SflyError):
    pass


@dataclass(frozen=True)
class Cell:
    index: int
    values: dict                     # matrix key -> value, in the campaign's key order

    @property
    def name(self) -> str:
        parts = [f"{_short(k)}-{_token(v)}" for k, v in self.values.items()]
        return f"{self.index:03d}" + ("_" + "_".join(parts) if parts else "")


@dataclass
class Campaign:
    file: Path
    job: str
    args: list[str]
    keys: list[str]
    cells: list[Cell]
    timeout_s: float | None = None
    scenario: Path | None = None
    figures: list[str] = field(default_factory=list)
    name: str = ""
    digest: str = ""
    scenarios: dict = field(default_factory=dict)     # cell name -> the scenario TOML it runs (checked)

    def to_dict(self) -> dict:
        return {"format": FORMAT, "name": self.name, "file": str(self.file), "job": self.job, "args": self.args,
                "timeout_s": self.timeout_s, "scenario": None if self.scenario is None else str(self.scenario),
                "figures": self.figures, "keys": self.keys, "digest": self.digest,
                "cells": [{"name": c.name, "values": c.values} for c in self.cells]}


def _short(key: str) -> str:
    return key.split(".")[-1].replace("_", "")[:12]


def _token(v) -> str:
    t = json.dumps(v, sort_keys=True, separators=(",", ":")) if not isinstance(v, str) else v
    t = re.sub(r"[^A-Za-z0-9.+-]+", "", t)
    return t[:24] or "x"


# --------------------------------------------------------------------------- plan
@functools.lru_cache(maxsize=None)
def _job_options(job: str) -> dict[str, object]:
    """--option -> its argparse action, for the job's sub-command."""
    from tools.cli import build_parser
    p = build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")   # noqa: SLF001
    return {o: a for a in sub.choices[job]._actions for o in a.option_strings if o.startswith("--")}   # noqa: SLF001


def load_campaign(path: Path) -> Campaign:
    """Read and check a campaign file: a one-line CampaignError for anything wrong in it."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise CampaignError(f"campaign file {path} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CampaignError(f"campaign file {path}: {getattr(exc, 'strerror', None) or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"campaign file {path}: {exc}") from None
    where = f"campaign file {path}"
    unknown = sorted(set(data) - KNOWN_KEYS)
    if unknown:
        raise CampaignError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(KNOWN_KEYS))})")
    job = data.get("job")
    if job not in JOBS:
        raise CampaignError(f"{where}: job = {job!r}: unknown (jobs: {', '.join(JOBS)})")
    args = data.get("args", [])
    if not isinstance(args, list) or not all(isinstance(a, (str, int, float)) for a in args):
        raise CampaignError(f"{where}: args must be a list of strings")
    args = [str(a) for a in args]
    options = _job_options(job)
    for a in args:
        if a.startswith("--") and a.split("=", 1)[0] not in options:
            raise CampaignError(f"{where}: args: {a} is not an option of sfly {job}")
    if "--out" in args:
        raise CampaignError(f"{where}: args: --out is the campaign's (each cell's run folder)")
    matrix = data.get("matrix", {})
    explicit = data.get("cells", [])
    if not isinstance(matrix, dict) or not isinstance(explicit, list) or not all(isinstance(c, dict) for c in explicit):
        raise CampaignError(f"{where}: [matrix] is a table of lists and [[cells]] a list of tables")
    for k, v in matrix.items():
        if not isinstance(v, list) or not v:
            raise CampaignError(f"{where}: matrix {k} = {v!r}: a non-empty list of values")
    if not matrix and not explicit:
        raise CampaignError(f"{where}: an empty matrix (no [matrix] lists and no [[cells]]): nothing to run")
    keys = list(matrix)
    for c in explicit:
        keys += [k for k in c if k not in keys]
    scenario = data.get("scenario")
    scenario = (path.parent / scenario).resolve() if isinstance(scenario, str) else None
    if scenario is not None and not scenario.is_file():
        raise CampaignError(f"{where}: scenario {scenario} not found")
    for k in keys:
        _check_key(k, options, where, scenario is not None or "--scenario" in options)
    if any(k.startswith(("scenario.", "param.")) for k in keys) and "--scenario" in args:
        raise CampaignError(f"{where}: give the base scenario as scenario = \"FILE\", not in args, "
                            "when the matrix changes scenario keys or parameters")
    cells = [dict(zip(matrix, combo)) for combo in itertools.product(*matrix.values())] if matrix else []
    cells += [dict(c) for c in explicit]
    seen = set()
    out = []
    for i, values in enumerate(cells):
        canon = json.dumps(values, sort_keys=True)
        if canon in seen:
            raise CampaignError(f"{where}: the cell {values} is there twice")
        seen.add(canon)
        out.append(Cell(i, values))
    timeout = data.get("timeout_s")
    if timeout is not None and (not isinstance(timeout, (int, float)) or not timeout > 0):
        raise CampaignError(f"{where}: timeout_s = {timeout!r}: a positive number of seconds")
    figures = data.get("figures", [])
    if not isinstance(figures, list) or not all(isinstance(f, str) for f in figures):
        raise CampaignError(f"{where}: figures must be a list of figure names")
    c = Campaign(path, job, args, keys, out, None if timeout is None else float(timeout), scenario, figures,
                 str(data.get("name") or path.stem))
    blob = json.dumps({k: v for k, v in c.to_dict().items() if k not in ("file", "digest")}, sort_keys=True)
    scen = scenario.read_bytes() if scenario is not None else b""
    c.digest = hashlib.sha256(blob.encode() + scen).hexdigest()[:16]
    for cell in out:                                  # every scenario a cell would run, checked now
        text = _cell_scenario(c, cell)
        if text is not None:
            c.scenarios[cell.name] = text
    return c


def _check_key(key: str, options: dict, where: str, has_scenario: bool) -> None:
    if key.startswith("scenario."):
        from common.config import Scenario
        name = key.split(".", 1)[1]
        if name not in {f.name for f in dataclasses.fields(Scenario)}:
            raise CampaignError(f"{where}: matrix key {key}: {name} is not a scenario key")
        if "--scenario" not in options:
            raise CampaignError(f"{where}: matrix key {key}: this job takes no scenario")
    elif key.startswith("param."):
        from autopilot.params import DEFINITIONS
        name = key.split(".", 1)[1]
        if name not in {d.name for d in DEFINITIONS}:
            raise CampaignError(f"{where}: matrix key {key}: {name} is not a parameter")
        if "--scenario" not in options:
            raise CampaignError(f"{where}: matrix key {key}: this job takes no scenario (parameters go there)")
    else:
        opt = "--" + key.replace("_", "-")
        if opt not in options or opt in ("--out", "--help"):
            raise CampaignError(f"{where}: matrix key {key!r}: not an option of the job (--{key}), a "
                                "scenario.KEY or a param.NAME")


def _cell_scenario(c: Campaign, cell: Cell) -> str | None:
    """The scenario (TOML text) the cell runs (None: the job's own), checked by common.config."""
    keys = {k: v for k, v in cell.values.items() if k.startswith(("scenario.", "param."))}
    if not keys and c.scenario is None:
        return None
    data = tomllib.loads(c.scenario.read_text()) if c.scenario is not None else {}
    for k, v in keys.items():
        if k.startswith("scenario."):
            data[k.split(".", 1)[1]] = v
        else:
            data.setdefault("params", {})[k.split(".", 1)[1]] = v
    if c.scenario is not None:
        w = data.get("world")
        if isinstance(w, str) and w and not Path(w).is_absolute() and (c.scenario.parent / w).exists():
            data["world"] = str(c.scenario.parent / w)
    import tempfile

    import tomli_w
    from common.config import load_scenario
    try:
        text = tomli_w.dumps(data)
    except (TypeError, ValueError) as exc:
        raise CampaignError(f"cell {cell.name}: {exc}") from None
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"{cell.name}.toml"
        p.write_text(text)
        try:
            load_scenario(p)
        except SflyError as exc:
            raise CampaignError(f"cell {cell.name}: {str(exc).replace(str(p), 'its scenario')}") from None
    return text


def plan(c: Campaign, out: Path) -> None:
    """DIR/campaign.json and the cells' scenarios; refuses a folder that holds another campaign."""
    out.mkdir(parents=True, exist_ok=True)
    cj = out / "campaign.json"
    if cj.is_file():
        try:
            old = json.loads(cj.read_text())
        except (OSError, ValueError):
            raise CampaignError(f"{cj}: unreadable: not a campaign folder, choose another --out") from None
        if old.get("digest") != c.digest:
            raise CampaignError(f"{out} holds another campaign ({old.get('name')!r}, {old.get('file')}): "
                                "choose another --out")
    elif any(out.iterdir()):                  # run folders of something else: not ours to overwrite
        raise CampaignError(f"{out} is not empty and holds no campaign.json: choose another --out")
    (out / "scenarios").mkdir(exist_ok=True)
    for name, text in c.scenarios.items():
        atomic_write(out / "scenarios" / f"{name}.toml", text, fsync=False)
    atomic_write(cj, json.dumps(c.to_dict(), indent=1) + "\n", fsync=False)


def _cell_record(out: Path, cell: Cell) -> dict | None:
    p = out / "cells" / f"{cell.name}.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def cell_command(c: Campaign, cell: Cell, out: Path) -> list[str]:
    cmd = [sys.executable, "-m", "tools.cli", c.job, *c.args]
    for k, v in cell.values.items():
        if k.startswith(("scenario.", "param.")):
            continue
        opt = "--" + k.replace("_", "-")
        action = _job_options(c.job)[opt]
        if action.nargs == 0:                   # a flag: true sets it
            if v is True:
                cmd.append(opt)
            elif v is not False:
                raise CampaignError(f"cell {cell.name}: {k} = {v!r}: a flag takes true or false")
        else:
            cmd += [opt, str(v)]
    if (out / "scenarios" / f"{cell.name}.toml").is_file():
        cmd += ["--scenario", str(out / "scenarios" / f"{cell.name}.toml")]
    if "--state-root" in _job_options(c.job) and "--state-root" not in c.args:
        cmd += ["--state-root", "none"]          # no parameters carried from one cell to the next
    return cmd + ["--out", str(out / "runs" / cell.name)]


# --------------------------------------------------------------------------- run
def run_cell(cmd: list[str], folder: str, log_path: str, timeout_s: float | None, cwd: str) -> dict:
    """One cell in its own process (on a Dask worker): its exit code, wall time and last line."""
    import shutil
    import subprocess as sp
    import time as tm
    folder_p = Path(folder)
    if folder_p.exists():
        shutil.rmtree(folder_p)                 # an unfinished run of this cell: start it again
    t0, started = tm.monotonic(), tm.time()
    # one BLAS / OpenMP thread a cell: the workers are the parallelism (cells contend less, and a
    # cell's sums are the same whatever the machine's core count)
    env = dict(os.environ, PYTHONUNBUFFERED="1", RERUN_ANALYTICS="0", OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with open(log_path, "w") as logf:
        # (in the campaign's process group: a Ctrl-C of the campaign reaches the cells too)
        p = sp.Popen(cmd, cwd=cwd, stdout=logf, stderr=sp.STDOUT, env=env)
        try:
            rc = p.wait(timeout=timeout_s)
            status = "done" if rc == 0 else "failed"
        except sp.TimeoutExpired:
            p.kill()
            p.wait()
            rc, status = None, "timed out"
    wall = tm.monotonic() - t0
    lines = [ln for ln in Path(log_path).read_text(errors="replace").splitlines() if ln.strip()]
    return {"status": status, "exit_code": rc, "wall_s": round(wall, 3), "last_line": lines[-1][:300] if lines else "",
            "command": cmd, "started_unix_s": round(started, 3), "ended_unix_s": round(tm.time(), 3)}


def _client(workers: int | None, scheduler: str | None):
    import distributed
    if log.getEffectiveLevel() > logging.DEBUG:           # Dask's INFO lines are not ours to print
        for name in ("distributed", "bokeh", "tornado"):
            logging.getLogger(name).setLevel(logging.WARNING)
    if scheduler:
        try:
            return distributed.Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise CampaignError(f"cannot reach the Dask scheduler at {scheduler}: "
                                f"{' '.join(str(exc).split())[:200]}") from None
    n = workers or os.cpu_count() or 1
    # loopback only; the dashboard on a port of its own (two campaigns at once do not collide)
    cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
    return distributed.Client(cluster), cluster


def run(c: Campaign, out: Path, *, workers: int | None = None, scheduler: str | None = None,
        progress=print, progress_every_s: float = 10.0) -> dict:
    """Every cell whose run folder is not complete, on Dask; returns the counts."""
    todo, skipped = [], 0
    for cell in c.cells:
        ok, _ = is_complete(out / "runs" / cell.name)
        rec = _cell_record(out, cell)
        if ok and rec is not None and rec.get("status") == "done":
            skipped += 1
        else:
            todo.append(cell)
    counts = {"cells": len(c.cells), "skipped": skipped, "done": 0, "failed": 0, "timed out": 0}
    if not todo:
        progress(f"campaign {c.name}: all {len(c.cells)} cells complete already")
        return counts
    client, cluster = _client(workers, scheduler)        # (an unreachable scheduler: before anything is made)
    (out / "cells").mkdir(exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    import distributed
    try:
        n_workers = max(1, len(client.scheduler_info().get("workers", {})) or (workers or 1))
        futures = {}
        for cell in todo:
            cmd = cell_command(c, cell, out)
            # (in the campaign's working directory: relative paths in args mean what they mean by hand)
            f = client.submit(run_cell, cmd, str(out / "runs" / cell.name), str(out / "runs" / f"{cell.name}.log"),
                              c.timeout_s, os.getcwd(), key=f"{c.digest}-{cell.name}", pure=False)
            futures[f] = cell
        t0 = time.monotonic()
        walls: list[float] = []
        pending = set(futures)
        last_print = 0.0
        while pending:
            try:
                done, pending = distributed.wait(pending, timeout=progress_every_s, return_when="FIRST_COMPLETED")
            except TimeoutError:                 # (nothing finished within the period: a progress line)
                done = set()
            for f in done:
                cell = futures[f]
                try:
                    r = f.result()
                except Exception as exc:                # noqa: BLE001 (a worker lost: the cell failed)
                    r = {"status": "failed", "exit_code": None, "wall_s": None,
                         "last_line": f"the Dask task failed: {type(exc).__name__}: {exc}"[:300], "command": []}
                if r["status"] == "done" and not is_complete(out / "runs" / cell.name)[0]:
                    r["status"] = "failed"
                    r["last_line"] = "exit 0 but the run folder is not complete: " + r["last_line"]
                r |= {"cell": cell.name, "values": cell.values, "digest": c.digest}
                atomic_write(out / "cells" / f"{cell.name}.json", json.dumps(r, indent=1) + "\n", fsync=False)
                counts[r["status"]] += 1
                if r["wall_s"]:
                    walls.append(r["wall_s"])
                if r["status"] != "done":
                    progress(f"campaign {c.name}: cell {cell.name} {r['status']}: {r['last_line']}")
            now = time.monotonic()
            if done or now - last_print >= progress_every_s:
                last_print = now
                finished = len(todo) - len(pending)
                running = min(len(pending), n_workers)
                left = ""
                if walls and pending:
                    eta = math.ceil(len(pending) / n_workers) * (sum(walls) / len(walls))
                    left = f", about {_duration(eta)} left"
                failed = counts["failed"] + counts["timed out"]
                progress(f"campaign {c.name}: {finished + skipped} of {len(c.cells)} cells done"
                         f"{f' ({failed} failed)' if failed else ''}, {running} running{left} "
                         f"[{_duration(now - t0)}]")
    finally:
        _close(client, cluster)
    return counts


def _quiet_dask() -> None:
    """In a worker and in this process as the campaign ends: the heartbeats and comms that meet
    a scheduler already closing log ERRORs (a race of Dask's shutdown, likelier on a loaded
    machine) that say nothing about the cells, whose results are all in by then."""
    logging.getLogger("distributed").setLevel(logging.CRITICAL)


def _close(client, cluster) -> None:
    if cluster is not None:             # (a scheduler of the user's: its workers' logging is theirs)
        try:
            client.run(_quiet_dask)
        except Exception:               # noqa: BLE001 (a worker already gone: nothing to quiet)
            pass
        if log.getEffectiveLevel() > logging.DEBUG:
            _quiet_dask()
    client.close()
    if cluster is not None:
        cluster.close()


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min"


# --------------------------------------------------------------------------- collect
def run_figures(job: str, folder: Path) -> dict:
    """Every number of a run's summary, flattened to dotted names (vehicles as v1, v2, ...)."""
    def load(name):
        try:
            return json.loads((folder / name).read_text())
        except (OSError, ValueError):
            return None
    if job in ("sim", "fly"):
        cfg = load("config.json") or {}
        src = {"summary": cfg.get("summary", {})}
        if job == "fly":
            src["tracking"] = cfg.get("tracking", {})
        src = {k: v for k, v in src.items() if v}
    elif job == "record":
        src = load("record.json") or {}
    elif job == "cao":
        src = {"poses": load("poses.json") or {}, "flight": load("flight/flight.json") or {}}
    else:                                     # map, mission
        src = load("summary.json") or {}
    flat: dict[str, float] = {}
    _flatten(src, "", flat)
    if job in ("sim", "fly"):                 # the summary's own names, without the wrapper
        flat = {k.removeprefix("summary."): v for k, v in flat.items()}
    return flat


def _flatten(x, prefix: str, out: dict, depth: int = 0) -> None:
    if depth > 8:
        return
    if isinstance(x, bool):
        out[prefix] = int(x)
    elif isinstance(x, (int, float)):
        out[prefix] = float(x)
    elif isinstance(x, dict):
        for k, v in x.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), out, depth + 1)
    elif isinstance(x, list):
        if x and all(isinstance(e, dict) and "sysid" in e for e in x):
            for e in x:
                _flatten(e, f"{prefix}.v{e['sysid']}" if prefix else f"v{e['sysid']}", out, depth + 1)
        elif len(x) <= 8:
            for i, e in enumerate(x):
                _flatten(e, f"{prefix}.{i}", out, depth + 1)


def collect(c: Campaign, out: Path) -> list[dict]:
    """DIR/results.csv (and .parquet with pyarrow): a row a cell, columns in a stable order."""
    rows = []
    for cell in c.cells:
        rec = _cell_record(out, cell) or {"status": "not run"}
        row = {"cell": cell.name, **{f"matrix.{k}": _csv_value(v) for k, v in cell.values.items()},
               "status": rec.get("status"), "exit_code": rec.get("exit_code"), "cell_wall_s": rec.get("wall_s")}
        if rec.get("status") == "done":
            row |= run_figures(c.job, out / "runs" / cell.name)
        rows.append(row)
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    fixed = ["cell", *[f"matrix.{k}" for k in c.keys], "status", "exit_code", "cell_wall_s"]
    cols = fixed + sorted(k for k in cols if k not in fixed)
    text = _csv_text(rows, cols)
    atomic_write(out / "results.csv", text, fsync=False)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        pass
    else:
        table = pa.table({k: [r.get(k) for r in rows] for k in cols})
        pq.write_table(table, out / "results.parquet")
    return rows


def _csv_value(v):
    return v if isinstance(v, (int, float, str)) and not isinstance(v, bool) else json.dumps(v, sort_keys=True)


def _csv_text(rows: list[dict], cols: list[str]) -> str:
    import io
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})
    return buf.getvalue()


# --------------------------------------------------------------------------- report
def statistics(rows: list[dict], keys: list[str]) -> list[dict]:
    """Per figure over the cells that ran: n, mean, median, p95, worst (max), best (min)."""
    import numpy as np
    skip = {"cell", "status", "exit_code", *[f"matrix.{k}" for k in keys]}
    names = []
    for r in rows:
        names += [k for k in r if k not in skip and k not in names]
    out = []
    for name in sorted(names):
        vals = np.array([r[name] for r in rows if isinstance(r.get(name), (int, float)) and r.get("status") == "done"
                         and math.isfinite(r[name])], dtype=float)
        if not len(vals):
            continue
        out.append({"figure": name, "n": len(vals), "mean": float(vals.mean()), "median": float(np.median(vals)),
                    "p95": float(np.percentile(vals, 95)), "worst": float(vals.max()), "best": float(vals.min())})
    return out


def report(c: Campaign, out: Path, rows: list[dict]) -> Path:
    """DIR/report.html: the outcome of each cell, statistics per figure, plots over the matrix."""
    import base64
    import html
    import io

    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    stats = statistics(rows, c.keys)
    by_name = {s["figure"]: s for s in stats}
    plotted = [f for f in c.figures if f in by_name] or [s["figure"] for s in stats
                                                         if s["worst"] != s["best"] and not WALL_FIGURES.search(s["figure"])][:12]
    imgs = []
    done = [r for r in rows if r.get("status") == "done"]
    for name in plotted:
        for key in c.keys or ["cell"]:
            col = f"matrix.{key}" if key != "cell" else "cell"
            xs = [r.get(col) for r in done if isinstance(r.get(name), (int, float))]
            ys = [r[name] for r in done if isinstance(r.get(name), (int, float))]
            if not xs:
                continue
            fig = Figure(figsize=(5.2, 3.0))
            ax = fig.add_subplot()
            numeric = all(isinstance(x, (int, float)) for x in xs)
            if numeric:
                ax.plot(xs, ys, "o", color="tab:blue")
            else:
                labels = sorted({str(x) for x in xs})
                ax.plot([labels.index(str(x)) for x in xs], ys, "o", color="tab:blue")
                ax.set_xticks(range(len(labels)), labels, rotation=30, fontsize=7)
            ax.set_xlabel(key)
            ax.set_ylabel(name, fontsize=8)
            ax.grid(alpha=0.3)
            fig.tight_layout()
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=90)
            imgs.append((name, key, base64.b64encode(buf.getvalue()).decode()))
    esc = html.escape
    counts = {}
    for r in rows:
        counts[r.get("status")] = counts.get(r.get("status"), 0) + 1
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>campaign {esc(c.name)}</title>",
             "<style>body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse;"
             "font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}th{background:#eee}"
             "td:first-child{text-align:left}img{margin:4px}.bad{color:#b00}</style></head><body>",
             f"<h1>campaign {esc(c.name)}</h1><p>sfly {esc(c.job)} {esc(' '.join(c.args))}; "
             f"{len(rows)} cells over {esc(', '.join(c.keys) or 'no matrix')}; "
             + ", ".join(f"{v} {esc(str(k))}" for k, v in counts.items()) + f"; digest {c.digest}</p>",
             "<h2>Cells</h2><table><tr><th>cell</th>" + "".join(f"<th>{esc(k)}</th>" for k in c.keys)
             + "<th>status</th><th>wall s</th></tr>"]
    for r in rows:
        cls = "" if r.get("status") == "done" else " class='bad'"
        parts.append(f"<tr{cls}><td>{esc(r['cell'])}</td>" + "".join(f"<td>{esc(str(r.get(f'matrix.{k}')))}</td>"
                                                                  for k in c.keys)
                     + f"<td>{esc(str(r.get('status')))}</td><td>{r.get('cell_wall_s') or ''}</td></tr>")
    parts.append("</table><h2>Figures</h2><table><tr><th>figure</th><th>n</th><th>mean</th><th>median</th>"
                 "<th>p95</th><th>worst (max)</th><th>best (min)</th></tr>")
    for s in stats:
        parts.append(f"<tr><td>{esc(s['figure'])}</td><td>{s['n']}</td>" + "".join(
            f"<td>{s[k]:.6g}</td>" for k in ("mean", "median", "p95", "worst", "best")) + "</tr>")
    parts.append("</table><h2>Over the matrix</h2>")
    for name, key, b64 in imgs:
        parts.append(f"<img alt='{esc(name)} against {esc(key)}' src='data:image/png;base64,{b64}'>")
    parts.append("</body></html>\n")
    return atomic_write(out / "report.html", "".join(parts), fsync=False)


# --------------------------------------------------------------------------- command
def cmd_campaign(args) -> int:
    c = load_campaign(Path(args.file))
    out = Path(args.out).resolve()           # the cells' processes are told absolute paths
    if args.workers is not None and args.workers < 1:
        raise CampaignError(f"--workers {args.workers}: must be at least 1")
    if args.workers is not None and args.scheduler:
        raise CampaignError("--workers is for the embedded cluster; a scheduler has its own workers")
    plan(c, out)
    counts = run(c, out, workers=args.workers, scheduler=args.scheduler)
    rows = collect(c, out)
    report(c, out, rows)
    failed = counts["failed"] + counts["timed out"]
    print(f"campaign {c.name}: {len(c.cells)} cells, {counts['done']} run, {counts['skipped']} complete already"
          f"{f', {failed} failed' if failed else ''}: {out}/results.csv, {out}/report.html")
    return 1 if failed else 0


def register(sub) -> None:
    p = sub.add_parser("campaign", help="many seeded runs of one job over a matrix, on Dask (this machine or a "
                                        "cluster), with results.csv and report.html",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("file", help="campaign TOML file (docs/campaigns.md)")
    p.add_argument("--out", required=True, help="campaign folder (rerun the same command to resume)")
    p.add_argument("--workers", type=int, help="cells at once on the embedded Dask LocalCluster (default: one per core)")
    p.add_argument("--scheduler", help="address of a running Dask scheduler (tcp://HOST:8786) instead of the "
                                       "embedded cluster; its workers need this project and DIR on a shared disk")
    p.set_defaults(func=cmd_campaign)
