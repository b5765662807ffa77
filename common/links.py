"""Byte links addressed by URLs in pymavlink's spelling.

    udpin:HOST:PORT     bind; replies go to the most recent sender (udp: is an alias)
    udpout:HOST:PORT    send to HOST:PORT; replies arrive on the same ephemeral socket
    tcp:HOST:PORT       client; connects (and reconnects) without blocking the caller
    tcpin:HOST:PORT     server; serves one client at a time, accepts the next when it leaves
    DEVICE[,BAUD]       serial device via pyserial, raw 8N1, non-blocking
    serial:DEVICE[:BAUD]
    memory_pair()       in-process byte pipe (both ends), for nodes sharing a process
    SharedLink(link)    one link, a view of it per component of one computer (mavlink-router's job)

A link moves bytes, never objects: framing and parsing belong to
common.mavlink_io. Every transport is one small class implementing the Link
protocol; parse_url() is the only place that knows the URL grammar and
open_link() the only place that maps a kind to a class.

Contract shared by all links:
  * write() never blocks for long and never raises for I/O trouble: when the
    peer is not (yet) connected or the OS buffer is full, the bytes are dropped
    and counted in tx_dropped_bytes. Stream links (tcp, tcpin, serial) keep the
    tail of a partially sent write in a small queue, so only whole writes are
    ever dropped and the byte stream never gets a hole in the middle of a frame.
  * read() is non-blocking and returns whatever is available, b"" if nothing.
  * wait_readable(timeout_s) blocks at most timeout_s; True means read() may
    now return data (or notice a state change such as a closed peer).
  * fileno() is the descriptor to select() on; it may change when a stream
    link reconnects, so fetch it again after every read(). None if there is none.
  * Counters: rx_bytes, tx_bytes (handed to the OS or peer), tx_dropped_bytes.
"""
from __future__ import annotations

import errno
import logging
import os
import re
import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

from common.errors import LinkError

log = logging.getLogger(__name__)

LinkKind = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]

DEFAULT_BAUD = 115200               # pymavlink's default for serial devices
RETRY_INTERVAL_S = 0.5              # reconnect / reopen period for tcp and serial
CONNECT_TIMEOUT_S = 3.0             # give up on one TCP connect attempt after this
RECONNECT_HOLDOFF_S = 0.05          # first retry after a drop (no tight loop if the server kicks us)
TX_QUEUE_MAX_BYTES = 64 * 1024      # tail of partial writes on stream links
MEMORY_PIPE_MAX_BYTES = 1 << 20     # per direction, like a generous socket buffer
READ_CHUNK_BYTES = 65536
MAX_DATAGRAMS_PER_READ = 256
DROP_WARNING_INTERVAL_S = 5.0

_EXPECTED = "expected udpin:, udpout:, udp:, tcp:, tcpin:, or a serial device path[,baud]"
_NET_SCHEMES: dict[str, LinkKind] = {
    "udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpin": "tcpin"}
_SERVER_KINDS = ("udpin", "tcpin")   # port 0 allowed: the OS picks one (see local_address)
_WINDOWS_COM = re.compile(r"COM\d+", re.IGNORECASE)
_WOULD_BLOCK = (BlockingIOError, InterruptedError)


@runtime_checkable
class Link(Protocol):
    url: str
    rx_bytes: int
    tx_bytes: int
    tx_dropped_bytes: int

    def write(self, data: bytes) -> None: ...
    def read(self) -> bytes: ...
    def wait_readable(self, timeout_s: float) -> bool: ...
    def fileno(self) -> int | None: ...
    def cork(self) -> None: ...
    def uncork(self) -> None: ...
    @property
    def connected(self) -> bool: ...
    @property
    def peer_left(self) -> bool: ...
    def close(self) -> None: ...


# --------------------------------------------------------------------------- URLs

@dataclass(frozen=True)
class LinkSpec:
    kind: LinkKind
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None


def parse_url(url: str) -> LinkSpec:
    """Parse a link URL; raise LinkError naming the URL and the problem."""
    if not isinstance(url, str) or not url.strip():
        raise LinkError(f"empty link URL {url!r}: {_EXPECTED}")
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    low = scheme.lower()
    if sep and low in _NET_SCHEMES:
        return _parse_net(url, scheme, _NET_SCHEMES[low], rest)
    if sep and low == "serial":
        return _parse_serial(url, rest, colon_baud=True)
    if text.startswith(("/", "./", "../")) or _WINDOWS_COM.fullmatch(text.partition(",")[0]):
        return _parse_serial(url, text, colon_baud=False)
    raise LinkError(f"unknown link URL {url!r}: {_EXPECTED}")


def _parse_net(url: str, scheme: str, kind: LinkKind, rest: str) -> LinkSpec:
    hint = f"expected {scheme}:HOST:PORT"
    if rest.startswith("["):                       # [IPv6]:PORT
        host, bracket, tail = rest[1:].partition("]")
        if not bracket:
            raise LinkError(f"link URL {url!r}: unterminated '[' in host ({hint})")
        sep, port_s = tail[:1] == ":", tail[1:]
        if tail and not sep:
            raise LinkError(f"link URL {url!r}: junk {tail!r} after host ({hint})")
    else:
        host, colon, port_s = rest.rpartition(":")
        sep = bool(colon)
        if not sep:
            host, port_s = rest, ""
    if not sep and host.isdigit():
        raise LinkError(f"link URL {url!r}: missing host ({hint})")
    if not sep or not port_s:
        raise LinkError(f"link URL {url!r}: missing port ({hint})")
    if not host:
        raise LinkError(f"link URL {url!r}: missing host ({hint})")
    low = 0 if kind in _SERVER_KINDS else 1
    port = int(port_s) if port_s.isascii() and port_s.isdigit() else -1
    if not low <= port <= 65535:
        raise LinkError(f"link URL {url!r}: bad port {port_s!r} (expected an integer {low}-65535)")
    return LinkSpec(kind=kind, host=host, port=port)


def _parse_serial(url: str, rest: str, *, colon_baud: bool) -> LinkSpec:
    device, comma, baud_s = rest.partition(",")
    if not comma and colon_baud:
        head, colon, tail = rest.rpartition(":")
        if colon and tail.isdigit():               # serial:/dev/ttyUSB0:921600
            device, comma, baud_s = head, colon, tail
    device = device.strip()
    if not device:
        raise LinkError(f"link URL {url!r}: missing serial device (expected DEVICE[,BAUD] or serial:DEVICE:BAUD)")
    if not comma:
        return LinkSpec(kind="serial", device=device, baud=DEFAULT_BAUD)
    baud_s = baud_s.strip()
    baud = int(baud_s) if baud_s.isascii() and baud_s.isdigit() else 0
    if baud <= 0:
        raise LinkError(f"link URL {url!r}: bad baud rate {baud_s!r} (expected a positive integer)")
    return LinkSpec(kind="serial", device=device, baud=baud)


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port the OS has just handed out on 127.0.0.1 (bound to 0, then released): for a child
    process to listen on, so that two runs on one machine do not collide."""
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def open_link(url: str) -> Link:
    """Open the link a URL names. A bad URL, an unknown host, a busy or
    unbindable address and a missing or unopenable serial device raise
    LinkError. A tcp: server that is not up yet is not an error: the link
    connects when it appears."""
    spec = parse_url(url)
    if spec.kind == "udpin":
        return UdpInLink(spec.host, spec.port, url=url)
    if spec.kind == "udpout":
        return UdpOutLink(spec.host, spec.port, url=url)
    if spec.kind == "tcp":
        return TcpClientLink(spec.host, spec.port, url=url)
    if spec.kind == "tcpin":
        return TcpServerLink(spec.host, spec.port, url=url)
    return SerialLink(spec.device, spec.baud, url=url)


# --------------------------------------------------------------------------- common

class _LinkBase:
    def __init__(self, url: str) -> None:
        self.url = url
        self.rx_bytes = 0
        self.tx_bytes = 0
        self.tx_dropped_bytes = 0
        self._closed = False
        self._last_drop_warning = -1e9
        self._dropped_since_warning = 0
        self._was_up = False

    def _drop(self, nbytes: int, why: str) -> None:
        self.tx_dropped_bytes += nbytes
        self._dropped_since_warning += nbytes
        now = time.monotonic()
        if now - self._last_drop_warning >= DROP_WARNING_INTERVAL_S:
            log.warning("%s: dropping output (%s): %d bytes since the last report",
                        self.url, why, self._dropped_since_warning)
            self._last_drop_warning = now
            self._dropped_since_warning = 0
        else:
            log.debug("%s: dropped %d bytes (%s)", self.url, nbytes, why)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def peer_left(self) -> bool:
        """True when the link had a peer (was seen connected) and has none now: the question a
        lockstep end asks of a partner that stopped answering. A server link that accepts a new
        peer is no longer left."""
        up = self.connected
        self._was_up |= up
        return self._was_up and not up

    def cork(self) -> None:
        """Hold writes until uncork() (stream links: one send for a burst of small messages)."""

    def uncork(self) -> None:
        """Send what cork() held."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else ("connected" if self.connected else "waiting")
        return f"<{type(self).__name__} {self.url!r} {state}>"

    connected = False  # overridden by every transport


def _select_readable(fd: int | None, timeout_s: float) -> bool:
    if fd is None:
        time.sleep(max(0.0, timeout_s))
        return False
    try:
        r, _, _ = select.select([fd], [], [], max(0.0, timeout_s))
    except (OSError, ValueError):          # closed under our feet
        return False
    return bool(r)


def _resolve(url: str, host: str, port: int, socktype: int, *, passive: bool):
    """(family, sockaddr) for host:port, preferring IPv4 like pymavlink does."""
    flags = socket.AI_PASSIVE if passive else 0
    try:
        infos = socket.getaddrinfo(host, port, type=socktype, flags=flags)
    except socket.gaierror as exc:
        raise LinkError(f"link URL {url!r}: cannot resolve host {host!r} ({exc.strerror})") from None
    info = next((i for i in infos if i[0] == socket.AF_INET), infos[0])
    return info[0], info[4]


def _bind(sock: socket.socket, url: str, addr) -> None:
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise LinkError(f"link URL {url!r}: address already in use") from None
        raise LinkError(f"link URL {url!r}: cannot bind {addr[0]}:{addr[1]} ({exc.strerror})") from None


# --------------------------------------------------------------------------- UDP

class _UdpLink(_LinkBase):
    _sock: socket.socket
    peer: tuple | None

    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) actually bound; with port 0 in the URL, the OS's choice."""
        return self._local_address

    def fileno(self) -> int | None:
        return None if self._closed else self._sock.fileno()

    def wait_readable(self, timeout_s: float) -> bool:
        return _select_readable(self.fileno(), timeout_s)

    def read(self) -> bytes:
        if self._closed:
            return b""
        chunks = []
        for _ in range(MAX_DATAGRAMS_PER_READ):
            try:
                data, addr = self._sock.recvfrom(65535)
            except _WOULD_BLOCK:
                break
            except OSError as exc:         # e.g. ICMP errors surfacing on some OSes
                log.debug("%s: recvfrom: %s", self.url, exc)
                continue
            self._on_datagram(addr)
            chunks.append(data)
        data = b"".join(chunks)
        self.rx_bytes += len(data)
        return data

    def _on_datagram(self, addr) -> None:
        pass

    def write(self, data: bytes) -> None:
        if not data:
            return
        if self._closed or self.peer is None:
            self._drop(len(data), "closed" if self._closed else "no peer yet")
            return
        try:
            sent = self._sock.sendto(data, self.peer)
        except _WOULD_BLOCK:
            self._drop(len(data), "socket buffer full")
        except OSError as exc:             # ENOBUFS, ENETUNREACH, EMSGSIZE, ...
            self._drop(len(data), f"sendto: {exc.strerror or exc}")
        else:
            self.tx_bytes += sent

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._sock.close()


class UdpInLink(_UdpLink):
    """Bound UDP socket. Learns its peer from the first datagram and replies
    there; if another sender takes over, replies follow the latest one (as
    pymavlink's udpin does). Writes before any datagram arrived are dropped.

    SO_REUSEADDR is deliberately not set: for UDP on Linux it would let a second
    process bind the same port and silently split the traffic, and UDP has no
    TIME_WAIT that would need it."""

    def __init__(self, host: str, port: int, *, url: str | None = None) -> None:
        super().__init__(url or f"udpin:{host}:{port}")
        family, addr = _resolve(self.url, host, port, socket.SOCK_DGRAM, passive=True)
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        _bind(self._sock, self.url, addr)
        self._local_address = self._sock.getsockname()[:2]
        self.peer = None
        log.info("%s: listening on %s:%d", self.url, *self._local_address)

    def _on_datagram(self, addr) -> None:
        if addr != self.peer:
            log.info("%s: peer is %s:%d", self.url, addr[0], addr[1])
            self.peer = addr

    @property
    def connected(self) -> bool:
        return not self._closed and self.peer is not None


class UdpOutLink(_UdpLink):
    """UDP socket sending to a fixed address; replies come back to the same
    ephemeral port from whoever answers."""

    def __init__(self, host: str, port: int, *, url: str | None = None) -> None:
        super().__init__(url or f"udpout:{host}:{port}")
        family, addr = _resolve(self.url, host, port, socket.SOCK_DGRAM, passive=False)
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)   # udpout:x.x.x.255:P
        _bind(self._sock, self.url, ("::" if family == socket.AF_INET6 else "0.0.0.0", 0))
        self._local_address = self._sock.getsockname()[:2]
        self.peer = addr

    @property
    def connected(self) -> bool:
        return not self._closed


# --------------------------------------------------------------------------- streams

class _StreamLink(_LinkBase):
    """Shared logic of connection-oriented links (tcp, tcpin, serial).

    Subclasses implement _ensure() (connect/accept/reopen without blocking;
    True when a connection is up), _send_some(), _recv_some() (None on EOF),
    _active_fd(), _hang_up() and _waitable() (descriptor/event to wait on
    while down)."""

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self._lock = threading.RLock()
        self._txq = bytearray()
        self.tx_queue_max_bytes = TX_QUEUE_MAX_BYTES    # raised by users of large messages (camera frames)
        self._corked = False

    # -- subclass hooks
    def _ensure(self) -> bool: raise NotImplementedError
    def _send_some(self, data) -> int: raise NotImplementedError
    def _recv_some(self) -> bytes | None: raise NotImplementedError
    def _active_fd(self) -> int | None: raise NotImplementedError
    def _hang_up(self) -> None: raise NotImplementedError

    def _waitable(self) -> tuple[int | None, bool, float]:
        """While down: (fd, wait_for_writable, max_wait_s). fd None = just sleep."""
        return None, False, RETRY_INTERVAL_S

    # -- shared behaviour
    def _live(self) -> bool:
        ok = self._ensure()
        self._was_up |= ok                     # peer_left: it had one
        return ok

    def _broken(self, why: str) -> None:
        if self._txq:
            self._drop(len(self._txq), why)
            self._txq.clear()
        log.info("%s: disconnected (%s)", self.url, why)
        self._hang_up()

    def _flush(self) -> bool:
        """Send queued bytes; False if the connection broke."""
        while self._txq:
            try:
                n = self._send_some(self._txq)
            except _WOULD_BLOCK:
                return True
            except OSError as exc:
                self._broken(exc.strerror or str(exc))
                return False
            if n <= 0:
                return True
            self.tx_bytes += n
            del self._txq[:n]
        return True

    @property
    def connected(self) -> bool:
        with self._lock:
            return not self._closed and self._live()

    def write(self, data: bytes) -> None:
        if not data:
            return
        with self._lock:
            if self._closed or not self._live():
                self._drop(len(data), "closed" if self._closed else "not connected")
                return
            if self._txq and not self._corked and not self._flush():
                self._drop(len(data), "connection lost")
                return
            if len(self._txq) + len(data) > self.tx_queue_max_bytes:
                self._drop(len(data), "output buffer full")
                return
            self._txq += data
            if not self._corked:
                self._flush()

    def cork(self) -> None:
        self._corked = True

    def uncork(self) -> None:
        with self._lock:
            self._corked = False
            if self._txq and not self._closed and self._live():
                self._flush()

    def read(self) -> bytes:
        with self._lock:
            if self._closed or not self._live():
                return b""
            if self._txq and not self._corked and not self._flush():
                return b""
            chunks = []
            for _ in range(16):
                try:
                    data = self._recv_some()
                except _WOULD_BLOCK:
                    break
                except OSError as exc:
                    self._broken(exc.strerror or str(exc))
                    break
                if data is None:
                    self._broken("peer closed")
                    break
                if not data:
                    break
                chunks.append(data)
                if len(data) < READ_CHUNK_BYTES:
                    break
            out = b"".join(chunks)
            self.rx_bytes += len(out)
            return out

    def flush_pending(self) -> bool:
        """Push queued output without reading; True when nothing is left waiting."""
        with self._lock:
            if self._closed or not self._live():
                return False
            return not self._txq or (self._flush() and not self._txq)

    def fileno(self) -> int | None:
        with self._lock:
            if self._closed:
                return None
            self._live()
            fd = self._active_fd()
            if fd is not None:
                return fd
            wait_fd, for_write, _ = self._waitable()
            return None if for_write else wait_fd   # tcpin: the listener is readable on a new client

    def wait_readable(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            with self._lock:
                if self._closed:
                    return False
                up = self._live()
                fd = self._active_fd() if up else None
                if not up:
                    wait_fd, for_write, max_wait_s = self._waitable()
            remaining = deadline - time.monotonic()
            if up:
                return _select_readable(fd, remaining)
            if remaining <= 0:
                return False
            step = min(remaining, max_wait_s)
            if wait_fd is None:
                time.sleep(step)
                continue
            try:
                if for_write:
                    select.select([], [wait_fd], [wait_fd], step)
                else:
                    select.select([wait_fd], [], [], step)
            except (OSError, ValueError):
                time.sleep(min(step, 0.01))


def _tune_tcp(sock: socket.socket) -> None:
    sock.setblocking(False)
    try:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except OSError:
        pass


class TcpClientLink(_StreamLink):
    """TCP client. Connects in the background of the caller's own calls: each
    call advances a non-blocking connect, retried every retry_interval_s while
    the server is absent, and again after the server drops the connection."""

    def __init__(self, host: str, port: int, *, url: str | None = None,
                 retry_interval_s: float = RETRY_INTERVAL_S) -> None:
        super().__init__(url or f"tcp:{host}:{port}")
        self.retry_interval_s = retry_interval_s
        self._family, self._addr = _resolve(self.url, host, port, socket.SOCK_STREAM, passive=False)
        self._sock: socket.socket | None = None
        self._connecting_since: float | None = None   # None = connected (if _sock) or idle
        self._next_attempt = 0.0
        self._last_error: str | None = None
        with self._lock:
            self._ensure()

    @property
    def peer(self):
        return self._addr

    def _ensure(self) -> bool:
        if self._closed:
            return False
        now = time.monotonic()
        if self._sock is None:
            if now < self._next_attempt:
                return False
            self._next_attempt = now + self.retry_interval_s
            sock = socket.socket(self._family, socket.SOCK_STREAM)
            _tune_tcp(sock)
            err = sock.connect_ex(self._addr)
            if err == 0:
                return self._up(sock)
            if err not in (errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY, errno.EINTR):
                sock.close()
                self._attempt_failed(os.strerror(err))
                return False
            self._sock, self._connecting_since = sock, now
        if self._connecting_since is None:
            return True
        sock = self._sock
        try:
            _, w, x = select.select([], [sock], [sock], 0)
        except (OSError, ValueError):
            w = x = [sock]
        if not (w or x):
            if now - self._connecting_since > CONNECT_TIMEOUT_S:
                self._sock = self._connecting_since = None
                sock.close()
                self._attempt_failed("connect timed out")
            return False
        err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err:
            self._sock = self._connecting_since = None
            sock.close()
            self._attempt_failed(os.strerror(err))
            return False
        return self._up(sock)

    def _up(self, sock: socket.socket) -> bool:
        self._sock, self._connecting_since, self._last_error = sock, None, None
        log.info("%s: connected", self.url)
        return True

    def _attempt_failed(self, why: str) -> None:
        if why != self._last_error:
            log.info("%s: cannot connect (%s), retrying every %.1f s", self.url, why, self.retry_interval_s)
            self._last_error = why

    def _send_some(self, data) -> int:
        return self._sock.send(data)

    def _recv_some(self) -> bytes | None:
        data = self._sock.recv(READ_CHUNK_BYTES)
        return data if data else None

    def _active_fd(self) -> int | None:
        if self._sock is None or self._connecting_since is not None:
            return None
        return self._sock.fileno()

    def _waitable(self) -> tuple[int | None, bool, float]:
        if self._sock is not None:                       # connect in progress
            return self._sock.fileno(), True, 0.05
        return None, False, max(0.001, self._next_attempt - time.monotonic())

    def _hang_up(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock = self._connecting_since = None
        self._next_attempt = time.monotonic() + RECONNECT_HOLDOFF_S

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._hang_up()


class TcpServerLink(_StreamLink):
    """TCP server serving one client at a time; when it leaves, the next
    pending (or future) connection is accepted. SO_REUSEADDR is set so a
    restarted server can rebind while old connections sit in TIME_WAIT."""

    def __init__(self, host: str, port: int, *, url: str | None = None) -> None:
        super().__init__(url or f"tcpin:{host}:{port}")
        family, addr = _resolve(self.url, host, port, socket.SOCK_STREAM, passive=True)
        self._listener = socket.socket(family, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        _bind(self._listener, self.url, addr)
        self._listener.listen(4)
        self._listener.setblocking(False)
        self._local_address = self._listener.getsockname()[:2]
        self._client: socket.socket | None = None
        self.peer = None
        log.info("%s: listening on %s:%d", self.url, *self._local_address)

    @property
    def local_address(self) -> tuple[str, int]:
        return self._local_address

    def _ensure(self) -> bool:
        if self._closed:
            return False
        if self._client is not None:
            return True
        try:
            client, addr = self._listener.accept()
        except (_WOULD_BLOCK + (ConnectionAbortedError,)):
            return False
        except OSError as exc:
            log.debug("%s: accept: %s", self.url, exc)
            return False
        _tune_tcp(client)
        self._client, self.peer = client, addr
        log.info("%s: client %s:%d connected", self.url, addr[0], addr[1])
        return True

    def _send_some(self, data) -> int:
        return self._client.send(data)

    def _recv_some(self) -> bytes | None:
        data = self._client.recv(READ_CHUNK_BYTES)
        return data if data else None

    def _active_fd(self) -> int | None:
        return None if self._client is None else self._client.fileno()

    def _waitable(self) -> tuple[int | None, bool, float]:
        return self._listener.fileno(), False, 1.0

    def _hang_up(self) -> None:
        if self._client is not None:
            self._client.close()
        self._client = self.peer = None

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._hang_up()
                self._listener.close()


class SerialLink(_StreamLink):
    """Serial device (real UART, USB CDC/FTDI, pty) opened raw 8N1 with no flow
    control through pyserial, then driven non-blocking on its descriptor.
    If the device goes away (USB unplug, pty relay stopped) the link reports
    disconnected and tries to reopen it every retry_interval_s."""

    def __init__(self, device: str, baud: int = DEFAULT_BAUD, *, url: str | None = None,
                 retry_interval_s: float = RETRY_INTERVAL_S) -> None:
        super().__init__(url or f"{device},{baud}")
        self.device = device
        self.baud = baud
        self.retry_interval_s = retry_interval_s
        self._ser = None
        self._fd: int | None = None
        self._next_attempt = 0.0
        self._open()                          # first open: errors raise

    def _open(self) -> None:
        import termios  # POSIX only, like the descriptor-level I/O below

        import serial  # pyserial; imported here so network-only users need not have it

        if not os.path.exists(self.device):
            raise LinkError(f"serial device {self.device} not found (link URL {self.url!r})")
        ser = serial.Serial()
        ser.port = self.device
        ser.baudrate = self.baud
        ser.bytesize, ser.parity, ser.stopbits = serial.EIGHTBITS, serial.PARITY_NONE, serial.STOPBITS_ONE
        ser.xonxoff = ser.rtscts = ser.dsrdtr = False
        ser.timeout = 0
        ser.write_timeout = 0
        ser.exclusive = True
        try:
            ser.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            code = getattr(exc, "errno", None)
            if code == errno.ENOENT:
                why = "not found"
            elif code == errno.EACCES:
                why = "permission denied (is the user in the dialout group?)"
            elif code in (errno.EAGAIN, errno.EBUSY):
                why = "busy (opened by another process)"
            else:
                why = f"cannot be opened ({_one_line(exc)})"
            raise LinkError(f"serial device {self.device} {why} (link URL {self.url!r})") from None
        fd = ser.fileno()
        try:
            # pyserial leaves VMIN=0 for timeout=0, so an O_NONBLOCK read of an idle port and of
            # a hung-up one both return b"". With VMIN=1 idle gives EAGAIN and b"" means hang-up.
            attrs = termios.tcgetattr(fd)
            attrs[6][termios.VMIN], attrs[6][termios.VTIME] = 1, 0
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except termios.error as exc:
            ser.close()
            raise LinkError(f"serial device {self.device} cannot be configured "
                            f"({_one_line(exc)}) (link URL {self.url!r})") from None
        self._ser, self._fd = ser, fd
        log.info("%s: opened %s at %d baud", self.url, self.device, self.baud)

    def _ensure(self) -> bool:
        if self._closed:
            return False
        if self._fd is not None:
            return True
        now = time.monotonic()
        if now < self._next_attempt:
            return False
        self._next_attempt = now + self.retry_interval_s
        try:
            self._open()
        except LinkError as exc:
            log.debug("%s", exc)
            return False
        return True

    def _send_some(self, data) -> int:
        return os.write(self._fd, data)

    def _recv_some(self) -> bytes | None:
        data = os.read(self._fd, READ_CHUNK_BYTES)   # idle: BlockingIOError (VMIN=1)
        return data if data else None                # b"": hung up (device gone, pty closed)

    def _active_fd(self) -> int | None:
        return self._fd

    def _waitable(self) -> tuple[int | None, bool, float]:
        return None, False, max(0.001, self._next_attempt - time.monotonic())

    def _hang_up(self) -> None:
        ser, self._ser, self._fd = self._ser, None, None
        self._next_attempt = time.monotonic() + self.retry_interval_s
        if ser is not None:
            try:
                ser.close()
            except Exception as exc:     # pyserial may raise on a vanished device
                log.debug("%s: close: %s", self.url, exc)

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._hang_up()


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# --------------------------------------------------------------------------- memory

class _Pipe:
    """One direction of a memory pair: bounded byte buffer + condition, and a
    notification pipe (created on the first fileno() call) for select()."""

    def __init__(self, max_bytes: int) -> None:
        self.buf = bytearray()
        self.max_bytes = max_bytes
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)
        self.waiters = 0          # threads in wait_readable: only then does a write notify (at every tick)
        self.reader_closed = False
        self.writer_closed = False
        self.notify_r: int | None = None
        self.notify_w: int | None = None
        self.signalled = False

    def fileno(self) -> int:
        with self.cond:
            if self.notify_r is None:
                self.notify_r, self.notify_w = os.pipe()
                os.set_blocking(self.notify_r, False)
                os.set_blocking(self.notify_w, False)
                if self.buf or self.writer_closed:
                    self._signal()
            return self.notify_r

    def _signal(self) -> None:
        if self.notify_w is not None and not self.signalled:
            try:
                os.write(self.notify_w, b"\0")
                self.signalled = True
            except OSError:
                pass

    def _unsignal(self) -> None:
        if self.signalled:
            try:
                os.read(self.notify_r, 64)
            except OSError:
                pass
            self.signalled = False

    def close_fds(self) -> None:
        for fd in (self.notify_r, self.notify_w):
            if fd is not None:
                os.close(fd)
        self.notify_r = self.notify_w = None
        self.signalled = False


class MemoryLink(_LinkBase):
    """One end of an in-process byte pipe (see memory_pair)."""

    def __init__(self, url: str, rx: _Pipe, tx: _Pipe) -> None:
        super().__init__(url)
        self._rx, self._tx = rx, tx

    @property
    def connected(self) -> bool:
        return not self._closed and not self._tx.reader_closed

    def write(self, data: bytes) -> None:
        if not data:
            return
        tx = self._tx
        with tx.lock:                      # (the condition's own lock, without its Python-level methods)
            if self._closed or tx.reader_closed:
                why = "closed" if self._closed else "peer closed"
            elif len(tx.buf) + len(data) > tx.max_bytes:
                why = "peer's buffer full"
            else:
                tx.buf += data
                self.tx_bytes += len(data)
                if tx.notify_w is not None:
                    tx._signal()
                if tx.waiters:
                    tx.cond.notify_all()
                return
        self._drop(len(data), why)

    def read(self) -> bytes:
        rx = self._rx
        with rx.lock:
            if not rx.buf:
                return b""
            data = bytes(rx.buf)
            rx.buf.clear()
            if rx.signalled and not rx.writer_closed:
                rx._unsignal()
        self.rx_bytes += len(data)
        return data

    def wait_readable(self, timeout_s: float) -> bool:
        rx = self._rx
        with rx.cond:
            if not rx.buf and not self._closed:
                rx.waiters += 1
                try:
                    rx.cond.wait_for(lambda: rx.buf or rx.writer_closed or self._closed, max(0.0, timeout_s))
                finally:
                    rx.waiters -= 1
            return bool(rx.buf)

    def fileno(self) -> int | None:
        return None if self._closed else self._rx.fileno()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._rx.cond:                # we own the reading side's descriptors
            self._rx.reader_closed = True
            self._rx.buf.clear()
            self._rx.cond.notify_all()
            self._rx.close_fds()
        with self._tx.cond:
            self._tx.writer_closed = True
            self._tx._signal()             # wake a peer select()ing on us
            self._tx.cond.notify_all()
            if self._tx.reader_closed:
                self._tx.close_fds()


def memory_pair(name: str = "mem", *, max_bytes: int = MEMORY_PIPE_MAX_BYTES) -> tuple[MemoryLink, MemoryLink]:
    """Two connected in-process links: what one end writes, the other reads.
    Bytes are copied, so nodes sharing a process still exchange only bytes."""
    a_to_b, b_to_a = _Pipe(max_bytes), _Pipe(max_bytes)
    return (MemoryLink(f"memory:{name}/a", rx=b_to_a, tx=a_to_b),
            MemoryLink(f"memory:{name}/b", rx=a_to_b, tx=b_to_a))


class SharedLink:
    """One link shared by the MAVLink components of one computer, as mavlink-router shares a
    companion computer's serial port: each component gets a view (`view()`) that reads every
    byte that arrives on the link (each parses its own copy) and writes onto the link. A view's
    unread bytes are bounded by `max_unread_bytes`: beyond that the oldest are dropped and
    counted in its `rx_dropped_bytes`, so a component that stops reading cannot grow memory."""

    def __init__(self, link: Link, max_unread_bytes: int = MEMORY_PIPE_MAX_BYTES) -> None:
        self.link = link
        self.max_unread_bytes = max_unread_bytes
        self.views: list[_SharedView] = []
        self._lock = threading.Lock()

    def view(self, name: str) -> "_SharedView":
        v = _SharedView(self, f"{self.link.url}#{name}")
        self.views.append(v)
        return v

    def _pull(self) -> None:
        with self._lock:
            data = self.link.read()
            if not data:
                return
            for v in self.views:
                v._buf += data
                over = len(v._buf) - self.max_unread_bytes
                if over > 0:
                    del v._buf[:over]
                    v.rx_dropped_bytes += over

    def stats(self) -> dict:
        return {"url": self.link.url, "rx_bytes": self.link.rx_bytes, "tx_bytes": self.link.tx_bytes,
                "tx_dropped_bytes": self.link.tx_dropped_bytes,
                "rx_dropped_bytes": {v.url: v.rx_dropped_bytes for v in self.views}}

    def close(self) -> None:
        self.link.close()


class _SharedView:
    """A component's view of a SharedLink: the Link protocol over the shared one."""

    def __init__(self, shared: SharedLink, url: str) -> None:
        self.shared = shared
        self.url = url
        self._buf = bytearray()
        self.rx_bytes = 0
        self.rx_dropped_bytes = 0

    @property
    def tx_bytes(self) -> int:
        return self.shared.link.tx_bytes

    @property
    def tx_dropped_bytes(self) -> int:
        return self.shared.link.tx_dropped_bytes

    def write(self, data: bytes) -> None:
        self.shared.link.write(data)

    def read(self) -> bytes:
        self.shared._pull()
        if not self._buf:
            return b""
        data = bytes(self._buf)
        self._buf.clear()
        self.rx_bytes += len(data)
        return data

    def wait_readable(self, timeout_s: float) -> bool:
        return bool(self._buf) or self.shared.link.wait_readable(timeout_s)

    def fileno(self) -> int | None:
        return self.shared.link.fileno()

    def cork(self) -> None:
        self.shared.link.cork()

    def uncork(self) -> None:
        self.shared.link.uncork()

    @property
    def connected(self) -> bool:
        return self.shared.link.connected

    @property
    def peer_left(self) -> bool:
        return self.shared.link.peer_left

    def close(self) -> None:
        """A view closes nothing: the link is the SharedLink's to close."""
