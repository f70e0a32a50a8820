"""The corner-projection sensor (tpods_vision.vision.sensing.projection): geometry
against the renderer's independent ground-truth code (rendering/visibility.py), noise
and rounding against closed forms, determinism, the closed loop and the swarm plug-in,
bad input."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from tpods_vision.rendering.visibility import cameras_tags_visibility, segments_blocked

from tpods_vision.config import ConfigError
from tpods_vision.geometry import invert
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.rig import RigConfig
from tpods_vision.vision.sensing.profile import load_profile
from tpods_vision.vision.sensing.projection import (
    CornerProjector,
    ProjectionConfig,
    ProjectionOnCameraSensor,
    build_projection_vision,
    load_projection_config,
    module_poses,
    monotonic_radius,
    noisy_corners,
    segments_blocked_batch,
)


def _states(n: int, rng: np.random.Generator) -> np.ndarray:
    """n modules on a 0.5 m ring around the origin, turned at random (no overlap)."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    s = np.zeros((n, 6))
    s[:, 0], s[:, 1] = 0.5 * np.cos(a), 0.5 * np.sin(a)
    s[:, 2] = a + np.pi + rng.uniform(-0.6, 0.6, n)
    return s


def _reference(pr: CornerProjector, states: np.ndarray, cover) -> list[list[dict]]:
    T_w_b = module_poses(states, pr.edge_m)
    T_w_g = T_w_b[pr.tag_module] @ np.array([t.T_b_g for t in pr.tags])
    T_w_c = np.array([T_w_b[c.module] @ c.T_b_c for c in pr.cameras])
    select = [np.flatnonzero(pr.tag_module != c.module) for c in pr.cameras]
    occ = [T_w_b[np.arange(pr.n) != c.module] for c in pr.cameras]
    return cameras_tags_visibility(T_w_g, [t.edge_m for t in pr.tags], T_w_c, select,
                                   pr.intrinsics, cover, occ, pr.edge_m, 0.01)


@pytest.mark.parametrize("n", [2, 5])
def test_projector_agrees_with_renderer_visibility(n):
    """Corners, facing, occlusion and visibility equal rendering.visibility's (exact ray
    casting per box, per camera) with the detectability limits off."""
    rng = np.random.default_rng(n)
    intr = openmv_h7("QVGA")
    rig = RigConfig(mount_error_deg=0.5, mount_error_mm=0.5)
    pr = CornerProjector(n, intr, rig, 0.10, seed=3,
                         cfg=ProjectionConfig(min_side_px=0.0, max_view_angle_deg=90.0))
    big = (-10.0, 10.0, -10.0, 10.0)          # no cover limit: the lens is monotonic
    assert monotonic_radius(intr.dist) == math.inf
    seen = occluded = 0
    line = np.zeros((n, 6))                   # modules in a row: each hides the next
    line[:, 0] = 0.25 * np.arange(n)
    line[:, 1] = 0.02 * np.arange(n)
    line[1::2, 2] = np.pi
    for s in [_states(n, rng) for _ in range(3)] + [line]:
        pt = pr.project(s)
        ref = _reference(pr, s, big)
        for c, cam in enumerate(pr.cameras):
            sel = np.flatnonzero(pr.tag_module != cam.module)
            want = {int(sel[i]): r for i, r in enumerate(ref[c])
                    if r["in_image"] and r["facing"]}
            rows = np.flatnonzero(pt.camera == c)
            got = {int(pt.tag[r]): r for r in rows}
            assert set(got) == set(want), (cam.name, sorted(got), sorted(want))
            for ti, r in got.items():
                np.testing.assert_allclose(pt.corners_px[r], want[ti]["corners_px"],
                                           atol=1e-9)
                assert bool(pt.occluded[r]) == want[ti]["occluded"]
                assert bool(pt.detected[r]) == want[ti]["visible"]
                assert pt.distance_m[r] == pytest.approx(want[ti]["distance_m"], abs=1e-12)
                seen += 1
                occluded += bool(pt.occluded[r])
    assert seen > 10
    if n > 2:
        assert occluded > 0                   # the ring hides some tags behind modules


def test_segments_blocked_batch_matches_per_box_reference():
    rng = np.random.default_rng(0)
    boxes = np.array([np.eye(4) for _ in range(3)])
    boxes[:, :2, 3] = [[0.3, 0.0], [0.0, 0.4], [-0.3, -0.2]]
    S = 400
    o = rng.uniform(-0.6, 0.6, (S, 3))
    q = rng.uniform(-0.6, 0.6, (S, 3))
    got = segments_blocked_batch(o, q, invert(boxes), np.ones((S, 3), bool), 0.05)
    want = np.array([segments_blocked(o[i], q[i:i + 1], boxes, 0.05)[0] for i in range(S)])
    np.testing.assert_array_equal(got, want)
    assert 0 < got.sum() < S


def test_monotonic_radius_closed_form():
    # r (1 + k1 r^2): derivative 1 + 3 k1 r^2 vanishes at r = 1 / sqrt(-3 k1)
    assert monotonic_radius((-0.3, 0.0, 0.0, 0.0, 0.0)) == pytest.approx(1 / math.sqrt(0.9))
    assert monotonic_radius((0.1, 0.0, 0.0, 0.0, 0.0)) == math.inf


def test_detectability_limits_switch_off_alone():
    rng = np.random.default_rng(7)
    intr = openmv_h7("QQVGA")
    s = _states(4, rng)
    base = ProjectionConfig(min_side_px=0.0, max_view_angle_deg=90.0, occlusion=True)
    n0 = CornerProjector(4, intr, cfg=base).project(s)
    side = CornerProjector(4, intr, cfg=dataclasses.replace(base, min_side_px=10.0)).project(s)
    sides = np.linalg.norm(n0.corners_px - np.roll(n0.corners_px, -1, axis=1),
                           axis=2).min(axis=1)
    np.testing.assert_array_equal(side.detected, n0.detected & (sides >= 10.0))
    ang = CornerProjector(4, intr, cfg=dataclasses.replace(base, max_view_angle_deg=40.0)
                          ).project(s)
    assert np.all(ang.view_angle_deg <= 40.0 + 1e-9)
    assert len(ang.tag) == int(np.sum(n0.view_angle_deg <= 40.0 + 1e-9))
    off = CornerProjector(4, intr, cfg=dataclasses.replace(base, occlusion=False)).project(s)
    assert not off.occluded.any()


def test_noise_and_rounding_closed_forms():
    """Gaussian corner noise has the configured sigma (chi-square 99.9 % band); the
    firmware rounding alone (sigma 0) reads back with an error uniform on
    [-0.5, 0.5): RMS 1 / sqrt(12) per axis, mean 0."""
    rng = np.random.default_rng(1)
    c = rng.uniform(10, 100, (5000, 4, 2))
    z = noisy_corners(c, 0.07, np.random.default_rng(2)) - c
    n = z.size
    var = float(np.mean(z ** 2))
    lo, hi = 0.07 ** 2 * (1 - 3.3 * math.sqrt(2 / n)), 0.07 ** 2 * (1 + 3.3 * math.sqrt(2 / n))
    assert lo < var < hi
    prof = load_profile("openmv-h7")
    pr = CornerProjector(2, openmv_h7("QQVGA"))
    sensor = ProjectionOnCameraSensor(prof, pr, lambda t: np.zeros((2, 6)), 0, {}, 0, 1e-3,
                                      sigma_px=0.0)
    _, read = sensor.message(c[:4000], list(range(4000)), 0, 0)
    assert len(read) == prof.camera.max_tags          # the lowest ids, as the firmware
    e = (read - c[:4]).reshape(-1)
    assert np.all(np.abs(e) <= 0.5 + 1e-12)
    many = np.concatenate([sensor.message(c[i:i + 4], [0, 1, 2, 3], 0, 0)[1] - c[i:i + 4]
                           for i in range(0, 4000, 4)]).reshape(-1)
    assert abs(np.sqrt(np.mean(many ** 2)) - 1 / math.sqrt(12)) < 0.01
    assert abs(np.mean(many)) < 0.01
    off = dataclasses.replace(pr.cfg, rounding=False)
    pr2 = CornerProjector(2, openmv_h7("QQVGA"), cfg=off)
    s2 = ProjectionOnCameraSensor(prof, pr2, lambda t: np.zeros((2, 6)), 0, {}, 0, 1e-3,
                                  sigma_px=0.0)
    msg, read2 = s2.message(c[:4], [0, 1, 2, 3], 0, 0)
    np.testing.assert_allclose(read2, c[:4], atol=1e-12)
    assert msg.message == "corners-subpix"


def _closed_loop(profile: str, duration: float = 2.0):
    from tpods_vision.closedloop.assemble import build_runner, resolve_scenario

    sc = resolve_scenario("static-0.5m")
    sc = dataclasses.replace(sc, duration_s=duration,
                             sensing=dataclasses.replace(sc.sensing, profile=profile))
    runner = build_runner(sc, progress=False)      # the renderer is built lazily, never here
    runner.vision_factory = build_projection_vision(sc)
    return runner.run()


@pytest.mark.parametrize("profile", ["ideal", "openmv-h7"])
def test_projection_sensor_in_the_closed_loop(profile):
    """Plugged into today's runner as its vision sensor: the run completes, the EKF is
    fed, the relative-pose estimate is accurate, and the same seed gives the same bits."""
    a = _closed_loop(profile)
    b = _closed_loop(profile)
    assert a.complete and a.log
    s = a.summary
    assert s["measurements_accepted"] >= 10, s
    assert s["est_rmse_pos_mm"] < (1.0 if profile == "ideal" else 15.0), s
    za = np.array([r.z_est for r in a.log.rows])
    np.testing.assert_array_equal(za, np.array([r.z_est for r in b.log.rows]))
    np.testing.assert_array_equal(np.array([r.chaser for r in a.log.rows]),
                                  np.array([r.chaser for r in b.log.rows]))


def test_projection_swarm_sensor_convoy():
    from tpods_vision.swarm.assemble import build_runner
    from tpods_vision.swarm.scenario import convoy_scenario
    from tpods_vision.vision.sensing.projection import build_projection_swarm

    sc = convoy_scenario(4, mode="vision", duration_s=0.5, seed=0)
    out = build_runner(sc, sensor_factory=build_projection_swarm(sc)).run()
    tracks = out.summary["tracks"]
    assert len(tracks) >= 3
    rmse = [v["est_rmse_pos_mm"] for v in tracks.values()]
    assert all(np.isfinite(r) and r < 2.0 for r in rmse), tracks


def test_bad_projection_config(tmp_path):
    with pytest.raises(ValueError, match="corner_sigma_px"):
        ProjectionConfig(corner_sigma_px=float("nan"))
    p = tmp_path / "p.toml"
    p.write_text("[projection]\nmin_side_px = -1.0\n")
    with pytest.raises(ConfigError, match="projection.min_side_px"):
        load_projection_config(p)
    p.write_text("[projection]\nbogus = 1\n")
    with pytest.raises(ConfigError, match="bogus"):
        load_projection_config(p)
    assert load_projection_config(None) == ProjectionConfig()


def test_swarm_sensor_batched_pnp_equals_pose_stage():
    from tpods_vision.swarm.scenario import convoy_scenario
    from tpods_vision.vision.sensing.projection import build_projection_swarm

    sc = convoy_scenario(8, mode="vision", duration_s=0.5, seed=0)
    st = np.array([[m.state[0], m.state[1], np.radians(m.state[2]), 0, 0, 0]
                   for m in sc.modules])
    allowed = {k: set(range(8)) - {k} for k in range(8)}
    a = build_projection_swarm(sc)(lambda t: st, allowed)(0.3)
    assert a.block is not None and len(a.block) >= 8      # the array path
    a = a.as_measurements()
    b = build_projection_swarm(sc, ProjectionConfig(batched_pnp=False))(
        lambda t: st, allowed)(0.3).measurements
    n = 0
    for o in allowed:
        assert [m.target for m in a[o]] == [m.target for m in b[o]]
        for ma, mb in zip(a[o], b[o], strict=True):
            assert (ma.kind, ma.n_tags) == (mb.kind, mb.n_tags)
            np.testing.assert_allclose(ma.best.planar, mb.best.planar, atol=2e-6)
            n += 1
    assert n >= 8


def test_rolling_shutter_corners_equal_the_renderers_truth():
    """With the openmv-h7 rolling shutter the projected corners of moving modules are
    the renderer's rolling-shutter ground truth (its own fixed point); switched off,
    they are the frame-time corners."""
    from tpods_vision.rendering.renderer import RenderConfig, Renderer
    from tpods_vision.rendering.scene import ModuleState, SceneConfig

    from tpods_vision.vision.camera import CameraConfig

    prof = load_profile("openmv-h7")
    rs = prof.optics.rolling_shutter
    assert rs.enabled
    r = Renderer(RenderConfig(camera=CameraConfig(resolution="QQVGA"), optics=prof.optics))
    mods = (ModuleState(0.0, 0.0, 0.0, 0.05, 0.0, 20.0),
            ModuleState(0.45, 0.05, 170.0, 0.3, -0.2, 90.0))
    scene = SceneConfig(seed=1, modules=mods)
    truth = r.render(scene, 0.0).truth
    st = scene.states()
    on = CornerProjector(2, r.intrinsics, seed=1, rolling_shutter=rs,
                         cfg=ProjectionConfig(min_side_px=0.0, max_view_angle_deg=90.0))
    off = CornerProjector(2, r.intrinsics, seed=1, rolling_shutter=rs,
                          cfg=ProjectionConfig(min_side_px=0.0, max_view_angle_deg=90.0,
                                               rolling_shutter=False))
    p_on, p_off = on.project(st), off.project(st)
    n = 0
    for cam in truth["cameras"]:
        c = on.camera_index[cam["name"]]
        for tg in cam["tags"]:
            if not tg["visible"]:
                continue
            ti = next(i for i, s in enumerate(on.tags) if s.tag_id == tg["id"])
            row = np.flatnonzero((p_on.camera == c) & (p_on.tag == ti))[0]
            np.testing.assert_allclose(p_on.corners_px[row], tg["corners_px"], atol=1e-6)
            shift = np.abs(p_off.corners_px[row] - p_on.corners_px[row]).max()
            assert shift > 0.02, shift
            n += 1
    assert n >= 1
