"""Pose-measurement accuracy and speed over rendered frames (issue 6).

Scenes: observer module 0 at the world origin (psi = 0), target module 1 straight
ahead of the observer's +x camera at centre-to-centre range r, turned so that the
camera sees its faces at heading h (0 = the +x face square on, 45 = a cube corner:
two tags), with small per-frame jitter (a slowly moving target, so the region-of-
interest tracker runs in steady state). Frames of one condition are consecutive and
form one clip (the tracker starts afresh, with a full-resolution search).

For every resolution and range: detection rate, corner RMS error, position error of
each solver (single tag, multi-tag, whole rig) against ground truth and against its
Cramer-Rao bound (corner noise = measured corner error), flip rate, and per camera
frame the detection time (ROI steady state and full frame) and the PnP time.

Speed against plain pupil-apriltags (issue 20): the same frames go through the same
pose stage a second time with the detector's refinements off (``edge_refine`` and
``model_refine`` false: AprilTag 3 alone, same ROI schedule); ``x apriltag`` is the
ratio of the steady-state detection times per camera frame, both in process CPU time
(wall time on a shared machine mostly measures the other processes). JSON rows add
``det_pnp_ms`` / ``det_pnp_cpu_ms`` (detection plus PnP per camera frame),
``apriltag_ms`` / ``apriltag_cpu_ms`` and ``ratio_vs_apriltag`` (CPU).

Usage::

    .venv/bin/python bench/pose.py            # full table (QVGA and VGA)
    .venv/bin/python bench/pose.py --quick    # fewer ranges/frames
    .venv/bin/python bench/pose.py --json
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

from tpods_vision.evaluation.pose_table import pose_accuracy_table, record_from_frameset
from tpods_vision.report import emit_json, machine_info, table
from tpods_vision.vision.camera import CameraConfig
from tpods_vision.vision.detection import DetectorConfig
from tpods_vision.vision.pose import PoseConfig


def scenes(ranges, headings, frames, seed):
    """(group, SceneConfig, t, first-of-clip) in condition order; jitter from one
    SeedSequence."""
    from tpods_vision.rendering.scene import ModuleState, SceneConfig

    ss = np.random.SeedSequence(seed)
    for r, ch in zip(ranges, ss.spawn(len(ranges)), strict=True):
        for h, hh in zip(headings, ch.spawn(len(headings)), strict=True):
            rng = np.random.default_rng(hh)
            x0, y0 = r, rng.uniform(-0.05, 0.05) * r
            for k in range(frames):
                x = x0 + 0.002 * k
                y = y0 + 0.001 * k
                psi = 180.0 + h + 0.3 * k + rng.normal(0, 0.2)
                scene = SceneConfig(seed=seed, modules=(ModuleState(0.0, 0.0, 0.0),
                                                        ModuleState(x, y, psi)))
                yield {"range_m": r}, scene, 0.1 * k, k == 0


def print_table(all_rows: list[dict], backend: str, frames: int, n_headings: int,
                full_every: int) -> None:
    """The issue's table (one row per resolution and range)."""
    cols = [("res", "res"), ("range_m", "range m"), ("det_rate", "det"),
            ("corner_rms_px", "corner px")]
    for s in ("single", "multi", "rig"):
        cols += [(f"{s}_n", f"{s[:3]} n"), (f"{s}_pos_med_mm", f"{s[:3]} med mm"),
                 (f"{s}_bound_med_mm", "bound mm"), (f"{s}_med_ratio", "x bound"),
                 (f"{s}_rot_med_deg", "rot deg"), (f"{s}_flip_rate", "flip")]
    cols += [("det_steady_ms", "det ms"), ("det_roi_ms", "roi ms"), ("det_full_ms", "full ms"),
             ("pnp_ms", "pnp ms"), ("det_steady_cpu_ms", "det cpu"), ("pnp_cpu_ms", "pnp cpu"),
             ("det_pnp_cpu_ms", "det+pnp cpu"), ("apriltag_cpu_ms", "apriltag cpu"),
             ("ratio_vs_apriltag", "x apriltag")]
    print(table([c[1] for c in cols], [[r.get(k) for k, _ in cols] for r in all_rows],
                title=f"pose accuracy ({backend}; {frames} frames x {n_headings} "
                      f"headings per range; medians; bound = CRLB at the measured corner "
                      f"noise; ms per camera frame: det = steady state with ROI, one full search "
                      f"per "
                      f"{full_every} frames)", digits=3))
    print("multi/rig columns: solves with >= 2 tags; one-tag targets are single-tag solves "
          f"(multi one-tag: {sum(r['multi_one_tag'] for r in all_rows)}, "
          f"rig one-tag: {sum(r['rig_one_tag'] for r in all_rows)})")


def plot(rows: list[dict], path: str) -> None:
    """Median position error per solver and its Cramer-Rao bound against range (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpods_vision.io import atomic_path

    resolutions = sorted({r["res"] for r in rows}, key=lambda x: -len(x))
    fig, axes = plt.subplots(1, len(resolutions), figsize=(5.5 * len(resolutions), 4.2),
                             sharey=True, squeeze=False)
    styles = {"single": ("tab:orange", "single tag"), "multi": ("tab:blue", "multi-tag"),
              "rig": ("tab:green", "whole rig")}
    for ax, res in zip(axes[0], resolutions, strict=True):
        rr = sorted((r for r in rows if r["res"] == res), key=lambda r: r["range_m"])
        x = np.array([r["range_m"] for r in rr])
        for s, (c, label) in styles.items():
            e = np.array([r[f"{s}_pos_med_mm"] for r in rr], dtype=float)
            b = np.array([r[f"{s}_bound_med_mm"] for r in rr], dtype=float)
            ls = ":" if s == "multi" else "-"
            ax.plot(x, e, ls, marker="o", color=c, label=f"{label}: median error")
            ax.plot(x, b, "--", color=c, alpha=0.6, label=f"{label}: bound (CRLB)")
        ax.set_yscale("log")
        ax.set_xlabel("centre-to-centre range [m]")
        ax.set_title(f"{res}: target position error")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("median position error [mm]")
    axes[0][-1].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 ranges, 2 headings, 3 frames")
    ap.add_argument("--frames", type=int, default=6, help="frames per condition")
    ap.add_argument("--resolutions", default="QVGA,VGA")
    ap.add_argument("--backend", default="apriltag", choices=["apriltag", "aruco"])
    ap.add_argument("--seed", type=int, default=6)
    ap.add_argument("--ranges", help="comma-separated ranges [m] (default 0.25..2.0)")
    ap.add_argument("--headings", help="comma-separated headings [deg] (default 0,20,40,-45)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--before", action="store_true",
                    help="the whole-tag fit's settings before issue 20's second pass "
                         "(sub-sample spacing 0.13 cell, stop 1e-3 px, no coarse steps: the "
                         "same corners as then, tests/test_detect_speed.py), to compare")
    ap.add_argument("--out", help="also write the rows as JSON to this file")
    ap.add_argument("--plot", help="write a PNG of error and bound against range")
    ap.add_argument("--replot", nargs="+", metavar="JSON",
                    help="no rendering: print the table and plot from saved --out files")
    args = ap.parse_args(argv)
    if args.replot:
        import json

        docs = [json.loads(open(f, encoding="utf-8").read()) for f in args.replot]
        rows = [r for d in docs for r in d["rows"]]
        if args.plot:
            plot(rows, args.plot)
        print_table(rows, docs[0]["backend"], docs[0]["frames_per_condition"],
                    len(docs[0]["headings_deg"]), PoseConfig().roi.full_frame_every)
        print("machine:", docs[0]["machine"], "(from", ", ".join(args.replot) + ")")
        return 0
    from tpods_vision.rendering.renderer import RenderConfig, Renderer
    from tqdm import tqdm

    ranges = [0.25, 0.35, 0.5, 0.75, 1.0, 1.5, 2.0]
    headings = [0.0, 20.0, 40.0, -45.0]
    frames = args.frames
    if args.quick:
        ranges, headings, frames = [0.35, 0.75, 1.5], [20.0, 40.0], 3
    try:
        if args.ranges:
            ranges = [float(x) for x in args.ranges.split(",")]
        if args.headings:
            headings = [float(x) for x in args.headings.split(",")]
    except ValueError:
        print("error: --ranges / --headings: comma-separated numbers", file=sys.stderr)
        return 2
    if not all(np.isfinite(ranges + headings)) or min(ranges) <= 0 or frames < 1:
        print("error: --ranges must be finite and > 0, --headings finite, --frames >= 1",
              file=sys.stderr)
        return 2
    if args.before:
        from tpods_vision.vision.detection import refine

        refine.use_previous_fit_settings()
    cfg = PoseConfig(detector=DetectorConfig(backend=args.backend))
    all_rows = []
    render_s = 0.0
    for res in args.resolutions.split(","):
        rend = Renderer(RenderConfig(camera=CameraConfig(resolution=res)))
        records = []
        todo = list(scenes(ranges, headings, frames, args.seed))
        for group, scene, t, start in tqdm(todo, desc=f"render {res}", file=sys.stderr):
            t0 = time.perf_counter()
            out = rend.render(scene, t)
            render_s += time.perf_counter() - t0
            rec = record_from_frameset(out.frameset, 0, {"res": res, **group})
            rec["new_sequence"] = start       # each condition is its own clip
            records.append(rec)
        rows = pose_accuracy_table(records, cfg, roi_sequences=True, time_full_frame=True,
                                   progress=True)
        # the same frames with AprilTag alone (refinements off), same ROI schedule
        plain = replace(cfg, detector=replace(cfg.detector, edge_refine=False,
                                              model_refine=False))
        base = pose_accuracy_table(records, plain, roi_sequences=True, progress=True)
        for row, b in zip(rows, base, strict=True):
            row["det_pnp_ms"] = row["det_steady_ms"] + row["pnp_ms"]
            row["det_pnp_cpu_ms"] = row["det_steady_cpu_ms"] + row["pnp_cpu_ms"]
            row["apriltag_ms"] = b["det_steady_ms"]
            row["apriltag_cpu_ms"] = b["det_steady_cpu_ms"]
            row["ratio_vs_apriltag"] = row["det_steady_cpu_ms"] / max(b["det_steady_cpu_ms"],
                                                                      1e-9)
        all_rows.extend(rows)
    doc = {"machine": machine_info(), "backend": args.backend, "ranges_m": ranges,
           "fit_settings": "before" if args.before else "now",
           "headings_deg": headings, "frames_per_condition": frames, "rows": all_rows}
    if args.out:
        from tpods_vision.io import to_jsonable, write_json

        write_json(args.out, to_jsonable(doc))
    if args.plot:
        plot(all_rows, args.plot)
    if args.json:
        emit_json(doc)
        return 0
    print_table(all_rows, args.backend, frames, len(headings), cfg.roi.full_frame_every)
    print("machine:", machine_info(), f"(render time {render_s:.1f} s, not included above; "
          "the machine is shared: timings are pessimistic)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
