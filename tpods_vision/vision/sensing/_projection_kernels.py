"""Compiled (numba, nogil, cached) occlusion test of the corner-projection sensor:
:func:`tpods_vision.vision.sensing.projection.segments_blocked_batch`'s broad phase
(segment against the box's circumscribed sphere) and slab test per segment and box,
stopping at a segment's first blocking box. Imported lazily."""

from __future__ import annotations

import numpy as np
from numba import njit

from tpods_vision.vision._pnp_kernels import _mul44


@njit(cache=True, nogil=True)
def segments_blocked(o_w, q_w, T_b_w, centres, box_ok, half, eps, out):
    """out[s] = whether segment o_w[s] -> q_w[s] (S, 3) crosses an allowed box."""
    S, M = o_w.shape[0], T_b_w.shape[0]
    r2 = 3.0 * half * half * (1.0 + 1e-9)
    for s in range(S):
        dx, dy, dz = q_w[s, 0] - o_w[s, 0], q_w[s, 1] - o_w[s, 1], q_w[s, 2] - o_w[s, 2]
        dd = max(dx * dx + dy * dy + dz * dz, 1e-300)
        for m in range(M):
            if not box_ok[s, m]:
                continue
            wx, wy, wz = (centres[m, 0] - o_w[s, 0], centres[m, 1] - o_w[s, 1],
                          centres[m, 2] - o_w[s, 2])
            tt = min(max((wx * dx + wy * dy + wz * dz) / dd, 0.0), 1.0)
            gx, gy, gz = wx - tt * dx, wy - tt * dy, wz - tt * dz
            if gx * gx + gy * gy + gz * gz > r2:
                continue
            t_in, t_out = -np.inf, np.inf
            for a in range(3):
                o = (T_b_w[m, a, 0] * o_w[s, 0] + T_b_w[m, a, 1] * o_w[s, 1]
                     + T_b_w[m, a, 2] * o_w[s, 2]) + T_b_w[m, a, 3]
                q = (T_b_w[m, a, 0] * q_w[s, 0] + T_b_w[m, a, 1] * q_w[s, 1]
                     + T_b_w[m, a, 2] * q_w[s, 2]) + T_b_w[m, a, 3]
                d = q - o
                if d == 0.0:
                    if abs(o) <= half:
                        tn, tf = -np.inf, np.inf
                    else:
                        tn, tf = np.inf, -np.inf
                else:
                    inv = 1.0 / d
                    t1, t2 = (-half - o) * inv, (half - o) * inv
                    tn, tf = min(t1, t2), max(t1, t2)
                t_in, t_out = max(t_in, tn), min(t_out, tf)
            if t_in <= t_out and t_out > eps and t_in < 1.0 - eps:
                out[s] = True
                break


@njit(cache=True, nogil=True)
def candidate_pairs(T_w_b, cams, cam_module, T_b_c, tag_module, T_b_g, corners_g, cos_min,
                    near, r_max, ci_out, ti_out, dist_out, cos_out, xy_out):
    """``CornerProjector.project``'s geometric tests compiled: for every (camera of
    ``cams``, tag of another module) pair in camera-major order, the tag facing the
    camera within the view-angle limit (cos of the angle between the tag normal and the
    line of sight > ``cos_min``), all four corners in front (z > ``near``) and inside the
    monotonic radius ``r_max`` (normalised). Writes the kept pairs' camera position in
    ``cams`` (ci), tag, distance, cosine and normalised corners xy (R, 4, 2) and returns
    R. The products are plain loops (numpy's stacked ones to rounding)."""
    C, T = cams.shape[0], tag_module.shape[0]
    T_w_g = np.empty((T, 4, 4))
    for t in range(T):
        _mul44(T_w_b[tag_module[t]], T_b_g[t], T_w_g[t])
    T_w_c = np.empty((4, 4))
    T_c_w = np.empty((4, 4))
    T_c_g = np.empty((4, 4))
    n = 0
    for a in range(C):
        c = cams[a]
        _mul44(T_w_b[cam_module[c]], T_b_c[c], T_w_c)
        for i in range(3):          # invert: R^T, -R^T t
            for j in range(3):
                T_c_w[i, j] = T_w_c[j, i]
        for i in range(3):
            T_c_w[i, 3] = -(T_c_w[i, 0] * T_w_c[0, 3] + T_c_w[i, 1] * T_w_c[1, 3]
                            + T_c_w[i, 2] * T_w_c[2, 3])
            T_c_w[3, i] = 0.0
        T_c_w[3, 3] = 1.0
        for t in range(T):
            if tag_module[t] == cam_module[c]:
                continue
            lx = T_w_c[0, 3] - T_w_g[t, 0, 3]
            ly = T_w_c[1, 3] - T_w_g[t, 1, 3]
            lz = T_w_c[2, 3] - T_w_g[t, 2, 3]
            d = np.sqrt(lx * lx + ly * ly + lz * lz)
            cs = (T_w_g[t, 0, 2] * lx + T_w_g[t, 1, 2] * ly + T_w_g[t, 2, 2] * lz) \
                / max(d, 1e-300)
            if not cs > cos_min:
                continue
            _mul44(T_c_w, T_w_g[t], T_c_g)
            ok = True
            for q in range(4):
                X = corners_g[t, q, 0] * T_c_g[0, 0] + corners_g[t, q, 1] * T_c_g[0, 1] \
                    + corners_g[t, q, 2] * T_c_g[0, 2] + corners_g[t, q, 3] * T_c_g[0, 3]
                Y = corners_g[t, q, 0] * T_c_g[1, 0] + corners_g[t, q, 1] * T_c_g[1, 1] \
                    + corners_g[t, q, 2] * T_c_g[1, 2] + corners_g[t, q, 3] * T_c_g[1, 3]
                Z = corners_g[t, q, 0] * T_c_g[2, 0] + corners_g[t, q, 1] * T_c_g[2, 1] \
                    + corners_g[t, q, 2] * T_c_g[2, 2] + corners_g[t, q, 3] * T_c_g[2, 3]
                if not Z > near:
                    ok = False
                    break
                x, y = X / Z, Y / Z
                if not np.hypot(x, y) < r_max:
                    ok = False
                    break
                xy_out[n, q, 0] = x
                xy_out[n, q, 1] = y
            if not ok:
                continue
            ci_out[n] = a
            ti_out[n] = t
            dist_out[n] = d
            cos_out[n] = cs
            n += 1
    return n


@njit(cache=True, nogil=True)
def project_unit_depth(xy, Kc, D, out):
    """``cv2.projectPoints`` of the points (x, y, 1) (rvec = tvec = 0) with the 5-term
    OpenCV model, its operations in its order: r^2, r^4, r^6; radial factor
    1 + k1 r^2 + k2 r^4 + k3 r^6 over the (unit) rational denominator; tangential
    2 p1 x y + p2 (r^2 + 2 x^2), p1 (r^2 + 2 y^2) + 2 p2 x y; then fx xd + cx, fy yd + cy
    (tested to give OpenCV's bits)."""
    fx, fy, cx, cy = Kc[0], Kc[1], Kc[2], Kc[3]
    k0, k1, p1, p2, k2 = D[0], D[1], D[2], D[3], D[4]
    for i in range(xy.shape[0]):
        x, y = xy[i, 0], xy[i, 1]
        r2 = x * x + y * y
        r4 = r2 * r2
        r6 = r4 * r2
        a1 = 2 * x * y
        a2 = r2 + 2 * x * x
        a3 = r2 + 2 * y * y
        cdist = 1 + k0 * r2 + k1 * r4 + k2 * r6
        icdist2 = 1.0 / (1 + 0.0 * r2 + 0.0 * r4 + 0.0 * r6)
        xd = x * cdist * icdist2 + p1 * a1 + p2 * a2 + 0.0 * r2 + 0.0 * r4
        yd = y * cdist * icdist2 + p1 * a3 + p2 * a1 + 0.0 * r2 + 0.0 * r4
        out[i, 0] = xd * fx + cx
        out[i, 1] = yd * fy + cy
