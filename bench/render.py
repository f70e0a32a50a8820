"""Renderer throughput: camera frames per second for the default two-module scene.

The default scene (configs/scenes/default.toml) has 2 modules = 8 cameras; one
``Renderer.render`` call renders all of them for one instant, so camera frames/s =
8 x calls/s. Rows: QVGA and VGA, each with

* pinhole      - no distortion, no sensor effects
* distortion   - OpenCV lens model by remapping, no sensor effects
* all effects  - distortion, vignetting, shot + read noise, 8-bit quantisation and
                 motion blur (the default scene moves slowly: 1 exposure instant)
* all, blur x4 - as above with 4 exposure instants forced (blur_step_px tiny)

in the quality mode (supersample 2, the default) and the fast mode (supersample 1 +
4x MSAA). "cam fps" is one ``render`` call after another, "piped" is
``render_iter`` (the next instant rasterised while the previous one's images form).
Columns split the wall time per call into GL (rasterise + read back), ground truth
(projection, visibility ray casts) and the wait for the image formation (remap, blur
average, vignetting, noise; pool threads over cameras) that remains after the truth.

Usage::

    .venv/bin/python bench/render.py            # full table
    .venv/bin/python bench/render.py --quick    # fewer calls
    .venv/bin/python bench/render.py --profile  # + pyinstrument of QVGA all effects
    .venv/bin/python bench/render.py --json
    .venv/bin/python bench/render.py --range    # tag detection range vs tag edge
    .venv/bin/python bench/render.py --optics   # cost of each RenderConfig.optics effect
    .venv/bin/python bench/render.py --compiled # compiled image formation vs NumPy (CPU)

``--optics`` rows: QVGA, all sensor effects, quality mode, with no optics, then each
effect of ``RenderConfig.optics`` alone (base PSF sigma 0.7 px; thin-lens defocus
with the stock-lens defaults; rolling shutter at the OV7725 QVGA line time
1 / (75 x 240) s) and all three together, on the default scene (module 1 drifting).

``--range`` justifies the rig's tag layout: the observer's +x camera (all sensor
effects on) looks at the target's +x tag at camera-to-tag range d (module centres
d + 0.1 m apart), the
target turned by up to +-20 deg and offset by up to +-0.1 m at random (8 frames per
range, seeded); a detection is pupil-apriltags (tag36h11, full resolution, decision
margin > 15) returning the right id.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace

import numpy as np
from tpods_vision.rendering.renderer import RenderConfig, Renderer
from tpods_vision.rendering.scene import load_scene

from tpods_vision.report import emit_json, machine_info, table
from tpods_vision.report import progress as tqdm  # quiet unless stderr is a tty
from tpods_vision.vision.camera import CameraConfig

GOALS = {"QVGA": 300.0, "VGA": 80.0}   # camera frames/s with all effects (issue 5)


def configs(base: RenderConfig) -> list[tuple[str, str, RenderConfig]]:
    """(resolution, label, config) rows."""
    rows = []
    s = base.sensor
    for res in ("QVGA", "VGA"):
        for mode, ss, msaa in (("quality", 2, 0), ("fast", 1, 4)):
            for label, dist, sensor in (
                    ("pinhole", False, s.effects_off()),
                    ("distortion", True, s.effects_off()),
                    ("all effects", True, s),
                    ("all, blur x4", True, replace(s, blur_step_px=0.01,
                                                   blur_samples_max=4))):
                if mode == "fast" and label in ("pinhole", "distortion"):
                    continue
                cfg = replace(base, camera=CameraConfig(resolution=res, distortion=dist),
                              sensor=sensor, supersample=ss, msaa=msaa)
                rows.append((res, f"{label} [{mode}]", cfg))
    return rows


def measure(cfg: RenderConfig, scene, calls: int) -> dict:
    """Mean wall time per render call and its split (after one warm-up call)."""
    r = Renderer(cfg)
    r.render(scene, 0.0)
    acc = {"gl_s": 0.0, "form_wait_s": 0.0, "truth_s": 0.0}
    t0 = time.perf_counter()
    for i in range(calls):
        r.render(scene, 0.1 * (i + 1))
        for k in acc:
            acc[k] += r.last_timing[k] / calls
    dt = (time.perf_counter() - t0) / calls
    n_cams = len(scene.modules) * 4
    # pipelined: the next instant rasterised while the previous one's images form
    t0 = time.perf_counter()
    for _ in r.render_iter((scene, 0.1 * (i + 1)) for i in range(calls)):
        pass
    dt_pipe = (time.perf_counter() - t0) / calls
    return {"s_per_call": dt, "camera_fps": n_cams / dt, "camera_fps_pipelined":
            n_cams / dt_pipe, "blur_instants": r.last_timing["blur_instants"], **acc}


def optics_configs(base: RenderConfig) -> list[tuple[str, str, RenderConfig]]:
    """(resolution, label, config) rows of ``--optics``."""
    from tpods_vision.vision.optics import (
        DefocusConfig,
        OpticsConfig,
        RollingShutterConfig,
        ov7725_line_time_s,
    )

    cfg = replace(base, camera=CameraConfig(resolution="QVGA"), supersample=2, msaa=0)
    rs = RollingShutterConfig(enabled=True, line_time_s=ov7725_line_time_s(240))
    rows = [("none", OpticsConfig()), ("psf 0.7 px", OpticsConfig(psf_sigma_px=0.7)),
            ("defocus", OpticsConfig(defocus=DefocusConfig(enabled=True))),
            ("rolling shutter", OpticsConfig(rolling_shutter=rs)),
            ("all three", OpticsConfig(psf_sigma_px=0.7, defocus=DefocusConfig(enabled=True),
                                       rolling_shutter=rs))]
    return [("QVGA", f"optics: {lbl}", replace(cfg, optics=o)) for lbl, o in rows]


def detection_range(edges_mm=(56.0, 64.0), resolutions=("QVGA",),
                    ranges=(0.75, 1.0, 1.25, 1.5, 1.75, 2.0, 2.5), frames: int = 8) -> list:
    """Detection rate of the target's +x tag vs range, per tag edge and resolution."""
    import numpy as np
    from tpods_vision.rendering.scene import ModuleGeometry, ModuleState, SceneConfig, TableConfig

    from tpods_vision.model.params import ModuleParams
    from tpods_vision.vision.detection.backends import pupil_detector
    from tpods_vision.vision.rig import RigConfig

    det = pupil_detector("tag36h11", quad_decimate=1.0)
    base = RenderConfig.load()
    out = []
    for res in resolutions:
        for edge in edges_mm:
            # tag + 1-cell quiet zone (half height 1.25 edge / 2) with its bottom 3 mm
            # above the face's lower edge (the default: 56 mm -> offset -12 mm); the
            # camera (an M12 lens, ~14 mm across) just above the quiet zone
            half = 1.25 * edge / 2
            rig = RigConfig(tag_edge_mm=edge, tag_offset_z_mm=-47.0 + half,
                            camera_offset_z_mm=max(30.0, -47.0 + 2 * half + 7.0))
            r = Renderer(replace(base, camera=CameraConfig(resolution=res)),
                         ModuleGeometry(ModuleParams(), rig))
            rng = np.random.default_rng(np.random.SeedSequence(5, spawn_key=(int(edge),)))
            for d in ranges:
                hits = 0
                for i in range(frames):
                    sc = SceneConfig(seed=i, table=TableConfig(texture_px=512), modules=(
                        ModuleState(0.0, 0.0, 0.0),
                        ModuleState(d + 0.1, rng.uniform(-0.1, 0.1), 180 + rng.uniform(-20, 20))))
                    img = r.render(sc, 0.1 * i).images["m0/+x"]
                    ids = [x.tag_id for x in det.detect(img) if x.decision_margin > 15]
                    hits += 5 in ids
                px_cell = r.intrinsics.fx * edge / 1000 / 8 / d   # cell size at range d
                out.append({"resolution": res, "tag_edge_mm": edge, "range_m": d,
                            "px_per_cell": px_cell, "detection_rate": hits / frames})
    return out


def thread_cpu() -> dict[str, float]:
    """CPU seconds of this process's threads by kind: "llvmpipe" (Mesa's raster
    threads, by name) and "python" (every other thread), from /proc/self/task."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {"llvmpipe": 0.0, "python": 0.0}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                comm = f.read().strip()
            with open(f"/proc/self/task/{tid}/stat") as f:
                st = f.read().rsplit(")", 1)[1].split()
        except OSError:         # a thread that ended meanwhile
            continue
        out["llvmpipe" if comm.startswith("llvmpipe") else "python"] += \
            (int(st[11]) + int(st[12])) / tick
    return out


def compiled_ab(blocks: int = 6, per_block: int = 10) -> dict:
    """The image formation compiled (``rendering.imaging.COMPILED``) against the NumPy
    path, alternating blocks of renders of the default scene with every camera drawn
    (still-camera reuse off): the least CPU ms per render of the non-llvmpipe threads
    (image formation, truth, GL calls) and of llvmpipe, and whether the images are the
    same bits."""
    import hashlib

    from tpods_vision.rendering import imaging

    scene = load_scene()
    rend = Renderer()
    rend.reuse_still = False
    rend.render(scene, 0.0)
    best = {k: {"python": np.inf, "llvmpipe": np.inf} for k in ("numpy", "compiled")}
    digests: dict[str, list[str]] = {"numpy": [], "compiled": []}
    saved = imaging.COMPILED
    try:
        for b in range(blocks):
            for kind in ("numpy", "compiled"):
                imaging.COMPILED = kind == "compiled"
                h = hashlib.sha1()
                c0 = thread_cpu()
                for i in range(per_block):
                    res = rend.render(scene, 0.1 * (b * per_block + i + 1))
                    for name in sorted(res.images):
                        h.update(res.images[name].tobytes())
                c1 = thread_cpu()
                digests[kind].append(h.hexdigest())
                for k in ("python", "llvmpipe"):
                    best[kind][k] = min(best[kind][k], 1e3 * (c1[k] - c0[k]) / per_block)
    finally:
        imaging.COMPILED = saved
    return {"cpu_ms_per_render": best, "same_bits": digests["numpy"] == digests["compiled"],
            "renders": blocks * per_block}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls per row")
    ap.add_argument("--profile", action="store_true", help="pyinstrument profile of the "
                    "QVGA all-effects quality row")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--range", action="store_true", help="tag detection range vs edge "
                    "instead of throughput")
    ap.add_argument("--optics", action="store_true", help="throughput with each lens / "
                    "rolling-shutter effect alone (QVGA) instead of the main rows")
    ap.add_argument("--compiled", action="store_true", help="CPU per render with the "
                    "compiled image formation against the NumPy path (alternating blocks, "
                    "same-bits check) instead of the main rows")
    args = ap.parse_args(argv)
    if args.compiled:
        r = compiled_ab(3 if args.quick else 6)
        info = machine_info()
        if args.json:
            emit_json({"machine": info, **r})
            return 0
        cpu = r["cpu_ms_per_render"]
        print(table(["image formation", "python threads CPU ms", "llvmpipe CPU ms"],
                    [[k, v["python"], v["llvmpipe"]] for k, v in cpu.items()],
                    title="bench/render.py --compiled: default scene, 8 cameras drawn per "
                          "render (least over blocks of 10)"))
        print(f"python threads: numpy / compiled = "
              f"{cpu['numpy']['python'] / cpu['compiled']['python']:.2f}; "
              f"same bits: {r['same_bits']}; machine: load {info['load_avg_1min']:.2f}, "
              f"{info['cpus']} cpus (CPU time from /proc, 10 ms ticks)")
        return 0
    if args.range:
        rows = detection_range()
        if args.json:
            emit_json({"machine": machine_info(), "rows": rows})
        else:
            print(table(["res", "tag edge mm", "range m", "px/cell", "detected"],
                        [[o["resolution"], o["tag_edge_mm"], o["range_m"], o["px_per_cell"],
                          o["detection_rate"]] for o in rows],
                        title="bench/render.py --range: +x tag of the target, all effects"))
        return 0
    scene = load_scene()
    base = RenderConfig.load()
    rows = optics_configs(base) if args.optics else configs(base)
    out = []
    for res, label, cfg in tqdm(rows, desc="bench/render", file=sys.stderr):
        calls = (3 if args.quick else 10) if res == "QVGA" else (2 if args.quick else 5)
        m = measure(cfg, scene, calls)
        out.append({"resolution": res, "config": label, **m})
    from tpods_vision.rendering.gl import get_context

    ctx = get_context()
    info = {**machine_info(), "gl_renderer": ctx.info["GL_RENDERER"],
            "gl_version": ctx.info["GL_VERSION"]}
    prof_txt = None
    if args.profile and not args.optics:
        from pyinstrument import Profiler

        cfg = next(c for r, lbl, c in rows if r == "QVGA" and lbl == "all effects [quality]")
        rend = Renderer(cfg)
        rend.render(scene, 0.0)
        p = Profiler()
        p.start()
        for i in range(5):
            rend.render(scene, 0.1 * (i + 1))
        p.stop()
        prof_txt = p.output_text(unicode=False, color=False)
    if args.json:
        emit_json({"machine": info, "goals_camera_fps": GOALS, "rows": out,
                   "profile": prof_txt})
        return 0
    print(table(["res", "config", "cam fps", "piped", "ms/call", "GL ms", "truth ms",
                 "wait ms", "instants"],
                [[o["resolution"], o["config"], o["camera_fps"], o["camera_fps_pipelined"],
                  1e3 * o["s_per_call"], 1e3 * o["gl_s"], 1e3 * o["truth_s"],
                  1e3 * o["form_wait_s"], o["blur_instants"]] for o in out],
                title="bench/render.py: default two-module scene, 8 cameras per call",
                digits=3))
    print(f"goals (all effects): QVGA {GOALS['QVGA']:.0f}, VGA {GOALS['VGA']:.0f} camera "
          "frames/s")
    print("machine: " + ", ".join(f"{k}={v}" for k, v in info.items()))
    print("note: shared machine; the load average above makes these figures pessimistic")
    if prof_txt:
        print(prof_txt)
    return 0


if __name__ == "__main__":
    sys.exit(main())
