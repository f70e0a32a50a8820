"""Compiled (numba, nogil, cached) occlusion test of the corner-projection sensor:
:func:`tpods_vision.vision.sensing.projection.segments_blocked_batch`'s broad phase
(segment against the box's circumscribed sphere) and slab test per segment and box,
stopping at a segment's first blocking box. Imported lazily."""

from __future__ import annotations

import numpy as np
from numba import njit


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
