"""What a slowly-varying-acceleration model can reach on the sinusoid (issue 22): a 1-D
linear analysis behind the filtered/raw goal of ``tpods estimate`` (scenario
``sinusoid``).

Each table axis of ``configs/estimate/sinusoid.toml``'s target is taken alone: the
depth axis (x, along the line of sight) and the lateral axis (y), each carrying
0.2 m sin(2 pi t / 30 s), measured at 10 Hz with the fast measurement model's range law
(5.8 / 1.5 mm at 1 m, exponent 2.5, range |(0.7 + 0.2 s, 0.2 s)|), filtered by a
linear Kalman filter of one model and evaluated as the Monte Carlo harness does (the
prediction to the next capture against the truth there, after 3 s; filtered/raw =
sqrt of the summed squared errors of both axes over the raw ones). Models, with the
table disturbance 2e-7 m^2/s^3 as white acceleration in all: "cv" (white acceleration
q), "singer" (tau, sigma), "wj" (constant acceleration, white jerk q) and "ws" (constant
jerk, white snap q), each discretised exactly (Van Loan via scipy.linalg.expm). "wj
oracle": the white-jerk model whose density follows the true jerk, q(t) = q0 (cos^2(w
t) + 0.01), a bound on what scheduling the noise (an IMM of intensities) could add.
"osc" (omega, zeta, q): the oscillator model of ``target_model = "oscillator"``
(p, v, a, j with a'' = -omega^2 a - 2 zeta omega a' + white snap q) at a FIXED omega:
omega = the true 2 pi / 30 s is a bound on what estimating the frequency can reach,
omega off by a factor sqrt(2) (the worst point of a factor-2 grid) what a bank of fixed
frequencies would get.
It neglects what the full harness has on top (the observer's rotation, the relative
yaw, the truth's own disturbance), so its figures are a little below the harness's.

Usage: ``.venv/bin/python bench/estimate_floor.py [--runs 20] [--json]``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import scipy.linalg

from tpods_vision.report import emit_json, machine_info, table

T, A, W, QW = 0.1, 0.2, 2.0 * np.pi / 30.0, 2.0e-7


def _model(kind: str, p: tuple) -> tuple[np.ndarray, np.ndarray]:
    if kind == "cv":
        Ac, Qc = np.array([[0.0, 1.0], [0.0, 0.0]]), np.diag([0.0, QW + p[0]])
    elif kind == "singer":
        tau, sig = p
        Ac = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau]])
        Qc = np.diag([0.0, QW, 2.0 * sig**2 / tau])
    elif kind == "wj":
        Ac = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
        Qc = np.diag([0.0, QW, p[0]])
    elif kind == "osc":
        w, z, q = p
        Ac = np.diag([1.0, 1.0, 1.0], 1)
        Ac[3, 2], Ac[3, 3] = -w * w, -2.0 * z * w
        Qc = np.diag([0.0, QW, 0.0, q])
    else:   # "ws"
        Ac = np.diag([1.0, 1.0, 1.0], 1)
        Qc = np.diag([0.0, QW, 0.0, p[0]])
    return Ac, Qc


def _disc(Ac: np.ndarray, Qc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = Ac.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:], M[n:, n:] = -Ac * T, Qc * T, Ac.T * T
    E = scipy.linalg.expm(M)
    F = E[n:, n:].T
    Q = F @ E[:n, n:]
    return F, 0.5 * (Q + Q.T)


def axis_errors(kind: str, p: tuple, sigma: np.ndarray, runs: int, seed: int = 0,
                oracle: bool = False) -> tuple[float, float]:
    """Summed squared (filtered, raw) errors of one axis over ``runs`` runs."""
    t = np.arange(0.0, 30.0, T)
    x = A * np.sin(W * t)
    z = x + sigma * np.random.default_rng(seed).standard_normal((runs, t.size))
    Ac, Qc = _model(kind, p)
    F, Q = _disc(Ac, Qc)
    n = F.shape[0]
    xs = np.zeros((runs, n))
    xs[:, 0] = z[:, 0]
    P = np.diag([sigma[0] ** 2] + [1e-4] * (n - 1))
    e2 = r2 = 0.0
    for k in range(t.size):
        if k > 0:
            if oracle:
                F, Q = _disc(Ac, np.diag([0.0, QW, p[0] * (np.cos(W * t[k]) ** 2 + 0.01)]))
            xs = xs @ F.T
            P = F @ P @ F.T + Q
        K = P[:, 0] / (P[0, 0] + sigma[k] ** 2)
        xs = xs + np.outer(z[:, k] - xs[:, 0], K)
        P = P - np.outer(K, P[0, :])
        if t[k] >= 3.0 and k + 1 < t.size:
            e2 += float(np.sum((xs @ F.T[:, 0] - x[k + 1]) ** 2))
            r2 += float(np.sum((z[:, k] - x[k]) ** 2))
    return e2, r2


def ratio(kind: str, p: tuple, runs: int, oracle: bool = False) -> tuple[float, float, float]:
    """(both axes, depth, lateral) filtered/raw RMSE ratios."""
    s = np.sin(W * np.arange(0.0, 30.0, T))
    rng_ = np.hypot(0.7 + A * s, A * s)
    ed, rd = axis_errors(kind, p, 5.8e-3 * rng_**2.5, runs, 0, oracle)
    el, rl = axis_errors(kind, p, 1.5e-3 * rng_**2.5, runs, 1, oracle)
    return float(np.sqrt((ed + el) / (rd + rl))), float(np.sqrt(ed / rd)), \
        float(np.sqrt(el / rl))


GRID = [("cv", (3e-6,)), ("cv", (1e-5,)), ("cv", (3e-5,)), ("cv", (1e-4,)),
        ("singer", (10.0, 6e-3)), ("singer", (20.0, 6e-3)), ("singer", (5.0, 6e-3)),
        ("singer", (10.0, 1e-2)),
        ("wj", (1e-6,)), ("wj", (3e-6,)), ("wj", (1e-5,)), ("wj", (3e-5,)),
        ("ws", (1e-7,)), ("ws", (1e-6,)), ("ws", (1e-5,)),
        ("osc", (W, 0.0, 1e-9)), ("osc", (W, 0.1, 1e-8)), ("osc", (W, 0.0, 1e-7)),
        ("osc", (W * 2**0.5, 0.1, 1e-6)), ("osc", (W / 2**0.5, 0.5, 1e-7))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.runs < 1:
        print(f"bench/estimate_floor.py: --runs must be >= 1, got {args.runs}", file=sys.stderr)
        return 2
    rows = [{"model": k, "params": list(p), "oracle": False,
             **dict(zip(("ratio", "depth", "lateral"), ratio(k, p, args.runs), strict=True))}
            for k, p in GRID]
    for q0 in (3e-6, 1e-5, 3e-5):
        rows.append({"model": "wj oracle", "params": [q0], "oracle": True,
                     **dict(zip(("ratio", "depth", "lateral"),
                                ratio("wj", (q0,), args.runs, oracle=True), strict=True))})
    if args.json:
        emit_json({"machine": machine_info(), "runs": args.runs, "rows": rows})
        return 0
    print("machine:", ", ".join(f"{k}={v}" for k, v in machine_info().items()))
    print(table(["model", "params", "filtered/raw", "depth axis", "lateral axis"],
                [[r["model"], " ".join(f"{v:g}" for v in r["params"]), r["ratio"],
                  r["depth"], r["lateral"]] for r in rows],
                title=f"1-D linear analysis of the sinusoid ({args.runs} runs per axis)"))
    best = min((r for r in rows if not r["oracle"] and r["model"] != "osc"),
               key=lambda r: r["ratio"])
    print(f"best fixed model of the slowly-varying class: {best['model']} {best['params']} "
          f"-> {best['ratio']:.3f}")
    osc = min((r for r in rows if r["model"] == "osc"), key=lambda r: r["ratio"])
    print(f"best oscillator (omega fixed): {osc['params']} -> {osc['ratio']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
