"""Loop closures within one vehicle's keyframes and between vehicles: place recognition on the
keyframes (groundstation.place: vocabulary tree, SQLite inverted file), then geometric
verification (P3P RANSAC on the 2D-3D matches, refinement, an inlier threshold).

Keyframes are taken one at a time, in the order they arrive (offline: interleaved by time, as
the vehicles would have streamed them): each queries the index of those before it, its
verified matches become closures, then it joins the index. The same vehicle's keyframes
within `recent_s` are left out (they are its odometry, not a loop).

Checks before a candidate is a closure:
- within a vehicle, the VO's own rotation between the two keyframes is a prior for the
  matches (the paper's lesson: the IMU-aided relative rotation predicts the matches and
  removes most outliers), and the pose must agree with it;
- between vehicles, only gravity is shared: the verified relative rotation must take the
  query camera's down onto the reference camera's within `gravity_tol_deg`, each camera's down
  being its VO attitude applied to its vehicle's gravity so far (the time integral of the
  specific force over its keyframes up to now, in its VO world: one keyframe's reading leans
  with the vehicle, it is the thrust's direction);
- the relative translation must be shorter than `max_distance_ratio` x the scene depth
  (a camera that sees the same ground is above it).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from companion.vo.features import PinholeCamera
from groundstation.keyframes import VehicleData
from groundstation.mapping.posegraph import Closure
from groundstation.place.index import PlaceIndex, TimeWindow
from groundstation.place.verify import VerifyConfig, verify_pnp

log = logging.getLogger(__name__)

DEFAULT_CONF = {
    "top_n": 6,
    "recent_s": 8.0,
    "min_score": 0.01,
    "gravity_tol_deg": 5.0,
    "max_distance_ratio": 1.5,
    "verify": VerifyConfig(min_inliers=30, min_inlier_ratio=0.3, reproj_px=2.0),
}


@dataclass
class RawClosure:
    """A closure by (vehicle index, keyframe index in that vehicle); translation in the reference
    vehicle's VO units."""
    ref: tuple[int, int]
    query: tuple[int, int]
    T_ref_query: np.ndarray
    inliers: int
    matches: np.ndarray              # (K, 2): query feature index, reference map point id
    score: float


@dataclass
class ClosureStats:
    queries: int = 0
    candidates: int = 0
    verified: int = 0
    refused: dict = field(default_factory=dict)

    def refuse(self, why: str) -> None:
        key = why.split(" ")[-1] if why[:1].isdigit() else why
        self.refused[key] = self.refused.get(key, 0) + 1


class ClosureDetector:
    def __init__(self, index: PlaceIndex, conf: dict | None = None):
        self.index = index
        self.conf = {**DEFAULT_CONF, **(conf or {})}
        self.vehicles: list[VehicleData] = []
        self.cameras: list[PinholeCamera] = []
        self._where: dict[int, tuple[int, int]] = {}      # image id -> (vehicle, keyframe index)
        self._force: list[np.ndarray] = []                # per vehicle: time integral of the specific force, VO world
        self._last_t: list[int | None] = []
        self.closures: list[RawClosure] = []
        self.stats = ClosureStats()

    def add_vehicle(self, v: VehicleData) -> int:
        self.vehicles.append(v)
        self.cameras.append(PinholeCamera.from_info(v.cam0))
        self._force.append(np.zeros(3))
        self._last_t.append(None)
        return len(self.vehicles) - 1

    def _integrate_force(self, vi: int, kf) -> None:
        if kf.accel_body_mps2 is None:
            return
        last = self._last_t[vi]
        dt = 0.0 if last is None else min(2.0, (kf.t_ns - last) * 1e-9)
        self._last_t[vi] = kf.t_ns
        R_cb = self.vehicles[vi].T_body_cam0[:3, :3].T
        self._force[vi] += max(dt, 1e-3) * (kf.T_world_cam[:3, :3] @ (R_cb @ kf.accel_body_mps2))

    def down_in_cam(self, vi: int, kf) -> np.ndarray | None:
        f = self._force[vi]
        n = float(np.linalg.norm(f))
        return None if n == 0 else -(kf.T_world_cam[:3, :3].T @ f) / n

    def add(self, vi: int, k: int) -> list[RawClosure]:
        """Keyframe k of vehicle vi: its closures with the keyframes indexed before it; then index it."""
        c = self.conf
        v = self.vehicles[vi]
        kf = v.keyframes[k]
        self._integrate_force(vi, kf)
        bow = self.index.vocabulary.bow(kf.desc)
        found = []
        if len(self.index):
            self.stats.queries += 1
            cands = self.index.query(bow, c["top_n"], exclude=[TimeWindow.around(v.name, kf.t_ns, c["recent_s"])],
                                     min_score=c["min_score"])
            for cand in cands:
                where = self._where.get(cand.image_id)
                if where is None:
                    continue
                self.stats.candidates += 1
                cl = self._verify(vi, k, where, cand.score)
                if cl is not None:
                    found.append(cl)
        self._where[self.index.add(kf, bow)] = (vi, k)
        self.closures.extend(found)
        return found

    def _verify(self, vi: int, k: int, where: tuple[int, int], score: float) -> RawClosure | None:
        c = self.conf
        q = self.vehicles[vi].keyframes[k]
        rv, rk = where
        r = self.vehicles[rv].keyframes[rk]
        prior = q.T_world_cam[:3, :3].T if rv == vi else None        # R_cam_world of the query, same VO world
        res = verify_pnp(q.px, q.desc, r.desc, r.point_positions(), self.cameras[vi], c["verify"], prior)
        if not res.accepted:
            self.stats.refuse(res.reason)
            return None
        T_ref_query = np.linalg.inv(r.T_world_cam) @ np.linalg.inv(res.T_cam_world)
        d_r, d_q = self.down_in_cam(rv, r), self.down_in_cam(vi, q)
        if d_r is not None and d_q is not None:
            ang = math.degrees(math.acos(np.clip(np.dot(d_r, T_ref_query[:3, :3] @ d_q), -1.0, 1.0)))
            if ang > c["gravity_tol_deg"]:
                self.stats.refuse("gravity disagrees")
                return None
        depth = np.median((r.points_X - r.T_world_cam[:3, 3]) @ r.T_world_cam[:3, :3], axis=0)[2] \
            if len(r.points_X) else np.inf
        if np.linalg.norm(T_ref_query[:3, 3]) > c["max_distance_ratio"] * depth:
            self.stats.refuse("too far apart")
            return None
        matches = np.column_stack([res.inliers[:, 0], r.point_ids[res.inliers[:, 1]]]).astype(np.int64)
        self.stats.verified += 1
        return RawClosure((rv, rk), (vi, k), T_ref_query, res.n_inliers, matches, score)


def arrival_order(vehicles: list[VehicleData]) -> list[tuple[int, int]]:
    """(vehicle, keyframe) of every keyframe in the order a live stream would deliver them: by
    time, vehicles in order on ties."""
    items = [(kf.t_ns, vi, k) for vi, v in enumerate(vehicles) for k, kf in enumerate(v.keyframes)]
    return [(vi, k) for _, vi, k in sorted(items)]


def to_closures(raw: list[RawClosure], offsets: list[int], scale_at) -> list[Closure]:
    """Closures by global keyframe index, translation in metres (`scale_at(vehicle, k)`)."""
    out = []
    for r in raw:
        T = r.T_ref_query.copy()
        T[:3, 3] *= scale_at(*r.ref)
        out.append(Closure(offsets[r.ref[0]] + r.ref[1], offsets[r.query[0]] + r.query[1], T, r.inliers, r.matches))
    return out
