"""The ground station's sparse mapper: gravity alignment, vehicles placed by their closures, the pose
graph on synthetic teams with known answers, and the map file's refusals."""
import math
import sqlite3

import numpy as np
import pytest

from common.rotations import euler_to_quat, quat_to_dcm, rot_z
from companion.euroc import CameraInfo
from companion.keyframes import KeyframeRecord
from groundstation import mapdb
from groundstation.keyframes import VehicleData
from groundstation.mapping import posegraph
from groundstation.mapping.scale import ScaleTrack, frame_scale

CAM = CameraInfo("cam0", 752, 480, 30.0, (458.0, 457.0, 367.0, 248.0), (0.0, 0.0, 0.0, 0.0),
                 np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0.05], [0, 0, 0, 1.0]]))   # nadir: x right
G = 9.80665


def _T(R, p):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def vehicle(name, body_poses, R_world_vo, s_vo, t_world_vo, rng):
    """A vehicle whose VO world is the world moved by (R_world_vo, t_world_vo) and scaled by 1/s_vo
    (VO units = metres / s_vo); its keyframes carry the true specific force (hover: gravity only)."""
    kfs = []
    T_bc = CAM.T_BS
    for i, T_wb in enumerate(body_poses):
        T_wc = T_wb @ T_bc
        T_vo_c = np.linalg.inv(_T(R_world_vo, t_world_vo)) @ T_wc
        T_vo_c[:3, 3] /= s_vo
        acc = T_wb[:3, :3].T @ np.array([0.0, 0.0, -G])                 # specific force at rest, body FRD
        kfs.append(KeyframeRecord(vehicle=name, id=i, t_ns=int(1e9 * (1 + i)), camera="cam0", T_world_cam=T_vo_c,
                                  cov=np.full((6, 6), np.nan), px=np.zeros((0, 2), np.float32),
                                  desc=np.zeros((0, 32), np.uint8), point_ids=np.zeros(0, np.int64),
                                  points_id=np.zeros(0, np.int64), points_X=np.zeros((0, 3)),
                                  accel_body_mps2=acc + rng.normal(0, 0.01, 3)))
    return VehicleData(name, None, CAM, keyframes=kfs)


def track(n, start, step, yaw0, rng, tilt_deg=3.0):
    out = []
    for i in range(n):
        q = euler_to_quat(math.radians(rng.normal(0, tilt_deg)), math.radians(rng.normal(0, tilt_deg)),
                          yaw0 + 0.05 * i)
        out.append(_T(quat_to_dcm(q), np.asarray(start) + i * np.asarray(step)))
    return out


def test_gravity_rotation_puts_up_on_minus_z_and_forward_on_north():
    rng = np.random.default_rng(1)
    for _ in range(20):
        up = rng.normal(size=3)
        up /= np.linalg.norm(up)
        fwd = rng.normal(size=3)
        R = posegraph.gravity_rotation(up, fwd)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ up, [0, 0, -1], atol=1e-12)
        f = R @ fwd
        assert abs(f[1]) < 1e-12 and f[0] > 0


def _tilted_vo():
    """A VO world tilted 30 deg and turned, so gravity alignment has work to do."""
    return quat_to_dcm(euler_to_quat(math.radians(30), math.radians(-10), 1.0))


def test_initial_map_is_gravity_aligned_and_metric():
    rng = np.random.default_rng(2)
    poses = track(20, (0, 0, -5), (0.7, 0.2, 0.0), 0.3, rng)
    v = vehicle("mav1", poses, _tilted_vo(), 4.0, np.array([1.0, 2.0, -3.0]), rng)
    m = posegraph.initial_map([v], [ScaleTrack.constant(4.0)], [], [0])
    # the map is the world up to a yaw and a shift: heights (down) differences are the world's
    d_map = m.T_map_body(19)[2, 3] - m.T_map_body(0)[2, 3]
    assert d_map == pytest.approx(poses[19][2, 3] - poses[0][2, 3], abs=2e-3)
    dist = np.linalg.norm(m.T_map_body(19)[:3, 3] - m.T_map_body(0)[:3, 3])
    assert dist == pytest.approx(np.linalg.norm(poses[19][:3, 3] - poses[0][:3, 3]), rel=1e-6)
    # tilt of every keyframe as the world's (gravity alignment)
    for g in range(m.n):
        z_map = m.T_map_body(g)[:3, :3][2]
        np.testing.assert_allclose(z_map, poses[g][:3, :3][2], atol=2e-3)


def test_a_closure_places_the_second_vehicle_and_the_graph_removes_drift():
    """Two vehicles with VO worlds of their own (tilted, turned, scaled): one closure between them puts
    the second into the first's frame; closures at the end of a drifting vehicle pull it back."""
    rng = np.random.default_rng(3)
    a = track(30, (0, 0, -6), (0.8, 0.0, 0.0), 0.0, rng)
    b = track(30, (24, -10, -7), (0.0, 0.8, 0.0), 1.5, rng)
    va = vehicle("mav1", a, _tilted_vo(), 3.0, np.array([0.0, 0.0, -6.0]), rng)
    vb = vehicle("mav2", b, rot_z(2.0) @ _tilted_vo(), 5.0, np.array([5.0, -3.0, 1.0]), rng)
    # vehicle b's VO drifts in yaw: rotate its later keyframes a little about its start
    for k, kf in enumerate(vb.keyframes):
        D = _T(rot_z(math.radians(0.1 * k)), np.zeros(3))
        object.__setattr__(kf, "T_world_cam", D @ kf.T_world_cam)
    T_wc = lambda poses, k: poses[k] @ CAM.T_BS
    # closures from the truth: a's keyframe 29 (24, 0) with b's keyframe 0 (24, -10)? not the same ground;
    # take a's 29 and b's 12 (24, -0.4): and a's 15 with b's 25 is not shared... use two true closures
    cl = [posegraph.Closure(29, 30 + 12, np.linalg.inv(T_wc(a, 29)) @ T_wc(b, 12), 80),
          posegraph.Closure(28, 30 + 13, np.linalg.inv(T_wc(a, 28)) @ T_wc(b, 13), 60),
          posegraph.Closure(20, 30 + 29, np.linalg.inv(T_wc(a, 20)) @ T_wc(b, 29), 50)]
    m = posegraph.initial_map([va, vb], [ScaleTrack.constant(3.0), ScaleTrack.constant(5.0)], cl, [0, 30])
    assert set(m.component) == {0}
    # after placement: b's keyframe 12 where a's closure says, relative to a's 29
    rel = np.linalg.inv(m.T_map_cam[29]) @ m.T_map_cam[42]
    np.testing.assert_allclose(rel, cl[0].T_ref_query, atol=1e-9)
    before = np.linalg.norm(m.T_map_cam[59][:3, 3] - (m.T_map_cam[20] @ cl[2].T_ref_query)[:3, 3])
    assert before > 0.3                                              # the yaw drift shows at b's end
    posegraph.optimise_pose_graph(m)
    after = np.linalg.norm(m.T_map_cam[59][:3, 3] - (m.T_map_cam[20] @ cl[2].T_ref_query)[:3, 3])
    assert after < 0.05 * before


def test_a_vehicle_no_closure_joins_is_its_own_component():
    rng = np.random.default_rng(4)
    va = vehicle("mav1", track(10, (0, 0, -5), (0.5, 0, 0), 0, rng), np.eye(3), 1.0, np.zeros(3), rng)
    vb = vehicle("mav2", track(10, (50, 50, -5), (0.5, 0, 0), 0, rng), np.eye(3), 1.0, np.zeros(3), rng)
    m = posegraph.initial_map([va, vb], [ScaleTrack.constant(1.0)] * 2, [], [0, 10])
    assert m.component[0] != m.component[10]
    posegraph.optimise_pose_graph(m)           # both gauges held: solvable


def test_frame_scale_reads_depth_ratios():
    rng = np.random.default_rng(5)
    P = np.column_stack([rng.uniform(-4, 4, 3000), rng.uniform(-3, 3, 3000), rng.uniform(6, 9, 3000)])
    X = P[:200] / 3.7                                                 # VO units: metres / 3.7
    r = frame_scale(X, P, 458.0, 1.0)
    assert len(r) >= 190 and np.median(r) == pytest.approx(3.7, rel=1e-9)


def test_map_file_refusals(tmp_path):
    con = mapdb.create(tmp_path / "map.sqlite")
    con.close()
    mapdb.open_map(tmp_path / "map.sqlite").close()
    other = tmp_path / "other.sqlite"
    c = sqlite3.connect(other)
    c.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT)")
    c.execute("INSERT INTO meta VALUES ('application', 'colmap')")
    c.commit()
    c.close()
    with pytest.raises(mapdb.MapFileError, match="not an sfly-hil map"):
        mapdb.open_map(other)
    (tmp_path / "junk.sqlite").write_bytes(b"this is not a database" * 100)
    with pytest.raises(mapdb.MapFileError, match="not an sfly-hil map"):
        mapdb.open_map(tmp_path / "junk.sqlite")
    with pytest.raises(mapdb.MapFileError, match="no such map file"):
        mapdb.open_map(tmp_path / "absent.sqlite")


# ---------------------------------------------------------------------------------------
# the mapper on a real team recording (tests/conftest.py team_recording), with bad inputs
# ---------------------------------------------------------------------------------------

import json
import shutil
import subprocess

from conftest import ROOT, SFLY, replace_file as _replace, rerun_verify_and_list, shadow as _shadow


def test_team_map_runs_and_says_what_it_skipped(team_map):
    out, r = team_map
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("map: 4 vehicles")
    assert "merged mav1+mav2+mav3" in lines[0] and "not merged (no overlap found): mav4" in lines[0]
    s = json.loads((out / "summary.json").read_text())
    warn = " | ".join(s["warnings"])
    assert "1 stereo frames unreadable" in warn
    assert "1 keyframe images missing or unreadable" in warn
    assert "mav4: cam0 calibration differs from mav1's" in warn
    assert sorted(map(sorted, s["components"])) == [["mav1", "mav2", "mav3"], ["mav4"]]
    assert s["closures"]["between"] >= 2 and s["closures"]["within"] >= 1
    pairs = {tuple(p) for p in s["closures"]["pairs"]}
    assert len(pairs & {("mav1", "mav2"), ("mav1", "mav3"), ("mav2", "mav3")}) >= 2


def test_team_map_keyframes_and_scale_against_the_truth(team_map, team_recording):
    """Every merged vehicle's keyframes (TUM, read by evo) against its ground truth, after one
    similarity for the whole map: metric (scale near 1) and within a few centimetres."""
    from evo.tools import file_interface

    from groundstation.keyframes import load_vehicle
    from groundstation.mapping.truth import true_body_poses, umeyama
    out, r = team_map
    assert r.returncode == 0
    est, true = [], []
    for k in (1, 2, 3):
        traj = file_interface.read_tum_trajectory_file(str(out / "keyframes" / f"mav{k}.tum"))
        v = load_vehicle(team_recording / f"mav{k}")
        assert len(traj.timestamps) == len(v.keyframes)
        t_ns = np.array([kf.t_ns for kf in v.keyframes])
        np.testing.assert_allclose(traj.timestamps, t_ns * 1e-9, atol=1e-6)
        est.append(traj.positions_xyz)
        true.append(true_body_poses(v, t_ns)[:, :3, 3])
    P, Q = np.vstack(est), np.vstack(true)
    R, t, s = umeyama(P, Q)
    e = np.linalg.norm(s * P @ R.T + t - Q, axis=1)
    assert s == pytest.approx(1.0, abs=0.02)
    assert np.sqrt(np.mean(e ** 2)) < 0.10
    tilt = np.degrees(np.arccos(np.clip((R @ [0, 0, 1.0])[2], -1, 1)))
    assert tilt < 1.5                                             # the map frame is gravity-aligned


def test_team_map_height_map_against_the_dem(team_map):
    from bridge.worldgen import firefighter_area
    from groundstation.mapping.heightmap import load_heightmap
    out, r = team_map
    assert r.returncode == 0
    hm = load_heightmap(out)
    meta = json.loads((out / "heightmap.json").read_text())
    assert set(meta) == {"frame", "north0_m", "east0_m", "cell_m", "datum_down_m"} and meta["frame"] == "map"
    h = np.load(out / "heightmap.npy")
    assert h.dtype == np.float32 and np.isnan(h).any() and np.isfinite(h).any()
    # the map frame's origin is mav1's first keyframe: compare in the world via the keyframes' alignment
    from evo.tools import file_interface

    from groundstation.keyframes import load_vehicle
    from groundstation.mapping.truth import true_body_poses, umeyama
    P, Q = [], []
    for k in (1, 2, 3):
        traj = file_interface.read_tum_trajectory_file(str(out / "keyframes" / f"mav{k}.tum"))
        v = load_vehicle(out.parent / "data" / f"mav{k}")
        P.append(traj.positions_xyz)
        Q.append(true_body_poses(v, np.array([kf.t_ns for kf in v.keyframes]))[:, :3, 3])
    R, t, s = umeyama(np.vstack(P), np.vstack(Q))
    world = firefighter_area(1)
    ii, jj = np.nonzero(hm.observed)
    M = np.column_stack([hm.north0_m + hm.cell_m * ii, hm.east0_m + hm.cell_m * jj,
                         hm.datum_down_m - hm.height_m[ii, jj].astype(float)])
    W = s * M @ R.T + t
    err = -W[:, 2] - world.height_at(W[:, 0], W[:, 1])
    assert len(err) * hm.cell_m ** 2 > 150.0                          # the apron around the pads, at least
    assert np.median(np.abs(err)) < 0.05 and np.percentile(np.abs(err), 90) < 0.25


def test_team_map_files_are_readable(team_map):
    import trimesh

    from groundstation import mapdb
    out, r = team_map
    assert r.returncode == 0
    con = mapdb.open_map(out / "map.sqlite")
    n_kf = con.execute("SELECT COUNT(*) FROM keyframes").fetchone()[0]
    n_lm = con.execute("SELECT COUNT(*) FROM landmarks").fetchone()[0]
    n_between = con.execute("SELECT COUNT(*) FROM loop_closures WHERE kind = 'between'").fetchone()[0]
    n_place = con.execute("SELECT COUNT(*) FROM place_images").fetchone()[0]
    assert n_kf > 50 and n_lm > 1000 and n_between >= 2 and n_place == n_kf
    kp, desc, lids = mapdb.read_keyframe_features(con, 1)
    assert len(kp) == len(desc) == len(lids) and (lids > 0).any()
    mesh = trimesh.load(out / "mesh.obj", force="mesh")
    assert len(mesh.faces) > 10_000
    for name in ("fig17_posegraphs.png", "fig18_merged.png", "fig19_heightmap.png", "fig10_top.png",
                 "fig10_side.png", "heightmap.png", "texture.png"):
        assert (out / name).stat().st_size > 10_000, name
    listing = rerun_verify_and_list(out / "map.rrd")
    assert "map/mesh" in listing and "map/landmarks" in listing


def test_a_folder_that_is_not_euroc_is_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    r = subprocess.run(SFLY + ["map", str(tmp_path / "empty"), "--out", str(tmp_path / "m")], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [f"sfly map: error: {tmp_path / 'empty'}: not a EuRoC folder "
                                              "(no mav0/, and no vehicle folders mav*/mav0 in it)"]


def test_a_corrupt_keyframe_file_is_one_line(team_recording, tmp_path):
    data = tmp_path / "data"
    _shadow(team_recording / "mav1", data / "mav1")
    kf = sorted((data / "mav1" / "mav0" / "vo0" / "keyframes").iterdir())[2]
    _replace(kf, b"PK\x03\x04 truncated")
    r = subprocess.run(SFLY + ["map", str(data), "--out", str(tmp_path / "m")], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("sfly map: error: mav1: ") and kf.name in line and "not a keyframe record" in line


def test_keyframes_streamed_one_at_a_time_give_the_offline_closures(team_recording, tmp_path):
    """The mission streams keyframes as they arrive: the same stage, fed one record at a time and
    interleaved across vehicles, finds the same closures as the offline batch."""
    import dataclasses

    from groundstation.keyframes import find_vehicles, load_vehicle
    from groundstation.mapper import Mapper
    from groundstation.mapping.closures import arrival_order
    full = [load_vehicle(f) for f in find_vehicles(team_recording)]
    offline = Mapper(tmp_path / "a")
    for v in full:
        offline.add_vehicle(v)
    offline.index_stored()
    live = Mapper(tmp_path / "b")
    for v in full:
        live.add_vehicle(dataclasses.replace(v, keyframes=[], dropped={}))
    for vi, k in arrival_order(full):
        assert live.add_keyframes(vi, iter([full[vi].keyframes[k]])) == 1
    # a repeated record is a counted drop, not a second keyframe
    assert live.add_keyframes(0, iter([full[0].keyframes[0]])) == 0 and live.vehicles[0].dropped == {"out of order": 1}
    key = lambda cs: [(c.ref, c.query, c.inliers) for c in cs]
    assert key(live.detector.closures) == key(offline.detector.closures) and len(offline.detector.closures) > 3
