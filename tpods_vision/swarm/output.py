"""The run directory of a swarm run (one directory for all modules).

* ``run.json``: scenario, seed, versions, summary (``"complete": false`` until the end);
* ``log.parquet``: one row per (controller step, module) with the module index
  ``module`` and its ``name``: true state, thrust command, set point, goal error;
* ``tracks.parquet``: one row per (controller step, track) with ``observer`` and
  ``target`` indices: true and estimated relative pose, variances;
* ``tracks/<observer>-<target>_truth.tum`` and ``..._est.tum``: a TUM pair per track
  (the target's pose in the observer's body frame; ``evo_ape tum A B``);
* ``contacts.json``: contact and table-edge events;
* ``paths.png`` (every module's path on the table) and ``formation.png`` (each goal's
  position error against time, and their RMS).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from tpods_vision.closedloop.output import _tum_lines, versions
from tpods_vision.io import write_bytes, write_json, write_text
from tpods_vision.swarm.runner import SwarmOutcome

SWARM_FILES = ("run.json", "log.parquet", "tracks.parquet", "contacts.json", "paths.png",
               "formation.png")


def write_header(out: Path, sc_dict: dict, seed: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "run.json", {"complete": False, "scenario": sc_dict, "seed": seed,
                                  "versions": versions()})


def _parquet(path: Path, cols: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({k: pa.array(np.asarray(v) if not isinstance(v, list) else v,
                                  from_pandas=True) for k, v in cols.items()})
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    write_bytes(path, buf.getvalue())


def module_columns(outcome: SwarmOutcome) -> dict:
    rows, names = outcome.modules, outcome.scenario.names
    st = np.array([r.state for r in rows]).reshape(-1, 6)
    cmd = np.array([r.cmd for r in rows]).reshape(len(rows), -1)
    sp = np.array([r.setpoint for r in rows]).reshape(-1, 3)
    cols = {"t": np.array([r.t for r in rows]), "module": np.array([r.module for r in rows]),
            "name": [names[r.module] for r in rows]}
    for j, k in enumerate(("x", "y", "psi", "u", "v", "r")):
        cols[k] = st[:, j]
    for j in range(cmd.shape[1]):
        cols[f"cmd_T{j + 1}"] = cmd[:, j]
    for j, k in enumerate(("sp_x", "sp_y", "sp_psi")):
        cols[k] = sp[:, j]
    cols["goal_err_m"] = np.array([r.goal_err_m for r in rows])
    cols["goal_yaw_err"] = np.array([r.goal_yaw_err for r in rows])
    cols["has_estimate"] = np.array([r.has_estimate for r in rows])
    return cols


def track_columns(outcome: SwarmOutcome) -> dict:
    cols: dict[str, list] = {k: [] for k in ("t", "observer", "target", "true_px", "true_py",
                                             "true_psi", "est_px", "est_py", "est_psi",
                                             "var_px", "var_py", "var_psi")}
    for (o, tg), tr in sorted(outcome.tracks.items()):
        for t, zt, ze, var, _ in tr.rows:
            cols["t"].append(t)
            cols["observer"].append(o)
            cols["target"].append(tg)
            for j, a in enumerate(("px", "py", "psi")):
                cols[f"true_{a}"].append(float(zt[j]))
                cols[f"est_{a}"].append(float(ze[j]))
                cols[f"var_{a}"].append(float(var[j]))
    return {k: np.asarray(v) for k, v in cols.items()}


def write_run(out: Path, outcome: SwarmOutcome, sc_dict: dict, plots: bool = True) -> None:
    """Every output of a finished (or interrupted) swarm run."""
    out.mkdir(parents=True, exist_ok=True)
    sc = outcome.scenario
    names = sc.names
    _parquet(out / "log.parquet", module_columns(outcome))
    _parquet(out / "tracks.parquet", track_columns(outcome))
    (out / "tracks").mkdir(exist_ok=True)
    written = ["log.parquet", "tracks.parquet", "contacts.json"]
    for (o, tg), tr in sorted(outcome.tracks.items()):
        t = np.array([r[0] for r in tr.rows])
        zt = np.array([r[1] for r in tr.rows]).reshape(-1, 3)
        ze = np.array([r[2] for r in tr.rows]).reshape(-1, 3)
        stem = f"tracks/{names[o]}-{names[tg]}"
        write_text(out / f"{stem}_truth.tum", _tum_lines(t, zt[:, 0], zt[:, 1], zt[:, 2]))
        write_text(out / f"{stem}_est.tum", _tum_lines(t, ze[:, 0], ze[:, 1], ze[:, 2]))
        written += [f"{stem}_truth.tum", f"{stem}_est.tum"]
    write_json(out / "contacts.json", [e.as_dict(names) for e in outcome.events])
    if plots and outcome.modules:
        write_plots(out, outcome)
        written += ["paths.png", "formation.png"]
    write_json(out / "run.json", {"complete": outcome.complete, "scenario": sc_dict,
                                  "seed": sc.seed, "versions": versions(),
                                  "files": ["run.json"] + written,
                                  "summary": outcome.summary})


def write_plots(out: Path, outcome: SwarmOutcome) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpods_vision.swarm.contact import footprint

    sc = outcome.scenario
    cols = module_columns(outcome)
    fig, ax = plt.subplots(figsize=(6.5, 6.0))
    for i, m in enumerate(sc.modules):
        sel = cols["module"] == i
        x, y, psi = cols["x"][sel], cols["y"][sel], cols["psi"][sel]
        line, = ax.plot(x, y, lw=1.2, label=f"{m.name} ({m.role})")
        for k in (0, len(x) - 1):
            fp = footprint(np.array([x[k], y[k], psi[k]]), 0.10)
            ax.fill(fp[:, 0], fp[:, 1], alpha=0.15 if k == 0 else 0.45, color=line.get_color())
    for e in outcome.events:
        if e.kind == "contact":
            sel = (cols["module"] == e.a) & (np.abs(cols["t"] - e.t_start) <= 0.1)
            if sel.any():
                ax.plot(cols["x"][sel][0], cols["y"][sel][0], "rx", ms=10)
    ax.set_aspect("equal")
    ax.set_xlabel("x (table) [m]")
    ax.set_ylabel("y (table) [m]")
    ax.set_title(f"{sc.name}: module paths (light: start, dark: end; x: contact)")
    ax.legend(fontsize=7, loc="best")
    _save(fig, out / "paths.png")
    fig, ax = plt.subplots(figsize=(8, 4))
    errs = []
    for i, m in enumerate(sc.modules):
        sel = cols["module"] == i
        e = cols["goal_err_m"][sel]
        if np.all(np.isnan(e)):
            continue
        ax.semilogy(cols["t"][sel], np.maximum(1000 * e, 1e-3), lw=1, label=m.name)
        errs.append(e)
    if errs:
        t = cols["t"][cols["module"] == 0]
        rms = np.sqrt(np.mean(np.square(np.array(errs)), axis=0))
        ax.semilogy(t, np.maximum(1000 * rms, 1e-3), "k", lw=2, label="RMS")
    ax.axvline(sc.settle, color="grey", ls=":", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("goal position error [mm]")
    ax.set_title(f"{sc.name}: goal (formation) error against time (dotted: settle)")
    ax.legend(fontsize=7, ncol=3)
    _save(fig, out / "formation.png")


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    write_bytes(path, buf.getvalue())
