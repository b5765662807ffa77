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


def _pose(kf) -> gtsam.Pose3:
    R_wc = kf.R_cw.T
    return gtsam.Pose3(gtsam.Rot3(R_wc), gtsam.Point3(*(-R_wc @ kf.t_cw)))


def local_ba(keyframes: dict, points: dict, window: list[int], sigma_norm: float, *,
             max_iterations: int = 5, outlier_norm: float | None = None, max_points: int = 400,
             older: int = 2) -> BaStats:
    """Optimise the poses of `window` (keyframe ids, oldest first; the two oldest fixed) and the
    points they observe, in place. Observations further than outlier_norm (normalised units)
    from their projection afterwards are removed from their points; returns the figures."""
    st = BaStats()
    win = set(window)
    fixed = set(window[:2])
    # the window's points; their observations in the window, and in up to `older` keyframes
    # before it (held fixed: they tie the window's scale to the map behind it); bounded
    pts = [p for p in points.values() if sum(k in win for k in p.obs) >= 2]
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
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                           gtsam.noiseModel.Isotropic.Sigma(2, sigma_norm))
    for p in pts:
        values.insert(L(p.id), gtsam.Point3(*p.X))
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
    if outlier_norm is not None:
        for p in pts:
            for k in [k for k in p.obs if k in win]:
                kf = keyframes[k]
                Xc = kf.R_cw @ p.X + kf.t_cw
                if Xc[2] <= 0 or np.hypot(*(Xc[:2] / Xc[2] - p.obs[k])) > outlier_norm:
                    del p.obs[k]
                    st.outliers += 1
    return st
