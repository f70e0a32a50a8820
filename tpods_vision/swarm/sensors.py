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

import os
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


def _pose_stage(est, fs, o: int, predicted: Predicted | None, batched: bool) -> tuple:
    """One observer's pose stage on frame set ``fs``: with ``batched`` detection only
    (``PoseEstimator.estimate``'s part before PnP; the caller solves), returning
    (o, observations, detect_s, 0, detections per camera, frames, detections), else
    ``estimate`` (o, measurements, detect_s, pnp_s, detections per camera, frames,
    detections)."""
    pred = (predicted or {}).get(o) or None
    if batched:
        frames = fs.for_module(o)
        t0 = time.perf_counter()
        dets = est.detect(frames, o, est.prediction(o, pred))
        obs = est.observations(frames, dets)
        est.last_detections = dets
        return (o, obs, time.perf_counter() - t0, 0.0,
                {cam: len(ds) for cam, ds in dets.items()}, len(frames), dets)
    ms = est.estimate(fs, o, pred)
    return (o, ms, est.last_timing.detection_s, est.last_timing.pnp_s,
            {cam: len(ds) for cam, ds in est.last_detections.items()},
            est.last_timing.n_frames, est.last_detections)


def _proc_cpu_s(p) -> float:
    """A worker process's CPU time so far [s] (user + system, /proc/<pid>/stat; 0 when
    it cannot be read)."""
    try:
        with open(f"/proc/{p.proc.pid}/stat") as f:
            st = f.read().rsplit(")", 1)[1].split()
        return (int(st[11]) + int(st[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


class _ProcessGroup:
    """The pose stages of a group of observers in a worker process of their own.

    The worker (``python -c ... _worker_main()``, a fresh interpreter: nothing of the
    renderer or its GL context is inherited) receives pickled copies of the group's
    PoseEstimators once (their native AprilTag detectors re-created there, the same
    settings: the same output) and the whole-tag fit's cache sizes of this process
    (refine.reserve_model_cache: only the cost changes); per epoch it receives the
    group's frames, predictions and (``batched``) the poses the caller's solve
    remembered, runs :func:`_pose_stage` per observer in sorted order, the same code
    on the same inputs as a thread would (the same bits, tested), and sends the
    results back. Requests and replies are pickles on the worker's stdin and a
    duplicate of its stdout (its fd 1 then points to stderr, so a library's print
    cannot corrupt the stream)."""

    def __init__(self, estimators: Mapping[int, object], batched: bool):
        import pickle
        import subprocess
        import sys
        from pathlib import Path

        import tpods_vision
        from tpods_vision.vision.detection import refine

        env = dict(os.environ)
        root = str(Path(tpods_vision.__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        self._pickle = pickle
        self.observers = sorted(estimators)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "import signal; signal.signal(signal.SIGINT, signal."
                                   "SIG_IGN); from tpods_vision.swarm.sensors import "
                                   "_worker_main; _worker_main()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        self._send(("init", dict(estimators), bool(batched),
                    (refine._MODEL_PLANES_MAX, refine._UGRID_MAX_POINTS)))

    def _send(self, msg) -> None:
        try:
            self._pickle.dump(msg, self.proc.stdin, protocol=self._pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError) as e:
            raise RuntimeError(f"swarm pose worker (pid {self.proc.pid}) is gone: {e}") from None

    def reply(self):
        """The worker's next reply (raises RuntimeError with the worker's traceback)."""
        try:
            kind, payload = self._pickle.load(self.proc.stdout)
        except (EOFError, OSError) as e:
            raise RuntimeError(f"swarm pose worker (pid {self.proc.pid}) exited "
                               f"(status {self.proc.poll()}): {e!r}") from None
        if kind == "error":
            raise RuntimeError(f"swarm pose worker (pid {self.proc.pid}) failed:\n{payload}")
        return payload

    def submit(self, fs, predicted: Predicted | None, last: Mapping) -> None:
        """Start one epoch: the group's frames of ``fs``, their predictions and the
        remembered poses ``last`` {observer: poses or None}."""
        frames = {o: fs.for_module(o) for o in self.observers}
        pred = {o: (predicted or {}).get(o) for o in self.observers}
        self._send(("run", float(fs.t), frames, pred, dict(last)))

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self._send(("stop", None))
                self.proc.stdin.close()
                self.proc.wait(timeout=10)
            except (RuntimeError, OSError, ValueError):
                pass
            finally:
                if self.proc.poll() is None:
                    self.proc.kill()
                    self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except (OSError, ValueError):
                pass


def _worker_main() -> None:
    """The loop of a :class:`_ProcessGroup` worker (stdin: requests, fd 1: replies)."""
    import pickle
    import signal
    import sys
    import traceback

    from tpods_vision.vision.detection import refine
    from tpods_vision.vision.frames import FrameSet

    signal.signal(signal.SIGINT, signal.SIG_IGN)    # Ctrl-C is the parent's to handle
    # (also set before the imports, in the command line of _ProcessGroup)
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    inp = sys.stdin.buffer

    def reply(kind, payload) -> None:
        pickle.dump((kind, payload), out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()

    ests, batched = None, False
    while True:
        try:
            msg = pickle.load(inp)
        except EOFError:
            return
        try:
            if msg[0] == "stop":
                return
            if msg[0] == "init":
                _, ests, batched, (tags, points) = msg
                refine.reserve_model_cache(tags, grid_points=points)
                if ests:
                    ests[min(ests)].warm_up()
                reply("ok", None)
                continue
            _, t, frames, pred, last = msg
            for o, poses in last.items():
                ests[o].set_last_poses(o, poses)
            c0 = time.process_time()
            res = [_pose_stage(ests[o], FrameSet(t, frames[o], None), o, pred, batched)
                   for o in sorted(frames)]
            reply("ok", (res, time.process_time() - c0))
        except Exception:   # noqa: BLE001 - sent to the parent, which raises it
            reply("error", traceback.format_exc())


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

    processes : bool
        With ``workers`` > 1: the first group runs in this thread and every other group
        in a worker process of its own (:class:`_ProcessGroup`), instead of threads.
        Threads share the interpreter's lock, so the pose stages' Python and
        small-array NumPy work (the edge fit, the fit's set-up, the ROI logic: about
        half of detection) runs one group at a time; processes run it side by side, at
        the cost of sending each epoch's frames to the workers (pickled, ~77 kB a QVGA
        frame) and starting them (about 2 s, once). The same code on the same inputs:
        the same bits as threads (tests). The estimators given stay in this process
        (the first group's detect here; the others' are used for the batched solve and
        their copies in the workers detect).

    The epoch's ``detect_s`` and ``pnp_s`` are wall time: with ``workers`` > 1, the
    parallel section's elapsed time split in the ratio of the per-observer sums.
    """

    def __init__(self, source, estimators: Mapping[int, object], cameras: Sequence[str],
                 allowed: Mapping[int, set[int]], workers: int = 1,
                 batched_pnp: bool = False, processes: bool = False):
        if int(workers) < 1:
            raise ValueError(f"workers: expected at least 1, got {workers!r}")
        self.source, self.estimators = source, dict(estimators)
        self._stopped_cpu_s = 0.0          # CPU of worker processes already stopped [s]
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
        self._procs: list[_ProcessGroup] = []
        self.processes = bool(processes) and len(self.groups) > 1
        #: with processes, the sums over epochs of the busiest worker's and of all
        #: workers' CPU time in the pose stages [s] (the busiest one bounds the
        #: parallel section's wall time from below on free cores)
        self.pool_cpu_max_s = self.pool_cpu_sum_s = 0.0
        #: this thread's CPU time in those sections (sending frames, taking replies) [s]
        self.pool_main_cpu_s = 0.0
        if self.processes:
            try:
                for g in self.groups[1:]:   # all start, then all are waited for
                    self._procs.append(_ProcessGroup({o: self.estimators[o] for o in g},
                                                     self.batched_pnp))
                self.estimators[self.groups[0][0]].warm_up()    # while they start
                for p in self._procs:
                    p.reply()
            except BaseException:
                self.close()
                raise
        elif len(self.groups) > 1:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=len(self.groups),
                                            thread_name_prefix="swarm-pose")

    def _run_group(self, fs, observers: Sequence[int], predicted: Predicted | None):
        return [_pose_stage(self.estimators[o], fs, o, predicted, self.batched_pnp)
                for o in observers]

    def _run_processes(self, fs, predicted: Predicted | None) -> list:
        """The first group's pose stages in this thread, every other group's in its
        worker process at the same time (see ``processes``)."""
        c0 = time.thread_time()
        for p in self._procs:
            last = {o: self.estimators[o].last_poses(o) for o in p.observers} \
                if self.batched_pnp else {}
            p.submit(fs, predicted, last)
        c1 = time.thread_time()
        local, err = [], None
        try:
            local = self._run_group(fs, self.groups[0], predicted)
        except Exception as e:  # noqa: BLE001 - raised once the workers have replied
            err = e
        c2 = time.thread_time()
        replies = []
        for p in self._procs:       # every reply is taken (the streams stay in step)
            try:
                replies.append(p.reply())
            except RuntimeError as e:
                err = err or e
        if err is not None:
            raise err
        cpu = [c2 - c1] + [c for _, c in replies]
        self.pool_cpu_max_s += max(cpu)
        self.pool_cpu_sum_s += sum(cpu)
        remote = [r for res, _ in replies for r in res]
        for r in remote:        # this process's copies see what the workers detected
            self.estimators[r[0]].last_detections = r[6]
        self.pool_main_cpu_s += (c1 - c0) + (time.thread_time() - c2)
        return local + remote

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
        for o, obs, det_s, _, ncam, n_frames, _ in results:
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
        if self._procs:
            results = self._run_processes(fs, predicted)
        elif self._pool is None:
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
        parallel = self._pool is not None or bool(self._procs)
        if self.batched_pnp:        # the parallel section detected only
            out.detect_s = elapsed if parallel else det
            out.pnp_s = pnp_batched
        elif not parallel:
            out.detect_s, out.pnp_s = det, pnp
        else:       # wall time of the parallel section, split like the per-observer sums
            share = det / (det + pnp) if det + pnp > 0 else 1.0
            out.detect_s, out.pnp_s = elapsed * share, elapsed * (1.0 - share)
        for o, ms, _, _, ncam, *_ in results:
            out.measurements[o] = [m for m in ms if m.target in self.allowed[o]]
            out.detections.update(ncam)
        return out

    def worker_cpu_s(self) -> float:
        """CPU time [s] the worker processes used so far (user + system, from
        /proc/<pid>/stat; 0 without processes or without /proc). This process's
        ``time.process_time()`` does not include it. Workers already stopped
        (:meth:`close`) count with the CPU they had used when they were stopped."""
        return self._stopped_cpu_s + sum(map(_proc_cpu_s, self._procs))

    def close(self) -> None:
        """Stop the worker threads or processes (idempotent)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        procs, self._procs = self._procs, []
        self._stopped_cpu_s += sum(map(_proc_cpu_s, procs))  # idle now: all but final
        for p in procs:
            p.close()

    def release(self) -> None:
        """:meth:`close`, then the frame source's resources freed (the renderer's GL
        objects: ~45 MB a run otherwise kept by a process that runs many); the swarm
        runner calls it when its run ends."""
        self.close()
        release = getattr(self.source, "release", None)
        if release is not None:
            release()

    def __del__(self):
        try:
            self.close()
        except Exception:   # noqa: BLE001 - interpreter shutdown
            pass
