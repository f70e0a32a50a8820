"""Sweep of the target-acceleration model's tuning on a Monte Carlo scenario (issue 22).

For the sinusoid with the acceleration unknown (``configs/estimate/sinusoid.toml``) it
runs the Singer model over a grid of time constants tau and white-noise densities
q = 2 sigma^2 / tau [m^2/s^5] (tau = 1000 s is the constant-acceleration / white-jerk
model within beta h = 1e-4 h: ``tests/test_singer_limits.py``), the cv model and the IMM,
and prints filtered/raw position RMSE, mean NEES with its 95 % band and the gated count
of each, so the choice of tuning can be checked. Runs are seeded per run (run r is the
same whatever ``--runs``): ``--runs 20`` is a subset of the 50-run figures.

Usage::

    .venv/bin/python bench/estimate_sweep.py [--runs 20] [--scenario FILE]
        [--taus 10 20 50 1000] [--q 3e-6 7.2e-6 2e-5] [--json]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace

from tpods_vision.config import ConfigError
from tpods_vision.estimation.montecarlo import load_scenario, run_montecarlo
from tpods_vision.report import emit_json, machine_info, table
from tpods_vision.resources import config_dir


def configs(taus, qs) -> list[dict]:
    """The estimator overrides of the sweep: cv, the IMM, the oscillator (its defaults),
    then Singer per (tau, q)."""
    out = [{"target_model": "cv"}, {"target_model": "imm"}, {"target_model": "oscillator"}]
    for tau in taus:
        for q in qs:
            out.append({"target_model": "singer", "singer_tau_s": float(tau),
                        "singer_accel_std_mps2": math.sqrt(q * tau / 2.0)})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--scenario", default=str(config_dir("estimate") / "sinusoid.toml"))
    ap.add_argument("--taus", type=float, nargs="+", default=[10.0, 20.0, 50.0, 1000.0])
    ap.add_argument("--q", type=float, nargs="+", default=[3e-6, 7.2e-6, 2e-5])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    bad = [f"--taus {v}" for v in args.taus if not (math.isfinite(v) and v > 0)]
    bad += [f"--q {v}" for v in args.q if not (math.isfinite(v) and v > 0)]
    if args.runs < 1 or bad:
        print(f"bench/estimate_sweep.py: --runs must be >= 1 and --taus / --q positive "
              f"numbers, got --runs {args.runs} {' '.join(bad)}".rstrip(), file=sys.stderr)
        return 2
    try:
        sc = load_scenario(args.scenario)
    except (ConfigError, OSError, ValueError) as e:
        print(f"bench/estimate_sweep.py: {e}", file=sys.stderr)
        return 2
    rows = []
    t0 = time.perf_counter()
    for kw in configs(args.taus, args.q):
        r = run_montecarlo(replace(sc, estimator=replace(sc.estimator, **kw)), args.runs)
        tau = kw.get("singer_tau_s", sc.estimator.singer_tau_s)
        sig = kw.get("singer_accel_std_mps2", sc.estimator.singer_accel_std_mps2)
        gm = kw["target_model"] in ("singer", "imm")       # a Singer (tau, q) applies
        rows.append({"model": kw["target_model"],
                     "tau_s": tau if gm else None,
                     "q_jerk": 2.0 * sig**2 / tau if gm else None,
                     "ratio": r.rmse_pos_mm / r.raw_rmse_pos_mm, "pos_mm": r.rmse_pos_mm,
                     "raw_mm": r.raw_rmse_pos_mm, "nees_mean": r.nees_mean,
                     "nees_bounds": list(r.nees_bounds), "gated": r.gated,
                     "diverged": r.diverged})
    wall = time.perf_counter() - t0
    info = machine_info()
    if args.json:
        emit_json({"machine": info, "scenario": sc.scenario.name, "runs": args.runs,
                   "rows": rows, "wall_s": wall})
        return 0
    print("machine:", ", ".join(f"{k}={v}" for k, v in info.items()))
    print(table(["model", "tau s", "q m^2/s^5", "filtered/raw", "pos mm", "raw mm", "NEES",
                 "95% band", "gated", "diverged"],
                [[r["model"], "-" if r["tau_s"] is None else r["tau_s"],
                  "-" if r["q_jerk"] is None else f"{r['q_jerk']:.2g}", r["ratio"],
                  r["pos_mm"], r["raw_mm"], r["nees_mean"],
                  f"{r['nees_bounds'][0]:.2f}-{r['nees_bounds'][1]:.2f}", r["gated"],
                  r["diverged"]] for r in rows],
                title=f"{sc.scenario.name}: target-acceleration tuning, {args.runs} runs "
                      f"({wall:.0f} s)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
