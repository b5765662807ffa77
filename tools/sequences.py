"""Named flights for data sets: `sfly record --sequence NAME` (default: the seeded survey).

Each is a path in local NED over the firefighter area (see bridge/worldgen.py for the plan),
flown after take-off to 3 m above the first pad, in offboard mode on motion capture; each
starts and ends at (0, 0, -3). Rows are (north, east, down, yaw, hold_s): the vehicle
flies to the point and stays there hold_s seconds. The visual-odometry tests and benchmark
use these names; the seed varies the world's textures and the sensor noise, not the path.

- hover: a 1 m sidestep (parallax to initialise on), then 20 s of hover at 3 m;
- slow: a 8 m x 4 m lawn-mower at 4 m, 0.5 m/s;
- fast: a 25 m x 8 m loop at 6 m (clear of the 5.2 m container stack and the 3 m maze
  walls by at least 3 m), 3 m/s (4.5 m/s at the middle of each leg);
- rotation: yaw on the spot at 4 m, 360 deg each way at 45 deg/s;
- altitude: climb from 2 m to 15 m and back over flat ground at 0.5 m/s;
- structures: passes at 11 m over the 8.3 m tower, the 6.5 m house and the 4.2 m hall;
- textureless / saturated (world firefighter-hazards): out over the plain tarpaulin, or
  the white sheet, at 2.5 m, a hold, and back over the textured apron;
- fast-rotation: 360 deg of yaw at 180 deg/s at 4 m, then hold.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import SflyError
from companion.survey import SurveyPath

D = np.deg2rad


@dataclass(frozen=True)
class Sequence:
    name: str
    rows: tuple[tuple[float, float, float, float, float], ...]
    speed_mps: float = 1.0
    yaw_rate_dps: float = 30.0
    world: str = "firefighter"
    nominal: bool = True                 # False: a failure case (loss expected), not held to the accuracy target

    def path(self) -> SurveyPath:
        pts, holds = [], []
        for n, e, d, yaw, hold in self.rows:
            pts.append((n, e, d, yaw))
            holds.append(0.0)
            if hold > 0:
                pts.append((n, e, d, yaw))
                holds.append(hold)
        # leg k ends at point k + 1: its minimum time is that point's hold (0: the default 1 s)
        return SurveyPath(np.array(pts, dtype=float), self.speed_mps, self.yaw_rate_dps,
                          leg_min_s=tuple(holds[1:]))


def _s(*rows):
    return tuple(tuple(float(x) for x in (r + (0.0,) * (5 - len(r)))) for r in rows)


SEQUENCES = {s.name: s for s in (
    Sequence("hover", _s((0, 0, -3, 0), (1, 0, -3, 0), (0, 0, -3, 0, 20.0)), speed_mps=0.5),
    Sequence("slow", _s((0, 0, -3, 0), (0, 0, -4, 0), (8, 0, -4, 0), (8, 4, -4, 0), (0, 4, -4, 0), (0, 0, -4, 0),
                        (0, 0, -3, 0)), speed_mps=0.5),
    Sequence("fast", _s((0, 0, -3, 0), (0, 0, -6, 0), (0, 3, -6, 0), (25, 3, -6, 0), (25, 11, -6, 0), (0, 11, -6, 0),
                        (0, 0, -6, 0), (0, 0, -3, 0)), speed_mps=3.0),
    Sequence("rotation", _s((0, 0, -3, 0), (0, 0, -4, 0), (0, 0, -4, D(120)), (0, 0, -4, D(240)), (0, 0, -4, D(360)),
                            (0, 0, -4, D(240)), (0, 0, -4, D(120)), (0, 0, -4, 0), (0, 0, -3, 0)),
             yaw_rate_dps=45.0),
    Sequence("altitude", _s((0, 0, -3, 0), (0, 0, -5, 0), (10, 11, -5, 0), (10, 11, -2, 0, 2.0),
                            (10, 11, -15, 0, 3.0), (10, 11, -3, 0), (0, 0, -5, 0), (0, 0, -3, 0)), speed_mps=0.5),
    Sequence("structures", _s((0, 0, -3, 0), (0, 0, -11, 0), (36, 19, -11, 0), (36, 24, -11, D(90)),
                              (10, 24, -11, D(90)), (10, 8, -11, D(180)), (0, 0, -6, 0), (0, 0, -3, 0)),
             speed_mps=1.5),
    Sequence("textureless", _s((0, 0, -3, 0), (0, 0, -2.5, 0), (-8, 5, -2.5, 0, 4.0), (0, 0, -2.5, 0, 3.0),
                               (0, 0, -3, 0)), world="firefighter-hazards", nominal=False),
    Sequence("saturated", _s((0, 0, -3, 0), (0, 0, -2.5, 0), (8, -8, -2.5, 0, 4.0), (0, 0, -2.5, 0, 3.0),
                             (0, 0, -3, 0)), world="firefighter-hazards", nominal=False),
    Sequence("fast-rotation", _s((0, 0, -3, 0), (0, 0, -4, 0, 2.0), (0, 0, -4, D(120)), (0, 0, -4, D(240)),
                                 (0, 0, -4, D(360), 4.0), (0, 0, -3, 0)), yaw_rate_dps=180.0, nominal=False),
)}


def sequence_path(name: str | None, seed: int) -> tuple[SurveyPath | None, str | None]:
    """(path, world name or None for the scenario's) for a sequence name; None or "survey": no path
    (record() plans the seeded survey over the world it flies in)."""
    if name is None or name == "survey":
        return None, None
    if name not in SEQUENCES:
        raise SflyError(f"unknown sequence '{name}' (known: survey, {', '.join(SEQUENCES)})")
    s = SEQUENCES[name]
    return s.path(), s.world
