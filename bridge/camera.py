"""Cameras: the pinhole + radial-tangential model, exact ray casting of the World's height
field, and the sensor (exposure, saturation, noise, motion blur, time stamps).

Frames: the camera frame is OpenCV's (x right, y down, z out of the lens); a camera's pose
is R_world_cam (v_ned = R @ v_cam) and its optical centre p_cam_ned. Rays are cast from
the optical centre through every pixel centre (pixel (0, 0)'s centre is at u = v = 0, as
cv2.projectPoints has it) and intersected exactly with the bilinear height field.

Renderer. The height field is the bilinear surface through the grid's cell centres (the
World contract); patch (i, j) spans rows i..i+1 and columns j..j+1. A pyramid holds, per
level l, the maximum over blocks of 2^l x 2^l patches (level 0: the four corners of one
patch), a flag for blocks that are exactly flat (min == max, so the surface there is the
plane at that height), and the maximum over each block's 3x3 neighbourhood. Per ray:
conservative descent of the maximum pyramid (a block is skipped while the ray stays above
its maximum, the ray is advanced to where it reaches the maximum, then the block is
split), and inside one patch the exact first root of the quadratic
z_ray(s) = h_bilinear(s) on the ray parameter. A flat block ends the search by a plane
intersection, exactly.

Coherence. All rays of a pinhole camera leave the same point, so the rays of an image
tile lie within a cone about its mean direction c: |d_i - c| <= a, and the tile's rays at
parameter s lie in the ball of radius a*s about o + s*c. That ball is clear of the
terrain while its lowest point is above the 3x3-neighbourhood maximum of the block its
centre is in, provided the block is at least a*s wide. Marching this "fat ray" gives a
lower bound on every first hit in the tile; 16 x 16 tiles, then 4 x 4 sub-tiles, then
single rays continue from the bound. The bound is conservative, so the result is the
same as marching every ray from the camera: exact, only faster.

Depth is the hit's distance along the camera z axis (what a depth camera reports), +inf
where the ray leaves the world (off the grid, or into the sky); such pixels read
`background_dn`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numba
import numpy as np
from numba import njit, prange

from airframes.spec import CameraSpec, StereoSpec
from bridge.world import World
from common.errors import SflyError
from common.rotations import quat_to_dcm


class CameraError(SflyError):
    """A camera that cannot be built or used (bad shapes, a pose that is not a rotation)."""


# --------------------------------------------------------------------------- camera model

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
    def from_spec(cls, spec: CameraSpec) -> "PinholeRadtan":
        return cls(spec.width_px, spec.height_px, spec.fx, spec.fy, spec.cx, spec.cy, spec.dist)

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Ideal normalised coordinates (N, 2) -> distorted normalised coordinates."""
        k1, k2, p1, p2 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + k2 * r2)
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def project(self, points_cam) -> np.ndarray:
        """Points in the camera frame (N, 3) -> pixels (N, 2); NaN for points not in front."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        front = z > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / z[:, None]
        d = self.distort_normalized(xy)
        uv = np.stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy], axis=1)
        uv[~front] = np.nan
        return uv

    def undistort_pixels(self, pixels) -> np.ndarray:
        """Pixels (N, 2) -> ideal normalised coordinates (N, 2), iterated to convergence."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        return cv2.undistortPoints(px, self.K, self.dist, None, None, criteria=crit).reshape(-1, 2)

    def unproject_rays(self, pixels=None) -> np.ndarray:
        """Unit rays in the camera frame through pixels (N, 2) -> (N, 3); without pixels, the
        (H, W, 3) float32 table of rays through every pixel centre (computed once)."""
        if pixels is not None:
            xy = self.undistort_pixels(pixels)
            r = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
            return r / np.linalg.norm(r, axis=1, keepdims=True)
        if self._rays is None:
            v, u = np.mgrid[0:self.height, 0:self.width]
            px = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
            rays = self.unproject_rays(px).reshape(self.height, self.width, 3).astype(np.float32)
            rays.setflags(write=False)
            self._rays = rays
        return self._rays

    def ray_table(self) -> np.ndarray:
        return self.unproject_rays()

    def fov_deg(self) -> tuple[float, float, float]:
        """(horizontal, vertical, diagonal) field of view through the outer pixel edges."""
        w, h = self.width, self.height
        r = self.unproject_rays(np.array([[-0.5, self.cy], [w - 0.5, self.cy], [self.cx, -0.5],
                                          [self.cx, h - 0.5], [-0.5, -0.5], [w - 0.5, h - 0.5]]))
        ang = lambda a, b: math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0))))
        return ang(r[0], r[1]), ang(r[2], r[3]), ang(r[4], r[5])


# --------------------------------------------------------------------------- numba kernels

_NUDGE = 1e-7        # grid cells: the point used to pick the block a ray is in, ahead of it
_MAX_STEPS = 1 << 16     # a grazing ray across the whole grid takes ~2e4
_WALK_PATCHES = 6.0      # solve patch by patch when the stretch to search crosses fewer boundaries


@njit(cache=True, inline="always", error_model="numpy")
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


@njit(cache=True, inline="always", error_model="numpy")
def _below_plane(Z0, rate, s, h):
    """First s' >= s where Z0 - s' * rate <= h (inf if never)."""
    if Z0 - s * rate <= h:
        return s
    if rate > 0.0:
        return (Z0 - h) / rate
    return np.inf


@njit(cache=True, inline="always", error_model="numpy")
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


@njit(cache=True, inline="always", error_model="numpy")
def _patch_hit(X0, Y0, Z0, dX, dY, dD, s, se, bi, bj, H):
    """First s' in [s, se] where the ray meets the bilinear patch (bi, bj), or -1."""
    h00 = np.float64(H[bi, bj])
    h10 = np.float64(H[bi + 1, bj])
    h01 = np.float64(H[bi, bj + 1])
    h11 = np.float64(H[bi + 1, bj + 1])
    u = X0 + s * dX - bi
    v = Y0 + s * dY - bj
    b = h10 - h00
    c = h01 - h00
    d = h00 - h10 - h01 + h11
    C = (Z0 - s * dD) - (h00 + b * u + c * v + d * u * v)
    if C <= 0.0:
        return s
    B = -dD - (b * dX + c * dY + d * (u * dY + v * dX))
    A = -d * dX * dY
    T = se - s
    hi = T
    if (A * T + B) * T + C > 0.0:
        # no sign change over the patch: a root needs a dip (A > 0) below zero inside
        if A <= 0.0:
            return -1.0
        tv = -B / (2.0 * A)
        if tv <= 0.0 or tv >= T or (A * tv + B) * tv + C > 0.0:
            return -1.0
        hi = tv
    # f(0) = C > 0 >= f(hi): the smallest root in (0, hi]
    if A == 0.0:
        t = -C / B
    else:
        disc = max(B * B - 4.0 * A * C, 0.0)
        q = -0.5 * (B + math.copysign(math.sqrt(disc), B))
        r1 = q / A
        r2 = C / q if q != 0.0 else np.inf
        t = np.inf
        if r1 >= -1e-12 * T and r1 < t:
            t = r1
        if r2 >= -1e-12 * T and r2 < t:
            t = r2
        if t > hi:
            t = hi
    return s + min(max(t, 0.0), hi)


@njit(cache=True, inline="always", error_model="numpy")
def _walk(X0, Y0, Z0, dX, dY, dD, iX, iY, nX, nY, s, s_end, P, Q, H, Mx):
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
        if low <= Mx[i * Q + j]:
            t = _patch_hit(X0, Y0, Z0, dX, dY, dD, s, se, i, j, H)
            if t >= 0.0:
                return t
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


@njit(cache=True, inline="always", error_model="numpy")
def _march_ray(X0, Y0, Z0, dX, dY, dD, s, lvl, top, P, Q, H, Mx, Mn, off, ncols, gmax):
    """First hit parameter of one ray from s on (inf if it leaves the world).

    Descends the maximum pyramid; in a block the ray gets below the maximum of, the hit is
    at the latest where the ray gets below the block's minimum, so when that stretch is a
    few patches long (or at level 0) the patches along it are solved in turn."""
    s_in, s_out = _slab(X0, Y0, dX, dY, P, Q)
    s = max(s, s_in, _below_plane(Z0, dD, s, gmax))
    if not s < s_out:
        return np.inf
    iX = 1.0 / dX if dX != 0.0 else 0.0
    iY = 1.0 / dY if dY != 0.0 else 0.0
    nX = _NUDGE if dX > 0.0 else (-_NUDGE if dX < 0.0 else 0.0)
    nY = _NUDGE if dY > 0.0 else (-_NUDGE if dY < 0.0 else 0.0)
    span = abs(dX) + abs(dY)           # patch boundaries crossed per unit s, at most
    up = False
    pbi = -1
    pbj = -1
    for _ in range(_MAX_STEPS):
        Xn = X0 + s * dX + nX
        Yn = Y0 + s * dY + nY
        if not (0.0 <= Xn <= P and 0.0 <= Yn <= Q):
            return np.inf          # leaving the grid across its edge
        bi = min(int(Xn), P - 1) >> lvl
        bj = min(int(Yn), Q - 1) >> lvl
        if up:
            # went into a new block: climb while it is also in a new parent block
            while lvl < top and ((bi >> 1) != (pbi >> 1) or (bj >> 1) != (pbj >> 1)):
                lvl += 1
                bi >>= 1
                bj >>= 1
                pbi >>= 1
                pbj >>= 1
            up = False
        se = min(_exit(X0, Y0, dX, dY, iX, iY, bi, bj, lvl, P, Q), s_out)
        k = off[lvl] + bi * ncols[lvl] + bj
        mx = np.float64(Mx[k])
        sr = _below_plane(Z0, dD, s, mx)
        if sr < se:
            mn = np.float64(Mn[k])
            if mn == mx:
                return sr          # flat block: the plane at that height
            s_mn = _below_plane(Z0, dD, sr, mn)
            s_end = min(s_mn, se)
            if lvl == 0 or (s_end - sr) * span <= _WALK_PATCHES:
                t = _walk(X0, Y0, Z0, dX, dY, dD, iX, iY, nX, nY, sr, s_end, P, Q, H, Mx)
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
        up = True
        pbi = bi
        pbj = bj
    return np.inf


@njit(cache=True, inline="always", error_model="numpy")
def _march_cone(X0, Y0, Z0, dX, dY, rate, rho, s, lvl, top, P, Q, Nb, off, ncols, gmax):
    """Lower bound on the first hit of every ray in a cone: the ball of radius rho * s
    (grid cells) about X0 + s * (dX, dY), whose lowest point is at Z0 - s * rate, is clear
    of the terrain up to the returned s. Returns (s, level to continue at)."""
    s = max(s, _below_plane(Z0, rate, s, gmax))
    if s == np.inf:
        return s, top
    s_in, s_out = _slab(X0, Y0, dX, dY, P, Q)
    if s < s_in or not s < s_out:
        return s, top              # the centre is off the grid: stop at the global bound
    iX = 1.0 / dX if dX != 0.0 else 0.0
    iY = 1.0 / dY if dY != 0.0 else 0.0
    nX = _NUDGE if dX > 0.0 else (-_NUDGE if dX < 0.0 else 0.0)
    nY = _NUDGE if dY > 0.0 else (-_NUDGE if dY < 0.0 else 0.0)
    for _ in range(_MAX_STEPS):
        Xn = X0 + s * dX + nX
        Yn = Y0 + s * dY + nY
        if not (0.0 <= Xn <= P and 0.0 <= Yn <= Q):
            return s, lvl          # the centre leaves the grid
        bi = min(int(Xn), P - 1) >> lvl
        bj = min(int(Yn), Q - 1) >> lvl
        se = min(_exit(X0, Y0, dX, dY, iX, iY, bi, bj, lvl, P, Q), s_out)
        if lvl < top and (1 << lvl) < rho * se:
            lvl += 1               # the ball outgrows the block's neighbourhood
            continue
        nb = np.float64(Nb[off[lvl] + bi * ncols[lvl] + bj])
        sr = _below_plane(Z0, rate, s, nb)
        if sr >= se:
            s = se
            if s >= s_out:
                return s, lvl
            if lvl < top:
                lvl += 1
            continue
        s = sr
        if lvl == 0 or (1 << (lvl - 1)) < rho * se:
            return s, lvl
        lvl -= 1
    return s, lvl


@njit(cache=True, parallel=True, error_model="numpy")
def _render(X0, Y0, Z0, R, inv_m, rays, c1, c2, T1, T2, P, Q, H, tex, Mx, Nb, Mn, off, ncols, top,
            gmax, background, out_img, out_depth):
    h = rays.shape[0]
    w = rays.shape[1]
    nty = c1.shape[0]
    ntx = c1.shape[1]
    per = T1 // T2
    for ty in prange(nty):
        for tx in range(ntx):
            a = c1[ty, tx, 0]
            b = c1[ty, tx, 1]
            c = c1[ty, tx, 2]
            dn = R[0, 0] * a + R[0, 1] * b + R[0, 2] * c
            de = R[1, 0] * a + R[1, 1] * b + R[1, 2] * c
            dd = R[2, 0] * a + R[2, 1] * b + R[2, 2] * c
            al = c1[ty, tx, 3]
            s1, l1 = _march_cone(X0, Y0, Z0, dn * inv_m, de * inv_m, dd + al, al * inv_m, 0.0, top, top,
                                 P, Q, Nb, off, ncols, gmax)
            for sty in range(ty * per, min((ty + 1) * per, c2.shape[0])):
                for stx in range(tx * per, min((tx + 1) * per, c2.shape[1])):
                    a = c2[sty, stx, 0]
                    b = c2[sty, stx, 1]
                    c = c2[sty, stx, 2]
                    dn = R[0, 0] * a + R[0, 1] * b + R[0, 2] * c
                    de = R[1, 0] * a + R[1, 1] * b + R[1, 2] * c
                    dd = R[2, 0] * a + R[2, 1] * b + R[2, 2] * c
                    al = c2[sty, stx, 3]
                    s2, l2 = _march_cone(X0, Y0, Z0, dn * inv_m, de * inv_m, dd + al, al * inv_m, s1, l1,
                                         top, P, Q, Nb, off, ncols, gmax)
                    for v in range(sty * T2, min((sty + 1) * T2, h)):
                        for u in range(stx * T2, min((stx + 1) * T2, w)):
                            a = np.float64(rays[v, u, 0])
                            b = np.float64(rays[v, u, 1])
                            c = np.float64(rays[v, u, 2])
                            dn = R[0, 0] * a + R[0, 1] * b + R[0, 2] * c
                            de = R[1, 0] * a + R[1, 1] * b + R[1, 2] * c
                            dd = R[2, 0] * a + R[2, 1] * b + R[2, 2] * c
                            dX = dn * inv_m
                            dY = de * inv_m
                            s = _march_ray(X0, Y0, Z0, dX, dY, dd, s2, l2, top, P, Q, H, Mx, Mn, off,
                                           ncols, gmax)
                            if s == np.inf:
                                out_img[v, u] = background
                                out_depth[v, u] = np.inf
                                continue
                            out_depth[v, u] = s * c
                            X = X0 + s * dX
                            Y = Y0 + s * dY
                            i = min(max(int(math.floor(X)), 0), P - 1)
                            j = min(max(int(math.floor(Y)), 0), Q - 1)
                            fu = min(max(X - i, 0.0), 1.0)
                            fv = min(max(Y - j, 0.0), 1.0)
                            out_img[v, u] = ((1.0 - fu) * ((1.0 - fv) * tex[i, j] + fv * tex[i, j + 1])
                                             + fu * ((1.0 - fv) * tex[i + 1, j] + fv * tex[i + 1, j + 1]))


@njit(cache=True, parallel=True, error_model="numpy")
def _cones(rays, T):
    """Per T x T tile: mean ray direction c and max |d - c| (with a margin), camera frame."""
    h = rays.shape[0]
    w = rays.shape[1]
    nty = (h + T - 1) // T
    ntx = (w + T - 1) // T
    out = np.empty((nty, ntx, 4))
    for ty in prange(nty):
        for tx in range(ntx):
            sx = 0.0
            sy = 0.0
            sz = 0.0
            n = 0
            for v in range(ty * T, min((ty + 1) * T, h)):
                for u in range(tx * T, min((tx + 1) * T, w)):
                    sx += rays[v, u, 0]
                    sy += rays[v, u, 1]
                    sz += rays[v, u, 2]
                    n += 1
            sx /= n
            sy /= n
            sz /= n
            r = 0.0
            for v in range(ty * T, min((ty + 1) * T, h)):
                for u in range(tx * T, min((tx + 1) * T, w)):
                    ex = rays[v, u, 0] - sx
                    ey = rays[v, u, 1] - sy
                    ez = rays[v, u, 2] - sz
                    r = max(r, math.sqrt(ex * ex + ey * ey + ez * ez))
            out[ty, tx, 0] = sx
            out[ty, tx, 1] = sy
            out[ty, tx, 2] = sz
            out[ty, tx, 3] = r * (1.0 + 1e-6) + 1e-9
    return out


@njit(cache=True, parallel=True, error_model="numpy")
def _expose(radiance, normal, scale, black, read_var, shot_k, sat, out):
    h, w = radiance.shape
    for v in prange(h):
        for u in range(w):
            sig = radiance[v, u] * scale
            x = black + sig
            if normal.shape[0] > 0:
                x += normal[v, u] * math.sqrt(read_var + shot_k * max(sig, 0.0))
            x = min(max(x, 0.0), sat)
            out[v, u] = np.uint8(min(int(x + 0.5), 255))


# --------------------------------------------------------------------------- renderer

class HeightFieldRenderer:
    """Exact ray casting of a World's bilinear height field; one per world, shared by cameras."""

    def __init__(self, world: World, background_dn: float = 0.0, tile: int = 16, subtile: int = 4):
        if tile % subtile:
            raise CameraError(f"renderer: tile {tile} px is not a multiple of the sub-tile {subtile} px")
        self.world = world
        self.background_dn = float(background_dn)
        self.tile, self.subtile = int(tile), int(subtile)
        self._H = np.ascontiguousarray(world.height_m, dtype=np.float32)
        self._tex = np.ascontiguousarray(world.texture, dtype=np.uint8)
        self._build_pyramid()
        self._cone_cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _build_pyramid(self):
        h = self._H
        mx = np.maximum(np.maximum(h[:-1, :-1], h[1:, :-1]), np.maximum(h[:-1, 1:], h[1:, 1:]))
        mn = np.minimum(np.minimum(h[:-1, :-1], h[1:, :-1]), np.minimum(h[:-1, 1:], h[1:, 1:]))
        mxs, mns = [mx], [mn]
        while max(mx.shape) > 1:
            r, c = mx.shape
            pr, pc = r % 2, c % 2
            mx = np.pad(mx, ((0, pr), (0, pc)), constant_values=-np.inf)
            mn = np.pad(mn, ((0, pr), (0, pc)), constant_values=np.inf)
            mx = np.maximum(np.maximum(mx[0::2, 0::2], mx[1::2, 0::2]), np.maximum(mx[0::2, 1::2], mx[1::2, 1::2]))
            mn = np.minimum(np.minimum(mn[0::2, 0::2], mn[1::2, 0::2]), np.minimum(mn[0::2, 1::2], mn[1::2, 1::2]))
            mxs.append(mx)
            mns.append(mn)
        kernel = np.ones((3, 3), np.uint8)
        nbs = [cv2.dilate(m, kernel, borderType=cv2.BORDER_REPLICATE) for m in mxs]
        sizes = [m.size for m in mxs]
        self._off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self._ncols = np.array([m.shape[1] for m in mxs], dtype=np.int64)
        self._Mx = np.concatenate([m.ravel() for m in mxs]).astype(np.float32)
        self._Nb = np.concatenate([m.ravel() for m in nbs]).astype(np.float32)
        self._Mn = np.concatenate([m.ravel() for m in mns]).astype(np.float32)
        self._top = len(mxs) - 1
        self._gmax = float(mxs[-1][0, 0])
        self.levels = len(mxs)

    def _tile_cones(self, rays: np.ndarray):
        key = id(rays)
        hit = self._cone_cache.get(key)
        if hit is not None and hit[0] is rays:
            return hit[1], hit[2]
        r = np.ascontiguousarray(rays, dtype=np.float32)
        c1, c2 = _cones(r, self.tile), _cones(r, self.subtile)
        if len(self._cone_cache) > 16:
            self._cone_cache.clear()
        self._cone_cache[key] = (rays, c1, c2)
        return c1, c2

    def render_radiance(self, R_world_cam, p_cam_ned, rays) -> tuple[np.ndarray, np.ndarray]:
        """(radiance float32 (H, W) in texture DN, depth_m float32 (H, W), +inf for no hit)."""
        R = np.ascontiguousarray(R_world_cam, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
            raise CameraError("renderer: R_world_cam is not a 3x3 rotation")
        p = np.asarray(p_cam_ned, dtype=np.float64).reshape(3)
        if rays.ndim != 3 or rays.shape[2] != 3 or rays.dtype != np.float32:
            raise CameraError(f"renderer: rays must be an (H, W, 3) float32 table, got {rays.shape} {rays.dtype}")
        c1, c2 = self._tile_cones(rays)
        w = self.world
        inv_m = 1.0 / w.m_per_px
        X0 = (p[0] - w.north0_m) * inv_m
        Y0 = (p[1] - w.east0_m) * inv_m
        img = np.empty(rays.shape[:2], np.float32)
        depth = np.empty(rays.shape[:2], np.float32)
        P, Q = self._H.shape[0] - 1, self._H.shape[1] - 1
        _render(X0, Y0, -p[2], R, inv_m, rays, c1, c2, self.tile, self.subtile, P, Q, self._H, self._tex,
                self._Mx, self._Nb, self._Mn, self._off, self._ncols, self._top, self._gmax,
                self.background_dn, img, depth)
        return img, depth

    def render(self, R_world_cam, p_cam_ned, rays) -> tuple[np.ndarray, np.ndarray]:
        """(image uint8 (H, W): the orthophoto seen through the camera, no sensor effects;
        depth_m float32 (H, W))."""
        img, depth = self.render_radiance(R_world_cam, p_cam_ned, rays)
        return cv2.convertScaleAbs(img), depth       # rounds and saturates to 0..255
