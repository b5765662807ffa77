"""Lockstep between the FCU and a companion computer in another process, over their MAVLink link.

In one process the companion's nodes run after every HIL exchange and the FCU handles what they
sent at the next one. Across processes the same order is kept by TIMESYNC markers on the link
(MAVLink's TIMESYNC: tc1 = 0 is a request, an answer carries the responder's time in tc1 and
echoes the request's ts1):

- tick: after each HIL exchange in which it sent the companion anything (on any of its links),
  the FCU sends TIMESYNC(tc1 = 0, ts1 = t ns) on each of them. Everything it sent the companion
  for that exchange went before it. The companion's nodes act only on what they receive, so they
  run only at such exchanges, in one process as in two (about 230 of the 1000 a second:
  HIGHRES_IMU at 200 Hz and the other streams).
- ready: the companion handles everything before the tick, runs its nodes, and answers
  TIMESYNC(tc1 = its time ns, ts1 = t ns). Everything it sent in reply went before the answer.
- hello: on connecting, the companion sends TIMESYNC(tc1 = 1, ts1 = -1): ready for the first
  exchange.
- The FCU handles the link's messages only at its HIL exchanges: at each one after a tick, those
  that came before the companion's ready for it (its hello at the first exchange), waiting for
  it. The companion sends nothing between a ready and the next tick.

So the FCU and the companion see each other's messages at the same exchanges whatever the wall
time, as in one process, and a seed gives the same flight. The FCU waits for its companion as
the bridge waits for the FCU; a companion that leaves (its link closed) or never comes (within
`join_timeout_s` of wall time) is reported once, and the FCU goes on without it (its offboard
and vision failsafes then act as they would on a real vehicle).
"""
from __future__ import annotations

import logging
import time
from collections import deque

log = logging.getLogger(__name__)

HELLO_TS1 = -1
WAIT_REPORT_S = 30.0          # a long wait (the companion waiting for its ground station) is said, not an error


def is_marker(msg) -> bool:
    return msg.get_type() == "TIMESYNC"


class FcuGate:
    """The FCU's end of a lockstep link (`ep`, a common.mavlink_io.MavEndpoint)."""

    def __init__(self, ep, *, join_timeout_s: float = 60.0, name: str = "companion"):
        self.ep = ep
        self.name = name
        self.join_timeout_s = join_timeout_s
        self._held: deque = deque()
        self._expect = HELLO_TS1            # the ready (its ts1) to wait for at the next exchange; None: none
        self.tx_at_tick = 0                 # ep.tx_messages after the last tick (what the FCU sent since)
        self.ticks = 0
        self.state = "joining"              # joining, locked, gone
        self.waits = 0                      # exchanges whose ready had not come when they began
        self.wait_s = 0.0                   # wall time spent waiting
        self._t0 = time.monotonic()

    @property
    def live(self) -> bool:
        return self.state != "gone"

    def buffer(self) -> None:
        """Between exchanges: keep what arrives for the next one (a ready, once it is due)."""
        if self._expect is not None:
            self._held.extend(self.ep.receive())

    def due(self, t_us: int) -> list:
        """At the exchange of time t_us: what the companion sent for it (waiting for its ready)."""
        if self._expect is None and self.state != "gone":
            return []                        # no tick last exchange: the companion has not run since its ready
        self._held.extend(self.ep.receive())
        if self.state == "gone":
            out = [m for m in self._held if not is_marker(m)]
            self._held.clear()
            return out
        w0 = time.monotonic()
        said = w0
        waited = False
        while True:
            out = []
            while self._held:
                m = self._held.popleft()
                if is_marker(m):
                    if m.tc1 != 0 and m.ts1 == self._expect:
                        self._expect = None
                        if self.state == "joining":
                            self.state = "locked"
                            log.info("%s on %s: in lockstep from t = %.3f s", self.name, self.ep.link.url, t_us * 1e-6)
                        self._account(w0, waited)
                        return out
                    continue                      # a stale or foreign TIMESYNC: not ours to act on
                out.append(m)
            self._held.extendleft(reversed(out))
            now = time.monotonic()
            if self.state == "joining" and now - self._t0 > self.join_timeout_s:
                log.error("%s: nobody on %s after %.0f s: flying without it", self.name, self.ep.link.url,
                          self.join_timeout_s)
                return self._leave(w0, waited)
            if self.state == "locked" and not self.ep.link.connected:
                log.warning("%s on %s gone at t = %.3f s: the FCU goes on without it", self.name,
                            self.ep.link.url, t_us * 1e-6)
                return self._leave(w0, waited)
            if now - said >= WAIT_REPORT_S:
                log.info("%s: waiting for it for %.0f s at t = %.3f s", self.name, now - w0, t_us * 1e-6)
                said = now
            waited = True
            self.ep.wait(0.05)
            self._held.extend(self.ep.receive())

    def _account(self, w0: float, waited: bool) -> None:
        self.wait_s += time.monotonic() - w0
        self.waits += waited

    def _leave(self, w0: float, waited: bool) -> list:
        self.state = "gone"
        self._account(w0, waited)
        out = [m for m in self._held if not is_marker(m)]
        self._held.clear()
        return out

    @property
    def sent_since_tick(self) -> bool:
        return self.ep.tx_messages != self.tx_at_tick

    def tick(self, t_us: int) -> None:
        """After the exchange of time t_us: everything for it has been sent."""
        if self.state == "gone":
            return
        m = self.ep.mav
        self.ep.send(m.timesync_encode(0, t_us * 1000))
        self._expect = t_us * 1000
        self.tx_at_tick = self.ep.tx_messages
        self.ticks += 1

    def stats(self) -> dict:
        return {"state": self.state, "ticks": self.ticks, "waits": self.waits, "wait_s": round(self.wait_s, 3)}


class CompanionEnd:
    """The companion's end of a lockstep link: an endpoint for its nodes whose receive() gives what
    the FCU sent up to its last tick (CompanionSync moves it on)."""

    def __init__(self, ep):
        self.ep = ep
        self._held: deque = deque()
        self._released: list = []
        self.tick_ns: int | None = None       # the tick reached and not yet answered

    # the nodes' view: an endpoint
    @property
    def mav(self):
        return self.ep.mav

    @property
    def link(self):
        return self.ep.link

    def send(self, msg) -> None:
        self.ep.send(msg)

    def receive(self) -> list:
        out, self._released = self._released, []
        return out

    def stats(self) -> dict:
        return self.ep.stats()

    # the lockstep
    def poll(self) -> bool:
        """Read; True once the next tick has come (what came before it released)."""
        if self.tick_ns is not None:
            return True
        self._held.extend(self.ep.receive())
        while self._held:
            m = self._held.popleft()
            if is_marker(m):
                if m.tc1 == 0:
                    self.tick_ns = m.ts1
                    return True
                continue
            self._released.append(m)
        return False

    @property
    def gone(self) -> bool:
        return self.ep.link.peer_left

    def ready(self) -> None:
        """Answer the tick reached: everything for it has been sent."""
        t = self.tick_ns
        self.ep.send(self.ep.mav.timesync_encode(max(1, t + 1), t))
        self.tick_ns = None


class LockstepFrames:
    """Camera frames from the bridge's frame link (common.framelink.FrameReceiver) for a companion
    in lockstep: an exchange's frames are released with it, as in one process. Frame n of a
    camera belongs to the first exchange by which its exposure closed (CameraSpec.exposure_closed):
    the link carries every frame in order (a lossless FrameSender), so the companion knows which
    frames an exchange brings and waits for them. A companion.camera FrameSource."""

    def __init__(self, receiver, specs):
        self.receiver = receiver
        self.specs = list(specs)                   # index = camera id (the airframe's order)
        self._next = [0] * len(self.specs)         # frames due by the tick reached, per camera
        self._got = [0] * len(self.specs)          # frames received, per camera
        self._waiting: deque = deque()             # (camera id, index, frame) not yet released
        self._released: list = []

    def poll(self) -> None:
        for f in self.receiver.receive():
            if f.camera_id >= len(self.specs):
                continue
            self._waiting.append((f.camera_id, self._got[f.camera_id], f))
            self._got[f.camera_id] += 1

    def complete(self, t_ns: int) -> bool:
        """Whether every frame of the exchanges up to t_ns has come; if so they are released."""
        t_s = (t_ns // 1000) * 1e-6                # as the bridge's rig computes it from its t_us
        for i, spec in enumerate(self.specs):
            while spec.exposure_closed(self._next[i], t_s):
                self._next[i] += 1
        if any(g < n for g, n in zip(self._got, self._next)):
            return False
        from companion.camera import CameraFrame
        while self._waiting and self._waiting[0][1] < self._next[self._waiting[0][0]]:
            cam, _, f = self._waiting.popleft()
            self._released.append(CameraFrame(f.t_ns, self.specs[cam].name, f.data))
        return True

    def frames(self):
        out, self._released = self._released, []
        yield from out

    @property
    def gone(self) -> bool:
        return self.receiver.link.peer_left


class CompanionSync:
    """The companion process's side of the lockstep: its links to the FCU (CompanionEnd each) and
    the frames. advance() waits for the FCU's next tick on every link and for the frames of that
    exchange; ready() answers it once the nodes have run."""

    def __init__(self, ends: list[CompanionEnd], frames: LockstepFrames | None = None):
        self.ends = ends
        self.frames = frames
        self.waits_s = 0.0

    def hello(self) -> None:
        for e in self.ends:
            e.ep.send(e.ep.mav.timesync_encode(1, HELLO_TS1))

    def advance(self, timeout_s: float | None = None) -> int | None:
        """The next tick's time (ns); None once the FCU has gone (or timeout_s of wall time passed)."""
        import select
        w0 = time.monotonic()
        try:
            while True:
                if self.frames is not None:
                    self.frames.poll()
                ticks = [e.tick_ns for e in self.ends if e.poll()]
                if len(ticks) == len(self.ends):
                    t = ticks[0]
                    if any(x != t for x in ticks):
                        raise RuntimeError(f"lockstep: the FCU's links are at different ticks {ticks}")
                    if self.frames is None or self.frames.complete(t):
                        for e in self.ends:          # the step's messages go out in one send, at ready()
                            e.ep.link.cork()
                        return t
                    if self.frames.gone:
                        return None
                if any(e.gone for e in self.ends):
                    return None
                if timeout_s is not None and time.monotonic() - w0 >= timeout_s:
                    return None
                fds = [fd for fd in [e.ep.link.fileno() for e in self.ends]
                       + [self.frames.receiver.link.fileno() if self.frames is not None else None] if fd is not None]
                if fds:
                    try:
                        select.select(fds, [], [], 0.05)
                    except (OSError, ValueError):
                        time.sleep(0.001)
                else:
                    time.sleep(0.005)
        finally:
            self.waits_s += time.monotonic() - w0

    def ready(self) -> None:
        for e in self.ends:
            e.ready()
            e.ep.link.uncork()
