"""References for the companion's position control: smooth trajectories, waypoint lists and
streams of offboard position setpoints, all sampled the same way.

A reference answers `sample(t_s)` for an array of times with the flat outputs of a
multicopter (position, velocity, acceleration, jerk in local NED; yaw and yaw rate), so a
predictive controller can ask for its whole horizon in one call and a PID for one instant.

- `PolynomialTrajectory`: piecewise polynomials in normalised segment time, x, y, z and yaw.
- `min_snap(waypoints, ...)`: the minimum-snap trajectory through waypoints (Mellinger and
  Kumar 2011; Richter, Bry and Roy 2013). The minimiser of the integral of snap squared through
  fixed points is a degree-7 spline that is C6 at the interior waypoints (the Euler-Lagrange
  equation p^(8) = 0 with natural continuity up to 2*4 - 2), so the optimum is the solution of
  one square linear system per axis; velocity, acceleration and jerk are zero at both ends.
  Segment times come from the distances and a cruise speed, then all are stretched until the
  speed and acceleration limits hold.
- `FigureEight`: a lemniscate of Gerono flown at constant speed along its arc (paper Fig. 11),
  with the speed ramped in and out smoothly (C2 speed profile, so jerk is continuous).
- `SetpointStream`: the latest SET_POSITION_TARGET_LOCAL_NED (or `push`ed setpoint), extrapolated
  over the horizon with its velocity and acceleration feed-forward.
- `waypoints_from_mission` / `read_plan_file`: mission items (MISSION_ITEM_INT as
  `autopilot.mission.MissionItem`, a QGroundControl .plan or WPL file) to local NED waypoints.
- `load_reference(spec, ...)`: the command line's `--trajectory figure8 | FILE`.

Times are trajectory seconds; `Timed(ref, t0_s)` puts a trajectory on the vehicle's clock.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from common.errors import SflyError

G = 9.80665


class TrajectoryError(SflyError):
    """A reference that cannot be built or read (unknown name, bad file, bad waypoints)."""


@dataclass(frozen=True)
class FlatOutput:
    """Flat outputs at k sample times: arrays with a leading dimension k."""
    t_s: np.ndarray              # (k,)
    p_ned_m: np.ndarray          # (k, 3)
    v_ned_mps: np.ndarray        # (k, 3)
    a_ned_mps2: np.ndarray       # (k, 3)
    j_ned_mps3: np.ndarray       # (k, 3)
    yaw_rad: np.ndarray          # (k,)
    yaw_rate_rps: np.ndarray     # (k,)

    def at(self, i: int) -> "FlatOutput":
        return FlatOutput(*(x[i:i + 1] for x in (self.t_s, self.p_ned_m, self.v_ned_mps, self.a_ned_mps2,
                                                   self.j_ned_mps3, self.yaw_rad, self.yaw_rate_rps)))

    @staticmethod
    def hold(t_s: np.ndarray, p_ned_m, yaw_rad: float) -> "FlatOutput":
        k = len(t_s)
        z = np.zeros((k, 3))
        return FlatOutput(t_s, np.tile(np.asarray(p_ned_m, dtype=float), (k, 1)), z, z.copy(), z.copy(),
                          np.full(k, float(yaw_rad)), np.zeros(k))


class Reference(Protocol):
    """What a position controller follows: flat outputs at any times on its clock."""

    def sample(self, t_s: np.ndarray) -> FlatOutput: ...


def _times(t_s) -> np.ndarray:
    return np.atleast_1d(np.asarray(t_s, dtype=float))


# --------------------------------------------------------------------------- polynomials

def _deriv_row(order: int, deg: int, tau: float) -> np.ndarray:
    """Coefficients c -> d^order/dtau^order of sum c_i tau^i, at tau."""
    row = np.zeros(deg + 1)
    for i in range(order, deg + 1):
        row[i] = math.factorial(i) / math.factorial(i - order) * tau ** (i - order)
    return row


@dataclass(frozen=True)
class PolynomialTrajectory:
    """Piecewise polynomials: segment i spans knots[i]..knots[i+1]; coeffs[i, axis] holds the
    coefficients (increasing powers) of axis x, y, z, yaw in tau = (t - knots[i]) / T_i.
    Before the start and after the end the trajectory holds its end points."""
    knots_s: np.ndarray          # (m + 1,)
    coeffs: np.ndarray           # (m, 4, deg + 1)

    @property
    def duration_s(self) -> float:
        return float(self.knots_s[-1] - self.knots_s[0])

    def sample(self, t_s) -> FlatOutput:
        t = _times(t_s)
        kn = self.knots_s
        tc = np.clip(t, kn[0], kn[-1])
        seg = np.clip(np.searchsorted(kn, tc, side="right") - 1, 0, len(kn) - 2)
        T = kn[seg + 1] - kn[seg]
        tau = (tc - kn[seg]) / T
        c = self.coeffs[seg]                      # (k, 4, deg + 1)
        deg = c.shape[2] - 1
        inside = (t >= kn[0]) & (t <= kn[-1])
        out = []
        for order in range(4):
            powers = np.zeros((len(t), deg + 1))
            for i in range(order, deg + 1):
                powers[:, i] = math.factorial(i) / math.factorial(i - order) * tau ** (i - order)
            d = np.einsum("kai,ki->ka", c, powers) / T[:, None] ** order
            if order > 0:
                d = d * inside[:, None]           # held outside: no motion
            out.append(d)
        p, v, a, j = out
        return FlatOutput(t, p[:, :3], v[:, :3], a[:, :3], j[:, :3], p[:, 3], v[:, 3])


def _min_snap_axis(values: np.ndarray, T: np.ndarray, stops: np.ndarray | None = None) -> np.ndarray:
    """Degree-7 coefficients (m, 8) in normalised time through `values` (m + 1,) with segment
    durations T (m,): position at every knot, derivatives 1..3 zero at the ends, and at each
    interior knot either C6 continuity or, where `stops[i]`, a stop (derivatives 1..3 zero on
    both sides). 8m equations for 8m unknowns: the minimum-snap spline."""
    m = len(T)
    deg = 7
    n = 8 * m
    stops = np.zeros(max(m - 1, 0), dtype=bool) if stops is None else np.asarray(stops, dtype=bool)
    A = np.zeros((n, n))
    b = np.zeros(n)
    r = 0
    for i in range(m):
        cols = slice(8 * i, 8 * i + 8)
        A[r, cols] = _deriv_row(0, deg, 0.0)
        b[r] = values[i]
        r += 1
        A[r, cols] = _deriv_row(0, deg, 1.0)
        b[r] = values[i + 1]
        r += 1
    for order in (1, 2, 3):
        A[r, 0:8] = _deriv_row(order, deg, 0.0) / T[0] ** order
        r += 1
        A[r, 8 * (m - 1):8 * m] = _deriv_row(order, deg, 1.0) / T[-1] ** order
        r += 1
    for i in range(m - 1):
        if stops[i]:
            for order in (1, 2, 3):
                A[r, 8 * i:8 * i + 8] = _deriv_row(order, deg, 1.0) / T[i] ** order
                A[r + 1, 8 * (i + 1):8 * (i + 1) + 8] = _deriv_row(order, deg, 0.0) / T[i + 1] ** order
                r += 2
            continue
        for order in range(1, 7):
            A[r, 8 * i:8 * i + 8] = _deriv_row(order, deg, 1.0) / T[i] ** order
            A[r, 8 * (i + 1):8 * (i + 1) + 8] = -_deriv_row(order, deg, 0.0) / T[i + 1] ** order
            r += 1
    assert r == n
    return np.linalg.solve(A, b).reshape(m, 8)


def corner_stops(waypoints: np.ndarray, corner_deg: float) -> np.ndarray:
    """Interior waypoints where the path turns by more than corner_deg: stop there (a spline
    that passes a sharp corner at speed swings far past it)."""
    d = np.diff(waypoints, axis=0)
    n = np.linalg.norm(d, axis=1)
    u = d / np.where(n > 1e-9, n, 1.0)[:, None]
    cos = np.sum(u[:-1] * u[1:], axis=1)
    return (cos < math.cos(math.radians(corner_deg))) | (n[:-1] < 1e-9) | (n[1:] < 1e-9)


def min_snap(waypoints_ned_m, *, yaw_rad: Sequence[float] | None = None, speed_mps: float = 1.0,
             accel_max_mps2: float = 2.0, segment_s: Sequence[float] | None = None,
             corner_deg: float = 30.0, climb_mps: float | None = None) -> PolynomialTrajectory:
    """The minimum-snap trajectory through waypoints (n, 3), at rest at both ends and at every
    corner sharper than `corner_deg` (180: never stop; pure turns on the spot always stop). Segment times:
    `segment_s` if given, else distance / speed (the first and last segments 1.5 times longer for
    the speed-up and slow-down), then all stretched by one factor until the sampled speed stays
    within speed_mps (and the vertical speed within climb_mps, if given) and the acceleration
    within accel_max_mps2. Yaw (one per waypoint, NaN = keep the previous heading) is unwrapped
    and splined on the same times."""
    w = np.asarray(waypoints_ned_m, dtype=float)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) < 2:
        raise TrajectoryError(f"min-snap needs at least two 3-D waypoints, got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        raise TrajectoryError("waypoints must be finite numbers")
    if not (speed_mps > 0 and accel_max_mps2 > 0):
        raise TrajectoryError(f"speed {speed_mps} m/s and acceleration {accel_max_mps2} m/s^2 must be positive")
    if climb_mps is not None and not climb_mps > 0:
        raise TrajectoryError(f"climb rate {climb_mps} m/s must be positive")
    keep = np.concatenate([[True], np.linalg.norm(np.diff(w, axis=0), axis=1) > 1e-6])
    yaw = np.zeros(len(w)) if yaw_rad is None else np.asarray(yaw_rad, dtype=float)
    if len(yaw) != len(w):
        raise TrajectoryError(f"{len(yaw)} yaw values for {len(w)} waypoints")
    yaw = _fill_yaw(yaw)
    if segment_s is None:
        # a turn on the spot is a waypoint too: keep it when the heading changes
        turn = np.concatenate([[True], np.abs(np.diff(yaw)) > 1e-6])
        keep = keep | turn
        w, yaw = w[keep], yaw[keep]
        if len(w) < 2:
            raise TrajectoryError("all waypoints are at the same place and heading")
        d = np.linalg.norm(np.diff(w, axis=0), axis=1)
        T = np.maximum(d / speed_mps, np.abs(np.diff(yaw)) / math.radians(45.0))
        if climb_mps is not None:
            T = np.maximum(T, np.abs(np.diff(w[:, 2])) / climb_mps)
        T = np.maximum(T, 0.5)
        # legs that start or end at rest need time to speed up and slow down
        rest = np.concatenate([[True], corner_stops(w, corner_deg) if len(w) > 2 else [], [True]]).astype(bool)
        T = T * (1.0 + 0.5 * rest[:-1] + 0.5 * rest[1:])
    else:
        T = np.asarray(segment_s, dtype=float)
        if len(T) != len(w) - 1 or not np.all(T > 0):
            raise TrajectoryError(f"need {len(w) - 1} positive segment times, got {list(T)}")
    stops = corner_stops(w, corner_deg) if len(w) > 2 else np.zeros(0, dtype=bool)
    for _ in range(30):
        try:
            traj = _build(w, yaw, T, stops)
        except np.linalg.LinAlgError:
            traj = None
        if traj is None or not np.all(np.isfinite(traj.coeffs)):   # distances or times beyond float64's reach
            raise TrajectoryError(f"no trajectory through waypoints {np.max(np.abs(w)):.3g} m out in segments of "
                                  f"up to {np.max(T):.3g} s")
        s = traj.sample(np.linspace(0.0, traj.duration_s, 400))
        v_peak = float(np.max(np.linalg.norm(s.v_ned_mps, axis=1)))
        a_peak = float(np.max(np.linalg.norm(s.a_ned_mps2, axis=1)))
        scale = max(v_peak / speed_mps, math.sqrt(a_peak / accel_max_mps2))
        if climb_mps is not None:
            scale = max(scale, float(np.max(np.abs(s.v_ned_mps[:, 2]))) / climb_mps)
        if scale <= 1.0 + 1e-3 or segment_s is not None:
            return traj
        T = T * min(scale, 2.0) * 1.01
    return traj


def _fill_yaw(yaw: np.ndarray) -> np.ndarray:
    out = yaw.astype(float).copy()
    last = 0.0
    for i, y in enumerate(out):
        out[i] = last if math.isnan(y) else y
        last = out[i]
    return np.unwrap(out)


def _build(w: np.ndarray, yaw: np.ndarray, T: np.ndarray, stops: np.ndarray) -> PolynomialTrajectory:
    knots = np.concatenate([[0.0], np.cumsum(T)])
    coeffs = np.stack([_min_snap_axis(w[:, i], T, stops) for i in range(3)] + [_min_snap_axis(yaw, T, stops)], axis=1)
    return PolynomialTrajectory(knots, coeffs)


# --------------------------------------------------------------------------- figure-eight

def _ramp(x: np.ndarray) -> np.ndarray:
    """Smootherstep 6x^5 - 15x^4 + 10x^3 on [0, 1], clipped: the speed profile (C2)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def _ramp_d(x: np.ndarray) -> np.ndarray:
    inside = (x > 0.0) & (x < 1.0)
    x = np.clip(x, 0.0, 1.0)
    return inside * 30.0 * x * x * (1.0 - x) ** 2


def _ramp_int(x: np.ndarray) -> np.ndarray:
    """Integral of the smootherstep from 0 to x (x clipped to [0, 1]; 0.5 at 1)."""
    x = np.clip(x, 0.0, 1.0)
    return x ** 4 * (2.5 - 3.0 * x + x * x)


@dataclass(frozen=True)
class FigureEight:
    """Lemniscate of Gerono in the horizontal plane, centred on `center_ned_m`:
    north = a sin(th), east = b sin(2 th), flown at `speed_mps` along the arc for `laps` laps,
    starting and ending at rest in the centre (the speed ramps over `ramp_s` at both ends).
    Heading constant (`yaw_rad`), or along the path with `yaw_follows_path`."""
    center_ned_m: tuple[float, float, float] = (0.0, 0.0, -2.0)
    a_m: float = 5.0                      # half length along north: 10 m x 3.5 m, laps of 26.2 m
    b_m: float = 1.75                     # half width along east (b/a = 0.35: the widest smallest radius, 1.24 m)
    speed_mps: float = 2.0                # paper Fig. 11's figure-eight is flown at 2 m/s (issue 8)
    laps: int = 2
    ramp_s: float = 3.0
    yaw_rad: float = 0.0
    yaw_follows_path: bool = False

    def __post_init__(self):
        if not (self.a_m > 0 and self.b_m > 0 and self.speed_mps > 0 and self.laps >= 1 and self.ramp_s > 0):
            raise TrajectoryError("figure-eight needs positive size, speed, ramp time and at least one lap")
        # arc length th -> s on a fine grid (Simpson), for the constant-speed parametrisation
        n = 4096
        th = np.linspace(0.0, 2 * math.pi, n + 1)
        speed = self._dp_norm(th)
        ds = (th[1] - th[0]) / 6.0 * (speed[:-1] + 4.0 * self._dp_norm(0.5 * (th[:-1] + th[1:])) + speed[1:])
        s = np.concatenate([[0.0], np.cumsum(ds)])
        object.__setattr__(self, "_th_grid", th)
        object.__setattr__(self, "_s_grid", s)
        object.__setattr__(self, "_dth_ds_grid", 1.0 / speed)
        length = float(s[-1])
        object.__setattr__(self, "lap_length_m", length)
        # s(t): ramp up over ramp_s (covers v ramp_s / 2), cruise, ramp down; total laps * length
        cruise = self.laps * length / self.speed_mps - self.ramp_s
        if cruise < 0:
            raise TrajectoryError(f"figure-eight: {self.laps} laps are too short for a {self.ramp_s} s ramp")
        object.__setattr__(self, "cruise_s", cruise)

    @property
    def duration_s(self) -> float:
        return 2 * self.ramp_s + self.cruise_s

    def _p(self, th):
        return np.stack([self.a_m * np.sin(th), self.b_m * np.sin(2 * th)], axis=-1)

    def _dp(self, th):
        return np.stack([self.a_m * np.cos(th), 2 * self.b_m * np.cos(2 * th)], axis=-1)

    def _ddp(self, th):
        return np.stack([-self.a_m * np.sin(th), -4 * self.b_m * np.sin(2 * th)], axis=-1)

    def _dddp(self, th):
        return np.stack([-self.a_m * np.cos(th), -8 * self.b_m * np.cos(2 * th)], axis=-1)

    def _dp_norm(self, th):
        return np.hypot(self.a_m * np.cos(th), 2 * self.b_m * np.cos(2 * th))

    def _arc(self, t: np.ndarray):
        """Arc length s and its time derivatives (s', s'', s''') at t."""
        v, R, C = self.speed_mps, self.ramp_s, self.cruise_s
        t = np.clip(t, 0.0, self.duration_s)
        up = t < R
        down = t > R + C
        x_up, x_dn = t / R, (t - R - C) / R
        s = np.where(up, v * R * _ramp_int(x_up), v * R * 0.5 + v * (t - R))
        # the slow-down mirrors the speed-up: speed v (1 - ramp(x)), distance v R (x - ramp_int(x))
        s = np.where(down, v * R * 0.5 + v * C + v * R * (x_dn - _ramp_int(x_dn)), s)
        sd = np.where(up, v * _ramp(x_up), np.where(down, v * (1.0 - _ramp(x_dn)), v))
        sdd = np.where(up, v * _ramp_d(x_up) / R, np.where(down, -v * _ramp_d(x_dn) / R, 0.0))
        xx = np.clip(np.where(up, x_up, x_dn), 0.0, 1.0)
        r3 = 60.0 * xx * (1 - xx) ** 2 - 60.0 * xx * xx * (1 - xx)      # smootherstep''
        sddd = np.where(up, v * r3 / R ** 2, np.where(down, -v * r3 / R ** 2, 0.0))
        return s, sd, sdd, sddd

    def _theta(self, s: np.ndarray) -> np.ndarray:
        """th(s) by cubic Hermite interpolation on the grid (dth/ds known exactly at the nodes)."""
        L = self.lap_length_m
        lap = np.floor(s / L)
        sr = s - lap * L
        g, th, d = self._s_grid, self._th_grid, self._dth_ds_grid
        i = np.clip(np.searchsorted(g, sr, side="right") - 1, 0, len(g) - 2)
        h = g[i + 1] - g[i]
        u = (sr - g[i]) / h
        h00, h10 = 2 * u ** 3 - 3 * u ** 2 + 1, u ** 3 - 2 * u ** 2 + u
        h01, h11 = -2 * u ** 3 + 3 * u ** 2, u ** 3 - u ** 2
        return lap * 2 * math.pi + h00 * th[i] + h10 * h * d[i] + h01 * th[i + 1] + h11 * h * d[i + 1]

    def sample(self, t_s) -> FlatOutput:
        t = _times(t_s)
        s, sd, sdd, sddd = self._arc(t)
        th = self._theta(s)
        d1, d2, d3 = self._dp(th), self._ddp(th), self._dddp(th)
        nrm = np.linalg.norm(d1, axis=1)
        # th as a function of s: th' = 1 / |p'|, th'' = -(p'.p'') / |p'|^4
        dot12 = np.sum(d1 * d2, axis=1)
        th_s = 1.0 / nrm
        th_ss = -dot12 / nrm ** 4
        # th''' = d/ds th'' = d/dth(th'') th'
        dot22_13 = np.sum(d2 * d2, axis=1) + np.sum(d1 * d3, axis=1)
        th_sss = (-dot22_13 / nrm ** 4 + 4.0 * dot12 ** 2 / nrm ** 6) * th_s
        # chain rule to time
        w1 = th_s * sd                                             # dth/dt
        w2 = th_ss * sd ** 2 + th_s * sdd                          # d2th/dt2
        w3 = th_sss * sd ** 3 + 3 * th_ss * sd * sdd + th_s * sddd
        p2 = self._p(th)
        v2 = d1 * w1[:, None]
        a2 = d2 * (w1 ** 2)[:, None] + d1 * w2[:, None]
        j2 = d3 * (w1 ** 3)[:, None] + 3 * d2 * (w1 * w2)[:, None] + d1 * w3[:, None]
        k = len(t)
        c = np.asarray(self.center_ned_m, dtype=float)
        pad = lambda xy, z: np.column_stack([xy, np.full(k, z)])
        p = pad(p2, 0.0) + c
        v, a, j = pad(v2, 0.0), pad(a2, 0.0), pad(j2, 0.0)
        if self.yaw_follows_path:
            yaw = np.arctan2(d1[:, 1], d1[:, 0])
            cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
            yaw_rate = cross / nrm ** 2 * w1
        else:
            yaw, yaw_rate = np.full(k, self.yaw_rad), np.zeros(k)
        return FlatOutput(t, p, v, a, j, yaw, yaw_rate)


# --------------------------------------------------------------------------- clock and streams

@dataclass(frozen=True)
class Timed:
    """A trajectory started at t0_s on the vehicle's clock."""
    trajectory: Reference
    t0_s: float

    @property
    def duration_s(self) -> float:
        return float(getattr(self.trajectory, "duration_s", math.inf))

    @property
    def end_s(self) -> float:
        return self.t0_s + self.duration_s

    def sample(self, t_s) -> FlatOutput:
        t = _times(t_s)
        out = self.trajectory.sample(t - self.t0_s)
        return FlatOutput(t, out.p_ned_m, out.v_ned_mps, out.a_ned_mps2, out.j_ned_mps3, out.yaw_rad,
                          out.yaw_rate_rps)


# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK)
_POS_IGNORE, _VEL_IGNORE, _ACC_IGNORE = 0x7, 0x38, 0x1C0
_YAW_IGNORE, _YAW_RATE_IGNORE = 0x400, 0x800
MAV_FRAME_LOCAL_NED = 1


class SetpointStream:
    """Offboard position setpoints as a reference: the newest one, extrapolated over the horizon
    with its velocity (and acceleration) feed-forward for at most `extrapolate_s`, then held.
    Fed with `push()` or with SET_POSITION_TARGET_LOCAL_NED messages (`on_message`), local NED
    frame, position required (velocity, acceleration and yaw optional, as the type_mask says)."""

    def __init__(self, extrapolate_s: float = 1.0):
        self.extrapolate_s = extrapolate_s
        self.t_s: float | None = None
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._a = np.zeros(3)
        self._yaw = 0.0
        self._yaw_rate = 0.0
        self.received = 0
        self.rejected = 0

    @property
    def has_setpoint(self) -> bool:
        return self.t_s is not None

    def push(self, t_s: float, p_ned_m, v_ned_mps=(0.0, 0.0, 0.0), a_ned_mps2=(0.0, 0.0, 0.0),
             yaw_rad: float = math.nan, yaw_rate_rps: float = 0.0) -> None:
        p, v, a = (np.asarray(x, dtype=float) for x in (p_ned_m, v_ned_mps, a_ned_mps2))
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise TrajectoryError(f"setpoint position {p_ned_m!r} is not three finite numbers")
        self.t_s = float(t_s)
        self._p = p
        self._v = np.where(np.isfinite(v), v, 0.0)
        self._a = np.where(np.isfinite(a), a, 0.0)
        if math.isfinite(yaw_rad):
            self._yaw = float(yaw_rad)
        self._yaw_rate = float(yaw_rate_rps) if math.isfinite(yaw_rate_rps) else 0.0
        self.received += 1

    def on_message(self, msg, t_s: float) -> bool:
        """A SET_POSITION_TARGET_LOCAL_NED; False (and counted) when it cannot be followed."""
        mask = msg.type_mask
        if msg.coordinate_frame != MAV_FRAME_LOCAL_NED or mask & _POS_IGNORE:
            self.rejected += 1
            return False
        nan3 = (math.nan,) * 3
        v = nan3 if mask & _VEL_IGNORE else (msg.vx, msg.vy, msg.vz)
        a = nan3 if mask & _ACC_IGNORE else (msg.afx, msg.afy, msg.afz)
        yaw = math.nan if mask & _YAW_IGNORE else msg.yaw
        rate = math.nan if mask & _YAW_RATE_IGNORE else msg.yaw_rate
        try:
            self.push(t_s, (msg.x, msg.y, msg.z), v, a, yaw, rate)
        except TrajectoryError:
            self.rejected += 1
            return False
        return True

    def sample(self, t_s) -> FlatOutput:
        t = _times(t_s)
        if self.t_s is None:
            raise TrajectoryError("no position setpoint received yet")
        dt = np.clip(t - self.t_s, 0.0, self.extrapolate_s)[:, None]
        moving = (t - self.t_s < self.extrapolate_s)[:, None]
        p = self._p + self._v * dt + 0.5 * self._a * dt ** 2
        v = (self._v + self._a * dt) * moving
        a = np.broadcast_to(self._a, p.shape) * moving
        yaw = self._yaw + self._yaw_rate * dt[:, 0]
        return FlatOutput(t, p, v, np.array(a), np.zeros_like(p), yaw, self._yaw_rate * moving[:, 0])


# --------------------------------------------------------------------------- missions and files

@dataclass(frozen=True)
class Waypoints:
    """Local NED waypoints with a heading each (NaN: keep), a cruise speed and, optionally, a
    limit on the vertical speed."""
    p_ned_m: np.ndarray                   # (n, 3)
    yaw_rad: np.ndarray                   # (n,)
    speed_mps: float
    climb_mps: float | None = None        # up and down (None: the cruise speed alone)

    def trajectory(self, start_ned_m=None, start_yaw_rad: float = 0.0, accel_max_mps2: float = 2.0):
        """Minimum snap from `start_ned_m` (e.g. where the vehicle is) through the waypoints."""
        p, yaw = self.p_ned_m, self.yaw_rad
        if start_ned_m is not None:
            p = np.vstack([np.asarray(start_ned_m, dtype=float), p])
            yaw = np.concatenate([[start_yaw_rad], yaw])
        return min_snap(p, yaw_rad=yaw, speed_mps=self.speed_mps, accel_max_mps2=accel_max_mps2,
                        climb_mps=self.climb_mps)


def waypoints_from_mission(items, home, *, speed_mps: float = 2.0, takeoff_alt_m: float = 2.5) -> Waypoints:
    """Mission items (`autopilot.mission.MissionItem`, in seq order) to local NED waypoints around
    `home` (a common.config.Origin, the geodetic point of local NED 0, 0, 0). NAV_WAYPOINT,
    NAV_LOITER_* and NAV_TAKEOFF give points (a take-off climbs where the vehicle is), param4 is the
    yaw in degrees (NaN: keep); DO_CHANGE_SPEED param2 > 0 sets the cruise speed; other commands
    are skipped. Global items through `home` (relative altitudes above it), local ones as they are."""
    from pymavlink.dialects.v20 import development as mavlink

    from autopilot.mission import INT32_MAX, LOCAL_SCALE, RELATIVE_ALT_FRAMES
    from common.geodesy import LocalNed

    ned = LocalNed(home.lat_deg, home.lon_deg, home.alt_amsl_m)
    points: list[tuple[float, float, float]] = []
    yaws: list[float] = []
    cur = np.array([0.0, 0.0, -takeoff_alt_m])
    speed = speed_mps
    positional = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_CMD_NAV_LOITER_UNLIM,
                  mavlink.MAV_CMD_NAV_TAKEOFF)
    for it in items:
        if it.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and it.param2 > 0:
            speed = float(it.param2)
            continue
        if it.command not in positional:
            continue
        p = cur.copy()
        if it.is_global:
            base = home.alt_amsl_m if it.frame in RELATIVE_ALT_FRAMES else 0.0
            alt = it.z + base if math.isfinite(it.z) else home.alt_amsl_m - cur[2]
            if it.has_xy and it.command != mavlink.MAV_CMD_NAV_TAKEOFF:
                p = ned.ned_from_geodetic(it.lat_deg, it.lon_deg, alt)
            else:
                p[2] = -(alt - home.alt_amsl_m)
        elif it.is_local:
            p = np.array([it.x / LOCAL_SCALE if it.x != INT32_MAX else cur[0],
                          it.y / LOCAL_SCALE if it.y != INT32_MAX else cur[1],
                          it.z if math.isfinite(it.z) else cur[2]])
        else:
            continue
        cur = np.asarray(p, dtype=float)
        points.append(tuple(cur))
        yaws.append(math.radians(it.param4) if math.isfinite(it.param4) else math.nan)
    if not points:
        raise TrajectoryError("mission has no waypoints to fly")
    return Waypoints(np.array(points), np.array(yaws), speed)


def read_plan_file(path: Path) -> list:
    """A QGroundControl .plan (JSON, SimpleItem entries) or a WPL 110 text file as MissionItems."""
    from autopilot.mission import MissionItem
    path = Path(path)
    text = _read_text(path)
    items = []
    if text.lstrip().startswith("QGC WPL"):
        for n, line in enumerate(text.splitlines()[1:], start=2):
            if not line.strip():
                continue
            f = line.split("\t") if "\t" in line else line.split()
            if len(f) < 12:
                raise TrajectoryError(f"{path}:{n}: a WPL line has 12 fields, this one {len(f)}")
            try:
                seq, cur, frame, cmd = int(f[0]), int(f[1]), int(f[2]), int(f[3])
                p1, p2, p3, p4, x, y, z = (float(v) for v in f[4:11])
                items.append(_item(MissionItem, seq, frame, cmd, p1, p2, p3, p4, x, y, z, int(float(f[11])), cur))
            except (ValueError, OverflowError):              # OverflowError: int(inf), degrees * 1e7 beyond float
                raise TrajectoryError(f"{path}:{n}: not a WPL mission line") from None
        # WPL's first line is the home position, not a mission item
        return [i for i in items if i.seq != 0] or items
    try:
        plan = json.loads(text)
        entries = plan["mission"]["items"]
        if not isinstance(entries, list):
            raise TypeError("mission.items is not a list")
    except (ValueError, KeyError, TypeError, RecursionError):
        raise TrajectoryError(f"{path}: neither a QGroundControl .plan (JSON with mission.items) nor a WPL file") \
            from None
    for seq, e in enumerate(entries):
        if not isinstance(e, dict) or e.get("type") != "SimpleItem":
            kind = e.get("complexItemType", e.get("type")) if isinstance(e, dict) else type(e).__name__
            raise TrajectoryError(f"{path}: mission item {seq} is a {str(kind)[:40]!r}; only SimpleItem is supported")
        try:
            params = [math.nan if v is None else float(v) for v in e["params"]]
            if len(params) != 7:
                raise TrajectoryError(f"{path}: mission item {seq} has {len(params)} params, not 7")
            items.append(_item(MissionItem, seq, int(e["frame"]), int(e["command"]), *params,
                               int(e.get("autoContinue", True))))
        except (KeyError, TypeError, ValueError, OverflowError):
            raise TrajectoryError(f"{path}: mission item {seq} has no command, frame and seven params "
                                  "(numbers a mission item holds)") from None
    return items


def _read_text(path: Path) -> str:
    try:
        return path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise TrajectoryError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise TrajectoryError(f"{path}: not UTF-8 text (byte {exc.start})") from None


def _item(MissionItem, seq, frame, cmd, p1, p2, p3, p4, x, y, z, auto=1, current=0):
    from autopilot.mission import _TO_INT_FRAME, GLOBAL_FRAMES, INT32_MAX, LOCAL_FRAMES, LOCAL_SCALE
    frame = _TO_INT_FRAME.get(frame, frame)
    if frame in GLOBAL_FRAMES:
        xi = INT32_MAX if not math.isfinite(x) else int(round(x * 1e7))           # deg -> 1e7 deg
        yi = INT32_MAX if not math.isfinite(y) else int(round(y * 1e7))
    elif frame in LOCAL_FRAMES:
        xi = INT32_MAX if not math.isfinite(x) else int(round(x * LOCAL_SCALE))   # m -> 1e-4 m
        yi = INT32_MAX if not math.isfinite(y) else int(round(y * LOCAL_SCALE))
    else:
        xi = yi = 0
    return MissionItem(seq=seq, frame=frame, command=cmd, current=current, autocontinue=auto, param1=p1, param2=p2,
                       param3=p3, param4=p4, x=xi, y=yi, z=z)


def read_waypoint_csv(path: Path, speed_mps: float = 2.0) -> Waypoints:
    """CSV rows `north_m, east_m, down_m[, yaw_deg]` (a header line and # comments allowed)."""
    rows = []
    lines = _read_text(Path(path)).splitlines()
    for n, line in enumerate(lines, start=1):
        s = line.split("#", 1)[0].strip()
        if not s:
            continue
        f = [x.strip() for x in s.split(",")]
        try:
            vals = [float(x) for x in f]
        except ValueError:
            if not rows and n == 1:
                continue                      # header
            raise TrajectoryError(f"{path}:{n}: expected numbers north, east, down[, yaw_deg]") from None
        if len(vals) not in (3, 4):
            raise TrajectoryError(f"{path}:{n}: expected 3 or 4 columns, got {len(vals)}")
        rows.append(vals + [math.nan] * (4 - len(vals)))
    if not rows:
        raise TrajectoryError(f"{path}: no waypoints")
    a = np.array(rows)
    return Waypoints(a[:, :3], np.radians(a[:, 3]), speed_mps)


TRAJECTORY_NAMES = ("figure8",)


def load_reference(spec: str, *, home=None, center_ned_m=(0.0, 0.0, -2.0), speed_mps: float = 2.0):
    """`figure8` or a file: .plan / .waypoints / .txt (QGroundControl mission) or .csv (local NED
    waypoints). Returns a FigureEight or Waypoints (which becomes a trajectory once the start
    point is known)."""
    if spec == "figure8":
        return FigureEight(center_ned_m=tuple(center_ned_m), speed_mps=speed_mps)
    path = Path(spec)
    if not path.suffix:
        raise TrajectoryError(f"unknown trajectory '{spec}' (known: {', '.join(TRAJECTORY_NAMES)}, or a "
                              f".plan, .waypoints or .csv file)")
    if not path.is_file():
        raise TrajectoryError(f"trajectory file {path} not found")
    if path.suffix.lower() == ".csv":
        return read_waypoint_csv(path, speed_mps)
    if path.suffix.lower() in (".plan", ".waypoints", ".txt", ".mission"):
        if home is None:
            from common.config import Origin
            home = Origin()
        return waypoints_from_mission(read_plan_file(path), home, speed_mps=speed_mps,
                                      takeoff_alt_m=-float(center_ned_m[2]))
    raise TrajectoryError(f"trajectory file {path}: unknown kind '{path.suffix}' (.plan, .waypoints, .txt, .csv)")
