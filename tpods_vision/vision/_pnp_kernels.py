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
    """Residuals (8,) and (if jac) J (8, 6) of one candidate (pnp_batch._Batch); T_c_o
    T_o_t through BLAS."""
    _residuals_of_T(T_c_o @ T_o_t, P, Z, Kc, D, r, J, jac)


@njit(cache=True, nogil=True)
def _solve6(M, b, x):
    """x = M^-1 b by Gaussian elimination with partial pivoting; False if singular."""
    return _solve6_inplace(M.copy(), b.copy(), x)


@njit(cache=True, nogil=True)
def lm_batch(P, Z, T_c_o, T0, Kc, D, max_iterations, T_out, r_out, J_out):
    """pnp_batch._lm per candidate: P (K, 4, 3), Z (K, 4, 2), T_c_o (K, 4, 4), start
    T0 (K, 4, 4); writes T (K, 4, 4), r (K, 8), J (K, 8, 6). Products through BLAS."""
    _lm(P, Z, T_c_o, T0, Kc, D, max_iterations, T_out, r_out, J_out, False)


@njit(cache=True, nogil=True)
def _undistort4(Z, Kc, D, out):
    """``cv2.undistortPoints(Z, K, D)`` of 4 points (OpenCV's default criteria: 5 fixed
    iterations of ``x <- (x0 - delta(x)) / (1 + k1 r^2 + k2 r^4 + k3 r^6)``, the
    normalised start ``x0 = (u - cx) / fx``; a negative inverse factor stops at x0)."""
    fx, fy, cx, cy = Kc[0], Kc[1], Kc[2], Kc[3]
    ifx, ify = 1.0 / fx, 1.0 / fy
    k0, k1, k2, k3, k4 = D[0], D[1], D[2], D[3], D[4]
    for q in range(4):
        x = (Z[q, 0] - cx) * ifx
        y = (Z[q, 1] - cy) * ify
        x0, y0 = x, y
        for _ in range(5):
            r2 = x * x + y * y
            icdist = 1.0 / (1.0 + ((k4 * r2 + k1) * r2 + k0) * r2)
            if icdist < 0.0:
                x, y = x0, y0
                break
            dx = 2.0 * k2 * x * y + k3 * (r2 + 2.0 * x * x)
            dy = k2 * (r2 + 2.0 * y * y) + 2.0 * k3 * x * y
            x = (x0 - dx) * icdist
            y = (y0 - dy) * icdist
        out[q, 0] = x
        out[q, 1] = y


@njit(cache=True, nogil=True)
def _ippe_square(u, half, R_out, t_out, err_out):
    """OpenCV's IPPE_SQUARE (``IPPE::PoseSolver::solveSquare``, Collins and Bartoli
    2014) on normalised points u (4, 2) of the square with corners (-h, h), (h, h),
    (h, -h), (-h, -h) (h = ``half``): the closed-form homography of the square, its
    Jacobian J at the centre and the centre's image v, the two rotations from the 2 x 2
    problem, each one's least-squares translation, and their float32 reprojection RMS
    in normalised coordinates (OpenCV's ``evalReprojError``). Writes R_out (2, 3, 3),
    t_out (2, 3), err_out (2,) unsorted (a, b); False where OpenCV raises (zero
    determinant, gamma ~ 0)."""
    p1x, p1y = -u[0, 0], -u[0, 1]
    p2x, p2y = -u[1, 0], -u[1, 1]
    p3x, p3y = -u[2, 0], -u[2, 1]
    p4x, p4y = -u[3, 0], -u[3, 1]
    det = half * (p1x * p2y - p2x * p1y - p1x * p4y + p2x * p3y - p3x * p2y + p4x * p1y
                  + p3x * p4y - p4x * p3y)
    if abs(det) < 1e-9:
        return False
    di = -1.0 / det
    H00 = di * (p1x * p3x * p2y - p2x * p3x * p1y - p1x * p4x * p2y + p2x * p4x * p1y
                - p1x * p3x * p4y + p1x * p4x * p3y + p2x * p3x * p4y - p2x * p4x * p3y)
    H01 = di * (p1x * p2x * p3y - p1x * p3x * p2y - p1x * p2x * p4y + p2x * p4x * p1y
                + p1x * p3x * p4y - p3x * p4x * p1y - p2x * p4x * p3y + p3x * p4x * p2y)
    H02 = di * half * (p1x * p2x * p3y - p2x * p3x * p1y - p1x * p2x * p4y + p1x * p4x * p2y
                       - p1x * p4x * p3y + p3x * p4x * p1y + p2x * p3x * p4y - p3x * p4x * p2y)
    H10 = di * (p1x * p2y * p3y - p2x * p1y * p3y - p1x * p2y * p4y + p2x * p1y * p4y
                - p3x * p1y * p4y + p4x * p1y * p3y + p3x * p2y * p4y - p4x * p2y * p3y)
    H11 = di * (p2x * p1y * p3y - p3x * p1y * p2y - p1x * p2y * p4y + p4x * p1y * p2y
                + p1x * p3y * p4y - p4x * p1y * p3y - p2x * p3y * p4y + p3x * p2y * p4y)
    H12 = di * half * (p1x * p2y * p3y - p3x * p1y * p2y - p2x * p1y * p4y + p4x * p1y * p2y
                       - p1x * p3y * p4y + p3x * p1y * p4y + p2x * p3y * p4y - p4x * p2y * p3y)
    H20 = -di * (p1x * p3y - p3x * p1y - p1x * p4y - p2x * p3y + p3x * p2y + p4x * p1y
                 + p2x * p4y - p4x * p2y)
    H21 = di * (p1x * p2y - p2x * p1y - p1x * p3y + p3x * p1y + p2x * p4y - p4x * p2y
                - p3x * p4y + p4x * p3y)
    j00 = H00 - H20 * H02
    j01 = H01 - H21 * H02
    j10 = H10 - H20 * H12
    j11 = H11 - H21 * H12
    p, q = H02, H12
    # rotateVec2ZAxis((p, q, 1)), transposed
    nrm = math.sqrt(p * p + q * q + 1.0)
    ax, ay, az = p / nrm, q / nrm, 1.0 / nrm
    Ra = np.zeros((3, 3))
    if abs(1.0 + az) < 1.1920928955078125e-07:
        Ra[0, 0], Ra[1, 1], Ra[2, 2] = 1.0, 1.0, -1.0
    else:
        d = 1.0 / (1.0 + az)
        ax2, ay2, axay = ax * ax, ay * ay, ax * ay
        Ra[0, 0], Ra[0, 1], Ra[0, 2] = -ax2 * d + 1.0, -axay * d, -ax
        Ra[1, 0], Ra[1, 1], Ra[1, 2] = -axay * d, -ay2 * d + 1.0, -ay
        Ra[2, 0], Ra[2, 1], Ra[2, 2] = ax, ay, 1.0 - (ax2 + ay2) * d
    rv00, rv01, rv02 = Ra[0, 0], Ra[1, 0], Ra[2, 0]
    rv10, rv11, rv12 = Ra[0, 1], Ra[1, 1], Ra[2, 1]
    rv20, rv21, rv22 = Ra[0, 2], Ra[1, 2], Ra[2, 2]
    b00 = rv00 - p * rv20
    b01 = rv01 - p * rv21
    b10 = rv10 - q * rv20
    b11 = rv11 - q * rv21
    dtinv = 1.0 / (b00 * b11 - b01 * b10)
    binv00, binv01 = dtinv * b11, -dtinv * b01
    binv10, binv11 = -dtinv * b10, dtinv * b00
    a00 = binv00 * j00 + binv01 * j10
    a01 = binv00 * j01 + binv01 * j11
    a10 = binv10 * j00 + binv11 * j10
    a11 = binv10 * j01 + binv11 * j11
    ata00 = a00 * a00 + a01 * a01
    ata01 = a00 * a10 + a01 * a11
    ata11 = a10 * a10 + a11 * a11
    gamma2 = 0.5 * (ata00 + ata11 + math.sqrt((ata00 - ata11) * (ata00 - ata11)
                                              + 4.0 * ata01 * ata01))
    if not gamma2 >= 0.0:
        return False
    gamma = math.sqrt(gamma2)
    if abs(gamma) < 1.1920928955078125e-07:
        return False
    r00, r01, r10, r11 = a00 / gamma, a01 / gamma, a10 / gamma, a11 / gamma
    b0 = math.sqrt(-r00 * r00 - r10 * r10 + 1.0)
    b1 = math.sqrt(-r01 * r01 - r11 * r11 + 1.0)
    sp = -r00 * r01 - r10 * r11
    if sp < 0:
        b1 = -b1
    if not (math.isfinite(b0) and math.isfinite(b1)):
        return False
    rv = ((rv00, rv01, rv02), (rv10, rv11, rv12), (rv20, rv21, rv22))
    for s in range(2):
        sg = 1.0 if s == 0 else -1.0
        for i in range(3):
            v0, v1, v2 = rv[i]
            R_out[s, i, 0] = r00 * v0 + r10 * v1 + (sg * b0) * v2
            R_out[s, i, 1] = r01 * v0 + r11 * v1 + (sg * b1) * v2
            if s == 0:
                R_out[s, i, 2] = (b1 * r10 - b0 * r11) * v0 + (b0 * r01 - b1 * r00) * v1 \
                    + (r00 * r11 - r01 * r10) * v2
            else:
                R_out[s, i, 2] = (b0 * r11 - b1 * r10) * v0 + (b1 * r00 - b0 * r01) * v1 \
                    + (r00 * r11 - r01 * r10) * v2
    # translations (computeTranslation) and reprojection errors (evalReprojError)
    ox = (-half, half, half, -half)
    oy = (half, half, -half, -half)
    for s in range(2):
        R = R_out[s]
        A02 = 0.0
        A12 = 0.0
        A22 = 0.0
        B0 = 0.0
        B1 = 0.0
        B2 = 0.0
        for i in range(4):
            rx = R[0, 0] * ox[i] + R[0, 1] * oy[i]
            ry = R[1, 0] * ox[i] + R[1, 1] * oy[i]
            rz = R[2, 0] * ox[i] + R[2, 1] * oy[i]
            a2 = -u[i, 0]
            b2 = -u[i, 1]
            A02 = A02 + a2
            A12 = A12 + b2
            A22 = A22 + a2 * a2 + b2 * b2
            bx = -a2 * rz - rx
            by = -b2 * rz - ry
            B0 = B0 + bx
            B1 = B1 + by
            B2 = B2 + a2 * bx + b2 * by
        A00 = 4.0
        A11 = 4.0
        A20, A21 = A02, A12
        dinv = 1.0 / (A00 * A11 * A22 - A00 * A12 * A21 - A02 * A11 * A20)
        S00 = A11 * A22 - A12 * A21
        S01 = A02 * A21
        S02 = -A02 * A11
        S10 = A12 * A20
        S11 = A00 * A22 - A02 * A20
        S12 = -A00 * A12
        S20 = -A11 * A20
        S21 = -A00 * A21
        S22 = A00 * A11
        t0 = dinv * (S00 * B0 + S01 * B1 + S02 * B2)
        t1 = dinv * (S10 * B0 + S11 * B1 + S12 * B2)
        t2 = dinv * (S20 * B0 + S21 * B1 + S22 * B2)
        t_out[s, 0], t_out[s, 1], t_out[s, 2] = t0, t1, t2
        err = np.float32(0.0)
        for i in range(4):
            X = R[0, 0] * ox[i] + R[0, 1] * oy[i] + t0
            Y = R[1, 0] * ox[i] + R[1, 1] * oy[i] + t1
            Zc = R[2, 0] * ox[i] + R[2, 1] * oy[i] + t2
            iz = 1.0 / Zc if Zc != 0.0 else 1.0
            dx = np.float32(X * iz - u[i, 0])
            dy = np.float32(Y * iz - u[i, 1])
            err = np.float32(err + np.float32(dx * dx + dy * dy))
        err_out[s] = math.sqrt(np.float32(err / np.float32(8.0)))
    return True


@njit(cache=True, nogil=True)
def _rot2vec(R, out):
    """OpenCV's ``IPPE::PoseSolver::rot2vec``: the rotation vector of R from its trace
    (w = acos((tr R - 1) / 2), r = w / (2 sin w) (R32 - R23, R13 - R31, R21 - R12); zero
    below float32 epsilon)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    w = math.acos((tr - 1.0) / 2.0)
    d = 1.0 / (2.0 * math.sin(w)) * w
    if w < 1.1920928955078125e-07:
        out[0] = out[1] = out[2] = 0.0
    else:
        out[0] = d * (R[2, 1] - R[1, 2])
        out[1] = d * (R[0, 2] - R[2, 0])
        out[2] = d * (R[1, 0] - R[0, 1])


@njit(cache=True, nogil=True)
def ippe_square_batch(Z, half, Kc, D, rv_out, t_out, ok_out):
    """Both IPPE_SQUARE solutions of each tag, as ``cv2.solvePnPGeneric(...,
    SOLVEPNP_IPPE_SQUARE)`` returns them (undistorted corners, :func:`_ippe_square`,
    the lower reprojection error first, rotation vectors by :func:`_rot2vec`): Z
    (n, 4, 2) pixel corners, half (n,) half edges [m]; writes rv_out (n, 2, 3) and
    t_out (n, 2, 3) of T_c_g, ok_out (n,): False where OpenCV finds no solution, and
    where a rotation angle is within 1e-4 rad of 0 or pi (there OpenCV 5's rotation
    vector differs from the trace formula, measured: every mismatch on 6000 tags near
    pi was within 1e-5; the caller asks OpenCV for those tags)."""
    u = np.empty((4, 2))
    R = np.empty((2, 3, 3))
    t = np.empty((2, 3))
    err = np.empty(2)
    for k in range(Z.shape[0]):
        _undistort4(Z[k], Kc, D, u)
        ok = _ippe_square(u, half[k], R, t, err)
        ok_out[k] = ok
        if not ok:
            continue
        # cv2.solvePnPGeneric: solveSquare puts a first iff err_a < err_b, then swaps
        # unless err_1 < err_2: b first iff err_b < err_a
        first = 1 if err[1] < err[0] else 0
        for s in range(2):
            src = first if s == 0 else 1 - first
            _rot2vec(R[src], rv_out[k, s])
            t_out[k, s] = t[src]
            w = math.acos(min(1.0, max(-1.0, (R[src, 0, 0] + R[src, 1, 1] + R[src, 2, 2]
                                               - 1.0) / 2.0)))
            if w < 1e-4 or math.pi - w < 1e-4:
                ok_out[k] = False         # OpenCV's rotation vector: its own branch


# ---------------------------------------------------------------------------------------
# The same LM without BLAS calls or allocations in the loop (``lm_batch_loops``): every
# product a plain loop in index order, scratch arrays allocated once per call. The steps
# and tests are lm_batch's; the products' summation order differs from BLAS's, so the
# results equal lm_batch's to rounding (tests/test_pnp_batch_compiled.py).


@njit(cache=True, nogil=True)
def _mul44(A, B, out):
    for i in range(4):
        for j in range(4):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j] \
                + A[i, 3] * B[3, j]


@njit(cache=True, nogil=True)
def _se3_exp_loops(d, out):
    """:func:`_se3_exp` with the 3 x 3 products written out."""
    w0, w1, w2 = d[0], d[1], d[2]
    th = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    # W = [[0, -w2, w1], [w2, 0, -w0], [-w1, w0, 0]], W2 = W W
    W00, W01, W02 = 0.0, -w2, w1
    W10, W11, W12 = w2, 0.0, -w0
    W20, W21, W22 = -w1, w0, 0.0
    W = ((W00, W01, W02), (W10, W11, W12), (W20, W21, W22))
    small = th < 1e-8
    ths = 1.0 if small else th
    a = 1.0 if small else math.sin(ths) / ths
    b = 0.5 if small else (1.0 - math.cos(ths)) / ths ** 2
    c = 0.0 if small else (ths - math.sin(ths)) / ths ** 3
    for i in range(3):
        Wi = W[i]
        for j in range(3):
            w2ij = Wi[0] * W[0][j] + Wi[1] * W[1][j] + Wi[2] * W[2][j]
            e = 1.0 if i == j else 0.0
            out[i, j] = e + a * Wi[j] + b * w2ij
    for i in range(3):
        Wi = W[i]
        acc = 0.0
        for j in range(3):
            w2ij = Wi[0] * W[0][j] + Wi[1] * W[1][j] + Wi[2] * W[2][j]
            e = 1.0 if i == j else 0.0
            v = e + 0.5 * Wi[j] if small else e + b * Wi[j] + c * w2ij
            acc += v * d[3 + j]
        out[i, 3] = acc
        out[3, i] = 0.0
    out[3, 3] = 1.0


@njit(cache=True, nogil=True)
def _residuals_loops(T_c_o, T_o_t, P, Z, Kc, D, r, J, jac, T):
    """:func:`_residuals` with T = T_c_o T_o_t as loops in the scratch ``T``."""
    _mul44(T_c_o, T_o_t, T)
    _residuals_of_T(T, P, Z, Kc, D, r, J, jac)


@njit(cache=True, nogil=True)
def _residuals_of_T(T, P, Z, Kc, D, r, J, jac):
    """Residuals (8,) and (if jac) J (8, 6) of one candidate with T = T_c_t: OpenCV's
    projection of the corners P (4, 3) against Z (4, 2) and d r / d (omega, rho) of the
    right perturbation, without allocation."""
    fx, fy, cx, cy = Kc[0], Kc[1], Kc[2], Kc[3]
    k1, k2, p1, p2, k3 = D[0], D[1], D[2], D[3], D[4]
    for q in range(4):
        px, py, pz = P[q, 0], P[q, 1], P[q, 2]
        X = px * T[0, 0] + py * T[0, 1] + pz * T[0, 2] + T[0, 3]
        Y = px * T[1, 0] + py * T[1, 1] + pz * T[1, 2] + T[1, 3]
        Zc = max(px * T[2, 0] + py * T[2, 1] + pz * T[2, 2] + T[2, 3], 1e-6)
        iz = 1.0 / Zc
        x, y = X * iz, Y * iz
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
            for row in range(2):
                if row == 0:
                    j0 = fx * dxd_dx * iz
                    j1 = fx * dxd_dy * iz
                    j2 = -fx * (dxd_dx * x + dxd_dy * y) * iz
                else:
                    j0 = fy * dyd_dx * iz
                    j1 = fy * dyd_dy * iz
                    j2 = -fy * (dyd_dx * x + dyd_dy * y) * iz
                ax = j0 * T[0, 0] + j1 * T[1, 0] + j2 * T[2, 0]
                ay = j0 * T[0, 1] + j1 * T[1, 1] + j2 * T[2, 1]
                az = j0 * T[0, 2] + j1 * T[1, 2] + j2 * T[2, 2]
                k = 2 * q + row
                J[k, 0] = py * az - pz * ay
                J[k, 1] = pz * ax - px * az
                J[k, 2] = px * ay - py * ax
                J[k, 3], J[k, 4], J[k, 5] = ax, ay, az


@njit(cache=True, nogil=True)
def _solve6_inplace(A, y, x):
    """:func:`_solve6` on scratch copies (A and y are overwritten)."""
    n = 6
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
def lm_batch_loops(P, Z, T_c_o, T0, Kc, D, max_iterations, T_out, r_out, J_out):
    """:func:`lm_batch` without BLAS calls or allocations in its loops (the same steps;
    equal to it to rounding)."""
    _lm(P, Z, T_c_o, T0, Kc, D, max_iterations, T_out, r_out, J_out, True)


@njit(cache=True, nogil=True)
def _lm(P, Z, T_c_o, T0, Kc, D, max_iterations, T_out, r_out, J_out, loops):
    """The LM of :func:`lm_batch` (``loops`` false: its products through BLAS) and
    :func:`lm_batch_loops` (true: as plain loops); the same steps either way."""
    n = P.shape[0]
    T = np.empty((4, 4))
    Tn = np.empty((4, 4))
    E = np.empty((4, 4))
    Ts = np.empty((4, 4))
    rn = np.empty(8)
    Jd = np.empty((8, 6))
    A = np.empty((6, 6))
    M = np.empty((6, 6))
    g = np.empty(6)
    mg = np.empty(6)
    step = np.empty(6)
    zero = np.zeros(6)
    for c in range(n):
        T[:, :] = T0[c]
        r = r_out[c]
        J = J_out[c]
        if loops:
            _residuals_loops(T_c_o[c], T, P[c], Z[c], Kc, D, r, J, True, Ts)
        else:
            _residuals(T_c_o[c], T, P[c], Z[c], Kc, D, r, J, True)
        cost = 0.0
        for i in range(8):
            cost += r[i] * r[i]
        lam = 1e-3
        for _ in range(max_iterations):
            if loops:
                for a in range(6):
                    for b in range(6):
                        s = 0.0
                        for k in range(8):
                            s += J[k, a] * J[k, b]
                        A[a, b] = s
                    s = 0.0
                    for k in range(8):
                        s += J[k, a] * r[k]
                    g[a] = s
            else:
                A[:, :] = J.T @ J
                g[:] = J.T @ r
            improved = False
            converged = False
            for _try in range(10):
                for a in range(6):
                    for b in range(6):
                        M[a, b] = A[a, b]
                    M[a, a] = A[a, a] + lam * (A[a, a] + 1e-12)
                    mg[a] = -g[a]
                ok = _solve6_inplace(M, mg, step)
                if ok:
                    for j in range(6):
                        if not math.isfinite(step[j]):
                            ok = False
                if loops:
                    _se3_exp_loops(step if ok else zero, E)
                    _mul44(T, E, Tn)
                    _residuals_loops(T_c_o[c], Tn, P[c], Z[c], Kc, D, rn, Jd, False, Ts)
                else:
                    _se3_exp(step if ok else zero, E)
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
                    if loops:
                        _residuals_loops(T_c_o[c], T, P[c], Z[c], Kc, D, r, J, True, Ts)
                    else:
                        _residuals(T_c_o[c], T, P[c], Z[c], Kc, D, r, J, True)
                    lam = max(lam / 10, 1e-9)
                    improved = True
                    break
                lam *= 10
            if (not improved) or converged:
                break
        T_out[c] = T


@njit(cache=True, nogil=True)
def finish_batch(T, r, J, sigma2, cov6_out, rms_out, pl_out, c3_out, ok_out):
    """``pnp_batch._finish`` compiled, per candidate: cov6 = sigma^2 (J^T J)^-1
    (Gauss-Jordan with partial pivoting; ok_out False where singular: the caller's
    numpy path), symmetrised; rms = sqrt(2 mean(r^2)); the planar pose (x, y,
    atan2(R10, R00)) and its covariance J3 cov6 J3^T (``pnp_batch._planar_batch``'s J3:
    d(x, y) / d rho = rows 0-1 of R, d psi / d omega = (0, (R10 R02 - R00 R12) / den,
    (R00 R11 - R10 R01) / den), den = R00^2 + R10^2), symmetrised. Products as loops:
    equal to the numpy path to rounding."""
    A = np.empty((6, 6))
    Inv = np.empty((6, 6))
    C = np.empty((6, 6))
    J3 = np.zeros((3, 6))
    M = np.empty((3, 6))
    for c in range(T.shape[0]):
        Jc = J[c]
        for a in range(6):
            for b in range(6):
                s = 0.0
                for k in range(8):
                    s += Jc[k, a] * Jc[k, b]
                A[a, b] = s
                Inv[a, b] = 1.0 if a == b else 0.0
        ok = True
        for col in range(6):
            p = col
            best = abs(A[col, col])
            for i in range(col + 1, 6):
                if abs(A[i, col]) > best:
                    best, p = abs(A[i, col]), i
            if best == 0.0:
                ok = False
                break
            if p != col:
                for j in range(6):
                    A[col, j], A[p, j] = A[p, j], A[col, j]
                    Inv[col, j], Inv[p, j] = Inv[p, j], Inv[col, j]
            piv = A[col, col]
            for j in range(6):
                A[col, j] /= piv
                Inv[col, j] /= piv
            for i in range(6):
                if i != col:
                    f = A[i, col]
                    if f != 0.0:
                        for j in range(6):
                            A[i, j] -= f * A[col, j]
                            Inv[i, j] -= f * Inv[col, j]
        ok_out[c] = ok
        if not ok:
            continue
        for a in range(6):
            for b in range(6):
                C[a, b] = 0.5 * (sigma2 * Inv[a, b] + sigma2 * Inv[b, a])
                cov6_out[c, a, b] = C[a, b]
        s = 0.0
        for k in range(8):
            s += r[c, k] * r[c, k]
        rms_out[c] = math.sqrt(s / 8.0 * 2.0)
        R = T[c]
        pl_out[c, 0], pl_out[c, 1] = R[0, 3], R[1, 3]
        pl_out[c, 2] = math.atan2(R[1, 0], R[0, 0])
        den = R[0, 0] * R[0, 0] + R[1, 0] * R[1, 0]
        for j in range(3):
            J3[0, 3 + j] = R[0, j]
            J3[1, 3 + j] = R[1, j]
        J3[2, 1] = (R[1, 0] * R[0, 2] - R[0, 0] * R[1, 2]) / den
        J3[2, 2] = (R[0, 0] * R[1, 1] - R[1, 0] * R[0, 1]) / den
        for i in range(3):
            for b in range(6):
                s = 0.0
                for k in range(6):
                    s += J3[i, k] * C[k, b]
                M[i, b] = s
        for i in range(3):
            for j in range(3):
                s1 = 0.0
                s2 = 0.0
                for k in range(6):
                    s1 += M[i, k] * J3[j, k]
                    s2 += M[j, k] * J3[i, k]
                c3_out[c, i, j] = 0.5 * (s1 + s2)
