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


def _kernel():
    """The compiled kernel (built on first use: numba is imported lazily)."""
    global _ADVANCE
    if _ADVANCE is not None:
        return _ADVANCE
    import math

    from numba import njit

    @njit(cache=True, nogil=True)
    def segment(e, h, vm, t_o, t_c, x, coil):
        x0 = x[e]
        if vm == 0:
            return x0 * h
        if vm == 1:
            rate = 1.0 / max(t_o, 1e-300) if coil[e] else -1.0 / max(t_c, 1e-300)
            dx = rate * h if h > 0 else 0.0
            x1 = min(max(x0 + dx, 0.0), 1.0)
            x[e] = x1
            return 0.5 * (x0 + x1) * h
        tau = (t_o if coil[e] else t_c) / 3.0
        c = 1.0 if coil[e] else 0.0
        safe = tau if tau > 0 else 1.0
        ex = math.exp(-h / safe) if tau > 0 else 0.0
        x[e] = c + (x0 - c) * ex
        return c * h + (x0 - c) * (safe * (1.0 - ex) if tau > 0 else 0.0)

    @njit(cache=True, nogil=True)
    def valve_event(e, tnow, vm, t_o, t_c, x, coil, next_valve):
        if vm == 0:
            if coil[e] and x[e] < 0.5:
                next_valve[e] = tnow + t_o
            elif (not coil[e]) and x[e] >= 0.5:
                next_valve[e] = tnow + t_c
            else:
                next_valve[e] = np.inf
        elif vm == 1:
            if coil[e] and x[e] < 1.0:
                next_valve[e] = tnow + (1.0 - x[e]) * t_o
            elif (not coil[e]) and x[e] > 0.0:
                next_valve[e] = tnow + x[e] * t_c
            else:
                next_valve[e] = np.inf
        else:
            next_valve[e] = np.inf

    @njit(cache=True, nogil=True)
    def cos_sin_small(d):
        q = d * d
        c = 1.0 - q / 2.0 * (1.0 - q / 12.0 * (1.0 - q / 30.0 * (1.0 - q / 56.0
                                                                  * (1.0 - q / 90.0))))
        sn = d * (1.0 - q / 6.0 * (1.0 - q / 20.0 * (1.0 - q / 42.0 * (1.0 - q / 72.0
                                                                        * (1.0 - q / 110.0)))))
        return c, sn

    @njit(cache=True, nogil=True)
    def advance(nsteps, dt, t, eps, p, grid0, vm, t_o, t_c, tmax, t_l,
                duty, kk, next_bd, next_off, coil, x, next_valve, impulse, open_s, alive,
                states, B, mass, izz, rotated, out):
        M, nt = duty.shape
        E = M * nt
        duty, kk, next_bd, next_off = (duty.reshape(E), kk.reshape(E), next_bd.reshape(E),
                                       next_off.reshape(E))
        coil, x, next_valve = coil.reshape(E), x.reshape(E), next_valve.reshape(E)
        impulse, open_s, alive = impulse.reshape(E), open_s.reshape(E), alive.reshape(E)
        x_int = np.zeros(E)
        tc = np.zeros(E)
        mean = np.zeros((M, nt))
        w = np.zeros((M, 3))
        h = 0.5 * dt
        d6 = dt / 6.0
        for step in range(nsteps):
            t_end = t + dt
            emin = np.inf
            for e in range(E):
                emin = min(emin, next_bd[e], next_off[e], next_valve[e])
            if t_l >= t_end - eps and emin >= t_end - eps:
                for e in range(E):       # no event inside the step: one segment
                    x_int[e] = segment(e, dt, vm, t_o, t_c, x, coil)
            else:
                for e in range(E):
                    tc[e] = t
                    x_int[e] = 0.0
                for _ in range(100000):
                    for e in range(E):
                        te = min(min(min(t_l, next_bd[e]), min(next_off[e], next_valve[e])),
                                 t_end)
                        te = max(te, tc[e])
                        x_int[e] += segment(e, te - tc[e], vm, t_o, t_c, x, coil)
                        tc[e] = te
                    any_live = False
                    for e in range(E):
                        if not tc[e] < t_end - eps:
                            continue
                        any_live = True
                        if next_bd[e] <= tc[e] + eps:          # PWM boundary
                            d = duty[e]
                            new_coil = d > 0.0
                            kk[e] = kk[e] + 1.0
                            next_off[e] = tc[e] + d * p if (d > 0.0 and d < 1.0) else np.inf
                            next_bd[e] = grid0 + (kk[e] + 1.0) * p
                            changed = new_coil != coil[e]
                            coil[e] = new_coil
                            if changed:
                                valve_event(e, tc[e], vm, t_o, t_c, x, coil, next_valve)
                        if next_off[e] <= tc[e] + eps:         # off edge
                            changed = coil[e]
                            coil[e] = False
                            next_off[e] = np.inf
                            if changed:
                                valve_event(e, tc[e], vm, t_o, t_c, x, coil, next_valve)
                        if next_valve[e] <= tc[e] + eps:       # valve switched / end stop
                            x[e] = 1.0 if coil[e] else 0.0
                            next_valve[e] = np.inf
                    if not any_live:
                        break
            for e in range(E):
                if not alive[e]:
                    x[e] = 0.0
                imp = x_int[e] * tmax if alive[e] else 0.0
                impulse[e] += imp
                open_s[e] += x_int[e] if alive[e] else 0.0
                mean[e // nt, e % nt] = imp / dt
            t = t_end
            # rigid bodies: Plant._rk4_block
            for i in range(M):
                for k in range(3):
                    acc = 0.0
                    for j in range(nt):
                        acc += mean[i, j] * B[k, j]
                    w[i, k] = acc
            big = 0.0
            for i in range(M):
                r = states[i, 5]
                r2 = r + h * (w[i, 2] / izz)
                big = max(big, abs(h * r), abs(h * r2))
            for i in range(M):
                px, py, psi, u, v, r = (states[i, 0], states[i, 1], states[i, 2],
                                        states[i, 3], states[i, 4], states[i, 5])
                ax = w[i, 0] / mass
                ay = w[i, 1] / mass
                al = w[i, 2] / izz
                r2 = r + h * al
                r4 = r + dt * al
                c1 = s1 = c2 = s2 = c3 = s3 = c4 = s4 = 0.0
                if rotated:
                    c1, s1 = math.cos(psi), math.sin(psi)
                    d2, d3 = h * r, h * r2
                    if big < 0.1:
                        cd2, sd2 = cos_sin_small(d2)
                        cd3, sd3 = cos_sin_small(d3)
                    else:
                        cd2, sd2, cd3, sd3 = math.cos(d2), math.sin(d2), math.cos(d3), \
                            math.sin(d3)
                    cd4, sd4 = cd3 * cd3 - sd3 * sd3, 2.0 * sd3 * cd3
                    c2, s2 = c1 * cd2 - s1 * sd2, s1 * cd2 + c1 * sd2
                    c3, s3 = c1 * cd3 - s1 * sd3, s1 * cd3 + c1 * sd3
                    c4, s4 = c1 * cd4 - s1 * sd4, s1 * cd4 + c1 * sd4
                acc_x = acc_y = acc_u = acc_v = 0.0
                pu, pv = u, v
                for st in range(4):
                    if st == 0:
                        cw, rs, nxt, c, sn = 1.0, r, h, c1, s1
                    elif st == 1:
                        cw, rs, nxt, c, sn = 2.0, r2, h, c2, s2
                    elif st == 2:
                        cw, rs, nxt, c, sn = 2.0, r2, dt, c3, s3
                    else:
                        cw, rs, nxt, c, sn = 1.0, r4, 0.0, c4, s4
                    if rotated:
                        dx, dy = pu * c - pv * sn, pu * sn + pv * c
                    else:
                        dx, dy = pu, pv
                    du = ax + rs * pv
                    dv = ay - rs * pu
                    acc_x = acc_x + cw * dx
                    acc_y = acc_y + cw * dy
                    acc_u = acc_u + cw * du
                    acc_v = acc_v + cw * dv
                    if nxt != 0.0:
                        pu, pv = u + nxt * du, v + nxt * dv
                states[i, 0] = px + d6 * acc_x
                states[i, 1] = py + d6 * acc_y
                states[i, 2] = psi + d6 * (r + 4.0 * r2 + r4)
                states[i, 3] = u + d6 * acc_u
                states[i, 4] = v + d6 * acc_v
                states[i, 5] = r4
                for q in range(6):
                    out[step, i, q] = states[i, q]
        return t

    _ADVANCE = advance
    return advance


_ADVANCE = None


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
    kern = _kernel()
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
