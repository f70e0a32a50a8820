"""Re-hash every file of a dataset against its manifest (or of a BOP export against
``tpods_bop.json``, plus the export's own consistency: :func:`verify_bop`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tpods_vision.datasets.format import MANIFEST, DatasetError, sha256_file
from tpods_vision.datasets.manifest import read_manifest, safe_path


@dataclass(frozen=True)
class VerifyReport:
    """Result of :func:`verify`.

    Attributes
    ----------
    checked : int
        Files listed in the manifest.
    missing : tuple of str
        Listed but absent.
    corrupt : tuple of str
        Present but with another size or SHA-256.
    extra : tuple of str
        Present on disk but not listed (temporary files of a killed run included).
    inconsistent : tuple of str
        BOP exports only: "path: reason" where the files disagree with each other or
        with the BOP format (a key missing, a mask and its scene_gt_info entry).
    """

    checked: int
    missing: tuple[str, ...]
    corrupt: tuple[str, ...]
    extra: tuple[str, ...]
    inconsistent: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """True when nothing is missing, corrupt, extra or inconsistent."""
        return not (self.missing or self.corrupt or self.extra or self.inconsistent)


def verify(root: str | Path, progress: bool = False) -> VerifyReport:
    """Check the files of dataset ``root`` against its manifest (size, then SHA-256)."""
    from tpods_vision.report import progress as _progress

    root = Path(root)
    from tpods_vision.datasets.bop import BOP_MANIFEST

    if not (root / MANIFEST).exists() and (root / BOP_MANIFEST).is_file():
        return verify_bop(root, progress)
    man = read_manifest(root)
    missing, corrupt = [], []
    for rel, entry in _progress(sorted(man["files"].items()), enabled=progress, unit="file",
                           desc="verify"):
        p = safe_path(root, rel)
        if not p.is_file():
            missing.append(rel)
        elif p.stat().st_size != entry["bytes"] or sha256_file(p) != entry["sha256"]:
            corrupt.append(rel)
    from tpods_vision.datasets.randomise import check_dataset

    # domain-randomisation records: present, listed, readable, one row per frame x camera
    corrupt += [rel for rel in check_dataset(root, man) if rel not in missing + corrupt]
    listed = set(man["files"]) | {MANIFEST}
    extra = sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                   if (p.is_file() or p.is_symlink())
                   and p.relative_to(root).as_posix() not in listed)
    return VerifyReport(len(man["files"]), tuple(missing), tuple(corrupt), tuple(extra))


# ----------------------------------------------------------------- BOP exports
_BOP_KEYS = {
    "camera.json": {"cx", "cy", "fx", "fy", "width", "height", "depth_scale"},
    "scene_camera": {"cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c"},
    "scene_gt": {"obj_id", "cam_R_m2c", "cam_t_m2c"},
    "scene_gt_info": {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid",
                      "px_count_visib", "visib_fract"},
    "models_info": {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"},
    "target": {"scene_id", "im_id", "obj_id", "inst_count"},
}


def verify_bop(root: str | Path, progress: bool = False) -> VerifyReport:
    """Check a BOP export (``datasets.bop.export_bop``): every file listed in
    ``tpods_bop.json`` present with its size and SHA-256, nothing unlisted, and the
    export consistent with the BOP format: the keys of camera.json, models_info.json,
    scene_camera / scene_gt / scene_gt_info.json (same image ids) and
    test_targets_bop19.json; a model per obj_id; per image its rgb/, depth/ (uint16,
    the image's size) and per instance mask/ and mask_visib/ (mask_visib inside mask);
    scene_gt_info's pixel counts, visible fraction and bbox_visib equal to the masks';
    test targets = the instances with visib_fract >= 0.1.
    """
    import json

    import cv2
    import numpy as np
    from tpods_vision.datasets.bop import BOP_MANIFEST, TARGET_MIN_VISIB

    from tpods_vision.report import progress as _progress

    root = Path(root)
    try:
        man = json.loads((root / BOP_MANIFEST).read_text())
        listed_files = dict(man["files"])
        opts = dict(man["options"])
        split = str(man["split"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DatasetError(f"{root / BOP_MANIFEST}: not a readable BOP export manifest "
                           f"({e})") from None
    missing, corrupt, bad = [], [], []
    for rel, entry in _progress(sorted(listed_files.items()), enabled=progress, unit="file",
                                desc="verify"):
        p = safe_path(root, rel)
        if not p.is_file():
            missing.append(rel)
        elif p.stat().st_size != entry["bytes"] or sha256_file(p) != entry["sha256"]:
            corrupt.append(rel)
    listed = set(listed_files) | {BOP_MANIFEST}
    extra = sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                   if (p.is_file() or p.is_symlink())
                   and p.relative_to(root).as_posix() not in listed)
    skip = set(missing)         # corrupt files are checked for consistency too

    def load(rel: str):
        if rel in skip or not (root / rel).is_file():
            if rel not in skip:
                bad.append(f"{rel}: absent")
            return None
        try:
            return json.loads((root / rel).read_text())
        except ValueError as e:
            bad.append(f"{rel}: not JSON ({e})")
            return None

    def keys(rel: str, obj, want: set) -> None:
        if not isinstance(obj, dict) or not want <= set(obj):
            have = set(obj) if isinstance(obj, dict) else set()
            bad.append(f"{rel}: missing keys {sorted(want - have)}")

    def png(rel: str):
        if rel in skip:
            return None
        img = cv2.imread(str(root / rel), cv2.IMREAD_UNCHANGED) if (root / rel).is_file() \
            else None
        if img is None:
            bad.append(f"{rel}: absent or not a PNG")
        return img

    cam = load("camera.json")
    keys("camera.json", cam, _BOP_KEYS["camera.json"])
    size = (cam.get("height"), cam.get("width")) if isinstance(cam, dict) else None
    info = load("models/models_info.json") or {}
    for oid, mi in info.items():
        keys(f"models/models_info.json[{oid}]", mi, _BOP_KEYS["models_info"])
        if not (root / "models" / f"obj_{int(oid):06d}.ply").is_file():
            bad.append(f"models/obj_{int(oid):06d}.ply: absent (obj_id {oid})")
    want_targets = []
    scenes = sorted(p for p in (root / split).iterdir() if p.is_dir()) \
        if (root / split).is_dir() else []
    if not scenes:
        bad.append(f"{split}/: no scene folders")
    for sdir in scenes:
        rel_s = f"{split}/{sdir.name}"
        sc = load(f"{rel_s}/scene_camera.json") or {}
        gt = load(f"{rel_s}/scene_gt.json") or {}
        gi = load(f"{rel_s}/scene_gt_info.json") if opts.get("masks") else None
        if set(sc) != set(gt) or (gi is not None and set(gi) != set(gt)):
            bad.append(f"{rel_s}: scene_camera / scene_gt / scene_gt_info image ids differ")
        for k in sorted(gt, key=int):
            im = int(k)
            keys(f"{rel_s}/scene_camera.json[{k}]", sc.get(k), _BOP_KEYS["scene_camera"])
            for g in gt[k]:
                keys(f"{rel_s}/scene_gt.json[{k}]", g, _BOP_KEYS["scene_gt"])
                if str(g.get("obj_id")) not in info:
                    bad.append(f"{rel_s}/scene_gt.json[{k}]: obj_id {g.get('obj_id')} has "
                               "no model")
            rgb = png(f"{rel_s}/{'gray' if opts.get('gray') else 'rgb'}/{im:06d}.png")
            if rgb is not None and size is not None and rgb.shape[:2] != size:
                bad.append(f"{rel_s}: image {im:06d}.png: size {rgb.shape[:2]} != "
                           "camera.json")
            depth = None
            if opts.get("depth"):
                rel_d = f"{rel_s}/depth/{im:06d}.png"
                depth = png(rel_d)
                if depth is not None and (depth.dtype != np.uint16 or depth.ndim != 2
                                          or (size and depth.shape != size)):
                    bad.append(f"{rel_d}: not a 16-bit single-channel image of the camera "
                               "size")
                    depth = None
            if gi is None:
                continue
            infos = gi.get(k, [])
            if len(infos) != len(gt[k]):
                bad.append(f"{rel_s}/scene_gt_info.json[{k}]: {len(infos)} entries for "
                           f"{len(gt[k])} instances")
                continue
            counts: dict[int, int] = {}
            for j, (g, e) in enumerate(zip(gt[k], infos, strict=True)):
                keys(f"{rel_s}/scene_gt_info.json[{k}][{j}]", e, _BOP_KEYS["scene_gt_info"])
                rel_m = f"{rel_s}/mask/{im:06d}_{j:06d}.png"
                rel_v = f"{rel_s}/mask_visib/{im:06d}_{j:06d}.png"
                m, v = png(rel_m), png(rel_v)
                if m is None or v is None or not isinstance(e, dict):
                    continue
                m, v = m > 127, v > 127
                if np.any(v & ~m):
                    bad.append(f"{rel_v}: visible pixels outside {rel_m}")
                ys, xs = np.nonzero(v)
                box = ([int(xs.min()), int(ys.min()), int(xs.max() - xs.min()),
                        int(ys.max() - ys.min())] if len(xs) else [-1, -1, -1, -1])
                n_all, n_vis = int(m.sum()), int(v.sum())
                checks = [("px_count_all", n_all, rel_m), ("px_count_visib", n_vis, rel_v),
                          ("bbox_visib", box, rel_v)]
                if depth is not None:
                    checks.append(("px_count_valid", int(np.count_nonzero(depth[m])),
                                   f"{rel_s}/depth/{im:06d}.png"))
                for key, val, src in checks:
                    if e.get(key) != val:
                        bad.append(f"{src}: scene_gt_info {key} = {e.get(key)}, the file "
                                   f"gives {val}")
                fract = n_vis / n_all if n_all else 0.0
                if not isinstance(e.get("visib_fract"), (int, float)) \
                        or abs(e["visib_fract"] - fract) > 1e-9:
                    bad.append(f"{rel_v}: scene_gt_info visib_fract = {e.get('visib_fract')},"
                               f" the masks give {fract}")
                if fract >= TARGET_MIN_VISIB:
                    counts[g.get("obj_id")] = counts.get(g.get("obj_id"), 0) + 1
            want_targets += [(int(sdir.name), im, o, c) for o, c in counts.items()]
    if opts.get("masks"):
        tg = load("test_targets_bop19.json")
        if isinstance(tg, list):
            for t in tg:
                keys("test_targets_bop19.json", t, _BOP_KEYS["target"])
            got = sorted((t.get("scene_id"), t.get("im_id"), t.get("obj_id"),
                          t.get("inst_count")) for t in tg if isinstance(t, dict))
            if got != sorted(want_targets):
                bad.append("test_targets_bop19.json: not the instances with visib_fract >= "
                           f"{TARGET_MIN_VISIB}")
    return VerifyReport(len(listed_files), tuple(missing), tuple(corrupt), tuple(extra),
                        tuple(bad))
