"""bench/swarm_render.py's cost-against-N tables against closed forms, and its refusal
of bad arguments (one line, exit 2)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest


def _bench():
    path = Path(__file__).resolve().parents[1] / "bench" / "swarm_render.py"
    spec = importlib.util.spec_from_file_location("bench_swarm_render", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(n, drawn, tags, cpu):
    images = 4 * n * 10.0
    return {"config": "c", "cameras": 4 * n, "images_per_sim_s": images,
            "drawn_per_sim_s": drawn, "tags_per_sim_s": tags, "cpu_s_per_sim_s": cpu,
            "cpu_ms_per_image": 1e3 * cpu / images, "cpu_ms_per_tag": 1e3 * cpu / tags}


def test_cost_model_recovers_a_linear_cost():
    """CPU = 1 ms an image + 3 ms more a drawn one + 2 ms a tag exactly: the fit gives
    1, 3 and 2, no residual; the per-image ratio grows as the tags per image do."""
    b = _bench()
    data = {n: (d, t) for n, d, t in [(2, 60.0, 20.0), (4, 140.0, 70.0), (8, 300.0, 380.0),
                                      (16, 480.0, 1500.0)]}
    rows = {n: [_row(n, d, t, 1e-3 * 40.0 * n + 3e-3 * d + 2e-3 * t)]
            for n, (d, t) in data.items()}
    sc = b.scaling_rows(rows)
    assert [r["n"] for r in sc] == [2, 4, 8, 16]
    assert sc[0]["per_image_vs_first"] == 1.0 and sc[0]["per_tag_vs_first"] == 1.0
    first = rows[2][0]
    for r in sc:
        row = rows[r["n"]][0]
        assert r["per_image_vs_first"] == pytest.approx(
            row["cpu_ms_per_image"] / first["cpu_ms_per_image"])
        assert r["tags_per_image"] == pytest.approx(row["tags_per_sim_s"]
                                                    / row["images_per_sim_s"])
    (m,) = b.cost_model(sc)
    assert m["ms_per_image"] == pytest.approx(1.0, rel=1e-9)
    assert m["ms_per_drawn_image"] == pytest.approx(3.0, rel=1e-9)
    assert m["ms_per_tag"] == pytest.approx(2.0, rel=1e-9)
    assert m["max_rel_residual"] < 1e-9


@pytest.mark.parametrize("argv, what", [(["--n", "1"], "--n"), (["--duration", "nan"],
                                                                "--duration"),
                                        (["--duration", "-1"], "--duration"),
                                        (["--repeats", "0"], "--repeats")])
def test_bad_arguments_refused(argv, what, capsys):
    assert _bench().main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and what in err and "Traceback" not in err
