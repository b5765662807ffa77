"""autopilot/llp_kernels.py: the compiled LLP is the plain-float Python it replaced, to the bit.

The references below are that Python (as it was in autopilot/ before the kernels), run on
random inputs beside the compiled parts: every output compared with ==, not approximately. Its
matrix products went to NumPy's OpenBLAS, whose rounding depends on the kernel OpenBLAS picks
for the CPU; the kernels write them out in the order of the one picked here (Haswell's, on this
AMD EPYC), so the references use the kernels' products (the same bits on every machine) and
test_the_two_products_are_numpys_blas_to_the_bit and
test_the_covariance_products_are_numpys_blas_to_the_bit hold them to NumPy's where OpenBLAS runs
that kernel."""
from __future__ import annotations

import math

import numpy as np
import pytest

from airframes import load
from autopilot import llp_kernels as LK
from autopilot.attitude import AttitudeControlGains, AttitudeController
from autopilot.attitude_estimator import AttitudeEstimator, AttitudeGains
from autopilot.failure_detector import RotorFailureDetector
from autopilot.mixer import Mixer
from autopilot.position_estimator import PositionEstimator
from common.rotations import rotate_f, rotate_inv_f

G = 9.80665
AF = load("firefly")


# ------------------------------------------------------------------ the references
def ref_fit_collective(f, d, lo, hi):
    if all(lo_ <= x <= hi_ for x, lo_, hi_ in zip(f, lo, hi)):
        return f
    t_min = max((lo_ - x) / di for x, di, lo_ in zip(f, d, lo) if di > 1e-12)
    t_max = min((hi_ - x) / di for x, di, hi_ in zip(f, d, hi) if di > 1e-12)
    t = min(max(0.0, t_min), t_max) if t_min <= t_max else 0.5 * (t_min + t_max)
    return [x + t * di for x, di in zip(f, d)]


def ref_allocate(m, f_max, mx, my, mz, thrust_n):
    thr, yaw, lo, hi = m.thr.tolist(), m.yaw.tolist(), m.lo.tolist(), m.hi.tolist()
    base = [d * thrust_n for d in thr]
    out = np.empty(len(thr))
    LK._rows_by_2(np.ascontiguousarray(m.rp), mx, my, out)       # NumPy's m.rp @ (mx, my) on a Haswell core
    f_rp = out.tolist()
    want = [b + r for b, r in zip(base, f_rp)]
    f = ref_fit_collective(want, thr, lo, hi)
    saturated = f is not want and not all(abs(a - b) <= 1e-8 + 1e-5 * abs(b) for a, b in zip(f, want))
    if any(x < lo_ - 1e-9 or x > hi_ + 1e-9 for x, lo_, hi_ in zip(f, lo, hi)):
        saturated = True
        k_lo, k_hi = 0.0, 1.0
        f = ref_fit_collective(base, thr, lo, hi)
        for _ in range(10):
            k = 0.5 * (k_lo + k_hi)
            trial = ref_fit_collective([b + k * r for b, r in zip(base, f_rp)], thr, lo, hi)
            if all(x >= lo_ - 1e-9 and x <= hi_ + 1e-9 for x, lo_, hi_ in zip(trial, lo, hi)):
                k_lo, f = k, trial
            else:
                k_hi = k
        f = [min(max(x, lo_), hi_) for x, lo_, hi_ in zip(f, lo, hi)]
    fy = [d * mz for d in yaw]
    k = 1.0
    for fi, di, lo_, hi_ in zip(f, fy, lo, hi):
        if di > 0 and fi + di > hi_:
            k = min(k, max(0.0, (hi_ - fi) / di))
        elif di < 0 and fi + di < lo_:
            k = min(k, max(0.0, (lo_ - fi) / di))
    if k < 1.0:
        saturated = True
    f = tuple(min(max(x + k * d, lo_), hi_) for x, d, lo_, hi_ in zip(f, fy, lo, hi))
    sign = (lambda x: 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0))
    return f, tuple(sign(x) * math.sqrt(abs(x) / f_max) for x in f), saturated, k


class RefDetector:
    def __init__(self, d: RotorFailureDetector):
        self.d, self.cfg = d, d.cfg
        sig = d.sig.T
        self.cols = [tuple(col) for col in sig.T.tolist()]
        self.n2 = np.sum(sig * sig, axis=0).tolist()
        self.w_exp, self._int, self._p0, self._rm = [0.0] * d.n, None, None, [0.0, 0.0, 0.0]
        self.r_thrust_n, self._held_s, self._candidate, self.failed = 0.0, 0.0, -1, None
        self.loss_n, self.fit, self.peak_ratio = [0.0] * d.n, [0.0] * d.n, 0.0

    def update(self, omega, accel, commands, dt_s):
        d, cfg = self.d, self.cfg
        c = dt_s / d.tau_s
        self.w_exp = w_exp = [w + (float(u) - w) * c for w, u in zip(self.w_exp, commands)]
        fm = d.f_max_n
        f_exp = [fm * w * abs(w) for w in w_exp]
        out = np.empty(4)
        LK._wrench(d.B, np.array(f_exp), out)                       # NumPy's d.B @ f_exp on a Haswell core
        wrench = out.tolist()
        wx, wy, wz = omega
        jx, jy, jz = d.J
        p = (jx * wx, jy * wy, jz * wz)
        gyro = ((jz - jy) * wy * wz, (jx - jz) * wz * wx, (jy - jx) * wx * wy)
        if self._int is None:
            self._int, self._p0, self.r_thrust_n = [0.0, 0.0, 0.0], p, 0.0
        rm = self._rm
        self._int = [i + (w - g + r) * dt_s for i, w, g, r in zip(self._int, wrench, gyro, rm)]
        K = cfg.observer_gain
        self._rm = rm = [K * (pi - p0 - i) for pi, p0, i in zip(p, self._p0, self._int)]
        thrust_meas = -d.mass_kg * float(accel[2])
        a = min(1.0, cfg.observer_gain * dt_s)
        self.r_thrust_n += a * ((thrust_meas - wrench[3]) - self.r_thrust_n)
        if self.failed is not None:
            return None
        r0, r1, r2 = rm[0] / d.arm_m, rm[1] / d.arm_m, self.r_thrust_n
        rr = r0 * r0 + r1 * r1 + r2 * r2
        proj = [s0 * r0 + s1 * r1 + s2 * r2 for s0, s1, s2 in self.cols]
        self.loss_n = loss = [-pj / nj for pj, nj in zip(proj, self.n2)]
        self.fit = fit = [pj * pj / (nj * rr) for pj, nj in zip(proj, self.n2)] if rr > 1e-12 else [0.0] * d.n
        score = [max(lv, 0.0) * (f >= cfg.fit_min) for lv, f in zip(loss, fit)]
        i = score.index(max(score))
        threshold = max(cfg.min_loss_n, cfg.loss_fraction * abs(f_exp[i]))
        ratio = max(loss[i], 0.0) / threshold if fit[i] >= cfg.fit_min else 0.0
        self.peak_ratio = max(self.peak_ratio, ratio)
        if ratio >= 1.0:
            self._held_s = self._held_s + dt_s if i == self._candidate else dt_s
            self._candidate = i
            if self._held_s >= cfg.trigger_s - 1e-9:
                self.failed = i
                return i
        else:
            self._held_s, self._candidate = 0.0, -1
        return None


def ref_att_update(st, g: AttitudeGains, gyro, accel, dt_s, mag_ref_heading):
    """AttitudeEstimator.update (initialised) on a dict state."""
    q = st["q"]
    ex = ey = ez = 0.0
    st["ext_age"] += dt_s
    if st["ext_q"] is not None and st["ext_age"] < 0.1:
        w, x, y, z = q
        qw, qx, qy, qz = st["ext_q"]
        s = 1.0 if w * qw + x * qx + y * qy + z * qz >= 0 else -1.0
        ex = s * 2.0 * (w * qx - x * qw - y * qz + z * qy) * g.kp_external
        ey = s * 2.0 * (w * qy + x * qz - y * qw - z * qx) * g.kp_external
        ez = s * 2.0 * (w * qz - x * qy + y * qx - z * qw) * g.kp_external
    elif st["ext_q"] is not None and st["ext_age"] < g.external_hold_s:
        pass
    else:
        ax, ay, az = accel
        n = math.sqrt(ax * ax + ay * ay + az * az)
        if n > 1e-3:
            k = g.kp_accel * max(0.0, 1.0 - abs(n - G) / (0.25 * G))
            ux, uy, uz = rotate_inv_f(q, (0.0, 0.0, -1.0))
            mx, my, mz = ax / n, ay / n, az / n
            ex += k * (my * uz - mz * uy)
            ey += k * (mz * ux - mx * uz)
            ez += k * (mx * uy - my * ux)
        if st["mag"] is not None:
            m = rotate_f(q, st["mag"])
            heading_err = -(math.atan2(m[1], m[0]) - mag_ref_heading)
            heading_err = (heading_err + math.pi) % (2 * math.pi) - math.pi
            bz = rotate_inv_f(q, (0.0, 0.0, g.kp_mag * heading_err))
            ex += bz[0]
            ey += bz[1]
            ez += bz[2]
    b, lim = st["bias"], g.bias_limit_rps
    b[0] = min(lim, max(-lim, b[0] - g.ki_bias * ex * dt_s))
    b[1] = min(lim, max(-lim, b[1] - g.ki_bias * ey * dt_s))
    b[2] = min(lim, max(-lim, b[2] - g.ki_bias * ez * dt_s))
    wx, wy, wz = gyro[0] - b[0], gyro[1] - b[1], gyro[2] - b[2]
    st["omega"] = (wx, wy, wz)
    cx, cy, cz = wx + ex, wy + ey, wz + ez
    w, x, y, z = q
    h = 0.5 * dt_s
    w2 = w + h * (-x * cx - y * cy - z * cz)
    x2 = x + h * (w * cx + y * cz - z * cy)
    y2 = y + h * (w * cy - x * cz + z * cx)
    z2 = z + h * (w * cz + x * cy - y * cx)
    n = math.sqrt(w2 * w2 + x2 * x2 + y2 * y2 + z2 * z2)
    st["q"] = (w2 / n, x2 / n, y2 / n, z2 / n)


def ref_rate_to_torque(st, g: AttitudeControlGains, J, rate_sp, omega, dt_s):
    out = []
    for i in range(3):
        kp, ki, kd = (g.kp_rate_rp, g.ki_rate_rp, g.kd_rate_rp) if i < 2 else (g.kp_rate_yaw, g.ki_rate_yaw, 0.0)
        err = rate_sp[i] - omega[i]
        st["i"][i] = max(-g.i_limit_rad_s2, min(g.i_limit_rad_s2, st["i"][i] + ki * err * dt_s))
        d = -(omega[i] - st["prev"][i]) / dt_s if dt_s > 0 else 0.0
        out.append((kp * err + st["i"][i] + kd * d) * J[i])
    st["prev"] = tuple(omega)
    return tuple(out)


def ref_attitude_to_rate(g: AttitudeControlGains, q, q_sp):
    w, x, y, z = q
    sw, sx, sy, sz = q_sp
    ew = w * sw + x * sx + y * sy + z * sz
    ex = w * sx - x * sw - y * sz + z * sy
    ey = w * sy + x * sz - y * sw - z * sx
    ez = w * sz - x * sy + y * sx - z * sw
    s = 2.0 if ew >= 0 else -2.0
    rp = g.rate_max_rp_rps
    return (max(-rp, min(rp, s * ex * g.kp_roll_pitch)), max(-rp, min(rp, s * ey * g.kp_roll_pitch)),
            max(-g.rate_max_yaw_rps, min(g.rate_max_yaw_rps, s * ez * g.kp_yaw)))


def _unit_quat(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return tuple((q if q[0] >= 0 else -q).tolist())


# ------------------------------------------------------------------ the tests
@pytest.mark.parametrize("failed", [None, 0, 1, 2, 3, 4, 5])
def test_the_allocation_is_the_python_one_to_the_bit(failed):
    mixer = Mixer(AF)
    mixer.set_failed_rotor(failed)
    rng = np.random.default_rng(10 + (failed or 0))
    saturating = 0
    for _ in range(1500):
        scale = rng.choice([0.05, 0.5, 3.0])          # from inside the envelope to far out of it
        mx, my, mz = (rng.normal(size=3) * scale * np.array([1.0, 1.0, 0.3])).tolist()
        thrust = float(rng.uniform(0.0, 1.3) * AF.thrust_max_total_n)
        got = mixer.allocate(mx, my, mz, thrust)
        want = ref_allocate(mixer.m, mixer.f_max_n, mx, my, mz, thrust)
        assert (got.thrusts, got.commands, got.saturated, got.yaw_scale) == want
        saturating += want[2]
    assert 100 < saturating < 1400               # both branches taken


def test_the_detector_is_the_python_one_to_the_bit_through_a_failure():
    d = RotorFailureDetector(AF)
    ref = RefDetector(d)
    rng = np.random.default_rng(3)
    hover = math.sqrt(AF.hover_thrust_fraction)
    found = []
    for k in range(3000):
        cmd = (hover + 0.02 * rng.normal(size=len(AF.rotors))).tolist()
        omega = tuple((0.05 * rng.normal(size=3)).tolist())
        accel = (0.1 * rng.normal(), 0.1 * rng.normal(), -G * (0.75 if k > 1500 else 1.0) + 0.1 * rng.normal())
        omega = (omega[0] + (2.0 if k > 1500 else 0.0), omega[1], omega[2])      # a roll the commands do not explain
        a, b = d.update(omega, accel, cmd, 0.001), ref.update(omega, accel, cmd, 0.001)
        assert a == b
        assert d.loss_n == ref.loss_n and d.fit == ref.fit and d.r_thrust_n == ref.r_thrust_n
        assert d.r_moment_nm.tolist() == ref._rm and d.w_exp == ref.w_exp and d.peak_ratio == ref.peak_ratio
        if a is not None:
            found.append(a)
    assert d.failed == ref.failed and len(found) == 1 and found[0] == d.failed      # found, once


@pytest.mark.parametrize("source", ["accel+mag", "accel", "external", "hold"])
def test_the_attitude_filter_is_the_python_one_to_the_bit(source):
    gains = AttitudeGains()
    est = AttitudeEstimator(gains)
    rng = np.random.default_rng(5)
    accel0 = (0.3, -0.2, -9.7)
    mag = (0.2, 0.05, 0.4) if source != "accel" else None
    est.set_magnetometer(mag)
    est.initialise(accel0, mag)
    st = {"q": est.q, "bias": [0.0, 0.0, 0.0], "ext_q": None, "ext_age": math.inf, "mag": mag}
    for k in range(2000):
        if source in ("external", "hold") and (source == "external" or k < 500) and k % 10 == 0:
            q_ext = _unit_quat(rng)
            est.set_external(q_ext)
            st["ext_q"], st["ext_age"] = q_ext, 0.0
        gyro = tuple((0.3 * rng.normal(size=3)).tolist())
        accel = tuple((np.array(accel0) + rng.normal(size=3) * rng.choice([0.1, 3.0])).tolist())
        est.update(gyro, accel, 0.001)
        ref_att_update(st, gains, gyro, accel, 0.001, est.s[LK.AE_MAG_REF])
        assert est.q == st["q"] and est.bias_rps == st["bias"] and est.omega_frd_rps == st["omega"]


def test_the_attitude_and_rate_loops_are_the_python_ones_to_the_bit():
    J = (AF.ixx_kgm2, AF.iyy_kgm2, AF.izz_kgm2)
    g = AttitudeControlGains()
    ctl = AttitudeController(J, g)
    st = {"i": [0.0, 0.0, 0.0], "prev": (0.0, 0.0, 0.0)}
    rng = np.random.default_rng(6)
    for _ in range(2000):
        q, q_sp = _unit_quat(rng), _unit_quat(rng)
        assert ctl.attitude_to_rate(q, q_sp) == ref_attitude_to_rate(g, q, q_sp)
        rate_sp = tuple((rng.normal(size=3) * 3).tolist())
        omega = tuple((rng.normal(size=3) * 3).tolist())
        assert ctl.rate_to_torque(rate_sp, omega, 0.001) == ref_rate_to_torque(st, g, J, rate_sp, omega, 0.001)
        assert ctl.rate_sp_rps == rate_sp


def test_the_position_prediction_is_the_python_one_to_the_bit():
    pe = PositionEstimator()
    pe.update_position((1.0, 2.0, -3.0), 0.05)
    p, v, b = [1.0, 2.0, -3.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    rng = np.random.default_rng(7)
    for k in range(1200):
        q = _unit_quat(rng)
        accel = tuple((rng.normal(size=3) + np.array([0, 0, -G])).tolist())
        pe.predict(q, accel, 0.001)
        f = rotate_f(q, accel)
        a = (f[0] - b[0], f[1] - b[1], f[2] + G - b[2])
        for i in range(3):
            p[i] += v[i] * 0.001 + 0.5 * a[i] * 0.001 * 0.001
            v[i] += a[i] * 0.001
        assert pe.p_ned_m == tuple(p) and pe.v_ned_mps == tuple(v) and pe.a_ned_mps2 == a
    # the ring of past states: the oldest kept is 511 predicts back, each as it was predicted
    assert pe._history_len() == 512
    assert pe.past(0.0) == (p, v)


def test_the_fused_tick_is_the_parts_called_one_by_one():
    """Fcu._llp_tick's two compiled calls against the classes' own methods on copies."""
    rng = np.random.default_rng(8)
    ests = [AttitudeEstimator() for _ in range(2)]
    pes = [PositionEstimator() for _ in range(2)]
    ctls = [AttitudeController((AF.ixx_kgm2, AF.iyy_kgm2, AF.izz_kgm2)) for _ in range(2)]
    mixers = [Mixer(AF) for _ in range(2)]
    dets = [RotorFailureDetector(AF) for _ in range(2)]
    for e in ests:
        e.initialise((0.0, 0.0, -G), None)
    cmd = np.full(6, math.sqrt(AF.hover_thrust_fraction))
    cmd_parts = cmd.tolist()
    f_out = np.zeros(6)
    for k in range(500):
        gyro = tuple((0.2 * rng.normal(size=3)).tolist())
        accel = tuple((rng.normal(size=3) + np.array([0, 0, -G])).tolist())
        q_sp = _unit_quat(rng)
        thrust = float(rng.uniform(5, 25))
        e, pe, ctl, mx, fd = ests[0], pes[0], ctls[0], mixers[0], dets[0]
        LK.llp_estimate(e.s, e.gv, pe.s, pe.hist, *gyro, *accel, 0.001)
        failed = LK.llp_control(e.s, accel[2], True, fd.s, fd.c, fd.B, fd.sig, fd.sig_n2, ctl.s, ctl.gv, mx.rp,
                                mx.v, mx.f_max_n, False, 0.0, 0.0, 0.0, *q_sp, thrust, 0.001, cmd, f_out)
        e, pe, ctl, mx, fd = ests[1], pes[1], ctls[1], mixers[1], dets[1]
        e.update(gyro, accel, 0.001)
        pe.predict(e.q, accel, 0.001)
        f2 = fd.update(e.omega_frd_rps, accel, cmd_parts, 0.001)
        rate = ctl.attitude_to_rate(e.q, q_sp)
        alloc = mx.allocate(*ctl.rate_to_torque(rate, e.omega_frd_rps, 0.001), thrust)
        cmd_parts = list(alloc.commands)
        assert (failed if failed >= 0 else None) == f2
        assert ests[0].q == ests[1].q and pes[0].p_ned_m == pes[1].p_ned_m
        assert cmd.tolist() == cmd_parts and f_out.tolist() == list(alloc.thrusts)


def _openblas_core() -> str | None:
    """The kernel family NumPy's OpenBLAS picked for this CPU (its get_corename), None if unknown."""
    import ctypes
    import glob
    import os
    for lib in glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*")):
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename"):
            try:
                f = getattr(ctypes.CDLL(lib), name)
            except (OSError, AttributeError):
                continue
            f.restype = ctypes.c_char_p
            return f().decode()
    return None


def test_the_two_products_are_numpys_blas_to_the_bit():
    """The allocation's n x 2 product and the detector's 4 x n one, written out with OpenBLAS's
    order of fused multiply-adds, against NumPy's `@` on the same arrays (every failure case's
    allocation; magnitudes from millinewtons to a hundred newtons, both signs), where OpenBLAS runs
    the kernel family whose order they are (elsewhere NumPy's own results differ in the last bits
    from this machine's, and the kernels' stay the same)."""
    core = _openblas_core()
    if core != "Haswell":
        pytest.skip(f"NumPy's OpenBLAS runs its {core or 'unknown'} kernels here, not Haswell's")
    mixer = Mixer(AF)
    B = RotorFailureDetector(AF).B
    rng = np.random.default_rng(12)
    out4, out6 = np.empty(4), np.empty(6)
    for _ in range(20000):
        f = rng.normal(size=6) * rng.choice([0.001, 1.0, 5.0, 100.0])
        LK._wrench(B, f, out4)
        assert out4.tolist() == (B @ f).tolist()
    for case in [mixer.nominal, *mixer.failure_cases]:
        rp = np.ascontiguousarray(case.rp)
        for _ in range(3000):
            x0, x1 = (rng.normal(size=2) * rng.choice([0.001, 0.1, 1.0, 30.0])).tolist()
            LK._rows_by_2(rp, x0, x1, out6)
            assert out6.tolist() == (case.rp @ np.array([x0, x1])).tolist()


def _ref_fusion(P, p, v, b, q_a, q_b, dt, h, z, x_then, sigma, gate_sd):
    """PositionEstimator's covariance propagation and fusion as they were, on NumPy: per axis
    F P F^T + Q (its products the kernel's, which are NumPy's where OpenBLAS runs Haswell's
    kernels: test_the_covariance_products_are_numpys_blas_to_the_bit), K = P[:, h] / S,
    P - outer(K, P[h, :])."""
    F = np.array([[1.0, dt, -0.5 * dt * dt], [0.0, 1.0, -dt], [0.0, 0.0, 1.0]])
    Q = np.diag([0.25 * q_a * dt ** 3, q_a * dt, q_b * dt])
    LK.pos_propagate_cov(P, F, Q)
    for i in range(3):
        Pi = P[i]
        S = Pi[h, h] + sigma[i] ** 2
        y = float(z[i]) - x_then[i]
        if not math.isfinite(y) or y * y > gate_sd * gate_sd * S:
            continue
        K = Pi[:, h] / S
        p[i] += K[0] * y
        v[i] += K[1] * y
        b[i] += K[2] * y
        P[i] = Pi - np.outer(K, Pi[h, :])


def test_the_position_fusion_is_the_numpy_one_to_the_bit():
    """The covariance's three axes propagated in one stacked product and the gain and update on
    Python floats: the same values as the NumPy per-axis code, for positions and velocities, gated
    and not, over a random walk of states and time steps."""
    rng = np.random.default_rng(21)
    pe = PositionEstimator()
    pe.update_position((1.0, 2.0, -3.0), 0.05)
    P = pe.P.copy()
    p, v, b = list(pe.p_ned_m), list(pe.v_ned_mps), [0.0, 0.0, 0.0]
    rejected = 0
    for k in range(3000):
        dt = float(rng.choice([0.001, 0.01, 0.02, rng.uniform(0.001, 0.5)]))
        pe._since_update_s = dt
        h = int(rng.integers(2))
        z = (np.array(p if h == 0 else v) + rng.normal(size=3) * rng.choice([0.01, 0.3, 5.0])).tolist()
        sigma = tuple(rng.uniform(0.005, 1.0, size=3).tolist())
        gate = float(rng.choice([math.inf, 3.0, 1.0]))
        x_then = list(p if h == 0 else v)
        _ref_fusion(P, p, v, b, pe._q_a, pe._q_b, dt, h, z, x_then, sigma, gate)
        before = pe.rejected
        if h == 0:
            pe.update_position(z, sigma, gate_sd=gate)
        else:
            pe.update_velocity(z, sigma, gate_sd=gate)
        rejected += pe.rejected - before
        assert pe.P.tolist() == P.tolist()
        assert list(pe.p_ned_m) == p and list(pe.v_ned_mps) == v and pe.s[LK.PE_B:LK.PE_B + 3].tolist() == b
    assert 100 < rejected < 6000          # the gates were met both ways


def test_the_covariance_products_are_numpys_blas_to_the_bit():
    """The position estimator's F P F^T + Q written out (autopilot.llp_kernels.pos_propagate_cov)
    against NumPy's stacked `F @ P @ F.T + Q` and its per-axis products, for the time steps the
    fusions see and others, covariances from 1e-4 to 1e2, where OpenBLAS runs Haswell's kernels."""
    core = _openblas_core()
    if core != "Haswell":
        pytest.skip(f"NumPy's OpenBLAS runs its {core or 'unknown'} kernels here, not Haswell's")
    rng = np.random.default_rng(13)
    for _ in range(20000):
        dt = float(rng.choice([0.001, 0.01, 0.02, rng.uniform(0.001, 0.5)]))
        F = np.array([[1.0, dt, -0.5 * dt * dt], [0.0, 1.0, -dt], [0.0, 0.0, 1.0]])
        Q = np.diag([0.25 * 0.1 * dt ** 3, 0.1 * dt, 1e-4 * dt])
        M = rng.normal(size=(3, 3, 3))
        P = M @ np.transpose(M, (0, 2, 1)) * rng.choice([1e-4, 1.0, 100.0])
        got = P.copy()
        LK.pos_propagate_cov(got, F, Q)
        assert got.tolist() == (F @ P @ F.T + Q).tolist()
        assert got.tolist() == [(F @ P[i] @ F.T + Q).tolist() for i in range(3)]
