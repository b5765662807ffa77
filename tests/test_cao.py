"""Surveillance coverage (groundstation/coverage.py, cao.py, paths.py; tools/cao.py): eq. (4)
against a hand computation, line of sight, the constraints, CAO on the firefighter area's true
DEM, the paths, and the command line with its bad inputs."""
import json
import math
import subprocess

import numpy as np
import pytest

from conftest import ROOT, SFLY
from groundstation.cao import CaoConfig, CaoError, Constraints, cao, default_start
from groundstation.coverage import CoverageCost, CoverageError, CoverageParams, Terrain
from groundstation.mapping.heightmap import HeightMap
from groundstation.paths import PathError, plan_team


def _terrain(h, cell=1.0, n0=0.0, e0=0.0):
    hm = HeightMap(np.asarray(h, np.float32), n0, e0, cell, 0.0)
    return Terrain.from_heightmap(hm, cell)


def test_cost_against_a_hand_computation():
    """3 x 3 flat cells of 1 m; one vehicle 2 m over the middle, a 90 deg cone: the middle cell
    (2 m below) and its four side neighbours (sqrt(5) m away, 26.6 deg off vertical) are seen,
    the corners (35.3 deg) too; a 60 deg cone leaves the corners out, a 40 deg one all but the middle."""
    t = _terrain(np.zeros((3, 3)))
    c = CoverageCost(t, CoverageParams(fov_deg=90.0, K=100.0, cell_m=1.0))
    P = [[1.0, 1.0, -2.0]]
    J, share = c.evaluate(P)
    assert share == 1.0
    assert J == pytest.approx(4.0 + 4 * 5.0 + 4 * 6.0)            # sum of squared distances times 1 m^2
    c60 = CoverageCost(t, CoverageParams(fov_deg=60.0, K=100.0, cell_m=1.0))
    J, share = c60.evaluate(P)
    assert share == pytest.approx(5 / 9)
    assert J == pytest.approx(4.0 + 4 * 5.0 + 4 * 100.0)           # K times the four unseen m^2
    J, share = CoverageCost(t, CoverageParams(fov_deg=40.0, K=100.0)).evaluate(P)
    assert share == pytest.approx(1 / 9) and J == pytest.approx(4.0 + 8 * 100.0)
    # out of range: nothing seen
    J, share = CoverageCost(t, CoverageParams(fov_deg=90.0, K=100.0, sensor_range_m=1.5)).evaluate(P)
    assert share == 0.0 and J == pytest.approx(900.0)
    # two vehicles: each cell counts the closer one that sees it
    J2, _ = c.evaluate([[1.0, 1.0, -2.0], [1.0, 1.0, -1.5]])     # the lower one sees all (corners 43.3 deg)
    assert J2 == pytest.approx(2.25 + 4 * 3.25 + 4 * 4.25)
    J2, _ = c.evaluate([[1.0, 1.0, -2.0], [1.0, 1.0, -0.8]])     # ... at 0.8 m only the middle (sides 51 deg)
    assert J2 == pytest.approx(0.64 + 4 * 5.0 + 4 * 6.0)


def test_a_wall_blocks_the_line_of_sight():
    """A 2.5 m wall across a 12 m strip; a vehicle 3 m up, 3 m before it: it sees up to the wall
    and the wall's top, not the ground behind it; without the wall, everything."""
    h = np.zeros((1, 12))
    h[0, 6] = 2.5
    c = CoverageCost(_terrain(h), CoverageParams(fov_deg=170.0, cell_m=1.0))
    vis = c.visibility([[0.0, 3.0, -3.0]])[0, 0]
    assert vis[:7].all()                                           # up to the wall, and its top
    assert not vis[8:].any()                                       # in its shadow
    assert CoverageCost(_terrain(np.zeros((1, 12))), CoverageParams(fov_deg=170.0)).visibility(
        [[0.0, 3.0, -3.0]])[0, 0].all()
    vis = c.visibility([[0.0, 10.0, -12.0]])[0, 0]                # over the far side
    assert vis[6:].all() and not vis[:6].all()


def test_holes_are_left_out_and_take_their_neighbours_height():
    h = np.zeros((6, 6), np.float32)
    h[2:4, 2:4] = 4.0
    h[2, 2] = np.nan                                               # a hole in a roof
    t = _terrain(h)
    assert not t.known[2, 2] and t.known.sum() == 35
    assert t.height_m[2, 2] == pytest.approx(4.0)                 # filled from the roof around it
    c = CoverageCost(t, CoverageParams(cell_m=1.0))
    P = [[2.5, 2.5, -10.0]]
    J, share = c.evaluate(P)
    vis = c.visibility(P)[0]
    assert not vis[2, 2] and share == pytest.approx(vis.sum() / 35)   # of the observed area
    assert vis[2:4, 2:4].sum() == 3 and vis[0].all()               # the roof; the ground beyond its shadow
    assert not vis[1, 1]                                           # the block's edge hides its foot
    cons = Constraints(t, CoverageParams(cell_m=1.0))
    assert "above the surface" in cons.violation([[2.0, 2.0, -5.0]])   # the hole is a roof: no clearance
    with pytest.raises(CoverageError, match="no observed cell"):
        _terrain(np.full((3, 3), np.nan))


def test_each_constraint_is_held_and_a_start_repaired():
    h = np.zeros((20, 20))
    h[5:10, 5:10] = 6.0                                            # a building
    t = _terrain(h)
    p = CoverageParams(cell_m=1.0)
    cons = Constraints(t, p)
    assert cons.violation([[2.0, 2.0, -5.0], [2.0, 15.0, -5.0]]) is None
    assert "outside the terrain" in cons.violation([[25.0, 2.0, -5.0]])
    assert "above the datum" in cons.violation([[2.0, 2.0, -16.0]])
    assert "above the surface" in cons.violation([[7.0, 7.0, -7.0]])      # 1 m over the roof
    assert "above the surface" in cons.violation([[7.0, 7.0, -3.0]])      # inside the building
    assert "apart" in cons.violation([[2.0, 2.0, -5.0], [2.0, 4.0, -5.0]])
    fixed = cons.repair([[7.0, 7.0, -3.0], [7.0, 7.0, -3.0], [30.0, -4.0, -20.0]])
    assert cons.violation(fixed) is None
    assert t.datum_down_m - fixed[0, 2] >= 8.0 - 1e-9              # lifted over the roof
    with pytest.raises(CaoError, match="cannot be held"):
        cons.check_team(500)
    with pytest.raises(CaoError, match="breaks a constraint"):
        cao(CoverageCost(t, p), [[7.0, 7.0, -3.0]], CaoConfig(evaluations=5))
    with pytest.raises(CoverageError, match="not finite"):
        CoverageCost(t, p).evaluate([[math.nan, 0.0, -5.0]])
    with pytest.raises(CoverageError):
        CoverageParams(fov_deg=200.0)


@pytest.fixture(scope="module")
def firefighter_terrain():
    from bridge.worldgen import firefighter_area
    from groundstation.mapping.truth import true_heightmap
    hm = true_heightmap(firefighter_area(1))
    return hm, Terrain.from_heightmap(hm, 1.0)


def test_cao_improves_the_coverage_and_reproduces(firefighter_terrain):
    """From a row along the south edge: within 400 evaluations CAO sees more than the best of
    three hand-placed teams of the issue (63-72 %), every configuration it measured keeps the
    constraints, and the same seed gives the same run."""
    _, t = firefighter_terrain
    p = CoverageParams()
    cost = CoverageCost(t, p)
    cons = Constraints(t, p)
    P0 = default_start(t, 3, p)
    seen = []
    r = cao(cost, P0, CaoConfig(evaluations=400, seed=3), cons,
            on_step=lambda k, P, J, s: seen.append(cons.violation(P)))
    J0, s0 = cost.evaluate(P0)
    print(f"\nCAO, 400 evaluations: J {J0:.4g} -> {r.J:.4g}, seen {100 * s0:.1f} % -> {100 * r.visible_share:.1f} %")
    assert r.J < 0.6 * J0 and r.visible_share > 0.70
    assert seen == [None] * len(seen) and len(seen) == 400
    bests = [h[3] for h in r.history]
    assert all(b2 <= b1 for b1, b2 in zip(bests, bests[1:]))
    again = cao(cost, P0, CaoConfig(evaluations=400, seed=3), cons)
    assert np.array_equal(again.P, r.P) and again.J == r.J


def test_paths_keep_the_clearance_and_the_separation(firefighter_terrain):
    """Three vehicles from their pads to poses across the area, one at a time: every leg clears
    the surface by the clearance and passes the others by the separation."""
    _, t = firefighter_terrain
    p = CoverageParams()
    starts = np.array([[0.0, 0.0, -4.0], [0.0, 3.0, -4.0], [0.0, 6.0, -4.0]])
    goals = np.array([[30.0, 8.0, -6.0], [20.0, 25.0, -12.0], [12.0, 18.0, -10.0]])   # behind the hall, over it
    plan = plan_team(t, starts, goals, p)
    where = starts.copy()
    for k in plan.order:
        pts = np.vstack([where[k], plan.paths[k]])
        assert np.allclose(pts[-1], goals[k])
        for a, b in zip(pts, pts[1:]):
            for f in np.linspace(0, 1, 60):
                x = (1 - f) * a + f * b
                assert t.datum_down_m - x[2] >= t.surface_up_at(x[0], x[1], p.footprint_m) + p.min_clearance_m - 1e-6
                others = np.delete(where, k, axis=0)
                assert np.linalg.norm(others - x, axis=1).min() >= p.min_separation_m - 1e-6
        where[k] = goals[k]
    with pytest.raises(PathError, match="within"):
        plan_team(t, starts, np.array([[10.0, 10.0, -8.0], [10.0, 11.0, -8.0], [30.0, 5.0, -8.0]]), p)


def _flights(starts, plan, speed=2.0, climb=0.7):
    from companion.trajectory import Waypoints
    out = []
    for k, path in enumerate(plan.paths):
        yaw = np.full(len(path), np.nan)
        yaw[-1] = 0.0
        out.append(Waypoints(np.asarray(path, float), yaw, speed, climb).trajectory(starts[k], 0.0))
    return out


def _pair_distances(flights, departs, t):
    P = [np.asarray(f.sample(t - d).p_ned_m) for f, d in zip(flights, departs)]
    return {(i, j): np.linalg.norm(P[i] - P[j], axis=1) for i in range(len(P)) for j in range(i + 1, len(P))}


def test_staggered_flights_keep_the_one_at_a_time_separation(firefighter_terrain):
    """The same team's flights overlapped (groundstation.paths.stagger): they end sooner than one
    at a time, each vehicle leaves no earlier than the one before it, and on a grid five times
    finer than stagger's own, no pair comes closer than keep_m or than the one-at-a-time
    schedule brings it (within what 0.1 s of flight at 2 m/s can close); a vehicle whose path
    crosses another's leaves late enough to cross behind it."""
    from groundstation.paths import stagger
    _, t = firefighter_terrain
    p = CoverageParams()
    starts = np.array([[0.0, 0.0, -4.0], [0.0, 3.0, -4.0], [0.0, 6.0, -4.0]])
    goals = np.array([[30.0, 8.0, -6.0], [20.0, 25.0, -12.0], [12.0, 18.0, -10.0]])
    plan = plan_team(t, starts, goals, p)
    flights = _flights(starts, plan)
    keep, margin = p.min_separation_m + 0.5, 4.0
    seq, at = [0.0] * 3, 0.0
    for k in plan.order:
        seq[k] = at
        at += flights[k].duration_s + margin
    d = stagger(flights, plan.order, keep_m=keep, margin_s=margin)
    end = lambda dep: max(x + f.duration_s for x, f in zip(dep, flights))
    print(f"\nthree flights one at a time: {end(seq):.1f} s; staggered {end(d):.1f} s, departures {d}")
    assert end(d) < end(seq) - 5.0
    assert [d[k] for k in plan.order] == sorted(d) and d[plan.order[0]] == 0.0
    grid = np.arange(0.0, end(seq) + 1.0, 0.02)
    one, both = _pair_distances(flights, seq, grid), _pair_distances(flights, d, grid)
    for pair in one:
        assert both[pair].min() >= min(keep, one[pair].min()) - 0.1, pair
    # B's path crosses A's: it leaves late enough to cross behind A, sooner than one at a time
    from companion.trajectory import min_snap
    f2 = [min_snap(np.array([[0.0, 0.0, -4.0], [10.0, 0.0, -4.0]]), speed_mps=2.0),
          min_snap(np.array([[5.0, -4.5, -4.0], [5.0, 6.0, -4.0]]), speed_mps=2.0)]
    d2 = stagger(f2, [0, 1], keep_m=keep, margin_s=margin)
    grid2 = np.arange(0.0, 40.0, 0.02)
    gap = _pair_distances(f2, d2, grid2)[(0, 1)]
    print(f"crossing: B leaves at {d2[1]:.1f} s (one at a time: {f2[0].duration_s + margin:.1f} s), "
          f"closest {gap.min():.2f} m")
    assert 0.0 < d2[1] < f2[0].duration_s + margin and gap.min() >= keep - 0.1
    assert _pair_distances(f2, [0.0, 0.0], grid2)[(0, 1)].min() < keep      # leaving together would not do
    with pytest.raises(PathError, match="order"):
        stagger(f2, [1, 1], keep_m=keep)


def test_sfly_dem_and_cao_write_the_documented_files(tmp_path):
    dem = tmp_path / "dem"
    r = subprocess.run(SFLY + ["dem", "--seed", "1", "--out", str(dem)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    meta = json.loads((dem / "heightmap.json").read_text())
    assert meta["frame"] == "world" and meta["cell_m"] == pytest.approx(0.1)
    out = tmp_path / "cao"
    r = subprocess.run(SFLY + ["cao", "--dem", str(dem), "--vehicles", "3", "--out", str(out), "--evaluations", "300"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("cao: 3 vehicles see") and len(r.stdout.splitlines()) == 1
    poses = json.loads((out / "poses.json").read_text())
    assert poses["frame"] == "world" and [v["id"] for v in poses["vehicles"]] == [1, 2, 3]
    for k in ("K", "sensor_range_m", "fov_deg", "max_height_m", "min_clearance_m", "min_separation_m", "cell_m"):
        assert k in poses["params"]
    assert 0 < poses["visible_share"] <= 1 and sorted(poses["order"]) == [1, 2, 3]
    rows = (out / "cao.csv").read_text().splitlines()
    assert rows[0] == "evaluation,J,visible_share,best_J,step_m" and len(rows) == 301
    from companion.trajectory import read_plan_file
    for k in (1, 2, 3):
        items = read_plan_file(out / f"vehicle{k}.plan")
        assert items and items[-1].z == pytest.approx(-poses["vehicles"][k - 1]["down_m"], abs=1e-3)
    for f in ("fig20_coverage.png", "cao.rrd"):
        assert (out / f).stat().st_size > 1000
    # bad input: one line each, no traceback
    for extra, msg in ((["--start", "1,2"], "--start"), (["--start", "a;b;c"], "--start"),
                       (["--vehicles", "2000"], "cannot be held"), (["--fov", "190"], "fov_deg")):
        r = subprocess.run(SFLY + ["cao", "--dem", str(dem), "--out", str(tmp_path / "bad"), "--evaluations", "5",
                                   *extra], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert r.returncode == 1 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = subprocess.run(SFLY + ["cao", "--map", str(tmp_path), "--out", str(tmp_path / "bad")], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "is missing" in r.stderr and "Traceback" not in r.stderr


def test_the_team_flies_to_its_poses(tmp_path):
    """`sfly cao --dem DEM --fly`: three vehicles from their pads to the CAO poses in the
    simulator (JSBSim, the FCU, motion capture; missions uploaded over MAVLink by the ground
    station's mission client), one at a time: every vehicle within 0.3 m of its pose, the
    separation never below the safety distance once they move, clear of the world."""
    dem = tmp_path / "dem"
    r = subprocess.run(SFLY + ["dem", "--seed", "1", "--out", str(dem)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "cao"
    r = subprocess.run(SFLY + ["cao", "--dem", str(dem), "--out", str(out), "--evaluations", "600", "--fly"], cwd=ROOT,
                       capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, r.stderr[-2000:]
    print("\n" + r.stdout.strip())
    f = json.loads((out / "flight" / "flight.json").read_text())
    assert f["all_arrived"] and max(f["final_error_m"]) < 0.3, f
    assert f["min_separation_m"] >= 3.0 - 1e-6, f
    assert f["min_clearance_m"] > 1.0, f                 # 2 m planned; the tracking error inside it
    assert (out / "flight" / "vehicle3" / "groundtruth.tum").is_file()
