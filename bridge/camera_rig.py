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

In lockstep the rig renders in the bridge's thread, at the exchange where an exposure closes
(the simulation waits for it). Free-running (`sfly bridge --realtime`) the exchanges cannot
wait for a 20 ms render at 250 Hz, so `start_worker(wall_of)` moves the rendering to a thread
of its own: the exchange only hands it the exposure and the poses inside it (the renderer's
kernels release the GIL). A frame handed to the sinks more than a frame period after its
exposure closed (`wall_of(t_s)` maps simulation time to the wall clock) is counted late;
a frame whose exposure closes while the worker still has `MAX_BEHIND` to render is dropped,
oldest first, and counted.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from airframes.spec import CameraSpec
from bridge.camera import CameraModel, Frame, HeightFieldRenderer, warm_up
from common.errors import SflyError

log = logging.getLogger(__name__)

FrameSink = Callable[[Frame], None]
HISTORY_S = 0.25                 # poses kept: longer than any exposure plus one HIL period
RENDER_PRIORITY = 5              # worker: SCHED_FIFO priority, below the exchange loop's (bridge.hil)
MAX_BEHIND = 2                   # worker: frames waiting to be rendered before the oldest is dropped
RENDER_THREADS_ENV = "SFLY_RENDER_THREADS"   # numba threads a renderer uses (default 1: a vehicle a core)


def render_threads() -> int:
    """The numba threads the calling thread renders with: SFLY_RENDER_THREADS, default 1.

    One, because the camera budget is counted on one core and several vehicles run in processes
    of their own so that the cores add up: with numba's default (every core) a renderer's
    OpenMP threads spin between frames. Measured on this 2-core machine, a short vision flight
    (`sfly fly --nav vision`) took 53.4 s wall and 71 s CPU with two threads, 51.0 s and 52 s
    with one; a 20 s one-vehicle `sfly record` 31.8 s / 43 s against 32.5 s / 33 s. The frames
    are the same to the bit whatever the count (tests/test_camera.py)."""
    import os
    raw = os.environ.get(RENDER_THREADS_ENV, "").strip()
    try:
        n = int(raw) if raw else 1
    except ValueError:
        raise SflyError(f"{RENDER_THREADS_ENV}={raw!r}: a whole number of threads") from None
    if n < 1:
        raise SflyError(f"{RENDER_THREADS_ENV}={n}: at least 1")
    return n


def use_render_threads() -> None:
    """The calling thread's numba thread count for rendering (numba's count is per thread),
    at most what numba started with (NUMBA_NUM_THREADS)."""
    n = render_threads()
    try:
        import numba
        numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    except Exception:                       # (numba's threading layer may refuse: it renders as it is)
        pass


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
        self.late = 0                                     # worker: frames handed over more than a period late
        self.dropped = 0                                  # worker: frames dropped, the worker behind
        self.worst_late_s = 0.0
        self._jobs: deque | None = None                   # worker: (model index, t_open, t_close, poses)
        self._wake = threading.Event()
        self._worker: threading.Thread | None = None
        self._stop = False
        self._wall_of = None
        use_render_threads()                              # (lockstep: the rig renders in this thread)
        warm_up(renderer)                                 # compile now, not inside the first frame

    def add_sink(self, sink: FrameSink) -> None:
        self._sinks.append(sink)

    def camera_id(self, name: str) -> int:
        return self.ids[name]

    # ------------------------------------------------------------------ poses
    def _state_at(self, t_s: float, h=None) -> tuple[np.ndarray, np.ndarray]:
        h = self._hist if h is None else h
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
                if self._jobs is not None:
                    self._queue_job(i, t_open, t_s)
                    continue
                w0 = time.perf_counter()
                frame = m.capture(t_open, self._state_at)
                self.render_s += time.perf_counter() - w0
                self.frames[m.spec.name] += 1
                self._emit(frame)

    # ------------------------------------------------------------------ free-running: a render thread
    def start_worker(self, wall_of) -> None:
        """Render in a thread from now on; `wall_of(t_s)` is the wall-clock (time.monotonic) due
        time of simulation time t_s."""
        if self._worker is not None:
            return
        self._wall_of = wall_of
        self._jobs = deque()
        self._stop = False
        self._worker = threading.Thread(target=self._work, name="camera-rig", daemon=True)
        self._worker.start()

    def stop_worker(self, timeout_s: float = 2.0) -> None:
        """Render what is waiting (up to timeout_s) and stop the thread."""
        if self._worker is None:
            return
        self._stop = True
        self._wake.set()
        self._worker.join(timeout_s)
        self._worker = None

    def _queue_job(self, i: int, t_open: float, t_close: float) -> None:
        jobs = self._jobs
        while len(jobs) >= MAX_BEHIND:
            jobs.popleft()
            self.dropped += 1
        jobs.append((i, t_open, t_close, tuple(self._hist)))
        self._wake.set()

    def _work(self) -> None:
        jobs = self._jobs
        _render_thread_setup()
        while True:
            try:
                i, t_open, t_close, hist = jobs.popleft()
            except IndexError:
                if self._stop:
                    return
                self._wake.wait(0.05)
                self._wake.clear()
                continue
            m = self.models[i]
            w0 = time.perf_counter()
            try:
                frame = m.capture(t_open, lambda t, h=hist: self._state_at(t, h))
            except Exception as exc:                      # a render that fails must not stop the bridge
                log.error("camera %s: render failed (%s: %s)", m.spec.name, type(exc).__name__, exc)
                continue
            self.render_s += time.perf_counter() - w0
            self.frames[m.spec.name] += 1
            self._emit(frame)
            late = time.monotonic() - self._wall_of(t_close)
            if late > 1.0 / m.spec.rate_hz:
                self.late += 1
            self.worst_late_s = max(self.worst_late_s, late)

    def _emit(self, frame: Frame) -> None:
        for sink in list(self._sinks):
            try:
                sink(frame)
            except Exception as exc:          # one broken consumer must not stop the simulation
                log.error("camera %s: frame sink %s failed (%s: %s); it gets no more frames",
                          frame.camera, getattr(sink, "__qualname__", sink), type(exc).__name__, exc)
                self._sinks.remove(sink)


def _render_thread_setup() -> None:
    """The free-running render thread: its numba threads (`render_threads`, one by default:
    about 20 ms a cam0 frame, the camera budget, without a second core to share with the rest),
    under SCHED_FIFO below the exchange loop's priority when the OS allows it, so that a frame
    is handed over a render's time after its exposure whatever else runs."""
    from common.sched import thread_fifo
    use_render_threads()
    thread_fifo(RENDER_PRIORITY)            # (refused: the bridge has said so once for its exchange loop)


def frame_link_sink(sender, rig: CameraRig) -> FrameSink:
    """Frames onto a frame link (common.framelink.FrameSender), camera id = index in the airframe."""
    from common.framelink import MONO8, WireFrame

    def sink(frame: Frame) -> None:
        sender.send(WireFrame(frame.t_ns, rig.camera_id(frame.camera), MONO8, frame.image))
    return sink

