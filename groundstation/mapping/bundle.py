"""Global bundle adjustment over every vehicle's keyframes and landmarks (GTSAM).

After the pose graph's pre-alignment, the keyframe poses (T_map_cam0) and the 3-D points
of all vehicles are optimised together by the reprojection error of every observation (the
paper: "optimizes the poses and the 3-D positions of all features at the same time"). The
landmarks are the vehicles' VO map points; a verified loop closure adds the query's
observations of the reference keyframe's points (the inliers of its P3P RANSAC) and, where
the query's feature measures a point of its own, merges the two into one landmark, so the
vehicles' maps share points where their paths cross.

Besides the reprojection factors (Huber-robust, ideal normalised coordinates), the problem
keeps the VO's odometry between consecutive keyframes as a loose prior (it holds the metric
scale that the stereo gave, which a monocular bundle adjustment leaves free) and each
component's first keyframe fixed (the gauge); it is levelled afterwards (posegraph.level). Two
rounds: observations further than `outlier_px` from their projection after the first are dropped.
"""
from __future__ import annotations

import logging
import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from companion.vo.features import PinholeCamera
from groundstation.mapping.posegraph import SparseMap, _matrix, _pose3, add_gauge, level, odometry_edges

log = logging.getLogger(__name__)

_K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)

DEFAULT_CONF = {
    "sigma_px": 1.0,
    "outlier_px": 3.0,
    "odo_rot_sigma_rad": 0.002,           # the VO's rotations are the gyro's between keyframes
    "odo_trans_sigma_m": 0.05,
    "odo_trans_rel": 0.05,
    "max_iterations": 15,
    "rounds": 2,
}


class _Landmarks:
    """Union-find over (vehicle, VO point id): one landmark per merged set."""

    def __init__(self):
        self.parent: dict[tuple[int, int], tuple[int, int]] = {}

    def find(self, a):
        self.parent.setdefault(a, a)
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a, b):
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


def observations(m: SparseMap) -> tuple[list[tuple[int, tuple[int, int], np.ndarray, int]], _Landmarks]:
    """(keyframe g, landmark (vehicle, point id) before merging, normalised xy, feature index) for every
    observation, with the union-find of the merges the closures make."""
    uf = _Landmarks()
    obs = []
    norm = {}
    for vi, v in enumerate(m.vehicles):
        cam = PinholeCamera.from_info(v.cam0)
        for k, kf in enumerate(v.keyframes):
            g = m.offsets[vi] + k
            x = cam.undistort(kf.px)
            norm[g] = x
            for i in np.flatnonzero(kf.point_ids >= 0):
                obs.append((g, (vi, int(kf.point_ids[i])), x[i], int(i)))
    for c in m.closures:
        if m.component[c.ref] != m.component[c.query]:
            continue
        vr, kq = m.vehicle_of(c.ref), m.keyframe(c.query)
        vq = m.vehicle_of(c.query)
        for fi, pid in c.matches:
            ref_lm = (vr, int(pid))
            own = int(kq.point_ids[fi])
            if own >= 0:
                uf.union(ref_lm, (vq, own))
            else:
                obs.append((c.query, ref_lm, norm[c.query][fi], int(fi)))
    return obs, uf


def _initial_point(m: SparseMap, g: int, vi: int, pid: int) -> np.ndarray | None:
    kf = m.keyframe(g)
    j = np.searchsorted(kf.points_id, pid)
    if j >= len(kf.points_id) or kf.points_id[j] != pid:
        return None
    X_vo = kf.points_X[j]
    T = kf.T_world_cam
    X_cam = T[:3, :3].T @ (X_vo - T[:3, 3]) * m.scale_m[g]
    return m.T_map_cam[g][:3, :3] @ X_cam + m.T_map_cam[g][:3, 3]


def bundle_adjust(m: SparseMap, conf: dict | None = None) -> dict:
    """Optimise m.T_map_cam and the landmarks in place (m.landmarks: landmark key -> position,
    m.landmark_obs: key -> [(g, feature index)]); returns figures."""
    c = {**DEFAULT_CONF, **(conf or {})}
    raw, uf = observations(m)
    # landmark -> its observations (one per keyframe), initial position from its first keyframe
    by_lm: dict[tuple[int, int], list[tuple[int, np.ndarray, int]]] = {}
    for g, lm, x, fi in raw:
        by_lm.setdefault(uf.find(lm), []).append((g, x, fi))
    keys, obs_of = {}, {}
    init = {}
    for lm, ob in by_lm.items():
        seen, uniq = set(), []
        for g, x, fi in ob:
            if g not in seen:
                seen.add(g)
                uniq.append((g, x, fi))
        if len(uniq) < 2 or len({m.component[g] for g, _, _ in uniq}) != 1:
            continue
        p0 = _initial_point(m, uniq[0][0], lm[0], lm[1])
        if p0 is None:
            p0 = next((q for g, _, _ in uniq[1:] if (q := _initial_point(m, g, lm[0], lm[1])) is not None), None)
        if p0 is None:
            continue
        keys[lm] = len(keys)
        obs_of[lm] = uniq
        init[lm] = p0
    figures = {"landmarks": len(keys), "observations": sum(len(o) for o in obs_of.values()), "rounds": []}
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(1.345),
        gtsam.noiseModel.Isotropic.Sigma(2, c["sigma_px"] / _mean_f(m)))
    f_of = {vi: PinholeCamera.from_info(v.cam0).f for vi, v in enumerate(m.vehicles)}
    dropped: set[tuple[tuple[int, int], int]] = set()
    positions = dict(init)
    for _round in range(int(c["rounds"])):
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for g in range(m.n):
            values.insert(X(g), _pose3(m.T_map_cam[g]))
        for ga, gb, rel in odometry_edges(m):
            ts = c["odo_trans_sigma_m"] + c["odo_trans_rel"] * float(np.linalg.norm(rel[:3, 3]))
            model = gtsam.noiseModel.Diagonal.Sigmas(np.array([c["odo_rot_sigma_rad"]] * 3 + [ts] * 3))
            graph.add(gtsam.BetweenFactorPose3(X(ga), X(gb), _pose3(rel), model))
        add_gauge(graph, m)
        n_obs = 0
        for lm, ob in obs_of.items():
            live = [(g, x) for g, x, _ in ob if (lm, g) not in dropped]
            if len(live) < 2:
                continue
            values.insert(L(keys[lm]), gtsam.Point3(*positions[lm]))
            for g, x in live:
                graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(float(x[0]), float(x[1])), noise,
                                                              X(g), L(keys[lm]), _K))
                n_obs += 1
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(c["max_iterations"]))
        params.setRelativeErrorTol(1e-4)
        before = graph.error(values)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        after = graph.error(result)
        for g in range(m.n):
            m.T_map_cam[g] = _matrix(result.atPose3(X(g)))
        n_out = 0
        for lm, ob in obs_of.items():
            if not result.exists(L(keys[lm])):
                continue
            P = np.asarray(result.atPoint3(L(keys[lm])), float)
            positions[lm] = P
            for g, x, _ in ob:
                if (lm, g) in dropped:
                    continue
                T = m.T_map_cam[g]
                Pc = T[:3, :3].T @ (P - T[:3, 3])
                err = np.inf if Pc[2] <= 0 else float(np.hypot(*(Pc[:2] / Pc[2] - x))) * f_of[m.vehicle_of(g)]
                if err > c["outlier_px"]:
                    dropped.add((lm, g))
                    n_out += 1
        figures["rounds"].append({"observations": n_obs, "error_before": float(before), "error_after": float(after),
                                  "outliers": n_out})
    m.landmarks = {}
    m.landmark_obs = {}
    for lm, ob in obs_of.items():
        live = [(g, fi) for g, _, fi in ob if (lm, g) not in dropped]
        if len(live) >= 2:
            m.landmarks[lm] = positions[lm]
            m.landmark_obs[lm] = live
    figures["landmarks_kept"] = len(m.landmarks)
    figures["levelled_deg"] = level(m)
    return figures


def _mean_f(m: SparseMap) -> float:
    return float(np.mean([PinholeCamera.from_info(v.cam0).f for v in m.vehicles]))
