"""The N-mode IMM (issue 22): ``imm_modes`` with the Markov matrix of mean sojourn times,
the oscillator layout's jump mode (``osc_spring`` off), the three-mode ``imm3`` model."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from test_ekf_accel import _meas  # noqa: I001 - the Singer tests' helpers

from tpods_vision.estimation.ekf import EstimatorConfig
from tpods_vision.estimation.imm import (
    IMMRelativeEKF,
    make_filter,
    mode_configs,
    mode_names,
    sojourn_times,
    transition_matrix,
)
from tpods_vision.estimation.model import accel_terms, f_cont, jac_cont
from tpods_vision.estimation.montecarlo import IMM3_MODES, load_scenario, run_montecarlo
from tpods_vision.resources import config_dir

EST_DIR = config_dir("estimate")
IMM3 = EstimatorConfig(target_model="imm", imm_modes=IMM3_MODES)


@pytest.mark.parametrize("n,T,dt", [(2, 20.0, 0.1), (3, 5.0, 0.3), (4, 1.0, 2.0)])
def test_transition_matrix_closed_form_equal_sojourns(n, T, dt):
    """Equal T: G = a (1 1^T) - N a I with a = 1 / ((N - 1) T), so e^{G dt} =
    e^{-N a dt} I + (1 - e^{-N a dt}) / N 1 1^T (derived by hand; for N = 2 the
    (1 + e^{-2 dt / T}) / 2 of the docstring)."""
    Pi = transition_matrix(np.full(n, T), dt)
    e = math.exp(-n * dt / ((n - 1) * T))
    ref = e * np.eye(n) + (1.0 - e) / n * np.ones((n, n))
    np.testing.assert_allclose(Pi, ref, rtol=0, atol=1e-14)


def test_transition_matrix_matches_a_simulated_chain():
    """Unequal sojourns (20, 20, 1 s) over 1.5 s against 40000 simulated chains (an
    exponential stay of mean T_i, then a uniform jump to another mode): each entry within
    4 binomial sigma."""
    T = np.array([20.0, 20.0, 1.0])
    dt = 1.5
    Pi = transition_matrix(T, dt)
    rng = np.random.default_rng(3)
    n_sim = 40000
    for i in range(3):
        counts = np.zeros(3)
        for _ in range(n_sim // 3 + 1):
            m, t = i, rng.exponential(T[i])
            while t < dt:
                m = rng.choice([k for k in range(3) if k != m])
                t += rng.exponential(T[m])
            counts[m] += 1
        freq = counts / counts.sum()
        sig = np.sqrt(Pi[i] * (1 - Pi[i]) / counts.sum())
        assert np.all(np.abs(freq - Pi[i]) < 4 * sig + 1e-12), (i, freq, Pi[i])
    np.testing.assert_allclose(Pi.sum(axis=1), 1.0, atol=1e-14)


def test_sojourn_defaults_and_mode_layouts():
    assert mode_names(IMM3) == IMM3_MODES
    np.testing.assert_array_equal(sojourn_times(IMM3), [20.0, 20.0, IMM3.imm_jump_tau_s])
    quiet, osc, jump = mode_configs(IMM3)
    assert quiet.dim_x == osc.dim_x == jump.dim_x == IMM3.dim_x == 12
    assert osc.osc_spring and not jump.osc_spring
    assert jump.osc_decay_per_s == pytest.approx(1.0 / IMM3.imm_jump_tau_s)
    assert jump.osc_q_jerk == pytest.approx(2.0 * IMM3.imm_jump_accel_std_mps2**2
                                            / IMM3.imm_jump_tau_s)
    # without an oscillator: all Singer layouts, the jump mode's tau / sigma
    two = EstimatorConfig(target_model="imm", imm_modes=("quiet", "singer"))
    q2, j2 = mode_configs(two)
    assert q2.dim_x == j2.dim_x == two.dim_x == 9
    assert j2.singer_tau_s == two.imm_jump_tau_s
    f = make_filter(IMM3)
    assert isinstance(f, IMMRelativeEKF) and f.mode_probabilities.shape == (3,)
    np.testing.assert_allclose(f.mode_probabilities.sum(), 1.0)


@pytest.mark.parametrize("bad", [("quiet",), ("quiet", "jerk"), ("quiet", "quiet")])
def test_bad_mode_lists_raise(bad):
    with pytest.raises(ValueError, match="imm_modes"):
        EstimatorConfig(target_model="imm", imm_modes=bad)
    with pytest.raises(ValueError, match="imm_sojourn_s"):
        replace(IMM3, imm_sojourn_s=(1.0, 2.0))


def test_jump_mode_is_a_singer_acceleration():
    """osc_spring off: a' = j - b a, j' = -b j, so a(t) = (a0 + j0 t) e^{-b t} and
    j(t) = j0 e^{-b t} at any omega (closed form, solve_ivp of f_cont), and the Jacobian
    equals central differences."""
    jump = mode_configs(IMM3)[2]
    i, b = jump.accel_index, jump.osc_decay_per_s
    x0 = np.zeros(jump.dim_x)
    x0[:3] = (0.7, 0.1, 0.2)
    x0[i:i + 4] = (0.01, -0.02, 0.003, 0.001)
    x0[i + 4] = math.log(1.3)          # a large omega: no effect without the spring
    terms = accel_terms(jump)
    T = 1.7
    sol = solve_ivp(lambda _t, y: f_cont(y, np.zeros(3), np.zeros(3), terms), (0.0, T), x0,
                    method="DOP853", rtol=1e-12, atol=1e-15)
    e = math.exp(-b * T)
    np.testing.assert_allclose(sol.y[i:i + 2, -1], (x0[i:i + 2] + x0[i + 2:i + 4] * T) * e,
                               rtol=1e-7)
    np.testing.assert_allclose(sol.y[i + 2:i + 4, -1], x0[i + 2:i + 4] * e, rtol=1e-7)
    u, ut = np.array([0.001, -0.002, 0.01]), np.array([0.002, 0.0, 0.0])
    A = jac_cont(x0, u, ut, terms)
    An = np.empty_like(A)
    for k in range(x0.size):
        d = np.zeros_like(x0)
        d[k] = 1e-7
        An[:, k] = (f_cont(x0 + d, u, ut, terms) - f_cont(x0 - d, u, ut, terms)) / 2e-7
    np.testing.assert_allclose(A, An, rtol=0, atol=1e-8)


def _run(cfg: EstimatorConfig, n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """A target on a slow arc, measured at 10 Hz without gating; the final x, P."""
    f = make_filter(cfg)
    for k in range(n):
        t = 0.1 * k
        f.predict_to(t)
        f.update(_meas(t, (0.7 + 0.01 * math.sin(0.3 * t), 0.02 * t, 0.1)))
    return f.x, f.P


def test_sojourn_rule_reproduces_the_two_mode_imm():
    """imm_modes = (quiet, singer) with the jump mode set to the singer_* values and
    T = -2 dt / ln(2 p - 1) (Pi_ii(dt) = p at the 10 Hz updates, the closed form above)
    gives the legacy two-mode IMM's (imm_p_stay = p) estimate to rounding."""
    p, dt = 0.98, 0.1
    base = EstimatorConfig(target_model="imm", imm_p_stay=p, singer_tau_s=3.0,
                           singer_accel_std_mps2=0.01)
    T = -2.0 * dt / math.log(2.0 * p - 1.0)
    n_mode = replace(base, imm_modes=("quiet", "singer"), imm_sojourn_s=(T, T),
                     imm_jump_tau_s=3.0, imm_jump_accel_std_mps2=0.01)
    x1, P1 = _run(base)
    x2, P2 = _run(n_mode)
    np.testing.assert_allclose(x2, x1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(P2, P1, rtol=1e-9, atol=1e-16)


def test_imm3_replays_a_late_measurement_as_on_time():
    """A measurement delivered late (after a later one) gives the on-time estimate."""
    ms = [_meas(0.1 * k, (0.7, 0.001 * k, 0.1)) for k in range(30)]
    a, b = make_filter(IMM3), make_filter(replace(IMM3, history_s=1.0))
    for m in ms:
        a.predict_to(m.t)
        a.update(m)
    order = ms[:20] + [ms[21], ms[20]] + ms[22:]
    for m in order:
        if b.t is None or m.t > b.t:
            b.predict_to(m.t)
        b.update(m)
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.mode_probabilities, a.mode_probabilities, atol=1e-12)


def test_cli_imm3_column(capsys):
    from tpods_vision.cli import main

    rc = main(["estimate", "--scenario", str(EST_DIR / "steps.toml"), "--runs", "1",
               "--model", "imm3", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["target_model"] == "imm3" and math.isfinite(out["rmse_pos_mm"])
    assert len(out["gated_modes"]) == 3


@pytest.mark.parametrize("text,key", [
    ('imm_modes = ["quiet", "jerk"]\n', "imm_modes"),
    ('imm_modes = ["quiet", "oscillator"]\nimm_sojourn_s = [1.0]\n', "imm_sojourn_s"),
    ('imm_modes = ["quiet", "oscillator"]\nimm_sojourn_s = [1.0, nan]\n', "imm_sojourn_s"),
    ('imm_modes = ["quiet", "oscillator"]\nimm_sojourn_s = [1.0, 0.0]\n', "imm_sojourn_s")])
def test_bad_mode_keys_are_one_line_exit_2(tmp_path, capsys, text, key):
    from tpods_vision.cli import main

    f = tmp_path / "bad.toml"
    f.write_text('[scenario]\nduration_s = 5.0\n[estimator]\ntarget_model = "imm"\n' + text)
    assert main(["estimate", "--scenario", str(f), "--runs", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err


@pytest.mark.slow
@pytest.mark.parametrize("name", ["steps", "static-0.5m"])
def test_imm3_20_runs_consistent(name):
    """20 runs: mean NEES inside the 95 % band, no divergence (the 50-run figures are in
    configs/estimate/sinusoid.toml)."""
    sc = load_scenario(str(EST_DIR / f"{name}.toml"))
    r = run_montecarlo(replace(sc, estimator=replace(sc.estimator, target_model="imm",
                                                     imm_modes=IMM3_MODES)), 20)
    assert r.model == "imm3" and r.diverged == 0
    assert r.nees_bounds[0] <= r.nees_mean <= r.nees_bounds[1]
