"""Bench scripts refuse bad numbers (NaN, inf, out of range) and unknown files in one
line naming the argument, exit 2, before any run starts."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest


def _bench(name: str):
    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name,argv,word", [
    ("shared_command", ["--duration", "inf"], "--duration"),
    ("shared_command", ["--duration", "nan"], "--duration"),
    ("shared_command", ["--scenarios", "no-such-scenario"], "no-such-scenario"),
    ("estimate_sweep", ["--runs", "-1"], "--runs"),
    ("estimate_sweep", ["--q", "nan"], "--q nan"),
    ("estimate_sweep", ["--taus", "inf"], "--taus inf"),
    ("estimate_sweep", ["--scenario", "/no/such.toml"], "/no/such.toml"),
    ("estimate_floor", ["--runs", "0"], "--runs"),
])
def test_bench_bad_input_is_one_line(name, argv, word, capsys):
    assert _bench(name).main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"bench/{name}.py: ") and "\n" not in err and word in err
