"""The Rerun web viewer that `tpods view` serves, loaded in headless Chromium (Playwright):
the page renders (a screenshot that is not blank) and the recording's entity paths are
listed in its panels (read back from the screenshot by OCR, since the viewer draws its
whole UI on a canvas).

Needs Debian's ``chromium`` and ``tesseract-ocr`` (apt) and the ``playwright`` Python
package (pip, in the dev extra; its bundled driver drives the system Chromium, no browser
download). A missing one fails the test with what to install.
"""

from __future__ import annotations

import dataclasses
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def _need(tool: str, how: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.fail(f"{tool} is needed for this test: {how}")
    return path


def _free_ports(n: int) -> list[int]:
    socks = []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _seen(word: str, text: str) -> bool:
    """``word`` in the OCR text: as a substring, or (words of 6+ letters) as a token that
    differs by OCR's one-character confusions ('plus3sigma' read as 'plusasigma'):
    similarity ratio >= 0.85 at the same length."""
    if word in text:
        return True
    if len(word) < 6:
        return False
    import difflib
    import re

    return any(len(tok) == len(word)
               and difflib.SequenceMatcher(None, tok, word).ratio() >= 0.85
               for tok in re.findall(r"[a-z0-9]+", text))


def test_seen_tolerates_one_ocr_confusion_only():
    assert _seen("plus3sigma", "x plusasigma y") and _seen("truth", "the truth")
    assert not _seen("plus3sigma", "minus3sigma") and not _seen("plus3sigma", "plusabcdma")
    assert not _seen("nis", "nls")


def test_web_viewer_renders_the_run_and_lists_its_entities(tmp_path):
    chromium = _need("chromium", "apt-get install -y chromium")
    tesseract = _need("tesseract", "apt-get install -y tesseract-ocr")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("the playwright package is needed: pip install -e '.[dev]'")
    import cv2

    from tpods_vision.closedloop.assemble import execute, resolve_scenario

    sc = resolve_scenario("static-0.5m")
    sc = dataclasses.replace(sc, duration_s=2.0,
                             sensing=dataclasses.replace(sc.sensing, mode="mocap"))
    execute(sc, tmp_path / "run", progress=False, plots=False)
    web, grpc = _free_ports(2)
    proc = subprocess.Popen([sys.executable, "-m", "tpods_vision.cli", "view",
                             str(tmp_path / "run"), "--web-port", str(web), "--grpc-port",
                             str(grpc), "--duration", "120"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # entity path components: in the Streams panel (m0/estimate/, m0/error/, m0/nis) and
    # the plots' legends (series are named by their entity: est, truth, plus3sigma, ...)
    want = ("estimate", "error", "nis", "minus3sigma", "plus3sigma", "truth", "/mean",
            "tpods-view")
    text, shot = "", tmp_path / "viewer.png"
    try:
        line = proc.stdout.readline()
        assert "served at" in line, line + proc.stderr.read()
        url = line.split("served at ")[1].split()[0]
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, headless=True, args=[
                "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--ignore-gpu-blocklist"])
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url, timeout=60_000)
            t_end = time.monotonic() + 90
            while time.monotonic() < t_end:
                time.sleep(3)
                page.screenshot(path=str(shot))
                text = subprocess.run([tesseract, str(shot), "-"], capture_output=True,
                                      text=True, timeout=60).stdout.lower()
                if all(_seen(w, text) for w in want):
                    break
            browser.close()
    finally:
        proc.terminate()
        proc.wait(10)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (800, 1280)
    # not blank: many colours, real contrast
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 200 and float(img.std()) > 20
    missing = [w for w in want if not _seen(w, text)]
    assert not missing, f"entity names not listed in the viewer: {missing}\nOCR: {text[:800]}"
