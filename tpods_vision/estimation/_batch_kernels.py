"""Compiled (numba, nogil, cached) propagation of :class:`~tpods_vision.estimation.batch.
BatchRelativeEKF`'s cv-model tracks: per row, its sub-steps of RK4 with the exact RK4
Jacobian, Van Loan's Q_d by the Taylor series with the row's own number of terms, and
P <- F P F^T + Q_d, as ``batch.rk4_step_batch`` / ``batch.van_loan_batch`` write them;
every product a plain loop, so the results equal the numpy path to rounding
(tests/test_estimation_compiled.py). Imported lazily.

Model (``estimation.model.f_cont`` of the cv model): x = (px, py, psi, vx, vy, r_o,
r_t), observer input u = (ax, ay, alpha), target acceleration ut held,

    px' = vx + r_o py,  py' = vy - r_o px,  psi' = r_t - r_o,
    vx' = (c ut_x - s ut_y) - u_x + r_o vy,  vy' = (s ut_x + c ut_y) - u_y - r_o vx,
    r_o' = u_alpha,  r_t' = ut_alpha   (c, s = cos psi, sin psi).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _f(x, u, ut, out):
    c, s = math.cos(x[2]), math.sin(x[2])
    out[0] = x[3] + x[5] * x[1]
    out[1] = x[4] - x[5] * x[0]
    out[2] = x[6] - x[5]
    out[3] = (c * ut[0] - s * ut[1]) - u[0] + x[5] * x[4]
    out[4] = (s * ut[0] + c * ut[1]) - u[1] - x[5] * x[3]
    out[5] = u[2]
    out[6] = ut[2]


@njit(cache=True, nogil=True)
def _jac(x, ut, A):
    c, s = math.cos(x[2]), math.sin(x[2])
    for i in range(7):
        for j in range(7):
            A[i, j] = 0.0
    ro = x[5]
    A[0, 1], A[0, 3], A[0, 5] = ro, 1.0, x[1]
    A[1, 0], A[1, 4], A[1, 5] = -ro, 1.0, -x[0]
    A[2, 5], A[2, 6] = -1.0, 1.0
    A[3, 2] = -s * ut[0] - c * ut[1]
    A[4, 2] = c * ut[0] - s * ut[1]
    A[3, 4], A[3, 5] = ro, x[4]
    A[4, 3], A[4, 5] = -ro, -x[3]


@njit(cache=True, nogil=True)
def _mm(A, B, out):
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += A[i, k] * B[k, j]
            out[i, j] = s


@njit(cache=True, nogil=True)
def _jac_times(Aj, Kp, hf, out, tmp):
    """out = Aj (I + hf Kp)."""
    n = Aj.shape[0]
    for i in range(n):
        for j in range(n):
            tmp[i, j] = (1.0 if i == j else 0.0) + hf * Kp[i, j]
    _mm(Aj, tmp, out)


@njit(cache=True, nogil=True)
def propagate_rows(x, P, rows, u, ut, h, nsub, Qc, done):
    """Advance rows ``rows`` of x (T, 7) and P (T, 7, 7) in place by nsub[k] sub-steps
    of h[k] each with inputs u (K, 3), ut (K, 3); the psi entry wrapped to (-pi, pi].
    A sub-step whose Van Loan block norm exceeds 0.5 (the numpy path's ``expm`` case) is
    not taken: the row stops there; done[k] is the number of sub-steps taken (the
    caller finishes the rest)."""
    n = 7
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    xt = np.empty(n)
    K1 = np.empty((n, n))
    K2 = np.empty((n, n))
    K3 = np.empty((n, n))
    K4 = np.empty((n, n))
    Aj = np.empty((n, n))
    tmp = np.empty((n, n))
    F = np.empty((n, n))
    Qk = np.empty((n, n))
    AQ = np.empty((n, n))
    acc = np.empty((n, n))
    FP = np.empty((n, n))
    absQ = np.zeros(n)
    for j in range(n):
        s = 0.0
        for i in range(n):
            s += abs(Qc[i, j])
        absQ[j] = s
    for k in range(rows.shape[0]):
        r = rows[k]
        hk = h[k]
        for _sub in range(nsub[k]):
            xr = x[r]
            # RK4 and its Jacobian (rk4_step_batch)
            _f(xr, u[k], ut[k], k1)
            _jac(xr, ut[k], K1)
            for i in range(n):
                xt[i] = xr[i] + 0.5 * hk * k1[i]
            _f(xt, u[k], ut[k], k2)
            _jac(xt, ut[k], Aj)
            _jac_times(Aj, K1, 0.5 * hk, K2, tmp)
            for i in range(n):
                xt[i] = xr[i] + 0.5 * hk * k2[i]
            _f(xt, u[k], ut[k], k3)
            _jac(xt, ut[k], Aj)
            _jac_times(Aj, K2, 0.5 * hk, K3, tmp)
            for i in range(n):
                xt[i] = xr[i] + hk * k3[i]
            _f(xt, u[k], ut[k], k4)
            _jac(xt, ut[k], Aj)
            _jac_times(Aj, K3, hk, K4, tmp)
            # Van Loan (van_loan_batch) with A = K1 (the Jacobian at x)
            nrm = 0.0
            for j in range(n):
                cl = 0.0
                cr = 0.0
                for i in range(n):
                    cl += abs(K1[i, j])
                    cr += abs(K1[j, i])
                nrm = max(nrm, cl * hk, (absQ[j] + cr) * hk)
            if nrm > 0.5:
                break
            terms = 1
            bound = nrm
            for m in range(1, 12):
                if not bound * nrm / (m + 1) > 1e-17:
                    break
                terms += 1
                bound = bound * nrm / (m + 1)
            coef = hk
            for i in range(n):
                for j in range(n):
                    Qk[i, j] = Qc[i, j]
                    acc[i, j] = Qc[i, j] * coef
            for m in range(1, terms + 1):
                _mm(K1, Qk, AQ)
                for i in range(n):
                    for j in range(n):
                        Qk[i, j] = AQ[i, j] + AQ[j, i]
                coef = coef * hk / (m + 1)
                for i in range(n):
                    for j in range(n):
                        acc[i, j] = acc[i, j] + Qk[i, j] * coef
            # x, F, P
            for i in range(n):
                xr[i] = xr[i] + (hk / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            psi = xr[2]
            xr[2] = (psi + math.pi) % (2.0 * math.pi) - math.pi
            for i in range(n):
                for j in range(n):
                    F[i, j] = (1.0 if i == j else 0.0) + (hk / 6.0) * (
                        K1[i, j] + 2.0 * K2[i, j] + 2.0 * K3[i, j] + K4[i, j])
            _mm(F, P[r], FP)
            for i in range(n):
                for j in range(n):
                    s = 0.0
                    for q in range(n):
                        s += FP[i, q] * F[j, q]
                    P[r, i, j] = s + 0.5 * (acc[i, j] + acc[j, i])
            done[k] += 1


@njit(cache=True, nogil=True)
def _inv3(A, out):
    """3 x 3 inverse by the adjugate; False if singular."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    if det == 0.0 or not math.isfinite(det):
        return False
    out[0, 0] = c00 / det
    out[1, 0] = c01 / det
    out[2, 0] = c02 / det
    out[0, 1] = (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) / det
    out[1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) / det
    out[2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) / det
    out[0, 2] = (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) / det
    out[1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) / det
    out[2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) / det
    return True


@njit(cache=True, nogil=True)
def pose_update_rows(x, P, y_st, S_st, rows, Z, R, have, gate, d2_out, best_out, acc_out):
    """``BatchRelativeEKF._update_pose_arrays``'s numbers per row: for each candidate
    the wrapped innovation y = z - x[:3] and d2 = y^T (P[:3, :3] + R)^-1 y; the nearest
    (first of equal distances); gated when d2 > ``gate``; else the update
    K = P H^T S^-1, x += K y (psi wrapped), Joseph P = (I - K H) P (I - K H)^T + K R K^T
    symmetrised, y and S stored. Writes d2_out, best_out, acc_out (K,); False where a
    3 x 3 system is singular (the caller's numpy path; nothing written for that row)."""
    n = 7
    S = np.empty((3, 3))
    Si = np.empty((3, 3))
    Kg = np.empty((n, 3))
    IKH = np.empty((n, n))
    T1 = np.empty((n, n))
    KR = np.empty((n, 3))
    yv = np.empty(3)
    Pn = np.empty((n, n))
    for k in range(rows.shape[0]):
        r = rows[k]
        best = -1
        d2b = np.inf
        ok = True
        for c in range(Z.shape[1]):
            if not have[k, c]:
                continue
            for i in range(3):
                for j in range(3):
                    S[i, j] = P[r, i, j] + R[k, c, i, j]
                yv[i] = Z[k, c, i] - x[r, i]
            yv[2] = (yv[2] + math.pi) % (2.0 * math.pi) - math.pi
            if not _inv3(S, Si):
                ok = False
                break
            d2 = 0.0
            for i in range(3):
                s = 0.0
                for j in range(3):
                    s += Si[i, j] * yv[j]
                d2 += yv[i] * s
            if best < 0 or d2 < d2b:
                best, d2b = c, d2
        if not ok:
            acc_out[k] = False
            best_out[k] = -1
            continue
        d2_out[k] = d2b
        best_out[k] = best
        if not d2b <= gate:
            acc_out[k] = False
            continue
        acc_out[k] = True
        for i in range(3):
            for j in range(3):
                S[i, j] = P[r, i, j] + R[k, best, i, j]
            yv[i] = Z[k, best, i] - x[r, i]
        yv[2] = (yv[2] + math.pi) % (2.0 * math.pi) - math.pi
        _inv3(S, Si)
        for i in range(n):
            for j in range(3):
                s = 0.0
                for q in range(3):
                    s += P[r, i, q] * Si[q, j]
                Kg[i, j] = s
        for i in range(n):
            s = 0.0
            for j in range(3):
                s += Kg[i, j] * yv[j]
            x[r, i] = x[r, i] + s
        x[r, 2] = (x[r, 2] + math.pi) % (2.0 * math.pi) - math.pi
        for i in range(n):
            for j in range(n):
                IKH[i, j] = (1.0 if i == j else 0.0) - (Kg[i, j] if j < 3 else 0.0)
        for i in range(n):
            for j in range(n):
                s = 0.0
                for q in range(n):
                    s += IKH[i, q] * P[r, q, j]
                T1[i, j] = s
            for j in range(3):
                s = 0.0
                for q in range(3):
                    s += Kg[i, q] * R[k, best, q, j]
                KR[i, j] = s
        for i in range(n):
            for j in range(n):
                s = 0.0
                for q in range(n):
                    s += T1[i, q] * IKH[j, q]
                s2 = 0.0
                for q in range(3):
                    s2 += KR[i, q] * Kg[j, q]
                Pn[i, j] = s + s2
        for i in range(n):
            for j in range(n):
                P[r, i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
        for i in range(3):
            y_st[r, i] = yv[i]
            for j in range(3):
                S_st[r, i, j] = S[i, j]
