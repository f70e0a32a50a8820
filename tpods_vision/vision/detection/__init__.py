"""AprilTag detection: two backends behind one interface, corner refinement and
region-of-interest tracking.

Modules: :mod:`.records` (``DetectorConfig``, ``RoiConfig``, ``Detection``, the
``TagDetector`` interface, boxes), :mod:`.backends` (``AprilTagDetector``,
``ArucoDetector``, ``make_detector``), :mod:`.refine` (``refine_corners``,
``fit_tag_model``), :mod:`._edge_kernels` (``refine_corners`` compiled, the same bits:
``DetectorConfig.edge_compiled``), :mod:`.roi` (``RoiTracker``, ``make_tracker``,
``corners_box``).
Everything public is re-exported here. Test images with exact corners:
``tpods_vision.testing.planar_tags.render_planar_tags``.

Pixel convention (docs/conventions.md): the centre of the top-left pixel is (0, 0). Every
:class:`Detection` reports its corners in that convention and in OpenCV's ArUco order
(top-left, top-right, bottom-right, bottom-left of the tag as printed, i.e. the tag-frame
corners (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2) of ``rig.tag_corners_g``).

Backends
--------
``apriltag`` (default)
    pupil-apriltags (AprilTag 3, from which the OpenMV firmware's detector derives).
    AprilTag reports corners with pixel centres at i + 0.5 and in the order
    bottom-left, bottom-right, top-right, top-left (counter-clockwise in the image);
    :class:`AprilTagDetector` shifts them by -0.5 px and reorders them to ArUco order
    (``tests/test_detection.py`` shows both on warped tags with exact corners).
``aruco``
    OpenCV's ArUco detector with ``DICT_APRILTAG_36h11`` (same codes), whose corners are
    already in the OpenCV convention and order.

Corners are *distorted* pixel coordinates (as the camera sees them); the PnP stage
handles distortion once (``tpods_vision.vision.pnp``).

Regions of interest
-------------------
:class:`RoiTracker` turns predicted tag corners (from the filter, or the previous
frame's detections) into small search windows; a full-frame search runs every
``full_frame_every`` frames, when nothing is predicted, and immediately (same image)
when a predicted tag is not found in its window.
"""

from tpods_vision.vision.detection.backends import (
    AprilTagDetector,
    ArucoDetector,
    make_detector,
)
from tpods_vision.vision.detection.records import (
    APRILTAG_PIXEL_SHIFT,
    APRILTAG_TO_ARUCO,
    UNDISTORT_CRITERIA,
    Box,
    Detection,
    DetectorConfig,
    RoiConfig,
    TagDetector,
    as_gray,
    merge_boxes,
)
from tpods_vision.vision.detection.refine import (
    MODEL_BLURS_CELLS,
    MODEL_PX_PER_CELL,
    MODEL_QUIET_CELLS,
    fit_tag_model,
    refine_corners,
)
from tpods_vision.vision.detection.roi import RoiStats, RoiTracker, corners_box, make_tracker

__all__ = [
    "APRILTAG_PIXEL_SHIFT", "APRILTAG_TO_ARUCO", "MODEL_BLURS_CELLS", "MODEL_PX_PER_CELL",
    "MODEL_QUIET_CELLS", "UNDISTORT_CRITERIA", "AprilTagDetector", "ArucoDetector", "Box",
    "Detection", "DetectorConfig", "RoiConfig", "RoiStats", "RoiTracker", "TagDetector",
    "as_gray", "corners_box", "fit_tag_model", "make_detector", "make_tracker",
    "merge_boxes", "refine_corners",
]
