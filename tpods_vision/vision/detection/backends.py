"""Detector backends behind one interface (:class:`TagDetector`): AprilTag 3
(pupil-apriltags) and OpenCV ArUco, with full-frame or search-window detection and the
optional corner refinement of :mod:`.refine`.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np

from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.detection.psf import fit_tag_psf, refine_auto
from tpods_vision.vision.detection.records import (
    APRILTAG_PIXEL_SHIFT,
    APRILTAG_TO_ARUCO,
    Box,
    Detection,
    DetectorConfig,
    TagDetector,
    _is_flat,
    as_gray,
    merge_boxes,
)
from tpods_vision.vision.detection.refine import fit_tag_model, refine_corners

try:
    from tpods_vision.vision.detection._edge_kernels import refine_corners_compiled
except ImportError:  # pragma: no cover - numba missing: the NumPy form
    refine_corners_compiled = None


def _dedupe(dets: list[Detection]) -> list[Detection]:
    best: dict[int, Detection] = {}
    for d in dets:
        if d.tag_id not in best or d.decision_margin > best[d.tag_id].decision_margin:
            best[d.tag_id] = d
    return sorted(best.values(), key=lambda d: d.tag_id)


class _RoiDetector:
    """Shared full-frame / ROI logic; subclasses implement ``_detect_gray``.

    ``fit_only`` (None: every tag, the default): with ``model_refine``, the whole-tag
    fit runs only for these tag ids; the others keep their edge-fit corners (or
    AprilTag's with ``edge_refine`` off), as tags bigger than ``model_max_side_px`` do.
    A per-detector budget for callers that need the fit's accuracy for some tags only
    (the swarm's ``fit = "goal"``: the tags of the targets a module's control uses).
    ``others_edge`` (True, the default): those other tags get the edge fit (if
    ``edge_refine``); False: AprilTag's own corners (no refinement at all; with
    ``model_start = "apriltag"``, else the edge fit runs before the choice).
    """

    cfg: DetectorConfig
    fit_only: frozenset[int] | None = None
    others_edge: bool = True

    def _detect_gray(self, gray: np.ndarray, camera: str) -> list[Detection]:
        raise NotImplementedError

    def detect(self, image: np.ndarray, camera: str = "",
               rois: Sequence[Box] | None = None,
               intrinsics: CameraIntrinsics | None = None) -> list[Detection]:
        """Detect tags in ``image`` (full frame, or inside each region of interest).

        Parameters
        ----------
        image : ndarray
            uint8 grayscale (H, W) or RGB (H, W, 3). Anything else, or a flat image,
            yields no detections.
        camera : str
            Name stored in each detection.
        rois : sequence of (x0, y0, x1, y1), optional
            Search windows [px]; overlapping windows are merged. None = full frame.
        intrinsics : CameraIntrinsics, optional
            Lens model for ``edge_refine`` (edges are straight only after undistortion);
            without it the edges are fitted as straight lines in the distorted image.

        Returns
        -------
        list of Detection
            Sorted by tag id, one per id (the highest decision margin).
        """
        gray = as_gray(image)
        if gray is None or _is_flat(gray):
            return []
        if rois is None:
            dets = self._detect_gray(gray, camera)
        else:
            dets = []
            for x0, y0, x1, y1 in merge_boxes(rois, gray.shape[1], gray.shape[0]):
                crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
                if _is_flat(crop):
                    continue
                for d in self._detect_gray(crop, camera):
                    c = d.corners_px + np.array([x0, y0], dtype=np.float64)
                    # A tag cut by the window edge is unreliable: its corners must lie
                    # inside the window by a pixel.
                    if (c[:, 0].min() < x0 + 1 or c[:, 1].min() < y0 + 1
                            or c[:, 0].max() > x1 - 2 or c[:, 1].max() > y1 - 2):
                        continue
                    dets.append(Detection(d.tag_id, c, d.decision_margin, camera, d.hamming))
        dets = [d for d in dets if d.min_side_px >= self.cfg.min_side_px]
        direct = (self.cfg.model_refine and not self.cfg.model_psf
                  and self.cfg.model_start == "apriltag")
        if direct:
            # the whole-tag fit starts from AprilTag's corners (it converges to the same
            # corners, within 1e-3 px, tests/test_detect_speed.py); the edge fit runs
            # only for the tags it does not fit: big ones and failures
            fo = self.fit_only
            plain = [] if fo is None or self.others_edge else \
                [d for d in dets if d.tag_id not in fo]
            if plain:
                dets = [d for d in dets if d.tag_id in fo]
            big = [d for d in dets if _max_side_px(d) > self.cfg.model_max_side_px
                   or (fo is not None and d.tag_id not in fo)]
            dets = [d for d in dets if _max_side_px(d) <= self.cfg.model_max_side_px
                    and (fo is None or d.tag_id in fo)]
            out = []
            for d in dets:
                if self.cfg.model_auto:
                    x = refine_auto(gray, d, intrinsics, self.cfg, self.cfg.blur_switch_px)
                    out += [] if x is None else [x]
                    continue
                c = _safe_model_fit(gray, d, intrinsics)
                if not np.array_equal(c, d.corners_px):
                    out.append(replace(d, corners_px=c))
                elif self.cfg.model_failure == "keep":
                    out.append(self._edge(gray, d, intrinsics))
            return _dedupe(out + [self._edge(gray, d, intrinsics) for d in big] + plain)
        if self.cfg.edge_refine:
            dets = [self._edge(gray, d, intrinsics) for d in dets]
        # bounded work per tag: big tags keep their edge-fit corners (model_max_side_px)
        big = [d for d in dets if _max_side_px(d) > self.cfg.model_max_side_px
               or (self.fit_only is not None and d.tag_id not in self.fit_only)]
        dets = [d for d in dets if _max_side_px(d) <= self.cfg.model_max_side_px
                and (self.fit_only is None or d.tag_id in self.fit_only)]
        if self.cfg.model_psf:
            dets = [x for x in (_psf_fit(gray, d, intrinsics, self.cfg) for d in dets)
                    if x is not None]
        elif self.cfg.model_refine and self.cfg.model_auto:
            dets = [x for x in (refine_auto(gray, d, intrinsics, self.cfg,
                                            self.cfg.blur_switch_px, edge_on_failure=False)
                                for d in dets) if x is not None]
        elif self.cfg.model_refine:
            fitted = [(d, _safe_model_fit(gray, d, intrinsics)) for d in dets]
            # fit_tag_model hands back its input when it cannot fit
            dets = [replace(d, corners_px=c) for d, c in fitted
                    if self.cfg.model_failure == "keep"
                    or not np.array_equal(c, d.corners_px)]
        return _dedupe(dets + big)

    def _edge(self, gray: np.ndarray, d: Detection,
              intrinsics: CameraIntrinsics | None) -> Detection:
        """``d`` with :func:`refine_corners` corners if ``edge_refine`` is on (compiled
        with ``edge_compiled``: the same bits)."""
        if not self.cfg.edge_refine:
            return d
        fit = refine_corners_compiled if self.cfg.edge_compiled \
            and refine_corners_compiled is not None else refine_corners
        return replace(d, corners_px=fit(gray, d.corners_px, intrinsics))


def _max_side_px(d: Detection) -> float:
    """Longest side of a detection's corner quadrilateral [px]."""
    c = np.asarray(d.corners_px, dtype=np.float64)
    return float(np.max(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))


def _safe_model_fit(gray: np.ndarray, d: Detection,
                    intrinsics: CameraIntrinsics | None) -> np.ndarray:
    """:func:`fit_tag_model`, keeping the edge-fit corners if the fit raises (a detection
    must never take the pose stage down)."""
    try:
        return fit_tag_model(gray, d.corners_px, d.tag_id, intrinsics)
    except (cv2.error, np.linalg.LinAlgError, ValueError, FloatingPointError):
        return d.corners_px


def _psf_fit(gray: np.ndarray, d: Detection, intrinsics: CameraIntrinsics | None,
             cfg: DetectorConfig) -> Detection | None:
    """:func:`fit_tag_psf` of one detection; None (dropped) when the fit fails or raises,
    or finds a corner hidden and ``cfg.occluded`` is "drop"."""
    try:
        f = fit_tag_psf(gray, d.corners_px, d.tag_id, intrinsics,
                        floor_px=cfg.corner_floor_px)
    except (cv2.error, np.linalg.LinAlgError, ValueError, FloatingPointError):
        return None
    if f.failed or (f.status == "occluded" and cfg.occluded == "drop"):
        return None
    corners = f.corners_px
    if f.ok and f.sigma_px < cfg.psf_sharp_px:
        # a sharp tag: the fixed-blur fit is the more accurate one there (rendered
        # QVGA: 0.024 px corner RMS against 0.044); it starts from the PSF fit's corners
        # and is kept only if it did fit (it hands back its input when it cannot)
        c2 = _safe_model_fit(gray, replace(d, corners_px=f.corners_px), intrinsics)
        if not np.array_equal(c2, f.corners_px):
            corners = c2
    cov = f.corner_cov
    if f.status == "occluded" and cov is not None:
        j = int(np.argmax(f.corner_outliers))
        cov = cov.copy()
        cov[2 * j, 2 * j] += cfg.occluded_sigma_px ** 2
        cov[2 * j + 1, 2 * j + 1] += cfg.occluded_sigma_px ** 2
    return replace(d, corners_px=corners, corner_cov=cov, fit=f)


_PUPIL_DETECTORS: dict[tuple, object] = {}
_PUPIL_LOCK = threading.Lock()


def _release_pupil_detectors() -> None:
    """Drop the cached native detectors while the interpreter is still whole (atexit).

    Left to interpreter shutdown, ``pupil_apriltags.Detector.__del__`` calls into its
    ctypes library after modules are being torn down, which segfaulted ``tpods eval
    --dataset`` at exit (status 139) in about 1 run in 8. Here each detector's pointer
    is cleared first, so ``__del__`` does nothing and the native memory is left to the
    exiting process (the OS frees it); nothing native runs during shutdown.
    """
    for det in _PUPIL_DETECTORS.values():
        try:
            det.tag_detector_ptr = None  # type: ignore[attr-defined]
        except AttributeError:  # pragma: no cover - another pupil_apriltags layout
            pass
    _PUPIL_DETECTORS.clear()


def pupil_detector(family: str = "tag36h11", threads: int = 1, quad_decimate: float = 1.0,
                   quad_sigma: float = 0.0, refine_edges: bool = True,
                   decode_sharpening: float = 0.25, instance: int = 0):
    """The process's one native ``pupil_apriltags.Detector`` for these parameters.

    Created on first use and never destroyed (pointers cleared at exit,
    :func:`_release_pupil_detectors`): creating and destroying many native detectors was
    seen to coincide with heap corruption next to the EGL renderer (an abort in an
    unrelated allocation later in the process). Everything that wants raw AprilTag
    output (the backend, tests, benches) takes its detector from here. Not for use from
    several threads at once: a caller that detects in ``k`` threads asks for
    ``instance`` 0 .. k-1 (one native detector per instance, same parameters, same
    output; also kept for the process's life).
    """
    import pupil_apriltags

    key = (family, int(threads), float(quad_decimate), float(quad_sigma), bool(refine_edges),
           float(decode_sharpening))
    if int(instance) != 0:
        key = key + (int(instance),)
    with _PUPIL_LOCK:       # two threads asking at once get one detector, none destroyed
        det = _PUPIL_DETECTORS.get(key)
        if det is None:
            if not _PUPIL_DETECTORS:
                import atexit

                atexit.unregister(_release_pupil_detectors)   # registered once
                atexit.register(_release_pupil_detectors)
            det = _PUPIL_DETECTORS[key] = pupil_apriltags.Detector(
                families=family, nthreads=int(threads), quad_decimate=float(quad_decimate),
                quad_sigma=float(quad_sigma), refine_edges=int(bool(refine_edges)),
                decode_sharpening=float(decode_sharpening))
    return det


class AprilTagDetector(_RoiDetector):
    """pupil-apriltags (AprilTag 3) backend.

    Corners come back from AprilTag with pixel centres at (i + 0.5) and counter-clockwise
    from the bottom-left corner; they are shifted by ``APRILTAG_PIXEL_SHIFT`` = -0.5 px
    and reordered with ``APRILTAG_TO_ARUCO`` into the project convention.
    ``instance``: which of the process's native detectors of these settings it uses
    (:func:`pupil_detector`; detectors used from different threads at once need
    different instances).
    """

    def __init__(self, cfg: DetectorConfig | None = None, instance: int = 0):
        self.cfg = cfg or DetectorConfig()
        self._instance = int(instance)
        self._det = self._native()

    def _native(self):
        c = self.cfg
        return pupil_detector(c.family, c.threads, c.quad_decimate, c.quad_sigma,
                              bool(c.refine_edges), c.decode_sharpening,
                              instance=self._instance)

    def __getstate__(self) -> dict:
        # the native detector stays behind; unpickling takes this process's own one
        # (pupil_detector) of the same settings and instance: the same output
        return {k: v for k, v in self.__dict__.items() if k != "_det"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._det = self._native()

    def _detect_gray(self, gray: np.ndarray, camera: str) -> list[Detection]:
        out = []
        for r in self._det.detect(gray):
            if r.hamming > self.cfg.max_hamming or r.decision_margin < self.cfg.min_decision_margin:
                continue
            c = np.asarray(r.corners, dtype=np.float64)[list(APRILTAG_TO_ARUCO)]
            out.append(Detection(int(r.tag_id), c + APRILTAG_PIXEL_SHIFT,
                                 float(r.decision_margin), camera, int(r.hamming)))
        return out


_ARUCO_REFINE = {"subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
                 "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
                 "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
                 "none": cv2.aruco.CORNER_REFINE_NONE}


class ArucoDetector(_RoiDetector):
    """OpenCV ArUco backend (``DICT_APRILTAG_36h11``); corners already in OpenCV order."""

    def __init__(self, cfg: DetectorConfig | None = None):
        self.cfg = cfg or DetectorConfig(backend="aruco")
        self._det = self._native()

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_det"}   # see AprilTag's

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._det = self._native()

    def _native(self):
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = _ARUCO_REFINE[self.cfg.aruco_refine]
        params.cornerRefinementWinSize = 3
        params.cornerRefinementMinAccuracy = 0.01
        params.minMarkerPerimeterRate = 0.02
        params.markerBorderBits = 1
        params.maxErroneousBitsInBorderRate = 0.2
        params.errorCorrectionRate = 0.0 if self.cfg.max_hamming == 0 else 0.6
        return cv2.aruco.ArucoDetector(dictionary, params)

    def _detect_gray(self, gray: np.ndarray, camera: str) -> list[Detection]:
        corners, ids, _ = self._det.detectMarkers(gray)
        if ids is None:
            return []
        out = []
        for c, i in zip(corners, ids.reshape(-1), strict=True):
            c = np.asarray(c, dtype=np.float64).reshape(4, 2)
            out.append(Detection(int(i), c, _border_contrast(gray, c), camera, 0))
        return out


def _border_contrast(gray: np.ndarray, c: np.ndarray) -> float:
    """Grey-level contrast between just outside and just inside the tag's black square."""
    centre = c.mean(axis=0)
    inner = centre + 0.85 * (c - centre)
    outer = centre + 1.15 * (c - centre)
    h, w = gray.shape

    def sample(p: np.ndarray) -> float:
        x = np.clip(np.round(p[:, 0]).astype(int), 0, w - 1)
        y = np.clip(np.round(p[:, 1]).astype(int), 0, h - 1)
        return float(gray[y, x].mean())

    return sample(outer) - sample(inner)


def make_detector(cfg: DetectorConfig | None = None) -> TagDetector:
    """The detector backend ``cfg.backend`` names."""
    cfg = cfg or DetectorConfig()
    if cfg.backend == "apriltag":
        return AprilTagDetector(cfg)
    if cfg.backend == "aruco":
        return ArucoDetector(cfg)
    raise ValueError(f"detector backend must be 'apriltag' or 'aruco', got {cfg.backend!r}")
