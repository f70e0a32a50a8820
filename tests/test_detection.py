"""Tag detection: pixel convention, corner order, corner accuracy, ROI search, bad images.

Ground truth is independent of the detectors: tag corners projected with
cv2.projectPoints (CameraIntrinsics.project) of the pose used to render the image.
Images come from tpods_vision.testing.planar_tags.render_planar_tags (homography warp of
the tag36h11 texture,
supersampled and box-filtered, through the lens distortion).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tpods_vision.geometry import make_transform
from tpods_vision.testing.planar_tags import render_planar_tags
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.detection import (
    APRILTAG_TO_ARUCO,
    AprilTagDetector,
    ArucoDetector,
    DetectorConfig,
    RoiConfig,
    RoiTracker,
    make_detector,
    merge_boxes,
)
from tpods_vision.vision.detection.backends import pupil_detector
from tpods_vision.vision.rig import tag_corners_g

FACING = np.diag([1.0, -1.0, -1.0])  # tag x = camera x, tag y up = -camera y, z to camera
EDGE = 0.056


def tag_pose(rng: np.random.Generator, z: float, roll_deg: float | None = None,
             tilt_deg: float = 30.0) -> np.ndarray:
    """T_c_tag: tag at depth z, random lateral offset, yaw/pitch tilt and roll."""
    roll = rng.uniform(-180, 180) if roll_deg is None else roll_deg
    R = Rotation.from_euler("zyx", [roll, rng.uniform(-tilt_deg, tilt_deg),
                                    rng.uniform(-tilt_deg / 2, tilt_deg / 2)],
                            degrees=True).as_matrix()
    t = np.array([rng.uniform(-0.15, 0.15) * z, rng.uniform(-0.1, 0.1) * z, z])
    return make_transform(R @ FACING, t)


def truth_corners(cam, T_c_t, edge=EDGE):
    return cam.project(tag_corners_g(edge) @ T_c_t[:3, :3].T + T_c_t[:3, 3])


def test_apriltag_reports_pixel_centres_at_half_and_detector_shifts_them(rng):
    """Raw AprilTag corners sit +0.5 px from the OpenCV-convention truth; ours do not."""
    cam = openmv_h7("QVGA", distorted=False)
    raw_det = pupil_detector("tag36h11", quad_decimate=1.0)  # raw pupil-apriltags
    ours = AprilTagDetector(DetectorConfig(edge_refine=False))  # the shift alone
    raw_err, our_err = [], []
    for _ in range(12):
        T = tag_pose(rng, rng.uniform(0.3, 0.5))
        img = render_planar_tags(cam, [(3, EDGE, T)])
        truth = truth_corners(cam, T)
        (r,) = raw_det.detect(img)
        raw_err.append(np.asarray(r.corners)[list(APRILTAG_TO_ARUCO)] - truth)
        (d,) = ours.detect(img)
        our_err.append(d.corners_px - truth)
    raw_mean = np.mean(raw_err, axis=(0, 1))
    our_mean = np.mean(our_err, axis=(0, 1))
    # The raw bias is +0.5 px in u and v (AprilTag's pixel centre at i + 0.5) ...
    np.testing.assert_allclose(raw_mean, [0.5, 0.5], atol=0.06)
    # ... and after the -0.5 px correction the corners are unbiased.
    assert np.all(np.abs(our_mean) < 0.06), our_mean


@pytest.mark.parametrize("backend", ["apriltag", "aruco"])
def test_corner_order_is_aruco_tl_tr_br_bl_at_every_roll(backend, rng):
    """Corner k of a detection is tag corner k (rig.tag_corners_g) for any in-plane roll."""
    cam = openmv_h7("QVGA", distorted=False)
    det = make_detector(DetectorConfig(backend=backend))
    for roll in (0.0, 90.0, 180.0, -90.0, 37.0, -143.0):
        T = tag_pose(rng, 0.35, roll_deg=roll, tilt_deg=20.0)
        img = render_planar_tags(cam, [(11, EDGE, T)])
        (d,) = det.detect(img, camera="c")
        assert d.tag_id == 11 and d.camera == "c"
        err = np.hypot(*(d.corners_px - truth_corners(cam, T)).T)
        assert err.max() < 1.0, (roll, err)


def test_apriltag_corner_accuracy_with_distortion(rng):
    """Corner RMS <= 0.15 px (the issue's goal) at 0.3-0.6 m on distorted QVGA frames."""
    cam = openmv_h7("QVGA", distorted=True)
    det = AprilTagDetector()
    errs = []
    for i in range(4):
        T = tag_pose(rng, 0.3 + 0.1 * i)
        img = render_planar_tags(cam, [(i, EDGE, T)], supersample=3)
        (d,) = det.detect(img)
        errs.append(d.corners_px - truth_corners(cam, T))
    rms = float(np.sqrt(np.mean(np.sum(np.square(errs), axis=-1))))
    assert rms <= 0.15, rms


def test_edge_refinement_improves_corners_and_uses_the_lens_model(rng):
    """Edge-line refinement beats AprilTag's corners; with distortion it needs the
    intrinsics (edges are straight only after undistortion)."""
    cam = openmv_h7("QVGA", distorted=True)
    plain = AprilTagDetector(DetectorConfig(edge_refine=False))
    refined = AprilTagDetector()
    e_plain, e_ref, e_noK = [], [], []
    for i in range(4):
        T = tag_pose(rng, 0.3 + 0.05 * i)
        T[0, 3] = 0.25 * T[2, 3] * (1 if i % 2 else -1)   # towards the image edge
        img = render_planar_tags(cam, [(i, EDGE, T)], supersample=3, noise_std=1.0, rng=rng)
        truth = truth_corners(cam, T)
        e_plain.append(plain.detect(img)[0].corners_px - truth)
        e_ref.append(refined.detect(img, intrinsics=cam)[0].corners_px - truth)
        e_noK.append(refined.detect(img)[0].corners_px - truth)
    rms = [float(np.sqrt(np.mean(np.sum(np.square(e), axis=-1))))
           for e in (e_plain, e_ref, e_noK)]
    assert rms[1] < 0.7 * rms[0], rms
    assert rms[1] < rms[2], rms
    assert rms[1] < 0.1, rms


def test_aruco_backend_is_less_exact_but_unbiased(rng):
    cam = openmv_h7("QVGA", distorted=False)
    det = ArucoDetector()
    errs = []
    for _ in range(8):
        T = tag_pose(rng, rng.uniform(0.3, 0.5))
        (d,) = det.detect(render_planar_tags(cam, [(5, EDGE, T)]))
        errs.append(d.corners_px - truth_corners(cam, T))
    e = np.asarray(errs)
    assert float(np.sqrt(np.mean(np.sum(e ** 2, axis=-1)))) < 0.8
    assert np.all(np.abs(e.mean(axis=(0, 1))) < 0.15)


def test_rgb_and_gray_give_the_same_corners(rng):
    cam = openmv_h7("QVGA", distorted=False)
    img = render_planar_tags(cam, [(2, EDGE, tag_pose(rng, 0.4))])
    rgb = np.repeat(img[:, :, None], 3, axis=2)
    (a,) = AprilTagDetector().detect(img)
    (b,) = AprilTagDetector().detect(rgb)
    np.testing.assert_allclose(a.corners_px, b.corners_px, atol=1e-9)


@pytest.mark.parametrize("backend", ["apriltag", "aruco"])
@pytest.mark.parametrize("image", [
    np.zeros((0, 0), np.uint8),                 # empty
    np.zeros((240, 320), np.uint8),             # black
    np.full((240, 320), 255, np.uint8),         # saturated
    np.full((240, 320, 3), 255, np.uint8),      # saturated RGB
    np.zeros((3, 3), np.uint8),                 # too small
    np.zeros((240, 320, 4), np.uint8),          # 4 channels
    np.zeros((240, 320), np.float32),           # float (converted: black)
], ids=["empty", "black", "saturated", "saturated_rgb", "tiny", "rgba", "float"])
def test_degenerate_images_return_no_detections(backend, image):
    det = make_detector(DetectorConfig(backend=backend))
    assert det.detect(image) == []
    assert det.detect(image, rois=[(0, 0, 50, 50)]) == []


@pytest.mark.parametrize("backend", ["apriltag", "aruco"])
def test_unsupported_images_are_refused(backend):
    """Not an image (wrong rank or dtype): an error, not "no detections"
    (tests/test_hardening_vision.py has the converted types and messages)."""
    det = make_detector(DetectorConfig(backend=backend))
    with pytest.raises(ValueError, match="shape"):
        det.detect(np.zeros((2, 240, 320), np.uint8)[None])


def test_wrong_sized_image_returns_nothing_through_the_tracker(rng):
    cam = openmv_h7("QVGA", distorted=False)
    img = render_planar_tags(cam.scaled(640, 480), [(2, EDGE, tag_pose(rng, 0.4))])
    tr = RoiTracker(AprilTagDetector())
    assert AprilTagDetector().detect(img)            # the VGA image does contain a tag
    assert tr.detect(img, "c", intrinsics=cam) == []  # but it is not this camera's size


def test_merge_boxes_clips_and_merges():
    out = merge_boxes([(-5, -5, 20, 20), (10, 10, 40, 30), (100, 100, 130, 140),
                       (300, 200, 400, 300)], 320, 240)
    assert sorted(out) == [(0, 0, 40, 30), (100, 100, 130, 140), (300, 200, 320, 240)]


def test_roi_search_matches_full_frame_and_recovers_on_loss(rng):
    """ROI corners equal full-frame corners; a lost tag triggers a same-frame full search."""
    cam = openmv_h7("QVGA", distorted=False)
    det = AprilTagDetector()
    tr = RoiTracker(det, RoiConfig(full_frame_every=5))
    T = tag_pose(rng, 0.4, tilt_deg=15.0)
    T2 = tag_pose(rng, 0.5, tilt_deg=15.0)
    T2[0, 3] = -T[0, 3] - np.sign(T[0, 3]) * 0.05
    frames = []
    for k in range(6):
        Tk = T.copy()
        Tk[0, 3] += 0.0005 * k                   # slow drift: last detections predict well
        frames.append(render_planar_tags(cam, [(1, EDGE, Tk), (4, EDGE, T2)]))
    for k, img in enumerate(frames):
        full = det.detect(img)
        got = tr.detect(img, "c")
        assert [d.tag_id for d in got] == [1, 4]
        for a, b in zip(got, full, strict=True):
            assert np.abs(a.corners_px - b.corners_px).max() < 0.05, k
    # frame 0 full (nothing predicted), frames 1-3 ROI, frame 4 periodic full, 5 ROI
    assert tr.stats.full_searches == 2 and tr.stats.roi_searches == 4
    assert tr.stats.loss_searches == 0
    # A wrong prediction (tag 1 predicted far from where it is) -> found by the
    # on-loss full-frame search in the same call.
    wrong = {1: got[0].corners_px + np.array([120.0, 0.0]) * np.sign(-got[0].centre_px[0]
                                                                     + 160)}
    wrong[1][:, 0] = np.clip(wrong[1][:, 0], 0, 319)
    again = tr.detect(frames[-1], "c", predicted=wrong)
    assert [d.tag_id for d in again] == [1, 4]
    assert tr.stats.loss_searches == 1


def test_camera_with_nothing_predicted_waits_for_the_periodic_search(rng):
    cam = openmv_h7("QVGA", distorted=False)
    empty = render_planar_tags(cam, [])
    tagged = render_planar_tags(cam, [(1, EDGE, tag_pose(rng, 0.4, tilt_deg=10.0))])
    tr = RoiTracker(AprilTagDetector(), RoiConfig(full_frame_every=4))
    assert tr.detect(empty, "c") == []          # first frame: full search
    # a tag appears: not searched (nothing predicted) until the periodic full search
    got = [len(tr.detect(tagged, "c")) for _ in range(5)]
    assert got == [0, 0, 0, 1, 1]               # full searches at frames 0 and 4
    assert tr.stats.skipped == 3 and tr.stats.full_searches == 2 and tr.stats.roi_searches == 1


def test_model_fit_removes_the_edge_fits_corner_bias_at_45_degrees(rng):
    """Tags turned 45 deg at 0.75 m (QVGA, ~1.6 x 2.3 px per cell): the edge-line fit's
    corners are biased by 0.015-0.1 px (code cells and the quiet zone's border inside
    its edge profiles; 3-10x its scatter); the whole-tag model fit is not.

    Renders at supersample 16: at 4, render_planar_tags' point-sampled texture warp
    itself is off by up to 17 DN at edges (vs 32x), 0.04 px of corner shift; at 8 the
    fit's noise-free mean |bias| is still 0.003-0.007 px, at 16 0.001-0.005, at 32
    0.0005-0.0024 (the renderer converging, not the fit). 4 frames with 2 DN noise add
    ~0.002 px of scatter to the mean: over seeds 0-9 the largest per-tag value was
    0.003-0.005 px, hence 0.01 px; the edge fit's smallest was 0.017-0.07 px.
    """
    cam = openmv_h7("QVGA", distorted=False)
    edge = AprilTagDetector(DetectorConfig(model_refine=False))
    model = AprilTagDetector(DetectorConfig(model_refine=True))
    bias, scatter = {"edge": [], "model": []}, {"edge": [], "model": []}
    for tag_id, yaw in ((5, 45.0), (8, -45.0), (21, 45.0), (3, -45.0)):
        R = Rotation.from_euler("y", yaw, degrees=True).as_matrix() @ FACING
        T = make_transform(R, [rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), 0.75])
        truth = truth_corners(cam, T)
        errs = {"edge": [], "model": []}
        for _ in range(4):
            img = render_planar_tags(cam, [(tag_id, EDGE, T)], supersample=16, noise_std=2.0,
                                     rng=rng)
            for name, det in (("edge", edge), ("model", model)):
                (d,) = det.detect(img)
                errs[name].append(d.corners_px - truth)
        for name, e in errs.items():
            bias[name].append(float(np.abs(np.mean(e, axis=0)).mean()))  # mean |bias| per corner
            scatter[name].append(float(np.std(e, axis=0).mean()))
    assert max(bias["model"]) < 0.01, bias
    assert np.mean(bias["model"]) < 0.3 * np.mean(bias["edge"]), bias
    assert np.mean(scatter["model"]) <= np.mean(scatter["edge"]), scatter


def test_model_fit_handles_a_tag_filling_the_image():
    """A 287 px tag at VGA 9 cm away: the model fit's pixel set exceeds cv2.remap's
    32767-row limit (it used to raise); corners still land on the projection."""
    cam = openmv_h7("VGA", distorted=False)
    T = make_transform(FACING, np.array([0.0, 0.0, 0.09]))
    img = render_planar_tags(cam, [(3, EDGE, T)], supersample=8)
    (d,) = AprilTagDetector(DetectorConfig(model_refine=True)).detect(img)
    assert d.min_side_px > 250
    err = np.abs(d.corners_px - truth_corners(cam, T))
    assert err.max() < 0.1, err
