"""Corner covariance of one tag from the whole-tag fit's own residuals and Jacobian.

The whole-tag fit (:func:`~tpods_vision.vision.detection.refine.fit_tag_model`) models
the pixels inside the quiet zone as ``I = a + sum_k b_k M_k(G p) + n``: the tag's known
code texture M_k (blur levels k) seen through the homography G (8 parameters, model
cells <- normalised undistorted pixels), black level a and blur weights b_k >= 0
linear. At its solution this module evaluates the model once more, on the fit's own
pixels and N x N sub-samples (:func:`~tpods_vision.vision.detection.refine.tag_samples`,
N from ``refine.MODEL_SPACING_CELLS``; the compiled pass
:func:`~tpods_vision.vision.detection._kernels.model_accumulate`), and forms the
Gauss-Newton covariance of the 8 + 1 + K' unknowns (K' the blur weights the NNLS keeps
positive),

    C_theta = s^2 (A^T A)^-1,   A = [d model / d G,  1,  M_k'],
    s^2 = |r|^2 / (P - 8 - 1 - K'),

with r the P residuals [grey levels]: s is the measured pixel noise plus whatever of
the image the model does not explain (texture filtering, blur mismatch, motion
during the exposure), so a tag on a noisy, blurred or smeared image gets a larger
covariance than a sharp one, and a small or oblique tag (few pixels, short edges) a
larger one than a big frontal one, through A. The G block is propagated to the four
corners (numerical Jacobians of the corners of G, then of the lens distortion):
``cov = M C_G M^T + floor_px^2 I`` (8 x 8, distorted pixels, u0, v0, u1, v1, ...).

What the residuals cannot show is a bias common to every realisation of the noise
(the renderer's own rasterisation and the fit's model error): ``floor_px``. The
residual part assumes white pixel noise: it is tested against the spread of the fitted
corners over independent noise realisations at fixed geometry
(tests/test_corner_cov.py).

Not modelled: the motion during the exposure. A real smear shows in the residuals (s
grows); the renderer draws one instant per frame while no image point moves 0.5 px or
more during the exposure (``rendering.renderer``, ``blur_step_px``), which covers the
testbed's relative speeds (< 0.1 px over 10 ms on the sinusoid), so no separate term is
added for it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import nnls

from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.detection import refine


@dataclass(frozen=True)
class FitCovariance:
    """The corner covariance of one tag and the fit quality behind it.

    Attributes
    ----------
    corner_cov : ndarray (8, 8)
        Corner covariance [px^2] (u0, v0, u1, v1, ...), floor included.
    noise_grey : float
        Residual standard deviation s [grey levels].
    pixels : int
        Pixels in the fit (P).
    dof : int
        P minus the unknowns.
    """

    corner_cov: np.ndarray
    noise_grey: float
    pixels: int
    dof: int


def fit_covariance(gray: np.ndarray, corners_px: np.ndarray, tag_id: int,
                   intrinsics: CameraIntrinsics | None = None, floor_px: float = 0.0,
                   margin_px: float = 0.75, min_side_px: float = 8.0
                   ) -> FitCovariance | None:
    """The corner covariance of the whole-tag fit at ``corners_px`` (module doc).

    ``gray`` (H, W) uint8, ``corners_px`` (4, 2) the fitted corners (distorted pixels,
    ArUco order). The pixels are those the fit uses: centres more than ``margin_px``
    inside the quiet zone's outer border. None when the tag is too small, touches the
    image border, has too few pixels or a singular Jacobian (no measured covariance:
    the caller keeps its configured one), or when the compiled kernel is missing.
    """
    kern = refine._kernels
    if kern is None:                                     # pragma: no cover
        return None
    c = np.asarray(corners_px, dtype=np.float64)
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        return None
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    if sides.min() < min_side_px:
        return None
    # the fit's own pixels and sub-samples (refine.tag_samples: N from
    # refine.MODEL_SPACING_CELLS, as the fit that gave the corners)
    ts = refine.tag_samples(gray, c, intrinsics, margin_px)
    if ts is None:
        return None
    P, N, H, img, sx, sy = ts.pixels, ts.n_sub, ts.H_img_q, ts.img, ts.sx, ts.sy
    c0, s0 = ts.c0, ts.s0
    Tn = np.array([[1.0 / s0, 0.0, -c0[0] / s0], [0.0, 1.0 / s0, -c0[1] / s0],
                   [0.0, 0.0, 1.0]])
    G = np.linalg.inv(Tn @ H)
    G = G / G[2, 2]
    tex = refine._model_texture(int(tag_id))
    K = tex.shape[2] // 3
    m = np.empty((P, K))
    j = np.empty((P, K, 8))
    off = refine.MODEL_QUIET_CELLS - 1 + refine._MODEL_PAD_CELLS
    kern.model_accumulate(tex, np.ascontiguousarray(G.ravel()), np.ascontiguousarray(sx),
                          np.ascontiguousarray(sy), N * N, float(refine.MODEL_PX_PER_CELL),
                          float(off), m, j)
    # the levels at this G as the fit solves them (black level free, weights >= 0)
    mm, im = m.mean(axis=0), img.mean()
    bk = nnls(m - mm, img - im)[0]
    a0 = im - mm @ bk
    r = img - a0 - m @ bk
    act = bk > 0
    A = np.column_stack([np.einsum("pkc,k->pc", j, bk), np.ones(P), m[:, act]])
    dof = P - A.shape[1]
    if dof < 16:
        return None
    s2 = float(r @ r) / dof
    try:
        C = s2 * np.linalg.inv(A.T @ A)[:8, :8]
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(C)):
        return None
    Tn_inv = np.linalg.inv(Tn)

    def corners_of(Gm: np.ndarray) -> np.ndarray:
        Hm = Tn_inv @ np.linalg.inv(Gm)
        return cv2.perspectiveTransform(refine._Q_BLACK.reshape(-1, 1, 2), Hm).reshape(-1, 2)

    p = corners_of(G)
    D = np.zeros((8, 8))
    for k in range(8):
        e = np.zeros(9)
        e[k] = 1e-7
        D[:, k] = ((corners_of(G + e.reshape(3, 3)) - p) / 1e-7).ravel()
    Dd = np.eye(8)
    if intrinsics is not None and np.any(intrinsics.D):
        out = refine._distort(p, intrinsics)
        for i in range(4):
            for k in range(2):
                e = np.zeros((1, 2))
                e[0, k] = 1e-5
                Dd[2 * i:2 * i + 2, 2 * i + k] = ((refine._distort(p[i:i + 1] + e, intrinsics)
                                                   - out[i:i + 1]) / 1e-5).ravel()
    Mc = Dd @ D
    cov = Mc @ C @ Mc.T + floor_px ** 2 * np.eye(8)
    return FitCovariance(0.5 * (cov + cov.T), float(np.sqrt(s2)), P, int(dof))

