"""Planar rigid-body dynamics of a TPODS module.

State ``s = (x, y, psi, u, v, r)``: world position x, y [m] of the body origin in
the table frame W, heading psi [rad] (rotation of B about W's z axis), body-frame
velocity u, v [m/s] (along B's x and y axes) and yaw rate r [rad/s].
Input: thrusts T (N), mapped to the body wrench (Fx, Fy, Mz) = B T.

Equations (``kinematics="rotated"``, the correct model)::

    x'   = u cos psi - v sin psi
    y'   = u sin psi + v cos psi
    psi' = r
    u'   = Fx / m + r v
    v'   = Fy / m - r u
    r'   = Mz / Izz

``kinematics="paper"`` reproduces the paper's equations (x' = u, y' = v), which
are right only at psi = 0 (departure from the paper, see docs/conventions.md).
All functions broadcast over leading axes: states (..., 6), thrusts (..., n).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np

from tpods_vision.model.params import ModuleParams
from tpods_vision.model.thrusters import ThrusterConfig, x_config

Kinematics = Literal["rotated", "paper"]
STATE_NAMES = ("x", "y", "psi", "u", "v", "r")


@dataclass(frozen=True)
class Plant:
    """A module's rigid-body model: parameters, thruster geometry, kinematics."""

    params: ModuleParams = field(default_factory=ModuleParams)
    thrusters: ThrusterConfig = field(default_factory=x_config)
    kinematics: Kinematics = "rotated"
    #: the unrolled single-module RK4 (False: its tuple-form reference; same bits)
    unrolled_step: ClassVar[bool] = True

    def __post_init__(self) -> None:
        if self.kinematics not in ("rotated", "paper"):
            raise ValueError(f"kinematics must be 'rotated' or 'paper', got {self.kinematics!r}")

    @property
    def B(self) -> np.ndarray:
        """Force/moment matrix (3 x n) of the thruster configuration."""
        return self.thrusters.matrix

    def wrench(self, thrust: np.ndarray) -> np.ndarray:
        """Body wrench (Fx, Fy, Mz) [N, N, N m] for thrusts (..., n) [N]."""
        return np.asarray(thrust, dtype=np.float64) @ self.B.T

    def f(self, state: np.ndarray, thrust: np.ndarray) -> np.ndarray:
        """State derivative s' = f(s, T); shapes (..., 6) and (..., n) -> (..., 6)."""
        s = np.asarray(state, dtype=np.float64)
        w = self.wrench(thrust)
        return self.f_wrench(s, w)

    def f_wrench(self, s: np.ndarray, w: np.ndarray) -> np.ndarray:
        """State derivative for a given body wrench (..., 3)."""
        psi, u, v, r = s[..., 2], s[..., 3], s[..., 4], s[..., 5]
        out = np.empty(np.broadcast_shapes(s.shape, w.shape[:-1] + (6,)))
        if self.kinematics == "rotated":
            c, sn = np.cos(psi), np.sin(psi)
            out[..., 0] = u * c - v * sn
            out[..., 1] = u * sn + v * c
        else:
            out[..., 0] = u
            out[..., 1] = v
        out[..., 2] = r
        out[..., 3] = w[..., 0] / self.params.mass_kg + r * v
        out[..., 4] = w[..., 1] / self.params.mass_kg - r * u
        out[..., 5] = w[..., 2] / self.params.izz
        return out

    def step(self, state: np.ndarray, thrust: np.ndarray, dt: float) -> np.ndarray:
        """One classical RK4 step of length ``dt`` [s] with thrust held constant."""
        s = np.asarray(state, dtype=np.float64)
        w = self.wrench(thrust)
        if s.ndim == 1:
            if not self.unrolled_step:
                return self._step_single_reference(s, w, dt)
            return self._step_single(s, w, dt)
        k1 = self.f_wrench(s, w)
        k2 = self.f_wrench(s + 0.5 * dt * k1, w)
        k3 = self.f_wrench(s + 0.5 * dt * k2, w)
        k4 = self.f_wrench(s + dt * k3, w)
        return s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def _step_single(self, s: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
        """RK4 for one module in plain floats (the closed loop's hot path; same maths
        as :meth:`f_wrench`, without numpy's per-call overhead), unrolled: every
        stage is the same floating-point operations in the same order as
        :meth:`_step_single_reference` (the same bits, tests/test_dynamics.py), only
        without building tuples (x and y do not enter f)."""
        m = self.params.mass_kg
        w0, w1, w2 = w.tolist()
        ax, ay, al = w0 / m, w1 / m, w2 / self.params.izz
        x, y, psi, u, v, r = s.tolist()
        h = 0.5 * dt
        if self.kinematics == "rotated":
            cos, sin = math.cos, math.sin
            c, sn = cos(psi), sin(psi)
            k1x, k1y = u * c - v * sn, u * sn + v * c
            k1u, k1v = ax + r * v, ay - r * u
            p2, u2, v2, r2 = psi + h * r, u + h * k1u, v + h * k1v, r + h * al
            c, sn = cos(p2), sin(p2)
            k2x, k2y = u2 * c - v2 * sn, u2 * sn + v2 * c
            k2u, k2v = ax + r2 * v2, ay - r2 * u2
            p3, u3, v3, r3 = psi + h * r2, u + h * k2u, v + h * k2v, r + h * al
            c, sn = cos(p3), sin(p3)
            k3x, k3y = u3 * c - v3 * sn, u3 * sn + v3 * c
            k3u, k3v = ax + r3 * v3, ay - r3 * u3
            p4, u4, v4, r4 = psi + dt * r3, u + dt * k3u, v + dt * k3v, r + dt * al
            c, sn = cos(p4), sin(p4)
            k4x, k4y = u4 * c - v4 * sn, u4 * sn + v4 * c
        else:
            k1x, k1y = u, v
            k1u, k1v = ax + r * v, ay - r * u
            u2, v2, r2 = u + h * k1u, v + h * k1v, r + h * al
            k2x, k2y = u2, v2
            k2u, k2v = ax + r2 * v2, ay - r2 * u2
            u3, v3, r3 = u + h * k2u, v + h * k2v, r + h * al
            k3x, k3y = u3, v3
            k3u, k3v = ax + r3 * v3, ay - r3 * u3
            u4, v4, r4 = u + dt * k3u, v + dt * k3v, r + dt * al
            k4x, k4y = u4, v4
        k4u, k4v = ax + r4 * v4, ay - r4 * u4
        d6 = dt / 6.0
        return np.array([x + d6 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
                         y + d6 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y),
                         psi + d6 * (r + 2.0 * r2 + 2.0 * r3 + r4),
                         u + d6 * (k1u + 2.0 * k2u + 2.0 * k3u + k4u),
                         v + d6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
                         r + d6 * (al + 2.0 * al + 2.0 * al + al)])

    def _step_single_reference(self, s: np.ndarray, w: np.ndarray, dt: float
                               ) -> np.ndarray:
        """The tuple form of :meth:`_step_single` (kept as its bit-for-bit reference)."""
        ax, ay = float(w[0]) / self.params.mass_kg, float(w[1]) / self.params.mass_kg
        al = float(w[2]) / self.params.izz
        rotated = self.kinematics == "rotated"

        def f(x):
            _, _, psi, u, v, r = x
            if rotated:
                c, sn = math.cos(psi), math.sin(psi)
                return (u * c - v * sn, u * sn + v * c, r, ax + r * v, ay - r * u, al)
            return (u, v, r, ax + r * v, ay - r * u, al)

        x0 = tuple(float(v) for v in s)
        k1 = f(x0)
        k2 = f(tuple(a + 0.5 * dt * b for a, b in zip(x0, k1, strict=True)))
        k3 = f(tuple(a + 0.5 * dt * b for a, b in zip(x0, k2, strict=True)))
        k4 = f(tuple(a + dt * b for a, b in zip(x0, k3, strict=True)))
        return np.array([a + dt / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                         for a, b1, b2, b3, b4 in zip(x0, k1, k2, k3, k4, strict=True)])

    def step_batch(self, states: np.ndarray, thrust: np.ndarray, dt: float,
                   chunk: int = 2048) -> np.ndarray:
        """RK4 step of many modules at once: the same result as :meth:`step` (to a few
        ulp), faster for large batches (Monte Carlo).

        Parameters
        ----------
        states : ndarray, shape (..., 6)
            States (x, y, psi, u, v, r) [m, m, rad, m/s, m/s, rad/s].
        thrust : ndarray, shape (..., n) or (n,)
            Thrusts [N], held over the step.
        dt : float
            Step [s].
        chunk : int
            Modules per block (keeps the temporaries in cache).

        Notes
        -----
        The maths is classical RK4 on ``f_wrench``, re-arranged: since r' = Mz/Izz is
        constant over the step, the stage yaw rates are r, r + dt/2 a, r + dt/2 a and
        r + dt a, and the stage headings are psi + d with d2 = dt/2 r,
        d3 = dt/2 (r + dt/2 a), d4 = 2 d3. cos/sin of the stage headings come from
        cos/sin psi by the angle-addition formulas, with cos/sin d from their Taylor
        series to degree 10/11 when |d| < 0.1 rad (truncation < 1e-21) and from
        numpy otherwise: two transcendental evaluations per module instead of eight.
        """
        s = np.asarray(states, dtype=np.float64)
        w = self.wrench(thrust)
        shp = np.broadcast_shapes(s.shape[:-1], w.shape[:-1])
        flat_s = np.broadcast_to(s, shp + (6,)).reshape(-1, 6)
        flat_w = np.broadcast_to(w, shp + (3,)).reshape(-1, 3)
        out = np.empty_like(flat_s)
        for i in range(0, flat_s.shape[0], max(int(chunk), 1)):
            out[i:i + chunk] = self._rk4_block(flat_s[i:i + chunk], flat_w[i:i + chunk], dt)
        return out.reshape(shp + (6,))

    def _rk4_block(self, s: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
        x, y, psi, u, v, r = (np.ascontiguousarray(c) for c in s.T)
        ax = w[:, 0] / self.params.mass_kg
        ay = w[:, 1] / self.params.mass_kg
        al = w[:, 2] / self.params.izz
        h = 0.5 * dt
        r2 = r + h * al
        r4 = r + dt * al
        rotated = self.kinematics == "rotated"
        if rotated:
            c1, s1 = np.cos(psi), np.sin(psi)
            d2, d3 = h * r, h * r2
            big = max(float(np.max(np.abs(d2), initial=0.0)),
                      float(np.max(np.abs(d3), initial=0.0)))
            if big < 0.1:
                cd2, sd2 = _cos_sin_small(d2)
                cd3, sd3 = _cos_sin_small(d3)
            else:
                cd2, sd2, cd3, sd3 = np.cos(d2), np.sin(d2), np.cos(d3), np.sin(d3)
            cd4, sd4 = cd3 * cd3 - sd3 * sd3, 2.0 * sd3 * cd3
            cs = ((c1, s1), (c1 * cd2 - s1 * sd2, s1 * cd2 + c1 * sd2),
                  (c1 * cd3 - s1 * sd3, s1 * cd3 + c1 * sd3),
                  (c1 * cd4 - s1 * sd4, s1 * cd4 + c1 * sd4))
        acc_x = acc_y = acc_u = acc_v = 0.0
        pu, pv = u, v
        stages = ((1.0, r, h), (2.0, r2, h), (2.0, r2, dt), (1.0, r4, 0.0))
        for i, (cw, rs, nxt) in enumerate(stages):
            if rotated:
                c, sn = cs[i]
                dx, dy = pu * c - pv * sn, pu * sn + pv * c
            else:
                dx, dy = pu, pv
            du = ax + rs * pv
            dv = ay - rs * pu
            acc_x = acc_x + cw * dx
            acc_y = acc_y + cw * dy
            acc_u = acc_u + cw * du
            acc_v = acc_v + cw * dv
            if nxt:
                pu, pv = u + nxt * du, v + nxt * dv
        d6 = dt / 6.0
        out = np.empty((x.shape[0], 6))
        out[:, 0] = x + d6 * acc_x
        out[:, 1] = y + d6 * acc_y
        out[:, 2] = psi + d6 * (r + 4.0 * r2 + r4)
        out[:, 3] = u + d6 * acc_u
        out[:, 4] = v + d6 * acc_v
        out[:, 5] = r4
        return out

    def simulate(self, state0: np.ndarray, thrust_fn, t_end: float,
                 dt: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """Integrate from ``state0`` with thrust ``thrust_fn(t, state)`` held over each step.

        Returns
        -------
        t : ndarray, shape (K+1,)
        states : ndarray, shape (K+1, ..., 6)
        """
        n = int(round(t_end / dt))
        s = np.asarray(state0, dtype=np.float64)
        out = np.empty((n + 1,) + s.shape)
        out[0] = s
        for k in range(n):
            s = self.step(s, thrust_fn(k * dt, s), dt)
            out[k + 1] = s
        return np.arange(n + 1) * dt, out


def _cos_sin_small(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos d and sin d by their Taylor series to degree 10 / 11 (for |d| < 0.1 rad the
    first omitted terms are below 3e-21 and 1e-22: exact in float64)."""
    q = d * d
    c = 1.0 - q / 2.0 * (1.0 - q / 12.0 * (1.0 - q / 30.0 * (1.0 - q / 56.0 * (1.0 - q / 90.0))))
    sn = d * (1.0 - q / 6.0 * (1.0 - q / 20.0 * (1.0 - q / 42.0 * (1.0 - q / 72.0
                                                                    * (1.0 - q / 110.0)))))
    return c, sn


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles [rad] to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi
