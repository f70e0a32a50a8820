"""Actuators: saturation, PWM + solenoid valve transients, lag, exact impulse."""

import numpy as np
import pytest

from tpods_vision.config import ConfigError, from_dict
from tpods_vision.model.actuators import (
    ActuatorConfig,
    ThrusterBank,
    duty_from_thrust,
    saturate,
    thrust_vs_duty,
)

TMAX = 0.025
DUTIES = np.round(np.arange(21) * 0.05, 10)


def delay_fraction(d, f, t_open=0.006, t_close=0.015):
    """Closed form of the dwell/delay valve: a pulse w opens the valve for w - to + tc,
    never if w < to; it never closes if the gap P - w is <= tc."""
    P = 1.0 / f
    w = d * P
    return np.where(w < t_open, 0.0, np.where(P - w <= t_close + 1e-12, 1.0,
                                               (w - t_open + t_close) / P))


def test_saturate_and_duty():
    np.testing.assert_array_equal(saturate([-1.0, 0.01, 1.0], TMAX), [0.0, 0.01, TMAX])
    with pytest.raises(ValueError, match="NaN"):
        saturate([np.nan], TMAX)
    cfg = ActuatorConfig(min_pulse_s=0.01)  # 10 % of a 10 Hz period
    np.testing.assert_allclose(duty_from_thrust(np.array([0.002, 0.0125, 0.024]), TMAX, cfg),
                               [0.0, 0.5, 1.0])


@pytest.mark.parametrize("freq", [10.0, 20.0])
def test_delay_valve_matches_closed_form(freq):
    frac = thrust_vs_duty(freq, DUTIES)
    np.testing.assert_allclose(frac, delay_fraction(DUTIES, freq), atol=1e-9)


def test_pwm_curve_shape_paper():
    """10 Hz: monotone with many distinct levels; 20 Hz: flat near 0 % and near 100 %."""
    f10 = thrust_vs_duty(10.0, DUTIES)
    f20 = thrust_vs_duty(20.0, DUTIES)
    assert np.all(np.diff(f10) >= -1e-12)
    assert np.all(np.diff(f10[2:17]) > 0.04)          # 10 % .. 80 %: every step counts
    assert np.all(np.abs(f20[:3]) < 1e-12)                     # 0 .. 10 %: the valve never opens
    assert np.all(np.abs(f20[-7:] - 1) < 1e-12)                    # 70 .. 100 %: it never closes
    n10 = len(np.unique(np.round(f10, 9)))
    n20 = len(np.unique(np.round(f20, 9)))
    assert n10 > n20 + 3                                # 20 Hz has fewer usable levels


@pytest.mark.parametrize("model,bias", [("ramp", (0.015 - 0.006) / 2),
                                        ("first-order", (0.015 - 0.006) / 3)])
def test_other_valve_models_closed_form_mid_duty(model, bias):
    """Long pulses: ramp gives w - to/2 + tc/2; first-order gives w - to/3 + tc/3."""
    cfg = ActuatorConfig(valve_model=model)
    d = np.array([0.3, 0.5, 0.7])
    frac = thrust_vs_duty(10.0, d, cfg)
    np.testing.assert_allclose(frac, d + bias / 0.1, atol=2e-4 if model != "ramp" else 1e-9)
    # no dead zone: any positive duty gives some thrust
    assert thrust_vs_duty(20.0, [0.05], cfg)[0] > 0


@pytest.mark.parametrize("model", ["delay", "ramp", "first-order"])
def test_impulse_exact_whatever_the_step(model):
    """Mean thrust x dt sums to the same impulse for steps of 0.37 ms, 1 ms and 7 ms."""
    cfg = ActuatorConfig(valve_model=model)
    cmds = [np.array([0.004, 0.012, 0.02, 0.025]), np.array([0.02, 0.0, 0.007, 0.013])]
    totals = []
    for dt in (0.37e-3, 1e-3, 7e-3):
        bank = ThrusterBank(cfg, 4, TMAX)
        acc = np.zeros(4)
        for k, c in enumerate(cmds):
            bank.command(c, 0.5 * k)
            while bank.t < 0.5 * (k + 1) - 1e-12:
                h = min(dt, 0.5 * (k + 1) - bank.t)
                acc += bank.step(h) * h
        np.testing.assert_allclose(acc, bank.impulse_Ns, rtol=1e-12)
        totals.append(acc)
    np.testing.assert_allclose(totals[0], totals[1], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(totals[0], totals[2], rtol=1e-9, atol=1e-15)
    if model == "delay":   # valve time equals impulse / Tmax; check one thruster by hand
        np.testing.assert_allclose(bank.valve_open_s * TMAX, bank.impulse_Ns, rtol=1e-12)
        # 0.004 N -> 16 % of 100 ms -> open 16 - 6 + 15 = 25 ms per period, 5 periods
        assert bank.impulse_Ns[0] == pytest.approx(
            TMAX * (5 * 0.025 + 5 * delay_fraction(0.8, 10) * 0.1), rel=1e-12)


def test_free_running_pwm_latches_at_next_boundary_restart_at_once():
    free = ThrusterBank(ActuatorConfig(), 1, TMAX)
    free.step(0.03)
    free.command([TMAX / 2], free.t)               # mid-period: waits for t = 0.1 s
    for _ in range(100):                            # to t = 0.13
        free.step(1e-3)
        if free.t < 0.106 - 1e-9:
            assert not free.valve_open[0]
    assert free.valve_open[0]
    assert free.impulse_Ns[0] == pytest.approx(TMAX * (0.13 - 0.106), rel=1e-9)
    rst = ThrusterBank(ActuatorConfig(pwm_sync="restart"), 1, TMAX)
    rst.step(0.03)
    rst.command([TMAX / 2], rst.t)                  # period restarts at 0.03 s
    for _ in range(10):
        rst.step(1e-3)
    assert rst.impulse_Ns[0] == pytest.approx(TMAX * (0.04 - 0.036), rel=1e-9)


def test_lag_mode_step_response_closed_form():
    cfg = ActuatorConfig(mode="lag", lag_tau_s=0.1)
    bank = ThrusterBank(cfg, 4, TMAX)
    bank.command([TMAX, 0.01, 0.0, 1.0], 0.0)      # last one saturates to Tmax
    dt = 0.01
    means = np.array([bank.step(dt) for _ in range(50)])
    t = np.arange(51) * dt
    cmd = np.array([TMAX, 0.01, 0.0, TMAX])
    # exact mean over [t_k, t_k+dt] of c (1 - e^{-t/tau})
    ex = cmd * (1 - 0.1 / dt * (np.exp(-t[:-1] / 0.1) - np.exp(-t[1:] / 0.1)))[:, None]
    np.testing.assert_allclose(means, ex, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(bank.thrust, cmd * (1 - np.exp(-0.5 / 0.1)), rtol=1e-12)


def test_ideal_mode_failed_thrusters_and_batch():
    bank = ThrusterBank(ActuatorConfig(mode="ideal"), 4, TMAX, failed=(2,))
    bank.command([0.01, 0.02, 0.03, -0.01])
    np.testing.assert_allclose(bank.step(1e-3), [0.01, 0.0, TMAX, 0.0])
    # batch (3, 4) PWM bank equals three separate banks
    rng = np.random.default_rng(7)
    cmds = rng.uniform(0, TMAX, size=(3, 4))
    batch = ThrusterBank(ActuatorConfig(), 4, TMAX, failed=(3,), batch=(3,))
    batch.command(cmds)
    singles = [ThrusterBank(ActuatorConfig(), 4, TMAX, failed=(3,)) for _ in range(3)]
    for s, c in zip(singles, cmds, strict=True):
        s.command(c)
    for _ in range(250):
        out = batch.step(1e-3)
        ref = np.array([s.step(1e-3) for s in singles])
        np.testing.assert_allclose(out, ref, rtol=1e-13, atol=1e-18)
    assert np.all(batch.impulse_Ns[:, 2] == 0.0)
    assert batch.impulse_Ns.shape == (3, 4)


def test_pwm_lag_preserves_mean_thrust():
    """A first-order lag after the valve smooths but keeps the steady mean (DC gain 1)."""
    d = np.array([0.2, 0.5, 0.8])
    no_lag = thrust_vs_duty(10.0, d)
    lagged = thrust_vs_duty(10.0, d, ActuatorConfig(pwm_lag=True, lag_tau_s=0.02),
                            settle_periods=10, measure_periods=10)
    np.testing.assert_allclose(lagged, no_lag, atol=1e-6)


def test_config_validation():
    with pytest.raises(ValueError, match="mode"):
        ActuatorConfig(mode="bang")
    with pytest.raises(ConfigError, match=r"f\.toml: key 'actuators\.valve_model'"):
        from_dict(ActuatorConfig, {"valve_model": "magic"}, source="f.toml",
                  prefix="actuators")
    with pytest.raises(ConfigError, match=r"'actuators\.pwm_hz'.*>= 0.1"):
        from_dict(ActuatorConfig, {"pwm_hz": 0}, source="f.toml", prefix="actuators")
    with pytest.raises(ValueError, match="failed thruster"):
        ThrusterBank(ActuatorConfig(), 4, TMAX, failed=(5,))
    bank = ThrusterBank(ActuatorConfig(), 4, TMAX)
    bank.step(0.01)
    with pytest.raises(ValueError, match="before the bank time"):
        bank.command(np.zeros(4), 0.0)


def test_command_just_after_a_processed_boundary_joins_that_period():
    """Round-off in a caller's clock (t = 0.1 + 3 ns) must not delay the duty a period."""
    bank = ThrusterBank(ActuatorConfig(), 1, TMAX)
    bank.step(0.1 + 3e-9)                     # the boundary at 0.1 s is processed (duty 0)
    bank.command([TMAX / 2], bank.t)
    while bank.t < 0.2 - 1e-12:
        bank.step(min(1e-3, 0.2 - bank.t))
    # open from 0.106 to 0.15 + 0.015 = 0.165 s
    assert bank.impulse_Ns[0] == pytest.approx(TMAX * 0.059, rel=1e-6)
    # accumulated 1 ms steps (t = 0.1 + k ulp) behave like exact grid commands
    a, b = ThrusterBank(ActuatorConfig(), 1, TMAX), ThrusterBank(ActuatorConfig(), 1, TMAX)
    for _ in range(100):
        a.step(1e-3)
    b.step(0.1)
    for bank in (a, b):
        bank.command([TMAX * 0.3], bank.t)
        for _ in range(100):
            bank.step(1e-3)
    assert a.impulse_Ns[0] == pytest.approx(b.impulse_Ns[0], rel=1e-9)
    assert b.impulse_Ns[0] == pytest.approx(TMAX * (0.39 * 0.1), rel=1e-9)


@pytest.mark.parametrize("model", ["delay", "ramp", "first-order"])
def test_instant_valve_gives_ideal_pwm(model):
    """With zero opening/closing times every model reduces to mean thrust = duty x Tmax."""
    cfg = ActuatorConfig(valve_model=model, valve_open_s=0.0, valve_close_s=0.0)
    for f in (10.0, 20.0, 50.0):
        np.testing.assert_allclose(thrust_vs_duty(f, DUTIES, cfg), DUTIES, atol=1e-12)


@pytest.mark.parametrize("cfg", [ActuatorConfig(), ActuatorConfig(valve_model="ramp"),
                                 ActuatorConfig(valve_model="first-order"),
                                 ActuatorConfig(pwm_sync="restart"),
                                 ActuatorConfig(pwm_hz=20.0), ActuatorConfig(pwm_lag=True)])
@pytest.mark.parametrize("failed", [(), (1,)])
def test_lean_step_is_the_former_bits(cfg, failed):
    """ThrusterBank.lean_step (the event-free step without NumPy's wrappers and the
    failure masks when nothing failed) gives the bits of the former path: mean thrusts,
    impulse, valve time, opening, clock; random commands, uneven steps, a failure
    mid-run."""
    from tpods_vision.model.actuators import ThrusterBank

    res = []
    saved = ThrusterBank.lean_step
    try:
        for lean in (False, True):
            ThrusterBank.lean_step = lean
            g = np.random.default_rng(2)
            b = ThrusterBank(cfg, 4, 0.025, failed=failed)
            outs = []
            for k in range(1500):
                if k % 37 == 0:
                    b.command(g.uniform(-0.005, 0.03, 4), b.t)
                if k == 700 and not failed:
                    b.fail([3])
                outs.append(b.step(1e-3 if k % 5 else 7e-4))
            res.append((np.array(outs), b.impulse_Ns, b.valve_open_s, b.opening, b.t))
    finally:
        ThrusterBank.lean_step = saved
    (a, ia, va, oa, ta), (c, ic, vc, oc, tc) = res
    for x, y in ((a, c), (ia, ic), (va, vc), (oa, oc)):
        np.testing.assert_array_equal(x, y)
    assert ta == tc
    assert np.all(ia > 0) if not failed else ia[0] == 0.0
