"""Frames between bridge and companion: the frame link over real loopback TCP, the in-process
queue, and the companion's three camera sources (simulator, EuRoC folder, OpenCV VideoCapture)."""
import time

import numpy as np
import pytest

from common.framelink import DEPTH32F, MONO8, FrameReceiver, FrameSender, WireFrame, encode
from common.links import memory_pair, open_link
from companion.camera import (CameraError, CameraFrame, EurocSource, FrameQueue, SimulatorSource,
                              VideoCaptureSource)

RNG = np.random.default_rng(5)


def image(seed, w=752, h=480):
    return np.random.default_rng(seed).integers(0, 256, (h, w), dtype=np.uint8)


def test_frames_round_trip_over_tcp_loopback(tcp_port):
    server = open_link(f"tcpin:127.0.0.1:{tcp_port}")
    client = open_link(f"tcp:127.0.0.1:{tcp_port}")
    try:
        sender, receiver = FrameSender(server, max_queued=8), FrameReceiver(client)
        deadline = time.monotonic() + 5
        while not (server.connected and client.connected) and time.monotonic() < deadline:
            client.read(), server.read()
            time.sleep(0.01)
        sent = [WireFrame(1_000_000 * i + 7, i % 2, MONO8, image(i)) for i in range(5)]
        sent.append(WireFrame(9_000_000, 0, DEPTH32F, RNG.random((48, 75), dtype=np.float32)))
        got = []
        for f in sent:
            sender.send(f)
        deadline = time.monotonic() + 10
        while len(got) < len(sent) and time.monotonic() < deadline:
            sender.flush()
            client.wait_readable(0.05)
            got += receiver.receive()
        assert [(f.t_ns, f.camera_id, f.encoding) for f in got] == [(f.t_ns, f.camera_id, f.encoding) for f in sent]
        assert all(np.array_equal(a.data, b.data) for a, b in zip(got, sent))
        assert receiver.bad_frames == 0 and receiver.garbage_bytes == 0
    finally:
        client.close()
        server.close()


def test_garbage_and_corruption_are_skipped_and_counted():
    a, b = memory_pair("frames")
    receiver = FrameReceiver(b)
    good = [encode(WireFrame(i, 0, MONO8, image(i, 64, 40))) for i in range(3)]
    broken = bytearray(good[1])
    broken[100] ^= 0xFF                                   # payload bit flip: CRC fails
    a.write(b"\x00garbage SFR" + good[0] + bytes(broken) + good[2][:50])
    a.write(good[2][50:])
    got = receiver.receive()
    assert [f.t_ns for f in got] == [0, 2]
    assert receiver.bad_frames >= 1 and receiver.garbage_bytes > 0


def test_a_slow_reader_makes_the_sender_drop_and_count():
    a, _ = memory_pair("slow", max_bytes=800_000)          # room for two 752x480 frames
    sender = FrameSender(a, max_queued=2)
    for i in range(10):
        sender.send(WireFrame(i, 0, MONO8, image(i)))
    assert sender.sent == 2 and sender.dropped == 8        # never blocked, every drop counted


def test_in_process_queue_and_simulator_source():
    q = FrameQueue(max_frames=3)
    for i in range(5):
        q.put(CameraFrame(i, "cam0", image(i, 16, 8)))
    assert q.dropped == 2
    assert [f.t_ns for f in SimulatorSource(queue=q).frames()] == [2, 3, 4]
    a, b = memory_pair("sim")
    FrameSender(a).send(WireFrame(42, 1, MONO8, image(1, 16, 8)))
    frames = list(SimulatorSource(receiver=FrameReceiver(b), camera_names=("cam0", "cam1")).frames())
    assert [(f.t_ns, f.camera) for f in frames] == [(42, "cam1")]
    with pytest.raises(CameraError):
        SimulatorSource()


def test_euroc_source(tmp_path):
    from companion.euroc import CameraInfo, EurocWriter
    with EurocWriter(tmp_path) as w:
        w.add_camera(CameraInfo("cam0", 64, 40, 30.0, (50.0, 50.0, 32.0, 20.0), (0.0, 0.0, 0.0, 0.0), np.eye(4), "test"))
        for i in range(4):
            w.write_frame("cam0", 1_000_000_000 + i * 33_333_333, image(i, 64, 40))
    frames = list(EurocSource(tmp_path).frames())
    assert [f.t_ns for f in frames] == [1_000_000_000 + i * 33_333_333 for i in range(4)]
    assert np.array_equal(frames[2].image, image(2, 64, 40))
    with pytest.raises(CameraError, match="no camera 'cam7'"):
        EurocSource(tmp_path, "cam7")


def test_video_capture_source_reads_a_real_video_and_names_a_missing_device(tmp_path):
    import cv2
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (160, 120), isColor=True)
    for i in range(6):
        writer.write(cv2.cvtColor(image(i, 160, 120), cv2.COLOR_GRAY2BGR))
    writer.release()
    src = VideoCaptureSource(str(path))
    frames = list(src.frames())
    src.close()
    assert len(frames) == 6 and frames[0].image.shape == (120, 160) and frames[0].image.dtype == np.uint8
    assert [f.t_ns for f in frames] == sorted(f.t_ns for f in frames)
    with pytest.raises(CameraError, match="camera device /dev/video97 not found"):
        VideoCaptureSource("/dev/video97")
