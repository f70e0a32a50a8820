"""PI-NZSP-SDR (the paper's Algorithm 2): integral states and non-zero set-point feed-forward.

Non-zero set point. A steady state ``(x*, u*)`` that holds the output at ``y_m``
solves, for the discrete model ``x+ = G x + H u``, ``y = C x + D u``::

    [[G - I, H], [C, D]] [x*; u*] = [0; y_m]          (the "quad-partition" matrix)

and with ``Pi = [[pi11, pi12], [pi21, pi22]]`` its inverse, ``x* = pi12 y_m`` and
``u* = pi22 y_m``; the law is ``u = u* - K1 (x - x*) - K2 z = (pi22 + K1 pi12) y_m
- K1 x - K2 z``. (The paper prints the partition of the matrix itself with the pi
labels and the block "pi11" twice; the pi blocks belong to its inverse.)

The paper does not say that with four thrusters and three outputs the matrix is
(n + 3) x (n + 4): not square, so it has no inverse. The thrust null space (equal
thrust on all four, no net wrench) makes the steady input non-unique. We use the
Moore-Penrose pseudo-inverse: the matrix has full row rank (checked), so every
``y_m`` is reachable and ``pinv`` gives the exact solution of minimum norm, i.e. the
one with no null-space thrust. That component is irrelevant to the motion and is
chosen afterwards, for minimum fuel, by allocation.py. (Designing on the wrench
level, 3 inputs, would make the matrix square and give the same x* and B u*.)

For this plant (pure double integrator plus lag) ``u* = 0`` and ``x* = (y_m, 0)``:
any pose is an equilibrium without thrust, so the "feed-forward" reduces to error
feedback and cannot remove the lag on a moving set point; only a reference model
with derivatives can (tracker.py).

Integral states. ``z' = y - y_m`` (x, y, psi errors) is appended to the design model
(design.design_model(integral=True)) and the SDR gain of the augmented model is
split into ``K = [K1, K2]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class NZSP:
    """Non-zero set-point matrices: ``x* = pi12 @ y_m``, ``u* = pi22 @ y_m``.

    Attributes
    ----------
    pi12 : ndarray (n, p)
    pi22 : ndarray (m, p)
    rank : int
        Rank of the quad-partition matrix (n + p when every set point is reachable).
    """

    pi12: np.ndarray
    pi22: np.ndarray
    rank: int


def nzsp(G: np.ndarray, H: np.ndarray, C: np.ndarray, D: np.ndarray) -> NZSP:
    """Solve the quad-partition system by pseudo-inverse (minimum-norm u*).

    Raises
    ------
    ValueError
        When the matrix lacks full row rank (some set point has no equilibrium).
    """
    n, m = H.shape
    p = C.shape[0]
    Q = np.block([[G - np.eye(n), H], [C, D]])
    rank = int(np.linalg.matrix_rank(Q))
    if rank < n + p:
        raise ValueError(f"quad-partition matrix has rank {rank} < {n + p}: not every "
                         "set point is an equilibrium")
    Pi = np.linalg.pinv(Q)
    return NZSP(Pi[:n, n:], Pi[n:, n:], rank)


def split_gain(K: np.ndarray, n_plant: int) -> tuple[np.ndarray, np.ndarray]:
    """Split an augmented gain into (K1 on plant states, K2 on integral states)."""
    return K[:, :n_plant], K[:, n_plant:]
