"""The pipelined vision loop (detection of an epoch on a worker thread while the next
epoch is rendered) gives the same bits as the sequential loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tpods_vision.closedloop.assemble import build_runner, resolve_scenario
from tpods_vision.closedloop.state import Hooks


def _short(name: str, duration: float, **kw):
    sc = resolve_scenario(name)
    return dataclasses.replace(sc, duration_s=duration,
                               sensing=dataclasses.replace(sc.sensing, mode="vision"), **kw)


def _run(sc, pipeline: bool, hooks: Hooks | None = None):
    runner = build_runner(sc, progress=False, hooks=hooks)
    runner.pipeline = pipeline
    out = runner.run()
    return runner, out


def _assert_same(a, b):
    ca, cb = a.log.columns(), b.log.columns()
    assert list(ca) == list(cb)
    for k in ca:      # bit-identical, NaN before the track exists
        np.testing.assert_array_equal(ca[k], cb[k], err_msg=k)
    skip = ("wall_time_s", "rtf", "ms_per_step")
    assert {k: v for k, v in a.summary.items() if k not in skip} == \
        {k: v for k, v in b.summary.items() if k not in skip}
    assert [s.t for s in a.snapshots] == [s.t for s in b.snapshots]
    for sa, sb in zip(a.snapshots, b.snapshots, strict=True):
        assert sa.images.keys() == sb.images.keys()
        for cam in sa.images:
            np.testing.assert_array_equal(sa.images[cam], sb.images[cam])


@pytest.mark.parametrize("period_s", [0.1, 0.02])
def test_pipelined_vision_loop_is_bit_identical(period_s):
    """Same log (every column, every row's detections), summary and snapshots with
    and without the pipeline; at a 20 ms control period the controller steps between
    capture and due time write rows before the epoch is processed (their detections
    are filled in later) and the step after the due time waits for it."""
    sc = _short("static-0.5m", 1.0)
    sc = dataclasses.replace(sc, control=dataclasses.replace(sc.control, period_s=period_s))
    ra, a = _run(sc, pipeline=False)
    rb, b = _run(sc, pipeline=True)
    assert not ra._pipe and rb._pipe
    _assert_same(a, b)
    dets = [r.detections for r in b.log]
    assert sum(1 for d in dets if d) >= len(dets) - 1     # the filled-in rows too
    assert b.summary["detection_rate"] > 0.9
    assert rb._job is None and b.log[-1].detections       # the last epoch booked


def test_pipeline_off_with_stage_hooks():
    """Sense, deliver and control hooks see each stage's results as it happens: the
    runner does not pipeline then (and the run is the same bits)."""
    sc = _short("static-0.5m", 0.6)
    seen = []
    hooks = Hooks(sense=[lambda ls, meas: seen.append((ls.k, len(meas)))])
    r, a = _run(sc, pipeline=True, hooks=hooks)
    assert not r._pipe
    assert [k for k, _ in seen] == [0, 100, 200, 300, 400, 500, 600]
    _, b = _run(sc, pipeline=True)
    _assert_same(a, b)


def test_snapshots_keep_images_of_the_first_three_and_the_latest():
    """A long run's memory does not grow with its camera images: the first three
    snapshots (the frame plot's) and the latest keep theirs; the others keep their
    time and corners."""
    sc = _short("static-0.5m", 1.0)
    runner = build_runner(sc, progress=False)
    runner.snapshot_every = 2
    out = runner.run()
    snaps = out.snapshots
    assert [round(s.t, 6) for s in snaps] == [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    with_images = [i for i, s in enumerate(snaps) if s.images]
    assert with_images == [0, 1, 2, 5]
    assert all(len(s.images) == 4 and s.images.keys() == s.detections.keys()
               for s in snaps if s.images)
    assert all(s.detections for s in snaps)          # corners kept for every one


def test_pipelined_loop_with_the_gyro_is_bit_identical(tmp_path):
    """An advance hook that uses the filter (the profile's gyro, GyroFeed.update_gyro at
    every output sample) sees the epoch due by then in the pipelined loop too: the same
    bits as the sequential loop (before, the pipelined filter took the gyro samples
    between the due time and the next controller step without the epoch: other bits)."""
    from tpods_vision.resources import config_path

    src = config_path("sensing", "ideal.toml").read_text()
    body = src.split("[sensing.imu]")[0]          # the camera part, then the gyro on
    prof = tmp_path / "ideal-gyro.toml"
    prof.write_text(body + "\n[sensing.imu]\ngyro = true\n")
    sc = _short("static-0.5m", 1.0)
    sc = dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing, profile=str(prof)))
    ra, a = _run(sc, pipeline=False)
    rb, b = _run(sc, pipeline=True)
    assert not ra._pipe and rb._pipe
    assert any(type(h).__name__ == "GyroFeed" for h in rb.hooks.advance)
    _assert_same(a, b)


def test_pipelined_gyro_keeps_the_overlap():
    """With the gyro on (the shipped ideal profile), an epoch in process is waited for
    only where the filter's output is needed (the next capture or controller step), not
    at its due step: the gyro's filter calls meanwhile are queued (LoopState.use_filter)
    and made in the sequential order, so detection still overlaps the next epoch."""
    sc = _short("static-0.5m", 1.0)
    runner = build_runner(sc, progress=False)
    runner.pipeline = True
    waited = []
    resolve = runner._resolve

    def spy(ls):
        waited.append((ls.k, ls.schedule.every_control, ls.schedule.every_sense))
        resolve(ls)

    runner._resolve = spy
    runner.run()
    assert runner._pipe and any(type(h).__name__ == "GyroFeed" for h in runner.hooks.advance)
    assert waited and all(k % c == 0 or k % s == 0 for k, c, s in waited), waited
