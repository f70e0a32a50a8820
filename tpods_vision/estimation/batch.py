"""Many relative-navigation EKF tracks at once: stacked states and covariances.

:class:`BatchRelativeEKF` holds T tracks of :class:`~tpods_vision.estimation.filter.
RelativeEKF` (the constant-velocity model, ``target_model = "cv"``, without gyro and
pose-bias states: what :meth:`BatchRelativeEKF.supports` accepts) as arrays x (T, n)
and P (T, n, n), and runs the same equations over all of them in one vectorised call:

* prediction: RK4 of the continuous model with its exact RK4 Jacobian F and Van Loan's
  Q_d (the Taylor series with each track's own number of terms, as
  :func:`~tpods_vision.estimation.model.van_loan`; ``scipy.linalg.expm`` for the rare
  long sub-step), P <- F P F^T + Q_d, over each track's own sub-steps
  (``ceil(T / max_dt_s)`` of its own interval), tracks that need fewer sub-steps masked;
* pose update of the initialised tracks that got a measurement: the nearest candidate
  (Mahalanobis, wrapped yaw residual, first of equal distances), the chi-square gate and
  the Joseph form P+ = (I - K H) P (I - K H)^T + K R K^T, as filterpy's
  ``ExtendedKalmanFilter.update`` which the per-track filter calls;
* track management per track in Python where it is rare (initialisation from
  ``init_confirm`` consistent measurements, loss after ``loss_timeout_s`` or
  ``max_gated_run`` gated measurements): the rules of
  :mod:`tpods_vision.estimation.track`.

Not here: the per-track filter's delayed-measurement replay (a measurement captured
before the track's time raises ``ValueError``: the caller uses the batch only when its
schedule never delivers one late, see ``tpods_vision.swarm.runner``), the Singer / IMM
target models, gyro and pose-bias states (:meth:`supports` is false; use
``make_filter``). The results equal the per-track filter's to rounding (the same
operations in a different grouping; tests/test_estimation_batch.py: ~1e-15 after
seconds of predicts and updates, and the update against filterpy on one track).

:class:`BatchTrack` is one track's view with the per-track filter's accessors
(``initialised``, ``x``, ``P``, ``relative_pose()``, ``counters``, ``stats``, ``update``,
``predict_thrust``), so a caller can use either.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.stats import chi2

from tpods_vision.estimation.config import (
    IDX_PSI,
    EstimatorConfig,
)
from tpods_vision.estimation.model import _cov3, _vec3, observer_accel_from_thrust, q_cont
from tpods_vision.estimation.records import Reason, Rejection, UpdateResult
from tpods_vision.estimation.replay import EPS_T
from tpods_vision.estimation.track import initial_state
from tpods_vision.model.dynamics import Plant, wrap_angle
from tpods_vision.vision.measurement import PoseMeasurement


@dataclass(frozen=True)
class PoseBlock:
    """One capture instant's single-tag measurements as arrays (K rows, each one
    ``PoseMeasurement`` of kind "single" without the objects): what
    :meth:`BatchRelativeEKF.update_block` takes.

    Attributes
    ----------
    t : float
        Capture time [s] (every row's).
    observer, target : (K,) int
        The (observer, target) module pair of each row.
    planar : (K, 2, 3)
        Candidates (x, y, psi), best (lowest reprojection RMS) first.
    cov3 : (K, 2, 3, 3)
        Their covariances.
    rms : (K, 2)
        Their reprojection RMS [px].
    T_o_t : (K, 2, 4, 4), cov6 : (K, 2, 6, 6)
        Their full poses and 6-DoF covariances (``PoseCandidate``'s, for
        :meth:`measurements`).
    count : (K,) int
        Candidates of each row (0-2; rows' unused slots are ignored).
    camera : tuple of str
        The camera of each row.
    """

    t: float
    observer: np.ndarray
    target: np.ndarray
    planar: np.ndarray
    cov3: np.ndarray
    rms: np.ndarray
    T_o_t: np.ndarray
    cov6: np.ndarray
    count: np.ndarray
    camera: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.observer)

    def take(self, keep: np.ndarray) -> PoseBlock:
        """The rows ``keep`` (indices or mask)."""
        k = np.asarray(keep)
        idx = np.flatnonzero(k) if k.dtype == bool else k.astype(np.intp)
        return PoseBlock(self.t, self.observer[idx], self.target[idx], self.planar[idx],
                         self.cov3[idx], self.rms[idx], self.T_o_t[idx], self.cov6[idx],
                         self.count[idx], tuple(self.camera[i] for i in idx))

    def measurements(self) -> list[PoseMeasurement]:
        """The rows as ``PoseMeasurement`` objects (the object path's input)."""
        from tpods_vision.vision.measurement import PoseCandidate

        out = []
        for i in range(len(self)):
            c = tuple(PoseCandidate(T_o_t=self.T_o_t[i, j], cov6=self.cov6[i, j],
                                    planar=self.planar[i, j], cov3=self.cov3[i, j],
                                    reproj_rms_px=float(self.rms[i, j]))
                      for j in range(int(self.count[i])))
            out.append(PoseMeasurement(t=self.t, target=int(self.target[i]), kind="single",
                                       candidates=c, n_tags=1, cameras=(self.camera[i],)))
        return out


def f_cont_batch(x: np.ndarray, u: np.ndarray, ut: np.ndarray) -> np.ndarray:
    """:func:`~tpods_vision.estimation.model.f_cont` of the cv model over rows:
    x (K, n), u (K, 3), ut (K, 3) -> (K, n)."""
    px, py, psi, vx, vy, ro, rt = (x[:, i] for i in range(7))
    c, s = np.cos(psi), np.sin(psi)
    atx = c * ut[:, 0] - s * ut[:, 1]
    aty = s * ut[:, 0] + c * ut[:, 1]
    out = np.zeros_like(x)
    out[:, 0] = vx + ro * py
    out[:, 1] = vy - ro * px
    out[:, 2] = rt - ro
    out[:, 3] = atx - u[:, 0] + ro * vy
    out[:, 4] = aty - u[:, 1] - ro * vx
    out[:, 5] = u[:, 2]
    out[:, 6] = ut[:, 2]
    return out


def jac_cont_batch(x: np.ndarray, u: np.ndarray, ut: np.ndarray) -> np.ndarray:
    """:func:`~tpods_vision.estimation.model.jac_cont` of the cv model over rows:
    (K, n, n)."""
    K, n = x.shape
    px, py, psi, vx, vy, ro = (x[:, i] for i in range(6))
    c, s = np.cos(psi), np.sin(psi)
    A = np.zeros((K, n, n))
    A[:, 0, 1], A[:, 0, 3], A[:, 0, 5] = ro, 1.0, py
    A[:, 1, 0], A[:, 1, 4], A[:, 1, 5] = -ro, 1.0, -px
    A[:, 2, 5], A[:, 2, 6] = -1.0, 1.0
    A[:, 3, 2] = -s * ut[:, 0] - c * ut[:, 1]
    A[:, 4, 2] = c * ut[:, 0] - s * ut[:, 1]
    A[:, 3, 4], A[:, 3, 5] = ro, vy
    A[:, 4, 3], A[:, 4, 5] = -ro, -vx
    return A


def rk4_step_batch(x: np.ndarray, u: np.ndarray, ut: np.ndarray, h: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`~tpods_vision.estimation.model.rk4_step` over rows with per-row step h (K,):
    (x_next (K, n), F (K, n, n), A(x) (K, n, n))."""
    K, n = x.shape
    eye = np.eye(n)
    hc = h[:, None]
    hm = h[:, None, None]
    k1 = f_cont_batch(x, u, ut)
    K1 = jac_cont_batch(x, u, ut)
    x2 = x + 0.5 * hc * k1
    k2 = f_cont_batch(x2, u, ut)
    K2 = jac_cont_batch(x2, u, ut) @ (eye + 0.5 * hm * K1)
    x3 = x + 0.5 * hc * k2
    k3 = f_cont_batch(x3, u, ut)
    K3 = jac_cont_batch(x3, u, ut) @ (eye + 0.5 * hm * K2)
    x4 = x + hc * k3
    k4 = f_cont_batch(x4, u, ut)
    K4 = jac_cont_batch(x4, u, ut) @ (eye + hm * K3)
    xn = x + (hc / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    F = eye + (hm / 6.0) * (K1 + 2.0 * K2 + 2.0 * K3 + K4)
    return xn, F, K1


def van_loan_batch(A: np.ndarray, Qc: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Q_d = int_0^h e^{A s} Qc e^{A^T s} ds over rows: A (K, n, n), one Qc (n, n),
    h (K,) -> (K, n, n).

    The integrand's Taylor series integrated term by term,
    Q_d = sum_k Q_k h^(k+1) / (k+1)!, Q_0 = Qc, Q_k = A Q_(k-1) + Q_(k-1) A^T (the k-th
    derivative of e^{A s} Qc e^{A^T s} at 0): the series of
    :func:`~tpods_vision.estimation.model.van_loan`'s block exponential
    [[-A, Qc], [0, A^T]] h, whose Q_d = E_22^T E_12 has these terms, with n x n products
    instead of 2n x 2n ones. Each row has the number of terms m that rule gives for its
    block (||M||_1 <= 0.5, remainder below 1e-17); rows with ||M||_1 > 0.5 use van_loan's
    ``scipy.linalg.expm``. Equal to van_loan to rounding (tests)."""
    K, n, _ = A.shape
    hm = h[:, None, None]
    # ||M||_1 of the block matrix: its column sums, left block columns |A| h, right
    # block columns |Qc| h + |A^T| h
    absA = np.abs(A)
    left = absA.sum(axis=1) * h[:, None]
    right = (np.abs(Qc).sum(axis=0)[None, :] + absA.sum(axis=2)) * h[:, None]
    nrm = np.maximum(left.max(axis=1), right.max(axis=1))
    terms = np.ones(K, dtype=np.int64)
    bound = nrm.copy()
    grow = np.ones(K, dtype=bool)
    for m in range(1, 12):                  # van_loan's rule, row by row
        grow &= bound * nrm / (m + 1) > 1e-17
        if not grow.any():
            break
        terms[grow] += 1
        bound = np.where(grow, bound * nrm / (m + 1), bound)
    Qd = np.zeros((K, n, n))
    taylor = nrm <= 0.5
    if taylor.any():
        At, ht, mt = A[taylor], hm[taylor], terms[taylor]
        Qk = np.broadcast_to(Qc, At.shape).copy()
        coef = ht.copy()                    # h^(k+1) / (k+1)!
        acc = Qk * coef
        for k in range(1, int(mt.max()) + 1):
            AQ = At @ Qk
            Qk = AQ + np.swapaxes(AQ, 1, 2)
            coef = coef * ht / (k + 1)
            acc = np.where((mt >= k)[:, None, None], acc + Qk * coef, acc)
        Qd[taylor] = acc
    for r in np.flatnonzero(~taylor):
        M = np.zeros((2 * n, 2 * n))
        M[:n, :n] = -A[r] * h[r]
        M[:n, n:] = Qc * h[r]
        M[n:, n:] = A[r].T * h[r]
        E = scipy.linalg.expm(M)
        Qd[r] = E[n:, n:].T @ E[:n, n:]
    return 0.5 * (Qd + np.swapaxes(Qd, 1, 2))


class BatchRelativeEKF:
    """T tracks of the relative-navigation EKF as stacked arrays (module docstring).

    Parameters
    ----------
    cfg : EstimatorConfig
        One tuning for all tracks; :meth:`supports` must accept it.
    plant : Plant
        The observers' model (thrust -> input, :meth:`predict_thrust`).
    capacity : int
        Initial number of rows (grows as tracks are added).
    compiled : bool
        Prediction compiled (see the attribute); false: numpy (the reference).
    """

    def __init__(self, cfg: EstimatorConfig | None = None, plant: Plant | None = None,
                 capacity: int = 8, compiled: bool = False):
        self.cfg = cfg or EstimatorConfig()
        #: prediction sub-steps and pose updates compiled (``_batch_kernels.
        #: propagate_rows`` / ``pose_update_rows``: the same steps, products as plain
        #: loops, equal to the numpy path to rounding)
        self.compiled = bool(compiled)
        if self.compiled:
            from tpods_vision.estimation._batch_kernels import propagate_rows

            propagate_rows(np.zeros((1, 7)), np.zeros((1, 7, 7)), np.zeros(0, dtype=np.int64),
                           np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0),
                           np.zeros(0, dtype=np.int64), np.zeros((7, 7)),
                           np.zeros(0, dtype=np.int64))        # numba's one-time load
        if not self.supports(self.cfg):
            raise ValueError("BatchRelativeEKF: only the cv target model without gyro and "
                             "pose-bias states (use estimation.imm.make_filter)")
        self.plant = plant or Plant()
        self.n = self.cfg.dim_x
        self._Qc = q_cont(self.cfg)
        self._gate3 = float(chi2.ppf(self.cfg.gate_prob, 3))
        self.size = 0
        cap = max(1, int(capacity))
        n = self.n
        self.x = np.zeros((cap, n))
        self.P = np.broadcast_to(np.eye(n), (cap, n, n)).copy()
        self.t = np.full(cap, np.nan)            # nan: no event yet
        self.initialised = np.zeros(cap, dtype=bool)
        self.ever_init = np.zeros(cap, dtype=bool)
        self.gated_run = np.zeros(cap, dtype=np.int64)
        self.last_accept_t = np.full(cap, -np.inf)
        self.last_u = np.zeros((cap, 3))
        self.last_ut = np.zeros((cap, 3))
        self.y = np.zeros((cap, 3))
        self.S = np.zeros((cap, 3, 3))
        self.pending: list[list] = []
        self.counters: list[dict[str, int]] = []
        self.stats: list[dict[str, int]] = []
        self.rejections: list[list[Rejection]] = []

    @staticmethod
    def supports(cfg: EstimatorConfig) -> bool:
        """Whether a tuning is one the batch implements (cv model, 7 states)."""
        return (cfg.target_model == "cv" and not cfg.gyro_enabled and not cfg.pose_bias
                and cfg.dim_x == 7)

    # ------------------------------------------------------------------ tracks
    def add(self) -> int:
        """A new track (its row index), as a freshly built ``RelativeEKF``."""
        i = self.size
        if i == len(self.t):
            self._grow(2 * len(self.t))
        self.size += 1
        self.pending.append([])
        self.counters.append({"accepted": 0, "gated": 0, "reinit": 0})
        self.stats.append({"init": 0, "lost": 0, "replays": 0, "gyro_accepted": 0,
                           "gyro_gated": 0, "second_candidate": 0})
        self.rejections.append([])
        return i

    def _grow(self, cap: int) -> None:
        n, old = self.n, len(self.t)

        def ext(a, fill):
            b = np.empty((cap,) + a.shape[1:], dtype=a.dtype)
            b[:old] = a
            b[old:] = fill
            return b

        self.x = ext(self.x, 0.0)
        self.P = ext(self.P, np.eye(n))
        self.t = ext(self.t, np.nan)
        self.initialised = ext(self.initialised, False)
        self.ever_init = ext(self.ever_init, False)
        self.gated_run = ext(self.gated_run, 0)
        self.last_accept_t = ext(self.last_accept_t, -np.inf)
        self.last_u = ext(self.last_u, 0.0)
        self.last_ut = ext(self.last_ut, 0.0)
        self.y = ext(self.y, 0.0)
        self.S = ext(self.S, 0.0)

    def track(self, i: int) -> BatchTrack:
        """The view of row ``i``."""
        return BatchTrack(self, i)

    def new_track(self) -> BatchTrack:
        """:meth:`add` and its view."""
        return BatchTrack(self, self.add())

    # ------------------------------------------------------------------ prediction
    def predict_thrust(self, rows: Sequence[int], t: float | np.ndarray,
                       thrust: np.ndarray) -> None:
        """``RelativeEKF.predict_thrust`` of each row: thrusts (K, m) [N] of the rows'
        observers, held over (row time, t]."""
        u = observer_accel_from_thrust(self.plant, np.asarray(thrust, dtype=np.float64))
        self.predict_to(rows, t, u)

    def predict_to(self, rows: Sequence[int], t: float | np.ndarray,
                   observer_accel: np.ndarray) -> None:
        """``RelativeEKF.predict_to`` of each row (observer inputs (K, 3), the target's
        kept)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if rows.size == 0:
            return
        u = np.asarray(observer_accel, dtype=np.float64).reshape(rows.size, 3)
        if not np.all(np.isfinite(u)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(u), axis=1))[0])
            _vec3(u[bad], "observer_accel")
        tt = np.broadcast_to(np.asarray(t, dtype=np.float64), rows.shape).copy()
        old = self.t[rows]
        late = np.isfinite(old) & (tt < old - EPS_T)
        if late.any():
            r = int(np.flatnonzero(late)[0])
            raise ValueError(f"predict_to: t={tt[r]} is before the filter time {old[r]}")
        self._propagate(rows, tt, u, self.last_ut[rows])
        self.last_u[rows] = u

    def _propagate(self, rows: np.ndarray, t: np.ndarray, u: np.ndarray, ut: np.ndarray
                   ) -> None:
        """``RelativeEKF._propagate`` of each row to its time t (rows unique)."""
        old = self.t[rows]
        first = np.isnan(old)
        self.t[rows[first]] = t[first]
        rest = ~first
        T = np.where(rest, t - np.where(first, 0.0, old), 0.0)
        tiny = rest & (T <= EPS_T)
        if tiny.any():
            self.t[rows[tiny]] = np.maximum(old[tiny], t[tiny])
        go = rest & ~tiny
        if not go.any():
            return
        r_go = rows[go]
        move = self.initialised[r_go]
        if move.any():
            rm = r_go[move]
            Tm = T[go][move]
            nsub = np.maximum(1, np.ceil(Tm / self.cfg.max_dt_s - 1e-9)).astype(np.int64)
            h = Tm / nsub
            um, utm = u[go][move], ut[go][move]
            if self.compiled:       # compiled sub-steps; rows that need expm finish below
                from tpods_vision.estimation._batch_kernels import propagate_rows

                done = np.zeros(len(rm), dtype=np.int64)
                propagate_rows(self.x, self.P, rm, np.ascontiguousarray(um, dtype=np.float64),
                               np.ascontiguousarray(utm, dtype=np.float64), h, nsub, self._Qc,
                               done)
                left = done < nsub
                rm, h, um, utm, nsub = rm[left], h[left], um[left], utm[left], \
                    (nsub - done)[left]
            for j in range(int(nsub.max()) if len(nsub) else 0):
                act = nsub > j
                ra = rm[act]
                x0 = self.x[ra]
                xn, F, A0 = rk4_step_batch(x0, um[act], utm[act], h[act])
                xn[:, IDX_PSI] = wrap_angle(xn[:, IDX_PSI])
                Q = van_loan_batch(A0, self._Qc, h[act])
                P = self.P[ra]
                self.P[ra] = (F @ P) @ np.swapaxes(F, 1, 2) + Q
                self.x[ra] = xn
        self.t[r_go] = t[go]
        self._check_loss(r_go)

    def _check_loss(self, rows: np.ndarray) -> None:
        lost = self.initialised[rows] & (self.t[rows] - self.last_accept_t[rows]
                                         > self.cfg.loss_timeout_s)
        for r in rows[lost]:
            self._lose(int(r))

    def _lose(self, r: int) -> None:
        self.initialised[r] = False
        self.pending[r] = []
        self.gated_run[r] = 0
        self.stats[r]["lost"] += 1

    # ------------------------------------------------------------------ updates
    def update(self, items: Sequence[tuple[int, PoseMeasurement]]) -> list[UpdateResult]:
        """``RelativeEKF.update`` of each (row, measurement), in order (a row given
        several measurements takes them one after another); their results."""
        out: list[UpdateResult | None] = [None] * len(items)
        todo = list(range(len(items)))
        while todo:                      # rounds in which each row appears once
            seen: set[int] = set()
            now, later = [], []
            for k in todo:
                r = int(items[k][0])
                (later if r in seen else now).append(k)
                seen.add(r)
            self._update_round([items[k] for k in now], [out, now])
            todo = later
        return out   # type: ignore[return-value]

    def _to_capture(self, rows: np.ndarray, tm: np.ndarray) -> None:
        """Rows (unique) predicted to their measurements' capture times tm (the last
        inputs held; a capture before a row's time is refused: no replay), then the
        loss check."""
        old = self.t[rows]
        late = np.isfinite(old) & (tm < old - EPS_T)
        if late.any():
            k = int(np.flatnonzero(late)[0])
            raise ValueError(f"BatchRelativeEKF.update: measurement at t={tm[k]} is before "
                             f"the track's time {old[k]} (no replay in the batch filter)")
        ahead = ~np.isfinite(old) | (tm > old + EPS_T)
        if ahead.any():                  # predict to the capture time, last input held
            ra = rows[ahead]
            self._propagate(ra, tm[ahead], self.last_u[ra], self.last_ut[ra])
        self._check_loss(rows)

    def _update_round(self, items, sink) -> None:
        out, where = sink
        rows = np.array([int(r) for r, _ in items], dtype=np.int64)
        self._to_capture(rows, np.array([float(m.t) for _, m in items]))
        upd: list[tuple[int, int, PoseMeasurement, list]] = []
        for j, (r, m) in enumerate(items):
            r = int(r)
            if not m.candidates:
                self.rejections[r].append(Rejection(m.t, m.kind, math.nan,
                                                    Reason.NO_CANDIDATES))
                out[where[j]] = UpdateResult(False, math.nan, Reason.NO_CANDIDATES)
                continue
            if not self.initialised[r]:
                cands = [(np.asarray(c.planar, dtype=np.float64).reshape(3), _cov3(c.cov3))
                         for c in m.candidates]
                out[where[j]] = self._try_init(r, float(m.t), cands)
                continue
            upd.append((j, r, m, None))
        if upd:
            self._update_pose(upd, out, where)

    def _update_pose(self, upd, out, where) -> None:
        K = len(upd)
        rows = np.array([u[1] for u in upd], dtype=np.int64)
        counts = [len(u[2].candidates) for u in upd]
        nc = max(counts)
        flat = [c for u in upd for c in u[2].candidates]
        zf = np.array([np.asarray(c.planar, dtype=np.float64).reshape(3) for c in flat])
        try:
            Rf = np.array([np.asarray(c.cov3, dtype=np.float64) for c in flat])
        except ValueError:
            Rf = None
        if Rf is None or Rf.shape != (len(flat), 3, 3) or not np.all(np.isfinite(Rf)):
            for c in flat:                  # the per-track filter's error
                _cov3(c.cov3)
        Rf = 0.5 * (Rf + np.swapaxes(Rf, 1, 2))
        a_of = np.repeat(np.arange(K), counts)
        c_of = np.concatenate([np.arange(k) for k in counts])
        Z = np.zeros((K, nc, 3))
        R = np.broadcast_to(np.eye(3), (K, nc, 3, 3)).copy()
        have = np.zeros((K, nc), dtype=bool)
        Z[a_of, c_of], R[a_of, c_of], have[a_of, c_of] = zf, Rf, True
        ms = [u[2] for u in upd]
        acc, d2b, best = self._update_pose_arrays(rows, Z, R, have,
                                                  [m.t for m in ms], [m.kind for m in ms])
        for a in range(K):
            j = upd[a][0]
            out[where[j]] = UpdateResult(True, float(d2b[a]), Reason.OK, int(best[a])) \
                if acc[a] else UpdateResult(False, float(d2b[a]), Reason.GATED, int(best[a]))

    def _update_pose_arrays(self, rows: np.ndarray, Z: np.ndarray, R: np.ndarray,
                            have: np.ndarray, t_meas: Sequence[float], kinds: Sequence[str]
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pose update of initialised rows (unique) with candidates Z (K, nc, 3),
        symmetric covariances R (K, nc, 3, 3), ``have`` (K, nc) marking the real ones;
        the counters, rejections and gated runs. Returns accepted (K,), the chosen
        candidate's distance d2 (K,) and its index (K,)."""
        K, nc = have.shape
        if self.compiled:
            res = self._update_pose_compiled(rows, Z, R, have)
            if res is not None:
                acc, d2b, best = res
                return self._update_records(rows, acc, d2b, best, t_meas, kinds)
        x = self.x[rows]
        P = self.P[rows]
        hx = x[:, :3]
        HPH = P[:, :3, :3]
        y = Z - hx[:, None, :]
        y[..., 2] = wrap_angle(y[..., 2])
        S = HPH[:, None] + R
        sol = np.linalg.solve(S, y[..., None])
        d2 = (y[..., None, :] @ sol)[..., 0, 0]
        d2 = np.where(have, d2, np.inf)
        best = np.zeros(K, dtype=np.int64)
        for c in range(1, nc):           # the first of equal distances wins
            best = np.where(d2[np.arange(K), c] < d2[np.arange(K), best], c, best)
        d2b = d2[np.arange(K), best]
        gated = d2b > self._gate3
        ok = np.flatnonzero(~gated)
        if ok.size == 0:
            return self._update_records(rows, ~gated, d2b, best, t_meas, kinds)
        ro = rows[ok]
        z = Z[ok, best[ok]]
        Rk = R[ok, best[ok]]
        x, P = x[ok], P[ok]
        n = self.n
        PHT = P[:, :, :3]
        Sk = PHT[:, :3, :] + Rk
        SI = np.linalg.inv(Sk)
        Kg = PHT @ SI
        yk = z - x[:, :3]
        yk[:, 2] = wrap_angle(yk[:, 2])
        x = x + (Kg @ yk[:, :, None])[:, :, 0]
        I_KH = np.broadcast_to(np.eye(n), P.shape).copy()
        I_KH[:, :, :3] -= Kg
        P = (I_KH @ P) @ np.swapaxes(I_KH, 1, 2) + (Kg @ Rk) @ np.swapaxes(Kg, 1, 2)
        x[:, IDX_PSI] = wrap_angle(x[:, IDX_PSI])
        self.x[ro] = x
        self.P[ro] = 0.5 * (P + np.swapaxes(P, 1, 2))
        self.y[ro] = yk
        self.S[ro] = Sk
        return self._update_records(rows, ~gated, d2b, best, t_meas, kinds)

    def _update_records(self, rows, acc, d2b, best, t_meas, kinds):
        """Counters, rejections, gated runs and acceptance times of a pose update
        (accepted ``acc``, distances ``d2b``, chosen candidates ``best``), in row order
        as the update computed them; returns (acc, d2b, best)."""
        for a in np.flatnonzero(~acc):
            r = int(rows[a])
            self.counters[r]["gated"] += 1
            self.rejections[r].append(Rejection(t_meas[a], kinds[a], float(d2b[a]),
                                                Reason.GATED))
            if kinds[a] != "single":
                self.gated_run[r] += 1
                if self.gated_run[r] >= self.cfg.max_gated_run:
                    self._lose(r)
        for a in np.flatnonzero(acc):
            r = int(rows[a])
            if kinds[a] != "single":
                self.gated_run[r] = 0
            self.counters[r]["accepted"] += 1
            if best[a] > 0:
                self.stats[r]["second_candidate"] += 1
            self.last_accept_t[r] = self.t[r]
        return acc, d2b, best

    def _update_pose_compiled(self, rows, Z, R, have):
        """The numbers of the pose update compiled (``_batch_kernels.pose_update_rows``,
        equal to numpy to rounding); None (the numpy path) when a row's 3 x 3 system is
        singular (then nothing has changed)."""
        from tpods_vision.estimation._batch_kernels import pose_update_rows

        K = len(rows)
        d2b, best, acc = np.empty(K), np.empty(K, dtype=np.int64), np.empty(K, dtype=np.bool_)
        x0, P0, y0, S0 = (a[rows].copy() for a in (self.x, self.P, self.y, self.S))
        pose_update_rows(self.x, self.P, self.y, self.S, np.ascontiguousarray(rows),
                         np.ascontiguousarray(Z), np.ascontiguousarray(R),
                         np.ascontiguousarray(have), float(self._gate3), d2b, best, acc)
        if np.any(best < 0):                 # singular: undo, numpy decides
            self.x[rows], self.P[rows], self.y[rows], self.S[rows] = x0, P0, y0, S0
            return None
        return acc, d2b, best

    def update_block(self, rows: Sequence[int], block: PoseBlock) -> np.ndarray:
        """``update`` of each (row, measurement) of a :class:`PoseBlock` (rows unique:
        one round) without the measurement objects: the same operations on the same
        arrays as ``update([(row, m) for row, m in zip(rows, block.measurements())])``
        (the same bits; tests/test_estimation_block.py). Returns accepted (K,) (an
        update or an initialisation)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        K = len(rows)
        acc = np.zeros(K, dtype=bool)
        if K == 0:
            return acc
        if len(np.unique(rows)) != K:
            raise ValueError("BatchRelativeEKF.update_block: rows must be unique")
        if not (np.all(np.isfinite(block.planar[block.count > 0, 0]))
                and np.all(np.isfinite(block.cov3[block.count > 0, 0]))
                and np.all(np.isfinite(block.planar[block.count > 1, 1]))
                and np.all(np.isfinite(block.cov3[block.count > 1, 1]))):
            raise ValueError("PoseCandidate.cov3 / planar of a PoseBlock must be finite")
        tb = float(block.t)
        self._to_capture(rows, np.full(K, tb))
        count = np.asarray(block.count, dtype=np.int64)
        none = count == 0
        for a in np.flatnonzero(none):
            self.rejections[int(rows[a])].append(Rejection(tb, "single", math.nan,
                                                           Reason.NO_CANDIDATES))
        init = self.initialised[rows]
        for a in np.flatnonzero(~none & ~init):
            cands = [(np.asarray(block.planar[a, j], dtype=np.float64).reshape(3),
                      _cov3(block.cov3[a, j])) for j in range(int(count[a]))]
            acc[a] = self._try_init(int(rows[a]), tb, cands).accepted
        up = np.flatnonzero(~none & init)
        if up.size:
            cnt = count[up]
            nc = int(cnt.max())
            have = np.arange(nc)[None, :] < cnt[:, None]
            Z = np.zeros((up.size, nc, 3))
            R = np.broadcast_to(np.eye(3), (up.size, nc, 3, 3)).copy()
            Rf = block.cov3[up, :nc][have]
            Z[have] = block.planar[up, :nc][have]
            R[have] = 0.5 * (Rf + np.swapaxes(Rf, 1, 2))
            a_up, _, _ = self._update_pose_arrays(rows[up], Z, R, have, [tb] * up.size,
                                                  ["single"] * up.size)
            acc[up] = a_up
        return acc

    def _try_init(self, r: int, t_meas: float, cands) -> UpdateResult:
        """``TrackManager._try_init`` of row r (cv model without gyro / bias states) with
        a measurement captured at ``t_meas``."""
        cfg = self.cfg
        entry = (t_meas, [(z.copy(), R.copy()) for z, R in cands])
        if cfg.init_confirm <= 1:
            chosen: tuple[float, int] | None = (0.0, 0)
        else:
            chosen = None
            pend = self.pending[r]
            if pend:
                t_p, prev = pend[-1]
                dt = abs(t_meas - t_p)
                allow = np.diag([(cfg.init_max_speed_mps * dt) ** 2] * 2
                                + [(cfg.init_max_rate_radps * dt) ** 2])
                best_key = (math.inf, math.inf)
                for i, (z, R) in enumerate(cands):
                    for jp, (zp, Rp) in enumerate(prev):
                        y = np.asarray(z, dtype=np.float64) - np.asarray(zp, dtype=np.float64)
                        y[2] = wrap_angle(y[2])
                        d2 = float(y @ np.linalg.solve(R + Rp + allow, y))
                        key = (i + jp, d2)
                        if d2 <= self._gate3 and key < best_key:
                            chosen, best_key = (d2, i), key
            if chosen is None:
                self.pending[r] = [entry]
                return UpdateResult(False, math.nan, Reason.INIT_PENDING)
            self.pending[r].append((t_meas, [cands[chosen[1]]]))
            if len(self.pending[r]) < cfg.init_confirm:
                return UpdateResult(False, math.nan, Reason.INIT_PENDING)
        z, R = cands[chosen[1]]
        x0, P0 = initial_state(cfg, z, R)
        self.x[r] = x0
        self.P[r] = P0
        if self.ever_init[r]:
            self.counters[r]["reinit"] += 1
        self.stats[r]["init"] += 1
        self.ever_init[r] = True
        self.initialised[r] = True
        self.pending[r] = []
        self.last_accept_t[r] = self.t[r]
        return UpdateResult(True, math.nan, Reason.INIT, chosen[1])


class BatchTrack:
    """One row of a :class:`BatchRelativeEKF` with ``RelativeEKF``'s accessors."""

    __slots__ = ("batch", "row")

    def __init__(self, batch: BatchRelativeEKF, row: int):
        self.batch, self.row = batch, int(row)

    @property
    def cfg(self) -> EstimatorConfig:
        return self.batch.cfg

    @property
    def initialised(self) -> bool:
        return bool(self.batch.initialised[self.row])

    @property
    def t(self) -> float | None:
        v = self.batch.t[self.row]
        return None if np.isnan(v) else float(v)

    @property
    def x(self) -> np.ndarray:
        return self.batch.x[self.row].copy()

    @property
    def P(self) -> np.ndarray:
        return self.batch.P[self.row].copy()

    @property
    def y(self) -> np.ndarray:
        return self.batch.y[self.row].copy()

    @property
    def S(self) -> np.ndarray:
        return self.batch.S[self.row].copy()

    @property
    def counters(self) -> dict[str, int]:
        return self.batch.counters[self.row]

    @property
    def stats(self) -> dict[str, int]:
        return self.batch.stats[self.row]

    @property
    def rejections(self) -> list[Rejection]:
        return self.batch.rejections[self.row]

    def relative_pose(self) -> np.ndarray:
        return self.batch.x[self.row, :3].copy()

    def relative_pose_cov(self) -> np.ndarray:
        return self.batch.P[self.row, :3, :3].copy()

    def predict_to(self, t: float, observer_accel: np.ndarray | None = None) -> None:
        u = self.batch.last_u[self.row] if observer_accel is None else \
            _vec3(observer_accel, "observer_accel")
        self.batch.predict_to([self.row], float(t), u[None])

    def predict_thrust(self, t: float, thrust: np.ndarray) -> None:
        self.batch.predict_thrust([self.row], float(t), np.asarray(thrust)[None])

    def update(self, meas: PoseMeasurement) -> UpdateResult:
        return self.batch.update([(self.row, meas)])[0]
