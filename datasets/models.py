"""BOP object models of the modules: the cube with its tags baked into a texture, in mm.

A BOP model (``docs/bop_datasets_format.md`` of the BOP toolkit) is a PLY mesh in
millimetres, origin at the centre of its 3D bounding box, with vertex normals and
either vertex colours or vertex texture coordinates (``texture_u``, ``texture_v``) and
the texture image named in a ``comment TextureFile`` header line.
Here: one model per module (``obj_id = module + 1``; the modules differ by their tag
ids), the module cube of the manifest's ``module_edge_m`` centred on the body origin
(the BOP model frame is the module's body frame B, so ``cam_R_m2c, cam_t_m2c`` =
T_c_b), 24 vertices (4 per face, flat normals) and 12 triangles, counter-clockwise seen
from outside, built with trimesh.

Texture: a 3 x 2 grid of face images (``face_px`` square each; faces +x, +y, -x / -y,
+z, -z), each the body grey (``body_albedo`` x 255) with every tag of the face warped
onto it where the manifest's ``T_b_t`` puts it: the tag36h11 image with its white
quiet zone (``quiet_zone_cells`` cells, the renderer's default 1), the same pattern the
renderer draws (:func:`tpods_vision.vision.tagfamily.tag_image`). Texture coordinates
follow the PLY / OpenGL convention: ``texture_u`` along image columns from the left
edge, ``texture_v`` along image rows from the *bottom* edge (v = 1 - row / height).
The body albedo is the scene's nominal one (``SceneConfig.body_albedo`` when the
recipe does not state it); lighting is not baked in.

The untextured cube (``textured=False``): the same mesh without texture coordinates;
its symmetry group is the cube's rotation group (24 rotations), written in
``models_info.json`` as the 23 non-identity ``symmetries_discrete`` (BOP lists
transformations besides the identity; the toolkit's ``get_symmetry_transformations``
adds the identity itself). The textured cube has none (its tags differ per face).
"""

from __future__ import annotations

import io
import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from tpods_vision.vision.tagfamily import TAG_CELLS, tag_image

#: faces of the cube: (name, outward normal, image "up" direction on the face)
FACES: tuple[tuple[str, tuple[int, int, int], tuple[int, int, int]], ...] = (
    ("+x", (1, 0, 0), (0, 0, 1)),
    ("+y", (0, 1, 0), (0, 0, 1)),
    ("-x", (-1, 0, 0), (0, 0, 1)),
    ("-y", (0, -1, 0), (0, 0, 1)),
    ("top", (0, 0, 1), (1, 0, 0)),
    ("bottom", (0, 0, -1), (1, 0, 0)),
)


@dataclass(frozen=True)
class ModelTag:
    """A tag on a model: id, edge [m] and its pose T_b_t in the body frame (tag frame:
    origin at the tag centre, x right, y up, z out of the face)."""

    id: int
    edge_m: float
    T_b_t: np.ndarray


def _face_axes(normal: Sequence[int], up: Sequence[int]) -> tuple[np.ndarray, ...]:
    n = np.asarray(normal, dtype=np.float64)
    u = np.asarray(up, dtype=np.float64)
    r = np.cross(u, n)                  # right, seen from outside (looking along -n)
    return n, r, u


def cube_mesh(edge_m: float, face_px: int | None = None) -> tuple[trimesh.Trimesh,
                                                                    np.ndarray]:
    """The cube in mm (24 vertices, 12 faces) and each vertex's texture pixel position
    (24, 2) [px, texel edges: (0, 0) is the top-left corner of the texture image] in a
    3 x 2 grid of ``face_px`` faces (None: positions in face units, face_px = 1)."""
    f = 1 if face_px is None else int(face_px)
    h = edge_m * 1000.0 / 2.0
    verts, faces, normals, tex = [], [], [], []
    for i, (_, normal, up) in enumerate(FACES):
        n, r, u = _face_axes(normal, up)
        col, row = i % 3, i // 3
        # corners TL, TR, BR, BL of the face seen from outside
        quad = [h * (n - r + u), h * (n + r + u), h * (n + r - u), h * (n - r - u)]
        st = [(0, 0), (1, 0), (1, 1), (0, 1)]
        base = len(verts)
        verts += quad
        normals += [n] * 4
        tex += [((col + s) * f, (row + t) * f) for s, t in st]
        # TL, TR, BR then TL, BR, BL: counter-clockwise seen from outside (+n)
        faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    v = np.array(verts)
    fc = np.array(faces)
    # check the winding against the normals (outward)
    cr = np.cross(v[fc[:, 1]] - v[fc[:, 0]], v[fc[:, 2]] - v[fc[:, 0]])
    fn = np.array(normals)[fc[:, 0]]
    if not np.all(np.einsum("ij,ij->i", cr, fn) > 0):
        fc = fc[:, ::-1].copy()
    mesh = trimesh.Trimesh(vertices=v, faces=fc, vertex_normals=np.array(normals),
                           process=False)
    return mesh, np.array(tex, dtype=np.float64)


def cube_texture(edge_m: float, tags: Sequence[ModelTag], face_px: int = 256,
                 body_albedo: float = 0.35, quiet_zone_cells: int = 1,
                 px_per_cell: int = 32) -> np.ndarray:
    """The 3 x 2 face texture (2 face_px, 3 face_px, 3) uint8 with the tags warped on.

    Raises
    ------
    ValueError
        A tag that lies on no face of the cube (its normal not along a face normal, or
        not in the face plane).
    """
    if not 0.0 <= body_albedo <= 1.0 or not np.isfinite(body_albedo):
        raise ValueError(f"body_albedo must be in [0, 1], got {body_albedo}")
    F = int(face_px)
    L = edge_m
    h = L / 2.0
    grey = int(round(body_albedo * 255.0))
    tex = np.full((2 * F, 3 * F), grey, dtype=np.uint8)
    for tag in tags:
        T = np.asarray(tag.T_b_t, dtype=np.float64)
        z = T[:3, 2]
        hit = [i for i, (_, normal, _) in enumerate(FACES)
               if np.dot(z, normal) > 1 - 1e-6 and abs(np.dot(T[:3, 3], normal) - h) < 1e-6]
        if not hit:
            raise ValueError(f"tag {tag.id}: T_b_t puts it on no face of the {L} m cube")
        i = hit[0]
        n, r, u = _face_axes(FACES[i][1], FACES[i][2])
        col, row = i % 3, i // 3
        img = tag_image(tag.id, px_per_cell, quiet_zone_cells)
        hq = tag.edge_m / 2.0 * (TAG_CELLS + 2 * quiet_zone_cells) / TAG_CELLS
        # quad corners TL, TR, BR, BL in the tag frame -> body -> face pixels
        c_t = np.array([[-hq, hq, 0.0], [hq, hq, 0.0], [hq, -hq, 0.0], [-hq, -hq, 0.0]])
        c_b = c_t @ T[:3, :3].T + T[:3, 3]
        s = (c_b @ r + h) / L
        t = (h - c_b @ u) / L
        dst = np.column_stack([(col + s) * F - 0.5, (row + t) * F - 0.5]).astype(np.float32)
        n_img = img.shape[0]
        src = np.array([[-0.5, -0.5], [n_img - 0.5, -0.5], [n_img - 0.5, n_img - 0.5],
                        [-0.5, n_img - 0.5]], dtype=np.float32)
        H = cv2.getPerspectiveTransform(src, dst)
        warped = cv2.warpPerspective(img, H, (tex.shape[1], tex.shape[0]),
                                     flags=cv2.INTER_AREA, borderValue=0)
        cover = cv2.warpPerspective(np.full_like(img, 255), H, (tex.shape[1], tex.shape[0]),
                                    flags=cv2.INTER_NEAREST, borderValue=0)
        tex[cover > 0] = warped[cover > 0]
    return np.repeat(tex[:, :, None], 3, axis=2)


def model_ply(edge_m: float, texture_file: str | None = None,
              face_px: int = 256) -> bytes:
    """ASCII PLY of the cube in mm with vertex normals and, when ``texture_file`` is
    given, ``texture_u`` / ``texture_v`` and ``comment TextureFile <texture_file>``."""
    mesh, tex_px = cube_mesh(edge_m, face_px)
    if texture_file is not None:
        mesh.vertex_attributes["texture_u"] = (tex_px[:, 0] / (3 * face_px)).astype(np.float32)
        mesh.vertex_attributes["texture_v"] = (1.0 - tex_px[:, 1] / (2 * face_px)) \
            .astype(np.float32)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="ascii", vertex_normal=True,
                                           include_attributes=texture_file is not None)
    if texture_file is not None:
        if any(c in texture_file for c in "\r\n") or not texture_file.strip():
            raise ValueError(f"bad texture file name {texture_file!r}")
        head, sep, rest = data.partition(b"\nelement vertex")
        data = head + f"\ncomment TextureFile {texture_file}".encode() + sep + rest
    return data


def model_info(edge_m: float, symmetric: bool) -> dict:
    """The ``models_info.json`` entry of a cube of edge ``edge_m`` [m]: diameter (the
    largest vertex distance, the space diagonal), the 3D box (min_*, size_*) [mm] and,
    when ``symmetric`` (untextured), the 23 non-identity rotations of the cube as
    ``symmetries_discrete`` (row-major 4x4, translation 0 mm)."""
    e = edge_m * 1000.0
    info = {"diameter": float(e * np.sqrt(3.0)), "min_x": -e / 2, "min_y": -e / 2,
            "min_z": -e / 2, "size_x": e, "size_y": e, "size_z": e}
    if symmetric:
        info["symmetries_discrete"] = [np.r_[np.c_[R, np.zeros(3)], [[0, 0, 0, 1]]]
                                       .reshape(-1).tolist()
                                       for R in cube_rotations() if not np.allclose(R,
                                                                                   np.eye(3))]
    return info


def cube_rotations() -> list[np.ndarray]:
    """The 24 proper rotations mapping the axis-aligned cube onto itself: the signed
    permutation matrices of determinant +1 (identity first)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            R = np.zeros((3, 3))
            for row, (c, sg) in enumerate(zip(perm, signs, strict=True)):
                R[row, c] = sg
            if np.linalg.det(R) > 0:
                out.append(R)
    out.sort(key=lambda R: not np.allclose(R, np.eye(3)))
    return out


def write_models(out_dir, edge_m: float, tags_by_module: dict[int, Sequence[ModelTag]],
                 textured: bool = True, face_px: int = 256, body_albedo: float = 0.35,
                 quiet_zone_cells: int = 1) -> dict[str, dict]:
    """Write ``obj_XXXXXX.ply`` (+ ``.png`` texture when textured) per module and
    ``models_info.json`` under ``out_dir``; return the models_info dict."""
    from pathlib import Path

    from tpods_vision.datasets.format import encode_png

    from tpods_vision.io import write_bytes

    out_dir = Path(out_dir)
    infos: dict[str, dict] = {}
    for k in sorted(tags_by_module):
        name = f"obj_{k + 1:06d}"
        tex_name = f"{name}.png" if textured else None
        write_bytes(out_dir / f"{name}.ply", model_ply(edge_m, tex_name, face_px))
        if textured:
            img = cube_texture(edge_m, tags_by_module[k], face_px, body_albedo,
                               quiet_zone_cells)
            write_bytes(out_dir / tex_name, encode_png(img, 3))
        infos[str(k + 1)] = model_info(edge_m, symmetric=not textured)
    import json

    buf = io.StringIO()
    json.dump(infos, buf, indent=2, sort_keys=True)
    write_bytes(out_dir / "models_info.json", (buf.getvalue() + "\n").encode())
    return infos
