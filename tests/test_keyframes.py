"""The VO keyframe record (companion/keyframes.py): bytes round trip, the folder, refusals."""
import numpy as np
import pytest

from companion.keyframes import (KeyframeError, KeyframeFolderWriter, KeyframeRecord, read_frame_poses,
                                 read_keyframes)


def record(i=3, n=40, k=10, seed=0, **kw) -> KeyframeRecord:
    rng = np.random.default_rng(seed)
    ids = np.arange(100, 100 + k, dtype=np.int64)
    pid = np.full(n, -1, np.int64)
    pid[:k] = ids
    T = np.eye(4)
    T[:3, 3] = rng.normal(size=3)
    args = dict(vehicle="mav2", id=i, t_ns=1_000_000_000 + i, camera="cam0", T_world_cam=T, cov=np.eye(6) * 1e-4,
                px=rng.uniform(0, 400, (n, 2)).astype(np.float32), desc=rng.integers(0, 256, (n, 32), dtype=np.uint8),
                point_ids=pid, points_id=ids, points_X=rng.normal(size=(k, 3)), prev_id=i - 1,
                R_cam_prev=np.eye(3), gyro_dt_s=0.5, accel_body_mps2=np.array([0.1, 0.0, -9.8]))
    args.update(kw)
    return KeyframeRecord(**args)


def test_bytes_round_trip():
    r = record()
    back = KeyframeRecord.from_bytes(r.to_bytes())
    for f in ("px", "desc", "point_ids", "points_id", "points_X", "T_world_cam", "cov", "R_cam_prev", "accel_body_mps2"):
        np.testing.assert_array_equal(getattr(back, f), getattr(r, f))
    assert (back.vehicle, back.id, back.t_ns, back.prev_id, back.gyro_dt_s) == ("mav2", 3, r.t_ns, 2, 0.5)
    P = back.point_positions()
    np.testing.assert_array_equal(P[:10], r.points_X)
    assert np.isnan(P[10:]).all()


def test_optional_fields_absent():
    r = record(R_cam_prev=None, accel_body_mps2=None, prev_id=-1)
    back = KeyframeRecord.from_bytes(r.to_bytes())
    assert back.R_cam_prev is None and back.accel_body_mps2 is None and back.prev_id == -1


@pytest.mark.parametrize("data, says", [
    (b"not an npz at all", "not a keyframe record"),
    (b"PK\x03\x04broken", "not a keyframe record"),
])
def test_garbage_is_refused_in_one_line(data, says):
    with pytest.raises(KeyframeError) as e:
        KeyframeRecord.from_bytes(data, "kf.npz")
    assert says in str(e.value) and "\n" not in str(e.value)


def test_bad_fields_are_refused():
    with pytest.raises(KeyframeError, match="point ids not sorted"):
        record(points_id=np.array([5, 3] + list(range(102, 110)), np.int64))
    with pytest.raises(KeyframeError, match="names a map point the record does not hold"):
        record(point_ids=np.r_[np.full(1, 999), np.full(39, -1)].astype(np.int64))
    with pytest.raises(KeyframeError, match="shape"):
        record(desc=np.zeros((40, 31), np.uint8))
    T = np.eye(4)
    T[:3, :3] *= 2
    with pytest.raises(KeyframeError, match="not a rigid transform"):
        record(T_world_cam=T)


def test_a_newer_version_is_refused():
    import io
    r = record()
    with np.load(io.BytesIO(r.to_bytes())) as z:
        fields = {k: z[k] for k in z.files}
    fields["version"] = np.int64(99)
    buf = io.BytesIO()
    np.savez(buf, **fields)
    with pytest.raises(KeyframeError, match="version 99"):
        KeyframeRecord.from_bytes(buf.getvalue())


def test_folder_round_trip(tmp_path):
    w = KeyframeFolderWriter(tmp_path / "mav0")
    T = np.eye(4)
    w.write_pose(10, "initialising", None)
    w.write_pose(20, "tracking", T)
    for i in range(3):
        w.write_keyframe(record(i=i + 1, seed=i))
    w.close()
    got = list(read_keyframes(tmp_path / "mav0", vehicle="mav9"))
    assert [r.id for r in got] == [1, 2, 3] and {r.vehicle for r in got} == {"mav9"}
    t, states, poses = read_frame_poses(tmp_path / "mav0")
    assert list(t) == [10, 20] and states == ["initialising", "tracking"]
    assert np.isnan(poses[0]).all() and np.allclose(poses[1], T)
    # a corrupt keyframe file: one line naming it
    (tmp_path / "mav0" / "vo0" / "keyframes" / "2.npz").write_bytes(b"\x00" * 50)
    with pytest.raises(KeyframeError, match="2.npz"):
        list(read_keyframes(tmp_path / "mav0"))
