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
