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

``cull = "no-modules"`` skips only cameras whose view provably holds no other module:
at every instant of the exposure, each other module's bounding sphere lies wholly
beyond one of the tile's side planes or the near plane (the test of the renderer's
still-camera reuse, with the sphere grown by the most the module can move relative to
the camera in half an exposure), so the tile holds the table alone. Such an image has
no tag in it; a detector that finds no tag in a table-only image
(tests/test_swarm_render_speed.py checks the shipped swarm scenarios and the convoys:
every culled camera's real image gives no detection) then gives the same (empty)
result on the placeholder. Not with distractors on the table (they are drawn into
table-only tiles) nor the rolling shutter: then nothing is culled.

With ``placeholders`` (:meth:`BatchRenderer.render`), a culled camera still appears in
the frame set, with a uniform (flat) image: a detector returns nothing for it at once
and a per-camera search schedule (the ROI tracker's full-search counter) advances as
with the real image, so downstream state is the same bits.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from tpods_vision.geometry import invert
from tpods_vision.vision.frames import CameraFrame, FrameSet

from .renderer import Renderer
from .scene import ModuleState, SceneConfig, module_pose

CULL = ("none", "no-tags", "no-modules")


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
    culled : tuple of str
        Cameras not drawn (placeholders in the frame set, if asked for).
    render_s : float
        Wall time of the call [s].
    """

    frameset: FrameSet
    by_module: tuple[tuple[CameraFrame, ...], ...]
    rendered: int
    render_s: float
    culled: tuple[str, ...] = ()


class BatchRenderer:
    """All cameras of N modules per call, from an (N, 6) state array.

    Parameters
    ----------
    renderer : Renderer
        Created once; its configuration (resolution, sensor, optics) applies.
    scene : SceneConfig
        Table, light, seed; its module list is replaced by the states of each call.
    cull : {"none", "no-tags", "no-modules"}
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
        self._flat: np.ndarray | None = None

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

    def _cameras_without_modules(self, states: np.ndarray, names: list[str] | None
                                 ) -> set[str]:
        """Names of the cameras (of ``names``; None: all) whose tile provably holds no
        other module at any exposure instant (module docstring). The instants lie
        within ``h`` = exposure / 2 of the frame time (the renderer's midpoint rule);
        in that time a module moving at constant body velocities travels at most
        ``h |(u, v)|``, and in the observer's body frame (where its cameras' frusta are
        fixed) another module's centre moves at most ``h (s_m + s_o) + h |r_o| (d +
        h (s_m + s_o))`` (``s`` speeds, ``r_o`` the observer's yaw rate, ``d`` their
        distance): the bounding sphere at the frame time, grown by that, must lie wholly
        beyond a side plane of the tile or the near plane. Empty with distractors on
        the table or the rolling shutter on (its instants span the readout)."""
        r = self.renderer
        scene = self._scene(states)
        if getattr(scene, "distractors", ()) or r.cfg.optics.rolling_shutter.enabled:
            return set()
        cams = r.cameras(scene)
        sel = None if names is None else set(names)
        want = [i for i, c in enumerate(cams) if sel is None or c.name in sel]
        K = len(states)
        if not want or K < 2:
            return {cams[i].name for i in want}
        edge = r.module.edge_m
        T_w_b = np.array([module_pose(st, edge) for st in states])
        h = 0.5 * max(float(r.cfg.sensor.exposure_s), 0.0)
        speed = np.hypot(states[:, 3], states[:, 4])
        x0, x1, y0, y1 = r._optics_for(r.intrinsics)[2]
        planes = np.array([[1.0, 0.0, -x0], [-1.0, 0.0, x1], [0.0, 1.0, -y0],
                           [0.0, -1.0, y1]])
        planes /= np.linalg.norm(planes, axis=1, keepdims=True)
        radius = 0.5 * np.sqrt(3.0) * edge * 1.02 + 1e-3     # cube, tags, LEDs inside
        near = r.cfg.near_m
        centres = T_w_b[:, :3, 3]
        out = set()
        for i in want:
            cam = cams[i]
            o = cam.module
            T_c_w = invert(T_w_b[o] @ cam.T_b_c_true)
            p = centres @ T_c_w[:3, :3].T + T_c_w[:3, 3]               # (K, 3)
            d = np.linalg.norm(centres[:, :2] - centres[o, :2], axis=1)
            move = h * (speed + speed[o])
            grow = radius + move + h * abs(float(states[o, 5])) * (d + move) + 1e-6
            beyond = (p[:, 2] < near - grow) | np.any(p @ planes.T < -grow[:, None],
                                                      axis=1)
            beyond[o] = True
            if np.all(beyond):
                out.add(cam.name)
        return out

    def render(self, states: np.ndarray, t: float, cameras: Sequence[str] | None = None,
               truth: bool = True, placeholders: bool = False) -> BatchFrames:
        """Render every (or every non-culled) camera at time ``t`` [s] with the module
        states (N, 6) (x, y, psi [rad], u, v, r [rad/s]). ``cameras``: only these
        (and, with culling, only those not culled); each image the same bits as in the
        render of all cameras. ``truth`` False: no ground truth (``frameset.truth``
        None; same images). ``placeholders``: culled cameras appear with a flat image
        (module docstring), in the renderer's camera order."""
        states = np.asarray(states, dtype=np.float64).reshape(-1, 6)
        t0 = time.perf_counter()
        asked = None if cameras is None else list(cameras)
        cams = asked
        culled: list[str] = []
        if self.cull == "no-tags":
            seen = set(self._visible_cameras(states))
            every = [c.name for c in self.renderer.cameras(self._scene(states))] \
                if asked is None else asked
            cams = [c for c in every if c in seen]
            culled = [c for c in every if c not in seen]
        elif self.cull == "no-modules":
            empty = self._cameras_without_modules(states, asked)
            if empty:
                every = [c.name for c in self.renderer.cameras(self._scene(states))] \
                    if asked is None else asked
                cams = [c for c in every if c not in empty]
                culled = [c for c in every if c in empty]
        if cams is not None and not cams:
            fs = FrameSet(float(t), (), None)
        else:
            fs = self.renderer.render(self._scene(states), float(t), cameras=cams,
                                      truth=truth).frameset
        rendered = len(fs.frames)
        if placeholders and culled:
            fs = self._with_placeholders(fs, states, float(t), set(culled))
        by = [[] for _ in range(len(states))]
        for f in fs.frames:
            by[f.module].append(f)
        return BatchFrames(fs, tuple(tuple(b) for b in by), rendered,
                           time.perf_counter() - t0, tuple(culled))

    def _with_placeholders(self, fs: FrameSet, states: np.ndarray, t: float,
                           culled: set[str]) -> FrameSet:
        r = self.renderer
        intr = r.intrinsics
        if self._flat is None or self._flat.shape[:2] != (intr.height, intr.width):
            shape = (intr.height, intr.width) if r.cfg.sensor.color == "gray" \
                else (intr.height, intr.width, 3)
            self._flat = np.zeros(shape, dtype=np.uint8)
            self._flat.flags.writeable = False
        have = {f.camera: f for f in fs.frames}
        frames = []
        for cam in r.cameras(self._scene(states)):
            if cam.name in have:
                frames.append(have[cam.name])
            elif cam.name in culled:
                frames.append(CameraFrame(module=cam.module, camera=cam.name,
                                          image=self._flat, t=t, intrinsics=intr,
                                          T_b_c=cam.T_b_c_nominal.copy()))
        return FrameSet(fs.t, tuple(frames), fs.truth)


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

    def release(self) -> None:
        """Free the renderer's GL objects and threads (``Renderer.release``; idempotent):
        at the end of a run, so that a process running many keeps none of them."""
        self.batch.renderer.release()

    def frames_at(self, t: float, cameras: Sequence[str] | None = None) -> FrameSet:
        """The frame set of the cameras (all: None) at ``t`` [s]."""
        k = len(self.batch.scene.modules)
        states = np.asarray(self.poses_fn(float(t)), dtype=np.float64)
        if states.shape != (k, 6):
            raise ValueError(f"scene poses at t={t!r} s: expected module states ({k}, 6), "
                             f"got shape {states.shape}")
        if not np.all(np.isfinite(states)):
            raise ValueError(f"scene poses at t={t!r} s: non-finite module state {states}")
        self.last = self.batch.render(states, float(t), cameras=cameras, truth=self.truth,
                                      placeholders=True)
        return self.last.frameset
