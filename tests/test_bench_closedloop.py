"""bench/closedloop.py and bench/memory.py: their --json layout and bad input."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest


def _bench(name: str):
    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("argv", [["--duration", "nan"], ["--duration", "-1"],
                                  ["--repeat", "0"], ["--scenario", "no-such-scenario"]])
def test_closedloop_bad_input_is_one_line(argv, capsys):
    assert _bench("closedloop").main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bench/closedloop.py: ") and "\n" not in err


@pytest.mark.parametrize("argv", [["--duration", "inf"], ["--every", "0"]])
def test_memory_bad_input_is_one_line(argv, capsys):
    assert _bench("memory").main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bench/memory.py: ") and "\n" not in err


def test_closedloop_json_layout(capsys):
    """runs.<mode>.rtf / ms_per_step as before, plus cpu_utilisation, cpu_ms_per_step
    and gl_renderer; --compare adds the sequential and baseline runs and the ratios,
    with the same bits."""
    assert _bench("closedloop").main(["--duration", "0.3", "--compare", "--repeat", "1",
                                      "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["runs"]) == {"vision", "vision-previous", "vision-sequential",
                                "vision-baseline",
                                "vision-uncompiled", "vision-observer-cams", "mocap",
                                "truth"}
    for r in out["runs"].values():
        assert r["rtf"] > 0 and 0 < r["cpu_utilisation"] < 64
        assert set(r["ms_per_step"]) >= {"render", "detect", "pnp", "ekf", "control",
                                         "dynamics"}
    assert out["runs"]["vision"]["ms_per_step"]["render"] > 0
    assert out["gl_renderer"]
    for key in ("overlap_speedup", "pipeline_speedup", "speedup_vs_baseline",
                "compiled_speedup",
                "observer_cams_speedup"):
        sp = out[key]
        assert sp["same_bits"] is True and len(sp["per_pair"]) == 1, key


def test_closedloop_overlap_parts(capsys):
    """--overlap-parts: each part of the overlap pass off alone, the same bits, and
    timed_run restores every switch it turned."""
    bench = _bench("closedloop")
    from tpods_vision.closedloop import assemble
    from tpods_vision.closedloop.runner import ClosedLoopRunner

    before = (assemble.WARM_UP_DETECTION, ClosedLoopRunner.switch_interval_s)
    assert bench.main(["--duration", "0.3", "--compare", "--repeat", "1",
                       "--overlap-parts", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["overlap_part_speedups"]) == set(bench.OVERLAP_PARTS)
    for part, sp in out["overlap_part_speedups"].items():
        assert sp["same_bits"] is True and f"vision-no-{part}" in out["runs"], part
    assert (assemble.WARM_UP_DETECTION, ClosedLoopRunner.switch_interval_s) == before


def test_memory_json(capsys):
    assert _bench("memory").main(["--duration", "0.6", "--every", "0.2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [round(s["t_s"], 6) for s in out["samples"]][:3] == [0.0, 0.2, 0.4]
    assert out["peak_rss_mb"] >= out["rss_end_mb"] > 0
    assert out["log_rows"] == 7 and out["snapshots"] == 1
    # fit samples at 0, 0.2, 0.4 during the run: 2 in the second half, no slope (not 0)
    assert out["growth_mb_per_sim_min"] is None and out["growth_samples"] == 3


def test_memory_slope_samples_do_not_follow_every(capsys):
    """--every sets the table's rows only: the growth is fitted to samples every
    SLOPE_EVERY_S (0.5 s), so a run with a coarse --every still measures it."""
    bench = _bench("memory")
    assert bench.main(["--duration", "2.2", "--every", "1.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [round(s["t_s"], 6) for s in out["samples"]][:2] == [0.0, 1.5]
    assert out["growth_samples"] == 5          # 0, 0.5, 1.0, 1.5, 2.0
    assert out["growth_mb_per_sim_min"] is not None


def test_memory_growth_slope():
    bench = _bench("memory")
    t = np.arange(8.0)
    assert bench.growth_mb_per_min(t, 100.0 + 0.5 * t) == pytest.approx(30.0)
    assert bench.growth_mb_per_min(t[:4], np.full(4, 7.0)) is None    # 2 in the half
    assert bench.growth_mb_per_min(t[:5], np.full(5, 7.0)) == pytest.approx(0.0, abs=1e-9)


def test_dynamics_bench_hot_path_json(capsys):
    """bench/dynamics.py --json: the closed loop's single-module hot path before / now,
    the same bits, now not slower (a loose bound: the machine is shared)."""
    assert _bench("dynamics").main(["--json", "--steps", "2"]) == 0
    r = json.loads(capsys.readouterr().out)["module_steps_per_s"]
    assert r["hot_path_same_bits"] is True
    assert 0 < r["hot_path_us_now"] < 1.5 * r["hot_path_us_before"]


def test_render_bench_compiled_json(capsys):
    """bench/render.py --compiled --json: CPU per render of both image formation paths
    and the same bits."""
    assert _bench("render").main(["--compiled", "--quick", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["same_bits"] is True and out["renders"] == 30
    for kind in ("numpy", "compiled"):
        assert out["cpu_ms_per_render"][kind]["python"] >= 0
