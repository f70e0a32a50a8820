"""Sensors of the N-module loop: one call per sensing epoch for all observers.

A swarm sensor is a callable ``sensor(t, predicted) -> SwarmSensing``:

* ``t``: capture time [s] (the loop's present; ground truth reaches a simulated sensor
  only through the ``truth_at`` function its factory received);
* ``predicted``: ``{observer: {target: T_o_t (4, 4)}}``, the observers' filter
  predictions (to place detection windows; may be empty);
* returns the pose measurements of every observer (``{observer: [PoseMeasurement]}``,
  each with its ``target`` module index) and what the epoch cost per stage.

:class:`RenderedSwarmSensor` renders the observers' cameras in one call per epoch
(``Renderer.render(cameras=...)``) and runs detection and PnP per observer;
:class:`MocapSwarmSensor` is the paper's motion capture (every module's pose plus white
noise, once per epoch, relative poses formed per pair). A corner-projection sensor
plugs in with the same call shape (factory ``truth_at -> sensor``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from tpods_vision.closedloop.relative import mocap_relative
from tpods_vision.vision.measurement import PoseCandidate, PoseMeasurement

TruthFn = Callable[[float], np.ndarray]
Predicted = Mapping[int, Mapping[int, np.ndarray]]


@dataclass
class SwarmSensing:
    """One epoch of all observers' sensing.

    Attributes
    ----------
    measurements : {observer: [PoseMeasurement]}
    render_s, detect_s, pnp_s : float
        Wall time of image synthesis, detection and PnP over all observers [s].
    detections : {camera: int}
        Tags detected per camera (observers' cameras).
    cameras : int
        Camera images produced this epoch.
    """

    measurements: dict[int, list[PoseMeasurement]]
    render_s: float = 0.0
    detect_s: float = 0.0
    pnp_s: float = 0.0
    detections: dict[str, int] = field(default_factory=dict)
    cameras: int = 0


class MocapSwarmSensor:
    """Motion capture: every module's world pose + N(0, diag(s_p^2, s_p^2, s_psi^2)) once
    per epoch; the relative pose of each (observer, target) pair from the two noisy
    poses, with its first-order covariance (closedloop.relative.mocap_relative). The
    pairs share the modules' noise draws (one capture per epoch), as a real system."""

    def __init__(self, truth_at: TruthFn, pairs: Mapping[int, Sequence[int]],
                 pos_std_m: float, yaw_std_rad: float, rng: np.random.Generator):
        self.truth_at, self.pairs = truth_at, {k: tuple(v) for k, v in pairs.items()}
        self.sp, self.sy, self.rng = float(pos_std_m), float(yaw_std_rad), rng

    def __call__(self, t: float, predicted: Predicted | None = None) -> SwarmSensing:
        t0 = time.perf_counter()
        s = self.truth_at(t)
        noisy = s[:, :3] + self.rng.standard_normal((s.shape[0], 3)) * \
            np.array([self.sp, self.sp, self.sy])
        out: dict[int, list[PoseMeasurement]] = {}
        for o, targets in self.pairs.items():
            ms = []
            for tg in targets:
                rel, cov = mocap_relative(noisy[o], noisy[tg], self.sp, self.sy)
                cand = PoseCandidate(T_o_t=np.eye(4), cov6=np.eye(6), planar=rel, cov3=cov,
                                     reproj_rms_px=0.0)
                ms.append(PoseMeasurement(t=t, target=tg, kind="rig", candidates=(cand,),
                                          n_tags=0, cameras=("mocap",)))
            out[o] = ms
        return SwarmSensing(out, pnp_s=time.perf_counter() - t0)


class RenderedSwarmSensor:
    """Rendered cameras -> AprilTag detection -> PnP for every observer.

    Parameters
    ----------
    source : RenderedFrameSource (or any source with ``frames_at(t, cameras=...)``)
    estimators : {observer: PoseEstimator}
        One pose stage per observer (its own detection windows and last poses).
    cameras : list of str
        The observers' camera names ("m{i}/{face}"), rendered each epoch.
    allowed : {observer: set of targets}
        Targets each observer tracks (``sees``); other measurements are dropped.
    workers : int
        Threads that run the observers' pose stages side by side (1: in this thread).
        Observer ``o`` (the k-th in sorted order) always runs in worker ``k % workers``
        and each worker's estimators own their native AprilTag detectors
        (``make_tracker(instance=w)``), so no detector or estimator is ever used by two
        threads at once. Each observer's stage reads only its own frames and state, so
        the measurements are the same bits for any ``workers`` (tests/test_swarm_render
        _speed.py). What runs in parallel: the native AprilTag search and the compiled
        whole-tag fit (both release the GIL), OpenCV and NumPy kernels.

    The epoch's ``detect_s`` and ``pnp_s`` are wall time: with ``workers`` > 1, the
    parallel section's elapsed time split in the ratio of the per-observer sums.
    """

    def __init__(self, source, estimators: Mapping[int, object], cameras: Sequence[str],
                 allowed: Mapping[int, set[int]], workers: int = 1):
        if int(workers) < 1:
            raise ValueError(f"workers: expected at least 1, got {workers!r}")
        self.source, self.estimators = source, dict(estimators)
        self.cameras, self.allowed = list(cameras), {k: set(v) for k, v in allowed.items()}
        self.workers = int(workers)
        order = sorted(self.estimators)
        self.groups = [order[w::self.workers] for w in range(self.workers)]
        self.groups = [g for g in self.groups if g]
        self._pool = None
        if len(self.groups) > 1:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=len(self.groups),
                                            thread_name_prefix="swarm-pose")

    def _run_group(self, fs, observers: Sequence[int], predicted: Predicted | None):
        out = []
        for o in observers:
            est = self.estimators[o]
            pred = (predicted or {}).get(o) or None
            ms = est.estimate(fs, o, pred)
            out.append((o, ms, est.last_timing.detection_s, est.last_timing.pnp_s,
                        {cam: len(ds) for cam, ds in est.last_detections.items()}))
        return out

    def __call__(self, t: float, predicted: Predicted | None = None) -> SwarmSensing:
        t0 = time.perf_counter()
        fs = self.source.frames_at(t, cameras=self.cameras)
        t1 = time.perf_counter()
        out = SwarmSensing({}, render_s=t1 - t0, cameras=len(self.cameras))
        if self._pool is None:
            results = [r for g in self.groups for r in self._run_group(fs, g, predicted)]
        else:
            futs = [self._pool.submit(self._run_group, fs, g, predicted) for g in self.groups]
            results = [r for f in futs for r in f.result()]
        elapsed = time.perf_counter() - t1
        results.sort(key=lambda r: r[0])
        det = sum(r[2] for r in results)
        pnp = sum(r[3] for r in results)
        if self._pool is None:
            out.detect_s, out.pnp_s = det, pnp
        else:       # wall time of the parallel section, split like the per-observer sums
            share = det / (det + pnp) if det + pnp > 0 else 1.0
            out.detect_s, out.pnp_s = elapsed * share, elapsed * (1.0 - share)
        for o, ms, _, _, ncam in results:
            out.measurements[o] = [m for m in ms if m.target in self.allowed[o]]
            out.detections.update(ncam)
        return out

    def close(self) -> None:
        """Stop the worker threads (idempotent)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
