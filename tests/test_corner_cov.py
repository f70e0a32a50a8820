"""The whole-tag fit's corner covariance (tpods_vision.vision.corner_cov) against an
independent truth: the spread of the fitted corners over independent pixel-noise
realisations of one rendered geometry; the pose stage's "fit" covariance wiring."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tpods_vision.testing.planar_tags import render_planar_tags
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.corner_cov import fit_covariance
from tpods_vision.vision.detection.refine import fit_tag_model
from tpods_vision.vision.rig import tag_corners_g

FACING = np.diag([1.0, -1.0, -1.0])
EDGE = 0.056


def _geometry(z, yaw_deg):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix() @ FACING
    T[:3, 3] = [0.02, -0.01, z]
    return T


@pytest.mark.parametrize("z,yaw,noise", [
    (0.5, 0.0, 4.0),
    pytest.param(0.8, 20.0, 4.0, marks=pytest.mark.slow),
    pytest.param(0.35, 30.0, 8.0, marks=pytest.mark.slow)])
def test_fit_covariance_matches_noise_spread(z, yaw, noise):
    cam = openmv_h7("QVGA")
    T = _geometry(z, yaw)
    true = cam.project(tag_corners_g(EDGE) @ T[:3, :3].T + T[:3, 3])
    clean = render_planar_tags(cam, [(3, EDGE, T)], supersample=8).astype(np.float64)
    rng = np.random.default_rng(11)
    n = 32
    fits, covs = [], []
    for _ in range(n):
        img = np.clip(np.round(clean + rng.normal(0.0, noise, clean.shape)), 0, 255)
        img = img.astype(np.uint8)
        c = fit_tag_model(img, true + rng.normal(0.0, 0.1, true.shape), 3, cam)
        fc = fit_covariance(img, c, 3, cam)
        assert fc is not None and fc.dof > 100
        # the residual sigma is the pixel noise (8-bit rounding included) and the
        # little the model leaves unexplained
        assert 0.95 * noise < fc.noise_grey < 1.3 * noise
        fits.append(c.ravel())
        covs.append(fc.corner_cov)
    spread = np.cov(np.array(fits).T)          # the independent truth (8 x 8)
    pred = np.mean(covs, axis=0)
    # total variance within the sampling error of 32 realisations and the fit's stop
    ratio = np.trace(spread) / np.trace(pred)
    assert 0.45 < ratio < 1.5, ratio
    # per coordinate, the predicted standard deviations follow the observed ones
    sd_o, sd_p = np.sqrt(np.diag(spread)), np.sqrt(np.diag(pred))
    assert np.all(sd_p < 2.0 * sd_o) and np.all(sd_p > 0.6 * sd_o)
    # the floor adds floor^2 on the diagonal, nothing else
    img = np.clip(np.round(clean), 0, 255).astype(np.uint8)
    a = fit_covariance(img, true, 3, cam)
    b = fit_covariance(img, true, 3, cam, floor_px=0.02)
    np.testing.assert_allclose(b.corner_cov - a.corner_cov, 0.02 ** 2 * np.eye(8), atol=1e-15)


def test_fit_covariance_grows_with_noise_and_range():
    cam = openmv_h7("QVGA")
    rng = np.random.default_rng(3)
    out = {}
    for z in (0.35, 0.8):
        T = _geometry(z, 0.0)
        true = cam.project(tag_corners_g(EDGE) @ T[:3, :3].T + T[:3, 3])
        clean = render_planar_tags(cam, [(3, EDGE, T)], supersample=8).astype(np.float64)
        for noise in (2.0, 8.0):
            img = np.clip(np.round(clean + rng.normal(0, noise, clean.shape)), 0, 255)
            fc = fit_covariance(img.astype(np.uint8), true, 3, cam)
            out[(z, noise)] = np.trace(fc.corner_cov)
    assert out[(0.35, 8.0)] > 4 * out[(0.35, 2.0)]          # ~ noise^2
    assert out[(0.8, 8.0)] > out[(0.35, 8.0)]               # fewer pixels, shorter edges


def test_fit_covariance_refuses_what_it_cannot_take():
    cam = openmv_h7("QVGA")
    img = np.full((cam.height, cam.width), 128, np.uint8)
    tiny = np.array([[10.0, 10.0], [14.0, 10.0], [14.0, 14.0], [10.0, 14.0]])
    assert fit_covariance(img, tiny, 3, cam) is None                  # too small
    edge = np.array([[-5.0, 40.0], [30.0, 40.0], [30.0, 75.0], [-5.0, 75.0]])
    assert fit_covariance(img, edge, 3, cam) is None                  # off the image
    assert fit_covariance(img, np.full((4, 2), np.nan), 3, cam) is None



def test_pose_stage_fit_covariance():
    from dataclasses import replace

    from tpods_vision.vision.frames import CameraFrame
    from tpods_vision.vision.pose import PoseConfig, PoseEstimator, build_tag_map

    cam = openmv_h7("QVGA")
    tag_map = build_tag_map(2)
    tid = next(t for t, (mod, _) in tag_map.items() if mod == 1)
    T = _geometry(0.45, 15.0)
    rng = np.random.default_rng(4)
    img = render_planar_tags(cam, [(tid, tag_map[tid][1].edge_m, T)], supersample=8,
                             noise_std=3.0, rng=rng)
    frame = CameraFrame(0, "m0/+x", img, 0.0, cam, np.eye(4))
    fixed = PoseEstimator(PoseConfig(), tag_map)
    fit = PoseEstimator(replace(PoseConfig(), corner_covariance="fit",
                                corner_floor_px=0.01), tag_map)
    assert fit.cfg.pnp.covariance == "measured" and fixed.cfg.pnp.covariance == "fixed"
    dets = fit.detect([frame], 0)
    assert [d.tag_id for d in dets["m0/+x"]] == [tid]
    o_fix = fixed.observations([frame], dets)[1][0]
    o_fit = fit.observations([frame], dets)[1][0]
    assert o_fix.corner_cov is None
    want = fit_covariance(img, dets["m0/+x"][0].corners_px, tid, cam, 0.01).corner_cov
    np.testing.assert_array_equal(o_fit.corner_cov, want)
    # a measured covariance, far below the fixed 0.1 px
    assert np.all(np.diag(o_fit.corner_cov) < 0.05 ** 2)
    (m,) = fit.solve({1: [o_fit]}, 0.0)
    (mf,) = fixed.solve({1: [o_fix]}, 0.0)
    assert np.trace(m.best.cov3) < 0.2 * np.trace(mf.best.cov3)
