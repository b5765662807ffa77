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


def warm_up_kernels() -> None:
    import airframes
    from autopilot import llp_kernels
    from autopilot.attitude import AttitudeController
    from autopilot.attitude_estimator import AttitudeEstimator
    from autopilot.failure_detector import RotorFailureDetector
    from autopilot.mixer import Mixer
    from autopilot.position_estimator import PositionEstimator
    from bridge.fdm import FlightDynamics
    from common.config import Origin
    from companion import ekf

    af = airframes.load("firefly", "")
    llp_kernels.warm_up(AttitudeEstimator(), PositionEstimator(),
                        AttitudeController((af.ixx_kgm2, af.iyy_kgm2, af.izz_kgm2)), Mixer(af),
                        RotorFailureDetector(af))
    o = Origin()
    FlightDynamics(af, lat0_deg=o.lat_deg, lon0_deg=o.lon_deg, alt0_amsl_m=o.alt_amsl_m)
    ekf.warm_up()


def main(argv=None) -> int:
    warm_up_kernels()
    return 0


if __name__ == "__main__":
    sys.exit(main())
