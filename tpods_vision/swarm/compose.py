"""Relative states composed through a neighbour, with their covariances.

The relative state of the EKF (tpods_vision.estimation.ekf, closedloop.relative) of
module b seen from module a is z_ab = (p, psi, v, r_a, r_b): p = R_a^T (p_b - p_a),
psi = psi_b - psi_a, v = R_a^T (v_b^W - v_a^W). Through a third module c:

    p_ac   = p_ab + R(psi_ab) p_bc           (T_a_c = T_a_b T_b_c)
    psi_ac = psi_ab + psi_bc
    v_ac   = v_ab + R(psi_ab) v_bc           (R_a^T R_b = R(psi_ab))
    r_a    = z_ab[5],  r_c = z_bc[6]

which is exact; its covariance is the first-order J_1 P_ab J_1^T + J_2 P_bc J_2^T with
the two estimates independent (different observers' cameras). A shared estimate of age
tau is carried to the receiver's time at constant relative velocity:
p' = v - r_a J p (J = [[0, -1], [1, 0]]), psi' = r_b - r_a, its covariance by the
Jacobian of that flow plus a white relative acceleration (``accel_std``).
"""

from __future__ import annotations

import numpy as np

from tpods_vision.geometry import rot2
from tpods_vision.model.dynamics import wrap_angle

_J = np.array([[0.0, -1.0], [1.0, 0.0]])


def compose(z_ab: np.ndarray, P_ab: np.ndarray, z_bc: np.ndarray, P_bc: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """z_ac (7,) and its covariance (7, 7) from z_ab, z_bc (module docstring)."""
    z_ab, z_bc = np.asarray(z_ab, dtype=float), np.asarray(z_bc, dtype=float)
    psi = float(z_ab[2])
    R = rot2(psi)
    dR = _J @ R                      # d R(psi) / d psi
    z = np.empty(7)
    z[:2] = z_ab[:2] + R @ z_bc[:2]
    z[2] = float(wrap_angle(z_ab[2] + z_bc[2]))
    z[3:5] = z_ab[3:5] + R @ z_bc[3:5]
    z[5], z[6] = z_ab[5], z_bc[6]
    J1 = np.zeros((7, 7))
    J1[0:2, 0:2] = np.eye(2)
    J1[0:2, 2] = dR @ z_bc[:2]
    J1[2, 2] = 1.0
    J1[3:5, 3:5] = np.eye(2)
    J1[3:5, 2] = dR @ z_bc[3:5]
    J1[5, 5] = 1.0
    J2 = np.zeros((7, 7))
    J2[0:2, 0:2] = R
    J2[2, 2] = 1.0
    J2[3:5, 3:5] = R
    J2[6, 6] = 1.0
    P = J1 @ np.asarray(P_ab, dtype=float) @ J1.T + J2 @ np.asarray(P_bc, dtype=float) @ J2.T
    return z, 0.5 * (P + P.T)


def propagate(z: np.ndarray, P: np.ndarray, tau: float, accel_std: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """A relative state (7,) and covariance carried ``tau`` [s] ahead at constant
    relative velocity and yaw rates (module docstring); exact for tau -> 0."""
    z = np.asarray(z, dtype=float)
    if tau <= 0.0:
        return z.copy(), np.asarray(P, dtype=float).copy()
    p, v, ra, rb = z[:2], z[3:5], z[5], z[6]
    out = z.copy()
    # p' = v - r_a J p with v' = -r_a J v (inertial v seen from the rotating frame a)
    Rm = rot2(-ra * tau)
    out[:2] = Rm @ (p + tau * v)
    out[3:5] = Rm @ v
    out[2] = float(wrap_angle(z[2] + (rb - ra) * tau))
    F = np.eye(7)
    F[0:2, 0:2] = Rm
    F[0:2, 3:5] = tau * Rm
    F[0:2, 5] = -tau * _J @ out[:2]
    F[3:5, 3:5] = Rm
    F[3:5, 5] = -tau * _J @ out[3:5]
    F[2, 5], F[2, 6] = -tau, tau
    q = accel_std ** 2
    Q = np.zeros((7, 7))
    Q[0:2, 0:2] = np.eye(2) * q * tau ** 3 / 3.0
    Q[0:2, 3:5] = Q[3:5, 0:2] = np.eye(2) * q * tau ** 2 / 2.0
    Q[3:5, 3:5] = np.eye(2) * q * tau
    Pn = F @ np.asarray(P, dtype=float) @ F.T + Q
    return out, 0.5 * (Pn + Pn.T)


def goal_frame_position(z_ig: np.ndarray, z_ik: np.ndarray) -> np.ndarray:
    """Position (2,) of neighbour k in the goal frame G, from module i's estimates of G
    and of k: p_k^G = R(psi_iG)^T (p_ik - p_iG) (T_G_k = T_i_G^-1 T_i_k)."""
    return rot2(float(z_ig[2])).T @ (np.asarray(z_ik[:2]) - np.asarray(z_ig[:2]))


def goal_frame_positions(z_ig: np.ndarray, z_ik: np.ndarray) -> np.ndarray:
    """:func:`goal_frame_position` of many neighbours z_ik (m, >= 2) -> (m, 2): the same
    operations (one R(psi_iG), the stacked product), the same bits
    (tests/test_swarm_compose.py)."""
    if len(z_ik) == 0:
        return np.zeros((0, 2))
    Z = np.asarray(z_ik, dtype=float).reshape(len(z_ik), -1)
    Rt = rot2(float(z_ig[2])).T
    D = Z[:, :2] - np.asarray(z_ig[:2])
    return (np.broadcast_to(Rt, (len(Z), 2, 2)) @ D[:, :, None])[:, :, 0]
