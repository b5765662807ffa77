"""The mission's ground station (groundstation/live.py) on its own: the team recording's
keyframes, keyframe images and stereo pairs replayed over real ground-link clients (TCP on
loopback) in simulation time. The same data sent at different wall speeds and in another
interleaving of the vehicles gives the same answers to the bit: the builds and the localisations
depend on simulation time only."""
import random
import time

import numpy as np
import pytest

from conftest import wait_until
from companion.euroc import EurocReader, encode_png
from companion.keyframes import read_frame_poses, read_keyframes
from groundstation.link import GroundLinkClient, Hello, ImageFrame
from groundstation.live import LiveConfig, LiveStation

pytestmark = pytest.mark.timeout(1200)


def _events(folder, name):
    """(send time ns, kind, payload) of one recorded vehicle, in send order: each keyframe 0.1 s after
    its stamp followed by its cam0 image, each stereo pair at its stamp."""
    r = EurocReader(folder)
    t_f, _, T_f = read_frame_poses(folder / "mav0")
    pose = {int(t): T for t, T in zip(t_f, T_f)}
    cam0 = dict(r.frames("cam0"))
    ev = []
    for rec in read_keyframes(folder / "mav0", vehicle=name):
        ev.append((rec.t_ns + 100_000_000, 0, ("kf", rec)))
        ev.append((rec.t_ns + 100_000_000, 1, ("img", ImageFrame("cam0", rec.t_ns, encode_png(EurocReader.load(cam0[rec.t_ns])),
                                                              rec.T_world_cam))))
    rights = dict(r.frames("cam2"))
    for t, path in r.frames("cam1"):
        T = pose.get(int(t))
        if t in rights and T is not None and np.all(np.isfinite(T)):
            for cam, p in (("cam1", path), ("cam2", rights[t])):
                ev.append((int(t), 2, ("img", ImageFrame(cam, int(t), encode_png(EurocReader.load(p)), T))))
    ev.sort(key=lambda e: (e[0], e[1]))
    hello = Hello(name, int(name[3:]), Hello.camera_dict(r.cameras["cam0"]),
                  (Hello.camera_dict(r.cameras["cam1"]), Hello.camera_dict(r.cameras["cam2"])))
    return hello, ev


def _replay(team, out, order, pause_s, seed):
    names = [f"mav{k}" for k in (1, 2)]
    data = {n: _events(team / n, n) for n in names}
    end_s = max(ev[-1][0] for _, ev in data.values()) * 1e-9
    cfg = LiveConfig(first_build_s=8.0, build_every_s=8.0, explore_end_s=end_s + 0.5, plan_due_s=end_s + 2.0,
                     vehicles=2)
    st = LiveStation(out, "tcpin:127.0.0.1:0", names, cfg)
    clients = {n: GroundLinkClient(st.url, data[n][0], queue=100_000, answers=100_000) for n in names}
    rng = random.Random(seed)
    n_kf = {n: sum(1 for e in data[n][1] if e[2][0] == "kf") for n in names}
    got = {n: [] for n in names}

    def answered():
        for n, c in clients.items():
            got[n] += [(p.keyframe_id, p.status, None if p.T_map_body is None else p.T_map_body.tobytes())
                       for p in c.poses()]
        return all(len(got[n]) == n_kf[n] for n in names)
    try:
        assert all(c.wait_connected(10) for c in clients.values())
        # the vehicles take turns in `order`, each sending a random stretch before the next goes on
        pos = {n: 0 for n in names}
        while any(pos[n] < len(data[n][1]) for n in names):
            for n in order:
                ev = data[n][1]
                for _ in range(rng.randint(1, 40)):
                    if pos[n] >= len(ev):
                        break
                    t, _, (kind, item) = ev[pos[n]]
                    c = clients[n]
                    c.set_time(t)
                    if kind == "kf":
                        c.send_keyframe(item, now_ns=t)
                    else:
                        c.send_image(item, now_ns=t)
                    pos[n] += 1
                time.sleep(pause_s * rng.random())
                answered()
        for c in clients.values():
            c.set_time(int((end_s + 5.0) * 1e9))
        assert wait_until(answered, 180.0, poll_s=0.05), ({n: len(v) for n, v in got.items()}, n_kf,
                                                          st.summary()["link"])
        assert all(c.stats.receive_dropped == 0 and c.stats.send_dropped == 0 for c in clients.values())
        assert st.wait_final(600.0)                   # the final (dense) build, into the map folder
    finally:
        for c in clients.values():
            c.close()
        st.close()
    return got, st.summary()


def test_the_same_data_gives_the_same_answers_whatever_the_wall_clock(team_recording, tmp_path):
    a, sa = _replay(team_recording, tmp_path / "a", ["mav1", "mav2"], 0.0, seed=1)
    b, sb = _replay(team_recording, tmp_path / "b", ["mav2", "mav1"], 0.02, seed=2)
    assert len(sa["builds"]) >= 2 and all(x["error"] is None for x in sa["builds"]), sa["builds"]
    assert [x["keyframes"] for x in sa["builds"]] == [x["keyframes"] for x in sb["builds"]]
    accepted = sum(1 for v in a.values() for _, s, _ in v if s == 0)
    assert accepted >= 10, sa["localisations"]
    assert a == b
    # the map folder is what `sfly map` writes
    for f in ("map.sqlite", "heightmap.npy", "mesh.obj", "keyframes/mav1.tum", "received/mav2/mav0/cam1/data.csv"):
        assert (tmp_path / "a" / f).is_file(), f
