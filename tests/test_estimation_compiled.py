"""BatchRelativeEKF(compiled=True) (estimation._batch_kernels.propagate_rows and
pose_update_rows) against
the numpy batch: the same events, equal to rounding; the expm sub-steps finished by
the numpy path."""

from __future__ import annotations

import numpy as np
from test_estimation_batch import scenario

from tpods_vision.estimation.batch import BatchRelativeEKF
from tpods_vision.estimation.config import EstimatorConfig
from tpods_vision.model.dynamics import Plant


def _run(cfg, ev, n, compiled):
    f = BatchRelativeEKF(cfg, Plant(), capacity=2, compiled=compiled)
    for _ in range(n):
        f.add()
    res = []
    for e in ev:
        if e[0] == "predict":
            f.predict_thrust(range(n), e[1], e[2])
        else:
            res += [r.accepted for r in f.update(e[2])]
    return f, res


def test_compiled_prediction_equals_numpy_to_rounding():
    cfg = EstimatorConfig(max_dt_s=0.03)           # several sub-steps per interval
    ev = scenario(12, 40, seed=8)
    a, ra = _run(cfg, ev, 12, False)
    b, rb = _run(cfg, ev, 12, True)
    assert ra == rb
    assert np.array_equal(a.initialised, b.initialised)
    assert a.counters == b.counters and a.stats == b.stats
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.P, a.P, rtol=1e-9, atol=1e-18)


def test_long_substep_finished_by_expm():
    """A sub-step with the block norm over 0.5 (a long max_dt_s and a fast spin): the
    kernel stops the row and the numpy path (expm) finishes it; equal to numpy."""
    cfg = EstimatorConfig(max_dt_s=1.0, init_confirm=1)
    out = []
    for compiled in (False, True):
        f = BatchRelativeEKF(cfg, Plant(), compiled=compiled)
        f.add()
        f.add()
        from tpods_vision.vision.measurement import PoseCandidate, PoseMeasurement

        R = np.diag([1e-6, 1e-6, 1e-4])
        for r in (0, 1):
            f.update([(r, PoseMeasurement(0.0, r, "single", (PoseCandidate(
                np.eye(4), np.eye(6), np.array([0.4, 0.1, 0.2]), R, 0.1),), 1))])
        f.x[1, 3:7] = [0.2, -0.1, 3.0, -2.0]          # fast rates: ||A|| h > 0.5
        f.predict_to([0, 1], 0.9, np.zeros((2, 3)))
        out.append((f.x.copy(), f.P.copy()))
    np.testing.assert_allclose(out[1][0][:2], out[0][0][:2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[1][1][:2], out[0][1][:2], rtol=1e-9, atol=1e-18)
