"""A bounded 3-D occupancy grid in the map frame (NED), fed with stereo points.

Cells are `cell_m` cubes (0.1 m by default) over a box the caller gives (`GridSpec`: north,
east and down ranges in the map frame); cell (i, j, k) spans
north0 + i * cell .. north0 + (i + 1) * cell (likewise east with j, down with k), so k = 0
is the highest layer. Arrays are C-ordered (north, east, down): a column is contiguous.

Per cell: the log-odds of occupancy (float32), the number of points that fell in it (hits,
uint32), and the sums of their offsets from the cell's top face (down) and centre (north,
east), float32: the height map takes sub-cell heights and each surface's position within
its column from them. 20 bytes a cell: the 46 x 36 x 13 m box of the benchmark at 0.1 m is
21.5 M cells, 430 MB. Updates are OctoMap's (Hornung et al. 2013, defaults p_hit 0.7,
p_miss 0.4, clamped to 0.12..0.97): each point adds logit(p_hit) to its cell, and each ray
from the optical centre to a point adds logit(p_miss) to every cell it crosses (a 3-D DDA,
Amanatides & Woo 1987, clipped to the box) before the point's own cell and short of the
point by `free_stop_m + free_stop_per_m2 * range^2` (0.1 m + 0.002 m / m^2: 0.23 m at 8 m;
a stereo point's depth error grows with the square of its range, and a ray carving up to
the surface would erode it wherever the noise puts other points of it behind the surface),
every update clamped. Per frame the free-space rays go first, then the hits, so a cell that
a frame both sees through and hits ends it as hit (OctoMap's order). Unlike OctoMap every
point and every ray counts, not one update per cell and frame: the evidence in a cell is the
ratio of rays that ended in it to rays that went through, which is what separates a surface
from the noise above it when every frame puts many points in a cell.

Cost. Hits are cheap; the rays are most of it (a ray crosses about range / cell cells).
`free_every` = k (default 4) traces one ray in k (points in the order given, i.e. a regular
subsample of the image grid) and weights its misses by k, so the free-space evidence keeps
its expected size at 1/k of the cost. Measured on one core (tools/bench/dense.py): 30,000
points of 4-12 m ranges at 0.1 m, about 8 ms per frame with one ray in 4 traced (about 44 ms
with every one): 2,000 frames in about 16 s.

Why not OctoMap (octomap-python) or Open3D: OctoMap keeps only the log-odds per node, not
the hit counts and sub-cell heights the height map needs, and inserts a scan of 40,000
points through hash sets of keys, several times the cost of this dense kernel; Open3D's
voxel grids are TSDF integrators of depth images, not occupancy. The grid here is bounded
and dense, as the area is; numba compiles the kernel (cached on disk).
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numba import njit

from groundstation.mapping import MappingError

__all__ = ["GridSpec", "OccupancyConfig", "OccupancyGrid", "integrate"]


class OccupancyError(MappingError):
    """A grid that cannot be built (extent, cell size, memory) or an update it cannot take."""


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclass(frozen=True)
class GridSpec:
    """The box the grid covers, in the map frame (metres), and its cell size."""
    north_m: tuple[float, float]
    east_m: tuple[float, float]
    down_m: tuple[float, float]
    cell_m: float = 0.1
    max_cells: int = 100_000_000          # refuses boxes above this (20 bytes a cell)

    def __post_init__(self):
        if not (self.cell_m > 0 and math.isfinite(self.cell_m)):
            raise OccupancyError(f"occupancy: cell_m = {self.cell_m} must be positive")
        for name in ("north_m", "east_m", "down_m"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise OccupancyError(f"occupancy: {name} = ({lo}, {hi}) is not an increasing finite range")
        n = math.prod(self.shape)
        if n > self.max_cells:
            raise OccupancyError(f"occupancy: {self.shape[0]} x {self.shape[1]} x {self.shape[2]} cells "
                                 f"({n / 1e6:.0f} M) exceed the limit of {self.max_cells / 1e6:.0f} M")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(max(1, int(math.ceil((hi - lo) / self.cell_m - 1e-9)))
                     for lo, hi in (self.north_m, self.east_m, self.down_m))

    @property
    def origin_m(self) -> np.ndarray:
        """The (north, east, down) corner of cell (0, 0, 0): the box's minimum."""
        return np.array([self.north_m[0], self.east_m[0], self.down_m[0]], dtype=np.float64)


@dataclass(frozen=True)
class OccupancyConfig:
    p_hit: float = 0.7                    # OctoMap's defaults
    p_miss: float = 0.4
    p_min: float = 0.12
    p_max: float = 0.97
    free_every: int = 4                   # trace one ray in this many (its misses weighted by it)
    free_stop_m: float = 0.1              # a ray stops carving this far before its point ...
    free_stop_per_m2: float = 0.002       # ... plus this times the range squared (m per m^2)

    def __post_init__(self):
        if not (0.5 < self.p_hit < 1.0 and 0.0 < self.p_miss < 0.5 and 0.0 < self.p_min < 0.5 < self.p_max < 1.0):
            raise OccupancyError("occupancy: want 0.5 < p_hit < 1, 0 < p_miss < 0.5, 0 < p_min < 0.5 < p_max < 1")
        if self.free_every < 1:
            raise OccupancyError(f"occupancy: free_every = {self.free_every} must be >= 1")
        if self.free_stop_m < 0 or self.free_stop_per_m2 < 0:
            raise OccupancyError("occupancy: free_stop_m and free_stop_per_m2 must be >= 0")


@njit(cache=True, nogil=True)
def _insert(lo, hits, dsum, nsum, esum, pts, ox, oy, oz, cell, l_hit, l_miss, l_min, l_max, every, stop_m, stop_per_m2):
    """One frame: rays (every `every`-th point) then hits. Coordinates are in cells from the
    grid's corner (pts and origin already shifted and scaled)."""
    nx, ny, nz = lo.shape
    n = pts.shape[0]
    eps = 1e-9
    for k in range(0, n, every):
        px, py, pz = pts[k, 0], pts[k, 1], pts[k, 2]
        dx, dy, dz = px - ox, py - oy, pz - oz
        # clip the segment origin -> point (t in 0..1) to the box [0, n)
        t0, t1 = 0.0, 1.0
        ok = True
        for a in range(3):
            if a == 0:
                o, d, m = ox, dx, nx
            elif a == 1:
                o, d, m = oy, dy, ny
            else:
                o, d, m = oz, dz, nz
            if abs(d) < eps:
                if o < 0.0 or o >= m:
                    ok = False
            else:
                ta, tb = (0.0 - o) / d, (m - o) / d
                if ta > tb:
                    ta, tb = tb, ta
                t0 = max(t0, ta)
                t1 = min(t1, tb)
        # stop short of the point by the margin its depth error needs (grows with range^2)
        rng_m = math.sqrt(dx * dx + dy * dy + dz * dz) * cell
        if rng_m <= 0.0:
            continue
        t1 = min(t1, 1.0 - (stop_m + stop_per_m2 * rng_m * rng_m) / rng_m)
        if not ok or t0 >= t1:
            continue
        # end cell: the point's own cell (not carved); if the point is outside, carve to the exit
        ex, ey, ez = math.floor(px), math.floor(py), math.floor(pz)
        sx, sy, sz = ox + t0 * dx, oy + t0 * dy, oz + t0 * dz
        i = min(max(int(math.floor(sx)), 0), nx - 1)
        j = min(max(int(math.floor(sy)), 0), ny - 1)
        l = min(max(int(math.floor(sz)), 0), nz - 1)
        stx = 1 if dx > 0 else -1
        sty = 1 if dy > 0 else -1
        stz = 1 if dz > 0 else -1
        # ray parameter at which the next boundary of each axis is crossed, and per cell
        if abs(dx) > eps:
            tdx = abs(1.0 / dx)
            tmx = ((i + (1 if dx > 0 else 0)) - ox) / dx
        else:
            tdx = 1e30
            tmx = 1e30
        if abs(dy) > eps:
            tdy = abs(1.0 / dy)
            tmy = ((j + (1 if dy > 0 else 0)) - oy) / dy
        else:
            tdy = 1e30
            tmy = 1e30
        if abs(dz) > eps:
            tdz = abs(1.0 / dz)
            tmz = ((l + (1 if dz > 0 else 0)) - oz) / dz
        else:
            tdz = 1e30
            tmz = 1e30
        steps = 0
        limit = nx + ny + nz + 3
        while steps < limit:
            if i == ex and j == ey and l == ez:
                break
            v = lo[i, j, l] + l_miss
            lo[i, j, l] = v if v > l_min else l_min
            if tmx < tmy and tmx < tmz:
                if tmx >= t1:
                    break
                i += stx
                tmx += tdx
                if i < 0 or i >= nx:
                    break
            elif tmy < tmz:
                if tmy >= t1:
                    break
                j += sty
                tmy += tdy
                if j < 0 or j >= ny:
                    break
            else:
                if tmz >= t1:
                    break
                l += stz
                tmz += tdz
                if l < 0 or l >= nz:
                    break
            steps += 1
    inside = 0
    for k in range(n):
        px, py, pz = pts[k, 0], pts[k, 1], pts[k, 2]
        if not (px >= 0.0 and py >= 0.0 and pz >= 0.0):          # also rejects NaN
            continue
        i, j, l = int(px), int(py), int(pz)
        if i >= nx or j >= ny or l >= nz:
            continue
        v = lo[i, j, l] + l_hit
        lo[i, j, l] = v if v < l_max else l_max
        hits[i, j, l] += 1
        dsum[i, j, l] += (pz - l) * cell
        nsum[i, j, l] += (px - i - 0.5) * cell
        esum[i, j, l] += (py - j - 0.5) * cell
        inside += 1
    return inside


class OccupancyGrid:
    """The grid and its update. `insert` takes one frame, `integrate` an iterator of frames."""

    def __init__(self, spec: GridSpec, config: OccupancyConfig = OccupancyConfig()):
        self.spec, self.config = spec, config
        shape = spec.shape
        try:
            self.log_odds = np.zeros(shape, np.float32)
            self.hits = np.zeros(shape, np.uint32)
            self.down_sum_m = np.zeros(shape, np.float32)   # sum of the hits' offsets below the cell's top
            self.north_sum_m = np.zeros(shape, np.float32)  # ... and from its centre along north, east
            self.east_sum_m = np.zeros(shape, np.float32)
        except MemoryError:
            raise OccupancyError(f"occupancy: no memory for {shape[0]} x {shape[1]} x {shape[2]} cells") from None
        c = config
        self._l = (_logit(c.p_hit), _logit(c.p_miss) * c.free_every, _logit(c.p_min), _logit(c.p_max))
        self.frames = 0
        self.points_in = 0
        self.points_out = 0

    def insert(self, points_m, origin_m) -> int:
        """One frame: points (N, 3) in the map frame and the optical centre (3,) they were seen
        from. Returns how many points fell inside the grid."""
        p = np.asarray(points_m)
        o = np.asarray(origin_m, dtype=np.float64).reshape(-1)
        if p.ndim != 2 or p.shape[1] != 3:
            raise OccupancyError(f"occupancy: points must be (N, 3), got {p.shape}")
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise OccupancyError(f"occupancy: origin must be 3 finite numbers, got {o}")
        inv = 1.0 / self.spec.cell_m
        g = self.spec.origin_m
        pts = ((p.astype(np.float64) - g) * inv).astype(np.float64)
        oc = (o - g) * inv
        lh, lm, lmin, lmax = self._l
        inside = _insert(self.log_odds, self.hits, self.down_sum_m, self.north_sum_m, self.east_sum_m, pts, oc[0], oc[1], oc[2],
                         self.spec.cell_m, lh, lm, lmin, lmax, self.config.free_every,
                         self.config.free_stop_m, self.config.free_stop_per_m2)
        self.frames += 1
        self.points_in += int(inside)
        self.points_out += len(p) - int(inside)
        return int(inside)

    def integrate(self, frames: Iterable) -> OccupancyGrid:
        """Insert every frame of an iterator of (points, origin) pairs or StereoCloud-like
        objects (points_m, origin_m); returns the grid, so stages chain."""
        for f in frames:
            if hasattr(f, "points_m"):
                self.insert(f.points_m, f.origin_m)
            else:
                pts, origin = f
                self.insert(pts, origin)
        return self

    def occupied(self, threshold: float = 0.5, min_hits: int = 1) -> np.ndarray:
        """Cells whose occupancy probability is above `threshold` and that hold at least
        `min_hits` points (bool, the grid's shape)."""
        if not 0.0 < threshold < 1.0:
            raise OccupancyError(f"occupancy: threshold {threshold} must be a probability in (0, 1)")
        return (self.log_odds > _logit(threshold)) & (self.hits >= min_hits)

    def probability(self) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.log_odds))


def integrate(spec: GridSpec, frames: Iterable, config: OccupancyConfig = OccupancyConfig()) -> OccupancyGrid:
    """A new grid with every frame of `frames` inserted (the stage's one call)."""
    return OccupancyGrid(spec, config).integrate(frames)
