"""Rendered tag corners against cv2.projectPoints (0.1 px), with and without distortion.

The corners are *measured* from the image, not taken from the renderer: along
profiles across each edge of the tag's black square (black border inside, white
quiet zone outside) the edge is located by the area under the normalised intensity
profile (sub-pixel, unbiased for anti-aliased edges); the edge points are undistorted
(cv2.undistortPoints), a line is fitted to each edge (straight in the pinhole image),
adjacent lines are intersected, and the intersections distorted again with
cv2.projectPoints. The truth is cv2.projectPoints of the tag's 3D corners from the
scene geometry.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates
from tpods_vision.rendering.imaging import SensorConfig
from tpods_vision.rendering.renderer import RenderConfig, Renderer
from tpods_vision.rendering.scene import SceneConfig, module_pose

from tpods_vision.geometry import invert, transform_points
from tpods_vision.vision.camera import CameraConfig
from tpods_vision.vision.rig import camera_extrinsics, module_tags, tag_corners_t

PLAIN = SensorConfig().effects_off()


def _renderer(distortion: bool, resolution: str = "QVGA", ss: int = 2) -> Renderer:
    cfg = RenderConfig(camera=CameraConfig(resolution=resolution, distortion=distortion),
                       sensor=PLAIN, supersample=ss)
    return Renderer(cfg)


def _scene(x: float, y: float, psi_deg: float) -> SceneConfig:
    from tpods_vision.rendering.scene import ModuleState

    return SceneConfig(seed=7, modules=(ModuleState(0.0, 0.0, 0.0),
                                        ModuleState(x, y, psi_deg)))


def measured_corners(img: np.ndarray, intr, corners_c: np.ndarray, edge_m: float,
                     n_prof: int = 24) -> np.ndarray:
    """Corners (4, 2) [px, distorted] measured by edge fitting (see module docstring)."""
    img = img.astype(np.float64)
    K, D = intr.K, intr.D
    cell = edge_m / 8.0
    centre = corners_c.mean(axis=0)
    lines = []
    for e in range(4):
        a, b = corners_c[e], corners_c[(e + 1) % 4]
        mid = (a + b) / 2
        out = mid - centre                         # in-plane outward normal of the edge
        out -= (b - a) * (out @ (b - a)) / ((b - a) @ (b - a))
        out /= np.linalg.norm(out)
        pts = []
        for s in np.linspace(0.2, 0.8, n_prof):
            p = a + s * (b - a)
            w = np.linspace(-0.45, 0.45, 181) * cell   # black border -> quiet zone
            prof3 = p[None, :] + w[:, None] * out[None, :]
            uv, _ = cv2.projectPoints(prof3, np.zeros(3), np.zeros(3), K, D)
            uv = uv.reshape(-1, 2)
            val = map_coordinates(img, [uv[:, 1], uv[:, 0]], order=1, mode="nearest")
            lo, hi = val[:25].mean(), val[-25:].mean()
            assert hi - lo > 40, "edge contrast too low for a measurement"
            # Edge location by the area under the normalised profile: for a step blurred
            # by any symmetric kernel, s_edge = s_end - integral of (I - lo) / (hi - lo)
            # ds (image arc length s). Unlike a 50 % crossing of linearly interpolated
            # pixels, this is unbiased for box-sampled (anti-aliased) edges.
            seg = np.linalg.norm(np.diff(uv, axis=0), axis=1)
            s_arc = np.concatenate([[0.0], np.cumsum(seg)])
            nrm = np.clip((val - lo) / (hi - lo), 0.0, 1.0)
            s_edge = s_arc[-1] - np.trapezoid(nrm, s_arc)
            pts.append(np.array([np.interp(s_edge, s_arc, uv[:, 0]),
                                 np.interp(s_edge, s_arc, uv[:, 1])]))
        xy = cv2.undistortPoints(np.array(pts).reshape(-1, 1, 2), K, D,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                                           200, 1e-12)).reshape(-1, 2)
        c = xy.mean(axis=0)
        _, _, vt = np.linalg.svd(xy - c)
        n = vt[1]                                   # line normal: n . p = n . c
        lines.append((n, n @ c))
    corners = []
    for e in range(4):
        (n1, d1), (n2, d2) = lines[(e - 1) % 4], lines[e]
        xy = np.linalg.solve(np.array([n1, n2]), np.array([d1, d2]))
        corners.append(xy)
    xy = np.array(corners)
    uv, _ = cv2.projectPoints(np.column_stack([xy, np.ones(4)]), np.zeros(3), np.zeros(3),
                              K, D)
    return uv.reshape(-1, 2)


def _check(r: Renderer, scene: SceneConfig, tol_px: float = 0.1) -> float:
    res = r.render(scene, 0.0)
    intr = r.intrinsics
    img = res.images["m0/+x"]
    # independent truth: scene geometry -> camera frame -> cv2.projectPoints
    T_w_c = module_pose(scene.states()[0], 0.10) @ camera_extrinsics("+x")
    tag = [t for t in module_tags(1) if t.face == "+x"][0]
    T_c_t = invert(T_w_c) @ module_pose(scene.states()[1], 0.10) @ tag.T_b_t
    corners_c = transform_points(T_c_t, tag_corners_t(tag.edge_m))
    truth_uv, _ = cv2.projectPoints(corners_c, np.zeros(3), np.zeros(3), intr.K, intr.D)
    truth_uv = truth_uv.reshape(-1, 2)
    meas = measured_corners(img, intr, corners_c, tag.edge_m)
    err = np.abs(meas - truth_uv).max()
    assert err < tol_px, f"corner error {err:.3f} px\n{meas}\n{truth_uv}"
    # the renderer's own truth agrees with the independent projection
    cam = next(c for c in res.truth["cameras"] if c["name"] == "m0/+x")
    t5 = next(t for t in cam["tags"] if t["id"] == tag.tag_id)
    np.testing.assert_allclose(t5["corners_px"], truth_uv, atol=1e-9)
    assert t5["visible"]
    return float(err)


POSES = [(0.30, 0.0, 180.0), (0.28, 0.05, 160.0), (0.35, -0.06, 205.0), (0.25, 0.03, 190.0)]


@pytest.mark.parametrize("distortion", [False, True])
def test_corners_match_projectpoints(distortion: bool) -> None:
    r = _renderer(distortion)
    errs = [_check(r, _scene(*p)) for p in POSES]
    assert max(errs) < 0.1


def test_corners_fast_mode_msaa() -> None:
    """supersample 1 + 4x MSAA (the fast mode) keeps corners within 0.1 px."""
    cfg = RenderConfig(camera=CameraConfig(distortion=True), sensor=PLAIN, supersample=1,
                       msaa=4)
    r = Renderer(cfg)
    errs = [_check(r, _scene(*p)) for p in POSES[:2]]
    assert max(errs) < 0.1


def test_corners_vga_distorted() -> None:
    r = _renderer(True, "VGA")
    assert _check(r, _scene(0.45, 0.08, 170.0)) < 0.1


def test_aruco_detects_id_and_corner_order() -> None:
    """OpenCV's detector finds the right id with corners in ArUco order (same as truth)."""
    r = _renderer(True)
    res = r.render(_scene(0.30, 0.02, 175.0), 0.0)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params)
    corners, ids, _ = det.detectMarkers(res.images["m0/+x"])
    assert ids is not None and ids.ravel().tolist() == [5]
    cam = next(c for c in res.truth["cameras"] if c["name"] == "m0/+x")
    truth = np.array(next(t for t in cam["tags"] if t["id"] == 5)["corners_px"])
    assert np.abs(corners[0].reshape(4, 2) - truth).max() < 0.5


def test_pupil_apriltags_detects_id() -> None:
    """The AprilTag library's own tag36h11 decoder reads the rendered OpenCV tag."""
    from tpods_vision.vision.detection.backends import pupil_detector

    r = _renderer(False)
    res = r.render(_scene(0.40, -0.03, 185.0), 0.0)
    dets = pupil_detector("tag36h11", quad_decimate=2.0).detect(res.images["m0/+x"])
    assert [d.tag_id for d in dets] == [5]


def test_corners_with_mounting_errors() -> None:
    """Mounting errors move the true camera; truth and image follow it, frames keep the
    nominal T_b_c (the calibration the estimator is given)."""
    from tpods_vision.rendering.scene import ModuleGeometry

    from tpods_vision.model.params import ModuleParams
    from tpods_vision.vision.rig import RigConfig

    rig = RigConfig(mount_error_deg=1.0, mount_error_mm=1.0)
    cfg = RenderConfig(camera=CameraConfig(distortion=True), sensor=PLAIN)
    r = Renderer(cfg, ModuleGeometry(ModuleParams(), rig))
    scene = _scene(0.30, 0.01, 178.0)
    res = r.render(scene, 0.0)
    cam = next(c for c in res.truth["cameras"] if c["name"] == "m0/+x")
    T_b_c = np.array(cam["T_b_c"])
    nominal = camera_extrinsics("+x", rig)
    assert 1e-4 < np.abs(T_b_c - nominal).max() < 0.1
    np.testing.assert_allclose(cam["T_b_c_nominal"], nominal, atol=1e-15)
    frame = next(f for f in res.frameset.frames if f.camera == "m0/+x")
    np.testing.assert_allclose(frame.T_b_c, nominal, atol=1e-15)
    T_c_t = invert(np.array(cam["T_w_c"])) @ module_pose(scene.states()[1], 0.10) @ \
        [t for t in module_tags(1, rig) if t.face == "+x"][0].T_b_t
    corners_c = transform_points(T_c_t, tag_corners_t(rig.tag_edge_mm / 1000))
    truth_uv = r.intrinsics.project(corners_c)
    meas = measured_corners(res.images["m0/+x"], r.intrinsics, corners_c,
                            rig.tag_edge_mm / 1000)
    assert np.abs(meas - truth_uv).max() < 0.1
    # the same seed gives the same mounting errors
    again = r.render(scene, 1.0).truth["cameras"][0]["T_b_c"]
    assert again == cam["T_b_c"]
