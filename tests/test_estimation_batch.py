"""The batched EKF (tpods_vision.estimation.batch) against the per-track filter
(RelativeEKF, run track by track) and its update against filterpy on one track."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from tpods_vision.estimation.batch import BatchRelativeEKF
from tpods_vision.estimation.config import EstimatorConfig
from tpods_vision.estimation.filter import RelativeEKF
from tpods_vision.estimation.model import _residual_col
from tpods_vision.model.dynamics import Plant
from tpods_vision.vision.measurement import PoseCandidate, PoseMeasurement


def meas(t, target, zs, sig=(0.002, 0.002, 0.01), kind="single"):
    R = np.diag(np.square(sig))
    cands = tuple(PoseCandidate(np.eye(4), np.eye(6), np.asarray(z, dtype=float), R, 0.1)
                  for z in zs)
    return PoseMeasurement(float(t), target, kind, cands, 1)


def scenario(n_tracks=12, steps=40, seed=3):
    """Events: per control step (0.1 s) a predict of every track with random thrusts,
    then measurements (two candidates, some outliers that get gated, some tracks
    silent for > loss_timeout so they are lost and re-initialised, some capture times
    after the track's time, an empty measurement)."""
    rng = np.random.default_rng(seed)
    truth = np.column_stack([rng.uniform(0.2, 0.8, n_tracks), rng.uniform(-0.3, 0.3, n_tracks),
                             rng.uniform(-3.0, 3.0, n_tracks)])
    ev = []
    for k in range(steps):
        t = 0.1 * k
        thr = rng.uniform(0.0, 0.025, size=(n_tracks, 4))
        ev.append(("predict", t, thr))
        items = []
        for i in range(n_tracks):
            if 10 <= k < 25 and i % 5 == 1:
                continue                              # silent: lost after 1 s
            if k % 7 == 3 and i % 4 == 2:
                continue
            truth[i, :2] += rng.normal(0.0, 0.003, 2)
            truth[i, 2] = (truth[i, 2] + rng.normal(0.0, 0.01) + math.pi) % (2 * math.pi) \
                - math.pi
            z = truth[i] + rng.normal(0.0, 1.0, 3) * np.array([0.002, 0.002, 0.01])
            if rng.random() < 0.08:
                z[:2] += 0.3                          # an outlier: gated
            z2 = z + np.array([0.01, -0.02, 0.3])
            order = [z, z2] if rng.random() < 0.7 else [z2, z]
            tm = t + (0.03 if i % 3 == 0 else 0.0)    # ahead of the track's time
            kind = "rig" if i % 2 else "single"
            items.append((i, meas(tm, i, order, kind=kind)))
        if k == 5:
            items.append((0, PoseMeasurement(t + 0.03, 0, "single", (), 0)))
            items.append((4, meas(t + 0.04, 4, [truth[4]])))   # a second one, same track
        ev.append(("meas", t, items))
    return ev


def run_both(cfg, ev, n_tracks):
    plant = Plant()
    ref = [RelativeEKF(cfg, plant) for _ in range(n_tracks)]
    batch = BatchRelativeEKF(cfg, plant, capacity=2)
    views = [batch.new_track() for _ in range(n_tracks)]
    res_ref, res_b, worst = [], [], 0.0
    for e in ev:
        if e[0] == "predict":
            for i, f in enumerate(ref):
                f.predict_thrust(e[1], e[2][i])
            batch.predict_thrust(range(n_tracks), e[1], e[2])
        else:
            items = e[2]
            res_ref += [(i, ref[i].update(m)) for i, m in items]
            res_b += list(zip([i for i, _ in items], batch.update(items), strict=True))
        for i, f in enumerate(ref):
            assert views[i].initialised == f.initialised
            if f.initialised:
                worst = max(worst, float(np.max(np.abs(views[i].x - f.x))),
                            float(np.max(np.abs(views[i].P - f.P))))
    return ref, views, res_ref, res_b, worst


def test_batch_equals_per_track_filter():
    cfg = EstimatorConfig(q_target_accel=1e-5, q_target_alpha=1e-4)
    n = 12
    ev = scenario(n)
    ref, views, res_ref, res_b, worst = run_both(cfg, ev, n)
    assert worst < 1e-12
    assert len(res_ref) == len(res_b)
    for (i, a), (j, b) in zip(res_ref, res_b, strict=True):
        assert i == j
        assert (a.accepted, a.reason, a.candidate) == (b.accepted, b.reason, b.candidate)
        assert (math.isnan(a.nis) and math.isnan(b.nis)) or abs(a.nis - b.nis) < 1e-9
    for f, v in zip(ref, views, strict=True):
        assert v.counters == f.counters
        assert v.stats == f.stats
        assert v.t == pytest.approx(f.t, abs=0)
        assert [(r.t, r.reason) for r in v.rejections] == [(r.t, r.reason)
                                                           for r in f.rejections]
    # the scenario exercised what it is meant to
    tot = {k: sum(f.stats[k] for f in ref) for k in ("init", "lost", "second_candidate")}
    gated = sum(f.counters["gated"] for f in ref)
    assert tot["lost"] >= 2 and tot["init"] > n and tot["second_candidate"] > 0 and gated > 0
    assert any(r.reason == "no_candidates" for _, r in res_ref)


def test_long_substep_uses_expm_and_init_confirm_one():
    """A 1 s gap with max_dt_s = 1 (||M|| > 0.5: scipy's expm) and init_confirm = 1."""
    cfg = EstimatorConfig(max_dt_s=1.0, init_confirm=1, q_target_accel=1e-2,
                          q_target_alpha=1.0, loss_timeout_s=5.0)
    plant = Plant()
    f, b = RelativeEKF(cfg, plant), BatchRelativeEKF(cfg, plant)
    v = b.new_track()
    for t in (0.0, 1.0, 2.0):
        m = meas(t, 0, [[0.5 + 0.01 * t, 0.1, 0.2]])
        f.predict_thrust(t, np.full(4, 0.02))
        v.predict_thrust(t, np.full(4, 0.02))
        assert f.update(m).reason == v.update(m).reason
    np.testing.assert_allclose(v.P, f.P, rtol=0, atol=1e-12)
    np.testing.assert_allclose(v.x, f.x, rtol=0, atol=1e-12)


def test_update_against_filterpy():
    """One Joseph-form update against filterpy's ExtendedKalmanFilter.update."""
    cfg = EstimatorConfig(init_confirm=1)
    b = BatchRelativeEKF(cfg, Plant())
    v = b.new_track()
    v.update(meas(0.0, 0, [[0.5, 0.1, 3.1]]))
    rng = np.random.default_rng(0)
    A = rng.normal(size=(7, 7)) * 0.01
    b.P[0] = b.P[0] + A @ A.T
    b.x[0, 3:] = [0.01, -0.02, 0.03, 0.0]
    x0, P0 = v.x, v.P
    z = np.array([0.503, 0.098, -3.13])          # across the yaw wrap
    R = np.diag([4e-6, 4e-6, 1e-4])
    res = v.update(PoseMeasurement(0.0, 0, "single",
                                   (PoseCandidate(np.eye(4), np.eye(6), z, R, 0.1),), 1))
    assert res.accepted
    kf = ExtendedKalmanFilter(dim_x=7, dim_z=3)
    kf.x, kf.P = x0.reshape(-1, 1), P0.copy()
    H = np.zeros((3, 7))
    H[:, :3] = np.eye(3)
    kf.update(z.reshape(3, 1), lambda _x: H, lambda x: H @ x, R=R, residual=_residual_col)
    xr = kf.x[:, 0].copy()
    xr[2] = (xr[2] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(v.x, xr, rtol=0, atol=1e-14)
    np.testing.assert_allclose(v.P, 0.5 * (kf.P + kf.P.T), rtol=0, atol=1e-15)
    np.testing.assert_allclose(v.y, kf.y[:, 0], rtol=0, atol=1e-15)


def test_refuses_what_it_does_not_model_and_late_measurements():
    with pytest.raises(ValueError, match="cv target model"):
        BatchRelativeEKF(EstimatorConfig(target_model="singer"))
    with pytest.raises(ValueError, match="cv target model"):
        BatchRelativeEKF(EstimatorConfig(gyro_enabled=True))
    b = BatchRelativeEKF(EstimatorConfig())
    v = b.new_track()
    v.predict_thrust(1.0, np.zeros(4))
    with pytest.raises(ValueError, match="before the track's time"):
        v.update(meas(0.5, 0, [[0.5, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="before the filter time"):
        v.predict_thrust(0.5, np.zeros(4))
    with pytest.raises(ValueError, match="observer_accel"):
        b.predict_to([0], 2.0, np.array([[np.nan, 0.0, 0.0]]))


def test_van_loan_batch_equals_van_loan():
    """The term-by-term series against model.van_loan's block exponential, over the
    Taylor range (several term counts) and the expm range."""
    from tpods_vision.estimation.batch import jac_cont_batch, van_loan_batch
    from tpods_vision.estimation.model import jac_cont, q_cont, van_loan

    cfg = EstimatorConfig(q_target_accel=1e-5, q_target_alpha=1e-4)
    rng = np.random.default_rng(9)
    x = rng.normal(size=(30, 7)) * [0.5, 0.5, 2, 0.05, 0.05, 0.5, 0.5]
    u = rng.normal(size=(30, 3)) * 0.01
    ut = np.zeros((30, 3))
    h = np.concatenate([np.full(10, 0.05), np.full(10, 1e-4), np.full(10, 0.9)])
    x[20:, 5] = 3.0                                    # ||M|| > 0.5: expm rows
    A = jac_cont_batch(x, u, ut)
    Qc = q_cont(cfg)
    got = van_loan_batch(A, Qc, h)
    for r in range(30):
        np.testing.assert_array_equal(A[r], jac_cont(x[r], u[r], ut[r]))
        ref = van_loan(A[r], Qc, h[r])
        np.testing.assert_allclose(got[r], ref, rtol=1e-12, atol=1e-14 * np.abs(ref).max())


def test_bad_candidate_covariance_is_the_per_track_error():
    b = BatchRelativeEKF(EstimatorConfig(init_confirm=1))
    v = b.new_track()
    v.update(meas(0.0, 0, [[0.5, 0.0, 0.0]]))
    bad = PoseMeasurement(0.1, 0, "single", (PoseCandidate(
        np.eye(4), np.eye(6), np.array([0.5, 0.0, 0.0]), np.full((3, 3), np.nan), 0.1),), 1)
    with pytest.raises(ValueError, match="cov3 must be a finite"):
        v.update(bad)
    bad2 = PoseMeasurement(0.1, 0, "single", (PoseCandidate(
        np.eye(4), np.eye(6), np.array([0.5, 0.0, 0.0]), np.eye(2), 0.1),), 1)
    with pytest.raises(ValueError, match="cov3 must be a finite"):
        v.update(bad2)
