"""A :class:`tpods_vision.vision.frames.FrameSource` backed by the renderer."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from tpods_vision.vision.frames import FrameSet

from .renderer import Renderer
from .scene import SceneConfig, propagate_planar

SceneFn = Callable[[float], SceneConfig]
#: Module poses over time: t [s] -> true states (K, 6) (x, y, psi, u, v, r), SI units.
PosesFn = Callable[[float], np.ndarray]


class RenderedFrameSource:
    """Renders every camera of a scene on request: ``frames_at(t) -> FrameSet``.

    Parameters
    ----------
    renderer : Renderer
        Created once (GL resources are reused across frames).
    scene_fn : callable ``t [s] -> SceneConfig``, or a SceneConfig
        The scene at time t (module states at t). A plain SceneConfig is advanced at
        constant body velocities from t = 0 (:func:`constant_velocity`).

    Notes
    -----
    Noise is seeded from the scene seed and ``t`` (see :meth:`Renderer.render`), so
    ``frames_at(t)`` returns the same bits every time it is called with the same t,
    whatever the order of calls or the number of worker processes.
    """

    def __init__(self, renderer: Renderer, scene_fn: SceneFn | SceneConfig):
        self.renderer = renderer
        self.scene_fn: SceneFn = (constant_velocity(scene_fn)
                                  if isinstance(scene_fn, SceneConfig) else scene_fn)

    @classmethod
    def from_poses(cls, renderer: Renderer, scene: SceneConfig,
                   poses_fn: PosesFn) -> RenderedFrameSource:
        """A source drawing ``scene`` with the module states ``poses_fn(t)`` at each t
        (:func:`posed_scene`): the one interface through which a simulation's ground
        truth (e.g. the closed loop's :meth:`LoopState.truth_at`) reaches the renderer.
        The renderer's one-off resources for ``scene`` are built now
        (:meth:`Renderer.prepare`: the same bits, sooner)."""
        renderer.prepare(scene)
        return cls(renderer, posed_scene(scene, poses_fn))

    def frames_at(self, t: float, cameras: Iterable[str] | None = None) -> FrameSet:
        """Images of all cameras of all modules at time ``t`` [s], with ``truth``;
        ``cameras``: only these (same bits as in the full set, see Renderer.render)."""
        return self.renderer.render(self.scene_fn(float(t)), float(t),
                                    cameras=cameras).frameset

    def frames_deferred(self, t: float, cameras: Iterable[str] | None = None,
                        truth_cameras: Iterable[str] | None = None) -> DeferredFrames:
        """:meth:`frames_at` whose images finish forming in the background
        (:meth:`Renderer.render_deferred`): this thread returns once the cameras are
        rasterised; ``result()`` (any thread) waits for the images: the same bits.
        ``truth_cameras``: the ground truth of these cameras only (None: of all)."""
        return DeferredFrames(self.renderer.render_deferred(
            self.scene_fn(float(t)), float(t), cameras=cameras,
            truth=True if truth_cameras is None else tuple(truth_cameras)))

    def release(self) -> None:
        """Free the renderer's GL objects and threads (:meth:`Renderer.release`): the
        source cannot draw afterwards. The closed loop calls it when its run ends."""
        self.renderer.release()

    def frames_iter(self, times: Iterable[float]) -> Iterator[FrameSet]:
        """Frame sets at ``times`` in order, pipelined (:meth:`Renderer.render_iter`);
        each is bit-identical to ``frames_at(t)``. Only for scene functions that do not
        depend on earlier frames (e.g. open-loop replays, datasets)."""
        items = ((self.scene_fn(float(t)), float(t)) for t in times)
        for res in self.renderer.render_iter(items):
            yield res.frameset


class DeferredFrames:
    """A frame set still forming (:meth:`RenderedFrameSource.frames_deferred`):
    ``result()`` waits for it and gives the FrameSet; ``wait_s`` the wall time that
    wait took [s] (0 before it)."""

    def __init__(self, pending):
        self._pending = pending
        self.wait_s = 0.0

    def result(self) -> FrameSet:
        t0 = time.perf_counter()
        fs = self._pending.result().frameset
        self.wait_s += time.perf_counter() - t0
        return fs


def constant_velocity(scene: SceneConfig, t0: float = 0.0) -> SceneFn:
    """Scene function moving each module of ``scene`` (its states at ``t0``) at constant
    body velocities (exact SE(2) exponential, :func:`rendering.scene.propagate_planar`)."""
    states = scene.states()

    def fn(t: float) -> SceneConfig:
        new = states.copy()
        for k, s in enumerate(states):
            new[k, :3] = propagate_planar(s, t - t0)[0]
        return scene.with_states(new)

    return fn


def posed_scene(scene: SceneConfig, poses_fn: PosesFn) -> SceneFn:
    """Scene function drawing ``scene`` (its geometry, lighting, seed) with the module
    states ``poses_fn(t)`` (K, 6), K the number of modules of ``scene``; a wrong shape
    or a non-finite state raises ``ValueError`` naming the time."""
    k = len(scene.modules)

    def fn(t: float) -> SceneConfig:
        states = np.asarray(poses_fn(t), dtype=np.float64)
        if states.shape != (k, 6):
            raise ValueError(f"scene poses at t={t!r} s: expected module states ({k}, 6), "
                             f"got shape {states.shape}")
        if not np.all(np.isfinite(states)):
            raise ValueError(f"scene poses at t={t!r} s: non-finite module state {states}")
        return scene.with_states(states)

    return fn
