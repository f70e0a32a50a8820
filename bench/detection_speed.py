"""Detection speed before and after the compiled whole-tag fit, in one run (issue 20).

"before" is the detection as it was: the NumPy / cv2.remap whole-tag fit
(``refine._FAST_MODEL = False``, the same bits as before, stop at 1e-4 px) started
from the edge fit's corners (``model_start = "edge"``); "previous" the compiled fit
from AprilTag's corners with the settings before the second speed pass
(``refine.use_previous_fit_settings``: sub-sample spacing 0.13 cell, stop 1e-3 px, no
coarse steps); "now" is the default (spacing 0.2 cell, stop 1e-3 px, coarse steps,
compiled gathering); "apriltag" is pupil-apriltags alone (refinements off). All run
alternately on the same frames, so the machine's load hits them alike; times are
process CPU time and wall time per call.

Frames: QVGA, the observer's +x camera, the target at 0.5 m (headings 0 / 20 deg: one
tag, 45 deg: two tags), small per-frame motion; detection in search windows around the
true corners (the ROI tracker's steady state). ``--closed-loop S`` also runs the
static-0.5m vision loop (8 QVGA cameras, sequential) for S simulated seconds with the
detection before and now, alternating ``--repeat`` times, and prints the detect stage
per 0.1 s step and the ratio per pair.

Usage::

    .venv/bin/python bench/detection_speed.py [--reps 3] [--closed-loop 3 [--repeat 2]]
        [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import sys
import time

import numpy as np

import tpods_vision.vision.detection.refine as refine
from tpods_vision.report import emit_json, machine_info, table
from tpods_vision.vision.detection import DetectorConfig, make_detector
from tpods_vision.vision.detection.records import RoiConfig
from tpods_vision.vision.detection.roi import corners_box


def frames():
    """(image, {tag id: true corners}, intrinsics) of 18 rendered QVGA frames at 0.5 m."""
    from tpods_vision.rendering.renderer import RenderConfig, Renderer
    from tpods_vision.rendering.scene import ModuleState, SceneConfig

    from tpods_vision.vision.camera import CameraConfig

    rend = Renderer(RenderConfig(camera=CameraConfig(resolution="QVGA")))
    out = []
    for h in (0.0, 20.0, 45.0):
        for k in range(6):
            sc = SceneConfig(seed=6, modules=(ModuleState(0, 0, 0), ModuleState(
                0.5 + 0.002 * k, 0.001 * k, 180 + h + 0.3 * k)))
            o = rend.render(sc, 0.1 * k)
            cam = next(c for c in o.truth["cameras"] if c["name"] == "m0/+x")
            truth = {t["id"]: np.asarray(t["corners_px"]) for t in cam["tags"]
                     if t["visible"] and t["module"] == 1}
            out.append((o.images["m0/+x"], truth))
    return out, rend.intrinsics


class _Before:
    """Context: the detection as it was (reference fit path, edge-fit start)."""

    def __init__(self, on: bool):
        self.on = on

    def __enter__(self):
        self.fast = refine._FAST_MODEL
        self.defaults = DetectorConfig.__init__.__defaults__
        self.settings = (refine.MODEL_SPACING_CELLS, refine.MODEL_TOL_PX,
                         refine.MODEL_COARSE_STEPS)
        if self.on:
            refine._FAST_MODEL = False
            refine.use_previous_fit_settings()
            names = list(inspect.signature(DetectorConfig).parameters)
            d = list(self.defaults)
            d[names.index("model_start") - (len(names) - len(d))] = "edge"
            DetectorConfig.__init__.__defaults__ = tuple(d)
        return self

    def __exit__(self, *exc):
        refine._FAST_MODEL = self.fast
        DetectorConfig.__init__.__defaults__ = self.defaults
        (refine.MODEL_SPACING_CELLS, refine.MODEL_TOL_PX,
         refine.MODEL_COARSE_STEPS) = self.settings


def per_frame(reps: int) -> dict:
    """ROI detection per frame and whole-tag fit per tag: before / now / apriltag."""
    fr, intr = frames()
    with _Before(True):
        before = make_detector(DetectorConfig())
    dets = {"before": before, "previous": make_detector(DetectorConfig()),
            "now": make_detector(DetectorConfig()),
            "apriltag": make_detector(DetectorConfig(edge_refine=False, model_refine=False))}
    now_settings = (refine.MODEL_SPACING_CELLS, refine.MODEL_TOL_PX,
                    refine.MODEL_COARSE_STEPS)
    rc = RoiConfig()
    dets["now"].detect(fr[0][0], intrinsics=intr)          # load / compile the kernels
    cpu = {k: [] for k in dets}
    wall = {k: [] for k in dets}
    sq = {k: [] for k in dets}
    for rep in range(reps):
        for img, truth in fr:
            boxes = [corners_box(c, rc) for c in truth.values()]
            for name, det in dets.items():
                refine._FAST_MODEL = name != "before"
                if name in ("before", "previous"):
                    refine.use_previous_fit_settings()
                else:
                    (refine.MODEL_SPACING_CELLS, refine.MODEL_TOL_PX,
                     refine.MODEL_COARSE_STEPS) = now_settings
                c0, w0 = time.process_time(), time.perf_counter()
                ds = det.detect(img, intrinsics=intr, rois=boxes)
                cpu[name].append(time.process_time() - c0)
                wall[name].append(time.perf_counter() - w0)
                if rep == 0:
                    sq[name] += [float(np.sum((d.corners_px - truth[d.tag_id]) ** 2)) / 4
                                 for d in ds if d.tag_id in truth]
    refine._FAST_MODEL = True
    refine.MODEL_SPACING_CELLS, refine.MODEL_TOL_PX, refine.MODEL_COARSE_STEPS = now_settings
    n_tags = sum(len(t) for _, t in fr) / len(fr)
    return {name: {"cpu_ms": 1e3 * float(np.mean(cpu[name])),
                   "wall_ms": 1e3 * float(np.median(wall[name])),
                   "corner_rms_px": float(np.sqrt(np.mean(sq[name]))),
                   "tags_per_frame": n_tags} for name in dets}


def closed_loop(duration: float, repeat: int) -> dict:
    """Detect stage of the static-0.5m vision loop, before and now, alternating."""
    from tpods_vision.closedloop.assemble import execute, resolve_scenario

    res = {"before": [], "now": []}
    for _ in range(repeat):
        for name in ("before", "now"):
            with _Before(name == "before"):
                sc = resolve_scenario("static-0.5m")
                sc = dataclasses.replace(sc, duration_s=duration, sensing=dataclasses.replace(
                    sc.sensing, mode="vision"))
                o = execute(sc, None, progress=False, pipeline=False)
            res[name].append(float(o.summary["ms_per_step"]["detect"]))
    return {"detect_ms_per_step": res,
            "ratio_per_pair": [b / n for b, n in zip(res["before"], res["now"], strict=True)]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3, help="passes over the 18 frames")
    ap.add_argument("--closed-loop", type=float, default=0.0, metavar="S",
                    help="also the closed-loop detect stage over S simulated seconds")
    ap.add_argument("--repeat", type=int, default=2, help="closed-loop (before, now) pairs")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.reps < 1 or args.repeat < 1 or not (np.isfinite(args.closed_loop)
                                                 and args.closed_loop >= 0):
        print("bench/detection_speed.py: --reps and --repeat must be >= 1, --closed-loop a "
              "finite number >= 0", file=sys.stderr)
        return 2
    out = {"machine": machine_info(), "per_frame": per_frame(args.reps)}
    if args.closed_loop > 0:
        out["closed_loop"] = closed_loop(args.closed_loop, args.repeat)
    if args.json:
        emit_json(out)
        return 0
    pf = out["per_frame"]
    ap_cpu = pf["apriltag"]["cpu_ms"]
    print(table(["detection", "CPU ms/frame", "wall ms/frame", "x apriltag (CPU)",
                 "corner rms px"],
                [[k, v["cpu_ms"], v["wall_ms"], v["cpu_ms"] / ap_cpu, v["corner_rms_px"]]
                 for k, v in pf.items()],
                title=f"ROI detection, QVGA at 0.5 m ({pf['now']['tags_per_frame']:.2f} tags "
                      f"a frame), speed-up now vs before: "
                      f"{pf['before']['cpu_ms'] / pf['now']['cpu_ms']:.1f}x, now vs previous: "
                      f"{pf['previous']['cpu_ms'] / pf['now']['cpu_ms']:.2f}x (CPU)", digits=4))
    if "closed_loop" in out:
        cl = out["closed_loop"]
        print("closed loop detect ms per step, before: "
              + ", ".join(f"{x:.1f}" for x in cl["detect_ms_per_step"]["before"])
              + "; now: " + ", ".join(f"{x:.1f}" for x in cl["detect_ms_per_step"]["now"])
              + "; ratio per pair: " + ", ".join(f"{x:.2f}" for x in cl["ratio_per_pair"]))
    print("machine: " + ", ".join(f"{k}={v}" for k, v in out["machine"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
