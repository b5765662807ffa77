"""The companion's position control interface: what every position controller reads and returns.

A controller is a class with `update(state, reference) -> ControlStep` (the way RotorPy gives
every controller `update(t, state, flat_output)`); the NMPC (`companion/mpc.py`), the PID
(`companion/position_pid.py`) and the supervisor that falls back from one to the other
(`Fallback`) all have it, so the node that sends SET_ATTITUDE_TARGET does not know which it runs.

The output is a thrust vector: the direction the rotors push in (local NED, a unit vector with a
negative down component) and the collective in newtons, plus a heading. The attitude that
realises it (body -z along the thrust, body x as close to the heading as the tilt allows) is
computed here once; the scaling to MAVLink's thrust fraction happens at the node.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from common.errors import SflyError
from common.rotations import dcm_to_quat, quat_to_dcm

log = logging.getLogger(__name__)

G = 9.80665


class ControlError(SflyError):
    """A controller that cannot be built as configured (bad rate, horizon, solver)."""


@dataclass(frozen=True)
class VehicleState:
    """The vehicle as the FCU reports it (LOCAL_POSITION_NED, ATTITUDE_QUATERNION)."""
    t_s: float
    p_ned_m: np.ndarray
    v_ned_mps: np.ndarray
    q_wxyz: np.ndarray
    omega_frd_rps: np.ndarray

    def finite(self) -> bool:
        return bool(np.all(np.isfinite(self.p_ned_m)) and np.all(np.isfinite(self.v_ned_mps))
                    and np.all(np.isfinite(self.q_wxyz)) and np.all(np.isfinite(self.omega_frd_rps)))

    def thrust_direction(self) -> np.ndarray:
        """Unit vector (NED) the rotors push along: body -z."""
        return -quat_to_dcm(self.q_wxyz)[:, 2]

    def thrust_direction_rate(self) -> np.ndarray:
        """d/dt of the thrust direction: R (omega x -e3)."""
        w = self.omega_frd_rps
        return quat_to_dcm(self.q_wxyz) @ np.array([-w[1], w[0], 0.0])


@dataclass(frozen=True)
class ControlLimits:
    """What a position controller may ask of the FCU."""
    tilt_max_rad: float = math.radians(30.0)     # below the FCU's own 35 deg (MPC_TILTMAX_AIR)
    thrust_min_n: float = 0.12 * 24.0            # keeps attitude authority (FCU MPC_THR_MIN 0.12)
    thrust_max_n: float = 0.95 * 24.0            # of the envelope (FCU MPC_THR_MAX 0.95)
    v_max_xy_mps: float = 5.0
    v_max_up_mps: float = 2.5
    v_max_down_mps: float = 1.5

    @classmethod
    def for_airframe(cls, airframe, **changes) -> "ControlLimits":
        """Thrust limits as fractions of the airframe's total (FCU MPC_THR_MIN 0.12, MPC_THR_MAX 0.95)."""
        total = airframe.thrust_max_total_n
        return dataclasses.replace(cls(thrust_min_n=0.12 * total, thrust_max_n=0.95 * total), **changes)

    def with_envelope(self, thrust_envelope_n: float, margin: float = 0.95) -> "ControlLimits":
        """The collective ceiling after the envelope changed (a rotor failure: 66.7 % on the
        hexacopter, paper Table 1), with the FCU's 5 % margin kept."""
        return dataclasses.replace(self, thrust_max_n=margin * thrust_envelope_n)


@dataclass(frozen=True)
class AttitudeCommand:
    thrust_dir_ned: np.ndarray      # unit vector the rotors push along
    thrust_n: float
    yaw_rad: float

    @property
    def tilt_rad(self) -> float:
        return math.acos(max(-1.0, min(1.0, -float(self.thrust_dir_ned[2]))))

    def q_wxyz(self) -> np.ndarray:
        """Body z along -thrust, body x as close to the heading as the tilt allows."""
        zb = -np.asarray(self.thrust_dir_ned, dtype=float)
        zb = zb / np.linalg.norm(zb)
        yc = np.array([-math.sin(self.yaw_rad), math.cos(self.yaw_rad), 0.0])
        xb = np.cross(yc, zb)
        xb /= np.linalg.norm(xb)
        yb = np.cross(zb, xb)
        return dcm_to_quat(np.column_stack([xb, yb, zb]))


@dataclass(frozen=True)
class ControlStep:
    command: AttitudeCommand | None     # None when the controller has nothing to offer
    ok: bool
    reason: str = ""                    # why not ok
    solve_s: float = 0.0                # wall time of the step
    source: str = ""                    # which controller produced `command`
    cpu_s: float = 0.0                  # CPU time of the step (this thread), free of other processes' load


def thrust_vector_command(f_ned_n: np.ndarray, yaw_rad: float, limits: ControlLimits) -> AttitudeCommand:
    """A desired force (N, NED, the rotors' share: m (a - g) + drag) within the tilt and thrust
    limits: the tilt is clipped keeping the vertical component (altitude first, as PX4 does)."""
    fx, fy, fz = (float(x) for x in f_ned_n)
    fz = min(fz, -limits.thrust_min_n)                   # never ask to push down
    horiz = math.hypot(fx, fy)
    max_h = -fz * math.tan(limits.tilt_max_rad)
    if horiz > max_h:
        fx, fy = fx * max_h / horiz, fy * max_h / horiz
    f = np.array([fx, fy, fz])
    thrust = float(np.linalg.norm(f))
    d = f / thrust
    return AttitudeCommand(d, min(limits.thrust_max_n, max(limits.thrust_min_n, thrust)), yaw_rad)


class PositionControl(Protocol):
    limits: ControlLimits

    def update(self, state: VehicleState, reference) -> ControlStep: ...

    def reset(self) -> None: ...

    def set_limits(self, limits: ControlLimits) -> None: ...

    def applied(self, state: VehicleState, command: AttitudeCommand) -> None:
        """The command that was sent to the FCU after this step (whoever computed it)."""


CLOCKS = ("none", "cpu", "wall")      # what Fallback checks its budget against


class Fallback:
    """The primary controller while it solves within its budget; the fallback when it fails,
    returns nothing usable or overruns. Both run every step, so the fallback's integrators are
    warm when it takes over. Each switch is logged; `switches` counts the changes to the
    fallback and `fallback_steps` the steps it flew. The primary is back after `recover_steps`
    good solves in a row.

    `clock` says what the budget is checked against:
    - "none": no clock. The primary's own limits bound its work (the NMPC's one SQP iteration and
      its QP's iteration cap: a QP not converged by then is a failed solve), and only its result
      decides. For lockstep runs: a clock of this machine, even the thread's CPU time (which
      grows when other processes share the caches), would make the same seed fly differently on
      a busy machine and an idle one. Steps over the budget in CPU time are still counted
      (`overruns`).
    - "cpu": the step's CPU time (the thread's), over budget_s falls back.
    - "wall": the step's wall time: the honest measure on a vehicle paced by real time."""

    def __init__(self, primary: PositionControl, fallback: PositionControl, budget_s: float,
                 recover_steps: int = 5, name: str = "MPC", fallback_name: str = "PID", clock: str = "cpu"):
        if clock not in CLOCKS:
            raise ValueError(f"Fallback clock {clock!r}: one of {', '.join(CLOCKS)}")
        self.primary, self.fallback = primary, fallback
        self.budget_s = budget_s
        self.clock = clock
        self.recover_steps = recover_steps
        self.name, self.fallback_name = name, fallback_name
        self.active = name
        self.switches = 0
        self.fallback_steps = 0
        self.steps = 0
        self.solve_times_s: list[float] = []      # wall time of every primary step
        self.cpu_times_s: list[float] = []
        self.events: list[tuple[float, str]] = []       # (t_s, text) of every switch
        self._good = 0
        self._overruns = 0
        self.overruns = 0                          # primary steps over budget_s in CPU time, whatever the clock

    @property
    def limits(self) -> ControlLimits:
        return self.primary.limits

    def set_limits(self, limits: ControlLimits) -> None:
        self.primary.set_limits(limits)
        self.fallback.set_limits(limits)

    def reset(self) -> None:
        self.primary.reset()
        self.fallback.reset()

    def applied(self, state: VehicleState, command: AttitudeCommand) -> None:
        self.primary.applied(state, command)
        self.fallback.applied(state, command)

    def update(self, state: VehicleState, reference) -> ControlStep:
        self.steps += 1
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            main = self.primary.update(state, reference)
        except Exception as exc:            # a solver that raises must not stop the vehicle
            main = ControlStep(None, False, f"{type(exc).__name__}: {exc}".splitlines()[0])
        solve_s = time.perf_counter() - t0
        cpu_s = time.thread_time() - c0
        self.solve_times_s.append(solve_s)
        self.cpu_times_s.append(cpu_s)
        backup = self.fallback.update(state, reference)
        self.overruns += cpu_s > self.budget_s
        spent = cpu_s if self.clock == "cpu" else solve_s
        good = main.ok and main.command is not None and (self.clock == "none" or spent <= self.budget_s)
        reason = main.reason if not main.ok or main.command is None else \
            f"solve took {1e3 * spent:.2f} ms ({self.clock}), budget {1e3 * self.budget_s:.2f} ms"
        if self.active == self.name:
            if good:
                return dataclasses.replace(main, solve_s=solve_s, source=self.name)
            self.active = self.fallback_name
            self.switches += 1
            self._good = 0
            overrun = main.ok and main.command is not None
            # a failed solve is always worth a warning; overruns (a loaded machine) only the first time
            level = logging.WARNING if not overrun or not self._overruns else logging.INFO
            self._overruns += overrun
            more = " (further overruns are logged at INFO and counted)" if overrun and self._overruns == 1 else ""
            self._report(state.t_s, f"{self.name} -> {self.fallback_name} fallback: {reason}{more}", level)
        else:
            self._good = self._good + 1 if good else 0
            if self._good >= self.recover_steps:
                self.active = self.name
                self._report(state.t_s, f"{self.fallback_name} -> {self.name}: {self._good} good solves", logging.INFO)
                return dataclasses.replace(main, solve_s=solve_s, source=self.name)
        self.fallback_steps += 1
        return dataclasses.replace(backup, solve_s=solve_s, source=self.fallback_name,
                                   reason=reason if not good else backup.reason)

    def _report(self, t_s: float, text: str, level: int) -> None:
        self.events.append((t_s, text))
        log.log(level, "t = %.2f s: %s", t_s, text)
