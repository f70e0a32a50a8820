"""Relative-state composition and propagation (tpods_vision.swarm.compose) against
independent truths: the relative states of simulated world states, 4x4 transform
products, and Monte Carlo sampling."""

from __future__ import annotations

import numpy as np

from tpods_vision.closedloop.relative import relative_state
from tpods_vision.geometry import planar_transform, rot2
from tpods_vision.model.dynamics import wrap_angle
from tpods_vision.swarm.compose import compose, goal_frame_position, propagate


def random_state(rng):
    return np.array([*rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi),
                     *rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.3, 0.3)])


def test_compose_equals_relative_state_of_world_states():
    rng = np.random.default_rng(0)
    for _ in range(50):
        a, b, c = (random_state(rng) for _ in range(3))
        z, _ = compose(relative_state(a, b), np.zeros((7, 7)), relative_state(b, c),
                       np.zeros((7, 7)))
        ref = relative_state(a, c)
        d = z - ref
        d[2] = wrap_angle(d[2])
        assert np.max(np.abs(d)) < 1e-12


def test_compose_pose_matches_transform_product():
    rng = np.random.default_rng(1)
    for _ in range(20):
        p1, p2 = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
        z1 = np.r_[p1, np.zeros(4)]
        z2 = np.r_[p2, np.zeros(4)]
        z, _ = compose(z1, np.zeros((7, 7)), z2, np.zeros((7, 7)))
        T = planar_transform(*p1) @ planar_transform(*p2)
        assert np.allclose(z[:2], T[:2, 3], atol=1e-12)
        assert abs(wrap_angle(z[2] - np.arctan2(T[1, 0], T[0, 0]))) < 1e-12


def _sample_cov(rng, n, scale):
    A = rng.standard_normal((n, n)) * scale
    return A @ A.T + np.eye(n) * scale ** 2 * 0.1


def test_compose_covariance_matches_monte_carlo():
    """The first-order covariance against sampling both inputs and composing with 4x4
    transforms (position, yaw) and the velocity rule v_ab + R(psi_ab) v_bc."""
    rng = np.random.default_rng(2)
    z1 = np.array([0.4, 0.1, 0.6, 0.01, -0.02, 0.05, 0.0])
    z2 = np.array([0.35, -0.05, -0.3, 0.02, 0.01, 0.0, 0.04])
    P1 = _sample_cov(rng, 7, 3e-3)
    P2 = _sample_cov(rng, 7, 3e-3)
    _, P = compose(z1, P1, z2, P2)
    n = 40000
    s1 = rng.multivariate_normal(z1, P1, n)
    s2 = rng.multivariate_normal(z2, P2, n)
    out = np.empty((n, 7))
    for k in range(n):
        T = planar_transform(*s1[k, :3]) @ planar_transform(*s2[k, :3])
        out[k, :2] = T[:2, 3]
        out[k, 2] = np.arctan2(T[1, 0], T[0, 0])
        out[k, 3:5] = s1[k, 3:5] + rot2(s1[k, 2]) @ s2[k, 3:5]
        out[k, 5], out[k, 6] = s1[k, 5], s2[k, 6]
    C = np.cov(out.T)
    # small noise: first order within sampling error (+ a small second-order term)
    sd = np.sqrt(np.diag(C))
    assert np.all(np.abs(np.sqrt(np.diag(P)) - sd) / sd < 0.03)
    corr_mc = C / np.outer(sd, sd)
    corr = P / np.outer(np.sqrt(np.diag(P)), np.sqrt(np.diag(P)))
    assert np.max(np.abs(corr - corr_mc)) < 0.03


def world_at(s0, v_w, t):
    """A module moving at constant world velocity v_w and constant yaw rate s0[5]."""
    psi = s0[2] + s0[5] * t
    p = s0[:2] + v_w * t
    uv = rot2(psi).T @ v_w
    return np.array([p[0], p[1], psi, uv[0], uv[1], s0[5]])


def test_propagate_is_exact_for_constant_world_velocities():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a0, b0 = random_state(rng), random_state(rng)
        va, vb = rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.1, 0.1, 2)
        a0[3:5] = rot2(a0[2]).T @ va
        b0[3:5] = rot2(b0[2]).T @ vb
        tau = rng.uniform(0.01, 2.0)
        z, _ = propagate(relative_state(a0, b0), np.zeros((7, 7)), tau)
        ref = relative_state(world_at(a0, va, tau), world_at(b0, vb, tau))
        d = z - ref
        d[2] = wrap_angle(d[2])
        assert np.max(np.abs(d)) < 1e-12


def test_propagate_covariance_matches_monte_carlo_and_grows_with_noise():
    rng = np.random.default_rng(4)
    z0 = np.array([0.4, 0.1, 0.3, 0.02, -0.01, 0.1, -0.05])
    P0 = _sample_cov(rng, 7, 2e-3)
    tau = 0.5
    _, P = propagate(z0, P0, tau)
    s = rng.multivariate_normal(z0, P0, 20000)
    out = np.array([propagate(si, np.zeros((7, 7)), tau)[0] for si in s])
    C = np.cov(out.T)
    sd = np.sqrt(np.diag(C))
    assert np.all(np.abs(np.sqrt(np.diag(P)) - sd) / sd < 0.03)
    _, Pq = propagate(z0, P0, tau, accel_std=0.02)
    # white acceleration q: position variance grows by q tau^3 / 3, velocity by q tau
    assert np.isclose(Pq[0, 0] - P[0, 0], 0.02 ** 2 * tau ** 3 / 3)
    assert np.isclose(Pq[3, 3] - P[3, 3], 0.02 ** 2 * tau)
    z, Pz = propagate(z0, P0, 0.0)
    assert np.array_equal(z, z0) and np.array_equal(Pz, P0)


def test_goal_frame_position_matches_transforms():
    rng = np.random.default_rng(5)
    for _ in range(10):
        i, g, k = (random_state(rng) for _ in range(3))
        p = goal_frame_position(relative_state(i, g), relative_state(i, k))
        T = np.linalg.inv(planar_transform(*g[:3])) @ planar_transform(*k[:3])
        assert np.allclose(p, T[:2, 3], atol=1e-12)
