"""The exact area-integral tag images (tpods_vision.testing.exact_tags) against truths
that do not use them: the shoelace area, brute-force point sampling at 64-100 points a
pixel axis, and the closed form of a blurred, pixel-boxed straight edge."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from matplotlib.path import Path
from scipy.special import ndtr
from tpods_vision.rendering.imaging import undistort_normalised

from tpods_vision.testing.blurred_tags import tag_pose
from tpods_vision.testing.exact_tags import exact_tag_image, polygon_coverage
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.tagfamily import tag_image

EDGE = 0.056
FACE = (-0.05, 0.05, -0.038, 0.062)


def _brute_coverage(P: np.ndarray, shape: tuple[int, int], F: int) -> np.ndarray:
    H, W = shape
    xs = (np.arange(W * F) + 0.5) / F - 0.5
    ys = (np.arange(H * F) + 0.5) / F - 0.5
    X, Y = np.meshgrid(xs, ys)
    inside = Path(P).contains_points(np.column_stack([X.ravel(), Y.ravel()]))
    return inside.reshape(X.shape).reshape(H, F, W, F).mean(axis=(1, 3))


@pytest.mark.parametrize("k", range(4))
def test_polygon_coverage_area_and_point_sampling(k: int) -> None:
    rng = np.random.default_rng(k)
    c, r = rng.uniform(6, 12, 2), rng.uniform(1.5, 5)
    ang = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(3, 9))))
    P = c + r * np.column_stack([np.cos(ang), np.sin(ang)])
    cov = polygon_coverage(P, (20, 22))
    area = 0.5 * abs(np.sum(P[:, 0] * np.roll(P[:, 1], -1) - np.roll(P[:, 0], -1) * P[:, 1]))
    assert cov.sum() == pytest.approx(area, abs=1e-10)
    assert cov.min() >= -1e-12 and cov.max() <= 1 + 1e-12
    np.testing.assert_allclose(polygon_coverage(P[::-1], (20, 22)), cov, atol=1e-12)
    # point sampling at 100 x 100 a cell: error <= perimeter share / 100
    assert np.abs(cov - _brute_coverage(P, (20, 22), 100)).max() < 5e-3


def test_polygon_coverage_clips_at_the_grid() -> None:
    # a square over the grid's top-left corner: only its inside part counts
    P = np.array([[-3.0, -3.0], [1.0, -3.0], [1.0, 1.0], [-3.0, 1.0]])
    cov = polygon_coverage(P, (4, 4))
    expect = np.zeros((4, 4))
    expect[0, 0] = 1.0
    expect[0, 1] = expect[1, 0] = 0.5
    expect[1, 1] = 0.25
    np.testing.assert_allclose(cov, expect, atol=1e-12)


def test_bad_polygon_refused() -> None:
    with pytest.raises(ValueError, match="poly"):
        polygon_coverage(np.array([[0.0, 0.0], [np.nan, 1.0], [1.0, 1.0]]), (3, 3))
    intr = openmv_h7("QVGA", distorted=False)
    with pytest.raises(ValueError, match="sigma_px"):
        exact_tag_image(intr, 3, EDGE, tag_pose(0.5, 0.0), float("inf"))


def _brute_image(intr, T, sigma: float, roi, F: int = 64) -> np.ndarray:
    """F x F point samples a pixel, each undistorted, its ray cut with the tag plane and
    looked up in the tag texture / face / background; Gaussian on the sample grid."""
    x0, y0, x1, y1 = roi
    cols = x0 + (np.arange((x1 - x0) * F) + 0.5) / F - 0.5
    rows = y0 + (np.arange((y1 - y0) * F) + 0.5) / F - 0.5
    uu, vv = np.meshgrid(cols, rows)
    xy = undistort_normalised(intr, np.column_stack([uu.ravel(), vv.ravel()]))
    ray = np.column_stack([xy, np.ones(len(xy))])
    n, t = T[:3, 2], T[:3, 3]
    g = (ray * ((n @ t) / (ray @ n))[:, None] - t) @ T[:3, :3]
    cell = EDGE / 8
    tex = tag_image(3, px_per_cell=1)
    ci = np.floor(g[:, 0] / cell + 5).astype(int)
    ri = np.floor(5 - g[:, 1] / cell).astype(int)
    ins = (ci >= 0) & (ci < 10) & (ri >= 0) & (ri < 10)
    val = np.full(len(g), 60.0)
    val[(g[:, 0] >= FACE[0]) & (g[:, 0] <= FACE[1]) & (g[:, 1] >= FACE[2])
        & (g[:, 1] <= FACE[3])] = 40.0
    val[ins] = np.where(tex[ri[ins], ci[ins]] > 128, 115.0, 0.0)
    val = val.reshape(uu.shape)
    if sigma > 0:
        val = cv2.GaussianBlur(val, (0, 0), sigma * F, borderType=cv2.BORDER_REPLICATE)
    return val.reshape(y1 - y0, F, x1 - x0, F).mean(axis=(1, 3))


@pytest.mark.parametrize("distorted,sigma", [(False, 0.0), (True, 0.0), (True, 0.7)])
def test_exact_image_against_point_sampling(distorted: bool, sigma: float) -> None:
    intr = openmv_h7("QVGA", distorted=distorted)
    T = tag_pose(0.8, 20.0, 0.03, 0.17)
    P = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]]) * EDGE / 2
    tc = intr.project(P @ T[:3, :3].T + T[:3, 3])
    x0, y0 = np.floor(tc.min(axis=0)).astype(int) - 8
    x1, y1 = np.ceil(tc.max(axis=0)).astype(int) + 8
    roi = (x0, y0, x1, y1)
    ex = exact_tag_image(intr, 3, EDGE, T, sigma, black=0.0, white=115.0, face=40.0,
                         background=60.0, face_m=FACE, roi=roi)[y0:y1, x0:x1]
    bf = _brute_image(intr, T, sigma, roi)
    m = int(np.ceil(4 * sigma)) + 1
    d = (ex - bf)[m:-m, m:-m]
    # point sampling misplaces an edge by up to 1/128 px: 115 / 64 DN at most per pixel
    assert np.abs(d).max() < 1.8
    assert np.sqrt(np.mean(d ** 2)) < 0.25
    assert abs(d.mean()) < 0.05


def test_blurred_edge_closed_form() -> None:
    """A fronto-parallel tag, no distortion, 9 px cells: across the left edge of the black
    square the profile is white - (white - black) B(x - x_e) with the pixel-boxed
    Gaussian edge B(u) = int_{u-1/2}^{u+1/2} Phi(t / sigma) dt (the next edges are
    >= 9 px away: Phi(-9 / 0.7) ~ 0)."""
    intr = openmv_h7("QVGA", distorted=False)
    sigma = 0.7
    T = tag_pose(0.18, 0.0, 0.0013, -0.0021)
    P = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]]) * EDGE / 2
    tc = intr.project(P @ T[:3, :3].T + T[:3, 3])
    x0, y0 = np.floor(tc.min(axis=0)).astype(int) - 12
    x1, y1 = np.ceil(tc.max(axis=0)).astype(int) + 12
    img = exact_tag_image(intr, 3, EDGE, T, sigma, black=0.0, white=115.0, face=40.0,
                          background=60.0, face_m=FACE, roi=(x0, y0, x1, y1))
    xe = tc[0, 0]
    cell = (tc[1, 0] - tc[0, 0]) / 8
    row = int(round(tc[0, 1] + 4.5 * cell))           # the middle of a border cell
    cols = np.arange(int(xe) - 3, int(xe) + 4)

    def prim(u: np.ndarray) -> np.ndarray:          # int Phi(t / s) dt
        z = u / sigma
        return sigma * (z * ndtr(z) + np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi))

    B = prim(cols - xe + 0.5) - prim(cols - xe - 0.5)
    expect = 115.0 - 115.0 * B
    # the F = 8 sub-cell box adds (1/8)^2 / 12 px^2 to the PSF's variance (symmetric)
    np.testing.assert_allclose(img[row, cols], expect, atol=0.1)
