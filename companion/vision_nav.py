"""The companion's vision-navigation node: cam0 frames and the FCU's IMU in, the visual-inertial
estimate out to the FCU as external vision, over MAVLink (paper Fig. 5: VO -> EKF -> FCU).

Data path
---------
- IMU: HIGHRES_IMU from the FCU, asked for at `imu_rate_hz` with MAV_CMD_SET_MESSAGE_INTERVAL
  (the onboard default, 50 Hz, is too slow for the filter); the FCU sends the mean of its 1 kHz
  readings over each interval, stamped at their mean time, on its clock (simulation time).
  Every sample propagates the EKF (`companion.ekf.VisualInertialEkf`) and is kept for the VO's
  rotation prior.
- Frames: from a `companion.camera.FrameSource` (the simulator's in-process queue, or a frame-link
  receiver), stamped at mid-exposure on the same clock. A frame waits until the IMU covers its
  stamp, then the VO (`companion.vo.VisualOdometry`) runs on it with the gyro samples since
  the previous frame. Its pose (camera in the VO's world, with the 6 x 6 covariance of the PnP
  fit mapped onto the filter's measurement noise) reaches the filter `vo_latency_s` later on
  the FCU's clock - the processing time of a frame, modelled so that a run is reproducible -
  and the filter's delay buffer applies it at the frame's stamp. Frames without a pose
  (initialising, lost) give nothing.
- Out: ODOMETRY (companion.fcu_odometry) at `odometry_rate_hz`, stamped with the time of the
  filter's newest IMU sample.

Initialisation
--------------
Before take-off (disarmed), the filter is aligned again every `realign_s` from the last
`align_s` of IMU samples when they are still (roll and pitch from the mean specific force, gyro
bias from the mean rate), at the FCU's local position of home less the gear height and the
FCU's heading (HOME_POSITION, ATTITUDE): the filter's world is the FCU's local NED. From then on
the filter's estimate is streamed, so that the FCU has a position to arm with. During the
take-off climb the VO initialises (two views, its unit of length the baseline between them);
the node measures that baseline with the filter's own (inertial) positions at the two frames'
times and scales the VO's output by it, so that the filter's visual scale starts near 1 with
a prior of `sigma_scale0`, whatever the VO's arbitrary unit. The first pose anchors the vision
world (companion.ekf): no jump in the position.

Failsafe
--------
An estimate that has not been corrected for `max_unaided_s` (no VO pose accepted, no alignment:
frames stopped, the VO lost) is no longer sent: the FCU then dead-reckons on its own, declares
the position lost after EKF2_NOAID_TOUT and lands (autopilot/commander.py). Streaming resumes
with the next accepted pose. A filter reset (the VO's world jumped) steps the ODOMETRY
reset_counter.
"""
from __future__ import annotations

import bisect
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import development as mavlink

from airframes.spec import CameraSpec
from common.clock import Every
from common.errors import SflyError
from common.frames import FrameChange, FrameHistory
from common.mavlink_io import MavEndpoint
from common.rotations import dcm_to_quat, quat_to_dcm as dcm, rot_z, skew, so3_left_jacobian, yaw_of
from companion.camera import CameraFrame, FrameSource
from companion.ekf import EkfConfig, UpdateStatus, VisualInertialEkf
from companion.fcu_odometry import OdometrySender
from companion.vo import PinholeCamera, VisualOdometry, VoConfig, VoResult, VoState

log = logging.getLogger(__name__)

EARTH_RATE_RPS = 7.2921159e-5
CAM_HISTORY_S = 120.0               # the filter's camera positions kept (the VO's first view may be old)
G_MPS2 = 9.80665


class VisionNavError(SflyError):
    """A vision-navigation node that cannot be set up as asked."""


@dataclass(frozen=True)
class VisionNavConfig:
    camera: str = "cam0"
    imu_rate_hz: int = 200                  # HIGHRES_IMU asked for (>= 200 Hz: the filter's propagation)
    odometry_rate_hz: int = 50              # ODOMETRY to the FCU
    vo_latency_s: float = 0.030             # a frame's processing time, modelled (measured in the loop: 11 ms
                                            # mean, 4.5 ms median, ~120 ms p99 at keyframes; tools.bench.vision_flight)
    align_s: float = 0.5                    # IMU at rest averaged for an alignment
    realign_s: float = 0.5                  # aligned again this often while disarmed
    max_unaided_s: float = 3.0              # no correction this long: stop streaming (the FCU's failsafe then)
    imu_history_s: float = 2.0              # gyro samples kept for the VO's rotation prior
    # the VO's pose noise: the PnP covariance (pixel noise only, points taken as exact) times
    # `vo_cov_inflation`, with floors: position in scene depths, attitude in rad
    vo_cov_inflation: float = 10.0
    vo_sigma_p_floor_depth: float = 0.005
    vo_sigma_q_floor_rad: float = math.radians(0.3)
    sigma_scale0: float = 0.2               # prior of the scale after the baseline pre-scaling
    min_baseline_m: float = 0.02            # shorter: the pre-scaling is not trusted (scale 1, sigma 1)

    def __post_init__(self):
        if 1_000_000 % self.imu_rate_hz or 1_000_000 % self.odometry_rate_hz:
            raise VisionNavError(f"rates {self.imu_rate_hz} and {self.odometry_rate_hz} Hz must divide 1 MHz")
        if self.imu_rate_hz < 200:
            raise VisionNavError(f"imu_rate_hz {self.imu_rate_hz}: the filter needs at least 200 Hz")


# the walk of the VO's scale and tilt with the log of its scene depth (EkfConfig.depth_walk_*): in
# the mission's climb from 3 to 4.6 m (d ln depth 0.43) the VO's attitude moved 1 deg from the
# filter's and its scale some 5 %
DEPTH_WALK_SCALE = 0.04
DEPTH_WALK_TILT_DEG = 0.75


def default_ekf_config(camera: CameraSpec, lat_deg: float = 47.397742, **kw) -> EkfConfig:
    """The filter for the live loop: the camera's calibrated extrinsics (lever arm fixed: the
    motion of normal flight hardly observes it along the optical axis), the Earth's rate at the
    latitude, slow random walks of the vision states in time, and a walk of them with the log of
    the VO's scene depth at each keyframe (a monocular VO climbing moves its scale and the tilt of
    its world: without it, in the mission's climb 15 poses in a row failed the gate and every
    vehicle's filter reset)."""
    T = np.asarray(camera.T_body_camera, dtype=float)
    phi = math.radians(lat_deg)
    base = dict(p_ic0=tuple(T[:3, 3]), q_ic0=tuple(dcm_to_quat(T[:3, :3])), sigma_p_ic0_m=0.005,
                sigma_q_ic0_rad=math.radians(1.0), scale0=1.0, sigma_scale0=0.2, scale_walk=0.001,
                vision_tilt_walk=math.radians(0.02), depth_walk_scale=DEPTH_WALK_SCALE,
                depth_walk_tilt_rad=math.radians(DEPTH_WALK_TILT_DEG), fixed=frozenset({"p_ic"}),
                earth_rate_ned_rps=(EARTH_RATE_RPS * math.cos(phi), 0.0, -EARTH_RATE_RPS * math.sin(phi)))
    base.update(kw)
    return EkfConfig(**base)


def default_vo_config() -> VoConfig:
    """The VO of the live loop: a local bundle adjustment over 7 keyframes (the VO's default is 5).
    On the 372 m flight (tools.vision_flight "loops", replayed) the final drift was 0.62 m with 5,
    0.52 m with 6, 0.33 m with 7, 0.37 m with 9, at ~25 % more VO time per frame (before the VO's
    gyro prior; with it, 7 keyframes: 0.41 m over 376 m).

    No gyro prior on the VO's poses (`gyro_prior=False`): the filter fuses the gyro itself and
    takes each VO attitude as an independent measurement; a VO attitude pulled towards the gyro
    would count the gyro twice, with errors the filter does not know are correlated. With the
    prior the long flight's final drift was 0.41 m (seed 1) and 0.87 m (seed 2)."""
    return VoConfig(window=7, gyro_prior=False)


def camera_pinhole(spec: CameraSpec) -> PinholeCamera:
    return PinholeCamera(spec.width_px, spec.height_px, spec.fx, spec.fy, spec.cx, spec.cy, spec.dist)


def vo_measurement(result: VoResult, metres_per_unit: float):
    """(p_v_c, q_v_c, R) for the filter from a VO pose: camera centre and attitude in the VO's
    world (pre-scaled to metres), R the 6 x 6 covariance over (position, attitude in the camera
    frame), first order from the covariance of OpenCV's (rvec, tvec) of T_cw.

    With R_cw = Exp(r): a change dr of the rotation vector is a left perturbation
    phi = J_l(r) dr (R_cw' = Exp(phi) R_cw); the filter's attitude noise is the right
    perturbation of R_wc = R_cw^T, n_q = -phi; the centre C = -R_cw^T t moves by
    dC = -R_wc [t]x phi - R_wc dt."""
    T_wc = result.T_wc
    R_wc = T_wc[:3, :3]
    C = T_wc[:3, 3]
    R_cw = R_wc.T
    t = -R_cw @ C
    p = C * metres_per_unit
    q = dcm_to_quat(R_wc)
    if result.cov is None:
        return p, q, None
    r = _rotvec(R_cw)
    Jl = so3_left_jacobian(r)
    J = np.zeros((6, 6))
    J[0:3, 0:3] = -R_wc @ skew(t) @ Jl
    J[0:3, 3:6] = -R_wc
    J[3:6, 0:3] = -Jl
    R = J @ result.cov @ J.T
    s = np.ones(6)
    s[:3] = metres_per_unit
    R = R * np.outer(s, s)
    return p, q, 0.5 * (R + R.T)


def _rotvec(R: np.ndarray) -> np.ndarray:
    import cv2
    return cv2.Rodrigues(np.ascontiguousarray(R, np.float64))[0].reshape(3)


@dataclass
class NavRow:
    """The filter's estimate at one ODOMETRY send (or attempt): in the filter's world (local NED;
    the map's frame from a rebase on: VisionNavNode.world_frames), body FRD -> NED."""
    t_s: float
    p_ned_m: np.ndarray
    q_wxyz: np.ndarray
    v_ned_mps: np.ndarray
    scale: float
    sigma_scale: float
    anchored: bool
    sent: bool


@dataclass
class VisionNavStats:
    imu_samples: int = 0
    frames: int = 0
    frames_processed: int = 0
    vo_states: dict = field(default_factory=dict)
    vo_losses: int = 0
    updates: dict = field(default_factory=dict)          # UpdateStatus value -> count
    alignments: int = 0
    unaided_stops: int = 0                                # times the stream stopped for want of corrections
    vo_wall_s: list = field(default_factory=list)         # per frame
    vo_cpu_s: list = field(default_factory=list)
    propagate_wall_s: list = field(default_factory=list)  # per IMU sample
    update_wall_s: list = field(default_factory=list)     # per VO pose given to the filter (with the re-propagation)
    first_pose_s: float | None = None                    # the first VO pose (the VO initialised)
    anchored_s: float | None = None


class VisionNavNode:
    """See the module docstring. `spin()` once per HIL exchange (or whenever there is input)."""

    def __init__(self, endpoint: MavEndpoint, target_sysid: int, source: FrameSource, camera: CameraSpec, *,
                 gear_height_m: float, cfg: VisionNavConfig = VisionNavConfig(), ekf_cfg: EkfConfig | None = None,
                 vo_cfg: VoConfig | None = None):
        self.ep, self.target, self.source = endpoint, target_sysid, source
        self.cfg = cfg
        self.camera = camera
        self.gear_height_m = gear_height_m
        T = np.asarray(camera.T_body_camera, dtype=float)
        self.R_body_cam = T[:3, :3]
        self.p_cam_in_body = T[:3, 3]
        self._ekf_cfg = ekf_cfg
        self.ekf: VisualInertialEkf | None = None          # made when home (latitude) is known
        self.vo = VisualOdometry(camera_pinhole(camera), self.R_body_cam, vo_cfg or default_vo_config())
        self.sender: OdometrySender | None = None
        self.stats = VisionNavStats()
        self.rows: list[NavRow] = []
        self.scale_rows: list[tuple[float, float, float]] = []   # (t_s, scale, sigma) at accepted poses
        self.vo_rows: list[tuple[float, str, int, np.ndarray | None]] = []   # (stamp s, state, inliers, p_v_c m)
        self.metres_per_unit: float | None = None
        self.t_us = 0                                     # the FCU's clock: newest message time
        self.stopped = False
        self.armed = False
        self.landed_state = mavlink.MAV_LANDED_STATE_UNDEFINED
        self.home_ned_m: np.ndarray | None = None
        self.home_lat_deg: float | None = None
        self.yaw_rad: float | None = None
        self._requested = False
        n_hist = int(cfg.imu_history_s * cfg.imu_rate_hz) + 8
        self._imu_t = deque(maxlen=n_hist)                # ns
        self._imu_g = deque(maxlen=n_hist)
        # (t_ns, camera centre in the filter's world) at every sample until the VO's unit is known
        self._cam_hist = deque(maxlen=int(CAM_HISTORY_S * cfg.imu_rate_hz))
        n_align = max(2, int(round(cfg.align_s * cfg.imu_rate_hz)))
        self._align = deque(maxlen=n_align)               # (t_ns, gyro, accel)
        self._next_align_ns = 0
        self._frames: deque[CameraFrame] = deque()
        self._poses: deque = deque()                      # (due_ns, stamp_ns, p, q, R, depth_step)
        self._kf_depth: float | None = None               # the VO's scene depth at its last keyframe (its units)
        self._last_aid_ns: int | None = None
        self._due = Every(cfg.odometry_rate_hz)
        self._streaming = False
        self._ever_armed = False
        self._resets = 0
        self.ground = None                                # companion.ground_nav.GroundNav, if a ground link
        self.world_frames = FrameHistory()                      # changes of the filter's world (rebase)

    # ------------------------------------------------------------------ control
    def stop(self) -> None:
        """The node ends: no more ODOMETRY (the FCU's position-loss failsafe takes over)."""
        if not self.stopped:
            log.warning("t = %.2f s: vision navigation stopped", self.t_us * 1e-6)
        self.stopped = True

    @property
    def streaming(self) -> bool:
        return self._streaming

    # ------------------------------------------------------------------ main loop
    def spin(self) -> None:
        """Read what has arrived (FCU messages, frames) and handle it."""
        self.handle(self.ep.receive(), list(self.source.frames()))

    def handle(self, messages, frames) -> None:
        """Messages from the FCU and camera frames, in arrival order (a replay calls this directly)."""
        if self.stopped:
            return
        if not self._requested:
            self._request_streams()
        for msg in messages:
            if msg.get_srcSystem() == self.target:
                self._on_message(msg)
        for f in frames:
            if f.camera == self.cfg.camera:
                self._frames.append(f)
                self.stats.frames += 1
            elif self.ground is not None:
                self.ground.on_other_frame(f)          # the mapping cameras, for the ground station
        self._process_frames()

    def _request_streams(self) -> None:
        m = self.ep.mav
        self.ep.send(m.command_long_encode(self.target, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 1_000_000 // self.cfg.imu_rate_hz,
                                           0, 0, 0, 0, 0))
        self.ep.send(m.command_long_encode(self.target, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                           mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
        self._requested = True

    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HIGHRES_IMU":
            self.t_us = max(self.t_us, msg.time_usec)
            self._on_imu(msg.time_usec * 1000, (msg.xgyro, msg.ygyro, msg.zgyro), (msg.xacc, msg.yacc, msg.zacc))
            return
        t_ms = getattr(msg, "time_boot_ms", None)
        if t_ms is not None:
            self.t_us = max(self.t_us, t_ms * 1000)
        if kind == "HEARTBEAT" and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self._ever_armed |= self.armed
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif kind == "ATTITUDE":
            self.yaw_rad = msg.yaw
        elif kind == "HOME_POSITION":
            self.home_ned_m = np.array([msg.x, msg.y, msg.z], dtype=float)
            self.home_lat_deg = msg.latitude * 1e-7                      # 1e7 deg -> deg
            if self.ekf is None:
                cfg = self._ekf_cfg or default_ekf_config(self.camera, self.home_lat_deg)
                self.ekf = VisualInertialEkf(cfg)
                self.sender = OdometrySender(self.ep, self.ekf, self.cfg.odometry_rate_hz, require_anchor=False)

    # ------------------------------------------------------------------ IMU
    def _on_imu(self, t_ns: int, gyro, accel) -> None:
        self.stats.imu_samples += 1
        self._imu_t.append(t_ns)
        self._imu_g.append(gyro)
        self._align.append((t_ns, gyro, accel))
        ekf = self.ekf
        if ekf is None:
            return
        if not self._ever_armed:
            self._maybe_align(t_ns)            # before the first take-off only: later, home is not where it is
        if not ekf.initialised:
            return
        w0 = time.perf_counter()
        accepted = ekf.health.accepted
        ekf.propagate(t_ns, gyro, accel)
        self.stats.propagate_wall_s.append(time.perf_counter() - w0)
        if ekf.health.accepted > accepted:       # a deferred pose applied on this sample
            self._last_aid_ns = t_ns
        self._deliver(t_ns)
        if self.ground is not None:
            self.ground.on_imu(t_ns)
        if self.metres_per_unit is None:
            R = dcm(ekf.x[6:10])
            self._cam_hist.append((t_ns, ekf.x[0:3] + R @ ekf.x[17:20]))
        self._stream(t_ns)

    def _maybe_align(self, t_ns: int) -> None:
        """Align at rest before take-off: every realign_s, from the last align_s of samples."""
        if t_ns < self._next_align_ns or len(self._align) < self._align.maxlen or self.home_ned_m is None \
                or self.yaw_rad is None:
            return
        g = np.array([s[1] for s in self._align])
        a = np.array([s[2] for s in self._align])
        tol_a, tol_g = 0.3, 0.05
        f = a.mean(axis=0)
        if not (abs(float(np.linalg.norm(f)) - G_MPS2) < tol_a and float(a.std(axis=0).max()) < tol_a
                and float(g.std(axis=0).max()) < tol_g):
            return
        p0 = self.home_ned_m - np.array([0.0, 0.0, self.gear_height_m])
        self.ekf.initialise(t_ns, f, g.mean(axis=0), n_samples=len(g), p_w_i=p0, yaw_rad=self.yaw_rad)
        self._next_align_ns = t_ns + int(self.cfg.realign_s * 1e9)
        self._last_aid_ns = t_ns
        self._poses.clear()
        self.stats.alignments += 1

    # ------------------------------------------------------------------ frames
    def _process_frames(self) -> None:
        while self._frames:
            f = self._frames[0]
            if not self._imu_t or self._imu_t[-1] < f.t_ns:
                return                                    # the IMU has not reached the frame yet
            self._frames.popleft()
            self._run_vo(f)

    def _run_vo(self, f: CameraFrame) -> None:
        t_arr = np.fromiter(self._imu_t, dtype=np.int64, count=len(self._imu_t))
        g_arr = np.array(self._imu_g, dtype=float)
        w0, c0 = time.perf_counter(), time.process_time()
        res = self.vo.process(f.t_ns, f.image, t_arr, g_arr)
        self.stats.vo_wall_s.append(time.perf_counter() - w0)
        self.stats.vo_cpu_s.append(time.process_time() - c0)
        st = self.stats
        st.frames_processed += 1
        st.vo_states[res.state.value] = st.vo_states.get(res.state.value, 0) + 1
        st.vo_losses = self.vo.losses
        p_m = None
        tracking = res.state in (VoState.TRACKING, VoState.RELOCALISED)
        if not tracking:
            self._kf_depth = None                          # a new VO map comes in units of its own
        if res.T_wc is not None and tracking:
            if self.metres_per_unit is None:
                self._prescale()
            p, q, R = vo_measurement(res, self.metres_per_unit)
            p_m = p
            if R is not None:
                R = self._noise(R, res)
            due_ns = self.t_us * 1000 + int(round(self.cfg.vo_latency_s * 1e9))
            self._poses.append((due_ns, res.t_ns, p, q, R, self._depth_step(res)))
            if st.first_pose_s is None:
                st.first_pose_s = res.t_ns * 1e-9
        self.vo_rows.append((res.t_ns * 1e-9, res.state.value, res.inliers, p_m))
        if self.ground is not None:
            self.ground.on_frame(f, res)

    def _prescale(self) -> None:
        """The VO's unit (its initial baseline) in metres, from the filter's positions of the camera
        at the two initialising keyframes."""
        kfs = sorted(self.vo.keyframes.values(), key=lambda k: k.id)[:2]
        baseline = None
        if len(kfs) == 2 and self._cam_hist:
            c0, c1 = self._camera_at(kfs[0].t_ns), self._camera_at(kfs[1].t_ns)
            if c0 is not None and c1 is not None:
                baseline = float(np.linalg.norm(c1 - c0))
        if baseline is not None and baseline >= self.cfg.min_baseline_m:
            self.metres_per_unit = baseline
            log.info("VO unit: %.3f m (the filter's baseline between the two initial views)", baseline)
        else:
            self.metres_per_unit = 1.0
            log.warning("VO unit unknown (baseline %s): scale prior 1 +- 1", baseline)
            if self.ekf is not None:
                self.ekf.set_fixed("scale", False, value=1.0, sigma=1.0)
            return
        if self.ekf is not None:
            self.ekf.set_fixed("scale", False, value=1.0, sigma=self.cfg.sigma_scale0)

    def _camera_at(self, t_ns: int) -> np.ndarray | None:
        """The filter's camera position at t_ns; before the history, its first entry (the vehicle
        was at rest on its pad then: the reference view is often taken before take-off)."""
        h = self._cam_hist
        if not h or t_ns > h[-1][0]:
            return None
        if t_ns <= h[0][0]:
            return h[0][1]
        t = [e[0] for e in h]
        i = bisect.bisect_left(t, t_ns)
        (ta, pa), (tb, pb) = h[i - 1], h[i]
        s = (t_ns - ta) / (tb - ta) if tb > ta else 1.0
        return (1 - s) * pa + s * pb

    def _depth_step(self, res: VoResult) -> float:
        """|d ln depth| of the VO's scene from its previous keyframe to the one `res` made (0 for
        other frames, and for the first keyframe of a VO map): what the filter's vision states
        walk by."""
        if not res.keyframe:
            return 0.0
        d, prev = self.vo.scene_depth, self._kf_depth
        self._kf_depth = d
        if prev is None or not (d > 0.0 and prev > 0.0):
            return 0.0
        return abs(math.log(d / prev))

    def _noise(self, R: np.ndarray, res: VoResult) -> np.ndarray:
        cfg = self.cfg
        R = R * cfg.vo_cov_inflation
        depth_m = self.vo.scene_depth * self.metres_per_unit
        floor = np.array([(cfg.vo_sigma_p_floor_depth * depth_m) ** 2] * 3 + [cfg.vo_sigma_q_floor_rad ** 2] * 3)
        d = np.diag(R)
        return R + np.diag(np.maximum(floor - d, 0.0))

    # ------------------------------------------------------------------ to the filter and the FCU
    def _deliver(self, t_ns: int) -> None:
        """VO poses whose processing time has passed, to the filter (applied at their stamps)."""
        ekf = self.ekf
        while self._poses and self._poses[0][0] <= t_ns:
            _, stamp, p, q, R, step = self._poses.popleft()
            w0 = time.perf_counter()
            status = ekf.update_pose(stamp, p, q, R, depth_step=step)
            self.stats.update_wall_s.append(time.perf_counter() - w0)
            self.stats.updates[status.value] = self.stats.updates.get(status.value, 0) + 1
            if status in (UpdateStatus.ACCEPTED, UpdateStatus.ANCHORED):
                self._last_aid_ns = t_ns
                self.scale_rows.append((stamp * 1e-9, ekf.scale, float(math.sqrt(max(ekf.P[15, 15], 0.0)))))
            if status is UpdateStatus.ANCHORED and self.stats.anchored_s is None:
                self.stats.anchored_s = t_ns * 1e-9
            if ekf.health.resets != self._resets:
                self._resets = ekf.health.resets
                log.warning("t = %.2f s: EKF reset (%s)", t_ns * 1e-9, ekf.health.last_reset_reason)

    def _stream(self, t_ns: int) -> None:
        """ODOMETRY on the schedule while the estimate is aided; the estimate recorded either way."""
        ekf = self.ekf
        t_us = t_ns // 1000
        if not self._due.due(t_us) or not ekf.initialised:
            return
        aided = self._last_aid_ns is not None and t_ns - self._last_aid_ns <= self.cfg.max_unaided_s * 1e9
        if aided != self._streaming:
            if aided:
                log.info("t = %.2f s: streaming the visual-inertial estimate to the FCU", t_ns * 1e-9)
            else:
                self.stats.unaided_stops += 1
                log.warning("t = %.2f s: no correction for %.1f s: the estimate is no longer sent", t_ns * 1e-9,
                            self.cfg.max_unaided_s)
            self._streaming = aided
        sent = aided and self.sender.send(t_us)
        self.rows.append(NavRow(t_ns * 1e-9, ekf.x[0:3].copy(), ekf.x[6:10].copy(), ekf.x[3:6].copy(),
                                ekf.scale, float(math.sqrt(max(ekf.P[15, 15], 0.0))), ekf.anchored, sent))

    # ------------------------------------------------------------------ a new world
    def rebase(self, T_new_old: np.ndarray, t_ns: int) -> None:
        """Re-express the estimate in another gravity-aligned frame (the ground station's map,
        companion.ground_nav), T_new_old a rotation about the vertical and a translation: the
        filter with its delay buffer and anchor (VisualInertialEkf.transform_world), and what this
        node keeps in the old frame. The next ODOMETRY carries a stepped reset_counter, on which
        the FCU moves its own estimate and setpoints into the new frame (autopilot/vision_input.py)."""
        T = np.asarray(T_new_old, dtype=float)
        psi = yaw_of(T[:3, :3])
        R, t = rot_z(psi), T[:3, 3]
        self.ekf.transform_world(psi, t)
        self._cam_hist = deque(((tn, R @ c + t) for tn, c in self._cam_hist), maxlen=self._cam_hist.maxlen)
        if self.home_ned_m is not None:
            self.home_ned_m = R @ self.home_ned_m + t
        if self.yaw_rad is not None:
            self.yaw_rad = math.atan2(math.sin(self.yaw_rad + psi), math.cos(self.yaw_rad + psi))
        self.world_frames.add(t_ns * 1e-9, FrameChange(psi, tuple(float(v) for v in t)))
        log.info("t = %.2f s: estimate re-based: heading %+.2f deg, offset %s m", t_ns * 1e-9, math.degrees(psi),
                 np.round(t, 2).tolist())

    # ------------------------------------------------------------------ results
    def summary(self) -> dict:
        st = self.stats
        ekf = self.ekf
        out = {"imu_samples": st.imu_samples, "frames": st.frames, "frames_processed": st.frames_processed,
               "vo_states": dict(st.vo_states), "vo_losses": self.vo.losses,
               "vo_relocalisations": self.vo.relocalisations, "vo_keyframes": self.vo.keyframe_count,
               "updates": dict(st.updates), "alignments": st.alignments, "unaided_stops": st.unaided_stops,
               "vo_first_pose_s": st.first_pose_s, "anchored_s": st.anchored_s,
               "vo_unit_m": self.metres_per_unit, "odometry_sent": 0 if self.sender is None else self.sender.sent}
        if ekf is not None:
            h = ekf.health
            out |= {"scale": ekf.scale, "ekf_resets": h.resets, "ekf_rejected": h.rejected,
                    "ekf_nis_alarms": h.nis_alarms}
        for name, xs in (("vo_ms", st.vo_wall_s), ("vo_cpu_ms", st.vo_cpu_s), ("propagate_us", st.propagate_wall_s),
                         ("update_us", st.update_wall_s)):
            if xs:
                k = 1e3 if name.endswith("ms") else 1e6
                a = np.array(xs) * k
                out[name] = {"mean": float(a.mean()), "median": float(np.median(a)),
                             "p99": float(np.percentile(a, 99)), "max": float(a.max())}
        return out
