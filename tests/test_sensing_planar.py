"""The Teensy's planar pose solve (``[sensing.camera] solver = "planar"``) against
independent truths: exact recovery from noiseless corners, its covariance against the
scatter of a Monte Carlo over corner noise, the information inequality against the
six-dof solve's planar marginal, and the reader's dropping of a solve without a finite
covariance."""

import dataclasses

import numpy as np
import pytest

from tpods_vision.config import ConfigError
from tpods_vision.geometry import invert, planar_transform
from tpods_vision.module_config import load_module_config
from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.pnp import TagObservation, cramer_rao_bound, planar
from tpods_vision.vision.pose import build_tag_map
from tpods_vision.vision.rig import camera_extrinsics, tag_corners_g
from tpods_vision.vision.sensing.onboard import TeensyReader
from tpods_vision.vision.sensing.planar import refine_planar
from tpods_vision.vision.sensing.profile import load_profile


@pytest.fixture(scope="module")
def geometry():
    """QQVGA +x camera of module 0 and the face tag of module 1 that faces it."""
    m = load_module_config(None)
    tm = build_tag_map(2, m.rig, m.module.edge_m)
    T_b_c = camera_extrinsics("+x", m.rig, m.module.edge_m)
    cam = CameraIntrinsics().scaled(160, 120)
    spec = next(s for _, (mod, s) in tm.items()
                if mod == 1 and (planar_transform(0.4, 0, 0) @ s.T_b_g)[0, 2] < -0.9)
    return tm, T_b_c, cam, spec


def _obs(geometry, pose, noise=None):
    _, T_b_c, cam, spec = geometry
    T_c_g = invert(T_b_c) @ planar_transform(*pose) @ spec.T_b_g
    uv = cam.project(tag_corners_g(spec.edge_m) @ T_c_g[:3, :3].T + T_c_g[:3, 3])
    if noise is not None:
        uv = uv + noise
    return TagObservation(spec.tag_id, "+x", uv, cam, T_b_c, spec.T_b_g, spec.edge_m)


def test_noiseless_corners_give_the_pose(geometry):
    truth = np.array([0.42, 0.013, np.radians(7.0)])
    p, cov, rms = refine_planar([_obs(geometry, truth)], truth + [0.01, -0.01, 0.05], 0.3)
    np.testing.assert_allclose(p, truth, atol=1e-9)
    assert rms < 1e-8
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_covariance_matches_monte_carlo_scatter(geometry):
    truth = np.array([0.4, 0.005, np.radians(-4.0)])
    sigma, n = 0.2, 600
    rng = np.random.default_rng(11)
    est, covs = [], []
    for _ in range(n):
        o = _obs(geometry, truth, sigma * rng.standard_normal((4, 2)))
        p, cov, _ = refine_planar([o], truth, sigma)
        est.append(p - truth)
        covs.append(cov)
    E = np.array(est)
    S = np.cov(E.T)
    C = np.mean(covs, axis=0)
    # relative standard error of a variance from 600 samples: sqrt(2 / 600) = 6 %
    np.testing.assert_allclose(np.diag(S), np.diag(C), rtol=0.2)
    nees = np.mean([e @ np.linalg.solve(c, e) for e, c in zip(E, covs, strict=True)])
    assert nees == pytest.approx(3.0, abs=0.35)
    assert np.all(np.abs(E.mean(axis=0)) < 3 * np.sqrt(np.diag(C) / n) + 1e-6)


def test_planar_information_beats_six_dof_marginal(geometry):
    # constraining height, roll and pitch can only add information: the planar
    # covariance is below the six-dof bound's planar marginal (same corner sigma)
    for pose in ([0.4, 0.0, 0.0], [0.5, 0.02, 0.2], [0.3, -0.03, -0.3]):
        pose = np.asarray(pose)
        o = _obs(geometry, pose)
        T = planar_transform(*pose)
        _, c3_6 = planar(T, cramer_rao_bound([o], T, 0.3))
        _, c3_p, _ = refine_planar([o], pose, 0.3)
        assert np.min(np.linalg.eigvalsh(c3_6 - c3_p)) > -1e-12
        # and the gain is real at these ranges (depth ~2x, yaw ~20 % at 0.4 m)
        assert c3_p[2, 2] < 0.9 * c3_6[2, 2]


def test_reader_planar_solver_and_drop(geometry):
    tm, T_b_c, cam, spec = geometry
    prof = load_profile("openmv-h7")
    pl = dataclasses.replace(prof, camera=dataclasses.replace(prof.camera, solver="planar"))
    truth = np.array([0.4, 0.004, np.radians(3.0)])
    o = _obs(geometry, truth, 0.05 * np.random.default_rng(2).standard_normal((4, 2)))
    (m,) = TeensyReader(pl, tm, 0).solve({1: [o]}, 0.0)
    c = m.candidates[0]
    assert len(m.candidates) == 1                       # mixture collapse on
    assert np.all(np.isfinite(c.cov3)) and abs(c.T_o_t[2, 3]) < 1e-12
    assert np.hypot(*(c.planar[:2] - truth[:2])) < 2e-3
    # a perfect integer square seen head-on: the six-dof solve has no finite
    # covariance; the reader drops it (counted) instead of handing it to the EKF
    sq = np.array([[68.5, 64.5], [90.5, 64.5], [90.5, 86.5], [68.5, 86.5]])
    o_sq = TagObservation(spec.tag_id, "+x", sq, cam, T_b_c, spec.T_b_g, spec.edge_m)
    rd = TeensyReader(prof, tm, 0)
    assert rd.solve({1: [o_sq]}, 0.0) == []
    assert rd.dropped == {"non-finite": 1}


def test_solver_key_is_validated(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('[sensing]\nprofile = "x"\n[sensing.camera]\nprocessing = "camera"\n'
                 'solver = "5dof"\n')
    with pytest.raises(ConfigError, match="sensing.camera.solver"):
        load_profile(str(f))
