"""The companion's position-control node: telemetry in, SET_ATTITUDE_TARGET out, over MAVLink.

It reads the FCU's estimate as ODOMETRY (asked for at `telemetry_hz` with
MAV_CMD_SET_MESSAGE_INTERVAL; an FCU that refuses it is asked for LOCAL_POSITION_NED and
ATTITUDE_QUATERNION instead), runs a position controller
(`companion.control.PositionControl`: the NMPC with its PID fallback, or the PID alone) at
`rate_hz` on the FCU's clock, and streams attitude + thrust targets. Like the survey node it
streams for `stream_before_s` before asking for offboard (PX4 refuses a mode without a
stream), follows its reference plan, holds the end for `hold_after_s` and hands back to
AUTO.LOITER.

What to follow is a `ReferencePlan`: `begin(t_s, state)` when the node takes over returns a
`trajectory.Reference`, `done(t_s)` says when it is over.
- `TrajectoryPlan(traj)`: a trajectory (minimum snap, figure-eight) started at take-over.
- `WaypointPlan(waypoints)`: minimum snap from where the vehicle is through the waypoints
  (a list, a mission's items via `trajectory.waypoints_from_mission`, a .plan file).
- `SetpointPlan(stream)`: offboard position setpoints as they arrive
  (SET_POSITION_TARGET_LOCAL_NED on `setpoint_input`, or `stream.push()`), hold before the first.

Frame changes: when ODOMETRY's reset_counter steps (the FCU's local frame moved: the vision
estimate re-based into the ground station's map, autopilot/vision_input.py), the change that
takes the last state before it (moved on to the new time) onto the first after it is applied to
the reference (`Reframed`), so that the vehicle goes on along the same path instead of flying
to where the old coordinates point now; the changes are kept in `frames` for the record.

Failsafes: telemetry older than `telemetry_timeout_s` or not finite -> no setpoints sent
(the FCU's offboard-loss action takes over after COM_OF_LOSS_T), logged once until it is back;
never a substituted zero. A rotor failure the FCU reports (SYS_STATUS without the
MOTOR_OUTPUTS health bit) lowers the controller's thrust ceiling to the reduced envelope.
Controller fallbacks are logged and counted (`Fallback.switches`), not sent as STATUSTEXT.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import development as mavlink

from common.clock import Every
from common.mavlink_io import MavEndpoint
from common.frames import FrameChange, FrameHistory
from common.rotations import quat_to_dcm, quat_to_euler, rot_z
from companion.control import AttitudeCommand, PositionControl, VehicleState
from companion.trajectory import FlatOutput, Reference, SetpointStream, Timed, Waypoints

log = logging.getLogger(__name__)

ATTITUDE_AND_THRUST = 0x07          # ATTITUDE_TARGET_TYPEMASK: body rates ignored
OFFBOARD = (6, 0)                   # PX4 custom main / sub mode
AUTO_LOITER = (4, 3)
MOTOR_OUTPUTS = mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
LAND_RETRY_S = 1.0                  # command_land: MAV_CMD_NAV_LAND again after this long without acceptance


# --------------------------------------------------------------------------- plans

class ReferencePlan(Protocol):
    def begin(self, t_s: float, state: VehicleState) -> Reference: ...

    def done(self, t_s: float) -> bool: ...


class TrajectoryPlan:
    def __init__(self, trajectory):
        self.trajectory = trajectory
        self._timed: Timed | None = None

    def begin(self, t_s: float, state: VehicleState) -> Reference:
        self._timed = Timed(self.trajectory, t_s)
        return self._timed

    def done(self, t_s: float) -> bool:
        return self._timed is not None and t_s >= self._timed.end_s


class WaypointPlan(TrajectoryPlan):
    def __init__(self, waypoints: Waypoints, accel_max_mps2: float = 2.0):
        super().__init__(None)
        self.waypoints = waypoints
        self.accel_max_mps2 = accel_max_mps2

    def begin(self, t_s: float, state: VehicleState) -> Reference:
        yaw = quat_to_euler(state.q_wxyz)[2]
        self.trajectory = self.waypoints.trajectory(state.p_ned_m, yaw, self.accel_max_mps2)
        return super().begin(t_s, state)


class _HoldThenStream:
    def __init__(self, stream: SetpointStream, p_ned_m, yaw_rad: float):
        self.stream, self.p, self.yaw = stream, np.asarray(p_ned_m, dtype=float), yaw_rad

    def sample(self, t_s) -> FlatOutput:
        if self.stream.has_setpoint:
            return self.stream.sample(t_s)
        return FlatOutput.hold(np.atleast_1d(np.asarray(t_s, dtype=float)), self.p, self.yaw)


class SetpointPlan:
    """Follow offboard position setpoints; done once they have stopped for `silence_s`."""

    def __init__(self, stream: SetpointStream | None = None, silence_s: float = 2.0):
        self.stream = stream or SetpointStream()
        self.silence_s = silence_s

    def begin(self, t_s: float, state: VehicleState) -> Reference:
        return _HoldThenStream(self.stream, state.p_ned_m, quat_to_euler(state.q_wxyz)[2])

    def done(self, t_s: float) -> bool:
        return self.stream.has_setpoint and t_s - self.stream.t_s > self.silence_s


class Reframed:
    """A reference moved by a frame change (common.frames.FrameChange): positions, velocities,
    accelerations and jerks turned and shifted, headings turned."""

    def __init__(self, reference: Reference, change: FrameChange):
        self.reference, self.change = reference, change
        self._R = rot_z(change.yaw_rad)
        self._t = np.asarray(change.t_m, dtype=float)

    def sample(self, t_s) -> FlatOutput:
        f = self.reference.sample(t_s)
        R = self._R
        return FlatOutput(f.t_s, f.p_ned_m @ R.T + self._t, f.v_ned_mps @ R.T, f.a_ned_mps2 @ R.T,
                          f.j_ned_mps3 @ R.T, np.arctan2(np.sin(f.yaw_rad + self.change.yaw_rad),
                                                         np.cos(f.yaw_rad + self.change.yaw_rad)), f.yaw_rate_rps)


# --------------------------------------------------------------------------- node

@dataclass(frozen=True)
class OffboardConfig:
    rate_hz: int = 50                  # control and setpoint rate
    telemetry_hz: int = 100            # LOCAL_POSITION_NED and ATTITUDE_QUATERNION asked for
    start_after_s: float = 6.0         # take over no earlier (FCU time), and only in the air
    min_height_m: float = 1.0          # "in the air": above this height
    stream_before_s: float = 0.5       # setpoints before asking for offboard
    hold_after_s: float = 2.0          # hold the plan's end, then AUTO.LOITER
    telemetry_timeout_s: float = 0.2
    hand_back: bool = True

    def __post_init__(self):
        if 1000 % self.rate_hz or 1000 % self.telemetry_hz:
            from companion.control import ControlError
            raise ControlError(f"rates {self.rate_hz} and {self.telemetry_hz} Hz must divide 1000")


@dataclass
class TrackRow:
    t_s: float
    p_ref: np.ndarray
    yaw_ref: float
    state: VehicleState             # what the controller was given
    command: AttitudeCommand
    source: str                     # which controller flew the step
    solve_s: float


class OffboardControlNode:
    PHASES = ("wait", "stream", "follow", "done")

    def __init__(self, endpoint: MavEndpoint, target_sysid: int, controller: PositionControl, plan: ReferencePlan,
                 *, thrust_max_total_n: float, n_rotors: int = 6, cfg: OffboardConfig = OffboardConfig(),
                 setpoint_input: MavEndpoint | None = None):
        self.ep, self.target = endpoint, target_sysid
        self.controller, self.plan, self.cfg = controller, plan, cfg
        self.thrust_max_total_n = thrust_max_total_n
        self.n_rotors = n_rotors
        self.setpoint_input = setpoint_input
        self.phase = "wait"
        self.t_us = 0
        self._due = Every(cfg.rate_hz)
        self._pos: tuple[int, np.ndarray, np.ndarray] | None = None          # t_ms, p, v
        self._att: tuple[int, np.ndarray, np.ndarray] | None = None          # t_ms, q, omega
        self._odometry = False               # the FCU streams ODOMETRY: the state comes from it alone
        self._odom_counter: int | None = None
        self._fallback_requested = False
        self.frames = FrameHistory()         # the FCU's frame changes seen (reset_counter)
        self.armed = False
        self.custom_mode = 0
        self._requested = False
        self._stream_t0: float | None = None
        self._mode_sent_s = -math.inf
        self._mode_tries = 0
        self._want_mode: tuple[int, int] | None = None
        self.engaged_s: float | None = None
        self.finished_s: float | None = None
        self.reference: Reference | None = None
        self.rotor_failure_declared = False
        self.telemetry_lost = False
        self.rows: list[TrackRow] = []
        self.sent = 0
        self.land_at_s: float | None = None      # command_land: MAV_CMD_NAV_LAND from then, until accepted
        self._land_sent_s = -math.inf
        self.land_result: int | None = None

    # ------------------------------------------------------------------ rx
    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6

    def spin(self) -> None:
        if not self._requested:
            self._request_streams()
        for msg in self.ep.receive():
            if msg.get_srcSystem() == self.target:
                self._on_message(msg)
        if self.setpoint_input is not None and isinstance(self.plan, SetpointPlan):
            for msg in self.setpoint_input.receive():
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    self.plan.stream.on_message(msg, self.t_s)
        if self.land_at_s is not None and self.land_result != mavlink.MAV_RESULT_ACCEPTED \
                and self.t_s >= self.land_at_s and self.t_s - self._land_sent_s >= LAND_RETRY_S:
            nan = math.nan
            self.ep.send(self.ep.mav.command_long_encode(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1,
                                                         mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, nan, nan, nan, nan))
            self._land_sent_s = self.t_s
        if self._due.due(self.t_us) and self.t_us > 0:
            self._step()

    def command_land(self, at_s: float) -> None:
        """Stop commanding and have the FCU land (MAV_CMD_NAV_LAND) from at_s, sent again every
        LAND_RETRY_S until it accepts: the companion ends its own flight, as a GCS would."""
        self.phase = "done"
        self.land_at_s = at_s

    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        t_ms = getattr(msg, "time_boot_ms", None)
        if t_ms is not None:
            self.t_us = max(self.t_us, t_ms * 1000)
        if kind == "ODOMETRY" and msg.frame_id == mavlink.MAV_FRAME_LOCAL_NED:
            self._on_odometry(msg)
        elif kind == "LOCAL_POSITION_NED" and not self._odometry:
            self._pos = (t_ms, np.array([msg.x, msg.y, msg.z]), np.array([msg.vx, msg.vy, msg.vz]))
        elif kind == "ATTITUDE_QUATERNION" and not self._odometry:
            self._att = (t_ms, np.array([msg.q1, msg.q2, msg.q3, msg.q4]),
                         np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed]))
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.custom_mode = msg.custom_mode
        elif kind == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL \
                and msg.result != mavlink.MAV_RESULT_ACCEPTED and not self._odometry and not self._fallback_requested:
            self._request_fallback()             # no ODOMETRY from this FCU
        elif kind == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_NAV_LAND and self.land_at_s is not None:
            self.land_result = msg.result
            if msg.result != mavlink.MAV_RESULT_ACCEPTED:
                log.warning("t = %.2f s: FCU refused the landing (MAV_RESULT %d); trying again", self.t_s, msg.result)
        elif kind == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_DO_SET_MODE and self._want_mode:
            if msg.result == mavlink.MAV_RESULT_ACCEPTED:
                self.custom_mode = (self._want_mode[0] << 16) | (self._want_mode[1] << 24)
                self._want_mode = None
            else:
                log.warning("FCU refused the mode change (MAV_RESULT %d); trying again", msg.result)
        elif kind == "SYS_STATUS":
            if msg.onboard_control_sensors_present & MOTOR_OUTPUTS and \
                    not msg.onboard_control_sensors_health & MOTOR_OUTPUTS and not self.rotor_failure_declared:
                self.declare_rotor_failure()

    def _on_odometry(self, msg) -> None:
        t_ms = msg.time_usec // 1000
        self.t_us = max(self.t_us, msg.time_usec)
        q = np.array(msg.q, dtype=float)
        v = np.array([msg.vx, msg.vy, msg.vz])
        if msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD:
            v = quat_to_dcm(q) @ v
        p = np.array([msg.x, msg.y, msg.z])
        counter = msg.reset_counter
        if self._odom_counter is not None and counter != self._odom_counter and self._pos is not None \
                and self._att is not None:
            # the FCU's frame moved: the change from the last state (moved on to now) to this one
            dt = (t_ms - self._pos[0]) * 1e-3
            p_old = self._pos[1] + self._pos[2] * dt
            change = FrameChange.between(p_old, quat_to_euler(self._att[1])[2], p, quat_to_euler(q)[2])
            self.frames.add(t_ms * 1e-3, change)
            # (setpoints streamed to us are the sender's to move, as PX4 leaves offboard setpoints)
            if self.reference is not None and not (self.phase == "follow" and isinstance(self.plan, SetpointPlan)):
                self.reference = Reframed(self.reference, change)
                self.controller.reset()
            log.info("t = %.2f s: the FCU's frame moved (heading %+.2f deg, offset %s m): the reference moves with it",
                     t_ms * 1e-3, math.degrees(change.yaw_rad), [round(x, 2) for x in change.t_m])
        self._odom_counter = counter
        self._odometry = True
        self._pos = (t_ms, p, v)
        self._att = (t_ms, q, np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed]))

    def _request_streams(self) -> None:
        self._interval(mavlink.MAVLINK_MSG_ID_ODOMETRY)
        self._requested = True

    def _request_fallback(self) -> None:
        log.info("the FCU does not stream ODOMETRY: asking for LOCAL_POSITION_NED and ATTITUDE_QUATERNION")
        for msg_id in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
            self._interval(msg_id)
        self._fallback_requested = True

    def _interval(self, msg_id: int) -> None:
        self.ep.send(self.ep.mav.command_long_encode(self.target, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                                     1_000_000 // self.cfg.telemetry_hz, 0, 0, 0, 0, 0))

    # ------------------------------------------------------------------ rotor failure
    def replan(self, plan: ReferencePlan) -> bool:
        """Follow `plan` from now on, begun where the vehicle is (the mission's next leg); False if
        the node is not following (yet, or any more) or has no state."""
        st = self.state()
        if self.phase != "follow" or st is None:
            return False
        self.plan = plan
        self.reference = plan.begin(self.t_s, st)
        self.finished_s = None
        log.info("t = %.2f s: a new plan", self.t_s)
        return True

    def declare_rotor_failure(self) -> None:
        """One rotor lost: the hexacopter's envelope is the four rotors that still carry the
        collective, (n - 2) / n of the total (paper Table 1: 66 %; the opposite rotor only
        answers yaw, autopilot/mixer.py)."""
        envelope_n = (self.n_rotors - 2) / self.n_rotors * self.thrust_max_total_n
        limits = self.controller.limits.with_envelope(envelope_n)
        self.controller.set_limits(limits)
        self.rotor_failure_declared = True
        log.warning("t = %.2f s: rotor failure: thrust ceiling %.1f N (envelope %.1f N)", self.t_s,
                    limits.thrust_max_n, envelope_n)

    # ------------------------------------------------------------------ control
    def state(self) -> VehicleState | None:
        """The newest telemetry, position moved on by its velocity over its age; None when stale."""
        if self._pos is None or self._att is None:
            return None
        t_ms = self.t_us // 1000
        age_p = (t_ms - self._pos[0]) * 1e-3
        age_a = (t_ms - self._att[0]) * 1e-3
        if max(age_p, age_a) > self.cfg.telemetry_timeout_s:
            return None
        p, v = self._pos[1], self._pos[2]
        return VehicleState(self.t_s, p + v * age_p, v.copy(), self._att[1].copy(), self._att[2].copy())

    def _step(self) -> None:
        if self.phase == "done":
            return
        st = self.state()
        if st is None or not st.finite():
            if not self.telemetry_lost and self.phase != "wait":
                log.error("t = %.2f s: telemetry from the FCU %s: not commanding", self.t_s,
                          "stale" if st is None else "not finite")
            self.telemetry_lost = self.phase != "wait"
            return
        if self.telemetry_lost:
            log.warning("t = %.2f s: telemetry back: commanding again", self.t_s)
            self.telemetry_lost = False
        if self.phase == "wait":
            if self.t_s >= self.cfg.start_after_s and self.armed and -st.p_ned_m[2] >= self.cfg.min_height_m:
                self.phase = "stream"
                self._stream_t0 = self.t_s
                self.reference = _HoldThenStream(SetpointStream(), st.p_ned_m, quat_to_euler(st.q_wxyz)[2])
                self.controller.reset()
                log.info("t = %.2f s: streaming attitude targets", self.t_s)
            else:
                return
        if self.phase == "stream":
            if self._mode_is(OFFBOARD):
                self.phase = "follow"
                self.engaged_s = self.t_s
                self.controller.reset()
                self.reference = self.plan.begin(self.t_s, st)
                log.info("t = %.2f s: offboard: following the reference", self.t_s)
            elif self.t_s - self._stream_t0 >= self.cfg.stream_before_s:
                self._set_mode(OFFBOARD)
        if self.phase == "follow" and self.plan.done(self.t_s):
            if self.finished_s is None:
                self.finished_s = self.t_s
                log.info("t = %.2f s: reference finished", self.t_s)
            if self.cfg.hand_back and self.t_s - self.finished_s >= self.cfg.hold_after_s:
                self._set_mode(AUTO_LOITER)
                if self._mode_is(AUTO_LOITER):
                    self.phase = "done"
                    log.info("t = %.2f s: handed back to AUTO.LOITER", self.t_s)
                    return
        step = self.controller.update(st, self.reference)
        if step.command is None:
            log.error("t = %.2f s: no controller has a command (%s): not commanding", self.t_s, step.reason)
            return
        self._send(step.command)
        if self.phase == "follow":
            self.controller.applied(st, step.command)
            ref = self.reference.sample(np.array([st.t_s]))
            self.rows.append(TrackRow(st.t_s, ref.p_ned_m[0].copy(), float(ref.yaw_rad[0]), st, step.command,
                                      step.source, step.solve_s))

    def _send(self, cmd: AttitudeCommand) -> None:
        m = self.ep.mav
        thrust = min(1.0, max(0.0, cmd.thrust_n / self.thrust_max_total_n))   # N -> fraction of the maximum
        q = cmd.q_wxyz()
        self.ep.send(m.set_attitude_target_encode(self.t_us // 1000, self.target, 1, ATTITUDE_AND_THRUST,
                                                  [float(x) for x in q], 0.0, 0.0, 0.0, thrust))
        self.sent += 1

    def reference_rows(self, rows=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_s, p_ref (n, 3), yaw_ref) of the rows in the FCU's first local frame (the frame changes
        since undone: the frame the ground truth is written in)."""
        rows = self.rows if rows is None else rows
        t = np.array([r.t_s for r in rows], dtype=float)
        p = np.array([r.p_ref for r in rows], dtype=float).reshape(-1, 3)
        yaw = np.array([r.yaw_ref for r in rows], dtype=float)
        return t, self.frames.points(t, p), self.frames.yaws(t, yaw)

    def _mode_is(self, mode: tuple[int, int]) -> bool:
        main, sub = (self.custom_mode >> 16) & 0xFF, (self.custom_mode >> 24) & 0xFF
        return main == mode[0] and (sub == mode[1] or mode[1] == 0)

    def _set_mode(self, mode: tuple[int, int]) -> None:
        """DO_SET_MODE, re-sent every 0.5 s until the FCU accepts it."""
        if self._mode_is(mode) or self.t_s - self._mode_sent_s < 0.5:
            return
        self._want_mode = mode
        self._mode_sent_s = self.t_s
        self._mode_tries += 1
        self.ep.send(self.ep.mav.command_long_encode(self.target, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                     mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode[0], mode[1],
                                                     0, 0, 0, 0))
