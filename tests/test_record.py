"""`sfly record`: a EuRoC data set written and read back by our reader and evo.

The one-vehicle recording here is 4 s (take-off: the survey node takes over at 8 s), enough for
the EuRoC writer, evo and the Rerun recording. The survey itself (SurveyNode flying its path to
the end, `survey_completed`, `collisions`) is checked on the team recording below
(tests/conftest.py `team_recording`: three vehicles fly their surveys to the end)."""
import subprocess

import numpy as np
import pytest

from conftest import ROOT, SFLY


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "seq"
    r = subprocess.run(SFLY + ["record", "--duration", "4", "--mono", "--seed", "2", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "EuRoC data set" in r.stdout
    return out


def test_record_writes_a_euroc_folder_the_companion_reads(dataset):
    from companion.camera import EurocSource
    from companion.euroc import EurocReader
    reader = EurocReader(dataset)
    cam = reader.cameras["cam0"]
    assert (cam.width, cam.height, cam.rate_hz) == (752, 480, 30.0)
    frames = list(EurocSource(dataset).frames())
    assert len(frames) == pytest.approx(4 * 30, abs=2)
    t = np.array([f.t_ns for f in frames])
    assert np.all(np.diff(t) > 0) and np.allclose(np.diff(t), 1e9 / 30, atol=1.1e6)     # on the 1 ms grid
    assert frames[-1].image.shape == (480, 752) and frames[-1].image.std() > 5                # a textured view
    imu = reader.imu_arrays()
    assert len(imu[0]) == pytest.approx(4 * 200, abs=2) and np.all(np.diff(imu[0]) == 5_000_000)
    assert np.abs(np.median(imu[2][:, 2]) + 9.81) < 0.2                                        # specific force, FRD
    gt = reader.groundtruth_arrays()
    assert np.all(np.diff(gt["t_ns"]) == 5_000_000)
    assert reader.imu_info.gyro_noise_density == pytest.approx(1.6968e-4)


def test_evo_reads_the_ground_truth(dataset):
    from evo.tools import file_interface
    traj = file_interface.read_euroc_csv_trajectory(str(dataset / "mav0" / "state_groundtruth_estimate0" / "data.csv"))
    tum = file_interface.read_tum_trajectory_file(str(dataset / "groundtruth.tum"))
    assert len(traj.timestamps) == len(tum.timestamps) > 700
    assert np.allclose(traj.positions_xyz, tum.positions_xyz)
    assert traj.positions_xyz[-1, 2] < -0.5                     # climbing (NED z up is negative)


def test_frames_go_into_the_rerun_recording(dataset):
    from conftest import rerun_verify_and_list
    listing = rerun_verify_and_list(dataset / "run.rrd")
    assert "/world/vehicle1/cam0 - data columns: [EncodedImage:blob" in listing, listing[-1500:]
    assert "Pinhole:image_from_camera" in listing


@pytest.mark.parametrize("args, message", [
    (["--seed", "-1"], "seed = -1: must be an integer >= 0"),
    (["--seed", "-1", "--sequence", "hover"], "seed = -1: must be an integer >= 0"),
    (["--sequence", "loop-the-loop"], "loop-the-loop"),
])
def test_sfly_record_bad_input_is_one_line_and_exit_1(tmp_path, args, message):
    out = _refused_record(tmp_path / "seq", args, message)
    assert not (out / "mav0").exists()


def _refused_record(out, args, message):
    """`sfly record --out OUT ARGS` must end with exit 1 and one line saying `message`."""
    r = subprocess.run(SFLY + ["record", "--out", str(out)] + args, cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1 and lines[0].startswith("sfly record: error: ") \
        and message in lines[0], r.stderr
    return out


# ------------------------------------------------------------------------------- three vehicles

def test_team_recording_three_euroc_folders_with_vo_keyframes(team_recording):
    import json

    from companion.euroc import EurocReader
    from companion.keyframes import read_frame_poses, read_keyframes
    rec = json.loads((team_recording / "record.json").read_text())
    assert [v["name"] for v in rec["vehicles"]] == ["mav1", "mav2", "mav3"]
    assert all(n >= 1 for n in rec["crossings"].values()) and len(rec["crossings"]) == 3
    starts = []
    for v in rec["vehicles"]:
        s = v["summary"]
        assert s["survey_completed"] and s["collisions"] == 0, s
        mav = team_recording / v["name"]
        r = EurocReader(mav)
        assert set(r.cameras) == {"cam0", "cam1", "cam2"}
        cam0 = [t for t, _ in r.frames("cam0")]
        cam1, cam2 = [t for t, _ in r.frames("cam1")], [t for t, _ in r.frames("cam2")]
        assert cam1 == cam2 and set(cam1) <= set(cam0)                # the pair on cam0's trigger grid
        assert len(cam1) == pytest.approx(len(cam0) / 10, abs=2)      # 3 Hz against 30 Hz
        gt = r.groundtruth_arrays()
        starts.append(gt["p"][0])
        # the onboard VO: a pose row per cam0 frame, keyframes with features, descriptors and points
        t_pose, states, _ = read_frame_poses(mav / "mav0")
        assert list(t_pose) == cam0 and states.count("tracking") > 0.8 * len(states)
        kfs = list(read_keyframes(mav / "mav0"))
        assert len(kfs) >= 10 and [k.id for k in kfs] == sorted(k.id for k in kfs)
        assert all(k.vehicle == v["name"] and k.t_ns in set(cam0) for k in kfs)
        with_points = [k for k in kfs if len(k.points_id) >= 30]
        assert len(with_points) > 0.8 * len(kfs)
        # the VO's corners and up to 1000 ORB ones (few in the first keyframes, made low over the plain pad)
        assert np.median([k.n_features for k in kfs]) > 800
        g = np.array([k.accel_body_mps2 for k in kfs])                # mean specific force, body FRD: up is -z
        assert np.all(np.abs(np.linalg.norm(g, axis=1) - 9.81) < 3.0) and np.all(g[:, 2] < -7.0)
        assert abs(np.median(np.linalg.norm(g, axis=1)) - 9.81) < 0.5
        assert np.mean([np.all(np.isfinite(k.cov)) for k in kfs]) > 0.8
    starts = np.array(starts)
    # the ground truth of all three in one frame: vehicle 1's local NED; the pads 3 m apart along east
    assert np.allclose(starts[:, :2], [(0, 0), (0, 3), (0, 6)], atol=0.05)


def _tree(root):
    return {p.relative_to(root): p for p in root.rglob("*") if p.is_file() and p.name != "run.rrd"}


def test_team_recording_is_the_same_bit_for_bit_whatever_the_number_of_processes(tmp_path):
    from companion.survey import TEAM_SHORT
    from tools.record import record_team
    runs = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        runs[workers] = record_team(out, seed=2, vehicles=2, workers=workers, duration_s=4.0, survey=TEAM_SHORT)
    assert runs[1]["render_threads"] != runs[2]["render_threads"] or runs[1]["workers"] != runs[2]["workers"]
    a, b = _tree(tmp_path / "w1"), _tree(tmp_path / "w2")
    assert set(a) == set(b) and len(a) > 200
    different = [str(k) for k in sorted(a) if a[k].read_bytes() != b[k].read_bytes()]
    assert not different, different[:10]
    assert any(k.parts[-2:-1] == ("keyframes",) for k in a)       # the VO's keyframes are among them


def test_a_failing_vehicle_is_one_line_naming_it(tmp_path):
    from companion.survey import TEAM_SHORT, team_paths
    from common.config import Scenario
    from tools.record import RecordError, VehicleJob, run_jobs
    path = team_paths(1, 2, survey=TEAM_SHORT)[0]
    good = VehicleJob(tmp_path / "mav1", 1, 1, Scenario(), path, "firefighter", duration_s=0.01, stereo=False,
                      vo=False)
    bad = VehicleJob(tmp_path / "mav2", 2, 1, Scenario(), path, "no-such-world", duration_s=0.01)
    with pytest.raises(RecordError) as e:
        run_jobs([good, bad], workers=2)
    msg = str(e.value)
    assert msg.startswith("vehicle 2 (mav2): ") and "no-such-world" in msg and "\n" not in msg, msg
    broken = VehicleJob(tmp_path / "mav3", 3, 1, Scenario(), "not a path", "firefighter", duration_s=0.01)
    with pytest.raises(RecordError) as e:
        run_jobs([broken], workers=1)
    assert str(e.value).startswith("vehicle 3 (mav3): AttributeError: ") and "\n" not in str(e.value)


@pytest.mark.parametrize("args, message", [
    (["--vehicles", "3", "--sequence", "hover"], "--sequence names a one-vehicle flight"),
    (["--vehicles", "4"], "4 vehicles, but the area has 3 take-off pads"),
    (["--vehicles", "0"], "--vehicles 0: must be at least 1"),
    (["--vehicles", "2", "--workers", "0"], "--workers 0: must be at least 1"),
])
def test_sfly_record_team_bad_input_is_one_line(tmp_path, args, message):
    out = _refused_record(tmp_path / "team", args, message)
    assert not (out / "mav1").exists()
