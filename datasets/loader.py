"""Loading a dataset: ``datasets.open(DIR)`` -> :class:`Dataset`.

The ground-truth tables are read at open (they are small); images are read from
their PNG only when a sample's ``image`` is accessed. Matrices come back as float64
(4, 4) arrays, corners as (4, 2) arrays in distorted OpenCV pixels (the centre of the
top-left pixel is (0, 0)).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from tpods_vision.datasets.format import DatasetError, check_image, decode_png, read_truth
from tpods_vision.datasets.manifest import read_manifest, safe_path

from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.frames import CameraFrame, FrameSet


@dataclass(frozen=True)
class TagTruth:
    """Ground truth of one tag in one image.

    Attributes
    ----------
    id : int
        Tag id (tag36h11).
    module : int
        Module carrying the tag.
    face : str
        Face carrying the tag ("+x", ..., "top").
    corners_px : ndarray (4, 2)
        Corners (top-left, top-right, bottom-right, bottom-left of the tag) in distorted
        pixel coordinates [px], OpenCV pixel-centre convention.
    visible : bool
        Inside the image, facing the camera and not occluded.
    in_image, facing, occluded : bool
        The three parts of ``visible``: all corners inside the image, outward normal
        towards the camera, (partly) hidden by a module cube.
    """

    id: int
    module: int
    face: str
    corners_px: np.ndarray
    visible: bool
    in_image: bool = True
    facing: bool = True
    occluded: bool = False


@dataclass(frozen=True)
class Sample:
    """One camera image of one frame, with its ground truth.

    Attributes
    ----------
    frame, sequence, index : int
        Global frame number, sequence, index within the sequence.
    t : float
        Capture time [s] (mid-exposure) from the sequence start.
    camera : str
        Camera name "m{k}/{face}"; ``module`` and ``face`` split it.
    intrinsics : CameraIntrinsics
        The camera's true intrinsics and distortion.
    T_w_c, T_b_c : ndarray (4, 4)
        Camera pose in the world (table) frame and in its module's body frame.
    T_w_b, T_c_b, T_o_t : dict int -> ndarray (4, 4)
        Every module's body pose in the world, in this camera, and in the body frame of
        the module carrying this camera.
    states : dict int -> ndarray (6,)
        Every module's planar state (x, y, psi, u, v, r), SI.
    tags : tuple of TagTruth
        Every tag of the other modules that projects in front of this camera.
    image_path : Path
        The PNG file (read lazily by :attr:`image`).
    channels : int or None
        Channels the camera model gives (1 gray, 3 RGB565 as RGB); ``None``: unchecked.
    """

    frame: int
    sequence: int
    index: int
    t: float
    camera: str
    module: int
    face: str
    intrinsics: CameraIntrinsics
    T_w_c: np.ndarray
    T_b_c: np.ndarray
    T_w_b: dict[int, np.ndarray]
    T_c_b: dict[int, np.ndarray]
    T_o_t: dict[int, np.ndarray]
    states: dict[int, np.ndarray]
    tags: tuple[TagTruth, ...]
    image_path: Path
    channels: int | None = None

    @property
    def image(self) -> np.ndarray:
        """The image, uint8 (H, W) grayscale or (H, W, 3) RGB, read from disk now.

        Raises
        ------
        DatasetError
            The file is not a PNG, or not the size / channel count of the camera model.
        """
        img = decode_png(self.image_path.read_bytes(), str(self.image_path))
        check_image(self.image_path, self.intrinsics.width, self.intrinsics.height,
                    self.channels, shape=img.shape)
        return img

    def check_image(self) -> None:
        """Check the PNG header against the camera model without decoding the image."""
        check_image(self.image_path, self.intrinsics.width, self.intrinsics.height,
                    self.channels)

    @property
    def visible_tags(self) -> tuple[TagTruth, ...]:
        """The tags flagged visible."""
        return tuple(t for t in self.tags if t.visible)


def _m4(v: Any) -> np.ndarray:
    return np.asarray(v, dtype=np.float64).reshape(4, 4)


class Dataset:
    """A dataset on disk (or a filtered view of one).

    Indexing: ``ds[i]`` is the i-th sample (frame-major, cameras in manifest order),
    ``ds.get(frame, camera)`` one sample, ``ds.frame(frame)`` all cameras of a frame,
    ``ds.select(sequence=..., camera=...)`` a filtered view; iteration yields samples.
    """

    def __init__(self, root: Path, manifest: dict[str, Any], table: pa.Table,
                 rows: np.ndarray | None = None):
        self.root = root
        self.manifest = manifest
        self._table = table
        self._cols = {n: table.column(n) for n in ("frame", "sequence", "camera")}
        self._frame = np.asarray(self._cols["frame"].to_numpy(), dtype=np.int64)
        self._seq = np.asarray(self._cols["sequence"].to_numpy(), dtype=np.int64)
        self._cam = np.asarray(self._cols["camera"].to_pylist(), dtype=object)
        self._rows = np.arange(table.num_rows) if rows is None else rows
        self._index = {(int(self._frame[r]), str(self._cam[r])): int(r) for r in self._rows}
        self._intr = {cam: CameraIntrinsics(**{k: (tuple(v) if k == "dist" else v)
                                               for k, v in c["intrinsics"].items()})
                      for cam, c in manifest["cameras"].items()}
        color = (manifest.get("recipe", {}).get("camera") or {}).get("color", "gray")
        self._channels = {"gray": 1, "rgb565": 3}.get(color)
        # lens randomisation (datasets.randomise): each sequence has its own true lenses,
        # in its completion marker; the manifest's cameras are sequence 0's
        rz = (manifest.get("recipe", {}).get("randomise") or {}).get("lens") or {}
        self._lens_per_sequence = bool(rz.get("enabled"))
        self._seq_intr: dict[int, dict[str, CameraIntrinsics]] = {}

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return len(self._rows)

    def __iter__(self) -> Iterator[Sample]:
        for r in self._rows:
            yield self._sample(int(r))

    def __getitem__(self, i: int) -> Sample:
        return self._sample(int(self._rows[i]))

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names present in this view (manifest order)."""
        present = set(self._cam[self._rows])
        return tuple(c for c in self.manifest["cameras"] if c in present)

    @property
    def frames(self) -> tuple[int, ...]:
        """Frame numbers present in this view (ascending)."""
        return tuple(int(f) for f in np.unique(self._frame[self._rows]))

    @property
    def sequences(self) -> tuple[int, ...]:
        """Sequence indices present in this view (ascending)."""
        return tuple(int(s) for s in np.unique(self._seq[self._rows]))

    def intrinsics(self, camera: str) -> CameraIntrinsics:
        """True intrinsics of ``camera``."""
        if camera not in self._intr:
            raise KeyError(f"no camera {camera!r}; cameras: {list(self._intr)}")
        return self._intr[camera]

    def sequence_intrinsics(self, sequence: int, camera: str) -> CameraIntrinsics:
        """True intrinsics of ``camera`` in ``sequence`` (the same for every sequence
        unless the recipe randomises lenses; then from the sequence's marker)."""
        if not self._lens_per_sequence:
            return self.intrinsics(camera)
        if sequence not in self._seq_intr:
            import json

            from tpods_vision.datasets.format import marker_path

            p = safe_path(self.root, marker_path(sequence), "marker")
            try:
                cams = json.loads(p.read_bytes())["cameras"]
                self._seq_intr[sequence] = {
                    c: CameraIntrinsics(**{k: (tuple(v) if k == "dist" else v)
                                           for k, v in e["intrinsics"].items()})
                    for c, e in cams.items()}
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise DatasetError(f"{p}: unreadable completion marker ({e})") from None
        return self._seq_intr[sequence][camera]

    def get(self, frame: int, camera: str) -> Sample:
        """The sample of ``camera`` at ``frame``."""
        key = (int(frame), str(camera))
        if key not in self._index:
            raise KeyError(f"no sample for frame {frame}, camera {camera!r} in this dataset")
        return self._sample(self._index[key])

    def frame(self, frame: int) -> tuple[Sample, ...]:
        """All cameras' samples at ``frame``."""
        rows = [r for r in self._rows if self._frame[r] == frame]
        if not rows:
            raise KeyError(f"no frame {frame} in this dataset")
        return tuple(self._sample(int(r)) for r in rows)

    def select(self, sequence: int | list[int] | None = None,
               camera: str | list[str] | None = None) -> Dataset:
        """A view restricted to some sequences and/or cameras (images stay lazy)."""
        keep = np.ones(len(self._rows), dtype=bool)
        if sequence is not None:
            seqs = [sequence] if isinstance(sequence, int) else list(sequence)
            keep &= np.isin(self._seq[self._rows], seqs)
        if camera is not None:
            cams = [camera] if isinstance(camera, str) else list(camera)
            keep &= np.isin(self._cam[self._rows], np.asarray(cams, dtype=object))
        return Dataset(self.root, self.manifest, self._table, self._rows[keep])

    def frame_set(self, frame: int, module: int | None = None) -> FrameSet:
        """The images of ``frame`` as a :class:`tpods_vision.vision.frames.FrameSet` (replay).

        ``truth`` carries the T_w_b of every module; ``module`` keeps one module's cameras.
        """
        samples = [s for s in self.frame(frame) if module is None or s.module == module]
        frames = tuple(CameraFrame(s.module, s.camera, s.image, s.t, s.intrinsics, s.T_b_c)
                       for s in samples)
        s0 = samples[0]
        return FrameSet(s0.t, frames, {"frame": frame, "T_w_b": s0.T_w_b, "states": s0.states})

    # ------------------------------------------------------------------ rows
    def _sample(self, r: int) -> Sample:
        row = self._table.slice(r, 1).to_pylist()[0]
        mods = row["modules"]
        tags = tuple(TagTruth(int(t["id"]), int(t["module"]), t["face"],
                              np.asarray(t["corners_px"], dtype=np.float64).reshape(4, 2),
                              bool(t["visible"]), bool(t["in_image"]), bool(t["facing"]),
                              bool(t["occluded"])) for t in row["tags"])
        return Sample(
            frame=int(row["frame"]), sequence=int(row["sequence"]), index=int(row["index"]),
            t=float(row["time_s"]), camera=row["camera"], module=int(row["module"]),
            face=row["face"],
            intrinsics=self.sequence_intrinsics(int(row["sequence"]), row["camera"]),
            T_w_c=_m4(row["T_w_c"]), T_b_c=_m4(row["T_b_c"]),
            T_w_b={int(m["module"]): _m4(m["T_w_b"]) for m in mods},
            T_c_b={int(m["module"]): _m4(m["T_c_b"]) for m in mods},
            T_o_t={int(m["module"]): _m4(m["T_o_t"]) for m in mods},
            states={int(m["module"]): np.asarray(m["state"], dtype=np.float64) for m in mods},
            tags=tags, image_path=safe_path(self.root, row["image"], "image"),
            channels=self._channels)


def open_dataset(root: str | Path) -> Dataset:
    """Open the dataset at ``root`` (``datasets.open``).

    Raises
    ------
    ValueError
        No or malformed manifest, a newer format version, a path leaving ``root``, or a
        ground-truth table with another schema.
    """
    root = Path(root)
    man = read_manifest(root)
    tables = [read_truth(safe_path(root, rel, "truth table")) for rel in man["truth"]]
    if not tables:
        raise DatasetError(f"{root}: the manifest lists no ground-truth tables")
    table = pa.concat_tables(tables).combine_chunks()
    return Dataset(root, man, table)
