"""EuRoC export/import round trip keeps every timestamp and pose; the files are the published
EuRoC ASL layout, field by field; evo reads them; real EuRoC files read back."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.euroc import (
    CameraInfo,
    EurocError,
    EurocReader,
    EurocWriter,
    GroundTruthSample,
    ImuInfo,
    ImuSample,
    read_tum_ns,
)

# The published headers, spelled out here (not imported) so that a drift in the module shows.
PUBLISHED_CAM_HEADER = "#timestamp [ns],filename"
PUBLISHED_IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                        "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
PUBLISHED_GT_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
                       "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
                       "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
                       "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]")

# ----------------------------------------------------------------------------------------
# Verbatim excerpts of the public EuRoC MAV data set, sequence MH_01_easy (ASL format;
# Burri et al., IJRR 2016, ETH Zurich ASL): the header and first two rows of each data.csv
# and the cam0 / imu0 / ground-truth sensor.yaml files. Images are not reproduced: the
# fixture writes small placeholder PNGs under the real names.
REAL_CAM0_CSV = """\
#timestamp [ns],filename
1403636579763555584,1403636579763555584.png
1403636579813555456,1403636579813555456.png
"""
REAL_IMU0_CSV = """\
#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]
1403636579758555392,-0.099134701513277898,0.14730578886832138,0.02722713633111154,8.1476917083333333,-0.37592158333333331,-2.4026292499999999
1403636579763555584,-0.099134701513277898,0.14032447186034408,0.029321531433504733,8.033280791666666,-0.40861041666666664,-2.4026292499999999
"""
REAL_GT_CSV = """\
#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]
1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,-0.082152,-0.027876,0.033207,0.800006,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593
1403636580843555328,4.688177,-1.786770,0.787350,0.534640,-0.152990,-0.826976,-0.082863,-0.029272,0.033992,0.804771,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593
"""
REAL_CAM0_YAML = """\
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""
REAL_IMU0_YAML = """\
#Default imu sensor yaml file
sensor_type: imu
comment: VI-Sensor IMU (ADIS16448)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 200

# inertial sensor noise model parameters (static)
gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]   ( gyro "white noise" )
gyroscope_random_walk: 1.9393e-05       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )
accelerometer_noise_density: 2.0000e-3  # [ m / s^2 / sqrt(Hz) ]   ( accel "white noise" )
accelerometer_random_walk: 3.0000e-3    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )
"""
REAL_GT_YAML = """\
# General sensor definitions.
sensor_type: visual-inertial
comment: The nonlinear least-squares batch solution over the Leica position and IMU measurements including time offset estimation. The orientation is only observed by the IMU.

# Sensor extrinsics wrt. the body-frame. This is the transformation of the
# tracking prima to the body frame.
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
"""


def write_real_excerpt(root: Path, variant: str) -> Path:
    """The excerpt as a sequence folder. Variants: as published; CRLF line endings; the
    `%YAML:1.0` first line that OpenCV-based pipelines (Kimera, msckf_mono) add to every
    sensor.yaml; spaces after the commas of the data rows."""
    mav0 = root / "MH_01_easy" / "mav0"
    files = {"cam0/data.csv": REAL_CAM0_CSV, "cam0/sensor.yaml": REAL_CAM0_YAML,
             "imu0/data.csv": REAL_IMU0_CSV, "imu0/sensor.yaml": REAL_IMU0_YAML,
             "state_groundtruth_estimate0/data.csv": REAL_GT_CSV,
             "state_groundtruth_estimate0/sensor.yaml": REAL_GT_YAML}
    for rel, text in files.items():
        if variant == "yaml_header" and rel.endswith(".yaml"):
            text = "%YAML:1.0\n" + text
        if variant == "spaces" and rel.endswith(".csv"):
            text = "\n".join(ln if ln.startswith("#") else ln.replace(",", ", ")
                             for ln in text.splitlines()) + "\n"
        if variant == "crlf":
            text = text.replace("\n", "\r\n")
        p = mav0 / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(text.encode("ascii"))
    from PIL import Image
    (mav0 / "cam0" / "data").mkdir()
    for t in (1403636579763555584, 1403636579813555456):
        Image.fromarray(np.full((6, 8), 128, np.uint8)).save(mav0 / "cam0" / "data" / f"{t}.png")
    return mav0.parent


# ----------------------------------------------------------------------------------------
# A synthetic data set: two cameras with a few small frames, 200 Hz IMU and ground truth for
# 3 s, integer-ns timestamps deliberately off any round grid.

T0_NS = 1_000_000_007
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])   # camera z = body x


def rigid(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


CAMS = [
    CameraInfo("cam0", 32, 24, 20.0, (30.5, 30.25, 15.75, 11.5), (-0.28, 0.07, 1.9e-4, 1.76e-05),
               rigid(R_BODY_CAM, [0.1, -0.055, 0.02]), comment="sfly-hil left camera"),
    CameraInfo("cam1", 32, 24, 20.0, (30.5, 30.25, 15.5, 11.75), (-0.27, 0.06, -1e-4, -3.5e-05),
               rigid(R_BODY_CAM, [0.1, 0.055, 0.02]), comment="sfly-hil right camera: stereo, 11 cm"),
]
IMU_INFO = ImuInfo(200.0, 1.6968e-04, 1.9393e-05, 2.0e-3, 3.0e-3, comment="sfly-hil IMU (ADIS16448 figures)")


def synthetic(n_imu: int = 600, n_frames: int = 4, seed: int = 1):
    rng = np.random.default_rng(seed)
    imu = [ImuSample(T0_NS + 5_000_000 * k, rng.normal(0, 0.3, 3), rng.normal([0, 0, -9.81], 0.5))
           for k in range(n_imu)]
    gt = []
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for k in range(n_imu):
        q = q + rng.normal(0, 0.01, 4)
        q /= np.linalg.norm(q)
        t = 0.005 * k
        gt.append(GroundTruthSample(T0_NS + 5_000_000 * k + 1, (np.sin(t), 0.5 * t, -0.12 - 0.3 * t), q,
                                    (np.cos(t), 0.5, -0.3), rng.normal(0, 1e-3, 3), rng.normal(0, 1e-2, 3)))
    frames = {c.name: [(T0_NS + 3 + 50_000_000 * k,
                        rng.integers(0, 256, (c.height, c.width), dtype=np.uint8)) for k in range(n_frames)]
              for c in CAMS}
    return imu, gt, frames


def write_synthetic(root: Path):
    imu, gt, frames = synthetic()
    with EurocWriter(root, imu=IMU_INFO) as w:
        for c in CAMS:
            w.add_camera(c)
        # Streamed as a recorder would: 50 ms of IMU and truth, then the frames of that instant.
        for k in range(len(frames["cam0"])):
            w.write_imu(imu[10 * k:10 * (k + 1)])
            w.write_groundtruth(gt[10 * k:10 * (k + 1)])
            for c in CAMS:
                w.write_frame(c.name, *frames[c.name][k])
        w.write_imu(imu[40:])
        w.write_groundtruth(gt[40:])
    return imu, gt, frames


@pytest.fixture
def dataset(tmp_path):
    root = tmp_path / "run"
    imu, gt, frames = write_synthetic(root)
    return root, imu, gt, frames


# ---------------------------------------------------------------------------------------- round trip

def test_round_trip_keeps_every_timestamp_and_pose(dataset):
    root, imu, gt, frames = dataset
    r = EurocReader(root)
    assert list(r.cameras) == ["cam0", "cam1"]
    for c in CAMS:
        assert r.cameras[c.name] == c                  # every field, T_BS bit for bit
        got = list(r.frames(c.name))
        assert [t for t, _ in got] == [t for t, _ in frames[c.name]]
        for (t, path), (_, img) in zip(got, frames[c.name]):
            assert path.name == f"{t}.png"
            back = r.load(path)
            assert back.dtype == np.uint8 and np.array_equal(back, img)
    assert r.imu_info == IMU_INFO
    assert r.imu() == imu                              # exact ns, floats exactly as written
    assert r.groundtruth() == gt
    t, g, a = r.imu_arrays()
    assert t.dtype == np.int64 and t.tolist() == [s.t_ns for s in imu]
    assert np.array_equal(g, [s.gyro_rps for s in imu]) and np.array_equal(a, [s.accel_mps2 for s in imu])
    # the mav0/ folder itself opens too
    assert EurocReader(root / "mav0").groundtruth() == gt


def test_groundtruth_tum_is_exact_to_the_nanosecond(dataset):
    root, _, gt, _ = dataset
    text = (root / "groundtruth.tum").read_text()
    first = text.splitlines()[1].split(" ")
    assert first[0] == "1.000000008" and len(first) == 8          # T0_NS + 1, seconds, 9 decimals
    t, p, q = read_tum_ns(root / "groundtruth.tum")
    assert t.tolist() == [s.t_ns for s in gt]
    assert np.array_equal(p, [s.p for s in gt]) and np.array_equal(q, [s.q_wxyz for s in gt])


def test_writer_streams_frames_and_rows_as_they_come(tmp_path):
    imu, gt, frames = synthetic(n_imu=20, n_frames=2)
    w = EurocWriter(tmp_path / "run", imu=IMU_INFO)
    w.add_camera(CAMS[0])
    t, img = frames["cam0"][0]
    png = w.write_frame("cam0", t, img)
    w.write_imu(imu[:5])
    w.write_groundtruth(gt[0])
    mav0 = tmp_path / "run" / "mav0"
    assert png == mav0 / "cam0" / "data" / f"{t}.png" and png.is_file()
    assert (mav0 / "cam0" / "data.csv").read_text().splitlines()[-1] == f"{t},{t}.png"
    assert len((mav0 / "imu0" / "data.csv").read_text().splitlines()) == 1 + 5
    assert len((tmp_path / "run" / "groundtruth.tum").read_text().splitlines()) == 1 + 1
    # issue 21 section 5: every sensor.yaml as soon as it is known, so a killed recording reads
    assert (mav0 / "cam0" / "sensor.yaml").is_file() and (mav0 / "imu0" / "sensor.yaml").is_file()
    w.close()
    w.close()                                                     # idempotent
    assert (mav0 / "cam0" / "sensor.yaml").is_file() and (mav0 / "body.yaml").is_file()


# ---------------------------------------------------------------------------------------- layout

def test_files_match_the_published_euroc_layout(dataset):
    root, imu, gt, frames = dataset
    files = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}
    expected = {"groundtruth.tum", "mav0/body.yaml",
                "mav0/imu0/data.csv", "mav0/imu0/sensor.yaml",
                "mav0/state_groundtruth_estimate0/data.csv", "mav0/state_groundtruth_estimate0/sensor.yaml"}
    for c in CAMS:
        expected |= {f"mav0/{c.name}/data.csv", f"mav0/{c.name}/sensor.yaml"}
        expected |= {f"mav0/{c.name}/data/{t}.png" for t, _ in frames[c.name]}
    assert files == expected

    mav0 = root / "mav0"
    for p in mav0.rglob("*.csv"):
        raw = p.read_bytes()
        assert b"\r" not in raw and raw.endswith(b"\n") and b", " not in raw.split(b"\n", 1)[1]
    for c in CAMS:
        lines = (mav0 / c.name / "data.csv").read_text().splitlines()
        assert lines[0] == PUBLISHED_CAM_HEADER
        assert lines[1:] == [f"{t},{t}.png" for t, _ in frames[c.name]]
    imu_lines = (mav0 / "imu0" / "data.csv").read_text().splitlines()
    assert imu_lines[0] == PUBLISHED_IMU_HEADER
    assert len(imu_lines) == 1 + len(imu) and all(len(ln.split(",")) == 7 for ln in imu_lines[1:])
    assert imu_lines[1].split(",")[0] == str(imu[0].t_ns)
    gt_lines = (mav0 / "state_groundtruth_estimate0" / "data.csv").read_text().splitlines()
    assert gt_lines[0] == PUBLISHED_GT_HEADER
    assert len(gt_lines) == 1 + len(gt) and all(len(ln.split(",")) == 17 for ln in gt_lines[1:])

    # sensor.yaml: plain YAML (no %YAML:1.0 line, as in the release), the published keys in the
    # published order, T_BS as rows/cols/data row-major.
    real_cam, real_imu, real_gt = (yaml.safe_load(t) for t in (REAL_CAM0_YAML, REAL_IMU0_YAML, REAL_GT_YAML))
    for c in CAMS:
        y = yaml.safe_load((mav0 / c.name / "sensor.yaml").read_text())
        assert list(y) == list(real_cam)
        assert y["sensor_type"] == "camera" and y["camera_model"] == "pinhole"
        assert y["distortion_model"] == "radial-tangential"
        assert y["comment"] == c.comment and y["rate_hz"] == 20 and y["resolution"] == [c.width, c.height]
        assert y["intrinsics"] == list(c.intrinsics) and y["distortion_coefficients"] == list(c.distortion)
        assert list(y["T_BS"]) == list(real_cam["T_BS"]) and (y["T_BS"]["rows"], y["T_BS"]["cols"]) == (4, 4)
        assert np.array_equal(np.reshape(y["T_BS"]["data"], (4, 4)), c.T_BS)
    y = yaml.safe_load((mav0 / "imu0" / "sensor.yaml").read_text())
    assert list(y) == list(real_imu) and y["sensor_type"] == "imu" and y["rate_hz"] == 200
    assert (y["gyroscope_noise_density"], y["gyroscope_random_walk"], y["accelerometer_noise_density"],
            y["accelerometer_random_walk"]) == (1.6968e-04, 1.9393e-05, 2.0e-3, 3.0e-3)
    assert np.array_equal(np.reshape(y["T_BS"]["data"], (4, 4)), np.eye(4))
    y = yaml.safe_load((mav0 / "state_groundtruth_estimate0" / "sensor.yaml").read_text())
    assert list(y) == list(real_gt) and np.array_equal(np.reshape(y["T_BS"]["data"], (4, 4)), np.eye(4))
    assert "NED" in y["comment"]
    assert list(yaml.safe_load((mav0 / "body.yaml").read_text())) == ["comment"]


def test_opencv_reads_the_files_as_its_loaders_do(dataset):
    """ORB-SLAM3, VINS-Fusion, Kimera and OpenVINS read sensor.yaml with cv::FileStorage and the
    PNGs with cv::imread."""
    cv2 = pytest.importorskip("cv2")
    root, _, _, frames = dataset
    for c in CAMS:
        fs = cv2.FileStorage(str(root / "mav0" / c.name / "sensor.yaml"), cv2.FILE_STORAGE_READ)
        data = fs.getNode("T_BS").getNode("data")
        assert [data.at(i).real() for i in range(data.size())] == c.T_BS.reshape(-1).tolist()
        assert [fs.getNode("intrinsics").at(i).real() for i in range(4)] == list(c.intrinsics)
        assert fs.getNode("comment").string() == c.comment
        fs.release()
        t, img = frames[c.name][0]
        assert np.array_equal(cv2.imread(str(root / "mav0" / c.name / "data" / f"{t}.png"),
                                         cv2.IMREAD_UNCHANGED), img)


def test_colour_frames_are_bgr_as_opencv_reads_them(tmp_path):
    cv2 = pytest.importorskip("cv2")
    info = CameraInfo("cam0", 4, 3, 10.0, (1, 1, 2, 1.5), (0, 0, 0, 0), np.eye(4))
    img = np.random.default_rng(3).integers(0, 256, (3, 4, 3), dtype=np.uint8)
    with EurocWriter(tmp_path / "run") as w:
        w.add_camera(info)
        png = w.write_frame("cam0", 5, img)
    assert np.array_equal(cv2.imread(str(png), cv2.IMREAD_UNCHANGED), img)
    assert np.array_equal(EurocReader(tmp_path / "run").load(png), img)


# ---------------------------------------------------------------------------------------- evo

def test_evo_reads_the_groundtruth_with_the_same_timestamps_and_poses(dataset):
    from evo.tools import file_interface

    root, _, gt, _ = dataset
    t_s = np.array([s.t_ns for s in gt]) / 1e9
    p = np.array([s.p for s in gt])
    q = np.array([s.q_wxyz for s in gt])
    for traj in (file_interface.read_euroc_csv_trajectory(
                     root / "mav0" / "state_groundtruth_estimate0" / "data.csv"),
                 file_interface.read_tum_trajectory_file(root / "groundtruth.tum")):
        assert traj.check()[0]
        assert np.array_equal(traj.timestamps, t_s)
        assert np.array_equal(traj.positions_xyz, p)
        assert np.array_equal(traj.orientations_quat_wxyz, q)


# ---------------------------------------------------------------------------------------- real files

@pytest.mark.parametrize("variant", ["published", "crlf", "yaml_header", "spaces"])
def test_reads_a_real_euroc_excerpt(tmp_path, variant):
    root = write_real_excerpt(tmp_path, variant)
    r = EurocReader(root)
    cam = r.cameras["cam0"]
    assert (cam.width, cam.height, cam.rate_hz) == (752, 480, 20.0)
    assert cam.intrinsics == (458.654, 457.296, 367.215, 248.375)
    assert cam.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
    assert cam.T_BS.shape == (4, 4) and cam.T_BS[0, 3] == -0.0216401454975 and cam.T_BS[2, 2] == 0.999660727178
    assert cam.comment == "VI-Sensor cam0 (MT9M034)"
    assert [t for t, _ in r.frames("cam0")] == [1403636579763555584, 1403636579813555456]
    assert r.load(next(r.frames("cam0"))[1]).shape == (6, 8)
    assert r.imu() == [
        ImuSample(1403636579758555392, (-0.099134701513277898, 0.14730578886832138, 0.02722713633111154),
                  (8.1476917083333333, -0.37592158333333331, -2.4026292499999999)),
        ImuSample(1403636579763555584, (-0.099134701513277898, 0.14032447186034408, 0.029321531433504733),
                  (8.033280791666666, -0.40861041666666664, -2.4026292499999999))]
    assert r.imu_info == ImuInfo(200.0, 1.6968e-04, 1.9393e-05, 2.0e-3, 3.0e-3, comment="VI-Sensor IMU (ADIS16448)")
    g = r.groundtruth()
    assert [s.t_ns for s in g] == [1403636580838555648, 1403636580843555328]
    assert g[0] == GroundTruthSample(1403636580838555648, (4.688319, -1.786938, 0.783338),
                                     (0.534108, -0.153029, -0.827383, -0.082152),
                                     (-0.027876, 0.033207, 0.800006), (-0.003172, 0.021267, 0.078502),
                                     (-0.025266, 0.136696, 0.075593))
    if variant != "yaml_header":
        from evo.tools import file_interface

        traj = file_interface.read_euroc_csv_trajectory(
            root / "mav0" / "state_groundtruth_estimate0" / "data.csv")
        assert np.array_equal(traj.positions_xyz, [s.p for s in g])


def test_real_ground_truth_with_only_the_pose_columns(tmp_path):
    root = write_real_excerpt(tmp_path, "published")
    csv = root / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    csv.write_text("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
                   "q_RS_z []\n1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,"
                   "-0.827383,-0.082152\n")
    (s,) = EurocReader(root).groundtruth()
    assert s.p == (4.688319, -1.786938, 0.783338) and np.isnan(s.v).all() and np.isnan(s.ba).all()


# ---------------------------------------------------------------------------------------- errors

def one_line(exc_info) -> str:
    msg = str(exc_info.value)
    assert "\n" not in msg and msg
    return msg


def test_a_folder_that_is_not_a_euroc_layout(tmp_path):
    with pytest.raises(EurocError) as e:
        EurocReader(tmp_path)
    assert one_line(e) == f"{tmp_path}: not a EuRoC ASL folder (no mav0/)"
    (tmp_path / "mav0").mkdir()
    with pytest.raises(EurocError) as e:
        EurocReader(tmp_path)
    assert one_line(e) == (f"{tmp_path / 'mav0'}: not a EuRoC ASL folder "
                           "(none of cam0/, imu0/, state_groundtruth_estimate0/)")
    with pytest.raises(EurocError, match="no such folder"):
        EurocReader(tmp_path / "nowhere")


@pytest.mark.parametrize("sensor", ["cam1", "imu0", "state_groundtruth_estimate0"])
def test_a_missing_data_csv(dataset, sensor):
    root = dataset[0]
    csv = root / "mav0" / sensor / "data.csv"
    csv.unlink()
    with pytest.raises(EurocError) as e:
        EurocReader(root)
    assert one_line(e) == f"{csv}: missing (every EuRoC sensor folder has one)"


def test_a_malformed_line_names_its_line(dataset):
    root = dataset[0]
    imu_csv = root / "mav0" / "imu0" / "data.csv"
    n = len(imu_csv.read_text().splitlines())
    with open(imu_csv, "a") as f:
        f.write("1004000000,0.1,0.2\n")
    with pytest.raises(EurocError) as e:
        EurocReader(root).imu()
    assert one_line(e) == (f"{imu_csv}:{n + 1}: expected 7 fields (timestamp [ns], w_RS_S xyz, a_RS_S xyz), "
                           "got 3 fields")

    gt_csv = root / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    lines = gt_csv.read_text().splitlines()
    fields = lines[2].split(",")
    fields[1] = "abc"
    lines[2] = ",".join(fields)
    gt_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(EurocError) as e:
        EurocReader(root).groundtruth()
    assert one_line(e) == f"{gt_csv}:3: field 2 'abc' is not a number"

    cam_csv = root / "mav0" / "cam0" / "data.csv"
    lines = cam_csv.read_text().splitlines()
    lines[1] = "1.000000010e9," + lines[1].split(",")[1]
    cam_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(EurocError) as e:
        list(EurocReader(root).frames("cam0"))
    assert one_line(e) == f"{cam_csv}:2: timestamp '1.000000010e9' is not an integer number of nanoseconds"


def test_a_missing_png(dataset):
    root, _, _, frames = dataset
    t = frames["cam1"][2][0]
    png = root / "mav0" / "cam1" / "data" / f"{t}.png"
    png.unlink()
    r = EurocReader(root)
    with pytest.raises(EurocError) as e:
        list(r.frames("cam1"))
    assert one_line(e) == f"{root / 'mav0' / 'cam1' / 'data.csv'}:4: {png} is missing (frame at {t} ns)"
    with pytest.raises(EurocError) as e:
        r.load(png)
    assert one_line(e) == f"{png}: missing PNG"
    with pytest.raises(EurocError) as e:
        list(r.frames("cam7"))
    assert one_line(e) == f"{root / 'mav0'}: no camera 'cam7' (cameras: cam0, cam1)"


def test_bad_sensor_yaml(dataset):
    root = dataset[0]
    y = root / "mav0" / "cam0" / "sensor.yaml"
    text = y.read_text()
    y.write_text(text.replace("  rows: 4", "  rows: 3"))
    with pytest.raises(EurocError) as e:
        EurocReader(root)
    assert one_line(e) == f"{y}: T_BS must be 4 x 4 (16 numbers, row-major), got rows 3, cols 4, 16 numbers"
    y.write_text(text.replace("intrinsics: [", "intrinsics: [[").replace("] #fu", "]] #fu"))
    with pytest.raises(EurocError) as e:
        EurocReader(root)
    assert one_line(e) == f"{y}: 'intrinsics' must be a list of numbers"
    y.write_text(text + "resolution: [1, 2\n")
    with pytest.raises(EurocError) as e:
        EurocReader(root)
    assert one_line(e).startswith(f"{y}:") and "not valid YAML" in one_line(e)
    y.write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith("rate_hz")))
    with pytest.raises(EurocError) as e:
        EurocReader(root)
    assert one_line(e) == f"{y}: no 'rate_hz' field"


def test_writer_refuses_what_it_cannot_write_faithfully(tmp_path):
    imu, _, frames = synthetic(n_imu=4, n_frames=2)
    w = EurocWriter(tmp_path / "run", imu=IMU_INFO)
    w.add_camera(CAMS[0])
    t, img = frames["cam0"][0]
    w.write_frame("cam0", t, img)
    with pytest.raises(EurocError) as e:
        w.write_frame("cam0", t, img)
    assert one_line(e) == f"cam0: timestamp {t} ns is not after the previous one ({t} ns)"
    with pytest.raises(EurocError) as e:
        w.write_frame("cam0", 1.5e9, img)
    assert one_line(e) == "cam0 frame timestamp must be an integer number of nanoseconds, got 1500000000.0"
    with pytest.raises(EurocError) as e:
        w.write_frame("cam0", t + 1, img[:10])
    assert one_line(e) == ("cam0: image shape (10, 32) does not match the sensor.yaml resolution 32 x 24 "
                           "(mono or 3 channels)")
    with pytest.raises(EurocError) as e:
        w.write_frame("cam1", t, img)
    assert one_line(e) == "no camera 'cam1' was added (cameras: cam0)"
    w.write_imu(imu[2:])
    with pytest.raises(EurocError) as e:
        w.write_imu(imu[:2])
    assert one_line(e) == f"imu0: timestamp {imu[0].t_ns} ns is not after the previous one ({imu[3].t_ns} ns)"
    with pytest.raises(EurocError) as e:
        w.write_groundtruth(GroundTruthSample(5, (np.nan, 0, 0), (1, 0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0)))
    assert one_line(e) == "ground truth at 5 ns: nan is not a finite number"
    with pytest.raises(EurocError) as e:
        w.add_camera(CameraInfo("cam1", 32, 24, 20.0, (1, 1, 1, 1), (0, 0, 0, 0), 2 * np.eye(4)))
    assert one_line(e) == "cam1 T_BS is not a rigid transform (rotation + translation)"
    w.close()
    with pytest.raises(EurocError) as e:
        EurocWriter(tmp_path / "run")
    assert one_line(e) == f"{tmp_path / 'run' / 'mav0'} exists: will not write a data set over another one"
    # the rejected writes left nothing behind
    r = EurocReader(tmp_path / "run")
    assert [s.t_ns for s in r.imu()] == [imu[2].t_ns, imu[3].t_ns] and [f[0] for f in r.frames("cam0")] == [t]

    w = EurocWriter(tmp_path / "noimu")
    w.write_imu(imu)
    with pytest.raises(EurocError) as e:
        w.close()
    assert one_line(e) == (f"{tmp_path / 'noimu' / 'mav0' / 'imu0'}: IMU samples were written but no ImuInfo "
                           "was given (its sensor.yaml needs the noise figures)")
