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


# ------------------------------------------------------------------------------- the team survey

from bridge.worldgen import TAKEOFF_NED  # noqa: E402
from companion.survey import (PADS_NE_M, TEAM_AREA_E, TEAM_AREA_N, TEAM_SHORT, SurveyPath, TeamSurvey,  # noqa: E402
                              footprint_coverage, in_world, team_paths, track_crossings)


def world_paths(paths):
    return [SurveyPath(in_world(p, TAKEOFF_NED[k]), p.speed_mps, p.yaw_rate_dps) for k, p in enumerate(paths)]


@pytest.fixture(scope="module")
def area():
    return {seed: firefighter_area(seed, m_per_px=0.05) for seed in (1, 2)}


@pytest.mark.parametrize("seed", [1, 2])
def test_the_team_survey_covers_the_area_loops_crosses_and_keeps_clear(area, seed):
    world = area[seed]
    paths = team_paths(seed, 3, ObstacleHeights(world))
    assert PADS_NE_M == TAKEOFF_NED
    wp = world_paths(paths)
    for k, (p, w) in enumerate(zip(paths, wp)):
        local = p.waypoints
        # starts and ends at the take-off hold above its own pad, and passes over it once mid-way
        assert np.array_equal(local[0], [0, 0, -3, 0]) and np.allclose(local[-1, :3], [0, 0, -3])
        over_pad = [i for i in range(2, len(local) - 2) if np.allclose(local[i, :2], 0.0)]
        assert over_pad, f"mav{k + 1} never passes over its start mid-way"
        assert np.allclose(w.waypoints[0, :2], TAKEOFF_NED[k])
        alts = -local[1:-1, 2]
        assert alts.min() >= 4.0 - 1e-9 and alts.max() <= 12.0       # 4-12 m (but the take-off hold)
        assert p.duration_s() >= 180.0                                # at least 3 minutes of survey
        assert least_clearance(world, w) >= 2.0 - 1e-6                # clear of every structure
    for i in range(3):
        for j in range(i + 1, 3):
            assert len(track_crossings(wp[i].waypoints, wp[j].waypoints)) >= 2, (i + 1, j + 1)
    ground = footprint_coverage(wp, TEAM_AREA_N, TEAM_AREA_E)
    assert ground.all()                                               # every cell of the area, at the datum
    dem = footprint_coverage(wp, TEAM_AREA_N, TEAM_AREA_E, cell_m=0.5, surface=np.vectorize(world.height_at))
    assert dem.mean() > 0.99                                          # ... and almost all on the roofs too


def test_team_paths_depend_on_the_seed_only():
    a, b, c = (team_paths(s, 3) for s in (1, 1, 2))
    assert all(np.array_equal(p.waypoints, q.waypoints) and p.speed_mps == q.speed_mps for p, q in zip(a, b))
    assert all(p.waypoints.shape != q.waypoints.shape or not np.allclose(p.waypoints, q.waypoints)
               for p, q in zip(a, c))


def test_the_short_team_survey_still_loops_and_crosses(area):
    paths = team_paths(1, 3, ObstacleHeights(area[1]), TEAM_SHORT)
    wp = world_paths(paths)
    assert all(p.duration_s() < 30.0 for p in paths)
    for p in paths:
        assert any(np.allclose(x[:2], 0.0) for x in p.waypoints[2:-2])
    for i in range(3):
        for j in range(i + 1, 3):
            assert track_crossings(wp[i].waypoints, wp[j].waypoints)
    assert footprint_coverage(wp, TEAM_SHORT.area_n, TEAM_SHORT.area_e).all()


def test_a_path_too_short_for_the_minimum_is_flown_slower():
    fast = team_paths(3, 2, survey=TeamSurvey(area_n=(-3.0, 9.0), area_e=(-3.0, 9.0), min_flight_s=0.0))
    slow = team_paths(3, 2, survey=TeamSurvey(area_n=(-3.0, 9.0), area_e=(-3.0, 9.0), min_flight_s=60.0))
    for f, s in zip(fast, slow):
        assert np.array_equal(f.waypoints, s.waypoints)
        assert s.speed_mps < f.speed_mps and 60.0 <= s.duration_s() < 60.5


def test_track_crossings():
    x = np.array([(0.0, 0.0), (10.0, 10.0)])
    assert track_crossings(x, np.array([(0.0, 10.0), (10.0, 0.0)])) == [(5.0, 5.0)]
    assert track_crossings(x, np.array([(1.0, 0.0), (11.0, 10.0)])) == []           # parallel
    assert track_crossings(x, np.array([(10.0, 10.0), (20.0, 0.0)])) == []          # touching at an end
    lawn = np.array([(0.0, 0.0), (0.0, 10.0), (2.0, 10.0), (2.0, 0.0)])
    assert len(track_crossings(lawn, np.array([(-1.0, 5.0), (3.0, 5.0)]))) == 2


def test_footprint_coverage_is_the_pinhole_view_turned_with_the_heading():
    from airframes.firefly import CAM0
    tx, ty = (min(CAM0.cx, 751 - CAM0.cx) / CAM0.fx, min(CAM0.cy, 479 - CAM0.cy) / CAM0.fy)
    hover = SurveyPath(np.array([(0.0, 0.0, -10.0, np.pi / 2), (0.0, 0.0, -10.0, np.pi / 2)]))   # facing east
    seen = footprint_coverage([hover], (-20.0, 20.0), (-20.0, 20.0), cell_m=0.1)
    rows, cols = np.nonzero(seen)
    north = -20.0 + 0.1 * (rows + 0.5)
    east = -20.0 + 0.1 * (cols + 0.5)
    # facing east, the image's x (body right) runs south: the wide side along north
    assert abs(north).max() == pytest.approx(10 * tx, abs=0.1) and abs(east).max() == pytest.approx(10 * ty, abs=0.1)
    low = footprint_coverage([hover], (-20.0, 20.0), (-20.0, 20.0), cell_m=0.1, surface=lambda n, e: 5.0 + 0 * n)
    assert low.sum() == pytest.approx(seen.sum() / 4, rel=0.05)       # a surface 5 m up: half the size each way
