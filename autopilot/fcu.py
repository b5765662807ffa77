"""The emulated AscTec flight control unit: LLP (1 kHz attitude fusion, attitude and rate
control, mixer) driven by HIL_SENSOR over the simulator link, and HLP (commander,
position hold, telemetry, commands) on the vehicle links.

Time comes from HIL_SENSOR.time_usec only: the FCU never reads the wall clock for
control. Each HIL_SENSOR advances the LLP by as many 1 kHz ticks as its time step
holds (four at PX4's 250 Hz exchange, one at 1 kHz), and is answered by one
HIL_ACTUATOR_CONTROLS stamped with the same time, flagged lockstep.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import development as mavlink

from airframes.spec import Airframe
from autopilot.attitude import AttitudeController
from autopilot.attitude_estimator import AttitudeEstimator
from autopilot.battery import BatteryModel
from autopilot.commander import Commander, CommandRefused, NavInputs
from autopilot.mixer import Mixer
from autopilot.modes import FlightMode
from autopilot.position import PositionController, PositionSetpoint
from autopilot.position_estimator import PositionEstimator
from autopilot.telemetry import LinkStreams
from common import geodesy
from common.config import Origin
from common.mavlink_io import MavEndpoint
from common.rotations import quat_to_euler, rotate_f

log = logging.getLogger(__name__)

# HIL_SENSOR.fields_updated bits (PX4 simulator_mavlink)
ACCEL_BITS, GYRO_BITS, MAG_BITS = 0x7, 0x38, 0x1C0
BARO_BITS = 0x200 | 0x800 | 0x1000
FORCE_ARM_MAGIC = 21196          # MAV_CMD_COMPONENT_ARM_DISARM param2: force
MOCAP_SIGMA_M = 0.002
MOCAP_MAX_AGE_S = 0.3

SENSORS_BASE = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
                | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)


@dataclass(frozen=True)
class FcuConfig:
    sysid: int = 1
    compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    llp_rate_hz: int = 1000          # paper: LLP attitude loop at 1 kHz
    hlp_rate_hz: int = 250           # position control and commander
    home: Origin = field(default_factory=Origin)   # geodetic point of local NED (0, 0, 0)
    sim_timeout_s: float = 1.0       # report a silent simulator after this much wall time


class Fcu:
    def __init__(self, airframe: Airframe, cfg: FcuConfig, sim: MavEndpoint, links: list[MavEndpoint]):
        if cfg.llp_rate_hz % cfg.hlp_rate_hz:
            raise ValueError(f"hlp_rate_hz {cfg.hlp_rate_hz} must divide llp_rate_hz {cfg.llp_rate_hz}")
        self.airframe = airframe
        self.cfg = cfg
        self.sim = sim
        self.links = list(links)
        self.att_est = AttitudeEstimator()
        self.pos_est = PositionEstimator()
        self.att_ctl = AttitudeController((airframe.ixx_kgm2, airframe.iyy_kgm2, airframe.izz_kgm2))
        self.pos_ctl = PositionController(airframe.mass_kg, airframe.thrust_max_total_n)
        self.mixer = Mixer(airframe)
        self.commander = Commander()
        self.battery = BatteryModel(airframe.battery)
        self.streams = [self._streams_for(ep) for ep in self.links]
        self.t_us = -1                   # time of the last HIL_SENSOR
        self._tick_us = 1_000_000 // cfg.llp_rate_hz
        self._hlp_every_ticks = cfg.llp_rate_hz // cfg.hlp_rate_hz
        self._tick = 0
        self._gyro = (0.0, 0.0, 0.0)
        self._accel = (0.0, 0.0, -9.80665)
        self._mag = None
        self._baro = (0.0, 0.0, 0.0)
        self._q_sp = (1.0, 0.0, 0.0, 0.0)
        self._thrust_n = 0.0
        self.motor_cmd = [0.0] * len(airframe.rotors)
        self._last_sim_wall = time.monotonic()
        self._sim_silent_reported = False
        self._greeted_sim = False
        self.hil_sensor_count = 0
        self._home_alt_amsl_m = cfg.home.alt_amsl_m
        self._mocap_t_us = -10**12

    def add_link(self, ep: MavEndpoint) -> None:
        self.links.append(ep)
        self.streams.append(self._streams_for(ep))

    # ------------------------------------------------------------------ I/O
    def spin(self) -> int:
        """Handle everything that has arrived on every link; returns HIL_SENSOR messages handled."""
        if not self._greeted_sim:
            self._greet_sim()
        handled = 0
        for msg in self.sim.receive():
            kind = msg.get_type()
            if kind == "HIL_SENSOR":
                self._on_hil_sensor(msg)
                handled += 1
            elif kind == "ODOMETRY":
                self._on_odometry(msg)
            elif kind == "HIL_GPS":
                self._on_gps(msg)
        if handled:
            self._last_sim_wall = time.monotonic()
            if self._sim_silent_reported:
                log.warning("simulator on %s answering again", self.sim.link.url)
                self._sim_silent_reported = False
        for ep in self.links:
            for msg in ep.receive():
                self._on_vehicle_message(ep, msg)
        return handled

    def check_sim_alive(self) -> bool:
        """Multi-process mode: report once when the simulator has gone quiet."""
        silent_s = time.monotonic() - self._last_sim_wall
        if silent_s > self.cfg.sim_timeout_s and not self._sim_silent_reported:
            log.error("simulator not answering on %s: no HIL_SENSOR for %.1f s", self.sim.link.url, silent_s)
            self._sim_silent_reported = True
        return not self._sim_silent_reported

    def _greet_sim(self) -> None:
        """As PX4 does on connecting: one HEARTBEAT and a request for ground truth at 200 Hz."""
        m = self.sim.mav
        self.sim.send(m.heartbeat_encode(mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0,
                                         mavlink.MAV_STATE_BOOT))
        self.sim.send(m.command_long_encode(0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 5000, 0, 0, 0, 0, 0))
        self._greeted_sim = True

    # ------------------------------------------------------------------ LLP
    def _on_hil_sensor(self, msg) -> None:
        self.hil_sensor_count += 1
        bits = msg.fields_updated
        if bits & GYRO_BITS:
            self._gyro = (msg.xgyro, msg.ygyro, msg.zgyro)
        if bits & ACCEL_BITS:
            self._accel = (msg.xacc, msg.yacc, msg.zacc)
        if bits & MAG_BITS == MAG_BITS:
            self._mag = (msg.xmag, msg.ymag, msg.zmag)
            self.att_est.set_magnetometer(self._mag)
        if bits & BARO_BITS == BARO_BITS:
            self._baro = (msg.abs_pressure, msg.pressure_alt, msg.temperature)
        if self.t_us < 0:
            n_ticks = 1
        else:
            n_ticks = max(1, (msg.time_usec - self.t_us) // self._tick_us)
        self.t_us = msg.time_usec
        dt = self._tick_us * 1e-6
        for _ in range(n_ticks):
            self._llp_tick(dt)
        self._send_controls()
        for s in self.streams:
            s.service(self.t_us)
        self._flush_events()

    def _llp_tick(self, dt: float) -> None:
        self._tick += 1
        est = self.att_est
        est.update(self._gyro, self._accel, dt)
        self.pos_est.predict(est.q, self._accel, dt)
        if self._tick % self._hlp_every_ticks == 0:
            self._hlp_step(dt * self._hlp_every_ticks)
        n = len(self.motor_cmd)
        if not self.commander.armed:
            self.att_ctl.reset()
            self.motor_cmd = [0.0] * n
            return
        if self.commander.landed:
            # armed on the ground: motors at idle, no integration
            self.att_ctl.reset()
            self.motor_cmd = [math.sqrt(self.mixer.f_min_n / self.mixer.f_max_n)] * n
            self._thrust_n = self.mixer.f_min_n * n
            return
        rate_sp = self.att_ctl.attitude_to_rate(est.q, self._q_sp)
        mx, my, mz = self.att_ctl.rate_to_torque(rate_sp, est.omega_frd_rps, dt)
        alloc = self.mixer.allocate(mx, my, mz, self._thrust_n)
        self.motor_cmd = alloc.command.tolist()

    def _hlp_step(self, dt: float) -> None:
        nav = self._nav_inputs()
        self.commander.update(nav, dt)
        self.battery.update(self._thrust_n if self.commander.armed else 0.0, dt)
        sp = self.commander.setpoint
        if self.commander.armed and not self.commander.landed and sp is not None:
            self._q_sp, self._thrust_n = self.pos_ctl.update(sp, self.pos_est.p_ned_m, self.pos_est.v_ned_mps, dt)
        else:
            self.pos_ctl.reset()
            self._q_sp = self.att_est.q

    def _nav_inputs(self) -> NavInputs:
        return NavInputs(
            p_ned_m=self.pos_est.p_ned_m,
            v_ned_mps=self.pos_est.v_ned_mps,
            yaw_rad=quat_to_euler(self.att_est.q)[2],
            thrust_fraction=self._thrust_n / self.airframe.thrust_max_total_n,
            hover_fraction=self.airframe.hover_thrust_fraction,
            estimator_ok=self.estimator_ok,
        )

    @property
    def estimator_ok(self) -> bool:
        return self.att_est.initialised and self.pos_est.valid and self.pos_est.age_s < MOCAP_MAX_AGE_S

    def _send_controls(self) -> None:
        controls = [0.0] * 16
        for i, u in enumerate(self.motor_cmd):
            controls[i] = float(u)
        armed = self.commander.armed
        mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        self.sim.send(self.sim.mav.hil_actuator_controls_encode(self.t_us, controls, mode, 1))   # flags 1 = lockstep

    # ------------------------------------------------------------------ external position
    def _on_odometry(self, msg) -> None:
        if msg.frame_id not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
            return
        if math.isnan(msg.x):
            return
        self.pos_est.update_position((msg.x, msg.y, msg.z), MOCAP_SIGMA_M)
        self._mocap_t_us = self.t_us
        if not math.isnan(msg.q[0]):
            self.att_est.set_external(tuple(msg.q))

    def _on_gps(self, msg) -> None:
        if msg.fix_type < 3 or self.t_us - self._mocap_t_us < MOCAP_MAX_AGE_S * 1e6:
            return   # motion capture, when present, is the better position source
        h = self.cfg.home
        p = geodesy.geodetic_to_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, h.lat_deg, h.lon_deg, h.alt_amsl_m)
        self.pos_est.update_position(tuple(float(v) for v in p), max(0.3, msg.eph * 0.01))   # cm -> m

    # ------------------------------------------------------------------ HLP: commands
    def _on_vehicle_message(self, ep: MavEndpoint, msg) -> None:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system not in (0, self.cfg.sysid):
                return
            if msg.target_component not in (0, self.cfg.compid):
                return
            self._on_command(ep, msg, kind == "COMMAND_INT")

    def _on_command(self, ep: MavEndpoint, msg, is_int: bool) -> None:
        cmd = msg.command
        result = mavlink.MAV_RESULT_ACCEPTED
        nav = self._nav_inputs()
        try:
            if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                force = int(round(msg.param2)) == FORCE_ARM_MAGIC
                if msg.param1 >= 0.5:
                    self.commander.arm(nav, force=force)
                else:
                    self.commander.disarm(force=force)
            elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
                alt_amsl = msg.z if is_int else msg.param7        # param7: altitude AMSL, as PX4 reads it
                height = math.nan if math.isnan(alt_amsl) else alt_amsl - self._home_alt_amsl_m
                self.commander.takeoff(nav, height)
            elif cmd == mavlink.MAV_CMD_NAV_LAND:
                self.commander.land(nav)
            else:
                result = mavlink.MAV_RESULT_UNSUPPORTED
        except CommandRefused as exc:
            result = mavlink.MAV_RESULT_DENIED
            self.commander.events.append(str(exc))
            log.info("vehicle %d: %s", self.cfg.sysid, exc)
        ep.send(ep.mav.command_ack_encode(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        self._flush_events()

    def _flush_events(self) -> None:
        events = self.commander.events
        if not events:
            return
        for text in events:
            sev = mavlink.MAV_SEVERITY_WARNING if "denied" in text or "Auto-disarm" in text else mavlink.MAV_SEVERITY_INFO
            for ep in self.links:
                ep.send(ep.mav.statustext_encode(sev, text.encode()[:50]))
        events.clear()

    # ------------------------------------------------------------------ HLP: telemetry
    def _streams_for(self, ep: MavEndpoint) -> LinkStreams:
        return LinkStreams(ep, {
            "HEARTBEAT": lambda: self._heartbeat(ep),
            "SYS_STATUS": lambda: self._sys_status(ep),
            "EXTENDED_SYS_STATE": lambda: ep.mav.extended_sys_state_encode(
                mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state()),
            "ATTITUDE": lambda: self._attitude(ep),
            "LOCAL_POSITION_NED": lambda: self._local_position(ep),
            "GLOBAL_POSITION_INT": lambda: self._global_position(ep),
            "HOME_POSITION": lambda: self._home_position(ep),
            "HIGHRES_IMU": lambda: self._highres_imu(ep),
            "BATTERY_STATUS": lambda: self._battery_status(ep),
            "POSITION_TARGET_LOCAL_NED": lambda: self._position_target(ep),
        })

    @property
    def time_boot_ms(self) -> int:
        return max(0, self.t_us) // 1000

    def _heartbeat(self, ep):
        c = self.commander
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED)
        if c.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if c.armed else mavlink.MAV_STATE_STANDBY
        return ep.mav.heartbeat_encode(mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_AUTOPILOT_GENERIC, base,
                                       c.mode.custom_mode, state)

    def _landed_state(self) -> int:
        c = self.commander
        if not c.armed or c.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if c.mode is FlightMode.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if c.mode is FlightMode.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _sys_status(self, ep):
        health = SENSORS_BASE if self.estimator_ok else SENSORS_BASE & ~mavlink.MAV_SYS_STATUS_AHRS
        b = self.battery
        return ep.mav.sys_status_encode(
            SENSORS_BASE, SENSORS_BASE, health, 250,
            int(b.voltage_v * 1000), int(b.current_a * 100), int(round(b.remaining * 100)),   # V -> mV, A -> cA
            0, 0, 0, 0, 0, 0)

    def _attitude(self, ep):
        r, p, y = quat_to_euler(self.att_est.q)
        w = self.att_est.omega_frd_rps
        return ep.mav.attitude_encode(self.time_boot_ms, r, p, y, w[0], w[1], w[2])

    def _local_position(self, ep):
        if not self.pos_est.valid:
            return None
        p, v = self.pos_est.p_ned_m, self.pos_est.v_ned_mps
        return ep.mav.local_position_ned_encode(self.time_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])

    def _global_position(self, ep):
        if not self.pos_est.valid:
            return None
        h = self.cfg.home
        p, v = self.pos_est.p_ned_m, self.pos_est.v_ned_mps
        lat, lon, alt = geodesy.ned_to_geodetic(p, h.lat_deg, h.lon_deg, h.alt_amsl_m)
        hdg = math.degrees(quat_to_euler(self.att_est.q)[2]) % 360.0
        return ep.mav.global_position_int_encode(
            self.time_boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),   # deg -> 1e7 deg, m -> mm
            int(round(-p[2] * 1000)), int(round(v[0] * 100)), int(round(v[1] * 100)), int(round(v[2] * 100)),  # m/s -> cm/s
            int(round(hdg * 100)) % 36000)                                                            # deg -> cdeg

    def _home_position(self, ep):
        h = self.cfg.home
        return ep.mav.home_position_encode(int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)),
                                           int(round(h.alt_amsl_m * 1000)), 0.0, 0.0, 0.0,
                                           [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.t_us)

    def _highres_imu(self, ep):
        g, a = self._gyro, self._accel
        m = self._mag or (0.0, 0.0, 0.0)
        pa, palt, temp = self._baro
        return ep.mav.highres_imu_encode(self.t_us, a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
                                         pa, 0.0, palt, temp, 0x1FFF, 0)

    def _battery_status(self, ep):
        b = self.battery
        cells = [65535] * 10
        per_cell_mv = int(b.voltage_v * 1000 / b.spec.cells)
        for i in range(b.spec.cells):
            cells[i] = per_cell_mv
        return ep.mav.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,   # 25.00 degC in cdegC
            cells, int(b.current_a * 100), int(b.consumed_mah), -1, int(round(b.remaining * 100)))

    def _position_target(self, ep):
        sp = self.commander.setpoint
        if sp is None:
            return None
        p, v = sp.p_ned_m, sp.v_ff_ned_mps
        return ep.mav.position_target_local_ned_encode(
            self.time_boot_ms, mavlink.MAV_FRAME_LOCAL_NED, 0x1C0 | 0x800,   # accel and yaw rate ignored
            p[0], p[1], p[2], v[0], v[1], v[2], 0.0, 0.0, 0.0, sp.yaw_rad, 0.0)
