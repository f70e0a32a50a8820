"""refine.tag_samples, the one pixel / sub-sample selection of the whole-tag fit and of
its corner covariance (corner_cov), against copies of the two inline forms it replaced
(fit_tag_model's NumPy gather and corner_cov's): the same numbers, bit for bit, on
both of its paths (compiled gather and NumPy)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tpods_vision.testing.blurred_tags import blurred_tag_image, tag_pose, true_corners
from tpods_vision.vision import corner_cov
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.detection import refine

EDGE = 0.056


def _old_fit_gather(gray, c, intr, margin_px, N):
    """fit_tag_model's selection before it was factored out (NumPy form)."""
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    cu = refine._normalised(c, intr)
    H_img_q = refine._homography(refine._Q_BLACK, cu)
    s = 8.0 + 2.0 * refine.MODEL_QUIET_CELLS
    outer = np.array([[0.0, 0.0], [s, 0.0], [s, s], [0.0, s]])
    op = cv2.perspectiveTransform(outer.reshape(-1, 1, 2), H_img_q).reshape(-1, 2)
    opd = refine._distort(op, intr)
    x0, y0 = np.floor(opd.min(axis=0)).astype(int)
    x1, y1 = np.ceil(opd.max(axis=0)).astype(int)
    pu = refine._undistorted_block(intr, 1, x0, y0, x1, y1).reshape(-1, 2)
    mid = op.mean(axis=0)
    lines = np.empty((4, 4))
    for i in range(4):
        a, b = op[i], op[(i + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([-d[1], d[0]])
        if n @ (mid - a) < 0:
            n = -n
        lines[i] = n[0], n[1], a[0], a[1]
    sub_all = refine._undistorted_block(intr, N, x0, y0, x1, y1).reshape(-1, N * N, 2)
    c0, s0 = cu.mean(axis=0), 0.5 * float(sides.mean())
    inside = np.ones(len(pu), dtype=bool)
    for nx, ny, ax, ay in lines:
        inside &= (pu[:, 0] - ax) * nx + (pu[:, 1] - ay) * ny > margin_px
    idx = np.flatnonzero(inside)
    bw = x1 - x0 + 1
    img = gray[y0 + idx // bw, x0 + idx % bw].astype(np.float64)
    sub_u = sub_all[idx]
    sx = ((sub_u[:, :, 0] - c0[0]) / s0).ravel()
    sy = ((sub_u[:, :, 1] - c0[1]) / s0).ravel()
    pc = pu[idx]
    return H_img_q, img, sx, sy, (pc[:, 0] - c0[0]) / s0, (pc[:, 1] - c0[1]) / s0


def _old_cov_gather(gray, c, intr, margin_px, N):
    """corner_cov.fit_covariance's selection before it was factored out."""
    cu = refine._normalised(c, intr)
    H = refine._homography(refine._Q_BLACK, cu)
    s = 8.0 + 2.0 * refine.MODEL_QUIET_CELLS
    outer = np.array([[0.0, 0.0], [s, 0.0], [s, s], [0.0, s]])
    op = cv2.perspectiveTransform(outer.reshape(-1, 1, 2), H).reshape(-1, 2)
    opd = refine._distort(op, intr)
    x0, y0 = np.floor(opd.min(axis=0)).astype(int)
    x1, y1 = np.ceil(opd.max(axis=0)).astype(int)
    xs, ys = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
    pix = np.column_stack([xs.ravel(), ys.ravel()])
    pu = refine._undistorted_block(intr, 1, x0, y0, x1, y1).reshape(-1, 2)
    inside = np.ones(len(pix), dtype=bool)
    mid = op.mean(axis=0)
    for i in range(4):
        a, b = op[i], op[(i + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([-d[1], d[0]])
        if n @ (mid - a) < 0:
            n = -n
        inside &= (pu - a) @ n > margin_px
    pix = pix[inside]
    img = gray[pix[:, 1], pix[:, 0]].astype(np.float64)
    sub = refine._undistorted_block(intr, N, x0, y0, x1, y1).reshape(-1, N * N, 2)
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    c0, s0 = cu.mean(axis=0), 0.5 * float(sides.mean())
    sx, sy = ((sub[inside].reshape(-1, 2) - c0) / s0).T
    return H, img, sx, sy


@pytest.mark.parametrize("distorted", [False, True])
@pytest.mark.parametrize("fast", [True, False])
def test_tag_samples_same_bits_as_both_old_forms(distorted: bool, fast: bool,
                                                 monkeypatch) -> None:
    monkeypatch.setattr(refine, "_FAST_MODEL", fast)
    intr = openmv_h7("QVGA", distorted=distorted)
    plain = openmv_h7("QVGA", distorted=False)
    rng = np.random.default_rng(3)
    for k in range(10):
        T = tag_pose(rng.choice([0.25, 0.4, 0.6, 0.8]), rng.uniform(-50, 50),
                     *rng.uniform(-0.2, 0.2, 2))
        img = blurred_tag_image(plain, 3, EDGE, T, float(rng.choice([0.0, 0.7])), seed=k)
        c = true_corners(plain, EDGE, T) + rng.normal(0.0, 0.1, (4, 2))
        ts = refine.tag_samples(img, c, intr, 0.75)
        assert ts is not None
        side = float(np.min(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)))
        assert ts.n_sub == int(np.clip(np.ceil(8.0 / (refine.MODEL_SPACING_CELLS * side)),
                                       2, 8))
        H, im, sx, sy, sxc, syc = _old_fit_gather(img, c, intr, 0.75, ts.n_sub)
        for new, old in ((ts.H_img_q, H), (ts.img, im), (ts.sx, sx), (ts.sy, sy),
                         (ts.sx_c, sxc), (ts.sy_c, syc)):
            np.testing.assert_array_equal(new, old)
        H2, im2, sx2, sy2 = _old_cov_gather(img, c, intr, 0.75, ts.n_sub)
        for new, old in ((ts.H_img_q, H2), (ts.img, im2), (ts.sx, sx2), (ts.sy, sy2)):
            np.testing.assert_array_equal(new, old)
        fc = corner_cov.fit_covariance(img, c, 3, intr)
        assert fc is not None and fc.pixels == ts.pixels


def test_tag_samples_refuses_what_the_fit_cannot_use() -> None:
    intr = openmv_h7("QVGA", distorted=False)
    img = np.full((240, 320), 128, np.uint8)
    # the quiet zone's border leaves the image
    assert refine.tag_samples(img, np.array([[1.0, 1], [30, 1], [30, 30], [1, 30]]), intr,
                              0.75) is None
    # a tag of 6 px sides has fewer than 64 pixels inside the quiet zone's border
    assert refine.tag_samples(img, np.array([[100.0, 100], [106, 100], [106, 106],
                                             [100, 106]]), intr, 0.75) is None
