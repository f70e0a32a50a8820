"""The package's public functions survive the import of their same-named submodules."""

import importlib

import tpods_vision.datasets as ds


def test_generate_and_verify_stay_functions_after_submodule_import():
    importlib.import_module("tpods_vision.datasets.verify")
    importlib.import_module("tpods_vision.datasets.generate")
    from tpods_vision.datasets.verify import verify as verify_fn  # the submodule's own

    assert callable(ds.verify) and callable(ds.generate)
    assert ds.verify.__module__ == "tpods_vision.datasets"
    assert ds.generate.__module__ == "tpods_vision.datasets"
    assert verify_fn.__module__ == "tpods_vision.datasets.verify"


def test_verify_function_reports_a_missing_dataset(tmp_path):
    importlib.import_module("tpods_vision.datasets.verify")
    try:
        ds.verify(tmp_path / "absent")
    except (FileNotFoundError, ValueError) as e:
        assert "absent" in str(e)
    else:
        raise AssertionError("verify of a missing directory must fail")
