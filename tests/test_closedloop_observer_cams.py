"""VisionSensor.observer_cameras_only: after the first epoch the renderer draws only the
chaser's cameras (the ones the loop processes); the run is the same bits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tpods_vision.closedloop.assemble import build_runner, resolve_scenario
from tpods_vision.closedloop.vision import VisionSensor, _subset_names
from tpods_vision.vision.frames import FrameSet


def _assert_same(a, b):
    ca, cb = a.log.columns(), b.log.columns()
    assert list(ca) == list(cb)
    for k in ca:      # bit-identical, NaN before the track exists
        np.testing.assert_array_equal(ca[k], cb[k], err_msg=k)
    skip = ("wall_time_s", "rtf", "ms_per_step")
    assert {k: v for k, v in a.summary.items() if k not in skip} == \
        {k: v for k, v in b.summary.items() if k not in skip}
    for sa, sb in zip(a.snapshots, b.snapshots, strict=True):
        assert sa.t == sb.t and sa.images.keys() == sb.images.keys()
        for cam in sa.images:
            np.testing.assert_array_equal(sa.images[cam], sb.images[cam])


def _run(sc, only: bool, pipeline: bool = True):
    saved = VisionSensor.observer_cameras_only
    VisionSensor.observer_cameras_only = only
    try:
        runner = build_runner(sc, progress=False)
        runner.pipeline = pipeline
        out = runner.run()
        return runner, out
    finally:
        VisionSensor.observer_cameras_only = saved


@pytest.mark.parametrize("name", ["static-0.5m", "sine"])
def test_observer_cameras_only_is_the_same_run(name, monkeypatch):
    sc = resolve_scenario(name)
    sc = dataclasses.replace(sc, duration_s=0.8,
                             sensing=dataclasses.replace(sc.sensing, mode="vision"))
    drawn: list[int] = []
    from tpods_vision.rendering.renderer import Renderer

    real = Renderer._finish

    def spy(self, job, **kw):       # (kw: a deferred render's record=False)
        res = real(self, job, **kw)
        drawn.append(len(res.images))
        return res

    monkeypatch.setattr(Renderer, "_finish", spy)
    _, a = _run(sc, only=False)
    n_all = list(drawn)
    drawn.clear()
    _, b = _run(sc, only=True)
    _assert_same(a, b)
    assert set(n_all) == {8}
    assert drawn[0] == 8 and set(drawn[1:]) == {4} and len(drawn) == len(n_all)


def test_a_source_without_camera_selection_draws_everything():
    class Plain:
        def frames_at(self, t):
            return FrameSet(t, ())

    assert _subset_names(Plain(), FrameSet(0.0, ()), 0) == ()
