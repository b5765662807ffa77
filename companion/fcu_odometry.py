"""The companion's estimate to the FCU: MAVLink ODOMETRY as PX4 takes external vision.

estimator_type MAV_ESTIMATOR_TYPE_VIO, frame_id MAV_FRAME_LOCAL_NED (the EKF's world is the
FCU's local NED as the filter was started with it: gravity-aligned, its origin and heading
fixed at the anchoring), child_frame_id MAV_FRAME_BODY_FRD (velocity and rates in body
axes), pose_covariance and velocity_covariance as the upper-right triangles PX4 reads,
reset_counter stepped when the filter resets or its world changes (``transform_world``: the
estimate re-expressed in the ground station's map frame). Time is the FCU's (time_usec on its clock,
so that it can take the message's age into account as a delay).

`odometry_message` builds the message from plain arrays (a test node uses it with ground
truth); `ekf_odometry` from companion.ekf.VisualInertialEkf; `OdometrySender` streams it.
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import development as mavlink

from common.clock import Every
from common.mavlink_io import MavEndpoint
from common.rotations import quat_to_dcm as dcm
from companion.ekf import E_P, E_TH, E_V, VisualInertialEkf

NAN21 = [math.nan] * 21


def upper_triangle(C: np.ndarray) -> list[float]:
    """Row-major upper-right triangle of a 6 x 6 matrix (21 values, MAVLink's covariance layout)."""
    return [float(C[i, j]) for i in range(6) for j in range(i, 6)]


def odometry_message(mav, t_us: int, p_ned_m, q_wxyz, v_frd_mps=None, omega_frd_rps=None, pose_cov=None,
                     vel_cov=None, reset_counter: int = 0, quality: int = 100):
    """ODOMETRY (VIO, LOCAL_NED, body-FRD twist); covariances 6 x 6 (pose: x y z roll pitch yaw;
    twist: vx vy vz and rates), None = unknown (NaN)."""
    v = (math.nan,) * 3 if v_frd_mps is None else tuple(float(x) for x in v_frd_mps)
    w = (math.nan,) * 3 if omega_frd_rps is None else tuple(float(x) for x in omega_frd_rps)
    return mav.odometry_encode(
        int(t_us), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
        float(p_ned_m[0]), float(p_ned_m[1]), float(p_ned_m[2]), [float(x) for x in q_wxyz],
        v[0], v[1], v[2], w[0], w[1], w[2],
        NAN21 if pose_cov is None else upper_triangle(pose_cov),
        NAN21 if vel_cov is None else upper_triangle(vel_cov),
        int(reset_counter) & 0xFF, mavlink.MAV_ESTIMATOR_TYPE_VIO, int(quality))


def ekf_odometry(mav, t_us: int, ekf: VisualInertialEkf, reset_counter: int = 0):
    """ODOMETRY from the filter's current state. The attitude covariance is the body-frame error
    turned into world axes (roll, pitch, yaw about NED for small angles)."""
    x_R = dcm(ekf.x[6:10])
    P = ekf.P
    pose = np.zeros((6, 6))
    pose[:3, :3] = P[E_P, E_P]
    pose[3:, 3:] = x_R @ P[E_TH, E_TH] @ x_R.T
    pose[:3, 3:] = P[E_P, E_TH] @ x_R.T
    pose[3:, :3] = pose[:3, 3:].T
    twist = np.zeros((6, 6))
    twist[:3, :3] = x_R.T @ P[E_V, E_V] @ x_R
    v_body = x_R.T @ ekf.x[3:6]
    h = ekf.health
    quality = 100 if h.consecutive_rejections == 0 else max(1, 100 - 10 * h.consecutive_rejections)
    return odometry_message(mav, t_us, ekf.x[0:3], ekf.x[6:10], v_body, ekf.omega_frd_rps, pose, twist,
                            reset_counter, quality)


class OdometrySender:
    """Streams the filter's estimate to the FCU at `rate_hz` on the FCU's clock (microseconds).
    Sends nothing until the vision world is anchored (with `require_anchor`; without, from the
    filter's alignment on: its inertial estimate); steps reset_counter on each filter reset and
    each change of the filter's world (the receiver re-bases its estimate: autopilot/vision_input.py)."""

    def __init__(self, endpoint: MavEndpoint, ekf: VisualInertialEkf, rate_hz: int = 50, *,
                 require_anchor: bool = True):
        self.ep = endpoint
        self.ekf = ekf
        self.require_anchor = require_anchor
        self._due = Every(rate_hz)
        self._resets = self._epoch()
        self.reset_counter = 0
        self.sent = 0

    def _epoch(self) -> int:
        h = self.ekf.health
        return h.resets + h.world_changes

    def spin(self, t_us: int) -> bool:
        if not self._due.due(t_us):
            return False
        return self.send(t_us)

    def send(self, t_us: int) -> bool:
        """One ODOMETRY now (off the schedule), if the filter has an estimate to give."""
        if not self.ekf.initialised or (self.require_anchor and not self.ekf.anchored):
            return False
        epoch = self._epoch()
        if epoch != self._resets:
            self._resets = epoch
            self.reset_counter += 1
        self.ep.send(ekf_odometry(self.ep.mav, t_us, self.ekf, self.reset_counter))
        self.sent += 1
        return True
