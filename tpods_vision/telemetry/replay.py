"""Offline estimation from a recording: the same EKF on the recorded measurements.

A module's messages are taken in sequence-number order (the order the module sent
them, whatever the network did; duplicates dropped): every MEASUREMENT is given to
``RelativeEKF.update``, every GYRO sample to ``RelativeEKF.update_gyro`` and every
THRUST's known-thrust input to ``RelativeEKF.predict_thrust`` at its capture time,
exactly the calls the closed loop made live (tpods_vision.closedloop.runner: deliver,
then control; the gyro in the advance hook). With the same
estimator configuration (the scenario's, ``--scenario``), the replayed estimate equals
the live one bit for bit - as long as no MEASUREMENT or THRUST message was lost
(``lost`` in the summary says how many sequence numbers were missing).

The output is a run directory like ``tpods run``'s (run.json, log.parquet, TUM files),
readable by ``tpods view``; ``log.parquet`` also holds the live estimate the module sent
(``live_est_*``) and ``run.json``'s summary the largest replay-live difference.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tpods_vision.config import InputError
from tpods_vision.telemetry import protocol as P
from tpods_vision.telemetry.recording import read_messages

REL = ("px", "py", "psi", "vx", "vy", "r_o", "r_t")


class ReplayError(InputError):
    """A recording that cannot be replayed (one-line reason)."""


@dataclass
class ReplayResult:
    """Replayed log rows (one per THRUST message), the counts, the chosen module."""

    module: int
    rows: list[dict] = field(default_factory=list)
    counts: dict = field(default_factory=dict)


def module_messages(folder: str | Path, module: int | None) -> tuple[int, list[P.Message]]:
    """The chosen module's valid messages in sequence order, duplicates dropped."""
    by_mod: dict[int, dict[int, P.Message]] = {}
    for _, m in read_messages(folder):
        by_mod.setdefault(m.header.module, {}).setdefault(m.header.seq, m)
    if not by_mod:
        raise ReplayError(f"{folder}: the recording holds no valid message")
    with_meas = sorted(k for k, ms in by_mod.items()
                       if any(m.header.type == P.MsgType.THRUST for m in ms.values()))
    if module is None:
        if len(with_meas) != 1:
            raise ReplayError(f"{folder}: modules {with_meas} sent estimator inputs; choose "
                              "one with --module")
        module = with_meas[0]
    if module not in by_mod:
        raise ReplayError(f"--module {module}: not in the recording (modules "
                          f"{sorted(by_mod)})")
    msgs = by_mod[module]
    return module, [msgs[s] for s in sorted(msgs)]


def to_pose_measurement(m: P.Message):
    """A MEASUREMENT message as the PoseMeasurement the EKF reads (planar part only;
    T_o_t and cov6 are placeholders the EKF does not use)."""
    from tpods_vision.vision.measurement import PoseCandidate, PoseMeasurement

    p = m.payload
    cands = tuple(PoseCandidate(T_o_t=np.eye(4), cov6=np.eye(6),
                                planar=np.array(c.planar, dtype=np.float64),
                                cov3=np.array(c.cov3, dtype=np.float64).reshape(3, 3),
                                reproj_rms_px=c.reproj_rms_px) for c in p.candidates)
    return PoseMeasurement(t=m.header.t_capture, target=p.target, kind=p.kind,
                           candidates=cands, n_tags=p.n_tags, cameras=())


def replay(folder: str | Path, ekf, module: int | None = None) -> ReplayResult:
    """Run ``ekf`` (a fresh RelativeEKF) over a recording's inputs of one module."""
    module, msgs = module_messages(folder, module)
    res = ReplayResult(module)
    lo, hi = msgs[0].header.seq, msgs[-1].header.seq
    counts = {"messages": len(msgs), "lost": (hi - lo + 1) - len(msgs), "measurements": 0,
              "accepted": 0, "gated": 0, "steps": 0, "gyro": 0}
    nis = np.nan
    row: dict | None = None
    for m in msgs:
        p, t = m.payload, m.header.t_capture
        if isinstance(p, P.Measurement):
            r = ekf.update(to_pose_measurement(m))
            counts["measurements"] += 1
            if r.accepted:
                counts["accepted"] += 1
                if np.isfinite(r.nis):
                    nis = float(r.nis)
            elif str(getattr(r.reason, "value", r.reason)) == "gated":
                counts["gated"] += 1
        elif isinstance(p, P.Gyro):
            if not getattr(ekf.cfg, "gyro_enabled", False):
                raise ReplayError(f"{folder}: the recording has gyro samples but the "
                                  "scenario's filter has no gyro state (--scenario)")
            ekf.update_gyro(t, p.rate)
            counts["gyro"] += 1
        elif isinstance(p, P.Thrust):
            known = np.array(p.known, dtype=np.float64)
            if np.all(np.isfinite(known)) or ekf.initialised:
                ekf.predict_thrust(t, known)
            # else: a controller step before the sender tapped its known input (before
            # its first measurement: the filter had no state for the input to move)
            x = np.asarray(ekf.x, dtype=float)[:7] if ekf.initialised else np.full(7, np.nan)
            Pm = np.asarray(ekf.P, dtype=float)[:7, :7]
            row = {"t": t}
            for j, s in enumerate(REL):
                row[f"est_{s}"] = float(x[j])
                row[f"var_{s}"] = float(Pm[j, j])
            row["cov_px_py"], row["cov_px_psi"] = float(Pm[0, 1]), float(Pm[0, 2])
            row["cov_py_psi"] = float(Pm[1, 2])
            row["nis"] = nis
            for j in range(len(p.cmd)):
                row[f"cmd_T{j + 1}"] = p.cmd[j]
                row[f"thrust_T{j + 1}"] = p.mean[j]
                row[f"valve_frac_T{j + 1}"] = p.valve_frac[j]
            res.rows.append(row)
            counts["steps"] += 1
        elif row is not None and isinstance(p, P.State) and t == row["t"]:
            for j, s in enumerate(REL):
                row[f"live_est_{s}"] = p.x[j]
                row[f"live_var_{s}"] = p.var[j]
        elif row is not None and isinstance(p, P.Truth) and t == row["t"]:
            for j, s in enumerate(REL):
                row[f"true_{s}"] = p.x[j]
            for who, pose in (("chaser", p.observer_pose), ("target", p.target_pose)):
                for j, s in enumerate(("x", "y", "psi")):
                    row[f"{who}_{s}"] = pose[j]
    if not res.rows:
        raise ReplayError(f"{folder}: module {module} sent no THRUST message (no estimator "
                          "input to replay)")
    res.counts = counts
    return res


def _tum(t, x, y, yaw) -> str:
    lines = []
    for ti, xi, yi, pi in zip(t, x, y, yaw, strict=True):
        if np.isfinite(xi) and np.isfinite(yi) and np.isfinite(pi):
            lines.append(f"{ti:.6f} {xi:.9f} {yi:.9f} 0.000000000 0.000000000 0.000000000 "
                         f"{np.sin(pi / 2):.9f} {np.cos(pi / 2):.9f}")
    return "\n".join(lines) + "\n"


def summary(res: ReplayResult) -> dict:
    """Replay-vs-live differences and, with truth, the estimate's RMSE."""
    from tpods_vision.model.dynamics import wrap_angle

    cols = columns(res.rows)
    out: dict = {"module": res.module, **res.counts}
    if "live_est_px" in cols:
        diffs = []
        for s in REL:
            for pre in ("est", "var"):
                a, b = cols[f"{pre}_{s}"], cols[f"live_{pre}_{s}"]
                both = np.isfinite(a) & np.isfinite(b)
                if (np.isfinite(a) != np.isfinite(b)).any():
                    diffs.append(np.inf)
                elif both.any():
                    diffs.append(float(np.max(np.abs(a[both] - b[both]))))
        out["max_abs_diff_vs_live"] = max(diffs) if diffs else None
        out["identical_to_live"] = all(
            np.array_equal(cols[f"{p}_{s}"], cols[f"live_{p}_{s}"], equal_nan=True)
            for s in REL for p in ("est", "var"))
    if "true_px" in cols:
        e = np.stack([cols["est_px"] - cols["true_px"], cols["est_py"] - cols["true_py"],
                      wrap_angle(cols["est_psi"] - cols["true_psi"])], axis=1)
        ok = np.all(np.isfinite(e), axis=1)
        if ok.any():
            out["est_rmse_pos_mm"] = 1000 * float(np.sqrt(np.mean(np.sum(e[ok, :2] ** 2, 1))))
            out["est_rmse_yaw_deg"] = float(np.degrees(np.sqrt(np.mean(e[ok, 2] ** 2))))
    return out


def columns(rows: list[dict]) -> dict[str, np.ndarray]:
    keys: dict[str, None] = {}
    for r in rows:
        for k in r:
            keys.setdefault(k, None)
    return {k: np.array([r.get(k, np.nan) for r in rows], dtype=np.float64) for k in keys}


def write_replay_dir(out: Path, res: ReplayResult, source: Path, scenario) -> dict:
    """A run directory of the replay; returns run.json's content."""
    import io as _io

    import pyarrow as pa
    import pyarrow.parquet as pq

    from tpods_vision.closedloop.output import versions
    from tpods_vision.io import to_jsonable, write_bytes, write_json, write_text

    out.mkdir(parents=True, exist_ok=True)
    cols = columns(res.rows)
    buf = _io.BytesIO()
    pq.write_table(pa.table({k: pa.array(v) for k, v in cols.items()}), buf,
                   compression="zstd")
    write_bytes(out / "log.parquet", buf.getvalue())
    t = cols["t"]
    write_text(out / "relative_est.tum", _tum(t, cols["est_px"], cols["est_py"],
                                              cols["est_psi"]))
    if "true_px" in cols:
        write_text(out / "relative_truth.tum", _tum(t, cols["true_px"], cols["true_py"],
                                                    cols["true_psi"]))
        for who in ("chaser", "target"):
            write_text(out / f"{who}_world.tum", _tum(t, cols[f"{who}_x"], cols[f"{who}_y"],
                                                      cols[f"{who}_psi"]))
    meta = to_jsonable({"complete": True, "kind": "replay", "source": str(source),
                        "scenario": dataclasses.asdict(scenario), "seed": scenario.seed,
                        "versions": versions(), "summary": summary(res),
                        "files": sorted(p.name for p in out.iterdir()
                                        if not p.name.startswith(".")) + ["run.json"]})
    write_json(out / "run.json", meta)
    return meta


def scenario_ekf(scenario):
    """A fresh EKF configured as ``tpods run`` configures it for ``scenario``: with the
    sensing profile's gyro state (``[sensing.imu] gyro``, e.g. openmv-h7: the estimator
    keys :func:`~tpods_vision.imu.closedloop_hooks.profile_gyro` gives the live run)."""
    from tpods_vision.closedloop.assemble import build_runner
    from tpods_vision.imu.closedloop_hooks import profile_gyro

    sc, _ = profile_gyro(scenario, None)      # the live run's gyro keys (vision mode)
    sc = dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing, mode="mocap"))
    return build_runner(sc, progress=False).ekf_factory()
