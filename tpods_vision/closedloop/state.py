"""Typed records of the closed loop: the loop state, its components, the log rows.

The runner (:mod:`tpods_vision.closedloop.runner`) advances a :class:`LoopState`
through four stages per fine step (sense, deliver, control, advance). The state holds
arrays over *all* modules of the scene, with the roles as data (``roles``,
``chaser``, ``target``), so that a loop with more modules (several chasers, several
targets) changes the stages, not the records. Extensions (telemetry, an IMU, another
controller, a sensing profile) attach as :class:`Hooks` called after each stage, or
replace a component of :class:`LoopParts`.

Log rows are :class:`LogRow` records; :meth:`LogRow.as_dict` gives the flat columns
of ``log.parquet`` (names and values as before the records existed) and
:meth:`RunLog.columns` the column arrays that :func:`~tpods_vision.closedloop.runner.
summarize` and the plots read.
"""

from __future__ import annotations

from array import array
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from tpods_vision.vision.measurement import PoseMeasurement

if TYPE_CHECKING:
    from tpods_vision.closedloop.vision import VisionSensor
    from tpods_vision.control.reference import Reference
    from tpods_vision.model.actuators import ThrusterBank
    from tpods_vision.model.dynamics import Plant

#: Ground truth as the loop exposes it: time [s] -> true module states (N, 6).
TruthFn = Callable[[float], np.ndarray]



class ModuleMotion(Protocol):
    """A module moved by its own model rather than by the loop's banks (the target's
    :class:`~tpods_vision.closedloop.target.TargetTrajectory` or
    :class:`~tpods_vision.closedloop.target.ControlledTarget`)."""

    def state(self, t: float) -> np.ndarray:
        """State (6,) at time ``t`` [s]."""
        ...

    def advance(self, t_next: float, dt: float) -> np.ndarray:
        """Move one fine step ``dt`` to ``t_next`` [s]; the new state (6,)."""
        ...


_STATE = ("x", "y", "psi", "u", "v", "r")
_REL = ("px", "py", "psi", "vx", "vy", "r_o", "r_t")
#: The chaser's camera faces: ``log.parquet`` has one ``det_<face>`` column for each, in
#: every run (null where no vision epoch has reported: mocap and truth runs, and the
#: steps before the first camera frame), so every run has one schema (docs/run-log.md).
DET_FACES = ("+x", "+y", "-x", "-y")


@dataclass(frozen=True)
class LogRow:
    """One controller step of the chaser's log.

    Attributes
    ----------
    t : float
        Time [s].
    chaser, target : ndarray (6,)
        True module states (x, y, psi, u, v, r) [m, rad, m/s, rad/s].
    z_true, z_est : ndarray (7,)
        True and estimated relative state (px, py, psi, vx, vy, r_o, r_t)
        (:mod:`tpods_vision.closedloop.relative`); NaN before the track exists.
    P : ndarray (7, 7)
        Covariance of ``z_est`` (zeros with truth feedback).
    innovation : ndarray (3,)
        Last accepted pose innovation; ``nis`` its normalised square.
    cmd, thrust, valve_frac : ndarray (m,)
        Latched command [N], mean thrust [N] and valve-open fraction over the control
        interval just ended (instantaneous values alias with the PWM period).
    valve : ndarray (m,) of bool
        Valve states at t.
    goal_standoff_m, goal_rel_psi : float
        The goal at t: stand-off [m] and relative heading [rad].
    detections : dict camera -> int
        Tags detected per camera at the last vision epoch.
    """

    t: float
    chaser: np.ndarray
    target: np.ndarray
    z_true: np.ndarray
    z_est: np.ndarray
    P: np.ndarray
    innovation: np.ndarray
    nis: float
    cmd: np.ndarray
    thrust: np.ndarray
    valve_frac: np.ndarray
    valve: np.ndarray
    goal_standoff_m: float
    goal_rel_psi: float
    detections: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The flat ``log.parquet`` columns of this row (names fixed by the run format)."""
        row: dict[str, Any] = {"t": self.t}
        for name, vec in (("chaser", self.chaser), ("target", self.target)):
            for j, s in enumerate(_STATE):
                row[f"{name}_{s}"] = float(vec[j])
        for j, s in enumerate(_REL):
            row[f"true_{s}"] = float(self.z_true[j])
            row[f"est_{s}"] = float(self.z_est[j])
            row[f"var_{s}"] = float(self.P[j, j])
        row["cov_px_py"] = float(self.P[0, 1])
        row["cov_px_psi"] = float(self.P[0, 2])
        row["cov_py_psi"] = float(self.P[1, 2])
        for j in range(3):
            row[f"innov_{j}"] = float(self.innovation[j])
        row["nis"] = float(self.nis)
        for j in range(len(self.cmd)):
            row[f"cmd_T{j + 1}"] = float(self.cmd[j])
            row[f"thrust_T{j + 1}"] = float(self.thrust[j])
            row[f"valve_frac_T{j + 1}"] = float(self.valve_frac[j])
            row[f"valve_T{j + 1}"] = bool(self.valve[j])
        row["goal_standoff_m"] = float(self.goal_standoff_m)
        row["goal_rel_psi"] = float(self.goal_rel_psi)
        det = self.detections
        row["detections"] = int(sum(det.values())) if det else None
        by_face = {cam.rsplit("/", 1)[-1]: int(n) for cam, n in (det or {}).items()}
        for face in DET_FACES:
            row[f"det_{face}"] = by_face.get(face, 0) if det else None
        return row


class RunLog:
    """The per-controller-step log of a run: :class:`LogRow` records in time order.

    Held packed, so that a long run's memory grows by what the log holds and not by
    the Python objects around it: a row whose detections are final is stored as one
    row of a float64 table (its time, states, estimate, the whole covariance, ... in
    :meth:`_pack_final`'s order: ~0.9 kB a row with 8 thrusters, against ~2.3 kB for the
    record's dozen small arrays) and its detections as one shared tuple per distinct
    pattern; indexing and iteration give the :class:`LogRow` back, the same values
    bit for bit (float64 in, float64 out; the valve states in their own dtype).
    A row appended with ``final=False`` (the pipelined runner's rows whose epoch is
    still in process: their detections dict is filled in later) stays a record until
    :meth:`finalise`; rows of another shape than the first (not the runner's) are kept
    as records, unpacked.
    """

    #: final rows kept as records before the oldest are packed, in one batch
    BATCH = 64
    #: packed rows per float64 table
    BLOCK = 256

    def __init__(self, rows: list[LogRow] | None = None):
        self._blocks: list[np.ndarray] = []  # packed rows, BLOCK to a table
        self._n = 0                         # packed rows
        self._dets: list[tuple[tuple[str, int], ...]] = []
        self._det_pool: dict[tuple, tuple] = {}
        self._layout: tuple | None = None   # (m,) of the packed rows
        self._tail: list[LogRow] = []       # records: not packed yet
        self._final = 0                     # of the tail, the first rows that are final
        self._loose = False                 # a row that cannot be packed: all records
        for r in rows or ():
            self.append(r)

    # ------------------------------------------------------------------ records
    def append(self, row: LogRow, final: bool = True) -> None:
        """Add a row; ``final`` False: its detections are still to be filled in (it
        and every later row stay records until :meth:`finalise`)."""
        self._tail.append(row)
        if final and self._final == len(self._tail) - 1:
            self._final += 1
        if self._final >= 2 * self.BATCH:
            self._pack_final(self._final - self.BATCH)

    def finalise(self) -> None:
        """Every row so far has its final detections (their epoch was booked)."""
        self._final = len(self._tail)

    @property
    def rows(self) -> list[LogRow]:
        """All rows as records (a new list)."""
        return list(self)

    def __len__(self) -> int:
        return self._n + len(self._tail)

    def __iter__(self) -> Iterator[LogRow]:
        for i in range(self._n):
            yield self._unpack(i)
        yield from list(self._tail)

    def __getitem__(self, i: int) -> LogRow:
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError("log row index out of range")
        return self._unpack(i) if i < self._n else self._tail[i - self._n]

    def __bool__(self) -> bool:
        return len(self) > 0

    def columns(self) -> dict[str, np.ndarray]:
        """Column arrays in first-seen order; a missing value (``None``: no vision epoch
        yet, or no vision) is NaN here and null in ``log.parquet``."""
        dicts = [r.as_dict() for r in self]
        keys: dict[str, None] = {}
        for d in dicts:
            for k in d:
                keys.setdefault(k, None)
        cols = {}
        for k in keys:
            vals = [d.get(k) for d in dicts]
            if any(v is None for v in vals):
                vals = [np.nan if v is None else float(v) for v in vals]
            cols[k] = np.array(vals)
        return cols

    # ------------------------------------------------------------------ packing
    @staticmethod
    def _layout_of(row: LogRow) -> tuple | None:
        """(m,) if the row has the runner's shapes and dtypes (float64 arrays, bool
        valves, float scalars), else None: kept as a record."""
        m = np.shape(row.cmd)
        shapes = {"chaser": (6,), "target": (6,), "z_true": (7,), "z_est": (7,),
                  "P": (7, 7), "innovation": (3,), "cmd": m, "thrust": m,
                  "valve_frac": m, "valve": m}
        for name, shape in shapes.items():
            v = getattr(row, name)
            if not isinstance(v, np.ndarray) or v.shape != shape or len(m) != 1:
                return None
            if v.dtype != (np.bool_ if name == "valve" else np.float64):
                return None
        if not all(isinstance(x, float) for x in (row.t, row.nis, row.goal_standoff_m,
                                                   row.goal_rel_psi)):
            return None
        return (m[0],)

    def _pack_final(self, count: int) -> None:
        """Pack the first ``count`` rows of the tail (all final)."""
        if self._loose or count <= 0:
            return
        rows = self._tail[:count]
        if self._layout is None:
            self._layout = self._layout_of(rows[0])
        if self._layout is None or any(self._layout_of(r) != self._layout for r in rows):
            self._loose = True              # kept as records from here on
            return
        m = self._layout[0]
        for j, r in enumerate(rows):
            i = self._n + j
            if i % self.BLOCK == 0:         # fixed-size blocks: nothing copied to grow
                self._blocks.append(np.empty((self.BLOCK, 82 + 4 * m)))
            b = self._blocks[i // self.BLOCK][i % self.BLOCK]
            b[0] = r.t
            b[1:7], b[7:13], b[13:20], b[20:27] = r.chaser, r.target, r.z_true, r.z_est
            b[27:76] = r.P.reshape(-1)
            b[76:79] = r.innovation
            b[79], b[80], b[81] = r.nis, r.goal_standoff_m, r.goal_rel_psi
            b[82: 82 + m], b[82 + m: 82 + 2 * m] = r.cmd, r.thrust
            b[82 + 2 * m: 82 + 3 * m] = r.valve_frac
            b[82 + 3 * m: 82 + 4 * m] = r.valve            # bool: 0.0 / 1.0, exact
            det = tuple(r.detections.items())
            self._dets.append(self._det_pool.setdefault(det, det))
        del self._tail[:count]
        self._final -= count
        self._n += count

    def _unpack(self, i: int) -> LogRow:
        m = self._layout[0]
        b = self._blocks[i // self.BLOCK][i % self.BLOCK]
        o = 82
        return LogRow(t=float(b[0]), chaser=b[1:7].copy(), target=b[7:13].copy(),
                      z_true=b[13:20].copy(), z_est=b[20:27].copy(),
                      P=b[27:76].reshape(7, 7).copy(), innovation=b[76:79].copy(),
                      nis=float(b[79]), cmd=b[o: o + m].copy(),
                      thrust=b[o + m: o + 2 * m].copy(),
                      valve_frac=b[o + 2 * m: o + 3 * m].copy(),
                      valve=b[o + 3 * m: o + 4 * m] != 0.0,
                      goal_standoff_m=float(b[80]), goal_rel_psi=float(b[81]),
                      detections=dict(self._dets[i]))


@dataclass(frozen=True)
class Snapshot:
    """Camera images of the chaser at one vision epoch, with the detected tag corners."""

    t: float
    images: dict[str, np.ndarray]
    detections: dict[str, list[tuple[int, np.ndarray]]]


@dataclass
class MeasurementCounts:
    """Sensing epochs, epochs with a measurement of the target, and the EKF's verdicts."""

    epochs: int = 0
    measured: int = 0
    accepted: int = 0
    gated: int = 0
    other: dict[str, int] = field(default_factory=dict)   # reason -> count

    def reject(self, reason: str) -> None:
        if reason == "gated":
            self.gated += 1
        else:
            self.other[reason] = self.other.get(reason, 0) + 1


@dataclass
class StageTimes:
    """Wall time spent in each stage over the run [s]."""

    render: float = 0.0
    detect: float = 0.0
    pnp: float = 0.0
    ekf: float = 0.0
    control: float = 0.0
    dynamics: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class Schedule:
    """The loop's grids in fine steps of ``dt`` [s]: controller, sensing (0: none),
    capture-to-filter latency; ``n_steps`` fine steps in all."""

    dt: float
    n_steps: int
    every_control: int
    every_sense: int
    latency_steps: int


@dataclass
class Hooks:
    """Callables run after each stage, in list order: ``fn(state, ...)``. ``sense``
    hooks also get the measurements of the epoch, ``deliver`` hooks the (measurement,
    EKF UpdateResult) pairs delivered (called only when some were due), ``control``
    hooks the row just logged, ``advance`` hooks nothing more.
    They may read everything and append their own records; a hook that changes the
    state changes the run (and then owns the consequences for bit identity)."""

    sense: list[Callable[[LoopState, list[PoseMeasurement]], None]] = field(
        default_factory=list)
    deliver: list[Callable[[LoopState, list[tuple[PoseMeasurement, Any]]], None]] = field(
        default_factory=list)
    control: list[Callable[[LoopState, LogRow], None]] = field(default_factory=list)
    advance: list[Callable[[LoopState], None]] = field(default_factory=list)


@dataclass
class LoopParts:
    """The components the stages use (built once per run by the runner).

    ``motions[i]`` moves module i when the loop does not integrate it itself (the
    target's prescribed or self-controlled motion; ``None`` for modules the loop
    integrates under ``banks``). ``controller`` acts for the chaser;
    ``frame_accel`` estimates the target's acceleration for the controller's
    feed-forward when ``use_feedforward``.
    """

    plant: Plant
    motions: list[ModuleMotion | None]
    controller: Any
    ekf: Any | None
    known_thrust: Callable[[ThrusterBank, np.ndarray], np.ndarray]
    frame_accel: Any
    use_feedforward: bool
    reference: Reference
    standoff_of_t: Callable[[float], float]
    goal_rel_psi: float
    vision: VisionSensor | None = None


@dataclass
class LoopState:
    """Everything that changes during a run, over all modules.

    Attributes
    ----------
    k, t : int, float
        Fine-step index and time [s].
    states : ndarray (N, 6)
        True states of every module (x, y, psi, u, v, r).
    roles : ndarray (N,) of str
        "chaser", "target" or "passive" per module; ``chaser`` / ``target`` index it.
    banks : list (N) of ThrusterBank or None
        The thruster bank the loop drives for each module (``None``: not actuated by
        the loop; a controlled target steps its own bank inside its motion).
    commands : ndarray (N, m)
        Thrust commands latched into each bank [N].
    pending : list of (due step, PoseMeasurement)
        Measurements captured and still being processed (latency).
    nis, innovation : float, ndarray (3,)
        The last accepted measurement's NIS and pose innovation.
    detections : dict camera -> int
        Tags per camera at the last vision epoch.
    mark_impulse, mark_valve_open, mark_t : ndarray (m,), ndarray (m,), float
        The chaser bank's cumulative impulse and valve-open time at the last
        controller step (the interval means of the log).
    corner_sq : array of float64
        Squared corner errors [px^2] of every detection so far (``array("d")``: 8
        bytes a value, not a Python float's 32).
    """

    schedule: Schedule
    parts: LoopParts
    states: np.ndarray
    roles: np.ndarray
    chaser: int
    target: int
    banks: list[ThrusterBank | None]
    commands: np.ndarray
    k: int = 0
    t: float = 0.0
    pending: list[tuple[int, PoseMeasurement]] = field(default_factory=list)
    nis: float = np.nan
    innovation: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    detections: dict[str, int] = field(default_factory=dict)
    mark_impulse: np.ndarray | None = None
    mark_valve_open: np.ndarray | None = None
    mark_t: float = 0.0
    epoch: int = 0
    log: RunLog = field(default_factory=RunLog)
    snapshots: list[Snapshot] = field(default_factory=list)
    counts: MeasurementCounts = field(default_factory=MeasurementCounts)
    times: StageTimes = field(default_factory=StageTimes)
    hooks: Hooks = field(default_factory=Hooks)
    corner_sq: array = field(default_factory=lambda: array("d"))
    #: while True (a pipelined epoch is in process), :meth:`use_filter` queues its
    #: calls in ``filter_calls`` (fine step, call) for the runner to make in the
    #: sequential loop's order (ClosedLoopRunner._flush_filter)
    defer_filter: bool = False
    filter_calls: list = field(default_factory=list)

    def use_filter(self, call) -> None:
        """Make ``call()`` (a hook's use of the filter at this fine step, e.g. a gyro
        update) now, or, while a pipelined epoch is in process, when the runner has
        delivered what the sequential loop would have delivered before it."""
        if self.defer_filter:
            self.filter_calls.append((self.k, call))
        else:
            call()

    def truth_at(self, t: float) -> np.ndarray:
        """True module states (N, 6) at ``t`` [s]: the ground truth a simulated sensor
        (the renderer's scene function) reads. Only the loop's current time exists."""
        if abs(float(t) - self.t) > 0.5 * self.schedule.dt:
            raise ValueError(f"truth requested at t={t!r} s, the loop is at t={self.t!r} s "
                             "(a sequential simulation has only the present)")
        return self.states.copy()
