"""Whole-tag model fit with an estimated optical blur and an unknown surround
(``fit_tag_psf``), with a fit-quality record and a corner covariance per tag.

Why. :func:`~tpods_vision.vision.detection.refine.fit_tag_model` blurs its model in
the tag plane by at most 0.2 cells and takes everything up to the quiet zone's outer
border as the known white: a lens PSF of sigma 0.7 px (or 1.5 px) is wider than its
blur planes, and the grey module surface beyond the quiet zone bleeds into the quiet
zone. Both bias the fitted tag to look smaller: +2.8 mm per metre of range at sigma 0.7,
+7.9 mm/m at 1.5 on independent images (cv2-blurred analytic tags), worse than the
unrefined AprilTag corners. This fit models the image formation instead:

    I(x) = a + b [box * G_sigma * T](x) + sum_k c_k [box * G_sigma * S_k](x)

T is the tag's known texture (black square, code, white quiet zone; white beyond), S_k
the indicator of "beyond the quiet zone" on side k of the tag (above, right, below,
left; the corners split along the diagonals; ``PSF_SURROUND_SIDES = False``: one S),
each side's level a + b + c_k free (grey module face, table, anything uniform near
the tag: on the rig the face lies above and beside the tag but only 3 mm of it below,
then the table; one level for all four sides left the rendered tags' lower side
+0.02-0.03 px outward under sigma 1.5 px, -0.43 mm/m of range, per side -0.19), all
seen through the homography of the corners (after undistortion) and sampled on an
N x N sub-sample grid per pixel; G_sigma an isotropic Gaussian PSF of sigma px *in the
image* (sub-sample grid, i.e. on the sensor) and ``box`` the pixel footprint.
Unknowns: the homography (8), sigma, and a, b, c_k (linear, solved by least squares
at each Gauss-Newton step: a side that no fitted pixel sees keeps c_k = 0; the
nonlinear step is taken with the linear columns in the same least-squares problem,
which keeps sigma and the contrast from zig-zagging). Residuals are Huber-weighted
(2.5 robust sigmas), so an occluder or a glint inside the tag costs little; pixels are
those whose centre lies inside the quiet zone's outer border by more than
-``band_cells`` cells (0.15 by default: the real surround is uniform only close to the
tag: the rig's tags sit 3 mm above the face's lower edge, with the table below; on
rendered frames the border pixels cost 0.05 px).

Sampling. The model textures are sampled at points (N x N a pixel, spacing h = 1/N px)
before the PSF is applied on that grid, so a texture edge sharper than h is a step
between two sub-samples: the model's edge then moves only when it crosses a sub-sample
and the fitted corners carry an error that depends on where the edge falls between them
(period h; +-0.02-0.03 px on exact area-integral images, ``tpods_vision.testing.
exact_tags``, at sigma 0.7 px and 0.8 m: a side of a tag at one height has one phase in
every frame, so it does not average out: +1.3 mm/m of range on the rendered table
tags). The textures are therefore blurred in the tag plane by a Gaussian of
``PSF_PREFILTER_SPACING`` (0.6) times h in cells along the tag's shortest side
(:func:`prefilter_cells`): the aliased part of a Gaussian-sampled edge is
exp(-2 pi^2 0.6^2) = 8e-4 of the step. It is part of the model's blur, so the fitted
image Gaussian is the rest of the PSF and ``TagFit.sigma_px`` reports both,
``sqrt(sigma_fit^2 + (prefilter x cell px)^2)``; it cannot go below the prefilter
(0.6 / N px, at most 0.34 px: sharp tags still fall under the detector's
``psf_sharp_px`` hand-over). On exact images over 8-12 sub-pixel phases
(0.25-0.8 m, sigma 0-1.5 px) the corner RMS falls from 0.031-0.039 px to 0.010-0.013
px and the phase scatter of a side from 0.02 to 0.004 px.

When its assumptions fail it says so (:class:`TagFit.status`): ``failed:<reason>``
(too small, at the image border, no contrast, diverged or moved more than
``max_move_px``), or ``occluded`` (the robust fit converged but more than 3 % of the
pixels around one black-square corner, and over 3x the share at any other corner,
disagree with the model by more than max(4 robust sigmas, 25 % of the contrast): the
tag is partly hidden there; the corner is then the homography's extrapolation from the
rest of the tag).

Corner covariance. The Gauss-Newton covariance of the unknowns,
``s^2 (J^T W J)^-1`` with s^2 the weighted residual variance, is propagated to the
four corners (8 x 8, distorted pixels, order u0, v0, u1, v1, ...), plus a floor
(``floor_px^2 I``) for what the residuals cannot see (model and renderer biases of
0.006-0.015 px measured on rendered tags, see ``fit_tag_model``).

Measured (``bench/detection_blur.py``, 400 rendered scenes per sigma, load ~26):
range bias per metre on rendered tags (distorted QVGA, the table and module faces
around the tags) -0.13 +- 0.03 mm/m at sigma 0.7 px (362 tags), -0.18 +- 0.02 at 1.5
(257), -0.21 +- 0.02 sharp; corner RMS 0.024 / 0.046 / 0.027 px. The default
``fit_tag_model`` on the same tags: +2.14 +- 0.10 and +5.46 +- 0.17 mm/m (its fixed
blur planes and white surround), the edge fit +0.27 +- 0.07 and +1.39 +- 0.10. On
independent blurred images (tests/test_detection_blur.py) within 0.3 mm/m at sigma 0,
0.7, 1.5 px; the estimated sigma within 0.03 px of the true one.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.detection.refine import _distort, _homography, _normalised
from tpods_vision.vision.tagfamily import tag_image

#: texels per tag cell of the model textures
PSF_PX_PER_CELL = 16
#: cells of "beyond the quiet zone" around the 10 x 10 cell model texture
PSF_PAD_CELLS = 2
#: least anti-aliasing blur of the model textures [cells]
PSF_PREBLUR_CELLS = 0.03
#: anti-aliasing blur of the model textures per sub-sample spacing (module doc)
PSF_PREFILTER_SPACING = 0.6
#: one free surround level per side of the tag (module doc); False: one level
PSF_SURROUND_SIDES = True
_PLANES: dict[tuple[int, float], tuple[np.ndarray, np.ndarray]] = {}
_PLANES_MAX = 64
# black square corners TL, TR, BR, BL in model cells (origin: the quiet zone's outer
# corner, x right, y down; the 1-cell quiet zone of tag_image)
_QB = np.array([[1.0, 1.0], [9.0, 1.0], [9.0, 9.0], [1.0, 9.0]])


@dataclass(frozen=True)
class TagFit:
    """Result of :func:`fit_tag_psf`.

    Attributes
    ----------
    corners_px : ndarray (4, 2)
        Fitted corners (distorted pixels, ArUco order); the input corners if failed.
    status : str
        "ok", "occluded" or "failed:<reason>" (module doc).
    sigma_px : float
        Estimated PSF sigma [px] (image-space Gaussian on top of the pixel box).
    residual_rms : float
        RMS of the weighted residuals [grey levels].
    noise_rms : float
        Robust residual sigma (1.4826 MAD) [grey levels].
    corner_outliers : tuple of 4 floats
        Fraction of disagreeing pixels around each black-square corner.
    levels : tuple of 3 floats
        (black, white, surround) grey levels.
    corner_cov : ndarray (8, 8) or None
        Covariance of the corners [px^2] (u0, v0, u1, v1, ...), floor included.
    iterations : int
    """

    corners_px: np.ndarray
    status: str
    sigma_px: float
    residual_rms: float
    noise_rms: float
    corner_outliers: tuple
    levels: tuple
    corner_cov: np.ndarray | None
    iterations: int

    @property
    def ok(self) -> bool:
        """Converged and nothing hidden."""
        return self.status == "ok"

    @property
    def failed(self) -> bool:
        return self.status.startswith("failed")


def prefilter_cells(n_sub: int, min_side_px: float) -> float:
    """Anti-aliasing blur [cells] of the model textures for ``n_sub`` sub-samples a pixel
    axis on a tag whose shortest side is ``min_side_px``: ``PSF_PREFILTER_SPACING``
    times the sub-sample spacing in cells, ``8 / (n_sub min_side_px)``, rounded up to
    0.01 cell (a bounded set of cached textures), at least ``PSF_PREBLUR_CELLS``."""
    h = 8.0 / (n_sub * min_side_px)
    return max(PSF_PREBLUR_CELLS, float(np.ceil(100.0 * PSF_PREFILTER_SPACING * h)) / 100.0)


def _planes(tag_id: int, pre_cells: float = PSF_PREBLUR_CELLS
            ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """The model textures blurred by ``pre_cells``, each with its x / y derivatives per
    texel ((H, W, 3) float32): T, and the surround's indicator planes S_k (one, or
    with ``PSF_SURROUND_SIDES`` one per side of the tag: above, right, below, left,
    the corners split along the diagonals)."""
    key = (int(tag_id), float(pre_cells), bool(PSF_SURROUND_SIDES))
    if key not in _PLANES:
        if len(_PLANES) >= _PLANES_MAX:
            _PLANES.pop(next(iter(_PLANES)))
        R = PSF_PX_PER_CELL
        t = tag_image(tag_id, px_per_cell=R).astype(np.float32) / 255.0
        p = PSF_PAD_CELLS * R
        T = np.pad(t, p, constant_values=1.0)
        S = np.pad(np.zeros_like(t), p, constant_values=1.0)
        if PSF_SURROUND_SIDES:
            n = S.shape[0]
            u = (np.arange(n) + 0.5) / R - PSF_PAD_CELLS - 5.0     # cells from the centre
            X, Y = np.meshgrid(u, u)
            side = np.where(np.abs(Y) >= np.abs(X), np.where(Y < 0, 0, 2),
                            np.where(X > 0, 1, 3))
            Ss = [S * (side == k) for k in range(4)]
        else:
            Ss = [S]
        out = []
        for X_ in [T, *Ss]:
            X_ = cv2.GaussianBlur(X_.astype(np.float32), (0, 0), pre_cells * R)
            gy, gx = np.gradient(X_)
            out.append(np.ascontiguousarray(np.stack([X_, gx, gy], axis=-1), np.float32))
        _PLANES[key] = (out[0], tuple(out[1:]))
    return _PLANES[key]


def _blur(x: np.ndarray, s_sub: float) -> np.ndarray:
    """Gaussian blur of sigma ``s_sub`` [sub-samples]; below 0.7 the 3-tap kernel
    (v/2, 1 - v, v/2), v = s_sub^2, whose variance is v exactly (a sampled Gaussian's
    is not at small sigma), so the model is smooth in the variance down to 0."""
    if s_sub <= 0.0:
        return x
    if s_sub < 0.7:
        v = float(s_sub) ** 2
        k = np.array([0.5 * v, 1.0 - v, 0.5 * v], np.float32)
        return cv2.sepFilter2D(x, -1, k, k, borderType=cv2.BORDER_REPLICATE)
    return cv2.GaussianBlur(x, (0, 0), float(s_sub), borderType=cv2.BORDER_REPLICATE)


def _failed(c: np.ndarray, why: str) -> TagFit:
    nan = float("nan")
    return TagFit(c, f"failed:{why}", nan, nan, nan, (), (), None, 0)


def fit_tag_psf(gray: np.ndarray, corners_px: np.ndarray, tag_id: int,
                intrinsics: CameraIntrinsics | None = None, *, iterations: int = 12,
                sigma0_px: float = 0.5, sigma_max_px: float = 2.5, band_cells: float = -0.15,
                max_move_px: float = 3.0, min_side_px: float = 8.0,
                floor_px: float = 0.02) -> TagFit:
    """Fit the tag's image model with an estimated PSF and surround (module doc).

    Parameters
    ----------
    gray : uint8 (H, W)
    corners_px : (4, 2)
        Starting corners (distorted px, ArUco order), within ~2 px (AprilTag's, or the
        edge fit's).
    tag_id : int
        tag36h11 id (the known code).
    intrinsics : CameraIntrinsics, optional
        Lens model (the model is a homography after undistortion).
    iterations, sigma0_px, sigma_max_px : Gauss-Newton limits and the PSF's start/bound.
    band_cells : float
        Pixels up to this far beyond the quiet zone's outer border are fitted too.
    max_move_px : float
        A corner moving further from its start fails the fit.
    min_side_px : float
        Smaller tags are not fitted.
    floor_px : float
        Corner noise floor added to the covariance [px] (``DetectorConfig`` passes
        ``corner_floor_px``).
    """
    c = np.asarray(corners_px, dtype=np.float64)
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    if not np.all(np.isfinite(c)) or sides.min() < min_side_px:
        return _failed(c, "small")
    if gray.ndim != 2:
        return _failed(c, "not gray")
    h, w = gray.shape
    R = PSF_PX_PER_CELL
    N = int(np.clip(np.ceil(8.0 / (0.13 * sides.min())), 2, 4))
    pre = prefilter_cells(N, float(sides.min()))
    TT, SS = _planes(int(tag_id), pre)
    cu = _normalised(c, intrinsics)
    Hq = _homography(_QB, cu)
    lo, hi = -band_cells, 10.0 + band_cells
    box = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]])
    op = cv2.perspectiveTransform(box.reshape(-1, 1, 2), Hq).reshape(-1, 2)
    if not np.all(np.isfinite(op)):
        return _failed(c, "homography")
    opd = _distort(op, intrinsics)
    m = int(np.ceil(3 * sigma_max_px)) + 2
    x0, y0 = np.floor(opd.min(axis=0)).astype(int) - m
    x1, y1 = np.ceil(opd.max(axis=0)).astype(int) + m
    if x0 < 0 or y0 < 0 or x1 >= w or y1 >= h:
        return _failed(c, "border")
    pw, ph = x1 - x0 + 1, y1 - y0 + 1
    o = (np.arange(N) + 0.5) / N - 0.5
    us = (x0 + np.arange(pw)[:, None] + o[None, :]).ravel()
    vs = (y0 + np.arange(ph)[:, None] + o[None, :]).ravel()
    UU, VV = np.meshgrid(us, vs)
    sub = _normalised(np.column_stack([UU.ravel(), VV.ravel()]), intrinsics)
    c0, s0 = cu.mean(axis=0), 0.5 * float(sides.mean())
    Tn = np.array([[1 / s0, 0, -c0[0] / s0], [0, 1 / s0, -c0[1] / s0], [0, 0, 1.0]])
    sx, sy = ((sub - c0) / s0).astype(np.float32).T
    S3 = np.column_stack([sx, sy, np.ones_like(sx)])
    shape = (ph * N, pw * N)
    y = gray[y0:y1 + 1, x0:x1 + 1].astype(np.float64).ravel()
    pc = _normalised(np.column_stack([np.tile(np.arange(x0, x1 + 1), ph),
                                      np.repeat(np.arange(y0, y1 + 1), pw)]).astype(float),
                     intrinsics)
    pcx, pcy = ((pc - c0) / s0).T
    G = np.linalg.inv(Tn @ Hq)
    G = G / G[2, 2]
    sigma = float(sigma0_px)

    def boxdown(x: np.ndarray) -> np.ndarray:
        # INTER_AREA at an integer factor is the exact block mean (pixel footprint)
        return cv2.resize(x.astype(np.float32, copy=False), (pw, ph),
                          interpolation=cv2.INTER_AREA).astype(np.float64)

    def corners_of(G: np.ndarray) -> np.ndarray:
        H = np.linalg.inv(Tn) @ np.linalg.inv(G)
        return cv2.perspectiveTransform(_QB.reshape(-1, 1, 2), H).reshape(-1, 2)

    p_prev = cu
    wts = np.ones(ph * pw)
    use = None
    u2 = sigma * sigma                 # the PSF variance [px^2]: the unknown
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007
        g = [float(v) for v in G.ravel()]          # python floats: float32 arithmetic
        den = g[6] * sx + g[7] * sy + 1.0
        qx = (g[0] * sx + g[1] * sy + g[2]) / den
        qy = (g[3] * sx + g[4] * sy + g[5]) / den
        mx = ((qx + PSF_PAD_CELLS) * R - 0.5).reshape(shape)
        my = ((qy + PSF_PAD_CELLS) * R - 0.5).reshape(shape)
        TTv = cv2.remap(TT, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        SSv = [cv2.remap(Sk, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
               for Sk in SS]
        Tv = TTv[..., 0]
        sN = sigma * N
        BT = boxdown(_blur(Tv, sN)).ravel()
        BS = [boxdown(_blur(Sk[..., 0], sN)).ravel() for Sk in SSv]
        if use is None or it <= 3:
            # the fitted pixels: centres inside the band (model cells), frozen after
            # the third step so that the objective stays smooth
            dp = G[2, 0] * pcx + G[2, 1] * pcy + 1.0
            qpx = (G[0, 0] * pcx + G[0, 1] * pcy + G[0, 2]) / dp
            qpy = (G[1, 0] * pcx + G[1, 1] * pcy + G[1, 2]) / dp
            use = (qpx > lo) & (qpx < hi) & (qpy > lo) & (qpy < hi)
            if use.sum() < 64:
                return _failed(c, "pixels")
        A = np.column_stack([np.ones(use.sum()), BT[use], *(b_[use] for b_ in BS)])
        ww = wts[use]
        Aw = A * ww[:, None]
        try:
            # least squares (minimum norm): a side whose surround no fitted pixel sees
            # (a sharp tag's thin band) leaves its level at 0 instead of a singular solve
            lin = np.linalg.lstsq(Aw, y[use] * ww, rcond=None)[0]
        except np.linalg.LinAlgError:
            return _failed(c, "levels")
        a, b, cs = lin[0], lin[1], lin[2:]
        if not b > 1.0:
            return _failed(c, "contrast")
        r = y[use] - A @ lin
        fb = float(b) * R
        gx = (fb * TTv[..., 1] + sum(float(ck) * R * Sk[..., 1]
                                     for ck, Sk in zip(cs, SSv, strict=True))).ravel()
        gy = (fb * TTv[..., 2] + sum(float(ck) * R * Sk[..., 2]
                                     for ck, Sk in zip(cs, SSv, strict=True))).ravel()
        ex, ey = gx / den, gy / den
        qq = ex * qx + ey * qy
        J8 = np.concatenate([ex[:, None] * S3, ey[:, None] * S3, -qq[:, None] * S3[:, :2]],
                            axis=1).reshape(shape + (8,))
        # the Jacobian (step direction and covariance only) boxed first, then blurred on
        # the pixel grid: N^2 fewer samples than the model itself
        Jp = _blur(boxdown(J8).astype(np.float32), sigma).reshape(-1, 8)[use] \
            .astype(np.float64)
        mod = float(b) * Tv + sum(float(ck) * Sk[..., 0] for ck, Sk in zip(cs, SSv, strict=True))
        du = 0.02                      # [px^2]
        u_lo = max(u2 - du, 0.0)
        Js = (boxdown(_blur(mod, np.sqrt(u2 + du) * N)).ravel()[use]
              - boxdown(_blur(mod, np.sqrt(u_lo) * N)).ravel()[use]) / (u2 + du - u_lo)
        Jall = np.column_stack([Jp, Js, A])
        s_r = 1.4826 * float(np.median(np.abs(r))) + 1e-6
        k = 2.5 * s_r
        wr = np.where(np.abs(r) <= k, 1.0, k / np.maximum(np.abs(r), 1e-12))
        wts = np.ones(ph * pw)
        wts[use] = np.sqrt(wr)
        ww = wts[use]
        Jw = Jall * ww[:, None]
        JtJ = Jw.T @ Jw
        nu = JtJ.shape[0]
        try:
            step = np.linalg.solve(JtJ + 1e-9 * np.eye(nu), Jw.T @ (r * ww))
        except np.linalg.LinAlgError:
            return _failed(c, "singular")
        if u2 <= 0.0 and step[8] < 0.0:
            # the PSF variance at its bound 0 and pushed below: solve without it
            keep = np.r_[0:8, 9:nu]
            try:
                sk = np.linalg.solve(JtJ[np.ix_(keep, keep)] + 1e-9 * np.eye(nu - 1),
                                     (Jw.T @ (r * ww))[keep])
            except np.linalg.LinAlgError:
                return _failed(c, "singular")
            step = np.r_[sk[:8], 0.0, sk[8:]]
        if not np.all(np.isfinite(step)):
            return _failed(c, "step")
        G_new = G + np.append(step[:8], 0.0).reshape(3, 3)
        u2 = float(np.clip(u2 + step[8], 0.0, sigma_max_px ** 2))
        sigma = float(np.sqrt(u2))
        try:
            p_new = corners_of(G_new)
        except np.linalg.LinAlgError:
            return _failed(c, "singular")
        if not np.all(np.isfinite(p_new)):
            return _failed(c, "diverged")
        moved = float(np.max(np.abs(p_new - p_prev)))
        G, p_prev = G_new, p_new
        if np.max(np.linalg.norm(p_new - cu, axis=1)) > max_move_px:
            return _failed(c, "moved")
        if moved < 5e-4 and abs(step[8]) < 2e-3 * max(sigma, 0.1):
            break
    out = _distort(p_prev, intrinsics)
    # disagreeing pixels around each black-square corner (model cells)
    outl = np.abs(r) > np.maximum(4 * s_r, 0.25 * b)
    qu, qv = qpx[use], qpy[use]
    co = []
    for cx_, cy_ in _QB:
        near = (np.abs(qu - cx_) < 2.5) & (np.abs(qv - cy_) < 2.5)
        co.append(float(outl[near].mean()) if near.any() else 1.0)
    srt = sorted(co)
    # one corner disagreeing, the others not (a model mismatch spreads over all four)
    status = "occluded" if srt[3] > 0.03 and srt[3] > 3.0 * srt[2] + 0.02 else "ok"
    # covariance: s^2 (J^T W J)^-1 of the unknowns -> corners (numerical Jacobians)
    dof = max(int(use.sum()) - JtJ.shape[0], 1)
    s2 = float(np.sum((r * ww) ** 2)) / dof
    # unknowns no fitted pixel depends on (an unseen side's surround level) are left
    # out of the inverse: their rows and columns of J^T W J are zero
    dg = np.diag(JtJ)
    seen = np.flatnonzero(dg > 1e-12 * float(dg.max()))
    try:
        if not np.all(np.isin(np.arange(8), seen)):
            raise np.linalg.LinAlgError
        C = s2 * np.linalg.inv(JtJ[np.ix_(seen, seen)])[:8, :8]
    except np.linalg.LinAlgError:
        return _failed(c, "covariance")
    D = np.zeros((8, 8))
    for j in range(8):
        e = np.zeros(9)
        e[j] = 1e-7
        D[:, j] = ((corners_of(G + e.reshape(3, 3)) - p_prev) / 1e-7).ravel()
    Dd = np.zeros((8, 8))             # undistorted -> distorted pixels, per corner
    for i in range(4):
        for j in range(2):
            e = np.zeros((1, 2))
            e[0, j] = 1e-5
            Dd[2 * i:2 * i + 2, 2 * i + j] = ((_distort(p_prev[i:i + 1] + e, intrinsics)
                                               - out[i:i + 1]) / 1e-5).ravel()
    M = Dd @ D
    cov = M @ C @ M.T + floor_px ** 2 * np.eye(8)
    # the PSF estimate: the fitted image-space Gaussian and the textures' prefilter
    # (``pre`` cells at the tag's mean cell size; the textures carry it in the tag plane)
    pre_px = pre * float(sides.mean()) / 8.0
    sigma_psf = float(np.sqrt(u2 + pre_px * pre_px))
    return TagFit(out, status, sigma_psf, float(np.sqrt(np.mean((r * ww) ** 2))), s_r,
                  tuple(co), (float(a), float(a + b), float(a + b + np.mean(cs))),
                  0.5 * (cov + cov.T), it)
