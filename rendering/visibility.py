"""Ground-truth visibility of a tag in a camera: in the image, facing it, not occluded.

* in_image: all four corners are in front of the camera (Z > near), inside the
  pinhole cover of the lens (so OpenCV's distortion polynomial is used only where it
  is valid and monotonic) and their distorted projections lie inside the image
  (pixel edges -0.5 .. W - 0.5, OpenCV pixel-centre convention).
* facing: the tag's outward normal points towards the camera centre,
  ``n . (c - p) > 0`` at the tag centre p.
* occluded: any of a 3 x 3 grid of points on the tag's black square (corners, edge
  midpoints, centre) is hidden from the camera centre by a module cube. Occlusion
  is found by exact ray casting against every module's box (slab method in the box's
  body frame), independent of the rasteriser; the observing module's own cube is
  skipped (the camera sits on it, looking away from it).
* visible = in_image and facing and not occluded.
"""

from __future__ import annotations

import numpy as np

from tpods_vision.geometry import invert, transform_points
from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.rig import TagSpec, tag_corners_g


def tag_sample_points_g(edge_m: float) -> np.ndarray:
    """3 x 3 grid of points (9, 3) on the tag's black square, tag frame G [m]."""
    g = np.array([-0.5, 0.0, 0.5]) * edge_m
    xx, yy = np.meshgrid(g, g)
    return np.column_stack([xx.ravel(), yy.ravel(), np.zeros(9)])


def segments_blocked(origin_w: np.ndarray, points_w: np.ndarray, T_w_boxes: np.ndarray,
                     half_extent: float, eps: float = 1e-6) -> np.ndarray:
    """Whether the segment from ``origin_w`` to each point crosses any of the boxes.

    Parameters
    ----------
    origin_w : (3,) ray origin in the world [m].
    points_w : (N, 3) segment end points in the world [m].
    T_w_boxes : (M, 4, 4) poses of axis-aligned cubes (in their own frame) of
        half edge ``half_extent`` [m].
    eps : float
        Relative tolerance at the ends (a point on a box surface is not blocked by it).

    Returns
    -------
    (N,) bool
        Slab test: the segment p(t) = o + t (q - o), t in (eps, 1 - eps), meets the
        box where ``max_k t_near_k <= min_k t_far_k`` over the three slabs.
    """
    points_w = np.asarray(points_w, dtype=np.float64).reshape(-1, 3)
    blocked = np.zeros(len(points_w), dtype=bool)
    if len(T_w_boxes) == 0:
        return blocked
    T_b_w = invert(np.asarray(T_w_boxes, dtype=np.float64))
    for T in T_b_w:
        o = transform_points(T, origin_w)                  # (3,)
        q = transform_points(T, points_w)                  # (N, 3)
        blocked |= _slab_hit(np.broadcast_to(o, q.shape), q, half_extent, eps)
    return blocked


def tags_visibility(tags: list[TagSpec], T_w_bs_tags: np.ndarray, T_w_c: np.ndarray,
                    intr: CameraIntrinsics, cover_xy: tuple[float, float, float, float],
                    T_w_occluders: np.ndarray, edge_m: float, near: float = 0.01
                    ) -> list[dict]:
    """Ground truth of many tags in one camera (vectorised).

    Parameters
    ----------
    tags : list of TagSpec (N)
        The tags (pose T_b_g in their module's body frame).
    T_w_bs_tags : (N, 4, 4) pose of each tag's module.
    T_w_c : (4, 4) camera pose.
    intr : CameraIntrinsics
        True intrinsics (with distortion).
    cover_xy : (x_min, x_max, y_min, y_max)
        Normalised-coordinate extent of the rendered pinhole cover.
    T_w_occluders : (M, 4, 4) module cubes that may occlude (the observer excluded).
    edge_m : float
        Cube edge [m].
    near : float
        Near-plane distance [m].

    Returns
    -------
    list of dict
        Per tag: corners_px (4, 2) distorted pixels in ArUco order (projected even
        when not in the image; points behind the camera are clamped to z = near),
        in_image, facing, occluded, visible, distance_m (camera centre to tag centre),
        view_angle_deg (between the tag normal and the line of sight).
    """
    if len(tags) == 0:
        return []
    T_w_g = np.asarray(T_w_bs_tags, dtype=np.float64) @ np.array([t.T_b_g for t in tags])
    return cameras_tags_visibility(T_w_g, [t.edge_m for t in tags], [T_w_c],
                                   [np.arange(len(tags))], intr, cover_xy,
                                   [T_w_occluders], edge_m, near)[0]


def _tag_points_g(edges: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Corners (N, 4, 3) and occlusion sample points (N, 9, 3) of tags, tag frame G."""
    key = edges
    if key not in _POINTS_CACHE:
        if len(_POINTS_CACHE) > 64:
            _POINTS_CACHE.clear()
        _POINTS_CACHE[key] = (np.array([tag_corners_g(e) for e in edges]),
                              np.array([tag_sample_points_g(e) for e in edges]))
    return _POINTS_CACHE[key]


_POINTS_CACHE: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray]] = {}


def cameras_tags_visibility(T_w_g: np.ndarray, tag_edges_m, T_w_cs, select: list,
                            intr: CameraIntrinsics,
                            cover_xy: tuple[float, float, float, float],
                            T_w_occluders: list, edge_m: float, near: float = 0.01
                            ) -> list[list[dict]]:
    """Ground truth of tags in several cameras at once (as :func:`tags_visibility`).

    Parameters
    ----------
    T_w_g : (N, 4, 4) tag poses in the world.
    tag_edges_m : (N,) black-square edges [m].
    T_w_cs : (C, 4, 4) camera poses.
    select : list of C index arrays into the N tags: the tags each camera reports.
    intr, cover_xy, edge_m, near : as :func:`tags_visibility`.
    T_w_occluders : list of C arrays (M_c, 4, 4): the cubes that may occlude per camera.

    Returns
    -------
    list (per camera) of lists (per selected tag) of dicts, as :func:`tags_visibility`.
    """
    T_w_g = np.asarray(T_w_g, dtype=np.float64).reshape(-1, 4, 4)
    corners_g, samples_g = _tag_points_g(tuple(float(e) for e in tag_edges_m))
    R_w_g, p_w_g = T_w_g[:, :3, :3], T_w_g[:, :3, 3]
    corners_w = np.einsum("nij,nkj->nki", R_w_g, corners_g) + p_w_g[:, None]    # (N, 4, 3)
    samples_w = np.einsum("nij,nkj->nki", R_w_g, samples_g) + p_w_g[:, None]    # (N, 9, 3)
    T_w_cs = np.asarray(T_w_cs, dtype=np.float64).reshape(-1, 4, 4)
    sel = [np.asarray(s, dtype=np.intp).reshape(-1) for s in select]
    counts = [len(s) for s in sel]
    if sum(counts) == 0:
        return [[] for _ in sel]
    ti = np.concatenate(sel)                                  # tag of each row
    ci = np.repeat(np.arange(len(sel)), counts)               # camera of each row
    T_c_w = invert(T_w_cs)
    corners_c = (np.einsum("nij,nkj->nki", T_c_w[ci, :3, :3], corners_w[ti])
                 + T_c_w[ci, None, :3, 3])
    z = corners_c[..., 2]
    zs = np.where(z > near, z, near)
    xy = corners_c[..., :2] / zs[..., None]
    n = len(ti)
    uv = intr.project(np.column_stack([xy.reshape(-1, 2), np.ones(4 * n)])).reshape(n, 4, 2)
    x0, x1, y0, y1 = cover_xy
    in_front = np.all(z > near, axis=1)
    in_cover = np.all((xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0)
                      & (xy[..., 1] <= y1), axis=1)
    in_px = np.all((uv[..., 0] >= -0.5) & (uv[..., 0] <= intr.width - 0.5)
                   & (uv[..., 1] >= -0.5) & (uv[..., 1] <= intr.height - 0.5), axis=1)
    in_image = in_front & in_cover & in_px
    cam_w = T_w_cs[ci, :3, 3]
    los = cam_w - p_w_g[ti]
    dist = np.linalg.norm(los, axis=1)
    cosang = np.einsum("ni,ni->n", T_w_g[ti, :3, 2], los) / np.maximum(dist, 1e-300)
    facing = cosang > 0.0
    occluded = _occluded_rows(T_w_cs[:, :3, 3], ci, p_w_g[ti], samples_w[ti], T_w_occluders,
                              edge_m / 2)
    visible = in_image & facing & ~occluded
    angle = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    uv_l, ii_l, fa_l, oc_l = uv.tolist(), in_image.tolist(), facing.tolist(), occluded.tolist()
    vi_l, di_l, an_l = visible.tolist(), dist.tolist(), angle.tolist()
    rows = [{"corners_px": uv_l[i], "in_image": ii_l[i], "facing": fa_l[i],
             "occluded": oc_l[i], "visible": vi_l[i], "distance_m": di_l[i],
             "view_angle_deg": an_l[i]} for i in range(n)]
    out, r0 = [], 0
    for k in counts:
        out.append(rows[r0: r0 + k])
        r0 += k
    return out


def _slab_hit(o: np.ndarray, q: np.ndarray, half: float, eps: float) -> np.ndarray:
    """Slab test of segments o -> q (K, 3), both in the box frame, against the cube of
    half edge ``half`` centred at the origin: (K,) bool (see :func:`segments_blocked`)."""
    d = q - o
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    tn = np.minimum(t1, t2)
    tf = np.maximum(t1, t2)
    # a slab parallel to the segment: inside it for all t, or never
    par = d == 0
    inside = np.abs(o) <= half
    tn = np.where(par, np.where(inside, -np.inf, np.inf), tn)
    tf = np.where(par, np.where(inside, np.inf, -np.inf), tf)
    t_enter = np.max(tn, axis=1)
    t_exit = np.min(tf, axis=1)
    return (t_enter <= t_exit) & (t_exit > eps) & (t_enter < 1.0 - eps)


def _occluded_rows(cams_w: np.ndarray, ci: np.ndarray, centres_w: np.ndarray,
                   samples_w: np.ndarray, T_w_occluders: list, half: float,
                   eps: float = 1e-6) -> np.ndarray:
    """Whether any of each row's sample points (R, 9, 3) is hidden from its camera
    (centre ``cams_w[ci]``) by one of that camera's occluders, all rows in one pass.

    The boxes of all cameras are merged into one set (equal poses once) with a
    camera-by-box mask. Broad phase per row (camera, tag centre ``centres_w``) and box:
    a point of the segment camera -> sample is within ``r_s`` (the largest distance of a
    sample from its tag centre) of the point at the same parameter on the segment
    camera -> tag centre, and a cube meets a segment only inside its circumscribed
    sphere (radius sqrt(3) half), so a box whose centre is farther than
    sqrt(3) half + r_s from the centre segment hides none of the row's samples.
    Narrow phase: the slab test of :func:`segments_blocked` on the remaining
    (sample, box) pairs. tests/test_visibility_batch.py checks that the booleans equal
    the per-camera, per-box loop's (:func:`segments_blocked`).
    """
    n = len(ci)
    occ = [np.asarray(o, dtype=np.float64).reshape(-1, 4, 4) for o in T_w_occluders]
    counts = np.array([len(o) for o in occ], dtype=np.intp)
    if n == 0 or counts.sum() == 0:
        return np.zeros(n, dtype=bool)
    boxes, inv = np.unique(np.concatenate(occ).reshape(-1, 16), axis=0, return_inverse=True)
    T_w_boxes = boxes.reshape(-1, 4, 4)
    cam_ok = np.zeros((len(occ), len(boxes)), dtype=bool)
    cam_ok[np.repeat(np.arange(len(occ)), counts), np.asarray(inv).reshape(-1)] = True
    # broad phase: rows x boxes
    o_w = cams_w[ci]                                              # (R, 3)
    d_w = centres_w - o_w                                         # (R, 3)
    r_s = float(np.sqrt(np.max(np.sum((samples_w - centres_w[:, None]) ** 2, axis=2))))
    dd = np.maximum(np.einsum("ri,ri->r", d_w, d_w), 1e-300)
    w = T_w_boxes[None, :, :3, 3] - o_w[:, None, :]               # (R, M, 3)
    tt = np.clip(np.einsum("rmi,ri->rm", w, d_w) / dd[:, None], 0.0, 1.0)
    gap = np.linalg.norm(w - tt[:, :, None] * d_w[:, None, :], axis=2)
    reach = (np.sqrt(3.0) * half + r_s) * (1.0 + 1e-9) + 1e-12
    ri, mi = np.nonzero((gap <= reach) & cam_ok[ci])
    out = np.zeros(n, dtype=bool)
    if len(ri) == 0:
        return out
    # narrow phase: each candidate pair's nine samples in the box's frame
    T_b_w = invert(T_w_boxes)[mi]                                 # (P, 4, 4)
    R, tb = T_b_w[:, :3, :3], T_b_w[:, :3, 3]
    o = np.einsum("pij,pj->pi", R, o_w[ri]) + tb                  # (P, 3)
    q = np.einsum("pij,pkj->pki", R, samples_w[ri]) + tb[:, None]  # (P, 9, 3)
    hit = _slab_hit(np.repeat(o, 9, axis=0), q.reshape(-1, 3), half, eps)
    out[ri[hit.reshape(-1, 9).any(axis=1)]] = True
    return out


def tag_visibility(tag: TagSpec, T_w_b_tag: np.ndarray, T_w_c: np.ndarray,
                   intr: CameraIntrinsics, cover_xy: tuple[float, float, float, float],
                   T_w_occluders: np.ndarray, edge_m: float, near: float = 0.01) -> dict:
    """Ground truth of one tag in one camera: the one-tag, one-camera reference for
    :func:`tags_visibility` (same parameters for a single tag and its module pose
    ``T_w_b_tag``; the same dict as one entry of its result)."""
    T_c_w = invert(T_w_c)
    T_w_g = T_w_b_tag @ tag.T_b_g
    corners_w = transform_points(T_w_g, tag_corners_g(tag.edge_m))
    corners_c = transform_points(T_c_w, corners_w)
    z = corners_c[:, 2]
    zs = np.where(z > near, z, near)
    xy = corners_c[:, :2] / zs[:, None]
    uv = intr.project(np.column_stack([xy, np.ones(4)]))
    in_front = bool(np.all(z > near))
    x0, x1, y0, y1 = cover_xy
    in_cover = bool(np.all((xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0)
                           & (xy[:, 1] <= y1)))
    in_px = bool(np.all((uv[:, 0] >= -0.5) & (uv[:, 0] <= intr.width - 0.5)
                        & (uv[:, 1] >= -0.5) & (uv[:, 1] <= intr.height - 0.5)))
    in_image = in_front and in_cover and in_px
    centre_w = T_w_g[:3, 3]
    normal_w = T_w_g[:3, 2]
    cam_w = T_w_c[:3, 3]
    los = cam_w - centre_w
    dist = float(np.linalg.norm(los))
    cosang = float(normal_w @ los / dist) if dist > 0 else -1.0
    facing = cosang > 0.0
    samples_w = transform_points(T_w_g, tag_sample_points_g(tag.edge_m))
    occluded = bool(np.any(segments_blocked(cam_w, samples_w, T_w_occluders, edge_m / 2)))
    return {
        "corners_px": uv.tolist(),
        "in_image": in_image,
        "facing": bool(facing),
        "occluded": occluded,
        "visible": bool(in_image and facing and not occluded),
        "distance_m": dist,
        "view_angle_deg": float(np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))),
    }
