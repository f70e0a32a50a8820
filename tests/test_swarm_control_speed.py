"""The swarm runner's control-step helpers, vectorised, against copies of their former
loops: the same bits."""

from __future__ import annotations

import numpy as np

from tpods_vision.geometry import rot2
from tpods_vision.swarm.compose import goal_frame_position, goal_frame_positions
from tpods_vision.swarm.contact import keepout_setpoint


def keepout_loop(sp, here, obstacles, keepout_m):
    """contact.keepout_setpoint before its vectorised pre-check (a copy)."""
    out = np.asarray(sp, dtype=float).copy()
    here = np.asarray(here, dtype=float)[:2]
    if keepout_m <= 0 or not obstacles:
        return out
    for o in obstacles:
        d = here - o
        n = float(np.hypot(*d))
        if n < keepout_m:
            u = d / n if n > 1e-9 else np.array([1.0, 0.0])
            out[:2] = o + keepout_m * u
            break
    for _ in range(3):
        moved = False
        for o in obstacles:
            d = out[:2] - o
            n = float(np.hypot(*d))
            if n < keepout_m - 1e-12:
                u = d / n if n > 1e-9 else np.array([1.0, 0.0])
                out[:2] = o + keepout_m * u
                moved = True
        if not moved:
            break
    return out


def test_goal_frame_positions_same_bits_as_one_by_one():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        z = rng.normal(size=7)
        Z = rng.normal(size=(int(rng.integers(0, 16)), 3))
        a = np.array([goal_frame_position(z, zk) for zk in Z]).reshape(-1, 2)
        assert np.array_equal(a, goal_frame_positions(z, Z))
    # and the closed form: the neighbour's position rotated into the goal frame
    z = np.array([0.3, -0.2, 0.7, 0, 0, 0, 0])
    np.testing.assert_allclose(goal_frame_positions(z, [[0.3, -0.2 + 1.0, 0.0]])[0],
                               rot2(0.7).T @ np.array([0.0, 1.0]), atol=1e-15)


def test_keepout_same_bits_as_the_loop():
    rng = np.random.default_rng(1)
    moved = 0
    for _ in range(20000):
        obs = [rng.uniform(-0.5, 0.5, 2) for _ in range(int(rng.integers(0, 6)))]
        sp, here = rng.uniform(-0.6, 0.6, 3), rng.uniform(-0.6, 0.6, 2)
        a = keepout_loop(sp, here, obs, 0.2)
        b = keepout_setpoint(sp, here, obs, 0.2)
        assert np.array_equal(a, b)
        b2 = keepout_setpoint(sp, here, np.array(obs).reshape(-1, 2), 0.2)
        assert np.array_equal(a, b2)
        moved += not np.array_equal(a, sp)
    assert moved > 1000
