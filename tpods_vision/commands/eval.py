"""``tpods eval`` (and top-level ``python eval.py``): the default evaluation suite.

Runs the default scenario set (a static target at 0.5 m and a target on the
paper's 0.2 m / 30 s sinusoid, each with vision and with motion-capture feedback;
then the multi-module ``formation-4``, tpods_vision.swarm, with vision and mocap),
prints one table (estimation error against ground truth by range bin, NEES/NIS,
detection rate, closed-loop tracking error, fuel, per-stage time, real-time
factor), writes every run and a ``report.md`` embedding the plots.
``--dataset DIR`` instead runs the pose stage over a stored dataset.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from tpods_vision.config import number, validate
from tpods_vision.io import check_output_dir, write_text
from tpods_vision.report import emit_json, table

#: (shipped scenario, sensing mode, controller period [s], duration [s], sensing profile)
#: vision runs once per sensing profile (configs/sensing/), side by side with mocap
DEFAULT_SET = (
    ("static-0.5m", "vision", 0.1, 15.0, "ideal"),
    ("static-0.5m", "vision", 0.1, 15.0, "openmv-h7"),
    ("static-0.5m", "mocap", 0.02, 15.0, None),
    ("sine", "vision", 0.1, 30.0, "ideal"),
    ("sine", "vision", 0.1, 30.0, "openmv-h7"),
    ("sine", "mocap", 0.02, 30.0, None),
)

#: multi-module runs (tpods_vision.swarm): (shipped swarm scenario, sensing mode); the
#: vision run uses the ideal profile, its mocap twin gives the formation-error ratio
MULTI_SET = (
    ("formation-4", "vision"),
    ("formation-4", "mocap"),
)

HEADERS = ["run", "pos RMSE mm", "yaw RMSE deg", "RMSE by range mm", "NEES", "NEES 95%",
           "NIS", "corner px", "det rate", "track RMS mm", "impulse Ns", "valve s",
           "render ms", "detect ms", "pnp ms", "ekf ms", "ctrl ms", "RTF"]


def run_name(name: str, mode: str, profile: str | None) -> str:
    """``<scenario>-vision`` (ideal profile), ``<scenario>-<profile>``, ``<scenario>-mocap``."""
    if mode != "vision" or profile in (None, "ideal"):
        return f"{name}-{mode}"
    return f"{name}-{profile}"


def _row(name: str, s: dict) -> list:
    ms = s.get("ms_per_step", {})
    bins = s.get("est_rmse_pos_mm_by_range") or {}
    nb = s.get("nees_bounds")
    return [name, s.get("est_rmse_pos_mm"), s.get("est_rmse_yaw_deg"),
            " ".join(f"{k}:{v:.2f}" for k, v in bins.items()) or None, s.get("nees_mean"),
            f"{nb[0]:.2f}-{nb[1]:.2f}" if nb else None,
            s.get("nis_mean"), s.get("corner_rms_px"), s.get("detection_rate"),
            s.get("track_rms_mm"),
            s.get("impulse_Ns"), s.get("valve_open_s"), ms.get("render"), ms.get("detect"),
            ms.get("pnp"), ms.get("ekf"), ms.get("control"), s.get("rtf")]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", type=Path, help="evaluate the pose stage over a dataset "
                   "directory instead of running the closed-loop suite")
    p.add_argument("--out", type=Path, default=Path("runs/eval"),
                   help="output directory of the suite (default runs/eval)")
    p.add_argument("--duration-scale", type=number(float, 0.0, 100.0, lo_open=True),
                   default=1.0, help="scale every run's duration (e.g. 0.3 for a quick "
                   "look; 0 < scale <= 100)")
    p.add_argument("--only", choices=["vision", "mocap"], help="run one sensing mode only")
    p.add_argument("--profiles", default="ideal,openmv-h7",
                   help="comma-separated sensing profiles of the vision runs (shipped "
                   "names, configs/sensing/; default ideal,openmv-h7)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    if args.dataset is not None:
        from tpods_vision.datasets.evaluate import run_dataset_eval

        return run_dataset_eval(args)
    from tpods_vision.closedloop.assemble import execute, resolve_scenario
    from tpods_vision.closedloop.output import prepare_run_dir

    check_output_dir(args.out)   # before any work
    results = []
    t0 = time.perf_counter()
    profiles = _profiles(args.profiles)
    for name, mode, period, duration, profile in DEFAULT_SET:
        if args.only and mode != args.only:
            continue
        if mode == "vision" and profile not in profiles:
            continue
        sc = resolve_scenario(name)
        sensing = dataclasses.replace(sc.sensing, mode=mode)
        if mode == "vision":
            sensing = dataclasses.replace(sensing, profile=profile)
        sc = validate(dataclasses.replace(
            sc, name=run_name(name, mode, profile), duration_s=duration * args.duration_scale,
            sensing=sensing,
            control=dataclasses.replace(sc.control, period_s=period)),
            source="--duration-scale")
        out = args.out / sc.name
        prepare_run_dir(out, force=True)   # the suite's own folders: rerun replaces runs
        outcome = execute(sc, out, progress=True)
        results.append((sc.name, out, outcome))
    multi = _run_multi(args, profiles)
    wall = time.perf_counter() - t0
    rows = [_row(n, o.summary) for n, _, o in results]
    rows += [_multi_row(n, o.summary) for n, _, o in multi]
    ratio = _vision_vs_mocap(results)
    ratio.update(_formation_ratio(multi))
    results = results + multi
    text = table(HEADERS, rows, title="tpods eval: closed-loop vision vs motion capture "
                 "(errors against ground truth; times per controller step)")
    report = _report_md(results, text, ratio, wall)
    write_text(args.out / "report.md", report)
    if args.json:
        emit_json({"runs": {n: {"out": str(d), "complete": o.complete, "summary": o.summary}
                            for n, d, o in results},
                   "tracking_ratio_vision_over_mocap": ratio, "wall_time_s": wall,
                   "report": str(args.out / "report.md")})
    else:
        print(text)
        for k, v in ratio.items():
            print(f"tracking error vision / mocap ({k}): {v:.2f}")
        print(f"total wall time {wall:.1f} s; report: {args.out / 'report.md'}")
    return 0 if all(o.complete for _, _, o in results) else 130


def _profiles(arg: str) -> list[str]:
    """The ``--profiles`` list; an unknown name is refused naming the argument."""
    from tpods_vision.config import InputError
    from tpods_vision.vision.sensing.profile import PROFILES

    names = [x.strip() for x in str(arg).split(",") if x.strip()]
    bad = [x for x in names if x not in PROFILES]
    if bad or not names:
        raise InputError(f"--profiles: expected a comma-separated list of {list(PROFILES)}, "
                         f"got {arg!r}")
    return names


def _vision_vs_mocap(results) -> dict:
    """Tracking RMS of each vision run over the mocap run of its scenario: key
    ``<scenario>`` for the ideal profile, ``<scenario> <profile>`` for the others."""
    by = {n: o for n, _, o in results}
    out = {}
    for n, o in by.items():
        s = o.summary
        if s.get("sensing") != "vision":
            continue
        prof = s.get("sensing_profile") or "ideal"
        base = n.removesuffix("-vision") if prof == "ideal" else n.removesuffix(f"-{prof}")
        m = by.get(f"{base}-mocap")
        if m is not None and m.summary.get("track_rms_mm"):
            key = base if prof == "ideal" else f"{base} {prof}"
            out[key] = s["track_rms_mm"] / m.summary["track_rms_mm"]
    return out


def _report_md(results, text: str, ratio: dict, wall: float) -> str:
    lines = ["# tpods eval report", "", "```", text, "```", ""]
    for k, v in sorted(ratio.items()):
        lines.append(f"- tracking error, vision / mocap, {k}: **{v:.2f}**")
    lines += [f"- total wall time: {wall:.1f} s", ""]
    for name, out, o in results:
        lines += [f"## {name}", "", f"complete: {o.complete}; directory `{out.name}/`", ""]
        for png in ("trajectory.png", "errors.png", "thrusts.png", "frames.png", "paths.png",
                    "formation.png"):
            if (out / png).exists():
                lines.append(f"![{name} {png}]({out.name}/{png})")
        lines.append("")
    return "\n".join(lines) + "\n"


def _run_multi(args: argparse.Namespace, profiles: list[str]) -> list:
    """The multi-module runs (:data:`MULTI_SET`), durations (and the settle time of the
    formation error) scaled by ``--duration-scale``."""
    from tpods_vision.closedloop.output import prepare_run_dir
    from tpods_vision.closedloop.scenario import shipped_scenario
    from tpods_vision.swarm.assemble import execute as execute_swarm
    from tpods_vision.swarm.scenario import check_swarm, load_swarm

    out_runs = []
    for name, mode in MULTI_SET:
        if (args.only and mode != args.only) or (mode == "vision" and "ideal" not in profiles):
            continue
        sc = load_swarm(shipped_scenario(name))
        scale = args.duration_scale
        sc = dataclasses.replace(
            sc, name=f"{name}-{mode}", duration_s=min(3600.0, sc.duration_s * scale),
            settle_s=sc.settle * scale, sensing=dataclasses.replace(sc.sensing, mode=mode))
        check_swarm(sc, "--duration-scale")
        out = args.out / sc.name
        prepare_run_dir(out, force=True)
        out_runs.append((sc.name, out, execute_swarm(sc, out, progress=True)))
    return out_runs


def _multi_row(name: str, s: dict) -> list:
    """A multi-module run in the suite's table: estimation figures pooled over every
    (observer, target) track; "track RMS" is the formation error (goal position error of
    every active module over the settled window); fuel summed over the modules; times
    per controller step of the whole loop."""
    ms = s.get("ms_per_step", {})
    return [name, s.get("est_rmse_pos_mm"), s.get("est_rmse_yaw_deg"),
            f"{len(s.get('tracks', {}))} tracks", s.get("nees_mean"), None, None, None, None,
            s.get("formation_rms_mm"), sum(s.get("impulse_Ns", {}).values()),
            sum(s.get("valve_open_s", {}).values()), ms.get("render"), ms.get("detect"),
            ms.get("pnp"), ms.get("ekf"), ms.get("control"), s.get("rtf")]


def _formation_ratio(multi) -> dict:
    """Formation RMS error of the vision run over its mocap twin (key ``<scenario>``)."""
    by = {n: o.summary for n, _, o in multi}
    out = {}
    for n, s in by.items():
        m = by.get(n.removesuffix("-vision") + "-mocap") if n.endswith("-vision") else None
        if m and s.get("formation_rms_mm") is not None and m.get("formation_rms_mm"):
            out[n.removesuffix("-vision") + " formation"] = \
                s["formation_rms_mm"] / m["formation_rms_mm"]
    return out
