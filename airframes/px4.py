"""One of our airframes for PX4: a parameter file and a PX4 SITL airframe, generated from the spec.

    python -m airframes.px4 [--airframe firefly] [--out DIR] [--install PX4_BUILD_DIR] [--check]

Writes `DIR/<name>.params` (default `airframes/<name>/px4/`): one `param set NAME VALUE` a
line, as PX4's shell (pxh> in SITL, nsh on a board for HITL) and its airframe scripts take
them, and `DIR/<AUTOSTART>_sfly_<name>`, an init.d-posix airframe that sources PX4's JSBSim
hexarotor (`3011_jsbsim_hexarotor_x`, itself PX4's multicopter defaults) and then the
parameter file, installed beside it. `--install` copies both into a PX4 SITL build's
`etc/init.d-posix/airframes/` (e.g. `PX4-Autopilot/build/px4_sitl_default`); PX4 then boots it
with `PX4_SYS_AUTOSTART=<AUTOSTART>`. `--check` says whether the files in DIR are what the spec
gives now (exit 1 if not), which `tests/test_px4.py` asks without a PX4.

What the parameters carry and why (PX4's names, PX4's units):
- Control allocation from the rotors (`airframes.spec.Rotor`, `MotorModel`): CA_ROTOR_COUNT;
  per rotor CA_ROTORn_PX/PY/PZ (m, body FRD, n = our rotor n + 1: PX4's motor n + 1 is
  PWM_MAIN_FUNC n + 1 = HIL_ACTUATOR_CONTROLS.controls[n], which the bridge gives our rotor
  n + 1), CA_ROTORn_KM = spin x kappa (PX4: positive for a counter-clockwise rotor, as our
  spin +1), CA_ROTORn_CT = the rotor's thrust at full command (N: PX4's thrust = CT u^2).
- THR_MDL_FAC 1: our thrust goes with the square of the command (`MotorModel`), PX4's
  model factor 1 is exactly that. MPC_THR_HOVER: the FireFly's weight over its full thrust.
- EKF2 for the bridge's sensors: motion capture comes as ODOMETRY with
  MAV_ESTIMATOR_TYPE_VISION when the peer is PX4 (`bridge.hil`: PX4 sends MOCAP to a topic
  EKF2 does not read), fused as external vision (EKF2_EV_CTRL 11: horizontal and vertical
  position and yaw; the bridge sends no velocity), its noise from the parameters (the bridge
  sends no covariance: EKF2_EV_NOISE_MD 1, EKF2_EVP_NOISE and EKF2_EVA_NOISE at PX4's minimum,
  above the bridge's millimetre noise), no delay (the bridge's sensors have none:
  EKF2_EV_DELAY, EKF2_GPS_DELAY 0);
  one IMU (EKF2_MULTI_IMU 0). The height from motion capture (EKF2_HGT_REF 3): with the
  barometer as the reference and motion capture fused as a relative height, PX4's estimate ran
  0.5 m from the truth within 30 s of hover. EKF2 does not fall back from a missing reference,
  so on GPS (`SFLY_SENSORS=gps`, `<name>_gps.params`) the barometer is the reference and GNSS
  height is left out (EKF2_GPS_CTRL 5: it carries the bridge's 0.8 m of height error with a
  60 s correlation; fused, the hover's height error was 0.37 m RMS, without it 0.11 m).
- SYS_FAILURE_EN 1 and CA_FAILURE_MODE 1: PX4's `failure motor off` (MAV_CMD_INJECT_FAILURE
  to PX4) stops a motor and PX4's allocation then leaves it out, as our FCU's redundancy does.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from airframes.spec import Airframe

AUTOSTART = 22100                    # not taken by any PX4 airframe
PX4_BASE = "3011_jsbsim_hexarotor_x"


def _fmt(v) -> str:
    if isinstance(v, int):
        return str(v)
    s = f"{v:.6f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def parameters(af: Airframe) -> list[tuple[str, object, str]]:
    """(name, value, why) for every parameter the airframe sets on PX4."""
    rows: list[tuple[str, object, str]] = [
        ("MAV_TYPE", 13, "hexarotor"),
        ("CA_AIRFRAME", 0, "multirotor"),
        ("CA_ROTOR_COUNT", len(af.rotors), f"{af.name}'s rotors"),
    ]
    for r in af.rotors:
        n = r.index - 1
        px, py, pz = r.p_in_body_m
        rows += [(f"CA_ROTOR{n}_PX", round(px, 6), f"rotor {r.index}, m forward of the CG"),
                 (f"CA_ROTOR{n}_PY", round(py, 6), f"rotor {r.index}, m right of the CG"),
                 (f"CA_ROTOR{n}_PZ", round(pz, 6), f"rotor {r.index}, m below the CG"),
                 (f"CA_ROTOR{n}_KM", round(r.spin * af.motor.kappa_m, 6),
                  f"rotor {r.index}: {'counter-clockwise' if r.spin > 0 else 'clockwise'}, torque/thrust"),
                 (f"CA_ROTOR{n}_CT", round(af.motor.thrust_max_n, 6), f"rotor {r.index}: N at full command")]
    rows += [(f"PWM_MAIN_FUNC{k}", 100 + k, f"output {k}: motor {k}") for k in range(1, len(af.rotors) + 1)]
    rows += [
        ("THR_MDL_FAC", 1.0, "thrust ~ command squared"),
        ("MPC_THR_HOVER", round(af.hover_thrust_fraction, 4), f"{af.mass_kg:.2f} kg on {af.thrust_max_total_n:.0f} N"),
        ("EKF2_EV_CTRL", 11, "external vision (the bridge's motion capture): horizontal, vertical position, yaw"),
        ("EKF2_HGT_REF", 3, "height from motion capture (the barometer as the reference drifted 0.5 m in 30 s)"),
        ("EKF2_EV_NOISE_MD", 1, "EV noise from these parameters (the bridge sends no covariance)"),
        ("EKF2_EVP_NOISE", 0.01, "m, PX4's minimum"),
        ("EKF2_EVA_NOISE", 0.05, "rad, PX4's minimum"),
        ("EKF2_EV_DELAY", 0, "ms: the bridge's motion capture has no latency"),
        ("EKF2_GPS_DELAY", 0, "ms: nor has its GPS"),
        ("EKF2_MULTI_IMU", 0, "one IMU"),
        ("SYS_FAILURE_EN", 1, "failure injection (MAV_CMD_INJECT_FAILURE)"),
        ("CA_FAILURE_MODE", 1, "a failed motor is left out of the allocation"),
    ]
    return rows


GPS_PARAMETERS = [
    ("EKF2_EV_CTRL", 0, "no external vision"),
    ("EKF2_HGT_REF", 0, "the barometer as the height reference"),
    ("EKF2_GPS_CTRL", 5, "GNSS position and velocity, not its height (0.8 m of error with a 60 s correlation)"),
]


def params_text(af: Airframe, gps: bool = False) -> str:
    what = "on GPS (a scenario with gps = true, mocap = false), after " + f"{af.name}.params" if gps else \
        "on the bridge's default sensors (motion capture, no GPS)"
    out = [f"# {af.name} for PX4 {what}: generated by `python -m airframes.px4` from airframes/{af.name}",
           "# (do not edit; regenerate). One `param set NAME VALUE` a line, as PX4's shell and airframe scripts",
           "# take them; each after a comment line of its own (a board's nsh reads no comment after a command)."]
    for name, value, why in (GPS_PARAMETERS if gps else parameters(af)):
        out += [f"# {why}", f"param set {name} {_fmt(value)}"]
    return "\n".join(out) + "\n"


def airframe_name(af: Airframe) -> str:
    return f"{AUTOSTART}_sfly_{af.name}"


def airframe_text(af: Airframe) -> str:
    return f"""#!/bin/sh
#
# @name sfly-hil {af.name} (the `sfly bridge` JSBSim model)
#
# @type Hexarotor x
# @class Copter
#
# Generated by `python -m airframes.px4` from airframes/{af.name}: PX4's JSBSim hexarotor,
# then the {af.name}'s parameters ({af.name}.params beside this file) for the bridge's default
# sensors (motion capture as external vision); with SFLY_SENSORS=gps in the environment, then
# {af.name}_gps.params (GPS and the barometer).
#

. ${{R}}etc/init.d-posix/airframes/{PX4_BASE}

. ${{R}}etc/init.d-posix/airframes/{af.name}.params
if [ "$SFLY_SENSORS" = "gps" ]
then
	. ${{R}}etc/init.d-posix/airframes/{af.name}_gps.params
fi
"""


def files(af: Airframe) -> dict[str, str]:
    return {f"{af.name}.params": params_text(af), f"{af.name}_gps.params": params_text(af, gps=True),
            airframe_name(af): airframe_text(af)}


def main(argv=None) -> int:
    import airframes
    ap = argparse.ArgumentParser(prog="python -m airframes.px4", description=__doc__.splitlines()[0])
    ap.add_argument("--airframe", default="firefly")
    ap.add_argument("--out", help="where the files go (default airframes/<airframe>/px4)")
    ap.add_argument("--install", metavar="PX4_BUILD_DIR",
                    help="also copy them into this PX4 SITL build's etc/init.d-posix/airframes/")
    ap.add_argument("--check", action="store_true", help="only say whether the files in --out are up to date")
    a = ap.parse_args(argv)
    af = airframes.load(a.airframe, "")
    out = Path(a.out) if a.out else af.folder / "px4"
    want = files(af)
    if a.check:
        stale = [n for n, text in want.items() if not (out / n).is_file() or (out / n).read_text() != text]
        if stale:
            print(f"{out}: {', '.join(stale)} differ from airframes/{a.airframe}: run python -m airframes.px4",
                  file=sys.stderr)
            return 1
        return 0
    out.mkdir(parents=True, exist_ok=True)
    for n, text in want.items():
        (out / n).write_text(text)
    if a.install:
        dest = Path(a.install) / "etc" / "init.d-posix" / "airframes"
        if not (dest / PX4_BASE).is_file():
            print(f"--install {a.install}: no {dest / PX4_BASE} (not a PX4 SITL build folder?)", file=sys.stderr)
            return 2
        for n in want:
            shutil.copyfile(out / n, dest / n)
        print(f"installed {', '.join(want)} into {dest}: PX4_SYS_AUTOSTART={AUTOSTART}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
