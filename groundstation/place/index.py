"""The place-recognition database: an inverted file of visual words in SQLite.

One component used twice: the mapper finds loop closures with it (within one vehicle's
keyframes and between vehicles), the localiser finds the map keyframes a vehicle's current
view may show. Images are added one at a time, as keyframes arrive (a stage takes an iterator
of keyframes: `index_keyframes`), so an offline batch and the live stream run the same code.

Ranking is Nister and Stewenius' (and DBoW2's) L1 score of tf-idf vectors: for L1-normalised
bags of words v, w the score 1 - |v - w|_1 / 2 equals the sum over the words they share of
min(v_i, w_i), accumulated over the query's words' inverted lists. The query runs on an
in-memory copy of the inverted file (compressed rows per word, rebuilt from the database when
it is opened and extended as images are added; numba for the accumulation): a query at 10,000
images takes a few milliseconds. `query_sql` ranks with the same score in plain SQL on the
postings table, as a server database would (and as a check of the in-memory copy).

The database is an SQLite file of its own or tables inside another one (the mapper's
map.sqlite): every table is prefixed `place_`, keys are integers, and the logic uses plain
SQL (no SQLite-only statements) so that a server database can hold the same schema later.

Schema (version 1; `SCHEMA_VERSION`)
------------------------------------
    place_meta(key TEXT PRIMARY KEY, value TEXT NOT NULL)
        format          'sfly-place-index'
        schema_version  '1'
        vocabulary      the vocabulary's digest (16 hex digits): another vocabulary is refused
        n_words, k, depth
        postings        '1' if place_postings is written, '0' if it is left empty

    place_images                     one row per image (keyframe)
        id           INTEGER PRIMARY KEY       image id, 1, 2, ... in the order added
        vehicle      TEXT NOT NULL             the vehicle's data folder name (mav1, ...)
        keyframe_id  INTEGER NOT NULL          the VO's keyframe id; UNIQUE (vehicle, keyframe_id)
        t_ns         INTEGER NOT NULL          simulation time of the keyframe's image
        camera       TEXT NOT NULL             cam0
        p_x, p_y, p_z, q_w, q_x, q_y, q_z  REAL    local pose estimate T_world_cam in the vehicle's
                                               VO world (VO units; Hamilton quaternion)
        pose_cov     BLOB                      36 float64 little-endian, row-major 6x6 covariance of
                                               (rotation, translation) of T_cam_world; NULL unknown
        imu_prev_id  INTEGER NOT NULL          keyframe the gyro rotation links to (-1 none)
        imu_R_prev   BLOB                      9 float64 LE, row-major R_cam_this_cam_prev; NULL none
        imu_dt_s     REAL NOT NULL             time the gyro rotation spans
        accel_x, accel_y, accel_z  REAL        mean specific force around t_ns, body FRD, m/s^2; NULL none
        n_features   INTEGER NOT NULL          features the bag of words was made of
        n_words      INTEGER NOT NULL          distinct words with weight
        bow_words    BLOB NOT NULL             n_words int32 LE, increasing word ids
        bow_weights  BLOB NOT NULL             n_words float32 LE, tf-idf weights, sum 1
    place_images_vehicle_t  INDEX ON place_images (vehicle, t_ns)

    place_postings                   the inverted file: one row per (word, image)
        word_id      INTEGER NOT NULL
        image_id     INTEGER NOT NULL REFERENCES place_images(id)
        weight       REAL NOT NULL             the word's weight in that image's bag of words
    place_postings_word  INDEX ON place_postings (word_id)
"""
from __future__ import annotations

import logging
import math
import sqlite3
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from common.errors import SflyError
from groundstation.place.vocabulary import BowVector, Vocabulary, default_vocabulary

log = logging.getLogger(__name__)

FORMAT = "sfly-place-index"
SCHEMA_VERSION = 1

_SCHEMA = (
    "CREATE TABLE place_meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    """CREATE TABLE place_images (
        id INTEGER PRIMARY KEY,
        vehicle TEXT NOT NULL,
        keyframe_id INTEGER NOT NULL,
        t_ns INTEGER NOT NULL,
        camera TEXT NOT NULL,
        p_x REAL, p_y REAL, p_z REAL, q_w REAL, q_x REAL, q_y REAL, q_z REAL,
        pose_cov BLOB,
        imu_prev_id INTEGER NOT NULL,
        imu_R_prev BLOB,
        imu_dt_s REAL NOT NULL,
        accel_x REAL, accel_y REAL, accel_z REAL,
        n_features INTEGER NOT NULL,
        n_words INTEGER NOT NULL,
        bow_words BLOB NOT NULL,
        bow_weights BLOB NOT NULL,
        UNIQUE (vehicle, keyframe_id))""",
    "CREATE INDEX place_images_vehicle_t ON place_images (vehicle, t_ns)",
    """CREATE TABLE place_postings (
        word_id INTEGER NOT NULL,
        image_id INTEGER NOT NULL REFERENCES place_images(id),
        weight REAL NOT NULL)""",
    "CREATE INDEX place_postings_word ON place_postings (word_id)",
)

_IMAGE_COLUMNS = ("id", "vehicle", "keyframe_id", "t_ns", "camera", "p_x", "p_y", "p_z", "q_w", "q_x", "q_y", "q_z",
                  "pose_cov", "imu_prev_id", "imu_R_prev", "imu_dt_s", "accel_x", "accel_y", "accel_z",
                  "n_features", "n_words", "bow_words", "bow_weights")


class PlaceIndexError(SflyError):
    """A place database that cannot be opened or used (not ours, other version or vocabulary)."""


@dataclass(frozen=True)
class TimeWindow:
    """Images of `vehicle` stamped within [t_from_ns, t_to_ns] (e.g. its recent keyframes)."""
    vehicle: str
    t_from_ns: int
    t_to_ns: int

    @classmethod
    def around(cls, vehicle: str, t_ns: int, half_width_s: float) -> TimeWindow:
        h = int(round(half_width_s * 1e9))
        return cls(vehicle, t_ns - h, t_ns + h)


@dataclass(frozen=True)
class Candidate:
    """One image a query ranked: its id, score (0..1) and what it is."""
    image_id: int
    score: float
    vehicle: str
    keyframe_id: int
    t_ns: int


@dataclass(frozen=True)
class ImageRecord:
    """What the index holds of one image (the metadata the paper names, and its bag of words)."""
    image_id: int
    vehicle: str
    keyframe_id: int
    t_ns: int
    camera: str
    T_world_cam: np.ndarray | None      # (4, 4), VO world
    cov: np.ndarray | None              # (6, 6)
    prev_id: int
    R_cam_prev: np.ndarray | None       # (3, 3)
    gyro_dt_s: float
    accel_body_mps2: np.ndarray | None  # (3,)
    n_features: int
    bow: BowVector


# ---------------------------------------------------------------------------------------
# numba: accumulate the L1 score over inverted lists
# ---------------------------------------------------------------------------------------

@njit(cache=True)
def _accumulate(q_words, q_weights, indptr, post_row, post_w, scores):
    for a in range(q_words.shape[0]):
        w = q_words[a]
        qw = q_weights[a]
        for p in range(indptr[w], indptr[w + 1]):
            v = post_w[p]
            scores[post_row[p]] += v if v < qw else qw


@njit(cache=True)
def _score_sorted(q_words, q_weights, words, weights):
    """Sum of min over the common words of two sorted bags."""
    i = j = 0
    s = 0.0
    while i < q_words.shape[0] and j < words.shape[0]:
        if q_words[i] == words[j]:
            s += min(q_weights[i], weights[j])
            i += 1
            j += 1
        elif q_words[i] < words[j]:
            i += 1
        else:
            j += 1
    return s


def _blob(a: np.ndarray | None, dtype) -> bytes | None:
    return None if a is None else np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()


def _unblob(b: bytes | None, dtype, shape=None) -> np.ndarray | None:
    if b is None:
        return None
    a = np.frombuffer(b, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype)
    return a if shape is None else a.reshape(shape)


def _opt(x) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


# ---------------------------------------------------------------------------------------
# the index
# ---------------------------------------------------------------------------------------

class PlaceIndex:
    """The inverted file: add images (keyframes), rank images by similarity to a query.

    `db` is a path (the file is created if absent) or an open sqlite3 connection (the
    mapper's map.sqlite; the caller keeps owning it). With create=False a database without
    place tables is refused (the localiser loading a map).

    `postings`: whether a new index writes the inverted lists to place_postings (one row per
    word and image: about 50 KB per image on disk, against 12 KB for the rest, and most of the
    time an add takes) besides the bags of words in place_images, which are all the index
    itself reads back. Fixed when the index is created (place_meta 'postings'); without them
    `query_sql` is refused."""

    def __init__(self, db: sqlite3.Connection | str | Path, vocabulary: Vocabulary | None = None,
                 create: bool = True, postings: bool = True):
        self.vocabulary = vocabulary if vocabulary is not None else default_vocabulary()
        self.postings = bool(postings)
        if isinstance(db, sqlite3.Connection):
            self.conn, self._owns, self.name = db, False, "place index"
        else:
            path = Path(db)
            self.name = str(path)
            if not create and not path.is_file():
                raise PlaceIndexError(f"{path}: no such place database")
            try:
                self.conn = sqlite3.connect(str(path))
            except sqlite3.Error as exc:
                raise PlaceIndexError(f"{path}: cannot open ({exc})") from None
            self._owns = True
        try:
            self._open(create)
        except PlaceIndexError:
            self._close_conn()
            raise
        except sqlite3.DatabaseError as exc:
            self._close_conn()
            raise PlaceIndexError(f"{self.name}: not a place database ({exc})") from None
        self._load()

    # --- schema
    def _meta(self) -> dict[str, str] | None:
        try:
            rows = self.conn.execute("SELECT key, value FROM place_meta").fetchall()
        except sqlite3.OperationalError as exc:
            if "no such table" in str(exc):
                return None
            raise
        return dict(rows)

    def _open(self, create: bool) -> None:
        meta = self._meta()
        voc = self.vocabulary
        if meta is None:
            if not create:
                raise PlaceIndexError(f"{self.name}: no place index in it (no place_meta table)")
            try:
                self.conn.execute("SELECT id FROM place_images WHERE 1 = 0")
                raise PlaceIndexError(f"{self.name}: has place_images but no place_meta: not a place index we wrote")
            except sqlite3.OperationalError:
                pass
            with self.conn:
                for stmt in _SCHEMA:
                    self.conn.execute(stmt)
                self.conn.executemany("INSERT INTO place_meta (key, value) VALUES (?, ?)", [
                    ("format", FORMAT), ("schema_version", str(SCHEMA_VERSION)), ("vocabulary", voc.digest),
                    ("n_words", str(voc.n_words)), ("k", str(voc.k)), ("depth", str(voc.depth)),
                    ("postings", "1" if self.postings else "0")])
            return
        if meta.get("format") != FORMAT:
            raise PlaceIndexError(f"{self.name}: place_meta says format {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("schema_version") != str(SCHEMA_VERSION):
            raise PlaceIndexError(f"{self.name}: place index schema version {meta.get('schema_version')}, "
                                  f"this reads {SCHEMA_VERSION}")
        if meta.get("vocabulary") != voc.digest:
            raise PlaceIndexError(f"{self.name}: built with vocabulary {meta.get('vocabulary')}, "
                                  f"this is {voc.digest} ({voc.n_words} words)")
        self.postings = meta.get("postings", "1") == "1"

    def _load(self) -> None:
        """The in-memory copy: per image its id, vehicle, time and bag of words."""
        self._n = 0
        self._ids_a = np.zeros(1024, np.int64)
        self._veh_a = np.zeros(1024, np.int64)
        self._t_a = np.zeros(1024, np.int64)
        self._kf_a = np.zeros(1024, np.int64)
        self._vehicles: dict[str, int] = {}
        self._vehicle_names: list[str] = []
        self._bows: list[BowVector] = []
        rows = self.conn.execute("SELECT id, vehicle, keyframe_id, t_ns, bow_words, bow_weights "
                                 "FROM place_images ORDER BY id").fetchall()
        for image_id, vehicle, kf, t_ns, bw, bv in rows:
            self._remember(int(image_id), vehicle, int(kf), int(t_ns),
                           BowVector(_unblob(bw, np.int32), _unblob(bv, np.float32)))
        self._frozen = 0                  # images [0, _frozen) are in the compressed rows
        self._indptr = np.zeros(self.vocabulary.n_words + 1, np.int64)
        self._post_row = np.zeros(0, np.int32)
        self._post_w = np.zeros(0, np.float32)
        self._rebuild()

    def _remember(self, image_id, vehicle, kf, t_ns, bow):
        n = self._n
        if n == len(self._ids_a):                         # grow by doubling
            for name in ("_ids_a", "_veh_a", "_t_a", "_kf_a"):
                a = getattr(self, name)
                setattr(self, name, np.concatenate([a, np.zeros_like(a)]))
        code = self._vehicles.get(vehicle)
        if code is None:
            code = self._vehicles[vehicle] = len(self._vehicle_names)
            self._vehicle_names.append(vehicle)
        self._ids_a[n], self._veh_a[n], self._t_a[n], self._kf_a[n] = image_id, code, t_ns, kf
        self._bows.append(bow)
        self._n = n + 1

    def _rebuild(self) -> None:
        """Merge the images added since the last rebuild into the compressed rows: the new
        postings of each word go after its old ones (rows stay in order), by vectorised
        scatter, without sorting the old ones again."""
        n, f = self._n, self._frozen
        if n == f:
            return
        W = self.vocabulary.n_words
        new = self._bows[f:]
        words = np.concatenate([b.words for b in new]).astype(np.int64)
        weights = np.concatenate([b.weights for b in new])
        rows = np.repeat(np.arange(f, n, dtype=np.int32), [len(b) for b in new])
        order = np.argsort(words, kind="stable")
        words, weights, rows = words[order], weights[order], rows[order]
        cnt_new = np.bincount(words, minlength=W)
        before = np.concatenate([[0], np.cumsum(cnt_new)])               # new postings of lower words
        old_indptr = self._indptr
        indptr = old_indptr + before
        total = len(self._post_row) + len(words)
        post_row = np.empty(total, np.int32)
        post_w = np.empty(total, np.float32)
        if len(self._post_row):
            word_of_old = np.repeat(np.arange(W, dtype=np.int64), np.diff(old_indptr))
            dst = np.arange(len(self._post_row), dtype=np.int64) + before[word_of_old]
            post_row[dst] = self._post_row
            post_w[dst] = self._post_w
        rank = np.arange(len(words), dtype=np.int64) - before[words]      # rank among the word's new postings
        dst = old_indptr[words + 1] + before[words] + rank
        post_row[dst] = rows
        post_w[dst] = weights
        self._indptr, self._post_row, self._post_w = indptr, post_row, post_w
        self._frozen = n

    # --- adding
    def __len__(self) -> int:
        return self._n

    def add(self, record, bow: BowVector | None = None) -> int:
        """Add one keyframe (a companion.keyframes.KeyframeRecord or anything with its fields);
        its bag of words is computed from its descriptors unless given. Returns its image id.
        Not committed until `commit()` (add_all and index_keyframes commit as they go)."""
        from common.rotations import dcm_to_quat
        if bow is None:
            bow = self.vocabulary.bow(record.desc)
        if len(bow) and (bow.words.min() < 0 or bow.words.max() >= self.vocabulary.n_words):
            raise PlaceIndexError(f"{self.name}: keyframe {record.vehicle}/{record.id}: word ids outside the vocabulary")
        T = np.asarray(record.T_world_cam, float)
        q = dcm_to_quat(T[:3, :3])
        cov = np.asarray(record.cov, float) if record.cov is not None and np.all(np.isfinite(record.cov)) else None
        acc = getattr(record, "accel_body_mps2", None)
        R_prev = getattr(record, "R_cam_prev", None)
        vals = (record.vehicle, int(record.id), int(record.t_ns), record.camera, *map(float, T[:3, 3]), *map(float, q),
                _blob(cov, np.float64), int(getattr(record, "prev_id", -1)), _blob(R_prev, np.float64),
                float(getattr(record, "gyro_dt_s", 0.0)),
                *((None, None, None) if acc is None else map(_opt, acc)),
                int(len(record.desc)), len(bow), _blob(bow.words, np.int32), _blob(bow.weights, np.float32))
        try:
            cur = self.conn.execute(f"INSERT INTO place_images ({', '.join(_IMAGE_COLUMNS[1:])}) "
                                    f"VALUES ({', '.join('?' * (len(_IMAGE_COLUMNS) - 1))})", vals)
        except sqlite3.IntegrityError:
            raise PlaceIndexError(f"{self.name}: keyframe {record.vehicle}/{record.id} is already in the index") from None
        image_id = int(cur.lastrowid)
        if self.postings:
            self.conn.executemany("INSERT INTO place_postings (word_id, image_id, weight) VALUES (?, ?, ?)",
                                  zip(bow.words.tolist(), [image_id] * len(bow), bow.weights.tolist()))
        self._remember(image_id, record.vehicle, int(record.id), int(record.t_ns), bow)
        pending = len(self._bows) - self._frozen
        if pending >= max(64, self._frozen // 16):        # amortised: merged when a sixteenth is new
            self._rebuild()
        return image_id

    def add_all(self, records: Iterable, commit_every: int = 200) -> list[int]:
        ids = [img for img, _, _ in index_keyframes(records, self, commit_every)]
        return ids

    def commit(self) -> None:
        self.conn.commit()

    def close(self) -> None:
        self.commit()
        self._close_conn()

    def _close_conn(self) -> None:
        if self._owns:
            self.conn.close()

    def __enter__(self) -> PlaceIndex:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- querying
    def _mask(self, exclude: Sequence[TimeWindow], exclude_ids: Iterable[int], vehicles: Iterable[str] | None):
        n = self._n
        ids, veh, t = self._ids_a[:n], self._veh_a[:n], self._t_a[:n]
        keep = np.ones(n, bool)
        for win in exclude:
            code = self._vehicles.get(win.vehicle)
            if code is not None:
                keep &= ~((veh == code) & (t >= win.t_from_ns) & (t <= win.t_to_ns))
        ex = np.fromiter(exclude_ids, np.int64)
        if len(ex):
            keep &= ~np.isin(ids, ex)
        if vehicles is not None:
            codes = [self._vehicles[v] for v in vehicles if v in self._vehicles]
            keep &= np.isin(veh, np.array(codes, np.int64))
        return keep

    def scores(self, bow: BowVector) -> np.ndarray:
        """(n_images,) float64 L1 score of every image, in the order added."""
        n = self._n
        s = np.zeros(n, np.float64)
        if n == 0 or len(bow) == 0:
            return s
        qw = np.ascontiguousarray(bow.words, np.int32)
        qv = np.ascontiguousarray(bow.weights, np.float32)
        _accumulate(qw, qv, self._indptr, self._post_row, self._post_w, s)
        for r in range(self._frozen, n):
            b = self._bows[r]
            s[r] = _score_sorted(qw, qv, b.words, b.weights)
        return s

    def query(self, bow: BowVector, top_n: int = 10, *, exclude: Sequence[TimeWindow] = (),
              exclude_ids: Iterable[int] = (), vehicles: Iterable[str] | None = None,
              min_score: float = 0.0) -> list[Candidate]:
        """The top_n images by L1 tf-idf score, best first (ties: lower id first), leaving out
        the images in `exclude` windows or `exclude_ids`, and keeping only `vehicles` if given."""
        if top_n <= 0:
            return []
        s = self.scores(bow)
        keep = self._mask(exclude, exclude_ids, vehicles) & (s > min_score)
        rows = np.flatnonzero(keep)
        if len(rows) > top_n:
            part = np.argpartition(-s[rows], top_n - 1)[:top_n]
            cut = s[rows[part]].min()
            rows = rows[s[rows] >= cut]                   # every image tied with the last one
        rows = rows[np.lexsort((self._ids_a[rows], -s[rows]))][:top_n]
        return [Candidate(int(self._ids_a[r]), float(s[r]), self._vehicle_names[self._veh_a[r]], int(self._kf_a[r]),
                          int(self._t_a[r])) for r in rows]

    def query_sql(self, bow: BowVector, top_n: int = 10) -> list[tuple[int, float]]:
        """(image id, score) of the top_n images ranked in SQL on place_postings (the same
        score as `query`, as a server database would compute it)."""
        if not self.postings:
            raise PlaceIndexError(f"{self.name}: this index keeps no postings (created with postings=False)")
        self.conn.execute("CREATE TEMPORARY TABLE IF NOT EXISTS place_query (word_id INTEGER PRIMARY KEY, weight REAL)")
        self.conn.execute("DELETE FROM place_query")
        self.conn.executemany("INSERT INTO place_query (word_id, weight) VALUES (?, ?)",
                              zip(bow.words.tolist(), bow.weights.tolist()))
        rows = self.conn.execute(
            "SELECT p.image_id, SUM(CASE WHEN p.weight < q.weight THEN p.weight ELSE q.weight END) AS score "
            "FROM place_postings p JOIN place_query q ON q.word_id = p.word_id "
            "GROUP BY p.image_id ORDER BY score DESC, p.image_id LIMIT ?", (int(top_n),)).fetchall()
        return [(int(i), float(s)) for i, s in rows]

    # --- reading back
    def image(self, image_id: int) -> ImageRecord:
        from common.rotations import quat_to_dcm
        row = self.conn.execute(f"SELECT {', '.join(_IMAGE_COLUMNS)} FROM place_images WHERE id = ?",
                                (int(image_id),)).fetchone()
        if row is None:
            raise PlaceIndexError(f"{self.name}: no image {image_id}")
        r = dict(zip(_IMAGE_COLUMNS, row))
        T = None
        if r["q_w"] is not None:
            T = np.eye(4)
            q = np.array([r["q_w"], r["q_x"], r["q_y"], r["q_z"]])
            T[:3, :3] = quat_to_dcm(q / np.linalg.norm(q))
            T[:3, 3] = (r["p_x"], r["p_y"], r["p_z"])
        acc = None if r["accel_x"] is None else np.array([r["accel_x"], r["accel_y"], r["accel_z"]])
        return ImageRecord(int(r["id"]), r["vehicle"], int(r["keyframe_id"]), int(r["t_ns"]), r["camera"], T,
                           _unblob(r["pose_cov"], np.float64, (6, 6)), int(r["imu_prev_id"]),
                           _unblob(r["imu_R_prev"], np.float64, (3, 3)), float(r["imu_dt_s"]), acc,
                           int(r["n_features"]), BowVector(_unblob(r["bow_words"], np.int32),
                                                           _unblob(r["bow_weights"], np.float32)))

    def image_id(self, vehicle: str, keyframe_id: int) -> int | None:
        row = self.conn.execute("SELECT id FROM place_images WHERE vehicle = ? AND keyframe_id = ?",
                                (vehicle, int(keyframe_id))).fetchone()
        return None if row is None else int(row[0])


def index_keyframes(keyframes: Iterable, index: PlaceIndex,
                    commit_every: int = 200) -> Iterator[tuple[int, object, BowVector]]:
    """The indexing stage: adds each keyframe of an iterator (a recorded folder's or the ground
    link's) and yields (image id, keyframe, bag of words) as it goes; commits every
    `commit_every` images and at the end."""
    n = 0
    try:
        for rec in keyframes:
            bow = index.vocabulary.bow(rec.desc)
            image_id = index.add(rec, bow)
            n += 1
            if n % commit_every == 0:
                index.commit()
            yield image_id, rec, bow
    finally:
        index.commit()


def bench(n_images: int = 10_000, n_queries: int = 50, seed: int = 0, vocabulary: Vocabulary | None = None,
          features_per_image: int = 1500, db: str | Path = ":memory:", sql_queries: int = 5,
          postings: bool = True) -> dict:
    """Time adding and querying at `n_images` synthetic images (for `python -m
    groundstation.place.bench`; nothing asserts on time). Each image's words are drawn from the
    vocabulary's own document frequencies (N_w / N = exp(-idf) on the training views), so its
    inverted lists are as long as real images would make them."""
    voc = vocabulary or default_vocabulary()
    rng = np.random.default_rng(seed)
    p = np.exp(-voc.idf.astype(np.float64))
    p /= p.sum()
    idx = PlaceIndex(db, voc, postings=postings)

    class _Rec:                         # the fields add() reads
        camera, T_world_cam, cov, prev_id, R_cam_prev, gyro_dt_s, accel_body_mps2 = (
            "cam0", np.eye(4), None, -1, None, 0.0, None)
        desc = np.zeros((features_per_image, 32), np.uint8)

    bows = []
    t_add = 0.0
    for i in range(n_images):
        bow = voc.bow(words=rng.choice(voc.n_words, size=features_per_image, p=p).astype(np.int32))
        rec = _Rec()
        rec.vehicle, rec.id, rec.t_ns = f"mav{i % 3 + 1}", i, i * 100_000_000
        t0 = time.perf_counter()
        idx.add(rec, bow)
        if (i + 1) % 1000 == 0:
            idx.commit()
        t_add += time.perf_counter() - t0
        bows.append(bow)
    t0 = time.perf_counter()
    idx.commit()
    t_add += time.perf_counter() - t0
    t_add /= n_images
    qs = [bows[int(j)] for j in rng.integers(0, n_images, n_queries)]
    idx.query(qs[0])
    lat = []
    for q in qs:
        t0 = time.perf_counter()
        idx.query(q, 10, exclude=[TimeWindow.around("mav1", 0, 5.0)])
        lat.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    for q in qs[:sql_queries] if postings else ():
        idx.query_sql(q, 10)
    t_sql = (time.perf_counter() - t0) / max(sql_queries, 1) if postings else float("nan")
    n_postings = int(idx.conn.execute("SELECT COUNT(*) FROM place_postings").fetchone()[0])
    words = int(idx.conn.execute("SELECT SUM(n_words) FROM place_images").fetchone()[0])
    idx.close()
    size = Path(db).stat().st_size if str(db) != ":memory:" else float("nan")
    return dict(images=n_images, postings=n_postings, file_mb=size / 1e6, words_per_image=words / n_images, add_ms=t_add * 1e3,
                query_ms_median=float(np.median(lat)) * 1e3, query_ms_p95=float(np.percentile(lat, 95)) * 1e3,
                query_sql_ms=t_sql * 1e3)
