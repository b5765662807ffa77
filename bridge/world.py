"""The world the cameras see and the vehicles land on: a 2.5-D terrain.

A digital elevation map (height above the local ground datum, metres, NED "up" = -z) and
an orthophoto (8-bit grey) on the same regular grid. Grid cell (row r, col c) has its
centre at north = north0_m + r * m_per_px, east = east0_m + c * m_per_px, so rows run
north and columns east. Heights between cell centres are bilinear; this is the height
field the renderer intersects rays with, the bridge uses for ground contact, and the
mapping and coverage code queries.

This file holds the contract (the World class and its errors); generation and loading
live in `bridge/worldgen.py`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.errors import SflyError


_SCALARS = (float, int, np.float64, np.float32, np.int64)


class WorldError(SflyError):
    """A world that cannot be built or loaded (wrong dimensions, missing texture, bad values)."""


@dataclass(frozen=True)
class World:
    height_m: np.ndarray          # (H, W) float32, metres above the ground datum (>= 0 on open ground)
    texture: np.ndarray           # (H, W) uint8, the orthophoto, same grid as height_m
    m_per_px: float               # grid spacing, metres
    north0_m: float = 0.0         # position of cell (0, 0)'s centre in the local NED frame
    east0_m: float = 0.0

    def __post_init__(self):
        h, t = self.height_m, self.texture
        if h.ndim != 2 or t.ndim != 2:
            raise WorldError(f"world: height map and texture must be 2-D, got {h.shape} and {t.shape}")
        if h.shape != t.shape:
            raise WorldError(f"world: height map {h.shape[1]}x{h.shape[0]} px and texture "
                             f"{t.shape[1]}x{t.shape[0]} px differ in size")
        if min(h.shape) < 2:
            raise WorldError(f"world: grid {h.shape[1]}x{h.shape[0]} px is too small")
        if not self.m_per_px > 0:
            raise WorldError(f"world: m_per_px = {self.m_per_px} must be positive")
        if not np.all(np.isfinite(h)):
            raise WorldError("world: height map holds NaN or infinite values")

    @property
    def shape(self) -> tuple[int, int]:
        return self.height_m.shape

    @property
    def size_m(self) -> tuple[float, float]:
        """(north extent, east extent) between the outer cell centres."""
        rows, cols = self.shape
        return (rows - 1) * self.m_per_px, (cols - 1) * self.m_per_px

    def height_at(self, north_m, east_m):
        """Bilinear height (m above datum) at NED points; 0 outside the grid. Scalars or arrays."""
        if type(north_m) in _SCALARS and type(east_m) in _SCALARS:
            return self._height_at_point(float(north_m), float(east_m))
        n = np.asarray(north_m, dtype=float)
        e = np.asarray(east_m, dtype=float)
        r = (n - self.north0_m) / self.m_per_px
        c = (e - self.east0_m) / self.m_per_px
        rows, cols = self.shape
        inside = (r >= 0) & (r <= rows - 1) & (c >= 0) & (c <= cols - 1)
        r0 = np.clip(np.floor(r).astype(int), 0, rows - 2)
        c0 = np.clip(np.floor(c).astype(int), 0, cols - 2)
        fr = np.clip(r - r0, 0.0, 1.0)
        fc = np.clip(c - c0, 0.0, 1.0)
        h = self.height_m
        z = ((1 - fr) * (1 - fc) * h[r0, c0] + (1 - fr) * fc * h[r0, c0 + 1]
             + fr * (1 - fc) * h[r0 + 1, c0] + fr * fc * h[r0 + 1, c0 + 1])
        z = np.where(inside, z, 0.0)
        return float(z) if z.ndim == 0 else z

    def _height_at_point(self, n: float, e: float) -> float:
        """height_at of one point on Python floats (the bridge asks at every exchange): the same
        operations in the same order as the array code, float32 heights widened exactly."""
        r = (n - self.north0_m) / self.m_per_px
        c = (e - self.east0_m) / self.m_per_px
        rows, cols = self.height_m.shape
        if not (0 <= r <= rows - 1 and 0 <= c <= cols - 1):      # (NaN too)
            return 0.0
        r0 = min(max(math.floor(r), 0), rows - 2)
        c0 = min(max(math.floor(c), 0), cols - 2)
        fr = min(max(r - r0, 0.0), 1.0)
        fc = min(max(c - c0, 0.0), 1.0)
        h = self.height_m
        return ((1 - fr) * (1 - fc) * float(h[r0, c0]) + (1 - fr) * fc * float(h[r0, c0 + 1])
                + fr * (1 - fc) * float(h[r0 + 1, c0]) + fr * fc * float(h[r0 + 1, c0 + 1]))
