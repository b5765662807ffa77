"""Scheduling for the processes that stand in for a vehicle's own computers.

On the vehicle the flight controller and the companion computer have their processors to
themselves; here they share the machine with whatever else runs (a test suite's other worker,
a build). In real time that costs them: a companion starved of its core skips frames, its VO
falls behind and loses its track, its setpoints come late. So the real-time processes ask the
OS to run ahead of ordinary work, as PX4 SITL's tasks do (SCHED_FIFO when allowed):

- `thread_fifo`: the calling thread under SCHED_FIFO, for short periodic work that must not be
  late (the bridge's exchange loop and its rendering thread).
- `process_nice`: the whole process at a lower niceness (the FCU, the companion), for work that
  may take a core for a while (the VO's keyframe steps): it gets the larger share of the CPU
  without being able to lock a core up, as a SCHED_FIFO busy loop could when the kernel's
  real-time throttling is off.

Both need root or CAP_SYS_NICE; refused, they return False and the caller says so once.
"""
from __future__ import annotations

import os

VEHICLE_NICE = -10     # sfly autopilot / sfly companion: ~9x an ordinary process's CPU share under load


def thread_fifo(priority: int | None) -> bool:
    """The calling thread under SCHED_FIFO at `priority` (None: back to SCHED_OTHER), as a
    real-time simulator's pacing and rendering threads should be, when the OS allows it (root or
    CAP_SYS_NICE). True if the policy was set."""
    try:
        if priority is None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        else:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, PermissionError, OSError):
        return False


def process_nice(niceness: int) -> bool:
    """The calling thread at `niceness` (-20..19), and with it every thread it starts later
    (Linux keeps a niceness per thread): call it first thing in the process's main. True if the
    thread is now at that niceness; False if the OS refused a raise (no CAP_SYS_NICE)."""
    niceness = max(-20, min(19, int(niceness)))
    try:
        os.setpriority(os.PRIO_PROCESS, 0, niceness)
    except (AttributeError, PermissionError, OSError):
        return False
    return os.getpriority(os.PRIO_PROCESS, 0) == niceness
