"""tools.plots: the Fig. 12-style flight PNG (motor commands, setpoint vs truth, attitude)."""
import math

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest

from tools.plots import DPI, FIGSIZE_IN, euler_zyx_deg, plot_flight
from tools.recorder import VehicleRecord

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EXPECTED_HW = (round(FIGSIZE_IN[1] * DPI), round(FIGSIZE_IN[0] * DPI))


def q_from_euler(roll, pitch, yaw):
    """Hamilton w, x, y, z for ZYX Euler angles (radians)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def synthetic_record(duration_s=60.0, fail_at_s=14.0) -> VehicleRecord:
    """A hover at 5 m with motor 1 failing at 14 s and motor 4 (opposite) going around zero."""
    rec = VehicleRecord(sysid=1, n_motors=6)
    rng = np.random.default_rng(0)
    for t in np.arange(0.0, duration_s, 0.01):                       # truth, 100 Hz
        climb = min(t / 5.0, 1.0)
        p = (0.3 * math.sin(0.2 * t), 0.2 * math.cos(0.15 * t), -5.0 * climb)
        yaw = math.radians(170.0 + 30.0 * math.sin(0.1 * t))           # crosses +-180: needs unwrapping
        q = q_from_euler(math.radians(3 * math.sin(1.3 * t)), math.radians(2 * math.cos(0.9 * t)), yaw)
        rec.add_truth(float(t), p, q)
    for t in np.arange(0.0, duration_s, 0.02):                       # motors, 50 Hz
        u = np.full(6, 0.55) + 0.02 * rng.standard_normal(6)
        if t >= fail_at_s:
            u[:] += 0.2
            u[0] = 0.0                                                  # failed
            u[3] = 0.15 * math.sin(0.8 * (t - fail_at_s))                # yaw by reversing
        rec.add_motors(float(t), list(u))
    for t in np.arange(0.0, duration_s, 0.1):                        # setpoints, 10 Hz
        if 20.0 <= t < 25.0:
            sp = (math.nan, math.nan, -5.0)                             # velocity-controlled horizontally
        else:
            sp = (0.0, 0.0, -5.0 * min(t / 5.0, 1.0))
        rec.add_setpoint(float(t), sp)
    return rec


def check_png(path):
    assert path.exists()
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert 5_000 < len(data) < 5_000_000
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    assert img.shape[:2] == EXPECTED_HW
    return img


def test_flight_png(tmp_path):
    rec = synthetic_record()
    out = plot_flight(rec, tmp_path / "plots" / "flight.png",
                      events=[(14.0, "motor 1 off"), (14.03, "detected")],
                      title="hexacopter, motor 1 failure", emphasise={1: "grey", 4: "red"})
    assert out == tmp_path / "plots" / "flight.png"
    img = check_png(out)
    assert img[..., :3].std() > 0.05                 # not a blank canvas
    # the emphasised red line is drawn: pure-ish red pixels exist
    rgb = img[..., :3]
    assert np.any((rgb[..., 0] > 0.9) & (rgb[..., 1] < 0.2) & (rgb[..., 2] < 0.2))
    assert plt.get_fignums() == []


def test_empty_record_still_png(tmp_path):
    rec = VehicleRecord(sysid=2, n_motors=6)
    out = plot_flight(rec, tmp_path / "empty.png", events=[(3.0, "x")], emphasise={1: "grey"})
    check_png(out)
    assert plt.get_fignums() == []


def test_partial_record(tmp_path):
    rec = synthetic_record(duration_s=10.0)
    rec.setpoints.clear()
    rec.motors.clear()
    check_png(plot_flight(rec, tmp_path / "truth_only.png"))


def test_many_calls_leave_no_figures(tmp_path):
    rec = synthetic_record(duration_s=5.0)
    for i in range(5):
        plot_flight(rec, tmp_path / f"f{i}.png")
    assert plt.get_fignums() == []


def test_emphasise_bad_index(tmp_path):
    with pytest.raises(ValueError):
        plot_flight(synthetic_record(duration_s=1.0), tmp_path / "x.png", emphasise={0: "red"})


def test_euler_zyx():
    angles = [(0.0, 0.0, 0.0), (30.0, 0.0, 0.0), (0.0, -20.0, 0.0), (0.0, 0.0, 90.0), (10.0, 15.0, -120.0)]
    for a in angles:                             # one at a time: unwrapping runs along the rows
        got = euler_zyx_deg(np.array([q_from_euler(*map(math.radians, a))]))[0]
        np.testing.assert_allclose(got, a, atol=1e-9)
    # yaw going through 180 deg comes out continuous
    yaws = np.radians(np.linspace(150.0, 210.0, 61))
    att = euler_zyx_deg(np.array([q_from_euler(0.0, 0.0, y) for y in yaws]))
    np.testing.assert_allclose(att[:, 2], np.degrees(yaws), atol=1e-9)
