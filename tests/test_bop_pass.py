"""rendering.passes.GeometryPass against closed forms: depth of a plane and of a cube face
seen head-on, the pixel-centre count of a projected square, occlusion, boxes that leave
the image, objects behind the camera, and the renderer's own cameras."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tpods_vision.geometry import planar_transform

pytest.importorskip("moderngl")

EDGE = 0.10
W, H = 160, 120
K = np.array([[140.0, 0.0, 79.3], [0.0, 141.0, 59.6], [0.0, 0.0, 1.0]])
# camera looking along world +x (OpenCV: x right = -y_w, y down = -z_w, z = +x_w)
R_FWD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def T(R: np.ndarray, t) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M


@pytest.fixture(scope="module")
def gp():
    from tpods_vision.rendering.passes import GeometryPass

    p = GeometryPass(EDGE, 3.0, W, H, near_m=0.01, far_m=20.0)
    yield p
    p.release()


def centres_inside(lo: float, hi: float, n: int) -> np.ndarray:
    """Integer pixel centres strictly inside (lo, hi), clipped to 0..n-1."""
    i = np.arange(n)
    return i[(i > lo) & (i < hi)]


def cube(x, y, yaw=0.0):
    return planar_transform(x, y, yaw, z=EDGE / 2)


def test_table_seen_from_above_has_the_height_as_depth(gp):
    from tpods_vision.rendering.passes import PassCamera

    # looking straight down (camera z = world -z) from 0.5 m: every pixel sees the table
    R_down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    cam = PassCamera(K, T(R_down, [0.2, -0.1, 0.5]), module=0, objects=(1,))
    fr, = gp.render([cam], np.array([cube(5.0, 5.0), cube(1.4, 1.4)]))
    np.testing.assert_allclose(fr.depth_m, 0.5, rtol=1e-6)
    assert np.all(fr.instance == -1)
    assert not fr.silhouettes[1].any() and fr.boxes_obj[1] is None


def test_cube_face_depth_and_silhouette_closed_form(gp):
    from tpods_vision.rendering.passes import PassCamera

    d = 0.437
    cam = PassCamera(K, T(R_FWD, [0.0, 0.0, EDGE / 2]), module=0)
    T_w_b = np.array([cube(-2.0, 0.0), cube(d, 0.0)])
    fr, = gp.render([cam], T_w_b)
    z = d - EDGE / 2                          # the -x face, facing the camera
    h = EDGE / 2
    us = centres_inside(K[0, 2] - K[0, 0] * h / z, K[0, 2] + K[0, 0] * h / z, W)
    vs = centres_inside(K[1, 2] - K[1, 1] * h / z, K[1, 2] + K[1, 1] * h / z, H)
    want = np.zeros((H, W), bool)
    want[np.ix_(vs, us)] = True
    assert np.array_equal(fr.silhouettes[1], want)
    assert np.array_equal(fr.visible(1), want)
    np.testing.assert_allclose(fr.depth_m[want], z, rtol=1e-6)
    assert fr.boxes_obj[1] == (us[0], vs[0], us[-1] - us[0], vs[-1] - vs[0])
    # beyond the cube: the table (below the horizon) or nothing (above it)
    v = np.arange(H)
    below = v > K[1, 2] + 0.5
    col = 5
    zt = (EDGE / 2) * K[1, 1] / (v[below] - K[1, 2])   # table plane z_w = 0
    seen = zt < 1.5 - 1e-3                               # within the 3 m table
    np.testing.assert_allclose(fr.depth_m[below, col][seen], zt[seen], rtol=1e-5)
    assert np.all(fr.depth_m[v < K[1, 2] - 0.5, col] == 0)


def test_occlusion_mask_versus_visible_part(gp):
    from tpods_vision.rendering.passes import PassCamera

    near, far, dy = 0.35, 0.70, 0.15
    cam = PassCamera(K, T(R_FWD, [0.0, 0.0, EDGE / 2]), module=0)
    T_w_b = np.array([cube(-2.0, 0.0), cube(near, 0.0), cube(far, dy)])
    fr, = gp.render([cam], T_w_b)
    h = EDGE / 2

    def square(x, y):
        z = x - h
        u0 = K[0, 2] + K[0, 0] * (-y - h) / z       # camera x = -y_w
        u1 = K[0, 2] + K[0, 0] * (-y + h) / z
        m = np.zeros((H, W), bool)
        m[np.ix_(centres_inside(K[1, 2] - K[1, 1] * h / z, K[1, 2] + K[1, 1] * h / z, H),
                 centres_inside(u0, u1, W))] = True
        return m

    def hull(x, y):
        """Pixel centres inside the convex hull of the 8 projected vertices."""
        import cv2
        from matplotlib.path import Path as MPath

        P = np.array([[x + sx * h, y + sy * h, h + sz * h] for sx in (-1, 1)
                      for sy in (-1, 1) for sz in (-1, 1)])
        p_c = (P - [0.0, 0.0, h]) @ R_FWD
        uv = p_c[:, :2] / p_c[:, 2:] @ K[:2, :2].T + K[:2, 2]
        poly = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(float)
        vv, uu = np.mgrid[0:H, 0:W]
        return MPath(poly).contains_points(np.c_[uu.ravel(), vv.ravel()]).reshape(H, W)

    a, b = square(near, 0.0), hull(far, dy)
    assert np.array_equal(a, hull(near, 0.0))      # head-on: the hull is the front face
    assert (a & b).any() and (b & ~a).any()        # really a partial occlusion
    assert np.array_equal(fr.silhouettes[1], a) and np.array_equal(fr.silhouettes[2], b)
    assert np.array_equal(fr.visible(1), a)
    assert np.array_equal(fr.visible(2), b & ~a)


def test_box_of_a_silhouette_leaving_the_image(gp):
    from tpods_vision.rendering.passes import PassCamera

    d, y = 0.30, 0.11          # the cube's left part beyond the image's left edge
    cam = PassCamera(K, T(R_FWD, [0.0, 0.0, EDGE / 2]), module=0)
    fr, = gp.render([cam], np.array([cube(-2.0, 0.0), cube(d, y)]))
    # silhouette = convex hull of the 8 projected vertices: its extreme columns and rows
    # lie on vertical / horizontal hull edges (faces parallel to the image), so the box
    # of the pixel centres inside it is set by the extreme vertex coordinates
    h = EDGE / 2
    P = np.array([[d + sx * h, y + sy * h, h + sz * h] for sx in (-1, 1) for sy in (-1, 1)
                  for sz in (-1, 1)])
    p_c = (P - [0.0, 0.0, EDGE / 2]) @ R_FWD          # camera frame (R_w_c^T p)
    u = K[0, 0] * p_c[:, 0] / p_c[:, 2] + K[0, 2]
    v = K[1, 1] * p_c[:, 1] / p_c[:, 2] + K[1, 2]
    assert u.min() < -1 < u.max() < W
    i = np.arange(-W, 2 * W)
    us = i[(i > u.min()) & (i < u.max())]
    vs = i[(i > v.min()) & (i < v.max())]
    assert fr.boxes_obj[1] == (us[0], vs[0], us[-1] - us[0], vs[-1] - vs[0])
    assert us[0] < 0 and fr.silhouettes[1][:, 0].any()
    ys, xs = np.nonzero(fr.silhouettes[1])
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (0, us[-1], vs[0], vs[-1])


def test_behind_the_camera_and_the_own_module_draw_nothing(gp):
    from tpods_vision.rendering.passes import PassCamera

    cam = PassCamera(K, T(R_FWD, [0.0, 0.0, EDGE / 2]), module=0)
    # module 0 (the camera's own) right in front of it; module 1 behind the camera
    fr, = gp.render([cam], np.array([cube(0.3, 0.0), cube(-0.5, 0.0)]))
    assert not fr.silhouettes[1].any() and fr.boxes_obj[1] is None
    assert np.all(fr.instance == -1)


def test_render_scene_uses_the_renderers_cameras():
    """render_scene == render() with the renderer truth's T_w_c (mount errors on)."""
    from dataclasses import replace

    from tpods_vision.rendering.passes import GeometryPass, PassCamera
    from tpods_vision.rendering.renderer import RenderConfig, Renderer
    from tpods_vision.rendering.scene import ModuleGeometry, ModuleState, SceneConfig

    from tpods_vision.module_config import load_module_config
    from tpods_vision.vision.camera import CameraConfig

    mc = load_module_config()
    rig = replace(mc.rig, mount_error_deg=0.5, mount_error_mm=1.0)
    r = Renderer(RenderConfig(camera=CameraConfig(resolution="QQVGA"), supersample=1),
                 ModuleGeometry(params=mc.module, rig=rig))
    scene = SceneConfig(seed=4, modules=(ModuleState(0.0, 0.0, 10.0),
                                         ModuleState(0.45, 0.05, 170.0)))
    gp = GeometryPass.for_renderer(r, scene.table.size_m)
    try:
        a = gp.render_scene(r, scene)
        truth = r.render(scene).truth
        T_w_b = np.array([m["T_w_b"] for m in truth["modules"]])
        cams = [PassCamera(r.intrinsics.K, np.asarray(c["T_w_c"]), c["module"])
                for c in truth["cameras"]]
        b = gp.render(cams, T_w_b)
        assert len(a) == len(b) == 8
        for fa, fb in zip(a, b, strict=True):
            assert np.array_equal(fa.depth_m, fb.depth_m)
            assert np.array_equal(fa.instance, fb.instance)
        # the +x camera of module 0 sees module 1
        assert a[0].visible(1).sum() > 50
    finally:
        gp.release()


@pytest.mark.parametrize("bad", ["nan_pose", "nan_K", "bad_object"])
def test_bad_input_names_the_argument(gp, bad):
    from tpods_vision.rendering.passes import PassCamera

    T_w_b = np.array([cube(0.0, 0.0), cube(0.5, 0.0)])
    Kb = K.copy()
    objects = ()
    if bad == "nan_pose":
        T_w_b[1, 0, 3] = math.nan
    elif bad == "nan_K":
        Kb[0, 0] = math.inf
    else:
        objects = (7,)
    with pytest.raises(ValueError, match="GeometryPass"):
        gp.render([PassCamera(Kb, T(R_FWD, [0.0, 0.0, 0.05]), 0, objects)], T_w_b)


def test_distractor_hides_a_module_and_has_its_depth(gp):
    """A box standing between the camera and a module: in the depth (its face at the
    closed-form distance), hiding the module's visible part, not in the silhouette."""
    from tpods_vision.rendering.passes import PassCamera
    from tpods_vision.rendering.scene import Distractor

    box = Distractor(shape="box", x_m=0.25, y_m=0.0, size_m=(0.02, 0.03, 0.2))
    cam = PassCamera(K, T(R_FWD, [0.0, 0.0, EDGE / 2]), module=0)
    T_w_b = np.array([cube(-2.0, 0.0), cube(0.6, 0.0)])
    fr, = gp.render([cam], T_w_b, occluders=[box])
    plain, = gp.render([cam], T_w_b)
    hidden = plain.visible(1) & ~fr.visible(1)
    assert hidden.any() and fr.visible(1).any()
    assert np.array_equal(fr.silhouettes[1], plain.silhouettes[1])
    np.testing.assert_allclose(fr.depth_m[hidden], 0.25 - 0.01, rtol=1e-6)
    assert np.all(fr.instance[hidden] == -1)
