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

    batched_pnp : bool
        Detection per observer as above, then every observer's single-tag targets in one
        batched solve (:func:`tpods_vision.vision.pnp_batch.solve_single_batch`, its
        Levenberg-Marquardt compiled: the same steps as ``solve_single``, equal to
        rounding, not to the bit) and the other targets through each pose stage's
        ``solve``; each stage then remembers its poses as ``PoseEstimator.estimate``
        does. False (default): ``PoseEstimator.estimate`` per observer.

    The epoch's ``detect_s`` and ``pnp_s`` are wall time: with ``workers`` > 1, the
    parallel section's elapsed time split in the ratio of the per-observer sums.
    """

    def __init__(self, source, estimators: Mapping[int, object], cameras: Sequence[str],
                 allowed: Mapping[int, set[int]], workers: int = 1,
                 batched_pnp: bool = False):
        if int(workers) < 1:
            raise ValueError(f"workers: expected at least 1, got {workers!r}")
        self.source, self.estimators = source, dict(estimators)
        self.cameras, self.allowed = list(cameras), {k: set(v) for k, v in allowed.items()}
        self.workers = int(workers)
        self.batched_pnp = bool(batched_pnp)
        if self.batched_pnp:
            from tpods_vision.vision.pnp_batch import warm_up_compiled

            warm_up_compiled()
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
            if self.batched_pnp:        # detection only (PoseEstimator.estimate's part)
                frames = fs.for_module(o)
                t0 = time.perf_counter()
                dets = est.detect(frames, o, est.prediction(o, pred))
                obs = est.observations(frames, dets)
                est.last_detections = dets
                out.append((o, obs, time.perf_counter() - t0, 0.0,
                            {cam: len(ds) for cam, ds in dets.items()}, len(frames)))
                continue
            ms = est.estimate(fs, o, pred)
            out.append((o, ms, est.last_timing.detection_s, est.last_timing.pnp_s,
                        {cam: len(ds) for cam, ds in est.last_detections.items()}))
        return out

    def _solve_batched(self, results: list, t: float) -> list:
        """Observations -> measurements for every observer (``batched_pnp``)."""
        from tpods_vision.vision.pnp_batch import solve_single_batch
        from tpods_vision.vision.pose import StageTiming

        t0 = time.perf_counter()
        solved: dict[int, list[PoseMeasurement]] = {}
        batch: list[tuple[int, int, object]] = []
        pnp_cfgs = {id(e.cfg.pnp) for e in self.estimators.values()}
        for o, obs, *_ in results:
            est = self.estimators[o]
            if est.cfg.solver not in ("rig", "single") or len(pnp_cfgs) > 1:
                solved[o] = est.solve(obs, t)
                continue
            single = {k for k, v in obs.items() if est.cfg.solver == "single" or len(v) == 1}
            rest = {k: v for k, v in obs.items() if k not in single}
            batch += [(o, k, ob) for k in sorted(single) for ob in obs[k]]
            solved[o] = est.solve(rest, t) if rest else []
        if batch:
            cfg = self.estimators[batch[0][0]].cfg
            ms = solve_single_batch([b[2] for b in batch], cfg.pnp, t, [b[1] for b in batch],
                                    compiled=True)
            for (o, _, _), m in zip(batch, ms, strict=True):
                mx = self.estimators[o].cfg.max_ambiguity
                if mx >= 1.0 or m.ambiguity_ratio <= mx:      # PoseEstimator.solve's filter
                    solved[o].append(m)
        pnp_s = time.perf_counter() - t0
        n_obs = sum(len(v) for _, obs, *_ in results for v in obs.values()) or 1
        out = []
        for o, obs, det_s, _, ncam, n_frames in results:
            ms = sorted(solved[o], key=lambda m: m.target)
            share = pnp_s * sum(len(v) for v in obs.values()) / n_obs
            est = self.estimators[o]
            est.remember(o, ms)
            est.last_timing = StageTiming(det_s, share, n_frames)
            out.append((o, ms, det_s, share, ncam))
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
        pnp_batched = 0.0
        if self.batched_pnp:
            t2 = time.perf_counter()
            results = self._solve_batched(results, float(t))
            pnp_batched = time.perf_counter() - t2
        det = sum(r[2] for r in results)
        pnp = sum(r[3] for r in results)
        if self.batched_pnp:        # the parallel section detected only
            out.detect_s = det if self._pool is None else elapsed
            out.pnp_s = pnp_batched
        elif self._pool is None:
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
