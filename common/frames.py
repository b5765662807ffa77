"""Changes of a gravity-aligned local frame: a rotation about the vertical and a translation.

A vehicle's estimate starts in its own local NED and moves into the ground station's map frame
once it is localised there (companion.ground_nav); the FCU and the offboard controller follow
(reset_counter). `FrameChange` is one such change (p_new = R_z(yaw) p_old + t), `FrameHistory`
the changes of one run in time order, to write records kept in different frames in one of them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.rotations import quat_multiply, rot_z, wrap_pi


@dataclass(frozen=True)
class FrameChange:
    yaw_rad: float = 0.0
    t_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @staticmethod
    def between(p_old, yaw_old: float, p_new, yaw_new: float) -> "FrameChange":
        """The change that takes a pose (p_old, yaw_old) to (p_new, yaw_new)."""
        dpsi = wrap_pi(yaw_new - yaw_old)
        c, s = math.cos(dpsi), math.sin(dpsi)
        x, y, z = (float(v) for v in p_old)
        return FrameChange(dpsi, (float(p_new[0]) - (c * x - s * y), float(p_new[1]) - (s * x + c * y),
                                  float(p_new[2]) - z))

    @staticmethod
    def of_matrix(T: np.ndarray) -> "FrameChange":
        T = np.asarray(T, dtype=float)
        return FrameChange(math.atan2(T[1, 0], T[0, 0]), tuple(float(v) for v in T[:3, 3]))

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rot_z(self.yaw_rad), self.t_m
        return T

    def inverse(self) -> "FrameChange":
        """The change back (computed once: the FCU asks for it at every telemetry message)."""
        inv = self.__dict__.get("_inverse")
        if inv is None:
            inv = FrameChange.of_matrix(np.linalg.inv(self.matrix()))
            object.__setattr__(self, "_inverse", inv)
        return inv

    def then(self, other: "FrameChange") -> "FrameChange":
        """This change followed by `other`."""
        return FrameChange.of_matrix(other.matrix() @ self.matrix())

    # plain floats: the FCU applies these on its 1 kHz side
    def point(self, p) -> tuple[float, float, float]:
        """A position; a NaN horizontal component leaves both horizontal ones unrotated (not controlled)."""
        x, y, z = (float(v) for v in p)
        if math.isfinite(x) and math.isfinite(y):
            c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            x, y = c * x - s * y + self.t_m[0], s * x + c * y + self.t_m[1]
        return x, y, z + self.t_m[2]

    def vector(self, v) -> tuple[float, float, float]:
        """A velocity or acceleration (no translation)."""
        x, y, z = (float(u) for u in v)
        if math.isfinite(x) and math.isfinite(y):
            c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            x, y = c * x - s * y, s * x + c * y
        return x, y, z

    def yaw(self, yaw_rad: float) -> float:
        return wrap_pi(yaw_rad + self.yaw_rad) if math.isfinite(yaw_rad) else yaw_rad

    def quat(self, q_wxyz) -> np.ndarray:
        """An attitude (body -> frame, wxyz) turned with the frame."""
        h = 0.5 * self.yaw_rad
        return quat_multiply(np.array([math.cos(h), 0.0, 0.0, math.sin(h)]), np.asarray(q_wxyz, dtype=float))


class FrameHistory:
    """Frame changes at times t_s (records from t_s on are in the new frame)."""

    def __init__(self):
        self.changes: list[tuple[float, FrameChange]] = []

    def add(self, t_s: float, change: FrameChange) -> None:
        self.changes.append((float(t_s), change))

    def __len__(self) -> int:
        return len(self.changes)

    def to_first(self, t_s: float) -> FrameChange:
        """The change from the frame in effect at t_s back to the first frame."""
        out = FrameChange()
        for t_c, c in self.changes:
            if t_c <= t_s:
                out = out.then(c)
        return out.inverse()

    def to_last(self, t_s: float) -> FrameChange:
        """The change from the frame in effect at t_s to the last frame."""
        out = FrameChange()
        for t_c, c in self.changes:
            if t_c > t_s:
                out = out.then(c)
        return out

    def _each(self, t_s, values, to: str, turn) -> np.ndarray:
        """values[i] taken by turn(change, values[i]) from the frame in effect at t_s[i] into the
        first frame (or the last)."""
        out = np.array(values, dtype=float, copy=True)
        if not self.changes:
            return out
        for i, t in enumerate(np.asarray(t_s, dtype=float)):
            c = self.to_first(t) if to == "first" else self.to_last(t)
            out[i] = turn(c, out[i])
        return out

    def points(self, t_s: np.ndarray, p: np.ndarray, to: str = "first") -> np.ndarray:
        """Positions (n, 3) stamped t_s (n,), each from its frame into the first (or the last)."""
        return self._each(t_s, p, to, FrameChange.point)

    def yaws(self, t_s: np.ndarray, yaw: np.ndarray, to: str = "first") -> np.ndarray:
        return self._each(t_s, yaw, to, FrameChange.yaw)

    def quats(self, t_s: np.ndarray, q_wxyz: np.ndarray, to: str = "first") -> np.ndarray:
        """Attitudes (body -> frame, wxyz), turned with their frame."""
        return self._each(t_s, q_wxyz, to, FrameChange.quat)
