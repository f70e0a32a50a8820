"""Sensing profiles: what a module's cameras see, compute and send (``[sensing]``).

``[sensing] profile = "ideal" | "openmv-h7"`` names a shipped table
(``configs/sensing/<name>.toml``, loaded through
:func:`tpods_vision.resources.config_path`); a user copies one, edits it and passes
the file instead of the name. Every key is validated at load (unknown key, wrong type,
out of range, NaN / inf: an error naming the file and the dotted key).

``ideal`` is the project's original path (QVGA frames processed centrally with the
``[pose]`` detector, whole-rig PnP, the scenario's fixed ``latency_s``): every camera
effect below is at its neutral value, and the closed loop takes its old camera path. Its
measurement model is each tag's whole-tag-fit covariance (``[sensing.pose]
corner_covariance = "fit"``, 0.015 px floor) and the module's gyro feeds the EKF
(``[sensing.imu] gyro``), as on ``openmv-h7``: with the fixed 0.1 px corners the static
target's NEES was 0.5 (too pessimistic), with the fit's covariance but no gyro the
sinusoid's was 4.9 (the filter's yaw 0.3 deg off: it cannot tell the chaser's rotation
from the target's lateral motion). Each switches off alone (both off: the release's
figures).

``openmv-h7`` models a TPODS module's four OpenMV Cam H7 R1 cameras. Each effect has
its own key and switches off alone; sources (see /work/shared/HARDWARE-FACTS.md):

- sensor (``[sensing.sensor]``): OV7725, 640 x 480 active, read out at 150 frames/s
  below 320 x 240 and 75 at and above ([V] openmv-cam-h7.yaml); the on-camera AprilTag
  code needs images under 64K pixels (uint16 union-find, [V] ``imlib/apriltag.c``;
  QQVGA 160 x 120, or a window up to about 240 x 240 on the H7, [V] forum); 8-bit
  output. Rolling shutter and lens PSF: :class:`tpods_vision.vision.optics.OpticsConfig`
  as the sub-table ``[sensing.optics]`` (its own sources there). OV7725-like noise and
  gain: overrides of the renderer's ``[render.sensor]`` keys in
  ``[sensing.render_sensor]`` (validated by the command layer against
  ``rendering.imaging.SensorConfig``; the core never imports the renderer).
- on-camera processing (``[sensing.camera]``): what the camera sends, (a)
  ``"corners-int"``: ``find_apriltags`` corners rounded to integer pixels ([V]
  ``apriltag.c`` ``fast_roundf``), (b) ``"pose"``: the firmware's pose, from
  ``homography_to_pose(H, -fx, fy, cx, cy)`` in units of half the tag edge, with its
  default ``fx = (2.8 / 3.984) * W`` ([V] ``apriltags_3d_pose.py``, issue #3216), (c)
  ``"corners-subpix"``: float corners from a custom camera script (assumption: a script
  or firmware build that exposes AprilTag's sub-pixel quad corners, plus an edge-line
  refinement); and the processing time (17-20 ms at QQVGA, the issue's figure,
  [R]-grade: measure it).
- the link (``[sensing.link]``): the OpenMV ``rpc`` library over a UART
  (:mod:`tpods_vision.vision.sensing.rpc`, [V]), 115200 baud in its examples ([V]);
  CRC failures, drops, clock offsets and frame phase are labelled assumptions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tpods_vision.config import ConfigError, bounds, choices, from_dict, read_toml
from tpods_vision.vision.camera import RESOLUTIONS
from tpods_vision.vision.optics import OV7725_FPS_LARGE, OV7725_FPS_SMALL, OpticsConfig
from tpods_vision.vision.sensing import rpc

PROFILES = ("ideal", "openmv-h7")
MESSAGES = ("corners-int", "pose", "corners-subpix")
#: standard deviation of a uniform rounding error of one pixel: 1 / sqrt(12)
ROUNDING_SIGMA_PX = 1.0 / math.sqrt(12.0)


def _check_finite(obj) -> None:
    for f in fields(obj):
        v = getattr(obj, f.name)
        vals = v if isinstance(v, tuple) else (v,)
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x):
                raise ValueError(f"{f.name} must be finite, got {x!r}")


@dataclass(frozen=True)
class SensorSpec:
    """``[sensing.sensor]``: the image the camera's own processor works on.

    Attributes
    ----------
    resolution : {"VGA", "QVGA", "QQVGA"}
        Sensor output mode (binned readout of the 640 x 480 array).
    window : (int, int)
        Centred ``[w, h]`` crop of that mode (``sensor.set_windowing``); ``[0, 0]``:
        the whole frame.
    max_pixels : int
        Largest image the on-camera detector accepts (w * h); 0: no limit. OpenMV's
        AprilTag code: 65535 (under 64K pixels, [V]).
    frame_rate_hz : float
        Sensor readout rate (OV7725: 150 below 320 x 240, 75 at and above, [V]);
        0: the OV7725 rate for ``resolution``.
    exposure_s : float
        Exposure time [s] (replaces ``[render.sensor] exposure_s`` when the profile is
        on-camera; assumption: 5 ms indoors).
    """

    resolution: str = field(default="QVGA", metadata=choices(*RESOLUTIONS))
    window: tuple[int, int] = field(default=(0, 0), metadata=bounds(0, 8192))
    max_pixels: int = field(default=0, metadata=bounds(0, None))
    frame_rate_hz: float = field(default=0.0, metadata=bounds(0.0, 10000.0))
    exposure_s: float = field(default=0.01, metadata=bounds(0.0, 1.0))

    def __post_init__(self) -> None:
        _check_finite(self)
        w, h = self.image_size
        base = RESOLUTIONS[self.resolution]
        if w > base[0] or h > base[1]:
            raise ValueError(f"window {list(self.window)} is larger than {self.resolution} "
                             f"{list(base)}")
        if (self.window[0] == 0) != (self.window[1] == 0):
            raise ValueError(f"window must be [0, 0] or both sides > 0, got "
                             f"{list(self.window)}")

    @property
    def image_size(self) -> tuple[int, int]:
        """(w, h) [px] of the processed image."""
        if self.window[0] > 0:
            return (int(self.window[0]), int(self.window[1]))
        return RESOLUTIONS[self.resolution]

    @property
    def fps(self) -> float:
        """Sensor frame rate [Hz]."""
        if self.frame_rate_hz > 0:
            return self.frame_rate_hz
        w, h = RESOLUTIONS[self.resolution]
        return OV7725_FPS_LARGE if (w >= 320 and h >= 240) else OV7725_FPS_SMALL


@dataclass(frozen=True)
class OnCameraConfig:
    """``[sensing.camera]``: where detection runs and what the camera sends.

    Attributes
    ----------
    processing : {"host", "camera"}
        "host": the project's original central detection with ``[pose]`` (ideal);
        "camera": the OpenMV firmware's detector (AprilTag, no decimation,
        ``refine_edges`` on, [V] ``apriltag.c`` v4.5.9) and one of the messages.
    message : {"corners-int", "pose", "corners-subpix"}
        (a), (b) or (c) of the module docstring.
    integer_corners : bool
        (a) only: round the corners to integer pixels as ``find_apriltags`` does
        (false: the same message with its exact float corners).
    firmware_focal : bool
        (b) only: the firmware's focal length ``lens_focal_mm / array_width_mm * W``,
        ``lens_focal_mm / array_height_mm * H`` with W x H the image ``find_apriltags``
        is given: the window when there is one ([V] ``py_image.c`` and ``py_csi.c``
        ``set_windowing``, :func:`~tpods_vision.vision.sensing.camera.
        firmware_intrinsics`) (false: the camera's true fx, fy, as a script passing
        them would).
    lens_focal_mm, array_width_mm, array_height_mm : float
        Inputs of the firmware formula: 2.8 mm lens over the full 656 x 488 array,
        3.984 x 2.952 mm ([V] ``apriltags_3d_pose.py``). With the project's camera
        model (the image spans 640 x 480 of the 656 x 488 array), on a whole sensor
        mode fx is 2.4 % and fy 1.6 % short, and the homography's scale puts ranges
        short by ``1 - sqrt(640/656 * 480/488)`` = 2.0 % ([C], tested); in the
        240 x 240 window of QVGA fx is 26.8 % short (W = 240, not 320) and ranges
        15.2 % short ([C], tested); with a 6.0 um pitch (3.84 mm active width) fx
        would be 3.6 % short on a whole mode.
    edge_refine : bool
        (c) only: the custom script's sub-pixel edge-line corner fit.
    detector_sigma_px : float
        Corner noise of the detector itself [px] (assumption: 0.1); the Teensy's PnP
        uses ``sqrt(detector_sigma_px^2 + 1/12)`` for integer corners.
    pose_sigma_px : float
        (b): corner noise [px] the Teensy assumes to give a firmware pose (which has no
        covariance, [V]) a covariance (the single-tag Cramer-Rao bound at that pose).
    processing_s, processing_jitter_s : float
        Detection time per frame [s] and the half-width of its uniform jitter [s]
        (17-20 ms at QQVGA: the issue's figure; measure on the bench).
    output_rate_hz : float
        Frames the camera script processes per second (its loop rate, below
        the detection-limited ~1 / processing_s; assumption: 10 Hz, matched to the
        Teensy's fusion rate).
    max_tags : int
        Most tags in one message (sizes the link check).
    rounding_correlation : {"white", "frame-to-frame"}
        (a) only: "white" treats the rounding error as independent from frame to frame
        (corner variance ``detector_sigma_px^2 + 1/12``); "frame-to-frame" inflates it
        to the white-noise equivalent of the rounding error's correlation between
        consecutive frames of a still tag, ``(1 + rho) / (1 - rho)`` times
        (:func:`rounding_correlation`: the dithered-sawtooth closed form).
    ambiguity : {"candidates", "mixture"}
        The Teensy's handling of a single tag's two IPPE solutions: "candidates" hands
        both to the EKF (it keeps the one nearest its prediction: an overconfident
        filter confirms itself); "mixture" collapses them into one Gaussian with the
        moments of their mixture, weights from the corner residuals
        (:func:`tpods_vision.vision.sensing.onboard.collapse_candidates`).
    solver : {"6dof", "planar"}
        The Teensy's PnP: "6dof" solves the full pose and keeps its planar marginal;
        "planar" refines each candidate over (x, y, psi) only, the target's height, roll
        and pitch held at 0 (both modules on one flat table, assumption [A];
        :mod:`tpods_vision.vision.sensing.planar`).
    """

    processing: str = field(default="host", metadata=choices("host", "camera"))
    message: str = field(default="corners-int", metadata=choices(*MESSAGES))
    integer_corners: bool = True
    firmware_focal: bool = True
    lens_focal_mm: float = field(default=2.8, metadata=bounds(0.1, 100.0))
    array_width_mm: float = field(default=3.984, metadata=bounds(0.1, 100.0))
    array_height_mm: float = field(default=2.952, metadata=bounds(0.1, 100.0))
    edge_refine: bool = True
    detector_sigma_px: float = field(default=0.1, metadata=bounds(0.0, 100.0))
    pose_sigma_px: float = field(default=0.5, metadata=bounds(0.0, 100.0, lo_open=True))
    processing_s: float = field(default=0.0, metadata=bounds(0.0, 10.0))
    processing_jitter_s: float = field(default=0.0, metadata=bounds(0.0, 10.0))
    output_rate_hz: float = field(default=10.0, metadata=bounds(0.01, 1000.0,
                                                                 lo_open=True))
    max_tags: int = field(default=4, metadata=bounds(1, 64))
    rounding_correlation: str = field(default="white",
                                      metadata=choices("white", "frame-to-frame"))
    ambiguity: str = field(default="candidates", metadata=choices("candidates", "mixture"))
    solver: str = field(default="6dof", metadata=choices("6dof", "planar"))

    def __post_init__(self) -> None:
        _check_finite(self)
        if self.processing_jitter_s > self.processing_s:
            raise ValueError(f"processing_jitter_s ({self.processing_jitter_s}) must not "
                             f"exceed processing_s ({self.processing_s}): negative latency")

    @property
    def rounds(self) -> bool:
        """Whether the message carries integer-rounded corners."""
        return self.message == "corners-int" and self.integer_corners

    @property
    def corner_sigma_px(self) -> float:
        """Corner noise the Teensy's PnP assumes [px] (rounding added in quadrature;
        with ``rounding_correlation = "frame-to-frame"`` the white-noise equivalent
        ``sqrt(v (1 + rho) / (1 - rho))``, v the per-frame variance)."""
        q = ROUNDING_SIGMA_PX if self.rounds else 0.0
        v = self.detector_sigma_px ** 2 + q ** 2
        if self.rounds and self.rounding_correlation == "frame-to-frame":
            rho = rounding_correlation(self.detector_sigma_px)
            v *= (1.0 + rho) / (1.0 - rho)
        return math.sqrt(v)


def rounding_autocovariance(delta_px: float, sigma_px: float, terms: int = 2000) -> float:
    """Covariance [px^2] of the errors of two integer-rounded readings of one coordinate.

    The coordinate is x in frame 1 and x + delta in frame 2 (x of uniform sub-pixel
    phase), each reading with its own independent Gaussian detector noise of std
    ``sigma_px`` before rounding. The error of a reading is ``n + s(x + n)`` with the
    sawtooth ``s(u) = round(u) - u = sum_{k>=1} (-1)^k sin(2 pi k u) / (pi k)``
    (zero mean, variance 1/12). Averaging over the phase and both noises (independent
    of each other and of the phase), the noises' cross terms vanish and each Fourier
    mode k picks up the factor ``E[cos(2 pi k n)] = exp(-2 pi^2 k^2 sigma^2)`` once per
    frame:

    ``C(delta) = sum_{k>=1} cos(2 pi k delta) exp(-4 pi^2 k^2 sigma^2) / (2 pi^2 k^2)``,

    which for sigma = 0 is the sawtooth's own autocovariance
    ``1/12 - delta (1 - delta) / 2`` (0 <= delta <= 1). Tested by Monte Carlo.
    """
    k = np.arange(1, terms + 1, dtype=np.float64)
    return float(np.sum(np.cos(2 * np.pi * k * delta_px)
                        * np.exp(-4 * np.pi ** 2 * k ** 2 * sigma_px ** 2)
                        / (2 * np.pi ** 2 * k ** 2)))


def rounding_correlation(sigma_px: float, delta_px: float = 0.0) -> float:
    """Correlation of consecutive frames' corner errors (rounding plus detector noise):
    ``C(delta) / (sigma^2 + 1/12)`` (:func:`rounding_autocovariance`); for a still tag
    (delta = 0) and sigma = 0.1 px it is 0.374."""
    return rounding_autocovariance(delta_px, sigma_px) / (sigma_px ** 2 + 1.0 / 12.0)


@dataclass(frozen=True)
class LinkConfig:
    """``[sensing.link]``: camera -> Teensy transport and clocks.

    Attributes
    ----------
    model : {"fixed", "uart"}
        "fixed": the scenario's ``latency_s`` for every measurement (ideal);
        "uart": the rpc library over a UART (below).
    transport : {"call", "stream"}
        "call": the Teensy (rpc master) calls each camera (rpc slave) ``poll_hz`` times
        a second and gets its latest result (44 bytes of framing per call);
        "stream": the camera streams each result (8-byte header, no CRC on the data).
    baud : float
        UART rate [bit/s] (115200 in the rpc examples, [V]; the UART reaches 7.5 Mb/s).
    poll_hz : float
        "call": calls per second per camera (assumption: 100 Hz).
    crc_error_rate : float
        Probability that one transfer attempt fails its CRC (assumption); a failure
        costs ``retry_timeout_s`` and a new attempt.
    retry_timeout_s : float
        The master's short timeout (3 ms, [V] ``rpc_master``).
    max_retries : int
        Attempts after the first before the message is lost.
    drop_rate : float
        Probability that a message is lost outright (camera busy, buffer overrun;
        assumption).
    sync : {"free", "syn"}
        "free": each camera free-runs with its own frame phase (uniform over a period)
        and clock rate; "syn": SYN pins tied, all cameras share phase 0 ([V] yaml).
    clock_offset_std_s : float
        Std of each camera's constant time-stamp offset against the Teensy [s]
        (assumption: 1 ms, a Teensy that stamps on arrival and subtracts the nominal
        latency).
    clock_drift_ppm : float
        Std of each free-running camera's frame-clock rate error [ppm] (assumption).
    """

    model: str = field(default="fixed", metadata=choices("fixed", "uart"))
    transport: str = field(default="call", metadata=choices("call", "stream"))
    baud: float = field(default=115200.0, metadata=bounds(300.0, 1e8))
    poll_hz: float = field(default=100.0, metadata=bounds(0.1, 1e5))
    crc_error_rate: float = field(default=0.0, metadata=bounds(0.0, 1.0, hi_open=True))
    retry_timeout_s: float = field(default=0.003, metadata=bounds(0.0, 1.0))
    max_retries: int = field(default=3, metadata=bounds(0, 100))
    drop_rate: float = field(default=0.0, metadata=bounds(0.0, 1.0, hi_open=True))
    sync: str = field(default="syn", metadata=choices("free", "syn"))
    clock_offset_std_s: float = field(default=0.0, metadata=bounds(0.0, 1.0))
    clock_drift_ppm: float = field(default=0.0, metadata=bounds(0.0, 1e5))

    def __post_init__(self) -> None:
        _check_finite(self)


@dataclass(frozen=True)
class ImuFeed:
    """``[sensing.imu]``: the module's own inertial sensors in the relative-navigation
    filter.

    Attributes
    ----------
    gyro : bool
        The chaser's gyro (the GY-80 board's L3G4200D, z rate; HARDWARE-FACTS: the
        board is on every TPODS module) feeds its EKF at the gyro's output rate, with
        the filter's gyro-bias state on and its noise and bias prior from the sensor
        model (:mod:`tpods_vision.imu`, ``configs/imu.toml`` defaults): the chaser's
        own yaw rate is measured instead of inferred from the poses. Vision runs only
        (the motion-capture comparison keeps its own sensing).
    """

    gyro: bool = False


@dataclass(frozen=True)
class SensingProfile:
    """``[sensing]``: one camera system, from photons to the Teensy's filter.

    ``render_sensor`` holds overrides of ``[render.sensor]`` keys (validated by the
    command layer, :func:`render_sensor_overrides`); ``pose`` overrides of the module
    config's ``[pose]`` keys for central processing (``processing = "host"``; the
    measurement model of that path, e.g. ``corner_covariance = "fit"``: validated
    against ``tpods_vision.vision.pose.PoseConfig`` by :func:`pose_overrides`).
    """

    profile: str = "ideal"
    description: str = ""
    sensor: SensorSpec = field(default_factory=SensorSpec)
    optics: OpticsConfig = field(default_factory=OpticsConfig)
    render_sensor: dict[str, Any] = field(default_factory=dict)
    camera: OnCameraConfig = field(default_factory=OnCameraConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    imu: ImuFeed = field(default_factory=ImuFeed)
    pose: dict[str, Any] = field(default_factory=dict)

    @property
    def ideal(self) -> bool:
        """Whether every camera effect is neutral (the original vision path: ``imu``
        and the ``pose`` overrides are applied by the closed loop's assembly on it)."""
        return (self.camera.processing == "host" and self.link.model == "fixed"
                and not self.optics.active and not self.render_sensor
                and self.sensor == SensorSpec())

    @property
    def on_camera(self) -> bool:
        return self.camera.processing == "camera"

    def message_bytes(self, n_tags: int) -> int:
        """Payload bytes of one message with ``n_tags`` tags (``messages``)."""
        from tpods_vision.vision.sensing.messages import payload_size

        return payload_size(self.camera.message, n_tags)

    def wire_bytes(self, n_tags: int) -> int:
        """Bytes on the wire for one message (framing and acks included)."""
        n = self.message_bytes(n_tags)
        if self.link.transport == "call":
            return rpc.call_wire_bytes(0, n)
        return rpc.stream_wire_bytes(n)

    def transfer_s(self, n_tags: int) -> float:
        """Wire time of one message at the configured baud [s]."""
        return rpc.wire_time_s(self.wire_bytes(n_tags), self.link.baud)


def _validate(p: SensingProfile, source: str) -> None:
    if not p.profile:
        raise ConfigError(source, "sensing.profile", "a profile name", p.profile)
    if p.pose:
        from tpods_vision.vision.pose import PoseConfig

        from_dict(PoseConfig, p.pose, source=source, prefix="sensing.pose")
    if p.sensor.max_pixels > 0:
        w, h = p.sensor.image_size
        if w * h > p.sensor.max_pixels:
            key = "sensing.sensor.window" if p.sensor.window[0] else "sensing.sensor.resolution"
            raise ConfigError(source, key, f"an on-camera image of at most "
                              f"sensing.sensor.max_pixels = {p.sensor.max_pixels} pixels",
                              f"{w} x {h} = {w * h}")
    if p.link.model == "uart":
        period = 1.0 / p.camera.output_rate_hz
        need = p.transfer_s(p.camera.max_tags)
        if need >= period:
            raise ConfigError(source, "sensing.link.baud",
                              f"a rate that sends one {p.camera.max_tags}-tag message "
                              f"({p.wire_bytes(p.camera.max_tags)} B) within a frame period "
                              f"of {1e3 * period:.1f} ms (needs > "
                              f"{p.wire_bytes(p.camera.max_tags) * 10 / period:.0f})",
                              p.link.baud)
        if p.link.transport == "call" and p.link.poll_hz < p.camera.output_rate_hz:
            raise ConfigError(source, "sensing.link.poll_hz",
                              f"at least sensing.camera.output_rate_hz "
                              f"({p.camera.output_rate_hz}): every result polled",
                              p.link.poll_hz)


def profile_from_dict(data: dict, source: str = "<sensing>") -> SensingProfile:
    """Validate a ``[sensing]`` table (the file's top-level ``sensing`` table)."""
    prof = from_dict(SensingProfile, data, source=source, prefix="sensing")
    _validate(prof, source)
    return prof


def shipped_profile_path(name: str) -> Path:
    """``configs/sensing/<name>.toml``."""
    from tpods_vision.resources import config_path

    p = config_path("sensing", f"{name}.toml")
    if not p.is_file():
        raise ValueError(f"no shipped sensing profile {name!r}; available: {list(PROFILES)}")
    return p


def load_profile(name_or_path: str | Path | None) -> SensingProfile:
    """A shipped profile by name, or a user TOML file with a ``[sensing]`` table.

    ``None`` gives the ideal profile. Errors name the file and the key.
    """
    if name_or_path is None:
        name_or_path = "ideal"
    s = str(name_or_path)
    path = Path(s) if (s.endswith(".toml") or Path(s).is_file()) else shipped_profile_path(s)
    data = read_toml(path)
    if "sensing" not in data or not isinstance(data["sensing"], dict):
        raise ConfigError(str(path), "sensing", "a [sensing] table")
    extra = sorted(set(data) - {"sensing"})
    if extra:
        raise ConfigError(str(path), extra[0], "only the [sensing] table", "unknown key")
    return profile_from_dict(data["sensing"], source=str(path))


def render_sensor_overrides(profile: SensingProfile, base, source: str = "<sensing>"):
    """``base`` (a ``rendering.imaging.SensorConfig``) with the profile's overrides.

    The profile's ``sensor.exposure_s`` sets the exposure when processing is on the
    camera. Called by the command layer, which owns the renderer's types.
    """
    from dataclasses import replace

    if not is_dataclass(base):
        raise TypeError("base must be a SensorConfig dataclass")
    out = from_dict(type(base), profile.render_sensor, source=source,
                    prefix="sensing.render_sensor", base=base)
    if profile.on_camera and "exposure_s" not in profile.render_sensor:
        out = replace(out, exposure_s=profile.sensor.exposure_s)
    return out


def pose_overrides(profile: SensingProfile, base, source: str = "<sensing>"):
    """``base`` (a ``PoseConfig``) with the profile's ``[sensing.pose]`` overrides
    (errors name the file and ``sensing.pose.<key>``)."""
    if not is_dataclass(base):
        raise TypeError("base must be a PoseConfig dataclass")
    if not profile.pose:
        return base
    return from_dict(type(base), profile.pose, source=source, prefix="sensing.pose",
                     base=base)
