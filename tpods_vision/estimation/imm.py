"""Interacting multiple model (IMM) of the relative EKF: N modes of the target's motion.

By default (``imm_modes`` empty) two :class:`~tpods_vision.estimation.filter.RelativeEKF`
in the Singer state layout (:mod:`tpods_vision.estimation.ekf`, target acceleration a in
O last):

* mode 0, quiet: a target that only feels the table's disturbance (the white residual
  acceleration ``singer_q_residual``, not the cv model's ``q_target_accel``), the
  acceleration state a first-order Gauss-Markov process with the short ``imm_quiet_tau_s``
  and tiny ``imm_quiet_accel_std_mps2`` (so a ~ 0, an acceleration mixed in from mode 1
  is forgotten within ~tau);
* mode 1, manoeuvring: the "singer" model (``singer_tau_s``, ``singer_accel_std_mps2``,
  ``singer_q_residual``), or with ``imm_manoeuvre_model = "oscillator"`` the oscillator
  (:mod:`tpods_vision.estimation.oscillator`; both modes then carry its states, the quiet
  one's a and j decaying at 1 / ``imm_quiet_tau_s``).

``imm_modes`` lists N >= 2 modes by name (issue 22; ``tpods estimate --model imm3`` is
("quiet", "oscillator", "singer")): "quiet" and "oscillator" as above, "singer" the jump
mode, a Singer acceleration of ``imm_jump_tau_s`` / ``imm_jump_accel_std_mps2`` (a target
whose thrust has just switched; in the oscillator layout the oscillator's equations with
the spring off, a' = j - a / tau + w_j, j' = -j / tau, w_j of density 2 sigma^2 / tau,
theta carried unchanged). With an "oscillator" among them every mode carries the
oscillator's layout (mixing needs one state). The Markov matrix then follows from each
mode's mean sojourn T_i (``imm_sojourn_s``, :func:`transition_matrix`): a continuous-time
chain leaving mode i at the rate 1 / T_i to each other mode alike, Pi(dt) = expm(G dt)
over the time dt since the previous mix (the camera interval, longer after a gated
frame), so Pi does not depend on the camera rate; nothing in it is read from a
scenario's motion. The initial probabilities are 1 - ``imm_p0_manoeuvre`` for the first
mode and the rest shared equally.

IMM cycle per camera measurement (Blom & Bar-Shalom 1988; written from the algorithm,
indices i -> j for the mode transition; two modes by default: Markov matrix
Pi = [[p, 1-p], [1-p, p]] with p = ``imm_p_stay``):

1. (done after the previous update) predicted mode probabilities c_j = sum_i Pi_ij mu_i,
   mixing weights mu_i|j = Pi_ij mu_i / c_j, mixed states x0_j = sum_i mu_i|j x_i and
   P0_j = sum_i mu_i|j (P_i + dx dx^T), dx = x_i - x0_j (yaw differences wrapped);
2. all filters predict to the capture time and update with the measurement (each with
   its own candidate choice and gate);
3. likelihoods L_j = N(y_j; 0, S_j) of each mode's innovation of the candidate it takes
   (y_j, S_j = H P_j H^T + R before the update), mu_j = c_j L_j / sum; then 1. again.

The output (``x``, ``P``, ``relative_pose``, ``target_accel``) is the moment-matched
combination over the modes with the current (predicted) probabilities c. The reported
candidate, rejections and gyro result are those of the second mode (the manoeuvring one
of the default pair; the oscillator of "imm3"). The reported
NIS is that of the combined prediction (z_hat = sum c_j h(x_j), S = sum c_j (S_j +
dz dz^T)). Gyro samples update every mode. Delayed measurements are applied at capture
time by replaying the IMM's own event log (the :class:`EventReplay` mixin, with snapshots
of all modes, the probabilities and the last mix time), so the inner filters only see
events in time order. If any mode loses the track all are reset and re-initialise
together. ``counters`` count the combined filter's gated frames (none of the modes
accepted it); each mode's own gated count is in ``modes[i].counters``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import expm

from tpods_vision.estimation.config import IDX_PSI, EstimatorConfig
from tpods_vision.estimation.filter import RelativeEKF
from tpods_vision.estimation.model import _cov3, _residual, _vec3, observer_accel_from_thrust
from tpods_vision.estimation.records import Reason, UpdateResult
from tpods_vision.estimation.replay import _EPS_T, EventReplay
from tpods_vision.estimation.track import nearest_candidate
from tpods_vision.model.dynamics import Plant, wrap_angle
from tpods_vision.vision.measurement import PoseMeasurement

#: each mode name's default mean sojourn [s] (``None``: the jump mode's ``imm_jump_tau_s``;
#: EstimatorConfig.imm_sojourn_s gives the rule)
_SOJOURN_S = {"quiet": 20.0, "oscillator": 20.0, "singer": None}


def mode_names(cfg: EstimatorConfig) -> tuple[str, ...]:
    """The IMM's mode names: ``imm_modes`` (checked by :class:`EstimatorConfig`), or
    ("quiet", ``imm_manoeuvre_model``)."""
    return tuple(cfg.imm_modes) or ("quiet", cfg.imm_manoeuvre_model)


def sojourn_times(cfg: EstimatorConfig) -> np.ndarray:
    """Mean sojourn time T_i [s] of each mode (``imm_sojourn_s`` or the names' defaults)."""
    if cfg.imm_sojourn_s:
        return np.array(cfg.imm_sojourn_s, dtype=np.float64)
    return np.array([cfg.imm_jump_tau_s if _SOJOURN_S[n] is None else _SOJOURN_S[n]
                     for n in mode_names(cfg)])


def transition_matrix(T: np.ndarray, dt: float) -> np.ndarray:
    """Markov matrix Pi_ij = P(mode j at t + dt | mode i at t) of the continuous-time
    chain whose mode i lasts an exponential time of mean T_i and then jumps to each other
    mode with equal probability: generator G_ii = -1 / T_i, G_ij = 1 / ((N - 1) T_i),
    Pi = expm(G dt) (rows sum to 1; for N = 2 and T_1 = T_2 = T the closed form
    Pi_ii = (1 + e^{-2 dt / T}) / 2)."""
    n = len(T)
    G = np.tile((1.0 / ((n - 1) * T))[:, None], (1, n))
    np.fill_diagonal(G, -1.0 / T)
    Pi = expm(G * dt)
    return Pi / Pi.sum(axis=1, keepdims=True)


def _mode_config(cfg: EstimatorConfig, name: str, osc: bool) -> EstimatorConfig:
    """One mode's config (no own replay; module docstring)."""
    tq, sq = cfg.imm_quiet_tau_s, cfg.imm_quiet_accel_std_mps2
    tj, sj = cfg.imm_jump_tau_s, cfg.imm_jump_accel_std_mps2
    if osc:
        if name == "quiet":
            return replace(cfg, target_model="oscillator", osc_decay_per_s=1.0 / tq,
                           osc_q_jerk=2.0 * sq**2 / tq, osc_q_snap=0.0, osc_q_logfreq=0.0,
                           osc_accel_std_mps2=sq, osc_jerk_std_mps3=sq / tq, history_s=0.0)
        if name == "singer":
            return replace(cfg, target_model="oscillator", osc_spring=False,
                           osc_decay_per_s=1.0 / tj, osc_q_jerk=2.0 * sj**2 / tj,
                           osc_q_snap=0.0, osc_q_logfreq=0.0, osc_accel_std_mps2=sj,
                           osc_jerk_std_mps3=sj / tj, history_s=0.0)
        return replace(cfg, target_model="oscillator", history_s=0.0)
    if name == "quiet":
        return replace(cfg, target_model="singer", singer_tau_s=tq,
                       singer_accel_std_mps2=sq, singer_q_residual=cfg.singer_q_residual,
                       history_s=0.0)
    if cfg.imm_modes:
        return replace(cfg, target_model="singer", singer_tau_s=tj,
                       singer_accel_std_mps2=sj, history_s=0.0)
    return replace(cfg, target_model="singer", history_s=0.0)


def mode_configs(cfg: EstimatorConfig) -> tuple[EstimatorConfig, ...]:
    """The modes' configs in the order of :func:`mode_names`: all "oscillator" layouts if
    an "oscillator" mode is among them (the quiet one's a and j decaying at 1 /
    ``imm_quiet_tau_s``, the "singer" jump mode's at 1 / ``imm_jump_tau_s`` without the
    spring), else all "singer" layouts (the two-mode IMM's "singer" mode is the
    ``singer_*`` model; with ``imm_modes`` given it is the jump mode)."""
    names = mode_names(cfg)
    osc = "oscillator" in names
    return tuple(_mode_config(cfg, n, osc) for n in names)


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
    t_mix: float | None = None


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
    """IMM of N :class:`RelativeEKF` modes (``names``; module docstring); the same
    contract as :class:`RelativeEKF` for the Monte Carlo harness and the closed loop
    (``predict_to``, ``predict_thrust``, ``update``, ``update_gyro``, ``x``, ``P``,
    ``relative_pose``, ``relative_pose_cov``, ``target_accel``, ``initialised``,
    ``counters``, ``y``, ``S``) plus ``mode_probabilities`` (in the order of ``names``)."""

    def __init__(self, cfg: EstimatorConfig | None = None, plant: Plant | None = None):
        self.cfg = cfg or EstimatorConfig(target_model="imm")
        self.plant = plant or Plant()
        self.modes = [RelativeEKF(c, self.plant) for c in mode_configs(self.cfg)]
        self.names = mode_names(self.cfg)
        if self.cfg.imm_modes:
            # the Markov matrix of the time since the previous mix (sojourn rule); set
            # at each mix (this one, of a 0.1 s interval, is for inspection only)
            self._sojourn: np.ndarray | None = sojourn_times(self.cfg)
            self.Pi = transition_matrix(self._sojourn, 0.1)
        else:
            self._sojourn = None
            p = self.cfg.imm_p_stay
            self.Pi = np.array([[p, 1.0 - p], [1.0 - p, p]])
        self._t_mix: float | None = None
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
        """(1 - q, q) for two modes; with more, the first mode 1 - q and the others q
        shared equally (q = ``imm_p0_manoeuvre``)."""
        q = self.cfg.imm_p0_manoeuvre
        n = len(self.modes)
        if n == 2:
            return np.array([1.0 - q, q])
        return np.array([1.0 - q] + [q / (n - 1)] * (n - 1))

    # ------------------------------------------------------------------ accessors
    @property
    def initialised(self) -> bool:
        return all(f.initialised for f in self.modes)

    @property
    def mode_probabilities(self) -> np.ndarray:
        """Current (predicted) probabilities, in the order of ``names``."""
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
                self._t_mix = self.t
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
        if self._sojourn is not None:
            dt = 0.0 if self._t_mix is None else max(self.t - self._t_mix, 0.0)
            self.Pi = transition_matrix(self._sojourn, dt)
            self._t_mix = self.t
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
                        self.S.copy(), self._t_mix)

    def _restore(self, s: _IMMSnap) -> None:
        replays = self.stats["replays"]
        self.t = s.t
        for f, fs in zip(self.modes, s.modes, strict=True):
            f._restore(fs)
        self.mu, self.c = s.mu.copy(), s.c.copy()
        self.counters, self.stats = dict(s.counters), dict(s.stats)
        self.stats["replays"] = replays
        self.y, self.S = s.y.copy(), s.S.copy()
        self._t_mix = s.t_mix


def make_filter(cfg: EstimatorConfig | None = None, plant: Plant | None = None
                ) -> RelativeEKF | IMMRelativeEKF:
    """The filter of ``cfg.target_model``: :class:`IMMRelativeEKF` for "imm", else
    :class:`RelativeEKF`."""
    cfg = cfg or EstimatorConfig()
    if cfg.target_model == "imm":
        return IMMRelativeEKF(cfg, plant)
    return RelativeEKF(cfg, plant)
