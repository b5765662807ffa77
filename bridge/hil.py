"""The simulator side of PX4's HIL protocol (DESIGN.md contract 1).

Per exchange the bridge sends ODOMETRY (motion capture, when due), HIL_GPS (when
enabled and due), HIL_STATE_QUATERNION (ground truth, at the interval the
autopilot asked for) and HIL_SENSOR (its `time_usec` is the autopilot's clock),
then waits for the HIL_ACTUATOR_CONTROLS stamped with that time (an answer with
another stamp, e.g. a second answer to a re-sent HIL_SENSOR, is counted in
`stale_controls` and not used) and advances the physics by one HIL period.

Start (`run`): no simulated time passes before the autopilot is there (the link
has a peer). Then the bridge holds the first exchange until the autopilot answers
it, so how soon the autopilot answers does not change the flight: in lockstep
nothing waits on the wall clock. PX4 is the exception: it boots on simulated
time (its modules start as the HIL_SENSORs come, ~64 ms of them before its first
answer), so to PX4 (known by its HEARTBEAT) the bridge paces the exchanges
against the wall clock until that answer. An autopilot that clears the lockstep
flag is run free against the wall clock with its latest controls.

A silent autopilot is reported, never papered over: the physics holds at the
current time (no zero commands are substituted), the bridge re-sends the last
HIL_SENSOR and says so within `peer_timeout_s`.

The autopilot is known by its first HEARTBEAT on the link (PX4's simulator module sends one
as it connects, a PX4 board one a second; our FCU says MAV_AUTOPILOT_GENERIC). To PX4 the
bridge
- sends motion capture as ODOMETRY with MAV_ESTIMATOR_TYPE_VISION: PX4 routes MOCAP to
  `vehicle_mocap_odometry`, which EKF2 does not read, and VISION to the external vision EKF2
  fuses (EKF2_EV_CTRL, set in `airframes/<name>/px4/`);
- runs the HIL exchange at PX4's 250 Hz when no rate was asked for (`hil_rate_auto`,
  switched while PX4 boots, before its first HIL_ACTUATOR_CONTROLS): PX4 integrates its IMU
  at IMU_INTEG_RATE, 250 Hz in SITL, and stalls within a second of simulated time at 1 kHz;
  with another rate asked for, one warning says so, and a stall names the cause.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import development as mavlink

from airframes.spec import Airframe
from bridge.fdm import FdmState, FlightDynamics
from bridge.sensors import Barometer, Gps, Imu, Magnetometer, MotionCapture
from common.clock import Every
from common.config import SensorSwitches
from common.errors import SflyError
from common.mavlink_io import MavEndpoint
from common.rotations import norm_f
from common.sched import thread_fifo

_HIL_SENSOR = mavlink.MAVLink_hil_sensor_message
_HIL_GPS = mavlink.MAVLink_hil_gps_message
_HIL_STATE_QUATERNION = mavlink.MAVLink_hil_state_quaternion_message
_ODOMETRY = mavlink.MAVLink_odometry_message
log = logging.getLogger(__name__)

# HIL_SENSOR.fields_updated
ACCEL_BITS, GYRO_BITS, MAG_BITS = 0x7, 0x38, 0x1C0
BARO_BITS = 0x200 | 0x800 | 0x1000     # abs pressure, pressure altitude, temperature: PX4 needs all three
LOCKSTEP_FLAG = 1
PX4_HIL_RATE_HZ = 250                   # PX4 SITL's IMU_INTEG_RATE (px4-rc.simulator)
GPS_EPOCH_US = 1_767_225_600_000_000    # 2026-01-01T00:00:00Z: HIL_GPS time_usec is read as UTC

REALTIME_PRIORITY = 10       # --realtime: SCHED_FIFO priority of the exchange loop (1..99)
COLLISION_DEPTH_M = 0.3      # the world's surface this far above the landing gear: a flight into a structure

# worst-case MAVLink 2 frame sizes on the wire: payload + 10 header + 2 CRC (unsigned)
_FRAME_BYTES = {name: getattr(mavlink, f"MAVLink_{name.lower()}_message").unpacker.size + 12
                for name in ("HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION", "ODOMETRY", "HIL_ACTUATOR_CONTROLS")}


class BridgeError(SflyError):
    """A bridge that cannot run as configured."""


class AutopilotSilent(BridgeError):
    """The autopilot stopped answering for longer than the bridge was told to wait."""


@dataclass(frozen=True)
class BridgeConfig:
    hil_rate_hz: int = 1000
    physics_rate_hz: int = 1000
    sensors: SensorSwitches = field(default_factory=SensorSwitches)
    peer_timeout_s: float = 0.5        # wall time without HIL_ACTUATOR_CONTROLS before reporting
    resend_after_s: float = 0.2        # re-send the pending HIL_SENSOR (a lossy UDP link may have eaten it)
    sysid: int = 1
    compid: int = 51                   # the simulator's component id, as PX4's Gazebo plugin uses
    hil_rate_auto: bool = False        # no rate asked for: PX4's 250 Hz when the autopilot is PX4


def required_bytes_per_s(cfg: BridgeConfig, mocap_hz: int, gps_hz: int, truth_interval_us: int = 5000) -> float:
    """Bytes per second the busier direction of the HIL link must carry."""
    down = cfg.hil_rate_hz * _FRAME_BYTES["HIL_SENSOR"]
    if cfg.sensors.mocap:
        down += min(mocap_hz, cfg.hil_rate_hz) * _FRAME_BYTES["ODOMETRY"]
    if cfg.sensors.gps:
        down += min(gps_hz, cfg.hil_rate_hz) * _FRAME_BYTES["HIL_GPS"]
    if truth_interval_us > 0:
        down += min(1e6 / truth_interval_us, cfg.hil_rate_hz) * _FRAME_BYTES["HIL_STATE_QUATERNION"]
    up = cfg.hil_rate_hz * _FRAME_BYTES["HIL_ACTUATOR_CONTROLS"]
    return max(down, up)


def check_link_capacity(cfg: BridgeConfig, baud: int | None, airframe: Airframe) -> None:
    """Refuse a HIL rate that a serial line's baud rate cannot carry (8N1: 10 bits a byte, 80 % usable)."""
    if baud is None:
        return
    need = required_bytes_per_s(cfg, airframe.sensors.mocap.rate_hz, airframe.sensors.gps.rate_hz)
    have = 0.8 * baud / 10.0
    if need > have:
        fit = [r for r in (1000, 500, 250, 200, 100)
               if cfg.physics_rate_hz % r == 0 and required_bytes_per_s(
                   BridgeConfig(hil_rate_hz=r, physics_rate_hz=cfg.physics_rate_hz, sensors=cfg.sensors),
                   airframe.sensors.mocap.rate_hz, airframe.sensors.gps.rate_hz) <= have]
        hint = f"; use --hil-rate {fit[0]}" if fit else ""
        raise BridgeError(f"HIL rate {cfg.hil_rate_hz} Hz needs {need / 1000:.1f} kB/s but {baud} baud carries "
                          f"{have / 1000:.1f} kB/s{hint}")



class HilBridge:
    """One vehicle's world: JSBSim, sensors, and the HIL exchange with its autopilot."""

    def __init__(self, airframe: Airframe, fdm: FlightDynamics, endpoint: MavEndpoint, cfg: BridgeConfig,
                 seed: int):
        if cfg.physics_rate_hz % cfg.hil_rate_hz:
            raise BridgeError(f"HIL rate {cfg.hil_rate_hz} Hz must divide the physics rate {cfg.physics_rate_hz} Hz")
        self.airframe = airframe
        self.fdm = fdm
        self.ep = endpoint
        self.cfg = cfg
        self.ticks_per_exchange = cfg.physics_rate_hz // cfg.hil_rate_hz
        self._us_per_tick = 1_000_000 // cfg.physics_rate_hz
        self.tick = 0
        seeds = np.random.SeedSequence(seed).spawn(5)
        rng = [np.random.default_rng(s) for s in seeds]
        noisy = cfg.sensors.noise
        s = airframe.sensors
        self._imu_seed = seeds[0]
        self.imu = Imu(s.imu, cfg.hil_rate_hz, rng[0], noisy)
        self.baro = Barometer(s.baro, rng[1], noisy)
        self.mag = Magnetometer(s.mag, rng[2], noisy)
        self.gps = Gps(s.gps, rng[3], noisy)
        self.mocap = MotionCapture(s.mocap, rng[4], noisy)
        self._baro_due = Every(self.baro.rate_hz)
        self._mag_due = Every(self.mag.rate_hz)
        self._gps_due = Every(self.gps.rate_hz if cfg.sensors.gps else 0)
        self._mocap_due = Every(self.mocap.rate_hz if cfg.sensors.mocap else 0)
        self._truth_due = Every(0)                     # off until the autopilot asks
        self.controls = [0.0] * len(airframe.rotors)   # last motor commands received
        self.armed = False
        self.lockstep = None                           # unknown until the first HIL_ACTUATOR_CONTROLS
        self.awaiting = False
        self.exchanges = 0
        self.silent_reports = 0
        self.stale_controls = 0                        # HIL_ACTUATOR_CONTROLS not stamped with the pending time
        self.free_running = False                      # --realtime
        self.late_exchanges = 0                        # --realtime: exchanges sent more than a period late
        self.worst_late_s = 0.0
        self._pending: list = []
        self._sent_wall = 0.0
        self._silent_since_wall: float | None = None
        self._reported_silent = False
        self.failure_events: list[tuple[float, int, int]] = []   # (t_s, motor, FAILURE_TYPE_*)
        self.world = None                                        # bridge.world.World: ground contact on its DEM
        self.world_offset_ned_m = (0.0, 0.0)                     # this vehicle's origin in the world frame
        self.last_imu = None                                     # the IMU reading sent in the last HIL_SENSOR
        self.cameras = None                                      # bridge.camera_rig.CameraRig: frames on sim time
        self.collisions = 0                                      # flights into the world's structures
        self._in_collision = False
        self._scheduled: list[tuple[int, int, int]] = []
        self.peer_autopilot: int | None = None                  # MAV_AUTOPILOT_* of its first HEARTBEAT
        self.state: FdmState = fdm.state()

    @property
    def t_us(self) -> int:
        return self.tick * self._us_per_tick

    # ------------------------------------------------------------------ one exchange
    def send_sensors(self) -> None:
        """Sample the sensors at the current time and send this exchange's messages."""
        st = self.state = self.fdm.state()
        t = self.t_us
        if self.cameras is not None:
            self.cameras.on_state(t, st.q_wxyz, st.p_ned_m)
        msgs = []                            # (class, constructor arguments): no message objects made
        if self._mocap_due.due(t):
            r = self.mocap.sample(st.p_ned_m, st.q_wxyz)
            nan = float("nan")
            msgs.append((_ODOMETRY, (
                t, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                r.p_ned_m[0], r.p_ned_m[1], r.p_ned_m[2], list(r.q_wxyz),
                nan, nan, nan, nan, nan, nan, [nan] * 21, [nan] * 21, 0,
                mavlink.MAV_ESTIMATOR_TYPE_VISION if self.peer_autopilot == mavlink.MAV_AUTOPILOT_PX4
                else mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100)))
        if self._gps_due.due(t):
            g = self.gps.sample(st.lat_deg, st.lon_deg, st.alt_amsl_m, st.v_ned_mps)
            vn, ve, vd = g.v_ned_mps
            msgs.append((_HIL_GPS, (
                GPS_EPOCH_US + t, 3, int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)),   # deg -> 1e7 deg
                int(round(g.alt_amsl_m * 1000)), int(g.eph_m * 100), int(g.epv_m * 100),            # m -> mm, m -> cm
                int(round(math.hypot(vn, ve) * 100)), int(round(vn * 100)), int(round(ve * 100)),   # m/s -> cm/s
                int(round(vd * 100)), 65535, 12, 0, 0)))
        if self._truth_due.due(t):
            msgs.append((_HIL_STATE_QUATERNION, self._truth_args(st, t)))
        imu = self.last_imu = self.imu.sample(t, st.omega_frd_rps, st.f_frd_mps2)
        bits = ACCEL_BITS | GYRO_BITS
        mag = (0.0, 0.0, 0.0)
        if self._mag_due.due(t):
            mag = self.mag.sample(st.q_wxyz)
            bits |= MAG_BITS
        press_hpa = alt_m = temp_c = 0.0
        if self._baro_due.due(t):
            b = self.baro.sample(st.alt_amsl_m)
            press_hpa, alt_m, temp_c = b.abs_pressure_hpa, b.pressure_alt_m, b.temperature_degc
            bits |= BARO_BITS
        a, w = imu.accel_frd_mps2, imu.gyro_frd_rps
        sensor = (t, a[0], a[1], a[2], w[0], w[1], w[2], mag[0], mag[1], mag[2], press_hpa, 0.0, alt_m, temp_c,
                  bits, 0)
        ep = self.ep
        link = ep.link
        link.cork()                          # the exchange's messages in one send
        for cls, args in msgs:
            ep.send_args(cls, *args)
        ep.send_args(_HIL_SENSOR, *sensor)   # (no message object: the bytes of hil_sensor_encode)
        link.uncork()
        self._pending = [sensor]             # the HIL_SENSOR, re-sent if the answer is slow
        self.awaiting = True
        self._sent_wall = time.monotonic()

    @staticmethod
    def _truth_args(st: FdmState, t: int) -> tuple:
        """HIL_STATE_QUATERNION's fields (the ground truth PX4 asks for) from the state."""
        v = st.v_ned_mps
        f = st.f_frd_mps2
        q = st.q_wxyz
        w = st.omega_frd_rps
        speed = norm_f(v.tolist()) * 100
        # specific force -> milli-g, m/s -> cm/s, m -> mm
        return (t, [float(x) for x in q], float(w[0]), float(w[1]), float(w[2]),
                int(round(st.lat_deg * 1e7)), int(round(st.lon_deg * 1e7)), int(round(st.alt_amsl_m * 1000)),
                _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100), _u16(speed), _u16(speed),
                _i16(f[0] / 9.80665 * 1000), _i16(f[1] / 9.80665 * 1000), _i16(f[2] / 9.80665 * 1000))

    def collect(self) -> bool:
        """Read what the autopilot sent; True once this exchange's controls are in."""
        for msg in self.ep.receive():
            kind = msg.get_type()
            if kind == "HIL_ACTUATOR_CONTROLS":
                self._on_controls(msg)
            elif kind == "COMMAND_LONG":
                self._on_command(msg)
            elif kind == "HEARTBEAT" and self.peer_autopilot is None:
                self._on_first_heartbeat(msg)
        if not self.awaiting:
            if self._reported_silent:
                log.warning("autopilot on %s answering again (sim time %.3f s)", self.ep.link.url, self.t_us * 1e-6)
                self._reported_silent = False
            self._silent_since_wall = None
        return not self.awaiting

    def _on_first_heartbeat(self, msg) -> None:
        self.peer_autopilot = int(msg.autopilot)
        if self.peer_autopilot != mavlink.MAV_AUTOPILOT_PX4:
            return
        rate = self.cfg.hil_rate_hz
        if rate == PX4_HIL_RATE_HZ:
            log.info("PX4 on %s", self.ep.link.url)
        elif self.cfg.hil_rate_auto and self.lockstep is None:
            self.set_hil_rate(PX4_HIL_RATE_HZ)
            log.info("PX4 on %s: HIL at %d Hz, PX4's IMU_INTEG_RATE (was %d Hz)", self.ep.link.url, PX4_HIL_RATE_HZ, rate)
        else:
            log.warning("PX4 on %s at %d Hz HIL: PX4 integrates its IMU at IMU_INTEG_RATE (%d Hz in SITL) and "
                        "stalls at other rates; use --hil-rate %d", self.ep.link.url, rate, PX4_HIL_RATE_HZ,
                        PX4_HIL_RATE_HZ)

    def set_hil_rate(self, hz: int) -> None:
        """Another HIL rate, before the autopilot's first HIL_ACTUATOR_CONTROLS (it has not
        started its clock): the exchange period and the IMU's sample rate (its noise stream
        started again from the same seed)."""
        import dataclasses
        if self.lockstep is not None:
            raise BridgeError("the HIL rate can change only before the autopilot's first HIL_ACTUATOR_CONTROLS")
        if hz <= 0 or self.cfg.physics_rate_hz % hz:
            raise BridgeError(f"HIL rate {hz} Hz must divide the physics rate {self.cfg.physics_rate_hz} Hz")
        self.cfg = dataclasses.replace(self.cfg, hil_rate_hz=hz)
        self.ticks_per_exchange = self.cfg.physics_rate_hz // hz
        self.imu = Imu(self.airframe.sensors.imu, hz, np.random.default_rng(self._imu_seed), self.cfg.sensors.noise)

    def _on_controls(self, msg) -> None:
        # (free-running, the latest answer stands, whatever exchange it was for)
        if not self.free_running and (not self.awaiting or msg.time_usec != self.t_us):
            self.stale_controls += 1           # an answer to an exchange already done (a repeat's second answer)
            if self.lockstep is None:
                self.lockstep = bool(msg.flags & LOCKSTEP_FLAG)    # a booting PX4's late answer says which it is
            return
        self.armed = bool(msg.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        n = len(self.controls)
        self.controls = [float(c) for c in msg.controls[:n]] if self.armed else [0.0] * n
        self.lockstep = bool(msg.flags & LOCKSTEP_FLAG)
        self.awaiting = False

    def inject_failure(self, motor: int, kind: int) -> None:
        """Break (or mend) motor `motor` (1-based, 0 = all): FAILURE_TYPE_OFF no thrust, STUCK frozen speed."""
        mode = {mavlink.FAILURE_TYPE_OK: 0, mavlink.FAILURE_TYPE_OFF: 1, mavlink.FAILURE_TYPE_STUCK: 2}[kind]
        targets = range(len(self.controls)) if motor == 0 else [motor - 1]
        for i in targets:
            self.fdm.set_rotor_failure(i, mode)
        self.failure_events.append((self.t_us * 1e-6, motor, kind))
        log.info("motor %s: failure type %d at t = %.3f s", motor or "all", kind, self.t_us * 1e-6)

    def schedule_failures(self, steps) -> None:
        """Scenario failures: (t_s, motor 1..n or 0 = all, FAILURE_TYPE_*), applied at their sim time."""
        self._scheduled = sorted(((int(round(t * 1e6)), m, k) for t, m, k in steps), reverse=True)

    def _on_command(self, msg) -> None:
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if msg.command == mavlink.MAV_CMD_INJECT_FAILURE:
            unit, kind, motor = int(msg.param1), int(msg.param2), int(msg.param3)
            if unit == mavlink.FAILURE_UNIT_SYSTEM_MOTOR and kind in (0, 1, 2) and 0 <= motor <= len(self.controls):
                self.inject_failure(motor, kind)
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_DENIED
        elif msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if int(msg.param1) == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
                interval = int(msg.param2)
                self._truth_due.set_interval_us(interval if interval > 0 else 0)
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_DENIED
        self.ep.send(self.ep.mav.command_ack_encode(msg.command, result, 0, 0,
                                                    msg.get_srcSystem(), msg.get_srcComponent()))

    def advance(self) -> None:
        """Apply the latest motor commands and step the physics by one HIL period."""
        while self._scheduled and self._scheduled[-1][0] <= self.t_us:
            _, motor, kind = self._scheduled.pop()
            self.inject_failure(motor, kind)
        if self.world is not None:
            n0, e0 = self.world_offset_ned_m
            p = self.state.p_ned_m
            h = self.world.height_at(p[0] + n0, p[1] + e0)
            self._check_collision(h, p)
            self.fdm.set_terrain_height(h)
        self.fdm.set_motor_commands(self.controls)
        self.fdm.step(self.ticks_per_exchange)
        self.tick += self.ticks_per_exchange
        self.exchanges += 1
        self.awaiting = False

    def _run_realtime(self, duration_s: float | None, should_stop, on_advance) -> None:
        period_s = 1.0 / self.cfg.hil_rate_hz
        end_us = None if duration_s is None else int(duration_s * 1e6)
        self.free_running = True
        if not self._await_peer(should_stop, None):
            return
        t0_wall, t0_sim_us = time.monotonic(), self.t_us
        rig = self.cameras
        if rig is not None:                    # rendering off the exchange's thread
            rig.start_worker(lambda t_s: t0_wall + t_s - t0_sim_us * 1e-6)
        fifo = thread_fifo(REALTIME_PRIORITY)   # (after the worker started: it sets its own)
        if not fifo:
            log.warning("--realtime: the exchange loop runs without real-time priority (SCHED_FIFO refused); "
                        "late exchanges are likelier on a busy machine")
        try:
            while (end_us is None or self.t_us < end_us) and not should_stop():
                due = t0_wall + (self.t_us - t0_sim_us) * 1e-6
                delay = due - time.monotonic()
                if delay > 0:
                    self.ep.wait(delay)            # reading the autopilot meanwhile
                    while time.monotonic() < due:
                        time.sleep(max(0.0, due - time.monotonic()))
                late = time.monotonic() - due
                if late > period_s:
                    self.late_exchanges += 1
                self.worst_late_s = max(self.worst_late_s, late)
                self.send_sensors()
                self.collect()                     # whatever has come: the latest controls stand
                self.awaiting = False
                if on_advance is not None:
                    on_advance(self)
                self.advance()
        finally:
            if fifo:
                thread_fifo(None)
            if rig is not None:
                rig.stop_worker()

    def _await_peer(self, should_stop, give_up_after_s: float | None) -> bool:
        """Until the link has a peer (a TCP client connected, a first datagram), reading what it
        sends (its HEARTBEAT); simulated time does not move. A serial line is always "connected":
        there the peer is there once it has said something (PX4's HEARTBEAT, our FCU's greeting).
        False if told to stop first."""
        t0 = time.monotonic()
        said = False
        serial = getattr(self.ep.link, "baud", None) is not None
        while not self.ep.link.connected or (serial and self.ep.rx_messages == 0):
            if should_stop():
                return False
            if give_up_after_s is not None and time.monotonic() - t0 > give_up_after_s:
                raise AutopilotSilent(f"no autopilot on {self.ep.link.url} in {give_up_after_s:.0f} s")
            if not said and time.monotonic() - t0 > 1.0:
                log.info("waiting for an autopilot on %s", self.ep.link.url)
                said = True
            self.ep.wait(0.05)
            self.collect()
        self.collect()
        return True

    def _check_collision(self, terrain_m: float, p_ned_m) -> None:
        """The world's surface under the vehicle above its landing gear by more than a landing
        squashes it: the vehicle flew into a structure. JSBSim's ground springs then throw it
        out (there is no crash model), so say so once per collision, and count it."""
        depth = terrain_m - (-p_ned_m[2] - self.airframe.gear_height_m)
        if depth > COLLISION_DEPTH_M and not self._in_collision:
            self._in_collision = True
            self.collisions += 1
            log.error("vehicle %d flew into the world at NED (%.1f, %.1f) at t = %.3f s: the surface is %.2f m "
                      "above its landing gear (no crash model: the physics from here on are not a real crash)",
                      self.cfg.sysid, p_ned_m[0], p_ned_m[1], self.t_us * 1e-6, depth)
        elif depth < 0.0:
            self._in_collision = False

    # ------------------------------------------------------------------ silence handling
    def check_peer(self) -> None:
        """Called while waiting: report a silent autopilot once, re-send the pending sensors."""
        now = time.monotonic()
        if self._silent_since_wall is None:
            self._silent_since_wall = self._sent_wall
        waited = now - self._silent_since_wall
        if waited >= self.cfg.peer_timeout_s and not self._reported_silent:
            self.silent_reports += 1
            self._reported_silent = True
            why = ""
            if self.peer_autopilot == mavlink.MAV_AUTOPILOT_PX4 and self.cfg.hil_rate_hz != PX4_HIL_RATE_HZ:
                why = (f": PX4 stalls at {self.cfg.hil_rate_hz} Hz HIL (its IMU_INTEG_RATE is {PX4_HIL_RATE_HZ} Hz "
                       f"in SITL); run the bridge with --hil-rate {PX4_HIL_RATE_HZ}")
            log.error("autopilot not answering on %s: no HIL_ACTUATOR_CONTROLS for %.1f s (sim held at %.3f s)%s",
                      self.ep.link.url, waited, self.t_us * 1e-6, why)
        if now - self._sent_wall >= self.cfg.resend_after_s and self._pending:
            for sensor in self._pending:
                self.ep.send_args(_HIL_SENSOR, *sensor)
            self._sent_wall = now

    def run(self, duration_s: float | None, speed: float = 0.0, give_up_after_s: float | None = None,
            should_stop=lambda: False, on_advance=None, realtime: bool = False) -> None:
        """Process mode: the bridge alone in its process, the autopilot across a real link.
        `realtime`: free-running against the wall clock, as a real board in HITL needs (it runs on
        its own clock): every exchange at its wall time, the latest controls used, never waiting
        for an answer; an exchange sent more than one period after its time is late
        (`late_exchanges`, `worst_late_s`)."""
        if realtime:
            self._run_realtime(duration_s, should_stop, on_advance)
            return
        period_s = 1.0 / self.cfg.hil_rate_hz
        t0_sim_us = self.t_us
        end_us = None if duration_s is None else int(duration_s * 1e6)
        if not self._await_peer(should_stop, give_up_after_s):
            return
        t0_wall = time.monotonic()
        while (end_us is None or self.t_us < end_us) and not should_stop():
            self.send_sensors()
            if self.lockstep is not False:
                deadline_boot = time.monotonic() + period_s
                while not self.collect():
                    paced = self.lockstep is None and self.peer_autopilot == mavlink.MAV_AUTOPILOT_PX4
                    if paced and time.monotonic() >= deadline_boot:
                        break     # PX4 booting on simulated time: pace at the HIL rate without waiting
                    wait_s = min(0.05, self.cfg.resend_after_s)
                    if paced:                          # no longer than this exchange's period
                        wait_s = min(wait_s, max(0.0, deadline_boot - time.monotonic()))
                    self.ep.wait(wait_s)
                    if not paced:
                        self.check_peer()
                        if (give_up_after_s is not None and self._silent_since_wall is not None
                                and time.monotonic() - self._silent_since_wall > give_up_after_s):
                            raise AutopilotSilent(f"autopilot on {self.ep.link.url} silent for {give_up_after_s:.0f} s")
                    if should_stop():
                        return
            else:
                self.collect()
            if on_advance is not None:
                on_advance(self)
            self.advance()
            # booting or free-running autopilots run against the wall clock; lockstep at `speed`
            pace = speed if self.lockstep else 1.0
            if pace > 0:
                target = t0_wall + (self.t_us - t0_sim_us) * 1e-6 / pace    # absolute schedule
                delay = target - time.monotonic()
                if delay > 0:
                    time.sleep(delay)

def _i16(v: float) -> int:
    return max(-32768, min(32767, round(float(v))))     # (float: NumPy's round is 4x slower, the same ints)


def _u16(v: float) -> int:
    return max(0, min(65535, round(float(v))))
