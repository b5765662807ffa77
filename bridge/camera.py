"""Cameras: the pinhole + radial-tangential model, exact ray casting of the World's height
field, and the sensor (exposure, saturation, noise, motion blur, time stamps).

Frames: the camera frame is OpenCV's (x right, y down, z out of the lens); a camera's pose
is R_world_cam (v_ned = R @ v_cam) and its optical centre p_cam_ned. Rays are cast from
the optical centre through every pixel centre (pixel (0, 0)'s centre is at u = v = 0, as
cv2.projectPoints has it) and intersected exactly with the bilinear height field.

Renderer. The height field is the bilinear surface through the grid's cell centres (the
World contract); patch (i, j) spans rows i..i+1 and columns j..j+1. A pyramid holds, per
level l >= 1, the maximum and minimum over blocks of 2^l x 2^l patches and the maximum over
each block's 3x3 neighbourhood (level 0 is one patch: its bounds come from its four
corners). One ray: conservative descent of the maximum pyramid (a block is skipped while
the ray stays above its maximum; the ray is advanced to where it reaches the maximum and
the block is split; after a skip it climbs while it is above the parent's maximum); a block
with min == max is a plane, hit exactly; where the stretch between reaching a block's
maximum and its minimum crosses only a few patches, the patches along it are solved in
turn. In one patch the gap ray - surface is a quadratic in the ray parameter; its first
root is taken in closed, numerically stable form. No step is approximate: the result is
the first intersection with the bilinear surface to rounding (a test compares it with
solving every patch along the ray).

Coherence. All rays of a pinhole camera leave the same point, so the rays of an image tile
lie within an angle a of its mean direction c. For rays that point down (polar angle at
most 80 deg) the tile is marched in descent below the camera: where they have descended
by t, the tile's rays lie in a horizontal disc of radius t * a / cos^2(polar angle) about
c's point (the ground projection u -> u_h / u_down stretches angles by at most that). The
disc is clear of the terrain while its height is above the 3x3-neighbourhood maximum of
the block its centre is in, provided the block is at least as wide as the disc's radius.
Other tiles use the ball of radius s * a about o + s c, s the ray parameter. Marching
this "fat ray" through the pyramid gives a lower bound on every first hit in the tile:
16 x 16 tiles, then 8 x 8, then 4 x 4 where the 8 x 8 bound stopped at an edge. From the
bound every ray first tries the patch it is over (most rays hit there); those that miss
walk on patch by patch, together (below), and those still going after 32 patches run the
pyramid descent. The bounds are conservative, so the result is the same as marching every
ray from the camera, only faster.

Lanes. The 64 rays of an 8 x 8 tile are lanes (row by row, so a row of results is one
store) that go through each stage together, and the common path is split into loops of one
kind each: loops without loads (the patch under the start point and where the ray leaves
it; the root of the patch's quadratic, without branches; the texel weights), which the
compiler turns into SIMD code, and loops that only load (the corner heights, the texels),
in which the loads of independent rays overlap instead of each waiting at the end of one
ray's chain (this CPU has no fast gather). The texels of the first patches are prefetched
before the solve, so they are in cache when the hits are shaded. The stages, and the
scalar descent, are inlined into the kernel (numba's inline="always"): as calls, passing
their arrays (several words each) cost about a tenth of a frame, at the price of about 15 s
more compilation on first use (cached after that). The ray table is laid out
per tile in these lanes once per camera; the pyramid keeps a block's maximum, minimum and
neighbourhood maximum in one 16-byte record, so a block costs one cache line. The rays
that miss their first patch (in the default world 14 % of cam0's at 3 m, 24 % at 6 m,
46 % at 15 m: near clutter and walls, where the tile's bound stops at the top of something
in its block neighbourhood) walk on as lanes too: each round is the first-patch test again
over the lanes still going, packed to the front; where the rays are far (a pixel spans
more than a cell: beyond 9 m for cam0), they first skip the clear 8 x 8-patch blocks
together. Only the few still going after 32 patches (long descents, past roof edges) take
the scalar pyramid descent. These rays are most of the cost above 6 m.

No level of detail: every ray meets the grid's own surface, however far it goes. A
coarser level (a grid of 2^l-cell blocks, mean or subsampled heights) is a surface each of
whose points has a point of the fine surface at the same height only within the block's
diagonal, 2^l sqrt(2) cells: for level 1 at 2 cm that is 5.7 cm, 1.7 px at 15 m under
cam0's nadir pixel (3.3 cm, 1.6 cells), more for nearer surfaces, so no level could be used
there under a sub-pixel bound on where a hit may move.

Sensor: exposure scale, black level, saturation and rounding to 8 bits; read and shot
noise draw one standard normal per pixel, row by row, from the camera's seeded Generator
inside the numba kernel (numpy's ziggurat and stream, so the same numbers as
rng.standard_normal(shape)), without an intermediate array.

Depth is the hit's distance along the camera z axis (what a depth camera reports), +inf
where the ray leaves the world (off the grid, or into the sky); such pixels read
`background_dn`.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numba
import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic

from airframes.spec import CameraSpec, StereoSpec
from bridge.world import World
from common.errors import SflyError
from common.rotations import quat_to_dcm


class CameraError(SflyError):
    """A camera that cannot be built or used (bad shapes, a pose that is not a rotation)."""


# --------------------------------------------------------------------------- camera model

_RAY_TABLES: dict[tuple, np.ndarray] = {}     # (w, h, K, dist) -> the shared ray table (0.24 s to make; not written to)


class PinholeRadtan:
    """Pinhole camera with OpenCV's radial-tangential distortion (k1, k2, p1, p2)."""

    def __init__(self, width_px: int, height_px: int, fx: float, fy: float, cx: float, cy: float,
                 dist=(0.0, 0.0, 0.0, 0.0)):
        self.width = int(width_px)
        self.height = int(height_px)
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.dist = np.array(dist, dtype=np.float64).reshape(4)
        self.K = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
        self._rays: np.ndarray | None = None

    @classmethod
    def from_spec(cls, spec: CameraSpec) -> PinholeRadtan:
        return cls(spec.width_px, spec.height_px, spec.fx, spec.fy, spec.cx, spec.cy, spec.dist)

    def project(self, points_cam) -> np.ndarray:
        """Points in the camera frame (N, 3) -> pixels (N, 2) by cv2.projectPoints; NaN for points
        not in front."""
        import cv2
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        uv = np.full((len(p), 2), np.nan)
        front = p[:, 2] > 0
        if front.any():
            zero = np.zeros(3)
            uv[front] = cv2.projectPoints(p[front], zero, zero, self.K, self.dist)[0].reshape(-1, 2)
        return uv

    def undistort_pixels(self, pixels) -> np.ndarray:
        """Pixels (N, 2) -> ideal normalised coordinates (N, 2), iterated to convergence."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        return cv2.undistortPoints(px, self.K, self.dist, None, None, criteria=crit).reshape(-1, 2)

    def unproject_rays(self, pixels=None) -> np.ndarray:
        """Unit rays in the camera frame through pixels (N, 2) -> (N, 3); without pixels, the
        (H, W, 3) float32 table of rays through every pixel centre (computed once, shared:
        do not write to it)."""
        if pixels is not None:
            xy = self.undistort_pixels(pixels)
            r = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
            return r / np.linalg.norm(r, axis=1, keepdims=True)
        if self._rays is None:
            key = (self.width, self.height, self.K.tobytes(), self.dist.tobytes())
            rays = _RAY_TABLES.get(key)     # (a stereo pair's two cameras, every rig of the process: one table)
            if rays is None:
                v, u = np.mgrid[0:self.height, 0:self.width]
                px = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
                rays = self.unproject_rays(px).reshape(self.height, self.width, 3).astype(np.float32)
                _RAY_TABLES[key] = rays
            self._rays = rays
        return self._rays

    def ray_table(self) -> np.ndarray:
        """The (H, W, 3) float32 ray table the renderer takes."""
        return self.unproject_rays()

    def fov_deg(self) -> tuple[float, float, float]:
        """(horizontal, vertical, diagonal) field of view through the outer pixel edges."""
        w, h = self.width, self.height
        r = self.unproject_rays(np.array([[-0.5, self.cy], [w - 0.5, self.cy], [self.cx, -0.5],
                                          [self.cx, h - 0.5], [-0.5, -0.5], [w - 0.5, h - 0.5]]))
        ang = lambda a, b: math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0))))
        return ang(r[0], r[1]), ang(r[2], r[3]), ang(r[4], r[5])


# --------------------------------------------------------------------------- numba kernels

_FASTMATH = {"contract", "arcp", "nsz"}   # FMA and reciprocals; never assumes away inf or NaN
_NUDGE = 1e-7        # grid cells: the point used to pick the block a ray is in, ahead of it
_MAX_STEPS = 1 << 16     # a grazing ray across the whole grid takes ~2e4
_COARSE = 3              # far lanes first skip the clear blocks of this level (8 x 8 patches) ...
_COARSE_STEPS = 8        # ... for up to this many blocks
_LANE_WALK = 32          # patches the lanes that miss their first one walk on, together, before the march
_DISC_MAX_RAD = math.radians(80.0)   # tiles with rays steeper than this bound by descent
_WALK_PATCHES = 6.0      # solve patch by patch when the stretch to search crosses fewer boundaries
_REFINE_GAP_M = 0.2      # an 8 x 8 cone stopped by a maximum this far above its block's minimum is split


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _slab(X0, Y0, dX, dY, P, Q):
    """Ray parameter interval [s_in, s_out] inside the grid footprint [0, P] x [0, Q]."""
    s_in = 0.0
    s_out = np.inf
    if dX != 0.0:
        a = -X0 / dX
        b = (P - X0) / dX
        s_in = max(s_in, min(a, b))
        s_out = min(s_out, max(a, b))
    elif X0 < 0.0 or X0 > P:
        return np.inf, -np.inf
    if dY != 0.0:
        a = -Y0 / dY
        b = (Q - Y0) / dY
        s_in = max(s_in, min(a, b))
        s_out = min(s_out, max(a, b))
    elif Y0 < 0.0 or Y0 > Q:
        return np.inf, -np.inf
    return s_in, s_out


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _below_plane(Z0, rate, s, h):
    """First s' >= s where Z0 - s' * rate <= h (inf if never)."""
    if Z0 - s * rate <= h:
        return s
    if rate > 0.0:
        return (Z0 - h) / rate
    return np.inf


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _exit(X0, Y0, dX, dY, iX, iY, bi, bj, lvl, P, Q):
    """Ray parameter where the ray leaves block (bi, bj) of level lvl."""
    sx = np.inf
    if dX > 0.0:
        sx = (min((bi + 1) << lvl, P) - X0) * iX
    elif dX < 0.0:
        sx = ((bi << lvl) - X0) * iX
    sy = np.inf
    if dY > 0.0:
        sy = (min((bj + 1) << lvl, Q) - Y0) * iY
    elif dY < 0.0:
        sy = ((bj << lvl) - Y0) * iY
    return min(sx, sy)


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _corners(H, i, j):
    return (np.float64(H[i, j]), np.float64(H[i + 1, j]), np.float64(H[i, j + 1]),
            np.float64(H[i + 1, j + 1]))


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _patch_root(X0, Y0, Z0, dX, dY, dD, s, bi, bj, h00, h10, h01, h11):
    """Smallest t >= 0 where the ray from s meets the bilinear surface of patch (bi, bj)
    (corner heights h00 at (bi, bj), h10 at (bi + 1, bj), ...) continued beyond the patch,
    inf if never. Along the ray the gap ray - surface is f(t) = A t^2 + B t + C with
    f(0) = C; the root is taken in its numerically stable form."""
    u = X0 + s * dX - bi
    v = Y0 + s * dY - bj
    b = h10 - h00
    c = h01 - h00
    d = h00 - h10 - h01 + h11
    C = (Z0 - s * dD) - (h00 + b * u + c * v + d * u * v)
    if C <= 0.0:
        return 0.0             # on or under the surface already
    B = -dD - (b * dX + c * dY + d * (u * dY + v * dX))
    A = -d * dX * dY
    disc = B * B - 4.0 * A * C
    if disc < 0.0:
        return np.inf
    if B < 0.0:
        return 2.0 * C / (math.sqrt(disc) - B)      # the smaller positive root (or the linear one)
    if A < 0.0:
        return (B + math.sqrt(disc)) / (-2.0 * A)  # moving away, but the surface curves down onto the ray
    return np.inf


@njit(cache=True, error_model="numpy", fastmath=_FASTMATH)
def _walk(X0, Y0, Z0, dX, dY, dD, iX, iY, nX, nY, s, s_end, P, Q, H):
    """Patch by patch (level 0, Amanatides-Woo stepping) from s to s_end: the first hit,
    or -1. A patch is solved only where the ray gets below the patch's maximum."""
    i = min(max(int(X0 + s * dX + nX), 0), P - 1)
    j = min(max(int(Y0 + s * dY + nY), 0), Q - 1)
    if dX > 0.0:
        tx, ddx, sx = (i + 1 - X0) * iX, iX, 1
    elif dX < 0.0:
        tx, ddx, sx = (i - X0) * iX, -iX, -1
    else:
        tx, ddx, sx = np.inf, np.inf, 0
    if dY > 0.0:
        ty, ddy, sy = (j + 1 - Y0) * iY, iY, 1
    elif dY < 0.0:
        ty, ddy, sy = (j - Y0) * iY, -iY, -1
    else:
        ty, ddy, sy = np.inf, np.inf, 0
    for _ in range(_MAX_STEPS):
        se = min(tx, ty, s_end)
        low = Z0 - (se if dD > 0.0 else s) * dD
        h00, h10, h01, h11 = _corners(H, i, j)
        if low <= max(max(h00, h10), max(h01, h11)):
            t = _patch_root(X0, Y0, Z0, dX, dY, dD, s, i, j, h00, h10, h01, h11)
            if t <= se - s:
                return s + t
        if se >= s_end:
            return -1.0
        if tx < ty:
            s = tx
            tx += ddx
            i += sx
            if i < 0 or i >= P:
                return -1.0
        else:
            s = ty
            ty += ddy
            j += sy
            if j < 0 or j >= Q:
                return -1.0
    return -1.0


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _march_ray(X0, Y0, Z0, dX, dY, dD, s, lvl, top, P, Q, H, PY, off, ncols, gmax, inside):
    """First hit parameter of one ray from s on (inf if it leaves the world).

    Descends the maximum pyramid; in a block the ray gets below the maximum of, the hit is
    at the latest where the ray gets below the block's minimum, so when that stretch is a
    few patches long (or at level 0) the patches along it are solved in turn."""
    s_out = np.inf             # block exits never pass the grid's edge: no need to clip
    if not inside:
        s_in, s_out = _slab(X0, Y0, dX, dY, P, Q)
        s = max(s, s_in, _below_plane(Z0, dD, s, gmax))
        if not s < s_out:
            return np.inf
    iX = 1.0 / dX if dX != 0.0 else 0.0
    iY = 1.0 / dY if dY != 0.0 else 0.0
    nX = _NUDGE if dX > 0.0 else (-_NUDGE if dX < 0.0 else 0.0)
    nY = _NUDGE if dY > 0.0 else (-_NUDGE if dY < 0.0 else 0.0)
    span = abs(dX) + abs(dY)           # patch boundaries crossed per unit s, at most
    climb = True
    for _ in range(_MAX_STEPS):
        Xn = X0 + s * dX + nX
        Yn = Y0 + s * dY + nY
        if not (0.0 <= Xn <= P and 0.0 <= Yn <= Q):
            return np.inf          # leaving the grid across its edge
        bi = min(int(Xn), P - 1) >> lvl
        bj = min(int(Yn), Q - 1) >> lvl
        if climb:
            # climb while the ray is above the parent block's maximum where it is now
            z = Z0 - s * dD
            while lvl < top and PY[off[lvl + 1] + (bi >> 1) * ncols[lvl + 1] + (bj >> 1), 0] < z:
                lvl += 1
                bi >>= 1
                bj >>= 1
            climb = False
        se = min(_exit(X0, Y0, dX, dY, iX, iY, bi, bj, lvl, P, Q), s_out)
        if lvl == 0:
            h00, h10, h01, h11 = _corners(H, bi, bj)
            mx = max(max(h00, h10), max(h01, h11))
            mn = min(min(h00, h10), min(h01, h11))
        else:
            k = off[lvl] + bi * ncols[lvl] + bj
            mx = np.float64(PY[k, 0])
            mn = np.float64(PY[k, 1])
        sr = _below_plane(Z0, dD, s, mx)
        if sr < se:
            if mn == mx:
                return sr          # flat block: the plane at that height
            s_mn = _below_plane(Z0, dD, sr, mn)
            s_end = min(s_mn, se)
            if lvl == 0 or (s_end - sr) * span <= _WALK_PATCHES:
                t = _walk(X0, Y0, Z0, dX, dY, dD, iX, iY, nX, nY, sr, s_end, P, Q, H)
                if t >= 0.0:
                    return t
                if s_mn < se:
                    return s_mn    # below the block's minimum: hit (missed by rounding only)
            else:
                s = sr
                lvl -= 1
                continue
        s = se
        if s >= s_out:
            return np.inf
        climb = True
    return np.inf


@njit(cache=True, error_model="numpy", fastmath=_FASTMATH)
def _march_cone(X0, Y0, Z0, dX, dY, rate, rho, s, lvl, top, P, Q, PY, off, ncols, gmax):
    """Lower bound on the first hit of every ray in a cone: the ball of radius rho * s
    (grid cells) about X0 + s * (dX, dY), whose lowest point is at Z0 - s * rate, is clear
    of the terrain up to the returned s. Returns (s, level to continue at, how far the
    neighbourhood maximum that stopped it is above the block's minimum: large at edges)."""
    s = max(s, _below_plane(Z0, rate, s, gmax))
    if s == np.inf:
        return s, top, 0.0
    s_in, s_out = _slab(X0, Y0, dX, dY, P, Q)
    if s < s_in or not s < s_out:
        return s, top, 0.0         # the centre is off the grid: stop at the global bound
    iX = 1.0 / dX if dX != 0.0 else 0.0
    iY = 1.0 / dY if dY != 0.0 else 0.0
    nX = _NUDGE if dX > 0.0 else (-_NUDGE if dX < 0.0 else 0.0)
    nY = _NUDGE if dY > 0.0 else (-_NUDGE if dY < 0.0 else 0.0)
    for _ in range(_MAX_STEPS):
        Xn = X0 + s * dX + nX
        Yn = Y0 + s * dY + nY
        if not (0.0 <= Xn <= P and 0.0 <= Yn <= Q):
            return s, lvl, 0.0     # the centre leaves the grid
        bi = min(int(Xn), P - 1) >> lvl
        bj = min(int(Yn), Q - 1) >> lvl
        se = min(_exit(X0, Y0, dX, dY, iX, iY, bi, bj, lvl, P, Q), s_out)
        if lvl < top and (1 << lvl) < rho * se:
            lvl += 1               # the ball outgrows the block's neighbourhood
            continue
        k = off[lvl] + bi * ncols[lvl] + bj
        nb = np.float64(PY[k, 2])
        sr = _below_plane(Z0, rate, s, nb)
        if sr >= se:
            s = se
            if s >= s_out:
                return s, lvl, 0.0
            if lvl < top:
                lvl += 1
            continue
        s = sr
        if lvl == 1 or (1 << (lvl - 1)) < rho * se:
            return s, lvl, nb - np.float64(PY[k, 1])
        lvl -= 1
    return s, lvl, 0.0


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _cone_bound(cone, R, X0, Y0, Z0, inv_m, disc, s, lvl, top, P, Q, PY, off, ncols, gmax):
    """Lower bound for the rays of one tile: a descent below the camera (disc mode) or a
    ray parameter (ball mode), and the pyramid level to continue at."""
    a = cone[0]
    b = cone[1]
    c = cone[2]
    al = cone[3]
    dn = R[0, 0] * a + R[0, 1] * b + R[0, 2] * c
    de = R[1, 0] * a + R[1, 1] * b + R[1, 2] * c
    dd = R[2, 0] * a + R[2, 1] * b + R[2, 2] * c
    if disc:
        # the tile's rays, where they have descended by t below the camera, lie in a disc
        # of radius t * delta about the centre ray's point: the ground projection
        # u -> u_h / u_down stretches angles by at most 1 / cos^2 of the polar angle,
        # here at most acos(dd) + al
        cm = dd * cone[4] - math.sqrt(max(1.0 - dd * dd, 0.0)) * cone[5]
        delta = al / (cm * cm)
        k = inv_m / dd
        return _march_cone(X0, Y0, Z0, dn * k, de * k, 1.0, delta * inv_m, s, lvl, top, P, Q, PY, off,
                           ncols, gmax)
    # the rays at parameter s lie in the ball of radius s * al about the centre ray's point
    return _march_cone(X0, Y0, Z0, dn * inv_m, de * inv_m, dd + al, al * inv_m, s, lvl, top, P, Q, PY, off,
                       ncols, gmax)


@intrinsic
def _prefetch(typingctx, ary, idx):
    """Hint the cache to fetch element idx of a 1-D array (no effect on results)."""
    sig = types.void(ary, idx)

    def codegen(context, builder, signature, args):
        arr = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.gep(arr.data, [args[1]])
        i32 = ir.IntType(32)
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])   # read, all cache levels, data
        return context.get_dummy_value()
    return sig, codegen


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _lane_prefetch(texf, W, IDX, n):
    """Ask for the texel lines of the lanes' first patches (where most of them hit), to be
    read after the solve."""
    for k in range(n):
        b = IDX[k]
        _prefetch(texf, b)
        _prefetch(texf, b + W)


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _lane_directions(R, inv_m, RL, DX, DY, DD, n):
    """World directions of n lanes (camera-frame rays RL, (3, n)): north and east in grid
    cells, down in metres, per unit ray length (vectorises)."""
    for k in range(n):
        a = RL[0, k]
        b = RL[1, k]
        c = RL[2, k]
        DX[k] = (R[0, 0] * a + R[0, 1] * b + R[0, 2] * c) * inv_m
        DY[k] = (R[1, 0] * a + R[1, 1] * b + R[1, 2] * c) * inv_m
        DD[k] = R[2, 0] * a + R[2, 1] * b + R[2, 2] * c


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _lane_patches(X0, Y0, DX, DY, S, n, P, Q, W, IDX, U, V, SE, OK):
    """Stage 1 of the first-patch test (no loads: vectorises): the patch each lane is over
    at its start S, where the ray leaves it, the start point relative to the patch."""
    for k in range(n):
        dX = DX[k]
        dY = DY[k]
        s0 = S[k]
        fin = s0 < np.inf
        s = s0 if fin else 0.0
        Xs = X0 + s * dX
        Ys = Y0 + s * dY
        Xn = Xs + (_NUDGE if dX > 0.0 else -_NUDGE)
        Yn = Ys + (_NUDGE if dY > 0.0 else -_NUDGE)
        ok = fin & (Xn >= 0.0) & (Xn <= P) & (Yn >= 0.0) & (Yn <= Q)
        i = int(min(max(Xn, 0.0), P - 1.0))
        j = int(min(max(Yn, 0.0), Q - 1.0))
        sx = ((i + 1.0 if dX > 0.0 else 1.0 * i) - X0) / dX if dX != 0.0 else np.inf
        sy = ((j + 1.0 if dY > 0.0 else 1.0 * j) - Y0) / dY if dY != 0.0 else np.inf
        IDX[k] = i * W + j
        U[k] = Xs - i
        V[k] = Ys - j
        SE[k] = min(sx, sy) - s
        OK[k] = ok


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _lane_corners(A, W, IDX, n, C00, C10, C01, C11):
    """Stage 2 (of the solve, and of shading): the four values at each lane's patch corners
    of the flat grid A, W values a row: heights or texels (loads only)."""
    for k in range(n):
        b = IDX[k]
        C00[k] = A[b]
        C01[k] = A[b + 1]
        C10[k] = A[b + W]
        C11[k] = A[b + W + 1]


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _lane_roots(Z0, DX, DY, DD, S, n, U, V, SE, OK, C00, C10, C01, C11):
    """Stage 3 (vectorises): _patch_root for every lane without branches. S becomes the
    hit, or -(where to go on from) where the lane's ray does not meet its first patch."""
    for k in range(n):
        dX = DX[k]
        dY = DY[k]
        dD = DD[k]
        s0 = S[k]
        s = s0 if s0 < np.inf else 0.0
        h00 = np.float64(C00[k])
        h10 = np.float64(C10[k])
        h01 = np.float64(C01[k])
        h11 = np.float64(C11[k])
        u = U[k]
        v = V[k]
        b = h10 - h00
        c = h01 - h00
        d = h00 - h10 - h01 + h11
        C = (Z0 - s * dD) - (h00 + b * u + c * v + d * u * v)
        B = -dD - (b * dX + c * dY + d * (u * dY + v * dX))
        A = -d * dX * dY
        disc = B * B - 4.0 * A * C
        sq = math.sqrt(max(disc, 0.0))
        neg = B < 0.0
        t = (2.0 * C if neg else B + sq) / (sq - B if neg else -2.0 * A)   # one division
        t = t if neg | (A < 0.0) else np.inf
        t = np.inf if disc < 0.0 else t
        t = 0.0 if C <= 0.0 else t
        se = SE[k]
        ok = OK[k]
        S[k] = s + t if ok & (t <= se) else (-(s + se) if ok else -s0)


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _lane_walk(X0, Y0, Z0, DX, DY, DD, S, OK, n, P, Q, W, Hf, ML, CDX, CDY, CDD, CS, CIDX, CU, CV, CSE, COK,
               C00, C10, C01, C11, pyramid, coarse):
    """The lanes that missed their first patch walk on patch by patch, together: each round
    is the first-patch test again (the same three stages), on the lanes still going, packed
    at the front of the C* arrays; ML maps them back. A lane leaves with its hit, or, when
    it leaves the grid or after _LANE_WALK patches, with S = -(where to go on from).

    Where the rays are far (coarse: beyond the range at which a pixel spans a cell) their
    bounds are loose and they cross many patches: there every lane first skips the level
    _COARSE blocks it stays above (one pyramid record each), until it meets one it gets
    below, for at most _COARSE_STEPS blocks."""
    m = 0
    for k in range(n):
        if S[k] < 0.0 and OK[k]:
            ML[m] = k
            CDX[m] = DX[k]
            CDY[m] = DY[k]
            CDD[m] = DD[k]
            CS[m] = -S[k]
            m += 1
    PY, off, ncols = pyramid
    L = _COARSE
    oL = off[L]
    nL = ncols[L]
    a = m if coarse else 0           # lanes still skipping
    for q in range(m):
        COK[q] = True
    for _ in range(_COARSE_STEPS):
        if a == 0:
            break
        a = 0
        for q in range(m):
            dX = CDX[q]
            dY = CDY[q]
            dD = CDD[q]
            s = CS[q]
            Xn = X0 + s * dX + (_NUDGE if dX > 0.0 else -_NUDGE)
            Yn = Y0 + s * dY + (_NUDGE if dY > 0.0 else -_NUDGE)
            ins = (Xn >= 0.0) & (Xn < P) & (Yn >= 0.0) & (Yn < Q)
            bi = int(min(max(Xn, 0.0), P - 1.0)) >> L
            bj = int(min(max(Yn, 0.0), Q - 1.0)) >> L
            xe = min((bi + 1) << L, P) if dX > 0.0 else bi << L
            ye = min((bj + 1) << L, Q) if dY > 0.0 else bj << L
            sx = (xe - X0) / dX if dX != 0.0 else np.inf
            sy = (ye - Y0) / dY if dY != 0.0 else np.inf
            se = min(sx, sy)
            mx = np.float64(PY[oL + bi * nL + bj, 0])
            low = Z0 - (se if dD > 0.0 else s) * dD
            go = COK[q] & ins & (low > mx)
            CS[q] = se if go else s
            COK[q] = go
            a += go
    for _ in range(_LANE_WALK):
        if m == 0:
            return
        _lane_patches(X0, Y0, CDX, CDY, CS, m, P, Q, W, CIDX, CU, CV, CSE, COK)
        _lane_corners(Hf, W, CIDX, m, C00, C10, C01, C11)
        _lane_roots(Z0, CDX, CDY, CDD, CS, m, CU, CV, CSE, COK, C00, C10, C01, C11)
        # pack the lanes still going to the front, without branches (whether a lane hit is
        # as good as random): S gets the hit, or -(where to go on from), either way
        going = 0
        for q in range(m):
            sq = CS[q]
            k = ML[q]
            S[k] = sq
            ML[going] = k
            CDX[going] = CDX[q]
            CDY[going] = CDY[q]
            CDD[going] = CDD[q]
            CS[going] = -sq
            going += (sq < 0.0) & COK[q]
        m = going
    for q in range(m):
        S[ML[q]] = -CS[q]


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _lane_texture(X0, Y0, DX, DY, CZ, S, n, P, Q, W, IDX, U, V, DEP):
    """Stage 1 of shading (vectorises): the texel cell and weights at each hit, depth."""
    for k in range(n):
        s0 = S[k]
        fin = s0 < np.inf
        s = s0 if fin else 0.0
        X = X0 + s * DX[k]
        Y = Y0 + s * DY[k]
        i = int(min(max(X, 0.0), P - 1.0))
        j = int(min(max(Y, 0.0), Q - 1.0))
        IDX[k] = i * W + j
        U[k] = min(max(X - i, 0.0), 1.0)
        V[k] = min(max(Y - j, 0.0), 1.0)
        DEP[k] = s * CZ[k] if fin else np.inf


@njit(cache=True, inline="always", error_model="numpy", fastmath=_FASTMATH)
def _lane_shade(n, U, V, DEP, C00, C10, C01, C11, background, OUT):
    """Stage 3 of shading (vectorises): bilinear texture, background where there is no hit."""
    for k in range(n):
        fu = U[k]
        fv = V[k]
        val = ((1.0 - fu) * ((1.0 - fv) * C00[k] + fv * C01[k]) + fu * ((1.0 - fv) * C10[k] + fv * C11[k]))
        OUT[k] = val if DEP[k] < np.inf else background


@njit(cache=True, parallel=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def _render(X0, Y0, Z0, R, inv_m, RT, c1, c2, c3, T1, T2, T3, h, w, P, Q, H, tex, PY, off, ncols,
            top, gmax, background, order, far, out_img, out_depth):
    """Render (radiance, depth) into out_img, out_depth: rows of tiles in the given order
    over the threads; RT is the ray table in sub-tile lanes (_lane_rays)."""
    nty = c1.shape[0]
    ntx = c1.shape[1]
    per = T1 // T2
    per3 = T2 // T3
    W = Q + 1
    Hf = H.ravel()
    texf = tex.ravel()
    inside = 0.0 <= X0 <= P and 0.0 <= Y0 <= Q
    cos_disc = math.cos(_DISC_MAX_RAD)
    n_lane = T2 * T2
    for it in prange(nty):
        ty = order[it]
        # per-lane scratch for one sub-tile: each stage runs over all its rays, so the
        # loops without loads vectorise and the loads of independent rays overlap
        DX = np.empty(n_lane)
        DY = np.empty(n_lane)
        DD = np.empty(n_lane)
        S = np.empty(n_lane)
        LL = np.empty(n_lane, np.int64)
        IDX = np.empty(n_lane, np.int64)
        U = np.empty(n_lane)
        V = np.empty(n_lane)
        SE = np.empty(n_lane)
        DEP = np.empty(n_lane)
        OK = np.empty(n_lane, np.bool_)
        C00 = np.empty(n_lane, np.float32)
        C10 = np.empty(n_lane, np.float32)
        C01 = np.empty(n_lane, np.float32)
        C11 = np.empty(n_lane, np.float32)
        ML = np.empty(n_lane, np.int64)           # the walking lanes, packed
        CDX = np.empty(n_lane)
        CDY = np.empty(n_lane)
        CDD = np.empty(n_lane)
        CS = np.empty(n_lane)
        CIDX = np.empty(n_lane, np.int64)
        CU = np.empty(n_lane)
        CV = np.empty(n_lane)
        CSE = np.empty(n_lane)
        COK = np.empty(n_lane, np.bool_)
        for tx in range(ntx):
            cone = c1[ty, tx]
            dd = R[2, 0] * cone[0] + R[2, 1] * cone[1] + R[2, 2] * cone[2]
            disc = dd * cone[4] - math.sqrt(max(1.0 - dd * dd, 0.0)) * cone[5] > cos_disc
            s1, l1, _g = _cone_bound(cone, R, X0, Y0, Z0, inv_m, disc, 0.0, top, top, P, Q, PY, off, ncols,
                                     gmax)
            for sty in range(ty * per, min((ty + 1) * per, c2.shape[0])):
                for stx in range(tx * per, min((tx + 1) * per, c2.shape[1])):
                    s2, l2, gap = _cone_bound(c2[sty, stx], R, X0, Y0, Z0, inv_m, disc, s1, l1, top, P, Q, PY,
                                              off, ncols, gmax)
                    refine = gap > _REFINE_GAP_M
                    RL = RT[sty, stx]
                    _lane_directions(R, inv_m, RL, DX, DY, DD, n_lane)
                    # start parameters: the sub-tile's bound, or per quad (4 x 4 cones) where
                    # the 8 x 8 one stopped at an edge
                    if not refine:
                        for k in range(n_lane):       # one loop, which vectorises
                            S[k] = s2 / DD[k] if disc else s2
                            LL[k] = l2
                    else:
                        for q in range(per3 * per3):
                            qy = sty * per3 + q // per3
                            qx = stx * per3 + q % per3
                            s3, l3 = s2, l2
                            if qy < c3.shape[0] and qx < c3.shape[1]:
                                s3, l3, _g = _cone_bound(c3[qy, qx], R, X0, Y0, Z0, inv_m, disc, s2, l2, top, P,
                                                         Q, PY, off, ncols, gmax)
                            for ly in range(T3):
                                k0 = ((q // per3) * T3 + ly) * T2 + (q % per3) * T3
                                for k in range(k0, k0 + T3):
                                    S[k] = s3 / DD[k] if disc else s3
                                    LL[k] = l3
                    # the patch under the start point (most rays hit there)
                    _lane_patches(X0, Y0, DX, DY, S, n_lane, P, Q, W, IDX, U, V, SE, OK)
                    _lane_prefetch(texf, W, IDX, n_lane)
                    _lane_corners(Hf, W, IDX, n_lane, C00, C10, C01, C11)
                    _lane_roots(Z0, DX, DY, DD, S, n_lane, U, V, SE, OK, C00, C10, C01, C11)
                    # the others walk on together (skipping clear blocks first where the rays
                    # are far), then march on one by one
                    coarse = (s2 / dd if disc else s2) > far
                    _lane_walk(X0, Y0, Z0, DX, DY, DD, S, OK, n_lane, P, Q, W, Hf, ML, CDX, CDY, CDD, CS, CIDX,
                               CU, CV, CSE, COK, C00, C10, C01, C11, (PY, off, ncols), coarse)
                    for k in range(n_lane):
                        sk = S[k]
                        if sk < 0.0:
                            S[k] = _march_ray(X0, Y0, Z0, DX[k], DY[k], DD[k], -sk, LL[k], top, P, Q, H, PY, off,
                                              ncols, gmax, inside)
                    # depth and texture
                    _lane_texture(X0, Y0, DX, DY, RL[2], S, n_lane, P, Q, W, IDX, U, V, DEP)
                    _lane_corners(texf, W, IDX, n_lane, C00, C10, C01, C11)
                    _lane_shade(n_lane, U, V, DEP, C00, C10, C01, C11, background, SE)   # SE is free now
                    u0 = stx * T2
                    nu = min(T2, w - u0)
                    for ly in range(min(T2, h - sty * T2)):
                        v = sty * T2 + ly
                        k0 = ly * T2
                        if nu == T2:
                            for lx in range(T2):      # whole rows: one vector store each
                                out_img[v, u0 + lx] = SE[k0 + lx]
                                out_depth[v, u0 + lx] = DEP[k0 + lx]
                        else:
                            for lx in range(nu):
                                out_img[v, u0 + lx] = SE[k0 + lx]
                                out_depth[v, u0 + lx] = DEP[k0 + lx]


@njit(cache=True, parallel=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def _lane_rays(rays, T2):
    """The ray table in sub-tile lanes: (sub-tile row, column, xyz, lane) float64, lanes
    row by row (so a row of results is one store); pixels past the image edge repeat the
    edge ray."""
    h = rays.shape[0]
    w = rays.shape[1]
    nsy = (h + T2 - 1) // T2
    nsx = (w + T2 - 1) // T2
    out = np.empty((nsy, nsx, 3, T2 * T2))
    for sty in prange(nsy):
        for stx in range(nsx):
            for k in range(T2 * T2):
                v = min(sty * T2 + k // T2, h - 1)
                u = min(stx * T2 + k % T2, w - 1)
                for c in range(3):
                    out[sty, stx, c, k] = rays[v, u, c]
    return out


@njit(cache=True, parallel=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def _cones(rays, T):
    """Per T x T tile: unit mean direction c and the largest angle between c and a ray of
    the tile (with a margin), camera frame."""
    h = rays.shape[0]
    w = rays.shape[1]
    nty = (h + T - 1) // T
    ntx = (w + T - 1) // T
    out = np.empty((nty, ntx, 6))
    for ty in prange(nty):
        for tx in range(ntx):
            sx = 0.0
            sy = 0.0
            sz = 0.0
            for v in range(ty * T, min((ty + 1) * T, h)):
                for u in range(tx * T, min((tx + 1) * T, w)):
                    sx += rays[v, u, 0]
                    sy += rays[v, u, 1]
                    sz += rays[v, u, 2]
            n = math.sqrt(sx * sx + sy * sy + sz * sz)
            sx /= n
            sy /= n
            sz /= n
            a = 0.0
            for v in range(ty * T, min((ty + 1) * T, h)):
                for u in range(tx * T, min((tx + 1) * T, w)):
                    x = np.float64(rays[v, u, 0])
                    y = np.float64(rays[v, u, 1])
                    z = np.float64(rays[v, u, 2])
                    k = 1.0 / math.sqrt(x * x + y * y + z * z)
                    ex = x * k - sx
                    ey = y * k - sy
                    ez = z * k - sz
                    a = max(a, 2.0 * math.asin(min(0.5 * math.sqrt(ex * ex + ey * ey + ez * ez), 1.0)))
            out[ty, tx, 0] = sx
            out[ty, tx, 1] = sy
            out[ty, tx, 2] = sz
            a = a * (1.0 + 1e-6) + 1e-6
            out[ty, tx, 3] = a
            out[ty, tx, 4] = math.cos(a)
            out[ty, tx, 5] = math.sin(a)
    return out


@njit(cache=True, parallel=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def _expose(radiance, scale, black, sat, out):
    """Noise-free exposure: gain, black level, saturation, rounding to 8 bits."""
    h, w = radiance.shape
    for v in prange(h):
        for u in range(w):
            x = min(max(black + radiance[v, u] * scale, 0.0), sat)
            out[v, u] = np.uint8(min(int(x + 0.5), 255))


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def _expose_noisy(rng, radiance, scale, black, read_var, shot_k, sat, out):
    """Exposure with read and shot noise: one standard normal per pixel, row by row, drawn
    from the camera's Generator in numba (numpy's ziggurat and stream: the same numbers as
    rng.standard_normal(), at about half the cost of drawing an array of them first)."""
    h, w = radiance.shape
    for v in range(h):
        for u in range(w):
            sig = radiance[v, u] * scale
            x = black + sig + rng.standard_normal() * math.sqrt(read_var + shot_k * max(sig, 0.0))
            x = min(max(x, 0.0), sat)
            out[v, u] = np.uint8(min(int(x + 0.5), 255))


# --------------------------------------------------------------------------- renderer

class HeightFieldRenderer:
    """Exact ray casting of a World's bilinear height field; one per world, shared by cameras."""

    def __init__(self, world: World, background_dn: float = 0.0, tile: int = 16, subtile: int = 8,
                 quad: int = 4):
        if tile % subtile or subtile % quad:
            raise CameraError(f"renderer: tiles of {tile}, {subtile} and {quad} px do not nest")
        self.world = world
        self.background_dn = float(background_dn)
        self.tile, self.subtile, self.quad = int(tile), int(subtile), int(quad)
        self._H = np.ascontiguousarray(world.height_m, dtype=np.float32)
        self._tex = np.ascontiguousarray(world.texture, dtype=np.uint8)
        self._build_pyramid()
        self._cone_cache: dict[int, tuple[np.ndarray, ...]] = {}

    def _build_pyramid(self):
        h = self._H
        mx = np.maximum(np.maximum(h[:-1, :-1], h[1:, :-1]), np.maximum(h[:-1, 1:], h[1:, 1:]))
        mn = np.minimum(np.minimum(h[:-1, :-1], h[1:, :-1]), np.minimum(h[:-1, 1:], h[1:, 1:]))
        mxs, mns = [mx], [mn]
        while max(mx.shape) > 1 or len(mxs) < 2:
            r, c = mx.shape
            pr, pc = r % 2, c % 2
            mx = np.pad(mx, ((0, pr), (0, pc)), constant_values=-np.inf)
            mn = np.pad(mn, ((0, pr), (0, pc)), constant_values=np.inf)
            mx = np.maximum(np.maximum(mx[0::2, 0::2], mx[1::2, 0::2]), np.maximum(mx[0::2, 1::2], mx[1::2, 1::2]))
            mn = np.minimum(np.minimum(mn[0::2, 0::2], mn[1::2, 0::2]), np.minimum(mn[0::2, 1::2], mn[1::2, 1::2]))
            mxs.append(mx)
            mns.append(mn)
        # level 0 (one patch) is not stored: its bounds come from the four corner heights,
        # which the patch solve loads anyway; that keeps the memory touched per frame small
        mxs[0] = mns[0] = np.zeros((0, 0), np.float32)
        kernel = np.ones((3, 3), np.uint8)
        nbs = [cv2.dilate(m, kernel, borderType=cv2.BORDER_REPLICATE) if m.size else m for m in mxs]
        sizes = [m.size for m in mxs]
        self._off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self._ncols = np.array([m.shape[1] for m in mxs], dtype=np.int64)
        # per block: maximum, minimum, neighbourhood maximum (and a pad): one cache line
        self._PY = np.zeros((int(sum(sizes)), 4), np.float32)
        self._PY[:, 0] = np.concatenate([m.ravel() for m in mxs])
        self._PY[:, 1] = np.concatenate([m.ravel() for m in mns])
        self._PY[:, 2] = np.concatenate([m.ravel() for m in nbs])
        self._PY[:, 3] = self._PY[:, 0]
        self._top = len(mxs) - 1
        self._gmax = float(mxs[-1][0, 0])
        self.levels = len(mxs)

    def _tile_cones(self, rays: np.ndarray):
        key = id(rays)
        hit = self._cone_cache.get(key)
        if hit is not None and hit[0] is rays:
            return hit[1:]
        r = np.ascontiguousarray(rays, dtype=np.float32)
        # the range beyond which a pixel spans more than a cell (the median angle between
        # neighbouring pixels' rays)
        u = r / np.linalg.norm(r, axis=2, keepdims=True)
        pixel_rad = float(np.median(np.arccos(np.clip((u[:, 1:] * u[:, :-1]).sum(axis=2), -1.0, 1.0))))
        cones = (_cones(r, self.tile), _cones(r, self.subtile), _cones(r, self.quad),
                 _lane_rays(r, self.subtile), self.world.m_per_px / max(pixel_rad, 1e-12))
        if len(self._cone_cache) > 16:
            self._cone_cache.clear()
        self._cone_cache[key] = (rays,) + cones
        return cones

    def render_radiance(self, R_world_cam, p_cam_ned, rays) -> tuple[np.ndarray, np.ndarray]:
        """(radiance float32 (H, W) in texture DN, depth_m float32 (H, W), +inf for no hit)."""
        R = np.ascontiguousarray(R_world_cam, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
            raise CameraError("renderer: R_world_cam is not a 3x3 rotation")
        p = np.asarray(p_cam_ned, dtype=np.float64).reshape(3)
        if rays.ndim != 3 or rays.shape[2] != 3 or rays.dtype != np.float32:
            raise CameraError(f"renderer: rays must be an (H, W, 3) float32 table, got {rays.shape} {rays.dtype}")
        c1, c2, c3, lanes, far = self._tile_cones(rays)
        w = self.world
        inv_m = 1.0 / w.m_per_px
        X0 = (p[0] - w.north0_m) * inv_m
        Y0 = (p[1] - w.east0_m) * inv_m
        img = np.empty(rays.shape[:2], np.float32)
        depth = np.empty(rays.shape[:2], np.float32)
        P, Q = self._H.shape[0] - 1, self._H.shape[1] - 1
        # tile rows dealt to the threads in turn (the pool splits the range into equal
        # blocks): cost varies with the view, the sky is cheap, the near ground is not
        k = numba.get_num_threads()
        order = np.concatenate([np.arange(j, c1.shape[0], k) for j in range(k)]).astype(np.int64)
        _render(X0, Y0, -p[2], R, inv_m, lanes, c1, c2, c3, self.tile, self.subtile, self.quad,
                rays.shape[0], rays.shape[1], P, Q,
                self._H, self._tex, self._PY, self._off, self._ncols, self._top,
                self._gmax, self.background_dn, order, far, img, depth)
        return img, depth

    def render(self, R_world_cam, p_cam_ned, rays) -> tuple[np.ndarray, np.ndarray]:
        """(image uint8 (H, W): the orthophoto seen through the camera, no sensor effects;
        depth_m float32 (H, W))."""
        img, depth = self.render_radiance(R_world_cam, p_cam_ned, rays)
        return cv2.convertScaleAbs(img), depth       # rounds and saturates to 0..255


# --------------------------------------------------------------------------- sensor

@dataclass
class Frame:
    """One image. t_ns is simulation time in ns of the exposure mid-point as the camera
    stamps it (true time + the camera-IMU offset); pose is the ground truth at the true
    mid-point: (R_world_cam, p_cam_ned)."""
    t_ns: int
    camera: str
    image: np.ndarray                     # (H, W) uint8
    depth_m: np.ndarray | None            # (H, W) float32, along the camera z axis; inf: no hit
    pose: tuple[np.ndarray, np.ndarray]


def _body_pose(state) -> tuple[np.ndarray, np.ndarray]:
    """(q_wxyz, p_ned_m) from an FdmState-like object or a (q, p) pair."""
    if hasattr(state, "q_wxyz"):
        return np.asarray(state.q_wxyz, dtype=float), np.asarray(state.p_ned_m, dtype=float)
    q, p = state
    return np.asarray(q, dtype=float), np.asarray(p, dtype=float)


class CameraModel:
    """A CameraSpec on a vehicle: renders through the shared renderer and applies the
    sensor: exposure and gain, saturation, read and shot noise (seeded), optional motion
    blur (the mean of `blur_samples` renders spread over the exposure)."""

    def __init__(self, spec: CameraSpec, renderer: HeightFieldRenderer,
                 rng: np.random.Generator | int | None = None, noise: bool = True,
                 with_depth: bool = True, blur_samples: int = 5):
        if blur_samples < 1 or blur_samples % 2 == 0:
            raise CameraError(f"camera {spec.name}: blur_samples = {blur_samples} must be odd and >= 1 "
                              "(the middle one is at the stamped time)")
        self.spec = spec
        self.renderer = renderer
        self.model = PinholeRadtan.from_spec(spec)
        self.rays = self.model.ray_table()
        T = np.array(spec.T_body_camera, dtype=float)
        self.R_body_cam = T[:3, :3]
        self.t_body_cam = T[:3, 3]
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.noise = noise
        self.with_depth = with_depth
        self.blur_samples = blur_samples if spec.motion_blur else 1

    @property
    def period_s(self) -> float:
        return 1.0 / self.spec.rate_hz

    def camera_pose(self, q_wxyz, p_ned_m) -> tuple[np.ndarray, np.ndarray]:
        """(R_world_cam, p_cam_ned) from the body's attitude and CG position."""
        R_wb = quat_to_dcm(np.asarray(q_wxyz, dtype=float))
        return R_wb @ self.R_body_cam, np.asarray(p_ned_m, dtype=float) + R_wb @ self.t_body_cam

    def expose(self, radiance: np.ndarray) -> np.ndarray:
        """Scene radiance (texture DN at the reference exposure) -> 8-bit image."""
        e = self.spec.exposure
        scale = e.gain * e.exposure_s / e.reference_exposure_s
        sat = min(e.saturation_dn, 255.0)
        out = np.empty(radiance.shape, np.uint8)
        if self.noise and (self.spec.noise_sigma > 0 or np.isfinite(e.electrons_per_dn)):
            shot_k = e.gain / e.electrons_per_dn if np.isfinite(e.electrons_per_dn) else 0.0
            _expose_noisy(self.rng, radiance, scale, e.black_level_dn, self.spec.noise_sigma ** 2, shot_k,
                          sat, out)
        else:
            _expose(radiance, scale, e.black_level_dn, sat, out)
        return out

    def capture(self, t_sim_s: float, state_at: Callable) -> Frame:
        """The frame whose exposure opens at t_sim_s; state_at(t) gives the body state then
        (an FdmState, or (q_wxyz, p_ned_m))."""
        e = self.spec.exposure
        t0_ns = round(t_sim_s * 1e9)
        exp_ns = round(e.exposure_s * 1e9)
        mid_ns = t0_ns + exp_ns // 2
        n = self.blur_samples
        radiance = None
        depth = None
        pose = None
        for k in range(n):
            t_ns = mid_ns if n == 1 else t0_ns + round((k + 0.5) * exp_ns / n)
            R, p = self.camera_pose(*_body_pose(state_at(t_ns * 1e-9)))
            img, d = self.renderer.render_radiance(R, p, self.rays)
            if k == n // 2:
                depth, pose = d, (R, p)
            radiance = img if radiance is None else radiance + img
        if n > 1:
            radiance *= np.float32(1.0 / n)
        return Frame(t_ns=mid_ns + round(self.spec.time_offset_s * 1e9), camera=self.spec.name,
                     image=self.expose(radiance), depth_m=depth if self.with_depth else None, pose=pose)


class StereoCameraModel:
    """A hardware-triggered pair: both exposures open at the same instant."""

    def __init__(self, spec: StereoSpec, renderer: HeightFieldRenderer,
                 rng: np.random.Generator | int | None = None, **kw):
        rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        a, b = rng.spawn(2)
        self.spec = spec
        self.left = CameraModel(spec.left, renderer, a, **kw)
        self.right = CameraModel(spec.right, renderer, b, **kw)

    def capture(self, t_sim_s: float, state_at: Callable) -> tuple[Frame, Frame]:
        return self.left.capture(t_sim_s, state_at), self.right.capture(t_sim_s, state_at)


def warm_up(renderer: HeightFieldRenderer) -> None:
    """Compile the render and exposure kernels, or load them from numba's disk cache, with a
    16 x 16 view and a throwaway Generator (the cameras' own noise streams are not touched).
    The first call on a machine that has never run them takes about 30 s; the camera rig
    makes it when it is built, so the wait is not inside the first frame of a lockstep run,
    where every peer of the bridge would see it stall."""
    rays = np.zeros((16, 16, 3), np.float32)
    rays[..., 2] = 1.0
    w = renderer.world
    radiance, _ = renderer.render_radiance(np.eye(3), np.array([w.north0_m, w.east0_m, -renderer._gmax - 1.0]),
                                           rays)
    out = np.empty(radiance.shape, np.uint8)
    _expose(radiance, 1.0, 0.0, 255.0, out)
    _expose_noisy(np.random.default_rng(0), radiance, 1.0, 0.0, 1.0, 0.0, 255.0, out)


def set_render_threads(n: int | None = None) -> int:
    """Threads the renderer uses (numba's pool; None: all cores). Returns the number set."""
    n = numba.config.NUMBA_NUM_THREADS if n is None else int(n)
    numba.set_num_threads(n)
    return n
