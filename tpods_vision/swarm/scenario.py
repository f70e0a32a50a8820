"""Multi-module scenario files (``format = "swarm"`` in ``configs/scenarios/*.toml``).

A swarm scenario names any number of modules, each with a unique ``name``, a role
("active": floating, with thrusters and a controller; "passive": sits on the table or
is carried on a prescribed :class:`~tpods_vision.closedloop.scenario.TargetMotion`), an
optional goal relative to another module or to the table, which neighbours it tracks
(``sees``) and whether it shares its estimates over the telemetry link. The sensing,
control and estimator tables are the two-module scenario's
(:mod:`tpods_vision.closedloop.scenario`).

Validated at load (errors name file and key, :class:`~tpods_vision.config.ConfigError`):
unique names, initial footprints apart (:func:`~tpods_vision.closedloop.scenario.
check_modules`), a goal naming a module that exists (``modules[i].goal.relative_to``),
a shared-estimate chain that ends (``modules[i].goal.via``: no loop), goals of different
modules at least ``contact.keepout_m`` apart unless one docks at the other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from tpods_vision.closedloop.scenario import (
    Control,
    ModuleSpec,
    Sensing,
    TargetMotion,
    check_modules,
)
from tpods_vision.config import ConfigError, bounds, choices, from_dict, read_toml

#: The goal frame name of the table (world frame W).
TABLE = "table"


@dataclass(frozen=True)
class ModuleGoal:
    """Where a module must go: its pose in the frame of ``relative_to``.

    Attributes
    ----------
    relative_to : str
        A module name, or "table" (the world frame; fed back by the testbed's motion
        capture of the module's own pose); "" = no goal (the module holds still).
    pose : (x [m], y [m], psi [deg])
        The module's pose in that frame.
    staging : (x, y, psi), optional
        Held before ``start_s`` (an approach point); without it the module holds its
        initial pose in that frame until ``start_s``.
    start_s : float
        When ``pose`` is commanded [s].
    via : str
        Use this neighbour's shared estimate of ``relative_to`` (composed with the own
        track of ``via``) instead of an own track: "" = own track.
    dock : bool
        The final pose touches (or nearly touches) ``relative_to``: contact with it after
        ``start_s`` is planned, and the keep-out of guidance does not apply to it then.
    """

    relative_to: str = ""
    pose: tuple[float, float, float] = (0.4, 0.0, 0.0)
    staging: tuple[float, float, float] | None = None
    start_s: float = field(default=0.0, metadata=bounds(0.0, 3600.0))
    via: str = ""
    dock: bool = False


@dataclass(frozen=True)
class SwarmModule:
    """One module of a swarm scenario (``[[modules]]``).

    ``observe``: runs its cameras (or receives mocap) and tracks neighbours; default
    true for active modules, false for passive ones. ``sees``: names of the neighbours
    it tracks (default: every other module). ``motion``: a passive module's prescribed
    motion (as a two-module scenario's ``[target]``).
    """

    name: str = ""
    role: str = field(default="passive", metadata=choices("active", "passive"))
    state: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    goal: ModuleGoal = ModuleGoal()
    observe: bool | None = None
    sees: tuple[str, ...] | None = None
    motion: TargetMotion = TargetMotion()

    @property
    def observes(self) -> bool:
        return self.observe if self.observe is not None else self.role == "active"


@dataclass(frozen=True)
class Link:
    """The telemetry link that carries shared estimates between modules.

    Each sharing module broadcasts its estimate (relative state and covariance) of
    every module another one needs every ``period_s``; a message arrives
    ``latency_s`` later or is lost with probability ``loss`` (independent draws,
    seeded). Assumption (no hardware fact: the modules' radio is not specified in the
    paper): 50 ms latency, 10 % loss by default. A receiver extrapolates the latest
    message to its own time at constant relative velocity, its covariance grown by a
    white relative acceleration of ``accel_std_mps2`` (assumption: about a module's
    full thrust along a side, 2 x 25 mN / 2.268 kg, module_config [module]).
    """

    period_s: float = field(default=0.1, metadata=bounds(0.001, 10.0))
    latency_s: float = field(default=0.05, metadata=bounds(0.0, 10.0))
    loss: float = field(default=0.1, metadata=bounds(0.0, 1.0, hi_open=True))
    accel_std_mps2: float = field(default=0.022, metadata=bounds(0.0, 10.0))


@dataclass(frozen=True)
class Contact:
    """Contact and table-edge events and the guidance keep-out.

    ``keepout_m``: guidance keeps every set point (and pushes the module) at least this
    far (centre to centre) from every neighbour it tracks, except a docking partner
    after the dock's ``start_s``. Default 0.1414 m: two 0.10 m cubes cannot touch beyond
    it at any headings. ``table_m``: edge of the square table centred on the origin
    (the rendered table's 3.0 m, rendering.scene.TableConfig; assumption for the real
    testbed).
    """

    keepout_m: float = field(default=0.1414, metadata=bounds(0.0, 3.0))
    table_m: float = field(default=3.0, metadata=bounds(0.2, 100.0))


@dataclass(frozen=True)
class SwarmScenario:
    """A multi-module closed-loop run (see the module docstring)."""

    format: str = field(default="swarm", metadata=choices("swarm"))
    name: str = "swarm"
    description: str = ""
    duration_s: float = field(default=20.0, metadata=bounds(0.01, 3600.0))
    seed: int = field(default=0, metadata=bounds(0, None))
    module_config: str | None = None
    formation: bool = False
    settle_s: float | None = field(default=None, metadata=bounds(0.0, 3600.0))
    modules: tuple[SwarmModule, ...] = ()
    sensing: Sensing = Sensing()
    control: Control = Control()
    link: Link = Link()
    contact: Contact = Contact()
    estimator: dict[str, Any] = field(default_factory=dict)

    def index(self, name: str) -> int:
        """Module index of ``name``."""
        return [m.name for m in self.modules].index(name)

    @property
    def names(self) -> list[str]:
        return [m.name for m in self.modules]

    @property
    def settle(self) -> float:
        """Start of the window over which goal and formation errors are averaged [s]
        (default: the second half of the run)."""
        return self.settle_s if self.settle_s is not None else 0.5 * self.duration_s


def is_swarm(data: dict) -> bool:
    """Whether a parsed scenario table is a swarm scenario (``format = "swarm"``)."""
    return isinstance(data, dict) and data.get("format") == "swarm"


def _goal_pose_xy(sc: SwarmScenario, i: int, seen: set[int] | None = None):
    """Table position of module i's final goal when it is fixed in the table frame
    (chains through static passive modules), else None."""
    import numpy as np

    m = sc.modules[i]
    g = m.goal
    if not g.relative_to:
        return np.array(m.state[:3], dtype=float) if m.role == "passive" and \
            m.motion.motion == "static" else None
    if g.relative_to == TABLE:
        return np.array(g.pose, dtype=float)
    seen = (seen or set()) | {i}
    j = sc.index(g.relative_to)
    if j in seen:
        return None
    base = _goal_pose_xy(sc, j, seen)
    if base is None:
        return None
    c, s = math.cos(math.radians(base[2])), math.sin(math.radians(base[2]))
    x, y = g.pose[0], g.pose[1]
    return np.array([base[0] + c * x - s * y, base[1] + s * x + c * y, base[2] + g.pose[2]])


def check_swarm(sc: SwarmScenario, source: str) -> None:
    """The cross-key checks of a swarm scenario (module docstring)."""
    mods = sc.modules
    if len(mods) < 2:
        raise ConfigError(source, "modules", "at least two [[modules]]", len(mods))
    names = [m.name for m in mods]
    for i, m in enumerate(mods):
        if not m.name or m.name == TABLE:
            raise ConfigError(source, f"modules[{i}].name", f"a non-empty name other than "
                              f"{TABLE!r}", m.name)
        if names.index(m.name) != i:
            raise ConfigError(source, f"modules[{i}].name", "a name no other module has",
                              m.name)
    check_modules(tuple(ModuleSpec("passive", m.state) for m in mods), source)
    if sc.sensing.mode == "vision" and sc.sensing.profile != "ideal":
        raise ConfigError(source, "sensing.profile", "'ideal' (multi-module runs use the "
                          "central pose stage; on-camera profiles are two-module only)",
                          sc.sensing.profile)
    for i, m in enumerate(mods):
        key = f"modules[{i}]"
        for j, s in enumerate(m.sees or ()):
            if s not in names or s == m.name:
                raise ConfigError(source, f"{key}.sees[{j}]", f"another module's name, one "
                                  f"of {[n for n in names if n != m.name]}", s)
        g = m.goal
        if not g.relative_to:
            if m.role == "active" and g.via:
                raise ConfigError(source, f"{key}.goal.via", "no 'via' without a "
                                  "goal.relative_to", g.via)
            continue
        if m.role != "active":
            raise ConfigError(source, f"{key}.goal", "no goal for a passive module (it has "
                              "no thrusters; give it a motion instead)", g.relative_to)
        if g.relative_to != TABLE and (g.relative_to not in names or g.relative_to == m.name):
            raise ConfigError(source, f"{key}.goal.relative_to", f"{TABLE!r} or another "
                              f"module's name, one of {[n for n in names if n != m.name]}",
                              g.relative_to)
        if g.via:
            if g.via not in names or g.via in (m.name, g.relative_to):
                raise ConfigError(source, f"{key}.goal.via", "the name of a module other "
                                  "than this one and the goal's relative_to", g.via)
            if g.relative_to == TABLE:
                raise ConfigError(source, f"{key}.goal.via", "no 'via' for a table goal",
                                  g.via)
            if not mods[sc.index(g.via)].observes:
                raise ConfigError(source, f"{key}.goal.via", "a module that observes "
                                  "(observe = true) and can share an estimate", g.via)
        if m.sees is not None:
            first = g.via or g.relative_to
            if first != TABLE and first not in m.sees:
                raise ConfigError(source, f"{key}.sees", f"a list that includes {first!r} "
                                  "(the goal's own track)", list(m.sees))
    # shared-estimate chains end: A uses est(B, C); est(B, C) uses est(D, C) if B's goal
    # is relative to C via D, ...
    for i, m in enumerate(mods):
        g = m.goal
        if not g.via:
            continue
        chain, k = [m.name], sc.index(g.via)
        while True:
            if mods[k].name in chain:
                raise ConfigError(source, f"modules[{i}].goal.via", "a shared-estimate chain "
                                  "that ends (it loops: " + " -> ".join(
                                      chain + [mods[k].name]) + f", all for "
                                  f"{g.relative_to!r})", g.via)
            chain.append(mods[k].name)
            gk = mods[k].goal
            if gk.relative_to == g.relative_to and gk.via:
                k = sc.index(gk.via)
                continue
            break
    # final goal positions (where fixed on the table) apart by the keep-out
    import numpy as np

    ko = sc.contact.keepout_m
    pos = {i: _goal_pose_xy(sc, i) for i in range(len(mods))}
    for i in range(len(mods)):
        for j in range(i + 1, len(mods)):
            if pos[i] is None or pos[j] is None:
                continue
            gi, gj = mods[i].goal, mods[j].goal
            docked = (gi.dock and gi.relative_to == mods[j].name) or \
                (gj.dock and gj.relative_to == mods[i].name)
            d = float(np.hypot(*(pos[i][:2] - pos[j][:2])))
            if not docked and d < ko:
                raise ConfigError(source, f"modules[{j}].goal.pose", f"a goal at least "
                                  f"contact.keepout_m = {ko} m from modules[{i}]'s "
                                  f"({mods[i].name!r}) goal, or dock = true", list(
                                      mods[j].goal.pose))


def swarm_from_dict(data: dict, source: str = "<scenario>") -> SwarmScenario:
    """Validate a parsed swarm scenario table (see :class:`SwarmScenario`)."""
    data = dict(data)
    raw = data.pop("modules", None)
    if not isinstance(raw, list) or not raw:
        raise ConfigError(source, "modules", "a non-empty array of tables ([[modules]])", raw)
    mods = tuple(from_dict(SwarmModule, m, source=source, prefix=f"modules[{i}]")
                 for i, m in enumerate(raw))
    sc = replace(from_dict(SwarmScenario, data, source=source), modules=mods)
    check_swarm(sc, source)
    return sc


def load_swarm(path: str | Path) -> SwarmScenario:
    """Load and validate a swarm scenario file."""
    p = Path(path)
    sc = swarm_from_dict(read_toml(p), source=str(p))
    if sc.module_config and not Path(sc.module_config).is_absolute():
        sc = replace(sc, module_config=str((p.parent / sc.module_config).resolve()))
    return sc


def convoy_scenario(n: int, mode: str = "vision", duration_s: float = 2.0, seed: int = 0,
                    spacing_m: float = 0.35) -> SwarmScenario:
    """A synthetic N-module scenario for cost studies: modules in rows of up to four along
    +x, all facing +x, ``spacing_m`` apart; the front module of each row is passive, each
    other one holds its initial pose relative to the module in front of it (its +x
    camera sees that module's -x face)."""
    if n < 2:
        raise ValueError(f"n: expected at least 2 modules, got {n}")
    per_row = 4 if n > 4 else n
    mods = []
    for k in range(n):
        row, col = divmod(k, per_row)
        x, y = col * spacing_m, row * spacing_m
        front = col == per_row - 1 or k == n - 1
        name = f"m{k}"
        if front:
            mods.append(SwarmModule(name=name, role="passive", state=(x, y, 0, 0, 0, 0),
                                    observe=True))
        else:
            mods.append(SwarmModule(name=name, role="active", state=(x, y, 0, 0, 0, 0),
                                    goal=ModuleGoal(relative_to=f"m{k + 1}",
                                                    pose=(-spacing_m, 0.0, 0.0))))
    sc = SwarmScenario(name=f"convoy-{n}", duration_s=duration_s, seed=seed, modules=tuple(mods),
                       sensing=Sensing(mode=mode),
                       estimator={"q_target_accel": 1e-5, "q_target_alpha": 1e-4})
    check_swarm(sc, f"convoy_scenario({n})")
    return sc
