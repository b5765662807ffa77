"""Paths for the team to its surveillance poses: clear of the terrain and of each other.

The vehicles go one at a time (`plan_team`), in an order found by trying them: while one
flies, the others hold where they are (at their start, or at their pose once there), so every
path is planned among fixed obstacles. A vehicle climbs (or descends) at its start to a
cruise height, flies there around everything that the height does not clear, then goes up or
down to its pose:

- the cruise height is the higher of its start's and its pose's, raised, if needed, to what
  the straight line between them needs (never above the maximum height);
- horizontally it is A* (8-connected) on the terrain's grid, a cell free when the surface
  within `footprint_m` plus `min_clearance_m` is below the cruise height and no holding
  vehicle is within `min_separation_m` + `margin_m` of it (the margin shrunk, never below the
  separation, where the start or the pose is closer to another than that: vehicles on pads 3 m
  apart); the path is then shortened by
  line of sight (a leg kept only if every point along it is free);
- the vertical legs at both ends are checked against the holding vehicles too.

The result per vehicle is a list of waypoints (north, east, down) in the terrain's frame,
start excluded, pose last. `PathError` says in one line why a team cannot be planned.

Flown one after the other, the team waits on its slowest legs. `stagger` overlaps the flights
where they keep apart: each vehicle (in the plan's order) leaves at the earliest step after the
one before it at which its flight, as timed, keeps every pair at least as far apart as the
one-at-a-time schedule keeps them (or `keep_m`, whichever is less) at every sampled instant;
the one-at-a-time departure (all before it arrived) always qualifies, so staggering never
brings two vehicles closer than the planner allowed.
"""
from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass

import numpy as np

from groundstation.coverage import CoverageError, CoverageParams, Terrain


class PathError(CoverageError):
    """No path keeps the clearance and the separation."""


@dataclass(frozen=True)
class PathConfig:
    margin_m: float = 0.5            # on top of the separation, for the tracking error
    sample_m: float = 0.25           # along a leg, when it is checked


@dataclass
class TeamPlan:
    order: list[int]                 # the order the vehicles go in (0-based)
    paths: list[np.ndarray]          # per vehicle (in vehicle order): (k, 3) waypoints, the pose last

    def as_dict(self) -> dict:
        return {"order": [i + 1 for i in self.order],
                "paths": [[[round(float(v), 3) for v in p] for p in path] for path in self.paths]}


class _Grid:
    def __init__(self, terrain: Terrain, params: CoverageParams):
        self.t, self.p = terrain, params
        rows, cols = terrain.shape
        # the floor (m up) of every cell: the surface within the footprint plus the clearance
        self.floor = np.array([[terrain.surface_up_at(terrain.north0_m + i * terrain.cell_m,
                                                      terrain.east0_m + j * terrain.cell_m, params.footprint_m)
                                for j in range(cols)] for i in range(rows)]) + params.min_clearance_m

    def cell(self, n: float, e: float) -> tuple[int, int]:
        t = self.t
        i = int(round((n - t.north0_m) / t.cell_m))
        j = int(round((e - t.east0_m) / t.cell_m))
        return min(max(i, 0), t.shape[0] - 1), min(max(j, 0), t.shape[1] - 1)

    def centre(self, i: int, j: int) -> tuple[float, float]:
        return self.t.north0_m + i * self.t.cell_m, self.t.east0_m + j * self.t.cell_m


def plan_team(terrain: Terrain, starts, goals, params: CoverageParams = CoverageParams(),
              cfg: PathConfig = PathConfig()) -> TeamPlan:
    """Paths for every vehicle from `starts` to `goals` ((M, 3) each, north east down), one
    vehicle at a time; the first order (of all M!) that plans."""
    S = np.asarray(starts, float).reshape(-1, 3)
    G = np.asarray(goals, float).reshape(-1, 3)
    if S.shape != G.shape:
        raise PathError(f"paths: {len(S)} starts and {len(G)} poses")
    grid = _Grid(terrain, params)
    last = None
    orders = itertools.permutations(range(len(S))) if len(S) <= 6 else [tuple(range(len(S)))]
    for order in orders:
        try:
            return TeamPlan(list(order), _plan_order(grid, S, G, list(order), cfg))
        except PathError as exc:
            last = exc
    raise PathError(f"paths: no order of the vehicles plans: {last}")


def _plan_order(grid: _Grid, S: np.ndarray, G: np.ndarray, order: list[int], cfg: PathConfig) -> list[np.ndarray]:
    where = S.copy()
    paths: list[np.ndarray | None] = [None] * len(S)
    for k in order:
        others = np.delete(where, k, axis=0)
        paths[k] = _plan_one(grid, S[k], G[k], others, cfg, k)
        where[k] = G[k]
    return paths


def _plan_one(grid: _Grid, s: np.ndarray, g: np.ndarray, others: np.ndarray, cfg: PathConfig, k: int) -> np.ndarray:
    t, p = grid.t, grid.p
    up = lambda d: t.datum_down_m - d
    keep = p.min_separation_m + cfg.margin_m
    s_up, g_up = up(s[2]), up(g[2])
    top = p.max_height_m
    for v, name in ((s, "start"), (g, "pose")):
        if any(np.linalg.norm(v - o) < p.min_separation_m for o in others):
            raise PathError(f"vehicle {k + 1}'s {name} is within {p.min_separation_m:.1f} m of another vehicle")
    if len(others):
        # the margin where the ends allow it (vehicles start 3 m apart on their pads)
        ends = min(float(np.linalg.norm(v - o)) for v in (s, g) for o in others)
        keep = max(p.min_separation_m, min(keep, ends))

    def free_at(n, e, z_up) -> bool:
        i, j = grid.cell(n, e)
        if grid.floor[i, j] > z_up + 1e-9:
            return False
        q = np.array([n, e, t.datum_down_m - z_up])
        return all(np.linalg.norm(q - o) >= keep for o in others)

    def leg_free(a, b) -> bool:
        """Every sample of the straight leg a -> b ((n, e, up) each) free."""
        d = float(np.linalg.norm(np.subtract(b, a)))
        n = max(2, int(math.ceil(d / cfg.sample_m)) + 1)
        for f in np.linspace(0.0, 1.0, n):
            x = (1 - f) * np.asarray(a) + f * np.asarray(b)
            if not free_at(x[0], x[1], x[2]):
                return False
        return True

    a = (s[0], s[1], s_up)
    b = (g[0], g[1], g_up)
    if leg_free(a, b):
        return np.array([g])                          # straight there
    cruise_lo = max(s_up, g_up)
    for z in sorted({cruise_lo, *np.arange(math.ceil(cruise_lo), top + 1e-9, 1.0), top}):
        if z > top + 1e-9:
            continue
        # the vertical legs at both ends
        if not (leg_free(a, (s[0], s[1], z)) and leg_free((g[0], g[1], z), b)):
            continue
        route = _astar(grid, (s[0], s[1]), (g[0], g[1]), z, free_at)
        if route is None:
            continue
        pts = [(s[0], s[1], z)] + [(n, e, z) for n, e in route[1:-1]] + [(g[0], g[1], z)]
        pts = _shorten(pts, leg_free)
        out = [q for q in pts if not (abs(q[0] - s[0]) < 1e-9 and abs(q[1] - s[1]) < 1e-9 and abs(q[2] - s_up) < 1e-9)]
        out.append(b)
        dedup = [q for i, q in enumerate(out) if i == 0 or np.linalg.norm(np.subtract(q, out[i - 1])) > 1e-6]
        return np.array([(n, e, t.datum_down_m - zu) for n, e, zu in dedup])
    raise PathError(f"vehicle {k + 1}: no path below {top:.1f} m keeps {p.min_clearance_m:.1f} m of clearance "
                    f"and {keep:.1f} m from the others")


def _astar(grid: _Grid, a, b, z_up: float, free_at):
    """8-connected A* on the grid's cells at height z_up from a to b (north, east); the cell
    centres of the route (a and b themselves at its ends), or None."""
    rows, cols = grid.t.shape
    sa, sb = grid.cell(*a), grid.cell(*b)
    ok = np.zeros((rows, cols), bool)
    for i in range(rows):
        for j in range(cols):
            ok[i, j] = free_at(*grid.centre(i, j), z_up)
    ok[sa] = ok[sb] = True
    h = lambda c: math.hypot(c[0] - sb[0], c[1] - sb[1])
    openq = [(h(sa), 0.0, sa)]
    came = {sa: None}
    cost = {sa: 0.0}
    while openq:
        _, g, c = heapq.heappop(openq)
        if c == sb:
            route = []
            while c is not None:
                route.append(grid.centre(*c))
                c = came[c]
            route.reverse()
            route[0], route[-1] = (a[0], a[1]), (b[0], b[1])
            return route
        if g > cost.get(c, math.inf):
            continue
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)):
            nb = (c[0] + di, c[1] + dj)
            if not (0 <= nb[0] < rows and 0 <= nb[1] < cols) or not ok[nb]:
                continue
            if di and dj and not (ok[c[0] + di, c[1]] and ok[c[0], c[1] + dj]):
                continue                              # no corner cutting
            ng = g + math.hypot(di, dj)
            if ng < cost.get(nb, math.inf):
                cost[nb] = ng
                came[nb] = c
                heapq.heappush(openq, (ng + h(nb), ng, nb))
    return None


def _shorten(pts: list, leg_free) -> list:
    """Line-of-sight shortcut: from each kept point, the farthest later point a free leg reaches."""
    out = [pts[0]]
    i = 0
    while i < len(pts) - 1:
        j = len(pts) - 1
        while j > i + 1 and not leg_free(pts[i], pts[j]):
            j -= 1
        out.append(pts[j])
        i = j
    return out



def stagger(trajectories, order: list[int], *, keep_m: float, margin_s: float = 0.0, step_s: float = 0.5,
            sample_s: float = 0.1) -> list[float]:
    """Departure times (s, the first at 0) per vehicle (in vehicle order) for its timed flight
    `trajectories[k]` (`duration_s`, `sample(t)`; held at its ends outside [0, duration]), the
    vehicles leaving in `order`, each no earlier than the one before it. A vehicle that goes only
    once the others have arrived leaves `margin_s` after the last arrival (the one-at-a-time
    schedule); an earlier step is taken where every pair keeps its separation (module docstring)."""
    n = len(trajectories)
    if sorted(order) != list(range(n)):
        raise PathError(f"paths: order {order} is not one of {n} vehicles")
    T = [float(tr.duration_s) for tr in trajectories]
    seq = [0.0] * n
    t = 0.0
    for k in order:
        seq[k] = t
        t += T[k] + margin_s
    horizon = np.arange(0.0, t + sample_s, sample_s)

    def track(k: int, depart: float) -> np.ndarray:
        return np.asarray(trajectories[k].sample(horizon - depart).p_ned_m, float)

    ones = [track(k, seq[k]) for k in range(n)]
    floor = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            d = float(np.min(np.linalg.norm(ones[i] - ones[j], axis=1)))
            floor[i, j] = floor[j, i] = min(keep_m, d) - 1e-6
    depart = [0.0] * n
    placed: dict[int, np.ndarray] = {}
    last, arrived = 0.0, 0.0
    for pos, k in enumerate(order):
        latest = arrived + margin_s if pos else 0.0
        cand = last
        while cand < latest - 1e-9:
            P = track(k, cand)
            if all(np.min(np.linalg.norm(P - Q, axis=1)) >= floor[k, i] for i, Q in placed.items()):
                break
            cand += step_s
        else:
            cand = latest
        depart[k] = cand
        placed[k] = track(k, cand)
        last, arrived = cand, max(arrived, cand + T[k])
    return depart
