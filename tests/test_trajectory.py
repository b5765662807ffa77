"""References for the companion's position control: minimum snap, the figure-eight, mission and
waypoint files, offboard setpoint streams. Pure math, no simulator."""
import json
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import development as mavlink

from common.config import Origin
from common.geodesy import LocalNed
from companion.trajectory import (
    FigureEight,
    SetpointStream,
    Timed,
    TrajectoryError,
    Waypoints,
    corner_stops,
    load_reference,
    min_snap,
    read_plan_file,
    read_waypoint_csv,
    waypoints_from_mission,
)


def _num_deriv(x, h):
    return np.gradient(x, h, axis=0)


def _random_waypoints(seed, n):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.uniform(-3, 3, size=(n, 3)), axis=0) + [0, 0, -3]


@pytest.mark.parametrize("seed", range(6))
def test_min_snap_passes_its_waypoints_at_rest_at_both_ends(seed):
    w = _random_waypoints(seed, 3 + seed % 4)
    tr = min_snap(w, speed_mps=2.0, corner_deg=180.0)        # pass every waypoint without stopping
    knots = tr.sample(tr.knots_s)
    assert np.allclose(knots.p_ned_m, w, atol=1e-6)
    for end in (0, -1):
        assert np.allclose(knots.v_ned_mps[end], 0, atol=1e-9)
        assert np.allclose(knots.a_ned_mps2[end], 0, atol=1e-9)
        assert np.allclose(knots.j_ned_mps3[end], 0, atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_min_snap_is_smooth_across_its_knots_and_its_derivatives_agree(seed):
    """C3 in the samples (position to jerk continuous at every interior knot) and v, a, j the
    numerical derivatives of p, v, a."""
    w = _random_waypoints(100 + seed, 5)
    tr = min_snap(w, speed_mps=2.0, corner_deg=180.0)
    eps = 1e-7
    for tk in tr.knots_s[1:-1]:
        lo, hi = tr.sample([tk - eps]), tr.sample([tk + eps])
        for a, b, scale in ((lo.p_ned_m, hi.p_ned_m, 1), (lo.v_ned_mps, hi.v_ned_mps, 1),
                            (lo.a_ned_mps2, hi.a_ned_mps2, 1), (lo.j_ned_mps3, hi.j_ned_mps3, 10)):
            assert np.allclose(a, b, atol=1e-4 * scale)
    t = np.linspace(0, tr.duration_s, 40001)
    h = t[1] - t[0]
    s = tr.sample(t)
    inner = slice(3, -3)
    assert np.abs(_num_deriv(s.p_ned_m, h) - s.v_ned_mps)[inner].max() < 1e-4
    assert np.abs(_num_deriv(s.v_ned_mps, h) - s.a_ned_mps2)[inner].max() < 1e-3
    assert np.abs(_num_deriv(s.a_ned_mps2, h) - s.j_ned_mps3)[inner].max() < 1e-2


def test_min_snap_is_the_minimum():
    """The C6 degree-7 spline is the minimiser of the snap integral: any admissible perturbation
    (a bump that vanishes with its first three derivatives at every knot) costs more snap."""
    w = _random_waypoints(7, 4)
    tr = min_snap(w, speed_mps=1.5, corner_deg=180.0)
    t = np.linspace(0, tr.duration_s, 20001)
    dt = t[1] - t[0]

    def snap_cost(extra):
        s = tr.sample(t)
        a = s.a_ned_mps2[:, 0] + extra
        snap = np.gradient(np.gradient(a, dt), dt)
        return float(np.sum(snap[5:-5] ** 2) * dt)

    base = snap_cost(0.0)
    seg = (t > tr.knots_s[1]) & (t < tr.knots_s[2])
    x = np.where(seg, (t - tr.knots_s[1]) / (tr.knots_s[2] - tr.knots_s[1]), 0.0)
    bump = (x * (1 - x)) ** 4 * seg                               # zero with 3 derivatives at the knots
    for k in (0.5, -0.5, 0.1):
        assert snap_cost(k * np.gradient(np.gradient(bump, dt), dt)) > base


def test_min_snap_keeps_its_speed_and_acceleration_limits_and_stops_at_corners():
    w = np.array([[0, 0, -2], [6, 0, -2], [6, 6, -3], [0, 0, -2.0]])
    tr = min_snap(w, speed_mps=1.5, accel_max_mps2=1.0)
    s = tr.sample(np.linspace(0, tr.duration_s, 4000))
    assert np.linalg.norm(s.v_ned_mps, axis=1).max() <= 1.5 * 1.01
    assert np.linalg.norm(s.a_ned_mps2, axis=1).max() <= 1.0 * 1.01
    assert corner_stops(w, 30.0).all()                            # two 90-degree-plus corners
    assert np.allclose(tr.sample(tr.knots_s).v_ned_mps, 0, atol=1e-9)
    # a stop at a corner keeps the path on the legs: nothing beyond the corner
    assert s.p_ned_m[:, 0].max() <= 6.0 + 1e-6 and s.p_ned_m[:, 1].min() >= -1e-6
    # heading: splined through the waypoints' yaw on the same times, unwrapped
    tr = min_snap(w, yaw_rad=[0, math.pi / 2, math.pi, -math.pi / 2], speed_mps=1.5)
    assert np.allclose(tr.sample(tr.knots_s).yaw_rad, [0, math.pi / 2, math.pi, 3 * math.pi / 2], atol=1e-9)


def test_min_snap_refuses_bad_waypoints():
    with pytest.raises(TrajectoryError):
        min_snap(np.zeros((1, 3)))
    with pytest.raises(TrajectoryError):
        min_snap([[0, 0, 0], [1, math.nan, 0]])
    with pytest.raises(TrajectoryError):
        min_snap([[0, 0, 0], [0, 0, 0]])


def test_figure_eight_flies_at_its_speed_and_is_smooth():
    f = FigureEight()
    t = np.linspace(0, f.duration_s, 60001)
    h = t[1] - t[0]
    s = f.sample(t)
    speed = np.linalg.norm(s.v_ned_mps, axis=1)
    cruise = (t > f.ramp_s) & (t < f.ramp_s + f.cruise_s)
    assert np.allclose(speed[cruise], 2.0, atol=1e-6)
    assert speed[0] == 0 and speed[-1] < 1e-9
    assert np.allclose(s.p_ned_m[[0, -1]], [0, 0, -2], atol=1e-6)          # starts and ends in the centre
    assert np.abs(s.p_ned_m[:, 0]).max() == pytest.approx(5.0, abs=1e-3)
    assert np.abs(s.p_ned_m[:, 1]).max() == pytest.approx(1.75, abs=1e-3)
    inner = slice(3, -3)
    assert np.abs(_num_deriv(s.p_ned_m, h) - s.v_ned_mps)[inner].max() < 1e-4
    assert np.abs(_num_deriv(s.v_ned_mps, h) - s.a_ned_mps2)[inner].max() < 1e-3
    assert np.abs(_num_deriv(s.a_ned_mps2, h) - s.j_ned_mps3)[inner].max() < 1e-2
    # acceleration continuous everywhere (the ramps too): no jumps between samples
    assert np.abs(np.diff(s.a_ned_mps2, axis=0)).max() < 1e-2
    assert np.linalg.norm(s.a_ned_mps2, axis=1).max() < 3.5               # 2^2 / 1.24 m smallest radius


def test_timed_reference_holds_before_and_after():
    tr = Timed(min_snap([[0, 0, -2], [2, 0, -2]], speed_mps=1.0), 10.0)
    s = tr.sample([0.0, 10.0, tr.end_s, tr.end_s + 5])
    assert np.allclose(s.p_ned_m[:, 0], [0, 0, 2, 2], atol=1e-9)
    assert np.allclose(s.v_ned_mps, 0)


PLAN = {
    "fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
    "mission": {"version": 2, "plannedHomePosition": [47.397742, 8.545594, 488.0], "items": [
        {"type": "SimpleItem", "command": 22, "frame": 3, "params": [0, 0, 0, None, 0, 0, 3.0], "autoContinue": True},
        {"type": "SimpleItem", "command": 178, "frame": 2, "params": [1, 1.2, -1, 0, 0, 0, 0], "autoContinue": True},
        {"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, 90, 47.39780, 8.545594, 2.5],
         "autoContinue": True},
        {"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, None, 47.39780, 8.54568, 4.0],
         "autoContinue": True},
    ]},
}


def test_a_qgroundcontrol_plan_becomes_local_waypoints(tmp_path):
    path = tmp_path / "m.plan"
    path.write_text(json.dumps(PLAN))
    home = Origin()
    items = read_plan_file(path)
    assert [i.command for i in items] == [22, 178, 16, 16]
    w = waypoints_from_mission(items, home, speed_mps=2.0)
    ned = LocalNed(home.lat_deg, home.lon_deg, home.alt_amsl_m)
    assert w.speed_mps == pytest.approx(1.2)                      # DO_CHANGE_SPEED
    assert np.allclose(w.p_ned_m[0], [0, 0, -3.0])                # take-off: a climb where the vehicle is
    assert np.allclose(w.p_ned_m[1], ned.ned_from_geodetic(47.39780, 8.545594, 488.0 + 2.5), atol=1e-3)
    assert np.allclose(w.p_ned_m[2], ned.ned_from_geodetic(47.39780, 8.54568, 488.0 + 4.0), atol=1e-3)
    assert w.yaw_rad[1] == pytest.approx(math.pi / 2) and math.isnan(w.yaw_rad[2])
    tr = w.trajectory([0.0, 0.0, -2.0], 0.0)
    assert np.allclose(tr.sample([tr.duration_s]).p_ned_m[0], w.p_ned_m[-1], atol=1e-6)
    assert np.linalg.norm(tr.sample(np.linspace(0, tr.duration_s, 2000)).v_ned_mps, axis=1).max() <= 1.2 * 1.01


def test_a_wpl_file_and_a_csv_become_waypoints(tmp_path):
    wpl = tmp_path / "m.waypoints"
    wpl.write_text("QGC WPL 110\n"
                   "0\t1\t0\t16\t0\t0\t0\t0\t47.397742\t8.545594\t488.0\t1\n"
                   "1\t0\t3\t16\t0\t0\t0\t45\t47.39779\t8.545594\t3.0\t1\n"
                   "2\t0\t1\t16\t0\t0\t0\t0\t2.0\t1.0\t-2.5\t1\n")
    w = waypoints_from_mission(read_plan_file(wpl), Origin())
    assert len(w.p_ned_m) == 2                                    # the home line is not a waypoint
    assert w.p_ned_m[0][2] == pytest.approx(-3.0, abs=1e-3) and w.p_ned_m[0][0] > 5.0
    assert np.allclose(w.p_ned_m[1], [2.0, 1.0, -2.5])            # MAV_FRAME_LOCAL_NED as is
    csv = tmp_path / "w.csv"
    csv.write_text("north_m,east_m,down_m,yaw_deg\n0,0,-2,0\n3,0,-2\n3,3,-2.5,90  # corner\n")
    w = read_waypoint_csv(csv, speed_mps=1.0)
    assert w.p_ned_m.shape == (3, 3) and math.isnan(w.yaw_rad[1]) and w.yaw_rad[2] == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("content, message", [
    ("{not json", "neither a QGroundControl .plan"),
    (json.dumps({"mission": {"items": [{"type": "ComplexItem", "complexItemType": "survey"}]}}), "survey"),
    (json.dumps({"mission": {"items": [{"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0]}]}}),
     "params"),
    (json.dumps({"mission": {"items": [{"type": "SimpleItem", "command": 178, "frame": 2,
                                        "params": [0, 1, 0, 0, 0, 0, 0]}]}}), "no waypoints"),
])
def test_bad_mission_files_give_one_line(tmp_path, content, message):
    path = tmp_path / "bad.plan"
    path.write_text(content)
    with pytest.raises(TrajectoryError) as e:
        load_reference(str(path))
    assert message in str(e.value) and "\n" not in str(e.value)


def test_load_reference_names_and_files(tmp_path):
    assert isinstance(load_reference("figure8"), FigureEight)
    for spec, message in (("circle", "unknown trajectory 'circle'"), (str(tmp_path / "no.csv"), "not found"),
                          (str(tmp_path / "x.kml"), "not found")):
        with pytest.raises(TrajectoryError, match=message):
            load_reference(spec)
    (tmp_path / "x.kml").write_text("<kml/>")
    with pytest.raises(TrajectoryError, match="unknown kind"):
        load_reference(str(tmp_path / "x.kml"))
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0,-2\n1,one,-2\n")
    with pytest.raises(TrajectoryError, match="bad.csv:2"):
        load_reference(str(bad))
    good = tmp_path / "ok.csv"
    good.write_text("0,0,-2\n2,0,-2\n")
    assert isinstance(load_reference(str(good)), Waypoints)


def _setpoint_msg(mask, frame=mavlink.MAV_FRAME_LOCAL_NED, p=(1.0, 2.0, -3.0), v=(0.5, 0.0, 0.0)):
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    return mav.set_position_target_local_ned_encode(0, 1, 1, frame, mask, *p, *v, 0.0, 0.0, 0.0, 0.3, 0.0)


def test_setpoint_stream_extrapolates_the_newest_setpoint():
    s = SetpointStream(extrapolate_s=1.0)
    with pytest.raises(TrajectoryError):
        s.sample([0.0])
    assert s.on_message(_setpoint_msg(0x1C0 | 0x800), 10.0)       # position, velocity, yaw
    out = s.sample([10.0, 10.5, 11.0, 12.0])
    assert np.allclose(out.p_ned_m[:, 0], [1.0, 1.25, 1.5, 1.5])  # moves on with its velocity, then holds
    assert np.allclose(out.v_ned_mps[:, 0], [0.5, 0.5, 0.0, 0.0])
    assert np.allclose(out.yaw_rad, 0.3)
    assert s.on_message(_setpoint_msg(0x1C0 | 0x38 | 0x400 | 0x800, p=(4.0, 0.0, -2.0)), 11.0)   # position only
    out = s.sample([11.0, 11.5])
    assert np.allclose(out.p_ned_m, [[4, 0, -2]] * 2) and np.allclose(out.v_ned_mps, 0)
    assert out.yaw_rad[0] == pytest.approx(0.3)                   # yaw ignored: kept
    # frames other than LOCAL_NED, or no position: refused and counted
    assert not s.on_message(_setpoint_msg(0x1C0, frame=mavlink.MAV_FRAME_BODY_NED), 12.0)
    assert not s.on_message(_setpoint_msg(0x7 | 0x1C0), 12.0)
    assert s.rejected == 2 and s.received == 2


def test_min_snap_holds_a_climb_limit():
    """A survey's climb with a turn, as the mission's exploration flies it: vertical speed within
    climb_mps, the horizontal cruise unchanged where the legs are level."""
    w = np.array([[0.0, 0.0, -3.0], [0.0, 0.0, -7.5], [6.0, -6.0, -7.5], [12.0, -6.0, -7.5]])
    yaw = np.array([0.0, np.radians(80.0), np.nan, np.nan])
    free = min_snap(w, yaw_rad=yaw, speed_mps=2.0)
    held = min_snap(w, yaw_rad=yaw, speed_mps=2.0, climb_mps=0.7)
    t = np.linspace(0.0, held.duration_s, 2000)
    vz = np.abs(held.sample(t).v_ned_mps[:, 2])
    assert vz.max() <= 0.7 * 1.01 < np.abs(free.sample(np.linspace(0, free.duration_s, 2000)).v_ned_mps[:, 2]).max()
    assert np.allclose(held.sample(np.array([held.duration_s])).p_ned_m[0], w[-1], atol=1e-6)
    with pytest.raises(TrajectoryError, match="climb"):
        min_snap(w, speed_mps=2.0, climb_mps=0.0)
