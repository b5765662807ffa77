"""Shared test helpers: free loopback ports, so two test runs on one machine do not collide."""
import socket
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SFLY = [sys.executable, "-m", "tools.cli"]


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
