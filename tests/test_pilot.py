"""groundstation.pilot.ScriptedPilot: a plan's arm waits for the vehicle's pre-arm checks."""
from __future__ import annotations

import logging
import math

from pymavlink import mavutil
from pymavlink.dialects.v20 import development as mavlink

from common.config import PlanStep, Scenario, SensorSwitches
from groundstation.pilot import ARM_WAIT_S


def _no_position_scenario(plan, duration_s):
    # no motion capture, no GPS: the FCU has no position until a peer sends one
    return Scenario(name="late-fix", duration_s=duration_s, sensors=SensorSwitches(mocap=False, gps=False),
                    plan=tuple(plan))


def test_a_refused_arm_is_tried_again_until_the_position_fix_arrives(udp_port, caplog):
    """A motion-capture peer on the GCS link (real UDP, pymavlink) starts sending the vehicle's
    pose 3 s in: the FCU refuses the plan's arm at 1 s (no position), the pilot tries again
    every 0.5 s, arms once the fix is there, and the takeoff follows."""
    from tools.sim import Simulation
    sc = _no_position_scenario([PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 2.0)], 9.0)
    sim = Simulation(sc, gcs_url=f"udpout:127.0.0.1:{udp_port}", speed=0.0, state_root=None)
    peer = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}", source_system=1,
                                      source_component=mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY)
    v = sim.vehicles[0]
    sent = {"next_us": 3_000_000, "n": 0}
    texts = []

    def mocap_peer() -> bool:
        while (m := peer.recv_match(blocking=False)) is not None:      # learns where the FCU is
            if m.get_type() == "STATUSTEXT":
                texts.append(m.text)
        if sim.t_us >= sent["next_us"] and peer.clients:
            st = v.bridge.state
            nan = math.nan
            peer.mav.odometry_send(sim.t_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                                   *[float(c) for c in st.p_ned_m], [float(c) for c in st.q_wxyz],
                                   nan, nan, nan, nan, nan, nan, [nan] * 21, [nan] * 21, 0,
                                   mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100)
            sent["next_us"] += 20_000
            sent["n"] += 1
        return False

    with caplog.at_level(logging.INFO, logger="groundstation.pilot"):
        try:
            sim.run(sc.duration_s, should_stop=mocap_peer)
        finally:
            sim.finish()
            peer.close()
    assert sent["n"] > 100
    arm = [r for r in v.pilot.results if r[1] == "arm"]
    assert len(arm) == 1 and arm[0][2] == mavlink.MAV_RESULT_ACCEPTED, v.pilot.results
    assert 3.0 <= arm[0][0] <= 4.0, arm                     # armed once the fix came, within a retry or two
    assert [r[1:] for r in v.pilot.results] == [("arm", 0), ("takeoff", 0)]
    assert any("Arming denied: estimator not ready" in t for t in texts), texts
    assert "refused arm" in caplog.text and "trying again" in caplog.text
    assert v.fcu.commander.armed
    assert -v.bridge.state.p_ned_m[2] > 1.5                 # it took off on the plan's takeoff


def test_an_arm_that_never_passes_is_given_up_after_the_wait(caplog):
    """No position ever: the pilot tries for ARM_WAIT_S, then says so in one warning and goes on."""
    from tools.sim import Simulation
    sc = _no_position_scenario([PlanStep(0.5, "arm")], ARM_WAIT_S + 3.0)
    sim = Simulation(sc, gcs_url=None, speed=0.0, state_root=None)
    with caplog.at_level(logging.INFO, logger="groundstation.pilot"):
        try:
            sim.run(sc.duration_s)
        finally:
            sim.finish()
    v = sim.vehicles[0]
    assert len(v.pilot.results) == 1
    t, command, result = v.pilot.results[0]
    assert command == "arm" and result == mavlink.MAV_RESULT_DENIED
    assert 0.5 + ARM_WAIT_S <= t <= 0.5 + ARM_WAIT_S + 1.0
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "refused arm" in warnings[0].getMessage() and "tries over" in warnings[0].getMessage()
    assert not v.fcu.commander.armed and v.pilot.done
