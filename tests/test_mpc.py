"""MPC (tpods_vision.control.mpc): the QP against independent solvers and closed forms,
constraint satisfaction, warm-start equivalence, the model against the nonlinear plant,
and the closed-loop figures (Table 3, fuel, a failed thruster)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import LinearConstraint, minimize

from tpods_vision.control.config import ControllerConfig
from tpods_vision.control.design import dlqr
from tpods_vision.control.mpc import MPCConfig, MPCController, MPCProblem, make_mpc
from tpods_vision.control.reference import Reference
from tpods_vision.control.scenarios import TABLE3, run_scenario
from tpods_vision.control.sim import simulate
from tpods_vision.model.actuators import ActuatorConfig, ThrusterBank
from tpods_vision.model.dynamics import Plant, wrap_angle

PLANT = Plant()
TMAX = PLANT.params.thrust_max_N


def _problem(N=4, tau=0.1, **kw) -> MPCProblem:
    cfg = MPCConfig(horizon=N, eps=1e-8, max_iter=200000, **kw)
    return MPCProblem(PLANT, 0.1, tau, cfg, ControllerConfig())


def _random_instance(qp: MPCProblem, rng: np.random.Generator):
    N, nx = qp.N, qp.nx
    s0 = np.zeros(nx)
    s0[0:2] = rng.uniform(-0.1, 0.1, 2)
    s0[2] = rng.uniform(-np.pi, np.pi)
    s0[3:5] = rng.uniform(-0.02, 0.02, 2)
    s0[5] = rng.uniform(-0.2, 0.2)
    if qp.nl:
        s0[6:] = rng.uniform(0, TMAX, qp.nl)
    refs = np.zeros((N, nx))
    refs[:, 0:2] = rng.uniform(-0.1, 0.1, 2)
    refs[:, 2] = s0[2] + rng.uniform(-0.5, 0.5)
    psi_nom = s0[2] + s0[5] * 0.1 * (np.arange(N) + 0.5)
    F_nom = rng.uniform(-0.02, 0.02, (N, 2))
    p_nom = np.tile(s0[0:2], (N, 1))
    acc = rng.uniform(-1e-3, 1e-3, 3)
    return qp.assemble(s0, refs, psi_nom, F_nom, p_nom, acc)


def _scipy_qp(qp: MPCProblem, data):
    """The same QP by scipy's trust-constr (an independent interior-point method), on
    the condensed problem: the dynamics rows solved for the states, w = (inputs, slacks)."""
    P, q, A, l, u = qp.dense(*data)
    P, A = P.toarray(), A.toarray()
    eq = np.zeros(l.size, dtype=bool)
    eq[:qp.N * qp.nx] = True                       # the dynamics rows
    nX = qp.iu
    AX, AW = A[eq][:, :nX], A[eq][:, nX:]
    M = -np.linalg.solve(AX, AW)
    x0 = np.linalg.solve(AX, l[eq])
    T = np.vstack([M, np.eye(qp.nz - nX)])          # z = T w + z0
    z0 = np.r_[x0, np.zeros(qp.nz - nX)]
    Pw = T.T @ P @ T
    qw = T.T @ (P @ z0 + q)
    Ai = A[~eq] @ T
    bi = A[~eq] @ z0
    li, ui = l[~eq] - bi, u[~eq] - bi
    res = minimize(lambda w: 0.5 * w @ Pw @ w + qw @ w, np.zeros(Pw.shape[0]),
                   jac=lambda w: Pw @ w + qw, hess=lambda w: Pw,
                   constraints=[LinearConstraint(Ai, li, ui)], method="trust-constr",
                   options={"gtol": 1e-12, "xtol": 1e-14, "maxiter": 20000})
    assert res.status in (1, 2), res.message
    z = T @ res.x + z0
    return z, 0.5 * z @ P @ z + q @ z, (P, q, A, l, u)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("failed", [(), (0,)])
def test_qp_matches_scipy_on_random_instances(seed, failed):
    rng = np.random.default_rng(seed)
    qp = _problem(keepout_radius_m=0.05, fuel_weight=0.05, v_max_mps=0.01)
    qp.failed = failed
    data = _random_instance(qp, rng)
    z, status, _, _ = qp.solve(*data, warm=False)
    assert status == "solved"
    z_ref, f_ref, (P, q, A, l, u) = _scipy_qp(qp, data)
    f = 0.5 * z @ P @ z + q @ z
    assert f == pytest.approx(f_ref, rel=1e-5, abs=1e-7)
    iu = slice(qp.iu, qp.isl)
    np.testing.assert_allclose(z[iu], z_ref[iu], atol=2e-4)
    # constraint satisfaction of the OSQP answer
    Az = A @ z
    assert np.all(Az >= l - 1e-6) and np.all(Az <= u + 1e-6)
    U = z[iu].reshape(qp.N, qp.nu)
    assert np.all(U >= -1e-6) and np.all(U <= 1 + 1e-6)
    for f_ in failed:
        assert np.all(np.abs(U[:, f_]) < 1e-6)


@pytest.mark.parametrize("psi", [0.0, 0.7, -2.5])
@pytest.mark.parametrize("tau", [None, 0.1])
def test_unconstrained_first_move_is_the_dlqr_gain(psi, tau):
    """With every bound removed, rho = 0 and the DARE terminal cost, the receding-horizon
    first move equals -K s (scipy's DARE through design.dlqr, rotated by psi)."""
    qp = _problem(N=6, tau=tau, v_max_mps=1e3, r_max_degps=1e6)
    rng = np.random.default_rng(3)
    s0 = np.zeros(qp.nx)
    s0[2] = psi
    s0[[0, 1, 3, 4, 5]] = rng.normal(0, 0.01, 5)
    refs = np.zeros((qp.N, qp.nx))
    refs[:, 2] = psi
    N = qp.N
    P, q, A, l, u = qp.assemble(s0, refs, np.full(N, psi), np.zeros((N, 2)),
                                np.zeros((N, 2)), np.zeros(3))
    l, u = l.copy(), u.copy()
    rows = slice(qp.ub_rows, qp.ub_rows + N * qp.nu)
    l[rows], u[rows] = -np.inf, np.inf
    z, status, _, _ = qp.solve(P, q, A, l, u, warm=False)
    assert status == "solved"
    u0 = z[qp.iu:qp.iu + qp.nu]
    D = qp.D
    Gs = np.diag(1 / D) @ qp.G0 @ np.diag(D)
    Hs = np.diag(1 / D) @ qp.H0 * TMAX
    Q = qp.h * qp.Qs + 1e-9 * np.eye(qp.nx)
    K, _ = dlqr(Gs, Hs, Q, qp.h * qp.Rs)
    S = qp.rotation(psi)
    e = (S.T @ (s0 - refs[0] * 0)) / D        # body-frame (psi = 0) scaled state
    e[2] = 0.0
    np.testing.assert_allclose(u0, -K @ e, atol=1e-5)


def test_step_model_matches_nonlinear_plant():
    """G s + H Tc + c about the true trajectory predicts Plant.step (RK4 of the rotated
    kinematics) over one step within the O(h^2 r^2) of the frozen mid-step heading."""
    qp = _problem(N=2, tau=None)
    s_b = np.array([0.1, -0.05, 0.4, 0.01, -0.005, 0.3])      # body velocities
    T = np.array([0.02, 0.0, 0.015, 0.005])
    x = s_b.copy()
    for _ in range(100):
        x = PLANT.step(x, T, 1e-3)
    c0, s0_ = np.cos(s_b[2]), np.sin(s_b[2])
    sw = s_b.copy()
    sw[3:5] = [c0 * s_b[3] - s0_ * s_b[4], s0_ * s_b[3] + c0 * s_b[4]]
    psi_mid = s_b[2] + 0.5 * 0.1 * s_b[5]
    F = PLANT.B[0:2] @ T
    G, H, c = qp.step_matrices(np.array([psi_mid]), F[None, :], np.zeros(3))
    pred = G[0] @ sw + H[0] @ T + c[0]
    c1, s1 = np.cos(x[2]), np.sin(x[2])
    true = np.r_[x[0:3], c1 * x[3] - s1 * x[4], s1 * x[3] + c1 * x[4], x[5]]
    np.testing.assert_allclose(pred[[2, 5]], true[[2, 5]], atol=1e-12)
    # a frozen-heading model would be off by ~ h * |F|/m * (h r / 2)
    assert np.max(np.abs(pred[3:5] - true[3:5])) < 2e-6
    assert np.max(np.abs(pred[0:2] - true[0:2])) < 2e-7


def test_warm_start_gives_the_same_solutions():
    """The QPs along a closed-loop run solved warm (one OSQP object, shifted previous
    solution) and cold (a fresh solver each time) agree to the solver tolerance, and
    the warm solves take fewer iterations."""
    act = ActuatorConfig(mode="pwm", pwm_lag=True)
    ref = Reference.constant((0.1, 0.05, 0.3))
    run = make_mpc(PLANT, 0.1, actuators=act)
    r = simulate([run], PLANT, ref, 4.0, actuators=act)[0]
    states = r.states[::100][:40]
    cfg = MPCConfig(eps=1e-7, max_iter=100000, polish=True)
    warm = make_mpc(PLANT, 0.1, actuators=act, cfg=cfg)
    cold = make_mpc(PLANT, 0.1, actuators=act, cfg=dataclasses.replace(cfg, warm_start=False))
    for k, x in enumerate(states):
        uw = warm.plan(0.1 * k, x, ref)
        cold.qp.solver = None                     # a fresh solver: no memory at all
        uc = cold.plan(0.1 * k, x, ref)
        np.testing.assert_allclose(uw, uc, atol=1e-6 * TMAX)
    assert np.sum(warm.stats.iterations) < np.sum(cold.stats.iterations)


def test_strategy_follows_the_failure_set():
    c = MPCController(PLANT, 0.1)
    assert c.strategy == "linear" and c.holdable
    c.set_failed((0,))
    assert c.strategy == "plan" and c.holdable and c.spin_sign == -1.0
    # the separating momentum direction: every working column lowers it
    assert np.all(c.sep_c @ PLANT.B[:, 1:] < 0)
    c.set_failed((0, 1))       # T3 and T4 only: no pure moment, but turns still work
    assert c.strategy == "plan" and c.holdable
    c.set_failed((0, 1, 2))    # T4 only: the planner will say so (test_mpc_trajectory)
    assert c.strategy == "plan" and c.sep_c is not None
    assert MPCController(PLANT, 0.1, cfg=MPCConfig(mode="spin"), failed=(0, 1)).holdable \
        is False
    with pytest.raises(ValueError, match="0..3"):
        c.set_failed((4,))


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="mode"):
        MPCConfig(mode="fast")
    with pytest.raises(ValueError, match="finite"):
        MPCConfig(fuel_weight=float("nan"))
    with pytest.raises(ValueError, match="period_s"):
        MPCController(PLANT, float("nan"))


def test_bank_fail_stops_thrust_at_once():
    bank = ThrusterBank(ActuatorConfig(), 4, TMAX)
    bank.command(np.full(4, TMAX), 0.0)
    for _ in range(50):
        bank.step(1e-3)
    imp = bank.impulse_Ns
    bank.fail([2])
    for _ in range(50):
        out = bank.step(1e-3)
    after = bank.impulse_Ns
    assert out[1] == 0.0 and after[1] == imp[1]
    # the others stay fully open: exactly Tmax x 50 ms more
    np.testing.assert_allclose(after[[0, 2, 3]] - imp[[0, 2, 3]], TMAX * 0.05, rtol=1e-12)
    with pytest.raises(ValueError, match="1..4"):
        bank.fail([5])


def test_mpc_meets_table3_with_no_more_fuel_than_sdr():
    for scen, kind in (("step-x", "position"), ("step-psi", "orientation")):
        mpc, sdr = run_scenario(scen, ["mpc", "sdr"], PLANT, 0.1)
        r_max, s_max, o_max = TABLE3[kind]
        assert mpc.meets_table3, (scen, mpc.rise_time_s, mpc.settling_time_s,
                                  mpc.overshoot_pct)
        assert mpc.impulse_Ns <= sdr.impulse_Ns
        assert mpc.valve_open_s <= sdr.valve_open_s


def test_plan_strategy_reaches_the_set_point_with_t1_failed():
    """With T1 lost the MPC plans a transfer through a full turn and lands on the set
    point, facing the way it started (measured: 0.3 mm, 0.1 deg off after 14 s)."""
    act = ActuatorConfig(mode="pwm", pwm_lag=False)
    ref = Reference.constant((0.1, 0.0, 0.0))
    c = make_mpc(PLANT, 0.1, actuators=act, failed=(0,))
    assert c.strategy == "plan"
    r = simulate([c], PLANT, ref, 14.0, actuators=act, failed=(1,))[0]
    assert len(c.transfers) == 1 and c.transfers[0][1]
    assert np.hypot(r.states[-1, 0] - 0.1, r.states[-1, 1]) < 0.002
    assert abs(wrap_angle(r.states[-1, 2])) < np.radians(0.5)
    assert abs(r.states[-1, 5]) < np.radians(0.5)
    assert r.thrust[:, 0].max() == 0.0


def test_spin_strategy_holds_a_position_with_t1_failed():
    """The spin strategy (heading free, constant turn rate) holds the position (not the
    heading; measured 3.4 mm RMS over the second half of 40 s)."""
    act = ActuatorConfig(mode="pwm", pwm_lag=False)
    ref = Reference.constant((0.1, 0.0, 0.0))
    c = make_mpc(PLANT, 0.1, actuators=act, failed=(0,), cfg=MPCConfig(mode="spin"))
    assert c.strategy == "spin"
    r = simulate([c], PLANT, ref, 30.0, actuators=act, failed=(1,))[0]
    e = np.hypot(r.states[:, 0] - 0.1, r.states[:, 1])
    half = r.t >= 15.0
    assert np.sqrt(np.mean(e[half] ** 2)) < 0.01
    assert e[-1] < 0.01
    assert r.thrust[:, 0].max() == 0.0


@pytest.mark.slow
def test_linear_strategies_fail_with_t1_failed():
    act = ActuatorConfig(mode="pwm", pwm_lag=False)
    ref = Reference.constant((0.1, 0.0, 0.0))
    cs = [make_mpc(PLANT, 0.1, actuators=act, cfg=MPCConfig(mode=m), failed=(0,))
          for m in ("linear", "sl")]
    for r in simulate(cs, PLANT, ref, 30.0, actuators=act, failed=(1,)):
        e = np.hypot(r.states[:, 0] - 0.1, r.states[:, 1])
        assert np.sqrt(np.mean(e[r.t >= 15.0] ** 2)) > 0.1


@pytest.mark.slow
def test_mid_run_failure_recovers():
    """T1 fails 4 s into the 0.1 m step (mid-transfer, 16 mm/s): the MPC is told,
    switches to "plan" and its first transfer (4-16 s) reaches the set point (measured
    min error 6 mm at ~16 s). Not asserted, because it does not hold: a transfer begun
    in motion ends with ~1 mm/s the hold cannot remove, so it drifts and turns again
    (at ~24 s; the note in the report)."""
    act = ActuatorConfig(mode="pwm", pwm_lag=False)
    ref = Reference.constant((0.1, 0.0, 0.0))
    c = make_mpc(PLANT, 0.1, actuators=act)
    r = simulate([c], PLANT, ref, 20.0, actuators=act, failures=((4.0, (1,)),))[0]
    assert c.strategy == "plan" and c.transfers and c.transfers[0][0] == pytest.approx(4.0)
    e = np.hypot(r.states[:, 0] - 0.1, r.states[:, 1])
    win = (r.t >= 14.0) & (r.t <= 20.0)
    assert e[win].min() < 0.01
    assert np.all(r.thrust[r.t > 4.0, 0] == 0.0)


def test_closed_loop_failed_t1_with_mpc_holds_the_standoff():
    """The issue's goal: failed-t1 (mocap feedback) with the MPC, tracking RMS <= 20 mm
    over the second half (measured 6.8 mm; the tracker: 94 mm)."""
    from tpods_vision.closedloop.assemble import execute, resolve_scenario

    out = execute(resolve_scenario("failed-t1-mpc"), None, progress=False)
    s = out.summary
    assert s["controller"] == "mpc"
    assert s["track_rms_mm"] < 20.0
    assert s["track_rms_yaw_deg"] < 1.0


@pytest.mark.slow
def test_closed_loop_mid_run_failure_reports_its_peak():
    """failed-t1-mid: T1 lost 10 s into the hold; the summary's failure entry reports
    the peak error after it, where and whether the 20 mm band was reached again."""
    from tpods_vision.closedloop.assemble import execute, resolve_scenario

    out = execute(resolve_scenario("failed-t1-mid"), None, progress=False)
    f = out.summary["failure"]
    assert f["fail_at_s"] == 10.0 and f["band_mm"] == 20.0
    assert f["peak_at_s"] >= 10.0 and np.isfinite(f["peak_error_mm"])
    assert f["final_error_mm"] <= f["peak_error_mm"]


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason=(
    "known defect: with today's wheels (NumPy 2.4.6, SciPy 1.17) the scenario's seed 6 "
    "drifts 6 mm sideways, the MPC plans a full-turn transfer and the chaser spins in "
    "place (0.74 m of error in its own frame, 65 mm in the world) before it settles at "
    "7 mm; seed 1 drifts to 80 mm and never returns to the band; seeds 2-5, 7, 8 stay "
    "within 10 mm (the last release measured 12.6 mm at seed 6 with older wheels)"))
def test_closed_loop_mid_run_failure_holds_the_band():
    """failed-t1-mid: the stand-off kept in the 20 mm band after the failure."""
    from tpods_vision.closedloop.assemble import execute, resolve_scenario

    out = execute(resolve_scenario("failed-t1-mid"), None, progress=False)
    f = out.summary["failure"]
    assert f["peak_error_mm"] < 20.0 and f["recovered_s"] is not None
