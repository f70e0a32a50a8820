"""The pose stage: camera frames of one observer module -> PoseMeasurements per target.

Pipeline per :class:`~tpods_vision.vision.frames.FrameSet` and observer module o:

1. Detection in every camera of o (:mod:`tpods_vision.vision.detection`), in regions of
   interest around predicted tag corners when a prediction exists (the filter's
   predicted ``T_o_t`` projected through each camera, or the previous detections),
   with periodic and on-loss full-frame searches.
2. Each detected id is looked up in the tag map (id -> (module, TagSpec)); ids of
   the observer itself or unknown ids are dropped.
3. PnP (:mod:`tpods_vision.vision.pnp`) per target: ``solver = "rig"`` (default) one
   least-squares solve over all cameras; ``"multi"`` one solve per camera;
   ``"single"`` one IPPE pair per tag.

:func:`tpods_vision.evaluation.pose_table.pose_accuracy_table` (also importable from
here) runs the stage over stored frames with ground truth and produces the accuracy table
of ``bench/pose.py``.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from tpods_vision.config import bounds, choices
from tpods_vision.geometry import invert
from tpods_vision.vision.corner_cov import fit_covariance
from tpods_vision.vision.detection import (
    Detection,
    DetectorConfig,
    RoiConfig,
    make_tracker,
)
from tpods_vision.vision.detection.records import as_gray
from tpods_vision.vision.frames import CameraFrame, FrameSet
from tpods_vision.vision.measurement import PoseMeasurement
from tpods_vision.vision.pnp import (
    PnpConfig,
    TagObservation,
    solve_joint,
    solve_single,
)
from tpods_vision.vision.rig import RigConfig, TagSpec, module_tags, tag_corners_g, tag_owner

TagMap = dict[int, tuple[int, TagSpec]]


@dataclass(frozen=True)
class PoseConfig:
    """The pose stage (``[pose]`` with sub-tables ``[pose.detector]``, ``[pose.roi]``,
    ``[pose.pnp]``).

    Attributes
    ----------
    solver : str
        "rig" (one solve over all cameras per target), "multi" (one per camera and
        target) or "single" (one IPPE pair per tag).
    detector : DetectorConfig
    max_view_angle_deg : float
        Tags predicted at a larger angle from their normal get no search window.
    predict_from_last : bool
        Without a caller's prediction, place windows with the last measured pose of
        each target (constant-position prediction), so tags not yet detected on a
        tracked target are searched too.
    roi : RoiConfig
    pnp : PnpConfig
    max_ambiguity : float
        Single-tag measurements whose IPPE ambiguity ratio (reprojection error of the
        best solution over the other's) exceeds this are dropped (PhotonVision rejects
        above 0.2); 1 keeps all (the filter then chooses between the two candidates).
    corner_covariance : str
        "fixed": each detection keeps its detector's corner covariance (none for the
        whole-tag fit: PnP then uses ``pnp.corner_sigma_px``); "fit": a detection
        without one gets the covariance of the whole-tag fit at its corners, from the
        fit's own residuals and Jacobian (:func:`tpods_vision.vision.corner_cov.
        fit_covariance`: pixel noise and unexplained image, tag size, view angle and
        range through the Jacobian) plus ``corner_floor_px``, and PnP weights every
        tag by it (``pnp.covariance = "measured"``; the tag count enters through the
        joint solve). Tags bigger than ``detector.model_max_side_px`` (no whole-tag
        fit) and tags the formula cannot take keep ``pnp.corner_sigma_px``.
    corner_floor_px : float
        With "fit": corner noise floor [px] added to the fit's covariance, for the bias
        the residuals cannot show (common to every noise realisation: the renderer's
        rasterisation and the model's error; measured on supersampled planar renders
        at 0.35-0.8 m, 0-40 deg: 0.003-0.022 px per corner, tests/test_corner_cov.py).
    """

    solver: str = field(default="rig", metadata=choices("rig", "multi", "single"))
    max_view_angle_deg: float = field(default=75.0, metadata=bounds(0.0, 90.0))
    predict_from_last: bool = True
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    roi: RoiConfig = field(default_factory=RoiConfig)
    pnp: PnpConfig = field(default_factory=PnpConfig)
    max_ambiguity: float = field(default=1.0, metadata=bounds(0.0, 1.0))
    corner_covariance: str = field(default="fixed", metadata=choices("fixed", "fit"))
    corner_floor_px: float = field(default=0.015, metadata=bounds(0.0, 10.0))


def load_pose_config(path: str | Path | None = None) -> PoseConfig:
    """``[pose]`` of a module TOML file (defaults for missing keys; None: all defaults).

    Raises ``ConfigError`` naming the file and key path (e.g. ``pose.pnp.distortion``).
    """
    from tpods_vision.config import load

    return load(PoseConfig, path, section="pose")


def build_tag_map(modules: int | Iterable[int], rig: RigConfig | None = None,
                  edge_m: float = 0.10) -> TagMap:
    """id -> (module, TagSpec) for modules ``range(modules)`` or the given indices."""
    idx = range(modules) if isinstance(modules, int) else modules
    return {s.tag_id: (k, s) for k in idx for s in module_tags(k, rig, edge_m)}


def _normalise_tag_map(tag_map: Mapping) -> TagMap:
    out: TagMap = {}
    for k, v in tag_map.items():
        if isinstance(v, TagSpec):                      # id -> TagSpec
            out[int(k)] = (tag_owner(v.tag_id)[0], v)
        elif isinstance(v, tuple) and len(v) == 2 and isinstance(v[1], TagSpec):
            out[int(k)] = (int(v[0]), v[1])             # id -> (module, TagSpec)
        elif isinstance(v, Sequence):                   # module -> [TagSpec, ...]
            for s in v:
                if not isinstance(s, TagSpec):
                    raise ValueError(f"tag_map[{k!r}]: expected TagSpec items, got {s!r}")
                out[s.tag_id] = (int(k), s)
        else:
            raise ValueError(f"tag_map[{k!r}]: expected TagSpec, (module, TagSpec) or a "
                             f"list of TagSpec, got {type(v).__name__}")
    return out


@dataclass(frozen=True)
class StageTiming:
    """Wall time of the last :meth:`PoseEstimator.estimate` call [s]."""

    detection_s: float
    pnp_s: float
    n_frames: int


@dataclass(frozen=True)
class _TagArrays:
    """A tag map as arrays (:meth:`PoseEstimator.predicted_corners`): per tag in the
    map's order its id, its module's position in ``modules`` (the map's modules in
    order of first appearance), T_b_g (n, 4, 4) and corners in G (n, 4, 3) [m]."""

    source: Mapping
    ids: tuple[int, ...]
    modules: tuple[int, ...]
    module_pos: np.ndarray
    T_b_g: np.ndarray
    corners_g: np.ndarray


class PoseEstimator:
    """Detection + PnP for one observer module's cameras.

    Parameters
    ----------
    cfg : PoseConfig
        Stage settings.
    tag_map : mapping
        id -> (module, TagSpec) (:func:`build_tag_map`), id -> TagSpec (owner from
        the id scheme), or module -> list of TagSpec (``rig.module_tags``).
    """

    def __init__(self, cfg: PoseConfig | None = None, tag_map: Mapping | None = None):
        self.cfg = cfg or PoseConfig()
        if self.cfg.corner_covariance == "fit" and self.cfg.pnp.covariance != "measured":
            self.cfg = replace(self.cfg, pnp=replace(self.cfg.pnp, covariance="measured"))
        self.tag_map = _normalise_tag_map(tag_map if tag_map is not None else build_tag_map(4))
        self.tracker = make_tracker(self.cfg.detector, self.cfg.roi)
        self.detector = self.tracker.detector
        self.last_detections: dict[str, list[Detection]] = {}
        self._last_pose: dict[int, dict[int, np.ndarray]] = {}
        self.last_timing = StageTiming(0.0, 0.0, 0)
        self._tags: _TagArrays | None = None

    def reset(self) -> None:
        """Start a new sequence: forget every camera's search windows (the tracker's
        state) and each observer's last measured poses (the ``predict_from_last``
        prediction). Settings, tag map and detector are kept."""
        self.tracker.reset()
        self._last_pose.clear()

    def _tag_arrays(self) -> _TagArrays:
        """The tag map as stacked arrays (built on first use and again whenever
        ``tag_map`` is replaced or changes size)."""
        ta = self._tags
        if ta is None or ta.source is not self.tag_map or len(ta.ids) != len(self.tag_map):
            items = list(self.tag_map.items())
            modules = tuple(dict.fromkeys(m for _, (m, _) in items))
            pos = {m: i for i, m in enumerate(modules)}
            ta = self._tags = _TagArrays(
                source=self.tag_map, ids=tuple(int(k) for k, _ in items), modules=modules,
                module_pos=np.array([pos[m] for _, (m, _) in items], dtype=np.int64),
                T_b_g=np.array([np.asarray(s.T_b_g, dtype=np.float64) for _, (_, s) in items]
                               ).reshape(-1, 4, 4),
                corners_g=np.array([tag_corners_g(s.edge_m) for _, (_, s) in items]
                                   ).reshape(-1, 4, 3))
        return ta

    def predicted_corners(self, frame: CameraFrame, observer: int,
                          predicted: Mapping[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Distorted corners (4, 2) [px] of every tag the camera should see.

        A tag is predicted visible if all its corners are in front of the camera
        (z > 0.02 m), it is viewed within ``max_view_angle_deg`` of its normal
        (n_g . (-t_c_g / |t_c_g|) > cos(max angle), n_g the tag's z axis in the camera
        frame), its bounding box overlaps the image and its shortest side is at least
        ``detector.min_side_px``. With T_c_g = (T_c_o T_o_m) T_m_g per tag, corners
        p = C_g R_c_g^T + t_c_g, projected by ``intrinsics.project``; all tags of the
        camera at once (stacked matmuls and one projection: the same operations per
        tag as a loop over tags, the same bits, tests/test_predicted_corners.py), in
        the tag map's order.
        """
        ta = self._tag_arrays()
        if not ta.ids:
            return {}
        have = [m != observer and m in predicted for m in ta.modules]
        if not any(have):
            return {}
        sel = np.flatnonzero(np.asarray(have)[ta.module_pos])
        T_c_o = invert(np.asarray(frame.T_b_c, dtype=np.float64))
        T_c_m = T_c_o @ np.array([np.asarray(predicted[m], dtype=np.float64) if h
                                  else np.eye(4) for m, h in zip(ta.modules, have,
                                                                 strict=True)])
        T_c_g = T_c_m[ta.module_pos[sel]] @ ta.T_b_g[sel]
        t = T_c_g[:, :3, 3]
        p = ta.corners_g[sel] @ np.swapaxes(T_c_g[:, :3, :3], 1, 2) + t[:, None, :]
        cos_max = np.cos(np.radians(self.cfg.max_view_angle_deg))
        facing = np.einsum("ij,ij->i", T_c_g[:, :3, 2], -t / np.sqrt(
            np.einsum("ij,ij->i", t, t))[:, None])
        # within rounding of the limit: the loop's own expression decides
        for k in np.flatnonzero(np.abs(facing - cos_max) < 1e-9):
            facing[k] = float(T_c_g[k, :3, 2] @ (-t[k] / np.linalg.norm(t[k])))
        ok = ~np.any(p[:, :, 2] <= 0.02, axis=1) & ~(facing <= cos_max)
        if not ok.any():
            return {}
        sel, p = sel[ok], p[ok]
        intr = frame.intrinsics
        uv = intr.project(p.reshape(-1, 3)).reshape(-1, 4, 2)
        lo, hi = uv.min(axis=1), uv.max(axis=1)
        inside = ~((hi[:, 0] < 0) | (hi[:, 1] < 0) | (lo[:, 0] > intr.width - 1)
                   | (lo[:, 1] > intr.height - 1))
        side = np.linalg.norm(uv - np.roll(uv, -1, axis=1), axis=2).min(axis=1)
        keep = np.flatnonzero(inside & ~(side < self.cfg.detector.min_side_px))
        return {ta.ids[sel[k]]: uv[k] for k in keep}

    def warm_up(self) -> None:
        """Load this stage's compiled parts (the whole-tag fit's kernels, ~0.13 s CPU on
        their first call in a process) before the first epoch: the detector on a
        synthetic frame (one 56 mm tag of an id it fits, 0.4 m ahead of an undistorted
        QVGA camera, rendering of tpods_vision.testing.planar_tags). The detector keeps
        no state and the caches gain that tag's texture: only the cost moves. With the
        compiled edge fit (``DetectorConfig.edge_compiled``, which the detector runs
        only for tags the whole-tag fit does not take) its kernels too (~0.13 s CPU on
        the first call). Used by the closed loop's and the swarm's vision sensors."""
        from tpods_vision.testing.planar_tags import render_planar_tags
        from tpods_vision.vision.camera import openmv_h7
        from tpods_vision.vision.detection.backends import refine_corners_compiled

        ids = sorted(self.detector.fit_only if self.detector.fit_only else self.tag_map)
        if not ids:
            return
        intr = openmv_h7("QVGA", distorted=False)
        T_c_g = np.diag([1.0, -1.0, -1.0, 1.0])     # facing the camera
        T_c_g[2, 3] = 0.4
        img = render_planar_tags(intr, [(ids[0], 0.056, T_c_g)])
        dets = self.detector.detect(img, "", intrinsics=intr)
        cfg = getattr(self.detector, "cfg", None)
        if cfg is not None and cfg.edge_refine and cfg.edge_compiled \
                and refine_corners_compiled is not None:
            for d in dets:
                refine_corners_compiled(img, d.corners_px, intr)

    def detect(self, frames: Sequence[CameraFrame], observer: int,
               predicted: Mapping[int, np.ndarray] | None = None
               ) -> dict[str, list[Detection]]:
        """Detections per camera (ids of other modules in the tag map only)."""
        out = {}
        for f in frames:
            pc = self.predicted_corners(f, observer, predicted) if predicted else None
            dets = self.tracker.detect(f.image, f.camera, pc, f.intrinsics)
            out[f.camera] = [d for d in dets if d.tag_id in self.tag_map
                             and self.tag_map[d.tag_id][0] != observer]
        return out

    def observations(self, frames: Sequence[CameraFrame],
                     detections: Mapping[str, list[Detection]]
                     ) -> dict[int, list[TagObservation]]:
        """Detections grouped by target module as PnP observations."""
        by_cam = {f.camera: f for f in frames}
        out: dict[int, list[TagObservation]] = {}
        fit = self.cfg.corner_covariance == "fit"
        for cam, dets in detections.items():
            f = by_cam[cam]
            gray = as_gray(f.image) if fit and dets else None
            for d in dets:
                mod, spec = self.tag_map[d.tag_id]
                cov = d.corner_cov
                if cov is None and gray is not None:
                    cov = self._fit_cov(gray, d, f)
                out.setdefault(mod, []).append(TagObservation(
                    d.tag_id, cam, d.corners_px, f.intrinsics,
                    np.asarray(f.T_b_c, dtype=np.float64), spec.T_b_g, spec.edge_m,
                    corner_cov=cov))
        return out

    def _fit_cov(self, gray: np.ndarray, d: Detection, f: CameraFrame) -> np.ndarray | None:
        """The whole-tag fit's corner covariance of ``d`` (``corner_covariance = "fit"``),
        None for a tag the fit does not take."""
        c = np.asarray(d.corners_px, dtype=np.float64)
        if np.max(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)) \
                > self.cfg.detector.model_max_side_px:
            return None
        fc = fit_covariance(gray, c, d.tag_id, f.intrinsics, self.cfg.corner_floor_px)
        return None if fc is None else fc.corner_cov

    def solve(self, obs_by_target: Mapping[int, list[TagObservation]], t: float,
              solver: str | None = None) -> list[PoseMeasurement]:
        """PnP per target with ``solver`` (default ``cfg.solver``)."""
        solver = solver or self.cfg.solver
        out: list[PoseMeasurement] = []
        for target in sorted(obs_by_target):
            obs = obs_by_target[target]
            if solver == "rig":
                out.append(self._joint(obs, t, target, "rig"))
            elif solver == "multi":
                for cam in sorted({o.camera for o in obs}):
                    oc = [o for o in obs if o.camera == cam]
                    out.append(self._joint(oc, t, target, "multi"))
            elif solver == "single":
                out.extend(solve_single(o, self.cfg.pnp, t, target) for o in obs)
            else:
                raise ValueError(f"solver must be 'rig', 'multi' or 'single', got {solver!r}")
        if self.cfg.max_ambiguity < 1.0:
            out = [m for m in out if m.kind != "single"
                   or m.ambiguity_ratio <= self.cfg.max_ambiguity]
        return out

    def _joint(self, obs: list[TagObservation], t: float, target: int,
               kind: str) -> PoseMeasurement:
        # A single tag cannot resolve the planar (IPPE) ambiguity, which for vertical
        # tags seen from the table plane is a yaw mirror that no tilt prior removes:
        # report it as "single" with both candidates for the filter to choose.
        if len(obs) == 1:
            return solve_single(obs[0], self.cfg.pnp, t, target)
        return solve_joint(obs, self.cfg.pnp, t, target, kind=kind)[0]

    def prediction(self, observer: int, predicted: Mapping[int, np.ndarray] | None = None
                   ) -> Mapping[int, np.ndarray] | None:
        """The target poses T_o_t that place the search windows: ``predicted`` if
        given, else (with ``predict_from_last``) the observer's last measured poses
        (:meth:`remember`), else None (full-frame search)."""
        if predicted is not None or not self.cfg.predict_from_last:
            return predicted
        return self._last_pose.get(observer) or None

    def remember(self, observer: int, measurements: Sequence[PoseMeasurement]) -> None:
        """Keep each target's best measured pose as the next prediction (the pose of a
        multi-tag/rig solve wins over single-tag ones)."""
        if not self.cfg.predict_from_last:
            return
        best: dict[int, tuple[int, np.ndarray]] = {}
        for m in measurements:
            if m.target not in best or m.n_tags > best[m.target][0]:
                best[m.target] = (m.n_tags, m.best.T_o_t)
        self._last_pose[observer] = {k: v[1] for k, v in best.items()}

    def last_poses(self, observer: int) -> dict[int, np.ndarray] | None:
        """The poses :meth:`remember` kept for ``observer`` (None: none yet)."""
        return self._last_pose.get(observer)

    def set_last_poses(self, observer: int, poses: Mapping[int, np.ndarray] | None) -> None:
        """Take another estimator's :meth:`last_poses` (a copy of this stage in another
        process whose solve ran there)."""
        if poses is None:
            self._last_pose.pop(observer, None)
        else:
            self._last_pose[observer] = dict(poses)

    def estimate(self, frameset: FrameSet, observer: int,
                 predicted: Mapping[int, np.ndarray] | None = None) -> list[PoseMeasurement]:
        """PoseMeasurements of every target the observer's cameras see.

        Parameters
        ----------
        frameset : FrameSet
            Frames of one instant; only those of ``observer`` are used.
        observer : int
            Observing module index.
        predicted : mapping target -> T_o_t (4, 4), optional
            Predicted target poses in the observer frame (from the filter), used to
            place the detection windows.

        Returns
        -------
        list of PoseMeasurement
            "rig": one per target; "multi": one per (target, camera); "single": one
            per tag. Sorted by target. A rig/multi solve that has only one tag returns
            a "single" measurement (both IPPE candidates).
        """
        frames = frameset.for_module(observer)
        t0 = time.perf_counter()
        dets = self.detect(frames, observer, self.prediction(observer, predicted))
        t1 = time.perf_counter()
        obs = self.observations(frames, dets)
        res = self.solve(obs, frameset.t)
        t2 = time.perf_counter()
        self.remember(observer, res)
        self.last_detections = dets
        self.last_timing = StageTiming(t1 - t0, t2 - t1, len(frames))
        return res


def __getattr__(name: str):
    # The accuracy table moved to tpods_vision.evaluation.pose_table (it runs this stage,
    # so it is imported lazily here to keep the old import path without a cycle).
    if name in ("SOLVERS", "pose_accuracy_table", "record_from_frameset"):
        from tpods_vision.evaluation import pose_table
        return getattr(pose_table, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
