"""The N-module loop end to end (tpods_vision.swarm): determinism, the run directory,
`tpods run --json`, shared estimates over the lossy link. Full scenario checks (the
issue's done-when figures) are the slow tests at the end."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from tpods_vision import cli
from tpods_vision.closedloop.scenario import shipped_scenario
from tpods_vision.swarm.assemble import build_runner, execute
from tpods_vision.swarm.output import module_columns, track_columns
from tpods_vision.swarm.scenario import load_swarm


def scenario(name, mode=None, duration=None, **kw):
    sc = load_swarm(shipped_scenario(name))
    if mode:
        sc = dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing, mode=mode))
    if duration:
        sc = dataclasses.replace(sc, duration_s=duration)
    return dataclasses.replace(sc, **kw)


def same_bits(a, b):
    ca, cb = module_columns(a), module_columns(b)
    ta, tb = track_columns(a), track_columns(b)
    for x, y in ((ca, cb), (ta, tb)):
        assert x.keys() == y.keys()
        for k in x:
            u, v = np.asarray(x[k]), np.asarray(y[k])
            assert np.array_equal(u, v, equal_nan=u.dtype.kind == "f"), k


def test_same_scenario_and_seed_same_bits_mocap():
    sc = scenario("relay-3", "mocap", 1.0)
    a, b = execute(sc, None, plots=False), execute(sc, None, plots=False)
    same_bits(a, b)
    c = execute(dataclasses.replace(sc, seed=sc.seed + 1), None, plots=False)
    assert not np.array_equal(track_columns(a)["est_px"], track_columns(c)["est_px"],
                              equal_nan=True)


def test_same_bits_vision_handoff_short():
    sc = scenario("handoff", duration=0.6)
    a, b = execute(sc, None, plots=False), execute(sc, None, plots=False)
    same_bits(a, b)
    tr = a.summary["tracks"]["obs->tgt"]
    assert tr["cameras"] == ["m0/+x"] and tr["inits"] == 1
    assert tr["est_rmse_pos_mm"] < 5.0


def test_run_directory_and_json(tmp_path, capsys):
    out = tmp_path / "run"
    code = cli.main(["run", "--scenario", "formation-4", "--mode", "mocap", "--duration",
                     "0.5", "--out", str(out), "--json"])
    assert code == 0
    obj = json.loads(capsys.readouterr().out)          # one strict JSON object
    assert obj["complete"] is True and obj["contacts"] == 0
    assert "formation_rms_mm" in obj
    assert set(obj["tracks"]) >= {"ne->hub", "nw->hub", "sw->hub", "se->hub"}
    for v in obj["tracks"].values():
        assert math.isfinite(v["est_rmse_pos_mm"])
    run = json.loads((out / "run.json").read_text())
    assert run["complete"] is True
    for f in run["files"]:
        assert (out / f).is_file(), f
    for key in obj["tracks"]:
        o, t = key.split("->")
        truth = (out / "tracks" / f"{o}-{t}_truth.tum").read_text().splitlines()
        est = (out / "tracks" / f"{o}-{t}_est.tum").read_text().splitlines()
        # tracks start at their first measurement (t = 0 captured, 0.03 s latency)
        assert len(truth) == 5 and len(est) >= 4 and len(truth[0].split()) == 8
    log = pq.read_table(out / "log.parquet").to_pydict()
    assert sorted(set(log["module"])) == [0, 1, 2, 3, 4]
    assert len(log["t"]) == 5 * 6
    tracks = pq.read_table(out / "tracks.parquet").to_pydict()
    assert {"observer", "target", "est_px", "true_px"} <= set(tracks)
    assert json.loads((out / "contacts.json").read_text()) == []
    for png in ("paths.png", "formation.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the table form
    code = cli.main(["run", "--scenario", "formation-4", "--mode", "truth", "--duration",
                     "0.3", "--out", str(tmp_path / "r2"), "--no-plots"])
    text = capsys.readouterr().out
    assert code == 0 and "multi-module run formation-4" in text and "contacts 0" in text


def test_relay_shared_estimate_over_lossy_link():
    sc = scenario("relay-3", "mocap", 4.0)
    sc = dataclasses.replace(sc, link=dataclasses.replace(sc.link, loss=0.3))
    r = build_runner(sc)
    seen = []
    orig = r._link_receive

    def spy():
        before = dict(r.received)
        orig()
        for key, val in r.received.items():
            if before.get(key) is not val:
                seen.append((r.t, val[0]))
    r._link_receive = spy
    out = r.run()
    link = out.summary["link"]
    n, lost = link["sent"], link["lost"]
    assert n >= 30
    # binomial(n, 0.3): within 4 sigma
    assert abs(lost - 0.3 * n) <= 4 * math.sqrt(n * 0.3 * 0.7)
    assert link["delivered"] == n - lost
    # a message is taken in at the first controller step at least the link latency
    # after it was sent (its age is then compensated, swarm.compose.propagate)
    lat, per = sc.link.latency_s, sc.control.period_s
    assert seen and all(lat - 1e-9 <= t - ts < lat + per for t, ts in seen)
    comp = out.summary["composed"]["A->C via B"]
    assert comp["available_frac"] > 0.8 and comp["est_rmse_pos_mm"] < 5.0
    # A has no track of C of its own (sees = ["B"])
    assert "A->C" not in out.summary["tracks"] and "A->B" in out.summary["tracks"]


def test_composed_estimate_consistent_mocap():
    """relay-3 with motion capture: the composed estimate's NEES (3-dof pose) is near 3
    (the composition covariance and the link's extrapolation are not overconfident)."""
    out = execute(scenario("relay-3", "mocap", 8.0), None, plots=False)
    nees = out.summary["composed"]["A->C via B"]["nees_mean"]
    assert 0.5 < nees < 6.0, nees


def test_truth_mode_runs_without_sensor():
    out = execute(scenario("assemble-3", "truth", 2.0), None, plots=False)
    assert out.complete and out.summary["tracks"] == {}
    assert out.summary["camera_images"] == 0


# ---------------------------------------------------------------- slow: done-when
@pytest.mark.slow
def test_formation_vision_within_3x_mocap_no_contacts():
    v = execute(scenario("formation-4", "vision"), None, plots=False).summary
    # the mocap twin tracks the hub only, as the vision run does (its side neighbours sit
    # between two cameras' fields of view): the same goal feedback, 5x fewer filters
    mc = scenario("formation-4", "mocap")
    mc = dataclasses.replace(mc, modules=tuple(
        dataclasses.replace(md, sees=("hub",)) if md.role == "active" else md
        for md in mc.modules))
    m = execute(mc, None, plots=False).summary
    assert set(v["tracks"]) == set(m["tracks"])
    assert v["contacts"] == 0 and m["contacts"] == 0 and v["off_table"] == 0
    assert v["formation_rms_mm"] <= 3.0 * m["formation_rms_mm"], (v["formation_rms_mm"],
                                                                   m["formation_rms_mm"])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["relay-3", "assemble-3"])
def test_relay_and_assemble_complete_without_unplanned_contact(name):
    s = execute(scenario(name), None, plots=False).summary
    assert s["complete"] and s["unplanned_contacts"] == 0 and s["off_table"] == 0
    for g in s["goals"].values():
        assert g["goal_final_mm"] < 20.0, s["goals"]


@pytest.mark.slow
def test_handoff_keeps_one_track_through_the_camera_change():
    s = execute(scenario("handoff"), None, plots=False).summary
    tr = s["tracks"]["obs->tgt"]
    assert tr["cameras"] == ["m0/+x", "m0/+y"]
    assert tr["inits"] == 1 and tr["lost"] == 0


def test_eval_multi_module_rows(tmp_path):
    """tpods eval's multi-module part: formation-4 run and tabled (mocap only, short)."""
    import argparse

    from tpods_vision.commands.eval import HEADERS, _formation_ratio, _multi_row, _run_multi

    args = argparse.Namespace(only="mocap", duration_scale=0.02, out=tmp_path)
    multi = _run_multi(args, ["ideal"])
    assert [n for n, _, _ in multi] == ["formation-4-mocap"]
    name, out, o = multi[0]
    assert o.complete and (out / "run.json").is_file()
    row = _multi_row(name, o.summary)
    assert len(row) == len(HEADERS) and row[0] == name
    assert row[9] == o.summary["formation_rms_mm"] and row[9] is not None
    assert _formation_ratio(multi) == {}      # no vision twin
