"""Domain randomisation of datasets (issue 19): recipe validation, records, determinism
(1 and 2 workers, Dask), ``verify`` over the records, and recipes without it unchanged."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from tpods_vision.datasets.format import DatasetError
from tpods_vision.datasets.generate import generate, shard_files
from tpods_vision.datasets.randomise import (
    QUANTITIES,
    RANDOM_SCHEMA,
    random_path,
    read_records,
)
from tpods_vision.datasets.recipe import load_recipe, recipe_from_dict
from tpods_vision.datasets.verify import verify

from tpods_vision.config import ConfigError
from tpods_vision.resources import config_path

ALL_ON = {q: {"enabled": True} for q in QUANTITIES}
# 2 sequences x 2 instants x 8 QQVGA cameras, every quantity randomised
TINY = {"dataset": {"name": "tiny-rand", "seed": 11, "sequences": 2, "frames_per_sequence": 2},
        "scene": {"range_m": [0.3, 0.8]},
        "camera": {"resolution": "QQVGA", "supersample": 1, "table_texture_px": 64},
        "randomise": ALL_ON}


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rand1")
    res = generate(recipe_from_dict(TINY), out, workers=1, progress=False)
    assert res.shards_generated == 2
    return out


def test_records_written_listed_and_complete(one_worker):
    man = json.loads((one_worker / "manifest.json").read_text())
    assert man["recipe"]["randomise"]["lens"]["enabled"] is True
    for s in range(2):
        rel = random_path(s)
        assert rel in man["files"]
        assert rel in shard_files(recipe_from_dict(TINY), s)
        rows = read_records(one_worker / rel)
        assert len(rows) == 2 * 8  # frames x cameras (2 modules x 4 faces)
        assert [r["frame"] for r in rows] == [s * 2 + i for i in range(2) for _ in range(8)]
        assert all(r["randomised"] == list(QUANTITIES) for r in rows)
        marker = json.loads((one_worker / f"shards/seq_{s:06d}.done").read_text())
        # each camera's drawn lens is the one in the shard's marker (the true camera)
        for r in rows[:8]:
            intr = marker["cameras"][r["camera"]]["intrinsics"]
            assert (intr["fx"], intr["fy"], intr["cx"], intr["cy"]) == (r["fx"], r["fy"],
                                                                         r["cx"], r["cy"])
            assert intr["dist"] == r["dist"]
    rows0 = read_records(one_worker / random_path(0))
    # per-frame quantities change between frames, per-sequence ones do not
    assert rows0[0]["light_azimuth_deg"] != rows0[8]["light_azimuth_deg"]
    assert rows0[0]["tag_edge_m"] == rows0[8]["tag_edge_m"]
    assert rows0[0]["fx"] != rows0[1]["fx"]  # per camera
    assert verify(one_worker).ok


def test_two_workers_bit_identical(one_worker, tmp_path):
    generate(recipe_from_dict(TINY), tmp_path, workers=2, progress=False)
    a, b = tree_bytes(one_worker), tree_bytes(tmp_path)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []


def test_dask_bit_identical(one_worker, tmp_path):
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=40) as cluster:
        generate(recipe_from_dict(TINY), tmp_path, scheduler=cluster.scheduler_address,
                 progress=False)
    a, b = tree_bytes(one_worker), tree_bytes(tmp_path)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []


def test_verify_covers_records(one_worker, tmp_path):
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    d = tmp_path / "ds"
    shutil.copytree(one_worker, d)
    rel = random_path(1)
    # a record with a NaN value, written with the right schema: hash and content both bad
    t = pq.read_table(d / rel)
    col = t.column("light_ambient").to_pylist()
    col[3] = float("nan")
    t = t.set_column(t.schema.get_field_index("light_ambient"), "light_ambient",
                     pa.array(col, pa.float64()))
    pq.write_table(t, d / rel)
    rep = verify(d)
    assert rel in rep.corrupt
    with pytest.raises(DatasetError, match="row 3 column light_ambient: not finite"):
        read_records(d / rel)
    (d / rel).unlink()
    rep = verify(d)
    assert rel in rep.missing and not rep.ok


def test_off_is_byte_identical_recipe():
    base = {k: v for k, v in TINY.items() if k != "randomise"}
    off = dict(base, randomise={q: {"enabled": False} for q in QUANTITIES})
    assert recipe_from_dict(off).to_json() == recipe_from_dict(base).to_json()
    assert "randomise" not in recipe_from_dict(base).to_dict()
    assert random_path(0) not in shard_files(recipe_from_dict(base), 0)
    # one quantity on: only its switch changes the recipe, and its stream is its own
    one = dict(base, randomise={"albedo": {"enabled": True}})
    assert recipe_from_dict(one).randomise.enabled == ("albedo",)


def test_off_dataset_has_no_records_and_same_images(tmp_path):
    base = {k: v for k, v in TINY.items() if k != "randomise"}
    base = dict(base, dataset=dict(base["dataset"], sequences=1, frames_per_sequence=1))
    off = dict(base, randomise={"light": {"enabled": False}})
    generate(recipe_from_dict(base), tmp_path / "a", progress=False)
    generate(recipe_from_dict(off), tmp_path / "b", progress=False)
    a, b = tree_bytes(tmp_path / "a"), tree_bytes(tmp_path / "b")
    assert a == b
    assert not any(k.startswith("random/") for k in a)


@pytest.mark.parametrize("table, key, match", [
    ({"light": {"directional": [1.0, 0.5]}}, "randomise.light.directional", "lo <= hi"),
    ({"exposure": {"gain": [0.0, 1.0]}}, "randomise.exposure.gain", ""),
    ({"table": {"textures": ["marble"]}}, "randomise.table.textures", "granite"),
    ({"tag": {"families": ["tagCircle21h7"]}}, "randomise.tag.families", "tag25h9"),
    ({"tag": {"edge_mm": [5.0, 40.0]}}, "randomise.tag.edge_mm", ""),
    ({"lens": {"focal_rel_std": float("nan")}}, "randomise.lens.focal_rel_std", ""),
    ({"lens": {"focal_std": 0.1}}, "randomise.lens.focal_std", "known keys"),
    ({"sensing": {"profiles": ["openmv-h8"]}}, "randomise.sensing.profiles", "openmv-h7"),
    ({"albedo": {"body": [0.2, float("inf")]}}, "randomise.albedo.body", ""),
])
def test_bad_values_name_file_and_key(tmp_path, table, key, match):
    data = dict(TINY, randomise=table)
    with pytest.raises(ConfigError) as e:
        recipe_from_dict(data, source="r.toml")
    msg = str(e.value)
    assert "r.toml" in msg and key in msg and match in msg


def test_cli_bad_recipe_is_one_line_exit_2(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[randomise.light]\nenabled = true\nambient = [0.5, 0.1]\n')
    r = subprocess.run([sys.executable, "-m", "tpods_vision.cli", "dataset", "generate",
                        str(p), "--out", str(tmp_path / "out")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert str(p) in lines[0] and "randomise.light.ambient" in lines[0]


def test_shipped_randomised_recipe_loads():
    rec = load_recipe(config_path("datasets", "randomised.toml"))
    assert rec.randomise.enabled == QUANTITIES
    assert len(RANDOM_SCHEMA) == 36


def test_typed_records_round_trip(one_worker):
    """load_frames gives back exactly the draws generate rendered with (typed)."""
    from tpods_vision.datasets.plan import plan_sequence
    from tpods_vision.datasets.randomise import draw_sequence, load_frames
    from tpods_vision.datasets.render import DatasetRenderer

    rec = recipe_from_dict(TINY)
    dr = DatasetRenderer(rec)
    for s in range(2):
        draws = draw_sequence(rec, plan_sequence(rec, s), dr._intrinsics0, dr._sensor0,
                              rec.cameras)
        assert load_frames(one_worker / random_path(s)) == draws


def test_loader_gives_each_sequence_its_lenses(one_worker):
    """A lens-randomised dataset's samples carry their own sequence's true lens (the
    marker's, = the records'), not the manifest's (sequence 0's)."""
    from tpods_vision import datasets

    ds = datasets.open(one_worker)
    rows = {(r["sequence"], r["index"], r["camera"]): r
            for s in range(2) for r in read_records(one_worker / random_path(s))}
    for smp in ds:
        r = rows[(smp.sequence, smp.index, smp.camera)]
        assert (smp.intrinsics.fx, smp.intrinsics.cy, smp.intrinsics.dist) == \
            (r["fx"], r["cy"], tuple(r["dist"]))
    s1 = ds.get(2, "m0/+x")
    assert s1.sequence == 1 and s1.intrinsics != ds.intrinsics("m0/+x")


def test_repair_regenerates_a_lost_record(one_worker, tmp_path):
    """A deleted record file: verify reports it, repair redoes its shard, same bytes."""
    import shutil

    from tpods_vision.datasets.generate import repair

    d = tmp_path / "ds"
    shutil.copytree(one_worker, d)
    (d / random_path(1)).unlink()
    assert random_path(1) in verify(d).missing
    res = repair(d, progress=False)
    assert res.shards_repaired == (1,)
    assert tree_bytes(d) == tree_bytes(one_worker)


def test_quantities_off_render_as_the_plain_path(tmp_path):
    """With randomisation on but every draw neutral (a lens of zero spread), the images
    and truth are the plain recipe's bit for bit, and the records hold the plain path's
    values (the plan's exposure, light, texture; the renderer's defaults)."""
    from tpods_vision.datasets.plan import plan_sequence

    base = {k: v for k, v in TINY.items() if k != "randomise"}
    zero = dict(base, randomise={"lens": {"enabled": True, "focal_rel_std": 0.0,
                                          "principal_px_std": 0.0, "radial_rel_std": 0.0,
                                          "tangential_std": 0.0}})
    generate(recipe_from_dict(base), tmp_path / "a", progress=False)
    generate(recipe_from_dict(zero), tmp_path / "b", progress=False)
    a, b = tree_bytes(tmp_path / "a"), tree_bytes(tmp_path / "b")
    for k in a:
        if k.startswith(("images/", "truth/")):
            assert a[k] == b[k], k
    rec = recipe_from_dict(base)
    for s in range(2):
        plan = plan_sequence(rec, s)
        rows = read_records(tmp_path / "b" / random_path(s))
        r = rows[0]
        assert r["exposure_s"] == plan.exposure_s and r["light_directional"] == \
            plan.light_intensity and r["table_texture"] == plan.table_texture
        assert (r["light_ambient"], r["body_albedo"], r["background"]) == (0.45, 0.35, 0.25)
        assert r["read_noise_e"] == plan.read_noise_dn * 4000.0 / 255.0
