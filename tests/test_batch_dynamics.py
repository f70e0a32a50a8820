"""The batched plant step (tpods_vision.model.batch) against Plant.step and closed forms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tpods_vision.model.actuators import ActuatorConfig, ThrusterBank
from tpods_vision.model.batch import BatchDynamics, BatchPlant, step_batch
from tpods_vision.model.dynamics import Plant


def _plants(n: int) -> list[Plant]:
    base = Plant()
    return [dataclasses.replace(base, params=dataclasses.replace(
        base.params, mass_kg=base.params.mass_kg * (1 + 0.1 * k))) for k in range(n)]


@pytest.mark.parametrize("kinematics", ["rotated", "paper"])
def test_step_batch_equals_plant_step_per_module(kinematics):
    rng = np.random.default_rng(3)
    plants = [dataclasses.replace(p, kinematics=kinematics) for p in _plants(7)]
    bp = BatchPlant.of(plants)
    s = rng.normal(size=(7, 6)) * np.array([0.3, 0.3, 3.0, 0.05, 0.05, 0.5])
    T = rng.uniform(0.0, 0.025, size=(7, 4))
    for dt in (1e-3, 0.05):
        got = step_batch(bp, s, T, dt)
        want = np.array([p.step(s[i], T[i], dt) for i, p in enumerate(plants)])
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)


def test_step_batch_closed_forms():
    """Constant body force at psi = r = 0: x = x0 + u0 t + F t^2 / (2 m) (RK4 is exact on
    quadratics); pure torque: psi = psi0 + r0 t + alpha t^2 / 2, r = r0 + alpha t."""
    p = Plant()
    bp = BatchPlant.of(p, 2)
    m, izz = p.params.mass_kg, p.params.izz
    # module 0: thrusters 2 and 3 (Fx = (T2 + T3) / sqrt 2); module 1: T1 and T3 (Mz = 2 d T)
    T = np.array([[0.0, 0.02, 0.02, 0.0], [0.01, 0.0, 0.01, 0.0]])
    w = np.array([p.wrench(t) for t in T])
    assert abs(w[0, 1]) < 1e-15 and abs(w[0, 2]) < 1e-15
    assert abs(w[1, 0]) < 1e-15 and abs(w[1, 1]) < 1e-15
    s0 = np.array([[0.1, -0.2, 0.0, 0.01, 0.0, 0.0], [0.0, 0.0, 0.3, 0.0, 0.0, 0.05]])
    s, dt, n = s0.copy(), 0.01, 200
    for _ in range(n):
        s = step_batch(bp, s, T, dt)
    t = n * dt
    ax, al = w[0, 0] / m, w[1, 2] / izz
    assert s[0, 0] == pytest.approx(0.1 + 0.01 * t + 0.5 * ax * t * t, abs=1e-12)
    assert s[0, 3] == pytest.approx(0.01 + ax * t, abs=1e-13)
    assert s[0, 1] == pytest.approx(-0.2, abs=1e-15)
    assert s[1, 2] == pytest.approx(0.3 + 0.05 * t + 0.5 * al * t * t, abs=1e-12)
    assert s[1, 5] == pytest.approx(0.05 + al * t, abs=1e-13)
    np.testing.assert_allclose(s[1, [0, 1, 3, 4]], 0.0, atol=1e-15)


def test_batch_dynamics_equals_separate_banks_and_plants():
    """One bank of N modules + step_batch = N banks + N Plant.step (PWM, valves)."""
    n, dt = 3, 1e-3
    p = Plant()
    cfg = ActuatorConfig()
    rng = np.random.default_rng(1)
    s0 = rng.normal(size=(n, 6)) * 0.01
    bank = ThrusterBank(cfg, 4, p.params.thrust_max_N, batch=(n,))
    dyn = BatchDynamics(BatchPlant.of(p, n), bank, s0)
    banks = [ThrusterBank(cfg, 4, p.params.thrust_max_N) for _ in range(n)]
    sep = s0.copy()
    for k in range(300):
        t = k * dt
        if k % 100 == 0:
            cmd = rng.uniform(0.0, p.params.thrust_max_N, size=(n, 4))
            dyn.command(cmd, t)
            for i, b in enumerate(banks):
                b.command(cmd[i], t)
        got = dyn.step(dt)
        sep = np.array([p.step(sep[i], banks[i].step(dt), dt) for i in range(n)])
        np.testing.assert_allclose(got, sep, rtol=1e-12, atol=1e-15)
    assert np.any(np.abs(got[:, 3:5]) > 1e-4)


def test_batch_plant_bad_input():
    p = Plant()
    with pytest.raises(ValueError, match="states must be"):
        step_batch(BatchPlant.of(p, 2), np.zeros((3, 6)), np.zeros((2, 4)), 1e-3)
    with pytest.raises(ValueError, match="positive"):
        BatchPlant(np.zeros((1, 3, 4)), np.array([np.nan]), np.array([1.0]))
    with pytest.raises(ValueError, match="mixed kinematics"):
        BatchPlant.of([p, dataclasses.replace(p, kinematics="paper")])


def _scaling_bench():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "scaling.py"
    spec = importlib.util.spec_from_file_location("bench_scaling", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_scaling_bench_bad_input_and_json(capsys):
    import json

    bench = _scaling_bench()
    assert bench.main(["--n", "1"]) == 2
    assert "--n" in capsys.readouterr().err
    assert bench.main(["--duration", "nan"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert bench.main(["--n", "2", "--duration", "0.2", "--paths", "projection",
                       "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    (run,) = out["runs"]
    assert run["n"] == 2 and run["cameras"] == 8 and run["rtf"] > 0
    assert set(run["stages_s_per_sim_s"]) >= {"render", "pnp", "dynamics"}
    assert out["dynamics"][0]["max_state_diff"] < 1e-12
    assert out["truth"][0]["same_booleans"] and out["truth"][0]["rows"] > 0
    assert "cpus" in out["machine"]
