"""IMM of the relative EKF (quiet / manoeuvring target, issue 22)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from tpods_vision.estimation.ekf import EstimatorConfig, RelativeEKF
from tpods_vision.estimation.imm import IMMRelativeEKF, _combine, make_filter, mode_configs
from tpods_vision.estimation.measmodel import candidate
from tpods_vision.estimation.montecarlo import load_scenario, run_montecarlo
from tpods_vision.resources import config_dir
from tpods_vision.vision.measurement import PoseMeasurement

EST_DIR = config_dir("estimate")
R = np.diag([1.5e-3, 1.5e-3, 2e-3]) ** 2


def _meas(t, z):
    return PoseMeasurement(t, 1, "rig", (candidate(np.asarray(z, float), R, 0.5),), 4)


def _track(a_w, n=200, seed=0, dt=0.1, start_accel=0.0):
    """Noisy poses of a target at rest until ``start_accel`` [s], then accelerating at
    a_w (closed-form positions)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = dt * k
        ta = max(0.0, t - start_accel)
        z = np.r_[np.array([0.7, 0.05]) + 0.5 * np.asarray(a_w) * ta**2, 2.5]
        out.append((t, z + rng.standard_normal(3) @ np.sqrt(R)))
    return out


def test_make_filter_and_mode_configs():
    cfg = EstimatorConfig(target_model="imm", q_target_accel=3e-5)
    q, m = mode_configs(cfg)
    assert q.target_model == m.target_model == "singer"
    assert q.singer_accel_std_mps2 == cfg.imm_quiet_accel_std_mps2
    assert q.singer_q_residual == cfg.singer_q_residual
    assert m.singer_accel_std_mps2 == cfg.singer_accel_std_mps2
    assert isinstance(make_filter(cfg), IMMRelativeEKF)
    assert type(make_filter(EstimatorConfig())) is RelativeEKF
    assert make_filter(cfg).x.shape == (9,)


def test_mixture_moments_closed_form():
    """_combine against the mixture moments written out by hand for two scalars-in-a-
    vector, with the yaw difference wrapped across +-pi."""
    x1, x2 = np.zeros(9), np.zeros(9)
    x1[0], x2[0] = 1.0, 3.0
    x1[2], x2[2] = math.pi - 0.1, -math.pi + 0.1       # 0.2 rad apart across the cut
    P1, P2 = np.eye(9) * 0.5, np.eye(9) * 2.0
    w = np.array([0.25, 0.75])
    xm, Pm = _combine([x1, x2], [P1, P2], w)
    assert xm[0] == pytest.approx(2.5)
    assert math.cos(xm[2]) == pytest.approx(math.cos(math.pi + 0.05))
    # var = sum w (P + (x - m)^2): 0.25 (0.5 + 2.25) + 0.75 (2 + 0.25)
    assert Pm[0, 0] == pytest.approx(0.25 * 2.75 + 0.75 * 2.25)
    assert Pm[2, 2] == pytest.approx(0.25 * (0.5 + 0.15**2) + 0.75 * (2.0 + 0.05**2))


def test_identical_modes_reduce_to_the_single_filter():
    """With both modes the same model, mixing and weighting are identities: the IMM
    equals the single Singer EKF (up to rounding)."""
    cfg = EstimatorConfig(target_model="imm", imm_quiet_tau_s=10.0,
                          imm_quiet_accel_std_mps2=6e-3, init_confirm=1)
    assert mode_configs(cfg)[0] == mode_configs(cfg)[1]
    imm = IMMRelativeEKF(cfg)
    one = RelativeEKF(replace(cfg, target_model="singer"))
    for t, z in _track((0.004, -0.002), n=80):
        for f in (imm, one):
            f.predict_to(t, np.zeros(3))
            f.update(_meas(t, z))
    np.testing.assert_allclose(imm.x, one.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(imm.P, one.P, rtol=1e-9, atol=1e-18)


def test_mode_probabilities_follow_the_target():
    """At rest the quiet mode dominates; after the target starts accelerating at
    10 mm/s^2 the manoeuvring mode takes over and the acceleration is estimated."""
    cfg = EstimatorConfig(target_model="imm", init_confirm=1)
    imm = IMMRelativeEKF(cfg)
    a_w = np.array([0.01, 0.0])
    probs = {}
    for t, z in _track(a_w, n=300, start_accel=15.0):
        imm.predict_to(t, np.zeros(3))
        imm.update(_meas(t, z))
        if abs(t - 14.9) < 1e-9:
            probs["rest"] = imm.mode_probabilities
    probs["moving"] = imm.mode_probabilities
    assert probs["rest"][0] > 0.9
    assert probs["moving"][1] > 0.9
    # in B_t (psi = 2.5 rad); the mean-reverting Singer prior (tau = 10 s) pulls a
    # sustained 1.7 sigma acceleration towards zero: magnitude within 40 %, direction 10 deg
    a = imm.target_accel()
    c, s = math.cos(2.5), math.sin(2.5)
    a_true = np.array([c * 0.01, -s * 0.01])
    assert 0.6 * 0.01 < np.hypot(*a) < 1.1 * 0.01
    cosang = a @ a_true / (np.hypot(*a) * 0.01)
    assert cosang > math.cos(math.radians(10.0))


def test_delayed_measurements_equal_on_time_arrival():
    """A measurement handed over 0.15 s late (after later predictions) gives the estimate
    of on-time arrival: the IMM replays its own log with both modes and the probabilities."""
    cfg = EstimatorConfig(target_model="imm", init_confirm=1)
    on, late = IMMRelativeEKF(cfg), IMMRelativeEKF(cfg)
    track = _track((0.006, 0.003), n=60, start_accel=2.0)
    for t, z in track:
        on.predict_to(t, np.zeros(3))
        on.update(_meas(t, z))
    on.predict_to(track[-1][0] + 0.15)
    pending = []
    for t, z in track:
        late.predict_to(t, np.zeros(3))
        pending.append(_meas(t, z))
        while pending and pending[0].t <= t - 0.15 + 1e-9:
            late.update(pending.pop(0))
    late.predict_to(track[-1][0] + 0.15)
    for m in pending:
        late.update(m)
    assert late.stats["replays"] > 0
    np.testing.assert_allclose(late.x, on.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(late.mode_probabilities, on.mode_probabilities, atol=1e-12)


def test_imm_small_monte_carlo_static_and_steps():
    """2 runs of 12 s (the first start and stop of the steps scenario)."""
    for name in ("static-0.5m", "steps"):
        sc = load_scenario(str(EST_DIR / f"{name}.toml"))
        sc = replace(sc, scenario=replace(sc.scenario, duration_s=12.0),
                     estimator=replace(sc.estimator, target_model="imm"))
        r = run_montecarlo(sc, 2)
        assert r.model == "imm" and r.diverged == 0
        assert r.rmse_pos_mm < r.raw_rmse_pos_mm
        assert np.isfinite(r.nees_mean) and np.isfinite(r.nis_mean)


@pytest.mark.slow
@pytest.mark.parametrize("name,ratio", [("static-0.5m", 0.47), ("static-1m", 0.32),
                                        ("sinusoid", 0.6)])
def test_imm_50_runs_consistent(name, ratio):
    """Consistent, and the static scenarios no worse than the cv model's 0.47 / 0.32."""
    sc = load_scenario(str(EST_DIR / f"{name}.toml"))
    r = run_montecarlo(replace(sc, estimator=replace(sc.estimator, target_model="imm")), 50)
    assert r.nees_bounds[0] <= r.nees_mean <= r.nees_bounds[1]
    assert r.rmse_pos_mm / r.raw_rmse_pos_mm <= ratio
    assert r.diverged == 0


@pytest.mark.slow
def test_imm_50_runs_steps_tracked():
    """The abrupt starts and stops: no divergence, no re-initialisation, under 1 % gated,
    mean NEES inside its 95 % band (3.05 in 2.36-3.72 over 50 runs with steps.toml's
    manoeuvring mode tau = 2 s, sigma = 7 mm/s^2; the sinusoid's tau = 10 s / 6 mm/s^2
    gave 3.97: its acceleration lagged each step for seconds)."""
    sc = load_scenario(str(EST_DIR / "steps.toml"))
    r = run_montecarlo(replace(sc, estimator=replace(sc.estimator, target_model="imm")), 50)
    assert r.diverged == 0 and r.reinit == 0
    assert r.gated < 0.01 * r.accepted
    assert r.nees_bounds[0] <= r.nees_mean <= r.nees_bounds[1]
