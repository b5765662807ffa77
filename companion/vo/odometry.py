"""Monocular keyframe visual odometry (PTAM as SFLY adapted it: keyframes, a bounded local
bundle adjustment, relocalisation), with KLT tracking between frames.

One frame, `VisualOdometry.process(t_ns, image, gyro)`:

1. Predict the inter-frame rotation from the gyro (samples between the two frames, rotated
   into the camera by T_BS); predict the pose (that rotation, constant velocity).
2. Track the features of the previous frame into this one with pyramidal KLT, started at
   their predicted positions (map points: projected with the predicted pose; candidates:
   their bearings rotated), so fast rotations do not leave the search window.
3. Pose: PnP RANSAC on the map points (3-D) and their tracked pixels (undistorted), then
   Levenberg-Marquardt on the inliers; outliers' tracks are dropped. Quality: inlier count,
   inlier ratio, RMS reprojection error, and the 6x6 pose covariance sigma^2 (J^T J)^-1.
4. Keyframe when the tracked map points fall under a fraction of the last keyframe's, or the
   camera has moved a fraction of the scene depth: candidates (corners tracked since an
   earlier keyframe) are triangulated against it (parallax, cheirality and reprojection
   checks), new FAST corners fill empty grid cells, ORB descriptors are stored for
   relocalisation, and the local bundle adjustment runs over the newest keyframes.
5. Lost when too few inliers remain or the pose jumps: the output says LOST and carries no
   pose (never a wrong one); each following frame tries to relocalise: ORB matched against
   the stored keyframes' descriptors, PnP RANSAC on their map points; on success the state
   is RELOCALISED and tracking resumes from the inliers.

Initialisation (two views): FAST corners of a reference frame are tracked until their
rotation-compensated parallax is large enough; the essential matrix (RANSAC, five-point)
gives the relative pose, triangulated points with enough parallax make the first map, and
the translation between the two views sets the unit of length. Poses are T_world_camera,
the world being the first keyframe's camera frame (up to scale: the EKF resolves scale).
"""
from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np

from companion.vo.ba import local_ba
from companion.vo.features import CornerDetector, Describer, PinholeCamera, pyramid, track

log = logging.getLogger(__name__)


class VoState(enum.Enum):
    INITIALISING = "initialising"
    TRACKING = "tracking"
    LOST = "lost"
    RELOCALISED = "relocalised"


@dataclass
class VoConfig:
    max_features: int = 250           # tracked per frame at most (map points + candidates)
    cell_px: int = 24                 # one corner per cell
    fast_threshold: int = 12
    init_parallax_px: float = 18.0    # median rotation-compensated flow before two-view initialisation
    init_min_points: int = 60
    init_max_failures: int = 5        # frames with the parallax but not the geometry: then a new reference
    init_with_gyro: bool = True       # two-view start with the gyro's rotation (else the five-point essential matrix)
    min_inliers: int = 15             # fewer: lost
    min_inlier_ratio: float = 0.4
    pnp_threshold_px: float = 2.0
    kf_track_ratio: float = 0.6       # keyframe when tracked map points < this x those at the last keyframe
    kf_distance_ratio: float = 0.12   # ... or the camera moved this fraction of the median scene depth
    kf_min_frames: int = 3
    kf_min_map_points: int = 100      # ... or fewer map points than this are tracked
    min_new_corners: int = 40         # room made at a keyframe (oldest candidates dropped) for new corners
    candidate_max_keyframes: int = 8  # a candidate not triangulated against a keyframe this old is dropped
    kf_max_frames: int = 60
    window: int = 5                   # keyframes in the local bundle adjustment
    ba_min_fixed_baseline: float = 0.05   # fixed keyframes closer together than this x scene depth: hold the old points
    min_parallax_deg: float = 2.0     # triangulation (candidates wait for it, keeping their first keyframe)
    triangulation_max_px: float = 6.0  # ... and the point's reprojection error in both views under this
    max_jump_depth_ratio: float = 0.5  # a pose step larger than this x scene depth between frames: lost
    reloc_keyframes: int = 4          # newest keyframes tried when relocalising (plus the 4 nearest the last pose)
    reloc_min_inliers: int = 20
    reloc_min_ratio: float = 0.4      # inliers / descriptor matches
    reloc_every: int = 2              # frames between relocalisation attempts while lost
    reacquire_radius_px: float = 8.0  # map points found again near their projection at a keyframe
    reacquire_keyframes: int = 30     # ... those seen by the newest this many keyframes (at least 2 x window)
    reacquire_max_hamming: int = 40
    reacquire_ratio: float = 0.8      # best / second-best Hamming distance among the corners near it
    sigma_px: float = 1.0             # measurement noise for BA and the covariance
    gyro_noise_rps_rthz: float = 1.7e-4   # gyro white noise density (ADIS16448, as EuRoC's imu0 sensor.yaml)
    gyro_bias_rps: float = 2.0e-3     # gyro bias before an estimate, 1 sigma (airframes/spec.py turn-on bias)
    gyro_prior: bool = True           # the gyro's rotation as a prior on each pose and between keyframes in the BA
    gyro_estimate_bias: bool = True   # ... and its bias estimated in the BA
    gyro_bias_step_rps: float = 3e-4  # the BA's prior on the bias: the last estimate, of this 1 sigma
    rest_window_s: float = 0.3        # before the map: the gyro's mean over a span at rest is its bias; at rest
    rest_max_std_rps: float = 0.01    # ... the samples of the last rest_window_s vary less than this (each axis, 1 sigma;
    rest_max_rate_rps: float = 0.02   # ... 5e-3 on the ground, motors running) and their mean is under this


@dataclass
class Keyframe:
    id: int
    t_ns: int
    R_cw: np.ndarray
    t_cw: np.ndarray
    px: np.ndarray                    # (M, 2) features at creation (pixels)
    x: np.ndarray                     # (M, 2) normalised
    point_ids: np.ndarray             # (M,) map point of each feature, -1 none (yet)
    desc: np.ndarray                  # (M, 32) ORB, rows valid where has_desc
    has_desc: np.ndarray              # (M,) bool
    gyro_prev_id: int = -1            # keyframe the gyro links this one to (-1: none)
    R_gyro_prev: np.ndarray | None = None   # R_c_this_c_prev from the gyro since that keyframe
    gyro_dt_s: float = 0.0            # ... integrated over this span
    gyro_bias_c: np.ndarray | None = None   # ... with this bias subtracted (rad/s, camera axes)

    @property
    def center(self) -> np.ndarray:
        return -self.R_cw.T @ self.t_cw


@dataclass
class MapPoint:
    id: int
    X: np.ndarray                     # world
    obs: dict = field(default_factory=dict)     # keyframe id -> normalised observation (2,)
    desc: np.ndarray | None = None    # ORB descriptor (32,) from a keyframe that saw it, for finding it again


@dataclass
class VoResult:
    t_ns: int
    state: VoState
    T_wc: np.ndarray | None           # 4x4 pose of the camera in the VO world; None when not tracking
    cov: np.ndarray | None            # 6x6 covariance of (rotation, translation) of T_cw, world units
    tracked: int = 0                  # features tracked into this frame
    inliers: int = 0                  # map points supporting the pose
    inlier_ratio: float = 0.0
    reproj_px: float = float("nan")   # RMS reprojection error of the inliers
    keyframe: bool = False
    keyframe_id: int | None = None

    @property
    def quality(self) -> float:
        """0..1: inlier support of the pose (0 when not tracking)."""
        if self.T_wc is None:
            return 0.0
        return float(min(1.0, self.inliers / 100.0) * self.inlier_ratio)


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.uint8)


def _rodrigues(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.ascontiguousarray(R, np.float64))[0].reshape(3)


def _so3_exp(w: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w, np.float64).reshape(3, 1))[0]


def _pairs_within(a: np.ndarray, b: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, distance) of the points a[i], b[j] (pixels) closer than r: b bucketed in cells of r."""
    cb = np.floor(b / r).astype(np.int64)
    ca = np.floor(a / r).astype(np.int64)
    w = int(max(cb[:, 0].max(), ca[:, 0].max())) + 3
    key = (cb[:, 1] + 1) * w + (cb[:, 0] + 1)
    order = np.argsort(key, kind="stable")
    key_s = key[order]
    ii, jj = [], []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            k = (ca[:, 1] + 1 + dy) * w + (ca[:, 0] + 1 + dx)
            lo, hi = np.searchsorted(key_s, k, "left"), np.searchsorted(key_s, k, "right")
            n = hi - lo
            i = np.repeat(np.arange(len(a)), n)
            off = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
            ii.append(i)
            jj.append(order[np.repeat(lo, n) + off])
    i, j = np.concatenate(ii), np.concatenate(jj)
    d = np.sqrt(np.sum((a[i] - b[j]) ** 2, axis=1))
    keep = d < r
    return i[keep], j[keep], d[keep]


def refine_pose(Xw: np.ndarray, x: np.ndarray, R_cw: np.ndarray, t_cw: np.ndarray, sigma: float,
                R_prior: np.ndarray | None = None, sigma_rot: float | None = None, iterations: int = 4,
                huber: float = 1.345) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on the reprojection errors (normalised, Huber-weighted at huber x sigma) of
    points Xw (N, 3) seen at x (N, 2), optionally with a prior R_prior (sigma_rot rad) on the
    rotation: T_cw perturbed as (exp(w) R, t + v). A planar scene far away leaves rotation and
    translation nearly interchangeable (bas-relief ambiguity); the gyro's rotation breaks it."""
    R, t = np.array(R_cw, float), np.array(t_cw, float).reshape(3)
    Xw = np.asarray(Xw, float)
    for _ in range(iterations):
        Xr = Xw @ R.T
        Xc = Xr + t
        iz = 1.0 / Xc[:, 2]
        u, v = Xc[:, 0] * iz, Xc[:, 1] * iz
        r = np.column_stack([u - x[:, 0], v - x[:, 1]])
        zero = np.zeros_like(iz)
        Ju = np.column_stack([iz, zero, -u * iz])             # d u / d Xc
        Jv = np.column_stack([zero, iz, -v * iz])
        # d Xc / d w = -[Xr]x, so d u / d w = Xr x (d u / d Xc)
        J = np.empty((2 * len(Xw), 6))
        J[0::2, :3], J[0::2, 3:] = np.cross(Xr, Ju), Ju
        J[1::2, :3], J[1::2, 3:] = np.cross(Xr, Jv), Jv
        e = np.sqrt(np.sum(r * r, axis=1)) / sigma
        w = np.where(e <= huber, 1.0, huber / np.maximum(e, 1e-12))
        w2 = np.repeat(w, 2) / sigma ** 2
        H = (J * w2[:, None]).T @ J
        g = (J * w2[:, None]).T @ r.reshape(-1)
        if R_prior is not None:
            rp = _rodrigues(R @ R_prior.T)
            H[:3, :3] += np.eye(3) / sigma_rot ** 2
            g[:3] += rp / sigma_rot ** 2
        try:
            d = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        R = _so3_exp(d[:3]) @ R
        t = t + d[3:]
        if np.linalg.norm(d) < 1e-9:
            break
    return R, t


class GyroIntegrator:
    """Rotation of the camera between two times from gyro samples (body rates, rad/s): GTSAM's
    PreintegratedAhrsMeasurements over the samples' intervals (each at the mean of its two ends,
    the bias taken off by GTSAM; as exact as the product of exponentials it replaced, 3e-16, and
    twice as fast)."""

    def __init__(self, R_body_cam: np.ndarray):
        self.R_bc = np.asarray(R_body_cam, float)
        self.bias_rps = np.zeros(3)              # subtracted from the samples (body axes)
        self._params = gtsam.PreintegratedRotationParams()

    def camera_rotation(self, t0_ns: int, t1_ns: int, t_ns: np.ndarray, gyro: np.ndarray) -> np.ndarray | None:
        """R_c1c0 (a world vector v: v_c1 = R_c1c0 v_c0 for a static camera-frame direction), or None."""
        if t_ns is None or len(t_ns) < 2 or t1_ns <= t0_ns:
            return None
        i0 = max(int(np.searchsorted(t_ns, t0_ns, side="right")) - 1, 0)
        i1 = min(int(np.searchsorted(t_ns, t1_ns, side="left")), len(t_ns) - 1)
        if t_ns[i0] > t0_ns or t_ns[i1] < t1_ns:
            return None
        pim = gtsam.PreintegratedAhrsMeasurements(self._params, np.asarray(self.bias_rps, float))
        for k in range(i0, i1):
            a, b = max(t_ns[k], t0_ns), min(t_ns[k + 1], t1_ns)
            if b <= a:
                continue
            pim.integrateMeasurement(0.5 * (gyro[k] + gyro[k + 1]), (b - a) * 1e-9)
        R = pim.deltaRij().matrix()   # R_b0_b1
        R_c0c1 = self.R_bc.T @ R @ self.R_bc
        return R_c0c1.T


class VisualOdometry:
    def __init__(self, camera: PinholeCamera, R_body_cam: np.ndarray | None = None, config: VoConfig | None = None):
        self.cam = camera
        self.cfg = config or VoConfig()
        self.gyro = GyroIntegrator(np.eye(3) if R_body_cam is None else R_body_cam)
        self.detector = CornerDetector(self.cfg.cell_px, self.cfg.fast_threshold)
        self.describer = Describer()
        self.sigma = self.cfg.sigma_px / camera.f
        self.keyframes: dict[int, Keyframe] = {}
        self.points: dict[int, MapPoint] = {}
        self._next_kf = 0
        self._next_pt = 0
        self.state = VoState.INITIALISING
        self.frames = 0
        self.keyframe_count = 0
        self.losses = 0
        self.relocalisations = 0
        self._reset_tracks()
        self._prev_img = None
        self._prev_pyr = None
        self._prev_t = None
        self._R_cw = np.eye(3)
        self._t_cw = np.zeros(3)
        self._velocity = np.zeros(3)             # camera centre per frame
        self._last_kf: Keyframe | None = None
        self._since_kf = 0
        self._kf_tracked = 0
        self._ref = None                         # initialisation: (t_ns, px, x) of the reference frame
        self._lost_frames = 0
        self._depth = 1.0                        # median scene depth (world units)
        self.ba_stats = None
        # the gyro's rotation since an anchor (the last keyframe, or a relocalised frame)
        self._anchor_kf: int | None = None
        self._R_anchor_cw = np.eye(3)
        self._R_gyro_acc = np.eye(3)             # R_c_now_c_anchor
        self._gyro_acc_s = 0.0
        self._gyro_ok = False
        self._bias_known = False                 # the gyro bias has been estimated (at rest, or by the BA)
        self._rest_buf: list[tuple[int, np.ndarray]] = []   # (frame time, gyro samples since the previous frame)
        self._rest_span: list[tuple[int, np.ndarray]] = []   # ... those of the current span at rest

    @property
    def scene_depth(self) -> float:
        """Median depth of the last keyframe's map points (VO units)."""
        return self._depth

    # ------------------------------------------------------------------ tracks
    def _reset_tracks(self):
        self.trk_px = np.zeros((0, 2), np.float32)
        self.trk_pid = np.zeros(0, np.int64)          # map point, -1 candidate
        self.trk_kf = np.zeros(0, np.int64)           # candidate's first keyframe, -1 for map points
        self.trk_fi = np.zeros(0, np.int64)           # its feature index there

    def _keep(self, mask: np.ndarray):
        self.trk_px, self.trk_pid = self.trk_px[mask], self.trk_pid[mask]
        self.trk_kf, self.trk_fi = self.trk_kf[mask], self.trk_fi[mask]

    # ------------------------------------------------------------------ main entry
    def process(self, t_ns: int, image: np.ndarray, imu_t_ns: np.ndarray | None = None,
                gyro: np.ndarray | None = None) -> VoResult:
        """One frame; gyro samples (body rad/s) around the interval since the previous frame, if any."""
        if image.ndim != 2 or image.dtype != np.uint8:
            raise ValueError(f"VO: expected a mono uint8 image, got {image.shape} {image.dtype}")
        self.frames += 1
        pyr = pyramid(image)
        R_c1c0 = None
        if self._prev_t is not None and gyro is not None:
            if not self.keyframes:
                self._at_rest(t_ns, imu_t_ns, gyro)
            R_c1c0 = self.gyro.camera_rotation(self._prev_t, t_ns, imu_t_ns, gyro)
        if self.state == VoState.INITIALISING:
            res = self._initialise(t_ns, image, pyr, R_c1c0)
        elif self.state == VoState.LOST:
            res = self._relocalise(t_ns, image, pyr)
        else:
            res = self._track(t_ns, image, pyr, R_c1c0)
        self._prev_img, self._prev_pyr, self._prev_t = image, pyr, t_ns
        return res

    # ------------------------------------------------------------------ initialisation
    def _initialise(self, t_ns, image, pyr, R_c1c0) -> VoResult:
        cfg = self.cfg
        if self._ref is None or len(self.trk_px) < cfg.init_min_points:
            px = self.detector.detect(image, max_new=cfg.max_features)
            self._ref = {"t": t_ns, "px": px.copy(), "x": self.cam.undistort(px), "R_c0": np.eye(3), "img": image,
                         "gyro": True}
            self.trk_px = px
            self.trk_pid = np.full(len(px), -1, np.int64)
            self.trk_kf = np.full(len(px), -1, np.int64)
            self.trk_fi = np.arange(len(px), dtype=np.int64)
            return VoResult(t_ns, VoState.INITIALISING, None, None, tracked=len(px))
        ref = self._ref
        R_acc = ref["R_c0"] if R_c1c0 is None else R_c1c0 @ ref["R_c0"]      # R_c_ref
        ref["R_c0"] = R_acc
        ref["gyro"] &= R_c1c0 is not None
        guess = self._rotate_pixels(self.trk_px, R_c1c0) if R_c1c0 is not None else None
        p1, ok = track(self._prev_pyr, pyr, self.trk_px, guess)
        ok &= self.cam.inside(p1)
        self.trk_px = p1
        self._keep(ok)
        n = len(self.trk_px)
        if n < cfg.init_min_points:
            self._ref = None
            return VoResult(t_ns, VoState.INITIALISING, None, None, tracked=n)
        x_ref = ref["x"][self.trk_fi]
        x_cur = self.cam.undistort(self.trk_px)
        # parallax after removing the rotation (gyro): the bearings of the reference rotated into now
        b = np.column_stack([x_ref, np.ones(n)]) @ R_acc.T
        x_rot = b[:, :2] / b[:, 2:3]
        parallax = np.median(np.linalg.norm(x_cur - x_rot, axis=1)) * self.cam.f
        if parallax < cfg.init_parallax_px:
            return VoResult(t_ns, VoState.INITIALISING, None, None, tracked=n)
        if ref["gyro"] and cfg.init_with_gyro:
            # the rotation between the views is the gyro's: only the translation's direction is left,
            # which a plane seen along the optical axis (a nadir camera climbing) determines well,
            # where the five-point essential matrix confuses tilt with sideways motion
            sol = self._translation_known_rotation(x_ref, x_cur, R_acc)
            if sol is None:
                return self._init_failed(t_ns, n)
            R, t, good = R_acc, sol[0], sol[1]
            if good.sum() < cfg.init_min_points:
                return self._init_failed(t_ns, n)
        else:
            E, mask = cv2.findEssentialMat(x_ref, x_cur, np.eye(3), cv2.RANSAC, 0.999, 1.5 / self.cam.f)
            if E is None or E.shape != (3, 3):
                return self._init_failed(t_ns, n)
            inl, R, t, mask2 = cv2.recoverPose(E, x_ref, x_cur, np.eye(3), mask=mask.copy())
            good = mask2.reshape(-1) > 0
            if inl < cfg.init_min_points:
                return self._init_failed(t_ns, n)
        R_cw, t_cw = R, t.reshape(3)          # the reference is the world: T_c_ref
        X = self._triangulate(np.eye(3), np.zeros(3), R_cw, t_cw, x_ref, x_cur)
        okX = good & self._check_points(X, np.eye(3), np.zeros(3), R_cw, t_cw, x_ref, x_cur)
        if okX.sum() < cfg.init_min_points:
            return self._init_failed(t_ns, n)
        # the map: keyframe 0 (reference) and 1 (now), the translation between them of unit length
        kf0 = self._new_keyframe(ref["t"], np.eye(3), np.zeros(3), ref["px"], ref["img"])
        idx = np.flatnonzero(okX)
        kf1 = self._new_keyframe(t_ns, R_cw, t_cw, self.trk_px[idx], image)
        if ref["gyro"]:
            kf1.gyro_prev_id, kf1.R_gyro_prev, kf1.gyro_dt_s = kf0.id, R_acc.copy(), (t_ns - ref["t"]) * 1e-9
            kf1.gyro_bias_c = self._bias_c()
        pids = np.full(n, -1, np.int64)
        for j, i in enumerate(idx):
            p = MapPoint(self._next_pt, X[i].copy())
            self._next_pt += 1
            fi = self.trk_fi[i]
            p.desc = kf0.desc[fi] if kf0.has_desc[fi] else (kf1.desc[j] if kf1.has_desc[j] else None)
            p.obs[kf0.id] = x_ref[i]
            p.obs[kf1.id] = x_cur[i]
            self.points[p.id] = p
            kf0.point_ids[self.trk_fi[i]] = p.id
            kf1.point_ids[j] = p.id
            pids[i] = p.id
        self.trk_pid = pids
        self._keep(okX)
        self.trk_kf[:] = -1
        self.trk_fi[:] = np.arange(len(self.trk_pid))
        self._R_cw, self._t_cw = R_cw, t_cw
        self._velocity = np.zeros(3)
        self.ba_stats = local_ba(self.keyframes, self.points, [kf0.id, kf1.id], self.sigma, **self._ba_gyro())
        rms, cov = self._pose_cov(np.array([self.points[p].X for p in pids[okX]]), x_cur[okX], R_cw, t_cw)
        self._after_keyframe(kf1, image)
        self.state = VoState.TRACKING
        self._ref = None
        log.info("VO initialised at t = %.3f s: %d points, parallax %.1f px", t_ns * 1e-9, len(idx), parallax)
        return self._result(t_ns, VoState.TRACKING, n, len(idx), len(idx) / n, rms, kf1, cov)

    def _translation_known_rotation(self, x0, x1, R, iterations: int = 200):
        """Unit translation t of x1 ~ R x0 + t from normalised matches with R known: every match
        gives one linear constraint t . (x1 x R x0) = 0; two-point RANSAC on the Sampson error,
        least squares on the inliers, the sign from cheirality. Returns (t, inlier mask) or None."""
        n = len(x0)
        h0 = np.column_stack([x0, np.ones(n)]) @ R.T             # R x0
        h1 = np.column_stack([x1, np.ones(n)])
        A = np.cross(h1, h0)                                      # t . A_i = 0
        thr = 1.5 / self.cam.f
        rng = np.random.default_rng(n)

        def sampson(t):
            # x1^T E x0 with E = [t]x R: E x0 = t x (R x0), E^T x1 = -R^T (t x x1)
            Ex0 = np.cross(t, h0)
            Etx1 = -np.cross(t, h1) @ R                           # rows: (R^T v)^T = v^T R
            num = np.abs(np.sum(A * t, axis=1))
            den = np.sqrt(Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2) + 1e-15
            return num / den

        best, best_in = None, None
        for _ in range(iterations):
            i, j = rng.choice(n, 2, replace=False)
            t = np.cross(A[i], A[j])
            norm = np.linalg.norm(t)
            if norm < 1e-12:
                continue
            inl = sampson(t / norm) < thr
            if best_in is None or inl.sum() > best_in.sum():
                best, best_in = t / norm, inl
        if best is None or best_in.sum() < 8:
            return None
        _, _, Vt = np.linalg.svd(A[best_in])
        t = Vt[-1]
        inl = sampson(t) < thr
        # sign: points in front of both cameras
        votes = 0
        for sign in (1.0, -1.0):
            X = self._triangulate(np.eye(3), np.zeros(3), R, sign * t, x0[inl], x1[inl])
            front = int(np.sum(((X[:, 2]) > 0) & ((X @ R.T + sign * t)[:, 2] > 0)))
            if sign > 0:
                votes = front
            elif front > votes:
                t = -t
        return t, inl

    def _init_failed(self, t_ns, n) -> VoResult:
        """Enough parallax, but the two-view geometry did not hold (too few inliers or good points):
        after `init_max_failures` such frames the reference is given up, and the next frame, which
        may see more corners (a pad too plain to track from close up, seen from higher), starts anew."""
        self._ref["failures"] = self._ref.get("failures", 0) + 1
        if self._ref["failures"] >= self.cfg.init_max_failures:
            self._ref = None
        return VoResult(t_ns, VoState.INITIALISING, None, None, tracked=n)

    def _at_rest(self, t_ns, imu_t_ns, gyro):
        """Before the map (a vehicle on the ground, whose camera may see nothing to track): while
        the gyro's samples of the last rest_window_s are still (spread and mean small), the
        vehicle is at rest, and the mean of the samples of the span at rest is the gyro's bias
        (but for the last window's, which may hold the start of a motion not yet detected)."""
        cfg = self.cfg
        if imu_t_ns is None or len(imu_t_ns) == 0:
            return
        i0 = int(np.searchsorted(imu_t_ns, self._prev_t, side="right"))
        i1 = int(np.searchsorted(imu_t_ns, t_ns, side="right"))
        self._rest_buf.append((t_ns, np.asarray(gyro[i0:i1], float).reshape(-1, 3)))
        window_ns = int(cfg.rest_window_s * 1e9)
        while self._rest_buf[0][0] <= t_ns - window_ns:
            self._rest_buf.pop(0)
        g = np.vstack([b for _, b in self._rest_buf])
        still = (len(g) >= 20 and float(g.std(axis=0).max()) < cfg.rest_max_std_rps
                 and float(np.abs(g.mean(axis=0)).max()) < cfg.rest_max_rate_rps)
        if not still:
            self._rest_span = []
            return
        self._rest_span.append(self._rest_buf[-1])
        old = [b for t, b in self._rest_span if t <= t_ns - window_ns]
        if sum(len(b) for b in old) >= 20:
            self.gyro.bias_rps = np.vstack(old).mean(axis=0)
            self._bias_known = True

    # ------------------------------------------------------------------ gyro prior
    def _gyro_anchor(self, R_cw: np.ndarray, kf_id: int | None):
        self._anchor_kf = kf_id
        self._R_anchor_cw = R_cw.copy()
        self._R_gyro_acc = np.eye(3)
        self._gyro_acc_s = 0.0
        self._gyro_ok = True

    def _gyro_step(self, R_c1c0, dt_s: float):
        if R_c1c0 is None:
            self._gyro_ok = False
        elif self._gyro_ok:
            self._R_gyro_acc = R_c1c0 @ self._R_gyro_acc
            self._gyro_acc_s += dt_s

    def _gyro_sigma(self, dt_s: float) -> float:
        """1-sigma error (rad) of the gyro's rotation integrated over dt_s: white noise, and the
        bias when it is not estimated."""
        cfg = self.cfg
        bias = 0.0 if cfg.gyro_estimate_bias else cfg.gyro_bias_rps
        return math.sqrt(cfg.gyro_noise_rps_rthz ** 2 * dt_s + (bias * dt_s) ** 2 + 1e-8)

    def _prior_sigma(self, dt_s: float) -> float:
        """... of the rotation prior on a pose: the bias as far as it is known."""
        cfg = self.cfg
        bias = cfg.gyro_bias_step_rps if (cfg.gyro_estimate_bias and self._bias_known) else cfg.gyro_bias_rps
        return math.sqrt(cfg.gyro_noise_rps_rthz ** 2 * dt_s + (bias * dt_s) ** 2 + 1e-8)

    def _bias_c(self) -> np.ndarray:
        return self.gyro.R_bc.T @ self.gyro.bias_rps

    def _ba_gyro(self) -> dict:
        """The BA's gyro arguments: the links' noise, and the bias to estimate (camera axes)."""
        cfg = self.cfg
        if not cfg.gyro_prior:
            return {}
        if not cfg.gyro_estimate_bias:
            return {"gyro_sigma": self._gyro_sigma}
        return {"gyro_sigma": self._gyro_sigma, "gyro_bias": self._bias_c(),
                "gyro_bias_sigma": cfg.gyro_bias_step_rps if self._bias_known else cfg.gyro_bias_rps}

    def _new_bias(self, st):
        if st is not None and st.gyro_bias is not None:
            self.gyro.bias_rps = self.gyro.R_bc @ st.gyro_bias
            self._bias_known = True

    def _gyro_prior(self) -> np.ndarray | None:
        """R_cw now from the anchor's (a keyframe's: as the BA left it) and the gyro since."""
        if not (self.cfg.gyro_prior and self._gyro_ok):
            return None
        kf = self.keyframes.get(self._anchor_kf) if self._anchor_kf is not None else None
        return self._R_gyro_acc @ (kf.R_cw if kf is not None else self._R_anchor_cw)

    # ------------------------------------------------------------------ geometry helpers
    def _rotate_pixels(self, px: np.ndarray, R_c1c0: np.ndarray) -> np.ndarray:
        x = self.cam.undistort(px)
        b = np.column_stack([x, np.ones(len(x))]) @ R_c1c0.T
        front = b[:, 2] > 1e-3
        out = px.copy()
        if front.any():
            out[front] = self.cam.project(b[front, :2] / b[front, 2:3])
        return out

    @staticmethod
    def _triangulate(R0, t0, R1, t1, x0, x1) -> np.ndarray:
        P0 = np.hstack([R0, t0.reshape(3, 1)])
        P1 = np.hstack([R1, t1.reshape(3, 1)])
        Xh = cv2.triangulatePoints(P0, P1, x0.T.astype(np.float64), x1.T.astype(np.float64))
        return (Xh[:3] / Xh[3]).T

    def _check_points(self, X, R0, t0, R1, t1, x0, x1) -> np.ndarray:
        X0 = X @ R0.T + t0
        X1 = X @ R1.T + t1
        ok = (X0[:, 2] > 0) & (X1[:, 2] > 0) & np.all(np.isfinite(X), axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            e0 = np.linalg.norm(X0[:, :2] / X0[:, 2:3] - x0, axis=1)
            e1 = np.linalg.norm(X1[:, :2] / X1[:, 2:3] - x1, axis=1)
            c0, c1 = -R0.T @ t0, -R1.T @ t1
            d0, d1 = X - c0, X - c1
            cosang = np.sum(d0 * d1, axis=1) / (np.linalg.norm(d0, axis=1) * np.linalg.norm(d1, axis=1))
        lim = self.cfg.triangulation_max_px * self.sigma / self.cfg.sigma_px
        ok &= (e0 < lim) & (e1 < lim) & (cosang < math.cos(math.radians(self.cfg.min_parallax_deg)))
        return ok

    # ------------------------------------------------------------------ keyframes
    def _new_keyframe(self, t_ns, R_cw, t_cw, px, image) -> Keyframe:
        px = np.asarray(px, np.float32)
        kf = Keyframe(self._next_kf, t_ns, R_cw.copy(), t_cw.copy(), px, self.cam.undistort(px),
                      np.full(len(px), -1, np.int64), np.zeros((len(px), 32), np.uint8), np.zeros(len(px), bool))
        self._next_kf += 1
        self.keyframes[kf.id] = kf
        self.keyframe_count += 1
        if image is not None:
            self._describe(kf, image, px)
        return kf

    def _describe(self, kf: Keyframe, image, px):
        idx, desc = self.describer.describe(image, px)
        kf.desc[idx] = desc
        kf.has_desc[idx] = True

    def _after_keyframe(self, kf: Keyframe, image):
        """New candidates in the empty cells; bookkeeping."""
        cfg = self.cfg
        room = cfg.max_features - len(self.trk_px)
        if room < cfg.min_new_corners:               # make room: drop the oldest candidates
            cand = np.flatnonzero(self.trk_pid < 0)
            drop = cand[np.argsort(self.trk_kf[cand], kind="stable")[:cfg.min_new_corners - room]]
            keep = np.ones(len(self.trk_px), bool)
            keep[drop] = False
            self._keep(keep)
            room = cfg.max_features - len(self.trk_px)
        if room > 0:
            new = self.detector.detect(image, occupied_px=self.trk_px, max_new=room)
            if len(new):
                base = len(kf.px)
                xs = self.cam.undistort(new)
                kf.px = np.vstack([kf.px, new])
                kf.x = np.vstack([kf.x, xs])
                kf.point_ids = np.concatenate([kf.point_ids, np.full(len(new), -1, np.int64)])
                idx, desc = self.describer.describe(image, new)
                d = np.zeros((len(new), 32), np.uint8)
                h = np.zeros(len(new), bool)
                d[idx], h[idx] = desc, True
                kf.desc = np.vstack([kf.desc, d])
                kf.has_desc = np.concatenate([kf.has_desc, h])
                self.trk_px = np.vstack([self.trk_px, new]).astype(np.float32)
                self.trk_pid = np.concatenate([self.trk_pid, np.full(len(new), -1, np.int64)])
                self.trk_kf = np.concatenate([self.trk_kf, np.full(len(new), kf.id, np.int64)])
                self.trk_fi = np.concatenate([self.trk_fi, base + np.arange(len(new), dtype=np.int64)])
        self._reacquire(kf, image)
        self._last_kf = kf
        self._gyro_anchor(kf.R_cw, kf.id)
        self._since_kf = 0
        self._kf_tracked = int((self.trk_pid >= 0).sum())
        depths = [(kf.R_cw @ self.points[p].X + kf.t_cw)[2] for p in kf.point_ids if p >= 0 and p in self.points]
        if depths:
            self._depth = float(np.median(depths))

    def _reacquire(self, kf: Keyframe, image) -> int:
        """Search by projection: map points of the recent keyframes that are not tracked are
        projected into the keyframe and matched (ORB, rotation invariant) to FAST corners near
        their projection; each match becomes a tracked map point and an observation. Returns
        the number found."""
        cfg = self.cfg
        recent = sorted(self.keyframes)[-max(cfg.reacquire_keyframes, 2 * cfg.window):]
        seen = np.unique(np.concatenate([self.keyframes[k].point_ids for k in recent]))
        seen = seen[(seen >= 0) & ~np.isin(seen, self.trk_pid)]
        cand = [p for p in (self.points.get(i) for i in seen.tolist()) if p is not None and p.desc is not None]
        if not cand:
            return 0
        Xc = np.array([p.X for p in cand]) @ kf.R_cw.T + kf.t_cw
        idx = np.flatnonzero(Xc[:, 2] > 1e-6)
        if len(idx) == 0:
            return 0
        uv = self.cam.project_points(Xc[idx])
        vis = self.cam.inside(uv, border=12)
        idx, uv = idx[vis], uv[vis]
        if len(idx) == 0:
            return 0
        corners = self.detector.detect_all(image)
        if len(corners) == 0:
            return 0
        pi, pj, dij = _pairs_within(uv, corners, cfg.reacquire_radius_px)
        if len(pi) == 0:
            return 0
        need = np.unique(pj)
        got, desc = self.describer.describe(image, corners[need])
        row = np.full(len(corners), -1, np.int64)
        row[need[got]] = np.arange(len(got))
        keep = row[pj] >= 0
        pi, pj, dij = pi[keep], pj[keep], dij[keep]
        if len(pi) == 0:
            return 0
        pdesc = np.array([cand[i].desc for i in idx[pi]])
        ham = _POPCOUNT[np.bitwise_xor(pdesc, desc[row[pj]])].sum(axis=1)
        # distinctive: the best corner near a point clearly better than the second best
        by = np.lexsort((ham, pi))                       # by point, best first
        head = np.ones(len(by), bool)
        head[1:] = pi[by][1:] != pi[by][:-1]
        start = np.flatnonzero(head)
        second = np.full(len(idx), 1 << 30)
        two = start + 1 < len(by)
        two[two] &= ~head[start[two] + 1]
        second[pi[by][start[two]]] = ham[by][start[two] + 1]
        distinct = ham <= cfg.reacquire_ratio * second[pi]
        order = np.lexsort((dij, ham))
        order = order[distinct[order]]
        used_p, used_j = set(), set()
        found = []
        for k in order:
            if ham[k] > cfg.reacquire_max_hamming:
                break
            i, j = int(pi[k]), int(pj[k])
            if i in used_p or j in used_j:
                continue
            used_p.add(i)
            used_j.add(j)
            found.append((cand[idx[i]].id, j, row[j]))
        if not found:
            return 0
        pids = np.array([f[0] for f in found], np.int64)
        px = corners[[f[1] for f in found]]
        xs = self.cam.undistort(px)
        base = len(kf.px)
        kf.px = np.vstack([kf.px, px])
        kf.x = np.vstack([kf.x, xs])
        kf.point_ids = np.concatenate([kf.point_ids, pids])
        kf.desc = np.vstack([kf.desc, desc[[f[2] for f in found]]])
        kf.has_desc = np.concatenate([kf.has_desc, np.ones(len(found), bool)])
        for pid, x in zip(pids, xs):
            self.points[int(pid)].obs[kf.id] = x
        self.trk_px = np.vstack([self.trk_px, px]).astype(np.float32)
        self.trk_pid = np.concatenate([self.trk_pid, pids])
        self.trk_kf = np.concatenate([self.trk_kf, np.full(len(found), -1, np.int64)])
        self.trk_fi = np.concatenate([self.trk_fi, base + np.arange(len(found), dtype=np.int64)])
        return len(found)

    def _make_keyframe(self, t_ns, image) -> Keyframe:
        cfg = self.cfg
        n = len(self.trk_px)
        kf = self._new_keyframe(t_ns, self._R_cw, self._t_cw, self.trk_px, image)
        if self._gyro_ok and self._anchor_kf in self.keyframes:
            kf.gyro_prev_id, kf.R_gyro_prev, kf.gyro_dt_s = self._anchor_kf, self._R_gyro_acc.copy(), self._gyro_acc_s
            kf.gyro_bias_c = self._bias_c()
        x_cur = kf.x
        kf.point_ids[:] = self.trk_pid
        for i in np.flatnonzero(self.trk_pid >= 0):
            p = self.points.get(int(self.trk_pid[i]))
            if p is not None:
                p.obs[kf.id] = x_cur[i]
        # triangulate candidates against their first keyframe
        cand = np.flatnonzero(self.trk_pid < 0)
        by_kf: dict[int, list[int]] = {}
        for i in cand:
            by_kf.setdefault(int(self.trk_kf[i]), []).append(int(i))
        for k0, rows in by_kf.items():
            kf0 = self.keyframes.get(k0)
            if kf0 is None:
                continue
            rows = np.array(rows)
            x0 = kf0.x[self.trk_fi[rows]]
            x1 = x_cur[rows]
            X = self._triangulate(kf0.R_cw, kf0.t_cw, kf.R_cw, kf.t_cw, x0, x1)
            ok = self._check_points(X, kf0.R_cw, kf0.t_cw, kf.R_cw, kf.t_cw, x0, x1)
            for i, Xi in zip(rows[ok], X[ok]):
                p = MapPoint(self._next_pt, Xi.copy())
                self._next_pt += 1
                fi = self.trk_fi[i]
                p.desc = kf0.desc[fi] if kf0.has_desc[fi] else (kf.desc[i] if kf.has_desc[i] else None)
                p.obs[k0] = kf0.x[self.trk_fi[i]]
                p.obs[kf.id] = x_cur[i]
                self.points[p.id] = p
                kf0.point_ids[self.trk_fi[i]] = p.id
                kf.point_ids[i] = p.id
                self.trk_pid[i] = p.id
        # candidates keep their first keyframe (the longest baseline for the next try); map
        # points refer to this keyframe's features; candidates too old to triangulate go
        self.trk_kf = np.where(self.trk_pid < 0, self.trk_kf, -1).astype(np.int64)
        self.trk_fi = np.where(self.trk_pid < 0, self.trk_fi, np.arange(n)).astype(np.int64)
        stale = (self.trk_pid < 0) & (self.trk_kf >= 0) & (self.trk_kf < kf.id - cfg.candidate_max_keyframes)
        if stale.any():
            self._keep(~stale)
            kf.px, kf.x, kf.point_ids = kf.px[~stale], kf.x[~stale], kf.point_ids[~stale]
            kf.desc, kf.has_desc = kf.desc[~stale], kf.has_desc[~stale]
            self.trk_fi = np.where(self.trk_pid < 0, self.trk_fi, np.arange(len(self.trk_pid))).astype(np.int64)
        window = sorted(self.keyframes)[-cfg.window:]
        centres = np.array([self.keyframes[k].center for k in window])
        if np.linalg.norm(centres.max(axis=0) - centres.min(axis=0)) > 0.05 * self._depth:
            # (a window without baseline, e.g. turning on the spot, says nothing of structure or scale)
            self.ba_stats = local_ba(self.keyframes, self.points, window, self.sigma,
                                     outlier_norm=4.0 * self.sigma,
                                     min_fixed_baseline=cfg.ba_min_fixed_baseline * self._depth, **self._ba_gyro())
            self._new_bias(self.ba_stats)
        self._prune_points()
        self._R_cw, self._t_cw = kf.R_cw.copy(), kf.t_cw.copy()
        self._after_keyframe(kf, image)
        return kf

    def _prune_points(self):
        gone = [pid for pid, p in self.points.items() if len(p.obs) < 2]
        for pid in gone:
            del self.points[pid]
        if gone:
            dead = np.isin(self.trk_pid, np.array(gone, np.int64))
            self._keep(~dead)

    # ------------------------------------------------------------------ tracking
    def _predict(self, R_c1c0):
        R = self._R_cw if R_c1c0 is None else R_c1c0 @ self._R_cw
        C = -self._R_cw.T @ self._t_cw + self._velocity
        return R, -R @ C

    def _track(self, t_ns, image, pyr, R_c1c0) -> VoResult:
        cfg = self.cfg
        self._gyro_step(R_c1c0, (t_ns - self._prev_t) * 1e-9)
        R_prior = self._gyro_prior()
        R_pred, t_pred = self._predict(R_c1c0)
        if R_prior is not None:
            C = -R_pred.T @ t_pred
            R_pred, t_pred = R_prior, -R_prior @ C
        guess = self.trk_px.copy()
        mp = self.trk_pid >= 0
        if mp.any():
            Xw = np.array([self.points[p].X for p in self.trk_pid[mp]])
            Xc = Xw @ R_pred.T + t_pred
            front = Xc[:, 2] > 1e-6
            g = guess[mp]
            g[front] = self.cam.project_points(Xc[front])
            guess[mp] = g
        if (~mp).any() and R_c1c0 is not None:
            guess[~mp] = self._rotate_pixels(self.trk_px[~mp], R_c1c0)
        p1, ok = track(self._prev_pyr, pyr, self.trk_px, guess)
        ok &= self.cam.inside(p1)
        self.trk_px = p1
        self._keep(ok)
        tracked = len(self.trk_px)
        mp = self.trk_pid >= 0
        n_mp = int(mp.sum())
        if n_mp < cfg.min_inliers:
            return self._lose(t_ns, tracked, f"{n_mp} map points tracked")
        idx = np.flatnonzero(mp)
        Xw = np.array([self.points[p].X for p in self.trk_pid[idx]])
        x = self.cam.undistort(self.trk_px[idx])
        pose = self._pnp(Xw, x, R_pred, t_pred, R_prior)
        if pose is None:
            return self._lose(t_ns, tracked, "PnP failed")
        R_cw, t_cw, inliers, rms, cov = pose
        n_in = len(inliers)
        ratio = n_in / len(idx)
        C_new, C_old = -R_cw.T @ t_cw, -self._R_cw.T @ self._t_cw
        jump = np.linalg.norm(C_new - C_old - self._velocity)
        if n_in < cfg.min_inliers or ratio < cfg.min_inlier_ratio or jump > cfg.max_jump_depth_ratio * self._depth:
            return self._lose(t_ns, tracked, f"{n_in} inliers ({ratio:.0%}), step {jump / self._depth:.2f} depth")
        outl = np.ones(len(idx), bool)
        outl[inliers] = False
        keep = np.ones(len(self.trk_px), bool)
        keep[idx[outl]] = False
        self._keep(keep)
        self._velocity = 0.5 * self._velocity + 0.5 * (C_new - C_old)
        self._R_cw, self._t_cw = R_cw, t_cw
        state = self.state = VoState.TRACKING
        self._since_kf += 1
        n_mp_now = int((self.trk_pid >= 0).sum())
        moved = np.linalg.norm(C_new - self._last_kf.center) if self._last_kf is not None else 0.0
        kf = None
        if self._since_kf >= cfg.kf_min_frames and (
                n_mp_now < cfg.kf_track_ratio * self._kf_tracked or moved > cfg.kf_distance_ratio * self._depth
                or (n_mp_now < cfg.kf_min_map_points and (moved > 0.03 * self._depth or self._since_kf >= 10))
                or self._since_kf >= cfg.kf_max_frames):
            kf = self._make_keyframe(t_ns, image)
        return self._result(t_ns, state, tracked, n_in, ratio, rms, kf, cov)

    def _pnp(self, Xw, x, R0, t0, R_prior=None):
        cfg = self.cfg
        if len(Xw) < 6:
            return None
        rvec = _rodrigues(R0).reshape(3, 1)
        tvec = t0.reshape(3, 1).astype(np.float64)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(Xw.astype(np.float64), x.astype(np.float64), np.eye(3), None,
                                                 rvec.copy(), tvec.copy(), useExtrinsicGuess=True,
                                                 iterationsCount=60, reprojectionError=cfg.pnp_threshold_px / self.cam.f,
                                                 confidence=0.99, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inl is None or len(inl) < 6:
            return None
        inl = inl.reshape(-1)
        if R_prior is not None:
            R, t = refine_pose(Xw[inl], x[inl], cv2.Rodrigues(rvec)[0], tvec.reshape(3), self.sigma, R_prior,
                               self._prior_sigma(self._gyro_acc_s))
        else:
            rvec, tvec = cv2.solvePnPRefineLM(Xw[inl].astype(np.float64), x[inl].astype(np.float64), np.eye(3), None,
                                              rvec, tvec)
            R, t = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        rms, cov = self._pose_cov(Xw[inl], x[inl], R, t)
        return R, t, inl, rms, cov

    def _pose_cov(self, Xw, x, R_cw, t_cw):
        """(RMS reprojection error in px, 6x6 covariance of (rvec, tvec) of T_cw: sigma^2 (J^T J)^-1)."""
        rvec = _rodrigues(R_cw)
        proj, J = cv2.projectPoints(np.asarray(Xw, np.float64), rvec, np.asarray(t_cw, np.float64), np.eye(3), None)
        r = proj.reshape(-1, 2) - x
        rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) * self.cam.f
        J = J[:, :6]
        var = max(float(np.mean(r * r)), self.sigma ** 2)
        try:
            cov = var * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            cov = None
        return rms, cov

    def _lose(self, t_ns, tracked, why: str) -> VoResult:
        self.losses += 1
        self.state = VoState.LOST
        self._gyro_ok = False
        self._lost_frames = 0
        log.info("VO lost at t = %.3f s: %s", t_ns * 1e-9, why)
        return VoResult(t_ns, VoState.LOST, None, None, tracked=tracked)

    # ------------------------------------------------------------------ relocalisation
    def _relocalise(self, t_ns, image, pyr) -> VoResult:
        cfg = self.cfg
        self._lost_frames += 1
        if self._lost_frames % cfg.reloc_every:
            return VoResult(t_ns, VoState.LOST, None, None)
        px, desc = self.describer.detect_and_describe(image)
        if len(px) < cfg.reloc_min_inliers:
            return VoResult(t_ns, VoState.LOST, None, None, tracked=len(px))
        x = self.cam.undistort(px)
        ids = sorted(self.keyframes)
        last_c = -self._R_cw.T @ self._t_cw
        near = sorted(ids, key=lambda k: np.linalg.norm(self.keyframes[k].center - last_c))[:4]
        tried = list(dict.fromkeys(list(reversed(ids[-cfg.reloc_keyframes:])) + near))
        best = None
        for k in tried:
            kf = self.keyframes[k]
            sel = np.flatnonzero(kf.has_desc & (kf.point_ids >= 0))
            sel = np.array([i for i in sel if int(kf.point_ids[i]) in self.points], np.int64)
            if len(sel) < cfg.reloc_min_inliers:
                continue
            m = self.describer.match(desc, kf.desc[sel])
            if len(m) < cfg.reloc_min_inliers:
                continue
            q, tr = m[:, 0], sel[m[:, 1]]
            # one map point per query feature; one query per map point
            _, uq = np.unique(kf.point_ids[tr], return_index=True)
            q, tr = q[uq], tr[uq]
            if len(q) < cfg.reloc_min_inliers:
                continue
            Xw = np.array([self.points[int(p)].X for p in kf.point_ids[tr]])
            ok, rvec, tvec, inl = cv2.solvePnPRansac(Xw, x[q].astype(np.float64), np.eye(3), None,
                                                     iterationsCount=200,
                                                     reprojectionError=2.5 / self.cam.f, confidence=0.999,
                                                     flags=cv2.SOLVEPNP_AP3P)
            if not ok or inl is None or len(inl) < max(cfg.reloc_min_inliers, cfg.reloc_min_ratio * len(q)):
                continue
            inl = inl.reshape(-1)
            if best is None or len(inl) > len(best[3]):
                best = (rvec, tvec, (q, tr, Xw), inl, k)
        if best is None:
            return VoResult(t_ns, VoState.LOST, None, None, tracked=len(px))
        rvec, tvec, (q, tr, Xw), inl, k = best
        rvec, tvec = cv2.solvePnPRefineLM(Xw[inl], x[q][inl].astype(np.float64), np.eye(3), None, rvec, tvec)
        R_cw = cv2.Rodrigues(rvec)[0]
        t_cw = tvec.reshape(3)
        kf = self.keyframes[k]
        self.trk_px = px[q][inl].astype(np.float32)
        self.trk_pid = kf.point_ids[tr][inl].astype(np.int64)
        self.trk_kf = np.full(len(inl), -1, np.int64)
        self.trk_fi = np.arange(len(inl), dtype=np.int64)
        self._R_cw, self._t_cw = R_cw, t_cw
        self._velocity = np.zeros(3)
        self.relocalisations += 1
        self.state = VoState.RELOCALISED
        self._since_kf = 0
        self._kf_tracked = len(inl)
        self._last_kf = kf
        self._gyro_anchor(R_cw, None)
        log.info("VO relocalised at t = %.3f s against keyframe %d: %d inliers", t_ns * 1e-9, k, len(inl))
        rms, cov = self._pose_cov(Xw[inl], x[q][inl], R_cw, t_cw)
        return self._result(t_ns, VoState.RELOCALISED, len(px), len(inl), len(inl) / len(q), rms, None, cov)

    # ------------------------------------------------------------------ output
    def _result(self, t_ns, state, tracked, inliers, ratio, rms, kf, cov=None) -> VoResult:
        T = np.eye(4)
        T[:3, :3] = self._R_cw.T
        T[:3, 3] = -self._R_cw.T @ self._t_cw
        return VoResult(t_ns, state, T, cov, tracked=tracked, inliers=inliers, inlier_ratio=float(ratio),
                        reproj_px=rms, keyframe=kf is not None, keyframe_id=None if kf is None else kf.id)

    def summary(self) -> dict:
        return {"frames": self.frames, "keyframes": self.keyframe_count, "map_points": len(self.points),
                "losses": self.losses, "relocalisations": self.relocalisations, "state": self.state.value}
