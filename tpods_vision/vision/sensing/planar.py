"""The Teensy's planar pose solve: PnP over (x, y, psi) only (``[sensing.camera] solver =
"planar"``).

Both modules float on the same flat table, so the target's pose in the observer frame O
has height 0, roll 0 and pitch 0 (assumption [A]: a flat, level table and identical
modules, as the renderer draws them; a real table's unevenness is not modelled). The
six-dof solve (:mod:`tpods_vision.vision.pnp`) spends the 8 corner coordinates of one
small tag on six unknowns and then keeps the planar marginal of its covariance; the
planar solve fits only the three planar unknowns, so its covariance is the inverse of
the planar block of the same Fisher information, never larger than the marginal
(``(J3^T J3)^-1 <= [(J^T J)^-1]_33``; at 0.4 m and QQVGA the depth std is ~2x and the
yaw std ~20 % smaller, ``tests/test_sensing_planar.py``).

Parametrisation: T_o_t = planar_transform(x, y, psi) perturbed on the right by the
twist (0, 0, omega_z, rho_x, rho_y, 0), which keeps it planar; the residual Jacobian is
the corresponding three columns of :func:`tpods_vision.vision.pnp.residuals_and_jacobian`.
Levenberg-Marquardt from each candidate of the six-dof solve (a single tag's two IPPE
solutions stay two candidates: the mirror about the line of sight of a vertical tag is
itself planar).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from tpods_vision.geometry import planar_from_transform, planar_transform
from tpods_vision.vision.measurement import PoseCandidate, PoseMeasurement
from tpods_vision.vision.pnp import (
    PnpConfig,
    TagObservation,
    levenberg_marquardt,
    prepare,
    residuals_and_jacobian,
    se3_exp,
)

#: columns of the (omega, rho) twist that keep a planar pose planar: omega_z, rho_x, rho_y
_PLANAR_COLS = [2, 3, 4]


def _twist(step: np.ndarray) -> np.ndarray:
    d = np.zeros(6)
    d[_PLANAR_COLS] = step
    return d


def planar_cov(J3: np.ndarray, psi: float, sigma_px: float) -> np.ndarray:
    """Covariance (3, 3) of (x, y, psi) from the planar residual Jacobian ``J3``
    (columns omega_z, rho_x, rho_y) with corner noise ``sigma_px``: sigma^2 (J3^T J3)^-1
    mapped by d(x, y) = R(psi) (rho_x, rho_y), d psi = omega_z."""
    A = J3.T @ J3
    try:
        C = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        C = np.linalg.pinv(A)
    c, s = np.cos(psi), np.sin(psi)
    G = np.array([[0.0, c, -s], [0.0, s, c], [1.0, 0.0, 0.0]])
    out = sigma_px ** 2 * (G @ C @ G.T)
    return 0.5 * (out + out.T)


def refine_planar(obs: Sequence[TagObservation], planar0: np.ndarray, sigma_px: float,
                  max_iterations: int = 20) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares (x, y, psi) of the target from the corners of ``obs`` (already
    :func:`~tpods_vision.vision.pnp.prepare`-d), Levenberg-Marquardt from ``planar0``.

    Returns (planar (3,), cov3 (3, 3), RMS reprojection error per corner [px]).
    """
    def res(T: np.ndarray, jacobian: bool) -> tuple[np.ndarray, np.ndarray]:
        # the trial points' Jacobian comes with their residuals (one projection)
        r, J = residuals_and_jacobian(obs, T)
        return r, J[:, _PLANAR_COLS]

    T, r, J3, _ = levenberg_marquardt(
        planar_transform(*np.asarray(planar0, dtype=np.float64)), res,
        lambda T, step: T @ se3_exp(_twist(step)), max_iterations, 1e-9, 1e-10)
    p = planar_from_transform(T)
    rms = float(np.sqrt(np.mean(r ** 2) * 2.0))
    return p, planar_cov(J3, float(p[2]), sigma_px), rms


def planar_candidate(planar: np.ndarray, cov3: np.ndarray, rms_px: float) -> PoseCandidate:
    """A PoseCandidate of a planar solve: T_o_t at height 0; cov6 (right perturbation)
    carries the planar block (omega_z, rho_x, rho_y = R(psi)^T (dx, dy)) and a nominal
    1e-12 on the constrained roll, pitch and height."""
    planar = np.asarray(planar, dtype=np.float64)
    c, s = np.cos(planar[2]), np.sin(planar[2])
    Rt = np.array([[c, s], [-s, c]])
    cov6 = np.eye(6) * 1e-12
    cov6[2, 2] = cov3[2, 2]
    cov6[3:5, 3:5] = Rt @ cov3[:2, :2] @ Rt.T
    cov6[2, 3:5] = cov6[3:5, 2] = Rt @ cov3[:2, 2]
    return PoseCandidate(planar_transform(*planar), cov6, planar.copy(),
                         np.asarray(cov3, dtype=np.float64).copy(), float(rms_px))


def planar_measurement(m: PoseMeasurement, obs: Sequence[TagObservation], cfg: PnpConfig
                       ) -> PoseMeasurement:
    """``m`` (a six-dof solve of ``obs``) with each candidate refined in the plane;
    candidates that converge to the same pose are merged, the rest sorted by RMS."""
    obs = prepare(list(obs), cfg)
    out: list[PoseCandidate] = []
    for c in m.candidates:
        p0 = np.asarray(c.planar, dtype=np.float64)
        if not np.all(np.isfinite(p0)):
            continue
        p, cov3, rms = refine_planar(obs, p0, cfg.corner_sigma_px, cfg.max_iterations)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(cov3)) and np.isfinite(rms)):
            continue
        dup = any(np.hypot(*(p[:2] - q.planar[:2])) < 1e-6
                  and abs((p[2] - q.planar[2] + np.pi) % (2 * np.pi) - np.pi) < 1e-6
                  for q in out)
        if not dup:
            out.append(planar_candidate(p, cov3, rms))
    out.sort(key=lambda c: c.reproj_rms_px)
    return replace(m, candidates=tuple(out))
