"""Each randomised quantity's recorded value is what was rendered (issue 19), checked from
the image against closed forms, or against an independent projection of corners that a
detector (pupil-apriltags) measures in the image.

Scene: the observer at the table centre facing +x, the target 0.3 m ahead facing it
(its +x face, the only side face the observer's +x camera sees); noise and vignetting
off unless a test needs noise.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from tpods_vision.datasets.plan import plan_sequence
from tpods_vision.datasets.randomise import random_path, read_records
from tpods_vision.datasets.recipe import recipe_from_dict
from tpods_vision.datasets.render import DatasetRenderer

from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.rig import module_tags

SCENE = {"range_m": [0.3, 0.3], "bearing_deg": [0.0, 0.0], "heading_deg": [180.0, 180.0],
         "observer_heading_deg": [0.0, 0.0], "motion": "static"}
CAMERA = {"resolution": "QQVGA", "supersample": 1, "table_texture_px": 64, "noise": False,
          "vignetting": 0.0}


def make(randomise: dict, camera: dict | None = None, frames: int = 3, sequences: int = 2,
         seed: int = 3):
    rec = recipe_from_dict({"dataset": {"seed": seed, "sequences": sequences,
                                        "frames_per_sequence": frames},
                            "scene": SCENE, "camera": dict(CAMERA, **(camera or {})),
                            "randomise": randomise})
    return rec, DatasetRenderer(rec)


def light_dir(az_deg: float, el_deg: float) -> np.ndarray:
    az, el = np.deg2rad(az_deg), np.deg2rad(el_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def luma(rgb) -> float:
    """BT.601 luma, the gray camera's response to an RGB radiance."""
    return 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]


def q8(x: float) -> float:
    """An 8-bit render target's value of x in [0, 1] (round to nearest)."""
    return np.round(np.clip(x, 0.0, 1.0) * 255.0) / 255.0


LIGHT = {"light": {"enabled": True, "directional": [0.2, 0.6], "ambient": [0.3, 0.5],
                   "color": [0.6, 1.0]},
         "exposure": {"enabled": True, "exposure_ms": [6.0, 10.0], "gain": [0.7, 1.0],
                      "reference_exposure_ms": 10.0},
         "albedo": {"enabled": True, "body": [0.2, 0.6]},
         "table": {"enabled": True, "albedo": [0.3, 0.6], "contrast": [0.0, 0.03],
                   "background": [0.1, 0.6]}}


@pytest.fixture(scope="module")
def lit():
    rec, dr = make(LIGHT, frames=4)
    out = []
    for s in range(2):
        plan = plan_sequence(rec, s)
        draws = dr.draws(plan)
        for i, d in enumerate(draws):
            images, truth = dr.render_instant(plan, i, d)
            # the same frame with half the body albedo: the pixels that change are the
            # target's cube surface (used only to find them; values come from closed forms)
            half, _ = dr.render_instant(plan, i, replace(d, body_albedo=d.body_albedo / 2))
            out.append((d, images, half, truth, plan))
    return rec, out


def test_light_exposure_gain_albedo_on_the_cube(lit):
    """Cube face DN = 255 clip(g q8(rho (ambient + directional max(0, n.l)) Y(rgb))) with
    g = gain * exposure / reference, n the target's +x face normal, l from the recorded
    azimuth / elevation, Y(rgb) the BT.601 luma of the recorded light colour."""
    rec, frames = lit
    ref = rec.randomise.exposure.reference_exposure_ms / 1000.0
    seen = set()
    for d, images, half, truth, _ in frames:
        a, b = images["m0/+x"].astype(int), half["m0/+x"].astype(int)
        mask = cv2.erode((np.abs(a - b) > 1).astype(np.uint8), np.ones((3, 3), np.uint8))
        assert mask.sum() > 20
        T_w_b1 = np.asarray(truth["modules"][1]["T_w_b"])
        n = T_w_b1[:3, 0]
        g = d.gain * d.exposure_s / ref
        shade = d.light_ambient + d.light_directional * max(
            0.0, float(n @ light_dir(d.light_azimuth_deg, d.light_elevation_deg)))
        pred = 255.0 * min(1.0, g * q8(d.body_albedo * shade * luma(d.light_rgb)))
        meas = float(np.median(a[mask > 0]))
        assert abs(meas - pred) <= 1.5, (meas, pred, d)
        seen.add(round(d.body_albedo, 6))
        seen.add(("lit", float(n @ light_dir(d.light_azimuth_deg, d.light_elevation_deg)) > 0))
    assert len(seen) >= 8  # the draws really varied (albedo every frame, lit and unlit faces)


def test_background_and_table_albedo(lit):
    """Above the horizon of the observer's -x camera: the background radiance exactly,
    DN = 255 clip(g q8(background)); the table in its bottom rows: mean DN / (255 g
    (ambient + directional sin el)) = the table albedo (x the luma of the light colour
    times the texture's tint: granite (1, 0.97, 0.92), checker white) within the low
    contrast drawn."""
    rec, frames = lit
    ref = rec.randomise.exposure.reference_exposure_ms / 1000.0
    for d, images, _, _, _ in frames:
        img = images["m0/-x"].astype(float)
        g = d.gain * d.exposure_s / ref
        top = img[:40]
        assert np.all(np.abs(top - 255.0 * min(1.0, g * q8(d.background))) <= 1.0), d
        shade = d.light_ambient + d.light_directional * np.sin(np.deg2rad(d.light_elevation_deg))
        tint = (0.97, 0.92) if d.table_texture == "granite" else (1.0, 1.0)
        tint = luma((d.light_rgb[0], d.light_rgb[1] * tint[0], d.light_rgb[2] * tint[1]))
        est = img[-25:].mean() / (255.0 * g * shade) / tint
        assert abs(est / d.table_albedo - 1.0) < 0.05, (est, d.table_albedo, d.table_texture)


def test_table_texture_kind_and_seed_are_the_render_inputs(lit):
    """The renderer's table (render input) is the recorded texture, seed, albedo, contrast;
    and two sequences with other recorded seeds give other table images."""
    from tpods_vision.rendering.scene import TableConfig

    rec, dr = make(LIGHT, frames=1)
    recs = []
    for s in range(2):
        plan = plan_sequence(rec, s)
        d = dr.draws(plan)[0]
        dr.render_instant(plan, 0, d)
        assert dr.renderer._table_key == TableConfig(
            texture=d.table_texture, texture_px=64, albedo=d.table_albedo,
            contrast=d.table_contrast, texture_seed=d.table_texture_seed)
        recs.append(d)
    assert recs[0].table_texture_seed != recs[1].table_texture_seed


def _detect(img: np.ndarray) -> dict[int, np.ndarray]:
    """pupil-apriltags corners in OpenCV pixels (AprilTag puts pixel centres at i + 0.5)."""
    from tpods_vision.vision.detection.backends import pupil_detector

    det = pupil_detector("tag36h11", quad_decimate=1.0)   # raw pupil-apriltags
    return {d.tag_id: np.asarray(d.corners, dtype=np.float64) - 0.5 for d in det.detect(img)}


def _match(a: np.ndarray, b: np.ndarray) -> float:
    """Mean corner distance [px] of two quads, over the corner orderings of a quad."""
    best = np.inf
    for q in (b, b[::-1]):
        for k in range(4):
            best = min(best, float(np.mean(np.linalg.norm(a - np.roll(q, k, axis=0), axis=1))))
    return best


def _project(edge_m: float, T_c_b: np.ndarray, tag, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Corners of a tag of edge ``edge_m`` (tag frame: x right, y up; TL, TR, BR, BL),
    projected with OpenCV (independent of the renderer's corner code)."""
    h = edge_m / 2.0
    p_t = np.array([[-h, h, 0, 1], [h, h, 0, 1], [h, -h, 0, 1], [-h, -h, 0, 1]], float)
    p_c = (T_c_b @ tag.T_b_t @ p_t.T).T[:, :3]
    uv, _ = cv2.projectPoints(p_c, np.zeros(3), np.zeros(3), K, D)
    return uv.reshape(4, 2)


def _target_view(truth: dict):
    cam = truth["cameras"]["m0/+x"]
    T_c_w = np.linalg.inv(np.asarray(cam["T_w_c"]))
    T_c_b = T_c_w @ np.asarray(truth["modules"][1]["T_w_b"])
    return cam, T_c_b


QVGA = {"resolution": "QVGA", "supersample": 2}


def test_tag_size_projected_in_the_image():
    """Detected tag corners match a projection of the recorded tag edge, not the nominal."""
    rec, dr = make({"tag": {"enabled": True, "edge_mm": [40.0, 66.0]}}, camera=QVGA,
                   frames=1, sequences=6)
    K, D = openmv_h7("QVGA").K, openmv_h7("QVGA").D
    checked = 0
    for s in range(6):
        plan = plan_sequence(rec, s)
        d = dr.draws(plan)[0]
        if abs(d.tag_edge_m - 0.056) < 0.005:
            continue
        images, truth = dr.render_instant(plan, 0, d)
        found = _detect(images["m0/+x"])
        cam, T_c_b = _target_view(truth)
        tag = next(t for t in module_tags(1, rec.rig, 0.10) if t.face == "+x")
        assert tag.tag_id in found
        meas = found[tag.tag_id]
        drawn = _project(d.tag_edge_m, T_c_b, tag, K, D)
        nominal = _project(0.056, T_c_b, tag, K, D)
        assert _match(meas, drawn) < 0.4, (s, d.tag_edge_m)
        assert _match(meas, nominal) > 1.5
        side = np.mean(np.linalg.norm(meas - np.roll(meas, 1, axis=0), axis=1))
        side_pred = np.mean(np.linalg.norm(drawn - np.roll(drawn, 1, axis=0), axis=1))
        assert abs(side / side_pred - 1.0) < 0.01
        # the dataset truth's corners are the drawn tag's
        t_truth = next(t for t in cam["tags"] if t["id"] == tag.tag_id)
        assert _match(np.asarray(t_truth["corners_px"]), drawn) < 1e-6
        checked += 1
    assert checked >= 2


def test_lens_drawn_intrinsics_against_corners_in_the_image():
    """Per-camera lenses: detected corners match a projection with the recorded
    intrinsics of that camera and not with the nominal lens."""
    rec, dr = make({"lens": {"enabled": True, "focal_rel_std": 0.04,
                             "principal_px_std": 3.0}}, camera=QVGA, frames=1, sequences=4)
    nom = openmv_h7("QVGA")
    checked = 0
    for s in range(4):
        plan = plan_sequence(rec, s)
        d = dr.draws(plan)[0]
        ln = d.lenses["m0/+x"]
        assert len({v.fx for v in d.lenses.values()}) == len(d.lenses)  # one per camera
        if abs(ln.fx / nom.fx - 1.0) < 0.02:
            continue
        images, truth = dr.render_instant(plan, 0, d)
        found = _detect(images["m0/+x"])
        cam, T_c_b = _target_view(truth)
        assert (cam["intrinsics"]["fx"], cam["intrinsics"]["cx"]) == (ln.fx, ln.cx)
        tag = next(t for t in module_tags(1, rec.rig, 0.10) if t.face == "+x")
        meas = found[tag.tag_id]
        K = np.array([[ln.fx, 0, ln.cx], [0, ln.fy, ln.cy], [0, 0, 1.0]])
        drawn = _project(0.056, T_c_b, tag, K, np.asarray(ln.dist))
        nominal = _project(0.056, T_c_b, tag, nom.K, nom.D)
        assert _match(meas, drawn) < 0.4, (s, ln)
        assert _match(meas, nominal) > 1.0, (s, ln)
        checked += 1
    assert checked >= 1


def test_lens_records_match_a_generated_dataset(tmp_path):
    """The records file of a generated dataset holds the lens the truth table used."""
    import pyarrow.parquet as pq
    from tpods_vision.datasets.generate import generate

    rec = recipe_from_dict({"dataset": {"seed": 5, "sequences": 1, "frames_per_sequence": 1},
                            "scene": SCENE, "camera": CAMERA,
                            "randomise": {"lens": {"enabled": True}}})
    generate(rec, tmp_path, progress=False)
    rows = read_records(tmp_path / random_path(0))
    man = pq.read_table(tmp_path / "truth/seq_000000.parquet").to_pylist()
    assert [r["camera"] for r in rows] == [m["camera"] for m in man]
    assert all(r["randomised"] == ["lens"] for r in rows)


@pytest.mark.parametrize("profile", ["ideal", "openmv-h7"])
def test_sensing_profile_noise_in_the_image(profile):
    """The recorded profile's sensor is the rendered one: background noise variance of
    two frames with other noise seeds = 2 ((255 / fw)^2 (e + read^2) + 1/12), e = g L fw
    (Gaussian shot + read noise, 8-bit rounding), with full well and read noise recorded;
    the profile's optics (openmv-h7: rolling shutter) and exposure are the render's."""
    from tpods_vision.vision.sensing.profile import load_profile

    rec, dr = make({"sensing": {"enabled": True, "profiles": [profile]}},
                   camera={"noise": True, "read_noise_dn": [0.8, 0.8]}, frames=1,
                   sequences=1)
    plan = plan_sequence(rec, 0)
    d = dr.draws(plan)[0]
    assert d.sensing_profile == profile
    a, _ = dr.render_instant(plan, 0, d)
    other = replace(plan, frame_seeds=(np.random.SeedSequence(12345),))
    b, _ = dr.render_instant(other, 0, d)
    prof = load_profile(profile)
    assert dr.renderer.cfg.optics == prof.optics
    assert dr.renderer.cfg.sensor.full_well_e == d.full_well_e
    if profile == "openmv-h7":
        assert d.exposure_s == prof.sensor.exposure_s and d.full_well_e == 2000.0
        assert prof.optics.rolling_shutter.enabled
    diff = a["m0/-x"][:40].astype(float) - b["m0/-x"][:40].astype(float)
    e = d.sensor_gain * q8(0.25) * d.full_well_e     # background 0.25 (not randomised)
    var = 2.0 * ((255.0 / d.full_well_e) ** 2 * (e + d.read_noise_e**2) + 1.0 / 12.0)
    assert abs(diff.var() / var - 1.0) < 0.1, (diff.var(), var)


def test_light_colour_per_channel_rgb565():
    """RGB565 camera: each channel of the cube face is 255 clip(g q8(rho shade rgb_c)),
    then 5/6/5-bit quantised (bit replication: within 8 / 4 / 8 DN)."""
    rec, dr = make(LIGHT, camera={"color": "rgb565"}, frames=3, sequences=1)
    ref = rec.randomise.exposure.reference_exposure_ms / 1000.0
    plan = plan_sequence(rec, 0)
    for i, d in enumerate(dr.draws(plan)):
        images, truth = dr.render_instant(plan, i, d)
        half, _ = dr.render_instant(plan, i, replace(d, body_albedo=d.body_albedo / 2))
        a, b = images["m0/+x"].astype(int), half["m0/+x"].astype(int)
        mask = cv2.erode((np.abs(a - b).max(axis=2) > 8).astype(np.uint8),
                         np.ones((3, 3), np.uint8))
        assert mask.sum() > 20
        n = np.asarray(truth["modules"][1]["T_w_b"])[:3, 0]
        g = d.gain * d.exposure_s / ref
        shade = d.light_ambient + d.light_directional * max(
            0.0, float(n @ light_dir(d.light_azimuth_deg, d.light_elevation_deg)))
        for c, tol in zip(range(3), (8.5, 4.5, 8.5), strict=True):
            pred = 255.0 * min(1.0, g * q8(d.body_albedo * shade * d.light_rgb[c]))
            meas = float(np.median(a[..., c][mask > 0]))
            assert abs(meas - pred) <= tol, (c, meas, pred, d.light_rgb)


def test_leds_on_the_faces():
    """An LED (emissive) at its recorded place on the target's +x face: the pixel at the
    independently projected LED centre is 255 clip(g q8(radiance)); sequences with the
    LEDs off show the darker cube surface there."""
    rec, dr = make({"leds": {"enabled": True, "on_probability": 0.5, "radiance": [0.6, 0.9],
                             "size_mm": [10.0, 10.0]}},
                   camera={"resolution": "QVGA"}, frames=1, sequences=6)
    nom = openmv_h7("QVGA")
    states = set()
    for s in range(6):
        plan = plan_sequence(rec, s)
        d = dr.draws(plan)[0]
        images, truth = dr.render_instant(plan, 0, d)
        img = images["m0/+x"].astype(float)
        _, T_c_b = _target_view(truth)
        h = d.led_spacing_m / 2.0 if d.led_radiance > 0 else 0.04
        z = d.led_height_m if d.led_radiance > 0 else 0.04
        for y in (-h, h):
            p_c = (T_c_b @ np.array([0.05, y, z, 1.0]))[:3]
            uv, _ = cv2.projectPoints(p_c[None], np.zeros(3), np.zeros(3), nom.K, nom.D)
            u, v = np.round(uv.reshape(2)).astype(int)
            if d.led_radiance > 0:
                pred = 255.0 * min(1.0, d.sensor_gain * q8(d.led_radiance))
                assert abs(img[v, u] - pred) <= 1.5, (s, img[v, u], pred)
            else:
                # the cube surface there: albedo 0.35 x at most (ambient + directional)
                assert img[v, u] <= 255.0 * 0.35 * (d.light_ambient + d.light_directional) + 2
        states.add(d.led_radiance > 0)
    assert states == {True, False}


def _distractor_outline(d, n: int = 24) -> np.ndarray:
    """Points on the edges of a distractor's surface in the world frame (independent of
    the renderer's mesh): box edges sampled, or the cylinder's top and bottom circles."""
    sx, sy, sz = d.size_m
    if d.shape == "box":
        c = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2.0
        ring = np.concatenate([c[k] + np.linspace(0, 1, n)[:, None] * (c[(k + 1) % 4] - c[k])
                               for k in range(4)])
    else:
        a = np.linspace(0, 2 * np.pi, 4 * n, endpoint=False)
        ring = sx / 2.0 * np.column_stack([np.cos(a), np.sin(a)])
    pts = np.concatenate([np.column_stack([ring, np.full(len(ring), z)]) for z in (0.0, sz)])
    yaw = np.deg2rad(d.yaw_deg)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    return pts @ R.T + np.array([d.x_m, d.y_m, 0.0])


def test_distractors_where_recorded_and_never_hiding_a_tag():
    """The pixels a distractor changes lie inside its recorded footprint and height
    projected (any camera), and fill it (IoU >= 0.8 in the observer's cameras, where no
    module can stand in front of them); with and without the distractors the truth's
    visibility flags agree and the detector finds the same tags at the same corners."""
    rec, dr = make({"distractors": {"enabled": True, "count": [3, 3], "size_mm": [40.0, 80.0],
                                    "height_mm": [4.0, 8.0], "range_m": [0.15, 0.3]}},
                   camera={"resolution": "QVGA"}, frames=1, sequences=3)
    nom = openmv_h7("QVGA")
    views = 0
    for s in range(3):
        plan = plan_sequence(rec, s)
        d = dr.draws(plan)[0]
        assert len(d.distractors) == 3
        with_d, truth = dr.render_instant(plan, 0, d)
        without, truth0 = dr.render_instant(plan, 0, replace(d, distractors=()))
        for cam, c in truth["cameras"].items():
            assert [t["visible"] for t in c["tags"]] == \
                [t["visible"] for t in truth0["cameras"][cam]["tags"]]
            T_c_w = np.linalg.inv(np.asarray(c["T_w_c"]))
            a, b = with_d[cam].astype(int), without[cam].astype(int)
            changed = np.abs(a - b) > 1
            hull = np.zeros(a.shape, np.uint8)
            ok = True
            for dd in d.distractors:
                p = _distractor_outline(dd) @ T_c_w[:3, :3].T + T_c_w[:3, 3]
                if np.any(p[:, 2] < 0.05):
                    ok = p[:, 2].max() < 0.0  # wholly behind: invisible; else skip the view
                    if not ok:
                        break
                    continue
                uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), nom.K, nom.D)
                cv2.fillConvexPoly(hull, cv2.convexHull(uv.reshape(-1, 2).astype(np.float32)
                                                        ).astype(np.int32).reshape(-1, 2), 1)
            if not ok or hull.sum() < 30:
                continue
            inside = cv2.dilate(hull, np.ones((3, 3), np.uint8)) > 0
            # every changed pixel is inside the projected outline (1 px of filtering)
            assert np.sum(changed & ~inside) <= 0.02 * max(1, changed.sum()), (s, cam)
            if c["module"] == 0:  # the observer's cameras: nothing hides the distractors
                # (its own cube is not drawn; the target stands beyond them)
                inter = np.sum(changed & (hull > 0))
                union = np.sum(changed | (hull > 0))
                assert inter / union >= 0.8, (s, cam, inter / union)
                views += 1
        for cam in ("m0/+x",):
            fa, fb = _detect(with_d[cam]), _detect(without[cam])
            assert sorted(fa) == sorted(fb) and fa
            assert all(np.max(np.abs(fa[k] - fb[k])) < 0.05 for k in fa)
    assert views >= 3


def test_tag_family_detected_as_recorded():
    """Each sequence's recorded family is what is printed: OpenCV's ArUco detector with
    that family's dictionary finds the target's +x tag at the truth's corners (its black
    square, the rig's edge), and the other families' dictionaries do not find it.
    (pupil-apriltags 1.0.4's tag16h5 detector corrupts the heap when destroyed, so the
    independent detector here is OpenCV's.)"""
    fams = ["tag36h11", "tag25h9", "tag16h5"]
    dicts = {"tag36h11": cv2.aruco.DICT_APRILTAG_36h11, "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
             "tag16h5": cv2.aruco.DICT_APRILTAG_16h5}
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    dets = {f: cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(dicts[f]), params)
            for f in fams}

    def find(f, img):
        corners, ids, _ = dets[f].detectMarkers(img)
        return {} if ids is None else {int(i): c.reshape(4, 2).astype(np.float64)
                                       for i, c in zip(ids.ravel(), corners, strict=True)}

    rec, dr = make({"tag": {"enabled": True, "edge_mm": [56.0, 56.0], "families": fams}},
                   camera=QVGA, frames=1, sequences=8)
    seen = set()
    for s in range(8):
        plan = plan_sequence(rec, s)
        d = dr.draws(plan)[0]
        images, truth = dr.render_instant(plan, 0, d)
        cam, _ = _target_view(truth)
        tag = next(t for t in module_tags(1, rec.rig, 0.10) if t.face == "+x")
        corners = np.asarray(next(t for t in cam["tags"] if t["id"] == tag.tag_id)
                             ["corners_px"])
        found = find(d.tag_family, images["m0/+x"])
        assert tag.tag_id in found, (s, d.tag_family, list(found))
        assert _match(found[tag.tag_id], corners) < 0.4
        for other in set(fams) - {d.tag_family}:
            o = find(other, images["m0/+x"])
            assert tag.tag_id not in o or _match(o[tag.tag_id], corners) > 2.0
        seen.add(d.tag_family)
    assert seen == set(fams)


def test_tag_family_with_too_few_ids_is_refused():
    from tpods_vision.config import ConfigError

    with pytest.raises(ConfigError, match="randomise.tag.families"):
        recipe_from_dict({"scene": {"modules": 7},
                          "randomise": {"tag": {"enabled": True, "families": ["tag16h5"]}}},
                         source="r.toml")
