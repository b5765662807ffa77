"""common.links: URL grammar, error messages, and every transport on real
loopback sockets / real ptys. Servers bind port 0 and tests read the port the
OS chose, so parallel runs on one machine never collide."""
from __future__ import annotations

import os
import select
import socket
import time

import pytest

from common.errors import LinkError, SflyError
from common.links import (DEFAULT_BAUD, Link, LinkSpec, MemoryLink, SerialLink, TcpClientLink,
                          TcpServerLink, UdpInLink, UdpOutLink, memory_pair, open_link, parse_url)
from conftest import wait_until
from tools.vserial import VirtualSerialPair

pytestmark = pytest.mark.timeout(30)


def read_exactly(link, nbytes: int, timeout_s: float = 3.0) -> bytes:
    got = bytearray()
    deadline = time.monotonic() + timeout_s
    while len(got) < nbytes and time.monotonic() < deadline:
        link.wait_readable(0.05)
        got += link.read()
    return bytes(got)


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- parsing

@pytest.mark.parametrize("url, spec", [
    ("udpin:0.0.0.0:14550", LinkSpec("udpin", host="0.0.0.0", port=14550)),
    ("udp:0.0.0.0:14550", LinkSpec("udpin", host="0.0.0.0", port=14550)),
    ("UDPIN:localhost:0", LinkSpec("udpin", host="localhost", port=0)),
    ("udpout:127.0.0.1:14550", LinkSpec("udpout", host="127.0.0.1", port=14550)),
    ("tcp:127.0.0.1:4560", LinkSpec("tcp", host="127.0.0.1", port=4560)),
    ("tcpin:0.0.0.0:4560", LinkSpec("tcpin", host="0.0.0.0", port=4560)),
    ("tcp:[::1]:4560", LinkSpec("tcp", host="::1", port=4560)),
    ("/dev/ttyUSB0,921600", LinkSpec("serial", device="/dev/ttyUSB0", baud=921600)),
    ("/dev/ttyUSB0", LinkSpec("serial", device="/dev/ttyUSB0", baud=DEFAULT_BAUD)),
    ("serial:/dev/ttyACM0:57600", LinkSpec("serial", device="/dev/ttyACM0", baud=57600)),
    ("serial:/dev/ttyACM0,57600", LinkSpec("serial", device="/dev/ttyACM0", baud=57600)),
    ("serial:/dev/ttyACM0", LinkSpec("serial", device="/dev/ttyACM0", baud=DEFAULT_BAUD)),
    ("./ttyV0,115200", LinkSpec("serial", device="./ttyV0", baud=115200)),
    ("COM3,57600", LinkSpec("serial", device="COM3", baud=57600)),
])
def test_parse_url(url, spec):
    assert parse_url(url) == spec


@pytest.mark.parametrize("url, message", [
    ("foo:1:2", "unknown link URL 'foo:1:2': expected udpin:, udpout:, udp:, tcp:, tcpin:, "
                "or a serial device path[,baud]"),
    ("ttyUSB0", "unknown link URL 'ttyUSB0': expected udpin:, udpout:, udp:, tcp:, tcpin:, "
                "or a serial device path[,baud]"),
    ("", "empty link URL '': expected udpin:, udpout:, udp:, tcp:, tcpin:, or a serial device path[,baud]"),
    ("udpin:0.0.0.0", "link URL 'udpin:0.0.0.0': missing port (expected udpin:HOST:PORT)"),
    ("tcp:127.0.0.1:", "link URL 'tcp:127.0.0.1:': missing port (expected tcp:HOST:PORT)"),
    ("udpout:14550", "link URL 'udpout:14550': missing host (expected udpout:HOST:PORT)"),
    ("tcpin::4560", "link URL 'tcpin::4560': missing host (expected tcpin:HOST:PORT)"),
    ("udp:0.0.0.0:abc", "link URL 'udp:0.0.0.0:abc': bad port 'abc' (expected an integer 0-65535)"),
    ("tcpin:0.0.0.0:65536", "link URL 'tcpin:0.0.0.0:65536': bad port '65536' (expected an integer 0-65535)"),
    ("tcp:127.0.0.1:0", "link URL 'tcp:127.0.0.1:0': bad port '0' (expected an integer 1-65535)"),
    ("udpout:127.0.0.1:-5", "link URL 'udpout:127.0.0.1:-5': bad port '-5' (expected an integer 1-65535)"),
    ("tcp:[::1:4560", "link URL 'tcp:[::1:4560': unterminated '[' in host (expected tcp:HOST:PORT)"),
    ("/dev/ttyUSB0,fast", "link URL '/dev/ttyUSB0,fast': bad baud rate 'fast' (expected a positive integer)"),
    ("/dev/ttyUSB0,", "link URL '/dev/ttyUSB0,': bad baud rate '' (expected a positive integer)"),
    ("/dev/ttyUSB0,0", "link URL '/dev/ttyUSB0,0': bad baud rate '0' (expected a positive integer)"),
    ("serial:", "link URL 'serial:': missing serial device (expected DEVICE[,BAUD] or serial:DEVICE:BAUD)"),
])
def test_parse_url_errors(url, message):
    with pytest.raises(LinkError) as info:
        parse_url(url)
    assert str(info.value) == message
    assert "\n" not in str(info.value)
    assert isinstance(info.value, SflyError)


def test_open_link_raises_parse_errors_too():
    with pytest.raises(LinkError, match="unknown link URL 'foo:1:2'"):
        open_link("foo:1:2")


def test_serial_device_not_found():
    with pytest.raises(LinkError) as info:
        open_link("/dev/ttyUSB9,921600")
    assert str(info.value).startswith("serial device /dev/ttyUSB9 not found")
    assert "'/dev/ttyUSB9,921600'" in str(info.value)


def test_serial_device_that_is_not_a_tty(tmp_path):
    path = tmp_path / "notatty"
    path.write_bytes(b"")
    with pytest.raises(LinkError, match=f"serial device {path} cannot be opened"):
        open_link(f"{path},57600")


def test_tcpin_address_in_use():
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen(1)
        port = holder.getsockname()[1]
        url = f"tcpin:127.0.0.1:{port}"
        with pytest.raises(LinkError) as info:
            open_link(url)
        assert str(info.value) == f"link URL '{url}': address already in use"


def test_udpin_address_in_use():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        url = f"udpin:127.0.0.1:{port}"
        with pytest.raises(LinkError) as info:
            open_link(url)
        assert str(info.value) == f"link URL '{url}': address already in use"


def test_udpin_twice_on_same_port_is_refused():
    with open_link("udpin:127.0.0.1:0") as first:
        port = first.local_address[1]
        with pytest.raises(LinkError, match="address already in use"):
            open_link(f"udpin:127.0.0.1:{port}")


def test_bind_to_an_address_that_is_not_ours():
    url = "udpin:192.0.2.1:0"                        # TEST-NET-1: never a local address
    with pytest.raises(LinkError) as info:
        open_link(url)
    assert str(info.value).startswith(f"link URL '{url}': cannot bind 192.0.2.1:0 (")


def test_open_link_picks_one_class_per_kind():
    with open_link("udpin:127.0.0.1:0") as a:
        assert type(a) is UdpInLink and isinstance(a, Link)
        with open_link(f"udpout:127.0.0.1:{a.local_address[1]}") as b:
            assert type(b) is UdpOutLink and isinstance(b, Link)
    with open_link("tcpin:127.0.0.1:0") as s:
        assert type(s) is TcpServerLink and isinstance(s, Link)
        with open_link(f"tcp:127.0.0.1:{s.local_address[1]}") as c:
            assert type(c) is TcpClientLink and isinstance(c, Link)
    a, b = memory_pair()
    assert type(a) is MemoryLink and isinstance(b, Link)


# --------------------------------------------------------------------------- UDP

def test_udp_round_trip_and_peer_learning():
    with open_link("udp:127.0.0.1:0") as server:
        port = server.local_address[1]
        assert port > 0 and not server.connected
        server.write(b"nobody yet")                  # no peer known: dropped, counted
        assert server.tx_dropped_bytes == 10 and server.tx_bytes == 0
        with open_link(f"udpout:127.0.0.1:{port}") as client:
            assert client.connected
            client.write(b"ping")
            assert read_exactly(server, 4) == b"ping"
            assert server.connected and server.peer == ("127.0.0.1", client.local_address[1])
            server.write(b"pong")
            assert read_exactly(client, 4) == b"pong"
            for i in range(50):                      # datagrams are concatenated in order
                client.write(b"%03d" % i)
            assert read_exactly(server, 150) == b"".join(b"%03d" % i for i in range(50))
            assert client.tx_bytes == 154 and server.rx_bytes == 154
            assert server.tx_bytes == 4 and client.rx_bytes == 4


def test_udp_read_is_non_blocking_and_wait_is_bounded():
    with open_link("udpin:127.0.0.1:0") as server:
        t0 = time.monotonic()
        assert server.read() == b""
        assert server.wait_readable(0.1) is False
        assert 0.08 <= time.monotonic() - t0 < 1.0
        fd = server.fileno()
        assert isinstance(fd, int)
    assert server.fileno() is None and server.read() == b""


def test_udpout_to_nobody_does_not_raise():
    port = free_tcp_port()                           # nothing listens on this UDP port (almost surely)
    with open_link(f"udpout:127.0.0.1:{port}") as client:
        for _ in range(5):
            client.write(b"hello?")
            client.read()
        assert client.tx_bytes + client.tx_dropped_bytes == 30


# --------------------------------------------------------------------------- TCP

def test_tcp_round_trip():
    with open_link("tcpin:127.0.0.1:0") as server:
        port = server.local_address[1]
        assert not server.connected
        with open_link(f"tcp:127.0.0.1:{port}") as client:
            assert wait_until(lambda: client.connected and server.connected)
            client.write(b"hello server")
            assert read_exactly(server, 12) == b"hello server"
            server.write(b"hello client")
            assert read_exactly(client, 12) == b"hello client"
            blob = os.urandom(200_000)
            for i in range(0, len(blob), 1000):       # bigger than one socket buffer round
                client.write(blob[i:i + 1000])
            got = bytearray()
            deadline = time.monotonic() + 5
            while len(got) < len(blob) and time.monotonic() < deadline:
                client.read()                          # lets the client flush its queue
                server.wait_readable(0.02)
                got += server.read()
            assert client.tx_dropped_bytes + len(got) == len(blob)
            assert bytes(got) == blob[:len(got)]       # only whole writes may be dropped ...
            assert client.tx_dropped_bytes % 1000 == 0  # ... never a piece of one


def test_tcp_client_does_not_block_without_server_and_connects_later():
    port = free_tcp_port()
    t0 = time.monotonic()
    client = TcpClientLink("127.0.0.1", port, retry_interval_s=0.05)
    assert time.monotonic() - t0 < 0.5
    try:
        assert not client.connected
        client.write(b"lost")
        assert client.tx_dropped_bytes == 4
        assert client.read() == b""
        t0 = time.monotonic()
        assert client.wait_readable(0.2) is False
        assert time.monotonic() - t0 < 1.0
        with TcpServerLink("127.0.0.1", port) as server:
            assert wait_until(lambda: client.connected, 3.0)
            client.write(b"found you")
            assert read_exactly(server, 9) == b"found you"
    finally:
        client.close()


def test_tcpin_accepts_next_client_after_one_drops():
    with open_link("tcpin:127.0.0.1:0") as server:
        port = server.local_address[1]
        first = open_link(f"tcp:127.0.0.1:{port}")
        assert wait_until(lambda: first.connected)
        first.write(b"one")
        assert read_exactly(server, 3) == b"one"
        second = open_link(f"tcp:127.0.0.1:{port}")  # queued while the first is served
        try:
            first.close()
            assert wait_until(lambda: (server.read(), server.connected)[1] and second.connected, 3.0)
            second.write(b"two")
            assert read_exactly(server, 3) == b"two"
            server.write(b"to second")
            assert read_exactly(second, 9) == b"to second"
        finally:
            second.close()


def test_peer_left_only_once_a_peer_was_there_and_went():
    """The lockstep's question: not before anyone came, not while connected, yes once it left
    (whether or not the link was asked while the peer was there: reads and writes note it)."""
    with open_link("tcpin:127.0.0.1:0") as server:
        assert not server.peer_left                         # nobody yet: still waiting, not left
        client = open_link(f"tcp:127.0.0.1:{server.local_address[1]}")
        client.write(b"hi")
        assert read_exactly(server, 2) == b"hi"
        assert not server.peer_left and not client.peer_left
        client.close()
        assert wait_until(lambda: (server.read(), server.peer_left)[1], 3.0)
    a, b = memory_pair("left")
    assert not a.peer_left
    b.close()
    assert a.peer_left


def test_tcp_client_reconnects_after_server_restart():
    server = open_link("tcpin:127.0.0.1:0")
    port = server.local_address[1]
    with open_link(f"tcp:127.0.0.1:{port}") as client:
        assert wait_until(lambda: client.connected and server.connected)
        server.write(b"first life")
        assert read_exactly(client, 10) == b"first life"
        server.close()                               # server goes away; its side is in TIME_WAIT
        assert wait_until(lambda: (client.read(), not client.connected)[1], 3.0)
        client.write(b"into the void")               # dropped while down
        assert client.tx_dropped_bytes >= 13
        with open_link(f"tcpin:127.0.0.1:{port}") as server2:   # SO_REUSEADDR makes this bind work
            assert wait_until(lambda: client.connected, 3.0)
            client.write(b"second life")
            assert read_exactly(server2, 11) == b"second life"
            server2.write(b"ack")
            assert read_exactly(client, 3) == b"ack"


def test_fileno_while_not_connected():
    with open_link("tcpin:127.0.0.1:0") as server:
        port = server.local_address[1]
        listener_fd = server.fileno()                 # readable when a client knocks
        assert isinstance(listener_fd, int)
        with open_link(f"tcp:127.0.0.1:{port}") as client:
            assert select.select([listener_fd], [], [], 2.0)[0] == [listener_fd]
            assert server.connected and server.fileno() != listener_fd
    dead = open_link(f"tcp:127.0.0.1:{free_tcp_port()}")
    try:
        assert dead.fileno() is None
    finally:
        dead.close()


def test_tcp_fileno_is_selectable():
    with open_link("tcpin:127.0.0.1:0") as server, \
            open_link(f"tcp:127.0.0.1:{server.local_address[1]}") as client:
        assert wait_until(lambda: client.connected and server.connected)
        client.write(b"x")
        r, _, _ = select.select([server.fileno()], [], [], 2.0)
        assert r and server.read() == b"x"


# --------------------------------------------------------------------------- serial

def test_serial_round_trip_over_virtual_pair_at_921600():
    with VirtualSerialPair() as (path_a, path_b):
        with open_link(f"{path_a},921600") as a, open_link(f"serial:{path_b}:921600") as b:
            assert isinstance(a, SerialLink) and a.baud == 921600 and b.baud == 921600
            assert a.connected and b.connected and isinstance(a.fileno(), int)
            a.write(b"to b")
            assert read_exactly(b, 4) == b"to b"
            b.write(b"to a")
            assert read_exactly(a, 4) == b"to a"
            blob = os.urandom(20_000)
            for i in range(0, len(blob), 500):
                a.write(blob[i:i + 500])
                a.read()
            got = bytearray()
            deadline = time.monotonic() + 5
            while len(got) < len(blob) and time.monotonic() < deadline:
                a.read()
                b.wait_readable(0.02)
                got += b.read()
            assert bytes(got) == blob
            assert a.tx_bytes == 20_004 and b.rx_bytes == 20_004


def test_serial_busy_when_opened_twice():
    with VirtualSerialPair() as (path_a, _):
        with open_link(f"{path_a},921600"):
            with pytest.raises(LinkError, match=f"serial device {path_a} busy"):
                open_link(f"{path_a},921600")


def test_serial_reports_disconnect_and_reopens(tmp_path):
    names = [str(tmp_path / "ttyA"), str(tmp_path / "ttyB")]   # stable names, like udev's
    pair = VirtualSerialPair(symlinks=names).start()
    a = SerialLink(names[0], 921600, retry_interval_s=0.05)
    b = SerialLink(names[1], 921600, retry_interval_s=0.05)
    try:
        a.write(b"hi")
        assert read_exactly(b, 2) == b"hi"
        pair.stop()                                   # the cable is pulled out
        assert wait_until(lambda: (a.read(), not a.connected)[1], 3.0)
        assert wait_until(lambda: (b.read(), not b.connected)[1], 3.0)   # noticed on read
        a.write(b"nobody")                            # no raise while the device is gone
        assert a.tx_dropped_bytes >= 6
        assert a.read() == b"" and a.wait_readable(0.05) is False
        pair = VirtualSerialPair(symlinks=names).start()   # ... and plugged in again
        assert wait_until(lambda: a.connected and b.connected, 3.0)
        a.write(b"back")
        assert read_exactly(b, 4) == b"back"
    finally:
        a.close()
        b.close()
        pair.stop()


# --------------------------------------------------------------------------- memory

def test_memory_pair_round_trip():
    a, b = memory_pair("test")
    assert a.url == "memory:test/a" and b.url == "memory:test/b"
    assert a.connected and b.connected
    assert b.read() == b""
    buf = bytearray(b"abc")
    a.write(buf)
    buf[:] = b"XYZ"                                  # bytes are copied, not shared
    assert b.read() == b"abc"
    b.write(b"back")
    assert a.wait_readable(1.0) and a.read() == b"back"
    assert (a.tx_bytes, a.rx_bytes, b.tx_bytes, b.rx_bytes) == (3, 4, 4, 3)


def test_memory_pair_wait_and_select():
    a, b = memory_pair()
    t0 = time.monotonic()
    assert b.wait_readable(0.05) is False
    assert time.monotonic() - t0 >= 0.04
    fd = b.fileno()
    assert select.select([fd], [], [], 0)[0] == []
    a.write(b"wake")
    assert select.select([fd], [], [], 1.0)[0] == [fd]
    assert b.read() == b"wake"
    assert select.select([fd], [], [], 0)[0] == []


def test_memory_pair_overflow_and_close():
    a, b = memory_pair(max_bytes=10)
    a.write(b"12345678")
    a.write(b"abc")                                  # would exceed 10: dropped whole
    assert a.tx_dropped_bytes == 3 and b.read() == b"12345678"
    b.close()
    assert not a.connected
    a.write(b"gone")
    assert a.tx_dropped_bytes == 7
    assert a.wait_readable(0.01) is False and a.read() == b""
    b.close()                                        # idempotent
    a.close()
