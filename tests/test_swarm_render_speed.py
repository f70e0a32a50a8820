"""The rendered swarm sensor's speed options give the same bits as the plain path.

Independent truth here is the plain path itself (one thread, RenderedFrameSource with
ground truth, the renderer's own API): the parallel pose stages, the batched frame
source without ground truth and the fit's cache sizes must not change one bit of the
measurements.
"""

from __future__ import annotations

import numpy as np
import pytest

from tpods_vision.swarm.assemble import build_vision
from tpods_vision.swarm.runner import initial_states
from tpods_vision.swarm.scenario import convoy_scenario


def _truth_fn(sc, t_of):
    s0 = initial_states(sc)

    def truth_at(t):
        s = s0.copy()
        k = np.arange(len(s))
        s[:, 0] += 0.01 * np.sin(3.0 * t + k)        # every module moves a little
        s[:, 1] += 0.004 * t * (k % 3 - 1)
        s[:, 2] += 0.02 * np.sin(2.0 * t + 0.5 * k)
        t_of.append(t)
        return s

    return truth_at


def _measure(sensor, epochs=4):
    out = []
    for e in range(epochs):
        t = 0.1 * e
        res = sensor(t, {})
        for o in sorted(res.measurements):
            for m in res.measurements[o]:
                out.append((o, m.target, m.kind, m.n_tags, m.cameras,
                            [c.T_o_t.tobytes() for c in m.candidates],
                            [np.asarray(c.cov6).tobytes() for c in m.candidates]))
        out.append(tuple(sorted(res.detections.items())))
    return out


def _sensor(sc, **kw):
    allowed = {i: set(range(len(sc.modules))) - {i} for i in range(len(sc.modules))}
    return build_vision(sc, **kw)(_truth_fn(sc, []), allowed)


@pytest.fixture(scope="module")
def convoy4():
    return convoy_scenario(4, mode="vision", duration_s=0.5, seed=3)


@pytest.fixture(scope="module")
def plain(convoy4):
    """The plain path: one thread, RenderedFrameSource with the renderer's truth."""
    from tpods_vision.rendering.source import RenderedFrameSource

    s = _sensor(convoy4, workers=1)
    r = s.source.batch
    s.source = RenderedFrameSource.from_poses(r.renderer, r.scene, s.source.poses_fn)
    return _measure(s)


def test_plain_path_measures(plain):
    """The reference run does measure (several observer-target pairs, detections)."""
    ms = [m for m in plain if len(m) == 7]
    assert len(ms) >= 8
    assert len({(m[0], m[1]) for m in ms}) >= 3      # several (observer, target) pairs
    assert sum(n for m in plain if len(m) != 7 for _, n in m) >= 10


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_workers_and_batch_source_same_bits(convoy4, plain, workers):
    """Parallel pose stages (any number of threads) on the batched source without
    ground truth: the measurements and detection counts are the plain path's bits."""
    s = _sensor(convoy4, workers=workers)
    try:
        assert s.source.truth is False
        assert _measure(s) == plain
    finally:
        s.close()


def test_render_without_truth_same_images(convoy4):
    """Renderer.render(truth=False): no ground truth, the same image bits."""
    s = _sensor(convoy4, workers=1)
    r, scene = s.source.batch.renderer, s.source.batch.scene
    st = _truth_fn(convoy4, [])(0.2)
    sc_t = scene.with_states(st)
    a = r.render(sc_t, 0.2)
    b = r.render(sc_t, 0.2, truth=False)
    cams = ["m0/+x", "m2/-y"]
    c = r.render(sc_t, 0.2, cameras=cams, truth=False)
    assert a.truth is not None and b.truth is None and b.frameset.truth is None
    assert list(a.images) == list(b.images)
    for k in a.images:
        np.testing.assert_array_equal(a.images[k], b.images[k])
    assert list(c.images) == cams
    for k in cams:
        np.testing.assert_array_equal(a.images[k], c.images[k])


def test_batch_source_refuses_bad_states(convoy4):
    """The batched source names the time and the problem (shape, non-finite)."""
    from tpods_vision.rendering.batch import BatchFrameSource

    s = _sensor(convoy4, workers=1)
    bad = BatchFrameSource(s.source.batch, lambda t: np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"t=0.1 s.*\(4, 6\)"):
        bad.frames_at(0.1)
    st = initial_states(convoy4)
    st[1, 2] = np.nan
    bad = BatchFrameSource(s.source.batch, lambda t: st)
    with pytest.raises(ValueError, match="non-finite"):
        bad.frames_at(0.1)


def test_workers_validated(convoy4):
    with pytest.raises(ValueError, match="workers"):
        build_vision(convoy4, workers=0)


def test_pupil_detector_instances(convoy4):
    """instance k > 0 is another native detector with the same settings and output;
    instance 0 is the process's existing one."""
    from tpods_vision.vision.detection.backends import AprilTagDetector, pupil_detector

    d0, d1 = pupil_detector(), pupil_detector(instance=1)
    assert d0 is pupil_detector(instance=0) and d1 is not d0
    assert d1 is pupil_detector(instance=1)
    s = _sensor(convoy4, workers=1)
    img = s.source.frames_at(0.0, cameras=["m0/+x"]).frames[0].image
    a = AprilTagDetector().detect(img)
    b = AprilTagDetector(instance=1).detect(img)
    assert a and [x.tag_id for x in a] == [x.tag_id for x in b]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.corners_px, y.corners_px)


def test_reserve_model_cache_grows_only():
    from tpods_vision.vision.detection import refine

    n0, p0 = refine._MODEL_PLANES_MAX, refine._UGRID_MAX_POINTS
    refine.reserve_model_cache(n0 + 7, grid_points=p0 + 11)
    assert (refine._MODEL_PLANES_MAX, refine._UGRID_MAX_POINTS) == (n0 + 7, p0 + 11)
    refine.reserve_model_cache(1, grid_points=1)
    assert (refine._MODEL_PLANES_MAX, refine._UGRID_MAX_POINTS) == (n0 + 7, p0 + 11)
