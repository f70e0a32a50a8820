"""The rendered N-module sensor's cost, before and now, alternating (issue 14).

Runs ``convoy_scenario(N)`` (bench/scaling.py's swarm) with rendered sensing under
several sensor configurations, each in its own process (cold caches, as a fresh run),
alternating configurations ``--repeats`` times, and prints per configuration the best
wall time per simulated second of each stage, the process CPU time per simulated
second, the real-time factor and a digest of every measurement the sensor produced
(the same digest = the same bits):

* ``plain``: the sensor as before this bench (one thread, RenderedFrameSource with the
  renderer's ground truth, the whole-tag fit's default cache sizes);
* ``now``: the same-bits speed-ups (pose stages in ``POSE_WORKERS`` threads, batched
  frame source without ground truth, caches sized for the scenario), culling and
  fitting as ``plain``;
* ``now-1``: the same in one thread (what the threads add);
* ``cull``: ``now`` with ``cull = "no-modules"`` (cameras whose view provably holds
  no other module are not rendered; a flat placeholder keeps the search schedule; see
  rendering.batch): the same bits;
* ``goal``: ``now`` with ``fit = "goal"`` (the whole-tag fit only for the tags of the
  targets each module's control uses; other tracks get edge-fit corners): changes those
  tracks' measurements; ``goal-cull``: both; ``goal-apriltag-cull``: the other tracks with
  AprilTag's own corners (no edge fit either); ``goal-cull-bpnp``: ``goal-cull`` with
  the single-tag PnP of all observers batched (equal to rounding: the shipped default);
  a ``-1`` suffix: in one thread; ``goal-cull-bpnp-proc``: with the pose stages in
  worker processes (RenderedSwarmSensor ``processes``: the same bits as threads);
  ``default``: build_vision's own choice (processes from 8 observers);
  ``default-edge-numpy``: ``default`` with the edge fit's NumPy form (``plain`` has it
  too; every other config the compiled edge fit, ``DetectorConfig.edge_compiled``: the
  same bits).

CPU is this process's and the worker processes' (over the run only). With several
``--n`` a last table gives the cost against N: per camera image and per detected tag,
each relative to the first N, and the least-squares model CPU = a images + c drawn
images + b detected tags (the convoy's cameras see more tags, and fewer are culled,
as N grows: with small residuals the cost is linear in those, the growth per camera
the workload's).

Each row also gives the per-measurement position error against ground truth [mm]
(median, 95th percentile; of the candidate nearest the truth, as the filter picks it
with a good prediction), for the goal tracks and the other tracks apart.
``--scenario NAME`` runs a shipped swarm scenario (e.g. formation-4) instead of the
convoy.

Usage::

    .venv/bin/python bench/swarm_render.py --n 16 --duration 1 --repeats 2
    .venv/bin/python bench/swarm_render.py --n 2 4 8 16 --duration 2 --repeats 1 \
        --configs goal-cull-bpnp default
    .venv/bin/python bench/swarm_render.py --n 4 --configs plain now --json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time

import numpy as np

from tpods_vision.report import emit_json, machine_info, table

#: config -> (workers (None: POSE_WORKERS), cull, fit, batched_pnp, processes (None:
#: build_vision's choice))
CONFIGS = {"plain": (1, "none", "all", False, False),
           "now": (None, "none", "all", False, False),
           "now-1": (1, "none", "all", False, False),
           "cull": (None, "no-modules", "all", False, False),
           "goal": (None, "none", "goal", False, False),
           "goal-cull": (None, "no-modules", "goal", False, False),
           "goal-cull-1": (1, "no-modules", "goal", False, False),
           "goal-apriltag-cull": (None, "no-modules", "goal-apriltag", False, False),
           "goal-cull-bpnp": (None, "no-modules", "goal", True, False),
           "goal-cull-bpnp-1": (1, "no-modules", "goal", True, False),
           "goal-cull-bpnp-proc": (None, "no-modules", "goal", True, True),
           "default": (None, "no-modules", "goal", True, None),
           "default-edge-numpy": (None, "no-modules", "goal", True, None)}
#: configs whose edge fit is the NumPy form (DetectorConfig.edge_compiled False; the
#: others: the compiled one, the same bits)
EDGE_NUMPY = ("plain", "default-edge-numpy")
STAGES = ("render", "detect", "pnp", "ekf", "control", "dynamics", "contact")


def _digest(h, res) -> None:
    for o in sorted(res.measurements):
        for m in res.measurements[o]:
            h.update(f"{o} {m.target} {m.kind} {m.n_tags} {m.cameras}".encode())
            for c in m.candidates:
                h.update(np.ascontiguousarray(c.T_o_t).tobytes())
                h.update(np.ascontiguousarray(c.cov6).tobytes())


def _pos_err_mm(truth_at, edge, res) -> list[tuple[int, int, float]]:
    from tpods_vision.rendering.scene import module_pose

    from tpods_vision.geometry import invert

    if not res.measurements:
        return []
    st = truth_at(res.t_capture)
    T = [module_pose(x, edge) for x in st]
    out = []
    for o in sorted(res.measurements):
        for m in res.measurements[o]:
            true = (invert(T[o]) @ T[m.target])[:2, 3]
            e = min(float(np.linalg.norm(c.T_o_t[:2, 3] - true)) for c in m.candidates)
            out.append((o, m.target, 1e3 * e))
    return out


def run_one(config: str, n: int, duration: float, seed: int | None = None,
            scenario: str | None = None) -> dict:
    """One run with sensor ``config`` (in this process): the convoy of ``n`` modules,
    or the shipped swarm scenario ``scenario`` cut to ``duration``; ``seed``: the
    convoy's (default 0) or the scenario's instead of its own."""
    import dataclasses

    from tpods_vision.swarm import assemble
    from tpods_vision.swarm.scenario import convoy_scenario

    if scenario:
        from tpods_vision.resources import config_path
        from tpods_vision.swarm.scenario import load_swarm

        sc = load_swarm(config_path("scenarios", f"{scenario}.toml"))
        sc = dataclasses.replace(sc, duration_s=duration,
                                 seed=sc.seed if seed is None else int(seed))
    else:
        sc = convoy_scenario(n, mode="vision", duration_s=duration,
                             seed=0 if seed is None else int(seed))
    workers, cull, fit, bpnp, procs = CONFIGS[config]
    if config == "plain":
        from tpods_vision.rendering.source import RenderedFrameSource

        from tpods_vision.vision.detection import refine

        refine.reserve_model_cache = lambda *a, **k: None     # the default cache sizes
        inner = assemble.build_vision(sc, workers=1, cull="none", fit="all",
                                      batched_pnp=False, edge_compiled=False)

        def factory(truth_at, allowed):
            s = inner(truth_at, allowed)
            b = s.source.batch
            s.source = RenderedFrameSource.from_poses(b.renderer, b.scene, truth_at)
            return s
    else:
        factory = assemble.build_vision(sc, workers=workers, cull=cull, fit=fit,
                                        batched_pnp=bpnp, processes=procs,
                                        edge_compiled=config not in EDGE_NUMPY)
    goals = assemble.goal_targets(sc)
    h = hashlib.sha256()
    errs: list[tuple[int, int, float]] = []
    counts = [0, 0, 0]      # tags detected, camera images, images drawn (not culled)
    edge = 0.10

    def wrapped(truth_at, allowed):
        s = factory(truth_at, allowed)

        def call(t, predicted=None):
            res = s(t, predicted)
            counts[0] += sum(res.detections.values())
            counts[1] += res.cameras
            last = getattr(s.source, "last", None)      # BatchFrameSource: drawn, not culled
            counts[2] += last.rendered if last is not None else res.cameras
            _digest(h, res)
            res.t_capture = t
            errs.extend(_pos_err_mm(truth_at, edge, res))
            return res

        call.workers, call.sensor = s.workers, s
        return call

    runner = assemble.build_runner(sc, sensor_factory=wrapped)
    sensor = runner.sensor.sensor
    w0 = sensor.worker_cpu_s()
    c0, t0 = time.process_time(), time.perf_counter()
    out = runner.run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    cpu_workers = sensor.worker_cpu_s() - w0
    sensor.close()
    cpu += cpu_workers

    per = {k: float(out.summary["s_per_sim_s"].get(k, 0.0)) for k in STAGES}

    def stats(sel):
        e = np.array([x[2] for x in errs if sel(x)])
        return {"n": int(e.size), "median_mm": float(np.median(e)) if e.size else None,
                "p95_mm": float(np.percentile(e, 95)) if e.size else None}

    return {"config": config, "scenario": sc.name, "n": len(sc.modules),
            "cameras": 4 * len(sc.modules), "stages_s_per_sim_s": per,
            "total_s_per_sim_s": sum(per.values()), "wall_s_per_sim_s": wall / duration,
            "cpu_s_per_sim_s": cpu / duration, "rtf": float(out.summary["rtf"]),
            "cpu_workers_s_per_sim_s": cpu_workers / duration,
            "tags_per_sim_s": counts[0] / duration, "images_per_sim_s": counts[1] / duration,
            "drawn_per_sim_s": counts[2] / duration,
            "cpu_ms_per_image": 1e3 * cpu / max(counts[1], 1),
            "cpu_ms_per_tag": 1e3 * cpu / max(counts[0], 1),
            "processes": bool(sensor.processes),
            "pool_busiest_cpu_s_per_sim_s": sensor.pool_cpu_max_s / duration,
            "pool_main_cpu_s_per_sim_s": sensor.pool_main_cpu_s / duration,
            "workers": runner.sensor.workers, "digest": h.hexdigest()[:16],
            "err_goal": stats(lambda x: x[1] in goals[x[0]]),
            "err_other": stats(lambda x: x[1] not in goals[x[0]]),
            "load_1min": os.getloadavg()[0]}


def _rows(runs: dict[str, list[dict]]) -> list[dict]:
    """Best (wall) run per config, its digests and the comparison with ``plain``."""
    best = {c: min(rs, key=lambda r: r["wall_s_per_sim_s"]) for c, rs in runs.items()}
    ref = best.get("plain")
    rows = []
    for c, b in best.items():
        digests = sorted({r["digest"] for r in runs[c]})
        rows.append(dict(b, repeats=len(runs[c]), digests=digests,
                         same_bits_as_plain=(None if ref is None
                                             else digests == [ref["digest"]]),
                         speedup_vs_plain=(None if ref is None
                                           else ref["wall_s_per_sim_s"]
                                           / b["wall_s_per_sim_s"])))
    return rows


def scaling_rows(rows_by_n: dict[int, list[dict]]) -> list[dict]:
    """Per config and N: cost per camera image and per detected tag, and both relative
    to the first N (1.0 = linear in cameras, resp. in detected tags). CPU includes the
    worker processes."""
    out, first = [], {}
    for n, rows in rows_by_n.items():
        for r in rows:
            f = first.setdefault(r["config"], r)
            out.append({"config": r["config"], "n": n, "cameras": r["cameras"],
                        "images_per_sim_s": r["images_per_sim_s"],
                        "drawn_per_sim_s": r["drawn_per_sim_s"],
                        "tags_per_sim_s": r["tags_per_sim_s"],
                        "tags_per_image": r["tags_per_sim_s"] / max(r["images_per_sim_s"], 1),
                        "cpu_s_per_sim_s": r["cpu_s_per_sim_s"],
                        "cpu_ms_per_image": r["cpu_ms_per_image"],
                        "cpu_ms_per_tag": r["cpu_ms_per_tag"],
                        "per_image_vs_first": r["cpu_ms_per_image"] / f["cpu_ms_per_image"],
                        "per_tag_vs_first": r["cpu_ms_per_tag"] / f["cpu_ms_per_tag"]})
    return out


def cost_model(scaling: list[dict]) -> list[dict]:
    """Per config, the least-squares fit CPU [s/s] = a * images/s + c * drawn/s +
    b * tags/s over the N values (a: ms per camera image, drawn or culled: the loop's
    and the search schedule's work per camera; c: ms more per image drawn, rendering
    and search; b: ms per detected tag, the fits and PnP) and the largest relative
    residual: the cost is linear in cameras, drawn images and tags when the residuals
    are small, whatever the tags per image and the share drawn do (with four N and
    three terms, one degree of freedom: a check, not a measurement of a, b, c)."""
    out = []
    for c in dict.fromkeys(r["config"] for r in scaling):
        rs = [r for r in scaling if r["config"] == c]
        if len(rs) < 3:
            continue
        A = np.array([[r["images_per_sim_s"], r["drawn_per_sim_s"], r["tags_per_sim_s"]]
                      for r in rs])
        y = np.array([r["cpu_s_per_sim_s"] for r in rs])
        acb = np.linalg.lstsq(A, y, rcond=None)[0]
        out.append({"config": c, "ms_per_image": 1e3 * float(acb[0]),
                    "ms_per_drawn_image": 1e3 * float(acb[1]),
                    "ms_per_tag": 1e3 * float(acb[2]),
                    "max_rel_residual": float(np.max(np.abs(A @ acb - y) / y))})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[16],
                    help="modules (default 16; several: a scaling table too)")
    ap.add_argument("--duration", type=float, default=1.0, help="simulated s (default 1)")
    ap.add_argument("--repeats", type=int, default=2, help="alternating rounds (default 2)")
    ap.add_argument("--configs", nargs="+", default=["plain", "now", "cull", "goal-cull"],
                    choices=list(CONFIGS))
    ap.add_argument("--scenario", default=None,
                    help="a shipped swarm scenario (e.g. formation-4) instead of the convoy")
    ap.add_argument("--seed", type=int, default=None,
                    help="the convoy's seed (default 0) or the scenario's (default its own)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--one", choices=list(CONFIGS), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if any(n < 2 for n in args.n):
        print("swarm_render: error: --n: expected at least 2 modules", file=sys.stderr)
        return 2
    if not (np.isfinite(args.duration) and args.duration > 0):
        print(f"swarm_render: error: --duration: expected a positive number of seconds, "
              f"got {args.duration}", file=sys.stderr)
        return 2
    if args.repeats < 1:
        print("swarm_render: error: --repeats: expected at least 1", file=sys.stderr)
        return 2
    if args.seed is not None and args.seed < 0:
        print("swarm_render: error: --seed: expected a seed >= 0", file=sys.stderr)
        return 2
    if args.one:
        print(json.dumps(run_one(args.one, args.n[0], args.duration, seed=args.seed,
                                 scenario=args.scenario)))
        return 0
    info = machine_info()
    rows_by_n: dict[int, list[dict]] = {}
    for n in args.n:
        runs: dict[str, list[dict]] = {c: [] for c in args.configs}
        for _ in range(args.repeats):
            for c in args.configs:      # alternating, each in a fresh process
                extra = (["--scenario", args.scenario] if args.scenario else []) \
                    + (["--seed", str(args.seed)] if args.seed is not None else [])
                p = subprocess.run([sys.executable, __file__, "--one", c, "--n", str(n),
                                    "--duration", repr(args.duration)] + extra,
                                   capture_output=True, text=True, check=False)
                if p.returncode != 0:
                    print(f"swarm_render: error: config {c!r} failed:\n{p.stderr[-2000:]}",
                          file=sys.stderr)
                    return 1
                runs[c].append(json.loads(p.stdout.strip().splitlines()[-1]))
        rows_by_n[n] = _rows(runs)
    scaling = scaling_rows(rows_by_n) if len(rows_by_n) > 1 else []
    model = cost_model(scaling)
    info["load_1min_end"] = os.getloadavg()[0]
    if args.json:
        emit_json({"machine": info, "n": args.n, "scenario": args.scenario,
                   "seed": args.seed,
                   "duration_s": args.duration,
                   "configs": [r for rows in rows_by_n.values() for r in rows],
                   "scaling": scaling, "cost_model": model})
        return 0
    print(f"machine: {info}")
    heads = ["config", "workers", "procs"] + [f"{s} s/s" for s in STAGES[:3]] + \
        ["stages s/s", "wall s/s", "cpu s/s", "busiest worker cpu s/s", "RTF", "vs plain",
         "same bits", "digest", "goal err med/p95 mm", "other err med/p95 mm", "load"]

    def err(e):
        return "-" if not e["n"] else f"{e['median_mm']:.3g} / {e['p95_mm']:.3g} ({e['n']})"

    for n, rows in rows_by_n.items():
        body = [[r["config"], r["workers"], r["processes"]]
                + [r["stages_s_per_sim_s"][s] for s in STAGES[:3]]
                + [r["total_s_per_sim_s"], r["wall_s_per_sim_s"], r["cpu_s_per_sim_s"],
                   r["pool_busiest_cpu_s_per_sim_s"] if r["processes"] else "-", r["rtf"],
                   r["speedup_vs_plain"], r["same_bits_as_plain"], " ".join(r["digests"]),
                   err(r["err_goal"]),
                   err(r["err_other"]), r["load_1min"]]
                for r in rows]
        what = args.scenario or f"convoy of {n}"
        print(table(heads, body, title=f"rendered swarm sensor, {what} ({rows[0]['cameras']} "
                                       f"cameras), {args.duration:g} s simulated, best of "
                                       f"{args.repeats} alternating (wall); CPU of the same "
                                       f"run (with the worker processes)"))
    if scaling:
        print(table(["config", "N", "cams", "images/s", "drawn/s", "tags/s", "tags/image",
                     "cpu s/s", "cpu ms/image", "cpu ms/tag", "per image vs N0",
                     "per tag vs N0"],
                    [[r["config"], r["n"], r["cameras"], r["images_per_sim_s"],
                      r["drawn_per_sim_s"],
                      r["tags_per_sim_s"], r["tags_per_image"], r["cpu_s_per_sim_s"],
                      r["cpu_ms_per_image"], r["cpu_ms_per_tag"], r["per_image_vs_first"],
                      r["per_tag_vs_first"]] for r in scaling],
                    title="cost against N: CPU per camera image and per detected tag "
                          "(1.0 = linear in cameras / in tags)"))
        print(table(["config", "ms per image", "+ ms per drawn image", "ms per tag",
                     "max rel residual"],
                    [[m["config"], m["ms_per_image"], m["ms_per_drawn_image"],
                      m["ms_per_tag"], m["max_rel_residual"]] for m in model],
                    title="CPU = a * images + c * drawn images + b * tags, least squares "
                          "over N"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
