"""Benchmark of dataset generation: frames/s per worker, 2-worker speed-up, overhead.

    .venv/bin/python bench/dataset.py [--recipe configs/datasets/default.toml]
                                      [--sequences 8] [--frames 4] [--json]

A "frame" is one instant: every camera of every module (8 images for 2 modules).
Measured:
- rendering alone: ``DatasetRenderer.render_instant`` over the same sequence plans,
  in this process, renderer warmed up (the floor);
- generation, 1 worker (in-process, renderer warmed up): render + PNG encode + hash +
  atomic writes + Parquet + markers + manifest; per-frame cost vs rendering alone;
- generation, 2 workers (forkserver processes, each creating its own EGL renderer):
  wall-clock speed-up over 1 worker, with and without the workers' start-up
  (start-up measured separately: a fresh pool of 2 ready to render).
- depth and masks (issue 19): the geometry pass (``rendering.passes.GeometryPass``:
  depth, instance map, per-instance silhouettes) over the same instants with the same
  renderer and GL context, plus the PNG encodes of a BOP export's depth/ (16-bit) and
  mask/ + mask_visib/ per instance; cost of "render + depth + masks" against rendering
  alone (goal: at most 1.5x) and images per second per worker with them on, measured
  interleaved per instant (render, then its depth and masks: both see the same load;
  per instant the fastest of --repeat);
- the BOP export of the 1-worker dataset (``export_bop``) with and without depth and
  masks (images per second).
The machine is shared: timings are pessimistic.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from tpods_vision.report import machine_info

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def machine() -> dict:
    """The shared machine facts (report.machine_info) plus the OpenCV version."""
    import cv2

    return {**machine_info(), "opencv": cv2.__version__}


def worker_startup_s(recipe_json: str, workers: int = 2) -> float:
    """Wall time for a worker pool (as generate() starts it) to be ready to render."""
    from concurrent.futures import ProcessPoolExecutor

    from tpods_vision.datasets.generate import _mp_context, warm_worker

    t0 = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=_mp_context()) as pool:
        list(pool.map(warm_worker, [recipe_json] * workers))
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default=str(ROOT / "configs" / "datasets" / "default.toml"))
    ap.add_argument("--sequences", type=int, default=16)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=2,
                    help="repetitions; the fastest of each measurement is reported")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    from tpods_vision.datasets.format import encode_png
    from tpods_vision.datasets.generate import _renderer, generate
    from tpods_vision.datasets.plan import plan_sequence
    from tpods_vision.datasets.recipe import load_recipe

    from tpods_vision.report import emit_json, table

    recipe = load_recipe(args.recipe)
    recipe = dataclasses.replace(recipe, dataset=dataclasses.replace(
        recipe.dataset, sequences=args.sequences, frames_per_sequence=args.frames))
    n = recipe.n_frames
    n_cam = len(recipe.cameras)
    plans = [plan_sequence(recipe, s) for s in range(recipe.dataset.sequences)]

    t0 = time.perf_counter()
    rend = _renderer(recipe.to_json())       # the same cached renderer generate() uses
    init_s = time.perf_counter() - t0
    rend.render_instant(plans[0], 0)         # warm-up (table texture, atlases)
    render_s = float("inf")
    last = None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        for p in plans:
            for i in range(len(p.times)):
                last = rend.render_instant(p, i)
        render_s = min(render_s, time.perf_counter() - t0)
    imgs = last[0]
    # depth and masks: one geometry pass per instant (same renderer, same GL context)
    import numpy as np
    from tpods_vision.datasets.bop import (
        depth_to_png_units,
        encode_mask,
        encode_png16,
        export_bop,
    )
    from tpods_vision.rendering.passes import GeometryPass
    from tpods_vision.rendering.scene import TableConfig

    gp = GeometryPass.for_renderer(rend.renderer, TableConfig().size_m)
    items = [(p, i) for p in plans for i in range(len(p.times))]
    gp.render_scene(rend.renderer, rend._scene(*items[0]))     # warm-up (framebuffers)

    def depth_masks(sc) -> int:
        """The pass and the PNG encodes of an export's depth/ and mask/, mask_visib/."""
        frames = gp.render_scene(rend.renderer, sc)
        n_m = 0
        for fr in frames:
            encode_png16(depth_to_png_units(fr.depth_m, 0.1), recipe.dataset.png_compression)
            for k, sil in fr.silhouettes.items():
                for m in (sil, fr.visible(k)):
                    encode_mask(m, recipe.dataset.png_compression)
                    n_m += 1
        return n_m

    # interleaved per instant (render, then its depth and masks), so that both see the
    # same machine load; per instant the fastest of the repetitions
    t_render = np.full(len(items), np.inf)
    t_pass = np.full(len(items), np.inf)
    t_dm = np.full(len(items), np.inf)
    n_masks = 0
    for _ in range(args.repeat):
        for j, (p, i) in enumerate(items):
            sc = rend._scene(p, i)
            t0 = time.perf_counter()
            rend.render_instant(p, i)
            t1 = time.perf_counter()
            gp.render_scene(rend.renderer, sc)
            t2 = time.perf_counter()
            n_masks = depth_masks(sc)
            t3 = time.perf_counter()
            t_render[j] = min(t_render[j], t1 - t0)
            t_pass[j] = min(t_pass[j], t2 - t1)
            t_dm[j] = min(t_dm[j], t3 - t2)
    gp.release()
    render_il_s, pass_s, dm_s = float(t_render.sum()), float(t_pass.sum()), float(t_dm.sum())
    enc_s_per_image = max(dm_s - pass_s, 0.0) / (n * n_cam)
    n_masks_per_image = n_masks / n_cam
    n_img = n * n_cam
    t0 = time.perf_counter()
    reps = 20
    for _ in range(reps):
        for im in imgs.values():
            encode_png(im, recipe.dataset.png_compression)
    png_ms = (time.perf_counter() - t0) / (reps * len(imgs)) * 1e3

    tmp = Path(tempfile.mkdtemp(prefix="tpods-bench-ds-"))
    try:
        gen1_s = gen2_s = float("inf")
        for r in range(args.repeat):
            t0 = time.perf_counter()
            generate(recipe, tmp / f"w1-{r}", workers=1, progress=False)
            gen1_s = min(gen1_s, time.perf_counter() - t0)
            t0 = time.perf_counter()
            generate(recipe, tmp / f"w2-{r}", workers=2, progress=False)
            gen2_s = min(gen2_s, time.perf_counter() - t0)
        same = all((tmp / "w1-0" / p.relative_to(tmp / "w2-0")).read_bytes() == p.read_bytes()
                   for p in (tmp / "w2-0").rglob("*") if p.is_file())
        from tpods_vision import datasets

        ds = datasets.open(tmp / "w1-0")
        bop_s = bop0_s = float("inf")
        for r in range(args.repeat):
            t0 = time.perf_counter()
            export_bop(ds, tmp / f"bop-{r}")
            bop_s = min(bop_s, time.perf_counter() - t0)
            t0 = time.perf_counter()
            export_bop(ds, tmp / f"bop0-{r}", depth=False, masks=False)
            bop0_s = min(bop0_s, time.perf_counter() - t0)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    # start-up of the worker processes: imports + EGL context + renderer resources; each of
    # the 2 workers pays it once, in parallel
    startup_s = min(worker_startup_s(recipe.to_json()) for _ in range(args.repeat))
    gen2_steady = max(gen2_s - startup_s, 1e-9)
    out = {
        "machine": machine(),
        "recipe": {"resolution": recipe.camera.resolution, "cameras": n_cam, "frames": n,
                   "sequences": recipe.dataset.sequences},
        "renderer_init_s": init_s,
        "pool_2_workers_startup_s": startup_s,
        "render_only_frames_per_s": n / render_s,
        "png_encode_ms_per_image": png_ms,
        "gen_1_worker_frames_per_s": n / gen1_s,
        "gen_1_worker_cost_vs_render": (gen1_s / n) / (render_s / n),
        "gen_2_workers_frames_per_s": n / gen2_s,
        "gen_2_workers_frames_per_s_per_worker": n / gen2_s / 2,
        "speedup_2_workers": gen1_s / gen2_s,
        "speedup_2_workers_excl_startup": gen1_s / gen2_steady,
        "bit_identical_1_vs_2": same,
        "render_only_images_per_s": n_img / render_s,
        "depth_masks_pass_ms_per_frame": pass_s / n * 1e3,
        "depth_masks_png_ms_per_image": enc_s_per_image * 1e3,
        "masks_per_image": n_masks_per_image,
        "render_interleaved_images_per_s": n_img / render_il_s,
        "render_plus_depth_masks_pass_cost_vs_render": (render_il_s + pass_s) / render_il_s,
        "render_plus_depth_masks_encoded_cost_vs_render": (render_il_s + dm_s) / render_il_s,
        "images_per_s_per_worker_with_depth_masks": n_img / (render_il_s + dm_s),
        "export_bop_images_per_s_with_depth_masks": n_img / bop_s,
        "export_bop_images_per_s_images_only": n_img / bop0_s,
    }
    if args.json:
        emit_json(out)
    else:
        rows = [[k, v] for k, v in out.items() if k not in ("machine", "recipe")]
        print(table(["quantity", "value"], rows,
                    title=f"dataset generation, {n} frames x {n_cam} cameras "
                          f"({recipe.camera.resolution})"))
        print("machine:", json.dumps(out["machine"]))
        print("goal (issue 19): render + depth + masks <= 1.5x rendering alone: "
              f"{out['render_plus_depth_masks_encoded_cost_vs_render']:.2f}x "
              "(interleaved per instant)")
        print("note: shared 2-core machine, timings pessimistic")
    return 0


if __name__ == "__main__":
    sys.exit(main())
