"""Worlds: the generated firefighter training area, and worlds loaded from files.

The default world is modelled on the SFLY demonstration site (paper Fig. 16 and 19: the
Zurich firefighters' training area, 42 m x 32 m with structures up to 8.3 m). Its plan is
fixed (so scenarios and tests know where the tower is); the seed draws everything else:
ground undulation, every texture, the clutter, the vegetation, the markings' wear.

Frame
-----
The training area has its own coordinates: `a_north` 0..42 m, `a_east` 0..32 m from its
south-west corner. Local NED (0, 0), the take-off point of vehicle 1, is 3 m north and
3 m east of that corner (`AREA_SW_NED = (-3, -3)`), so the area spans north -3..39 and
east -3..29 in NED. Vehicles start 3 m apart along east (`TAKEOFF_NED`); each stands on a
painted pad of flat concrete at exactly the datum (height 0). The grid extends `margin_m`
of open ground (grass, gravel, a few bushes) beyond the area on every side: with the
default 10 m margin and the default 2 cm grid the world is 62 m x 52 m, 3101 x 2601 cells,
cell (0, 0) at NED (-13, -13).

A survey camera (752 px, 100 deg horizontal field of view) sees 2.4 m of ground across
its image per metre of altitude: at 20 m it sees 48 m x 30 m, which fits in the default
world over the middle of the area; over the area's corners it needs a margin of ~24 m.

Plan (area coordinates, metres)
-------------------------------
- fire-training tower, a_north 36..41, a_east 19.5..24.5: flat concrete roof at 8.0 m
  inside a parapet whose top, 8.3 m, is the highest point of the world;
- training house, a_north 26..36, a_east 17..27: gable roof, eaves 4.6 m, ridge 6.5 m
  (north-south), clay tiles;
- equipment hall, a_north 9..21, a_east 22..31.5: flat membrane roof at 4.2 m, parapet
  4.45 m, two air-handling units (5.0 m), skylights;
- smoke house, a_north 31..38, a_east 2..11: hip roof, eaves 3.1 m, ridge 5.4 m;
- containers: a two-high stack (2.59 m, 5.18 m) at a_north 12..18, a_east 1.5..4; single
  20-ft containers at (23, 14) turned 25 deg and at (39.5, 12.5) along east;
- walls, 0.24 m thick, 2.0-3.0 m high: an L-shaped training maze around a_north 10..18,
  a_east 9..16, a free-standing wall by the rubble field;
- rubble field (gravel, a_north 20..29, a_east 1..11): a debris heap up to ~1.7 m, a car
  wreck; another wreck on the asphalt; barrels, pallets, tyres, boxes and debris
  (0.2-1 m) scattered over the open ground;
- concrete apron with the take-off pads (a_north 0..8, a_east 0..14), asphalt elsewhere
  in the area, painted lines, text, manholes, cracks; a gravel strip around the area,
  grass with bushes and a few trees (crowns below 6.5 m) in the margin.

Texture
-------
8-bit grey, values within 18..238 (headroom for exposure). Every material is value noise
summed over octaves from one cell (2 cm) to ~10 m with comparable contrast per octave, so
there are corners at every scale a 752 x 480 camera sees from 1 m (3 mm/px, where the
grid's 2 cm sets the limit) to 20 m (6 cm/px). Nothing repeats: there is no tile, and the
regular things of a real site (roof tiles, container ribs, slab joints, parking bays) have
jittered spacing and per-element brightness. Roof faces are shaded by the sun (azimuth
150 deg, elevation 55 deg) and structures cast shadows on what is lower.

Files
-----
`load_world(image, height, m_per_px)`: an orthophoto PNG and a height map (.npy metres, or
a 16/8-bit PNG times `height_scale_m`), both drawn north up as maps are: the image's first
row is its NORTH edge, so rows are flipped into the World's convention (row index
increasing northwards). `north0_m`, `east0_m` give the NED position of the centre of the
image's bottom-left (south-west) pixel. `save_world` writes `texture.png` + `height.npy`
(north up) + `world.toml`; `load_world_folder` reads such a folder.

Cache
-----
A generated area is the same for the same arguments, and takes 1.3-2.3 s to make: every process
that flies over it (a vehicle's, the ground station's, each `sfly` command) used to make it
again. `firefighter_area` keeps what it made in `~/.cache/sfly-hil/worlds` (`SFLY_WORLD_CACHE`:
another folder, or `off`), one uncompressed .npz of 40 MB per (seed, grid, margin), named by a
hash of those and of this module's and bridge/world.py's source, NumPy's and OpenCV's versions,
so a changed generator never reads an old world. A file that does not read back whole (a
killed writer's, a corrupt one) is made again and replaced; a cache that cannot be written
(read-only, disk full) is passed by. Delete the folder to reclaim the space.
"""
from __future__ import annotations

import hashlib
import io
import logging
import math
import os
import tomllib
from pathlib import Path

import cv2
import numpy as np

from bridge import world as _world_module
from bridge.world import World, WorldError
from common.errors import SflyError
from common.files import atomic_write

log = logging.getLogger(__name__)
WORLD_CACHE_ENV = "SFLY_WORLD_CACHE"

__all__ = ["firefighter_area", "load_world", "save_world", "load_world_folder", "nadir_view",
           "corner_count", "AREA_SIZE_M", "AREA_SW_NED", "TAKEOFF_NED", "TALLEST_M"]

AREA_SIZE_M = (42.0, 32.0)            # (north, east) extent of the training area
AREA_SW_NED = (-3.0, -3.0)            # NED of the area's south-west corner
TAKEOFF_NED = ((0.0, 0.0), (0.0, 3.0), (0.0, 6.0))   # vehicles 1..3, 3 m apart along east
TALLEST_M = 8.3                       # paper Fig. 19: maximum height of the area
SUN_AZ_DEG, SUN_EL_DEG = 150.0, 55.0
TEX_MIN, TEX_MAX = 18, 238


# ---------------------------------------------------------------------------------------
# noise
# ---------------------------------------------------------------------------------------

def _octave(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Value noise with unit standard deviation and features of about `cell` pixels.

    A random lattice `cell` px apart, bicubically interpolated, at a random sub-cell
    offset (so octaves do not share lattice lines). cell <= 1: white noise."""
    rows, cols = shape
    if cell <= 1.0:
        return rng.standard_normal(shape, dtype=np.float32)
    hs, ws = int(math.ceil(rows / cell)) + 4, int(math.ceil(cols / cell)) + 4
    small = rng.standard_normal((hs, ws), dtype=np.float32)
    oy, ox = rng.uniform(1.0, 2.0, 2)
    if cell <= 32:           # resize (fast) and crop at the random offset
        big = cv2.resize(small, (int(round(ws * cell)), int(round(hs * cell))), interpolation=cv2.INTER_CUBIC)
        r0, c0 = int(oy * cell), int(ox * cell)
        out = big[r0:r0 + rows, c0:c0 + cols].copy()
    else:                    # large cells: sample only the needed window
        # dst (x, y) samples the lattice at (x / cell + ox, y / cell + oy)
        M = np.float32([[1.0 / cell, 0.0, ox], [0.0, 1.0 / cell, oy]])
        out = cv2.warpAffine(small, M, (cols, rows), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REFLECT)
    sd = float(out[::7, ::7].std()) or 1.0
    out *= 1.0 / sd
    return out


def _fbm(rng, shape, amps: dict[float, float]) -> np.ndarray:
    """Sum of octaves {cell_px: amplitude}. Smooth sums (all cells >= 16 px) are summed on
    a 4x coarser grid and upsampled once."""
    cells = [c for c, a in amps.items() if a]
    if cells and min(cells) >= 16 and min(shape) >= 64:
        f = 4
        small = (int(math.ceil(shape[0] / f)) + 1, int(math.ceil(shape[1] / f)) + 1)
        lo = _fbm(rng, small, {c / f: a for c, a in amps.items()})
        M = np.float32([[1.0 / f, 0.0, 0.0], [0.0, 1.0 / f, 0.0]])
        return cv2.warpAffine(lo, M, (shape[1], shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    out = np.zeros(shape, np.float32)
    for cell, amp in amps.items():
        if amp:
            out += amp * _octave(rng, shape, cell)
    return out


# ---------------------------------------------------------------------------------------
# the canvas: height and texture grids with painting helpers in NED metres
# ---------------------------------------------------------------------------------------

class _Canvas:
    def __init__(self, rows: int, cols: int, m_per_px: float, north0: float, east0: float, rng):
        self.rows, self.cols, self.m = rows, cols, m_per_px
        self.n0, self.e0 = north0, east0
        self.rng = rng
        self.h = np.zeros((rows, cols), np.float32)
        self.t = np.zeros((rows, cols), np.float32)
        self.occ_res = 0.25                                   # occupancy raster for placement
        self.occ = np.zeros((int(rows * m_per_px / self.occ_res) + 2,
                             int(cols * m_per_px / self.occ_res) + 2), bool)

    # --- geometry
    def area(self, an: float, ae: float) -> tuple[float, float]:
        """Area coordinates -> NED."""
        return an + AREA_SW_NED[0], ae + AREA_SW_NED[1]

    def window(self, n: float, e: float, radius: float):
        """Slices of the cells within `radius` metres (square) of (n, e), or None if outside."""
        r0 = max(0, int(math.floor((n - radius - self.n0) / self.m)))
        r1 = min(self.rows, int(math.ceil((n + radius - self.n0) / self.m)) + 1)
        c0 = max(0, int(math.floor((e - radius - self.e0) / self.m)))
        c1 = min(self.cols, int(math.ceil((e + radius - self.e0) / self.m)) + 1)
        if r1 <= r0 or c1 <= c0:
            return None
        return slice(r0, r1), slice(c0, c1)

    def coords(self, sl):
        """NED north (column vector) and east (row vector) of a window's cells."""
        n = self.n0 + self.m * np.arange(sl[0].start, sl[0].stop, dtype=np.float32)
        e = self.e0 + self.m * np.arange(sl[1].start, sl[1].stop, dtype=np.float32)
        return n[:, None], e[None, :]

    def local(self, n: float, e: float, yaw_deg: float, radius: float):
        """Window around (n, e) and the cells' coordinates (u along yaw, v to its right)."""
        sl = self.window(n, e, radius)
        if sl is None:
            return None, None, None
        nn, ee = self.coords(sl)
        cy, sy = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        dn, de = nn - n, ee - e
        return sl, dn * cy + de * sy, -dn * sy + de * cy

    def noise(self, shape, amps):
        return _fbm(self.rng, shape, amps)

    # --- occupancy (coarse, for placing clutter)
    def _occ_slices(self, n, e, radius):
        r0 = max(0, int((n - radius - self.n0) / self.occ_res))
        r1 = max(0, int(math.ceil((n + radius - self.n0) / self.occ_res)) + 1)
        c0 = max(0, int((e - radius - self.e0) / self.occ_res))
        c1 = max(0, int(math.ceil((e + radius - self.e0) / self.occ_res)) + 1)
        return slice(r0, r1), slice(c0, c1)

    def occupy(self, n, e, radius):
        self.occ[self._occ_slices(n, e, radius)] = True

    def free(self, n, e, radius):
        sl = self._occ_slices(n, e, radius)
        block = self.occ[sl]
        return block.size > 0 and not block.any()

    def occupy_mask(self, sl, mask):
        """Mark the cells of a mask (in a window) occupied, at the coarse resolution."""
        nn, ee = self.coords(sl)
        rr = ((np.broadcast_to(nn, mask.shape)[mask] - self.n0) / self.occ_res).astype(int)
        cc = ((np.broadcast_to(ee, mask.shape)[mask] - self.e0) / self.occ_res).astype(int)
        self.occ[np.clip(rr, 0, self.occ.shape[0] - 1), np.clip(cc, 0, self.occ.shape[1] - 1)] = True


def _lambert(h: np.ndarray, m: float) -> np.ndarray:
    """Brightness factor of the surface for the sun, 1 on flat ground (slopes clipped)."""
    gn, ge = np.gradient(h, m)
    np.clip(gn, -1.5, 1.5, out=gn)
    np.clip(ge, -1.5, 1.5, out=ge)
    az, el = math.radians(SUN_AZ_DEG), math.radians(SUN_EL_DEG)
    sn, se, su = math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)
    f = (-gn * sn - ge * se + su) / (np.sqrt(gn * gn + ge * ge + 1.0) * su)
    return np.clip(f, 0.35, 1.35)


def _shadow(h: np.ndarray, m: float, factor: int = 4) -> np.ndarray:
    """Soft shadow mask (1 = in shadow) of the height field for the sun.

    The shadow surface (the height below which a point is shadowed) is traced on a
    `factor`-times coarser grid from max-pooled heights, upsampled, and compared with
    each cell's own height, so shadow edges at the foot of a wall are sharp at full
    resolution and roofs do not shadow themselves."""
    rows, cols = h.shape
    rr, cc = rows // factor * factor, cols // factor * factor
    lo = h[:rr, :cc].reshape(rr // factor, factor, cc // factor, factor).max(axis=(1, 3))
    res = m * factor
    az, el = math.radians(SUN_AZ_DEG), math.radians(SUN_EL_DEG)
    dn, de = math.cos(az), math.sin(az)                        # towards the sun
    drop = res * math.tan(el)
    hmax = float(lo.max())
    steps = int(math.ceil(max(hmax - float(lo.min()), 0.0) / drop)) + 1
    surf = np.full(lo.shape, -1e9, np.float32)
    R, C = lo.shape
    for i in range(1, steps + 1):
        oy, ox = int(round(i * dn)), int(round(i * de))
        if abs(oy) >= R or abs(ox) >= C:
            break
        # surf[r, c] = max(surf, lo[r + oy, c + ox] - i * drop)
        dst_r = slice(max(0, -oy), R - max(0, oy)); src_r = slice(max(0, oy), R - max(0, -oy))
        dst_c = slice(max(0, -ox), C - max(0, ox)); src_c = slice(max(0, ox), C - max(0, -ox))
        np.maximum(surf[dst_r, dst_c], lo[src_r, src_c] - i * drop, out=surf[dst_r, dst_c])
    surf_full = np.full((rows, cols), -1e9, np.float32)
    surf_full[:rr, :cc] = cv2.resize(surf, (cc, rr), interpolation=cv2.INTER_LINEAR)
    # offset by half a coarse cell of drop, so flat ground does not shadow itself
    return np.clip((surf_full - h - 0.5 * drop) / 0.06, 0.0, 1.0)


# ---------------------------------------------------------------------------------------
# the firefighter training area
# ---------------------------------------------------------------------------------------

def firefighter_area(seed: int = 1, m_per_px: float = 0.02, margin_m: float = 10.0, *, cache: bool = True) -> World:
    """The default world: the firefighters' training area of paper Fig. 19 (see module doc).

    Deterministic in `seed` (one numpy Generator). m_per_px is the grid spacing of both
    the height map and the orthophoto; margin_m the open ground around the 42 m x 32 m
    area on each side. `cache`: read it from / keep it in the world cache (module doc)."""
    _check_area_args(m_per_px, margin_m)
    path = _cache_path(seed, m_per_px, margin_m) if cache else None
    if path is not None:
        w = _read_cached(path, m_per_px)
        if w is not None:
            return w
    w = _make_area(seed, m_per_px, margin_m)
    if path is not None:
        _write_cached(path, w)
    return w


def _check_area_args(m_per_px: float, margin_m: float) -> None:
    if not (m_per_px > 0 and math.isfinite(m_per_px)):
        raise WorldError(f"firefighter_area: m_per_px = {m_per_px} must be positive")
    if not (margin_m >= 0 and math.isfinite(margin_m)):
        raise WorldError(f"firefighter_area: margin_m = {margin_m} must be >= 0")
    if m_per_px > 0.1:
        raise WorldError(f"firefighter_area: m_per_px = {m_per_px} is too coarse for its 0.24 m walls (max 0.1)")


def world_cache_dir() -> Path | None:
    """The world cache's folder; None when it is off (SFLY_WORLD_CACHE=off)."""
    v = os.environ.get(WORLD_CACHE_ENV)
    if v is not None:
        return None if v.strip().lower() in ("", "off", "0", "no") else Path(v).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "sfly-hil" / "worlds"


_source_digest: str | None = None


def _cache_path(seed, m_per_px: float, margin_m: float) -> Path | None:
    """The cache file of these arguments, None if the cache is off or the seed is not a plain int."""
    global _source_digest
    folder = world_cache_dir()
    if folder is None or isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        return None
    if _source_digest is None:
        h = hashlib.sha256()
        for f in (__file__, _world_module.__file__):
            h.update(Path(f).read_bytes())
        h.update(f"numpy {np.__version__} opencv {cv2.__version__}".encode())
        _source_digest = h.hexdigest()
    key = hashlib.sha256(f"{_source_digest} {int(seed)} {float(m_per_px)!r} {float(margin_m)!r}".encode()).hexdigest()
    return folder / f"firefighter-s{int(seed)}-{key[:20]}.npz"


def _read_cached(path: Path, m_per_px: float) -> World | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            h, t, meta = z["height_m"], z["texture"], z["meta"]
        if h.dtype != np.float32 or t.dtype != np.uint8 or meta.shape != (3,) or float(meta[0]) != float(m_per_px):
            raise ValueError("not a cached world of these arguments")
        return World(height_m=h, texture=t, m_per_px=float(meta[0]), north0_m=float(meta[1]), east0_m=float(meta[2]))
    except FileNotFoundError:
        return None
    except Exception as exc:                 # a cut or corrupt file: made again below, and replaced
        log.info("world cache: %s unreadable (%s): making the world again", path, " ".join(str(exc).split()) or
                 type(exc).__name__)
        return None


def _write_cached(path: Path, w: World) -> None:
    buf = io.BytesIO()
    np.savez(buf, height_m=w.height_m, texture=w.texture, meta=np.array([w.m_per_px, w.north0_m, w.east0_m], dtype=float))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, buf.getvalue(), fsync=False)      # whole or not there: readers never see a part
    except (OSError, SflyError) as exc:      # read-only, full: the world was made, the cache is passed by
        log.debug("world cache: %s", exc)


def _make_area(seed, m_per_px: float, margin_m: float) -> World:
    rng = np.random.default_rng(seed)
    n0, e0 = AREA_SW_NED[0] - margin_m, AREA_SW_NED[1] - margin_m
    rows = int(round((AREA_SIZE_M[0] + 2 * margin_m) / m_per_px)) + 1
    cols = int(round((AREA_SIZE_M[1] + 2 * margin_m) / m_per_px)) + 1
    cv = _Canvas(rows, cols, m_per_px, n0, e0, rng)
    s = 0.02 / m_per_px                      # noise cell sizes are given for a 2 cm grid

    labels = _ground(cv, s)
    _markings(cv, labels, s)
    _structures(cv, s)
    _rubble_and_wrecks(cv, s)
    _vegetation(cv, s)
    _clutter(cv, s)

    tex = cv.t
    tex *= _lambert(cv.h, m_per_px)
    tex *= 1.0 - 0.4 * _shadow(cv.h, m_per_px, factor=max(1, int(round(0.08 / m_per_px))))
    np.clip(tex, TEX_MIN, TEX_MAX, out=tex)
    texture = np.rint(tex).astype(np.uint8)
    return World(height_m=cv.h, texture=texture, m_per_px=float(m_per_px), north0_m=float(n0), east0_m=float(e0))


# materials of the open ground
GRASS, GRAVEL, ASPHALT, CONCRETE, EARTH = range(5)
_OCTAVES = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512)
_FINE = 5                             # octaves up to 16 px have per-material amplitudes
#                          1   2   4   8  16  32  64 128 256 512  (cells of 2 cm)
_MATERIAL = {
    GRASS:    (104, (11, 13, 13, 11, 10, 9, 9, 9, 9, 8)),
    GRAVEL:   (146, (18, 17, 13, 8, 6, 5, 5, 6, 6, 5)),
    ASPHALT:  (86,  (13, 9, 7, 5, 4, 4, 5, 5, 6, 6)),
    CONCRETE: (166, (8, 6, 5, 4, 4, 5, 6, 6, 5, 5)),
    EARTH:    (122, (12, 12, 11, 10, 9, 8, 8, 8, 7, 6)),
}


def _ground(cv: _Canvas, s: float) -> np.ndarray:
    """Undulating ground (0..~6 cm, flat concrete at the take-off pads) and its materials."""
    rng, m = cv.rng, cv.m
    shape = (cv.rows, cv.cols)
    nn = (cv.n0 + m * np.arange(cv.rows, dtype=np.float32))[:, None]
    ee = (cv.e0 + m * np.arange(cv.cols, dtype=np.float32))[None, :]

    # --- height: smooth noise of a few cm, pinned to 0 on the pads
    und = cv.noise(shape, {150 * s: 1.0, 400 * s: 1.2, 900 * s: 1.0})
    und -= und.min()
    und *= 0.06 / max(float(und.max()), 1e-6)
    for (pn, pe) in TAKEOFF_NED:
        sl = cv.window(pn, pe, 3.6)
        if sl is None:
            continue
        wn, we = cv.coords(sl)
        d = np.sqrt((wn - pn) ** 2 + (we - pe) ** 2)
        x = np.clip((d - 1.5) / 2.0, 0.0, 1.0)
        und[sl] *= x * x * (3 - 2 * x)                           # smoothstep to 0 at the pads
    cv.h[:] = und
    del und

    # --- materials (rectangles as slices, curved borders only in their windows)
    ragged = cv.noise(shape, {24 * s: 0.25, 64 * s: 0.35, 200 * s: 0.4})
    labels = np.full(shape, GRASS, np.uint8)

    def rect(a_n0, a_n1, a_e0, a_e1):
        """Slices of the cells in an area-coordinate rectangle, with their area coordinates."""
        r0 = max(0, int(math.ceil((a_n0 + AREA_SW_NED[0] - cv.n0) / m)))
        r1 = min(cv.rows, int(math.floor((a_n1 + AREA_SW_NED[0] - cv.n0) / m)) + 1)
        c0 = max(0, int(math.ceil((a_e0 + AREA_SW_NED[1] - cv.e0) / m)))
        c1 = min(cv.cols, int(math.floor((a_e1 + AREA_SW_NED[1] - cv.e0) / m)) + 1)
        sl = (slice(r0, max(r0, r1)), slice(c0, max(c0, c1)))
        return sl, nn[sl[0]] - AREA_SW_NED[0], ee[:, sl[1]] - AREA_SW_NED[1]

    sl, an, ae = rect(-2.5, AREA_SIZE_M[0] + 2.5, -2.5, AREA_SIZE_M[1] + 2.5)     # gravel strip
    dn = np.maximum(np.maximum(-an, an - AREA_SIZE_M[0]), 0)
    de = np.maximum(np.maximum(-ae, ae - AREA_SIZE_M[1]), 0)
    labels[sl][np.sqrt(dn * dn + de * de) + ragged[sl] < 1.3] = GRAVEL
    labels[rect(0, AREA_SIZE_M[0], 0, AREA_SIZE_M[1])[0]] = ASPHALT
    labels[rect(0, 8.0, 0, 14.0)[0]] = CONCRETE                                  # apron
    sl, an, ae = rect(8.01, 31.0, 0.0, 13.0)                                      # rubble field
    labels[sl][((an - 24.5) / 5.2) ** 2 + ((ae - 6.0) / 6.2) ** 2 + 0.6 * ragged[sl] < 1.0] = GRAVEL
    sl, an, ae = rect(34.0, AREA_SIZE_M[0], 25.0, AREA_SIZE_M[1])                  # lawn
    labels[sl][((an - 41.0) / 6.0) ** 2 + ((ae - 31.0) / 5.0) ** 2 + 0.8 * ragged[sl] < 1.0] = GRASS
    earth = cv.noise(shape, {300 * s: 1.0, 80 * s: 0.4})
    earth += 1.6 * ragged
    labels[(earth > 2.1) & (labels == GRASS)] = EARTH
    del ragged, earth, dn, de

    # --- texture: per-material mean plus per-material octave amplitudes
    def lut(values: dict) -> np.ndarray:
        t = np.zeros(256, np.float32)
        for mat, val in values.items():
            t[mat] = val
        return t

    tex = cv.t
    tex[:] = cv2.LUT(labels, lut({k: v[0] for k, v in _MATERIAL.items()}))
    for k, cell in enumerate(_OCTAVES[:_FINE]):               # material-specific grain
        o = _octave(rng, shape, cell * s if cell > 1 else 1)
        o *= cv2.LUT(labels, lut({mat: amps[k] for mat, (_, amps) in _MATERIAL.items()}))
        tex += o
    # coarse octaves (dirt, wear, light): one field, scaled per material
    o = _fbm(rng, shape, {cell * s: 1.0 for cell in _OCTAVES[_FINE:]})
    o *= cv2.LUT(labels, lut({mat: math.sqrt(sum(a * a for a in amps[_FINE:]) / (len(_OCTAVES) - _FINE))
                              for mat, (_, amps) in _MATERIAL.items()}))
    tex += o
    # stones in the gravel and aggregate in the asphalt: sparse bright/dark cells
    w = rng.standard_normal(shape, dtype=np.float32)
    gravelish = (labels == GRAVEL) | (labels == EARTH)
    np.add(tex, 38, out=tex, where=(w > 1.9) & gravelish)
    np.add(tex, -34, out=tex, where=(w < -2.1) & gravelish)
    np.add(tex, 45, out=tex, where=(w > 2.4) & (labels == ASPHALT))
    # grass: darker tufts
    cv2.GaussianBlur(w, (0, 0), 1.2 * s + 0.3, dst=o)
    np.add(tex, -16, out=tex, where=(o > 0.45) & (labels == GRASS))
    del w, o, gravelish

    # oil stains and patches on asphalt and concrete
    for _ in range(int(rng.integers(14, 22))):
        pn = rng.uniform(AREA_SW_NED[0] + 1, AREA_SW_NED[0] + AREA_SIZE_M[0] - 1)
        pe = rng.uniform(AREA_SW_NED[1] + 1, AREA_SW_NED[1] + AREA_SIZE_M[1] - 1)
        r = rng.uniform(0.3, 1.4)
        sl, u, v = cv.local(pn, pe, rng.uniform(0, 180), r * 1.6)
        if sl is None:
            continue
        blob = cv.noise(np.broadcast(u, v).shape, {12 * s: 0.3, 40 * s: 0.3})
        d = np.sqrt((u / r) ** 2 + (v / (r * rng.uniform(0.4, 1.0))) ** 2) + blob
        a = np.clip(1.2 - d, 0, 1) * rng.uniform(0.15, 0.35)
        hard = np.isin(labels[sl], (ASPHALT, CONCRETE))
        tex[sl] *= 1 - a * hard

    # cracks in the asphalt, joints in the concrete apron
    crack = np.zeros(shape, np.uint8)
    for _ in range(int(rng.integers(50, 80))):
        pn = rng.uniform(AREA_SW_NED[0], AREA_SW_NED[0] + AREA_SIZE_M[0])
        pe = rng.uniform(AREA_SW_NED[1], AREA_SW_NED[1] + AREA_SIZE_M[1])
        ang = rng.uniform(0, 2 * math.pi)
        pts = []
        for _ in range(int(rng.integers(8, 40))):
            pts.append(((pe - cv.e0) / m, (pn - cv.n0) / m))
            ang += rng.normal(0, 0.45)
            step = rng.uniform(0.05, 0.2)
            pn += step * math.cos(ang)
            pe += step * math.sin(ang)
        cv2.polylines(crack, [np.int32(np.round(pts))], False, 255, thickness=1 + int(rng.integers(0, 2)))
    an0, ae0 = AREA_SW_NED
    # concrete slabs of irregular size, joints slightly wavy
    for x in np.cumsum(rng.uniform(2.3, 3.9, 6)):
        if x < 14.0:
            ys = np.linspace(0, 8.0, 30)
            xs = x + np.cumsum(rng.normal(0, 0.01, ys.size))
            pts = np.stack([(ae0 + xs - cv.e0) / m, (an0 + ys - cv.n0) / m], -1)
            cv2.polylines(crack, [np.int32(np.round(pts))], False, 255, thickness=max(1, int(round(0.015 / m))))
    for y in np.cumsum(rng.uniform(2.2, 3.6, 4)):
        if y < 8.0:
            xs = np.linspace(0, 14.0, 40)
            ys = y + np.cumsum(rng.normal(0, 0.01, xs.size))
            pts = np.stack([(ae0 + xs - cv.e0) / m, (an0 + ys - cv.n0) / m], -1)
            cv2.polylines(crack, [np.int32(np.round(pts))], False, 255, thickness=max(1, int(round(0.015 / m))))
    np.multiply(tex, 0.55, out=tex, where=(crack > 0) & ((labels == ASPHALT) | (labels == CONCRETE)))
    return labels


def _paint(cv: _Canvas, layer: np.ndarray, value: float, labels: np.ndarray, s: float):
    """Blend a painted layer (uint8 alpha 0..255, rows north) onto hard ground, with wear."""
    ys, xs = np.nonzero(layer)
    if ys.size == 0:
        return
    sl = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
    a = layer[sl].astype(np.float32) / 255.0
    wear = cv.noise(a.shape, {3 * s: 0.35, 10 * s: 0.35, 40 * s: 0.5})
    a *= np.clip(1.15 + wear, 0.0, 1.0)
    hard = np.isin(labels[sl], (ASPHALT, CONCRETE))
    a *= hard
    cv.t[sl] += a * (value - cv.t[sl])


def _markings(cv: _Canvas, labels: np.ndarray, s: float):
    rng, m = cv.rng, cv.m
    layer = np.zeros((cv.rows, cv.cols), np.uint8)

    def px(n, e):
        return int(round((e - cv.e0) / m)), int(round((n - cv.n0) / m))

    def line(n1, e1, n2, e2, width_m):
        cv2.line(layer, px(n1, e1), px(n2, e2), 255, max(1, int(round(width_m / m))), cv2.LINE_AA)

    def text(msg, n, e, height_m, yaw_quarter=0):
        """Text north up (as it is read from above), its bottom-left at (n, e)."""
        scale = height_m / m / 22.0
        thick = max(1, int(round(0.13 / m)))
        (tw, th), base = cv2.getTextSize(msg, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        patch = np.zeros((th + base + 2 * thick, tw + 2 * thick), np.uint8)
        cv2.putText(patch, msg, (thick, th + thick), cv2.FONT_HERSHEY_SIMPLEX, scale, 255, thick, cv2.LINE_AA)
        patch = np.rot90(patch[::-1], yaw_quarter)           # image rows go south; ours north
        c0, r0 = px(n, e)
        r1, c1 = min(cv.rows, r0 + patch.shape[0]), min(cv.cols, c0 + patch.shape[1])
        layer[r0:r1, c0:c1] = np.maximum(layer[r0:r1, c0:c1], patch[:r1 - r0, :c1 - c0])
        for rr in np.arange(r0, r1, 10):                      # keep clutter off the lettering
            for cc in np.arange(c0, c1, 10):
                cv.occupy(cv.n0 + rr * m, cv.e0 + cc * m, 0.05)

    # take-off pads: ring, cross, number
    for i, (pn, pe) in enumerate(TAKEOFF_NED):
        cv2.circle(layer, px(pn, pe), int(round(1.05 / m)), 255, max(1, int(round(0.09 / m))), cv2.LINE_AA)
        line(pn - 0.35, pe, pn + 0.35, pe, 0.06)
        line(pn, pe - 0.35, pn, pe + 0.35, 0.06)
        text(str(i + 1), pn + 0.45, pe + 0.4, 0.38)
    # area lettering and an arrow on the apron
    text("SRZ", *cv.area(1.0, 11.0), 1.0)
    text("ZUFAHRT", *cv.area(9.6, 13.2), 0.8, yaw_quarter=1)
    an, ae = cv.area(6.3, 2.0)
    for dn, de in ((0, 0), (0, 3.0)):
        line(an + dn, ae + de, an + dn, ae + de + 2.2, 0.15)
    arrow = np.array([cv.area(6.9, 1.2), cv.area(6.9, 3.4), cv.area(7.3, 3.4), cv.area(6.6, 4.3),
                      cv.area(5.9, 3.4), cv.area(6.3, 3.4), cv.area(6.3, 1.2)])
    cv2.fillPoly(layer, [np.int32([px(n, e) for n, e in arrow])], 255, cv2.LINE_AA)
    # apron edge
    for (a1, b1, a2, b2) in ((0.15, 0.15, 0.15, 13.85), (0.15, 13.85, 7.85, 13.85), (7.85, 0.15, 7.85, 13.85)):
        line(*cv.area(a1, b1), *cv.area(a2, b2), 0.1)
    # parking bays east of the apron (jittered spacing)
    x = 15.0
    line(*cv.area(6.3, 15.0), *cv.area(6.3, 31.0), 0.12)
    while x < 31.0:
        line(*cv.area(0.6, x), *cv.area(6.3, x + rng.normal(0, 0.03)), 0.12)
        x += rng.uniform(3.1, 3.7)
    # dashed centre line of the driveway, gaps and dashes of random length
    y = 8.5
    while y < 24.0:
        dash = rng.uniform(1.2, 2.2)
        line(*cv.area(y, 15.6), *cv.area(min(y + dash, 24.5), 15.6 + rng.normal(0, 0.02)), 0.12)
        y += dash + rng.uniform(1.2, 2.2)
    # hatched no-parking box in front of the hall door
    b = [cv.area(12.0, 19.3), cv.area(16.0, 19.3), cv.area(16.0, 21.6), cv.area(12.0, 21.6)]
    cv2.polylines(layer, [np.int32([px(n, e) for n, e in b])], True, 255, max(1, int(round(0.1 / m))), cv2.LINE_AA)
    box = cv.window(*cv.area(14.0, 20.45), 2.4)
    nn, ee = cv.coords(box)
    an_, ae_ = nn - AREA_SW_NED[0], ee - AREA_SW_NED[1]
    outside_box = ~((an_ > 12.0) & (an_ < 16.0) & (ae_ > 19.3) & (ae_ < 21.6))
    off = (box[1].start, box[0].start)
    y = 12.0 - 2.3
    while y < 16.0:
        sub = np.zeros(outside_box.shape, np.uint8)
        p1, p2 = px(*cv.area(y, 19.3)), px(*cv.area(y + 2.3, 21.6))
        cv2.line(sub, (p1[0] - off[0], p1[1] - off[1]), (p2[0] - off[0], p2[1] - off[1]), 255,
                 max(1, int(round(0.1 / m))), cv2.LINE_AA)
        sub[outside_box] = 0
        layer[box] = np.maximum(layer[box], sub)
        y += rng.uniform(0.45, 0.7)
    _paint(cv, layer, 212.0, labels, s)

    # manhole covers and drain grates (cast iron, darker, with a pattern)
    for _ in range(int(rng.integers(5, 8))):
        pn, pe = cv.area(rng.uniform(1, 41), rng.uniform(1, 31))
        if labels[px(pn, pe)[1], px(pn, pe)[0]] not in (ASPHALT, CONCRETE):
            continue
        sl, u, v = cv.local(pn, pe, rng.uniform(0, 90), 0.45)
        r = np.sqrt(u * u + v * v)
        disc = r < 0.32
        pat = 0.5 + 0.5 * np.sign(np.sin(u * rng.uniform(35, 45)) * np.sin(v * rng.uniform(35, 45)))
        val = 62 + 22 * pat + cv.noise(r.shape, {1: 6, 3 * s: 6})
        val[(r > 0.28) & disc] = 48
        cv.t[sl][disc] = val[disc]
        cv.occupy(pn, pe, 0.4)


def _nearest(x: np.ndarray, marks: np.ndarray) -> np.ndarray:
    """Distance from each x to the nearest of the sorted `marks`."""
    k = np.clip(np.searchsorted(marks, x), 1, marks.size - 1)
    return np.minimum(np.abs(x - marks[k - 1]), np.abs(marks[k] - x))


def _roof_tiles(cv: _Canvas, d: np.ndarray, along: np.ndarray, face: np.ndarray, base: float, s: float):
    """Clay tiles: rows parallel to the eaves at jittered spacing, tiles of random length and
    brightness, a dark shadow line at each row's lower edge and at the joints, lichen."""
    rng = cv.rng
    edges = np.concatenate([[0.0], np.cumsum(rng.uniform(0.29, 0.36, 64))])
    row = np.clip(np.searchsorted(edges, d) - 1, 0, len(edges) - 2)
    frac = (d - edges[row]) / (edges[row + 1] - edges[row])
    offs = rng.uniform(0, 1, (2, len(edges)))
    width = rng.uniform(0.2, 0.26, (2, len(edges)))
    pos = along / width[face, row] + offs[face, row]
    col = np.floor(pos).astype(np.int64)
    cfr = pos - col
    table = rng.uniform(-1, 1, (2, len(edges), 256)).astype(np.float32)
    val = base + 16 * table[face, row, col % 256]
    val -= 28 * (frac < 0.12)                                  # shadow of the row above
    val += 10 * (frac > 0.8)
    val -= 14 * ((cfr < 0.07) | (cfr > 0.95))                  # joints
    val += cv.noise(d.shape, {1: 7, 2 * s: 6, 6 * s: 5, 30 * s: 5, 120 * s: 5})
    lichen = cv.noise(d.shape, {8 * s: 0.6, 30 * s: 1.0})
    val += 26 * np.clip(lichen - 1.3, 0, 1)
    return val


def _building(cv: _Canvas, an: float, ae: float, len_n: float, len_e: float, kind: str,
              eave: float, ridge: float, s: float):
    """An axis-aligned building from its south-west corner (area coordinates)."""
    rng = cv.rng
    cn, ce = cv.area(an + len_n / 2, ae + len_e / 2)
    sl, u, v = cv.local(cn, ce, 0.0, max(len_n, len_e) / 2 + 0.1)   # u north, v east
    u = np.broadcast_to(u, np.broadcast(u, v).shape)
    v = np.broadcast_to(v, u.shape)
    inside = (np.abs(u) <= len_n / 2) & (np.abs(v) <= len_e / 2)
    fine = {1: 6, 2 * s: 5, 5 * s: 5, 16 * s: 5, 60 * s: 6, 200 * s: 6}
    if kind == "gable":        # ridge along north
        half = len_e / 2
        d = half - np.abs(v)
        z = eave + (ridge - eave) * d / half
        face = (v > 0).astype(np.int64)
        val = _roof_tiles(cv, d, u, face, 118.0, s)
        val[d < 0.14] = 95 + cv.noise(d.shape, {1: 6, 3 * s: 6})[d < 0.14]     # ridge cap
    elif kind == "hip":
        half = min(len_n, len_e) / 2
        dv, du = len_e / 2 - np.abs(v), len_n / 2 - np.abs(u)
        d = np.minimum(dv, du)
        z = eave + (ridge - eave) * d / half
        side = dv <= du
        face = (np.where(side, v, u) > 0).astype(np.int64)
        along = np.where(side, u, v)
        val = _roof_tiles(cv, d, along, face, 104.0, s)
        hips = np.abs(dv - du) < 0.08
        val[hips | (d < 0.1)] -= 20
    elif kind in ("flat", "tower"):
        wide = 0.22 if kind == "flat" else 0.32
        edge_u, edge_v = len_n / 2 - np.abs(u), len_e / 2 - np.abs(v)
        parapet = inside & ((edge_u < wide) | (edge_v < wide))
        z = np.where(parapet, np.float32(ridge), np.float32(eave))
        if kind == "flat":
            # light membrane in strips of jittered width, seams, dirt and puddle stains
            seams = np.concatenate([[-len_e], np.cumsum(rng.uniform(0.9, 1.15, 40)) - len_e / 2])
            k = np.searchsorted(seams, v)
            strip = rng.uniform(-8, 8, seams.size + 1)[k]
            val = 168 + strip + cv.noise(u.shape, fine)
            val -= 22 * (_nearest(v, seams) < 0.025)
            dirt = cv.noise(u.shape, {20 * s: 0.5, 80 * s: 1.0, 250 * s: 0.8})
            val -= 30 * np.clip(dirt - 0.8, 0, 1.2)
        else:
            val = 142 + cv.noise(u.shape, {1: 9, 2 * s: 8, 6 * s: 7, 20 * s: 6, 70 * s: 7})
            stains = cv.noise(u.shape, {15 * s: 0.6, 50 * s: 1.0})
            val -= 35 * np.clip(stains - 0.7, 0, 1.0)
        # parapet coping: stones of random length and tone, dark joints
        seg_u = np.cumsum(rng.uniform(0.5, 1.4, int(len_n) * 2 + 4)) - len_n / 2 - 0.5
        seg_v = np.cumsum(rng.uniform(0.5, 1.4, int(len_e) * 2 + 4)) - len_e / 2 - 0.5
        ew = edge_v < edge_u                                   # on the east or west side
        stone = np.where(ew, np.searchsorted(seg_u, u), np.searchsorted(seg_v, v) + 500)
        joint = np.where(ew, _nearest(u, seg_u), _nearest(v, seg_v)) < 0.012
        tone = rng.uniform(-14, 14, 1000).astype(np.float32)
        cop = (rng.uniform(175, 195) + tone[np.clip(stone, 0, 999)] + cv.noise(u.shape, {1: 7, 3 * s: 6, 12 * s: 6})
               - 30 * joint)
        val = np.where(parapet, cop, val)
    else:
        raise ValueError(kind)
    h = cv.h[sl]
    t = cv.t[sl]
    h[inside] = z[inside]
    t[inside] = val[inside]
    cv.occupy_mask(sl, inside)
    return sl


def _box_on_roof(cv: _Canvas, an, ae, len_n, len_e, top, value, s, pattern=None):
    n, e = cv.area(an + len_n / 2, ae + len_e / 2)
    sl, u, v = cv.local(n, e, 0.0, max(len_n, len_e) / 2 + 0.05)
    u = np.broadcast_to(u, np.broadcast(u, v).shape)
    v = np.broadcast_to(v, u.shape)
    inside = (np.abs(u) <= len_n / 2) & (np.abs(v) <= len_e / 2)
    val = value + cv.noise(u.shape, {1: 6, 2 * s: 5, 8 * s: 5, 30 * s: 5})
    if pattern is not None:
        val = pattern(u, v, val)
    cv.h[sl][inside] = top
    cv.t[sl][inside] = val[inside]


def _structures(cv: _Canvas, s: float):
    rng = cv.rng
    # training house (gable) and the tower (the highest point: its parapet)
    _building(cv, 26.0, 17.0, 10.0, 10.0, "gable", 4.6, 6.5, s)
    _building(cv, 36.0, 19.5, 5.0, 5.0, "tower", 8.0, TALLEST_M, s)
    _box_on_roof(cv, 37.0, 20.3, 0.8, 0.8, 8.25, 110.0, s,            # roof hatch
                 pattern=lambda u, v, val: val - 30 * ((np.abs(u) > 0.33) | (np.abs(v) > 0.33)))
    # equipment hall (flat) with air-handling units and skylights
    _building(cv, 9.0, 22.0, 12.0, 9.5, "flat", 4.2, 4.45, s)

    def fan(rng):
        """An air-handling unit: fan grille (random blade count and place), access panels."""
        blades, fr, fu = int(rng.integers(5, 10)), rng.uniform(0.22, 0.34), rng.uniform(0.25, 0.4)
        phase, panel = rng.uniform(0, np.pi), rng.uniform(-0.5, 0.1)

        def pattern(u, v, val):
            r = np.sqrt((u - fu) ** 2 + v * v)
            blade = np.sin(np.arctan2(v, u - fu) * blades + phase) > 0
            val = np.where(r < fr, 55 + 25 * blade, val)
            val = np.where(r < 0.05, 150, val)
            val = np.where((np.abs(u - panel) < 0.012) & (r > fr), val - 30, val)
            return val - 25 * ((np.abs(u) > 0.7) | (np.abs(v) > 0.47))
        return pattern

    def skylight(rng):
        """A skylight: glass with a bright (sky) and a dark (interior) part, split at random."""
        split, side = rng.uniform(-0.2, 0.2), rng.choice((-1, 1))
        ang = rng.uniform(-0.6, 0.6)

        def pattern(u, v, val):
            glass = side * (v - split - ang * u) > 0
            return np.where(glass, val - rng.uniform(55, 85), val) - 35 * ((np.abs(u) > 0.52) | (np.abs(v) > 0.37))
        return pattern
    _box_on_roof(cv, 11.0, 24.0, 1.5, 1.0, 5.0, rng.uniform(130, 165), s, pattern=fan(rng))
    _box_on_roof(cv, 16.5, 28.5, 1.5, 1.0, 5.0, rng.uniform(130, 165), s, pattern=fan(rng))
    for (a, b) in ((13.0, 27.0), (15.2, 27.0), (17.4, 24.5), (10.5, 28.6)):
        _box_on_roof(cv, a + rng.uniform(-0.3, 0.3), b + rng.uniform(-0.3, 0.3), 1.2, 0.9, 4.5,
                     rng.uniform(185, 210), s, pattern=skylight(rng))
    # smoke house (hip roof)
    _building(cv, 31.0, 2.0, 7.0, 9.0, "hip", 3.1, 5.4, s)
    # containers
    _container(cv, *cv.area(15.03, 2.72), 0.0, 2.59, s)
    _container(cv, *cv.area(15.03, 2.72), 0.0, 5.18, s)      # stacked
    _container(cv, *cv.area(23.0, 14.0), 25.0, 2.59, s)
    _container(cv, *cv.area(39.6, 12.5), 90.0, 2.59, s)
    # walls: the training maze and a free-standing wall
    for (a1, b1, a2, b2, hgt) in ((10.0, 9.0, 18.0, 9.0, 2.5), (18.0, 9.0, 18.0, 12.0, 2.5),
                                  (18.0, 13.1, 18.0, 16.5, 2.5), (12.0, 13.5, 16.2, 13.5, 2.0),
                                  (14.1, 11.0, 14.1, 13.5, 3.0), (29.8, 12.2, 24.8, 12.2, 2.8)):
        _wall(cv, *cv.area(a1, b1), *cv.area(a2, b2), 0.24, hgt, s)
    del rng


def _container(cv: _Canvas, n, e, yaw, top, s):
    """A 20-ft ISO container (6.06 x 2.44 m), its length along yaw; corrugated roof, rust."""
    rng = cv.rng
    L, W = 6.06, 2.44
    sl, u, v = cv.local(n, e, yaw, 3.3)
    inside = (np.abs(u) <= L / 2) & (np.abs(v) <= W / 2)
    base = rng.uniform(95, 175)
    ribs = np.concatenate([[-4.0], np.cumsum(rng.uniform(0.24, 0.31, 30)) - L / 2])
    k = np.searchsorted(ribs, u)
    fr = (u - ribs[np.clip(k - 1, 0, ribs.size - 1)]) / 0.27
    val = base + rng.uniform(-5, 5, ribs.size + 1)[k] + 9 * np.cos(2 * math.pi * np.clip(fr, 0, 1))
    val = val + cv.noise(u.shape, {1: 6, 2 * s: 5, 6 * s: 5, 25 * s: 6, 90 * s: 6})
    rust = cv.noise(u.shape, {5 * s: 0.5, 20 * s: 0.8, 60 * s: 0.6})
    val -= 45 * np.clip(rust - 0.9, 0, 1)
    rim = inside & ((L / 2 - np.abs(u) < 0.12) | (W / 2 - np.abs(v) < 0.08))
    val = np.where(rim, base + 25, val)
    corners = inside & (L / 2 - np.abs(u) < 0.18) & (W / 2 - np.abs(v) < 0.16)
    val = np.where(corners, 60.0, val)
    cv.h[sl][inside] = top
    cv.t[sl][inside] = val[inside]
    cv.occupy_mask(sl, inside)


def _wall(cv: _Canvas, n1, e1, n2, e2, thick, height, s):
    n, e = (n1 + n2) / 2, (e1 + e2) / 2
    L = math.hypot(n2 - n1, e2 - e1)
    yaw = math.degrees(math.atan2(e2 - e1, n2 - n1))
    sl, u, v = cv.local(n, e, yaw, L / 2 + 0.3)
    inside = (np.abs(u) <= L / 2) & (np.abs(v) <= thick / 2)
    val = 176 + cv.noise(np.broadcast(u, v).shape, {1: 8, 2 * s: 6, 6 * s: 6, 30 * s: 6})
    seg = np.cumsum(cv.rng.uniform(0.9, 1.3, int(L) + 3)) - L / 2           # coping stones
    val -= 30 * (_nearest(np.broadcast_to(u, val.shape), seg) < 0.012)
    cv.h[sl][inside] = height
    cv.t[sl][inside] = val[inside]
    cv.occupy_mask(sl, inside)


def _place(cv: _Canvas, n, e, yaw, shape_fn, radius, occupy=True):
    """Put a small object on the ground: shape_fn(u, v) -> (mask, height above ground, value)."""
    sl, u, v = cv.local(n, e, yaw, radius)
    if sl is None:
        return
    u = np.broadcast_to(u, np.broadcast(u, v).shape)
    v = np.broadcast_to(v, u.shape)
    mask, dz, val = shape_fn(u, v)
    if not mask.any():
        return
    base = float(np.median(cv.h[sl][mask]))                   # sits on the ground under it
    hz = base + (dz if np.isscalar(dz) else dz[mask])
    cv.h[sl][mask] = np.maximum(cv.h[sl][mask], hz)
    cv.t[sl][mask] = (val if np.isscalar(val) else val[mask])
    if occupy:
        cv.occupy(n, e, radius)


def _rubble_and_wrecks(cv: _Canvas, s: float):
    rng = cv.rng
    # debris heap on the rubble field: pieces stacked over a mound
    cn, ce = cv.area(24.0, 5.5)
    sl, u, v = cv.local(cn, ce, 30.0, 3.2)
    mound = np.clip(1.0 - (u / 2.8) ** 2 - (v / 1.9) ** 2, 0, 1)
    lumpy = cv.noise(mound.shape, {4 * s: 0.08, 15 * s: 0.12, 50 * s: 0.15})
    hz = 0.9 * np.sqrt(mound) + lumpy * (mound > 0)
    inside = hz > 0.04
    val = 125 + cv.noise(mound.shape, {1: 16, 2 * s: 15, 5 * s: 14, 15 * s: 10, 50 * s: 8})
    cv.h[sl][inside] += hz[inside]
    cv.t[sl][inside] = val[inside]
    for _ in range(160):
        pu, pv = rng.normal(0, 1.3), rng.normal(0, 0.9)
        _debris(cv, cn + pu, ce + pv, s, occupy=False, big=True)
    cv.occupy(cn, ce, 3.0)
    # car wrecks
    _car(cv, *cv.area(26.8, 9.3), 72.0, s)
    _car(cv, *cv.area(4.0, 20.5), 3.0, s)


def _debris(cv: _Canvas, n, e, s, occupy=True, big=False):
    rng = cv.rng
    kind = rng.integers(0, 3)
    size = rng.uniform(0.1, 0.8 if big else 0.6)
    value = rng.uniform(45, 215)
    if kind == 0:       # plank
        Lp, Wp = rng.uniform(0.6, 2.2), rng.uniform(0.08, 0.2)
        dz = rng.uniform(0.02, 0.06)

        def fn(u, v):
            mask = (np.abs(u) <= Lp / 2) & (np.abs(v) <= Wp / 2)
            return mask, dz, value + cv.noise(u.shape, {1: 8, 4 * s: 10})
        _place(cv, n, e, rng.uniform(0, 180), fn, Lp / 2 + 0.05, occupy)
    else:               # irregular slab or chunk
        k = int(rng.integers(3, 8))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        rad = size / 2 * rng.uniform(0.5, 1.0, k)
        poly = np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)
        dz = rng.uniform(0.03, 0.35 if kind == 1 else 0.12)

        def fn(u, v):
            res = cv.m
            mask = np.zeros(u.shape, np.uint8)
            # polygon in the window's pixel frame (u north-ish, v east-ish: yaw 0)
            r0, c0 = -u[0, 0] / res, -v[0, 0] / res
            pts = np.int32(np.round(np.stack([c0 + poly[:, 1] / res, r0 + poly[:, 0] / res], -1) * 16))
            cv2.fillPoly(mask, [pts], 1, cv2.LINE_8, shift=4)
            mask = mask.astype(bool)
            tilt = dz * (1 + 0.4 * (u * rng.normal() + v * rng.normal()) / max(size, 0.1))
            return mask, np.clip(tilt, 0.01, None), value + cv.noise(u.shape, {1: 10, 2 * s: 8, 6 * s: 8})
        _place(cv, n, e, 0.0, fn, size / 2 + 0.05, occupy)


def _car(cv: _Canvas, n, e, yaw, s):
    """A burnt-out car: bonnet, cabin roof with dark window band, boot."""
    rng = cv.rng
    L, W = 4.3, 1.78
    base = rng.uniform(60, 95)

    def fn(u, v):
        body = (np.abs(u) <= L / 2) & (np.abs(v) <= W / 2)
        cabin = (u > -1.2) & (u < 0.9) & (np.abs(v) < W / 2 - 0.12)
        glass = cabin & ~((u > -0.9) & (u < 0.6) & (np.abs(v) < W / 2 - 0.28))
        dz = np.where(cabin, 1.42, np.where(u > 0, 0.88, 0.95))
        val = base + cv.noise(u.shape, {1: 9, 2 * s: 9, 6 * s: 9, 20 * s: 10, 60 * s: 8})
        rust = cv.noise(u.shape, {6 * s: 0.5, 25 * s: 1.0})
        val = val + 40 * np.clip(rust - 0.6, 0, 1)
        val = np.where(glass, 38 + cv.noise(u.shape, {1: 5, 5 * s: 5}), val)
        val = np.where(body & (np.abs(np.abs(u) - 1.35) < 0.02), val - 25, val)   # panel gaps
        return body, dz, val
    _place(cv, n, e, yaw, fn, 2.4)


def _clutter(cv: _Canvas, s: float):
    """Barrels, pallets, tyres, boxes and debris on free open ground."""
    rng = cv.rng

    def random_spot(radius, inside_area=True, tries=60):
        for _ in range(tries):
            if inside_area:
                n, e = cv.area(rng.uniform(0.5, AREA_SIZE_M[0] - 0.5), rng.uniform(0.5, AREA_SIZE_M[1] - 0.5))
            else:
                n = rng.uniform(cv.n0 + 1, cv.n0 + cv.rows * cv.m - 1)
                e = rng.uniform(cv.e0 + 1, cv.e0 + cv.cols * cv.m - 1)
            if min(math.hypot(n - pn, e - pe) for pn, pe in TAKEOFF_NED) < 2.2:
                continue
            if cv.free(n, e, radius + 0.15):
                return n, e
        return None

    def barrel(n, e):
        top = rng.uniform(55, 200)

        def fn(u, v):
            r = np.sqrt(u * u + v * v)
            mask = r <= 0.29
            val = top + cv.noise(u.shape, {1: 6, 3 * s: 6, 10 * s: 6})
            val = np.where((r > 0.23) & (r < 0.26), val - 40, val)
            val = np.where(np.hypot(u - 0.16, v) < 0.03, 35, val)
            val = np.where(np.hypot(u + 0.16, v) < 0.045, 35, val)
            return mask, 0.88, val
        _place(cv, n, e, rng.uniform(0, 360), fn, 0.3)

    def pallet(n, e, layers=1):
        wood = rng.uniform(135, 190)
        widths = rng.uniform(0.09, 0.125, 6)
        tones = rng.uniform(-12, 12, 6)

        def fn(u, v):
            mask = (np.abs(u) <= 0.6) & (np.abs(v) <= 0.4)
            edges = np.cumsum(np.concatenate([[-0.4], np.full(6, 0.8 / 6)]))
            k = np.clip(np.searchsorted(edges, v) - 1, 0, 5)
            board = np.abs(v - (edges[k] + edges[k + 1]) / 2) < widths[k] / 2
            grain = cv.noise(u.shape, {1: 5, 3 * s: 6}) + 8 * np.sin(u * rng.uniform(30, 60) + 5 * v)
            val = np.where(board, wood + grain + tones[k], 50)
            dz = np.where(board, 0.144 * layers, 0.144 * layers - 0.12)
            return mask, dz, val
        _place(cv, n, e, rng.uniform(0, 180), fn, 0.75)

    def tyres(n, e):
        k = int(rng.integers(1, 5))

        def fn(u, v):
            r = np.sqrt(u * u + v * v)
            ro = 0.31
            mask = r <= ro
            ring = r > 0.19
            tread = 8 * np.sign(np.sin(np.arctan2(v, u) * 40))
            val = np.where(ring, 42 + tread + cv.noise(u.shape, {1: 6, 3 * s: 5}), 95)
            dz = np.where(ring, 0.2 * k, 0.2 * k - 0.2 if k > 1 else 0.0)
            return mask, dz, val
        _place(cv, n, e, 0.0, fn, 0.33)

    def box(n, e):
        a, b = rng.uniform(0.2, 1.0), rng.uniform(0.2, 1.0)
        hgt = rng.uniform(0.2, 1.0)
        val0 = rng.uniform(110, 205)
        tape = rng.random() < 0.6
        tape_v, tape_w, tape_d = rng.uniform(-0.1, 0.1) * b, rng.uniform(0.02, 0.05), rng.uniform(-40, 25)
        rim, rim_d = rng.uniform(0.0, 0.04), rng.uniform(-25, 10)
        label = rng.uniform(-0.3, 0.3, 2) * (a, b), rng.uniform(0.05, 0.2, 2), rng.uniform(-60, 40)

        def fn(u, v):
            mask = (np.abs(u) <= a / 2) & (np.abs(v) <= b / 2)
            val = val0 + cv.noise(u.shape, {1: 6, 3 * s: 6, 12 * s: 6, 40 * s: 6})
            if tape:
                val = np.where(np.abs(v - tape_v) < tape_w / 2, val + tape_d, val)
            (lu, lv), (su, sv), ld = label
            val = np.where((np.abs(u - lu) < su) & (np.abs(v - lv) < sv), val + ld, val)
            val = np.where((a / 2 - np.abs(u) < rim) | (b / 2 - np.abs(v) < rim), val + rim_d, val)
            return mask, hgt, val
        _place(cv, n, e, rng.uniform(0, 180), fn, max(a, b) * 0.75)

    # groups of barrels by the hall and the rubble field
    for (an, ae, count) in ((7.5, 21.5, 7), (22.0, 1.5, 5), (28.5, 14.8, 4)):
        gn, ge = cv.area(an, ae)
        for _ in range(count):
            for _ in range(20):
                n, e = gn + rng.normal(0, 0.8), ge + rng.normal(0, 0.8)
                if cv.free(n, e, 0.31):
                    barrel(n, e)
                    break
    # pallet stacks by the containers
    for (an, ae) in ((11.0, 5.0), (19.2, 2.0), (20.0, 4.0)):
        n, e = cv.area(an + rng.normal(0, 0.2), ae + rng.normal(0, 0.2))
        if cv.free(n, e, 0.75):
            pallet(n, e, layers=int(rng.integers(1, 6)))
    for maker, count, radius, inside in ((barrel, 8, 0.3, True), (pallet, 8, 0.75, True),
                                         (tyres, 10, 0.33, True), (box, 45, 0.6, True),
                                         (box, 10, 0.6, False), (pallet, 3, 0.75, False)):
        for _ in range(count):
            spot = random_spot(radius, inside)
            if spot:
                maker(*spot)
    for _ in range(140):
        spot = random_spot(0.4, inside_area=rng.random() < 0.8)
        if spot:
            _debris(cv, *spot, s)


def _vegetation(cv: _Canvas, s: float):
    """Bushes and a hedge (fractal heights up to 1.8 m) and a few trees (crowns up to 6.5 m) in
    the margin, a bush on the lawn in the area's north-east corner."""
    rng = cv.rng
    N0, N1 = cv.n0, cv.n0 + (cv.rows - 1) * cv.m
    E0, E1 = cv.e0, cv.e0 + (cv.cols - 1) * cv.m
    a_n0, a_e0 = AREA_SW_NED
    a_n1, a_e1 = a_n0 + AREA_SIZE_M[0], a_e0 + AREA_SIZE_M[1]

    def in_margin(n, e, r):
        return not (a_n0 - 1.5 - r < n < a_n1 + 1.5 + r and a_e0 - 1.5 - r < e < a_e1 + 1.5 + r)

    def patch(n, e, rn, re, yaw, hmax, tree=False):
        sl, u, v = cv.local(n, e, yaw, max(rn, re) * 1.35)
        if sl is None:
            return
        shape = np.broadcast(u, v).shape
        edge = cv.noise(shape, {10 * s: 0.08, 30 * s: 0.12, 90 * s: 0.15})
        d = np.sqrt((u / rn) ** 2 + (v / re) ** 2) + edge
        env = np.clip(1.0 - d, 0, 1)
        mask = env > 0
        if not mask.any():
            return
        frac = cv.noise(shape, {1: 0.03, 2 * s: 0.05, 5 * s: 0.07, 14 * s: 0.1, 40 * s: 0.12, 120 * s: 0.12})
        shape_z = np.sqrt(env) if tree else np.clip(env * 3.0, 0, 1)
        hz = hmax * np.clip(shape_z * (0.85 + frac), 0, 1.0)
        ground = cv.h[sl]
        top = np.where(mask, np.maximum(ground, ground + hz), ground)
        rel = np.clip(hz / max(hmax, 1e-3), 0, 1)
        leaves = cv.noise(shape, {1: 12, 2 * s: 12, 4 * s: 10, 10 * s: 7})
        val = 58 + 55 * rel + leaves
        cv.h[sl] = top
        cv.t[sl][mask] = val[mask]
        cv.occupy(n, e, max(rn, re))

    placed = 0
    for _ in range(200):
        if placed >= 9:
            break
        n, e = rng.uniform(N0 + 1, N1 - 1), rng.uniform(E0 + 1, E1 - 1)
        rn, re = rng.uniform(0.8, 2.6), rng.uniform(0.8, 2.6)
        if not in_margin(n, e, max(rn, re)) or not cv.free(n, e, max(rn, re)):
            continue
        patch(n, e, rn, re, rng.uniform(0, 180), rng.uniform(0.6, 1.8))
        placed += 1
    # a hedge along the west margin and trees
    n_mid = (a_n0 + a_n1) / 2
    patch(n_mid + rng.uniform(-4, 4), a_e0 - 4.5, 9.0, 0.9, 0.0, 1.6)
    trees = 0
    for _ in range(200):
        if trees >= 3:
            break
        n, e = rng.uniform(N0 + 2, N1 - 2), rng.uniform(E0 + 2, E1 - 2)
        r = rng.uniform(1.8, 3.2)
        if not in_margin(n, e, r) or not cv.free(n, e, r):
            continue
        patch(n, e, r, r * rng.uniform(0.85, 1.0), rng.uniform(0, 180), rng.uniform(4.0, 6.5), tree=True)
        trees += 1
    # a bush patch on the lawn in the area's north-east corner
    patch(*cv.area(40.0, 29.5), 1.4, 2.0, rng.uniform(0, 180), 1.2)


# ---------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------

_KNOWN_KEYS = ("format", "texture", "height", "m_per_px", "height_scale_m", "north0_m", "east0_m")


def _read_image(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise WorldError(f"world {what} {path} not found")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise WorldError(f"world {what} {path}: not a readable image (corrupt or unknown format)")
    return img


def _grey8(img: np.ndarray, path: Path) -> np.ndarray:
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
        else:
            raise WorldError(f"world texture {path}: {img.shape[2]} channels (expected grey or colour)")
    if img.dtype == np.uint16:
        img = np.rint(img.astype(np.float32) / 257.0).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise WorldError(f"world texture {path}: pixel type {img.dtype} (expected 8- or 16-bit)")
    return img


def _read_height(path: Path, height_scale_m: float) -> np.ndarray:
    if not path.is_file():
        raise WorldError(f"world height map {path} not found")
    if path.suffix.lower() == ".npy":
        try:
            h = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise WorldError(f"world height map {path}: not a readable .npy file ({exc})") from None
        if not (np.issubdtype(h.dtype, np.floating) or np.issubdtype(h.dtype, np.integer)):
            raise WorldError(f"world height map {path}: values of type {h.dtype} (expected numbers)")
        if h.ndim != 2:
            raise WorldError(f"world height map {path}: array of shape {h.shape} (expected rows x columns)")
        return h.astype(np.float32)
    img = _read_image(path, "height map")
    if img.ndim == 3:
        raise WorldError(f"world height map {path}: {img.shape[2]} channels (expected a single-channel "
                         f"8- or 16-bit grey image)")
    if img.dtype not in (np.uint8, np.uint16):
        raise WorldError(f"world height map {path}: pixel type {img.dtype} (expected 8- or 16-bit)")
    return img.astype(np.float32) * np.float32(height_scale_m)


def load_world(image: str | Path, height: str | Path, m_per_px: float, *, height_scale_m: float = 1.0,
               north0_m: float = 0.0, east0_m: float = 0.0) -> World:
    """A World from an orthophoto and a height map drawn north up (first row = north edge).

    image: 8- or 16-bit PNG (any format OpenCV reads), grey or colour (converted to grey).
    height: .npy of metres, or an 8/16-bit single-channel image whose values times
    height_scale_m are metres. m_per_px: ground size of one pixel. north0_m, east0_m: NED
    position of the centre of the bottom-left (south-west) pixel."""
    image, height = Path(image), Path(height)
    for name, val in (("m_per_px", m_per_px), ("height_scale_m", height_scale_m)):
        if not isinstance(val, (int, float)) or isinstance(val, bool) or not (math.isfinite(val) and val > 0):
            raise WorldError(f"world {name} = {val!r} must be a positive number")
    for name, val in (("north0_m", north0_m), ("east0_m", east0_m)):
        if not isinstance(val, (int, float)) or isinstance(val, bool) or not math.isfinite(val):
            raise WorldError(f"world {name} = {val!r} must be a finite number")
    tex = _grey8(_read_image(image, "texture"), image)
    h = _read_height(height, height_scale_m)
    if h.shape != tex.shape:
        raise WorldError(f"height map {h.shape[1]}x{h.shape[0]} px ({height}) and texture "
                         f"{tex.shape[1]}x{tex.shape[0]} px ({image}) differ in size")
    bad = int(np.count_nonzero(~np.isfinite(h)))
    if bad:
        raise WorldError(f"world height map {height}: {bad} NaN or infinite values")
    return World(height_m=np.ascontiguousarray(h[::-1]), texture=np.ascontiguousarray(tex[::-1]),
                 m_per_px=float(m_per_px), north0_m=float(north0_m), east0_m=float(east0_m))


def save_world(world: World, folder: str | Path) -> tuple[Path, Path]:
    """Write texture.png and height.npy (north up) and world.toml; returns the two data paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    img, hgt = folder / "texture.png", folder / "height.npy"
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(world.texture[::-1]))
    if not ok:
        raise WorldError(f"world texture {img}: could not encode PNG")
    buf.tofile(str(img))
    np.save(hgt, np.ascontiguousarray(world.height_m[::-1]).astype(np.float32))
    rows, cols = world.shape
    (folder / "world.toml").write_text(
        "# sfly-hil world: orthophoto (8-bit grey PNG) and height map (float32 metres, .npy),\n"
        f"# both north up (first row = north edge), {cols} x {rows} px.\n"
        "format = 1\n"
        f'texture = "{img.name}"\n'
        f'height = "{hgt.name}"\n'
        f"m_per_px = {float(world.m_per_px)!r}\n"
        f"north0_m = {float(world.north0_m)!r}   # NED of the south-west (bottom-left) pixel's centre\n"
        f"east0_m = {float(world.east0_m)!r}\n")
    return img, hgt


def load_world_folder(folder: str | Path) -> World:
    """Read a folder written by save_world (or by hand: world.toml + the two files)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise WorldError(f"world folder {folder} not found")
    toml = folder / "world.toml"
    if not toml.is_file():
        raise WorldError(f"world folder {folder} has no world.toml")
    try:
        cfg = tomllib.loads(toml.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise WorldError(f"world file {toml}: {exc}") from None
    unknown = sorted(set(cfg) - set(_KNOWN_KEYS))
    if unknown:
        raise WorldError(f"world file {toml}: unknown key '{unknown[0]}' (known: {', '.join(_KNOWN_KEYS)})")
    if "m_per_px" not in cfg:
        raise WorldError(f"world file {toml}: m_per_px missing")
    if cfg.get("format", 1) != 1:
        raise WorldError(f"world file {toml}: format = {cfg['format']!r} (this version reads format 1)")
    for key in ("texture", "height"):
        if key in cfg and not isinstance(cfg[key], str):
            raise WorldError(f"world file {toml}: {key} = {cfg[key]!r} must be a file name (string)")
    return load_world(folder / cfg.get("texture", "texture.png"), folder / cfg.get("height", "height.npy"),
                      cfg["m_per_px"], height_scale_m=cfg.get("height_scale_m", 1.0),
                      north0_m=cfg.get("north0_m", 0.0), east0_m=cfg.get("east0_m", 0.0))


# ---------------------------------------------------------------------------------------
# texture checks (flat-ground approximations, not a renderer)
# ---------------------------------------------------------------------------------------

def nadir_view(world: World, north_m: float, east_m: float, altitude_m: float, hfov_deg: float = 100.0,
               width_px: int = 752, height_px: int = 480) -> np.ndarray:
    """The orthophoto as a nadir pinhole camera at `altitude_m` above flat ground would
    sample it (image up = north): a crop of the texture resized to the camera's ground
    sampling distance (area averaging when shrinking, bicubic when enlarging)."""
    gsd = 2.0 * altitude_m * math.tan(math.radians(hfov_deg) / 2) / width_px      # m per image px
    half_n, half_e = gsd * height_px / 2, gsd * width_px / 2
    r0 = int(round((north_m - half_n - world.north0_m) / world.m_per_px))
    r1 = int(round((north_m + half_n - world.north0_m) / world.m_per_px))
    c0 = int(round((east_m - half_e - world.east0_m) / world.m_per_px))
    c1 = int(round((east_m + half_e - world.east0_m) / world.m_per_px))
    rows, cols = world.shape
    if r0 < 0 or c0 < 0 or r1 > rows or c1 > cols:
        raise WorldError(f"nadir view at ({north_m}, {east_m}) from {altitude_m} m leaves the world")
    crop = world.texture[r0:r1, c0:c1][::-1]
    interp = cv2.INTER_AREA if gsd > world.m_per_px else cv2.INTER_CUBIC
    return cv2.resize(np.ascontiguousarray(crop), (width_px, height_px), interpolation=interp)


def corner_count(image: np.ndarray, max_corners: int = 1000, quality: float = 0.01, min_distance: int = 10) -> int:
    """Corners OpenCV's Shi-Tomasi detector (goodFeaturesToTrack, as a KLT front end uses)
    finds in an 8-bit grey image."""
    pts = cv2.goodFeaturesToTrack(image, maxCorners=max_corners, qualityLevel=quality,
                                  minDistance=min_distance, blockSize=7)
    return 0 if pts is None else len(pts)


# hazards for vision tests, in the margin south and west of the area (NED, metres):
# a plain grey tarpaulin (no texture at all) and a white sheet in the sun (saturates the camera)
TARP_NED = ((-12.8, -3.2), (-1.0, 11.0))          # (north range, east range)
GLARE_NED = ((2.0, 14.0), (-12.8, -3.2))
TARP_DN, GLARE_DN = 128, 255


def add_hazards(world: World) -> World:
    """The world with the tarpaulin and the glare sheet laid on its ground: each patch flattened
    to the ground under it (the 5th percentile of its heights, so no bush pokes through) and
    painted one value."""
    tex = world.texture.copy()
    h = world.height_m.copy()
    for (n_lo, n_hi), (e_lo, e_hi) in (TARP_NED, GLARE_NED):
        r0, r1 = (int(round((x - world.north0_m) / world.m_per_px)) for x in (n_lo, n_hi))
        c0, c1 = (int(round((x - world.east0_m) / world.m_per_px)) for x in (e_lo, e_hi))
        if min(r0, c0) < 0 or r1 >= tex.shape[0] or c1 >= tex.shape[1]:
            raise WorldError("add_hazards: the world's margin is too small for the hazard patches (needs >= 10 m)")
    (tn, te), (gn, ge) = TARP_NED, GLARE_NED
    for ((n_lo, n_hi), (e_lo, e_hi)), value in (((tn, te), TARP_DN), ((gn, ge), GLARE_DN)):
        r0, r1 = (int(round((x - world.north0_m) / world.m_per_px)) for x in (n_lo, n_hi))
        c0, c1 = (int(round((x - world.east0_m) / world.m_per_px)) for x in (e_lo, e_hi))
        tex[r0:r1 + 1, c0:c1 + 1] = value
        h[r0:r1 + 1, c0:c1 + 1] = np.percentile(h[r0:r1 + 1, c0:c1 + 1], 5)
    return World(height_m=h, texture=tex, m_per_px=world.m_per_px, north0_m=world.north0_m,
                 east0_m=world.east0_m)


WORLD_NAMES = ("firefighter", "firefighter-hazards")


def scenario_world(name: str, seed: int, margin_m: float = 10.0) -> World | None:
    """The world a scenario names: "" none (flat ground), "firefighter" the generated area,
    "firefighter-hazards" the same with a textureless tarpaulin and a saturating sheet, else a world folder."""
    if name == "":
        return None
    if name == "firefighter":
        return firefighter_area(seed, margin_m=margin_m)
    if name == "firefighter-hazards":
        return add_hazards(firefighter_area(seed, margin_m=margin_m))
    return load_world_folder(name)
