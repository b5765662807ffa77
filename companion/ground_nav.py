"""The companion's side of global localisation (paper Fig. 8): keyframes to the ground station,
global poses back into the visual-inertial filter.

Out: one VO keyframe per `period_s` of simulation time (the first keyframe the VO makes after
the period has passed, at the moment it makes it), as a companion.keyframes.KeyframeRecord
with the extra ORB corners place recognition uses (groundstation.place.features: the VO's own
ORB), the frame's pose covariance and the mean specific force of the last second, over the
ground link (groundstation.link.GroundLinkClient: a bounded queue, never blocking).

With `images` (the mission: the ground station maps as well as localises) each keyframe sent
is followed by its cam0 image, and every frame pair of the mapping stereo cameras (cam1, cam2)
by both images with cam0's VO pose at their stamp (the pair is triggered on cam0's time grid),
as IMAGE messages: what the mapper needs for the metric scale, the dense map and the texture.

In: the ground station's POSE for each keyframe, T_map_body in the map's frame. The companion
fits the local-to-map transform T_map_local, a rotation about the vertical and a translation
(both frames are NED, gravity-aligned, metric), to its first `align_fixes` accepted poses
against the filter's own body poses at their stamps. Then (with `rebase`, the default) it moves
the filter into the map's frame (companion.vision_nav.VisionNavNode.rebase: state, delay buffer
and vision anchor), so that what the vehicle reports over MAVLink is in the common frame: the
next ODOMETRY steps its reset_counter, on which the FCU moves its estimate and setpoints by the
same change (autopilot/vision_input.py) and the offboard controller its reference
(companion.offboard_control), as PX4 and its companions do on an EKF2 reset. Without `rebase`
the filter stays in the FCU's local NED and the fixes are mapped into it. Each later pose is an
absolute pose measurement for the filter (companion.ekf.VisualInertialEkf.update_world_pose)
with its covariance: the VO's drift since the alignment is bounded by the map.

Time and reproducibility: an answer is applied when the simulation reaches its keyframe's
stamp plus `latency_s` (the ground station's processing, modelled, as the VO's is), never
earlier, so a lockstep run does not depend on how fast the ground station was. If the answer
is not there by then and the link is up, the node waits for it up to `wait_s` of wall time
(a scheduler's bound, not a flight decision); an answer later than that is counted as late
and dropped. With the link down nothing waits: the vehicle flies on its VO and filter alone,
and updates resume when the link returns.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from common.frames import FrameChange, FrameHistory
from common.rotations import dcm_to_quat, rot_z, yaw_of

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GroundNavConfig:
    period_s: float = 1.0            # a keyframe to the ground station this often (simulation time)
    latency_s: float = 0.5           # an answer is applied this long after its keyframe's stamp
    wait_s: float = 5.0              # wall time the node waits for a due answer while the link is up
    align_fixes: int = 3             # accepted poses the local-to-map transform is fitted to
    extra_orb: int = 1000
    min_sigma_m: float = 0.03        # floor of a global pose's position noise
    min_sigma_rad: float = math.radians(0.3)
    max_align_spread_m: float = 0.3  # the fixes' transforms must agree this well, else it starts again
    rebase: bool = True              # move the filter (and so the FCU) into the map's frame at alignment
    images: bool = False             # send the keyframes' cam0 images and the stereo pairs (IMAGE)
    stereo: tuple[str, str] = ("cam1", "cam2")


@dataclass
class GroundNavStats:
    sent: int = 0
    answered: int = 0
    accepted: int = 0
    refused: int = 0
    applied: int = 0
    rejected_by_filter: int = 0
    late: int = 0                    # answers after their due time (dropped)
    unanswered: int = 0              # due with the link down, or after wait_s
    waits_s: list = field(default_factory=list)
    alignments: int = 0
    images_sent: int = 0
    stereo_pairs_sent: int = 0
    stereo_unposed: int = 0          # pairs dropped: the VO had no pose at their stamp


class GroundNav:
    """Attached to a companion.vision_nav.VisionNavNode (`node.ground = GroundNav(...)`)."""

    def __init__(self, node, client, vehicle: str, cfg: GroundNavConfig = GroundNavConfig()):
        from companion.vo.features import Describer
        self.node, self.client, self.vehicle, self.cfg = node, client, vehicle, cfg
        self.describer = Describer(cfg.extra_orb)
        self.stats = GroundNavStats()
        self._next_send_ns = 0
        self._pending: dict[int, int] = {}            # keyframe id -> its stamp (ns), sent, no answer yet
        self._answers: dict[int, object] = {}         # keyframe id -> PoseUpdate received
        self._fixes: list[tuple[np.ndarray, np.ndarray]] = []   # (T_local_body, T_map_body) before alignment
        self.T_map_local: np.ndarray | None = None
        self.rebased = False                          # the filter's world is the map's
        self.aligned_s: float | None = None           # simulation time of the first alignment (the rebase)
        self.fix_rows: list[tuple[float, np.ndarray, bool]] = []   # (stamp s, T_map_body, applied)
        self._stereo: dict[int, dict[str, np.ndarray]] = {}      # stamp -> camera -> image, waiting for cam0's pose
        self.link_down = False        # a fault injector's, in simulation time: nothing goes out, nothing comes in

    # ------------------------------------------------------------------ out
    def on_other_frame(self, frame) -> None:
        """A frame of another camera: kept until cam0's frame of the same stamp has its VO pose."""
        if self.cfg.images and frame.camera in self.cfg.stereo:
            self._stereo.setdefault(frame.t_ns, {})[frame.camera] = frame.image
            while len(self._stereo) > 8:
                del self._stereo[min(self._stereo)]

    def _send_stereo(self, frame, res) -> None:
        for t in [t for t in self._stereo if t < frame.t_ns]:
            del self._stereo[t]                       # cam0 never had that stamp
        pair = self._stereo.pop(frame.t_ns, None)
        if pair is None or len(pair) < 2:
            return
        if res.T_wc is None:
            self.stats.stereo_unposed += 1
            return
        from companion.euroc import encode_png
        from groundstation.link import ImageFrame
        now = self.node.t_us * 1000
        for cam in self.cfg.stereo:
            self.client.send_image(ImageFrame(cam, frame.t_ns, encode_png(pair[cam]), res.T_wc), now)
        self.stats.stereo_pairs_sent += 1

    def on_frame(self, frame, res) -> None:
        """After the VO ran on a frame: if it made a keyframe of it and the period has passed, send it."""
        from companion.keyframes import record_from_vo
        if self.link_down:
            self._stereo.clear()
            return
        if self.cfg.images:
            self._send_stereo(frame, res)
        vo = self.node.vo
        if not vo.keyframes or frame.t_ns < self._next_send_ns:
            return
        kf = vo.keyframes[max(vo.keyframes)]
        if kf.t_ns != frame.t_ns or res.T_wc is None:
            return
        px, desc = self.describer.detect_and_describe(frame.image)
        acc = np.array([a for _, _, a in self.node._align], float)
        accel = acc.mean(axis=0) if len(acc) else None
        rec = record_from_vo(vo, kf, self.vehicle, extra_px=px if len(px) else None, extra_desc=desc if len(px) else None,
                             accel_body_mps2=accel, cov=res.cov, camera=self.node.cfg.camera)
        self.client.send_keyframe(rec, now_ns=self.node.t_us * 1000)
        if self.cfg.images:
            from companion.euroc import encode_png
            from groundstation.link import ImageFrame
            self.client.send_image(ImageFrame(frame.camera, frame.t_ns, encode_png(frame.image), res.T_wc),
                                   self.node.t_us * 1000)
            self.stats.images_sent += 1
        self._pending[kf.id] = kf.t_ns
        self.stats.sent += 1
        self._next_send_ns = frame.t_ns + int(self.cfg.period_s * 1e9)

    # ------------------------------------------------------------------ in
    def _collect(self) -> None:
        for p in self.client.poses():
            if self.link_down:
                continue                              # lost with the link
            if p.keyframe_id not in self._pending:
                self.stats.late += 1                  # its keyframe was given up already
                continue
            self._answers[p.keyframe_id] = p
            self.stats.answered += 1

    def on_imu(self, t_ns: int) -> None:
        """Every IMU sample (after the filter's propagation): apply the answers that are due."""
        if not self._pending:
            return
        self._collect()
        lat = int(self.cfg.latency_s * 1e9)
        for kid, t_k in sorted(self._pending.items(), key=lambda kv: kv[1]):
            if t_ns < t_k + lat:
                break
            ans = self._answers.pop(kid, None)
            if ans is None and self.client.connected and self.cfg.wait_s > 0 and not self.link_down:
                w0 = time.monotonic()
                while ans is None and self.client.connected and time.monotonic() - w0 < self.cfg.wait_s:
                    time.sleep(0.001)
                    self._collect()
                    ans = self._answers.pop(kid, None)
                self.stats.waits_s.append(time.monotonic() - w0)
            del self._pending[kid]
            if ans is None:
                self.stats.unanswered += 1
                continue
            self._use(ans, t_k, t_ns)

    def _use(self, ans, t_k: int, now_ns: int) -> None:
        ekf = self.node.ekf
        if not ans.accepted:
            self.stats.refused += 1
            return
        self.stats.accepted += 1
        T_local_body = self._filter_pose(t_k)
        if T_local_body is None:
            return
        if self.T_map_local is None:
            self._fixes.append((T_local_body, ans.T_map_body))
            self.fix_rows.append((t_k * 1e-9, ans.T_map_body, False))
            if len(self._fixes) >= self.cfg.align_fixes:
                self._align(now_ns)
            return
        T_lm = np.eye(4) if self.rebased else np.linalg.inv(self.T_map_local)
        T = T_lm @ ans.T_map_body
        C = np.asarray(ans.cov, float) if ans.cov is not None else np.zeros((6, 6))
        # the ground station's covariance is of (rotation, position) in the map frame: into the
        # filter's (position m, attitude rad in the body frame)
        R_lm = T_lm[:3, :3]
        R_bl = T[:3, :3].T
        Rm = np.zeros((6, 6))
        Rm[:3, :3] = R_lm @ C[3:, 3:] @ R_lm.T
        Rm[3:, 3:] = (R_bl @ R_lm) @ C[:3, :3] @ (R_bl @ R_lm).T
        Rm[:3, 3:] = R_lm @ C[3:, :3] @ (R_bl @ R_lm).T
        Rm[3:, :3] = Rm[:3, 3:].T
        Rm[:3, :3] += np.eye(3) * self.cfg.min_sigma_m ** 2
        Rm[3:, 3:] += np.eye(3) * self.cfg.min_sigma_rad ** 2
        from companion.ekf import UpdateStatus
        st = ekf.update_world_pose(t_k, T[:3, 3], dcm_to_quat(T[:3, :3]), 0.5 * (Rm + Rm.T))
        ok = st is UpdateStatus.ACCEPTED
        self.stats.applied += ok
        self.stats.rejected_by_filter += not ok
        self.fix_rows.append((t_k * 1e-9, ans.T_map_body, ok))

    def _filter_pose(self, t_ns: int) -> np.ndarray | None:
        """The filter's body pose T_local_body at t_ns (its delay buffer)."""
        from common.rotations import quat_to_dcm as dcm
        from companion.ekf import X_P, X_Q
        ekf = self.node.ekf
        x = ekf.state_at(t_ns) if ekf is not None and ekf.initialised else None
        if x is None:
            return None
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = dcm(x[X_Q]), x[X_P]
        return T

    def _align(self, now_ns: int) -> None:
        """T_map_local from the fixes: the rotation about the vertical by the mean heading difference,
        the translation by the mean of the positions through it; refused (and started again) if
        the fixes disagree by more than max_align_spread_m."""
        yaws = [yaw_of(T_m[:3, :3] @ T_l[:3, :3].T) for T_l, T_m in self._fixes]
        psi = math.atan2(np.mean(np.sin(yaws)), np.mean(np.cos(yaws)))
        Rz = rot_z(psi)
        t = np.array([T_m[:3, 3] - Rz @ T_l[:3, 3] for T_l, T_m in self._fixes])
        spread = float(np.linalg.norm(t - t.mean(axis=0), axis=1).max())
        if spread > self.cfg.max_align_spread_m:
            log.warning("ground: %d global poses disagree by %.2f m: aligning again", len(self._fixes), spread)
            self._fixes = self._fixes[1:]
            return
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rz, t.mean(axis=0)
        self.T_map_local = T
        if self.aligned_s is None:
            self.aligned_s = now_ns * 1e-9
        self.stats.alignments += 1
        log.info("ground: local frame in the map: heading %.1f deg, offset %s m", math.degrees(psi),
                 np.round(T[:3, 3], 2).tolist())
        if self.cfg.rebase:
            self.node.rebase(T, now_ns)
            self.rebased = True

    # ------------------------------------------------------------------ out, for the record
    def map_rows(self) -> np.ndarray:
        """(t, p_map, q_map wxyz) of the filter's estimate rows in the map frame (empty before alignment):
        the rows before the rebase taken through it (without rebase, every row through T_map_local)."""
        if self.T_map_local is None:
            return np.zeros((0, 8))
        frames = self.node.world_frames
        if not self.rebased:
            frames = FrameHistory()
            frames.add(math.inf, FrameChange.of_matrix(self.T_map_local))
        rows = self.node.rows
        t = np.array([r.t_s for r in rows], float)
        p = np.array([r.p_ned_m for r in rows], float).reshape(-1, 3)
        q = np.array([r.q_wxyz for r in rows], float).reshape(-1, 4)
        return np.column_stack([t, frames.points(t, p, to="last"), frames.quats(t, q, to="last")])

    def summary(self) -> dict:
        s = self.stats
        w = np.array(s.waits_s) if s.waits_s else np.zeros(1)
        return {"sent": s.sent, "answered": s.answered, "accepted": s.accepted, "refused": s.refused,
                "applied": s.applied, "rejected_by_filter": s.rejected_by_filter, "late": s.late,
                "unanswered": s.unanswered, "aligned": self.T_map_local is not None, "rebased": self.rebased,
                "aligned_s": self.aligned_s,
                "wait_s_max": float(w.max()), "images_sent": s.images_sent, "stereo_pairs_sent": s.stereo_pairs_sent,
                "stereo_unposed": s.stereo_unposed, "link": self.client.summary()}
