"""The tracker after its ``np.r_`` constructions became ``np.concatenate`` / ``np.array``
(speed only) against copies of the former methods: the same commands, bit for bit."""

from __future__ import annotations

import types

import numpy as np

from tpods_vision.control.config import ControllerConfig
from tpods_vision.control.controllers import rot2
from tpods_vision.control.reference import Reference
from tpods_vision.control.tracker import _PEAK, eval_poly, make_tracker, quintic
from tpods_vision.model.actuators import ActuatorConfig
from tpods_vision.model.dynamics import Plant, wrap_angle


def _old_plan_to(self, t, x, target):
    if self._plan is None:
        p0 = x[0:3].copy()
        vw = rot2(x[2]) @ x[3:5]
        v0, a0 = np.r_[vw, x[5]], np.zeros(3)
    else:
        p0, v0, a0 = self._shaped(t)
    tgt = target.copy()
    tgt[2] = p0[2] + wrap_angle(tgt[2] - p0[2])
    d = np.abs(tgt - p0)
    T_xy = np.sqrt(_PEAK * max(np.hypot(d[0], d[1]), 1e-9) / self.a_lim[0])
    T_psi = np.sqrt(_PEAK * max(d[2], 1e-9) / self.a_lim[2])
    T_xy, T_psi = max(T_xy, 2 * self.period_s), max(T_psi, 2 * self.period_s)
    c_xy = quintic(p0[:2], v0[:2], a0[:2], tgt[:2], T_xy)
    c_psi = quintic(p0[2:], v0[2:], a0[2:], tgt[2:], T_psi)
    self._plan = (t, T_xy, T_psi, c_xy, c_psi, tgt)


def _old_shaped(self, t):
    t0, T_xy, T_psi, c_xy, c_psi, tgt = self._plan
    s = t - t0
    if s >= T_xy:
        pxy, vxy, axy = tgt[:2], np.zeros(2), np.zeros(2)
    else:
        pxy, vxy, axy = eval_poly(c_xy, max(s, 0.0))
    if s >= T_psi:
        pp, vp, ap = tgt[2:], np.zeros(1), np.zeros(1)
    else:
        pp, vp, ap = eval_poly(c_psi, max(s, 0.0))
    return np.r_[pxy, pp], np.r_[vxy, vp], np.r_[axy, ap]


def _old_ref_world(self, t, ref):
    if ref.smooth:
        xr, a = ref.at(t)
        vw = rot2(xr[2]) @ xr[3:5]
        return xr[0:3], np.r_[vw, xr[5]], a
    return self._shaped(t)


def _old_ff_thrust(self, psi, a_w):
    m, izz = self.plant.params.mass_kg, self.plant.params.izz
    w = np.r_[m * (rot2(psi).T @ a_w[0:2]), izz * a_w[2]]
    return self.B_pinv @ w


def _old_reference(self, t, x, ref, frame_accel=None):
    a_f = np.zeros(3) if frame_accel is None else np.asarray(frame_accel, dtype=float)
    if not ref.smooth:
        target = ref.at(t)[0][0:3]
        if self._target is None or np.any(np.abs(target - self._target) > 1e-12):
            self._plan_to(t, x, target)
            self._target = target.copy()
    p, vw, a_now = self._ref_world(t, ref)
    _, _, a_lead = self._ref_world(t + self.lead_s, ref)
    vb = rot2(p[2]).T @ vw[0:2]
    x_ref = np.r_[p, vb, vw[2]]
    a_now, a_lead = a_now + a_f, a_lead + a_f
    return x_ref, self._ff_thrust(x[2], a_now), self._ff_thrust(x[2], a_lead)


def _old_integral_terms(x, x_ref, z):
    """The integral path's two former constructions."""
    e_w = np.r_[x[0:2] - x_ref[0:2], wrap_angle(x[2] - x_ref[2])]
    zb = np.r_[rot2(x[2]).T @ z[0:2], z[2]]
    return e_w, zb


def test_tracker_same_bits_as_the_np_r_methods():
    plant = Plant()
    cfg = ControllerConfig()
    new = make_tracker(plant, 0.1, cfg, ActuatorConfig())
    old = make_tracker(plant, 0.1, cfg, ActuatorConfig())
    for name, f in (("_plan_to", _old_plan_to), ("_shaped", _old_shaped),
                    ("_ref_world", _old_ref_world), ("_ff_thrust", _old_ff_thrust),
                    ("_reference", _old_reference)):
        setattr(old, name, types.MethodType(f, old))
    rng = np.random.default_rng(3)
    sp = np.zeros(3)
    for k in range(400):
        if k % 60 == 0:
            sp = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3),
                           rng.uniform(-3, 3)])
        x = np.concatenate([rng.normal(0, 0.2, 3), rng.normal(0, 0.05, 3)])
        fa = rng.normal(0, 0.01, 3) if k % 3 else None
        a = new.update(0.1 * k, x, Reference.constant(sp), frame_accel=fa)
        b = old.update(0.1 * k, x, Reference.constant(sp), frame_accel=fa)
        assert np.array_equal(a, b), k
        assert np.array_equal(new.z, old.z) and np.array_equal(new.T_hat, old.T_hat)
    assert new.integral          # the integral path ran (its constructions below)
    for _ in range(200):
        x, xr, z = rng.normal(size=6), rng.normal(size=6), rng.normal(size=3)
        e_w, zb = _old_integral_terms(x, xr, z)
        assert np.array_equal(e_w, np.concatenate((x[0:2] - xr[0:2],
                                                   [wrap_angle(x[2] - xr[2])])))
        assert np.array_equal(zb, np.concatenate((rot2(x[2]).T @ z[0:2], [z[2]])))
