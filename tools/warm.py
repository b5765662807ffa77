"""Compile the closed loop's numba kernels once, or load them from numba's disk cache.

    python -m tools.warm

The LLP (autopilot/llp_kernels.py), the flight dynamics' state (bridge/fdm.py), the
companion's EKF step (companion/ekf.py) and the cameras' renderer (bridge/camera.py). Each part
also warms its own kernels when it is built, so nothing compiles inside a tick; this does it for
all of them up front, e.g. before a test suite spawns processes on a clean clone: the first
compile takes ~10 s for the loop and the filter and ~35 s for the renderer, a cache load
milliseconds, and processes that start together before the cache is written each compile it
(a three-vehicle recording's three). Quiet; exit 0.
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


def warm_up_renderer() -> None:
    """The renderer's and the exposure's kernels, over a small world of the generated worlds'
    types (float32 heights, uint8 texture): the types, not the sizes, choose what compiles."""
    import numpy as np
    from bridge import camera
    from bridge.world import World
    rng = np.random.default_rng(0)
    w = World(height_m=(rng.random((96, 80)) * 3.0).astype(np.float32),
              texture=rng.integers(18, 238, (96, 80)).astype(np.uint8), m_per_px=0.05)
    camera.warm_up(camera.HeightFieldRenderer(w))


def main(argv=None) -> int:
    warm_up_kernels()
    warm_up_renderer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
