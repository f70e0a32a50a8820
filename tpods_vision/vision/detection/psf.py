"""Whole-tag model fit with an estimated optical blur and an unknown surround
(``fit_tag_psf``), with a fit-quality record and a corner covariance per tag.

Why. :func:`~tpods_vision.vision.detection.refine.fit_tag_model` blurs its model in
the tag plane by at most 0.2 cells and takes everything up to the quiet zone's outer
border as the known white: a lens PSF of sigma 0.7 px (or 1.5 px) is wider than its
blur planes, and the grey module surface beyond the quiet zone bleeds into the quiet
zone. Both bias the fitted tag to look smaller: +2.8 +- 0.6 mm per metre of range at
sigma 0.7, +7.2 +- 1.1 mm/m at 1.5 on independent images (cv2-blurred analytic tags,
bench/detection_blur.py's 27 independent images per sigma), worse than the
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

Blur test (the auto mode, :func:`refine_auto`; :func:`blurred_beyond`). The default
fit's assumptions (blur up to 0.2 cell in the tag plane, white up to the quiet zone's
outer border) hold on sharp tags and fail under a lens PSF; this fit is right on both
but ~5x the cost. So the default fit runs first, and with the homography of its
corners held, this fit's model (T and S_k, the levels solved linearly) is evaluated at
two image Gaussians, s -+ 0.05 px with s = sqrt(sigma_t^2 - prefilter px^2): a lower
residual at s + 0.05 puts the residual's least (the PSF estimate) above sigma_t, and
the tag is re-fitted by :func:`fit_tag_psf` from those corners. Its cost is one
texture sampling of the five planes and two blurred, boxed model evaluations with a
6-unknown linear solve (no Gauss-Newton step, no Jacobian); the sub-samples'
undistortion is the camera's remembered map (as ``fit_tag_model``'s).
The threshold sigma_t = ``BLUR_SWITCH_PX`` = 0.4 px comes from exact area-integral
images (:mod:`tpods_vision.testing.exact_tags`: undistorted QVGA, a 120 mm grey face
around the tag, 1 DN noise, 24 tags at 0.3-0.8 m and 0-45 deg), not from the bench's
renders: the default fit's range bias there is +0.03 +- 0.07 mm/m sharp, +0.07 +- 0.04
at sigma 0.2 px, +0.16 +- 0.04 at 0.3, +0.40 +- 0.09 at 0.4, +1.08 +- 0.23 at 0.5,
+2.06 +- 0.41 at 0.6, +3.27 +- 0.62 at 0.7: 0.4 px is the largest sigma measured at
which it stays inside the 0.5 mm/m budget, and the PSF fit's own hand-over
(``DetectorConfig.psf_sharp_px`` = 0.4: below it the default fit is used anyway).
On those images the estimate (:func:`estimate_blur_px`) is within 0.02 px of the PSF
from 0.4 to 1.0 px (0.405, 0.503, 0.600, 0.697, 0.989 mean) and the test is taken on
0 of 24 tags at sigma <= 0.3, 23 of 24 at 0.4, all at 0.5 and above.
On the ideal profile's sharp renders the image Gaussian found is 0-0.16 px on top of
the prefilter for tags facing the camera up to ~60 deg, so the test is not taken there
(tests/test_detection_auto.py), and the ideal profile's eval summaries (``eval.py
--profiles ideal --only vision --duration-scale 0.3 --json``) are the same with the
auto mode on. It is taken on 4 of 499 tags of bench/detection_blur.py's sharp renders:
side faces at ~77 deg and 0.3 m (short side 8-11 px against 44 px), which the
renderer's mipmapped (isotropically filtered) texture draws blurred, 0.40-0.48 px by
this estimate (0.41-0.50 px by the PSF fit, which then keeps them: range bias -0.204
+- 0.030 mm/m over the 499 against the default fit's -0.200 +- 0.030).
Cost (CPU per detected tag, rendered QVGA 0.25-0.8 m, one process alternating the
three, load ~19): sharp: default fit 1.47 ms, the test 1.31, the auto mode 2.63 (+80 %);
sigma 0.7: 1.45, 1.68, 21.8 (the PSF fit on every tag); sigma 1.5: 3.32, 2.29, 42.0.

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
0.7, 1.5 px; the estimated sigma within 0.03 px of the true one. The auto mode
(:func:`refine_auto`) on the same rendered tags: -0.128 +- 0.026 mm/m at sigma 0.7 (362
tags, all switched), -0.176 +- 0.024 at 1.5 (257, all switched), -0.204 +- 0.030 sharp
(499, 4 switched; the default fit's tags and bits otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.detection.records import Detection, DetectorConfig
from tpods_vision.vision.detection.refine import (
    _distort,
    _homography,
    _normalised,
    _undistorted_block,
    refine_corners,
)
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


@dataclass(frozen=True)
class _Block:
    """The pixels and sub-samples of one tag for the PSF model (:func:`_tag_block`)."""

    n_sub: int
    pre_cells: float
    TT: np.ndarray
    SS: tuple
    cu: np.ndarray
    Tn: np.ndarray
    G: np.ndarray
    sx: np.ndarray
    sy: np.ndarray
    pcx: np.ndarray
    pcy: np.ndarray
    lo: float
    hi: float
    pw: int
    ph: int
    shape: tuple
    y: np.ndarray


def _tag_block(gray: np.ndarray, c: np.ndarray, tag_id: int,
               intrinsics: CameraIntrinsics | None, band_cells: float,
               sigma_max_px: float) -> _Block | str:
    """The PSF model's data for corners ``c`` (finite, sides >= 8 px): N x N sub-samples
    a pixel (N = clip(ceil(8 / (0.13 side)), 2, 4)), the textures prefiltered for that
    N, the block of pixels around the quiet zone's outer border + ``band_cells`` with a
    margin of 3 ``sigma_max_px`` + 2 px for the blur, the pixels' grey levels, their
    sub-samples and centres undistorted and normalised about the tag, and the
    normalised image -> model cells homography G of the corners. A failure reason
    ("homography", "border") instead when the border's image is not finite or the
    block leaves the image."""
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    h, w = gray.shape
    N = int(np.clip(np.ceil(8.0 / (0.13 * sides.min())), 2, 4))
    pre = prefilter_cells(N, float(sides.min()))
    TT, SS = _planes(int(tag_id), pre)
    cu = _normalised(c, intrinsics)
    Hq = _homography(_QB, cu)
    lo, hi = -band_cells, 10.0 + band_cells
    box = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]])
    op = cv2.perspectiveTransform(box.reshape(-1, 1, 2), Hq).reshape(-1, 2)
    if not np.all(np.isfinite(op)):
        return "homography"
    opd = _distort(op, intrinsics)
    m = int(np.ceil(3 * sigma_max_px)) + 2
    x0, y0 = np.floor(opd.min(axis=0)).astype(int) - m
    x1, y1 = np.ceil(opd.max(axis=0)).astype(int) + m
    if x0 < 0 or y0 < 0 or x1 >= w or y1 >= h:
        return "border"
    pw, ph = x1 - x0 + 1, y1 - y0 + 1
    # the sub-samples undistorted (the camera's remembered map, the same numbers as
    # _normalised of each point) as an image-like (ph N, pw N) grid, x fastest
    sub = _undistorted_block(intrinsics, N, x0, y0, x1, y1).reshape(ph, pw, N, N, 2) \
        .transpose(0, 2, 1, 3, 4).reshape(-1, 2)
    c0, s0 = cu.mean(axis=0), 0.5 * float(sides.mean())
    Tn = np.array([[1 / s0, 0, -c0[0] / s0], [0, 1 / s0, -c0[1] / s0], [0, 0, 1.0]])
    sx, sy = ((sub - c0) / s0).astype(np.float32).T
    y = gray[y0:y1 + 1, x0:x1 + 1].astype(np.float64).ravel()
    pc = _undistorted_block(intrinsics, 1, x0, y0, x1, y1).reshape(-1, 2)
    pcx, pcy = ((pc - c0) / s0).T
    G = np.linalg.inv(Tn @ Hq)
    return _Block(N, pre, TT, SS, cu, Tn, G / G[2, 2], sx, sy, pcx, pcy, lo, hi, int(pw),
                  int(ph), (ph * N, pw * N), y)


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
    b = _tag_block(gray, c, tag_id, intrinsics, band_cells, sigma_max_px)
    if isinstance(b, str):
        return _failed(c, b)
    R, N, pre, TT, SS = PSF_PX_PER_CELL, b.n_sub, b.pre_cells, b.TT, b.SS
    cu, Tn, sx, sy, pcx, pcy = b.cu, b.Tn, b.sx, b.sy, b.pcx, b.pcy
    lo, hi, pw, ph, shape, y = b.lo, b.hi, b.pw, b.ph, b.shape, b.y
    S3 = np.column_stack([sx, sy, np.ones_like(sx)])
    G = b.G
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


#: the blur test's image-space PSF sigma [px] above which the default whole-tag fit's
#: assumptions fail (:func:`blurred_beyond`; its choice: module doc, "Blur test")
BLUR_SWITCH_PX = 0.4
#: half-step in sigma [px] of the blur test's slope
_BLUR_STEP_PX = 0.05


def _blur_residuals(b: _Block, sigmas) -> np.ndarray:
    """Sum of squared residuals of the PSF model at the block's fixed homography for
    each PSF sigma [px] of ``sigmas``, the levels (a, b, c_k) solved linearly each time
    (the model of the module doc with the homography held: only sigma and the levels)."""
    R = PSF_PX_PER_CELL
    g = [float(v) for v in b.G.ravel()]
    den = g[6] * b.sx + g[7] * b.sy + 1.0
    mx = (((g[0] * b.sx + g[1] * b.sy + g[2]) / den + PSF_PAD_CELLS) * R - 0.5).reshape(b.shape)
    my = (((g[3] * b.sx + g[4] * b.sy + g[5]) / den + PSF_PAD_CELLS) * R - 0.5).reshape(b.shape)
    planes = [cv2.remap(P[..., 0], mx, my, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE) for P in (b.TT, *b.SS)]
    G = b.G
    dp = G[2, 0] * b.pcx + G[2, 1] * b.pcy + 1.0
    qpx = (G[0, 0] * b.pcx + G[0, 1] * b.pcy + G[0, 2]) / dp
    qpy = (G[1, 0] * b.pcx + G[1, 1] * b.pcy + G[1, 2]) / dp
    use = (qpx > b.lo) & (qpx < b.hi) & (qpy > b.lo) & (qpy < b.hi)
    y = b.y[use]
    out = np.empty(len(sigmas))
    for i, s in enumerate(sigmas):
        cols = [cv2.resize(_blur(P, float(s) * b.n_sub), (b.pw, b.ph),
                           interpolation=cv2.INTER_AREA).ravel()[use] for P in planes]
        A = np.column_stack([np.ones(len(y)), *cols]).astype(np.float64)
        # the normal equations (minimum norm: a side no fitted pixel sees keeps 0)
        lin = np.linalg.lstsq(A.T @ A, A.T @ y, rcond=None)[0]
        out[i] = float(np.sum((y - A @ lin) ** 2))
    return out


def _blur_block(gray: np.ndarray, corners_px: np.ndarray, tag_id: int,
                intrinsics: CameraIntrinsics | None, sigma_max_px: float
                ) -> tuple[_Block, float] | None:
    """:func:`_tag_block` for the blur test (band 0.15 cell beyond the quiet zone, as
    the PSF fit) and the textures' prefilter in px (at the mean cell size); None where
    the PSF fit would fail for the same reason."""
    c = np.asarray(corners_px, dtype=np.float64)
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    if gray.ndim != 2 or not np.all(np.isfinite(c)) or sides.min() < 8.0:
        return None
    b = _tag_block(gray, c, tag_id, intrinsics, -0.15, sigma_max_px)
    return None if isinstance(b, str) else (b, b.pre_cells * float(sides.mean()) / 8.0)


def estimate_blur_px(gray: np.ndarray, corners_px: np.ndarray, tag_id: int,
                     intrinsics: CameraIntrinsics | None = None,
                     sigma_max_px: float = 2.0) -> float:
    """The image-space PSF sigma [px] that best explains the tag's pixels with the
    homography of ``corners_px`` held (module doc, "Blur test"): the residual of the
    PSF model on a grid of sigma (0 to ``sigma_max_px`` in 0.1 px steps), refined by
    the parabola through the least and its two neighbours. NaN when the tag cannot be
    modelled (too small, at the image border). Like ``TagFit.sigma_px`` it includes
    the textures' prefilter, ``hypot(sigma_fit, prefilter px)``, so it does not go
    below the prefilter (0.15-0.35 px). For tests and reports; the detector's test is
    :func:`blurred_beyond` (two model evaluations)."""
    bp = _blur_block(gray, corners_px, tag_id, intrinsics, sigma_max_px)
    if bp is None:
        return float("nan")
    b, pre_px = bp
    s = np.arange(0.0, sigma_max_px + 1e-9, 0.1)
    r = _blur_residuals(b, s)
    k = int(np.argmin(r))
    fit = float(s[k])
    if 0 < k < len(s) - 1:
        d2 = r[k - 1] - 2.0 * r[k] + r[k + 1]
        if d2 > 0:
            fit += 0.05 * (r[k - 1] - r[k + 1]) / d2
    return float(np.hypot(fit, pre_px))


def blurred_beyond(gray: np.ndarray, corners_px: np.ndarray, tag_id: int,
                   intrinsics: CameraIntrinsics | None = None,
                   sigma_px: float = BLUR_SWITCH_PX) -> bool:
    """True when the tag's image is blurred beyond ``sigma_px`` (image-space Gaussian
    PSF sigma [px]): the PSF model's residual at the held homography of ``corners_px``
    falls from s - 0.05 to s + 0.05 px, s = sqrt(sigma_px^2 - prefilter px^2) (the image
    Gaussian that the textures' prefilter makes ``sigma_px``), i.e. its least lies above
    (the residual against sigma has one least on blurred edges; module doc, "Blur
    test"). False when the tag cannot be modelled (too small, at the image border):
    the PSF fit would fail on it too."""
    bp = _blur_block(gray, corners_px, tag_id, intrinsics, sigma_px + _BLUR_STEP_PX + 0.5)
    if bp is None:
        return False
    b, pre_px = bp
    # the image Gaussian on top of the textures' prefilter that makes sigma_px in all
    st = float(np.sqrt(max(sigma_px * sigma_px - pre_px * pre_px, 0.0)))
    lo, hi = _blur_residuals(b, (max(st - _BLUR_STEP_PX, 0.0), st + _BLUR_STEP_PX))
    return bool(hi < lo)


def refine_auto(gray: np.ndarray, d: Detection, intrinsics: CameraIntrinsics | None,
                cfg: DetectorConfig, switch_px: float = BLUR_SWITCH_PX,
                edge_on_failure: bool = True) -> Detection | None:
    """One detection through the default whole-tag fit, re-fitted by the PSF fit when
    the tag is blurred beyond ``switch_px`` (module doc, "Blur test").

    ``fit_tag_model`` from ``d``'s corners (the detector's ``_safe_model_fit``); then
    :func:`blurred_beyond` at its corners (at ``d``'s if it could not fit): if true,
    the detection is the PSF fit's from those corners, with its covariance, sharp-tag
    hand-over, occlusion rule and dropped failures (the detector's ``_psf_fit`` with
    ``cfg``: None when dropped); else ``d`` with the default fit's corners, or, when
    that could not fit, by ``cfg.model_failure``: "drop" -> None, "keep" -> the edge
    fit's corners (``edge_on_failure`` and ``cfg.edge_refine``; the detector's direct
    path) or ``d`` as it is. On a tag that is not switched the result is the default
    detector's, bit for bit.
    """
    from tpods_vision.vision.detection.backends import _psf_fit, _safe_model_fit

    c = _safe_model_fit(gray, d, intrinsics)
    if blurred_beyond(gray, c, d.tag_id, intrinsics, switch_px):
        return _psf_fit(gray, replace(d, corners_px=c), intrinsics, cfg)
    if not np.array_equal(c, d.corners_px):
        return replace(d, corners_px=c)
    if cfg.model_failure == "drop":
        return None
    if edge_on_failure and cfg.edge_refine:
        return replace(d, corners_px=refine_corners(gray, d.corners_px, intrinsics))
    return d
