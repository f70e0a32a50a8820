"""One OpenMV camera's frame -> its message bytes -> the Teensy's pose measurements.

:class:`OnboardCamera` is what runs on the camera (full-frame ``find_apriltags`` with the
firmware's settings on the sensor-mode image cropped to the window, then the configured
message, :mod:`.messages`), and :class:`TeensyReader` what runs on the Teensy (decode,
corners to PnP, or firmware poses to measurements). Both go through real bytes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from tpods_vision.geometry import invert
from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.detection import Detection, DetectorConfig, make_detector
from tpods_vision.vision.measurement import PoseCandidate, PoseMeasurement
from tpods_vision.vision.pnp import (
    PnpConfig,
    TagObservation,
    cramer_rao_bound,
    planar,
    solve_joint,
    solve_single,
)
from tpods_vision.vision.rig import TagSpec, tag_corners_g
from tpods_vision.vision.sensing import messages
from tpods_vision.vision.sensing.camera import (
    APRILTAG_SHIFT_PX,
    corners_from_message,
    crop_window,
    firmware_intrinsics,
    firmware_pose,
    quantize_corners,
    teensy_tag_pose,
)
from tpods_vision.vision.sensing.planar import planar_measurement
from tpods_vision.vision.sensing.profile import SensingProfile

TagMap = Mapping[int, tuple[int, TagSpec]]


def candidate_weights(measurement: PoseMeasurement, sigma_px: float) -> np.ndarray:
    """Posterior probabilities of a measurement's pose candidates given its corners.

    Each candidate is a local maximum of the corner likelihood; with Gaussian corner
    noise of ``sigma_px`` per axis, equal priors and (to first order) equal curvature,
    ``w_i ~ exp(-RSS_i / (2 sigma^2))``, ``RSS_i = 2 n reproj_rms_i^2`` over the
    ``n = 4 n_tags`` corners.
    """
    n = 4 * max(1, measurement.n_tags)
    rss = np.array([2 * n * c.reproj_rms_px ** 2 for c in measurement.candidates])
    ll = -(rss - rss.min()) / (2.0 * max(sigma_px, 1e-9) ** 2)
    w = np.exp(ll)
    return w / w.sum()


def collapse_candidates(measurement: PoseMeasurement, sigma_px: float) -> PoseMeasurement:
    """One candidate with the first two moments of the candidates' Gaussian mixture.

    Weights from :func:`candidate_weights`; planar mean ``mu = sum w_i mu_i`` (yaw
    differences wrapped about the first candidate), covariance
    ``sum w_i (P_i + (mu_i - mu)(mu_i - mu)^T)`` (the law of total covariance). A
    measurement with one usable candidate (finite pose, covariance and residual; weight
    above 1e-12) keeps only that one. ``T_o_t`` and ``cov6`` are
    those of the most probable candidate (the EKF uses the planar moments).
    """
    # only candidates with a finite pose, covariance and residual take part (a
    # degenerate second IPPE solution carries no information about the first)
    cands = tuple(c for c in measurement.candidates
                  if np.isfinite(c.reproj_rms_px) and np.all(np.isfinite(c.planar))
                  and np.all(np.isfinite(c.cov3)))
    if not cands:
        return measurement
    if len(cands) < len(measurement.candidates):
        measurement = replace(measurement, candidates=cands)
    if len(cands) < 2:
        return measurement
    w = candidate_weights(measurement, sigma_px)
    keep = w > 1e-12                   # a negligible candidate adds nothing (and no 0 * inf)
    cands = tuple(c for c, k in zip(cands, keep, strict=True) if k)
    w = w[keep] / w[keep].sum()
    if len(cands) < 2:
        return replace(measurement, candidates=cands)
    mus = np.array([np.asarray(c.planar, dtype=np.float64) for c in cands])
    d = mus - mus[0]
    d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    mu_d = w @ d
    cov = sum(wi * (np.asarray(c.cov3, dtype=np.float64) + np.outer(di - mu_d, di - mu_d))
              for wi, c, di in zip(w, cands, d, strict=True))
    mu = mus[0] + mu_d
    mu[2] = (mu[2] + np.pi) % (2 * np.pi) - np.pi
    best = cands[int(np.argmax(w))]
    cand = replace(best, planar=mu, cov3=0.5 * (cov + cov.T))
    return replace(measurement, candidates=(cand,))


def _usable(c: PoseCandidate) -> bool:
    """Whether a candidate has a finite planar pose and covariance."""
    return bool(np.all(np.isfinite(c.planar)) and np.all(np.isfinite(c.cov3)))


def onboard_detector_config(profile: SensingProfile, base: DetectorConfig | None = None
                            ) -> DetectorConfig:
    """The detector the firmware runs: AprilTag, no decimation, ``refine_edges`` on
    ([V] v4.5.9 ``apriltag.c``), no whole-tag model fit; the edge-line fit only for a
    custom script's sub-pixel corners (message (c) with ``edge_refine``)."""
    base = base or DetectorConfig()
    c = profile.camera
    return replace(base, backend="apriltag", quad_decimate=1.0, quad_sigma=0.0,
                   refine_edges=True, threads=1, model_refine=False,
                   edge_refine=(c.message == "corners-subpix" and c.edge_refine))


@dataclass(frozen=True)
class OnboardResult:
    """What one camera frame produced: the payload, the detections behind it."""

    payload: bytes
    detections: tuple[Detection, ...]
    message: messages.CameraMessage


class OnboardCamera:
    """The camera's processing of one frame (image already at the sensor mode)."""

    def __init__(self, profile: SensingProfile, detector_base: DetectorConfig | None = None):
        self.profile = profile
        self.detector = make_detector(onboard_detector_config(profile, detector_base))

    def process(self, image: np.ndarray, intrinsics: CameraIntrinsics, seq: int = 0,
                t_cam_us: int = 0, camera: str = "") -> OnboardResult:
        """Detect in the window of ``image`` and build the message.

        ``intrinsics`` are those of the processed (windowed) image
        (:func:`~tpods_vision.vision.sensing.camera.onboard_intrinsics`).
        """
        p = self.profile
        img = crop_window(image, p)
        dets = self.detector.detect(img, camera, None, intrinsics)
        dets = sorted(dets, key=lambda d: d.tag_id)[:p.camera.max_tags]
        kind = p.camera.message
        tags = []
        if kind == "pose":
            fx, fy, cx, cy = firmware_intrinsics(p, intrinsics)
            for d in dets:
                t, r = firmware_pose(d.corners_px, fx, fy, cx, cy)
                tags.append(messages.TagReport(d.tag_id, translation=t, rotation=r))
        else:
            for d in dets:
                c = quantize_corners(d.corners_px) if p.camera.rounds \
                    else np.asarray(d.corners_px, dtype=np.float64) + APRILTAG_SHIFT_PX
                tags.append(messages.TagReport(d.tag_id, corners=c))
            if kind == "corners-int" and not p.camera.rounds:
                kind = "corners-subpix"        # float corners need the float layout
        msg = messages.CameraMessage(kind, seq, t_cam_us, tuple(tags))
        return OnboardResult(messages.encode(msg), tuple(dets), msg)


@dataclass
class TeensyCamera:
    """What the Teensy knows of one camera: name, calibration of the processed image
    (``intrinsics``) and its pose ``T_b_c`` in the observer's body frame."""

    name: str
    intrinsics: CameraIntrinsics
    T_b_c: np.ndarray


class TeensyReader:
    """Turns camera payloads into tag observations and pose measurements."""

    def __init__(self, profile: SensingProfile, tag_map: TagMap, observer: int,
                 pnp: PnpConfig | None = None):
        self.profile = profile
        self.tag_map = tag_map
        self.observer = observer
        sigma = profile.camera.corner_sigma_px
        self.pnp = replace(pnp or PnpConfig(), corner_sigma_px=max(sigma, 1e-6),
                           sigma_from_residuals=False)
        #: measurements dropped by reason ("non-finite": no candidate with a finite pose
        #: and covariance)
        self.dropped: dict[str, int] = {}

    def observations(self, payload: bytes, cam: TeensyCamera
                     ) -> tuple[dict[int, list[TagObservation]], list[PoseMeasurement],
                                messages.CameraMessage]:
        """Corner observations grouped by target, or firmware-pose measurements.

        Measurement times are left 0; the caller sets the stamped capture time.
        """
        msg = messages.decode(payload)
        obs: dict[int, list[TagObservation]] = {}
        poses: list[PoseMeasurement] = []
        for tg in msg.tags:
            if tg.tag_id not in self.tag_map:
                continue
            mod, spec = self.tag_map[tg.tag_id]
            if mod == self.observer:
                continue
            if msg.message == "pose":
                poses.append(self._pose_measurement(tg, cam, mod, spec))
            else:
                obs.setdefault(mod, []).append(TagObservation(
                    tg.tag_id, cam.name, corners_from_message(tg.corners), cam.intrinsics,
                    np.asarray(cam.T_b_c, dtype=np.float64), spec.T_b_g, spec.edge_m))
        return obs, poses, msg

    def _pose_measurement(self, tg: messages.TagReport, cam: TeensyCamera, mod: int,
                          spec: TagSpec) -> PoseMeasurement:
        T_c_g = teensy_tag_pose(tg.translation, tg.rotation, spec.edge_m)
        T_o_t = np.asarray(cam.T_b_c, dtype=np.float64) @ T_c_g @ invert(spec.T_b_g)
        # the firmware gives no covariance: the single-tag bound at this pose with the
        # assumed corner noise (corners re-projected from the pose itself)
        p = tag_corners_g(spec.edge_m) @ T_c_g[:3, :3].T + T_c_g[:3, 3]
        o = TagObservation(tg.tag_id, cam.name, cam.intrinsics.project(p), cam.intrinsics,
                           np.asarray(cam.T_b_c, dtype=np.float64), spec.T_b_g, spec.edge_m)
        cov6 = cramer_rao_bound([o], T_o_t, self.profile.camera.pose_sigma_px, self.pnp)
        xy, c3 = planar(T_o_t, cov6)
        cand = PoseCandidate(T_o_t=T_o_t, cov6=cov6, planar=xy, cov3=c3, reproj_rms_px=0.0)
        return PoseMeasurement(t=0.0, target=mod, kind="single", candidates=(cand,),
                               n_tags=1, cameras=(cam.name,))

    def _plane(self, m: PoseMeasurement, obs: Sequence[TagObservation]) -> PoseMeasurement:
        """``m`` refined in the plane (``solver = "planar"``, :mod:`.planar`), else ``m``."""
        if self.profile.camera.solver != "planar":
            return m
        return planar_measurement(m, obs, self.pnp)

    def solve(self, obs_by_target: Mapping[int, Sequence[TagObservation]], t: float,
              solver: str = "rig") -> list[PoseMeasurement]:
        """PnP per target over the given observations (one camera's, or several)."""
        out = []
        for target in sorted(obs_by_target):
            obs = list(obs_by_target[target])
            if not obs:
                continue
            if len(obs) == 1 or solver == "single":
                out.extend(self._plane(solve_single(o, self.pnp, t, target), [o])
                           for o in obs)
            else:
                kind = "rig" if len({o.camera for o in obs}) > 1 else "multi"
                out.append(self._plane(solve_joint(obs, self.pnp, t, target, kind=kind)[0],
                                       obs))
        if self.profile.camera.ambiguity == "mixture":
            out = [collapse_candidates(m, self.pnp.corner_sigma_px) for m in out]
        # a solve with no usable candidate (non-finite pose or covariance: a degenerate
        # corner set) is no measurement: dropped and counted, never handed to the EKF
        kept = []
        for m in out:
            cands = tuple(c for c in m.candidates if _usable(c))
            if not cands:
                self.dropped["non-finite"] = self.dropped.get("non-finite", 0) + 1
                continue
            kept.append(m if len(cands) == len(m.candidates) else replace(m, candidates=cands))
        return kept
