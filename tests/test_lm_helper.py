"""The one damped Levenberg-Marquardt loop (``pnp.levenberg_marquardt``) that the six-dof
refine and the Teensy's planar solve share: against the normal-equations solution of a
linear least-squares problem (an independent truth), and against the two loops it
replaced (copied here as they were) on fixed noisy inputs, bit for bit."""

import numpy as np
import pytest

from tpods_vision.geometry import planar_from_transform, planar_transform
from tpods_vision.vision.pnp import (
    PnpConfig,
    _problem,
    _solution,
    levenberg_marquardt,
    refine,
    residuals_and_jacobian,
    se3_exp,
)
from tpods_vision.vision.sensing.planar import _PLANAR_COLS, _twist, planar_cov, refine_planar


def test_linear_problem_gives_the_least_squares_solution() -> None:
    rng = np.random.default_rng(2)
    A = rng.normal(size=(30, 4))
    b = rng.normal(size=30)
    x, r, J, it = levenberg_marquardt(np.zeros(4), lambda x, jac: (A @ x - b, A),
                                      lambda x, s: x + s, 50, 1e-15, 1e-15)
    np.testing.assert_allclose(x, np.linalg.lstsq(A, b, rcond=None)[0], rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_array_equal(r, A @ x - b)
    assert 1 <= it < 50


def _old_refine(obs, T0, cfg):
    """pnp.refine's loop before the helper (commit 6b8a8d6)."""
    T = np.array(T0, dtype=np.float64)
    prob = _problem(obs, cfg)
    r, J = prob.residuals(T)
    cost = float(r @ r)
    lam = 1e-3
    it = 0
    for it in range(1, cfg.max_iterations + 1):  # noqa: B007
        A = J.T @ J
        g = J.T @ r
        improved = converged = False
        for _ in range(10):
            try:
                step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            T_new = T @ se3_exp(step)
            r_new, _ = prob.residuals(T_new, jacobian=False)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                improved = True
                converged = (cost - c_new < 1e-6 * cost
                             or float(np.linalg.norm(step)) < 1e-9)
                T, r, cost = T_new, r_new, c_new
                r, J = prob.residuals(T)
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        if not improved or converged:
            break
    return _solution(prob, T, r, J, cfg, it)


def _old_planar(obs, planar0, sigma_px, max_iterations=20):
    """refine_planar's loop before the helper (commit 6b8a8d6)."""
    T = planar_transform(*np.asarray(planar0, dtype=np.float64))
    r, J = residuals_and_jacobian(obs, T)
    J3 = J[:, _PLANAR_COLS]
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(max_iterations):
        A = J3.T @ J3
        g = J3.T @ r
        improved = converged = False
        for _ in range(10):
            try:
                step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            T_new = T @ se3_exp(_twist(step))
            r_new, J_new = residuals_and_jacobian(obs, T_new)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                improved = True
                converged = cost - c_new < 1e-9 * cost or float(np.linalg.norm(step)) < 1e-10
                T, r, J3, cost = T_new, r_new, J_new[:, _PLANAR_COLS], c_new
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        if not improved or converged:
            break
    p = planar_from_transform(T)
    rms = float(np.sqrt(np.mean(r ** 2) * 2.0))
    return p, planar_cov(J3, float(p[2]), sigma_px), rms


@pytest.fixture(scope="module")
def cases():
    from test_sensing_planar import _obs

    from tpods_vision.module_config import load_module_config
    from tpods_vision.vision.camera import CameraIntrinsics
    from tpods_vision.vision.pose import build_tag_map
    from tpods_vision.vision.rig import camera_extrinsics

    m = load_module_config(None)
    tm = build_tag_map(2, m.rig, m.module.edge_m)
    T_b_c = camera_extrinsics("+x", m.rig, m.module.edge_m)
    cam = CameraIntrinsics().scaled(160, 120)
    spec = next(s for _, (mod, s) in tm.items()
                if mod == 1 and (planar_transform(0.4, 0, 0) @ s.T_b_g)[0, 2] < -0.9)
    geo = (tm, T_b_c, cam, spec)
    rng = np.random.default_rng(5)
    out = []
    for _ in range(25):
        truth = np.array([rng.uniform(0.3, 0.6), rng.uniform(-0.03, 0.03),
                          np.radians(rng.uniform(-20, 20))])
        o = _obs(geo, truth, rng.uniform(0.05, 1.0) * rng.standard_normal((4, 2)))
        out.append((o, truth + rng.normal(0, [0.01, 0.01, 0.05])))
    return out


def test_refine_same_bits_as_its_old_loop(cases) -> None:
    for o, p0 in cases:
        for cfg in (PnpConfig(), PnpConfig(max_iterations=3),
                    PnpConfig(sigma_from_residuals=True)):
            a = refine([o], planar_transform(*p0), cfg)
            b = _old_refine([o], planar_transform(*p0), cfg)
            assert a.iterations == b.iterations
            for x, y in ((a.T_o_t, b.T_o_t), (a.residuals, b.residuals),
                         (a.jacobian, b.jacobian), (a.cov6, b.cov6)):
                np.testing.assert_array_equal(x, y)


def test_planar_same_bits_as_its_old_loop(cases) -> None:
    for o, p0 in cases:
        for n in (20, 2):
            a = refine_planar([o], p0, 0.3, n)
            b = _old_planar([o], p0, 0.3, n)
            np.testing.assert_array_equal(a[0], b[0])
            np.testing.assert_array_equal(a[1], b[1])
            assert a[2] == b[2]
