"""Benchmark: batch RK4 integration throughput of the planar module dynamics.

Prints module-steps per second of the batch forms ``Plant.step_batch`` and
``Plant.step`` on (N, 6) states for N = 1, 100 and 10 000, of a Python loop over
N = 10 000 single modules (``Plant.step`` on (6,), its scalar fast path), the
speed-up per module, the actuated step (ThrusterBank + RK4), the closed loop's
single-module hot path before / now (``Plant.unrolled_step``, ``ThrusterBank.lean_step``
off / on: thread CPU per 1 ms step, best of 5 interleaved, with a same-bits check),
and the machine.
Usage: ``.venv/bin/python bench/dynamics.py [--json]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from tpods_vision.model.dynamics import Plant
from tpods_vision.module_config import load_module_config
from tpods_vision.report import emit_json, table


def _rate(fn, module_steps: int, min_time: float = 0.5) -> float:
    """Best-of-5 module-steps per second of ``fn`` (each call does ``module_steps``);
    the best of several repeats is the least disturbed by other load on the machine."""
    best = np.inf
    for _ in range(5):
        reps, t0 = 0, time.perf_counter()
        while True:
            fn()
            reps += 1
            el = time.perf_counter() - t0
            if el >= min_time / 5:
                break
        best = min(best, el / reps)
    return module_steps / best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--steps", type=int, default=20, help="RK4 steps per timed call")
    args = ap.parse_args(argv)
    plant = Plant()
    rng = np.random.default_rng(np.random.SeedSequence(2026))
    dt = 1e-3
    rows = []
    results = {}
    for n in (1, 100, 10_000):
        s = rng.normal(size=(n, 6)) * [1, 1, 3, 0.1, 0.1, 0.5]
        thr = rng.uniform(0, 0.025, size=(n, 4))

        for label, fn in (("step_batch", plant.step_batch), ("step (N, 6)", plant.step)):
            def batch(s=s, thr=thr, fn=fn):
                x = s
                for _ in range(args.steps):
                    x = fn(x, thr, dt)
                return x

            r = _rate(batch, n * args.steps)
            results[f"{label.split()[0]}_N{n}"] = r
            rows.append([label, n, r, 1e6 / r])
    n = 10_000
    s = rng.normal(size=(n, 6))
    thr = rng.uniform(0, 0.025, size=(n, 4))

    def loop():
        for i in range(n):
            plant.step(s[i], thr[i], dt)

    r_loop = _rate(loop, n, min_time=1.0)
    results["loop_N10000"] = r_loop
    rows.append(["python loop of (6,)", n, r_loop, 1e6 / r_loop])
    speedup_best = results["step_batch_N10000"] / r_loop
    # the same comparison as interleaved pairs (one batch step of 10 000, one loop of
    # 10 000 single steps): the median ratio is robust to load changing between them
    ratios = []
    for _ in range(7):
        t0 = time.perf_counter()
        plant.step_batch(s, thr, dt)
        t_b = time.perf_counter() - t0
        t0 = time.perf_counter()
        loop()
        ratios.append((time.perf_counter() - t0) / t_b)
    speedup = float(np.median(ratios))
    results["speedup_interleaved_median"] = speedup
    results["speedup_best_of"] = speedup_best
    # actuated: PWM/valve ThrusterBank (event-exact) feeding the RK4 step, as a
    # closed-loop simulation runs it (new random command every 100 steps = 10 Hz)
    cfg = load_module_config()
    for n_act in (1, 1000):
        batch_shape = () if n_act == 1 else (n_act,)
        bank = cfg.thruster_bank(batch=batch_shape)
        st = np.zeros(batch_shape + (6,))
        state = {"s": st, "k": 0}

        def actuated(bank=bank, state=state, shape=batch_shape):
            for _ in range(args.steps):
                if state["k"] % 100 == 0:
                    bank.command(rng.uniform(0, 0.025, size=shape + (4,)), bank.t)
                state["s"] = plant.step(state["s"], bank.step(dt), dt)
                state["k"] += 1

        r = _rate(actuated, n_act * args.steps)
        results[f"actuated_N{n_act}"] = r
        rows.append(["bank + step (PWM)", n_act, r, 1e6 / r])
    # the closed loop's single-module hot path before (tuple-form RK4, former thruster
    # step) and now (unrolled RK4, lean step; the same bits), as interleaved pairs
    from tpods_vision.model.actuators import ThrusterBank

    def one_module(lean: bool, steps: int = 2000) -> float:
        saved = Plant.unrolled_step, ThrusterBank.lean_step
        Plant.unrolled_step = ThrusterBank.lean_step = lean
        try:
            bank, g = cfg.thruster_bank(), np.random.default_rng(5)
            x = np.zeros(6)
            t0 = time.thread_time()
            for k in range(steps):
                if k % 100 == 0:
                    bank.command(g.uniform(0, 0.025, size=4), bank.t)
                x = plant.step(x, bank.step(dt), dt)
            return (time.thread_time() - t0) / steps, x
        finally:
            Plant.unrolled_step, ThrusterBank.lean_step = saved

    pairs = [(one_module(False), one_module(True)) for _ in range(5)]
    same = all(np.array_equal(a[1], b[1]) for a, b in pairs)
    before = min(a[0] for a, _ in pairs)
    now = min(b[0] for _, b in pairs)
    results["hot_path_us_before"], results["hot_path_us_now"] = 1e6 * before, 1e6 * now
    results["hot_path_same_bits"] = same
    rows.append(["bank + step, before", 1, 1 / before, 1e6 * before])
    rows.append(["bank + step, now", 1, 1 / now, 1e6 * now])
    machine = {"platform": platform.platform(), "cpu_count": os.cpu_count(),
               "python": sys.version.split()[0], "numpy": np.__version__}
    if args.json:
        emit_json({"module_steps_per_s": results, "speedup_batch_vs_loop_N10000": speedup,
                   "machine": machine, "dt_s": dt})
        return 0
    print(table(["form", "N", "module-steps/s", "us / module-step"], rows,
                title="Plant.step (RK4) throughput"))
    print(f"\nstep_batch vs Python loop at N = 10 000: {speedup:.0f}x faster per module "
          f"(median of 7 interleaved pairs; best-of timings: {speedup_best:.0f}x; "
          "goal >= 50x)")
    print(f"closed-loop hot path (one module, ThrusterBank.step + Plant.step per 1 ms, "
          f"thread CPU, best of 5 interleaved): before {results['hot_path_us_before']:.1f} "
          f"us, now {results['hot_path_us_now']:.1f} us "
          f"({results['hot_path_us_before'] / results['hot_path_us_now']:.2f}x); "
          f"same bits: {results['hot_path_same_bits']}")
    print("machine: " + ", ".join(f"{k}={v}" for k, v in machine.items()) +
          " (shared, loaded machine: timings are pessimistic)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
