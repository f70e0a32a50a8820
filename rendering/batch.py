"""Batched rendering of a swarm: every camera of every module in one call per epoch.

:class:`BatchRenderer` drives one :class:`~tpods_vision.rendering.renderer.Renderer`
(its GL context, programs, meshes, textures and atlas framebuffers are created once and
reused): the module states of all N modules (an (N, 6) array, as the batched dynamics
hold them) go in, one ``Renderer.render`` call rasterises all 4N cameras into one atlas
with one read-back, and the images come out grouped per module.

``cull = "no-tags"`` renders only the cameras that have at least one other module's
tag in view by ground truth (the projection path's
:class:`~tpods_vision.vision.sensing.projection.CornerProjector`, tested against the
renderer's own truth). Each rendered image is the same bits as in the full render
(``Renderer.render(cameras=...)``: same atlas tile, noise stream and exposure
instants); a culled camera would have given no detection except a false one (the
detector never decodes a tag id in an image without tags), so it is a simulation-cost
option for swarm studies, not a sensor effect. Default "none".
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from tpods_vision.vision.frames import CameraFrame, FrameSet

from .renderer import Renderer
from .scene import ModuleState, SceneConfig

CULL = ("none", "no-tags")


@dataclass(frozen=True)
class BatchFrames:
    """One epoch of a batched render.

    Attributes
    ----------
    frameset : FrameSet
        Every rendered camera (with the renderer's ground truth).
    by_module : tuple of tuple of CameraFrame
        The rendered frames of module k at index k.
    rendered : int
        Cameras drawn (4N without culling).
    render_s : float
        Wall time of the call [s].
    """

    frameset: FrameSet
    by_module: tuple[tuple[CameraFrame, ...], ...]
    rendered: int
    render_s: float


class BatchRenderer:
    """All cameras of N modules per call, from an (N, 6) state array.

    Parameters
    ----------
    renderer : Renderer
        Created once; its configuration (resolution, sensor, optics) applies.
    scene : SceneConfig
        Table, light, seed; its module list is replaced by the states of each call.
    cull : {"none", "no-tags"}
        See the module docstring.
    """

    def __init__(self, renderer: Renderer, scene: SceneConfig, cull: str = "none"):
        if cull not in CULL:
            raise ValueError(f"cull must be one of {CULL}, got {cull!r}")
        self.renderer = renderer
        self.scene = scene
        self.cull = cull
        self._projector = None
        self._n = -1

    def _scene(self, states: np.ndarray) -> SceneConfig:
        if len(self.scene.modules) != len(states):
            mods = tuple(ModuleState.from_state(s) for s in states)
            return replace(self.scene, modules=mods)
        return self.scene.with_states(states)

    def _visible_cameras(self, states: np.ndarray) -> list[str]:
        from tpods_vision.vision.sensing.projection import CornerProjector, ProjectionConfig

        n = len(states)
        if self._projector is None or self._n != n:
            r = self.renderer
            self._projector = CornerProjector(
                n, r.intrinsics, r.module.rig, r.module.edge_m, self.scene.seed,
                ProjectionConfig(min_side_px=0.0, max_view_angle_deg=90.0,
                                 near_m=r.cfg.near_m))
            self._n = n
        pt = self._projector.project(states)
        cams = self._projector.cameras
        return [cams[i].name for i in sorted(set(pt.camera[~pt.occluded].tolist()))]

    def render(self, states: np.ndarray, t: float, cameras: Sequence[str] | None = None,
               truth: bool = True) -> BatchFrames:
        """Render every (or every non-culled) camera at time ``t`` [s] with the module
        states (N, 6) (x, y, psi [rad], u, v, r [rad/s]). ``cameras``: only these
        (and, with culling, only those of them in view of a tag); each image the same
        bits as in the render of all cameras. ``truth`` False: no ground truth
        (``frameset.truth`` None; same images)."""
        states = np.asarray(states, dtype=np.float64).reshape(-1, 6)
        t0 = time.perf_counter()
        cams = None if cameras is None else list(cameras)
        if self.cull == "no-tags":
            seen = self._visible_cameras(states)
            cams = seen if cams is None else [c for c in cams if c in set(seen)]
        if cams is not None and not cams:
            fs = FrameSet(float(t), (), None)
        else:
            fs = self.renderer.render(self._scene(states), float(t), cameras=cams,
                                      truth=truth).frameset
        by = [[] for _ in range(len(states))]
        for f in fs.frames:
            by[f.module].append(f)
        return BatchFrames(fs, tuple(tuple(b) for b in by), len(fs.frames),
                           time.perf_counter() - t0)


class BatchFrameSource:
    """A frame source (``frames_at(t, cameras=...)``, as
    :class:`~tpods_vision.rendering.source.RenderedFrameSource`) over a
    :class:`BatchRenderer`: the module states come from ``poses_fn(t)`` (N, 6) (the loop's
    ground truth, checked finite and of the scene's shape); ``truth`` False renders
    without ground truth (same images). Frames are the same bits as
    ``RenderedFrameSource.from_poses(renderer, scene, poses_fn).frames_at(t, cameras)``
    (tests/test_swarm_render_speed.py)."""

    def __init__(self, batch: BatchRenderer, poses_fn, truth: bool = True):
        self.batch, self.poses_fn, self.truth = batch, poses_fn, bool(truth)
        self.last: BatchFrames | None = None

    def frames_at(self, t: float, cameras: Sequence[str] | None = None) -> FrameSet:
        """The frame set of the cameras (all: None) at ``t`` [s]."""
        k = len(self.batch.scene.modules)
        states = np.asarray(self.poses_fn(float(t)), dtype=np.float64)
        if states.shape != (k, 6):
            raise ValueError(f"scene poses at t={t!r} s: expected module states ({k}, 6), "
                             f"got shape {states.shape}")
        if not np.all(np.isfinite(states)):
            raise ValueError(f"scene poses at t={t!r} s: non-finite module state {states}")
        self.last = self.batch.render(states, float(t), cameras=cameras, truth=self.truth)
        return self.last.frameset
