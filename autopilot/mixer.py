"""Control allocation: rotor effectiveness matrix plus an allocator with desaturation.

As PX4's control_allocator: the effectiveness matrix B maps rotor thrusts f (N,
upwards along body -z) to the wrench [Mx, My, Mz, T] (N m about body FRD axes,
total thrust N). The allocation is linear, f = P_rp [Mx, My] + p_yaw Mz + p_T T,
with per-rotor bounds; when a rotor saturates, yaw is given up first, then the
collective is shifted, then roll/pitch scaled.

A failed rotor is a changed allocation, not a special case in the controller
(paper Fig. 2): the failed rotor is removed, the rotor opposite it runs reversible
around zero and alone controls yaw, and the other four take thrust, roll and
pitch. The matrices for each of the six cases are pre-computed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from airframes.spec import Airframe
from autopilot import llp_kernels as LK


def effectiveness_matrix(airframe: Airframe) -> np.ndarray:
    """B (4 x n): columns are the wrench of 1 N of thrust on each rotor."""
    cols = []
    for r in airframe.rotors:
        x, y, _ = r.p_in_body_m
        # thrust F = (0, 0, -f) at (x, y, 0): r x F = (-y f, x f, 0); reaction torque spin*kappa*f
        cols.append((-y, x, r.spin * airframe.motor.kappa_m, 1.0))
    return np.array(cols).T


def opposite_rotor(airframe: Airframe, index0: int) -> int:
    """The 0-based index of the rotor diametrically opposite rotor index0."""
    p = np.array(airframe.rotors[index0].p_in_body_m[:2])
    dots = [float(np.dot(p, r.p_in_body_m[:2])) for r in airframe.rotors]
    return int(np.argmin(dots))


@dataclass(frozen=True)
class AllocationMatrices:
    """The linear allocation f = rp @ [Mx, My] + yaw * Mz + thr * T and the rotor bounds."""
    rp: np.ndarray        # n x 2
    yaw: np.ndarray       # n
    thr: np.ndarray       # n
    lo: np.ndarray        # n, N
    hi: np.ndarray        # n, N
    failed: int | None    # 0-based failed rotor, None = all healthy

    @property
    def max_thrust_n(self) -> float:
        """The largest collective with zero moments (Table 1's figure, neglecting control margins)."""
        pos = self.thr > 1e-12
        return float(np.min(self.hi[pos] / self.thr[pos]))


def nominal_allocation(airframe: Airframe, idle_fraction: float) -> AllocationMatrices:
    B = effectiveness_matrix(airframe)
    P = np.linalg.pinv(B)
    n = B.shape[1]
    f_max = airframe.motor.thrust_max_n
    return AllocationMatrices(P[:, 0:2], P[:, 2], P[:, 3], np.full(n, idle_fraction * f_max), np.full(n, f_max), None)


def failure_allocation(airframe: Airframe, failed: int, idle_fraction: float) -> AllocationMatrices:
    """Paper Fig. 2 for rotor `failed` (0-based), as the pseudo-inverse of the five remaining
    columns. In the hexagon the rotor j opposite the failed one is then fully determined by the
    yaw moment and the moment about the axis across the j-failed line: with zero moments it
    carries no thrust, so it runs reversible around zero and controls yaw, while the four
    others take the collective (a quarter each), roll and pitch."""
    B = effectiveness_matrix(airframe)
    n = B.shape[1]
    j = opposite_rotor(airframe, failed)
    alive = [k for k in range(n) if k != failed]
    P = np.zeros((n, 4))
    P[alive, :] = np.linalg.pinv(B[:, alive])
    f_max = airframe.motor.thrust_max_n
    lo = np.full(n, idle_fraction * f_max)
    hi = np.full(n, f_max)
    lo[j] = -f_max                          # the yaw rotor reverses
    lo[failed] = hi[failed] = 0.0
    return AllocationMatrices(P[:, 0:2], P[:, 2], P[:, 3], lo, hi, failed)


@dataclass
class Allocation:
    thrusts: tuple[float, ...]     # per rotor, N
    commands: tuple[float, ...]    # per rotor, normalised [-1, 1] (sign = direction)
    saturated: bool
    yaw_scale: float               # 1 = full yaw authority kept

    @property
    def thrust_n(self) -> np.ndarray:
        return np.array(self.thrusts)

    @property
    def command(self) -> np.ndarray:
        return np.array(self.commands)


class Mixer:
    """The allocation at 1 kHz, compiled (autopilot.llp_kernels.allocate: the plain-float Python
    it was, operation for operation; the one matrix product NumPy's BLAS call, as before). The
    current case's rows (thr, yaw, lo, hi) are one array, `v`, which the FCU's fused tick passes."""

    def __init__(self, airframe: Airframe, idle_fraction: float = 0.03):
        self.f_max_n = airframe.motor.thrust_max_n
        self.f_min_n = idle_fraction * self.f_max_n
        self.n = len(airframe.rotors)
        self.B = effectiveness_matrix(airframe)
        self.nominal = nominal_allocation(airframe, idle_fraction)
        self.failure_cases = tuple(failure_allocation(airframe, i, idle_fraction) for i in range(self.n))
        self.set_failed_rotor(None)

    @property
    def failed_rotor(self) -> int | None:
        return self.m.failed

    @property
    def max_thrust_n(self) -> float:
        return self.m.max_thrust_n

    def set_failed_rotor(self, index0: int | None) -> None:
        """Switch to the pre-computed allocation for a failed rotor (None: all healthy)."""
        self.m = m = self.nominal if index0 is None else self.failure_cases[index0]
        self.v = np.ascontiguousarray(np.vstack([m.thr, m.yaw, m.lo, m.hi]), dtype=float)
        self.rp = np.ascontiguousarray(m.rp)      # BLAS gives the same bits as on the view, without a copy a call

    def allocate(self, mx_nm: float, my_nm: float, mz_nm: float, thrust_n: float) -> Allocation:
        f = np.empty(self.n)
        cmd = np.empty(self.n)
        saturated, k = LK.allocate(self.rp, self.v, self.f_max_n, float(mx_nm), float(my_nm), float(mz_nm),
                                   float(thrust_n), f, cmd)
        return Allocation(tuple(f.tolist()), tuple(cmd.tolist()), bool(saturated), float(k))
