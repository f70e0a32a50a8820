"""``tpods estimate``: Monte Carlo consistency and accuracy of the relative-navigation EKF.

Without ``--scenario`` the three default scenarios of ``configs/estimate/`` run (static
target at 0.5 m and 1 m, target on the paper's 0.2 m / 30 s sinusoid). The estimator
tuning is ``[estimator]`` of ``configs/module.toml`` (or ``--config``), overridden by the
scenario file's ``[estimator]`` table.

``--json`` prints one object: for one scenario its figures (keys ``nees_mean``,
``nees_bounds``, ``nis_mean``, ``nis_bounds``, ``rmse_pos_mm``, ``rmse_yaw_deg``,
``raw_rmse_pos_mm``, ``gated``, ``runs`` and more, see
:meth:`tpods_vision.estimation.montecarlo.MCResult.summary`); for several, the same keys
each holding a list in scenario order, plus ``scenario`` (the names). ``--model cv
--model singer`` (or ``imm``, ``oscillator``, ``imm-oscillator``) runs every scenario once per
target-acceleration model (rows and list
entries scenario by scenario, model by model; ``target_model`` names the model).
``gated`` counts the camera measurements each model's filter rejected at its gate (the
IMM: rejected by every mode); ``gated_modes`` (the table's "gated by mode", IMM rows
only) each IMM mode's own count, quiet / manoeuvring.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from tpods_vision.config import InputError
from tpods_vision.estimation.ekf import EstimatorConfig
from tpods_vision.estimation.montecarlo import IMM3_MODES, MCResult, load_scenario, run_montecarlo
from tpods_vision.module_config import load_module_config, load_section
from tpods_vision.report import emit_json, table
from tpods_vision.resources import config_dir

SCENARIO_DIR = config_dir("estimate")
DEFAULT_SCENARIOS = ("static-0.5m.toml", "static-1m.toml", "sinusoid.toml")
#: ``--model`` names: the ``target_model`` values, and "imm-oscillator" (``target_model =
#: "imm"`` with ``imm_manoeuvre_model = "oscillator"``), "imm3" (``imm_modes`` =
#: ("quiet", "oscillator", "singer"))
MODELS = ("cv", "singer", "imm", "oscillator", "imm-oscillator", "imm3")
JSON_KEYS = ("nees_mean", "nees_bounds", "nis_mean", "nis_bounds", "rmse_pos_mm",
             "rmse_yaw_deg", "raw_rmse_pos_mm", "gated", "runs")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", metavar="FILE", action="append",
                        help="scenario TOML (repeatable; default: "
                        + ", ".join(DEFAULT_SCENARIOS) + " in configs/estimate/)")
    parser.add_argument("--runs", type=int, metavar="N", help="Monte Carlo runs "
                        "(default: the scenario's [scenario].runs)")
    parser.add_argument("--config", metavar="FILE", help="module TOML whose [estimator] "
                        "overrides configs/module.toml")
    parser.add_argument("--model", action="append", choices=MODELS,
                        help="target-acceleration model (repeatable: one row per model and "
                        "scenario; default: [estimator] target_model)")
    parser.add_argument("--no-gyro", action="store_true", help="disable the gyro even if "
                        "the scenario enables it (to measure what it adds)")
    parser.add_argument("--plot", metavar="FILE.png", help="errors with 3-sigma bounds and "
                        "NEES with its 95 %% bounds against time")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    if args.runs is not None and args.runs < 1:
        raise InputError(f"argument --runs: expected an integer >= 1, "
                         f"got {args.runs}")
    est_base = load_section(EstimatorConfig, "estimator", args.config)
    plant = load_module_config(args.config).plant()
    paths = args.scenario or [str(SCENARIO_DIR / n) for n in DEFAULT_SCENARIOS]
    results: list[MCResult] = []
    for p in paths:
        sc = load_scenario(p, est_base)
        if args.no_gyro:
            sc = replace(sc, estimator=replace(sc.estimator, gyro_enabled=False))
        for model in (args.model or [sc.estimator.target_model]):
            kw = ({"target_model": "imm", "imm_manoeuvre_model": "oscillator"}
                  if model == "imm-oscillator" else
                  {"target_model": "imm", "imm_modes": IMM3_MODES} if model == "imm3"
                  else {"target_model": model})
            sc_m = replace(sc, estimator=replace(sc.estimator, **kw))
            results.append(run_montecarlo(sc_m, args.runs, plant, progress=True))
    if args.plot:
        plot_results(results, args.plot)
    if args.json:
        if len(results) == 1:
            emit_json(results[0].summary())
        else:
            out = {"scenario": [r.name for r in results]}
            sums = [r.summary() for r in results]
            for k in sums[0]:
                if k != "scenario":
                    out[k] = [s[k] for s in sums]
            emit_json(out)
        return 0
    rows = []
    for r in results:
        rows.append([r.name, r.model, r.runs, r.nees_mean, f"[{r.nees_bounds[0]:.2f}, "
                     f"{r.nees_bounds[1]:.2f}]", r.nees_inside, r.nis_mean,
                     f"[{r.nis_bounds[0]:.2f}, {r.nis_bounds[1]:.2f}]", r.rmse_pos_mm,
                     r.raw_rmse_pos_mm, r.rmse_pos_mm / r.raw_rmse_pos_mm, r.rmse_yaw_deg,
                     r.raw_rmse_yaw_deg, r.rmse_rate_o_dps, min(r.frac_3sigma), r.gated,
                     "-" if r.gated_modes is None else "/".join(str(g) for g in r.gated_modes),
                     r.injected, r.reinit, r.diverged])
    print(table(["scenario", "model", "runs", "NEES", "95% bounds", "in", "NIS", "95% bounds",
                 "pos mm", "raw mm", "ratio", "yaw deg", "raw deg", "r_o dps", "3sig", "gated",
                 "gated by mode", "faults", "reinit", "diverged"], rows,
                title="Relative-navigation EKF, Monte Carlo (3-dof pose NEES/NIS, "
                      "figures after settle_s)"))
    return 0


def plot_results(results: list[MCResult], path: str) -> None:
    """Write a PNG: per scenario, x / y / yaw error of run 0 with the mean 3-sigma bound
    and the RMSE over runs, and ANEES with its two-sided 95 % bounds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpods_vision.io import atomic_path

    n = len(results)
    fig, axes = plt.subplots(4, n, figsize=(4.8 * n, 10), sharex="col", squeeze=False)
    labels = ("x error [mm]", "y error [mm]", "yaw error [deg]")
    scales = (1e3, 1e3, np.rad2deg(1.0))
    for c, r in enumerate(results):
        for i in range(3):
            ax = axes[i, c]
            s = scales[i]
            ax.plot(r.t, s * r.err_example[:, i], lw=0.8, color="C0", label="run 0 error")
            ax.plot(r.t, 3 * s * r.sigma_mean[:, i], "k--", lw=0.8, label="±3σ (mean)")
            ax.plot(r.t, -3 * s * r.sigma_mean[:, i], "k--", lw=0.8)
            rm = r.rmse_pos_mm_t / np.sqrt(2) if i < 2 else r.rmse_yaw_deg_t
            ax.plot(r.t, rm, color="C3", lw=0.8, alpha=0.7,
                    label="RMSE/√2 over runs" if i < 2 else "RMSE over runs")
            ax.set_ylabel(labels[i])
            late = r.t >= r.t[-1] * 0.1
            lim = 1.6 * max(float(np.nanmax(3 * s * r.sigma_mean[late, i])),
                            float(np.nanmax(np.abs(s * r.err_example[late, i]))))
            ax.set_ylim(-lim, lim)
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(f"{r.name} ({r.runs} runs)")
                ax.legend(fontsize=7, loc="upper right")
        ax = axes[3, c]
        ax.plot(r.t, r.anees, lw=0.8, color="C2", label=f"ANEES (mean {r.nees_mean:.2f})")
        for b in r.nees_bounds:
            ax.axhline(b, color="k", ls="--", lw=0.8)
        ax.axhline(3.0, color="grey", lw=0.6)
        ax.set_ylabel("pose NEES (3 dof)")
        ax.set_xlabel("time [s]")
        top = max(2 * r.nees_bounds[1], float(np.nanpercentile(r.anees, 99)) * 1.1)
        ax.set_ylim(0, top)
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
