"""Faulty links (issue 21 section 3): the fault proxy itself (tools/faultproxy.py), and the
vehicle behind it: a GCS link at 30 % loss (MAVSDK's and our micro-services' retries), the HIL
link corrupted and delayed in lockstep."""
import dataclasses
import socket
import subprocess
import threading
import time
from collections import Counter

import pytest
from pymavlink import mavutil

from conftest import ROOT, SFLY, free_port, running_sim
from common.config import Scenario
from tools.faultproxy import FaultError, FaultProxy, LinkFaults


def _udp_pair():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    return rx, tx


def _through(faults, n=2000, seed=1):
    """n numbered datagrams through a UDP proxy; what came out, in order (read as it comes)."""
    rx, tx = _udp_pair()
    got = []
    done = threading.Event()

    def read():
        while not done.is_set():
            try:
                got.append(rx.recv(2048))
            except socket.timeout:
                pass
    reader = threading.Thread(target=read)
    reader.start()
    with FaultProxy("udpin:127.0.0.1:0", f"udpout:127.0.0.1:{rx.getsockname()[1]}", faults, seed=seed) as p:
        for i in range(n):
            tx.sendto(i.to_bytes(4, "little") + bytes(60), ("127.0.0.1", p.port))
            if i % 20 == 0:
                time.sleep(0.001)
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and p.stats()["forward"]["packets"] < n:
            time.sleep(0.01)
        time.sleep(0.3)
        stats = p.stats()["forward"]
    done.set()
    reader.join()
    rx.close()
    tx.close()
    return got, stats


def test_the_proxy_loses_duplicates_reorders_and_corrupts_as_seeded():
    got, st = _through(LinkFaults(loss=0.3))
    assert st["packets"] == 2000 and st["lost"] + st["passed"] == 2000
    assert 0.26 < st["lost"] / 2000 < 0.34 and len(got) == st["passed"]
    again, st2 = _through(LinkFaults(loss=0.3))
    assert again == got and st2 == st                                      # the same seed, the same losses
    other, _ = _through(LinkFaults(loss=0.3), seed=2)
    assert other != got
    got, st = _through(LinkFaults(duplicate=0.1, reorder=0.1, corrupt=0.1))
    assert st["lost"] == 0 and len(got) == 2000 + st["duplicated"] and st["duplicated"] > 100
    ids = [int.from_bytes(x[:4], "little") for x in got if not any(x[4:])]
    assert sorted(set(ids)) != ids[:len(set(ids))] or st["reordered"] == 0       # out of order
    assert st["reordered"] > 100 and st["corrupted"] > 100
    assert sum(1 for x in got if any(x[4:]) or int.from_bytes(x[:4], "little") >= 2000) > 0.8 * st["corrupted"]


def test_a_cut_passes_nothing_and_the_link_comes_back():
    rx, tx = _udp_pair()
    with FaultProxy("udpin:127.0.0.1:0", f"udpout:127.0.0.1:{rx.getsockname()[1]}",
                    LinkFaults(cuts=((0.3, 0.5),))) as p:
        rx.setblocking(False)
        seen = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.2:
            tx.sendto(b"x", ("127.0.0.1", p.port))
            time.sleep(0.01)
            try:
                while True:
                    rx.recv(16)
                    seen.append(time.monotonic() - t0)
            except (BlockingIOError, socket.timeout):
                pass
        st = p.stats()["forward"]
    assert st["cut"] > 30 and st["passed"] > 30
    assert not [t for t in seen if 0.35 < t < 0.75] and [t for t in seen if t > 0.85]


def test_the_proxy_carries_a_tcp_stream_with_its_delay():
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    with FaultProxy("tcpin:127.0.0.1:0", f"tcp:127.0.0.1:{port}", LinkFaults(delay_ms=50)) as p:
        c = socket.create_connection(("127.0.0.1", p.port))
        s, _ = srv.accept()
        t0 = time.monotonic()
        c.sendall(b"hello")
        s.settimeout(2.0)
        assert s.recv(16) == b"hello"
        assert time.monotonic() - t0 >= 0.045
        s.sendall(b"back")
        c.settimeout(2.0)
        assert c.recv(16) == b"back"
        c.close()
        s.close()
    srv.close()


@pytest.mark.parametrize("args, message", [
    (["--listen", "udpin:127.0.0.1:0", "--to", "tcp:127.0.0.1:5"], "both UDP"),
    (["--listen", "http://x", "--to", "udpout:127.0.0.1:5"], "--listen 'http://x'"),
    (["--listen", "udpin:127.0.0.1:0", "--to", "udpout:127.0.0.1:5", "--loss", "1.5"], "loss 1.5"),
])
def test_bad_proxy_input_is_one_line(args, message):
    r = subprocess.run(SFLY + ["faultproxy"] + args, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and message in r.stderr and r.stderr.count("\n") == 1, r.stderr
    with pytest.raises(FaultError):
        LinkFaults(cuts=((1.0, 0.0),)).validate()


# --------------------------------------------------------------------------- the vehicle behind it
def _received(tlog):
    """What the vehicle received on its GCS link: COMMAND_LONG per command, PARAM_SET per name,
    MISSION_ITEM_INT per seq, MISSION_COUNT."""
    m = mavutil.mavlink_connection(str(tlog))
    n = Counter()
    while True:
        msg = m.recv_match(type=["COMMAND_LONG", "PARAM_SET", "MISSION_ITEM_INT", "MISSION_COUNT",
                                 "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ"])
        if msg is None:
            break
        if msg.get_srcSystem() == 1:
            continue                                    # the vehicle's own (the tlog holds both directions)
        t = msg.get_type()
        key = {"COMMAND_LONG": lambda: ("command", msg.command), "PARAM_SET": lambda: ("param_set", msg.param_id),
               "MISSION_ITEM_INT": lambda: ("item", msg.seq)}.get(t, lambda: (t,))()
        n[key] += 1
    m.close()
    return n


def test_a_gcs_at_30_percent_loss_gets_its_parameters_mission_and_commands_through(tmp_path):
    """MAVSDK on a GCS link that loses 30 % of the datagrams each way: a parameter read and set,
    the whole parameter list, a mission upload and download, arm, take-off and land complete, by
    the retries of MAVSDK's and the vehicle's micro-services; the figures (attempts that reached
    the vehicle) are printed."""
    pytest.importorskip("mavsdk")
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action, ActionError
    from mavsdk.plugins.mission import Mission, MissionError, MissionItem, MissionPlan
    from mavsdk.plugins.param import Param, ParamError
    from mavsdk.plugins.telemetry import Telemetry
    from common import geodesy
    gcs_port, veh_port = free_port(), free_port()
    with FaultProxy(f"udpin:127.0.0.1:{veh_port}", f"udpout:127.0.0.1:{gcs_port}", LinkFaults(loss=0.3),
                    seed=3) as proxy, running_sim(dataclasses.replace(Scenario(), plan=()), f"udpout:127.0.0.1:{veh_port}",
                                                  speed=2.0, out_dir=tmp_path) as sim:
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        m.add_any_connection(f"udpin://127.0.0.1:{gcs_port}")
        try:
            system = m.first_autopilot(30.0)
            assert system is not None
            tel, act, par, mis = Telemetry(system), Action(system), Param(system), Mission(system)
            t, tries = {}, {}

            def attempt(what, fn, n=10, done=None):
                """An operation as a script would do it: again a second later when MAVSDK's own
                retries ran out or it was busy, unless the vehicle shows it done (`done()`: the ACK
                was what got lost)."""
                w0 = time.monotonic()
                for k in range(1, n + 1):
                    try:
                        out = fn()
                        break
                    except (ActionError, MissionError, ParamError):
                        if done is not None and done():
                            out = None
                            break
                        if k == n:
                            raise
                        time.sleep(1.0)           # (BUSY: MAVSDK's previous transfer still winding down)
                t[what], tries[what] = time.monotonic() - w0, k
                return out
            attempt("param set", lambda: par.set_param_float("MPC_XY_CRUISE", 2.5))
            assert attempt("param get", lambda: par.get_param_float("MPC_XY_CRUISE")) == pytest.approx(2.5)
            assert sim.vehicles[0].fcu.params.get("MPC_XY_CRUISE") == pytest.approx(2.5)
            names = {p.name for p in attempt("all parameters", lambda: par.get_all_params()).float_params}
            assert {"MC_ROLL_P", "MPC_XY_P", "COM_OF_LOSS_T"} <= names
            home = sim.vehicles[0].home

            def item(n, e):
                lat, lon, _ = geodesy.ned_to_geodetic((n, e, 0.0), home.lat_deg, home.lon_deg, home.alt_amsl_m)
                return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=4.0, speed_m_s=2.0,
                                   is_fly_through=False, acceptance_radius_m=0.5, yaw_deg=float("nan"))
            plan = [item(5.0, 0.0), item(5.0, 5.0), item(0.0, 5.0), item(0.0, 0.0)]
            attempt("mission upload", lambda: mis.upload_mission(MissionPlan(plan)))
            assert len(sim.vehicles[0].fcu.mission_store.items()) >= 4
            down = attempt("mission download", lambda: mis.download_mission())
            assert len(down.mission_items) == 4
            deadline = time.monotonic() + 30
            while not tel.health().is_armable and time.monotonic() < deadline:
                time.sleep(0.2)
            v = sim.vehicles[0]
            attempt("arm", act.arm, done=lambda: v.bridge.armed)
            attempt("takeoff altitude", lambda: act.set_takeoff_altitude(3.0))
            attempt("takeoff", act.takeoff, done=lambda: v.fcu.commander.mode.name in ("TAKEOFF", "HOLD")
                    and v.bridge.armed)
            deadline = time.monotonic() + 30
            while sim.vehicles[0].bridge.state.p_ned_m[2] > -2.8 and time.monotonic() < deadline:
                time.sleep(0.1)
            assert -sim.vehicles[0].bridge.state.p_ned_m[2] > 2.8
            attempt("land", act.land, done=lambda: v.fcu.commander.mode.name == "LAND")
        finally:
            m.destroy()
        st = proxy.stats()
    n = _received(tmp_path / "gcs.tlog")
    assert st["forward"]["lost"] > 0.2 * st["forward"]["packets"] and st["back"]["lost"] > 0.2 * st["back"]["packets"]
    print(f"\nGCS link at 30 % loss: {st}")
    print("per operation (tries by the script, wall time): " + ", ".join(f"{k} {tries[k]} in {v:.1f} s"
                                                                          for k, v in t.items()))
    print("attempts that reached the vehicle: " + ", ".join(f"{k}: {v}" for k, v in sorted(n.items(), key=str)))
    assert n[("param_set", "MPC_XY_CRUISE")] >= 1 and all(n[("item", i)] >= 1 for i in range(4))


def test_the_hil_link_corrupted_and_delayed_keeps_the_lockstep_and_counts_every_bad_frame(tmp_path):
    """`sfly bridge` and `sfly autopilot` in two processes, the HIL link through the proxy: 2 % of
    the chunks of the byte stream get a flipped byte, each way, every chunk 1-3 ms late. The
    lockstep holds (every exchange of the 8 s made, the held exchange re-sent until answered),
    the receivers' CRCs catch the flips (counted on both ends), and the vehicle flies its plan."""
    import json
    import os
    from tools.recorder import read_tum
    hil, fcu_side = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    faults = LinkFaults(corrupt=0.02, delay_ms=1.0, jitter_ms=2.0)
    with FaultProxy(f"tcpin:127.0.0.1:{fcu_side}", f"tcp:127.0.0.1:{hil}", faults, seed=5) as proxy:
        bridge = subprocess.Popen(SFLY + ["bridge", "--autopilot", f"tcpin:127.0.0.1:{hil}", "--hil-rate", "250",
                                          "--duration", "8", "--out", str(tmp_path)], cwd=ROOT, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ap = subprocess.Popen(SFLY + ["autopilot", "--sim", f"tcp:127.0.0.1:{fcu_side}", "--gcs", "none",
                                      "--fly-plan", "--state-root", "none", "--duration", "8"], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            b_out, b_err = bridge.communicate(timeout=240)
            ap.terminate()
            a_out, a_err = ap.communicate(timeout=30)
        finally:
            for p in (bridge, ap):
                if p.poll() is None:
                    p.kill()
                    p.wait()
        st = proxy.stats()
    assert bridge.returncode == 0, b_err[-2000:]
    assert "2000 exchanges at 250 Hz" in b_out, b_out                      # not one lost
    b_link = json.loads(b_out.split("HIL link ", 1)[1].splitlines()[0])
    a_link = json.loads(a_out.split("HIL link ", 1)[1].splitlines()[0])
    to_bridge, to_fcu = st["forward"], st["back"]                          # (the autopilot is the client)
    assert to_fcu["corrupted"] > 5 and to_bridge["corrupted"] > 5, st
    # a flipped byte breaks its frame's CRC, or its magic / length, whose bytes then count as garbage
    assert b_link["rx_bad_crc"] + (b_link["rx_garbage_bytes"] > 0) >= 0.5 * to_bridge["corrupted"], (b_link, st)
    assert a_link["rx_bad_crc"] + (a_link["rx_garbage_bytes"] > 0) >= 0.5 * to_fcu["corrupted"], (a_link, st)
    print(f"\nHIL link, 2 % of chunks corrupted, 1-3 ms delay: proxy {st}\n bridge {b_link}\n autopilot {a_link}")
    truth = read_tum(tmp_path / "groundtruth.tum")
    assert truth[-1, 0] >= 7.9 and -(truth[:, 3].min() - truth[0, 3]) > 1.5          # it took off


@pytest.mark.parametrize("action, mode", [(1, "HOLD"), (0, "LAND")])
def test_the_companion_link_cut_in_offboard_flight_trips_the_offboard_loss_failsafe(action, mode):
    """The companion's link (its offboard setpoints) through the proxy, cut for 4 s while it flies
    the figure-eight in offboard, the vehicle paced to real time: after COM_OF_LOSS_T (1 s) the
    FCU takes COM_OBL_ACT (1 hold, 0 land), as PX4 does, and stays there when the link returns."""
    from autopilot.telemetry import ONBOARD_RATES_HZ
    from common.config import PlanStep
    from common.links import open_link
    from common.mavlink_io import MavEndpoint
    from companion.offboard_control import OffboardConfig, OffboardControlNode
    from tools.fly import START_AFTER_S, FlyOptions, build_controller, build_plan
    from tools.sim import Simulation
    sc = dataclasses.replace(Scenario(), plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 2.0)),
                             params={"COM_OBL_ACT": action}).validate()
    sim = Simulation(sc, gcs_url=None, speed=0, state_root=None)
    v = sim.vehicles[0]
    fcu_port = free_port(socket.SOCK_STREAM)
    cut_at = 11.0
    with FaultProxy("tcpin:127.0.0.1:0", f"tcp:127.0.0.1:{fcu_port}", LinkFaults(cuts=((cut_at, 4.0),))) as proxy:
        fcu_link = open_link(f"tcpin:127.0.0.1:{fcu_port}")
        v.fcu.add_link(MavEndpoint(fcu_link, sysid=1, compid=1), ONBOARD_RATES_HZ, internal=True)
        node_link = open_link(f"tcp:127.0.0.1:{proxy.port}")
        controller, rate_hz = build_controller(FlyOptions(), sim.airframe)
        plan, _ = build_plan("figure8", sc.origin)
        node = OffboardControlNode(MavEndpoint(node_link, sysid=1, compid=191), 1, controller, plan,
                                   thrust_max_total_n=sim.airframe.thrust_max_total_n,
                                   n_rotors=len(sim.airframe.rotors),
                                   cfg=OffboardConfig(rate_hz=rate_hz, start_after_s=START_AFTER_S))
        modes = []
        try:
            t0 = time.monotonic()
            while sim.t_us < 19_000_000 and time.monotonic() - t0 < 60:
                sim.run((sim.t_us + 4000) * 1e-6)
                node.spin()
                time.sleep(max(0.0, t0 + sim.t_us * 1e-6 - time.monotonic()))      # paced to real time
                modes.append((time.monotonic() - proxy.t0, sim.t_us * 1e-6, v.fcu.commander.mode.name))
        finally:
            node_link.close()
            fcu_link.close()
        st = proxy.stats()
    assert st["back"]["cut"] > 0          # the FCU's telemetry cut (the node, seeing it stale, stops sending too)
    offboard = [w for w, _, m in modes if m == "OFFBOARD"]
    assert offboard and offboard[0] < cut_at, "it flew offboard before the cut"
    switched, sim_switched = next((w, s) for w, s, m in modes if w > cut_at and m != "OFFBOARD")
    # COM_OF_LOSS_T = 1 s of the FCU's (simulation) time: the cut's instant on that clock (a loaded
    # machine leaves the paced simulation behind the wall clock, and it catches up after)
    sim_cut = next(s for w, s, _ in modes if w >= cut_at)
    assert 0.9 <= sim_switched - sim_cut <= 1.6, (sim_switched - sim_cut, switched - cut_at)
    print(f"\ncompanion link cut at {cut_at} s (wall): {mode} {sim_switched - sim_cut:.2f} s of simulation "
          f"({switched - cut_at:.2f} s of wall time) later")
    after = [m for w, _, m in modes if w >= switched]
    assert after[0] == mode and "OFFBOARD" not in after, sorted(set(after))      # and it does not go back
    z = v.bridge.state.p_ned_m[2]
    assert (-z > 1.0) if mode == "HOLD" else (-z < 1.9)


def test_faulty_links_come_from_a_scenario(tmp_path):
    """`[[link_faults]]` in a scenario file: `sfly faultproxy --scenario` runs them, seeded with the
    scenario's seed, and says what each did in one line."""
    import os
    rx, tx = _udp_pair()
    listen = free_port()
    scen = tmp_path / "faults.toml"
    scen.write_text(f'seed = 4\n\n[[link_faults]]\nlisten = "udpin:127.0.0.1:{listen}"\n'
                    f'to = "udpout:127.0.0.1:{rx.getsockname()[1]}"\nloss = 0.5\ncuts = [[30.0, 1.0]]\n')
    p = subprocess.Popen(SFLY + ["faultproxy", "--scenario", str(scen), "--duration", "4"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        assert "faultproxy: 127.0.0.1:" in p.stdout.readline()
        got = 0
        for i in range(400):
            tx.sendto(b"%d" % i, ("127.0.0.1", listen))
            time.sleep(0.002)
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            try:
                rx.recv(64)
                got += 1
            except socket.timeout:
                break
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert 140 < got < 260, got
    assert f"forward 400 in, {got} out, {400 - got} lost" in out, out
    scen.write_text('[[link_faults]]\nlisten = "udpin:127.0.0.1:0"\nto = "tcp:127.0.0.1:9"\n')
    r = subprocess.run(SFLY + ["faultproxy", "--scenario", str(scen)], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1 and "[[link_faults]] #1" in r.stderr and r.stderr.count("\n") == 1, r.stderr
