"""Calibration export for other tools: ROS ``camera_info`` YAML and a Kalibr camchain.

Sources (:func:`cameras_from_files`, :func:`cameras_from_dataset`): one module's side
cameras, each with intrinsics (OpenCV K and k1 k2 p1 p2 k3) and its pose in the module
body ``T_b_c`` (``p_b = T_b_c @ p_c``): from an intrinsics file of ``tpods calibrate
intrinsics`` (the same for every camera) with the extrinsics JSON of ``tpods calibrate
extrinsics --out`` or the nominal rig, or from a dataset's manifest (each camera's true,
possibly randomised, values).

ROS ``camera_info`` (the layout ``camera_calibration_parsers`` reads and writes, and
``camera_info_manager`` loads from a ``camera_info_url``): ``image_width``,
``image_height``, ``camera_name``, ``camera_matrix`` / ``distortion_coefficients`` /
``rectification_matrix`` / ``projection_matrix`` as ``{rows, cols, data}`` (row-major),
``distortion_model: plumb_bob`` (OpenCV's k1 k2 p1 p2 k3, in that order). A monocular
camera has R = I; P = [K | 0] here (the rectified image keeps K; ROS's own monocular
calibrator writes cv2.getOptimalNewCameraMatrix(K, D, size, alpha=0) instead, which
crops the border: either is a valid P, and ROS undistorts with K and D).

Kalibr camchain (the ``camchain.yaml`` of Kalibr's wiki "yaml formats"): ``cam0 ..
camN``, each with ``camera_model: pinhole``, ``intrinsics: [fu, fv, pu, pv]``,
``distortion_model: radtan``, ``distortion_coeffs: [k1, k2, r1, r2]`` (Kalibr's radtan
is OpenCV's model without k3: a camera with k3 != 0 is refused, not truncated),
``resolution: [width, height]``, ``rostopic``, ``cam_overlaps`` and, for n >= 1,
``T_cn_cnm1`` = T_c{n}_c{n-1}, which "takes cam n-1 to cam n coordinates": p_cn =
T_cn_cnm1 @ p_cnm1, so T_cn_cnm1 = inv(T_b_cn) @ T_b_cnm1 in this project's naming.
With an IMU mount (``imu_T_b_s``), every camera also gets ``T_cam_imu`` = T_c_s =
inv(T_b_c) @ T_b_s (IMU to camera coordinates, Kalibr's T_c_i); ``timeshift_cam_imu``
is not written (the camera-IMU time offset is not calibrated here).

Pixel convention: both tools use OpenCV's, the centre of the top-left pixel at (0, 0)
(ROS calibrates and rectifies with OpenCV; Kalibr's detections come from OpenCV and its
pinhole model initialises the principal point at ((w - 1) / 2, (h - 1) / 2), see
ethz-asl/kalibr issue 115; COLMAP's FAQ (colmap PR 4566) lists OpenCV and Kalibr
together as integer-centre conventions). So K and the distortion go over unchanged,
with no half-pixel shift; ``tests/test_export.py`` projects points with an
implementation of Kalibr's pinhole-radtan written from its documentation and checks
it against cv2.projectPoints of the source calibration.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from tpods_vision.config import InputError
from tpods_vision.geometry import invert, make_transform
from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.rig import SIDE_FACES, camera_extrinsics

FORMATS = ("ros", "kalibr")
_FACE_TAG = {"+x": "px", "+y": "py", "-x": "nx", "-y": "ny"}


@dataclass(frozen=True)
class ExportCamera:
    """One camera to export.

    Attributes
    ----------
    name : str
        Camera name ``m{k}/{face}``.
    intrinsics : CameraIntrinsics
        K and OpenCV distortion (k1, k2, p1, p2, k3).
    T_b_c : ndarray (4, 4)
        Camera pose in the module body frame (p_b = T_b_c @ p_c) [m].
    """

    name: str
    intrinsics: CameraIntrinsics
    T_b_c: np.ndarray

    @property
    def ros_name(self) -> str:
        """A ROS-legal camera / file name: ``m0/+x`` -> ``m0_px``."""
        mod, _, face = self.name.partition("/")
        return f"{mod}_{_FACE_TAG.get(face, face.strip('+-'))}"


def _check_T(T: Any, what: str) -> np.ndarray:
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise InputError(f"{what}: expected a finite 4x4 matrix")
    R = M[:3, :3]
    if (np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6
            or np.abs(M[3] - [0, 0, 0, 1]).max() > 0):
        raise InputError(f"{what}: not a rigid transform (rotation not orthonormal, or "
                         "last row not 0 0 0 1)")
    return M


def cameras_from_files(intrinsics: str | Path, extrinsics: str | Path | None = None,
                       module: int = 0) -> list[ExportCamera]:
    """The module's four side cameras with the intrinsics of one OpenCV YAML file.

    ``extrinsics``: the JSON of ``tpods calibrate extrinsics --out`` (``cameras: {name:
    {T_b_c}}``, names as ``+x`` or ``m0/+x``); without it the nominal rig's T_b_c.
    """
    try:
        intr = CameraIntrinsics.from_yaml(intrinsics)
    except ValueError as e:
        raise InputError(str(e)) from None
    poses = {f: camera_extrinsics(f) for f in SIDE_FACES}
    if extrinsics is not None:
        path = Path(extrinsics)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"--extrinsics {path}: file not found") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(f"--extrinsics {path}: not a JSON file ({e})") from None
        cams = data.get("cameras") if isinstance(data, dict) else None
        if not isinstance(cams, dict) or not cams:
            raise InputError(f"--extrinsics {path}: field 'cameras' missing (expected the "
                             "output of tpods calibrate extrinsics --out)")
        poses = {}
        for name, c in cams.items():
            face = name.partition("/")[2] if "/" in name else name
            if face not in SIDE_FACES or not isinstance(c, dict) or "T_b_c" not in c:
                raise InputError(f"--extrinsics {path}: field 'cameras.{name}': expected a "
                                 f"side face {SIDE_FACES} with T_b_c")
            poses[face] = _check_T(c["T_b_c"], f"--extrinsics {path}: 'cameras.{name}.T_b_c'")
    return [ExportCamera(f"m{module}/{f}", intr, poses[f]) for f in SIDE_FACES if f in poses]


def cameras_from_dataset(root: str | Path, module: int = 0) -> list[ExportCamera]:
    """A dataset's cameras of ``module`` (intrinsics and T_b_c from its manifest)."""
    from tpods_vision.datasets.manifest import read_manifest

    man = read_manifest(root)
    out = []
    for name, c in man["cameras"].items():
        if int(c["module"]) != module:
            continue
        i = c["intrinsics"]
        intr = CameraIntrinsics(width=int(i["width"]), height=int(i["height"]),
                                fx=float(i["fx"]), fy=float(i["fy"]), cx=float(i["cx"]),
                                cy=float(i["cy"]), dist=tuple(float(v) for v in i["dist"]))
        out.append(ExportCamera(name, intr, _check_T(c["T_b_c"], f"{root}: camera {name}")))
    if not out:
        mods = sorted({int(c["module"]) for c in man["cameras"].values()})
        raise InputError(f"--module {module}: the dataset {root} has modules {mods}")
    return out


def _mat(rows: int, cols: int, data: Any) -> dict[str, Any]:
    return {"rows": rows, "cols": cols,
            "data": [float(v) for v in np.asarray(data, dtype=np.float64).reshape(-1)]}


def ros_camera_info(cam: ExportCamera) -> dict[str, Any]:
    """The ROS camera_info YAML mapping of one camera (see the module docstring)."""
    k = cam.intrinsics
    K = k.K
    P = np.hstack([K, np.zeros((3, 1))])
    return {"image_width": int(k.width), "image_height": int(k.height),
            "camera_name": cam.ros_name, "camera_matrix": _mat(3, 3, K),
            "distortion_model": "plumb_bob", "distortion_coefficients": _mat(1, 5, k.dist),
            "rectification_matrix": _mat(3, 3, np.eye(3)), "projection_matrix": _mat(3, 4, P)}


def _overlap(a: ExportCamera, b: ExportCamera) -> bool:
    """Whether two cameras' fields of view can overlap: the angle between their optical
    axes is below the sum of their half diagonal fields of view (a cone bound)."""
    def half_fov(k: CameraIntrinsics) -> float:
        return float(np.arctan(np.hypot(k.width / (2 * k.fx), k.height / (2 * k.fy))))

    za, zb = a.T_b_c[:3, 2], b.T_b_c[:3, 2]
    ang = float(np.arccos(np.clip(za @ zb, -1.0, 1.0)))
    return ang < half_fov(a.intrinsics) + half_fov(b.intrinsics)


def kalibr_camchain(cams: list[ExportCamera],
                    imu_T_b_s: np.ndarray | None = None) -> dict[str, Any]:
    """The Kalibr camchain mapping of ``cams`` in order (cam0 = ``cams[0]``)."""
    out: dict[str, Any] = {}
    for n, cam in enumerate(cams):
        k = cam.intrinsics
        if k.dist[4] != 0.0:
            raise InputError(f"camera {cam.name}: k3 = {k.dist[4]:g}: Kalibr's radtan model "
                             "has k1 k2 p1 p2 only; recalibrate with k3 fixed at 0 "
                             "([calibration.intrinsics] fix_k3 = true)")
        entry: dict[str, Any] = {
            "camera_model": "pinhole",
            "intrinsics": [float(k.fx), float(k.fy), float(k.cx), float(k.cy)],
            "distortion_model": "radtan",
            "distortion_coeffs": [float(v) for v in k.dist[:4]],
            "resolution": [int(k.width), int(k.height)],
            "rostopic": f"/{cam.ros_name.replace('_', '/')}/image_raw",
            "cam_overlaps": [j for j, o in enumerate(cams) if j != n and _overlap(cam, o)],
        }
        if n > 0:
            T = invert(cam.T_b_c) @ cams[n - 1].T_b_c    # T_cn_cnm1: p_cn = T @ p_cnm1
            entry["T_cn_cnm1"] = [[float(v) for v in row] for row in T]
        if imu_T_b_s is not None:
            T = invert(cam.T_b_c) @ imu_T_b_s            # T_cam_imu = T_c_s: p_c = T @ p_s
            entry["T_cam_imu"] = [[float(v) for v in row] for row in T]
        out[f"cam{n}"] = entry
    return out


def imu_mount(imu_config: str | Path | None = None) -> np.ndarray:
    """T_b_s of the GY-80 board from the IMU config's ``[mount]`` (an assumption [A] in
    ``configs/imu.toml``): R_b_s from the roll, pitch, yaw ``misalignment_deg`` (scipy
    ``from_euler("xyz")``, as ``tpods_vision.imu.sensors``), origin ``position_m``."""
    from scipy.spatial.transform import Rotation

    from tpods_vision.imu.config import load_imu_config

    cfg = load_imu_config(imu_config)
    R = Rotation.from_euler("xyz", cfg.mount.misalignment_deg, degrees=True).as_matrix()
    return make_transform(R, np.asarray(cfg.mount.position_m, dtype=np.float64))


def dump_yaml(obj: dict[str, Any]) -> str:
    """Block YAML with flow-style number lists (what both tools write), keys in order."""
    class _Dumper(yaml.SafeDumper):
        pass

    def lists(d: yaml.SafeDumper, v: list) -> Any:
        flow = all(not isinstance(x, (list, dict)) for x in v)
        return d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=flow)

    _Dumper.add_representer(list, lists)
    return yaml.dump(obj, Dumper=_Dumper, sort_keys=False, default_flow_style=False, width=100)


def write_ros(cams: list[ExportCamera], out_dir: str | Path) -> list[Path]:
    """One ``<m0_px>.yaml`` camera_info file per camera in ``out_dir``."""
    from tpods_vision.io import write_text

    paths = []
    for cam in cams:
        p = Path(out_dir) / f"{cam.ros_name}.yaml"
        write_text(p, dump_yaml(ros_camera_info(cam)))
        paths.append(p)
    return paths


def write_kalibr(cams: list[ExportCamera], path: str | Path,
                 imu_T_b_s: np.ndarray | None = None) -> Path:
    """The camchain YAML of ``cams`` at ``path``."""
    from tpods_vision.io import write_text

    write_text(path, dump_yaml(kalibr_camchain(cams, imu_T_b_s)))
    return Path(path)
