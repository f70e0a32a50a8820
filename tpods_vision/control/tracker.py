"""A two-degree-of-freedom tracker: reference model + feed-forward + PI-SDR feedback.

The paper's regulators see only the set point, so on a moving set point they lag
(its Figures 7 and 8); the NZSP term cannot help because for this plant every pose is
an equilibrium with zero thrust (pinzsp.py). The tracker adds what a control
engineer would:

1. **Feed-forward of the reference's acceleration.** A rigid body with world
   acceleration ``a_w`` needs the body force ``F_b = m R(psi)' a_w`` (derivation:
   ``d/dt (R v_b) = R (v_b' + r S v_b) = R F_b / m``: the Coriolis terms of the body
   equations cancel exactly) and moment ``Mz = Izz alpha``; the thrusts are the
   minimum-norm ``B^+ (F_b, Mz)``, made unidirectional by the allocation.
2. **Lead for the actuator and the hold.** The thrust lags its command by the first
   order ``tau`` and the command is held for one period, so the feed-forward is
   taken from the reference at ``t + tau + period/2`` (``T(t) ~ Tc(t - tau)``).
3. **Full-state error feedback** with the PI-SDR gains on the error between the
   state and the *reference state* (pose, velocities and the predicted thrusts
   against the feed-forward thrusts): the feedback only corrects model errors.
4. **Step shaping** (the second degree of freedom). A step is not a trajectory the
   plant can follow: a raw step saturates the thrusters and winds up the
   integrators. When the reference is not smooth (``Reference.smooth`` false, i.e.
   a held pose) the tracker plans a quintic (minimum-jerk) transfer from its
   present reference state to the new pose, with the duration chosen so that the
   peak acceleration ``(10 / sqrt 3) D / T^2`` is ``tracker_accel_frac`` of the
   acceleration the thrusters can give in any direction (computed with the
   allocator), and tracks it with 1.-3.
"""

from __future__ import annotations

import numpy as np

from tpods_vision.control.allocation import Allocator
from tpods_vision.control.config import ControllerConfig
from tpods_vision.control.controllers import StateFeedbackController, rot2, weights
from tpods_vision.control.design import design_model, sdr
from tpods_vision.control.reference import Reference
from tpods_vision.model.actuators import ActuatorConfig
from tpods_vision.model.dynamics import Plant, wrap_angle

_PEAK = 10.0 / np.sqrt(3.0)   # peak |a| of a rest-to-rest quintic: _PEAK * D / T^2


def quintic(p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, pf: np.ndarray,
            T: float) -> np.ndarray:
    """Coefficients c (6, k) of p(s) = sum c_j s^j from (p0, v0, a0) to (pf, 0, 0) in T [s]."""
    M = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4],
                  [6 * T, 12 * T**2, 20 * T**3]])
    rhs = np.stack([pf - p0 - v0 * T - 0.5 * a0 * T**2, -v0 - a0 * T, -a0])
    c345 = np.linalg.solve(M, rhs)
    return np.vstack([p0, v0, 0.5 * a0, c345])


def eval_poly(c: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity, acceleration of polynomial coefficients ``c`` at ``s``."""
    j = np.arange(6)[:, None]
    p = (c * s ** j).sum(0)
    v = (c[1:] * j[1:] * s ** (j[1:] - 1)).sum(0)
    a = (c[2:] * j[2:] * (j[2:] - 1) * s ** (j[2:] - 2)).sum(0)
    return p, v, a


def available_accel(plant: Plant, n_dir: int = 72) -> tuple[float, float]:
    """Smallest over directions of the largest pure-force acceleration [m/s^2], and the
    largest pure-moment angular acceleration [rad/s^2], with every thruster <= Tmax."""
    al = Allocator(plant.B, plant.params.thrust_max_N)
    big = 10.0 * plant.params.thrust_max_N * plant.B.shape[1]
    fmax = []
    for th in np.linspace(0.0, np.pi, n_dir, endpoint=False):
        fmax.append(al.allocate(np.array([big * np.cos(th), big * np.sin(th), 0.0])).scale * big)
    mz = al.allocate(np.array([0.0, 0.0, big])).scale * big
    return float(min(fmax)) / plant.params.mass_kg, float(mz) / plant.params.izz


class Tracker(StateFeedbackController):
    """Reference-model tracker (see the module docstring); same interface as the others."""

    def __init__(self, plant: Plant, period_s: float, cfg: ControllerConfig, K: np.ndarray,
                 n_lag: int, integral: bool, gain_columns: tuple[str, ...],
                 actuators: ActuatorConfig | None):
        super().__init__("tracker", plant, period_s, cfg, K, n_lag, integral,
                         use_ref_velocity=True, gain_columns=gain_columns,
                         actuators=actuators)
        a_xy, a_psi = available_accel(plant)
        self.a_lim = np.array([a_xy, a_xy, a_psi]) * cfg.tracker_accel_frac
        tau = plant.params.actuator_tau_s
        self.lead_s = (tau + 0.5 * period_s) if cfg.tracker_lead else 0.0
        if cfg.tracker_error_limit_m > 0:
            self.error_limit = (cfg.tracker_error_limit_m,
                                np.radians(cfg.tracker_error_limit_deg))

    def reset(self) -> None:
        super().reset()
        self._plan = None          # (t0, T_xy, T_psi, coeffs (6, 3))
        self._target = None

    def _plan_to(self, t: float, x: np.ndarray, target: np.ndarray) -> None:
        if self._plan is None:
            p0 = x[0:3].copy()
            vw = rot2(x[2]) @ x[3:5]
            v0, a0 = np.array([vw[0], vw[1], x[5]]), np.zeros(3)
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

    def _shaped(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
        return np.concatenate((pxy, pp)), np.concatenate((vxy, vp)), np.concatenate((axy, ap))

    def _ref_world(self, t: float, ref: Reference) -> tuple[np.ndarray, np.ndarray,
                                                            np.ndarray]:
        """Pose (3,), world velocity (3,), world acceleration (3,) of the reference."""
        if ref.smooth:
            xr, a = ref.at(t)
            vw = rot2(xr[2]) @ xr[3:5]
            return xr[0:3], np.array([vw[0], vw[1], xr[5]]), a
        return self._shaped(t)

    def _ff_thrust(self, psi: float, a_w: np.ndarray) -> np.ndarray:
        m, izz = self.plant.params.mass_kg, self.plant.params.izz
        w = np.concatenate((m * (rot2(psi).T @ a_w[0:2]), [izz * a_w[2]]))
        return self.B_pinv @ w

    #: ``update(..., frame_accel=a_f)``: the acceleration (ax, ay, alpha) of the
    #: controller's own reference frame, in that frame [m/s^2, rad/s^2], passed by a
    #: caller that controls relative to a moving frame (the closed loop's target frame).
    #: Following a pose held in a frame that accelerates by a_f needs the inertial
    #: acceleration a_f, so it is added to the feed-forward; None (zero) for an
    #: inertial frame.
    takes_frame_accel = True

    def _reference(self, t: float, x: np.ndarray, ref: Reference,
                   frame_accel: np.ndarray | None = None):
        a_f = np.zeros(3) if frame_accel is None else np.asarray(frame_accel, dtype=float)
        if not ref.smooth:
            target = ref.at(t)[0][0:3]
            if self._target is None or np.any(np.abs(target - self._target) > 1e-12):
                self._plan_to(t, x, target)
                self._target = target.copy()
        p, vw, a_now = self._ref_world(t, ref)
        _, _, a_lead = self._ref_world(t + self.lead_s, ref)
        vb = rot2(p[2]).T @ vw[0:2]
        x_ref = np.concatenate((p, vb, [vw[2]]))
        a_now, a_lead = a_now + a_f, a_lead + a_f
        return x_ref, self._ff_thrust(x[2], a_now), self._ff_thrust(x[2], a_lead)


def make_tracker(plant: Plant, period_s: float, cfg: ControllerConfig,
                 actuators: ActuatorConfig | None = None) -> Tracker:
    """The tracker with SDR gains (PI-augmented if ``cfg.tracker_integral``)."""
    tau = plant.params.actuator_tau_s if cfg.lag_in_design else None
    tau = tau if tau else None
    n_lag = plant.B.shape[1] if tau else 0
    model = design_model(plant, tau, integral=cfg.tracker_integral)
    Q, R = weights(plant, cfg, n_lag, cfg.tracker_integral)
    K, _ = sdr(model.A, model.B, Q, R, period_s)
    return Tracker(plant, period_s, cfg, K, n_lag, cfg.tracker_integral, model.state_names,
                   actuators)


def _eval_poly_rows(c: np.ndarray, s: np.ndarray):
    """:func:`eval_poly` of each row: coefficients c (K, 6, k), times s (K,)."""
    j = np.arange(6)[:, None]
    S = s[:, None, None]
    p = (c * S ** j).sum(1)
    v = (c[:, 1:] * j[1:] * S ** (j[1:] - 1)).sum(1)
    a = (c[:, 2:] * j[2:] * (j[2:] - 1) * S ** (j[2:] - 2)).sum(1)
    return p, v, a


def _rot2_rows(psi: np.ndarray) -> np.ndarray:
    """``rot2`` of each angle (K,) -> (K, 2, 2)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def _mv(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Each row's M @ v: M (K, a, b) or (a, b), v (K, b) -> (K, a)."""
    M = np.broadcast_to(M, (len(v),) + M.shape[-2:])
    return (M @ v[:, :, None])[:, :, 0]


def can_update_many(trackers: list) -> bool:
    """Whether :func:`update_many` covers these controllers: trackers of one design
    (gains, plant, allocator, PWM compensator), PI with the thrust-lag states, the error
    limit, the closed-form allocation and the free-running PWM compensator."""
    a = trackers[0]
    if type(a) is not Tracker or a.pi12 is not None or not a.integral or not a.n_lag \
            or not a.use_ref_velocity or a.error_limit is None or a.compensator is None \
            or a.compensator.cfg.pwm_sync != "free" or type(a.allocator) is not Allocator \
            or a.allocator.null is None or len(a.allocator.working) != a.allocator.n:
        return False
    for b in trackers[1:]:
        if type(b) is not Tracker or b.plant is not a.plant or b.cfg != a.cfg \
                or b.period_s != a.period_s or b.lead_s != a.lead_s \
                or b.error_limit != a.error_limit or b.lag_a != a.lag_a \
                or b.compensator is None or b.compensator.cfg != a.compensator.cfg \
                or type(b.allocator) is not Allocator \
                or not all(np.array_equal(getattr(a, k), getattr(b, k))
                           for k in ("K", "B_pinv", "P_range", "a_lim")) \
                or not np.array_equal(a.allocator.B, b.allocator.B) \
                or not np.array_equal(a.compensator.frac_grid, b.compensator.frac_grid) \
                or not np.array_equal(a.compensator.duty_grid, b.compensator.duty_grid):
            return False
    return True


def update_many(trackers: list, t: float, states: np.ndarray, setpoints: np.ndarray,
                batchable: bool | None = None) -> np.ndarray:
    """``[tr.update(t, x, Reference.constant(sp)) for tr, x, sp in zip(...)]`` (held
    set points, no frame acceleration) as one stacked computation when
    :func:`can_update_many` holds, else one by one: the same operations per row in the same
    order (tests/test_control_update_many.py: the same bits), each tracker's state
    (plan, thrust prediction, integrator, compensator) updated as its ``update`` does.
    ``batchable``: :func:`can_update_many` of these trackers (or of a set holding them) when
    the caller knows it; None: checked here. Returns the thrust commands (K, m)."""
    X = np.asarray(states, dtype=np.float64).reshape(len(trackers), 6)
    SP = np.asarray(setpoints, dtype=np.float64).reshape(len(trackers), 3)
    if len(trackers) == 0:
        return np.zeros((0, 0))
    if batchable is None:
        batchable = can_update_many(trackers)
    if len(trackers) == 1 or not batchable:
        return np.array([tr.update(t, x, Reference.constant(sp))
                         for tr, x, sp in zip(trackers, X, SP, strict=True)])
    a = trackers[0]
    K = len(trackers)
    # the reference: (re)plan where the held target moved (per tracker, as _reference)
    for tr, x, sp in zip(trackers, X, SP, strict=True):
        target = np.array(sp, dtype=np.float64).reshape(3)   # = Reference.constant's pose
        if tr._target is None or np.any(np.abs(target - tr._target) > 1e-12):
            tr._plan_to(t, x, target)
            tr._target = target.copy()
    t0 = np.array([tr._plan[0] for tr in trackers])
    T_xy = np.array([tr._plan[1] for tr in trackers])
    T_psi = np.array([tr._plan[2] for tr in trackers])
    c_xy = np.array([tr._plan[3] for tr in trackers])
    c_psi = np.array([tr._plan[4] for tr in trackers])
    tgt = np.array([tr._plan[5] for tr in trackers])

    def shaped(tq):
        s = tq - t0
        sx = np.where(0.0 > s, 0.0, s)                      # max(s, 0.0)
        pe, ve, ae = _eval_poly_rows(c_xy, sx)
        qe, we, be = _eval_poly_rows(c_psi, sx)
        far, farp = (s >= T_xy)[:, None], (s >= T_psi)[:, None]
        pxy, vxy, axy = np.where(far, tgt[:, :2], pe), np.where(far, 0.0, ve), \
            np.where(far, 0.0, ae)
        pp, vp, ap = np.where(farp, tgt[:, 2:], qe), np.where(farp, 0.0, we), \
            np.where(farp, 0.0, be)
        return np.concatenate((pxy, pp), 1), np.concatenate((vxy, vp), 1), \
            np.concatenate((axy, ap), 1)

    p, vw, a_now = shaped(t)
    _, _, a_lead = shaped(t + a.lead_s)
    vb = _mv(np.swapaxes(_rot2_rows(p[:, 2]), 1, 2), vw[:, 0:2])
    x_ref = np.concatenate((p, vb, vw[:, 2:3]), 1)
    a_f = np.zeros(3)
    a_now, a_lead = a_now + a_f, a_lead + a_f
    m_kg, izz = a.plant.params.mass_kg, a.plant.params.izz
    Rxt = np.swapaxes(_rot2_rows(X[:, 2]), 1, 2)

    def ff(a_w):
        w = np.concatenate((m_kg * _mv(Rxt, a_w[:, 0:2]), izz * a_w[:, 2:3]), 1)
        return _mv(a.B_pinv, w)

    T_ref_now, u_ff = ff(a_now), ff(a_lead)
    # body_error
    e = np.empty((K, 6))
    e[:, 0:2] = _mv(Rxt, X[:, 0:2] - x_ref[:, 0:2])
    e[:, 2] = wrap_angle(X[:, 2] - x_ref[:, 2])
    v_ref_w = _mv(_rot2_rows(x_ref[:, 2]), x_ref[:, 3:5])
    e[:, 3:5] = X[:, 3:5] - _mv(Rxt, v_ref_w)
    e[:, 5] = X[:, 5] - x_ref[:, 5]
    lim_p, lim_psi = a.error_limit
    n_p = np.hypot(e[:, 0], e[:, 1])
    bp = n_p > lim_p
    e[bp, 0:2] *= (lim_p / n_p[bp])[:, None]
    bpsi = np.abs(e[:, 2]) > lim_psi
    e[bpsi, 2] = np.sign(e[bpsi, 2]) * lim_psi
    big = bp | bpsi
    T_hat = np.array([tr.T_hat for tr in trackers])
    u = u_ff - _mv(a.Kx, e)
    u = u - _mv(a.KT, _mv(a.P_range, T_hat) - T_ref_now)
    z = np.array([tr.z for tr in trackers])
    z_prev = z.copy()
    e_w = np.concatenate((X[:, 0:2] - x_ref[:, 0:2], wrap_angle(X[:, 2] - x_ref[:, 2])[:, None]),
                         1)
    has = np.array([tr.prev_e_int is not None for tr in trackers])
    prev = np.array([tr.prev_e_int if tr.prev_e_int is not None else np.zeros(3)
                     for tr in trackers])
    step_z = (has & ~big)[:, None]
    z = np.where(step_z, z + 0.5 * a.period_s * (e_w + prev), z)
    zb = np.concatenate((_mv(Rxt, z[:, 0:2]), z[:, 2:3]), 1)
    u = u - _mv(a.Ki, zb)
    # allocation (Allocator.allocate, the closed form with the null vector)
    al = a.allocator
    wr = _mv(a.plant.B, u)
    nv, tmax = al.null, al.thrust_max
    pa = _mv(al.Bw_pinv, wr)
    q = pa / nv
    c_lo = np.max(-q, axis=1)
    c_hi = np.min((tmax - pa) / nv, axis=1)
    alpha = np.ones(K)
    sat = c_lo > c_hi
    if sat.any():
        d = q[:, None, :] - q[:, :, None]
        with np.errstate(divide="ignore"):
            lim = np.where(d > 0, tmax / (nv[None, None, :] * d), np.inf)
        lmin = lim.reshape(K, -1).min(axis=1)
        alpha = np.where(sat, np.where(lmin < 1.0, lmin, 1.0), 1.0)
        pa = np.where(sat[:, None], alpha[:, None] * pa, pa)
        c_lo = np.where(sat, alpha * c_lo, c_lo)
    thrust = np.clip(pa + c_lo[:, None] * nv, 0.0, tmax)
    saturated = alpha < 1.0 - 1e-12
    if a.cfg.antiwindup == "conditional":
        z = np.where(saturated[:, None], z_prev, z)
    # the PWM compensator (PwmCompensator.update, free-running)
    comp = a.compensator
    kk = t / comp.period
    if abs(kk - round(kk)) > 1e-6:
        cmd = np.array([tr.compensator.cmd for tr in trackers])
        delivered = np.array([tr.compensator.delivered for tr in trackers])
        carry = None
    else:
        want = np.clip(thrust / comp.thrust_max, 0.0, 1.0)
        total = want + np.array([tr.compensator.carry for tr in trackers])
        out = np.where(total >= comp.f_min, np.minimum(total, comp.f_max),
                       np.where(total >= 0.5 * comp.f_min, comp.f_min, 0.0))
        carry = np.clip(total - out, -comp.f_min, comp.f_min)
        duty = np.where(out > 0, comp.duty_for(np.maximum(out, comp.f_min)), 0.0)
        cmd = duty * comp.thrust_max
        delivered = out * comp.thrust_max
    T_hat = a.lag_a * T_hat + (1.0 - a.lag_a) * delivered
    for i, tr in enumerate(trackers):
        tr.z = z[i].copy()
        tr.prev_e_int = e_w[i].copy()
        tr.last_scale = float(alpha[i])
        if saturated[i]:
            tr.saturated_steps += 1
        if carry is not None:
            tr.compensator.carry = carry[i].copy()
            tr.compensator.cmd = cmd[i].copy()
            tr.compensator.delivered = delivered[i].copy()
        tr.T_hat = T_hat[i].copy()
    return cmd.copy()
