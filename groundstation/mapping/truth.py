"""The world's truth for a recorded team, for evaluation only (tools/bench/mapping.py,
tools/bench/localisation.py, tests): every keyframe's true body pose from its folder's ground truth
(the world frame common to all vehicles), and one similarity that aligns the map to the world
(Umeyama, evo's)."""
from __future__ import annotations

import numpy as np

from common.rotations import quat_to_dcm


def true_body_poses(v, t_ns: np.ndarray) -> np.ndarray:
    """(N, 4, 4) T_world_body at the times t_ns from the vehicle's ground truth (linear in position,
    nearest sample's attitude; ground truth is at 200 Hz, keyframes on cam0's 30 Hz grid)."""
    gt = v.reader().groundtruth_arrays()
    tg, p, q = gt["t_ns"], gt["p"], gt["q_wxyz"]
    out = np.zeros((len(t_ns), 4, 4))
    for i, t in enumerate(np.asarray(t_ns, np.int64)):
        j = int(np.clip(np.searchsorted(tg, t), 1, len(tg) - 1))
        a = (t - tg[j - 1]) / max(1, tg[j] - tg[j - 1])
        out[i] = np.eye(4)
        out[i, :3, 3] = (1 - a) * p[j - 1] + a * p[j]
        out[i, :3, :3] = quat_to_dcm(q[j if a >= 0.5 else j - 1])
    return out


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising |dst - (s R src + t)|^2 (evo's Umeyama alignment)."""
    from evo.core.geometry import umeyama_alignment
    R, t, s = umeyama_alignment(np.asarray(src, float).T, np.asarray(dst, float).T, with_scale)
    return R, t, float(s)


def relative_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of T_a^-1 T_b."""
    D = np.linalg.inv(T_a) @ T_b
    ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(D[:3, 3])), float(ang)


def map_to_world(map_dir, data) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) taking map coordinates to the world's, fitted to the positions of every map keyframe
    (MAP/keyframes/<vehicle>.tum) against its vehicle's ground truth in the recording `data`."""
    from pathlib import Path

    from groundstation.keyframes import find_vehicles, load_vehicle
    from tools.recorder import read_tum
    P, Q = [], []
    for folder in find_vehicles(data):
        tum_path = Path(map_dir) / "keyframes" / f"{folder.name}.tum"
        if not tum_path.is_file():
            continue
        tum = read_tum(tum_path)
        truth = true_body_poses(load_vehicle(folder), np.round(tum[:, 0] * 1e9).astype(np.int64))
        P.append(tum[:, 1:4])
        Q.append(truth[:, :3, 3])
    return umeyama(np.concatenate(P), np.concatenate(Q))


def to_world(align, T: np.ndarray) -> np.ndarray:
    """A map-frame pose T (4x4) in the world by `align` = (R, t, s) of map_to_world."""
    R, t, s = align
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R @ T[:3, :3], s * R @ T[:3, 3] + t
    return out
