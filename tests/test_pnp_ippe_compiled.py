"""The compiled IPPE_SQUARE of the batched single-tag PnP (``_pnp_kernels.
ippe_square_batch`` through ``pnp_batch._ippe_compiled``) against OpenCV itself, and
``solve_single_arrays`` / ``solve_single_batch(compiled=True)`` against the OpenCV-IPPE
batch (the same bits)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from test_pnp_batch_compiled import observations

from tpods_vision.vision._pnp_kernels import _undistort4
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.pnp import PnpConfig
from tpods_vision.vision.pnp_batch import _ippe_compiled, solve_single_batch
from tpods_vision.vision.rig import tag_corners_g


def _tags(n, rng, near_pi: bool):
    """Pixel corners (n, 4, 2) of 56 mm tags at 0.25-1 m: random rotations, or rotations
    near pi about an in-plane axis (a tag facing the camera), with corner noise of
    0 / 1e-3 / 0.0145 / 0.1 px."""
    intr = openmv_h7("QVGA")
    obj = tag_corners_g(0.056)
    Z = []
    for i in range(n):
        if near_pi:
            ax = rng.normal(size=3)
            ax[2] *= 0.1
            ax /= np.linalg.norm(ax)
            rv = ax * (np.pi - abs(rng.normal(0.0, 10 ** rng.uniform(-8, -0.5))))
        else:
            rv = rng.normal(0.0, 0.4, 3)
        tv = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05),
                       rng.uniform(0.25, 1.0)])
        uv, _ = cv2.projectPoints(obj, rv, tv, intr.K, intr.D)
        Z.append(uv.reshape(4, 2) + rng.normal(0.0, [0.0, 1e-3, 0.0145, 0.1][i % 4], (4, 2)))
    return np.array(Z), intr


def test_undistortion_is_opencvs_bits():
    Z, intr = _tags(400, np.random.default_rng(1), near_pi=False)
    K, D = intr.K, intr.D
    Kc = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    Dd = np.zeros(5)
    Dd[:5] = np.asarray(D).ravel()[:5]
    u = np.empty((4, 2))
    for z in Z:
        _undistort4(z, Kc, Dd, u)
        assert np.array_equal(u, cv2.undistortPoints(z.reshape(4, 1, 2), K, D).reshape(4, 2))


@pytest.mark.parametrize("near_pi", [False, True])
def test_compiled_ippe_is_opencvs_bits(near_pi):
    Z, intr = _tags(1500, np.random.default_rng(2), near_pi)
    rv, tv, ok = _ippe_compiled(Z, np.full(len(Z), 0.056), intr.K, intr.D)
    assert ok.all()
    obj = tag_corners_g(0.056)
    for i, z in enumerate(Z):
        n, r, t, _ = cv2.solvePnPGeneric(obj, z.reshape(4, 1, 2), intr.K, intr.D,
                                         flags=cv2.SOLVEPNP_IPPE_SQUARE)
        assert int(n) == 2
        assert np.array_equal(np.array(r).reshape(2, 3), rv[i]), i
        assert np.array_equal(np.array(t).reshape(2, 3), tv[i]), i


def test_compiled_ippe_no_solution_is_opencvs():
    intr = openmv_h7("QVGA")
    Z = np.array([[[10.0, 10.0], [10.0, 10.0], [10.0, 10.0], [10.0, 10.0]]])
    _, _, ok = _ippe_compiled(Z, np.array([0.056]), intr.K, intr.D)
    n, _, _, _ = cv2.solvePnPGeneric(tag_corners_g(0.056), Z[0].reshape(4, 1, 2), intr.K,
                                     intr.D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    assert not ok[0] and int(n) == 0


@pytest.mark.parametrize("sigma", [0.0, 0.0145, 0.1, 1.0])
def test_solve_single_batch_compiled_ippe_same_bits(sigma):
    obs = observations(150, np.random.default_rng(11), sigma)
    cfg = PnpConfig()
    a = solve_single_batch(obs, cfg, t=1.0, targets=list(range(150)), compiled=True,
                           compiled_ippe=False)
    b = solve_single_batch(obs, cfg, t=1.0, targets=list(range(150)), compiled=True)
    for ma, mb in zip(a, b, strict=True):
        assert (ma.t, ma.target, ma.kind, ma.cameras, ma.n_tags) == \
            (mb.t, mb.target, mb.kind, mb.cameras, mb.n_tags)
        assert len(ma.candidates) == len(mb.candidates) == 2
        for ca, cb in zip(ma.candidates, mb.candidates, strict=True):
            for f in ("T_o_t", "cov6", "planar", "cov3"):
                assert np.array_equal(getattr(ca, f), getattr(cb, f)), f
            assert ca.reproj_rms_px == cb.reproj_rms_px


def test_degenerate_tag_is_the_one_by_one_error():
    obs = observations(3, np.random.default_rng(4), 0.1)
    from dataclasses import replace

    bad = replace(obs[1], corners_px=np.array([[100.0, 100.0], [100.2, 100.0],
                                               [100.2, 100.2], [100.0, 100.2]]))
    with pytest.raises(ValueError, match="degenerate corners"):
        solve_single_batch([obs[0], bad], PnpConfig(), compiled=True)


@pytest.mark.parametrize("sigma", [0.0145, 0.1, 1.0])
def test_lm_without_blas_equals_blas_lm_to_rounding(sigma):
    """``solve_single_arrays(lm_loops=True)`` (the LM's products as loops, no BLAS)
    against the BLAS kernel: the same candidates to rounding, and both against the
    one-by-one ``solve_single``."""
    from tpods_vision.vision.pnp import solve_single
    from tpods_vision.vision.pnp_batch import solve_single_arrays

    obs = observations(120, np.random.default_rng(21), sigma)
    args = (np.array([o.corners_px for o in obs]), np.array([o.edge_m for o in obs]),
            np.array([o.T_o_c for o in obs]), np.array([o.T_t_g for o in obs]),
            obs[0].intrinsics.K, obs[0].intrinsics.D, PnpConfig())
    a, fa = solve_single_arrays(*args)
    b, fb = solve_single_arrays(*args, lm_loops=True)
    assert not fa.any() and not fb.any()
    assert np.array_equal(a.start, b.start)
    # rounding can move an LM stop by one iteration (as numpy vs compiled LM: 1e-7)
    np.testing.assert_allclose(b.T_o_t, a.T_o_t, rtol=0, atol=1e-7)
    np.testing.assert_allclose(b.planar, a.planar, rtol=0, atol=1e-7)
    np.testing.assert_allclose(b.cov3, a.cov3, rtol=1e-5, atol=1e-16)
    assert np.median(np.abs(b.T_o_t - a.T_o_t)) < 1e-14
    for i in range(0, 120, 7):
        ref = solve_single(obs[i], PnpConfig(), 0.0)
        np.testing.assert_allclose(b.planar[b.start[i]], ref.candidates[0].planar, atol=2e-6)


def test_compiled_finish_equals_numpy_and_falls_back_when_singular():
    """pnp_batch._finish_compiled (finish_batch) against _finish on refined candidates
    (to rounding), and a singular J^T J through the numpy path (pinv)."""
    from tpods_vision.vision.pnp_batch import _finish, _finish_compiled, solve_single_arrays

    obs = observations(60, np.random.default_rng(5), 0.1)
    cfg = PnpConfig()
    sol, _ = solve_single_arrays(
        np.array([o.corners_px for o in obs]), np.array([o.edge_m for o in obs]),
        np.array([o.T_o_c for o in obs]), np.array([o.T_t_g for o in obs]),
        obs[0].intrinsics.K, obs[0].intrinsics.D, cfg)
    rng = np.random.default_rng(6)
    J = rng.normal(size=(len(sol.T_o_t), 8, 6)) * 300.0
    J[3, :, 5] = 0.0                                   # singular J^T J
    r = rng.normal(size=(len(sol.T_o_t), 8)) * 0.1
    a = _finish(sol.T_o_t, r, J, cfg)
    b = _finish_compiled(sol.T_o_t, r, J, cfg)
    ok = np.arange(len(J)) != 3
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(y[ok], x[ok], rtol=1e-9, atol=1e-20)
        assert np.array_equal(x[3], y[3])               # the numpy path itself
