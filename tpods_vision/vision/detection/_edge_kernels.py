"""Compiled (numba, ``nogil``) edge fit: :func:`~.refine.refine_corners` in two passes.

Why: ``refine_corners`` is about 60 small NumPy calls per side (profiles, centroids,
two SVD line fits, medians), 0.5 ms CPU a tag of interpreter and call overhead, not
arithmetic; at N = 16 the swarm's non-goal tracks make it the pose stage's largest
Python part (py-spy of ``bench/swarm_render.py --n 16``: 27 % of the pose stages'
samples, more than the whole-tag fit). Here the same maths runs compiled, in the same
operations per element so that the corners are the same bits:

:func:`edge_points` (per side i of the corners c, from a = c_i to b = c_{i+1})
    L = |b - a|, d = (b - a) / L, outward normal n = (d_y, -d_x) (flipped if
    n . ((a + b) / 2 - centre) < 0), w = min(0.8 L / 8, 2.5); along-side positions
    t_k = linspace(0.12, 0.88, max(int(0.76 L), 6)), offsets o_l = linspace(-w, w,
    2 ceil(w / 0.2) + 1) (NumPy's linspace: k step + start, the last = stop); samples
    p_kl = (a + t_k (b - a)) + o_l n, cast to float32 as ``cv2.remap``'s maps, profile
    I_kl = bilinear image value at p_kl; the edge point of row k is
    a + t_k (b - a) + n sum_l g_kl m_l / sum_l g_kl with g_kl = max(I_k,l+1 - I_kl, 0)
    and m_l = (o_l + o_l+1) / 2, rows with sum_l g_kl <= 1e-6 max_k sum_l g_kl left out.
:func:`edge_lines` (per side, on the edge points e, undistorted by the caller)
    two passes of a total-least-squares line: mean m of the kept points, normal nn =
    second right singular vector of the kept points minus m, residuals r = (e - m) . nn,
    sigma = 1.4826 median |r_kept| + 1e-9, kept = |r| < 3 sigma + 0.02; corner i is
    the intersection of the lines of sides i - 1 and i (n1 . x = d1, n2 . x = d2).

Same bits as ``refine_corners`` (tests/test_edge_kernels.py, rendered and synthetic
tags), because each step is the same floating-point operation in the same order:

* the bilinear profile is OpenCV 5's float ``remap`` (``INTER_LINEAR``,
  ``BORDER_REPLICATE``): alpha = x - floor(x), lerps f0 + alpha (f1 - f0) with a fused
  multiply-add in float32, first along x, then along y (found by comparison on random
  maps; the fused step is computed in float64 and rounded once to float32: exact for
  the lerps along x, whose f1 - f0 of integer grey levels times a float32 alpha and
  plus f0 is exact in float64; the lerp along y can differ from a true fused step
  only if its float64 result is rounded onto a point halfway between two float32
  numbers, not seen in the tests);
* NumPy's row sums are its pairwise summation (from 0: sequential below eight
  elements, else eight partial sums combined as a tree, then the rest), its means
  over the rows of an (n, 2) array a sequential sum divided by n, its element-wise
  expressions evaluated as written (LLVM contracts nothing without fastmath);
* dot products, matrix-vector products, the SVD, determinants and 2 x 2 solves call
  BLAS / LAPACK as NumPy does (numba through SciPy's OpenBLAS, NumPy through its
  own: the same kernels on this machine; the test compares the corners bit for bit).

Status codes: 0 fitted; 1 keep the input corners (a side with fewer than 4 edge
points or kept points, or a degenerate corner).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tpods_vision.vision.detection.refine import _distort, _normalised


@njit(cache=True, nogil=True)
def _pairwise_tail(a, start, n):  # pragma: no cover
    """NumPy's pairwise sum (``DOUBLE_pairwise_sum``) of a[start:start + n], n <= 128:
    below 8 elements sequential from 0, else 8 partial sums r_j of the elements
    j, j + 8, ... of the largest multiple of 8, ((r0 + r1) + (r2 + r3)) + ((r4 + r5)
    + (r6 + r7)), then the remaining elements one by one."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[start + i]
        return res
    r0 = a[start]
    r1 = a[start + 1]
    r2 = a[start + 2]
    r3 = a[start + 3]
    r4 = a[start + 4]
    r5 = a[start + 5]
    r6 = a[start + 6]
    r7 = a[start + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[start + i]
        r1 += a[start + i + 1]
        r2 += a[start + i + 2]
        r3 += a[start + i + 3]
        r4 += a[start + i + 4]
        r5 += a[start + i + 5]
        r6 += a[start + i + 6]
        r7 += a[start + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[start + i]
        i += 1
    return res


@njit(cache=True, nogil=True)
def np_sum(a):  # pragma: no cover
    """``a.sum()`` of a contiguous float64 vector of at most 128 elements as NumPy adds
    it (its pairwise sum from 0; NumPy splits longer blocks in halves; the profiles'
    rows have at most 26 elements, w <= 2.5 px)."""
    n = a.shape[0]
    if n > 128:
        raise ValueError("np_sum: at most 128 elements")
    return _pairwise_tail(a, 0, n)


@njit(cache=True, nogil=True)
def _linspace(start, stop, num):  # pragma: no cover
    """``np.linspace(start, stop, num)`` (float64, num >= 2): k (stop - start) / (num - 1)
    + start, the last element = stop."""
    out = np.empty(num)
    step = (stop - start) / (num - 1)
    for k in range(num):
        out[k] = k * step + start
    out[num - 1] = stop
    return out


@njit(cache=True, nogil=True)
def _fma32(a, b, c):  # pragma: no cover
    """float32 fused multiply-add a b + c (computed in float64, rounded once)."""
    return np.float32(np.float64(a) * np.float64(b) + np.float64(c))


@njit(cache=True, nogil=True)
def remap_linear(gray, x, y):  # pragma: no cover
    """OpenCV 5 ``cv2.remap(float32(gray), x, y, INTER_LINEAR, BORDER_REPLICATE)`` at
    one float32 map point (x, y): lerp along x on both rows with a fused multiply-add
    in float32, then along y."""
    h, w = gray.shape
    fx = np.floor(x)
    fy = np.floor(y)
    ax = np.float32(x - fx)
    ay = np.float32(y - fy)
    ix = int(fx)
    iy = int(fy)
    ix0 = min(max(ix, 0), w - 1)
    ix1 = min(max(ix + 1, 0), w - 1)
    iy0 = min(max(iy, 0), h - 1)
    iy1 = min(max(iy + 1, 0), h - 1)
    f00 = np.float32(gray[iy0, ix0])
    f01 = np.float32(gray[iy0, ix1])
    f10 = np.float32(gray[iy1, ix0])
    f11 = np.float32(gray[iy1, ix1])
    a0 = _fma32(ax, np.float32(f01 - f00), f00)
    a1 = _fma32(ax, np.float32(f11 - f10), f10)
    return _fma32(ay, np.float32(a1 - a0), a0)


@njit(cache=True, nogil=True)
def edge_points(gray, c):  # pragma: no cover
    """The edge points of the four sides of corners ``c`` (4, 2) float64 in ``gray``
    (H, W, any real dtype; values as float32).

    Returns (status, points (4, K, 2), counts (4,)): side i's edge points are
    points[i, :counts[i]] (distorted pixels). status 1: a side has fewer than 4.
    """
    centre = np.empty(2)
    for j in range(2):
        centre[j] = (((c[0, j] + c[1, j]) + c[2, j]) + c[3, j]) / 4
    kmax = 6
    for i in range(4):
        v = c[(i + 1) % 4] - c[i]
        kmax = max(kmax, int(0.76 * np.sqrt(np.dot(v, v))))
    pts = np.zeros((4, kmax, 2))
    counts = np.zeros(4, np.int64)
    n = np.empty(2)
    for i in range(4):
        a = c[i].copy()
        b = c[(i + 1) % 4].copy()
        ba = b - a
        L = np.sqrt(np.dot(ba, ba))
        d = ba / L
        n[0] = d[1]
        n[1] = -d[0]
        mab = 0.5 * (a + b) - centre
        if np.dot(n, mab) < 0:
            n[0] = -n[0]
            n[1] = -n[1]
        cell = L / 8.0
        w = min(0.8 * cell, 2.5)
        nt = max(int(0.76 * L), 6)
        ts = _linspace(0.12, 0.88, nt)
        no = 2 * int(np.ceil(w / 0.2)) + 1
        offs = _linspace(-w, w, no)
        mid = np.empty(no - 1)
        for l in range(no - 1):
            mid[l] = 0.5 * (offs[l + 1] + offs[l])
        base = np.empty((nt, 2))
        gp = np.empty((nt, no - 1))
        wsum = np.empty(nt)
        prof = np.empty(no)
        for k in range(nt):
            base[k, 0] = a[0] + ts[k] * ba[0]
            base[k, 1] = a[1] + ts[k] * ba[1]
            for l in range(no):
                px = np.float32(base[k, 0] + offs[l] * n[0])
                py = np.float32(base[k, 1] + offs[l] * n[1])
                prof[l] = np.float64(remap_linear(gray, px, py))
            for l in range(no - 1):
                gp[k, l] = max(prof[l + 1] - prof[l], 0.0)
            wsum[k] = np_sum(gp[k])
        wmax = max(wsum.max(), 1e-12)
        nok = 0
        for k in range(nt):
            if wsum[k] > 1e-6 * wmax:
                nok += 1
        if nok < 4:
            return 1, pts, counts
        gok = np.empty((nok, no - 1))
        rows = np.empty(nok, np.int64)
        q = 0
        for k in range(nt):
            if wsum[k] > 1e-6 * wmax:
                gok[q] = gp[k]
                rows[q] = k
                q += 1
        num = np.dot(gok, mid)
        for q in range(nok):
            k = rows[q]
            te = num[q] / wsum[k]
            pts[i, q, 0] = base[k, 0] + te * n[0]
            pts[i, q, 1] = base[k, 1] + te * n[1]
        counts[i] = nok
    return 0, pts, counts


@njit(cache=True, nogil=True)
def _mean_rows(e, keep):  # pragma: no cover
    """``e[keep].mean(axis=0)`` of an (n, 2) array: sequential sums / count."""
    s0 = 0.0
    s1 = 0.0
    cnt = 0
    first = True
    for k in range(e.shape[0]):
        if keep[k]:
            if first:
                s0 = e[k, 0]
                s1 = e[k, 1]
                first = False
            else:
                s0 += e[k, 0]
                s1 += e[k, 1]
            cnt += 1
    m = np.empty(2)
    m[0] = s0 / cnt
    m[1] = s1 / cnt
    return m


@njit(cache=True, nogil=True)
def edge_lines(pts, counts):  # pragma: no cover
    """The corners (4, 2) from the four sides' edge points ``pts`` (4, K, 2) (the first
    ``counts[i]`` of side i; undistorted if the caller has a lens model).

    Returns (status, corners): status 1 keeps the input corners (fewer than 4 points
    kept by a pass, or |det| < 1e-6 at a corner).
    """
    nl = np.empty((4, 2))
    dl = np.empty(4)
    for i in range(4):
        cnt = counts[i]
        e = np.ascontiguousarray(pts[i, :cnt])
        keep = np.ones(cnt, np.bool_)
        nn = np.empty(2)
        m = np.empty(2)
        for _ in range(2):
            m = _mean_rows(e, keep)
            nk = 0
            for k in range(cnt):
                if keep[k]:
                    nk += 1
            x = np.empty((nk, 2))
            q = 0
            for k in range(cnt):
                if keep[k]:
                    x[q, 0] = e[k, 0] - m[0]
                    x[q, 1] = e[k, 1] - m[1]
                    q += 1
            vt = np.linalg.svd(x, full_matrices=False)[2]
            nn = vt[1].copy()
            em = np.empty((cnt, 2))
            for k in range(cnt):
                em[k, 0] = e[k, 0] - m[0]
                em[k, 1] = e[k, 1] - m[1]
            r = np.dot(em, nn)
            ar = np.empty(nk)
            q = 0
            for k in range(cnt):
                if keep[k]:
                    ar[q] = np.abs(r[k])
                    q += 1
            sig = 1.4826 * np.median(ar) + 1e-9
            nkeep = 0
            for k in range(cnt):
                keep[k] = np.abs(r[k]) < 3.0 * sig + 0.02
                if keep[k]:
                    nkeep += 1
            if nkeep < 4:
                return 1, np.zeros((4, 2))
        nl[i] = nn
        dl[i] = np.dot(m, nn)
    out = np.zeros((4, 2))
    A = np.empty((2, 2))
    rhs = np.empty(2)
    for i in range(4):
        j = (i + 3) % 4          # corner i: sides i - 1 and i
        A[0] = nl[j]
        A[1] = nl[i]
        if abs(np.linalg.det(A)) < 1e-6:
            return 1, out
        rhs[0] = dl[j]
        rhs[1] = dl[i]
        out[i] = np.linalg.solve(A, rhs)
    return 0, out


def refine_corners_compiled(gray: np.ndarray, corners_px: np.ndarray,
                            intrinsics=None, min_side_px: float = 12.0) -> np.ndarray:
    """:func:`~.refine.refine_corners` compiled: the same arguments, checks and
    corners (bits). The edge points (:func:`edge_points`), their undistortion with
    ``cv2.undistortPoints`` (point by point, so one call for all four sides gives the
    numbers of four), the line fits and corners (:func:`edge_lines`), the corners
    distorted back and the 1.5 px move check. Non-finite corners: ValueError naming
    the argument (the NumPy form raises from ``int(nan)``)."""
    c = np.asarray(corners_px, dtype=np.float64)
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        raise ValueError("refine_corners: corners_px must be a finite (4, 2) array")
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    if sides.min() < min_side_px:
        return c
    g = np.asarray(gray)
    if g.ndim != 2:
        raise ValueError(f"refine_corners: gray must be (H, W), got shape {g.shape}")
    status, pts, counts = edge_points(g, np.ascontiguousarray(c))
    if status:
        return c
    if intrinsics is not None and np.any(intrinsics.D):
        flat = np.concatenate([pts[i, :counts[i]] for i in range(4)])
        u = _normalised(flat, intrinsics)
        k = 0
        for i in range(4):
            pts[i, :counts[i]] = u[k:k + counts[i]]
            k += counts[i]
    status, out = edge_lines(pts, counts)
    if status:
        return c
    out = _distort(out, intrinsics)
    if np.max(np.linalg.norm(out - c, axis=1)) > 1.5:
        return c
    return out
