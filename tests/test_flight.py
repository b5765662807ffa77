"""Closed-loop flights in one process, in simulation time, with sensor noise on."""
import dataclasses
import math
import time

import numpy as np
import pytest
from pymavlink import mavutil

from common.config import Scenario
from common.links import memory_pair
from conftest import running_sim
from tools.recorder import read_tum
from tools.sim import Simulation, hover_stats

pytestmark = pytest.mark.xdist_group("flight")  # its module fixtures made once (xdist makes them per worker)

# default: noise on, motion capture on, arm 1 s, take off to 2 m at 1.5 s, land at 38 s
NOISY = dataclasses.replace(Scenario(), duration_s=45.0)


@pytest.fixture(scope="module")
def hover_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("hover")
    sim = Simulation(NOISY, gcs_url=None, out_dir=out, speed=0)
    sim.run(NOISY.duration_s)
    return sim, sim.finish(), out


def test_hover_at_2m_for_30s_within_5cm_rms(hover_run):
    sim, summary, out = hover_run
    v = summary["vehicles"][0]
    h = v["hover"]
    assert h is not None and h["to_s"] - h["from_s"] >= 30.0
    assert h["target_ned_m"][2] == pytest.approx(-2.0, abs=0.01)
    assert h["rms_horizontal_m"] < 0.05
    assert h["rms_vertical_m"] < 0.05
    # the same figure from the run folder's ground truth, as evo would read it
    truth = read_tum(out / "groundtruth.tum")
    sel = (truth[:, 0] >= h["from_s"]) & (truth[:, 0] <= h["to_s"])
    assert np.sqrt(np.mean((truth[sel, 3] + 2.0) ** 2)) < 0.05
    assert [c[2] for c in v["commands"]] == [0, 0, 0]          # arm, takeoff, land all accepted


def test_lands_and_disarms(hover_run):
    sim, summary, _ = hover_run
    v = summary["vehicles"][0]
    assert not v["armed_at_end"]
    assert v["final_altitude_m"] == pytest.approx(0.12, abs=0.02)   # resting on its gear
    texts = [t for _, t in sim.vehicles[0].pilot.statustext]
    assert "Landing detected" in texts and "Disarmed" in texts


def test_run_folder_contents(hover_run):
    _, summary, out = hover_run
    for name in ("config.json", "hil.tlog", "groundtruth.tum", "run.rrd"):
        assert (out / name).stat().st_size > 0, name
    truth = read_tum(out / "groundtruth.tum")
    assert truth.shape[1] == 8 and np.all(np.diff(truth[:, 0]) > 0)
    assert np.allclose(np.linalg.norm(truth[:, 4:8], axis=1), 1.0, atol=1e-6)
    # the .tlog reads back with pymavlink
    log = mavutil.mavlink_connection(str(out / "hil.tlog"))
    kinds = set()
    for _ in range(5000):
        m = log.recv_match()
        if m is None:
            break
        kinds.add(m.get_type())
    assert {"HIL_SENSOR", "HIL_ACTUATOR_CONTROLS", "ODOMETRY", "HEARTBEAT"} <= kinds


def test_rerun_recording_opens(hover_run):
    """The viewer's own loader (`rerun rrd verify`) accepts the file and it holds every entity."""
    from conftest import rerun_verify_and_list
    _, _, out = hover_run
    listing = rerun_verify_and_list(out / "run.rrd")
    for entity in ("/world/vehicle1", "/world/setpoint1", "/vehicle1/motors/m1", "/vehicle1/motors/m6"):
        assert entity in listing, entity


def test_same_seed_same_flight():
    sc = dataclasses.replace(NOISY, duration_s=6.0)
    runs = []
    for _ in range(2):
        sim = Simulation(sc, gcs_url=None, speed=0)
        sim.run(sc.duration_s)
        runs.append(sim.vehicles[0].record.truth_array())
    assert np.array_equal(runs[0], runs[1])
    sim = Simulation(dataclasses.replace(sc, seed=2), gcs_url=None, speed=0)
    sim.run(sc.duration_s)
    assert not np.array_equal(runs[0], sim.vehicles[0].record.truth_array())


def test_three_vehicles_fly_side_by_side():
    sc = dataclasses.replace(NOISY, vehicles=3, duration_s=12.0)
    sim = Simulation(sc, gcs_url=None, speed=0)
    sim.run(sc.duration_s)
    for v in sim.vehicles:
        truth = v.record.truth_array()
        assert truth[-1, 3] == pytest.approx(-2.0, abs=0.1), v.sysid
        assert v.fcu.cfg.sysid == v.sysid


def _inject(sim, garbage_rng):
    """Garbage bytes, a truncated frame and a bad-CRC frame into both directions of each HIL link."""
    v = sim.vehicles[0]
    counts = {"garbage": 0, "bad": 0}
    for ep in (v.bridge.ep, v.fcu.sim):
        junk = bytes(b for b in garbage_rng.integers(0, 256, 37, dtype=np.uint8) if b not in (0xFD, 0xFE))
        ep.link.write(junk)
        good = ep.mav.heartbeat_encode(0, 0, 0, 0, 0).pack(ep.mav)
        ep.link.write(good[: len(good) // 2])                         # truncated
        bad = bytearray(ep.mav.heartbeat_encode(0, 0, 0, 0, 0).pack(ep.mav))
        bad[-1] ^= 0xFF                                               # CRC broken
        ep.link.write(bytes(bad))
        counts["garbage"] += len(junk)
        counts["bad"] += 2
    return counts


def test_garbage_on_the_hil_link_is_skipped_and_counted():
    sc = dataclasses.replace(NOISY, duration_s=20.0, plan=NOISY.plan[:2])
    sim = Simulation(sc, gcs_url=None, speed=0)
    rng = np.random.default_rng(3)
    injected, junk_bytes = 0, 0
    for k in range(1, 201):
        sim.run(k * 0.1)
        if k % 4 == 2:
            junk_bytes += _inject(sim, rng)["garbage"] // 2
            injected += 1
    v = sim.vehicles[0]
    truth = v.record.truth_array()
    assert truth[-1, 3] == pytest.approx(-2.0, abs=0.05)             # flew on through it all
    for ep in (v.bridge.ep, v.fcu.sim):
        st = ep.stats()
        assert st["rx_bad_crc"] == 2 * injected, st                 # the truncated and the bad-CRC frame
        assert st["rx_garbage_bytes"] >= junk_bytes // 2, st
    assert v.bridge.exchanges == sc.hil_rate_hz * 20                  # no exchange lost


def test_pymavlink_gcs_arms_takes_off_reads_telemetry_lands(udp_port):
    sc = dataclasses.replace(NOISY, plan=(), duration_s=None)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}", source_system=255, source_component=190)
    with running_sim(sc, f"udpout:127.0.0.1:{udp_port}", speed=3.0):      # (its failure re-raised on leaving)
        try:
            hb = gcs.wait_heartbeat(timeout=10)
            assert hb is not None and hb.type == mavutil.mavlink.MAV_TYPE_HEXAROTOR
            assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_GENERIC
            home = gcs.recv_match(type="HOME_POSITION", blocking=True, timeout=10)
            assert home is not None

            def command(cmd, *params):
                gcs.mav.command_long_send(1, 1, cmd, 0, *params)
                ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
                assert ack is not None and ack.command == cmd
                return ack.result

            # wait for the estimator to have a position before arming
            assert gcs.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=10) is not None
            assert command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0, 0, 0, 0, 0, 0) == 0
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
            assert hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                           home.altitude / 1000.0 + 2.0) == 0
            deadline = time.monotonic() + 30
            seen = set()
            z = 0.0
            while time.monotonic() < deadline:
                m = gcs.recv_match(blocking=True, timeout=1)
                if m is None:
                    continue
                seen.add(m.get_type())
                if m.get_type() == "LOCAL_POSITION_NED":
                    z = m.z
                if z < -1.9 and {"ATTITUDE", "GLOBAL_POSITION_INT", "SYS_STATUS", "BATTERY_STATUS", "HIGHRES_IMU"} <= seen:
                    break
            assert z < -1.9, z
            assert {"ATTITUDE", "GLOBAL_POSITION_INT", "SYS_STATUS", "BATTERY_STATUS", "HIGHRES_IMU"} <= seen
            gp = gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
            assert gp.relative_alt == pytest.approx(2000, abs=150)
            assert gp.alt == pytest.approx(home.altitude + 2000, abs=150)
            assert command(mavutil.mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
            deadline = time.monotonic() + 30
            disarmed = False
            while time.monotonic() < deadline and not disarmed:
                hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
                disarmed = hb is not None and not hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert disarmed
        finally:
            gcs.close()


def test_unknown_command_is_answered_unsupported():
    sc = dataclasses.replace(NOISY, plan=(), duration_s=2.0)
    sim = Simulation(sc, gcs_url=None, speed=0)
    a, b = memory_pair("probe")
    from common.mavlink_io import MavEndpoint
    fcu = sim.vehicles[0].fcu
    fcu.add_link(MavEndpoint(b, sysid=1, compid=1))
    gcs = MavEndpoint(a, sysid=255, compid=190)
    sim.run(1.0)
    gcs.send(gcs.mav.command_long_encode(1, 1, 31337, 0, 0, 0, 0, 0, 0, 0, 0))
    gcs.send(gcs.mav.command_long_encode(1, 1, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0))
    sim.run(1.1)
    acks = [m for m in gcs.receive() if m.get_type() == "COMMAND_ACK"]
    assert [(m.command, m.result) for m in acks] == [(31337, mavutil.mavlink.MAV_RESULT_UNSUPPORTED),
                                                     (mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, mavutil.mavlink.MAV_RESULT_DENIED)]


def test_ground_contact_follows_the_world_dem():
    """A vehicle landing on a 2 m block rests on it: the bridge feeds the DEM to JSBSim's ground."""
    from bridge.world import World
    from common import geodesy
    h = np.zeros((401, 401), np.float32)
    h[220:300, 150:250] = 2.0                                   # north 4.4..6 m, east -1..1 m
    world = World(h, np.full(h.shape, 128, np.uint8), 0.02, north0_m=0.0, east0_m=-4.0)
    sc = dataclasses.replace(NOISY, plan=(NOISY.plan[0], dataclasses.replace(NOISY.plan[1], altitude_m=4.0)))
    sim = Simulation(sc, gcs_url=None, speed=0)
    v = sim.vehicles[0]
    v.bridge.world = world
    sim.run(9.0)
    a, b = memory_pair("g")
    from common.mavlink_io import MavEndpoint
    v.fcu.add_link(MavEndpoint(b, sysid=1, compid=1))
    g = MavEndpoint(a, sysid=255, compid=190)
    lat, lon, _ = geodesy.ned_to_geodetic((5.2, 0.0, 0.0), v.home.lat_deg, v.home.lon_deg, v.home.alt_amsl_m)
    g.send(g.mav.command_long_encode(1, 1, mavutil.mavlink.MAV_CMD_DO_REPOSITION, 0, -1, 0, 0, math.nan, lat, lon,
                                     v.home.alt_amsl_m + 4.0))
    sim.run(16.0)
    g.send(g.mav.command_long_encode(1, 1, mavutil.mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, *[math.nan] * 4))
    sim.run(30.0)
    assert not v.fcu.commander.armed
    assert v.bridge.state.p_ned_m[2] == pytest.approx(-2.12, abs=0.03)
