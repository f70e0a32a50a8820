"""Calibrate the EKF's fast measurement model against the rendered pipeline (issue 7).

For a static target at each range (observer module 0 at the origin, target module 1
straight ahead of its +x camera, heading 150 deg: the +x face 30 deg from the line of
sight), render ``--frames`` frames at 10 Hz with the renderer's seeded sensor noise, run
the pose stage (AprilTag 3 + whole-rig PnP), and compare the planar (x, y, psi) errors
with the fast model of :mod:`tpods_vision.estimation.measmodel`:

* empirical std and mean (bias) of the depth / lateral / yaw error of the rendered
  measurements, the mean std the pose stage reports (its cov3), and the fast model's law;
* the mean normalised error d^2 = e^T cov3^-1 e of the raw measurements (3 if the
  reported covariance is honest);
* the EKF over the rendered sequence (one run: the "honest figure"): filtered position
  RMSE against the raw single-frame RMSE, and the mean NEES; then the mean NEES of a
  second filter with pose-bias states (prior ``--bias-mm`` / ``--bias-deg``);
* the EKF's cost per camera measurement (on time and 50 ms late, i.e. with replay) and
  per 100 Hz gyro step.

Usage::

    .venv/bin/python bench/estimate.py              # 0.5 m and 1 m, 40 frames each
    .venv/bin/python bench/estimate.py --frames 20 --ranges 0.5 0.75 1.0 --json
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from tpods_vision.estimation.ekf import EstimatorConfig, RelativeEKF
from tpods_vision.estimation.measmodel import MeasModelConfig, planar_cov
from tpods_vision.evaluation import NEES
from tpods_vision.geometry import planar_transform
from tpods_vision.model.dynamics import wrap_angle
from tpods_vision.report import emit_json, machine_info, table
from tpods_vision.report import progress as tqdm  # quiet unless stderr is a tty


def _los_errors(e: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(depth, lateral, yaw) components of planar errors e (N, 3) for a truth pose."""
    b = np.arctan2(truth[1], truth[0])
    c, s = np.cos(b), np.sin(b)
    return np.column_stack([c * e[:, 0] + s * e[:, 1], -s * e[:, 0] + c * e[:, 1], e[:, 2]])


def _ekf_over(meas, truth: np.ndarray, cfg: EstimatorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Run a fresh filter over stored measurements; pose errors and NEES after init."""
    f = RelativeEKF(cfg)
    errs, nees = [], NEES(3)
    for m in meas:
        f.predict_to(m.t, np.zeros(3))
        f.update(m)
        if f.initialised:
            ee = f.relative_pose() - truth
            ee[2] = wrap_angle(ee[2])
            errs.append(ee)
            nees.process(ee, f.relative_pose_cov())
    return np.array(errs), nees.values


def run_range(renderer, estimator, rng_m: float, frames: int, seed: int,
              bias_cfg: EstimatorConfig | None = None) -> dict:
    from tpods_vision.rendering.scene import ModuleState, SceneConfig

    yaw = np.deg2rad(150.0)
    scene = SceneConfig(seed=seed, modules=(ModuleState(0.0, 0.0, 0.0),
                                            ModuleState(rng_m, 0.0, 150.0)))
    truth = np.array([rng_m, 0.0, float(wrap_angle(yaw))])
    meas, t_render, t_pose = [], 0.0, 0.0
    # EKF over the rendered sequence (static truth, on-time, default tuning); its
    # prediction places the pose stage's detection windows, as in the closed loop
    f = RelativeEKF(EstimatorConfig())
    est_e, nees = [], NEES(3)
    for k in tqdm(range(frames), desc=f"render {rng_m:.2f} m", leave=False, file=sys.stderr):
        t = 0.1 * k
        t0 = time.perf_counter()
        fs = renderer.render(scene, t).frameset
        t1 = time.perf_counter()
        pred = {1: planar_transform(*f.relative_pose())} if f.initialised else None
        ms = [m for m in estimator.estimate(fs, 0, pred) if m.target == 1]
        t_pose += time.perf_counter() - t1
        t_render += t1 - t0
        f.predict_to(t, np.zeros(3))
        for m in ms[:1]:
            meas.append(m)
            f.update(m)
        if f.initialised:
            ee = f.relative_pose() - truth
            ee[2] = wrap_angle(ee[2])
            est_e.append(ee)
            nees.process(ee, f.relative_pose_cov())
    if not meas or not est_e:
        raise RuntimeError(f"too few detections of the target at {rng_m} m")
    z = np.array([m.best.planar for m in meas])
    C = np.array([m.best.cov3 for m in meas])
    e = z - truth
    e[:, 2] = wrap_angle(e[:, 2])
    comp = _los_errors(e, truth)
    rep = _los_errors(np.sqrt(np.array([np.diag(c) for c in C])), truth)
    law = planar_cov(truth, MeasModelConfig())
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(C), e)
    est_e = np.array(est_e)
    half = len(est_e) // 4          # leave out the first quarter (convergence)
    nees_b = math.nan
    if bias_cfg is not None:
        _, nb = _ekf_over(meas, truth, bias_cfg)
        nees_b = float(np.mean(nb[len(nb) // 4:]))
    return {
        "range_m": rng_m, "frames": frames, "measured": len(meas),
        "ekf_bias_states_nees_mean": nees_b,
        "kinds": {k: sum(m.kind == k for m in meas) for k in ("rig", "multi", "single")},
        "ekf_counters": dict(f.counters),
        "std_depth_mm": 1e3 * float(np.std(comp[:, 0])),
        "std_lateral_mm": 1e3 * float(np.std(comp[:, 1])),
        "std_yaw_deg": float(np.rad2deg(np.std(comp[:, 2]))),
        "bias_depth_mm": 1e3 * float(np.mean(comp[:, 0])),
        "bias_lateral_mm": 1e3 * float(np.mean(comp[:, 1])),
        "bias_yaw_deg": float(np.rad2deg(np.mean(comp[:, 2]))),
        "reported_depth_mm": 1e3 * float(np.mean(np.abs(rep[:, 0]))),
        "reported_lateral_mm": 1e3 * float(np.mean(np.abs(rep[:, 1]))),
        "reported_yaw_deg": float(np.rad2deg(np.mean(rep[:, 2]))),
        "law_depth_mm": 1e3 * float(np.sqrt(law[0, 0])),
        "law_lateral_mm": 1e3 * float(np.sqrt(law[1, 1])),
        "law_yaw_deg": float(np.rad2deg(np.sqrt(law[2, 2]))),
        "raw_d2_mean": float(np.mean(d2)),
        "raw_rmse_pos_mm": 1e3 * float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))),
        "ekf_rmse_pos_mm": 1e3 * float(np.sqrt(np.mean(np.sum(est_e[half:, :2] ** 2, 1)))),
        "ekf_nees_mean": float(np.mean(nees.values[half:])),
        "render_ms": 1e3 * t_render / frames, "pose_ms": 1e3 * t_pose / frames,
    }


def ekf_timing(n: int = 300) -> dict:
    """Microseconds per camera measurement of the EKF (predict to arrival + update),
    on time and 50 ms late (replay), and per 100 Hz gyro step, with the fast model."""
    from tpods_vision.estimation.measmodel import generate

    truth = np.tile([0.7, 0.0, np.deg2rad(150)], (1, n, 1))
    t = np.arange(n) * 0.1
    b = generate(truth, t, MeasModelConfig(latency_s=0.0, latency_jitter_s=0.0),
                 [np.random.default_rng(0)])
    ms = [b.measurement(0, k) for k in range(n)]
    out = {}
    for label, late in (("on_time_us", 0.0), ("late_50ms_us", 0.05)):
        f = RelativeEKF(EstimatorConfig())
        t0 = time.perf_counter()
        for k in range(n):
            f.predict_to(t[k] + late, np.zeros(3))
            f.update(ms[k])
        out[label] = 1e6 * (time.perf_counter() - t0) / n
    f = RelativeEKF(EstimatorConfig(gyro_enabled=True))
    f.predict_to(0.0)
    f.update(ms[0])
    f.update(ms[1])
    t0 = time.perf_counter()
    for j in range(1000):
        f.predict_to(0.1 + 0.01 * j, np.zeros(3))
        f.update_gyro(0.1 + 0.01 * j, 0.0)
    out["gyro_step_us"] = 1e6 * (time.perf_counter() - t0) / 1000
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--ranges", type=float, nargs="+", default=[0.5, 1.0])
    ap.add_argument("--seed", type=int, default=17)
    ap.add_argument("--bias-mm", type=float, default=1.0, help="prior std of the EKF's "
                    "pose-bias states for the second filter run [mm]")
    ap.add_argument("--bias-deg", type=float, default=1.0, help="same for yaw [deg]")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from tpods_vision.rendering.renderer import RenderConfig, Renderer

    from tpods_vision.vision.pose import PoseEstimator, build_tag_map, load_pose_config

    renderer = Renderer(RenderConfig())
    estimator = PoseEstimator(load_pose_config(), build_tag_map(2))
    bias_cfg = EstimatorConfig(pose_bias_std_m=args.bias_mm * 1e-3,
                               pose_bias_std_rad=float(np.deg2rad(args.bias_deg)))
    rows = [run_range(renderer, estimator, r, args.frames, args.seed, bias_cfg)
            for r in args.ranges]
    info = machine_info()
    timing = ekf_timing()
    if args.json:
        emit_json({"machine": info, "rows": rows, "ekf_timing": timing})
        return 0
    print("machine:", ", ".join(f"{k}={v}" for k, v in info.items()))
    print("(timings on a shared, loaded 2-core machine: pessimistic)")
    print(table(["range m", "n", "kinds r/m/s", "depth std/bias/rep/law mm",
                 "lat std/bias/rep/law mm",
                 "yaw std/bias/rep/law deg", "raw d2", "raw mm", "EKF mm", "EKF NEES",
                 f"NEES, bias states {args.bias_mm:g} mm/{args.bias_deg:g} deg",
                 "render ms", "pose ms"],
                [[r["range_m"], r["measured"], "/".join(str(v) for v in r["kinds"].values()),
                  "/".join(f"{r[k]:.3f}" for k in ("std_depth_mm", "bias_depth_mm",
                                                   "reported_depth_mm", "law_depth_mm")),
                  "/".join(f"{r[k]:.3f}" for k in ("std_lateral_mm", "bias_lateral_mm",
                                                   "reported_lateral_mm", "law_lateral_mm")),
                  "/".join(f"{r[k]:.3f}" for k in ("std_yaw_deg", "bias_yaw_deg",
                                                   "reported_yaw_deg", "law_yaw_deg")),
                  r["raw_d2_mean"], r["raw_rmse_pos_mm"], r["ekf_rmse_pos_mm"],
                  r["ekf_nees_mean"], r["ekf_bias_states_nees_mean"], r["render_ms"],
                  r["pose_ms"]] for r in rows],
                title="Rendered pipeline vs fast measurement model; EKF on rendered frames"))
    print(table(["EKF per camera measurement, on time [us]", "50 ms late (replay) [us]",
                 "per gyro step (predict + update) [us]"],
                [[timing["on_time_us"], timing["late_50ms_us"], timing["gyro_step_us"]]]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
