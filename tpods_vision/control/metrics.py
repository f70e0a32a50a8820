"""Closed-loop metrics: step response (rise, settling, overshoot), sine tracking, fuel.

Definitions (y the response on one axis, y0 its initial and yf its commanded final
value, step size S = yf - y0; responses are normalised ``(y - y0) / S``):

* rise time: first time the normalised response reaches 0.9 minus the first time
  it reaches 0.1 (10-90 %), linearly interpolated between samples;
* settling time: the last time the response is outside a band of +-2 % of S around
  yf (interpolated), i.e. it stays inside from then on; ``None`` if it never settles
  within the run;
* overshoot: ``max(0, max normalised response - 1) * 100`` [%];
* sine: over the last whole reference period, least squares fit of
  ``c + a sin(w t) + b cos(w t)`` to response and reference per axis; amplitude
  ratio ``|resp| / |ref|`` and phase lag ``arg(ref) - arg(resp)`` [deg] (positive =
  the response lags); RMS error: root mean square of the Euclidean position error
  ``|p - p_ref|`` over that period [m];
* fuel: total impulse ``int sum_i T_i dt`` [N s] and valve open time [s] (from the
  thruster bank).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StepMetrics:
    """Step-response figures [s, s, %]; ``None`` when not reached in the run."""

    rise_time_s: float | None
    settling_time_s: float | None
    overshoot_pct: float


@dataclass(frozen=True)
class SineMetrics:
    """Sine-tracking figures over the last reference period."""

    rms_error_m: float
    amplitude_ratio: tuple[float, ...]
    phase_lag_deg: tuple[float, ...]


def _crossing(t: np.ndarray, yn: np.ndarray, level: float) -> float | None:
    idx = np.nonzero(yn >= level)[0]
    if idx.size == 0:
        return None
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    y0, y1 = yn[i - 1], yn[i]
    return float(t[i - 1] + (level - y0) / (y1 - y0) * (t[i] - t[i - 1]))


def step_metrics(t: np.ndarray, y: np.ndarray, y_final: float, y0: float | None = None,
                 band: float = 0.02) -> StepMetrics:
    """Rise (10-90 %), settling (``band``) and overshoot of one step response.

    Parameters
    ----------
    t : (K,) times [s], starting at the step
    y : (K,) response
    y_final : commanded final value
    y0 : initial value (default ``y[0]``)
    """
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    y0 = float(y[0]) if y0 is None else float(y0)
    S = y_final - y0
    if S == 0:
        raise ValueError("step_metrics: zero step size")
    yn = (y - y0) / S
    t10, t90 = _crossing(t, yn, 0.1), _crossing(t, yn, 0.9)
    rise = None if t10 is None or t90 is None else t90 - t10
    out = np.abs(yn - 1.0) > band
    if not out.any():
        settle = float(t[0])
    else:
        i = int(np.nonzero(out)[0][-1])
        if i == len(t) - 1:
            settle = None
        else:
            # interpolate the exit from the band between samples i and i+1
            e0, e1 = abs(yn[i] - 1.0), abs(yn[i + 1] - 1.0)
            f = (e0 - band) / (e0 - e1) if e0 != e1 else 1.0
            settle = float(t[i] + f * (t[i + 1] - t[i]))
    overshoot = float(max(0.0, yn.max() - 1.0) * 100.0)
    return StepMetrics(rise, settle, overshoot)


def fit_sine(t: np.ndarray, y: np.ndarray, omega: float) -> tuple[float, float]:
    """Least-squares amplitude and phase [rad] of ``y ~ c + A sin(omega t + phi)``."""
    M = np.column_stack([np.ones_like(t), np.sin(omega * t), np.cos(omega * t)])
    c, a, b = np.linalg.lstsq(M, y, rcond=None)[0]
    return float(np.hypot(a, b)), float(np.arctan2(b, a))


def sine_metrics(t: np.ndarray, pos: np.ndarray, ref: np.ndarray, period_s: float,
                 axes: tuple[int, ...] = (0, 1)) -> SineMetrics:
    """Tracking figures over the last whole period of a run.

    Parameters
    ----------
    t : (K,) [s]; pos, ref : (K, >=2) states and reference states
    period_s : reference period [s]
    axes : state columns with a sinusoidal reference (default x, y)
    """
    t = np.asarray(t, dtype=np.float64)
    if t[-1] - t[0] < period_s:
        raise ValueError(f"sine_metrics: run of {t[-1] - t[0]:.3g} s is shorter than one "
                         f"period ({period_s} s)")
    m = t >= t[-1] - period_s
    e = pos[m][:, [0, 1]] - ref[m][:, [0, 1]]
    rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    w = 2.0 * np.pi / period_s
    ratios, lags = [], []
    for ax in axes:
        a_r, p_r = fit_sine(t[m], ref[m][:, ax], w)
        a_y, p_y = fit_sine(t[m], pos[m][:, ax], w)
        ratios.append(a_y / a_r if a_r > 0 else float("nan"))
        lag = (p_r - p_y + np.pi) % (2 * np.pi) - np.pi
        lags.append(float(np.degrees(lag)))
    return SineMetrics(rms, tuple(ratios), tuple(lags))
