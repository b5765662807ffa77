"""`sfly faultproxy`: a faulty link between two nodes, seeded.

    sfly faultproxy --listen udpin:127.0.0.1:14560 --to udpout:127.0.0.1:14550 --loss 0.3 --seed 1
    sfly faultproxy --listen tcpin:127.0.0.1:4561 --to tcp:127.0.0.1:4560 --corrupt 0.01 --delay-ms 2
    sfly faultproxy --scenario faults.toml          # every [[link_faults]] of the scenario

It sits where a link would be: a node that would talk to `--to` talks to `--listen` instead
(the GCS's UDP port, the HIL link's TCP port, the companion's, the ground link's), and every
datagram (UDP) or every chunk of the byte stream as it is read (TCP, as a radio modem carries a
serial line) goes through the faults, in both directions, each with its own seeded stream of
draws:

- loss: dropped;
- duplicate: sent twice;
- reorder: held back and sent after the next one;
- corrupt: one byte flipped (the receiver's CRC must catch it);
- delay_ms + jitter_ms: sent that much later (uniform jitter; with jitter a later datagram can
  overtake an earlier one, as on a radio link);
- cuts: from t to t + duration seconds after the proxy started, nothing passes either way.

UDP replies go back to the most recent sender on the listening side (as `udpin:` does); TCP
takes one client at a time and connects to `--to` for it. Counters per direction say what was
done (`FaultProxy.stats()`, and the one summary line at the end). With the same seed and the
same input, the same datagrams are lost: the draws depend only on the order of the input.
"""
from __future__ import annotations

import argparse
import heapq
import logging
import random
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

from common.errors import SflyError

log = logging.getLogger(__name__)

READ_CHUNK_BYTES = 65536
MAX_HELD_BYTES = 4 << 20                 # per direction in flight (delayed, held): beyond it, dropped and counted


class FaultError(SflyError):
    """A fault proxy that cannot be set up."""


@dataclass(frozen=True)
class LinkFaults:
    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    cuts: tuple[tuple[float, float], ...] = ()     # (start s, duration s) after the proxy started

    def validate(self) -> "LinkFaults":
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise FaultError(f"{name} {v}: a probability, 0..1")
        for name in ("delay_ms", "jitter_ms"):
            v = getattr(self, name)
            if not 0.0 <= v <= 60_000.0:
                raise FaultError(f"{name} {v}: 0..60000 ms")
        for t, d in self.cuts:
            if not (t >= 0.0 and d > 0.0):
                raise FaultError(f"cut at {t} s for {d} s: start >= 0, duration > 0")
        return self

    def cut_at(self, t_s: float) -> bool:
        return any(t <= t_s < t + d for t, d in self.cuts)


@dataclass
class DirectionStats:
    packets: int = 0
    passed: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    cut: int = 0
    overflow: int = 0                 # dropped: too much held in flight
    bytes_in: int = 0
    bytes_out: int = 0


@dataclass
class _Direction:
    faults: LinkFaults
    rng: random.Random
    stats: DirectionStats = field(default_factory=DirectionStats)
    held: bytes | None = None          # reorder: waiting for the next one
    queue: list = field(default_factory=list)     # heap of (due, seq, data)
    queued_bytes: int = 0
    seq: int = 0


def _parse(url: str, listen: bool) -> tuple[str, str, int]:
    kind, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    want = ("udpin", "tcpin") if listen else ("udpout", "tcp")
    if kind not in want or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise FaultError(f"{'--listen' if listen else '--to'} {url!r}: expected {' or '.join(k + ':HOST:PORT' for k in want)}")
    return kind, host, int(port)


class FaultProxy:
    """See the module docstring. `start()` runs it in a thread; `stop()` ends it."""

    def __init__(self, listen: str, to: str, faults: LinkFaults = LinkFaults(), *, seed: int = 0,
                 back: LinkFaults | None = None):
        lk, lh, lp = _parse(listen, True)
        tk, th, tp = _parse(to, False)
        if (lk == "udpin") != (tk == "udpout"):
            raise FaultError(f"--listen {listen} and --to {to}: both UDP (udpin/udpout) or both TCP (tcpin/tcp)")
        self.udp = lk == "udpin"
        self.listen_addr, self.to_addr = (lh, lp), (th, tp)
        base = random.Random(seed)
        self.fwd = _Direction(faults.validate(), random.Random(base.getrandbits(64)))       # listen -> to
        self.rev = _Direction((back or faults).validate(), random.Random(base.getrandbits(64)))   # to -> listen
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0 = time.monotonic()
        self.clients = 0
        try:
            if self.udp:
                self._lsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._lsock.bind(self.listen_addr)
                self._tsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._tsock.bind((th if th not in ("0.0.0.0", "") else "127.0.0.1", 0))
            else:
                self._lsock = socket.create_server(self.listen_addr)
                self._tsock = None
        except OSError as exc:
            raise FaultError(f"cannot listen on {listen} ({exc.strerror or exc})") from None
        self.listen_addr = self._lsock.getsockname()[:2]
        self._client_addr = None             # UDP: the most recent sender on the listening side
        self._conn = None                    # TCP: the client, and our connection to --to
        self._up = None

    @property
    def port(self) -> int:
        return self.listen_addr[1]

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "FaultProxy":
        self.t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="faultproxy", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for s in (self._lsock, self._tsock, self._conn, self._up):
            if s is not None:
                s.close()

    def __enter__(self) -> "FaultProxy":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def stats(self) -> dict:
        return {"forward": vars(self.fwd.stats).copy(), "back": vars(self.rev.stats).copy(), "clients": self.clients}

    # ------------------------------------------------------------------ faults
    def _offer(self, d: _Direction, data: bytes, now: float) -> None:
        """One datagram or chunk into direction d: what the faults make of it goes to d.queue."""
        st, f, rng = d.stats, d.faults, d.rng
        st.packets += 1
        st.bytes_in += len(data)
        # the draws are made in a fixed order for every input, whatever it meets
        r_loss, r_dup, r_reorder, r_corrupt = rng.random(), rng.random(), rng.random(), rng.random()
        r_pos, r_bit, r_jit = rng.random(), rng.randrange(8), rng.random()
        if f.cut_at(now - self.t0):
            st.cut += 1
            return
        if r_loss < f.loss:
            st.lost += 1
            return
        if r_corrupt < f.corrupt and data:
            b = bytearray(data)
            b[int(r_pos * len(b))] ^= 1 << r_bit
            data = bytes(b)
            st.corrupted += 1
        if r_reorder < f.reorder and d.held is None:
            d.held = data
            st.reordered += 1
            return
        out = [data] + ([data] if r_dup < f.duplicate else [])
        st.duplicated += len(out) - 1
        if d.held is not None:
            out.append(d.held)
            d.held = None
        due = now + 1e-3 * (f.delay_ms + f.jitter_ms * r_jit)
        for x in out:
            if d.queued_bytes + len(x) > MAX_HELD_BYTES:
                st.overflow += 1
                continue
            d.seq += 1
            heapq.heappush(d.queue, (due, d.seq, x))
            d.queued_bytes += len(x)

    def _due(self, d: _Direction, now: float) -> list[bytes]:
        out = []
        while d.queue and d.queue[0][0] <= now:
            _, _, x = heapq.heappop(d.queue)
            d.queued_bytes -= len(x)
            out.append(x)
        return out

    # ------------------------------------------------------------------ the loop
    def _run(self) -> None:
        try:
            self._loop_udp() if self.udp else self._loop_tcp()
        except Exception:                      # never die silently: the link would just go dead
            log.exception("fault proxy failed")

    def _timeout(self) -> float:
        dues = [d.queue[0][0] for d in (self.fwd, self.rev) if d.queue]
        return 0.05 if not dues else max(0.0, min(min(dues) - time.monotonic(), 0.05))

    def _loop_udp(self) -> None:
        ls, ts = self._lsock, self._tsock
        ls.setblocking(False)
        ts.setblocking(False)
        while not self._stop.is_set():
            r, _, _ = select.select([ls, ts], [], [], self._timeout())
            now = time.monotonic()
            for _ in range(256):
                try:
                    data, addr = ls.recvfrom(READ_CHUNK_BYTES)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                if addr != self._client_addr:
                    self._client_addr = addr
                    self.clients += 1
                self._offer(self.fwd, data, now)
            for _ in range(256):
                try:
                    data, _ = ts.recvfrom(READ_CHUNK_BYTES)
                except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                    break
                except OSError:
                    break
                self._offer(self.rev, data, now)
            for x in self._due(self.fwd, now):
                self._send_udp(ts, x, self.to_addr, self.fwd.stats)
            for x in self._due(self.rev, now):
                if self._client_addr is not None:
                    self._send_udp(ls, x, self._client_addr, self.rev.stats)

    @staticmethod
    def _send_udp(sock, data: bytes, addr, st: DirectionStats) -> None:
        try:
            sock.sendto(data, addr)
            st.passed += 1
            st.bytes_out += len(data)
        except OSError:                         # nobody there (ICMP refused), buffer full: lost as on a link
            st.overflow += 1

    def _loop_tcp(self) -> None:
        ls = self._lsock
        ls.setblocking(False)
        pending = {id(self.fwd): bytearray(), id(self.rev): bytearray()}
        while not self._stop.is_set():
            socks = [ls] + [s for s in (self._conn, self._up) if s is not None]
            want_w = [s for s, d in ((self._up, self.fwd), (self._conn, self.rev))
                      if s is not None and pending[id(d)]]
            r, w, _ = select.select(socks, want_w, [], self._timeout())
            now = time.monotonic()
            if ls in r:
                try:
                    c, _ = ls.accept()
                except OSError:
                    c = None
                if c is not None and self._conn is not None:
                    c.close()                       # one client at a time
                elif c is not None:
                    try:
                        up = socket.create_connection(self.to_addr, timeout=3.0)
                    except OSError as exc:
                        log.warning("fault proxy: cannot reach %s:%d (%s): client refused", *self.to_addr,
                                    exc.strerror or exc)
                        c.close()
                    else:
                        for s in (c, up):
                            s.setblocking(False)
                            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                        self._conn, self._up = c, up
                        self.clients += 1
            for s, d in ((self._conn, self.fwd), (self._up, self.rev)):
                if s is not None and s in r:
                    try:
                        data = s.recv(READ_CHUNK_BYTES)
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError:
                        data = b""
                    if not data:                    # one side left: the other is hung up too
                        self._hang_up(pending)
                        break
                    self._offer(d, data, now)
            for s, d in ((self._up, self.fwd), (self._conn, self.rev)):
                buf = pending[id(d)]
                for x in self._due(d, now):
                    buf += x
                    d.stats.passed += 1
                    d.stats.bytes_out += len(x)
                if s is not None and buf:
                    try:
                        del buf[:s.send(buf)]
                    except (BlockingIOError, InterruptedError):
                        pass
                    except OSError:
                        self._hang_up(pending)
                elif s is None:
                    buf.clear()

    def _hang_up(self, pending) -> None:
        for s in (self._conn, self._up):
            if s is not None:
                s.close()
        self._conn = self._up = None
        for buf in pending.values():
            buf.clear()


def _cut(text: str) -> tuple[float, float]:
    t, _, d = text.partition(":")
    try:
        return float(t), float(d)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--cut {text!r}: expected START:DURATION in seconds, e.g. 10:5") from None


def from_scenario(sc) -> list[FaultProxy]:
    """A proxy for every [[link_faults]] of a scenario (common.config.LinkFaultStep), each seeded
    with the scenario's seed plus its own."""
    import dataclasses
    out = []
    try:
        for i, f in enumerate(sc.link_faults):
            kw = {k.name: float(getattr(f, k.name)) for k in dataclasses.fields(LinkFaults) if k.name != "cuts"}
            faults = LinkFaults(**kw, cuts=tuple((float(c[0]), float(c[1])) for c in f.cuts))
            out.append(FaultProxy(f.listen, f.to, faults, seed=sc.seed + int(f.seed)))
    except (TypeError, ValueError, IndexError, FaultError) as exc:
        for p in out:
            p.stop()
        raise FaultError(f"[[link_faults]] #{i + 1}: {exc}") from None
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="sfly faultproxy", description=__doc__.split("\n\n")[0])
    ap.add_argument("--listen", help="where the node connects instead: udpin:HOST:PORT or tcpin:HOST:PORT")
    ap.add_argument("--to", help="the node it stands for: udpout:HOST:PORT or tcp:HOST:PORT")
    ap.add_argument("--scenario", help="a scenario TOML file: a proxy for each of its [[link_faults]]")
    ap.add_argument("--loss", type=float, default=0.0, help="probability a datagram / chunk is dropped")
    ap.add_argument("--duplicate", type=float, default=0.0)
    ap.add_argument("--reorder", type=float, default=0.0)
    ap.add_argument("--corrupt", type=float, default=0.0, help="probability one of its bytes is flipped")
    ap.add_argument("--delay-ms", type=float, default=0.0)
    ap.add_argument("--jitter-ms", type=float, default=0.0)
    ap.add_argument("--cut", type=_cut, action="append", default=[], metavar="START:DURATION",
                    help="nothing passes from START for DURATION seconds after the proxy started (repeatable)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, help="stop after this many seconds (default: until Ctrl-C)")
    args = ap.parse_args(argv)
    from common.config import load_scenario
    from tools.cli import _Stop
    try:
        if args.scenario:
            if args.listen or args.to:
                raise FaultError("--scenario or --listen/--to, not both")
            proxies = from_scenario(load_scenario(args.scenario))
            if not proxies:
                raise FaultError(f"scenario {args.scenario} has no [[link_faults]]")
        else:
            if not (args.listen and args.to):
                raise FaultError("--listen and --to name the link (or --scenario a file of [[link_faults]])")
            faults = LinkFaults(args.loss, args.duplicate, args.reorder, args.corrupt, args.delay_ms, args.jitter_ms,
                                tuple(args.cut))
            proxies = [FaultProxy(args.listen, args.to, faults, seed=args.seed)]
    except SflyError as exc:
        print(f"sfly faultproxy: error: {exc}", file=sys.stderr)
        return 1
    stop = _Stop()
    for p in proxies:
        p.start()
        print(f"faultproxy: {p.listen_addr[0]}:{p.port} -> {p.to_addr[0]}:{p.to_addr[1]}", flush=True)
    t_end = None if args.duration is None else time.monotonic() + args.duration
    try:
        while not stop() and (t_end is None or time.monotonic() < t_end):
            time.sleep(0.1)
    finally:
        for p in proxies:
            p.stop()
    for p in proxies:
        s = p.stats()
        f, b = s["forward"], s["back"]
        print(f"faultproxy: {p.port}: forward {f['packets']} in, {f['passed']} out, {f['lost']} lost, "
              f"{f['corrupted']} corrupted, {f['duplicated']} duplicated, {f['reordered']} reordered, {f['cut']} cut; "
              f"back {b['packets']} in, {b['passed']} out, {b['lost']} lost, {b['corrupted']} corrupted, "
              f"{b['duplicated']} duplicated, {b['reordered']} reordered, {b['cut']} cut")
    return 0


if __name__ == "__main__":
    sys.exit(main())
