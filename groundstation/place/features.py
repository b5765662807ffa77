"""The features place recognition works on: ORB (OpenCV's, free of patents; the paper used SURF).

A keyframe from the companion carries the VO's tracked FAST corners (one per 24 px cell)
described with ORB at the finest level, and extra ORB corners detected over a pyramid for
place recognition (companion/keyframes.py). `extract` gives an image the same mix with the
companion's own Describer and CornerDetector, so that training images, test views and a
keyframe's features are descriptors of one kind.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.vo.features import CornerDetector, Describer


@dataclass(frozen=True)
class FeatureConfig:
    n_orb: int = 1000              # ORB corners over the pyramid (Describer's detector)
    fast_cell_px: int = 24         # the VO's corner grid (companion.vo.odometry.VoConfig.cell_px)
    fast_threshold: int = 12       # ... and its FAST threshold


class Extractor:
    """ORB features of a grey image: (px (M, 2) float32 raw pixels, desc (M, 32) uint8)."""

    def __init__(self, conf: FeatureConfig = FeatureConfig()):
        self.conf = conf
        self.describer = Describer(conf.n_orb)
        self.corners = CornerDetector(conf.fast_cell_px, conf.fast_threshold)

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.corners.detect(image)
        idx, d_vo = self.describer.describe(image, c)
        px_orb, d_orb = self.describer.detect_and_describe(image)
        px = np.vstack([c[idx].astype(np.float32).reshape(-1, 2), px_orb.reshape(-1, 2)])
        desc = np.vstack([d_vo.reshape(-1, 32), d_orb.reshape(-1, 32)])
        return px, desc
