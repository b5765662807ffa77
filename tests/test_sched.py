"""The vehicle's processes ahead of ordinary work (common.sched): `sfly companion` and `sfly
autopilot` lower their niceness (the real-time vision loop beside a busy machine), the serial
pair's relay thread too; refused without CAP_SYS_NICE: False, and the process runs as it is."""
import os
import signal
import socket
import subprocess
import time

import pytest

from common.sched import VEHICLE_NICE, process_nice
from conftest import ROOT, SFLY, wait_until
from tools.vserial import VirtualSerialPair

root_only = pytest.mark.skipif(os.geteuid() != 0, reason="raising a niceness needs root or CAP_SYS_NICE")


def _in_child(fn) -> int:
    """Run fn() in a forked child (its niceness and uid changes die with it); its exit code."""
    pid = os.fork()
    if pid == 0:                                   # pragma: no cover - the child
        try:
            os._exit(fn())
        except BaseException:
            os._exit(99)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


@root_only
def test_process_nice_raises_and_reports_a_refusal():
    def raise_it():
        return 0 if process_nice(-10) and os.getpriority(os.PRIO_PROCESS, 0) == -10 else 1
    assert _in_child(raise_it) == 0

    def refused():
        os.setuid(65534)                           # nobody: no CAP_SYS_NICE
        got = process_nice(-10)
        lowered = process_nice(5)                  # lowering one's own priority is always allowed
        return 0 if (not got and lowered and os.getpriority(os.PRIO_PROCESS, 0) == 5) else 1
    assert _in_child(refused) == 0


def _thread_nices(pid: int) -> dict[str, int]:
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        stat = open(f"/proc/{pid}/task/{tid}/stat").read()
        fields = stat[stat.rindex(")") + 2:].split()
        out[tid] = int(fields[16])                 # field 19 of stat: nice
    return out


@root_only
@pytest.mark.parametrize("nice", [None, 0])
def test_the_companion_runs_at_the_vehicles_niceness(tmp_path, nice):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = tmp_path / "stdout.txt"
    extra = [] if nice is None else ["--nice", str(nice)]
    with open(log, "w") as f:
        p = subprocess.Popen(SFLY + ["companion", "--fcu", f"tcp:127.0.0.1:{port}", "--frames",
                                     f"tcp:127.0.0.1:{port}", "--out", str(tmp_path / "run")] + extra, cwd=ROOT,
                             stdout=f, stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            assert wait_until(lambda: "companion: ready" in log.read_text() or p.poll() is not None, 90, 0.1)
            assert p.poll() is None, p.communicate(timeout=10)
            nices = _thread_nices(p.pid)
            p.send_signal(signal.SIGINT)
            _, err = p.communicate(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
    want = VEHICLE_NICE if nice is None else nice
    assert nices[str(p.pid)] == want, nices                # the main thread: the VO, the EKF, the control
    # the threads it started (the frame reader) inherit it; only what the interpreter had started
    # before main (OpenBLAS's workers) keeps 0
    assert sum(v == want for v in nices.values()) >= len(nices) - 2, nices
    assert p.returncode == 0 and "niceness" not in err, err


@root_only
def test_the_autopilot_runs_at_the_vehicles_niceness(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = subprocess.Popen(SFLY + ["autopilot", "--sim", f"tcp:127.0.0.1:{port}", "--gcs", "none", "--state-root", "none"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: p.poll() is not None or os.getpriority(os.PRIO_PROCESS, p.pid) == VEHICLE_NICE,
                          60, 0.05)
        assert p.poll() is None and os.getpriority(os.PRIO_PROCESS, p.pid) == VEHICLE_NICE
    finally:
        # (killed, not interrupted: it may not have its SIGINT handler yet, and under xdist a
        # worker's children start with SIGINT ignored until then)
        p.kill()
        p.communicate()


@root_only
def test_the_serial_pairs_relay_thread_runs_ahead_and_the_rest_of_the_process_does_not():
    import select
    import tty
    before = os.getpriority(os.PRIO_PROCESS, 0)
    pair = VirtualSerialPair().start()
    try:
        a, b = pair.paths
        tid = str(pair._thread.native_id)
        assert wait_until(lambda: _thread_nices(os.getpid()).get(tid) == VEHICLE_NICE, 5.0)
        assert os.getpriority(os.PRIO_PROCESS, 0) == before       # this thread kept its own
        fa, fb = os.open(a, os.O_RDWR | os.O_NOCTTY), os.open(b, os.O_RDWR | os.O_NOCTTY)
        try:                                                     # and it still relays
            tty.setraw(fa)
            tty.setraw(fb)
            os.write(fa, b"hello")
            got = b""
            t_end = time.monotonic() + 5
            while len(got) < 5 and time.monotonic() < t_end:
                if select.select([fb], [], [], 0.1)[0]:
                    got += os.read(fb, 16)
            assert got == b"hello"
        finally:
            os.close(fa)
            os.close(fb)
    finally:
        pair.stop()
