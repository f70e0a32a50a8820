"""Reuse of a still camera's radiance (Renderer._still_cameras): the same bits as
drawing it, and only where no other module can be in its view."""

from __future__ import annotations

import numpy as np
import pytest
from tpods_vision.rendering.renderer import Renderer
from tpods_vision.rendering.scene import ModuleState, SceneConfig, load_scene


@pytest.fixture(scope="module")
def pair() -> tuple[Renderer, Renderer]:
    fresh = Renderer()
    fresh.reuse_still = False        # draws every camera every time
    return Renderer(), fresh


def _sees_other_module(truth: dict, cam: str) -> bool:
    c = next(c for c in truth["cameras"] if c["name"] == cam)
    return any(t["in_image"] for t in c["tags"] if t["module"] != c["module"])


def _same(a, b) -> None:
    assert a.images.keys() == b.images.keys()
    for name in a.images:
        np.testing.assert_array_equal(a.images[name], b.images[name], err_msg=name)
    assert a.truth == b.truth


def test_still_cameras_give_the_same_bits(pair) -> None:
    """Two static modules facing each other: from the second frame on the six cameras
    that look away from the other module reuse their radiance (new noise each frame),
    the two facing cameras are drawn; every image is the bits of a renderer that draws
    all cameras."""
    reuse, fresh = pair
    scene = load_scene()
    for i, t in enumerate((0.1, 0.2, 0.3)):
        a, b = reuse.render(scene, t), fresh.render(scene, t)
        _same(a, b)
        assert fresh.last_still == ()
        if i == 0:
            continue
        still = set(reuse.last_still)
        facing = {n for n in a.images if _sees_other_module(a.truth, n)}
        assert facing == {"m0/+x", "m1/+x"}
        assert still == set(a.images) - facing
    # the noise is new each frame: a reused camera's image changes between frames
    c = reuse.render(scene, 0.4)
    assert "m0/-x" in reuse.last_still
    assert not np.array_equal(a.images["m0/-x"], c.images["m0/-x"])


def test_module_entering_the_view_is_drawn(pair) -> None:
    """m0/+x first sees no module (reused on the second frame); when m1 moves into its
    view (m0 unchanged: the same camera pose) it is drawn again, and m1's own cameras,
    which moved, are drawn too."""
    reuse, fresh = pair
    away = SceneConfig(seed=3, modules=(ModuleState(0.0, 0.0, 0.0),
                                        ModuleState(-0.1, -1.5, 0.0)))
    ahead = SceneConfig(seed=3, modules=(ModuleState(0.0, 0.0, 0.0),
                                         ModuleState(0.5, 0.02, 180.0)))
    a0 = reuse.render(away, 0.0)
    assert not _sees_other_module(a0.truth, "m0/+x")
    a1 = reuse.render(away, 0.1)
    assert "m0/+x" in reuse.last_still
    _same(a1, fresh.render(away, 0.1))
    b = reuse.render(ahead, 0.2)
    assert _sees_other_module(b.truth, "m0/+x")
    assert "m0/+x" not in reuse.last_still
    assert not any(n.startswith("m1/") for n in reuse.last_still)
    _same(b, fresh.render(ahead, 0.2))
    # a subset render (the on-camera loop's) reuses too, with the same bits
    sub = reuse.render(ahead, 0.3, cameras=["m0/-x", "m0/+x"])
    assert reuse.last_still == ("m0/-x",)
    _same(sub, fresh.render(ahead, 0.3, cameras=["m0/-x", "m0/+x"]))


def test_noise_drawn_ahead_gives_the_same_bits(pair) -> None:
    """At a regular cadence the next frame's sensor noise is drawn ahead from the same
    generators: the frames are the bits of a renderer that draws it in place; a frame
    off the cadence, or rendered twice, does not take it."""
    reuse, fresh = pair
    fresh.prefetch_noise = False
    scene = SceneConfig(seed=11, modules=(ModuleState(0.0, 0.0, 0.0, 0.01, 0.0, 2.0),
                                          ModuleState(0.55, 0.0, 180.0)))
    taken = []
    for t in (1.0, 1.1, 1.2, 1.3, 1.4, 1.45, 1.45, 1.5):
        a, b = reuse.render(scene, t), fresh.render(scene, t)
        _same(a, b)
        taken.append(reuse.last_prefetched)
        assert not fresh.last_prefetched
    assert taken == [False, False, False, True, True, False, False, False]
    # a subset of the cameras (the on-camera loop): drawn ahead for those only; another
    # subset does not take them
    taken = []
    for t, cams in ((2.0, ["m0/+x"]), (2.1, ["m0/+x"]), (2.2, ["m0/+x"]), (2.3, ["m0/+x"]),
                    (2.4, ["m0/+x", "m1/-y"])):
        a, b = reuse.render(scene, t, cameras=cams), fresh.render(scene, t, cameras=cams)
        _same(a, b)
        taken.append(reuse.last_prefetched)
    assert taken == [False, False, False, True, False]


def test_prefetched_generator_is_the_generator() -> None:
    """_PrefetchedRng: the first draw is the array made ahead; any other use gives the
    numbers the plain generator gives (it catches up with the taken draw)."""
    from concurrent.futures import Future

    from tpods_vision.rendering.renderer import _PrefetchedRng

    def wrapped(seed: int):
        f: Future = Future()
        f.set_result(np.random.default_rng(seed).standard_normal((3, 4), dtype=np.float32))
        return _PrefetchedRng(np.random.default_rng(seed), f, (3, 4))

    ref = np.random.default_rng(5)
    w = wrapped(5)
    np.testing.assert_array_equal(w.standard_normal((3, 4), dtype=np.float32),
                                  ref.standard_normal((3, 4), dtype=np.float32))
    np.testing.assert_array_equal(w.standard_normal(7), ref.standard_normal(7))
    np.testing.assert_array_equal(w.poisson(3.0, 5), ref.poisson(3.0, 5))
    ref, w = np.random.default_rng(6), wrapped(6)          # another draw first
    np.testing.assert_array_equal(w.standard_normal((3, 4)), ref.standard_normal((3, 4)))
    np.testing.assert_array_equal(w.standard_normal((3, 4), dtype=np.float32),
                                  ref.standard_normal((3, 4), dtype=np.float32))
