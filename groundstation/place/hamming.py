"""Hamming distances of 256-bit (ORB) descriptors, as four uint64 words, in numba.

The nearest-two search here replaces OpenCV's BFMatcher.knnMatch for matching: it gives the
same neighbours and distances (first index on ties) in about a quarter of the time on this
machine (1,500 x 1,500 descriptors: 5 ms against 20 ms), without a DMatch object per match.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(inline="always", cache=True)
def popcount64(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (x * np.uint64(0x0101010101010101)) >> np.uint64(56)


@njit(inline="always", cache=True)
def hamming(a, i, b, j):
    """Distance between row i of a and row j of b ((N, 4) uint64 each)."""
    d = 0
    for w in range(4):
        d += popcount64(a[i, w] ^ b[j, w])
    return d


def as_u64(desc: np.ndarray) -> np.ndarray:
    """(N, 32) uint8 -> (N, 4) uint64 view."""
    return np.ascontiguousarray(desc, np.uint8).view(np.uint64).reshape(-1, 4)


@njit(cache=True)
def _knn2(Q, T, mask, use_mask, best, second, arg):
    for i in range(Q.shape[0]):
        b1 = 1 << 30
        b2 = 1 << 30
        a = -1
        for j in range(T.shape[0]):
            if use_mask and not mask[i, j]:
                continue
            d = hamming(Q, i, T, j)
            if d < b1:
                b2 = b1
                b1 = d
                a = j
            elif d < b2:
                b2 = d
        best[i] = b1
        second[i] = b2
        arg[i] = a


def nearest_two(query: np.ndarray, train: np.ndarray, mask: np.ndarray | None = None):
    """For each query descriptor: (index of the nearest train descriptor (-1: none allowed),
    its distance, the second-nearest distance (2**30: none)); `mask` (Q, T) bool restricts
    the pairs searched."""
    n = len(query)
    best = np.empty(n, np.int64)
    second = np.empty(n, np.int64)
    arg = np.empty(n, np.int64)
    m = np.zeros((1, 1), np.bool_) if mask is None else np.ascontiguousarray(mask, np.bool_)
    _knn2(as_u64(query), as_u64(train), m, mask is not None, best, second, arg)
    return arg, best, second
