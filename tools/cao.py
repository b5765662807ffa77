"""`sfly cao --map MAP | --dem DIR --vehicles 3 --out DIR`: the team's surveillance poses by CAO
(groundstation.cao, paper eq. (4) and Fig. 20), and `sfly dem --seed N --out DIR`: a world's
true DEM in the mapper's height-map format.

`sfly cao` writes into DIR (docs/formats.md):
- poses.json: {"frame", "vehicles": [{"id", "north_m", "east_m", "down_m"}], "J", "visible_share",
  "start", "order", "paths", "evaluations", "seconds", "params": {cost and constraints}, "cao": {...}};
- cao.csv: J and the visible share at every evaluation (and the best so far, the step);
- vehicleK.plan: a QGroundControl plan per vehicle, its planned path from its start to its pose
  (groundstation.paths: clear of the terrain and of the others, the vehicles one at a time in
  `order`), global coordinates through --origin;
- fig20_coverage.png (the poses on the height map, the invisible part in red), cao.rrd;
and prints one line.
"""
from __future__ import annotations

import csv
import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from common.errors import SflyError
from common.files import save_figure, write_manifest

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("cao", help="surveillance poses for the team by CAO on a height map (paper Fig. 20)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--map", help="a map folder (sfly map): its heightmap.npy + heightmap.json")
    src.add_argument("--dem", help="a height-map folder (sfly dem: a world's true DEM)")
    p.add_argument("--vehicles", type=int, default=3, help="team size (default 3)")
    p.add_argument("--out", required=True, help="folder to write")
    p.add_argument("--seed", type=int, default=1, help="CAO's random seed (default 1)")
    p.add_argument("--evaluations", type=int, default=1500, help="cost evaluations, the budget (default 1500)")
    p.add_argument("--start", help="the team's start: 'n,e,d;n,e,d;...' in the height map's frame, or a poses.json "
                   "(default: over the pads at 4 m for a world DEM, else a row along the south edge)")
    p.add_argument("--origin", help="LAT,LON,ALT of the height map frame's origin, for the .plan files "
                   "(default: the scenario's origin, vehicle 1's home)")
    for name, default, what in (("cell", 1.0, "cost grid, m"), ("range", 20.0, "sensor range, m"),
                                ("fov", 88.0, "full cone angle around straight down, deg"),
                                ("K", 1000.0, "weight of the invisible area, m^2"),
                                ("max-height", 15.0, "above the datum, m"), ("clearance", 2.0, "above the surface, m"),
                                ("separation", 3.0, "between vehicles, m")):
        p.add_argument(f"--{name}", type=float, default=default, help=f"{what} (default {default:g})")
    p.add_argument("--fly", action="store_true", help="then fly the team there in the simulator (a world DEM's "
                   "frame): take-off from the pads, the planned paths one vehicle at a time, hold; DIR/flight/")
    p.set_defaults(func=cmd_cao)
    d = sub.add_parser("dem", help="write a world's true DEM as a height map (heightmap.npy + .json + .png)")
    d.add_argument("--seed", type=int, default=1, help="the world generator's seed (default 1)")
    d.add_argument("--world", default="firefighter", help="the world (default the firefighter area) or a world folder")
    d.add_argument("--cell", type=float, default=0.1, help="cell size, m (default 0.1, the mapper's)")
    d.add_argument("--out", required=True, help="folder to write")
    d.set_defaults(func=cmd_dem)


# --------------------------------------------------------------------------- sfly dem
def cmd_dem(args) -> int:
    from bridge.worldgen import scenario_world
    from groundstation.mapping.heightmap import save_heightmap, save_heightmap_png
    from groundstation.mapping.truth import true_heightmap
    if not args.cell > 0:
        raise SflyError(f"--cell {args.cell}: must be positive")
    world = scenario_world(args.world, args.seed)
    if world is None:
        raise SflyError("--world '': flat ground has no DEM to write")
    hm = true_heightmap(world, args.cell)
    out = Path(args.out)
    save_heightmap(hm, out)
    save_heightmap_png(hm, out / "heightmap.png", title=f"true DEM, {args.world} seed {args.seed}")
    print(f"DEM of {args.world} seed {args.seed}: {hm.shape[1]} x {hm.shape[0]} cells of {hm.cell_m:g} m, "
          f"heights 0..{float(np.nanmax(hm.height_m)):.1f} m, frame {hm.frame}: {out}")
    return 0


# --------------------------------------------------------------------------- sfly cao
def parse_start(text: str | None, terrain, M: int, params) -> np.ndarray:
    from groundstation.cao import Constraints, default_start
    if text is None:
        if terrain.frame == "world":
            from bridge.worldgen import TAKEOFF_NED
            pads = [TAKEOFF_NED[k % len(TAKEOFF_NED)] for k in range(M)]
            P = np.array([[n, e + 3.0 * (k // len(TAKEOFF_NED)), -4.0] for k, (n, e) in enumerate(pads)])
            return Constraints(terrain, params).repair(P)
        return default_start(terrain, M, params)
    p = Path(text)
    if p.suffix == ".json" and p.is_file():
        try:
            d = json.loads(p.read_text())
            P = np.array([[v["north_m"], v["east_m"], v["down_m"]] for v in d["vehicles"]], float)
        except (ValueError, KeyError, TypeError) as e:
            raise SflyError(f"--start {p}: not a poses.json ({type(e).__name__})") from None
    else:
        try:
            P = np.array([[float(x) for x in part.split(",")] for part in text.split(";") if part.strip()])
        except ValueError:
            raise SflyError(f"--start '{text}': want 'n,e,d;n,e,d;...' (metres) or a poses.json") from None
    if P.ndim != 2 or P.shape[1] != 3 or len(P) != M:
        raise SflyError(f"--start: {M} positions of three numbers each wanted, got {P.shape[0] if P.ndim == 2 else 0}")
    if not np.isfinite(P).all():
        raise SflyError("--start: positions must be finite")
    return P


def parse_origin(text: str | None):
    from common.config import Origin, Scenario
    if text is None:
        return Scenario().origin
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise SflyError(f"--origin '{text}': want LAT,LON,ALT (degrees, degrees, metres AMSL)") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise SflyError(f"--origin '{text}': latitude or longitude out of range")
    return Origin(lat, lon, alt)


def path_geodetic(points_ned, datum_down_m: float, origin) -> list[tuple[float, float, float]]:
    """(lat, lon, height above the datum) of points (north, east, down) of a frame whose origin is `origin`."""
    from common import geodesy
    out = []
    for n, e, d in points_ned:
        lat, lon, _ = geodesy.ned_to_geodetic((n, e, 0.0), origin.lat_deg, origin.lon_deg, origin.alt_amsl_m)
        out.append((float(lat), float(lon), float(datum_down_m - d)))
    return out


def qgc_plan(points_ned, terrain, origin, acceptance_m: float = 0.3, speed_mps: float = 2.0) -> dict:
    """A QGroundControl .plan through points (north, east, down) of the terrain's frame:
    NAV_WAYPOINT items, heights above home (the datum) in MAV_FRAME_GLOBAL_RELATIVE_ALT."""
    items = []
    for k, (lat, lon, alt) in enumerate(path_geodetic(points_ned, terrain.datum_down_m, origin)):
        items.append({"type": "SimpleItem", "autoContinue": True, "command": 16, "doJumpId": k + 1, "frame": 3,
                      "params": [0, acceptance_m, 0, None, round(lat, 9), round(lon, 9), round(alt, 3)],
                      "Altitude": round(alt, 3), "AltitudeMode": 1, "AMSLAltAboveTerrain": None})
    return {"fileType": "Plan", "version": 1, "groundStation": "sfly-hil",
            "mission": {"version": 2, "firmwareType": 12, "vehicleType": 13, "cruiseSpeed": speed_mps,
                        "hoverSpeed": speed_mps, "globalPlanAltitudeMode": 1,
                        "plannedHomePosition": [origin.lat_deg, origin.lon_deg, origin.alt_amsl_m], "items": items},
            "geoFence": {"circles": [], "polygons": [], "version": 2}, "rallyPoints": {"points": [], "version": 2}}


def solve(hm, M: int, out: Path | None, *, params=None, cfg=None, start=None, origin=None) -> dict:
    """CAO on a height map, the paths, and (with out) every file; returns poses.json's dict."""
    from groundstation.cao import CaoConfig, Constraints, cao, config_dict
    from groundstation.coverage import CoverageCost, CoverageParams, Terrain
    from groundstation.paths import plan_team
    params = params or CoverageParams()
    cfg = cfg or CaoConfig()
    terrain = Terrain.from_heightmap(hm, params.cell_m)
    cons = Constraints(terrain, params)
    cons.check_team(M)
    P0 = np.asarray(start if start is not None else parse_start(None, terrain, M, params), float).reshape(-1, 3)
    v = cons.violation(P0)
    if v is not None:
        log.warning("the start breaks a constraint (%s): repaired", v)
        P0 = cons.repair(P0)
    cost = CoverageCost(terrain, params)
    t0 = time.process_time()
    res = cao(cost, P0, cfg, cons)
    seconds = time.process_time() - t0
    plan = plan_team(terrain, P0, res.P, params)
    J0, share0 = cost.evaluate(P0)
    poses = {"frame": terrain.frame,
             "vehicles": [{"id": k + 1, "north_m": round(float(n), 3), "east_m": round(float(e), 3),
                           "down_m": round(float(d), 3)} for k, (n, e, d) in enumerate(res.P)],
             "J": res.J, "visible_share": res.visible_share, "start_J": J0, "start_visible_share": share0,
             "start": [[round(float(x), 3) for x in p] for p in P0], **plan.as_dict(),
             "evaluations": res.evaluations, "seconds": round(seconds, 2), "params": params.as_dict(),
             "cao": config_dict(cfg), "terrain": {"cell_m": terrain.cell_m, "shape": list(terrain.shape),
                                                  "area_m2": terrain.area_m2}}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "poses.json").write_text(json.dumps(poses, indent=1) + "\n")
        with open(out / "cao.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["evaluation", "J", "visible_share", "best_J", "step_m"])
            for k, J, s, b, a in res.history:
                w.writerow([k, f"{J:.3f}", f"{s:.5f}", f"{b:.3f}", f"{a:.4f}"])
        org = origin or parse_origin(None)
        for k, path in enumerate(plan.paths):
            (out / f"vehicle{k + 1}.plan").write_text(json.dumps(qgc_plan(path, terrain, org), indent=1) + "\n")
        vis = cost.visibility(res.P).any(axis=0)
        try:
            plot_coverage(out / "fig20_coverage.png", hm, terrain, res, vis, plan)
        except Exception as exc:                  # a plotting failure must not lose the results
            log.error("could not plot the coverage: %s", exc)
        write_rerun(out / "cao.rrd", terrain, res, vis, plan)
    return poses


def cmd_cao(args) -> int:
    from groundstation.cao import CaoConfig
    from groundstation.coverage import CoverageParams
    from groundstation.mapping.heightmap import load_heightmap
    params = CoverageParams(sensor_range_m=args.range, fov_deg=args.fov, K=args.K, cell_m=args.cell,
                            max_height_m=args.max_height, min_clearance_m=args.clearance,
                            min_separation_m=args.separation)
    cfg = CaoConfig(evaluations=args.evaluations, seed=args.seed)
    hm = load_heightmap(args.map or args.dem)
    from groundstation.coverage import Terrain
    terrain = Terrain.from_heightmap(hm, params.cell_m)
    from groundstation.cao import Constraints
    Constraints(terrain, params).check_team(args.vehicles)
    start = parse_start(args.start, terrain, args.vehicles, params)
    out = Path(args.out)
    poses = solve(hm, args.vehicles, out, params=params, cfg=cfg, start=start, origin=parse_origin(args.origin))
    line = (f"cao: {args.vehicles} vehicles see {100 * poses['visible_share']:.1f} % of {poses['terrain']['area_m2']:.0f} m2 "
            f"(start {100 * poses['start_visible_share']:.1f} %), J {poses['J']:.4g}, {poses['evaluations']} evaluations in "
            f"{poses['seconds']:.1f} s; order {poses['order']}")
    if args.fly:
        f = fly_team(poses, out / "flight", seed=args.seed)
        figures = {k: v for k, v in f.items() if k not in ("tracks", "times")}
        (out / "flight" / "flight.json").write_text(json.dumps(figures, indent=1) + "\n")
        line += (f"; flown in {f['sim_time_s']:.0f} s: {'all there' if f['all_arrived'] else 'NOT all there'}, "
                 f"worst {max(f['final_error_m']):.2f} m from its pose, separation >= {f['min_separation_m']:.2f} m, "
                 f"clearance >= {f['min_clearance_m']:.2f} m")
    write_manifest(out, command="cao")
    if args.fly and not f["all_arrived"]:
        print(line + f": {out}")
        return 1
    print(line + f": {out}")
    return 0


# --------------------------------------------------------------------------- figures
def plot_coverage(path: Path, hm, terrain, res, visible: np.ndarray, plan) -> Path:
    """Paper Fig. 20: the height map, the part no vehicle sees in red, the poses as red squares,
    the start and the planned paths."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(7.5, 8.5), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    h = np.asarray(hm.height_m, float)
    n0, e0, c = hm.north0_m, hm.east0_m, hm.cell_m
    ext = (e0 - c / 2, e0 + c * (h.shape[1] - 0.5), n0 - c / 2, n0 + c * (h.shape[0] - 0.5))
    im = ax.imshow(h, origin="lower", extent=ext, cmap="terrain", vmin=0.0, vmax=max(1.0, float(np.nanmax(h))))
    fig.colorbar(im, ax=ax, shrink=0.6, label="height above the datum (m)")
    inv = np.where(terrain.known & ~visible, 1.0, np.nan)
    t = terrain
    ext2 = (t.east0_m - t.cell_m / 2, t.east0_m + t.cell_m * (t.shape[1] - 0.5),
            t.north0_m - t.cell_m / 2, t.north0_m + t.cell_m * (t.shape[0] - 0.5))
    from matplotlib.colors import ListedColormap
    ax.imshow(inv, origin="lower", extent=ext2, cmap=ListedColormap(["red"]), alpha=0.5, vmin=0, vmax=1)
    for k, path_k in enumerate(plan.paths):
        pts = np.vstack([res.start[k], path_k])
        ax.plot(pts[:, 1], pts[:, 0], "--", color="black", lw=0.9)
        ax.plot(res.start[k, 1], res.start[k, 0], "o", mfc="white", mec="black", ms=6)
        ax.plot(res.P[k, 1], res.P[k, 0], "s", color="red", mec="black", ms=10)
        ax.annotate(f"{k + 1}: {t.datum_down_m - res.P[k, 2]:.1f} m", (res.P[k, 1], res.P[k, 0]),
                    textcoords="offset points", xytext=(7, 7), fontsize=9)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"surveillance coverage (CAO): {100 * res.visible_share:.1f} % seen; invisible in red")
    ax.set_aspect("equal")
    fig.tight_layout()
    save_figure(fig, path)
    return path


def write_rerun(path: Path, terrain, res, visible, plan) -> None:
    import rerun as rr
    rec = rr.RecordingStream("sfly-hil-cao")
    rec.save(str(path))
    rec.log("coverage", rr.ViewCoordinates.FRD, static=True)
    t = terrain
    ii, jj = np.nonzero(t.known)
    pts = np.column_stack([t.north0_m + ii * t.cell_m, t.east0_m + jj * t.cell_m, t.datum_down_m - t.height_m[ii, jj]])
    seen = visible[ii, jj]
    colours = np.where(seen[:, None], [[90, 170, 90]], [[220, 40, 40]]).astype(np.uint8)
    rec.log("coverage/terrain", rr.Points3D(pts, colors=colours, radii=0.3 * t.cell_m), static=True)
    rec.log("coverage/poses", rr.Points3D(res.P, colors=[[255, 0, 0]], radii=0.4,
                                          labels=[f"vehicle {k + 1}" for k in range(len(res.P))]), static=True)
    for k, p in enumerate(plan.paths):
        rec.log(f"coverage/paths/vehicle{k + 1}", rr.LineStrips3D([np.vstack([res.start[k], p])]), static=True)
    for k, J, s, best, _ in res.history:
        rec.set_time("evaluation", sequence=k)
        rec.log("cao/J", rr.Scalars(J))
        rec.log("cao/best_J", rr.Scalars(best))
        rec.log("cao/visible_share", rr.Scalars(s))
    rec.flush()
    rec.disconnect()


# --------------------------------------------------------------------------- flown
def fly_team(poses: dict, out: Path | None = None, *, seed: int = 1, world: str = "firefighter",
             takeoff_m: float = 4.0, hold_s: float = 5.0, limit_s: float = 400.0) -> dict:
    """The team flown to its poses in the simulator (JSBSim, the FCU; motion capture): every
    vehicle takes off from its pad to `takeoff_m` (where the default start of a world DEM has
    it), the ground station (groundstation.mission_client, over each vehicle's MAVLink link)
    uploads its planned path as a mission and starts the vehicles one at a time in poses'
    `order`, each when the one before has reached its pose, then they hold for hold_s. Poses
    must be in the world frame (`sfly dem`): vehicle 1's home is its origin. Returns the
    figures: each vehicle's distance to its pose at the end, the smallest separation (ground
    truth; pairs both still over their pads, which are exactly one separation apart, are the
    take-off's and given apart) and clearance above the surface (within the footprint) from the
    first start on, the times."""
    import dataclasses
    from pymavlink.dialects.v20 import development as mavlink
    from autopilot.telemetry import ONBOARD_RATES_HZ
    from bridge.worldgen import scenario_world
    from common.config import PlanStep, Scenario, SensorSwitches
    from common.links import memory_pair
    from common.mavlink_io import MavEndpoint
    from groundstation.coverage import CoverageParams, Terrain
    from groundstation.mapping.truth import true_heightmap
    from groundstation.mission_client import MissionClient, waypoint_items
    from tools.sim import Simulation
    if poses.get("frame") != "world":
        raise SflyError(f"fly: poses in the {poses.get('frame')!r} frame; flying them needs the world's (sfly dem)")
    goals = np.array([[v["north_m"], v["east_m"], v["down_m"]] for v in poses["vehicles"]], float)
    M = len(goals)
    sc = dataclasses.replace(Scenario(), name="cao", seed=seed, vehicles=M, world=world, cameras=(),
                             sensors=dataclasses.replace(SensorSwitches(), mocap=True, gps=False),
                             plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", takeoff_m))).validate()
    sim = Simulation(sc, gcs_url=None, out_dir=out, speed=0)
    params = CoverageParams(**poses["params"]) if "params" in poses else CoverageParams()
    terrain = Terrain.from_heightmap(true_heightmap(sim.world if sim.world is not None else scenario_world(world, seed)),
                                     params.cell_m)
    clients = []
    for v in sim.vehicles:
        a, b = memory_pair(f"gs{v.sysid}")
        v.fcu.add_link(MavEndpoint(b, sysid=v.sysid, compid=1), ONBOARD_RATES_HZ, internal=True)
        clients.append(MissionClient(MavEndpoint(a, sysid=255, compid=mavlink.MAV_COMP_ID_MISSIONPLANNER), v.sysid))
    for k, c in enumerate(clients):
        c.items = waypoint_items(path_geodetic(poses["paths"][k], terrain.datum_down_m, sc.origin), acceptance_m=0.3)
    order = [i - 1 for i in poses["order"]]
    step_us = 1_000_000 // sc.hil_rate_hz
    tracks = [[] for _ in range(M)]
    times = []
    started: dict[int, float] = {}
    arrived: dict[int, float] = {}
    nxt = 0
    end_s = None
    wall0 = time.monotonic()
    while sim.t_us * 1e-6 < limit_s:
        sim.run((sim.t_us + step_us) * 1e-6)
        t_s = sim.t_us * 1e-6
        for c in clients:
            c.spin()
        if sim.t_us % 20_000 == 0:
            times.append(t_s)
            for k, v in enumerate(sim.vehicles):
                tracks[k].append(np.asarray(v.bridge.state.p_ned_m, float) + np.asarray(v.offset_ned_m, float))
        for k, c in enumerate(clients):
            if c.state == "idle" and t_s >= 2.0:
                c.upload(c.items)
            if c.state == "failed":
                raise SflyError(f"fly: {c.error}")
        holding = all(-np.asarray(v.bridge.state.p_ned_m)[2] > takeoff_m - 0.3 for v in sim.vehicles) and t_s > 6.0
        if nxt < M and holding and (nxt == 0 or order[nxt - 1] in arrived):
            k = order[nxt]
            if clients[k].state == "uploaded":
                clients[k].start()
                started[k] = t_s
                nxt += 1
        for k in started:
            if k not in arrived and clients[k].finished:
                arrived[k] = t_s
        if len(arrived) == M and end_s is None:
            end_s = t_s + hold_s
        if end_s is not None and t_s >= end_s:
            break
    summary = sim.finish({"cao_flight": {"order": poses["order"]}} if out is not None else None, complete=False)
    T = [np.array(tr) for tr in tracks]
    times = np.array(times)
    final = [float(np.linalg.norm(T[k][-1] - goals[k])) for k in range(M)]
    t0 = min(started.values(), default=math.inf)
    moving = times >= t0
    # pairs of vehicles both still hovering over their pads (which are one separation apart,
    # a given of the world) are the take-off's; every other pair at every sample counts
    S = np.array([[v["north_m"], v["east_m"], v["down_m"]] for v in _starts(poses)], float)
    sep, sep_takeoff = math.inf, math.inf
    for a in range(M):
        for b in range(a + 1, M):
            d = np.linalg.norm(T[a] - T[b], axis=1)
            home = (np.linalg.norm(T[a] - S[a], axis=1) < 0.5) & (np.linalg.norm(T[b] - S[b], axis=1) < 0.5)
            pads = home | ~moving
            if (~pads).any():
                sep = min(sep, float(d[~pads].min()))
            if pads.any():
                sep_takeoff = min(sep_takeoff, float(d[pads].min()))
    res = {"final_error_m": final, "min_separation_m": sep, "min_separation_takeoff_m": sep_takeoff,
           "min_clearance_m": _clearance_after(T, times, terrain, params, t0),
           "started_s": {str(k + 1): round(v, 2) for k, v in started.items()},
           "arrived_s": {str(k + 1): round(v, 2) for k, v in arrived.items()},
           "all_arrived": len(arrived) == M, "sim_time_s": summary["sim_time_s"],
           "wall_s": time.monotonic() - wall0, "tracks": T, "times": times}
    return res


def _starts(poses: dict) -> list[dict]:
    return [{"north_m": p[0], "east_m": p[1], "down_m": p[2]} for p in poses["start"]]


def _clearance_after(T, times, terrain, params, t0: float) -> float:
    """The smallest height above the surface (within the footprint) from t0 on."""
    times = np.asarray(times)
    best = math.inf
    for tr in T:
        for p in tr[(times >= t0)][::5]:
            best = min(best, terrain.datum_down_m - p[2] - terrain.surface_up_at(p[0], p[1], params.footprint_m))
    return float(best)

