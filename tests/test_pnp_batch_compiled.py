"""The compiled LM of the batched single-tag PnP (pnp_batch.solve_single_batch with
compiled=True, tpods_vision.vision._pnp_kernels) against the numpy batch and
solve_single."""

from __future__ import annotations

import numpy as np
import pytest

from tpods_vision.geometry import invert
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.pnp import PnpConfig, TagObservation, solve_single
from tpods_vision.vision.pnp_batch import solve_single_batch
from tpods_vision.vision.rig import camera_extrinsics, module_tags


def observations(n: int, rng, sigma: float = 0.1):
    """Single tags (the target's -x face) seen by the +x camera at 0.3-0.9 m, +-34 deg,
    corners with Gaussian noise ``sigma`` [px]."""
    intr = openmv_h7("QVGA")
    T_o_c = camera_extrinsics("+x")
    spec = module_tags(1)[2]
    obs = []
    for _ in range(n):
        x, y, psi = rng.uniform(0.3, 0.9), rng.uniform(-0.15, 0.15), rng.uniform(-0.6, 0.6)
        T_o_t = np.eye(4)
        T_o_t[:2, :2] = [[np.cos(psi + np.pi), -np.sin(psi + np.pi)],
                         [np.sin(psi + np.pi), np.cos(psi + np.pi)]]
        T_o_t[:3, 3] = [x, y, 0.0]
        T_c_g = invert(T_o_c) @ T_o_t @ spec.T_b_g
        pts = (np.c_[np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]]) * spec.edge_m / 2,
                     np.zeros(4)]) @ T_c_g[:3, :3].T + T_c_g[:3, 3]
        uv = intr.project(pts) + sigma * rng.standard_normal((4, 2))
        obs.append(TagObservation(spec.tag_id, "m0/+x", uv, intr, T_o_c, spec.T_b_g,
                                  spec.edge_m))
    return obs


@pytest.mark.parametrize("sigma", [0.0145, 0.1, 1.0])
def test_compiled_lm_equals_numpy_batch_and_solve_single(sigma):
    rng = np.random.default_rng(7)
    obs = observations(80, rng, sigma)
    cfg = PnpConfig()
    a = solve_single_batch(obs, cfg, t=2.0, targets=list(range(80)))
    b = solve_single_batch(obs, cfg, t=2.0, targets=list(range(80)), compiled=True)
    worst = 0.0
    for o, ma, mb in zip(obs, a, b, strict=True):
        assert (ma.t, ma.target, ma.kind, ma.cameras) == (mb.t, mb.target, mb.kind, mb.cameras)
        assert len(ma.candidates) == len(mb.candidates)
        for ca, cb in zip(ma.candidates, mb.candidates, strict=True):
            worst = max(worst, float(np.max(np.abs(ca.T_o_t - cb.T_o_t))),
                        float(np.max(np.abs(ca.planar - cb.planar))))
            np.testing.assert_allclose(cb.cov3, ca.cov3, rtol=1e-7, atol=1e-16)
            assert cb.reproj_rms_px == pytest.approx(ca.reproj_rms_px, rel=1e-7, abs=1e-12)
        ref = solve_single(o, cfg, 2.0, ma.target)        # the one-by-one solve
        np.testing.assert_allclose(mb.candidates[0].planar, ref.candidates[0].planar,
                                   atol=2e-6)
    assert worst < 1e-7, worst      # rounding can move an LM stop by one iteration
