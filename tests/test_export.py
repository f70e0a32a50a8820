"""Calibration export: ROS camera_info YAML and Kalibr camchain (`tpods calibrate export`).

The files are parsed with PyYAML's safe loader into the documented fields and checked
against the source calibration; Kalibr's pinhole-radtan projection is re-implemented
here from Kalibr's documentation (intrinsics [fu fv pu pv], radtan [k1 k2 r1 r2]) and
compared with cv2.projectPoints of the source (same pixel-centre convention: no
half-pixel shift), and the chain transforms against points moved through the body.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from tpods_vision.calibration.export import (
    ExportCamera,
    cameras_from_files,
    imu_mount,
    kalibr_camchain,
)

from tpods_vision.cli import main as tpods
from tpods_vision.geometry import invert, make_transform
from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.rig import SIDE_FACES, camera_extrinsics

# an asymmetric calibration with non-zero tangential terms (catches p1/p2 swaps)
INTR = CameraIntrinsics(width=320, height=240, fx=231.7, fy=229.9, cx=161.3, cy=118.6,
                        dist=(-0.11, 0.031, 0.0013, -0.0021, 0.0))
ROS_FIELDS = {"image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
              "distortion_coefficients", "rectification_matrix", "projection_matrix"}


def _perturbed() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(4)
    out = {}
    for f in SIDE_FACES:
        dR = Rotation.from_rotvec(rng.normal(0, np.radians(1.0), 3)).as_matrix()
        T = camera_extrinsics(f)
        out[f] = make_transform(T[:3, :3] @ dR, T[:3, 3] + rng.normal(0, 0.002, 3))
    return out


@pytest.fixture
def files(tmp_path):
    intr = tmp_path / "intr.yaml"
    INTR.to_yaml(intr, extra={"rms_px": 0.1})
    ext = tmp_path / "ext.json"
    T = _perturbed()
    ext.write_text(json.dumps({"convention": "T_b_c", "cameras": {
        f: {"T_b_c": T[f].tolist(), "std_rot_deg": [0, 0, 0]} for f in SIDE_FACES}}))
    return intr, ext, T


def _matrix(node: dict) -> np.ndarray:
    assert set(node) == {"rows", "cols", "data"}
    assert len(node["data"]) == node["rows"] * node["cols"]
    return np.asarray(node["data"], dtype=np.float64).reshape(node["rows"], node["cols"])


def kalibr_project(cam: dict, p_c: np.ndarray) -> np.ndarray:
    """Kalibr pinhole + radtan, written from Kalibr's documentation (not tpods code)."""
    fu, fv, pu, pv = cam["intrinsics"]
    k1, k2, r1, r2 = cam["distortion_coeffs"]
    x, y = p_c[:, 0] / p_c[:, 2], p_c[:, 1] / p_c[:, 2]
    rho2 = x * x + y * y
    rad = k1 * rho2 + k2 * rho2 * rho2
    xd = x + x * rad + 2 * r1 * x * y + r2 * (rho2 + 2 * x * x)
    yd = y + y * rad + r1 * (rho2 + 2 * y * y) + 2 * r2 * x * y
    return np.column_stack([fu * xd + pu, fv * yd + pv])


def test_ros_camera_info_fields_and_round_trip(files, tmp_path, capsys):
    intr, ext, _ = files
    out = tmp_path / "ros"
    assert tpods(["calibrate", "export", "--format", "ros", "--intrinsics", str(intr),
                  "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert [c["camera"] for c in res["cameras"]] == [f"m0/{f}" for f in SIDE_FACES]
    names = sorted(p.name for p in out.iterdir())
    assert names == ["m0_nx.yaml", "m0_ny.yaml", "m0_px.yaml", "m0_py.yaml"]
    for p in out.iterdir():
        d = yaml.safe_load(p.read_text())
        assert set(d) == ROS_FIELDS
        assert (d["image_width"], d["image_height"]) == (320, 240)
        assert d["camera_name"] == p.stem and d["distortion_model"] == "plumb_bob"
        K = _matrix(d["camera_matrix"])
        D = _matrix(d["distortion_coefficients"])
        R = _matrix(d["rectification_matrix"])
        P = _matrix(d["projection_matrix"])
        assert K.shape == (3, 3) and D.shape == (1, 5) and P.shape == (3, 4)
        back = CameraIntrinsics(width=d["image_width"], height=d["image_height"],
                                fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2],
                                dist=tuple(D.ravel()))
        np.testing.assert_allclose(back.K, INTR.K, rtol=1e-15)
        np.testing.assert_allclose(back.D, INTR.D, rtol=1e-15, atol=0)
        np.testing.assert_array_equal(R, np.eye(3))
        np.testing.assert_array_equal(P, np.hstack([K, np.zeros((3, 1))]))


def test_kalibr_camchain_fields_projection_and_chain(files, tmp_path, capsys):
    intr, ext, T = files
    out = tmp_path / "camchain.yaml"
    assert tpods(["calibrate", "export", "--format", "kalibr", "--intrinsics", str(intr),
                  "--extrinsics", str(ext), "--imu", "--out", str(out)]) == 0
    assert "cam3" in capsys.readouterr().out
    chain = yaml.safe_load(out.read_text())
    assert list(chain) == ["cam0", "cam1", "cam2", "cam3"]
    rng = np.random.default_rng(1)
    p_c = np.column_stack([rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.2, 0.2, 50),
                           rng.uniform(0.3, 1.5, 50)])
    want = cv2.projectPoints(p_c, np.zeros(3), np.zeros(3), INTR.K, INTR.D)[0].reshape(-1, 2)
    T_b_s = imu_mount()
    for n, f in enumerate(SIDE_FACES):
        c = chain[f"cam{n}"]
        assert c["camera_model"] == "pinhole" and c["distortion_model"] == "radtan"
        assert c["intrinsics"] == [INTR.fx, INTR.fy, INTR.cx, INTR.cy]
        assert c["distortion_coeffs"] == list(INTR.dist[:4])
        assert c["resolution"] == [320, 240]
        np.testing.assert_allclose(kalibr_project(c, p_c), want, atol=1e-9)
        # T_cam_imu takes IMU coordinates to camera coordinates
        p_b = rng.normal(0, 0.1, 3)
        p_s = (invert(T_b_s) @ np.append(p_b, 1.0))
        p_cam = invert(T[f]) @ np.append(p_b, 1.0)
        np.testing.assert_allclose(np.asarray(c["T_cam_imu"]) @ p_s, p_cam, atol=1e-12)
        if n == 0:
            assert "T_cn_cnm1" not in c
            continue
        # T_cn_cnm1 takes cam n-1 coordinates to cam n coordinates (Kalibr's wiki)
        p_prev = invert(T[SIDE_FACES[n - 1]]) @ np.append(p_b, 1.0)
        np.testing.assert_allclose(np.asarray(c["T_cn_cnm1"]) @ p_prev, p_cam, atol=1e-12)


def test_kalibr_chain_direction_closed_form():
    # nominal rig: cam1 (+y face) looks along body +y, so its image right is body +x:
    # cam0's optical axis (body +x) is cam1's +x axis, and cam0 sits at x_c1 = 0.05 m
    # (the +x face), z_c1 = -0.05 m (behind cam1's face plane)
    cams = [ExportCamera(f"m0/{f}", INTR, camera_extrinsics(f)) for f in SIDE_FACES]
    T10 = np.asarray(kalibr_camchain(cams)["cam1"]["T_cn_cnm1"])
    np.testing.assert_allclose(T10[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T10[:3, 3], [0.05, 0.0, -0.05], atol=1e-12)
    # the product around the ring of four cameras is the identity
    ch = kalibr_camchain(cams)
    ring = np.eye(4)
    for n in (1, 2, 3):
        ring = np.asarray(ch[f"cam{n}"]["T_cn_cnm1"]) @ ring
    T03 = invert(cams[0].T_b_c) @ cams[3].T_b_c
    np.testing.assert_allclose(T03 @ ring, np.eye(4), atol=1e-12)


def test_cam_overlaps_cone_bound():
    # 320 px wide at fx 231.7: half-diagonal FOV atan(hypot(160/231.7, 120/229.9)) =
    # 40.9 deg, so neighbours 90 deg apart cannot overlap; at fx = 100 (62.6 deg) they can
    cams = [ExportCamera(f"m0/{f}", INTR, camera_extrinsics(f)) for f in SIDE_FACES]
    assert all(kalibr_camchain(cams)[f"cam{n}"]["cam_overlaps"] == [] for n in range(4))
    wide = CameraIntrinsics(width=320, height=240, fx=100.0, fy=100.0, cx=159.5, cy=119.5,
                            dist=(0.0, 0.0, 0.0, 0.0, 0.0))
    cams = [ExportCamera(f"m0/{f}", wide, camera_extrinsics(f)) for f in SIDE_FACES]
    ch = kalibr_camchain(cams)
    assert ch["cam0"]["cam_overlaps"] == [1, 3] and ch["cam1"]["cam_overlaps"] == [0, 2]


def test_dataset_source_uses_each_cameras_values(tmp_path):
    from tpods_vision.calibration.export import cameras_from_dataset
    from tpods_vision.datasets.generate import generate
    from tpods_vision.datasets.recipe import recipe_from_dict

    ds = tmp_path / "ds"
    generate(recipe_from_dict({"dataset": {"sequences": 1, "frames_per_sequence": 1},
                               "camera": {"resolution": "QQVGA", "supersample": 1,
                                          "table_texture_px": 32}}), ds, workers=1,
             progress=False)
    man = json.loads((ds / "manifest.json").read_text())
    cams = cameras_from_dataset(ds, module=1)
    assert [c.name for c in cams] == [f"m1/{f}" for f in SIDE_FACES]
    for c in cams:
        m = man["cameras"][c.name]
        assert c.intrinsics.fx == m["intrinsics"]["fx"]
        np.testing.assert_array_equal(c.T_b_c, np.asarray(m["T_b_c"]))
    out = tmp_path / "chain.yaml"
    assert tpods(["calibrate", "export", "--format", "kalibr", "--dataset", str(ds),
                  "--module", "1", "--out", str(out)]) == 0
    assert yaml.safe_load(out.read_text())["cam0"]["rostopic"] == "/m1/px/image_raw"


def _cli(*argv):
    return subprocess.run([sys.executable, "-m", "tpods_vision.cli", *argv],
                          capture_output=True, text=True, timeout=120)


def _one_line_exit2(res, *needles):
    assert res.returncode == 2, (res.returncode, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_bad_input_is_one_line(tmp_path, files):
    intr, ext, _ = files
    k3 = tmp_path / "k3.yaml"
    CameraIntrinsics(width=320, height=240, fx=230.0, fy=230.0, cx=159.5, cy=119.5,
                     dist=(-0.1, 0.02, 0.0, 0.0, 0.004)).to_yaml(k3)
    _one_line_exit2(_cli("calibrate", "export", "--format", "kalibr", "--intrinsics", str(k3),
                         "--out", str(tmp_path / "c.yaml")), "k3", "radtan")
    nan = tmp_path / "nan.yaml"
    text = intr.read_text()
    assert "231.69999999999999" in text
    nan.write_text(text.replace("231.69999999999999", ".nan"))
    _one_line_exit2(_cli("calibrate", "export", "--format", "ros", "--intrinsics", str(nan),
                         "--out", str(tmp_path / "r")), str(nan), "finite")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"cameras": {"+x": {"T_b_c": [[1, 0], [0, 1]]}}}))
    _one_line_exit2(_cli("calibrate", "export", "--format", "kalibr", "--intrinsics", str(intr),
                         "--extrinsics", str(bad), "--out", str(tmp_path / "c.yaml")),
                    str(bad), "cameras.+x.T_b_c")
    _one_line_exit2(_cli("calibrate", "export", "--format", "ros", "--intrinsics", str(intr),
                         "--imu", "--out", str(tmp_path / "r")), "--imu")
    _one_line_exit2(_cli("calibrate", "export", "--format", "kalibr", "--dataset",
                         str(tmp_path / "nope"), "--out", str(tmp_path / "c.yaml")), "nope")


def test_files_source_without_extrinsics_is_nominal(files):
    intr, _, _ = files
    cams = cameras_from_files(intr)
    for c, f in zip(cams, SIDE_FACES, strict=True):
        np.testing.assert_array_equal(c.T_b_c, camera_extrinsics(f))


def test_yaml_is_safe_loadable_block_layout(tmp_path, files):
    intr, _, _ = files
    out = tmp_path / "c.yaml"
    assert tpods(["calibrate", "export", "--format", "kalibr", "--intrinsics", str(intr),
                  "--out", str(out)]) == 0
    text = Path(out).read_text()
    assert "!!" not in text and text.startswith("cam0:\n")  # plain YAML, no python tags
