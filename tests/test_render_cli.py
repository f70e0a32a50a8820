"""``tpods render``: PNG per camera, truth.json, table and --json output."""

from __future__ import annotations

import json

import cv2
import numpy as np

from tpods_vision.cli import main


def test_render_command_writes_pngs_and_truth(tmp_path, capsys) -> None:
    out = tmp_path / "r"
    assert main(["render", "--out", str(out), "--json", "--ideal", "--no-distortion"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["images"]) == 8
    truth = json.loads((out / "truth.json").read_text())
    assert len(truth["cameras"]) == 8 and truth["t"] == 0.0
    img = cv2.imread(doc["images"]["m0/+x"], cv2.IMREAD_UNCHANGED)
    assert img.shape == (240, 320) and img.dtype == np.uint8
    # the default scene: module 1 faces module 0, so m0/+x sees tag 5 (module 1, +x)
    assert 5 in doc["visible_tags"]["m0/+x"]
    cam = next(c for c in truth["cameras"] if c["name"] == "m0/+x")
    t5 = next(t for t in cam["tags"] if t["id"] == 5)
    c = np.array(t5["corners_px"])
    # the tag's black border is dark in the written PNG, just inside each corner
    centre = c.mean(axis=0)
    for p in c:
        q = p + 1.4 * (centre - p) / np.linalg.norm(centre - p)   # 1.4 px inwards
        assert img[int(round(q[1])), int(round(q[0]))] < 50
    sheet = tmp_path / "sheet.png"
    assert main(["render", "--out", str(out), "--resolution", "QQVGA", "--sheet",
                 str(sheet)]) == 0
    txt = capsys.readouterr().out
    assert "160x120" in txt and "truth.json" in txt and "contact sheet" in txt
    png = cv2.imread(str(sheet))
    assert png is not None and png.shape[0] > 200 and png.shape[1] > 400


def test_render_command_bad_scene(tmp_path, capsys) -> None:
    bad = tmp_path / "s.toml"
    bad.write_text("[light]\nelevation_deg = 120\n")
    assert main(["render", "--scene", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "light.elevation_deg" in capsys.readouterr().err
