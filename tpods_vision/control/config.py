"""Controller configuration (the ``[controller]`` table of configs/module.toml).

Bryson's rule weights each state by ``1 / x_max^2`` and each thrust command by
``1 / u_max^2``. The maxima below were chosen (by the closed-loop step simulations
in tests/test_control_sim.py, with the PWM actuator, lag and saturation) so that the
SDR design meets the paper's Table 3 with margin while commanding at most about
half of one thruster's 25 mN on a 0.1 m / 30 deg step:

* position 3 cm, heading 5 deg: the errors tolerated before "full" effort;
* speeds 1.5 cm/s and 6 deg/s: damping (the 0.1 m step peaks near 3 cm/s);
* thrust command 0.5 Tmax (12.5 mN), leaving head-room for the null-space shift
  that keeps every thrust non-negative (allocation.py);
* integral states (PI-NZSP-SDR, tracker): 0.5 m s and 60 deg s. Smaller values
  (stronger integral action, e.g. 0.03 m s) stiffen the whole PI-SDR gain and give
  about 20 % overshoot on the raw steps and a diverging saturated oscillation on the
  sine; larger ones leave the PWM dead-zone error for tens of seconds. No value
  found makes PI-NZSP-SDR meet the overshoot bounds of Table 3 on raw steps (see
  the report); the tracker, which shapes steps, is insensitive to this choice.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from tpods_vision.config import bounds, choices

_POS = bounds(0.0, None, lo_open=True)


@dataclass(frozen=True)
class ControllerConfig:
    """Weights and options of every controller (SI units except where the key says deg).

    Attributes
    ----------
    x_max_m, y_max_m, psi_max_deg : float
        Bryson maxima of the pose errors [m, m, deg].
    u_max_mps, v_max_mps, r_max_degps : float
        Bryson maxima of the body velocities [m/s, m/s, deg/s].
    thrust_max_frac : float
        Bryson maximum of each thrust command as a fraction of Tmax.
    int_xy_max_ms, int_psi_max_degs : float
        Bryson maxima of the integral states [m s, deg s].
    lag_in_design : bool
        Include the first-order thrust lag (plant ``actuator_tau_s``) as states of the
        design model (the paper does); the controller then predicts the actual thrust
        from its own commands.
    antiwindup : str
        "conditional": integrators hold while the allocation has to scale the demand
        down (saturation); "none": always integrate.
    tracker_accel_frac : float
        Tracker step shaping: fraction of the smallest available acceleration
        (per axis, any heading) that a shaped step may use.
    tracker_lead : bool
        Tracker: advance the feed-forward by tau + period/2 (lag and ZOH delay).
    tracker_integral : bool
        Tracker: use the PI (integral-augmented) gains.
    tracker_error_limit_m, tracker_error_limit_deg : float
        Tracker: bound on the pose error fed back [m, deg] (nested saturation; the
        integrators hold beyond it). 0 m disables the bound.
    pwm_compensation : bool
        Pass commands through the inverse PWM/valve curve with sigma-delta minimum
        pulses (modulation.py) when the actuators are PWM-driven valves.
    """

    x_max_m: float = field(default=0.03, metadata=_POS)
    y_max_m: float = field(default=0.03, metadata=_POS)
    psi_max_deg: float = field(default=5.0, metadata=_POS)
    u_max_mps: float = field(default=0.015, metadata=_POS)
    v_max_mps: float = field(default=0.015, metadata=_POS)
    r_max_degps: float = field(default=6.0, metadata=_POS)
    thrust_max_frac: float = field(default=0.5, metadata=bounds(0.0, 10.0, lo_open=True))
    int_xy_max_ms: float = field(default=0.5, metadata=_POS)
    int_psi_max_degs: float = field(default=60.0, metadata=_POS)
    lag_in_design: bool = True
    antiwindup: str = field(default="conditional", metadata=choices("conditional", "none"))
    tracker_accel_frac: float = field(default=0.5, metadata=bounds(0.0, 1.0, lo_open=True))
    tracker_lead: bool = True
    tracker_integral: bool = True
    pwm_compensation: bool = True
    tracker_error_limit_m: float = field(default=0.02, metadata=bounds(0.0, None))
    tracker_error_limit_deg: float = field(default=10.0, metadata=bounds(0.0, None, lo_open=True))
