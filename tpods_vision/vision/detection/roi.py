"""Region-of-interest tracking: predicted tag corners become search windows; a
full-frame search runs every ``full_frame_every`` frames, when nothing is predicted, and
at once (same image) when a predicted tag is not found in its window.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.detection.backends import AprilTagDetector, make_detector
from tpods_vision.vision.detection.records import (
    Box,
    Detection,
    DetectorConfig,
    RoiConfig,
    TagDetector,
    as_gray,
)


def make_tracker(detector_cfg: DetectorConfig | None = None,
                 roi_cfg: RoiConfig | None = None, instance: int = 0) -> RoiTracker:
    """A :class:`RoiTracker` with the configured detector and, for the AprilTag backend
    with ``discovery_decimate`` > 1, a decimated discovery detector. ``instance``: the
    native AprilTag detectors' instance (:func:`~.backends.pupil_detector`; trackers
    used from different threads at once need different instances)."""
    detector_cfg = detector_cfg or DetectorConfig()
    roi_cfg = roi_cfg or RoiConfig()
    if detector_cfg.backend == "apriltag" and instance:
        det = AprilTagDetector(detector_cfg, instance=instance)
    else:
        det = make_detector(detector_cfg)
    disc = None
    if detector_cfg.backend == "apriltag" and roi_cfg.discovery_decimate > 1.0:
        disc = AprilTagDetector(replace(detector_cfg, quad_decimate=roi_cfg.discovery_decimate,
                                        edge_refine=False, model_refine=False),
                                instance=instance)
    return RoiTracker(det, roi_cfg, disc)


def corners_box(corners_px: np.ndarray, cfg: RoiConfig) -> Box:
    """Search window around projected tag corners (4, 2) [px], with the configured margin."""
    lo = corners_px.min(axis=0)
    hi = corners_px.max(axis=0)
    m = max(cfg.margin_px, cfg.margin_frac * float(np.max(hi - lo)))
    return (int(np.floor(lo[0] - m)), int(np.floor(lo[1] - m)),
            int(np.ceil(hi[0] + m)) + 1, int(np.ceil(hi[1] + m)) + 1)


@dataclass
class RoiStats:
    """Counters of a :class:`RoiTracker` (mutable, for reports)."""

    frames: int = 0
    full_searches: int = 0
    roi_searches: int = 0
    loss_searches: int = 0
    skipped: int = 0
    full_s: float = 0.0      # wall time of periodic/first full-frame searches [s]
    other_s: float = 0.0     # wall time of all other frames (ROI, on-loss, skipped) [s]
    full_cpu_s: float = 0.0  # the same as process CPU time (robust on a loaded machine)
    other_cpu_s: float = 0.0

    @property
    def full_ms(self) -> float:
        """Mean time of a scheduled full-frame search [ms]."""
        return 1e3 * self.full_s / max(self.full_searches, 1)

    @property
    def other_ms(self) -> float:
        """Mean time of the frames between full searches [ms] (ROI, loss, skipped)."""
        return 1e3 * self.other_s / max(self.frames - self.full_searches, 1)

    def steady_ms(self, full_frame_every: int, cpu: bool = False) -> float:
        """Steady-state mean time per camera frame [ms]: one scheduled full search per
        ``full_frame_every`` frames, the rest at the measured between-search cost
        (wall time, or process CPU time with ``cpu``)."""
        n = full_frame_every
        if cpu:
            full = 1e3 * self.full_cpu_s / max(self.full_searches, 1)
            other = 1e3 * self.other_cpu_s / max(self.frames - self.full_searches, 1)
        else:
            full, other = self.full_ms, self.other_ms
        return (full + (n - 1) * other) / n


class RoiTracker:
    """Region-of-interest scheduling per camera around predicted tag positions.

    Per camera it remembers the last detected corners. :meth:`detect` searches the
    windows around the predicted corners (given by the caller, e.g. projected from the
    filter's predicted relative poses, else the last detections). A full-frame search
    runs on a camera's first frame, every ``full_frame_every`` frames, and, on the same
    image, when a tag detected in the previous frame is missing from its window (on
    loss). A camera where
    nothing is predicted is not searched until its next periodic full search, so a
    new target is found within ``full_frame_every`` frames.

    With a ``discovery`` detector (e.g. AprilTag at ``quad_decimate`` 2, about four
    times cheaper), full-frame searches run with it and every tag it finds is then
    re-detected at full resolution in its window on the same image, so the reported
    corners always come from ``detector``.
    """

    def __init__(self, detector: TagDetector, cfg: RoiConfig | None = None,
                 discovery: TagDetector | None = None):
        self.detector = detector
        self.discovery = discovery
        self.cfg = cfg or RoiConfig()
        self._last: dict[str, dict[int, np.ndarray]] = {}
        self._since_full: dict[str, int] = {}
        self._n_full: dict[str, int] = {}
        self.stats = RoiStats()

    def _full(self, gray: np.ndarray, camera: str,
              intrinsics: CameraIntrinsics | None) -> list[Detection]:
        n = self._n_full.get(camera, 0)
        self._n_full[camera] = n + 1
        # Every ``full_res_every``-th full search (and the first) runs at full
        # resolution: a decimated search misses small (distant) tags.
        if self.discovery is None or n % self.cfg.full_res_every == 0:
            return self.detector.detect(gray, camera, intrinsics=intrinsics)
        coarse = self.discovery.detect(gray, camera)
        if not coarse:
            return []
        return self.detector.detect(gray, camera, intrinsics=intrinsics,
                                    rois=[corners_box(d.corners_px, self.cfg) for d in coarse])

    def reset(self) -> None:
        """Forget all tracks (the next frame of every camera is a full search)."""
        self._last.clear()
        self._since_full.clear()
        self._n_full.clear()

    def detect(self, image: np.ndarray, camera: str,
               predicted: Mapping[int, np.ndarray] | None = None,
               intrinsics: CameraIntrinsics | None = None) -> list[Detection]:
        """Detections in one camera frame, searching windows when it can.

        Parameters
        ----------
        image : ndarray
            The camera image.
        camera : str
            Camera name (the tracking key).
        predicted : mapping tag id -> (4, 2) corners [px], optional
            Predicted distorted corners; they override, and add to, the last detections
            of this camera (the default prediction).
        intrinsics : CameraIntrinsics, optional
            If given, an image whose size differs from (height, width) yields nothing.
        """
        self.stats.frames += 1
        img = np.asarray(image)
        if intrinsics is not None and img.shape[:2] != (intrinsics.height, intrinsics.width):
            return []
        gray = as_gray(img)
        if gray is None:
            return []
        h, w = gray.shape
        last = self._last.get(camera, {})
        pred = dict(last)
        if predicted is not None:
            pred.update(predicted)
        pred = {k: np.asarray(v, dtype=np.float64) for k, v in pred.items()
                if np.all(np.isfinite(v))}
        # Only predictions whose window overlaps the image can be searched.
        boxes = {k: corners_box(v, self.cfg) for k, v in pred.items()}
        boxes = {k: b for k, b in boxes.items()
                 if b[2] > 0 and b[3] > 0 and b[0] < w and b[1] < h}
        since = self._since_full.get(camera)
        full = (not self.cfg.enabled or since is None
                or since + 1 >= self.cfg.full_frame_every)
        t0 = time.perf_counter()
        c0 = time.process_time()
        if full:
            dets = self._full(gray, camera, intrinsics)
            self.stats.full_searches += 1
            self._since_full[camera] = 0
        elif not boxes:
            # Nothing expected in this camera: wait for the periodic full search.
            dets = []
            self.stats.skipped += 1
            self._since_full[camera] = since + 1
        else:
            dets = self.detector.detect(gray, camera, rois=list(boxes.values()),
                                        intrinsics=intrinsics)
            self.stats.roi_searches += 1
            self._since_full[camera] = since + 1
            found = {d.tag_id for d in dets}
            # On loss: a tag detected in this camera's previous frame and searched
            # again is missing. (Predicted tags never detected yet, e.g. at grazing
            # view, are searched in their windows but do not force a full search.)
            if (set(last) & set(boxes)) - found:
                dets = self._full(gray, camera, intrinsics)
                self.stats.loss_searches += 1
                self._since_full[camera] = 0
        dt = time.perf_counter() - t0
        dc = time.process_time() - c0
        if full:
            self.stats.full_s += dt
            self.stats.full_cpu_s += dc
        else:
            self.stats.other_s += dt
            self.stats.other_cpu_s += dc
        self._last[camera] = {d.tag_id: d.corners_px for d in dets}
        return dets
