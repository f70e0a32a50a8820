"""bench/detection_blur.py's side offsets of a detected black square against closed
forms: a tag scaled about its centre moves every side outward by the same amount, a
shifted tag moves opposite sides by +d and -d."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np


def _bench():
    path = Path(__file__).resolve().parents[1] / "bench" / "detection_blur.py"
    spec = importlib.util.spec_from_file_location("bench_detection_blur", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_edge_offsets_closed_forms() -> None:
    off = _bench().edge_offsets
    tc = np.array([[100.0, 50.0], [120.0, 50.0], [120.0, 70.0], [100.0, 70.0]])
    cen = tc.mean(axis=0)
    np.testing.assert_allclose(off(cen + 1.01 * (tc - cen), tc), [0.1] * 4, atol=1e-12)
    # shifted 0.05 px down (+y): the top side moves inward, the bottom outward
    np.testing.assert_allclose(off(tc + [0.0, 0.05], tc), [-0.05, 0.0, 0.05, 0.0],
                               atol=1e-12)
    # a turned tag: the offsets follow the sides, not the image axes
    a = np.radians(30.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    tr = (tc - cen) @ R.T + cen
    np.testing.assert_allclose(off(cen + 0.99 * (tr - cen), tr), [-0.1] * 4, atol=1e-12)
