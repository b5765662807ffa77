"""Companion position control figures: NMPC step time, tracking against the PID, and the FCU's
attitude response the NMPC's model was identified from.

    python -m tools.bench.mpc [--laps 1] [--horizons 10,20,30] [--cpu 1] [--identify]

1. Closed loop (real measurement): `sfly fly`'s flight, a figure-eight at 2 m/s, once with the
   NMPC (PID fallback, the default 10 ms budget) and once with the PID alone; RMS and maximum
   error on ground truth, and the NMPC's step times as measured in the loop (wall clock, shared
   with the simulator in one thread, so disturbed by whatever else the machine runs).
2. Step time on one core: the states the NMPC was given in that flight replayed through a fresh
   NMPC per horizon at 50 Hz, the process pinned to one CPU: median, p99 and maximum of the
   whole step (reference sampling, QP data, HPIPM), wall clock and CPU time of the thread.
3. `--identify`: 10 deg roll and pitch steps sent as SET_ATTITUDE_TARGET while hovering; the
   second-order response (natural frequency, damping) fitted to the ground-truth tilt.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import time

import numpy as np


def closed_loop(controller: str, laps: int) -> tuple[dict, list]:
    from companion.offboard_control import TrajectoryPlan
    from companion.trajectory import FigureEight
    from tools.fly import FlyOptions, fly_run

    r, node = fly_run(None, FlyOptions(controller=controller), plan=TrajectoryPlan(FigureEight(laps=laps)),
                      name=f"figure8 x{laps}")
    return r, [(row.state, node.engaged_s) for row in node.rows]


def replay(states: list, laps: int, horizon: int, rate_hz: int = 50) -> dict:
    import airframes
    from companion.control import ControlLimits
    from companion.mpc import MpcConfig, Nmpc
    from companion.trajectory import FigureEight, Timed

    af = airframes.load("firefly", "")
    drag = (af.drag_xy_nspm, af.drag_xy_nspm, af.drag_z_nspm)
    ctl = Nmpc(af.mass_kg, drag, ControlLimits.for_airframe(af), MpcConfig(rate_hz=rate_hz, horizon_steps=horizon))
    ref = Timed(FigureEight(laps=laps), states[0][1])
    wall, cpu = [], []
    failed = 0
    for st, _ in states:
        w0, c0 = time.perf_counter(), time.thread_time()
        step = ctl.update(st, ref)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)
        if step.ok:
            ctl.applied(st, step.command)
        else:
            failed += 1
    w, c = np.array(wall) * 1e3, np.array(cpu) * 1e3
    return {"N": horizon, "horizon_s": ctl.cfg.horizon_s, "steps": len(w), "failed": failed,
            "wall_median_ms": float(np.median(w)), "wall_p99_ms": float(np.percentile(w, 99)),
            "wall_max_ms": float(w.max()), "cpu_median_ms": float(np.median(c)),
            "cpu_p99_ms": float(np.percentile(c, 99)), "cpu_max_ms": float(c.max())}


def identify(amplitude_deg: float = 10.0) -> dict:
    """Roll then pitch steps of `amplitude_deg` from hover (SET_ATTITUDE_TARGET at 50 Hz, thrust
    for level flight at that tilt); fit tilt(t) = step response of w^2 / (s^2 + 2 zeta w s + w^2)."""
    from pymavlink.dialects.v20 import development as mavlink

    from autopilot.telemetry import ONBOARD_RATES_HZ
    from common.config import PlanStep, Scenario
    from common.links import memory_pair
    from common.mavlink_io import MavEndpoint
    from common.rotations import euler_to_quat, quat_to_euler
    from tools.sim import Simulation

    sc = dataclasses.replace(Scenario(), plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 3.0)))
    sim = Simulation(sc, gcs_url=None, speed=0)
    v = sim.vehicles[0]
    a, b = memory_pair("identify")
    v.fcu.add_link(MavEndpoint(b, sysid=1, compid=1), ONBOARD_RATES_HZ, internal=True)
    ep = MavEndpoint(a, sysid=1, compid=191)
    hover = sim.airframe.hover_thrust_fraction
    amp = math.radians(amplitude_deg)
    steps = ((10.0, 11.0, 0), (12.0, 13.0, 1))           # (start, end, axis: 0 roll, 1 pitch)

    def command(t: float) -> tuple[float, float]:
        rp = [0.0, 0.0]
        for t0, t1, axis in steps:
            if t0 <= t < t1:
                rp[axis] = amp
        return rp[0], rp[1]

    rows, mode_sent = [], False
    while sim.t_us < 14_000_000:
        sim.run((sim.t_us + 1000) * 1e-6)
        ep.receive()
        t = sim.t_us * 1e-6
        if t >= 8.0 and sim.t_us % 20_000 == 0:
            r, p = command(t)
            q = euler_to_quat(r, p, 0.0)
            ep.send(ep.mav.set_attitude_target_encode(int(t * 1000), 1, 1, 0x07, [float(x) for x in q], 0, 0, 0,
                                                      hover / (math.cos(r) * math.cos(p))))
            if t >= 8.5 and not mode_sent:
                ep.send(ep.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
                mode_sent = True
        rows.append((t, *quat_to_euler(v.bridge.state.q_wxyz)[:2]))
    d = np.array(rows)
    out = {}
    for t0, _, axis in steps:
        sel = (d[:, 0] >= t0) & (d[:, 0] < t0 + 1.0)
        tt, y = d[sel, 0] - t0, d[sel, 1 + axis] - d[sel, 1 + axis][0]
        best = None
        for wn in np.arange(5.0, 25.0, 0.1):
            for z in np.arange(0.4, 1.4, 0.01):
                wd = wn * math.sqrt(abs(1 - z * z)) if z < 1 else None
                if wd:
                    resp = amp * (1 - np.exp(-z * wn * tt) * (np.cos(wd * tt) + z * wn / wd * np.sin(wd * tt)))
                else:
                    continue
                e = float(np.sum((y - resp) ** 2))
                if best is None or e < best[0]:
                    best = (e, wn, z)
        name = ("roll", "pitch")[axis]
        out[name] = {"natural_rps": round(best[1], 2), "damping": round(best[2], 3),
                     "fit_rms_deg": math.degrees(math.sqrt(best[0] / len(tt)))}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--laps", type=int, default=1, help="figure-eight laps in the closed-loop runs (default 1)")
    p.add_argument("--horizons", default="10,20,30", help="horizons (shooting intervals of 40 ms) to replay (default 10,20,30)")
    p.add_argument("--cpu", type=int, default=None, help="CPU to pin the replay to (default: the last one)")
    p.add_argument("--identify", action="store_true", help="also identify the FCU's attitude response")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)

    print(f"closed loop: figure-eight at 2 m/s, {args.laps} lap(s), ground truth")
    results = {}
    for ctl in ("mpc", "pid"):
        r, states = closed_loop(ctl, args.laps)
        results[ctl] = (r, states)
        line = f"  {ctl}: RMS {100 * r['rms_error_m']:.2f} cm, max {100 * r['max_error_m']:.2f} cm"
        if "solve_median_ms" in r:
            line += (f"; in-loop step wall median {r['solve_median_ms']:.2f} ms, p99 {r['solve_p99_ms']:.2f} ms, "
                     f"CPU median {r['solve_cpu_median_ms']:.2f} ms, p99 {r['solve_cpu_p99_ms']:.2f} ms; "
                     f"fallback {r['fallback_switches']} switches ({r['fallback_steps']} steps)")
        print(line)

    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    print(f"NMPC step on CPU {cpu} (replay of the {len(results['mpc'][1])} closed-loop states, 50 Hz, HPIPM):")
    print("     N  horizon   wall median    p99    max   |  CPU median    p99    max   (ms)   failed")
    for n in (int(x) for x in args.horizons.split(",")):
        s = replay(results["mpc"][1], args.laps, n)
        print(f"  {s['N']:4d}  {s['horizon_s']:5.2f} s  {s['wall_median_ms']:9.2f} {s['wall_p99_ms']:7.2f} "
              f"{s['wall_max_ms']:6.2f}   | {s['cpu_median_ms']:9.2f} {s['cpu_p99_ms']:7.2f} {s['cpu_max_ms']:6.2f}"
              f"          {s['failed']}")
    if args.identify:
        print("FCU attitude response to a 10 deg step (SET_ATTITUDE_TARGET), second-order fit:")
        for axis, f in identify().items():
            print(f"  {axis}: natural frequency {f['natural_rps']:.1f} rad/s, damping {f['damping']:.2f} "
                  f"(fit RMS {f['fit_rms_deg']:.2f} deg)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
