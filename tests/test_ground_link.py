"""The ground link (groundstation/link.py): wire format, bad frames counted, a real TCP server and
clients on loopback, reconnection after a cut, bounded queues, bad input the server survives."""
import dataclasses
import socket
import time

import numpy as np
import pytest

from conftest import wait_until
from groundstation.link import (MAGIC, MSG_HEARTBEAT, MSG_HELLO, MSG_KEYFRAME, MSG_POSE, POSE_ACCEPTED, POSE_REFUSED,
                                DropQueue, GroundLinkClient, GroundServer, Hello, LinkError, Message, Parser,
                                PoseUpdate, encode, parse_url)
from tests.test_keyframes import record

CAM = {"name": "cam0", "width": 752, "height": 480, "intrinsics": [450.0, 450.0, 376.0, 240.0],
       "distortion": [0.0, 0.0, 0.0, 0.0], "T_body_cam": list(np.eye(4).reshape(16))}


def kf(vehicle="mav1", i=1, **kw):
    return record(i=i, vehicle=vehicle, t_ns=1_000_000_000 * i, **kw)


def wait_for(cond, timeout_s=10.0):
    return wait_until(cond, timeout_s)


# ----------------------------------------------------------------------------------------- wire format

def test_frames_round_trip_in_pieces():
    frames = [encode(MSG_HELLO, b'{"x": 1}', seq=1, t_ns=5), encode(MSG_HEARTBEAT, seq=2, t_ns=-7),
              encode(MSG_KEYFRAME, kf().to_bytes(), seq=3, t_ns=10**9)]
    data = b"".join(frames)
    p = Parser()
    out = []
    for i in range(0, len(data), 7):                 # a stream cut anywhere
        out += p.feed(data[i:i + 7])
    assert [(m.type, m.seq, m.t_ns) for m in out] == [(MSG_HELLO, 1, 5), (MSG_HEARTBEAT, 2, -7), (MSG_KEYFRAME, 3, 10**9)]
    assert out[2].payload == kf().to_bytes() and p.drops == {}


def test_bad_frames_are_counted_and_the_stream_resynchronises():
    good = encode(MSG_HEARTBEAT, seq=9)
    flipped = bytearray(encode(MSG_HELLO, b"hello there", seq=1))
    flipped[30] ^= 0x40                               # a bit in the payload: the CRC catches it
    version = bytearray(encode(MSG_HEARTBEAT))
    version[4] = 7
    huge = bytearray(encode(MSG_HEARTBEAT))
    huge[20:24] = (100 << 20).to_bytes(4, "little")
    unknown = bytearray(MAGIC + encode(MSG_HEARTBEAT)[4:])
    unknown[5] = 99                                   # a type nobody knows, CRC made right
    import zlib
    unknown[-4:] = zlib.crc32(bytes(unknown[4:-4])).to_bytes(4, "little")
    p = Parser()
    msgs = p.feed(b"garbage" + bytes(flipped) + good + bytes(version) + good + bytes(huge) + good + bytes(unknown) + good)
    assert [m.seq for m in msgs] == [9, 9, 9, 9]
    assert p.drops["crc"] == 1 and p.drops["version"] == 1 and p.drops["length"] == 1 and p.drops["type"] == 1
    assert p.drops["bytes"] > 0


def test_truncated_frame_waits_then_completes():
    data = encode(MSG_HELLO, b"x" * 100)
    p = Parser()
    assert p.feed(data[:50]) == [] and p.drops == {}
    assert len(p.feed(data[50:])) == 1


def test_pose_payload_round_trip_and_refusals():
    T = np.eye(4)
    T[:3, 3] = (1, 2, -3)
    S = np.eye(4) * 1.5
    S[3, 3] = 1
    p = PoseUpdate(42, 10**9, POSE_ACCEPTED, 77, T, np.eye(6) * 1e-4, S)
    m = Message(MSG_POSE, 0, 10**9, p.to_bytes())
    q = PoseUpdate.from_message(m)
    assert q.accepted and q.keyframe_id == 42 and q.inliers == 77
    np.testing.assert_array_equal(q.T_map_body, T)
    np.testing.assert_array_equal(q.T_map_vo, S)
    r = PoseUpdate.from_message(Message(MSG_POSE, 0, 5, PoseUpdate(1, 5, POSE_REFUSED).to_bytes()))
    assert not r.accepted and r.T_map_body is None and r.T_map_vo is None
    with pytest.raises(LinkError, match="bytes, expected"):
        PoseUpdate.from_message(Message(MSG_POSE, 0, 0, b"short"))


@pytest.mark.parametrize("url, listen, says", [
    ("udp:127.0.0.1:5000", False, "expected tcp:HOST:PORT"),
    ("tcp:127.0.0.1", False, "expected tcp:HOST:PORT"),
    ("tcp:127.0.0.1:abc", False, "not a number"),
    ("tcp:127.0.0.1:70000", False, "out of range"),
    ("tcp:127.0.0.1:5000", True, "expected tcpin:HOST:PORT"),
])
def test_bad_urls_are_one_line_errors(url, listen, says):
    with pytest.raises(LinkError, match=says) as e:
        parse_url(url, listen=listen)
    assert "\n" not in str(e.value)


def test_hello_refuses_what_is_not_a_hello():
    assert Hello.from_bytes(Hello("mav1", 1, CAM).to_bytes()).camera["width"] == 752
    for bad in (b"\xff\xfe", b"[]", b'{"vehicle": "mav1"}', b'{"vehicle": "a", "sysid": 1, "camera": {"name": 1}}'):
        with pytest.raises(LinkError, match="HELLO"):
            Hello.from_bytes(bad)


def test_drop_queue_drops_the_oldest_and_counts():
    q = DropQueue(3)
    for i in range(5):
        q.put(i)
    assert q.dropped == 2 and q.drain() == [2, 3, 4]


# ----------------------------------------------------------------------------------------- over TCP

class Echo:
    """A ground station's handler that answers every keyframe with a pose made of its id."""

    def __init__(self, delay_s=0.0):
        self.seen = []
        self.delay_s = delay_s

    def __call__(self, hello, rec):
        self.seen.append((hello.vehicle, rec.id))
        if self.delay_s:
            time.sleep(self.delay_s)
        if rec.id % 5 == 0:
            return PoseUpdate(rec.id, rec.t_ns, POSE_REFUSED)
        T = np.eye(4)
        T[0, 3] = rec.id
        return PoseUpdate(rec.id, rec.t_ns, POSE_ACCEPTED, 50, T, np.eye(6), np.eye(4))


@pytest.fixture
def server():
    s = GroundServer("tcpin:127.0.0.1:0", Echo(), queue=8)     # a loaded machine must not make it drop
    yield s
    s.close()


def test_vehicles_get_their_own_answers(server):
    clients = [GroundLinkClient(server.url, Hello(f"mav{k}", k, CAM)) for k in (1, 2)]
    try:
        assert all(c.wait_connected(10) for c in clients)
        for i in range(1, 4):
            for k, c in enumerate(clients, 1):
                c.send_keyframe(kf(f"mav{k}", i))
            time.sleep(0.05)
        got = {k: [] for k in (1, 2)}
        assert wait_for(lambda: all(len(got[k]) >= 3 for k in got if got[k].extend(clients[k - 1].poses()) or True))
        for k in (1, 2):
            assert [p.keyframe_id for p in got[k]] == [1, 2, 3]
            assert all(p.accepted and p.T_map_body[0, 3] == p.keyframe_id for p in got[k])
        assert sorted(server.vehicles()) == ["mav1", "mav2"]
    finally:
        for c in clients:
            c.close()


def test_the_link_cut_and_resumed(server):
    c = GroundLinkClient(server.url, Hello("mav1", 1, CAM), retry_s=0.2)
    try:
        assert c.wait_connected(10)
        c.send_keyframe(kf(i=1))
        assert wait_for(lambda: c.stats.poses_received == 1)
        c.cut()
        assert wait_for(lambda: c.stats.disconnects == 1)
        assert wait_for(lambda: c.connected)            # back after retry_s
        c.send_keyframe(kf(i=2))
        assert wait_for(lambda: c.stats.poses_received == 2)
        assert c.stats.connects == 2 and server.stats.hellos == 2
        assert [p.keyframe_id for p in c.poses()] == [1, 2]
    finally:
        c.close()


def test_no_ground_station_never_blocks_the_vehicle(tcp_port):
    c = GroundLinkClient(f"tcp:127.0.0.1:{tcp_port}", Hello("mav1", 1, CAM), queue=3, retry_s=0.1)
    try:
        t0 = time.monotonic()
        for i in range(1, 11):
            c.send_keyframe(kf(i=i))
        assert time.monotonic() - t0 < 1.0 and c.poses() == [] and not c.connected
        assert wait_for(lambda: c.summary()["keyframes_dropped"] == 7)     # the queue keeps the newest 3
        # the ground station comes up later (its queue long enough for all three: the three arrive
        # in one read, and with its default queue of 2 the oldest may be dropped before it is taken)
        s = GroundServer(f"tcpin:127.0.0.1:{tcp_port}", Echo(), queue=8)
        try:
            assert wait_for(lambda: c.stats.poses_received == 3)
            assert [p.keyframe_id for p in c.poses()] == [8, 9, 10]
        finally:
            s.close()
    finally:
        c.close()


def test_a_slow_localiser_drops_the_oldest_keyframes():
    s = GroundServer("tcpin:127.0.0.1:0", Echo(delay_s=0.3), queue=2)
    c = GroundLinkClient(s.url, Hello("mav1", 1, CAM), queue=50)
    try:
        assert c.wait_connected(10)
        for i in range(1, 11):
            c.send_keyframe(kf(i=i))
        assert wait_for(lambda: s.stats.keyframes == 10)
        assert wait_for(lambda: len(s.handle.seen) + s.stats.dropped_behind == 10, 20)
        assert s.stats.dropped_behind >= 5 and s.handle.seen[-1] == ("mav1", 10)
    finally:
        c.close()
        s.close()


def test_bad_input_is_counted_and_the_others_are_served(server):
    good = GroundLinkClient(server.url, Hello("mav2", 2, CAM))
    raw = socket.create_connection(server.address, timeout=5)
    try:
        assert good.wait_connected(10)
        raw.sendall(encode(MSG_KEYFRAME, kf("mav9", 1).to_bytes(), t_ns=10**9))       # no HELLO yet: unknown
        raw.sendall(encode(MSG_HELLO, b"not json"))                                       # bad hello
        raw.sendall(encode(MSG_HELLO, Hello("mav3", 3, CAM).to_bytes(), t_ns=10**9))
        raw.sendall(encode(MSG_KEYFRAME, kf("mav7", 2).to_bytes(), t_ns=2 * 10**9))       # another vehicle's name
        raw.sendall(encode(MSG_KEYFRAME, b"PK\x03\x04 not an npz", t_ns=2 * 10**9))       # corrupt record
        raw.sendall(encode(MSG_KEYFRAME, kf("mav3", 60).to_bytes(), t_ns=3 * 10**9))      # 57 s in its future
        frame = bytearray(encode(MSG_KEYFRAME, kf("mav3", 4).to_bytes(), t_ns=4 * 10**9))
        raw.sendall(bytes(frame[:len(frame) // 2]) + b"\x00" * 40)                        # truncated, then noise
        raw.sendall(encode(MSG_KEYFRAME, kf("mav3", 6).to_bytes(), t_ns=6 * 10**9))       # a good one
        raw.sendall(encode(MSG_KEYFRAME, kf("mav3", 3).to_bytes(), t_ns=6 * 10**9))       # older than the last
        good.send_keyframe(kf("mav2", 1))
        assert wait_for(lambda: good.stats.poses_received == 1)
        st = server.stats
        assert wait_for(lambda: ("mav3", 6) in server.handle.seen)
        assert st.unknown_vehicle == 2 and st.bad_hellos == 1 and st.bad_keyframes == 1
        assert st.future_keyframes == 1 and st.stale_keyframes == 1
        raw.settimeout(5)
        p = Parser()
        msgs = []
        assert wait_for(lambda: msgs.extend(m for m in p.feed(raw.recv(65536)) if m.type == MSG_POSE) or msgs)
        assert PoseUpdate.from_message(msgs[0]).keyframe_id == 6
    finally:
        raw.close()
        good.close()


# ----------------------------------------------------------------------------------------- the mission's messages

def _png(h=6, w=8, v=0):
    from companion.euroc import encode_png
    return encode_png(np.full((h, w), v, np.uint8))


def test_image_and_plan_payloads_round_trip_and_refusals():
    from groundstation.link import ImageFrame, Plan
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 3.0)
    f = ImageFrame("cam1", 123, _png(v=7), T)
    g = ImageFrame.from_bytes(f.to_bytes())
    assert (g.camera, g.t_ns) == ("cam1", 123) and np.array_equal(g.T_world_cam0, T)
    assert g.image().shape == (6, 8) and int(g.image()[0, 0]) == 7
    assert ImageFrame.from_bytes(ImageFrame("cam0", 1, _png()).to_bytes()).T_world_cam0 is None
    for bad in (b"", b"\x05\x00\x00\x00{}", f.to_bytes()[:-len(_png(v=7))] + b"not a png",
                (100).to_bytes(4, "little") + b"{}"):
        with pytest.raises(LinkError, match="IMAGE"):
            ImageFrame.from_bytes(bad)
    p = Plan(2, "cao", 5_000_000_000, np.array([[0.0, 0.0, -4.0], [3.0, 1.0, -6.0]]), 0.5, 1.0, land_ns=9)
    q = Plan.from_bytes(p.to_bytes())
    assert (q.id, q.kind, q.due_ns, q.land_ns, q.speed_mps) == (2, "cao", 5_000_000_000, 9, 1.0)
    assert np.allclose(q.waypoints_ned_m, p.waypoints_ned_m) and q.climb_mps is None
    assert Plan.from_bytes(dataclasses.replace(p, climb_mps=0.7).to_bytes()).climb_mps == 0.7
    for bad in (b"{", b'{"id": 1}', p.to_bytes().replace(b'"map"', b'"world"'),
                p.to_bytes().replace(b'"speed_mps": 1.0', b'"speed_mps": -1'),
                dataclasses.replace(p, climb_mps=0.0).to_bytes()):
        with pytest.raises(LinkError, match="PLAN"):
            Plan.from_bytes(bad)


def test_hello_with_the_stereo_pair():
    cam1, cam2 = dict(CAM, name="cam1"), dict(CAM, name="cam2", rate_hz=3.0)
    h = Hello.from_bytes(Hello("mav1", 1, CAM, (cam1, cam2)).to_bytes())
    assert [c["name"] for c in h.stereo] == ["cam1", "cam2"]
    assert Hello.camera_info(h.stereo[1]).rate_hz == 3.0
    with pytest.raises(LinkError):
        Hello.from_bytes(Hello("mav1", 1, CAM, (cam1,)).to_bytes())


def test_simulation_time_mode_orders_by_stamp_and_waits_for_ready():
    """The mission's server: keyframes handled in stamp order across vehicles once `ready`;
    every keyframe, image and clock reported as it arrives; a vehicle's clock covers all it sent
    before; plans reach their vehicle."""
    from groundstation.link import ImageFrame, Plan
    gate = {"open_ns": 0}
    seen, arrived, clocks = [], [], {}

    def handle(hello, rec, t_msg):
        seen.append((hello.vehicle, rec.id, t_msg))
        return PoseUpdate(rec.id, rec.t_ns, POSE_REFUSED)

    s = GroundServer("tcpin:127.0.0.1:0", handle, queue=100, ready=lambda n, r, t: t <= gate["open_ns"],
                     on_keyframe=lambda n, r, t: arrived.append(("kf", n, r.id, t)),
                     on_image=lambda n, f, t: arrived.append(("img", n, f.camera, t)),
                     on_clock=lambda n, t: clocks.__setitem__(n, t))
    clients = [GroundLinkClient(s.url, Hello(f"mav{k}", k, CAM), queue=100) for k in (1, 2)]
    try:
        assert all(c.wait_connected(10) for c in clients)
        # mav2 sends its keyframes first, stamped later than mav1's
        for i in (1, 2):
            clients[1].send_keyframe(kf("mav2", i), now_ns=(10 + i) * 10**9)
        for i in (1, 2):
            clients[0].send_keyframe(kf("mav1", i), now_ns=i * 10**9)
            clients[0].send_image(ImageFrame("cam0", i * 10**9, _png()))
        clients[0].set_time(3 * 10**9)
        assert wait_for(lambda: clocks.get("mav1") == 3 * 10**9 and len(arrived) == 6)
        assert seen == []                                    # nothing ready yet
        gate["open_ns"] = 20 * 10**9
        s.notify()
        assert wait_for(lambda: len(seen) == 4)
        assert [(v, i) for v, i, _ in seen] == [("mav1", 1), ("mav1", 2), ("mav2", 1), ("mav2", 2)]
        assert [t for _, _, t in seen] == [10**9, 2 * 10**9, 11 * 10**9, 12 * 10**9]
        # a stamp never goes back: a keyframe sent after the clock was told takes the clock's time
        clients[0].send_keyframe(kf("mav1", 3), now_ns=10**9)
        assert wait_for(lambda: len(seen) == 5) and seen[-1][2] == 3 * 10**9
        assert s.send_plan("mav2", Plan(1, "cao", 10**9, np.zeros((1, 3)), 0.0, 1.0))
        assert not s.send_plan("mav9", Plan(1, "cao", 10**9, np.zeros((1, 3)), 0.0, 1.0))
        assert wait_for(lambda: clients[1].stats.plans_received == 1)
        assert [p.id for p in clients[1].plans()] == [1] and clients[0].plans() == []
        clients[0].close()
        assert wait_for(lambda: clocks.get("mav1", 0) is None)   # its link closed
    finally:
        for c in clients[1:]:
            c.close()
        s.close()
