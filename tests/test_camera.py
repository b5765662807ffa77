"""Cameras: the pinhole + radtan model against OpenCV, exact rendering of the height field
(box corners where the model puts them, depth on the DEM, relative pose from OpenCV's
essential matrix), and the sensor (saturation, seeded noise, time stamps, motion blur).

All worlds are built here (flat planes, boxes, a hill, undulating textured ground); none
comes from bridge/worldgen.py.
"""
from __future__ import annotations

import dataclasses
import math

import cv2
import numba
import numpy as np
import pytest

from airframes.firefly import CAM0, FIREFLY, STEREO
from airframes.spec import CameraSpecError, Exposure
from bridge.camera import (
    CameraError,
    CameraModel,
    HeightFieldRenderer,
    PinholeRadtan,
    StereoCameraModel,
)
from bridge.world import World

M = 0.02                                           # grid spacing of every test world
R_DOWN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])   # cam0 level: x east, y south, z down
# a level body's camera looking forward, pitched 20 deg down (the old forward stereo mount): columns x
# right (east), y down tilted back, z forward 20 deg down
R_FORWARD_20 = np.array([[0.0, -math.sin(math.radians(20)), math.cos(math.radians(20))], [1.0, 0.0, 0.0],
                         [0.0, math.cos(math.radians(20)), math.sin(math.radians(20))]])


def rot(axis, deg) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    return cv2.Rodrigues(a / np.linalg.norm(a) * math.radians(deg))[0]


def angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def noise_texture(shape, seed=0) -> np.ndarray:
    """Multi-octave value noise, 30..230: corners at every scale."""
    rng = np.random.default_rng(seed)
    acc = np.zeros(shape, np.float32)
    for cells, amp in ((4, 0.3), (16, 0.3), (64, 0.25), (256, 0.25)):
        small = rng.random((max(2, shape[0] // cells), max(2, shape[1] // cells))).astype(np.float32)
        acc += amp * cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    acc -= acc.min()
    return (30 + 200 * acc / acc.max()).astype(np.uint8)


def grid(size_m=20.0):
    n = round(size_m / M) + 1
    return n, -size_m / 2                          # cells per side, NED of cell (0, 0)


def flat_world(height=0.0, texture=None, size_m=20.0) -> World:
    """texture: None for value noise, "cells" for independent random cells, or a constant."""
    n, o = grid(size_m)
    if texture is None:
        tex = noise_texture((n, n))
    elif texture == "cells":
        tex = np.random.default_rng(1).integers(30, 230, (n, n), dtype=np.uint8)
    else:
        tex = np.full((n, n), texture, np.uint8)
    return World(np.full((n, n), height, np.float32), tex, M, o, o)


BOX_ROWS, BOX_COLS, BOX_H = (-50, 49), (-75, 74), 2.0   # cell index ranges around the centre


def box_world() -> tuple[World, np.ndarray]:
    """Dark flat ground, a 2 m box with a bright top; its top corners lie on cell centres.
    Returns the world and the four top corners in NED (in order around the box)."""
    n, o = grid(20.0)
    c = n // 2
    r0, r1 = c + BOX_ROWS[0], c + BOX_ROWS[1]
    c0, c1 = c + BOX_COLS[0], c + BOX_COLS[1]
    h = np.zeros((n, n), np.float32)
    h[r0:r1 + 1, c0:c1 + 1] = BOX_H
    tex = np.full((n, n), 40, np.uint8)
    tex[r0:r1 + 1, c0:c1 + 1] = 200
    corners = np.array([[o + r * M, o + cc * M, -BOX_H] for r, cc in ((r0, c0), (r0, c1), (r1, c1), (r1, c0))])
    return World(h, tex, M, o, o), corners


def rich_world(seed=3) -> World:
    """Undulating textured ground, a smooth hill (curved patches) and boxes."""
    n, o = grid(24.0)
    rng = np.random.default_rng(seed)
    small = rng.random((6, 6)).astype(np.float32)
    h = 0.08 * cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32) * M + o
    h += 1.5 * np.exp(-((yy - 4.0) ** 2 + (xx + 3.0) ** 2) / 2.0)
    for _ in range(8):
        bh, bw = rng.integers(40, 150, 2)
        r, c = rng.integers(0, n - bh), rng.integers(0, n - bw)
        h[r:r + bh, c:c + bw] = h[r:r + bh, c:c + bw].max() + rng.uniform(0.3, 3.0)
    return World(h.astype(np.float32), noise_texture((n, n), seed), M, o, o)


@pytest.fixture(scope="module")
def cam() -> PinholeRadtan:
    return PinholeRadtan.from_spec(CAM0)


# --------------------------------------------------------------------------- camera model

def test_projection_is_opencvs_with_points_behind_as_nan(cam):
    """project() is cv2.projectPoints (the model the renderer's ray table inverts, below), with
    the points behind the camera NaN and the others in their places."""
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-1.2, 1.2, 2000), rng.uniform(-0.7, 0.7, 2000), np.ones(2000)])
    pts *= rng.uniform(0.5, 30.0, (2000, 1))
    pts[::7, 2] *= -1.0
    ours = cam.project(pts)
    assert np.all(np.isnan(ours[::7])) and not np.isnan(np.delete(ours, np.s_[::7], axis=0)).any()
    assert np.allclose(cam.project(np.array([[0.0, 0.0, 3.0]])), [[cam.cx, cam.cy]])
    # the distortion is the camera's: with it off, the pinhole
    plain = PinholeRadtan(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    x = np.array([[0.3, -0.2, 2.0]])
    assert np.allclose(plain.project(x), [[cam.fx * 0.15 + cam.cx, cam.fy * -0.1 + cam.cy]])
    assert np.abs(cam.project(x) - plain.project(x)).max() > 0.5


def test_ray_table_round_trip(cam):
    rays = cam.ray_table()
    assert rays.shape == (480, 752, 3) and rays.dtype == np.float32
    assert np.abs(np.linalg.norm(rays, axis=2) - 1.0).max() < 1e-6
    v, u = np.mgrid[0:480, 0:752]
    back = cam.project(rays.reshape(-1, 3).astype(np.float64)).reshape(480, 752, 2)
    assert np.abs(back[..., 0] - u).max() < 1e-3 and np.abs(back[..., 1] - v).max() < 1e-3
    assert rays is cam.ray_table()                                  # computed once


def test_airframe_cameras(cam):
    assert [c.name for c in FIREFLY.cameras] == ["cam0", "cam1", "cam2"]
    assert (CAM0.width_px, CAM0.height_px, CAM0.rate_hz) == (752, 480, 30.0)
    T = np.array(CAM0.T_body_camera)
    assert np.allclose(T[:3, 2], [0, 0, 1]) and np.allclose(T[:3, 0], [0, 1, 0])   # looks down, x right
    assert T[2, 3] > 0                                              # under the CG
    hfov, _, dfov = cam.fov_deg()
    assert 85 < hfov < 110 and dfov > 100                           # wide-angle (EuRoC cam0 lens)
    # the mapping pair: nadir beside cam0 and parallel to it, the baseline along camera x (body right),
    # cam2 to the right of cam1 (a rectified left/right pair), at 3 Hz: every 10th cam0 trigger
    assert STEREO.baseline_m == pytest.approx(0.30) and STEREO.rate_hz == 3.0
    assert CAM0.rate_hz % STEREO.rate_hz == 0
    T1, T2 = np.array(STEREO.left.T_body_camera), np.array(STEREO.right.T_body_camera)
    assert np.array_equal(T1[:3, :3], T[:3, :3]) and np.array_equal(T2[:3, :3], T[:3, :3])
    right_in_left = T1[:3, :3].T @ (T2[:3, 3] - T1[:3, 3])
    assert np.allclose(right_in_left, [0.30, 0.0, 0.0])
    with pytest.raises(CameraSpecError):
        dataclasses.replace(CAM0, T_body_camera=((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, -1, 0), (0, 0, 0, 1)))


# --------------------------------------------------------------------------- rendering

def hits_ned(R, p, rays, depth):
    """World points of every pixel from its depth (along camera z) and its ray."""
    pts_cam = rays.astype(np.float64) * (depth / rays[..., 2])[..., None]
    with np.errstate(invalid="ignore"):            # no hit: inf depth, NaN point
        return p + pts_cam @ R.T


def test_flat_ground_depth_is_the_plane_depth(cam):
    world = flat_world(height=0.25)
    r = HeightFieldRenderer(world, background_dn=7)
    rays = cam.ray_table()
    R = rot([0.3, 1.0, 0.2], 12.0) @ R_DOWN
    p = np.array([1.1, -0.7, -6.0])
    img, depth = r.render(R, p, rays)
    d = rays.astype(np.float64) @ R.T                           # world directions
    s = (-0.25 - p[2]) / d[..., 2]
    expected = s * rays[..., 2]
    assert np.isfinite(depth).all()
    assert np.abs(depth - expected).max() < 1e-4
    # a camera looking up at the sky sees nothing: depth inf, background value
    img, depth = r.render(rot([1, 0, 0], 180) @ R_DOWN, p, rays)
    assert np.isinf(depth).all() and (img == 7).all()


def test_depth_lies_on_the_dem(cam):
    world = rich_world()
    r = HeightFieldRenderer(world)
    rays = cam.ray_table()
    for R, p in ((rot([0.2, 1.0, 0.0], 25.0) @ rot([0, 0, 1], 40) @ R_DOWN, np.array([2.0, -1.5, -7.0])),
                 (rot([1.0, 0.3, 0.0], 8.0) @ R_DOWN, np.array([4.0, -3.0, -3.5]))):
        img, depth = r.render(R, p, rays)
        ok = np.isfinite(depth)
        assert ok.mean() > 0.8                                       # the rest looks past the edge
        pts = hits_ned(R, p, rays, depth)[ok]
        gap = pts[:, 2] + world.height_at(pts[:, 0], pts[:, 1])
        assert np.abs(gap).max() < 1e-3
        assert img.std() > 10                                        # textured, not background


@numba.njit
def _first_hit_brute(X0, Y0, Z0, dX, dY, dD, H):
    """Reference: every patch under the ray in order from the camera, each checked by the
    sign of the gap at its ends (and at the vertex of the quadratic) before solving."""
    P, Q = H.shape[0] - 1, H.shape[1] - 1
    s = 0.0
    for _ in range(200000):
        X, Y = X0 + s * dX, Y0 + s * dY
        i = math.floor(X + (1e-7 if dX > 0 else -1e-7))
        j = math.floor(Y + (1e-7 if dY > 0 else -1e-7))
        if i < 0 or j < 0 or i >= P or j >= Q:
            return np.inf
        sx = ((i + 1 if dX > 0 else i) - X0) / dX if dX != 0 else np.inf
        sy = ((j + 1 if dY > 0 else j) - Y0) / dY if dY != 0 else np.inf
        T = min(sx, sy) - s
        h00, h10, h01, h11 = H[i, j], H[i + 1, j], H[i, j + 1], H[i + 1, j + 1]
        u, v = X - i, Y - j
        b, c, d = h10 - h00, h01 - h00, h00 - h10 - h01 + h11
        C = Z0 - s * dD - (h00 + b * u + c * v + d * u * v)
        B = -dD - (b * dX + c * dY + d * (u * dY + v * dX))
        A = -d * dX * dY
        if C <= 0:
            return s
        hi = -1.0
        tv = -B / (2 * A) if A > 0 else -1.0
        if (A * T + B) * T + C <= 0:
            hi = T
        elif 0 < tv < T and (A * tv + B) * tv + C <= 0:
            hi = tv
        if hi >= 0:
            lo = 0.0
            for _k in range(200):                  # bisection to the first sign change
                mid = 0.5 * (lo + hi)
                if (A * mid + B) * mid + C > 0:
                    lo = mid
                else:
                    hi = mid
            return s + hi
        s += T
    return np.inf


def test_render_equals_brute_force_first_hit(cam):
    """The pyramid, the tile cones and the fast paths only skip work: every depth equals the
    first root found by visiting every patch under the ray."""
    world = rich_world(seed=11)
    r = HeightFieldRenderer(world)
    rays = cam.ray_table()
    H = world.height_m.astype(np.float64)
    for R, p in ((rot([0.3, 1.0, 0.1], 30.0) @ rot([0, 0, 1], -50) @ R_DOWN, np.array([-1.0, 2.0, -9.0])),
                 (R_FORWARD_20, np.array([-6.0, -4.0, -2.5]))):   # forward, grazing
        _, depth = r.render(R, p, rays)
        d = rays[::7, ::7].astype(np.float64) @ R.T
        ref = np.array([_first_hit_brute((p[0] - world.north0_m) / M, (p[1] - world.east0_m) / M, -p[2],
                                         x[0] / M, x[1] / M, x[2], H) for x in d.reshape(-1, 3)])
        ref = ref.reshape(d.shape[:2]) * rays[::7, ::7, 2]
        ours = depth[::7, ::7].astype(np.float64)
        assert np.array_equal(np.isinf(ours), np.isinf(ref))
        fin = np.isfinite(ref)
        assert fin.mean() > 0.5
        assert np.abs(ours[fin] - ref[fin]).max() < 1e-4       # float32 depth; in fact ~2e-6 m


def brute_depth(world, R, p, rays):
    """Depth (along camera z) of every ray by _first_hit_brute, started where the ray enters
    the grid's footprint (the reference starts on the grid)."""
    H = world.height_m.astype(np.float64)
    P, Q = H.shape[0] - 1, H.shape[1] - 1
    X0, Y0, Z0 = (p[0] - world.north0_m) / M, (p[1] - world.east0_m) / M, -p[2]
    d = rays.reshape(-1, 3).astype(np.float64) @ R.T
    out = np.full(len(d), np.inf)
    for n, (dn, de, dd) in enumerate(d):
        dX, dY = dn / M, de / M
        s_in, s_out = 0.0, np.inf
        for o, dv, hi in ((X0, dX, P), (Y0, dY, Q)):
            if dv != 0.0:
                a, b = -o / dv, (hi - o) / dv
                s_in, s_out = max(s_in, min(a, b)), min(s_out, max(a, b))
            elif not 0.0 <= o <= hi:
                s_in = np.inf
        if s_in < s_out:
            out[n] = s_in + _first_hit_brute(X0 + s_in * dX, Y0 + s_in * dY, Z0 - s_in * dd, dX, dY, dd, H)
    return out.reshape(rays.shape[:2]) * rays[..., 2]


@pytest.mark.parametrize("where", ["outside", "partial-tiles", "other-tiles"])
def test_render_equals_brute_force_elsewhere(cam, where):
    """The same comparison from a camera outside the world's footprint (rays enter through
    its edge), for a ray table that is not a whole number of tiles, and with other tile
    sizes (4 x 4 tiles split into 2 x 2 at edges)."""
    world = rich_world(seed=7)
    rays = cam.ray_table()
    kw = {}
    if where == "outside":            # 1.5 m off the corner of least north and east, looking in and down
        z = np.array([1.0, 1.0, 1.0]) / math.sqrt(3.0)
        x = np.array([-1.0, 1.0, 0.0]) / math.sqrt(2.0)
        R = np.column_stack([x, np.cross(z, x), z])
        p = np.array([world.north0_m - 1.5, world.east0_m - 1.5, -3.0])
        rays = rays[::5, ::5].copy()
    elif where == "partial-tiles":
        R, p = rot([0.3, 1.0, 0.1], 30.0) @ rot([0, 0, 1], -50) @ R_DOWN, np.array([-1.0, 2.0, -9.0])
        rays = rays[3:170:3, 5:301:3].copy()          # 56 x 99 rays
    else:
        R, p = rot([0.3, 1.0, 0.1], 30.0) @ rot([0, 0, 1], 20) @ R_DOWN, np.array([1.0, -2.0, -5.0])
        rays = rays[::4, ::4].copy()
        kw = dict(tile=8, subtile=4, quad=2)
    _, depth = HeightFieldRenderer(world, **kw).render(R, p, rays)
    ref = brute_depth(world, R, p, rays)
    assert np.array_equal(np.isinf(depth), np.isinf(ref))
    fin = np.isfinite(ref)
    assert fin.mean() > 0.3
    assert np.abs(depth[fin] - ref[fin]).max() < 1e-4


def test_single_and_multi_threaded_renders_agree(cam):
    """One thread and two (forced: a worker may run with one) render the same image bit for bit."""
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread on this machine (NUMBA_NUM_THREADS)")
    world = rich_world()
    r = HeightFieldRenderer(world)
    R, p = rot([0.2, 1.0, 0.0], 25.0) @ R_DOWN, np.array([2.0, -1.5, -7.0])
    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        a = r.render(R, p, cam.ray_table())
        numba.set_num_threads(2)
        assert numba.get_num_threads() == 2
        b = r.render(R, p, cam.ray_table())
    finally:
        numba.set_num_threads(n)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_box_corners_project_where_the_model_predicts(cam):
    world, corners = box_world()
    r = HeightFieldRenderer(world)
    rays = cam.ray_table()
    R = rot([1.0, -0.4, 0.0], 6.0) @ rot([0, 0, 1], 17.0) @ R_DOWN      # tilted, edges slanted in the image
    p = np.array([0.3, -0.4, -6.0])                                      # above the box top: walls hidden
    _, depth = r.render(R, p, rays)
    predicted = cam.project((corners - p) @ R)                           # R^T (x - p), row-wise
    assert np.all((predicted > 20) & (predicted < [732, 460]))

    # 1. the top face's outline from the depth image: boundary points of the pixels whose
    # hit is on the top, undistorted, one straight line per edge, corners = intersections
    top = hits_ned(R, p, rays, depth)[..., 2] < -(BOX_H - 1e-3)
    v, u = np.nonzero(top[:, :-1] != top[:, 1:])
    pts = [np.column_stack([u + 0.5, v])]
    v, u = np.nonzero(top[:-1, :] != top[1:, :])
    pts.append(np.column_stack([u, v + 0.5]))
    pts = np.concatenate(pts).astype(np.float64)
    lines = []
    for k in range(4):
        a, b = predicted[k], predicted[(k + 1) % 4]
        ab = (b - a) / np.linalg.norm(b - a)
        rel = pts - a
        along = rel @ ab
        dist = np.abs(rel[:, 0] * ab[1] - rel[:, 1] * ab[0])
        sel = (dist < 3) & (along > 5) & (along < np.linalg.norm(b - a) - 5)
        assert sel.sum() > 50
        xy = cam.undistort_pixels(pts[sel])
        vx, vy, x0, y0 = cv2.fitLine(xy.astype(np.float32), cv2.DIST_L2, 0, 1e-9, 1e-9).ravel()
        lines.append(np.cross([x0, y0, 1.0], [x0 + vx, y0 + vy, 1.0]))
    found = []
    for k in range(4):
        c = np.cross(lines[(k - 1) % 4], lines[k])
        found.append(cam.project(np.array([[c[0] / c[2], c[1] / c[2], 1.0]]))[0])
    err = np.linalg.norm(np.array(found) - predicted, axis=1)
    assert err.max() < 0.1, err

    # 2. the corners in the image itself, by cv2.cornerSubPix from a guess 1 px off. One ray
    # per pixel gives hard, aliased edges; around each corner the pixels are rendered with
    # 4 x 4 rays each (the renderer takes any ray table) and averaged, as a lens and a
    # finite pixel would
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    ss, half = 4, 12
    err = []
    for corner in predicted:
        u0, v0 = np.round(corner).astype(int) - half
        sub_px = (np.arange(2 * half * ss) + 0.5) / ss - 0.5
        uu, vv = np.meshgrid(u0 + sub_px, v0 + sub_px)
        window = cam.unproject_rays(np.column_stack([uu.ravel(), vv.ravel()]))
        window = window.reshape(2 * half * ss, 2 * half * ss, 3).astype(np.float32)
        patch, _ = r.render_radiance(R, p, window)
        patch = patch.reshape(2 * half, ss, 2 * half, ss).mean(axis=(1, 3)).astype(np.float32)
        guess = (corner - [u0, v0] + [0.8, -0.7]).astype(np.float32).reshape(1, 1, 2)
        found = cv2.cornerSubPix(patch, guess, (5, 5), (-1, -1), crit).reshape(2) + [u0, v0]
        err.append(np.linalg.norm(found - corner))
    assert max(err) < 0.5, err


def test_relative_rotation_from_the_essential_matrix(cam):
    world = rich_world(seed=5)
    r = HeightFieldRenderer(world)
    rays = cam.ray_table()
    R1 = rot([0, 0, 1], 30.0) @ R_DOWN
    p1 = np.array([0.5, 0.5, -6.0])
    dR = rot([0.4, 1.0, 0.7], 4.0)                         # in camera 1's frame
    R2 = R1 @ dR
    p2 = p1 + R1 @ np.array([0.35, -0.1, 0.05])
    img1, _ = r.render(R1, p1, rays)
    img2, _ = r.render(R2, p2, rays)
    a = cv2.goodFeaturesToTrack(img1, 1000, 0.01, 8)
    b, status, _ = cv2.calcOpticalFlowPyrLK(img1, img2, a, None, winSize=(21, 21), maxLevel=3)
    ok = status.ravel() == 1
    assert ok.sum() > 300
    x1 = cam.undistort_pixels(a.reshape(-1, 2)[ok])
    x2 = cam.undistort_pixels(b.reshape(-1, 2)[ok])
    E, mask = cv2.findEssentialMat(x1, x2, np.eye(3), cv2.RANSAC, 0.999, 0.5 / CAM0.fx)
    _, R_est, t_est, _ = cv2.recoverPose(E, x1, x2, np.eye(3), mask=mask)
    R_true = R2.T @ R1                                      # x2 = R x1 + t (camera 1 -> camera 2)
    assert angle_deg(R_est.T @ R_true) < 0.5
    t_true = R2.T @ (p1 - p2)
    assert math.degrees(math.acos(float(t_est.ravel() @ t_true / np.linalg.norm(t_true)))) < 5.0


def test_renderer_rejects_bad_input(cam):
    r = HeightFieldRenderer(flat_world())
    with pytest.raises(CameraError):
        r.render(np.eye(3) * 2, np.zeros(3), cam.ray_table())
    with pytest.raises(CameraError):
        r.render(np.eye(3), np.zeros(3), cam.ray_table().astype(np.float64))


# --------------------------------------------------------------------------- sensor

def still(q=(1.0, 0.0, 0.0, 0.0), p=(0.0, 0.0, -5.0)):
    return lambda t: (np.array(q), np.array(p))


def test_exposure_saturates_and_noise_is_seeded():
    world = flat_world(texture=150)
    r = HeightFieldRenderer(world)
    bright = dataclasses.replace(CAM0, exposure=Exposure(gain=2.0), noise_sigma=2.0)
    f = CameraModel(bright, r, rng=np.random.default_rng(4)).capture(1.0, still())
    assert f.image.dtype == np.uint8 and (f.image == 255).mean() > 0.999   # 300 DN clips at 255
    spec = dataclasses.replace(CAM0, noise_sigma=2.0)
    a = CameraModel(spec, r, rng=np.random.default_rng(7)).capture(1.0, still()).image
    b = CameraModel(spec, r, rng=np.random.default_rng(7)).capture(1.0, still()).image
    c = CameraModel(spec, r, rng=np.random.default_rng(8)).capture(1.0, still()).image
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    expected = math.sqrt(2.0 ** 2 + 150 * spec.exposure.gain / spec.exposure.electrons_per_dn)
    assert a.astype(float).std() == pytest.approx(expected, rel=0.1)      # read + shot noise
    assert abs(a.astype(float).mean() - 150) < 0.2
    clean = CameraModel(spec, r, noise=False).capture(1.0, still()).image
    assert (clean == 150).all()


def test_noise_is_the_generators_standard_normal_stream():
    """The noisy exposure draws one standard normal per pixel, row by row, from the camera's
    Generator (in numba): the image equals the model evaluated with
    rng.standard_normal(shape), and the Generator ends where that call leaves it."""
    r = HeightFieldRenderer(flat_world())
    spec = dataclasses.replace(CAM0, noise_sigma=3.0, exposure=Exposure(gain=1.5, black_level_dn=4.0))
    model = CameraModel(spec, r, rng=np.random.default_rng(21))
    radiance = np.random.default_rng(2).uniform(0.0, 200.0, (480, 752)).astype(np.float32)
    img = model.expose(radiance)
    ref_rng = np.random.default_rng(21)
    e = spec.exposure
    sig = radiance.astype(np.float64) * e.gain
    x = e.black_level_dn + sig + ref_rng.standard_normal(radiance.shape) * np.sqrt(
        spec.noise_sigma ** 2 + sig * e.gain / e.electrons_per_dn)
    ref = np.floor(np.clip(x, 0.0, 255.0) + 0.5).astype(np.uint8)
    diff = np.abs(img.astype(int) - ref)
    assert diff.max() <= 1 and (diff > 0).mean() < 1e-4      # float32 radiance vs float64: rounding ties only
    assert model.rng.bit_generator.state == ref_rng.bit_generator.state


def test_frame_time_and_pose():
    r = HeightFieldRenderer(flat_world())
    spec = dataclasses.replace(CAM0, time_offset_s=0.004, exposure=Exposure(exposure_s=0.003))
    calls = []

    def state_at(t):
        calls.append(t)
        return np.array([1.0, 0, 0, 0]), np.array([2.0 * t, 0.0, -5.0])

    f = CameraModel(spec, r, rng=1).capture(1.25, state_at)
    assert f.t_ns == 1_250_000_000 + 1_500_000 + 4_000_000      # mid-exposure + camera-IMU offset
    assert calls == [pytest.approx(1.2515)]
    R, p = f.pose
    assert np.allclose(R, R_DOWN)                               # level body: cam0's mounting
    assert np.allclose(p, [2.0 * 1.2515, 0.0, -5.0 + 0.05])     # lever arm 5 cm under the CG
    assert f.camera == "cam0" and f.depth_m.shape == (480, 752)
    left, right = StereoCameraModel(STEREO, r, rng=2).capture(1.25, state_at)
    assert (left.camera, right.camera) == ("cam1", "cam2") and left.t_ns == right.t_ns
    assert np.linalg.norm(left.pose[1] - right.pose[1]) == pytest.approx(0.30)
    assert np.allclose(left.pose[0], R_DOWN) and np.allclose(right.pose[0], R_DOWN)   # both parallel to cam0


def test_motion_blur_averages_over_the_exposure():
    r = HeightFieldRenderer(flat_world(height=0.0, texture="cells"))
    spec = dataclasses.replace(CAM0, motion_blur=True, exposure=Exposure(exposure_s=0.02, reference_exposure_s=0.02))
    moving = lambda t: (np.array([1.0, 0, 0, 0]), np.array([4.0 * t, 0.0, -2.0]))   # 8 cm per exposure
    sharp = CameraModel(dataclasses.replace(spec, motion_blur=False), r, noise=False).capture(0.5, moving)
    blurred = CameraModel(spec, r, noise=False, blur_samples=5).capture(0.5, moving)
    assert blurred.t_ns == sharp.t_ns and np.allclose(blurred.pose[1], sharp.pose[1])
    assert np.array_equal(blurred.depth_m, sharp.depth_m)         # depth at the stamped time
    grad = lambda im: np.abs(np.diff(im.astype(float), axis=0)).mean()   # north = image up
    assert grad(blurred.image) < 0.8 * grad(sharp.image)
    assert np.array_equal(CameraModel(spec, r, noise=False).capture(0.5, still(p=(0, 0, -2.0))).image,
                          CameraModel(dataclasses.replace(spec, motion_blur=False), r, noise=False)
                          .capture(0.5, still(p=(0, 0, -2.0))).image)
