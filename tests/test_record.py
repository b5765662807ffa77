"""`sfly record`: a short survey written as a EuRoC data set and read back by our reader and evo."""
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
    out = tmp_path / "seq"
    r = subprocess.run(SFLY + ["record", "--out", str(out)] + args, cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1 and lines[0].startswith("sfly record: error: ") \
        and message in lines[0], r.stderr
    assert not (out / "mav0").exists()
