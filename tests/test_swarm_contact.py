"""Contact, table-edge events and keep-out guidance (tpods_vision.swarm.contact) against
closed-form contact distances of two 0.10 m squares."""

from __future__ import annotations

import numpy as np
import pytest

from tpods_vision.swarm.contact import (
    ContactMonitor,
    keepout_setpoint,
    off_table,
    squares_touch,
)

E = 0.10


@pytest.mark.parametrize("psi_a,psi_b,direction,d_touch", [
    (0.0, 0.0, 0.0, E),                                 # face to face
    (0.0, np.pi / 4, 0.0, E / 2 + E / np.sqrt(2)),      # face against a corner
    (np.pi / 4, np.pi / 4, np.pi / 4, E),               # both turned, face to face
    (np.pi / 4, np.pi / 4, 0.0, E * np.sqrt(2)),        # corner to corner
    (0.0, 0.0, np.pi / 4, E * np.sqrt(2)),              # corner to corner (diagonal)
])
def test_touch_distance_closed_form(psi_a, psi_b, direction, d_touch):
    u = np.array([np.cos(direction), np.sin(direction)])
    a = np.array([0.0, 0.0, psi_a])
    for d, want in ((d_touch - 1e-6, True), (d_touch + 1e-6, False)):
        b = np.array([*(d * u), psi_b])
        assert squares_touch(a, b, E) is want, (d, want)


def test_off_table_closed_form():
    assert not off_table(np.array([1.45, 0.0, 0.0]), E, 3.0)
    assert off_table(np.array([1.4501, 0.0, 0.0]), E, 3.0)
    # turned 45 deg the corner reaches E / sqrt(2) from the centre
    assert off_table(np.array([1.45, 0.0, np.pi / 4]), E, 3.0)
    assert not off_table(np.array([1.5 - E / np.sqrt(2) - 1e-6, 0.0, np.pi / 4]), E, 3.0)


def test_monitor_records_intervals_and_planned_flag():
    mon = ContactMonitor(E, 3.0, planned=lambda i, j, t: t >= 2.0)
    s = np.zeros((3, 6))
    s[1, 0], s[2, 0] = 0.3, -0.5
    mon.check(0.0, s)
    s[1, 0] = 0.099
    mon.check(1.0, s)          # 0-1 touch (unplanned)
    s[1, 0] = 0.2
    mon.check(1.5, s)          # released
    s[1, 0] = 0.1
    mon.check(2.5, s)          # touch again (planned)
    s[2, 0] = -1.46
    mon.check(3.0, s)          # 2 off the table
    ev = mon.events
    assert [(e.kind, e.a, e.b, e.t_start, e.t_end, e.planned) for e in ev] == [
        ("contact", 0, 1, 1.0, 1.5, False), ("contact", 0, 1, 2.5, None, True),
        ("off_table", 2, -1, 3.0, None, False)]
    assert mon.counts() == {"contacts": 2, "unplanned_contacts": 1, "off_table": 1}


def test_keepout_setpoint():
    ko = 0.2
    obst = [np.array([0.0, 0.0]), np.array([0.5, 0.0])]
    sp = np.array([0.1, 0.0, 0.3])
    here = np.array([1.0, 1.0])
    out = keepout_setpoint(sp, here, obst, ko)
    assert np.isclose(np.hypot(*out[:2]), ko) and out[2] == 0.3
    assert np.allclose(out[:2], [ko, 0.0])
    for o in obst:
        assert np.hypot(*(out[:2] - o)) >= ko - 1e-12
    # outside every circle: unchanged
    far = np.array([0.25, 0.5, 0.0])
    assert np.array_equal(keepout_setpoint(far, here, obst, ko), far)
    # the module itself inside a circle backs out radially first
    out = keepout_setpoint(np.array([-0.3, 0.0, 0.0]), np.array([0.45, 0.05]), obst, ko)
    u = np.array([-0.05, 0.05]) / np.hypot(0.05, 0.05)
    assert np.allclose(out[:2], obst[1] + ko * u)
    assert np.array_equal(keepout_setpoint(sp, here, obst, 0.0), sp)


def test_check_many_equals_check_per_step():
    """ContactMonitor.check_many over spans (its pre-test skips steps) gives the events
    of check at every step: modules drifting into and out of contact and over the table
    edge, a span starting with an interval open."""
    rng = np.random.default_rng(5)
    n, m = 6, 900
    s0 = np.column_stack([rng.uniform(-1.2, 1.2, n), rng.uniform(-1.2, 1.2, n),
                          rng.uniform(-3, 3, n), rng.normal(0, 0.1, (n, 2)),
                          rng.normal(0, 1.0, n)])
    s0[1, :2] = s0[0, :2] + [0.16, 0.0]
    s0[1, 3:5] = s0[0, 3:5] - [0.5, 0.0]           # 1 drives through 0
    s0[2, :2] = [1.40, 0.2]
    s0[2, 3:5] = [0.1, 0.0]                         # 2 leaves the table
    t = np.arange(1, m + 1) * 1e-3
    seq = s0[None] + t[:, None, None] * np.c_[s0[:, 3:5], np.zeros((n, 4))][None] * 1.0
    seq[:, :, 2] = s0[:, 2] + t[:, None] * s0[:, 5]
    a = ContactMonitor(0.10, 3.0, lambda i, j, tt: i + j == 1)
    for j in range(m):
        a.check(t[j], seq[j])
    b = ContactMonitor(0.10, 3.0, lambda i, j, tt: i + j == 1)
    for lo, hi in ((0, 100), (100, 137), (137, 500), (500, 900)):
        b.check_many(t[lo:hi], seq[lo:hi])
    ea = [(e.kind, e.a, e.b, e.t_start, e.t_end, e.planned) for e in a.events]
    eb = [(e.kind, e.a, e.b, e.t_start, e.t_end, e.planned) for e in b.events]
    assert ea == eb
    kinds = {e[0] for e in ea}
    assert kinds == {"contact", "off_table"} and any(e[4] is not None for e in ea)
