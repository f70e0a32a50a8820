"""Benchmark: real-time factor of closed-loop runs, per stage.

Runs the default static-target scenario (two modules, 8 cameras at QVGA, rendered
at 10 Hz) with vision in the loop, and the same with motion capture, and prints the
real-time factor (simulated seconds per wall second), the CPU utilisation (process CPU
time of all threads and waited-for child processes / wall time: 2.0 = both cores of a
2-core machine busy) and the time per controller step of each stage (render, detect,
PnP, EKF, control, dynamics), with the machine, its load and the GL renderer the
cameras were drawn on (``GL_RENDERER``: llvmpipe on a CPU-only machine; the same code
draws on a GPU where EGL offers one).

``--compare`` also runs the vision loop sequentially (``pipeline=False``: render, then
detect, in one thread) and as the baseline (sequential, and the renderer's still-camera
reuse and noise drawn ahead off: what the loop did before them), alternating with the
default one ``--repeat`` times in the same process, and prints the speed-ups as ratios
of their real-time factors (the machine's load then hits all alike) and whether their
logs are the same bits. ``CPU ms``: process CPU time per 0.1 s step (the work, which
the load does not change as much as the wall time).
Per-stage times of a pipelined run overlap (detection runs while the next epoch
renders), so they add up to more than the wall time per step.

Usage: ``.venv/bin/python bench/closedloop.py [--duration 10] [--scenario static-0.5m]
[--compare [--repeat 2] [--overlap-parts]] [--json]``. ``--json`` keeps ``runs.<mode>.rtf`` and
``runs.<mode>.ms_per_step``; it adds ``runs.<mode>.cpu_utilisation``,
``runs.<mode>.cpu_ms_per_step``, ``gl_renderer`` and, with ``--compare``,
``runs.<kind>.cpu_ms_per_step_best`` (the least over the repeats),
``runs.vision-previous`` (this loop before the overlap pass of issue 20: see
``timed_run``'s ``overlap``), ``runs.vision-sequential``, ``runs.vision-baseline``,
``runs.vision-uncompiled``
(the NumPy image formation, tuple-form RK4 step and former thruster step: before
they were compiled / unrolled / leaned), ``runs.vision-observer-cams`` (only the
chaser's 4 cameras drawn: the same bits, not the 8-camera load), ``overlap_speedup``,
``pipeline_speedup``,
``speedup_vs_baseline``, ``compiled_speedup``, ``observer_cams_speedup`` and, with
``--overlap-parts``, ``runs.vision-no-<part>`` and ``overlap_part_speedups.<part>``
(each part of the overlap pass off alone: ``OVERLAP_PARTS``) (each:
per-pair RTF ratios, their median and whether the logs are the same bits).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

from tpods_vision.closedloop.assemble import execute, resolve_scenario
from tpods_vision.config import ConfigError
from tpods_vision.report import emit_json, machine_info, table


def cpu_seconds() -> float:
    """CPU time [s] of this process (all threads) and its waited-for children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


#: the parts of issue 20's overlap pass, each a set of (module path, class or None,
#: attribute, value when off) switched off by ``timed_run(..., overlap_off={part})``
OVERLAP_PARTS = {
    "prepare": (("tpods_vision.closedloop.assemble", None, "WARM_UP_DETECTION", False),
                ("tpods_vision.rendering.renderer", "Renderer", "prepare_resources",
                 False)),
    "defer": (("tpods_vision.closedloop.vision", "VisionSensor", "defer_formation", False),),
    "nogil": (("tpods_vision.rendering.renderer", "Renderer", "draw_without_gil", False),),
    "truth": (("tpods_vision.closedloop.vision", "VisionSensor", "observer_truth_only",
               False),),
    "switch": (("tpods_vision.closedloop.runner", "ClosedLoopRunner", "switch_interval_s",
                None),),
}


def timed_run(sc, pipeline: bool = True, fast_render: bool = True, compiled: bool = True,
              observer_only: bool = False, overlap: bool = True,
              overlap_off: frozenset[str] = frozenset()):
    """One run: (outcome, cpu_utilisation over the runner's wall time, CPU seconds).
    ``fast_render`` False: the renderer's still-camera reuse and noise drawn ahead off
    (``Renderer.reuse_still``, ``Renderer.prefetch_noise``; the same bits).
    ``compiled`` False: the NumPy image formation (``rendering.imaging.COMPILED``), the
    tuple-form RK4 step (``Plant.unrolled_step``) and the former thruster step
    (``ThrusterBank.lean_step``), i.e. before them (same bits).
    ``observer_only``: only the chaser's 4 cameras drawn after the first epoch
    (``VisionSensor.observer_cameras_only``; same bits, but not the 8-camera load).
    ``overlap`` False: the loop as before issue 20's overlap pass: the renderer's one-off
    resources built and the fit's kernels loaded in the first frame
    (``Renderer.prepare_resources``, ``assemble.WARM_UP_DETECTION``), the images
    formed before the capture returns (``VisionSensor.defer_formation``), the draw
    calls holding the GIL (``Renderer.draw_without_gil``), Python's 5 ms switch
    interval (``ClosedLoopRunner.switch_interval_s``) and every camera's ground truth
    computed (``VisionSensor.observer_truth_only``); the same bits. ``overlap_off``:
    only these parts of it off (names of ``OVERLAP_PARTS``)."""
    import importlib

    from tpods_vision.rendering import imaging
    from tpods_vision.rendering.renderer import Renderer

    from tpods_vision.closedloop.vision import VisionSensor
    from tpods_vision.model.actuators import ThrusterBank
    from tpods_vision.model.dynamics import Plant

    saved = (Renderer.reuse_still, Renderer.prefetch_noise, imaging.COMPILED,
             Plant.unrolled_step, ThrusterBank.lean_step, VisionSensor.observer_cameras_only)
    Renderer.reuse_still = Renderer.prefetch_noise = bool(fast_render)
    imaging.COMPILED = Plant.unrolled_step = ThrusterBank.lean_step = bool(compiled)
    VisionSensor.observer_cameras_only = bool(observer_only)
    off = set(OVERLAP_PARTS) if not overlap else set(overlap_off)
    switched = []                       # (owner, attribute, saved value)
    for part in sorted(off):
        for mod, cls, attr, value in OVERLAP_PARTS[part]:
            owner = importlib.import_module(mod)
            owner = getattr(owner, cls) if cls else owner
            switched.append((owner, attr, getattr(owner, attr)))
            setattr(owner, attr, value)
    try:
        c0, w0 = cpu_seconds(), time.perf_counter()
        o = execute(sc, None, progress=False, pipeline=pipeline)
        wall = time.perf_counter() - w0
        cpu = cpu_seconds() - c0
    finally:
        (Renderer.reuse_still, Renderer.prefetch_noise, imaging.COMPILED,
         Plant.unrolled_step, ThrusterBank.lean_step, VisionSensor.observer_cameras_only) = saved
        for owner, attr, value in reversed(switched):
            setattr(owner, attr, value)
    return o, cpu / max(wall, 1e-9), cpu


def same_log(a, b) -> bool:
    """Whether two runs' logs are the same bits (NaN where no track yet)."""
    ca, cb = a.log.columns(), b.log.columns()
    return list(ca) == list(cb) and all(
        np.array_equal(ca[k], cb[k], equal_nan=ca[k].dtype.kind == "f") for k in ca)


def gl_renderer() -> str | None:
    """The GL_RENDERER string of the process's EGL context (None: no EGL)."""
    try:
        from tpods_vision.rendering.gl import get_context

        return str(get_context().info["GL_RENDERER"])
    except Exception:  # noqa: BLE001 - a bench without EGL still reports mocap
        return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--resolution", default="QVGA", choices=["QVGA", "VGA", "QQVGA"])
    ap.add_argument("--scenario", default="static-0.5m",
                    help="shipped scenario name or TOML file (default: static-0.5m)")
    ap.add_argument("--compare", action="store_true",
                    help="also the sequential vision loop, alternating, and the speed-up")
    ap.add_argument("--repeat", type=int, default=2,
                    help="with --compare: pairs of (sequential, pipelined) runs")
    ap.add_argument("--overlap-parts", action="store_true",
                    help="with --compare: also the loop with each part of the overlap "
                         "pass off alone (vision-no-<part>) and each part's speed-up")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not (np.isfinite(args.duration) and args.duration > 0):
        print(f"bench/closedloop.py: --duration must be a positive number, got "
              f"{args.duration}", file=sys.stderr)
        return 2
    if args.repeat < 1:
        print(f"bench/closedloop.py: --repeat must be >= 1, got {args.repeat}",
              file=sys.stderr)
        return 2

    try:
        base = resolve_scenario(args.scenario)
    except (ConfigError, OSError, ValueError) as e:
        print(f"bench/closedloop.py: {e}", file=sys.stderr)
        return 2

    def scenario(mode: str):
        sc = base
        return dataclasses.replace(sc, duration_s=args.duration, sensing=dataclasses.replace(
            sc.sensing, mode=mode, resolution=args.resolution))

    out = {"machine": machine_info(), "gl_renderer": gl_renderer(), "runs": {}}
    rows = []

    def record(name: str, o, util: float, cpu: float) -> None:
        ms = o.summary["ms_per_step"]
        n_steps = max(1, round(o.summary["sim_time_s"] / 0.1))
        out["runs"][name] = {"rtf": o.summary["rtf"], "cpu_utilisation": util,
                             "cpu_ms_per_step": 1000 * cpu / n_steps, "ms_per_step": ms}
        rows.append([name, o.summary["rtf"], util, 1000 * cpu / n_steps, ms["render"],
                     ms["detect"], ms["pnp"], ms["ekf"], ms["control"], ms["dynamics"]])

    if args.compare:
        # (pipeline, fast_render, compiled, observer_only, overlap, overlap parts off)
        none: frozenset[str] = frozenset()
        kinds = {"vision": (True, True, True, False, True, none),
                 "vision-previous": (True, True, True, False, False, none),
                 "vision-sequential": (False, True, True, False, True, none),
                 "vision-baseline": (False, False, True, False, False, none),
                 "vision-uncompiled": (True, True, False, False, True, none),
                 "vision-observer-cams": (True, True, True, True, True, none)}
        if args.overlap_parts:
            for part in OVERLAP_PARTS:
                kinds[f"vision-no-{part}"] = (True, True, True, False, True,
                                              frozenset({part}))
        runs: dict[str, list] = {k: [] for k in kinds}
        for _ in range(args.repeat):         # alternating: the load hits all alike
            for k, (pipe, fast, comp, obs, ovl, off) in kinds.items():
                runs[k].append(timed_run(scenario("vision"), pipeline=pipe,
                                         fast_render=fast, compiled=comp,
                                         observer_only=obs, overlap=ovl, overlap_off=off))
        for k, rs in runs.items():
            record(k, *max(rs, key=lambda r: r[0].summary["rtf"]))
            n_steps = max(1, round(rs[0][0].summary["sim_time_s"] / 0.1))
            # the least CPU per step over the repeats (the load inflates it less than
            # the wall time, but it does: cache and frequency sharing)
            out["runs"][k]["cpu_ms_per_step_best"] = 1000 * min(r[2] for r in rs) / n_steps

        def ratios(a: str, b: str) -> dict:
            per = [x[0].summary["rtf"] / y[0].summary["rtf"]
                   for x, y in zip(runs[a], runs[b], strict=True)]
            return {"per_pair": per, "median": float(np.median(per)),
                    "same_bits": all(same_log(x[0], y[0])
                                     for x, y in zip(runs[a], runs[b], strict=True))}

        out["overlap_speedup"] = ratios("vision", "vision-previous")
        if args.overlap_parts:
            out["overlap_part_speedups"] = {part: ratios("vision", f"vision-no-{part}")
                                            for part in OVERLAP_PARTS}
        out["pipeline_speedup"] = ratios("vision", "vision-sequential")
        out["speedup_vs_baseline"] = ratios("vision", "vision-baseline")
        out["compiled_speedup"] = ratios("vision", "vision-uncompiled")
        out["observer_cams_speedup"] = ratios("vision-observer-cams", "vision")
    else:
        record("vision", *timed_run(scenario("vision")))
    for mode in ("mocap", "truth"):
        record(mode, *timed_run(scenario(mode)))
    if args.json:
        emit_json(out)
        return 0
    m = out["machine"]
    print(f"machine: {m['cpu']} x{m['cpus']}, {m['platform']}, python {m['python']}, "
          f"numpy {m['numpy']}, load {m['load_avg_1min']:.2f}; GL: {out['gl_renderer']}")
    print(table(["sensing", "RTF", "CPU util", "CPU ms", "render ms", "detect ms", "pnp ms",
                 "ekf ms", "control ms", "dynamics ms"], rows,
                title=f"closed loop {args.scenario}, 2 modules / 8 cameras {args.resolution}, "
                      f"{args.duration:g} s simulated (ms per 0.1 s controller step)"))
    if args.compare:
        print("least CPU ms per step over the repeats: " + ", ".join(
            f"{k} {r['cpu_ms_per_step_best']:.1f}" for k, r in out["runs"].items()
            if "cpu_ms_per_step_best" in r))
        for key, what in (("overlap_speedup", "now / previous (one-off resources in "
                                              "the first frame, images formed before "
                                              "the capture returns, draws with the "
                                              "GIL, 5 ms switch interval, every "
                                              "camera's truth)"),
                          ("pipeline_speedup", "pipelined / sequential"),
                          ("speedup_vs_baseline", "all on / baseline (pipeline, still-camera "
                                                  "reuse, noise ahead off)"),
                          ("compiled_speedup", "all on / uncompiled (NumPy image "
                                               "formation, tuple RK4)"),
                          ("observer_cams_speedup", "chaser's 4 cameras only / all 8")):
            sp = out[key]
            print(f"{what} vision RTF per pair: "
                  + ", ".join(f"{r:.2f}" for r in sp["per_pair"])
                  + f" (median {sp['median']:.2f}); same bits: {sp['same_bits']}")
        for part, sp in out.get("overlap_part_speedups", {}).items():
            print(f"all on / {part} off vision RTF per pair: "
                  + ", ".join(f"{r:.2f}" for r in sp["per_pair"])
                  + f" (median {sp['median']:.2f}); same bits: {sp['same_bits']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
