"""Tag corners under optical blur and occlusion: the PSF-aware whole-tag fit.

Independent truth: tag images not made by the project's renderer
(:mod:`tpods_vision.testing.blurred_tags`: the tag36h11 texture with its 1-cell white
quiet zone on a grey module face, warped at 8x with ``cv2.warpPerspective`` through an
exact pinhole, blurred with ``cv2.GaussianBlur`` (the lens PSF), area-averaged to
pixels, 1 DN noise, 8 bit). Range bias per metre is the
single-tag IPPE range from the fitted corners against the true range, in mm per m.
Rendered images (``Renderer`` with ``RenderConfig.optics``) are the second check.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from tpods_vision.testing.blurred_tags import blurred_tag_image, corner_occluder, tag_pose
from tpods_vision.testing.blurred_tags import true_corners as _true_corners
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.detection import DetectorConfig, make_detector
from tpods_vision.vision.detection.psf import fit_tag_psf
from tpods_vision.vision.rig import tag_corners_g

EDGE = 0.056
INTR = openmv_h7("QVGA", distorted=False)
TAG = 3


def synth(T_c_g: np.ndarray, sigma_px: float, seed: int,
          occluder: np.ndarray | None = None) -> np.ndarray:
    return blurred_tag_image(INTR, TAG, EDGE, T_c_g, sigma_px, seed, occluder=occluder)


def true_corners(T_c_g: np.ndarray) -> np.ndarray:
    return _true_corners(INTR, EDGE, T_c_g)


def range_error_per_m(corners: np.ndarray, T_c_g: np.ndarray) -> float:
    _, _, tv = cv2.solvePnP(tag_corners_g(EDGE), corners.reshape(-1, 1, 2), INTR.K, None,
                            flags=cv2.SOLVEPNP_IPPE_SQUARE)
    r_true = float(np.linalg.norm(T_c_g[:3, 3]))
    return (float(np.linalg.norm(tv)) - r_true) / r_true * 1000.0


POSES = [(r, yaw, dx, dy) for r in (0.3, 0.5) for yaw in (0, 30, 50)
         for dx, dy in ((0.12, -0.08), (-0.2, 0.1))]

#: the default whole-tag fit alone: the auto mode (a PSF re-fit of blurred tags) off
#: where DetectorConfig has it
_OFF = {"model_auto": False} if "model_auto" in DetectorConfig.__dataclass_fields__ else {}
EDGE_DET = make_detector(DetectorConfig(model_refine=False))
OLD_FIT = make_detector(DetectorConfig(**_OFF))


@pytest.mark.parametrize("sigma", [0.7, 1.5])
def test_range_unbiased_under_blur_independent_images(sigma: float) -> None:
    new, old = [], []
    for i, (r, yaw, dx, dy) in enumerate(POSES):
        T = tag_pose(r, yaw, dx, dy)
        img = synth(T, sigma, seed=i)
        ds = [x for x in EDGE_DET.detect(img) if x.tag_id == TAG]
        os_ = [x for x in OLD_FIT.detect(img) if x.tag_id == TAG]
        if not ds or not os_:            # AprilTag misses some blurred oblique tags
            continue
        f = fit_tag_psf(img, ds[0].corners_px, TAG)
        assert f.ok, f.status
        assert abs(f.sigma_px - sigma) < 0.03
        assert np.max(np.linalg.norm(f.corners_px - true_corners(T), axis=1)) < 0.1
        new.append(range_error_per_m(f.corners_px, T))
        old.append(range_error_per_m(os_[0].corners_px, T))
    assert len(new) >= 6
    bias, se = np.mean(new), np.std(new) / np.sqrt(len(new))
    assert abs(bias) < 0.5, (bias, se)
    # the fixed-blur fit that assumes white beyond the quiet zone, on the same images
    assert np.mean(old) > abs(bias) + 1.0, (np.mean(old), bias)


def test_sharp_images_unbiased() -> None:
    errs = []
    for i, (r, yaw, dx, dy) in enumerate(POSES[::2]):
        T = tag_pose(r, yaw, dx, dy)
        img = synth(T, 0.0, seed=100 + i)
        (d,) = [x for x in EDGE_DET.detect(img) if x.tag_id == TAG]
        f = fit_tag_psf(img, d.corners_px, TAG)
        # below the detector's hand-over to the fixed-blur fit (the PSF estimate of a
        # sharp tag is bounded below by the model textures' prefilter, <= 0.34 px)
        assert not f.failed and f.sigma_px < DetectorConfig().psf_sharp_px
        errs.append(range_error_per_m(f.corners_px, T))
    assert abs(np.mean(errs)) < 0.5


@pytest.mark.parametrize("sigma", [0.0, 0.7, 1.5])
def test_occluded_corner_recovered_or_dropped(sigma: float) -> None:
    """Detector with the PSF fit, one tag corner cut off by something in front: the tag
    comes back with every corner within 0.2 px of the truth, or not at all (never with
    AprilTag's / the edge fit's corner, here up to 4.5 px off). With occluded = "keep"
    the homography's corner comes back with its variance raised by 0.15^2 px^2."""
    det_drop = make_detector(DetectorConfig(model_psf=True))
    det_keep = make_detector(DetectorConfig(model_psf=True, occluded="keep"))
    rng = np.random.default_rng(7)
    seen = returned = 0
    for k in range(8):
        T = tag_pose(rng.choice([0.3, 0.5]), rng.uniform(-40, 40), *rng.uniform(-0.2, 0.2, 2))
        tc = true_corners(T)
        img = synth(T, sigma, seed=k, occluder=corner_occluder(tc, k % 4, (0.15, 0.25)[k % 2]))
        if not [x for x in EDGE_DET.detect(img) if x.tag_id == TAG]:
            continue
        seen += 1
        for x in det_drop.detect(img):
            if x.tag_id == TAG:
                returned += 1
                assert x.fit is not None and x.fit.status == "ok"
                assert np.linalg.norm(x.corners_px - tc, axis=1).max() < 0.2
        for x in det_keep.detect(img):
            if x.tag_id == TAG and x.fit.status == "occluded":
                err = np.linalg.norm(x.corners_px - tc, axis=1)
                assert err.max() < 0.3, err
                j = int(np.argmax(x.fit.corner_outliers))
                assert x.corner_cov[2 * j, 2 * j] > 0.15 ** 2
    assert seen >= 4


@pytest.mark.parametrize("noise", [1.0, 4.0])
def test_corner_covariance_predicts_scatter(noise: float) -> None:
    """The fit's corner covariance without its floor against the scatter over noise
    draws at one pose (the statistical part), and with the default 0.02 px floor
    against the mean squared error (scatter plus the fit's systematic error)."""
    T = tag_pose(0.5, 30, 0.05, 0.02)
    tc = true_corners(T)
    errs, pred, pred_f = [], [], []
    for seed in range(24):
        img = synth(T, 0.7, seed=1000 + seed)
        if noise > 1:
            extra = np.random.default_rng(seed).standard_normal(img.shape) * np.sqrt(
                noise ** 2 - 1.0)
            img = np.clip(np.round(img + extra), 0, 255).astype(np.uint8)
        (d,) = [x for x in EDGE_DET.detect(img) if x.tag_id == TAG]
        f = fit_tag_psf(img, d.corners_px, TAG, floor_px=0.0)
        errs.append((f.corners_px - tc).ravel())
        pred.append(np.diag(f.corner_cov))
        pred_f.append(np.diag(fit_tag_psf(img, d.corners_px, TAG).corner_cov))
    errs = np.array(errs)
    ratio = np.mean(errs.var(axis=0, ddof=1)) / np.mean(pred)
    assert 0.5 < ratio < 2.0, (ratio, np.sqrt(np.mean(errs.var(axis=0))), np.sqrt(np.mean(pred)))
    mse = np.mean(errs ** 2)
    assert mse < 2.0 * np.mean(pred_f), (np.sqrt(mse), np.sqrt(np.mean(pred_f)))


def test_failed_fit_reports_failure() -> None:
    img = np.full((240, 320), 128, np.uint8)
    f = fit_tag_psf(img, np.array([[100.0, 100], [130, 100], [130, 130], [100, 130]]), TAG)
    assert f.failed
    edge = fit_tag_psf(img, np.array([[1.0, 1], [30, 1], [30, 30], [1, 30]]), TAG)
    assert edge.status == "failed:border"


@pytest.fixture(scope="module")
def renderers():
    from tpods_vision.rendering.renderer import RenderConfig, Renderer

    from tpods_vision.vision.optics import OpticsConfig

    base = RenderConfig.load()
    # sensor noise off: it only adds scatter to a bias measurement (vignetting,
    # distortion, 8-bit quantisation and the 2x2 supersampling stay)
    base = replace(base, sensor=replace(base.sensor, shot_noise=False, read_noise_e=0.0))
    return {s: Renderer(replace(base, optics=OpticsConfig(psf_sigma_px=s))) for s in (0.7, 1.5)}


@pytest.mark.parametrize("sigma", [0.7, 1.5])
def test_range_unbiased_on_rendered_blur(renderers, sigma: float) -> None:
    """The project's renderer with RenderConfig.optics.psf_sigma_px = sigma (distorted
    QVGA, sensor effects but noise): IPPE range from the fitted corners against IPPE range
    from the true corners (same solver, so only the corners differ)."""
    from tpods_vision.rendering.scene import ModuleState, SceneConfig

    r = renderers[sigma]
    intr = r.intrinsics
    rng = np.random.default_rng(11)
    errs, sig = [], []

    def rng_of(c: np.ndarray) -> float:
        _, _, tv = cv2.solvePnP(tag_corners_g(EDGE), c.reshape(-1, 1, 2), intr.K, intr.D,
                                flags=cv2.SOLVEPNP_IPPE_SQUARE)
        return float(np.linalg.norm(tv))

    for i in range(16):
        d = rng.choice([0.25, 0.35, 0.45])
        sc = SceneConfig(seed=i, modules=(ModuleState(0, 0, 0), ModuleState(
            d + 0.1, rng.uniform(-0.05, 0.05), 180 + rng.uniform(-35, 35))))
        out = r.render(sc, 0.1 * i)
        img = out.images["m0/+x"]
        cam = next(c for c in out.truth["cameras"] if c["name"] == "m0/+x")
        for tg in cam["tags"]:
            if not tg["visible"] or tg["module"] != 1:
                continue
            ds = [x for x in EDGE_DET.detect(img, intrinsics=intr) if x.tag_id == tg["id"]]
            if not ds:
                continue
            f = fit_tag_psf(img, ds[0].corners_px, tg["id"], intr)
            if f.failed:
                continue
            r0 = rng_of(np.asarray(tg["corners_px"]))
            errs.append((rng_of(f.corners_px) - r0) / r0 * 1000.0)
            sig.append(f.sigma_px)
    assert len(errs) >= 8
    assert abs(np.mean(errs)) < 0.5, (np.mean(errs), np.std(errs) / np.sqrt(len(errs)))
    # the rendered PSF plus the renderer's own softness (its 2x2 box: ~0.1 px)
    assert abs(np.median(sig) - sigma) < 0.1


@pytest.mark.parametrize("start", ["edge", "apriltag"])
def test_model_fit_failure_dropped_on_request(start: str) -> None:
    """The default whole-tag fit hands back its input when it cannot fit (here: a cut
    corner pulls the start corners 1.5-2 px off and the fit may not move that far): with
    model_failure = "keep" (default) the edge-fit corners come back silently, with
    "drop" the tag does not. ``model_start`` picks the fit's start corners (the edge
    fit's, or AprilTag's)."""
    from tpods_vision.vision.detection.refine import fit_tag_model

    keep = make_detector(DetectorConfig(model_start=start, **_OFF))
    drop = make_detector(DetectorConfig(model_failure="drop", model_start=start, **_OFF))
    first = EDGE_DET if start == "edge" else make_detector(
        DetectorConfig(model_refine=False, edge_refine=False))
    rng = np.random.default_rng(7)
    failures = 0
    for k in range(8):
        T = tag_pose(rng.choice([0.3, 0.5]), rng.uniform(-40, 40), *rng.uniform(-0.2, 0.2, 2))
        tc = true_corners(T)
        img = synth(T, 0.0, seed=k, occluder=corner_occluder(tc, k % 4, 0.25))
        c0 = [x for x in first.detect(img) if x.tag_id == TAG]
        if not c0:
            continue
        failed = np.array_equal(fit_tag_model(img, c0[0].corners_px, TAG),
                                c0[0].corners_px)
        failures += failed
        kept = [x for x in keep.detect(img) if x.tag_id == TAG]
        d_ids = [x.tag_id for x in drop.detect(img)]
        assert kept
        if failed:      # the edge fit's corners come back
            edge = [x for x in EDGE_DET.detect(img) if x.tag_id == TAG]
            np.testing.assert_array_equal(kept[0].corners_px, edge[0].corners_px)
        assert (TAG in d_ids) == (not failed)
    assert failures >= 1


def _exact_views(range_m: float, sigma: float, background: float, n: int):
    """(T_c_g, true corners, 8-bit image) of one tag on exact area-integral images
    (tpods_vision.testing.exact_tags; distorted QVGA, 1 DN noise) moved over a pixel in
    ``n`` steps: the rig's grey face above and beside the tag, 3 mm of it below, then
    ``background``."""
    from tpods_vision.testing.exact_tags import exact_tag_image

    intr = openmv_h7("QVGA", distorted=True)
    quad = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]]) * EDGE / 2
    for k in range(n):
        T = tag_pose(range_m, 0.0, 0.02 + k / n * 0.9 / intr.fx, 0.05 + k / n * 1.3 / intr.fy)
        tc = intr.project(quad @ T[:3, :3].T + T[:3, 3])
        x0, y0 = np.floor(tc.min(axis=0)).astype(int) - 14
        x1, y1 = np.ceil(tc.max(axis=0)).astype(int) + 14
        img = exact_tag_image(intr, TAG, EDGE, T, sigma, black=0.0, white=115.0, face=40.0,
                              background=background, face_m=(-0.05, 0.05, -0.038, 0.062),
                              roi=(x0, y0, x1, y1))
        noise = np.random.default_rng(k).standard_normal(img.shape)
        yield T, tc, np.clip(np.round(img + noise), 0, 255).astype(np.uint8)


def _side_offsets(c: np.ndarray, tc: np.ndarray) -> list[float]:
    """Outward offset of each side of ``c`` from the true square ``tc`` (top, right,
    bottom, left) [px]: the mean of its two corners' errors along the outward normal."""
    out = []
    for i in range(4):
        a, b = tc[i], tc[(i + 1) % 4]
        n = np.array([b[1] - a[1], a[0] - b[0]]) / np.linalg.norm(b - a)
        n = n if n @ (0.5 * (a + b) - tc.mean(axis=0)) > 0 else -n
        out.append(float(0.5 * ((c[i] - a) + (c[(i + 1) % 4] - b)) @ n))
    return out


def test_psf_fit_independent_of_subpixel_phase() -> None:
    """Exact area-integral images of one tag at 0.8 m, sigma 0.7 px, moved over a pixel
    in 8 steps: the fitted sides' offsets do not follow the sub-sample phase (with
    point-sampled model textures they swung +-0.02-0.03 px, corner RMS 0.036 px) and
    the range is unbiased."""
    intr = openmv_h7("QVGA", distorted=True)
    offs, rms, bias = [], [], []
    for T, tc, g in _exact_views(0.8, 0.7, 60.0, 8):
        start = tc + np.array([[0.2, -0.1], [-0.1, 0.15], [0.1, 0.2], [-0.2, -0.1]])
        f = fit_tag_psf(g, start, TAG, intr)
        assert f.ok, f.status
        assert abs(f.sigma_px - 0.7) < 0.03
        c = f.corners_px
        offs.append(_side_offsets(c, tc))
        rms.append(np.sqrt(np.mean(np.sum((c - tc) ** 2, axis=1))))
        r0 = np.linalg.norm(T[:3, 3])
        _, _, tv = cv2.solvePnP(tag_corners_g(EDGE), c.reshape(-1, 1, 2), intr.K, intr.D,
                                flags=cv2.SOLVEPNP_IPPE_SQUARE)
        bias.append((np.linalg.norm(tv) - r0) / r0 * 1000.0)
    offs = np.array(offs)
    assert np.all(offs.std(axis=0) < 0.008), offs.std(axis=0)
    assert np.sqrt(np.mean(np.square(rms))) < 0.02
    assert abs(np.mean(bias)) < 0.3, bias


@pytest.mark.parametrize("sides", [False, True])
def test_psf_fit_surround_per_side(sides: bool, monkeypatch) -> None:
    """The rig's surround on exact images (sigma 1.5 px, 0.45 m): the grey face above and
    beside the tag, only 3 mm of it below, then a bright table. With one surround level
    per side no side moves more than 0.006 px; with one level for all the lower side
    moves outward (what per-side levels remove)."""
    from tpods_vision.vision.detection import psf

    monkeypatch.setattr(psf, "PSF_SURROUND_SIDES", sides)
    intr = openmv_h7("QVGA", distorted=True)
    offs = []
    for _, tc, g in _exact_views(0.45, 1.5, 120.0, 4):
        f = fit_tag_psf(g, tc + 0.1, TAG, intr)
        assert f.ok, f.status
        offs.append(_side_offsets(f.corners_px, tc))
    mean = np.mean(offs, axis=0)
    if sides:
        assert np.all(np.abs(mean) < 0.006), mean
    else:
        assert mean[2] > 0.008, mean
