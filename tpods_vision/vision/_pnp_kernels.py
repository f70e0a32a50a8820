"""Compiled (numba, nogil, cached) Levenberg-Marquardt of
:func:`tpods_vision.vision.pnp_batch.solve_single_batch`: the steps of
``pnp_batch._lm`` (itself ``pnp.refine``'s) per candidate, with OpenCV's projection
model and its Jacobian as ``pnp_batch.project_batch`` writes them, the SE(3)
exponential of ``pnp_batch.se3_exp_batch``, and the damped 6 x 6 system solved by
Gaussian elimination with partial pivoting (LAPACK's ``gesv`` algorithm: a singular
system gives no step, as the numpy path's ``LinAlgError`` fallback). Imported lazily.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _se3_exp(d, out):
    w0, w1, w2 = d[0], d[1], d[2]
    th = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    W = np.zeros((3, 3))
    W[0, 1], W[0, 2], W[1, 2] = -w2, w1, -w0
    W[1, 0], W[2, 0], W[2, 1] = w2, -w1, w0
    W2 = W @ W
    small = th < 1e-8
    ths = 1.0 if small else th
    a = 1.0 if small else math.sin(ths) / ths
    b = 0.5 if small else (1.0 - math.cos(ths)) / ths ** 2
    c = 0.0 if small else (ths - math.sin(ths)) / ths ** 3
    V = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            e = 1.0 if i == j else 0.0
            out[i, j] = e + a * W[i, j] + b * W2[i, j]
            V[i, j] = e + 0.5 * W[i, j] if small else e + b * W[i, j] + c * W2[i, j]
    for i in range(3):
        out[i, 3] = V[i, 0] * d[3] + V[i, 1] * d[4] + V[i, 2] * d[5]
        out[3, i] = 0.0
    out[3, 3] = 1.0


@njit(cache=True, nogil=True)
def _residuals(T_c_o, T_o_t, P, Z, Kc, D, r, J, jac):
    """Residuals (8,) and (if jac) J (8, 6) of one candidate (pnp_batch._Batch)."""
    T = T_c_o @ T_o_t
    fx, fy, cx, cy = Kc[0], Kc[1], Kc[2], Kc[3]
    k1, k2, p1, p2, k3 = D[0], D[1], D[2], D[3], D[4]
    for q in range(4):
        pc = np.zeros(3)
        for i in range(3):
            pc[i] = P[q, 0] * T[i, 0] + P[q, 1] * T[i, 1] + P[q, 2] * T[i, 2] + T[i, 3]
        pc[2] = max(pc[2], 1e-6)
        iz = 1.0 / pc[2]
        x, y = pc[0] * iz, pc[1] * iz
        x2, y2, xy = x * x, y * y, x * y
        r2 = x2 + y2
        f = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * f + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x2)
        yd = y * f + p1 * (r2 + 2.0 * y2) + 2.0 * p2 * xy
        r[2 * q] = (fx * xd + cx) - Z[q, 0]
        r[2 * q + 1] = (fy * yd + cy) - Z[q, 1]
        if jac:
            g = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)
            dxd_dx = f + g * x2 + 2.0 * p1 * y + 6.0 * p2 * x
            dxd_dy = g * xy + 2.0 * p1 * x + 2.0 * p2 * y
            dyd_dx = g * xy + 2.0 * p1 * x + 2.0 * p2 * y
            dyd_dy = f + g * y2 + 6.0 * p1 * y + 2.0 * p2 * x
            Jp = np.empty((2, 3))
            Jp[0, 0] = fx * dxd_dx * iz
            Jp[0, 1] = fx * dxd_dy * iz
            Jp[0, 2] = -fx * (dxd_dx * x + dxd_dy * y) * iz
            Jp[1, 0] = fy * dyd_dx * iz
            Jp[1, 1] = fy * dyd_dy * iz
            Jp[1, 2] = -fy * (dyd_dx * x + dyd_dy * y) * iz
            px, py, pz = P[q, 0], P[q, 1], P[q, 2]
            for row in range(2):
                ax = Jp[row, 0] * T[0, 0] + Jp[row, 1] * T[1, 0] + Jp[row, 2] * T[2, 0]
                ay = Jp[row, 0] * T[0, 1] + Jp[row, 1] * T[1, 1] + Jp[row, 2] * T[2, 1]
                az = Jp[row, 0] * T[0, 2] + Jp[row, 1] * T[1, 2] + Jp[row, 2] * T[2, 2]
                k = 2 * q + row
                J[k, 0] = py * az - pz * ay
                J[k, 1] = pz * ax - px * az
                J[k, 2] = px * ay - py * ax
                J[k, 3], J[k, 4], J[k, 5] = ax, ay, az


@njit(cache=True, nogil=True)
def _solve6(M, b, x):
    """x = M^-1 b by Gaussian elimination with partial pivoting; False if singular."""
    n = 6
    A = M.copy()
    y = b.copy()
    for c in range(n):
        p = c
        best = abs(A[c, c])
        for i in range(c + 1, n):
            if abs(A[i, c]) > best:
                best, p = abs(A[i, c]), i
        if best == 0.0:
            return False
        if p != c:
            for j in range(n):
                A[c, j], A[p, j] = A[p, j], A[c, j]
            y[c], y[p] = y[p], y[c]
        for i in range(c + 1, n):
            m = A[i, c] / A[c, c]
            for j in range(c, n):
                A[i, j] -= m * A[c, j]
            y[i] -= m * y[c]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for j in range(i + 1, n):
            s -= A[i, j] * x[j]
        x[i] = s / A[i, i]
    return True


@njit(cache=True, nogil=True)
def lm_batch(P, Z, T_c_o, T0, Kc, D, max_iterations, T_out, r_out, J_out):
    """pnp_batch._lm per candidate: P (K, 4, 3), Z (K, 4, 2), T_c_o (K, 4, 4), start
    T0 (K, 4, 4); writes T (K, 4, 4), r (K, 8), J (K, 8, 6)."""
    n = P.shape[0]
    Tn = np.empty((4, 4))
    E = np.empty((4, 4))
    rn = np.empty(8)
    Jd = np.empty((8, 6))
    step = np.empty(6)
    mg = np.empty(6)
    for c in range(n):
        T = T0[c].copy()
        r = r_out[c]
        J = J_out[c]
        _residuals(T_c_o[c], T, P[c], Z[c], Kc, D, r, J, True)
        cost = 0.0
        for i in range(8):
            cost += r[i] * r[i]
        lam = 1e-3
        for _ in range(max_iterations):
            A = J.T @ J
            g = J.T @ r
            improved = False
            converged = False
            for _try in range(10):
                M = A.copy()
                for j in range(6):
                    M[j, j] = A[j, j] + lam * (A[j, j] + 1e-12)
                    mg[j] = -g[j]
                ok = _solve6(M, mg, step)
                if ok:
                    for j in range(6):
                        if not math.isfinite(step[j]):
                            ok = False
                if ok:
                    _se3_exp(step, E)
                else:
                    _se3_exp(np.zeros(6), E)
                Tn[:, :] = T @ E
                _residuals(T_c_o[c], Tn, P[c], Z[c], Kc, D, rn, Jd, False)
                c_new = 0.0
                for i in range(8):
                    c_new += rn[i] * rn[i]
                if ok and c_new < cost:
                    nrm = 0.0
                    for j in range(6):
                        nrm += step[j] * step[j]
                    converged = (cost - c_new < 1e-6 * cost) or (math.sqrt(nrm) < 1e-9)
                    T[:, :] = Tn
                    cost = c_new
                    _residuals(T_c_o[c], T, P[c], Z[c], Kc, D, r, J, True)
                    lam = max(lam / 10, 1e-9)
                    improved = True
                    break
                lam *= 10
            if (not improved) or converged:
                break
        T_out[c] = T
