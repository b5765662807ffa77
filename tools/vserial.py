"""``sfly vserial``: a virtual serial cable made of two pseudo-terminals.

Like ``socat pty,raw,echo=0 pty,raw,echo=0``: two ptys in raw mode whose
master sides are joined by a relay, so whatever a program writes to one slave
device (e.g. /dev/pts/7) comes out of the other. Give one path to the HIL
bridge and the other to the autopilot (``/dev/pts/7,921600``) and they talk
as over a USB serial cable. The baud rate is accepted but not emulated: a pty
moves bytes as fast as the relay copies them.

`TcpSerialRelay` is the other half of a cable whose far end is a TCP socket (``socat
TCP-LISTEN:4560 /dev/pts/N,raw``): it opens one side of a pair as its client and serves its
bytes on a TCP port, so a program that speaks TCP (PX4 SITL's simulator link, a client of
4560) talks to one that opens a serial device (``sfly bridge --autopilot /dev/pts/M,921600``)
through the pty's framing. ``sfly vserial --tcp HOST:PORT`` prints the one device path.

A side nobody has open behaves like an unplugged cable end: the kernel reports
EIO on its master, the relay drops what would go to it, and polls until a
client opens the slave again, so clients may close and reopen either side
at will.
"""
from __future__ import annotations

import argparse
import errno
import logging
import os
import select
import signal
import socket
import sys
import threading
import time
import tty
from typing import Sequence

from common.errors import SflyError
from common.sched import VEHICLE_NICE, process_nice

log = logging.getLogger(__name__)

CLOSED_POLL_S = 0.02            # how often a side with no client is probed
PENDING_MAX_BYTES = 64 * 1024   # per direction, while a client does not read
READ_CHUNK_BYTES = 4096


class _Side:
    def __init__(self, label: str) -> None:
        self.label = label
        master, slave = os.openpty()
        try:
            tty.setraw(slave)                 # raw, no echo; kept after the slave is closed
            self.path = os.ttyname(slave)
        finally:
            os.close(slave)                   # hold no slave open: EIO tells us "no client"
        os.set_blocking(master, False)
        self.master = master
        self.client_open = False              # learnt from the master: EIO = no client
        self.pending = bytearray()            # bytes for this side's client, not yet taken
        self.next_probe = 0.0
        self.rx_bytes = 0                     # read from this side's client
        self.dropped_bytes = 0                # meant for this side, dropped (no client / full)


class VirtualSerialPair:
    """Two raw ptys joined by a relay thread. Use as a context manager:

        with VirtualSerialPair() as (path_a, path_b): ...
    """

    def __init__(self, *, symlinks: Sequence[str] | None = None) -> None:
        self._sides: tuple[_Side, _Side] | None = None
        self._symlinks = list(symlinks or [])
        if self._symlinks and len(self._symlinks) != 2:
            raise SflyError(f"vserial: need two symlink paths, got {len(self._symlinks)}")
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = -1, -1

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "VirtualSerialPair":
        if self._thread is not None:
            return self
        try:
            self._sides = (_Side("a"), _Side("b"))
        except OSError as exc:
            raise SflyError(f"vserial: cannot create a pty pair ({exc.strerror or exc})") from None
        for target, link in zip((s.path for s in self._sides), self._symlinks):
            try:
                if os.path.islink(link):
                    os.unlink(link)
                os.symlink(target, link)
            except OSError as exc:
                self._close_fds()
                raise SflyError(f"vserial: cannot create symlink {link} ({exc.strerror or exc})") from None
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._thread = threading.Thread(target=self._relay, name="vserial-relay", daemon=True)
        self._thread.start()
        log.info("virtual serial pair %s <-> %s", *self.paths)
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        self._thread = None
        self._close_fds()

    close = stop

    def _close_fds(self) -> None:
        for link in self._symlinks:
            try:
                if os.path.islink(link):
                    os.unlink(link)
            except OSError:
                pass
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1
        if self._sides:
            for side in self._sides:
                os.close(side.master)
        self._sides = None

    def __enter__(self) -> tuple[str, str]:
        self.start()
        return self.paths

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def paths(self) -> tuple[str, str]:
        """The two device paths (the symlinks, if any were asked for)."""
        if self._sides is None:
            raise SflyError("vserial: pair is not started")
        if self._symlinks:
            return self._symlinks[0], self._symlinks[1]
        return self._sides[0].path, self._sides[1].path

    @property
    def device_paths(self) -> tuple[str, str]:
        """The /dev/pts/N paths behind paths."""
        if self._sides is None:
            raise SflyError("vserial: pair is not started")
        return self._sides[0].path, self._sides[1].path

    @property
    def clients_open(self) -> tuple[bool, bool]:
        """Whether each side has a client, as the relay last saw it."""
        a, b = self._sides or (None, None)
        return (False, False) if a is None else (a.client_open, b.client_open)

    def stats(self) -> dict[str, int]:
        a, b = self._sides or (None, None)
        return {} if a is None else {
            "a_to_b_bytes": a.rx_bytes, "b_to_a_bytes": b.rx_bytes,
            "dropped_to_a_bytes": a.dropped_bytes, "dropped_to_b_bytes": b.dropped_bytes}

    # ------------------------------------------------------------------ relay
    def _relay(self) -> None:
        # a wire does not wait for the CPU: this thread ahead of ordinary work when the OS allows
        # (Linux keeps a niceness per thread: the rest of the process keeps its own)
        process_nice(VEHICLE_NICE)
        a, b = self._sides
        peer = {a: b, b: a}
        try:
            for side in (a, b):
                self._pump(side, peer[side])
            while not self._stop.is_set():
                readers = [self._wake_r] + [s.master for s in (a, b) if s.client_open]
                writers = [s.master for s in (a, b) if s.client_open and s.pending]
                now = time.monotonic()
                closed = [s for s in (a, b) if not s.client_open]
                timeout = None if not closed else max(0.0, min(s.next_probe for s in closed) - now)
                try:
                    r, w, _ = select.select(readers, writers, [], timeout)
                except InterruptedError:
                    continue
                if self._wake_r in r:
                    break
                now = time.monotonic()
                for side in (a, b):
                    if side.master in w:
                        self._flush(side)
                    if side.master in r or (not side.client_open and now >= side.next_probe):
                        self._pump(side, peer[side])
        except Exception:                    # never die silently: the cable would just go dead
            log.exception("vserial relay failed")

    def _pump(self, src: _Side, dst: _Side) -> None:
        """Move what src's client wrote to dst's client; track src's client state."""
        for _ in range(16):
            try:
                data = os.read(src.master, READ_CHUNK_BYTES)
            except BlockingIOError:
                self._set_open(src, True)
                return
            except OSError as exc:
                if exc.errno != errno.EIO:
                    raise
                self._set_open(src, False)   # no client on src's slave: wait and retry
                src.next_probe = time.monotonic() + CLOSED_POLL_S
                return
            self._set_open(src, True)
            if not data:
                return
            src.rx_bytes += len(data)
            self._deliver(dst, data)

    def _set_open(self, side: _Side, is_open: bool) -> None:
        if side.client_open != is_open:
            side.client_open = is_open
            log.debug("vserial side %s (%s): client %s", side.label, side.path,
                      "opened" if is_open else "closed")
            if not is_open and side.pending:
                side.dropped_bytes += len(side.pending)
                side.pending.clear()

    def _deliver(self, dst: _Side, data: bytes) -> None:
        if not dst.client_open:
            self._pump(dst, self._sides[0] if dst is self._sides[1] else self._sides[1])
        if not dst.client_open:
            dst.dropped_bytes += len(data)   # like a serial line with nobody listening
            return
        if len(dst.pending) + len(data) > PENDING_MAX_BYTES:
            dst.dropped_bytes += len(data)   # client not reading: a UART would overrun too
            return
        dst.pending += data
        self._flush(dst)

    def _flush(self, dst: _Side) -> None:
        while dst.pending:
            try:
                n = os.write(dst.master, dst.pending)
            except BlockingIOError:
                return
            except OSError as exc:
                if exc.errno != errno.EIO:
                    raise
                self._set_open(dst, False)
                return
            del dst.pending[:n]


class TcpSerialRelay:
    """A virtual serial pair whose side b is relayed to a TCP server socket on `host:port`
    (one client at a time, the next accepted when it leaves; bytes for a side with nobody on it
    are dropped and counted, as on a cable). `path` is side a's device, for the serial program.
    Use as a context manager."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.pair = VirtualSerialPair()
        self._srv: socket.socket | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.tcp_to_serial_bytes = self.serial_to_tcp_bytes = self.dropped_bytes = 0
        self.clients = 0

    def start(self) -> "TcpSerialRelay":
        try:
            srv = socket.create_server((self.host, self.port), reuse_port=False)
        except OSError as exc:
            raise SflyError(f"vserial: cannot listen on tcp {self.host}:{self.port} ({exc.strerror or exc})") from None
        srv.setblocking(False)
        self._srv = srv
        self.port = srv.getsockname()[1]
        self.pair.start()
        b = self.pair.device_paths[1]
        self._fd = os.open(b, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self._fd)
        self._thread = threading.Thread(target=self._run, name="vserial-tcp", daemon=True)
        self._thread.start()
        log.info("tcp %s:%d <-> %s", self.host, self.port, self.path)
        return self

    @property
    def path(self) -> str:
        return self.pair.paths[0]

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._thread = None
        os.close(self._fd)
        self._srv.close()
        self.pair.stop()

    def __enter__(self) -> "TcpSerialRelay":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        process_nice(VEHICLE_NICE)          # (as the pair's relay)
        conn: socket.socket | None = None
        to_tcp = bytearray()
        to_serial = bytearray()
        try:
            while not self._stop.is_set():
                readers = [self._srv, self._fd] + ([conn] if conn is not None else [])
                writers = ([conn] if conn is not None and to_tcp else []) + ([self._fd] if to_serial else [])
                r, w, _ = select.select(readers, writers, [], 0.05)
                if self._srv in r:
                    new, _ = self._srv.accept()
                    if conn is not None:
                        new.close()                      # one client at a time
                    else:
                        new.setblocking(False)
                        new.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                        conn = new
                        self.clients += 1
                if self._fd in r:
                    try:
                        data = os.read(self._fd, READ_CHUNK_BYTES)
                    except (BlockingIOError, InterruptedError):
                        data = b""
                    if data:
                        self.serial_to_tcp_bytes += len(data)
                        if conn is None or len(to_tcp) + len(data) > PENDING_MAX_BYTES:
                            self.dropped_bytes += len(data)
                        else:
                            to_tcp += data
                if conn is not None and conn in r:
                    try:
                        data = conn.recv(READ_CHUNK_BYTES)
                    except (BlockingIOError, InterruptedError):
                        data = None
                    except OSError:
                        data = b""
                    if data == b"":                          # the client left
                        conn.close()
                        conn = None
                        self.dropped_bytes += len(to_tcp)
                        to_tcp.clear()
                    elif data:
                        self.tcp_to_serial_bytes += len(data)
                        if len(to_serial) + len(data) > PENDING_MAX_BYTES:
                            self.dropped_bytes += len(data)
                        else:
                            to_serial += data
                if conn is not None and to_tcp:
                    try:
                        del to_tcp[:conn.send(to_tcp)]
                    except (BlockingIOError, InterruptedError):
                        pass
                    except OSError:
                        conn.close()
                        conn = None
                if to_serial:
                    try:
                        del to_serial[:os.write(self._fd, to_serial)]
                    except (BlockingIOError, InterruptedError):
                        pass
        except Exception:                    # never die silently: the cable would just go dead
            log.exception("vserial tcp relay failed")
        finally:
            if conn is not None:
                conn.close()


def main(argv: Sequence[str] | None = None) -> int:
    """sfly vserial [--link PATH_A PATH_B]: print two device paths, relay until SIGINT/SIGTERM."""
    parser = argparse.ArgumentParser(
        prog="sfly vserial",
        description="Create a virtual serial cable (two raw ptys joined by a relay); "
                    "print its two device paths, one per line, and run until SIGINT/SIGTERM.")
    parser.add_argument("--link", nargs=2, metavar=("PATH_A", "PATH_B"),
                        help="also create symlinks with these names and print them instead")
    parser.add_argument("--tcp", metavar="HOST:PORT", help="the cable's other end is a TCP server on HOST:PORT "
                        "(e.g. 127.0.0.1:4560, where PX4 SITL connects): print the one device path")
    parser.add_argument("-v", "--verbose", action="store_true", help="log to stderr")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.verbose:
        logging.basicConfig(level=logging.DEBUG, format="%(asctime)s %(name)s: %(message)s")

    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, on_signal)
        except ValueError:        # not the main thread: the caller stops us some other way
            pass
    try:
        if args.tcp:
            host, _, port = args.tcp.rpartition(":")
            if not host or not port.isdigit() or not 0 <= int(port) < 65536:
                print(f"sfly vserial: --tcp {args.tcp}: expected HOST:PORT, e.g. 127.0.0.1:4560", file=sys.stderr)
                return 2
            pair = TcpSerialRelay(host, int(port))
        else:
            pair = VirtualSerialPair(symlinks=args.link)
        try:
            pair.start()
        except SflyError as exc:
            print(f"sfly vserial: {exc}", file=sys.stderr)
            return 1
        try:
            try:
                if args.tcp:
                    print(pair.path, flush=True)
                else:
                    print(pair.paths[0])
                    print(pair.paths[1], flush=True)
            except OSError:           # stdout closed: nobody can learn the paths
                return 1
            while not stop.is_set():
                stop.wait(0.5)
        finally:
            pair.stop()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
