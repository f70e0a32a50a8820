"""The auto mode of the whole-tag fit: the default fit, and the PSF fit instead on tags
the blur test (``psf.blurred_beyond``) finds blurred beyond ``psf.BLUR_SWITCH_PX``.

Truth: the blur estimate against the PSF sigma that made exact area-integral images
(:mod:`tpods_vision.testing.exact_tags`: a Gaussian of known sigma on the pixel box, no
renderer); the switch on sharp renders (the ideal profile renders no lens blur) never
taken, so the corners are the default fit's bit for bit; on blurred renders always
taken.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tpods_vision.testing.blurred_tags import tag_pose, true_corners
from tpods_vision.testing.exact_tags import exact_tag_image
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.detection import DetectorConfig, make_detector
from tpods_vision.vision.detection.psf import (
    BLUR_SWITCH_PX,
    blurred_beyond,
    estimate_blur_px,
    refine_auto,
)
from tpods_vision.vision.detection.records import as_gray
from tpods_vision.vision.detection.refine import fit_tag_model

EDGE = 0.056
TAG = 3
INTR = openmv_h7("QVGA", distorted=True)
#: the default fit alone (the auto mode off where DetectorConfig has the switch)
_OFF = {"model_auto": False} if "model_auto" in DetectorConfig.__dataclass_fields__ else {}
RAW = make_detector(DetectorConfig(edge_refine=False, model_refine=False))
CFG = DetectorConfig(**_OFF)


def _exact(T: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    roi = (0, 0, 320, 240)
    if sigma > 0:             # only the tag's surroundings (the 8x sub-grid is costly)
        tc = true_corners(openmv_h7("QVGA", distorted=False), EDGE, T)
        (x0, y0), (x1, y1) = np.floor(tc.min(axis=0)) - 20, np.ceil(tc.max(axis=0)) + 21
        roi = (max(int(x0), 0), max(int(y0), 0), min(int(x1), 320), min(int(y1), 240))
    img = exact_tag_image(INTR, TAG, EDGE, T, sigma, black=20.0, white=230.0, face=90.0,
                          background=60.0, face_m=(-0.06, 0.06, -0.06, 0.06), roi=roi)
    noise = np.random.default_rng(seed).standard_normal(img.shape)
    return np.clip(np.round(img + noise), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("sigma", [0.0, 0.25, 0.6, 1.0, 1.5])
def test_blur_estimate_against_the_psf_that_made_the_image(sigma: float) -> None:
    """Exact images of a Gaussian PSF sigma (distorted QVGA, grey face, 1 DN noise):
    the estimate at the default fit's corners is the sigma within 0.06 px where the
    sigma is above the textures' prefilter (0.15-0.35 px, the estimate's floor) and
    below the switch otherwise, and the test's answer is sigma > BLUR_SWITCH_PX."""
    n = 0
    for i, (r, yaw) in enumerate([(0.3, 0), (0.45, 30), (0.6, -40), (0.8, 15)]):
        T = tag_pose(r, yaw, 0.1 * (i - 1.5), -0.05)
        img = _exact(T, sigma, i)
        for d in RAW.detect(img, intrinsics=INTR):
            c = fit_tag_model(img, d.corners_px, d.tag_id, INTR)
            est = estimate_blur_px(img, c, d.tag_id, INTR)
            if sigma > BLUR_SWITCH_PX:
                assert abs(est - sigma) < 0.06, (r, yaw, est)
            else:
                assert est < BLUR_SWITCH_PX - 0.03, (r, yaw, est)
            assert blurred_beyond(img, c, d.tag_id, INTR) == (sigma > BLUR_SWITCH_PX)
            n += 1
    assert n >= (2 if sigma > 1 else 3)       # AprilTag misses some 1.5 px-blurred tags


def _renders(sigma: float, scenes: int):
    from tpods_vision.rendering.renderer import RenderConfig, Renderer
    from tpods_vision.rendering.scene import ModuleState, SceneConfig

    from tpods_vision.vision.optics import OpticsConfig

    cfg = RenderConfig.load()
    if sigma > 0:
        cfg = replace(cfg, optics=OpticsConfig(psf_sigma_px=sigma))
    r = Renderer(cfg)
    rng = np.random.default_rng(5)
    for i in range(scenes):
        d = [0.25, 0.4, 0.55, 0.8][i % 4]
        sc = SceneConfig(seed=500 + i, modules=(ModuleState(0, 0, 0), ModuleState(
            d + 0.1, rng.uniform(-0.06, 0.06), 180 + rng.uniform(-35, 35))))
        yield r.intrinsics, as_gray(r.render(sc, 0.1 * i).images["m0/+x"])


def test_sharp_renders_never_switch_and_keep_the_default_bits() -> None:
    """The ideal profile's renders (no lens blur): no tag is switched, and the auto
    mode's corners are the default detector's bit for bit."""
    default = make_detector(CFG)
    n = 0
    for intr, img in _renders(0.0, 8):
        ref = {d.tag_id: d.corners_px for d in default.detect(img, intrinsics=intr)}
        for d in RAW.detect(img, intrinsics=intr):
            c = fit_tag_model(img, d.corners_px, d.tag_id, intr)
            assert not blurred_beyond(img, c, d.tag_id, intr)
            x = refine_auto(img, d, intr, CFG)
            assert x is not None and x.fit is None
            assert np.array_equal(x.corners_px, ref[d.tag_id])
            n += 1
    assert n >= 8


@pytest.mark.parametrize("sigma", [0.7, 1.5])
def test_blurred_renders_switch_to_the_psf_fit(sigma: float) -> None:
    """Renders with a lens PSF of sigma 0.7 / 1.5 px: every tag the PSF fit keeps comes
    back with its fit (switched), its estimated sigma within 0.1 px of the render's."""
    n = 0
    for intr, img in _renders(sigma, 4):
        for d in RAW.detect(img, intrinsics=intr):
            x = refine_auto(img, d, intr, CFG)
            if x is None:             # the PSF fit dropped it (failed or occluded)
                continue
            assert x.fit is not None
            assert abs(x.fit.sigma_px - sigma) < 0.1
            n += 1
    assert n >= 2                 # AprilTag finds few of the far tags at 1.5 px


def test_untestable_tags_are_not_switched() -> None:
    """Corners that cannot be modelled (NaN, too small, off the image) give no switch
    and no estimate."""
    img = _exact(tag_pose(0.4, 0), 1.0, 0)
    bad = [np.full((4, 2), np.nan), np.array([[10, 10], [14, 10], [14, 14], [10, 14.0]]),
           np.array([[-5, -5], [20, -5], [20, 20], [-5, 20.0]])]
    for c in bad:
        assert not blurred_beyond(img, c, TAG, INTR)
        assert np.isnan(estimate_blur_px(img, c, TAG, INTR))
