"""Depth and per-instance masks: one geometry-only pass in the renderer's GL context.

What the BOP format (bop.felk.cvut.cz, ``docs/bop_datasets_format.md`` of the BOP
toolkit) needs besides the images: a depth image (the camera-frame Z of the surface seen
at each pixel), the full silhouette of every object instance (``mask/``, occlusion
ignored) and its visible part (``mask_visib/``). They come from one extra pass over the
same scene geometry the image pass draws (the table plane, every module cube but the
observing one, and the scene's distractor objects), with the same GL context
(:func:`rendering.gl.get_context`, the one the :class:`rendering.renderer.Renderer`
uses), near / far planes and camera poses, and
none of the image pass's work (no textures, lighting, supersampling, exposure
sub-instants, distortion, noise): a trivial shader writes (Z, instance) per fragment.

Camera model: the pinhole of each camera's K at the output resolution (pixel centres
at integers, :func:`rendering.gl.projection_from_intrinsics`), i.e. the camera of an
image undistorted onto K (what the BOP export writes). A pixel belongs to a surface
when its centre is inside the projected triangle (GL's rasterisation rule), so masks
are the pixel-centre sampling of the exact projected silhouette.

Per camera, two kinds of tiles in atlases, each atlas read back once:

- visible tile (W x H, RG32F + 24-bit depth, depth-tested): R = Z [m] of the nearest
  surface (0 where only the background is seen), G = 1 + index of the module seen
  (0: table or background);
- one silhouette tile per object instance, drawn alone (R8): W x H when all the cube's
  vertices project inside the image (so does its convex silhouette), else enlarged by
  a margin of W and H on each side (3W x 3H, as the BOP toolkit's ``calc_gt_info.py``
  renders it) so that the box of a silhouette that leaves the image is still known
  (``bbox_obj``); none when the cube is behind the camera or beyond the enlarged view.

Module poses are those at the frame time (mid-exposure): the motion blur of the image
pass averages sub-instants, the depth and masks do not (a blurred edge is not a mask
edge; at the dataset recipes' speeds the blur is < 1 px).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from tpods_vision.geometry import invert

from . import gl, meshes

_VS = """
#version 330
uniform mat4 mvp;      // P * T_c_b (clip from body)
uniform mat4 mv;       // T_c_b (camera from body)
in vec3 in_pos;
out float v_z;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_z = (mv * vec4(in_pos, 1.0)).z;
}
"""

_FS = """
#version 330
uniform float inst;    // 1 + module index; 0 for the table
in float v_z;
out vec2 frag;
void main() { frag = vec2(v_z, inst); }
"""

_FS_MASK = """
#version 330
out float frag;
void main() { frag = 1.0; }
"""


@dataclass(frozen=True)
class PassCamera:
    """One camera of the geometry pass.

    Attributes
    ----------
    K : ndarray (3, 3)
        Pinhole intrinsics at the output resolution [px] (OpenCV pixel centres).
    T_w_c : ndarray (4, 4)
        Camera pose in the world (OpenCV camera frame).
    module : int
        The module carrying it (not drawn for it).
    objects : tuple of int
        Modules whose silhouettes are wanted (default of :meth:`GeometryPass.render`:
        every module but ``module``).
    """

    K: np.ndarray
    T_w_c: np.ndarray
    module: int
    objects: tuple[int, ...] = ()


@dataclass(frozen=True)
class GeometryFrame:
    """Depth and instance masks of one camera.

    Attributes
    ----------
    depth_m : ndarray (H, W) float32
        Camera-frame Z [m] of the nearest surface at each pixel centre; 0 where the
        background (beyond the table) is seen.
    instance : ndarray (H, W) int16
        Index of the module seen at each pixel, -1 for table or background.
    silhouettes : dict int -> ndarray (H, W) bool
        Per object module: its full silhouette (occlusion ignored), clipped to the image.
    boxes_obj : dict int -> tuple (x, y, w, h) or None
        Per object module: the box of its silhouette in the enlarged render (may leave
        the image), BOP convention (x, y of the top-left pixel, w = x_max - x_min,
        h = y_max - y_min, as ``bop_toolkit_lib.misc.calc_2d_bbox``); None if empty.
    """

    depth_m: np.ndarray
    instance: np.ndarray
    silhouettes: dict[int, np.ndarray]
    boxes_obj: dict[int, tuple[int, int, int, int] | None]

    def visible(self, module: int) -> np.ndarray:
        """Visible part of ``module``'s silhouette (H, W) bool."""
        return self.instance == module


def bop_bbox(mask: np.ndarray, dx: int = 0, dy: int = 0) -> tuple[int, int, int, int] | None:
    """BOP box (x, y, x_max - x_min, y_max - y_min) of a boolean mask, offset by (-dx,
    -dy); None when the mask is empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    x0, y0 = int(xs.min()) - dx, int(ys.min()) - dy
    return (x0, y0, int(xs.max()) - dx - x0, int(ys.max()) - dy - y0)


class GeometryPass:
    """Depth and per-instance masks of cameras looking at module cubes on a table.

    Parameters
    ----------
    edge_m : float
        Module cube edge [m] (cubes centred on their body origin).
    table_size_m : float
        Edge of the square table at z = 0 [m] (0: no table).
    width, height : int
        Output image size [px].
    near_m, far_m : float
        Clip planes [m] (as the image pass: ``RenderConfig.near_m / far_m``).
    ctx : moderngl.Context, optional
        Default: the process-wide context (:func:`rendering.gl.get_context`), the one
        every :class:`rendering.renderer.Renderer` of the process draws with.
    """

    def __init__(self, edge_m: float, table_size_m: float, width: int, height: int,
                 near_m: float = 0.01, far_m: float = 20.0, ctx=None):
        import moderngl

        for name, v in (("edge_m", edge_m), ("table_size_m", table_size_m),
                        ("near_m", near_m), ("far_m", far_m)):
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"GeometryPass: {name} must be finite and >= 0, got {v}")
        if not 0 < near_m < far_m:
            raise ValueError(f"GeometryPass: need 0 < near_m < far_m, got {near_m}, {far_m}")
        if width < 1 or height < 1:
            raise ValueError(f"GeometryPass: bad image size {width}x{height}")
        self._mgl = moderngl
        self.ctx = ctx or gl.get_context()
        self.edge_m, self.table_size_m = float(edge_m), float(table_size_m)
        self.width, self.height = int(width), int(height)
        self.near_m, self.far_m = float(near_m), float(far_m)
        ctx = self.ctx
        self.prog = ctx.program(vertex_shader=_VS, fragment_shader=_FS)
        self.prog_mask = ctx.program(vertex_shader=_VS, fragment_shader=_FS_MASK)
        cube = np.ascontiguousarray(meshes.cube_vertices(self.edge_m, 1.0)[:, :3])
        self._cube_vbo = ctx.buffer(cube.tobytes())
        self._cube = ctx.vertex_array(self.prog, [(self._cube_vbo, "3f", "in_pos")])
        self._cube_mask = ctx.vertex_array(self.prog_mask, [(self._cube_vbo, "3f", "in_pos")])
        self._table = None
        if self.table_size_m > 0:
            table = np.ascontiguousarray(meshes.table_vertices(self.table_size_m)[:, :3])
            self._table_vbo = ctx.buffer(table.tobytes())
            self._table = ctx.vertex_array(self.prog, [(self._table_vbo, "3f", "in_pos")])
        self._fbos: dict[tuple, tuple] = {}
        h = self.edge_m / 2.0
        self._corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
        self.max_tex = int(ctx.info["GL_MAX_TEXTURE_SIZE"])

    @classmethod
    def for_renderer(cls, renderer, table_size_m: float) -> GeometryPass:
        """The pass matching a :class:`rendering.renderer.Renderer` (its context, cube
        edge, image size and clip planes)."""
        intr = renderer.intrinsics
        return cls(renderer.module.edge_m, table_size_m, intr.width, intr.height,
                   renderer.cfg.near_m, renderer.cfg.far_m, ctx=renderer.ctx)

    # ----------------------------------------------------------------- resources
    def _atlas(self, n: int, w: int, h: int, kind: str) -> tuple:
        key = (n, w, h, kind)
        if key not in self._fbos:
            gx = max(1, min(n, self.max_tex // w))
            gy = int(np.ceil(n / gx))
            if gy * h > self.max_tex:
                raise ValueError(f"GeometryPass: {n} tiles of {w}x{h} px do not fit a "
                                 f"{self.max_tex}^2 framebuffer")
            size = (gx * w, gy * h)
            if kind == "visib":
                col = self.ctx.renderbuffer(size, 2, dtype="f4")
                depth = self.ctx.depth_renderbuffer(size)
                fbo = self.ctx.framebuffer(color_attachments=[col], depth_attachment=depth)
            else:       # one convex cube per tile: no depth test needed
                fbo = self.ctx.framebuffer(color_attachments=[self.ctx.renderbuffer(size, 1)])
            origins = [((i % gx) * w, (i // gx) * h) for i in range(n)]
            self._fbos[key] = (fbo, origins, size)
        return self._fbos[key]

    def _proj(self, K: np.ndarray, w: int, h: int, dx: float, dy: float) -> np.ndarray:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"GeometryPass: K must be a finite 3x3 matrix, got {K!r}")
        return gl.projection_from_intrinsics(K[0, 0], K[1, 1], K[0, 2] + dx, K[1, 2] + dy,
                                             w, h, self.near_m, self.far_m)

    # ----------------------------------------------------------------- drawing
    def render(self, cameras: Sequence[PassCamera], T_w_b: np.ndarray,
               silhouettes: bool = True, occluders: Sequence = ()) -> list[GeometryFrame]:
        """Depth, instance map and silhouettes of every camera (one call, two read-backs).

        Parameters
        ----------
        cameras : sequence of PassCamera
        T_w_b : ndarray (M, 4, 4)
            Every module's pose in the world.
        silhouettes : bool
            Also draw each object's full silhouette (``mask/``); False: depth and
            instance map only.
        occluders : sequence of rendering.scene.Distractor
            Other objects on the table (in the depth and hiding the modules; instance
            -1, no silhouette), as the image pass draws them.
        """
        mgl, ctx = self._mgl, self.ctx
        T_w_b = np.asarray(T_w_b, dtype=np.float64).reshape(-1, 4, 4)
        if not np.all(np.isfinite(T_w_b)):
            raise ValueError("GeometryPass.render: non-finite module pose")
        M = len(T_w_b)
        W, H = self.width, self.height
        objs = [tuple(c.objects) if c.objects else tuple(m for m in range(M) if m != c.module)
                for c in cameras]
        for c, ob in zip(cameras, objs, strict=True):
            bad = [m for m in ob if not 0 <= m < M]
            if bad or not np.all(np.isfinite(c.T_w_c)):
                raise ValueError(f"GeometryPass.render: camera of module {c.module}: "
                                 f"objects {bad} out of range 0..{M - 1} or non-finite T_w_c")
        T_c_w = [invert(np.asarray(c.T_w_c, dtype=np.float64)) for c in cameras]
        prev_offset = ctx.polygon_offset
        occ = [(self._occluder(d), d.T_w_d()) for d in occluders]
        # visible tiles: table and modules, depth-tested
        fbo, origins, size = self._atlas(len(cameras), W, H, "visib")
        fbo.use()
        ctx.enable_only(mgl.DEPTH_TEST)
        ctx.polygon_offset = (0.0, 0.0)
        fbo.viewport = (0, 0, size[0], size[1])
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        for i, cam in enumerate(cameras):
            fbo.viewport = (*origins[i], W, H)
            P = self._proj(cam.K, W, H, 0.0, 0.0)
            if self._table is not None:
                self._draw(self._table, self.prog, P, T_c_w[i], 0.0)
            for vao, T_w_d in occ:
                self._draw(vao, self.prog, P, T_c_w[i] @ T_w_d, 0.0)
            for m in range(M):
                if m != cam.module:
                    self._draw(self._cube, self.prog, P, T_c_w[i] @ T_w_b[m], m + 1.0)
        raw = np.frombuffer(fbo.read(components=2, dtype="f4"), dtype=np.float32)
        raw = raw.reshape(size[1], size[0], 2)
        # silhouette tiles: each object alone; W x H when its projection lies inside the
        # image, else enlarged by (W, H) on each side (for bbox_obj)
        where = {(i, m): self._extent(cameras[i].K, T_c_w[i] @ T_w_b[m])
                 for i, ob in enumerate(objs) for m in ob} if silhouettes else {}
        tiles = {}
        for kind, (w_t, h_t, dx, dy) in (("inside", (W, H, 0, 0)),
                                         ("enlarged", (3 * W, 3 * H, W, H))):
            jobs = [job for job, e in where.items() if e == kind]
            if not jobs:
                continue
            sfbo, sorig, ssize = self._atlas(len(jobs), w_t, h_t, "mask")
            sfbo.use()
            ctx.disable(mgl.DEPTH_TEST)
            sfbo.viewport = (0, 0, ssize[0], ssize[1])
            sfbo.clear(0.0, 0.0, 0.0, 0.0)
            for j, (i, m) in enumerate(jobs):
                sfbo.viewport = (*sorig[j], w_t, h_t)
                P = self._proj(cameras[i].K, w_t, h_t, float(dx), float(dy))
                self._draw(self._cube_mask, self.prog_mask, P, T_c_w[i] @ T_w_b[m], None)
            buf = np.frombuffer(sfbo.read(components=1), dtype=np.uint8)
            buf = buf.reshape(ssize[1], ssize[0])
            for j, job in enumerate(jobs):
                sx, sy = sorig[j]
                tiles[job] = (buf[sy: sy + h_t, sx: sx + w_t], dx, dy)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.polygon_offset = prev_offset
        out = []
        for i, ob in enumerate(objs):
            x0, y0 = origins[i]
            tile = raw[y0: y0 + H, x0: x0 + W]
            depth = np.ascontiguousarray(tile[..., 0])
            inst = np.rint(tile[..., 1]).astype(np.int16) - 1
            sils: dict[int, np.ndarray] = {}
            boxes: dict[int, tuple[int, int, int, int] | None] = {}
            for m in ob if silhouettes else ():
                t = tiles.get((i, m))
                if t is None:       # behind the camera or outside the enlarged view
                    sils[m] = inst == m
                    boxes[m] = bop_bbox(sils[m])
                    continue
                big, dx, dy = t
                # the visible part belongs to the silhouette: the two rasterisations
                # (other viewport and projection for an enlarged tile) can split an edge
                # pixel whose centre lies on the edge differently; the union keeps
                # mask_visib inside mask (and the box holds both)
                vis = inst == m
                sils[m] = (big[dy: dy + H, dx: dx + W] > 127) | vis
                x, y, w, h = cv2.boundingRect(big)
                box = (x - dx, y - dy, w - 1, h - 1) if w > 0 else None
                vb = bop_bbox(vis)
                if vb is not None:
                    if box is None:
                        box = vb
                    else:
                        x0, y0 = min(box[0], vb[0]), min(box[1], vb[1])
                        x1 = max(box[0] + box[2], vb[0] + vb[2])
                        y1 = max(box[1] + box[3], vb[1] + vb[3])
                        box = (x0, y0, x1 - x0, y1 - y0)
                boxes[m] = box
            out.append(GeometryFrame(depth, inst, sils, boxes))
        return out

    def _occluder(self, d):
        """Vertex array of a distractor's mesh (``rendering.meshes.distractor_vertices``,
        the image pass's), built once per distinct distractor."""
        cache = self.__dict__.setdefault("_occ", {})
        if d not in cache:
            if len(cache) > 64:
                for vao, vbo in cache.values():
                    vao.release()
                    vbo.release()
                cache.clear()
            pos = np.ascontiguousarray(meshes.distractor_vertices(d)[:, :3])
            vbo = self.ctx.buffer(pos.tobytes())
            cache[d] = (self.ctx.vertex_array(self.prog, [(vbo, "3f", "in_pos")]), vbo)
        return cache[d][0]

    def _extent(self, K: np.ndarray, T_c_b: np.ndarray) -> str | None:
        """Where the cube's silhouette can be: None when it surely draws nothing in the
        enlarged (3W x 3H) view (all vertices behind the near plane, or all in front and
        projected beyond one side of it); "inside" when every vertex is in front and
        projects inside the image (its convex hull then too); else "enlarged"."""
        p = self._corners @ T_c_b[:3, :3].T + T_c_b[:3, 3]
        front = p[:, 2] > self.near_m
        if not np.any(front):
            return None
        if not np.all(front):
            return "enlarged"
        K = np.asarray(K, dtype=np.float64)
        u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 1] * p[:, 1] / p[:, 2] + K[0, 2]
        v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
        W, H = self.width, self.height
        if (np.all(u < -W - 0.5) or np.all(u > 2 * W - 0.5) or np.all(v < -H - 0.5)
                or np.all(v > 2 * H - 0.5)):
            return None
        if (u.min() >= -0.5 and u.max() <= W - 0.5 and v.min() >= -0.5
                and v.max() <= H - 0.5):
            return "inside"
        return "enlarged"

    def _draw(self, vao, prog, P: np.ndarray, T_c_x: np.ndarray, inst: float | None) -> None:
        prog["mvp"].write(gl.gl_mat4(P @ T_c_x))
        mv = prog.get("mv", None)
        if mv is not None:
            mv.write(gl.gl_mat4(T_c_x))
        if inst is not None:
            prog["inst"].value = inst
        vao.render(self._mgl.TRIANGLES)

    def render_scene(self, renderer, scene, silhouettes: bool = True) -> list[GeometryFrame]:
        """The pass for every camera of ``renderer`` in ``scene`` at the frame time: the
        same true camera poses (mounting errors included) and module poses as
        ``renderer.render(scene, t)`` (module-major, ``Renderer.cameras`` order)."""
        from .scene import module_pose

        edge = renderer.module.edge_m
        T_w_b = np.array([module_pose(s, edge) for s in scene.states()])
        K = renderer.intrinsics.K
        cams = [PassCamera(K, T_w_b[c.module] @ c.T_b_c_true, c.module)
                for c in renderer.cameras(scene)]
        return self.render(cams, T_w_b, silhouettes,
                           occluders=tuple(getattr(scene, "distractors", ())))

    def release(self) -> None:
        """Free the GL objects of this pass (the context stays)."""
        for fbo, *_ in self._fbos.values():
            fbo.release()
        self._fbos = {}
        for vao, vbo in self.__dict__.pop("_occ", {}).values():
            vao.release()
            vbo.release()
        for r in (self._cube, self._cube_mask, self._cube_vbo, self.prog, self.prog_mask):
            r.release()
        if self._table is not None:
            self._table.release()
            self._table_vbo.release()
