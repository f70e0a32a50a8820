"""The GY-80 gyro in the closed loop (``tpods run`` machinery), through its stage hooks.

Nothing in :mod:`tpods_vision.closedloop` changes: :class:`GyroFeed` is an ``advance``
hook (after the rigid bodies moved to t + dt it samples the chaser's calibrated
L3G4200D z rate at the gyro's output rate and hands it to the chaser's EKF with
``update_gyro``), :class:`CameraDropout` a ``sense`` hook (it withholds every pose
measurement captured inside a window: the target is out of every camera's view; the
cameras are not re-rendered for it, the measurements are dropped). The EKF must have
its gyro-bias state (``[estimator] gyro_enabled = true``) and a loss timeout longer than
the dropout (:func:`imu_scenario` sets both).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from tpods_vision.imu.config import ImuConfig
from tpods_vision.imu.experiments import run_calibration
from tpods_vision.imu.sensors import BodyMotion, Gy80
from tpods_vision.model.dynamics import wrap_angle


class GyroFeed:
    """``advance`` hook: the chaser's gyro samples into its EKF.

    The board is calibrated at rest before the run; the run starts on the board's clock
    at the end of the calibration (the temperature keeps rising).
    """

    def __init__(self, cfg: ImuConfig, seed: int):
        self.gy = Gy80(cfg, np.random.default_rng(seed))
        cr = run_calibration(self.gy)
        self.cal, self.t0 = cr.calibration, cr.t_end
        self.period = 1.0 / cfg.gyro.odr_hz
        self.next_t = 0.0
        self.samples = 0
        self.accepted = 0

    def __call__(self, ls) -> None:
        t = ls.t + ls.schedule.dt
        if t + 1e-12 < self.next_t:
            return
        self.next_t += self.period
        ekf = ls.parts.ekf
        if ekf is None:
            return
        s = ls.states[ls.chaser]
        mo = BodyMotion(np.array([t + self.t0]), np.array([s[2]]), np.array([s[5]]),
                        np.zeros(1), np.zeros((1, 2)))
        rate = float(self.cal.gyro(self.gy.read("gyro", mo).value)[0, 2])
        self.samples += 1
        # (pipelined: after the measurements the sequential loop delivers before it)
        ls.use_filter(lambda: self._update(ekf, t, rate))

    def _update(self, ekf, t: float, rate: float) -> None:
        if ekf.initialised:
            res = ekf.update_gyro(t, rate)
            self.accepted += bool(res.accepted)


@dataclass
class CameraDropout:
    """``sense`` hook: drop the measurements captured in [start_s, start_s + duration_s)."""

    start_s: float
    duration_s: float
    dropped: int = 0

    def __call__(self, ls, meas) -> None:
        if not meas or not self.start_s <= ls.t < self.start_s + self.duration_s:
            return
        ids = {id(m) for m in meas}
        before = len(ls.pending)
        ls.pending = [(k, m) for (k, m) in ls.pending if id(m) not in ids]
        self.dropped += before - len(ls.pending)


#: angular-acceleration noise [rad^2/s^3] of a profile's gyro run (profile_gyro)
GYRO_Q_OBSERVER_ALPHA = 1e-2


def gyro_estimator_keys(cfg: ImuConfig, duration_s: float) -> dict:
    """``[estimator]`` keys of a filter fed by the GY-80 gyro: the gyro-bias state on,
    the rate noise (white noise over the output bandwidth ODR / 2 plus the LSB's
    1/sqrt(12)) and the bias prior (the calibration's residual over ``still_s`` and the
    zero-rate temperature drift until the end of a ``duration_s`` run), as
    :mod:`tpods_vision.imu.fusion`."""
    dps = np.pi / 180.0
    sig = cfg.gyro.noise_density_dps * dps * np.sqrt(cfg.gyro.odr_hz / 2.0)
    lsb = cfg.gyro.sensitivity_mdps * 1e-3 * dps
    n = cfg.calibration.still_s * cfg.gyro.odr_hz
    drift = cfg.gyro.zero_rate_tempco_dps_per_c * dps * abs(
        cfg.temperature.rate_c_per_min) / 60.0 * (100.0 + duration_s)
    return {"gyro_enabled": True,
            "gyro_noise_std_radps": float(np.hypot(sig, lsb / np.sqrt(12.0))),
            "gyro_bias_std_radps": float(np.hypot(sig / np.sqrt(n), drift))}


def imu_scenario(sc, gyro: bool, cfg: ImuConfig, dropout_s: float = 10.0):
    """``sc`` with the estimator's gyro state on (noise and bias prior from the GY-80
    model, as :mod:`tpods_vision.imu.fusion`) and a loss timeout beyond the dropout."""
    est = dict(sc.estimator)
    est["loss_timeout_s"] = dropout_s + 2.0
    if gyro:
        est.update(gyro_estimator_keys(cfg, sc.duration_s))
    return dataclasses.replace(sc, estimator=est)


def profile_gyro(sc, hooks):
    """The sensing profile's gyro (``[sensing.imu] gyro``) for a closed-loop scenario:
    ``(sc, hooks)`` with the estimator's gyro keys (the scenario's own ``[estimator]``
    keys win) and a :class:`GyroFeed` (seed ``sc.seed + 1000``) appended to the advance
    hooks, for vision runs of a profile that asks for it; ``(sc, hooks)`` unchanged
    otherwise, or when the hooks already feed a gyro (``bench/sensing_mc.py --gyro``,
    :func:`run_loop_dropout`)."""
    from tpods_vision.closedloop.state import Hooks
    from tpods_vision.imu.config import load_imu_config
    from tpods_vision.vision.sensing.profile import load_profile

    if sc.sensing.mode != "vision" or not load_profile(sc.sensing.profile).imu.gyro:
        return sc, hooks
    if hooks is not None and any(isinstance(h, GyroFeed) for h in hooks.advance):
        return sc, hooks
    cfg = load_imu_config()
    est = {**gyro_estimator_keys(cfg, sc.duration_s), **sc.estimator}
    # The chaser's angular-acceleration noise: the scenarios' 1e-4 rad^2/s^3 was tuned on
    # motion-capture runs, where r_o is not measured. With the gyro measuring it, the
    # torque model's start-up transients (the first yaw manoeuvre) are seen: at 1e-4 the
    # filter kept its model against the gyro and diverged (every pose gated for ~1 s,
    # 3 of 4 static seeds on the ideal profile with the fit covariance); at 1e-2 it
    # follows the gyro (seeds 11-14: none gated; helper F's report).
    est["q_observer_alpha"] = max(float(est.get("q_observer_alpha", 0.0)),
                                  GYRO_Q_OBSERVER_ALPHA)
    hooks = hooks if hooks is not None else Hooks()
    hooks = dataclasses.replace(hooks, advance=[*hooks.advance, GyroFeed(cfg, sc.seed + 1000)])
    return dataclasses.replace(sc, estimator=est), hooks


@dataclass(frozen=True)
class LoopDropoutResult:
    """Relative yaw error at the end of the dropout, and NEES, of one closed-loop run."""

    gyro: bool
    yaw_err_end_deg: float
    nees_mean: float
    gyro_samples: int
    gyro_accepted: int
    dropped: int
    summary: dict

    def row(self) -> dict:
        """JSON-ready figures."""
        return {"gyro": self.gyro, "yaw_err_end_deg": self.yaw_err_end_deg,
                "nees_mean": self.nees_mean, "gyro_samples": self.gyro_samples,
                "gyro_accepted": self.gyro_accepted, "dropped_measurements": self.dropped}


def run_loop_dropout(sc, cfg: ImuConfig, gyro: bool, start_s: float,
                     dropout_s: float = 10.0) -> LoopDropoutResult:
    """One closed-loop run of scenario ``sc`` with the dropout (and the gyro)."""
    from tpods_vision.closedloop.assemble import build_runner
    from tpods_vision.closedloop.state import Hooks
    from tpods_vision.evaluation.metrics import nees_values

    sc2 = imu_scenario(sc, gyro, cfg, dropout_s)
    drop = CameraDropout(start_s, dropout_s)
    feed = GyroFeed(cfg, sc.seed + 1000) if gyro else None
    hooks = Hooks(sense=[drop], advance=[feed] if feed else [])
    out = build_runner(sc2, progress=False, hooks=hooks).run()
    rows = out.log.rows
    t = np.array([r.t for r in rows])
    k = int(np.searchsorted(t, start_s + dropout_s - 1e-9))
    k = min(k, len(rows) - 1)
    e = rows[k].z_est[2] - rows[k].z_true[2]
    errs, covs = [], []
    for r in rows:
        if np.all(np.isfinite(r.z_est[:3])):
            d = r.z_est[:3] - r.z_true[:3]
            d[2] = wrap_angle(d[2])
            errs.append(d)
            covs.append(r.P[:3, :3])
    nees = float(np.mean(nees_values(np.array(errs), np.array(covs)))) if errs else np.nan
    return LoopDropoutResult(gyro, float(np.degrees(abs(wrap_angle(e)))), nees,
                             feed.samples if feed else 0, feed.accepted if feed else 0,
                             drop.dropped, out.summary)
