"""Batched single-tag PnP (tpods_vision.vision.pnp_batch) against OpenCV's projection
and the one-by-one solve_single."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from tpods_vision.geometry import invert
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.pnp import PnpConfig, TagObservation, se3_exp, solve_single
from tpods_vision.vision.pnp_batch import project_batch, se3_exp_batch, solve_single_batch
from tpods_vision.vision.rig import camera_extrinsics, module_tags


def test_project_batch_equals_opencv_values_and_jacobian():
    rng = np.random.default_rng(0)
    K = np.array([[230.0, 0, 160.2], [0, 231.0, 119.7], [0, 0, 1]])
    D = np.array([-0.12, 0.02, 0.001, -0.002, 0.003])
    p = np.column_stack([rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.2, 0.2, 50),
                         rng.uniform(0.2, 1.0, 50)])
    uv, J = project_batch(p, K, D)
    ref, jac = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, D)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(J, jac[:, 3:6].reshape(-1, 2, 3), rtol=1e-7, atol=1e-7)


def test_se3_exp_batch_equals_se3_exp():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(20, 6)) * 0.3
    d[0, :3] = 0.0
    d[1, :3] = 1e-10
    got = se3_exp_batch(d)
    for k in range(len(d)):
        np.testing.assert_allclose(got[k], se3_exp(d[k]), atol=1e-14)


def _observations(n: int, rng, sigma: float = 0.1):
    intr = openmv_h7("QVGA")
    obs, truth = [], []
    T_o_c = camera_extrinsics("+x")
    spec = module_tags(1)[2]                           # the target's -x face tag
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
        truth.append(T_o_t)
    return obs, truth


def test_solve_single_batch_equals_solve_single():
    rng = np.random.default_rng(2)
    obs, _ = _observations(60, rng)
    cfg = PnpConfig()
    got = solve_single_batch(obs, cfg, t=1.5, targets=[1] * len(obs))
    for o, m in zip(obs, got, strict=True):
        ref = solve_single(o, cfg, 1.5, 1)
        assert (m.t, m.target, m.kind, m.n_tags, m.cameras) == \
            (ref.t, ref.target, ref.kind, ref.n_tags, ref.cameras)
        assert len(m.candidates) == len(ref.candidates)
        for a, b in zip(m.candidates, ref.candidates, strict=True):
            # both stop at a relative cost decrease of 1e-6: the same minimum to ~1e-6 m
            np.testing.assert_allclose(a.planar, b.planar, atol=2e-6)
            np.testing.assert_allclose(a.T_o_t, b.T_o_t, atol=2e-5)
            assert a.reproj_rms_px == pytest.approx(b.reproj_rms_px, rel=1e-3, abs=1e-6)
            np.testing.assert_allclose(a.cov3, b.cov3, rtol=1e-3, atol=1e-14)


def test_solve_single_batch_falls_back_for_unbatched_settings():
    rng = np.random.default_rng(3)
    obs, _ = _observations(3, rng)
    cfg = PnpConfig(distortion="undistort")
    got = solve_single_batch(obs, cfg)
    for o, m in zip(obs, got, strict=True):
        np.testing.assert_array_equal(m.best.planar, solve_single(o, cfg).best.planar)
    assert solve_single_batch([], cfg) == []


def test_solve_single_batch_is_faster():
    rng = np.random.default_rng(4)
    obs, _ = _observations(100, rng)
    t0 = time.perf_counter()
    solve_single_batch(obs)
    tb = time.perf_counter() - t0
    t0 = time.perf_counter()
    for o in obs:
        solve_single(o)
    ts = time.perf_counter() - t0
    assert tb < ts, (tb, ts)


def test_solve_single_batch_degenerate_tag_is_the_one_by_one_error():
    rng = np.random.default_rng(5)
    obs, _ = _observations(2, rng)
    bad = TagObservation(obs[0].tag_id, "m0/+x", np.full((4, 2), 50.0), obs[0].intrinsics,
                         obs[0].T_o_c, obs[0].T_t_g, obs[0].edge_m)
    with pytest.raises(ValueError, match="degenerate corners"):
        solve_single_batch([obs[0], bad])
