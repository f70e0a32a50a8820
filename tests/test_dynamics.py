"""Planar dynamics: conservation laws, closed forms, RK4 order, batch form."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tpods_vision.model.dynamics import Plant, wrap_angle


def world_velocity(s):
    psi, u, v = s[..., 2], s[..., 3], s[..., 4]
    return np.stack([u * np.cos(psi) - v * np.sin(psi), u * np.sin(psi) + v * np.cos(psi)], -1)


def test_pure_moment_couple_changes_no_linear_momentum():
    """T1 = T3 (X): Fx = Fy = 0, Mz = 2 d T. World momentum m (x', y') must stay put."""
    plant = Plant()
    m = plant.params.mass_kg
    s = np.array([0.1, -0.2, 0.3, 0.05, -0.02, 0.0])
    p0 = m * world_velocity(s)
    thrust = np.array([0.025, 0.0, 0.025, 0.0])
    _, traj = plant.simulate(s, lambda t, x: thrust, 5.0, 1e-3)
    p = m * world_velocity(traj)
    assert np.max(np.abs(p - p0)) < 1e-12
    # and the yaw rate grew linearly: r(t) = 2 d T t / Izz
    r_end = 2 * plant.params.arm_m * 0.025 * 5.0 / plant.params.izz
    assert traj[-1, 5] == pytest.approx(r_end, rel=1e-12)
    # the finite-difference world velocity of the position agrees with x' (kinematics)
    fd = (traj[2:, :2] - traj[:-2, :2]) / 2e-3
    np.testing.assert_allclose(fd, world_velocity(traj[1:-1]), atol=1e-6)


def test_free_drift_conserves_momentum_and_energy():
    plant = Plant()
    m, izz = plant.params.mass_kg, plant.params.izz
    s = np.array([0.0, 0.0, 1.0, 0.1, 0.07, 0.8])
    _, traj = plant.simulate(s, lambda t, x: np.zeros(4), 10.0, 1e-3)
    p = m * world_velocity(traj)
    energy = 0.5 * m * (traj[:, 3] ** 2 + traj[:, 4] ** 2) + 0.5 * izz * traj[:, 5] ** 2
    assert np.max(np.abs(p - p[0])) < 1e-12
    assert np.max(np.abs(energy - energy[0])) < 1e-14
    # straight-line motion in W at the initial world velocity
    np.testing.assert_allclose(traj[-1, :2], s[:2] + 10.0 * world_velocity(s), atol=1e-9)


def test_paper_kinematics_departs_when_rotating():
    """The paper's x' = u is exact at psi = 0 and wrong once the module has turned."""
    rot, pap = Plant(), Plant(kinematics="paper")
    s0 = np.array([0, 0, 0, 0.1, 0, 0.0])
    np.testing.assert_allclose(rot.f(s0, np.zeros(4)), pap.f(s0, np.zeros(4)))
    s1 = np.array([0, 0, np.pi / 2, 0.1, 0, 0.0])
    assert rot.f(s1, np.zeros(4))[1] == pytest.approx(0.1)   # body +x now points along W +y
    assert pap.f(s1, np.zeros(4))[1] == 0.0


def test_constant_thrust_translation_closed_form():
    """T2 = T3 = T (X): Fx = sqrt2 T, Mz = 0: x = a t^2 / 2 exactly (RK4 is exact here)."""
    plant = Plant()
    T = 0.02
    _, traj = plant.simulate(np.zeros(6), lambda t, x: np.array([0, T, T, 0]), 2.0, 1e-2)
    a = np.sqrt(2) * T / plant.params.mass_kg
    assert traj[-1, 0] == pytest.approx(0.5 * a * 4.0, rel=1e-12)
    assert abs(traj[-1, 1]) < 1e-15 and abs(traj[-1, 2]) < 1e-15


def test_rk4_fourth_order_against_solve_ivp():
    plant = Plant()
    thrust = np.array([0.025, 0.0, 0.01, 0.005])
    s0 = np.array([0.0, 0.0, 0.4, 0.05, 0.0, 0.3])
    t_end = 4.0
    ref = solve_ivp(lambda t, s: plant.f(s, thrust), (0, t_end), s0, method="DOP853",
                    rtol=1e-13, atol=1e-15).y[:, -1]
    errs = []
    for dt in (0.2, 0.1, 0.05):
        _, tr = plant.simulate(s0, lambda t, s: thrust, t_end, dt)
        errs.append(np.max(np.abs(tr[-1] - ref)))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.7) & (orders < 4.3)), orders


def test_batch_step_equals_loop(rng):
    plant = Plant()
    s = rng.normal(size=(50, 6)) * [1, 1, 3, 0.1, 0.1, 0.5]
    T = rng.uniform(0, 0.025, size=(50, 4))
    batch = plant.step(s, T, 1e-3)
    loop = np.array([plant.step(s[i], T[i], 1e-3) for i in range(50)])
    np.testing.assert_allclose(batch, loop, rtol=0, atol=1e-15)


def test_wrap_angle():
    a = np.array([-np.pi, np.pi, 3 * np.pi + 0.1, -0.1])
    np.testing.assert_allclose(wrap_angle(a), [-np.pi, -np.pi, -np.pi + 0.1, -0.1], atol=1e-12)


@pytest.mark.parametrize("kin", ["rotated", "paper"])
@pytest.mark.parametrize("r_scale,dt", [(1.0, 1e-3), (1.0, 0.05), (400.0, 1e-3), (50.0, 0.05)])
def test_step_batch_equals_step(rng, kin, r_scale, dt):
    """The re-arranged batch RK4 (angle addition, small-angle series or numpy fallback,
    chunks) gives Plant.step's result to rounding."""
    plant = Plant(kinematics=kin)
    s = rng.normal(size=(3000, 6)) * [1, 1, 3, 0.1, 0.1, 0.5 * r_scale]
    T = rng.uniform(0, 0.025, size=(3000, 4))
    ref = plant.step(s, T, dt)
    out = plant.step_batch(s, T, dt, chunk=700)
    np.testing.assert_allclose(out, ref, rtol=1e-13, atol=1e-14)
    # broadcasting: one thrust for all, nested batch shapes, a single module
    np.testing.assert_allclose(plant.step_batch(s, T[0], dt), plant.step(s, T[0], dt),
                               rtol=1e-13, atol=1e-14)
    assert plant.step_batch(s.reshape(30, 100, 6), T.reshape(30, 100, 4), dt).shape == (30, 100, 6)
    np.testing.assert_allclose(plant.step_batch(s[0], T[0], dt), ref[0], rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("kin", ["rotated", "paper"])
def test_unrolled_single_step_is_the_reference_bits(rng, kin):
    """The closed loop's unrolled RK4 (Plant._step_single) gives the bits of the tuple
    form it replaced, over random states, wrenches and steps (large yaw rates too)."""
    p = Plant(kinematics=kin)
    for i in range(3000):
        s = rng.normal(size=6) * [1.0, 1.0, 3.0, 0.1, 0.1, 2.0]
        w = rng.normal(size=3) * 0.05
        dt = (1e-3, 0.01, 0.1, 0.37)[i % 4]
        a, b = p._step_single(s, w, dt), p._step_single_reference(s, w, dt)
        assert a.dtype == b.dtype == np.float64
        assert np.array_equal(a, b), (s, w, dt, a - b)
    # and it is RK4: a free spin with constant moment integrates psi exactly (quadratic)
    s0 = np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.2])
    s1 = p.step(s0, np.array([0.0, 0.0, 0.0, 0.0]), 0.1)
    assert s1[2] == pytest.approx(0.3 + 0.2 * 0.1, abs=1e-15)
