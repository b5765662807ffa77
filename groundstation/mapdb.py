"""The sparse map in SQLite (`MAP/map.sqlite`), as COLMAP keeps its `database.db`: vehicles
(cameras), keyframes (poses), their features (keypoints and ORB descriptors as blobs, one row
per keyframe), landmarks, the observations that tie them, the loop closures, and the
place-recognition word index (groundstation.place's `place_` tables) in the same file. The
localiser of the next stage loads it; `docs/formats.md` documents the schema.

Every pose is in the map frame (NED, gravity-aligned, metres). Blobs are little-endian raw
arrays: keypoints float32 (n, 2) raw pixels, descriptors uint8 (n, 32), landmark ids int64 (n,)
(-1: none), distortion float64 (4,), T_body_cam float64 (4, 4) row-major.
"""
from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np

from common.errors import SflyError

SCHEMA_VERSION = 1
APPLICATION = "sfly-hil map"

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS vehicles (
    id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, component INTEGER NOT NULL,
    scale_m_per_unit REAL NOT NULL, camera TEXT NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL,
    fx REAL NOT NULL, fy REAL NOT NULL, cx REAL NOT NULL, cy REAL NOT NULL,
    distortion BLOB NOT NULL, T_body_cam BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS keyframes (
    id INTEGER PRIMARY KEY, vehicle_id INTEGER NOT NULL REFERENCES vehicles(id), vo_id INTEGER NOT NULL,
    t_ns INTEGER NOT NULL,
    tx REAL NOT NULL, ty REAL NOT NULL, tz REAL NOT NULL,
    qw REAL NOT NULL, qx REAL NOT NULL, qy REAL NOT NULL, qz REAL NOT NULL);
CREATE TABLE IF NOT EXISTS features (
    keyframe_id INTEGER PRIMARY KEY REFERENCES keyframes(id), rows INTEGER NOT NULL,
    keypoints BLOB NOT NULL, descriptors BLOB NOT NULL, landmark_ids BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS landmarks (
    id INTEGER PRIMARY KEY, x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL, n_obs INTEGER NOT NULL,
    descriptor BLOB);
CREATE TABLE IF NOT EXISTS observations (
    landmark_id INTEGER NOT NULL REFERENCES landmarks(id), keyframe_id INTEGER NOT NULL REFERENCES keyframes(id),
    feature_idx INTEGER NOT NULL, PRIMARY KEY (landmark_id, keyframe_id));
CREATE TABLE IF NOT EXISTS loop_closures (
    id INTEGER PRIMARY KEY, ref_keyframe_id INTEGER NOT NULL REFERENCES keyframes(id),
    query_keyframe_id INTEGER NOT NULL REFERENCES keyframes(id), kind TEXT NOT NULL, inliers INTEGER NOT NULL,
    tx REAL NOT NULL, ty REAL NOT NULL, tz REAL NOT NULL,
    qw REAL NOT NULL, qx REAL NOT NULL, qy REAL NOT NULL, qz REAL NOT NULL);
CREATE INDEX IF NOT EXISTS observations_keyframe ON observations(keyframe_id);
CREATE INDEX IF NOT EXISTS keyframes_vehicle ON keyframes(vehicle_id);
"""


class MapFileError(SflyError):
    """A map file that is not ours, of another schema version, or unreadable."""


def _q(T: np.ndarray) -> tuple[float, ...]:
    from common.rotations import dcm_to_quat
    q = dcm_to_quat(T[:3, :3])
    return (*map(float, T[:3, 3]), *map(float, q))


def create(path: Path | str) -> sqlite3.Connection:
    """A new, empty map file (an existing one is replaced)."""
    path = Path(path)
    if path.exists():
        path.unlink()
    con = sqlite3.connect(path)
    con.executescript(SCHEMA)
    con.executemany("INSERT INTO meta VALUES (?, ?)", [("application", APPLICATION),
                                                       ("schema_version", str(SCHEMA_VERSION)),
                                                       ("frame", "map: NED, gravity-aligned, metres")])
    con.commit()
    return con


def open_map(path: Path | str) -> sqlite3.Connection:
    """An existing map file, checked to be ours and of this schema version."""
    path = Path(path)
    if not path.is_file():
        raise MapFileError(f"{path}: no such map file")
    try:
        # read-only, so one thread may build the reader and another query it (the live ground station)
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, check_same_thread=False)
        meta = dict(con.execute("SELECT key, value FROM meta").fetchall())
    except sqlite3.DatabaseError as exc:
        raise MapFileError(f"{path}: not an sfly-hil map ({exc})") from None
    if meta.get("application") != APPLICATION:
        raise MapFileError(f"{path}: not an sfly-hil map (application {meta.get('application')!r})")
    if meta.get("schema_version") != str(SCHEMA_VERSION):
        raise MapFileError(f"{path}: map schema version {meta.get('schema_version')}, this reads {SCHEMA_VERSION}")
    return con


SPARSE_TABLES = ("loop_closures", "observations", "landmarks", "features", "keyframes", "vehicles")


def write_sparse(con: sqlite3.Connection, m, kind_of) -> dict[int, int]:
    """The SparseMap `m` (after the bundle adjustment) into the file, in place of a sparse map it
    held (a live map is built again as it grows; the place index is kept); returns global keyframe
    index -> keyframes.id. `kind_of(closure)` -> 'within' or 'between'."""
    for table in SPARSE_TABLES:
        con.execute(f"DELETE FROM {table}")
    for vi, v in enumerate(m.vehicles):
        c = v.cam0
        con.execute("INSERT INTO vehicles VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                    (vi + 1, v.name, int(m.component[m.offsets[vi]]), float(np.median(m.scale_m[list(m.indices(vi))])),
                     c.name, c.width, c.height, *map(float, c.intrinsics),
                     np.asarray(c.distortion, "<f8").tobytes(), np.asarray(c.T_BS, "<f8").tobytes()))
    lm_ids = {lm: i + 1 for i, lm in enumerate(sorted(m.landmarks or {}))}
    feat_lm: dict[int, np.ndarray] = {}
    for lm, obs in (m.landmark_obs or {}).items():
        for g, fi in obs:
            arr = feat_lm.setdefault(g, np.full(m.keyframe(g).n_features, -1, np.int64))
            arr[fi] = lm_ids[lm]
    kid = {}
    for g in range(m.n):
        vi = m.vehicle_of(g)
        kf = m.keyframe(g)
        kid[g] = g + 1
        con.execute("INSERT INTO keyframes VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                    (g + 1, vi + 1, kf.id, kf.t_ns, *_q(m.T_map_body(g))))
        lids = feat_lm.get(g, np.full(kf.n_features, -1, np.int64))
        con.execute("INSERT INTO features VALUES (?,?,?,?,?)",
                    (g + 1, kf.n_features, np.asarray(kf.px, "<f4").tobytes(), np.asarray(kf.desc, "u1").tobytes(),
                     lids.astype("<i8").tobytes()))
    for lm, i in lm_ids.items():
        P = m.landmarks[lm]
        g, fi = m.landmark_obs[lm][0]
        desc = m.keyframe(g).desc[fi].tobytes()
        con.execute("INSERT INTO landmarks VALUES (?,?,?,?,?,?)", (i, *map(float, P), len(m.landmark_obs[lm]), desc))
        con.executemany("INSERT INTO observations VALUES (?,?,?)", [(i, g + 1, fi) for g, fi in m.landmark_obs[lm]])
    for n, cl in enumerate(m.closures):
        con.execute("INSERT INTO loop_closures VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
                    (n + 1, cl.ref + 1, cl.query + 1, kind_of(cl), cl.inliers, *_q(cl.T_ref_query)))
    con.commit()
    return kid


def features_from_row(n: int, keypoints: bytes, descriptors: bytes, landmark_ids: bytes):
    """A features row's blobs as (keypoints (n, 2) float32, descriptors (n, 32) uint8, landmark ids (n,) int64)."""
    return (np.frombuffer(keypoints, "<f4").reshape(n, 2), np.frombuffer(descriptors, "u1").reshape(n, 32),
            np.frombuffer(landmark_ids, "<i8").reshape(n))


def read_keyframe_features(con: sqlite3.Connection, keyframe_id: int):
    """(keypoints (n, 2) float32, descriptors (n, 32) uint8, landmark ids (n,) int64) of one keyframe."""
    row = con.execute("SELECT rows, keypoints, descriptors, landmark_ids FROM features WHERE keyframe_id = ?",
                      (keyframe_id,)).fetchone()
    if row is None:
        raise MapFileError(f"map: no keyframe {keyframe_id}")
    return features_from_row(*row)
