"""The LLP's 1 kHz arithmetic compiled (numba): attitude fusion, position prediction, attitude and
rate control, allocation and rotor-failure detection on preallocated float64 arrays.

Each kernel is the plain-float Python it replaced, operation for operation and in the same order
(numba neither reorders nor fuses floating-point operations without fastmath, and its min / max
are written out here with Python's semantics for ties and signed zeros), so the results are the
same to the bit; the matrix products NumPy gave to BLAS (the allocation's, the detector's and the
position covariance's) are written out in the order and with the fused multiply-adds of
OpenBLAS's kernels (see below). The classes (AttitudeEstimator, PositionEstimator,
AttitudeController, Mixer, RotorFailureDetector) keep their state in these arrays and call the
kernels one by one; the FCU calls the fused `llp_estimate` and `llp_control`, two calls a tick
instead of some forty Python calls.

State layouts (offsets below) are private to this module and the classes that own them.
"""
from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from common.rotations import rotate_f

G = 9.80665
HISTORY_TICKS = 512          # the position estimator's predicted states kept for delayed measurements

# AttitudeEstimator.s
AE_Q, AE_BIAS, AE_OMEGA, AE_EXT_Q = 0, 4, 7, 10
AE_HAS_EXT, AE_EXT_AGE, AE_HAS_MAG, AE_MAG, AE_MAG_REF = 14, 15, 16, 17, 20
AE_SIZE = 21
# AttitudeEstimator gains: kp_accel, kp_mag, kp_external, ki_bias, bias_limit_rps, external_hold_s

# PositionEstimator.s
PE_P, PE_V, PE_B, PE_A = 0, 3, 6, 9
PE_SINCE, PE_AGE, PE_DT, PE_TICK, PE_HEAD, PE_COUNT = 12, 13, 14, 15, 16, 17
PE_SIZE = 18

# AttitudeController.s and its gains
AC_I, AC_PREV, AC_RATE_SP = 0, 3, 6
AC_SIZE = 9
# gains: kp_roll_pitch, kp_yaw, rate_max_rp, rate_max_yaw, kp_rate_rp, ki_rate_rp, kd_rate_rp,
#        kp_rate_yaw, ki_rate_yaw, i_limit, Jx, Jy, Jz

# RotorFailureDetector.s (n rotors): scalars, then w_exp, loss, fit
FD_INT, FD_P0, FD_RM, FD_RT, FD_HELD, FD_CAND, FD_FAILED, FD_PEAK, FD_STARTED = 0, 3, 6, 9, 10, 11, 12, 13, 14
FD_W = 15
# detector constants: observer_gain, loss_fraction, min_loss_n, fit_min, trigger_s, Jx, Jy, Jz, mass,
#                     f_max, tau, arm


@intrinsic
def fma(typingctx, a, b, c):
    """a * b + c rounded once (LLVM's llvm.fma: the FMA instruction)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        return builder.call(builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d])), args)
    return sig, codegen


@njit(inline="always")
def pmax(a, b):
    """Python's max(a, b): a unless b is larger."""
    return b if b > a else a


@njit(inline="always")
def pmin(a, b):
    """Python's min(a, b): a unless b is smaller."""
    return b if b < a else a


_rotate_f = njit(inline="always")(rotate_f)       # common.rotations' own, compiled


@njit(inline="always")
def _rotate(w, x, y, z, vx, vy, vz):
    """v_world = q * v_body * q^-1 (common.rotations.rotate_f)."""
    return _rotate_f((w, x, y, z), (vx, vy, vz))


# ------------------------------------------------------------------ attitude fusion
@njit(cache=True)
def att_update(s, g, gx, gy, gz, ax, ay, az, dt_s):
    """AttitudeEstimator.update after its initialisation (a Mahony filter with gyro bias)."""
    w, x, y, z = s[0], s[1], s[2], s[3]
    ex = ey = ez = 0.0
    s[AE_EXT_AGE] += dt_s
    if s[AE_HAS_EXT] != 0.0 and s[AE_EXT_AGE] < 0.1:
        qw, qx, qy, qz = s[AE_EXT_Q], s[AE_EXT_Q + 1], s[AE_EXT_Q + 2], s[AE_EXT_Q + 3]
        ew = w * qw + x * qx + y * qy + z * qz
        sg = 1.0 if ew >= 0 else -1.0
        ex = sg * 2.0 * (w * qx - x * qw - y * qz + z * qy) * g[2]
        ey = sg * 2.0 * (w * qy + x * qz - y * qw - z * qx) * g[2]
        ez = sg * 2.0 * (w * qz - x * qy + y * qx - z * qw) * g[2]
    elif s[AE_HAS_EXT] != 0.0 and s[AE_EXT_AGE] < g[5]:
        pass
    else:
        n = math.sqrt(ax * ax + ay * ay + az * az)
        if n > 1e-3:
            k = g[0] * pmax(0.0, 1.0 - abs(n - G) / (0.25 * G))
            ux, uy, uz = _rotate(w, -x, -y, -z, 0.0, 0.0, -1.0)
            mx, my, mz = ax / n, ay / n, az / n
            ex += k * (my * uz - mz * uy)
            ey += k * (mz * ux - mx * uz)
            ez += k * (mx * uy - my * ux)
        if s[AE_HAS_MAG] != 0.0:
            m0, m1, _ = _rotate(w, x, y, z, s[AE_MAG], s[AE_MAG + 1], s[AE_MAG + 2])
            heading_err = -(math.atan2(m1, m0) - s[AE_MAG_REF])
            heading_err = (heading_err + math.pi) % (2 * math.pi) - math.pi
            b0, b1, b2 = _rotate(w, -x, -y, -z, 0.0, 0.0, g[1] * heading_err)
            ex += b0
            ey += b1
            ez += b2
    lim = g[4]
    ki = g[3]
    s[AE_BIAS] = pmin(lim, pmax(-lim, s[AE_BIAS] - ki * ex * dt_s))
    s[AE_BIAS + 1] = pmin(lim, pmax(-lim, s[AE_BIAS + 1] - ki * ey * dt_s))
    s[AE_BIAS + 2] = pmin(lim, pmax(-lim, s[AE_BIAS + 2] - ki * ez * dt_s))
    wx = gx - s[AE_BIAS]
    wy = gy - s[AE_BIAS + 1]
    wz = gz - s[AE_BIAS + 2]
    s[AE_OMEGA], s[AE_OMEGA + 1], s[AE_OMEGA + 2] = wx, wy, wz
    cx, cy, cz = wx + ex, wy + ey, wz + ez
    h = 0.5 * dt_s
    w2 = w + h * (-x * cx - y * cy - z * cz)
    x2 = x + h * (w * cx + y * cz - z * cy)
    y2 = y + h * (w * cy - x * cz + z * cx)
    z2 = z + h * (w * cz + x * cy - y * cx)
    n = math.sqrt(w2 * w2 + x2 * x2 + y2 * y2 + z2 * z2)
    s[0], s[1], s[2], s[3] = w2 / n, x2 / n, y2 / n, z2 / n


# ------------------------------------------------------------------ position prediction
@njit(cache=True)
def pos_predict(s, hist, qw, qx, qy, qz, ax, ay, az, dt_s):
    """PositionEstimator.predict: the mean on the rotated specific force, the history kept."""
    f0, f1, f2 = _rotate(qw, qx, qy, qz, ax, ay, az)
    a0 = f0 - s[PE_B]
    a1 = f1 - s[PE_B + 1]
    a2 = f2 + G - s[PE_B + 2]
    s[PE_A], s[PE_A + 1], s[PE_A + 2] = a0, a1, a2
    for i in range(3):
        a = s[PE_A + i]
        s[PE_P + i] += s[PE_V + i] * dt_s + 0.5 * a * dt_s * dt_s
        s[PE_V + i] += a * dt_s
    s[PE_SINCE] += dt_s
    s[PE_AGE] += dt_s
    s[PE_DT] = dt_s
    s[PE_TICK] += 1.0
    head = int(s[PE_HEAD])
    for i in range(6):
        hist[head, i] = s[PE_P + i]
    s[PE_HEAD] = (head + 1) % hist.shape[0]
    if s[PE_COUNT] < hist.shape[0]:
        s[PE_COUNT] += 1.0


# ------------------------------------------------------------------ attitude and rate control
@njit(cache=True)
def attitude_to_rate(g, w, x, y, z, sw, sx, sy, sz):
    """AttitudeController.attitude_to_rate: the body-rate setpoint from the error q^-1 * q_sp."""
    ew = w * sw + x * sx + y * sy + z * sz
    ex = w * sx - x * sw - y * sz + z * sy
    ey = w * sy + x * sz - y * sw - z * sx
    ez = w * sz - x * sy + y * sx - z * sw
    sg = 2.0 if ew >= 0 else -2.0
    rp = g[2]
    ry = g[3]
    return (pmax(-rp, pmin(rp, sg * ex * g[0])),
            pmax(-rp, pmin(rp, sg * ey * g[0])),
            pmax(-ry, pmin(ry, sg * ez * g[1])))


@njit(cache=True)
def rate_to_torque(s, g, r0, r1, r2, w0, w1, w2, dt_s, integrate):
    """AttitudeController.rate_to_torque: PID on the body rates, times the inertia."""
    s[AC_RATE_SP], s[AC_RATE_SP + 1], s[AC_RATE_SP + 2] = r0, r1, r2
    out0 = out1 = out2 = 0.0
    il = g[9]
    for i in range(3):
        if i < 2:
            kp, ki, kd = g[4], g[5], g[6]
        else:
            kp, ki, kd = g[7], g[8], 0.0
        rsp = r0 if i == 0 else (r1 if i == 1 else r2)
        om = w0 if i == 0 else (w1 if i == 1 else w2)
        err = rsp - om
        if integrate:
            s[AC_I + i] = pmax(-il, pmin(il, s[AC_I + i] + ki * err * dt_s))
        d = -(om - s[AC_PREV + i]) / dt_s if dt_s > 0 else 0.0
        alpha = kp * err + s[AC_I + i] + kd * d
        t = alpha * g[10 + i]
        if i == 0:
            out0 = t
        elif i == 1:
            out1 = t
        else:
            out2 = t
    s[AC_PREV], s[AC_PREV + 1], s[AC_PREV + 2] = w0, w1, w2
    return out0, out1, out2


# ------------------------------------------------------------------ the two matrix products
# NumPy hands these to OpenBLAS's gemv, whose kernels round with fused multiply-adds in an order of
# their own; written out here in that order (found against NumPy and checked on 100,000 and
# 140,000 random products: tests/test_llp_kernels.py), so the results are NumPy's to the bit and
# no BLAS (SciPy's, which numba's np.dot links at every process's start) is needed.
@njit(inline="always")
def _rows_by_2(A, x0, x1, out):
    """out = A @ (x0, x1) for A n x 2 (the mixer's roll/pitch allocation; dgemv_t: a dot a row)."""
    for i in range(A.shape[0]):
        out[i] = 0.0 + fma(A[i, 0], x0, A[i, 1] * x1)


@njit(inline="always")
def _wrench(B, f, out):
    """out = B @ f for B 4 x n (the effectiveness matrix, column-major; dgemv_n: columns in blocks
    of four on two accumulators, then pairs, then one)."""
    n = f.shape[0]
    for i in range(B.shape[0]):
        y = 0.0
        j = 0
        while j + 4 <= n:
            y = y + (fma(B[i, j + 2], f[j + 2], B[i, j] * f[j]) + fma(B[i, j + 3], f[j + 3], B[i, j + 1] * f[j + 1]))
            j += 4
        while j + 2 <= n:
            y = y + (B[i, j] * f[j] + B[i, j + 1] * f[j + 1])
            j += 2
        if j < n:
            y = y + B[i, j] * f[j]
        out[i] = y


@njit(cache=True)
def pos_propagate_cov(P, F, Q):
    """P[a] = F @ P[a] @ F.T + Q for the position estimator's three axes (3 x 3 each): NumPy's
    gemm for 3 x 3 products (OpenBLAS's kernel, found against NumPy and checked on 20,000 random
    products: tests/test_llp_kernels.py) accumulates k = 0, 1, 2 with fused multiply-adds from
    the first product, for F @ P and for (F @ P) @ F.T alike; Q is added after, as the array sum."""
    T = np.empty((3, 3))
    for a in range(3):
        Pa = P[a]
        for i in range(3):
            f0, f1, f2 = F[i, 0], F[i, 1], F[i, 2]
            for j in range(3):
                T[i, j] = fma(f2, Pa[2, j], fma(f1, Pa[1, j], f0 * Pa[0, j]))
        for i in range(3):
            t0, t1, t2 = T[i, 0], T[i, 1], T[i, 2]
            for j in range(3):
                Pa[i, j] = fma(t2, F[j, 2], fma(t1, F[j, 1], t0 * F[j, 0])) + Q[i, j]


# ------------------------------------------------------------------ allocation
@njit(inline="always")
def _within(f, lo, hi):
    for i in range(f.shape[0]):
        if not (lo[i] <= f[i] <= hi[i]):
            return False
    return True


@njit(cache=True)
def fit_collective(f, d, lo, hi):
    """mixer._fit_collective: f moved along d into [lo, hi] by the smallest shift; (f itself, False)
    when it is inside already, else (a new array, True)."""
    if _within(f, lo, hi):
        return f, False
    n = f.shape[0]
    t_min = 0.0
    t_max = 0.0
    first = True
    for i in range(n):                     # over the rotors the collective moves: max and min as Python's
        if d[i] > 1e-12:
            lo_i, hi_i = (lo[i] - f[i]) / d[i], (hi[i] - f[i]) / d[i]
            t_min, t_max = (lo_i, hi_i) if first else (pmax(t_min, lo_i), pmin(t_max, hi_i))
            first = False
    if t_min <= t_max:
        t = pmin(pmax(0.0, t_min), t_max)
    else:
        t = 0.5 * (t_min + t_max)
    out = np.empty(n)
    for i in range(n):
        out[i] = f[i] + t * d[i]
    return out, True


@njit(inline="always")
def _sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True)
def allocate(rp, v, f_max, mx, my, mz, thrust_n, f_out, cmd_out):
    """Mixer.allocate: thrusts into f_out, normalised commands into cmd_out; returns (saturated,
    yaw scale). `v` holds the rows thr, yaw, lo, hi."""
    thr, yaw, lo, hi = v[0], v[1], v[2], v[3]
    n = thr.shape[0]
    base = np.empty(n)
    for i in range(n):
        base[i] = thr[i] * thrust_n
    f_rp = np.empty(n)
    _rows_by_2(rp, mx, my, f_rp)
    want = np.empty(n)
    for i in range(n):
        want[i] = base[i] + f_rp[i]
    f, moved = fit_collective(want, thr, lo, hi)
    saturated = False
    if moved:
        for i in range(n):
            if not (abs(f[i] - want[i]) <= 1e-8 + 1e-5 * abs(want[i])):
                saturated = True
                break
    out = False
    for i in range(n):
        if f[i] < lo[i] - 1e-9 or f[i] > hi[i] + 1e-9:
            out = True
            break
    if out:
        saturated = True
        k_lo, k_hi = 0.0, 1.0
        f, _ = fit_collective(base, thr, lo, hi)
        trial_in = np.empty(n)
        for _ in range(10):
            k = 0.5 * (k_lo + k_hi)
            for i in range(n):
                trial_in[i] = base[i] + k * f_rp[i]
            trial, _ = fit_collective(trial_in, thr, lo, hi)
            ok = True
            for i in range(n):
                if not (trial[i] >= lo[i] - 1e-9 and trial[i] <= hi[i] + 1e-9):
                    ok = False
                    break
            if ok:
                k_lo = k
                f = trial.copy()
            else:
                k_hi = k
        g = np.empty(n)
        for i in range(n):
            g[i] = pmin(pmax(f[i], lo[i]), hi[i])
        f = g
    k = 1.0
    for i in range(n):
        di = yaw[i] * mz
        fi = f[i]
        if di > 0 and fi + di > hi[i]:
            k = pmin(k, pmax(0.0, (hi[i] - fi) / di))
        elif di < 0 and fi + di < lo[i]:
            k = pmin(k, pmax(0.0, (lo[i] - fi) / di))
    if k < 1.0:
        saturated = True
    for i in range(n):
        x = pmin(pmax(f[i] + k * (yaw[i] * mz), lo[i]), hi[i])
        f_out[i] = x
        cmd_out[i] = _sign(x) * math.sqrt(abs(x) / f_max)
    return saturated, k


# ------------------------------------------------------------------ rotor-failure detection
@njit(cache=True)
def detect(s, c, B, sig, sig_n2, wx, wy, wz, az, commands, dt_s):
    """RotorFailureDetector.update: returns the 0-based rotor newly found failed, else -1."""
    n = commands.shape[0]
    w_exp = s[FD_W:FD_W + n]
    loss = s[FD_W + n:FD_W + 2 * n]
    fit = s[FD_W + 2 * n:FD_W + 3 * n]
    cc = dt_s / c[10]
    fm = c[9]
    f_exp = np.empty(n)
    for i in range(n):
        w = w_exp[i] + (commands[i] - w_exp[i]) * cc
        w_exp[i] = w
        f_exp[i] = fm * w * abs(w)
    wrench = np.empty(4)
    _wrench(B, f_exp, wrench)
    jx, jy, jz = c[5], c[6], c[7]
    p0, p1, p2 = jx * wx, jy * wy, jz * wz
    g0 = (jz - jy) * wy * wz
    g1 = (jx - jz) * wz * wx
    g2 = (jy - jx) * wx * wy
    if s[FD_STARTED] == 0.0:
        s[FD_STARTED] = 1.0
        s[FD_INT], s[FD_INT + 1], s[FD_INT + 2] = 0.0, 0.0, 0.0
        s[FD_P0], s[FD_P0 + 1], s[FD_P0 + 2] = p0, p1, p2
        s[FD_RT] = 0.0
    s[FD_INT] = s[FD_INT] + (wrench[0] - g0 + s[FD_RM]) * dt_s
    s[FD_INT + 1] = s[FD_INT + 1] + (wrench[1] - g1 + s[FD_RM + 1]) * dt_s
    s[FD_INT + 2] = s[FD_INT + 2] + (wrench[2] - g2 + s[FD_RM + 2]) * dt_s
    K = c[0]
    s[FD_RM] = K * (p0 - s[FD_P0] - s[FD_INT])
    s[FD_RM + 1] = K * (p1 - s[FD_P0 + 1] - s[FD_INT + 1])
    s[FD_RM + 2] = K * (p2 - s[FD_P0 + 2] - s[FD_INT + 2])
    thrust_meas = -c[8] * az
    a = pmin(1.0, c[0] * dt_s)
    s[FD_RT] += a * ((thrust_meas - wrench[3]) - s[FD_RT])
    if s[FD_FAILED] >= 0.0:
        return -1
    arm = c[11]
    r0, r1, r2 = s[FD_RM] / arm, s[FD_RM + 1] / arm, s[FD_RT]
    rr = r0 * r0 + r1 * r1 + r2 * r2
    fit_min = c[3]
    best = 0.0
    for j in range(n):
        pj = sig[j, 0] * r0 + sig[j, 1] * r1 + sig[j, 2] * r2
        nj = sig_n2[j]
        loss[j] = -pj / nj
        fit[j] = pj * pj / (nj * rr) if rr > 1e-12 else 0.0
        score = pmax(loss[j], 0.0) * (1.0 if fit[j] >= fit_min else 0.0)
        best = score if j == 0 else pmax(best, score)
    i = 0
    for j in range(n):
        if pmax(loss[j], 0.0) * (1.0 if fit[j] >= fit_min else 0.0) == best:
            i = j
            break
    threshold = pmax(c[2], c[1] * abs(f_exp[i]))
    ratio = pmax(loss[i], 0.0) / threshold if fit[i] >= fit_min else 0.0
    s[FD_PEAK] = pmax(s[FD_PEAK], ratio)
    if ratio >= 1.0:
        s[FD_HELD] = s[FD_HELD] + dt_s if i == int(s[FD_CAND]) else dt_s
        s[FD_CAND] = i
        if s[FD_HELD] >= c[4] - 1e-9:
            s[FD_FAILED] = i
            return i
    else:
        s[FD_HELD] = 0.0
        s[FD_CAND] = -1.0
    return -1


# ------------------------------------------------------------------ the fused tick
@njit(cache=True)
def llp_estimate(ae, ae_g, pe, hist, gx, gy, gz, ax, ay, az, dt_s):
    """Fcu._llp_tick's estimation: the attitude, then the position on it."""
    att_update(ae, ae_g, gx, gy, gz, ax, ay, az, dt_s)
    pos_predict(pe, hist, ae[0], ae[1], ae[2], ae[3], ax, ay, az, dt_s)


@njit(cache=True)
def llp_control(ae, az, detect_on, fd, fd_c, B, sig, sig_n2, ac, ac_g, rp, mix, f_max,
                override, o0, o1, o2, sw, sx, sy, sz, thrust_n, dt_s, cmd, f_out):
    """Fcu._llp_tick in flight: the detector on the last commands (when `detect_on`), then the
    attitude and rate loops and the allocation into `cmd`. Returns the rotor the detector has
    just found failed (the commands then not computed: the FCU switches the allocation first and
    calls again without the detector), else -1."""
    wx, wy, wz = ae[AE_OMEGA], ae[AE_OMEGA + 1], ae[AE_OMEGA + 2]
    if detect_on:
        failed = detect(fd, fd_c, B, sig, sig_n2, wx, wy, wz, az, cmd, dt_s)
        if failed >= 0:
            return failed
    if override:
        r0, r1, r2 = o0, o1, o2
    else:
        r0, r1, r2 = attitude_to_rate(ac_g, ae[0], ae[1], ae[2], ae[3], sw, sx, sy, sz)
    mx, my, mz = rate_to_torque(ac, ac_g, r0, r1, r2, wx, wy, wz, dt_s, True)
    allocate(rp, mix, f_max, mx, my, mz, thrust_n, f_out, cmd)
    return -1


def warm_up(att_est, pos_est, att_ctl, mixer, detector) -> None:
    """Compile the fused kernels, or load them from numba's disk cache, by one call of each on
    copies of the parts' state (the parts are not touched; the arrays they read only are passed
    as they are, so that the types are the ones the FCU's ticks use). Compiling takes several
    seconds the first time on a machine; the FCU does it when it is built, before it speaks to
    its simulator, so that the wait is never inside a tick (a free-running bridge would count
    those exchanges late)."""
    ae, pe, hist = att_est.s.copy(), pos_est.s.copy(), pos_est.hist.copy()
    pos_propagate_cov(pos_est.P.copy(), np.eye(3), np.zeros((3, 3)))
    ae[AE_Q] = 1.0
    llp_estimate(ae, att_est.gv, pe, hist, 0.0, 0.0, 0.0, 0.0, 0.0, -G, 0.001)
    n = mixer.n
    llp_control(ae, -G, True, detector.s.copy(), detector.c, detector.B, detector.sig, detector.sig_n2,
                att_ctl.s.copy(), att_ctl.gv, mixer.rp, mixer.v, mixer.f_max_n, False, 0.0, 0.0, 0.0,
                1.0, 0.0, 0.0, 0.0, 0.5 * mixer.f_max_n * n, 0.001, np.zeros(n), np.zeros(n))
