"""Prescribed (kinematic) motion of the target module."""

from __future__ import annotations

import numpy as np

from tpods_vision.closedloop.scenario import TargetMotion
from tpods_vision.geometry import rot2


class TargetTrajectory:
    """State of a carried target as a function of time.

    ``state(t)`` returns the dynamics.py state (x, y, psi, u, v, r) with body
    velocities consistent with the world-frame derivative of the pose:
    (u, v) = R(psi)^T (x', y'), r = psi'. The heading is held (r = 0) for
    ``static``, ``sine`` and ``circle``; a ``trajectory`` is sampled from the optimal
    solution (linear interpolation) and held at rest after its final time.
    """

    def __init__(self, motion: TargetMotion, state0: np.ndarray, plant=None):
        self.motion = motion
        self.state0 = np.asarray(state0, dtype=np.float64).copy()
        self._samples = None
        if motion.motion == "trajectory":
            from tpods_vision.model.dynamics import Plant
            from tpods_vision.trajectory import TrajectoryProblem, solve

            plant = plant or Plant()
            d = np.asarray(motion.trajectory_to, dtype=np.float64)
            goal = np.zeros(6)
            goal[:3] = self.state0[:3] + np.array([d[0], d[1], np.radians(d[2])])
            start = np.r_[self.state0[:3], np.zeros(3)]
            res = solve(TrajectoryProblem(plant, start, goal, motion.trajectory_tf_s,
                                          plant.params.thrust_max_N), direct=False)
            if not res.converged:
                raise ValueError(f"target trajectory: the optimal-trajectory solver did not "
                                 f"converge ({res.message})")
            self._samples = (np.asarray(res.t), np.asarray(res.states))

    def _world(self, t: float) -> tuple[np.ndarray, np.ndarray, float, float]:
        """World position (2,), world velocity (2,), heading and yaw rate at time t."""
        m, s0 = self.motion, self.state0
        p0, psi0 = s0[:2], s0[2]
        if m.motion == "static":
            return p0.copy(), np.zeros(2), psi0, 0.0
        w = 2.0 * np.pi / m.period_s
        if m.motion == "sine":
            a = np.asarray(m.amplitude_m)
            ph = np.radians(m.phase_deg)
            return p0 + a * np.sin(w * t + ph), a * w * np.cos(w * t + ph), psi0, 0.0
        if m.motion == "circle":
            r = m.radius_m
            p = p0 + r * np.array([np.cos(w * t) - 1.0, np.sin(w * t)])
            return p, r * w * np.array([-np.sin(w * t), np.cos(w * t)]), psi0, 0.0
        ts, xs = self._samples
        tc = float(np.clip(t, ts[0], ts[-1]))
        st = np.array([np.interp(tc, ts, xs[:, i]) for i in range(6)])
        if t > ts[-1]:
            st[3:] = 0.0
        return st[:2], rot2(st[2]) @ st[3:5], st[2], st[5]

    def accel_body(self, t: float) -> np.ndarray:
        """Prescribed acceleration (a_x, a_y [m/s^2] in the target frame B_t, alpha
        [rad/s^2]) at time ``t`` [s]: the second derivative of the ``static`` /
        ``sine`` / ``circle`` path (heading held), what the target would command."""
        m = self.motion
        psi = self.state0[2]
        if m.motion == "static":
            return np.zeros(3)
        w = 2.0 * np.pi / m.period_s
        if m.motion == "sine":
            a = np.asarray(m.amplitude_m, dtype=np.float64)
            a_w = -a * w**2 * np.sin(w * t + np.radians(m.phase_deg))
        elif m.motion == "circle":
            a_w = -m.radius_m * w**2 * np.array([np.cos(w * t), np.sin(w * t)])
        else:
            raise ValueError(f"accel_body: no prescribed acceleration for motion "
                             f"{m.motion!r}")
        return np.r_[rot2(psi).T @ a_w, 0.0]

    def state(self, t: float) -> np.ndarray:
        """Target state (6,) at time ``t`` [s]."""
        p, v, psi, r = self._world(t)
        uv = rot2(psi).T @ v
        return np.array([p[0], p[1], psi, uv[0], uv[1], r])

    def advance(self, t_next: float, dt: float) -> np.ndarray:
        """State at ``t_next`` (the runner's sequential interface)."""
        return self.state(t_next)


class ControlledTarget:
    """A target that flies its own reference with its own thrusters (``controlled``).

    The target runs the same plant, PWM/valve actuators and controller family as the
    chaser, with exact (truth) feedback of its own state, tracking the sinusoid
    ``initial pose + amplitude_m sin(2 pi t / period_s)`` in the world frame. Its
    motion therefore carries real thruster pulses, valve transients and tracking
    error, unlike the carried (kinematic) motions.
    """

    def __init__(self, motion: TargetMotion, state0: np.ndarray, plant, actuators,
                 controller, thrust_max: float):
        from tpods_vision.control.reference import Reference
        from tpods_vision.model.actuators import ThrusterBank

        self.plant, self.ctrl = plant, controller
        self.x = np.asarray(state0, dtype=np.float64).copy()
        a = np.asarray(motion.amplitude_m, dtype=np.float64)
        ph = np.radians(motion.phase_deg)
        self.ref = Reference.sine((a[0], a[1], 0.0), motion.period_s, phase=(ph, ph, 0.0),
                                  offset=(self.x[0], self.x[1], self.x[2]))
        self.x[:2] = self.ref.at(0.0)[0][:2]
        self.bank = ThrusterBank(actuators, plant.B.shape[1], thrust_max)
        self.every = max(1, int(round(controller.period_s / 1e-3)))
        self.k = 0
        self.cmd = np.asarray(self.ctrl.update(0.0, self.x, self.ref), dtype=np.float64)
        self.cmd_t = 0.0            # time of the latest command (the shared command's)
        self.bank.command(self.cmd, 0.0)

    def state(self, t: float) -> np.ndarray:
        """Current state (6,) (the target integrates forward only)."""
        return self.x.copy()

    def advance(self, t_next: float, dt: float) -> np.ndarray:
        """Integrate one fine step of ``dt`` to ``t_next`` and return the state."""
        thrust = self.bank.step(dt)
        self.x = self.plant.step(self.x, thrust, dt)
        self.k += 1
        if abs(t_next - round(t_next / self.ctrl.period_s) * self.ctrl.period_s) < 0.5 * dt:
            self.cmd = np.asarray(self.ctrl.update(t_next, self.x, self.ref),
                                  dtype=np.float64)
            self.cmd_t = t_next
            self.bank.command(self.cmd, t_next)
        return self.x.copy()
