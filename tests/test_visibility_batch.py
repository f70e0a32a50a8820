"""The renderer's batched occlusion truth (rendering.visibility._occluded_rows, used by
cameras_tags_visibility) gives exactly the booleans of the per-camera, per-box slab loop
(segments_blocked) on random scenes, degenerate rows and the shipped swarm scenarios."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from tpods_vision.rendering.visibility import (
    _tag_points_g,
    cameras_tags_visibility,
    segments_blocked,
)

from tpods_vision.swarm.runner import initial_states
from tpods_vision.swarm.scenario import convoy_scenario, is_swarm, load_swarm
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.rig import RigConfig
from tpods_vision.vision.sensing.projection import CornerProjector, module_poses

EDGE = 0.10
SCENARIOS = Path(__file__).resolve().parents[1] / "configs" / "scenarios"
SWARMS = sorted(p.stem for p in SCENARIOS.glob("*.toml")
                if is_swarm(tomllib.loads(p.read_text())))


def _projector(n: int) -> CornerProjector:
    rig = RigConfig(mount_error_deg=0.5, mount_error_mm=0.5)
    return CornerProjector(n, openmv_h7("QVGA"), rig, EDGE, seed=1)


def _both(pr: CornerProjector, T_w_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(occluded from cameras_tags_visibility, occluded from the per-box loop, rows)."""
    T_w_g = T_w_b[pr.tag_module] @ np.array([t.T_b_g for t in pr.tags])
    T_w_c = np.array([T_w_b[c.module] @ c.T_b_c for c in pr.cameras])
    select = [np.flatnonzero(pr.tag_module != c.module) for c in pr.cameras]
    occ = [T_w_b[np.arange(len(T_w_b)) != c.module] for c in pr.cameras]
    big = (-10.0, 10.0, -10.0, 10.0)
    vis = cameras_tags_visibility(T_w_g, [t.edge_m for t in pr.tags], T_w_c, select,
                                  pr.intrinsics, big, occ, EDGE)
    got = np.array([r["occluded"] for rows in vis for r in rows])
    # the loop cameras_tags_visibility ran before (its sample points, the same einsum)
    _, samples_g = _tag_points_g(tuple(float(t.edge_m) for t in pr.tags))
    samples_w = (np.einsum("nij,nkj->nki", T_w_g[:, :3, :3], samples_g)
                 + T_w_g[:, None, :3, 3])
    want = []
    for c, s in enumerate(select):
        blocked = segments_blocked(T_w_c[c, :3, 3], samples_w[s].reshape(-1, 3), occ[c],
                                   EDGE / 2)
        want.extend(blocked.reshape(len(s), 9).any(axis=1).tolist())
    return got, np.array(want), len(got)


def _random_planar(n: int, rng: np.random.Generator, spread: float) -> np.ndarray:
    """n modules at random non-overlapping planar poses in a square of side ``spread``."""
    xy: list[np.ndarray] = []
    while len(xy) < n:
        p = rng.uniform(-spread / 2, spread / 2, 2)
        if all(np.hypot(*(p - q)) > 1.5 * EDGE for q in xy):
            xy.append(p)
    s = np.zeros((n, 6))
    s[:, :2] = xy
    s[:, 2] = rng.uniform(-np.pi, np.pi, n)
    return s


@pytest.mark.parametrize("n,seed", [(2, 0), (3, 1), (6, 2), (10, 3)])
def test_batched_occlusion_equals_per_box_loop_random(n, seed):
    rng = np.random.default_rng(seed)
    pr = _projector(n)
    hidden = 0
    for _ in range(4):
        got, want, rows = _both(pr, module_poses(_random_planar(n, rng, 0.25 * n + 0.3),
                                                 EDGE))
        assert rows == len(want) > 0
        np.testing.assert_array_equal(got, want)
        hidden += int(want.sum())
    if n > 2:
        assert hidden > 0               # the scenes do hide tags


def test_batched_occlusion_equals_per_box_loop_3d_and_degenerate():
    """Modules off the table plane at random attitudes, and exact rows (aligned cubes
    at equal y and yaw: segments parallel to slabs, samples on box faces)."""
    rng = np.random.default_rng(7)
    pr = _projector(5)
    from scipy.spatial.transform import Rotation
    for _ in range(6):
        T = module_poses(_random_planar(5, rng, 1.0), EDGE)
        T[:, :3, :3] = Rotation.random(5, random_state=rng.integers(1 << 31)).as_matrix()
        T[:, 2, 3] += rng.uniform(-0.2, 0.2, 5)
        got, want, _ = _both(pr, T)
        np.testing.assert_array_equal(got, want)
    hidden = 0
    for yaw in (0.0, np.pi / 2, np.pi):
        s = np.zeros((5, 6))
        s[:, 0] = 0.2 * np.arange(5)
        s[:, 2] = yaw
        got, want, _ = _both(pr, module_poses(s, EDGE))
        np.testing.assert_array_equal(got, want)
        hidden += int(want.sum())
    assert hidden > 0


def test_shipped_swarm_scenarios_found():
    assert len(SWARMS) >= 3


@pytest.mark.parametrize("name", SWARMS)
def test_batched_occlusion_equals_per_box_loop_shipped(name):
    """Every shipped swarm scenario's initial module poses (the two-module scenarios are
    covered by the renderer tests and the static-0.5m run's bits)."""
    sc = load_swarm(SCENARIOS / f"{name}.toml")
    pr = _projector(len(sc.modules))
    got, want, _ = _both(pr, module_poses(initial_states(sc), EDGE))
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("n", [8, 16])
def test_batched_occlusion_equals_per_box_loop_convoy(n):
    pr = _projector(n)
    got, want, _ = _both(pr, module_poses(initial_states(convoy_scenario(n)), EDGE))
    np.testing.assert_array_equal(got, want)
    assert want.sum() > 0               # rows of modules hide each other's tags
