"""``tpods calibrate``: camera intrinsics, rig extrinsics, and what calibration buys.

``tpods calibrate intrinsics --images DIR | --simulate [--views N] --out FILE.yaml``
    ChArUco (or checkerboard) calibration with ``cv2.calibrateCameraExtended``; the
    result is OpenCV FileStorage YAML (camera_matrix, distortion_coefficients,
    image_width, image_height, rms_px, n_views, n_corners, std_*), the format
    ``[camera].calibration_file`` loads.
``tpods calibrate extrinsics --simulate | --images DIR --intrinsics FILE.yaml
[--poses FILE.jsonl] [--out FILE.json]``
    Each camera's T_b_c from a fixed board seen while the module turns on the table;
    simulated runs compare with the (mis-mounted) truth, the nominal rig and
    cv2.calibrateHandEye. Real runs read DIR/poses.jsonl (image, camera, T_w_b).
``tpods calibrate report``
    Pose error of the pose stage on the same rendered frames with the true, the
    estimated and the nominal (datasheet) calibration.
``tpods calibrate export --format ros|kalibr (--intrinsics FILE.yaml [--extrinsics
FILE.json] | --dataset DIR) [--module K] [--imu [IMU.toml]] --out PATH``
    The module's cameras for other tools: ROS camera_info YAML (one file per camera in
    the --out folder) or a Kalibr camchain (``calibration/export.py``).

Randomness: one ``numpy.random.SeedSequence(seed)`` per run, spawned into the
intrinsics, extrinsics and report parts, so each part's images do not depend on
which other parts run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from tpods_vision.config import number, validate
from tpods_vision.report import emit_json, table

_PARTS = {"intrinsics": 0, "extrinsics": 1, "report": 2}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="FILE", help="calibration TOML overriding "
                        "configs/calibration.toml ([board], [views], [intrinsics], ...)")
    common.add_argument("--seed", type=int, default=None, help="override the config's seed")
    common.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("intrinsics", parents=[common], help="camera matrix and distortion "
                       "from board images (real folder or simulated)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", metavar="DIR", help="folder of PNG/JPEG board images")
    src.add_argument("--simulate", action="store_true",
                     help="render a calibration sequence from the [true_camera] model")
    p.add_argument("--views", type=number(int, 1, 10000), default=24, metavar="N",
                   help="simulated views (default 24)")
    p.add_argument("--out", metavar="FILE.yaml", required=True,
                   help="OpenCV FileStorage YAML to write")
    p.add_argument("--save-images", metavar="DIR",
                   help="also write the simulated images as PNG (a folder --images reads)")

    p = sub.add_parser("extrinsics", parents=[common], help="each camera's T_b_c from a "
                       "fixed board seen while the module turns (simulated or real)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--simulate", action="store_true",
                     help="render the turning module looking at the fixed board")
    src.add_argument("--images", metavar="DIR", help="folder of board images taken while "
                     "the module turned, with poses.jsonl (image, camera, T_w_b per line)")
    p.add_argument("--poses", metavar="FILE.jsonl",
                   help="body poses of the images (default DIR/poses.jsonl)")
    p.add_argument("--intrinsics", metavar="FILE.yaml", help="intrinsics to use (required "
                   "with --images; default with --simulate: the true simulated camera)")
    p.add_argument("--save-images", metavar="DIR",
                   help="with --simulate: also write the images and poses.jsonl")
    p.add_argument("--mount-error-deg", type=float, default=None,
                   help="override [extrinsics].mount_error_deg")
    p.add_argument("--mount-error-mm", type=float, default=None,
                   help="override [extrinsics].mount_error_mm")
    p.add_argument("--out", metavar="FILE.json", help="write T_b_c per camera as JSON")

    p = sub.add_parser("report", parents=[common], help="pose error with true / estimated "
                       "/ nominal calibration on the same rendered frames")
    p.add_argument("--views", type=number(int, 1, 10000), default=24, metavar="N",
                   help="intrinsic calibration views (default 24)")
    p.add_argument("--frames", type=number(int, 1, 100000), default=40, metavar="N",
                   help="rendered test frames (default 40)")
    p.add_argument("--plot", metavar="FILE.png", help="error distribution plot")

    p = sub.add_parser("export", help="write a calibration for ROS (camera_info YAML per "
                       "camera) or Kalibr (camchain YAML)")
    p.add_argument("--format", required=True, choices=("ros", "kalibr"),
                   help="ros: one camera_info YAML per camera in the --out folder; kalibr: "
                   "one camchain YAML (cam0..cam3 with T_cn_cnm1)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--intrinsics", metavar="FILE.yaml", help="OpenCV YAML of tpods "
                     "calibrate intrinsics (used for every camera of the module)")
    src.add_argument("--dataset", metavar="DIR", help="a dataset: each camera's intrinsics "
                     "and T_b_c from its manifest")
    p.add_argument("--extrinsics", metavar="FILE.json", help="with --intrinsics: T_b_c per "
                   "camera from tpods calibrate extrinsics --out (default: the nominal rig)")
    p.add_argument("--module", type=number(int, 0, 15), default=0,
                   help="module whose cameras to export (default 0)")
    p.add_argument("--imu", nargs="?", const="", default=None, metavar="IMU.toml",
                   help="kalibr: also T_cam_imu from the IMU config's [mount] (default "
                   "configs/imu.toml)")
    p.add_argument("--out", required=True, metavar="PATH",
                   help="ros: output folder; kalibr: output camchain YAML file")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _rng(cfg, args, part: str) -> np.random.Generator:
    seed = cfg.seed if args.seed is None else args.seed
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[_PARTS[part]])


def _intrinsics_summary(res, truth=None) -> dict:
    k = res.intrinsics
    out = {"rms_px": res.rms_px, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
           "dist": list(k.dist), "image_width": k.width, "image_height": k.height,
           "n_views": len(res.used), "n_corners": res.n_corners, "std": res.std,
           "per_view_rms_px": res.per_view_rms,
           "dropped": [{"view": n, "reason": r} for n, r in res.dropped]}
    if truth is not None:
        for name in ("fx", "fy", "cx", "cy"):
            t = getattr(truth, name)
            out[f"{name}_true"] = t
            out[f"{name}_err"] = getattr(k, name) - t
            out[f"{name}_rel_err"] = (getattr(k, name) - t) / t
        out["dist_true"] = list(truth.dist)
    return out


def _run_intrinsics(args, cfg) -> int:
    from tpods_vision.calibration.boards import Board
    from tpods_vision.calibration.config import sensor_config
    from tpods_vision.calibration.intrinsics import calibrate_folder, calibrate_images
    from tpods_vision.calibration.simulate import simulate_sequence

    board = Board(cfg.board)
    truth = None
    if args.simulate:
        if args.views < 1:
            raise ValueError(f"--views must be >= 1, got {args.views}")
        truth = cfg.true_camera.intrinsics()
        seq = simulate_sequence(board, truth, args.views, _rng(cfg, args, "intrinsics"),
                                cfg.views, cfg.print, sensor_config(), progress=True)
        if args.save_images:
            import cv2

            from tpods_vision.io import write_bytes

            for n, img in zip(seq.names, seq.images, strict=True):
                ok, buf = cv2.imencode(".png", img)
                write_bytes(Path(args.save_images) / f"{n}.png", buf.tobytes())
        res = calibrate_images(dict(zip(seq.names, seq.images, strict=True)), board,
                               cfg.intrinsics, progress=True)
    else:
        res = calibrate_folder(args.images, board, cfg.intrinsics, progress=True)
    res.write_yaml(args.out)
    summary = _intrinsics_summary(res, truth)
    summary["out"] = str(args.out)
    if args.json:
        emit_json(summary)
        return 0
    k = res.intrinsics
    rows = []
    for name in ("fx", "fy", "cx", "cy"):
        t = getattr(truth, name) if truth else None
        rows.append([name + " [px]", getattr(k, name), res.std[name], t,
                     None if t is None else getattr(k, name) - t,
                     None if t is None else 100 * (getattr(k, name) - t) / t])
    for i, name in enumerate(("k1", "k2", "p1", "p2", "k3")):
        t = truth.dist[i] if truth else None
        rows.append([name, k.dist[i], res.std[name], t, None if t is None else k.dist[i] - t,
                     None])
    print(table(["param", "estimate", "std", "truth", "error", "error %"], rows,
                title=f"intrinsics: {len(res.used)} views, {res.n_corners} corners, "
                      f"RMS {res.rms_px:.3f} px -> {args.out}"))
    if res.dropped:
        print()
        print(table(["dropped view", "reason"], [list(d) for d in res.dropped]))
    return 0


def _run_extrinsics(args, cfg) -> int:
    from dataclasses import replace

    from tpods_vision.calibration.boards import Board
    from tpods_vision.calibration.config import sensor_config
    from tpods_vision.calibration.extrinsics import (
        estimate_extrinsics,
        load_folder,
        pose_error,
        simulate_extrinsics,
    )
    from tpods_vision.calibration.simulate import BoardImager
    from tpods_vision.io import write_json
    from tpods_vision.vision.camera import CameraIntrinsics
    from tpods_vision.vision.rig import camera_extrinsics

    ecfg = cfg.extrinsics
    if args.mount_error_deg is not None:
        ecfg = replace(ecfg, mount_error_deg=args.mount_error_deg)
    if args.mount_error_mm is not None:
        ecfg = replace(ecfg, mount_error_mm=args.mount_error_mm)
    ecfg = validate(ecfg, source="arguments")  # the overrides pass the config's checks
    board = Board(cfg.board)
    if args.images:
        if not args.intrinsics:
            raise ValueError("--images needs --intrinsics FILE.yaml (the cameras' "
                             "calibration, e.g. from 'tpods calibrate intrinsics')")
        intr = CameraIntrinsics.from_yaml(args.intrinsics)
        data = load_folder(args.images, board, args.poses, ecfg.min_corners)
    else:
        truth_intr = cfg.true_camera.intrinsics()
        intr = CameraIntrinsics.from_yaml(args.intrinsics) if args.intrinsics else truth_intr
        imager = BoardImager(board, truth_intr, cfg.print, sensor_config())
        data = simulate_extrinsics(board, truth_intr, ecfg, _rng(cfg, args, "extrinsics"),
                                   imager=imager, progress=True,
                                   keep_images=bool(args.save_images))
        if args.save_images:
            data.write_folder(args.save_images)
    res = estimate_extrinsics(data, intr, board, ecfg)
    cams = {}
    for c, e in res.cameras.items():
        he = res.handeye.get(c)
        cams[c] = {"T_b_c": e.T_b_c, "views": e.views, "rms_px": e.rms_px,
                   "std_rot_deg": e.std_rot_deg, "std_trans_mm": e.std_trans_mm}
        if data.truth_T_b_c is None:
            continue
        T_true = data.truth_T_b_c[c]
        cams[c].update({
            "T_b_c_true": T_true,
            "rot_err_deg": pose_error(e.T_b_c, T_true)[0],
            "trans_err_mm": pose_error(e.T_b_c, T_true)[1],
            "nominal_rot_err_deg": pose_error(camera_extrinsics(c), T_true)[0],
            "nominal_trans_err_mm": pose_error(camera_extrinsics(c), T_true)[1],
            "handeye_rot_err_deg": None if he is None else pose_error(he, T_true)[0],
            "handeye_trans_err_mm": None if he is None else pose_error(he, T_true)[1]})
    summary = {"rms_px": res.rms_px, "n_corners": res.n_corners, "images": data.images,
               "views": len(data.observations), "intrinsics": args.intrinsics or "true",
               "source": args.images or "simulated",
               "mount_error_deg": ecfg.mount_error_deg, "mount_error_mm": ecfg.mount_error_mm,
               "board_T_w_p": res.T_w_p, "board_T_w_p_true": data.truth_T_w_p,
               "cameras": cams}
    if args.out:
        write_json(args.out, {"convention": "T_b_c: camera pose in the module body frame, "
                              "p_b = T_b_c @ p_c [m]",
                              "cameras": {c: {"T_b_c": v["T_b_c"].tolist(),
                                              "std_rot_deg": v["std_rot_deg"].tolist(),
                                              "std_trans_mm": v["std_trans_mm"].tolist()}
                                          for c, v in cams.items()},
                              "rms_px": res.rms_px})
        summary["out"] = str(args.out)
    if args.json:
        emit_json(summary)
        return 0
    rows = [[c, v["views"], v["rms_px"], v.get("rot_err_deg"), v.get("trans_err_mm"),
             float(np.max(v["std_rot_deg"])), float(np.max(v["std_trans_mm"])),
             v.get("nominal_rot_err_deg"), v.get("nominal_trans_err_mm"),
             v.get("handeye_rot_err_deg")] for c, v in cams.items()]
    print(table(["camera", "views", "rms px", "rot err deg", "trans err mm", "max std deg",
                 "max std mm", "nominal deg", "nominal mm", "hand-eye deg"], rows,
                title=f"extrinsics: {len(data.observations)} board views of {data.images} "
                      f"images, {res.n_corners} corners, RMS {res.rms_px:.3f} px "
                      f"(mis-mount std {ecfg.mount_error_deg} deg / {ecfg.mount_error_mm} mm)"))
    return 0


def _run_report(args, cfg) -> int:
    from tpods_vision.calibration.report import calibration_report, plot_report

    rep = calibration_report(cfg, views=args.views, frames=args.frames,
                             rng_intrinsics=_rng(cfg, args, "intrinsics"),
                             rng_extrinsics=_rng(cfg, args, "extrinsics"),
                             rng_frames=_rng(cfg, args, "report"), progress=True)
    if args.plot:
        plot_report(rep, args.plot)
    if args.json:
        emit_json(rep.summary())
        return 0
    print(rep.table())
    return 0


def _run_export(args) -> int:
    from tpods_vision.calibration import export as ex
    from tpods_vision.io import check_output_dir, check_output_file

    if args.extrinsics and not args.intrinsics:
        raise ValueError("--extrinsics goes with --intrinsics (a dataset has its own T_b_c)")
    if args.imu is not None and args.format != "kalibr":
        raise ValueError("--imu is for --format kalibr (ROS camera_info has no extrinsics)")
    if args.format == "ros":
        check_output_dir(args.out, "--out")
    else:
        check_output_file(args.out, "--out")
    if args.dataset:
        cams = ex.cameras_from_dataset(args.dataset, args.module)
    else:
        cams = ex.cameras_from_files(args.intrinsics, args.extrinsics, args.module)
    if args.format == "ros":
        files = [str(p) for p in ex.write_ros(cams, args.out)]
    else:
        T_b_s = None if args.imu is None else ex.imu_mount(args.imu or None)
        files = [str(ex.write_kalibr(cams, args.out, T_b_s))] * len(cams)
    rows = [{"camera": c.name, "kalibr": f"cam{i}" if args.format == "kalibr" else None,
             "file": f, "width": c.intrinsics.width, "height": c.intrinsics.height,
             "fx": c.intrinsics.fx, "fy": c.intrinsics.fy, "cx": c.intrinsics.cx,
             "cy": c.intrinsics.cy, "dist": list(c.intrinsics.dist)}
            for i, (c, f) in enumerate(zip(cams, files, strict=True))]
    if args.json:
        emit_json({"format": args.format, "out": str(args.out), "module": args.module,
                   "source": args.dataset or args.intrinsics,
                   "extrinsics": args.extrinsics or ("dataset" if args.dataset else "nominal"),
                   "imu": args.imu is not None, "cameras": rows})
        return 0
    print(table(["camera", "as", "file", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"],
                [[r["camera"], r["kalibr"] or "camera_info", r["file"], r["fx"], r["fy"],
                  r["cx"], r["cy"], *r["dist"]] for r in rows],
                title=f"calibration export ({args.format}) of module {args.module} -> "
                      f"{args.out}"))
    return 0


def run(args: argparse.Namespace) -> int:
    from tpods_vision.calibration.config import load_calibration_config
    from tpods_vision.io import check_output_dir, check_output_file

    if args.action == "export":  # no calibration config involved
        try:
            return _run_export(args)
        except ValueError as e:
            print(f"tpods calibrate export: {e}", file=sys.stderr)
            return 2
    cfg = load_calibration_config(args.config)
    # every output location is checked before the calibration runs (not after it)
    if getattr(args, "out", None):
        check_output_file(args.out, "--out")
    if getattr(args, "plot", None):
        check_output_file(args.plot, "--plot")
    if getattr(args, "save_images", None):
        check_output_dir(args.save_images, "--save-images")
    try:
        return {"intrinsics": _run_intrinsics, "extrinsics": _run_extrinsics,
                "report": _run_report}[args.action](args, cfg)
    except ValueError as e:
        print(f"tpods calibrate {args.action}: {e}", file=sys.stderr)
        return 2
