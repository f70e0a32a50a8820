"""The swarm runner's batched parts against independent per-module references."""

from __future__ import annotations

import numpy as np

from tpods_vision.model.actuators import ThrusterBank
from tpods_vision.swarm.assemble import build_runner
from tpods_vision.swarm.scenario import convoy_scenario


def test_batched_bank_equals_separate_banks_replayed():
    """One ThrusterBank(batch=(N,)) in the runner gives every module's impulse, valve
    time and duty of N separate banks fed the logged commands, to rounding."""
    sc = convoy_scenario(4, mode="mocap", duration_s=1.0, seed=2)
    runner = build_runner(sc)
    out = runner.run()
    every, dt = runner.every_control, runner.dt
    assert len(runner.active) >= 3
    moved = 0
    for i in runner.active:
        cmds = {round(r.t / dt): r.cmd for r in out.modules if r.module == i}
        bank = ThrusterBank(runner.actuators, 4, runner.plant.params.thrust_max_N)
        for k in range(runner.n_steps + 1):       # the loop's last step only commands
            if k % every == 0:
                bank.command(cmds[k], k * dt)
            if k < runner.n_steps:
                bank.step(dt)
        np.testing.assert_allclose(runner.banks[i].impulse_Ns, bank.impulse_Ns,
                                   rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(runner.banks[i].valve_open_s, bank.valve_open_s,
                                   rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(runner.banks[i].duty, bank.duty)
        moved += int(np.sum(bank.impulse_Ns) > 0)
    assert moved >= 2                       # the modules did fire
