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
