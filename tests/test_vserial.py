"""tools.vserial: real pty pairs, opened with pyserial at 921600 baud, both
in-process (VirtualSerialPair) and as the `python -m tools.vserial` command."""
from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import serial

from conftest import wait_until
from tools.vserial import VirtualSerialPair

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[1]


def read_exactly(port: serial.Serial, nbytes: int, timeout_s: float = 3.0) -> bytes:
    got = bytearray()
    deadline = time.monotonic() + timeout_s
    while len(got) < nbytes and time.monotonic() < deadline:
        got += port.read(nbytes - len(got))
    return bytes(got)


def open_port(path: str) -> serial.Serial:
    return serial.Serial(path, 921600, timeout=0.05)


def test_pair_carries_bytes_both_ways_at_921600():
    with VirtualSerialPair() as (path_a, path_b):
        assert os.path.exists(path_a) and os.path.exists(path_b) and path_a != path_b
        a, b = open_port(path_a), open_port(path_b)
        try:
            assert a.baudrate == 921600 and b.baudrate == 921600
            a.write(b"ping")
            assert read_exactly(b, 4) == b"ping"
            b.write(b"pong")
            assert read_exactly(a, 4) == b"pong"
            # every byte value, both directions at once: raw mode, no echo, no translation
            blob_ab = bytes(range(256)) * 64
            blob_ba = bytes(reversed(range(256))) * 64
            results = {}

            def reader(name, port, nbytes):
                results[name] = read_exactly(port, nbytes, 10.0)

            threads = [threading.Thread(target=reader, args=("b", b, len(blob_ab))),
                       threading.Thread(target=reader, args=("a", a, len(blob_ba)))]
            for t in threads:
                t.start()
            for i in range(0, len(blob_ab), 1024):
                a.write(blob_ab[i:i + 1024])
                b.write(blob_ba[i:i + 1024])
            for t in threads:
                t.join(15)
            assert results["b"] == blob_ab
            assert results["a"] == blob_ba
            assert a.read(100) == b""               # no echo of our own writes
        finally:
            a.close()
            b.close()


def test_client_may_close_and_reopen_a_side():
    pair = VirtualSerialPair().start()
    try:
        path_a, path_b = pair.paths
        b = open_port(path_b)
        for round_ in range(3):
            a = open_port(path_a)
            a.write(b"round %d" % round_)
            assert read_exactly(b, 7) == b"round %d" % round_
            b.write(b"ack %d" % round_)
            assert read_exactly(a, 5) == b"ack %d" % round_
            a.close()
            assert wait_until(lambda: not pair.clients_open[0])
            b.write(b"into the void")               # side a has no client: dropped, no crash
            assert wait_until(lambda: pair.stats()["dropped_to_a_bytes"] >= 13 * (round_ + 1))
        assert pair._thread.is_alive()
        b.close()
        a = open_port(path_a)                       # both reopened
        b = open_port(path_b)
        b.write(b"fresh")
        assert read_exactly(a, 5) == b"fresh"
        assert a.read(100) == b""                   # nothing stale from the void
        a.close()
        b.close()
    finally:
        pair.stop()
    assert pair._thread is None


def test_symlinks_are_created_and_removed(tmp_path):
    names = [str(tmp_path / "ttyFC"), str(tmp_path / "ttyBRIDGE")]
    with VirtualSerialPair(symlinks=names) as paths:
        assert list(paths) == names
        assert all(os.path.islink(n) and os.path.realpath(n).startswith("/dev/") for n in names)
        with open_port(names[0]) as a, open_port(names[1]) as b:
            a.write(b"via links")
            assert read_exactly(b, 9) == b"via links"
    assert not any(os.path.lexists(n) for n in names)


def _start_cli(*args: str) -> tuple[subprocess.Popen, list[str]]:
    proc = subprocess.Popen([sys.executable, "-m", "tools.vserial", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out = b""
    deadline = time.monotonic() + 10
    while out.count(b"\n") < 2 and time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.2)
        if ready:
            chunk = os.read(proc.stdout.fileno(), 4096)   # unbuffered: select() stays truthful
            if not chunk:
                break
            out += chunk
    lines = out.decode().splitlines()
    if len(lines) < 2:
        proc.kill()
        _, err = proc.communicate(timeout=5)
        pytest.fail(f"vserial printed {lines!r}; stderr: {err.decode()}")
    return proc, lines


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_prints_paths_relays_and_exits_on_signal(sig):
    proc, (path_a, path_b) = _start_cli()
    try:
        assert os.path.exists(path_a) and os.path.exists(path_b)
        with open_port(path_a) as a, open_port(path_b) as b:
            a.write(b"hello over the cli pair")
            assert read_exactly(b, 23) == b"hello over the cli pair"
            b.write(b"and back")
            assert read_exactly(a, 8) == b"and back"
        t0 = time.monotonic()
        proc.send_signal(sig)
        rc = proc.wait(timeout=2.0)
        assert time.monotonic() - t0 < 2.0
        out, err = proc.communicate(timeout=2)
        assert rc == 0
        assert out == b"" and err == b""            # quiet: no traceback, no goodbye
        assert not os.path.exists(path_a) and not os.path.exists(path_b)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_cli_with_symlinks(tmp_path):
    names = [str(tmp_path / "a"), str(tmp_path / "b")]
    proc, lines = _start_cli("--link", *names)
    try:
        assert lines == names
        with open_port(names[1]) as b, open_port(names[0]) as a:
            b.write(b"xyz")
            assert read_exactly(a, 3) == b"xyz"
        proc.terminate()
        assert proc.wait(timeout=10.0) == 0            # (a bound, not a speed figure: the suite loads both cores)
        assert not any(os.path.lexists(n) for n in names)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_main_in_process_rejects_bad_arguments(capsys):
    from tools.vserial import main
    with pytest.raises(SystemExit) as info:
        main(["--link", "only-one"])
    assert info.value.code == 2
