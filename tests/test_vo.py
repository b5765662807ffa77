"""The companion's visual odometry on flights recorded by the simulator, scored with evo."""
import dataclasses
import subprocess

import cv2
import numpy as np
import pytest

from companion.survey import SurveyPath
from companion.vo import PinholeCamera, VisualOdometry, VoState
from companion.vo.features import Describer, ic_angles
from companion.vo.odometry import GyroIntegrator
from conftest import ROOT, SFLY
from tools.record import record
from tools.sequences import SEQUENCES
from tools.vo import camera_groundtruth, evaluate, run_vo

pytestmark = [pytest.mark.timeout(900),        # the fixtures fly and render half a minute each
              pytest.mark.xdist_group("vo")]   # and are made once (xdist makes them per worker)

@pytest.fixture(scope="module")
def short_flight(tmp_path_factory):
    """Take-off, 5 m sideways with a 60 deg turn and a climb, back: 30 s of simulated flight."""
    out = tmp_path_factory.mktemp("vo") / "short"
    path = SurveyPath(np.array([(0, 0, -3, 0), (3, 2, -4, 1.0), (0, 4, -3.5, 0.3), (0, 0, -3, 0.0)], float), 1.0)
    record(out, seed=3, duration_s=8.0 + path.duration_s() + 1.0, stereo=False, path=path)
    return out


@pytest.fixture(scope="module")
def tarp_flight(tmp_path_factory):
    """Out over the plain tarpaulin (nothing to track), a hold, and back over the apron."""
    out = tmp_path_factory.mktemp("vo") / "tarp"
    seq = dataclasses.replace(SEQUENCES["textureless"], speed_mps=1.5,
                              rows=((0, 0, -3, 0, 0), (0, 0, -2.5, 0, 0), (-8, 5, -2.5, 0, 2), (0, 0, -2.5, 0, 2)))
    path = seq.path()
    record(out, seed=1, duration_s=8.0 + path.duration_s() + 0.5, stereo=False, path=path, world=seq.world)
    return out


def test_vo_tracks_a_short_flight_and_evo_scores_it(short_flight):
    run = run_vo(short_flight)
    states = [r.state for r in run.results]
    assert states[0] == VoState.INITIALISING
    first = states.index(VoState.TRACKING)
    assert run.results[first].t_ns < 4e9                       # initialised during the climb after take-off
    assert run.summary["losses"] == 0 and run.summary["keyframes"] >= 5
    for r in run.results[first:]:
        assert r.state == VoState.TRACKING and r.T_wc is not None and r.inliers >= 15 and 0 < r.quality <= 1
        assert r.cov is not None and np.all(np.linalg.eigvalsh(r.cov) > 0)
    e = evaluate(short_flight, run.results)
    assert e["posed_fraction"] > 0.85
    assert e["ate_rmse_m"] < 0.1 and e["ate_pct_of_path"] < 1.0, e
    # up to scale: the world unit is the initial baseline, not a metre
    assert not 0.8 < e["scale"] < 1.25


def test_sfly_vo_writes_a_tum_trajectory_evo_reads(short_flight, tmp_path):
    from evo.tools import file_interface
    out = tmp_path / "traj.tum"
    r = subprocess.run(SFLY + ["vo", str(short_flight), "--out", str(out)], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""                                        # quiet: no terminal, no progress bar
    line = r.stdout.splitlines()[0]
    assert "keyframes" in line and "tracking lost 0 times" in line and "frames/s" in line, line
    traj = file_interface.read_tum_trajectory_file(str(out))
    n_poses = int(line.split(" keyframes, ")[1].split(" poses")[0])
    assert len(traj.timestamps) == n_poses > 500
    frames = np.loadtxt(short_flight / "mav0" / "cam0" / "data.csv", delimiter=",", dtype=np.int64,
                        usecols=0, comments="#")
    assert set(np.round(traj.timestamps * 1e9).astype(np.int64)) <= set(frames.tolist())


def test_over_the_tarp_it_reports_loss_and_relocalises_on_the_way_back(tarp_flight):
    run = run_vo(tarp_flight)
    t_gt, p_cam, _ = camera_groundtruth(tarp_flight)
    from bridge.worldgen import TARP_NED
    (n0, n1), (e0, e1) = TARP_NED
    over = []
    for r in run.results:
        i = min(np.searchsorted(t_gt, r.t_ns), len(t_gt) - 1)
        n, e, d = p_cam[i]
        # the camera's whole view (about 1.2 m x 0.75 m of ground per metre of height) on the tarp
        over.append(n0 + 1.3 * -d < n < n1 - 1.3 * -d and e0 + 1.3 * -d < e < e1 - 1.3 * -d)
    over = np.array(over)
    assert over.sum() > 60
    assert all(r.T_wc is None for r, o in zip(run.results, over) if o)          # no pose where nothing is seen
    assert run.summary["losses"] >= 1 and run.summary["relocalisations"] >= 1, run.summary
    last_over = np.flatnonzero(over)[-1]
    reloc = [k for k, r in enumerate(run.results) if r.state == VoState.RELOCALISED]
    assert reloc and reloc[0] > last_over
    # every pose given, before and after the loss, agrees with the truth in one Sim(3) frame
    e = evaluate(tarp_flight, run.results)
    assert e["ate_rmse_m"] < 0.1, e


def test_gyro_integration_gives_the_camera_rotation():
    R_bc = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])   # cam0's: camera z = body z (down)
    g = GyroIntegrator(R_bc)
    t = np.arange(0, 40_000_001, 5_000_000, dtype=np.int64)           # 200 Hz
    gyro = np.tile([0.0, 0.0, 0.5], (len(t), 1))                       # yaw right at 0.5 rad/s
    R = g.camera_rotation(3_000_000, 36_333_333, t, gyro)
    angle = 0.5 * 33_333_333e-9
    # the body yaws about its z, which is the camera's z: a static direction turns the other way
    expect = cv2.Rodrigues(np.array([0.0, 0.0, -angle]))[0]
    assert np.allclose(R, expect, atol=1e-9)
    assert g.camera_rotation(0, 50_000_000, t, gyro) is None          # not covered by samples
    # random rates and a bias: GTSAM's preintegration is the product of the intervals' exponentials
    rng = np.random.default_rng(4)
    t = np.arange(0, 40_000_001, 1_000_000, dtype=np.int64)
    gyro = rng.normal(0.0, 0.8, (len(t), 3))
    g.bias_rps = np.array([0.01, -0.02, 0.005])
    R = np.eye(3)
    for k in range(3, 37):
        a, b = max(t[k], 3_400_000), min(t[k + 1], 36_333_333)
        R = R @ cv2.Rodrigues((0.5 * (gyro[k] + gyro[k + 1]) - g.bias_rps) * (b - a) * 1e-9)[0]
    assert np.allclose(g.camera_rotation(3_400_000, 36_333_333, t, gyro), (R_bc.T @ R @ R_bc).T, atol=1e-12)


def test_camera_round_trip_and_rotation_invariant_descriptors():
    cam = PinholeCamera(752, 480, 458.654, 457.296, 367.215, 248.375, (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))
    px = np.array([[10.0, 12.0], [376.0, 240.0], [740.0, 470.0]], np.float32)
    assert np.allclose(cam.project(cam.undistort(px)), px, atol=1e-3)
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur((rng.random((240, 240)) * 255).astype(np.uint8), (5, 5), 1.5)
    rot = cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE)
    p = np.array([[120.0, 120.0], [80.0, 150.0], [160.0, 90.0]], np.float32)
    # (x, y) -> (H - 1 - y, x) under a clockwise quarter turn
    q = np.column_stack([239 - p[:, 1], p[:, 0]]).astype(np.float32)
    a, b = ic_angles(img, p), ic_angles(rot, q)
    assert np.allclose(((b - a) - 90 + 180) % 360 - 180, 0, atol=3)
    d = Describer()
    ia, da = d.describe(img, p)
    ib, db = d.describe(rot, q)
    ham = [bin(int(x)).count("1") for x in np.bitwise_xor(da, db).ravel()]
    assert np.sum(ham) / len(ia) < 40                                  # the same corners still match


def test_vo_rejects_what_it_cannot_use():
    vo = VisualOdometry(PinholeCamera(752, 480, 458.0, 457.0, 367.0, 248.0))
    with pytest.raises(ValueError, match="mono uint8"):
        vo.process(0, np.zeros((480, 752, 3), np.uint8))
    black = np.zeros((480, 752), np.uint8)
    for k in range(5):
        r = vo.process(k * 33_333_333, black)
        assert r.state == VoState.INITIALISING and r.T_wc is None


@pytest.mark.parametrize("setup, message", [
    (lambda d: d, "no such folder"),
    (lambda d: (d.mkdir(), d)[1], "mav0"),
])
def test_sfly_vo_bad_folder_is_one_clear_line(tmp_path, setup, message):
    folder = setup(tmp_path / "nothing")
    r = subprocess.run(SFLY + ["vo", str(folder), "--out", str(tmp_path / "t.tum")], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_pose_refinement_with_a_rotation_prior_and_the_pairs_within_a_radius():
    from companion.vo.odometry import _pairs_within, _so3_exp, refine_pose
    rng = np.random.default_rng(2)
    Xw = np.column_stack([rng.uniform(-20, 20, 80), rng.uniform(-15, 15, 80), rng.uniform(75, 85, 80)])
    R_true, t_true = _so3_exp([0.02, -0.01, 0.3]), np.array([0.5, -0.3, 1.0])
    Xc = Xw @ R_true.T + t_true
    x = Xc[:, :2] / Xc[:, 2:3] + rng.normal(0, 0.5 / 458.0, (80, 2))
    R0, t0 = _so3_exp([0.03, 0.02, 0.28]) @ R_true, t_true + 0.5
    R, t = refine_pose(Xw, x, R0, t0, 1.0 / 458.0, R_true, 1e-4, iterations=8)
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(R @ R_true.T)[0])) < 0.02
    assert np.linalg.norm(t - t_true) < 0.05
    a, b = rng.random((200, 2)) * 700, rng.random((1500, 2)) * 700
    i, j, d = _pairs_within(a, b, 8.0)
    D = np.linalg.norm(a[:, None] - b[None], axis=2)
    assert set(zip(i.tolist(), j.tolist())) == set(zip(*map(lambda v: v.tolist(), np.nonzero(D < 8.0))))
    assert np.allclose(d, D[i, j])
