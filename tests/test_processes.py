"""Bridge and autopilot as separate OS processes over real links, and the command line's errors."""
import math
import os
import queue
import subprocess
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil

from conftest import ROOT, SFLY, pymavlink_peer
from tools.recorder import read_tum

ENV = dict(os.environ, PYTHONUNBUFFERED="1")


class Proc:
    """A child process whose stderr lines are collected by a thread (never a blocking read in the test)."""

    def __init__(self, args, **kw):
        self.p = subprocess.Popen(SFLY + args, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, **kw)
        self.lines: "queue.Queue[tuple[float, str]]" = queue.Queue()
        self.stderr: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.p.stderr:
            self.stderr.append(line)
            self.lines.put((time.monotonic(), line))

    def wait_line(self, text: str, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                t, line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            if text in line:
                return t, line
        return None

    def stop(self):
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=5)


@pytest.fixture
def vserial():
    p = subprocess.Popen(SFLY + ["vserial"], cwd=ROOT, env=ENV, stdout=subprocess.PIPE, text=True)
    try:
        paths = [p.stdout.readline().strip(), p.stdout.readline().strip()]
        assert all(os.path.exists(x) for x in paths), paths
        yield paths
    finally:
        p.terminate()
        p.wait(timeout=10)


def fly_with_pymavlink(gcs, hover_until_s: float, timeout_s: float = 120.0) -> dict:
    """Arm, take off to 2 m, hold until the vehicle's clock reads hover_until_s, land, see it disarm."""
    deadline = time.monotonic() + timeout_s
    hb = gcs.wait_heartbeat(timeout=30)
    assert hb is not None and hb.type == mavutil.mavlink.MAV_TYPE_HEXAROTOR
    home = gcs.recv_match(type="HOME_POSITION", blocking=True, timeout=30)
    assert home is not None

    def command(cmd, *params):
        for _ in range(3):                         # retransmit like a GCS does
            gcs.mav.command_long_send(1, 1, cmd, 0, *params)
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
            if ack is not None and ack.command == cmd:
                return ack.result
        raise AssertionError(f"no COMMAND_ACK for {cmd}")

    assert gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=30) is not None
    assert command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0, 0, 0, 0, 0, 0) == 0
    nan = math.nan
    assert command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, home.altitude / 1000 + 2.0) == 0
    t_boot_s = 0.0
    while t_boot_s < hover_until_s and time.monotonic() < deadline:
        m = gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=2)
        if m is not None:
            t_boot_s = m.time_boot_ms / 1000
    assert t_boot_s >= hover_until_s
    assert command(mavutil.mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, nan, nan, nan, nan) == 0
    while time.monotonic() < deadline:
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
        if hb is not None and not hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
            return {"disarmed_at_wall": time.monotonic()}
    raise AssertionError("vehicle did not disarm after landing")


def test_hover_over_virtual_serial_at_921600_baud_in_two_processes(vserial, udp_port, tmp_path):
    a, b = vserial
    bridge = Proc(["bridge", "--autopilot", f"{a},921600", "--duration", "48",       # serial: 250 Hz by default
                   "--speed", "3", "--out", str(tmp_path)])
    autopilot = Proc(["autopilot", "--sim", f"{b},921600", "--gcs", f"udpout:127.0.0.1:{udp_port}"])
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}", source_system=255, source_component=190)
    try:
        fly_with_pymavlink(gcs, hover_until_s=40.0)
        assert bridge.p.wait(timeout=120) == 0, "".join(bridge.stderr)
    finally:
        gcs.close()
        bridge.stop()
        autopilot.stop()
    truth = read_tum(tmp_path / "groundtruth.tum")
    assert truth[-1, 3] == pytest.approx(-0.12, abs=0.02)                 # back on its gear
    # 30 s of hover at 2 m, after the climb has settled
    t_top = truth[np.argmax(truth[:, 3] < -1.95), 0]
    sel = (truth[:, 0] > t_top + 3.0) & (truth[:, 0] < t_top + 33.0)
    assert sel.sum() >= 2900
    p = truth[sel, 1:4]
    assert np.sqrt(np.mean((p[:, 2] + 2.0) ** 2)) < 0.05
    assert np.sqrt(np.mean(np.sum((p[:, :2] - p[0, :2]) ** 2, axis=1))) < 0.05
    tlog = mavutil.mavlink_connection(str(tmp_path / "hil.tlog"))
    m = tlog.recv_match(type="HIL_ACTUATOR_CONTROLS")
    assert m is not None and m.flags & 1                                   # lockstep
    t = []
    while len(t) < 3 and (m := tlog.recv_match()) is not None:
        if m.get_type() == "HIL_SENSOR":
            t.append(m.time_usec)
    assert t[2] - t[1] == t[1] - t[0] == 4000                               # PX4's 250 Hz on a serial line


def test_silent_autopilot_is_reported_within_a_second(tcp_port):
    bridge = Proc(["bridge", "--autopilot", f"tcpin:127.0.0.1:{tcp_port}", "--hil-rate", "250"])
    ap = None
    try:
        ap = pymavlink_peer(f"tcp:127.0.0.1:{tcp_port}")
        assert ap is not None
        answered, last_t = 0, 0
        while answered < 300:
            m = ap.recv_match(type="HIL_SENSOR", blocking=True, timeout=5)
            assert m is not None
            last_t = m.time_usec
            ap.mav.hil_actuator_controls_send(m.time_usec, [0.0] * 16, 1, 1)
            answered += 1
        went_silent = time.monotonic()
        got = bridge.wait_line("autopilot not answering", timeout_s=5)
        assert got is not None, "".join(bridge.stderr)
        assert got[0] - went_silent < 1.0, got[0] - went_silent
        # while silent the bridge holds the clock and re-sends the pending HIL_SENSOR: no invented commands
        held = [ap.recv_match(type="HIL_SENSOR", blocking=True, timeout=2) for _ in range(3)]
        assert all(h is not None for h in held)
        assert {h.time_usec for h in held[1:]} == {held[-1].time_usec}
        assert held[-1].time_usec <= last_t + 4000
        # and it resumes when the autopilot answers again
        ap.mav.hil_actuator_controls_send(held[-1].time_usec, [0.0] * 16, 1, 1)
        assert bridge.wait_line("answering again", timeout_s=5) is not None
        nxt = ap.recv_match(type="HIL_SENSOR", blocking=True, timeout=2)
        assert nxt.time_usec == held[-1].time_usec + 4000
        assert bridge.p.poll() is None                                     # still running, not crashed
    finally:
        if ap is not None:
            ap.close()
        bridge.stop()


def test_hil_rate_the_baud_rate_cannot_carry_is_refused(vserial):
    a, _ = vserial
    r = subprocess.run(SFLY + ["bridge", "--autopilot", f"{a},115200", "--hil-rate", "1000"], cwd=ROOT, env=ENV,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert "HIL rate 1000 Hz needs" in r.stderr and "115200 baud" in r.stderr


@pytest.mark.parametrize("args, scenario, message", [
    (["sim", "--gcs", "foo:1:2", "--duration", "1"], None, "unknown link URL 'foo:1:2'"),
    (["bridge", "--autopilot", "/dev/ttyNOPE9,921600"], None, "serial device /dev/ttyNOPE9 not found"),
    (["autopilot", "--sim", "tcp:127.0.0.1:notaport"], None, "notaport"),
    (["sim", "--duration", "1"], 'sede = 3\n', "unknown key 'sede'"),
    (["sim", "--duration", "1"], 'jsbsim_model = "BROKEN"\n', "JSBSim could not load the model"),
])
def test_bad_input_is_one_clear_line(tmp_path, args, scenario, message):
    if scenario is not None:
        broken = tmp_path / "broken.xml"
        broken.write_text("<fdm_config name='broken'><metrics>\n")
        path = tmp_path / "s.toml"
        path.write_text(scenario.replace("BROKEN", str(broken)))
        args = args + ["--scenario", str(path)]
    r = subprocess.run(SFLY + args, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1, r.stderr
    assert message in r.stderr


@pytest.mark.parametrize("kind", ["tcp", "udp"])
def test_lockstep_over_network_links(kind, tcp_port, udp_port, tmp_path):
    """Our autopilot and bridge as two processes over TCP (PX4's default) and UDP: every exchange answered."""
    port = tcp_port if kind == "tcp" else udp_port
    sim_side, fcu_side = ((f"tcpin:127.0.0.1:{port}", f"tcp:127.0.0.1:{port}") if kind == "tcp"
                          else (f"udpin:127.0.0.1:{port}", f"udpout:127.0.0.1:{port}"))
    bridge = Proc(["bridge", "--autopilot", sim_side, "--duration", "3", "--out", str(tmp_path)])
    autopilot = Proc(["autopilot", "--sim", fcu_side, "--gcs", "none"])
    try:
        # 3000 round trips between two processes: on a loaded machine each waits for a time slice
        assert bridge.p.wait(timeout=280) == 0, "".join(bridge.stderr)
    finally:
        bridge.stop()
        autopilot.stop()
    out = bridge.p.stdout.read()
    assert "3000 exchanges" in out, out
    log = mavutil.mavlink_connection(str(tmp_path / "hil.tlog"))
    sensors, answers = [], []
    while (m := log.recv_match(type=["HIL_ACTUATOR_CONTROLS", "HIL_SENSOR"])) is not None:
        if m.get_type() == "HIL_ACTUATOR_CONTROLS":
            assert m.flags & 1
            answers.append(m.time_usec)               # the FCU answers with the exchange's time
        else:
            sensors.append(m.time_usec)
    # booting exchanges before the FCU is up are paced, not awaited; from its first answer on,
    # every exchange is answered exactly once, and nothing else is
    assert len(sensors) == 3000 and answers and len(set(answers)) == len(answers)
    assert set(answers) <= set(sensors)
    assert [t for t in sensors if t >= min(answers)] == sorted(answers), (len(sensors), len(answers))


def test_sim_without_duration_runs_until_stopped(tmp_path):
    sim = Proc(["sim", "--out", str(tmp_path)])
    try:
        time.sleep(4.0)
        sim.p.terminate()
        assert sim.p.wait(timeout=30) == 0, "".join(sim.stderr)
    finally:
        sim.stop()
    assert "simulated" in sim.p.stdout.read()
    for name in ("config.json", "hil.tlog", "groundtruth.tum", "run.rrd"):
        assert (tmp_path / name).stat().st_size > 0, name


def test_sfly_params_export_and_import_against_a_live_vehicle(udp_port, tmp_path):
    sim = Proc(["sim", "--gcs", f"udpout:127.0.0.1:{udp_port}", "--state-root", str(tmp_path / "state")])
    try:
        out = tmp_path / "vehicle.params"
        r = subprocess.run(SFLY + ["params", "export", str(out), "--link", f"udpin:127.0.0.1:{udp_port}"],
                           cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        lines = [l for l in out.read_text().splitlines() if l and not l.startswith("#")]
        rows = {l.split("\t")[2]: l.split("\t") for l in lines}
        assert len(rows) >= 60 and rows["MPC_XY_VEL_MAX"][0] == "1" and rows["SYS_FAILURE_EN"][4] == "6"
        edited = [("\t".join(l.split("\t")[:3] + ["2.5"] + l.split("\t")[4:]) if "\tMPC_XY_CRUISE\t" in l else l)
                  for l in out.read_text().splitlines()]
        (tmp_path / "edited.params").write_text("\n".join(edited) + "\n")
        r = subprocess.run(SFLY + ["params", "import", str(tmp_path / "edited.params"), "--link",
                                   f"udpin:127.0.0.1:{udp_port}"], cwd=ROOT, env=ENV, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stderr
    finally:
        sim.stop()
    # persisted by the vehicle, read offline from its state file
    again = tmp_path / "again.params"
    r = subprocess.run(SFLY + ["params", "export", str(again), "--state", str(tmp_path / "state" / "vehicle1" /
                                                                              "params.json")],
                       cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    row = [l.split("\t") for l in again.read_text().splitlines() if "\tMPC_XY_CRUISE\t" in l][0]
    assert float(row[3]) == pytest.approx(2.5)


def test_mavproxy_connects_and_fetches_every_parameter(udp_port, tmp_path):
    """MAVProxy, unchanged, as a ground station: it sees the vehicle, its STATUSTEXT and all parameters."""
    import shutil
    import sys as _sys
    mavproxy = shutil.which("mavproxy.py", path=os.path.dirname(_sys.executable))
    if mavproxy is None:
        pytest.skip("MAVProxy not installed (pip install MAVProxy)")
    sim = Proc(["sim", "--gcs", f"udpout:127.0.0.1:{udp_port}", "--state-root", "none", "--duration", "120",
                "--fly-plan"])
    mp = subprocess.Popen([mavproxy, f"--master=udpin:127.0.0.1:{udp_port}", "--non-interactive", "--nowait",
                           "--cmd=param fetch"], cwd=tmp_path, env=ENV, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    lines: "queue.Queue[str]" = queue.Queue()
    threading.Thread(target=lambda: [lines.put(l) for l in mp.stdout], daemon=True).start()
    got, deadline = [], time.monotonic() + 60
    from autopilot.params import DEFINITIONS
    want = f"Received {len(DEFINITIONS)} parameters"
    try:
        while time.monotonic() < deadline and not any(want in l for l in got):
            try:
                got.append(lines.get(timeout=1))
            except queue.Empty:
                pass
    finally:
        mp.terminate()
        try:
            mp.wait(timeout=10)
        except subprocess.TimeoutExpired:
            mp.kill()
        sim.stop()
    text = "".join(got)
    assert want in text, text[-2000:]
    assert "Takeoff to 2.0 m" in text or "Armed" in text              # STATUSTEXT shown as "AP: ..."


def test_with_a_gcs_the_vehicle_waits_disarmed_until_the_gcs_arms_it(udp_port):
    """As PX4 SITL: `sfly sim --gcs URL` without a scenario plan flies nothing by itself (the
    built-in plan would arm at 1 s and take off at 1.5 s); a GCS (pymavlink) arms it."""
    from pymavlink import mavutil
    sim = Proc(["sim", "--gcs", f"udpout:127.0.0.1:{udp_port}", "--state-root", "none", "--duration", "60"])
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}", source_system=255)
    armed_bit = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    try:
        beats, deadline = [], time.monotonic() + 60
        while len(beats) < 4 and time.monotonic() < deadline:    # 4 s of simulated time at real speed
            m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if m is not None and m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
                beats.append(m.base_mode & armed_bit)
        assert len(beats) == 4 and not any(beats), beats
        ack, armed, deadline = None, False, time.monotonic() + 30
        while not (ack is not None and armed) and time.monotonic() < deadline:
            if ack is None:
                gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            m = gcs.recv_match(type=["COMMAND_ACK", "HEARTBEAT"], blocking=True, timeout=1.0)
            if m is None or m.get_srcSystem() != 1:
                continue
            if m.get_type() == "COMMAND_ACK" and m.command == mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                ack = m.result
            elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                armed |= bool(m.base_mode & armed_bit)
        assert ack == mavutil.mavlink.MAV_RESULT_ACCEPTED and armed, (ack, armed)
    finally:
        gcs.close()
        sim.stop()
    out = sim.p.stdout.read()
    assert "waiting for a GCS on udpout:127.0.0.1:" in out and "--fly-plan" in out, out


def test_an_autopilot_started_before_the_bridge_over_udp_still_meets_it(udp_port, tmp_path):
    """Over UDP the autopilot's first greeting is lost when the bridge is not listening yet (a
    loaded machine starts the bridge's process slowly): the FCU greets again every second until
    the simulator answers, so the start order does not matter."""
    autopilot = Proc(["autopilot", "--sim", f"udpout:127.0.0.1:{udp_port}", "--gcs", "none"])
    try:
        time.sleep(4.0)                                     # the autopilot is up and greeting nobody
        bridge = Proc(["bridge", "--autopilot", f"udpin:127.0.0.1:{udp_port}", "--duration", "2",
                       "--out", str(tmp_path)])
        try:
            assert bridge.p.wait(timeout=280) == 0, "".join(bridge.stderr)
        finally:
            bridge.stop()
    finally:
        autopilot.stop()
    log = mavutil.mavlink_connection(str(tmp_path / "hil.tlog"))
    answers = 0
    while (m := log.recv_match(type="HIL_ACTUATOR_CONTROLS")) is not None:
        answers += bool(m.flags & 1)
    assert answers > 1500                                   # lockstep from early in the 2000 exchanges


def test_bridge_and_autopilot_fly_the_same_hover_to_the_bit_on_a_busy_machine(tcp_port, tmp_path):
    """`sfly bridge` and `sfly autopilot` over TCP, the built-in plan (arm at 1 s, take off to
    2 m), 6 s: flown twice, the second time beside two processes spinning on the cores. The
    bridge holds the first exchange until the FCU answers, takes only the answer stamped with the
    pending time, and the FCU answers a re-sent HIL_SENSOR without ticking: the ground truth is
    identical to the bit."""
    import hashlib
    import sys
    hog = "import time\nt = time.monotonic() + 120\nwhile time.monotonic() < t: pass\n"
    runs = []
    for busy in (False, True):
        out = tmp_path / ("busy" if busy else "idle")
        hogs = [subprocess.Popen([sys.executable, "-c", hog]) for _ in range(2 if busy else 0)]
        try:
            ap = Proc(["autopilot", "--sim", f"tcp:127.0.0.1:{tcp_port}", "--gcs", "none", "--fly-plan"])
            bridge = Proc(["bridge", "--autopilot", f"tcpin:127.0.0.1:{tcp_port}", "--duration", "6",
                           "--out", str(out)])
            try:
                assert bridge.p.wait(timeout=300) == 0, "".join(bridge.stderr)
            finally:
                bridge.stop()
                ap.stop()
        finally:
            for h in hogs:
                h.kill()
                h.wait()
        runs.append(hashlib.sha256((out / "groundtruth.tum").read_bytes()).hexdigest())
        truth = read_tum(out / "groundtruth.tum")
        assert truth[-1, 0] >= 5.9 and -truth[-1, 3] > 1.0                      # it flew
    assert runs[0] == runs[1]


def test_realtime_bridge_runs_free_and_counts_what_is_late(tcp_port, tmp_path):
    """`sfly bridge --realtime`: free-running against the wall clock (a board in HITL runs on its
    own clock), the latest controls used; every exchange accounted for, the late ones counted in
    its summary, and the vehicle flies (the built-in plan: arm at 1 s, take off)."""
    ap = Proc(["autopilot", "--sim", f"tcp:127.0.0.1:{tcp_port}", "--gcs", "none", "--fly-plan"])
    bridge = Proc(["bridge", "--autopilot", f"tcpin:127.0.0.1:{tcp_port}", "--realtime", "--duration", "4",
                   "--hil-rate", "250", "--out", str(tmp_path)])
    try:
        assert bridge.p.wait(timeout=120) == 0, "".join(bridge.stderr)
        out = bridge.p.stdout.read()
    finally:
        bridge.stop()
        ap.stop()
    assert "1000 exchanges at 250 Hz" in out, out
    line = next(x for x in out.splitlines() if x.startswith("bridge: real time:"))
    late, total = (int(v) for v in line.split(":")[2].split("exchanges")[0].split(" of "))
    assert total == 1000 and 0 <= late <= total, line
    truth = read_tum(tmp_path / "groundtruth.tum")
    assert truth[-1, 0] >= 3.9 and -(truth[-1, 3] - truth[0, 3]) > 0.5              # it took off


@pytest.mark.parametrize("args, files", [
    (["fly", "--nav", "mocap", "--trajectory", "figure8", "--duration", "9"], ["groundtruth.tum", "reference.tum"]),
    (["fly", "--nav", "vision", "--trajectory", "short", "--duration", "12"], ["groundtruth.tum", "estimate.tum",
                                                                             "reference.tum"]),
    (["record", "--mono", "--duration", "6"], ["mav0/state_groundtruth_estimate0/data.csv", "mav0/imu0/data.csv",
                                                "mav0/cam0/data.csv", "mav0/vo0/keyframes.csv"]),
], ids=["fly-mocap-figure8", "fly-vision-short", "record"])
def test_a_seeded_run_is_the_same_to_the_bit_on_a_busy_machine(args, files, tmp_path):
    """`sfly fly --nav mocap` (the NMPC on the figure-eight), a short `sfly fly --nav vision`
    (VO + EKF + NMPC: the take-off, the hand-over at 7 s, the path's first metres) and a short
    `sfly record` (the take-off's camera frames and the VO's first keyframes), each flown twice, the second time
    beside a process spinning on a core (the suite's other worker loads the other): nothing
    that decides the flight reads the wall clock (the NMPC's budget counts its iterations in
    lockstep), so the files are identical."""
    import hashlib
    import sys
    hog = "import time\nt = time.monotonic() + 300\nwhile time.monotonic() < t: pass\n"
    digests = []
    for busy in (False, True):
        out = tmp_path / ("busy" if busy else "idle")
        hogs = [subprocess.Popen([sys.executable, "-c", hog]) for _ in range(1 if busy else 0)]
        try:
            r = subprocess.run(SFLY + args + ["--out", str(out)], cwd=ROOT, env=ENV, capture_output=True, text=True,
                               timeout=600)
        finally:
            for h in hogs:
                h.kill()
                h.wait()
        assert r.returncode == 0, r.stderr[-2000:]
        assert all(len((out / f).read_text().splitlines()) > 5 for f in files)      # a flight, not just headers
        digests.append([hashlib.sha256((out / f).read_bytes()).hexdigest() for f in files])
    assert digests[0] == digests[1]
