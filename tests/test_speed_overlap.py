"""Issue 20's overlap pass: the renderer's one-off resources built at set-up
(``Renderer.prepare``) and the fit's kernels loaded then
(``assemble.WARM_UP_DETECTION``), images formed after the capture returns
(``Renderer.render_deferred``, ``VisionSensor.defer_formation``), draw calls and the
read-back without the GIL (``Renderer.draw_without_gil``), the observer's truth only
and the loop's thread switch interval. Each is scheduling only: the same bits as
without it, against the plain ``render`` and the loop with all of them off."""

from __future__ import annotations

import dataclasses
import sys
import threading

import numpy as np
import pytest
from tpods_vision.rendering.renderer import RenderConfig, Renderer
from tpods_vision.rendering.scene import ModuleState, SceneConfig
from tpods_vision.rendering.source import RenderedFrameSource

from tpods_vision.closedloop.assemble import build_runner, resolve_scenario
from tpods_vision.closedloop.runner import ClosedLoopRunner
from tpods_vision.closedloop.vision import VisionSensor
from tpods_vision.vision.frames import FrameSet


def _scene() -> SceneConfig:
    # a moving, turning observer (blur instants), two other modules in view or not
    return SceneConfig(seed=3, modules=(ModuleState(0.0, 0.0, 0.0, 0.02, 0.0, 5.0),
                                        ModuleState(0.4, 0.05, 20.0),
                                        ModuleState(-0.3, 0.3, -40.0)))


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(RenderConfig())


def _images(r: Renderer, times=(0.0, 0.1, 0.2)) -> list[dict[str, np.ndarray]]:
    return [r.render(_scene(), t).images for t in times]


def _equal(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


@pytest.mark.parametrize("kind", ["default", "msaa", "rgb565"])
def test_draws_without_gil_are_the_same_pixels(renderer, kind) -> None:
    """ctypes glUseProgram / glBindVertexArray / glDrawArrays and glReadPixels =
    moderngl's render and read: grayscale, multisampled (resolved into another
    framebuffer), colour."""
    if kind == "default":
        r = renderer
    elif kind == "msaa":
        r = Renderer(RenderConfig(supersample=1, msaa=4))
    else:
        base = RenderConfig()
        r = Renderer(dataclasses.replace(base, sensor=dataclasses.replace(
            base.sensor, color="rgb565")))
    saved = Renderer.draw_without_gil
    try:
        Renderer.draw_without_gil = False
        ref = _images(r)
        Renderer.draw_without_gil = True
        _equal(_images(r), ref)
    finally:
        Renderer.draw_without_gil = saved
        if r is not renderer:
            r.release()


def test_prepared_renderer_gives_the_same_bits() -> None:
    """A renderer whose resources were built by prepare() renders what a fresh one
    renders (the first frame builds them otherwise)."""
    a = Renderer(RenderConfig())
    a.prepare(_scene())
    assert a._tag_tex is not None and len(a._modules) == 3
    b = Renderer(RenderConfig())
    assert b._tag_tex is None
    _equal(_images(a), _images(b))


def test_deferred_render_is_render(renderer) -> None:
    """render_deferred(...).result() = render(...), images and truth, also with a
    camera subset and when the next render starts before the result is taken."""
    ref = [renderer.render(_scene(), t) for t in (0.0, 0.1, 0.2)]
    pend = [renderer.render_deferred(_scene(), t) for t in (0.0, 0.1, 0.2)]
    out = [p.result() for p in pend]
    _equal([r.images for r in out], [r.images for r in ref])
    assert [r.truth for r in out] == [r.truth for r in ref]
    sub = ["m0/+x", "m2/-y"]
    got = renderer.render_deferred(_scene(), 0.3, cameras=sub).result()
    want = renderer.render(_scene(), 0.3)
    assert list(got.images) == sub
    for cam in sub:
        np.testing.assert_array_equal(got.images[cam], want.images[cam])


def test_truth_of_some_cameras_is_their_full_truth(renderer) -> None:
    """truth=<names>: those cameras' entries of the full truth, the same values."""
    full = renderer.render(_scene(), 0.1).truth
    names = ("m0/+x", "m0/-x", "m1/+y")
    for t_kw in (names, list(names)):
        got = renderer.render(_scene(), 0.1, truth=t_kw)
        assert [c["name"] for c in got.truth["cameras"]] == list(names)
        by_name = {c["name"]: c for c in full["cameras"]}
        assert got.truth["cameras"] == [by_name[n] for n in names]
        assert got.truth["modules"] == full["modules"]
        assert len(got.images) == len(full["cameras"])       # every camera drawn
    src = RenderedFrameSource(renderer, _scene())
    fs = src.frames_deferred(0.1, truth_cameras=names).result()
    assert [c["name"] for c in fs.truth["cameras"]] == list(names)


def test_deferred_frames_resolve_on_another_thread(renderer) -> None:
    """The source's pending frame set, resolved on a worker thread, is frames_at's."""
    src = RenderedFrameSource(renderer, _scene())
    ref = src.frames_at(0.1)
    pending = src.frames_deferred(0.1)
    box: list[FrameSet] = []
    th = threading.Thread(target=lambda: box.append(pending.result()))
    th.start()
    th.join()
    assert pending.wait_s >= 0.0
    got = box[0]
    assert [f.camera for f in got.frames] == [f.camera for f in ref.frames]
    for f, g in zip(ref.frames, got.frames, strict=True):
        np.testing.assert_array_equal(f.image, g.image)
    assert got.truth == ref.truth


def _loop(overlap: bool):
    sc = resolve_scenario("static-0.5m")
    sc = dataclasses.replace(sc, duration_s=0.6,
                             sensing=dataclasses.replace(sc.sensing, mode="vision"))
    from tpods_vision.closedloop import assemble

    saved = (Renderer.prepare_resources, VisionSensor.defer_formation,
             Renderer.draw_without_gil, ClosedLoopRunner.switch_interval_s,
             VisionSensor.observer_truth_only, assemble.WARM_UP_DETECTION)
    try:
        if not overlap:
            Renderer.prepare_resources = VisionSensor.defer_formation = False
            Renderer.draw_without_gil = VisionSensor.observer_truth_only = False
            ClosedLoopRunner.switch_interval_s = None
            assemble.WARM_UP_DETECTION = False
        switch = sys.getswitchinterval()
        runner = build_runner(sc, progress=False)
        out = runner.run()
        assert runner._pipe
        assert sys.getswitchinterval() == switch          # restored after the run
    finally:
        (Renderer.prepare_resources, VisionSensor.defer_formation,
         Renderer.draw_without_gil, ClosedLoopRunner.switch_interval_s,
         VisionSensor.observer_truth_only, assemble.WARM_UP_DETECTION) = saved
    return out


def test_overlapped_loop_is_bit_identical() -> None:
    """The pipelined vision loop with the overlap pass on = with it off: every log
    column and the snapshots' images."""
    a, b = _loop(True), _loop(False)
    ca, cb = a.log.columns(), b.log.columns()
    assert list(ca) == list(cb)
    for k in ca:
        np.testing.assert_array_equal(ca[k], cb[k], err_msg=k)
    assert a.summary["detection_rate"] > 0.8
    # the corner errors from the observer's truth only = from every camera's truth
    assert a.summary["corner_rms_px"] == b.summary["corner_rms_px"] is not None
    for sa, sb in zip(a.snapshots, b.snapshots, strict=True):
        for cam in sa.images:
            np.testing.assert_array_equal(sa.images[cam], sb.images[cam])
    assert a.summary["ms_per_step"]["render"] > 0


def test_lens_maps_shared_across_renderers(renderer) -> None:
    """A second renderer of the same lens takes the first's distortion maps (the same
    read-only arrays: no recomputation at set-up) and renders the same images."""
    from tpods_vision.rendering import renderer as rmod

    other = Renderer(RenderConfig())
    try:
        assert other._rmap is renderer._rmap and other.tile == renderer.tile
        assert not renderer._rmap.map1.flags.writeable
        _equal(_images(other), _images(renderer))
    finally:
        other.release()
    assert len(rmod._OPTICS_MAPS) <= 4
