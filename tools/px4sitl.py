"""PX4 SITL on the other end of `sfly bridge`: start both, fly a case as a GCS, measure it.

A PX4 build (PX4-Autopilot's `build/px4_sitl_default`, `make px4_sitl_default`) with our
airframe installed (`python -m airframes.px4 --install BUILD`) runs as PX4 SITL does:
`bin/px4 -d BUILD/etc` in a working folder of its own, PX4_SYS_AUTOSTART=22100 (and
SFLY_SENSORS=gps for the GPS parameters). Its simulator module connects to the bridge on TCP
4560 (`sfly bridge --autopilot tcpin:127.0.0.1:4560`, which then runs at PX4's 250 Hz); its GCS
link sends to UDP 14550, where `Px4Gcs` (pymavlink, a reader thread keeping the socket drained)
listens as QGroundControl would. Every wait is in PX4's time (its messages' time_boot_ms,
which is the bridge's simulation time) with a wall-clock bound, so a case measures the same
whether the lockstep runs at 7x or at 1x.

Ports are PX4's fixed ones (4560, 14550, 18570, ...): run one case at a time on a host, or each
in its own network namespace (`tests/test_px4.py` does).

Cases (`run_case`): hover-mocap, hover-gps (take off to 2.5 m, hover 35 s, land), mission (a
2 m square at 2.5 m as a MAVLink mission), rotor-px4 (hover; motor 1 stopped through PX4's
own failure injection, MAV_CMD_INJECT_FAILURE: its allocation leaves it out, CA_FAILURE_MODE
1), rotor-cut (hover; motor 1 cut in the bridge's physics, PX4 not told: its controller alone),
hover-mocap-serial (hover-mocap with the HIL link over a serial line: PX4's simulator link, TCP
4560, relayed to a virtual serial pair (tools.vserial.TcpSerialRelay) whose other end the bridge
opens at 921,600 baud, so PX4's bytes pass through our serial framing).
`rotor_ours` flies our FCU through the same hover and the same cut for comparison.
"""
from __future__ import annotations

import collections
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from common.errors import SflyError
from tools.procs import kill_all, stop

ROOT = Path(__file__).resolve().parent.parent
AUTOSTART = 22100
HOVER_M = 2.5
HOVER_S = 35.0
CUT_S = 30.0                      # simulation time of the motor cut (PX4 takes off at ~10 s)
CASES = ("hover-mocap", "hover-gps", "mission", "rotor-px4", "rotor-cut", "hover-mocap-serial")
SERIAL_BAUD = 921_600


class Px4Error(SflyError):
    """PX4 SITL missing, or a case that did not fly."""


def find_build(path) -> Path:
    """The PX4 SITL build folder `path` names, checked: one line saying what is missing."""
    if not path:
        raise Px4Error("no PX4 SITL build named: set PX4_SITL_DIR (or --px4) to PX4-Autopilot/build/px4_sitl_default")
    b = Path(path)
    if not (b / "bin" / "px4").is_file():
        raise Px4Error(f"{b}: no bin/px4 (not a PX4 SITL build: make px4_sitl_default in PX4-Autopilot)")
    if not any((b / "etc" / "init.d-posix" / "airframes").glob(f"{AUTOSTART}_*")):
        raise Px4Error(f"{b}: our airframe is not installed (python -m airframes.px4 --install {b})")
    return b


class Px4Gcs:
    """A GCS on PX4's GCS link (pymavlink)."""

    def __init__(self, url: str = "udpin:127.0.0.1:14550", sysid: int = 1):
        from pymavlink import mavutil
        self.M = mavutil.mavlink
        self.c = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        self.sysid = sysid
        self.last: dict = {}
        self.acks: collections.deque = collections.deque()
        self.texts: list[tuple[float, str]] = []
        self.reached: list[int] = []
        self.requests: collections.deque = collections.deque()
        self.t_s = 0.0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.c.recv_match(blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() != self.sysid:
                continue
            k = m.get_type()
            with self._lock:
                self.last[k] = m
                if hasattr(m, "time_boot_ms"):
                    self.t_s = max(self.t_s, m.time_boot_ms * 1e-3)
                if k == "COMMAND_ACK":
                    self.acks.append(m)
                elif k == "STATUSTEXT":
                    self.texts.append((self.t_s, m.text))
                elif k == "MISSION_ITEM_REACHED" and m.seq not in self.reached:
                    self.reached.append(m.seq)
                elif k in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
                    self.requests.append(m)

    def wait(self, pred, wall_s: float = 60.0) -> bool:
        t_end = time.monotonic() + wall_s
        while time.monotonic() < t_end:
            if pred():
                return True
            time.sleep(0.01)
        return False

    def sleep_sim(self, s: float, wall_s: float = 120.0) -> bool:
        t0 = self.t_s
        return self.wait(lambda: self.t_s >= t0 + s, wall_s)

    def until_sim(self, t_s: float, wall_s: float = 120.0) -> bool:
        return self.wait(lambda: self.t_s >= t_s, wall_s)

    def command(self, cmd: int, *params, tries: int = 5):
        """COMMAND_LONG to the autopilot, re-sent (confirmation counting up) until its COMMAND_ACK:
        the ACK's result, or None."""
        p = list(params) + [0.0] * (7 - len(params))
        for i in range(tries):
            self.acks.clear()
            self.c.mav.command_long_send(self.sysid, 1, cmd, i, *p)
            if self.wait(lambda: any(a.command == cmd for a in list(self.acks)), 1.0):
                return next(a.result for a in list(self.acks) if a.command == cmd)
        return None

    def set_origin(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> None:
        """SET_GPS_GLOBAL_ORIGIN: PX4's EKF origin, without which a vehicle on motion capture
        alone has no global position (and PX4's Hold and mission modes refuse)."""
        self.c.mav.set_gps_global_origin_send(self.sysid, int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)),
                                              int(round(alt_amsl_m * 1000)), 0)   # deg -> 1e7 deg, m -> mm

    def arm(self, wall_s: float = 60.0) -> float:
        """Arms (retrying while PX4's preflight checks still fail); PX4's time when it did."""
        t_end = time.monotonic() + wall_s
        while time.monotonic() < t_end:
            if self.command(self.M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == self.M.MAV_RESULT_ACCEPTED:
                return self.t_s
            self.sleep_sim(1.0, 10.0)
        raise Px4Error(f"PX4 did not arm: {self.texts[-1][1] if self.texts else 'no STATUSTEXT'}")

    def takeoff(self, rel_alt_m: float) -> None:
        gp = self.last.get("GLOBAL_POSITION_INT")
        if gp is None:
            raise Px4Error("PX4 sends no GLOBAL_POSITION_INT: no position to take off from")
        amsl = (gp.alt - gp.relative_alt) * 1e-3 + rel_alt_m        # mm -> m
        r = self.command(self.M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, amsl)
        if r != self.M.MAV_RESULT_ACCEPTED:
            raise Px4Error(f"PX4 refused the take-off (MAV_RESULT {r})")

    def upload_mission(self, items, wall_s: float = 30.0) -> None:
        """The mission micro-service as a GCS runs it: MISSION_COUNT, an item per request, the ACK."""
        M = self.M
        self.requests.clear()
        t_end = time.monotonic() + wall_s
        self.c.mav.mission_count_send(self.sysid, 1, len(items), 0)
        sent_count = time.monotonic()
        while time.monotonic() < t_end:
            while self.requests:
                m = self.requests.popleft()
                if m.get_type() == "MISSION_ACK":
                    if m.type != M.MAV_MISSION_ACCEPTED:
                        raise Px4Error(f"PX4 refused the mission (MAV_MISSION_RESULT {m.type})")
                    return
                seq = m.seq
                lat, lon, alt = items[seq]
                self.c.mav.mission_item_int_send(self.sysid, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                 M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.3, 0.0, math.nan,
                                                 int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt), 0)
            if time.monotonic() - sent_count > 2.0 and not self.reached and not self.requests:
                self.c.mav.mission_count_send(self.sysid, 1, len(items), 0)
                sent_count = time.monotonic()
            time.sleep(0.01)
        raise Px4Error("PX4 did not take the mission (no MISSION_ACK)")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.c.close()


def _scenario_text(case: str) -> str:
    lines = []
    if case == "hover-gps":
        lines += ["[sensors]", "gps = true", "mocap = false"]
    if case == "rotor-cut":
        lines += ["[[failures]]", f"t_s = {CUT_S}", "motor = 1", 'type = "off"']
    return "\n".join(lines) + "\n"


def run_case(build, out, case: str, *, speed: float = 0.0, duration_s: float = 90.0) -> dict:
    """Bridge + PX4 + GCS for one case into `out` (bridge/ with groundtruth.tum and hil.tlog,
    px4/ PX4's working folder with its log); the case's figures."""
    if case not in CASES:
        raise Px4Error(f"case {case!r}: unknown (known: {', '.join(CASES)})")
    from common.config import Origin
    b = find_build(build)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    serial = case.endswith("-serial")
    relay = None
    case = case.removesuffix("-serial")
    scen = out / "scenario.toml"
    scen.write_text(_scenario_text(case))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if serial:
        from tools.vserial import TcpSerialRelay
        relay = TcpSerialRelay("127.0.0.1", 4560).start()
        hil = f"serial:{relay.path}:{SERIAL_BAUD}"
    else:
        hil = "tcpin:127.0.0.1:4560"
    bridge_cmd = [sys.executable, "-m", "tools.cli", "-v", "bridge", "--autopilot", hil,
                  "--scenario", str(scen), "--duration", str(duration_s), "--speed", str(speed),
                  "--out", str(out / "bridge")]
    procs = []
    logs = [open(out / "bridge.log", "w"), open(out / "px4.log", "w")]
    gcs = None
    try:
        procs.append(subprocess.Popen(bridge_cmd, cwd=ROOT, env=env, stdout=logs[0], stderr=subprocess.STDOUT))
        t_end = time.monotonic() + 30.0
        ready = (lambda: relay.pair.clients_open[0]) if serial else \
            (lambda: "listening on" in (out / "bridge.log").read_text())
        while not ready() and time.monotonic() < t_end:
            if procs[0].poll() is not None:
                last = (out / "bridge.log").read_text().strip().splitlines()
                raise Px4Error(f"the bridge did not start: {last[-1] if last else 'no output'}")
            time.sleep(0.05)
        work = out / "px4"
        work.mkdir(exist_ok=True)
        penv = dict(env, PX4_SYS_AUTOSTART=str(AUTOSTART))
        if case == "hover-gps":
            penv["SFLY_SENSORS"] = "gps"
        procs.append(subprocess.Popen([str(b / "bin" / "px4"), "-d", str(b / "etc")], cwd=work, env=penv,
                                      stdout=logs[1], stderr=subprocess.STDOUT))
        gcs = Px4Gcs()
        if not gcs.wait(lambda: "HEARTBEAT" in gcs.last, 60.0):
            raise Px4Error(f"no HEARTBEAT from PX4 on UDP 14550 (see {out / 'px4.log'})")
        o = Origin()
        if case != "hover-gps":
            gcs.set_origin(o.lat_deg, o.lon_deg, o.alt_amsl_m)
        gcs.wait(lambda: "GLOBAL_POSITION_INT" in gcs.last and gcs.t_s > 5.0, 60.0)
        gcs.sleep_sim(3.0)
        t_arm = gcs.arm()
        gcs.takeoff(HOVER_M)
        t_up = gcs.t_s
        res = {"case": case + ("-serial" if serial else ""), "armed_s": t_arm, "takeoff_s": t_up}
        if case == "mission":
            gcs.sleep_sim(10.0)
            gp = gcs.last["GLOBAL_POSITION_INT"]
            lat0, lon0 = gp.lat * 1e-7, gp.lon * 1e-7
            square = [(2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 0.0)]
            r_e = 6371000.0
            items = [(lat0 + math.degrees(n / r_e), lon0 + math.degrees(e / (r_e * math.cos(math.radians(lat0)))),
                      HOVER_M) for n, e in square]
            gcs.upload_mission(items)
            if gcs.command(gcs.M.MAV_CMD_MISSION_START, 0, len(items) - 1) != gcs.M.MAV_RESULT_ACCEPTED:
                raise Px4Error("PX4 refused MISSION_START")
            t_start = gcs.t_s
            gcs.wait(lambda: (len(items) - 1) in gcs.reached, 120.0)
            res.update(mission_start_s=t_start, reached=list(gcs.reached), mission_end_s=gcs.t_s,
                       square_ne_m=square)
            gcs.sleep_sim(3.0)
        elif case == "rotor-px4":
            gcs.until_sim(CUT_S)
            r = gcs.command(gcs.M.MAV_CMD_INJECT_FAILURE, gcs.M.FAILURE_UNIT_SYSTEM_MOTOR, gcs.M.FAILURE_TYPE_OFF, 1)
            res.update(cut_s=gcs.t_s, inject_result=r)
            gcs.sleep_sim(15.0)
        elif case == "rotor-cut":
            gcs.until_sim(CUT_S + 15.0)
            res.update(cut_s=CUT_S)
        else:
            gcs.sleep_sim(HOVER_S)
        res["land_s"] = gcs.t_s
        gcs.command(gcs.M.MAV_CMD_NAV_LAND)
        gcs.sleep_sim(8.0)
        res["texts"] = [t for _, t in gcs.texts][-20:]
        stop(procs[0], signal.SIGTERM, 60.0)   # the bridge first (SIGTERM: it closes its run folder), then PX4
        stop(procs[1], signal.SIGTERM, 30.0)
    finally:
        if gcs is not None:
            gcs.close()
        kill_all(procs)
        for f in logs:
            f.close()
        if relay is not None:
            res_relay = {"relay_tcp_to_serial_bytes": relay.tcp_to_serial_bytes,
                         "relay_serial_to_tcp_bytes": relay.serial_to_tcp_bytes,
                         "relay_dropped_bytes": relay.dropped_bytes}
            relay.stop()
    if relay is not None:
        res.update(res_relay)
        res.update(_bridge_link_counts(out / "bridge.log"))
    res.update(figures(case, out / "bridge" / "groundtruth.tum", res))
    if "cut_s" in res:
        res.update(motor_commands(out / "bridge" / "hil.tlog", res["cut_s"]))
    if case == "hover-gps":
        res["gps_xy_rms_m"] = gps_error(out / "bridge" / "hil.tlog", out / "bridge" / "groundtruth.tum",
                                        res["takeoff_s"] + 8.0, res["land_s"])
    (out / "result.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


def figures(case: str, truth_path: Path, res: dict) -> dict:
    """From the bridge's ground truth: the hover's height and horizontal error (RMS, from 8 s
    after the take-off command to the landing command, the cut's cases up to the cut), the
    mission's passes by its corners, the cut's worst tilt and height loss."""
    from common.rotations import quat_to_euler
    from tools.recorder import read_tum
    d = read_tum(truth_path)
    t, p = d[:, 0], d[:, 1:4]
    p0 = p[0]
    up = -(p[:, 2] - p0[2])
    out: dict = {"max_height_m": float(up.max())}
    t0 = res["takeoff_s"] + 8.0
    t1 = res.get("cut_s", res.get("mission_start_s", res["land_s"]))
    sel = (t >= t0) & (t <= t1)
    if sel.any():
        out["hover_height_rms_m"] = float(np.sqrt(np.mean((up[sel] - HOVER_M) ** 2)))
        out["hover_xy_rms_m"] = float(np.sqrt(np.mean(np.sum((p[sel, :2] - p0[:2]) ** 2, axis=1))))
    if case == "mission":
        sel = t >= res["mission_start_s"]
        out["corner_miss_m"] = [float(np.min(np.linalg.norm(p[sel, :2] - p0[:2] - np.array(c), axis=1)))
                                for c in res["square_ne_m"]]
        out["mission_s"] = res["mission_end_s"] - res["mission_start_s"]
    if "cut_s" in res:
        after = (t >= res["cut_s"]) & (t <= res["land_s"])
        rpy = np.degrees(np.array([quat_to_euler(q) for q in d[after, 4:8]]))
        out["worst_tilt_deg"] = float(np.abs(rpy[:, :2]).max())
        out["height_loss_m"] = float(HOVER_M - up[after].min())
        out["xy_drift_m"] = float(np.linalg.norm(p[after][-1, :2] - p[t <= res["cut_s"]][-1, :2]))
        out["airborne_at_land_s"] = bool(up[after][-1] > 1.0)
    return out


def _bridge_link_counts(log: Path) -> dict:
    """The HIL link's counters from the bridge's summary line (its MavEndpoint's stats)."""
    import re
    m = re.search(r"HIL link (\{.*\})", log.read_text())
    if m is None:
        return {}
    d = json.loads(m.group(1))
    return {f"hil_{k}": v for k, v in d.items() if isinstance(v, int)}


def gps_error(tlog: Path, truth_path: Path, t0: float, t1: float) -> float:
    """The horizontal RMS error of the bridge's own HIL_GPS against the truth over [t0, t1]: the
    floor of a GPS hover (PX4 follows its receiver)."""
    from pymavlink import mavutil
    from bridge.hil import GPS_EPOCH_US
    from common.config import Origin
    from tools.recorder import read_tum
    o = Origin()
    r_e = 6378137.0
    truth = read_tum(truth_path)
    m = mavutil.mavlink_connection(str(tlog))
    err = []
    while True:
        g = m.recv_match(type="HIL_GPS")
        if g is None:
            break
        t = (g.time_usec - GPS_EPOCH_US) * 1e-6
        if not t0 <= t <= t1:
            continue
        n = math.radians(g.lat * 1e-7 - o.lat_deg) * r_e
        e = math.radians(g.lon * 1e-7 - o.lon_deg) * r_e * math.cos(math.radians(o.lat_deg))
        err.append(math.hypot(n - np.interp(t, truth[:, 0], truth[:, 1]), e - np.interp(t, truth[:, 0], truth[:, 2])))
    m.close()
    return float(np.sqrt(np.mean(np.square(err)))) if err else float("nan")


def motor_commands(tlog: Path, cut_s: float) -> dict:
    """Motor 1's command in PX4's HIL_ACTUATOR_CONTROLS (the bridge's hil.tlog): its mean over the
    second before the cut, its largest from 0.1 s after it."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(str(tlog))
    before, after = [], []
    while True:
        msg = m.recv_match(type="HIL_ACTUATOR_CONTROLS")
        if msg is None:
            break
        t = msg.time_usec * 1e-6
        if cut_s - 1.0 <= t < cut_s:
            before.append(msg.controls[0])
        elif t >= cut_s + 0.1:
            after.append(msg.controls[0])
    m.close()
    return {"motor1_before_cut": float(np.mean(before)) if before else float("nan"),
            "motor1_after_cut_max": float(max(after)) if after else float("nan")}


def rotor_ours(seed: int = 1) -> dict:
    """Our FCU through the same hover (take-off to 2.5 m at 10.3 s, as PX4 does) and the same cut
    (motor 1 at CUT_S, in the physics), in one process; the same figures."""
    import dataclasses
    from common.config import FailureStep, PlanStep, Scenario
    from tools.recorder import write_tum
    from tools.sim import Simulation
    import tempfile
    land = CUT_S + 15.0
    sc = dataclasses.replace(Scenario(), seed=seed, plan=(PlanStep(10.0, "arm"), PlanStep(10.3, "takeoff", HOVER_M),
                                                          PlanStep(land, "land")),
                             failures=(FailureStep(CUT_S, 1, "off"),))
    sim = Simulation(sc, gcs_url=None, speed=0)
    sim.run(land + 1.0)
    truth = sim.vehicles[0].record.truth_array()
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "truth.tum"
        write_tum(f, truth)
        res = {"case": "rotor-ours", "takeoff_s": 10.3, "cut_s": CUT_S, "land_s": land}
        res.update(figures("rotor-ours", f, res))
    return res
