"""control.tracker.update_many (the trackers of a swarm's modules updated as one stacked
computation) against one Tracker.update each: the same commands and state, bit for
bit, through re-plans, error limits, saturation, the PWM compensator's held periods."""

from __future__ import annotations

import numpy as np

from tpods_vision.control.config import ControllerConfig
from tpods_vision.control.controllers import make_controller
from tpods_vision.control.reference import Reference
from tpods_vision.control.tracker import can_update_many, make_tracker, update_many
from tpods_vision.model.actuators import ActuatorConfig
from tpods_vision.model.dynamics import Plant


def _state(tr):
    c = tr.compensator
    return (tr.T_hat, tr.z, tr.prev_e_int, tr.last_scale, tr.saturated_steps, c.carry, c.cmd,
            c.delivered, tr._target)


def test_update_many_same_bits_as_one_by_one():
    plant, cfg, act = Plant(), ControllerConfig(), ActuatorConfig()
    n = 9
    one = [make_tracker(plant, 0.1, cfg, act) for _ in range(n)]
    many = [make_tracker(plant, 0.1, cfg, act) for _ in range(n)]
    assert can_update_many(many)
    rng = np.random.default_rng(4)
    sp = rng.uniform(-0.3, 0.3, (n, 3))
    sat = held = 0
    for k in range(300):
        t = 0.1 * k + (0.037 if k % 50 == 49 else 0.0)     # now and then off the PWM grid
        if k % 40 == 0:
            sp = rng.uniform(-0.4, 0.4, (n, 3))
        moved = rng.random(n) < 0.05
        sp[moved] += rng.normal(0.0, 0.05, (moved.sum(), 3))   # some targets move alone
        scale = 1.0 if k % 7 else 10.0                     # large errors: limits, saturation
        X = np.column_stack([rng.normal(0.0, 0.1 * scale, (n, 3)),
                             rng.normal(0.0, 0.05, (n, 3))])
        a = np.array([tr.update(t, x, Reference.constant(s))
                      for tr, x, s in zip(one, X, sp, strict=True)])
        b = update_many(many, t, X, sp)
        assert np.array_equal(a, b), k
        for ta, tb in zip(one, many, strict=True):
            for u, v in zip(_state(ta), _state(tb), strict=True):
                assert np.array_equal(np.asarray(u, dtype=float), np.asarray(v, dtype=float)), k
        sat += sum(tr.last_scale < 1.0 for tr in many)
        held += abs(t / 0.1 - round(t / 0.1)) > 1e-6
    assert sat > 20 and held >= 5


def test_update_many_falls_back_for_other_controllers():
    plant, act = Plant(), ActuatorConfig()
    ctrls = [make_controller("sdr", plant, 0.1, ControllerConfig(), act) for _ in range(3)]
    ref = [make_controller("sdr", plant, 0.1, ControllerConfig(), act) for _ in range(3)]
    assert not can_update_many(ctrls)
    X = np.random.default_rng(1).normal(0.0, 0.1, (3, 6))
    sp = np.zeros((3, 3))
    a = np.array([c.update(0.0, x, Reference.constant(s)) for c, x, s in zip(ref, X, sp,
                                                                              strict=True)])
    assert np.array_equal(update_many(ctrls, 0.0, X, sp), a)
