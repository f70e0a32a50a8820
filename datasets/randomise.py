"""Domain randomisation of a dataset: the ``[randomise]`` recipe table, its seeded draws
and their per-frame records (``random/seq_NNNNNN.parquet``).

Every quantity has its own sub-table with an ``enabled`` switch, off by default, so a
recipe without ``[randomise]`` (or with every switch off) gives exactly the dataset it
gave before (same bytes: the section is left out of the recipe's JSON and no record
file is written). The quantities, and when they are drawn:

``light`` (per frame)
    Directional light azimuth / elevation [deg], its intensity ``directional`` and the
    ``ambient`` term (``rendering.scene.LightConfig``: radiance = albedo x (ambient +
    directional max(0, n.l))).
``exposure`` (per frame)
    Exposure time [ms] (the motion-blur window) and a camera gain. Assumption (a
    linear sensor, no auto-exposure): the collected signal is proportional to the
    exposure time, so the renderer's radiance-to-signal scale is
    ``sensor_gain = gain * exposure / reference_exposure`` (both recorded).
``table`` (texture per sequence, background per frame)
    Table texture kind (procedural: ``granite`` value noise or ``checker``; no
    downloads), its generator seed, mean albedo and contrast; the background
    radiance beyond the table.
``albedo`` (per frame)
    Reflectance of the module cube surfaces.
``tag`` (per sequence)
    Printed tag edge [mm] (the rig's ``tag_edge_mm``: the black square; tag corners and
    the module meshes follow it) and the tag family from ``families`` (``tag36h11``,
    ``tag25h9``, ``tag16h5``: OpenCV's AprilTag dictionaries; the project's own
    detection pipeline and ``tpods eval --dataset`` read tag36h11 only, so other
    families are for training / benchmarking other detectors).
``lens`` (per sequence and camera)
    Each camera's intrinsics drawn around the nominal: fx, fy relative normal
    ``focal_rel_std``, cx, cy normal ``principal_px_std`` [px], radial k1, k2, k3
    relative normal ``radial_rel_std``, tangential p1, p2 added normal
    ``tangential_std``. The drawn values are the true camera of that image (tag
    corners in the truth use them) and are recorded per frame and camera.
``sensing`` (per sequence)
    The sensing profile (``tpods_vision.vision.sensing.profile``: ``ideal`` /
    ``openmv-h7``) drawn from ``profiles``: its ``[sensing.render_sensor]`` overrides
    (noise, full well, gain), on-camera exposure and ``[sensing.optics]`` (rolling
    shutter, PSF) are applied to the render. The image size stays the recipe's
    ``camera.resolution`` (one camera model per dataset folder); the profile's own
    resolution and on-camera processing are for the consumer and not applied here.

Seeds: quantity q of sequence k draws from ``SeedSequence(seed, spawn_key=(k, RAND_KEY,
q))`` (per-sequence values) and ``(k, RAND_KEY, q, 1 + i)`` (frame i), so turning one
quantity on or off never changes another's draws, and nothing depends on the worker.
"""

from __future__ import annotations

import dataclasses
import functools
import io as _io
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tpods_vision.config import ConfigError, bounds

Pair = tuple[float, float]
#: spawn-key element of the randomisation streams (beyond any frame index: the plan's
#: children of a sequence are (k, 0 .. frames_per_sequence))
RAND_KEY = 2**32 - 1
QUANTITIES = ("light", "exposure", "table", "albedo", "tag", "lens", "sensing", "leds",
              "distractors")
_Q = {q: i for i, q in enumerate(QUANTITIES)}
TAG_FAMILIES = ("tag36h11", "tag25h9", "tag16h5")
TEXTURES = ("granite", "checker")


@dataclass(frozen=True)
class LightRandom:
    """``[randomise.light]``: per-frame light (ranges [lo, hi], uniform)."""

    enabled: bool = False
    azimuth_deg: Pair = field(default=(0.0, 360.0), metadata=bounds(-360.0, 720.0))
    elevation_deg: Pair = field(default=(20.0, 85.0), metadata=bounds(0.0, 90.0))
    directional: Pair = field(default=(0.2, 1.2), metadata=bounds(0.0, 2.0))
    ambient: Pair = field(default=(0.15, 0.7), metadata=bounds(0.0, 2.0))
    color: Pair = field(default=(0.8, 1.0), metadata=bounds(0.0, 2.0))


@dataclass(frozen=True)
class ExposureRandom:
    """``[randomise.exposure]``: per-frame exposure [ms] and gain (see module docstring)."""

    enabled: bool = False
    exposure_ms: Pair = field(default=(2.0, 20.0), metadata=bounds(0.0, 200.0))
    gain: Pair = field(default=(0.7, 1.4), metadata=bounds(0.01, 100.0))
    reference_exposure_ms: float = field(default=10.0,
                                         metadata=bounds(0.0, 1000.0, lo_open=True))


@dataclass(frozen=True)
class TableRandom:
    """``[randomise.table]``: table texture (per sequence) and background (per frame)."""

    enabled: bool = False
    textures: tuple[str, ...] = TEXTURES
    albedo: Pair = field(default=(0.3, 0.75), metadata=bounds(0.0, 1.0))
    contrast: Pair = field(default=(0.05, 0.4), metadata=bounds(0.0, 1.0))
    background: Pair = field(default=(0.05, 0.6), metadata=bounds(0.0, 1.0))


@dataclass(frozen=True)
class AlbedoRandom:
    """``[randomise.albedo]``: module cube surface reflectance (per frame)."""

    enabled: bool = False
    body: Pair = field(default=(0.1, 0.8), metadata=bounds(0.0, 1.0))


@dataclass(frozen=True)
class TagRandom:
    """``[randomise.tag]``: printed tag edge [mm] and family (per sequence)."""

    enabled: bool = False
    edge_mm: Pair = field(default=(40.0, 64.0), metadata=bounds(10.0, 70.0))
    families: tuple[str, ...] = ("tag36h11",)


@dataclass(frozen=True)
class LensRandom:
    """``[randomise.lens]``: per-camera intrinsics around the nominal (per sequence)."""

    enabled: bool = False
    focal_rel_std: float = field(default=0.02, metadata=bounds(0.0, 0.2))
    principal_px_std: float = field(default=2.0, metadata=bounds(0.0, 50.0))
    radial_rel_std: float = field(default=0.1, metadata=bounds(0.0, 0.5))
    tangential_std: float = field(default=0.0005, metadata=bounds(0.0, 0.01))


@dataclass(frozen=True)
class SensingRandom:
    """``[randomise.sensing]``: sensing profile drawn per sequence from ``profiles``."""

    enabled: bool = False
    profiles: tuple[str, ...] = ("ideal", "openmv-h7")


@dataclass(frozen=True)
class LedsRandom:
    """``[randomise.leds]``: LEDs on every side face of every module (per sequence).

    The paper's modules have "cavities on each face for led lights"; their layout here
    is an assumption: two square emitters per side face at (+-``spacing_mm`` / 2,
    ``height_mm``) from the face centre (along the face, up), clear of the tag and its
    quiet zone with the default rig. Each sequence switches them on with probability
    ``on_probability`` with a radiance drawn from ``radiance``.
    """

    enabled: bool = False
    on_probability: float = field(default=0.5, metadata=bounds(0.0, 1.0))
    radiance: Pair = field(default=(0.5, 1.0), metadata=bounds(0.0, 10.0))
    size_mm: Pair = field(default=(3.0, 8.0), metadata=bounds(0.5, 20.0))
    spacing_mm: float = field(default=80.0, metadata=bounds(0.0, 90.0))
    height_mm: float = field(default=40.0, metadata=bounds(-45.0, 45.0))


@dataclass(frozen=True)
class DistractorsRandom:
    """``[randomise.distractors]``: objects on the table (per sequence).

    ``count`` objects (uniform integer in [lo, hi]), each a box or a cylinder with a
    footprint edge / diameter from ``size_mm``, a height from ``height_mm`` capped 2 mm
    below every tag's lowest corner (a straight sight line from a camera, higher than
    every tag, to a tag point never dips below that point, so a distractor never hides
    a tag and the truth's visibility flags stay exact), placed at ``range_m`` from the
    observer's centre at any bearing and clear of every module at every frame.
    """

    enabled: bool = False
    count: tuple[int, int] = field(default=(1, 4), metadata=bounds(0, 32))
    shapes: tuple[str, ...] = ("box", "cylinder")
    size_mm: Pair = field(default=(20.0, 80.0), metadata=bounds(1.0, 500.0))
    height_mm: Pair = field(default=(1.0, 8.0), metadata=bounds(0.1, 500.0))
    albedo: Pair = field(default=(0.05, 0.95), metadata=bounds(0.0, 1.0))
    range_m: Pair = field(default=(0.15, 1.2), metadata=bounds(0.0, 10.0))


@dataclass(frozen=True)
class RandomiseSection:
    """``[randomise]``: one sub-table per quantity (module docstring)."""

    light: LightRandom = field(default_factory=LightRandom)
    exposure: ExposureRandom = field(default_factory=ExposureRandom)
    table: TableRandom = field(default_factory=TableRandom)
    albedo: AlbedoRandom = field(default_factory=AlbedoRandom)
    tag: TagRandom = field(default_factory=TagRandom)
    lens: LensRandom = field(default_factory=LensRandom)
    sensing: SensingRandom = field(default_factory=SensingRandom)
    leds: LedsRandom = field(default_factory=LedsRandom)
    distractors: DistractorsRandom = field(default_factory=DistractorsRandom)

    @property
    def enabled(self) -> tuple[str, ...]:
        """Names of the quantities switched on, in :data:`QUANTITIES` order."""
        return tuple(q for q in QUANTITIES if getattr(self, q).enabled)

    @property
    def active(self) -> bool:
        """Whether any quantity is randomised (then records are written)."""
        return bool(self.enabled)


_PAIRS = {"light": ("azimuth_deg", "elevation_deg", "directional", "ambient", "color"),
          "exposure": ("exposure_ms", "gain"), "table": ("albedo", "contrast", "background"),
          "albedo": ("body",), "tag": ("edge_mm",), "leds": ("radiance", "size_mm"),
          "distractors": ("count", "size_mm", "height_mm", "albedo", "range_m")}


def validate_section(sec: RandomiseSection, source: str) -> None:
    """Cross-field checks of ``[randomise]`` (lo <= hi, known names); errors name the key."""
    for q, names in _PAIRS.items():
        for name in names:
            lo, hi = getattr(getattr(sec, q), name)
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
                raise ConfigError(source, f"randomise.{q}.{name}",
                                  "[lo, hi] with finite lo <= hi", [lo, hi])
    if not sec.table.textures or any(t not in TEXTURES for t in sec.table.textures):
        raise ConfigError(source, "randomise.table.textures",
                          f"a non-empty array of {list(TEXTURES)}", list(sec.table.textures))
    if not sec.tag.families or any(f not in TAG_FAMILIES for f in sec.tag.families):
        raise ConfigError(source, "randomise.tag.families",
                          f"a non-empty array of {list(TAG_FAMILIES)}", list(sec.tag.families))
    if not sec.distractors.shapes or any(x not in ("box", "cylinder")
                                         for x in sec.distractors.shapes):
        raise ConfigError(source, "randomise.distractors.shapes",
                          "a non-empty array of 'box' / 'cylinder'", list(sec.distractors.shapes))
    from tpods_vision.vision.sensing.profile import PROFILES

    if not sec.sensing.profiles or any(p not in PROFILES for p in sec.sensing.profiles):
        raise ConfigError(source, "randomise.sensing.profiles",
                          f"a non-empty array of {list(PROFILES)}", list(sec.sensing.profiles))


# --------------------------------------------------------------------------- draws


@dataclass(frozen=True)
class LensDraw:
    """The true intrinsics of one camera in one sequence (OpenCV model, pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float]


@dataclass(frozen=True)
class FrameRandomisation:
    """What one frame was rendered with (every value, drawn or the recipe's).

    Attributes
    ----------
    randomised : tuple of str
        Quantities drawn (the others hold the recipe's / renderer's values).
    light_azimuth_deg, light_elevation_deg : float
        Direction the directional light comes from, world frame [deg].
    light_directional, light_ambient : float
        Light terms of ``rendering.scene.LightConfig``.
    exposure_s : float
        Exposure time [s].
    gain : float
        Camera gain drawn (1 when exposure is not randomised).
    sensor_gain : float
        The renderer's radiance-to-signal scale actually used
        (``SensorConfig.gain``).
    read_noise_e, full_well_e : float
        Sensor read noise [e-] and full well [e-] used.
    table_texture : str
        ``granite`` / ``checker``.
    table_texture_seed : int
        Seed of the procedural texture.
    table_albedo, table_contrast, background : float
        Table reflectance mean and contrast, radiance beyond the table.
    body_albedo : float
        Module cube reflectance.
    tag_edge_m : float
        Printed tag edge [m].
    tag_family : str
        Tag family.
    sensing_profile : str
        Sensing profile name (``ideal`` when not randomised).
    lenses : dict camera -> LensDraw
        True intrinsics of each camera.
    light_rgb : (float, float, float)
        Light colour (multiplies both light terms per channel; white when not drawn).
    led_radiance, led_size_m : float
        LEDs of every side face (0 radiance: off, none drawn), emitter edge [m].
    led_spacing_m, led_height_m : float
        LED layout on a face: two emitters at (+-spacing / 2, height) from its centre.
    distractors : tuple of rendering.scene.Distractor
        Objects on the table.
    """

    randomised: tuple[str, ...]
    light_azimuth_deg: float
    light_elevation_deg: float
    light_directional: float
    light_ambient: float
    exposure_s: float
    gain: float
    sensor_gain: float
    read_noise_e: float
    full_well_e: float
    table_texture: str
    table_texture_seed: int
    table_albedo: float
    table_contrast: float
    background: float
    body_albedo: float
    tag_edge_m: float
    tag_family: str
    sensing_profile: str
    lenses: dict[str, LensDraw]
    light_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    led_radiance: float = 0.0
    led_size_m: float = 0.0
    led_spacing_m: float = 0.0
    led_height_m: float = 0.0
    distractors: tuple = ()

    def led_specs(self) -> tuple:
        """The LEDs as ``rendering.scene.LedSpec`` (two per side face; none when off)."""
        if self.led_radiance <= 0.0 or self.led_size_m <= 0.0:
            return ()
        from tpods_vision.rendering.scene import LedSpec

        from tpods_vision.vision.rig import SIDE_FACES

        h = self.led_spacing_m / 2.0
        return tuple(LedSpec(face=f, y_m=y, z_m=self.led_height_m, size_m=self.led_size_m,
                             radiance=self.led_radiance) for f in SIDE_FACES for y in (-h, h))


def _rng(seed: int, sequence: int, q: str, frame: int | None = None) -> np.random.Generator:
    key = (sequence, RAND_KEY, _Q[q]) if frame is None else (sequence, RAND_KEY, _Q[q],
                                                             1 + frame)
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


def _u(rng: np.random.Generator, pair: Pair) -> float:
    lo, hi = pair
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def draw_lens(nominal, lens: LensRandom, rng: np.random.Generator) -> LensDraw:
    """One camera's intrinsics around ``nominal`` (a ``CameraIntrinsics``)."""
    z = rng.standard_normal(9)
    k1, k2, p1, p2, k3 = (float(v) for v in nominal.dist)
    r = lens.radial_rel_std
    t = lens.tangential_std
    return LensDraw(fx=float(nominal.fx * (1.0 + lens.focal_rel_std * z[0])),
                    fy=float(nominal.fy * (1.0 + lens.focal_rel_std * z[1])),
                    cx=float(nominal.cx + lens.principal_px_std * z[2]),
                    cy=float(nominal.cy + lens.principal_px_std * z[3]),
                    dist=(k1 * (1.0 + r * z[4]), k2 * (1.0 + r * z[5]),
                          p1 + t * z[6], p2 + t * z[7], k3 * (1.0 + r * z[8])))


def draw_sequence(recipe, plan, nominal, sensor0, cameras: tuple[str, ...]
                  ) -> list[FrameRandomisation]:
    """The randomisation of every frame of ``plan`` (a ``datasets.plan.SequencePlan``).

    ``nominal``: the recipe's camera intrinsics; ``sensor0``: the dataset's base
    ``rendering.imaging.SensorConfig`` (noise switches, full well). Values of
    quantities that are off are the ones the plain dataset path renders with.
    """
    rz: RandomiseSection = recipe.randomise
    seed, k = recipe.dataset.seed, plan.sequence
    from tpods_vision.rendering.scene import LightConfig, SceneConfig, TableConfig

    base_scene, base_light, base_table = SceneConfig(), LightConfig(), TableConfig()
    # per sequence
    texture, tex_seed = plan.table_texture, base_table.texture_seed
    t_alb, t_con = base_table.albedo, base_table.contrast
    if rz.table.enabled:
        g = _rng(seed, k, "table")
        texture = rz.table.textures[int(g.integers(len(rz.table.textures)))]
        tex_seed = int(g.integers(2**31 - 1))
        t_alb, t_con = _u(g, rz.table.albedo), _u(g, rz.table.contrast)
    edge_m, family = recipe.rig.tag_edge_mm / 1000.0, "tag36h11"
    if rz.tag.enabled:
        g = _rng(seed, k, "tag")
        edge_m = _u(g, rz.tag.edge_mm) / 1000.0
        family = rz.tag.families[int(g.integers(len(rz.tag.families)))]
    profile = "ideal"
    if rz.sensing.enabled:
        g = _rng(seed, k, "sensing")
        profile = rz.sensing.profiles[int(g.integers(len(rz.sensing.profiles)))]
    sensor = sequence_sensor(recipe, plan, sensor0, profile)
    led = (0.0, 0.0, rz.leds.spacing_mm / 1000.0, rz.leds.height_mm / 1000.0)
    if rz.leds.enabled:
        g = _rng(seed, k, "leds")
        on = bool(g.random() < rz.leds.on_probability)
        rad, size = _u(g, rz.leds.radiance), _u(g, rz.leds.size_mm) / 1000.0
        if on:
            led = (rad, size, led[2], led[3])
    distractors = ()
    if rz.distractors.enabled:
        distractors = draw_distractors(recipe, plan, edge_m, _rng(seed, k, "distractors"))
    if rz.lens.enabled:
        g = _rng(seed, k, "lens")
        lenses = {c: draw_lens(nominal, rz.lens, g) for c in cameras}
    else:
        lenses = {c: LensDraw(nominal.fx, nominal.fy, nominal.cx, nominal.cy,
                              tuple(float(v) for v in nominal.dist)) for c in cameras}
    az0 = float(np.degrees(np.arctan2(plan.light_dir_w[1], plan.light_dir_w[0])))
    el0 = float(np.degrees(np.arcsin(np.clip(plan.light_dir_w[2], -1, 1))))
    out = []
    for i in range(len(plan.times)):
        az, el, dirl, amb = az0, el0, plan.light_intensity, base_light.ambient
        rgb = (1.0, 1.0, 1.0)
        if rz.light.enabled:
            g = _rng(seed, k, "light", i)
            az, el = _u(g, rz.light.azimuth_deg), _u(g, rz.light.elevation_deg)
            dirl, amb = _u(g, rz.light.directional), _u(g, rz.light.ambient)
            rgb = (_u(g, rz.light.color), _u(g, rz.light.color), _u(g, rz.light.color))
        exp_s, gain, s_gain = sensor.exposure_s, 1.0, sensor.gain
        if rz.exposure.enabled:
            g = _rng(seed, k, "exposure", i)
            exp_s = _u(g, rz.exposure.exposure_ms) / 1000.0
            gain = _u(g, rz.exposure.gain)
            s_gain = gain * exp_s / (rz.exposure.reference_exposure_ms / 1000.0)
        bg = base_scene.background
        if rz.table.enabled:
            bg = _u(_rng(seed, k, "table", i), rz.table.background)
        body = base_scene.body_albedo
        if rz.albedo.enabled:
            body = _u(_rng(seed, k, "albedo", i), rz.albedo.body)
        out.append(FrameRandomisation(
            randomised=rz.enabled, light_azimuth_deg=az, light_elevation_deg=el,
            light_directional=dirl, light_ambient=amb, exposure_s=exp_s, gain=gain,
            sensor_gain=s_gain, read_noise_e=float(sensor.read_noise_e),
            full_well_e=float(sensor.full_well_e), table_texture=texture,
            table_texture_seed=tex_seed, table_albedo=t_alb, table_contrast=t_con,
            background=bg, body_albedo=body, tag_edge_m=edge_m, tag_family=family,
            sensing_profile=profile, lenses=lenses, light_rgb=rgb, led_radiance=led[0],
            led_size_m=led[1], led_spacing_m=led[2], led_height_m=led[3],
            distractors=distractors))
    return out


#: half the cube's footprint diagonal [m] (10 cm modules) and the clearance kept to it
_CUBE_RADIUS_M, _CLEARANCE_M = 0.10 * math.sqrt(2.0) / 2.0, 0.01


def distractor_height_cap_m(recipe, edge_m: float) -> float:
    """Tallest distractor that can hide no tag [m]: 2 mm below the lowest tag corner and
    camera of the rig (with tag edge ``edge_m``) on a module resting on the table."""
    from dataclasses import replace

    from tpods_vision.vision.rig import camera_extrinsics, module_tags, tag_corners_t

    rig = replace(recipe.rig, tag_edge_mm=edge_m * 1000.0)
    cube = 0.10
    zs = [cube / 2.0 + float(np.min((tag_corners_t(t.edge_m) @ t.T_b_t[:3, :3].T
                                     + t.T_b_t[:3, 3])[:, 2]))
          for t in module_tags(0, rig, cube)]
    zs += [cube / 2.0 + float(camera_extrinsics(f, rig, cube)[2, 3])
           for f in ("+x", "+y", "-x", "-y")]
    return min(zs) - 0.002


def draw_distractors(recipe, plan, edge_m: float, rng: np.random.Generator) -> tuple:
    """Distractor objects of one sequence (``rendering.scene.Distractor``); see
    :class:`DistractorsRandom`. A placement touching a module's clearance at any frame is
    redrawn (up to 100 times; then that object is left out)."""
    from tpods_vision.rendering.scene import Distractor

    dz = recipe.randomise.distractors
    cap = distractor_height_cap_m(recipe, edge_m)
    lo, hi = dz.count
    n = int(lo) if lo == hi else int(rng.integers(int(lo), int(hi) + 1))
    centre = plan.states[0, 0, :2]
    xy = plan.states[:, :, :2].reshape(-1, 2)
    out = []
    for _ in range(n):
        shape = dz.shapes[int(rng.integers(len(dz.shapes)))]
        sx = _u(rng, dz.size_mm) / 1000.0
        sy = sx if shape == "cylinder" else _u(rng, dz.size_mm) / 1000.0
        h_lo, h_hi = dz.height_mm[0] / 1000.0, min(dz.height_mm[1] / 1000.0, cap)
        sz = h_hi if h_lo >= h_hi else float(rng.uniform(h_lo, h_hi))
        albedo = _u(rng, dz.albedo)
        yaw = float(rng.uniform(0.0, 360.0))
        radius = (math.hypot(sx, sy) if shape == "box" else sx) / 2.0
        for _attempt in range(100):
            r, b = _u(rng, dz.range_m), float(rng.uniform(0.0, 2.0 * math.pi))
            p = centre + r * np.array([math.cos(b), math.sin(b)])
            if np.all(np.hypot(*(xy - p).T) > radius + _CUBE_RADIUS_M + _CLEARANCE_M):
                break
        else:
            continue
        if sz <= 0.0:
            continue
        out.append(Distractor(shape=shape, x_m=float(p[0]), y_m=float(p[1]), yaw_deg=yaw,
                              size_m=(sx, sy, sz), albedo=albedo))
    return tuple(out)


def sequence_sensor(recipe, plan, sensor0, profile: str):
    """The sequence's ``SensorConfig`` before the per-frame exposure draw: the dataset's
    (exposure and read noise of the plan), with the sensing profile's overrides."""
    from dataclasses import replace

    cam = recipe.camera
    read_e = plan.read_noise_dn * sensor0.full_well_e / 255.0 if cam.noise else 0.0
    sensor = replace(sensor0, exposure_s=plan.exposure_s, read_noise_e=read_e)
    if profile != "ideal":
        from tpods_vision.vision.sensing.profile import render_sensor_overrides

        sensor = render_sensor_overrides(_profile(profile), sensor, source=profile)
        if not cam.noise:
            sensor = replace(sensor, read_noise_e=0.0, shot_noise=False)
    return sensor


@functools.lru_cache(maxsize=8)
def _profile(name: str):
    from tpods_vision.vision.sensing.profile import load_profile

    return load_profile(name)


def profile_optics(profile: str):
    """``OpticsConfig`` of a sensing profile (the ideal profile's: all off)."""
    return _profile(profile).optics


# --------------------------------------------------------------------------- records

#: Schema of ``random/seq_NNNNNN.parquet``: one row per (frame, camera), frame-major,
#: cameras in manifest order.
RANDOM_SCHEMA = pa.schema([
    ("frame", pa.int64()), ("sequence", pa.int32()), ("index", pa.int32()),
    ("camera", pa.string()),
    ("randomised", pa.list_(pa.string())),
    ("light_azimuth_deg", pa.float64()), ("light_elevation_deg", pa.float64()),
    ("light_directional", pa.float64()), ("light_ambient", pa.float64()),
    ("exposure_s", pa.float64()), ("gain", pa.float64()), ("sensor_gain", pa.float64()),
    ("read_noise_e", pa.float64()), ("full_well_e", pa.float64()),
    ("table_texture", pa.string()), ("table_texture_seed", pa.int64()),
    ("table_albedo", pa.float64()), ("table_contrast", pa.float64()),
    ("background", pa.float64()), ("body_albedo", pa.float64()),
    ("tag_edge_m", pa.float64()), ("tag_family", pa.string()),
    ("sensing_profile", pa.string()),
    ("width", pa.int32()), ("height", pa.int32()),
    ("fx", pa.float64()), ("fy", pa.float64()), ("cx", pa.float64()), ("cy", pa.float64()),
    ("dist", pa.list_(pa.float64(), 5)),
    ("light_rgb", pa.list_(pa.float64(), 3)),
    ("led_radiance", pa.float64()), ("led_size_m", pa.float64()),
    ("led_spacing_m", pa.float64()), ("led_height_m", pa.float64()),
    ("distractors", pa.list_(pa.struct([
        ("shape", pa.string()), ("x_m", pa.float64()), ("y_m", pa.float64()),
        ("yaw_deg", pa.float64()), ("size_m", pa.list_(pa.float64(), 3)),
        ("albedo", pa.float64())]))),
])


def random_path(sequence: int) -> str:
    """Relative path of one sequence's randomisation records."""
    return f"random/seq_{sequence:06d}.parquet"


def record_rows(recipe, sequence: int, frames: list[FrameRandomisation], width: int,
                height: int) -> list[dict[str, Any]]:
    """Rows of :data:`RANDOM_SCHEMA` (frame-major, cameras in recipe order)."""
    F = recipe.dataset.frames_per_sequence
    rows = []
    scalar = [f.name for f in dataclasses.fields(FrameRandomisation)
              if f.name not in ("randomised", "lenses", "light_rgb", "distractors")]
    for i, fr in enumerate(frames):
        for cam in recipe.cameras:
            ln = fr.lenses[cam]
            row = {"frame": sequence * F + i, "sequence": sequence, "index": i, "camera": cam,
                   "randomised": list(fr.randomised), "width": width, "height": height,
                   "fx": ln.fx, "fy": ln.fy, "cx": ln.cx, "cy": ln.cy, "dist": list(ln.dist),
                   "light_rgb": list(fr.light_rgb),
                   "distractors": [{"shape": d.shape, "x_m": d.x_m, "y_m": d.y_m,
                                    "yaw_deg": d.yaw_deg, "size_m": list(d.size_m),
                                    "albedo": d.albedo} for d in fr.distractors]}
            row.update({n: getattr(fr, n) for n in scalar})
            rows.append(row)
    return rows


def record_bytes(rows: list[dict[str, Any]]) -> bytes:
    """Deterministic Parquet bytes (the truth tables' writer options)."""
    table = pa.Table.from_pylist(rows, schema=RANDOM_SCHEMA)
    sink = _io.BytesIO()
    pq.write_table(table, sink, compression="zstd", compression_level=3, use_dictionary=False,
                   write_statistics=True, row_group_size=max(1, len(rows)),
                   version="2.6", data_page_version="1.0", store_schema=True)
    return sink.getvalue()


def read_records(path) -> list[dict[str, Any]]:
    """Rows of one record file, checked against :data:`RANDOM_SCHEMA`.

    Raises
    ------
    tpods_vision.datasets.format.DatasetError
        Unreadable file, another schema, or a non-finite / out-of-range value (naming
        the file, the row and the column).
    """
    from tpods_vision.datasets.format import DatasetError

    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as e:
        raise DatasetError(f"{path}: unreadable randomisation records ({e})") from None
    if not table.schema.equals(RANDOM_SCHEMA, check_metadata=False):
        raise DatasetError(f"{path}: randomisation records do not have the expected schema")
    rows = table.to_pylist()
    for j, r in enumerate(rows):
        for name, v in r.items():
            vals = v if isinstance(v, list) else [v]
            if name == "distractors":
                vals = [x for d in v for x in (d["x_m"], d["y_m"], d["yaw_deg"], d["albedo"],
                                               *d["size_m"])]
            if any(isinstance(x, float) and not math.isfinite(x) for x in vals):
                raise DatasetError(f"{path}: row {j} column {name}: not finite ({v!r})")
        for name in ("fx", "fy", "sensor_gain", "tag_edge_m", "full_well_e"):
            if not r[name] > 0:
                raise DatasetError(f"{path}: row {j} column {name}: must be positive, got "
                                   f"{r[name]!r}")
        if not r["exposure_s"] >= 0:
            raise DatasetError(f"{path}: row {j} column exposure_s: must be >= 0, got "
                               f"{r['exposure_s']!r}")
        if any(q not in QUANTITIES for q in r["randomised"]):
            raise DatasetError(f"{path}: row {j} column randomised: unknown quantity in "
                               f"{r['randomised']}")
    return rows


def check_dataset(root, manifest: dict[str, Any]) -> list[str]:
    """Record files of a dataset that are missing or invalid (for ``verify``).

    When the manifest's recipe randomises anything, every sequence must have its
    record file listed in the manifest and readable with one row per frame and camera
    of that sequence; returns the offending relative paths (empty: all good).
    """
    from pathlib import Path

    from tpods_vision.datasets.format import DatasetError

    rec = manifest.get("recipe", {}).get("randomise")
    if not rec:
        return []
    try:
        sec = from_recipe_dict(rec)
    except (ValueError, TypeError):
        return ["manifest.json"]
    if not sec.active:
        return []
    counts = manifest["counts"]
    bad = []
    n = counts["frames_per_sequence"] * counts["cameras"]
    for s in range(counts["sequences"]):
        rel = random_path(s)
        p = Path(root) / rel
        if rel not in manifest["files"] or not p.is_file():
            bad.append(rel)
            continue
        try:
            rows = read_records(p)
        except DatasetError:
            bad.append(rel)
            continue
        if len(rows) != n or any(r["sequence"] != s for r in rows):
            bad.append(rel)
    return bad


def from_recipe_dict(data: dict[str, Any], source: str = "<recipe>") -> RandomiseSection:
    """``[randomise]`` from a mapping (validated)."""
    from tpods_vision.config import from_dict

    sec = from_dict(RandomiseSection, data, source=source, prefix="randomise")
    validate_section(sec, source)
    return sec


def load_frames(path) -> list[FrameRandomisation]:
    """Typed records of one ``random/seq_NNNNNN.parquet``: one :class:`FrameRandomisation`
    per frame (the per-camera rows folded into ``lenses``), in frame order; the inverse
    of :func:`record_rows` (``draws == load_frames(path)`` for what generate wrote)."""
    from tpods_vision.rendering.scene import Distractor

    rows = read_records(path)
    frames: dict[int, list[dict[str, Any]]] = {}
    for r in rows:
        frames.setdefault(r["frame"], []).append(r)
    scalar = [f.name for f in dataclasses.fields(FrameRandomisation)
              if f.name not in ("randomised", "lenses", "light_rgb", "distractors")]
    out = []
    for f in sorted(frames):
        rs = frames[f]
        r0 = rs[0]
        lenses = {r["camera"]: LensDraw(r["fx"], r["fy"], r["cx"], r["cy"], tuple(r["dist"]))
                  for r in rs}
        dis = tuple(Distractor(shape=d["shape"], x_m=d["x_m"], y_m=d["y_m"],
                               yaw_deg=d["yaw_deg"], size_m=tuple(d["size_m"]),
                               albedo=d["albedo"]) for d in r0["distractors"])
        out.append(FrameRandomisation(randomised=tuple(r0["randomised"]), lenses=lenses,
                                      light_rgb=tuple(r0["light_rgb"]), distractors=dis,
                                      **{n: r0[n] for n in scalar}))
    return out
