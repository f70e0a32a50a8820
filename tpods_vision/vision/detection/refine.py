"""Corner refinement: the edge-line refit (``refine_corners``) and the whole-tag image
model fit (``fit_tag_model``). Both take and return distorted pixel corners (4, 2) in
ArUco order, pixel centres at integers (OpenCV).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import nnls

try:
    from tpods_vision.vision.detection import _kernels
except ImportError:  # pragma: no cover - numba missing: the NumPy path
    _kernels = None

from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.detection.records import UNDISTORT_CRITERIA
from tpods_vision.vision.tagfamily import tag_image


def _normalised(uv: np.ndarray, intr: CameraIntrinsics | None) -> np.ndarray:
    """Pixels (N, 2) -> ideal (undistorted) pixel coordinates of the same K."""
    if intr is None or not np.any(intr.D):
        return uv
    return cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), intr.K, intr.D,
                               R=None, P=intr.K, criteria=UNDISTORT_CRITERIA).reshape(-1, 2)


def _distort(uv: np.ndarray, intr: CameraIntrinsics | None) -> np.ndarray:
    """Ideal pixel coordinates (N, 2) -> distorted pixels (inverse of _normalised)."""
    if intr is None or not np.any(intr.D):
        return uv
    x = np.column_stack([(uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy,
                         np.ones(len(uv))])
    return intr.project(x)


#: guards the module's caches (_UGRID and its lazy filling, _MODEL_PLANES, _MODEL_TEX)
#: for fits running in several threads: a lookup, an eviction and a build or fill are
#: one step, and callers keep their own reference to what they got (an entry evicted
#: afterwards stays valid for them). Held only for the dictionary work, the check of a
#: block and the filling of what is missing (after the first fits: microseconds).
_CACHE_LOCK = threading.RLock()

#: lazily filled maps of undistorted sub-sample coordinates, (intrinsics, N) -> array
#: (height, width, N * N, 2) float64 (NaN = not computed yet); bounded in entries and size
_UGRID: dict[tuple, np.ndarray] = {}
_UGRID_MAX_ENTRIES = 8
_UGRID_MAX_POINTS = 1_400_000          # per map (QVGA up to N = 4: 22 MB)


_OFFSETS: dict[int, np.ndarray] = {}


def _subsample_offsets(n: int) -> np.ndarray:
    """(N * N, 2) offsets of an N x N sub-sample grid in a pixel (x fastest; remembered
    per N, read-only)."""
    off = _OFFSETS.get(n)
    if off is None:
        o = (np.arange(n) + 0.5) / n - 0.5
        ox, oy = np.meshgrid(o, o)
        off = np.column_stack([ox.ravel(), oy.ravel()])
        off.flags.writeable = False
        off = _OFFSETS.setdefault(n, off)
    return off


def _undistorted_block(intr: CameraIntrinsics | None, n: int, x0: int, y0: int, x1: int,
                       y1: int) -> np.ndarray:
    """Ideal (undistorted) coordinates of the N x N sub-samples of every pixel in the
    block [x0, x1] x [y0, y1]: (y1 - y0 + 1, x1 - x0 + 1, N * N, 2), sub-samples in
    the order of :func:`_subsample_offsets`.

    The same numbers as ``_normalised`` of those points (``cv2.undistortPoints`` works
    point by point), computed once per camera model and remembered: the iterative
    undistortion of every sub-sample was 40 % of the whole-tag fit's time.
    """
    off = _subsample_offsets(n)
    if intr is None or not np.any(intr.D) or intr.width * intr.height * n * n \
            > _UGRID_MAX_POINTS:
        ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        pts = np.stack([xs, ys], axis=-1).astype(np.float64)[:, :, None, :] + off
        return _normalised(pts.reshape(-1, 2), intr).reshape(pts.shape)
    key = (intr, n)
    with _CACHE_LOCK:       # a block is returned whole: never one another thread fills
        grid = _UGRID.get(key)
        if grid is None:
            if len(_UGRID) >= _UGRID_MAX_ENTRIES:
                _UGRID.pop(next(iter(_UGRID)))
            grid = _UGRID[key] = np.full((intr.height, intr.width, n * n, 2), np.nan)
        blk = grid[y0:y1 + 1, x0:x1 + 1]
        miss = np.isnan(blk[:, :, 0, 0])
        if miss.any():
            ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
            pts = np.stack([xs[miss], ys[miss]], axis=-1).astype(np.float64)[:, None, :] \
                + off
            blk[miss] = _normalised(pts.reshape(-1, 2), intr).reshape(pts.shape)
    return blk      # filled entries are never written again (an evicted map stays valid)


def refine_corners(gray: np.ndarray, corners_px: np.ndarray,
                   intrinsics: CameraIntrinsics | None = None,
                   min_side_px: float = 12.0) -> np.ndarray:
    """Corners (4, 2) re-fitted from the four outer edges of the tag's black square.

    For each side, intensity profiles are sampled (bilinear) along the outward normal
    at about one sample per pixel along the central 76 % of the side, over
    +-min(0.8 cell, 2.5 px); the edge point is the centroid of the positive intensity
    gradient (dark inside -> bright outside), which is unbiased for a symmetric blur.
    Only outward dark-to-bright transitions count, so the data-bit edges inside and the
    white margin's outer border (both bright-to-dark outwards) do not pull the fit.
    Edge points are undistorted (if ``intrinsics``), a straight line is fitted to
    each side by total least squares (two passes, points beyond 3 robust sigmas
    dropped) and adjacent lines are intersected; the corners are distorted back.
    Tags with a side shorter than ``min_side_px`` (cells under 1.5 px), degenerate
    fits and moves over 1.5 px keep their input corners. On rendered QVGA
    frames this takes the corner RMS from 0.16-0.22 px (AprilTag 3) to 0.04-0.12 px
    up to 0.75 m (bench/pose.py). At 1-2 px per cell the profiles also see the code
    cells and the quiet zone's outer border, which bias the corners by 0.02-0.1 px on
    oblique tags; :func:`fit_tag_model` removes that.
    """
    c = np.asarray(corners_px, dtype=np.float64)
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    if sides.min() < min_side_px:
        return c
    g = gray.astype(np.float32)
    centre = c.mean(axis=0)
    lines = []
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        L = float(np.linalg.norm(b - a))
        d = (b - a) / L
        n = np.array([d[1], -d[0]])
        if n @ (0.5 * (a + b) - centre) < 0:
            n = -n
        cell = L / 8.0
        w = min(0.8 * cell, 2.5)
        ts = np.linspace(0.12, 0.88, max(int(0.76 * L), 6))
        offs = np.linspace(-w, w, 2 * int(np.ceil(w / 0.2)) + 1)
        base = a[None, :] + ts[:, None] * (b - a)[None, :]
        pts = base[:, None, :] + offs[None, :, None] * n[None, None, :]
        prof = cv2.remap(g, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
        grad = np.diff(prof, axis=1)
        mid = 0.5 * (offs[1:] + offs[:-1])
        gp = np.clip(grad, 0.0, None)
        wsum = gp.sum(axis=1)
        ok = wsum > 1e-6 * max(float(wsum.max()), 1e-12)
        if ok.sum() < 4:
            return c
        t_edge = (gp[ok] @ mid) / wsum[ok]
        edge = base[ok] + t_edge[:, None] * n[None, :]
        e = _normalised(edge, intrinsics)
        keep = np.ones(len(e), dtype=bool)
        for _ in range(2):
            m = e[keep].mean(axis=0)
            _, _, vt = np.linalg.svd(e[keep] - m, full_matrices=False)
            nn = vt[1]
            r = (e - m) @ nn
            sig = 1.4826 * np.median(np.abs(r[keep])) + 1e-9
            keep = np.abs(r) < 3.0 * sig + 0.02
            if keep.sum() < 4:
                return c
        lines.append((nn, float(m @ nn)))
    out = np.zeros((4, 2))
    for i in range(4):
        (n1, d1), (n2, d2) = lines[i - 1], lines[i]   # corner i: sides i-1 and i
        A = np.array([n1, n2])
        if abs(np.linalg.det(A)) < 1e-6:
            return c
        out[i] = np.linalg.solve(A, [d1, d2])
    out = _distort(out, intrinsics)
    if np.max(np.linalg.norm(out - c, axis=1)) > 1.5:
        return c
    return out


# Tag model fit (fit_tag_model): texture resolution, blur planes, quiet zone.
MODEL_PX_PER_CELL = 32        # texels per tag cell of the model textures
MODEL_BLURS_CELLS = (0.05, 0.1, 0.2)   # Gaussian blur [cells] of the model's planes
MODEL_QUIET_CELLS = 1         # white quiet zone around the black square [cells]
_MODEL_PAD_CELLS = 1
_MODEL_PLANES: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
_MODEL_PLANES_MAX = 32        # tag ids cached (5 MB each)
_MODEL_TEX: dict[int, np.ndarray] = {}
#: sub-sample spacing bound [cells] along the tag's shortest side (N = ceil(8 /
#: (spacing x side)), 2..8 a pixel axis). Rendered QVGA, 0.25-1.0 m, 0-60 deg, 110 tags
#: from AprilTag's corners (a one-off experiment; bench/detection_speed.py gives the 0.5 m
#: frames' figures): corner RMS 0.0347 px at 0.13 cell, 0.0357 at 0.2, 0.0369 at 0.25,
#: 0.048 at 0.3 (N = 1 on big tags); at 0.5 m 0.0245 / 0.0254 px. 0.2 cell takes a 20 px
#: tag from 16 to 4 sub-samples a pixel and a 30 px one from 9 to 4; tags of 31 px and
#: more (the 0.4 m stand-off of the closed loops) have N = 2 either way.
MODEL_SPACING_CELLS = 0.2
#: the stop [px]: no corner moved more than this in the last step (the steps shrink ~5x
#: per step, so the corners are within ~3e-4 px of convergence). 5e-3 px was tried: one
#: step fewer, but the corners then stop short of convergence on the side of AprilTag's
#: start, and the static-0.5m closed loop's yaw RMSE rose 27 % over seeds 11-18 (0.089
#: -> 0.113 deg, bench/seeds.py; 7 of 8 seeds worse)
MODEL_TOL_PX = 1e-3
#: coarse-to-fine: up to this many Gauss-Newton steps with one sample a pixel (its
#: centre) before the N x N fine steps, until a step moves no corner more than
#: MODEL_COARSE_TOL_PX; 0 = fine steps only. The fine steps decide the corners (same
#: fixed point): the coarse ones cost 1 / N^2 of a step and save about one fine step
#: from AprilTag's corners (0.15-0.2 px off).
MODEL_COARSE_STEPS = 3
MODEL_COARSE_TOL_PX = 0.03


def use_previous_fit_settings() -> None:
    """Set the whole-tag fit's sub-sampling, stop and coarse steps to what they were
    before (0.13 cell, 1e-3 px, none); for benches that compare before and now in one
    run. With them the corners are those of commit 6b8a8d6 bit for bit (checked against
    that commit's refine.py on 110 rendered tags, compiled and reference paths; the
    gathering of the pixels and sub-samples changed form, not numbers)."""
    global MODEL_SPACING_CELLS, MODEL_TOL_PX, MODEL_COARSE_STEPS
    MODEL_SPACING_CELLS, MODEL_TOL_PX, MODEL_COARSE_STEPS = 0.13, 1e-3, 0


#: the compiled step (:mod:`._kernels`); False: the NumPy / cv2.remap reference
_FAST_MODEL = True
# Black square corners TL, TR, BR, BL in model coordinates: cells, x right, y down,
# origin at the outer corner of the quiet zone (row 0 = top of the printed tag).
_Q_BLACK = np.array([[1.0, 1.0], [9.0, 1.0], [9.0, 9.0], [1.0, 9.0]]) \
    + (MODEL_QUIET_CELLS - 1)


def _homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """3x3 homography (float64, H[2, 2] = 1) mapping 4 points src (4, 2) to dst."""
    A = np.zeros((8, 9))
    for k, ((x, y), (u, v)) in enumerate(zip(src, dst, strict=True)):
        A[2 * k] = [x, y, 1, 0, 0, 0, -u * x, -u * y, -u]
        A[2 * k + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y, -v]
    h = np.linalg.svd(A)[2][-1]
    return (h / h[8]).reshape(3, 3)


def model_subsamples(min_side_px: float) -> int:
    """Sub-samples N per pixel axis of the whole-tag fit: a spacing of at most
    ``MODEL_SPACING_CELLS`` cell along the tag's shortest side ``min_side_px``,
    ``N = clip(ceil(8 / (MODEL_SPACING_CELLS min_side_px)), 2, 8)``."""
    return int(np.clip(np.ceil(8.0 / (MODEL_SPACING_CELLS * min_side_px)), 2, 8))


@dataclass(frozen=True)
class TagSamples:
    """The pixels and sub-samples of one tag that the whole-tag fit uses
    (:func:`tag_samples`).

    Attributes
    ----------
    n_sub : int
        Sub-samples N per pixel axis.
    corners_u : ndarray (4, 2)
        The corners undistorted (ideal pixels of the same K).
    H_img_q : ndarray (3, 3)
        Homography from model cells (:data:`_Q_BLACK`) to undistorted pixels.
    img : ndarray (P,)
        Grey levels of the P pixels used, block order (row-major from (x0, y0)).
    sx, sy : ndarray (P N^2,)
        Their sub-samples, undistorted and normalised about the tag,
        ``(p - c0) / s0``, pixel-major.
    sx_c, sy_c : ndarray (P,)
        Their centres, normalised the same way.
    c0 : ndarray (2,)
        Mean of the undistorted corners.
    s0 : float
        Half the mean side [px].
    """

    n_sub: int
    corners_u: np.ndarray
    H_img_q: np.ndarray
    img: np.ndarray
    sx: np.ndarray
    sy: np.ndarray
    sx_c: np.ndarray
    sy_c: np.ndarray
    c0: np.ndarray
    s0: float

    @property
    def pixels(self) -> int:
        """P."""
        return len(self.img)


def tag_samples(gray: np.ndarray, corners_px: np.ndarray,
                intrinsics: CameraIntrinsics | None, margin_px: float,
                subsamples: int | None = None) -> TagSamples | None:
    """The whole-tag fit's data for corners ``corners_px`` (4, 2) (distorted pixels,
    finite, sides >= 8 px): the pixels whose centre lies more than ``margin_px`` inside
    the quiet zone's outer border (undistorted: the four lines of the border's image
    under the corners' homography), their grey levels and their N x N sub-samples
    (N = ``subsamples`` or :func:`model_subsamples`), undistorted and normalised about
    the tag. None when the border's image is not finite, the block of pixels around it
    touches the image border, or fewer than 64 pixels are inside. The compiled gather
    (``_kernels.fit_samples``) when :data:`_FAST_MODEL`, else NumPy: the same numbers
    (the same operations per element)."""
    c = np.asarray(corners_px, dtype=np.float64)
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    h, w = gray.shape
    N = int(subsamples or model_subsamples(float(sides.min())))
    cu = _normalised(c, intrinsics)
    H_img_q = _homography(_Q_BLACK, cu)
    s = 8.0 + 2.0 * MODEL_QUIET_CELLS
    outer = np.array([[0.0, 0.0], [s, 0.0], [s, s], [0.0, s]])
    op = cv2.perspectiveTransform(outer.reshape(-1, 1, 2), H_img_q).reshape(-1, 2)
    if not np.all(np.isfinite(op)):
        return None
    opd = _distort(op, intrinsics)
    x0, y0 = np.floor(opd.min(axis=0)).astype(int)
    x1, y1 = np.ceil(opd.max(axis=0)).astype(int)
    if x0 < 0 or y0 < 0 or x1 >= w or y1 >= h:
        return None
    pu = _undistorted_block(intrinsics, 1, x0, y0, x1, y1).reshape(-1, 2)
    mid = op.mean(axis=0)
    lines = np.empty((4, 4))
    for i in range(4):
        a, b = op[i], op[(i + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([-d[1], d[0]])
        if n @ (mid - a) < 0:
            n = -n
        lines[i] = n[0], n[1], a[0], a[1]
    sub_all = _undistorted_block(intrinsics, N, x0, y0, x1, y1).reshape(-1, N * N, 2)
    # Sub-sample coordinates normalised about the tag (conditioning of the 8 unknowns).
    c0, s0 = cu.mean(axis=0), 0.5 * float(sides.mean())
    if _FAST_MODEL and _kernels is not None:
        img, sx, sy, sx_c, sy_c = _kernels.fit_samples(
            gray, np.ascontiguousarray(pu), np.ascontiguousarray(sub_all), int(x0), int(y0),
            int(x1 - x0 + 1), lines, float(margin_px), float(c0[0]), float(c0[1]), s0)
    else:
        inside = np.ones(len(pu), dtype=bool)
        for nx, ny, ax, ay in lines:
            inside &= (pu[:, 0] - ax) * nx + (pu[:, 1] - ay) * ny > margin_px
        idx = np.flatnonzero(inside)
        bw = x1 - x0 + 1                  # pixels of the block, row-major
        img = gray[y0 + idx // bw, x0 + idx % bw].astype(np.float64)
        sub_u = sub_all[idx]
        sx = ((sub_u[:, :, 0] - c0[0]) / s0).ravel()
        sy = ((sub_u[:, :, 1] - c0[1]) / s0).ravel()
        pc = pu[idx]
        sx_c = (pc[:, 0] - c0[0]) / s0
        sy_c = (pc[:, 1] - c0[1]) / s0
    if len(img) < 64:
        return None
    return TagSamples(N, cu, H_img_q, img, sx, sy, sx_c, sy_c, c0, s0)


def reserve_model_cache(tag_ids: int, grid_points: int | None = None) -> None:
    """Let the whole-tag fit's caches hold at least ``tag_ids`` tag ids' model textures
    (10.6 MB an id: planes and interleaved texture) and, with ``grid_points``,
    undistortion maps of up to that many sub-sample points (16 bytes each; QVGA at
    N = 8: 4.9 M points, 79 MB, filled lazily). Never shrinks them. Only the cost
    changes: a cached texture or map is the same bits as a recomputed one. For runs
    that see more tag ids than the default 32 (a 16-module swarm: 48-64), where the
    first-in-first-out eviction rebuilt textures for most fits."""
    global _MODEL_PLANES_MAX, _UGRID_MAX_POINTS
    _MODEL_PLANES_MAX = max(_MODEL_PLANES_MAX, int(tag_ids))
    if grid_points is not None:
        _UGRID_MAX_POINTS = max(_UGRID_MAX_POINTS, int(grid_points))


def _model_planes(tag_id: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per blur of MODEL_BLURS_CELLS: the tag's texture (0 black, 1 white; quiet zone
    and a padding cell white) and its x / y derivatives per texel, float32."""
    with _CACHE_LOCK:
        planes = _MODEL_PLANES.get(tag_id)
        if planes is None:
            if len(_MODEL_PLANES) >= _MODEL_PLANES_MAX:
                _MODEL_PLANES.pop(next(iter(_MODEL_PLANES)))
            planes = _MODEL_PLANES[tag_id] = _build_planes(tag_id)
        return planes


def _build_planes(tag_id: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The planes of :func:`_model_planes`, computed."""
    R = MODEL_PX_PER_CELL
    t = tag_image(tag_id, px_per_cell=R).astype(np.float32) / 255.0
    q = MODEL_QUIET_CELLS - 1 + _MODEL_PAD_CELLS
    t = np.pad(t, q * R, constant_values=1.0)
    planes = []
    for b in MODEL_BLURS_CELLS:
        p = cv2.GaussianBlur(t, (0, 0), b * R)
        gy, gx = np.gradient(p)
        planes.append((p, gx.astype(np.float32), gy.astype(np.float32)))
    return planes


def _model_texture(tag_id: int) -> np.ndarray:
    """The planes of :func:`_model_planes` interleaved per texel (H, W, 3 K) float32:
    value, d/dx, d/dy of each blur level (the compiled kernel's layout)."""
    with _CACHE_LOCK:
        tex = _MODEL_TEX.get(tag_id)
        if tex is None:
            planes = _model_planes(tag_id)
            if len(_MODEL_TEX) >= _MODEL_PLANES_MAX:
                _MODEL_TEX.pop(next(iter(_MODEL_TEX)))
            tex = _MODEL_TEX[tag_id] = np.ascontiguousarray(
                np.stack([a for p in planes for a in p], axis=-1), np.float32)
        return tex


def fit_tag_model(gray: np.ndarray, corners_px: np.ndarray, tag_id: int,
                  intrinsics: CameraIntrinsics | None = None, iterations: int = 5,
                  margin_px: float = 0.75, min_side_px: float = 8.0,
                  max_move_px: float = 0.75, subsamples: int | None = None,
                  tol_px: float | None = None) -> np.ndarray:
    """Corners (4, 2) from a least-squares fit of the whole tag's image model.

    The image inside the quiet zone is modelled as ``a + sum_k b_k M_k(p)``: M_k is
    the pixel-footprint mean (box, N x N sub-samples) of the tag's known code texture
    (tag36h11 ``tag_id``: black square, code cells, white quiet zone) blurred by
    MODEL_BLURS_CELLS[k] in the tag plane, seen through the homography of the corners
    (after undistortion with ``intrinsics``); the b_k mix the blur levels (texture
    filtering, defocus). a and b_k >= 0 are solved linearly at each Gauss-Newton step
    on the homography's 8 parameters (analytic texture derivatives; pixel coordinates
    normalised about the tag). ``subsamples`` (N) defaults to a spacing <= 0.13 cell.
    Measured at 0.75 m, 45 deg, QVGA: mean |corner bias| 0.002-0.005 px on flat renders
    (supersample 16; the edge fit: 0.015-0.1), 0.006 / 0.015 px on the two tags of a
    cube corner from rendering.Renderer (edge fit: 0.024 / 0.022), whose own 2x2
    supersampling leaves about 0.01 px.
    Why: an edge-profile estimate (:func:`refine_corners`) assumes an isolated
    symmetric step, but at 1-2 px per cell each edge's blur overlaps the code cells
    inside and the quiet zone's outer border outside, so its corners carry 0.03-0.1 px
    biases that depend on the code and the view (3-5x their scatter at 45 deg). The
    model contains those neighbours, so they do not bias it.
    Only pixels whose centre lies more than ``margin_px`` inside the quiet zone's outer
    border are used: what lies beyond (cube face, table, background) is unknown, and a
    rasteriser draws that border as a polygon edge, not a filtered texture edge.
    Tags with a side below ``min_side_px``, failed fits and moves over ``max_move_px``
    keep their input corners (which must already be within a few tenths of a pixel).
    The iteration stops when no corner moves more than ``tol_px`` (default 1e-3 px,
    1e-4 on the reference path: the Gauss-Newton steps shrink about 5x per step, so
    the corners are within ~3e-4 px of convergence, 1 % of their 0.026 px error).
    Speed (``_FAST_MODEL``, default): each step is one compiled pass over the
    sub-samples (:mod:`._kernels`), the sub-samples' undistortion is remembered per
    camera model (:func:`_undistorted_block`), the linear weights are an exact
    3-variable NNLS of the normal equations and the step solves the 8 x 8 normal
    equations; the reference path (``_FAST_MODEL = False``: cv2.remap, scipy's nnls,
    lstsq) gives the same corners within 1e-6 px per step (tests/test_detect_speed.py).
    """
    c = np.asarray(corners_px, dtype=np.float64)
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    if sides.min() < min_side_px or not np.all(np.isfinite(c)):
        return c
    R = MODEL_PX_PER_CELL
    off = MODEL_QUIET_CELLS - 1 + _MODEL_PAD_CELLS     # model cells -> texture cells
    planes = _model_planes(int(tag_id))
    # Sub-samples per pixel axis: spacing at most MODEL_SPACING_CELLS along the shortest
    # side (0.16 cell gave 0.01 px corner biases on oblique flat renders, 0.13 cell 0.002).
    ts = tag_samples(gray, c, intrinsics, margin_px, subsamples)
    if ts is None:
        return c
    N, cu, H_img_q, c0, s0 = ts.n_sub, ts.corners_u, ts.H_img_q, ts.c0, ts.s0
    img, sx, sy, sx_c, sy_c = ts.img, ts.sx, ts.sy, ts.sx_c, ts.sy_c
    npix = ts.pixels
    fast = _FAST_MODEL and _kernels is not None
    Tn = np.array([[1.0 / s0, 0.0, -c0[0] / s0], [0.0, 1.0 / s0, -c0[1] / s0], [0, 0, 1.0]])
    # the coarse steps' samples: the pixel centres (they pay from N = 3: at N = 2 a
    # coarse step costs about what the fine step it saves does)
    coarse = MODEL_COARSE_STEPS if N > 2 else 0
    shape = (npix, N * N)
    G = np.linalg.inv(Tn @ H_img_q)   # normalised image -> model cells
    G = G / G[2, 2]
    p = cu

    def corners(G: np.ndarray) -> np.ndarray:
        H = np.linalg.inv(Tn) @ np.linalg.inv(G)
        return cv2.perspectiveTransform(_Q_BLACK.reshape(-1, 1, 2), H).reshape(-1, 2)

    def sample(G: np.ndarray, sx: np.ndarray, sy: np.ndarray, shape: tuple):
        den = G[2, 0] * sx + G[2, 1] * sy + 1.0
        qx = (G[0, 0] * sx + G[0, 1] * sy + G[0, 2]) / den
        qy = (G[1, 0] * sx + G[1, 1] * sy + G[1, 2]) / den
        mx = ((qx + off) * R - 0.5).astype(np.float32).reshape(shape)
        my = ((qy + off) * R - 0.5).astype(np.float32).reshape(shape)
        return den, qx, qy, mx, my

    def remap(t: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
        # cv2.remap takes maps of fewer than 32767 rows: large (close) tags in chunks
        step = 32000
        return np.concatenate([cv2.remap(t, mx[i:i + step], my[i:i + step],
                                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                               for i in range(0, mx.shape[0], step)], axis=0)

    if fast:
        # the same iteration compiled (_kernels.model_fit_loop)
        p, ok = _kernels.model_fit_loop(
            _model_texture(int(tag_id)), sx, sy, N * N, float(R), float(off), img,
            np.ascontiguousarray(G, dtype=np.float64).ravel(), np.ascontiguousarray(cu),
            np.linalg.inv(Tn), _Q_BLACK, len(planes), int(iterations),
            float(tol_px if tol_px is not None else MODEL_TOL_PX), float(max_move_px),
            sx_c, sy_c, 1, int(coarse), float(MODEL_COARSE_TOL_PX))
        if not ok:
            return c
        iterations = 0
    # the reference path (NumPy / cv2.remap): coarse steps, then fine ones
    fine = (sx, sy, shape)
    stages = [((sx_c, sy_c, (npix, 1)), coarse, MODEL_COARSE_TOL_PX, True),
              (fine, iterations, tol_px if tol_px is not None else 1e-4, False)]
    for (sx, sy, shape), n_steps, tol, soft in stages if iterations else ():
        G0, p0 = G, p
        G, p, ok = _reference_steps(sample, remap, corners, planes, img, G, p, sx, sy,
                                    shape, n_steps, tol, max_move_px)
        if not ok:
            if not soft:
                return c
            G, p = G0, p0          # a failed coarse stage: the fine steps from the start
    out = _distort(p, intrinsics)
    if not np.all(np.isfinite(out)) or np.max(np.linalg.norm(out - c, axis=1)) > max_move_px:
        return c
    return out


def _reference_steps(sample, remap, corners, planes, img, G, p, sx, sy, shape, iterations,
                     tol, max_move_px):
    """Gauss-Newton steps of :func:`fit_tag_model`'s reference path (NumPy / cv2.remap)
    on one set of sub-samples; returns (G, corners, ok)."""
    npix, nsub = shape
    R = MODEL_PX_PER_CELL
    for _ in range(iterations):
        den, qx, qy, mx, my = sample(G, sx, sy, shape)
        M = np.column_stack([remap(p[0], mx, my).mean(axis=1, dtype=np.float64)
                             for p in planes])
        # black level free, blur weights >= 0 (a mixture of blurs: unconstrained
        # weights of the near-collinear planes blow up and make the fit diverge)
        Mm, im = M.mean(axis=0), img.mean()
        b = nnls(M - Mm, img - im)[0]
        th = np.r_[im - Mm @ b, b]
        r = img - th[0] - M @ b
        # d(model)/d(q) [per cell], the b_k-weighted texture gradients
        gx = sum(th[k + 1] * remap(p[1], mx, my) for k, p in enumerate(planes)).ravel() * R
        gy = sum(th[k + 1] * remap(p[2], mx, my) for k, p in enumerate(planes)).ravel() * R
        ex, ey = gx / den, gy / den
        J = np.column_stack([ex * sx, ex * sy, ex, ey * sx, ey * sy, ey,
                             -(ex * qx + ey * qy) * sx, -(ex * qx + ey * qy) * sy])
        J = J.reshape(npix, nsub, 8).mean(axis=1)
        step = np.linalg.lstsq(J, r, rcond=None)[0]
        if not np.all(np.isfinite(step)):
            return G, p, False
        try:
            G_new = G + np.append(step, 0.0).reshape(3, 3)
            p_new = corners(G_new)
        except np.linalg.LinAlgError:
            return G, p, False
        moved = float(np.max(np.abs(p_new - p)))
        if not moved < max_move_px:
            return G, p, False
        G = G_new
        p = p_new
        if moved < tol:
            break
    return G, p, True
