"""What an OpenMV camera computes on board, and how the Teensy reads it back.

Pixel conventions: the project's (OpenCV) has pixel centres at integers; AprilTag's
(and so ``find_apriltags``') at i + 0.5 ([V] AprilRobotics/apriltag#121). The firmware
rounds AprilTag's float corners to integers ([V] ``apriltag.c``, ``fast_roundf``), so
the camera sends ``round(u + 0.5)`` and the Teensy reads ``u_int - 0.5``: an error
uniform on [-0.5, 0.5) px, RMS 1/sqrt(12) = 0.289 px per axis.

Firmware pose ([V] openmv/openmv ``apriltag.c``): ``homography_to_pose(det->H, -fx, fy,
cx, cy)`` with the tag's corners at (+-1, +-1), so translations are in units of half the
tag edge; rotations ``x = atan2(r21, r22)``, ``y = atan2(-r20, hypot(r21, r22))``,
``z = atan2(r10, r00)``; the camera looks along -z (the -fx trick), so relative to the
OpenCV camera frame (x right, y down, z forward) the firmware frame is
``diag(1, -1, -1)``. Its default intrinsics are ``fx = (lens / array width) * W``,
``fy = (lens / array height) * H``, ``cx = W / 2``, ``cy = H / 2`` (AprilTag
convention), with no lens distortion model. :func:`firmware_pose` computes the same
pose independently (plane-homography decomposition, nearest rotation by SVD);
:func:`teensy_tag_pose` undoes units and axes.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from tpods_vision.vision.camera import RESOLUTIONS, CameraIntrinsics
from tpods_vision.vision.sensing.profile import SensingProfile

#: AprilTag pixel centres are at i + 0.5; OpenCV's at i
APRILTAG_SHIFT_PX = 0.5
#: firmware frame = F_CV @ OpenCV camera frame (camera looking along -z, y up)
F_CV = np.diag([1.0, -1.0, -1.0])
#: tag corners in the homography's units (half edges), ArUco order (TL, TR, BR, BL)
UNIT_CORNERS = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])


def onboard_intrinsics(profile: SensingProfile, full: CameraIntrinsics) -> CameraIntrinsics:
    """The processed image's camera: ``full`` scaled to the sensor mode, then cropped to
    the centred window (principal point shifted by the crop offset)."""
    w, h = RESOLUTIONS[profile.sensor.resolution]
    cam = full.scaled(w, h) if (full.width, full.height) != (w, h) else full
    ww, hh = profile.sensor.image_size
    if (ww, hh) == (w, h):
        return cam
    x0, y0 = (w - ww) // 2, (h - hh) // 2
    return replace(cam, width=ww, height=hh, cx=cam.cx - x0, cy=cam.cy - y0)


def crop_window(image: np.ndarray, profile: SensingProfile) -> np.ndarray:
    """The centred window of a sensor-mode image (the image itself without a window)."""
    ww, hh = profile.sensor.image_size
    h, w = image.shape[:2]
    if (ww, hh) == (w, h):
        return image
    x0, y0 = (w - ww) // 2, (h - hh) // 2
    return image[y0:y0 + hh, x0:x0 + ww]


def firmware_intrinsics(profile: SensingProfile, cam: CameraIntrinsics
                        ) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) the firmware uses, cx, cy in AprilTag convention.

    ``firmware_focal``: the firmware's default formula on the size of the image that
    ``find_apriltags`` is given, which with a window is the window, not the sensor mode:
    ``fx = (2.8 / 3.984) * image->w``, ``fy = (2.8 / 2.952) * image->h``,
    ``cx = image->w * 0.5``, ``cy = image->h * 0.5`` ([V] openmv/openmv
    ``modules/py_image.c``, ``py_image_find_apriltags``, commit cbbb877), and
    ``set_windowing((w, h))`` makes the frame buffer itself ``w x h``, centred in the
    mode (``fb->w = w``, offset ``res / 2 - w / 2``: [V] ``modules/py_csi.c``
    ``py_omv_csi_set_windowing``, ``common/omv_csi.c`` ``omv_csi_set_windowing``).
    So in the shipped 240 x 240 window of QVGA the firmware's fx is 240 / 320 of its
    QVGA value while its fy is unchanged: fx is 26.8 % short of the camera's
    (240 / 320 times the 640 / 656 of the full array), fy 1.6 % short, and the
    homography's scale puts ranges ``1 - sqrt(fx' fy' / (fx fy))`` = 15.2 % short for
    a fronto-parallel tag on the optical axis (tested; the anisotropic K also skews the
    rotation). ``cam`` is the processed image's camera
    (:func:`onboard_intrinsics`), so ``cam.width`` x ``cam.height`` is that image.
    Otherwise the true focal lengths (a script passing its calibration). The principal
    point is the image centre either way (``W / 2`` in AprilTag convention), which for
    a centred window is the window's centre.
    """
    c = profile.camera
    if c.firmware_focal:
        fx = c.lens_focal_mm / c.array_width_mm * cam.width
        fy = c.lens_focal_mm / c.array_height_mm * cam.height
    else:
        fx, fy = cam.fx, cam.fy
    return fx, fy, cam.width / 2.0, cam.height / 2.0


def quantize_corners(corners_cv: np.ndarray) -> np.ndarray:
    """Integer corners as ``find_apriltags`` reports them (AprilTag convention)."""
    c = np.asarray(corners_cv, dtype=np.float64) + APRILTAG_SHIFT_PX
    # fast_roundf rounds half away from zero; corners are positive, so floor(x + 0.5)
    return np.floor(c + 0.5)


def corners_from_message(corners_at: np.ndarray) -> np.ndarray:
    """Corners in the project's convention from a message's AprilTag-convention ones."""
    return np.asarray(corners_at, dtype=np.float64) - APRILTAG_SHIFT_PX


def _euler_xyz(R: np.ndarray) -> np.ndarray:
    rx = np.arctan2(R[2, 1], R[2, 2])
    ry = np.arctan2(-R[2, 0], np.hypot(R[2, 1], R[2, 2]))
    rz = np.arctan2(R[1, 0], R[0, 0])
    return np.array([rx, ry, rz])


def _from_euler(e: np.ndarray) -> np.ndarray:
    rx, ry, rz = e
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), \
        np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The exact 4-point homography (h33 = 1) from ``src`` to ``dst`` (float64)."""
    A, b = [], []
    for (x, y), (u, v) in zip(src, dst, strict=True):
        A.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        A.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        b += [u, v]
    h = np.linalg.solve(np.asarray(A, dtype=np.float64), np.asarray(b, dtype=np.float64))
    return np.append(h, 1.0).reshape(3, 3)


def firmware_pose(corners_cv: np.ndarray, fx: float, fy: float, cx: float, cy: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The firmware's (translation [half edges], x/y/z rotation [rad]) of one tag.

    ``corners_cv`` (4, 2) are the detector's float corners (project convention, ArUco
    order); (fx, fy, cx, cy) as :func:`firmware_intrinsics`. The homography from the
    unit corners is decomposed with K: ``[r1 r2 t] ~ K^-1 H``, scale from the geometric
    mean of the column norms (as ``homography_to_pose``), sign for the tag in front,
    rotation completed by r1 x r2 and projected onto SO(3) (SVD).
    """
    uv = np.asarray(corners_cv, dtype=np.float64) + APRILTAG_SHIFT_PX
    H = _homography(UNIT_CORNERS, uv)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    M = np.linalg.solve(K, H)
    s = 1.0 / np.sqrt(np.linalg.norm(M[:, 0]) * np.linalg.norm(M[:, 1]))
    if M[2, 2] < 0:
        s = -s
    r1, r2, t = s * M[:, 0], s * M[:, 1], s * M[:, 2]
    R = np.column_stack([r1, r2, np.cross(r1, r2)])
    U, _, Vt = np.linalg.svd(R)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return F_CV @ t, _euler_xyz(F_CV @ R)


def teensy_tag_pose(translation: np.ndarray, rotation: np.ndarray, edge_m: float
                    ) -> np.ndarray:
    """T_c_tag (4, 4) [m], OpenCV camera frame, from a firmware pose of a tag of edge
    ``edge_m`` (units: half edges; axes: ``F_CV``)."""
    T = np.eye(4)
    T[:3, :3] = F_CV @ _from_euler(np.asarray(rotation, dtype=np.float64))
    T[:3, 3] = F_CV @ (np.asarray(translation, dtype=np.float64) * edge_m / 2.0)
    return T
