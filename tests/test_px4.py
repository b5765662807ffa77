"""PX4 in the loop (issue 20): our airframe for PX4, the bridge facing a PX4 peer, and PX4 SITL
itself flying through `sfly bridge` when PX4_SITL_DIR names a build (README: "Fly it with PX4").

Without a build, the airframe files and the bridge's side are tested against the spec and a
pymavlink peer that says it is PX4, as the HEARTBEAT of PX4's simulator module does; the flights
are skipped with the message that says how to run them. With a build, each case runs in a
network namespace of its own (PX4's ports are fixed), as `python -m tools.bench.px4` runs it."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil

from conftest import ROOT, SFLY, pymavlink_peer

ENV = dict(os.environ, PYTHONUNBUFFERED="1")


# --------------------------------------------------------------------------- the airframe
def _params(path: Path) -> dict:
    out = {}
    for line in path.read_text().splitlines():
        if line.startswith("param set "):
            _, _, name, value = line.split()
            out[name] = float(value)
        else:
            assert line.startswith("#"), line                  # nothing else: a board's nsh reads these lines
    return out


def test_the_px4_airframe_files_are_generated_from_the_spec_and_agree_with_it():
    import airframes
    from airframes.px4 import AUTOSTART, files
    af = airframes.load("firefly", "")
    folder = ROOT / "airframes" / "firefly" / "px4"
    r = subprocess.run([sys.executable, "-m", "airframes.px4", "--check"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr                          # the committed files are what the spec gives
    assert sorted(p.name for p in folder.iterdir()) == sorted(files(af))
    p = _params(folder / "firefly.params")
    assert p["CA_ROTOR_COUNT"] == len(af.rotors) == 6
    for r in af.rotors:
        n = r.index - 1
        x, y, z = r.p_in_body_m
        assert (p[f"CA_ROTOR{n}_PX"], p[f"CA_ROTOR{n}_PY"], p[f"CA_ROTOR{n}_PZ"]) == pytest.approx((x, y, z), abs=1e-6)
        assert p[f"CA_ROTOR{n}_KM"] == pytest.approx(r.spin * af.motor.kappa_m)      # PX4: positive = CCW = our +1
        assert p[f"CA_ROTOR{n}_CT"] == pytest.approx(af.motor.thrust_max_n)
        assert p[f"PWM_MAIN_FUNC{r.index}"] == 100 + r.index                        # output n = motor n = rotor n
    assert p["MPC_THR_HOVER"] == pytest.approx(af.hover_thrust_fraction, abs=1e-4)
    assert p["THR_MDL_FAC"] == 1.0 and p["EKF2_EV_CTRL"] == 11 and p["EKF2_HGT_REF"] == 3
    gps = _params(folder / "firefly_gps.params")
    assert gps == {"EKF2_EV_CTRL": 0, "EKF2_HGT_REF": 0, "EKF2_GPS_CTRL": 5}
    sourced = [x.split("/")[-1] for x in (folder / f"{AUTOSTART}_sfly_firefly").read_text().splitlines()
               if x.strip().startswith(". ")]
    assert sourced == ["3011_jsbsim_hexarotor_x", "firefly.params", "firefly_gps.params"]


def test_a_stale_airframe_file_is_one_line(tmp_path):
    subprocess.run([sys.executable, "-m", "airframes.px4", "--out", str(tmp_path)], cwd=ROOT, check=True)
    f = tmp_path / "firefly.params"
    f.write_text(f.read_text().replace("MPC_THR_HOVER 0.4454", "MPC_THR_HOVER 0.5"))
    r = subprocess.run([sys.executable, "-m", "airframes.px4", "--out", str(tmp_path), "--check"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "firefly.params differ" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "airframes.px4", "--install", str(tmp_path / "nope")], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 2 and "not a PX4 SITL build" in r.stderr and r.stderr.count("\n") == 1


def test_a_missing_px4_build_is_one_line(tmp_path):
    from tools.px4sitl import Px4Error, find_build
    for path, says in ((None, "set PX4_SITL_DIR"), (tmp_path, "no bin/px4")):
        with pytest.raises(Px4Error, match=says):
            find_build(path)
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "px4").write_text("")
    with pytest.raises(Px4Error, match="airframe is not installed"):
        find_build(tmp_path)
    r = subprocess.run([sys.executable, "-m", "tools.bench.px4", "--px4", str(tmp_path), "--case", "hover-mocap"],
                       cwd=ROOT, capture_output=True, text=True, env=ENV)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "airframe is not installed" in r.stderr, r.stderr


# --------------------------------------------------------------------------- the bridge facing PX4
def _bridge_with_peer(tcp_port, autopilot: int, extra=(), exchanges=200):
    """`sfly bridge` on TCP with a pymavlink peer that greets it as `autopilot` (MAV_AUTOPILOT_*)
    and answers every HIL_SENSOR; the HIL_SENSOR stamps, the ODOMETRY estimator types (but the
    first five: sent before the bridge read the peer's HEARTBEAT), the
    bridge's stderr."""
    bridge = subprocess.Popen(SFLY + ["bridge", "--autopilot", f"tcpin:127.0.0.1:{tcp_port}", *extra], cwd=ROOT,
                              env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ap = None
    try:
        ap = pymavlink_peer(f"tcp:127.0.0.1:{tcp_port}")
        assert ap is not None
        ap.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_HEXAROTOR, autopilot, 0, 0, 0)
        stamps, odometry = [], []
        for _ in range(50 * exchanges):
            m = ap.recv_match(type=["HIL_SENSOR", "ODOMETRY"], blocking=True, timeout=5)
            assert m is not None
            if m.get_type() == "ODOMETRY":
                odometry.append(m.estimator_type)
                continue
            stamps.append(m.time_usec)
            ap.mav.hil_actuator_controls_send(m.time_usec, [0.0] * 16, 0, 1)        # lockstep
            if len(stamps) >= exchanges:
                break
    finally:
        if ap is not None:
            ap.close()
        bridge.terminate()
        _, err = bridge.communicate(timeout=20)
    return stamps, set(odometry[5:]), err


def test_the_bridge_knows_px4_by_its_heartbeat_and_speaks_its_rate_and_vision(tcp_port):
    """A peer that says MAV_AUTOPILOT_PX4: the bridge, asked for no rate, runs at PX4's 250 Hz once
    it has booted (4 ms between HIL_SENSORs after the peer's first answer) and sends motion capture
    as MAV_ESTIMATOR_TYPE_VISION (what EKF2 fuses)."""
    M = mavutil.mavlink
    stamps, odo, err = _bridge_with_peer(tcp_port, M.MAV_AUTOPILOT_PX4)
    steps = {b - a for a, b in zip(stamps[20:], stamps[21:])}
    assert steps == {4000}, steps
    assert odo == {M.MAV_ESTIMATOR_TYPE_VISION}, odo
    assert "WARNING" not in err and "ERROR" not in err, err


def test_our_fcu_keeps_the_rate_and_motion_capture(tcp_port):
    M = mavutil.mavlink
    stamps, odo, err = _bridge_with_peer(tcp_port, M.MAV_AUTOPILOT_GENERIC)
    assert {b - a for a, b in zip(stamps[20:], stamps[21:])} == {1000}
    assert odo == {M.MAV_ESTIMATOR_TYPE_MOCAP}


def test_px4_at_a_rate_asked_for_is_warned_once_in_one_line(tcp_port):
    M = mavutil.mavlink
    stamps, odo, err = _bridge_with_peer(tcp_port, M.MAV_AUTOPILOT_PX4, ["--hil-rate", "500"])
    assert {b - a for a, b in zip(stamps[20:], stamps[21:])} == {2000}             # as asked
    warned = [x for x in err.splitlines() if "IMU_INTEG_RATE" in x]
    assert len(warned) == 1 and "use --hil-rate 250" in warned[0], err
    assert odo == {M.MAV_ESTIMATOR_TYPE_VISION}


# --------------------------------------------------------------------------- PX4 SITL itself
PX4_DIR = os.environ.get("PX4_SITL_DIR")
needs_px4 = pytest.mark.skipif(not PX4_DIR, reason="PX4_SITL_DIR names no PX4 SITL build (README: Fly it with "
                               "PX4: make px4_sitl_default, python -m airframes.px4 --install, PX4_SITL_DIR=...)")


@pytest.fixture(scope="module")
def px4_results(tmp_path_factory):
    """Every PX4 case once, each in a network namespace of its own; {case: figures}."""
    from tools.px4sitl import CASES, find_build
    find_build(PX4_DIR)
    root = tmp_path_factory.mktemp("px4")
    out = {}
    for case in CASES:
        ns = f"sflypx4-{os.getpid()}-{case}"
        if subprocess.run(["ip", "netns", "add", ns], capture_output=True).returncode != 0:
            pytest.skip("cannot create a network namespace (ip netns add): run as root")
        try:
            subprocess.run(["ip", "-n", ns, "link", "set", "lo", "up"], check=True)
            r = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-m", "tools.bench.px4", "--px4", PX4_DIR,
                                "--case", case, "--json", "--out", str(root)], cwd=ROOT, env=ENV,
                               capture_output=True, text=True, timeout=900)
            assert r.returncode == 0, r.stderr[-2000:]
            out[case] = json.loads(r.stdout.strip().splitlines()[-1])
        finally:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    from tools.px4sitl import rotor_ours
    out["rotor-ours"] = rotor_ours()
    print("\n" + "\n".join(f"{k}: { {n: v for n, v in r.items() if n != 'texts'} }" for k, r in out.items()))
    return out


@needs_px4
def test_px4_hovers_at_2_5_m_on_motion_capture_and_on_gps(px4_results):
    mocap, gps = px4_results["hover-mocap"], px4_results["hover-gps"]
    assert mocap["hover_height_rms_m"] < 0.10 and mocap["hover_xy_rms_m"] < 0.05, mocap
    # on GPS PX4 follows the receiver: its horizontal error is the bridge's GPS error (0.5 m a
    # axis, 60 s correlation); the barometer holds the height
    assert gps["hover_height_rms_m"] < 0.30 and gps["hover_xy_rms_m"] < 1.5, gps
    assert gps["hover_xy_rms_m"] < gps["gps_xy_rms_m"] + 0.1, gps      # as good as its receiver


@needs_px4
def test_px4_flies_a_mission_uploaded_over_the_mission_protocol(px4_results):
    m = px4_results["mission"]
    assert m["reached"] == [0, 1, 2, 3], m
    assert max(m["corner_miss_m"]) < 0.3, m


@needs_px4
def test_rotor_failure_px4s_handling_against_ours_on_the_same_cut(px4_results, tmp_path):
    """Motor 1 at 30 s, hovering at 2.5 m: PX4 told (its own injection: the motor stopped, its
    allocation leaving it out), PX4 not told (cut in the physics), and our FCU (cut in the
    physics, detected by its own detector). What PX4 did is measured and stated, not judged here;
    ours must stay up within 10 deg."""
    from tools.px4sitl import CUT_S
    px4, cut, ours = px4_results["rotor-px4"], px4_results["rotor-cut"], px4_results["rotor-ours"]
    assert px4["inject_result"] == mavutil.mavlink.MAV_RESULT_ACCEPTED, px4
    assert px4["motor1_after_cut_max"] == 0.0 < px4["motor1_before_cut"], px4       # PX4 stopped it
    assert cut["motor1_after_cut_max"] > 0.0                                       # PX4 not told: still commanded
    assert abs(px4["cut_s"] - CUT_S) < 0.5 and cut["cut_s"] == CUT_S
    for r in (px4, cut):
        assert r["hover_height_rms_m"] < 0.15, r                  # it hovered before the cut
        assert "worst_tilt_deg" in r and "height_loss_m" in r
    assert ours["airborne_at_land_s"] and ours["worst_tilt_deg"] < 10.0 and ours["height_loss_m"] < 0.5, ours


@needs_px4
def test_px4_hovers_with_its_hil_link_over_a_serial_line(px4_results):
    """PX4's simulator link (TCP 4560) relayed onto a virtual serial pair whose other end the
    bridge opens at 921,600 baud: PX4's MAVLink through our serial framing, not a byte lost or
    garbled, and the hover as good as over TCP."""
    r = px4_results["hover-mocap-serial"]
    assert r["hover_height_rms_m"] < 0.10 and r["hover_xy_rms_m"] < 0.05, r
    assert r["relay_tcp_to_serial_bytes"] > 1_000_000 and r["relay_serial_to_tcp_bytes"] > 1_000_000, r
    assert r["relay_dropped_bytes"] == 0 and r["hil_rx_bad_crc"] == 0 and r["hil_rx_garbage_bytes"] == 0, r
