"""The target's commanded acceleration shared with the chaser over the telemetry link.

:class:`SharedCommandLink` is both ends of the link of ``[shared_command]``
(:class:`tpods_vision.closedloop.scenario.SharedCommand`):

* sender, an advance hook of the loop (after each fine step the target's state is at
  t + dt): each time the target commands (a ``controlled`` target: a new thrust
  command; a carried target: every ``target.controller_period_s``) one message with its
  body acceleration (a_x, a_y [m/s^2] in the target frame B_t, alpha [rad/s^2]) is
  sent; it is lost with probability ``loss`` (one seeded draw per message, a stream of
  its own: the run's other noise is unchanged) or queued for ``latency_s``;
* receiver, :meth:`SharedCommandLink.receive`, called by the runner's control stage:
  the latest delivered message (by send time), ``None`` before the first arrives. The
  runner hands it to the EKF as the target's known input, held until the next one
  (:meth:`tpods_vision.estimation.filter.RelativeEKF.predict_to`).

A controlled target's message is the acceleration of the thrust it knows it will
produce: Tmax x the valve's thrust-vs-duty curve at the command's PWM duty (the same
knowledge the chaser has of its own thrust, :class:`~tpods_vision.closedloop.runner.
KnownThrust`), through the plant's force/moment matrix over mass and inertia. A carried
target's is the second derivative of its prescribed path
(:meth:`~tpods_vision.closedloop.target.TargetTrajectory.accel_body`).
"""

from __future__ import annotations

import numpy as np

from tpods_vision.closedloop.scenario import SharedCommand
from tpods_vision.closedloop.target import ControlledTarget, TargetTrajectory
from tpods_vision.estimation.model import observer_accel_from_thrust
from tpods_vision.model.actuators import duty_from_thrust
from tpods_vision.model.dynamics import Plant

#: Stream of the link's loss draws (a child of the run's seed of its own).
LOSS_STREAM = 22


class SharedCommandLink:
    """Sender (advance hook) and receiver of the target's shared command (module doc).

    Parameters
    ----------
    cfg : SharedCommand
        ``latency_s`` and ``loss`` of the link.
    plant : Plant
        The target's rigid-body model (mass, inertia, force/moment matrix).
    actuators : ActuatorConfig
        The target's actuator model (its thrust-vs-duty knowledge).
    thrust_max : float
        Per-thruster limit Tmax [N].
    period_s : float
        Send period of a carried target [s] (``target.controller_period_s``).
    seed : int
        The run's seed (the loss draws use ``SeedSequence(seed, spawn_key=(22,))``).
    """

    def __init__(self, cfg: SharedCommand, plant: Plant, actuators, thrust_max: float,
                 period_s: float, seed: int):
        from tpods_vision.closedloop.runner import KnownThrust

        self.cfg, self.plant, self.actuators = cfg, plant, actuators
        self.tmax = float(thrust_max)
        self.period = float(period_s)
        self._curve = KnownThrust(actuators, thrust_max, ())
        self.rng = np.random.default_rng(np.random.SeedSequence(seed,
                                                                spawn_key=(LOSS_STREAM,)))
        self.queue: list[tuple[float, float, np.ndarray]] = []   # (arrival, sent, accel)
        self.latest: tuple[float, np.ndarray] | None = None      # (sent, accel)
        self.counts = {"sent": 0, "lost": 0, "delivered": 0}
        self._sent_t: float | None = None

    # ------------------------------------------------------------------ sender
    def known_accel(self, thrust_cmd: np.ndarray) -> np.ndarray:
        """(a_x, a_y, alpha) in B_t of the thrust the target knows a command produces."""
        cmd = np.asarray(thrust_cmd, dtype=np.float64).reshape(-1)
        if self.actuators.mode == "pwm":
            d = duty_from_thrust(cmd, self.tmax, self.actuators)
            thrust = self.tmax * np.interp(d, self._curve.duties, self._curve.curve)
        else:
            thrust = np.clip(cmd, 0.0, self.tmax)
        return observer_accel_from_thrust(self.plant, thrust)

    def message(self, motion, t: float) -> np.ndarray | None:
        """The message the target sends at ``t`` [s] (None: nothing new to send)."""
        if isinstance(motion, ControlledTarget):
            if motion.cmd_t == self._sent_t:
                return None
            self._sent_t = motion.cmd_t
            return self.known_accel(motion.cmd)
        if isinstance(motion, TargetTrajectory):
            k = round(t / self.period)
            if abs(t - k * self.period) > 1e-9 or k == self._sent_t:
                return None
            self._sent_t = k
            return motion.accel_body(t)
        raise TypeError(f"shared command: unsupported target motion {type(motion).__name__}")

    def send(self, t: float, accel: np.ndarray) -> None:
        """Send one message at ``t`` [s]: lost, or queued for ``latency_s``."""
        self.counts["sent"] += 1
        if self.rng.random() < self.cfg.loss:
            self.counts["lost"] += 1
            return
        self.queue.append((t + self.cfg.latency_s, t, np.asarray(accel, dtype=float).copy()))

    def __call__(self, ls) -> None:
        """Advance hook: after the step to t + dt, send what the target commanded."""
        t = ls.t + ls.schedule.dt
        msg = self.message(ls.parts.motions[ls.target], t)
        if msg is not None:
            self.send(t, msg)

    # ------------------------------------------------------------------ receiver
    def receive(self, t: float) -> np.ndarray | None:
        """The latest message delivered by ``t`` [s] (a copy), ``None`` before any."""
        keep = []
        for arrive, sent, a in self.queue:
            if arrive <= t + 1e-9:
                self.counts["delivered"] += 1
                if self.latest is None or sent >= self.latest[0]:
                    self.latest = (sent, a)
            else:
                keep.append((arrive, sent, a))
        self.queue = keep
        return None if self.latest is None else self.latest[1].copy()

    def summary(self) -> dict:
        """Counts of messages sent, lost and delivered, and the link's settings."""
        return {**self.counts, "latency_s": self.cfg.latency_s, "loss": self.cfg.loss}
