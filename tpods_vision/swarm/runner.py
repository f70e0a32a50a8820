"""The N-module closed loop: every module senses, tracks, shares, and controls itself.

Per fine step ``dt`` (1 ms, as the two-module runner, closedloop.runner):

* **sense** (sensing grid): one call of the swarm sensor (tpods_vision.swarm.sensors)
  for all observers; each measurement is queued for ``sensing.latency_s``;
* **deliver**: due measurements go to the EKF of their (observer, target) track (one
  ``make_filter`` filter per pair, created at the pair's first measurement);
* **control** (controller grid): every track is propagated with its observer's known
  thrust (closedloop.runner.KnownThrust); shared estimates that arrived over the link
  are taken in; each active module forms the estimate of its goal frame (own track, or
  own track of ``via`` composed with via's shared estimate, tpods_vision.swarm.compose;
  a table goal from the motion capture of its own pose), turns it into its state in the
  goal frame (closedloop.relative.control_state), moves the set point out of the keep-out
  circles of the neighbours it tracks (swarm.contact.keepout_setpoint) and latches its
  controller's thrust command; sharing modules broadcast their estimates (lost with
  the link's probability, delivered after its latency); one log row per module and per
  track;
* **advance**: the active modules' thrusters (one ``ThrusterBank(batch=(N,))`` for all
  active modules, commanded together at each controller step: the per-module maths of
  N banks, but modules without a PWM/valve event in a step also run the batch's event
  segments (of zero length), so states differ from N separate banks at rounding level,
  ~1e-16) and rigid bodies (``Plant.step_batch`` over all active modules), the passive
  modules' prescribed motion, contact and table-edge events from the true states.

Ground truth reaches the sensor only through ``truth_at`` (the factory's argument).
"""

from __future__ import annotations

import bisect
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from tpods_vision.closedloop.relative import (
    control_state,
    mocap_relative,
    planar_to_T,
    relative_state,
)
from tpods_vision.closedloop.runner import KnownThrust
from tpods_vision.closedloop.target import TargetTrajectory
from tpods_vision.control.tracker import can_update_many, update_many
from tpods_vision.estimation.batch import BatchRelativeEKF, PoseBlock
from tpods_vision.estimation.filter import RelativeEKF
from tpods_vision.model.actuators import ThrusterBank
from tpods_vision.model.batch import advance_compiled, compiled_supported, warm_up_compiled
from tpods_vision.model.dynamics import Plant, wrap_angle
from tpods_vision.swarm.compose import compose, goal_frame_positions, propagate
from tpods_vision.swarm.contact import ContactMonitor, keepout_setpoint
from tpods_vision.swarm.scenario import TABLE, SwarmScenario
from tpods_vision.swarm.sensors import SwarmSensing

#: ``(truth_at, allowed) -> sensor``: ``allowed`` = {observer: set of target indices}.
SensorFactory = Callable[[Callable[[float], np.ndarray], dict[int, set[int]]], object]

STAGES = ("render", "detect", "pnp", "ekf", "link", "control", "dynamics", "contact")


@dataclass
class SwarmSensingBlock(SwarmSensing):
    """:class:`~tpods_vision.swarm.sensors.SwarmSensing` whose single-tag measurements
    come as one :class:`~tpods_vision.estimation.batch.PoseBlock` (arrays, no objects;
    rows sorted by observer and target, after each observer's ``measurements``)."""

    block: PoseBlock | None = None

    def as_measurements(self) -> dict:
        """{observer: [PoseMeasurement]} with the block's rows as objects, each
        observer's sorted by target (the object path's shape)."""
        out = {o: list(v) for o, v in self.measurements.items()}
        if self.block is not None:
            for o, m in zip(self.block.observer, self.block.measurements(), strict=True):
                out.setdefault(int(o), []).append(m)
        return {o: sorted(v, key=lambda m: m.target) for o, v in out.items()}


class BankRow:
    """One module's row of the run's batched :class:`ThrusterBank` (``batch=(N,)``):
    what the summary and :class:`~tpods_vision.closedloop.runner.KnownThrust` read."""

    def __init__(self, bank: ThrusterBank, row: int):
        self.bank, self.row = bank, int(row)

    @property
    def duty(self) -> np.ndarray:
        return self.bank.duty[self.row]

    @property
    def impulse_Ns(self) -> np.ndarray:
        return self.bank.impulse_Ns[self.row]

    @property
    def valve_open_s(self) -> np.ndarray:
        return self.bank.valve_open_s[self.row]


@dataclass
class Track:
    """One (observer, target) track: its filter and what it logged."""

    observer: int
    target: int
    ekf: object
    cameras: list[str] = field(default_factory=list)
    last_accept_t: float | None = None
    max_gap_s: float = 0.0       # longest time between accepted updates (capture times)
    # (t, z_true (3,), z_est (3,), var (3,), P (3, 3)) per controller step
    rows: list[tuple] = field(default_factory=list)


@dataclass
class ModuleRow:
    """One module at one controller step."""

    t: float
    module: int
    state: np.ndarray          # true (x, y, psi, u, v, r)
    cmd: np.ndarray            # thrust command (4,) [N]
    goal_err_m: float          # true position error to the final goal pose (NaN: none)
    goal_yaw_err: float        # [rad]
    setpoint: np.ndarray       # commanded set point in the goal frame (NaN: coasting)
    has_estimate: bool


@dataclass
class SwarmOutcome:
    """What a swarm run produced."""

    scenario: SwarmScenario
    modules: list[ModuleRow]
    tracks: dict[tuple[int, int], Track]
    events: list
    summary: dict
    complete: bool
    timings_s: dict[str, float]


def relative_poses(chasers: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """``relative_state(chaser, target)[:3]`` of many pairs (K, 6), (K, 6) -> (K, 3): the
    same operations (R(psi)^T as the transposed stack, its product with the position
    difference, the wrapped yaw difference), the same bits (tests/test_swarm_speed.py)."""
    c, s = np.cos(chasers[:, 2]), np.sin(chasers[:, 2])
    R = np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)
    p = (np.swapaxes(R, 1, 2) @ (targets[:, :2] - chasers[:, :2])[:, :, None])[:, :, 0]
    return np.column_stack([p, wrap_angle(targets[:, 2] - chasers[:, 2])])


def initial_states(sc: SwarmScenario) -> np.ndarray:
    """Module states (N, 6) in SI units (degrees in the file)."""
    return np.array([np.concatenate([m.state[:2], [np.radians(m.state[2])], m.state[3:5],
                                     [np.radians(m.state[5])]]) for m in sc.modules],
                    dtype=np.float64)


def pose_rad(p) -> np.ndarray:
    return np.array([p[0], p[1], np.radians(p[2])], dtype=np.float64)


class SwarmRunner:
    """Run one :class:`~tpods_vision.swarm.scenario.SwarmScenario`.

    At the end of :meth:`run` the sensor is released (``release_sensor``, a class
    switch: its worker processes stopped, its renderer's GL objects freed).

    Parameters
    ----------
    scenario : SwarmScenario
    plant : Plant
        Every module's rigid-body model (identical modules).
    actuators : ActuatorConfig
        Every active module's thruster model.
    controller_factory : callable ``(name, plant, period_s) -> controller``
    ekf_factory : callable ``() -> filter`` (a new track's filter)
    sensor_factory : SensorFactory, optional
        ``(truth_at, allowed) -> sensor``; ``None`` with ``sensing.mode = "truth"`` (no
        sensing, the true relative states). Built once per run.
    dt_s : float
    seed_sequence : numpy.random.SeedSequence
        Root of the run's noise streams (table mocap, link loss).
    edge_m : float
        The cube's edge (footprints for contact).
    """

    #: release the sensor when :meth:`run` ends (``RenderedSwarmSensor.release``)
    release_sensor: bool = True

    def __init__(self, scenario: SwarmScenario, plant: Plant, actuators, controller_factory,
                 ekf_factory, sensor_factory: SensorFactory | None, dt_s: float = 1e-3,
                 seed_sequence: np.random.SeedSequence | None = None, edge_m: float = 0.10,
                 progress: bool = False):
        self.sc, self.plant, self.actuators = scenario, plant, actuators
        self.controller_factory, self.ekf_factory = controller_factory, ekf_factory
        self.sensor_factory = sensor_factory
        if scenario.sensing.mode != "truth" and sensor_factory is None:
            raise ValueError(f"sensing.mode = {scenario.sensing.mode!r} needs a sensor")
        self.dt = float(dt_s)
        ss = seed_sequence if seed_sequence is not None else np.random.SeedSequence(
            scenario.seed)
        r_table, r_link = ss.spawn(2)
        self.rng_table = np.random.default_rng(r_table)
        self.rng_link = np.random.default_rng(r_link)
        self.edge_m = float(edge_m)
        self.progress = progress
        self._setup()

    # ------------------------------------------------------------------ setup
    def _setup(self) -> None:
        sc, plant, dt = self.sc, self.plant, self.dt
        n = len(sc.modules)
        self.n = n
        self.states = initial_states(sc)
        self.t, self.k = 0.0, 0
        m_thr = plant.B.shape[1]
        tmax = plant.params.thrust_max_N
        self.motions: dict[int, TargetTrajectory] = {}
        self.banks: dict[int, BankRow] = {}
        self.known: dict[int, KnownThrust] = {}
        self.controllers: dict[int, object] = {}
        self.commands = np.zeros((n, m_thr))
        for i, m in enumerate(sc.modules):
            if m.role == "passive":
                if m.motion.motion != "static":
                    self.motions[i] = TargetTrajectory(m.motion, self.states[i], plant)
                    self.states[i] = self.motions[i].state(0.0)
            else:
                self.known[i] = KnownThrust(self.actuators, tmax, ())
                if m.goal.relative_to:
                    self.controllers[i] = self.controller_factory(
                        sc.control.controller, plant, sc.control.period_s)
        self.active = [i for i, m in enumerate(sc.modules) if m.role != "passive"]
        self._batchable: bool | None = None       # control.tracker.can_update_many, at first use
        # one thruster bank for all active modules (batch=(n_active,)); row views
        self.bank = ThrusterBank(self.actuators, m_thr, tmax, batch=(len(self.active),))
        self.banks = {i: BankRow(self.bank, r) for r, i in enumerate(self.active)}
        names = sc.names
        self.allowed: dict[int, set[int]] = {}
        for i, m in enumerate(sc.modules):
            if m.observes:
                self.allowed[i] = ({names.index(s) for s in m.sees} if m.sees is not None
                                   else set(range(n)) - {i})
        self._allowed_mask = np.zeros((n, n), dtype=bool)     # [observer, target]
        for o, tgs in self.allowed.items():
            self._allowed_mask[o, sorted(tgs)] = True
        # goal frames: index, or -1 for the table
        self.goal_frame: dict[int, int] = {}
        self.hold: dict[int, np.ndarray] = {}
        for i in self.controllers:
            g = sc.modules[i].goal
            j = -1 if g.relative_to == TABLE else names.index(g.relative_to)
            self.goal_frame[i] = j
            z0 = relative_state(self.states[i], self._frame_state(j))
            self.hold[i] = control_state(z0)[:3]       # initial pose in the goal frame
        # shared estimates: (sender, target) -> receivers
        self.shares: dict[tuple[int, int], list[int]] = {}
        for i in self.controllers:
            g = sc.modules[i].goal
            if g.via:
                self._need_share(names.index(g.via), self.goal_frame[i], i)
        self.link_queue: list[tuple[float, int, int, int, float, np.ndarray, np.ndarray]] = []
        self.received: dict[tuple[int, int, int], tuple[float, np.ndarray, np.ndarray]] = {}
        self.link_counts = {"sent": 0, "lost": 0, "delivered": 0}
        self.tracks: dict[tuple[int, int], Track] = {}
        #: observer -> [(target, track)] by target (the control step's neighbours)
        self._by_observer: dict[int, list[tuple[int, Track]]] = {}
        # composed goal estimates (modules with a via): i -> [(t, z_true3, z_est3, P33)]
        self.composed: dict[int, list[tuple]] = {i: [] for i in self.controllers
                                                 if sc.modules[i].goal.via}
        self.pending: list[tuple[int, int, object]] = []
        self.monitor = ContactMonitor(self.edge_m, sc.contact.table_m, self._planned)
        self.module_rows: list[ModuleRow] = []
        self.times = dict.fromkeys(STAGES, 0.0)
        self.epochs = 0
        self.camera_images = 0
        s = sc.sensing
        rate = s.camera_rate_hz if s.mode == "vision" else s.mocap_rate_hz
        self.n_steps = int(round(sc.duration_s / dt))
        self.every_control = max(1, int(round(sc.control.period_s / dt)))
        self.every_sense = max(1, int(round(1.0 / (rate * dt)))) if s.mode != "truth" else 0
        self.latency_steps = int(round(s.latency_s / dt))
        self.every_link = max(1, int(round(sc.link.period_s / dt)))
        self.link_latency_steps = int(round(sc.link.latency_s / dt))
        # fine steps between sensing / delivery / controller steps in one compiled call
        # (model.batch.advance_compiled) when the bank is one it models; False: one
        # bank.step + step_batch per 1 ms step (the same maths, to rounding)
        self.compiled = compiled_supported(self.bank)
        if self.compiled and self.active:
            warm_up_compiled(self.bank, self.plant)     # numba's one-time load, not in run
        self.sensor = self.sensor_factory(self.truth_at, self.allowed) \
            if self.sensor_factory is not None else None
        # all tracks in one batched filter when the filter is the cv-model EKF and the
        # schedule never delivers a measurement captured before a track's time (the
        # batch has no replay): else one make_filter filter per track. Its prediction
        # compiled when the sensor asks (``compiled_filter``: the projection path's
        # ``compiled_ekf``; equal to the numpy prediction to rounding)
        probe = self.ekf_factory()
        self.batch = BatchRelativeEKF(probe.cfg, probe.plant, compiled=bool(
            getattr(self.sensor, "compiled_filter", False))) \
            if (type(probe) is RelativeEKF and BatchRelativeEKF.supports(probe.cfg)
                and self.in_order()) else None
        self.monitor.check(0.0, self.states)

    def in_order(self) -> bool:
        """Whether every measurement reaches its track no earlier than the track's time:
        no controller step (which predicts every track to its time) falls strictly between
        a sensing step and that epoch's delivery ``latency_steps`` later."""
        if not self.every_sense:
            return True
        S, C, L = self.every_sense, self.every_control, self.latency_steps
        period = S * C // np.gcd(S, C)
        for ks in range(0, period, S):
            first = (ks // C + 1) * C             # first controller step after ks
            if first < ks + L:
                return False
        return True

    def _need_share(self, sender: int, target: int, receiver: int) -> None:
        key = (sender, target)
        if receiver not in self.shares.setdefault(key, []):
            self.shares[key].append(receiver)
        g = self.sc.modules[sender].goal
        if self.goal_frame.get(sender) == target and g.via:     # its own estimate is shared
            self._need_share(self.sc.index(g.via), target, sender)

    def _frame_state(self, j: int) -> np.ndarray:
        return np.zeros(6) if j < 0 else self.states[j]

    def _planned(self, i: int, j: int, t: float) -> bool:
        for a, b in ((i, j), (j, i)):
            g = self.sc.modules[a].goal
            if g.dock and self.goal_frame.get(a) == b and t >= g.start_s:
                return True
        return False

    def truth_at(self, t: float) -> np.ndarray:
        """True module states (N, 6) at ``t`` (only the loop's present exists)."""
        if abs(float(t) - self.t) > 0.5 * self.dt:
            raise ValueError(f"truth requested at t={t!r} s, the loop is at t={self.t!r} s")
        return self.states.copy()

    # ------------------------------------------------------------------ stages
    def _track(self, o: int, tg: int) -> Track:
        tr = self.tracks.get((o, tg))
        if tr is None:
            ekf = self.batch.new_track() if self.batch is not None else self.ekf_factory()
            tr = self.tracks[(o, tg)] = Track(o, tg, ekf)
            mine = self._by_observer.setdefault(o, [])
            mine.insert(bisect.bisect([k for k, _ in mine], tg), (tg, tr))
        return tr

    def sense(self) -> None:
        pred = {}
        if getattr(self.sensor, "uses_prediction", True):
            for (o, tg), tr in self.tracks.items():
                if tr.ekf.initialised:
                    pred.setdefault(o, {})[tg] = planar_to_T(
                        np.asarray(tr.ekf.relative_pose()))
        res = self.sensor(self.t, pred)
        self.epochs += 1
        self.camera_images += res.cameras
        self.times["render"] += res.render_s
        self.times["detect"] += res.detect_s
        self.times["pnp"] += res.pnp_s
        due = self.k + self.latency_steps
        for o in sorted(res.measurements):
            for m in res.measurements[o]:
                if m.target in self.allowed.get(o, ()):
                    self.pending.append((due, o, m))
        blk = getattr(res, "block", None)
        if blk is not None and len(blk):
            ok = self._allowed_mask[blk.observer, blk.target]
            if ok.any():
                self.pending.append((due, -1, blk if ok.all() else blk.take(ok)))

    def deliver(self) -> None:
        due = [p for p in self.pending if p[0] <= self.k]
        if not due:
            return
        self.pending = [p for p in self.pending if p[0] > self.k]
        t0 = time.perf_counter()
        seg: list[tuple[int, int, object]] = []      # a run of measurement objects
        for p in due:
            if isinstance(p[2], PoseBlock):
                self._deliver_objects(seg)
                seg = []
                self._deliver_block(p[2])
            else:
                seg.append(p)
        self._deliver_objects(seg)
        self.times["ekf"] += time.perf_counter() - t0

    def _deliver_objects(self, due: list[tuple[int, int, object]]) -> None:
        """Due measurement objects to their tracks (all in one batched update)."""
        if not due:
            return
        trs = [self._track(o, m.target) for _, o, m in due]
        if self.batch is not None:      # every due measurement in one batched update
            res = self.batch.update([(tr.ekf.row, p[2]) for tr, p in zip(trs, due,
                                                                         strict=True)])
        else:
            res = [tr.ekf.update(p[2]) for tr, p in zip(trs, due, strict=True)]
        for (_, _, m), tr, r in zip(due, trs, res, strict=True):
            if r.accepted:
                self._accepted(tr, m.t, m.cameras)

    def _deliver_block(self, blk: PoseBlock) -> None:
        """A due :class:`PoseBlock` to its tracks: one ``update_block`` of the batched
        filter (the same bits as its measurement objects through ``update``), or its
        objects through the per-track filters."""
        if self.batch is None:
            self._deliver_objects([(0, int(o), m) for o, m in
                                   zip(blk.observer, blk.measurements(), strict=True)])
            return
        trs = [self._track(int(o), int(tg)) for o, tg in zip(blk.observer, blk.target,
                                                             strict=True)]
        acc = self.batch.update_block([tr.ekf.row for tr in trs], blk)
        for a in np.flatnonzero(acc):
            self._accepted(trs[a], blk.t, (blk.camera[a],))

    @staticmethod
    def _accepted(tr: Track, t_meas: float, cameras) -> None:
        if tr.last_accept_t is not None:
            tr.max_gap_s = max(tr.max_gap_s, t_meas - tr.last_accept_t)
        tr.last_accept_t = t_meas
        for c in cameras:
            if not tr.cameras or tr.cameras[-1] != c:
                tr.cameras.append(c)

    def _estimate(self, o: int, tg: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Module o's estimate of module tg (z (7,), P (7, 7)) at t, or None."""
        g = self.sc.modules[o].goal
        if self.goal_frame.get(o) == tg and g.via:
            via = self.sc.index(g.via)
            own = self._own(o, via)
            msg = self.received.get((o, via, tg))
            if own is None or msg is None:
                return None
            t_sent, z_bc, P_bc = msg
            z_bc, P_bc = propagate(z_bc, P_bc, self.t - t_sent, self.sc.link.accel_std_mps2)
            return compose(own[0], own[1], z_bc, P_bc)
        return self._own(o, tg)

    def _own(self, o: int, tg: int) -> tuple[np.ndarray, np.ndarray] | None:
        if self.sensor is None:      # truth mode
            return relative_state(self.states[o], self.states[tg]), np.zeros((7, 7))
        tr = self.tracks.get((o, tg))
        if tr is None or not tr.ekf.initialised:
            return None
        return (np.asarray(tr.ekf.x, dtype=float)[:7].copy(),
                np.asarray(tr.ekf.P, dtype=float)[:7, :7].copy())

    def _own_pose(self, o: int, tg: int) -> np.ndarray | None:
        """Module o's own estimate of module tg's relative pose (3,) (as ``_own``'s
        first three entries), or None."""
        if self.sensor is None:      # truth mode
            return relative_state(self.states[o], self.states[tg])[:3]
        tr = self.tracks.get((o, tg))
        if tr is None or not tr.ekf.initialised:
            return None
        return np.asarray(tr.ekf.relative_pose(), dtype=float)

    def _table_estimate(self, o: int) -> tuple[np.ndarray, np.ndarray]:
        """The table origin seen from module o, from the motion capture of o's pose."""
        s = self.sc.sensing
        sp, sy = s.mocap_pos_std_mm / 1000.0, np.radians(s.mocap_yaw_std_deg)
        own = self.states[o]
        if self.sensor is None:
            return relative_state(own, np.zeros(6)), np.zeros((7, 7))
        meas = own[:3] + self.rng_table.standard_normal(3) * np.array([sp, sp, sy])
        rel, cov = mocap_relative(meas, np.zeros(3), sp, sy)
        cov = cov - np.diag([sp ** 2, sp ** 2, sy ** 2])     # the table's pose is exact
        z = relative_state(np.r_[meas, own[3:]], np.zeros(6))   # velocity: own (IMU) rate
        z[:3] = rel
        P = np.zeros((7, 7))
        P[:3, :3] = cov
        return z, P

    def control(self) -> None:
        t = self.t
        t0 = time.perf_counter()
        known: dict[int, np.ndarray] = {}       # each observer's known thrust, once
        for (o, _tg) in self.tracks:
            if o not in known:
                known[o] = self.known[o](self.banks[o], self.commands[o]) \
                    if o in self.banks else np.zeros(self.commands.shape[1])
        if self.batch is not None and self.tracks:      # all tracks in one call
            self.batch.predict_thrust([tr.ekf.row for tr in self.tracks.values()], t,
                                      np.array([known[o] for (o, _tg) in self.tracks]))
        else:
            for (o, _tg), tr in self.tracks.items():
                tr.ekf.predict_thrust(t, known[o].copy())
        self.times["ekf"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        self._link_receive()
        if self.k % self.every_link == 0:
            self._link_send()
        self.times["link"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        self._control_modules()
        if self.active:          # every active module's command, latched at t together
            self.bank.command(self.commands[self.active], self.t)
        self.times["control"] += time.perf_counter() - t0
        if self.batch is not None and self.tracks:     # every track's row at once
            trs = list(self.tracks.values())
            rows = np.array([tr.ekf.row for tr in trs])
            ok = self.batch.initialised[rows]
            ZE = np.where(ok[:, None], self.batch.x[rows, :3], np.nan)
            P3s = np.where(ok[:, None, None], self.batch.P[rows, :3, :3], np.nan)
            V3 = np.diagonal(P3s, axis1=1, axis2=2).copy()
            keys = np.array(list(self.tracks), dtype=np.intp)
            ZT = relative_poses(self.states[keys[:, 0]], self.states[keys[:, 1]])
            for a, tr in enumerate(trs):
                tr.rows.append((t, ZT[a], ZE[a], V3[a], P3s[a]))
            return
        for (o, tg), tr in self.tracks.items():
            zt = relative_state(self.states[o], self.states[tg])[:3]
            if tr.ekf.initialised:
                ze = np.asarray(tr.ekf.x, dtype=float)[:3].reshape(-1)
                P3 = np.asarray(tr.ekf.P, dtype=float)[:3, :3].copy()
            else:
                ze, P3 = np.full(3, np.nan), np.full((3, 3), np.nan)
            tr.rows.append((t, zt, ze.copy(), np.diag(P3).copy(), P3))

    def _link_receive(self) -> None:
        keep = []
        for item in self.link_queue:
            arrive, sender, target, receiver, t_sent, z, P = item
            if arrive <= self.k:
                self.received[(receiver, sender, target)] = (t_sent, z, P)
                self.link_counts["delivered"] += 1
            else:
                keep.append(item)
        self.link_queue = keep

    def _link_send(self) -> None:
        for (sender, target), receivers in sorted(self.shares.items()):
            est = self._estimate(sender, target)
            if est is None:
                continue
            for r in receivers:
                self.link_counts["sent"] += 1
                if self.rng_link.random() < self.sc.link.loss:
                    self.link_counts["lost"] += 1
                    continue
                self.link_queue.append((self.k + self.link_latency_steps, sender, target, r,
                                        self.t, est[0].copy(), est[1].copy()))

    def _setpoint(self, i: int) -> np.ndarray:
        g = self.sc.modules[i].goal
        if self.t >= g.start_s:
            return pose_rad(g.pose)
        return pose_rad(g.staging) if g.staging is not None else self.hold[i].copy()

    def _control_prepare(self, i: int) -> tuple:
        """Module i's controller input at t: (i, goal frame j, whether it has an
        estimate, its state in the goal frame, its set point after the keep-out)."""
        sp = np.full(3, np.nan)
        x_ctrl = None
        has = False
        j = self.goal_frame.get(i)
        if i in self.controllers:
            est = self._table_estimate(i) if j == -1 else self._estimate(i, j)
            if i in self.composed and j is not None and j >= 0:
                zt = relative_state(self.states[i], self.states[j])[:3]
                self.composed[i].append((self.t, zt, None if est is None else est[0][:3].copy(),
                                         None if est is None else est[1][:3, :3].copy()))
            if est is not None and np.all(np.isfinite(est[0])):
                has = True
                z = est[0]
                x_ctrl = control_state(z)
                sp = self._setpoint(i)
                zks = []
                g = self.sc.modules[i].goal
                # neighbours by index (truth: every module; else the initialised tracks)
                near = [(k, None) for k in range(self.n)] if self.sensor is None \
                    else self._by_observer.get(i, ())
                for k, tr in near:
                    if k in (i, j) or self._planned(i, k, self.t):
                        continue            # a docking partner is no obstacle
                    if tr is None:
                        zks.append(self._own_pose(i, k))
                    elif tr.ekf.initialised:              # as _own_pose
                        zks.append(np.asarray(tr.ekf.relative_pose(), dtype=float))
                obstacles = goal_frame_positions(z, zks)       # as goal_frame_position
                if j >= 0 and not (g.dock and self.t >= g.start_s):
                    obstacles = np.vstack([obstacles, np.zeros((1, 2))])
                sp = keepout_setpoint(sp, x_ctrl[:2], obstacles, self.sc.contact.keepout_m)
        return i, j, has, x_ctrl, sp

    def _control_modules(self) -> None:
        """Every module's command at t: inputs per module, the controllers' updates in
        one :func:`~tpods_vision.control.tracker.update_many` call (the same bits as
        one ``update`` each), then each module's command and log row."""
        preps = [self._control_prepare(i) for i in range(self.n)]
        upd = [p for p in preps if p[2]]
        cmd_of: dict[int, np.ndarray] = {}
        if upd:
            if self._batchable is None:      # every controller of the run, once
                self._batchable = can_update_many(list(self.controllers.values()))
            cmds = update_many([self.controllers[p[0]] for p in upd], self.t,
                               np.array([p[3] for p in upd]), np.array([p[4] for p in upd]),
                               batchable=self._batchable)
            cmd_of = {p[0]: np.asarray(c, dtype=float) for p, c in zip(upd, cmds,
                                                                     strict=True)}
        m_thr = self.commands.shape[1]
        for i, j, has, _x, sp in preps:
            cmd = cmd_of.get(i, np.zeros(m_thr))
            if i in self.banks:
                self.commands[i] = cmd       # latched by control() for all modules at once
            err, yerr = np.nan, np.nan
            if j is not None:
                q = control_state(relative_state(self.states[i], self._frame_state(j)))
                gp = pose_rad(self.sc.modules[i].goal.pose)
                err = float(np.hypot(q[0] - gp[0], q[1] - gp[1]))
                yerr = float(wrap_angle(q[2] - gp[2]))
            self.module_rows.append(ModuleRow(self.t, i, self.states[i].copy(), cmd.copy(),
                                              err, yerr, sp.copy(), has))

    def advance(self) -> None:
        dt = self.dt
        t0 = time.perf_counter()
        if self.active:
            thr = self.bank.step(dt)
            self.states[self.active] = self.plant.step_batch(self.states[self.active], thr, dt)
        for i, mo in self.motions.items():
            self.states[i] = mo.advance(self.t + dt, dt)
        self.times["dynamics"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        self.monitor.check(self.t + dt, self.states)
        self.times["contact"] += time.perf_counter() - t0

    def advance_span(self, m: int) -> None:
        """``m`` fine steps from the present (step ``self.k``) in which nothing but the
        dynamics happens: the active modules' thrusters and bodies in one compiled call,
        the passive modules' prescribed motion and the contact monitor per step."""
        if m <= 1 or not self.compiled:
            k0 = self.k
            for j in range(m):
                self.k, self.t = k0 + j, (k0 + j) * self.dt
                self.advance()
            self.k, self.t = k0, k0 * self.dt
            return
        dt, k0 = self.dt, self.k
        t0 = time.perf_counter()
        seq = np.repeat(self.states[None], m, axis=0)
        if self.active:
            seq[:, self.active] = advance_compiled(self.bank, self.plant,
                                                   self.states[self.active], m, dt)
        ts = [(k0 + j) * dt + dt for j in range(m)]
        for i, mo in self.motions.items():
            for j in range(m):
                seq[j, i] = mo.advance(ts[j], dt)
        self.states = seq[-1].copy()
        self.times["dynamics"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        self.monitor.check_many(ts, seq)
        self.times["contact"] += time.perf_counter() - t0

    def next_event(self) -> int:
        """The first fine step after the present at which the loop senses, delivers or
        controls (or the end)."""
        k = self.k
        nxt = min(self.n_steps, (k // self.every_control + 1) * self.every_control)
        if self.sensor is not None:
            nxt = min(nxt, (k // self.every_sense + 1) * self.every_sense)
        if self.pending:
            nxt = min(nxt, min(p[0] for p in self.pending))
        return max(nxt, k + 1)

    def step(self) -> int:
        """The present step's sensing, delivery and control, then the dynamics up to
        the next step at which any of them happens; returns that step."""
        if self.sensor is not None and self.k % self.every_sense == 0:
            self.sense()
        if self.pending:
            self.deliver()
        if self.k % self.every_control == 0:
            self.control()
        if self.k >= self.n_steps:
            return self.k + 1
        nxt = self.next_event()
        self.advance_span(nxt - self.k)
        return nxt

    # --------------------------------------------------------------------- run
    def run(self) -> SwarmOutcome:
        complete = True
        wall0 = time.perf_counter()
        bar = None
        if self.progress:
            from tpods_vision.report import progress as tqdm

            bar = tqdm(total=self.n_steps, unit="ms", desc=self.sc.name, leave=False,
                       mininterval=0.5)
        try:
            k = 0
            while k <= self.n_steps:
                self.k, self.t = k, k * self.dt
                nxt = self.step()
                if bar is not None:
                    bar.update(min(nxt, self.n_steps) - k)
                k = nxt
        except KeyboardInterrupt:
            complete = False
        finally:
            if bar is not None:
                bar.close()
            # the rendered sensor's workers stopped and its renderer's GL objects freed
            release = getattr(self.sensor, "release", None) if self.release_sensor else None
            if release is not None:
                release()
        wall = time.perf_counter() - wall0
        summary = summarize(self, wall, complete)
        return SwarmOutcome(self.sc, self.module_rows, self.tracks, self.monitor.events,
                            summary, complete, dict(self.times))


def track_key(sc: SwarmScenario, o: int, tg: int) -> str:
    """The track id: "observer->target" (module names)."""
    return f"{sc.modules[o].name}->{sc.modules[tg].name}"


def summarize(r: SwarmRunner, wall: float, complete: bool) -> dict:
    """Summary of a swarm run (docs/multi-module.md)."""
    sc = r.sc
    names = sc.names
    sim_t = r.module_rows[-1].t if r.module_rows else 0.0
    out: dict = {"complete": complete, "scenario": sc.name, "modules": len(sc.modules),
                 "active": len(r.active), "sensing": sc.sensing.mode,
                 "sim_time_s": sim_t, "wall_time_s": wall, "rtf": sim_t / max(wall, 1e-9)}
    out.update(r.monitor.counts())
    out["contact_events"] = [e.as_dict(names) for e in r.monitor.events]
    # goal errors over the settled window
    per = {}
    sq_all = []
    for i in r.controllers:
        rows = [row for row in r.module_rows if row.module == i and row.t >= sc.settle]
        e = np.array([row.goal_err_m for row in rows])
        y = np.array([row.goal_yaw_err for row in rows])
        if e.size:
            per[names[i]] = {"goal_rms_mm": 1000 * float(np.sqrt(np.mean(e ** 2))),
                             "goal_final_mm": 1000 * float(e[-1]),
                             "goal_rms_yaw_deg": float(np.degrees(np.sqrt(np.mean(y ** 2))))}
            sq_all.extend((e ** 2).tolist())
    out["goals"] = per
    if sc.formation:
        out["formation_rms_mm"] = 1000 * float(np.sqrt(np.mean(sq_all))) if sq_all else None
    tracks = {}
    pooled: list[tuple[np.ndarray, list[float]]] = []
    for (o, tg), tr in sorted(r.tracks.items()):
        zt = np.array([row[1] for row in tr.rows]).reshape(-1, 3)
        ze = np.array([row[2] for row in tr.rows]).reshape(-1, 3)
        ok = np.all(np.isfinite(ze), axis=1)
        d = {"inits": int(tr.ekf.stats.get("init", 0)), "lost": int(tr.ekf.stats.get("lost", 0)),
             "accepted": int(tr.ekf.counters.get("accepted", 0)),
             "gated": int(tr.ekf.counters.get("gated", 0)), "cameras": list(tr.cameras),
             "tracked_frac": float(ok.mean()) if ok.size else 0.0,
             "max_gap_s": tr.max_gap_s}
        if ok.any():
            e = ze[ok] - zt[ok]
            e[:, 2] = wrap_angle(e[:, 2])
            d["est_rmse_pos_mm"] = 1000 * float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))
            d["est_rmse_yaw_deg"] = float(np.degrees(np.sqrt(np.mean(e[:, 2] ** 2))))
            P3 = [row[4] for row, good in zip(tr.rows, ok, strict=True) if good]
            nees = [float(ei @ np.linalg.solve(P, ei)) for ei, P in zip(e, P3, strict=True)]
            d["nees_mean"] = float(np.mean(nees))
            pooled.append((e, nees))
        else:
            d["est_rmse_pos_mm"] = d["est_rmse_yaw_deg"] = None
        tracks[track_key(sc, o, tg)] = d
    out["tracks"] = tracks
    if pooled:     # every track's samples together
        e = np.concatenate([p[0] for p in pooled])
        out["est_rmse_pos_mm"] = 1000 * float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))
        out["est_rmse_yaw_deg"] = float(np.degrees(np.sqrt(np.mean(e[:, 2] ** 2))))
        out["nees_mean"] = float(np.mean(np.concatenate([p[1] for p in pooled])))
    else:
        out["est_rmse_pos_mm"] = out["est_rmse_yaw_deg"] = out["nees_mean"] = None
    comp = {}
    for i, rows in r.composed.items():
        g = sc.modules[i].goal
        ok = [(zt, ze, P) for _, zt, ze, P in rows if ze is not None]
        d = {"available_frac": len(ok) / max(len(rows), 1)}
        if ok:
            e = np.array([ze - zt for zt, ze, _ in ok])
            e[:, 2] = wrap_angle(e[:, 2])
            nees = [float(ei @ np.linalg.solve(P, ei)) for ei, (_, _, P) in zip(e, ok,
                                                                                 strict=True)]
            d.update(est_rmse_pos_mm=1000 * float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, 1)))),
                     est_rmse_yaw_deg=float(np.degrees(np.sqrt(np.mean(e[:, 2] ** 2)))),
                     nees_mean=float(np.mean(nees)))
        comp[f"{names[i]}->{g.relative_to} via {g.via}"] = d
    if comp:
        out["composed"] = comp
    out["link"] = dict(r.link_counts)
    out["impulse_Ns"] = {names[i]: float(np.sum(r.banks[i].impulse_Ns)) for i in r.active}
    out["valve_open_s"] = {names[i]: float(np.sum(r.banks[i].valve_open_s)) for i in r.active}
    n_ctrl = max(1, sum(row.module == 0 for row in r.module_rows))
    out["ms_per_step"] = {k: 1000 * v / n_ctrl for k, v in r.times.items()}
    out["camera_images"] = r.camera_images
    out["s_per_sim_s"] = {k: v / max(sim_t, 1e-9) for k, v in r.times.items()}
    return out
