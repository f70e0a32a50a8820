"""The corner-projection sensor's compiled occlusion test
(projection.segments_blocked_compiled) against the numpy slab test
(segments_blocked_batch) and a brute-force sampling of each segment."""

from __future__ import annotations

import numpy as np

from tpods_vision.geometry import invert, planar_transform
from tpods_vision.swarm.runner import initial_states
from tpods_vision.swarm.scenario import convoy_scenario
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.rig import RigConfig
from tpods_vision.vision.sensing.projection import (
    CornerProjector,
    ProjectionConfig,
    segments_blocked_batch,
    segments_blocked_compiled,
)


def test_same_booleans_as_numpy_and_sampling_on_random_scenes():
    rng = np.random.default_rng(11)
    half = 0.05
    for _ in range(5):
        m = 12
        T_w_b = np.array([planar_transform(*rng.uniform(-0.6, 0.6, 2), rng.uniform(-3, 3),
                                           z=half) for _ in range(m)])
        T_b_w = invert(T_w_b)
        S = 3000
        o = np.column_stack([rng.uniform(-0.8, 0.8, (S, 2)), rng.uniform(0.0, 0.2, S)])
        q = np.column_stack([rng.uniform(-0.8, 0.8, (S, 2)), rng.uniform(0.0, 0.2, S)])
        q[:50] = T_w_b[0, :3, 3] + [half, 0.0, 0.0]       # ends on a box's surface
        ok = rng.random((S, m)) < 0.8
        a = segments_blocked_batch(o, q, T_b_w, ok, half)
        b = segments_blocked_compiled(o, q, T_b_w, ok, half)
        np.testing.assert_array_equal(a, b)
        assert 0.1 < a.mean() < 0.9
        # brute force on a subset: 2000 points along each segment, inside an allowed box
        lam = np.linspace(2e-6, 1 - 2e-6, 2000)
        for s in range(0, S, 97):
            pts = o[s] + lam[:, None] * (q[s] - o[s])
            hit = False
            for k in np.flatnonzero(ok[s]):
                pb = pts @ T_b_w[k, :3, :3].T + T_b_w[k, :3, 3]
                hit |= bool(np.any(np.all(np.abs(pb) < half - 1e-9, axis=1)))
            if hit:
                assert b[s]


def test_projector_compiled_occlusion_equals_numpy_on_convoys():
    for n in (8, 16):
        st = initial_states(convoy_scenario(n))
        st[:, :2] += np.random.default_rng(n).normal(0, 0.03, (n, 2))
        st[:, 2] += np.random.default_rng(n + 1).normal(0, 0.3, n)
        a = CornerProjector(n, openmv_h7("QVGA"), RigConfig(), 0.10, seed=0,
                            cfg=ProjectionConfig(compiled_occlusion=False)).project(st)
        b = CornerProjector(n, openmv_h7("QVGA"), RigConfig(), 0.10, seed=0).project(st)
        np.testing.assert_array_equal(a.occluded, b.occluded)
        np.testing.assert_array_equal(a.detected, b.detected)
        np.testing.assert_array_equal(a.corners_px, b.corners_px)
        assert a.occluded.any() and a.detected.any()


def test_compiled_geometry_equals_numpy_projector():
    """CornerProjector(compiled=True) (_projection_kernels.candidate_pairs) against the
    numpy projector on perturbed convoys: the same rows, detection and occlusion flags;
    corners and distances equal to rounding."""
    from tpods_vision.swarm.runner import initial_states
    from tpods_vision.swarm.scenario import convoy_scenario
    from tpods_vision.vision.camera import openmv_h7
    from tpods_vision.vision.rig import RigConfig
    from tpods_vision.vision.sensing.projection import CornerProjector

    rng = np.random.default_rng(0)
    rows = 0
    for n in (3, 8):
        a = CornerProjector(n, openmv_h7("QVGA"), RigConfig(), 0.1, seed=0)
        b = CornerProjector(n, openmv_h7("QVGA"), RigConfig(), 0.1, seed=0, compiled=True)
        st0 = initial_states(convoy_scenario(n))
        for _ in range(60):
            st = st0.copy()
            st[:, :2] += rng.normal(0.0, 0.03, (n, 2))
            st[:, 2] += rng.normal(0.0, 0.3, n)
            pa, pb = a.project(st), b.project(st)
            for f in ("camera", "tag", "detected", "occluded"):
                assert np.array_equal(getattr(pa, f), getattr(pb, f)), f
            np.testing.assert_allclose(pb.corners_px, pa.corners_px, rtol=0, atol=1e-9)
            np.testing.assert_allclose(pb.distance_m, pa.distance_m, rtol=1e-13)
            np.testing.assert_allclose(pb.view_angle_deg, pa.view_angle_deg, atol=1e-6)
            rows += len(pa.tag)
    assert rows > 1000


def test_unit_depth_projection_is_opencvs_bits():
    """_projection_kernels.project_unit_depth against cv2.projectPoints of (x, y, 1):
    the same bits, with the shipped lens and with tangential terms."""
    import cv2

    from tpods_vision.vision.camera import openmv_h7
    from tpods_vision.vision.sensing._projection_kernels import project_unit_depth

    intr = openmv_h7("QVGA")
    K = intr.K
    Kc = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    xy = np.random.default_rng(0).uniform(-0.8, 0.8, (20000, 2))
    for D in (np.asarray(intr.D, dtype=float), np.array([-0.12, 0.02, 0.001, -0.002, 0.01])):
        ref = cv2.projectPoints(np.column_stack([xy, np.ones(len(xy))]), np.zeros(3),
                                np.zeros(3), K, D)[0].reshape(-1, 2)
        out = np.empty_like(xy)
        project_unit_depth(xy, Kc, D, out)
        assert np.array_equal(out, ref)
