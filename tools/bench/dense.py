"""The dense mapping stages on their own: a rendered synthetic flight over the firefighter
area with TRUE poses, through stereo -> occupancy -> height map -> mesh -> texture, timed
per stage and measured against the world's DEM and orthophoto.

    python -m tools.bench.dense [--seed 1] [--spacing 0.6] [--baseline 0.3] [--free-every 4]
                                [--frames N] [--out DIR]

Flight: seven lanes along north over the 42 x 32 m area (NED north -3..39, east -3..29),
4.5 m apart from east -1.5 to 25.5, from 2 m south to 2 m north of it, each at its own height of 5-12 m above the datum
and at least 3 m above the highest surface within 3 m of its track (the tower lane flies at
11.3 m); heading along the lane with +-15 deg of seeded yaw and +-3 deg of roll and pitch;
a stereo frame every `spacing` metres of track (0.6 m: 3 Hz at 1.8 m/s). The pair is the
airframe's if it is a nadir pair (both cameras parallel to cam0), else a nadir pair made
here with the airframe's stereo intrinsics at +-baseline/2 along camera x (EuRoC's
calibrations, with their distortion). Images are rendered by the real renderer with the
cameras' noise (bridge.camera), seeded.

Measured, on one thread (numba and OpenCV set to 1; CPU time of the thread, so a busy
neighbour on the machine does not count): the render (the simulator's, for scale), and
ours per stereo frame: rectification, SGBM, sub-pixel refinement, points, the occupancy
update; then the height map, the mesh, the texture per view and the files. Against the
truth, over the 42 x 32 m area: the height error at each observed cell centre (the
heightmap minus the DEM's bilinear height there; RMS, 95th percentile, also split into cells
where the DEM is smooth and cells on an edge, where it spans more than 0.2 m within the
cell), the observed share of the area, and the texture error: the mean absolute difference
between the mesh's grey per cell and the orthophoto's mean over the cell.

`evaluate_heightmap` and `evaluate_texture` are what tools/bench/mapping.py can call on any
height map in the world frame.
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numba
import numpy as np

from airframes.firefly import CAM0, STEREO
from airframes.spec import CameraSpec
from bridge.camera import CameraModel, HeightFieldRenderer
from bridge.world import World
from bridge.worldgen import AREA_SIZE_M, AREA_SW_NED, firefighter_area
from common.rotations import dcm_to_quat, euler_to_quat, quat_to_dcm
from companion.euroc import CameraInfo
from groundstation.mapping.heightmap import HeightMap, extract_heightmap, save_heightmap, save_heightmap_png
from groundstation.mapping.mesh import heightmap_mesh
from groundstation.mapping.occupancy import GridSpec, OccupancyConfig, OccupancyGrid
from groundstation.mapping.stereo import StereoConfig, StereoRig, to_map
from groundstation.mapping.texture import TextureBuilder, View, write_obj

AREA_N = (AREA_SW_NED[0], AREA_SW_NED[0] + AREA_SIZE_M[0])      # -3 .. 39
AREA_E = (AREA_SW_NED[1], AREA_SW_NED[1] + AREA_SIZE_M[1])      # -3 .. 29
STEP_M = 0.1           # DEM points this much apart in height, 2 cm apart on the ground: a step
CLEAR_M = 0.1          # cells whose centre is this far from a step hold one surface


# --------------------------------------------------------------------------- cameras and flight

def camera_info(spec: CameraSpec) -> CameraInfo:
    """The CameraInfo a recording writes for a CameraSpec (its sensor.yaml)."""
    return CameraInfo(name=spec.name, width=spec.width_px, height=spec.height_px, rate_hz=spec.rate_hz,
                      intrinsics=(spec.fx, spec.fy, spec.cx, spec.cy), distortion=spec.dist,
                      T_BS=np.array(spec.T_body_camera, dtype=float))


def _parallel_to_cam0(spec: CameraSpec) -> bool:
    R0 = np.array(CAM0.T_body_camera)[:3, :3]
    R = np.array(spec.T_body_camera)[:3, :3]
    return bool(np.allclose(R, R0, atol=1e-6))


def nadir_pair(baseline_m: float = 0.3) -> tuple[CameraSpec, CameraSpec, str]:
    """(left, right, what): the airframe's stereo pair if it is nadir, else one made here."""
    if _parallel_to_cam0(STEREO.left) and _parallel_to_cam0(STEREO.right):
        return STEREO.left, STEREO.right, f"airframe's nadir pair, baseline {STEREO.baseline_m:.3f} m"
    T0 = np.array(CAM0.T_body_camera, dtype=float)
    x_body = T0[:3, 0]                                   # camera x in the body frame
    specs = []
    for src, sign in ((STEREO.left, -1.0), (STEREO.right, 1.0)):
        T = T0.copy()
        T[:3, 3] = T0[:3, 3] + sign * baseline_m / 2 * x_body
        specs.append(CameraSpec(name=src.name, width_px=src.width_px, height_px=src.height_px, rate_hz=4.0,
                                fx=src.fx, fy=src.fy, cx=src.cx, cy=src.cy, dist=src.dist,
                                T_body_camera=tuple(tuple(float(x) for x in row) for row in T)))
    return specs[0], specs[1], (f"nadir pair made here (the airframe's is not nadir), baseline {baseline_m:.3f} m, "
                                "the airframe's stereo intrinsics")


def flight(world: World, seed: int = 1, spacing_m: float = 0.6, lane_gap_m: float = 4.5) -> list[np.ndarray]:
    """T_world_body (4 x 4) of every stereo frame of the lawn-mower flight (module docstring)."""
    rng = np.random.default_rng(seed)
    lanes = np.arange(AREA_E[0] + 1.5, AREA_E[1] - 2.0, lane_gap_m)
    nominal = (6.0, 9.0, 12.0, 5.0, 8.0, 11.0, 7.0, 10.0)
    out = []
    for k, e in enumerate(lanes):
        nn = np.arange(AREA_N[0] - 2.0, AREA_N[1] + 2.0 + 1e-9, spacing_m)
        if k % 2:
            nn = nn[::-1]
        band = np.stack(np.meshgrid(np.arange(AREA_N[0] - 2, AREA_N[1] + 2, 0.1),
                                    np.arange(e - 3.0, e + 3.0, 0.1)), axis=-1).reshape(-1, 2)
        alt = max(nominal[k % len(nominal)], float(world.height_at(band[:, 0], band[:, 1]).max()) + 3.0)
        heading = 0.0 if k % 2 == 0 else math.pi
        for n in nn:
            q = euler_to_quat(math.radians(rng.uniform(-3, 3)), math.radians(rng.uniform(-3, 3)),
                              heading + math.radians(rng.uniform(-15, 15)))
            T = np.eye(4)
            T[:3, :3] = quat_to_dcm(q)
            T[:3, 3] = (n + rng.uniform(-0.2, 0.2), e + rng.uniform(-0.3, 0.3), -alt + rng.uniform(-0.2, 0.2))
            out.append(T)
    return out


# --------------------------------------------------------------------------- truth

def area_cells(hm: HeightMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(in-area mask, north grid, east grid) of a height map's cell centres."""
    n = hm.north_m()[:, None] * np.ones((1, hm.shape[1]))
    e = hm.east_m()[None, :] * np.ones((hm.shape[0], 1))
    inside = (n >= AREA_N[0]) & (n <= AREA_N[1]) & (e >= AREA_E[0]) & (e <= AREA_E[1])
    return inside, n, e


def true_heights(world: World, hm: HeightMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In the world frame (the height map's datum must be the world's: down 0), per cell:
    the DEM's height at the centre, its highest point within the cell's footprint, and the
    distance (m) from the centre to the nearest step of the DEM (neighbouring DEM points more
    than STEP_M apart: a roof edge, a wall, a box; not a slope)."""
    _, n, e = area_cells(hm)
    h = world.height_at(n, e)
    k = max(1, int(round(hm.cell_m / world.m_per_px)))
    dem = world.height_m
    r = np.clip(np.rint((n - world.north0_m) / world.m_per_px).astype(int), 0, dem.shape[0] - 1)
    c = np.clip(np.rint((e - world.east0_m) / world.m_per_px).astype(int), 0, dem.shape[1] - 1)
    top = cv2.dilate(dem, np.ones((k, k), np.uint8))[r, c]
    step = np.zeros(dem.shape, bool)
    dn = np.abs(np.diff(dem, axis=0)) > STEP_M
    de = np.abs(np.diff(dem, axis=1)) > STEP_M
    step[:-1] |= dn
    step[1:] |= dn
    step[:, :-1] |= de
    step[:, 1:] |= de
    dist = cv2.distanceTransform((~step).astype(np.uint8), cv2.DIST_L2, 5) * world.m_per_px
    return h, top, dist[r, c]


def evaluate_heightmap(hm: HeightMap, world: World) -> dict:
    """Height error against the DEM over the area (the map frame must be the world's NED):
    at the cell centres (all observed cells, and those at least CLEAR_M from a DEM step,
    whose footprint holds one surface), and against the highest DEM point in each cell."""
    inside, _, _ = area_cells(hm)
    h_true, h_top, dist = true_heights(world, hm)
    est = hm.height_m.astype(np.float64) + (0.0 - hm.datum_down_m)    # heights above world down 0
    obs = inside & np.isfinite(est)
    err = (est - h_true)[obs]
    err_top = (est - h_top)[obs]
    clear = (dist >= CLEAR_M)[obs]

    def stats(x):
        if not x.size:
            return math.nan, math.nan
        return float(np.sqrt(np.mean(x ** 2))), float(np.percentile(np.abs(x), 95))

    rms, p95 = stats(err)
    rms_c, p95_c = stats(err[clear])
    rms_e, p95_e = stats(err[~clear])
    rms_t, p95_t = stats(err_top)
    return {"rms_m": rms, "p95_m": p95, "observed": float(obs.sum() / inside.sum()),
            "mean_m": float(err.mean()) if err.size else math.nan,
            "within_10cm": float(np.mean(np.abs(err) <= 0.10)) if err.size else math.nan,
            "clear_rms_m": rms_c, "clear_p95_m": p95_c, "near_step_rms_m": rms_e, "near_step_p95_m": p95_e,
            "near_step_share": float(np.mean(~clear)) if err.size else math.nan,
            "top_rms_m": rms_t, "top_p95_m": p95_t}


def true_cell_grey(world: World, hm: HeightMap) -> np.ndarray:
    """The orthophoto's mean over each height-map cell (k x k texels around its centre)."""
    _, n, e = area_cells(hm)
    k = max(1, int(round(hm.cell_m / world.m_per_px)))
    box = cv2.blur(world.texture.astype(np.float32), (k, k), borderType=cv2.BORDER_REPLICATE)
    r = np.clip(np.rint((n - world.north0_m) / world.m_per_px).astype(int), 0, box.shape[0] - 1)
    c = np.clip(np.rint((e - world.east0_m) / world.m_per_px).astype(int), 0, box.shape[1] - 1)
    return box[r, c]


def evaluate_texture(cell_grey: np.ndarray, hm: HeightMap, world: World) -> dict:
    """Mean absolute grey difference (DN) of the mesh's colour per cell against the orthophoto,
    over the area's textured cells."""
    inside, _, _ = area_cells(hm)
    truth = true_cell_grey(world, hm)
    ok = inside & np.isfinite(cell_grey)
    d = np.abs(cell_grey[ok].astype(np.float64) - truth[ok])
    return {"mad_dn": float(d.mean()) if d.size else math.nan,
            "median_dn": float(np.median(d)) if d.size else math.nan,
            "textured": float(ok.sum() / inside.sum())}


# --------------------------------------------------------------------------- the run

def run(seed: int = 1, spacing_m: float = 0.6, baseline_m: float = 0.3, free_every: int = 4,
        frames: int | None = None, out: Path | None = None, stereo: StereoConfig = StereoConfig(),
        min_hits: int = 5, log=print) -> dict:
    numba.set_num_threads(1)
    cv2.setNumThreads(1)
    world = firefighter_area(seed)
    renderer = HeightFieldRenderer(world)
    left, right, pair_what = nadir_pair(baseline_m)
    rng = np.random.default_rng(seed)
    cam_l, cam_r = CameraModel(left, renderer, rng.spawn(1)[0]), CameraModel(right, renderer, rng.spawn(1)[0])
    info_l, info_r = camera_info(left), camera_info(right)
    rig = StereoRig(info_l, info_r, stereo)
    poses = flight(world, seed, spacing_m)
    if frames:
        poses = poses[:: max(1, len(poses) // frames)][:frames]
    spec = GridSpec((AREA_N[0] - 2.0, AREA_N[1] + 2.0), (AREA_E[0] - 2.0, AREA_E[1] + 2.0), (-12.0, 1.0), 0.1)
    grid = OccupancyGrid(spec, OccupancyConfig(free_every=free_every))
    log(f"dense bench: seed {seed}, {len(poses)} stereo frames, {pair_what}; grid {spec.shape} at "
        f"{spec.cell_m} m, free space from one ray in {free_every}")
    T_bl = np.array(left.T_body_camera, dtype=float)
    t = {k: [] for k in ("render", "rectify", "sgbm", "refine", "points", "occupancy")}
    views, npts = [], []
    tick = time.thread_time
    for T_wb in poses:
        q = dcm_to_quat(T_wb[:3, :3])
        t0 = tick()
        Rl, pl = cam_l.camera_pose(q, T_wb[:3, 3])
        Rr, pr = cam_r.camera_pose(q, T_wb[:3, 3])
        img_l = cam_l.expose(renderer.render_radiance(Rl, pl, cam_l.rays)[0])
        img_r = cam_r.expose(renderer.render_radiance(Rr, pr, cam_r.rays)[0])
        t1 = tick()
        rl, rr = rig.rectify(img_l, img_r)
        t2 = tick()
        raw = rig._sgbm.compute(rl, rr)
        t3 = tick()
        disp = rig.disparity(rl, rr)        # SGBM again + refinement; the refinement is the difference
        t4 = tick()
        T_wc = T_wb @ T_bl
        cloud = to_map(rig.cloud_from_disparity(disp, rl), T_wc, stereo.max_slope_deg)
        t5 = tick()
        grid.insert(cloud.points_m, cloud.origin_m)
        t6 = tick()
        del raw
        for k, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, (t4 - t3) - (t3 - t2), t5 - t4, t6 - t5)):
            t[k].append(dt)
        npts.append(len(cloud.points_m))
        views.append(View(img_l, info_l, T_wc))
    t0 = tick()
    hm = extract_heightmap(grid, min_hits=min_hits, datum_down_m=0.0)
    t_hm = tick() - t0
    auto = extract_heightmap(grid, min_hits=min_hits).datum_down_m
    t0 = tick()
    mesh = heightmap_mesh(hm)
    t_mesh = tick() - t0
    t0 = tick()
    tb = TextureBuilder(hm, mesh)
    tb.add(views[0])                        # compiles the kernels (cached on disk after the first run)
    t_first = tick() - t0
    tb = TextureBuilder(hm, mesh)
    t0 = tick()
    for v in views:
        tb.add(v)
    t_tex_views = tick() - t0
    t0 = tick()
    tm = tb.result()
    t_tex_result = tick() - t0
    folder = Path(out) if out else Path(tempfile.mkdtemp(prefix="sfly-dense-"))
    t0 = tick()
    save_heightmap(hm, folder)
    save_heightmap_png(hm, folder / "heightmap.png")
    write_obj(tm, folder)
    t_files = tick() - t0
    h = evaluate_heightmap(hm, world)
    tx = evaluate_texture(tm.cell_grey, hm, world)
    ms = {k: 1000.0 * float(np.median(v[1:] if len(v) > 1 else v)) for k, v in t.items()}
    res = {"frames": len(poses), "points_per_frame": float(np.mean(npts)), "ms": ms,
           "heightmap_s": t_hm, "mesh_s": t_mesh, "texture_ms_per_view": 1000.0 * t_tex_views / len(views),
           "texture_result_s": t_tex_result, "files_s": t_files, "first_view_s": t_first,
           "height": h, "texture": tx, "auto_datum_down_m": auto, "faces": len(mesh.faces),
           "textured_faces": tm.textured_share, "folder": str(folder)}
    ours = ms["rectify"] + ms["sgbm"] + ms["refine"] + ms["points"] + ms["occupancy"]
    log(f"per stereo frame (median, one thread): render {ms['render']:.1f} ms (simulator) | rectify "
        f"{ms['rectify']:.1f}, SGBM {ms['sgbm']:.1f}, refinement {ms['refine']:.1f}, points {ms['points']:.1f}, "
        f"occupancy {ms['occupancy']:.1f} ms = {ours:.1f} ms; {res['points_per_frame']:.0f} points a frame")
    log(f"after the flight: height map {t_hm:.2f} s, mesh {t_mesh:.2f} s ({len(mesh.faces)} faces), texture "
        f"{res['texture_ms_per_view']:.1f} ms per view + {t_tex_result:.2f} s, files {t_files:.2f} s")
    log(f"height vs DEM over the area: observed {h['observed'] * 100:.1f} %; at cell centres RMS "
        f"{h['rms_m'] * 100:.1f} cm, p95 {h['p95_m'] * 100:.1f} cm, mean {h['mean_m'] * 100:+.1f} cm, within 10 cm "
        f"{h['within_10cm'] * 100:.1f} %; cells >= {CLEAR_M} m from a DEM step RMS {h['clear_rms_m'] * 100:.1f} / p95 "
        f"{h['clear_p95_m'] * 100:.1f} cm, the {h['near_step_share'] * 100:.1f} % nearer RMS "
        f"{h['near_step_rms_m'] * 100:.1f} / p95 {h['near_step_p95_m'] * 100:.1f} cm; against each cell's highest "
        f"DEM point RMS {h['top_rms_m'] * 100:.1f} / p95 {h['top_p95_m'] * 100:.1f} cm")
    log(f"texture vs orthophoto: mean |diff| {tx['mad_dn']:.1f} DN (median {tx['median_dn']:.1f}), textured "
        f"{tx['textured'] * 100:.1f} % of the area, {tm.textured_share * 100:.1f} % of the faces; datum rule "
        f"without a given datum: down {auto:+.3f} m (true ground 0..-0.06)")
    log(f"files in {folder}")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.dense", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--spacing", type=float, default=0.6, help="metres of track between stereo frames")
    ap.add_argument("--baseline", type=float, default=0.3, help="baseline of the nadir pair made here [m]")
    ap.add_argument("--free-every", type=int, default=4, help="trace one free-space ray in this many")
    ap.add_argument("--min-hits", type=int, default=5)
    ap.add_argument("--frames", type=int, default=None, help="use only this many frames, spread over the flight")
    ap.add_argument("--out", type=Path, default=None, help="folder for heightmap.* and mesh.* (default: a temp dir)")
    a = ap.parse_args(argv)
    run(a.seed, a.spacing, a.baseline, a.free_every, a.frames, a.out, min_hits=a.min_hits)
    return 0


if __name__ == "__main__":
    sys.exit(main())
