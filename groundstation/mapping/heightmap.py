"""The terrain map: per north/east column of the occupancy grid, the height of the surface
at the column's centre.

Rule (paper: "a terrain map is extracted from the 3-D occupancy map by thresholding the
occupancy value in each cell"), per column of cells, from the top down:
- a cell is occupied when its occupancy probability is above `threshold` (0.5) and it holds
  at least `min_hits` points, at least `min_hits_rel` times the median over the grid's
  columns of a column's fullest cell (the same confidence wherever the flight was dense or
  sparse) and at least `min_share` of its own column's fullest cell (the tails of a surface's
  noise and sparse outliers never make a surface);
- each occupied cell not yet used starts a surface: its peak is the fullest of it and the
  `peak_cells` cells below, and its height (sub-cell) is the mean down of the points within
  `window_cells` cells of the peak; the search goes on below that window;
- `rule="highest"`: the column reads its highest surface (what an occupancy map's DEM
  usually is; it fattens every structure by the lateral scatter of its edge's points);
- `rule="centre"` (default): the surface at the column's centre. Among the surfaces with at
  least `surface_share` of the best one's points, the highest whose points' mean north/east
  position lies within `slack` cells of the nearest one's to the cell centre. For a column
  astride a step (a roof edge) with the roof over a share a of its footprint, the roof's
  points lie (1 - a) / 2 of a cell from the centre and the ground's a / 2, so the nearer one
  is the one over the centre. If even that one is more than `cover` cells off centre (no
  surface covers the centre), the column is NaN: undecided, as an unobserved one.
Walls do not make surfaces: the stereo stage drops points on surfaces steeper than 50 deg.
A column without a surface is NaN (unobserved, or undecided at a step).

Heights are UP, in metres: h = datum_down_m - down. The datum (the map-frame down
coordinate of height 0) is the caller's (`datum_down_m=`: the mapper knows where its
vehicles took off); without one it is the ground: the most common surface level, the
`cell_m`-wide bin of surface downs holding the most columns, refined to the median of the
columns within one cell of that bin's centre. Open ground is most of a survey area, so this
is the height of the open ground, not of a roof.

Files (docs/formats.md; the issue's section 3): `heightmap.npy`, float32 (rows, cols), row i
runs north, column j east, NaN unobserved; `heightmap.json`
{"frame": "map", "north0_m", "east0_m" (the centre of cell [0, 0]), "cell_m",
"datum_down_m"}; `heightmap.png` for a person (terrain colours, a colour bar in metres,
north up, axes in map metres). `load_heightmap` checks both files and says in one line what
is wrong.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from common.files import save_figure
from groundstation.mapping import MappingError
from groundstation.mapping.occupancy import OccupancyGrid

__all__ = ["HeightMap", "HeightMapError", "extract_heightmap", "ground_datum", "save_heightmap",
           "load_heightmap", "save_heightmap_png", "NPY_NAME", "JSON_NAME", "PNG_NAME"]

NPY_NAME, JSON_NAME, PNG_NAME = "heightmap.npy", "heightmap.json", "heightmap.png"
_KEYS = ("frame", "north0_m", "east0_m", "cell_m", "datum_down_m")
FRAMES = ("map", "world")       # the mapper's map frame; a world's own local NED (`sfly dem`)


class HeightMapError(MappingError):
    """A height map that cannot be made, saved or loaded (a missing or malformed file)."""


@dataclass(frozen=True)
class HeightMap:
    """Heights up (m) on a north/east grid of the map frame; cell [i, j] is centred at
    (north0_m + i * cell_m, east0_m + j * cell_m)."""
    height_m: np.ndarray           # (rows, cols) float32, NaN unobserved
    north0_m: float
    east0_m: float
    cell_m: float
    datum_down_m: float
    frame: str = "map"

    def __post_init__(self):
        h = self.height_m
        if not isinstance(h, np.ndarray) or h.ndim != 2 or h.dtype != np.float32 or min(h.shape) < 1:
            raise HeightMapError("height map: height_m must be a non-empty 2-D float32 array")
        if not (self.cell_m > 0 and math.isfinite(self.cell_m)):
            raise HeightMapError(f"height map: cell_m = {self.cell_m} must be positive")
        for k in ("north0_m", "east0_m", "datum_down_m"):
            if not math.isfinite(getattr(self, k)):
                raise HeightMapError(f"height map: {k} = {getattr(self, k)} is not finite")
        if np.isinf(h).any():
            raise HeightMapError("height map: heights hold infinite values (NaN marks unobserved cells)")

    @property
    def shape(self) -> tuple[int, int]:
        return self.height_m.shape

    @property
    def observed(self) -> np.ndarray:
        return np.isfinite(self.height_m)

    def north_m(self) -> np.ndarray:
        return self.north0_m + self.cell_m * np.arange(self.shape[0])

    def east_m(self) -> np.ndarray:
        return self.east0_m + self.cell_m * np.arange(self.shape[1])

    def down_m(self) -> np.ndarray:
        """The surface's map-frame down coordinate per cell (NaN unobserved)."""
        return (self.datum_down_m - self.height_m.astype(np.float64))

    def cell_of(self, north_m, east_m) -> tuple[np.ndarray, np.ndarray]:
        """(i, j) of the cells holding NED points (nearest centre), unclipped."""
        i = np.rint((np.asarray(north_m, float) - self.north0_m) / self.cell_m).astype(np.int64)
        j = np.rint((np.asarray(east_m, float) - self.east0_m) / self.cell_m).astype(np.int64)
        return i, j

    def meta(self) -> dict:
        return {"frame": self.frame, "north0_m": float(self.north0_m), "east0_m": float(self.east0_m),
                "cell_m": float(self.cell_m), "datum_down_m": float(self.datum_down_m)}


@njit(cache=True)
def _surfaces(lo, hits, dsum, nsum, esum, l_thr, min_hits, min_share, peak_cells, window, cover_m,
              surface_share, slack_m, d0, cell, rule, out):
    nx, ny, nz = hits.shape
    cap = 64
    sd = np.empty(cap)
    sh = np.empty(cap)
    sr = np.empty(cap)
    for i in range(nx):
        for j in range(ny):
            out[i, j] = np.nan
            hmax = 0
            for k in range(nz):
                if hits[i, j, k] > hmax:
                    hmax = hits[i, j, k]
            need = max(float(min_hits), min_share * hmax)
            ns = 0
            k = 0
            while k < nz and ns < cap:
                if not (lo[i, j, k] > l_thr and hits[i, j, k] >= need):
                    k += 1
                    continue
                # a surface: its peak among this layer and the next peak_cells below, and the
                # points within `window` layers of the peak
                peak = k
                for q in range(k + 1, min(nz, k + peak_cells + 1)):
                    if hits[i, j, q] > hits[i, j, peak]:
                        peak = q
                H = 0.0
                S = 0.0
                N = 0.0
                E = 0.0
                for q in range(max(0, peak - window), min(nz, peak + window + 1)):
                    h = float(hits[i, j, q])
                    H += h
                    S += dsum[i, j, q] + h * (d0 + cell * q)
                    N += nsum[i, j, q]
                    E += esum[i, j, q]
                sd[ns] = S / H
                sh[ns] = H
                sr[ns] = math.sqrt(N * N + E * E) / H
                ns += 1
                k = max(k + peak_cells, peak + window) + 1
            if ns == 0:
                continue
            if rule == 0:                                   # the highest surface
                out[i, j] = sd[0]
                continue
            # the surface at the centre: among those with at least surface_share of the best
            # one's points, the one whose points lie nearest the centre (highest on a tie)
            hbest = 0.0
            for q in range(ns):
                hbest = max(hbest, sh[q])
            rmin = 1e30
            for q in range(ns):
                if sh[q] >= surface_share * hbest:
                    rmin = min(rmin, sr[q])
            for q in range(ns):                             # the highest within slack_m of the nearest
                if sh[q] >= surface_share * hbest and sr[q] <= rmin + slack_m:
                    if cover_m <= 0.0 or sr[q] <= cover_m:
                        out[i, j] = sd[q]
                    break


def column_surfaces(grid: OccupancyGrid, threshold: float = 0.5, min_hits: int = 5,
                    min_share: float = 0.2, peak_cells: int = 2, window_cells: int = 1,
                    rule: str = "centre", surface_share: float = 0.5, slack: float = 0.05,
                    cover: float | None = 0.25, min_hits_rel: float = 0.25) -> np.ndarray:
    """Per column the map-frame down coordinate of its surface (float64, NaN where there is
    none); the rule is the module docstring's."""
    if not 0.0 < threshold < 1.0:
        raise HeightMapError(f"height map: threshold {threshold} must be a probability in (0, 1)")
    if rule not in ("centre", "highest"):
        raise HeightMapError(f"height map: rule {rule!r} is not 'centre' or 'highest'")
    out = np.empty(grid.hits.shape[:2], np.float64)
    cell = grid.spec.cell_m
    if min_hits_rel > 0:
        top = grid.hits.max(axis=2)
        seen = top[top > 0]
        if seen.size:
            min_hits = max(min_hits, int(math.ceil(min_hits_rel * float(np.median(seen)))))
    _surfaces(grid.log_odds, grid.hits, grid.down_sum_m, grid.north_sum_m, grid.east_sum_m,
              math.log(threshold / (1.0 - threshold)), int(min_hits), float(min_share), int(peak_cells),
              int(window_cells), -1.0 if cover is None else float(cover) * cell, float(surface_share),
              float(slack) * cell, float(grid.spec.origin_m[2]), float(cell), 0 if rule == "highest" else 1, out)
    return out


def ground_datum(surface_down_m: np.ndarray, cell_m: float) -> float:
    """The datum rule without a given datum: the most common surface level (module docstring)."""
    d = np.asarray(surface_down_m, float)
    d = d[np.isfinite(d)]
    if d.size == 0:
        raise HeightMapError("height map: no column is observed, so there is no ground to put the datum on")
    lo = math.floor(d.min() / cell_m)
    idx = np.floor(d / cell_m).astype(np.int64) - lo
    mode = int(np.argmax(np.bincount(idx)))
    centre = (lo + mode + 0.5) * cell_m
    near = d[np.abs(d - centre) <= cell_m]
    return float(np.median(near))


def extract_heightmap(grid: OccupancyGrid, *, threshold: float = 0.5, min_hits: int = 5,
                      min_share: float = 0.2, peak_cells: int = 2, window_cells: int = 1,
                      rule: str = "centre", surface_share: float = 0.5, slack: float = 0.05,
                      cover: float | None = 0.25, min_hits_rel: float = 0.25,
                      datum_down_m: float | None = None) -> HeightMap:
    """The height map of a grid: cells are its columns (cell [0, 0] centred half a cell
    inside the grid's north/east corner), heights up from the datum (given, or the ground's)."""
    if min_hits < 1 or window_cells < 0:
        raise HeightMapError(f"height map: min_hits = {min_hits} must be >= 1 and window_cells = "
                             f"{window_cells} >= 0")
    down = column_surfaces(grid, threshold, min_hits, min_share, peak_cells, window_cells, rule,
                           surface_share, slack, cover, min_hits_rel)
    cell = grid.spec.cell_m
    datum = ground_datum(down, cell) if datum_down_m is None else float(datum_down_m)
    o = grid.spec.origin_m
    return HeightMap(height_m=(datum - down).astype(np.float32), north0_m=float(o[0] + cell / 2),
                     east0_m=float(o[1] + cell / 2), cell_m=float(cell), datum_down_m=datum)


# --------------------------------------------------------------------------- files

def save_heightmap(hm: HeightMap, folder: str | Path) -> tuple[Path, Path]:
    """Write heightmap.npy and heightmap.json into `folder` (created); returns both paths."""
    out = Path(folder)
    try:
        out.mkdir(parents=True, exist_ok=True)
        npy, js = out / NPY_NAME, out / JSON_NAME
        np.save(npy, hm.height_m.astype(np.float32), allow_pickle=False)
        js.write_text(json.dumps(hm.meta(), indent=2) + "\n")
    except OSError as e:
        raise HeightMapError(f"height map: cannot write {out}: {e.strerror or e}") from None
    return npy, js


def load_heightmap(folder: str | Path) -> HeightMap:
    """Read heightmap.npy + heightmap.json from `folder` (or the path of either file)."""
    p = Path(folder)
    if p.suffix in (".npy", ".json"):
        p = p.parent
    npy, js = p / NPY_NAME, p / JSON_NAME
    for f in (npy, js):
        if not f.is_file():
            raise HeightMapError(f"height map: {f} is missing")
    try:
        meta = json.loads(js.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise HeightMapError(f"height map: {js} is not JSON ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(meta, dict):
        raise HeightMapError(f"height map: {js} must hold a JSON object, got {type(meta).__name__}")
    missing = [k for k in _KEYS if k not in meta]
    if missing:
        raise HeightMapError(f"height map: {js} lacks {', '.join(missing)}")
    if meta["frame"] not in FRAMES:
        raise HeightMapError(f"height map: {js} frame is {meta['frame']!r}, want one of {', '.join(FRAMES)}")
    vals = {}
    for k in _KEYS[1:]:
        v = meta[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise HeightMapError(f"height map: {js} {k} = {v!r} is not a finite number")
        vals[k] = float(v)
    if vals["cell_m"] <= 0:
        raise HeightMapError(f"height map: {js} cell_m = {vals['cell_m']} must be positive")
    try:
        h = np.load(npy, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise HeightMapError(f"height map: {npy} is not a readable .npy file "
                             f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    if h.dtype != np.float32 or h.ndim != 2 or min(h.shape) < 1:
        raise HeightMapError(f"height map: {npy} holds {h.dtype} {h.shape}, want a 2-D float32 array")
    if np.isinf(h).any():
        raise HeightMapError(f"height map: {npy} holds infinite heights (NaN marks unobserved cells)")
    return HeightMap(height_m=h, frame=meta["frame"], **vals)


def save_heightmap_png(hm: HeightMap, path: str | Path, title: str | None = None) -> Path:
    """A picture of the height map for a person: north up, east right, terrain colours with a
    colour bar in metres, unobserved cells white, axes in map-frame metres."""
    import matplotlib
    from matplotlib.figure import Figure          # no pyplot: no global backend or figure state

    rows, cols = hm.shape
    half = hm.cell_m / 2
    extent = (hm.east0_m - half, hm.east0_m + (cols - 1) * hm.cell_m + half,
              hm.north0_m - half, hm.north0_m + (rows - 1) * hm.cell_m + half)
    w = 7.0
    fig = Figure(figsize=(w, max(3.0, w * rows / max(cols, 1) * 0.9)))
    ax = fig.subplots()
    cmap = matplotlib.colormaps["terrain"].with_extremes(bad="white")
    obs = hm.height_m[np.isfinite(hm.height_m)]
    vmin, vmax = (float(np.percentile(obs, 0.5)), float(np.percentile(obs, 99.5))) if obs.size else (0.0, 1.0)
    im = ax.imshow(np.ma.masked_invalid(hm.height_m), origin="lower", extent=extent, cmap=cmap,
                   vmin=vmin, vmax=max(vmax, vmin + 1e-3), interpolation="nearest")
    fig.colorbar(im, ax=ax, label="height above datum [m]", shrink=0.85)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    share = 100.0 * obs.size / hm.height_m.size
    ax.set_title(title or f"height map, {hm.cell_m * 100:.0f} cm cells, {share:.0f} % observed")
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        save_figure(fig, out, dpi=110, bbox_inches="tight")
    except OSError as e:
        raise HeightMapError(f"height map: cannot write {out}: {e.strerror or e}") from None
    return out
