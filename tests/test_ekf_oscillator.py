"""The oscillating-target model of the relative EKF (``target_model = "oscillator"``,
issue 22): the closed-form transition against the matrix exponential, the filter's
discretisation against numerical integration, the Jacobian against finite differences,
the rotating-frame kinematics against the closed-form inertial solution, the frequency
estimate on a noise-free sinusoid, the shared command, make_filter and the CLI column."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import quad_vec, solve_ivp
from test_ekf_accel import _lyapunov_numeric, _meas  # noqa: I001 - the Singer tests' helpers

from tpods_vision.config import ConfigError, from_dict
from tpods_vision.estimation.ekf import EstimatorConfig, RelativeEKF
from tpods_vision.estimation.imm import IMMRelativeEKF, make_filter, mode_configs
from tpods_vision.estimation.model import (
    accel_terms,
    f_cont,
    jac_cont,
    q_cont,
    rk4_step,
    van_loan,
)
from tpods_vision.estimation.montecarlo import load_scenario, run_montecarlo
from tpods_vision.estimation.oscillator import (
    OscillatorTerms,
    oscillator_discrete,
    stationary_accel_var,
)
from tpods_vision.resources import config_dir

EST_DIR = config_dir("estimate")


def _cfg(**kw) -> EstimatorConfig:
    base = dict(target_model="oscillator", osc_zeta=0.1, osc_q_snap=1e-8, osc_q_jerk=1e-7,
                osc_q_logfreq=1e-4, singer_q_residual=0.0, q_observer_accel=0.0)
    base.update(kw)
    return EstimatorConfig(**base)


def _axis_A(w: float, z: float) -> np.ndarray:
    A = np.zeros((4, 4))
    A[0, 1] = A[1, 2] = A[2, 3] = 1.0
    A[3, 2], A[3, 3] = -w * w, -2.0 * z * w
    return A


@pytest.mark.parametrize("w,z,h", [(0.2, 0.0, 0.05), (0.2, 0.1, 1.0), (1.5, 0.5, 0.3),
                                   (0.02, 0.9, 5.0)])
def test_closed_form_transition_matches_expm(w, z, h):
    np.testing.assert_allclose(oscillator_discrete(w, z, h), scipy.linalg.expm(_axis_A(w, z) * h),
                               rtol=1e-12, atol=1e-14)


def test_closed_form_rejects_bad_arguments():
    with pytest.raises(ValueError, match="omega"):
        oscillator_discrete(float("nan"), 0.1, 0.1)
    with pytest.raises(ValueError, match="zeta"):
        oscillator_discrete(0.2, 1.0, 0.1)


def test_stationary_variance_matches_a_long_lyapunov_integral():
    """q / (4 zeta omega^3) against the integrated (a, j) covariance after ~40 / (zeta w)."""
    w, z, q = 0.5, 0.4, 1e-8
    B = _axis_A(w, z)[2:, 2:]
    Qc = np.diag([0.0, q])
    # Q(h) = int_0^h e^{B s} Qc e^{B^T s} ds via Van Loan with scipy's expm at a long h
    Q = van_loan(B, Qc, 200.0)
    assert Q[0, 0] == pytest.approx(stationary_accel_var(w, z, q), rel=1e-9)
    assert Q[1, 1] == pytest.approx(w * w * stationary_accel_var(w, z, q), rel=1e-9)


@pytest.mark.parametrize("h", [0.05, 1.0])
def test_filter_van_loan_q_matches_integration_and_quadrature(h):
    """The filter's Q_d (van_loan of jac_cont with the oscillator states, as _propagate
    calls it) equals the numerically integrated covariance ODE of the full 12-state
    model, and its one-axis (p, v, a, j) block equals q_snap int_0^h phi phi^T ds +
    q_jerk int_0^h psi psi^T ds by quadrature of the closed-form transition's j and a
    columns (phi, psi)."""
    cfg = _cfg()
    i = cfg.accel_index
    x = np.zeros(cfg.dim_x)
    x[:3] = (0.7, 0.0, 2.0)            # py = 0 and r_o = 0: axis x decouples
    w = 0.3
    x[i + 4] = math.log(w)
    terms = accel_terms(cfg)
    A = jac_cont(x, np.zeros(3), np.zeros(3), terms)
    Qc = q_cont(cfg)
    Qd = van_loan(A, Qc, h)
    Qn = _lyapunov_numeric(A, Qc, h)
    np.testing.assert_allclose(Qd, Qn, rtol=1e-8, atol=1e-10 * np.abs(Qn).max())

    def integrand(s):
        Phi = oscillator_discrete(w, cfg.osc_zeta, s) if s > 0 else np.eye(4)
        return (cfg.osc_q_snap * np.outer(Phi[:, 3], Phi[:, 3])
                + cfg.osc_q_jerk * np.outer(Phi[:, 2], Phi[:, 2]))

    Qq, _ = quad_vec(integrand, 0.0, h, epsabs=0.0, epsrel=1e-12)
    idx = [0, 3, i, i + 2]              # (px, vx, a_x, j_x)
    np.testing.assert_allclose(Qd[np.ix_(idx, idx)], Qq, rtol=1e-8,
                               atol=1e-10 * np.abs(Qq).max())


def test_rk4_transition_matches_closed_form():
    """At r_o = 0 the one-axis block (p, v, a, j) of the RK4 step's Jacobian F equals the
    closed-form e^{A h} up to RK4's truncation, bounded by ||A h||^5 / 5! (the first
    omitted Taylor term), and the step itself maps the state by it."""
    h = 0.05
    for w, z in ((0.2, 0.0), (2.0, 0.3)):
        cfg = _cfg(osc_zeta=z)
        i = cfg.accel_index
        rng = np.random.default_rng(4)
        x = rng.standard_normal(cfg.dim_x) * 0.01
        x[5] = 0.0
        x[1] = 0.0                                  # py: the px row's r_o term
        x[i + 4] = math.log(w)
        xn, F = rk4_step(x, np.zeros(3), np.zeros(3), h, accel_terms(cfg))
        idx = [0, 3, i, i + 2]
        Phi = oscillator_discrete(w, z, h)
        bound = np.linalg.norm(_axis_A(w, z) * h, 2) ** 5 / 120.0 + 1e-16
        assert np.abs(F[np.ix_(idx, idx)] - Phi).max() <= bound
        # the x-axis states after the step: Phi times the x-axis states before (the y and
        # rotation terms vanish at r_o = 0; p_x also has no psi coupling)
        assert np.abs(xn[idx] - Phi @ x[idx]).max() <= bound * np.abs(x[idx]).max()


@pytest.mark.parametrize("decay", [0.0, 2.0])
def test_jacobian_matches_finite_differences(decay):
    cfg = _cfg(osc_decay_per_s=decay)
    rng = np.random.default_rng(5)
    x = rng.standard_normal(cfg.dim_x) * 0.1
    x[cfg.accel_index + 4] = math.log(0.4)
    u, ut = rng.standard_normal(3) * 0.01, rng.standard_normal(3) * 0.01
    terms = accel_terms(cfg)
    A = jac_cont(x, u, ut, terms)
    eps = 1e-7
    An = np.empty_like(A)
    for j in range(x.size):
        d = np.zeros_like(x)
        d[j] = eps
        An[:, j] = (f_cont(x + d, u, ut, terms) - f_cont(x - d, u, ut, terms)) / (2 * eps)
    np.testing.assert_allclose(A, An, rtol=0, atol=1e-8)


def test_oscillator_state_is_inertial_in_the_rotating_frame():
    """Integrating f_cont for an observer turning at r_o: (a, j) rotated back into W by
    psi_o(t) = r_o t follow the closed-form inertial oscillator e^{B t} (a_W0, j_W0)."""
    cfg = _cfg(osc_zeta=0.2)
    i = cfg.accel_index
    w, ro, T = 0.7, 0.4, 5.0
    x0 = np.zeros(cfg.dim_x)
    x0[:3] = (0.6, 0.0, 1.0)
    x0[5] = ro
    x0[i:i + 4] = (0.02, -0.01, 0.003, 0.004)       # a_x, a_y, j_x, j_y (W = O at t = 0)
    x0[i + 4] = math.log(w)
    terms = accel_terms(cfg)
    sol = solve_ivp(lambda _t, y: f_cont(y, np.zeros(3), np.zeros(3), terms), (0.0, T), x0,
                    method="DOP853", rtol=1e-12, atol=1e-15)
    xT = sol.y[:, -1]
    c, s = math.cos(ro * T), math.sin(ro * T)
    R = np.array([[c, -s], [s, c]])
    a_w, j_w = R @ xT[i:i + 2], R @ xT[i + 2:i + 4]
    E = oscillator_discrete(w, 0.2, T)[2:, 2:]
    for k in range(2):
        np.testing.assert_allclose([a_w[k], j_w[k]], E @ x0[[i + k, i + 2 + k]], rtol=0,
                                   atol=1e-11)
    assert xT[i + 4] == pytest.approx(math.log(w), abs=1e-14)


def _sine_run(f, w, A=0.2, T=40.0, ut=None):
    """Noise-free poses of a target on x = 0.7 + A sin(w t), y = A sin(w t) at 10 Hz."""
    for k in range(int(T * 10) + 1):
        t = 0.1 * k
        f.predict_to(t, np.zeros(3), ut)
        f.update(_meas(t, (0.7 + A * math.sin(w * t), A * math.sin(w * t), 0.0)))
    return 0.1 * int(T * 10)


@pytest.mark.parametrize("w", [0.12, 0.3])
def test_filter_estimates_the_frequency_of_a_sinusoid(w):
    """The prior is omega0 = 0.2 rad/s; on a noise-free sinusoid of w (amplitude 5 cm,
    60 s) the estimate converges to w and target_accel() to the closed form
    -A w^2 sin(w t) (psi = 0, so B_t = O)."""
    f = make_filter(_cfg(osc_q_logfreq=0.0, osc_zeta=0.0, osc_q_jerk=0.0, osc_q_snap=1e-10,
                         init_confirm=1), None)
    assert isinstance(f, RelativeEKF)
    t = _sine_run(f, w, A=0.05, T=60.0)
    assert f.counters["gated"] == 0 and f.counters["reinit"] == 0
    assert math.exp(f.x[-1]) == pytest.approx(w, rel=0.05)
    a = -0.05 * w * w * math.sin(w * t)
    np.testing.assert_allclose(f.target_accel(), [a, a], rtol=0, atol=0.05 * 0.05 * w * w)


def test_shared_command_adds_to_the_estimated_acceleration():
    """With a shared command ut the filter models the rest: a target flying exactly ut
    (p = p0 + ut t^2 / 2, psi = 0) leaves the oscillator's a near zero and
    target_accel() = ut + a_hat ~ ut."""
    ut = np.array([0.004, -0.002, 0.0])
    f = make_filter(_cfg(init_confirm=1), None)
    for k in range(201):
        t = 0.1 * k
        f.predict_to(t, np.zeros(3), ut)
        f.update(_meas(t, (0.7 + 0.5 * ut[0] * t * t, 0.5 * ut[1] * t * t, 0.0)))
    np.testing.assert_allclose(f.target_accel(), ut[:2], rtol=0, atol=2e-4)
    i = f.cfg.accel_index
    assert np.abs(f.x[i:i + 2]).max() < 2e-4


def test_frequency_stays_in_its_box():
    """The estimate of omega is projected onto [osc_omega_min, osc_omega_max]: a prior far
    above the box's top is clipped at the first prediction."""
    f = make_filter(_cfg(init_confirm=1, osc_omega0_radps=50.0, osc_omega_max_radps=2.0),
                    None)
    f.predict_to(0.0, np.zeros(3))
    f.update(_meas(0.0, (0.7, 0.0, 0.0)))
    f.predict_to(0.1)
    assert math.exp(f.x[-1]) == pytest.approx(2.0, rel=1e-12)


def test_config_keys_are_validated():
    with pytest.raises(ConfigError, match="osc_zeta"):
        from_dict(EstimatorConfig, {"osc_zeta": float("nan")}, source="x.toml",
                  prefix="estimator")
    with pytest.raises(ConfigError, match="osc_q_snap"):
        from_dict(EstimatorConfig, {"osc_q_snap": -1.0}, source="x.toml", prefix="estimator")
    with pytest.raises(ValueError, match="osc_omega_min_radps"):
        RelativeEKF(_cfg(osc_omega_min_radps=3.0, osc_omega_max_radps=2.0))
    cfg = from_dict(EstimatorConfig, {"target_model": "oscillator", "gyro_enabled": True})
    assert cfg.accel_index == 8 and cfg.dim_x == 13
    assert accel_terms(cfg) == OscillatorTerms(8, cfg.osc_zeta)


@pytest.mark.parametrize("text,key", [
    ("osc_omega_min_radps = 3.0\nosc_omega_max_radps = 2.0\n", "osc_omega_max_radps"),
    ("osc_q_snap = nan\n", "osc_q_snap"),
    ('imm_manoeuvre_model = "jerk"\n', "imm_manoeuvre_model")])
def test_bad_oscillator_keys_are_one_line_exit_2(tmp_path, capsys, text, key):
    from tpods_vision.cli import main

    f = tmp_path / "bad.toml"
    f.write_text('[scenario]\nduration_s = 5.0\n[estimator]\ntarget_model = "oscillator"\n'
                 + text)
    assert main(["estimate", "--scenario", str(f), "--runs", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err and "bad.toml" in err


def test_oscillator_small_monte_carlo_beats_cv_on_the_sinusoid():
    """4 runs of the sinusoid: the oscillator's filtered/raw RMSE below the cv model's,
    no divergence (the 50-run figures: README, the slow test)."""
    sc = load_scenario(str(EST_DIR / "sinusoid.toml"))
    out = {}
    for model in ("cv", "oscillator"):
        r = run_montecarlo(replace(sc, estimator=replace(sc.estimator, target_model=model)),
                           4)
        assert r.model == model and r.diverged == 0
        out[model] = r.rmse_pos_mm / r.raw_rmse_pos_mm
    assert out["oscillator"] < 0.85 * out["cv"]


def test_cli_oscillator_column(capsys):
    from tpods_vision.cli import main

    rc = main(["estimate", "--scenario", str(EST_DIR / "steps.toml"), "--runs", "1",
               "--model", "cv", "--model", "oscillator", "--model", "imm-oscillator",
               "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["target_model"] == ["cv", "oscillator", "imm-oscillator"]
    assert all(np.isfinite(out["rmse_pos_mm"])) and len(out["gated"]) == 3
    assert out["gated_modes"][0] is None and len(out["gated_modes"][2]) == 2


def test_quiet_mode_decays_as_singer():
    """The oscillator IMM's quiet mode: a and j decay at beta = 1 / imm_quiet_tau_s, so
    from j = 0 the acceleration follows the closed form a(t) = a0 e^{-beta t} when omega
    is negligible (the Singer quiet mode's a), here integrated by solve_ivp."""
    cfg = EstimatorConfig(target_model="imm", imm_manoeuvre_model="oscillator")
    quiet, man = mode_configs(cfg)
    assert quiet.target_model == man.target_model == "oscillator"
    assert quiet.dim_x == man.dim_x == cfg.dim_x == 12
    assert quiet.osc_decay_per_s == pytest.approx(1.0 / cfg.imm_quiet_tau_s)
    i = quiet.accel_index
    x0 = np.zeros(quiet.dim_x)
    x0[:3] = (0.7, 0.0, 0.0)
    x0[i:i + 2] = (0.01, -0.02)
    x0[i + 4] = math.log(1e-4)
    terms = accel_terms(quiet)
    T = 1.5
    sol = solve_ivp(lambda _t, y: f_cont(y, np.zeros(3), np.zeros(3), terms), (0.0, T), x0,
                    method="DOP853", rtol=1e-12, atol=1e-15)
    b = 1.0 / cfg.imm_quiet_tau_s
    np.testing.assert_allclose(sol.y[i:i + 2, -1], x0[i:i + 2] * math.exp(-b * T), rtol=1e-6)


def test_oscillator_imm_small_monte_carlo():
    """4 runs: the IMM with the oscillator as its manoeuvring mode beats cv on the
    sinusoid and stays within 10 % of cv on the static target (where the plain
    oscillator pays for its extra states)."""
    out = {}
    for name in ("sinusoid", "static-0.5m"):
        sc = load_scenario(str(EST_DIR / f"{name}.toml"))
        for model in ("cv", "imm"):
            est = replace(sc.estimator, target_model=model, imm_manoeuvre_model="oscillator")
            r = run_montecarlo(replace(sc, estimator=est), 4)
            assert r.diverged == 0
            out[name, model] = r.rmse_pos_mm / r.raw_rmse_pos_mm
    assert isinstance(make_filter(EstimatorConfig(target_model="imm",
                                                  imm_manoeuvre_model="oscillator")),
                      IMMRelativeEKF)
    assert out["sinusoid", "imm"] < 0.8 * out["sinusoid", "cv"]
    assert out["static-0.5m", "imm"] < 1.1 * out["static-0.5m", "cv"]


@pytest.mark.slow
@pytest.mark.parametrize("imm", [False, True])
@pytest.mark.parametrize("name", ["sinusoid", "sinusoid-60s", "static-0.5m", "static-1m"])
def test_oscillator_50_runs_consistent(name, imm):
    """50 runs of the oscillator and of the IMM with it: NEES inside its band, no
    divergence or re-initialisation, under 1 % gated. (Not on "steps": there both are
    inconsistent, NEES 6.5 / 6.3, README.)"""
    sc = load_scenario(str(EST_DIR / f"{name}.toml"))
    est = replace(sc.estimator, target_model="imm" if imm else "oscillator",
                  imm_manoeuvre_model="oscillator")
    r = run_montecarlo(replace(sc, estimator=est), 50)
    assert r.nees_bounds[0] <= r.nees_mean <= r.nees_bounds[1]
    assert r.diverged == 0 and r.reinit == 0
    assert r.gated < 0.01 * r.accepted
    if name == "sinusoid":
        assert r.rmse_pos_mm / r.raw_rmse_pos_mm < 0.53
