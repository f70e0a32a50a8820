"""Unidirectional thrust allocation: wrench (Fx, Fy, Mz) -> thrusts 0 <= Ti <= Tmax.

Every thrust vector with ``B T = w`` is ``T = p + c n`` with ``p = B^+ w`` (the
minimum-norm solution) and ``n`` the null vector of B. For the X configuration
``n = (1, 1, 1, 1) / 2``: equal thrust on all four thrusters has no net force or
moment. With all entries of n positive the exact allocation is closed form:

* ``T >= 0``    <=>  c >= c_lo = max_i (-p_i / n_i)
* ``T <= Tmax`` <=>  c <= c_hi = min_i ((Tmax - p_i) / n_i)
* total thrust ``sum T = sum p + c sum n`` grows with c, so the minimum-fuel
  choice is ``c = c_lo``: the weakest thruster is off.

When ``c_lo > c_hi`` the wrench is infeasible. It is scaled by the largest
``alpha in [0, 1]`` that makes it feasible, which keeps its direction:
``alpha = min_{i,j: d_ij > 0} Tmax / (n_j d_ij)``, ``d_ij = p_j/n_j - p_i/n_i``
(the pairwise condition ``alpha (p_j/n_j - p_i/n_i) <= Tmax / n_j``).
Configurations without such a null vector (a failed thruster) use the same two
problems as linear programmes (:func:`allocate_lp`, scipy HiGHS).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from scipy.optimize import linprog


@dataclass(frozen=True, eq=False)
class Allocation:
    """Result of one allocation.

    Attributes
    ----------
    thrust : ndarray (n,)
        Thrusts [N], 0 <= Ti <= Tmax.
    scale : float
        Fraction alpha of the wanted wrench delivered (1 when feasible).
    wrench : ndarray (3,)
        Delivered wrench B @ thrust (= scale * wanted).
    """

    thrust: np.ndarray
    scale: float
    wrench: np.ndarray

    @property
    def saturated(self) -> bool:
        """True when the wanted wrench had to be scaled down."""
        return self.scale < 1.0 - 1e-12


class Allocator:
    """Exact minimum-total-thrust allocation for a thruster matrix B (3 x n).

    Parameters
    ----------
    B : ndarray (3, n)
        Force/moment matrix of the working thrusters (thrusters.ThrusterConfig.matrix).
    thrust_max : float
        Per-thruster limit Tmax [N].
    failed : sequence of int
        Indices of failed thrusters (always 0 N).
    """

    def __init__(self, B: np.ndarray, thrust_max: float, failed: tuple[int, ...] = ()):
        B = np.asarray(B, dtype=np.float64)
        if B.ndim != 2 or B.shape[0] != 3:
            raise ValueError(f"thruster matrix must be 3 x n, got {B.shape}")
        if not thrust_max > 0:
            raise ValueError(f"thrust_max must be > 0 N, got {thrust_max}")
        self.B = B
        self.n = B.shape[1]
        self.thrust_max = float(thrust_max)
        self.failed = tuple(sorted(set(int(i) for i in failed)))
        if any(i < 0 or i >= self.n for i in self.failed):
            raise ValueError(f"failed thruster indices must be in 0..{self.n - 1}, "
                             f"got {self.failed}")
        self.working = np.array([i for i in range(self.n) if i not in self.failed])
        Bw = B[:, self.working]
        self.Bw_pinv = np.linalg.pinv(Bw)
        ns = sla.null_space(Bw)
        self.null = None
        if ns.shape[1] == 1 and np.linalg.matrix_rank(Bw) == 3:
            v = ns[:, 0]
            v = v if v.sum() > 0 else -v
            if np.all(v > 1e-12):
                self.null = v

    def allocate(self, wrench: np.ndarray) -> Allocation:
        """Thrusts that deliver ``wrench`` (or the largest feasible multiple of it)."""
        w = np.asarray(wrench, dtype=np.float64).reshape(3)
        if self.null is None:
            return allocate_lp(self.B, w, self.thrust_max, self.failed)
        nv = self.null
        p = self.Bw_pinv @ w
        q = p / nv
        c_lo = np.max(-q)
        c_hi = np.min((self.thrust_max - p) / nv)
        alpha = 1.0
        if c_lo > c_hi:
            d = q[None, :] - q[:, None]          # d[i, j] = q_j - q_i
            with np.errstate(divide="ignore"):
                lim = np.where(d > 0, self.thrust_max / (nv[None, :] * d), np.inf)
            alpha = float(min(1.0, lim.min()))
            p = alpha * p
            c_lo = alpha * c_lo
        tw = np.clip(p + c_lo * nv, 0.0, self.thrust_max)
        t = np.zeros(self.n)
        t[self.working] = tw
        return Allocation(t, alpha, self.B @ t)


def allocate_lp(B: np.ndarray, wrench: np.ndarray, thrust_max: float,
                failed: tuple[int, ...] = ()) -> Allocation:
    """Same allocation by two linear programmes (used for failures and as a test oracle).

    1. max alpha in [0, 1] s.t. B T = alpha w, 0 <= T <= Tmax (failed: T = 0);
    2. min sum T s.t. B T = alpha* w, same bounds.
    """
    B = np.asarray(B, dtype=np.float64)
    w = np.asarray(wrench, dtype=np.float64).reshape(3)
    n = B.shape[1]
    bnds = [(0.0, 0.0 if i in failed else thrust_max) for i in range(n)]
    # variables (T, alpha)
    A_eq = np.hstack([B, -w[:, None]])
    res = linprog(np.r_[np.zeros(n), -1.0], A_eq=A_eq, b_eq=np.zeros(3),
                  bounds=bnds + [(0.0, 1.0)], method="highs")
    if res.status != 0:
        raise RuntimeError(f"allocation LP failed: {res.message}")
    alpha = float(res.x[-1])
    res2 = linprog(np.ones(n), A_eq=B, b_eq=alpha * w, bounds=bnds, method="highs")
    if res2.status != 0:
        # numerical edge: back off the scale slightly
        alpha *= 1.0 - 1e-9
        res2 = linprog(np.ones(n), A_eq=B, b_eq=alpha * w, bounds=bnds, method="highs")
    t = np.clip(res2.x, 0.0, thrust_max)
    return Allocation(t, alpha, B @ t)


class LeastSquaresAllocator(Allocator):
    """Exact allocation when feasible; otherwise the closest wrench the thrusters can make.

    When the wanted wrench w is outside the set reachable with 0 <= T <= Tmax (always
    the case for most directions once a thruster of the X configuration has failed: the
    working thrusters no longer positively span (Fx, Fy, Mz)), direction-preserving
    scaling can collapse to zero thrust. This allocator instead solves the bounded
    least-squares problem

        min_T || W (B T - w) ||^2,  0 <= T_i <= Tmax,  T_failed = 0,

    (scipy ``lsq_linear``) with W = diag(1/F, 1/F, 1/M), F = Tmax and M = Tmax times
    the largest moment arm, so force and moment errors weigh alike relative to what
    one thruster can do. ``scale`` reports the projection (w . B T) / |w|^2 of the
    delivered on the wanted wrench, clipped to [0, 1].
    """

    def allocate(self, wrench: np.ndarray) -> Allocation:
        from scipy.optimize import lsq_linear

        a = super().allocate(wrench)
        if not a.saturated:
            return a
        w = np.asarray(wrench, dtype=np.float64).reshape(3)
        Bw = self.B[:, self.working]
        arm = float(np.max(np.abs(self.B[2]))) or 1.0
        W = np.diag([1.0 / self.thrust_max, 1.0 / self.thrust_max,
                     1.0 / (self.thrust_max * arm)])
        res = lsq_linear(W @ Bw, W @ w, bounds=(0.0, self.thrust_max), method="bvls")
        t = np.zeros(self.n)
        t[self.working] = np.clip(res.x, 0.0, self.thrust_max)
        delivered = self.B @ t
        ww = float(w @ w)
        scale = float(np.clip(w @ delivered / ww, 0.0, 1.0)) if ww > 0 else 1.0
        return Allocation(t, min(scale, 1.0 - 1e-9), delivered)
