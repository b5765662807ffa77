"""The sparse map's skeleton: every vehicle's keyframes as nodes in one map frame, their VO
odometry and the verified loop closures as edges, optimised as a pose graph (GTSAM,
Levenberg-Marquardt) for pre-alignment before the bundle adjustment (paper: "a pose-graph
optimizer for prealignment of the data and then ... a bundle adjustment").

Frames. A vehicle's VO world is its first keyframe's camera frame in VO units. The map frame
is NED and gravity-aligned: each vehicle's VO world is first rotated so that the IMU's
specific force, averaged over its keyframes, points up (-z), and scaled to metres by the
stereo scale (groundstation.mapping.scale). The map's origin and heading are those of the
reference vehicle (the first of its component, by name: mav1) at its first keyframe: the
origin is that keyframe's cam0 optical centre, north is its body forward axis projected on
the horizontal plane. Every other vehicle of the component is placed by the strongest loop
closure that joins it to a vehicle already placed; a vehicle no closure joins is a
component of its own, mapped in its own frame of the same kind and reported.

Nodes are T_map_cam0 (Pose3) per keyframe; edges:
- odometry between consecutive keyframes of a vehicle: the VO's relative pose, translation in
  metres by the vehicle's scale at that time;
- loop closures (within and between vehicles), Huber-robust;
and after the optimisation each component is levelled as a whole by gravity (`level`): not a
factor per keyframe, since one keyframe's specific force leans with the vehicle (it is the
thrust's direction), and only its integral over the flight is gravity's.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from groundstation.keyframes import VehicleData

log = logging.getLogger(__name__)

DEFAULT_CONF = {
    "odo_rot_sigma_rad": math.radians(0.3),
    "odo_trans_sigma_m": 0.01,          # plus odo_trans_rel x the step
    "odo_trans_rel": 0.03,
    "loop_rot_sigma_rad": math.radians(1.0),
    "loop_trans_sigma_m": 0.05,
    "max_iterations": 100,
}


@dataclass
class Closure:
    """A verified match: keyframe `query` seen from the map of keyframe `ref` (T_ref_query: the
    query's cam0 in the ref's cam0 frame, metres). `matches`: (query feature index, ref map point id)
    of the inliers, so the bundle adjustment can add the query's observations of ref's points."""
    ref: int                       # global keyframe index (SparseMap.index)
    query: int
    T_ref_query: np.ndarray
    inliers: int
    matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))

    @property
    def pair(self) -> tuple[int, int]:
        return (min(self.ref, self.query), max(self.ref, self.query))


@dataclass
class SparseMap:
    vehicles: list[VehicleData]
    offsets: list[int]                      # first global index of each vehicle's keyframes
    T_map_cam: np.ndarray                   # (N, 4, 4) keyframe cam0 poses in the map frame (metres)
    scale_m: np.ndarray                     # (N,) metres per VO unit at each keyframe
    R_align: list[np.ndarray]               # per vehicle: gravity-aligned frame <- VO world (rotation)
    component: np.ndarray                   # (N,) component id of each keyframe's vehicle
    closures: list[Closure] = field(default_factory=list)
    landmarks: dict | None = None           # filled by the bundle adjustment: key -> (3,) map position
    landmark_obs: dict | None = None        # ... key -> [(keyframe g, feature index)]
    T_init: np.ndarray | None = None        # (N, 4, 4) the poses before any optimisation (VO, aligned, placed)

    @property
    def n(self) -> int:
        return len(self.T_map_cam)

    def vehicle_of(self, g: int) -> int:
        return int(np.searchsorted(self.offsets, g, side="right") - 1)

    def keyframe(self, g: int):
        v = self.vehicle_of(g)
        return self.vehicles[v].keyframes[g - self.offsets[v]]

    def indices(self, v: int) -> range:
        return range(self.offsets[v], self.offsets[v] + len(self.vehicles[v].keyframes))

    def T_map_body(self, g: int) -> np.ndarray:
        v = self.vehicle_of(g)
        return self.T_map_cam[g] @ np.linalg.inv(self.vehicles[v].T_body_cam0)


# ---------------------------------------------------------------------------------------
# gravity and the initial frame
# ---------------------------------------------------------------------------------------

def time_weights(t_ns: np.ndarray) -> np.ndarray:
    """Each keyframe's share of the flight's time: the span since the previous keyframe (the first
    gets its successor's), at most 2 s."""
    t = np.asarray(t_ns, np.int64)
    if len(t) < 2:
        return np.ones(len(t))
    dt = np.diff(t) * 1e-9
    return np.clip(np.concatenate([[dt[0]], dt]), 0.0, 2.0)


def up_from_force(R_frame_cam: np.ndarray, v: VehicleData, upto: int | None = None) -> np.ndarray | None:
    """Unit 'up' in a frame, given the keyframes' camera attitudes in it (N, 3, 3): the time integral
    of the IMU's specific force rotated into the frame, over the keyframes (before `upto`). A
    multirotor's accelerometer reads its thrust, along its own z axis, so one keyframe's reading
    leans with the vehicle; over a flight the vehicle's accelerations integrate to the change of its
    velocity, small against gravity's 9.8 m/s^2 x the time, and what is left is gravity."""
    kfs = v.keyframes[:upto]
    R_cb = v.T_body_cam0[:3, :3].T
    w = time_weights(np.array([k.t_ns for k in kfs]))
    acc = [wk * (R @ (R_cb @ k.accel_body_mps2)) for wk, R, k in zip(w, R_frame_cam, kfs)
           if k.accel_body_mps2 is not None]
    if not acc:
        return None
    u = np.sum(acc, axis=0)
    return u / np.linalg.norm(u)


def up_in_vo(v: VehicleData) -> np.ndarray:
    """Unit vector 'up' in the vehicle's VO world (up_from_force over all its keyframes)."""
    u = up_from_force(np.array([k.T_world_cam[:3, :3] for k in v.keyframes]), v)
    if u is None:
        raise ValueError(f"{v.name}: keyframes carry no specific force: gravity unknown")
    return u


def gravity_rotation(up_vo: np.ndarray, forward_vo: np.ndarray) -> np.ndarray:
    """R_map_vo: the rotation that takes `up_vo` to -z (NED up) and the horizontal part of
    `forward_vo` to +x (north)."""
    d = -np.asarray(up_vo, float)                       # down
    f = np.asarray(forward_vo, float) - np.dot(forward_vo, d) * d
    f /= np.linalg.norm(f)
    e = np.cross(d, f)
    return np.vstack([f, e, d])                          # rows: map axes in VO coordinates


def _rel(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    return np.linalg.inv(T_a) @ T_b


def initial_map(vehicles: list[VehicleData], scales: list, closures: list[Closure],
                offsets: list[int]) -> SparseMap:
    """Nodes from each vehicle's VO (gravity-aligned, in metres by `scales[v](t_ns)`), vehicles
    placed in one frame per component by their strongest closures (see the module doc)."""
    n = offsets[-1] + len(vehicles[-1].keyframes) if vehicles else 0
    T = np.zeros((n, 4, 4))
    scale = np.zeros(n)
    R_align = []
    for vi, v in enumerate(vehicles):
        kfs = v.keyframes
        R_body = v.T_body_cam0[:3, :3]
        forward_vo = kfs[0].T_world_cam[:3, :3] @ R_body.T @ np.array([1.0, 0.0, 0.0])
        R = gravity_rotation(up_in_vo(v), forward_vo)
        R_align.append(R)
        p = np.zeros(3)
        for k, kf in enumerate(kfs):
            s = float(scales[vi](kf.t_ns))
            scale[offsets[vi] + k] = s
            if k:
                step = kf.T_world_cam[:3, 3] - kfs[k - 1].T_world_cam[:3, 3]
                s_mid = 0.5 * (s + scale[offsets[vi] + k - 1])
                p = p + s_mid * (R @ step)
            Tk = np.eye(4)
            Tk[:3, :3] = R @ kf.T_world_cam[:3, :3]
            Tk[:3, 3] = p
            T[offsets[vi] + k] = Tk
    # vehicles into one frame per component: breadth-first over the strongest closures
    def vehicle_of(g):
        return int(np.searchsorted(offsets, g, side="right") - 1)
    comp = -np.ones(len(vehicles), int)
    between = sorted((c for c in closures if vehicle_of(c.ref) != vehicle_of(c.query)), key=lambda c: -c.inliers)
    for root in range(len(vehicles)):
        if comp[root] >= 0:
            continue
        comp[root] = root
        grew = True
        while grew:
            grew = False
            for c in between:
                a, b = vehicle_of(c.ref), vehicle_of(c.query)
                if comp[a] == root and comp[b] < 0:
                    placed, new, g_placed, g_new, T_pn = a, b, c.ref, c.query, c.T_ref_query
                elif comp[b] == root and comp[a] < 0:
                    placed, new, g_placed, g_new, T_pn = b, a, c.query, c.ref, np.linalg.inv(c.T_ref_query)
                else:
                    continue
                target = T[g_placed] @ T_pn                   # where the new vehicle's keyframe belongs
                M = target @ np.linalg.inv(T[g_new])          # move the whole new vehicle by M
                sl = slice(offsets[new], offsets[new] + len(vehicles[new].keyframes))
                T[sl] = M @ T[sl]
                comp[new] = root
                grew = True
                log.debug("placed %s by %s (%d inliers)", vehicles[new].name, vehicles[placed].name, c.inliers)
    component = np.concatenate([np.full(len(v.keyframes), comp[i]) for i, v in enumerate(vehicles)]) if n else \
        np.zeros(0, int)
    return SparseMap(vehicles, list(offsets), T, scale, R_align, component, list(closures), T_init=T.copy())


# ---------------------------------------------------------------------------------------
# the pose graph
# ---------------------------------------------------------------------------------------

def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), gtsam.Point3(*T[:3, 3]))


def _matrix(p: gtsam.Pose3) -> np.ndarray:
    return p.matrix()


def odometry_edges(m: SparseMap):
    """(g_a, g_b, T_a_b metric) between consecutive keyframes of each vehicle."""
    for vi, v in enumerate(m.vehicles):
        kfs = v.keyframes
        for k in range(1, len(kfs)):
            ga, gb = m.offsets[vi] + k - 1, m.offsets[vi] + k
            rel = _rel(kfs[k - 1].T_world_cam, kfs[k].T_world_cam)
            rel[:3, 3] *= 0.5 * (m.scale_m[ga] + m.scale_m[gb])
            yield ga, gb, rel


def level(m: SparseMap) -> dict:
    """Turn each component of the map about its first keyframe so that gravity (up_from_force over all
    its vehicles' keyframes, in their map attitudes) points up (-z): an optimisation holds the first
    keyframe's pose as the gauge, and the rest of the map may lean on it by that one keyframe's
    attitude error. Landmarks are turned with it. Returns the tilt removed per component (deg)."""
    out = {}
    for comp in sorted({int(c) for c in m.component}):
        ups = []
        for vi, v in enumerate(m.vehicles):
            if int(m.component[m.offsets[vi]]) == comp:
                u = up_from_force(m.T_map_cam[list(m.indices(vi))][:, :3, :3], v)
                if u is not None:
                    ups.append(u * float(np.sum(time_weights(np.array([k.t_ns for k in v.keyframes])))))
        if not ups:
            continue
        up = np.sum(ups, axis=0)
        up /= np.linalg.norm(up)
        target = np.array([0.0, 0.0, -1.0])
        axis = np.cross(up, target)
        ang = math.atan2(np.linalg.norm(axis), float(np.dot(up, target)))
        out[comp] = math.degrees(ang)
        if ang < 1e-9:
            continue
        import cv2
        R = cv2.Rodrigues(axis / np.linalg.norm(axis) * ang)[0]
        g0 = int(np.flatnonzero(m.component == comp)[0])
        o = m.T_map_cam[g0][:3, 3].copy()
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, o - R @ o
        sel = m.component == comp
        m.T_map_cam[sel] = M @ m.T_map_cam[sel]
        if m.landmarks:
            for key, P in m.landmarks.items():
                if int(m.component[m.landmark_obs[key][0][0]]) == comp:
                    m.landmarks[key] = R @ (P - o) + o
    return out


def add_gauge(graph, m: SparseMap) -> None:
    """Each component's first keyframe held where it is (the map's origin and heading)."""
    tight = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    done = set()
    for vi in range(len(m.vehicles)):
        g = m.offsets[vi]
        c = int(m.component[g])
        if c not in done:
            graph.add(gtsam.PriorFactorPose3(X(g), _pose3(m.T_map_cam[g]), tight))
            done.add(c)


def optimise_pose_graph(m: SparseMap, conf: dict | None = None) -> dict:
    """Optimise m.T_map_cam in place; returns figures (edges, error before / after)."""
    c = {**DEFAULT_CONF, **(conf or {})}
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for g in range(m.n):
        values.insert(X(g), _pose3(m.T_map_cam[g]))
    n_odo = 0
    for ga, gb, rel in odometry_edges(m):
        step = float(np.linalg.norm(rel[:3, 3]))
        ts = c["odo_trans_sigma_m"] + c["odo_trans_rel"] * step
        model = gtsam.noiseModel.Diagonal.Sigmas(np.array([c["odo_rot_sigma_rad"]] * 3 + [ts] * 3))
        graph.add(gtsam.BetweenFactorPose3(X(ga), X(gb), _pose3(rel), model))
        n_odo += 1
    loop_base = gtsam.noiseModel.Diagonal.Sigmas(np.array([c["loop_rot_sigma_rad"]] * 3
                                                          + [c["loop_trans_sigma_m"]] * 3))
    # Huber, not Cauchy: a verified closure far from a drifted estimate must still pull it (Cauchy would
    # write it off as an outlier at the first iteration)
    loop_model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(3.0), loop_base)
    n_loop = 0
    for cl in m.closures:
        if m.component[cl.ref] != m.component[cl.query]:
            continue
        graph.add(gtsam.BetweenFactorPose3(X(cl.ref), X(cl.query), _pose3(cl.T_ref_query), loop_model))
        n_loop += 1
    add_gauge(graph, m)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(c["max_iterations"]))
    before = graph.error(values)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    after = graph.error(result)
    for g in range(m.n):
        m.T_map_cam[g] = _matrix(result.atPose3(X(g)))
    tilt = level(m)
    return {"odometry_edges": n_odo, "loop_edges": n_loop,
            "error_before": float(before), "error_after": float(after), "levelled_deg": tilt}
