"""Global localisation (groundstation/localiser.py) against the mapper's map of the short team
survey (tests/conftest.py team_map): views of the mapped ground through the real renderer and
sensor model localised in the world frame, a vehicle with an unknown offset and VO scale brought
into the map's frame, refusal over unmapped ground and another world, `sfly localise`, the
ground station over a real TCP link, and the bad inputs."""
import math
import subprocess

import numpy as np
import pytest

from common.rotations import rot_z
from conftest import ROOT, SFLY
from groundstation.localiser import Localiser, LocaliserError, umeyama
from groundstation.mapping.truth import map_to_world, relative_error, to_world
from groundstation.place.features import Extractor
from groundstation.place.views import ViewRenderer, camera_pose, keyframe_from_view, pinhole_camera

CAM = pinhole_camera()


def _T(R, p):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


@pytest.fixture(scope="module")
def mapped(team_map, team_recording):
    """(map folder, (R, t, s) taking map coordinates to the world's, T_body_cam0, world renderer)."""
    from bridge.worldgen import firefighter_area
    from groundstation.keyframes import load_vehicle
    out, r = team_map
    assert r.returncode == 0, r.stderr[-2000:]
    T_bc = load_vehicle(team_recording / "mav1").T_body_cam0
    return out, map_to_world(out, team_recording), T_bc, ViewRenderer(firefighter_area(1), noise_seed=5)


def view(renderer, n, e, alt, yaw_deg, T_bc, i, vehicle, tilt_deg=0.0, ex=Extractor()):
    R, p = camera_pose(n, e, -(renderer.ground_below(n, e) + alt), math.radians(yaw_deg), math.radians(tilt_deg), 0.7)
    rec = keyframe_from_view(renderer, R, p, ex, CAM, vehicle=vehicle, keyframe_id=i, t_ns=(i + 1) * 10**9)
    return rec, _T(R, p) @ np.linalg.inv(T_bc)          # the record (VO world = NED) and the true body pose


def test_views_of_the_mapped_ground_localise_in_the_world_frame(mapped):
    out, align, T_bc, rnd = mapped
    rng = np.random.default_rng(4)
    errs, refused = [], 0
    with Localiser(out) as loc:
        assert loc.map.left_out == ["mav4"]                         # the other world's vehicle: its own frame
        for i in range(16):
            n, e = rng.uniform(-1.0, 7.0), rng.uniform(-1.0, 8.0)        # over the apron the team mapped
            rec, T_true = view(rnd, n, e, rng.uniform(4.0, 6.5), rng.uniform(0, 360), T_bc, i, f"q{i}",
                               tilt_deg=rng.uniform(0, 8))
            res = loc.localise(rec, CAM, T_bc)
            if not res.accepted:
                refused += 1
                continue
            errs.append(relative_error(to_world(align, res.T_map_body), T_true))
            assert res.cov is not None and np.all(np.linalg.eigvalsh(res.cov) > 0)
    errs = np.array(errs)
    assert refused <= 3, f"{refused} of 16 refused"
    assert errs[:, 0].max() < 0.25 and np.sqrt(np.mean(errs[:, 0] ** 2)) < 0.10, errs
    assert errs[:, 1].max() < 1.5


def test_a_vehicle_at_an_unknown_offset_is_brought_into_the_map_frame(mapped):
    """A vehicle whose VO world is turned 70 deg, moved and scaled (VO units = metres / 2.5): after
    its first localisations the ground station holds its VO-to-map similarity, predicts its next
    pose from its VO pose alone, and that prediction is right in the world frame."""
    out, align, T_bc, rnd = mapped
    T_vo_world = _T(rot_z(math.radians(70)), (30.0, -12.0, 4.0))
    s_vo = 2.5

    def into_vo(rec):
        import dataclasses
        T = T_vo_world @ rec.T_world_cam
        T[:3, 3] /= s_vo
        X = (rec.points_X @ T_vo_world[:3, :3].T + T_vo_world[:3, 3]) / s_vo
        return dataclasses.replace(rec, T_world_cam=T, points_X=X)

    with Localiser(out) as loc:
        accepted = 0
        for i in range(8):
            rec, T_true = view(rnd, 0.5 + 0.8 * i, 1.0 + 0.6 * i, 5.0, 30 + 4 * i, T_bc, i, "mav7")
            res = loc.localise(into_vo(rec), CAM, T_bc)
            accepted += res.accepted
        assert accepted >= 6
        tr = loc.track("mav7")
        assert tr.S is not None
        s = np.cbrt(np.linalg.det(tr.S[:3, :3]))
        assert abs(s * align[2] - s_vo) < 0.05 * s_vo                # the VO scale's correction
        rec, T_true = view(rnd, 6.0, 5.5, 5.5, 70, T_bc, 9, "mav7")
        T_map_cam = tr.predict(into_vo(rec).T_world_cam)
        dp, da = relative_error(to_world(align, T_map_cam @ np.linalg.inv(T_bc)), T_true)
        assert dp < 0.2 and da < 1.0


def test_unmapped_ground_and_another_world_are_refused(mapped, other_world):
    from bridge.worldgen import firefighter_area
    from groundstation.keyframes import load_vehicle
    out, align, T_bc, rnd = mapped
    rng = np.random.default_rng(8)
    other = ViewRenderer(firefighter_area(9), noise_seed=6)
    with Localiser(out) as loc:
        for i in range(10):                                          # the far side of the area: never flown
            rec, _ = view(rnd, rng.uniform(22, 38), rng.uniform(14, 28), rng.uniform(4, 8), rng.uniform(0, 360),
                          T_bc, i, f"far{i}")
            assert not loc.localise(rec, CAM, T_bc).accepted
        for i in range(6):
            rec, _ = view(other, rng.uniform(-1, 7), rng.uniform(-1, 8), 5.0, rng.uniform(0, 360), T_bc, i, f"w9{i}")
            assert not loc.localise(rec, CAM, T_bc).accepted
        v = load_vehicle(other_world, "mav9")                        # the real VO keyframes of another world
        assert not any(loc.localise(kf, CAM, T_bc).accepted for kf in v.keyframes)


def test_sfly_localise_writes_the_accepted_poses_as_tum(mapped, team_recording, tmp_path):
    from evo.tools import file_interface
    out, align, T_bc, rnd = mapped
    r = subprocess.run(SFLY + ["localise", str(out), str(team_recording / "mav2"), "--out", str(tmp_path / "p.tum")],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    line = r.stdout.strip()
    assert line.startswith("localised ") and "keyframes" in line and "\n" not in line
    n_ok, n_all = (int(x) for x in line.split()[1:4:2])
    assert n_ok >= 0.9 * n_all
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "p.tum"))
    assert traj.num_poses == n_ok


def test_bad_maps_and_data_are_one_line_errors(mapped, tmp_path):
    out, *_ = mapped
    bad = tmp_path / "map.sqlite"
    bad.write_bytes(b"SQLite format 3\x00 and then garbage" * 20)
    with pytest.raises(LocaliserError, match="not an sfly-hil map"):
        Localiser(bad)
    with pytest.raises(LocaliserError, match="no such map file"):
        Localiser(tmp_path / "nothing")
    for args, says in (([str(bad), str(tmp_path)], "not an sfly-hil map"),
                       ([str(out), str(tmp_path)], "not a EuRoC folder")):
        r = subprocess.run(SFLY + ["localise", *args, "--out", str(tmp_path / "x.tum")], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and says in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_the_ground_station_answers_over_tcp(mapped):
    """The ground station (tools/groundstation.py) on loopback, a vehicle's client streaming views of
    the mapped ground: every keyframe answered, the accepted ones right in the world frame."""
    from groundstation.link import GroundLinkClient, Hello
    from tools.groundstation import GroundStation
    out, align, T_bc, rnd = mapped
    gs = GroundStation(out, "tcpin:127.0.0.1:0")
    cam = {"name": "cam0", "width": CAM.width, "height": CAM.height,
           "intrinsics": [CAM.K[0, 0], CAM.K[1, 1], CAM.K[0, 2], CAM.K[1, 2]], "distortion": list(CAM.dist),
           "T_body_cam": list(T_bc.reshape(16))}
    c = GroundLinkClient(gs.url, Hello("mav5", 5, cam), queue=16)
    try:
        import time
        truth, got = {}, []
        for i in range(5):                      # one at a time, each answered before the next (a vehicle at 1 Hz)
            rec, T_true = view(rnd, 1.0 + i, 2.0 + 0.5 * i, 5.0, 20 * i, T_bc, i, "mav5")
            truth[i] = T_true
            c.send_keyframe(rec)
            t_end = time.monotonic() + 60
            while len(got) < i + 1 and time.monotonic() < t_end:
                got += c.poses()
                time.sleep(0.01)
        assert sorted(p.keyframe_id for p in got) == [0, 1, 2, 3, 4]
        ok = [p for p in got if p.accepted]
        assert len(ok) >= 4
        for p in ok:
            dp, da = relative_error(to_world(align, p.T_map_body), truth[p.keyframe_id])
            assert dp < 0.25 and da < 1.5
        assert ok[-1].T_map_vo is not None
        assert "1 vehicles, 5 keyframes" in gs.summary_line()
    finally:
        c.close()
        gs.close()


def test_sfly_groundstation_runs_on_its_own(mapped, tcp_port):
    out, *_ = mapped
    port = tcp_port
    r = subprocess.run(SFLY + ["groundstation", "--map", str(out), "--listen", f"tcpin:127.0.0.1:{port}",
                               "--duration", "2"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 2 and "listening on" in lines[0] and lines[1].startswith("ground station: 0 vehicles")
    r = subprocess.run(SFLY + ["groundstation", "--map", str(out), "--listen", "udp:127.0.0.1:9"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "expected tcpin:HOST:PORT" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 3))
    R = rot_z(0.7)
    Y = 2.5 * X @ R.T + (1, 2, 3)
    S = umeyama(X, Y)
    np.testing.assert_allclose(S[:3, :3], 2.5 * R, atol=1e-9)
    np.testing.assert_allclose(S[:3, 3], (1, 2, 3), atol=1e-9)
