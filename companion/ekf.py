"""Visual-inertial EKF with visual scale and camera-IMU extrinsics (paper eqs. (1)-(3), ref. [42]).

The filter of the SFLY paper (Weiss & Siegwart, "Real-time metric state estimation for
modular vision-inertial systems", ICRA 2011; ethzasl_sensor_fusion / MSF): an error-state
(indirect) EKF propagated on every IMU sample and corrected by the pose of a monocular
visual odometry, which is known only up to scale and in its own world frame.

Frames and conventions
----------------------
- world ``w``: gravity-aligned local NED (z down, gravity (0, 0, +9.80665) m/s^2).
- IMU ``i`` = body FRD at the CG; camera ``c``: OpenCV (x right, y down, z forward).
- vision world ``v``: the VO's own frame (for a monocular VO the first keyframe's camera
  frame), in VO units = metres * lambda.
- Quaternions are Hamilton, w x y z; ``q_a_b`` rotates b-frame vectors into frame a
  (``v_a = C(q_a_b) v_b``); ``p_a_b`` is the origin of b in a.

Nominal state x (28; the 24 of paper eq. (1) plus the vision-world attitude):
``p_w_i, v_w_i, q_w_i, b_g, b_a, lambda, p_i_c, q_i_c, q_v_w``. Measurement model:

    z_p = p_v_c = z_a + lambda * C(q_v_w) (p_w_i + C(q_w_i) p_i_c - p_w_a) + n_p    (paper eq. 2)
    z_q = q_v_c = q_v_w (x) q_w_i (x) q_i_c (x) Exp(n_q)                            (paper eq. 3)

where a is the anchor (below): p_w_a the camera's position in the world when the filter
anchored the vision world, z_a the VO's position for it (VO units). At the VO's first
keyframe z_a = 0 and p_w_a is the vision world's origin p_w_v: eq. (2) as the paper has it.

Eq. (3) of the paper is written with JPL quaternions and the vision world equal to the
world (``q_v_w = 1``); this is the same rotation chain in Hamilton order. The VO reports
the camera in its world: ``p_v_c`` (camera centre, VO units) and ``q_v_c`` (camera ->
vision world); :func:`pose_from_camera_extrinsic` converts OpenCV's T_c_v (solvePnP).

Error state dx (24): ``dp, dv (world), dtheta (body: q = q^ (x) Exp(dtheta)), db_g, db_a,
dlambda, dp_i_c (body), dtheta_i_c (camera: q_i_c = q^_i_c (x) Exp(.)), dtheta_v_w (2)``.

The vision world (MSF's q_wv, p_wv)
-----------------------------------
The VO world differs from the gravity-aligned world by a rotation and an offset. Four of
those six degrees of freedom - the offset and the rotation about gravity - are a gauge
freedom of every visual-inertial system (no sensor here observes absolute position or
heading). The filter fixes them when the first VO pose arrives (``anchoring``): the anchor
point (p_w_a, z_a: the world point the VO sees at z_a) and the heading ("twist" about world
z) of q_v_w are taken from that pose and the gravity-aligned IMU state, and held; they define
the filter's world origin and heading, which are the FCU's local NED as the filter was
started with it (see ``initialise``). Referring positions to the anchor pose rather than to
the VO's origin keeps the anchoring linear in the scale when it happens away from the origin
(a start or reset in flight, with the scale still unknown): exact, not an approximation, as
the anchor point is defined by the measured z_a.
The remaining two degrees of freedom, the tilt of the vision world against gravity, are
observable and are estimated (``dtheta_v_w``: q_v_w = q^_v_w (x) Exp((a, b, 0)), the
perturbation in world axes with its z component - the gauge - left out; after each
correction the heading is projected back onto the anchor's). Estimating the tilt rather
than fixing it at the anchor matters because the anchor tilt carries the error of the
prior camera-IMU rotation: with it fixed, q_i_c could not converge. MSF instead keeps the
whole q_wv and p_wv as states and pins the yaw with a pseudo-measurement; the gauge here
is exact and needs no extra measurement. The anchor's uncertainty enters the covariance
through the linearised anchoring (``_anchor``), so the filter stays consistent with the
errors of the priors. ``fixed={"vision_tilt"}`` holds the anchor tilt instead (then the
error state is exactly the paper's 22).

Filtering
---------
- Propagation on each IMU sample (gyro rad/s, specific force m/s^2, FRD): trapezoidal
  mean (the average of two consecutive samples), first-order error transition on the 15
  core states only (the other nine are constant), closed-form isotropic discrete noise;
  optionally the Earth's rate taken off the gyro and its Coriolis term (``earth_rate_ned_rps``:
  the simulator's gyros read it, as real ones do). One step is a numba-compiled kernel
  (``_propagate_kernel``, ~4-6 us; ``_propagate_numpy`` is the reference it is tested against,
  ~80 us): NumPy's per-call overhead on 3- and 15-element blocks dominated the arithmetic.
- Delay: every propagated state, its covariance and its IMU sample are kept in a ring
  buffer (``buffer_len`` samples). A VO pose stamped in the past is applied to the state
  at its stamp (propagated from the sample before it with an interpolated IMU sample) and
  the IMU samples after it are propagated again, as MSF does. A pose stamped after the
  newest IMU sample waits; one older than the buffer or than the previous pose is refused.
- Fixed states (``fixed`` / ``set_fixed``: "scale", "p_ic", "q_ic", "vision_tilt") get no
  process noise and no correction (their Kalman gain rows are zero). Their covariance is
  kept (Schmidt "consider" states), so an uncertain fixed value still widens the
  innovation covariance; ``set_fixed(..., value=, sigma=0)`` makes it a known constant.
- Correction: the textbook EKF update in Joseph form on the error state, injected on the
  manifold with the attitude reset Jacobian; ``iterations`` > 1 re-linearises (iterated EKF).
- Health: each innovation's NIS is gated at the chi-square quantile ``gate_probability``
  (6 dof); a windowed NIS test counts alarms; NaN/Inf, a covariance with a non-positive
  diagonal, or a position sigma above ``max_position_sigma_m`` resets the filter, and so do
  ``max_consecutive_rejections`` refused poses in a row (the VO has re-initialised, or the
  filter has diverged): a reset keeps the inertial states, returns scale and extrinsics to
  their priors and anchors the vision world again on the next pose (the position estimate
  does not jump; the FCU's ODOMETRY reset_counter steps). IMU samples that are NaN or beyond
  the sensor's range are skipped and counted.
- Initialisation: at rest (``initialise``, or automatically once ``align_samples`` samples
  are still) roll and pitch from the mean specific force, the gyro bias from the mean rate;
  the tilt's covariance is the one the accelerometer bias gives it (they are
  indistinguishable at rest), correlated with the bias. Heading and position: the FCU's.

filterpy is not used: its KalmanFilter and ExtendedKalmanFilter assume a vector state
corrected additively (x += K y), while here three of the states are quaternions corrected
on the manifold, the covariance is that of a different (error) state, propagation touches
only a block of it, and delayed updates need the state history; what is left of filterpy
(the textbook update K = P H^T S^-1) is five lines of NumPy.
"""
from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from airframes.firefly import CAM0
from airframes.spec import ImuNoise
from common.errors import SflyError
from common.rotations import (dcm_to_quat, euler_to_quat, qconj, qexp, qlog, qmul, quat_to_dcm as dcm,  # noqa: F401
                              rot_z, skew, yaw_of)

log = logging.getLogger(__name__)

G_MPS2 = 9.80665
GRAVITY_NED = np.array([0.0, 0.0, G_MPS2])

# --- nominal state x --------------------------------------------------------------------
X_P = slice(0, 3)          # p_w_i, m
X_V = slice(3, 6)          # v_w_i, m/s
X_Q = slice(6, 10)         # q_w_i (body FRD -> world NED), wxyz
X_BG = slice(10, 13)       # gyro bias, rad/s
X_BA = slice(13, 16)       # accelerometer bias, m/s^2
X_L = 16                   # visual scale lambda: VO units per metre
X_PIC = slice(17, 20)      # p_i_c: camera centre in the IMU frame, m
X_QIC = slice(20, 24)      # q_i_c: camera -> IMU
X_QVW = slice(24, 28)      # q_v_w: world -> vision world
N_X = 28

# --- error state dx -----------------------------------------------------------------------
E_P = slice(0, 3)
E_V = slice(3, 6)
E_TH = slice(6, 9)
E_BG = slice(9, 12)
E_BA = slice(12, 15)
E_L = 15
E_PIC = slice(16, 19)
E_THIC = slice(19, 22)
E_THVW = slice(22, 24)
N_E = 24
N_CORE = 15                 # p, v, theta, b_g, b_a: the states the IMU moves

FIXABLE: dict[str, tuple[int, ...]] = {
    "scale": (E_L,),
    "p_ic": (16, 17, 18),
    "q_ic": (19, 20, 21),
    "vision_tilt": (22, 23),
}

_I3 = np.eye(3)


class EkfError(SflyError):
    """A filter that cannot be configured or used as asked."""


# --------------------------------------------------------------------------- rotations
# skew, qmul, qconj, qexp, qlog, dcm: common/rotations.py (one module for the whole project)


def swing_twist_z(q) -> tuple[np.ndarray, np.ndarray]:
    """q = swing (x) twist, twist a rotation about z, swing about an axis in the x-y plane."""
    w, z = q[0], q[3]
    n = math.hypot(w, z)
    twist = np.array([1.0, 0.0, 0.0, 0.0]) if n < 1e-12 else np.array([w / n, 0.0, 0.0, z / n])
    return qmul(q, qconj(twist)), twist


def pose_from_camera_extrinsic(R_c_v, t_c_v) -> tuple[np.ndarray, np.ndarray]:
    """(p_v_c, q_v_c) from OpenCV's world-to-camera pose (x_c = R_c_v x_v + t_c_v, as solvePnP gives)."""
    R = np.asarray(R_c_v, dtype=float)
    return -R.T @ np.asarray(t_c_v, dtype=float).reshape(3), dcm_to_quat(R.T)


def chi2_quantile(p: float, dof: int) -> float:
    """The chi-square quantile (scipy.stats.chi2.ppf(p, dof), as scipy.special's inverse survival
    function: the same value without importing scipy.stats)."""
    from scipy.special import chdtri
    return float(chdtri(dof, 1.0 - p))


# --------------------------------------------------------------------------- configuration
_IMU = ImuNoise()
_T_BC = np.array(CAM0.T_body_camera, dtype=float)


@dataclass(frozen=True)
class EkfConfig:
    # IMU noise, continuous time (Kalibr convention), default: the airframe's IMU (ADIS16448, EuRoC)
    gyro_noise_density: float = _IMU.gyro_noise_density        # rad/s/sqrt(Hz)
    gyro_random_walk: float = _IMU.gyro_random_walk            # rad/s^2/sqrt(Hz)
    accel_noise_density: float = _IMU.accel_noise_density      # m/s^2/sqrt(Hz)
    accel_random_walk: float = _IMU.accel_random_walk          # m/s^3/sqrt(Hz)
    # slow drift of the vision states (MSF's noise_scale, noise_qwv, noise_pic, noise_qic); 0 = constant
    scale_walk: float = 0.0                 # lambda units/sqrt(s)
    p_ic_walk: float = 0.0                  # m/sqrt(s)
    q_ic_walk: float = 0.0                  # rad/sqrt(s)
    vision_tilt_walk: float = 0.0           # rad/sqrt(s)
    # the VO's world moves when its scene's depth changes (a monocular VO climbing triangulates new
    # points at a new depth on poses that carry its scale and tilt errors): a random walk in the
    # log of the depth, update_pose(depth_step=|ln(d_new / d_old)|) at each keyframe; 0 = none
    depth_walk_scale: float = 0.0           # relative scale per sqrt(|d ln depth|)
    depth_walk_tilt_rad: float = 0.0        # rad per sqrt(|d ln depth|)
    # VO noise when the pose comes without a covariance
    sigma_vo_p: float = 0.01                # VO units
    sigma_vo_q_rad: float = 0.01
    # the Earth's rotation in world axes (7.29e-5 rad/s * (cos lat, 0, -sin lat)): taken off the gyro,
    # and its Coriolis acceleration added; zero leaves it to the gyro bias, which then turns with the heading
    earth_rate_ned_rps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # priors
    scale0: float = 1.0                     # VO units per metre
    sigma_scale0: float = 0.5
    p_ic0: tuple[float, float, float] = tuple(_T_BC[:3, 3])                   # cam0 of the FireFly
    q_ic0: tuple[float, float, float, float] = tuple(dcm_to_quat(_T_BC[:3, :3]))
    sigma_p_ic0_m: float = 0.05
    sigma_q_ic0_rad: float = math.radians(5.0)
    sigma_gyro_bias0_rps: float = _IMU.gyro_bias_init_rps     # without a gyro mean at rest
    sigma_accel_bias0_mps2: float = _IMU.accel_bias_init_mps2
    sigma_v0_mps: float = 0.02              # at rest
    fixed: frozenset = frozenset()          # names in FIXABLE held constant
    # delay
    buffer_len: int = 512                   # IMU samples kept: 2.56 s at 200 Hz, 0.51 s at 1 kHz
    vision_time_offset_s: float = 0.0       # VO stamp minus true capture time (subtracted)
    # health
    gate_probability: float = 0.99992       # NIS gate (chi-square, 6 dof): 28.4, the gate the filter was
    #                                         tuned with (Wilson-Hilferty's value for 0.9999 before the exact
    #                                         quantile; the exact 0.9999 gate, 27.9, reset one vehicle of the
    #                                         three-vehicle mission seven times in a row)
    max_consecutive_rejections: int = 15    # then reset (0.5 s of VO at 30 Hz)
    nis_window: int = 30                    # windowed NIS test over this many poses
    nis_window_probability: float = 0.999
    max_position_sigma_m: float = 100.0
    # absolute poses (update_world_pose): the drift the VO's anchored world hides, per second since
    # the last one (position, heading), and its cap
    world_drift_mps: float = 0.02
    world_drift_rps: float = 0.002
    world_drift_max_m: float = 2.0
    world_drift_max_rad: float = 0.2
    iterations: int = 1                     # > 1: iterated EKF update (re-linearised at the correction)
    min_scale: float = 1e-3
    max_gyro_rps: float = 35.0              # beyond the sensor's range: a sample is refused (ADIS16448: 17 rad/s)
    max_accel_mps2: float = 200.0           # (ADIS16448: 18 g)
    # static alignment (initialisation from the IMU at rest)
    align_samples: int = 200                # 1 s at 200 Hz
    align_accel_tol_mps2: float = 0.3       # | |f| - g | and the per-axis spread
    align_gyro_tol_rps: float = 0.05

    def __post_init__(self):
        unknown = set(self.fixed) - set(FIXABLE)
        if unknown:
            raise EkfError(f"fixed: unknown state '{sorted(unknown)[0]}' (fixable: {', '.join(FIXABLE)})")
        if self.buffer_len < 2:
            raise EkfError(f"buffer_len = {self.buffer_len}: must be at least 2")
        if not self.scale0 > 0:
            raise EkfError(f"scale0 = {self.scale0}: must be positive")


class UpdateStatus(enum.Enum):
    ACCEPTED = "accepted"
    ANCHORED = "anchored"            # the first pose: it fixed the vision world
    REJECTED = "rejected"            # failed the NIS gate (outlier)
    DEFERRED = "deferred"            # stamped after the newest IMU sample: applied when the IMU catches up
    TOO_OLD = "too_old"              # older than the state buffer
    OUT_OF_ORDER = "out_of_order"    # not after the previous pose
    UNINITIALISED = "uninitialised"  # the filter has not been aligned yet
    INVALID = "invalid"              # NaN/Inf in the pose or its covariance
    RESET = "reset"                  # rejected, and the filter was reset


@dataclass
class EkfHealth:
    imu_samples: int = 0
    bad_imu: int = 0                 # non-finite IMU samples (skipped)
    imu_gaps: int = 0                # intervals longer than 0.1 s
    updates: int = 0                 # poses that reached the gate
    accepted: int = 0
    rejected: int = 0
    consecutive_rejections: int = 0
    deferred: int = 0
    too_old: int = 0
    out_of_order: int = 0
    invalid: int = 0
    uninitialised: int = 0
    nis_alarms: int = 0              # windowed NIS above its chi-square bound
    resets: int = 0
    last_reset_reason: str = ""
    last_nis: float = math.nan
    nis_window: list = field(default_factory=list)
    world_accepted: int = 0          # absolute poses (update_world_pose) applied
    world_rejected: int = 0          # ... that failed the gate
    world_too_old: int = 0           # ... older than the delay buffer
    last_world_nis: float = math.nan
    world_changes: int = 0           # transform_world: the estimate re-expressed in another frame

    @property
    def nis_window_mean(self) -> float:
        return float(np.mean(self.nis_window)) if self.nis_window else math.nan


# --------------------------------------------------------------------------- the buffer
class _StateBuffer:
    """Ring of the last `n` propagated states: time (ns), x, P and the IMU sample at that time."""

    def __init__(self, n: int):
        self.n = n
        self.t = np.zeros(n, dtype=np.int64)
        self.x = np.zeros((n, N_X))
        self.P = np.zeros((n, N_E, N_E))
        self.u = np.zeros((n, 6))
        self.count = 0
        self.head = 0               # next slot to write

    def clear(self) -> None:
        self.count = 0

    def slot(self, i: int) -> int:
        """Ring slot of entry i (0 = oldest, count - 1 = newest)."""
        return (self.head - self.count + i) % self.n

    def push(self, t_ns: int, x: np.ndarray, P: np.ndarray, u: np.ndarray) -> int:
        s = self.head
        self.t[s] = t_ns
        self.x[s] = x
        self.P[s] = P
        self.u[s] = u
        self.head = (s + 1) % self.n
        self.count = min(self.count + 1, self.n)
        return s

    def find(self, t_ns: int) -> int | None:
        """Entry index of the newest state at or before t_ns; None if t_ns is older than the buffer."""
        for i in range(self.count - 1, -1, -1):
            if self.t[self.slot(i)] <= t_ns:
                return i
        return None


class _StaticAligner:
    """The last `n` IMU samples; at rest when the spread and |f| say so."""

    def __init__(self, n: int, accel_tol: float, gyro_tol: float):
        self.u = np.zeros((n, 6))
        self.n, self.k = n, 0
        self.accel_tol, self.gyro_tol = accel_tol, gyro_tol

    def add(self, u: np.ndarray) -> bool:
        self.u[self.k % self.n] = u
        self.k += 1
        if self.k < self.n:
            return False
        g, a = self.u[:, :3], self.u[:, 3:]
        f = a.mean(axis=0)
        return (abs(float(np.linalg.norm(f)) - G_MPS2) < self.accel_tol and float(a.std(axis=0).max()) < self.accel_tol
                and float(g.std(axis=0).max()) < self.gyro_tol and float(np.abs(g.mean(axis=0)).max()) < self.gyro_tol)

    def mean(self) -> tuple[np.ndarray, np.ndarray]:
        return self.u[:, :3].mean(axis=0), self.u[:, 3:].mean(axis=0)


# --------------------------------------------------------------------------- the filter
class VisualInertialEkf:
    """See the module docstring. Times are integer nanoseconds on the IMU's clock."""

    def __init__(self, cfg: EkfConfig = EkfConfig()):
        self.cfg = cfg
        self.x = np.zeros(N_X)
        self.P = np.zeros((N_E, N_E))
        self.x_prior = self.x.copy()       # before and after the last correction, for inspection
        self.P_prior = self.P.copy()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        self.t_ns: int | None = None       # time of the newest IMU sample propagated to
        self.initialised = False           # gravity-aligned
        self.anchored = False              # vision world fixed
        self.health = EkfHealth()
        self.p_w_a = np.zeros(3)           # the anchor: a world point (m) and its VO position (VO units);
        self.z_a = np.zeros(3)             # gauge, fixed at anchoring
        self.q_v_w_anchor = np.array([1.0, 0.0, 0.0, 0.0])   # its heading (twist) is the gauge
        self.init_p_w_i = np.zeros(3)      # where alignment puts the IMU (the FCU's local position)
        self.init_yaw_rad = 0.0            # and its heading
        self._fixed: set[str] = set(cfg.fixed)
        self._buf = _StateBuffer(cfg.buffer_len)
        self._aligner = _StaticAligner(cfg.align_samples, cfg.align_accel_tol_mps2, cfg.align_gyro_tol_rps)
        self._u = np.zeros(6)              # the newest IMU sample
        self._pending: list[tuple] = []                 # (t, z_p, z_q, Rm, model, depth_step) ahead of the IMU
        self._last_meas_ns: int | None = None
        self._last_world_ns: int | None = None     # the last absolute pose (update_world_pose) applied
        self._meas_snapshot: tuple | None = None    # (t, x, P, u) at the last pose, if between IMU samples
        self._restart = False                       # the next IMU sample starts the propagation afresh
        self._gate = chi2_quantile(cfg.gate_probability, 6)
        self._window_gate = chi2_quantile(cfg.nis_window_probability, 6 * cfg.nis_window) / cfg.nis_window
        self._R_default = np.diag([cfg.sigma_vo_p ** 2] * 3 + [cfg.sigma_vo_q_rad ** 2] * 3)
        self._qd_dt = -1.0
        self._qd = np.zeros((N_CORE, N_CORE))
        self._qaux = np.zeros(N_E - N_CORE)
        self._aux_walk = np.array([cfg.scale_walk] + [cfg.p_ic_walk] * 3 + [cfg.q_ic_walk] * 3
                                  + [cfg.vision_tilt_walk] * 2) ** 2
        self._w_ie = np.asarray(cfg.earth_rate_ned_rps, dtype=float)
        self._free = np.ones(N_E, dtype=bool)
        self._refresh_fixed()

    # ------------------------------------------------------------------ state access
    @property
    def p_w_i(self) -> np.ndarray:
        return self.x[X_P].copy()

    @property
    def v_w_i(self) -> np.ndarray:
        return self.x[X_V].copy()

    @property
    def q_w_i(self) -> np.ndarray:
        return self.x[X_Q].copy()

    @property
    def scale(self) -> float:
        return float(self.x[X_L])

    @property
    def p_i_c(self) -> np.ndarray:
        return self.x[X_PIC].copy()

    @property
    def q_i_c(self) -> np.ndarray:
        return self.x[X_QIC].copy()

    @property
    def q_v_w(self) -> np.ndarray:
        return self.x[X_QVW].copy()

    @property
    def omega_frd_rps(self) -> np.ndarray:
        """The newest gyro sample less the estimated bias."""
        return self._u[:3] - self.x[X_BG]

    def sigma(self) -> np.ndarray:
        """1-sigma of every error state."""
        return np.sqrt(np.maximum(np.diag(self.P), 0.0))

    # ------------------------------------------------------------------ switches
    @property
    def fixed(self) -> frozenset:
        return frozenset(self._fixed)

    def set_fixed(self, name: str, fixed: bool = True, value=None, sigma: float | None = None) -> None:
        """Hold a state (FIXABLE) constant or release it; optionally set its value and 1-sigma
        (sigma = 0: a known constant, uncorrelated with the rest)."""
        if name not in FIXABLE:
            raise EkfError(f"unknown state '{name}' (fixable: {', '.join(FIXABLE)})")
        idx = list(FIXABLE[name])
        if value is not None:
            if name == "vision_tilt":
                raise EkfError("the vision-world tilt takes no value: it comes from the anchoring")
            sl = {"scale": slice(X_L, X_L + 1), "p_ic": X_PIC, "q_ic": X_QIC}[name]
            v = np.atleast_1d(np.asarray(value, dtype=float))
            v = _normalised(v) if name == "q_ic" else v
            self.x[sl] = v
        buf = self._buf
        slots = [buf.slot(i) for i in range(buf.count)]
        if value is not None:           # a constant: the same in every buffered state (delayed poses start there)
            buf.x[slots, sl] = v
        if sigma is not None:
            for P in [self.P] + [buf.P[k] for k in slots]:
                P[idx, :] = 0.0
                P[:, idx] = 0.0
                P[idx, idx] = float(sigma) ** 2
        self._meas_snapshot = None
        (self._fixed.add if fixed else self._fixed.discard)(name)
        self._refresh_fixed()

    def _refresh_fixed(self) -> None:
        self._free[:] = True
        for name in self._fixed:
            self._free[list(FIXABLE[name])] = False
        if not self.anchored:
            self._free[E_THVW] = False
        q = self._aux_walk.copy()
        q[~self._free[N_CORE:]] = 0.0
        self._qaux = q

    # ------------------------------------------------------------------ initialisation
    def initialise(self, t_ns: int, accel_frd, gyro_frd=None, n_samples: int = 1,
                   p_w_i=None, yaw_rad: float | None = None) -> None:
        """Gravity-aligned start at rest: roll and pitch from the mean specific force, heading
        `yaw_rad` and position `p_w_i` as given (the FCU's, so that the filter's world is its
        local NED), gyro bias from the mean rate at rest when given. The vision world is
        anchored on the first VO pose after this."""
        cfg = self.cfg
        f = np.asarray(accel_frd, dtype=float)
        p = self.init_p_w_i if p_w_i is None else np.asarray(p_w_i, dtype=float)
        yaw = self.init_yaw_rad if yaw_rad is None else float(yaw_rad)
        x = np.zeros(N_X)
        x[X_P] = p
        x[X_Q] = _tilt_quat(f, yaw)
        x[X_L] = cfg.scale0
        x[X_PIC] = cfg.p_ic0
        x[X_QIC] = np.asarray(cfg.q_ic0) / np.linalg.norm(cfg.q_ic0)
        x[X_QVW] = (1.0, 0.0, 0.0, 0.0)
        P = np.zeros((N_E, N_E))
        rate = 200.0    # nominal, for the noise of a mean of n samples
        if gyro_frd is not None:
            x[X_BG] = np.asarray(gyro_frd, dtype=float) - dcm(x[X_Q]).T @ np.asarray(cfg.earth_rate_ned_rps)
            s_bg = max(cfg.gyro_noise_density * math.sqrt(rate / max(1, n_samples)), 1e-5)
        else:
            s_bg = cfg.sigma_gyro_bias0_rps
        P[E_BG, E_BG] = s_bg ** 2 * _I3
        P[E_V, E_V] = cfg.sigma_v0_mps ** 2 * _I3
        # tilt error from the accelerometer bias (indistinguishable at rest) and the averaging noise
        J_b = _tilt_jacobian(f, yaw)            # world-frame attitude error per unit bias
        R = dcm(x[X_Q])
        s_ba = cfg.sigma_accel_bias0_mps2
        s_n = cfg.accel_noise_density * math.sqrt(rate / max(1, n_samples))
        J_th_b = R.T @ J_b                       # body-frame dtheta per bias
        P[E_BA, E_BA] = s_ba ** 2 * _I3
        P[E_TH, E_TH] = s_ba ** 2 * J_th_b @ J_th_b.T + s_n ** 2 * R.T @ (J_b @ J_b.T) @ R
        P[E_TH, E_BA] = s_ba ** 2 * J_th_b
        P[E_BA, E_TH] = P[E_TH, E_BA].T
        P[E_L, E_L] = cfg.sigma_scale0 ** 2
        P[E_PIC, E_PIC] = cfg.sigma_p_ic0_m ** 2 * _I3
        P[E_THIC, E_THIC] = cfg.sigma_q_ic0_rad ** 2 * _I3
        self.x, self.P = x, P
        self.t_ns = int(t_ns)
        self._u = np.concatenate([x[X_BG], f])
        self._buf.clear()
        self._buf.push(self.t_ns, x, P, self._u)
        self._pending.clear()
        self._last_meas_ns = None
        self._meas_snapshot = None
        self.initialised = True
        self.anchored = False
        self._refresh_fixed()
        log.info("EKF aligned: roll %.2f deg, pitch %.2f deg", *np.degrees(_roll_pitch(f)))

    # ------------------------------------------------------------------ propagation
    def propagate(self, t_ns: int, gyro_frd_rps, accel_frd_mps2) -> None:
        """One IMU sample. Before alignment the samples go to the static aligner."""
        u = np.array((*gyro_frd_rps, *accel_frd_mps2), dtype=float)
        cfg = self.cfg
        if not (np.isfinite(u).all() and np.abs(u[:3]).max() <= cfg.max_gyro_rps
                and np.abs(u[3:]).max() <= cfg.max_accel_mps2):
            self.health.bad_imu += 1
            return
        self.health.imu_samples += 1
        t_ns = int(t_ns)
        if not self.initialised:
            if self._aligner.add(u):
                g, f = self._aligner.mean()
                self.initialise(t_ns, f, g, n_samples=self._aligner.n)
            return
        if t_ns <= self.t_ns:
            return
        if self._restart:                        # after a numeric reset: start the intervals again here
            self._restart = False
            self.t_ns, self._u = t_ns, u
            self._buf.clear()
            self._buf.push(t_ns, self.x, self.P, u)
            return
        dt = (t_ns - self.t_ns) * 1e-9
        if dt > 0.1:
            self.health.imu_gaps += 1
        x, P = _propagate(self.x, self.P, self._u, u, dt, self._qd_for(dt), self._qaux, self._w_ie)
        self.x, self.P = x, P
        self.t_ns = t_ns
        self._u = u
        self._buf.push(t_ns, x, P, u)
        if not (math.isfinite(x.sum()) and math.isfinite(P.trace())):
            self.reset("non-finite state after propagation", full=True)
            return
        if self._pending and self._pending[0][0] <= t_ns:
            due = sorted((m for m in self._pending if m[0] <= t_ns), key=lambda m: m[0])
            self._pending = [m for m in self._pending if m[0] > t_ns]
            for m in due:
                self._apply(*m)

    def _qd_for(self, dt: float) -> np.ndarray:
        if dt != self._qd_dt:
            c = self.cfg
            sa, sg = c.accel_noise_density ** 2, c.gyro_noise_density ** 2
            sbg, sba = c.gyro_random_walk ** 2, c.accel_random_walk ** 2
            Q = np.zeros((N_CORE, N_CORE))
            Q[E_P, E_P] = sa * dt ** 3 / 3.0 * _I3
            Q[E_P, E_V] = Q[E_V, E_P] = sa * dt ** 2 / 2.0 * _I3
            Q[E_V, E_V] = sa * dt * _I3
            Q[E_TH, E_TH] = sg * dt * _I3
            Q[E_BG, E_BG] = sbg * dt * _I3
            Q[E_BA, E_BA] = sba * dt * _I3
            self._qd, self._qd_dt = Q, dt
        return self._qd

    # ------------------------------------------------------------------ the VO pose
    def update_pose(self, t_ns: int, p_v_c, q_v_c, R=None, depth_step: float = 0.0) -> UpdateStatus:
        """A VO pose stamped at its image's time: camera centre p_v_c (VO units) and q_v_c
        (camera -> vision world) in the VO's world; R = 6x6 covariance over (position, VO units;
        attitude, rad in the camera frame), default from the configuration. `depth_step`: how far
        the VO's scene depth moved (|d ln depth|) with a keyframe this pose made: its world may
        have stepped with it (depth_walk_scale, depth_walk_tilt_rad)."""
        z_p = np.asarray(p_v_c, dtype=float).reshape(3)
        z_q = np.asarray(q_v_c, dtype=float).reshape(4)
        Rm = self._R_default if R is None else np.asarray(R, dtype=float)
        if not (np.isfinite(z_p).all() and np.isfinite(z_q).all() and np.isfinite(Rm).all()) \
                or abs(np.linalg.norm(z_q) - 1.0) > 1e-3 or Rm.shape != (6, 6):
            self.health.invalid += 1
            return UpdateStatus.INVALID
        z_q = z_q / np.linalg.norm(z_q)
        t = int(t_ns) - int(round(self.cfg.vision_time_offset_s * 1e9))
        if not self.initialised:
            self.health.uninitialised += 1
            return UpdateStatus.UNINITIALISED
        if t > self.t_ns:
            self.health.deferred += 1
            self._pending.append((t, z_p, z_q, Rm, "vo", depth_step))
            return UpdateStatus.DEFERRED
        return self._apply(t, z_p, z_q, Rm, depth_step=depth_step)

    def state_at(self, t_ns: int) -> np.ndarray | None:
        """The nominal state (28) of the delay buffer's newest IMU sample at or before t_ns; None if
        t_ns is older than the buffer. Read-only."""
        i = self._buf.find(int(t_ns))
        return None if i is None else self._buf.x[self._buf.slot(i)]

    def update_world_pose(self, t_ns: int, p_w_i, q_w_i, R=None, *, motion_sigma_mps: float = 0.05,
                          motion_sigma_rps: float = 0.01) -> UpdateStatus:
        """An absolute pose of the IMU in the filter's world (a global localisation mapped into it):
        p_w_i (m), q_w_i (body -> world), stamped at its image's time t_ns, which is older than the
        VO poses already applied (it went to the ground station and back). It is carried to the
        time of the newest measurement by the filter's own motion since t_ns (from the delay
        buffer), its covariance widened by motion_sigma_* per second of that, and applied there,
        so that no later VO correction is undone. R: 6x6 over (position m, attitude rad in the body
        frame). Refused (counted in health.world_*) when it fails the gate; it never resets the filter."""
        z_p = np.asarray(p_w_i, dtype=float).reshape(3)
        z_q = np.asarray(q_w_i, dtype=float).reshape(4)
        Rm = np.asarray(R, dtype=float) if R is not None else np.diag([0.05 ** 2] * 3 + [math.radians(0.5) ** 2] * 3)
        if not (np.isfinite(z_p).all() and np.isfinite(z_q).all() and np.isfinite(Rm).all()) \
                or abs(np.linalg.norm(z_q) - 1.0) > 1e-3 or Rm.shape != (6, 6):
            self.health.invalid += 1
            return UpdateStatus.INVALID
        if not self.initialised:
            self.health.uninitialised += 1
            return UpdateStatus.UNINITIALISED
        t_k = int(t_ns) - int(round(self.cfg.vision_time_offset_s * 1e9))      # the image's time, as update_pose
        if t_k > self.t_ns:
            self.health.invalid += 1                  # from the future of the IMU
            return UpdateStatus.INVALID
        t_m = self._last_meas_ns if self._last_meas_ns is not None else self.t_ns
        t_m = max(t_m, t_k)                           # newer than every measurement: applied at its stamp
        x_k, x_m = self.state_at(t_k), self.state_at(t_m)
        if x_k is None or x_m is None:
            self.health.world_too_old += 1
            return UpdateStatus.TOO_OLD
        snap = self._meas_snapshot
        if snap is not None and snap[0] == t_m:       # the last measurement, between two IMU samples
            x_m = snap[1]
        # the filter's motion from t_k to t_m, applied to the fix
        R_k, R_m = dcm(x_k[X_Q]), dcm(x_m[X_Q])
        R_z = dcm(_normalised(z_q))
        R_new = R_z @ R_k.T @ R_m
        p_new = z_p + R_z @ (R_k.T @ (x_m[X_P] - x_k[X_P]))
        dt = max(0.0, (t_m - t_k) * 1e-9)
        Rm = Rm.copy()
        Rm[:3, :3] += np.eye(3) * (motion_sigma_mps * dt) ** 2
        Rm[3:, 3:] += np.eye(3) * (motion_sigma_rps * dt) ** 2
        return self._apply(t_m, p_new, dcm_to_quat(R_new), Rm, model="world")

    def _apply(self, t: int, z_p, z_q, Rm, model: str = "vo", depth_step: float = 0.0) -> UpdateStatus:
        if self._last_meas_ns is not None and (t < self._last_meas_ns or (t == self._last_meas_ns and model == "vo")):
            self.health.out_of_order += 1
            return UpdateStatus.OUT_OF_ORDER
        buf = self._buf
        i = buf.find(t)
        if i is None:
            self.health.too_old += 1
            return UpdateStatus.TOO_OLD
        s = buf.slot(i)
        snap = self._meas_snapshot
        if snap is not None and buf.t[s] < snap[0] <= t:
            t0, x, P, u0 = snap[0], snap[1].copy(), snap[2].copy(), snap[3]
        else:
            t0, x, P, u0 = int(buf.t[s]), buf.x[s].copy(), buf.P[s].copy(), buf.u[s].copy()
        nxt = i + 1 < buf.count
        u_t = u0
        if t > t0:                               # t0 < t < t_{i+1}: part of an IMU interval
            s1 = buf.slot(i + 1)
            t1 = int(buf.t[s1])
            u_t = u0 + (buf.u[s1] - u0) * ((t - t0) / (t1 - t0))
            dt = (t - t0) * 1e-9
            x, P = _propagate(x, P, u0, u_t, dt, self._qd_for(dt), self._qaux, self._w_ie)
        self._last_meas_ns = t
        if model == "world":
            # the drift since the last absolute pose, which the anchored VO cannot see: widen the
            # position and heading so that the fix corrects them
            last = self._last_world_ns
            dt_w = (t - last) * 1e-9 if last is not None else 1e9
            P = P.copy()
            cfg = self.cfg
            P[E_P, E_P] += _I3 * min(cfg.world_drift_mps * dt_w, cfg.world_drift_max_m) ** 2
            R_wi = dcm(x[X_Q])
            ez = R_wi.T[:, 2]                         # world z in the body frame: the heading's error axis
            P[E_TH, E_TH] += np.outer(ez, ez) * min(cfg.world_drift_rps * dt_w, cfg.world_drift_max_rad) ** 2
            x_before = x
            result = self._correct(x, P, z_p, z_q, Rm, model)
            if result is None:
                self.health.world_rejected += 1
                return UpdateStatus.REJECTED
            x, P = result
            self._carry_anchor(x_before, x)
            self._last_world_ns = t
            self.health.world_accepted += 1
            status = UpdateStatus.ACCEPTED
        elif not self.anchored:
            x, P = self._anchor(x, P, z_p, z_q, Rm)
            status = UpdateStatus.ANCHORED
        else:
            self.health.updates += 1
            if depth_step > 0.0:
                P = self._depth_step(x, P, depth_step)
            self.x_prior, self.P_prior = x.copy(), P.copy()
            result = self._correct(x, P, z_p, z_q, Rm)
            if result is None:
                self.health.rejected += 1
                self.health.consecutive_rejections += 1
                if self.health.consecutive_rejections >= self.cfg.max_consecutive_rejections:
                    self.reset(f"{self.health.consecutive_rejections} poses in a row failed the gate")
                    return UpdateStatus.RESET
                return UpdateStatus.REJECTED
            x, P = result
            self.x_post, self.P_post = x.copy(), P.copy()
            self.health.accepted += 1
            self.health.consecutive_rejections = 0
            status = UpdateStatus.ACCEPTED
        if not self._healthy(x, P):
            self.reset("covariance or state out of bounds after a correction", full=True)
            return UpdateStatus.RESET
        # the state at t is known; propagate the IMU samples after it again
        self._meas_snapshot = (t, x.copy(), P.copy(), u_t) if t > t0 else None
        if t == t0:
            buf.x[s], buf.P[s] = x, P
        if nxt:
            s1 = buf.slot(i + 1)
            dt = (int(buf.t[s1]) - t) * 1e-9
            if dt > 0:
                x, P = _propagate(x, P, u_t, buf.u[s1], dt, self._qd_for(dt), self._qaux, self._w_ie)
            buf.x[s1], buf.P[s1] = x, P
            for j in range(i + 2, buf.count):
                sa, sb = buf.slot(j - 1), buf.slot(j)
                dt = (int(buf.t[sb]) - int(buf.t[sa])) * 1e-9
                x, P = _propagate(x, P, buf.u[sa], buf.u[sb], dt, self._qd_for(dt), self._qaux, self._w_ie)
                buf.x[sb], buf.P[sb] = x, P
        self.x, self.P = x.copy(), P.copy()
        return status

    def _depth_step(self, x, P, step: float) -> np.ndarray:
        """The covariance with the walk of the VO's scale and tilt over a change `step` of the log
        of its scene depth (free states only; a fixed state stays exactly as it is)."""
        cfg = self.cfg
        if cfg.depth_walk_scale <= 0.0 and cfg.depth_walk_tilt_rad <= 0.0:
            return P
        P = P.copy()
        if self._free[E_L]:
            P[E_L, E_L] += (cfg.depth_walk_scale * x[X_L]) ** 2 * step
        if self._free[E_THVW].all():
            P[E_THVW, E_THVW] += np.eye(2) * cfg.depth_walk_tilt_rad ** 2 * step
        return P

    def _healthy(self, x, P) -> bool:
        d = np.diag(P)
        return bool(np.isfinite(x).all() and np.isfinite(P).all() and (d >= 0).all()
                    and d[E_P].max() < self.cfg.max_position_sigma_m ** 2)

    # ------------------------------------------------------------------ measurement model
    def predict_pose(self, x=None) -> tuple[np.ndarray, np.ndarray]:
        """h(x): the pose the VO should report for state x (default: the current one)."""
        x = self.x if x is None else x
        R_wi, R_vw = dcm(x[X_Q]), dcm(x[X_QVW])
        d = x[X_P] + R_wi @ x[X_PIC] - self.p_w_a
        return self.z_a + x[X_L] * (R_vw @ d), qmul(qmul(x[X_QVW], x[X_Q]), x[X_QIC])

    def jacobian(self, x) -> np.ndarray:
        """H = dh/d(dx), 6 x 24: rows position (VO units), attitude (camera frame)."""
        lam = x[X_L]
        R_wi, R_ic, R_vw = dcm(x[X_Q]), dcm(x[X_QIC]), dcm(x[X_QVW])
        p_ic = x[X_PIC]
        d = x[X_P] + R_wi @ p_ic - self.p_w_a
        H = np.zeros((6, N_E))
        A = lam * R_vw
        H[0:3, E_P] = A
        H[0:3, E_TH] = -A @ R_wi @ skew(p_ic)
        H[0:3, E_L] = R_vw @ d
        H[0:3, E_PIC] = A @ R_wi
        H[0:3, E_THVW] = (-A @ skew(d))[:, :2]
        R_ci = R_ic.T
        H[3:6, E_TH] = R_ci
        H[3:6, E_THIC] = _I3
        H[3:6, E_THVW] = (R_ci @ R_wi.T)[:, :2]
        return H

    def _carry_anchor(self, x_old, x_new) -> None:
        """After an absolute pose moved the estimate, move the vision world's anchor with it (its
        position and heading, about the camera), so that the next VO poses measure the motion from
        the corrected pose instead of pulling it back to the drifted one."""
        if not self.anchored:
            return
        R_old, R_new = dcm(x_old[X_Q]), dcm(x_new[X_Q])
        c_old = x_old[X_P] + R_old @ x_old[X_PIC]
        c_new = x_new[X_P] + R_new @ x_new[X_PIC]
        psi = yaw_of(R_new @ R_old.T)
        self.p_w_a = c_new + rot_z(psi) @ (self.p_w_a - c_old)
        qz_inv = np.array([math.cos(psi / 2), 0.0, 0.0, -math.sin(psi / 2)])
        self.q_v_w_anchor = _normalised(qmul(self.q_v_w_anchor, qz_inv))
        x_new[X_QVW] = _normalised(qmul(x_new[X_QVW], qz_inv))

    def _world_model(self, x):
        """h(x) and H of an absolute IMU pose in the filter's world (update_world_pose)."""
        H = np.zeros((6, N_E))
        H[0:3, E_P] = _I3
        H[3:6, E_TH] = _I3
        return (x[X_P].copy(), x[X_Q].copy()), H

    def _correct(self, x, P, z_p, z_q, Rm, model: str = "vo"):
        """One EKF correction; None when the innovation fails the gate."""
        if model == "world":
            (zp_hat, zq_hat), H = self._world_model(x)
        else:
            zp_hat, zq_hat = self.predict_pose(x)
            H = self.jacobian(x)
        r = np.concatenate([z_p - zp_hat, qlog(qmul(qconj(zq_hat), z_q))])
        PHt = P @ H.T
        S = H @ PHt + Rm
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            return None
        y = np.linalg.solve(L, r)
        nis = float(y @ y)
        h = self.health
        if model == "world":
            h.last_world_nis = nis
            if nis > self._gate:
                return None
        else:
            h.last_nis = nis
            if nis > self._gate:
                return None
            h.nis_window.append(nis)
            if len(h.nis_window) > self.cfg.nis_window:
                h.nis_window.pop(0)
                if h.nis_window_mean > self._window_gate:
                    h.nis_alarms += 1
                    if h.nis_alarms in (1, 10, 100, 1000):
                        log.warning("EKF: windowed NIS %.1f above %.1f (%d alarms)", h.nis_window_mean,
                                    self._window_gate, h.nis_alarms)
        K = np.linalg.solve(S, PHt.T).T          # P H^T S^-1
        K[~self._free] = 0.0
        dx = K @ r
        x0 = x
        x = self._inject(x0, dx)
        for _ in range(self.cfg.iterations - 1):
            # iterated EKF (Gauss-Newton): linearise again at the corrected state
            if model == "world":
                (zp_hat, zq_hat), H = self._world_model(x)
            else:
                zp_hat, zq_hat = self.predict_pose(x)
                H = self.jacobian(x)
            r = np.concatenate([z_p - zp_hat, qlog(qmul(qconj(zq_hat), z_q))])
            PHt = P @ H.T
            S = H @ PHt + Rm
            K = np.linalg.solve(S, PHt.T).T
            K[~self._free] = 0.0
            dx = K @ (r + H @ error_state(x, x0))
            x = self._inject(x0, dx)
        IKH = np.eye(N_E) - K @ H
        P = IKH @ P @ IKH.T + K @ Rm @ K.T      # Joseph form: valid for any K, also with fixed rows
        for sl in (E_TH, E_THIC):                # reset Jacobian of the attitude errors
            G = _I3 - 0.5 * skew(dx[sl])
            P[sl, :] = G @ P[sl, :]
            P[:, sl] = P[:, sl] @ G.T
        P = 0.5 * (P + P.T)
        return x, P

    def _inject(self, x, dx) -> np.ndarray:
        x = x.copy()
        x[X_P] += dx[E_P]
        x[X_V] += dx[E_V]
        x[X_Q] = _normalised(qmul(x[X_Q], qexp(dx[E_TH])))
        x[X_BG] += dx[E_BG]
        x[X_BA] += dx[E_BA]
        x[X_L] = max(x[X_L] + dx[E_L], self.cfg.min_scale)
        x[X_PIC] += dx[E_PIC]
        x[X_QIC] = _normalised(qmul(x[X_QIC], qexp(dx[E_THIC])))
        q_vw = qmul(x[X_QVW], qexp((dx[22], dx[23], 0.0)))
        # keep the gauge: the heading (twist about world z) of q_v_w stays the anchor's
        swing, _ = swing_twist_z(qmul(qconj(self.q_v_w_anchor), q_vw))
        x[X_QVW] = _normalised(qmul(self.q_v_w_anchor, swing))
        return x

    # ------------------------------------------------------------------ anchoring the vision world
    def _anchor(self, x, P, z_p, z_q, Rm):
        """Fix the vision world from one VO pose and the current (gravity-aligned) estimate.

        q_v_w = z_q (x) (q_w_i q_i_c)^-1; the anchor point p_w_a = p_w_c (the camera now), z_a =
        z_p. The filter's world is then the frame in which these are exact (origin and heading:
        the gauge); in it, the errors of the IMU heading and position and the tilt of the vision
        world follow from those of the tilt, the extrinsics and this pose's noise:
            e (world attitude error)  = (e_x, e_y, -w_z),  w = C(q_w_c) (dtheta_ic + n_q)
            dtheta_vw                 = -(e + w)_xy
            dp = -C(q_v_w)^T n_p / lambda + [C(q_w_i) p_i_c]x e - C(q_w_i) dp_ic
        (the camera is at the anchor point but for the pose's noise). The covariance is carried
        through that linear map J, prior errors and pose noise independent.
        """
        x = x.copy()
        lam = x[X_L]
        R_wi = dcm(x[X_Q])
        R_ic = dcm(x[X_QIC])
        R_wc = R_wi @ R_ic
        p_ic = x[X_PIC]
        q_vw = _normalised(qmul(z_q, qconj(qmul(x[X_Q], x[X_QIC]))))
        R_vw = dcm(q_vw)
        self.p_w_a = x[X_P] + R_wi @ p_ic
        self.z_a = np.array(z_p, dtype=float)
        self.q_v_w_anchor = q_vw
        x[X_QVW] = q_vw
        # J: new error (24) from [old error (24), n_p (3), n_q (3)]
        J = np.zeros((N_E, N_E + 6))
        J[:, :N_E] = np.eye(N_E)
        NP, NQ = slice(N_E, N_E + 3), slice(N_E + 3, N_E + 6)
        # world attitude error: e_old = R_wi dtheta_old; w = R_wc (dtheta_ic + n_q)
        E_old = np.zeros((3, N_E + 6))
        E_old[:, E_TH] = R_wi
        W = np.zeros((3, N_E + 6))
        W[:, E_THIC] = R_wc
        W[:, NQ] = R_wc
        e_new = E_old.copy()
        e_new[2] = -W[2]
        vw = -(E_old[:2] + W[:2])
        J[E_THVW] = vw
        J[E_TH] = R_wi.T @ e_new
        dp = skew(R_wi @ p_ic) @ e_new
        dp[:, NP] += -R_vw.T / lam
        dp[:, E_PIC] += -R_wi
        J[E_P] = dp
        # velocity: the heading change between the old and the new gauge turns it
        v = x[X_V]
        zxv = np.array([-v[1], v[0], 0.0])
        J[E_V] += np.outer(zxv, e_new[2] - E_old[2])
        Pa = np.zeros((N_E + 6, N_E + 6))
        Pa[:N_E, :N_E] = P
        Pa[NP, NP] = Rm[:3, :3]
        Pa[NQ, NQ] = Rm[3:, 3:]
        Pa[NP, NQ] = Rm[:3, 3:]
        Pa[NQ, NP] = Rm[3:, :3]
        P = J @ Pa @ J.T
        P = 0.5 * (P + P.T)
        self.anchored = True
        self._refresh_fixed()
        log.info("EKF: vision world anchored")
        return x, P

    # ------------------------------------------------------------------ a new world
    def transform_world(self, yaw_rad: float, t_m) -> None:
        """Re-express the filter in another gravity-aligned world w' = R_z(yaw) w + t (a global
        map's frame, once the local frame's place in it is known): the state, its covariance and
        every entry of the delay buffer, and the vision world's anchor with them, so that every
        VO measurement predicts exactly what it did before (eqs. 2-3 are invariant: q_v_w' =
        q_v_w (x) q_z^-1, p_w_a' = R p_w_a + t). The position and velocity errors (world axes)
        and the vision-world tilt error (world x, y) turn with the frame; the body-frame errors
        do not. The estimate is not changed, only the frame it is written in: consumers of the
        estimate see a jump (the ODOMETRY reset_counter steps: companion.vision_nav). The Earth's
        rate, taken off the gyro in world axes, turns with the world too."""
        R = rot_z(yaw_rad)
        t = np.asarray(t_m, dtype=float).reshape(3)
        qz = np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)])
        qz_inv = qconj(qz)
        T = np.eye(N_E)
        T[E_P, E_P] = R
        T[E_V, E_V] = R
        T[E_THVW, E_THVW] = R[:2, :2]

        def move(x: np.ndarray, P: np.ndarray | None) -> None:
            x[X_P] = R @ x[X_P] + t
            x[X_V] = R @ x[X_V]
            x[X_Q] = _normalised(qmul(qz, x[X_Q]))
            x[X_QVW] = _normalised(qmul(x[X_QVW], qz_inv))
            if P is not None:
                P[:] = T @ P @ T.T

        move(self.x, self.P)
        for x, P in ((self.x_prior, self.P_prior), (self.x_post, self.P_post)):
            move(x, P)
        buf = self._buf
        for i in range(buf.count):
            s = buf.slot(i)
            move(buf.x[s], buf.P[s])
        if self._meas_snapshot is not None:
            ts, xs, Ps, us = self._meas_snapshot
            move(xs, Ps)
        self.p_w_a = R @ self.p_w_a + t
        self.q_v_w_anchor = _normalised(qmul(self.q_v_w_anchor, qz_inv))
        self.init_p_w_i = R @ self.init_p_w_i + t
        self.init_yaw_rad = math.atan2(math.sin(self.init_yaw_rad + yaw_rad), math.cos(self.init_yaw_rad + yaw_rad))
        self._w_ie = R @ self._w_ie                   # the Earth's rate in the new world's axes
        self.health.world_changes += 1

    # ------------------------------------------------------------------ reset
    def reset(self, reason: str, full: bool = False) -> None:
        """Start again from the inertial state: scale and extrinsics back to their priors, the
        vision world anchored anew on the next pose. `full` (a numeric failure): also the
        inertial covariance, and non-finite states from the alignment values."""
        h = self.health
        h.resets += 1
        h.last_reset_reason = reason
        h.consecutive_rejections = 0
        h.nis_window.clear()
        log.warning("EKF reset: %s", reason)
        cfg = self.cfg
        x, P = self.x.copy(), self.P.copy()
        good_x = np.isfinite(x).all()
        good_P = np.isfinite(P).all() and (np.diag(P) >= 0).all() and not full
        if not good_x:
            x = self.x_post.copy() if np.isfinite(self.x_post).all() else np.zeros(N_X)
            if not np.isfinite(self.x_post).all() or np.linalg.norm(x[X_Q]) < 0.5:
                x[X_Q] = (1.0, 0.0, 0.0, 0.0)
            x[X_V] = 0.0
        x[X_L] = cfg.scale0
        x[X_PIC] = cfg.p_ic0
        x[X_QIC] = np.asarray(cfg.q_ic0) / np.linalg.norm(cfg.q_ic0)
        x[X_QVW] = (1.0, 0.0, 0.0, 0.0)
        Pn = np.zeros((N_E, N_E))
        if good_P:
            Pn[:N_CORE, :N_CORE] = P[:N_CORE, :N_CORE]
        else:
            Pn[E_V, E_V] = 1.0 * _I3
            Pn[E_TH, E_TH] = math.radians(5.0) ** 2 * _I3
            Pn[E_BG, E_BG] = cfg.sigma_gyro_bias0_rps ** 2 * _I3
            Pn[E_BA, E_BA] = cfg.sigma_accel_bias0_mps2 ** 2 * _I3
        Pn[E_L, E_L] = cfg.sigma_scale0 ** 2
        Pn[E_PIC, E_PIC] = cfg.sigma_p_ic0_m ** 2 * _I3
        Pn[E_THIC, E_THIC] = cfg.sigma_q_ic0_rad ** 2 * _I3
        self.x, self.P = x, Pn
        self.anchored = False
        self._refresh_fixed()
        self._pending.clear()
        self._meas_snapshot = None
        self._buf.clear()
        if self.t_ns is not None:
            self._buf.push(self.t_ns, x, Pn, self._u)
        self._restart = full


# --------------------------------------------------------------------------- pure helpers
def _normalised(q: np.ndarray) -> np.ndarray:
    n = math.sqrt(float(q @ q))
    return q / n if q[0] >= 0 else -q / n


def _roll_pitch(f) -> tuple[float, float]:
    ax, ay, az = f
    return math.atan2(-ay, -az), math.atan2(ax, math.hypot(ay, az))


def _tilt_quat(f, yaw: float) -> np.ndarray:
    roll, pitch = _roll_pitch(f)
    return euler_to_quat(roll, pitch, yaw)


def _tilt_jacobian(f, yaw: float) -> np.ndarray:
    """d(world attitude error)/d(accelerometer bias) of the tilt alignment, 3 x 3, numerically.
    The truth is the estimate's own attitude; a bias b makes the alignment read f + b."""
    q0 = _tilt_quat(f, yaw)
    f_true = dcm(q0).T @ np.array([0.0, 0.0, -np.linalg.norm(f)])
    J = np.zeros((3, 3))
    h = 1e-4
    base = _tilt_quat(f_true, yaw)
    for j in range(3):
        df = np.zeros(3)
        df[j] = h
        # truth = base; estimate from the biased reading: error e with q_true = Exp(e) q_est
        q_est = _tilt_quat(f_true + df, yaw)
        J[:, j] = qlog(qmul(base, qconj(q_est))) / h
    return J


def warm_up() -> None:
    """Compile the propagation kernel, or load it from numba's disk cache, with a throwaway filter
    aligned at rest and stepped once. The first time on a machine it takes about 1.5 s; a
    companion in real time calls it before it says it is ready, so that the wait is not inside
    its first IMU sample while the vehicle's clock runs on (its first vision fix came after the
    pilot's arm, which the FCU refused)."""
    f = VisualInertialEkf(EkfConfig())
    f.initialise(0, (0.0, 0.0, -9.81))
    f.propagate(5_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, -9.81))


def _propagate(x, P, u0, u1, dt, Qd, qaux, w_ie):
    """One IMU interval (the compiled kernel): returns the new x and P."""
    xo = np.empty(N_X)
    Po = np.empty((N_E, N_E))
    _propagate_kernel(x, P, u0, u1, dt, Qd, qaux, w_ie, xo, Po)
    return xo, Po


@njit(cache=True, error_model="numpy")
def _propagate_kernel(x, P, u0, u1, dt, Qd, qaux, w_ie, xo, Po):  # pragma: no cover - compiled
    """_propagate_numpy in scalar loops: the same arithmetic, about 20 times faster."""
    for k in range(N_X):
        xo[k] = x[k]
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    R0 = _dcm_nb(qw, qx, qy, qz)
    ex = R0[0, 0] * w_ie[0] + R0[1, 0] * w_ie[1] + R0[2, 0] * w_ie[2]     # R0^T w_ie
    ey = R0[0, 1] * w_ie[0] + R0[1, 1] * w_ie[1] + R0[2, 1] * w_ie[2]
    ez = R0[0, 2] * w_ie[0] + R0[1, 2] * w_ie[1] + R0[2, 2] * w_ie[2]
    wx = 0.5 * (u0[0] + u1[0]) - x[10] - ex
    wy = 0.5 * (u0[1] + u1[1]) - x[11] - ey
    wz = 0.5 * (u0[2] + u1[2]) - x[12] - ez
    fx = 0.5 * (u0[3] + u1[3]) - x[13]
    fy = 0.5 * (u0[4] + u1[4]) - x[14]
    fz = 0.5 * (u0[5] + u1[5]) - x[15]
    # dq = Exp(w dt)
    rx, ry, rz = wx * dt, wy * dt, wz * dt
    a = math.sqrt(rx * rx + ry * ry + rz * rz)
    if a < 1e-8:
        dw, dx_, dy, dz = 1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz
        n = math.sqrt(dw * dw + dx_ * dx_ + dy * dy + dz * dz)
        dw, dx_, dy, dz = dw / n, dx_ / n, dy / n, dz / n
    else:
        sa = math.sin(0.5 * a) / a
        dw, dx_, dy, dz = math.cos(0.5 * a), rx * sa, ry * sa, rz * sa
    nw = qw * dw - qx * dx_ - qy * dy - qz * dz
    nx = qw * dx_ + qx * dw + qy * dz - qz * dy
    ny = qw * dy - qx * dz + qy * dw + qz * dx_
    nz = qw * dz + qx * dy - qy * dx_ + qz * dw
    n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    nw, nx, ny, nz = nw / n, nx / n, ny / n, nz / n
    R1 = _dcm_nb(nw, nx, ny, nz)
    Rd = _dcm_nb(dw, dx_, dy, dz)
    acc = np.empty(3)
    for i in range(3):
        s0 = 0.0
        s1 = 0.0
        for j in range(3):
            s0 += R0[i, j] * (u0[3 + j] - x[13 + j])
            s1 += R1[i, j] * (u1[3 + j] - x[13 + j])
        acc[i] = 0.5 * (s0 + s1)
    acc[2] += G_MPS2
    # Coriolis, -2 w_ie x v (the centrifugal part is in the local gravity)
    acc[0] -= 2.0 * (w_ie[1] * x[5] - w_ie[2] * x[4])
    acc[1] -= 2.0 * (w_ie[2] * x[3] - w_ie[0] * x[5])
    acc[2] -= 2.0 * (w_ie[0] * x[4] - w_ie[1] * x[3])
    for i in range(3):
        xo[i] = x[i] + x[3 + i] * dt + 0.5 * acc[i] * dt * dt
        xo[3 + i] = x[3 + i] + acc[i] * dt
    xo[6], xo[7], xo[8], xo[9] = nw, nx, ny, nz
    # F on the core states
    F = np.zeros((N_CORE, N_CORE))
    for i in range(N_CORE):
        F[i, i] = 1.0
    # R0 [f]x
    Ra = np.empty((3, 3))
    for i in range(3):
        Ra[i, 0] = R0[i, 1] * fz - R0[i, 2] * fy
        Ra[i, 1] = -R0[i, 0] * fz + R0[i, 2] * fx
        Ra[i, 2] = R0[i, 0] * fy - R0[i, 1] * fx
    h = 0.5 * dt * dt
    for i in range(3):
        F[i, 3 + i] = dt
        F[6 + i, 9 + i] = -dt
        for j in range(3):
            F[3 + i, 6 + j] = -dt * Ra[i, j]
            F[i, 6 + j] = -h * Ra[i, j]
            F[3 + i, 12 + j] = -dt * R0[i, j]
            F[i, 12 + j] = -h * R0[i, j]
            F[6 + i, 6 + j] = Rd[j, i]
    # FP = F P[:15, :]
    FP = np.zeros((N_CORE, N_E))
    for i in range(N_CORE):
        for k in range(N_CORE):
            fik = F[i, k]
            if fik != 0.0:
                for j in range(N_E):
                    FP[i, j] += fik * P[k, j]
    for i in range(N_CORE):
        for j in range(N_CORE):
            s = Qd[i, j]
            for k in range(N_CORE):
                s += FP[i, k] * F[j, k]
            Po[i, j] = s
        for j in range(N_CORE, N_E):
            Po[i, j] = FP[i, j]
            Po[j, i] = FP[i, j]
    for i in range(N_CORE, N_E):
        for j in range(N_CORE, N_E):
            Po[i, j] = P[i, j]
        Po[i, i] += qaux[i - N_CORE] * dt


@njit(cache=True, inline="always")
def _dcm_nb(w, x, y, z):  # pragma: no cover - compiled
    R = np.empty((3, 3))
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return R


def _propagate_numpy(x, P, u0, u1, dt, Qd, qaux, w_ie):
    """One IMU interval: trapezoidal mean, error transition F on the 15 core states.
    The reference for the compiled kernel (a test holds them equal)."""
    bg, ba = x[X_BG], x[X_BA]
    q0 = x[X_Q]
    w = 0.5 * (u0[:3] + u1[:3]) - bg - dcm(q0).T @ w_ie
    f = 0.5 * (u0[3:] + u1[3:]) - ba
    dq = qexp(w * dt)
    q1 = qmul(q0, dq)
    q1 /= math.sqrt(float(q1 @ q1))
    R0, R1 = dcm(q0), dcm(q1)
    v0 = x[X_V]
    acc = 0.5 * (R0 @ (u0[3:] - ba) + R1 @ (u1[3:] - ba)) + GRAVITY_NED - 2.0 * np.cross(w_ie, v0)
    xn = x.copy()
    xn[X_P] = x[X_P] + v0 * dt + 0.5 * acc * dt * dt
    xn[X_V] = v0 + acc * dt
    xn[X_Q] = q1
    F = np.eye(N_CORE)
    F[0:3, 3:6] = dt * _I3
    Ra = R0 @ skew(f)
    F[3:6, 6:9] = -dt * Ra
    F[0:3, 6:9] = -0.5 * dt * dt * Ra
    F[3:6, 12:15] = -dt * R0
    F[0:3, 12:15] = -0.5 * dt * dt * R0
    F[6:9, 6:9] = dcm(dq).T
    F[6:9, 9:12] = -dt * _I3
    Pn = np.empty_like(P)
    Pn[:N_CORE, :N_CORE] = F @ P[:N_CORE, :N_CORE] @ F.T + Qd
    Pn[:N_CORE, N_CORE:] = F @ P[:N_CORE, N_CORE:]
    Pn[N_CORE:, :N_CORE] = Pn[:N_CORE, N_CORE:].T
    Pn[N_CORE:, N_CORE:] = P[N_CORE:, N_CORE:]
    if qaux.any():
        Pn[N_CORE:, N_CORE:] += np.diag(qaux * dt)
    return xn, Pn


# --------------------------------------------------------------------------- evaluation
def filter_world_from_truth(ekf: "VisualInertialEkf", q_v_w_true, p_w_v_true, scale_true: float
                            ) -> tuple[np.ndarray, np.ndarray]:
    """The filter's world seen from a truth world (e.g. NED), given the true vision world there
    (q_v_w_true, its origin p_w_v_true, scale): (q_f_t, offset) with p_f = C(q_f_t) p_t + offset
    and q_w_i,f = q_f_t (x) q_w_i,t. q_f_t is the heading that makes the true q_v_w a pure tilt
    of the anchor's, the offset puts the true anchor point (VO position z_a) at p_w_a."""
    _, twist = swing_twist_z(qmul(qconj(ekf.q_v_w_anchor), q_v_w_true))
    anchor_true = np.asarray(p_w_v_true, dtype=float) + dcm(q_v_w_true).T @ ekf.z_a / scale_true
    return twist, ekf.p_w_a - dcm(twist) @ anchor_true


def nominal_state(p, v, q, b_g, b_a, scale, p_i_c, q_i_c, q_v_w) -> np.ndarray:
    x = np.zeros(N_X)
    x[X_P], x[X_V], x[X_Q], x[X_BG], x[X_BA] = p, v, q, b_g, b_a
    x[X_L], x[X_PIC], x[X_QIC], x[X_QVW] = scale, p_i_c, q_i_c, q_v_w
    return x


def error_state(x_true: np.ndarray, x_est: np.ndarray) -> np.ndarray:
    """dx with x_true = x_est (+) dx, in the filter's conventions (24)."""
    dx = np.zeros(N_E)
    dx[E_P] = x_true[X_P] - x_est[X_P]
    dx[E_V] = x_true[X_V] - x_est[X_V]
    dx[E_TH] = qlog(qmul(qconj(x_est[X_Q]), x_true[X_Q]))
    dx[E_BG] = x_true[X_BG] - x_est[X_BG]
    dx[E_BA] = x_true[X_BA] - x_est[X_BA]
    dx[E_L] = x_true[X_L] - x_est[X_L]
    dx[E_PIC] = x_true[X_PIC] - x_est[X_PIC]
    dx[E_THIC] = qlog(qmul(qconj(x_est[X_QIC]), x_true[X_QIC]))
    dx[E_THVW] = qlog(qmul(qconj(x_est[X_QVW]), x_true[X_QVW]))[:2]
    return dx
