"""`sfly mission`: the SFLY demonstration in one command (paper Figs. 16-20): a team of
FireFlies explores the firefighter area on vision alone, the ground station localises each of
them in one map and builds the 3-D map from their keyframes as they arrive, then places them by
CAO for surveillance; they fly there, hold, and land.

Processes and links. Each vehicle is a process of its own (the simulator half, the FCU and the
companion, joined inside it by encoded MAVLink as in every run), or with
`--processes-per-vehicle 3` three (tools.mission_vehicle: the bridge, the FCU and the companion
over the HIL link, the companion's MAVLink links and the frame link, kept in lockstep by
common.lockstep), the ground station another; they are joined only by the ground link
(groundstation.link, TCP), and each vehicle's FCU talks to a GCS on its own MAVLink link
(`--gcs`, default udpout:127.0.0.1:14550, sysid 1..N: what QGroundControl, MAVSDK or MAVProxy on
UDP 14550 sees).

One clock. Each vehicle runs in lockstep on its own simulation clock; the clocks meet at the
ground link: the ground station builds its maps over what was stamped before fixed simulation
times, waiting until every vehicle has said (HEARTBEAT) that it is past them; a vehicle applies
each global pose at its keyframe's stamp plus a fixed latency and waits for it (companion.
ground_nav), and it flies its CAO path from the due time in its PLAN, waiting for the plan at
the first due time. So no decision depends on which process ran faster, and the same seed gives
the same mission (groundstation.live).

Schedule (simulation time, every vehicle the same): take-off on vision (as `sfly fly --nav
vision`), the exploration (companion.survey.team_paths, planned clear of the structures) from
EXPLORE_START_S, the final map over everything before `explore_end_s` (the longest exploration
plus a margin), CAO's paths from `plan_due_s` = explore_end_s + `map_time_s` (the vehicles hover
over their pads while the ground station maps), each vehicle after the one before, a hold of
`hold_s` at the poses, and the landing.

Output, DIR/: mavK/ (each vehicle's run folder as `sfly fly` writes it; groundtruth.tum in the
world frame - vehicle 1's local NED -, estimate.tum in the ground station's map frame), map/ (the
mapper's formats; map/received/ holds what the ground station received, as EuRoC folders),
cao/ (poses.json, ...), summary.json.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.config import PlanStep, Scenario, SensorSwitches
from common.errors import SflyError
from common.files import atomic_write, write_manifest
from tools.procs import kill_all, stop

log = logging.getLogger(__name__)

EXPLORE_START_S = 7.0          # the offboard node takes over (as sfly fly --nav vision)
EXPLORE_MARGIN_S = 8.0         # after the longest planned exploration
SURVEYS = ("full", "short", "pads")       # pads: 5 m x 5 m round the first pad (the tests' one-vehicle mission)


VEHICLE_ROLES = ("sim", "companion", "bridge", "fcu")   # vehicle:K:ROLE (2 processes: sim, companion; 3: bridge, fcu, companion)


class MissionError(SflyError):
    """A mission that cannot be run as asked."""


@dataclass(frozen=True)
class MissionOptions:
    vehicles: int = 3
    seed: int = 1
    scenario: Scenario | None = None
    survey: str = "short"             # short: the apron round the pads (~1 min each); full: the whole area (~5 min)
    gcs_url: str | None = "udpout:127.0.0.1:14550"
    ground_listen: str = "tcpin:127.0.0.1:0"
    map_time_s: float = 30.0          # simulation time between the exploration's end and the first plan
    hold_s: float = 10.0              # at the CAO poses, every vehicle there, before the landing
    plan_speed_mps: float = 2.0       # along the paths to the CAO poses
    climb_mps: float = 0.7            # vertical speed limit in the exploration and on the CAO paths
    explore_speed_mps: float = 2.0    # the exploration's cruise (the survey's 2.5 m/s was ~1.8 flown, its climbs held it)
    build_every_s: float = 30.0
    plan_wait_s: float = 900.0        # wall time a vehicle waits for its plan at the due time
    ground: bool = True               # False: no ground station (the baseline: VO + EKF alone, hold, land)
    processes_per_vehicle: int = 1    # 1: the vehicle in one process; 2: its sim half + FCU, and its companion;
                                      # 3: its simulator half, its FCU and its companion (tools/mission_vehicle.py)
    duration_s: float | None = None   # stop every vehicle at this simulated time (None: when it has landed)


@dataclass(frozen=True)
class Schedule:
    paths: list                       # companion.survey.SurveyPath per vehicle (its local NED)
    pads_ne_m: list
    explore_s: list                   # each vehicle's planned exploration (s)
    explore_end_s: float
    plan_due_s: float
    first_build_s: float


def check_options(o: MissionOptions) -> None:
    from bridge.worldgen import TAKEOFF_NED
    if o.vehicles < 1:
        raise MissionError(f"--vehicles {o.vehicles}: at least one")
    if o.vehicles > len(TAKEOFF_NED):
        raise MissionError(f"--vehicles {o.vehicles}: the firefighter area has {len(TAKEOFF_NED)} take-off pads")
    if o.duration_s is not None and not o.duration_s > 0:
        raise MissionError(f"--duration {o.duration_s}: must be positive")
    if o.processes_per_vehicle not in (1, 2, 3):
        raise MissionError(f"--processes-per-vehicle {o.processes_per_vehicle}: 1, 2 or 3")
    if o.survey not in SURVEYS:
        raise MissionError(f"--survey {o.survey}: unknown (known: {', '.join(SURVEYS)})")
    sc = o.scenario
    if sc is not None:
        if sc.vehicles not in (1, o.vehicles) and sc.vehicles > len(TAKEOFF_NED):
            raise MissionError(f"scenario: {sc.vehicles} vehicles, but the area has {len(TAKEOFF_NED)} pads")
        if sc.world not in ("", "firefighter"):
            raise MissionError(f"scenario world {sc.world!r}: the mission flies the firefighter area")
        for f in sc.faults:
            if f.vehicle > o.vehicles:
                raise MissionError(f"scenario faults: vehicle {f.vehicle}, but the mission flies {o.vehicles}")
            if f.kind == "rotor" and f.motor > 6:
                raise MissionError(f"scenario faults: motor {f.motor}, but the FireFly has 6")
    from groundstation.link import parse_url
    parse_url(o.ground_listen, listen=True)


def schedule(o: MissionOptions) -> Schedule:
    """The mission's paths and times: a function of the options alone (every process computes the same)."""
    from bridge.worldgen import TAKEOFF_NED, scenario_world
    from companion.survey import TEAM_SHORT, ObstacleHeights, TeamSurvey, team_paths
    from tools.fly import VISION_TAKEOFF_ALT_M
    base = o.scenario or Scenario()
    pads = [tuple(map(float, TAKEOFF_NED[k])) for k in range(o.vehicles)]
    terrain = scenario_world("firefighter", o.seed, base.world_margin_m)
    survey = {"full": TeamSurvey(), "short": TEAM_SHORT,
              "pads": dataclasses.replace(TEAM_SHORT, area_n=(-2.0, 3.0), area_e=(-2.0, 3.0))}[o.survey]
    paths = team_paths(o.seed, o.vehicles, ObstacleHeights(terrain), dataclasses.replace(survey, pads_ne_m=tuple(pads)))
    explore = []
    for p in paths:
        plan = exploration_plan(p, o.climb_mps, o.explore_speed_mps)
        explore.append(plan.waypoints.trajectory((0.0, 0.0, -VISION_TAKEOFF_ALT_M), 0.0, plan.accel_max_mps2).duration_s)
    end = EXPLORE_START_S + 1.0 + max(explore) + EXPLORE_MARGIN_S
    first = min(o.build_every_s, 0.5 * end)
    return Schedule(paths, pads, explore, float(end), float(end + o.map_time_s), float(first))


def exploration_plan(path, climb_mps: float | None = None, speed_mps: float | None = None):
    """A survey path as the offboard node flies it on vision: minimum snap through its waypoints,
    the long legs split every 3 m (a polynomial over a long leg bows off the line), climbing and
    descending at most climb_mps (the downward camera's monocular VO lost track in climbs at
    1.75 m/s with a turn)."""
    from companion.offboard_control import WaypointPlan
    from companion.trajectory import Waypoints
    from tools.vision_flight import _densify
    w = np.asarray(path.waypoints, float)
    p = _densify(w[:, :3], 3.0)
    # the survey's headings at its own points, NaN (keep) at the points put between them
    yaw = np.full(len(p), np.nan)
    for k in range(len(w)):
        yaw[int(np.argmin(np.linalg.norm(p - w[k, :3], axis=1)))] = w[k, 3]
    speed = float(path.speed_mps) if speed_mps is None else min(float(path.speed_mps), speed_mps)
    return WaypointPlan(Waypoints(p, yaw, speed, climb_mps))


# --------------------------------------------------------------------------- a vehicle

@dataclass(frozen=True)
class VehicleJob:
    """What a vehicle's process runs (picklable)."""
    index: int                        # 0-based
    out: Path
    options: MissionOptions
    ground_url: str | None


def _vehicle_scenario(o: MissionOptions, k: int) -> Scenario:
    from common.config import FailureStep
    from tools.fly import VISION_ARM_S, VISION_TAKEOFF_ALT_M, VISION_TAKEOFF_S
    base = o.scenario or Scenario()
    rotor = tuple(FailureStep(f.t_s, f.motor, "off") for f in base.faults if f.kind == "rotor" and f.vehicle == k + 1)
    return dataclasses.replace(base, seed=o.seed, vehicles=1, world="firefighter", cameras=("cam0", "cam1", "cam2"),
                               failures=tuple(base.failures) + rotor, faults=(),
                               sensors=dataclasses.replace(base.sensors if o.scenario else SensorSwitches(),
                                                           mocap=False, gps=False),
                               plan=(PlanStep(VISION_ARM_S, "arm"),
                                     PlanStep(VISION_TAKEOFF_S, "takeoff", VISION_TAKEOFF_ALT_M))).validate()


def run_vehicle(job: VehicleJob) -> dict:
    """One vehicle of the mission, in the process that calls it; returns its figures."""
    from tools.mission_vehicle import run_together
    return run_together(job)


def write_world_truth(out: Path, truth: np.ndarray, offset: np.ndarray) -> None:
    """groundtruth_local.tum (the vehicle's first local frame) and groundtruth.tum (the world frame:
    the local truth moved by the vehicle's pad offset)."""
    from tools.recorder import write_tum
    if len(truth):
        write_tum(out / "groundtruth_local.tum", truth)
        w = truth.copy()
        w[:, 1:4] += offset
        write_tum(out / "groundtruth.tum", w, "world frame: vehicle 1's local NED")


def _write_mission_frames(out: Path, nav, ground, truth: np.ndarray, offset: np.ndarray) -> None:
    """The mission's frames in the run folder: groundtruth.tum in the world frame (the team's),
    estimate.tum in the ground station's map frame; the first-local-frame versions beside them."""
    from tools.recorder import write_tum
    from tools.vision_flight import write_estimate_tum
    write_world_truth(out, truth, offset)
    write_estimate_tum(out / "estimate_local.tum", nav)
    rows = ground.map_rows() if ground is not None and ground.T_map_local is not None else np.zeros((0, 8))
    write_tum(out / "estimate.tum", rows, "the ground station's map frame (NED)")


# --------------------------------------------------------------------------- the ground station

def start_ground(out: Path, o: MissionOptions):
    """The mission's ground station (groundstation.live.LiveStation), serving on o.ground_listen."""
    from groundstation.live import LiveConfig, LiveStation
    from tools.cao import solve
    sched = schedule(o)
    cfg = LiveConfig(first_build_s=sched.first_build_s, build_every_s=o.build_every_s,
                     explore_end_s=sched.explore_end_s, plan_due_s=sched.plan_due_s, hold_s=o.hold_s,
                     plan_speed_mps=o.plan_speed_mps, plan_climb_mps=o.climb_mps, vehicles=o.vehicles, seed=o.seed)
    return LiveStation(out, o.ground_listen, [f"mav{k + 1}" for k in range(o.vehicles)], cfg, solve=solve,
                       on_final=_map_files)


def stop_ground(st) -> dict:
    """Close the ground station; its summary (also written to its folder as ground.json)."""
    st.close()
    s = st.summary()
    s["final_map"] = None
    if st.final is not None and st.final.result is not None:
        r = st.final.result
        s["final_map"] = {"keyframes": st.final.keyframes, "components": r.components, "stats": _jsonable(r.stats),
                          "timings_s": {k: round(v, 2) for k, v in r.timings_s.items()}, "warnings": r.warnings,
                          "wall_s": round(st.final.wall_s, 1)}
    s["localisations_rows"] = {n: [(t, ok, None if T is None else np.asarray(T).round(6).tolist(), b)
                                   for t, ok, T, b in box.localisations] for n, box in st.inbox.items()}
    s = _jsonable(s)
    (st.out / "ground.json").write_text(json.dumps(s, indent=1) + "\n")
    return s


def serve_ground(out: Path, o: MissionOptions, timeout_s: float | None = None) -> dict:
    """`sfly mission --only ground`: serve until every vehicle has come and gone (or Ctrl-C, or
    timeout_s of wall time); the summary."""
    st = start_ground(out, o)
    print(f"ground station: listening on {st.url} for {o.vehicles} vehicles", flush=True)
    t_end = None if timeout_s is None else time.monotonic() + timeout_s
    try:
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.5)
            boxes = [st.inbox.get(f"mav{k + 1}") for k in range(o.vehicles)]
            if all(b is not None and b.gone for b in boxes):
                break
    except KeyboardInterrupt:
        pass
    return stop_ground(st)


def _map_files(res, folder: Path) -> None:
    """The final map's figures, Rerun recording and summary.json, as `sfly map` writes them."""
    from tools.map import summarise, write_figures, write_rerun
    write_figures(res, folder)
    write_rerun(res, folder / "map.rrd")
    (folder / "summary.json").write_text(json.dumps(summarise(res, sum(res.timings_s.values())), indent=1) + "\n")


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


# --------------------------------------------------------------------------- the mission

def options_dict(o: MissionOptions) -> dict:
    d = dataclasses.asdict(o)
    d["scenario"] = o.scenario.to_dict() if o.scenario is not None else None
    return d


def options_from_dict(d: dict, where: str = "mission options") -> MissionOptions:
    from common.config import Scenario, _build
    d = dict(d)
    names = {f.name for f in dataclasses.fields(MissionOptions)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise MissionError(f"{where}: unknown key '{unknown[0]}'")
    if d.get("scenario") is not None:
        d["scenario"] = _build(Scenario, d["scenario"], f"{where}: scenario").validate()
    return MissionOptions(**d)


def run_mission(out: Path, o: MissionOptions = MissionOptions(), *, prefix=None, listen: str | None = None,
                hosts=None, timeout_s: float = 7200.0) -> dict:
    """The whole mission into `out`: the ground station and every vehicle's parts as processes of
    their own (`sfly mission --only ...`, started with `prefix(part)` before the command if given,
    e.g. `ip netns exec NS`, the ground station listening on `listen`, default o.ground_listen, and
    a vehicle's listening parts on `hosts(part)`, default 127.0.0.1); returns summary.json's dict.
    Each part's output goes to DIR/logs/<part>.log."""
    import signal
    import subprocess
    import sys
    check_options(o)
    out = Path(out)
    for p in [out / f"mav{k + 1}" for k in range(o.vehicles)] + [out / "map"]:
        if p.exists():
            raise MissionError(f"{p} exists: choose another --out or remove it")
    (out / "logs").mkdir(parents=True, exist_ok=True)
    opts = out / "mission.json"
    opts.write_text(json.dumps(options_dict(o), indent=1, default=str) + "\n")
    level = logging.getLevelName(logging.getLogger().getEffectiveLevel())
    base = [sys.executable, "-m", "tools.cli", *(["-v"] if level in ("INFO", "DEBUG") else []), "mission",
            "--options", str(opts), "--out", str(out)]
    pre = prefix or (lambda part: [])
    t0 = time.monotonic()
    procs: dict[str, subprocess.Popen] = {}
    logs = {}

    def start(part: str, extra: list[str]) -> subprocess.Popen:
        logs[part] = open(out / "logs" / f"{part.replace(':', '')}.log", "w")
        host = hosts(part) if hosts is not None else None
        cmd = pre(part) + base + ["--only", part] + extra + (["--listen-host", host] if host else [])
        piped = part == "ground" or part.endswith((":sim", ":bridge", ":fcu"))
        return subprocess.Popen(cmd, stdout=subprocess.PIPE if piped else logs[part], stderr=logs[part],
                                text=True, cwd=Path(__file__).resolve().parent.parent)

    def first_line(part: str, marker: str) -> str:
        """The part's first line (its URLs), the rest of its output to its log as it ends."""
        p = procs[part]
        line = p.stdout.readline()
        if marker not in line:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
            log_name = part.replace(":", "")
            raise MissionError(f"{part} did not start: {_last_line(out / 'logs' / f'{log_name}.log')}")
        first[part] = line
        return line.split(marker, 1)[1].split()

    failures: dict[str, str] = {}
    first: dict[str, str] = {}
    url = None
    n = o.processes_per_vehicle
    roles = {1: [""], 2: [":sim", ":companion"], 3: [":bridge", ":fcu", ":companion"]}[n]
    try:
        if o.ground:
            procs["ground"] = start("ground", ["--ground", listen or o.ground_listen])
            url = first_line("ground", "listening on ")[0]     # "ground station: listening on tcp:HOST:PORT ..."
        ground_arg = ["--ground", url] if url else []
        for k in range(o.vehicles):
            procs[f"vehicle:{k + 1}{roles[0]}"] = start(f"vehicle:{k + 1}{roles[0]}", ground_arg)
        for k in range(o.vehicles if n > 1 else 0):
            v = f"vehicle:{k + 1}"
            if n == 2:
                urls = first_line(f"{v}:sim", "companion links on ")
            else:
                hil, _, frames = first_line(f"{v}:bridge", "bridge on ")[:3]    # "... bridge on HIL frames FRAMES"
                procs[f"{v}:fcu"] = start(f"{v}:fcu", ["--links", hil])
                urls = first_line(f"{v}:fcu", "companion links on ") + [frames]
            procs[f"{v}:companion"] = start(f"{v}:companion", ground_arg + ["--links", ",".join(urls)])
        t_end = time.monotonic() + timeout_s
        for k in range(o.vehicles):
            parts = [f"vehicle:{k + 1}{r}" for r in roles]
            codes = []
            for part in parts:
                p = procs[part]
                try:
                    codes.append(p.wait(timeout=max(1.0, t_end - time.monotonic())))
                except subprocess.TimeoutExpired:
                    p.kill()
                    codes.append("killed after the time limit")
            if not (out / f"mav{k + 1}" / "vehicle.json").is_file():
                bad = [(part, c) for part, c in zip(parts, codes) if c != 0] or list(zip(parts, codes))
                part, code = bad[0]
                log_name = part.replace(":", "")
                failures[f"mav{k + 1}"] = f"{part} exit {code}: {_last_line(out / 'logs' / f'{log_name}.log')}"
        for part, p in procs.items():
            if part == "ground" or p.stdout is None:
                continue
            logs[part].write(first.get(part, "") + p.stdout.read())
        if "ground" in procs:
            g = procs["ground"]
            try:
                g.wait(timeout=60.0)                      # it ends once every vehicle has come and gone
            except subprocess.TimeoutExpired:
                stop(g, signal.SIGINT, 120.0)             # (one never came): it writes what it has
            rest = g.stdout.read()
            logs["ground"].write(first.get("ground", "") + rest)
    finally:
        kill_all(procs.values())
        for f in logs.values():
            f.close()
    results, gsum = read_parts(out, o)
    return finish(out, o, results, gsum, failures, time.monotonic() - t0)


def read_parts(out: Path, o: MissionOptions) -> tuple[list, dict | None]:
    """What the parts left in a mission folder: each vehicle's vehicle.json (None where missing) and
    the ground station's ground.json (None where missing)."""
    results = []
    for k in range(o.vehicles):
        f = out / f"mav{k + 1}" / "vehicle.json"
        results.append(json.loads(f.read_text()) if f.is_file() else None)
    g = out / "map" / "ground.json"
    return results, (json.loads(g.read_text()) if g.is_file() else None)


def _last_line(path: Path) -> str:
    try:
        lines = [x for x in path.read_text().splitlines() if x.strip()]
    except OSError:
        return "no log"
    return lines[-1] if lines else "no output"


def finish(out: Path, o: MissionOptions, results: list, gsum: dict | None, failures: dict, wall_s: float) -> dict:
    """summary.json, report.html and mission.rrd of a mission folder."""
    summary = mission_figures(out, o, schedule(o), results, gsum, failures, wall_s)
    atomic_write(out / "summary.json", json.dumps(_jsonable(summary), indent=1) + "\n", fsync=False)
    from tools.mission_report import write_recording, write_report
    for what, write in (("report.html", write_report), ("mission.rrd", write_recording)):
        try:
            write(out, summary)
        except Exception as exc:        # noqa: BLE001 (the run folder is written; say what is missing)
            log.error("could not write %s: %s", what, exc)
    write_manifest(out, command="mission")
    return summary


def mission_figures(out: Path, o: MissionOptions, sched: Schedule, results: list, gsum: dict | None,
                    failures: dict, wall_s: float) -> dict:
    """summary.json: the mission's figures (issue 19 section 5)."""
    from tools.recorder import read_tum
    s: dict = {"vehicles": o.vehicles, "seed": o.seed, "survey": o.survey, "wall_time_s": round(wall_s, 1),
               "cores": os.cpu_count(), "schedule": {"explore_end_s": sched.explore_end_s,
                                                      "plan_due_s": sched.plan_due_s,
                                                      "explore_planned_s": sched.explore_s},
               "failures": failures}
    sim_t = [r["sim_time_s"] for r in results if r]
    s["sim_time_s"] = max(sim_t) if sim_t else 0.0
    s["real_time_factor"] = s["sim_time_s"] / wall_s if wall_s > 0 else math.inf
    s["vehicle_sim_seconds"] = float(sum(sim_t))
    # the one rigid alignment of the map frame to the world, over every vehicle's estimate
    src, dst = [], []
    per = {}
    for k, r in enumerate(results):
        name = f"mav{k + 1}"
        if not r:
            continue
        folder = out / name
        try:
            est = read_tum(folder / "estimate.tum")
            gt = read_tum(folder / "groundtruth.tum")
        except (OSError, ValueError):
            est, gt = np.zeros((0, 8)), np.zeros((0, 8))
        # the global estimate from the vehicle's first alignment on: the rows before it are its
        # local estimate taken through that alignment, which carries the drift of its time
        t0 = (r.get("ground") or {}).get("aligned_s")
        if len(est) and len(gt):
            sel = (est[:, 0] >= gt[0, 0]) & (est[:, 0] <= gt[-1, 0]) & (est[:, 0] >= (t0 if t0 is not None else -math.inf))
            e = est[sel]
            g = np.column_stack([np.interp(e[:, 0], gt[:, 0], gt[:, 1 + i]) for i in range(3)])
            per[name] = (e, g)
            src.append(e[:, 1:4])
            dst.append(g)
    s["per_vehicle"] = {}
    R, t = np.eye(3), np.zeros(3)
    if src:
        from evo.core.geometry import umeyama_alignment
        A, B = np.vstack(src), np.vstack(dst)
        R, t, _ = umeyama_alignment(A.T, B.T, with_scale=False)
        s["map_to_world"] = {"R": np.asarray(R).round(6).tolist(), "t": np.asarray(t).round(4).tolist(),
                             "yaw_deg": math.degrees(math.atan2(R[1, 0], R[0, 0]))}
        err_all = np.linalg.norm(A @ R.T + t - B, axis=1)
        s["global_pose_error_rms_m"] = float(np.sqrt(np.mean(err_all ** 2)))
        s["global_pose_error_max_m"] = float(err_all.max())
    for k, r in enumerate(results):
        name = f"mav{k + 1}"
        if not r:
            continue
        nav = r.get("navigation") or {}
        g = r.get("ground") or {}
        pv = {"landed": r.get("landed"), "sim_time_s": r.get("sim_time_s"), "wall_time_s": r.get("wall_time_s"),
              "real_time_factor": r.get("real_time_factor"),
              "final_drift_local_m": nav.get("final_drift_m"), "path_length_m": nav.get("path_length_m"),
              "vo_losses": nav.get("vo_losses"), "keyframes_sent": g.get("sent"), "localised": g.get("accepted"),
              "applied": g.get("applied"), "aligned": g.get("aligned"), "aligned_s": g.get("aligned_s"),
              "ekf_resets": (r.get("vision_node") or {}).get("ekf_resets"), "events": r.get("events")}
        if name in per:
            e, gg = per[name]
            d = np.linalg.norm(e[:, 1:4] @ R.T + t - gg, axis=1)
            pv["global_pose_error_rms_m"] = float(np.sqrt(np.mean(d ** 2)))
            pv["final_global_error_m"] = float(d[-1])
        plan = r.get("plan")
        if plan and "truth_at_land_world_ned_m" in plan:
            goal_w = np.asarray(plan["goal_map_ned_m"]) @ R.T + t
            pv["cao_goal_world_ned_m"] = goal_w.round(3).tolist()
            pv["cao_pose_error_m"] = float(np.linalg.norm(np.asarray(plan["truth_at_land_world_ned_m"]) - goal_w))
            if "estimate_at_land_map_ned_m" in plan:
                pv["cao_pose_error_estimate_m"] = float(np.linalg.norm(np.asarray(plan["estimate_at_land_map_ned_m"])
                                                                       - np.asarray(plan["goal_map_ned_m"])))
        s["per_vehicle"][name] = pv
    errs = [pv.get("cao_pose_error_m") for pv in s["per_vehicle"].values() if pv.get("cao_pose_error_m") is not None]
    s["cao_pose_error_max_m"] = max(errs) if errs else None
    s["all_at_cao_poses"] = bool(errs) and len(errs) == o.vehicles and max(errs) <= 0.3
    if gsum is not None:
        gl = {k: v for k, v in gsum.items() if k != "localisations_rows"}
        s["ground_station"] = gl
        fm = gsum.get("final_map") or {}
        st = fm.get("stats", {})
        s["map"] = {"keyframes": fm.get("keyframes"), "components": fm.get("components"),
                    "closures": st.get("closures"), "dense": st.get("dense"), "scale_m_per_unit": st.get("scale_m_per_unit"),
                    "wall_s": fm.get("wall_s")}
        if gsum.get("cao"):
            s["cao"] = gsum["cao"]
    elif o.ground:
        s["ground_station"] = None
        s["missing"] = ["the ground station's summary (it did not answer at the end)"]
    else:
        s["ground_station"] = None
    return s


def summary_line(s: dict) -> str:
    pv = s.get("per_vehicle", {})
    line = (f"mission: {s['vehicles']} vehicles, {s['sim_time_s']:.0f} s simulated in {s['wall_time_s']:.0f} s "
            f"({s['real_time_factor']:.2f}x)")
    if "global_pose_error_rms_m" in s:
        line += f"; global pose error RMS {100 * s['global_pose_error_rms_m']:.1f} cm"
    cov = s.get("cao", {})
    if cov:
        line += f"; CAO sees {100 * cov.get('visible_share', 0):.1f} %"
    if s.get("cao_pose_error_max_m") is not None:
        line += f"; worst vehicle {100 * s['cao_pose_error_max_m']:.1f} cm from its pose"
    landed = sum(1 for v in pv.values() if v.get("landed"))
    line += f"; {landed}/{s['vehicles']} landed"
    if s.get("failures"):
        line += "; FAILED: " + "; ".join(f"{k}: {v}" for k, v in s["failures"].items())
    return line


# --------------------------------------------------------------------------- command line

def register(sub) -> None:
    p = sub.add_parser("mission", help="the SFLY mission: explore on vision, map, localise, CAO, hold, land")
    p.add_argument("--vehicles", type=int, default=3)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--scenario", help="a scenario TOML (its sensors' noise, parameters, failures)")
    p.add_argument("--survey", default="short", choices=SURVEYS,
                   help="short (default): the apron round the pads, about a minute of exploration each; full: the "
                        "whole firefighter area, about five minutes each")
    p.add_argument("--gcs", default="udpout:127.0.0.1:14550", help="each vehicle's GCS link ('none': no GCS link)")
    p.add_argument("--ground", default="tcpin:127.0.0.1:0", help="the ground station's listening URL")
    p.add_argument("--processes-per-vehicle", type=int, default=1, choices=(1, 2, 3),
                   help="1 (default): each vehicle's simulator half, FCU and companion in one process (memory "
                        "links); 3: each in its own, in lockstep over TCP (about 45 %% more wall time on two "
                        "cores); 2: the simulator half + FCU in one, the companion in another")
    p.add_argument("--duration", type=float, help="stop every vehicle at this simulated time, landed or not "
                   "(default: the whole mission)")
    p.add_argument("--listen-host", default="127.0.0.1", help="with --only vehicle:K:bridge, :fcu or :sim: the "
                   "address its links listen on and that it prints (default 127.0.0.1)")
    p.add_argument("--links", help="with --only vehicle:K:companion: the three URLs the other parts printed "
                   "(vision, control, frames), comma-separated; with --only vehicle:K:fcu: the bridge part's HIL URL")
    p.add_argument("--out", required=True)
    p.add_argument("--options", help="the mission's options as JSON (what `sfly mission` writes to DIR/mission.json; "
                   "for the parts on other hosts)")
    p.add_argument("--only", help="one part, for processes on other hosts (the same options everywhere): "
                   "'ground' (listens on --ground), 'vehicle:K' (connects to --ground tcp:HOST:PORT), "
                   "'vehicle:K:sim' and 'vehicle:K:companion' (its two processes), 'vehicle:K:bridge', 'vehicle:K:fcu' "
                   "and 'vehicle:K:companion' (its three), "
                   "'summary' (summary.json, report.html, mission.rrd of a folder the parts wrote)")
    p.set_defaults(func=cmd_mission)


def cmd_mission(args) -> int:
    from common.config import load_scenario
    sc = load_scenario(args.scenario) if args.scenario else None
    o = MissionOptions(vehicles=args.vehicles, seed=args.seed, scenario=sc, survey=args.survey,
                       gcs_url=None if args.gcs in ("", "none") else args.gcs, ground_listen=args.ground,
                       processes_per_vehicle=args.processes_per_vehicle, duration_s=args.duration)
    if args.options:
        try:
            o = options_from_dict(json.loads(Path(args.options).read_text()), args.options)
        except (OSError, json.JSONDecodeError, TypeError) as exc:
            raise MissionError(f"--options {args.options}: {exc}") from None
        o = dataclasses.replace(o, ground_listen=args.ground if args.only == "ground" else o.ground_listen)
    out = Path(args.out)
    if args.only:
        return run_part(args.only, out, o, args.ground, links=args.links, listen_host=args.listen_host)
    s = run_mission(out, o)
    print(summary_line(s) + f": {args.out}")
    return 0 if not s.get("failures") and s.get("all_at_cao_poses") else 1


def run_part(part: str, out: Path, o: MissionOptions, ground_url: str, links: str | None = None,
             listen_host: str = "127.0.0.1") -> int:
    """One part of a mission (`--only`)."""
    from groundstation.link import parse_url
    if part == "ground":
        check_options(o)
        s = serve_ground(out / "map", o)
        print(f"ground station: {sum(v['accepted'] for v in s['localisations'].values())} keyframes localised, "
              f"{len(s['builds'])} builds: {out / 'map'}")
        return 0
    if part.startswith("vehicle:"):
        bits = part.split(":")
        role = bits[2] if len(bits) == 3 else None
        try:
            k = int(bits[1])
        except ValueError:
            raise MissionError(f"--only {part}: expected vehicle:K[:ROLE] with K a number") from None
        if len(bits) > 3 or role not in (None, *VEHICLE_ROLES):
            raise MissionError(f"--only {part}: expected vehicle:K or vehicle:K:ROLE with ROLE one of "
                               f"{', '.join(VEHICLE_ROLES)}")
        if not 1 <= k <= o.vehicles:
            raise MissionError(f"--only {part}: the mission has vehicles 1..{o.vehicles}")
        if not o.ground or role in ("sim", "bridge", "fcu"):
            ground_url = None                 # the baseline (no ground station), or a part without a ground link
        else:
            parse_url(ground_url, listen=False)
        check_options(dataclasses.replace(o, ground_listen="tcpin:127.0.0.1:0"))
        if role in ("companion", "fcu"):
            urls = tuple((links or "").split(","))
            if len(urls) != (3 if role == "companion" else 1):
                raise MissionError(f"--only {part}: --links needs " + (
                    "the three URLs the sim (or FCU and bridge) parts printed: vision,control,frames"
                    if role == "companion" else "the bridge part's HIL URL"))
            for u in urls:
                parse_url(u, listen=False)
        elif (out / f"mav{k}").exists():
            raise MissionError(f"{out / f'mav{k}'} exists: choose another --out or remove it")
        import cv2
        cv2.setNumThreads(1)          # the vehicles' processes share the cores: no pools contending
        job = VehicleJob(k - 1, out / f"mav{k}", o, ground_url)
        if role == "companion":
            from tools.mission_vehicle import run_companion
            r = run_companion(job, urls)
            print(f"mav{k} companion: {r['sim_time_s']:.0f} s: {out / f'mav{k}'}")
            return 0
        from bridge.camera import set_render_threads
        set_render_threads(max(1, (os.cpu_count() or 1) // o.vehicles))
        if role == "fcu":
            from tools.mission_vehicle import run_fcu
            run_fcu(job, urls[0], announce=lambda line: print(line, flush=True), host=listen_host)
            print(f"mav{k} fcu: done: {out / f'mav{k}'}")
            return 0
        if role == "bridge":
            from tools.mission_vehicle import run_bridge
            sm = run_bridge(job, announce=lambda line: print(line, flush=True), host=listen_host)
            landed = not sm["vehicles"][0]["armed_at_end"]
            print(f"mav{k} bridge: {sm['sim_time_s']:.0f} s, {'landed' if landed else 'NOT landed'}: {out / f'mav{k}'}")
            return 0 if landed else 1
        if role == "sim":
            from tools.mission_vehicle import run_sim
            sm = run_sim(job, announce=lambda line: print(line, flush=True), host=listen_host)
            landed = not sm["vehicles"][0]["armed_at_end"]
            print(f"mav{k} sim: {sm['sim_time_s']:.0f} s, {'landed' if landed else 'NOT landed'}: {out / f'mav{k}'}")
            return 0 if landed else 1
        r = run_vehicle(job)
        print(f"mav{k}: {r['sim_time_s']:.0f} s, {'landed' if r['landed'] else 'NOT landed'}: {out / f'mav{k}'}")
        return 0 if r["landed"] else 1
    if part == "summary":
        results, gsum = read_parts(out, o)
        failures = {f"mav{k + 1}": "no vehicle.json (its part did not finish)" for k, r in enumerate(results) if r is None}
        wall = max([r["wall_time_s"] for r in results if r], default=0.0)
        s = finish(out, o, results, gsum, failures, wall)
        print(summary_line(s) + f": {out}")
        return 0 if not s.get("failures") else 1
    raise MissionError(f"--only {part}: unknown (ground, vehicle:K or summary)")
