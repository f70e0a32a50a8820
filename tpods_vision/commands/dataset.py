"""``tpods dataset``: generate, verify and inspect synthetic datasets.

    tpods dataset generate RECIPE --out DIR [--workers N] [--scheduler ADDRESS]
    tpods dataset verify DIR [--repair [--workers N]]
    tpods dataset info DIR [--sheet PNG] [--json]   (the dataset card: DIR/README.md)
    tpods dataset export-bop DIR --out BOP_DIR [--no-undistort] [--no-depth-masks]
                             [--untextured-models] [--depth-scale MM] [--gray]
    tpods dataset verify BOP_DIR          (a BOP export: hashes and BOP consistency)

The core never imports ``datasets`` at module level; this command does, when it runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from tpods_vision.config import number
from tpods_vision.io import check_output_dir, check_output_file
from tpods_vision.report import emit_json, table


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``dataset`` sub-actions."""
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    g = sub.add_parser("generate", help="generate (or resume) a dataset from a recipe")
    g.add_argument("recipe", help="recipe TOML (see configs/datasets/)")
    g.add_argument("--out", required=True, help="dataset directory (resumed if partial)")
    g.add_argument("--workers", type=number(int, 1, 1024), default=None,
                   help="local worker processes (default: CPUs available)")
    g.add_argument("--scheduler", default=None,
                   help="Dask scheduler address (tcp://host:8786); workers must see --out. "
                   "Dask sends pickles without TLS: use only a trusted cluster (README)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--json", action="store_true", help="print one JSON object")
    v = sub.add_parser("verify", help="re-hash every file against the manifest")
    v.add_argument("dir")
    v.add_argument("--repair", action="store_true",
                   help="regenerate exactly the shards with missing or corrupt files "
                   "(byte-identical to a clean run), then verify again")
    v.add_argument("--workers", type=number(int, 1, 1024), default=1,
                   help="local worker processes for --repair (default 1)")
    v.add_argument("--json", action="store_true")
    i = sub.add_parser("info", help="the dataset card: recipe, seeds, counts, statistics "
                       "(ranges, view angles, tag pixel sizes, visibility)")
    i.add_argument("dir")
    i.add_argument("--sheet", default=None,
                   help="also write a contact-sheet PNG there (the card's own is "
                   "DIR/contact_sheet.png)")
    i.add_argument("--samples", type=number(int, 1, 64), default=16,
                   help="frames on the --sheet contact sheet (1..64, default 16)")
    i.add_argument("--json", action="store_true")
    b = sub.add_parser("export-bop", help="export to the BOP 6D-pose layout")
    b.add_argument("dir")
    b.add_argument("--out", required=True)
    b.add_argument("--no-undistort", action="store_true",
                   help="copy the distorted images instead of remapping to the pinhole K "
                   "(needs --no-depth-masks: depth and masks are pinhole images)")
    b.add_argument("--no-depth-masks", action="store_true",
                   help="no depth/, mask/, mask_visib/, scene_gt_info.json, test targets")
    b.add_argument("--untextured-models", action="store_true",
                   help="plain cube models (24 discrete symmetries) instead of the tagged "
                   "cube (none)")
    b.add_argument("--depth-scale", type=number(float, 1e-6, 1e3), default=0.1,
                   help="mm per depth-image unit (default 0.1: up to 6.55 m)")
    b.add_argument("--gray", action="store_true",
                   help="grayscale datasets: single-channel images in gray/ (not rgb/)")
    b.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    """Dispatch to the sub-action; returns the exit code."""
    try:
        return {"generate": _generate, "verify": _verify, "info": _info,
                "export-bop": _bop}[args.action](args)
    except ValueError as e:
        from tpods_vision.config import ConfigError

        if isinstance(e, ConfigError):
            raise
        print(f"tpods dataset {args.action}: {e}", file=sys.stderr)
        return 2


def _generate(args: argparse.Namespace) -> int:
    from tpods_vision.datasets.generate import check_scheduler, default_workers, generate
    from tpods_vision.datasets.recipe import load_recipe

    recipe = load_recipe(args.recipe)
    if args.scheduler is not None:
        check_scheduler(args.scheduler)
    check_output_dir(args.out)
    workers = args.workers if args.workers is not None else default_workers()
    res = generate(recipe, args.out, workers=workers, scheduler=args.scheduler,
                   progress=not args.no_progress)
    fps = res.frames_generated / res.seconds if res.seconds > 0 else 0.0
    out = {"out": str(res.out), "shards": res.shards_total,
           "shards_already_done": res.shards_done_before,
           "shards_generated": res.shards_generated, "frames_generated": res.frames_generated,
           "images_generated": res.images_generated, "seconds": res.seconds,
           "frames_per_s": fps, "backend": "dask" if args.scheduler else f"local x{workers}"}
    if args.json:
        emit_json(out)
    else:
        print(table(["quantity", "value"], [[k, v] for k, v in out.items()],
                    title=f"dataset generated: {res.out}"))
    return 0


def _verify(args: argparse.Namespace) -> int:
    from tpods_vision.datasets.verify import verify

    repaired = None
    if args.repair:
        from tpods_vision.datasets.generate import repair

        res = repair(args.dir, workers=args.workers, progress=not args.json)
        repaired = {"bad_files": list(res.bad_files), "shards": list(res.shards_repaired),
                    "temporaries_removed": list(res.removed)}
    rep = verify(args.dir, progress=not args.json)
    out = {"dir": args.dir, "ok": rep.ok, "checked": rep.checked, "missing": list(rep.missing),
           "corrupt": list(rep.corrupt), "extra": list(rep.extra),
           "inconsistent": list(rep.inconsistent)}
    if repaired is not None:
        out["repaired"] = repaired
    if args.json:
        emit_json(out)
    else:
        rows = [["missing", p] for p in rep.missing] + [["corrupt", p] for p in rep.corrupt]
        rows += [["extra", p] for p in rep.extra]
        rows += [["inconsistent", p] for p in rep.inconsistent]
        if repaired is not None:
            rows = [["repaired shard", s] for s in repaired["shards"]] + rows
        print(table(["problem", "file"], rows or [["none", "-"]],
                    title=f"verify {args.dir}: {rep.checked} files checked, "
                          f"{'OK' if rep.ok else 'PROBLEMS'}"))
    return 0 if rep.ok else 1


def summarize(ds) -> dict:
    """Counts and ranges of a dataset (target ranges and bearings per camera, tags)."""
    dist, n_vis, n_tags, times = [], [], [], []
    for s in ds:
        n_vis.append(len(s.visible_tags))
        n_tags.append(len(s.tags))
        times.append(s.t)
        for k, T in s.T_c_b.items():
            if k != s.module:
                dist.append(float(np.linalg.norm(T[:3, 3])))
    m = ds.manifest
    n_vis_a = np.asarray(n_vis)
    return {
        "format_version": m["format_version"], "name": m.get("name"), "seed": m.get("seed"),
        "sequences": m["counts"]["sequences"], "frames": m["counts"]["frames"],
        "cameras": m["counts"]["cameras"], "images": m["counts"]["images"],
        "resolution": f"{ds.intrinsics(ds.cameras[0]).width}x"
                      f"{ds.intrinsics(ds.cameras[0]).height}",
        "sequence_duration_s": float(max(times)) if times else 0.0,
        "target_distance_min_m": float(min(dist)) if dist else None,
        "target_distance_max_m": float(max(dist)) if dist else None,
        "images_with_visible_tag": int((n_vis_a > 0).sum()),
        "visible_tags_per_image_mean": float(n_vis_a.mean()) if n_vis else 0.0,
        "visible_tags_total": int(n_vis_a.sum()),
        "projected_tags_total": int(sum(n_tags)),
    }


def _info(args: argparse.Namespace) -> int:
    """The dataset card (what ``generate`` writes as DIR/README.md) as a table / JSON."""
    from tpods_vision import datasets
    from tpods_vision.datasets.card import (
        DIST_FIELDS,
        STAT_DOC,
        card_rows,
        compute_card,
        contact_sheet_png,
    )
    from tpods_vision.io import write_bytes

    ds = datasets.open(args.dir)
    sheet = Path(args.sheet) if args.sheet else None
    if sheet is not None:
        check_output_file(sheet, what="--sheet")
    for s in ds:
        s.check_image()  # every image's header against its camera model (cheap)
    card = compute_card(ds.root, ds.manifest)
    info = summarize(ds)
    info["card"] = card.to_dict()
    own = Path(args.dir) / card.contact_sheet
    info["contact_sheet"] = str(own) if own.is_file() else None
    if sheet is not None:
        level = int(ds.manifest["recipe"]["dataset"].get("png_compression", 3))
        write_bytes(sheet, contact_sheet_png(ds.root, ds.manifest, level, args.samples))
        info["contact_sheet"] = str(sheet)
    if args.json:
        emit_json(info)
    else:
        rows = [r for r in card_rows(card) if r[0] != "statistics" and r[:2] != ["seeds", "rule"]]
        rows[-1] = ["files", "contact_sheet", info["contact_sheet"]]
        print(table(["section", "quantity", "value"], rows,
                    title=f"dataset {args.dir} (the card: {Path(args.dir) / 'README.md'})"))
        print(f"seeds: {card.seed_rule}")
        print()
        print(table(["statistic", *DIST_FIELDS, "meaning"],
                    [[k, *(getattr(d, f) for f in DIST_FIELDS), STAT_DOC[k]]
                     for k, d in card.statistics.items()]))
    return 0


def _bop(args: argparse.Namespace) -> int:
    from tpods_vision import datasets
    from tpods_vision.datasets.bop import export_bop

    ds = datasets.open(args.dir)
    check_output_dir(args.out)
    dm = not args.no_depth_masks
    counts = export_bop(ds, args.out, undistort=not args.no_undistort, depth=dm, masks=dm,
                        textured_models=not args.untextured_models,
                        depth_scale=args.depth_scale, gray=args.gray)
    out = {"out": args.out, **counts, "undistorted": not args.no_undistort,
           "depth_and_masks": dm, "textured_models": not args.untextured_models}
    if args.json:
        emit_json(out)
    else:
        print(table(["quantity", "value"], [[k, v] for k, v in out.items()],
                    title="BOP export"))
    return 0
