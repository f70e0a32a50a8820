"""Compiled (numba, nogil, cached) fine-step loop of :func:`tpods_vision.model.batch.
advance_compiled`: the PWM / valve event loop of
:meth:`~tpods_vision.model.actuators.ThrusterBank.step` per thruster and
:meth:`~tpods_vision.model.dynamics.Plant.step_batch`'s RK4 per module (imported
lazily: numba only when the swarm loop uses it)."""

from __future__ import annotations

import math

import numpy as np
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

