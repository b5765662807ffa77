"""Shared test helpers: free loopback ports, so two test runs on one machine do not collide."""
import socket
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SFLY = [sys.executable, "-m", "tools.cli"]


def rerun_verify_and_list(rrd: Path) -> str:
    """Check a recording with the viewer's own loader (`rerun rrd verify`) and return `rerun rrd print`'s listing."""
    import os
    from tools.runcheck import rerun_exe, rerun_verify
    err = rerun_verify(rrd, footers=True)
    assert not err, err
    return subprocess.run([rerun_exe(), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, RERUN_ANALYTICS="0")).stdout


def wait_until(cond, timeout_s: float = 3.0, poll_s: float = 0.01) -> bool:
    """Poll `cond` until it holds or `timeout_s` has passed (wall time); its last answer."""
    import time
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(poll_s)
    return cond()


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port the OS has just handed out on 127.0.0.1 (bound to 0, then released)."""
    from common.links import free_port as free
    return free(kind)


@contextmanager
def running_sim(scenario, gcs_url: str | None, *, speed: float, out_dir: Path | None = None):
    """A tools.sim.Simulation running until stopped in a thread (state_root none), for a GCS or
    MAVSDK in the test's thread; on leaving: stopped, finished (its run folder closed), and any
    exception it raised re-raised."""
    import threading
    from tools.sim import Simulation
    sim = Simulation(scenario, gcs_url=gcs_url, out_dir=out_dir, speed=speed, state_root=None)
    stop = threading.Event()
    failure = []

    def run():
        try:
            sim.run(None, should_stop=stop.is_set)
        except Exception as exc:
            failure.append(exc)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        yield sim
    finally:
        stop.set()
        th.join(timeout=10)
        sim.finish()
    assert not failure, failure


def pymavlink_peer(url: str, timeout_s: float = 20.0):
    """A pymavlink connection (sysid 1, compid 1) to a TCP server that may not be listening yet:
    tried again until `timeout_s`; None if it never was."""
    import time
    from pymavlink import mavutil
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            return mavutil.mavlink_connection(url, source_system=1, source_component=1, retries=0)
        except OSError:
            time.sleep(0.1)
    return None


@pytest.fixture
def udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


@pytest.fixture
def tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)


# ----------------------------------------------------------------------------------------- the team recording

TEAM_RECORDING_TIMEOUT_S = 1200     # the recording takes ~2 min on an idle 2-core machine; more when it is shared


@pytest.fixture(scope="session")
def team_recording(tmp_path_factory) -> Path:
    """A short three-vehicle recording made once per test session: `sfly record --vehicles 3 --short
    --seed 1` (companion.survey.TEAM_SHORT: ~20 s of survey per vehicle over the apron around the
    pads, every path looping through its start and crossing the others, 4-7 m up), the folder
    DIR/mav1 .. DIR/mav3, each a EuRoC data set (mav0/cam0 30 Hz, cam1 + cam2 the nadir stereo pair
    at 3 Hz, imu0, state_groundtruth_estimate0 in the common world frame, vo0 with the onboard VO's
    frame poses and keyframes) with groundtruth.tum and run.rrd, and DIR/record.json (the paths in
    the world frame, each vehicle's summary). Shared by tests/test_record.py and the mapper's tests;
    read it, do not write into it."""
    import subprocess
    out = tmp_path_factory.mktemp("team") / "rec"
    r = subprocess.run(SFLY + ["record", "--vehicles", "3", "--short", "--seed", "1", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=TEAM_RECORDING_TIMEOUT_S)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def shadow(src, dst):
    """A copy of a folder made of symbolic links (files) and real directories, so that single files
    can be replaced in it without copying the images."""
    for p in sorted(src.rglob("*")):
        q = dst / p.relative_to(src)
        if p.is_dir():
            q.mkdir(parents=True, exist_ok=True)
        else:
            q.parent.mkdir(parents=True, exist_ok=True)
            q.symlink_to(p.resolve())


def replace_file(path, data: bytes):
    path.unlink()
    path.write_bytes(data)


@pytest.fixture(scope="session")
def other_world(tmp_path_factory):
    """One vehicle over another world (seed 9): its data never overlaps the team's. The first
    25 s of its short survey (the whole is 44 s): what the checks need is a vehicle's keyframes
    and stereo pairs from elsewhere, not all of them."""
    out = tmp_path_factory.mktemp("other") / "rec"
    r = subprocess.run(SFLY + ["record", "--short", "--seed", "9", "--duration", "25", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


@pytest.fixture(scope="session")
def team_map(team_recording, other_world, tmp_path_factory):
    """`sfly map` over the team plus a fourth vehicle from another world, with a corrupt stereo
    image, a corrupt keyframe image and the fourth vehicle's cam0 calibration changed."""
    base = tmp_path_factory.mktemp("teammap")
    data = base / "data"
    for k in (1, 2, 3):
        shadow(team_recording / f"mav{k}", data / f"mav{k}")
    shadow(other_world, data / "mav4")
    cam1 = sorted((data / "mav2" / "mav0" / "cam1" / "data").iterdir())[5]
    replace_file(cam1, b"\x89PNG\r\n\x1a\n but then nothing of the kind")
    kf_t = (data / "mav1" / "mav0" / "vo0" / "keyframes.csv").read_text().splitlines()[3].split(",")[0]
    replace_file(data / "mav1" / "mav0" / "cam0" / "data" / f"{kf_t}.png", b"garbage")
    yaml = data / "mav4" / "mav0" / "cam0" / "sensor.yaml"
    text = yaml.read_text()
    replace_file(yaml, text.replace("458.654", "460.0").encode())
    out = base / "map"
    r = subprocess.run(SFLY + ["map", str(data), "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                       timeout=1200)
    return out, r


SHARED_RECORDINGS = {"team_recording", "other_world", "team_map"}


def pytest_configure(config):
    """The closed loop's and the renderer's numba kernels compiled (or loaded from numba's cache)
    once, in the controller before the workers start, the renderer's in a process beside it: on
    a clean clone the first compiles take ~10 s and ~35 s, and they would otherwise fall inside
    whichever tests or spawned processes build an FCU or a camera first, each of those started
    together compiling them again (the team recording's three vehicles, the other worker's)."""
    if not hasattr(config, "workerinput"):
        from tools.warm import warm_up_kernels
        renderer = subprocess.Popen([sys.executable, "-c", "from tools.warm import warm_up_renderer; warm_up_renderer()"],
                                    cwd=ROOT)
        try:
            warm_up_kernels()
            renderer.wait(timeout=900)
        finally:
            if renderer.poll() is None:
                renderer.kill()
                renderer.wait()


def pytest_collection_modifyitems(items):
    """A test that uses the team recording may be the one that makes it: give it the time for that.
    Under pytest-xdist (`-n 2 --dist loadgroup`, the default: pyproject.toml) session fixtures are
    made once per worker, so every user of the recording goes to one worker, in one group."""
    for item in items:
        if SHARED_RECORDINGS & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.timeout(TEAM_RECORDING_TIMEOUT_S + 300))
            item.add_marker(pytest.mark.xdist_group("team_recording"))


def pytest_runtest_logreport(report):
    """SFLY_TEST_TIMES=FILE: one JSON line per test phase (worker, test, phase, start, seconds), to
    see how the suite's time falls on the workers (tools/bench/suite_balance.py reads it)."""
    import json
    import os
    path = os.environ.get("SFLY_TEST_TIMES")
    if not path or hasattr(report, "node"):       # (under xdist the controller's copy of a worker's report)
        return
    row = {"worker": os.environ.get("PYTEST_XDIST_WORKER", "main"), "test": report.nodeid, "phase": report.when,
           "start": round(getattr(report, "start", 0.0), 3), "s": round(report.duration, 3), "outcome": report.outcome}
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
