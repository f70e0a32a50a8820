"""The compiled edge fit (``_edge_kernels``, issue 14): the same corners, bit for bit,
as the NumPy form ``refine.refine_corners`` (distorted and undistorted QVGA tags,
perturbed starts, noise, failures), its parts against what they reproduce
(``cv2.remap``, ``np.sum``), the detector switch ``DetectorConfig.edge_compiled``,
the corners against the projected truth, bad input, and its CPU against the NumPy form
(a ratio in one process)."""

from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np
import pytest

from tpods_vision.testing.blurred_tags import tag_pose
from tpods_vision.testing.planar_tags import render_planar_tags
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.detection import DetectorConfig, make_detector
from tpods_vision.vision.detection import _edge_kernels as ek
from tpods_vision.vision.detection.refine import refine_corners
from tpods_vision.vision.rig import tag_corners_g

EDGE = 0.056


def _scenes(distorted: bool, seeds: range):
    """(image, detection corners, true corners) of two tags per scene: 0.2-1.0 m,
    +-60 deg, noise 0-3 grey levels."""
    intr = openmv_h7("QVGA", distorted=distorted)
    det = make_detector(DetectorConfig(edge_refine=False, model_refine=False))
    out = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        tags, truth = [], {}
        for tid, dx in ((3, -0.12), (7, 0.1)):
            T = tag_pose(rng.uniform(0.2, 1.0), rng.uniform(-60, 60),
                         dx + rng.uniform(-0.03, 0.03), rng.uniform(-0.1, 0.1))
            tags.append((tid, EDGE, T))
            truth[tid] = intr.project(tag_corners_g(EDGE) @ T[:3, :3].T + T[:3, 3])
        img = render_planar_tags(intr, tags, supersample=4, noise_std=rng.uniform(0, 3),
                                 rng=rng)
        out += [(img, d.corners_px, truth[d.tag_id]) for d in det.detect(img)
                if d.tag_id in truth]
    return intr, out


@pytest.fixture(scope="module", params=[True, False], ids=["distorted", "pinhole"])
def scenes(request):
    return _scenes(request.param, range(12))


def test_remap_linear_is_cv2_remap():
    rng = np.random.default_rng(1)
    g8 = rng.integers(0, 256, (40, 50)).astype(np.uint8)
    g = g8.astype(np.float32)
    for cols in (1, 3, 7, 8, 9, 16, 17, 27, 33):      # SIMD blocks and their tails
        mx = rng.uniform(-3.0, 53.0, (20, cols)).astype(np.float32)
        my = rng.uniform(-3.0, 43.0, (20, cols)).astype(np.float32)
        ref = cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        got = np.array([[ek.remap_linear(g8, mx[i, j], my[i, j]) for j in range(cols)]
                        for i in range(20)], dtype=np.float32)
        assert np.array_equal(got, ref), cols


def test_np_sum_is_numpy_sum():
    rng = np.random.default_rng(2)
    for n in range(0, 129):
        a = rng.standard_normal(n) * 10.0 ** rng.uniform(-6, 3, n)
        assert ek.np_sum(a) == a.sum(), n
    with pytest.raises(ValueError):
        ek.np_sum(np.ones(129))


def test_same_bits_as_refine_corners(scenes):
    intr, cases = scenes
    rng = np.random.default_rng(3)
    n = kept = 0
    for img, c0, _ in cases:
        for start in (c0, c0 + rng.normal(0.0, 0.3, (4, 2)), c0 + rng.normal(0.0, 1.0, (4, 2))):
            for lens in (intr, None):
                ref = refine_corners(img, start, lens)
                got = ek.refine_corners_compiled(img, start, lens)
                assert np.array_equal(got, ref)
                n += 1
                kept += np.array_equal(ref, start)
        # other grey-level types: converted to float32 as the NumPy form does
        ref = refine_corners(img.astype(np.float64), c0, intr)
        assert np.array_equal(ek.refine_corners_compiled(img.astype(np.float64), c0, intr),
                              ref)
    assert n >= 100 and 0 < kept < n      # fitted tags and tags that keep their input


def test_failures_keep_the_input():
    img = np.full((60, 80), 128, np.uint8)
    c = np.array([[20.0, 20.0], [50.0, 20.0], [50.0, 50.0], [20.0, 50.0]])
    for min_side in (12.0, 31.0):           # a flat image; a tag below min_side_px
        ref = refine_corners(img, c, None, min_side)
        got = ek.refine_corners_compiled(img, c, None, min_side)
        assert np.array_equal(got, c) and np.array_equal(ref, c)


def test_corners_near_truth(scenes):
    """Against the projected true corners (independent of both forms): the refitted
    corners of tags of 20 px and more are within 0.3 px, closer on average than
    AprilTag's."""
    intr, cases = scenes
    e_at, e_fit = [], []
    for img, c0, truth in cases:
        if np.linalg.norm(np.roll(c0, -1, axis=0) - c0, axis=1).min() < 20:
            continue
        got = ek.refine_corners_compiled(img, c0, intr)
        e_at.append(np.linalg.norm(c0 - truth, axis=1).mean())
        e_fit.append(np.linalg.norm(got - truth, axis=1).mean())
    assert len(e_fit) >= 8
    assert max(e_fit) < 0.3 and np.mean(e_fit) < np.mean(e_at)


def test_detector_switch_same_detections():
    intr, cases = _scenes(True, range(3))
    on = make_detector(DetectorConfig(model_refine=False))
    off = make_detector(dataclasses.replace(on.cfg, edge_compiled=False))
    assert on.cfg.edge_compiled and not off.cfg.edge_compiled
    seen = 0
    for img in {id(c[0]): c[0] for c in cases}.values():
        a, b = on.detect(img, intrinsics=intr), off.detect(img, intrinsics=intr)
        assert [d.tag_id for d in a] == [d.tag_id for d in b]
        for x, y in zip(a, b, strict=True):
            assert np.array_equal(x.corners_px, y.corners_px)
            seen += 1
    assert seen >= 4


def test_bad_input():
    img = np.zeros((60, 80), np.uint8)
    c = np.array([[20.0, 20.0], [50.0, 20.0], [50.0, 50.0], [20.0, np.nan]])
    with pytest.raises(ValueError, match="corners_px"):
        ek.refine_corners_compiled(img, c)
    with pytest.raises(ValueError, match="corners_px"):
        ek.refine_corners_compiled(img, np.where(np.isnan(c), np.inf, c))
    with pytest.raises(ValueError, match="gray"):
        ek.refine_corners_compiled(np.zeros((60, 80, 3), np.uint8), np.nan_to_num(c))


def test_less_cpu_than_numpy(scenes):
    """CPU per tag, alternating in one process (process time): compiled < NumPy / 2."""
    intr, cases = scenes
    ek.refine_corners_compiled(cases[0][0], cases[0][1], intr)      # compiled / loaded
    t = [0.0, 0.0]
    for _ in range(3):
        for k, f in enumerate((refine_corners, ek.refine_corners_compiled)):
            t0 = time.process_time()
            for img, c0, _ in cases:
                f(img, c0, intr)
            t[k] += time.process_time() - t0
    assert t[1] < 0.5 * t[0], t
