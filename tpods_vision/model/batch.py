"""Batched plant step: N modules' rigid bodies advanced together as arrays.

The maths is :meth:`tpods_vision.model.dynamics.Plant.step` (classical RK4 of the
planar rigid body with the mean thrust of the step held constant over it; "rotated"
kinematics, see that module), written over structure-of-arrays state so that one call
advances every module of a swarm: each module may have its own mass, yaw inertia and
thruster geometry (force/moment matrix). Since r' = Mz / Izz is constant over a step,
the stage yaw rates are r, r + dt/2 a, r + dt/2 a, r + dt a and the stage headings
psi, psi + dt/2 r, psi + dt/2 (r + dt/2 a), psi + dt (r + dt/2 a): the same stage
values RK4 forms, so the result equals N calls of ``Plant.step`` to rounding.

:class:`BatchPlant` holds the per-module constants; :func:`step_batch` is the kernel;
:class:`BatchDynamics` couples it to one :class:`~tpods_vision.model.actuators.
ThrusterBank` over all modules (``batch=(N,)``), whose ``step`` gives each thruster's
mean thrust over the step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tpods_vision.model.dynamics import Plant


@dataclass(frozen=True)
class BatchPlant:
    """Constants of N plants as arrays.

    Attributes
    ----------
    B : (N, 3, n) force/moment matrices [N, N, N m per N of thrust].
    mass_kg : (N,) masses [kg].
    izz : (N,) yaw inertias [kg m^2].
    rotated : bool
        Kinematics "rotated" (True) or the paper's (False), the same for all.
    """

    B: np.ndarray
    mass_kg: np.ndarray
    izz: np.ndarray
    rotated: bool = True

    def __post_init__(self) -> None:
        B = np.asarray(self.B, dtype=np.float64)
        m = np.asarray(self.mass_kg, dtype=np.float64).reshape(-1)
        i = np.asarray(self.izz, dtype=np.float64).reshape(-1)
        if B.ndim != 3 or B.shape[1] != 3 or B.shape[0] != m.size or m.size != i.size:
            raise ValueError(f"BatchPlant: B must be (N, 3, n) with N masses and inertias, "
                             f"got B {B.shape}, mass {m.shape}, izz {i.shape}")
        if not (np.all(np.isfinite(B)) and np.all(m > 0) and np.all(i > 0)
                and np.all(np.isfinite(m)) and np.all(np.isfinite(i))):
            raise ValueError("BatchPlant: B must be finite, masses and inertias positive "
                             "and finite")
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "mass_kg", m)
        object.__setattr__(self, "izz", i)

    @property
    def n_modules(self) -> int:
        return int(self.mass_kg.size)

    @classmethod
    def of(cls, plants: Plant | Sequence[Plant], n: int | None = None) -> BatchPlant:
        """From one plant repeated ``n`` times, or a sequence of plants (one kinematics
        for all)."""
        if isinstance(plants, Plant):
            plants = [plants] * int(n if n is not None else 1)
        plants = list(plants)
        if not plants:
            raise ValueError("BatchPlant.of: no plants")
        kin = {p.kinematics for p in plants}
        if len(kin) > 1:
            raise ValueError(f"BatchPlant.of: mixed kinematics {sorted(kin)}")
        return cls(np.array([p.B for p in plants]),
                   np.array([p.params.mass_kg for p in plants]),
                   np.array([p.params.izz for p in plants]),
                   rotated=plants[0].kinematics == "rotated")

    def wrench(self, thrust: np.ndarray) -> np.ndarray:
        """Body wrenches (N, 3) for thrusts (N, n) [N]."""
        return (self.B @ np.asarray(thrust, dtype=np.float64)[:, :, None])[:, :, 0]


def step_batch(bp: BatchPlant, states: np.ndarray, thrust: np.ndarray, dt: float
               ) -> np.ndarray:
    """One RK4 step of every module: states (N, 6), mean thrusts (N, n) [N] -> (N, 6).

    State (x, y, psi, u, v, r) [m, m, rad, m/s, m/s, rad/s] as in
    :mod:`tpods_vision.model.dynamics`.
    """
    s = np.asarray(states, dtype=np.float64)
    if s.shape != (bp.n_modules, 6):
        raise ValueError(f"step_batch: states must be ({bp.n_modules}, 6), got {s.shape}")
    w = bp.wrench(thrust)
    x, y, psi, u, v, r = s.T
    ax = w[:, 0] / bp.mass_kg
    ay = w[:, 1] / bp.mass_kg
    al = w[:, 2] / bp.izz
    h = 0.5 * dt
    r2 = r + h * al                     # stage 2 and 3 yaw rate
    r4 = r + dt * al
    # stage 1
    du1, dv1 = ax + r * v, ay - r * u
    # stage 2
    u2, v2 = u + h * du1, v + h * dv1
    du2, dv2 = ax + r2 * v2, ay - r2 * u2
    # stage 3
    u3, v3 = u + h * du2, v + h * dv2
    du3, dv3 = ax + r2 * v3, ay - r2 * u3
    # stage 4
    u4, v4 = u + dt * du3, v + dt * dv3
    du4, dv4 = ax + r4 * v4, ay - r4 * u4
    out = np.empty_like(s)
    d6 = dt / 6.0
    if bp.rotated:
        p2 = psi + h * r
        p3 = psi + h * r2
        p4 = psi + dt * r2
        c = np.cos(np.stack([psi, p2, p3, p4]))
        sn = np.sin(np.stack([psi, p2, p3, p4]))
        us = np.stack([u, u2, u3, u4])
        vs = np.stack([v, v2, v3, v4])
        dx = us * c - vs * sn
        dy = us * sn + vs * c
        out[:, 0] = x + d6 * (dx[0] + 2.0 * dx[1] + 2.0 * dx[2] + dx[3])
        out[:, 1] = y + d6 * (dy[0] + 2.0 * dy[1] + 2.0 * dy[2] + dy[3])
    else:
        out[:, 0] = x + d6 * (u + 2.0 * u2 + 2.0 * u3 + u4)
        out[:, 1] = y + d6 * (v + 2.0 * v2 + 2.0 * v3 + v4)
    out[:, 2] = psi + d6 * (r + 4.0 * r2 + r4)
    out[:, 3] = u + d6 * (du1 + 2.0 * du2 + 2.0 * du3 + du4)
    out[:, 4] = v + d6 * (dv1 + 2.0 * dv2 + 2.0 * dv3 + dv4)
    out[:, 5] = r4
    return out


class BatchDynamics:
    """N modules' thruster chains and rigid bodies, one call per fine step.

    Parameters
    ----------
    bp : BatchPlant
    bank : ThrusterBank
        One bank with ``batch=(N,)`` (its ``step(dt)`` returns the mean thrust of each
        thruster over the step, (N, n)).
    states : (N, 6) initial states.
    """

    def __init__(self, bp: BatchPlant, bank, states: np.ndarray):
        self.bp = bp
        self.bank = bank
        self.states = np.array(states, dtype=np.float64).reshape(bp.n_modules, 6)

    def command(self, thrust_cmd: np.ndarray, t: float | None = None) -> None:
        """Latch thrust commands (N, n) [N] into every module's PWM."""
        self.bank.command(thrust_cmd, t)

    def step(self, dt: float) -> np.ndarray:
        """Advance every module by ``dt`` [s]; returns the new states (N, 6)."""
        mean = self.bank.step(dt)
        self.states = step_batch(self.bp, self.states, mean, dt)
        return self.states


# --------------------------------------------------------------------------------------
# Compiled fine-step loop: PWM / valve chain and rigid bodies of all modules over many
# 1 ms steps in one call (tpods_vision.swarm.runner between its sensing, delivery and
# controller steps).

_VALVE_CODE = {"delay": 0, "ramp": 1, "first-order": 2}


def compiled_supported(bank) -> bool:
    """Whether :func:`advance_compiled` models this bank: PWM mode without the lag, one
    batch dimension (``batch=(N,)``)."""
    cfg = bank.config
    return cfg.mode == "pwm" and not cfg.uses_lag and len(bank.shape) == 2


def advance_compiled(bank, plant: Plant, states: np.ndarray, nsteps: int, dt: float
                     ) -> np.ndarray:
    """``nsteps`` fine steps of ``bank.step(dt)`` then ``plant.step_batch`` (the runner's
    1 ms loop), compiled: the per-thruster event loop of :meth:`ThrusterBank.step`
    (fast path, PWM boundaries, off edges, valve events, the same order and
    tolerances) and :meth:`Plant.step_batch`'s RK4 per module, in one numba call.
    Returns the states after each step (nsteps, N, 6); ``bank`` is advanced in place.

    A pending command latch inside the span is not compiled: the steps that reach it
    are taken by ``bank.step`` / ``plant.step_batch`` themselves. Results equal those
    calls to rounding (the wrench's sum over thrusters in another order than BLAS's;
    tests/test_model_batch_compiled.py).
    """
    from tpods_vision.model.actuators import _EPS_T

    if not compiled_supported(bank):
        raise ValueError("advance_compiled: PWM mode without lag and batch=(N,) only")
    s = np.ascontiguousarray(states, dtype=np.float64).copy()
    out = np.empty((int(nsteps),) + s.shape)
    cfg = bank.config
    for name in ("_duty", "_k", "_next_bd", "_next_off", "_x", "_next_valve", "_impulse",
                 "_open_s"):
        a = getattr(bank, name)
        if not (a.flags.c_contiguous and a.flags.writeable and a.dtype == np.float64):
            setattr(bank, name, np.ascontiguousarray(a, dtype=np.float64).copy())
    for name in ("_coil", "_alive"):
        a = getattr(bank, name)
        if not (a.flags.c_contiguous and a.flags.writeable and a.dtype == np.bool_):
            setattr(bank, name, np.ascontiguousarray(a, dtype=np.bool_).copy())
    from tpods_vision.model._batch_kernels import advance as kern

    B = np.ascontiguousarray(plant.B, dtype=np.float64)
    done = 0
    while done < nsteps:
        t_l = float(bank._pend_t) if bank._pend_mask.any() else np.inf
        # steps whose end is not past the latch never apply it
        k = nsteps - done
        if np.isfinite(t_l):
            tt, k = bank.t, 0
            while k < nsteps - done and tt + dt <= t_l:
                tt += dt
                k += 1
        if k > 0:
            bank.t = kern(k, float(dt), float(bank.t), _EPS_T, float(cfg.period_s),
                          float(bank._grid0), _VALVE_CODE[cfg.valve_model],
                          float(cfg.valve_open_s), float(cfg.valve_close_s),
                          float(bank.thrust_max), t_l, bank._duty, bank._k, bank._next_bd,
                          bank._next_off, bank._coil, bank._x, bank._next_valve,
                          bank._impulse, bank._open_s, bank._alive, s, B,
                          float(plant.params.mass_kg), float(plant.params.izz),
                          plant.kinematics == "rotated", out[done:done + k])
            done += k
        else:                     # the step that applies the latch: the bank itself
            s = plant.step_batch(s, bank.step(dt), dt)
            out[done] = s
            done += 1
    return out


def warm_up_compiled(bank, plant: Plant) -> None:
    """Load (or compile) :func:`advance_compiled`'s kernel for ``bank``'s types without
    advancing anything (a zero-step call on copies): the one-time cost outside a run's
    loop."""
    import copy

    if compiled_supported(bank):
        advance_compiled(copy.deepcopy(bank), plant, np.zeros((bank.shape[0], 6)), 1, 1e-3)
