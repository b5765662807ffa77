"""Global localisation against the default team map: rate, latency, recall, precision, scale.

    python -m tools.bench.localisation [--data runs/bench-team] [--map runs/bench-team-map]
                                       [--query runs/bench-query] [--views 600] [--seed 1]

- the map: `sfly map` of the default three-vehicle recording (both made if absent, as
  tools/bench/mapping.py makes them); its frame is aligned to the world once, by the map's
  keyframes against their ground truth (one similarity), for the error figures only;
- in sequence: the keyframes of a flight the map was not built from (`sfly record --path-seed 2
  --mono`, the same world), localised in order as the ground link delivers them (the vehicle's
  track builds up): recall over mapped terrain, position and attitude error, CPU per query;
- single shots: `--views` rendered cam0 views (the real renderer and sensor model) at random
  poses over the area, 3-12 m up, tilted up to 10 deg, each a vehicle of its own (no track);
- refusals: views over the ground outside the map's observed height map (the world's margin,
  never flown), and views of two other worlds (seeds 9 and 11): every one must be refused;
- false localisations: an accepted pose more than 0.5 m or 5 deg from the truth, over all of it;
- latency: the in-sequence keyframes of three vehicles streamed at 1 Hz each over the real
  ground link (TCP on loopback) to the ground station: time from a keyframe sent to its pose
  received (median, p95), and the localiser thread's CPU per query (one core for all three);
- scale: the map's place index grown to 10,000 images (synthetic images whose words follow the
  vocabulary's document frequencies) and the in-sequence queries run again;
- in flight (`--flight loop`): three vision-only flights at once (tools.fly, each in a process
  of its own: one lap round the equipment hall, a figure of eight over the pad, the short path
  over the apron) streaming keyframes at 1 Hz to one ground station in this process, their global
  estimate (the filter's, through its local-to-map transform) against the truth, and a fourth
  flight without the ground link for the drift without global updates.

Prints the figures; nothing asserts on time.
"""
from __future__ import annotations

import argparse
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from groundstation.mapping.truth import map_to_world, relative_error, to_world

ROOT = Path(__file__).resolve().parents[2]
SFLY = [sys.executable, "-m", "tools.cli"]
FALSE_M, FALSE_DEG = 0.5, 5.0


def _T(R, p):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def figures(rows) -> dict:
    """rows: (accepted, err_m or nan, err_deg or nan, cpu_s)."""
    a = np.array([r[0] for r in rows], bool)
    e = np.array([[r[1], r[2]] for r in rows if r[0]]).reshape(-1, 2)
    false = int(((e[:, 0] > FALSE_M) | (e[:, 1] > FALSE_DEG)).sum()) if len(e) else 0
    good = e[(e[:, 0] <= FALSE_M) & (e[:, 1] <= FALSE_DEG)] if len(e) else e
    return {"queries": len(rows), "accepted": int(a.sum()), "recall": float(a.mean()) if len(a) else float("nan"),
            "false": false,
            "rms_cm": float(np.sqrt(np.mean(good[:, 0] ** 2)) * 100) if len(good) else float("nan"),
            "p95_cm": float(np.percentile(good[:, 0], 95) * 100) if len(good) else float("nan"),
            "max_cm": float(good[:, 0].max() * 100) if len(good) else float("nan"),
            "rms_deg": float(np.sqrt(np.mean(good[:, 1] ** 2))) if len(good) else float("nan"),
            "max_deg": float(good[:, 1].max()) if len(good) else float("nan"),
            "cpu_ms_median": float(np.median([r[3] for r in rows]) * 1e3) if rows else float("nan")}


def _line(name, f) -> str:
    return (f"{name}: {f['accepted']} of {f['queries']} localised ({f['recall'] * 100:.1f} %), {f['false']} false; "
            f"error RMS {f['rms_cm']:.1f} cm p95 {f['p95_cm']:.1f} cm max {f['max_cm']:.1f} cm, "
            f"RMS {f['rms_deg']:.2f} deg max {f['max_deg']:.2f} deg; {f['cpu_ms_median']:.0f} ms CPU per query")


def in_sequence(loc, folder: Path, align, name: str | None = None):
    from companion.vo.features import PinholeCamera
    from groundstation.keyframes import load_vehicle
    from groundstation.mapping.truth import true_body_poses
    v = load_vehicle(folder, name)
    cam = PinholeCamera.from_info(v.cam0)
    truth = true_body_poses(v, np.array([k.t_ns for k in v.keyframes], np.int64))
    rows = []
    for kf, T_true in zip(v.keyframes, truth):
        c0 = time.thread_time()
        res = loc.localise(kf, cam, v.T_body_cam0)
        cpu = time.thread_time() - c0
        e = relative_error(to_world(align, res.T_map_body), T_true) if res.accepted else (math.nan, math.nan)
        rows.append((res.accepted, *e, cpu))
    return rows, v


def views(loc, renderer, poses, T_bc, align, tag: str, camera):
    from groundstation.place.features import Extractor
    from groundstation.place.views import keyframe_from_view
    ex = Extractor()
    rows = []
    for i, (R, p) in enumerate(poses):
        rec = keyframe_from_view(renderer, R, p, ex, camera, vehicle=f"{tag}{i}", keyframe_id=i, t_ns=10**9)
        c0 = time.thread_time()
        res = loc.localise(rec, camera, T_bc)
        cpu = time.thread_time() - c0
        T_true = _T(R, p) @ np.linalg.inv(T_bc)
        e = relative_error(to_world(align, res.T_map_body), T_true) if res.accepted else (math.nan, math.nan)
        rows.append((res.accepted, *e, cpu))
    return rows


def unmapped_poses(renderer, hm, align, n, rng, alt=(3.0, 8.0), half_width_per_m: float = 1.4):
    """Poses whose whole footprint lies where the map observed nothing: a square of +-1.4 x the
    height above the ground (cam0 sees +-1.2 x it across at most, tools.vision_flight.FOOTPRINT_PER_M,
    whatever the heading), with no observed cell of the height map in it."""
    from groundstation.place.views import camera_pose
    R_a, t_a, s_a = align
    w = renderer.world
    out = []
    obs = hm["observed"]
    tries = 0
    while len(out) < n and tries < 200 * n:
        tries += 1
        north = rng.uniform(w.north0_m + 2, w.north0_m + w.height_m.shape[0] * w.m_per_px - 2)
        east = rng.uniform(w.east0_m + 2, w.east0_m + w.height_m.shape[1] * w.m_per_px - 2)
        a = rng.uniform(*alt)
        r = half_width_per_m * a
        # the footprint's corners and centre, world -> map cells
        pts = np.array([[north + dn, east + de, 0.0] for dn in (-r, 0, r) for de in (-r, 0, r)])
        P = ((pts - t_a) @ R_a) / s_a
        i = np.rint((P[:, 0] - hm["north0_m"]) / hm["cell_m"]).astype(int)
        j = np.rint((P[:, 1] - hm["east0_m"]) / hm["cell_m"]).astype(int)
        inside = (i >= 0) & (i < obs.shape[0]) & (j >= 0) & (j < obs.shape[1])
        ii, jj = np.clip(i, 0, obs.shape[0] - 1), np.clip(j, 0, obs.shape[1] - 1)
        # and no observed cell anywhere in the footprint's box
        i0, i1, j0, j1 = ii.min(), ii.max() + 1, jj.min(), jj.max() + 1
        if inside.any() and obs[i0:i1, j0:j1].any():
            continue
        out.append(camera_pose(north, east, -(renderer.ground_below(north, east) + a), rng.uniform(0, 2 * math.pi)))
    return out


def stream_latency(map_dir: Path, folders: list[Path], rate_hz: float = 1.0) -> dict:
    """Three vehicles' keyframes at rate_hz each over TCP to the ground station: send -> answer times."""
    from groundstation.keyframes import load_vehicle
    from groundstation.link import GroundLinkClient, Hello
    from tools.groundstation import GroundStation
    gs = GroundStation(map_dir, "tcpin:127.0.0.1:0")
    clients, vehicles = [], []
    for k, f in enumerate(folders, 1):
        v = load_vehicle(f, f"mav{k}")
        vehicles.append(v)
        clients.append(GroundLinkClient(gs.url, Hello(v.name, k, Hello.camera_dict(v.cam0)), queue=4))
    for c in clients:
        c.wait_connected(10)
    sent: dict[tuple[str, int], float] = {}
    lat = []
    n = min(len(v.keyframes) for v in vehicles)
    step = max(1, int(round(n / 60)))                                 # ~60 keyframes per vehicle
    kf_lists = [v.keyframes[::step] for v in vehicles]
    t0 = time.monotonic()
    try:
        for i in range(max(len(x) for x in kf_lists)):
            t_slot = t0 + i / rate_hz
            for k, (c, kfs) in enumerate(zip(clients, kf_lists)):
                if i < len(kfs):
                    t_send = t_slot + k / (rate_hz * len(clients))    # the vehicles' phases spread
                    while time.monotonic() < t_send:
                        for cc in clients:
                            for p in cc.poses():
                                lat.append(time.monotonic() - sent.pop((cc.hello.vehicle, p.keyframe_id)))
                        time.sleep(0.002)
                    sent[(c.hello.vehicle, kfs[i].id)] = time.monotonic()
                    c.send_keyframe(kfs[i])
        t_end = time.monotonic() + 10
        while sent and time.monotonic() < t_end:
            for cc in clients:
                for p in cc.poses():
                    lat.append(time.monotonic() - sent.pop((cc.hello.vehicle, p.keyframe_id)))
            time.sleep(0.002)
        wall = time.monotonic() - t0
    finally:
        summary = gs.server.summary()
        q_s = list(gs.latency_s)
        for c in clients:
            c.close()
        gs.close()
    lat = np.array(lat)
    return {"vehicles": len(folders), "rate_hz": rate_hz, "sent": sum(len(x) for x in kf_lists), "answered": len(lat),
            "unanswered": len(sent), "latency_ms_median": float(np.median(lat) * 1e3),
            "latency_ms_p95": float(np.percentile(lat, 95) * 1e3), "latency_ms_max": float(lat.max() * 1e3),
            "localiser_busy_share": float(np.sum(q_s) / wall), "dropped_behind": summary["dropped_behind"]}


def grow_index(db_path: Path, n_total: int, seed: int = 0, features: int = 1500) -> float:
    """Synthetic images into a map file's place index up to n_total (vehicle 'filler', not in the
    map: never a candidate that verifies); returns seconds spent."""
    import sqlite3
    from groundstation.place.index import PlaceIndex
    con = sqlite3.connect(db_path)
    index = PlaceIndex(con, create=False)
    voc = index.vocabulary
    rng = np.random.default_rng(seed)
    p = np.exp(-voc.idf.astype(np.float64))
    p /= p.sum()

    class _Rec:
        camera, T_world_cam, cov, prev_id, R_cam_prev, gyro_dt_s, accel_body_mps2 = (
            "cam0", np.eye(4), None, -1, None, 0.0, None)
        desc = np.zeros((features, 32), np.uint8)

    t0 = time.perf_counter()
    i = 0
    while len(index) < n_total:
        rec = _Rec()
        rec.vehicle, rec.id, rec.t_ns = "filler", i, i * 100_000_000
        index.add(rec, voc.bow(words=rng.choice(voc.n_words, size=features, p=p).astype(np.int32)))
        i += 1
        if i % 1000 == 0:
            index.commit()
    index.commit()
    con.close()
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="runs/bench-team", help="the team recording the map was built from")
    ap.add_argument("--map", help="its map (default DATA-map; built if absent)")
    ap.add_argument("--query", default="runs/bench-query", help="a flight over the same world the map was not built "
                    "from (made if absent: sfly record --path-seed 2 --mono)")
    ap.add_argument("--views", type=int, default=600, help="rendered single-shot views over the area")
    ap.add_argument("--refusals", type=int, default=200, help="views over unmapped ground, and of each other world")
    ap.add_argument("--seed", type=int, default=1, help="the world's seed")
    ap.add_argument("--flight", default="loop", help="the vision path the in-flight figures fly (tools.vision_flight: "
                    "loop, one lap round the equipment hall, 108 m; loops, five; '' for none)")
    args = ap.parse_args(argv)
    from bridge.worldgen import AREA_SIZE_M, firefighter_area
    from groundstation.localiser import Localiser
    from groundstation.place.views import ViewRenderer, pinhole_camera, random_poses
    data = Path(args.data)
    map_dir = Path(args.map) if args.map else data.with_name(data.name + "-map")
    query = Path(args.query)
    if not data.exists():
        subprocess.run([*SFLY, "record", "--vehicles", "3", "--seed", str(args.seed), "--out", str(data)], check=True,
                       cwd=ROOT)
    if not (map_dir / "map.sqlite").exists():
        subprocess.run([*SFLY, "map", str(data), "--out", str(map_dir)], check=True, cwd=ROOT)
    if not query.exists():
        subprocess.run([*SFLY, "record", "--path-seed", "2", "--seed", str(args.seed), "--mono", "--out", str(query)],
                       check=True, cwd=ROOT)
    align = map_to_world(map_dir, data)
    print(f"map {map_dir}: aligned to the world with scale {align[2]:.4f}")
    world = firefighter_area(args.seed)
    rnd = ViewRenderer(world, noise_seed=77)
    cam = pinhole_camera()
    from airframes.firefly import CAM0
    T_bc = np.asarray(CAM0.T_body_camera, float)
    rng = np.random.default_rng(args.seed)
    out = {}
    with Localiser(map_dir) as loc:
        rows, v = in_sequence(loc, query, align, "mav1")
        out["in_sequence"] = figures(rows)
        print(_line(f"in sequence ({query}, {len(v.keyframes)} keyframes, one vehicle's track)", out["in_sequence"]))
        poses = random_poses(rnd, args.views, rng, alt_m=(3.0, 12.0), tilt_deg=10.0)
        out["single_shot"] = figures(views(loc, rnd, poses, T_bc, align, "v", cam))
        print(_line(f"single shots ({args.views} rendered views over the {AREA_SIZE_M[0]:.0f} x {AREA_SIZE_M[1]:.0f} m "
                    "area, no track)", out["single_shot"]))
        hm = np.load(map_dir / "heightmap.npy")
        import json
        meta = json.loads((map_dir / "heightmap.json").read_text())
        hmd = {"observed": np.isfinite(hm), **meta}
        un = unmapped_poses(rnd, hmd, align, args.refusals, rng)
        out["unmapped"] = figures(views(loc, rnd, un, T_bc, align, "u", cam))
        print(f"unmapped ground ({len(un)} views whose footprint the map never observed): "
              f"{out['unmapped']['accepted']} accepted" + (f" (error RMS {out['unmapped']['rms_cm']:.0f} cm, "
                                                           f"{out['unmapped']['false']} false)"
                                                           if out['unmapped']['accepted'] else ""))
        other = []
        for s in (9, 11):
            r2 = ViewRenderer(firefighter_area(s), noise_seed=s)
            other += views(loc, r2, random_poses(r2, args.refusals, rng, alt_m=(3.0, 12.0), tilt_deg=10.0), T_bc, align,
                           f"w{s}_", cam)
        out["other_worlds"] = figures(other)
        print(f"other worlds (seeds 9, 11; {len(other)} views): {out['other_worlds']['accepted']} accepted")
        total = sum(out[k]["queries"] for k in out)
        false = out["in_sequence"]["false"] + out["single_shot"]["false"] + out["unmapped"]["accepted"] + \
            out["other_worlds"]["accepted"]
        print(f"precision: {false} false localisations in {total} queries")
    # latency over the link: the query flight's keyframes as three vehicles (phases spread), 1 Hz each
    lat = stream_latency(map_dir, [query, query, query])
    print(f"link: {lat['vehicles']} vehicles at {lat['rate_hz']:.0f} Hz, {lat['answered']} of {lat['sent']} answered; "
          f"latency keyframe sent -> pose received median {lat['latency_ms_median']:.0f} ms, p95 "
          f"{lat['latency_ms_p95']:.0f} ms, max {lat['latency_ms_max']:.0f} ms; localiser busy "
          f"{lat['localiser_busy_share'] * 100:.0f} % of one core; {lat['dropped_behind']} dropped behind")
    cpu = out["in_sequence"]["cpu_ms_median"]
    print(f"rate: {1000.0 / cpu:.1f} queries per second per core (in sequence, median CPU {cpu:.0f} ms)")
    # scale: the place index grown to 10,000 images
    with tempfile.TemporaryDirectory() as tmp:
        big = Path(tmp) / "map.sqlite"
        shutil.copy(map_dir / "map.sqlite", big)
        for f in ("heightmap.npy", "heightmap.json"):
            shutil.copy(map_dir / f, Path(tmp) / f)
        with Localiser(big) as loc:
            n0 = len(loc.index)
        grow_s = grow_index(big, 10_000)
        with Localiser(big) as loc:
            assert len(loc.index) == 10_000
            rows, _ = in_sequence(loc, query, align, "mav1")
            f = figures(rows)
            secs = [r[3] for r in rows]
        print(f"scale: index grown from {n0} to 10000 images ({grow_s:.0f} s); in sequence {f['accepted']} of "
              f"{f['queries']} localised, {f['false']} false; CPU per query median {np.median(secs) * 1e3:.0f} ms, "
              f"p95 {np.percentile(secs, 95) * 1e3:.0f} ms")
    if args.flight:
        in_flight(map_dir, data, 3, args.flight)
    return 0



# ------------------------------------------------------------------------------- in flight

def _flight_job(args):
    """One vision flight in a process of its own (the bench's): (name, results, map rows, truth)."""
    import cv2
    cv2.setNumThreads(1)
    name, seed, trajectory, url, out = args
    from tools.fly import FlyOptions, run_flight
    f = run_flight(Path(out), FlyOptions(nav="vision", trajectory=trajectory, seed=seed, ground_url=url,
                                         ground_name=name, tlog=False))
    rows = f.nav_node.ground.map_rows() if f.nav_node.ground is not None else np.zeros((0, 8))
    est = np.array([(r.t_s, *r.p_ned_m) for r in f.nav_node.rows], float).reshape(-1, 4)
    res = {k: v for k, v in f.results.items()
           if k in ("navigation", "ground", "landed", "wall_time_s", "sim_time_s", "trajectory")}
    return name, res, rows, est, f.truth


def in_flight(map_dir: Path, data: Path, vehicles: int = 3, trajectory: str = "loops", workdir: Path | None = None):
    """`vehicles` vision flights at once, each streaming its keyframes at 1 Hz to one ground station
    (this process, one localiser thread), and one more without the ground link for the drift
    without global updates. Prints the figures."""
    import multiprocessing as mp
    from tools.groundstation import GroundStation
    align = map_to_world(map_dir, data)
    gs = GroundStation(map_dir, "tcpin:127.0.0.1:0")
    tmp = Path(workdir or tempfile.mkdtemp(prefix="sfly-ground-flight-"))
    # the world is the scenario's seed: every vehicle flies seed 1's, each its own path
    paths = [trajectory, "figure8", "short", "loop"][:vehicles]
    jobs = [(f"mav{k}", 1, paths[k - 1], gs.url, str(tmp / f"mav{k}")) for k in range(1, vehicles + 1)]
    jobs.append(("alone", 1, trajectory, None, str(tmp / "alone")))
    t0 = time.monotonic()
    try:
        with mp.get_context("spawn").Pool(len(jobs)) as pool:
            out = pool.map(_flight_job, jobs)
        busy = float(np.sum(gs.latency_s))
        line = gs.summary_line()
    finally:
        gs.close()
    wall = time.monotonic() - t0
    R, t, s = align
    print(f"in flight: {vehicles} vision flights ({trajectory}) at 1 Hz each to one ground station, {wall:.0f} s; {line}; "
          f"localiser busy {busy:.0f} s of {wall:.0f} s")
    figures_out = {}
    for name, res, rows, est, truth in out:
        nav = res.get("navigation", {})
        drift = nav.get("final_drift_m", float("nan"))
        if name == "alone":
            print(f"  without global updates (seed 1): final drift {drift:.2f} m over {nav.get('path_length_m', 0):.0f} m, "
                  f"RMS ATE {nav.get('ate_rmse_m', float('nan')):.2f} m")
            figures_out[name] = {"final_drift_m": drift, "ate_rmse_m": nav.get("ate_rmse_m")}
            continue
        g = res["ground"]
        f = {"final_drift_m": drift, "ate_rmse_m": nav.get("ate_rmse_m"), "ground": g}
        if len(rows):
            p_world = s * rows[:, 1:4] @ R.T + t
            idx = np.clip(np.searchsorted(truth[:, 0], rows[:, 0]), 0, len(truth) - 1)
            err = np.linalg.norm(p_world - truth[idx, 1:4], axis=1)
            f |= {"global_rms_m": float(np.sqrt(np.mean(err ** 2))), "global_max_m": float(err.max()),
                  "global_final_m": float(err[-1])}
        figures_out[name] = f
        print(f"  {name} ({res.get('trajectory')}): {g['sent']} keyframes sent, {g['accepted']} localised, {g['applied']} applied, "
              f"{g['unanswered']} unanswered; global pose error RMS {f.get('global_rms_m', float('nan')) * 100:.1f} cm "
              f"max {f.get('global_max_m', float('nan')) * 100:.1f} cm; local estimate final drift {drift:.2f} m, "
              f"RMS ATE {nav.get('ate_rmse_m', float('nan')):.2f} m")
    return figures_out


if __name__ == "__main__":
    sys.exit(main())
