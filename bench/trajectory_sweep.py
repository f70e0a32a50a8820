"""Benchmark: minimum-energy transfer over a sweep of transfer times tf.

For each tf (default 8 to 60 s) solves the paper's transfer (rest at the origin to
(0.1, -0.1, 0) at rest) unbounded (closed form, checked) and bounded (0 <= T <= Tmax,
TPBVP with smoothed-clip continuation), checks the bounded solution by forward
propagation and by the direct method, and prints which bounds are active: the
upper bound Tmax turns active at short tf, the lower bound T >= 0 is active at every tf
(the unbounded optimum always needs negative thrust). Prints the machine too.
Usage: ``.venv/bin/python bench/trajectory_sweep.py [--model paper|rotated] [--json]``.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import scipy

from tpods_vision.report import emit_json, machine_info, table
from tpods_vision.report import progress as tqdm  # quiet unless stderr is a tty
from tpods_vision.trajectory import TrajectoryConfig, problem_from_config
from tpods_vision.trajectory.bvp import solve_tpbvp
from tpods_vision.trajectory.direct import direct_result, solve_direct


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tf", type=float, nargs="+",
                    default=[8.0, 9.0, 10.0, 12.0, 15.0, 20.0, 30.0, 45.0, 60.0])
    ap.add_argument("--model", choices=("paper", "rotated"), default="paper")
    ap.add_argument("--intervals", type=int, default=30, help="direct-method intervals")
    ap.add_argument("--polish", action="store_true", help="exact-clip polish (slower)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows, runs = [], []
    t_all = time.perf_counter()
    for tf in tqdm(args.tf, desc="tf sweep", file=sys.stderr, leave=False):
        cfg = TrajectoryConfig(model=args.model, tf_s=tf, polish=args.polish, samples=601)
        prob = problem_from_config(cfg)
        tmax = prob.thrust_max
        t0 = time.perf_counter()
        unb = solve_tpbvp(prob.with_bound(None), cfg)
        bnd = solve_tpbvp(prob, cfg)
        t1 = time.perf_counter()
        dres = direct_result(prob, solve_direct(prob, "energy", args.intervals), "energy")
        t2 = time.perf_counter()
        upper = bool(bnd.converged and bnd.max_thrust >= tmax * (1 - 1e-3))
        at_zero = float(np.mean(np.any(bnd.thrusts <= 1e-6 * tmax, axis=1)))
        diff = 100 * (dres.cost / bnd.cost - 1) if bnd.converged and dres.converged else None
        hrel = (bnd.hamiltonian_spread / abs(bnd.extras["hamiltonian_mean_N2"])
                if bnd.converged else None)
        rows.append([tf, 1e3 * unb.max_thrust, 1e3 * unb.min_thrust, bnd.converged,
                     bnd.cost, 1e3 * bnd.max_thrust, "yes" if upper else "no", at_zero,
                     np.degrees(np.max(np.abs(bnd.states[:, 2]))), bnd.final_state_error,
                     hrel, dres.cost, diff, t1 - t0, t2 - t1])
        runs.append({"tf_s": tf, "unbounded_cost": unb.cost, "unbounded_peak_N": unb.max_thrust,
                     "bounded": {k: v for k, v in bnd.to_json().items()
                                 if k not in ("t", "states", "thrusts", "propagated_states")},
                     "upper_bound_active": upper, "lower_bound_time_fraction": at_zero,
                     "direct_cost": dres.cost, "direct_converged": dres.converged,
                     "direct_minus_indirect_pct": diff, "indirect_s": t1 - t0,
                     "direct_s": t2 - t1})
    total = time.perf_counter() - t_all
    info = machine_info()
    info["scipy"] = scipy.__version__
    if args.json:
        emit_json({"machine": info, "model": args.model, "total_s": total, "runs": runs})
        return 0
    heads = ["tf [s]", "unb max T [mN]", "unb min T [mN]", "conv", "energy [N^2 s]",
             "max T [mN]", "Tmax active", "t frac any T=0", "max|psi| [deg]", "end err",
             "H spread rel", f"direct N={args.intervals}", "direct-ind [%]", "ind [s]",
             "dir [s]"]
    print(table(heads, rows, title=f"tf sweep, {args.model} kinematics, (0,0,0) -> "
                f"(0.1,-0.1,0) at rest, Tmax = 25 mN"))
    print(f"total {total:.1f} s on {info['cpus']} CPUs ({info['cpu']}), load "
          f"{info['load_avg_1min']:.2f}; {info['platform']}; python {info['python']}, "
          f"numpy {info['numpy']}, scipy {info['scipy']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
