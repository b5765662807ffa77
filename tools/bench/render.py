"""Camera rendering cost: ms per frame for the downward camera (cam0, 752x480) and the
nadir mapping stereo pair (cam1 + cam2; beside it, the forward pair pitched 20 deg down that
the airframe had before, for comparison), on one core and on all cores, at 3 m, 6 m (the vision
demo), 12 m (the top of the survey) and 15 m above the terrain; the same along the survey
that `sfly record` flies over the default world (the firefighter area); the cost of a whole
cam0 capture (render + exposure + noise); and whether three vehicles' cam0 at 30 Hz fit in
one core.

    python -m tools.bench.render [--frames 20] [--repeats 5] [--seed 1]

The machine may be shared: every pose is rendered `repeats` times, in passes over all
poses, and its minimum is kept (other jobs only ever add time). Costs are CPU time, the
calling thread's on one thread (time.thread_time: what the frame takes from the core, not
what a busy neighbour adds to the wall clock) and the process's on all cores (the sum over
the threads); wall-clock times are printed beside them.

The world is synthetic and built here (not bridge/worldgen.py): the default world's size,
62 m x 52 m at 2 cm/px, ground undulating by 6 cm under a multi-octave texture, 36
buildings 2-6 m wide and 2-8.3 m tall with flat roofs, and 80 pieces of clutter 0.2-1 m.
"ground only" renders the same poses over the same ground (under another texture) without
the buildings and the clutter: what a frame costs when no ray has to get past anything on
its way down, so no tighter bound on where the first hits lie can make it cheaper.

Poses: random positions over the middle of the world, random heading, roll and pitch of
a few degrees, the altitude counted from the terrain under the vehicle. Each case renders
the same poses; the first render of a case is not timed. "survey": `frames` poses evenly
spaced in time along companion.survey.survey_path(seed) over bridge.worldgen's
firefighter_area(seed) (2-12 m above the datum, at least 2 m above the structures), with
roll and pitch of a few degrees: the default scenario's views, trees, roofs and walls.
"""
from __future__ import annotations

import argparse
import sys
import time

import cv2
import numba
import numpy as np

import dataclasses
import math

from airframes.firefly import CAM0, CAM1, CAM2
from bridge.camera import CameraModel, HeightFieldRenderer, PinholeRadtan
from bridge.world import World
from bridge.worldgen import firefighter_area
from common.rotations import euler_to_quat, quat_to_dcm
from companion.survey import ObstacleHeights, survey_path

BUDGET_FPS = 3 * 30.0          # three vehicles' downward cameras


def forward_pair(baseline_m: float = 0.11, pitch_deg: float = 20.0):
    """The forward stereo pair the airframe had until issue 16 (EuRoC's VI-Sensor: 0.11 m, pitched
    20 deg down, 10 cm ahead of the CG): what the nadir pair is compared with."""
    a = math.radians(pitch_deg)
    R = ((0.0, -math.sin(a), math.cos(a)), (1.0, 0.0, 0.0), (0.0, math.cos(a), math.sin(a)))
    T = lambda y: tuple(R[i] + ((0.10, y, 0.02)[i],) for i in range(3)) + ((0.0, 0.0, 0.0, 1.0),)
    return (dataclasses.replace(CAM1, name="cam1", T_body_camera=T(-baseline_m / 2)),
            dataclasses.replace(CAM2, name="cam2", T_body_camera=T(baseline_m / 2)))


def _noise(rng, shape, cells_amps) -> np.ndarray:
    acc = np.zeros(shape, np.float32)
    for cell, amp in cells_amps:
        small = rng.random((max(2, round(shape[0] / cell) + 2), max(2, round(shape[1] / cell) + 2)))
        acc += amp * cv2.resize(small.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    acc -= acc.min()
    return acc / max(float(acc.max()), 1e-9)


def synthetic_world(seed: int = 1, m_per_px: float = 0.02, size_m=(62.0, 52.0), buildings: int = 36,
                    clutter: int = 80) -> World:
    rows, cols = round(size_m[0] / m_per_px) + 1, round(size_m[1] / m_per_px) + 1
    rng = np.random.default_rng(seed)
    h = 0.06 * _noise(rng, (rows, cols), ((150, 1.0), (400, 1.2), (900, 1.0)))     # 6 cm undulation
    for k in range(buildings + clutter):
        big = k < buildings
        extent = rng.uniform(2.0, 6.0, 2) if big else rng.uniform(0.3, 1.5, 2)
        top = rng.uniform(2.0, 8.3) if big else rng.uniform(0.2, 1.0)
        bh, bw = (extent / m_per_px).astype(int)
        r, c = rng.integers(0, rows - bh), rng.integers(0, cols - bw)
        h[r:r + bh, c:c + bw] = h[r:r + bh, c:c + bw].max() + top
    tex = 18 + 220 * _noise(rng, (rows, cols), ((2, 0.15), (8, 0.25), (32, 0.25), (128, 0.2), (512, 0.15)))
    return World(h.astype(np.float32), tex.astype(np.uint8), m_per_px, -size_m[0] / 2, -size_m[1] / 2)


def poses(world: World, altitude_m: float, n: int, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        north, east = rng.uniform(-15.0, 15.0), rng.uniform(-12.0, 12.0)
        q = euler_to_quat(rng.normal(0, 0.05), rng.normal(0, 0.05), rng.uniform(-np.pi, np.pi))
        out.append((q, np.array([north, east, -(world.height_at(north, east) + altitude_m)])))
    return out


def survey_poses(world: World, n: int, seed: int):
    """n body poses evenly spaced in time along the seeded survey over `world` (vehicle 1's origin
    is the world's), with roll and pitch of a few degrees."""
    path = survey_path(seed, heights=ObstacleHeights(world))
    rng = np.random.default_rng(seed)
    out = []
    for t in np.linspace(0.0, path.duration_s(), n + 2)[1:-1]:
        p, _, yaw = path.sample(t)
        out.append((euler_to_quat(rng.normal(0, 0.05), rng.normal(0, 0.05), yaw), p))
    return out


def camera_poses(spec, body_poses):
    T = np.array(spec.T_body_camera)
    res = []
    for q, p in body_poses:
        R_wb = quat_to_dcm(q)
        res.append((R_wb @ T[:3, :3], p + R_wb @ T[:3, 3]))
    return res


def _cpu_clock(threads: int):
    return time.thread_time if threads == 1 else time.process_time


def time_passes(fns, threads: int, repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """(CPU s, wall s) of each fn(), each the minimum over `repeats` passes over all of them
    (a pass renders every pose once, so one pose's renders are spread over the run and a
    slow spell of the machine's neighbours does not hit them all)."""
    clock = _cpu_clock(threads)
    cpu = np.full(len(fns), np.inf)
    wall = np.full(len(fns), np.inf)
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            c0, w0 = clock(), time.perf_counter()
            fn()
            w1, c1 = time.perf_counter(), clock()
            cpu[k], wall[k] = min(cpu[k], c1 - c0), min(wall[k], w1 - w0)
    return cpu, wall


def time_case(renderer, rays_list, cam_poses_list, threads: int, repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """(CPU s, wall s) per frame, one entry per pose (a frame renders every camera in the list)."""
    for rays, cam_poses in zip(rays_list, cam_poses_list):
        renderer.render(*cam_poses[0], rays)                 # warm-up (JIT or cache load, pages)

    def frame(k):
        for rays, cam_poses in zip(rays_list, cam_poses_list):
            renderer.render(*cam_poses[k], rays)
    return time_passes([lambda k=k: frame(k) for k in range(len(cam_poses_list[0]))], threads, repeats)


def time_capture(model: CameraModel, body_poses, repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """(CPU s, wall s) per cam0 capture (render + exposure + noise), one thread."""
    model.capture(0.0, lambda t: body_poses[0])
    return time_passes([lambda b=b: model.capture(0.0, lambda t: b) for b in body_poses], 1, repeats)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20, help="poses per case")
    ap.add_argument("--repeats", type=int, default=5, help="renders per pose (the minimum is kept)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    world = synthetic_world(args.seed)
    t_world = time.perf_counter() - t0
    t0 = time.perf_counter()
    renderer = HeightFieldRenderer(world)
    t_pyr = time.perf_counter() - t0
    rays = {s.name: PinholeRadtan.from_spec(s).ray_table() for s in (CAM0, CAM1, CAM2)}
    FWD1, FWD2 = forward_pair()
    t0 = time.perf_counter()
    renderer.render(np.eye(3), np.array([0.0, 0.0, -20.0]), rays["cam0"])
    t_first = time.perf_counter() - t0
    cores = numba.config.NUMBA_NUM_THREADS
    print(f"world {world.shape[1]}x{world.shape[0]} cells ({world.m_per_px * 100:.0f} cm/px), "
          f"built in {t_world:.1f} s; pyramid {renderer.levels} levels in {t_pyr:.2f} s; "
          f"first render (JIT or cache load) {t_first:.1f} s; {cores} cores; "
          f"per pose the minimum of {args.repeats} renders")
    ground = HeightFieldRenderer(synthetic_world(args.seed, buildings=0, clutter=0))
    t0 = time.perf_counter()
    default = firefighter_area(args.seed)
    views = [(f"{a:g} m", renderer, ground, poses(world, a, args.frames, args.seed)) for a in (3.0, 6.0, 12.0, 15.0)]
    views.append(("survey", HeightFieldRenderer(default), None, survey_poses(default, args.frames, args.seed)))
    print(f"default world (survey) {default.shape[1]}x{default.shape[0]} cells, built with its renderer and "
          f"path in {time.perf_counter() - t0:.1f} s")
    print(f"{'case':<44s} {'threads':>7s} {'cpu mean':>9s} {'cpu med':>8s} {'cpu p95':>8s} "
          f"{'wall mean':>10s} {'frames/s':>9s}   (ms; frames/s from wall)")
    for view, r_full, r_ground, body in views:
        cases = [("mono cam0 752x480", r_full, [rays["cam0"]], [camera_poses(CAM0, body)], {1, cores}),
                 ("mono cam0, ground only", r_ground, [rays["cam0"]], [camera_poses(CAM0, body)], {1}),
                 ("stereo cam1+cam2 nadir (per pair)", r_full, [rays["cam1"], rays["cam2"]],
                  [camera_poses(CAM1, body), camera_poses(CAM2, body)], {1, cores}),
                 ("stereo forward 20 deg (per pair)", r_full, [rays["cam1"], rays["cam2"]],
                  [camera_poses(FWD1, body), camera_poses(FWD2, body)], {1})]
        for name, r, rl, pl, thread_counts in cases:
            if r is None:
                continue
            for threads in sorted(thread_counts):
                numba.set_num_threads(threads)
                try:
                    cpu, wall = time_case(r, rl, pl, threads, args.repeats)
                finally:
                    numba.set_num_threads(cores)
                cpu, wall = cpu * 1e3, wall * 1e3
                label = f"{name}, {view}"
                print(f"{label:<44s} {threads:>7d} {cpu.mean():9.1f} {np.median(cpu):8.1f} "
                      f"{np.percentile(cpu, 95):8.1f} {wall.mean():10.1f} {1e3 / wall.mean():9.1f}")

    # the whole capture: render + exposure + noise, one core
    numba.set_num_threads(1)
    capture = {}
    try:
        for view, r_full, _, body in views:
            model = CameraModel(CAM0, r_full, rng=np.random.default_rng(args.seed))
            cpu, wall = time_capture(model, body, args.repeats)
            capture[view] = cpu.mean() * 1e3
            radiance = np.full(model.rays.shape[:2], 100.0, np.float32)
            sensor, _ = time_passes([lambda m=model, r=radiance: m.expose(r)], 1, 5 * args.repeats)
            sensor = float(sensor[0])
            print(f"cam0 capture (render + exposure + noise), {view}, 1 thread: cpu "
                  f"{cpu.mean() * 1e3:.1f} ms (median {np.median(cpu) * 1e3:.1f}, p95 {np.percentile(cpu, 95) * 1e3:.1f}), "
                  f"wall {wall.mean() * 1e3:.1f} ms; of which exposure + noise {sensor * 1e3:.1f} ms")
    finally:
        numba.set_num_threads(cores)

    print(f"budget: {BUDGET_FPS:.0f} downward frames/s (3 vehicles x 30 Hz) on one core: "
          f"< {1e3 / BUDGET_FPS:.1f} ms per capture")
    for view, ms in capture.items():
        load = BUDGET_FPS * ms / 1e3
        print(f"  {view}: {ms:.1f} ms/capture (cpu) -> {load * 100:.0f} % of a core: "
              f"{'fits' if load < 1.0 else 'does NOT fit'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
