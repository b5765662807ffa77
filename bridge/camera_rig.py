"""The cameras of one vehicle, triggered on simulation time by the bridge's lockstep.

The bridge owns the ground truth, so it owns the cameras: after every physics advance it
hands the rig the new state; the rig keeps a short history of poses and, once the
exposure of a camera's next frame has closed, renders it from the poses inside the
exposure (interpolated: linear in position, normalised-linear in attitude) through
bridge.camera.CameraModel. Each camera triggers at n / rate_hz from the start of the run;
a stereo pair has one rate, so both halves open together (hardware trigger).

Frames go to sinks, callables taking a bridge.camera.Frame: the in-process FrameQueue of
the companion, a frame-link sender for a companion in another process, the run's Rerun
recording, a EuRoC writer. A sink that raises is logged once and removed; the bridge
keeps flying.
"""
from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable

import numpy as np

from airframes.spec import CameraSpec
from bridge.camera import CameraModel, Frame, HeightFieldRenderer, warm_up
from common.errors import SflyError

log = logging.getLogger(__name__)

FrameSink = Callable[[Frame], None]
HISTORY_S = 0.25                 # poses kept: longer than any exposure plus one HIL period


class CameraRig:
    def __init__(self, cameras: tuple[CameraSpec, ...] | list[CameraSpec], renderer: HeightFieldRenderer, *,
                 seed: int = 0, noise: bool = True, with_depth: bool = False,
                 world_offset_ned_m: tuple[float, float] = (0.0, 0.0)):
        if not cameras:
            raise SflyError("camera rig: the airframe has no cameras")
        rngs = np.random.default_rng(seed).spawn(len(cameras))
        self.models = [CameraModel(s, renderer, rng=r, noise=noise, with_depth=with_depth)
                       for s, r in zip(cameras, rngs)]
        self.ids = {s.name: i for i, s in enumerate(cameras)}
        self.offset = np.array([world_offset_ned_m[0], world_offset_ned_m[1], 0.0])
        self._next_k = [0] * len(self.models)
        self._hist: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._sinks: list[FrameSink] = []
        self.frames = {s.name: 0 for s in cameras}
        self.render_s = 0.0                               # wall time spent capturing (profiling)
        warm_up(renderer)                                 # compile now, not inside the first frame

    def add_sink(self, sink: FrameSink) -> None:
        self._sinks.append(sink)

    def camera_id(self, name: str) -> int:
        return self.ids[name]

    # ------------------------------------------------------------------ poses
    def _state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        h = self._hist
        if t_s <= h[0][0]:
            return h[0][1], h[0][2]
        for (ta, qa, pa), (tb, qb, pb) in zip(h, list(h)[1:]):
            if ta <= t_s <= tb:
                s = (t_s - ta) / (tb - ta) if tb > ta else 0.0
                if np.dot(qa, qb) < 0:
                    qb = -qb
                q = (1 - s) * qa + s * qb
                return q / np.linalg.norm(q), (1 - s) * pa + s * pb
        return h[-1][1], h[-1][2]

    def on_state(self, t_us: int, q_wxyz, p_ned_m) -> None:
        """The state at t_us (after an advance): capture every frame whose exposure has closed."""
        import time
        t_s = t_us * 1e-6
        self._hist.append((t_s, np.array(q_wxyz, dtype=float), np.array(p_ned_m, dtype=float) + self.offset))
        while len(self._hist) > 2 and self._hist[1][0] < t_s - HISTORY_S:
            self._hist.popleft()
        for i, m in enumerate(self.models):
            while True:
                if not m.spec.exposure_closed(self._next_k[i], t_s):
                    break
                t_open = self._next_k[i] / m.spec.rate_hz
                self._next_k[i] += 1
                if t_open < self._hist[0][0] - 1e-9:
                    continue                                  # before the rig started: no pose to render
                w0 = time.perf_counter()
                frame = m.capture(t_open, self._state_at)
                self.render_s += time.perf_counter() - w0
                self.frames[m.spec.name] += 1
                self._emit(frame)

    def _emit(self, frame: Frame) -> None:
        for sink in list(self._sinks):
            try:
                sink(frame)
            except Exception as exc:          # one broken consumer must not stop the simulation
                log.error("camera %s: frame sink %s failed (%s: %s); it gets no more frames",
                          frame.camera, getattr(sink, "__qualname__", sink), type(exc).__name__, exc)
                self._sinks.remove(sink)


def frame_link_sink(sender, rig: CameraRig) -> FrameSink:
    """Frames onto a frame link (common.framelink.FrameSender), camera id = index in the airframe."""
    from common.framelink import MONO8, WireFrame

    def sink(frame: Frame) -> None:
        sender.send(WireFrame(frame.t_ns, rig.camera_id(frame.camera), MONO8, frame.image))
    return sink

