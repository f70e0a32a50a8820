"""Module meshes (trimesh), AprilTag tag36h11 textures (OpenCV's dictionary), table texture.

Vertex layout used by the renderer (float32, interleaved, one row per vertex):
``position (3) [m, body frame], normal (3), uv (2), layer (1), albedo (1)``.
``layer`` indexes the tag texture array (layer 0 is plain white, for the cube body);
``albedo`` multiplies the texture. Triangles are wound counter-clockwise seen from
outside (trimesh convention).
"""

from __future__ import annotations

import cv2
import numpy as np
import trimesh

from tpods_vision.vision.rig import TagSpec

# One tag-image builder for the project (renderer textures, detector model fit, test
# images); rendering.meshes.tag_image / N_TAG36H11 / TAG_CELLS stay importable from here.
from tpods_vision.vision.tagfamily import N_TAG36H11, TAG_CELLS, tag_image  # noqa: F401


def _pack(pos, nrm, uv, layer, albedo) -> np.ndarray:
    n = len(pos)
    return np.column_stack([pos, nrm, uv, np.full(n, layer, dtype=np.float64),
                            np.full(n, albedo, dtype=np.float64)]).astype(np.float32)


def cube_vertices(edge_m: float, albedo: float) -> np.ndarray:
    """Flat-shaded cube of edge ``edge_m`` centred at the body origin (36, 10) float32."""
    box = trimesh.creation.box(extents=(edge_m, edge_m, edge_m))
    tri = box.vertices[box.faces].reshape(-1, 3)                       # (36, 3)
    nrm = np.repeat(box.face_normals, 3, axis=0)
    return _pack(tri, nrm, np.full((len(tri), 2), 0.5), 0, albedo)


#: cells across the black square (data bits + a one-cell black border) per tag family
FAMILY_CELLS = {"tag36h11": TAG_CELLS, "tag25h9": 7, "tag16h5": 6}
_CV_FAMILY = {"tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
              "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
              "tag16h5": cv2.aruco.DICT_APRILTAG_16h5}


def family_size(family: str) -> int:
    """Number of tag ids of an AprilTag family (OpenCV's dictionary)."""
    return int(cv2.aruco.getPredefinedDictionary(_CV_FAMILY[family]).bytesList.shape[0])


def family_tag_image(family: str, tag_id: int, px_per_cell: int = 32,
                     quiet_cells: int = 1) -> np.ndarray:
    """Tag image of ``family`` (OpenCV's AprilTag dictionaries) with a white quiet zone,
    uint8 (N, N), N = (cells + 2 quiet_cells) px_per_cell; tag36h11 is
    :func:`tpods_vision.vision.tagfamily.tag_image` (same bits)."""
    if family == "tag36h11":
        return tag_image(tag_id, px_per_cell, quiet_cells)
    d = cv2.aruco.getPredefinedDictionary(_CV_FAMILY[family])
    if not 0 <= tag_id < d.bytesList.shape[0]:
        raise ValueError(f"{family} tag id must be in [0, {d.bytesList.shape[0]}), got {tag_id}")
    img = d.generateImageMarker(int(tag_id), FAMILY_CELLS[family] * px_per_cell, borderBits=1)
    q = quiet_cells * px_per_cell
    return cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)


def tag_quad_vertices(tag: TagSpec, layer: int, quiet_cells: int = 1,
                      cells: int = TAG_CELLS) -> np.ndarray:
    """Two triangles (6, 10) of a tag including its quiet zone, in the body frame.

    The quad spans (c + 2 q) / c times the tag edge (c cells across the black square:
    8 for tag36h11); uv (0, 0) is the top-left of the tag image (tag frame (-S/2, +S/2)),
    v grows downwards (image rows).
    """
    half = tag.edge_m / 2.0 * (cells + 2 * quiet_cells) / cells
    # tag frame corners: TL, TR, BR, BL and their texture coordinates
    c_t = np.array([[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0],
                    [-half, -half, 0.0]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    R, t = tag.T_b_g[:3, :3], tag.T_b_g[:3, 3]
    c_b = c_t @ R.T + t
    idx = [0, 3, 2, 0, 2, 1]        # counter-clockwise seen from +z_t (outside)
    nrm = np.repeat(R[:, 2][None, :], 6, axis=0)
    return _pack(c_b[idx], nrm, uv[idx], layer, 1.0)


def module_vertices(tags: list[TagSpec], layers: list[int], edge_m: float, body_albedo: float,
                    quiet_cells: int = 1, leds=(), cells: int = TAG_CELLS
                    ) -> tuple[np.ndarray, int]:
    """Vertices of one module: the cube, its tag quads, then its LED quads (if any).

    Returns
    -------
    vertices : (36 + 6 n + 6 n_led, 10) float32
    n_cube : int
        Number of cube vertices (tags and LEDs follow; they are drawn with a depth offset).
    """
    cube = cube_vertices(edge_m, body_albedo)
    quads = [tag_quad_vertices(t, la, quiet_cells, cells)
             for t, la in zip(tags, layers, strict=True)]
    quads += [led_quad_vertices(led, edge_m) for led in leds]
    return np.concatenate([cube, *quads]), len(cube)


_FACE_YAW = {"+x": 0.0, "+y": 0.5 * np.pi, "-x": np.pi, "-y": 1.5 * np.pi}


def led_quad_vertices(led, edge_m: float) -> np.ndarray:
    """Two triangles (6, 10) of an LED (``rendering.scene.LedSpec``) on a side face.

    Emissive: its albedo slot holds ``-radiance`` (the scene shader writes ``radiance``
    for a negative albedo, unshaded). Face frame: x_l along the face (the body y axis
    turned with the face), y_l up, z_l the outward normal.
    """
    a = _FACE_YAW[led.face]
    c, s = np.cos(a), np.sin(a)
    n = np.array([c, s, 0.0])
    h = np.array([-s, c, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    centre = n * edge_m / 2.0 + h * led.y_m + up * led.z_m
    r = led.size_m / 2.0
    corners = np.array([centre + r * (-h + up), centre + r * (h + up), centre + r * (h - up),
                        centre + r * (-h - up)])
    idx = [0, 3, 2, 0, 2, 1]
    return _pack(corners[idx], np.repeat(n[None, :], 6, axis=0), np.full((6, 2), 0.5), 0,
                 -float(led.radiance))


def distractor_vertices(d) -> np.ndarray:
    """Flat-shaded mesh (N, 10) float32 of a ``rendering.scene.Distractor`` in its own frame
    (footprint centre at the origin, z up from 0 to its height); white layer x albedo."""
    sx, sy, sz = (float(v) for v in d.size_m)
    if d.shape == "box":
        mesh = trimesh.creation.box(extents=(sx, sy, sz))
    else:
        mesh = trimesh.creation.cylinder(radius=sx / 2.0, height=sz, sections=24)
    tri = mesh.vertices[mesh.faces].reshape(-1, 3) + np.array([0.0, 0.0, sz / 2.0])
    nrm = np.repeat(mesh.face_normals, 3, axis=0)
    return _pack(tri, nrm, np.full((len(tri), 2), 0.5), 0, float(d.albedo))


def tag_layers(tag_ids: list[int], px_per_cell: int = 32, quiet_cells: int = 1,
               family: str = "tag36h11") -> np.ndarray:
    """Texture-array data (1 + n, N, N) uint8: layer 0 white, then one layer per tag."""
    imgs = [family_tag_image(family, i, px_per_cell, quiet_cells) for i in tag_ids]
    n = (FAMILY_CELLS[family] + 2 * quiet_cells) * px_per_cell
    white = np.full((n, n), 255, dtype=np.uint8)
    return np.stack([white, *imgs])


def table_texture(cfg, rng: np.random.Generator) -> np.ndarray:
    """Procedural table texture, uint8 (N, N, 3) reflectance x 255 (``cfg``: TableConfig).

    "granite": sum of value-noise octaves (random grids, bicubically upsampled) plus
    fine speckle, mean ``albedo``, standard deviation ``contrast * albedo``.
    "checker": 5 cm squares of albedo (1 +- contrast) with a little noise.
    """
    n = int(cfg.texture_px)
    if cfg.texture == "granite":
        # in-place float64 arithmetic, the same operations as
        # albedo (1 + contrast (acc - mean) / std), acc = sum resize / sqrt(octave)
        acc = np.zeros((n, n), dtype=np.float64)
        up = np.empty((n, n), dtype=np.float64)
        for octave in range(2, 9):
            g = 2**octave
            grid = rng.standard_normal((g, g))
            cv2.resize(grid, (n, n), dst=up, interpolation=cv2.INTER_CUBIC)
            up /= np.sqrt(octave)
            acc += up
        speckle = rng.standard_normal((n, n))
        speckle *= 0.8
        acc += speckle
        del up, speckle
        m, sd = acc.mean(), acc.std()
        acc -= m
        acc /= sd
        acc *= cfg.contrast
        acc += 1.0
        acc *= cfg.albedo
        refl = acc
        tint = np.array([1.0, 0.97, 0.92])
    else:
        squares = int(round(cfg.size_m / 0.05))
        ij = (np.arange(n) * squares // n)
        chk = ((ij[:, None] + ij[None, :]) % 2) * 2.0 - 1.0
        refl = cfg.albedo * (1.0 + cfg.contrast * chk) + 0.02 * rng.standard_normal((n, n))
        tint = np.ones(3)
    # per channel and in row blocks (same float64 operations, in the same order, as
    # round(clip(refl * tint * 255, 0, 255)), so the same bits): no (N, N, 3) float64
    # temporaries, which made this ~0.5 s of a renderer's start-up at 2048 px
    out = np.empty((n, n, 3), dtype=np.uint8)
    buf = np.empty((min(n, 256), n), dtype=np.float64)
    for r0 in range(0, n, 256):
        rows = refl[r0: r0 + 256]
        b = buf[: len(rows)]
        for ch in range(3):
            np.multiply(rows, tint[ch], out=b)
            b *= 255.0
            np.clip(b, 0, 255, out=b)
            np.rint(b, out=b)
            out[r0: r0 + 256, :, ch] = b
    return out


def table_vertices(size_m: float) -> np.ndarray:
    """The table quad at z = 0 (6, 8) float32: position (3), normal (3), uv (2)."""
    h = size_m / 2.0
    p = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    idx = [0, 1, 2, 0, 2, 3]
    nrm = np.tile([0.0, 0.0, 1.0], (6, 1))
    return np.column_stack([p[idx], nrm, uv[idx]]).astype(np.float32)


def board_vertices(width_m: float, height_m: float) -> np.ndarray:
    """A board quad in its own frame (6, 8) float32 (see ``Renderer.render_board``).

    Board frame (OpenCV's board convention): origin at the top-left corner of the
    image, x along image columns, y along image rows (down), z = x cross y, into the
    board; the printed side faces -z. uv = (x / width, y / height).
    """
    p = np.array([[0.0, 0.0, 0.0], [width_m, 0.0, 0.0], [width_m, height_m, 0.0],
                  [0.0, height_m, 0.0]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    idx = [0, 1, 2, 0, 2, 3]
    nrm = np.tile([0.0, 0.0, -1.0], (6, 1))
    return np.column_stack([p[idx], nrm, uv[idx]]).astype(np.float32)
