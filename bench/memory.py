"""Benchmark: memory of a closed-loop vision run against simulated time.

Runs the default scenario (static-0.5m, two modules, 8 QVGA cameras, vision in the
loop, pipelined) for ``--duration`` simulated seconds and samples the process's
resident set size (psutil RSS, all threads) every ``--every`` simulated seconds from an
``advance`` hook (a hook that reads the clock only: the run is the same bits). Prints
RSS against simulated time, the peak RSS (``getrusage`` ru_maxrss: the high-water
mark of the whole process, start-up included; at least the largest sample) and the
growth rate: the least-squares
slope of RSS over the second half of the run [MB per simulated minute], after the
one-off allocations (GL context, textures, atlases, first frames) are done, fitted to
samples taken every ``SLOPE_EVERY_S`` simulated seconds during the run whatever
``--every`` (which only sets the printed table's rows): a 60 s run at ``--every 15``
has 4 table rows but 60 samples in the fit, so its growth is measured, not "not
measured" (that only for a run too short to have 3 fit samples in its second half).
The run
log (one row per 0.1 s controller step, ~2 kB each: the output itself) and the
corner-error list grow with duration by design; everything else should not.

Usage: ``.venv/bin/python bench/memory.py [--duration 60] [--every 2] [--json]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import sys
import time

import numpy as np

from tpods_vision.closedloop.assemble import execute, resolve_scenario
from tpods_vision.closedloop.state import Hooks
from tpods_vision.report import emit_json, machine_info, table

MB = 1024.0 * 1024.0
#: simulated interval [s] of the RSS samples the growth is fitted to (a psutil read,
#: ~50 us, every 500 fine steps: nothing against the run's cost)
SLOPE_EVERY_S = 0.5


def rss_mb() -> float:
    """Resident set size of this process [MB]."""
    import psutil

    return psutil.Process().memory_info().rss / MB


def peak_rss_mb() -> float:
    """High-water resident set size of this process [MB] (Linux: ru_maxrss in kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def growth_mb_per_min(t_s: np.ndarray, rss: np.ndarray) -> float | None:
    """Least-squares slope of RSS [MB] over the second half of the samples, per
    simulated minute (None with fewer than 3 samples there: no slope to fit, not 0)."""
    half = len(t_s) // 2
    t, r = t_s[half:], rss[half:]
    if len(t) < 3 or np.ptp(t) <= 0:
        return None
    return float(np.polyfit(t, r, 1)[0] * 60.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    ap.add_argument("--every", type=float, default=2.0, help="sample every N simulated s")
    ap.add_argument("--scenario", default="static-0.5m")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    for name in ("duration", "every"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v > 0):
            print(f"bench/memory.py: --{name} must be a positive number, got {v}",
                  file=sys.stderr)
            return 2
    sc = resolve_scenario(args.scenario)
    sc = dataclasses.replace(sc, duration_s=args.duration,
                             sensing=dataclasses.replace(sc.sensing, mode="vision"))
    samples: list[tuple[float, float, float]] = []      # (sim t, wall t, RSS MB)
    fit: list[tuple[float, float]] = []                  # (sim t, RSS MB) for the slope
    every_k = max(1, int(round(args.every / 1e-3)))
    fit_k = max(1, int(round(min(args.every, SLOPE_EVERY_S) / 1e-3)))
    w0 = time.perf_counter()

    def sample(ls) -> None:
        if ls.k % fit_k == 0 or ls.k % every_k == 0:
            rss = rss_mb()
            if ls.k % fit_k == 0:
                fit.append((ls.t, rss))
            if ls.k % every_k == 0:
                samples.append((ls.t, time.perf_counter() - w0, rss))

    rss0 = rss_mb()
    out = execute(sc, None, progress=False, hooks=Hooks(advance=[sample]))
    # the slope from the samples during the run (after it: the summary's arrays too)
    t = np.array([s[0] for s in fit])
    r = np.array([s[1] for s in fit])
    samples.append((out.summary["sim_time_s"], time.perf_counter() - w0, rss_mb()))
    res = {"machine": machine_info(), "scenario": sc.name, "duration_s": args.duration,
           "rtf": out.summary["rtf"], "rss_before_mb": rss0,
           "peak_rss_mb": max(peak_rss_mb(), max(x[2] for x in samples)),
           "rss_end_mb": samples[-1][2],
           "growth_mb_per_sim_min": growth_mb_per_min(t, r), "growth_samples": len(t),
           "log_rows": len(out.log), "snapshots": len(out.snapshots),
           "snapshots_with_images": sum(1 for s in out.snapshots if s.images),
           "samples": [{"t_s": a, "wall_s": b, "rss_mb": c} for a, b, c in samples]}
    if args.json:
        emit_json(res)
        return 0
    m = res["machine"]
    print(f"machine: {m['cpu']} x{m['cpus']}, load {m['load_avg_1min']:.2f}; "
          f"{sc.name} vision, {args.duration:g} s simulated, RTF {res['rtf']:.2f}")
    print(table(["sim t s", "wall s", "RSS MB"], [list(s) for s in samples],
                title="resident set size against simulated time"))
    g = res["growth_mb_per_sim_min"]
    growth = (f"{g:+.2f} MB per simulated minute (fit to {len(t) - len(t) // 2} samples)"
              if g is not None else
              "not measured (fewer than 3 samples in it: a longer --duration)")
    print(f"RSS before the run {rss0:.1f} MB, after it {samples[-1][2]:.1f} MB, peak "
          f"{res['peak_rss_mb']:.1f} MB; growth over the second half {growth} "
          f"({res['log_rows']} log rows, {res['snapshots']} snapshots, "
          f"{res['snapshots_with_images']} with images)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
