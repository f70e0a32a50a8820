"""Oscillating-target model of the relative EKF (``target_model = "oscillator"``, issue 22).

The target's inertial acceleration is a damped harmonic oscillator driven by white noise
(a second-order Gauss-Markov process with a resonance), its frequency estimated as a
state. Per inertial axis (W)::

    a_W'  = j_W + w_j,                        E[w_j w_j] = q_jerk   (``osc_q_jerk``)
    j_W'  = -omega^2 a_W - 2 zeta omega j_W + w_s,  E[w_s w_s] = q_snap (``osc_q_snap``)
    theta' = w_theta,  omega = e^theta,       E[w_theta^2] = q_theta (``osc_q_logfreq``)

with one omega for both axes (an isotropic oscillator, so the model is the same in any
rotated frame). The states a = R(psi_o)^T a_W and j = R(psi_o)^T j_W are expressed in the
rotating observer frame O, where (R_o' = R_o r_o J, J = [[0, -1], [1, 0]])::

    a' = j - r_o J a + w_j
    j' = -omega^2 a - 2 zeta omega j - r_o J j + w_s
    v' = ... + a                 (the velocity equation of :mod:`.ekf` gains a)

A sinusoid a_W = -A w^2 sin(w t) solves a'' = -w^2 a exactly, so with omega = w and
zeta -> 0 the model predicts it without process noise; a constant acceleration is its
omega -> 0 limit. The state layout: a_x, a_y, j_x, j_y, theta from ``cfg.accel_index``.

Discretisation: as the other models (RK4 with its exact Jacobian, Van Loan's Q_d of the
Jacobian at the start of the sub-step, :mod:`.model`). :func:`oscillator_discrete` is the
closed-form transition of one axis (p, v, a, j) at a fixed omega, the independent truth
the tests compare the filter's discretisation with.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OscillatorTerms:
    """The oscillator's place in the state and its damping: ``i`` is the index of a_x
    (a_y = i+1, j_x = i+2, j_y = i+3, theta = i+4), ``zeta`` the damping ratio,
    ``decay`` an extra first-order decay beta [1/s] of both a and j (a' gains -beta a,
    j' gains -beta j: the IMM's quiet mode, 0 otherwise), ``spring`` False drops the
    omega terms (-omega^2 a - 2 zeta omega j) from j': a' = j - beta a + w_j,
    j' = -beta j, a Singer acceleration of time constant 1 / beta in the oscillator's
    layout (the IMM's jump mode; theta then has no effect and is carried unchanged)."""

    i: int
    zeta: float
    decay: float = 0.0
    spring: bool = True


def osc_f(x: np.ndarray, ro: float, out: np.ndarray, terms: OscillatorTerms) -> None:
    """Add the oscillator's part of x' (module docstring) to ``out`` in place."""
    i, z, b = terms.i, terms.zeta, terms.decay
    ax, ay, jx, jy, th = x[i:i + 5]
    w = math.exp(th) if terms.spring else 0.0
    out[3] += ax
    out[4] += ay
    out[i] = jx - b * ax + ro * ay
    out[i + 1] = jy - b * ay - ro * ax
    out[i + 2] = -w * w * ax - (2.0 * z * w + b) * jx + ro * jy
    out[i + 3] = -w * w * ay - (2.0 * z * w + b) * jy - ro * jx
    out[i + 4] = 0.0


def osc_jac(x: np.ndarray, ro: float, A: np.ndarray, terms: OscillatorTerms) -> None:
    """Set the oscillator's entries of the Jacobian ``A`` = d x' / d x in place
    (d omega / d theta = omega)."""
    i, z, b = terms.i, terms.zeta, terms.decay
    ax, ay, jx, jy, th = x[i:i + 5]
    w = math.exp(th) if terms.spring else 0.0
    d = -2.0 * z * w - b
    A[3, i] = A[4, i + 1] = 1.0
    A[i, i + 2] = A[i + 1, i + 3] = 1.0
    A[i, i], A[i + 1, i + 1] = -b, -b
    A[i, i + 1], A[i, 5] = ro, ay
    A[i + 1, i], A[i + 1, 5] = -ro, -ax
    A[i + 2, i], A[i + 2, i + 2], A[i + 2, i + 3], A[i + 2, 5] = -w * w, d, ro, jy
    A[i + 3, i + 1], A[i + 3, i + 3], A[i + 3, i + 2], A[i + 3, 5] = -w * w, d, -ro, -jx
    A[i + 2, i + 4] = -2.0 * w * w * ax - 2.0 * z * w * jx
    A[i + 3, i + 4] = -2.0 * w * w * ay - 2.0 * z * w * jy


def oscillator_discrete(omega: float, zeta: float, h: float) -> np.ndarray:
    """Closed-form transition Phi = e^{A h} (4, 4) of one axis (p, v, a, j) at a fixed
    omega: p' = v, v' = a, a' = j, j' = -omega^2 a - 2 zeta omega j (0 <= zeta < 1).

    Derived here: the (a, j) block B = [[0, 1], [-omega^2, -2 zeta omega]] has the
    eigenvalues l_1,2 = omega (-zeta +- i sqrt(1 - zeta^2)), and by Sylvester's formula
    e^{B s} = (e^{l1 s} (B - l2 I) - e^{l2 s} (B - l1 I)) / (l1 - l2). The rows of p and v
    on (a, j) are [1, 0] int_0^h (h - s) e^{B s} ds and [1, 0] int_0^h e^{B s} ds, with
    int_0^h e^{l s} ds = (e^{l h} - 1) / l and int_0^h (h - s) e^{l s} ds =
    (e^{l h} - 1 - l h) / l^2; the p, v block is [[1, h], [0, 1]].
    """
    if not (omega > 0.0 and 0.0 <= zeta < 1.0 and h > 0.0):
        raise ValueError(f"oscillator_discrete: need omega > 0, 0 <= zeta < 1, h > 0; got "
                         f"omega={omega}, zeta={zeta}, h={h}")
    wd = omega * math.sqrt(1.0 - zeta * zeta)
    l1, l2 = complex(-zeta * omega, wd), complex(-zeta * omega, -wd)
    B = np.array([[0.0, 1.0], [-omega * omega, -2.0 * zeta * omega]], dtype=complex)
    eye = np.eye(2)

    def combo(g1: complex, g2: complex) -> np.ndarray:
        # sum over the eigenvalues of g(l) times the Sylvester projector
        return ((g1 * (B - l2 * eye) - g2 * (B - l1 * eye)) / (l1 - l2)).real

    E = combo(cmath.exp(l1 * h), cmath.exp(l2 * h))
    I1 = combo((cmath.exp(l1 * h) - 1.0) / l1, (cmath.exp(l2 * h) - 1.0) / l2)
    I2 = combo((cmath.exp(l1 * h) - 1.0 - l1 * h) / l1**2,
               (cmath.exp(l2 * h) - 1.0 - l2 * h) / l2**2)
    Phi = np.zeros((4, 4))
    Phi[0, 0] = Phi[1, 1] = 1.0
    Phi[0, 1] = h
    Phi[0, 2:] = I2[0]
    Phi[1, 2:] = I1[0]
    Phi[2:, 2:] = E
    return Phi


def stationary_accel_var(omega: float, zeta: float, q_snap: float) -> float:
    """Stationary variance q_snap / (4 zeta omega^3) [m^2/s^4] of a (zeta > 0, no white
    jerk): from the Lyapunov equation B P + P B^T + diag(0, q) = 0 of the (a, j) block."""
    return q_snap / (4.0 * zeta * omega**3)
