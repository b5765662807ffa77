"""The vision loop in real time, as the hardware runs it: three processes on the wall clock.

    bridge     sfly bridge --realtime: JSBSim, the sensors at 250 Hz on the HIL link, cam0 at 30 Hz
               rendered in a thread of its own onto the frame link
    autopilot  sfly autopilot: the FCU (LLP + HLP) on the HIL link, the companion's link, the
               scripted pilot that arms it and takes off
    companion  sfly companion: VO + EKF + NMPC on the FCU's link and the frame link

joined by TCP on loopback, or with `serial=True` the HIL link over a virtual serial pair at
921,600 baud (tools.vserial), as a board on a USB cable. Nothing waits for anything: late HIL
exchanges and late frames are counted where they happen (the bridge's summary line, the
companion's companion.json). `run(out, ...)` runs one flight and returns its figures;
`python -m tools.bench.vision_flight --realtime` prints them.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from common.errors import SflyError
from common.links import free_port
from tools.procs import kill_all, stop

ROOT = Path(__file__).resolve().parents[1]
SERIAL_BAUD = 921_600


def _wait_for(path: Path, text: str, proc, timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        got = path.read_text() if path.is_file() else ""
        if text in got:
            return
        if proc.poll() is not None:
            last = got.strip().splitlines()
            raise SflyError(f"the {what} stopped before it was ready: {last[-1] if last else 'no output'}")
        time.sleep(0.05)
    raise SflyError(f"the {what} was not ready in {timeout_s:.0f} s")


def run(out: Path, *, trajectory: str = "short", seed: int = 1, duration_s: float | None = None,
        serial: bool = False, budget_clock: str = "wall", budget_ms: float = 10.0,
        timeout_s: float | None = None) -> dict:
    """One flight into `out` (bridge/, companion/, the three logs, scenario.toml); its figures."""
    from tools.companion import vision_scenario_toml
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    limit_s = duration_s if duration_s is not None else 600.0
    scen = out / "scenario.toml"
    scen.write_text(vision_scenario_toml(seed, 250, limit_s))
    hil, frames, comp = free_port(), free_port(), free_port()
    pair = None
    if serial:
        from tools.vserial import VirtualSerialPair
        pair = VirtualSerialPair().start()
        a, b = pair.paths
        bridge_hil, fcu_hil = f"serial:{a}:{SERIAL_BAUD}", f"serial:{b}:{SERIAL_BAUD}"
    else:
        bridge_hil, fcu_hil = f"tcpin:127.0.0.1:{hil}", f"tcp:127.0.0.1:{hil}"
    py = [sys.executable, "-m", "tools.cli"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmds = {
        "bridge": py + ["-v", "bridge", "--realtime", "--scenario", str(scen), "--autopilot", bridge_hil,
                        "--hil-rate", "250", "--frames", f"tcpin:127.0.0.1:{frames}", "--out", str(out / "bridge")],
        "companion": py + ["companion", "--scenario", str(scen), "--fcu", f"tcp:127.0.0.1:{comp}",
                           "--frames", f"tcp:127.0.0.1:{frames}", "--trajectory", trajectory,
                           "--budget-clock", budget_clock, "--budget-ms", str(budget_ms), "--duration", str(limit_s), "--out", str(out / "companion")],
        "autopilot": py + ["autopilot", "--scenario", str(scen), "--sim", fcu_hil, "--gcs", "none",
                           "--companion", f"tcpin:127.0.0.1:{comp}", "--fly-plan", "--state-root", "none",
                           "--duration", str(limit_s)],
    }
    procs: dict[str, subprocess.Popen] = {}
    logs = {k: open(out / f"{k}.log", "w") for k in cmds}
    t0 = time.monotonic()
    try:
        for name in ("bridge", "companion", "autopilot"):
            procs[name] = subprocess.Popen(cmds[name], cwd=ROOT, env=env, stdout=logs[name], stderr=subprocess.STDOUT)
            if name == "bridge":
                _wait_for(out / "bridge.log", "waiting for an autopilot" if serial else "listening on",
                          procs[name], 120.0, "bridge")
            if name == "companion":
                _wait_for(out / "companion.log", "companion: ready", procs[name], 120.0, "companion")
        wall_limit = timeout_s if timeout_s is not None else limit_s * 1.5 + 120.0
        t_end = time.monotonic() + wall_limit
        # the bridge ends at the scenario's duration, the companion when the vehicle has landed
        while procs["bridge"].poll() is None and procs["companion"].poll() is None:
            if time.monotonic() > t_end:
                raise SflyError(f"the realtime flight did not end in {wall_limit:.0f} s")
            time.sleep(0.1)
        for name in ("companion", "bridge", "autopilot"):
            stop(procs[name], signal.SIGINT, 30.0)
    finally:
        kill_all(procs.values())
        for f in logs.values():
            f.close()
        if pair is not None:
            pair.stop()
    wall_s = time.monotonic() - t0
    for name, p in procs.items():
        if p.returncode not in (0, -signal.SIGINT, 130):
            last = (out / f"{name}.log").read_text().strip().splitlines()
            raise SflyError(f"the {name} failed ({p.returncode}): {last[-1] if last else 'no output'}")
    r = results(out)
    r["wall_s"] = wall_s
    r["serial"] = serial
    (out / "realtime.json").write_text(json.dumps(r, indent=2) + "\n")
    return r


_BRIDGE_RT = re.compile(r"bridge: real time: (\d+) of (\d+) exchanges late \(([\d.]+) %, worst ([\d.]+) ms\), "
                        r"(\d+) of (\d+) frames late \(worst ([\d.]+) ms after its exposure\), (\d+) not rendered")


def results(out: Path) -> dict:
    """The figures of a realtime flight's folder: the bridge's counts, the companion's, and the
    navigation and tracking against the bridge's ground truth."""
    from tools.recorder import read_tum
    from tools.vision_flight import _evo_ate, _interp_truth
    out = Path(out)
    log = (out / "bridge.log").read_text()
    m = _BRIDGE_RT.search(log)
    if m is None:
        raise SflyError(f"{out / 'bridge.log'}: no real-time summary line (did the bridge stop cleanly?)")
    late, n, _, worst, flate, fn, fworst, fdrop = m.groups()
    c = json.loads((out / "companion" / "companion.json").read_text())
    r = {"exchanges": int(n), "exchanges_late": int(late), "exchanges_on_time_pct": 100.0 * (1 - int(late) / max(1, int(n))),
         "exchange_worst_late_ms": float(worst), "frames_rendered": int(fn), "frames_late_bridge": int(flate),
         "frames_not_rendered": int(fdrop), "frame_worst_late_ms": float(fworst),
         "frames_received": c["frames"]["received"], "frames_late_companion": c["frames"]["late"],
         "frame_age_ms": c["frames"]["age_ms"], "companion_ended": c["ended"], "fcu_time_s": c.get("fcu_time_s"),
         "vo_frames": c["vision_node"]["frames_processed"], "vo_losses": c["vision_node"]["vo_losses"],
         "ekf_resets": c["vision_node"].get("ekf_resets"), "fallback_switches": c["fallback_switches"],
         "fallback_steps": c["fallback_steps"], "reference_end_s": c["reference_end_s"]}
    # on time: handed to the frame link within a frame period of its exposure's end (the
    # simulator's part, as a camera's; not rendered counts as late); read in time: also taken
    # off the link by the companion's reader within that period (its own load on shared cores
    # included: the VO's keyframe steps hold Python's GIL for up to ~0.1 s)
    expected = r["frames_rendered"] + r["frames_not_rendered"]
    r["frames_on_time_pct"] = 100.0 * (r["frames_rendered"] - r["frames_late_bridge"]) / max(1, expected)
    r["frames_read_in_time_pct"] = 100.0 * (r["frames_received"] - r["frames_late_companion"]) / max(1, expected)
    r["frames_skipped_by_vo"] = c["frames"].get("skipped", 0)
    truth = read_tum(out / "bridge" / "groundtruth.tum")
    est = read_tum(out / "companion" / "estimate.tum")
    if len(est) >= 2 and len(truth) >= 2:
        end = c["reference_end_s"] or est[-1, 0]
        e = est[est[:, 0] <= end]
        p = _interp_truth(truth, e[:, 0])
        r["final_drift_m"] = float(np.linalg.norm(e[-1, 1:4] - p[-1]))
        r["ate_rmse_m"] = _evo_ate(truth, e)
        sel = (truth[:, 0] >= e[0, 0]) & (truth[:, 0] <= e[-1, 0])
        r["path_length_m"] = float(np.sum(np.linalg.norm(np.diff(truth[sel, 1:4], axis=0), axis=1)))
    ref = read_tum(out / "companion" / "reference.tum")
    if len(ref) and len(truth) >= 2:
        p = _interp_truth(truth, ref[:, 0])
        r["tracking_rms_m"] = float(np.sqrt(np.mean(np.sum((p - ref[:, 1:4]) ** 2, axis=1))))
    r["simulated_s"] = float(truth[-1, 0]) if len(truth) else 0.0
    return r


def summary_line(r: dict) -> str:
    line = (f"realtime vision flight{' over serial' if r.get('serial') else ''}: {r['simulated_s']:.0f} s simulated "
            f"in {r['wall_s']:.0f} s; HIL exchanges on time {r['exchanges_on_time_pct']:.2f} % "
            f"({r['exchanges_late']} of {r['exchanges']} late, worst {r['exchange_worst_late_ms']:.1f} ms); "
            f"frames on time {r['frames_on_time_pct']:.2f} % ({r['frames_late_bridge']} of "
            f"{r['frames_rendered'] + r['frames_not_rendered']} late, {r['frames_not_rendered']} not rendered), "
            f"read by the companion in time {r['frames_read_in_time_pct']:.1f} %")
    if "final_drift_m" in r:
        line += (f"; drift {r['final_drift_m']:.2f} m over {r['path_length_m']:.0f} m, ATE {r['ate_rmse_m']:.2f} m, "
                 f"tracking RMS {100 * r.get('tracking_rms_m', float('nan')):.0f} cm")
    return line
