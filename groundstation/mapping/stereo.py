"""Dense stereo per frame: rectify a calibrated pair, match it with OpenCV's semi-global
block matcher, and turn the disparities into 3-D points with the left image's grey values.

Any calibrated pair is taken, as two `companion.euroc.CameraInfo` (pinhole intrinsics,
radial-tangential distortion, T_BS = T_body_camera): the relative pose is
T_right_left = inv(T_BS_right) @ T_BS_left, and OpenCV's `stereoRectify` rotates both cameras
onto a common image plane (alpha = 0: the rectified image holds only valid pixels, at the
scale that keeps the inner rectangle whole). The rectification maps are built once per
calibration (`stereo_rig` keeps them in a small cache keyed by the calibration and the
configuration). The left camera must be the one whose rectified image sees a point further
right (the right camera lies along +x of the left one); a vertical or reversed pair is
rejected with a one-line error.

Matching: `cv2.StereoSGBM` (3-way semi-global matching on Birchfield-Tomasi costs of the
x-gradient images; the 5-path mode gives the same accuracy here at 1.5 times the cost) with
its uniqueness test, its left-right consistency check (disp12MaxDiff) and its speckle
filter; then a sub-pixel refinement of our own (below); then every disparity within
`edge_margin_px` of a jump (a range above `edge_jump_px` in the window: a depth
discontinuity, where block matching fattens the nearer surface) or of a hole is dropped.
Disparities become points with the rectified intrinsics: Z = f b / d, X = (u - cx) Z / f,
Y = (v - cy) Z / f in the rectified left frame, rotated back into the left camera's own frame
(R1 of stereoRectify maps left-camera coordinates into the rectified ones). Points are kept
on a regular pixel grid (`stride_px`, default 3: at most one point per 3 x 3 pixels, about
30,000 of a 752 x 480 frame's 40,000 grid pixels survive) between `min_depth_m` and
`max_depth_m`, each with its grey value and its surface normal (from the gradient of the
smoothed disparity, `normals`). In the map frame (`to_map`, `StereoRig.points`) points on
surfaces steeper than `max_slope_deg` (50) are dropped: walls seen from above put points in
every layer of the columns along them, which a height map can only misread.

Sub-pixel refinement. SGBM's disparities are sixteenth-pixel numbers from a parabola through
the aggregated costs of the best integer disparity and its neighbours; on these images the
semi-global smoothing makes that parabola so narrow that most disparities sit within 0.1 px
of an integer ("pixel locking": measured, a median error of +0.19 px on level ground, 20 cm
of depth at 12 m). `refine_iterations` (3) Lucas-Kanade steps along the epipolar line
remove it: the right image is warped by the current disparity field smoothed over the
window (so each window sees one smooth warp; warping by the raw per-pixel field made the
iterations diverge), and the update that best explains the difference to the left image
over a Gaussian window (`refine_window_px` 11, Gauss-Newton on the sum of squared
differences) is added, at most `refine_max_step_px` per step; a disparity moved by more than
`refine_max_change_px` from SGBM's is dropped as a mismatch. Measured on rendered 752 x 480
frames over the firefighter area: the median error of level ground goes from +0.19 px to
-0.02 px and its median absolute error from 0.19 to 0.09 px at 12 m, 0.20 to 0.06 px at 6 m
(about 0.1 % of the depth at 6 m). What limits it is the renderer, which samples the
orthophoto at one point per pixel: from 8 m up a pixel spans more than a 2 cm texel, so the
two views alias the texture's finest octaves differently.

The stage's one call is `StereoRig.points(left_img, right_img, T_map_cam)` (or
`stereo_rig(left_info, right_info).points(...)`): points, grey values, normals and the
optical centre in the map frame, ready for the occupancy grid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import cv2
import numpy as np

from companion.euroc import CameraInfo
from groundstation.mapping import MappingError

__all__ = ["StereoConfig", "StereoRig", "StereoCloud", "stereo_rig", "to_map", "DEFAULT_STEREO"]


class StereoError(MappingError):
    """A stereo pair that cannot be rectified or matched (model, sizes, geometry, images)."""


_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
          "hh": cv2.STEREO_SGBM_MODE_HH, "hh4": cv2.STEREO_SGBM_MODE_HH4}


@dataclass(frozen=True)
class StereoConfig:
    """Matcher and sampling settings. Tuned on the rendered 752 x 480 monochrome frames with
    their sensor noise (read 1 DN, shot noise at 40 e-/DN) at 4-12 m over the firefighter area."""
    num_disparities: int = 96          # search range, px (multiple of 16): nearest depth f b / (min + num)
    min_disparity: int = 4             # px: farthest depth f b / min (0.3 m, f 360 px: 27 m)
    block_size: int = 5                # SGBM matching window, px (odd)
    p1: int = 8                        # SGBM smoothness penalties per window pixel (P1 = p1 * block^2)
    p2: int = 32                       # (P2 = p2 * block^2): OpenCV's suggested 8 / 32
    uniqueness_ratio: int = 10         # %: the best cost must beat the second best by this margin
    disp12_max_diff_px: int = 1        # left-right consistency: the two maps may differ by this
    speckle_window_px: int = 100       # connected regions smaller than this are dropped ...
    speckle_range_px: int = 2          # ... if their disparity varies by less than this inside
    pre_filter_cap: int = 31           # clip of the x-gradient images SGBM matches
    mode: str = "3way"                 # sgbm (5 paths), 3way (OpenCV's faster 3-way variant), hh (8 paths), hh4
    refine_iterations: int = 3         # Lucas-Kanade sub-pixel steps (0: SGBM's parabola only)
    refine_window_px: int = 11         # Gaussian window of a step (sigma = window / 4)
    refine_max_step_px: float = 0.5    # a step moves a disparity by at most this
    refine_max_change_px: float = 1.0  # a disparity moved further than this from SGBM's is dropped
    edge_margin_px: int = 2            # drop disparities within this many px of a jump or a hole ...
    edge_jump_px: float = 1.0          # ... a jump being a disparity range above this in the window
    normal_sigma_px: float = 3.0       # the disparity is smoothed this much for the normals ...
    normal_step_px: int = 4            # ... whose gradient is a central difference over +-step
    max_slope_deg: float | None = 50.0 # stereo_points keeps surfaces at most this steep (walls go)
    stride_px: int = 3                 # one point per stride x stride rectified pixels
    min_depth_m: float = 0.5
    max_depth_m: float = 30.0

    def __post_init__(self):
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise StereoError(f"stereo: num_disparities = {self.num_disparities} must be a positive multiple of 16")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise StereoError(f"stereo: block_size = {self.block_size} must be odd and >= 1")
        if self.mode not in _MODES:
            raise StereoError(f"stereo: mode {self.mode!r} is not one of {', '.join(_MODES)}")
        if self.stride_px < 1 or self.refine_window_px < 1 or self.refine_window_px % 2 == 0 or self.refine_iterations < 0:
            raise StereoError("stereo: stride_px must be >= 1, refine_window_px odd, refine_iterations >= 0")
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise StereoError(f"stereo: depth range {self.min_depth_m}..{self.max_depth_m} m is empty")


DEFAULT_STEREO = StereoConfig()


@dataclass(frozen=True)
class StereoCloud:
    """One stereo frame's points: in the left camera's frame (OpenCV axes), or in the map
    frame after `to_map` (then `origin_m` is the left optical centre in the map frame, where
    the rays into the occupancy grid start)."""
    points_m: np.ndarray               # (N, 3) float32
    grey: np.ndarray                   # (N,) uint8, the left image's value at each point's pixel
    origin_m: np.ndarray               # (3,) float64, the left optical centre in the same frame
    normals: np.ndarray                # (N, 3) float32, unit surface normals facing the camera
    pixels: np.ndarray                 # (N, 2) float32, (u, v) in the RECTIFIED left image

    def __len__(self) -> int:
        return len(self.points_m)

    def select(self, keep: np.ndarray) -> StereoCloud:
        return StereoCloud(self.points_m[keep], self.grey[keep], self.origin_m, self.normals[keep],
                           self.pixels[keep])


def to_map(cloud: StereoCloud, T_map_cam: np.ndarray, max_slope_deg: float | None = None) -> StereoCloud:
    """The cloud moved from the left camera's frame into the map frame (T_map_cam: the left
    camera's pose in the map frame, 4 x 4; the map frame is NED, so up is -z). With
    `max_slope_deg`, only the points whose surface is at most that steep are kept."""
    T = _pose(T_map_cam, "T_map_cam")
    R = T[:3, :3]
    pts = cloud.points_m.astype(np.float64) @ R.T + T[:3, 3]
    out = StereoCloud(pts.astype(np.float32), cloud.grey, R @ cloud.origin_m + T[:3, 3],
                      (cloud.normals.astype(np.float64) @ R.T).astype(np.float32), cloud.pixels)
    if max_slope_deg is not None:
        out = out.select(-out.normals[:, 2] >= math.cos(math.radians(max_slope_deg)))
    return out


def _pose(T, what: str) -> np.ndarray:
    a = np.asarray(T, dtype=np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise StereoError(f"stereo: {what} must be a finite 4 x 4 matrix, got shape {a.shape}")
    R = a[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise StereoError(f"stereo: {what} is not a rigid transform")
    return a


def _check_camera(c: CameraInfo) -> None:
    if not isinstance(c, CameraInfo):
        raise StereoError(f"stereo: a camera must be a companion.euroc.CameraInfo, got {type(c).__name__}")
    if c.camera_model != "pinhole" or c.distortion_model not in ("radial-tangential", "radtan"):
        raise StereoError(f"stereo: {c.name} is a {c.camera_model}/{c.distortion_model} camera; "
                          "only pinhole radial-tangential is supported")
    if len(c.distortion) not in (4, 5, 8):
        raise StereoError(f"stereo: {c.name} has {len(c.distortion)} distortion coefficients (want k1 k2 p1 p2)")


class StereoRig:
    """A calibrated pair with its rectification maps and its matcher, built once."""

    def __init__(self, left: CameraInfo, right: CameraInfo, config: StereoConfig = DEFAULT_STEREO):
        _check_camera(left)
        _check_camera(right)
        if (left.width, left.height) != (right.width, right.height):
            raise StereoError(f"stereo: {left.name} is {left.width}x{left.height} px but {right.name} is "
                              f"{right.width}x{right.height} px")
        self.left, self.right, self.config = left, right, config
        self.size = (left.width, left.height)
        T_right_left = np.linalg.inv(_pose(right.T_BS, f"{right.name} T_BS")) @ _pose(left.T_BS, f"{left.name} T_BS")
        baseline = float(np.linalg.norm(T_right_left[:3, 3]))
        if baseline < 1e-3:
            raise StereoError(f"stereo: {left.name} and {right.name} share an optical centre (baseline "
                              f"{baseline * 1000:.1f} mm)")
        K1, K2 = left.camera_matrix(), right.camera_matrix()
        D1, D2 = np.array(left.distortion, float), np.array(right.distortion, float)
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, D1, K2, D2, self.size, T_right_left[:3, :3],
                                                    T_right_left[:3, 3].reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY,
                                                    alpha=0.0)
        if abs(P2[1, 3]) > 1e-6 * abs(P2[0, 3]) + 1e-9:
            raise StereoError(f"stereo: {left.name}/{right.name} is a vertical pair after rectification "
                              "(the matcher needs a horizontal baseline)")
        if P2[0, 3] >= 0:
            raise StereoError(f"stereo: {right.name} lies to the left of {left.name} (swap them)")
        self.R1 = R1                                    # left camera -> rectified left
        self.P1, self.P2, self.Q = P1, P2, Q
        self.f_px = float(P1[0, 0])
        self.cx, self.cy = float(P1[0, 2]), float(P1[1, 2])
        self.baseline_m = float(-P2[0, 3] / P2[0, 0])
        self._map_l = cv2.initUndistortRectifyMap(K1, D1, R1, P1, self.size, cv2.CV_16SC2)
        self._map_r = cv2.initUndistortRectifyMap(K2, D2, R2, P2, self.size, cv2.CV_16SC2)
        c = config
        self._sgbm = cv2.StereoSGBM_create(
            minDisparity=c.min_disparity, numDisparities=c.num_disparities, blockSize=c.block_size,
            P1=c.p1 * c.block_size ** 2, P2=c.p2 * c.block_size ** 2, disp12MaxDiff=c.disp12_max_diff_px,
            preFilterCap=c.pre_filter_cap, uniquenessRatio=c.uniqueness_ratio,
            speckleWindowSize=c.speckle_window_px, speckleRange=c.speckle_range_px, mode=_MODES[c.mode])
        s = c.stride_px
        v, u = np.mgrid[s // 2:self.size[1]:s, s // 2:self.size[0]:s]
        self._grid_v, self._grid_u = v.astype(np.intp), u.astype(np.intp)

    # --- stages
    def _image(self, img, cam: CameraInfo) -> np.ndarray:
        a = np.asarray(img)
        if a.ndim == 3 and a.shape[2] == 3:
            a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
        if a.shape != (cam.height, cam.width) or a.dtype != np.uint8:
            raise StereoError(f"stereo: {cam.name} image is {a.shape} {a.dtype}, want ({cam.height}, "
                              f"{cam.width}) uint8")
        return a

    def rectify(self, left_img, right_img) -> tuple[np.ndarray, np.ndarray]:
        """Both images undistorted and rectified (uint8, the calibration's size)."""
        l = self._image(left_img, self.left)
        r = self._image(right_img, self.right)
        rl = cv2.remap(l, *self._map_l, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        rr = cv2.remap(r, *self._map_r, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return rl, rr

    def disparity(self, rect_left: np.ndarray, rect_right: np.ndarray) -> np.ndarray:
        """Disparity (px, float32, NaN where invalid) of the rectified left image."""
        raw = self._sgbm.compute(rect_left, rect_right)
        d = raw.astype(np.float32) * np.float32(1.0 / 16.0)
        d[raw <= (self.config.min_disparity - 1) * 16] = np.nan
        if self.config.refine_iterations:
            d = self._refine(rect_left, rect_right, d)
        m = self.config.edge_margin_px
        if m > 0:
            kernel = np.ones((2 * m + 1, 2 * m + 1), np.uint8)
            valid = np.isfinite(d)
            hi = cv2.dilate(np.where(valid, d, -1e6).astype(np.float32), kernel)
            lo = cv2.erode(np.where(valid, d, 1e6).astype(np.float32), kernel)
            near_hole = cv2.erode(valid.astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE) == 0
            d[(hi - lo > self.config.edge_jump_px) | near_hole] = np.nan
        return d

    def _refine(self, L: np.ndarray, R: np.ndarray, d: np.ndarray) -> np.ndarray:
        c = self.config
        h, w = d.shape
        Lf = L.astype(np.float32)
        Rf = R.astype(np.float32)
        gR = cv2.Sobel(Rf, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)      # central difference d/du
        ok = np.isfinite(d)
        d0 = np.where(ok, d, 0.0).astype(np.float32)
        weight = ok.astype(np.float32)
        u = np.arange(w, dtype=np.float32)[None, :]
        v = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
        k = c.refine_window_px
        window = lambda a: cv2.GaussianBlur(a, (k, k), k / 4.0)
        cover = np.maximum(window(weight), 1e-6)
        cur = d0
        for it in range(c.refine_iterations):
            # the field the right image is warped with is the window mean of the current
            # disparities (valid ones only), so each window sees one smooth warp
            base = window(cur * weight) / cover
            Rw = cv2.remap(Rf, u - base, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            g = cv2.remap(gR, u - base, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            e = Lf - Rw
            # L(u) ~ R(u - d - delta) ~ Rw - g delta  ->  delta = -sum(g e) / sum(g g)
            step = -window(g * e) / np.maximum(window(g * g), 1e-6)
            np.clip(step, -c.refine_max_step_px, c.refine_max_step_px, out=step)
            cur = base + step
        cur[~ok | (np.abs(cur - d0) > c.refine_max_change_px)] = np.nan
        return cur

    def cloud(self, left_img, right_img) -> StereoCloud:
        """The frame's points in the left camera's frame, their grey values, the origin (0)."""
        rl, rr = self.rectify(left_img, right_img)
        return self.cloud_from_disparity(self.disparity(rl, rr), rl)

    def normals(self, disp: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Unit surface normals (N, 3) in the RECTIFIED left frame at pixels (v, u), from the
        disparity's gradient: a plane a X + b Y + c Z = 1 has inverse depth
        1/Z = a x + b y + c in the normalised image coordinates, and d = f B / Z, so its normal
        is (f du, f dv, d - du (u - cx) - dv (v - cy)) with du, dv the disparity's gradient
        per px. The disparity is smoothed first (Gaussian, holes left out); normals face the camera."""
        c = self.config
        ok = np.isfinite(disp)
        s = c.normal_sigma_px
        blur = lambda a: cv2.GaussianBlur(a, (0, 0), s)
        ds = blur(np.where(ok, disp, 0.0).astype(np.float32)) / np.maximum(blur(ok.astype(np.float32)), 1e-6)
        k = c.normal_step_px
        h, w = ds.shape
        up, um = np.minimum(u + k, w - 1), np.maximum(u - k, 0)
        vp, vm = np.minimum(v + k, h - 1), np.maximum(v - k, 0)
        du = (ds[v, up] - ds[v, um]) / (up - um)
        dv = (ds[vp, u] - ds[vm, u]) / (vp - vm)
        d = ds[v, u]
        n = np.stack([self.f_px * du, self.f_px * dv, d - du * (u - self.cx) - dv * (v - self.cy)], axis=1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        n *= -np.sign(n[:, 2:3] + 1e-12)                  # face the camera (towards -z)
        return n

    def cloud_from_disparity(self, disp: np.ndarray, rect_left: np.ndarray) -> StereoCloud:
        c = self.config
        gv, gu = self._grid_v, self._grid_u
        d = disp[gv, gu]
        fb = self.f_px * self.baseline_m
        keep = np.isfinite(d) & (d > fb / c.max_depth_m) & (d < fb / c.min_depth_m)
        d = d[keep].astype(np.float64)
        uu = gu[keep].astype(np.float64)
        vv = gv[keep].astype(np.float64)
        Z = fb / d
        X = (uu - self.cx) * Z / self.f_px
        Y = (vv - self.cy) * Z / self.f_px
        rect = np.stack([X, Y, Z], axis=1)
        pts = rect @ self.R1                            # R1.T @ p for each row: rectified -> left camera
        nrm = self.normals(disp, gv[keep], gu[keep]).astype(np.float64) @ self.R1
        return StereoCloud(points_m=pts.astype(np.float32), grey=rect_left[gv[keep], gu[keep]],
                           origin_m=np.zeros(3), normals=nrm.astype(np.float32),
                           pixels=np.stack([uu, vv], axis=1).astype(np.float32))

    def points(self, left_img, right_img, T_map_cam=None) -> StereoCloud:
        """The stage's one call: the frame's points with their grey values and the optical
        centre, in the map frame when T_map_cam (the LEFT camera's pose) is given, else in
        the left camera's frame; in the map frame surfaces steeper than max_slope_deg go."""
        cloud = self.cloud(left_img, right_img)
        if T_map_cam is None:
            return cloud
        return to_map(cloud, T_map_cam, self.config.max_slope_deg)


_RIGS: dict[tuple, StereoRig] = {}


def _key(c: CameraInfo) -> tuple:
    return (c.width, c.height, c.intrinsics, c.distortion, c.T_BS.tobytes())


def stereo_rig(left: CameraInfo, right: CameraInfo, config: StereoConfig = DEFAULT_STEREO) -> StereoRig:
    """The StereoRig of a calibration, built on first use and kept (up to 8 calibrations)."""
    key = (_key(left), _key(right), tuple(getattr(config, f.name) for f in fields(config)))
    rig = _RIGS.get(key)
    if rig is None:
        if len(_RIGS) >= 8:
            _RIGS.clear()
        rig = _RIGS[key] = StereoRig(left, right, config)
    return rig
