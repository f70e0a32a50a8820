"""Results of the trajectory solvers and the reference handed to controllers."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


def _frozen(a: Any, shape_tail: tuple[int, ...] | None = None, name: str = "") -> np.ndarray:
    arr = np.array(a, dtype=np.float64)
    if shape_tail is not None and arr.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), "
                         f"got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class TrajectoryReference:
    """A state and feed-forward thrust history a controller can follow.

    Attributes
    ----------
    t : ndarray (N,)
        Sample times [s], increasing, from 0.
    states : ndarray (N, 6)
        Reference states (x, y, psi, u, v, r) [SI] at ``t``.
    thrusts : ndarray (N, 4)
        Feed-forward thrusts T1..T4 [N] at ``t``.
    """

    t: np.ndarray
    states: np.ndarray
    thrusts: np.ndarray

    def __post_init__(self) -> None:
        t = _frozen(self.t, (), "t") if np.ndim(self.t) == 1 else None
        if t is None or t.size < 2 or np.any(np.diff(t) <= 0):
            raise ValueError("t must be a 1-D increasing array of at least 2 times")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "states", _frozen(self.states, (6,), "states"))
        thr = np.asarray(self.thrusts, dtype=np.float64)
        if thr.ndim != 2:
            raise ValueError(f"thrusts must have shape (N, n), got {thr.shape}")
        object.__setattr__(self, "thrusts", _frozen(thr))
        if self.states.shape[0] != t.size or self.thrusts.shape[0] != t.size:
            raise ValueError("t, states and thrusts must have the same number of samples")

    @property
    def tf(self) -> float:
        """Final time [s]."""
        return float(self.t[-1])

    def state_at(self, time: float | np.ndarray) -> np.ndarray:
        """Reference state at ``time`` [s] (linear interpolation, held past the ends)."""
        time = np.asarray(time, dtype=np.float64)
        return np.stack([np.interp(time, self.t, self.states[:, i]) for i in range(6)], -1)

    def thrust_at(self, time: float | np.ndarray) -> np.ndarray:
        """Feed-forward thrust at ``time`` [s] (linear interpolation; zero past tf)."""
        time = np.asarray(time, dtype=np.float64)
        out = np.stack([np.interp(time, self.t, self.thrusts[:, i])
                        for i in range(self.thrusts.shape[1])], -1)
        return np.where((time > self.t[-1])[..., None], 0.0, out)

    def __iter__(self):
        """Unpack as ``t, states, thrusts = ref``."""
        return iter((self.t, self.states, self.thrusts))


@dataclass(frozen=True, eq=False)
class TrajectoryResult:
    """An optimal transfer and its checks.

    Attributes
    ----------
    cost : float
        Objective of the solution: energy int 1/2 |T|^2 dt [N^2 s] or fuel
        int sum T dt [N s], from forward propagation of its thrust history.
    converged : bool
        Solver success and the checks passed (end state within ``final_tol``).
    message : str
        What happened; on failure, why.
    final_state_error : float
        max |s(tf) - sf| over the 6 components [SI] after forward propagation of the
        thrust history with solve_ivp (rtol 1e-10).
    hamiltonian_spread : float or None
        max H - min H [N^2] along the solution (H is autonomous, so it should be 0);
        ``None`` for the direct method (no costates).
    min_thrust, max_thrust : float
        Extremes of the thrust history [N].
    direct_cost : float or None
        Cost of the same problem by the direct method (None if not run).
    t : ndarray (N,)
    states : ndarray (N, 6)
    thrusts : ndarray (N, 4)
    objective : str
        "energy" or "fuel".
    method : str
        "indirect" (TPBVP) or "direct".
    fuel : float
        int sum |T| dt [N s] of this thrust history (the cold-gas budget; |T| only
        matters for the unbounded solution, whose negative thrusts are not physical).
    energy : float
        int 1/2 |T|^2 dt [N^2 s] of this thrust history.
    final_state_residual : ndarray (6,)
        s(tf) - sf after forward propagation [SI].
    extras : dict
        Solver details (mesh size, continuation steps, timings, ...).
    propagated_states : ndarray (N, 6) or None
        States at ``t`` from forward propagation of the thrust history (the check).
    """

    cost: float
    converged: bool
    message: str
    final_state_error: float
    hamiltonian_spread: float | None
    min_thrust: float
    max_thrust: float
    direct_cost: float | None
    t: np.ndarray
    states: np.ndarray
    thrusts: np.ndarray
    objective: str = "energy"
    method: str = "indirect"
    fuel: float = float("nan")
    energy: float = float("nan")
    final_state_residual: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    extras: dict = field(default_factory=dict)
    propagated_states: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.propagated_states is not None:
            object.__setattr__(self, "propagated_states",
                               _frozen(self.propagated_states, (6,), "propagated_states"))
        object.__setattr__(self, "t", _frozen(self.t))
        object.__setattr__(self, "states", _frozen(self.states, (6,), "states"))
        thr = np.asarray(self.thrusts, dtype=np.float64)
        if thr.ndim != 2:
            raise ValueError(f"thrusts must have shape (N, n), got {thr.shape}")
        object.__setattr__(self, "thrusts", _frozen(thr))
        object.__setattr__(self, "final_state_residual", _frozen(self.final_state_residual))

    def replace(self, **changes: Any) -> TrajectoryResult:
        """A copy with some fields changed."""
        import dataclasses

        return dataclasses.replace(self, **changes)

    def as_reference(self, dt: float | None = None) -> TrajectoryReference:
        """Reference (t, states, thrusts) for a controller.

        Parameters
        ----------
        dt : float, optional
            Resample on a uniform grid of step ``dt`` [s] (linear interpolation);
            default: the result's own samples.
        """
        ref = TrajectoryReference(self.t, self.states, self.thrusts)
        if dt is None:
            return ref
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        n = int(np.floor(ref.tf / dt + 1e-9))
        t = np.arange(n + 1) * dt
        return TrajectoryReference(t, ref.state_at(t), ref.thrust_at(t))

    def to_json(self) -> dict:
        """The ``tpods trajectory --json`` object (keys fixed by issue 4)."""
        return {
            "cost": self.cost,
            "converged": bool(self.converged),
            "final_state_error": self.final_state_error,
            "hamiltonian_spread": self.hamiltonian_spread,
            "min_thrust_N": self.min_thrust,
            "max_thrust_N": self.max_thrust,
            "direct_cost": self.direct_cost,
            "objective": self.objective,
            "method": self.method,
            "message": self.message,
            "fuel_Ns": self.fuel,
            "energy_N2s": self.energy,
            "final_state_residual": self.final_state_residual,
            "extras": self.extras,
            "t": self.t,
            "states": self.states,
            "thrusts": self.thrusts,
            "propagated_states": self.propagated_states,
        }
