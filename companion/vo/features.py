"""Image side of the visual odometry: corners, KLT tracking, undistortion, descriptors.

All OpenCV. Pixel coordinates are the raw (distorted) image's; the geometry works on
ideal normalised coordinates x = (X/Z, Y/Z) obtained with cv2.undistortPoints.
"""
from __future__ import annotations

import cv2
import numpy as np

LK_WIN = (15, 15)
LK_LEVELS = 3
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)   # exact to the corners
LK_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)


class PinholeCamera:
    """Pinhole + radial-tangential camera, from a EuRoC CameraInfo (or figures)."""

    def __init__(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float, dist=(0, 0, 0, 0)):
        self.width, self.height = int(width), int(height)
        self.K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.dist = np.array(dist, dtype=np.float64).reshape(-1)
        self.f = 0.5 * (fx + fy)

    @classmethod
    def from_info(cls, info) -> PinholeCamera:
        fx, fy, cx, cy = info.intrinsics
        return cls(info.width, info.height, fx, fy, cx, cy, info.distortion)

    def undistort(self, px: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> ideal normalised coordinates (N, 2)."""
        if len(px) == 0:
            return np.zeros((0, 2))
        return cv2.undistortPoints(np.asarray(px, np.float64).reshape(-1, 1, 2), self.K, self.dist, None, None, None,
                                   _UNDISTORT_CRITERIA).reshape(-1, 2)

    def project(self, x_norm: np.ndarray) -> np.ndarray:
        """Ideal normalised coordinates (N, 2) -> pixels (N, 2), with distortion."""
        if len(x_norm) == 0:
            return np.zeros((0, 2), np.float32)
        pts = np.column_stack([x_norm, np.ones(len(x_norm))]).astype(np.float64)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2).astype(np.float32)

    def project_points(self, X_cam: np.ndarray) -> np.ndarray:
        """Points in the camera frame (N, 3), z > 0 -> pixels (N, 2)."""
        z = X_cam[:, 2:3]
        return self.project(X_cam[:, :2] / z)

    def inside(self, px: np.ndarray, border: float = 8.0) -> np.ndarray:
        return ((px[:, 0] >= border) & (px[:, 0] < self.width - border)
                & (px[:, 1] >= border) & (px[:, 1] < self.height - border))


class CornerDetector:
    """FAST corners, at most `per_cell` per grid cell (the strongest), outside occupied cells."""

    def __init__(self, cell_px: int = 24, threshold: int = 12, per_cell: int = 1, border: int = 12):
        self.fast = cv2.FastFeatureDetector_create(threshold=threshold, nonmaxSuppression=True)
        self.cell = cell_px
        self.per_cell = per_cell
        self.border = border

    def detect(self, img: np.ndarray, occupied_px: np.ndarray | None = None, max_new: int | None = None) -> np.ndarray:
        h, w = img.shape
        kps = self.fast.detect(img, None)
        if not kps:
            return np.zeros((0, 2), np.float32)
        pts = np.array([k.pt for k in kps], np.float32)
        resp = np.array([k.response for k in kps], np.float32)
        b = self.border
        ok = (pts[:, 0] >= b) & (pts[:, 0] < w - b) & (pts[:, 1] >= b) & (pts[:, 1] < h - b)
        pts, resp = pts[ok], resp[ok]
        ncol = (w + self.cell - 1) // self.cell
        cell = (pts[:, 1] // self.cell).astype(np.int64) * ncol + (pts[:, 0] // self.cell).astype(np.int64)
        if occupied_px is not None and len(occupied_px):
            occ = (occupied_px[:, 1] // self.cell).astype(np.int64) * ncol + (occupied_px[:, 0] // self.cell).astype(np.int64)
            free = ~np.isin(cell, occ)
            pts, resp, cell = pts[free], resp[free], cell[free]
        order = np.lexsort((-resp, cell))            # by cell, strongest first
        cell_sorted = cell[order]
        first = np.ones(len(order), bool)
        first[1:] = cell_sorted[1:] != cell_sorted[:-1]
        if self.per_cell == 1:
            keep = order[first]
        else:
            start = np.maximum.accumulate(np.where(first, np.arange(len(order)), 0))
            keep = order[np.arange(len(order)) - start < self.per_cell]
        keep = keep[np.argsort(-resp[keep])]
        if max_new is not None:
            keep = keep[:max_new]
        return pts[keep]


    def detect_all(self, img: np.ndarray) -> np.ndarray:
        """Every FAST corner (no grid), for searching near predicted positions."""
        kps = self.fast.detect(img, None)
        return np.array([k.pt for k in kps], np.float32).reshape(-1, 2)


def pyramid(img: np.ndarray):
    """What `track` takes for an image. OpenCV 5's Python binding of calcOpticalFlowPyrLK does
    not take a pre-built pyramid (a list), so this is the image; LK builds its pyramids."""
    return img


def track(prev_pyr, next_pyr, pts: np.ndarray, guess: np.ndarray | None = None,
          max_err: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """KLT from prev to next (pyramids from `pyramid`), optionally from a predicted position.
    Returns (new positions (N, 2) float32, ok mask)."""
    if len(pts) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2)
    flags = 0
    p1 = None
    if guess is not None:
        p1 = np.ascontiguousarray(guess, np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, err = cv2.calcOpticalFlowPyrLK(prev_pyr, next_pyr, p0, p1, winSize=LK_WIN, maxLevel=LK_LEVELS,
                                           criteria=LK_CRITERIA, flags=flags, minEigThreshold=1e-3)
    p1 = p1.reshape(-1, 2)
    ok = (st.reshape(-1) == 1) & (err.reshape(-1) < max_err) & np.all(np.isfinite(p1), axis=1)
    return p1, ok


_R_IC = 9                                    # ORB's half patch at patchSize 19
_YY, _XX = np.mgrid[-_R_IC:_R_IC + 1, -_R_IC:_R_IC + 1]
_DISC = (_XX ** 2 + _YY ** 2) <= _R_IC ** 2


def ic_angles(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Intensity-centroid orientation (Rosin; ORB) of a disc around each point, in degrees."""
    h, w = img.shape
    c = np.rint(pts).astype(np.int64)
    c[:, 0] = np.clip(c[:, 0], _R_IC, w - _R_IC - 1)
    c[:, 1] = np.clip(c[:, 1], _R_IC, h - _R_IC - 1)
    rows = c[:, 1, None, None] + _YY[None]
    cols = c[:, 0, None, None] + _XX[None]
    patch = img[rows, cols].astype(np.float32) * _DISC[None]
    m10 = np.einsum("kij,ij->k", patch, _XX.astype(np.float32))
    m01 = np.einsum("kij,ij->k", patch, _YY.astype(np.float32))
    return np.degrees(np.arctan2(m01, m10)) % 360.0


class Describer:
    """ORB descriptors at given points (for relocalisation), and ORB detection on a lost frame."""

    def __init__(self, n_features: int = 600):
        self.orb = cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=4, edgeThreshold=19,
                                  patchSize=19, fastThreshold=10)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def describe(self, img: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices into pts that got a descriptor, descriptors (M, 32) uint8). ORB's compute() on
        given key points keeps their angle, so the intensity-centroid orientation is computed
        here (as ORB's detector does), which makes the descriptors rotation invariant."""
        if len(pts) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
        ang = ic_angles(img, pts)
        kps = [cv2.KeyPoint(float(x), float(y), 19.0, float(a), 0, 0, i) for i, ((x, y), a) in enumerate(zip(pts, ang))]
        kps, desc = self.orb.compute(img, kps)
        if desc is None or not kps:
            return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
        return np.array([k.class_id for k in kps], np.int64), desc

    def detect_and_describe(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kps, desc = self.orb.detectAndCompute(img, None)
        if desc is None or not kps:
            return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
        return np.array([k.pt for k in kps], np.float32), desc

    def match(self, query: np.ndarray, train: np.ndarray, ratio: float = 0.8, max_dist: int = 64) -> np.ndarray:
        """(K, 2) index pairs (query, train) passing Lowe's ratio test."""
        if len(query) < 2 or len(train) < 2:
            return np.zeros((0, 2), np.int64)
        pairs = []
        for m in self.matcher.knnMatch(query, train, k=2):
            if len(m) == 2 and m[0].distance < ratio * m[1].distance and m[0].distance <= max_dist:
                pairs.append((m[0].queryIdx, m[0].trainIdx))
        return np.array(pairs, np.int64).reshape(-1, 2)
