"""The dataset's truth as a Hugging Face ``datasets`` Parquet dataset (optional package).

Runs when Hugging Face ``datasets`` is installed (CI's wheel check installs it beside
tpods-vision and runs the README's one-liner, ``scripts/check_wheel.sh``); the values
are compared with this project's own loader.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from tpods_vision.datasets.format import DatasetError
from tpods_vision.datasets.generate import generate
from tpods_vision.datasets.recipe import recipe_from_dict

from tpods_vision import datasets

SMALL = {"dataset": {"name": "hf", "seed": 5, "sequences": 2, "frames_per_sequence": 1},
         "scene": {"modules": 2, "range_m": [0.3, 0.6], "bearing_deg": [-20.0, 20.0]},
         "camera": {"resolution": "QQVGA", "supersample": 1, "table_texture_px": 64}}


def _hf():
    hf = pytest.importorskip("datasets")  # Hugging Face datasets: optional
    if not callable(getattr(hf, "load_dataset", None)):
        pytest.skip("`import datasets` is not Hugging Face datasets here (shadowed)")
    return hf


@pytest.fixture(scope="module")
def ds_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("hf")
    generate(recipe_from_dict(SMALL), out, workers=1, progress=False)
    return out


def test_truth_files_in_sequence_order(ds_dir):
    from tpods_vision.datasets.hf import truth_files

    files = truth_files(ds_dir)
    man = json.loads((ds_dir / "manifest.json").read_text())
    assert files == [str((ds_dir / rel).resolve()) for rel in man["truth"]]


def test_load_truth_without_hf_is_one_line_error(monkeypatch, ds_dir):
    import builtins

    real = builtins.__import__

    def no_hf(name, *a, **k):
        if name == "datasets":
            raise ImportError("no datasets")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_hf)
    from tpods_vision.datasets.hf import load_truth

    with pytest.raises(DatasetError, match="pip install datasets"):
        load_truth(ds_dir)


def test_hf_one_liner_loads_the_truth(ds_dir, tmp_path):
    hf = _hf()
    # the README's one-liner: the folder itself (its card's configs name truth/*.parquet)
    truth = hf.load_dataset(str(ds_dir), split="train", cache_dir=str(tmp_path / "c1"))
    ours = datasets.open(ds_dir)
    assert truth.num_rows == len(ours) == 2 * 8
    for i in (0, 5, len(ours) - 1):
        r, s = truth[i], ours[i]
        assert (r["frame"], r["camera"], r["image"]) == (s.frame, s.camera,
                                                         s.image_path.relative_to(ds_dir)
                                                         .as_posix())
        np.testing.assert_array_equal(np.reshape(r["T_w_c"], (4, 4)), s.T_w_c)
        for m in r["modules"]:
            np.testing.assert_array_equal(np.reshape(m["T_c_b"], (4, 4)), s.T_c_b[m["module"]])
        assert [t["id"] for t in r["tags"]] == [t.id for t in s.tags]
        for t, u in zip(r["tags"], s.tags, strict=True):
            np.testing.assert_array_equal(np.reshape(t["corners_px"], (4, 2)), u.corners_px)
            assert t["visible"] == u.visible


def test_load_truth_with_images(ds_dir, tmp_path):
    _hf()
    from tpods_vision.datasets.hf import load_truth

    truth = load_truth(ds_dir, images=True, cache_dir=tmp_path / "c2")
    ours = datasets.open(ds_dir)
    r = truth[3]
    np.testing.assert_array_equal(np.asarray(r["image"]), ours[3].image)
