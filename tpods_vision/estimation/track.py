"""Track management of the EKF: candidate choice, (re)initialisation after loss and
loss of track.

* Candidate choice (:func:`nearest_candidate`): of an IPPE pair (or any candidate list)
  the one nearest to the prediction in Mahalanobis distance d^2 = y^T S^-1 y,
  S = H P H^T + R.
* Initialisation (:meth:`TrackManager._try_init`): ``init_confirm`` mutually consistent
  measurements, d^2 = r^T (R + R_prev + A)^-1 r <= chi2.ppf(gate_prob, 3) with the motion
  allowance A = diag((v_max dt)^2, (v_max dt)^2, (r_max dt)^2); pairs ranked by
  (sum of the candidates' ranks, d^2).
* Loss: ``loss_timeout_s`` without an accepted update, or ``max_gated_run`` gated
  unambiguous measurements in a row.

:class:`TrackManager` is a mixin of :class:`~tpods_vision.estimation.filter.RelativeEKF`
and works on its state (``_kf``, ``cfg``, ``initialised``, ``_pending``, counters).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from tpods_vision.estimation.config import (
    IDX_BG,
    IDX_PSI,
    IDX_RO,
    IDX_RT,
    IDX_VX,
    IDX_VY,
)
from tpods_vision.estimation.model import _residual
from tpods_vision.estimation.records import Reason, UpdateResult
from tpods_vision.model.dynamics import wrap_angle
from tpods_vision.vision.measurement import PoseMeasurement


def nearest_candidate(hx: np.ndarray, HPH: np.ndarray,
                      cands: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[float, int]:
    """(d^2, index) of the candidate (z, R) nearest to the prediction ``hx`` (3,).

    d^2 = y^T (H P H^T + R)^-1 y with the wrapped residual y = z - hx; the first of equal
    distances wins. ``cands`` must not be empty.
    """
    best = None
    for i, (z, R) in enumerate(cands):
        y = _residual(z, hx)
        S = HPH + R
        d2 = float(y @ np.linalg.solve(S, y))
        if best is None or d2 < best[0]:
            best = (d2, i)
    return best



def initial_state(cfg, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A track's first state and covariance from the pose measurement ``z`` (3,) with
    covariance ``R`` (3, 3): the pose is ``z`` (yaw wrapped), velocities, rates and any
    Singer acceleration or gyro bias zero; P is ``R`` on the pose, the configured prior
    stds on velocities and rates, the Singer acceleration's stationary prior; with pose-bias
    states, z = p + b + noise with b ~ N(0, Pb) gives P_pp = R + Pb, P_pb = -Pb, P_bb = Pb.
    The gyro bias's prior (which survives a loss of track) is the caller's."""
    n = cfg.dim_x
    x0 = np.zeros(n)
    x0[:3] = z
    x0[IDX_PSI] = wrap_angle(x0[IDX_PSI])
    P0 = np.zeros((n, n))
    P0[:3, :3] = R
    if cfg.pose_bias:
        ib = cfg.bias_index
        Pb = np.diag([cfg.pose_bias_std_m ** 2] * 2 + [cfg.pose_bias_std_rad ** 2])
        P0[:3, :3] += Pb
        P0[:3, ib:ib + 3] = P0[ib:ib + 3, :3] = -Pb
        P0[ib:ib + 3, ib:ib + 3] = Pb
    P0[IDX_VX, IDX_VX] = P0[IDX_VY, IDX_VY] = cfg.init_vel_std_mps ** 2
    P0[IDX_RO, IDX_RO] = P0[IDX_RT, IDX_RT] = cfg.init_rate_std_radps ** 2
    if cfg.singer:
        ia = cfg.accel_index
        P0[ia, ia] = P0[ia + 1, ia + 1] = cfg.singer_accel_std_mps2 ** 2
    return x0, P0

class TrackManager:
    """Loss and (re)initialisation of the track (mixin of ``RelativeEKF``)."""

    def _check_loss(self) -> None:
        if self.initialised and self.t - self._last_accept_t > self.cfg.loss_timeout_s:
            self._lose()

    def _lose(self) -> None:
        self.initialised = False
        self._pending = []
        self._gated_run = 0
        self.stats["lost"] += 1

    def _try_init(self, meas: PoseMeasurement,
                  cands: Sequence[tuple[np.ndarray, np.ndarray]]) -> UpdateResult:
        cfg = self.cfg
        entry = (meas.t, [(z.copy(), R.copy()) for z, R in cands])
        if cfg.init_confirm <= 1:
            chosen: tuple[float, int] | None = (0.0, 0)
        else:
            chosen = None
            if self._pending:
                # consistency of each candidate with the previous pending measurement:
                # d^2 = r^T (R + R_prev + A)^-1 r <= gate, A = allowance for motion over dt
                t_p, prev = self._pending[-1]
                dt = abs(meas.t - t_p)
                allow = np.diag([(cfg.init_max_speed_mps * dt) ** 2] * 2
                                + [(cfg.init_max_rate_radps * dt) ** 2])
                # pairs are ranked by (sum of candidate ranks, d^2): the pose stage's
                # best-reprojection candidates are preferred when they are consistent
                best_key = (math.inf, math.inf)
                for i, (z, R) in enumerate(cands):
                    for jp, (zp, Rp) in enumerate(prev):
                        y = _residual(z, zp)
                        d2 = float(y @ np.linalg.solve(R + Rp + allow, y))
                        key = (i + jp, d2)
                        if d2 <= self._gate3 and key < best_key:
                            chosen, best_key = (d2, i), key
            if chosen is None:
                self._pending = [entry]
                return UpdateResult(False, math.nan, Reason.INIT_PENDING)
            self._pending.append((meas.t, [cands[chosen[1]]]))
            if len(self._pending) < cfg.init_confirm:
                return UpdateResult(False, math.nan, Reason.INIT_PENDING)
        z, R = cands[chosen[1]]
        x0, P0 = initial_state(cfg, z, R)
        if cfg.gyro_enabled:
            # keep the bias estimate across a loss of track (it is not relative state)
            if self._ever_init:
                x0[IDX_BG] = self._kf.x[IDX_BG, 0]
                P0[IDX_BG, IDX_BG] = self._kf.P[IDX_BG, IDX_BG]
            else:
                P0[IDX_BG, IDX_BG] = cfg.gyro_bias_std_radps ** 2
        self._kf.x = x0.reshape(-1, 1)
        self._kf.P = P0
        if self._ever_init:
            self.counters["reinit"] += 1
        self.stats["init"] += 1
        self._ever_init = True
        self.initialised = True
        self._pending = []
        self._last_accept_t = self.t
        return UpdateResult(True, math.nan, Reason.INIT, chosen[1])
