"""The EKF's process model (continuous dynamics, its exact RK4 discretisation and
Jacobian, Van Loan process noise) and measurement residuals; the equations are in
:mod:`tpods_vision.estimation.ekf`'s docstring."""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from tpods_vision.estimation.config import (
    IDX_BG,
    IDX_RO,
    IDX_RT,
    IDX_VX,
    IDX_VY,
    EstimatorConfig,
)
from tpods_vision.estimation.oscillator import OscillatorTerms, osc_f, osc_jac
from tpods_vision.model.dynamics import Plant, wrap_angle

#: the target-acceleration terms of f_cont / jac_cont: None ("cv"), (i, beta) (Singer) or
#: the oscillator's
AccelTerms = tuple[int, float] | OscillatorTerms | None


def accel_terms(cfg: EstimatorConfig) -> AccelTerms:
    """The ``accel`` argument of :func:`f_cont` for ``cfg.target_model``."""
    if cfg.oscillator:
        return OscillatorTerms(cfg.accel_index, cfg.osc_zeta, cfg.osc_decay_per_s,
                              cfg.osc_spring)
    if cfg.singer:
        return (cfg.accel_index, 1.0 / cfg.singer_tau_s)
    return None


def observer_accel_from_thrust(plant: Plant, thrust: np.ndarray) -> np.ndarray:
    """Known input u = (Fx/m, Fy/m, Mz/Izz) [m/s^2, m/s^2, rad/s^2] from thrusts (..., n) [N]."""
    w = plant.wrench(thrust)
    return np.stack([w[..., 0] / plant.params.mass_kg, w[..., 1] / plant.params.mass_kg,
                     w[..., 2] / plant.params.izz], axis=-1)


def f_cont(x: np.ndarray, u: np.ndarray, ut: np.ndarray,
           accel: AccelTerms = None) -> np.ndarray:
    """Continuous state derivative x' (see module docstring).

    Parameters
    ----------
    x : ndarray (n,)
        State (7 or 8 entries).
    u : ndarray (3,)
        Observer acceleration (a_ox, a_oy [m/s^2] in O, alpha_o [rad/s^2]).
    ut : ndarray (3,)
        Target acceleration (a_tx, a_ty [m/s^2] in B_t, alpha_t [rad/s^2]); zeros if unknown.
    accel : (int, float), optional
        Singer model: (index i of a_x in x, beta = 1 / tau [1/s]). The estimated target
        acceleration a = x[i:i+2] (inertial, in O) adds to v', and
        a' = -beta a - r_o J a (a_W' = -beta a_W seen from the rotating O).
        :class:`~tpods_vision.estimation.oscillator.OscillatorTerms`: the oscillator's
        (a, j, theta) (:mod:`tpods_vision.estimation.oscillator`).
    """
    px, py, psi, vx, vy, ro, rt = x[:7]
    c, s = math.cos(psi), math.sin(psi)
    atx = c * ut[0] - s * ut[1]
    aty = s * ut[0] + c * ut[1]
    out = np.zeros_like(x)
    out[0] = vx + ro * py
    out[1] = vy - ro * px
    out[2] = rt - ro
    out[3] = atx - u[0] + ro * vy
    out[4] = aty - u[1] - ro * vx
    out[5] = u[2]
    out[6] = ut[2]
    if isinstance(accel, OscillatorTerms):
        osc_f(x, ro, out, accel)
    elif accel is not None:
        i, beta = accel
        ax, ay = x[i], x[i + 1]
        out[3] += ax
        out[4] += ay
        out[i] = -beta * ax + ro * ay
        out[i + 1] = -beta * ay - ro * ax
    return out


def jac_cont(x: np.ndarray, u: np.ndarray, ut: np.ndarray,
             accel: AccelTerms = None) -> np.ndarray:
    """Jacobian A = d f_cont / d x (n, n) at (x, u, ut) (``accel`` as :func:`f_cont`)."""
    px, py, psi, vx, vy, ro, rt = x[:7]
    c, s = math.cos(psi), math.sin(psi)
    n = x.shape[0]
    A = np.zeros((n, n))
    A[0, 1], A[0, 3], A[0, 5] = ro, 1.0, py
    A[1, 0], A[1, 4], A[1, 5] = -ro, 1.0, -px
    A[2, 5], A[2, 6] = -1.0, 1.0
    # d/dpsi of R(psi) a_t = R(psi) J a_t
    A[3, 2] = -s * ut[0] - c * ut[1]
    A[4, 2] = c * ut[0] - s * ut[1]
    A[3, 4], A[3, 5] = ro, vy
    A[4, 3], A[4, 5] = -ro, -vx
    if isinstance(accel, OscillatorTerms):
        osc_jac(x, ro, A, accel)
    elif accel is not None:
        i, beta = accel
        A[3, i] = A[4, i + 1] = 1.0
        A[i, i], A[i, i + 1], A[i, 5] = -beta, ro, x[i + 1]
        A[i + 1, i + 1], A[i + 1, i], A[i + 1, 5] = -beta, -ro, -x[i]
    return A


def rk4_step(x: np.ndarray, u: np.ndarray, ut: np.ndarray, h: float,
             accel: AccelTerms = None) -> tuple[np.ndarray, np.ndarray]:
    """One RK4 step of length ``h`` [s] and its exact Jacobian F = d x_next / d x.

    With the Singer states (``accel``) the linear part's F is the degree-4 Taylor
    polynomial of e^{A h} (not the exponential itself): its error against the exact
    transition is below ||A h||^5 / 5! per step; the largest entry, a -> p, is off by
    h^5 beta^3 / 120 (~3e-12 at tau = 10 s, h = 0.05 s), tested against
    :func:`singer_discrete`. Q_d is Van Loan's (exact for the linearisation).
    """
    n = x.shape[0]
    eye = np.eye(n)
    k1 = f_cont(x, u, ut, accel)
    K1 = jac_cont(x, u, ut, accel)
    x2 = x + 0.5 * h * k1
    k2 = f_cont(x2, u, ut, accel)
    K2 = jac_cont(x2, u, ut, accel) @ (eye + 0.5 * h * K1)
    x3 = x + 0.5 * h * k2
    k3 = f_cont(x3, u, ut, accel)
    K3 = jac_cont(x3, u, ut, accel) @ (eye + 0.5 * h * K2)
    x4 = x + h * k3
    k4 = f_cont(x4, u, ut, accel)
    K4 = jac_cont(x4, u, ut, accel) @ (eye + h * K3)
    xn = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    F = eye + (h / 6.0) * (K1 + 2.0 * K2 + 2.0 * K3 + K4)
    return xn, F


def q_cont(cfg: EstimatorConfig) -> np.ndarray:
    """Continuous process-noise density G Qc G^T (n, n) in state coordinates."""
    n = cfg.dim_x
    Qc = np.zeros((n, n))
    qa = (cfg.singer_q_residual if cfg.singer else cfg.q_target_accel) + cfg.q_observer_accel
    Qc[IDX_VX, IDX_VX] = Qc[IDX_VY, IDX_VY] = qa
    Qc[IDX_RO, IDX_RO] = cfg.q_observer_alpha
    Qc[IDX_RT, IDX_RT] = cfg.q_target_alpha
    if cfg.gyro_enabled:
        Qc[IDX_BG, IDX_BG] = cfg.q_gyro_bias
    if cfg.pose_bias:
        ib = cfg.bias_index
        Qc[ib, ib] = Qc[ib + 1, ib + 1] = cfg.q_pose_bias_pos
        Qc[ib + 2, ib + 2] = cfg.q_pose_bias_yaw
    ia = cfg.accel_index
    if cfg.oscillator:
        Qc[ia, ia] = Qc[ia + 1, ia + 1] = cfg.osc_q_jerk
        Qc[ia + 2, ia + 2] = Qc[ia + 3, ia + 3] = cfg.osc_q_snap
        Qc[ia + 4, ia + 4] = cfg.osc_q_logfreq
    elif cfg.singer:
        Qc[ia, ia] = Qc[ia + 1, ia + 1] = singer_q(cfg)
    return Qc


def singer_q(cfg: EstimatorConfig) -> float:
    """Density 2 sigma^2 / tau [m^2/s^5] of the white noise driving the Singer acceleration
    (its stationary variance is then sigma^2)."""
    return 2.0 * cfg.singer_accel_std_mps2 ** 2 / cfg.singer_tau_s


def singer_discrete(tau: float, sigma: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form transition Phi and process noise Q (3, 3) of the 1-axis Singer model
    (p, v, a): p' = v, v' = a, a' = -a / tau + w, E[w w] = q = 2 sigma^2 / tau.

    Derived here (beta = 1/tau, E = e^{-beta h}): Phi = [[1, h, (beta h - 1 + E)/beta^2],
    [0, 1, (1 - E)/beta], [0, 0, E]], and Q = q int_0^h phi(s) phi(s)^T ds with
    phi(s) = Phi(s)[:, 2] = ((beta s - 1 + e^{-beta s})/beta^2, (1 - e^{-beta s})/beta,
    e^{-beta s}), integrated term by term (Singer 1970, eq. for Q; re-derived, not copied).
    An independent truth for the filter's Van Loan Q_d and RK4 transition. The sums
    cancel for small beta h (relative rounding ~ 1e-16 / (beta h)^5): use it for
    beta h >~ 0.05.
    """
    b = 1.0 / tau
    q = 2.0 * sigma ** 2 / tau
    E, E2 = math.exp(-b * h), math.exp(-2.0 * b * h)
    Phi = np.array([[1.0, h, (b * h - 1.0 + E) / b**2],
                    [0.0, 1.0, (1.0 - E) / b],
                    [0.0, 0.0, E]])
    # integrals I[f] = int_0^h f(s) ds of the products of phi's components
    i_1 = h
    i_s, i_s2 = h**2 / 2.0, h**3 / 3.0
    i_e = (1.0 - E) / b                        # e^{-b s}
    i_e2 = (1.0 - E2) / (2.0 * b)              # e^{-2 b s}
    i_se = (1.0 - E - b * h * E) / b**2        # s e^{-b s}
    # phi_p = (b s - 1 + e)/b^2, phi_v = (1 - e)/b, phi_a = e  (e = e^{-b s})
    q_aa = i_e2
    q_va = (i_e - i_e2) / b
    q_vv = (i_1 - 2.0 * i_e + i_e2) / b**2
    q_pa = (b * i_se - i_e + i_e2) / b**2
    # (b s - 1 + e)(1 - e) = b s - 1 + 2 e - b s e - e^2
    q_pv = (b * i_s - i_1 + 2.0 * i_e - b * i_se - i_e2) / b**3
    # (b s - 1 + e)^2 = b^2 s^2 + 1 + e^2 - 2 b s + 2 b s e - 2 e
    q_pp = (b**2 * i_s2 + i_1 + i_e2 - 2.0 * b * i_s + 2.0 * b * i_se - 2.0 * i_e) / b**4
    Q = q * np.array([[q_pp, q_pv, q_pa], [q_pv, q_vv, q_va], [q_pa, q_va, q_aa]])
    return Phi, Q


def van_loan(A: np.ndarray, Qc: np.ndarray, h: float) -> np.ndarray:
    """Discrete process noise Q_d = int_0^h e^{A s} Qc e^{A^T s} ds (Van Loan, 1978).

    The block matrix M = [[-A, Qc], [0, A^T]] h is exponentiated by its Taylor series
    when ||M||_1 <= 0.5 (the sub-steps used here), with as many terms m <= 12 as make the
    remainder bound ||M||^(m+1)/(m+1)! < 1e-17 (at most 0.5^13/13! ~ 2e-14); in the
    linear constant-velocity case M is nilpotent and the series is exact. Larger steps use
    :func:`scipy.linalg.expm`. Then Q_d = Phi^T E_12 with Phi^T = E_22.
    """
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A * h
    M[:n, n:] = Qc * h
    M[n:, n:] = A.T * h
    nrm = float(np.abs(M).sum(axis=0).max())
    if nrm <= 0.5:
        # terms needed: the remainder after m terms is below nrm^(m+1)/(m+1)! < 1e-17
        m, bound = 1, nrm
        while m < 12 and bound * nrm / (m + 1) > 1e-17:
            m += 1
            bound *= nrm / m
        E = np.eye(2 * n)
        term = E
        for k in range(1, m + 1):
            term = term @ M * (1.0 / k)
            E = E + term
    else:
        E = scipy.linalg.expm(M)
    Qd = E[n:, n:].T @ E[:n, n:]
    return 0.5 * (Qd + Qd.T)


def _residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose residual a - b with the yaw component (row 2) wrapped to [-pi, pi)."""
    y = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    y[2] = wrap_angle(y[2])
    return y


def _residual_col(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    y = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    y[2, :] = wrap_angle(y[2, :])
    return y


def _vec3(a, name: str) -> np.ndarray:
    v = np.asarray(a, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers (a_x, a_y, alpha), got {a!r}")
    return v


def _cov3(c) -> np.ndarray:
    R = np.asarray(c, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"PoseCandidate.cov3 must be a finite (3, 3) matrix, got {R.shape}")
    return 0.5 * (R + R.T)
