"""Scenario files for closed-loop runs (``configs/scenarios/*.toml``).

A scenario names the modules and their initial planar states (world frame W: origin
at the table centre, z up), which module observes (the chaser) and which is
observed (the target), how the target moves, what the chaser must achieve, how it
senses the target, its controller, thruster limits and failures, the duration and
the seed. Every key is validated at load; an error names the file and key path.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from tpods_vision.config import ConfigError, InputError, bounds, choices, from_dict, read_toml
from tpods_vision.resources import config_dir


@dataclass(frozen=True)
class ModuleSpec:
    """One module of the scene.

    Attributes
    ----------
    role : {"chaser", "target", "passive"}
        The chaser observes and is controlled; the target is observed; passive
        modules only sit on the table (they occlude and are rendered).
    state : 6 floats
        Initial (x [m], y [m], psi [deg], u [m/s], v [m/s], r [deg/s]); angles in
        degrees in the file, radians inside the code.
    """

    role: str = field(default="passive", metadata=choices("chaser", "target", "passive"))
    state: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TargetMotion:
    """Prescribed motion of the target (kinematic: the target is carried).

    ``static``: stays at its initial pose. ``sine``: the module's ``state`` is the
    centre, plus ``amplitude_m`` (ax, ay) sin(2 pi t / period_s + phase) per axis
    (the paper's 0.2 m / 30 s case; ``phase_deg = -90`` starts it at rest).
    ``circle``: a circle of ``radius_m`` about the initial position,
    one turn per ``period_s``. ``trajectory``: the energy-optimal transfer by
    ``trajectory_to`` (dx, dy [m], dpsi [deg]) in ``trajectory_tf_s``.
    ``controlled``: the target flies the ``sine`` path itself, with its own
    thrusters, PWM valves and controller (``controller``), on truth feedback.
    """

    motion: str = field(default="static",
                        metadata=choices("static", "sine", "circle", "trajectory",
                                         "controlled"))
    amplitude_m: tuple[float, float] = (0.0, 0.2)
    period_s: float = field(default=30.0, metadata=bounds(0.1, None))
    phase_deg: float = 0.0
    radius_m: float = field(default=0.1, metadata=bounds(0.0, 2.0))
    trajectory_to: tuple[float, float, float] = (0.1, -0.1, 0.0)
    trajectory_tf_s: float = field(default=30.0, metadata=bounds(1.0, 600.0))
    controller: str = "tracker"
    controller_period_s: float = field(default=0.1, metadata=bounds(0.001, 2.0))


@dataclass(frozen=True)
class Goal:
    """The chaser's goal, relative to the target.

    ``standoff``: hold the target at ``standoff_m`` straight ahead of the chaser's
    +x camera, the chaser facing it (relative heading held at its initial value).
    ``rendezvous``: the stand-off shrinks linearly from ``standoff_m`` to
    ``docking_m`` over ``approach_s``. With ``target_feedforward`` the chaser
    estimates the target's acceleration from its filter (low-pass
    ``target_accel_tau_s``) and feeds it forward (controllers that take a
    feed-forward: the tracker), so it follows a moving target instead of lagging it.
    """

    kind: str = field(default="standoff", metadata=choices("standoff", "rendezvous"))
    standoff_m: float = field(default=0.4, metadata=bounds(0.05, 3.0))
    docking_m: float = field(default=0.15, metadata=bounds(0.05, 3.0))
    approach_s: float = field(default=20.0, metadata=bounds(0.1, None))
    target_feedforward: bool = True
    target_accel_tau_s: float = field(default=1.0, metadata=bounds(0.01, 100.0))


@dataclass(frozen=True)
class Sensing:
    """How the chaser senses the target.

    ``vision``: rendered cameras -> AprilTag detection -> PnP -> EKF at
    ``camera_rate_hz``. ``mocap``: the paper's motion capture, both modules' poses
    plus white noise (``mocap_pos_std_mm``, ``mocap_yaw_std_deg``) at
    ``mocap_rate_hz``, through the same EKF. ``truth``: the exact relative state.
    ``latency_s`` is the delay from capture to the filter (processing time).
    ``profile`` (vision only) names the sensing profile, a shipped one
    (``configs/sensing/<name>.toml``: "ideal", "openmv-h7") or a TOML file with a
    ``[sensing]`` table (:mod:`tpods_vision.vision.sensing.profile`); "ideal" is the
    original path (``resolution``, ``detector``, ``latency_s`` as given here), an
    on-camera profile brings its own resolution, detector, clocks and link.
    """

    mode: str = field(default="vision", metadata=choices("vision", "mocap", "truth"))
    camera_rate_hz: float = field(default=10.0, metadata=bounds(0.1, 200.0))
    mocap_rate_hz: float = field(default=50.0, metadata=bounds(0.1, 1000.0))
    mocap_pos_std_mm: float = field(default=0.5, metadata=bounds(0.0, 100.0))
    mocap_yaw_std_deg: float = field(default=0.2, metadata=bounds(0.0, 30.0))
    latency_s: float = field(default=0.03, metadata=bounds(0.0, 1.0))
    detector: str = field(default="apriltag", metadata=choices("apriltag", "aruco"))
    resolution: str = field(default="QVGA", metadata=choices("VGA", "QVGA", "QQVGA"))
    profile: str = "ideal"


@dataclass(frozen=True)
class Control:
    """The chaser's controller (names from ``tpods control``) and its period [s].

    ``mpc`` overrides keys of :class:`tpods_vision.control.mpc.MPCConfig` for
    ``controller = "mpc"`` (validated when the run starts; the closed loop's default
    keep-out circle is the target's, ``keepout_radius_m`` 0.1414 m: two 0.10 m cubes
    cannot touch beyond it at any headings).
    """

    controller: str = "tracker"
    period_s: float = field(default=0.1, metadata=bounds(0.001, 2.0))
    mpc: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Thrusters:
    """Thruster limit override, failed thrusters (1-based, as T1..T4) and allocation.

    ``allocation``: "direction" scales an unreachable wrench down along its direction
    (the controllers' default); "least-squares" delivers the closest reachable wrench
    (control.allocation.LeastSquaresAllocator), which matters once a thruster has
    failed and most wrench directions are unreachable.
    ``fails`` (1-based) fail during the run, at ``fail_at_s``; the controller and the
    EKF's known input learn it ``fault_detect_s`` later (closedloop.failures).
    """

    thrust_max_N: float | None = field(default=None, metadata=bounds(0.0, 10.0, lo_open=True))
    failed: tuple[int, ...] = ()
    allocation: str = field(default="direction", metadata=choices("direction",
                                                                  "least-squares"))
    fails: tuple[int, ...] = ()
    fail_at_s: float = field(default=10.0, metadata=bounds(0.0, 3600.0))
    fault_detect_s: float = field(default=0.0, metadata=bounds(0.0, 60.0))


@dataclass(frozen=True)
class SharedCommand:
    """The target's thrust command shared with the chaser over the telemetry link.

    With ``enabled`` the target sends its commanded acceleration each time it commands
    (a ``controlled`` target: the body wrench of the thrust it knows it produces, Tmax x
    the valve's thrust-vs-duty curve at its PWM duty, over its mass and inertia; a
    carried ``static`` / ``sine`` / ``circle`` target: its prescribed acceleration,
    every ``target.controller_period_s``). Each message arrives ``latency_s`` later or is
    lost with probability ``loss`` (independent seeded draws), the link model of the
    many-module runs (:class:`tpods_vision.swarm.scenario.Link`, same defaults and the
    same assumption: the modules' radio is not specified in the paper, 50 ms and 10 %).
    The chaser's EKF then holds the latest received command as the target's known input
    (``RelativeEKF.predict_to(target_accel=...)``), and the tracker's feed-forward takes
    the filter's ``target_accel()`` (the shared command plus, for "singer" / "imm", the
    estimated residual acceleration), whichever ``target_model`` runs. Off by default.
    """

    enabled: bool = False
    latency_s: float = field(default=0.05, metadata=bounds(0.0, 10.0))
    loss: float = field(default=0.1, metadata=bounds(0.0, 1.0, hi_open=True))


@dataclass(frozen=True)
class Scenario:
    """A closed-loop run: modules, target motion, goal, sensing, control, duration, seed.

    ``estimator`` overrides keys of the ``[estimator]`` section
    (:class:`tpods_vision.estimation.ekf.EstimatorConfig`) for this run; it is validated
    against that class when the run starts.
    """

    name: str = "scenario"
    description: str = ""
    duration_s: float = field(default=20.0, metadata=bounds(0.01, 3600.0))
    seed: int = field(default=0, metadata=bounds(0, None))
    module_config: str | None = None
    modules: tuple[ModuleSpec, ...] = (
        ModuleSpec("chaser", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
        ModuleSpec("target", (0.5, 0.0, 0.0, 0.0, 0.0, 0.0)),
    )
    target: TargetMotion = TargetMotion()
    goal: Goal = Goal()
    sensing: Sensing = Sensing()
    control: Control = Control()
    thrusters: Thrusters = Thrusters()
    estimator: dict[str, Any] = field(default_factory=dict)
    shared_command: SharedCommand = SharedCommand()

    def __post_init__(self) -> None:
        roles = [m.role for m in self.modules]
        if roles.count("chaser") != 1 or roles.count("target") != 1:
            raise ValueError(f"modules: expected exactly one 'chaser' and one 'target', got "
                             f"roles {roles}")
        for f in self.thrusters.failed:
            if f not in (1, 2, 3, 4):
                raise ValueError(f"thrusters.failed: expected thruster numbers 1..4, got {f}")
        for f in self.thrusters.fails:
            if f not in (1, 2, 3, 4):
                raise ValueError(f"thrusters.fails: expected thruster numbers 1..4, got {f}")

    @property
    def chaser(self) -> int:
        """Index of the chaser module."""
        return [m.role for m in self.modules].index("chaser")

    @property
    def target_index(self) -> int:
        """Index of the target module."""
        return [m.role for m in self.modules].index("target")


#: Smallest distance between two modules' centres [m]: the 0.10 m cubes' footprints
#: (circumscribed radius 0.0707 m) cannot overlap at any headings beyond 0.1414 m; the
#: dataset recipes use the same 0.15 m (datasets/recipe.py scene.range_m).
MIN_SEPARATION_M = 0.15

#: Bounds of a module's initial state (x, y [m], psi [deg], u, v [m/s], r [deg/s]).
#: Assumption (tabletop testbed, no hardware fact): a table within 5 m of its centre,
#: the air-bearing modules' cold-gas speeds well under 1 m/s and 180 deg/s.
STATE_BOUNDS = ((-5.0, 5.0), (-5.0, 5.0), (-360.0, 360.0), (-1.0, 1.0), (-1.0, 1.0),
                (-180.0, 180.0))


def _parse_modules(raw, source: str) -> tuple[ModuleSpec, ...]:
    if not isinstance(raw, list) or not raw:
        raise ConfigError(source, "modules", "a non-empty array of tables ([[modules]])", raw)
    mods = tuple(from_dict(ModuleSpec, m, source=source, prefix=f"modules[{i}]")
                 for i, m in enumerate(raw))
    check_modules(mods, source)
    return mods


def check_modules(mods: tuple[ModuleSpec, ...], source: str) -> None:
    """Initial states inside :data:`STATE_BOUNDS` and every pair of modules at least
    :data:`MIN_SEPARATION_M` apart (two modules cannot be in the same place)."""
    import math

    for i, m in enumerate(mods):
        for j, (v, (lo, hi)) in enumerate(zip(m.state, STATE_BOUNDS, strict=True)):
            if not lo <= v <= hi:
                raise ConfigError(source, f"modules[{i}].state[{j}]",
                                  f"a value in [{lo:g}, {hi:g}]", v)
    for i in range(len(mods)):
        for j in range(i + 1, len(mods)):
            d = math.hypot(mods[i].state[0] - mods[j].state[0],
                           mods[i].state[1] - mods[j].state[1])
            if d < MIN_SEPARATION_M:
                raise ConfigError(source, f"modules[{j}].state",
                                  f"a position at least {MIN_SEPARATION_M} m from modules[{i}] "
                                  f"(0.10 m cubes; they are {d:.3f} m apart)",
                                  list(mods[j].state[:2]))


#: Target motions whose commanded acceleration the target can share (a ``trajectory``
#: is sampled from a solver's states, with no acceleration kept).
SHARED_COMMAND_MOTIONS = ("static", "sine", "circle", "controlled")


def scenario_from_dict(data: dict, source: str = "<scenario>") -> Scenario:
    """Validate a parsed scenario table (see :class:`Scenario`)."""
    if isinstance(data, dict) and data.get("format") == "swarm":
        raise ConfigError(source, "format", "a two-module scenario here (a multi-module "
                          "'swarm' scenario runs with `tpods run --scenario`, "
                          "tpods_vision.swarm)", "swarm")
    data = dict(data)
    modules = _parse_modules(data.pop("modules"), source) if "modules" in data else None
    sc = from_dict(Scenario, data, source=source)
    if sc.shared_command.enabled and sc.target.motion not in SHARED_COMMAND_MOTIONS:
        raise ConfigError(source, "shared_command.enabled", "false for target.motion = "
                          f"{sc.target.motion!r} (a shared command needs one of "
                          f"{list(SHARED_COMMAND_MOTIONS)})", True)
    if modules is not None:
        try:
            sc = replace(sc, modules=modules)
        except ValueError as e:
            raise ConfigError(source, "modules", str(e)) from None
    return sc


def load_scenario(path: str | Path | None) -> Scenario:
    """Load a scenario file; ``None`` gives the built-in default (static target, vision)."""
    if path is None:
        return Scenario(name="default")
    p = Path(path)
    sc = scenario_from_dict(read_toml(p), source=str(p))
    if sc.module_config and not Path(sc.module_config).is_absolute():
        sc = replace(sc, module_config=str((p.parent / sc.module_config).resolve()))
    prof = sc.sensing.profile
    if prof.endswith(".toml") and not Path(prof).is_absolute():
        sc = replace(sc, sensing=replace(sc.sensing, profile=str((p.parent / prof).resolve())))
    return sc


SCENARIO_DIR = config_dir("scenarios")


def shipped_scenario(name: str) -> Path:
    """Path of a shipped scenario by name (``configs/scenarios/<name>.toml``)."""
    p = SCENARIO_DIR / f"{name}.toml"
    if not p.is_file():
        avail = sorted(q.stem for q in SCENARIO_DIR.glob("*.toml"))
        raise InputError(f"--scenario {name!r}: no such file and no shipped scenario of that "
                         f"name; shipped: {avail}")
    return p
