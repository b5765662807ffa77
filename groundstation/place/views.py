"""Rendered views of a world as keyframes: images through the real renderer and sensor model,
true camera poses, and the depth of each feature (so it has a 3-D point), for training the
vocabulary, for tests and for benchmarks of place recognition and localisation.

Poses here are in the world's NED frame: a keyframe made by `keyframe_from_view` has its true
T_world_cam and its features' true 3-D points, as a perfect VO in a world frame equal to NED
would give.
"""
from __future__ import annotations

import math

import numpy as np

from groundstation.place.features import Extractor


def camera_pose(north_m: float, east_m: float, down_m: float, yaw_rad: float = 0.0,
                tilt_rad: float = 0.0, tilt_axis_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(R_world_cam, p_cam_ned) of a camera at NED (north, east, down) looking down, image up
    along the heading `yaw_rad` (0: north), tilted by `tilt_rad` about the horizontal axis at
    `tilt_axis_rad` from north."""
    z = np.array([0.0, 0.0, 1.0])
    x = np.array([-math.sin(yaw_rad), math.cos(yaw_rad), 0.0])
    R = np.column_stack([x, np.cross(z, x), z])
    if tilt_rad:
        import cv2
        axis = np.array([math.cos(tilt_axis_rad), math.sin(tilt_axis_rad), 0.0]) * tilt_rad
        R = cv2.Rodrigues(axis)[0] @ R
    return R, np.array([north_m, east_m, down_m], float)


class ViewRenderer:
    """Cam0 images of a world through the real renderer and sensor model."""

    def __init__(self, world, noise_seed: int = 0):
        from airframes.firefly import CAM0
        from bridge.camera import CameraModel, HeightFieldRenderer, PinholeRadtan
        self.world = world
        self.spec = CAM0
        self.model = CameraModel(CAM0, HeightFieldRenderer(world), rng=noise_seed, with_depth=False)
        self.intrinsics = PinholeRadtan.from_spec(CAM0)

    def render(self, R_world_cam: np.ndarray, p_cam_ned: np.ndarray) -> np.ndarray:
        """The (H, W) uint8 image of a camera pose (exposure and seeded noise)."""
        return self.render_depth(R_world_cam, p_cam_ned)[0]

    def render_depth(self, R_world_cam: np.ndarray, p_cam_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(image (H, W) uint8, depth along the camera z (H, W) float32 m, inf: no hit)."""
        radiance, depth = self.model.renderer.render_radiance(R_world_cam, p_cam_ned, self.model.rays)
        return self.model.expose(radiance), depth

    def ground_below(self, north_m: float, east_m: float, radius_m: float = 2.0) -> float:
        """Highest height (m, up) within radius_m (square) of a point."""
        w = self.world
        r0 = max(0, int((north_m - radius_m - w.north0_m) / w.m_per_px))
        r1 = max(r0 + 1, int((north_m + radius_m - w.north0_m) / w.m_per_px) + 1)
        c0 = max(0, int((east_m - radius_m - w.east0_m) / w.m_per_px))
        c1 = max(c0 + 1, int((east_m + radius_m - w.east0_m) / w.m_per_px) + 1)
        block = w.height_m[r0:r1, c0:c1]
        return float(block.max()) if block.size else 0.0


def pinhole_camera(spec=None):
    """companion.vo.features.PinholeCamera of cam0 (what undistorts a keyframe's pixels)."""
    from companion.vo.features import PinholeCamera
    if spec is None:
        from airframes.firefly import CAM0 as spec
    return PinholeCamera(spec.width_px, spec.height_px, spec.fx, spec.fy, spec.cx, spec.cy, spec.dist)


def random_poses(view: ViewRenderer, n: int, rng: np.random.Generator, alt_m=(3.0, 15.0),
                 tilt_deg: float = 15.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """n camera poses over the firefighter area (see module doc)."""
    from bridge.worldgen import AREA_SIZE_M, AREA_SW_NED
    out = []
    for _ in range(n):
        north = AREA_SW_NED[0] + rng.uniform(0.0, AREA_SIZE_M[0])
        east = AREA_SW_NED[1] + rng.uniform(0.0, AREA_SIZE_M[1])
        alt = rng.uniform(*alt_m)
        yaw = rng.uniform(0.0, 2 * math.pi)
        tilt = math.radians(tilt_deg) * math.sqrt(rng.uniform())
        axis = rng.uniform(0.0, 2 * math.pi)
        out.append(camera_pose(north, east, -(view.ground_below(north, east) + alt), yaw, tilt, axis))
    return out


def keyframe_from_view(view: ViewRenderer, R_world_cam: np.ndarray, p_cam_ned: np.ndarray, extract: Extractor,
                       camera, *, vehicle: str = "mav1", keyframe_id: int = 0, t_ns: int = 0,
                       max_depth_m: float = 60.0):
    """A companion.keyframes.KeyframeRecord of the view from a pose: its features, and for
    each a 3-D point in NED from the rendered depth at its (rounded) pixel (none where the ray
    missed or the depth changes by more than 5 % within a pixel: on an edge)."""
    from companion.keyframes import KeyframeRecord
    img, depth = view.render_depth(R_world_cam, p_cam_ned)
    px, desc = extract(img)
    h, w = depth.shape
    u = np.clip(np.rint(px[:, 0]).astype(int), 1, w - 2)
    v = np.clip(np.rint(px[:, 1]).astype(int), 1, h - 2)
    z = depth[v, u].astype(np.float64)
    near = np.stack([depth[v + dv, u + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=1)
    with np.errstate(invalid="ignore"):
        flat = (near.max(axis=1) - near.min(axis=1)) < 0.05 * z
    ok = np.isfinite(z) & (z < max_depth_m) & flat
    x = camera.undistort(px[ok])
    X_cam = np.column_stack([x, np.ones(len(x))]) * z[ok, None]
    X = X_cam @ R_world_cam.T + p_cam_ned
    pids = np.full(len(px), -1, np.int64)
    pids[ok] = keyframe_id * 100_000 + np.arange(int(ok.sum()))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_world_cam, p_cam_ned
    return KeyframeRecord(vehicle=vehicle, id=int(keyframe_id), t_ns=int(t_ns), camera="cam0", T_world_cam=T,
                          cov=np.full((6, 6), np.nan), px=px.astype(np.float32), desc=desc, point_ids=pids,
                          points_id=pids[ok], points_X=X, prev_id=-1)


def _share_seen(a, b, camera) -> float:
    X = a.points_X
    if len(X) == 0:
        return 0.0
    T = np.linalg.inv(b.T_world_cam)
    Y = X @ T[:3, :3].T + T[:3, 3]
    front = Y[:, 2] > 0.1
    return float(camera.inside(camera.project_points(Y[front])).sum() / len(X))


def view_overlap(a, b, camera) -> float:
    """How much two keyframes (with true 3-D points, from depth) see of the same ground: the
    smaller of the share of a's points inside b's image and of b's inside a's (a view from much
    higher contains a low one's ground but not the other way round). The ground truth of "the
    same place" for retrieval figures; occlusion is ignored (over this terrain it matters little)."""
    return min(_share_seen(a, b, camera), _share_seen(b, a, camera))
