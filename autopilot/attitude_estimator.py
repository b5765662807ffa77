"""LLP attitude fusion at 1 kHz: a Mahony complementary filter with gyro-bias estimation.

Roll and pitch are corrected towards the gravity direction seen by the
accelerometer (weighted down when the specific force is far from 1 g), heading
towards the magnetometer's horizontal field; an external attitude (motion
capture, vision) replaces both when it is fresh, and for external_hold_s after it
stops the gyro alone carries the attitude (while the position is dead-reckoned).
Plain floats: NumPy's per-call overhead on 3-vectors costs more than the arithmetic
at this rate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from common.rotations import euler_to_quat, rotate_f, rotate_inv_f

G = 9.80665


@dataclass(frozen=True)
class AttitudeGains:
    kp_accel: float = 1.0        # rad/s per rad of tilt error
    kp_mag: float = 0.5          # rad/s per rad of heading error
    kp_external: float = 2.0     # rad/s per rad of error to an external attitude
    ki_bias: float = 0.05        # 1/s, gyro-bias integrator
    bias_limit_rps: float = 0.05
    external_hold_s: float = 5.0  # after an external attitude stops: gyro alone this long (dead reckoning)


class AttitudeEstimator:
    def __init__(self, gains: AttitudeGains = AttitudeGains(), mag_ref_ned=(0.216, 0.014, 0.425)):
        self.g = gains
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.bias_rps = [0.0, 0.0, 0.0]
        self.omega_frd_rps = (0.0, 0.0, 0.0)        # bias-corrected rate
        self.initialised = False
        self._mag_ref_heading = math.atan2(mag_ref_ned[1], mag_ref_ned[0])
        self._mag_frd = None
        self._ext_q = None
        self._ext_age_s = math.inf

    def initialise(self, accel_frd, mag_frd) -> None:
        """Gravity-aligned start: roll/pitch from the specific force, yaw from the magnetometer."""
        ax, ay, az = accel_frd
        roll = math.atan2(-ay, -az)
        pitch = math.atan2(ax, math.hypot(ay, az))
        yaw = 0.0
        if mag_frd is not None:
            q_rp = tuple(euler_to_quat(roll, pitch, 0.0))
            m = rotate_f(q_rp, mag_frd)
            yaw = math.atan2(-m[1], m[0]) + self._mag_ref_heading
        self.q = tuple(float(v) for v in euler_to_quat(roll, pitch, yaw))
        self.initialised = True

    def set_magnetometer(self, mag_frd) -> None:
        self._mag_frd = mag_frd

    def set_external(self, q_wxyz) -> None:
        self._ext_q = q_wxyz
        self._ext_age_s = 0.0

    def update(self, gyro_frd, accel_frd, dt_s: float) -> None:
        if not self.initialised:
            self.initialise(accel_frd, self._mag_frd)
        q = self.q
        ex = ey = ez = 0.0
        self._ext_age_s += dt_s
        if self._ext_q is not None and self._ext_age_s < 0.1:
            # error rotation q^-1 * q_ext, small-angle vector part
            w, x, y, z = q
            qw, qx, qy, qz = self._ext_q
            ew = w * qw + x * qx + y * qy + z * qz
            s = 1.0 if ew >= 0 else -1.0
            ex = s * 2.0 * (w * qx - x * qw - y * qz + z * qy) * self.g.kp_external
            ey = s * 2.0 * (w * qy + x * qz - y * qw - z * qx) * self.g.kp_external
            ez = s * 2.0 * (w * qz - x * qy + y * qx - z * qw) * self.g.kp_external
        elif self._ext_q is not None and self._ext_age_s < self.g.external_hold_s:
            # the external reference has just stopped: dead-reckon on the gyro (bias learnt against it).
            # The accelerometer cannot tell tilt from acceleration, so while the position is dead-reckoned
            # on the same attitude, its correction would hide every horizontal acceleration
            pass
        else:
            ax, ay, az = accel_frd
            n = math.sqrt(ax * ax + ay * ay + az * az)
            if n > 1e-3:
                # trust the accelerometer less the further it is from 1 g
                k = self.g.kp_accel * max(0.0, 1.0 - abs(n - G) / (0.25 * G))
                # the specific force points up (f = -g at rest): measured up = f/|f|,
                # predicted up = R^T (0, 0, -1)
                ux, uy, uz = rotate_inv_f(q, (0.0, 0.0, -1.0))
                mx, my, mz = ax / n, ay / n, az / n
                ex += k * (my * uz - mz * uy)
                ey += k * (mz * ux - mx * uz)
                ez += k * (mx * uy - my * ux)
            if self._mag_frd is not None:
                m = rotate_f(q, self._mag_frd)          # field in world frame by the current estimate
                heading_err = -(math.atan2(m[1], m[0]) - self._mag_ref_heading)
                heading_err = (heading_err + math.pi) % (2 * math.pi) - math.pi
                # world-z error rotated into body
                bz = rotate_inv_f(q, (0.0, 0.0, self.g.kp_mag * heading_err))
                ex += bz[0]
                ey += bz[1]
                ez += bz[2]
        b = self.bias_rps
        lim = self.g.bias_limit_rps
        b[0] = min(lim, max(-lim, b[0] - self.g.ki_bias * ex * dt_s))
        b[1] = min(lim, max(-lim, b[1] - self.g.ki_bias * ey * dt_s))
        b[2] = min(lim, max(-lim, b[2] - self.g.ki_bias * ez * dt_s))
        wx = gyro_frd[0] - b[0]
        wy = gyro_frd[1] - b[1]
        wz = gyro_frd[2] - b[2]
        self.omega_frd_rps = (wx, wy, wz)
        cx, cy, cz = wx + ex, wy + ey, wz + ez
        w, x, y, z = q
        h = 0.5 * dt_s
        w2 = w + h * (-x * cx - y * cy - z * cz)
        x2 = x + h * (w * cx + y * cz - z * cy)
        y2 = y + h * (w * cy - x * cz + z * cx)
        z2 = z + h * (w * cz + x * cy - y * cx)
        n = math.sqrt(w2 * w2 + x2 * x2 + y2 * y2 + z2 * z2)
        self.q = (w2 / n, x2 / n, y2 / n, z2 / n)
