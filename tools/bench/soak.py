"""Soak: three vehicles flown for a simulated hour, in lockstep, with the traffic of a day's work:
every simulated minute each vehicle's GCS (its own link, the SR_* streams) uploads a 5 m square
mission and starts it (the mission micro-service), sets and reads parameters, then streams
offboard position setpoints and switches to OFFBOARD, then back to HOLD. Every simulated minute
it prints the process's memory (RSS), the wall time per HIL exchange of the three vehicles
(median, p99, max; and the p99 of its CPU time, which tells other processes' load from the
machine's own speed: on a virtual machine both stretch) and the counters (messages each way,
bad CRCs, missions uploaded / failed, parameters acknowledged, offboard entries), and at the end
checks the issue's targets: memory flat (under 5 % growth after the first 5 minutes), p99 flat,
no counter drifting.

    python -m tools.bench.soak [--minutes 60] [--vehicles 3] [--seed 1]
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import development as mavlink


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


class Gcs:
    """One vehicle's GCS on an in-process link: the minute's script on the vehicle's clock."""

    def __init__(self, v, k: int):
        from common.links import memory_pair
        from common.mavlink_io import MavEndpoint
        from groundstation.mission_client import MissionClient
        a, b = memory_pair(f"soak{v.sysid}")
        v.fcu.add_link(MavEndpoint(b, sysid=v.sysid, compid=1))            # a GCS link: the SR_* streams
        self.ep = MavEndpoint(a, sysid=255, compid=190)
        self.v, self.k = v, k
        self.missions = MissionClient(self.ep, v.sysid, on_message=self._on_message)
        self.uploaded = self.failed = self.params_acked = self.offboard_entries = 0
        self.t_s = 0.0
        self._minute = -1
        self._phase = None
        self._next_sp = 0.0
        self._sp = None
        self._start_pending = False
        self._offboard_at = None

    def _command(self, cmd, *p) -> None:
        p = list(p) + [0.0] * (7 - len(p))
        self.ep.send(self.ep.mav.command_long_encode(self.v.sysid, 1, cmd, 0, *p))

    def _on_message(self, msg) -> None:
        if msg.get_type() == "PARAM_VALUE":
            self.params_acked += 1

    def spin(self, t_s: float) -> None:
        from autopilot.modes import FlightMode
        from common import geodesy
        from groundstation.mission_client import waypoint_items
        self.t_s = t_s
        self.missions.spin()                # reads the link; hands this GCS every message (_on_message)
        if self._start_pending and self.missions.state == "uploaded":
            self._start_pending = False
            self.missions.start()
            self.uploaded += 1
        if self.missions.state == "failed":
            self.failed += 1
            self.missions.state = "idle"
        minute, s = int(t_s // 60), t_s % 60
        if t_s < 10.0:
            return                          # the pilot's take-off
        if minute != self._minute:
            self._minute = minute
            h = self.v.home
            square = [(5.0, 0.0), (5.0, 5.0), (0.0, 5.0), (0.0, 0.0)]
            pts = [geodesy.ned_to_geodetic((n, e, 0.0), h.lat_deg, h.lon_deg, h.alt_amsl_m)[:2] + (3.0,)
                   for n, e in square]
            self.missions.upload(waypoint_items(pts))
            self._start_pending = True
            self._phase = "mission"
        elif self._phase == "mission" and s >= 35.0:
            self._phase = "params"
            value = 2.0 + 0.5 * (minute % 2)
            self.ep.send(self.ep.mav.param_set_encode(self.v.sysid, 1, b"MPC_XY_CRUISE", value,
                                                      mavlink.MAV_PARAM_TYPE_REAL32))
            for name in (b"MC_ROLL_P", b"MPC_XY_P"):
                self.ep.send(self.ep.mav.param_request_read_encode(self.v.sysid, 1, name, -1))
        elif self._phase == "params" and s >= 38.0:
            self._phase = "offboard"
            p = self.v.bridge.state.p_ned_m
            self._sp = (float(p[0]) + 1.0, float(p[1]), -3.0)
            self._offboard_at = t_s + 0.5
        if self._phase == "offboard":
            if t_s >= self._next_sp:
                self._next_sp = t_s + 0.05
                n, e, d = self._sp
                self.ep.send(self.ep.mav.set_position_target_local_ned_encode(
                    int(t_s * 1000), self.v.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000,
                    n, e, d, 0, 0, 0, 0, 0, 0, 0, 0))
            if self._offboard_at is not None and t_s >= self._offboard_at:
                self._offboard_at = None
                self._command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                              FlightMode.OFFBOARD.custom_mode >> 16 & 0xFF, FlightMode.OFFBOARD.custom_mode >> 24)
                self.offboard_entries += 1
            if s >= 55.0:
                self._phase = "hold"
                self._command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                              FlightMode.HOLD.custom_mode >> 16 & 0xFF, FlightMode.HOLD.custom_mode >> 24)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="simulated minutes (default 60)")
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None,
                    help="the run folder (default: a temporary one, removed at the end)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="sfly-soak-") as tmp:
        return soak(args, args.out or Path(tmp))


def soak(args, out: Path) -> int:
    import logging
    logging.basicConfig(level=logging.ERROR)
    from common.config import PlanStep, Scenario
    from tools.sim import Simulation
    sc = dataclasses.replace(Scenario(), vehicles=args.vehicles, seed=args.seed, spacing_m=10.0,
                             plan=(PlanStep(1.0, "arm"), PlanStep(1.5, "takeoff", 3.0))).validate()
    sim = Simulation(sc, gcs_url=None, speed=0, state_root=None, out_dir=out)    # a run folder, as a user's run
    gcs = [Gcs(v, k) for k, v in enumerate(sim.vehicles)]
    step_us = 1_000_000 // sc.hil_rate_hz
    end_us = int(args.minutes * 60e6)
    rows = []
    lat: list[float] = []
    next_report_us = 60_000_000
    print(f"soak: {args.vehicles} vehicles, {args.minutes:.0f} simulated minutes at {sc.hil_rate_hz} Hz")
    print(" min   RSS MB   exch med us   p99 us   max us  CPU p99 us   msgs in/out (all GCS)   bad CRC  "
          "missions ok/failed  params  offboard  modes")
    w_start = time.monotonic()
    cpu: list[float] = []
    while sim.t_us < end_us:
        w0, c0 = time.perf_counter(), time.thread_time()
        sim.run((sim.t_us + step_us) * 1e-6)
        lat.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)
        t_s = sim.t_us * 1e-6
        for g in gcs:
            g.spin(t_s)
        if sim.t_us >= next_report_us:
            next_report_us += 60_000_000
            a = np.array(lat) * 1e6
            c = np.array(cpu) * 1e6
            lat, cpu = [], []
            rx = sum(g.ep.rx_messages for g in gcs)
            tx = sum(g.ep.tx_messages for g in gcs)
            bad = sum(g.ep.rx_bad_crc for g in gcs)
            row = {"minute": round(t_s / 60), "rss_mb": rss_mb(), "median_us": float(np.median(a)),
                   "p99_us": float(np.percentile(a, 99)), "max_us": float(a.max()), "rx": rx, "tx": tx, "bad": bad,
                   "cpu_p99_us": float(np.percentile(c, 99)),
                   "ok": sum(g.uploaded for g in gcs), "failed": sum(g.failed for g in gcs),
                   "params": sum(g.params_acked for g in gcs), "offboard": sum(g.offboard_entries for g in gcs),
                   "modes": ",".join(v.fcu.commander.mode.name for v in sim.vehicles)}
            rows.append(row)
            print(f"{row['minute']:4d} {row['rss_mb']:8.1f} {row['median_us']:12.0f} {row['p99_us']:8.0f} "
                  f"{row['max_us']:8.0f} {row['cpu_p99_us']:11.0f}   {rx:10d} / {tx:<10d} {bad:8d}  "
                  f"{row['ok']:6d} / {row['failed']:<6d}  "
                  f"{row['params']:7d} {row['offboard']:8d}  {row['modes']}", flush=True)
    wall = time.monotonic() - w_start
    print(f"soak: {args.minutes:.0f} simulated minutes in {wall / 60:.1f} min of wall time")
    if len(rows) > 6:
        base = rows[4]
        growth = 100.0 * (rows[-1]["rss_mb"] - base["rss_mb"]) / base["rss_mb"]
        p99_first = np.median([r["p99_us"] for r in rows[1:6]])
        p99_last = np.median([r["p99_us"] for r in rows[-5:]])
        cpu_first = np.median([r["cpu_p99_us"] for r in rows[1:6]])
        cpu_last = np.median([r["cpu_p99_us"] for r in rows[-5:]])
        per_min = np.diff([r["rx"] for r in rows])
        print(f"memory after minute 5: {base['rss_mb']:.1f} -> {rows[-1]['rss_mb']:.1f} MB ({growth:+.2f} %; "
              f"target under 5 %); exchange p99 minutes 2-6 {p99_first:.0f} us, last 5 {p99_last:.0f} us "
              f"({p99_last / p99_first:.2f}x; in CPU time {cpu_first:.0f} -> {cpu_last:.0f} us, "
              f"{cpu_last / cpu_first:.2f}x); GCS messages per minute {per_min.min()}..{per_min.max()}; "
              f"bad CRCs {rows[-1]['bad']}; missions failed {rows[-1]['failed']}")
    t0 = time.monotonic()
    sim.finish()
    from tools.recorder import read_tum
    sizes = {p.relative_to(out).as_posix(): p.stat().st_size for p in sorted(out.rglob("*")) if p.is_file()}
    truth_rows = [len(read_tum(sim.vehicle_folder(v.sysid) / "groundtruth.tum")) for v in sim.vehicles]
    print(f"run folder closed in {time.monotonic() - t0:.1f} s: groundtruth.tum rows {truth_rows}; "
          + ", ".join(f"{k} {v / 1e6:.1f} MB" for k, v in sizes.items() if v > 1e6))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
