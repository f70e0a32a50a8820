"""``tpods run``: one closed-loop scenario run into an output directory.

A thin CLI layer: the run is assembled in :mod:`tpods_vision.closedloop.assemble`.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from tpods_vision.closedloop.assemble import DEFAULT_SCENARIO, execute, resolve_scenario
from tpods_vision.closedloop.scenario import Scenario
from tpods_vision.config import field_arg, validate
from tpods_vision.report import emit_json, table


def summary_rows(name: str, s: dict) -> list:
    """One comparison-table row of a run summary."""
    return [name, s.get("sensing"), s.get("est_rmse_pos_mm"), s.get("est_rmse_yaw_deg"),
            s.get("nees_mean"), s.get("detection_rate"), s.get("track_rms_mm"),
            s.get("impulse_Ns"), s.get("valve_open_s"), s.get("rtf")]


SUMMARY_HEADERS = ["scenario", "sensing", "est pos RMSE mm", "est yaw RMSE deg", "NEES",
                   "det rate", "track RMS mm", "impulse Ns", "valve open s", "RTF"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", help="scenario TOML file or shipped name "
                   f"(configs/scenarios/; default {DEFAULT_SCENARIO})")
    p.add_argument("--out", type=Path, help="output directory (default runs/<name>); must "
                   "be empty or new unless --force")
    p.add_argument("--force", action="store_true", help="write into a non-empty --out, "
                   "removing only the files a run writes (others are kept, not listed)")
    p.add_argument("--mode", choices=["vision", "mocap", "truth"], help="override sensing.mode")
    p.add_argument("--duration", type=field_arg(Scenario, "duration_s"),
                   help="override duration_s [s] (0.01 .. 3600)")
    p.add_argument("--seed", type=field_arg(Scenario, "seed"), help="override seed (>= 0)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--telemetry", metavar="udp://HOST:PORT", help="send the chaser's "
                   "telemetry (docs/telemetry.md) to a ground station as the run goes")
    p.add_argument("--no-pace", action="store_true", help="--telemetry as fast as the run "
                   "goes (default: simulated time paced to wall time)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="write a Rerun recording as it runs")


def swarm_path(arg: str | None) -> Path | None:
    """The scenario file of ``--scenario`` when it is a multi-module (``format =
    "swarm"``) scenario, else None (the two-module runner)."""
    if arg is None:
        return None
    from tpods_vision.closedloop.scenario import shipped_scenario
    from tpods_vision.config import read_toml
    from tpods_vision.swarm.scenario import is_swarm

    p = Path(arg)
    path = p if p.suffix == ".toml" or p.exists() else shipped_scenario(arg)
    return path if is_swarm(read_toml(path)) else None


def run(args: argparse.Namespace) -> int:
    path = swarm_path(args.scenario)
    if path is not None:
        return run_swarm(args, path)
    sc = resolve_scenario(args.scenario)
    if args.mode:
        sc = dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing, mode=args.mode))
    if args.duration is not None:
        sc = dataclasses.replace(sc, duration_s=args.duration)
    if args.seed is not None:
        sc = dataclasses.replace(sc, seed=args.seed)
    sc = validate(sc, source="arguments")   # the overrides pass the scenario's checks
    out = args.out or Path("runs") / f"{sc.name}-{sc.sensing.mode}"
    from tpods_vision.closedloop.output import prepare_run_dir
    from tpods_vision.telemetry.loop import run_hooks

    # a bad --telemetry URL or --rerun name is refused before any work (no side effects)
    hooks, close_hooks = run_hooks(args.telemetry, not args.no_pace, args.rerun, sc)
    prepare_run_dir(out, force=args.force)   # before any work
    try:
        outcome = execute(sc, out, progress=True, plots=not args.no_plots, hooks=hooks)
    finally:
        close_hooks()
    if args.json:
        emit_json({"out": str(out), "complete": outcome.complete, "summary": outcome.summary})
    else:
        print(table(SUMMARY_HEADERS, [summary_rows(sc.name, outcome.summary)],
                    title=f"closed-loop run -> {out}" + ("" if outcome.complete
                                                         else "  (INCOMPLETE)")))
    return 0 if outcome.complete else 130


SWARM_HEADERS = ["track", "est pos RMSE mm", "est yaw RMSE deg", "tracked", "inits", "lost",
                 "cameras"]


def swarm_json(out: Path, outcome) -> dict:
    """The one JSON object of a multi-module run: ``complete``, ``contacts`` (count),
    ``formation_rms_mm`` (formation scenarios), per-track estimation RMSE, the summary."""
    s = outcome.summary
    obj = {"out": str(out), "complete": outcome.complete, "contacts": s["contacts"],
           "unplanned_contacts": s["unplanned_contacts"], "off_table": s["off_table"]}
    if "formation_rms_mm" in s:
        obj["formation_rms_mm"] = s["formation_rms_mm"]
    obj["tracks"] = {k: {"est_rmse_pos_mm": v["est_rmse_pos_mm"],
                         "est_rmse_yaw_deg": v["est_rmse_yaw_deg"]}
                     for k, v in s["tracks"].items()}
    obj["summary"] = s
    return obj


def run_swarm(args: argparse.Namespace, path: Path) -> int:
    """``tpods run`` of a multi-module scenario (tpods_vision.swarm)."""
    from tpods_vision.closedloop.output import prepare_run_dir
    from tpods_vision.config import InputError
    from tpods_vision.swarm.assemble import execute as execute_swarm
    from tpods_vision.swarm.scenario import check_swarm, load_swarm

    for flag in ("telemetry", "rerun"):
        if getattr(args, flag):
            raise InputError(f"--{flag}: not available for multi-module scenarios "
                             f"({path.name})")
    sc = load_swarm(path)
    if args.mode:
        sc = dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing, mode=args.mode))
    if args.duration is not None:
        sc = dataclasses.replace(sc, duration_s=args.duration)
    if args.seed is not None:
        sc = dataclasses.replace(sc, seed=args.seed)
    check_swarm(sc, "arguments")
    out = args.out or Path("runs") / f"{sc.name}-{sc.sensing.mode}"
    prepare_run_dir(out, force=args.force)
    outcome = execute_swarm(sc, out, progress=True, plots=not args.no_plots)
    s = outcome.summary
    if args.json:
        emit_json(swarm_json(out, outcome))
    else:
        rows = [[k, v["est_rmse_pos_mm"], v["est_rmse_yaw_deg"], v["tracked_frac"],
                 v["inits"], v["lost"], " ".join(v["cameras"])] for k, v in s["tracks"].items()]
        title = (f"multi-module run {sc.name} ({len(sc.modules)} modules, "
                 f"{sc.sensing.mode}) -> {out}" + ("" if outcome.complete else " (INCOMPLETE)"))
        print(table(SWARM_HEADERS, rows, title=title))
        line = f"contacts {s['contacts']} (unplanned {s['unplanned_contacts']}), " \
               f"off table {s['off_table']}"
        if s.get("formation_rms_mm") is not None:
            line += f", formation RMS {s['formation_rms_mm']:.3g} mm"
        print(line + f", RTF {s['rtf']:.3g}")
    return 0 if outcome.complete else 130
