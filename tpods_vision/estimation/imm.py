"""Interacting multiple model (IMM) of the relative EKF: a quiet and a manoeuvring target.

Two :class:`~tpods_vision.estimation.filter.RelativeEKF` in the Singer state layout
(:mod:`tpods_vision.estimation.ekf`, target acceleration a in O last):

* mode 0, quiet: a target that only feels the table's disturbance (the white residual
  acceleration ``singer_q_residual``, not the cv model's ``q_target_accel``), the
  acceleration state a first-order Gauss-Markov process with the short ``imm_quiet_tau_s``
  and tiny ``imm_quiet_accel_std_mps2`` (so a ~ 0, an acceleration mixed in from mode 1
  is forgotten within ~tau);
* mode 1, manoeuvring: the "singer" model (``singer_tau_s``, ``singer_accel_std_mps2``,
  ``singer_q_residual``), or with ``imm_manoeuvre_model = "oscillator"`` the oscillator
  (:mod:`tpods_vision.estimation.oscillator`; both modes then carry its states, the quiet
  one's a and j decaying at 1 / ``imm_quiet_tau_s``).

IMM cycle per camera measurement (Blom & Bar-Shalom 1988; written from the algorithm,
indices i -> j for the mode transition, Markov matrix Pi = [[p, 1-p], [1-p, p]] with
p = ``imm_p_stay``):

1. (done after the previous update) predicted mode probabilities c_j = sum_i Pi_ij mu_i,
   mixing weights mu_i|j = Pi_ij mu_i / c_j, mixed states x0_j = sum_i mu_i|j x_i and
   P0_j = sum_i mu_i|j (P_i + dx dx^T), dx = x_i - x0_j (yaw differences wrapped);
2. both filters predict to the capture time and update with the measurement (each with
   its own candidate choice and gate);
3. likelihoods L_j = N(y_j; 0, S_j) of each mode's innovation of the candidate it takes
   (y_j, S_j = H P_j H^T + R before the update), mu_j = c_j L_j / sum; then 1. again.

The output (``x``, ``P``, ``relative_pose``, ``target_accel``) is the moment-matched
combination over the modes with the current (predicted) probabilities c. The reported
NIS is that of the combined prediction (z_hat = sum c_j h(x_j), S = sum c_j (S_j +
dz dz^T)). Gyro samples update both modes. Delayed measurements are applied at capture
time by replaying the IMM's own event log (the :class:`EventReplay` mixin, with snapshots
of both modes and the probabilities), so the inner filters only see events in time order.
If either mode loses the track both are reset and re-initialise together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from tpods_vision.estimation.config import IDX_PSI, EstimatorConfig
from tpods_vision.estimation.filter import RelativeEKF
from tpods_vision.estimation.model import _cov3, _residual, _vec3, observer_accel_from_thrust
from tpods_vision.estimation.records import Reason, UpdateResult
from tpods_vision.estimation.replay import _EPS_T, EventReplay
from tpods_vision.estimation.track import nearest_candidate
from tpods_vision.model.dynamics import Plant, wrap_angle
from tpods_vision.vision.measurement import PoseMeasurement


def mode_configs(cfg: EstimatorConfig) -> tuple[EstimatorConfig, EstimatorConfig]:
    """The quiet and manoeuvring modes' configs (no own replay): both "singer" layouts, or
    with ``imm_manoeuvre_model = "oscillator"`` both "oscillator" layouts (the quiet one
    decaying, see :class:`EstimatorConfig`)."""
    if cfg.imm_manoeuvre_model == "oscillator":
        tq, sq = cfg.imm_quiet_tau_s, cfg.imm_quiet_accel_std_mps2
        quiet = replace(cfg, target_model="oscillator", osc_decay_per_s=1.0 / tq,
                        osc_q_jerk=2.0 * sq**2 / tq, osc_q_snap=0.0, osc_q_logfreq=0.0,
                        osc_accel_std_mps2=sq, osc_jerk_std_mps3=sq / tq, history_s=0.0)
        man = replace(cfg, target_model="oscillator", history_s=0.0)
        return quiet, man
    quiet = replace(cfg, target_model="singer", singer_tau_s=cfg.imm_quiet_tau_s,
                    singer_accel_std_mps2=cfg.imm_quiet_accel_std_mps2,
                    singer_q_residual=cfg.singer_q_residual, history_s=0.0)
    man = replace(cfg, target_model="singer", history_s=0.0)
    return quiet, man


@dataclass
class _IMMSnap:
    t: float | None
    modes: tuple
    mu: np.ndarray
    c: np.ndarray
    counters: dict
    stats: dict
    y: np.ndarray
    S: np.ndarray


def _combine(xs: list[np.ndarray], Ps: list[np.ndarray], w: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Moment-matched mixture (weights w) of states with a wrapped yaw (index 2)."""
    ref = xs[0]
    d = [x - ref for x in xs]
    for di in d:
        di[IDX_PSI] = wrap_angle(di[IDX_PSI])
    xm = ref + sum(wi * di for wi, di in zip(w, d, strict=True))
    xm[IDX_PSI] = wrap_angle(xm[IDX_PSI])
    Pm = np.zeros_like(Ps[0])
    for wi, x, P in zip(w, xs, Ps, strict=True):
        dx = x - xm
        dx[IDX_PSI] = wrap_angle(dx[IDX_PSI])
        Pm += wi * (P + np.outer(dx, dx))
    return xm, 0.5 * (Pm + Pm.T)


class IMMRelativeEKF(EventReplay):
    """IMM of a quiet and a manoeuvring :class:`RelativeEKF` (module docstring); the same
    contract as :class:`RelativeEKF` for the Monte Carlo harness and the closed loop
    (``predict_to``, ``predict_thrust``, ``update``, ``update_gyro``, ``x``, ``P``,
    ``relative_pose``, ``relative_pose_cov``, ``target_accel``, ``initialised``,
    ``counters``, ``y``, ``S``) plus ``mode_probabilities`` (quiet, manoeuvring)."""

    def __init__(self, cfg: EstimatorConfig | None = None, plant: Plant | None = None):
        self.cfg = cfg or EstimatorConfig(target_model="imm")
        self.plant = plant or Plant()
        self.modes = [RelativeEKF(c, self.plant) for c in mode_configs(self.cfg)]
        p = self.cfg.imm_p_stay
        self.Pi = np.array([[p, 1.0 - p], [1.0 - p, p]])
        self.mu = self._prior()
        self.c = self.mu.copy()
        self.t: float | None = None
        self.counters: dict[str, int] = {"accepted": 0, "gated": 0, "reinit": 0}
        self.stats: dict[str, int] = {"replays": 0, "init": 0}
        self.stale: list = []
        self._events: list[tuple] = []
        self._snaps: list[_IMMSnap] = []
        self._H = self.modes[0]._H_pose
        self.y = np.zeros(3)
        self.S = np.zeros((3, 3))

    def _prior(self) -> np.ndarray:
        q = self.cfg.imm_p0_manoeuvre
        return np.array([1.0 - q, q])

    # ------------------------------------------------------------------ accessors
    @property
    def initialised(self) -> bool:
        return all(f.initialised for f in self.modes)

    @property
    def mode_probabilities(self) -> np.ndarray:
        """Current (predicted) probabilities (quiet, manoeuvring)."""
        return self.c.copy()

    @property
    def rejections(self) -> list:
        return self.modes[1].rejections

    def _mixture(self) -> tuple[np.ndarray, np.ndarray]:
        return _combine([f._kf.x[:, 0].copy() for f in self.modes],
                        [f._kf.P for f in self.modes], self.c)

    @property
    def x(self) -> np.ndarray:
        return self._mixture()[0]

    @property
    def P(self) -> np.ndarray:
        return self._mixture()[1]

    def relative_pose(self) -> np.ndarray:
        return self.x[:3].copy()

    def relative_pose_cov(self) -> np.ndarray:
        return self.P[:3, :3].copy()

    def target_accel(self) -> np.ndarray | None:
        """Probability-weighted target acceleration in B_t (see RelativeEKF.target_accel)."""
        if not self.initialised:
            return None
        a = [f.target_accel() for f in self.modes]
        return sum(ci * ai for ci, ai in zip(self.c, a, strict=True))

    # ------------------------------------------------------------------ public API
    def predict_to(self, t: float, observer_accel: np.ndarray | None = None,
                   target_accel: np.ndarray | None = None) -> None:
        u = None if observer_accel is None else _vec3(observer_accel, "observer_accel")
        ut = None if target_accel is None else _vec3(target_accel, "target_accel")
        t = float(t)
        if self.t is not None and t < self.t - _EPS_T:
            raise ValueError(f"predict_to: t={t} is before the filter time {self.t}")
        self._run(("predict", t, u, ut))

    def predict_thrust(self, t: float, thrust: np.ndarray) -> None:
        self.predict_to(t, observer_accel_from_thrust(self.plant, thrust))

    def update(self, meas: PoseMeasurement) -> UpdateResult:
        return self._run(("meas", float(meas.t), meas))

    def update_gyro(self, t: float, rate: float) -> UpdateResult:
        if not self.cfg.gyro_enabled:
            raise ValueError("update_gyro: the estimator config has gyro_enabled = false")
        return self._run(("gyro", float(t), float(rate)))

    # ------------------------------------------------------------------ events
    def _apply(self, ev: tuple) -> UpdateResult | None:
        kind, t = ev[0], ev[1]
        if kind == "predict":
            for f in self.modes:
                f.predict_to(t, ev[2], ev[3])
            self.t = t if self.t is None else max(self.t, t)
            return None
        for f in self.modes:
            f.predict_to(t)
        self.t = t if self.t is None else max(self.t, t)
        if kind == "gyro":
            res = [f.update_gyro(t, ev[2]) for f in self.modes]
            self._sync_loss()
            return res[1]
        return self._update_pose(ev[2])

    def _update_pose(self, meas: PoseMeasurement) -> UpdateResult:
        was = self.initialised
        pred = []
        if was and meas.candidates:
            cands = [(np.asarray(c.planar, dtype=np.float64).reshape(3), _cov3(c.cov3))
                     for c in meas.candidates]
            for f in self.modes:
                hx = (self._H @ f._kf.x)[:, 0]
                HPH = self._H @ f._kf.P @ self._H.T
                d2, i = nearest_candidate(hx, HPH, cands)
                pred.append((hx, HPH + cands[i][1], d2, cands[i][0]))
        res = [f.update(meas) for f in self.modes]
        self._sync_loss()
        if not was:
            if self.initialised:
                self.mu = self._prior()
                self.c = self.mu.copy()
                self.stats["init"] += 1
                if self.stats["init"] > 1:
                    self.counters["reinit"] += 1
            return res[0]
        if not pred:
            return res[0]
        # combined NIS of the predicted measurement (probabilities c)
        zs = [p[0] for p in pred]
        zh = zs[0] + sum(ci * _residual(z, zs[0]) for ci, z in zip(self.c, zs, strict=True))
        S = np.zeros((3, 3))
        for ci, (hx, Sj, _, _) in zip(self.c, pred, strict=True):
            dz = _residual(hx, zh)
            S += ci * (Sj + np.outer(dz, dz))
        y = _residual(pred[1][3], zh)
        nis = float(y @ np.linalg.solve(S, y))
        accepted = [r.reason == Reason.OK for r in res]
        if not any(accepted):
            self.counters["gated"] += 1
            return UpdateResult(False, nis, Reason.GATED, res[1].candidate)
        self.counters["accepted"] += 1
        self.y, self.S = y, S
        if self.initialised:
            logL = np.array([-0.5 * d2 - 0.5 * math.log(np.linalg.det(2.0 * math.pi * Sj))
                             for (_, Sj, d2, _) in pred])
            w = self.c * np.exp(logL - logL.max())
            self.mu = w / w.sum()
            self._mix()
        return UpdateResult(True, nis, Reason.OK, res[1].candidate)

    def _mix(self) -> None:
        self.c = self.Pi.T @ self.mu
        xs = [f._kf.x[:, 0].copy() for f in self.modes]
        Ps = [f._kf.P.copy() for f in self.modes]
        for j, f in enumerate(self.modes):
            w = self.Pi[:, j] * self.mu / self.c[j]
            x0, P0 = _combine(xs, Ps, w)
            f._kf.x = x0.reshape(-1, 1)
            f._kf.P = P0

    def _sync_loss(self) -> None:
        if any(f.initialised for f in self.modes) and not self.initialised:
            for f in self.modes:
                if f.initialised:
                    f._lose()

    # ------------------------------------------------------------------ replay hooks
    def _snapshot(self) -> _IMMSnap:
        return _IMMSnap(self.t, tuple(f._snapshot() for f in self.modes), self.mu.copy(),
                        self.c.copy(), dict(self.counters), dict(self.stats), self.y.copy(),
                        self.S.copy())

    def _restore(self, s: _IMMSnap) -> None:
        replays = self.stats["replays"]
        self.t = s.t
        for f, fs in zip(self.modes, s.modes, strict=True):
            f._restore(fs)
        self.mu, self.c = s.mu.copy(), s.c.copy()
        self.counters, self.stats = dict(s.counters), dict(s.stats)
        self.stats["replays"] = replays
        self.y, self.S = s.y.copy(), s.S.copy()


def make_filter(cfg: EstimatorConfig | None = None, plant: Plant | None = None
                ) -> RelativeEKF | IMMRelativeEKF:
    """The filter of ``cfg.target_model``: :class:`IMMRelativeEKF` for "imm", else
    :class:`RelativeEKF`."""
    cfg = cfg or EstimatorConfig()
    if cfg.target_model == "imm":
        return IMMRelativeEKF(cfg, plant)
    return RelativeEKF(cfg, plant)
