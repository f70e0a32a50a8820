"""Dataset recipes: what to generate, as a validated TOML file.

A recipe has four tables (every key optional, defaults in code)::

    [dataset]   name, seed, sequences, frames_per_sequence, frame_rate_hz, png_compression
    [scene]     modules, range_m, bearing_deg, heading_deg, observer_heading_deg,
                motion ("static" | "constant_velocity" | "trajectory"), speed_mps_std,
                yaw_rate_dps_std, trajectory_file (TUM text, target pose in the observer frame)
    [camera]    resolution, color, distortion, exposure_ms, noise, read_noise_dn,
                light_intensity, light_azimuth_deg, light_elevation_deg, supersample
    [rig]       tpods_vision.vision.rig.RigConfig (tag layout and camera placement, mm)
    [randomise] domain randomisation, one sub-table per quantity, all off by default
                (tpods_vision.datasets.randomise; left out of the recipe's JSON when off)

Ranges are two-element arrays ``[lo, hi]`` sampled uniformly per sequence (``lo == hi``
fixes the value). Angles are in degrees and lengths in metres in the file (the key
names say so); the code converts to radians at this edge.

The random stream of sequence ``k`` is ``SeedSequence(seed, spawn_key=(k,))`` (the
k-th child that ``SeedSequence(seed).spawn`` would give), so a sequence's content does
not depend on which worker renders it or in what order.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tpods_vision.datasets.randomise import RandomiseSection, validate_section

from tpods_vision.config import ConfigError, bounds, choices, from_dict, read_toml
from tpods_vision.vision.camera import RESOLUTIONS, CameraIntrinsics
from tpods_vision.vision.rig import RigConfig

Pair = tuple[float, float]


@dataclass(frozen=True)
class DatasetSection:
    """``[dataset]``: size, seed and image encoding.

    Attributes
    ----------
    name : str
        Free-form dataset name (stored in the manifest).
    seed : int
        Root of every random stream of the dataset (``numpy.random.SeedSequence``).
    sequences : int
        Number of sequences (one shard each).
    frames_per_sequence : int
        Instants per sequence; every instant renders every camera of every module.
    frame_rate_hz : float
        Instants per second within a sequence [Hz] (the 10 Hz camera rate by default).
    png_compression : int
        zlib level passed to ``cv2.imencode`` (0-9; fixed, so files are reproducible).
    """

    name: str = "tpods-synthetic"
    seed: int = field(default=0, metadata=bounds(0, 2**63 - 1))
    sequences: int = field(default=4, metadata=bounds(1, 1_000_000))
    frames_per_sequence: int = field(default=3, metadata=bounds(1, 1_000_000))
    frame_rate_hz: float = field(default=10.0, metadata=bounds(0.0, 1000.0, lo_open=True))
    png_compression: int = field(default=3, metadata=bounds(0, 9))


@dataclass(frozen=True)
class SceneSection:
    """``[scene]``: modules and the distribution of their relative poses.

    Module 0 (the observer) stands at the table centre with heading drawn from
    ``observer_heading_deg``. Every other module (a target) is placed at range ``r``
    [m] and bearing ``b`` measured in the observer's body frame from its +x axis
    (counter-clockwise, about +z), with relative heading ``h``: target at
    ``T_o_t = planar(r cos b, r sin b, h)`` in the observer frame.

    ``motion``: ``static`` (every instant the same pose, only noise changes),
    ``constant_velocity`` (each module gets a world velocity drawn from
    N(0, speed_mps_std^2) per axis and a yaw rate from N(0, yaw_rate_dps_std^2)),
    ``trajectory`` (target 1 follows ``trajectory_file``, a TUM text file
    ``t x y z qx qy qz qw`` of T_o_t, e.g. ``relative_truth.tum`` of a closed-loop run;
    every ``trajectory_stride``-th row is used, sequence k starting at used row
    ``k * frames_per_sequence``; frame times come from the file). The observer stays
    put: images depend on the relative pose (only the table seen behind the target
    would differ if the observer moved too).
    """

    modules: int = field(default=2, metadata=bounds(2, 16))
    range_m: Pair = field(default=(0.3, 1.2), metadata=bounds(0.05, 10.0))
    bearing_deg: Pair = field(default=(-25.0, 25.0), metadata=bounds(-180.0, 180.0))
    heading_deg: Pair = field(default=(135.0, 225.0), metadata=bounds(-360.0, 360.0))
    observer_heading_deg: Pair = field(default=(-180.0, 180.0), metadata=bounds(-360.0, 360.0))
    motion: str = field(default="static",
                        metadata=choices("static", "constant_velocity", "trajectory"))
    speed_mps_std: float = field(default=0.0, metadata=bounds(0.0, 1.0))
    yaw_rate_dps_std: float = field(default=0.0, metadata=bounds(0.0, 180.0))
    trajectory_file: str | None = None
    trajectory_stride: int = field(default=1, metadata=bounds(1, 10000))


@dataclass(frozen=True)
class CameraSection:
    """``[camera]``: the camera model and its per-sequence randomisation.

    Attributes
    ----------
    resolution : str
        OpenMV resolution mode (VGA, QVGA, QQVGA).
    calibration_file : str, optional
        OpenCV FileStorage YAML (``tpods calibrate`` output) giving the true camera
        instead of the OpenMV defaults (then ``resolution`` and ``distortion`` are
        ignored); relative to the recipe file.
    color : str
        ``gray`` (uint8 H x W) or ``rgb565`` (uint8 H x W x 3, RGB565-quantised).
    distortion : bool
        Apply the default OpenMV lens distortion (else a pinhole camera).
    exposure_ms : [lo, hi]
        Exposure time [ms] (motion blur when modules move).
    noise : bool
        Shot and read noise on (then 8-bit quantisation).
    read_noise_dn : [lo, hi]
        Read-noise standard deviation [DN, 8-bit levels] (the renderer's
        ``read_noise_e = read_noise_dn * full_well_e / 255``).
    vignetting : float
        Strength of the cos^4 fall-off in [0, 1].
    table_texture : list of str
        Table textures ("granite", "checker"); each sequence draws one uniformly.
    table_texture_px : int
        Table texture edge [texels] (generation cost grows with its square).
    light_intensity : [lo, hi]
        Directional light intensity (relative; ambient stays at the renderer's default).
    light_azimuth_deg, light_elevation_deg : [lo, hi]
        Direction the directional light comes from, in the world frame [deg].
    supersample : int
        Supersampling factor of the rasteriser (anti-aliasing).
    """

    resolution: str = field(default="QQVGA", metadata=choices(*RESOLUTIONS))
    calibration_file: str | None = None
    color: str = field(default="gray", metadata=choices("gray", "rgb565"))
    distortion: bool = True
    exposure_ms: Pair = field(default=(2.0, 10.0), metadata=bounds(0.0, 200.0))
    noise: bool = True
    read_noise_dn: Pair = field(default=(0.3, 1.5), metadata=bounds(0.0, 50.0))
    vignetting: float = field(default=0.3, metadata=bounds(0.0, 1.0))
    table_texture: tuple[str, ...] = ("granite", "checker")
    table_texture_px: int = field(default=1024, metadata=bounds(16, 8192))
    light_intensity: Pair = field(default=(0.6, 1.0), metadata=bounds(0.0, 10.0))
    light_azimuth_deg: Pair = field(default=(0.0, 360.0), metadata=bounds(-360.0, 720.0))
    light_elevation_deg: Pair = field(default=(30.0, 80.0), metadata=bounds(0.0, 90.0))
    supersample: int = field(default=2, metadata=bounds(1, 8))


@dataclass(frozen=True)
class Recipe:
    """A whole dataset recipe (see the module docstring)."""

    dataset: DatasetSection = field(default_factory=DatasetSection)
    scene: SceneSection = field(default_factory=SceneSection)
    camera: CameraSection = field(default_factory=CameraSection)
    rig: RigConfig = field(default_factory=RigConfig)
    randomise: RandomiseSection = field(default_factory=RandomiseSection)

    @property
    def n_frames(self) -> int:
        """Number of instants (frames) in the dataset."""
        return self.dataset.sequences * self.dataset.frames_per_sequence

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names ``m{k}/{face}`` in the renderer's order (module, then face)."""
        from tpods_vision.vision.rig import SIDE_FACES

        return tuple(f"m{k}/{f}" for k in range(self.scene.modules) for f in SIDE_FACES)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (tuples as lists), round-trips through :func:`recipe_from_dict`.

        ``randomise`` is left out when no quantity is on, so recipes without domain
        randomisation keep their canonical JSON (and their datasets their bytes)."""
        d = json.loads(json.dumps(dataclasses.asdict(self)))
        if not self.randomise.active:
            del d["randomise"]
        return d

    def to_json(self) -> str:
        """Canonical JSON (sorted keys): equal recipes give equal strings."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def sequence_seed(self, sequence: int) -> np.random.SeedSequence:
        """SeedSequence of one sequence: the ``sequence``-th child of the recipe seed."""
        if not 0 <= sequence < self.dataset.sequences:
            raise ValueError(f"sequence must be in [0, {self.dataset.sequences}), got {sequence}")
        return np.random.SeedSequence(self.dataset.seed, spawn_key=(sequence,))


_PAIRS = {
    "scene": ("range_m", "bearing_deg", "heading_deg", "observer_heading_deg"),
    "camera": ("exposure_ms", "read_noise_dn", "light_intensity", "light_azimuth_deg",
               "light_elevation_deg"),
}


def _validate(recipe: Recipe, source: str) -> Recipe:
    """Cross-field checks that the per-field metadata cannot express."""
    validate_section(recipe.randomise, source)
    if recipe.randomise.tag.enabled:
        from tpods_vision.rendering.meshes import family_size

        from tpods_vision.vision.rig import module_tags

        k = recipe.scene.modules - 1
        need = 1 + max(t.tag_id for t in module_tags(k, recipe.rig, 0.10))
        for fam in recipe.randomise.tag.families:
            if family_size(fam) < need:
                raise ConfigError(source, "randomise.tag.families",
                                  f"families with at least {need} tag ids for "
                                  f"{recipe.scene.modules} modules", fam)
    for sec, names in _PAIRS.items():
        for name in names:
            lo, hi = getattr(getattr(recipe, sec), name)
            if lo > hi:
                raise ConfigError(source, f"{sec}.{name}", "[lo, hi] with lo <= hi", [lo, hi])
    tex = recipe.camera.table_texture
    if not tex or any(t not in ("granite", "checker") for t in tex):
        raise ConfigError(source, "camera.table_texture",
                          "a non-empty array of 'granite' / 'checker'", list(tex))
    sc = recipe.scene
    if sc.range_m[0] < 0.15:
        raise ConfigError(source, "scene.range_m", "a lower range >= 0.15 m (modules are "
                          "10 cm cubes and must not intersect)", list(sc.range_m))
    if sc.motion == "trajectory":
        if not sc.trajectory_file:
            raise ConfigError(source, "scene.trajectory_file",
                              "a TUM trajectory file when motion = 'trajectory'")
        path = Path(sc.trajectory_file)
        if not path.is_absolute() and source not in ("<config>", "<recipe>"):
            path = Path(source).parent / path
        if not path.is_file():
            raise ConfigError(source, "scene.trajectory_file", "an existing file", str(path))
        need = recipe.n_frames
        rows = load_tum(path)[:: sc.trajectory_stride]
        if len(rows) < need:
            raise ConfigError(source, "scene.trajectory_file",
                              f"at least sequences * frames_per_sequence = {need} rows "
                              f"(after trajectory_stride = {sc.trajectory_stride})",
                              f"{len(rows)} rows")
        recipe = dataclasses.replace(recipe, scene=dataclasses.replace(
            sc, trajectory_file=str(path.resolve())))
    cal = recipe.camera.calibration_file
    if cal:
        path = Path(cal)
        if not path.is_absolute() and source not in ("<config>", "<recipe>"):
            path = Path(source).parent / path
        if not path.is_file():
            raise ConfigError(source, "camera.calibration_file", "an existing OpenCV YAML file",
                              str(path))
        try:
            CameraIntrinsics.from_yaml(path)
        except ValueError as e:
            raise ConfigError(source, "camera.calibration_file", f"a readable calibration ({e})",
                              str(path)) from None
        recipe = dataclasses.replace(recipe, camera=dataclasses.replace(
            recipe.camera, calibration_file=str(path.resolve())))
    return recipe


def load_tum(path: str | Path) -> np.ndarray:
    """Read a TUM trajectory (``t x y z qx qy qz qw`` per line, '#' comments) -> (N, 8)."""
    rows = []
    for i, line in enumerate(Path(path).read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 8:
            raise ValueError(f"{path}: line {i}: expected 8 numbers 't x y z qx qy qz qw'")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise ValueError(f"{path}: line {i}: not a number in {s!r}") from None
    return np.asarray(rows, dtype=np.float64).reshape(-1, 8)


def recipe_from_dict(data: dict[str, Any], source: str = "<recipe>") -> Recipe:
    """Build and validate a :class:`Recipe` from a parsed TOML/JSON mapping.

    Raises
    ------
    tpods_vision.config.ConfigError
        Naming ``source``, the dotted key and the expectation.
    """
    return _validate(from_dict(Recipe, data, source=source), source)


def load_recipe(path: str | Path) -> Recipe:
    """Read and validate a recipe TOML file (errors name the file and the key)."""
    return recipe_from_dict(read_toml(path), source=str(path))
