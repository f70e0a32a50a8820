"""The run log held packed (closedloop.state.RunLog): rows read back are the rows
appended, bit for bit, in every field; rows whose detections are still to be filled
in stay records until finalised; a run's log is the same with packing off."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tpods_vision.closedloop.assemble import build_runner, resolve_scenario
from tpods_vision.closedloop.state import LogRow, RunLog

_ARRAYS = ("chaser", "target", "z_true", "z_est", "P", "innovation", "cmd", "thrust",
           "valve_frac", "valve")


def _row(rng: np.random.Generator, t: float, det: dict | None = None) -> LogRow:
    z_est = rng.standard_normal(7)
    if rng.random() < 0.3:
        z_est[:] = np.nan                      # before the track exists
    P = rng.standard_normal((7, 7))
    P[0, 0] = -0.0
    return LogRow(t=t, chaser=rng.standard_normal(6), target=rng.standard_normal(6),
                  z_true=rng.standard_normal(7), z_est=z_est, P=P,
                  innovation=np.array([np.nan, 1e-300, -np.inf]), nis=float(rng.random()),
                  cmd=rng.random(8), thrust=rng.random(8), valve_frac=rng.random(8),
                  valve=rng.random(8) < 0.5, goal_standoff_m=0.4,
                  goal_rel_psi=float(rng.standard_normal()),
                  detections={"m0/+x": int(rng.integers(0, 3)), "m0/-y": 0}
                  if det is None else det)


def _same_row(a: LogRow, b: LogRow) -> None:
    for f in dataclasses.fields(LogRow):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name in _ARRAYS:
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert x.tobytes() == y.tobytes(), f.name          # bits, NaN and -0 too
        elif isinstance(x, float):
            assert np.array([x]).tobytes() == np.array([y]).tobytes(), f.name
        else:
            assert x == y, f.name


def test_packed_rows_read_back_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    rows = [_row(rng, 0.1 * i) for i in range(700)]
    log = RunLog()
    for r in rows:
        log.append(r)
    assert log._n >= 500 and len(log._tail) < 2 * RunLog.BATCH     # packed indeed
    assert len(log) == 700 and bool(log)
    for a, b in zip(rows, log, strict=True):
        _same_row(a, b)
    _same_row(log[-1], rows[-1])
    _same_row(log[3], rows[3])
    _same_row(log[-700], rows[0])
    with pytest.raises(IndexError):
        log[700]
    ref = RunLog()                          # columns of the records, unpacked
    ref._loose = True
    for r in rows:
        ref.append(r)
    assert ref._n == 0
    ca, cb = log.columns(), ref.columns()
    assert list(ca) == list(cb)
    for k in ca:
        assert ca[k].dtype == cb[k].dtype and ca[k].tobytes() == cb[k].tobytes(), k


def test_pending_rows_wait_for_their_detections() -> None:
    """Rows appended with final=False keep their (later filled) dict until finalise."""
    rng = np.random.default_rng(6)
    log = RunLog()
    filled: list[dict] = []
    for i in range(400):
        if i % 3 == 0:                  # the epoch booked: its rows filled, then final
            for d in filled:
                d.update({"m0/+x": 2})
            log.finalise()
            filled = []
        pending = i % 3 != 0
        det: dict = {} if pending else {"m0/+x": 1}
        if pending:
            filled.append(det)
        log.append(_row(rng, 0.02 * i, det), final=not pending)
        if pending:         # it and the rows after it are not packed meanwhile
            assert log._final < len(log._tail)
    for d in filled:
        d.update({"m0/+x": 2})
    log.finalise()
    got = [r.detections for r in log]
    assert got == [{"m0/+x": 1} if i % 3 == 0 else {"m0/+x": 2} for i in range(400)]
    assert log._n > 0


def test_rows_of_another_shape_stay_records() -> None:
    rng = np.random.default_rng(7)
    rows = [_row(rng, float(i)) for i in range(200)]
    rows[10] = dataclasses.replace(rows[10], cmd=np.zeros(3))
    log = RunLog(rows)
    assert log._n == 0 and log._loose
    for a, b in zip(rows, log, strict=True):
        _same_row(a, b)


def test_closed_loop_log_same_with_packing_off(monkeypatch) -> None:
    """A pipelined vision run at a 20 ms control period (rows written while an epoch
    is in process) logs the same columns with the log packed as with records."""
    sc = resolve_scenario("static-0.5m")
    sc = dataclasses.replace(sc, duration_s=3.0,
                             sensing=dataclasses.replace(sc.sensing, mode="vision"),
                             control=dataclasses.replace(sc.control, period_s=0.02))
    a = build_runner(sc, progress=False).run()
    assert a.log._n > 0
    monkeypatch.setattr(RunLog, "BATCH", 10**9)      # never packed
    b = build_runner(sc, progress=False).run()
    assert b.log._n == 0
    ca, cb = a.log.columns(), b.log.columns()
    assert list(ca) == list(cb)
    for k in ca:
        assert ca[k].tobytes() == cb[k].tobytes(), k
    assert sum(1 for r in a.log if r.detections) >= len(a.log) - 1
