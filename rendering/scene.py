"""Scene description: modules on a table, lights, table texture; loaded from TOML.

World frame W (docs/conventions.md): the table top is the plane z = 0 with the origin at
the **table centre**, x and y in the table plane, z up. A module's body origin is the
cube centre, so a module resting on the table has its body origin at z = L / 2.

Motion during an exposure: each module moves with constant body-frame velocities
(u, v, r) [m/s, m/s, rad/s] (the planar model's state). The pose after a time dt is
the exact SE(2) exponential of the constant twist (not the paper's x' = u, which is
only right at psi = 0; see docs/conventions.md):

    psi(dt) = psi + r dt
    [x, y](dt) = [x, y] + R(psi) [[s, -(1 - c)], [1 - c, s]] / r @ [u, v]
    with s = sin(r dt), c = cos(r dt)  (-> R(psi) [u, v] dt as r -> 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from tpods_vision.config import ConfigError, bounds, choices, from_dict, read_toml
from tpods_vision.geometry import planar_transform
from tpods_vision.model.params import ModuleParams
from tpods_vision.resources import config_path
from tpods_vision.vision.rig import RigConfig


@dataclass(frozen=True)
class ModuleState:
    """Planar state of one module at the scene time (``[[modules]]`` in a scene file).

    Attributes
    ----------
    x_m, y_m : float
        Position of the body origin in the world (table) frame [m].
    psi_deg : float
        Yaw of the body x axis from world x, counter-clockwise [deg] (degrees at the
        config edge only; :meth:`state` returns radians).
    u_mps, v_mps : float
        Body-frame velocity [m/s] (used for motion blur during the exposure).
    r_dps : float
        Yaw rate [deg/s].
    """

    x_m: float = 0.0
    y_m: float = 0.0
    psi_deg: float = 0.0
    u_mps: float = field(default=0.0, metadata=bounds(-10.0, 10.0))
    v_mps: float = field(default=0.0, metadata=bounds(-10.0, 10.0))
    r_dps: float = field(default=0.0, metadata=bounds(-3600.0, 3600.0))

    def state(self) -> np.ndarray:
        """State vector (x, y, psi, u, v, r) in SI units [m, m, rad, m/s, m/s, rad/s]."""
        return np.array([self.x_m, self.y_m, np.deg2rad(self.psi_deg), self.u_mps,
                         self.v_mps, np.deg2rad(self.r_dps)])

    @classmethod
    def from_state(cls, s: np.ndarray) -> ModuleState:
        """Inverse of :meth:`state` (SI state vector of 6 -> config-edge units)."""
        s = np.asarray(s, dtype=np.float64).reshape(6)
        return cls(float(s[0]), float(s[1]), float(np.rad2deg(s[2])), float(s[3]),
                   float(s[4]), float(np.rad2deg(s[5])))


def propagate_planar(state: np.ndarray, dt: float | np.ndarray) -> np.ndarray:
    """Planar pose after ``dt`` [s] at constant body velocities (exact SE(2) exponential).

    Parameters
    ----------
    state : array (6,)
        (x, y, psi, u, v, r) [m, m, rad, m/s, m/s, rad/s].
    dt : float or array (N,)
        Time offsets [s].

    Returns
    -------
    array (N, 3)
        (x, y, psi) at each offset.
    """
    x, y, psi, u, v, r = np.asarray(state, dtype=np.float64)
    dt = np.atleast_1d(np.asarray(dt, dtype=np.float64))
    th = r * dt
    small = np.abs(th) < 1e-9
    th_safe = np.where(small, 1.0, th)
    # (sin th / th, (1 - cos th) / th), with their limits (1, th / 2) for th -> 0.
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th_safe) / th_safe)
    b = np.where(small, th / 2.0, (1.0 - np.cos(th_safe)) / th_safe)
    du_b = (a * u - b * v) * dt    # displacement in the initial body frame
    dv_b = (b * u + a * v) * dt
    c, s = np.cos(psi), np.sin(psi)
    return np.column_stack([x + c * du_b - s * dv_b, y + s * du_b + c * dv_b, psi + th])


@dataclass(frozen=True)
class TableConfig:
    """The table top (``[table]``): a textured square at z = 0 centred on the origin.

    Attributes
    ----------
    size_m : float
        Edge of the square table [m].
    texture : str
        "granite" (multi-octave value noise, speckled) or "checker" (a 5 cm
        checkerboard with noise; handy for checking geometry by eye).
    texture_px : int
        Texture edge [texels] (mipmapped).
    albedo : float
        Mean reflectance of the table in [0, 1].
    contrast : float
        Texture contrast (standard deviation of reflectance relative to the mean).
    texture_seed : int
        Seed of the texture's generator (independent of the scene seed, so scenes
        that differ only in their noise seed share one texture).
    """

    size_m: float = field(default=3.0, metadata=bounds(0.1, 100.0))
    texture: str = field(default="granite", metadata=choices("granite", "checker"))
    texture_px: int = field(default=2048, metadata=bounds(16, 8192))
    albedo: float = field(default=0.55, metadata=bounds(0.0, 1.0))
    contrast: float = field(default=0.25, metadata=bounds(0.0, 1.0))
    texture_seed: int = field(default=0, metadata=bounds(0, None))


@dataclass(frozen=True)
class LightConfig:
    """Ambient plus one directional light (``[light]``).

    The radiance of a Lambertian surface of albedo rho and unit normal n is
    ``rho * (ambient + directional * max(0, n . l)) * color`` where l is the unit vector
    towards the light (azimuth from world x, elevation above the table).
    """

    ambient: float = field(default=0.45, metadata=bounds(0.0, 2.0))
    directional: float = field(default=0.55, metadata=bounds(0.0, 2.0))
    azimuth_deg: float = 30.0
    elevation_deg: float = field(default=50.0, metadata=bounds(-90.0, 90.0))
    #: RGB colour of both light terms (multiplies the shaded radiance per channel; a
    #: gray camera sees its BT.601 luma); white (1, 1, 1) changes nothing
    color: tuple[float, float, float] = field(default=(1.0, 1.0, 1.0),
                                              metadata=bounds(0.0, 2.0))

    def direction_w(self) -> np.ndarray:
        """Unit vector towards the light in the world frame (3,)."""
        az, el = np.deg2rad(self.azimuth_deg), np.deg2rad(self.elevation_deg)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


@dataclass(frozen=True)
class Distractor:
    """A plain object standing on the table (a distractor for detectors and segmenters).

    Attributes
    ----------
    shape : str
        ``box`` (edges ``size_m``) or ``cylinder`` (diameter ``size_m[0]``, height
        ``size_m[2]``; 24 facets).
    x_m, y_m : float
        Centre of its footprint in the world (table) frame [m].
    yaw_deg : float
        Rotation about world z [deg].
    size_m : (float, float, float)
        Extents along its x, y, z [m]; it spans z = 0 .. size_m[2].
    albedo : float
        Lambertian reflectance (white texture layer x albedo).
    """

    shape: str = field(default="box", metadata=choices("box", "cylinder"))
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_deg: float = 0.0
    size_m: tuple[float, float, float] = field(default=(0.05, 0.05, 0.005),
                                               metadata=bounds(1e-4, 10.0))
    albedo: float = field(default=0.5, metadata=bounds(0.0, 1.0))

    def T_w_d(self) -> np.ndarray:
        """Pose (4, 4) of the distractor frame (footprint centre, z up) in the world."""
        return planar_transform(self.x_m, self.y_m, np.deg2rad(self.yaw_deg), z=0.0)


@dataclass(frozen=True)
class LedSpec:
    """An LED on a module's side face (the paper's modules have "cavities on each face
    for led lights"; position, size and radiance here are assumptions): a square
    emitter of edge ``size_m`` on face ``face`` at (``y_m``, ``z_m``) in the face's
    plane (y along the face, horizontal, as the body y axis turned with the face; z up,
    from the face centre), radiance ``radiance`` (self-luminous: no shading)."""

    face: str = field(default="+x", metadata=choices("+x", "+y", "-x", "-y"))
    y_m: float = 0.0
    z_m: float = 0.0
    size_m: float = field(default=0.005, metadata=bounds(1e-4, 0.1))
    radiance: float = field(default=1.0, metadata=bounds(0.0, 10.0))


@dataclass(frozen=True)
class SceneConfig:
    """A scene: modules on a table, lit; ``configs/scenes/default.toml`` is the default.

    Attributes
    ----------
    seed : int
        Root of the scene's ``numpy.random.SeedSequence`` (mounting errors and sensor
        noise are spawned from it; the table texture has its own seed).
    modules : tuple of ModuleState
        One entry per module; module k carries tag ids 5 k .. 5 k + 4.
    table, light : TableConfig, LightConfig
    background : float
        Radiance of everything beyond the table (the room), in [0, 1].
    body_albedo : float
        Reflectance of the module's cube surfaces.
    """

    seed: int = field(default=0, metadata=bounds(0, None))
    modules: tuple[ModuleState, ...] = (ModuleState(0.0, 0.0, 0.0),
                                       ModuleState(0.6, 0.0, 180.0))
    table: TableConfig = TableConfig()
    light: LightConfig = LightConfig()
    background: float = field(default=0.25, metadata=bounds(0.0, 1.0))
    body_albedo: float = field(default=0.35, metadata=bounds(0.0, 1.0))
    #: objects on the table besides the modules (none by default)
    distractors: tuple[Distractor, ...] = ()

    def states(self) -> np.ndarray:
        """(K, 6) SI states of all modules."""
        return np.array([m.state() for m in self.modules]).reshape(-1, 6)

    def with_states(self, states: np.ndarray) -> SceneConfig:
        """The same scene with new module states (K, 6) in SI units."""
        states = np.asarray(states, dtype=np.float64).reshape(-1, 6)
        return replace(self, modules=tuple(ModuleState.from_state(s) for s in states))


@dataclass(frozen=True)
class ModuleGeometry:
    """What the renderer needs of a module: its size, its rig (cameras and tags), LEDs.

    The renderer builds it from a ``tpods_vision.module_config.ModuleConfig``
    (``[module]`` and ``[rig]`` of ``configs/module.toml``); the defaults are the core's
    :class:`ModuleParams` / :class:`RigConfig`.
    """

    params: ModuleParams = ModuleParams()
    rig: RigConfig = RigConfig()
    #: LEDs on the side faces of every module (none by default)
    leds: tuple[LedSpec, ...] = ()
    #: AprilTag family printed on the modules (its black square is the rig's tag edge)
    tag_family: str = field(default="tag36h11",
                            metadata=choices("tag36h11", "tag25h9", "tag16h5"))

    @property
    def edge_m(self) -> float:
        """Cube edge L [m]."""
        return self.params.edge_m


def module_pose(state: np.ndarray, edge_m: float) -> np.ndarray:
    """T_w_b (4, 4) of a module resting on the table (body origin at z = L / 2)."""
    s = np.asarray(state, dtype=np.float64)
    return planar_transform(s[0], s[1], s[2], z=edge_m / 2.0)


DEFAULT_SCENE = config_path("scenes", "default.toml")


def load_scene(path: str | Path | None = None) -> SceneConfig:
    """Load a scene TOML file (``None``: ``configs/scenes/default.toml``, or the
    built-in :class:`SceneConfig` defaults if that file is absent).

    Raises
    ------
    ConfigError
        Unknown key, wrong type, value out of range, or two modules overlapping.
    """
    if path is None:
        if not DEFAULT_SCENE.is_file():
            return SceneConfig()
        path = DEFAULT_SCENE
    data = read_toml(path)
    scene = from_dict(SceneConfig, data, source=str(path))
    check_scene(scene, source=str(path))
    return scene


def check_scene(scene: SceneConfig, edge_m: float = 0.10, source: str = "<scene>") -> None:
    """Reject scenes whose modules interpenetrate (centres closer than one edge)."""
    st = scene.states()
    if len(st) == 0:
        raise ConfigError(source, "modules", "at least one [[modules]] entry")
    for i in range(len(st)):
        for j in range(i + 1, len(st)):
            if np.hypot(*(st[i, :2] - st[j, :2])) < edge_m:
                raise ConfigError(source, f"modules[{j}]",
                                  f"a position at least {edge_m} m from modules[{i}]",
                                  (st[j, 0], st[j, 1]))
