"""Place recognition (groundstation/place): vocabulary, SQLite inverted file, geometric verification.

Real parts: views of generated worlds through the real renderer and sensor model, the shipped
vocabulary, SQLite files on disk. Test worlds are seeds 1..10 (the vocabulary never saw them).
"""
import math
import sqlite3

import numpy as np
import pytest

from companion.keyframes import KeyframeRecord
from groundstation.place.features import Extractor
from groundstation.place.index import PlaceIndex, PlaceIndexError, SCHEMA_VERSION, TimeWindow
from groundstation.place.train import TEST_SEEDS, TrainConfig, main as train_main
from groundstation.place.verify import VerifyConfig, match_descriptors, verify_2d2d, verify_keyframes, verify_pnp
from groundstation.place.views import ViewRenderer, camera_pose, keyframe_from_view, pinhole_camera, view_overlap
from groundstation.place.vocabulary import BowVector, Vocabulary, VocabularyError, default_vocabulary

CAM = pinhole_camera()

pytestmark = pytest.mark.xdist_group("place")  # its module fixtures made once (xdist makes them per worker)


def _rot_deg(Ra, Rb):
    return math.degrees(math.acos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def scene():
    """World 3: a 4 x 4 grid of database views at 8 m over the middle of the area (vehicle
    mav1), three queries of the same places from shifted, turned, tilted views at other heights
    (vehicle mav2), and views of world 7 (a different world)."""
    from bridge.worldgen import firefighter_area
    ex = Extractor()
    view = ViewRenderer(firefighter_area(3), noise_seed=1)
    rng = np.random.default_rng(3)
    db = []
    for n in (4.0, 12.0, 20.0, 28.0):
        for e in (2.0, 9.0, 16.0, 23.0):
            R, p = camera_pose(n, e, -(view.ground_below(n, e) + 8.0), rng.uniform(0, 2 * math.pi))
            db.append(keyframe_from_view(view, R, p, ex, CAM, vehicle="mav1", keyframe_id=len(db),
                                         t_ns=len(db) * 1_000_000_000))
    queries = []
    for target, (dn, de, dz, yaw_deg, tilt_deg) in zip((5, 10, 15), ((1.5, -1.0, 1.5, 70, 8), (-1.0, 1.5, -1.5, -120, 5),
                                                                     (0.8, 0.8, 1.0, 180, 10))):
        n, e, down = db[target].T_world_cam[:3, 3] + (dn, de, dz)          # dz > 0: lower than the target's camera
        R, p = camera_pose(n, e, down, math.radians(yaw_deg), math.radians(tilt_deg), 1.0)
        queries.append((target, keyframe_from_view(view, R, p, ex, CAM, vehicle="mav2", keyframe_id=100 + target,
                                                   t_ns=50_000_000_000)))
    other = ViewRenderer(firefighter_area(7), noise_seed=2)
    foreign = []
    for i, (n, e) in enumerate(((12.0, 9.0), (20.0, 16.0))):
        R, p = camera_pose(n, e, -(other.ground_below(n, e) + 8.0), 0.3)
        foreign.append(keyframe_from_view(other, R, p, ex, CAM, vehicle="mav9", keyframe_id=i))
    return dict(db=db, queries=queries, foreign=foreign)


@pytest.fixture(scope="module")
def filled(scene, tmp_path_factory):
    path = tmp_path_factory.mktemp("place") / "place.sqlite"
    with PlaceIndex(path) as idx:
        ids = idx.add_all(scene["db"])
    return path, ids


# ------------------------------------------------------------------ vocabulary

def test_shipped_vocabulary_is_trained_on_other_worlds():
    voc = default_vocabulary()
    assert voc.k == 10 and voc.depth == 5 and voc.n_words > 50_000
    cfg = voc.train_info["config"]
    assert not set(cfg["seeds"]) & set(TEST_SEEDS)
    assert voc.train_info["images"] >= 500 and voc.train_info["descriptors"] > 500_000
    assert np.all(voc.idf >= 0) and np.isfinite(voc.idf).all()


def test_tiny_training_run_is_deterministic_and_refuses_test_worlds(tmp_path):
    conf = TrainConfig(seeds=(1001,), views_per_seed=2, k=4, depth=2)
    a = train_main(conf, tmp_path / "a.npz")
    b = train_main(conf, tmp_path / "b.npz")
    assert a.digest == b.digest and a.n_words == b.n_words > 8
    assert Vocabulary.load(tmp_path / "a.npz").digest == a.digest
    assert a.train_info["images"] == 2 and a.train_info["descriptors"] > 1000
    with pytest.raises(VocabularyError, match="test seeds"):
        train_main(TrainConfig(seeds=(1001, 4), views_per_seed=1), None)


def test_vocabulary_quantises_weights_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    images = [base[rng.permutation(400)[:150]] for _ in range(20)]
    voc = Vocabulary.train(images, k=5, depth=3, seed=2)
    words = voc.words(base)
    assert words.dtype == np.int32 and words.min() >= 0 and words.max() < voc.n_words
    # a descriptor of the training set with a couple of bits flipped lands in the same word
    flipped = base.copy()
    flipped[:, 0] ^= 0b00000001
    assert np.mean(voc.words(flipped) == words) > 0.9
    bow = voc.bow(images[0])
    assert np.all(np.diff(bow.words) > 0) and abs(bow.weights.sum() - 1) < 1e-5
    assert bow.score(bow) == pytest.approx(1.0, abs=1e-5)
    assert 0 <= bow.score(voc.bow(images[1])) < 1
    voc.save(tmp_path / "v.npz")
    back = Vocabulary.load(tmp_path / "v.npz")
    assert back.digest == voc.digest and np.array_equal(back.words(base), words)
    (tmp_path / "bad.npz").write_bytes(b"not a vocabulary")
    for path in (tmp_path / "bad.npz", tmp_path / "absent.npz"):
        with pytest.raises(VocabularyError) as e:
            Vocabulary.load(path)
        assert "\n" not in str(e.value) and str(path) in str(e.value)
    with pytest.raises(VocabularyError, match="uint8"):
        voc.words(np.zeros((3, 16), np.uint8))


# ------------------------------------------------------------------ index and ranking

def test_the_same_place_from_another_view_ranks_first_and_verifies(scene, filled):
    """Each query is a view near a database view (shifted 1-2 m, turned, tilted, 1-1.5 m
    higher or lower); the database views 7-8 m apart overlap their neighbours, so "the
    same place" is any view that shares at least half as much ground with the query as the
    best one does (true 3-D points); views that share none must rank below."""
    path, ids = filled
    db = scene["db"]
    voc = default_vocabulary()
    with PlaceIndex(path, create=False) as idx:              # reopened from the file
        assert len(idx) == len(db) and ids == list(range(1, len(db) + 1))
        for target, q in scene["queries"]:
            ov = np.array([view_overlap(q, d, CAM) for d in db])
            assert ov[target] > 0.4
            bow = voc.bow(q.desc)
            top = idx.query(bow, 5)
            first = top[0].image_id - 1
            assert ov[first] >= 0.5 * ov.max(), (target, first, np.round(ov, 2))
            assert all(ov[c.image_id - 1] > 0 for c in top[:3])
            assert top[0].vehicle == "mav1" and top[0].keyframe_id == first
            assert [c.score for c in top] == sorted((c.score for c in top), reverse=True)
            # the same ranking in plain SQL on the postings
            sql = idx.query_sql(bow, 5)
            assert [i for i, _ in sql] == [c.image_id for c in top]
            assert np.allclose([s for _, s in sql], [c.score for c in top], atol=1e-5)
            for cand in sorted({first, target}):
                v = verify_keyframes(q, db[cand], CAM)
                assert v.accepted, v.reason
                T_true = np.linalg.inv(q.T_world_cam)
                assert np.linalg.norm(v.T_cam_world[:3, 3] - T_true[:3, 3]) < 0.10
                assert _rot_deg(v.T_cam_world[:3, :3], T_true[:3, :3]) < 0.5
                assert v.n_inliers >= 40 and v.inliers.shape == (v.n_inliers, 2)
                assert np.all(db[cand].point_ids[v.inliers[:, 1]] >= 0)
                assert v.cov is not None and np.all(np.linalg.eigvalsh(v.cov) > 0)
        # the metadata comes back
        rec = idx.image(ids[5])
        assert rec.vehicle == "mav1" and rec.keyframe_id == 5 and rec.t_ns == 5_000_000_000
        assert np.allclose(rec.T_world_cam, db[5].T_world_cam, atol=1e-9)
        assert rec.n_features == len(db[5].desc) and rec.bow.score(voc.bow(db[5].desc)) == pytest.approx(1, abs=1e-5)
        assert idx.image_id("mav1", 5) == ids[5] and idx.image_id("mav1", 999) is None


def test_queries_leave_out_excluded_images(scene, filled):
    path, ids = filled
    voc = default_vocabulary()
    target, q = scene["queries"][0]
    with PlaceIndex(path, create=False) as idx:
        bow = voc.bow(q.desc)
        first = idx.query(bow, 3)[0]
        t = first.t_ns
        after = idx.query(bow, 3, exclude=[TimeWindow.around("mav1", t, 1.5)])   # it and its neighbours in time
        assert all(abs(c.t_ns - t) > 1_500_000_000 for c in after)
        assert idx.query(bow, 3, exclude=[TimeWindow.around("mav2", t, 1.5)])[0] == first   # another vehicle's window
        assert first.image_id not in [c.image_id for c in idx.query(bow, 3, exclude_ids=[first.image_id])]
        assert idx.query(bow, 3, vehicles=["mav2"]) == []
        assert idx.query(BowVector(np.zeros(0, np.int32), np.zeros(0, np.float32))) == []


def test_a_view_of_another_world_is_refused(scene, filled):
    path, _ = filled
    voc = default_vocabulary()
    db = scene["db"]
    with PlaceIndex(path, create=False) as idx:
        for q in scene["foreign"]:
            for c in idx.query(voc.bow(q.desc), 5):
                v = verify_keyframes(q, db[c.image_id - 1], CAM)
                assert not v.accepted and v.n_inliers < 15, v
                assert v.T_cam_world is None or v.reason != "accepted"


def test_non_overlapping_views_are_refused_and_overlapping_ones_verify_2d2d(scene):
    db = scene["db"]
    far = verify_keyframes(db[0], db[15], CAM)               # 24 m x 21 m apart at 8 m: no common ground
    assert not far.accepted and far.n_inliers < 15
    rel = verify_2d2d(db[0].px, db[0].desc, db[15].px, db[15].desc, CAM)
    assert not rel.accepted
    target, q = scene["queries"][1]
    rel = verify_2d2d(q.px, q.desc, db[target].px, db[target].desc, CAM)
    assert rel.accepted, rel.reason
    R_q_c = q.T_world_cam[:3, :3].T @ db[target].T_world_cam[:3, :3]
    assert _rot_deg(rel.R_q_c, R_q_c) < 1.0
    t_true = q.T_world_cam[:3, :3].T @ (db[target].T_world_cam[:3, 3] - q.T_world_cam[:3, 3])
    assert np.degrees(np.arccos(np.clip(rel.t_q_c @ t_true / np.linalg.norm(t_true), -1, 1))) < 5.0


def test_incremental_in_memory_file_scores_as_the_vectors_and_survives_reopening(tmp_path):
    """More images than the first rebuild threshold: the compressed rows plus the pending
    images give exactly the brute-force L1 score of every image, before and after reopening."""
    voc = default_vocabulary()
    rng = np.random.default_rng(1)
    p = np.exp(-voc.idf.astype(np.float64))
    p /= p.sum()

    def rec(i):
        return KeyframeRecord(vehicle=f"mav{i % 2 + 1}", id=i, t_ns=i * 10 ** 8, camera="cam0", T_world_cam=np.eye(4),
                              cov=np.eye(6), px=np.zeros((0, 2), np.float32), desc=np.zeros((0, 32), np.uint8),
                              point_ids=np.zeros(0, np.int64), points_id=np.zeros(0, np.int64),
                              points_X=np.zeros((0, 3)), prev_id=i - 1, R_cam_prev=np.eye(3), gyro_dt_s=0.1,
                              accel_body_mps2=np.array([0.0, 0.0, -9.81]))

    bows = [voc.bow(words=rng.choice(voc.n_words, 300, p=p).astype(np.int32)) for _ in range(300)]
    path = tmp_path / "p.sqlite"
    idx = PlaceIndex(path)
    for i, b in enumerate(bows):
        idx.add(rec(i), b)
    q = bows[7]
    brute = np.array([q.score(b) for b in bows])
    assert np.allclose(idx.scores(q), brute, atol=1e-5)
    assert idx.query(q, 1)[0].image_id == 8
    with pytest.raises(PlaceIndexError, match="already in the index"):
        idx.add(rec(3), bows[3])
    idx.close()
    with PlaceIndex(path, create=False) as again:
        assert np.allclose(again.scores(q), brute, atol=1e-5)
        assert [i for i, _ in again.query_sql(q, 3)] == [c.image_id for c in again.query(q, 3)]
        r = again.image(4)
        assert r.prev_id == 2 and np.allclose(r.R_cam_prev, np.eye(3)) and np.allclose(r.cov, np.eye(6))
        assert np.allclose(r.accel_body_mps2, [0, 0, -9.81]) and r.gyro_dt_s == pytest.approx(0.1)
    # without the postings table the index ranks the same (it reads only the bags of words)
    lean = tmp_path / "lean.sqlite"
    with PlaceIndex(lean, postings=False) as idx:
        for i, b in enumerate(bows):
            idx.add(rec(i), b)
    with PlaceIndex(lean, create=False) as idx:
        assert not idx.postings and np.allclose(idx.scores(q), brute, atol=1e-5)
        assert idx.conn.execute("SELECT COUNT(*) FROM place_postings").fetchone()[0] == 0
        with pytest.raises(PlaceIndexError, match="no postings"):
            idx.query_sql(q)
    assert lean.stat().st_size < 0.5 * path.stat().st_size


# ------------------------------------------------------------------ the database file

def test_files_that_are_not_ours_give_one_line_errors(tmp_path):
    voc = default_vocabulary()

    def one_line(path_or_conn, **kw):
        with pytest.raises(PlaceIndexError) as e:
            PlaceIndex(path_or_conn, voc, **kw)
        assert "\n" not in str(e.value)
        return str(e.value)

    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"this is not a database, it is text" * 100)
    assert "not a place database" in one_line(junk)
    assert "no such place database" in one_line(tmp_path / "absent.sqlite", create=False)
    # another program's SQLite database: refused when a map is expected, extended when asked
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as c:
        c.execute("CREATE TABLE keyframes (id INTEGER PRIMARY KEY, name TEXT)")
    assert "no place index" in one_line(other, create=False)
    # a place index of another schema version
    newer = tmp_path / "newer.sqlite"
    PlaceIndex(newer, voc).close()
    with sqlite3.connect(newer) as c:
        c.execute("UPDATE place_meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION + 1),))
    assert f"schema version {SCHEMA_VERSION + 1}, this reads {SCHEMA_VERSION}" in one_line(newer)
    # built with another vocabulary
    small = Vocabulary.train([np.random.default_rng(0).integers(0, 256, (200, 32), dtype=np.uint8)], k=4, depth=2)
    built = tmp_path / "built.sqlite"
    PlaceIndex(built, small).close()
    assert "built with vocabulary" in one_line(built)


def test_the_index_lives_inside_another_database(scene):
    """The mapper's map.sqlite holds its own tables; the index adds only place_ tables and
    leaves the connection open for its owner."""
    conn = sqlite3.connect(":memory:")
    conn.execute("CREATE TABLE keyframes (id INTEGER PRIMARY KEY, vehicle TEXT)")
    conn.execute("INSERT INTO keyframes (vehicle) VALUES ('mav1')")
    idx = PlaceIndex(conn)
    idx.add(scene["db"][0])
    idx.close()
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert tables == {"keyframes", "place_meta", "place_images", "place_postings"}
    assert conn.execute("SELECT COUNT(*) FROM keyframes").fetchone()[0] == 1
    assert len(PlaceIndex(conn, create=False)) == 1


# ------------------------------------------------------------------ P3P verification

def _synthetic_pair(rng, n_in: int, n_out: int, noise_px: float = 0.0):
    """A candidate with 3-D points over rough ground, a query camera 2 m off and turned 40 deg,
    n_in true matches (descriptors with a few bits flipped) and n_out outliers (a descriptor of
    the candidate at a random pixel)."""
    n = n_in + n_out
    X = np.column_stack([rng.uniform(-6, 6, n), rng.uniform(-4, 4, n), rng.uniform(7.0, 9.0, n)])
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    import cv2
    R_cw = cv2.Rodrigues(np.array([0.05, -0.08, math.radians(40)]))[0]
    t_cw = np.array([1.2, -1.5, 0.6])
    Y = X @ R_cw.T + t_cw
    px = CAM.project_points(Y).astype(np.float64) + rng.normal(0, noise_px, (n, 2))
    out = rng.permutation(n)[:n_out]
    px[out] = np.column_stack([rng.uniform(0, CAM.width, n_out), rng.uniform(0, CAM.height, n_out)])
    qdesc = desc.copy()
    flip = rng.integers(0, 32, (n, 3))
    for k in range(3):
        qdesc[np.arange(n), flip[:, k]] ^= np.uint8(1 << k)
    order = rng.permutation(n)                   # the query's features in another order
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_cw, t_cw
    inlier = np.ones(n, bool)
    inlier[out] = False
    return dict(px=px[order], qdesc=qdesc[order], desc=desc, X=X, T=T, inlier_of_query=inlier[order], order=order)


def test_p3p_recovers_a_known_pose_with_half_the_matches_outliers():
    rng = np.random.default_rng(5)
    s = _synthetic_pair(rng, 150, 150, noise_px=0.3)
    v = verify_pnp(s["px"], s["qdesc"], s["desc"], s["X"], CAM)
    assert v.accepted, v.reason
    assert v.n_matches == 300
    assert np.linalg.norm(v.T_cam_world[:3, 3] - s["T"][:3, 3]) < 0.01
    assert _rot_deg(v.T_cam_world[:3, :3], s["T"][:3, :3]) < 0.05
    found = set(v.inliers[:, 0].tolist())
    truth = set(np.flatnonzero(s["inlier_of_query"]).tolist())
    assert len(found & truth) >= 0.97 * len(truth) and len(found - truth) <= 3
    assert np.all(s["order"][v.inliers[:, 0]] == v.inliers[:, 1])        # each inlier pairs a point with its own view
    assert v.rms_px < 1.0 and np.sqrt(np.trace(v.cov[3:, 3:])) < 0.01
    # the same again: deterministic
    w = verify_pnp(s["px"], s["qdesc"], s["desc"], s["X"], CAM)
    assert np.array_equal(w.T_cam_world, v.T_cam_world) and np.array_equal(w.inliers, v.inliers)


def test_a_rotation_prior_removes_most_outliers_before_ransac_and_a_wrong_one_refuses():
    import cv2
    rng = np.random.default_rng(6)
    s = _synthetic_pair(rng, 40, 260, noise_px=0.3)                       # 87 % outliers
    R_true = s["T"][:3, :3]
    R_prior = cv2.Rodrigues(np.radians([1.5, -1.0, 2.0]))[0] @ R_true    # about 2.7 deg off
    conf = VerifyConfig(min_inliers=25)
    v = verify_pnp(s["px"], s["qdesc"], s["desc"], s["X"], CAM, conf, R_cam_world_prior=R_prior)
    assert v.accepted, v.reason
    assert v.n_matches < 100                    # of 300 matches the prior kept the consistent few
    assert np.linalg.norm(v.T_cam_world[:3, 3] - s["T"][:3, 3]) < 0.05      # 40 points, 0.3 px noise
    assert _rot_deg(v.T_cam_world[:3, :3], R_true) < 0.2
    wrong = cv2.Rodrigues(np.radians([0.0, 0.0, 30.0]))[0] @ R_true
    assert not verify_pnp(s["px"], s["qdesc"], s["desc"], s["X"], CAM, conf, R_cam_world_prior=wrong).accepted


def test_a_predicted_pose_guides_matching(scene):
    import cv2
    target, q = scene["queries"][0]
    cand = scene["db"][target]
    T_true = np.linalg.inv(q.T_world_cam)
    T_pred = T_true.copy()
    T_pred[:3, :3] = cv2.Rodrigues(np.radians([1.0, -1.0, 1.5]))[0] @ T_true[:3, :3]
    T_pred[:3, 3] += (0.15, -0.1, 0.1)
    free = verify_keyframes(q, cand, CAM)
    v = verify_pnp(q.px, q.desc, cand.desc, cand.point_positions(), CAM, T_cam_world_prior=T_pred)
    assert v.accepted, v.reason
    assert v.n_inliers >= free.n_inliers and v.inlier_ratio > free.inlier_ratio
    assert np.linalg.norm(v.T_cam_world[:3, 3] - T_true[:3, 3]) < 0.10
    far = T_true.copy()
    far[:3, 3] += far[:3, :3] @ np.array([6.0, 0.0, 0.0])            # predicted 6 m off: nothing where expected
    assert not verify_pnp(q.px, q.desc, cand.desc, cand.point_positions(), CAM, T_cam_world_prior=far).accepted


def test_matching_is_one_to_one_and_ratio_tested():
    rng = np.random.default_rng(2)
    train = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    query = np.vstack([train[:20], train[:5]])              # five train descriptors asked for twice
    m = match_descriptors(query, train)
    assert len(m) == 20 and len(np.unique(m[:, 1])) == 20 and np.all(m[:, 0] == m[:, 1])
    twins = np.vstack([train[:1], train[:1]])                # two equal train descriptors: ambiguous, refused
    assert len(match_descriptors(train[:1], twins)) == 0
