"""Property tests for the pure math: rotations, allocation, schedules, battery."""
import math

import numpy as np
import pytest

from airframes import load
from autopilot.battery import BatteryModel
from autopilot.mixer import Mixer, effectiveness_matrix
from common.clock import Every
from common.rotations import (dcm_to_quat, euler_to_quat, quat_conjugate, quat_multiply, quat_to_dcm,
                              quat_to_euler, rotate_f, rotate_inv_f)

RNG = np.random.default_rng(7)


def random_quats(n=50):
    q = RNG.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q


@pytest.mark.parametrize("q", random_quats())
def test_quaternion_dcm_round_trip(q):
    R = quat_to_dcm(q)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.allclose(dcm_to_quat(R), q, atol=1e-9)
    v = RNG.standard_normal(3)
    assert np.allclose(rotate_f(q, v), R @ v, atol=1e-12)
    assert np.allclose(rotate_inv_f(q, rotate_f(q, v)), v, atol=1e-12)
    assert np.allclose(quat_multiply(q, quat_conjugate(q)), [1, 0, 0, 0], atol=1e-12)


@pytest.mark.parametrize("rpy", RNG.uniform([-3, -1.5, -3], [3, 1.5, 3], (30, 3)))
def test_euler_round_trip(rpy):
    assert np.allclose(quat_to_euler(euler_to_quat(*rpy)), rpy, atol=1e-9)


def test_euler_frames_follow_ned_frd():
    # yaw 90 deg: body forward points east
    q = euler_to_quat(0.0, 0.0, math.pi / 2)
    assert np.allclose(rotate_f(q, (1, 0, 0)), (0, 1, 0), atol=1e-12)
    # pitch up 90 deg: body forward points up (-z in NED)
    q = euler_to_quat(0.0, math.pi / 2, 0.0)
    assert np.allclose(rotate_f(q, (1, 0, 0)), (0, 0, -1), atol=1e-12)


def test_effectiveness_matrix_geometry():
    af = load("firefly")
    B = effectiveness_matrix(af)
    assert B.shape == (4, 6)
    assert np.allclose(B[3], 1.0)                      # every rotor adds to thrust
    assert np.allclose(B[:3].sum(axis=1), 0.0)         # symmetric hexagon: equal thrusts, no moment
    assert B[0, 0] < 0 and B[0, 3] > 0                 # rotor 1 is on the right: thrust rolls left (negative)
    assert np.linalg.matrix_rank(B) == 4


@pytest.mark.parametrize("wrench", [(0.1, 0.0, 0.0, 10.7), (0.0, -0.2, 0.0, 12.0), (0.05, 0.05, 0.02, 9.0),
                                    (0.0, 0.0, -0.03, 10.7)])
def test_allocation_reproduces_feasible_wrench(wrench):
    mixer = Mixer(load("firefly"))
    a = mixer.allocate(*wrench)
    assert not a.saturated
    assert np.allclose(mixer.B @ a.thrust_n, wrench, atol=1e-9)
    assert np.allclose(np.sign(a.command) * a.command ** 2 * mixer.f_max_n, a.thrust_n)


def test_allocation_gives_up_yaw_before_roll_pitch_and_thrust():
    mixer = Mixer(load("firefly"))
    a = mixer.allocate(0.3, 0.0, 2.0, 18.0)             # far more yaw than can be had
    assert a.saturated and a.yaw_scale < 1.0
    w = mixer.B @ a.thrust_n
    assert w[0] == pytest.approx(0.3, abs=1e-6)
    assert w[3] == pytest.approx(18.0, abs=1e-6)
    assert np.all(a.thrust_n <= mixer.f_max_n + 1e-9) and np.all(a.thrust_n >= mixer.f_min_n - 1e-9)


def test_allocation_keeps_attitude_when_thrust_saturates():
    mixer = Mixer(load("firefly"))
    a = mixer.allocate(0.2, 0.0, 0.0, 24.0)              # full thrust plus a roll demand
    w = mixer.B @ a.thrust_n
    assert w[0] == pytest.approx(0.2, abs=1e-6)          # roll kept, collective lowered
    assert w[3] < 24.0


def test_every_fires_on_the_integer_grid():
    e = Every(30)
    fired = [t for t in range(0, 1_000_000, 1000) if e.due(t)]
    assert len(fired) == 30
    e = Every(0)
    assert not any(e.due(t) for t in range(0, 10_000, 1000))


def test_battery_hover_endurance_matches_paper_figure():
    # paper Fig. 6: ~16 min at 400 g payload with the 4,900 mAh pack, 85 % of the capacity used
    b = BatteryModel(load("firefly").battery)
    thrust = 1.39 * 9.80665
    t = 0.0
    while b.remaining > 0.15:
        b.update(thrust, 1.0)
        t += 1.0
    assert t / 60.0 == pytest.approx(16.0, rel=0.05)
    assert 10.0 < b.voltage_v < 12.6


def test_rotations_agree_with_gtsam():
    """common/rotations.py's exp, log and left Jacobian against GTSAM's Rot3 (what companion/vo/ba.py uses)."""
    import gtsam
    from common.rotations import qexp, qlog, so3_left_jacobian
    rng = np.random.default_rng(3)
    for scale in (1e-9, 1e-4, 0.3, 2.5):
        for _ in range(50):
            r = rng.standard_normal(3) * scale
            R = gtsam.Rot3.Expmap(r).matrix()
            assert np.allclose(quat_to_dcm(qexp(r)), R, atol=1e-12)
            assert np.allclose(qlog(qexp(r)), gtsam.Rot3.Logmap(gtsam.Rot3(R)), atol=1e-9)
            assert np.allclose(so3_left_jacobian(r), gtsam.Rot3.ExpmapDerivative(-r), atol=1e-9)


def test_norm_f_is_numpys_norm_to_the_bit():
    """common.rotations.norm_f (the 1 kHz code's) against np.linalg.norm on 3- and 4-vectors of
    every scale, and dcm_to_quat's unit quaternion against the NumPy expression it replaced, where
    OpenBLAS runs Haswell's kernels (elsewhere NumPy's dot may round otherwise)."""
    from test_llp_kernels import _openblas_core
    from common.rotations import norm_f
    core = _openblas_core()
    if core != "Haswell":
        pytest.skip(f"NumPy's OpenBLAS runs its {core or 'unknown'} kernels here, not Haswell's")
    rng = np.random.default_rng(17)
    for n in (3, 4):
        for _ in range(30000):
            v = rng.normal(size=n) * rng.choice([1e-6, 1e-3, 1.0, 1e3, 1e6])
            assert norm_f(v.tolist()) == np.linalg.norm(v) == norm_f(v)
    for _ in range(5000):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_to_dcm(q)
        tr = R[0, 0] + R[1, 1] + R[2, 2]
        got = dcm_to_quat(R)
        s = 2.0 * math.sqrt(tr + 1.0) if tr > 0 else None
        if s is not None:                                  # the branch the HLP's attitudes take
            raw = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
            assert got.tolist() == (raw / np.linalg.norm(raw) * (1.0 if raw[0] >= 0 else -1.0)).tolist()
