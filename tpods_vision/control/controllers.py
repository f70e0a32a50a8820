"""Controllers: DLQR, SDR, PI-NZSP-SDR (and the tracker, tracker.py) behind one interface.

Contract (used by the closed-loop engine)::

    ctrl.period_s                      # controller period [s]
    ctrl.reset()
    ctrl.update(t, x, ref) -> (4,)     # thrust commands [N], 0 <= Ti <= Tmax

``x = (x, y, psi, u, v, r)`` is the dynamics.py state (world pose, body velocities).

Large angles. The gains are designed on the model linearised at psi = 0. The
rigid-body dynamics are invariant to translation and rotation of the world frame,
so at any heading the same gains apply to the error expressed in the *current
body frame*: ``e_p = R(psi)' (p - p_ref)``, ``e_psi = wrap(psi - psi_ref)``,
``e_v = v_b - R(psi)' v_ref_w``. (Feeding world-frame position errors to the
psi = 0 gains would push sideways at psi = 90 deg and, since R(180 deg) = -I, turn
the position feedback positive at 180 deg.)

Thrust lag. With ``lag_in_design`` the design model carries the actual thrusts as
states; the controller predicts them from its own (allocated) commands with the
exact ZOH solution ``T_hat+ = a T_hat + (1 - a) Tc``, ``a = exp(-period / tau)``.

Signed design, unidirectional plant. The linear gains produce signed thrusts
``u_lin``; only the wrench ``B u_lin`` matters, which allocation.py realises with
0 <= Ti <= Tmax (adding null-space thrust, scaling down when infeasible).
"""

from __future__ import annotations

import numpy as np

from tpods_vision.control.allocation import Allocator
from tpods_vision.control.config import ControllerConfig
from tpods_vision.control.design import bryson, c2d, design_model, dlqr, sdr
from tpods_vision.control.modulation import PwmCompensator
from tpods_vision.control.pinzsp import nzsp
from tpods_vision.control.reference import Reference
from tpods_vision.geometry import rot2
from tpods_vision.model.actuators import ActuatorConfig
from tpods_vision.model.dynamics import Plant, wrap_angle

CONTROLLER_NAMES = ("dlqr", "sdr", "pinzsp", "tracker", "mpc")


def body_error(x: np.ndarray, x_ref: np.ndarray, use_ref_velocity: bool = True) -> np.ndarray:
    """State error (6,) in the current body frame (see the module docstring).

    Reference velocities in ``x_ref`` are body velocities at heading ``x_ref[2]``.
    """
    R = rot2(x[2])
    e = np.empty(6)
    e[0:2] = R.T @ (x[0:2] - x_ref[0:2])
    e[2] = wrap_angle(x[2] - x_ref[2])
    if use_ref_velocity:
        v_ref_w = rot2(x_ref[2]) @ x_ref[3:5]
        e[3:5] = x[3:5] - R.T @ v_ref_w
        e[5] = x[5] - x_ref[5]
    else:
        e[3:6] = x[3:6]
    return e


def weights(plant: Plant, cfg: ControllerConfig, n_lag: int,
            integral: bool) -> tuple[np.ndarray, np.ndarray]:
    """Bryson Q, R for the design model (lag states unweighted)."""
    xs = [cfg.x_max_m, cfg.y_max_m, np.radians(cfg.psi_max_deg), cfg.u_max_mps,
          cfg.v_max_mps, np.radians(cfg.r_max_degps)] + [np.inf] * n_lag
    if integral:
        xs += [cfg.int_xy_max_ms, cfg.int_xy_max_ms, np.radians(cfg.int_psi_max_degs)]
    m = plant.B.shape[1]
    return bryson(np.array(xs), np.full(m, cfg.thrust_max_frac * plant.params.thrust_max_N))


class StateFeedbackController:
    """Linear state feedback on body-frame errors, with optional integral and lag states.

    ``u_lin = u_ff - Kx e - KT (P T_hat - T_ref) - Ki R(psi)' z`` followed by
    unidirectional allocation. ``P = B^+ B`` removes the null-space part of the
    predicted thrust (it has no effect on the motion).

    Parameters
    ----------
    name : str
    plant : Plant
    period_s : float
        Controller period T [s].
    cfg : ControllerConfig
    K : ndarray (m, n)
        Gain on the design-model state (x6, [T], [z]).
    n_lag : int
        Number of lag states in K (0 or m).
    integral : bool
        Whether K has the three integral columns.
    use_ref_velocity : bool
        Use the reference velocities (False: regulate velocities to zero, the paper's
        regulators, which know only the set point).
    pi12, pi22 : ndarray, optional
        NZSP matrices (n_plant, 3), (m, 3): the PI-NZSP law (pinzsp.py).
    gain_columns : tuple of str
    actuators : ActuatorConfig, optional
        The actuator model the commands drive; with ``cfg.pwm_compensation`` and a
        PWM model the commands pass through modulation.PwmCompensator.
    """

    def __init__(self, name: str, plant: Plant, period_s: float, cfg: ControllerConfig,
                 K: np.ndarray, n_lag: int, integral: bool, use_ref_velocity: bool = False,
                 pi12: np.ndarray | None = None, pi22: np.ndarray | None = None,
                 gain_columns: tuple[str, ...] = (),
                 actuators: ActuatorConfig | None = None):
        if not period_s > 0:
            raise ValueError(f"controller period_s must be > 0, got {period_s}")
        self.name = name
        self.plant = plant
        self.period_s = float(period_s)
        self.cfg = cfg
        self.K = np.asarray(K, dtype=np.float64)
        self.n_lag = n_lag
        self.integral = integral
        self.use_ref_velocity = use_ref_velocity
        self.pi12, self.pi22 = pi12, pi22
        self.gain_columns = gain_columns
        self.error_limit: tuple[float, float] | None = None
        self.Kx = self.K[:, :6]
        self.KT = self.K[:, 6:6 + n_lag]
        self.Ki = self.K[:, 6 + n_lag:] if integral else np.zeros((self.K.shape[0], 3))
        Bt = plant.B
        self.B_pinv = np.linalg.pinv(Bt)
        self.P_range = self.B_pinv @ Bt
        self.allocator = Allocator(Bt, plant.params.thrust_max_N)
        tau = plant.params.actuator_tau_s
        self.lag_a = float(np.exp(-self.period_s / tau)) if tau > 0 else 0.0
        self.compensator = None
        if actuators is not None and actuators.mode == "pwm" and cfg.pwm_compensation:
            self.compensator = PwmCompensator(actuators, Bt.shape[1], plant.params.thrust_max_N)
        self.reset()

    def reset(self) -> None:
        """Clear the integrators, the thrust prediction and the saturation record."""
        m = self.K.shape[0]
        self.T_hat = np.zeros(m)
        self.z = np.zeros(3)
        self.prev_e_int: np.ndarray | None = None
        self.last_scale = 1.0
        self.saturated_steps = 0
        if getattr(self, "compensator", None) is not None:
            self.compensator.reset()

    # hooks the tracker overrides -------------------------------------------------
    def _reference(self, t: float, x: np.ndarray, ref: Reference,
                   frame_accel: np.ndarray | None = None):
        """Reference state (6,), current feed-forward thrust and commanded feed-forward
        (``frame_accel``: see :meth:`update`; ignored unless ``takes_frame_accel``)."""
        x_ref, _ = ref.at(t)
        m = self.K.shape[0]
        return x_ref, np.zeros(m), np.zeros(m)

    #: Whether :meth:`update` uses ``frame_accel`` (the tracker's feed-forward).
    takes_frame_accel = False

    def update(self, t: float, x: np.ndarray, ref: Reference,
               frame_accel: np.ndarray | None = None) -> np.ndarray:
        """Thrust commands (4,) [N] for state ``x`` at time ``t`` [s].

        ``frame_accel`` (ax, ay, alpha) [m/s^2, rad/s^2]: acceleration of the frame the
        state and reference are expressed in, in that frame (the closed loop's target
        frame); controllers with ``takes_frame_accel`` feed it forward, None is zero.
        """
        x = np.asarray(x, dtype=np.float64).reshape(6)
        x_ref, T_ref_now, u_ff = self._reference(t, x, ref, frame_accel)
        e = body_error(x, x_ref, self.use_ref_velocity)
        big = False
        if self.error_limit is not None:
            # nested saturation: a saturated linear feedback on a chain of more than two
            # integrators (here pose, velocity, lag, integral) is not globally stable;
            # bounding the pose error keeps the demand within the thrusters' reach, so
            # a far-away module approaches at bounded speed instead of winding up.
            lim_p, lim_psi = self.error_limit
            n_p = float(np.hypot(e[0], e[1]))
            if n_p > lim_p:
                e[0:2] *= lim_p / n_p
                big = True
            if abs(e[2]) > lim_psi:
                e[2] = np.sign(e[2]) * lim_psi
                big = True
        if self.pi12 is not None:
            # Algorithm 2, literally, in local coordinates centred on the current body
            # pose and heading: x_loc = (0, 0, 0, u, v, r, T_hat), y_m = set point seen
            # from the body; u = (pi22 + K1 pi12) y_m - K1 x_loc (- K2 z below).
            K1 = self.K[:, :6 + self.n_lag]
            ym = -e[0:3]
            x_loc = np.r_[np.zeros(3), e[3:6], self.P_range @ self.T_hat][:K1.shape[1]]
            u = u_ff + (self.pi22 + K1 @ self.pi12) @ ym - K1 @ x_loc
        else:
            u = u_ff - self.Kx @ e
            if self.n_lag:
                u = u - self.KT @ (self.P_range @ self.T_hat - T_ref_now)
        z_prev = self.z.copy()
        if self.integral:
            e_w = np.concatenate((x[0:2] - x_ref[0:2], [wrap_angle(x[2] - x_ref[2])]))
            if self.prev_e_int is not None and not big:   # trapezoid rule between samples
                self.z = self.z + 0.5 * self.period_s * (e_w + self.prev_e_int)
            self.prev_e_int = e_w
            R = rot2(x[2])
            zb = np.concatenate((R.T @ self.z[0:2], [self.z[2]]))
            u = u - self.Ki @ zb
        alloc = self.allocator.allocate(self.plant.B @ u)
        self.last_scale = alloc.scale
        if alloc.saturated:
            self.saturated_steps += 1
            if self.integral and self.cfg.antiwindup == "conditional":
                self.z = z_prev
        cmd, delivered = alloc.thrust, alloc.thrust
        if self.compensator is not None:
            cmd, delivered = self.compensator.update(t, alloc.thrust)
        self.T_hat = self.lag_a * self.T_hat + (1.0 - self.lag_a) * delivered
        return cmd


def make_controller(name: str, plant: Plant, period_s: float,
                    cfg: ControllerConfig | None = None,
                    actuators: ActuatorConfig | None = None) -> StateFeedbackController:
    """Build a controller by name: "dlqr", "sdr", "pinzsp", "tracker" or "mpc".

    * dlqr: ``dlqr(c2d(A, B, T), Q, R)`` (samples-only cost);
    * sdr: the paper's Algorithm 1 (exact continuous cost, lqrd);
    * pinzsp: Algorithm 2, SDR on the integral-augmented model plus NZSP;
    * tracker: tracker.py (PI-SDR gains, reference feed-forward, step shaping);
    * mpc: mpc.py (OSQP model-predictive control with 0 <= T_i <= Tmax).

    ``actuators`` (default: the shipped PWM model, ``ActuatorConfig()``) is the
    actuator the commands drive, used for PWM compensation (modulation.py).
    """
    actuators = actuators if actuators is not None else ActuatorConfig()
    cfg = cfg or ControllerConfig()
    if not period_s > 0:
        raise ValueError(f"controller period_s must be > 0, got {period_s}")
    tau = plant.params.actuator_tau_s if cfg.lag_in_design else None
    tau = tau if tau else None
    m = plant.B.shape[1]
    n_lag = m if tau else 0
    if name in ("dlqr", "sdr"):
        model = design_model(plant, tau, integral=False)
        Q, R = weights(plant, cfg, n_lag, False)
        if name == "dlqr":
            G, H = c2d(model.A, model.B, period_s)
            K, _ = dlqr(G, H, Q, R)
        else:
            K, _ = sdr(model.A, model.B, Q, R, period_s)
        return StateFeedbackController(name, plant, period_s, cfg, K, n_lag, False,
                                       gain_columns=model.state_names, actuators=actuators)
    if name == "pinzsp":
        model = design_model(plant, tau, integral=True)
        Q, R = weights(plant, cfg, n_lag, True)
        K, _ = sdr(model.A, model.B, Q, R, period_s)
        base = design_model(plant, tau, integral=False)
        G, H = c2d(base.A, base.B, period_s)
        nz = nzsp(G, H, base.C, base.D)
        return StateFeedbackController(name, plant, period_s, cfg, K, n_lag, True,
                                       pi12=nz.pi12, pi22=nz.pi22,
                                       gain_columns=model.state_names, actuators=actuators)
    if name == "tracker":
        from tpods_vision.control.tracker import make_tracker
        return make_tracker(plant, period_s, cfg, actuators)
    if name == "mpc":       # model-predictive control (mpc.py; MPCConfig defaults)
        from tpods_vision.control.mpc import make_mpc
        return make_mpc(plant, period_s, cfg, actuators)
    raise ValueError(f"unknown controller {name!r}; expected one of {list(CONTROLLER_NAMES)}")
