"""Closed loop with and without the target's shared command, per target model (issue 22).

For each scenario (default ``sine`` and ``controlled-sine``) and each ``target_model``
(cv, singer, imm, oscillator; imm-oscillator: the IMM with the oscillator as its
manoeuvring mode) it runs the scenario twice, ``[shared_command]`` off and on (the
link's defaults: 50 ms latency, 10 % loss), and prints the chaser's tracking error (RMS
over the second half, ``track_rms_mm``), the estimate's position RMSE, mean NEES, gated
measurements and the link's counts, with the machine and the git commit. Both runs of a
pair run in this one process (the same code). Single runs: use ``--seeds`` for several.

Usage::

    .venv/bin/python bench/shared_command.py [--scenarios sine controlled-sine]
        [--models cv singer imm] [--mode vision|mocap] [--duration 30] [--seeds S ...]
        [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import subprocess
import sys
import time

from tpods_vision.closedloop.assemble import execute, resolve_scenario
from tpods_vision.closedloop.scenario import SharedCommand
from tpods_vision.config import ConfigError
from tpods_vision.report import emit_json, machine_info, table

#: ``--models`` names that are not a ``target_model`` value (as ``tpods estimate --model``)
MODEL_KEYS = {"imm-oscillator": {"target_model": "imm", "imm_manoeuvre_model": "oscillator"},
              "imm3": {"target_model": "imm", "imm_modes": ["quiet", "oscillator", "singer"]}}


def run_pair(name: str, model: str, mode: str, duration: float, seed: int | None
             ) -> list[dict]:
    out = []
    for shared in (False, True):
        sc = resolve_scenario(name)
        sc = dataclasses.replace(
            sc, duration_s=duration, seed=sc.seed if seed is None else seed,
            estimator={**sc.estimator, **MODEL_KEYS.get(model, {"target_model": model})},
            sensing=dataclasses.replace(sc.sensing, mode=mode),
            shared_command=dataclasses.replace(sc.shared_command, enabled=shared)
            if sc.shared_command.enabled else SharedCommand(enabled=shared))
        t0 = time.perf_counter()
        s = execute(sc, None, progress=False, plots=False).summary
        out.append({"scenario": name, "model": model, "shared": shared, "seed": sc.seed,
                    "mode": mode, "track_rms_mm": s["track_rms_mm"],
                    "est_rmse_pos_mm": s["est_rmse_pos_mm"], "nees_mean": s["nees_mean"],
                    "gated": s["measurements_gated"], "link": s.get("shared_command"),
                    "wall_s": time.perf_counter() - t0})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["sine", "controlled-sine"])
    ap.add_argument("--models", nargs="+", default=["cv", "singer", "imm"],
                    choices=["cv", "singer", "imm", "oscillator", "imm-oscillator", "imm3"])
    ap.add_argument("--mode", default="vision", choices=["vision", "mocap"])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[None])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration > 0):
        print(f"bench/shared_command.py: --duration must be a positive number, got "
              f"{args.duration}", file=sys.stderr)
        return 2
    try:
        for name in args.scenarios:
            resolve_scenario(name)
    except (ConfigError, OSError, ValueError) as e:
        print(f"bench/shared_command.py: {e}", file=sys.stderr)
        return 2
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip() or None
    rows = [r for name in args.scenarios for model in args.models for seed in args.seeds
            for r in run_pair(name, model, args.mode, args.duration, seed)]
    info = {**machine_info(), "git": head}
    if args.json:
        emit_json({"machine": info, "rows": rows})
        return 0
    print("machine:", ", ".join(f"{k}={v}" for k, v in info.items()))
    print(table(["scenario", "model", "seed", "shared", "track RMS mm", "pos RMSE mm", "NEES",
                 "gated", "sent/lost/delivered", "wall s"],
                [[r["scenario"], r["model"], r["seed"], "on" if r["shared"] else "off",
                  r["track_rms_mm"], r["est_rmse_pos_mm"], r["nees_mean"], r["gated"],
                  "-" if r["link"] is None else
                  f"{r['link']['sent']}/{r['link']['lost']}/{r['link']['delivered']}",
                  r["wall_s"]] for r in rows],
                title=f"closed loop ({args.mode}, {args.duration:g} s): the target's shared "
                      "command off / on"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
