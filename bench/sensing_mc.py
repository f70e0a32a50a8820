"""Monte Carlo consistency of the closed loop per sensing profile (issue 13): NEES of the
relative-pose EKF against its 95 % band over R rendered closed-loop runs.

For each scenario (``static-0.5m``, ``sine``) and profile (``ideal``, ``openmv-h7``) the
same scenario runs R times with seeds ``seed0 + i`` (each seed draws its own render
noise, camera clocks and phases, link errors and thruster noise). The 3-dof NEES
``e^T P^-1 e`` of every controller step with an estimate is averaged over the runs at
each step (the runs share the step grid); Bar-Shalom's test: R times that average is
chi-square with 3 R degrees of freedom when the filter is consistent, so its two-sided
95 % band is ``chi2.ppf([0.025, 0.975], 3R) / R``. The table gives the time average of
the run-averaged NEES (``NEES``; the band applies to each step's value, and a fortiori
to their average), the fraction of steps whose run-averaged NEES lies inside the band
(``in band``; 0.95 expected), the first quarter of each run (the filter's start-up)
excluded; and the runs' mean tracking error and estimation RMSE.

Usage::

    .venv/bin/python bench/sensing_mc.py [--runs 20] [--duration 15] [--scenario sine]
        [--profile openmv-h7] [--gyro] [--module-config FILE] [--json]

``--gyro``: the chaser's GY-80 gyro feeds its EKF (``tpods_vision.imu``), as in
``tpods imu``: the chaser's own yaw rate is measured, not inferred from the poses. A
profile with ``[sensing.imu] gyro = true`` (both shipped ones) has it without the flag (the
``+gyro`` label says which runs had it).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from tpods_vision.closedloop.assemble import build_runner, resolve_scenario
from tpods_vision.evaluation.metrics import chi2_mean_bounds
from tpods_vision.report import emit_json, fmt, machine_info, table

SCENARIOS = ("static-0.5m", "sine")
PROFILES = ("ideal", "openmv-h7")


def step_nees(cols: dict) -> np.ndarray:
    """3-dof NEES of each logged step (NaN where there is no estimate)."""
    e = np.stack([np.asarray(cols["est_px"], float) - np.asarray(cols["true_px"], float),
                  np.asarray(cols["est_py"], float) - np.asarray(cols["true_py"], float),
                  np.asarray(cols["est_psi"], float) - np.asarray(cols["true_psi"], float)],
                 axis=1)
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
    g = {k: np.asarray(cols[k], float) for k in ("var_px", "var_py", "var_psi", "cov_px_py",
                                                  "cov_px_psi", "cov_py_psi")}
    P = np.empty((len(e), 3, 3))
    P[:, 0, 0], P[:, 1, 1], P[:, 2, 2] = g["var_px"], g["var_py"], g["var_psi"]
    P[:, 0, 1] = P[:, 1, 0] = g["cov_px_py"]
    P[:, 0, 2] = P[:, 2, 0] = g["cov_px_psi"]
    P[:, 1, 2] = P[:, 2, 1] = g["cov_py_psi"]
    out = np.full(len(e), np.nan)
    ok = np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(P), axis=(1, 2))
    out[ok] = np.einsum("ki,ki->k", e[ok], np.linalg.solve(P[ok], e[ok][..., None])[..., 0])
    return out


def with_gyro(sc):
    """``sc`` with the chaser's GY-80 gyro feeding its EKF (tpods_vision.imu: the gyro-bias
    state on, noise from the sensor model), and the advance hook that feeds it."""
    from tpods_vision.closedloop.state import Hooks
    from tpods_vision.imu.closedloop_hooks import GyroFeed, imu_scenario
    from tpods_vision.imu.config import ImuConfig

    cfg = ImuConfig()
    sc2 = imu_scenario(sc, True, cfg)
    est = dict(sc2.estimator)               # keep the scenario's own loss timeout
    if "loss_timeout_s" in sc.estimator:
        est["loss_timeout_s"] = sc.estimator["loss_timeout_s"]
    else:
        est.pop("loss_timeout_s")
    return dataclasses.replace(sc2, estimator=est), Hooks(advance=[GyroFeed(cfg, sc.seed + 1000)])


def run_mc(scenario: str, profile: str, runs: int, duration: float, seed0: int = 1,
           gyro: bool = False, module_config: str | None = None) -> dict:
    """R runs of one scenario and profile: the NEES test and the runs' figures."""
    nees, track, rmse, yaw = [], [], [], []
    t0 = time.perf_counter()
    for i in range(runs):
        sc = resolve_scenario(scenario)
        sc = dataclasses.replace(sc, duration_s=duration, seed=seed0 + i,
                                 sensing=dataclasses.replace(sc.sensing, mode="vision",
                                                             profile=profile))
        if module_config is not None:
            sc = dataclasses.replace(sc, module_config=module_config)
        hooks = None
        if gyro:
            sc, hooks = with_gyro(sc)
        out = build_runner(sc, progress=False, hooks=hooks).run()
        nees.append(step_nees(out.log.columns()))
        s = out.summary
        track.append(s["track_rms_mm"])
        rmse.append(s["est_rmse_pos_mm"])
        yaw.append(s["est_rmse_yaw_deg"])
    n = min(len(x) for x in nees)
    A = np.array([x[:n] for x in nees])
    A = A[:, n // 4:]
    steps = np.all(np.isfinite(A), axis=0)
    avg = A[:, steps].mean(axis=0)
    lo, hi = chi2_mean_bounds(3, runs)
    mean = float(avg.mean()) if avg.size else float("nan")
    from tpods_vision.vision.sensing.profile import load_profile

    gyro = gyro or load_profile(profile).imu.gyro     # asked for, or the profile's own
    return {"scenario": scenario, "profile": profile, "gyro": gyro, "runs": runs,
            "module_config": module_config,
            "duration_s": duration,
            "nees_mean": mean, "nees_band": [lo, hi],
            "inside": bool(lo <= mean <= hi),
            "fraction_steps_in_band": float(np.mean((avg >= lo) & (avg <= hi)))
            if avg.size else float("nan"),
            "steps": int(avg.size),
            "run_nees_means": [float(np.nanmean(x[n // 4:n])) for x in nees],
            "run_track_rms_mm": [float(x) for x in track],
            "track_rms_mm_mean": float(np.mean(track)),
            "est_rmse_pos_mm_mean": float(np.mean(rmse)),
            "est_rmse_yaw_deg_mean": float(np.mean(yaw)),
            "wall_s": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20, help="runs per scenario and profile")
    ap.add_argument("--duration", type=float, default=15.0, help="simulated seconds per run")
    ap.add_argument("--scenario", action="append", choices=SCENARIOS,
                    help="scenario (repeatable; default both)")
    ap.add_argument("--profile", action="append",
                    help="sensing profile: a shipped name (ideal, openmv-h7) or a profile "
                    "TOML file (repeatable; default both shipped ones)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the first run")
    ap.add_argument("--gyro", action="store_true",
                    help="the chaser's GY-80 gyro feeds its EKF (yaw rate measured)")
    ap.add_argument("--module-config", help="a module config TOML instead of the shipped one "
                    "(e.g. a copy with [pose.pnp] covariance = \"measured\" for the ideal "
                    "profile's per-measurement covariance)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.runs < 2 or not 0.5 <= a.duration <= 600 or a.seed < 0:
        print("sensing_mc: --runs must be >= 2, --duration in [0.5, 600] s, --seed >= 0",
              file=sys.stderr)
        return 2
    for p in a.profile or ():
        if p not in PROFILES and not Path(p).is_file():
            print(f"sensing_mc: --profile: expected one of {list(PROFILES)} or a profile "
                  f"TOML file, got {p!r}", file=sys.stderr)
            return 2
    a.profile = [p if p in PROFILES else str(Path(p).resolve()) for p in a.profile or ()]
    if a.module_config is not None:
        if not Path(a.module_config).is_file():
            print(f"sensing_mc: --module-config: no such file {a.module_config!r}",
                  file=sys.stderr)
            return 2
        a.module_config = str(Path(a.module_config).resolve())
    res = [run_mc(s, p, a.runs, a.duration, a.seed, a.gyro, a.module_config)
           for s in (a.scenario or SCENARIOS)
           for p in (a.profile or PROFILES)]
    out = {"machine": machine_info(), "results": res}
    if a.json:
        emit_json(out)
        return 0
    m = out["machine"]
    print(f"machine: {m['cpu']} x{m['cpus']}, {m['platform']}, python {m['python']}, "
          f"numpy {m['numpy']}, load {m['load_avg_1min']:.2f}")
    rows = [[r["scenario"], Path(r["profile"]).name + (" +gyro" if r["gyro"] else "")
             + (f" ({Path(r['module_config']).name})" if r["module_config"] else ""), r["runs"],
             fmt(r["nees_mean"]),
             f"{r['nees_band'][0]:.2f}-{r['nees_band'][1]:.2f}",
             "yes" if r["inside"] else "NO", fmt(r["fraction_steps_in_band"]),
             fmt(r["track_rms_mm_mean"]), fmt(r["est_rmse_pos_mm_mean"]),
             fmt(r["est_rmse_yaw_deg_mean"]), f"{r['wall_s']:.0f}"] for r in res]
    print(table(["scenario", "profile", "runs", "NEES", "95% band", "inside", "in band",
                 "track mm", "pos RMSE mm", "yaw RMSE deg", "wall s"], rows,
                title=f"closed-loop NEES over {a.runs} runs of {a.duration:g} s "
                      f"(run-averaged 3-dof NEES, first quarter of each run excluded)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
