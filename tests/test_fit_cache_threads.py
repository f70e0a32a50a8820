"""The whole-tag fit's caches under several threads (refine._CACHE_LOCK): lookups,
evictions and the lazy filling of the undistortion maps from many threads at once give
what one thread computes, with the caches far too small (every call evicts)."""

from __future__ import annotations

import sys
import threading

import numpy as np
import pytest

from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.detection import refine


@pytest.fixture
def tiny_caches():
    old = (refine._MODEL_PLANES_MAX, refine._UGRID_MAX_ENTRIES, sys.getswitchinterval())
    planes, tex, grid = dict(refine._MODEL_PLANES), dict(refine._MODEL_TEX), \
        dict(refine._UGRID)
    refine._MODEL_PLANES.clear(), refine._MODEL_TEX.clear(), refine._UGRID.clear()
    refine._MODEL_PLANES_MAX, refine._UGRID_MAX_ENTRIES = 1, 1
    sys.setswitchinterval(1e-6)            # switch threads as often as possible
    yield
    refine._MODEL_PLANES_MAX, refine._UGRID_MAX_ENTRIES = old[0], old[1]
    sys.setswitchinterval(old[2])
    for cache, saved in ((refine._MODEL_PLANES, planes), (refine._MODEL_TEX, tex),
                         (refine._UGRID, grid)):
        cache.clear()
        cache.update(saved)


def _hammer(work, n_threads=4):
    errors: list[BaseException] = []

    def run(k):
        try:
            work(k)
        except BaseException as e:  # noqa: BLE001 - collected, re-raised below
            errors.append(e)

    ts = [threading.Thread(target=run, args=(k,)) for k in range(n_threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    if errors:
        raise errors[0]


def test_model_textures_under_threads_with_evictions(tiny_caches):
    ids = [0, 5, 11]
    want = {i: refine._build_planes(i) for i in ids}
    tex_want = {i: np.stack([a for p in want[i] for a in p], axis=-1) for i in ids}

    def work(k):
        for j in range(30):
            i = ids[(k + j) % len(ids)]
            tex = refine._model_texture(i)           # evicts the other ids' entries
            np.testing.assert_array_equal(tex, tex_want[i])
            for (a, b, c), (x, y, z) in zip(refine._model_planes(i), want[i], strict=True):
                np.testing.assert_array_equal(a, x)
                np.testing.assert_array_equal(b, y)
                np.testing.assert_array_equal(c, z)

    _hammer(work)
    assert len(refine._MODEL_PLANES) <= 1 and len(refine._MODEL_TEX) <= 1


def test_undistortion_maps_under_threads(tiny_caches):
    """Overlapping blocks filled lazily from four threads, two N (one map entry: every
    change of N evicts): every block whole (no NaN) and equal to the direct
    undistortion of its sub-samples."""
    intr = openmv_h7("QVGA", True)
    rng = np.random.default_rng(0)
    blocks = [(int(x), int(y), int(x) + 24, int(y) + 24)
              for x, y in rng.integers(0, 290, size=(48, 2)) if y < 210]

    def direct(n, x0, y0, x1, y1):
        ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        pts = np.stack([xs, ys], axis=-1).astype(np.float64)[:, :, None, :] \
            + refine._subsample_offsets(n)
        return refine._normalised(pts.reshape(-1, 2), intr).reshape(pts.shape)

    want = {(n, b): direct(n, *b) for n in (2, 3) for b in blocks}

    def work(k):
        for j, b in enumerate(blocks[k::2]):
            n = 2 + (j + k) % 2
            np.testing.assert_array_equal(refine._undistorted_block(intr, n, *b),
                                          want[(n, b)])

    _hammer(work)
