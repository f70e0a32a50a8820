"""The renderer: every camera of every module for one instant, in one call.

Per :meth:`Renderer.render` call:

1. Pass 1 (rasterise): for each camera and each exposure sub-instant, the table and
   the other modules are drawn through the camera's supersampled virtual pinhole
   (:func:`rendering.imaging.pinhole_cover`) into one tile of a single atlas
   framebuffer (24-bit depth; grayscale cameras write BT.601 luma into R8, colour
   cameras RGBA8). The
   observing module itself is not drawn for its own cameras (they sit on its faces,
   looking away from it).
2. One read-back of the atlas (one byte per texel for grayscale).
3. Image formation per camera on the CPU (:func:`rendering.imaging.form_image`):
   average the exposure sub-instants (motion blur), remap through OpenCV's
   distortion, vignetting, ``ss x ss`` box filter; then noise and quantisation with
   a generator spawned per camera (:func:`rendering.imaging.expose`).

GL resources (context, programs, textures, buffers, framebuffers, maps) are created
once and reused; only uniforms change between calls.

Determinism: the same scene, seed, time and config give the same bits, in any process.
Noise comes from ``SeedSequence(scene.seed, spawn_key=(2, round(t * 1e6)))`` spawned
per camera. The rasteriser's output depends (by <= a few DN at a few texture-filtered
pixels) on where a camera's tile sits in the atlas, which is a function of the number
of cameras, the tile size and the number of exposure instants only.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tpods_vision.config import bounds, choices
from tpods_vision.geometry import invert
from tpods_vision.vision.camera import CameraConfig, CameraIntrinsics
from tpods_vision.vision.frames import CameraFrame, FrameSet
from tpods_vision.vision.optics import OpticsConfig
from tpods_vision.vision.rig import (
    SIDE_FACES,
    TagSpec,
    camera_extrinsics,
    module_tags,
    perturbed_extrinsics,
    tag_corners_t,
)

from . import gl, meshes
from .imaging import (
    PinholeTile,
    ResampleMap,
    SensorConfig,
    expose,
    form_image,
    pinhole_cover,
    resample_map,
    undistort_normalised,
)
from .optics import form_image_optics, row_weights
from .scene import ModuleGeometry, SceneConfig, TableConfig, module_pose, propagate_planar
from .visibility import cameras_tags_visibility

#: largest pinhole atlas [texels] rendered in one pass (RGBA8 + depth: 8 bytes each)
ATLAS_MAX_PX = 40_000_000
# seed-sequence spawn keys (first element) of the parts of a render
_KEY_MOUNT, _KEY_NOISE, _KEY_TABLE = 1, 2, 3
# Anisotropic filtering off: on llvmpipe 16x anisotropy made an 8-camera QVGA render
# ~1.5x slower (the table is seen at grazing angles: 1.5 s vs 1.0 s, measured on an
# early version under heavy load); the supersampling box filter does its job instead.
ANISOTROPY = 1.0


@dataclass(frozen=True)
class RenderConfig:
    """Renderer settings (a ``[render]`` table: ``[render.camera]``, ``[render.sensor]``).

    Attributes
    ----------
    camera : CameraConfig or None
        Intrinsics of every camera (resolution mode, distortion on/off, or a
        calibration file): the *true* camera; frames carry the same intrinsics.
        ``None``: the module config's ``[camera]`` section.
    sensor : SensorConfig
        Image formation after rasterisation.
    supersample : int
        Sub-samples per output pixel along each axis (anti-aliasing box filter).
    msaa : int
        Multisample anti-aliasing samples of the raster (0: off). With
        ``supersample = 1`` it is the fast mode: geometry edges by MSAA, tag and table
        edges by trilinear texture filtering, distortion by bilinear remap (about 3x
        faster on llvmpipe; corners still within 0.1 px, images slightly softer).
    near_m, far_m : float
        Clip planes [m].
    tag_px_per_cell : int
        Texels per tag36h11 cell in the tag textures (mipmapped).
    quiet_zone_cells : int
        White border around each tag's black square [cells].
    optics : OpticsConfig
        Lens PSF (base sigma, defocus against depth) and rolling shutter
        (:mod:`tpods_vision.vision.optics`, rendered by :mod:`rendering.optics`); all
        off by default (the image formation is then unchanged, bit for bit).
    """

    camera: CameraConfig | None = None
    sensor: SensorConfig = SensorConfig()
    supersample: int = field(default=2, metadata=bounds(1, 8))
    msaa: int = field(default=0, metadata=choices(0, 2, 4))
    near_m: float = field(default=0.01, metadata=bounds(1e-4, 10.0))
    far_m: float = field(default=20.0, metadata=bounds(0.1, 1e4))
    tag_px_per_cell: int = field(default=16, metadata=bounds(1, 128))
    quiet_zone_cells: int = field(default=1, metadata=bounds(0, 4))
    optics: OpticsConfig = field(default_factory=OpticsConfig)

    def __post_init__(self) -> None:
        if self.optics.needs_depth and self.msaa:
            raise ValueError("optics.defocus needs msaa = 0 (the depth of a multisampled "
                             "raster is not resolved; use supersample instead)")

    @classmethod
    def load(cls, path: str | Path | None = None) -> RenderConfig:
        """The ``[render]`` section: code defaults < ``configs/module.toml`` < ``path``."""
        from tpods_vision.module_config import load_section

        return load_section(cls, "render", path)


@dataclass(frozen=True)
class RenderResult:
    """Images and ground truth of one instant.

    Attributes
    ----------
    images : dict[str, numpy.ndarray]
        Keyed by camera name "m{k}/{face}"; uint8 (H, W) grayscale or (H, W, 3) RGB.
    frameset : FrameSet
        The same images as a :class:`tpods_vision.vision.frames.FrameSet` (with ``truth``).
    truth : dict
        JSON-serialisable ground truth (see :meth:`Renderer.render`).
    """

    images: dict[str, np.ndarray]
    frameset: FrameSet
    truth: dict


@dataclass
class _Camera:
    name: str
    module: int
    face: str
    T_b_c_true: np.ndarray
    T_b_c_nominal: np.ndarray


def _intrinsics_dict(intr: CameraIntrinsics) -> dict:
    return {"width": intr.width, "height": intr.height, "fx": intr.fx, "fy": intr.fy,
            "cx": intr.cx, "cy": intr.cy, "dist": list(intr.dist)}


def _grid(n: int, w: int, h: int, max_size: int) -> tuple[int, int]:
    """Columns and rows of a near-square atlas of ``n`` tiles of w x h within max_size."""
    gx = max(1, min(n, int(np.ceil(np.sqrt(n * h / w)))))
    gx = min(gx, max(1, max_size // w))
    gy = int(np.ceil(n / gx))
    if gy * h > max_size:
        raise ValueError(f"{n} tiles of {w}x{h} px do not fit a {max_size}^2 texture; "
                         "lower supersample or blur_samples_max")
    return gx, gy


_GL_FNS: dict = {}


def _gl_proc(name: str, *argtypes):
    """The GL function ``name`` as a ctypes function of ``argtypes`` returning void
    (from ``eglGetProcAddress``: the context is EGL's), cached; None where it cannot
    be had. A ctypes foreign call releases the GIL for its duration."""
    key = (name, argtypes)
    fn = _GL_FNS.get(key, 0)
    if fn == 0:
        fn = None
        try:
            import ctypes

            egl = ctypes.CDLL("libEGL.so.1")
            egl.eglGetProcAddress.restype = ctypes.c_void_p
            egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
            addr = egl.eglGetProcAddress(name.encode())
            if addr:
                fn = ctypes.CFUNCTYPE(None, *argtypes)(addr)
        except (OSError, AttributeError):
            fn = None
        _GL_FNS[key] = fn
    return fn


def _gl_call_without_gil(name: str) -> None:
    """``glFlush`` / ``glFinish`` through ctypes with the GIL released (foreign calls
    drop it; moderngl's blocking read-back keeps it), so Python threads (the closed
    loop's detection of the previous epoch) run while llvmpipe rasterises on its own
    threads (:func:`_gl_proc`); where the function cannot be had it is a no-op (the
    read-back then waits as before). Changes no pixel."""
    fn = _gl_proc(name)
    if fn is not None:
        fn()


def _gl_draw_fns():
    """(glUseProgram, glBindVertexArray, glDrawArrays) through ctypes
    (:func:`_gl_proc`); None where one cannot be had."""
    import ctypes

    u, i = ctypes.c_uint, ctypes.c_int
    fns = (_gl_proc("glUseProgram", u), _gl_proc("glBindVertexArray", u),
           _gl_proc("glDrawArrays", u, i, i))
    return None if None in fns else fns


_GL_TRIANGLES = 0x0004


def _render_without_gil(vao, prog, first: int, count: int) -> None:
    """``vao.render(TRIANGLES, vertices=count, first=first)`` with the GIL released.

    moderngl's ``VertexArray.render`` (non-indexed, one instance) is ``glUseProgram``
    (the vertex array's program), ``glBindVertexArray``, ``glDrawArraysInstanced(mode,
    first, count, 1)``; it keeps the GIL, and on llvmpipe the draw call itself runs the
    vertex shader and bins the triangles on the calling thread (~0.15 ms a draw, 15 a
    frame), time in which the closed loop's detection thread could not run Python.
    The same GL calls here through ctypes, which drops the GIL: the same commands, the
    same pixels (tests/test_speed_overlap.py compares the images bit for bit); where
    the functions cannot be had, moderngl's call."""
    fns = _gl_draw_fns() if Renderer.draw_without_gil else None
    if fns is None or vao.index_buffer is not None:
        vao.render(_GL_TRIANGLES, vertices=count, first=first)
        return
    use, bind, draw = fns
    use(prog.glo)
    bind(vao.glo)
    draw(_GL_TRIANGLES, first, count)


_GL_READ = {1: 0x1903, 3: 0x1907}        # GL_RED, GL_RGB by component count


def _read_without_gil(read_fbo, bound_fbo, nc: int, viewport: tuple):
    """``read_fbo.read(components=nc, viewport=viewport)`` (uint8) with the GIL
    released, into a (h, w, nc) uint8 array: what moderngl's read does
    (``glBindFramebuffer``, ``glReadBuffer(GL_COLOR_ATTACHMENT0)``,
    ``glPixelStorei(GL_PACK_ALIGNMENT, 1)``, ``glReadPixels(x, y, w, h, format,
    GL_UNSIGNED_BYTE)``) through ctypes, which drops the GIL for the copy (llvmpipe:
    ~3 MB a frame, 0.2-1 ms), then the framebuffer moderngl has bound is bound again.
    The same pixels (tests/test_speed_overlap.py); moderngl's read (bytes) where the
    functions cannot be had or with ``Renderer.draw_without_gil`` off."""
    import ctypes

    u, i, p = ctypes.c_uint, ctypes.c_int, ctypes.c_void_p
    fns = (_gl_proc("glBindFramebuffer", u, u), _gl_proc("glReadBuffer", u),
           _gl_proc("glPixelStorei", u, i), _gl_proc("glReadPixels", i, i, i, i, u, u, p))
    if not Renderer.draw_without_gil or None in fns or nc not in _GL_READ:
        return read_fbo.read(components=nc, viewport=viewport)
    bind, read_buffer, store, read_pixels = fns
    x, y, w, h = viewport
    out = np.empty((h, w, nc), dtype=np.uint8)
    GL_FRAMEBUFFER, GL_COLOR_ATTACHMENT0, GL_PACK_ALIGNMENT = 0x8D40, 0x8CE0, 0x0D05
    bind(GL_FRAMEBUFFER, read_fbo.glo)
    read_buffer(GL_COLOR_ATTACHMENT0)
    store(GL_PACK_ALIGNMENT, 1)
    read_pixels(x, y, w, h, _GL_READ[nc], 0x1401, out.ctypes.data)   # GL_UNSIGNED_BYTE
    bind(GL_FRAMEBUFFER, bound_fbo.glo)
    return out


def _finish_gl_without_gil() -> None:
    """Wait for the GL queue without the GIL (:func:`_gl_call_without_gil`)."""
    _gl_call_without_gil("glFinish")


_OPTICS_MAPS: dict = {}


def _optics_maps(intr: CameraIntrinsics, ss: int, vignetting: float
                 ) -> tuple[PinholeTile, ResampleMap, tuple]:
    """Pinhole tile, distortion / vignetting map (read-only arrays) and normalised
    cover of a lens, computed once per process for the last few lenses: the map
    undistorts every sub-sample (1.2 M points at QVGA x 2: ~0.5 s, most of a closed
    loop's set-up) and depends on (intrinsics, supersample, vignetting) only, so
    every renderer of the same lens in a process (a campaign's runs, eval.py's)
    shares the same arrays (the same bits: the same function of the same key)."""
    key = (intr, int(ss), float(vignetting))
    hit = _OPTICS_MAPS.get(key)
    if hit is None:
        tile = pinhole_cover(intr, ss)
        rmap = resample_map(intr, tile, vignetting)
        for a in (rmap.map1, rmap.map2, rmap.vignette):
            if a is not None:
                a.flags.writeable = False
        # normalised extent of the tile (texel edges), for visibility checks
        cover = ((-0.5 - tile.cx) / tile.fx, (tile.width - 0.5 - tile.cx) / tile.fx,
                 (-0.5 - tile.cy) / tile.fy, (tile.height - 0.5 - tile.cy) / tile.fy)
        hit = (tile, rmap, cover)
        if len(_OPTICS_MAPS) >= 4:      # (datasets draw a lens per camera: bounded)
            _OPTICS_MAPS.pop(next(iter(_OPTICS_MAPS)))
        _OPTICS_MAPS[key] = hit
    return hit


_TABLE_IMAGES: dict = {}


def _table_image(table) -> np.ndarray:
    """The table texture of a TableConfig (uint8, read-only), generated once per process
    (it depends on the table config only; ~0.2 s at 2048 px)."""
    img = _TABLE_IMAGES.get(table)
    if img is None:
        rng = np.random.default_rng(np.random.SeedSequence(table.texture_seed,
                                                           spawn_key=(_KEY_TABLE,)))
        img = meshes.table_texture(table, rng)
        img.flags.writeable = False
        if len(_TABLE_IMAGES) >= 2:
            _TABLE_IMAGES.pop(next(iter(_TABLE_IMAGES)))
        _TABLE_IMAGES[table] = img
    return img


class _PrefetchedRng:
    """A frame's noise generator whose first ``standard_normal(shape, float32)`` draw
    was made ahead (:meth:`Renderer._prefetch_next`) from a generator of the same seed:
    that call returns the array; any other use first makes the same draw on the real
    generator (discarded), so every later number is the one it would have been."""

    def __init__(self, rng: np.random.Generator, future: Future, shape: tuple):
        self._rng, self._future, self._shape = rng, future, shape
        self._state = "ahead"          # "ahead": the first draw not taken yet

    def standard_normal(self, size=None, dtype=np.float64, out=None):
        if self._state == "ahead" and out is None and size is not None \
                and tuple(np.atleast_1d(size)) == self._shape \
                and np.dtype(dtype) == np.float32:
            self._state = "taken"
            return self._future.result()
        return self._real().standard_normal(size, dtype=dtype, out=out)

    def _real(self) -> np.random.Generator:
        if self._state == "taken":     # the real generator catches up with the taken draw
            self._rng.standard_normal(self._shape, dtype=np.float32)
        self._state = "real"
        return self._rng

    def __getattr__(self, name: str):
        return getattr(self._real(), name)


class DeferredRender:
    """A render whose rasterisation is done and whose images are forming on the
    renderer's pool (:meth:`Renderer.render_deferred`). ``result()`` (any thread, once)
    waits for them: the :class:`RenderResult`; ``timing`` then holds its stages
    (``form_wait_s``: the wait in ``result()``)."""

    def __init__(self, renderer: Renderer, job: tuple):
        self._renderer, self._job = renderer, job
        self.timing: dict[str, float] = job[5]
        self._result: RenderResult | None = None

    def result(self) -> RenderResult:
        if self._result is None:
            self._result = self._renderer._finish(self._job, record=False)
            self._job = None
        return self._result


class Renderer:
    """Offscreen renderer of all module cameras (moderngl, standalone EGL context).

    Parameters
    ----------
    render_cfg : RenderConfig, optional
        Default: ``RenderConfig.load()`` (the ``[render]`` section of the shipped
        ``configs/module.toml`` over the code defaults).
    module_cfg : ModuleConfig, ModuleGeometry or path to a module TOML file, optional
        Cube size, rig (camera placement, tag layout) and ``[camera]``, the same for
        every module (default: ``load_module_config()``, the shipped
        ``configs/module.toml``).

    Raises
    ------
    rendering.gl.EGLUnavailableError
        If no EGL context can be created (the message lists the system packages).
    """

    #: reuse the radiance of cameras whose view is provably unchanged
    #: (:meth:`_still_cameras`; the same bits either way; False: always draw)
    reuse_still: bool = True
    #: draw the next frame's sensor noise ahead at a regular cadence (same bits)
    prefetch_noise: bool = True
    #: :meth:`prepare` builds the one-off resources (False: a no-op, the first render
    #: builds them, as before; the same bits)
    prepare_resources: bool = True
    #: issue the draw calls through ctypes with the GIL released
    #: (:func:`_render_without_gil`; the same pixels; False: moderngl's render)
    draw_without_gil: bool = True

    def __init__(self, render_cfg: RenderConfig | None = None,
                 module_cfg: ModuleGeometry | str | Path | None = None):
        import moderngl

        from tpods_vision.module_config import load_module_config

        self.cfg = render_cfg or RenderConfig.load()
        if module_cfg is None or isinstance(module_cfg, (str, Path)):
            module_cfg = load_module_config(module_cfg)
        cam_cfg = self.cfg.camera
        if isinstance(module_cfg, ModuleGeometry):
            self.module = module_cfg
        else:  # tpods_vision.module_config.ModuleConfig
            self.module = ModuleGeometry(params=module_cfg.module, rig=module_cfg.rig)
            cam_cfg = cam_cfg or module_cfg.camera
        self.camera_cfg: CameraConfig = cam_cfg or CameraConfig()
        self.intrinsics: CameraIntrinsics = self.camera_cfg.intrinsics()
        self.ctx = gl.get_context()
        self._mgl = moderngl
        ctx = self.ctx
        self.max_tex = int(ctx.info["GL_MAX_TEXTURE_SIZE"])
        self.prog_scene = ctx.program(vertex_shader=gl.SCENE_VS, fragment_shader=gl.SCENE_FS)
        self.prog_plane = ctx.program(vertex_shader=gl.PLANE_VS, fragment_shader=gl.PLANE_FS)
        self.prog_scene["tags"] = 0
        self.prog_plane["tex"] = 0
        self._optics: dict[tuple, tuple[PinholeTile, object, tuple]] = {}
        self._atlases: dict[tuple, tuple] = {}
        self._modules: list[tuple] = []   # per module: (vao, n_cube, n_total, tags, vbo)
        self._body_albedo = -1.0
        self._tag_tex = None
        self._n_tag_modules = 0
        self._table_key = None
        self._table = None
        self.tile, self._rmap, self.cover_xy = self._optics_for(self.intrinsics)
        self._still: dict[int, tuple] = {}
        self._cameras: dict[tuple, tuple] = {}
        self._noise_keys: list[int] = []
        self._inflight: list[Future] = []    # a deferred render's image formation
        self._prefetch: tuple | None = None
        #: whether the last render took its sensor noise drawn ahead
        self.last_prefetched = False
        self.last_still: tuple[str, ...] = ()
        self._pool = ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)),
                                        thread_name_prefix="tpods-render")
        #: wall time of the last render's stages [s]: gl_s (rasterise + read back),
        #: truth_s, form_wait_s (waiting for distortion, blur, vignetting and noise
        #: after the truth was done); and blur_instants
        self.last_timing: dict[str, float] = {}
        # the default table's texture now (one-off, ~0.3 s at 2048 px with its mipmaps)
        # rather than in the first render; another table is built when a scene has it
        self._ensure_table(TableConfig())

    # ----------------------------------------------------------------- resources
    def prepare(self, scene: SceneConfig) -> None:
        """Build now what the first :meth:`render` of ``scene`` would build on the way:
        the module meshes and tag textures (``_ensure_modules``: the tag array's
        mipmaps, ~60 ms), the table and distractors, the single-instant atlas of all
        its cameras, and the compiled image-formation kernels (``rendering._kernels``:
        numba's cached machine code is loaded at a function's first call, ~0.3 s of
        the first frame's wall time in a fresh process, in the pool threads). Changes
        no pixel: every one of them is built once and reused, whether here or in the
        first render (tested). A closed loop calls it while it is set up, so that its
        first control steps do not pay for them (``RenderedFrameSource.from_poses``)."""
        if not self.prepare_resources:
            return
        self._ensure_modules(len(scene.modules), scene.body_albedo)
        self._ensure_table(scene.table)
        self._ensure_distractors(getattr(scene, "distractors", ()))
        color = self.cfg.sensor.color != "gray"
        self._atlas(len(self.cameras(scene)), self.tile, color)
        if not self.cfg.optics.active:
            shape = (self.tile.height, self.tile.width) + ((3,) if color else ())
            # the kernels' first call (the same argument types as a frame's): a blank
            # tile through the image formation and a throwaway generator's sensor
            rad = form_image([np.zeros(shape, dtype=np.uint8)], self._rmap)
            expose(rad, self.cfg.sensor, np.random.default_rng(0))

    def _optics_for(self, intr: CameraIntrinsics) -> tuple[PinholeTile, ResampleMap, tuple]:
        """Pinhole tile, distortion/vignetting map and normalised cover for intrinsics."""
        key = (intr, self.cfg.supersample, self.cfg.sensor.vignetting)
        if key not in self._optics:
            self._optics[key] = _optics_maps(*key)
        return self._optics[key]

    def _atlas(self, n_tiles: int, tile: PinholeTile, color: bool) -> tuple:
        """(draw framebuffer, read framebuffer, tile origins, size) of an atlas of
        ``n_tiles`` pinhole tiles (R8 for grayscale, RGBA8 for colour); with MSAA the
        draw framebuffer is multisampled and resolved into the read framebuffer."""
        key = (n_tiles, tile.width, tile.height, self.cfg.msaa, color)
        if key not in self._atlases:
            ctx = self.ctx
            gx, gy = _grid(n_tiles, tile.width, tile.height, self.max_tex)
            size = (gx * tile.width, gy * tile.height)
            samples = self.cfg.msaa if self.cfg.msaa > 1 else 0
            nc = 4 if color else 1
            col = ctx.renderbuffer(size, nc, samples=samples)
            depth = ctx.depth_renderbuffer(size, samples=samples)
            draw = ctx.framebuffer(color_attachments=[col], depth_attachment=depth)
            read = draw
            if samples:
                read = ctx.framebuffer(color_attachments=[ctx.renderbuffer(size, nc)])
            origins = [((i % gx) * tile.width, (i // gx) * tile.height)
                       for i in range(n_tiles)]
            self._atlases[key] = (draw, read, origins, size)
        return self._atlases[key]

    def _ensure_modules(self, n: int, body_albedo: float) -> None:
        """Meshes and tag textures for modules 0 .. n-1 (built once, grown on demand)."""
        ctx, mgl = self.ctx, self._mgl
        if n > self._n_tag_modules:
            ids = []
            for k in range(n):
                ids += [t.tag_id for t in module_tags(k, self.module.rig, self.module.edge_m)]
            layers = meshes.tag_layers(ids, self.cfg.tag_px_per_cell, self.cfg.quiet_zone_cells,
                                       family=getattr(self.module, "tag_family", "tag36h11"))
            rgb = np.repeat(layers[..., None], 3, axis=-1)
            if self._tag_tex is not None:
                self._tag_tex.release()
            tex = ctx.texture_array((layers.shape[2], layers.shape[1], layers.shape[0]), 3,
                                    rgb.tobytes())
            tex.build_mipmaps()
            tex.filter = (mgl.LINEAR_MIPMAP_LINEAR, mgl.LINEAR)
            tex.repeat_x = tex.repeat_y = False
            tex.anisotropy = ANISOTROPY
            self._tag_tex = tex
            self._n_tag_modules = n
            self._tag_layer = {tid: i + 1 for i, tid in enumerate(ids)}
            self._release_modules()
        if len(self._modules) < n or self._body_albedo != body_albedo:
            self._release_modules()
            for k in range(n):
                tags = module_tags(k, self.module.rig, self.module.edge_m)
                verts, n_cube = meshes.module_vertices(
                    tags, [self._tag_layer[t.tag_id] for t in tags], self.module.edge_m,
                    body_albedo, self.cfg.quiet_zone_cells,
                    leds=getattr(self.module, "leds", ()),
                    cells=meshes.FAMILY_CELLS[getattr(self.module, "tag_family", "tag36h11")])
                vbo = ctx.buffer(verts.tobytes())
                vao = ctx.vertex_array(self.prog_scene, [(vbo, "3f 3f 2f 1f 1f", "in_pos",
                                                          "in_nrm", "in_uv", "in_layer",
                                                          "in_albedo")])
                self._modules.append((vao, n_cube, len(verts), tags, vbo))
            self._body_albedo = body_albedo

    def _release_modules(self) -> None:
        for vao, *_, vbo in self._modules:
            vao.release()
            vbo.release()
        self._modules = []

    def _ensure_table(self, table: TableConfig) -> None:
        key = table                # the texture depends on the table config only
        if self._table_key == key:
            return
        ctx, mgl = self.ctx, self._mgl
        if self._table is not None:
            for r in self._table:
                r.release()
        img = _table_image(table)
        tex = ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes())
        tex.build_mipmaps()
        # mip-nearest: ~1/3 cheaper than trilinear on llvmpipe, where the table is most
        # of the rasterised pixels; level pops are invisible in this low-contrast texture
        tex.filter = (mgl.LINEAR_MIPMAP_NEAREST, mgl.LINEAR)
        tex.anisotropy = ANISOTROPY
        vbo = ctx.buffer(meshes.table_vertices(table.size_m).tobytes())
        vao = ctx.vertex_array(self.prog_plane, [(vbo, "3f 3f 2f", "in_pos", "in_nrm",
                                                  "in_uv")])
        self._table = (tex, vbo, vao)
        self._table_key = key

    # ----------------------------------------------------------------- cameras
    def cameras(self, scene: SceneConfig) -> list[_Camera]:
        """Cameras of the scene, module-major, faces in ``rig.SIDE_FACES`` order.

        True extrinsics carry mounting errors drawn (if the rig asks for them) from
        ``SeedSequence(scene.seed, spawn_key=(1, k, j))``: fixed for a scene (so the
        list is built once per rig, seed and module count; a new list of the same
        records each call).
        """
        key = (self.module, len(scene.modules), int(scene.seed))
        try:
            hit = self._cameras.get(key)
        except TypeError:       # an unhashable rig field: built every time
            key, hit = None, None
        if hit is not None:
            return list(hit)
        cams = self._build_cameras(scene)
        if key is not None:
            if len(self._cameras) >= 8:
                self._cameras.pop(next(iter(self._cameras)))
            self._cameras[key] = tuple(cams)
        return cams

    def _build_cameras(self, scene: SceneConfig) -> list[_Camera]:
        rig = self.module.rig
        cams = []
        for k in range(len(scene.modules)):
            for j, face in enumerate(SIDE_FACES):
                T_nom = camera_extrinsics(face, rig, self.module.edge_m)
                T_true = T_nom
                if rig.mount_error_deg > 0 or rig.mount_error_mm > 0:
                    rng = np.random.default_rng(
                        np.random.SeedSequence(scene.seed, spawn_key=(_KEY_MOUNT, k, j)))
                    T_true = perturbed_extrinsics(T_nom, rig, rng)
                cams.append(_Camera(f"m{k}/{face}", k, face, T_true, T_nom))
        return cams

    def _blur_instants(self, scene: SceneConfig, cams: list[_Camera],
                       poses0: np.ndarray) -> np.ndarray:
        """Exposure sub-instant offsets [s] from the frame time (midpoint rule).

        Their number follows the largest image motion over the exposure of any cube
        vertex of another module inside a camera's field of view (pinhole estimate, f
        times the change of normalised coordinates): ``n = ceil(motion /
        blur_step_px)``, clipped to [1, blur_samples_max]. The table is not counted:
        its texture is low-contrast, and a moving observer's blur of it is small at
        the modules' speeds (a few cm/s, a few deg/s).
        """
        s = self.cfg.sensor
        if not s.motion_blur or s.exposure_s <= 0 or s.blur_samples_max == 1:
            return np.zeros(1)
        states = scene.states()
        if not np.any(states[:, 3:]):
            return np.zeros(1)
        half = s.exposure_s / 2
        worst = self._motion_px(scene, cams, -half, half)
        n = int(np.clip(np.ceil(worst / s.blur_step_px), 1, s.blur_samples_max))
        return ((np.arange(n) + 0.5) / n - 0.5) * s.exposure_s

    def _rs_instants(self, scene: SceneConfig, cams: list[_Camera]
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Rolling shutter: instant offsets [s] and row weights (H, n).

        The instants span every row's capture time plus half the exposure on each
        side (when motion blur is on), uniformly, enough of them that consecutive
        instants move any module vertex by at most ``rolling_shutter.step_px`` px
        (at least 2, at most ``samples_max``; a static scene: one).
        """
        rs = self.cfg.optics.rolling_shutter
        s = self.cfg.sensor
        H = self.intrinsics.height
        lo, hi = rs.readout_span_s(H)
        e = s.exposure_s if (s.motion_blur and s.exposure_s > 0) else 0.0
        a, b = lo - e / 2, hi + e / 2
        states = scene.states()
        row_t = rs.row_offsets_s(np.arange(H, dtype=np.float64), H)
        if not np.any(states[:, 3:]) or b - a <= 0:
            return np.zeros(1), np.ones((H, 1))
        worst = self._motion_px(scene, cams, a, b)
        n = int(np.clip(np.ceil(worst / rs.step_px) + 1, 2, rs.samples_max))
        taus = np.linspace(a, b, n)
        return taus, row_weights(row_t, taus, e)

    def _motion_px(self, scene: SceneConfig, cams: list[_Camera], dt0: float,
                   dt1: float) -> float:
        """Largest image motion [px] between offsets dt0 and dt1 (see _blur_instants)."""
        states = scene.states()
        h = self.module.edge_m / 2
        cube = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
        T0 = np.array([module_pose(propagate_planar(st, dt0)[0], 2 * h) for st in states])
        T1 = np.array([module_pose(propagate_planar(st, dt1)[0], 2 * h) for st in states])
        f = max(self.intrinsics.fx, self.intrinsics.fy)
        x0, x1, y0, y1 = self.cover_xy
        worst = 0.0
        for cam in cams:
            Tc0 = invert(T0[cam.module] @ cam.T_b_c_true)
            Tc1 = invert(T1[cam.module] @ cam.T_b_c_true)
            for m in range(len(states)):
                if m == cam.module:
                    continue
                p0 = cube @ (Tc0 @ T0[m])[:3, :3].T + (Tc0 @ T0[m])[:3, 3]
                p1 = cube @ (Tc1 @ T1[m])[:3, :3].T + (Tc1 @ T1[m])[:3, 3]
                ok = (p0[:, 2] > self.cfg.near_m) & (p1[:, 2] > self.cfg.near_m)
                if not np.any(ok):
                    continue
                q0, q1 = p0[ok, :2] / p0[ok, 2:], p1[ok, :2] / p1[ok, 2:]
                # only vertices inside the rendered field of view (either instant) count
                inside = np.zeros(len(q0), dtype=bool)
                for q in (q0, q1):
                    inside |= ((q[:, 0] >= x0) & (q[:, 0] <= x1) & (q[:, 1] >= y0)
                               & (q[:, 1] <= y1))
                if not np.any(inside):
                    continue
                d = q0[inside] - q1[inside]
                worst = max(worst, f * float(np.max(np.linalg.norm(d, axis=1))))
        # the observer's own yaw sweeps the whole view (table included): a static point
        # at normalised x moves by r T f (1 + x^2) px
        x_edge = max(abs(x0), abs(x1))
        return max(worst, float(np.max(np.abs(states[:, 5]))) * (dt1 - dt0) * f
                   * (1.0 + x_edge**2))

    # ----------------------------------------------------------------- drawing
    def _set_light(self, prog, light: tuple) -> None:
        """Light uniforms: (direction, ambient, directional[, RGB colour: white])."""
        direction, ambient, directional = light[:3]
        prog["light_dir"].value = tuple(float(v) for v in direction)
        prog["ambient"].value = float(ambient)
        prog["directional"].value = float(directional)
        rgb = light[3] if len(light) > 3 else (1.0, 1.0, 1.0)
        prog["light_rgb"].value = tuple(float(v) for v in rgb)

    def _ensure_distractors(self, distractors: tuple) -> None:
        """Vertex arrays of the scene's distractor objects (rebuilt when they change)."""
        if getattr(self, "_distractor_key", ()) == distractors:
            return
        for vao, vbo, _ in getattr(self, "_distractors", []):
            vao.release()
            vbo.release()
        self._distractors = []
        for d in distractors:
            vbo = self.ctx.buffer(meshes.distractor_vertices(d).tobytes())
            vao = self.ctx.vertex_array(self.prog_scene, [(vbo, "3f 3f 2f 1f 1f", "in_pos",
                                                           "in_nrm", "in_uv", "in_layer",
                                                           "in_albedo")])
            self._distractors.append((vao, vbo, d.T_w_d()))
        self._distractor_key = distractors

    def _draw_scene(self, P: np.ndarray, T_c_w: np.ndarray, T_w_bs: np.ndarray,
                    skip_module: int, scene: SceneConfig) -> None:
        """Draw the table and all modules but ``skip_module`` into the current viewport."""
        PV = P @ T_c_w
        # The table first, without depth test or depth writes, then the modules with
        # the depth test. Exact here: cameras and modules are above the table plane
        # (planar motion on it), so the table hides nothing; a pixel where a module
        # covers the table is overwritten by the module as before (where the table was
        # drawn last and failed the depth test). It spares the table, most of the
        # shaded texels, every depth read and write (llvmpipe).
        mgl = self._mgl
        # camera centre height above the table: -(R_c_w^T t_c_w)_z
        above = -(T_c_w[:3, :3].T @ T_c_w[:3, 3])[2] > 0.0
        depth_writes = above and self.cfg.optics.needs_depth
        if depth_writes:
            # the defocus PSF needs the table's depth: depth test passing always
            # (writes depth, hides nothing, as the untested draw)
            self.ctx.depth_func = "1"
        elif above:
            self.ctx.disable(mgl.DEPTH_TEST)
        # (a camera at or below the table plane: the table depth-tested like the rest)
        self.ctx.polygon_offset = (0.0, 0.0)
        tex, _, vao = self._table
        tex.use(0)
        self.prog_plane["mvp"].write(gl.gl_mat4(PV))
        self.prog_plane["R_w_b"].write(gl.gl_mat3(np.eye(3)))
        self.prog_plane["two_sided"].value = 0.0
        _render_without_gil(vao, self.prog_plane, 0, vao.vertices)
        if depth_writes:
            self.ctx.depth_func = "<"      # GL_LESS, the default the modules use
        self.ctx.enable(mgl.DEPTH_TEST)
        self._tag_tex.use(0)
        for k, (mvao, n_cube, n_tot, *_) in enumerate(self._modules[: len(T_w_bs)]):
            if k == skip_module:
                continue
            self.prog_scene["mvp"].write(gl.gl_mat4(PV @ T_w_bs[k]))
            self.prog_scene["R_w_b"].write(gl.gl_mat3(T_w_bs[k][:3, :3]))
            self.ctx.polygon_offset = (0.0, 0.0)
            _render_without_gil(mvao, self.prog_scene, 0, n_cube)
            # tags are coplanar with the cube faces: pull them forward in depth only
            # (geometry unchanged, so their corners stay exactly where projected)
            self.ctx.polygon_offset = (-1.0, -4.0)
            _render_without_gil(mvao, self.prog_scene, n_cube, n_tot - n_cube)
        self.ctx.polygon_offset = (0.0, 0.0)
        for dvao, _, T_w_d in getattr(self, "_distractors", ()):   # objects on the table
            self.prog_scene["mvp"].write(gl.gl_mat4(PV @ T_w_d))
            self.prog_scene["R_w_b"].write(gl.gl_mat3(T_w_d[:3, :3]))
            _render_without_gil(dvao, self.prog_scene, 0, dvao.vertices)

    def _form(self, n_cams: int, blur_n: int, draw, intr: CameraIntrinsics,
              sensor: SensorConfig, rngs: list, background: float,
              light: tuple[np.ndarray, float, float],
              weights: np.ndarray | None = None,
              slots: Sequence[int] | None = None, keep=None,
              before_read=None) -> list[Future]:
        """Rasterise ``n_cams`` cameras x ``blur_n`` sub-instants into the atlas, read it
        back once and queue the image formation (futures of the images, in order).
        ``draw(c, k, P)`` draws camera c, sub-instant k with projection P into the
        current viewport; ``light`` is (unit direction
        towards the light, ambient, directional). Cameras are split into groups when
        the atlas would exceed ``ATLAS_MAX_PX`` texels (many blur instants at VGA).
        ``weights`` (H, blur_n): rolling-shutter row weights of the instants (None:
        a global shutter, the instants averaged over the exposure).
        ``slots`` (increasing indices into the ``n_cams`` cameras; None: all): draw and
        form only these, each in the atlas tile it has in the full layout (so its
        image is the same bits as in a render of all cameras); futures in their order.
        ``keep(c, radiance)``: called with each camera's radiance before the sensor
        (global shutter without lens optics only; :meth:`_still_cameras`).
        ``before_read()``: called once the first atlas' draws are flushed to the
        rasteriser, before waiting for it (CPU work that overlaps the raster)."""
        tile = self._optics_for(intr)[0]
        per_cam = blur_n * tile.width * tile.height
        group = max(1, min(n_cams, ATLAS_MAX_PX // max(per_cam, 1)))
        if group >= n_cams:
            return self._form_group(n_cams, blur_n, draw, intr, sensor, rngs, background,
                                    light, weights, slots, keep, before_read)
        want = range(n_cams) if slots is None else slots
        futures: list[Future] = []
        gl_s = 0.0
        for c0 in range(0, n_cams, group):
            n = min(group, n_cams - c0)
            sub = [c - c0 for c in want if c0 <= c < c0 + n]
            if not sub:
                continue

            def draw_g(c: int, k: int, P: np.ndarray, c0: int = c0) -> None:
                draw(c0 + c, k, P)

            keep_g = None if keep is None else \
                (lambda c, rad, c0=c0: keep(c0 + c, rad))
            futures += self._form_group(n, blur_n, draw_g, intr, sensor, rngs[c0: c0 + n],
                                        background, light, weights, sub, keep_g,
                                        before_read)
            before_read = None
            gl_s += self.last_timing["gl_s"]
        self.last_timing["gl_s"] = gl_s
        return futures

    def _form_group(self, n_cams: int, blur_n: int, draw, intr: CameraIntrinsics,
                    sensor: SensorConfig, rngs: list, background: float,
                    light: tuple[np.ndarray, float, float],
                    weights: np.ndarray | None = None,
                    slots: Sequence[int] | None = None, keep=None,
                    before_read=None) -> list[Future]:
        """One atlas pass of :meth:`_form`: rasterise and read back now; the image
        formation of each camera is queued on the thread pool (futures returned).
        ``slots``: only these cameras (their full-layout tiles; the read-back covers
        the bounding box of their tiles)."""
        slots = list(range(n_cams)) if slots is None else list(slots)
        t0 = time.perf_counter()
        ctx, mgl = self.ctx, self._mgl
        tile, rmap, _ = self._optics_for(intr)
        color = sensor.color != "gray"
        scene_fbo, read_fbo, origins, size = self._atlas(n_cams * blur_n, tile, color)
        P = gl.projection_from_intrinsics(tile.fx, tile.fy, tile.cx, tile.cy, tile.width,
                                          tile.height, self.cfg.near_m, self.cfg.far_m)
        scene_fbo.use()
        ctx.enable_only(mgl.DEPTH_TEST)
        scene_fbo.viewport = (0, 0, size[0], size[1])
        # the whole atlas (a clear of the drawn tiles only, by scissor, was measured
        # slower on llvmpipe: 16 vs 14 ms of its CPU per render of 5 tiles)
        scene_fbo.clear(background, background, background, 1.0, depth=1.0)
        for prog in (self.prog_scene, self.prog_plane):
            self._set_light(prog, light)
            prog["gray"].value = 0 if color else 1
        for c in slots:
            for k in range(blur_n):
                x0, y0 = origins[c * blur_n + k]
                scene_fbo.viewport = (x0, y0, tile.width, tile.height)
                draw(c, k, P)
        nc = 3 if color else 1
        if read_fbo is not scene_fbo:
            ctx.copy_framebuffer(read_fbo, scene_fbo)      # MSAA resolve (box filter)
        if before_read is not None:
            _gl_call_without_gil("glFlush")     # the rasteriser starts on the queue
            before_read()
        _finish_gl_without_gil()
        # read back the bounding box of the drawn tiles (all of them: the whole atlas)
        used = [origins[c * blur_n + k] for c in slots for k in range(blur_n)]
        bx0, by0 = min(o[0] for o in used), min(o[1] for o in used)
        bx1 = max(o[0] for o in used) + tile.width
        by1 = max(o[1] for o in used) + tile.height
        if len(slots) == n_cams:
            bx0, by0, bx1, by1 = 0, 0, size[0], size[1]
        bw, bh = bx1 - bx0, by1 - by0
        raw = _read_without_gil(read_fbo, scene_fbo, nc, (bx0, by0, bw, bh))
        optics = self.cfg.optics
        depth = None
        if optics.needs_depth:
            # window depth of every texel (msaa is 0 here: RenderConfig checks it)
            draw_depth = scene_fbo.read(viewport=(bx0, by0, bw, bh), components=1,
                                        attachment=-1, dtype="f4")
            depth = np.frombuffer(draw_depth, dtype=np.float32).reshape(bh, bw)
        t_read = time.perf_counter()
        atlas = raw if isinstance(raw, np.ndarray) else \
            np.frombuffer(raw, dtype=np.uint8).reshape(bh, bw, nc)
        if not color:
            atlas = atlas[..., 0]
        near, far = self.cfg.near_m, self.cfg.far_m

        def one(c: int) -> np.ndarray:
            where = [(x0 - bx0, y0 - by0) for x0, y0 in origins[c * blur_n: (c + 1) * blur_n]]
            tiles = [atlas[y0: y0 + tile.height, x0: x0 + tile.width] for x0, y0 in where]
            if not optics.active:
                radiance = form_image(tiles, rmap)
                if keep is not None:
                    keep(c, radiance)
                return expose(radiance, sensor, rngs[c])
            dtiles = None if depth is None else \
                [depth[y0: y0 + tile.height, x0: x0 + tile.width] for x0, y0 in where]
            return expose(form_image_optics(tiles, dtiles, rmap, intr, optics, near, far,
                                            weights), sensor, rngs[c])

        # cv2 and numpy's generators release the GIL: cameras in parallel threads (each
        # with its own generator, so the bits do not depend on the scheduling)
        futures = [self._pool.submit(one, c) for c in slots]
        self.last_timing.update(gl_s=t_read - t0, blur_instants=blur_n)
        return futures

    # ----------------------------------------------------------------- public API
    def render(self, scene: SceneConfig, t: float = 0.0,
               rng: np.random.Generator | None = None,
               cameras: Iterable[str] | None = None,
               truth: bool | Iterable[str] = True) -> RenderResult:
        """Render all cameras of all modules of ``scene`` at time ``t`` [s].

        Module states in ``scene`` hold at ``t`` (mid-exposure); during the exposure
        each module moves with its constant body velocities.

        Parameters
        ----------
        scene : SceneConfig
        t : float
            Frame time [s] (timestamps and, when ``rng`` is None, the noise seed:
            ``SeedSequence(scene.seed, spawn_key=(2, round(t * 1e6)))``).
        rng : numpy.random.Generator, optional
            Parent generator for the sensor noise; one child is spawned per camera.
        cameras : iterable of str, optional
            Render only these cameras (names ``m{k}/{face}``; None: all). Each image,
            and each camera's truth, is the same bits as in the render of all cameras
            (same atlas tile, same noise stream, same exposure instants); ``images``,
            the frame set and ``truth["cameras"]`` hold only these.
        truth : bool
            False: no ground truth (``truth`` and ``frameset.truth`` are None; the
            images are the same bits), for callers that never read it (the swarm
            loop's sensor: at 64 cameras the truth was ~20 % of the render's CPU).
            A collection of camera names: the truth of those of the rendered cameras
            only (``truth["cameras"]`` holds them; each the same as in a full truth),
            for callers that read some cameras' truth (the closed loop: its
            observer's, for the corner errors).

        Returns
        -------
        RenderResult
            ``truth`` = {"t", "modules": [{"index", "T_w_b", "state"}], "cameras":
            [{"name", "module", "face", "T_w_c", "T_b_c", "T_b_c_nominal",
            "intrinsics", "tags": [{"id", "module", "face", "corners_px", "in_image",
            "facing", "occluded", "visible", "distance_m", "view_angle_deg"}]}]};
            corners_px are distorted, OpenCV pixel centres, ArUco corner order.
        """
        return self._finish(self._submit(scene, t, rng, cameras, truth=truth))

    def render_deferred(self, scene: SceneConfig, t: float = 0.0,
                        cameras: Iterable[str] | None = None,
                        truth: bool | Iterable[str] = True) -> DeferredRender:
        """:meth:`render` in two halves: the rasterisation and read-back now (this
        thread: the GL context's), the images' formation (distortion, box filter,
        vignetting, noise) left running on the pool; the returned
        :class:`DeferredRender`'s ``result()`` waits for them, on any thread, and
        gives the :meth:`render` result, the same bits (the same jobs: only the wait
        moves). A closed loop hands it to its detection thread, so that its own thread
        goes on with the dynamics while the images form. The next :meth:`render`
        first waits for the formation still running (the still-camera cache is
        written by it), so renders stay in order."""
        job = self._submit(scene, t, None, cameras, truth=truth)
        self._inflight = job[4]
        return DeferredRender(self, job)

    def render_iter(self, items: Iterable[tuple[SceneConfig, float]]
                    ) -> Iterator[RenderResult]:
        """Render a sequence of ``(scene, t)`` pipelined; yields results in order.

        The next instant is rasterised (GL, this thread) while the previous one's
        images are formed (distortion, noise: pool threads). The results are the same
        bits as :meth:`render` of each item.
        """
        pending = None
        for scene, t in items:
            job = self._submit(scene, t, None)
            if pending is not None:
                yield self._finish(pending)
            pending = job
        if pending is not None:
            yield self._finish(pending)

    def _submit(self, scene: SceneConfig, t: float, rng: np.random.Generator | None,
                cameras: Iterable[str] | None = None,
                truth: bool | Iterable[str] = True) -> tuple:
        """Rasterise and read back one instant; image formation queued (see render)."""
        if getattr(self, "_released", False):
            raise RuntimeError("render: this Renderer was released (Renderer.release)")
        for f in self._inflight:        # a deferred render's formation still running
            f.result()
        self._inflight = []
        states = scene.states()
        K = len(states)
        self._ensure_modules(K, scene.body_albedo)
        self._ensure_table(scene.table)
        self._ensure_distractors(getattr(scene, "distractors", ()))
        edge = self.module.edge_m
        cams = self.cameras(scene)
        T_w_b = np.array([module_pose(s, edge) for s in states])
        weights = None
        if self.cfg.optics.rolling_shutter.enabled:
            offsets, weights = self._rs_instants(scene, cams)
        else:
            offsets = self._blur_instants(scene, cams, T_w_b)
        n_blur = len(offsets)
        # module poses at each sub-instant: (n_blur, K, 4, 4)
        T_sub = np.array([[module_pose(propagate_planar(s, dt)[0], edge) for s in states]
                          for dt in offsets])
        # the instants above follow every camera (same bits for any subset)
        slots = None
        if cameras is not None:
            names = set(cameras)
            unknown = names - {cam.name for cam in cams}
            if unknown:
                raise ValueError(f"render: unknown camera(s) {sorted(unknown)}")
            slots = [i for i, cam in enumerate(cams) if cam.name in names]
        T_c_w_sub = [[invert(T_sub[k, cam.module] @ cam.T_b_c_true) for k in range(n_blur)]
                     if slots is None or i in slots else None for i, cam in enumerate(cams)]

        def draw(c: int, k: int, P: np.ndarray) -> None:
            self._draw_scene(P, T_c_w_sub[c][k], T_sub[k], cams[c].module, scene)

        if rng is None:
            key_us = int(round(t * 1e6))
            seq = np.random.SeedSequence(scene.seed, spawn_key=(_KEY_NOISE, key_us))
            drawn = tuple(range(len(cams))) if slots is None else tuple(slots)
            rngs = self._prefetched_noise(scene.seed, key_us, len(cams), drawn,
                                          [np.random.default_rng(s)
                                           for s in seq.spawn(len(cams))])
        else:
            rngs = rng.spawn(len(cams))
        light = (scene.light.direction_w(), scene.light.ambient, scene.light.directional,
                 getattr(scene.light, "color", (1.0, 1.0, 1.0)))
        want = list(range(len(cams))) if slots is None else slots
        reuse, keep = self._still_cameras(scene, cams, want, n_blur, T_sub, T_c_w_sub, light)
        draw_slots = [c for c in want if c not in reuse]
        # the reused cameras' sensors start now, beside the raster
        still = {c: self._pool.submit(expose, reuse[c], self.cfg.sensor, rngs[c])
                 for c in reuse}
        out_cams = cams if slots is None else [cams[i] for i in slots]
        truth_cams = out_cams
        if not isinstance(truth, bool):       # some cameras' truth only
            names = set(truth)
            truth_cams = [cam for cam in out_cams if cam.name in names]
        want_truth = bool(truth) if isinstance(truth, bool) else True
        truth: list = [] if want_truth else [None, 0.0]

        def truth_now() -> None:    # while the rasteriser works (this thread is idle)
            if not want_truth:
                return
            t1 = time.perf_counter()
            truth.append(self._truth(scene, float(t), truth_cams, T_w_b))
            truth.append(time.perf_counter() - t1)

        formed: list[Future] = []
        if draw_slots:
            formed = self._form(len(cams), n_blur, draw, self.intrinsics, self.cfg.sensor,
                                rngs, scene.background, light, weights,
                                None if len(draw_slots) == len(cams) else draw_slots, keep,
                                truth_now)
            if truth:
                self.last_timing["gl_s"] -= truth[1]
        else:
            self.last_timing.update(gl_s=0.0, blur_instants=n_blur)
        self.last_timing["still_cameras"] = len(reuse)
        #: names of the cameras of the last render whose radiance was reused
        self.last_still = tuple(cams[c].name for c in want if c in reuse)
        it = iter(formed)
        futures = [still[c] if c in reuse else next(it) for c in want]
        if rng is None:
            self._prefetch_next(scene.seed, key_us, len(cams), drawn)
        return (scene, float(t), out_cams, T_w_b, futures, dict(self.last_timing), truth,
                truth_cams)

    # ------------------------------------------------------------ noise prefetch
    def _noise_shape(self) -> tuple[int, ...] | None:
        """Shape of the one Gaussian draw the sensor makes per frame (None: it makes
        another kind of draw, or none: nothing to prefetch)."""
        s = self.cfg.sensor
        if not s.noisy or (s.shot_noise and s.shot_model != "gaussian"):
            return None
        hw = (self.intrinsics.height, self.intrinsics.width)
        return hw if s.color == "gray" else hw + (3,)

    def _prefetch_next(self, seed: int, key_us: int, n_cams: int,
                       drawn: tuple[int, ...]) -> None:
        """At a regular frame cadence (the last two intervals equal, in integer
        microseconds of the noise key), draw the next frame's sensor noise now, on the
        pool, from exactly the generators that frame will spawn: that frame then only
        takes the arrays (:class:`_PrefetchedRng`), and the draw runs while this thread
        and the caller do other work. Only for the cameras of this render
        (``drawn``): a frame at another time or of other cameras ignores them."""
        hist = self._noise_keys = (self._noise_keys + [key_us])[-3:]
        self._prefetch = None
        shape = self._noise_shape()
        if shape is None or len(hist) < 3 or hist[2] - hist[1] != hist[1] - hist[0] \
                or hist[2] == hist[1] or not self.prefetch_noise:
            return
        nxt = 2 * hist[2] - hist[1]
        seq = np.random.SeedSequence(seed, spawn_key=(_KEY_NOISE, nxt))

        def draw(ss: np.random.SeedSequence) -> np.ndarray:
            return np.random.default_rng(ss).standard_normal(shape, dtype=np.float32)

        kids = seq.spawn(n_cams)
        self._prefetch = ((int(seed), nxt, n_cams, drawn, shape),
                          {c: self._pool.submit(draw, kids[c]) for c in drawn})

    def _prefetched_noise(self, seed: int, key_us: int, n_cams: int,
                          drawn: tuple[int, ...], rngs: list) -> list:
        """The frame's generators, wrapped with the noise drawn ahead for it (if any)."""
        pre, self._prefetch = self._prefetch, None
        self.last_prefetched = False
        shape = self._noise_shape()
        if pre is None or pre[0] != (int(seed), key_us, n_cams, drawn, shape):
            return rngs
        self.last_prefetched = True
        return [_PrefetchedRng(g, pre[1][c], shape) if c in pre[1] else g
                for c, g in enumerate(rngs)]

    def _still_cameras(self, scene: SceneConfig, cams: list[_Camera], want: list[int],
                       n_blur: int, T_sub: np.ndarray, T_c_w_sub: list, light: tuple
                       ) -> tuple[dict[int, np.ndarray], object]:
        """Cameras whose radiance (the image before the sensor's noise) is that of their
        last render, and the ``keep`` callback that stores the new ones.

        A camera's tile holds the table (and distractors) and the modules in view. When
        every other module is provably outside the tile's view frustum at every
        exposure instant (its bounding sphere wholly beyond one of the frustum's side
        planes or the near plane: the clipper draws nothing of it), the tile depends
        only on the camera's poses at the instants, the scene's static parts (table,
        distractors, light, background) and the atlas layout (number of cameras and
        instants, the camera's slot). If those are the same bits as at the camera's
        last render, so is the radiance (the rasteriser and the image formation are
        deterministic): it is reused, without drawing the tile or remapping it, and
        only the sensor (noise, quantisation: a new stream per frame) runs again. A
        static observer seeing only the table (the static target's other cameras) is
        the case this serves. Off with lens optics (PSF, rolling shutter) and with
        ``reuse_still = False``.
        """
        if not self.reuse_still or self.cfg.optics.active:
            return {}, None
        intr = self.intrinsics
        cover = self._optics_for(intr)[2]
        x0, x1, y0, y1 = cover
        # inward unit normals of the four side planes through the camera centre
        planes = np.array([[1.0, 0.0, -x0], [-1.0, 0.0, x1], [0.0, 1.0, -y0], [0.0, -1.0, y1]])
        planes /= np.linalg.norm(planes, axis=1, keepdims=True)
        edge = self.module.edge_m
        radius = 0.5 * np.sqrt(3.0) * edge * 1.02 + 1e-3     # cube, tags, LEDs inside
        near = self.cfg.near_m
        # the scene's static parts and the layout, compared by value; the GL resources
        # and the lens by identity (a new table texture or lens: no reuse)
        static = (len(cams), n_blur, scene.table, getattr(scene, "distractors", ()),
                  float(scene.background), tuple(float(v) for v in light[0]),
                  float(light[1]), float(light[2]), tuple(float(v) for v in light[3]),
                  self.cfg.sensor.color, self.cfg.supersample, self.cfg.msaa)
        owners = (intr, self._table)
        reuse: dict[int, np.ndarray] = {}
        fresh: dict[int, tuple] = {}
        K = T_sub.shape[1]
        for c in want:
            others = [m for m in range(K) if m != cams[c].module]
            clear = True
            for k in range(n_blur):
                T_c_w = T_c_w_sub[c][k]
                for m in others:
                    p = T_c_w[:3, :3] @ T_sub[k, m][:3, 3] + T_c_w[:3, 3]
                    if not (p[2] < near - radius or np.any(planes @ p < -radius)):
                        clear = False
                        break
                if not clear:
                    break
            if not clear:
                self._still.pop(c, None)
                continue
            key = (static, b"".join(np.ascontiguousarray(T).tobytes() for T in T_c_w_sub[c]))
            old = self._still.get(c)
            if old is not None and old[0] == key and all(
                    a is b for a, b in zip(old[1], owners, strict=True)):
                reuse[c] = old[2]
            else:
                self._still.pop(c, None)
                fresh[c] = key

        def keep(c: int, radiance: np.ndarray) -> None:
            if c in fresh:      # (pool threads: one key per camera, dict item writes)
                radiance.flags.writeable = False
                self._still[c] = (fresh[c], owners, radiance)

        return reuse, (keep if fresh else None)

    def _finish(self, job: tuple, record: bool = True) -> RenderResult:
        """Ground truth (this thread) and the formed images of a submitted instant
        (``record``: it becomes ``last_timing``; a deferred render's, finished on
        another thread, keeps its timing to itself)."""
        scene, t, cams, T_w_b, futures, timing, early, truth_cams = job
        if early:       # computed while the raster ran (_submit)
            truth, timing["truth_s"] = early
        else:
            t1 = time.perf_counter()
            truth = self._truth(scene, t, truth_cams, T_w_b)
            timing["truth_s"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        images = {cam.name: f.result() for cam, f in zip(cams, futures, strict=True)}
        timing["form_wait_s"] = time.perf_counter() - t2
        if record:
            self.last_timing = timing
        frames = tuple(CameraFrame(module=cam.module, camera=cam.name, image=images[cam.name],
                                   t=t, intrinsics=self.intrinsics,
                                   T_b_c=cam.T_b_c_nominal.copy()) for cam in cams)
        return RenderResult(images=images, frameset=FrameSet(t, frames, truth), truth=truth)

    def _truth(self, scene: SceneConfig, t: float, cams: list[_Camera],
               T_w_b: np.ndarray) -> dict:
        states = scene.states()
        K = len(states)
        tags_by_module: list[list[TagSpec]] = [m[3] for m in self._modules[:K]]
        # every tag of every module once (module-major); each camera reports the tags
        # of the other modules, all cameras in one vectorised pass
        mod_of = np.concatenate([np.full(len(tg), m) for m, tg in enumerate(tags_by_module)])
        all_tags = [tg for tags in tags_by_module for tg in tags]
        T_b_t = np.array([tg.T_b_t for tg in all_tags])
        T_w_t = T_w_b[mod_of] @ T_b_t
        T_w_cs = np.array([T_w_b[cam.module] @ cam.T_b_c_true for cam in cams])
        select = [np.flatnonzero(mod_of != cam.module) for cam in cams]
        occluders = [T_w_b[np.arange(K) != cam.module] for cam in cams]
        vis = cameras_tags_visibility(T_w_t, [tg.edge_m for tg in all_tags], T_w_cs, select,
                                      self.intrinsics, self.cover_xy, occluders,
                                      self.module.edge_m, self.cfg.near_m)
        intr = _intrinsics_dict(self.intrinsics)
        out_cams = []
        for cam, T_w_c, idx, v_cam in zip(cams, T_w_cs, select, vis, strict=True):
            tags = [{"id": all_tags[i].tag_id, "module": int(mod_of[i]),
                     "face": all_tags[i].face, **v} for i, v in zip(idx, v_cam, strict=True)]
            out_cams.append({"name": cam.name, "module": cam.module, "face": cam.face,
                             "T_w_c": T_w_c.tolist(), "T_b_c": cam.T_b_c_true.tolist(),
                             "T_b_c_nominal": cam.T_b_c_nominal.tolist(),
                             "intrinsics": dict(intr, dist=list(intr["dist"])), "tags": tags})
        if self.cfg.optics.rolling_shutter.enabled:
            self._rolling_shutter_truth(scene, t, cams, out_cams,
                                        {(int(mod_of[i]), tg.tag_id): tg
                                         for i, tg in enumerate(all_tags)})
        return {"t": float(t),
                "modules": [{"index": k, "T_w_b": T_w_b[k].tolist(),
                             "state": states[k].tolist()} for k in range(K)],
                "cameras": out_cams}

    def _rolling_shutter_truth(self, scene: SceneConfig, t: float, cams: list[_Camera],
                               out_cams: list[dict], tags: dict) -> None:
        """Tag corners at their own rows' capture times (in place, in ``out_cams``).

        A corner at image row v is captured at ``t + row_offsets_s(v)``, and where it
        is depends on that time: solved by fixed-point iteration
        ``tau <- row_offsets_s(v(tau))`` from the global-shutter corner (a contraction:
        |dv/dtau| line_time << 1), to 1e-12 s. Each tag gets ``corner_times_s`` (4,);
        the visibility flags stay those of the frame time.
        """
        rs = self.cfg.optics.rolling_shutter
        states = scene.states()
        z_b = self.module.edge_m / 2.0
        H = self.intrinsics.height

        def poses(m: np.ndarray, tau: np.ndarray) -> np.ndarray:
            """T_w_b (n, 4, 4) of modules m (n,) at offsets tau (n,): module_pose of
            propagate_planar, vectorised."""
            xyp = np.zeros((len(m), 3))
            for mi in np.unique(m):
                xyp[m == mi] = propagate_planar(states[mi], tau[m == mi])
            c, s_ = np.cos(xyp[:, 2]), np.sin(xyp[:, 2])
            T = np.zeros((len(m), 4, 4))
            T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s_, s_, c
            T[:, 2, 2] = T[:, 3, 3] = 1.0
            T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = xyp[:, 0], xyp[:, 1], z_b
            return T

        for cam, oc in zip(cams, out_cams, strict=True):
            entries = oc["tags"]
            if not entries:
                continue
            specs = [tags[(e["module"], e["id"])] for e in entries]
            # every corner of every tag of this camera: tag-frame point, T_b_t, module
            p_t = np.concatenate([np.c_[tag_corners_t(sp.edge_m), np.ones(4)] for sp in specs])
            T_b_t = np.repeat(np.array([sp.T_b_t for sp in specs]), 4, axis=0)
            mod = np.repeat([e["module"] for e in entries], 4)
            obs = np.full(len(mod), cam.module)
            uv = np.concatenate([np.asarray(e["corners_px"], dtype=np.float64)
                                 for e in entries])
            tau = rs.row_offsets_s(uv[:, 1], H)
            ok = np.ones(len(mod), dtype=bool)
            for _ in range(50):
                T_c_w = np.linalg.inv(poses(obs, tau) @ cam.T_b_c_true)
                p_w = np.einsum("kij,kj->ki", poses(mod, tau) @ T_b_t, p_t)
                p_c = np.einsum("kij,kj->ki", T_c_w, p_w)[:, :3]
                ok = p_c[:, 2] > self.cfg.near_m
                if not np.any(ok):
                    break
                uv_new = uv.copy()
                uv_new[ok] = self.intrinsics.project(np.ascontiguousarray(p_c[ok]))
                new = rs.row_offsets_s(uv_new[:, 1], H)
                done = np.max(np.abs(new - tau)) < 1e-12
                uv, tau = uv_new, new
                if done:
                    break
            for i, e in enumerate(entries):
                sl = slice(4 * i, 4 * i + 4)
                if np.all(ok[sl]):
                    e["corners_px"] = uv[sl].tolist()
                e["corner_times_s"] = (t + tau[sl]).tolist()

    def render_board(self, image: np.ndarray, T_c_board: np.ndarray,
                     board_size_m: tuple[float, float],
                     intrinsics: CameraIntrinsics | None = None,
                     sensor: SensorConfig | None = None, rng: np.random.Generator | None = None,
                     background: float = 0.3, ambient: float = 1.0) -> np.ndarray:
        """Image of a flat printed board (e.g. a ChArUco target) through the camera model.

        Board frame (OpenCV's board convention, as ``cv2.aruco.CharucoBoard`` object
        points): origin at the top-left corner of ``image``, x along its columns, y
        along its rows (down), z into the board; the printed side faces -z, i.e. the
        camera. ``image`` covers ``board_size_m = (width_m, height_m)`` exactly, so
        board point (x, y, 0) shows pixel (x / width_m * cols - 0.5, ...) of it.

        Parameters
        ----------
        image : uint8 (H, W) or (H, W, 3)
            The printed pattern (reflectance x 255).
        T_c_board : (4, 4)
            Board pose in the camera frame.
        board_size_m : (width, height) [m]
        intrinsics : CameraIntrinsics, optional
            The camera (default: the renderer's).
        sensor : SensorConfig, optional
            Image formation (default: the renderer's; motion blur does not apply).
        rng : numpy.random.Generator, optional
            Needed when the sensor adds noise.
        background : float
            Radiance behind the board.
        ambient : float
            Uniform illumination of the board (radiance = reflectance x ambient).

        Returns
        -------
        numpy.ndarray
            uint8 (H, W) or (H, W, 3) as :meth:`render` produces.
        """
        import cv2

        ctx, mgl = self.ctx, self._mgl
        intr = intrinsics or self.intrinsics
        sensor = sensor or self.cfg.sensor
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise ValueError(f"board image must be uint8 (H, W) or (H, W, 3), got "
                             f"{img.dtype} {img.shape}")
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        tex = ctx.texture((img.shape[1], img.shape[0]), 3, np.ascontiguousarray(img).tobytes())
        tex.build_mipmaps()
        tex.filter = (mgl.LINEAR_MIPMAP_LINEAR, mgl.LINEAR)
        tex.anisotropy = ANISOTROPY
        tex.repeat_x = tex.repeat_y = False
        w_m, h_m = board_size_m
        vbo = ctx.buffer(meshes.board_vertices(w_m, h_m).tobytes())
        vao = ctx.vertex_array(self.prog_plane, [(vbo, "3f 3f 2f", "in_pos", "in_nrm",
                                                  "in_uv")])
        T_c_board = np.asarray(T_c_board, dtype=np.float64)

        def draw(c: int, k: int, P: np.ndarray) -> None:
            tex.use(0)
            self.prog_plane["mvp"].write(gl.gl_mat4(P @ T_c_board))
            self.prog_plane["R_w_b"].write(gl.gl_mat3(T_c_board[:3, :3]))
            self.prog_plane["two_sided"].value = 1.0
            vao.render(mgl.TRIANGLES)

        try:
            out = self._form(1, 1, draw, intr, sensor, [rng], background,
                             (np.array([0.0, 0.0, -1.0]), ambient, 0.0))[0].result()
        finally:
            vao.release()
            vbo.release()
            tex.release()
        return out

    def use_intrinsics(self, intr: CameraIntrinsics, keep: Iterable = ()) -> None:
        """Make ``intr`` the true camera of every camera from the next render on.

        For dataset lens randomisation (``datasets.render``: one render per camera,
        each with its own drawn lens). Cached optics maps and atlases of intrinsics
        other than ``intr``, ``keep`` (e.g. the other lenses of the sequence) and the
        constructor's are released (GL objects included), so drawing many lenses does
        not grow memory. Rendering with the constructor's intrinsics again gives the
        same bits as before the swap.
        """
        if not hasattr(self, "_intrinsics0"):
            self._intrinsics0 = self.intrinsics
        if intr != self.intrinsics:
            self.intrinsics = intr
            self.tile, self._rmap, self.cover_xy = self._optics_for(intr)
        keep = (intr, self._intrinsics0, *keep)
        for key in [k for k in self._optics if k[0] not in keep]:
            del self._optics[key]
        sizes = {(t.width, t.height) for t, _, _ in self._optics.values()}
        for key in [k for k in self._atlases if (k[1], k[2]) not in sizes]:
            self._release_atlas(self._atlases.pop(key))

    def release(self) -> None:
        """Free this renderer's GL objects (programs, textures, vertex buffers and
        arrays, atlas framebuffers) and stop its thread pool; idempotent. The process's
        GL context is shared and moderngl does not free an object when its Python
        wrapper is collected (``gc_mode`` None), so without this a process that runs
        many closed loops (a campaign worker, ``eval.py``, the benches) kept every
        finished run's renderer, ~45 MB each (tests/test_memory_renderer.py). A
        released renderer cannot render (``RuntimeError``)."""
        if getattr(self, "_released", False):
            return
        self._released = True
        for f in self._inflight:
            f.result()
        self._inflight = []
        self._pool.shutdown(wait=True)
        for key in list(self._atlases):
            self._release_atlas(self._atlases.pop(key))
        self._release_modules()
        if self._table is not None:
            for r in self._table:
                r.release()
            self._table, self._table_key = None, None
        for vao, vbo, _ in getattr(self, "_distractors", []):
            vao.release()
            vbo.release()
        self._distractors, self._distractor_key = [], ()
        if self._tag_tex is not None:
            self._tag_tex.release()
            self._tag_tex, self._n_tag_modules = None, 0
        for prog in (self.prog_scene, self.prog_plane):
            prog.release()
        self._still.clear()
        self._prefetch = None

    @staticmethod
    def _release_atlas(entry: tuple) -> None:
        """Release an atlas' framebuffers and their attachments."""
        draw, read, *_ = entry
        for fb in {draw, read}:
            for a in (*fb.color_attachments, fb.depth_attachment):
                if a is not None:
                    a.release()
            fb.release()

    def use_module_geometry(self, geometry: ModuleGeometry) -> None:
        """Replace the module geometry (cube, rig: tag sizes and layout) from the next
        render on; the module meshes are rebuilt then (dataset tag-size randomisation)."""
        if geometry == self.module:
            return
        self.module = geometry
        self._release_modules()
        self._n_tag_modules = 0   # tag textures follow the rig's tag ids

    def undistort_cover(self) -> tuple[float, float, float, float]:
        """Normalised (x_min, x_max, y_min, y_max) that the pinhole tiles cover."""
        return self.cover_xy

    def normalised(self, uv: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates of distorted pixels (for tests/tools)."""
        return undistort_normalised(self.intrinsics, uv)
