"""A dataset as a fixed pose-measurement benchmark: records for ``tpods eval --dataset``.

:func:`pose_records` turns every camera image of a dataset into a :class:`PoseRecord`:
the image (read lazily), the camera's intrinsics and extrinsics T_b_c (= T_o_c, the
camera in its observer module's body frame), the true pose T_o_t of every other module
in the observer frame, the ground-truth tag corners, and the tag layout (each tag's
pose T_t_g in its module's body frame and its edge). The pose engineer's
``tpods_vision.pose.pose_accuracy_table(records)`` consumes them;
:func:`run_dataset_eval` is what ``tpods eval --dataset DIR`` calls.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from datasets.loader import Dataset, Sample, TagTruth
from tpods_vision.camera import CameraIntrinsics


@dataclass(frozen=True)
class TagLayout:
    """One tag of the dataset's rig: owner module, face, edge [m], pose T_t_g in its body."""

    tag_id: int
    module: int
    face: str
    edge_m: float
    T_t_g: np.ndarray


@dataclass(frozen=True)
class PoseRecord:
    """One camera image with what a pose-accuracy evaluation needs.

    Attributes
    ----------
    frame, sequence : int
        Global frame number and sequence.
    t : float
        Capture time [s].
    camera : str
        Camera name "m{k}/{face}".
    observer : int
        Module carrying the camera (the observer O).
    intrinsics : CameraIntrinsics
        True intrinsics and distortion of the camera.
    T_o_c : ndarray (4, 4)
        Camera pose in the observer body frame (= the sample's T_b_c).
    T_o_t : dict int -> ndarray (4, 4)
        True pose of every other module (target t) in the observer body frame.
    range_m : dict int -> float
        Distance from the camera centre to each target's body origin [m].
    tags : tuple of TagTruth
        Ground-truth tags projected in this image (``visible`` flags included).
    layout : dict int -> TagLayout
        Every tag of every module by id.
    sample : Sample
        The underlying dataset sample (its ``image`` reads the PNG).
    """

    frame: int
    sequence: int
    t: float
    camera: str
    observer: int
    intrinsics: CameraIntrinsics
    T_o_c: np.ndarray
    T_o_t: dict[int, np.ndarray]
    range_m: dict[int, float]
    tags: tuple[TagTruth, ...]
    layout: dict[int, TagLayout]
    sample: Sample

    @property
    def image(self) -> np.ndarray:
        """The camera image (uint8), read from disk on access."""
        return self.sample.image

    def truth_observations(self, target: int, visible_only: bool = True) -> list[Any]:
        """``tpods_vision.pnp.TagObservation`` of the target's tags from the true corners.

        For testing a PnP stage on exact corners (zero detection error).
        """
        from tpods_vision.pnp import TagObservation

        out = []
        for tg in self.tags:
            if tg.module != target or (visible_only and not tg.visible):
                continue
            lay = self.layout[tg.id]
            out.append(TagObservation(tg.id, self.camera, tg.corners_px, self.intrinsics,
                                      self.T_o_c, lay.T_t_g, lay.edge_m))
        return out


def tag_layout(ds: Dataset) -> dict[int, TagLayout]:
    """The tag layout of the dataset's manifest, by tag id."""
    out = {}
    for mod, tags in ds.manifest["tags"].items():
        for t in tags:
            out[int(t["id"])] = TagLayout(int(t["id"]), int(mod), t["face"], float(t["edge_m"]),
                                          np.asarray(t["T_b_t"], dtype=np.float64))
    return out


def pose_records(ds: Dataset, require_visible: bool = False) -> Iterator[PoseRecord]:
    """One :class:`PoseRecord` per camera image of ``ds`` (frame-major order).

    ``require_visible``: skip images in which no tag is visible.
    """
    layout = tag_layout(ds)
    for s in ds:
        if require_visible and not s.visible_tags:
            continue
        targets = {k: T for k, T in s.T_o_t.items() if k != s.module}
        rng = {k: float(np.linalg.norm(s.T_c_b[k][:3, 3])) for k in targets}
        yield PoseRecord(s.frame, s.sequence, s.t, s.camera, s.module, s.intrinsics, s.T_b_c,
                         targets, rng, s.tags, layout, s)


def add_dataset_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--dataset`` options of ``tpods eval`` (for the eval command to call)."""
    parser.add_argument("--dataset", default=None, metavar="DIR",
                        help="report pose accuracy over a generated dataset")


def run_dataset_eval(args: argparse.Namespace) -> int:
    """``tpods eval --dataset DIR``: the pose-accuracy table over a dataset.

    Uses ``tpods_vision.pose.pose_accuracy_table(records)`` (the pose bench's table);
    prints it, or one JSON object with ``--json``.
    """
    import datasets
    from tpods_vision.report import emit_json, table

    ds = datasets.open(args.dataset)
    try:
        from tpods_vision.pose import pose_accuracy_table
    except ImportError as e:
        print(f"tpods eval --dataset: the pose-accuracy stage is not available ({e})",
              file=sys.stderr)
        return 2
    result = pose_accuracy_table(pose_records(ds))
    if getattr(args, "json", False):
        emit_json(result if not isinstance(result, tuple) else
                  {"headers": list(result[0]), "rows": [list(r) for r in result[1]]})
    elif isinstance(result, str):
        print(result)
    elif isinstance(result, tuple) and len(result) == 2:
        print(table(result[0], result[1], title=f"pose accuracy over {args.dataset}"))
    else:
        emit_json(result)
    return 0
