"""The vision sensor of a closed-loop run: frame source -> detection -> PnP.

It takes frames from any :class:`tpods_vision.vision.frames.FrameSource` (the renderer, a
dataset replay, a camera stream) and the pose stage (:class:`tpods_vision.vision.pose.
PoseEstimator`); it never imports the renderer. A simulated source gets the ground truth
it draws through its own scene function (``rendering.source.RenderedFrameSource``), not
through this sensor.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from tpods_vision.vision.frames import FrameSet, FrameSource
from tpods_vision.vision.measurement import PoseMeasurement
from tpods_vision.vision.pose import PoseEstimator


class PendingFrames(Protocol):
    """A frame set still being formed (e.g. ``rendering.source.DeferredFrames``):
    ``result()`` waits for it; ``wait_s`` [s], if it has one, the wall time of that."""

    def result(self) -> FrameSet: ...


@dataclass(frozen=True)
class VisionInfo:
    """What one vision epoch cost and saw.

    Attributes
    ----------
    render_s, detect_s, pnp_s : float
        Wall time of the frame source, the detector and PnP [s].
    detections : dict camera -> int
        Tags detected per camera of the observer.
    images : dict camera -> ndarray, optional
        The observer's images (``keep_images``), for the frame plots.
    detection_corners : dict camera -> list of (tag id, corners (4, 2) [px]), optional
    arrivals : tuple of float, optional
        Arrival time at the filter [s] of each measurement, in order (sensors with their
        own link model, :mod:`tpods_vision.closedloop.sensing`); None: the scenario's
        fixed latency.
    corner_sq : tuple of float
        Squared distances [px^2] of the detected corners (what the estimator received)
        from the true corners, for the run's ``corner_rms_px`` (empty without truth).
    """

    render_s: float
    detect_s: float
    pnp_s: float
    detections: dict[str, int]
    images: dict[str, np.ndarray] | None = None
    detection_corners: dict[str, list[tuple[int, np.ndarray]]] | None = None
    arrivals: tuple[float, ...] | None = None
    corner_sq: tuple[float, ...] = ()


class VisionSensor:
    """Callable ``(t, predicted) -> (measurements, VisionInfo)`` for the runner.

    Parameters
    ----------
    source : FrameSource
        Produces the images of every camera at a time t (mid-exposure).
    estimator : PoseEstimator
        Detection and PnP.
    observer : int
        Index of the observing (chaser) module.
    keep_images : bool
        Return the observer's images in the info (for the frame plots).

    The runner may split an epoch: :meth:`capture` (render) on its own thread, then
    :meth:`submit` (detection and PnP on a worker thread) so that the next epoch's
    frames are drawn while this one's are processed
    (:class:`~tpods_vision.closedloop.runner.ClosedLoopRunner`, ``pipeline``).
    """

    #: after the first epoch, ask the source for the observer's cameras only (a source
    #: whose ``frames_at`` takes ``cameras=``, as the renderer's: the same bits for
    #: each image, and nothing else of the frame set is read here); False: every
    #: camera of every module is drawn each epoch (the default)
    observer_cameras_only: bool = False
    #: take the frames from a source with ``frames_deferred`` (the renderer's) as a
    #: pending frame set: :meth:`capture` returns once the cameras are rasterised and
    #: :meth:`process` (the worker thread, pipelined) waits for the images to form,
    #: so the loop's own thread goes on meanwhile; the same images (False: capture
    #: waits for them, as before)
    defer_formation: bool = True
    #: with ``defer_formation``: ask the source for the ground truth of the observer's
    #: cameras only (the corner errors read no other; the images and every camera's
    #: truth that is computed are the same bits; False: every camera's truth)
    observer_truth_only: bool = True

    def __init__(self, source: FrameSource, estimator: PoseEstimator, observer: int,
                 keep_images: bool = True):
        self.source = source
        self.estimator = estimator
        self.observer = observer
        self.keep_images = keep_images
        self._worker: ThreadPoolExecutor | None = None
        self._observer_cams: tuple[str, ...] | None = None
        self._truth_cams: tuple[str, ...] | None = None   # the observer's camera names
        # the corner-error helper's module (_corner_sq) loaded while the loop is set
        # up, not in its first epoch (~10 ms); imported here, it imports this module
        import tpods_vision.closedloop.sensing  # noqa: F401

    def __call__(self, t: float, predicted: Mapping[int, np.ndarray] | None = None
                 ) -> tuple[list[PoseMeasurement], VisionInfo]:
        fs, render_s = self.capture(t)
        return self.process(fs, predicted, render_s)

    def capture(self, t: float) -> tuple[FrameSet | PendingFrames, float]:
        """The frame set at ``t`` and the wall time it took [s] (the frame source's
        thread: a GL renderer stays on the thread that owns its context). With
        ``defer_formation`` and a source that has ``frames_deferred``, a pending frame
        set (an object with ``result() -> FrameSet``) that :meth:`process` resolves;
        with ``observer_truth_only`` its ground truth is the observer's cameras'
        (what :meth:`process` reads) from the second epoch on."""
        t0 = time.perf_counter()
        subset = self._observer_cams if self.observer_cameras_only else None
        deferred = getattr(self.source, "frames_deferred", None) \
            if self.defer_formation else None
        if self._truth_cams is None or (self.observer_cameras_only
                                        and self._observer_cams is None):
            deferred = None            # the first epoch: the names from its frame set
        if deferred is not None:
            fs = deferred(t, cameras=subset or None,
                          truth_cameras=self._truth_cams if self.observer_truth_only
                          else None)
        elif subset:
            fs = self.source.frames_at(t, cameras=subset)
        else:
            fs = self.source.frames_at(t)
            if self._observer_cams is None and self.observer_cameras_only:
                self._observer_cams = _subset_names(self.source, fs, self.observer)
        if self._truth_cams is None:
            self._truth_cams = tuple(f.camera for f in fs.for_module(self.observer))
        return fs, time.perf_counter() - t0

    def process(self, fs: FrameSet | PendingFrames,
                predicted: Mapping[int, np.ndarray] | None = None,
                render_s: float = 0.0) -> tuple[list[PoseMeasurement], VisionInfo]:
        """Detection and PnP of a captured frame set (any one thread at a time: the
        estimator keeps its tracking state between epochs). A pending frame set is
        waited for first (that wait is added to ``render_s``)."""
        if not isinstance(fs, FrameSet):
            pending = fs
            fs = pending.result()
            render_s += float(getattr(pending, "wait_s", 0.0))
        meas = self.estimator.estimate(fs, self.observer, predicted or None)
        timing = self.estimator.last_timing
        dets = self.estimator.last_detections
        images = corners = None
        corner_sq = _corner_sq(fs, dets)
        if self.keep_images:
            images = {f.camera: f.image for f in fs.for_module(self.observer)}
            corners = {cam: [(d.tag_id, np.asarray(d.corners_px)) for d in ds]
                       for cam, ds in dets.items()}
        return meas, VisionInfo(render_s=render_s, detect_s=timing.detection_s,
                                pnp_s=timing.pnp_s,
                                detections={cam: len(d) for cam, d in dets.items()},
                                images=images, detection_corners=corners,
                                corner_sq=corner_sq)

    def submit(self, fs: FrameSet, predicted: Mapping[int, np.ndarray] | None = None,
               render_s: float = 0.0) -> Future:
        """:meth:`process` on this sensor's worker thread (one: epochs in order); the
        future's result is ``(measurements, VisionInfo)``, the same bits as
        :meth:`process` here (detection and PnP see the same frames and prediction)."""
        if self._worker is None:
            self._worker = ThreadPoolExecutor(max_workers=1,
                                              thread_name_prefix="tpods-vision")
        return self._worker.submit(self.process, fs, predicted, render_s)

    def close(self) -> None:
        """Stop the worker thread (idempotent; :meth:`submit` starts a new one)."""
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def release(self) -> None:
        """:meth:`close`, and free the frame source's resources if it has a
        ``release`` (the renderer's GL objects and threads): the end of the sensor's
        run (``ClosedLoopRunner.run``); it cannot capture afterwards."""
        self.close()
        release = getattr(self.source, "release", None)
        if release is not None:
            release()


def _subset_names(source, fs: FrameSet, observer: int) -> tuple[str, ...]:
    """The observer's camera names, if ``source.frames_at`` takes ``cameras=`` (else
    an empty tuple: every camera is drawn)."""
    import inspect

    try:
        takes = "cameras" in inspect.signature(source.frames_at).parameters
    except (TypeError, ValueError):
        takes = False
    return tuple(f.camera for f in fs.for_module(observer)) if takes else ()


def _corner_sq(fs, dets) -> tuple[float, ...]:
    """Squared corner errors [px^2] of the detections against the frame set's truth."""
    if not fs.truth:
        return ()
    from tpods_vision.closedloop.sensing import truth_corners

    out: list[float] = []
    for cam, ds in dets.items():
        truth = truth_corners(fs.truth, cam)
        for d in ds:
            if d.tag_id in truth:
                out.extend(np.sum((np.asarray(d.corners_px) - truth[d.tag_id]) ** 2, axis=1))
    return tuple(float(v) for v in out)
