"""The pose stage on rendered frames (rendering.Renderer, EGL): detection convention and
accuracy against the renderer's exact corners, IPPE pair, whole-rig solve, covariance
consistency over seeded noisy renders, the accuracy table, and the [pose] config.

Ground truth: the renderer's ``truth`` (corners projected by cv2.projectPoints of the
true poses; module poses T_w_b).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from tpods_vision.geometry import invert
from tpods_vision.vision.detection import APRILTAG_TO_ARUCO
from tpods_vision.vision.detection.backends import pupil_detector
from tpods_vision.vision.pnp import PnpConfig, normalised_error, pose_errors
from tpods_vision.vision.pose import (
    PoseConfig,
    PoseEstimator,
    build_tag_map,
    pose_accuracy_table,
    record_from_frameset,
)


@pytest.fixture(scope="module")
def renderer():
    # no skip: a machine set up by scripts/setup.sh has EGL, and a missing renderer
    # must fail loudly (rendering.gl raises with the packages to install)
    from tpods_vision.rendering.renderer import Renderer

    return Renderer()


def scene(x, y, psi_deg, seed=0):
    from tpods_vision.rendering.scene import ModuleState, SceneConfig

    return SceneConfig(seed=seed, modules=(ModuleState(0.0, 0.0, 0.0),
                                           ModuleState(x, y, psi_deg)))


def true_T_o_t(truth, o=0, t=1):
    T = {m["index"]: np.asarray(m["T_w_b"]) for m in truth["modules"]}
    return invert(T[o]) @ T[t]


def test_rendered_corners_shift_and_accuracy(renderer):
    """On rendered frames: raw AprilTag corners are +0.5 px off; ours <= 0.15 px RMS."""
    raw_det = pupil_detector("tag36h11", quad_decimate=1.0)  # raw pupil-apriltags
    est = PoseEstimator(PoseConfig(), build_tag_map(2))
    raw, ours = [], []
    for k, (x, psi) in enumerate([(0.4, 190.0), (0.5, 215.0), (0.45, 170.0), (0.6, 200.0)]):
        out = renderer.render(scene(x, 0.02 * k, psi), 0.1 * k)
        rec = record_from_frameset(out.frameset, 0)
        f = next(f for f in rec["frames"] if f["camera"] == "m0/+x")
        assert f["tags"], "target tags visible in m0/+x"
        dets = {d.tag_id: d for d in est.detector.detect(f["image"], intrinsics=f["intrinsics"])}
        r = {d.tag_id: np.asarray(d.corners)[list(APRILTAG_TO_ARUCO)]
             for d in raw_det.detect(f["image"])}
        for tid, c in f["tags"].items():
            if tid in dets and tid in r:
                ours.append(dets[tid].corners_px - c)
                raw.append(r[tid] - c)
    assert len(ours) >= 4
    np.testing.assert_allclose(np.mean(raw, axis=(0, 1)), [0.5, 0.5], atol=0.08)
    rms = float(np.sqrt(np.mean(np.sum(np.square(ours), axis=-1))))
    assert rms <= 0.15, rms


def test_rendered_ippe_pair_contains_the_truth(renderer):
    est = PoseEstimator(PoseConfig(solver="single"), build_tag_map(2))
    out = renderer.render(scene(0.7, 0.03, 195.0), 0.0)
    T = true_T_o_t(out.truth)
    ms = est.estimate(out.frameset, 0)
    assert ms and all(m.kind == "single" and len(m.candidates) == 2 for m in ms)
    for m in ms:
        rot = [pose_errors(c.T_o_t, T)[1] for c in m.candidates]
        assert min(rot) < np.radians(3.0), np.degrees(rot)


def test_rendered_rig_solve_two_tags_and_accuracy(renderer):
    """A cube corner (two tags) at 0.5 m: one rig measurement, millimetre accuracy."""
    est = PoseEstimator(PoseConfig(), build_tag_map(2))
    out = renderer.render(scene(0.5, 0.0, 225.0), 0.0)
    (m,) = est.estimate(out.frameset, 0)
    assert m.kind == "rig" and m.target == 1 and m.n_tags == 2 and m.cameras == ("m0/+x",)
    pe, re = pose_errors(m.best.T_o_t, true_T_o_t(out.truth))
    assert pe < 3e-3 and re < np.radians(1.0), (pe, np.degrees(re))
    # planar projection agrees with the 6-DoF pose
    T = m.best.T_o_t
    np.testing.assert_allclose(m.best.planar, [T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def test_covariance_consistent_over_seeded_noisy_renders(renderer):
    """Normalised errors of the rig solve over renders that differ only in sensor noise
    follow chi-square(6) once the corner sigma is the measured one; the scatter
    (bias removed) is what the covariance predicts."""
    T_static = None
    sols, covs, corner_err = [], [], []
    est = PoseEstimator(PoseConfig(pnp=PnpConfig(corner_sigma_px=1.0)), build_tag_map(2))
    for k in range(12):
        out = renderer.render(scene(0.45, 0.02, 222.0, seed=100 + k), 0.0)
        T_static = true_T_o_t(out.truth)
        rec = record_from_frameset(out.frameset, 0)
        (m,) = est.estimate(out.frameset, 0)
        assert m.n_tags == 2
        sols.append(m.best.T_o_t)
        covs.append(m.best.cov6)                            # for sigma = 1 px
        true_tags = next(f["tags"] for f in rec["frames"] if f["camera"] == "m0/+x")
        for d in est.last_detections["m0/+x"]:
            corner_err.append(d.corners_px - true_tags[d.tag_id])
    sigma = float(np.sqrt(np.mean(np.square(corner_err))))   # per axis
    # Scatter about the mean solution (the renderer's fixed-pattern bias removed)
    T_mean = sols[0].copy()
    T_mean[:3, 3] = np.mean([T[:3, 3] for T in sols], axis=0)
    scatter = [normalised_error(T, T_mean, sigma ** 2 * C) for T, C in zip(sols, covs,
                                                                           strict=True)]
    truth = [normalised_error(T, T_static, sigma ** 2 * C) for T, C in zip(sols, covs,
                                                                           strict=True)]
    # chi-square(6) mean 6; over 12 samples a 99% band of the mean is about [3.2, 9.5]
    assert 2.5 < np.mean(truth) < 12.0, (np.mean(truth), sigma)
    # measured corner RMS: 0.012 px with the tag-model fit (0.02-0.03 px with edge lines)
    assert 0.005 < sigma < 0.2
    assert stats.kstest(truth, stats.chi2(6).cdf).pvalue > 1e-3
    assert np.mean(scatter) < np.mean(truth) + 1e-9


def test_accuracy_table_on_rendered_records(renderer):
    recs = []
    for k in range(3):
        out = renderer.render(scene(0.5 + 0.002 * k, 0.0, 222.0 + 0.3 * k), 0.1 * k)
        recs.append(record_from_frameset(out.frameset, 0, {"res": "QVGA", "range_m": 0.5}))
    (row,) = pose_accuracy_table(recs, roi_sequences=True, time_full_frame=True)
    # 6 visible tags; the decimated discovery search of the first frame may miss the
    # oblique one, which the windows from the first pose then find.
    assert row["n_frames"] == 3 and row["det_rate"] >= 5 / 6
    assert row["corner_rms_px"] < 0.2
    assert row["rig_n"] + row["rig_one_tag"] == 3 and row["rig_n"] >= 2
    assert row["single_n"] >= 5
    # the rig solve is near its bound and not flipped
    assert row["rig_flip_rate"] == 0.0
    assert row["rig_pos_med_mm"] < 4 * row["rig_bound_med_mm"] + 0.5
    for k in ("det_ms", "det_roi_ms", "det_full_ms", "pnp_ms"):
        assert row[k] > 0


def test_multi_tag_beats_single_tag_on_rendered_frames(renderer):
    """Target at 0.6-0.9 m turned about 225 deg so two of its side tags face the
    observer's +x camera (one camera, two tags): the joint solve over both tags is
    more accurate than the single-tag solves, in position and rotation. Median ratios
    multi/single over scene seeds 0-7 (12 views each): position 0.42-0.87, rotation
    0.49-0.77; without the tag-model corner fit they were about 1.1 (the edge-fit
    corner biases cancelled the gain)."""
    from tpods_vision.vision.detection import AprilTagDetector
    from tpods_vision.vision.pnp import TagObservation, solve_joint, solve_single
    from tpods_vision.vision.rig import module_tags

    spec = {s.tag_id: s for s in module_tags(1)}
    det = AprilTagDetector()
    rng = np.random.default_rng(0)
    single, multi = [], []
    for k in range(12):
        x, y, h = 0.6 + 0.3 * rng.random(), rng.uniform(-0.05, 0.05), 225 + rng.uniform(-8, 8)
        res = renderer.render(scene(x, y, h, seed=k), 0.0)
        f = next(f for f in res.frameset.frames if f.camera == "m0/+x")
        T_true = true_T_o_t(res.truth)
        obs = [TagObservation(d.tag_id, f.camera, d.corners_px, f.intrinsics, f.T_b_c,
                              spec[d.tag_id].T_b_g, spec[d.tag_id].edge_m)
               for d in det.detect(f.image) if d.tag_id in spec]
        if len(obs) != 2:
            continue
        single += [pose_errors(solve_single(o).best.T_o_t, T_true) for o in obs]
        multi.append(pose_errors(solve_joint(obs)[0].best.T_o_t, T_true))
    assert len(multi) >= 8
    s, m = np.median(single, axis=0), np.median(multi, axis=0)
    assert m[0] < 0.9 * s[0], (m, s)
    assert m[1] < 0.9 * s[1], (m, s)
