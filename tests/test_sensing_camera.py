"""On-camera processing against closed forms: integer corners (1/sqrt(12) rounding),
the firmware pose's units and focal-length bias, the Teensy's decoding."""

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from tpods_vision.testing.planar_tags import render_planar_tags
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.pose import build_tag_map
from tpods_vision.vision.rig import tag_corners_g
from tpods_vision.vision.sensing.camera import (
    firmware_intrinsics,
    firmware_pose,
    onboard_intrinsics,
    quantize_corners,
    teensy_tag_pose,
)
from tpods_vision.vision.sensing.onboard import OnboardCamera, TeensyCamera, TeensyReader
from tpods_vision.vision.sensing.profile import load_profile

FACING = np.diag([1.0, -1.0, -1.0])     # tag z towards the camera
EDGE = 0.056


def _pose(rng):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("yx", rng.uniform(-35, 35, 2), degrees=True
                                    ).as_matrix() @ FACING
    z = rng.uniform(0.25, 0.5)
    T[:3, 3] = [rng.uniform(-0.15, 0.15) * z, rng.uniform(-0.1, 0.1) * z, z]
    return T


def _truth(cam, T):
    return cam.project(tag_corners_g(EDGE) @ T[:3, :3].T + T[:3, 3])


@pytest.fixture(scope="module")
def sharp_renders():
    prof = load_profile("openmv-h7")
    cam = onboard_intrinsics(prof, openmv_h7("QVGA"))
    rng = np.random.default_rng(5)
    out = []
    for k in range(40):
        T = _pose(rng)
        out.append((k % 20, T, render_planar_tags(cam, [(k % 20, EDGE, T)], supersample=4)))
    return prof, cam, out


def test_integer_corners_rms_at_least_rounding(sharp_renders):
    prof, cam, renders = sharp_renders
    onboard = OnboardCamera(prof)
    err_round, err_truth, err_float = [], [], []
    for _tid, T, img in renders:
        res = onboard.process(img, cam)
        assert res.message.message == "corners-int"
        if not res.detections:
            continue
        d = res.detections[0]
        sent = res.message.tags[0].corners
        assert np.all(sent == np.round(sent))
        err_round.append((sent - 0.5) - d.corners_px)
        err_truth.append((sent - 0.5) - _truth(cam, T))
        err_float.append(d.corners_px - _truth(cam, T))
    assert len(err_round) >= 35
    er = np.concatenate(err_round).ravel()
    et = np.concatenate(err_truth).ravel()
    ef = np.concatenate(err_float).ravel()
    # the rounding error alone is uniform on [-0.5, 0.5): RMS 1/sqrt(12) = 0.2887
    assert np.all(np.abs(er) <= 0.5)
    assert stats.kstest(er, stats.uniform(loc=-0.5, scale=1.0).cdf).pvalue > 0.01
    assert math.sqrt(np.mean(er ** 2)) == pytest.approx(1 / math.sqrt(12), rel=0.08)
    # against the truth (sharp renders): rounding on top of the detector's own error
    rms_t = math.sqrt(np.mean(et ** 2))
    assert rms_t >= 0.29 * 0.97          # finite sample of ~300 values
    assert rms_t > math.sqrt(np.mean(ef ** 2))
    # switched off alone: the same detections, float corners
    off = OnboardCamera(replace(prof, camera=replace(prof.camera, integer_corners=False)))
    res = off.process(renders[0][2], cam)
    assert res.message.message == "corners-subpix"
    np.testing.assert_allclose(res.message.tags[0].corners - 0.5,
                               res.detections[0].corners_px, atol=1e-4)


def test_firmware_pose_units_and_focal_bias():
    # the firmware formula at QQVGA (the shipped profile's 240 x 240 window is cropped
    # from QVGA: fx = 2.8 / 3.984 * 320 there)
    prof = load_profile("openmv-h7")
    prof = replace(prof, sensor=replace(prof.sensor, resolution="QQVGA", window=(0, 0)))
    cam = onboard_intrinsics(prof, openmv_h7("QVGA")).undistorted()
    T = np.eye(4)
    T[:3, :3] = FACING
    T[:3, 3] = [0.0, 0.0, 0.5]
    # a fronto-parallel tag on the optical axis (principal point = image centre)
    cam = replace(cam, cx=(cam.width - 1) / 2, cy=(cam.height - 1) / 2)
    corners = _truth(cam, T)
    fx, fy, cx, cy = firmware_intrinsics(prof, cam)
    assert fx == pytest.approx(2.8 / 3.984 * 160) and fy == pytest.approx(2.8 / 2.952 * 120)
    assert (cx, cy) == (80.0, 60.0)
    t, r = firmware_pose(corners, fx, fy, cx, cy)
    # units: half tag edges; axes: camera looking along -z
    # scale of K^-1 H columns: z' = z / sqrt((fx / fx') (fy / fy'))
    ratio = math.sqrt(fx * fy / (cam.fx * cam.fy))
    assert t[2] == pytest.approx(-0.5 / (EDGE / 2) * ratio, rel=1e-5)
    assert abs(t[0]) < 1e-5 and abs(t[1]) < 1e-5
    T_est = teensy_tag_pose(t, r, EDGE)
    assert T_est[2, 3] == pytest.approx(0.5 * ratio, rel=1e-5)
    # the formula divides by the 656 x 488 array, the image spans 640 x 480 of it
    assert ratio == pytest.approx(math.sqrt(640 / 656 * 480 / 488), rel=1e-9)  # 2.0 % short
    # switched off alone: the true focal lengths, no range bias
    off = replace(prof, camera=replace(prof.camera, firmware_focal=False))
    fx2, fy2, cx2, cy2 = firmware_intrinsics(off, cam)
    T2 = teensy_tag_pose(*firmware_pose(corners, fx2, fy2, cx2, cy2), EDGE)
    np.testing.assert_allclose(T2, T, atol=1e-5)


def test_firmware_focal_in_a_window():
    # The shipped profile: find_apriltags gets the 240 x 240 frame buffer that
    # set_windowing((240, 240)) makes of QVGA, so the firmware's default is
    # fx = 2.8 / 3.984 * 240 (image->w), fy = 2.8 / 2.952 * 240 (image->h), cx = cy = 120
    # (openmv/openmv modules/py_image.c, py_image_find_apriltags).
    prof = load_profile("openmv-h7")
    assert prof.sensor.image_size == (240, 240) and prof.sensor.resolution == "QVGA"
    cam = onboard_intrinsics(prof, openmv_h7("QVGA")).undistorted()
    fx, fy, cx, cy = firmware_intrinsics(prof, cam)
    assert fx == pytest.approx(2.8 / 3.984 * 240) and fy == pytest.approx(2.8 / 2.952 * 240)
    assert (cx, cy) == (120.0, 120.0)
    # the camera itself: QVGA pixels (2 x 2 binned of the 640 x 480 image), the window
    # only crops: its focal lengths are QVGA's, not 240 / 320 of them
    q = openmv_h7("QVGA")
    assert (cam.fx, cam.fy) == (q.fx, q.fy)
    assert fx / cam.fx == pytest.approx(240 / 320 * 640 / 656, rel=1e-9)   # 26.8 % short
    # a fronto-parallel tag on the optical axis: range scaled by sqrt(fx' fy' / (fx fy))
    # (the scale of K^-1 H's columns), 15.2 % short; the on-axis x, y stay 0
    cam = replace(cam, cx=cx - 0.5, cy=cy - 0.5)     # the principal point at the centre
    T = np.eye(4)
    T[:3, :3] = FACING
    T[:3, 3] = [0.0, 0.0, 0.45]
    t, r = firmware_pose(_truth(cam, T), fx, fy, cx, cy)
    T_est = teensy_tag_pose(t, r, EDGE)
    expected = math.sqrt(240 / 320 * 640 / 656 * 480 / 488)
    assert expected == pytest.approx(0.848, abs=1e-3)
    assert T_est[2, 3] == pytest.approx(0.45 * expected, rel=1e-5)
    assert abs(T_est[0, 3]) < 1e-6 and abs(T_est[1, 3]) < 1e-6
    # the same camera with the whole QVGA mode would give the 2 % of the array only
    whole = replace(prof, sensor=replace(prof.sensor, window=(0, 0)))
    camw = onboard_intrinsics(whole, openmv_h7("QVGA")).undistorted()
    fxw, fyw, _, _ = firmware_intrinsics(whole, camw)
    assert fxw == pytest.approx(2.8 / 3.984 * 320) and fyw == pytest.approx(fy)
    # switched off alone: the true focal lengths and no bias in the window either
    off = replace(prof, camera=replace(prof.camera, firmware_focal=False))
    fx2, fy2, cx2, cy2 = firmware_intrinsics(off, cam)
    assert (fx2, fy2, cx2, cy2) == (cam.fx, cam.fy, 120.0, 120.0)
    np.testing.assert_allclose(teensy_tag_pose(*firmware_pose(_truth(cam, T), fx2, fy2, cx2,
                                                              cy2), EDGE), T, atol=1e-5)


def test_firmware_pose_round_trip_any_pose():
    rng = np.random.default_rng(2)
    cam = openmv_h7("QQVGA", distorted=False)
    for _ in range(20):
        T = _pose(rng)
        t, r = firmware_pose(_truth(cam, T), cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5)
        np.testing.assert_allclose(teensy_tag_pose(t, r, EDGE), T, atol=2e-6)


def test_quantize_convention():
    # AprilTag pixel centres at i + 0.5: a corner at OpenCV 9.2 is AprilTag 9.7 -> 10
    np.testing.assert_array_equal(quantize_corners(np.array([[9.2, 0.0], [9.0, 3.49]])),
                                  [[10.0, 1.0], [10.0, 4.0]])


def test_teensy_reads_messages(sharp_renders):
    prof, cam, renders = sharp_renders
    tag_map = build_tag_map(4)
    reader = TeensyReader(prof, tag_map, observer=0)
    tc = TeensyCamera("m0/+x", cam, np.eye(4))
    # tag 5 belongs to module 1
    tid, T, img = next(r for r in renders if r[0] == 5)
    res = OnboardCamera(prof).process(img, cam)
    obs, poses, msg = reader.observations(res.payload, tc)
    assert list(obs) == [1] and not poses
    np.testing.assert_array_equal(obs[1][0].corners_px, msg.tags[0].corners - 0.5)
    assert reader.pnp.corner_sigma_px == pytest.approx(prof.camera.corner_sigma_px)
    assert prof.camera.corner_sigma_px >= math.hypot(0.1, 1 / math.sqrt(12))
    # pose message: one single-candidate measurement whose tag pose is the firmware's
    pp = replace(prof, camera=replace(prof.camera, message="pose"))
    res = OnboardCamera(pp).process(img, cam)
    obs, poses, _ = TeensyReader(pp, tag_map, 0).observations(res.payload, tc)
    assert not obs and len(poses) == 1 and poses[0].target == 1
    spec = tag_map[5][1]
    T_c_g = poses[0].best.T_o_t @ spec.T_b_g
    # ranges short by the firmware's focal bias in the 240 x 240 window (15.2 % on the
    # optical axis, test_firmware_focal_in_a_window) plus the detector/distortion error
    assert 0.80 < T_c_g[2, 3] / T[2, 3] < 0.90
    assert np.all(np.linalg.eigvalsh(poses[0].best.cov3) > 0)
