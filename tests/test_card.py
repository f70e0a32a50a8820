"""Dataset card: README.md + contact_sheet.png written by generate, `tpods dataset info`.

The statistics are checked against a second computation from the loader's samples and
the rig's tag layout (tag normals from the corners' 3-D cross product, not from the
pose matrix the card uses), and the geometry helpers against closed forms.
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from tpods_vision.datasets.card import (
    CARD,
    SHEET,
    THUMB_W,
    Distribution,
    compute_card,
    contact_sheet_png,
    quad_edge_px,
    recipe_toml,
    render_markdown,
    view_angles_deg,
)
from tpods_vision.datasets.generate import generate, repair
from tpods_vision.datasets.recipe import Recipe, recipe_from_dict
from tpods_vision.datasets.verify import verify

from tpods_vision import datasets
from tpods_vision.geometry import make_transform
from tpods_vision.vision.rig import RigConfig, module_tags

SMALL = {"dataset": {"name": "card", "seed": 11, "sequences": 2, "frames_per_sequence": 2},
         "scene": {"modules": 3, "motion": "constant_velocity", "speed_mps_std": 0.02,
                   "range_m": [0.3, 0.8], "bearing_deg": [-30.0, 30.0]},
         "camera": {"resolution": "QQVGA", "supersample": 1, "table_texture_px": 64}}


@pytest.fixture(scope="module")
def ds_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("card")
    generate(recipe_from_dict(SMALL), out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def card(ds_dir):
    return compute_card(ds_dir, json.loads((ds_dir / "manifest.json").read_text()))


def _front_matter(text: str) -> dict:
    m = re.match(r"^---\n(.*?)\n---\n", text, re.S)
    assert m, "README.md must start with YAML front matter"
    return yaml.safe_load(m.group(1))


# --------------------------------------------------------------------------- closed forms

def test_view_and_off_axis_angles_closed_form():
    # a tag 0.5 m ahead on the optical axis, turned by theta about the camera's y axis:
    # view angle theta, off-axis 0; a tag at (x, 0, z) facing -z_c: view = off-axis = atan(x/z)
    thetas = np.radians([0.0, 10.0, 45.0, 80.0])
    T = []
    for th in thetas:
        c, s = np.cos(th), np.sin(th)
        R_face = np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]])  # +z_t towards the camera
        Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        T.append(make_transform(Ry @ R_face, [0.0, 0.0, 0.5]))
    view, axis = view_angles_deg(np.stack(T))
    np.testing.assert_allclose(view, np.degrees(thetas), atol=1e-9)
    np.testing.assert_allclose(axis, 0.0, atol=1e-9)
    T2 = make_transform(np.diag([-1.0, 1.0, -1.0]), [0.3, 0.0, 0.4])
    view, axis = view_angles_deg(T2[None])
    np.testing.assert_allclose(view, np.degrees(np.arctan2(0.3, 0.4)), atol=1e-9)
    np.testing.assert_allclose(axis, np.degrees(np.arctan2(0.3, 0.4)), atol=1e-9)


def test_quad_edge_closed_form():
    # a square tag of edge s head-on at depth z through a pinhole camera: f s / z pixels
    f, s, z = 115.0, 0.056, 0.4
    half = s / 2
    P = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    uv = f * P[:, :2] / P[:, 2:] + [80.0, 60.0]
    np.testing.assert_allclose(quad_edge_px(uv[None]), [f * s / z], rtol=1e-12)
    # a 3 x 4 rectangle: mean side 3.5
    np.testing.assert_allclose(quad_edge_px(np.array([[[0, 0], [3, 0], [3, 4], [0, 4]]])), [3.5])


def test_distribution_quantiles_and_empty():
    d = Distribution.of(np.arange(101.0))
    assert (d.n, d.min, d.p5, d.median, d.p95, d.max, d.mean) == (101, 0.0, 5.0, 50.0, 95.0,
                                                                  100.0, 50.0)
    assert Distribution.of([]).median is None and Distribution.of([]).n == 0
    with pytest.raises(ValueError, match="non-finite"):
        Distribution.of([1.0, np.nan])


def test_recipe_toml_round_trips():
    from tpods_vision.datasets.recipe import load_recipe

    from tpods_vision.resources import config_path

    shipped = sorted(Path(str(config_path("datasets", "default.toml"))).parent.glob("*.toml"))
    assert len(shipped) >= 2
    for rec in (Recipe(), recipe_from_dict(SMALL), *(load_recipe(p) for p in shipped)):
        back = recipe_from_dict(tomllib.loads(recipe_toml(rec.to_dict())))
        assert back == rec


# --------------------------------------------------------------------------- on a dataset

def test_card_files_listed_and_verified(ds_dir):
    man = json.loads((ds_dir / "manifest.json").read_text())
    assert CARD in man["files"] and SHEET in man["files"]
    assert man["counts"]["files"] == len(man["files"]) + 1
    rep = verify(ds_dir)
    assert rep.ok and rep.checked == len(man["files"])


def test_readme_is_the_card_and_hf_front_matter(ds_dir, card):
    text = (ds_dir / CARD).read_text(encoding="utf-8")
    assert text == render_markdown(card)  # the card read back gives the same README
    meta = _front_matter(text)
    assert meta["configs"][0]["data_files"][0] == {"split": "train", "path": "truth/*.parquet"}
    assert meta["pretty_name"] == "card"
    # the README's recipe block is a recipe file for the same dataset
    block = re.search(r"```toml\n(.*?)```", text, re.S).group(1)
    assert recipe_from_dict(tomllib.loads(block)) == recipe_from_dict(SMALL)
    for key in ("range_m", "view_angle_deg", "tag_edge_px", "visible_fraction", "Root seed `11`",
                f"]({SHEET})"):
        assert key in text


def test_statistics_against_independent_computation(ds_dir, card):
    ds = datasets.open(ds_dir)
    rig = RigConfig()
    T_b_t = {(k, t.tag_id): (t.T_b_t, t.edge_m) for k in range(3) for t in module_tags(k, rig)}
    rng, cam_d, view, axis, edge, per_img = [], [], [], [], [], []
    n_proj = n_in = n_face = n_occ = 0
    frames_vis = set()
    for s in ds:
        if s.camera == "m0/+x":
            rng += [np.linalg.norm(s.T_o_t[k][:3, 3]) for k in (1, 2)]
        cam_d += [np.linalg.norm(s.T_c_b[k][:3, 3]) for k in range(3) if k != s.module]
        per_img.append(len(s.visible_tags))
        if s.visible_tags:
            frames_vis.add(s.frame)
        for t in s.tags:
            n_proj += 1
            n_in += t.in_image
            n_face += t.facing
            n_occ += t.occluded
            if not t.visible:
                continue
            T, e = T_b_t[(t.module, t.id)]
            h = e / 2
            corners_t = np.array([[-h, h, 0, 1], [h, h, 0, 1], [h, -h, 0, 1], [-h, -h, 0, 1]])
            P = (s.T_c_b[t.module] @ T @ corners_t.T).T[:, :3]
            centre = P.mean(axis=0)
            normal = np.cross(P[1] - P[0], P[0] - P[3])  # x_t cross y_t = z_t
            normal /= np.linalg.norm(normal)
            view.append(np.degrees(np.arccos(normal @ -centre / np.linalg.norm(centre))))
            axis.append(np.degrees(np.arccos(centre[2] / np.linalg.norm(centre))))
            c = t.corners_px
            edge.append(np.mean([np.linalg.norm(c[i] - c[(i + 1) % 4]) for i in range(4)]))
    want = {"range_m": rng, "camera_to_target_m": cam_d, "view_angle_deg": view,
            "off_axis_deg": axis, "tag_edge_px": edge, "visible_tags_per_image": per_img}
    assert len(view) > 5
    for k, v in want.items():
        d = card.statistics[k]
        assert d.n == len(v), k
        np.testing.assert_allclose([d.min, d.median, d.max, d.mean],
                                   [np.min(v), np.median(v), np.max(v), np.mean(v)],
                                   rtol=1e-9, atol=1e-9, err_msg=k)
    v = card.visibility
    assert (v.projected, v.in_image, v.facing, v.occluded) == (n_proj, n_in, n_face, n_occ)
    assert v.visible == len(view) and v.images == len(ds)
    assert v.images_with_visible_tag == sum(1 for n in per_img if n)
    assert v.frames == 4 and v.frames_with_visible_tag == len(frames_vis)
    assert card.counts["images"] == len(ds) and card.resolution == "160x120"
    # the sampled ranges lie inside the recipe's (static target + 0.2 s of slow drift)
    assert 0.25 < card.statistics["range_m"].min <= card.statistics["range_m"].max < 0.85


def test_contact_sheet_grid_and_outlines(ds_dir):
    img = cv2.imread(str(ds_dir / SHEET), cv2.IMREAD_COLOR)
    assert img is not None
    n = 4  # 4 frames, one thumbnail each, 4 columns; QQVGA enlarged 2x to THUMB_W
    scale = THUMB_W // 160
    assert img.shape[1] == n * (THUMB_W + 2) + 2
    assert img.shape[0] == 120 * scale + 14 + 4
    # green outlines of visible tags are drawn (pure green pixels exist), image not blank
    b, g, r = img[..., 0].astype(int), img[..., 1].astype(int), img[..., 2].astype(int)
    assert np.sum((g > 200) & (r < 80) & (b < 80)) > 20
    assert img.std() > 10
    # deterministic
    man = json.loads((ds_dir / "manifest.json").read_text())
    again = contact_sheet_png(ds_dir, man, 3)
    assert again == (ds_dir / SHEET).read_bytes()


def test_info_prints_the_card(ds_dir, card, capsys, tmp_path):
    from tpods_vision.cli import main as tpods

    assert tpods(["dataset", "info", str(ds_dir), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["card"] == card.to_dict()
    assert info["contact_sheet"] == str(ds_dir / SHEET)
    assert tpods(["dataset", "info", str(ds_dir)]) == 0
    out = capsys.readouterr().out
    for k in ("range_m", "view_angle_deg", "tag_edge_px", "images_with_visible_tag",
              "visible_fraction", "seed", "scene.range_m", "[0.3, 0.8]"):
        assert k in out
    med = card.statistics["tag_edge_px"].median
    assert f"{med:.4g}" in out
    sheet = tmp_path / "s.png"
    assert tpods(["dataset", "info", str(ds_dir), "--sheet", str(sheet), "--samples", "2",
                  "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["contact_sheet"] == str(sheet)
    assert cv2.imread(str(sheet)).shape[1] == 2 * (THUMB_W + 2) + 2


def test_repair_restores_the_card(tmp_path):
    out = tmp_path / "ds"
    rec = {**SMALL, "dataset": {**SMALL["dataset"], "sequences": 1, "frames_per_sequence": 1},
           "scene": {**SMALL["scene"], "modules": 2}}
    generate(recipe_from_dict(rec), out, workers=1, progress=False)
    before = {p: (out / p).read_bytes() for p in (CARD, SHEET, "manifest.json")}
    (out / CARD).unlink()
    (out / SHEET).write_bytes(b"x")
    rep = verify(out)
    assert rep.missing == (CARD,) and rep.corrupt == (SHEET,)
    repair(out, progress=False)
    assert verify(out).ok
    assert {p: (out / p).read_bytes() for p in before} == before
