"""model.batch.advance_compiled (the compiled PWM / valve chain + rigid bodies over many
1 ms steps) against ThrusterBank.step + Plant.step_batch stepped one by one."""

from __future__ import annotations

import numpy as np
import pytest

from tpods_vision.model.actuators import ActuatorConfig, ThrusterBank
from tpods_vision.model.batch import advance_compiled, compiled_supported
from tpods_vision.model.dynamics import Plant


def run(cfg: ActuatorConfig, plant: Plant, n: int, compiled: bool, seed: int = 0,
        spans=(100, 37, 63, 100, 250, 150, 300)):
    """Commands at irregular times (some between PWM boundaries: latched later, inside
    a span), spans of fine steps in between; states after every step."""
    rng = np.random.default_rng(seed)
    dt = 1e-3
    tmax = plant.params.thrust_max_N
    bank = ThrusterBank(cfg, 4, tmax, batch=(n,))
    s = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n),
                         rng.uniform(-3, 3, n), rng.normal(0, 0.01, (n, 2)),
                         rng.normal(0, 0.3, n)])
    seq, k = [], 0
    for span in spans:
        cmd = rng.uniform(-0.005, tmax * 1.1, size=(n, 4))
        cmd[rng.random((n, 4)) < 0.2] = 0.0
        cmd[rng.random((n, 4)) < 0.1] = tmax
        bank.command(cmd, k * dt)
        if compiled:
            out = advance_compiled(bank, plant, s, span, dt)
            s = out[-1]
            seq.append(out)
        else:
            for _ in range(span):
                s = plant.step_batch(s, bank.step(dt), dt)
                seq.append(s[None])
        k += span
    return np.concatenate(seq), bank


@pytest.mark.parametrize("valve", ["delay", "ramp", "first-order"])
@pytest.mark.parametrize("sync", ["free", "restart"])
def test_compiled_equals_bank_and_plant(valve, sync):
    cfg = ActuatorConfig(valve_model=valve, pwm_sync=sync, pwm_hz=10.0 if sync == "free"
                         else 20.0)
    plant = Plant()
    a, ba = run(cfg, plant, 6, compiled=False)
    b, bb = run(cfg, plant, 6, compiled=True)
    assert a.shape == b.shape
    scale = np.maximum(np.abs(a).max(axis=0), 1e-3)
    assert np.max(np.abs(a - b) / scale) < 1e-12
    np.testing.assert_allclose(bb.impulse_Ns, ba.impulse_Ns, rtol=1e-13, atol=1e-18)
    np.testing.assert_allclose(bb.valve_open_s, ba.valve_open_s, rtol=1e-13, atol=1e-18)
    np.testing.assert_array_equal(bb.duty, ba.duty)
    assert bb.t == ba.t
    assert np.array_equal(bb.valve_open, ba.valve_open)
    # the runs switched valves and moved the modules
    assert ba.impulse_Ns.sum() > 0 and np.ptp(a[:, :, 0]) > 1e-6


def test_compiled_paper_kinematics_failed_thruster_and_fast_spin():
    """The paper's kinematics, a failed thruster, and yaw rates large enough that the
    stage headings take numpy's / libm's cos and sin (|dt/2 r| >= 0.1)."""
    cfg = ActuatorConfig()
    for p in (Plant(kinematics="paper"), Plant()):
        bank_a = ThrusterBank(cfg, 4, p.params.thrust_max_N, batch=(3,))
        bank_b = ThrusterBank(cfg, 4, p.params.thrust_max_N, batch=(3,))
        bank_a.fail([2])
        bank_b.fail([2])
        s0 = np.zeros((3, 6))
        s0[:, 5] = [0.0, 250.0, -300.0]
        cmd = np.full((3, 4), 0.6 * p.params.thrust_max_N)
        bank_a.command(cmd, 0.0)
        bank_b.command(cmd, 0.0)
        s = s0.copy()
        ref = []
        for _ in range(220):
            s = p.step_batch(s, bank_a.step(1e-3), 1e-3)
            ref.append(s)
        out = advance_compiled(bank_b, p, s0, 220, 1e-3)
        ref = np.array(ref)
        assert np.max(np.abs(out - ref) / np.maximum(np.abs(ref).max(axis=0), 1e-3)) < 1e-12
        assert bank_b.impulse_Ns[:, 1].sum() == 0.0


def test_supported_and_refused():
    p = Plant()
    assert compiled_supported(ThrusterBank(ActuatorConfig(), 4, 0.025, batch=(2,)))
    lag = ThrusterBank(ActuatorConfig(mode="lag"), 4, 0.025, batch=(2,))
    assert not compiled_supported(lag)
    with pytest.raises(ValueError, match="PWM mode"):
        advance_compiled(lag, p, np.zeros((2, 6)), 3, 1e-3)
