"""rendering.batch.BatchRenderer: all cameras of N modules in one render call per
epoch, from an (N, 6) state array; culling keeps the same bits. Needs EGL."""

from __future__ import annotations

import numpy as np
import pytest
from tpods_vision.rendering.batch import BatchRenderer
from tpods_vision.rendering.renderer import RenderConfig, Renderer
from tpods_vision.rendering.scene import SceneConfig

from tpods_vision.vision.camera import CameraConfig


@pytest.fixture(scope="module")
def renderer():
    return Renderer(RenderConfig(camera=CameraConfig(resolution="QQVGA")))


def _states(n: int) -> np.ndarray:
    s = np.zeros((n, 6))
    s[:, 0] = 0.3 * np.arange(n)           # a row along +x, alternately facing each other
    s[1::2, 2] = np.pi
    s[:, 3] = 0.01
    return s


def test_one_call_renders_every_camera(renderer, monkeypatch):
    calls = []
    orig = renderer.render

    def counting(*a, **k):
        calls.append(k.get("cameras"))
        return orig(*a, **k)

    monkeypatch.setattr(renderer, "render", counting)
    br = BatchRenderer(renderer, SceneConfig(seed=4))
    out = br.render(_states(3), 0.2)
    assert len(calls) == 1 and calls[0] is None
    assert out.rendered == 12
    assert [len(m) for m in out.by_module] == [4, 4, 4]
    assert all(f.module == k for k, m in enumerate(out.by_module) for f in m)
    # the same bits as a direct render of the scene with these states
    direct = orig(br._scene(_states(3)), 0.2)
    for f in out.frameset.frames:
        np.testing.assert_array_equal(f.image, direct.images[f.camera])


def test_cull_keeps_bits_and_drops_only_tagless_cameras(renderer):
    s = _states(3)
    full = BatchRenderer(renderer, SceneConfig(seed=4)).render(s, 0.1)
    cull = BatchRenderer(renderer, SceneConfig(seed=4), cull="no-tags").render(s, 0.1)
    assert 0 < cull.rendered < full.rendered
    imgs = {f.camera: f.image for f in full.frameset.frames}
    for f in cull.frameset.frames:
        np.testing.assert_array_equal(f.image, imgs[f.camera])
    kept = {f.camera for f in cull.frameset.frames}
    for cam in full.frameset.truth["cameras"]:
        if cam["name"] not in kept:
            assert not any(t["visible"] for t in cam["tags"]), cam["name"]


def test_bad_cull(renderer):
    with pytest.raises(ValueError, match="cull"):
        BatchRenderer(renderer, SceneConfig(), cull="some")
