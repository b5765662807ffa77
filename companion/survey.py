"""A survey flight flown in offboard mode: what `sfly record` uses to make data sets.

A seeded trajectory over the world that mixes translation, rotation and altitude change:
legs between waypoints at several heights, with the heading turning along the way and
pure-rotation pauses; sampled at 20 Hz and sent to the FCU as SET_POSITION_TARGET_LOCAL_NED
(position + velocity feed-forward + yaw), the way an onboard computer drives PX4. The node
switches the FCU to offboard once the vehicle holds after take-off, and hands back to the
scripted pilot (which lands) when the path ends. Time is the vehicle's time_boot_ms.

Given the map of the area (a 2.5-D height grid: the world's DEM here, the ground station's
height map on real hardware), the survey keeps clear of its structures: every leg flies at
least `clearance_m` above the highest surface within `corridor_m` of its ground track.
A waypoint is raised to the height both its legs need; where the take-off point's own legs
need more than the hold height, the path climbs there first (and comes down there last).

Team survey (`team_paths`, what `sfly record --vehicles N` flies): N vehicles take off from
their pads (3 m apart along east; the world frame is vehicle 1's local NED) and between them
image the whole area for the ground station's mapper (issue 16):

- the area is cut into N bands across north, band k for vehicle k (the nearest the pads for
  vehicle 1); each band is flown as lanes along east at the vehicle's lane height (4.5-6.5 m
  by default), spaced from cam0's footprint there: cam0 is nadir with image x = body right,
  so flying a lane with the heading along it (forward on one lane, backward on the next) its
  pinhole field of view covers 2 h tan(39.3 deg) = 1.60 h across the lane and 2 h tan(27.0 deg)
  = 1.01 h along it (h above the ground; the lens's barrel distortion adds a margin), and lanes
  are planned `overlap` (30 %) closer than that;
- each path is two loops through its take-off point: pad -> first half of the band's lanes ->
  back over the pad (mid-way) -> a transect north across the whole area (through every other
  band) -> the second half of the lanes -> back over the pad, down to the take-off hold. So
  every path revisits its start twice, and every pair of paths crosses: each vehicle's
  transect crosses the other bands' lanes (and the transits to bands further north cross
  the nearer ones);
- heights: transits and transects fly at a layer of their own per vehicle (8.5, 9.75, 11 m by
  default, +-0.25 m), above every band's lanes, so where paths cross the vehicles are apart
  in height (unless the clearance rule lifts a leg over a structure); each band is entered
  and left by a vertical leg at its first and last lane;
- the seed draws the band edges, the lane heights, which end a lane set starts from, the
  heading on the lanes (east or west, jittered), the transects' east positions and heights;
- every leg is made clear of the structures by `clear_of` (planned in the world frame, each
  path then given in its vehicle's local NED);
- a path shorter than `min_flight_s` is flown slower (the speed scaled down, never up).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from pymavlink.dialects.v20 import development as mavlink

from common.mavlink_io import MavEndpoint

RATE_HZ = 20.0
POS_VEL_YAW = 0x1C0 | 0x800           # acceleration and yaw rate ignored: position, velocity, yaw used


@dataclass(frozen=True)
class SurveyPath:
    """Piecewise-linear in position with a smooth speed profile; yaw linear per leg."""
    waypoints: np.ndarray          # (n, 4): north, east, down, yaw
    speed_mps: float = 1.5
    yaw_rate_dps: float = 30.0     # heading turns at most this fast
    leg_min_s: tuple[float, ...] | None = None   # per leg: at least this long (a hold: a leg that stays put)

    def duration_s(self) -> float:
        return float(sum(self._leg_times()))

    def _leg_times(self) -> list[float]:
        w = self.waypoints
        out = []
        for k, (a, b) in enumerate(zip(w[:-1], w[1:])):
            d = float(np.linalg.norm(b[:3] - a[:3]))
            turn = abs(math.remainder(b[3] - a[3], 2 * math.pi))
            least = self.leg_min_s[k] if self.leg_min_s and self.leg_min_s[k] > 0 else 1.0
            out.append(max(d / self.speed_mps, turn / math.radians(self.yaw_rate_dps), least))
        return out

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(position NED, velocity NED, yaw) at time t_s along the path."""
        w = self.waypoints
        for (a, b), T in zip(zip(w[:-1], w[1:]), self._leg_times()):
            if t_s <= T:
                s = t_s / T
                smooth = 3 * s * s - 2 * s ** 3                 # smoothstep: zero speed at the ends
                dsmooth = (6 * s - 6 * s * s) / T
                p = a[:3] + (b[:3] - a[:3]) * smooth
                v = (b[:3] - a[:3]) * dsmooth
                dyaw = math.remainder(b[3] - a[3], 2 * math.pi)
                return p, v, a[3] + dyaw * smooth
            t_s -= T
        return w[-1, :3].copy(), np.zeros(3), float(w[-1, 3])


class ObstacleHeights:
    """The highest surface near a ground track, from a 2.5-D height grid (anything with the World's
    height_m, m_per_px, north0_m, east0_m): block maxima on a cell_m grid, dilated by the corridor
    radius plus a block, so the answer never lies below the surface (heights between grid points are
    bilinear, at most their corners). `origin_ne_m`: the vehicle's local origin in the grid's frame."""

    def __init__(self, grid, corridor_m: float = 1.5, origin_ne_m=(0.0, 0.0), cell_m: float = 0.25):
        m = float(grid.m_per_px)
        f = max(1, math.ceil(cell_m / m))
        h = np.asarray(grid.height_m, dtype=np.float32)
        h = np.pad(h, ((0, -h.shape[0] % f), (0, -h.shape[1] % f)), mode="edge")
        blocks = h.reshape(h.shape[0] // f, f, h.shape[1] // f, f).max(axis=(1, 3))
        self.block_m = f * m
        half = math.ceil(corridor_m / self.block_m) + 1
        self.top_m = cv2.dilate(blocks, np.ones((2 * half + 1, 2 * half + 1), np.uint8), borderType=cv2.BORDER_REPLICATE)
        self.n0 = float(grid.north0_m) - float(origin_ne_m[0])
        self.e0 = float(grid.east0_m) - float(origin_ne_m[1])

    def along(self, a_ne_m, b_ne_m) -> float:
        """The highest surface within the corridor of the straight track a -> b (local NED metres)."""
        a = np.asarray(a_ne_m, dtype=float)[:2]
        b = np.asarray(b_ne_m, dtype=float)[:2]
        n = max(2, math.ceil(float(np.linalg.norm(b - a)) / self.block_m) + 1)   # samples a block apart
        pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        r = np.clip(np.floor((pts[:, 0] - self.n0) / self.block_m).astype(int), 0, self.top_m.shape[0] - 1)
        c = np.clip(np.floor((pts[:, 1] - self.e0) / self.block_m).astype(int), 0, self.top_m.shape[1] - 1)
        return float(self.top_m[r, c].max())


def clear_of(waypoints: np.ndarray, heights: ObstacleHeights, clearance_m: float) -> np.ndarray:
    """The waypoints raised so that every leg is clearance_m above the surface along it; the first
    and last points (the take-off hold) keep their height, with a vertical leg added where needed."""
    w = np.array(waypoints, dtype=float)
    need = [heights.along(a, b) + clearance_m for a, b in zip(w[:-1], w[1:])]
    for k in range(1, len(w) - 1):
        w[k, 2] = -max(-w[k, 2], need[k - 1], need[k])
    rows = list(w)
    if need[0] > -w[0, 2]:
        rows.insert(1, np.array([w[0, 0], w[0, 1], -need[0], w[0, 3]]))
    if need[-1] > -w[-1, 2]:
        rows.insert(len(rows) - 1, np.array([w[-1, 0], w[-1, 1], -need[-1], w[-2, 3]]))
    return np.array(rows)


def survey_path(seed: int, area_n=(0.0, 36.0), area_e=(0.0, 26.0), alt_range_m=(2.0, 12.0),
                heights: ObstacleHeights | None = None, clearance_m: float = 2.0) -> SurveyPath:
    """A seeded survey over the training area: a lawn-mower of legs at changing heights, heading turns
    and two turns on the spot; starts and ends above the take-off point. With `heights` (the area's
    map), no leg comes within clearance_m of a structure."""
    rng = np.random.default_rng(seed)
    pts = [(0.0, 0.0, -3.0, 0.0)]
    lanes = np.linspace(area_e[0] + 3, area_e[1] - 3, 4)
    yaw = 0.0
    for k, e in enumerate(lanes):
        north = area_n[1] - 4 if k % 2 == 0 else area_n[0] + 4
        alt = float(rng.uniform(*alt_range_m))
        yaw = float(math.remainder(yaw + rng.uniform(-2.0, 2.0), 2 * math.pi))
        pts.append((pts[-1][0], e + rng.uniform(-1, 1), -alt, yaw))
        pts.append((north + rng.uniform(-2, 2), e + rng.uniform(-1, 1), -float(rng.uniform(*alt_range_m)), yaw))
        if k in (1, 2):                                          # rotate on the spot
            yaw = float(math.remainder(yaw + math.pi * rng.choice((-1, 1)) * rng.uniform(0.5, 1.0), 2 * math.pi))
            pts.append((*pts[-1][:3], yaw))
    pts.append((0.0, 0.0, -3.0, 0.0))
    w = np.array(pts, dtype=float)
    return SurveyPath(w if heights is None else clear_of(w, heights, clearance_m))


# ------------------------------------------------------------------------------- team survey

PADS_NE_M = ((0.0, 0.0), (0.0, 3.0), (0.0, 6.0))   # bridge.worldgen.TAKEOFF_NED: vehicles 1..3 (a test checks)
TEAM_AREA_N = (-3.0, 39.0)                          # the firefighter area in NED (bridge/worldgen.py)
TEAM_AREA_E = (-3.0, 29.0)
HOLD_DOWN_M = -3.0                                  # the scripted take-off's hold: every path starts and ends there


def footprint_tan(camera=None) -> tuple[float, float]:
    """(across, along): the tangents of a nadir camera's half field of view to its nearer image edge
    in x (body right) and y (body back), pinhole (the distortion only widens it). Default cam0."""
    if camera is None:
        from airframes.firefly import CAM0 as camera
    tx = min(camera.cx, camera.width_px - 1 - camera.cx) / camera.fx
    ty = min(camera.cy, camera.height_px - 1 - camera.cy) / camera.fy
    return float(tx), float(ty)


@dataclass(frozen=True)
class TeamSurvey:
    """What the team survey covers and how (module docstring). Heights above the datum, metres."""
    area_n: tuple[float, float] = TEAM_AREA_N
    area_e: tuple[float, float] = TEAM_AREA_E
    pads_ne_m: tuple[tuple[float, float], ...] = PADS_NE_M
    lane_alt_m: tuple[float, float] = (4.5, 6.5)      # each vehicle's lanes (before clearance lifts)
    transit_alt_m: tuple[float, float] = (8.5, 11.0)  # the vehicles' transit layers, lowest to highest
    overlap: float = 0.3                              # lanes this much closer than the footprint's width
    clearance_m: float = 2.0                          # above the structures (clear_of)
    speed_mps: float = 1.5
    min_flight_s: float = 180.0                       # a shorter path is flown slower


# a short team survey over the apron around the pads (12 m x 12 m, ~30 s of path per vehicle):
# every path still loops through its start twice and crosses the others (for tests, quick looks)
TEAM_SHORT = TeamSurvey(area_n=(-3.0, 9.0), area_e=(-3.0, 9.0), lane_alt_m=(4.0, 4.4), transit_alt_m=(5.0, 6.0),
                        speed_mps=2.5, min_flight_s=0.0)


def team_paths(seed: int, n_vehicles: int = 3, heights: ObstacleHeights | None = None,
               survey: TeamSurvey = TeamSurvey(), camera=None) -> list[SurveyPath]:
    """The team survey of the module docstring: one SurveyPath per vehicle, each in its own local
    NED (starting and ending at (0, 0, -3) above its pad). `heights`: the area's map in the world
    frame (vehicle 1's local NED, i.e. ObstacleHeights(world) with origin (0, 0))."""
    cfg = survey
    if not 1 <= n_vehicles <= len(cfg.pads_ne_m):
        raise ValueError(f"team survey: {n_vehicles} vehicles, but {len(cfg.pads_ne_m)} pads")
    rng = np.random.default_rng([seed, 16])           # not survey_path's stream
    tx, ty = footprint_tan(camera)
    n0, n1 = map(float, cfg.area_n)
    e0, e1 = map(float, cfg.area_e)
    lane_alt_m, transit_alt_m, overlap, clearance_m = cfg.lane_alt_m, cfg.transit_alt_m, cfg.overlap, cfg.clearance_m
    width = (n1 - n0) / n_vehicles
    edges = [n0] + [n0 + width * (k + rng.uniform(-0.1, 0.1)) for k in range(1, n_vehicles)] + [n1]
    layer = (transit_alt_m[1] - transit_alt_m[0]) / max(n_vehicles - 1, 1)
    out = []
    for k in range(n_vehicles):
        pad = np.array(cfg.pads_ne_m[k], dtype=float)
        h_lane = float(rng.uniform(*lane_alt_m))
        h_t = float(transit_alt_m[0] + layer * k + rng.uniform(-0.25, 0.25))
        b0, b1 = edges[k], edges[k + 1]
        margin = 0.5 * ty * h_lane                      # the footprint still reaches past the area's edge
        ends = (e0 + margin, e1 - margin)
        # lanes spaced for the lowest of them as the clearance rule will lift them (a lane over a
        # roof flies higher and sees more): a few rounds, from the planned height
        h_low, m = max(h_lane - 0.3, lane_alt_m[0]), 0
        for _ in range(4):
            m_new = max(1, math.ceil((b1 - b0) / (2 * tx * h_low * (1 - overlap))))
            if m_new == m:
                break
            m = m_new
            lanes_n = b0 + (np.arange(m) + 0.5) * (b1 - b0) / m
            if heights is not None:
                h_low = max(h_lane - 0.3, lane_alt_m[0],
                            min(heights.along((n, ends[0]), (n, ends[1])) + clearance_m for n in lanes_n))
        lanes_n = b0 + (np.arange(m) + 0.5) * (b1 - b0) / m
        face = math.pi / 2 + (math.pi if rng.random() < 0.5 else 0.0)     # heading east or west on the lanes
        half = (m + 1) // 2
        first, second = list(lanes_n[:half]), list(lanes_n[half:])[::-1]  # from the pad north; then from the north back
        e_transect = e0 + (k + rng.uniform(0.3, 0.7)) * (e1 - e0) / n_vehicles

        def lane_points(norths, west_first):
            pts = []
            for i, n in enumerate(norths):
                a, b = (ends if (i % 2 == 0) == west_first else ends[::-1])
                yaw = float(math.remainder(face + rng.uniform(-0.17, 0.17), 2 * math.pi))
                h = -float(np.clip(h_lane + rng.uniform(-0.3, 0.3), *lane_alt_m))
                pts += [(n, a, h, yaw), (n, b, h, yaw)]
            # enter and leave the band vertically, from and to the transit layer
            return [(*pts[0][:2], -h_t, pts[0][3])] + pts + [(*pts[-1][:2], -h_t, pts[-1][3])]

        def turned(yaw):
            """A transit's heading: the last one turned by up to 35 deg (a multirotor need not face
            where it flies; big turns would only cost time)."""
            return float(math.remainder(yaw + rng.uniform(-0.6, 0.6), 2 * math.pi))

        pts = [(pad[0], pad[1], HOLD_DOWN_M, 0.0), (pad[0], pad[1], -h_t, 0.0)]
        pts += lane_points(first, rng.random() < 0.5)
        pts.append((pad[0], pad[1], -h_t, turned(pts[-1][3])))                         # over the start, mid-way
        far = (n1 - ty * h_t * 0.5, e_transect)
        pts.append((*far, -h_t, turned(pts[-1][3])))                                   # the transect
        if second:
            pts += lane_points(second, rng.random() < 0.5)
        pts.append((pad[0], pad[1], -h_t, turned(pts[-1][3])))                         # over the start again
        pts.append((pad[0], pad[1], HOLD_DOWN_M, pts[-1][3]))
        w = np.array(pts, dtype=float)
        if heights is not None:
            w = clear_of(w, heights, clearance_m)
        w[:, :2] -= pad                                  # into the vehicle's local NED
        out.append(_at_least(w, cfg.speed_mps, cfg.min_flight_s))
    return out


def _at_least(w: np.ndarray, speed_mps: float, min_flight_s: float) -> SurveyPath:
    """The path at speed_mps, or slower so that it lasts min_flight_s (bisection on the speed)."""
    path = SurveyPath(w, speed_mps)
    if path.duration_s() >= min_flight_s:
        return path
    lo, hi = 0.2, speed_mps
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if SurveyPath(w, mid).duration_s() >= min_flight_s else (lo, mid)
    return SurveyPath(w, math.floor(lo * 1e4) / 1e4)          # (rounded down: never shorter)


def in_world(path: SurveyPath, pad_ne_m) -> np.ndarray:
    """The path's waypoints (n, 4) in the world frame, from its vehicle's local NED."""
    w = np.array(path.waypoints, dtype=float)
    w[:, :2] += np.asarray(pad_ne_m, dtype=float)[:2]
    return w


def track_crossings(a: np.ndarray, b: np.ndarray) -> list[tuple[float, float]]:
    """Where two ground tracks (waypoints (n, >= 2), north/east, one frame) cross: the points
    where a leg of one properly intersects a leg of the other (touching ends not counted)."""
    out = []
    for p, q in zip(a[:-1, :2], a[1:, :2]):
        for r, s in zip(b[:-1, :2], b[1:, :2]):
            d1, d2 = q - p, s - r
            den = d1[0] * d2[1] - d1[1] * d2[0]
            if abs(den) < 1e-12:
                continue                                  # parallel (or a vertical leg: no track)
            t = ((r[0] - p[0]) * d2[1] - (r[1] - p[1]) * d2[0]) / den
            u = ((r[0] - p[0]) * d1[1] - (r[1] - p[1]) * d1[0]) / den
            if 1e-9 < t < 1 - 1e-9 and 1e-9 < u < 1 - 1e-9:
                out.append(tuple(map(float, p + t * d1)))
    return out


def footprint_coverage(paths_world: list[SurveyPath], area_n, area_e, *, camera=None, cell_m: float = 0.25,
                       dt_s: float = 0.25, surface=None) -> np.ndarray:
    """Which cells of the area some camera footprint covers: a bool grid (rows north from area_n[0],
    columns east from area_e[0], cell centres), for paths given in the world frame. The footprint is
    the nadir camera's pinhole field of view (footprint_tan) rotated by the heading, level (no roll or
    pitch), projected onto the ground at height `surface(north, east)` (default 0: the datum);
    occlusion is not modelled."""
    tx, ty = footprint_tan(camera)
    ns = area_n[0] + cell_m * (np.arange(math.ceil((area_n[1] - area_n[0]) / cell_m)) + 0.5)
    es = area_e[0] + cell_m * (np.arange(math.ceil((area_e[1] - area_e[0]) / cell_m)) + 0.5)
    N, E = np.meshgrid(ns, es, indexing="ij")
    ground = np.zeros_like(N) if surface is None else np.asarray(surface(N, E), dtype=float)
    seen = np.zeros(N.shape, bool)
    for path in paths_world:
        for t in np.arange(0.0, path.duration_s() + dt_s, dt_s):
            p, _, yaw = path.sample(t)
            h = -p[2] - ground                          # height above each cell's surface
            dn, de = N - p[0], E - p[1]
            fwd = dn * math.cos(yaw) + de * math.sin(yaw)     # body x
            right = -dn * math.sin(yaw) + de * math.cos(yaw)  # body y = image x
            seen |= (h > 0) & (np.abs(right) <= tx * h) & (np.abs(fwd) <= ty * h)
    return seen


class SurveyNode:
    def __init__(self, endpoint: MavEndpoint, target_sysid: int, path: SurveyPath, start_after_s: float):
        self.ep, self.target, self.path = endpoint, target_sysid, path
        self.start_after_s = start_after_s
        self.t_s = 0.0
        self._t0: float | None = None
        self._next_send = 0.0
        self.done = False
        self.mode_result: int | None = None

    def spin(self) -> None:
        for msg in self.ep.receive():
            if msg.get_srcSystem() != self.target:
                continue
            if hasattr(msg, "time_boot_ms"):
                self.t_s = max(self.t_s, msg.time_boot_ms * 1e-3)
            if msg.get_type() == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                self.mode_result = msg.result
        if self.done or self.t_s < self.start_after_s or self.t_s < self._next_send:
            return
        self._next_send = self.t_s + 1.0 / RATE_HZ
        if self._t0 is None:
            self._t0 = self.t_s + 0.5                        # stream half a second before switching
        tau = max(0.0, self.t_s - self._t0)
        p, v, yaw = self.path.sample(tau)
        m = self.ep.mav
        self.ep.send(m.set_position_target_local_ned_encode(
            int(self.t_s * 1000), self.target, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_VEL_YAW,
            *map(float, p), *map(float, v), 0.0, 0.0, 0.0, yaw, 0.0))
        if self.t_s >= self._t0 and self.mode_result is None and tau < 1.0:
            self.ep.send(m.command_long_encode(self.target, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                               mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0))
        if tau > self.path.duration_s() + 1.0:
            self.ep.send(m.command_long_encode(self.target, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                               mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3, 0, 0, 0, 0))
            self.done = True
