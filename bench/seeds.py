"""Benchmark: closed-loop figures over seeds (is a change better or worse, or just chaos?).

One closed-loop run is chaotic: a change in the last bits of one corner moves a run's
RMSE by several per cent. Whether a change that alters results is better or worse shows
only over seeds. This bench runs each scenario with each seed (vision feedback, the
sensing profile given) and prints per run and the mean (and standard error of the mean)
over seeds of: position RMSE [mm], yaw RMSE [deg], tracking RMS [mm] and NEES over the
run (the summary's figures), and the position and yaw RMSE over the run's second half
(``pos2_mm``, ``yaw2_deg``: the steps the tracking RMS is taken over, after the
filter's start-up).

Usage: ``.venv/bin/python bench/seeds.py [--scenarios static-0.5m sine] [--seeds 11 12 13 14]
[--profile ideal] [--mode vision|mocap] [--duration S] [--json]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from tpods_vision.closedloop.assemble import execute, resolve_scenario
from tpods_vision.config import ConfigError
from tpods_vision.report import emit_json, machine_info, table

FIELDS = (("pos_mm", "est_rmse_pos_mm"), ("yaw_deg", "est_rmse_yaw_deg"),
          ("track_mm", "track_rms_mm"), ("nees", "nees_mean"))
LATE = ("pos2_mm", "yaw2_deg")          # second-half RMSE (from the log)
ALL = tuple(k for k, _ in FIELDS) + LATE


def second_half_rmse(cols: dict) -> tuple[float, float]:
    """Position [mm] and yaw [deg] RMSE of the estimate over the second half of the
    logged steps (those with an estimate; NaN if none): sqrt(mean(|p_est - p|^2)),
    sqrt(mean(wrap(psi_est - psi)^2))."""
    n = len(cols["t"])
    sl = slice(n // 2, n)
    e = np.stack([np.asarray(cols[f"est_{k}"], float)[sl] - np.asarray(cols[f"true_{k}"],
                                                                      float)[sl]
                  for k in ("px", "py", "psi")], axis=1)
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
    e = e[np.all(np.isfinite(e), axis=1)]
    if not len(e):
        return float("nan"), float("nan")
    return (1000 * float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1)))),
            float(np.degrees(np.sqrt(np.mean(e[:, 2] ** 2)))))


def run_one(name: str, seed: int, profile: str, mode: str, duration: float | None) -> dict:
    """One run's figures (NaN where the summary has none)."""
    sc = resolve_scenario(name)
    sensing = dataclasses.replace(sc.sensing, mode=mode)
    if mode == "vision":
        sensing = dataclasses.replace(sensing, profile=profile)
    sc = dataclasses.replace(sc, seed=seed, sensing=sensing)
    if duration is not None:
        sc = dataclasses.replace(sc, duration_s=duration)
    out = execute(sc, None, progress=False)
    s = out.summary
    row = {"scenario": name, "seed": seed}
    for key, src in FIELDS:
        v = s.get(src)
        row[key] = float(v) if v is not None else float("nan")
    row["pos2_mm"], row["yaw2_deg"] = second_half_rmse(out.log.columns()) if out.log \
        else (float("nan"), float("nan"))
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["static-0.5m", "sine"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[11, 12, 13, 14])
    ap.add_argument("--profile", default="ideal", help="sensing profile (vision mode)")
    ap.add_argument("--mode", default="vision", choices=["vision", "mocap"])
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated seconds (default: the scenario's)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.duration is not None and not (np.isfinite(args.duration) and args.duration > 0):
        print(f"bench/seeds.py: --duration must be a positive number, got {args.duration}",
              file=sys.stderr)
        return 2
    try:
        for name in args.scenarios:
            resolve_scenario(name)
    except (ConfigError, OSError, ValueError) as e:
        print(f"bench/seeds.py: {e}", file=sys.stderr)
        return 2

    runs = []
    for name in args.scenarios:
        for seed in args.seeds:
            runs.append(run_one(name, seed, args.profile, args.mode, args.duration))
            if not args.json:
                print(" ".join(f"{k}={v}" for k, v in runs[-1].items()), flush=True)
    means = {}
    for name in args.scenarios:
        rows = [r for r in runs if r["scenario"] == name]
        m = {}
        for key in ALL:
            v = np.array([r[key] for r in rows], dtype=float)
            v = v[np.isfinite(v)]
            m[key] = float(v.mean()) if v.size else None
            m[key + "_sem"] = float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else None
        means[name] = m
    out = {"machine": machine_info(), "profile": args.profile, "mode": args.mode,
           "seeds": args.seeds, "runs": runs, "means": means}
    if args.json:
        emit_json(out)
        return 0
    print(f"machine: {out['machine']}")
    print(f"mean over seeds {args.seeds} ({args.mode}, profile {args.profile}):")

    def cell(m, key):
        if m[key] is None:
            return "-"
        sem = m[key + "_sem"]
        return f"{m[key]:.4g}" + (f" ± {sem:.2g}" if sem is not None else "")

    print(table(["scenario", "pos RMSE mm", "yaw RMSE deg", "track RMS mm", "NEES",
                 "pos RMSE 2nd half", "yaw RMSE 2nd half"],
                [[n, *(cell(m, k) for k in ALL)] for n, m in means.items()]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
