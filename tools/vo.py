"""`sfly vo DIR --out traj.tum`: the companion's visual odometry over a EuRoC-layout folder.

Reads mav0/cam0 (and imu0's gyro for the rotation prior, when the folder has it), runs
companion.vo.VisualOdometry frame by frame and writes the camera trajectory as TUM
(`timestamp tx ty tz qx qy qz qw`, T_world_camera, the world being the first keyframe's
camera frame, up to scale), which evo reads; frames without a pose (initialising, lost) are
left out. A progress bar goes to stderr when it is a terminal; the summary to stdout.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.errors import SflyError
from common.rotations import dcm_to_quat


@dataclass
class VoRun:
    results: list = field(default_factory=list)
    frame_s: list = field(default_factory=list)       # wall time per frame (processing only, no image I/O)
    frame_cpu_s: list = field(default_factory=list)   # CPU time of the process per frame (the same span)
    summary: dict = field(default_factory=dict)


def run_vo(folder: str | Path, camera: str = "cam0", max_frames: int | None = None, use_gyro: bool = True,
           progress=None, config=None) -> VoRun:
    from companion.euroc import EurocError, EurocReader
    from companion.vo import PinholeCamera, VisualOdometry
    try:
        reader = EurocReader(folder)
    except EurocError as exc:
        raise SflyError(str(exc)) from None
    if camera not in reader.cameras:
        raise SflyError(f"{folder}: no camera '{camera}' (has: {', '.join(reader.cameras) or 'none'})")
    info = reader.cameras[camera]
    imu_t = gyro = None
    R_bc = np.asarray(info.T_BS, float)[:3, :3]
    if use_gyro:
        try:
            imu_t, gyro, _ = reader.imu_arrays()
            imu_T = np.asarray(reader.imu_info.T_BS, float) if reader.imu_info is not None else np.eye(4)
            R_bc = imu_T[:3, :3].T @ R_bc           # camera in the IMU's axes
        except EurocError:
            imu_t = gyro = None
    vo = VisualOdometry(PinholeCamera.from_info(info), R_bc, config)
    frames = list(reader.frames(camera))
    if max_frames is not None:
        frames = frames[:max_frames]
    run = VoRun()
    for k, (t_ns, path) in enumerate(frames):
        img = reader.load(path)
        if img.ndim == 3:
            import cv2
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        w0, c0 = time.perf_counter(), time.process_time()
        res = vo.process(t_ns, img, imu_t, gyro)
        run.frame_s.append(time.perf_counter() - w0)
        run.frame_cpu_s.append(time.process_time() - c0)
        run.results.append(res)
        if progress is not None:
            progress(k + 1, len(frames), res)
    run.summary = vo.summary()
    return run


def write_tum(path: Path, results) -> int:
    n = 0
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw  (sfly vo: T_world_cam0, world = first keyframe, up to scale)\n")
        for r in results:
            if r.T_wc is None:
                continue
            q = dcm_to_quat(r.T_wc[:3, :3])
            t = r.T_wc[:3, 3]
            f.write(f"{r.t_ns // 1_000_000_000}.{r.t_ns % 1_000_000_000:09d} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} "
                    f"{q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}\n")
            n += 1
    return n


def _bar(stream):
    def show(k, n, res):
        if k % 10 and k != n:
            return
        width = 30
        done = int(width * k / max(n, 1))
        stream.write(f"\rvo [{'#' * done}{'.' * (width - done)}] {k}/{n} frames  {res.state.value:<12s}")
        if k == n:
            stream.write("\n")
        stream.flush()
    return show


def cmd_vo(args) -> int:
    out = Path(args.out)
    progress = _bar(sys.stderr) if sys.stderr.isatty() and not args.quiet else None
    t0 = time.monotonic()
    run = run_vo(args.folder, camera=args.camera, max_frames=args.max_frames, use_gyro=not args.no_gyro,
                 progress=progress)
    wall = time.monotonic() - t0
    out.parent.mkdir(parents=True, exist_ok=True)
    n = write_tum(out, run.results)
    s = run.summary
    ft = np.array(run.frame_s) if run.frame_s else np.zeros(1)
    print(f"vo: {s['frames']} frames, {s['keyframes']} keyframes, {n} poses, tracking lost {s['losses']} times, "
          f"relocalised {s['relocalisations']} times; {1.0 / ft.mean():.0f} frames/s (worst frame "
          f"{ft.max() * 1e3:.1f} ms), {wall:.1f} s in all")
    print(f"trajectory: {out}")
    return 0


def camera_groundtruth(folder: str | Path, camera: str = "cam0") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_ns, p, q_wxyz) of the camera's ground-truth pose: the body's, composed with T_BS."""
    from companion.euroc import EurocReader
    from common.rotations import quat_to_dcm
    reader = EurocReader(folder)
    gt = reader.groundtruth_arrays()
    T_bc = np.asarray(reader.cameras[camera].T_BS, float)
    p = np.empty_like(gt["p"])
    q = np.empty_like(gt["q_wxyz"])
    for i, (pi, qi) in enumerate(zip(gt["p"], gt["q_wxyz"])):
        R_wb = quat_to_dcm(qi)
        p[i] = pi + R_wb @ T_bc[:3, 3]
        q[i] = dcm_to_quat(R_wb @ T_bc[:3, :3])
    return gt["t_ns"], p, q


def evaluate(folder: str | Path, results, camera: str = "cam0", rpe_delta_m: float = 10.0) -> dict:
    """evo's figures for a VO run against the folder's ground truth (camera poses): ATE RMSE after
    Sim(3) (Umeyama, with scale) alignment, in metres and as % of the path; RPE translation per
    `rpe_delta_m` of path (after the same alignment), mean and RMSE, in % of the segment; the scale
    of the alignment; the fraction of frames with a pose."""
    import copy
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D
    t, p, q = camera_groundtruth(folder, camera)
    ref = PoseTrajectory3D(positions_xyz=p, orientations_quat_wxyz=q, timestamps=t * 1e-9)
    est_rows = [r for r in results if r.T_wc is not None]
    out = {"frames": len(results), "posed_fraction": len(est_rows) / max(len(results), 1)}
    if len(est_rows) < 10:
        return out | {"ate_rmse_m": float("nan")}
    pe = np.array([r.T_wc[:3, 3] for r in est_rows])
    qe = np.array([dcm_to_quat(r.T_wc[:3, :3]) for r in est_rows])
    est = PoseTrajectory3D(positions_xyz=pe, orientations_quat_wxyz=qe,
                           timestamps=np.array([r.t_ns for r in est_rows]) * 1e-9)
    ref_s, est_s = sync.associate_trajectories(ref, est, max_diff=0.003)
    est_a = copy.deepcopy(est_s)
    r_a, t_a, scale = est_a.align(ref_s, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref_s, est_a))
    length = float(ref_s.path_length)
    out |= {"ate_rmse_m": float(ape.get_statistic(metrics.StatisticsType.rmse)), "path_m": length,
            "scale": float(scale)}
    out["ate_pct_of_path"] = 100.0 * out["ate_rmse_m"] / length if length > 0 else float("nan")
    if length > 1.5 * rpe_delta_m:
        rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=rpe_delta_m, delta_unit=metrics.Unit.meters,
                          all_pairs=True)
        rpe.process_data((ref_s, est_a))
        out["rpe_mean_pct"] = 100.0 * float(rpe.get_statistic(metrics.StatisticsType.mean)) / rpe_delta_m
        out["rpe_rmse_pct"] = 100.0 * float(rpe.get_statistic(metrics.StatisticsType.rmse)) / rpe_delta_m
    return out
