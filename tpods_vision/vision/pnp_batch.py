"""Single-tag PnP for many tags at once: :func:`tpods_vision.vision.pnp.solve_single`
vectorised over tags (the swarm's projection path solves ~100 single tags per epoch).

Same problem, same steps: each tag's two IPPE_SQUARE solutions (``pnp.ippe_pair``,
OpenCV) are refined by Levenberg-Marquardt on SE(3) with the right perturbation
``T <- T exp(delta)``, damping ``lambda diag(J^T J)`` (start 1e-3, /10 on a success,
x10 on a failure, up to 10 tries per iteration), stopping when the cost drops by less
than 1e-6 of itself or the step is below 1e-9; the covariance is
``sigma^2 (J^T J)^-1`` at the solution ("fixed" covariance), candidates sorted by
reprojection RMS. Only the arithmetic is batched: OpenCV's projection model
(``cv2.projectPoints`` with k1, k2, p1, p2, k3) and its Jacobian written out in numpy,

    x' = x f + 2 p1 x y + p2 (r^2 + 2 x^2),   y' = y f + p1 (r^2 + 2 y^2) + 2 p2 x y,
    f = 1 + k1 r^2 + k2 r^4 + k3 r^6,         u = fx x' + cx,  v = fy y' + cy,

with ``d f / d x = (2 k1 + 4 k2 r^2 + 6 k3 r^4) x`` (tested against OpenCV's values and
Jacobian, and the solutions against ``solve_single``). Configurations it does not cover
("undistort", "measured" covariance, residual-estimated sigma, no refinement, tags
with different intrinsics) go to ``solve_single`` one by one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from tpods_vision.geometry import invert
from tpods_vision.vision.measurement import PoseCandidate, PoseMeasurement
from tpods_vision.vision.pnp import (
    MIN_TAG_AREA_PX2,
    PnpConfig,
    TagObservation,
    ippe_pair,
    solve_single,
)
from tpods_vision.vision.rig import tag_corners_g


def project_batch(p_c: np.ndarray, K: np.ndarray, D: np.ndarray, jacobian: bool = True
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """OpenCV projection of camera-frame points (..., 3) -> pixels (..., 2) and
    d uv / d p_c (..., 2, 3)."""
    X, Y, Z = p_c[..., 0], p_c[..., 1], p_c[..., 2]
    iz = 1.0 / Z
    x, y = X * iz, Y * iz
    k1, k2, p1, p2, k3 = (float(v) for v in D)
    x2, y2, xy = x * x, y * y, x * y
    r2 = x2 + y2
    f = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * f + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x2)
    yd = y * f + p1 * (r2 + 2.0 * y2) + 2.0 * p2 * xy
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    uv = np.stack([fx * xd + cx, fy * yd + cy], axis=-1)
    if not jacobian:
        return uv, None
    g = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)
    dxd_dx = f + g * x2 + 2.0 * p1 * y + 6.0 * p2 * x
    dxd_dy = g * xy + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dx = g * xy + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dy = f + g * y2 + 6.0 * p1 * y + 2.0 * p2 * x
    # d(x, y) / d(X, Y, Z) = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]
    J = np.empty(p_c.shape[:-1] + (2, 3))
    J[..., 0, 0] = fx * dxd_dx * iz
    J[..., 0, 1] = fx * dxd_dy * iz
    J[..., 0, 2] = -fx * (dxd_dx * x + dxd_dy * y) * iz
    J[..., 1, 0] = fy * dyd_dx * iz
    J[..., 1, 1] = fy * dyd_dy * iz
    J[..., 1, 2] = -fy * (dyd_dx * x + dyd_dy * y) * iz
    return uv, J


def se3_exp_batch(delta: np.ndarray) -> np.ndarray:
    """SE(3) exponential of twists (K, 6) = (omega, rho) -> (K, 4, 4), as
    :func:`tpods_vision.vision.pnp.se3_exp`."""
    w, rho = delta[:, :3], delta[:, 3:]
    th = np.sqrt(np.einsum("ki,ki->k", w, w))
    W = np.zeros((len(delta), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    W2 = W @ W
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0, np.sin(ths) / ths)
    b = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths ** 2)
    c = np.where(small, 0.0, (ths - np.sin(ths)) / ths ** 3)
    eye = np.eye(3)
    R = eye + a[:, None, None] * W + b[:, None, None] * W2
    V = np.where(small[:, None, None], eye + 0.5 * W,
                 eye + b[:, None, None] * W + c[:, None, None] * W2)
    T = np.zeros((len(delta), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = (V @ rho[:, :, None])[:, :, 0]
    T[:, 3, 3] = 1.0
    return T


class _Batch:
    """K candidates: target-frame corners P (K, 4, 3), measured Z (K, 4, 2), camera
    T_c_o (K, 4, 4), one camera model."""

    def __init__(self, P, Z, T_c_o, K, D):
        self.P, self.Z, self.T_c_o, self.K, self.D = P, Z, T_c_o, K, D

    def residuals(self, T_o_t: np.ndarray, idx: np.ndarray, jacobian: bool = True):
        T = self.T_c_o[idx] @ T_o_t
        R = T[:, :3, :3]
        P = self.P[idx]
        p_c = P @ np.swapaxes(R, 1, 2) + T[:, None, :3, 3]
        p_c[..., 2] = np.maximum(p_c[..., 2], 1e-6)
        uv, Jp = project_batch(p_c, self.K, self.D, jacobian)
        r = (uv - self.Z[idx]).reshape(len(idx), 8)
        if not jacobian:
            return r, None
        A = Jp @ R[:, None]                                    # (k, 4, 2, 3)
        px, py, pz = P[:, :, None, 0], P[:, :, None, 1], P[:, :, None, 2]
        ax, ay, az = A[..., 0], A[..., 1], A[..., 2]
        J = np.stack([py * az - pz * ay, pz * ax - px * az, px * ay - py * ax,
                      ax, ay, az], axis=-1).reshape(len(idx), 8, 6)
        return r, J


def _lm(b: _Batch, T0: np.ndarray, max_iterations: int) -> tuple[np.ndarray, np.ndarray,
                                                                    np.ndarray]:
    """Batched LM (the steps of ``pnp.refine``); returns T (K, 4, 4), r (K, 8), J."""
    n = len(T0)
    allk = np.arange(n)
    T = T0.copy()
    r, J = b.residuals(T, allk)
    cost = np.einsum("ki,ki->k", r, r)
    lam = np.full(n, 1e-3)
    active = np.ones(n, dtype=bool)
    for _ in range(max_iterations):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        A = np.swapaxes(J[idx], 1, 2) @ J[idx]
        g = (np.swapaxes(J[idx], 1, 2) @ r[idx][:, :, None])[:, :, 0]
        dA = np.diagonal(A, axis1=1, axis2=2)
        pending = np.ones(len(idx), dtype=bool)
        improved = np.zeros(len(idx), dtype=bool)
        converged = np.zeros(len(idx), dtype=bool)
        for _ in range(10):
            p = np.flatnonzero(pending)
            if len(p) == 0:
                break
            k = idx[p]
            M = A[p] + lam[k][:, None, None] * (np.eye(6) * (dA[p] + 1e-12)[:, None, :])
            try:
                step = -np.linalg.solve(M, g[p][:, :, None])[:, :, 0]
            except np.linalg.LinAlgError:
                # the one-by-one path handles singular systems per candidate
                step = np.full((len(p), 6), np.nan)
                for j in range(len(p)):
                    try:
                        step[j] = -np.linalg.solve(M[j], g[p[j]])
                    except np.linalg.LinAlgError:
                        pass
            ok = np.all(np.isfinite(step), axis=1)
            T_new = T[k] @ se3_exp_batch(np.where(ok[:, None], step, 0.0))
            r_new, _ = b.residuals(T_new, k, jacobian=False)
            c_new = np.einsum("ki,ki->k", r_new, r_new)
            acc = ok & (c_new < cost[k])
            if np.any(acc):
                ka = k[acc]
                converged[p[acc]] = ((cost[ka] - c_new[acc] < 1e-6 * cost[ka])
                                     | (np.linalg.norm(step[acc], axis=1) < 1e-9))
                T[ka] = T_new[acc]
                cost[ka] = c_new[acc]
                r2, J2 = b.residuals(T[ka], ka)
                r[ka], J[ka] = r2, J2
                lam[ka] = np.maximum(lam[ka] / 10, 1e-9)
                improved[p[acc]] = True
                pending[p[acc]] = False
            lam[k[~acc]] *= 10
        active[idx[~improved | converged]] = False
    return T, r, J


def _planar_batch(T: np.ndarray, cov6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, y, psi) and their covariance for many T_o_t (``pnp.planar``)."""
    R = T[:, :3, :3]
    p = np.stack([T[:, 0, 3], T[:, 1, 3], np.arctan2(T[:, 1, 0], T[:, 0, 0])], axis=1)
    J3 = np.zeros((len(T), 3, 6))
    J3[:, 0:2, 3:6] = R[:, 0:2, :]
    den = R[:, 0, 0] ** 2 + R[:, 1, 0] ** 2
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        Ex = np.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]])
        RE = R @ Ex
        J3[:, 2, k] = (R[:, 0, 0] * RE[:, 1, 0] - R[:, 1, 0] * RE[:, 0, 0]) / den
    c3 = J3 @ cov6 @ np.swapaxes(J3, 1, 2)
    return p, 0.5 * (c3 + np.swapaxes(c3, 1, 2))


def _ippe_batch(obs: list[TagObservation]) -> tuple[list[int], list[np.ndarray]]:
    """Both IPPE_SQUARE solutions of every tag (``pnp.ippe_pair``: OpenCV per tag, the
    transforms batched); a degenerate tag raises ``pnp.ippe_pair``'s error."""
    Z = np.array([np.asarray(o.corners_px, dtype=np.float64) for o in obs])    # (n, 4, 2)
    x, y = Z[..., 0], Z[..., 1]
    area = 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=1) - y * np.roll(x, -1, axis=1),
                               axis=1))
    owner, rv, tv = [], [], []
    corners: dict[float, np.ndarray] = {}        # tag_corners_g per edge, once
    Zc = Z.reshape(len(obs), 4, 1, 2)
    for i, o in enumerate(obs):
        if area[i] < MIN_TAG_AREA_PX2:
            ippe_pair(o)                              # raises the one-by-one error
        obj = corners.get(o.edge_m)
        if obj is None:
            obj = corners[o.edge_m] = tag_corners_g(o.edge_m)
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            obj, Zc[i], o.intrinsics.K, o.intrinsics.D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        n = int(n)
        if n:
            owner.extend([i] * n)
            rv.extend(np.asarray(rvecs, dtype=np.float64).reshape(n, 3))
            tv.extend(np.asarray(tvecs, dtype=np.float64).reshape(n, 3))
    if not owner:
        return [], []
    T_c_g = se3_exp_batch(np.column_stack([np.array(rv), np.zeros((len(rv), 3))]))
    T_c_g[:, :3, 3] = np.array(tv)
    T_o_c = np.array([obs[i].T_o_c for i in owner])
    T_g_t = invert(np.array([obs[i].T_t_g for i in owner]))
    return owner, list(T_o_c @ T_c_g @ T_g_t)


def _lm_compiled(b: _Batch, T0: np.ndarray, max_iterations: int, loops: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_lm` compiled per candidate (``tpods_vision.vision._pnp_kernels``: the same
    steps, sums and the 6 x 6 solve in another order, so equal to rounding). ``loops``:
    ``lm_batch_loops`` (the same steps without BLAS calls or allocations, ~2.8x faster;
    equal to ``lm_batch`` to rounding, ~3e-14 in T)."""
    from tpods_vision.vision._pnp_kernels import lm_batch, lm_batch_loops

    n = len(T0)
    T = np.empty((n, 4, 4))
    r = np.empty((n, 8))
    J = np.empty((n, 8, 6))
    Kc = np.array([b.K[0, 0], b.K[1, 1], b.K[0, 2], b.K[1, 2]], dtype=np.float64)
    D = np.zeros(5)
    d = np.asarray(b.D, dtype=np.float64).reshape(-1)
    D[:min(5, d.size)] = d[:5]
    (lm_batch_loops if loops else lm_batch)(np.ascontiguousarray(b.P, dtype=np.float64),
             np.ascontiguousarray(b.Z, dtype=np.float64),
             np.ascontiguousarray(b.T_c_o, dtype=np.float64),
             np.ascontiguousarray(T0, dtype=np.float64), Kc, D, int(max_iterations), T, r, J)
    return T, r, J


def warm_up_compiled() -> None:
    """Load (or compile) the compiled kernels (both LMs, IPPE, the candidates' finish)
    without solving anything (empty batches): their one-time cost outside a loop."""
    from tpods_vision.vision._pnp_kernels import (
        finish_batch,
        ippe_square_batch,
        lm_batch,
        lm_batch_loops,
    )

    finish_batch(np.zeros((0, 4, 4)), np.zeros((0, 8)), np.zeros((0, 8, 6)), 1.0,
                 np.zeros((0, 6, 6)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                 np.zeros(0, dtype=np.bool_))

    for f in (lm_batch, lm_batch_loops):
        f(np.zeros((0, 4, 3)), np.zeros((0, 4, 2)), np.zeros((0, 4, 4)),
          np.zeros((0, 4, 4)), np.zeros(4), np.zeros(5), 1, np.zeros((0, 4, 4)),
          np.zeros((0, 8)), np.zeros((0, 8, 6)))
    ippe_square_batch(np.zeros((0, 4, 2)), np.zeros(0), np.zeros(4), np.zeros(5),
                      np.zeros((0, 2, 3)), np.zeros((0, 2, 3)), np.zeros(0, dtype=np.bool_))


@dataclass(frozen=True)
class SingleTagSolutions:
    """Every tag's refined single-tag candidates as arrays (:func:`solve_single_arrays`):
    candidate rows, each tag's candidates contiguous and sorted by reprojection RMS
    (``start[i]:start[i + 1]`` are tag i's; a tag without any has none).

    Attributes
    ----------
    T_o_t : (C, 4, 4) target pose in the observer frame.
    cov6 : (C, 6, 6) right-perturbation covariance (omega, rho).
    planar : (C, 3) (x, y, psi); cov3 : (C, 3, 3) its covariance.
    rms : (C,) reprojection RMS [px].
    start : (n + 1,) int, first candidate row of each tag.
    """

    T_o_t: np.ndarray
    cov6: np.ndarray
    planar: np.ndarray
    cov3: np.ndarray
    rms: np.ndarray
    start: np.ndarray

    def count(self, i: int) -> int:
        return int(self.start[i + 1] - self.start[i])


def _ippe_compiled(Z: np.ndarray, edge: np.ndarray, K: np.ndarray, D: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``cv2.solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)`` of every tag compiled
    (``_pnp_kernels.ippe_square_batch``: OpenCV's undistortion and IPPE written out,
    the same bits; tests/test_pnp_ippe_compiled.py; OpenCV per tag where the kernel
    leaves it: no solution, or an angle near 0 or pi): rotation vectors (n, 2, 3),
    translations (n, 2, 3) of T_c_g, best first, and whether OpenCV finds them (n,)."""
    from tpods_vision.vision._pnp_kernels import ippe_square_batch

    n = len(Z)
    rv, tv = np.empty((n, 2, 3)), np.empty((n, 2, 3))
    ok = np.empty(n, dtype=np.bool_)
    Kc = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dtype=np.float64)
    Dd = np.zeros(5)
    d = np.asarray(D, dtype=np.float64).reshape(-1)
    Dd[:min(5, d.size)] = d[:5]
    ippe_square_batch(np.ascontiguousarray(Z, dtype=np.float64),
                      np.ascontiguousarray(edge, dtype=np.float64) / 2.0, Kc, Dd, rv, tv, ok)
    for i in np.flatnonzero(~ok):       # OpenCV itself (no solution, or angle ~ 0 / pi)
        m, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            tag_corners_g(float(edge[i])), np.ascontiguousarray(Z[i], dtype=np.float64)
            .reshape(4, 1, 2), K, D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if int(m) == 2:
            rv[i] = np.asarray(rvecs, dtype=np.float64).reshape(2, 3)
            tv[i] = np.asarray(tvecs, dtype=np.float64).reshape(2, 3)
            ok[i] = True
    return rv, tv, ok


def shoelace_area(Z: np.ndarray) -> np.ndarray:
    """Area (n,) [px^2] of each quadrilateral Z (n, 4, 2) (``pnp.ippe_pair``'s test)."""
    x, y = Z[..., 0], Z[..., 1]
    return 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=1) - y * np.roll(x, -1, axis=1),
                               axis=1))


def compiled_supported(cfg: PnpConfig) -> bool:
    """Whether :func:`solve_single_arrays` covers a PnP configuration (else
    ``solve_single`` one by one)."""
    return (cfg.distortion == "model" and cfg.covariance == "fixed"
            and not cfg.sigma_from_residuals and cfg.refine_single)


def solve_single_arrays(Z: np.ndarray, edge: np.ndarray, T_o_c: np.ndarray,
                        T_t_g: np.ndarray, K: np.ndarray, D: np.ndarray,
                        cfg: PnpConfig, lm_loops: bool = False
                        ) -> tuple[SingleTagSolutions, np.ndarray]:
    """:func:`solve_single_batch`'s compiled solve from arrays (no ``TagObservation``):
    corners Z (n, 4, 2) [px], tag edges (n,) [m], camera poses T_o_c (n, 4, 4), tag poses
    T_t_g (n, 4, 4), one camera model (K, D); ``compiled_supported(cfg)`` must hold.
    IPPE compiled (:func:`_ippe_compiled`, OpenCV's bits), then the operations of
    :func:`solve_single_batch` on the same arrays (the same bits as
    ``solve_single_batch(compiled=True)``; ``lm_loops``: the LM without BLAS and the
    covariances / planar poses compiled, :func:`_finish_compiled`, equal to rounding,
    see :func:`_lm_compiled`). Returns the solutions and a mask (n,) of the
    tags IPPE could not solve (degenerate: the caller's one-by-one path)."""
    n = len(Z)
    Z = np.asarray(Z, dtype=np.float64)
    rv, tv, ok = _ippe_compiled(Z, edge, K, D)
    fail = ~ok | (shoelace_area(Z) < MIN_TAG_AREA_PX2)
    owner = np.repeat(np.flatnonzero(~fail), 2)
    sel = np.flatnonzero(~fail)
    rvf, tvf = rv[sel].reshape(-1, 3), tv[sel].reshape(-1, 3)
    T_c_g = se3_exp_batch(np.column_stack([rvf, np.zeros((len(rvf), 3))]))
    T_c_g[:, :3, 3] = tvf
    T_o_c_k = np.asarray(T_o_c, dtype=np.float64)[owner]
    T0 = T_o_c_k @ T_c_g @ invert(np.asarray(T_t_g, dtype=np.float64)[owner])
    corners = _corners_of(np.asarray(edge, dtype=np.float64))                # (n, 4, 3)
    Tt = np.asarray(T_t_g, dtype=np.float64)
    P = (corners @ np.swapaxes(Tt[:, :3, :3], 1, 2) + Tt[:, None, :3, 3])[owner]
    b = _Batch(P, Z[owner], invert(T_o_c_k), K, D)
    T, r, J = _lm_compiled(b, T0, cfg.max_iterations, lm_loops)
    cov6, rms, pl, c3 = (_finish_compiled if lm_loops else _finish)(T, r, J, cfg)
    start = np.searchsorted(owner, np.arange(n + 1))
    order = np.arange(len(owner))
    for i in sel:                          # each tag's two candidates by RMS, stable
        a = start[i]
        if rms[a + 1] < rms[a]:
            order[a], order[a + 1] = a + 1, a
    return SingleTagSolutions(T[order], cov6[order], pl[order], c3[order], rms[order],
                              start), fail


def _corners_of(edge: np.ndarray) -> np.ndarray:
    """``tag_corners_g`` of each edge (n,) -> (n, 4, 3), the same values."""
    h = edge[:, None] / 2.0
    z = np.zeros_like(h)
    return np.stack([np.concatenate([-h, h, z], 1), np.concatenate([h, h, z], 1),
                     np.concatenate([h, -h, z], 1), np.concatenate([-h, -h, z], 1)], axis=1)


def _finish(T, r, J, cfg):
    """Covariances, RMS and planar poses of refined candidates (solve_single's)."""
    A = np.swapaxes(J, 1, 2) @ J
    try:
        cov6 = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        cov6 = np.linalg.pinv(A)
    cov6 = cfg.corner_sigma_px ** 2 * cov6
    cov6 = 0.5 * (cov6 + np.swapaxes(cov6, 1, 2))
    rms = np.sqrt(np.mean(r ** 2, axis=1) * 2.0)
    pl, c3 = _planar_batch(T, cov6)
    return cov6, rms, pl, c3


def _finish_compiled(T, r, J, cfg):
    """:func:`_finish` compiled (``_pnp_kernels.finish_batch``, equal to rounding; the
    candidates with a singular J^T J through :func:`_finish`)."""
    from tpods_vision.vision._pnp_kernels import finish_batch

    n = len(T)
    cov6, rms = np.empty((n, 6, 6)), np.empty(n)
    pl, c3 = np.empty((n, 3)), np.empty((n, 3, 3))
    ok = np.empty(n, dtype=np.bool_)
    finish_batch(np.ascontiguousarray(T), np.ascontiguousarray(r), np.ascontiguousarray(J),
                 float(cfg.corner_sigma_px) ** 2, cov6, rms, pl, c3, ok)
    if not ok.all():
        bad = np.flatnonzero(~ok)
        cov6[bad], rms[bad], pl[bad], c3[bad] = _finish(T[bad], r[bad], J[bad], cfg)
    return cov6, rms, pl, c3


def measurements_of(sol: SingleTagSolutions, t: float, targets: Sequence[int],
                    cameras: Sequence[str]) -> list[PoseMeasurement | None]:
    """The ``PoseMeasurement`` (kind "single") of each tag of ``sol`` (None for a tag
    without candidates)."""
    out: list[PoseMeasurement | None] = []
    for i in range(len(sol.start) - 1):
        a, e = int(sol.start[i]), int(sol.start[i + 1])
        if a == e:
            out.append(None)
            continue
        cands = tuple(PoseCandidate(T_o_t=sol.T_o_t[k], cov6=sol.cov6[k], planar=sol.planar[k],
                                    cov3=sol.cov3[k], reproj_rms_px=float(sol.rms[k]))
                      for k in range(a, e))
        out.append(PoseMeasurement(t=t, target=targets[i], kind="single", candidates=cands,
                                   n_tags=1, cameras=(cameras[i],)))
    return out


def solve_single_batch(obs: Sequence[TagObservation], cfg: PnpConfig | None = None,
                       t: float = 0.0, targets: Sequence[int] | None = None,
                       compiled: bool = False, compiled_ippe: bool = True
                       ) -> list[PoseMeasurement]:
    """``[solve_single(o, cfg, t, target) for o, target in zip(obs, targets)]``,
    batched (module docstring). ``compiled``: IPPE and the LM per candidate in numba
    (:func:`solve_single_arrays`: IPPE with OpenCV's bits, the LM equal to the numpy
    one to rounding) instead of OpenCV per tag and numpy over all candidates;
    ``compiled_ippe=False`` keeps OpenCV's IPPE per tag with the compiled LM (the same
    bits)."""
    cfg = cfg or PnpConfig()
    obs = list(obs)
    targets = list(targets) if targets is not None else [-1] * len(obs)
    if not obs:
        return []
    intr = obs[0].intrinsics
    if (cfg.distortion != "model" or cfg.covariance != "fixed" or cfg.sigma_from_residuals
            or not cfg.refine_single or any(o.intrinsics != intr for o in obs)):
        return [solve_single(o, cfg, t, tg) for o, tg in zip(obs, targets, strict=True)]
    if compiled and compiled_ippe:      # IPPE compiled too, from arrays (same bits)
        sol, fail = solve_single_arrays(
            np.array([o.corners_px for o in obs], dtype=np.float64),
            np.array([o.edge_m for o in obs], dtype=np.float64),
            np.array([o.T_o_c for o in obs]), np.array([o.T_t_g for o in obs]),
            intr.K, intr.D, cfg)
        ms = measurements_of(sol, t, targets, [o.camera for o in obs])
        return [solve_single(o, cfg, t, tg) if f else m
                for o, tg, f, m in zip(obs, targets, fail, ms, strict=True)]
    owner, T0 = _ippe_batch(obs)
    if not owner:
        return [solve_single(o, cfg, t, tg) for o, tg in zip(obs, targets, strict=True)]
    owner_a = np.array(owner)
    # per tag once, then per candidate (both of a tag's candidates share them)
    P = np.array([o.points_t for o in obs])[owner_a]
    Z = np.array([np.asarray(o.corners_px, dtype=np.float64) for o in obs])[owner_a]
    T_c_o = invert(np.array([obs[i].T_o_c for i in owner]))
    b = _Batch(P, Z, T_c_o, intr.K, intr.D)
    T, r, J = (_lm_compiled if compiled else _lm)(b, np.array(T0), cfg.max_iterations)
    cov6, rms, pl, c3 = _finish(T, r, J, cfg)
    out = []
    # owner is ascending (candidates appended tag by tag): each tag's candidates are a
    # contiguous run
    starts = np.searchsorted(owner_a, np.arange(len(obs) + 1))
    for i, o in enumerate(obs):
        ks = np.arange(starts[i], starts[i + 1])
        if len(ks) == 0:
            out.append(solve_single(o, cfg, t, targets[i]))
            continue
        ks = ks[np.argsort(rms[ks], kind="stable")]
        cands = tuple(PoseCandidate(T_o_t=T[k], cov6=cov6[k], planar=pl[k], cov3=c3[k],
                                    reproj_rms_px=float(rms[k])) for k in ks)
        out.append(PoseMeasurement(t=t, target=targets[i], kind="single", candidates=cands,
                                   n_tags=1, cameras=(o.camera,)))
    return out
