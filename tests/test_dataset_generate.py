"""Dataset generation: bit-identical for 1 and 2 local workers and for the Dask backend."""

from __future__ import annotations

from pathlib import Path

import pytest
from tpods_vision.datasets.generate import generate
from tpods_vision.datasets.recipe import recipe_from_dict

# tiny: 2 sequences x 2 instants x 8 QQVGA cameras, coarse table texture
TINY = {"dataset": {"name": "tiny", "seed": 7, "sequences": 2, "frames_per_sequence": 2},
        "scene": {"motion": "constant_velocity", "speed_mps_std": 0.05,
                  "yaw_rate_dps_std": 20.0, "range_m": [0.3, 0.8]},
        "camera": {"resolution": "QQVGA", "supersample": 1, "table_texture_px": 64,
                   "exposure_ms": [5.0, 20.0]}}


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` by relative path."""
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds1")
    res = generate(recipe_from_dict(TINY), out, workers=1, progress=False)
    assert res.shards_generated == 2 and res.images_generated == 2 * 2 * 8
    return out


def test_two_workers_bit_identical(one_worker, tmp_path):
    res = generate(recipe_from_dict(TINY), tmp_path, workers=2, progress=False)
    assert res.shards_generated == 2
    a, b = tree_bytes(one_worker), tree_bytes(tmp_path)
    assert sorted(a) == sorted(b)
    # images, tables, markers, recipe + manifest, card (README.md + contact_sheet.png)
    assert len(a) == 2 * 2 * 8 + 2 + 2 + 2 + 2
    assert all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]]


def test_dask_backend_bit_identical(one_worker, tmp_path):
    from distributed import LocalCluster

    # the --scheduler path: a running cluster reached by its address
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=40) as cluster:
        res = generate(recipe_from_dict(TINY), tmp_path, scheduler=cluster.scheduler_address,
                       progress=False)
    assert res.shards_generated == 2
    a, b = tree_bytes(one_worker), tree_bytes(tmp_path)
    assert sorted(a) == sorted(b)
    assert all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]]


def test_other_seed_differs_and_rerun_is_noop(one_worker, tmp_path):
    # a finished dataset: running again generates nothing and changes nothing
    before = tree_bytes(one_worker)
    res = generate(recipe_from_dict(TINY), one_worker, workers=1, progress=False)
    assert res.shards_generated == 0 and res.shards_done_before == 2
    assert tree_bytes(one_worker) == before
    # another recipe refuses the directory
    other = dict(TINY, dataset=dict(TINY["dataset"], seed=8))
    with pytest.raises(ValueError, match="different recipe"):
        generate(recipe_from_dict(other), one_worker, progress=False)
    # and makes other images (the seed is used)
    generate(recipe_from_dict(other), tmp_path, progress=False)
    img = "images/m0_px/000000.png"
    assert tree_bytes(tmp_path)[img] != before[img]


def test_calibration_file_is_the_true_camera(tmp_path):
    import numpy as np

    from tpods_vision import datasets
    from tpods_vision.vision.camera import openmv_h7

    cal = openmv_h7("QQVGA")
    cal = type(cal)(width=160, height=120, fx=cal.fx * 1.05, fy=cal.fy * 1.04, cx=81.0,
                    cy=58.5, dist=(-0.2, 0.05, 0.001, -0.001, 0.0))
    cal.to_yaml(tmp_path / "cam.yaml")
    rec = {"dataset": {"sequences": 1, "frames_per_sequence": 1},
           "camera": dict(TINY["camera"], calibration_file=str(tmp_path / "cam.yaml"))}
    generate(recipe_from_dict(rec), tmp_path / "ds", progress=False)
    ds = datasets.open(tmp_path / "ds")
    got = ds.intrinsics("m1/-y")
    np.testing.assert_allclose([got.fx, got.fy, got.cx, got.cy, *got.dist],
                               [cal.fx, cal.fy, cal.cx, cal.cy, *cal.dist], rtol=1e-12)
    # the stored corners follow that camera
    s = next(x for x in ds if x.visible_tags)
    lay = {t["id"]: t for m in ds.manifest["tags"].values() for t in m}
    from tpods_vision.vision.rig import tag_corners_t

    t = s.visible_tags[0]
    T = s.T_c_b[t.module] @ np.asarray(lay[t.id]["T_b_t"])
    uv = cal.project(tag_corners_t(lay[t.id]["edge_m"]) @ T[:3, :3].T + T[:3, 3])
    np.testing.assert_allclose(uv, t.corners_px, atol=1e-9)
