"""Geometric verification of a place-recognition candidate: matches, P3P RANSAC, refinement.

A candidate from the index (a keyframe whose features have 3-D points in its world) is
accepted only if the query's features match enough of its points under one camera pose:

1. ORB matches in Hamming distance (brute force, groundstation.place.hamming: four times
   OpenCV's BFMatcher here), Lowe's ratio test, one query feature per candidate feature (the
   closest).
2. Optionally a known rotation of the query camera in the candidate's world (the VO's or the
   IMU's relative rotation composed with the candidate's attitude: the paper's lesson, the
   relative rotation predicts the matches): with the rotation known, two matches fix the
   translation, so a small RANSAC over pairs keeps only the matches whose bearings agree with
   it within `prior_tol_deg` and drops most outliers before the P3P stage. The accepted pose
   must then agree with the prior within twice that. With a whole predicted pose (the
   localiser's, once a vehicle is in the map's frame) the candidate's points are projected and
   each query feature is matched only among those predicted near it (guided matching).
3. P3P LO-RANSAC (PoseLib: Lambda Twist P3P, local optimisation, seeded) on the undistorted
   bearings, then a nonlinear least-squares refinement of the pose on the inliers (PoseLib's
   Levenberg-Marquardt, plain squared loss) and the inliers re-read from the refined pose.
4. Acceptance: at least `min_inliers` inliers and at least `min_inlier_ratio` of the matches.

Pixels are raw (distorted) cam0 pixels; they are undistorted with
companion.vo.features.PinholeCamera and handed to PoseLib as an ideal pinhole camera of focal
length f (the mean of fx, fy), so the thresholds are in ideal pixels.

`verify_2d2d` is the variant for a pair without 3-D points: the essential matrix by PoseLib's
five-point LO-RANSAC with refinement; it gives the relative rotation and the direction of the
translation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import poselib

from common.errors import SflyError
from groundstation.place.hamming import nearest_two


class VerifyError(SflyError):
    """Verification inputs that do not fit together (shapes, types)."""


@dataclass(frozen=True)
class VerifyConfig:
    ratio: float = 0.8                 # Lowe's ratio test on the two nearest Hamming distances
    max_hamming: int = 64              # of 256 bits
    reproj_px: float = 2.0             # RANSAC inlier threshold, ideal pixels
    min_inliers: int = 25
    min_inlier_ratio: float = 0.2      # inliers / matches
    min_iterations: int = 200
    max_iterations: int = 2_000        # at the lowest accepted inlier ratio (0.2) P3P needs 1,146 for 99.99 %
    seed: int = 0                      # RANSAC's Generator (PoseLib's and the prior's)
    prior_tol_deg: float = 5.0         # how far a rotation prior may be off
    prior_hypotheses: int = 500        # pairs tried for the translation under a rotation prior
    epipolar_px: float = 1.5           # 2D-2D: Sampson error threshold, ideal pixels


@dataclass(frozen=True)
class Verification:
    """The outcome for one (query, candidate) pair."""
    accepted: bool
    reason: str                        # "accepted" or why not
    T_cam_world: np.ndarray | None     # (4, 4) the query camera in the candidate's world
    inliers: np.ndarray                # (K, 2) int64 (query feature, candidate feature)
    n_matches: int                     # after the ratio test (and the prior's filter)
    n_inliers: int
    rms_px: float                      # reprojection RMS of the inliers, ideal pixels
    cov: np.ndarray | None             # (6, 6) of (rotation, translation), left perturbation of T_cam_world

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / self.n_matches if self.n_matches else 0.0


@dataclass(frozen=True)
class RelativeVerification:
    """2D-2D outcome: R_q_c, t_q_c (unit) map candidate camera coordinates into the query's."""
    accepted: bool
    reason: str
    R_q_c: np.ndarray | None
    t_q_c: np.ndarray | None
    inliers: np.ndarray
    n_matches: int
    n_inliers: int


def match_descriptors(query: np.ndarray, train: np.ndarray, ratio: float = 0.8, max_hamming: int = 64,
                      mask: np.ndarray | None = None) -> np.ndarray:
    """(K, 2) int64 (query index, train index): nearest neighbours in Hamming distance that pass
    the ratio test, at most one query per train descriptor (the closest; ties: lower index).
    `mask` (Q, T) bool: the pairs that may match (guided matching); the ratio test is then
    among a query's allowed pairs, and a query with a single allowed pair keeps it."""
    for name, d in (("query", query), ("train", train)):
        if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != 32:
            raise VerifyError(f"match: {name} descriptors must be (N, 32) uint8, got {d.shape} {d.dtype}")
    if len(query) == 0 or len(train) < 2:
        return np.zeros((0, 2), np.int64)
    arg, d1, d2 = nearest_two(query, train, mask)
    single = mask is not None and d2 >= 1 << 30                  # the only allowed pair of a query
    ok = (arg >= 0) & (d1 <= max_hamming) & ((d1 < ratio * d2) | single)
    rows = np.column_stack([np.flatnonzero(ok), arg[ok], d1[ok]])
    if len(rows) == 0:
        return np.zeros((0, 2), np.int64)
    a = np.array(rows, np.float64)
    order = np.lexsort((a[:, 0], a[:, 2], a[:, 1]))          # by train, then distance, then query
    a = a[order]
    first = np.ones(len(a), bool)
    first[1:] = a[1:, 1] != a[:-1, 1]
    out = a[first][:, :2].astype(np.int64)
    return out[np.argsort(out[:, 0], kind="stable")]


def _bearings(x_norm: np.ndarray) -> np.ndarray:
    b = np.column_stack([x_norm, np.ones(len(x_norm))])
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def _prior_filter(b: np.ndarray, X: np.ndarray, R: np.ndarray, tol_rad: float, n_hyp: int,
                  rng: np.random.Generator) -> np.ndarray:
    """Matches (bearings b (N, 3), points X (N, 3)) consistent with one translation under the
    known rotation R (camera <- world): a bool mask. For unit b, |b x (R X + t)|^2 is
    (R X + t)^T (I - b b^T) (R X + t), so two matches give t in closed form."""
    n = len(b)
    P = X @ R.T
    proj = np.eye(3)[None] - b[:, :, None] * b[:, None, :]              # (N, 3, 3) I - b b^T
    i = rng.integers(0, n, n_hyp)
    j = rng.integers(0, n - 1, n_hyp)
    j = j + (j >= i)
    M = proj[i] + proj[j]
    y = -(np.einsum("hab,hb->ha", proj[i], P[i]) + np.einsum("hab,hb->ha", proj[j], P[j]))
    ok = np.abs(np.linalg.det(M)) > 1e-9
    t = np.zeros((n_hyp, 3))
    t[ok] = np.linalg.solve(M[ok], y[ok][..., None])[..., 0]
    Y = P[None] + t[:, None, :]                                          # (H, N, 3) points in the camera
    cos = np.einsum("hnc,nc->hn", Y, b) / np.maximum(np.linalg.norm(Y, axis=2), 1e-12)
    inl = (cos > np.cos(tol_rad)) & (Y[..., 2] > 0) & ok[:, None]
    best = int(np.argmax(inl.sum(axis=1)))                               # first of the best: deterministic
    return inl[best]


def _pose_cov(R: np.ndarray, t: np.ndarray, X: np.ndarray, x: np.ndarray, f: float) -> tuple[float, np.ndarray | None]:
    """Reprojection RMS (ideal px) and the Gauss-Newton covariance (sigma^2 (J^T J)^-1) of a
    left perturbation (rotation, translation) of T_cam_world, sigma from the residuals."""
    Y = X @ R.T + t
    z = Y[:, 2]
    r = (Y[:, :2] / z[:, None] - x) * f
    rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) if len(r) else float("nan")
    if len(r) < 4:
        return rms, None
    Jp = np.zeros((len(Y), 2, 3))                 # d(projection in px)/dY
    Jp[:, 0, 0] = f / z
    Jp[:, 1, 1] = f / z
    Jp[:, 0, 2] = -f * Y[:, 0] / z ** 2
    Jp[:, 1, 2] = -f * Y[:, 1] / z ** 2
    skew = np.zeros((len(Y), 3, 3))               # dY/domega = -[Y]x, dY/dv = I
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -Y[:, 2], Y[:, 1], -Y[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = Y[:, 2], -Y[:, 1], Y[:, 0]
    J = np.concatenate([Jp @ -skew, Jp], axis=2).reshape(-1, 6)
    dof = max(2 * len(Y) - 6, 1)
    sigma2 = max(float(np.sum(r * r)) / dof, 1e-4)
    try:
        return rms, sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return rms, None


def _refused(reason: str, n_matches: int = 0, inliers=None) -> Verification:
    inl = np.zeros((0, 2), np.int64) if inliers is None else inliers
    return Verification(False, reason, None, inl, n_matches, len(inl), float("nan"), None)


def verify_pnp(query_px: np.ndarray, query_desc: np.ndarray, cand_desc: np.ndarray, cand_X: np.ndarray, camera,
               conf: VerifyConfig = VerifyConfig(), R_cam_world_prior: np.ndarray | None = None,
               matches: np.ndarray | None = None, T_cam_world_prior: np.ndarray | None = None,
               search_radius_px: float = 40.0) -> Verification:
    """Verify a query (raw pixels (N, 2), descriptors (N, 32)) against a candidate's features
    (descriptors (M, 32), 3-D points (M, 3) in its world, NaN rows: no point) seen through
    `camera` (a PinholeCamera). `R_cam_world_prior`: the query camera's rotation in the
    candidate's world if known. `T_cam_world_prior`: its whole pose if known (the localiser's
    prediction): then a query feature is matched only to the points predicted within
    `search_radius_px` (ideal pixels) of it, and its rotation serves as the rotation prior.
    `matches` (K, 2): skip matching and use these."""
    query_px = np.asarray(query_px, np.float64).reshape(-1, 2)
    cand_X = np.asarray(cand_X, np.float64).reshape(-1, 3)
    if len(query_px) != len(query_desc) or len(cand_X) != len(cand_desc):
        raise VerifyError(f"verify: {len(query_px)} query pixels for {len(query_desc)} descriptors, "
                          f"{len(cand_X)} candidate points for {len(cand_desc)} descriptors")
    has = np.all(np.isfinite(cand_X), axis=1)
    if T_cam_world_prior is not None:
        T_prior = np.asarray(T_cam_world_prior, float)
        if R_cam_world_prior is None:
            R_cam_world_prior = T_prior[:3, :3]
        Y = cand_X @ T_prior[:3, :3].T + T_prior[:3, 3]
        has &= Y[:, 2] > 1e-6
    sel = np.flatnonzero(has)
    if matches is None:
        mask = None
        if T_cam_world_prior is not None:
            f0 = float(camera.f)
            pred = Y[sel, :2] / Y[sel, 2:3] * f0                           # ideal pixels
            xq = camera.undistort(query_px) * f0
            # squared distances by |a|^2 + |b|^2 - 2 a.b (one matrix product: the (N, M, 2) difference
            # array took most of a guided query's time)
            d2 = (xq * xq).sum(axis=1)[:, None] + (pred * pred).sum(axis=1)[None, :] - 2.0 * (xq @ pred.T)
            mask = d2 < search_radius_px ** 2
        m = match_descriptors(query_desc, cand_desc[sel], conf.ratio, conf.max_hamming, mask)
        m[:, 1] = sel[m[:, 1]]
    else:
        m = np.asarray(matches, np.int64).reshape(-1, 2)
        m = m[has[m[:, 1]]]
    if len(m) < max(conf.min_inliers, 4):
        return _refused(f"{len(m)} matches with 3-D points, fewer than {max(conf.min_inliers, 4)}", len(m))
    x = camera.undistort(query_px[m[:, 0]])
    X = cand_X[m[:, 1]]
    rng = np.random.default_rng(conf.seed)
    if R_cam_world_prior is not None:
        keep = _prior_filter(_bearings(x), X, np.asarray(R_cam_world_prior, float), np.radians(conf.prior_tol_deg),
                             conf.prior_hypotheses, rng)
        m, x, X = m[keep], x[keep], X[keep]
        if len(m) < max(conf.min_inliers, 4):
            return _refused(f"{len(m)} matches agree with the rotation prior, fewer than {conf.min_inliers}", len(m))
    f = float(camera.f)
    cam = {"model": "SIMPLE_PINHOLE", "width": int(camera.width), "height": int(camera.height), "params": [f, 0.0, 0.0]}
    ransac = {"max_reproj_error": conf.reproj_px, "min_iterations": conf.min_iterations,
              "max_iterations": conf.max_iterations, "seed": int(rng.integers(1 << 31))}
    pose, info = poselib.estimate_absolute_pose(x * f, X, cam, ransac, {"loss_type": "CAUCHY", "loss_scale": 1.0})
    inl = np.asarray(info["inliers"], bool)
    if inl.sum() < 4:
        return _refused(f"RANSAC found {int(inl.sum())} inliers of {len(m)} matches", len(m), m[inl])
    # refine on the inliers with a plain squared loss, then re-read the inliers from the refined pose
    pose, _ = poselib.refine_absolute_pose(x[inl] * f, X[inl], pose, cam, {"loss_type": "TRIVIAL", "max_iterations": 50})
    R, t = np.asarray(pose.R), np.asarray(pose.t)
    Y = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm((Y[:, :2] / Y[:, 2:3] - x) * f, axis=1)
    inl = (Y[:, 2] > 0) & (err < conf.reproj_px)
    n_inl = int(inl.sum())
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    rms, cov = _pose_cov(R, t, X[inl], x[inl], f)
    ratio = n_inl / len(m)
    if n_inl < conf.min_inliers:
        reason = f"{n_inl} inliers of {len(m)} matches, fewer than {conf.min_inliers}"
    elif ratio < conf.min_inlier_ratio:
        reason = f"inlier ratio {ratio:.2f} ({n_inl} of {len(m)}) below {conf.min_inlier_ratio}"
    elif R_cam_world_prior is not None and _angle_deg(R, R_cam_world_prior) > 2 * conf.prior_tol_deg:
        reason = f"pose {_angle_deg(R, R_cam_world_prior):.1f} deg off the rotation prior"
    else:
        reason = "accepted"
    return Verification(reason == "accepted", reason, T, m[inl], len(m), n_inl, rms, cov)


def verify_keyframes(query, candidate, camera, conf: VerifyConfig = VerifyConfig(),
                     R_cam_world_prior: np.ndarray | None = None) -> Verification:
    """verify_pnp of two keyframe records (companion.keyframes.KeyframeRecord or alike): the
    query's features against the candidate's features that measure a map point."""
    return verify_pnp(query.px, query.desc, candidate.desc, candidate.point_positions(), camera, conf,
                      R_cam_world_prior)


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(np.asarray(Ra) @ np.asarray(Rb).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def verify_2d2d(query_px: np.ndarray, query_desc: np.ndarray, cand_px: np.ndarray, cand_desc: np.ndarray, camera,
                conf: VerifyConfig = VerifyConfig()) -> RelativeVerification:
    """Verify a pair by its epipolar geometry (no 3-D points needed): five-point LO-RANSAC on
    the essential matrix, refined; accepted on the same inlier count and ratio as verify_pnp."""
    m = match_descriptors(query_desc, cand_desc, conf.ratio, conf.max_hamming)
    none = np.zeros((0, 2), np.int64)
    if len(m) < max(conf.min_inliers, 5):
        return RelativeVerification(False, f"{len(m)} matches, fewer than {max(conf.min_inliers, 5)}", None, None,
                                    none, len(m), 0)
    f = float(camera.f)
    xq = camera.undistort(np.asarray(query_px, np.float64)[m[:, 0]]) * f
    xc = camera.undistort(np.asarray(cand_px, np.float64)[m[:, 1]]) * f
    cam = {"model": "SIMPLE_PINHOLE", "width": int(camera.width), "height": int(camera.height), "params": [f, 0.0, 0.0]}
    ransac = {"max_epipolar_error": conf.epipolar_px, "min_iterations": conf.min_iterations,
              "max_iterations": conf.max_iterations, "seed": int(conf.seed)}
    # poselib's relative pose maps camera 1 into camera 2: x2 ~ R x1 + t; camera 1 = candidate
    pose, info = poselib.estimate_relative_pose(xc, xq, cam, cam, ransac, {})
    inl = np.asarray(info["inliers"], bool)
    n_inl = int(inl.sum())
    ratio = n_inl / len(m)
    if n_inl < conf.min_inliers:
        reason = f"{n_inl} inliers of {len(m)} matches, fewer than {conf.min_inliers}"
    elif ratio < conf.min_inlier_ratio:
        reason = f"inlier ratio {ratio:.2f} ({n_inl} of {len(m)}) below {conf.min_inlier_ratio}"
    else:
        reason = "accepted"
    ok = reason == "accepted"
    return RelativeVerification(ok, reason, np.asarray(pose.R) if ok else None, np.asarray(pose.t) if ok else None,
                                m[inl], len(m), n_inl)
