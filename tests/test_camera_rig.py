"""The bridge's cameras: triggered on simulation time, handed to the companion in-process and over the
frame link between processes, and recorded in run.rrd."""
import dataclasses
import subprocess
import time

import numpy as np
import pytest

from airframes.firefly import CAM0
from bridge.camera import HeightFieldRenderer
from bridge.camera_rig import CameraRig
from bridge.world import World
from common.config import Scenario
from common.rotations import euler_to_quat
from conftest import ROOT, SFLY, rerun_verify_and_list
from test_processes import Proc


def flat_world() -> World:
    rng = np.random.default_rng(3)
    tex = (40 + 180 * rng.random((801, 801))).astype(np.uint8)
    return World(np.zeros((801, 801), np.float32), tex, 0.05, -20.0, -20.0)


def test_rig_triggers_on_the_rate_grid_and_renders_the_pose_at_mid_exposure():
    spec = dataclasses.replace(CAM0, time_offset_s=0.004,
                               exposure=dataclasses.replace(CAM0.exposure, exposure_s=0.006))
    rig = CameraRig([spec], HeightFieldRenderer(flat_world()), seed=1, noise=False, world_offset_ned_m=(1.0, 2.0))
    frames = []
    rig.add_sink(frames.append)
    q = euler_to_quat(0.0, 0.0, 0.3)
    for t_us in range(0, 200_001, 1000):                          # 0.2 s at 1 kHz, flying north at 1 m/s
        rig.on_state(t_us, q, np.array([t_us * 1e-6, 0.0, -3.0]))
    assert len(frames) == 6                                       # exposures opening at 0, 1/30, ... 5/30 s
    for k, f in enumerate(frames):
        mid_s = k / 30 + 0.003
        assert f.t_ns == round(k / 30 * 1e9) + 3_000_000 + 4_000_000      # mid-exposure + camera-IMU offset
        R, p = f.pose
        T = np.array(spec.T_body_camera)
        assert p == pytest.approx(np.array([mid_s + 1.0, 2.0, -3.0]) + R @ T[:3, :3].T @ T[:3, 3], abs=1e-9)
        assert f.image.shape == (480, 752) and f.image.std() > 10
    assert rig.frames == {"cam0": 6}


def test_building_the_rig_compiles_the_kernels_without_touching_the_noise_streams():
    """The rig compiles the render and exposure kernels when it is built (not in the first
    frame of a lockstep run); that must not draw from the cameras' seeded Generators, or a
    scenario and a seed would no longer give the frames they gave."""
    rig = CameraRig([CAM0, CAM0], HeightFieldRenderer(flat_world()), seed=7)
    fresh = np.random.default_rng(7).spawn(2)
    for model, g in zip(rig.models, fresh):
        assert model.rng.bit_generator.state == g.bit_generator.state


def test_a_failing_sink_is_dropped_and_the_others_keep_their_frames(caplog):
    rig = CameraRig([CAM0], HeightFieldRenderer(flat_world()), seed=1)
    good = []

    def broken(frame):
        raise OSError("disk full")
    rig.add_sink(broken)
    rig.add_sink(good.append)
    q = np.array([1.0, 0, 0, 0])
    for t_us in range(0, 100_001, 1000):
        rig.on_state(t_us, q, np.array([0.0, 0.0, -2.0]))
    assert len(good) == 3
    assert sum("disk full" in r.getMessage() for r in caplog.records) == 1


def test_sim_hands_frames_to_the_companion_and_records_them(tmp_path):
    from tools.sim import Simulation
    sc = Scenario(world="firefighter", duration_s=2.0, camera_time_offset_s=-0.002)
    sim = Simulation(sc, gcs_url=None, out_dir=tmp_path, speed=0)
    v = sim.vehicles[0]
    got = []
    while sim.t_us < 2_000_000:
        sim.run((sim.t_us + 100_000) * 1e-6)
        got += v.frames.take_all()
    summary = sim.finish()
    assert len(got) == 60 and v.frames.dropped == 0
    t = np.array([f.t_ns for f in got])
    assert np.array_equal(t, np.round(np.arange(60) / 30 * 1e9).astype(np.int64) + 1_000_000 - 2_000_000)
    assert all(f.camera == "cam0" and f.image.shape == (480, 752) for f in got)
    assert got[-1].image.std() > 10                     # the apron seen from 2 m
    assert summary["vehicles"][0]["camera_frames"] == {"cam0": 60}
    listing = rerun_verify_and_list(tmp_path / "run.rrd")
    assert "/world/vehicle1/cam0 - data columns: [EncodedImage:blob" in listing
    assert "/world/vehicle1 - data columns: [Transform3D" in listing   # the vehicle columns written at the end


def test_frames_cross_processes_on_the_frame_link(tcp_port, tmp_path):
    from common.framelink import FrameReceiver
    from common.links import open_link
    from companion.camera import SimulatorSource
    import socket
    with socket.socket() as s:                          # a second free port for the HIL link
        s.bind(("127.0.0.1", 0))
        hil_port = s.getsockname()[1]
    scenario = tmp_path / "w.toml"
    scenario.write_text('world = "firefighter"\n')
    bridge = Proc(["bridge", "--scenario", str(scenario), "--autopilot", f"tcpin:127.0.0.1:{hil_port}",
                   "--frames", f"tcpin:127.0.0.1:{tcp_port}", "--duration", "3", "--speed", "1"])
    autopilot = Proc(["autopilot", "--sim", f"tcp:127.0.0.1:{hil_port}", "--gcs", "none"])
    source = SimulatorSource(receiver=FrameReceiver(open_link(f"tcp:127.0.0.1:{tcp_port}")))
    frames = []
    try:
        deadline = time.monotonic() + 120
        while bridge.p.poll() is None and time.monotonic() < deadline:
            frames += list(source.frames())
            time.sleep(0.01)
        frames += list(source.frames())
        assert bridge.p.wait(timeout=30) == 0, "".join(bridge.stderr)
    finally:
        bridge.stop()
        autopilot.stop()
    out = bridge.p.stdout.read()
    assert '"cam0": 90' in out, out
    assert len(frames) >= 60, out                      # the client connects while the bridge boots
    t = np.array([f.t_ns for f in frames])
    assert np.all(np.diff(t) > 0)
    k = np.round((t - 1_000_000) / (1e9 / 30))
    assert np.array_equal(t - 1_000_000, np.round(k * 1e9 / 30).astype(np.int64))   # n / 30 s + half the exposure
    assert all(f.camera == "cam0" and f.image.shape == (480, 752) for f in frames)
    assert source.receiver.bad_frames == 0 and source.receiver.garbage_bytes == 0


@pytest.mark.parametrize("toml, args, message", [
    ('world = "firefighter"\ncameras = ["cam7"]\n', ["sim", "--duration", "1", "--gcs", "none"], "has no camera 'cam7'"),
    ('duration_s = 1.0\n', ["bridge", "--frames", "tcpin:127.0.0.1:1"], "--frames needs a world"),
    ('world = "no/such/folder"\n', ["sim", "--duration", "1", "--gcs", "none"], "not found"),
    ('world = "firefighter"\ncamera_time_offset_s = "soon"\n', ["sim", "--gcs", "none"], "camera_time_offset_s"),
])
def test_bad_camera_settings_are_one_clear_line(tmp_path, toml, args, message):
    scenario = tmp_path / "s.toml"
    scenario.write_text(toml)
    r = subprocess.run(SFLY + args + ["--scenario", str(scenario)], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1
    assert message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_the_rig_renders_on_one_numba_thread_unless_told_otherwise(monkeypatch):
    """A vehicle a core (the camera budget): the rig sets its thread's numba count to
    SFLY_RENDER_THREADS, default 1; the frames are the same whatever the count."""
    import threading
    import numba
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread on this machine (NUMBA_NUM_THREADS)")
    got = {}

    def build(name):
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        rig = CameraRig([CAM0], HeightFieldRenderer(flat_world()), seed=1)
        frames = []
        rig.add_sink(frames.append)
        for t_us in range(0, 40_001, 1000):
            rig.on_state(t_us, euler_to_quat(0.0, 0.0, 0.3), np.array([0.0, 0.0, -3.0]))
        got[name] = (numba.get_num_threads(), [f.image.tobytes() for f in frames])

    monkeypatch.delenv("SFLY_RENDER_THREADS", raising=False)
    t = threading.Thread(target=build, args=("default",))         # (numba's count is per thread)
    t.start()
    t.join(120)
    monkeypatch.setenv("SFLY_RENDER_THREADS", "2")
    t = threading.Thread(target=build, args=("two",))
    t.start()
    t.join(120)
    assert got["default"][0] == 1 and got["two"][0] == 2
    assert len(got["default"][1]) == 2 and got["default"][1] == got["two"][1]


@pytest.mark.parametrize("value", ["many", "0"])
def test_a_bad_render_thread_count_is_one_line(tmp_path, value):
    import os
    scenario = tmp_path / "s.toml"
    scenario.write_text('world = "firefighter"\nduration_s = 1.0\n')
    r = subprocess.run(SFLY + ["sim", "--gcs", "none", "--scenario", str(scenario), "--out", str(tmp_path / "o")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, SFLY_RENDER_THREADS=value))
    assert r.returncode == 1 and "SFLY_RENDER_THREADS" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
