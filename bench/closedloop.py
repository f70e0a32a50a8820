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
detect, in one thread), alternating with the pipelined one ``--repeat`` times in the
same process, and prints the speed-up as the ratio of their real-time factors (the
machine's load then hits both alike) and whether their logs are the same bits.
Per-stage times of a pipelined run overlap (detection runs while the next epoch
renders), so they add up to more than the wall time per step.

Usage: ``.venv/bin/python bench/closedloop.py [--duration 10] [--scenario static-0.5m]
[--compare [--repeat 2]] [--json]``. ``--json`` keeps ``runs.<mode>.rtf`` and
``runs.<mode>.ms_per_step``; it adds ``runs.<mode>.cpu_utilisation``, ``gl_renderer``
and, with ``--compare``, ``runs.vision-sequential`` and ``pipeline_speedup``.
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


def timed_run(sc, pipeline: bool = True):
    """One run: (outcome, cpu_utilisation over the runner's wall time)."""
    c0, w0 = cpu_seconds(), time.perf_counter()
    o = execute(sc, None, progress=False, pipeline=pipeline)
    wall = time.perf_counter() - w0
    return o, (cpu_seconds() - c0) / max(wall, 1e-9)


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

    def record(name: str, o, util: float) -> None:
        ms = o.summary["ms_per_step"]
        out["runs"][name] = {"rtf": o.summary["rtf"], "cpu_utilisation": util,
                             "ms_per_step": ms}
        rows.append([name, o.summary["rtf"], util, ms["render"], ms["detect"], ms["pnp"],
                     ms["ekf"], ms["control"], ms["dynamics"]])

    if args.compare:
        seq, pipe = [], []
        for _ in range(args.repeat):
            seq.append(timed_run(scenario("vision"), pipeline=False))
            pipe.append(timed_run(scenario("vision"), pipeline=True))
        best_s = max(seq, key=lambda r: r[0].summary["rtf"])
        best_p = max(pipe, key=lambda r: r[0].summary["rtf"])
        record("vision", *best_p)
        record("vision-sequential", *best_s)
        ratios = [p[0].summary["rtf"] / s[0].summary["rtf"]
                  for s, p in zip(seq, pipe, strict=True)]
        out["pipeline_speedup"] = {"per_pair": ratios, "median": float(np.median(ratios)),
                                   "same_bits": same_log(best_s[0], best_p[0])}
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
    print(table(["sensing", "RTF", "CPU util", "render ms", "detect ms", "pnp ms", "ekf ms",
                 "control ms", "dynamics ms"], rows,
                title=f"closed loop {args.scenario}, 2 modules / 8 cameras {args.resolution}, "
                      f"{args.duration:g} s simulated (ms per 0.1 s controller step)"))
    if args.compare:
        sp = out["pipeline_speedup"]
        print("pipelined / sequential vision RTF per pair: "
              + ", ".join(f"{r:.2f}" for r in sp["per_pair"])
              + f" (median {sp['median']:.2f}); same bits: {sp['same_bits']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
