"""The relative-navigation EKF's filter core: :class:`RelativeEKF` (state, model and
update equations in :mod:`tpods_vision.estimation.ekf`'s docstring).

Prediction by RK4 with the exact RK4 Jacobian and Van Loan's Q_d; updates through
filterpy's ``ExtendedKalmanFilter.update``, whose covariance update is the Joseph form
P+ = (I - K H) P (I - K H)^T + K R K^T, with the yaw residual wrapped and the
chi-square gate d^2 = y^T S^-1 y <= chi2.ppf(gate_prob, dof).
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from tpods_vision.estimation.config import IDX_BG, IDX_PSI, IDX_RO, EstimatorConfig
from tpods_vision.estimation.model import (
    _cov3,
    _residual_col,
    _vec3,
    accel_terms,
    jac_cont,
    observer_accel_from_thrust,
    q_cont,
    rk4_step,
    van_loan,
)
from tpods_vision.estimation.records import Reason, Rejection, UpdateResult
from tpods_vision.estimation.replay import _EPS_T, EventReplay, _Snapshot
from tpods_vision.estimation.track import TrackManager, nearest_candidate
from tpods_vision.model.dynamics import Plant, wrap_angle
from tpods_vision.vision.measurement import PoseMeasurement


class _FilterpyEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the nonlinear state prediction plugged into ``predict_x``."""

    def predict_x(self, u=0):  # noqa: D102 - filterpy hook
        self.x = self._x_next


class RelativeEKF(TrackManager, EventReplay):
    """Planar relative-navigation EKF (state and model in the module docstring).

    Parameters
    ----------
    cfg : EstimatorConfig
        Tuning.
    plant : Plant
        Observer's model (used by :meth:`predict_thrust` to map thrusts to the input).

    Notes
    -----
    Structure: the filter core is here (prediction, Joseph-form pose and gyro updates);
    track management (candidate choice, (re)initialisation, loss) in
    :mod:`tpods_vision.estimation.track`, delayed-measurement replay in
    :mod:`tpods_vision.estimation.replay` (both mixins of this class).

    Contract for the closed loop: ``predict_to(t, observer_accel)``, ``update(meas)``,
    ``x``, ``P``, ``relative_pose()``, ``relative_pose_cov()``, ``initialised``,
    ``counters`` (keys "accepted", "gated", "reinit"). More diagnostics: ``stats``
    (initialisations, losses, replays, gyro counts, second-candidate choices),
    ``rejections`` (every gated measurement as a :class:`Rejection`) and ``stale``
    (measurements older than the history, not applied). ``y`` and ``S`` are the innovation
    (3,) and its covariance (3, 3) of the last accepted pose update (filterpy's).
    """

    def __init__(self, cfg: EstimatorConfig | None = None, plant: Plant | None = None):
        self.cfg = cfg or EstimatorConfig()
        if self.cfg.target_model == "imm":
            # one filter is one model: silently running the manoeuvring mode alone would
            # not be the IMM the config asks for
            raise ValueError(f"RelativeEKF runs one target model; target_model = "
                             f"{self.cfg.target_model!r} is estimation.imm.make_filter "
                             "(IMMRelativeEKF)")
        self.plant = plant or Plant()
        n = self.cfg.dim_x
        self._kf = _FilterpyEKF(dim_x=n, dim_z=3)
        self._kf.x = np.zeros((n, 1))
        self._kf.P = np.eye(n)
        self._Qc = q_cont(self.cfg)
        # the target-acceleration terms of the process model: None for "cv", (index of
        # a_x, beta = 1/tau) for Singer, OscillatorTerms for the oscillator
        self._accel = accel_terms(self.cfg)
        if self.cfg.oscillator and not (self.cfg.osc_omega_min_radps
                                        < self.cfg.osc_omega_max_radps):
            raise ValueError("estimator: need osc_omega_min_radps < osc_omega_max_radps, got "
                             f"{self.cfg.osc_omega_min_radps}, {self.cfg.osc_omega_max_radps}")
        # the oscillator's theta = ln omega is kept in [ln omega_min, ln omega_max] (the
        # estimate projected onto the box after each step and update)
        self._theta_box = ((math.log(self.cfg.osc_omega_min_radps),
                            math.log(self.cfg.osc_omega_max_radps))
                           if self.cfg.oscillator else None)
        self._gate3 = float(chi2.ppf(self.cfg.gate_prob, 3))
        # pose measurement Jacobian: h(x) = x[0:3] (+ b with the pose-bias states)
        self._H_pose = np.zeros((3, n))
        self._H_pose[:, :3] = np.eye(3)
        if self.cfg.pose_bias:
            ib = self.cfg.bias_index
            self._H_pose[:, ib:ib + 3] = np.eye(3)
        self._gate1 = float(chi2.ppf(self.cfg.gyro_gate_prob, 1))
        self.t: float | None = None
        self.initialised = False
        self._ever_init = False
        self._gated_run = 0
        self._last_accept_t = -math.inf
        self._pending: list = []
        self.counters: dict[str, int] = {"accepted": 0, "gated": 0, "reinit": 0}
        self.stats: dict[str, int] = {"init": 0, "lost": 0, "replays": 0,
                                      "gyro_accepted": 0, "gyro_gated": 0,
                                      "second_candidate": 0}
        self.rejections: list[Rejection] = []
        self.stale: list[Rejection] = []
        self._last_u = np.zeros(3)
        self._last_ut = np.zeros(3)
        self._target_shared = False   # a target_accel was ever given to predict_to
        self._events: list[tuple] = []
        self._snaps: list[_Snapshot] = []
        self.y = np.zeros(3)
        self.S = np.zeros((3, 3))

    # ------------------------------------------------------------------ accessors
    @property
    def x(self) -> np.ndarray:
        """State estimate (n,) (copy); see the module docstring for the layout."""
        return self._kf.x[:, 0].copy()

    @property
    def P(self) -> np.ndarray:
        """State covariance (n, n) (copy)."""
        return self._kf.P.copy()

    def relative_pose(self) -> np.ndarray:
        """(x [m], y [m], psi [rad]) of the target in the observer frame O."""
        return self._kf.x[:3, 0].copy()

    def relative_pose_cov(self) -> np.ndarray:
        """Covariance (3, 3) of :meth:`relative_pose`."""
        return self._kf.P[:3, :3].copy()

    def target_accel(self) -> np.ndarray | None:
        """The target's translational acceleration the filter knows, in its own frame B_t:
        (a_tx, a_ty) [m/s^2] = the shared command (zero if none) + R(psi)^T a_hat with
        the Singer model's estimate a_hat (inertial, in O). ``None`` for the "cv" model
        without a shared command (the filter has no acceleration; the closed loop then
        differentiates the velocity) or while no track exists."""
        if not self.initialised:
            return None
        if self._accel is None and not self._target_shared:
            return None
        a = self._last_ut[:2].astype(np.float64).copy()
        if self._accel is not None:
            i = self.cfg.accel_index
            psi = self._kf.x[IDX_PSI, 0]
            c, s = math.cos(psi), math.sin(psi)
            ax, ay = self._kf.x[i, 0], self._kf.x[i + 1, 0]
            a += np.array([c * ax + s * ay, -s * ax + c * ay])
        return a

    # ------------------------------------------------------------------ public API
    def predict_to(self, t: float, observer_accel: np.ndarray | None = None,
                   target_accel: np.ndarray | None = None) -> None:
        """Propagate the estimate to time ``t`` [s].

        Parameters
        ----------
        t : float
            Time to predict to [s]; not earlier than the filter time.
        observer_accel : array (3,), optional
            Observer's commanded (a_ox, a_oy) [m/s^2] in O and alpha_o [rad/s^2], held
            constant over (filter time, t]; ``None`` keeps the last one given.
        target_accel : array (3,), optional
            Target's known (a_tx, a_ty) [m/s^2] in B_t and alpha_t [rad/s^2] if shared;
            ``None`` keeps the last one given (zero at start).
        """
        u = self._last_u if observer_accel is None else _vec3(observer_accel, "observer_accel")
        ut = self._last_ut if target_accel is None else _vec3(target_accel, "target_accel")
        if target_accel is not None:
            self._target_shared = True
        t = float(t)
        if self.t is not None and t < self.t - _EPS_T:
            raise ValueError(f"predict_to: t={t} is before the filter time {self.t}")
        self._run(("predict", t, u, ut))

    def predict_thrust(self, t: float, thrust: np.ndarray) -> None:
        """:meth:`predict_to` with the observer input from its thrusts (n,) [N]."""
        self.predict_to(t, observer_accel_from_thrust(self.plant, thrust))

    def update(self, meas: PoseMeasurement) -> UpdateResult:
        """Apply a pose measurement at its capture time ``meas.t`` [s].

        A measurement older than the filter time is inserted into the event history and
        the later events are replayed (the result equals on-time arrival); one newer
        than the filter time first predicts to ``meas.t`` with the last input held.

        Parameters
        ----------
        meas : PoseMeasurement
            Candidates' ``planar`` (x, y, psi) of the target in O [m, m, rad] and
            ``cov3`` (3, 3); all candidates are considered (Mahalanobis choice).

        Returns
        -------
        UpdateResult
            ``accepted``, the chosen candidate's ``nis``, ``reason`` (a :class:`Reason`:
            "ok", "gated", "init", "init_pending", "too_old", "no_candidates") and
            ``candidate``.
        """
        return self._run(("meas", float(meas.t), meas))

    def update_gyro(self, t: float, rate: float) -> UpdateResult:
        """Apply a gyro sample z = r_o + b_g [rad/s] captured at ``t`` [s]."""
        if not self.cfg.gyro_enabled:
            raise ValueError("update_gyro: the estimator config has gyro_enabled = false")
        return self._run(("gyro", float(t), float(rate)))

    def _apply(self, ev: tuple) -> UpdateResult | None:
        kind, t = ev[0], ev[1]
        if kind == "predict":
            self._propagate(t, ev[2], ev[3])
            self._last_u, self._last_ut = ev[2], ev[3]
            return None
        if self.t is None or t > self.t + _EPS_T:
            self._propagate(t, self._last_u, self._last_ut)
        self._check_loss()
        if kind == "meas":
            return self._update_pose(ev[2])
        return self._update_gyro(t, ev[2])

    # ------------------------------------------------------------------ prediction
    def _propagate(self, t: float, u: np.ndarray, ut: np.ndarray) -> None:
        if self.t is None:
            self.t = t
            return
        T = t - self.t
        if T <= _EPS_T:
            self.t = max(self.t, t)
            return
        if self.initialised:
            nsub = max(1, math.ceil(T / self.cfg.max_dt_s - 1e-9))
            h = T / nsub
            kf = self._kf
            for _ in range(nsub):
                x0 = kf.x[:, 0]
                xn, F = rk4_step(x0, u, ut, h, self._accel)
                A0 = jac_cont(x0, u, ut, self._accel)
                xn[IDX_PSI] = wrap_angle(xn[IDX_PSI])
                if self._theta_box is not None:
                    xn[-1] = min(max(xn[-1], self._theta_box[0]), self._theta_box[1])
                kf.F = F
                kf.Q = van_loan(A0, self._Qc, h)
                kf._x_next = xn.reshape(-1, 1)
                kf.predict()
        self.t = t
        self._check_loss()

    # ------------------------------------------------------------------ updates
    def _try_init(self, meas: PoseMeasurement, cands) -> UpdateResult:
        """Track (re)initialisation (:class:`TrackManager`), then the oscillator's prior:
        a ~ N(0, ``osc_accel_std_mps2``^2 I), j ~ N(0, ``osc_jerk_std_mps3``^2 I),
        theta ~ N(ln ``osc_omega0_radps``, ``osc_logfreq_std``^2), independent of the
        rest."""
        res = TrackManager._try_init(self, meas, cands)
        if res.reason == Reason.INIT and self.cfg.oscillator:
            c, ia = self.cfg, self.cfg.accel_index
            kf = self._kf
            kf.x[ia:ia + 4, 0] = 0.0
            kf.x[ia + 4, 0] = math.log(c.osc_omega0_radps)
            kf.P[ia:ia + 5, :] = 0.0
            kf.P[:, ia:ia + 5] = 0.0
            kf.P[ia:ia + 5, ia:ia + 5] = np.diag([c.osc_accel_std_mps2 ** 2] * 2
                                                 + [c.osc_jerk_std_mps3 ** 2] * 2
                                                 + [c.osc_logfreq_std ** 2])
        return res

    def _update_pose(self, meas: PoseMeasurement) -> UpdateResult:
        if not meas.candidates:
            self.rejections.append(Rejection(meas.t, meas.kind, math.nan, Reason.NO_CANDIDATES))
            return UpdateResult(False, math.nan, Reason.NO_CANDIDATES)
        cands = [(np.asarray(c.planar, dtype=np.float64).reshape(3),
                  _cov3(c.cov3)) for c in meas.candidates]
        if not self.initialised:
            return self._try_init(meas, cands)
        kf = self._kf
        H = self._H_pose
        hx = (H @ kf.x)[:, 0]
        HPH = H @ kf.P @ H.T
        d2, i = nearest_candidate(hx, HPH, cands)
        if d2 > self._gate3:
            self.counters["gated"] += 1
            self.rejections.append(Rejection(meas.t, meas.kind, d2, Reason.GATED))
            if meas.kind != "single":
                self._gated_run += 1
                if self._gated_run >= self.cfg.max_gated_run:
                    self._lose()
            return UpdateResult(False, d2, Reason.GATED, i)
        if meas.kind != "single":
            self._gated_run = 0
        z, R = cands[i]
        kf.update(z.reshape(3, 1), lambda _x: H, lambda x: H @ x, R=R,
                  residual=_residual_col)
        kf.x[IDX_PSI, 0] = wrap_angle(kf.x[IDX_PSI, 0])
        if self._theta_box is not None:
            kf.x[-1, 0] = min(max(kf.x[-1, 0], self._theta_box[0]), self._theta_box[1])
        kf.P = 0.5 * (kf.P + kf.P.T)
        self.y = kf.y[:, 0].copy()
        self.S = kf.S.copy()
        self.counters["accepted"] += 1
        if i > 0:
            self.stats["second_candidate"] += 1
        self._last_accept_t = self.t
        return UpdateResult(True, d2, Reason.OK, i)

    def _update_gyro(self, t: float, rate: float) -> UpdateResult:
        if not self.initialised:
            return UpdateResult(False, math.nan, Reason.NOT_INITIALISED)
        kf = self._kf
        n = self.cfg.dim_x
        H = np.zeros((1, n))
        H[0, IDX_RO] = H[0, IDX_BG] = 1.0
        R = np.array([[self.cfg.gyro_noise_std_radps ** 2]])
        y = rate - float((H @ kf.x)[0, 0])
        S = float((H @ kf.P @ H.T)[0, 0]) + R[0, 0]
        d2 = y * y / S
        if d2 > self._gate1:
            self.stats["gyro_gated"] += 1
            self.rejections.append(Rejection(t, "gyro", d2, Reason.GATED))
            return UpdateResult(False, d2, Reason.GATED)
        kf.update(np.array([[rate]]), lambda _x: H, lambda x: H @ x, R=R)
        kf.P = 0.5 * (kf.P + kf.P.T)
        self.stats["gyro_accepted"] += 1
        return UpdateResult(True, d2, Reason.OK)
