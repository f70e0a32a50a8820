"""Cost against the number of modules: rendered vs corner-projection sensing (issue 14).

For N = 2, 4, 8, 16 modules (four cameras each) the N-module runner
(:mod:`tpods_vision.swarm`, ``convoy_scenario(N)``: rows of four modules along +x, each
holding its place behind the next) flies ``--duration`` simulated seconds twice:

* rendered: every observer's cameras rendered in one ``Renderer.render`` call per
  10 Hz epoch (one atlas, one read-back), AprilTag detection per camera, PnP and EKF per
  (observer, target) track;
* projection: the corner-projection sensor
  (:class:`tpods_vision.vision.sensing.projection.ProjectionSwarmSensor`: one vectorised
  projection of every camera per epoch, corner noise, the same pose stage);

and prints the cost per simulated second of each stage (the runner's timers: render
(projection for the fast path), detect (noise for the fast path), pnp, ekf, control,
dynamics (PWM / valves and ``Plant.step_batch`` at 1 ms), contact), the real-time factor
(simulated / wall time) and the total cost per camera relative to N = 2 (1.0 = linear
in cameras). A last table times the batched plant step alone
(:class:`tpods_vision.model.batch.BatchDynamics`: one ``ThrusterBank(batch=(N,))`` and
``step_batch`` per 1 ms step) against one bank and ``Plant.step`` per module, and one
more the renderer's occlusion truth per epoch (rendering.visibility, one batched pass
over all cameras) against the per-camera, per-box slab loop it replaced, with a check
that both give the same booleans.

Goals (issue 14): rendered RTF >= 0.3 and projection RTF >= 20 at N = 16; cost no worse
than linear in cameras. The machine is shared: figures are wall times under the load
printed with the machine line; "CPU s/s" and "RTF by CPU" are the process CPU time of
the run (``time.process_time``, every thread, plus the rendered sensor's worker
processes), less sensitive to the load (the goal is
judged on the wall RTF of a quiet machine).

Usage::

    .venv/bin/python bench/scaling.py                 # N = 2 4 8 16, 1 s simulated
    .venv/bin/python bench/scaling.py --n 2 4 --duration 0.5 --paths projection
    .venv/bin/python bench/scaling.py --json
    .venv/bin/python bench/scaling.py --paths projection --compare   # + before/after

``--compare``: the projection path also through the reference loop (one EKF per
track, one ``bank.step`` + ``step_batch`` + contact check per 1 ms step, numpy LM and
occlusion test in the sensor) and the fast loop (all tracks in one
:class:`~tpods_vision.estimation.batch.BatchRelativeEKF`, the fine steps between events
in one compiled call, compiled LM and occlusion), alternating, best of 2: the wall time
ratio in one run, and the largest relative difference of their summaries.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from tpods_vision.report import emit_json, machine_info, table

STAGES = ("render", "detect", "pnp", "ekf", "control", "dynamics", "contact")
GOALS = {"rendered": 0.3, "projection": 20.0}


def run_path(n: int, path: str, duration: float, seed: int = 0, fast: bool = True) -> dict:
    """One swarm run of ``n`` modules with ``path`` sensing; its cost per stage.
    ``fast=False``: the reference path (one filter per track, one bank.step +
    step_batch + contact check per 1 ms step, the projection sensor's numpy LM and
    occlusion test: what the loop did before the batched EKF and the compiled parts)."""
    from tpods_vision.swarm.assemble import build_runner
    from tpods_vision.swarm.scenario import convoy_scenario
    from tpods_vision.vision.sensing.projection import build_projection_swarm

    sc = convoy_scenario(n, mode="vision", duration_s=duration, seed=seed)
    from tpods_vision.vision.sensing.projection import ProjectionConfig

    cfg = ProjectionConfig() if fast else ProjectionConfig(compiled_pnp=False,
                                                           compiled_occlusion=False)
    factory = build_projection_swarm(sc, cfg) if path == "projection" else None
    runner = build_runner(sc, sensor_factory=factory)
    if not fast:
        runner.batch, runner.compiled = None, False
    # the rendered sensor's pose-stage worker processes (from 8 observers) are not in
    # this process's process_time: their CPU over the run is added
    worker_cpu = getattr(runner.sensor, "worker_cpu_s", lambda: 0.0)
    t0, c0, w0 = time.perf_counter(), time.process_time(), worker_cpu()
    out = runner.run()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0 + worker_cpu() - w0
    close = getattr(runner.sensor, "close", None)
    if close is not None:
        close()             # stop the workers now, not when the runner is collected
    per = {k: float(out.summary["s_per_sim_s"].get(k, 0.0)) for k in STAGES}
    total = sum(per.values())
    rmse = [v.get("est_rmse_pos_mm") for v in out.summary["tracks"].values()]
    rmse = [r for r in rmse if r is not None and np.isfinite(r)]
    return {"n": n, "cameras": 4 * n, "path": path, "stages_s_per_sim_s": per,
            "total_s_per_sim_s": total, "rtf": float(out.summary["rtf"]),
            "wall_s": wall, "cpu_s_per_sim_s": cpu / duration, "rtf_cpu": duration / cpu,
            "tracks": len(out.summary["tracks"]),
            "est_rmse_pos_mm_median": float(np.median(rmse)) if rmse else None,
            "summary": out.summary}


def _numbers(d, p=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _numbers(v, p + k + ".")
        elif isinstance(v, int | float) and not isinstance(v, bool):
            yield p + k, v


def compare(n: int, duration: float, repeats: int = 2) -> dict:
    """The projection path at ``n`` modules, reference loop (``fast=False``) and fast
    loop alternating, best of ``repeats`` wall times each; the largest relative
    difference of the two summaries' figures (timings excluded)."""
    best = {False: None, True: None}
    for _ in range(repeats):
        for fast in (False, True):
            r = run_path(n, "projection", duration, fast=fast)
            if best[fast] is None or r["wall_s"] < best[fast]["wall_s"]:
                best[fast] = r
    skip = ("time", "rtf", "ms_per", "s_per")
    a, b = (dict(_numbers(best[f]["summary"])) for f in (False, True))
    diff = max((abs(a[k] - b[k]) / max(abs(a[k]), 1e-300) for k in a
                if not any(w in k for w in skip) and a[k] != b[k]), default=0.0)
    return {"n": n, "reference_wall_s": best[False]["wall_s"],
            "fast_wall_s": best[True]["wall_s"],
            "speedup": best[False]["wall_s"] / best[True]["wall_s"],
            "reference_rtf": best[False]["rtf"], "fast_rtf": best[True]["rtf"],
            "reference_stages": best[False]["stages_s_per_sim_s"],
            "fast_stages": best[True]["stages_s_per_sim_s"],
            "max_rel_summary_diff": diff}


LM_FIELDS = ("est_rmse_pos_mm", "est_rmse_yaw_deg", "nees_mean", "goal_rms_mm")


def lm_seeds(n: int, duration: float, seeds: list[int]) -> dict:
    """The projection path at ``n`` modules per seed with the reference numerics (the
    compiled LM through BLAS, the numpy filter prediction and projector geometry:
    ``ProjectionConfig(lm_loops=False, compiled_ekf=False, compiled_projection=False)``)
    and the default ones (LM without BLAS, compiled prediction and geometry): the pooled
    estimation figures and the mean goal RMS of each run, their means +- sem over the
    seeds, and the largest relative
    difference (both equal to rounding: a difference is the loop's sensitivity, not a
    bias)."""
    from tpods_vision.swarm.assemble import build_runner
    from tpods_vision.swarm.scenario import convoy_scenario
    from tpods_vision.vision.sensing.projection import ProjectionConfig, build_projection_swarm

    rows = []
    for seed in seeds:
        for loops in (False, True):
            sc = convoy_scenario(n, mode="vision", duration_s=duration, seed=seed)
            s = build_runner(sc, sensor_factory=build_projection_swarm(
                sc, ProjectionConfig(lm_loops=loops, compiled_ekf=loops,
                                    compiled_projection=loops))).run().summary
            g = [v["goal_rms_mm"] for v in s["goals"].values()]
            rows.append({"seed": seed, "lm_loops": loops,
                         **{k: float(s[k]) for k in LM_FIELDS[:3]},
                         "goal_rms_mm": float(np.mean(g)) if g else float("nan")})
    stats = {}
    for loops in (False, True):
        sel = [r for r in rows if r["lm_loops"] == loops]
        stats[str(loops)] = {k: (float(np.mean([r[k] for r in sel])),
                                 float(np.std([r[k] for r in sel], ddof=1) / np.sqrt(len(sel)))
                                 if len(sel) > 1 else float("nan")) for k in LM_FIELDS}
    diff = max(abs(a[k] - b[k]) / max(abs(a[k]), 1e-300)
               for a, b in zip(rows[0::2], rows[1::2], strict=True) for k in LM_FIELDS)
    return {"n": n, "duration_s": duration, "runs": rows, "mean_sem": stats,
            "max_rel_diff": diff}


def dynamics_cost(n: int, steps: int = 1000) -> dict:
    """Wall time per simulated second [s] of N modules' PWM chain + rigid body at 1 ms:
    batched (one bank, ``step_batch``) and per module (N banks, ``Plant.step``)."""
    from tpods_vision.model.actuators import ActuatorConfig, ThrusterBank
    from tpods_vision.model.batch import BatchDynamics, BatchPlant
    from tpods_vision.model.dynamics import Plant

    p, cfg, dt = Plant(), ActuatorConfig(), 1e-3
    rng = np.random.default_rng(0)
    cmds = rng.uniform(0.0, p.params.thrust_max_N, size=(steps // 100 + 1, n, 4))
    dyn = BatchDynamics(BatchPlant.of(p, n),
                        ThrusterBank(cfg, 4, p.params.thrust_max_N, batch=(n,)),
                        np.zeros((n, 6)))
    t0 = time.perf_counter()
    for k in range(steps):
        if k % 100 == 0:
            dyn.command(cmds[k // 100], k * dt)
        dyn.step(dt)
    batched = time.perf_counter() - t0
    banks = [ThrusterBank(cfg, 4, p.params.thrust_max_N) for _ in range(n)]
    s = np.zeros((n, 6))
    t0 = time.perf_counter()
    for k in range(steps):
        if k % 100 == 0:
            for i, b in enumerate(banks):
                b.command(cmds[k // 100, i], k * dt)
        s = np.array([p.step(s[i], banks[i].step(dt), dt) for i in range(n)])
    separate = time.perf_counter() - t0
    sim = steps * dt
    return {"n": n, "batched_s_per_sim_s": batched / sim, "separate_s_per_sim_s": separate / sim,
            "speedup": separate / batched if batched > 0 else None,
            "max_state_diff": float(np.max(np.abs(dyn.states - s)))}


def truth_cost(n: int, repeats: int = 3) -> dict:
    """Wall time [s] of the renderer's occlusion ground truth for one epoch of ``n``
    convoy modules (every camera, every other module's tags): the batched pass of
    :func:`tpods_vision.rendering.visibility.cameras_tags_visibility` (whole truth, with
    corners and the other flags) against the per-camera, per-box loop of
    ``segments_blocked`` it replaced (occlusion alone); best of ``repeats``, and whether
    the occluded flags agree."""
    from tpods_vision.rendering.visibility import (
        _tag_points_g,
        cameras_tags_visibility,
        segments_blocked,
    )

    from tpods_vision.swarm.runner import initial_states
    from tpods_vision.swarm.scenario import convoy_scenario
    from tpods_vision.vision.camera import openmv_h7
    from tpods_vision.vision.rig import RigConfig
    from tpods_vision.vision.sensing.projection import CornerProjector, module_poses

    edge = 0.10
    pr = CornerProjector(n, openmv_h7("QVGA"), RigConfig(), edge, seed=0)
    T_w_b = module_poses(initial_states(convoy_scenario(n)), edge)
    T_w_g = T_w_b[pr.tag_module] @ np.array([t.T_b_g for t in pr.tags])
    T_w_c = np.array([T_w_b[c.module] @ c.T_b_c for c in pr.cameras])
    select = [np.flatnonzero(pr.tag_module != c.module) for c in pr.cameras]
    occ = [T_w_b[np.arange(n) != c.module] for c in pr.cameras]
    edges = [t.edge_m for t in pr.tags]
    cover = (-10.0, 10.0, -10.0, 10.0)

    def batched():
        vis = cameras_tags_visibility(T_w_g, edges, T_w_c, select, pr.intrinsics, cover,
                                      occ, edge)
        return np.array([r["occluded"] for rows in vis for r in rows])

    def loop():
        samples_g = _tag_points_g(tuple(float(e) for e in edges))[1]
        samples_w = (np.einsum("nij,nkj->nki", T_w_g[:, :3, :3], samples_g)
                     + T_w_g[:, None, :3, 3])
        return np.concatenate([segments_blocked(T_w_c[c, :3, 3],
                                                samples_w[s].reshape(-1, 3), occ[c],
                                                edge / 2).reshape(len(s), 9).any(axis=1)
                               for c, s in enumerate(select)])

    tb, tl = [], []
    for _ in range(repeats):        # alternating
        t0 = time.perf_counter()
        a = batched()
        tb.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        b = loop()
        tl.append(time.perf_counter() - t0)
    return {"n": n, "rows": int(a.size), "batched_truth_s": min(tb),
            "per_box_loop_occlusion_s": min(tl), "speedup": min(tl) / min(tb),
            "same_booleans": bool(np.array_equal(a, b))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[2, 4, 8, 16],
                    help="module counts (default 2 4 8 16)")
    ap.add_argument("--duration", type=float, default=1.0,
                    help="simulated seconds per run (default 1)")
    ap.add_argument("--paths", nargs="+", default=["rendered", "projection"],
                    choices=["rendered", "projection"])
    ap.add_argument("--compare", action="store_true",
                    help="also the projection path's reference loop against the fast one "
                         "per N (alternating, best of 2)")
    ap.add_argument("--lm-seeds", type=int, nargs="+", default=None, metavar="SEED",
                    help="also the projection path with the reference numerics (BLAS LM, "
                         "numpy filter prediction and projector geometry) vs the default "
                         "(lm_loops, compiled_ekf, compiled_projection) over these seeds, "
                         "at the largest --n")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if any(n < 2 for n in args.n):
        print("scaling: error: --n: every module count must be >= 2", file=sys.stderr)
        return 2
    if not (np.isfinite(args.duration) and args.duration > 0):
        print(f"scaling: error: --duration: expected a positive number of seconds, got "
              f"{args.duration}", file=sys.stderr)
        return 2
    info = machine_info()
    info["load_1min"] = os.getloadavg()[0]
    rows = []
    for path in args.paths:
        for n in args.n:
            rows.append(run_path(n, path, args.duration))
    for r in rows:
        r.pop("summary", None)
    cmp = [compare(n, args.duration) for n in args.n] if args.compare else []
    lms = lm_seeds(max(args.n), args.duration, args.lm_seeds) if args.lm_seeds else None
    dyn = [dynamics_cost(n) for n in args.n]
    truth = [truth_cost(n) for n in args.n]
    base, base_cpu = {}, {}
    for r in rows:
        per_cam = r["total_s_per_sim_s"] / r["cameras"]
        base.setdefault(r["path"], per_cam)
        r["per_camera_vs_first"] = per_cam / base[r["path"]]
        per_cam_cpu = r["cpu_s_per_sim_s"] / r["cameras"]
        base_cpu.setdefault(r["path"], per_cam_cpu)
        r["cpu_per_camera_vs_first"] = per_cam_cpu / base_cpu[r["path"]]
        r["goal_rtf"] = GOALS[r["path"]] if r["n"] == 16 else None
        r["goal_met"] = (r["rtf"] >= GOALS[r["path"]]) if r["n"] == 16 else None
    info["load_1min_end"] = os.getloadavg()[0]
    if args.json:
        emit_json({"machine": info, "duration_s": args.duration, "runs": rows,
                   "dynamics": dyn, "truth": truth, "compare": cmp, "lm_seeds": lms})
        return 0
    print(f"machine: {info}")
    heads = ["path", "N", "cams"] + [f"{s} s/s" for s in STAGES] + \
        ["total s/s", "RTF", "CPU s/s", "RTF by CPU", "per cam vs N0", "CPU per cam vs N0",
         "goal", "tracks", "pos RMSE mm"]
    body = []
    for r in rows:
        st = r["stages_s_per_sim_s"]
        goal = "" if r["goal_met"] is None else \
            (f">= {r['goal_rtf']:g}: " + ("met" if r["goal_met"] else "NOT met"))
        body.append([r["path"], r["n"], r["cameras"]] + [st[s] for s in STAGES]
                    + [r["total_s_per_sim_s"], r["rtf"], r["cpu_s_per_sim_s"], r["rtf_cpu"],
                       r["per_camera_vs_first"], r["cpu_per_camera_vs_first"], goal,
                       r["tracks"], r["est_rmse_pos_mm_median"]])
    print(table(heads, body, title=f"tpods scaling: cost per simulated second by stage "
                                   f"({args.duration:g} s simulated per run)"))
    if cmp:
        print(table(["N", "reference wall s", "fast wall s", "speedup", "RTF ref", "RTF fast",
                     "max rel diff"],
                    [[c["n"], c["reference_wall_s"], c["fast_wall_s"], c["speedup"],
                      c["reference_rtf"], c["fast_rtf"], c["max_rel_summary_diff"]]
                     for c in cmp],
                    title="projection path: reference loop (filter per track, bank.step + "
                          "step_batch per 1 ms) vs fast loop, alternating, best of 2"))
    if lms:
        body = [[r["seed"], "compiled" if r["lm_loops"] else "reference"]
                + [r[k] for k in LM_FIELDS] for r in lms["runs"]]
        for loops in ("False", "True"):
            ms = lms["mean_sem"][loops]
            body.append(["mean+-sem", "compiled" if loops == "True" else "reference"]
                        + [f"{ms[k][0]:.4g} +- {ms[k][1]:.2g}" for k in LM_FIELDS])
        print(table(["seed", "numerics"] + list(LM_FIELDS), body,
                    title=f"projection path N = {lms['n']}: reference numerics (BLAS LM, "
                          f"numpy prediction and geometry) vs compiled (equal to "
                          f"rounding); max rel diff {lms['max_rel_diff']:.3g}"))
    print(table(["N", "batched s/s", "per-module s/s", "speedup", "max |diff|"],
                [[d["n"], d["batched_s_per_sim_s"], d["separate_s_per_sim_s"], d["speedup"],
                  d["max_state_diff"]] for d in dyn],
                title="PWM chain + rigid body at 1 ms: BatchDynamics vs per-module"))
    print(table(["N", "rows", "batched truth s", "per-box loop s", "speedup", "same"],
                [[d["n"], d["rows"], d["batched_truth_s"], d["per_box_loop_occlusion_s"],
                  d["speedup"], d["same_booleans"]] for d in truth],
                title="renderer occlusion truth per epoch: one batched pass vs the "
                      "per-camera, per-box loop (occlusion alone)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
