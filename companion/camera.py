"""The companion's camera interface: one small protocol, three sources.

- `SimulatorSource`: frames from the bridge, handed over in-process (a bounded queue
  of frames, the default) or read from the frame link (`common/framelink.py`) over a
  socket when bridge and companion are separate processes;
- `EurocSource`: a EuRoC ASL folder (ours from `sfly record`, or the public sequences);
- `VideoCaptureSource`: a live OpenCV VideoCapture device (a USB camera, or a file).

Every source yields `CameraFrame(t_ns, camera, image)`: a monochrome uint8 image stamped
in its source's time (simulation time for the simulator and our data sets).
"""
from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Protocol

import numpy as np

from common.errors import SflyError
from common.framelink import MONO8, FrameReceiver

log = logging.getLogger(__name__)


class CameraError(SflyError):
    """A camera source that cannot be opened or read."""


@dataclass(frozen=True)
class CameraFrame:
    t_ns: int
    camera: str
    image: np.ndarray            # (H, W) uint8


class FrameSource(Protocol):
    def frames(self) -> Iterator[CameraFrame]:
        """Frames as they become available; a finite source ends, a live one may yield nothing for a while."""
        ...


class FrameQueue:
    """The in-process hand-off: the bridge puts, the companion takes; the oldest frame is dropped and
    counted when the companion falls behind, so the lockstep loop never waits for it."""

    def __init__(self, max_frames: int = 4):
        self._q: deque[CameraFrame] = deque()
        self._max = max_frames
        self.put_count = 0
        self.dropped = 0

    def put(self, frame: CameraFrame) -> None:
        if len(self._q) >= self._max:
            self._q.popleft()
            self.dropped += 1
        self._q.append(frame)
        self.put_count += 1

    def take_all(self) -> list[CameraFrame]:
        out = list(self._q)
        self._q.clear()
        return out


class SimulatorSource:
    """Frames from the bridge: a FrameQueue in one process, or a FrameReceiver on a link."""

    def __init__(self, queue: FrameQueue | None = None, receiver: FrameReceiver | None = None,
                 camera_names: tuple[str, ...] = ("cam0",)):
        if (queue is None) == (receiver is None):
            raise CameraError("simulator camera source: give either an in-process queue or a frame-link receiver")
        self.queue, self.receiver, self.names = queue, receiver, camera_names

    def frames(self) -> Iterator[CameraFrame]:
        if self.queue is not None:
            yield from self.queue.take_all()
            return
        for f in self.receiver.receive():
            if f.encoding != MONO8:
                continue                                # depth frames are for tests, not for the VO
            name = self.names[f.camera_id] if f.camera_id < len(self.names) else f"cam{f.camera_id}"
            yield CameraFrame(f.t_ns, name, f.data)


class EurocSource:
    """One camera of a EuRoC ASL folder, in timestamp order."""

    def __init__(self, root: str | Path, camera: str = "cam0"):
        from companion.euroc import EurocReader
        self.reader = EurocReader(root)
        if camera not in self.reader.cameras:
            raise CameraError(f"EuRoC folder {root} has no camera '{camera}' (has: {', '.join(self.reader.cameras)})")
        self.camera = camera

    def frames(self) -> Iterator[CameraFrame]:
        for t_ns, path in self.reader.frames(self.camera):
            yield CameraFrame(t_ns, self.camera, self.reader.load(path))


class VideoCaptureSource:
    """A live OpenCV VideoCapture: a device index ("0"), a device path (/dev/video0) or a video file.
    Frames are stamped with the capture's own clock (CAP_PROP_POS_MSEC) when it has one, else
    with the host's monotonic clock; colour frames are converted to grey."""

    def __init__(self, device: str | int, camera: str = "cam0", max_frames: int | None = None):
        import cv2
        self._cv2 = cv2
        dev = int(device) if isinstance(device, str) and device.isdigit() else device
        if isinstance(dev, str) and dev.startswith("/dev/") and not Path(dev).exists():
            raise CameraError(f"camera device {dev} not found")
        if isinstance(dev, str) and not dev.startswith("/dev/") and not Path(dev).exists():
            raise CameraError(f"video file {dev} not found")
        self.cap = cv2.VideoCapture(dev)
        if not self.cap.isOpened():
            raise CameraError(f"camera {device} could not be opened by OpenCV")
        self.camera = camera
        self.max_frames = max_frames

    def frames(self) -> Iterator[CameraFrame]:
        import time
        cv2 = self._cv2
        n = 0
        while self.max_frames is None or n < self.max_frames:
            ok, img = self.cap.read()
            if not ok:
                return
            if img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            t_ms = self.cap.get(cv2.CAP_PROP_POS_MSEC)
            t_ns = int(round(t_ms * 1e6)) if t_ms > 0 or n == 0 else time.monotonic_ns()
            n += 1
            yield CameraFrame(t_ns, self.camera, img)

    def close(self) -> None:
        self.cap.release()
