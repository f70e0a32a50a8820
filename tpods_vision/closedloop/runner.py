"""The closed-loop runner: one loop from sensing to dynamics.

Per fine step ``dt`` (default 1 ms, PWM edges resolved exactly by the actuator
model) the chaser's rigid body is integrated by RK4 with the mean thrust of its
:class:`~tpods_vision.model.actuators.ThrusterBank` over the step; the target follows
its prescribed motion. On the sensing grid (10 Hz cameras or 50 Hz motion
capture) a measurement is captured at t and handed to the EKF at
t + ``latency_s`` (the EKF applies it at its capture time). On the controller
grid the EKF is propagated with the chaser's commanded acceleration, the
estimate is turned into the chaser's state in the target frame
(:mod:`tpods_vision.closedloop.relative`) and the controller's thrust command is
latched into the PWM.

One fine step is four stages over a typed :class:`~tpods_vision.closedloop.state.
LoopState` (arrays over all modules, roles as data):

* :meth:`ClosedLoopRunner.sense`   - capture a measurement on the sensing grid;
* :meth:`ClosedLoopRunner.deliver` - hand the measurements whose latency has passed
  to the EKF;
* :meth:`ClosedLoopRunner.control` - on the controller grid: EKF prediction,
  feed-forward, thrust command, one :class:`~tpods_vision.closedloop.state.LogRow`;
* :meth:`ClosedLoopRunner.advance` - thrusters and rigid bodies over ``dt``.

:class:`~tpods_vision.closedloop.state.Hooks` run after each stage. Vision frames come
through the core's frame-source interface (:class:`tpods_vision.vision.frames.
FrameSource`): the runner never imports the renderer; the vision sensor is built by a
factory that receives the loop's ground truth (:meth:`LoopState.truth_at`), the one way
the true states reach a simulated sensor (:mod:`tpods_vision.closedloop.assemble`).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np

from tpods_vision.closedloop.relative import (
    control_state,
    desired_control_pose,
    mocap_relative,
    planar_to_T,
    relative_state,
)
from tpods_vision.closedloop.scenario import Scenario
from tpods_vision.closedloop.state import (
    Hooks,
    LogRow,
    LoopParts,
    LoopState,
    MeasurementCounts,
    ModuleMotion,
    RunLog,
    Schedule,
    Snapshot,
    StageTimes,
    TruthFn,
)
from tpods_vision.closedloop.target import ControlledTarget, TargetTrajectory
from tpods_vision.closedloop.vision import VisionSensor
from tpods_vision.control.reference import Reference
from tpods_vision.model.actuators import ThrusterBank
from tpods_vision.model.dynamics import Plant, wrap_angle
from tpods_vision.vision.measurement import PoseCandidate, PoseMeasurement

#: Builds the vision sensor of a run from the loop's ground truth (t -> states (N, 6)).
VisionFactory = Callable[[TruthFn], VisionSensor]


@dataclass
class RunOutcome:
    """What a run produced: the per-step log, the camera snapshots and the summary."""

    scenario: Scenario
    log: RunLog
    summary: dict
    complete: bool
    snapshots: list[Snapshot]
    timings_s: dict[str, float]


@dataclass
class _VisionJob:
    """A vision epoch being processed on the sensor's worker (pipelined runs)."""

    future: Future
    k: int                      # fine step of the capture
    t: float
    epoch: int
    rows: list[dict]            # log rows' detections written before it was done


class KnownThrust:
    """The chaser's own best knowledge of the thrust it produced (the EKF's known input).

    The flight software knows the duty its PWM timer runs and the valve's measured
    thrust-vs-duty characteristic (the paper's modulation experiment,
    :func:`tpods_vision.model.actuators.thrust_vs_duty`): it feeds the filter
    Tmax * curve(duty) rather than the raw command, which would ignore the 6 ms /
    15 ms valve transients (a bias of up to ~9 % of Tmax per pulse). Failed
    thrusters are known (diagnosed) and contribute zero. In "lag"/"ideal" modes the
    saturated command is the best knowledge.
    """

    def __init__(self, config, thrust_max: float, failed: tuple[int, ...]):
        from tpods_vision.model.actuators import thrust_vs_duty

        self.config, self.tmax = config, float(thrust_max)
        self.failed = [f - 1 for f in failed]
        self.duties = np.linspace(0.0, 1.0, 101)
        self.curve = thrust_vs_duty(config.pwm_hz, self.duties, config) \
            if config.mode == "pwm" else self.duties

    def __call__(self, bank: ThrusterBank, cmd: np.ndarray) -> np.ndarray:
        if self.config.mode == "pwm":
            out = self.tmax * np.interp(np.asarray(bank.duty).reshape(-1), self.duties,
                                        self.curve)
        else:
            out = np.clip(np.asarray(cmd, dtype=float), 0.0, self.tmax)
        out[self.failed] = 0.0
        return out


class TargetAccelEstimator:
    """The target's acceleration in its own frame, from the filter's relative velocity.

    With the EKF's v = R(psi_o)^T (v_t - v_o) (tpods_vision.estimation.ekf), its dynamics
    v' = R(psi) a_t - a_o - r_o J v give R(psi) a_t = v' + a_o + r_o J v, J = [[0, -1],
    [1, 0]]. v' is the backward difference of the estimate between controller steps,
    smoothed by a first-order low-pass of time constant ``tau_s`` (the price is a lag
    of about tau_s); a_o is the chaser's known acceleration. Returns (a_tx, a_ty, 0) in
    the target frame G, the frame the controller works in.

    ``known``: the acceleration the filter itself carries (``RelativeEKF.target_accel``:
    the target's shared command and/or the Singer model's estimate, in G = B_t) is
    returned as it is, with no differencing or low-pass, whichever model runs; the
    differenced estimate is only the fallback of the "cv" model without a shared command.
    """

    def __init__(self, tau_s: float = 1.0):
        self.tau = tau_s
        self.prev: tuple[float, np.ndarray] | None = None
        self.a = np.zeros(2)

    def update(self, t: float, z: np.ndarray, a_o: np.ndarray,
               known: np.ndarray | None = None) -> np.ndarray:
        if known is not None:
            self.prev = (t, np.asarray(z[3:5], dtype=float).copy())
            self.a = np.asarray(known, dtype=float).reshape(-1)[:2].copy()
            return np.array([self.a[0], self.a[1], 0.0])
        v = z[3:5]
        if self.prev is not None and t > self.prev[0]:
            dt = t - self.prev[0]
            dv = (v - self.prev[1]) / dt
            ra = dv + a_o[:2] + z[5] * np.array([-v[1], v[0]])
            c, s = np.cos(z[2]), np.sin(z[2])
            a_g = np.array([c * ra[0] + s * ra[1], -s * ra[0] + c * ra[1]])
            self.a += min(1.0, dt / self.tau) * (a_g - self.a)
        self.prev = (t, v.copy())
        return np.array([self.a[0], self.a[1], 0.0])


def _on_grid(k: int, every: int) -> bool:
    return every > 0 and k % every == 0


def initial_states(sc: Scenario) -> np.ndarray:
    """Module states (N, 6) in SI units from the scenario's (degrees in the file)."""
    return np.array([np.concatenate([m.state[:2], [np.radians(m.state[2])],
                                     m.state[3:5], [np.radians(m.state[5])]])
                     for m in sc.modules], dtype=np.float64)


class ClosedLoopRunner:
    """Run one :class:`Scenario`: :meth:`setup` a :class:`LoopState`, then per fine step
    :meth:`sense`, :meth:`deliver`, :meth:`control`, :meth:`advance` (:meth:`step`).

    Parameters
    ----------
    scenario : Scenario
    plant : Plant
        The chaser's (and target's) rigid-body model.
    actuators : ActuatorConfig
        The chaser's thruster actuator model.
    controller_factory : callable
        ``(name, plant, period_s, failed) -> controller`` with
        ``update(t, x, ref[, frame_accel=a])`` (``frame_accel`` for controllers with
        ``takes_frame_accel``).
    ekf_factory : callable
        ``() -> RelativeEKF`` (tpods_vision.estimation.ekf).
    vision : VisionFactory, optional
        ``truth_at -> VisionSensor``, called once per run with the loop's ground truth
        (:meth:`LoopState.truth_at`); required for ``sensing.mode == "vision"``.
    dt_s : float
        Fine integration step [s].
    rng : numpy.random.Generator
        Noise of the motion-capture sensor.
    progress : bool
        Show a tqdm progress bar with the real-time factor.
    snapshot_every : int
        Keep a snapshot of every n-th vision epoch (for plots).
    snapshot_images : int
        Snapshots that keep their images: the first ``snapshot_images`` and the
        latest (older ones keep their time and corners, not the images, so a long
        run's memory does not grow with its images: the frame plot shows the first
        three).
    hooks : Hooks, optional
        Callables run after each stage (:class:`~tpods_vision.closedloop.state.Hooks`).
    pipeline : bool
        Overlap an epoch's detection and PnP (a worker thread) with the dynamics up to
        the next epoch and that epoch's rendering (this thread), where it cannot change
        the result: a vision sensor with ``submit`` (:class:`~tpods_vision.closedloop.
        vision.VisionSensor`), a latency of at least one fine step and no sense,
        deliver or control hooks (they see each stage's results as it happens). The
        frames at t_{n+1} depend only on the commands up to t_n, which use the
        measurements up to t_{n-1}; the EKF receives the same calls in the same order
        (a measurement due while its epoch is still processed is applied before the
        filter's next use: a control step or the next epoch's prediction), and the log
        rows written meanwhile get the epoch's detections when it is done: the same
        bits as ``pipeline=False`` (tested).
    shared_command : SharedCommandLink, optional
        The target's command shared over the link (``[shared_command]``,
        :mod:`tpods_vision.closedloop.shared_command`): the control stage hands its
        latest delivered message to the EKF as the target's known acceleration.
    """

    #: the interpreter's thread switch interval during a pipelined run [s]
    #: (``sys.setswitchinterval``, restored after it; None: left as it is). A thread
    #: waiting for the GIL asks the holder to drop it after this long: at Python's
    #: default 5 ms the detection thread, returning from its native calls (AprilTag,
    #: the compiled fit) many times a frame, waits up to 5 ms each time the loop's
    #: thread runs Python (dynamics, the renderer's set-up). Scheduling only: the same
    #: bits (every thread's work is the same, whoever runs when).
    switch_interval_s: float | None = 0.0005
    #: at the end of :meth:`run`, release the vision sensor (``VisionSensor.release``:
    #: the renderer's GL objects and threads) instead of only stopping its worker;
    #: False: the sensor stays usable after the run (and its renderer's memory held)
    release_vision: bool = True

    def __init__(self, scenario: Scenario, plant: Plant, actuators, controller_factory,
                 ekf_factory, vision: VisionFactory | None = None, dt_s: float = 1e-3,
                 rng: np.random.Generator | None = None, progress: bool = True,
                 snapshot_every: int = 50, hooks: Hooks | None = None,
                 pipeline: bool = True, snapshot_images: int = 3,
                 shared_command=None):
        if scenario.sensing.mode == "vision" and vision is None:
            raise ValueError("scenario sensing.mode = 'vision' needs a vision sensor")
        self.sc = scenario
        self.plant = plant
        self.actuators = actuators
        self.controller_factory = controller_factory
        self.ekf_factory = ekf_factory
        self.vision_factory = vision
        self.dt = float(dt_s)
        self.rng = rng if rng is not None else np.random.default_rng(scenario.seed)
        self.progress = progress
        self.snapshot_every = snapshot_every
        self.snapshot_images = int(snapshot_images)
        self.hooks = hooks if hooks is not None else Hooks()
        self.pipeline = bool(pipeline)
        # the target's shared command (closedloop.shared_command.SharedCommandLink): its
        # receive(t) gives the latest delivered target acceleration for the EKF
        self.shared_command = shared_command
        self._pipe = False              # this run pipelines its vision epochs
        self._job: _VisionJob | None = None

    # ------------------------------------------------------------------ helpers
    def _reference(self, rel0: np.ndarray) -> tuple[Reference, Callable[[float], float]]:
        g = self.sc.goal
        psi_d = float(rel0[2])
        if g.kind == "standoff":
            return Reference.constant(desired_control_pose(g.standoff_m, psi_d)), \
                (lambda t: g.standoff_m)
        ts = np.linspace(0.0, max(self.sc.duration_s, g.approach_s) + 1.0, 400)
        s_of_t = np.interp(ts, [0.0, g.approach_s], [g.standoff_m, g.docking_m])
        poses = np.array([desired_control_pose(s, psi_d) for s in s_of_t])
        states = np.zeros((ts.size, 6))
        states[:, :3] = poses
        vel = np.gradient(poses[:, :2], ts, axis=0)
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        states[:, 3] = c * vel[:, 0] + s * vel[:, 1]
        states[:, 4] = -s * vel[:, 0] + c * vel[:, 1]
        return Reference.from_samples(ts, states, plant=self.plant), \
            (lambda t: float(np.interp(t, [0.0, g.approach_s], [g.standoff_m, g.docking_m])))

    def mocap_measurement(self, t: float, states: np.ndarray) -> PoseMeasurement:
        """The motion-capture sensor: both modules' world poses plus white noise."""
        s = self.sc.sensing
        sp, sy = s.mocap_pos_std_mm / 1000.0, np.radians(s.mocap_yaw_std_deg)
        c, tg = states[self.sc.chaser], states[self.sc.target_index]
        noise = self.rng.standard_normal((2, 3)) * np.array([sp, sp, sy])
        rel, cov = mocap_relative(c[:3] + noise[0], tg[:3] + noise[1], sp, sy)
        cand = PoseCandidate(T_o_t=np.eye(4), cov6=np.eye(6), planar=rel, cov3=cov,
                             reproj_rms_px=0.0)
        return PoseMeasurement(t=t, target=self.sc.target_index, kind="rig",
                               candidates=(cand,), n_tags=0, cameras=("mocap",))

    def schedule(self) -> Schedule:
        """The fine-step grids of the scenario."""
        sc, dt = self.sc, self.dt
        rate = sc.sensing.camera_rate_hz if sc.sensing.mode == "vision" else \
            sc.sensing.mocap_rate_hz
        return Schedule(
            dt=dt, n_steps=int(round(sc.duration_s / dt)),
            every_control=max(1, int(round(sc.control.period_s / dt))),
            every_sense=max(1, int(round(1.0 / (rate * dt)))) if sc.sensing.mode != "truth"
            else 0,
            latency_steps=int(round(sc.sensing.latency_s / dt)))

    # ------------------------------------------------------------------- setup
    def setup(self) -> LoopState:
        """The loop state at t = 0 with its components (target motion, chaser's bank,
        controller, EKF, goal reference, vision sensor)."""
        sc, plant = self.sc, self.plant
        ci, ti = sc.chaser, sc.target_index
        states = initial_states(sc)
        n_mod, m = states.shape[0], plant.B.shape[1]
        tmax = sc.thrusters.thrust_max_N or plant.params.thrust_max_N
        if sc.target.motion == "controlled":
            target = ControlledTarget(sc.target, states[ti], plant, self.actuators,
                                      self.controller_factory(sc.target.controller, plant,
                                                              sc.target.controller_period_s,
                                                              ()), tmax)
        else:
            target = TargetTrajectory(sc.target, states[ti], plant)
        states[ti] = target.state(0.0)
        banks: list[ThrusterBank | None] = [None] * n_mod
        banks[ci] = ThrusterBank(self.actuators, m, tmax, failed=sc.thrusters.failed)
        ctrl = self.controller_factory(sc.control.controller, plant, sc.control.period_s,
                                       sc.thrusters.failed)
        ekf = self.ekf_factory() if sc.sensing.mode != "truth" else None
        rel0 = relative_state(states[ci], states[ti])
        ref, standoff_of_t = self._reference(rel0)
        motions: list[ModuleMotion | None] = [None] * n_mod
        motions[ti] = target
        parts = LoopParts(
            plant=plant, motions=motions, controller=ctrl, ekf=ekf,
            known_thrust=KnownThrust(self.actuators, tmax, sc.thrusters.failed),
            frame_accel=TargetAccelEstimator(sc.goal.target_accel_tau_s),
            use_feedforward=bool(sc.goal.target_feedforward
                                 and getattr(ctrl, "takes_frame_accel", False)),
            reference=ref, standoff_of_t=standoff_of_t, goal_rel_psi=float(rel0[2]))
        ls = LoopState(schedule=self.schedule(), parts=parts, states=states,
                       roles=np.array([mod.role for mod in sc.modules]), chaser=ci, target=ti,
                       banks=banks, commands=np.zeros((n_mod, m)),
                       mark_impulse=np.zeros(m), mark_valve_open=np.zeros(m),
                       counts=MeasurementCounts(), times=StageTimes(), hooks=self.hooks)
        if sc.sensing.mode == "vision":
            parts.vision = self.vision_factory(ls.truth_at)
        h = self.hooks
        self._job = None
        self._pipe = bool(self.pipeline and parts.vision is not None
                          and hasattr(parts.vision, "submit")
                          and getattr(parts.vision, "due", None) is None
                          and ls.schedule.latency_steps >= 1
                          and not (h.sense or h.deliver or h.control))
        return ls

    # ------------------------------------------------------------------ stages
    def sense(self, ls: LoopState) -> None:
        """Capture at t (vision or motion capture); due after the latency."""
        p, ti = ls.parts, ls.target
        if self._pipe:
            self._sense_pipelined(ls)
            return
        ls.counts.epochs += 1
        if p.vision is not None:
            meas, info = p.vision(ls.t, self._prediction(ls))
            self._book_vision(ls, info, ls.t, ls.epoch)
            ls.epoch += 1
        else:
            meas = [self.mocap_measurement(ls.t, ls.states)]
        arrivals = getattr(info, "arrivals", None) if p.vision is not None else None
        if arrivals is not None:      # the sensor's own link model: fused at 10 Hz
            from tpods_vision.closedloop.sensing import fusion_step

            sch = ls.schedule
            due = [fusion_step(a, sch.dt, sch.every_control) for a in arrivals]
            kept = [(d, mm) for d, mm in zip(due, meas, strict=True) if mm.target == ti]
            meas = [mm for _, mm in kept]
        else:
            meas = [mm for mm in meas if mm.target == ti]
            kept = [(ls.k + ls.schedule.latency_steps, mm) for mm in meas]
        if meas:
            ls.counts.measured += 1
        ls.pending.extend(kept)
        for hook in ls.hooks.sense:
            hook(ls, meas)

    def _prediction(self, ls: LoopState) -> dict[int, np.ndarray] | None:
        """The filter's predicted pose of the target (None before the track exists)."""
        ekf = ls.parts.ekf
        if ekf.initialised:
            return {ls.target: planar_to_T(np.asarray(ekf.relative_pose()))}
        return None

    def _book_vision(self, ls: LoopState, info, t: float, epoch: int) -> None:
        """An epoch's stage times, detections, corner errors and snapshot."""
        ls.times.render += info.render_s
        ls.times.detect += info.detect_s
        ls.times.pnp += info.pnp_s
        ls.detections = info.detections
        ls.corner_sq.extend(info.corner_sq)
        if self.snapshot_every and epoch % self.snapshot_every == 0 \
                and info.images is not None:
            snaps = ls.snapshots
            if len(snaps) > self.snapshot_images:     # the latest so far: images dropped
                snaps[-1] = Snapshot(snaps[-1].t, {}, snaps[-1].detections)
            snaps.append(Snapshot(t, info.images, info.detection_corners or {}))

    def _sense_pipelined(self, ls: LoopState) -> None:
        """Render this epoch while the previous one is processed, then hand it to the
        sensor's worker with the filter's prediction (see ``pipeline``)."""
        ls.counts.epochs += 1
        fs, render_s = ls.parts.vision.capture(ls.t)
        self._settle(ls)                  # the previous epoch, into the filter if due
        if self._job is not None:         # (not due yet: a latency beyond one epoch)
            self._resolve(ls)
            self._flush_filter(ls)        # (every queued call is before its due step)
        fut = ls.parts.vision.submit(fs, self._prediction(ls), render_s)
        self._job = _VisionJob(fut, ls.k, ls.t, ls.epoch, [])
        ls.defer_filter = True            # hooks' filter calls wait for it (use_filter)
        ls.epoch += 1

    def _resolve(self, ls: LoopState) -> None:
        """Wait for the epoch in process; book it as :meth:`sense` would have."""
        job, self._job = self._job, None
        ls.defer_filter = False
        meas, info = job.future.result()
        self._book_vision(ls, info, job.t, job.epoch)
        for row in job.rows:
            row.update(info.detections)
        ls.log.finalise()
        meas = [mm for mm in meas if mm.target == ls.target]
        if meas:
            ls.counts.measured += 1
        ls.pending.extend((job.k + ls.schedule.latency_steps, mm) for mm in meas)

    def _settle(self, ls: LoopState) -> None:
        """Before the filter is used: the epoch in process, if its measurements are due
        by now, is waited for and they are delivered (as at their due step: no filter
        call came between)."""
        job = self._job
        if job is not None and job.k + ls.schedule.latency_steps <= ls.k:
            self._resolve(ls)
            self._flush_filter(ls, before=job.k + ls.schedule.latency_steps)
            self._deliver_due(ls)
        self._flush_filter(ls)

    @staticmethod
    def _flush_filter(ls: LoopState, before: int | None = None) -> None:
        """The hooks' queued filter calls (``LoopState.use_filter``) of the fine steps
        before ``before`` (all: None), in order. The sequential loop delivers at step k
        before its advance hooks run at k: a call queued at k' comes before a delivery
        due at k exactly when k' < k (same calls in the same order: same bits)."""
        calls = ls.filter_calls
        if not calls:
            return
        n = len(calls) if before is None else sum(1 for k, _ in calls if k < before)
        ls.filter_calls = calls[n:]
        for _, call in calls[:n]:
            call()

    def deliver(self, ls: LoopState) -> None:
        """Hand the measurements whose processing is done to the EKF (a no-op while
        none is due; pipelined, an epoch still in process is delivered at the filter's
        next use, :meth:`_settle`)."""
        self._deliver_due(ls)

    def _deliver_due(self, ls: LoopState) -> None:
        ekf, k = ls.parts.ekf, ls.k
        due = [mm for (kk, mm) in ls.pending if kk <= k]
        if not due:
            return
        ls.pending = [(kk, mm) for (kk, mm) in ls.pending if kk > k]
        t0 = time.perf_counter()
        results = []
        for mm in due:
            res = ekf.update(mm)
            results.append((mm, res))
            if res.accepted:
                ls.counts.accepted += 1
                if np.isfinite(res.nis):     # an initialisation has no NIS
                    ls.nis = float(res.nis)
                    ls.innovation = np.asarray(ekf.y, dtype=float).reshape(-1)[:3].copy()
            else:   # "gated", "init_pending", "too_old", "no_candidates"
                ls.counts.reject(str(getattr(res.reason, "value", res.reason)))
        ls.times.ekf += time.perf_counter() - t0
        for hook in ls.hooks.deliver:
            hook(ls, results)

    def estimate(self, ls: LoopState, z_true: np.ndarray, known: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """The relative state the chaser acts on (7,) and its covariance (7, 7) at t
        (the EKF propagated with the known thrust; the truth without an EKF)."""
        ekf = ls.parts.ekf
        if ekf is None:
            return z_true.copy(), np.zeros((7, 7))
        if self.shared_command is None:
            ekf.predict_thrust(ls.t, known)
        else:       # the target's latest shared command as its known input (held)
            from tpods_vision.estimation.model import observer_accel_from_thrust

            ekf.predict_to(ls.t, observer_accel_from_thrust(ekf.plant, known),
                           self.shared_command.receive(ls.t))
        z_est = np.asarray(ekf.x, dtype=float)[:7].copy() if ekf.initialised \
            else np.full(7, np.nan)
        return z_est, np.asarray(ekf.P, dtype=float)[:7, :7].copy()

    def command(self, ls: LoopState, z_est: np.ndarray, known: np.ndarray) -> np.ndarray:
        """The chaser's thrust command (m,) from its estimate (zeros: no track, coast)."""
        p = ls.parts
        if not np.all(np.isfinite(z_est)):
            return np.zeros(ls.commands.shape[1])
        x_ctrl = control_state(z_est)
        if not p.use_feedforward:
            return np.asarray(p.controller.update(ls.t, x_ctrl, p.reference), dtype=float)
        w = p.plant.wrench(known)
        a_o = np.array([w[0] / p.plant.params.mass_kg, w[1] / p.plant.params.mass_kg])
        filter_accel = getattr(p.ekf, "target_accel", None)
        a_frame = p.frame_accel.update(ls.t, z_est, a_o,
                                       filter_accel() if filter_accel is not None else None)
        return np.asarray(p.controller.update(ls.t, x_ctrl, p.reference,
                                              frame_accel=a_frame), dtype=float)

    def control(self, ls: LoopState) -> None:
        """EKF prediction, thrust command latched into the PWM, one log row."""
        ci, ti, t = ls.chaser, ls.target, ls.t
        bank = ls.banks[ci]
        if self._pipe:
            self._settle(ls)
        t0 = time.perf_counter()
        z_true = relative_state(ls.states[ci], ls.states[ti])
        known = ls.parts.known_thrust(bank, ls.commands[ci])
        z_est, P = self.estimate(ls, z_true, known)
        ls.times.ekf += time.perf_counter() - t0
        t0 = time.perf_counter()
        cmd = self.command(ls, z_est, known)
        bank.command(cmd, t)
        ls.commands[ci] = cmd
        ls.times.control += time.perf_counter() - t0
        row = self.log_row(ls, z_true, z_est, P, cmd)
        # (pipelined, while an epoch is in process: its detections are filled in later)
        ls.log.append(row, final=self._job is None)
        for hook in ls.hooks.control:
            hook(ls, row)

    def log_row(self, ls: LoopState, z_true: np.ndarray, z_est: np.ndarray, P: np.ndarray,
                cmd: np.ndarray) -> LogRow:
        """The row of this controller step; moves the interval marks of the means."""
        bank, t = ls.banks[ls.chaser], ls.t
        imp, vo = np.asarray(bank.impulse_Ns), np.asarray(bank.valve_open_s)
        span = t - ls.mark_t
        mean_T = (imp - ls.mark_impulse) / span if span > 0 else np.zeros_like(imp)
        frac = (vo - ls.mark_valve_open) / span if span > 0 else np.zeros_like(vo)
        ls.mark_impulse, ls.mark_valve_open, ls.mark_t = imp.copy(), vo.copy(), t
        return LogRow(t=t, chaser=ls.states[ls.chaser].copy(),
                      target=ls.states[ls.target].copy(), z_true=z_true, z_est=z_est, P=P,
                      innovation=ls.innovation.copy(), nis=ls.nis, cmd=cmd.copy(),
                      thrust=mean_T, valve_frac=frac,
                      valve=np.asarray(bank.valve_open).reshape(-1).copy(),
                      goal_standoff_m=float(ls.parts.standoff_of_t(t)),
                      goal_rel_psi=ls.parts.goal_rel_psi, detections=self._row_detections(ls))

    def _row_detections(self, ls: LoopState) -> dict[str, int]:
        """The row's copy of the last epoch's detections (pipelined, while that epoch
        is in process: a dict filled in when it is done)."""
        if self._job is None:
            return dict(ls.detections)
        row: dict[str, int] = {}
        self._job.rows.append(row)
        return row

    def advance(self, ls: LoopState) -> None:
        """Thrusters and rigid bodies from t to t + dt (loop-driven banks, then motions)."""
        dt, p = ls.schedule.dt, ls.parts
        t0 = time.perf_counter()
        for i, bank in enumerate(ls.banks):
            if bank is not None:
                ls.states[i] = p.plant.step(ls.states[i], bank.step(dt), dt)
        for i, motion in enumerate(p.motions):
            if motion is not None:
                ls.states[i] = motion.advance(ls.t + dt, dt)
        ls.times.dynamics += time.perf_counter() - t0
        for hook in ls.hooks.advance:
            hook(ls)

    def step(self, ls: LoopState) -> None:
        """One fine step at ``ls.k``: the stages whose grid it is on."""
        sch, sensing = ls.schedule, ls.parts.ekf is not None
        own_clock = getattr(ls.parts.vision, "due", None)   # cameras on their own clocks
        if sensing and (own_clock(ls.t) if own_clock is not None
                        else _on_grid(ls.k, sch.every_sense)):
            self.sense(ls)
        if sensing and ls.pending:
            self.deliver(ls)          # (pipelined: the resolved epochs only)
        if _on_grid(ls.k, sch.every_control):
            self.control(ls)
        if ls.k < sch.n_steps:
            self.advance(ls)

    # --------------------------------------------------------------------- run
    def run(self) -> RunOutcome:
        """Run the scenario to its end (or a Ctrl-C: the outcome is marked incomplete)."""
        ls = self.setup()
        n_steps, dt = ls.schedule.n_steps, ls.schedule.dt
        complete = True
        wall0 = time.perf_counter()
        bar = None
        if self.progress:
            from tpods_vision.report import progress as tqdm  # quiet unless stderr is a tty

            bar = tqdm(total=n_steps, unit="ms", desc=self.sc.name, leave=False,
                       mininterval=0.5)
        switch = sys.getswitchinterval()
        if self._pipe and self.switch_interval_s is not None:
            sys.setswitchinterval(self.switch_interval_s)
        try:
            for k in range(n_steps + 1):
                ls.k, ls.t = k, k * dt
                self.step(ls)
                if bar is not None and k < n_steps and k % 100 == 0:
                    bar.update(100)
                    wall = time.perf_counter() - wall0
                    bar.set_postfix(rtf=f"{ls.t / max(wall, 1e-9):.1f}")
            if self._job is not None:     # the last epoch: booked, never delivered
                self._resolve(ls)
            self._flush_filter(ls)
        except KeyboardInterrupt:
            complete = False
            if self._job is not None:     # the epoch in process, if it finishes
                try:
                    self._resolve(ls)
                except Exception:  # noqa: BLE001 - an interrupted run keeps what it has
                    self._job = None
        finally:
            sys.setswitchinterval(switch)
            if bar is not None:
                bar.close()
            self._job = None              # (an error: the epoch in process is dropped)
            # the sensor's worker stopped and, with release_vision, its frame source's
            # resources freed (the renderer's GL objects: ~45 MB a run otherwise kept
            # by a process that runs many)
            vis = ls.parts.vision
            close = (getattr(vis, "release", None) if self.release_vision else None) \
                or getattr(vis, "close", None)
            if close is not None:
                close()
        wall = time.perf_counter() - wall0
        sim_t = ls.log[-1].t if ls.log else 0.0
        ekf = ls.parts.ekf
        summary = summarize(ls.log, ls.counts, ls.times, wall, sim_t, ls.banks[ls.chaser],
                            self.sc, ekf.counters if ekf is not None else {},
                            corner_sq=ls.corner_sq,
                            link_lost=getattr(ls.parts.vision, "lost", None))
        return RunOutcome(self.sc, ls.log, summary, complete, ls.snapshots,
                          ls.times.as_dict())


def summarize(log: RunLog, counts: MeasurementCounts, timings: StageTimes, wall: float,
              sim_t: float, bank: ThrusterBank, sc: Scenario, ekf_counters: dict,
              corner_sq: Sequence[float] | None = None, link_lost: dict | None = None) -> dict:
    """Summary metrics of a run (estimation error, NEES/NIS, tracking, fuel, timing).

    Vision runs add ``sensing_profile``, ``corner_rms_px`` (the corners the estimator
    received against the true corners) and, with an on-camera link, ``link_lost``
    (messages lost by reason); every run with an estimate adds ``nees_bounds``, the
    two-sided 95 % band of ``nees_mean`` for its number of 3-dof samples (independent
    samples assumed: consecutive steps are correlated, so the band is optimistic).
    """
    if not log:
        return {"sim_time_s": 0.0}
    c = log.columns()
    tr = np.stack([c["true_px"], c["true_py"], c["true_psi"]], axis=1)
    es = np.stack([c["est_px"], c["est_py"], c["est_psi"]], axis=1)
    var = np.stack([c["var_px"], c["var_py"], c["var_psi"]], axis=1)
    ok = np.all(np.isfinite(es), axis=1)
    err = es - tr
    err[:, 2] = wrap_angle(err[:, 2])
    out: dict = {"sim_time_s": sim_t, "wall_time_s": wall, "rtf": sim_t / max(wall, 1e-9),
                 "sensing": sc.sensing.mode, "controller": sc.control.controller}
    est_used = sc.sensing.mode != "truth" and ok.any()
    if est_used:
        e = err[ok]
        rng_ = np.hypot(tr[ok, 0], tr[ok, 1])
        out["est_rmse_pos_mm"] = 1000 * float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))
        out["est_rmse_yaw_deg"] = float(np.degrees(np.sqrt(np.mean(e[:, 2] ** 2))))
        bins = {}
        for lo, hi in ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, np.inf)):
            m = (rng_ >= lo) & (rng_ < hi)
            if m.any():
                bins[f"{lo:g}-{hi:g}m"] = 1000 * float(
                    np.sqrt(np.mean(np.sum(e[m, :2] ** 2, axis=1))))
        out["est_rmse_pos_mm_by_range"] = bins
        nees = []
        for i, ei in enumerate(err):
            if not np.all(np.isfinite(ei)):
                continue
            pxy, pxp, pyp = c["cov_px_py"][i], c["cov_px_psi"][i], c["cov_py_psi"][i]
            P = np.array([[c["var_px"][i], pxy, pxp],
                          [pxy, c["var_py"][i], pyp],
                          [pxp, pyp, c["var_psi"][i]]])
            try:
                nees.append(float(ei @ np.linalg.solve(P, ei)))
            except np.linalg.LinAlgError:
                continue
        out["nees_mean"] = float(np.mean(nees)) if nees else None
        if nees:
            from tpods_vision.evaluation.metrics import chi2_mean_bounds

            out["nees_bounds"] = list(chi2_mean_bounds(3, len(nees)))
        nis = c["nis"][np.isfinite(c["nis"])]
        out["nis_mean"] = float(np.mean(nis)) if nis.size else None
        out["inside_3sigma"] = float(np.mean(np.all(np.abs(e) <= 3 * np.sqrt(var[ok]), axis=1)))
    else:
        for k in ("est_rmse_pos_mm", "est_rmse_yaw_deg", "nees_mean", "nis_mean"):
            out[k] = None
    out["detection_rate"] = counts.measured / counts.epochs if counts.epochs else None
    out["measurements_accepted"] = counts.accepted
    out["measurements_gated"] = counts.gated
    out["measurements_other"] = dict(counts.other)
    out["ekf_counters"] = dict(ekf_counters)
    # tracking: true relative position against the goal, over the second half
    goal = np.stack([c["goal_standoff_m"], np.zeros(len(log))], axis=1)
    track = tr[:, :2] - goal
    half = len(log) // 2
    out["track_rms_mm"] = 1000 * float(np.sqrt(np.mean(np.sum(track[half:] ** 2, axis=1))))
    out["track_final_mm"] = 1000 * float(np.hypot(*track[-1]))
    yaw_err = wrap_angle(tr[:, 2] - c["goal_rel_psi"])
    out["track_rms_yaw_deg"] = float(np.degrees(np.sqrt(np.mean(yaw_err[half:] ** 2))))
    out["impulse_Ns"] = float(np.sum(bank.impulse_Ns))
    out["valve_open_s"] = float(np.sum(bank.valve_open_s))
    if sc.sensing.mode == "vision":
        out["sensing_profile"] = sc.sensing.profile
        cs = np.asarray(corner_sq if corner_sq is not None else [], dtype=np.float64)
        out["corner_rms_px"] = float(np.sqrt(cs.mean())) if cs.size else None
        if link_lost is not None:
            out["link_lost"] = dict(link_lost)
    else:
        out["sensing_profile"] = None
    n_ctrl = len(log)
    out["ms_per_step"] = {k: 1000 * v / max(n_ctrl, 1) for k, v in timings.as_dict().items()}
    return out
