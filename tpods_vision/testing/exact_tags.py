"""Tag images by the exact area integral (an independent truth for the renderer and the
corner refinement, with no sampling phase of its own).

The scene is piecewise constant on the tag plane: the tag36h11 black square and code
(``black``), its white quiet zone (``white``), a rectangle of module face around it
(``face``) and ``background`` beyond. Its image through a camera (pinhole, and
OpenCV's distortion if the intrinsics have one) is

    I(p) = [box * G_sigma * L](p)

with L the radiance in the image plane, G_sigma an isotropic Gaussian PSF of sigma px
and ``box`` the pixel's unit square (OpenCV: pixel centres at integers, pixel (i, j)
covering [i - 1/2, i + 1/2] x [j - 1/2, j + 1/2]).

How. Each region's boundary is mapped into the image (straight in the tag plane; under
distortion a curve, followed by chords of at most ``chord_px``; the sagitta of a
chord of length c on a curve of radius r is c^2 / (8 r), < 1e-4 px here) and its
exact coverage of every cell of a grid is computed by Green's theorem: for a closed
polygon, the signed area inside cell (i, j) is the sum over its boundary pieces,
cut at every grid line, of ``dx * (y_mid - (j - 1/2))`` for the piece inside cell
(i, j) plus ``dx`` for every cell of column i above it (``y`` smaller): the integral
of ``clamp(y - (j - 1/2), 0, 1) dx`` around the boundary, which is exact for
straight pieces. Without blur the grid is the pixel grid (the exact box integral).
With blur the coverage is computed on an F x F sub-grid per pixel (the exact box
integral over each sub-cell), blurred by ``cv2.GaussianBlur`` at sigma F sub-cells and
block-averaged back to pixels (exact; box and Gaussian commute). The sub-cell box adds
(1/F)^2 / 12 px^2 to the PSF's variance, symmetric, so no edge moves.
"""

from __future__ import annotations

import cv2
import numpy as np

from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.tagfamily import TAG_CELLS, tag_image


def polygon_coverage(poly: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Area of polygon ``poly`` (K, 2) (x, y grid units, closed implicitly, simple, any
    orientation) inside each cell of a grid (H, W); cell (i, j) is
    [i - 1/2, i + 1/2] x [j - 1/2, j + 1/2] (column i, row j). float64 (H, W), in [0, 1].

    Exact for straight edges (module doc); the edges may be of any length.
    """
    H, W = shape
    p = np.asarray(poly, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3 or not np.all(np.isfinite(p)):
        raise ValueError("polygon_coverage: poly must be a finite (K >= 3, 2) array")
    a, b = p, np.roll(p, -1, axis=0)
    d = b - a
    # crossing parameters of every edge with the grid lines x = k + 1/2, y = k + 1/2
    ts = [np.zeros(len(a)), np.ones(len(a))]
    t_all = []
    for ax in (0, 1):
        lo = np.minimum(a[:, ax], b[:, ax])
        hi = np.maximum(a[:, ax], b[:, ax])
        k0 = np.ceil(lo - 0.5).astype(np.int64)
        k1 = np.floor(hi - 0.5).astype(np.int64)
        n = np.maximum(k1 - k0 + 1, 0)
        n[np.abs(d[:, ax]) < 1e-300] = 0
        e = np.repeat(np.arange(len(a)), n)
        k = np.repeat(k0, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
        t_all.append((e, (k + 0.5 - a[e, ax]) / d[e, ax]))
    e_all = np.concatenate([np.arange(len(a)), np.arange(len(a))] + [e for e, _ in t_all])
    t_cat = np.concatenate(ts + [t for _, t in t_all])
    order = np.lexsort((t_cat, e_all))
    e_s, t_s = e_all[order], np.clip(t_cat[order], 0.0, 1.0)
    same = e_s[1:] == e_s[:-1]
    e0, ta, tb = e_s[:-1][same], t_s[:-1][same], t_s[1:][same]
    xa = a[e0, 0] + ta * d[e0, 0]
    xb = a[e0, 0] + tb * d[e0, 0]
    ym = a[e0, 1] + 0.5 * (ta + tb) * d[e0, 1]
    xm = 0.5 * (xa + xb)
    dx = xb - xa
    keep = np.abs(dx) > 0
    dx, xm, ym = dx[keep], xm[keep], ym[keep]
    i = np.floor(xm + 0.5).astype(np.int64)
    j = np.floor(ym + 0.5).astype(np.int64)
    ok = (i >= 0) & (i < W)
    dx, i, j, ym = dx[ok], i[ok], j[ok], ym[ok]
    acc = np.zeros((H + 1, W))
    inside = (j >= 0) & (j < H)
    np.add.at(acc, (j[inside], i[inside]), dx[inside] * (ym[inside] - (j[inside] - 0.5)))
    # the cells of column i above the piece (rows 0 .. j - 1) are crossed fully
    col = np.zeros((H + 1, W))
    np.add.at(col, (np.zeros_like(i), i), dx)
    np.add.at(col, (np.clip(j, 0, H), i), -dx)
    acc += np.cumsum(col, axis=0)
    cov = acc[:H]
    # orientation: a counter-clockwise polygon in (x right, y down) has negative
    # shoelace area here and positive coverage sums
    area2 = float(np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]))
    return cov if area2 < 0 else -cov


def _image_polyline(intr: CameraIntrinsics, T_c_g: np.ndarray, corners_g: np.ndarray,
                    chord_px: float) -> np.ndarray:
    """The image (N, 2) [px] of the tag-plane polygon ``corners_g`` (K, 2) [m], each
    straight side followed by chords short enough under the lens's distortion."""
    R, t = T_c_g[:3, :3], T_c_g[:3, 3]
    pts = []
    for k in range(len(corners_g)):
        a, b = corners_g[k], corners_g[(k + 1) % len(corners_g)]
        ends = np.array([a, b])
        P = np.column_stack([ends, np.zeros(2)]) @ R.T + t
        L = float(np.linalg.norm(np.diff(intr.project(P), axis=0)))
        n = max(int(np.ceil(L / chord_px)), 1) if np.any(intr.D) else 1
        s = np.arange(n)[:, None] / n
        q = a + s * (b - a)
        pts.append(q)
    q = np.concatenate(pts)
    P = np.column_stack([q, np.zeros(len(q))]) @ R.T + t
    if np.any(P[:, 2] <= 0):
        raise ValueError("exact_tag_image: part of the scene is behind the camera")
    return intr.project(P)


def exact_tag_image(intr: CameraIntrinsics, tag_id: int, edge_m: float, T_c_g: np.ndarray,
                    sigma_px: float = 0.0, *, black: float = 0.0, white: float = 1.0,
                    face: float = 0.35, background: float = 0.2,
                    face_m: tuple[float, float, float, float] | None = None,
                    quiet_cells: int = 1, sub: int = 8, chord_px: float = 0.05,
                    roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """float64 (H, W) image of one tag (module doc); no noise, no quantisation.

    Parameters
    ----------
    intr : CameraIntrinsics
        The camera (with its distortion).
    tag_id, edge_m : tag36h11 id and the black square's edge [m].
    T_c_g : (4, 4)
        Tag pose in the camera (tag frame: x right, y up, z out of the tag).
    sigma_px : float
        Gaussian PSF sigma [px] (0: none; the exact pixel-box integral).
    black, white, face, background : float
        Radiance of the black cells, the white cells and quiet zone, the face
        rectangle and everything else.
    face_m : (x0, x1, y0, y1) or None
        The face rectangle in the tag frame [m]; None: no face (background up to the
        quiet zone).
    quiet_cells : int
        White quiet zone around the black square [cells].
    sub : int
        Sub-cells per pixel axis with blur (F).
    chord_px : float
        Longest chord of a distorted edge [px].
    roi : (x0, y0, x1, y1) or None
        Only pixels x0..x1-1, y0..y1-1 are computed (the rest is ``background``);
        None: the whole image.
    """
    for name, v in (("sigma_px", sigma_px), ("edge_m", edge_m), ("chord_px", chord_px)):
        if not np.isfinite(v):
            raise ValueError(f"exact_tag_image: {name} must be finite, got {v!r}")
    if sigma_px < 0 or edge_m <= 0 or chord_px <= 0 or sub < 1:
        raise ValueError("exact_tag_image: sigma_px >= 0, edge_m > 0, chord_px > 0, sub >= 1")
    W, H = intr.size
    x0, y0, x1, y1 = roi if roi is not None else (0, 0, W, H)
    F = int(sub) if sigma_px > 0 else 1
    # work grid: sub-cells of the ROI plus a margin for the blur
    m = int(np.ceil(4.0 * sigma_px)) + 1 if sigma_px > 0 else 0
    gw, gh = (x1 - x0 + 2 * m) * F, (y1 - y0 + 2 * m) * F

    def grid(uv: np.ndarray) -> np.ndarray:
        return (uv - [x0 - m, y0 - m] + 0.5) * F - 0.5

    cell = edge_m / TAG_CELLS
    n = TAG_CELLS + 2 * quiet_cells
    half = n * cell / 2.0

    def cov_rect(xa: float, xb: float, ya: float, yb: float) -> np.ndarray:
        c = np.array([[xa, yb], [xb, yb], [xb, ya], [xa, ya]])
        return polygon_coverage(grid(_image_polyline(intr, T_c_g, c, chord_px)), (gh, gw))

    img = np.full((gh, gw), float(background))
    if face_m is not None:
        fx0, fx1, fy0, fy1 = face_m
        img += (face - background) * cov_rect(fx0, fx1, fy0, fy1)
        img += (white - face) * cov_rect(-half, half, -half, half)
    else:
        img += (white - background) * cov_rect(-half, half, -half, half)
    tex = tag_image(int(tag_id), px_per_cell=1, quiet_cells=quiet_cells)
    for r, c in zip(*np.nonzero(tex < 128), strict=True):
        # texture row r, column c: tag frame x from -half + c cell, y from half - r cell
        xa = -half + c * cell
        yb = half - r * cell
        img += (black - white) * cov_rect(xa, xa + cell, yb - cell, yb)
    if sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma_px * F, borderType=cv2.BORDER_REPLICATE)
        img = img.reshape(gh // F, F, gw // F, F).mean(axis=(1, 3))
    img = img[m:img.shape[0] - m or None, m:img.shape[1] - m or None]
    out = np.full((H, W), float(background))
    out[y0:y1, x0:x1] = img
    return out
