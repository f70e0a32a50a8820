"""The dataset card: ``README.md`` and ``contact_sheet.png`` in every dataset folder.

``tpods dataset generate`` writes both after the last shard and lists them in the
manifest (so ``verify`` hashes them and ``verify --repair`` rewrites them);
``tpods dataset info DIR`` computes the same :class:`DatasetCard` from the dataset and
prints it as a table (``--json``: :meth:`DatasetCard.to_dict`).

What the card holds (everything is computed from the manifest and the ground-truth
tables, never from the recipe's intended ranges):

- the recipe, as TOML that ``tpods dataset generate`` reads back (same recipe),
- the seeds: the root seed and how each sequence's stream is spawned from it,
- the counts (sequences, frames, cameras, images, files),
- distributions (n, min, 5 %, median, 95 %, max, mean) of
  ``range_m``: centre-to-centre distance from module 0 (the observer) to each other
  module, one value per frame and target (|t| of T_o_t);
  ``camera_to_target_m``: distance from a camera to the centre of each module other
  than its own, one per image and module (|t| of T_c_b);
  ``view_angle_deg``: for every visible tag, the angle between the tag's outward normal
  and the line from the tag centre to the camera (0 = seen head-on);
  ``off_axis_deg``: for every visible tag, the angle between the camera's optical axis
  and the line to the tag centre;
  ``tag_edge_px``: for every visible tag, the mean length of the four sides of its
  (distorted) corner quadrilateral [px];
  ``visible_tags_per_image``;
- visibility counts: tags projected in front of the cameras, and of those the ones
  inside the image, facing the camera, occluded, visible (all three), the visible
  fraction, and the images / frames with at least one visible tag,
- the contact sheet: a PNG grid of thumbnails of up to 16 frames spread evenly over
  the dataset (per frame the image with the most visible tags), with the ground-truth
  tag outlines drawn (green: visible, corner 0 marked; red: facing the camera but
  occluded or not wholly inside the image; back-facing tags are not drawn).

Everything is deterministic (sorted JSON, fixed PNG encoder, OpenCV's Hershey fonts),
so the card, like the rest of the folder, is bit-identical for any worker count.

The README starts with YAML front matter in the Hugging Face dataset-card layout: its
``configs`` entry points at ``truth/*.parquet``, so
``datasets.load_dataset("DIR", split="train")`` (Hugging Face ``datasets``) loads the
ground truth of a dataset folder (see ``datasets/hf.py``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from tpods_vision.datasets.format import (
    FORMAT_VERSION,
    DatasetError,
    canonical_json,
    decode_png,
    encode_png,
    read_truth,
    sha256_bytes,
)
from tpods_vision.datasets.manifest import safe_path

CARD = "README.md"
SHEET = "contact_sheet.png"
SHEET_SAMPLES = 16
THUMB_W = 320              # thumbnail width: wider images shrunk (INTER_AREA), narrower
                           # ones enlarged by an integer factor (nearest) [px]
_LABEL_H = 14              # label strip under each thumbnail [px]
_GAP = 2                   # gap between thumbnails [px]
_GREEN, _RED, _YELLOW = (0, 255, 0), (255, 0, 0), (255, 255, 0)   # RGB


@dataclass(frozen=True)
class Distribution:
    """Summary of a sample of values (``None`` everywhere when ``n == 0``).

    Quantiles are numpy's default (linear interpolation between order statistics).
    """

    n: int
    min: float | None
    p5: float | None
    median: float | None
    p95: float | None
    max: float | None
    mean: float | None

    @classmethod
    def of(cls, values: Any) -> Distribution:
        """Summarise ``values`` (any array-like of finite floats)."""
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.size == 0:
            return cls(0, None, None, None, None, None, None)
        if not np.all(np.isfinite(v)):
            raise DatasetError("dataset card: non-finite value in the ground truth")
        q = np.quantile(v, [0.0, 0.05, 0.5, 0.95, 1.0])
        return cls(int(v.size), *(float(x) for x in q[:2]), float(q[2]), float(q[3]),
                   float(q[4]), float(v.mean()))


DIST_FIELDS = ("n", "min", "p5", "median", "p95", "max", "mean")


@dataclass(frozen=True)
class Visibility:
    """Tag visibility counts over all images (see the module docstring)."""

    projected: int
    in_image: int
    facing: int
    occluded: int
    visible: int
    visible_fraction: float | None
    images: int
    images_with_visible_tag: int
    frames: int
    frames_with_visible_tag: int


@dataclass(frozen=True)
class DatasetCard:
    """Everything the dataset card says (``README.md``, ``tpods dataset info``)."""

    name: str
    format_version: int
    generator: dict[str, str]
    seed: int
    seed_rule: str
    counts: dict[str, int]
    resolution: str
    color: str
    recipe: dict[str, Any]
    statistics: dict[str, Distribution]
    visibility: Visibility
    contact_sheet: str

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (what ``tpods dataset info --json`` prints under ``card``)."""
        return json.loads(json.dumps(asdict(self)))


STAT_DOC = {
    "range_m": "module 0 to each other module, centre to centre [m] (per frame, target)",
    "camera_to_target_m": "camera to the centre of each other module [m] (per image, module)",
    "view_angle_deg": "visible tags: tag normal vs line of sight, 0 = head-on [deg]",
    "off_axis_deg": "visible tags: optical axis vs line to the tag centre [deg]",
    "tag_edge_px": "visible tags: mean side of the corner quadrilateral [px]",
    "visible_tags_per_image": "visible tags in one image",
}


# --------------------------------------------------------------------------- statistics

def _mats(arr: pa.Array) -> np.ndarray:
    """fixed_size_list<float64>[16] -> (N, 4, 4) float64 (row-major)."""
    vals = arr.flatten() if isinstance(arr, pa.FixedSizeListArray) else pc.list_flatten(arr)
    return np.asarray(vals.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(-1, 4, 4)


def _tag_poses(manifest: dict[str, Any]) -> dict[tuple[int, int], np.ndarray]:
    """(module, tag id) -> T_b_t from the manifest's ``tags``."""
    out = {}
    for mod, tags in manifest["tags"].items():
        for t in tags:
            out[(int(mod), int(t["id"]))] = np.asarray(t["T_b_t"], dtype=np.float64)
    return out


def quad_edge_px(corners: np.ndarray) -> np.ndarray:
    """Mean side length [px] of each quadrilateral in ``corners`` (N, 4, 2)."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    return np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2).mean(axis=1)


def view_angles_deg(T_c_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(view angle, off-axis angle) [deg] of tags at poses ``T_c_t`` (N, 4, 4).

    View angle: between the tag's +z (outward normal) and the line from the tag centre
    to the camera centre; off-axis: between the camera's +z (optical axis) and the line
    from the camera centre to the tag centre.
    """
    T = np.asarray(T_c_t, dtype=np.float64).reshape(-1, 4, 4)
    p = T[:, :3, 3]
    d = np.linalg.norm(p, axis=1)
    n = T[:, :3, 2]
    cos_view = np.clip(np.einsum("ij,ij->i", n, -p) / d, -1.0, 1.0)
    cos_axis = np.clip(p[:, 2] / d, -1.0, 1.0)
    return np.degrees(np.arccos(cos_view)), np.degrees(np.arccos(cos_axis))


def _table_stats(table: pa.Table, n_modules: int,
                 tag_poses: dict[tuple[int, int], np.ndarray]) -> dict[str, np.ndarray]:
    """Per-quantity raw values of one ground-truth table."""
    n = table.num_rows
    cam_mod = np.asarray(table.column("module").to_numpy(), dtype=np.int64)
    face = np.asarray(table.column("face").to_pylist(), dtype=object)
    frame = np.asarray(table.column("frame").to_numpy(), dtype=np.int64)
    mods = table.column("modules").combine_chunks()
    flat = pc.list_flatten(mods)
    mod_id = np.asarray(flat.field("module").to_numpy(), dtype=np.int64)
    if len(mod_id) != n * n_modules or np.any(mod_id.reshape(n, n_modules)
                                              != np.arange(n_modules)):
        raise DatasetError("dataset card: every ground-truth row must list modules "
                           f"0..{n_modules - 1} in order")
    T_c_b = _mats(flat.field("T_c_b")).reshape(n, n_modules, 4, 4)
    T_o_t = _mats(flat.field("T_o_t")).reshape(n, n_modules, 4, 4)
    other = np.arange(n_modules)[None, :] != cam_mod[:, None]
    cam_dist = np.linalg.norm(T_c_b[:, :, :3, 3], axis=2)[other]
    # module 0's first camera row of each frame carries T_o_t of every target once
    first = (cam_mod == 0) & (face == face[cam_mod == 0][0]) if np.any(cam_mod == 0) else \
        np.zeros(n, bool)
    rng = np.linalg.norm(T_o_t[first][:, 1:, :3, 3], axis=2).reshape(-1)

    tags = table.column("tags").combine_chunks()
    parent = np.asarray(pc.list_parent_indices(tags).to_numpy(), dtype=np.int64)
    tf = pc.list_flatten(tags)
    vis = np.asarray(tf.field("visible").to_numpy(zero_copy_only=False), dtype=bool)
    out = {
        "in_image": np.asarray(tf.field("in_image").to_numpy(zero_copy_only=False), bool),
        "facing": np.asarray(tf.field("facing").to_numpy(zero_copy_only=False), bool),
        "occluded": np.asarray(tf.field("occluded").to_numpy(zero_copy_only=False), bool),
        "visible": vis,
    }
    vis_per_row = np.bincount(parent[vis], minlength=n)
    t_mod = np.asarray(tf.field("module").to_numpy(), dtype=np.int64)
    t_id = np.asarray(tf.field("id").to_numpy(), dtype=np.int64)
    corners = np.asarray(tf.field("corners_px").flatten().to_numpy(), np.float64).reshape(-1, 4, 2)
    iv = np.flatnonzero(vis)
    try:
        T_b_t = np.stack([tag_poses[(int(t_mod[i]), int(t_id[i]))] for i in iv]) if iv.size \
            else np.zeros((0, 4, 4))
    except KeyError as e:
        raise DatasetError(f"dataset card: tag {e.args[0]} (module, id) is not in the "
                           "manifest's tags") from None
    T_c_t = T_c_b[parent[iv], t_mod[iv]] @ T_b_t
    view, axis = view_angles_deg(T_c_t)
    out.update({"range_m": rng, "camera_to_target_m": cam_dist, "view_angle_deg": view,
                "off_axis_deg": axis, "tag_edge_px": quad_edge_px(corners[iv]),
                "visible_tags_per_image": vis_per_row.astype(np.float64),
                "frame": frame, "frame_has_visible": frame[vis_per_row > 0]})
    return out


def compute_card(root: str | Path, manifest: dict[str, Any]) -> DatasetCard:
    """The card of the dataset at ``root`` described by ``manifest`` (read or in memory)."""
    root = Path(root)
    # the manifest's on-disk form (keys sorted at every level): a card computed during
    # generate (manifest in memory) and by `info` (manifest read back) are the same
    manifest = json.loads(canonical_json(manifest))
    recipe = manifest["recipe"]
    n_modules = int(recipe["scene"]["modules"])
    poses = _tag_poses(manifest)
    parts = [_table_stats(read_truth(safe_path(root, rel, "truth table")), n_modules, poses)
             for rel in manifest["truth"]]

    def cat(key: str) -> np.ndarray:
        return np.concatenate([p[key] for p in parts]) if parts else np.zeros(0)

    stats = {k: Distribution.of(cat(k)) for k in STAT_DOC}
    proj = cat("visible").size
    n_vis = int(cat("visible").sum())
    frames = np.unique(cat("frame"))
    vis = Visibility(projected=int(proj), in_image=int(cat("in_image").sum()),
                     facing=int(cat("facing").sum()), occluded=int(cat("occluded").sum()),
                     visible=n_vis, visible_fraction=(n_vis / proj) if proj else None,
                     images=int(cat("frame").size),
                     images_with_visible_tag=int((cat("visible_tags_per_image") > 0).sum()),
                     frames=int(frames.size),
                     frames_with_visible_tag=int(np.unique(cat("frame_has_visible")).size))
    cam0 = next(iter(manifest["cameras"].values()))["intrinsics"]
    seed = int(manifest["seed"])
    counts = {k: int(v) for k, v in manifest["counts"].items()}
    return DatasetCard(
        name=str(manifest.get("name")), format_version=int(manifest["format_version"]),
        generator=dict(manifest.get("generator", {})), seed=seed,
        seed_rule=f"sequence k draws from numpy.random.SeedSequence({seed}, spawn_key=(k,)) "
                  "(child 0: poses, velocities, camera and light; child 1 + i: the "
                  "renderer's noise at index i)",
        counts=counts, resolution=f"{cam0['width']}x{cam0['height']}",
        color=str(recipe.get("camera", {}).get("color", "gray")), recipe=recipe,
        statistics=stats, visibility=vis, contact_sheet=SHEET)


# --------------------------------------------------------------------------- contact sheet

def _sheet_rows(root: Path, manifest: dict[str, Any],
                samples: int) -> list[tuple[int, str, str, list]]:
    """(frame, camera, image path, tags) of the sheet's images: ``samples`` frames spread
    evenly, per frame the camera with the most visible tags (first in manifest order on a
    tie)."""
    order = {c: i for i, c in enumerate(manifest["cameras"])}
    frame_l, nvis_l, cam_l, where = [], [], [], []
    tables = []
    for k, rel in enumerate(manifest["truth"]):
        t = read_truth(safe_path(root, rel, "truth table")).select(
            ["frame", "camera", "image", "tags"])
        tables.append(t)
        tags = t.column("tags").combine_chunks()
        vis = np.asarray(pc.list_flatten(tags).field("visible").to_numpy(zero_copy_only=False),
                         dtype=bool)
        parent = np.asarray(pc.list_parent_indices(tags).to_numpy(), dtype=np.int64)
        frame_l.append(np.asarray(t.column("frame").to_numpy(), dtype=np.int64))
        nvis_l.append(np.bincount(parent[vis], minlength=t.num_rows))
        cam_l.append(np.asarray([order[c] for c in t.column("camera").to_pylist()], np.int64))
        where += [(k, r) for r in range(t.num_rows)]
    if not where:
        return []
    frame, nvis, cam = (np.concatenate(x) for x in (frame_l, nvis_l, cam_l))
    rank = np.lexsort((cam, -nvis, frame))          # per frame: most visible, then camera
    first = rank[np.r_[True, frame[rank][1:] != frame[rank][:-1]]]
    k = min(samples, first.size)
    pick = first[np.unique(np.round(np.linspace(0, first.size - 1, k)).astype(int))]
    out = []
    for i in pick:
        tk, r = where[int(i)]
        row = tables[tk].slice(r, 1).to_pylist()[0]
        out.append((int(row["frame"]), row["camera"], row["image"], row["tags"]))
    return out


def _pts(corners: list[float], s: float) -> np.ndarray:
    """Corners in thumbnail pixels (pixel centres at integers on both scales), fixed point
    with 4 fractional bits for ``cv2.polylines(shift=4)``."""
    c = (np.asarray(corners, dtype=np.float64).reshape(4, 2) + 0.5) * s - 0.5
    return np.round(c * 16.0).astype(np.int32).reshape(-1, 1, 2)


def contact_sheet_png(root: str | Path, manifest: dict[str, Any], compression: int = 3,
                      samples: int = SHEET_SAMPLES) -> bytes:
    """PNG bytes of the contact sheet (RGB; see the module docstring), deterministic:
    ``samples`` frames at most, spread evenly over the dataset."""
    root = Path(root)
    thumbs = []
    for frame, cam, rel, tags in _sheet_rows(root, manifest, samples):
        img = decode_png(safe_path(root, rel, "image").read_bytes(), rel)
        rgb = img if img.ndim == 3 else np.repeat(img[:, :, None], 3, axis=2)
        h, w = rgb.shape[:2]
        s = THUMB_W / w if w > THUMB_W else float(max(1, THUMB_W // w))
        if s != 1.0:
            rgb = cv2.resize(rgb, (round(w * s), round(h * s)),
                             interpolation=cv2.INTER_AREA if s < 1.0 else cv2.INTER_NEAREST)
        rgb = np.ascontiguousarray(rgb)
        for g in tags:
            p = _pts(g["corners_px"], s)
            if g["visible"]:
                cv2.polylines(rgb, [p], True, _GREEN, 1, cv2.LINE_AA, shift=4)
                cv2.circle(rgb, tuple(int(x) for x in p[0, 0]), 2 * 16, _YELLOW, 1,
                           cv2.LINE_AA, shift=4)
            elif g["facing"]:  # facing but occluded or outside the image (back faces: none)
                cv2.polylines(rgb, [p], True, _RED, 1, cv2.LINE_AA, shift=4)
        label = np.zeros((_LABEL_H, rgb.shape[1], 3), np.uint8)
        cv2.putText(label, f"f{frame} {cam}", (2, _LABEL_H - 4), cv2.FONT_HERSHEY_PLAIN, 0.8,
                    (255, 255, 255), 1, cv2.LINE_8)
        thumbs.append(np.vstack([rgb, label]))
    if not thumbs:
        return encode_png(np.zeros((1, 1), np.uint8), compression)
    th, tw = max(t.shape[0] for t in thumbs), max(t.shape[1] for t in thumbs)
    cols = min(4, len(thumbs))
    rows = (len(thumbs) + cols - 1) // cols
    sheet = np.full((rows * (th + _GAP) + _GAP, cols * (tw + _GAP) + _GAP, 3), 64, np.uint8)
    for i, t in enumerate(thumbs):
        r, c = divmod(i, cols)
        y, x = _GAP + r * (th + _GAP), _GAP + c * (tw + _GAP)
        sheet[y:y + t.shape[0], x:x + t.shape[1]] = t
    return encode_png(sheet, compression)


# --------------------------------------------------------------------------- README

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()
                               if x is not None) + "}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def recipe_toml(recipe: dict[str, Any]) -> str:
    """The recipe as TOML that ``load_recipe`` reads back to the same recipe.

    ``None`` values are left out (TOML has no null; a missing key takes its default,
    which is ``None`` for every optional key). Nested tables become ``[a.b]`` headers.
    """
    lines: list[str] = []

    def emit(prefix: str, table: dict[str, Any]) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in table.items() if isinstance(v, dict)}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            if v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
        if prefix:
            lines.append("")
        for k, v in subs.items():
            emit(f"{prefix}.{k}" if prefix else k, v)

    emit("", recipe)
    return "\n".join(lines).rstrip() + "\n"


def _md_table(headers: list[str], rows: list[list[Any]]) -> str:
    from tpods_vision.report import fmt

    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def card_rows(card: DatasetCard) -> list[list[Any]]:
    """The card as (section, quantity, value) rows: ``tpods dataset info``'s table."""
    rows: list[list[Any]] = [["dataset", "name", card.name],
                             ["dataset", "format_version", card.format_version],
                             ["dataset", "resolution", card.resolution],
                             ["dataset", "color", card.color],
                             ["seeds", "seed", card.seed], ["seeds", "rule", card.seed_rule]]
    rows += [["counts", k, v] for k, v in card.counts.items()]
    for k, d in card.statistics.items():
        rows.append(["statistics", k, ", ".join(
            f"{f}={_fmt(getattr(d, f))}" for f in DIST_FIELDS)])
    rows += [["visibility", k, v] for k, v in asdict(card.visibility).items()]
    rows += [["generator", k, v] for k, v in card.generator.items()]

    def flat(prefix: str, d: dict[str, Any]) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                flat(f"{prefix}{k}.", v)
            elif v is not None:
                rows.append(["recipe", f"{prefix}{k}", _toml_value(v)])

    flat("", card.recipe)
    rows.append(["files", "contact_sheet", card.contact_sheet])
    return rows


def _fmt(v: Any) -> str:
    from tpods_vision.report import fmt

    return fmt(v)


def render_markdown(card: DatasetCard) -> str:
    """The README.md text of a dataset card."""
    stats = [[k, *(getattr(d, f) for f in DIST_FIELDS), STAT_DOC[k]]
             for k, d in card.statistics.items()]
    v = card.visibility
    front = ["---", f"pretty_name: {json.dumps(card.name)}",
             "tags: [synthetic, apriltag, pose-estimation, fiducial, tpods]",
             "configs:", "- config_name: default", "  data_files:", "  - split: train",
             "    path: truth/*.parquet", "---", ""]
    gen = ", ".join(f"{k} {val}" for k, val in card.generator.items())
    body = [
        f"# {card.name}", "",
        f"Synthetic TPODS tabletop dataset, tpods-vision dataset format version "
        f"{card.format_version} (`datasets/FORMAT.md` of tpods-vision). Generated by {gen}.",
        "This card is written by `tpods dataset generate`; `tpods dataset info DIR` prints "
        "the same content.", "",
        "## Loading", "", "```python",
        "from tpods_vision import datasets",
        "ds = datasets.open(DIR)            # samples with images, poses, tag corners", "",
        "import datasets as hf              # Hugging Face datasets: the ground truth only",
        "truth = hf.load_dataset(DIR, split=\"train\")   # the configs above: truth/*.parquet",
        "```", "",
        "## Counts", "",
        _md_table(["quantity", "value"],
                  [[k, val] for k, val in card.counts.items()]
                  + [["resolution", card.resolution], ["color", card.color]]), "",
        "## Seeds", "",
        f"Root seed `{card.seed}`; {card.seed_rule}. The same recipe and seed give the same "
        "bytes for any number of workers, locally or on Dask, with the same software "
        "versions.", "",
        "## Statistics", "",
        "Computed from the ground truth (not the recipe's intended ranges).", "",
        _md_table(["quantity", *DIST_FIELDS, "meaning"],
                  stats), "",
        "## Visibility", "",
        _md_table(["quantity", "value"], [[k, val] for k, val in asdict(v).items()]), "",
        "(Tags projected in front of a camera and inside the lens's valid field; visible = "
        "inside the image, facing the camera and not occluded.)", "",
        "## Contact sheet", "",
        f"![contact sheet]({card.contact_sheet})", "",
        "Up to 16 frames spread over the dataset, per frame the image with the most "
        "visible tags; ground-truth tag outlines: green visible (yellow circle: corner 0, "
        "top-left), red facing the camera but occluded or not wholly in the image.", "",
        "## Recipe", "",
        "`tpods dataset generate` reads this back as a recipe file (the same recipe):", "",
        "```toml", recipe_toml(card.recipe).rstrip(), "```", ""]
    return "\n".join(front + body)


def add_card(root: str | Path, manifest: dict[str, Any]) -> dict[str, Any]:
    """Write ``README.md`` and ``contact_sheet.png`` into ``root``; return the manifest
    with both listed in ``files`` (and ``counts.files`` updated).

    Called by ``generate`` after the last shard, before the manifest is written.
    """
    from tpods_vision.io import write_bytes

    if int(manifest["format_version"]) > FORMAT_VERSION:
        raise DatasetError(f"{root}: format version {manifest['format_version']} is newer "
                           "than this writer's")
    root = Path(root)
    level = int(manifest["recipe"]["dataset"].get("png_compression", 3))
    files = {k: v for k, v in manifest["files"].items() if k not in (CARD, SHEET)}
    out = dict(manifest)
    # the card's counts are the final manifest's: its own two files and the manifest
    out["counts"] = {**manifest["counts"], "files": len(files) + 3}
    sheet = contact_sheet_png(root, out, level)
    text = render_markdown(compute_card(root, out)).encode("utf-8")
    for rel, data in ((SHEET, sheet), (CARD, text)):
        write_bytes(root / rel, data)
        files[rel] = {"sha256": sha256_bytes(data), "bytes": len(data)}
    out["files"] = dict(sorted(files.items()))
    assert out["counts"]["files"] == len(out["files"]) + 1
    return out
