"""The target's shared command in the two-module closed loop (issue 22): scenario keys,
the link (latency, loss), the message content against independent truths, and the
chaser's filter and feed-forward using it for every target model."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tpods_vision import cli
from tpods_vision.closedloop.assemble import execute, resolve_scenario
from tpods_vision.closedloop.scenario import (
    SCENARIO_DIR,
    SharedCommand,
    TargetMotion,
    load_scenario,
)
from tpods_vision.closedloop.shared_command import SharedCommandLink
from tpods_vision.closedloop.state import Hooks
from tpods_vision.closedloop.target import TargetTrajectory
from tpods_vision.config import ConfigError
from tpods_vision.model.actuators import ActuatorConfig, ThrusterBank
from tpods_vision.model.dynamics import Plant


def _scenario_file(tmp_path, text, name="sc.toml"):
    p = tmp_path / name
    p.write_text('name = "t"\nduration_s = 0.3\n[sensing]\nmode = "truth"\n' + text)
    return p


def test_off_by_default_in_every_shipped_scenario():
    for p in sorted(SCENARIO_DIR.glob("*.toml")):
        if 'format = "swarm"' in p.read_text():
            continue
        if p.stem.endswith("-shared"):
            assert load_scenario(p).shared_command.enabled, p.name
        else:
            assert not load_scenario(p).shared_command.enabled, p.name


@pytest.mark.parametrize("text,key", [
    ('[shared_command]\nenabled = "yes"\n', "shared_command.enabled"),
    ("[shared_command]\nenabled = true\nloss = 1.0\n", "shared_command.loss"),
    ("[shared_command]\nenabled = true\nlatency_s = nan\n", "shared_command.latency_s"),
    ("[shared_command]\nenabled = true\nlatency_s = -0.1\n", "shared_command.latency_s"),
    ("[shared_command]\nenabled = true\nperiod = 1\n", "shared_command.period"),
    ('[target]\nmotion = "trajectory"\n[shared_command]\nenabled = true\n',
     "shared_command.enabled"),
])
def test_bad_keys_name_file_and_key(tmp_path, capsys, text, key):
    p = _scenario_file(tmp_path, text)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_scenario(p)
    code = cli.main(["run", "--scenario", str(p), "--out", str(tmp_path / "o")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1, err
    assert "sc.toml" in err[0] and key in err[0]


def _link(latency=0.05, loss=0.1, seed=0, mode="ideal"):
    return SharedCommandLink(SharedCommand(True, latency, loss), Plant(),
                             ActuatorConfig(mode=mode), 0.025, 0.1, seed)


def test_link_latency_loss_and_order():
    """Each message arrives exactly latency_s later or is lost; the loss fraction of
    4000 messages is inside the binomial 4-sigma band; same seed, same losses."""
    lk = _link(latency=0.05, loss=0.2)
    got = []
    for k in range(4000):
        t = 0.1 * k
        lk.send(t, np.array([float(k), 0.0, 0.0]))
        a = lk.receive(t + 0.05 - 1e-6)           # just before it is due: not yet
        if got:
            assert a is None or a[0] == got[-1]
        a = lk.receive(t + 0.05)
        if a is not None and (not got or a[0] != got[-1]):
            got.append(a[0])
    lost = lk.counts["lost"]
    assert lk.counts["sent"] == 4000 and lk.counts["delivered"] == 4000 - lost
    assert abs(lost - 800) < 4 * math.sqrt(4000 * 0.2 * 0.8)
    assert len(got) == 4000 - lost and got == sorted(got)   # the latest, in order
    lk2 = _link(latency=0.05, loss=0.2)
    for k in range(4000):
        lk2.send(0.1 * k, np.zeros(3))
    assert lk2.counts["lost"] == lost


def test_receive_keeps_the_latest_by_send_time():
    lk = _link(latency=0.0, loss=0.0)
    lk.send(0.2, np.array([2.0, 0, 0]))
    lk.send(0.1, np.array([1.0, 0, 0]))     # an older message delivered late
    assert lk.receive(0.3)[0] == 2.0
    assert lk.receive(0.4)[0] == 2.0


def test_sine_accel_body_is_the_second_derivative_of_the_path():
    """TargetTrajectory.accel_body against central differences of its own world
    positions, rotated into the target frame (heading 30 deg)."""
    m = TargetMotion(motion="sine", amplitude_m=(0.1, 0.2), period_s=30.0, phase_deg=-90.0)
    tr = TargetTrajectory(m, np.array([0.6, 0.2, math.radians(30.0), 0, 0, 0]))
    h = 1e-3
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    for t in (0.0, 3.7, 11.0, 22.5):
        p = [tr._world(t + d)[0] for d in (-h, 0.0, h)]
        a_w = (p[0] - 2 * p[1] + p[2]) / h**2
        a_b = np.array([c * a_w[0] + s * a_w[1], -s * a_w[0] + c * a_w[1]])
        np.testing.assert_allclose(tr.accel_body(t)[:2], a_b, rtol=0, atol=1e-8)
        assert tr.accel_body(t)[2] == 0.0
    static = TargetTrajectory(TargetMotion(), np.zeros(6))
    np.testing.assert_array_equal(static.accel_body(5.0), np.zeros(3))


def test_known_accel_matches_simulated_valves():
    """A controlled target's message (Tmax x thrust-vs-duty curve at the command's duty)
    against the mean thrust of the PWM / valve simulation over 10 periods (the valves'
    6 / 15 ms delays, integrated event by event), through the force matrix."""
    plant = Plant()
    act = ActuatorConfig()              # pwm, 10 Hz, delay valves
    lk = SharedCommandLink(SharedCommand(True), plant, act, 0.025, 0.1, 0)
    cmd = np.array([0.02, 0.004, 0.0, 0.012])
    bank = ThrusterBank(act, 4, 0.025)
    bank.command(cmd, 0.0)
    for _ in range(300):                # settle 3 periods (the duty latches at 0)
        bank.step(1e-3)
    imp0 = np.asarray(bank.impulse_Ns).copy()
    for _ in range(1000):
        bank.step(1e-3)
    mean_T = (np.asarray(bank.impulse_Ns) - imp0) / 1.0
    w = plant.B @ mean_T
    want = np.array([w[0] / plant.params.mass_kg, w[1] / plant.params.mass_kg,
                     w[2] / plant.params.izz])
    got = lk.known_accel(cmd)
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-3 * 0.025 / plant.params.mass_kg)
    # the raw command would be off by the valve losses (the curve matters)
    raw = plant.B @ cmd
    assert abs(raw[0] / plant.params.mass_kg - want[0]) > abs(got[0] - want[0])


class _Probe:
    """Control hook: the EKF's held target input and the target's current command."""

    def __init__(self):
        self.rows = []

    def __call__(self, ls, row):
        ekf = ls.parts.ekf
        f = ekf.modes[0] if hasattr(ekf, "modes") else ekf
        self.rows.append((ls.t, f._last_ut.copy(), ls.parts.motions[ls.target].cmd_t))


@pytest.mark.parametrize("model", ["cv", "singer", "imm"])
def test_filter_holds_the_delivered_command(model):
    """controlled-sine (mocap, 3 s, no loss, 50 ms latency): at each control step the
    filter's target input is the known acceleration of the target's command sent at
    least latency_s earlier (the previous control step's: the 10 Hz grids coincide);
    target_accel() reports it for every model."""
    sc = resolve_scenario("controlled-sine")
    sc = dataclasses.replace(sc, duration_s=3.0, estimator={**sc.estimator,
                                                            "target_model": model},
                             sensing=dataclasses.replace(sc.sensing, mode="mocap"),
                             shared_command=SharedCommand(True, 0.05, 0.0))
    probe = _Probe()
    sent = []
    hooks = Hooks(control=[probe])

    def record(ls):
        m = ls.parts.motions[ls.target]
        if not sent or sent[-1][0] != m.cmd_t:
            sent.append((m.cmd_t, m.cmd.copy()))

    hooks.advance.append(record)
    out = execute(sc, None, progress=False, plots=False, hooks=hooks)
    link = out.summary["shared_command"]
    assert link["lost"] == 0 and link["sent"] >= 30
    lk = _link(mode=ActuatorConfig().mode)
    by_t = dict(sent)
    checked = 0
    for t, ut, _ in probe.rows:
        cands = [ts for ts in by_t if ts + 0.05 <= t + 1e-9]
        if not cands:
            np.testing.assert_array_equal(ut, 0.0)
            continue
        np.testing.assert_allclose(ut, lk.known_accel(by_t[max(cands)]), rtol=0,
                                   atol=1e-15)
        checked += 1
    assert checked >= 25


def test_shared_command_off_is_the_old_path(tmp_path):
    """enabled = false (the default) builds no link: the same summary as a scenario
    without the table (mocap controlled-sine, 2 s)."""
    sc = resolve_scenario("controlled-sine")
    sc = dataclasses.replace(sc, duration_s=2.0,
                             sensing=dataclasses.replace(sc.sensing, mode="mocap"))
    a = execute(sc, None, progress=False, plots=False)
    b = execute(dataclasses.replace(sc, shared_command=SharedCommand(False, 0.2, 0.5)),
                None, progress=False, plots=False)
    assert "shared_command" not in a.summary
    for k in ("track_rms_mm", "est_rmse_pos_mm", "nees_mean", "impulse_Ns"):
        assert a.summary[k] == b.summary[k]


@pytest.mark.slow
def test_pipelined_vision_run_same_bits_with_the_shared_command():
    """The link's sender is an advance hook (allowed with the pipeline) and its receiver
    is read in the control stage after the epoch in process is settled: a pipelined
    vision run of controlled-sine-shared gives the same log as the sequential one."""
    sc = dataclasses.replace(resolve_scenario("controlled-sine-shared"), duration_s=1.5)
    a = execute(sc, None, progress=False, plots=False, pipeline=True)
    b = execute(sc, None, progress=False, plots=False, pipeline=False)
    ca, cb = a.log.columns(), b.log.columns()
    for k in ("est_px", "est_py", "est_psi", "true_px", "true_py"):
        np.testing.assert_array_equal(ca[k], cb[k])
    assert a.summary["shared_command"] == b.summary["shared_command"]


def test_bench_pairs_off_and_on(capsys):
    """bench/shared_command.py --json: one off / on pair per model, the link counted
    only when on (mocap, 0.5 s)."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "shared_command.py"
    spec = importlib.util.spec_from_file_location("bench_shared_command", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--scenarios", "controlled-sine", "--models", "cv", "--mode", "mocap",
                     "--duration", "0.5", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["shared"] for r in rows] == [False, True]
    assert rows[0]["link"] is None and rows[1]["link"]["sent"] >= 5
    assert all(math.isfinite(r["track_rms_mm"]) for r in rows)
