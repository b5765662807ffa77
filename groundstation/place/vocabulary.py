"""A vocabulary tree of binary (ORB) words: hierarchical k-majority in Hamming space.

Nister and Stewenius' vocabulary tree (CVPR 2006) with DBoW2's treatment of binary
descriptors (Galvez-Lopez and Tardos, T-RO 2012): the training descriptors are split into k
clusters (k-means++ seeding, then Lloyd iterations where a cluster's centre is the bitwise
majority of its members: the k-medians of Hamming space), each cluster again into k, down to
`depth` levels. The leaves are the words. A descriptor is quantised by descending from the root
to the nearest child (Hamming distance) at every level: depth * k distances per descriptor.

Weights are tf-idf: a word's idf is ln(N / N_w), N the training images and N_w those with the
word (taken from the training set, as DBoW2 does, so an image's vector does not change as a
database grows: the index is incremental). An image's bag of words is the count of each word
times its idf, L1-normalised (`BowVector`).

There is no well-kept Python library for this (DBoW2/DBoW3/fbow are C++; the PyPI wrappers of
them are unmaintained source builds), so the tree is ours: numpy for the bookkeeping, numba for
the two loops that matter (assignment and majority in training; the descent in quantisation).

File (`Vocabulary.save` / `load`): a NumPy `.npz` (compressed, no pickles):

    format        str    "sfly-place-vocabulary"
    version       int64  FORMAT_VERSION (1)
    descriptor    str    "ORB-256" (32-byte binary descriptors, Hamming distance)
    k, depth      int64  branching factor, levels below the root
    centers       (n_nodes, 32) uint8   node centres; node 0 is the root (no centre, zeros)
    children      (n_nodes, k) int32    child node ids, -1 where a node has fewer (or none: a leaf)
    word          (n_nodes,) int32      word id of a leaf node, -1 for inner nodes
    idf           (n_words,) float32    ln(N / N_w)
    train_info    str    JSON: how it was trained (images, descriptors, seeds, command, seconds)

Words are numbered 0..n_words-1 in breadth-first order of their leaves.
"""
from __future__ import annotations

import functools
import hashlib
import json
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from common.errors import SflyError
from groundstation.place.hamming import as_u64 as _as_u64, hamming as _hamming

FORMAT = "sfly-place-vocabulary"
FORMAT_VERSION = 1
DESCRIPTOR = "ORB-256"
DESC_BYTES = 32
DEFAULT_FILE = Path(__file__).with_name("orb_k10_l5.npz")   # the shipped vocabulary (see train.py)


class VocabularyError(SflyError):
    """A vocabulary that cannot be trained, read or used (file, version, shapes, descriptors)."""


@dataclass(frozen=True)
class BowVector:
    """An image's bag of words: sorted unique word ids and their tf-idf weights (sum 1)."""
    words: np.ndarray          # (W,) int32, increasing
    weights: np.ndarray        # (W,) float32, > 0, L1 norm 1 (empty if no word has weight)

    def __len__(self) -> int:
        return len(self.words)

    def score(self, other: BowVector) -> float:
        """Nister-Stewenius / DBoW2 L1 score 1 - |v - w|_1 / 2, which for L1-normalised vectors
        is the sum over common words of min(v_i, w_i); 1 for the same image, 0 for none in common."""
        common, i, j = np.intersect1d(self.words, other.words, assume_unique=True, return_indices=True)
        return float(np.minimum(self.weights[i], other.weights[j]).sum()) if len(common) else 0.0


# ---------------------------------------------------------------------------------------
# numba kernels (descriptors as 4 uint64: groundstation.place.hamming)
# ---------------------------------------------------------------------------------------

@njit(cache=True)
def _quantise(D, C, children, word, out):
    """Descend the tree for each descriptor (D (M, 4) uint64; C (n_nodes, 4) uint64)."""
    k = children.shape[1]
    for i in range(D.shape[0]):
        node = 0
        while children[node, 0] >= 0:
            best, best_d = children[node, 0], 1 << 30
            for c in range(k):
                ch = children[node, c]
                if ch < 0:
                    break
                d = _hamming(D, i, C, ch)
                if d < best_d:
                    best, best_d = ch, d
            node = best
        out[i] = word[node]


@njit(cache=True)
def _assign(D, C, labels, dist):
    """Nearest centre (first on ties) of each descriptor; returns how many labels changed."""
    changed = 0
    for i in range(D.shape[0]):
        best, best_d = 0, 1 << 30
        for c in range(C.shape[0]):
            d = _hamming(D, i, C, c)
            if d < best_d:
                best, best_d = c, d
        if labels[i] != best:
            changed += 1
        labels[i] = best
        dist[i] = best_d
    return changed


@njit(cache=True)
def _majority(B, labels, k):
    """Bitwise majority (k-medians in Hamming space) of each cluster: B (N, 32) uint8.
    A bit is set where more than half the members have it (ties: 0). Returns (centres, sizes)."""
    counts = np.zeros((k, 256), np.int32)
    sizes = np.zeros(k, np.int64)
    for i in range(B.shape[0]):
        c = labels[i]
        sizes[c] += 1
        for b in range(32):
            v = B[i, b]
            for j in range(8):
                counts[c, b * 8 + j] += (v >> j) & 1
    out = np.zeros((k, 32), np.uint8)
    for c in range(k):
        for b in range(32):
            v = 0
            for j in range(8):
                if 2 * counts[c, b * 8 + j] > sizes[c]:
                    v |= 1 << j
            out[c, b] = v
    return out, sizes


@njit(cache=True)
def _min_dist_update(D, C, c, mind):
    for i in range(D.shape[0]):
        d = _hamming(D, i, C, c)
        if d < mind[i]:
            mind[i] = d


def _check_desc(desc, what: str = "descriptors") -> np.ndarray:
    d = np.asarray(desc)
    if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != DESC_BYTES:
        raise VocabularyError(f"{what}: expected (N, {DESC_BYTES}) uint8 ORB descriptors, got "
                              f"{d.shape} {d.dtype}")
    return np.ascontiguousarray(d)


# ---------------------------------------------------------------------------------------
# k-majority of one node
# ---------------------------------------------------------------------------------------

def _kmajority(B: np.ndarray, k: int, rng: np.random.Generator, max_iter: int) -> list[np.ndarray]:
    """Split descriptors B (N, 32) into at most k clusters; returns each cluster's member
    indices (non-empty clusters, in centre order)."""
    n = len(B)
    D = _as_u64(B)
    # k-means++ seeding (Arthur and Vassilvitskii), with Hamming distances
    centres = np.empty((k, 32), np.uint8)
    centres[0] = B[rng.integers(n)]
    C = _as_u64(centres)
    mind = np.full(n, 1 << 30, np.int64)
    n_c = 1
    for c in range(1, k):
        _min_dist_update(D, C, c - 1, mind)
        w = mind.astype(np.float64) ** 2
        total = w.sum()
        if total <= 0:                        # fewer distinct descriptors than k
            break
        centres[c] = B[int(np.searchsorted(np.cumsum(w), rng.random() * total, side="right"))]
        n_c += 1
    centres = np.ascontiguousarray(centres[:n_c])
    labels = np.full(n, -1, np.int64)
    dist = np.zeros(n, np.int64)
    for it in range(max_iter):
        changed = _assign(D, _as_u64(centres), labels, dist)
        if it and changed == 0:
            break
        centres, sizes = _majority(B, labels, n_c)
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n_c + 1))
    return [order[bounds[c]:bounds[c + 1]] for c in range(n_c) if bounds[c + 1] > bounds[c]]


# ---------------------------------------------------------------------------------------
# the tree
# ---------------------------------------------------------------------------------------

class Vocabulary:
    """A trained vocabulary tree: quantises ORB descriptors into words and weights them."""

    def __init__(self, k: int, depth: int, centers: np.ndarray, children: np.ndarray, word: np.ndarray,
                 idf: np.ndarray, train_info: dict | None = None):
        self.k, self.depth = int(k), int(depth)
        self.centers = np.ascontiguousarray(centers, np.uint8)
        self.children = np.ascontiguousarray(children, np.int32)
        self.word = np.ascontiguousarray(word, np.int32)
        self.idf = np.ascontiguousarray(idf, np.float32)
        self.train_info = dict(train_info or {})
        n = len(self.centers)
        if (self.centers.shape != (n, DESC_BYTES) or self.children.shape != (n, self.k)
                or self.word.shape != (n,) or n < 2):
            raise VocabularyError(f"vocabulary: inconsistent tree ({self.centers.shape} centres, "
                                  f"{self.children.shape} children, {self.word.shape} word ids)")
        leaves = self.children[:, 0] < 0
        if np.any(leaves != (self.word >= 0)) or self.children.max() >= n:
            raise VocabularyError("vocabulary: leaves and word ids disagree")
        self.n_words = int(leaves.sum())
        if self.idf.shape != (self.n_words,) or not np.all(np.isfinite(self.idf)) or np.any(self.idf < 0):
            raise VocabularyError(f"vocabulary: idf has shape {self.idf.shape} for {self.n_words} words "
                                  "or values that are not finite and >= 0")
        if sorted(self.word[leaves].tolist()) != list(range(self.n_words)):
            raise VocabularyError("vocabulary: word ids are not 0..n_words-1")
        self._C = _as_u64(self.centers)

    # --- quantisation
    def words(self, desc: np.ndarray) -> np.ndarray:
        """(M,) int32 word id of each descriptor (M, 32) uint8."""
        d = _check_desc(desc)
        out = np.empty(len(d), np.int32)
        if len(d):
            _quantise(_as_u64(d), self._C, self.children, self.word, out)
        return out

    def bow(self, desc: np.ndarray | None = None, *, words: np.ndarray | None = None) -> BowVector:
        """The tf-idf bag of words of one image's descriptors (or of their words, if known)."""
        w = self.words(desc) if words is None else np.asarray(words, np.int32)
        if len(w) == 0:
            return BowVector(np.zeros(0, np.int32), np.zeros(0, np.float32))
        counts = np.bincount(w, minlength=self.n_words)
        ids = np.flatnonzero(counts).astype(np.int32)
        v = counts[ids] * self.idf[ids].astype(np.float64)
        keep = v > 0
        ids, v = ids[keep], v[keep]
        s = v.sum()
        return BowVector(ids, (v / s).astype(np.float32) if s > 0 else v.astype(np.float32))

    @functools.cached_property
    def digest(self) -> str:
        """16 hex digits identifying this vocabulary (its tree and weights): an index built
        with one vocabulary is refused by another."""
        h = hashlib.sha256()
        for a in (np.int64([self.k, self.depth]), self.centers, self.children, self.word, self.idf):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]

    def __repr__(self) -> str:
        return f"Vocabulary(k={self.k}, depth={self.depth}, words={self.n_words}, digest={self.digest})"

    # --- training
    @classmethod
    def train(cls, descriptors: Sequence[np.ndarray], k: int = 10, depth: int = 4, seed: int = 0,
              max_iter: int = 10, info: dict | None = None) -> Vocabulary:
        """Train on a list of per-image descriptor arrays ((N_i, 32) uint8 each). Deterministic
        in `seed` (one numpy Generator, nodes split in breadth-first order)."""
        if k < 2 or depth < 1:
            raise VocabularyError(f"vocabulary: k = {k} must be >= 2 and depth = {depth} >= 1")
        if not descriptors:
            raise VocabularyError("vocabulary: no training images")
        descs = [_check_desc(d, f"training image {i}") for i, d in enumerate(descriptors)]
        B = np.concatenate(descs)
        if len(B) < k:
            raise VocabularyError(f"vocabulary: {len(B)} training descriptors for k = {k}")
        image_of = np.repeat(np.arange(len(descs)), [len(d) for d in descs])
        rng = np.random.default_rng(seed)
        centers = [np.zeros(DESC_BYTES, np.uint8)]
        children: list[list[int]] = [[]]
        queue = deque([(0, np.arange(len(B)), 0)])          # (node, member indices, level)
        leaf_members: dict[int, np.ndarray] = {}
        while queue:
            node, idx, level = queue.popleft()
            if level == depth or len(idx) <= 1:
                leaf_members[node] = idx
                continue
            sub = B[idx]
            if len(idx) <= k:                               # each distinct descriptor its own child (DBoW2)
                _, first = np.unique(sub, axis=0, return_index=True)
                groups = [np.flatnonzero((sub == sub[f]).all(axis=1)) for f in np.sort(first)]
            else:
                groups = _kmajority(sub, k, rng, max_iter)
            if len(groups) == 1:                            # cannot split (all equal): a leaf
                leaf_members[node] = idx
                continue
            for g in groups:
                members = idx[g]
                child = len(centers)
                centers.append(_majority(B[members], np.zeros(len(members), np.int64), 1)[0][0]
                               if len(members) > 1 else B[members[0]].copy())
                children.append([])
                children[node].append(child)
                queue.append((child, members, level + 1))
        n = len(centers)
        ch = np.full((n, k), -1, np.int32)
        for i, c in enumerate(children):
            ch[i, :len(c)] = c
        word = np.full(n, -1, np.int32)
        leaves = np.flatnonzero(ch[:, 0] < 0)               # breadth-first order = node order
        word[leaves] = np.arange(len(leaves), dtype=np.int32)
        # idf from the training images: ln(N / N_w), N_w the images with at least one
        # descriptor in word w (by where the tree puts them, as queries will be quantised)
        C = np.ascontiguousarray(np.array(centers, np.uint8))
        voc = cls(k, depth, C, ch, word, np.zeros(len(leaves), np.float32))
        w = voc.words(B)
        pairs = np.unique(np.column_stack([w.astype(np.int64), image_of]), axis=0)
        n_w = np.bincount(pairs[:, 0], minlength=len(leaves))
        idf = np.log(len(descs) / np.maximum(n_w, 1)).astype(np.float32)
        meta = dict(images=len(descs), descriptors=int(len(B)), seed=int(seed), max_iter=int(max_iter))
        meta.update(info or {})
        return cls(k, depth, C, ch, word, idf, meta)

    # --- file
    def save(self, path: Path | str) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + ".part")
        with open(tmp, "wb") as f:
            np.savez_compressed(f, format=np.array(FORMAT), version=np.int64(FORMAT_VERSION),
                                descriptor=np.array(DESCRIPTOR), k=np.int64(self.k), depth=np.int64(self.depth),
                                centers=self.centers, children=self.children, word=self.word, idf=self.idf,
                                train_info=np.array(json.dumps(self.train_info, sort_keys=True)))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path | str) -> Vocabulary:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                f = {name: z[name] for name in z.files}
        except FileNotFoundError:
            raise VocabularyError(f"{path}: no such vocabulary file") from None
        except Exception as exc:                           # zipfile, ValueError, OSError: not ours
            raise VocabularyError(f"{path}: not a vocabulary file ({type(exc).__name__}: {exc})") from None
        try:
            if str(f["format"]) != FORMAT:
                raise VocabularyError(f"{path}: format {str(f['format'])!r}, expected {FORMAT!r}")
            if int(f["version"]) != FORMAT_VERSION:
                raise VocabularyError(f"{path}: vocabulary version {int(f['version'])}, this reads {FORMAT_VERSION}")
            if str(f["descriptor"]) != DESCRIPTOR:
                raise VocabularyError(f"{path}: descriptor {str(f['descriptor'])!r}, this reads {DESCRIPTOR!r}")
            info = json.loads(str(f["train_info"]))
            return cls(int(f["k"]), int(f["depth"]), f["centers"], f["children"], f["word"], f["idf"], info)
        except KeyError as exc:
            raise VocabularyError(f"{path}: vocabulary file has no field {exc}") from None
        except VocabularyError as exc:
            msg = str(exc)
            raise VocabularyError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
        except (TypeError, ValueError) as exc:
            raise VocabularyError(f"{path}: {exc}") from None


@functools.lru_cache(maxsize=1)
def default_vocabulary() -> Vocabulary:
    """The vocabulary shipped with the package (trained on other worlds than the test seeds)."""
    return Vocabulary.load(DEFAULT_FILE)


__all__ = ["Vocabulary", "BowVector", "VocabularyError", "default_vocabulary", "DEFAULT_FILE", "FORMAT_VERSION"]
