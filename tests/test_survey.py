"""The seeded survey `sfly record` flies: clear of the world's structures."""
import numpy as np
import pytest

from bridge.world import World
from bridge.worldgen import firefighter_area
from companion.survey import ObstacleHeights, clear_of, survey_path


def highest_within(world: World, north_m: float, east_m: float, radius_m: float) -> float:
    """The highest grid height within radius_m of a point, straight from the DEM (no ObstacleHeights)."""
    m = world.m_per_px
    r0, c0 = (north_m - world.north0_m) / m, (east_m - world.east0_m) / m
    k = int(np.ceil(radius_m / m)) + 1
    rows = np.arange(max(int(r0) - k, 0), min(int(r0) + k + 2, world.shape[0]))
    cols = np.arange(max(int(c0) - k, 0), min(int(c0) + k + 2, world.shape[1]))
    near = (rows[:, None] - r0) ** 2 + (cols[None, :] - c0) ** 2 <= (radius_m / m + 1.5) ** 2
    block = world.height_m[np.ix_(rows, cols)]
    return float(block[near].max()) if near.any() else 0.0


def least_clearance(world: World, path, radius_m: float = 1.5) -> float:
    """The least height of the path above the highest surface within radius_m of its track."""
    worst = np.inf
    for t in np.arange(0.0, path.duration_s(), 0.1):
        p, _, _ = path.sample(t)
        worst = min(worst, -p[2] - highest_within(world, p[0], p[1], radius_m))
    return worst


@pytest.mark.parametrize("seed", [1, 2, 5])
def test_the_survey_keeps_clear_of_the_structures(seed):
    world = firefighter_area(seed, m_per_px=0.05)
    blind = survey_path(seed)
    assert least_clearance(world, blind) < 0.0          # planned without the map, it flies into buildings
    path = survey_path(seed, heights=ObstacleHeights(world))
    assert least_clearance(world, path) >= 2.0 - 1e-6
    # the same survey otherwise: its first and last points, its headings, its lanes
    assert np.array_equal(path.waypoints[[0, -1]], blind.waypoints[[0, -1]])
    alts = -path.waypoints[:, 2]
    assert alts.max() - alts.min() > 3.0                # it still changes altitude


def test_a_block_under_the_first_leg_makes_the_path_climb_at_take_off_first():
    h = np.zeros((201, 201), np.float32)
    h[60:140, 40:80] = 5.0                               # a 5 m block 1.2-2.8 m north, 0.8-1.6 m east
    world = World(h, np.zeros_like(h, np.uint8), 0.02)
    heights = ObstacleHeights(world, corridor_m=0.5)
    w = np.array([(0.0, 0.0, -3.0, 0.0), (2.0, 3.0, -3.0, 0.5), (0.0, 0.0, -3.0, 0.0)])
    out = clear_of(w, heights, clearance_m=1.0)
    assert len(out) == 5                                 # a climb above the take-off point, and a descent
    assert np.allclose(out[1, :2], (0, 0)) and np.allclose(out[-2, :2], (0, 0))
    assert -out[1, 2] >= 6.0 and -out[2, 2] >= 6.0 and -out[-2, 2] >= 6.0
    assert out[0, 2] == out[-1, 2] == -3.0
    # far from the block nothing changes
    far = np.array([(0.0, 0.0, -3.0, 0.0), (-2.0, -3.0, -3.0, 0.5), (0.0, 0.0, -3.0, 0.0)])
    assert np.array_equal(clear_of(far, heights, clearance_m=1.0), far)


def test_the_vehicle_origin_is_where_the_map_is_read():
    h = np.zeros((101, 101), np.float32)
    h[40:60, 40:60] = 4.0                                # a 4 m block at world (0.8-1.2, 0.8-1.2) m
    world = World(h, np.zeros_like(h, np.uint8), 0.02)
    assert ObstacleHeights(world, corridor_m=0.1).along((1.0, 1.0), (1.0, 1.0)) == 4.0
    moved = ObstacleHeights(world, corridor_m=0.1, origin_ne_m=(1.0, 1.0))    # vehicle origin over the block
    assert moved.along((0.0, 0.0), (0.0, 0.0)) == 4.0
    assert moved.along((-0.9, -0.9), (-0.9, -0.9)) == 0.0
