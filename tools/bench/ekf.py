"""Visual-inertial EKF cost per call: propagation (one IMU sample) and VO update (correction
plus re-propagation of the samples after the pose's stamp), mean and p99 in microseconds,
on one core, at 200 Hz and 1 kHz IMU with the VO at 30 Hz delayed by 40 ms.

    python -m tools.bench.ekf [--duration 14] [--seed 1]

The data are a short simulator flight (tools.ekf_data: take-off, then the survey path) with
the bridge's IMU model and a VO synthesised from the ground truth, as the tests use. The
first second is not timed (numba's compiled kernel is loaded from its cache, or compiled,
on the first call). Each case runs twice: with Python's garbage collector as it is, whose
full collections (a few ms, every few hundred updates) set the p99, and after gc.freeze(),
as a real-time node would run. Also printed: the NumPy reference propagation step, to show
what numba buys.
"""
from __future__ import annotations

import argparse
import gc
import math
import os
import time

import numpy as np

from airframes.firefly import CAM0
from companion.ekf import EkfConfig, UpdateStatus, VisualInertialEkf, _propagate, _propagate_numpy
from tools.ekf_data import fly, imu_samples, vo_poses, vo_truth

VO_DELAY_S = 0.04


def _stats(ns: list[int]) -> tuple[float, float, int]:
    a = np.asarray(ns, dtype=float) * 1e-3
    return float(a.mean()), float(np.percentile(a, 99)), len(a)


def run_case(flight, rate_hz: int, seed: int) -> dict:
    imu = imu_samples(flight, rate_hz, seed=seed)
    t_vo0 = 600_000
    vo = vo_truth(flight, t_vo0, 0.5, CAM0.T_body_camera)
    poses = vo_poses(flight, vo, t_vo0, int(flight.t_us[-1]) - 100_000, 30.0, 0.02, math.radians(0.5), VO_DELAY_S,
                     seed=seed, first_exact=False)
    cfg = EkfConfig(scale0=0.6, sigma_scale0=0.1, sigma_vo_p=0.02, sigma_vo_q_rad=math.radians(0.5),
                    align_samples=rate_hz // 2, earth_rate_ned_rps=tuple(flight.earth_rate_ned()))
    ekf = VisualInertialEkf(cfg)
    prop, upd = [], []
    statuses: dict[str, int] = {}
    k = 0
    clock = time.perf_counter_ns
    warm_ns = 1_000_000_000
    for j in range(len(imu.t_ns)):
        t = int(imu.t_ns[j])
        g, a = imu.gyro_frd_rps[j], imu.accel_frd_mps2[j]
        t0 = clock()
        ekf.propagate(t, g, a)
        dt = clock() - t0
        if t > warm_ns and ekf.anchored:
            prop.append(dt)
        while k < len(poses) and poses[k].arrival_ns <= t:
            p = poses[k]
            t0 = clock()
            st = ekf.update_pose(p.t_ns, p.p_v_c, p.q_v_c)
            dt = clock() - t0
            statuses[st.value] = statuses.get(st.value, 0) + 1
            if t > warm_ns and st is UpdateStatus.ACCEPTED:
                upd.append(dt)
            k += 1
    return {"rate_hz": rate_hz, "propagate": _stats(prop), "update": _stats(upd), "statuses": statuses,
            "resets": ekf.health.resets}


def kernel_costs(n: int = 20000) -> dict:
    rng = np.random.default_rng(0)
    x = np.zeros(28)
    x[6], x[16], x[20], x[24] = 1.0, 1.0, 1.0, 1.0
    A = rng.standard_normal((24, 24))
    P = A @ A.T
    u0, u1 = rng.standard_normal(6), rng.standard_normal(6)
    Q, qa, w = np.eye(15) * 1e-6, np.zeros(9), np.zeros(3)
    out = {}
    for name, fn in (("numba kernel", _propagate), ("NumPy reference", _propagate_numpy)):
        fn(x, P, u0, u1, 0.005, Q, qa, w)
        ts = []
        for _ in range(n if fn is _propagate else n // 10):
            t0 = time.perf_counter_ns()
            fn(x, P, u0, u1, 0.005, Q, qa, w)
            ts.append(time.perf_counter_ns() - t0)
        out[name] = _stats(ts)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=14.0, help="seconds of flight (default 14)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})      # one core
    flight = fly(seed=args.seed, duration_s=args.duration)
    print(f"EKF cost per call on one core ({args.duration:.0f} s of flight, VO 30 Hz delayed "
          f"{VO_DELAY_S * 1e3:.0f} ms), microseconds:")
    print(f"{'case':<34}{'mean':>9}{'p99':>9}{'calls':>8}")
    for frozen in (False, True):
        if frozen:
            gc.collect()
            gc.freeze()
        print(f"-- garbage collector {'frozen (gc.freeze)' if frozen else 'as is'}")
        for rate in (200, 1000):
            r = run_case(flight, rate, args.seed)
            m, p, n = r["propagate"]
            print(f"{f'propagate, IMU {rate} Hz':<34}{m:9.1f}{p:9.1f}{n:8d}")
            m, p, n = r["update"]
            steps = int(round(VO_DELAY_S * rate))
            print(f"{f'update + {steps} re-propagations':<34}{m:9.1f}{p:9.1f}{n:8d}")
            if r["resets"] or set(r["statuses"]) - {"accepted", "anchored", "deferred"}:
                print(f"  (statuses {r['statuses']}, resets {r['resets']})")
            share = (r["propagate"][0] * rate + r["update"][0] * 30.0) * 1e-6
            print(f"{f'  one core busy at {rate} Hz + 30 Hz':<34}{100 * share:8.1f} %")
    for name, (m, p, n) in kernel_costs().items():
        print(f"{f'propagation step, {name}':<34}{m:9.1f}{p:9.1f}{n:8d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
