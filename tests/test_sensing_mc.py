"""Monte Carlo NEES of the closed loop per sensing profile (bench/sensing_mc.py, slow).

Bounded version of the bench's check (the README's figures come from
``bench/sensing_mc.py --runs 20``): 4 runs of 6 s per scenario, the first quarter of
each run excluded; the run-averaged 3-dof NEES must lie inside the band of 3 x 4
degrees of freedom ([1.10, 5.83]) on both shipped profiles (each with the module's gyro;
the ideal profile with each tag's whole-tag-fit covariance), for the static target and
for the sinusoid. About 4-8 minutes on 2 loaded cores.
"""

import importlib.util
from pathlib import Path

import pytest

RUNS, DURATION = 4, 6.0


def _bench():
    path = Path(__file__).resolve().parents[1] / "bench" / "sensing_mc.py"
    spec = importlib.util.spec_from_file_location("sensing_mc_bench", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["static-0.5m", "sine"])
def test_openmv_nees_inside_band(scenario):
    r = _bench().run_mc(scenario, "openmv-h7", RUNS, DURATION, seed0=1)
    lo, hi = r["nees_band"]
    assert lo == pytest.approx(1.1009, abs=1e-3) and hi == pytest.approx(5.8342, abs=1e-3)
    assert r["steps"] > 30
    assert lo <= r["nees_mean"] <= hi, r


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["static-0.5m", "sine"])
def test_ideal_nees_inside_band(scenario):
    r = _bench().run_mc(scenario, "ideal", RUNS, DURATION, seed0=1)
    lo, hi = r["nees_band"]
    assert r["gyro"] and r["steps"] > 30
    assert lo <= r["nees_mean"] <= hi, r
