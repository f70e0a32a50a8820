"""The 12-state TPBVP of the minimum-energy transfer, solved with scipy's solve_bvp.

The Euler-Lagrange system of :mod:`tpods_vision.trajectory.pmp` (states and costates,
thrust eliminated through its H-minimiser) is solved in scaled variables: time
``tau = t / tf`` in [0, 1]; states divided by (Lc, Lc, 1 rad, Lc/tf, Lc/tf, 1/tf)
and costates by ``Jc / (state scale)`` with ``Lc`` the move length, ``Tc = m Lc / tf^2``
the thrust that makes it and ``Jc = Tc^2 tf`` the matching cost, so every unknown is
O(1) and solve_bvp's relative tolerance means the same thing whatever the move.

Bounded thrusts (0 <= T <= Tmax): the H-minimiser is the clip of ``-G^T lam``, whose
kinks make Newton's method on the collocation equations fragile from a simple guess.
The solver therefore (1) solves the unbounded problem from the paper-like guess,
(2) follows a continuation on a smoothed clip (softplus, width eps decreasing
geometrically, each solution the guess of the next; a failed step is bisected in
log eps), and (3) polishes with the exact clip. Every returned solution is checked by
forward propagation; a request that does not converge, or whose propagated end
state misses the target, comes back with ``converged=False`` and the reason.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_bvp

from tpods_vision.trajectory import pmp
from tpods_vision.trajectory._threads import single_blas
from tpods_vision.trajectory.check import hamiltonian_spread, propagate
from tpods_vision.trajectory.problem import TrajectoryConfig, TrajectoryProblem
from tpods_vision.trajectory.result import TrajectoryResult


@dataclass(frozen=True)
class _Stage:
    """One solve_bvp call's outcome (internal)."""

    sol: object
    eps: float
    bounded: bool
    success: bool
    message: str


def scales(problem: TrajectoryProblem) -> np.ndarray:
    """Scale vector (12,) [SI] of (states, costates) used for the scaled TPBVP."""
    pl = problem.plant
    s0, sf, tf = problem.state0, problem.statef, problem.tf
    move = float(np.hypot(*(sf[:2] - s0[:2])))
    speeds = tf * max(np.hypot(s0[3], s0[4]), np.hypot(sf[3], sf[4]))
    turn = pl.params.arm_m * max(abs(sf[2] - s0[2]), tf * max(abs(s0[5]), abs(sf[5])))
    lc = max(move, speeds, turn, 1e-4)
    tc = pl.params.mass_kg * lc / tf**2
    jc = tc**2 * tf
    ss = np.array([lc, lc, 1.0, lc / tf, lc / tf, 1.0 / tf])
    return np.concatenate([ss, jc / ss])


def paper_guess(problem: TrajectoryProblem, tau: np.ndarray) -> np.ndarray:
    """The paper's guess structure (12, K) in SI units at ``tau = t / tf``.

    Positions and heading linear in time, velocities consistent with them (the
    constant mean rates); costates small: 1e-4 for the heading pair (lam3, lam6),
    which stay near zero in the paper's case, and a linear 1e-6 t for the others.
    """
    s0, sf, tf = problem.state0, problem.statef, problem.tf
    t = tau * tf
    y = np.zeros((12, tau.size))
    y[:3] = s0[:3, None] + (sf[:3] - s0[:3])[:, None] * tau
    c, sn = np.cos(y[2]), np.sin(y[2])
    vx, vy = (sf[0] - s0[0]) / tf, (sf[1] - s0[1]) / tf
    if problem.plant.kinematics == "rotated":   # body-frame velocity of that world rate
        y[3], y[4] = c * vx + sn * vy, -sn * vx + c * vy
    else:
        y[3], y[4] = vx, vy
    y[5] = (sf[2] - s0[2]) / tf
    y[[8, 11]] = 1e-4
    y[[6, 7, 9, 10]] = 1e-6 * t
    return y


def double_integrator_guess(problem: TrajectoryProblem, tau: np.ndarray) -> np.ndarray:
    """Fallback guess (12, K): the closed-form per-axis minimum-energy solution.

    Each of x, y, psi follows the Hermite cubic between its end values and rates (the
    minimiser of int a^2 for a double integrator). Costates are those of the linear
    psi = 0 problem: the wrench ``w = M a`` equals ``B T = -B B^T M^-1 lam_vel``, so
    ``lam_vel,i = -M_ii^2 a_i / (B B^T)_ii`` (B B^T is diagonal for the X layout), and
    ``lam_pos = -d lam_vel / dt = M_ii^2 jerk_i / (B B^T)_ii``. For a rest-to-rest move
    without a turn under the paper's kinematics this is the exact optimum.
    """
    s0, sf, tf = problem.state0, problem.statef, problem.tf
    pl = problem.plant
    h00 = 2 * tau**3 - 3 * tau**2 + 1
    h10 = tau**3 - 2 * tau**2 + tau
    h01 = -2 * tau**3 + 3 * tau**2
    h11 = tau**3 - tau**2
    d00, d10, d01, d11 = (6 * tau**2 - 6 * tau, 3 * tau**2 - 4 * tau + 1,
                          -6 * tau**2 + 6 * tau, 3 * tau**2 - 2 * tau)
    a00, a10, a01, a11 = 12 * tau - 6, 6 * tau - 4, -12 * tau + 6, 6 * tau - 2
    j00, j10, j01, j11 = 12.0, 6.0, -12.0, 6.0
    # world-frame rates at the ends
    rates0 = np.array([s0[3], s0[4], s0[5]])
    ratesf = np.array([sf[3], sf[4], sf[5]])
    if pl.kinematics == "rotated":
        for r_, psi in ((rates0, s0[2]), (ratesf, sf[2])):
            c, sn = np.cos(psi), np.sin(psi)
            r_[:2] = [c * r_[0] - sn * r_[1], sn * r_[0] + c * r_[1]]
    y = np.zeros((12, tau.size))
    acc = np.zeros((3, tau.size))
    jerk = np.zeros((3, tau.size))
    for i in range(3):
        p0, p1, v0, v1 = s0[i], sf[i], rates0[i] * tf, ratesf[i] * tf
        y[i] = h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1
        y[3 + i] = (d00 * p0 + d10 * v0 + d01 * p1 + d11 * v1) / tf
        acc[i] = (a00 * p0 + a10 * v0 + a01 * p1 + a11 * v1) / tf**2
        jerk[i] = (j00 * p0 + j10 * v0 + j01 * p1 + j11 * v1) / tf**3 * np.ones_like(tau)
    if pl.kinematics == "rotated":   # world velocity -> body velocity
        c, sn = np.cos(y[2]), np.sin(y[2])
        y[3], y[4] = c * y[3] + sn * y[4], -sn * y[3] + c * y[4]
    mdiag = np.array([pl.params.mass_kg, pl.params.mass_kg, pl.params.izz])
    bbt = np.diag(pl.B @ pl.B.T)
    y[9:12] = -(mdiag**2 / bbt)[:, None] * acc
    y[6:9] = (mdiag**2 / bbt)[:, None] * jerk
    return y


def _solve(problem: TrajectoryProblem, tau: np.ndarray, y_scaled: np.ndarray, bounded: bool,
           eps: float, cfg: TrajectoryConfig, tol: float | None = None) -> _Stage:
    S = scales(problem)
    tf, pl, tmax = problem.tf, problem.plant, problem.thrust_max
    b0, bf = problem.state0 / S[:6], problem.statef / S[:6]

    def fun(_tau: np.ndarray, ys: np.ndarray) -> np.ndarray:
        y = ys * S[:, None]
        dy = pmp.augmented_rhs(pl, y.T, tmax, bounded, eps).T
        return tf * dy / S[:, None]

    def bc(ya: np.ndarray, yb: np.ndarray) -> np.ndarray:
        return np.concatenate([ya[:6] - b0, yb[:6] - bf])

    with np.errstate(over="ignore", invalid="ignore"), single_blas():
        tol = cfg.bvp_tol if tol is None else tol
        sol = solve_bvp(fun, bc, tau, y_scaled, tol=tol, max_nodes=cfg.max_nodes, bc_tol=tol)
    return _Stage(sol, eps, bounded, bool(sol.success), str(sol.message))


def solve_tpbvp(problem: TrajectoryProblem, cfg: TrajectoryConfig | None = None,
                direct_cost: float | None = None) -> TrajectoryResult:
    """Minimum-energy transfer by the indirect method (PMP + solve_bvp).

    Parameters
    ----------
    problem : TrajectoryProblem
        ``thrust_max=None`` solves the unbounded problem.
    cfg : TrajectoryConfig, optional
        Mesh, tolerances, continuation schedule, output samples.
    direct_cost : float, optional
        A direct-method cost to store beside (see :func:`solve` for both at once).

    Returns
    -------
    TrajectoryResult
        ``converged`` is False, with the reason in ``message``, when solve_bvp fails
        at any stage or the propagated end state misses the target by more than
        ``cfg.final_tol``.
    """
    cfg = cfg or TrajectoryConfig()
    t_start = time.perf_counter()
    S = scales(problem)
    tau = np.linspace(0.0, 1.0, cfg.nodes)
    stages: list[str] = []
    # (1) unbounded problem from the paper's guess; fall back to the closed-form guess
    st = None
    for name, guess in (("paper", paper_guess), ("double-integrator", double_integrator_guess)):
        st = _solve(problem, tau, guess(problem, tau) / S[:, None], False, 0.0, cfg)
        stages.append(f"unbounded from {name} guess: {'ok' if st.success else st.message}")
        if st.success:
            break
    assert st is not None
    last_ok = st if st.success else None
    failure = None if st.success else f"unbounded TPBVP failed: {st.message}"
    n_cont = 0
    tmin = problem.min_time_bound()
    if problem.bounded and cfg.precheck and problem.tf < tmin:
        failure = (f"infeasible: tf = {problem.tf:.4g} s is below the minimum time "
                   f"{tmin:.4g} s that Tmax = {problem.thrust_max:.4g} N allows for this "
                   f"move (|F| <= Tmax max_n sum_i max(0, e_i.n)); bounded TPBVP not "
                   f"attempted; the arrays are the unbounded solution")
        stages.append("precheck: infeasible")
    elif problem.bounded and last_ok is not None:
        lam = last_ok.sol.y[6:] * S[6:, None]
        peak = float(np.max(np.abs(pmp.unconstrained_thrust(problem.plant, lam.T))))
        # the smoothing width is relative to the thrusts actually used, never wider than
        # Tmax: a wide softplus compresses the authority (sat -> Tmax/2 as eps -> inf)
        peak = max(min(peak, problem.thrust_max), 1e-12)
        eps_seq = list(np.geomspace(cfg.eps_start * peak, cfg.eps_end * peak,
                                    cfg.continuation_steps))
        eps_prev = np.inf
        i = 0
        bisections = 0
        while i < len(eps_seq):
            eps = float(eps_seq[i])
            tol_i = cfg.bvp_tol if i == len(eps_seq) - 1 else max(cfg.bvp_tol, 1e-6)
            st = _solve(problem, last_ok.sol.x, last_ok.sol.y, True, eps, cfg, tol_i)
            n_cont += 1
            if st.success:
                last_ok, eps_prev, i, bisections = st, eps, i + 1, 0
                continue
            if bisections >= 4:
                last = "none" if not np.isfinite(eps_prev) else f"{eps_prev:.3g} N"
                failure = (f"smoothed-clip continuation stalled at eps = {eps:.3g} N "
                           f"(last solved eps: {last}): {st.message}")
                break
            bisections += 1
            # first step failed: sharpen (more authority); later: halve the log-step
            mid = eps / 4.0 if not np.isfinite(eps_prev) else np.sqrt(eps * eps_prev)
            eps_seq.insert(i, float(mid))
        stages.append(f"continuation: {n_cont} solves, smallest eps "
                      f"{last_ok.eps if last_ok.bounded else float('nan'):.3g} N")
        if failure is None and cfg.polish:
            pol = _solve(problem, last_ok.sol.x, last_ok.sol.y, True, 0.0, cfg)
            stages.append(f"exact-clip polish: {'ok' if pol.success else pol.message}")
            if pol.success:
                last_ok = pol
    elapsed = time.perf_counter() - t_start
    return _finish(problem, cfg, last_ok if last_ok is not None else st, failure, stages,
                   direct_cost, elapsed)


def _finish(problem: TrajectoryProblem, cfg: TrajectoryConfig, st: _Stage,
            failure: str | None, stages: list[str], direct_cost: float | None,
            elapsed: float) -> TrajectoryResult:
    S = scales(problem)
    pl, tf = problem.plant, problem.tf
    sol = st.sol

    def thrust_fn(t: float | np.ndarray) -> np.ndarray:
        lam = (sol.sol(np.asarray(t) / tf)[6:].T * S[6:])
        return pmp.optimal_thrust(pl, lam, problem.thrust_max, st.bounded, st.eps)

    t = np.linspace(0.0, tf, cfg.samples)
    y = (sol.sol(t / tf) * S[:, None]).T
    thrusts = thrust_fn(t)
    # a residual jump in the thrust at a clip corner is handled by DOP853's step control
    prop = propagate(pl, problem.state0, thrust_fn, tf, t_eval=t)
    resid = prop.final_state - problem.statef
    err = float(np.max(np.abs(resid)))
    ynodes = (sol.y * S[:, None]).T
    H = pmp.optimal_hamiltonian(pl, ynodes[:, :6], ynodes[:, 6:], problem.thrust_max,
                                st.bounded, st.eps)
    spread = hamiltonian_spread(H)
    msgs = []
    converged = failure is None and st.success
    if failure is not None:
        msgs.append(failure)
    elif not st.success:
        msgs.append(f"solve_bvp: {st.message}")
    if converged and err > cfg.final_tol:
        converged = False
        msgs.append(f"forward propagation misses the end state by {err:.3g} "
                    f"(> final_tol {cfg.final_tol:.3g})")
    if not converged and problem.bounded and "precheck" not in " ".join(stages):
        tmin = problem.min_time_bound()
        if problem.tf < tmin:
            msgs.append(f"infeasible: tf = {problem.tf:.4g} s is below the minimum time "
                        f"{tmin:.4g} s that Tmax = {problem.thrust_max:.4g} N allows for "
                        f"this move (|F| <= Tmax * max_n sum max(0, e_i.n))")
        else:
            msgs.append(f"(tf is above the force-limited minimum time {tmin:.4g} s, "
                        f"so infeasibility is not proven)")
    if converged:
        kind = "bounded" if problem.bounded else "unbounded"
        how = ("exact clip" if st.eps == 0.0 else f"smoothed clip eps = {st.eps:.3g} N") \
            if st.bounded else "H_T = 0"
        msgs.append(f"converged: {kind} {pl.kinematics} TPBVP, {sol.x.size} nodes, {how}")
    extras = {
        "nodes": int(sol.x.size),
        "stages": stages,
        "eps_final_N": st.eps if st.bounded else None,
        "rms_residual_max": float(np.max(sol.rms_residuals)) if sol.rms_residuals.size else None,
        "hamiltonian_mean_N2": float(np.mean(H)),
        "propagated_states_max_dev": float(np.max(np.abs(prop.states - y[:, :6]))),
        "solve_s": elapsed,
        "kinematics": pl.kinematics,
        "tf_s": tf,
        "thrust_max_N": problem.thrust_max,
    }
    return TrajectoryResult(
        cost=prop.energy, converged=converged, message="; ".join(msgs),
        final_state_error=err, hamiltonian_spread=spread,
        min_thrust=float(np.min(thrusts)), max_thrust=float(np.max(thrusts)),
        direct_cost=direct_cost, t=t, states=y[:, :6], thrusts=thrusts,
        objective="energy", method="indirect", fuel=prop.fuel, energy=prop.energy,
        final_state_residual=resid, extras=extras, propagated_states=prop.states)
