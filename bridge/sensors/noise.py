"""Block-drawn Gaussian noise: one NumPy call per thousand samples instead of one per sample."""
from __future__ import annotations

import numpy as np


class GaussianBlock:
    """Standard normal samples of a fixed width, drawn in blocks from a seeded generator."""

    def __init__(self, rng: np.random.Generator, width: int, block: int = 1024):
        self._rng = rng
        self._width = width
        self._block = block
        self._buf: list = []
        self._i = block

    def next(self) -> list[float]:
        if self._i >= self._block:
            self._buf = self._rng.standard_normal((self._block, self._width)).tolist()
            self._i = 0
        row = self._buf[self._i]
        self._i += 1
        return row
