"""The BOP export read back by a reader written from the BOP format description.

The reader below follows the BOP toolkit's ``docs/bop_datasets_format.md`` (scene-wise
format: camera.json, models/ with models_info.json, <split>/<scene>/scene_camera.json,
scene_gt.json, scene_gt_info.json, rgb|gray/, depth/, mask/, mask_visib/,
test_targets_bop19.json), not this project's writer: it parses the PLY itself, takes
every pose from the JSON files and checks the images against the model geometry with
OpenCV (fillPoly of the projected model's convex hull) and plane geometry.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from tpods_vision.datasets.generate import generate
from tpods_vision.datasets.recipe import recipe_from_dict

from tpods_vision import datasets

RECIPE = {"dataset": {"name": "bop", "seed": 11, "sequences": 2, "frames_per_sequence": 2},
          "scene": {"modules": 3, "motion": "constant_velocity", "speed_mps_std": 0.03,
                    "range_m": [0.3, 0.8], "bearing_deg": [-30.0, 30.0]},
          "camera": {"resolution": "QVGA", "supersample": 1, "table_texture_px": 64}}

CAMERA_KEYS = {"cx", "cy", "fx", "fy", "width", "height", "depth_scale"}
SCENE_CAMERA_KEYS = {"cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c"}
GT_KEYS = {"obj_id", "cam_R_m2c", "cam_t_m2c"}
GT_INFO_KEYS = {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib",
                "visib_fract"}
MODEL_INFO_KEYS = {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"}
TARGET_KEYS = {"scene_id", "im_id", "obj_id", "inst_count"}


# ----------------------------------------------------------------- the reader
def read_ply(path: Path) -> dict:
    """Minimal ASCII PLY reader: vertex properties by name, triangle faces, comments."""
    lines = path.read_text().splitlines()
    assert lines[0] == "ply" and lines[1].startswith("format ascii")
    i, elements, comments = 2, [], []
    while lines[i] != "end_header":
        w = lines[i].split()
        if w[0] == "comment":
            comments.append(lines[i][len("comment "):])
        elif w[0] == "element":
            elements.append([w[1], int(w[2]), []])
        elif w[0] == "property":
            elements[-1][2].append(w[-1])
        i += 1
    body = lines[i + 1:]
    out = {"comments": comments}
    for name, n, props in elements:
        rows, body = body[:n], body[n:]
        if name == "vertex":
            a = np.array([[float(x) for x in r.split()] for r in rows])
            out["vertex"] = {p: a[:, j] for j, p in enumerate(props)}
        elif name == "face":
            f = [[int(x) for x in r.split()] for r in rows]
            assert all(r[0] == 3 for r in f)
            out["faces"] = np.array([r[1:] for r in f])
    return out


def read_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


def read_bop(root: Path, split: str = "train_pbr") -> dict:
    """Load an export per the BOP description, asserting every file and key is there."""
    cam = json.loads((root / "camera.json").read_text())
    assert CAMERA_KEYS <= set(cam)
    info = {int(k): v for k, v in
            json.loads((root / "models" / "models_info.json").read_text()).items()}
    models = {}
    for oid, mi in info.items():
        assert MODEL_INFO_KEYS <= set(mi)
        ply = read_ply(root / "models" / f"obj_{oid:06d}.ply")
        assert {"x", "y", "z", "nx", "ny", "nz"} <= set(ply["vertex"])
        tex = [c.split(None, 1)[1] for c in ply["comments"] if c.startswith("TextureFile")]
        if tex:
            assert {"texture_u", "texture_v"} <= set(ply["vertex"])
            ply["texture"] = read_png(root / "models" / tex[0])
        models[oid] = ply
    scenes = {}
    for sdir in sorted((root / split).iterdir()):
        sc = json.loads((sdir / "scene_camera.json").read_text())
        gt = json.loads((sdir / "scene_gt.json").read_text())
        gi = json.loads((sdir / "scene_gt_info.json").read_text())
        assert set(sc) == set(gt) == set(gi)
        images = {}
        for k in sorted(sc, key=int):
            im = int(k)
            assert SCENE_CAMERA_KEYS <= set(sc[k])
            assert len(gt[k]) == len(gi[k])
            for g, i_ in zip(gt[k], gi[k], strict=True):
                assert GT_KEYS <= set(g) and GT_INFO_KEYS <= set(i_)
                assert g["obj_id"] in models
            rgb = sdir / "rgb" / f"{im:06d}.png"
            img = read_png(rgb if rgb.exists() else sdir / "gray" / f"{im:06d}.png")
            depth = read_png(sdir / "depth" / f"{im:06d}.png")
            assert depth.dtype == np.uint16 and depth.shape == img.shape[:2]
            assert img.shape[:2] == (cam["height"], cam["width"])
            masks = [read_png(sdir / "mask" / f"{im:06d}_{j:06d}.png") > 127
                     for j in range(len(gt[k]))]
            visib = [read_png(sdir / "mask_visib" / f"{im:06d}_{j:06d}.png") > 127
                     for j in range(len(gt[k]))]
            images[im] = {"K": np.reshape(sc[k]["cam_K"], (3, 3)),
                          "depth_scale": float(sc[k]["depth_scale"]),
                          "R_w2c": np.reshape(sc[k]["cam_R_w2c"], (3, 3)),
                          "t_w2c": np.asarray(sc[k]["cam_t_w2c"], dtype=np.float64),
                          "image": img, "depth": depth, "gt": gt[k], "gt_info": gi[k],
                          "mask": masks, "mask_visib": visib}
        scenes[int(sdir.name)] = images
    targets = json.loads((root / "test_targets_bop19.json").read_text())
    assert all(TARGET_KEYS <= set(t) for t in targets)
    return {"camera": cam, "models_info": info, "models": models, "scenes": scenes,
            "targets": targets}


def bop_box(mask: np.ndarray) -> list[int]:
    """(x, y, w, h) as the BOP toolkit's calc_2d_bbox: w = x_max - x_min."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def model_points(ply: dict) -> np.ndarray:
    v = ply["vertex"]
    return np.column_stack([v["x"], v["y"], v["z"]])


# ----------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("bopds")
    generate(recipe_from_dict(RECIPE), out, workers=1, progress=False)
    return datasets.open(out)


@pytest.fixture(scope="module")
def bop_dir(ds, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bop")
    datasets.export_bop(ds, out)
    return out


@pytest.fixture(scope="module")
def bop(bop_dir):
    return read_bop(bop_dir)


# ----------------------------------------------------------------- tests
def test_every_file_and_key_present(bop, ds):
    assert sorted(bop["scenes"]) == list(ds.sequences)
    n_img = sum(len(s) for s in bop["scenes"].values())
    assert n_img == len(ds) == 2 * 2 * 12
    assert sorted(bop["models"]) == [1, 2, 3]
    cam = bop["camera"]
    intr = ds.intrinsics(ds.cameras[0])
    assert (cam["width"], cam["height"], cam["fx"]) == (intr.width, intr.height, intr.fx)
    # every image lists the modules other than the camera's own, in mm
    for images in bop["scenes"].values():
        for im in images.values():
            assert len(im["gt"]) == 2
            for g in im["gt"]:
                d = np.linalg.norm(g["cam_t_m2c"])
                assert 100.0 < d < 3000.0          # mm: the recipe's 0.3-0.8 m and beyond


def test_masks_match_projected_model(bop):
    """mask/ against the convex hull of the PLY vertices projected with cam_K and the gt
    pose (objects entirely in front of the camera, >= 300 px), rasterised two ways:
    pixel centres inside the hull (matplotlib's point-in-polygon; the sampling rule BOP
    renderers use) must give IoU >= 0.98 (measured: >= 0.9996); cv2.fillPoly, which
    also fills the pixels its edges touch (2-6 % more at these sizes), contains the mask
    and gives IoU >= 0.93 (measured 0.94-0.999)."""
    from matplotlib.path import Path as MPath

    ious, ious_fp, n_unoccl = [], [], 0
    for images in bop["scenes"].values():
        for im in images.values():
            H, W = im["depth"].shape
            vv, uu = np.mgrid[0:H, 0:W]
            centres = np.column_stack([uu.ravel(), vv.ravel()])
            hulls = []
            for g, mask, vis in zip(im["gt"], im["mask"], im["mask_visib"], strict=True):
                assert not np.any(vis & ~mask)          # visible part inside the silhouette
                pts = model_points(bop["models"][g["obj_id"]])
                R = np.reshape(g["cam_R_m2c"], (3, 3))
                p_c = pts @ R.T + np.asarray(g["cam_t_m2c"])
                if np.any(p_c[:, 2] <= 20.0):           # (near plane 10 mm)
                    hulls.append(None)
                    continue
                uv = p_c[:, :2] / p_c[:, 2:] @ im["K"][:2, :2].T + im["K"][:2, 2]
                hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(float)
                ref = MPath(hull).contains_points(centres).reshape(H, W)
                hulls.append(ref)
                if ref.sum() < 300:
                    continue
                ious.append((mask & ref).sum() / (mask | ref).sum())
                fp = np.zeros((H, W), np.uint8)
                cv2.fillPoly(fp, [np.round(hull * 256).astype(np.int32)], 1, cv2.LINE_8,
                             shift=8)
                fp = fp.astype(bool)
                ious_fp.append((mask & fp).sum() / (mask | fp).sum())
                assert (mask & ~fp).sum() <= 2      # fillPoly's fill contains the mask
            # an instance no other hull overlaps is entirely visible
            for j, (ref, mask, vis) in enumerate(zip(hulls, im["mask"], im["mask_visib"],
                                                     strict=True)):
                others = [h for i, h in enumerate(hulls) if i != j]
                if ref is not None and mask.sum() > 0 and all(
                        h is not None and not np.any(h & ref) for h in others):
                    assert np.array_equal(vis, mask)
                    n_unoccl += 1
    assert len(ious) >= 10 and n_unoccl >= 3
    assert min(ious) >= 0.98, sorted(ious)[:5]
    assert min(ious_fp) >= 0.93, sorted(ious_fp)[:5]


def test_gt_info_equals_masks(bop):
    n_clipped = 0
    for images in bop["scenes"].values():
        for im in images.values():
            H, W = im["depth"].shape
            for info, mask, vis in zip(im["gt_info"], im["mask"], im["mask_visib"],
                                       strict=True):
                assert info["px_count_all"] == int(mask.sum())
                assert info["px_count_visib"] == int(vis.sum())
                assert info["px_count_valid"] == int((im["depth"][mask] > 0).sum())
                want = vis.sum() / mask.sum() if mask.sum() else 0.0
                assert info["visib_fract"] == pytest.approx(want, abs=1e-12)
                assert info["bbox_visib"] == bop_box(vis)
                ys, xs = np.nonzero(mask)
                touches = len(xs) and (xs.min() == 0 or ys.min() == 0 or xs.max() == W - 1
                                       or ys.max() == H - 1)
                if vis.sum() == 0:
                    assert info["bbox_obj"] == [-1, -1, -1, -1]
                elif not touches:
                    assert info["bbox_obj"] == bop_box(mask)
                else:       # leaves the image: the box extends beyond it, contains the mask
                    x, y, w, h = info["bbox_obj"]
                    bx, by, bw, bh = bop_box(mask)
                    assert x <= bx and y <= by and x + w >= bx + bw and y + h >= by + bh
                    if [x, y, w, h] != [bx, by, bw, bh]:
                        assert x < 0 or y < 0 or x + w > W - 1 or y + h > H - 1
                        n_clipped += 1
    assert n_clipped >= 1       # (occlusion: tests/test_bop_pass.py)


def test_depth_in_mm_on_cube_faces_and_table(bop):
    """Back-projected depth (x depth_scale = mm) lies on the model's surface (visible
    object pixels, in the model frame) and on the table plane z_w = 0 elsewhere."""
    n_obj = n_table = 0
    for images in bop["scenes"].values():
        for im in images.values():
            H, W = im["depth"].shape
            z = im["depth"].astype(np.float64) * im["depth_scale"]       # mm
            vv, uu = np.mgrid[0:H, 0:W]
            Kinv = np.linalg.inv(im["K"])
            rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ Kinv.T
            p_c = rays * z[..., None]
            any_obj = np.zeros((H, W), bool)
            for g, vis in zip(im["gt"], im["mask_visib"], strict=True):
                any_obj |= vis
                if not vis.any():
                    continue
                pts = model_points(bop["models"][g["obj_id"]])
                half = np.abs(pts).max()
                R = np.reshape(g["cam_R_m2c"], (3, 3))
                p_m = (p_c[vis] - np.asarray(g["cam_t_m2c"])) @ R
                assert np.all(z[vis] > 0)
                # on the surface: the largest coordinate is the half edge (mm), inside it
                np.testing.assert_allclose(np.abs(p_m).max(axis=1), half, atol=0.3)
                n_obj += int(vis.sum())
            table = (z > 0) & ~any_obj
            p_w = (p_c[table] - im["t_w2c"]) @ im["R_w2c"]
            np.testing.assert_allclose(p_w[:, 2], 0.0, atol=0.3)
            n_table += int(table.sum())
            # background beyond the table: no depth; rays that miss the table there
    assert n_obj > 5000 and n_table > 100000


def test_models_info_from_the_ply(bop, bop_dir):
    for oid, ply in bop["models"].items():
        pts = model_points(ply)
        mi = bop["models_info"][oid]
        diam = max(np.linalg.norm(a - b) for a in pts for b in pts)
        assert mi["diameter"] == pytest.approx(diam, rel=1e-6)
        for ax, c in zip("xyz", pts.T, strict=True):
            assert mi[f"min_{ax}"] == pytest.approx(c.min(), abs=1e-4)
            assert mi[f"size_{ax}"] == pytest.approx(np.ptp(c), abs=1e-4)
        assert "symmetries_discrete" not in mi and "symmetries_continuous" not in mi
        # outward normals, counter-clockwise triangles; the faces close a cube
        f = ply["faces"]
        cr = np.cross(pts[f[:, 1]] - pts[f[:, 0]], pts[f[:, 2]] - pts[f[:, 0]])
        v = ply["vertex"]
        nrm = np.column_stack([v["nx"], v["ny"], v["nz"]])[f[:, 0]]
        assert np.all(np.einsum("ij,ij->i", cr, nrm) > 0)
        assert 0.5 * np.linalg.norm(cr, axis=1).sum() == pytest.approx(6 * (2 * 50.0) ** 2)


def test_model_texture_carries_the_tags(bop, ds):
    """Detect the tags in each model texture (pupil-apriltags) and find them where the
    PLY's texture coordinates put the manifest's tag centres."""
    from tpods_vision.vision.detection.backends import pupil_detector

    det = pupil_detector("tag36h11", quad_decimate=1.0)
    for oid, ply in bop["models"].items():
        tex = ply["texture"]
        gray = cv2.cvtColor(tex, cv2.COLOR_BGR2GRAY)
        found = {d.tag_id: d.center for d in det.detect(gray)}
        tags = ds.manifest["tags"][str(oid - 1)]
        assert sorted(found) == sorted(t["id"] for t in tags)
        pts = model_points(ply)
        v = ply["vertex"]
        uv = np.column_stack([v["texture_u"], v["texture_v"]])
        Ht, Wt = gray.shape
        for t in tags:
            c_m = np.asarray(t["T_b_t"])[:3, 3] * 1000.0
            # the triangle containing the tag centre (barycentric coordinates)
            hit = None
            for tri in ply["faces"]:
                a, b, c = pts[tri]
                M = np.column_stack([b - a, c - a])
                lam, res, *_ = np.linalg.lstsq(M, c_m - a, rcond=None)
                if np.linalg.norm(M @ lam - (c_m - a)) < 1e-6 and lam.min() >= -1e-9 \
                        and lam.sum() <= 1 + 1e-9:
                    hit = uv[tri[0]] + lam[0] * (uv[tri[1]] - uv[tri[0]]) \
                        + lam[1] * (uv[tri[2]] - uv[tri[0]])
                    break
            assert hit is not None
            px = np.array([hit[0] * Wt - 0.5, (1.0 - hit[1]) * Ht - 0.5])
            np.testing.assert_allclose(found[t["id"]], px, atol=1.5)


def test_test_targets_are_the_visible_instances(bop):
    want = []
    for sid, images in bop["scenes"].items():
        for im_id, im in images.items():
            counts = {}
            for g, i_ in zip(im["gt"], im["gt_info"], strict=True):
                if i_["visib_fract"] >= 0.1:
                    counts[g["obj_id"]] = counts.get(g["obj_id"], 0) + 1
            want += [(sid, im_id, o, c) for o, c in counts.items()]
    got = [(t["scene_id"], t["im_id"], t["obj_id"], t["inst_count"]) for t in bop["targets"]]
    assert sorted(got) == sorted(want) and len(got) > 10


def test_untextured_models_have_the_cube_symmetries(ds, tmp_path):
    datasets.export_bop(ds, tmp_path, depth=False, masks=False, textured_models=False)
    info = json.loads((tmp_path / "models" / "models_info.json").read_text())
    ply = read_ply(tmp_path / "models" / "obj_000001.ply")
    assert not [c for c in ply["comments"] if c.startswith("TextureFile")]
    pts = model_points(ply)
    syms = info["1"]["symmetries_discrete"]
    Rs = [np.eye(3)]
    for s in syms:
        T = np.reshape(s, (4, 4))
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        np.testing.assert_allclose(T[:3, 3], 0, atol=1e-12)
        R = T[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        # maps the model's vertex set onto itself
        moved = pts @ R.T
        assert all(np.min(np.linalg.norm(pts - q, axis=1)) < 1e-6 for q in moved)
        Rs.append(R)
    # 24 distinct rotations, i.e. the whole rotation group of the cube
    assert len({tuple(np.round(R, 6).reshape(-1)) for R in Rs}) == 24
    assert not (tmp_path / "train_pbr" / "000000" / "depth").exists()


def test_verify_covers_the_export(bop_dir, tmp_path):
    from tpods_vision.datasets.verify import verify

    from tpods_vision.cli import main as tpods

    assert verify(bop_dir).ok
    bad = tmp_path / "bop"
    shutil.copytree(bop_dir, bad)
    scene = bad / "train_pbr" / "000000"
    mask = next(p for p in sorted((scene / "mask_visib").glob("*.png"))
                if read_png(p).any())
    # a mask replaced by another valid PNG of the right size: the hash and the
    # consistency with scene_gt_info both catch it
    ok, buf = cv2.imencode(".png", np.zeros(read_png(mask).shape, np.uint8))
    mask.write_bytes(buf.tobytes())
    (scene / "depth" / "000003.png").unlink()
    rep = verify(bad)
    rel = mask.relative_to(bad).as_posix()
    assert not rep.ok and rel in rep.corrupt
    assert "train_pbr/000000/depth/000003.png" in rep.missing
    assert any(rel in p for p in rep.inconsistent)
    assert tpods(["dataset", "verify", str(bad), "--json"]) == 1
    assert tpods(["dataset", "verify", str(bop_dir), "--json"]) == 0


def test_no_undistort_with_depth_is_a_one_line_error(ds, tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "tpods_vision.cli", "dataset", "export-bop",
                        str(ds.root), "--out", str(tmp_path / "b"), "--no-undistort"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "--no-depth-masks" in r.stderr
    r = subprocess.run([sys.executable, "-m", "tpods_vision.cli", "dataset", "export-bop",
                        str(ds.root), "--out", str(tmp_path / "c"), "--no-undistort",
                        "--no-depth-masks", "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / "c" / "train_pbr" / "000000" / "mask").exists()


RANDOMISED = {"dataset": {"name": "bop-rand", "seed": 5, "sequences": 1,
                          "frames_per_sequence": 1},
              "scene": {"range_m": [0.3, 0.6], "bearing_deg": [-20.0, 20.0]},
              "camera": {"resolution": "QVGA", "supersample": 1, "table_texture_px": 64},
              "randomise": {"lens": {"enabled": True, "focal_rel_std": 0.05,
                                     "principal_px_std": 4.0},
                            "tag": {"enabled": True, "edge_mm": [44.0, 50.0]},
                            "distractors": {"enabled": True, "count": [4, 4],
                                            "size_mm": [40.0, 80.0], "height_mm": [4.0, 8.0],
                                            "range_m": [0.15, 0.5]}}}


def test_randomised_lens_tag_size_and_distractors(tmp_path):
    """Lens-randomised: cam_K, the undistortion and the masks use each camera's drawn
    lens (masks against the hull projected with cam_K); a randomised tag size refuses
    textured models; distractors are the generator's and are in the depth."""
    from matplotlib.path import Path as MPath
    from tpods_vision.datasets.loader import open_dataset
    from tpods_vision.datasets.randomise import read_records

    from tpods_vision.vision.camera import CameraConfig

    generate(recipe_from_dict(RANDOMISED), tmp_path / "ds", workers=1, progress=False)
    ds = open_dataset(tmp_path / "ds")
    with pytest.raises(ValueError, match="untextured-models"):
        datasets.export_bop(ds, tmp_path / "t")
    datasets.export_bop(ds, tmp_path / "b", textured_models=False)
    rec = {r["camera"]: r for r in read_records(tmp_path / "ds" / "random" /
                                                "seq_000000.parquet")}
    sc = json.loads((tmp_path / "b" / "train_pbr" / "000000" / "scene_camera.json")
                    .read_text())
    cams = list(ds.manifest["cameras"])
    nominal = CameraConfig(resolution="QVGA").intrinsics()
    n = 0
    for cam in cams:
        K = np.reshape(sc[str(cams.index(cam))]["cam_K"], (3, 3))
        r = rec[cam]
        np.testing.assert_allclose([K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                                   [r["fx"], r["fy"], r["cx"], r["cy"]])
        assert abs(K[0, 0] - nominal.fx) > 1e-6      # really drawn
    bop = read_bop(tmp_path / "b")
    for im in bop["scenes"][0].values():
        H, W = im["depth"].shape
        vv, uu = np.mgrid[0:H, 0:W]
        for g, mask in zip(im["gt"], im["mask"], strict=True):
            pts = model_points(bop["models"][g["obj_id"]])
            p_c = pts @ np.reshape(g["cam_R_m2c"], (3, 3)).T + np.asarray(g["cam_t_m2c"])
            if np.any(p_c[:, 2] <= 20.0):
                continue
            uv = p_c[:, :2] / p_c[:, 2:] @ im["K"][:2, :2].T + im["K"][:2, 2]
            hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(float)
            ref = MPath(hull).contains_points(np.c_[uu.ravel(), vv.ravel()]).reshape(H, W)
            if ref.sum() >= 300:
                assert (mask & ref).sum() / (mask | ref).sum() >= 0.98
                n += 1
    assert n >= 1
    # distractors: the generator's own draw, in the depth above the table, no BOP object
    from tpods_vision.datasets.bop import _distractors
    from tpods_vision.datasets.plan import plan_sequence
    from tpods_vision.datasets.render import DatasetRenderer

    recipe = recipe_from_dict(RANDOMISED)
    drawn = DatasetRenderer(recipe).draws(plan_sequence(recipe, 0))[0].distractors
    assert len(drawn) >= 1 and _distractors(ds)[0] == drawn
    top = max(d.size_m[2] for d in drawn) * 1000.0
    n_dis = 0
    for im in bop["scenes"][0].values():
        H, W = im["depth"].shape
        z = im["depth"].astype(np.float64) * im["depth_scale"]
        vv, uu = np.mgrid[0:H, 0:W]
        rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(im["K"]).T
        other = (z > 0) & ~np.any(im["mask_visib"], axis=0)
        p_w = (rays[other] * z[other][:, None] - im["t_w2c"]) @ im["R_w2c"]
        above = p_w[:, 2] > 0.5
        assert np.all(p_w[above, 2] <= top + 0.3)      # nothing but the table and them
        n_dis += int(above.sum())
    assert n_dis > 20


def test_export_is_deterministic_and_gray_option(ds, bop_dir, tmp_path):
    """The same dataset exports to the same bytes (every file's SHA-256 in
    tpods_bop.json); --gray writes single-channel gray/ images equal to rgb/'s channels."""
    datasets.export_bop(ds, tmp_path / "again")
    a = json.loads((bop_dir / "tpods_bop.json").read_text())["files"]
    b = json.loads((tmp_path / "again" / "tpods_bop.json").read_text())["files"]
    assert a == b and len(a) > 300
    datasets.export_bop(ds, tmp_path / "g", gray=True, depth=False, masks=False)
    g = read_png(tmp_path / "g" / "train_pbr" / "000000" / "gray" / "000005.png")
    rgb = read_png(bop_dir / "train_pbr" / "000000" / "rgb" / "000005.png")
    assert g.ndim == 2 and np.array_equal(rgb[..., 0], g) and np.array_equal(rgb[..., 2], g)
    assert not (tmp_path / "g" / "train_pbr" / "000000" / "rgb").exists()
    from tpods_vision.datasets.verify import verify

    assert verify(tmp_path / "g").ok
