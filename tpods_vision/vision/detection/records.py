"""Detection records: detector and search-window settings, one detected tag, the
detector interface, search-window boxes.

Pixel convention (docs/conventions.md): corners are distorted pixel coordinates with
the centre of the top-left pixel at (0, 0), in OpenCV's ArUco order (TL, TR, BR, BL).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import cv2
import numpy as np

from tpods_vision.config import bounds, choices
from tpods_vision.vision.camera import CameraIntrinsics

if TYPE_CHECKING:
    from tpods_vision.vision.detection.psf import TagFit

Box = tuple[int, int, int, int]  # (x0, y0, x1, y1), pixel indices, x1/y1 exclusive

# AprilTag 3 corner k (counter-clockwise in the image from bottom-left) -> ArUco slot:
# ArUco order TL, TR, BR, BL = AprilTag corners 3, 2, 1, 0.
APRILTAG_TO_ARUCO = (1, 0, 3, 2)
# AprilTag's pixel-centre convention is (i + 0.5); OpenCV's is i.
APRILTAG_PIXEL_SHIFT = -0.5
# cv2.undistortPoints runs a fixed 5 iterations by default; iterate to convergence.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)


@dataclass(frozen=True)
class DetectorConfig:
    """Tag detector settings (``[pose.detector]``).

    Attributes
    ----------
    backend : str
        "apriltag" (pupil-apriltags, default) or "aruco" (cv2.aruco).
    family : str
        Tag family; tag36h11 is the only one the rig uses.
    quad_decimate : float
        AprilTag input decimation; 1 keeps full resolution (needed for ~0.1 px corners).
    quad_sigma : float
        Gaussian blur [px] before quad detection (AprilTag).
    refine_edges : bool
        AprilTag edge refinement (sub-pixel corners).
    decode_sharpening : float
        AprilTag decode sharpening.
    threads : int
        AprilTag worker threads.
    min_decision_margin : float
        Detections with a lower AprilTag decision margin are dropped.
    max_hamming : int
        Maximum corrected bit errors accepted.
    aruco_refine : str
        cv2.aruco corner refinement: "subpix", "contour", "apriltag" or "none".
    min_side_px : float
        Detections whose shortest side is shorter than this are dropped [px].
    edge_refine : bool
        Re-fit each corner as the intersection of straight lines fitted to sub-pixel
        edge points of the black square's outer edges (:func:`refine_corners`).
    edge_compiled : bool
        The edge fit compiled (:func:`._edge_kernels.refine_corners_compiled`: the
        same corners bit for bit, about 8x less CPU a tag: 0.05 against 0.43 ms on
        undistorted QVGA tags, tests/test_edge_kernels.py); False: the NumPy form
        :func:`refine_corners`. Without numba the NumPy form runs either way.
    model_refine : bool
        Then fit the whole tag's known image model to the pixels (:func:`fit_tag_model`;
        compiled, about 10x faster than its NumPy form: 3 against 34 ms CPU a tag at
        0.5 m QVGA on the loaded 2-core machine, and less again with the coarser
        sub-sampling and coarse steps of refine.MODEL_SPACING_CELLS and
        MODEL_COARSE_STEPS; bench/detection_speed.py): removes the edge
        fit's code- and
        view-dependent corner biases
        (0.02-0.1 px at 45 deg on rendered QVGA tags, to 0.002-0.015 px). On by
        default: it makes the multi-tag solve 2.4x better than single tags on rendered
        frames (without it the biases cancel the gain).
    model_start : str
        Where ``fit_tag_model`` starts: "apriltag" (AprilTag's corners; the edge fit
        runs only for tags the whole-tag fit does not take: bigger than
        ``model_max_side_px``, or failed) or "edge" (the edge fit's corners, as before).
        Both converge to the same corners within 1e-3 px on rendered QVGA tags; the
        first skips an edge fit per tag (~1 ms).
    model_failure : str
        What a detection becomes when ``fit_tag_model`` cannot fit it (too small, at
        the image border, diverged, moved too far): "keep" its edge-fit corners (the
        original behaviour, silently) or "drop" it.
    model_psf : bool
        Instead of ``fit_tag_model``, the fit with an estimated optical blur and a free
        surround level (:func:`~tpods_vision.vision.detection.psf.fit_tag_psf`: unbiased
        range under lens blur and grey module faces; ~3x its cost). Its failures are
        dropped, never replaced by unrefined corners; each detection carries the fit
        (``Detection.fit``) and a measured corner covariance (``Detection.corner_cov``).
    occluded : str
        With ``model_psf``, a tag whose fit finds one corner hidden: "drop" it, or
        "keep" the homography's corner (within 0.2 px on the test images) with that
        corner's variance raised by ``occluded_sigma_px^2``.
    occluded_sigma_px : float
        Extra corner noise of a kept occluded corner [px].
    corner_floor_px : float
        Noise floor added to the measured corner covariance [px]: what the fit's
        residuals do not show (systematic model errors; corner RMS on rendered QVGA
        tags 0.024 px sharp, 0.036-0.05 px under 0.7-1.5 px blur).
    psf_sharp_px : float
        With ``model_psf``, a tag whose estimated PSF sigma is below this is re-fitted
        by ``fit_tag_model`` from the PSF fit's corners (more accurate on sharp tags).
    model_auto : bool
        With ``model_refine`` (and not ``model_psf``): each tag's ``fit_tag_model``
        corners are tested for optical blur (``psf.blurred_beyond``: the PSF model's
        residual at those corners is least above ``blur_switch_px``), and a blurred
        tag is re-fitted by the PSF fit (``psf.refine_auto``: its covariance, sharp
        hand-over, occlusion rule; its failures dropped). Off by default: on the
        ideal profile's renders 4 of 499 tags (side faces at ~77 deg, 0.3 m, which the
        renderer's mipmapped texture itself blurs to ~0.45 px) are switched (psf.py,
        "Blur test"); the ideal eval summaries are the same with it on.
    blur_switch_px : float
        The blur test's PSF sigma [px] (``psf.BLUR_SWITCH_PX``, its choice in psf.py).
    model_max_side_px : float
        Bound of the work per tag: a tag whose longest side is longer than this [px]
        keeps its edge-fit corners (no whole-tag fit, ``model_refine`` or
        ``model_psf``). The fit's cost grows with the tag's pixel count (a 660 px tag
        in a 4000 x 3000 image took 28 s and 730 MB); 128 px is beyond every tag of
        the OpenMV modes at the testbed's ranges (a 56 mm tag at 0.15 m is ~90 px at
        QVGA), where the edge fit's px-level biases are small relative to the tag.
    """

    backend: str = field(default="apriltag", metadata=choices("apriltag", "aruco"))
    family: str = field(default="tag36h11", metadata=choices("tag36h11"))
    quad_decimate: float = field(default=1.0, metadata=bounds(1.0, 8.0))
    quad_sigma: float = field(default=0.0, metadata=bounds(0.0, 5.0))
    refine_edges: bool = True
    decode_sharpening: float = field(default=0.25, metadata=bounds(0.0, 2.0))
    threads: int = field(default=1, metadata=bounds(1, 64))
    min_decision_margin: float = field(default=15.0, metadata=bounds(0.0, 255.0))
    max_hamming: int = field(default=0, metadata=bounds(0, 3))
    aruco_refine: str = field(default="subpix",
                              metadata=choices("subpix", "contour", "apriltag", "none"))
    min_side_px: float = field(default=6.0, metadata=bounds(0.0, None))
    edge_refine: bool = True
    edge_compiled: bool = True
    model_refine: bool = True
    model_start: str = field(default="apriltag", metadata=choices("apriltag", "edge"))
    model_failure: str = field(default="keep", metadata=choices("keep", "drop"))
    model_psf: bool = False
    occluded: str = field(default="drop", metadata=choices("drop", "keep"))
    occluded_sigma_px: float = field(default=0.15, metadata=bounds(0.0, 10.0))
    corner_floor_px: float = field(default=0.04, metadata=bounds(0.0, 10.0))
    psf_sharp_px: float = field(default=0.4, metadata=bounds(0.0, 10.0))
    model_auto: bool = False
    blur_switch_px: float = field(default=0.4, metadata=bounds(0.0, 10.0))
    model_max_side_px: float = field(default=128.0, metadata=bounds(8.0, 4096.0))


@dataclass(frozen=True)
class RoiConfig:
    """Region-of-interest search settings (``[pose.roi]``).

    Attributes
    ----------
    enabled : bool
        Search predicted windows instead of the full frame between full searches.
    full_frame_every : int
        A full-frame search every this many frames per camera (1 = always full frame).
    margin_frac : float
        Window margin as a fraction of the predicted tag's bounding-box size.
    margin_px : float
        Minimum window margin [px] (covers prediction error and the tag's white border).
    discovery_decimate : float
        AprilTag ``quad_decimate`` of the full-frame discovery search (1 = the full-
        resolution detector itself); found tags are re-detected at full resolution in
        their windows.
    full_res_every : int
        Every this many full searches of a camera (and its first) use the full-
        resolution detector, so small tags the decimated search misses are found
        within ``full_res_every * full_frame_every`` frames.
    """

    enabled: bool = True
    full_frame_every: int = field(default=10, metadata=bounds(1, 10000))
    margin_frac: float = field(default=0.5, metadata=bounds(0.0, 10.0))
    margin_px: float = field(default=8.0, metadata=bounds(0.0, 1000.0))
    discovery_decimate: float = field(default=2.0, metadata=bounds(1.0, 8.0))
    full_res_every: int = field(default=2, metadata=bounds(1, 1000))


@dataclass(frozen=True)
class Detection:
    """One detected tag.

    Attributes
    ----------
    tag_id : int
        tag36h11 id.
    corners_px : ndarray (4, 2)
        Distorted pixel coordinates, OpenCV pixel-centre convention, ArUco order
        (TL, TR, BR, BL of the printed tag).
    decision_margin : float
        Decoder quality (AprilTag decision margin; for ArUco, the mean black/white
        contrast across the tag border in grey levels).
    camera : str
        Camera name ("m0/+x"), or "" if unknown.
    hamming : int
        Corrected bit errors.
    corner_cov : ndarray (8, 8) or None
        Measured covariance of the corners [px^2] (u0, v0, u1, v1, ...), from the PSF
        model fit (``DetectorConfig.model_psf``); None: not measured.
    fit : TagFit or None
        The PSF model fit behind the corners (status, blur, levels, residuals).
    """

    tag_id: int
    corners_px: np.ndarray
    decision_margin: float
    camera: str = ""
    hamming: int = 0
    corner_cov: np.ndarray | None = None
    fit: TagFit | None = None

    @property
    def centre_px(self) -> np.ndarray:
        """Mean of the four corners [px]."""
        return self.corners_px.mean(axis=0)

    @property
    def min_side_px(self) -> float:
        """Shortest of the four sides [px]."""
        d = self.corners_px - np.roll(self.corners_px, -1, axis=0)
        return float(np.min(np.hypot(d[:, 0], d[:, 1])))


@runtime_checkable
class TagDetector(Protocol):
    """Anything that finds tags in an image."""

    def detect(self, image: np.ndarray, camera: str = "",
               rois: Sequence[Box] | None = None,
               intrinsics: CameraIntrinsics | None = None) -> list[Detection]:
        """Detections in ``image`` (full frame, or only inside ``rois``)."""
        ...


def as_gray(image: np.ndarray) -> np.ndarray | None:
    """A C-contiguous uint8 (H, W) version of ``image``; None if it has fewer than 8
    pixels a side (nothing to detect).

    Documented image types (converted exactly): shapes (H, W), (H, W, 1), RGB (H, W, 3)
    and RGBA (H, W, 4, alpha ignored); values uint8, uint16 (full range 0..65535 scaled
    to 0..255), bool, any other integer type (or a nested list) with values in 0..255,
    and float in [0, 1] (scaled by 255 and rounded).

    Raises
    ------
    ValueError
        Any other dtype or shape, a non-finite float, or values outside those ranges
        (an image that plainly shows a tag must not give "no detections" silently).
    """
    try:
        img = np.asarray(image)
    except (TypeError, ValueError) as e:  # ragged lists
        raise ValueError(f"image: not an array ({e})") from None
    if img.dtype.kind not in "uifb":
        raise ValueError(f"image dtype {img.dtype} is not supported (uint8, uint16, integers "
                         "in 0..255, float in [0, 1])")
    if img.ndim == 3 and img.shape[2] in (1, 3, 4):
        pass
    elif img.ndim != 2:
        raise ValueError(f"image shape {img.shape} is not supported: expected (H, W), "
                         "(H, W, 1), (H, W, 3) RGB or (H, W, 4) RGBA")
    if img.shape[0] < 8 or img.shape[1] < 8:
        return None
    if img.dtype == np.uint16:
        img = ((img.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    elif img.dtype.kind == "b":
        img = img.astype(np.uint8) * 255
    elif img.dtype.kind == "f":
        if not np.all(np.isfinite(img)):
            raise ValueError("image: float values must be finite")
        if img.min() < 0.0 or img.max() > 1.0:
            raise ValueError(f"image: float values must be in [0, 1] (got {img.min():g} .. "
                             f"{img.max():g}; divide a 0..255 float image by 255)")
        img = np.round(img * 255.0).astype(np.uint8)
    elif img.dtype != np.uint8:
        if img.min() < 0 or img.max() > 255:
            raise ValueError(f"image: integer values must be in 0..255 (got {img.min()} .. "
                             f"{img.max()}; uint16 is scaled from 0..65535)")
        img = img.astype(np.uint8)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        else:
            img = cv2.cvtColor(np.ascontiguousarray(img[:, :, :3]), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img)


def _is_flat(gray: np.ndarray) -> bool:
    """True for an image without contrast (all black, all saturated, uniform)."""
    return int(gray.max()) - int(gray.min()) < 8


def merge_boxes(boxes: Sequence[Box], width: int, height: int) -> list[Box]:
    """Clip boxes to the image and merge overlapping ones (their bounding box)."""
    out: list[list[int]] = []
    for x0, y0, x1, y1 in boxes:
        b = [max(0, int(x0)), max(0, int(y0)), min(width, int(x1)), min(height, int(y1))]
        if b[2] - b[0] < 8 or b[3] - b[1] < 8:
            continue
        out.append(b)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, c = out[i], out[j]
                if a[0] < c[2] and c[0] < a[2] and a[1] < c[3] and c[1] < a[3]:
                    out[i] = [min(a[0], c[0]), min(a[1], c[1]), max(a[2], c[2]),
                              max(a[3], c[3])]
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return [tuple(b) for b in out]  # type: ignore[misc]
