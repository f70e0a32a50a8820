"""The swarm runner's batched parts against independent per-module references."""

from __future__ import annotations

import numpy as np
import pytest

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


def _numbers(d, p=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _numbers(v, p + k + ".")
        elif isinstance(v, int | float) and not isinstance(v, bool):
            yield p + k, v


def test_batched_filter_and_compiled_dynamics_equal_the_per_step_loop():
    """The runner's fast path (all tracks in one BatchRelativeEKF, the fine steps between
    events in one compiled call, the contact pre-test over a span) against the per-track
    filters and one bank.step + step_batch + contact check per 1 ms step: the same
    summary to rounding, the same events and counts; and the same bits when repeated."""
    from tpods_vision.estimation.filter import RelativeEKF
    from tpods_vision.vision.sensing.projection import build_projection_swarm

    sc = convoy_scenario(8, mode="vision", duration_s=1.5, seed=4)
    outs = []
    for fast in (False, True, True):
        r = build_runner(sc, sensor_factory=build_projection_swarm(sc))
        assert r.batch is not None and r.compiled
        if not fast:
            r.batch, r.compiled = None, False
        outs.append(r.run())
        if not fast:
            assert all(type(t.ekf) is RelativeEKF for t in r.tracks.values())
    slow, fast, again = (o.summary for o in outs)
    skip = ("time", "rtf", "ms_per", "s_per")
    a, b = dict(_numbers(slow)), dict(_numbers(fast))
    assert a.keys() == b.keys()
    for k in a:
        if not any(s in k for s in skip):
            assert b[k] == pytest.approx(a[k], rel=1e-8, abs=1e-12), k
    assert slow["tracks"].keys() == fast["tracks"].keys() and len(fast["tracks"]) >= 6
    for k, v in slow["tracks"].items():
        assert (v["inits"], v["accepted"], v["gated"], v["lost"]) == \
            tuple(fast["tracks"][k][c] for c in ("inits", "accepted", "gated", "lost"))
    assert slow["contact_events"] == fast["contact_events"]
    c = dict(_numbers(again))
    assert all(c[k] == b[k] for k in b if not any(s in k for s in skip))
    np.testing.assert_array_equal(np.array([m.state for m in outs[1].modules]),
                                  np.array([m.state for m in outs[2].modules]))


def test_mocap_at_50hz_keeps_the_per_track_filters():
    """Mocap at 50 Hz with a 30 ms latency and a 0.1 s controller delivers measurements
    captured before the tracks' time: the runner keeps the per-track filters (replay)."""
    sc = convoy_scenario(3, mode="mocap", duration_s=0.2, seed=1)
    r = build_runner(sc)
    assert not r.in_order() and r.batch is None


def test_relative_poses_same_bits_as_relative_state():
    from tpods_vision.closedloop.relative import relative_state
    from tpods_vision.swarm.runner import relative_poses

    rng = np.random.default_rng(3)
    a = rng.normal(size=(5000, 6)) * [1, 1, 3, 0.1, 0.1, 1]
    b = rng.normal(size=(5000, 6)) * [1, 1, 3, 0.1, 0.1, 1]
    ref = np.array([relative_state(x, y)[:3] for x, y in zip(a, b, strict=True)])
    assert np.array_equal(relative_poses(a, b), ref)
