"""BatchRelativeEKF.update_block (a PoseBlock's arrays, no measurement objects) against
BatchRelativeEKF.update of the same measurements as objects: the same bits; and the
swarm's projection path with its array path (PoseBlock from the sensor to the batched
filter) against the same run through measurement objects."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_swarm_speed import _numbers

from tpods_vision.estimation.batch import BatchRelativeEKF, PoseBlock
from tpods_vision.estimation.config import EstimatorConfig
from tpods_vision.model.dynamics import Plant


def blocks(n_tracks=10, steps=40, seed=5):
    """Per 0.1 s step a predict of every track with random thrusts, then one block
    captured 0.03 s later: two candidates per row (the truth with noise and a second
    pose), some rows with one or none, some outliers (gated), some tracks silent for
    more than the loss timeout (lost, re-initialised)."""
    rng = np.random.default_rng(seed)
    truth = np.column_stack([rng.uniform(0.2, 0.8, n_tracks), rng.uniform(-0.3, 0.3, n_tracks),
                             rng.uniform(-3.0, 3.0, n_tracks)])
    ev = []
    for k in range(steps):
        t = 0.1 * k
        ev.append(("predict", t, rng.uniform(0.0, 0.025, size=(n_tracks, 4))))
        rows = [i for i in range(n_tracks) if not (10 <= k < 25 and i % 5 == 1)
                and not (k % 7 == 3 and i % 4 == 2)]
        K = len(rows)
        pl = np.zeros((K, 2, 3))
        cov = np.broadcast_to(np.eye(3), (K, 2, 3, 3)).copy()
        cnt = np.full(K, 2)
        for a, i in enumerate(rows):
            truth[i, :2] += rng.normal(0.0, 0.003, 2)
            truth[i, 2] = (truth[i, 2] + rng.normal(0.0, 0.01) + math.pi) % (2 * math.pi) \
                - math.pi
            z = truth[i] + rng.normal(0.0, 1.0, 3) * np.array([0.002, 0.002, 0.01])
            if rng.random() < 0.08:
                z[:2] += 0.3
            z2 = z + np.array([0.01, -0.02, 0.3])
            pl[a] = [z, z2] if rng.random() < 0.7 else [z2, z]
            A = rng.normal(size=(2, 3, 3)) * 1e-3
            cov[a] = A @ np.swapaxes(A, 1, 2) + np.diag([4e-6, 4e-6, 1e-4])
            cov[a, 1, 0, 1] += 1e-9                    # not quite symmetric: symmetrised
            if k == 6 and a == 0:
                cnt[a] = 0
            elif k % 9 == 4 and a == 1:
                cnt[a] = 1
        ev.append(("block", rows, PoseBlock(
            t + 0.03, np.zeros(K, dtype=np.intp), np.array(rows), pl, cov,
            rng.uniform(0.01, 0.2, (K, 2)), np.broadcast_to(np.eye(4), (K, 2, 4, 4)).copy(),
            np.broadcast_to(np.eye(6), (K, 2, 6, 6)).copy(), cnt,
            tuple(f"m0/+x{i}" for i in rows))))
    return ev


@pytest.mark.parametrize("init_confirm", [1, 2])
def test_update_block_same_bits_as_update_of_its_objects(init_confirm):
    cfg = EstimatorConfig(init_confirm=init_confirm)
    n = 10
    a, b = (BatchRelativeEKF(cfg, Plant(), capacity=2) for _ in range(2))
    for f in (a, b):
        for _ in range(n):
            f.add()
    accepted = 0
    for e in blocks(n):
        if e[0] == "predict":
            a.predict_thrust(range(n), e[1], e[2])
            b.predict_thrust(range(n), e[1], e[2])
            continue
        rows, blk = e[1], e[2]
        ra = a.update(list(zip(rows, blk.measurements(), strict=True)))
        rb = b.update_block(rows, blk)
        assert [r.accepted for r in ra] == rb.tolist()
        accepted += int(rb.sum())
        assert np.array_equal(a.x, b.x) and np.array_equal(a.P, b.P)
        assert np.array_equal(a.t, b.t, equal_nan=True)
        assert np.array_equal(a.initialised, b.initialised)
    assert a.counters == b.counters and a.stats == b.stats
    assert [[(r.t, r.kind, r.reason) for r in x] for x in a.rejections] == \
        [[(r.t, r.kind, r.reason) for r in x] for x in b.rejections]
    assert accepted > 150 and sum(c["gated"] for c in b.counters) > 5
    assert sum(s["lost"] for s in b.stats) >= 2


def test_update_block_refuses_repeated_rows_and_bad_numbers():
    f = BatchRelativeEKF(EstimatorConfig(), Plant())
    f.add()
    blk = next(e[2] for e in blocks(1) if e[0] == "block")
    two = blk.take(np.array([0, 0]))
    with pytest.raises(ValueError, match="unique"):
        f.update_block([0, 0], two)
    bad = PoseBlock(blk.t, blk.observer, blk.target, np.full_like(blk.planar, np.nan),
                    blk.cov3, blk.rms, blk.T_o_t, blk.cov6, blk.count, blk.camera)
    with pytest.raises(ValueError, match="finite"):
        f.update_block([0], bad)


def test_swarm_projection_array_path_same_bits_as_objects():
    """convoy-8 on the projection path: the sensor's PoseBlock through update_block
    against the same epochs through PoseMeasurement objects and update (both with the
    BLAS LM): the same summary, module states and track logs, bit for bit."""
    from tpods_vision.swarm.assemble import build_runner
    from tpods_vision.swarm.scenario import convoy_scenario
    from tpods_vision.vision.sensing.projection import ProjectionConfig, build_projection_swarm

    sc = convoy_scenario(8, mode="vision", duration_s=1.5, seed=4)
    outs, used = [], []
    cfg = ProjectionConfig(lm_loops=False)      # the objects' LM (BLAS kernel)
    for arrays in (False, True):
        r = build_runner(sc, sensor_factory=build_projection_swarm(sc, cfg))
        r.sensor._array_ok = arrays
        if not arrays:
            r.sensor.uses_prediction = True
        outs.append(r.run())
        used.append(r.sensor._array_ok)
    assert used == [False, True]
    skip = ("time", "rtf", "ms_per", "s_per")
    a, b = (dict(_numbers(o.summary)) for o in outs)
    assert a.keys() == b.keys() and len(outs[1].summary["tracks"]) >= 6
    assert all(a[k] == b[k] for k in a if not any(s in k for s in skip))
    assert np.array_equal(np.array([m.state for m in outs[0].modules]),
                          np.array([m.state for m in outs[1].modules]))
    for key, tr in outs[0].tracks.items():
        other = outs[1].tracks[key]
        assert tr.cameras == other.cameras and tr.max_gap_s == other.max_gap_s
        for ra, rb in zip(tr.rows, other.rows, strict=True):
            assert all(np.array_equal(x, y, equal_nan=True) for x, y in zip(ra, rb,
                                                                              strict=True))
