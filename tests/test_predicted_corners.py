"""PoseEstimator.predicted_corners (all tags of a camera at once) against the per-tag loop
it replaced: the same tags, in the same order, with the same bits."""

from __future__ import annotations

import numpy as np
import pytest

from tpods_vision.geometry import invert
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.frames import CameraFrame
from tpods_vision.vision.pose import PoseConfig, PoseEstimator, build_tag_map
from tpods_vision.vision.rig import SIDE_FACES, camera_extrinsics, tag_corners_g


def _loop(est: PoseEstimator, frame: CameraFrame, observer: int, predicted) -> dict:
    """The per-tag loop of predicted_corners before it was vectorised (reference)."""
    T_c_o = invert(np.asarray(frame.T_b_c, dtype=np.float64))
    out = {}
    for tid, (mod, spec) in est.tag_map.items():
        if mod == observer or mod not in predicted:
            continue
        T_c_g = T_c_o @ np.asarray(predicted[mod], dtype=np.float64) @ spec.T_b_g
        p = tag_corners_g(spec.edge_m) @ T_c_g[:3, :3].T + T_c_g[:3, 3]
        to_cam = -T_c_g[:3, 3] / np.linalg.norm(T_c_g[:3, 3])
        if np.any(p[:, 2] <= 0.02) or float(T_c_g[:3, 2] @ to_cam) <= np.cos(
                np.radians(est.cfg.max_view_angle_deg)):
            continue
        uv = frame.intrinsics.project(p)
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        if (hi[0] < 0 or hi[1] < 0 or lo[0] > frame.intrinsics.width - 1
                or lo[1] > frame.intrinsics.height - 1):
            continue
        side = np.linalg.norm(uv - np.roll(uv, -1, axis=0), axis=1).min()
        if side < est.cfg.detector.min_side_px:
            continue
        out[tid] = uv
    return out


def _planar(x, y, psi):
    c, s = np.cos(psi), np.sin(psi)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


def _same(a: dict, b: dict) -> bool:
    return list(a) == list(b) and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("view_deg", [75.0, 60.0, 89.0])
def test_predicted_corners_are_the_loop_bit_for_bit(view_deg):
    rng = np.random.default_rng(7)
    n_mod = 9
    est = PoseEstimator(PoseConfig(max_view_angle_deg=view_deg), build_tag_map(n_mod))
    intr = openmv_h7("QVGA", True)
    frames = [CameraFrame(0, f"m0/{f}", np.zeros((1, 1), np.uint8), 0.0, intr,
                          camera_extrinsics(f)) for f in SIDE_FACES]
    tags = 0
    for _ in range(150):
        predicted = {}
        for m in range(1, n_mod):
            if rng.random() < 0.8:      # some modules unpredicted
                r = rng.uniform(0.12, 1.5)
                a = rng.uniform(-np.pi, np.pi)
                T = _planar(r * np.cos(a), r * np.sin(a), rng.uniform(-np.pi, np.pi))
                if rng.random() < 0.3:  # off the table plane too
                    T[2, 3] = rng.normal(0.0, 0.05)
                predicted[m] = T
        for f in frames:
            new = est.predicted_corners(f, 0, predicted)
            ref = _loop(est, f, 0, predicted)
            assert _same(new, ref)
            tags += len(ref)
    assert tags > 500          # the draws do reach tags in view


def test_predicted_corners_at_the_view_angle_limit():
    """A tag viewed at exactly the limit angle (to rounding), either side: the same
    decisions as the loop."""
    est = PoseEstimator(tag_map=build_tag_map(2))
    intr = openmv_h7("QVGA", True)
    f = CameraFrame(0, "m0/+x", np.zeros((1, 1), np.uint8), 0.0, intr,
                    camera_extrinsics("+x"))
    found = set()
    for psi in np.radians(np.linspace(-80.0, 80.0, 4001)):
        pred = {1: _planar(0.5, 0.0, np.pi + psi)}
        a, b = est.predicted_corners(f, 0, pred), _loop(est, f, 0, pred)
        assert _same(a, b)
        found.add(len(b))
    assert len(found) > 1      # the sweep crosses the limit


def test_predicted_corners_edge_cases():
    est = PoseEstimator(tag_map=build_tag_map(3))
    intr = openmv_h7("QVGA", True)
    f = CameraFrame(0, "m0/+x", np.zeros((1, 1), np.uint8), 0.0, intr,
                    camera_extrinsics("+x"))
    assert est.predicted_corners(f, 0, {}) == {}
    assert est.predicted_corners(f, 0, {0: np.eye(4)}) == {}        # the observer only
    nan = _planar(0.5, 0.0, np.pi)
    nan[0, 3] = np.nan
    a, b = est.predicted_corners(f, 0, {1: nan}), _loop(est, f, 0, {1: nan})
    assert list(a) == list(b) and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    # a replaced tag map is picked up
    est.tag_map = dict(list(est.tag_map.items())[:2])
    pred = {1: _planar(0.5, 0.0, np.pi), 2: _planar(0.6, 0.1, np.pi)}
    assert _same(est.predicted_corners(f, 0, pred), _loop(est, f, 0, pred))
