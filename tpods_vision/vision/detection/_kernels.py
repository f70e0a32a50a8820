"""Compiled (numba) inner loops of the whole-tag model fit
(:func:`~tpods_vision.vision.detection.refine.fit_tag_model`).

Why: the NumPy form of one Gauss-Newton step samples every model plane and both of its
derivatives with ``cv2.remap`` into (pixels x sub-samples) arrays, then averages them
over each pixel's footprint and builds an (N^2 x pixels) x 8 Jacobian: nine full-size
temporaries per plane and step (about 6 ms a tag at 0.5 m, QVGA). Here one pass per
step over the sub-samples samples the interleaved planes bilinearly and accumulates,
per pixel, the footprint means of the model planes and of each plane's 8 Jacobian
columns; the caller mixes those with the linear blur weights (the Jacobian is linear
in them, so mixing after averaging is the same sum in another order).

Bilinear sampling: texel centres at integers, border texels replicated (as
``cv2.remap(..., INTER_LINEAR, BORDER_REPLICATE)``, but with exact weights instead of
OpenCV's 1/32-texel fixed-point table: model values differ by < 1e-3 of the contrast
across one texel, corners by < 1e-4 px, tests/test_detect_speed.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def model_accumulate(tex, g, sx, sy, nsub, scale, off, m_out, j_out):  # pragma: no cover
    """One pass of the tag model over all sub-samples (compiled).

    Parameters
    ----------
    tex : float32 (H, W, 3 * K)
        Per plane k: value, d/dx, d/dy per texel (channels 3k, 3k+1, 3k+2).
    g : float64 (9,)
        Normalised image -> model cells homography, row-major, g[8] = 1.
    sx, sy : float64 (P * nsub,)
        Normalised (undistorted) sub-sample coordinates, pixel-major.
    nsub : int
        Sub-samples per pixel (N^2).
    scale : float
        Texels per cell (R).
    off : float
        Model cells -> texture cells offset.
    m_out : float64 (P, K)
        Footprint mean of each plane.
    j_out : float64 (P, K, 8)
        Footprint mean of each plane's Jacobian row against the 8 homography
        parameters (derivative per cell, i.e. texel gradient x R).
    """
    h, w = tex.shape[0], tex.shape[1]
    kk = m_out.shape[1]
    npix = m_out.shape[0]
    inv = 1.0 / nsub
    acc = np.empty(9 * kk)          # per plane: mean value, 8 Jacobian columns
    val = np.empty(3 * kk)
    for i in range(npix):
        acc[:] = 0.0
        for j in range(nsub):
            s = i * nsub + j
            x = sx[s]
            y = sy[s]
            den = g[6] * x + g[7] * y + 1.0
            qx = (g[0] * x + g[1] * y + g[2]) / den
            qy = (g[3] * x + g[4] * y + g[5]) / den
            mx = (qx + off) * scale - 0.5
            my = (qy + off) * scale - 0.5
            fx0 = np.floor(mx)
            fy0 = np.floor(my)
            ax = mx - fx0
            ay = my - fy0
            ix = int(fx0)
            iy = int(fy0)
            ix0 = min(max(ix, 0), w - 1)
            ix1 = min(max(ix + 1, 0), w - 1)
            iy0 = min(max(iy, 0), h - 1)
            iy1 = min(max(iy + 1, 0), h - 1)
            w00 = (1.0 - ax) * (1.0 - ay)
            w01 = ax * (1.0 - ay)
            w10 = (1.0 - ax) * ay
            w11 = ax * ay
            for c in range(3 * kk):
                val[c] = (w00 * tex[iy0, ix0, c] + w01 * tex[iy0, ix1, c]
                          + w10 * tex[iy1, ix0, c] + w11 * tex[iy1, ix1, c])
            rden = scale / den
            for k in range(kk):
                ex = val[3 * k + 1] * rden
                ey = val[3 * k + 2] * rden
                qq = -(ex * qx + ey * qy)
                b = 9 * k
                acc[b] += val[3 * k]
                acc[b + 1] += ex * x
                acc[b + 2] += ex * y
                acc[b + 3] += ex
                acc[b + 4] += ey * x
                acc[b + 5] += ey * y
                acc[b + 6] += ey
                acc[b + 7] += qq * x
                acc[b + 8] += qq * y
        for k in range(kk):
            m_out[i, k] = acc[9 * k] * inv
            for c in range(8):
                j_out[i, k, c] = acc[9 * k + 1 + c] * inv


@njit(cache=True, nogil=True)
def nnls_gram(q, c):  # pragma: no cover
    """argmin_{x >= 0} x^T Q x / 2 - c^T x for a small positive-definite Q (K <= 8):
    the least-squares problem min |A x - y| with x >= 0 given its normal equations
    (Q = A^T A, c = A^T y). Every active set is tried and the one meeting the KKT
    conditions (x_S > = 0 solves the free block, gradient >= 0 on the rest) is returned;
    for positive-definite Q it is unique, i.e. the NNLS solution. Falls back to the
    feasible candidate of least objective if rounding leaves no exact KKT point."""
    k = q.shape[0]
    best = np.zeros(k)
    best_f = 0.0                 # x = 0
    tol = 1e-12 * (np.abs(c).max() + 1e-300)
    for mask in range(1, 1 << k):
        idx = np.array([j for j in range(k) if (mask >> j) & 1])
        qs = q[idx][:, idx]
        cs = c[idx]
        xs = np.linalg.solve(qs, cs)
        if xs.min() < 0.0:
            continue
        x = np.zeros(k)
        x[idx] = xs
        f = 0.5 * (x @ (q @ x)) - c @ x
        grad = q @ x - c
        kkt = True
        for j in range(k):
            if not (mask >> j) & 1 and grad[j] < -tol:
                kkt = False
        if kkt:
            return x
        if f < best_f:
            best, best_f = x, f
    return best



@njit(cache=True, nogil=True)
def _solve_small(a, b):  # pragma: no cover
    """x with a x = b for a small square matrix (Gaussian elimination, partial
    pivoting); ok False if a pivot vanishes (singular)."""
    n = a.shape[0]
    m = a.copy()
    x = b.copy()
    scale = np.abs(a).max() + 1e-300
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(m[r, col]) > abs(m[piv, col]):
                piv = r
        if abs(m[piv, col]) < 1e-14 * scale:
            return x, False
        if piv != col:
            for c in range(n):
                t = m[col, c]
                m[col, c] = m[piv, c]
                m[piv, c] = t
            t = x[col]
            x[col] = x[piv]
            x[piv] = t
        for r in range(col + 1, n):
            f = m[r, col] / m[col, col]
            if f != 0.0:
                for c in range(col, n):
                    m[r, c] -= f * m[col, c]
                x[r] -= f * x[col]
    for r in range(n - 1, -1, -1):
        s = x[r]
        for c in range(r + 1, n):
            s -= m[r, c] * x[c]
        x[r] = s / m[r, r]
    return x, True


@njit(cache=True, nogil=True)
def _corners_of(g, tn_inv, qb):  # pragma: no cover
    """Black-square corners (4, 2) in ideal pixels of the model -> normalised image map
    g (9,): inv(Tn) inv(G) applied to the model corners qb (4, 2); ok False if G is
    singular or a corner goes to infinity."""
    a, b, c, d, e, f, gg, h, i = g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8]
    A = e * i - f * h
    B = -(d * i - f * gg)
    C = d * h - e * gg
    det = a * A + b * B + c * C
    out = np.empty((4, 2))
    if det == 0.0 or not np.isfinite(det):
        return out, False
    inv = np.empty((3, 3))
    inv[0, 0] = A
    inv[0, 1] = -(b * i - c * h)
    inv[0, 2] = b * f - c * e
    inv[1, 0] = B
    inv[1, 1] = a * i - c * gg
    inv[1, 2] = -(a * f - c * d)
    inv[2, 0] = C
    inv[2, 1] = -(a * h - b * gg)
    inv[2, 2] = a * e - b * d
    H = tn_inv @ (inv / det)
    for k in range(4):
        x = H[0, 0] * qb[k, 0] + H[0, 1] * qb[k, 1] + H[0, 2]
        y = H[1, 0] * qb[k, 0] + H[1, 1] * qb[k, 1] + H[1, 2]
        w = H[2, 0] * qb[k, 0] + H[2, 1] * qb[k, 1] + H[2, 2]
        if w == 0.0:
            return out, False
        out[k, 0] = x / w
        out[k, 1] = y / w
    ok = np.all(np.isfinite(out))
    return out, ok


@njit(cache=True, nogil=True)
def _gauss_newton(tex, sx, sy, nsub, scale, off, img, g0, p0, tn_inv, qb, kk,
                  iterations, tol, max_move):  # pragma: no cover
    """Gauss-Newton steps of the whole-tag fit on one set of sub-samples (compiled):
    per step :func:`model_accumulate`, the levels (black level free, blur weights
    >= 0: :func:`nnls_gram` of the centred normal equations), the residuals, the
    weight-mixed Jacobian and the 8 x 8 normal equations; stops when no corner moves
    more than ``tol`` and fails (ok False) when a step is singular, not finite or
    moves a corner by ``max_move`` or more.

    Returns (g (9,), corners (4, 2) in ideal pixels, ok, last step [px]).
    """
    npix = img.shape[0]
    m_buf = np.empty((npix, kk))
    j_buf = np.empty((npix, kk, 8))
    g = g0.copy()
    p = p0.copy()
    im = img.mean()
    moved = np.inf
    for _ in range(iterations):
        model_accumulate(tex, g, sx, sy, nsub, scale, off, m_buf, j_buf)
        mm = np.zeros(kk)
        for i in range(npix):
            for k in range(kk):
                mm[k] += m_buf[i, k]
        mm /= npix
        q = np.zeros((kk, kk))
        cv = np.zeros(kk)
        for i in range(npix):
            yi = img[i] - im
            for k in range(kk):
                ck = m_buf[i, k] - mm[k]
                cv[k] += ck * yi
                for l in range(kk):
                    q[k, l] += ck * (m_buf[i, l] - mm[l])
        b = nnls_gram(q, cv)
        th0 = im
        for k in range(kk):
            th0 -= mm[k] * b[k]
        jtj = np.zeros((8, 8))
        jtr = np.zeros(8)
        jr = np.empty(8)
        for i in range(npix):
            r = img[i] - th0
            for k in range(kk):
                r -= m_buf[i, k] * b[k]
            for c in range(8):
                s = 0.0
                for k in range(kk):
                    s += j_buf[i, k, c] * b[k]
                jr[c] = s
            for c in range(8):
                jtr[c] += jr[c] * r
                for e in range(c, 8):
                    jtj[c, e] += jr[c] * jr[e]
        for c in range(8):
            for e in range(c):
                jtj[c, e] = jtj[e, c]
        step, ok = _solve_small(jtj, jtr)
        if not ok or not np.all(np.isfinite(step)):
            return g, p, False, moved
        g_new = g.copy()
        for c in range(8):
            g_new[c] += step[c]
        p_new, ok = _corners_of(g_new, tn_inv, qb)
        if not ok:
            return g, p, False, moved
        moved = np.abs(p_new - p).max()
        if not moved < max_move:
            return g, p, False, moved
        g = g_new
        p = p_new
        if moved < tol:
            break
    return g, p, True, moved


@njit(cache=True, nogil=True)
def model_fit_loop(tex, sx, sy, nsub, scale, off, img, g0, p0, tn_inv, qb, kk,
                   iterations, tol, max_move, sx_c, sy_c, nsub_c, coarse_iterations,
                   coarse_tol):  # pragma: no cover
    """The Gauss-Newton iteration of ``fit_tag_model`` (compiled, the same steps as its
    Python form), coarse to fine: first up to ``coarse_iterations`` steps on the coarse
    sub-samples ``sx_c, sy_c`` (``nsub_c`` a pixel, e.g. the pixel centres), until a
    step moves no corner more than ``coarse_tol``, then up to ``iterations`` steps on
    the fine ones (:func:`_gauss_newton`) from where the coarse steps ended (from the
    start if they failed). The fine steps alone decide the result: the coarse ones only
    start them closer (a coarse step costs 1 / (N^2 / nsub_c) of a fine one).

    Returns (corners (4, 2) in ideal pixels, ok).
    """
    g = g0
    p = p0
    if coarse_iterations > 0:
        gc, pc, okc, _ = _gauss_newton(tex, sx_c, sy_c, nsub_c, scale, off, img, g0, p0,
                                       tn_inv, qb, kk, coarse_iterations, coarse_tol,
                                       max_move)
        if okc:
            g = gc
            p = pc
    g, p, ok, _ = _gauss_newton(tex, sx, sy, nsub, scale, off, img, g, p, tn_inv, qb, kk,
                                iterations, tol, max_move)
    return p, ok



@njit(cache=True, nogil=True)
def fit_samples(gray, pu, sub, x0, y0, bw, lines, margin, c0x, c0y, s0):  # pragma: no cover
    """The whole-tag fit's data in one pass over a block of pixels (compiled; the same
    numbers as the NumPy form it replaced). The block: pixels (x0, y0) + row-major, ``bw``
    a row; ``pu`` (P, 2) their undistorted centres, ``sub`` (P, nsub, 2) their
    undistorted sub-samples. A pixel is used when its centre lies more than ``margin``
    inside all four lines (``lines`` (4, 4): inward unit normal nx, ny and a point ax,
    ay of each: (p - a) . n > margin). Returns, for the used pixels in block order, their
    grey levels img (n,), their sub-samples normalised about the tag ((p - c0) / s0),
    sx, sy (n * nsub,), and their centres normalised, sx_c, sy_c (n,)."""
    npts = pu.shape[0]
    nsub = sub.shape[1]
    keep = np.empty(npts, np.int64)
    n = 0
    for i in range(npts):
        ok = True
        for k in range(4):
            d = (pu[i, 0] - lines[k, 2]) * lines[k, 0] + (pu[i, 1] - lines[k, 3]) * lines[k, 1]
            if not d > margin:
                ok = False
                break
        if ok:
            keep[n] = i
            n += 1
    img = np.empty(n)
    sx = np.empty(n * nsub)
    sy = np.empty(n * nsub)
    sxc = np.empty(n)
    syc = np.empty(n)
    for j in range(n):
        i = keep[j]
        img[j] = gray[y0 + i // bw, x0 + i % bw]
        for m in range(nsub):
            sx[j * nsub + m] = (sub[i, m, 0] - c0x) / s0
            sy[j * nsub + m] = (sub[i, m, 1] - c0y) / s0
        sxc[j] = (pu[i, 0] - c0x) / s0
        syc[j] = (pu[i, 1] - c0y) / s0
    return img, sx, sy, sxc, syc
