"""The FCU and a companion in another process kept on the same HIL exchanges (common.lockstep),
over real TCP on loopback: the protocol's order, a companion that leaves or never comes, the
frames of each exchange, the lossless frame link, and a vehicle that flies the same bytes in one,
two and three processes."""
import logging
import random
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.framelink import FrameReceiver, FrameSender, MONO8, WireFrame
from common.links import open_link
from common.lockstep import CompanionEnd, CompanionSync, FcuGate, LockstepFrames
from common.mavlink_io import MavEndpoint

STEP_US = 1000


def _pair():
    """An FCU endpoint listening on loopback and a companion endpoint connected to it."""
    srv = open_link("tcpin:127.0.0.1:0")
    cli = open_link(f"tcp:127.0.0.1:{srv.local_address[1]}")
    fcu = MavEndpoint(srv, sysid=1, compid=1)
    comp = MavEndpoint(cli, sysid=1, compid=191)
    deadline = time.monotonic() + 5
    while not (srv.connected and cli.connected) and time.monotonic() < deadline:
        time.sleep(0.005)
    return fcu, comp


def _companion(comp_ep, ticks: int, seed: int, log_rows: list, stop_after: int | None = None):
    """A companion that sends, for each tick, a STATUSTEXT naming it (after a random delay), then
    its ready; and one message more after the ready (which belongs to the next exchange)."""
    rng = random.Random(seed)
    end = CompanionEnd(comp_ep)
    sync = CompanionSync([end])
    sync.hello()
    for _ in range(ticks):
        t = sync.advance(timeout_s=10)
        if t is None:
            return
        got = [m.text for m in end.receive() if m.get_type() == "STATUSTEXT"]
        log_rows.append((t, got))
        if stop_after is not None and t // 1_000_000 >= stop_after:
            comp_ep.link.close()
            return
        time.sleep(rng.choice([0.0, 0.0, 0.0005, 0.003]))
        end.send(comp_ep.mav.statustext_encode(6, f"for {t // 1000 + STEP_US}".encode()))
        sync.ready()


def test_the_fcu_sees_what_the_companion_sent_for_each_exchange_whatever_the_delays():
    fcu_ep, comp_ep = _pair()
    gate = FcuGate(fcu_ep, join_timeout_s=10)
    rows: list = []
    th = threading.Thread(target=_companion, args=(comp_ep, 60, 3, rows), daemon=True)
    th.start()
    seen = []
    for k in range(60):
        t_us = k * STEP_US
        fcu_ep.send(fcu_ep.mav.statustext_encode(6, f"fcu {t_us}".encode()))   # this exchange's telemetry
        msgs = gate.due(t_us)
        seen.append((t_us, [m.text for m in msgs if m.get_type() == "STATUSTEXT"]))
        gate.tick(t_us)
        if random.random() < 0.3:
            gate.buffer()                            # between exchanges: nothing is handed out early
    th.join(10)
    assert gate.state == "locked"
    # at each exchange exactly what the companion sent in reply to the one before
    assert seen[0] == (0, [])
    for t_us, texts in seen[1:]:
        assert texts == [f"for {t_us}"], (t_us, texts)
    # and the companion saw each exchange's telemetry before that exchange's tick
    for t_ns, texts in rows:
        assert texts == [f"fcu {t_ns // 1000}"]
    fcu_ep.link.close()
    comp_ep.link.close()


def test_a_companion_that_leaves_is_reported_once_and_the_fcu_goes_on(caplog):
    fcu_ep, comp_ep = _pair()
    gate = FcuGate(fcu_ep, join_timeout_s=10, name="companion")
    th = threading.Thread(target=_companion, args=(comp_ep, 100, 1, [], 5), daemon=True)
    th.start()
    with caplog.at_level(logging.WARNING, logger="common.lockstep"):
        t0 = time.monotonic()
        for k in range(20):
            gate.due(k * STEP_US)
            gate.tick(k * STEP_US)
        assert time.monotonic() - t0 < 5
    th.join(5)
    assert gate.state == "gone" and not gate.live
    lines = [r.getMessage() for r in caplog.records if "gone at t =" in r.getMessage()]
    assert len(lines) == 1 and "0.006 s" in lines[0], lines
    fcu_ep.link.close()


def test_a_companion_that_never_comes_is_one_error_line(caplog):
    srv = open_link("tcpin:127.0.0.1:0")
    gate = FcuGate(MavEndpoint(srv, sysid=1, compid=1), join_timeout_s=0.3, name="vehicle 1: companion")
    with caplog.at_level(logging.ERROR, logger="common.lockstep"):
        assert gate.due(0) == []
    assert gate.state == "gone"
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs == [f"vehicle 1: companion: nobody on {srv.url} after 0 s: flying without it"], msgs
    gate.tick(0)                                  # no ticks to nobody
    srv.close()


def _spec(name: str, rate_hz: float, exposure_s: float):
    from airframes.spec import CameraSpec, Exposure
    return CameraSpec(name, 16, 8, rate_hz, 10.0, 10.0, 8.0, 4.0, (0.0, 0.0, 0.0, 0.0),
                      ((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1)),
                      exposure=Exposure(exposure_s=exposure_s))


def test_an_exchanges_frames_are_released_with_it_and_only_then():
    specs = [_spec("cam0", 20.0, 0.002), _spec("cam1", 10.0, 0.004)]
    srv = open_link("tcpin:127.0.0.1:0")
    rx = FrameReceiver(open_link(f"tcp:127.0.0.1:{srv.local_address[1]}"))
    tx = FrameSender(srv, lossless=True)
    frames = LockstepFrames(rx, specs)
    sent = {0: 0, 1: 0}
    released = []
    for k in range(0, 260):                    # 0.26 s of 1 kHz exchanges
        t_us = k * STEP_US
        for cam, spec in enumerate(specs):     # the rig's rule: frame n at the first exchange that closes it
            while spec.exposure_closed(sent[cam], t_us * 1e-6):
                img = np.full((8, 16), (sent[cam] * 7 + cam) % 256, np.uint8)
                tx.send(WireFrame(int(sent[cam] / spec.rate_hz * 1e9), cam, MONO8, img))
                sent[cam] += 1
        deadline = time.monotonic() + 5
        while True:
            frames.poll()
            if frames.complete(t_us * 1000):
                break
            assert time.monotonic() < deadline
            time.sleep(0.0005)
        for f in frames.frames():
            released.append((t_us, f.camera, f.t_ns))
    # every frame released at its own exchange, in order: 6 of cam0 (0, 50, ... 250 ms), 3 of cam1
    want = []
    for k in range(260):
        for cam, spec in enumerate(specs):
            for n in range(20):
                if spec.exposure_closed(n, k * STEP_US * 1e-6) and not spec.exposure_closed(n, (k - 1) * STEP_US * 1e-6):
                    want.append((k * STEP_US, spec.name, int(n / spec.rate_hz * 1e9)))
    assert released == want and len(want) == 9
    srv.close()


def test_the_lossless_frame_link_delivers_every_frame_and_gives_up_when_its_reader_goes():
    srv = open_link("tcpin:127.0.0.1:0")
    cli = open_link(f"tcp:127.0.0.1:{srv.local_address[1]}")
    tx = FrameSender(srv, lossless=True)
    rx = FrameReceiver(cli)
    got = []

    def reader(n):
        deadline = time.monotonic() + 20
        while len(got) < n and time.monotonic() < deadline:
            cli.wait_readable(0.05)
            got.extend(rx.receive())

    th = threading.Thread(target=reader, args=(12,), daemon=True)
    th.start()
    big = np.random.default_rng(1).integers(0, 255, (480, 752), dtype=np.uint8)   # 360 KB, more than a socket holds
    for i in range(12):
        tx.send(WireFrame(i, 0, MONO8, big))
    th.join(20)
    assert [f.t_ns for f in got] == list(range(12)) and all(np.array_equal(f.data, big) for f in got)
    assert tx.sent == 12 and tx.dropped == 0
    cli.close()                                       # the reader goes: the sender must not hang
    t0 = time.monotonic()
    for i in range(3):
        tx.send(WireFrame(100 + i, 0, MONO8, big))
    assert time.monotonic() - t0 < 5
    srv.close()


def test_the_fcu_answers_a_repeated_hil_sensor_without_ticking_again():
    import airframes
    from autopilot.fcu import Fcu, FcuConfig
    from common.links import memory_pair
    a, b = memory_pair("hil")
    sim = MavEndpoint(a, sysid=1, compid=51)
    fcu = Fcu(airframes.load("firefly", ""), FcuConfig(sysid=1), MavEndpoint(b, sysid=1, compid=1), [])
    msg = sim.mav.hil_sensor_encode(1000, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 20, 0x3F, 0)
    sim.send(msg)
    assert fcu.spin() == 1
    ticks = fcu._tick
    sim.receive()
    sim.send(msg)                                      # the bridge re-sent it: our answer was slow
    assert fcu.spin() == 0 and fcu.hil_repeats == 1 and fcu._tick == ticks
    answers = [m for m in sim.receive() if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert len(answers) == 1 and answers[0].time_usec == 1000


@pytest.mark.timeout(900)
def test_a_vehicle_flies_the_same_bytes_in_one_two_and_three_processes(tmp_path):
    DURATION_S = 9.5
    """9.5 s of a mission vehicle (take-off on vision, the VO started, the exploration begun at 7 s), in
    one process, in two (sim half + FCU, companion) and in three (bridge, FCU, companion): the
    truth, the estimate and the commanded reference are the same to the byte."""
    from tools.mission import MissionOptions, run_mission
    outs = {n: tmp_path / f"p{n}" for n in (1, 2, 3)}
    errors = {}

    def run(n):
        try:
            run_mission(outs[n], MissionOptions(vehicles=1, survey="pads", gcs_url=None, ground=False, duration_s=DURATION_S,
                                                processes_per_vehicle=n))
        except Exception as exc:            # reported below
            errors[n] = exc

    threads = [threading.Thread(target=run, args=(n,)) for n in (1, 2, 3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(880)
    assert not errors, errors
    for name in ("groundtruth_local.tum", "estimate_local.tum", "reference.tum"):
        one = (outs[1] / "mav1" / name).read_bytes()
        assert len(one.splitlines()) > 50, name            # the reference: from 7.5 s, at 50 Hz
        for n in (2, 3):
            assert (outs[n] / "mav1" / name).read_bytes() == one, (name, n)
    import json
    for n in (2, 3):
        v = json.loads((outs[n] / "mav1" / "vehicle.json").read_text())
        assert v["sim_time_s"] == pytest.approx(DURATION_S, abs=0.002)
        sim = json.loads((outs[n] / "mav1" / "sim.json").read_text())
        links = sim["companion_links"]
        assert {x["state"] for x in links.values()} == {"locked"}, links
        assert all(x["ticks"] > 150 * DURATION_S for x in links.values()), links      # ~220 of the 1000 exchanges a second
    assert Path(outs[3] / "mav1" / "fcu.json").is_file()
