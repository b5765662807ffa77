"""Quaternion and rotation helpers: Hamilton w,x,y,z; q maps body FRD to world NED.

The one module for rotations (the filter's qmul/qexp/qlog, the VO's left Jacobian): checked
against GTSAM's Rot3 in tests/test_math.py. Plain-float versions (`*_f`) exist for the 1 kHz loops, where NumPy's per-call
overhead on 3- and 4-vectors costs more than the arithmetic.
"""
from __future__ import annotations

import math

import numpy as np


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


qmul, qconj = quat_multiply, quat_conjugate        # the filter's short names


def norm_f(v) -> float:
    """np.linalg.norm of a short vector on plain floats: NumPy takes it as sqrt(v.dot(v)), and
    BLAS's dot of a few elements sums the squares one after the other without fused multiply-adds
    (tests/test_math.py holds the two equal where OpenBLAS runs Haswell's kernels)."""
    s = 0.0
    for x in v:
        s += x * x
    return math.sqrt(s)


def skew(v) -> np.ndarray:
    """[v]x: skew(a) @ b = a x b."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def qexp(v) -> np.ndarray:
    """Exp of a rotation vector (rad) as a unit quaternion (GTSAM's Rot3.Expmap)."""
    x, y, z = v
    a = math.sqrt(x * x + y * y + z * z)
    if a < 1e-8:
        q = np.array([1.0, 0.5 * x, 0.5 * y, 0.5 * z])
        return q / math.sqrt(q @ q)
    s = math.sin(0.5 * a) / a
    return np.array([math.cos(0.5 * a), x * s, y * s, z * s])


def qlog(q) -> np.ndarray:
    """Rotation vector of a unit quaternion, the shorter way round (GTSAM's Rot3.Logmap)."""
    w, x, y, z = q
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return np.array([2.0 * x, 2.0 * y, 2.0 * z])
    k = 2.0 * math.atan2(n, w) / n
    return np.array([k * x, k * y, k * z])


def so3_left_jacobian(r) -> np.ndarray:
    """J_l of SO(3): Exp(r + dr) = Exp(J_l(r) dr) Exp(r) to first order (GTSAM's
    Rot3.ExpmapDerivative(-r), its right Jacobian at -r)."""
    r = np.asarray(r, dtype=float)
    a = float(np.linalg.norm(r))
    K = skew(r)
    if a < 1e-6:
        return np.eye(3) + 0.5 * K
    return np.eye(3) + (1 - math.cos(a)) / a ** 2 * K + (a - math.sin(a)) / a ** 3 * K @ K


def quat_to_dcm(q: np.ndarray) -> np.ndarray:
    """R_world_body: v_world = R @ v_body."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def dcm_to_quat(R) -> np.ndarray:
    """The unit quaternion (w >= 0) of a rotation matrix: a 3 x 3 array or three rows of floats."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    tr = r00 + r11 + r22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s]
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = [(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s]
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = [(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = [(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s]
    n = norm_f(q)
    sign = 1.0 if q[0] >= 0 else -1.0
    return np.array([q[0] / n * sign, q[1] / n * sign, q[2] / n * sign, q[3] / n * sign])


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX (yaw-pitch-roll) Euler angles in rad, as MAVLink's ATTITUDE."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def quat_to_euler(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def rotate_f(q, v) -> tuple[float, float, float]:
    """v_world = q * v_body * q^-1 on plain floats."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 * cross(q.xyz, v)
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty),
            vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def rotate_inv_f(q, v) -> tuple[float, float, float]:
    """v_body = q^-1 * v_world * q on plain floats."""
    return rotate_f((q[0], -q[1], -q[2], -q[3]), v)


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def rot_z(yaw: float) -> np.ndarray:
    """The 3x3 rotation by `yaw` (rad) about z (NED: a heading change, positive east of north)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(R: np.ndarray) -> float:
    """The heading (rad, about z) of a rotation matrix: the angle its x axis makes in the xy plane."""
    return math.atan2(R[1, 0], R[0, 0])
