"""The Singer acceleration model in its long-time-constant limit (the constant-acceleration
/ white-jerk model, issue 22), and the per-mode gated counts of the Monte Carlo
harness."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from tpods_vision.estimation.ekf import EstimatorConfig
from tpods_vision.estimation.model import jac_cont, q_cont, rk4_step, singer_q, van_loan
from tpods_vision.estimation.montecarlo import load_scenario, run_montecarlo
from tpods_vision.resources import config_dir

EST_DIR = config_dir("estimate")


def white_jerk(q: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form transition and noise of one axis (p, v, a) with a' = w, E[w w] = q:
    Phi = [[1, h, h^2/2], [0, 1, h], [0, 0, 1]], Q = q int_0^h phi phi^T ds with
    phi(s) = (s^2/2, s, 1): entries q h^5/20, h^4/8, h^3/6, h^3/3, h^2/2, h."""
    Phi = np.array([[1.0, h, h * h / 2.0], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    Q = q * np.array([[h**5 / 20.0, h**4 / 8.0, h**3 / 6.0],
                      [h**4 / 8.0, h**3 / 3.0, h**2 / 2.0],
                      [h**3 / 6.0, h**2 / 2.0, h]])
    return Phi, Q


@pytest.mark.parametrize("h", [0.05, 1.0])
def test_long_tau_singer_is_the_white_jerk_model(h):
    """tau = 1e4 s, sigma such that the density 2 sigma^2 / tau = 3e-6 m^2/s^5 (the
    sinusoid's best tuning): the filter's Van Loan Q_d and RK4 transition of one axis
    equal the white-jerk closed form to within the O(beta h) of the mean reversion
    (beta h = 1e-4 h), far above rounding."""
    tau = 1.0e4
    sigma = float(np.sqrt(3e-6 * tau / 2.0))
    cfg = EstimatorConfig(target_model="singer", singer_tau_s=tau,
                          singer_accel_std_mps2=sigma, singer_q_residual=0.0,
                          q_observer_accel=0.0)
    assert singer_q(cfg) == pytest.approx(3e-6, rel=1e-12)
    x = np.zeros(cfg.dim_x)
    x[:3] = (0.7, 0.0, 2.0)                 # py = 0, r_o = 0: the x axis decouples
    acc = (cfg.accel_index, 1.0 / tau)
    A = jac_cont(x, np.zeros(3), np.zeros(3), acc)
    Qd = van_loan(A, q_cont(cfg), h)
    _, F = rk4_step(x, np.zeros(3), np.zeros(3), h, acc)
    idx = [0, 3, cfg.accel_index]
    Phi_wj, Q_wj = white_jerk(3e-6, h)
    bh = h / tau
    np.testing.assert_allclose(Qd[np.ix_(idx, idx)], Q_wj, rtol=2.0 * bh, atol=0)
    np.testing.assert_allclose(F[np.ix_(idx, idx)], Phi_wj, rtol=0, atol=2.0 * bh)
    # and not trivially: the finite tau = 10 s differs from the limit by ~beta h
    cfg10 = replace(cfg, singer_tau_s=10.0, singer_accel_std_mps2=float(np.sqrt(3e-6 * 5)))
    A10 = jac_cont(x, np.zeros(3), np.zeros(3), (cfg10.accel_index, 0.1))
    Q10 = van_loan(A10, q_cont(cfg10), h)[np.ix_(idx, idx)]
    assert np.abs(Q10[2, 2] / Q_wj[2, 2] - 1.0) > 0.2 * 0.1 * h


def test_gated_by_mode_for_the_imm_only(capsys):
    """2 runs of the steps scenario (12 s): the IMM reports each mode's gate count
    (each at least the IMM's, which counts measurements every mode rejected); cv
    none; the CLI prints them in the table and in --json."""
    sc = load_scenario(str(EST_DIR / "steps.toml"))
    sc = replace(sc, scenario=replace(sc.scenario, duration_s=12.0))
    imm = run_montecarlo(replace(sc, estimator=replace(sc.estimator, target_model="imm")), 2)
    cv = run_montecarlo(sc, 2)
    assert cv.gated_modes is None and cv.summary()["gated_modes"] is None
    assert len(imm.gated_modes) == 2
    assert all(g >= imm.gated for g in imm.gated_modes)
    assert imm.summary()["gated_modes"] == list(imm.gated_modes)
    from tpods_vision.cli import main

    assert main(["estimate", "--scenario", str(EST_DIR / "steps.toml"), "--runs", "1",
                 "--model", "cv", "--model", "imm", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["gated_modes"][0] is None and len(out["gated_modes"][1]) == 2
    assert main(["estimate", "--scenario", str(EST_DIR / "steps.toml"), "--runs", "1",
                 "--model", "imm"]) == 0
    assert "gated by mode" in capsys.readouterr().out


def test_relative_ekf_refuses_the_imm_config():
    """A single RelativeEKF built from an "imm" config would silently run one mode:
    refused, with make_filter named; make_filter builds the IMM."""
    from tpods_vision.estimation.filter import RelativeEKF
    from tpods_vision.estimation.imm import IMMRelativeEKF, make_filter

    cfg = EstimatorConfig(target_model="imm")
    with pytest.raises(ValueError, match="make_filter"):
        RelativeEKF(cfg)
    assert isinstance(make_filter(cfg), IMMRelativeEKF)
