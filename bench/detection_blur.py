"""Corner refinement under optical blur and occlusion: range bias per metre and corner
errors of each refinement, on independent images and on rendered ones.

Rows: PSF sigma 0, 0.7, 1.5 px x refinement

* apriltag   - pupil-apriltags corners (-0.5 px shift), no refinement
* edge fit   - + ``refine_corners`` (``model_refine = false``)
* model fit  - + ``fit_tag_model`` (the default: fixed blur planes, white surround; the
  auto mode off where ``DetectorConfig`` has it)
* psf fit    - + ``fit_tag_psf`` (``model_psf = true``: estimated PSF and surround)
* auto fit   - the model fit, and the psf fit instead on the tags the blur test finds
  blurred beyond ``psf.BLUR_SWITCH_PX`` (``psf.refine_auto`` on AprilTag's corners:
  what the detector's direct path does with the auto mode; "switched" counts them)

Whose fit: the default ``DetectorConfig()`` (the ideal profile's central ``[pose]``
detector) is "model fit"; the openmv-h7 profile runs no whole-tag fit on the camera
(``vision.sensing.onboard.onboard_detector_config``): its message (a) sends the
"apriltag" corners rounded to integers, its message (c) (``corners-subpix`` with
``edge_refine``) the "edge fit" corners; "psf fit" is the blur-aware option, shipped
off.

Images: "independent" = :mod:`tpods_vision.testing.blurred_tags` (cv2 warp + GaussianBlur,
undistorted QVGA, 1 DN noise; tag 56 mm at 0.3 / 0.5 / 0.8 m, yaw 0 / 30 / 50 deg, random
offsets); "rendered" = ``Renderer`` with ``RenderConfig.optics.psf_sigma_px`` (distorted
QVGA, all sensor effects; the target 0.25-0.8 m ahead, turned up to +-35 deg). Range bias
= mean over detections of (IPPE range from the corners - IPPE range from the true corners)
/ true range [mm/m], with its standard error; corner error = RMS distance to the true
corners [px]. The occlusion rows cut one corner off the tag (15 % / 25 % of the sides)
and count how each refinement ends: corner error of the hidden corner, and for the PSF
fit how many came back (kept within 0.2 px) or were dropped.

The default 400 rendered scenes per sigma give a standard error of the range bias below
0.2 mm/m for every row at sigma 0.7 and 1.5 (psf and auto fit 0.024-0.026, edge fit
0.07-0.10, model fit 0.10-0.17; fewer tags are found at sigma 1.5); ``--quick`` (12
scenes) is a smoke run whose rendered rows are not figures. Cost ~3 min CPU.
Measured (400 scenes, load 22): auto fit -0.128 +- 0.026 mm/m at sigma 0.7 (362/362
tags PSF-fitted), -0.176 +- 0.024 at 1.5 (257/257), -0.204 +- 0.030 sharp (4 of 499
PSF-fitted: steep side faces the renderer's texture filter blurs, psf.py "Blur test");
model fit +2.144 +- 0.100, +5.461 +- 0.168, -0.200 +- 0.030.

Usage::

    .venv/bin/python bench/detection_blur.py [--quick] [--scenes N] [--json]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import cv2
import numpy as np

from tpods_vision.report import emit_json, machine_info, table
from tpods_vision.testing.blurred_tags import (
    blurred_tag_image,
    corner_occluder,
    tag_pose,
    true_corners,
)
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.detection import DetectorConfig, make_detector
from tpods_vision.vision.detection.psf import refine_auto
from tpods_vision.vision.detection.records import as_gray
from tpods_vision.vision.rig import tag_corners_g

EDGE = 0.056
TAG = 3


class AutoDetector:
    """The auto mode on one detector: AprilTag's corners (no refinement), then
    ``psf.refine_auto`` per tag with the default ``DetectorConfig`` (the detector's
    direct path with the auto mode on, for tags up to ``model_max_side_px``)."""

    def __init__(self) -> None:
        self.cfg = DetectorConfig(**_MODEL_ONLY)
        self.raw = make_detector(DetectorConfig(edge_refine=False, model_refine=False))

    def detect(self, image: np.ndarray, intrinsics=None) -> list:
        gray = as_gray(image)
        found = self.raw.detect(image, intrinsics=intrinsics)
        return [x for x in (refine_auto(gray, d, intrinsics, self.cfg) for d in found)
                if x is not None]


#: the model fit alone: the auto mode off where DetectorConfig has it (model_auto)
_MODEL_ONLY = {"model_auto": False} if "model_auto" in DetectorConfig.__dataclass_fields__ \
    else {}
METHODS = {"apriltag": DetectorConfig(edge_refine=False, model_refine=False),
           "edge fit": DetectorConfig(model_refine=False),
           "model fit": DetectorConfig(**_MODEL_ONLY),
           "psf fit": DetectorConfig(model_psf=True),
           "auto fit": None}


def _detector(cfg: DetectorConfig | None):
    return AutoDetector() if cfg is None else make_detector(cfg)


def _range(c: np.ndarray, intr) -> float:
    _, _, tv = cv2.solvePnP(tag_corners_g(EDGE), c.reshape(-1, 1, 2), intr.K, intr.D,
                            flags=cv2.SOLVEPNP_IPPE_SQUARE)
    return float(np.linalg.norm(tv))


def independent(sigmas, reps: int) -> list[dict]:
    intr = openmv_h7("QVGA", distorted=False)
    dets = {k: _detector(v) for k, v in METHODS.items()}
    rows = []
    for sig in sigmas:
        rng = np.random.default_rng(0)
        acc = {k: ([], [], 0.0) for k in dets}
        cpu = dict.fromkeys(dets, 0.0)
        switched = dict.fromkeys(dets, 0)
        n_img = 0
        for r in (0.3, 0.5, 0.8):
            for yaw in (0, 30, 50):
                for k in range(reps):
                    T = tag_pose(r, yaw, *rng.uniform(-0.25, 0.25, 2))
                    img = blurred_tag_image(intr, TAG, EDGE, T, sig, seed=k)
                    tc = true_corners(intr, EDGE, T)
                    r0 = _range(tc, intr)
                    n_img += 1
                    for name, det in dets.items():
                        t0, c0 = time.perf_counter(), time.process_time()
                        ds = [d for d in det.detect(img) if d.tag_id == TAG]
                        e, c_err, tt = acc[name]
                        tt += time.perf_counter() - t0
                        cpu[name] += time.process_time() - c0
                        switched[name] += sum(d.fit is not None for d in ds)
                        if ds:
                            c = ds[0].corners_px
                            e.append((_range(c, intr) - r0) / r0 * 1000.0)
                            c_err.append(np.sqrt(np.mean(np.sum((c - tc) ** 2, axis=1))))
                        acc[name] = (e, c_err, tt)
        for name, (e, c_err, tt) in acc.items():
            rows.append(_row("independent", sig, name, e, c_err, n_img, tt, cpu[name],
                             switched[name]))
    return rows


def rendered(sigmas, scenes: int) -> list[dict]:
    from tpods_vision.rendering.renderer import RenderConfig, Renderer
    from tpods_vision.rendering.scene import ModuleState, SceneConfig

    from tpods_vision.vision.optics import OpticsConfig

    dets = {k: _detector(v) for k, v in METHODS.items()}
    rows = []
    for sig in sigmas:
        r = Renderer(replace(RenderConfig.load(), optics=OpticsConfig(psf_sigma_px=sig)))
        intr = r.intrinsics
        rng = np.random.default_rng(0)
        acc = {k: ([], [], 0.0) for k in dets}
        cpu = dict.fromkeys(dets, 0.0)
        switched = dict.fromkeys(dets, 0)
        by_range = {k: {} for k in dets}
        sides = {k: {} for k in dets}
        n_tags = 0
        for i in range(scenes):
            d = rng.choice([0.25, 0.35, 0.45, 0.6] if sig > 1 else [0.3, 0.45, 0.6, 0.8])
            sc = SceneConfig(seed=i, modules=(ModuleState(0, 0, 0), ModuleState(
                d + 0.1, rng.uniform(-0.06, 0.06), 180 + rng.uniform(-35, 35))))
            out = r.render(sc, 0.1 * i)
            img = out.images["m0/+x"]
            cam = next(c for c in out.truth["cameras"] if c["name"] == "m0/+x")
            truth = {t["id"]: np.asarray(t["corners_px"]) for t in cam["tags"]
                     if t["visible"] and t["module"] == 1}
            n_tags += len(truth)
            for name, det in dets.items():
                t0, c0 = time.perf_counter(), time.process_time()
                got = det.detect(img, intrinsics=intr)
                found = {x.tag_id: x.corners_px for x in got}
                e, c_err, tt = acc[name]
                tt += time.perf_counter() - t0
                cpu[name] += time.process_time() - c0
                switched[name] += sum(x.fit is not None for x in got)
                for tid, tc in truth.items():
                    if tid in found:
                        r0 = _range(tc, intr)
                        e.append((_range(found[tid], intr) - r0) / r0 * 1000.0)
                        c_err.append(np.sqrt(np.mean(np.sum((found[tid] - tc) ** 2, axis=1))))
                        by_range[name].setdefault(float(d), []).append(e[-1])
                        sides[name].setdefault(float(d), []).append(
                            edge_offsets(found[tid], tc))
                acc[name] = (e, c_err, tt)
        for name, (e, c_err, tt) in acc.items():
            row = _row("rendered", sig, name, e, c_err, n_tags, tt, cpu[name],
                       switched[name])
            # range bias per target distance [m]: (mean, standard error, n)
            row["bias_by_range"] = {
                f"{k:g}": (float(np.mean(v)), float(np.std(v) / np.sqrt(len(v)))
                           if len(v) > 1 else float("nan"), len(v))
                for k, v in sorted(by_range[name].items())}
            # mean outward offset of each side of the black square [px] (top, right,
            # bottom, left in the image) per target distance
            row["edge_offsets_by_range"] = {
                f"{k:g}": [float(x) for x in np.mean(v, axis=0)]
                for k, v in sorted(sides[name].items())}
            rows.append(row)
    return rows


def edge_offsets(c: np.ndarray, tc: np.ndarray) -> np.ndarray:
    """Outward offset [px] of each side of the detected black square ``c`` (4, 2) from
    the true one ``tc``, for the sides TL-TR, TR-BR, BR-BL, BL-TL (top, right, bottom,
    left of an upright tag): the mean of its two corners' errors along the true side's
    outward normal. All four positive: the tag looks bigger (range short)."""
    cen = tc.mean(axis=0)
    out = np.empty(4)
    for i in range(4):
        a, b = tc[i], tc[(i + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([d[1], -d[0]])
        if n @ (0.5 * (a + b) - cen) < 0:
            n = -n
        out[i] = 0.5 * ((c[i] - a) + (c[(i + 1) % 4] - b)) @ n
    return out


def _row(images, sig, name, e, c_err, n, tt, cpu, switched) -> dict:
    """One row: ``n`` tags (images), ``e`` range errors [mm/m] and ``c_err`` corner RMS
    [px] of the detected ones, ``tt`` wall and ``cpu`` CPU seconds of the detector,
    ``switched`` detections that carry a PSF fit."""
    e = np.asarray(e)
    return {"images": images, "sigma_px": sig, "method": name, "n": int(n),
            "detected": int(len(e)), "psf_fitted": int(switched),
            "cpu_ms_per_tag": 1e3 * cpu / max(n, 1),
            "range_bias_mm_per_m": float(e.mean()) if len(e) else float("nan"),
            "range_bias_se": float(e.std() / np.sqrt(len(e))) if len(e) > 1 else float("nan"),
            "corner_rms_px": float(np.sqrt(np.mean(np.square(c_err)))) if c_err else float("nan"),
            "ms_per_image": 1e3 * tt / max(n, 1)}


def occlusion(sigmas, reps: int) -> list[dict]:
    intr = openmv_h7("QVGA", distorted=False)
    keep = {**METHODS, "psf fit": DetectorConfig(model_psf=True, occluded="keep")}
    dets = {k: _detector(v) for k, v in keep.items()}
    rows = []
    for sig in sigmas:
        for frac in (0.15, 0.25):
            rng = np.random.default_rng(7)
            res = {k: [] for k in dets}
            n = 0
            for k in range(reps):
                T = tag_pose(rng.choice([0.3, 0.5]), rng.uniform(-40, 40),
                             *rng.uniform(-0.2, 0.2, 2))
                tc = true_corners(intr, EDGE, T)
                j = k % 4
                img = blurred_tag_image(intr, TAG, EDGE, T, sig, seed=k,
                                        occluder=corner_occluder(tc, j, frac))
                n += 1
                for name, det in dets.items():
                    ds = [d for d in det.detect(img) if d.tag_id == TAG]
                    res[name].append(float(np.max(np.linalg.norm(ds[0].corners_px - tc,
                                                                  axis=1)))
                                     if ds else None)
            for name, errs in res.items():
                got = [e for e in errs if e is not None]
                rows.append({"sigma_px": sig, "cut": frac, "method": name, "n": n,
                             "returned": len(got),
                             "max_corner_err_px": max(got) if got else float("nan"),
                             "median_corner_err_px": float(np.median(got)) if got
                             else float("nan"),
                             "within_0.2px": int(sum(e < 0.2 for e in got))})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer images per row")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--scenes", type=int, default=None,
                    help="rendered scenes per sigma (default 400, --quick 12); 400 gave "
                         "standard errors of 0.023-0.026 mm/m (psf fit), 0.06-0.10 (edge "
                         "fit), 0.03-0.17 (model fit), 0.024-0.030 (auto fit) on the "
                         "range bias")
    args = ap.parse_args(argv)
    if args.scenes is not None and args.scenes < 1:
        print("bench/detection_blur.py: --scenes must be >= 1", file=sys.stderr)
        return 2
    sigmas = (0.0, 0.7, 1.5)
    n_sc = args.scenes or (12 if args.quick else 400)
    rows = independent(sigmas, 1 if args.quick else 3) + rendered(sigmas, n_sc)
    occ = occlusion(sigmas, 4 if args.quick else 8)
    if args.json:
        emit_json({"machine": machine_info(), "rows": rows, "occlusion": occ})
        return 0
    print(table(["images", "sigma px", "method", "found/n", "psf-fitted", "range bias mm/m",
                 "+-se", "corner rms px", "ms/img", "CPU ms/tag"],
                [[r["images"], r["sigma_px"], r["method"], f"{r['detected']}/{r['n']}",
                  r["psf_fitted"], r["range_bias_mm_per_m"], r["range_bias_se"],
                  r["corner_rms_px"], r["ms_per_image"], r["cpu_ms_per_tag"]] for r in rows],
                title="bench/detection_blur.py: range bias and corner error under lens blur",
                digits=3))
    print()
    print(table(["sigma px", "cut", "method", "returned/n", "within 0.2 px", "max err px",
                 "median err px"],
                [[o["sigma_px"], o["cut"], o["method"], f"{o['returned']}/{o['n']}",
                  o["within_0.2px"], o["max_corner_err_px"], o["median_corner_err_px"]]
                 for o in occ],
                title="one corner occluded (largest corner error of what each returns; "
                      "psf fit with occluded = keep)", digits=3))
    print()
    print("rendered: range bias by target distance, mm/m (+-se, n)")
    for r in rows:
        if "bias_by_range" in r:
            print(f"  sigma {r['sigma_px']:g} {r['method']:<10s} " + "  ".join(
                f"{k} m: {m:+.2f} +-{se:.2f} ({n})" for k, (m, se, n) in
                r["bias_by_range"].items()))
    print()
    print("rendered: mean outward offset of the black square's sides, px (top right bottom "
          "left; the table fixes every tag's height, so the vertical sub-pixel phase of the "
          "top and bottom edges is the same in every scene and a phase-dependent error does "
          "not average out there)")
    for r in rows:
        if "edge_offsets_by_range" in r:
            print(f"  sigma {r['sigma_px']:g} {r['method']:<10s} " + "  ".join(
                f"{k} m: " + " ".join(f"{x:+.3f}" for x in v)
                for k, v in r["edge_offsets_by_range"].items()))
    print("machine: " + ", ".join(f"{k}={v}" for k, v in machine_info().items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
