"""Compile the closed loop's numba kernels once, or load them from numba's disk cache.

    python -m tools.warm

The LLP (autopilot/llp_kernels.py), the flight dynamics' state (bridge/fdm.py) and the
companion's EKF step (companion/ekf.py). Each part also warms its own kernels when it is built,
so nothing compiles inside a tick; this does it for all of them up front, e.g. before a test
suite spawns processes on a clean clone (the first compile takes seconds, a cache load
milliseconds). Quiet; exit 0.
"""
from __future__ import annotations

import sys


_loop_warm = False


def warm_up_loop() -> None:
    """The LLP's and the flight dynamics' kernels (what every simulation runs); once a process."""
    global _loop_warm
    if _loop_warm:
        return
    import airframes
    from autopilot import llp_kernels
    from autopilot.attitude import AttitudeController
    from autopilot.attitude_estimator import AttitudeEstimator
    from autopilot.failure_detector import RotorFailureDetector
    from autopilot.mixer import Mixer
    from autopilot.position_estimator import PositionEstimator
    from bridge.fdm import FlightDynamics
    from common.config import Origin

    af = airframes.load("firefly", "")
    llp_kernels.warm_up(AttitudeEstimator(), PositionEstimator(),
                        AttitudeController((af.ixx_kgm2, af.iyy_kgm2, af.izz_kgm2)), Mixer(af),
                        RotorFailureDetector(af))
    o = Origin()
    FlightDynamics(af, lat0_deg=o.lat_deg, lon0_deg=o.lon_deg, alt0_amsl_m=o.alt_amsl_m)
    _loop_warm = True


def warm_up_kernels() -> None:
    """The loop's kernels and the companion's EKF step."""
    from companion import ekf
    warm_up_loop()
    ekf.warm_up()


def main(argv=None) -> int:
    warm_up_kernels()
    return 0


if __name__ == "__main__":
    sys.exit(main())
