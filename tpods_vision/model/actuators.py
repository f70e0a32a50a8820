"""Thruster actuators: saturation, PWM-driven solenoid valves, first-order thrust lag.

The physical chain simulated for each thruster (``mode="pwm"``, the default)::

    commanded thrust T_cmd [N]
      -> saturation 0 <= T <= Tmax            (cold-gas thrusters can only push)
      -> duty d = T / Tmax                    (optionally min-pulse clipped)
      -> PWM coil signal at pwm_hz            (on for d/f at the start of each period)
      -> valve opening x in [0, 1]            (open / close transients, ``valve_model``)
      -> thrust Tmax * x                      (constant supply pressure: thrust ~ opening)
      -> optional first-order lag tau         (``pwm_lag``; plenum / tubing fill)

``mode="lag"`` replaces the PWM and valve by the paper's design model: the
saturated command passes through a first-order lag of ``lag_tau_s`` (the paper's
0.1 s "first order lag dynamics ... for thrusters"). ``mode="ideal"`` applies the
saturation only.

Valve models (the FESTO VUVG-L10 data: 6 ms to open, 15 ms to close):

``"delay"`` (default)
    Switching delay with dwell: the valve opens once the coil has been energised
    continuously for ``valve_open_s`` and closes once it has been de-energised
    continuously for ``valve_close_s``. A pulse shorter than the opening time never
    opens the valve and a gap shorter than the closing time never closes it. This is
    the default because it is the only one of the three that reproduces the paper's
    modulation experiment: at 20 Hz the thrust "remains unchanged" near 0 % and 100 %
    duty because "the valve does not get sufficient time to open or close". With it
    a long pulse of width w gives an open time w - t_open + t_close.
``"ramp"``
    The opening moves linearly at 1/valve_open_s towards 1 while energised and at
    1/valve_close_s towards 0 while not (a spool moving at constant speed). The
    thrust-vs-duty curve is continuous and strictly increasing: no dead zones.
``"first-order"``
    x' = (c - x) / tau with c the coil state and tau = t_open / 3 (opening) or
    t_close / 3 (closing), so the 6 ms / 15 ms figures are 95 % settling times.

Timing conventions
------------------
* PWM (``pwm_sync="free"``, default): the PWM timer runs free on the grid
  t = k / pwm_hz from t = 0 and a new duty is double-buffered, i.e. it takes effect
  at the next period boundary at or after the command time (as the Teensy 4.1's
  FlexPWM reloads its compare registers). A controller that commands on the grid
  (e.g. at 10 Hz) sees no added latency; a faster controller's last command before
  a boundary wins. ``pwm_sync="restart"`` restarts the period at the command time
  and applies the duty at once (a software PWM reset by every command).
* :meth:`ThrusterBank.step` integrates the chain *exactly* (event by event: PWM
  edges, valve switching, ramp end points; closed-form segment integrals) and
  returns the **mean** thrust over the step, so that the impulse handed to a
  zero-order-hold dynamics step equals the true impulse whatever ``dt``. The lag,
  where used, is integrated exactly for piecewise-constant valve openings
  (``"delay"``); for ``"ramp"`` / ``"first-order"`` each event segment's mean
  opening drives the lag (error O(segment^2)).
* Failed thrusters (1-based numbers, as in the paper's T1..T4) produce no thrust
  and their valves stay closed.

All arrays broadcast over a leading batch shape: a bank of ``batch + (n,)``
thrusters simulates many modules (Monte Carlo runs) at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from tpods_vision.config import bounds, choices

_EPS_T = 1e-12  # time tolerance [s] for event coincidence
_MIN = np.minimum.reduce       # what ndarray.min() calls, without its Python wrapper
_ALL = np.logical_and.reduce   # ndarray.all(), likewise
_GRID_TOL = 1e-7  # a command this close after a PWM boundary [s] joins that period


@dataclass(frozen=True)
class ActuatorConfig:
    """Thruster actuator model (``[actuators]`` of a module config).

    Attributes
    ----------
    mode : {"pwm", "lag", "ideal"}
        ``"pwm"``: PWM-driven solenoid valves (default, the testbed); ``"lag"``:
        saturation and first-order lag (the paper's controller-design model);
        ``"ideal"``: saturation only.
    pwm_hz : float
        PWM frequency f [Hz] (the paper uses 10 Hz for closed loop).
    pwm_sync : {"free", "restart"}
        Free-running PWM with duty applied at the next period boundary, or a period
        restarted at each command.
    valve_model : {"delay", "ramp", "first-order"}
        Valve transient model; ``"delay"`` is the default (see the module docstring).
    valve_open_s, valve_close_s : float
        Valve opening / closing times [s] (FESTO VUVG-L10: 6 ms, 15 ms).
    lag_tau_s : float
        First-order thrust lag time constant [s]; used by ``mode="lag"`` and, when
        ``pwm_lag`` is true, after the valve in ``mode="pwm"``. 0 disables it.
    pwm_lag : bool
        Apply the lag after the valve in ``mode="pwm"``. Default false: the valve
        model already carries the transients; the paper's 0.1 s lag is its
        linear design model's stand-in for the whole PWM chain.
    min_pulse_s : float or None
        If set, a PWM on-time shorter than this is dropped (duty 0) and an off-time
        shorter than this is filled (duty 1), as firmware does to avoid pulses the
        valve cannot follow.
    """

    mode: str = field(default="pwm", metadata=choices("pwm", "lag", "ideal"))
    # 0.1 Hz .. 1 kHz (assumption: beyond the valves' 6 + 15 ms a faster PWM
    # cannot open them; a period over 10 s is no modulation of a 0.1 s controller)
    pwm_hz: float = field(default=10.0, metadata=bounds(0.1, 1000.0))
    pwm_sync: str = field(default="free", metadata=choices("free", "restart"))
    valve_model: str = field(default="delay", metadata=choices("delay", "ramp", "first-order"))
    valve_open_s: float = field(default=0.006, metadata=bounds(0.0, 1.0))
    valve_close_s: float = field(default=0.015, metadata=bounds(0.0, 1.0))
    lag_tau_s: float = field(default=0.1, metadata=bounds(0.0, 10.0))
    pwm_lag: bool = False
    min_pulse_s: float | None = field(default=None, metadata=bounds(0.0, 1.0))

    def __post_init__(self) -> None:
        if self.mode not in ("pwm", "lag", "ideal"):
            raise ValueError(f"mode must be 'pwm', 'lag' or 'ideal', got {self.mode!r}")
        if self.pwm_sync not in ("free", "restart"):
            raise ValueError(f"pwm_sync must be 'free' or 'restart', got {self.pwm_sync!r}")
        if self.valve_model not in ("delay", "ramp", "first-order"):
            raise ValueError("valve_model must be 'delay', 'ramp' or 'first-order', got "
                             f"{self.valve_model!r}")
        for name in ("pwm_hz",):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a positive number, got {getattr(self, name)}")
        for name in ("valve_open_s", "valve_close_s", "lag_tau_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        if self.min_pulse_s is not None and not (self.min_pulse_s >= 0):
            raise ValueError(f"min_pulse_s must be >= 0 or unset, got {self.min_pulse_s}")

    @property
    def period_s(self) -> float:
        """PWM period 1 / pwm_hz [s]."""
        return 1.0 / self.pwm_hz

    @property
    def uses_lag(self) -> bool:
        """Whether a first-order lag acts on the thrust in this mode."""
        return self.lag_tau_s > 0 and (self.mode == "lag" or (self.mode == "pwm"
                                                               and self.pwm_lag))


def saturate(thrust: np.ndarray, thrust_max: float) -> np.ndarray:
    """Unidirectional saturation: clip thrusts [N] to 0 <= T <= thrust_max.

    Raises
    ------
    ValueError
        If any thrust is not finite (NaN or inf commands are a controller bug).
    """
    t = np.asarray(thrust, dtype=np.float64)
    if not np.all(np.isfinite(t)):
        raise ValueError("thrust command contains NaN or inf")
    return np.clip(t, 0.0, float(thrust_max))


def duty_from_thrust(thrust: np.ndarray, thrust_max: float, config: ActuatorConfig) -> np.ndarray:
    """PWM duty d = sat(T) / Tmax in [0, 1], with the optional minimum-pulse rule."""
    d = saturate(thrust, thrust_max) / float(thrust_max)
    p = config.period_s
    tiny = _EPS_T / p
    d = np.where(d < tiny, 0.0, np.where(d > 1.0 - tiny, 1.0, d))
    if config.min_pulse_s:
        m = config.min_pulse_s / p
        d = np.where(d < m, 0.0, np.where(d > 1.0 - m, 1.0, d))
    return d


def _lag_segment(y0: np.ndarray, u: np.ndarray, h: np.ndarray, tau: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Exact first-order lag y' = (u - y)/tau over length h with constant u.

    Returns (y(h), integral_0^h y dt):
    y(h) = u + (y0 - u) e^{-h/tau},  integral = u h + (y0 - u) tau (1 - e^{-h/tau}).
    """
    if tau <= 0:
        return u.copy(), u * h
    e = np.exp(-h / tau)
    return u + (y0 - u) * e, u * h + (y0 - u) * tau * (1.0 - e)


class ThrusterBank:
    """A set of thrusters (shape ``batch + (n,)``) simulated exactly between events.

    Parameters
    ----------
    config : ActuatorConfig
        Actuator model.
    n : int
        Thrusters per module.
    thrust_max : float
        Per-thruster limit Tmax [N].
    failed : tuple of int
        1-based numbers of failed thrusters (zero thrust, valve closed).
    batch : tuple of int
        Leading batch shape (e.g. ``(N,)`` for N modules); default a single module.
    t0 : float
        Initial time [s] (PWM grid origin for ``pwm_sync="free"`` is t = 0).

    Notes
    -----
    Call :meth:`command` to latch a thrust command, then :meth:`step` to advance.
    :meth:`step` returns the mean thrust over the step [N]; cumulative impulse
    [N s] and equivalent fully-open valve time [s] (integral of the opening,
    proportional to air used) are kept per thruster.
    """

    #: the event-free step without NumPy's per-call wrappers and, with no thruster
    #: failed, without the failure masks (the same bits, tests/test_actuators.py);
    #: False: the former code path
    lean_step: ClassVar[bool] = True

    def __init__(self, config: ActuatorConfig, n: int, thrust_max: float,
                 failed: Sequence[int] = (), batch: tuple[int, ...] = (), t0: float = 0.0):
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        if not (thrust_max > 0 and np.isfinite(thrust_max)):
            raise ValueError(f"thrust_max must be a positive number [N], got {thrust_max}")
        bad = [f for f in failed if not (1 <= int(f) <= n)]
        if bad:
            raise ValueError(f"failed thruster numbers must be in 1..{n}, got {bad}")
        self.config = config
        self.n = int(n)
        self.thrust_max = float(thrust_max)
        self.failed = tuple(sorted(int(f) for f in failed))
        shape = tuple(batch) + (self.n,)
        self.shape = shape
        self._alive = np.ones(shape, dtype=bool)
        for f in self.failed:
            self._alive[..., f - 1] = False
        self.t = float(t0)
        # command state
        self._cmd = np.zeros(shape)            # active saturated command [N] (lag/ideal)
        self._duty = np.zeros(shape)           # active duty (pwm)
        self._pend = np.zeros(shape)           # pending duty / command
        self._pend_mask = np.zeros(shape, dtype=bool)
        self._pend_t = np.inf                  # latch time [s]
        # PWM state (pwm mode)
        p = config.period_s
        self._grid0 = 0.0
        # index k of the current period; the next boundary is the first grid point >= t0
        k_next = np.ceil((self.t - self._grid0) / p - 1e-9)
        self._k = np.full(shape, k_next - 1.0)
        self._next_bd = np.full(shape, self._grid0 + k_next * p)
        self._next_off = np.full(shape, np.inf)
        self._coil = np.zeros(shape, dtype=bool)
        # valve / thrust state
        self._x = np.zeros(shape)              # valve opening in [0, 1]
        self._next_valve = np.full(shape, np.inf)
        self._y = np.zeros(shape)              # lagged thrust fraction (if lag used)
        self._impulse = np.zeros(shape)
        self._open_s = np.zeros(shape)

    # ------------------------------------------------------------------ properties
    @property
    def valve_open(self) -> np.ndarray:
        """Valve state (bool, ``shape``): opening >= 0.5 (exactly open for "delay")."""
        if self.config.mode != "pwm":
            return self.thrust > 0
        return self._x >= 0.5

    @property
    def opening(self) -> np.ndarray:
        """Valve opening fraction in [0, 1] (``shape``)."""
        return self._x.copy()

    @property
    def thrust(self) -> np.ndarray:
        """Instantaneous thrust [N] at the current time (``shape``)."""
        mode = self.config.mode
        if mode == "ideal":
            f = self._cmd
        elif self.config.uses_lag:
            f = self._y * self.thrust_max
        else:
            f = self._x * self.thrust_max
        return np.where(self._alive, f, 0.0)

    @property
    def impulse_Ns(self) -> np.ndarray:
        """Cumulative impulse per thruster [N s] since construction."""
        return self._impulse.copy()

    @property
    def valve_open_s(self) -> np.ndarray:
        """Cumulative equivalent fully-open valve time [s] (integral of the opening)."""
        return self._open_s.copy()

    @property
    def duty(self) -> np.ndarray:
        """Active PWM duty in [0, 1] (``shape``)."""
        return self._duty.copy()

    def fail(self, numbers: Sequence[int]) -> None:
        """Fail thrusters (1-based numbers) from now on, in every batch row: no thrust
        and the valve closed at once (a thruster lost mid-run; already failed ones stay)."""
        bad = [f for f in numbers if not (1 <= int(f) <= self.n)]
        if bad:
            raise ValueError(f"failed thruster numbers must be in 1..{self.n}, got {bad}")
        self.failed = tuple(sorted(set(self.failed) | {int(f) for f in numbers}))
        for f in self.failed:
            self._alive[..., f - 1] = False
        self._x = np.where(self._alive, self._x, 0.0)
        self._y = np.where(self._alive, self._y, 0.0)

    # -------------------------------------------------------------------- command
    def command(self, thrust_cmd: np.ndarray, t: float | None = None) -> None:
        """Latch a thrust command [N] (``shape``, broadcast) issued at time ``t`` [s].

        The command is saturated to 0..Tmax. In ``"pwm"`` mode with ``"free"`` sync the
        duty takes effect at the first PWM boundary >= t; otherwise at t. ``t``
        defaults to the bank's current time and may not lie in its past.
        """
        t = self.t if t is None else float(t)
        if t < self.t - 1e-9:
            raise ValueError(f"command time {t} s is before the bank time {self.t} s")
        cmd = np.broadcast_to(saturate(thrust_cmd, self.thrust_max), self.shape)
        cmd = np.where(self._alive, cmd, 0.0)
        cfg = self.config
        if cfg.mode == "pwm":
            val = duty_from_thrust(cmd, self.thrust_max, cfg)
            p = cfg.period_s
            if cfg.pwm_sync == "free":
                t_l = self._grid0 + np.ceil((t - self._grid0 - _GRID_TOL) / p) * p
            else:
                t_l = t
        else:
            val = cmd
            t_l = t
        self._pend = np.array(val, dtype=np.float64)
        self._pend_mask = np.ones(self.shape, dtype=bool)
        self._pend_t = max(t_l, self.t)
        if self._pend_t <= self.t + _EPS_T:
            self._apply_latch(np.ones(self.shape, dtype=bool), self.t)

    def _apply_latch(self, m: np.ndarray, tnow: float) -> None:
        cfg = self.config
        if cfg.mode == "pwm":
            self._duty = np.where(m, self._pend, self._duty)
            if cfg.pwm_sync == "restart":
                self._grid0 = tnow
                self._k = np.where(m, -1.0, self._k)
                self._next_bd = np.where(m, tnow, self._next_bd)
            else:
                # a command at (or, through accumulated round-off in the caller's clock,
                # just after) a boundary already processed joins that period: redo the
                # boundary with the new duty (the < _GRID_TOL of old duty is negligible)
                p = cfg.period_s
                last = self._next_bd - p
                redo = m & (last <= tnow + _EPS_T) & (tnow - last < _GRID_TOL)
                if redo.any():
                    d = self._duty
                    new_coil = np.where(redo, d > 0.0, self._coil)
                    off = np.where((d > 0.0) & (d < 1.0), last + d * p, np.inf)
                    self._next_off = np.where(redo, off, self._next_off)
                    changed = new_coil != self._coil
                    self._coil = new_coil
                    self._valve_event_after_coil_change(changed, np.full(self.shape, tnow))
        else:
            self._cmd = np.where(m, self._pend, self._cmd)
        self._pend_mask = self._pend_mask & ~m
        if not self._pend_mask.any():
            self._pend_t = np.inf

    # ------------------------------------------------------------------ stepping
    def _valve_event_after_coil_change(self, changed: np.ndarray, tnow: np.ndarray) -> None:
        cfg = self.config
        coil, x = self._coil, self._x
        if cfg.valve_model == "delay":
            nv = np.where(coil & (x < 0.5), tnow + cfg.valve_open_s,
                          np.where(~coil & (x >= 0.5), tnow + cfg.valve_close_s, np.inf))
        elif cfg.valve_model == "ramp":
            nv = np.where(coil & (x < 1.0), tnow + (1.0 - x) * cfg.valve_open_s,
                          np.where(~coil & (x > 0.0), tnow + x * cfg.valve_close_s, np.inf))
        else:
            nv = np.full(self.shape, np.inf)
        self._next_valve = np.where(changed, nv, self._next_valve)

    def _segment(self, h: np.ndarray) -> np.ndarray:
        """Advance the valve over a segment of length h with constant coil; return
        the integral of the opening over the segment."""
        cfg = self.config
        x0, coil = self._x, self._coil
        if cfg.valve_model == "delay":
            return x0 * h
        if cfg.valve_model == "ramp":
            t_o, t_c = cfg.valve_open_s, cfg.valve_close_s
            rate = np.where(coil, 1.0 / max(t_o, 1e-300), -1.0 / max(t_c, 1e-300))
            dx = np.where(h > 0, rate * h, 0.0)
            x1 = np.clip(x0 + dx, 0.0, 1.0)
            self._x = x1
            return 0.5 * (x0 + x1) * h
        tau = np.where(coil, cfg.valve_open_s, cfg.valve_close_s) / 3.0
        c = coil.astype(np.float64)
        safe = np.where(tau > 0, tau, 1.0)
        e = np.where(tau > 0, np.exp(-h / safe), 0.0)
        self._x = c + (x0 - c) * e
        return c * h + (x0 - c) * np.where(tau > 0, safe * (1.0 - e), 0.0)

    def step(self, dt: float) -> np.ndarray:
        """Advance by ``dt`` [s]; return the mean thrust [N] over the step (``shape``).

        The mean is exact (impulse / dt) for every valve model without lag, and for
        the ``"delay"`` valve and ``"lag"`` mode with lag.
        """
        if not (dt > 0 and np.isfinite(dt)):
            raise ValueError(f"dt must be a positive number [s], got {dt}")
        cfg = self.config
        t_end = self.t + dt
        tau = cfg.lag_tau_s if cfg.uses_lag else 0.0
        if cfg.mode != "pwm":
            return self._step_continuous(dt, t_end, tau)
        if self.lean_step:
            lim = t_end - _EPS_T
            if tau <= 0 and self._pend_t >= lim and min(
                    _MIN(self._next_bd, axis=None), _MIN(self._next_off, axis=None),
                    _MIN(self._next_valve, axis=None)) >= lim:
                # the fast path below, without NumPy's per-call wrappers: the same
                # reductions and products (the same bits)
                if cfg.valve_model == "delay":
                    x_int = self._x * dt
                else:
                    x_int = self._segment(np.full(self.shape, dt))
                return self._finish(x_int, x_int, t_end, dt)
        elif tau <= 0 and self._pend_t >= t_end - _EPS_T and min(
                self._next_bd.min(), self._next_off.min(),
                self._next_valve.min()) >= t_end - _EPS_T:
            # fast path: no event inside the step, one closed-form segment
            x_int = self._segment(np.full(self.shape, dt))
            return self._finish(x_int, x_int, t_end, dt)
        tc = np.full(self.shape, self.t)
        x_int = np.zeros(self.shape)       # integral of the opening
        f_int = np.zeros(self.shape)       # integral of the thrust fraction
        p = cfg.period_s
        for _ in range(100000):
            t_l = np.where(self._pend_mask, self._pend_t, np.inf)
            te = np.minimum.reduce([t_l, self._next_bd, self._next_off, self._next_valve,
                                    np.full(self.shape, t_end)])
            te = np.maximum(te, tc)
            h = te - tc
            xi = self._segment(h)
            x_int += xi
            if tau > 0:
                self._y, yi = _lag_segment(self._y, np.where(h > 0, xi / np.where(h > 0, h, 1.0),
                                                             self._x), h, tau)
                f_int += yi
            tc = te
            live = tc < t_end - _EPS_T
            if not live.any():
                break
            # events happening at time tc (in order: latch, boundary, off-edge, valve)
            ev_l = live & self._pend_mask & (t_l <= tc + _EPS_T)
            if ev_l.any():
                self._apply_latch(ev_l, float(tc[ev_l].min()))
            ev_b = live & (self._next_bd <= tc + _EPS_T)
            if ev_b.any():
                d = self._duty
                new_coil = np.where(ev_b, d > 0.0, self._coil)
                self._k = np.where(ev_b, self._k + 1.0, self._k)
                off = np.where((d > 0.0) & (d < 1.0), tc + d * p, np.inf)
                self._next_off = np.where(ev_b, off, self._next_off)
                self._next_bd = np.where(ev_b, self._grid0 + (self._k + 1.0) * p, self._next_bd)
                changed = new_coil != self._coil
                self._coil = new_coil
                self._valve_event_after_coil_change(changed, tc)
            ev_o = live & (self._next_off <= tc + _EPS_T)
            if ev_o.any():
                changed = ev_o & self._coil
                self._coil = np.where(ev_o, False, self._coil)
                self._next_off = np.where(ev_o, np.inf, self._next_off)
                self._valve_event_after_coil_change(changed, tc)
            ev_v = live & (self._next_valve <= tc + _EPS_T)
            if ev_v.any():
                # "delay": the valve switches; "ramp": the spool reached its end stop
                self._x = np.where(ev_v, np.where(self._coil, 1.0, 0.0), self._x)
                self._next_valve = np.where(ev_v, np.inf, self._next_valve)
        else:  # pragma: no cover - guard against an event storm
            raise RuntimeError("ThrusterBank.step: too many events in one step")
        if tau <= 0:
            f_int = x_int
        return self._finish(x_int, f_int, t_end, dt)

    def _finish(self, x_int: np.ndarray, f_int: np.ndarray, t_end: float, dt: float
                ) -> np.ndarray:
        """Accumulate a step's opening and thrust integrals; return the mean thrust."""
        if self.lean_step and _ALL(self._alive, axis=None):
            # nothing failed: the masks below select everything (the same values)
            impulse = f_int * self.thrust_max
            self._impulse += impulse
            self._open_s += x_int
            self.t = t_end
            return impulse / dt
        self._x = np.where(self._alive, self._x, 0.0)
        impulse = np.where(self._alive, f_int * self.thrust_max, 0.0)
        self._impulse += impulse
        self._open_s += np.where(self._alive, x_int, 0.0)
        self.t = t_end
        return impulse / dt

    def _step_continuous(self, dt: float, t_end: float, tau: float) -> np.ndarray:
        """``"lag"`` / ``"ideal"`` modes: piecewise-constant command, exact lag."""
        f_int = np.zeros(self.shape)
        t = self.t
        while True:
            t_next = min(self._pend_t, t_end) if self._pend_mask.any() else t_end
            h = np.full(self.shape, t_next - t)
            u = self._cmd / self.thrust_max
            if self.config.mode == "ideal":
                f_int += u * h
            else:
                self._y, yi = _lag_segment(self._y, u, h, tau)
                f_int += yi
            t = t_next
            if t >= t_end - _EPS_T:
                break
            self._apply_latch(self._pend_mask.copy(), t)
        impulse = np.where(self._alive, f_int * self.thrust_max, 0.0)
        self._impulse += impulse
        self._open_s += np.where(self._alive, f_int, 0.0)
        self.t = t_end
        return impulse / dt


def thrust_vs_duty(freq_hz: float, duties: Sequence[float] | np.ndarray,
                   config: ActuatorConfig | None = None, settle_periods: int = 3,
                   measure_periods: int = 5) -> np.ndarray:
    """Mean thrust fraction (mean thrust / Tmax) of a PWM-driven valve vs duty.

    The paper's modulation experiment ("Thrust Modulation"): a valve driven at
    ``freq_hz`` with each duty held; the mean thrust (a scale reading) over whole
    periods after ``settle_periods`` is divided by Tmax. Simulated with one
    :class:`ThrusterBank` whose thrusters each hold one duty, using ``config``'s
    valve model (``mode`` forced to "pwm", ``pwm_hz`` to ``freq_hz``).

    Parameters
    ----------
    freq_hz : float
        PWM frequency [Hz].
    duties : array_like
        Duty cycles in [0, 1].
    config : ActuatorConfig, optional
        Valve model and times (default: :class:`ActuatorConfig` defaults).

    Returns
    -------
    numpy.ndarray
        Thrust fraction in [0, 1], same length as ``duties``.
    """
    from dataclasses import replace

    d = np.asarray(duties, dtype=np.float64).ravel()
    if d.size == 0 or np.any(~np.isfinite(d)) or np.any(d < 0) or np.any(d > 1):
        raise ValueError("duties must be a non-empty array of values in [0, 1]")
    cfg = replace(config or ActuatorConfig(), mode="pwm", pwm_hz=float(freq_hz),
                  pwm_sync="free")
    bank = ThrusterBank(cfg, d.size, 1.0)
    bank.command(d, 0.0)
    p = cfg.period_s
    sub = 8  # steps per period (the integration is exact; this only sets the loop size)
    for _ in range(settle_periods * sub):
        bank.step(p / sub)
    i0 = bank.impulse_Ns
    for _ in range(measure_periods * sub):
        bank.step(p / sub)
    return (bank.impulse_Ns - i0) / (measure_periods * p)
