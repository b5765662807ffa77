"""Child processes of the runners (realtime flight, mission, PX4 SITL, the kill benchmark): asked
to end with a signal they handle (they close their run folders), killed if they do not in time,
and always reaped."""
from __future__ import annotations

import signal
import subprocess
from typing import Iterable


def stop(p: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
    """Send `sig` to a child still running, wait up to `timeout_s` for it, then kill it; its
    return code."""
    if p.poll() is None:
        p.send_signal(sig)
        try:
            return p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
    return p.wait()


def kill_all(procs: Iterable[subprocess.Popen]) -> None:
    """What a runner's `finally` does: every child still running killed, every child reaped."""
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()
