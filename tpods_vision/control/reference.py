"""Reference trajectories for the controllers.

``Reference.at(t)`` returns ``(x_ref, accel_ff)``:

* ``x_ref`` (6,): a dynamics.py state (x, y, psi [world, m, rad], u, v, r [body
  velocities of the reference at heading psi_ref, m/s, rad/s]);
* ``accel_ff`` (3,): world-frame (ax, ay, alpha) [m/s^2, rad/s^2] of the reference,
  zeros when it has none.

``smooth`` says whether the reference is dynamically consistent (its velocities and
accelerations are its derivatives). A ``constant`` reference is not: starting from
another pose it is a step, which the tracker shapes itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tpods_vision.model.dynamics import Plant


def _rot(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True, eq=False)
class Reference:
    """A pose reference (see the module docstring for the returned quantities).

    Build with :meth:`constant`, :meth:`sine` or :meth:`from_samples`.
    """

    kind: str
    pose: np.ndarray                      # constant pose / sine offset (3,)
    amplitude: np.ndarray | None = None   # sine amplitude (3,) [m, m, rad]
    period_s: float = 0.0
    phase: np.ndarray | None = None       # sine phase (3,) [rad]
    t_s: np.ndarray | None = None         # samples: times (K,)
    states: np.ndarray | None = None      # samples: states (K, 6)
    accels: np.ndarray | None = None      # samples: world accelerations (K, 3)

    @property
    def smooth(self) -> bool:
        """True when velocities/accelerations are the derivatives of the pose."""
        return self.kind != "constant"

    @staticmethod
    def constant(pose3) -> Reference:
        """Hold ``pose3 = (x, y, psi)`` [m, m, rad] with zero velocity."""
        p = np.asarray(pose3, dtype=np.float64).reshape(3)
        return Reference("constant", p)

    @staticmethod
    def sine(amplitude, period_s: float, phase=(0.0, 0.0, 0.0),
             offset=(0.0, 0.0, 0.0)) -> Reference:
        """``pose_i(t) = offset_i + amplitude_i sin(2 pi t / period + phase_i)``.

        Parameters
        ----------
        amplitude : (3,) [m, m, rad]
        period_s : float [s]
        phase : (3,) [rad]
        offset : (3,) [m, m, rad]
        """
        if not period_s > 0:
            raise ValueError(f"sine period_s must be > 0, got {period_s}")
        return Reference("sine", np.asarray(offset, dtype=np.float64).reshape(3),
                         np.asarray(amplitude, dtype=np.float64).reshape(3), float(period_s),
                         np.asarray(phase, dtype=np.float64).reshape(3))

    @staticmethod
    def from_samples(t, states, thrusts=None, plant: Plant | None = None) -> Reference:
        """Piecewise-linear interpolation of sampled states (e.g. an optimal trajectory).

        Parameters
        ----------
        t : (K,) increasing times [s]
        states : (K, 6) dynamics.py states
        thrusts : (K, n) optional thrusts [N]; the feed-forward acceleration is then
            the plant's, ``a_w = R(psi) B T / m``, ``alpha = Mz / Izz``; otherwise it is
            the numerical derivative of the world-frame velocity.
        plant : Plant, optional (default module) used with ``thrusts``.
        """
        t = np.asarray(t, dtype=np.float64)
        s = np.asarray(states, dtype=np.float64)
        if t.ndim != 1 or t.size < 2 or np.any(np.diff(t) <= 0):
            raise ValueError("from_samples: t must be 1-D, >= 2 strictly increasing times")
        if s.shape != (t.size, 6):
            raise ValueError(f"from_samples: states must be ({t.size}, 6), got {s.shape}")
        c, sn = np.cos(s[:, 2]), np.sin(s[:, 2])
        if thrusts is not None:
            plant = plant or Plant()
            w = plant.wrench(np.asarray(thrusts, dtype=np.float64))
            if w.shape != (t.size, 3):
                raise ValueError(f"from_samples: thrusts must have {t.size} rows")
            fx, fy = w[:, 0] / plant.params.mass_kg, w[:, 1] / plant.params.mass_kg
            acc = np.stack([c * fx - sn * fy, sn * fx + c * fy, w[:, 2] / plant.params.izz], 1)
        else:
            vw = np.stack([c * s[:, 3] - sn * s[:, 4], sn * s[:, 3] + c * s[:, 4], s[:, 5]], 1)
            acc = np.gradient(vw, t, axis=0)
        return Reference("samples", s[-1, :3].copy(), t_s=t, states=s, accels=acc)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference state (6,) and world-frame feed-forward acceleration (3,) at ``t`` [s]."""
        if self.kind == "constant":
            return np.concatenate((self.pose, np.zeros(3))), np.zeros(3)
        if self.kind == "sine":
            w = 2.0 * np.pi / self.period_s
            arg = w * t + self.phase
            pose = self.pose + self.amplitude * np.sin(arg)
            vel_w = self.amplitude * w * np.cos(arg)
            acc = -self.amplitude * w**2 * np.sin(arg)
            vb = _rot(pose[2]).T @ vel_w[:2]
            return np.concatenate((pose, vb, vel_w[2:3])), acc
        ts = self.t_s
        if t <= ts[0]:
            return self.states[0].copy(), self.accels[0].copy()
        if t >= ts[-1]:
            last = self.states[-1].copy()
            return last, np.zeros(3)
        x = np.array([np.interp(t, ts, self.states[:, i]) for i in range(6)])
        a = np.array([np.interp(t, ts, self.accels[:, i]) for i in range(3)])
        return x, a
