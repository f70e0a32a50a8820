"""bench/seeds.py: means over seeds equal the per-run figures' means; bad input."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest


def _bench():
    path = Path(__file__).resolve().parents[1] / "bench" / "seeds.py"
    spec = importlib.util.spec_from_file_location("bench_seeds", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("argv", [["--duration", "nan"], ["--duration", "0"],
                                  ["--scenarios", "no-such-scenario"]])
def test_seeds_bad_input_is_one_line(argv, capsys):
    assert _bench().main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bench/seeds.py: ") and "\n" not in err


def test_seeds_json_means(capsys):
    """Two mocap seeds of a short run: different seeds give different runs; the means
    are the runs' means and the same seed gives the same bits."""
    argv = ["--mode", "mocap", "--scenarios", "static-0.5m", "--seeds", "3", "4",
            "--duration", "1.0", "--json"]
    assert _bench().main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    runs = out["runs"]
    assert [r["seed"] for r in runs] == [3, 4]
    assert runs[0]["pos_mm"] != runs[1]["pos_mm"]
    m = out["means"]["static-0.5m"]
    assert m["pos_mm"] == pytest.approx(np.mean([r["pos_mm"] for r in runs]), rel=1e-12)
    assert m["pos_mm_sem"] == pytest.approx(
        np.std([r["pos_mm"] for r in runs], ddof=1) / np.sqrt(2), rel=1e-12)
    assert _bench().main(argv) == 0
    again = json.loads(capsys.readouterr().out)["runs"]
    assert again == runs


def test_second_half_rmse_closed_form():
    """Second-half RMSE: a 3-4-5 position error and a yaw error across the +-pi cut in
    the second half (the first half's large errors and the NaN steps are not counted)."""
    n = 10
    t = np.arange(n) * 0.1
    cols = {"t": t, "true_px": np.zeros(n), "true_py": np.zeros(n),
            "true_psi": np.full(n, -np.pi + 0.01)}
    cols["est_px"] = np.r_[np.full(5, 1.0), np.full(5, 0.003)]
    cols["est_py"] = np.r_[np.full(5, 1.0), np.full(5, 0.004)]
    cols["est_psi"] = np.r_[np.zeros(5), np.full(5, np.pi - 0.01)]
    cols["est_px"][-1] = np.nan                       # no estimate at that step
    pos, yaw = _bench().second_half_rmse(cols)
    assert pos == pytest.approx(5.0, rel=1e-12)
    assert yaw == pytest.approx(np.degrees(0.02), rel=1e-9)
    empty = {k: np.full(n, np.nan) if k.startswith("est") else v for k, v in cols.items()}
    assert all(np.isnan(_bench().second_half_rmse(empty)))
