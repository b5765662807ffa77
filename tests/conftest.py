"""Shared test helpers: free loopback ports, so two test runs on one machine do not collide."""
import socket
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SFLY = [sys.executable, "-m", "tools.cli"]


def rerun_verify_and_list(rrd: Path) -> str:
    """Check a recording with the viewer's own loader (`rerun rrd verify`) and return `rerun rrd print`'s listing."""
    import os
    import shutil
    import subprocess
    rerun = shutil.which("rerun", path=os.path.dirname(sys.executable))
    assert rerun, "rerun CLI (from rerun-sdk) not found beside the interpreter"
    env = dict(os.environ, RERUN_ANALYTICS="0")
    ok = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120, env=env)
    assert ok.returncode == 0, ok.stderr
    return subprocess.run([rerun, "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120,
                          env=env).stdout


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port the OS has just handed out on 127.0.0.1 (bound to 0, then released)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


@pytest.fixture
def tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)
