"""Corner-projection sensing: tag corners through the camera model, no images.

The fast path for swarm-size studies (as PhotonVision's simulator does it): every tag
corner is projected through the camera model (:class:`~tpods_vision.vision.camera.
CameraIntrinsics`: pinhole plus OpenCV's distortion, ``cv2.projectPoints``), a tag is
"detected" where the renderer's ground truth would call it visible, its corners get the
sensing profile's noise and (on-camera profiles) the firmware's integer rounding, and
the result goes through the *same* pose stage as the rendered path: the central
:class:`~tpods_vision.vision.pose.PoseEstimator` (host processing, the scenario's fixed
latency) or the camera message bytes, the UART link's clocks / latency / losses
(:class:`~tpods_vision.vision.sensing.link.LinkSimulator`) and the Teensy's PnP
(:class:`~tpods_vision.vision.sensing.onboard.TeensyReader`).

Per camera and tag (:class:`CornerProjector`, all cameras of all modules in one
vectorised pass):

* in view: all four corners in front of the camera (z > ``near_m``), inside the region
  where the distortion polynomial is monotonic (so it is the lens's image of the
  point), and their distorted projections inside the image (pixel edges -0.5 ..
  W - 0.5, OpenCV pixel centres at integers);
* facing: the tag normal points towards the camera centre (a tag on the far side of
  its own cube is hidden by that cube: a convex cube hides exactly its faces turned
  away);
* not occluded: none of a 3 x 3 grid of points on the tag's black square is hidden
  from the camera centre by another module's cube (exact slab ray casting against the
  boxes, every segment against every box in one array operation; the observer's own
  cube is skipped: its cameras sit on it looking away; the tag's own cube counts,
  with the end-point tolerance so that a point on its surface is not blocked by it);
* detectable: shortest side at least ``min_side_px`` (the detector's
  ``min_side_px``) and viewing angle at most ``max_view_angle_deg``.

These are the same rules as the renderer's ground truth (``rendering/visibility.py``,
which this core module does not import; the tests compare the two).

Noise (:class:`ProjectionConfig`): each corner coordinate gets independent Gaussian
noise of ``corner_sigma_px``; unset, the profile's figure: on-camera,
:data:`ONBOARD_CORNER_SIGMA_PX` (then the firmware rounding of the message, exactly as
:func:`~tpods_vision.vision.sensing.camera.quantize_corners`); host ("ideal"),
:data:`IDEAL_CORNER_SIGMA_PX`. Both figures are fitted to the rendered path on one
scenario (``sine``; see their comments), so the validation test on that scenario checks
the detection model, geometry and rounding, and the noise level only as a fit.
Randomness: one generator per camera and capture, ``SeedSequence(seed, spawn_key=
(KEY, camera index, capture))``: the same seed gives the same bits whatever the number
of modules processed together or the order of calls.

Rolling shutter (on-camera profiles that enable it): each corner at its own row's
capture time, as the renderer's ground truth (``ProjectionConfig.rolling_shutter``).
Not modelled: motion blur, false detections, the detector's decoding failures at
grazing angles beyond ``max_view_angle_deg``, lens PSF.

Agreement with the rendered path (single-tag pose errors, projection / rendered, median
and 95th percentile of position, then of yaw; states of mocap-flown runs;
``tests/test_projection_render.py``, slow): ideal on ``sine`` (where its noise level was
fitted) 0.94 / 1.01, 0.94 / 1.08; openmv-h7 (240 x 240 window of QVGA; its noise level
was fitted at QQVGA) on ``sine`` 0.97 / 0.93, 0.98 / 0.99, ``rendezvous`` 0.88 / 0.96,
0.93 / 1.01, ``controlled-sine`` 0.98 / 1.00, 1.08 / 1.06. Not within 15 %: ideal on
``controlled-sine`` 0.64 / 0.73, 0.51 / 0.69, where the rendered corners themselves are
worse than on ``sine`` at the same range (0.071 vs 0.026 px RMS; in that run's second half
the target is off to the side and seen obliquely): the rendered whole-tag fit's corner
error depends on the view and the scene behind the tag, which i.i.d. corner noise of one
level does not represent.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from tpods_vision.closedloop.vision import VisionInfo
from tpods_vision.config import bounds
from tpods_vision.geometry import invert, planar_transform
from tpods_vision.vision.camera import RESOLUTIONS, CameraIntrinsics
from tpods_vision.vision.measurement import PoseMeasurement
from tpods_vision.vision.pnp import PnpConfig, TagObservation
from tpods_vision.vision.pnp_batch import solve_single_batch
from tpods_vision.vision.pose import PoseEstimator
from tpods_vision.vision.rig import (
    SIDE_FACES,
    RigConfig,
    TagSpec,
    camera_extrinsics,
    module_tags,
    perturbed_extrinsics,
    tag_corners_g,
)
from tpods_vision.vision.sensing import messages
from tpods_vision.vision.sensing.camera import (
    APRILTAG_SHIFT_PX,
    firmware_intrinsics,
    firmware_pose,
    onboard_intrinsics,
    quantize_corners,
)
from tpods_vision.vision.sensing.link import LinkSimulator
from tpods_vision.vision.sensing.onboard import TeensyCamera, TeensyReader
from tpods_vision.vision.sensing.profile import SensingProfile

#: Per-axis corner noise [px] of the host ("ideal") path: the figure at which the
#: projection path's single-tag pose errors match the rendered QVGA whole-tag-fit
#: path's on the ``sine`` scenario (sweep 0.013 / 0.0177 px: median and 95th
#: percentile ratios projection / rendered 0.84-0.96 and 1.15-1.32; 0.0145 px is
#: 0.021 px RMS 2-D, the README's "~0.02 px" of the whole-tag fit).
IDEAL_CORNER_SIGMA_PX = 0.0145
#: Per-axis corner noise [px] before the firmware's rounding (on-camera profiles):
#: the figure at which the projection path's single-tag pose errors match the rendered
#: QQVGA path's on the ``sine`` scenario (sweep 0 / 0.05 / 0.07 / 0.1 px: pose-error
#: median and 95th percentile ratios projection / rendered 0.77-0.93, 0.78-0.98,
#: 0.89-1.04, 1.07-1.45). The profile's ``detector_sigma_px`` (0.1, an assumption)
#: stays what the Teensy's PnP assumes; the rendered corners' error is partly a shift
#: common to a tag's four corners, which moves a pose less than independent noise.
ONBOARD_CORNER_SIGMA_PX = 0.07
#: seed-sequence spawn key (first element) of the projection noise (the renderer's
#: keys are 1..3, the link's 7)
KEY_NOISE = 11
#: mounting-error spawn key: the renderer's (``Renderer.cameras``), so that the same
#: scene seed gives the same true camera poses on both paths
KEY_MOUNT = 1


@dataclass(frozen=True)
class ProjectionConfig:
    """``[projection]``: the corner-projection sensor's own settings.

    Attributes
    ----------
    corner_sigma_px : float or None
        Per-axis Gaussian corner noise [px] before any rounding; None: the profile's
        (module docstring). 0 switches the noise off.
    min_side_px : float
        Tags whose shortest side is shorter are not detected [px]. 9 px: measured on
        the rendered path (AprilTag on rendered QVGA and QQVGA frames, 56 mm tags at
        0.3-0.9 m, yaw +-40 deg: every tag with a side >= 12 px was detected, none
        under 8 px, about half of those at 8-10 px; tests/test_projection_render.py
        checks the detection counts of both paths agree).
    max_view_angle_deg : float
        Tags seen more obliquely (angle between tag normal and line of sight) are not
        detected [deg]; 90: facing is the only limit. 70: measured as above (no
        rendered detection beyond 73 deg, few beyond 60 deg at QQVGA).
    near_m : float
        Near plane [m] (the renderer's ``near_m``).
    rounding : bool
        On-camera integer-corner messages: the firmware's rounding (false: switched off
        alone, float corners in the same message layout).
    occlusion : bool
        Occlusion by other modules' cubes (false: switched off alone).
    rolling_shutter : bool
        The profile's rolling shutter (``[sensing.optics.rolling_shutter]``, when
        enabled there): each corner at its own row's capture time, found as the
        renderer finds it (fixed point ``tau <- row_offsets_s(v(tau))``), modules moving
        at their constant body velocities over ``tau`` (exact SE(2) motion); the
        detection flags stay those of the frame time. False: switched off alone.
    batched_pnp : bool
        The swarm sensor (:class:`ProjectionSwarmSensor`) solves its single-tag targets
        together (:func:`tpods_vision.vision.pnp_batch.solve_single_batch`: the same
        solve, batched; tested against ``solve_single``); false: the pose stage's
        ``solve`` one target at a time.
    compiled_pnp : bool
        The batched solve's Levenberg-Marquardt compiled per candidate
        (``solve_single_batch(compiled=True)``: the same steps, equal to rounding; tested
        in tests/test_pnp_batch_compiled.py); false: numpy over all candidates.
    lm_loops : bool
        The swarm sensor's array path runs the compiled LM without BLAS calls
        (``pnp_batch._lm_compiled(loops=True)``: the same steps, ~2.8x faster, equal to
        the BLAS kernel to rounding, ~3e-14 in the pose; runs differ from
        ``lm_loops = false`` at rounding level, compared over seeds in
        bench/scaling.py ``--lm-seeds``); false: the BLAS kernel (the bits of
        ``solve_single_batch(compiled=True)``).
    compiled_ekf : bool
        The swarm runner's batched filter predicts with its compiled kernel
        (``BatchRelativeEKF(compiled=True)``, ``estimation._batch_kernels``: the same
        sub-steps, products as loops, equal to the numpy prediction to rounding; runs
        differ at rounding level, compared over seeds in bench/scaling.py
        ``--lm-seeds``); false: numpy.
    compiled_projection : bool
        The swarm sensor's projector (:func:`build_projection_swarm`) runs its
        geometric tests (facing, in front, inside the monotonic radius) and transforms
        compiled (``_projection_kernels.candidate_pairs``, products as loops: corners
        equal to the numpy ones to rounding); false: numpy. The two-module sensors
        always use numpy (their bits).
    compiled_occlusion : bool
        The occlusion ray casts compiled (:func:`segments_blocked_compiled`, the same
        booleans); false: :func:`segments_blocked_batch` in numpy.
    """

    corner_sigma_px: float | None = field(default=None, metadata=bounds(0.0, 100.0))
    min_side_px: float = field(default=10.0, metadata=bounds(0.0, 1000.0))
    max_view_angle_deg: float = field(default=70.0, metadata=bounds(0.0, 90.0))
    near_m: float = field(default=0.01, metadata=bounds(0.0, 10.0, lo_open=True))
    rounding: bool = True
    occlusion: bool = True
    rolling_shutter: bool = True
    batched_pnp: bool = True
    compiled_pnp: bool = True
    lm_loops: bool = True
    compiled_ekf: bool = True
    compiled_projection: bool = True
    compiled_occlusion: bool = True

    def __post_init__(self) -> None:
        for k in ("corner_sigma_px", "min_side_px", "max_view_angle_deg", "near_m"):
            v = getattr(self, k)
            if v is not None and not math.isfinite(float(v)):
                raise ValueError(f"{k} must be finite, got {v!r}")

    def sigma_for(self, profile: SensingProfile | None) -> float:
        """The corner noise [px] this config gives under ``profile``."""
        if self.corner_sigma_px is not None:
            return float(self.corner_sigma_px)
        if profile is not None and profile.on_camera:
            return ONBOARD_CORNER_SIGMA_PX
        return IDEAL_CORNER_SIGMA_PX


def load_projection_config(path=None) -> ProjectionConfig:
    """``[projection]`` of a TOML file (defaults for missing keys; None: all defaults);
    a bad key or value is a ``ConfigError`` naming the file and the dotted key."""
    from tpods_vision.config import load

    return load(ProjectionConfig, path, section="projection")


@dataclass(frozen=True)
class RigCamera:
    """One camera of a module: name ``m{k}/{face}``, true and nominal ``T_b_c``."""

    name: str
    module: int
    face: str
    T_b_c: np.ndarray
    T_b_c_nominal: np.ndarray


def rig_cameras(n_modules: int, rig: RigConfig | None = None, edge_m: float = 0.10,
                seed: int = 0) -> list[RigCamera]:
    """The cameras of modules 0..n-1, module-major, faces in ``SIDE_FACES`` order, with
    the mounting errors the renderer draws for the same scene seed
    (``SeedSequence(seed, spawn_key=(1, k, j))``, as ``Renderer.cameras``)."""
    rig = rig or RigConfig()
    out = []
    for k in range(int(n_modules)):
        for j, face in enumerate(SIDE_FACES):
            T_nom = camera_extrinsics(face, rig, edge_m)
            T_true = T_nom
            if rig.mount_error_deg > 0 or rig.mount_error_mm > 0:
                rng = np.random.default_rng(
                    np.random.SeedSequence(seed, spawn_key=(KEY_MOUNT, k, j)))
                T_true = perturbed_extrinsics(T_nom, rig, rng)
            out.append(RigCamera(f"m{k}/{face}", k, face, T_true, T_nom))
    return out


def module_poses(states: np.ndarray, edge_m: float) -> np.ndarray:
    """T_w_b (N, 4, 4) of modules resting on the table (body origin at z = L / 2)."""
    s = np.asarray(states, dtype=np.float64).reshape(-1, 6)
    return np.array([planar_transform(x[0], x[1], x[2], z=edge_m / 2.0) for x in s]) \
        if len(s) else np.zeros((0, 4, 4))


def planar_poses(states: np.ndarray, tau: np.ndarray, edge_m: float) -> np.ndarray:
    """T_w_b (R, K, 4, 4) of modules with states (R, 6) after offsets tau (R, K) [s] at
    constant body velocities: the exact SE(2) motion ``(x, y) += R(psi) [[a, -b], [b, a]]
    (u, v) tau``, ``a = sin(r tau) / (r tau)``, ``b = (1 - cos(r tau)) / (r tau)``,
    ``psi += r tau``."""
    x, y, psi, u, v, r = (states[:, i:i + 1] for i in range(6))
    th = r * tau
    small = np.abs(th) < 1e-9
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, th / 2.0, (1.0 - np.cos(ths)) / ths)
    du, dv = (a * u - b * v) * tau, (b * u + a * v) * tau
    c, s = np.cos(psi), np.sin(psi)
    px, py, pp = x + c * du - s * dv, y + s * du + c * dv, psi + th
    T = np.zeros(tau.shape + (4, 4))
    cp, sp = np.cos(pp), np.sin(pp)
    T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = cp, -sp, sp, cp
    T[..., 2, 2] = T[..., 3, 3] = 1.0
    T[..., 0, 3], T[..., 1, 3], T[..., 2, 3] = px, py, edge_m / 2.0
    return T


def monotonic_radius(dist: Sequence[float]) -> float:
    """Largest normalised radius up to which OpenCV's radial distortion
    ``r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` is increasing (inf if it always is): the first
    positive root of its derivative ``1 + 3 k1 r^2 + 5 k2 r^4 + 7 k3 r^6``."""
    k1, k2, _, _, k3 = (float(v) for v in dist)
    roots = np.roots([7 * k3, 5 * k2, 3 * k1, 1.0]) if k3 else \
        (np.roots([5 * k2, 3 * k1, 1.0]) if k2 else (np.roots([3 * k1, 1.0]) if k1 else []))
    q = [float(r.real) for r in np.atleast_1d(roots)
         if abs(r.imag) < 1e-12 and r.real > 0]               # roots in q = r^2
    return math.sqrt(min(q)) if q else math.inf


def segments_blocked_batch(origins_w: np.ndarray, points_w: np.ndarray,
                           boxes_T_b_w: np.ndarray, box_ok: np.ndarray, half: float,
                           eps: float = 1e-6) -> np.ndarray:
    """Whether each segment origin -> point crosses any allowed box (slab method).

    Parameters
    ----------
    origins_w, points_w : (S, 3) segment ends in the world [m].
    boxes_T_b_w : (M, 4, 4) world -> box frame of each cube (centred, axis-aligned in
        its own frame, half edge ``half``).
    box_ok : (S, M) bool, which boxes may block which segment.
    eps : float
        Relative end tolerance (a point on a box surface is not blocked by that box).

    Returns
    -------
    (S,) bool
    """
    S, M = len(points_w), len(boxes_T_b_w)
    out = np.zeros(S, dtype=bool)
    if S == 0 or M == 0:
        return out
    o_w = np.asarray(origins_w, dtype=np.float64)
    q_w = np.asarray(points_w, dtype=np.float64)
    # broad phase: a box can block a segment only if the segment passes within the box's
    # circumscribed sphere (radius sqrt(3) half) of its centre
    centres = invert(boxes_T_b_w)[:, :3, 3]                        # (M, 3)
    d_w = q_w - o_w
    dd = np.maximum(np.einsum("si,si->s", d_w, d_w), 1e-300)
    w = centres[None, :, :] - o_w[:, None, :]                       # (S, M, 3)
    tt = np.clip((w @ d_w[:, :, None])[:, :, 0] / dd[:, None], 0.0, 1.0)
    gap = w - tt[:, :, None] * d_w[:, None, :]
    near = np.einsum("smi,smi->sm", gap, gap) <= 3.0 * half * half * (1.0 + 1e-9)
    si, mi = np.nonzero(near & box_ok)
    if len(si) == 0:
        return out
    # narrow phase: the slab test in each candidate box's frame
    R, tb = boxes_T_b_w[mi, :3, :3], boxes_T_b_w[mi, :3, 3]
    o = (R @ o_w[si, :, None])[:, :, 0] + tb
    q = (R @ q_w[si, :, None])[:, :, 0] + tb
    d = q - o
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
    par = d == 0
    inside = np.abs(o) <= half
    tn = np.where(par, np.where(inside, -np.inf, np.inf), tn)
    tf = np.where(par, np.where(inside, np.inf, -np.inf), tf)
    t_in, t_out = tn.max(axis=1), tf.min(axis=1)
    hit = (t_in <= t_out) & (t_out > eps) & (t_in < 1.0 - eps)
    out[si[hit]] = True
    return out


def segments_blocked_compiled(origins_w: np.ndarray, points_w: np.ndarray,
                              boxes_T_b_w: np.ndarray, box_ok: np.ndarray, half: float,
                              eps: float = 1e-6) -> np.ndarray:
    """:func:`segments_blocked_batch` compiled (``_projection_kernels``: the same broad
    phase and slab test per segment and box, the first blocking box ends a segment;
    tested to give the same booleans)."""
    from tpods_vision.vision.sensing._projection_kernels import segments_blocked

    o_w = np.ascontiguousarray(origins_w, dtype=np.float64).reshape(-1, 3)
    q_w = np.ascontiguousarray(points_w, dtype=np.float64).reshape(-1, 3)
    T = np.ascontiguousarray(boxes_T_b_w, dtype=np.float64).reshape(-1, 4, 4)
    out = np.zeros(len(q_w), dtype=bool)
    if len(q_w) == 0 or len(T) == 0:
        return out
    centres = np.ascontiguousarray(invert(T)[:, :3, 3])
    segments_blocked(o_w, q_w, T, centres, np.ascontiguousarray(box_ok, dtype=np.bool_),
                     float(half), float(eps), out)
    return out


@dataclass(frozen=True)
class ProjectedTags:
    """Tags in view of a set of cameras at one instant (one row per camera-tag pair).

    Attributes
    ----------
    camera : (R,) int, index into the projector's cameras.
    tag : (R,) int, index into the projector's tags (module-major).
    corners_px : (R, 4, 2) true distorted corners [px], ArUco order, OpenCV centres.
    detected : (R,) bool, in view, facing, not occluded and detectable.
    occluded : (R,) bool.
    distance_m, view_angle_deg : (R,) float.
    """

    camera: np.ndarray
    tag: np.ndarray
    corners_px: np.ndarray
    detected: np.ndarray
    occluded: np.ndarray
    distance_m: np.ndarray
    view_angle_deg: np.ndarray


class CornerProjector:
    """Projects every tag of every module into a set of cameras, in one pass.

    Parameters
    ----------
    n_modules : int
    intrinsics : CameraIntrinsics
        The true camera model of the processed image (every camera).
    rig : RigConfig, optional
    edge_m : float
        Cube edge [m].
    seed : int
        Scene seed (mounting errors, as the renderer's).
    cfg : ProjectionConfig, optional
    compiled : bool
        The geometric tests compiled (:meth:`_pairs_compiled`, equal to numpy to
        rounding; the swarm sensor's, ``ProjectionConfig.compiled_projection``); false:
        numpy (the two-module sensors keep their bits).
    """

    def __init__(self, n_modules: int, intrinsics: CameraIntrinsics,
                 rig: RigConfig | None = None, edge_m: float = 0.10, seed: int = 0,
                 cfg: ProjectionConfig | None = None, rolling_shutter=None,
                 frame_height: int | None = None, row_offset: int = 0,
                 compiled: bool = False):
        self.cfg = cfg or ProjectionConfig()
        #: RollingShutterConfig (enabled) or None; rows of the full sensor-mode frame
        #: (``frame_height``; the processed window starts at ``row_offset``)
        self.rolling_shutter = rolling_shutter if rolling_shutter is not None \
            and rolling_shutter.enabled and self.cfg.rolling_shutter else None
        self.frame_height = int(frame_height or intrinsics.height)
        self.row_offset = int(row_offset)
        self.n = int(n_modules)
        self.intrinsics = intrinsics
        self.edge_m = float(edge_m)
        self.cameras = rig_cameras(self.n, rig, edge_m, seed)
        self.camera_index = {c.name: i for i, c in enumerate(self.cameras)}
        self.tags: list[TagSpec] = [s for k in range(self.n)
                                    for s in module_tags(k, rig, edge_m)]
        self.tag_module = np.array([k for k in range(self.n)
                                    for _ in module_tags(k, rig, edge_m)], dtype=np.intp)
        self.cam_module = np.array([c.module for c in self.cameras], dtype=np.intp)
        self._T_b_g = np.array([s.T_b_g for s in self.tags])
        self._corners_g = np.array([np.c_[tag_corners_g(s.edge_m), np.ones(4)]
                                    for s in self.tags])                      # (T, 4, 4)
        g = np.array([-0.5, 0.0, 0.5])
        xx, yy = np.meshgrid(g, g)
        grid = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(9), np.ones(9)])
        self._samples_g = np.array([grid * np.array([s.edge_m, s.edge_m, 1.0, 1.0])
                                    for s in self.tags])                      # (T, 9, 4)
        self._T_b_c = np.array([c.T_b_c for c in self.cameras])
        #: per camera its nominal T_b_c (the pose stage's), per tag its T_b_g and edge
        self.T_b_c_nominal = np.array([c.T_b_c_nominal for c in self.cameras])
        self.T_b_g = self._T_b_g
        self.tag_edge = np.array([s.edge_m for s in self.tags], dtype=np.float64)
        self.r_max = monotonic_radius(intrinsics.dist)
        self._T_b_c = np.ascontiguousarray(self._T_b_c)
        self._T_b_g = np.ascontiguousarray(self._T_b_g)
        K = intrinsics.K
        self._Kc = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dtype=np.float64)
        self._D5 = np.zeros(5)
        d = np.asarray(intrinsics.D, dtype=np.float64).reshape(-1)
        self._D5[:min(5, d.size)] = d[:5]
        self._project_unit_depth(np.zeros((1, 2)))                 # numba's one-time load
        self.compiled = bool(compiled)
        if self.compiled:                                          # numba's one-time load
            self._pairs_compiled(module_poses(np.zeros((self.n, 6)), self.edge_m),
                                 np.zeros(0, dtype=np.intp), 0.0)
        if self.cfg.occlusion and self.cfg.compiled_occlusion:     # numba's one-time load
            segments_blocked_compiled(np.zeros((1, 3)), np.ones((1, 3)),
                                      np.eye(4)[None], np.ones((1, 1), dtype=bool), 0.05)

    def project(self, states: np.ndarray, cameras: Sequence[int] | None = None
                ) -> ProjectedTags:
        """Tags of the other modules in view of ``cameras`` (indices; None: all) with
        the true module states (N, 6)."""
        cfg, intr = self.cfg, self.intrinsics
        T_w_b = module_poses(states, self.edge_m)
        cams = np.arange(len(self.cameras)) if cameras is None else \
            np.asarray(cameras, dtype=np.intp).reshape(-1)
        T_w_g = T_w_b[self.tag_module] @ self._T_b_g                 # (T, 4, 4)
        T_w_c = T_w_b[self.cam_module[cams]] @ self._T_b_c[cams]     # (C, 4, 4)
        cos_min = max(0.0, math.cos(math.radians(cfg.max_view_angle_deg)) - 1e-15)
        if self.compiled:
            ci, ti, dist, cosang, xy = self._pairs_compiled(T_w_b, cams, cos_min)
            in_cover = np.ones(len(ci), dtype=bool)
        else:
            ci, ti, dist, cosang, xy, in_cover = self._pairs(T_w_g, T_w_c, cams, cos_min)
        n = len(ci)
        uv = self._project_unit_depth(xy.reshape(-1, 2)).reshape(n, 4, 2) if n \
            else np.zeros((0, 4, 2))
        in_px = np.all((uv[..., 0] >= -0.5) & (uv[..., 0] <= intr.width - 0.5)
                       & (uv[..., 1] >= -0.5) & (uv[..., 1] <= intr.height - 0.5), axis=1)
        side = np.linalg.norm(uv - np.roll(uv, -1, axis=1), axis=2).min(axis=1) \
            if n else np.zeros(0)
        ok = in_cover & in_px
        ci, ti, dist, cosang, uv, side = (a[ok] for a in (ci, ti, dist, cosang, uv, side))
        if self.rolling_shutter is not None and len(ci):
            uv = self._rolling_shutter(np.asarray(states, dtype=np.float64).reshape(-1, 6),
                                       cams[ci], ti, uv)
        occluded = np.zeros(len(ci), dtype=bool)
        if cfg.occlusion and len(ci) and self.n > 1:
            samples_w = self._samples_g[ti] @ np.swapaxes(T_w_g[ti, :3, :], 1, 2)
            origins = np.repeat(T_w_c[ci, :3, 3], 9, axis=0)
            # boxes: every module but the observer (whose cameras look away from it)
            box_ok = np.repeat(self.cam_module[cams][ci][:, None]
                               != np.arange(self.n)[None, :], 9, axis=0)
            cast = segments_blocked_compiled if cfg.compiled_occlusion \
                else segments_blocked_batch
            blocked = cast(origins, samples_w.reshape(-1, 3), invert(T_w_b), box_ok,
                           self.edge_m / 2.0)
            occluded = blocked.reshape(-1, 9).any(axis=1)
        detected = ~occluded & (side >= cfg.min_side_px)
        angle = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
        return ProjectedTags(camera=cams[ci], tag=ti, corners_px=uv, detected=detected,
                             occluded=occluded, distance_m=dist, view_angle_deg=angle)

    def _project_unit_depth(self, xy: np.ndarray) -> np.ndarray:
        """Pixels (M, 2) of the normalised points (x, y, 1): ``intrinsics.project``'s
        ``cv2.projectPoints`` written out (``_projection_kernels.project_unit_depth``,
        OpenCV's bits; tests/test_projection_compiled.py)."""
        from tpods_vision.vision.sensing._projection_kernels import project_unit_depth

        out = np.empty((len(xy), 2))
        project_unit_depth(np.ascontiguousarray(xy, dtype=np.float64), self._Kc, self._D5,
                           out)
        return out

    def _pairs(self, T_w_g: np.ndarray, T_w_c: np.ndarray, cams: np.ndarray,
               cos_min: float):
        """Every (camera position in ``cams``, tag of another module) pair facing the
        camera (cosine > ``cos_min``) with its four corners in front: (ci, ti, distance,
        cosine, normalised corners xy (R, 4, 2), inside the monotonic radius (R,))."""
        cfg = self.cfg
        T_c_w = invert(T_w_c)
        # every (camera, tag of another module) pair: cheap tests first
        ci, ti = np.nonzero(self.cam_module[cams][:, None] != self.tag_module[None, :])
        cam_w = T_w_c[ci, :3, 3]
        centre_w = T_w_g[ti, :3, 3]
        los = cam_w - centre_w
        dist = np.linalg.norm(los, axis=1)
        cosang = np.einsum("ni,ni->n", T_w_g[ti, :3, 2], los) / np.maximum(dist, 1e-300)
        keep = cosang > cos_min
        ci, ti, dist, cosang = ci[keep], ti[keep], dist[keep], cosang[keep]
        T_c_g = T_c_w[ci] @ T_w_g[ti]                                 # (R, 4, 4)
        p_c = self._corners_g[ti] @ np.swapaxes(T_c_g[:, :3, :], 1, 2)        # (R, 4, 3)
        z = p_c[..., 2]
        front = np.all(z > cfg.near_m, axis=1)
        ci, ti, dist, cosang, p_c = ci[front], ti[front], dist[front], cosang[front], \
            p_c[front]
        xy = p_c[..., :2] / p_c[..., 2:3]
        in_cover = np.all(np.hypot(xy[..., 0], xy[..., 1]) < self.r_max, axis=1)
        return ci, ti, dist, cosang, xy, in_cover

    def _pairs_compiled(self, T_w_b: np.ndarray, cams: np.ndarray, cos_min: float):
        """:meth:`_pairs` compiled (``_projection_kernels.candidate_pairs``, the pairs
        inside the monotonic radius only): the same tests, products as loops (equal to
        numpy to rounding)."""
        from tpods_vision.vision.sensing._projection_kernels import candidate_pairs

        cap = len(cams) * len(self.tags)
        ci, ti = np.empty(cap, dtype=np.intp), np.empty(cap, dtype=np.intp)
        dist, cosang, xy = np.empty(cap), np.empty(cap), np.empty((cap, 4, 2))
        m = candidate_pairs(np.ascontiguousarray(T_w_b), np.ascontiguousarray(cams, np.intp),
                            self.cam_module, self._T_b_c, self.tag_module, self._T_b_g,
                            self._corners_g, float(cos_min), float(self.cfg.near_m),
                            float(self.r_max), ci, ti, dist, cosang, xy)
        return ci[:m], ti[:m], dist[:m], cosang[:m], xy[:m]

    def _rolling_shutter(self, states: np.ndarray, cam: np.ndarray, tag: np.ndarray,
                         uv: np.ndarray) -> np.ndarray:
        """Corners (R, 4, 2) at their rows' capture times (see ``ProjectionConfig``)."""
        rs, H = self.rolling_shutter, self.frame_height
        so = states[self.cam_module[cam]]                       # (R, 6) observers
        st = states[self.tag_module[tag]]                       # (R, 6) tag modules
        corners = self._corners_g[tag]                          # (R, 4, 4)
        T_b_c, T_b_g = self._T_b_c[cam], self._T_b_g[tag]
        out = uv.copy()
        for _ in range(50):
            tau = rs.row_offsets_s(out[..., 1] + self.row_offset, H)     # (R, 4)
            T_wo = planar_poses(so, tau, self.edge_m) @ T_b_c[:, None]   # (R, 4, 4, 4)
            T_wt = planar_poses(st, tau, self.edge_m) @ T_b_g[:, None]
            p_c = (invert(T_wo) @ T_wt @ corners[..., None])[..., :3, 0]  # (R, 4, 3)
            z = np.maximum(p_c[..., 2:3], self.cfg.near_m)
            xy = (p_c[..., :2] / z).reshape(-1, 2)
            new = self.intrinsics.project(np.column_stack([xy, np.ones(len(xy))])) \
                .reshape(out.shape)
            done = np.max(np.abs(rs.row_offsets_s(new[..., 1] + self.row_offset, H)
                                 - tau)) < 1e-12
            out = new
            if done:
                break
        return out

    def noise_rng(self, seed: int, camera: int, capture: int) -> np.random.Generator:
        """The generator of one camera's capture (module docstring)."""
        return np.random.default_rng(np.random.SeedSequence(
            seed, spawn_key=(KEY_NOISE, int(camera), int(capture))))


def _capture_key(t: float) -> int:
    """Capture index of a host-path frame: its time in microseconds (as the renderer's
    noise key)."""
    return int(round(float(t) * 1e6))


def noisy_corners(corners: np.ndarray, sigma_px: float, rng: np.random.Generator
                  ) -> np.ndarray:
    """``corners`` (K, 4, 2) plus independent N(0, sigma^2) per coordinate (the draws
    happen whatever sigma is: same stream for any setting)."""
    n = rng.standard_normal(np.shape(corners))
    return np.asarray(corners, dtype=np.float64) + sigma_px * n


def _corner_sq(noisy: np.ndarray, true: np.ndarray) -> list[float]:
    return [float(v) for v in np.sum((noisy - true) ** 2, axis=-1).reshape(-1)]


class ProjectionSensor:
    """Host-processing corner-projection sensor: ``(t, predicted) -> (measurements,
    VisionInfo)``, a drop-in for :class:`~tpods_vision.closedloop.vision.VisionSensor`
    (the scenario's fixed latency; the pose stage's PnP).

    Parameters
    ----------
    projector : CornerProjector
    truth_at : callable t -> states (N, 6)
        The loop's ground truth (``LoopState.truth_at``).
    estimator : PoseEstimator
        The pose stage (its ``solve``: the rendered path's PnP settings and solver).
    observer : int
    sigma_px : float
        Corner noise [px].
    seed : int
    intrinsics : CameraIntrinsics, optional
        The calibration the estimator uses (default: the projector's true one).
    """

    def __init__(self, projector: CornerProjector, truth_at, estimator: PoseEstimator,
                 observer: int, sigma_px: float, seed: int = 0,
                 intrinsics: CameraIntrinsics | None = None):
        self.projector = projector
        self.truth_at = truth_at
        self.estimator = estimator
        self.observer = int(observer)
        self.sigma_px = float(sigma_px)
        self.seed = seed
        self.intrinsics = intrinsics or projector.intrinsics
        self.cams = [i for i, c in enumerate(projector.cameras) if c.module == self.observer]
        self.keep_images = False

    def __call__(self, t: float, predicted: Mapping[int, np.ndarray] | None = None
                 ) -> tuple[list[PoseMeasurement], VisionInfo]:
        pr = self.projector
        t0 = time.perf_counter()
        pt = pr.project(self.truth_at(t), self.cams)
        t1 = time.perf_counter()
        obs: dict[int, list[TagObservation]] = {}
        dets: dict[str, int] = {pr.cameras[c].name: 0 for c in self.cams}
        corner_sq: list[float] = []
        key = _capture_key(t)
        for c in self.cams:
            rows = np.flatnonzero((pt.camera == c) & pt.detected)
            cam = pr.cameras[c]
            rng = pr.noise_rng(self.seed, c, key)
            noisy = noisy_corners(pt.corners_px[rows], self.sigma_px, rng)
            corner_sq.extend(_corner_sq(noisy, pt.corners_px[rows]))
            for r, z in zip(rows, noisy, strict=True):
                spec = pr.tags[pt.tag[r]]
                mod = int(pr.tag_module[pt.tag[r]])
                if spec.tag_id not in self.estimator.tag_map:
                    continue
                dets[cam.name] += 1
                obs.setdefault(mod, []).append(TagObservation(
                    spec.tag_id, cam.name, z, self.intrinsics, cam.T_b_c_nominal, spec.T_b_g,
                    spec.edge_m,
                    corner_cov=np.eye(8) * max(self.sigma_px, 1e-6) ** 2))
        t2 = time.perf_counter()
        meas = self.estimator.solve(obs, float(t))
        t3 = time.perf_counter()
        return meas, VisionInfo(render_s=t1 - t0, detect_s=t2 - t1, pnp_s=t3 - t2,
                                detections=dets, corner_sq=tuple(corner_sq))


class ProjectionOnCameraSensor:
    """On-camera corner-projection sensor: a drop-in for
    :class:`~tpods_vision.closedloop.sensing.OnCameraSensor` (each camera on its own
    clock, the firmware's message, the link, the Teensy's PnP), with ``due(t)``.

    Parameters
    ----------
    profile : SensingProfile
        An on-camera profile.
    projector : CornerProjector
        Built with the processed image's intrinsics (:func:`onboard_intrinsics`).
    truth_at : callable t -> states (N, 6)
    observer : int
    tag_map : mapping id -> (module, TagSpec)
    seed : numpy.random.SeedSequence or int
        Clocks and link (as ``OnCameraSensor``: the same seed gives the same clocks).
    dt : float
        The loop's fine step [s].
    pnp : PnpConfig, optional
    sigma_px : float
        Detector corner noise before rounding [px].
    noise_seed : int
        Seed of the corner noise.
    """

    def __init__(self, profile: SensingProfile, projector: CornerProjector, truth_at,
                 observer: int, tag_map, seed, dt: float, pnp: PnpConfig | None = None,
                 sigma_px: float | None = None, noise_seed: int = 0):
        self.profile = profile
        self.projector = projector
        self.truth_at = truth_at
        self.observer = int(observer)
        self.cams = [i for i, c in enumerate(projector.cameras) if c.module == self.observer]
        names = [projector.cameras[i].name for i in self.cams]
        self.link = LinkSimulator(profile, names, seed)
        self.reader = TeensyReader(profile, tag_map, observer, pnp)
        self.dt = float(dt)
        self.next_frame = {c: 0 for c in self.cams}
        self.sigma_px = projector.cfg.sigma_for(profile) if sigma_px is None \
            else float(sigma_px)
        self.noise_seed = noise_seed
        self.lost: dict[str, int] = {}
        self.keep_images = False

    def _step_of(self, c: int, k: int) -> int:
        name = self.projector.cameras[c].name
        return int(round(self.link.clocks[name].capture_time(k) / self.dt))

    def due(self, t: float) -> bool:
        """Whether some camera captures at the fine step of ``t``."""
        step = int(round(t / self.dt))
        return any(self._step_of(c, self.next_frame[c]) <= step for c in self.cams)

    def message(self, corners: np.ndarray, tag_ids: Sequence[int], seq: int, t_cam_us: int
                ) -> tuple[messages.CameraMessage, np.ndarray]:
        """The camera's message for detected corners (K, 4, 2) (project convention)
        and the corners the Teensy will read back (project convention), as
        :meth:`OnboardCamera.process` builds it."""
        p = self.profile
        order = np.argsort(np.asarray(tag_ids), kind="stable")[:p.camera.max_tags]
        kind = p.camera.message
        tags, read = [], []
        rounds = p.camera.rounds and self.projector.cfg.rounding
        for i in order:
            c = corners[i]
            tid = int(tag_ids[i])
            if kind == "pose":
                fx, fy, cx, cy = firmware_intrinsics(p, self.projector.intrinsics)
                tr, rot = firmware_pose(c, fx, fy, cx, cy)
                tags.append(messages.TagReport(tid, translation=tr, rotation=rot))
                read.append(c)
            else:
                m = quantize_corners(c) if rounds else np.asarray(c) + APRILTAG_SHIFT_PX
                tags.append(messages.TagReport(tid, corners=m))
                read.append(m - APRILTAG_SHIFT_PX)
        if kind == "corners-int" and not rounds:
            kind = "corners-subpix"                # float corners need the float layout
        return messages.CameraMessage(kind, seq, t_cam_us, tuple(tags)), \
            np.asarray(read).reshape(-1, 4, 2)

    def __call__(self, t: float, predicted: Mapping[int, np.ndarray] | None = None
                 ) -> tuple[list[PoseMeasurement], VisionInfo]:
        pr = self.projector
        step = int(round(t / self.dt))
        due = [c for c in self.cams if self._step_of(c, self.next_frame[c]) <= step]
        t0 = time.perf_counter()
        pt = pr.project(self.truth_at(t), due) if due else None
        t1 = time.perf_counter()
        meas: list[PoseMeasurement] = []
        arrivals: list[float] = []
        corner_sq: list[float] = []
        dets: dict[str, int] = {}
        det_s = pnp_s = 0.0
        for c in due:
            name = pr.cameras[c].name
            k = self.next_frame[c]
            while self._step_of(c, k + 1) <= step:      # frames the loop stepped over
                k += 1
            self.next_frame[c] = k + 1
            a = time.perf_counter()
            rows = np.flatnonzero((pt.camera == c) & pt.detected)
            ids = [pr.tags[pt.tag[r]].tag_id for r in rows]
            noisy = noisy_corners(pt.corners_px[rows], self.sigma_px,
                                  pr.noise_rng(self.noise_seed, c, k))
            clk = self.link.clocks[name]
            msg, read = self.message(noisy, ids, k, int(1e6 * clk.capture_time(k)))
            payload = messages.encode(msg)
            order = np.argsort(np.asarray(ids), kind="stable")[:self.profile.camera.max_tags]
            dets[name] = len(rows)
            if msg.message != "pose" and len(order):
                corner_sq.extend(_corner_sq(read, pt.corners_px[rows][order]))
            det_s += time.perf_counter() - a
            dl = self.link.deliver(name, k, len(msg.tags))
            if dl.t_arrival is None:
                self.lost[dl.lost] = self.lost.get(dl.lost, 0) + 1
                continue
            if not msg.tags:
                continue
            t_stamp = t + clk.offset_s
            a = time.perf_counter()
            cam = pr.cameras[c]
            obs, poses, _ = self.reader.observations(
                payload, TeensyCamera(name, pr.intrinsics, np.asarray(cam.T_b_c_nominal)))
            ms = self.reader.solve(obs, t_stamp) + [replace(p, t=t_stamp) for p in poses]
            pnp_s += time.perf_counter() - a
            meas.extend(ms)
            arrivals.extend([t + float(dl.latency_s)] * len(ms))
        return meas, VisionInfo(render_s=t1 - t0, detect_s=det_s, pnp_s=pnp_s,
                                detections=dets, arrivals=tuple(arrivals),
                                corner_sq=tuple(corner_sq))


def processed_intrinsics(profile: SensingProfile, full: CameraIntrinsics
                         ) -> CameraIntrinsics:
    """The camera model of the image the sensing path processes: the full-sensor
    calibration ``full`` at the profile's sensor mode and window (on-camera), or as it
    is (host)."""
    if profile.on_camera:
        w, h = RESOLUTIONS[profile.sensor.resolution]
        return onboard_intrinsics(profile, full.scaled(w, h)
                                  if (full.width, full.height) != (w, h) else full)
    return full


def build_projection_vision(sc, module_cfg_path: str | None = None,
                            cfg: ProjectionConfig | None = None):
    """The projection-path vision factory of a closed-loop scenario (``truth_at ->
    sensor``), the counterpart of ``closedloop.assemble.build_vision``: the same
    camera model, rig, pose stage and (on-camera) link seeds as the rendered path."""
    from tpods_vision.module_config import load_module_config, load_section
    from tpods_vision.vision.pose import PoseConfig, build_tag_map
    from tpods_vision.vision.sensing.profile import load_profile

    mcfg = load_module_config(module_cfg_path)
    pcfg = load_section(PoseConfig, "pose", module_cfg_path)
    profile = load_profile(sc.sensing.profile)
    cfg = cfg or ProjectionConfig()
    n = len(sc.modules)
    tag_map = build_tag_map(n, mcfg.rig, mcfg.module.edge_m)
    cam_cfg = replace(mcfg.camera, resolution=profile.sensor.resolution
                      if profile.on_camera else sc.sensing.resolution)
    intr = processed_intrinsics(profile, cam_cfg.intrinsics())
    _, h = RESOLUTIONS[profile.sensor.resolution] if profile.on_camera else (intr.width,
                                                                              intr.height)
    projector = CornerProjector(n, intr, mcfg.rig, mcfg.module.edge_m, sc.seed, cfg,
                                rolling_shutter=profile.optics.rolling_shutter, frame_height=h,
                                row_offset=(h - intr.height) // 2)
    sigma = cfg.sigma_for(profile)

    def factory(truth_at):
        if profile.on_camera:
            seed = np.random.SeedSequence(sc.seed, spawn_key=(7,))   # as the rendered path
            return ProjectionOnCameraSensor(profile, projector, truth_at, sc.chaser,
                                            tag_map, seed, mcfg.sim.dt_s, pnp=pcfg.pnp,
                                            sigma_px=sigma, noise_seed=sc.seed)
        return ProjectionSensor(projector, truth_at, PoseEstimator(pcfg, tag_map), sc.chaser,
                                sigma, seed=sc.seed)

    return factory


class ProjectionSwarmSensor:
    """The N-module loop's corner-projection sensor (``tpods_vision.swarm``'s plug-in
    shape: ``sensor(t, predicted) -> SwarmSensing``): one :meth:`CornerProjector.project`
    call per epoch for every observer's cameras, the host path's noise, one pose stage
    per observer (its ``solve``: the rendered swarm sensor's PnP).

    Array path (``batched_pnp`` and ``compiled_pnp``, every pose stage the rig / single
    solver of one PnP configuration that ``pnp_batch.solve_single_arrays`` covers, no
    ambiguity filter, and in the epoch one tag per (observer, target) pair): no
    ``TagObservation`` or ``PoseMeasurement`` objects; the noisy corners of all
    observers' detections go to one ``solve_single_arrays`` call (compiled IPPE and LM)
    and come back as one :class:`~tpods_vision.estimation.batch.PoseBlock` (rows sorted
    by observer and target) in a ``swarm.runner.SwarmSensingBlock``, which the runner
    hands to ``BatchRelativeEKF.update_block``: the same bits as the object path
    (tests/test_estimation_block.py). Other epochs take the object path."""

    def __init__(self, projector: CornerProjector, truth_at, estimators: Mapping,
                 allowed: Mapping, sigma_px: float, seed: int = 0):
        self.projector, self.truth_at = projector, truth_at
        self.estimators = dict(estimators)
        self.allowed = {int(k): set(v) for k, v in allowed.items()}
        self.sigma_px, self.seed = float(sigma_px), seed
        self.cams = [i for i, c in enumerate(projector.cameras) if c.module in self.estimators]
        self._cams_arr = np.asarray(self.cams, dtype=np.intp)
        #: allowed[observer, target] (observers with a pose stage)
        self._allowed_mask = np.zeros((projector.n, projector.n), dtype=bool)
        for o, tg in self.allowed.items():
            if o in self.estimators:
                self._allowed_mask[o, sorted(tg)] = True
        self._array_ok: bool | None = None
        #: the runner need not predict the tracks' poses for this sensor (unused)
        self.uses_prediction = False
        #: the runner's batched filter with its compiled prediction (``compiled_ekf``)
        self.compiled_filter = bool(projector.cfg.compiled_ekf)
        if projector.cfg.batched_pnp and projector.cfg.compiled_pnp:
            from tpods_vision.vision.pnp_batch import warm_up_compiled

            warm_up_compiled()          # numba's one-time load, before the loop

    def __call__(self, t: float, predicted=None):
        from tpods_vision.swarm.sensors import SwarmSensing

        pr = self.projector
        t0 = time.perf_counter()
        pt = pr.project(self.truth_at(t), self.cams)
        t1 = time.perf_counter()
        key = _capture_key(t)
        dets: dict[str, int] = {}
        det = np.flatnonzero(pt.detected)
        det = det[np.argsort(pt.camera[det], kind="stable")]      # rows grouped by camera
        cam_of = pt.camera[det]
        Z = np.empty((len(det), 4, 2))
        los = np.searchsorted(cam_of, self._cams_arr, "left")
        his = np.searchsorted(cam_of, self._cams_arr, "right")
        for c, lo, hi in zip(self.cams, los.tolist(), his.tolist(), strict=True):
            dets[pr.cameras[c].name] = hi - lo
            if hi > lo:                # no draws from a camera without detections
                Z[lo:hi] = noisy_corners(pt.corners_px[det[lo:hi]], self.sigma_px,
                                         pr.noise_rng(self.seed, c, key))
        t2 = time.perf_counter()
        if self._array_path():
            block = self._solve_block(pt, det, Z, float(t))
            if block is not None:
                from tpods_vision.swarm.runner import SwarmSensingBlock

                t3 = time.perf_counter()
                return SwarmSensingBlock({o: [] for o in self.estimators}, render_s=t1 - t0,
                                         detect_s=t2 - t1, pnp_s=t3 - t2, detections=dets,
                                         cameras=0, block=block)
        t2b = time.perf_counter()
        obs = self._observations(pt, det, Z)
        t2c = time.perf_counter()
        out = self._solve_all(obs, float(t))
        t3 = time.perf_counter()
        return SwarmSensing(out, render_s=t1 - t0, detect_s=(t2 - t1) + (t2c - t2b),
                            pnp_s=(t2b - t2) + (t3 - t2c), detections=dets, cameras=0)

    def _observations(self, pt: ProjectedTags, det: np.ndarray, Z: np.ndarray
                      ) -> dict[int, dict[int, list[TagObservation]]]:
        """The detected rows ``det`` (grouped by camera) with noisy corners Z as
        ``TagObservation`` per observer and target module."""
        pr = self.projector
        obs: dict[int, dict[int, list[TagObservation]]] = {o: {} for o in self.estimators}
        cov = np.eye(8) * max(self.sigma_px, 1e-6) ** 2
        for r, z in zip(det, Z, strict=True):
            cam = pr.cameras[pt.camera[r]]
            spec = pr.tags[pt.tag[r]]
            obs[cam.module].setdefault(int(pr.tag_module[pt.tag[r]]), []).append(
                TagObservation(spec.tag_id, cam.name, z, pr.intrinsics, cam.T_b_c_nominal,
                               spec.T_b_g, spec.edge_m, corner_cov=cov))
        return obs

    def _array_path(self) -> bool:
        """Whether the epoch can go without observation objects: batched, compiled PnP,
        every pose stage the single-tag solve of one shared configuration that
        ``solve_single_arrays`` covers, no ambiguity filter."""
        from tpods_vision.vision.pnp_batch import compiled_supported

        if self._array_ok is None:
            cfg = self.projector.cfg
            ests = list(self.estimators.values())
            self._array_ok = bool(
                cfg.batched_pnp and cfg.compiled_pnp and ests
                and all(e.cfg.solver in ("rig", "single") for e in ests)
                and len({id(e.cfg.pnp) for e in ests}) == 1
                and compiled_supported(ests[0].cfg.pnp)
                and all(e.cfg.max_ambiguity >= 1.0 for e in ests))
        return self._array_ok

    def _solve_block(self, pt: ProjectedTags, det: np.ndarray, Z: np.ndarray, t: float):
        """The allowed detections ``det`` (noisy corners Z) solved in one compiled call
        from arrays, as a ``PoseBlock`` sorted by (observer, target), the order of
        :meth:`_solve_all`'s measurements; None (the epoch takes the object path) when
        a pair has several tags or IPPE cannot solve a tag (``solve_single``'s cases)."""
        from tpods_vision.estimation.batch import PoseBlock
        from tpods_vision.vision.pnp_batch import solve_single_arrays

        pr = self.projector
        cam = pt.camera[det]
        tag = pt.tag[det]
        obsv, targ = pr.cam_module[cam], pr.tag_module[tag]
        sel = np.flatnonzero(self._allowed_mask[obsv, targ])
        key = obsv[sel] * pr.n + targ[sel]
        order = np.argsort(key, kind="stable")           # by observer, then target
        sel, key = sel[order], key[order]
        if len(key) > 1 and np.any(key[1:] == key[:-1]):
            return None
        cam, tag = cam[sel], tag[sel]
        pnp = next(iter(self.estimators.values())).cfg.pnp
        sol, fail = solve_single_arrays(Z[sel], pr.tag_edge[tag], pr.T_b_c_nominal[cam],
                                        pr.T_b_g[tag], pr.intrinsics.K, pr.intrinsics.D,
                                        pnp, lm_loops=pr.cfg.lm_loops)
        if fail.any():
            return None
        cnt = np.diff(sol.start)
        if np.any(cnt != 2):
            return None
        k = len(sel)
        return PoseBlock(t, obsv[sel], targ[sel], sol.planar.reshape(k, 2, 3),
                         sol.cov3.reshape(k, 2, 3, 3), sol.rms.reshape(k, 2),
                         sol.T_o_t.reshape(k, 2, 4, 4), sol.cov6.reshape(k, 2, 6, 6), cnt,
                         tuple(pr.cameras[c].name for c in cam))

    def _solve_all(self, obs: Mapping[int, Mapping[int, list[TagObservation]]], t: float
                   ) -> dict[int, list[PoseMeasurement]]:
        """Every observer's measurements: single-tag targets of all observers in one
        batched solve (``batched_pnp``), the others through each pose stage's
        ``solve``; per observer sorted by target, as ``PoseEstimator.solve``."""
        out: dict[int, list[PoseMeasurement]] = {}
        batch: list[tuple[int, int, TagObservation]] = []
        for o, est in self.estimators.items():
            mine = {k: v for k, v in obs[o].items() if k in self.allowed.get(o, ())}
            if not self.projector.cfg.batched_pnp or est.cfg.solver not in ("rig", "single") \
                    or len({id(e.cfg.pnp) for e in self.estimators.values()}) > 1:
                out[o] = est.solve(mine, t)
                continue
            single = {k for k, v in mine.items() if est.cfg.solver == "single" or len(v) == 1}
            rest = {k: v for k, v in mine.items() if k not in single}
            batch += [(o, k, ob) for k in sorted(single) for ob in mine[k]]
            out[o] = est.solve(rest, t) if rest else []
        if batch:
            est0 = self.estimators[batch[0][0]]
            ms = solve_single_batch([b[2] for b in batch], est0.cfg.pnp, t,
                                    [b[1] for b in batch],
                                    compiled=self.projector.cfg.compiled_pnp)
            for (o, _, _), m in zip(batch, ms, strict=True):
                if self.estimators[o].cfg.max_ambiguity >= 1.0 \
                        or m.ambiguity_ratio <= self.estimators[o].cfg.max_ambiguity:
                    out[o].append(m)                # as PoseEstimator.solve's filter
        return {o: sorted(v, key=lambda m: m.target) for o, v in out.items()}


def build_projection_swarm(sc, cfg: ProjectionConfig | None = None):
    """The projection sensor factory ``(truth_at, allowed) -> ProjectionSwarmSensor`` of
    a swarm scenario (``tpods_vision.swarm``): the rendered swarm sensor's camera model
    (module config's ``[camera]`` at ``sensing.resolution``), rig, tag map and pose
    stage."""
    from tpods_vision.module_config import load_module_config, load_section
    from tpods_vision.vision.pose import PoseConfig, build_tag_map

    path = sc.module_config
    mcfg = load_module_config(path)
    pcfg = load_section(PoseConfig, "pose", path)
    cfg = cfg or ProjectionConfig()
    n = len(sc.modules)
    tag_map = build_tag_map(n, mcfg.rig, mcfg.module.edge_m)
    intr = replace(mcfg.camera, resolution=sc.sensing.resolution).intrinsics()
    projector = CornerProjector(n, intr, mcfg.rig, mcfg.module.edge_m, sc.seed, cfg,
                                compiled=cfg.compiled_projection)
    sigma = cfg.sigma_for(None)

    def factory(truth_at, allowed):
        ests = {o: PoseEstimator(pcfg, tag_map) for o in sorted(allowed)}
        return ProjectionSwarmSensor(projector, truth_at, ests, allowed, sigma, seed=sc.seed)

    return factory
