"""Detection speed work (issue 20): the compiled whole-tag fit against the NumPy /
cv2.remap reference path, its exact small NNLS against scipy's, the remembered
sub-sample undistortion against cv2.undistortPoints, the AprilTag start against the
edge-fit start, and the time of the fit against the reference (a ratio in one run,
process CPU time)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from scipy.optimize import nnls

import tpods_vision.vision.detection.refine as refine
from tpods_vision.testing.planar_tags import render_planar_tags
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.detection import DetectorConfig, _kernels, make_detector
from tpods_vision.vision.detection.records import UNDISTORT_CRITERIA
from tpods_vision.vision.rig import tag_corners_g

INTR = openmv_h7("QVGA")           # distorted QVGA (the lens model of the rig)
EDGE = 0.056


def _pose(r: float, yaw: float, dx: float, dy: float) -> np.ndarray:
    from tpods_vision.testing.blurred_tags import tag_pose

    return tag_pose(r, yaw, dx, dy)


def _scene(seed: int):
    """A distorted QVGA image of two tags (0.35-0.8 m, 0-50 deg) and their true corners."""
    rng = np.random.default_rng(seed)
    tags, truth = [], {}
    for tid, dx in ((3, -0.12), (7, 0.1)):
        T = _pose(rng.uniform(0.35, 0.8), rng.uniform(-50, 50), dx + rng.uniform(-0.03, 0.03),
                  rng.uniform(-0.1, 0.1))
        tags.append((tid, EDGE, T))
        p = tag_corners_g(EDGE) @ T[:3, :3].T + T[:3, 3]
        truth[tid] = INTR.project(p)
    img = render_planar_tags(INTR, tags, supersample=6, noise_std=1.0, rng=rng)
    return img, truth


@pytest.fixture(scope="module")
def cases():
    det = make_detector(DetectorConfig(edge_refine=False, model_refine=False))
    out = []
    for seed in range(4):
        img, truth = _scene(seed)
        for d in det.detect(img):
            if d.tag_id in truth:
                out.append((img, d, truth[d.tag_id]))
    assert len(out) >= 6
    return out


def _fit(img, d, fast: bool, **kw):
    old = refine._FAST_MODEL
    refine._FAST_MODEL = fast
    try:
        return refine.fit_tag_model(img, d.corners_px, d.tag_id, INTR, **kw)
    finally:
        refine._FAST_MODEL = old


def test_compiled_fit_matches_reference_path(cases) -> None:
    """Same corners as the cv2.remap / scipy nnls / lstsq path (both iterated to 1e-7 px:
    the same fixed point) within 1e-4 px, and both near the exact corners."""
    for img, d, tc in cases:
        a = _fit(img, d, True, iterations=30, tol_px=1e-7)
        b = _fit(img, d, False, iterations=30, tol_px=1e-7)
        assert not np.array_equal(a, d.corners_px)          # it did fit
        assert np.max(np.abs(a - b)) < 1e-4, np.max(np.abs(a - b))
        assert np.sqrt(np.mean(np.sum((a - tc) ** 2, axis=1))) < 0.05


def test_default_stop_close_to_convergence(cases) -> None:
    """The default stop (no corner moving more than refine.MODEL_TOL_PX = 1e-3 px; the
    steps shrink ~5x a step) leaves the corners within 2e-3 px of the converged ones."""
    for img, d, _ in cases:
        a = _fit(img, d, True)
        b = _fit(img, d, True, iterations=30, tol_px=1e-7)
        assert np.max(np.abs(a - b)) < 2e-3


def test_nnls_gram_against_scipy() -> None:
    """The exact active-set NNLS on the normal equations = scipy.optimize.nnls on the
    problem itself, with and without active bounds."""
    rng = np.random.default_rng(1)
    n_active = 0
    for _ in range(300):
        k = int(rng.integers(1, 5))
        A = rng.normal(size=(40, k)) + rng.normal(size=(40, 1))   # correlated columns
        y = A @ rng.normal(size=k) + 0.3 * rng.normal(size=40)
        ref = nnls(A, y)[0]
        got = _kernels.nnls_gram(A.T @ A, A.T @ y)
        n_active += int(np.any(ref == 0.0))
        assert np.all(got >= 0.0)
        np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-9)
    assert n_active > 30


def test_undistorted_block_bit_identical_and_bounded() -> None:
    """The remembered sub-sample undistortion gives the bits of cv2.undistortPoints of
    the same points, filled lazily (a second, overlapping block reuses the first), and
    the cache keeps at most _UGRID_MAX_ENTRIES camera models."""
    refine._UGRID.clear()
    n = 3
    a = refine._undistorted_block(INTR, n, 100, 80, 130, 101).copy()
    b = refine._undistorted_block(INTR, n, 120, 90, 150, 120).copy()
    for (x0, y0, x1, y1), blk in (((100, 80, 130, 101), a), ((120, 90, 150, 120), b)):
        ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        pts = (np.stack([xs, ys], -1).astype(np.float64)[:, :, None, :]
               + refine._subsample_offsets(n)).reshape(-1, 1, 2)
        ref = cv2.undistortPoints(pts, INTR.K, INTR.D, R=None, P=INTR.K,
                                  criteria=UNDISTORT_CRITERIA).reshape(blk.shape)
        assert np.array_equal(blk, ref)
    from dataclasses import replace

    for k in range(refine._UGRID_MAX_ENTRIES + 3):
        refine._undistorted_block(replace(INTR, fx=INTR.fx + k), 2, 10, 10, 12, 12)
    assert len(refine._UGRID) == refine._UGRID_MAX_ENTRIES


def test_apriltag_start_same_corners_as_edge_start(cases) -> None:
    """model_start = apriltag (the default) and = edge end within 2e-3 px of each other
    (the same fit from two starts)."""
    a = make_detector(DetectorConfig())
    e = make_detector(DetectorConfig(model_start="edge"))
    seen = 0
    for seed in range(4):
        img, truth = _scene(seed)
        da = {d.tag_id: d.corners_px for d in a.detect(img, intrinsics=INTR)}
        de = {d.tag_id: d.corners_px for d in e.detect(img, intrinsics=INTR)}
        for tid in truth:
            if tid in da and tid in de:
                seen += 1
                assert np.max(np.abs(da[tid] - de[tid])) < 2e-3
    assert seen >= 6


def test_compiled_fit_faster_than_reference(cases) -> None:
    """The default fit takes at most half the reference path's CPU time on the same tags
    (measured 3-8x faster on 0.35-0.8 m QVGA tags, shared machine)."""
    _fit(*cases[0][:2], True)                      # compile / load the kernel first
    t_fast = t_ref = 0.0
    for _ in range(2):
        for img, d, _ in cases:
            t0 = time.process_time()
            _fit(img, d, True)
            t1 = time.process_time()
            _fit(img, d, False)
            t2 = time.process_time()
            t_fast += t1 - t0
            t_ref += t2 - t1
    assert t_fast < 0.5 * t_ref, (t_fast, t_ref)


def test_model_start_validated(tmp_path) -> None:
    """[pose.detector] model_start: a value outside {apriltag, edge} is refused naming
    the file and the key; the shipped module config loads with the default."""
    from tpods_vision.config import ConfigError
    from tpods_vision.vision.pose import load_pose_config

    p = tmp_path / "m.toml"
    p.write_text('[pose.detector]\nmodel_start = "corners"\n')
    with pytest.raises(ConfigError) as e:
        load_pose_config(p)
    assert "model_start" in str(e.value) and "m.toml" in str(e.value)
    p.write_text('[pose.detector]\nmodel_start = "edge"\n')
    assert load_pose_config(p).detector.model_start == "edge"
    assert load_pose_config().detector.model_start == "apriltag"


def test_coarse_steps_keep_the_fixed_point(cases, monkeypatch) -> None:
    """The coarse steps (pixel centres only) only start the fine ones closer: iterated to
    1e-7 px, the corners with and without them agree within 1e-5 px, on the compiled and
    on the reference path (both use them)."""
    for fast in (True, False):
        for img, d, _ in cases[:: (1 if fast else 3)]:
            kw = {"iterations": 30, "tol_px": 1e-7, "subsamples": 4}
            monkeypatch.setattr(refine, "MODEL_COARSE_STEPS", 3)
            a = _fit(img, d, fast, **kw)
            monkeypatch.setattr(refine, "MODEL_COARSE_STEPS", 0)
            b = _fit(img, d, fast, **kw)
            assert not np.array_equal(a, d.corners_px)
            assert np.max(np.abs(a - b)) < 1e-5, (fast, np.max(np.abs(a - b)))


def test_subsample_spacing_accuracy_against_truth(cases, monkeypatch) -> None:
    """The default sub-sampling (spacing <= refine.MODEL_SPACING_CELLS = 0.2 cell) against
    the previous 0.13 cell on independent renders (6x supersampled, 1 DN noise, 0.35-0.8
    m, up to 50 deg): corner RMS against the exact corners below 0.05 px and at most 15 %
    above the finer sampling's (measured: rendered QVGA 0.0357 against 0.0347 px)."""
    def rms(spacing: float) -> float:
        monkeypatch.setattr(refine, "MODEL_SPACING_CELLS", spacing)
        e = [np.sum((_fit(img, d, True) - tc) ** 2, axis=1) for img, d, tc in cases]
        return float(np.sqrt(np.mean(e)))

    now, fine = rms(0.2), rms(0.13)
    assert now < 0.05 and now < 1.15 * fine, (now, fine)


def test_fit_samples_same_as_numpy() -> None:
    """The compiled gathering of the fit's pixels and sub-samples (_kernels.fit_samples)
    gives the bits of its NumPy form."""
    rng = np.random.default_rng(3)
    gray = rng.integers(0, 256, (60, 80), dtype=np.uint8)
    x0, y0, x1, y1, n = 10, 7, 41, 30, 3
    pu = refine._undistorted_block(INTR, 1, x0, y0, x1, y1).reshape(-1, 2)
    sub = refine._undistorted_block(INTR, n, x0, y0, x1, y1).reshape(-1, n * n, 2)
    quad = np.array([[14.0, 9.0], [39.0, 12.0], [37.0, 29.0], [12.0, 27.0]])
    mid = quad.mean(axis=0)
    lines = np.empty((4, 4))
    inside = np.ones(len(pu), dtype=bool)
    for i in range(4):
        a, b = quad[i], quad[(i + 1) % 4]
        dd = (b - a) / np.linalg.norm(b - a)
        nn = np.array([-dd[1], dd[0]])
        nn = -nn if nn @ (mid - a) < 0 else nn
        lines[i] = nn[0], nn[1], a[0], a[1]
        inside &= (pu[:, 0] - a[0]) * nn[0] + (pu[:, 1] - a[1]) * nn[1] > 0.75
    c0, s0 = mid, 12.5
    img, sx, sy, sxc, syc = _kernels.fit_samples(gray, np.ascontiguousarray(pu),
                                                 np.ascontiguousarray(sub), x0, y0,
                                                 x1 - x0 + 1, lines, 0.75, c0[0], c0[1], s0)
    idx = np.flatnonzero(inside)
    assert 50 < len(idx) < len(pu)
    bw = x1 - x0 + 1
    assert np.array_equal(img, gray[y0 + idx // bw, x0 + idx % bw].astype(np.float64))
    assert np.array_equal(sx, ((sub[idx][:, :, 0] - c0[0]) / s0).ravel())
    assert np.array_equal(sy, ((sub[idx][:, :, 1] - c0[1]) / s0).ravel())
    assert np.array_equal(sxc, (pu[idx, 0] - c0[0]) / s0)
    assert np.array_equal(syc, (pu[idx, 1] - c0[1]) / s0)
