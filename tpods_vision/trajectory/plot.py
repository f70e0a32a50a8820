"""States and thrusts against time, unbounded beside bounded (the paper's Figs. 11-14)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tpods_vision.io import atomic_path
from tpods_vision.trajectory.result import TrajectoryResult


def plot_comparison(path: str | Path, unbounded: TrajectoryResult | None,
                    bounded: TrajectoryResult, thrust_max: float | None,
                    propagated: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                    title: str = "") -> None:
    """Write a PNG: columns = solutions (unbounded, bounded), rows = pose, rates, thrusts.

    Parameters
    ----------
    path : str or Path
        Output PNG (written atomically).
    unbounded, bounded : TrajectoryResult
        The two solutions (``unbounded`` may be None).
    thrust_max : float or None
        Tmax [N], drawn as a dashed line on the thrust panels.
    propagated : dict, optional
        ``{"unbounded"|"bounded": (t, states)}`` forward-propagated histories, drawn
        dashed over the solver's states (the paper's back-propagation check).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [(n, r) for n, r in (("unbounded", unbounded), ("bounded", bounded)) if r is not None]
    fig, axes = plt.subplots(4, len(cols), figsize=(6.0 * len(cols), 10.5), sharex="col",
                             squeeze=False)
    propagated = propagated or {}
    for j, (name, r) in enumerate(cols):
        ax = axes[:, j]
        step = r.method == "direct"
        ds = "steps-post" if step else "default"
        ax[0].plot(r.t, r.states[:, 0], label="x")
        ax[0].plot(r.t, r.states[:, 1], label="y")
        ax[1].plot(r.t, np.degrees(r.states[:, 2]), color="C2", label="psi")
        ax[2].plot(r.t, 1e3 * r.states[:, 3], label="u")
        ax[2].plot(r.t, 1e3 * r.states[:, 4], label="v")
        ax2r = ax[2].twinx()
        ax2r.plot(r.t, np.degrees(r.states[:, 5]), color="C2", lw=1, label="r")
        ax2r.set_ylabel("yaw rate r [deg/s]", color="C2")
        if name in propagated:
            tp, sp = propagated[name]
            ax[0].plot(tp, sp[:, 0], "k--", lw=0.8, label="propagated")
            ax[0].plot(tp, sp[:, 1], "k--", lw=0.8)
            ax[1].plot(tp, np.degrees(sp[:, 2]), "k--", lw=0.8, label="propagated")
        for i in range(r.thrusts.shape[1]):
            ax[3].plot(r.t, 1e3 * r.thrusts[:, i], drawstyle=ds, label=f"T{i + 1}")
        ax[3].axhline(0.0, color="k", ls=":", lw=0.8)
        if thrust_max is not None:
            peak = max(np.max(np.abs(c[1].thrusts)) for c in cols)
            if peak > 0.3 * thrust_max:
                ax[3].axhline(1e3 * thrust_max, color="k", ls=":", lw=0.8, label="Tmax")
            else:
                ax[3].text(0.01, 0.97, f"Tmax = {1e3 * thrust_max:g} mN (off scale)",
                           transform=ax[3].transAxes, va="top", fontsize=7)
        # a heading that stays at zero shows only round-off: give it a readable scale
        for a, vals in ((ax[1], np.degrees(r.states[:, 2])), (ax2r, np.degrees(r.states[:, 5]))):
            if np.ptp(vals) < 1e-6 and np.max(np.abs(vals)) < 1e-6:
                a.set_ylim(-1.0, 1.0)
        kind = "bounded 0 <= T <= Tmax" if name == "bounded" else "unbounded"
        ax[0].set_title(f"{kind} ({r.method}, {r.objective}): cost {r.cost:.4g}, "
                        f"fuel {1e3 * r.fuel:.3g} mN s", fontsize=9)
        ax[0].set_ylabel("position [m]")
        ax[1].set_ylabel("heading psi [deg]")
        ax[2].set_ylabel("body velocity [mm/s]")
        ax[3].set_ylabel("thrust [mN]")
        ax[3].set_xlabel("time t [s]")
        for a in ax:
            a.grid(True, alpha=0.3)
            a.legend(loc="best", fontsize=7)
        ax2r.legend(loc="lower right", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
