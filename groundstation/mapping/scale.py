"""Metric scale of a vehicle's monocular VO from its stereo pair's fixed baseline (paper: "Having
a fixed baseline eliminates scale drift").

For a stereo frame at time t (on cam0's time grid), the VO gives the cam0 pose at t in VO
units and the map points of the keyframe nearest in time. The stereo pair gives metric 3-D
points (groundstation.mapping.stereo), which the calibration puts in cam0's frame. A VO point
and the stereo point nearest its ray in cam0 measure the same surface: the ratio of their
depths is one sample of metres per VO unit. The median over a frame's points is that frame's
scale; a running median over `window_s` of frames gives the vehicle's scale as a function of
time (the VO's scale drifts slowly), held constant before the first and after the last frame.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from groundstation.keyframes import VehicleData

log = logging.getLogger(__name__)

DEFAULT_CONF = {
    "every": 1,                 # use every n-th stereo frame
    "window_s": 20.0,           # running median over this span
    "ray_px": 1.5,              # a stereo point within this many pixels of a VO point's ray
    "min_samples": 15,          # per frame
    "max_frame_dt_ns": 20_000_000,
}


class ScaleError(ValueError):
    pass


@dataclass
class ScaleTrack:
    """Metres per VO unit against time: samples (t_ns, scale), and the smoothed function."""
    t_ns: np.ndarray
    frame_scale: np.ndarray
    smooth: np.ndarray

    def __call__(self, t_ns: int) -> float:
        return float(np.interp(t_ns, self.t_ns, self.smooth))

    @property
    def median(self) -> float:
        return float(np.median(self.frame_scale))

    @classmethod
    def constant(cls, s: float) -> ScaleTrack:
        return cls(np.array([0]), np.array([s]), np.array([s]))


def frame_scale(X_c0_vo: np.ndarray, P_c0_m: np.ndarray, f_px: float, ray_px: float) -> np.ndarray:
    """Depth ratios (metres per VO unit) of VO points X_c0_vo (cam0 frame, VO units) to the stereo
    points P_c0_m (cam0 frame, metres) nearest their rays, within ray_px pixels."""
    from scipy.spatial import cKDTree
    X = X_c0_vo[X_c0_vo[:, 2] > 0]
    P = P_c0_m[P_c0_m[:, 2] > 0]
    if not len(X) or not len(P):
        return np.zeros(0)
    a = X[:, :2] / X[:, 2:3] * f_px
    b = P[:, :2] / P[:, 2:3] * f_px
    d, idx = cKDTree(b).query(a, k=1, distance_upper_bound=ray_px)
    ok = np.isfinite(d)
    return P[idx[ok], 2] / X[ok, 2]


def vehicle_scale(v: VehicleData, clouds, conf: dict | None = None) -> ScaleTrack:
    """The vehicle's ScaleTrack from its stereo frames' points: `clouds` yields (t_ns, points (N, 3)
    metres in the left camera's frame), as groundstation.mapping.stereo makes them."""
    c = {**DEFAULT_CONF, **(conf or {})}
    if v.stereo is None:
        raise ScaleError(f"{v.name}: no stereo pair (cam1, cam2): the metric scale is unknown")
    left = v.stereo[0]
    T_c0_left = np.linalg.inv(v.T_body_cam0) @ np.asarray(left.T_BS, float)
    kf_t = np.array([kf.t_ns for kf in v.keyframes])
    ft, fT = v.frame_t_ns, v.frame_T_world_cam
    f_px = float(np.mean(v.cam0.intrinsics[:2]))
    ts, ss = [], []
    for n, (t, P_left) in enumerate(clouds):
        if n % int(c["every"]) or not len(P_left):
            continue
        j = int(np.clip(np.searchsorted(ft, t), 0, len(ft) - 1))
        if abs(int(ft[j]) - t) > c["max_frame_dt_ns"] or not np.all(np.isfinite(fT[j])):
            continue
        kf = v.keyframes[int(np.argmin(np.abs(kf_t - t)))]
        if not len(kf.points_X):
            continue
        T_wc = fT[j]
        X_c0 = (kf.points_X - T_wc[:3, 3]) @ T_wc[:3, :3]
        # the lever arm between cam0 and the left camera is metric, the VO points are not: the
        # stereo points are moved to cam0 exactly; the small parallax it leaves is in the median
        P_c0 = np.asarray(P_left, float) @ T_c0_left[:3, :3].T + T_c0_left[:3, 3]
        r = frame_scale(X_c0, P_c0, f_px, c["ray_px"])
        if len(r) >= c["min_samples"]:
            ts.append(t)
            ss.append(float(np.median(r)))
    if not ts:
        raise ScaleError(f"{v.name}: no stereo frame gave a scale (the stereo pair and the VO see nothing in common)")
    t_arr, s_arr = np.array(ts, np.int64), np.array(ss)
    half = int(c["window_s"] * 0.5e9)
    smooth = np.array([np.median(s_arr[(t_arr >= t - half) & (t_arr <= t + half)]) for t in t_arr])
    return ScaleTrack(t_arr, s_arr, smooth)
