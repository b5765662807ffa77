"""Single-rotor failure figures per motor: detection delay, worst attitude excursion, altitude
and position deviation, with sensor noise, hovering at 3 m, motor cut at t = 14 s.

    python -m tools.bench.rotor_failure [--seeds 3]
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys

import numpy as np

from common.config import FailureStep, PlanStep, Scenario
from common.rotations import quat_to_euler
from tools.sim import Simulation

CUT_S, LAND_S = 14.0, 24.0


def one(motor: int, seed: int) -> dict:
    sc = dataclasses.replace(
        Scenario(), seed=seed, plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 3.0), PlanStep(LAND_S, "land")),
        failures=(FailureStep(CUT_S, motor, "off"),))
    sim = Simulation(sc, gcs_url=None, speed=0)
    sim.run(LAND_S)
    v = sim.vehicles[0]
    truth = v.record.truth_array()
    t = truth[:, 0]
    rpy = np.degrees(np.array([quat_to_euler(q) for q in truth[:, 4:8]]))
    hover = (t > CUT_S - 4) & (t < CUT_S)
    p0 = truth[hover, 1:4].mean(axis=0)
    after = t >= CUT_S
    settled = t >= CUT_S + 1.5
    return {
        "delay_ms": (v.fcu.rotor_failure_t_us * 1e-6 - CUT_S) * 1000 if v.fcu.detected_rotor == motor - 1 else np.nan,
        "worst_tilt_deg": float(np.abs(rpy[after, :2]).max()),
        "settled_tilt_deg": float(np.abs(rpy[settled, :2]).max()),
        "alt_dev_m": float(np.abs(truth[after, 3] - p0[2]).max()),
        "horiz_dev_m": float(np.hypot(truth[after, 1] - p0[0], truth[after, 2] - p0[1]).max()),
    }


def aggressive_healthy_margin() -> tuple[float, float]:
    """Offboard position steps of 6 m with 90-180 deg yaw steps, no failure: the detector's peak
    (loss / threshold, 1 = detection) and the top speed flown."""
    from pymavlink.dialects.v20 import development as mavlink

    from common.links import memory_pair
    from common.mavlink_io import MavEndpoint
    sc = dataclasses.replace(Scenario(), plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 4.0)))
    sim = Simulation(sc, gcs_url=None, speed=0)
    fcu = sim.vehicles[0].fcu
    a, b = memory_pair("bench")
    fcu.add_link(MavEndpoint(b, sysid=1, compid=1))
    gcs = MavEndpoint(a, sysid=255, compid=190)
    sim.run(8.0)
    mask = 0b0000_1101_1111_1000 & ~0x400

    def stream(seconds, x, y, z, yaw):
        for _ in range(int(seconds * 20)):
            gcs.send(gcs.mav.set_position_target_local_ned_encode(fcu.time_boot_ms, 1, 1, 1, mask, x, y, z,
                                                                   0, 0, 0, 0, 0, 0, yaw, 0))
            sim.run(sim.t_us * 1e-6 + 0.05)
            gcs.receive()

    stream(0.5, 0, 0, -4, 0)
    gcs.send(gcs.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
    for x, y, z, yaw in ((6, 0, -4, math.pi / 2), (6, 6, -8, -math.pi / 2), (0, 6, -3, math.pi), (0, 0, -6, 0.0),
                         (-6, -6, -2.5, math.pi / 2), (0, 0, -4, 0.0)):
        stream(4.0, x, y, z, yaw)
    truth = sim.vehicles[0].record.truth_array()
    v = np.diff(truth[:, 1:4], axis=0) / np.diff(truth[:, 0])[:, None]
    return fcu.fault.peak_ratio, float(np.linalg.norm(v, axis=1).max())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="noise seeds per motor")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    print(f"rotor cut at {CUT_S:.0f} s in a 3 m hover, noise on, {args.seeds} seeds per motor (worst over seeds)")
    print(f"{'motor':>5} {'detect ms':>10} {'worst tilt':>11} {'tilt >1.5 s':>12} {'alt dev m':>10} {'horiz dev m':>12}")
    for motor in range(1, 7):
        rows = [one(motor, seed) for seed in range(1, args.seeds + 1)]
        worst = {k: max(r[k] for r in rows) for k in rows[0]}
        print(f"{motor:>5} {worst['delay_ms']:>10.0f} {worst['worst_tilt_deg']:>10.2f}° {worst['settled_tilt_deg']:>11.2f}° "
              f"{worst['alt_dev_m']:>10.3f} {worst['horiz_dev_m']:>12.3f}")
    peak, speed = aggressive_healthy_margin()
    print(f"aggressive healthy flight (6 m steps, yaw steps, up to {speed:.1f} m/s): detector peak "
          f"{peak:.2f} of its threshold (1.0 = detection)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
