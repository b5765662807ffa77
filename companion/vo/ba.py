"""Local windowed bundle adjustment with GTSAM (Levenberg-Marquardt, Huber-robust reprojection).

The window is the newest keyframes; its two oldest are held fixed, which fixes the gauge and
the scale. The problem holds the points seen at least twice in the window (at most
`max_points`), their observations there and in up to two older keyframes (fixed poses, so
the window's scale stays tied to the map behind it). It stays the same size whatever the
length of the flight: the paper's change to PTAM (a bounded local BA, not a global one).
Observations are ideal normalised coordinates, so the calibration is the identity.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

_K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)


@dataclass
class BaStats:
    keyframes: int = 0
    fixed: int = 0
    points: int = 0
    observations: int = 0
    error_before: float = 0.0
    error_after: float = 0.0
    outliers: int = 0
    gyro_factors: int = 0
    held: int = 0                        # points held fixed (a window whose fixed keyframes have no baseline)
    gyro_bias: np.ndarray | None = None   # the gyro bias estimated (rad/s, camera axes), when asked for


_B = gtsam.symbol("b", 0)


def _gyro_factor(model, key_i, key_j, key_b, R_ij_meas: np.ndarray, dt_s: float, bias_used: np.ndarray):
    """The gyro's rotation R_ij (camera i <- camera j, integrated over dt_s with bias_used) on the
    relative rotation of poses i and j (T_world_cam), with the bias b a variable: to first order
    the rotation integrated with b is R_ij Exp(-(b - bias_used) dt). Error Log(Exp(d dt) R_ij^T R_i^T R_j),
    d = b - bias_used; Jacobians on the right (gtsam's Pose3 chart: rotation first)."""
    R_meas_T = R_ij_meas.T

    def error(this, values, H):
        R_i = values.atPose3(key_i).rotation().matrix()
        R_j = values.atPose3(key_j).rotation().matrix()
        d = values.atVector(key_b) - bias_used
        R_rel = R_i.T @ R_j
        B = R_meas_T @ R_rel
        M = gtsam.Rot3.Expmap(d * dt_s).matrix() @ B
        e = gtsam.Rot3.Logmap(gtsam.Rot3(M))
        if H is not None:
            Jl = gtsam.Rot3.LogmapDerivative(e)
            H[0] = np.hstack([-Jl @ R_rel.T, np.zeros((3, 3))])
            H[1] = np.hstack([Jl, np.zeros((3, 3))])
            H[2] = Jl @ B.T * dt_s
        return e

    return gtsam.CustomFactor(model, [key_i, key_j, key_b], error)


def _pose(kf) -> gtsam.Pose3:
    R_wc = kf.R_cw.T
    return gtsam.Pose3(gtsam.Rot3(R_wc), gtsam.Point3(*(-R_wc @ kf.t_cw)))


def local_ba(keyframes: dict, points: dict, window: list[int], sigma_norm: float, *,
             max_iterations: int = 5, outlier_norm: float | None = None, max_points: int = 400,
             older: int = 2, gyro_sigma=None, gyro_bias: np.ndarray | None = None,
             gyro_bias_sigma: float = 1e-3, min_fixed_baseline: float = 0.0) -> BaStats:
    """Optimise the poses of `window` (keyframe ids, oldest first; the two oldest fixed) and the
    points they observe, in place. Observations further than outlier_norm (normalised units)
    from their projection afterwards are removed from their points; returns the figures.
    gyro_sigma(dt_s) -> rad: the gyro's rotation between linked keyframes (Keyframe.R_gyro_prev)
    becomes a factor on their relative rotation, of that 1-sigma error. With gyro_bias (rad/s,
    camera axes: the current estimate, a prior of gyro_bias_sigma) the bias is estimated too:
    each link's rotation is corrected for the difference between it and the bias the link was
    integrated with (Keyframe.gyro_bias_c); the estimate is returned in BaStats.gyro_bias."""
    st = BaStats()
    win = set(window)
    fixed = set(window[:2])
    # the window's points; their observations in the window, and in up to `older` keyframes
    # before it (held fixed: they tie the window's scale to the map behind it); bounded
    seen = np.unique(np.concatenate([keyframes[k].point_ids for k in window] + [np.zeros(0, np.int64)]))
    pts = [points[i] for i in seen[seen >= 0].tolist() if i in points]       # (by id, as the map holds them)
    pts = [p for p in pts if sum(k in win for k in p.obs) >= 2]
    if len(pts) > max_points:
        pts.sort(key=lambda p: -sum(k in win for k in p.obs))
        pts = pts[:max_points]
    use: dict[int, list[int]] = {}
    involved = set(win)
    for p in pts:
        ks = [k for k in p.obs if k in win]
        old = sorted((k for k in p.obs if k not in win and k in keyframes), reverse=True)[:older]
        use[p.id] = ks + old
        involved.update(old)
    fixed |= involved - win
    if len(involved - fixed) == 0 and not pts:
        return st
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    prior = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    for k in involved:
        pose = _pose(keyframes[k])
        values.insert(X(k), pose)
        if k in fixed:
            graph.add(gtsam.PriorFactorPose3(X(k), pose, prior))
    estimate_bias = gyro_sigma is not None and gyro_bias is not None
    if gyro_sigma is not None:
        for k in involved:
            kf = keyframes[k]
            if kf.R_gyro_prev is None or kf.gyro_prev_id not in involved:
                continue
            if k in fixed and kf.gyro_prev_id in fixed and not estimate_bias:
                continue
            model = gtsam.noiseModel.Isotropic.Sigma(3, gyro_sigma(kf.gyro_dt_s))
            if estimate_bias:
                graph.add(_gyro_factor(model, X(kf.gyro_prev_id), X(k), _B, kf.R_gyro_prev.T, kf.gyro_dt_s,
                                       kf.gyro_bias_c))
            else:
                # X = T_world_cam: between(prev, this) = T_cprev_cthis, whose rotation is R_gyro_prev^T
                between = gtsam.Pose3(gtsam.Rot3(kf.R_gyro_prev.T), gtsam.Point3(0.0, 0.0, 0.0))
                model = gtsam.noiseModel.Diagonal.Sigmas(np.array([model.sigma()] * 3 + [1e4] * 3))
                graph.add(gtsam.BetweenFactorPose3(X(kf.gyro_prev_id), X(k), between, model))
            st.gyro_factors += 1
    if estimate_bias and st.gyro_factors:
        values.insert(_B, np.asarray(gyro_bias, float))
        graph.add(gtsam.PriorFactorVector(_B, np.asarray(gyro_bias, float),
                                          gtsam.noiseModel.Isotropic.Sigma(3, gyro_bias_sigma)))
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                           gtsam.noiseModel.Isotropic.Sigma(2, sigma_norm))
    # fixed keyframes all at one place (after turning on the spot) leave the scale free: the
    # points seen before the window are then held where they are
    centres = np.array([_pose(keyframes[k]).translation() for k in fixed])
    hold = np.ptp(centres, axis=0).max() < min_fixed_baseline if len(centres) else False
    hold_model = gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)
    for p in pts:
        values.insert(L(p.id), gtsam.Point3(*p.X))
        if hold and len(use[p.id]) > sum(k in win for k in p.obs):
            graph.add(gtsam.PriorFactorPoint3(L(p.id), gtsam.Point3(*p.X), hold_model))
            st.held += 1
        for k in use[p.id]:
            x = p.obs[k]
            graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(float(x[0]), float(x[1])), noise, X(k),
                                                          L(p.id), _K))
            st.observations += 1
    st.keyframes, st.fixed, st.points = len(involved), len(fixed), len(pts)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-3)
    try:
        st.error_before = graph.error(values)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        st.error_after = graph.error(result)
    except RuntimeError:                 # an indeterminate system (a degenerate window): keep the estimate
        return st
    for k in involved - fixed:
        pose = result.atPose3(X(k))
        R_wc = pose.rotation().matrix()
        kf = keyframes[k]
        kf.R_cw = R_wc.T.copy()
        kf.t_cw = -kf.R_cw @ np.asarray(pose.translation())
    for p in pts:
        p.X = np.asarray(result.atPoint3(L(p.id)), dtype=float)
    if estimate_bias and st.gyro_factors:
        st.gyro_bias = np.asarray(result.atVector(_B), float)
    if outlier_norm is not None:
        for k in window:
            kf = keyframes[k]
            seen = [p for p in pts if k in p.obs]
            if not seen:
                continue
            Xc = np.array([p.X for p in seen]) @ kf.R_cw.T + kf.t_cw
            x = np.array([p.obs[k] for p in seen])
            with np.errstate(divide="ignore", invalid="ignore"):
                e = np.hypot(*(Xc[:, :2] / Xc[:, 2:3] - x).T)
            for i in np.flatnonzero((Xc[:, 2] <= 0) | ~(e <= outlier_norm)):
                del seen[i].obs[k]
                st.outliers += 1
    return st
