"""Export a dataset to the BOP layout (the 6D object pose benchmark, bop.felk.cvut.cz).

Written (the BOP toolkit's ``docs/bop_datasets_format.md``, scene-wise format)::

    OUT/camera.json                    fx, fy, cx, cy, width, height, depth_scale
    OUT/models/obj_XXXXXX.ply          the module cube in mm (+ obj_XXXXXX.png texture)
    OUT/models/models_info.json        diameter, min_x/y/z, size_x/y/z [, symmetries_discrete]
    OUT/test_targets_bop19.json        [{scene_id, im_id, obj_id, inst_count}]
    OUT/<split>/<scene_id:06d>/scene_camera.json   per image: cam_K, depth_scale,
                                                    cam_R_w2c, cam_t_w2c
    OUT/<split>/<scene_id:06d>/scene_gt.json       per image: [{obj_id, cam_R_m2c, cam_t_m2c}]
    OUT/<split>/<scene_id:06d>/scene_gt_info.json  per image, per gt: bbox_obj, bbox_visib,
                                                    px_count_all, px_count_valid,
                                                    px_count_visib, visib_fract
    OUT/<split>/<scene_id:06d>/rgb/<im_id:06d>.png
    OUT/<split>/<scene_id:06d>/depth/<im_id:06d>.png            uint16, x depth_scale = mm
    OUT/<split>/<scene_id:06d>/mask/<im_id:06d>_<gt_id:06d>.png        0 / 255
    OUT/<split>/<scene_id:06d>/mask_visib/<im_id:06d>_<gt_id:06d>.png  0 / 255
    OUT/tpods_bop.json                 written last: source dataset, options, every
                                       file's SHA-256 and size (``tpods dataset verify``)

Mapping: one BOP scene per sequence (scene_id = sequence); in it, image
``im_id = index_in_sequence * n_cameras + camera_position`` (cameras in manifest order),
so every camera of every instant is one BOP image with its own camera pose. Objects are
the modules, ``obj_id = module + 1`` (BOP ids start at 1); an image lists every module
except the one carrying the camera, in increasing obj_id (``gt_id`` is the position in
that list). Rotations are row-major 3x3, translations in mm (BOP units):
``cam_R_m2c, cam_t_m2c`` = T_c_b, ``cam_R_w2c, cam_t_w2c`` = inv(T_w_c). The model frame
is the module's body frame (cube centre; :mod:`tpods_vision.datasets.models`).

BOP's camera is a pinhole. By default (``undistort=True``) each image is remapped with
``cv2.undistort`` onto the pinhole camera with the same K, so BOP tools that project
with ``cam_K`` land on the image content; with ``undistort=False`` the images are copied
as they are (distorted), BOP projections are off by the lens distortion, and no depth
or masks are written (they are pinhole images). Grayscale images are written as
3-channel PNGs (``rgb/``), or with ``gray=True`` as single-channel PNGs in ``gray/``.

Depth and masks come from :class:`tpods_vision.rendering.passes.GeometryPass`: one
geometry-only pass per instant over every camera (the cube and table geometry of the
image pass, in the same process-wide GL context, at the cameras' true poses and the
modules' poses at the frame time), not a re-render of the images. Depth is the
camera-frame Z of the nearest surface (BOP's depth, not the ray length) in units of
``depth_scale`` mm (default 0.1 mm: 6.5535 m at most; farther surfaces and the
background beyond the table are 0 = no depth). ``mask/`` is the full silhouette of an
instance (others ignored), ``mask_visib/`` the pixels where it is the nearest surface.
``scene_gt_info.json`` follows ``bop_toolkit``'s ``calc_gt_info.py``: ``bbox_obj`` is
the box of the silhouette rendered over an image enlarged by W and H on each side (so
it may leave the image), ``bbox_visib`` that of ``mask_visib``, both (x, y, w, h) with
``w = x_max - x_min`` and ``h = y_max - y_min`` (``bop_toolkit_lib.misc.calc_2d_bbox``)
and [-1, -1, -1, -1] when nothing is visible; ``px_count_valid`` counts silhouette
pixels with a non-zero depth; ``visib_fract = px_count_visib / px_count_all`` (0 when
the silhouette is empty). ``test_targets_bop19.json`` lists, per image and object, the
instances with ``visib_fract >= 0.1`` (BOP 2019's rule).

Domain-randomised datasets (``random/seq_NNNNNN.parquet``): each image is undistorted
with, and its ``cam_K`` and depth / masks use, that camera's drawn lens; a randomised
tag size has no textured BOP model (one mesh and texture per obj_id): the export then
needs ``textured_models=False``; distractor objects are re-drawn from the recipe with
the generator's seeded draw and are in the depth and hide the modules in
``mask_visib/`` (they are not BOP objects); the texture's albedo is the nominal one (the drawn
albedo and lighting are in the records, not in the model).

Does not map (left out): lens distortion coefficients (the images are undistorted);
the AprilTag ids, corners and visibility flags; time stamps and module velocities
(depth and masks are at the frame time, the images average the exposure); the
sequence/frame/camera names (recoverable from scene_id and im_id as above). The model
texture carries the nominal body albedo (no lighting).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from tpods_vision.datasets.format import canonical_json, encode_png, sha256_bytes
from tpods_vision.datasets.loader import Dataset

from tpods_vision.geometry import invert
from tpods_vision.io import atomic_path, write_bytes
from tpods_vision.vision.camera import CameraIntrinsics

#: name of the export's own manifest (written last)
BOP_MANIFEST = "tpods_bop.json"
#: visib_fract threshold of BOP 2019's test targets
TARGET_MIN_VISIB = 0.1


def _rt_mm(T: np.ndarray) -> tuple[list[float], list[float]]:
    T = np.asarray(T, dtype=np.float64)
    return T[:3, :3].reshape(-1).tolist(), (T[:3, 3] * 1000.0).tolist()


def bop_image_id(index: int, camera_position: int, n_cameras: int) -> int:
    """BOP im_id of camera ``camera_position`` at index ``index`` within a sequence."""
    return index * n_cameras + camera_position


def encode_png16(image: np.ndarray, compression: int) -> bytes:
    """PNG bytes of a uint16 (H, W) image (BOP depth), deterministic as encode_png."""
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise ValueError(f"depth image must be uint16 (H, W), got {img.dtype} {img.shape}")
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise ValueError("PNG encoding of a depth image failed")
    return buf.tobytes()


_EMPTY_MASKS: dict[tuple, bytes] = {}


def encode_mask(mask: np.ndarray, compression: int) -> bytes:
    """PNG bytes of a boolean mask (0 / 255, uint8); an empty mask's bytes are encoded
    once per size and level (most instances are out of view of most cameras)."""
    if not mask.any():
        key = (mask.shape, int(compression))
        if key not in _EMPTY_MASKS:
            _EMPTY_MASKS[key] = encode_png(np.zeros(mask.shape, np.uint8), compression)
        return _EMPTY_MASKS[key]
    return encode_png(mask.astype(np.uint8) * 255, compression)


def depth_to_png_units(depth_m: np.ndarray, depth_scale_mm: float) -> np.ndarray:
    """Depth [m] -> uint16 BOP depth (mm / depth_scale, rounded); 0 (no depth) where the
    depth is 0, not finite, or beyond 65535 units."""
    d = np.asarray(depth_m, dtype=np.float64) * 1000.0 / depth_scale_mm
    ok = np.isfinite(d) & (d > 0) & (d <= 65535.0)
    return np.where(ok, np.rint(np.where(ok, d, 0.0)), 0).astype(np.uint16)


def _bbox(mask: np.ndarray) -> list[int]:
    """BOP box [x, y, x_max - x_min, y_max - y_min] of a mask, [-1] * 4 when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def _randomised_lenses(ds: Dataset) -> dict[tuple[int, int, str], CameraIntrinsics]:
    """(sequence, index, camera) -> the camera's true intrinsics in a lens-randomised
    dataset (``random/seq_NNNNNN.parquet``, :mod:`tpods_vision.datasets.randomise`);
    empty when the dataset has no randomisation records."""
    from tpods_vision.datasets.manifest import safe_path

    files = ds.manifest.get("files", {})
    out: dict[tuple[int, int, str], CameraIntrinsics] = {}
    for seq in ds.sequences:
        rel = f"random/seq_{seq:06d}.parquet"
        if rel not in files:
            continue
        from tpods_vision.datasets.randomise import read_records

        for r in read_records(safe_path(ds.root, rel)):
            out[(int(r["sequence"]), int(r["index"]), r["camera"])] = CameraIntrinsics(
                width=int(r["width"]), height=int(r["height"]), fx=float(r["fx"]),
                fy=float(r["fy"]), cx=float(r["cx"]), cy=float(r["cy"]),
                dist=tuple(float(v) for v in r["dist"]))
    return out


def _tag_edges(ds: Dataset) -> set[float]:
    """Printed tag edges [m] of a tag-randomised dataset (its records), else empty."""
    from tpods_vision.datasets.manifest import safe_path

    edges: set[float] = set()
    for seq in ds.sequences:
        rel = f"random/seq_{seq:06d}.parquet"
        if rel in ds.manifest.get("files", {}):
            from tpods_vision.datasets.randomise import read_records

            rows = read_records(safe_path(ds.root, rel))
            if any("tag" in r["randomised"] for r in rows):
                edges |= {round(float(r["tag_edge_m"]), 9) for r in rows}
    return edges


def _distractors(ds: Dataset) -> dict[int, tuple]:
    """sequence -> its distractor objects (``rendering.scene.Distractor``) in a dataset
    whose recipe randomises them: re-drawn from the recipe with the generator's own
    seeded draw (``datasets.randomise.draw_distractors``, the sequence's
    ``(seq, RAND_KEY, "distractors")`` stream and recorded tag edge), so the same
    objects the images show; empty otherwise."""
    rec = (ds.manifest.get("recipe") or {}).get("randomise") or {}
    if not (rec.get("distractors") or {}).get("enabled"):
        return {}
    from tpods_vision.datasets import randomise as rz
    from tpods_vision.datasets.manifest import safe_path
    from tpods_vision.datasets.plan import plan_sequence
    from tpods_vision.datasets.recipe import recipe_from_dict

    recipe = recipe_from_dict(ds.manifest["recipe"], source="manifest.json recipe")
    out = {}
    for seq in ds.sequences:
        rows = rz.read_records(safe_path(ds.root, f"random/seq_{seq:06d}.parquet"))
        plan = plan_sequence(recipe, seq)
        out[seq] = rz.draw_distractors(recipe, plan, float(rows[0]["tag_edge_m"]),
                                       rz._rng(recipe.dataset.seed, seq, "distractors"))
    return out


def _recipe_value(manifest: dict, section: str, key: str, default):
    v = (manifest.get("recipe") or {}).get(section, {}).get(key, default)
    return default if v is None else v


def export_bop(ds: Dataset, out: str | Path, split: str = "train_pbr",
               undistort: bool = True, png_compression: int = 3, depth: bool = True,
               masks: bool = True, textured_models: bool = True,
               depth_scale: float = 0.1, gray: bool = False) -> dict[str, int]:
    """Write ``ds`` in BOP layout under ``out``; return counts (scenes, images, annotations).

    Every file is written atomically (a temporary name renamed; the JSON files and
    ``tpods_bop.json``, written last, are fsynced, the images not, for speed: a power
    cut can tear an image, and ``tpods dataset verify`` then finds it). ``camera.json`` holds
    the first camera's intrinsics (BOP's per-dataset default); each image's own
    ``cam_K`` is exact.

    Parameters
    ----------
    depth, masks : bool
        Write ``depth/`` and ``mask/``, ``mask_visib/``, ``scene_gt_info.json`` and
        ``test_targets_bop19.json`` (both need ``undistort``; masks need the pass too).
    textured_models : bool
        Models with the tag texture (no symmetries) or the plain cube (24 symmetries).
    depth_scale : float
        mm per depth unit.
    gray : bool
        Grayscale datasets: single-channel PNGs in ``gray/`` (BOP's folder for gray
        images) instead of 3-channel copies in ``rgb/``; refused for colour datasets.

    Raises
    ------
    ValueError
        ``depth`` or ``masks`` without ``undistort``; a non-positive or non-finite
        ``depth_scale``; an image that does not match its camera (from the loader).
    """
    from tpods_vision.datasets.models import ModelTag, write_models

    if not (isinstance(depth_scale, (int, float)) and np.isfinite(depth_scale)
            and depth_scale > 0):
        raise ValueError(f"export_bop: depth_scale must be a finite number > 0 (mm per "
                         f"unit), got {depth_scale!r}")
    if (depth or masks) and not undistort:
        raise ValueError("export_bop: depth and masks are pinhole images; they need the "
                         "images undistorted (drop --no-undistort, or add --no-depth-masks)")
    out = Path(out)
    lenses = _randomised_lenses(ds)
    distractors = _distractors(ds) if (depth or masks) else {}
    nominal_edges = {round(float(t["edge_m"]), 9) for v in ds.manifest["tags"].values()
                     for t in v}
    if textured_models and not _tag_edges(ds) <= nominal_edges:
        raise ValueError("export_bop: the dataset randomises the tag size per sequence, "
                         "but a BOP model is one fixed mesh and texture per obj_id; export "
                         "with --untextured-models (textured_models=False)")
    files: dict[str, dict] = {}

    def put(rel: str, data: bytes) -> None:
        if rel.endswith(".png"):       # images: atomic rename, no fsync (as generate's)
            with atomic_path(out / rel) as tmp:
                tmp.write_bytes(data)
        else:
            write_bytes(out / rel, data)
        files[rel] = {"bytes": len(data), "sha256": sha256_bytes(data)}

    man = ds.manifest
    cams = list(man["cameras"])
    edge = float(man["module_edge_m"])
    K0 = ds.intrinsics(cams[0])
    put("camera.json", canonical_json(
        {"cx": K0.cx, "cy": K0.cy, "fx": K0.fx, "fy": K0.fy, "width": K0.width,
         "height": K0.height, "depth_scale": float(depth_scale)}))
    # models (written through write_models, then hashed)
    from tpods_vision.rendering.scene import SceneConfig, TableConfig

    tags = {int(k): [ModelTag(int(t["id"]), float(t["edge_m"]), np.asarray(t["T_b_t"]))
                     for t in v] for k, v in man["tags"].items()}
    albedo = float(_recipe_value(man, "scene", "body_albedo", SceneConfig().body_albedo))
    write_models(out / "models", edge, tags, textured=textured_models, body_albedo=albedo)
    for p in sorted((out / "models").iterdir()):
        if p.is_file() and not p.name.startswith("."):
            files[f"models/{p.name}"] = {"bytes": p.stat().st_size,
                                         "sha256": sha256_bytes(p.read_bytes())}
    gpass = None
    if depth or masks:
        from tpods_vision.rendering.passes import GeometryPass
        from tpods_vision.rendering.renderer import RenderConfig

        rc = RenderConfig()
        table = float(_recipe_value(man, "scene", "table_size_m", TableConfig().size_m))
        gpass = GeometryPass(edge, table, K0.width, K0.height, rc.near_m, rc.far_m)
    n_img = n_ann = 0
    targets: list[dict] = []
    try:
        for seq in ds.sequences:
            view = ds.select(sequence=seq)
            scene_cam: dict[str, dict] = {}
            scene_gt: dict[str, list] = {}
            scene_info: dict[str, list] = {}
            rel = f"{split}/{seq:06d}"
            by_index: dict[int, list] = {}
            for s in view:
                by_index.setdefault(s.index, []).append(s)
            for index in sorted(by_index):
                group = by_index[index]
                images = []
                intr = [lenses.get((s.sequence, s.index, s.camera), s.intrinsics)
                        for s in group]
                for s, ci in zip(group, intr, strict=True):
                    img = s.image
                    if undistort:
                        img = cv2.undistort(img, ci.K, ci.D)
                    if gray and img.ndim == 3:
                        raise ValueError("export_bop: --gray needs a grayscale dataset, "
                                         f"{s.image_path.name} of {s.camera} is colour")
                    if img.ndim == 2 and not gray:
                        img = np.repeat(img[:, :, None], 3, axis=2)
                    images.append(img)
                frames = None
                if gpass is not None:
                    from tpods_vision.rendering.passes import PassCamera

                    mods = sorted(group[0].T_w_b)
                    T_w_b = np.array([group[0].T_w_b[m] for m in mods])
                    if mods != list(range(len(mods))):
                        raise ValueError(f"sequence {seq}: module indices {mods} are not "
                                         "0..M-1")
                    pcs = [PassCamera(ci.K, s.T_w_c, s.module,
                                      tuple(m for m in mods if m != s.module))
                           for s, ci in zip(group, intr, strict=True)]
                    frames = gpass.render(pcs, T_w_b, silhouettes=masks,
                                          occluders=distractors.get(seq, ()))
                for j, (s, img) in enumerate(zip(group, images, strict=True)):
                    im_id = bop_image_id(s.index, cams.index(s.camera), len(cams))
                    put(f"{rel}/{'gray' if gray else 'rgb'}/{im_id:06d}.png",
                        encode_png(img, png_compression))
                    R_w2c, t_w2c = _rt_mm(invert(s.T_w_c))
                    scene_cam[str(im_id)] = {"cam_K": intr[j].K.reshape(-1).tolist(),
                                             "depth_scale": float(depth_scale),
                                             "cam_R_w2c": R_w2c, "cam_t_w2c": t_w2c}
                    objs = [k for k in sorted(s.T_c_b) if k != s.module]
                    gts = []
                    for k in objs:
                        R, t = _rt_mm(s.T_c_b[k])
                        gts.append({"cam_R_m2c": R, "cam_t_m2c": t, "obj_id": k + 1})
                    scene_gt[str(im_id)] = gts
                    n_img += 1
                    n_ann += len(gts)
                    if frames is None:
                        continue
                    fr = frames[j]
                    d16 = depth_to_png_units(fr.depth_m, depth_scale)
                    if depth:
                        put(f"{rel}/depth/{im_id:06d}.png", encode_png16(d16, png_compression))
                    if not masks:
                        continue
                    infos = []
                    counts: dict[int, int] = {}
                    for gt_id, k in enumerate(objs):
                        sil = fr.silhouettes[k]
                        vis = fr.visible(k)
                        for sub, m in (("mask", sil), ("mask_visib", vis)):
                            put(f"{rel}/{sub}/{im_id:06d}_{gt_id:06d}.png",
                                encode_mask(m, png_compression))
                        n_all, n_vis = int(sil.sum()), int(vis.sum())
                        box = fr.boxes_obj[k]
                        fract = n_vis / n_all if n_all > 0 else 0.0
                        infos.append({
                            "bbox_obj": list(box) if (box is not None and n_vis > 0)
                            else [-1, -1, -1, -1],
                            "bbox_visib": _bbox(vis),
                            "px_count_all": n_all,
                            "px_count_valid": int(np.count_nonzero(d16[sil])),
                            "px_count_visib": n_vis,
                            "visib_fract": float(fract)})
                        if fract >= TARGET_MIN_VISIB:
                            counts[k + 1] = counts.get(k + 1, 0) + 1
                    scene_info[str(im_id)] = infos
                    targets += [{"im_id": im_id, "inst_count": c, "obj_id": o,
                                 "scene_id": int(seq)} for o, c in sorted(counts.items())]
            order = sorted(scene_cam, key=int)
            for name, d in (("scene_camera", scene_cam), ("scene_gt", scene_gt),
                            ("scene_gt_info", scene_info)):
                if name == "scene_gt_info" and not masks:
                    continue
                put(f"{rel}/{name}.json",
                    (json.dumps({k: d[k] for k in order}, indent=2) + "\n").encode())
    finally:
        if gpass is not None:
            gpass.release()
    if masks:
        targets.sort(key=lambda t: (t["scene_id"], t["im_id"], t["obj_id"]))
        put("test_targets_bop19.json", (json.dumps(targets, indent=1) + "\n").encode())
    counts_out = {"scenes": len(ds.sequences), "images": n_img, "annotations": n_ann}
    write_bytes(out / BOP_MANIFEST, canonical_json({
        "format": "tpods-vision BOP export", "version": 1, "split": split,
        "source": {"name": man.get("name"), "seed": man.get("seed"),
                   "format_version": man.get("format_version")},
        "options": {"undistort": bool(undistort), "depth": bool(depth), "masks": bool(masks),
                    "textured_models": bool(textured_models), "gray": bool(gray),
                    "depth_scale": float(depth_scale)},
        "counts": counts_out, "files": files}))
    return counts_out
