"""The vision loop in real time, as the hardware runs it (issue 20 section 3): `sfly bridge
--realtime` with cam0 on the frame link, `sfly autopilot` with the companion's link, `sfly
companion` (VO + EKF + NMPC), three processes on the wall clock, the HIL link over a virtual
serial pair at 921,600 baud. The share on time is the benchmark's figure
(`python -m tools.bench.vision_flight --realtime`); here every exchange and frame is accounted
for and the loop closes: the companion's estimate flies the vehicle."""
import json
import os
import signal
import socket
import subprocess
import time

import numpy as np
import pytest

from conftest import ROOT, SFLY
from tools import realtime_flight
from tools.recorder import read_tum

# The free-running loop keeps to the wall clock; a campaign runs several processes at once: never
# the two side by side on this machine's two cores (one xdist worker runs the group in turn)
pytestmark = pytest.mark.xdist_group("wall_clock")


def test_the_vision_loop_flies_in_real_time_in_three_processes_over_serial(tmp_path):
    r = realtime_flight.run(tmp_path, trajectory="short", duration_s=16.0, serial=True, timeout_s=180.0)
    assert r["companion_ended"] in ("stopped", "the FCU's clock stopped"), r      # the bridge ended the run
    assert r["simulated_s"] >= 15.9 and r["fcu_time_s"] >= 15.5, r
    # the bridge ran on the wall clock at 250 Hz: every exchange counted, late or not
    assert abs(r["exchanges"] - 250 * r["simulated_s"]) <= 2, r
    assert 0 <= r["exchanges_late"] <= r["exchanges"]
    assert r["simulated_s"] <= r["wall_s"] + 1.0            # never faster than the wall clock
    # every frame cam0 exposed (30 Hz) was rendered or counted as not rendered; the companion got them
    assert abs(r["frames_rendered"] + r["frames_not_rendered"] - 30 * r["simulated_s"]) <= 3, r
    assert r["frames_received"] >= 0.9 * r["frames_rendered"], r
    assert 0 <= r["frames_late_companion"] <= r["frames_received"]
    # each frame received went through the VO or was skipped (counted) while the VO was behind:
    # in real time a loaded machine costs frames, never the loop (the suite's other worker loads it)
    waiting = r["frames_received"] - r["vo_frames"] - r["frames_skipped_by_vo"]
    assert 0 <= waiting <= 4, r
    assert r["vo_frames"] >= 0.3 * r["frames_received"], r
    # the loop closed on vision: it took off on the pilot's plan, the companion took over at 7 s
    # and followed the path on its estimate, which stayed with the truth
    truth = read_tum(tmp_path / "bridge" / "groundtruth.tum")
    assert -truth[:, 3].min() > 2.5
    c = json.loads((tmp_path / "companion" / "companion.json").read_text())
    assert c["engaged_s"] is not None and 7.0 <= c["engaged_s"] < 10.0, c["engaged_s"]
    est = read_tum(tmp_path / "companion" / "estimate.tum")
    p = np.column_stack([np.interp(est[-1, 0], truth[:, 0], truth[:, 1 + i]) for i in range(3)])
    assert np.linalg.norm(est[-1, 1:4] - p[0]) < 0.5
    assert r["tracking_rms_m"] < 0.5, r
    # the HIL link was the serial pair, and PX4's rate came from the scenario, not from a guess
    assert "250 Hz" in (tmp_path / "bridge.log").read_text()
    assert (tmp_path / "companion" / "companion.tlog").stat().st_size > 10_000


def test_companion_without_its_links_says_so_in_one_line(tmp_path):
    """Bad input: a wrong URL is one line; a scenario without cam0 is one line."""
    r = subprocess.run(SFLY + ["companion", "--frames", "bogus:1", "--out", str(tmp_path / "a")], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "sfly companion: error:" in r.stderr, r.stderr
    scen = tmp_path / "nocam.toml"
    scen.write_text('cameras = []\n')
    r = subprocess.run(SFLY + ["companion", "--frames", "tcp:127.0.0.1:9", "--scenario", str(scen),
                               "--out", str(tmp_path / "b")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "cam0" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_companion_stops_cleanly_when_its_fcu_never_comes(tmp_path):
    """Ctrl-C before the FCU is there: a summary line, the files written, exit 0."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = tmp_path / "stdout.txt"
    with open(log, "w") as f:
        p = subprocess.Popen(SFLY + ["companion", "--fcu", f"tcp:127.0.0.1:{port}", "--frames",
                                     f"tcp:127.0.0.1:{port}", "--out", str(tmp_path / "run")], cwd=ROOT, stdout=f,
                             stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            t_end = time.monotonic() + 90
            while "companion: ready" not in log.read_text() and time.monotonic() < t_end and p.poll() is None:
                time.sleep(0.1)
            p.send_signal(signal.SIGINT)
            _, err = p.communicate(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
    assert p.returncode == 0, err
    assert "companion: stopped before the links came up" in log.read_text(), log.read_text()
    assert (tmp_path / "run" / "companion.json").is_file() and (tmp_path / "run" / "estimate.tum").is_file()
