"""Sensor model: lens distortion by remapping, vignetting, exposure, noise, quantisation.

Image formation for one camera (each step switchable off in :class:`SensorConfig`):

1. The scene is rasterised through a *virtual pinhole* camera (same focal length,
   supersampled by ``ss``) whose field of view covers the distorted image's
   (:func:`pinhole_cover`).
2. Distortion: the output image is sampled on an ``ss x ss`` sub-grid per pixel.
   A sub-sample at distorted pixel (u, v) sees the pinhole ray (x, y) with
   ``(u, v) = distort(x, y)`` by exactly OpenCV's model (k1, k2, p1, p2, k3), so
   ``cv2.projectPoints`` predicts where a point lands. The inverse is computed with
   ``cv2.undistortPoints`` (iterated to convergence) and checked (:func:`resample_map`).
3. Vignetting: natural cos^4 fall-off of the chief-ray angle theta,
   ``V = 1 - strength (1 - cos^4 theta)``, cos theta = 1 / sqrt(1 + x^2 + y^2).
4. Motion blur: the radiance is averaged over ``n`` instants spread uniformly over
   the exposure (midpoint rule), the modules moving meanwhile.
5. Sensor: the mean signal in electrons is ``e = clip(gain * L, 0, 1) * full_well_e``
   for radiance L in [0, 1]; shot noise (Poisson, or its Gaussian approximation
   N(e, e)) and read noise N(0, read_noise_e^2) are added; the result is scaled to
   8 bit, ``DN = round(255 e_noisy / full_well_e)`` clipped to [0, 255].
6. Colour: grayscale (BT.601 luma, as the OV7725's Y channel) or RGB565 (5/6/5 bits
   per channel, each expanded back to 8 bit by bit replication, as OpenMV does).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from tpods_vision.config import bounds, choices
from tpods_vision.vision.camera import CameraIntrinsics

#: image formation's box filter, vignetting and sensor compiled (rendering._kernels:
#: the same bits as the NumPy path, one pass each); False: the NumPy path
COMPILED = True
_EMPTY1 = np.zeros(0, dtype=np.float32)
_EMPTY2 = np.zeros((0, 0), dtype=np.float32)


@dataclass(frozen=True)
class SensorConfig:
    """Image formation after rasterisation (``[sensor]`` of a render config).

    Attributes
    ----------
    color : str
        "gray" (H x W uint8) or "rgb565" (H x W x 3 uint8, RGB565-quantised).
    exposure_s : float
        Exposure time [s]; the motion-blur window, centred on the frame time.
    gain : float
        Radiance-to-signal scale: signal fraction = clip(gain * L, 0, 1).
    motion_blur : bool
        Average the image over the exposure while the modules move.
    blur_samples_max : int
        Most sub-exposure instants per frame.
    blur_step_px : float
        Instants are added until consecutive ones move any module vertex by at most
        this much in any image: ``n = clip(ceil(max_motion_px / blur_step_px), 1,
        blur_samples_max)``; a static scene costs one pass.
    vignetting : float
        Strength of the cos^4 fall-off in [0, 1] (0: off).
    shot_noise : bool
        Photon shot noise on.
    shot_model : str
        "gaussian" (N(e, e), fast) or "poisson" (exact).
    full_well_e : float
        Photoelectrons at a full-scale pixel. Stand-in: an effective full well at the
        OV7725's analog gain in indoor light (the datasheet's 50 dB peak SNR implies
        ~1e5 e- at unity gain; OpenMV runs with gain, so fewer effective electrons).
    read_noise_e : float
        Read noise standard deviation [e-] (0: off).
    quantize : bool
        Round to 8 bit. Off: images are float32 in [0, 255] (for analysis only; the
        FrameSource contract is uint8).
    """

    color: str = field(default="gray", metadata=choices("gray", "rgb565"))
    exposure_s: float = field(default=0.01, metadata=bounds(0.0, 1.0))
    gain: float = field(default=1.0, metadata=bounds(0.0, 100.0, lo_open=True))
    motion_blur: bool = True
    blur_samples_max: int = field(default=4, metadata=bounds(1, 16))
    blur_step_px: float = field(default=0.5, metadata=bounds(0.01, 100.0))
    vignetting: float = field(default=0.3, metadata=bounds(0.0, 1.0))
    shot_noise: bool = True
    shot_model: str = field(default="gaussian", metadata=choices("gaussian", "poisson"))
    full_well_e: float = field(default=4000.0, metadata=bounds(1.0, 1e7))
    read_noise_e: float = field(default=8.0, metadata=bounds(0.0, 1e5))
    quantize: bool = True

    def effects_off(self) -> SensorConfig:
        """The same sensor with blur, vignetting, noise off (an ideal pinhole image)."""
        from dataclasses import replace

        return replace(self, motion_blur=False, vignetting=0.0, shot_noise=False,
                       read_noise_e=0.0)

    @property
    def noisy(self) -> bool:
        """Whether any noise is added."""
        return self.shot_noise or self.read_noise_e > 0


@dataclass(frozen=True)
class PinholeTile:
    """The virtual pinhole camera rasterised for one output camera (supersampled).

    Attributes
    ----------
    fx, fy, cx, cy : float
        Intrinsics of the pinhole tile [tile px], OpenCV pixel-centre convention.
    width, height : int
        Tile size [px].
    ss : int
        Supersampling factor of the output image.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    ss: int


def undistort_normalised(intr: CameraIntrinsics, uv: np.ndarray) -> np.ndarray:
    """Normalised pinhole coordinates (N, 2) of distorted pixels ``uv`` (N, 2).

    Inverts OpenCV's distortion with ``cv2.undistortPoints`` iterated to convergence
    (up to 200 fixed-point iterations, eps 1e-12 px; its default is a fixed 5) and
    raises ``ValueError`` if the round trip through ``cv2.projectPoints`` misses by
    more than 1e-4 px (a lens model that is not invertible over the image).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if not np.any(intr.D):
        xy = (uv.reshape(-1, 2) - [intr.cx, intr.cy]) / [intr.fx, intr.fy]
        return xy
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    xy = cv2.undistortPoints(uv, intr.K, intr.D, criteria=crit).reshape(-1, 2)
    back = intr.project(np.column_stack([xy, np.ones(len(xy))]))
    err = np.max(np.abs(back - uv.reshape(-1, 2)))
    if not err < 1e-4:
        raise ValueError(f"distortion {intr.dist} is not invertible over the "
                         f"{intr.width}x{intr.height} image (round trip {err:.2e} px)")
    return xy


def pinhole_cover(intr: CameraIntrinsics, ss: int, margin_px: int = 2) -> PinholeTile:
    """The smallest supersampled pinhole tile that covers the distorted image.

    Without distortion it is the output camera scaled by ``ss`` exactly (sub-sample
    centres fall on tile texel centres). With distortion the pinhole focal length is
    ``ss`` times the camera's and the tile spans the undistorted image of the whole
    output border (pixel edges at -0.5 and W - 0.5), plus ``margin_px`` texels.
    """
    if not np.any(intr.D):
        return PinholeTile(intr.fx * ss, intr.fy * ss, (intr.cx + 0.5) * ss - 0.5,
                           (intr.cy + 0.5) * ss - 0.5, intr.width * ss, intr.height * ss, ss)
    w, h = intr.width, intr.height
    e = np.linspace(-0.5, w - 0.5, 4 * w + 1)
    f = np.linspace(-0.5, h - 0.5, 4 * h + 1)
    border = np.concatenate([np.column_stack([e, np.full_like(e, -0.5)]),
                             np.column_stack([e, np.full_like(e, h - 0.5)]),
                             np.column_stack([np.full_like(f, -0.5), f]),
                             np.column_stack([np.full_like(f, w - 0.5), f])])
    xy = undistort_normalised(intr, border)
    fx, fy = intr.fx * ss, intr.fy * ss
    x0, x1 = xy[:, 0].min() * fx, xy[:, 0].max() * fx
    y0, y1 = xy[:, 1].min() * fy, xy[:, 1].max() * fy
    cx = -x0 + margin_px
    cy = -y0 + margin_px
    return PinholeTile(fx, fy, cx, cy, int(np.ceil(x1 - x0 + 2 * margin_px)),
                       int(np.ceil(y1 - y0 + 2 * margin_px)), ss)


@dataclass(frozen=True)
class ResampleMap:
    """Distortion remap of one camera, from its pinhole tile to its supersampled image.

    Attributes
    ----------
    map1, map2 : numpy.ndarray or None
        ``cv2.convertMaps`` fixed-point form of the per-sub-sample tile positions
        (``None``: identity, the undistorted case, where sub-samples are tile texels).
    vignette : numpy.ndarray or None
        (H, W) float32: the block mean of ``V`` over each pixel's sub-samples, divided
        by 255 (8-bit radiance to [0, 1]); ``None``: no vignetting.
    ss : int
    width, height : int
        Output image size [px].
    """

    map1: np.ndarray | None
    map2: np.ndarray | None
    vignette: np.ndarray | None
    ss: int
    width: int
    height: int


def resample_map(intr: CameraIntrinsics, tile: PinholeTile, vignetting: float) -> ResampleMap:
    """Per sub-sample pinhole-tile position and vignetting of a camera.

    Sub-sample (col, row) of the ``ss``-supersampled output sits at distorted pixel
    ``u = (col + 0.5) / ss - 0.5``, ``v = (row + 0.5) / ss - 0.5``; it sees the ray
    (x, y) = undistort(u, v), which lands at ``(fx_t x + cx_t, fy_t y + cy_t)`` in the
    tile. ``V = 1 - vignetting (1 - cos^4 theta)`` with cos^2 theta = 1 / (1 + x^2 + y^2).
    OpenCV's bilinear remap resolves 1/32 texel (INTER_TAB_SIZE), i.e. 1 / (32 ss) px.
    """
    ss = tile.ss
    distorted = bool(np.any(intr.D))
    if not distorted and vignetting == 0:
        return ResampleMap(None, None, None, ss, intr.width, intr.height)
    cols = (np.arange(intr.width * ss) + 0.5) / ss - 0.5
    rows = (np.arange(intr.height * ss) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(cols, rows)
    xy = undistort_normalised(intr, np.column_stack([uu.ravel(), vv.ravel()]))
    vig = None
    if vignetting > 0:
        cos4 = 1.0 / (1.0 + xy[:, 0] ** 2 + xy[:, 1] ** 2) ** 2
        vig = (1.0 - vignetting * (1.0 - cos4)).reshape(uu.shape)
        # block mean over each pixel's sub-samples, with the 1/255 of 8-bit radiance
        vig = vig.reshape(intr.height, ss, intr.width, ss).mean(axis=(1, 3)) / 255.0
        vig = vig.astype(np.float32)
    if not distorted:
        return ResampleMap(None, None, vig, ss, intr.width, intr.height)
    mx = (tile.fx * xy[:, 0] + tile.cx).reshape(uu.shape).astype(np.float32)
    my = (tile.fy * xy[:, 1] + tile.cy).reshape(uu.shape).astype(np.float32)
    m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    return ResampleMap(m1, m2, vig, ss, intr.width, intr.height)


def form_image(tiles: list[np.ndarray], rmap: ResampleMap) -> np.ndarray:
    """Radiance image (H, W[, 3]) float32 in [0, 1] from a camera's pinhole tiles.

    Averages the exposure sub-instants' tiles (motion blur; the remap is linear, so
    averaging before remapping equals averaging the remapped images), remaps through
    the distortion (bilinear), multiplies the vignetting and box-filters each
    ``ss x ss`` block (``cv2.INTER_AREA`` at an integer factor is the exact block mean).
    """
    if len(tiles) == 1:
        src = tiles[0]
    else:
        src = np.mean(np.stack(tiles), axis=0, dtype=np.float32)
    if rmap.map1 is not None:
        src = cv2.remap(src, rmap.map1, rmap.map2, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
    ss = rmap.ss
    if COMPILED and src.dtype == np.uint8 and src.ndim == 2 and ss & (ss - 1) == 0:
        # one exposure instant, grayscale: the compiled box filter and vignetting
        # (integer block sums: exact, the same bits as below)
        from ._kernels import box_vignette

        out = np.empty((rmap.height, rmap.width), dtype=np.float32)
        vig = _EMPTY2 if rmap.vignette is None else rmap.vignette
        return box_vignette(src, ss, vig, np.float32(1.0 / 255.0), out)
    img = src.astype(np.float32)
    if rmap.ss > 1:
        img = cv2.resize(img, (rmap.width, rmap.height), interpolation=cv2.INTER_AREA)
    if rmap.vignette is not None:
        # V is applied after the box filter (block mean of V): V changes by < 1e-3
        # across a pixel, so this equals filtering V * L to < 1e-3 DN at full scale
        img *= rmap.vignette if img.ndim == 2 else rmap.vignette[..., None]
    else:
        img *= np.float32(1.0 / 255.0)
    return img


def vignetting_factor(intr: CameraIntrinsics, strength: float) -> np.ndarray:
    """Pixel-centre vignetting factor (H, W) float64 (for tests and analysis)."""
    uu, vv = np.meshgrid(np.arange(intr.width, dtype=np.float64),
                         np.arange(intr.height, dtype=np.float64))
    xy = undistort_normalised(intr, np.column_stack([uu.ravel(), vv.ravel()]))
    cos4 = 1.0 / (1.0 + (xy**2).sum(axis=1)) ** 2
    return (1.0 - strength * (1.0 - cos4)).reshape(uu.shape)


def rgb565(img: np.ndarray) -> np.ndarray:
    """Quantise uint8 RGB (..., 3) to RGB565 and expand back to 8 bit (bit replication)."""
    r = img[..., 0] >> 3
    g = img[..., 1] >> 2
    b = img[..., 2] >> 3
    return np.stack([(r << 3) | (r >> 2), (g << 2) | (g >> 4), (b << 3) | (b >> 2)],
                    axis=-1).astype(np.uint8)


def expose(radiance: np.ndarray, sensor: SensorConfig, rng: np.random.Generator | None
           ) -> np.ndarray:
    """Sensor response: radiance (float32, [0, 1]) -> uint8 (or float32 if not quantised).

    ``e = clip(gain L, 0, 1) full_well_e``; shot noise N(e, e) (or Poisson(e)), read
    noise N(0, read_noise_e^2); ``DN = clip(round(255 e / full_well_e), 0, 255)``.
    For RGB565 the 8-bit RGB result is then quantised to 5/6/5 bits.

    Parameters
    ----------
    radiance : array (H, W) or (H, W, 3), float32
    sensor : SensorConfig
    rng : numpy.random.Generator or None
        Required when noise is on.
    """
    gaussian = not (sensor.shot_noise and sensor.shot_model == "poisson")
    if COMPILED and sensor.quantize and (gaussian or not sensor.noisy):
        return _expose_compiled(np.asarray(radiance, dtype=np.float32), sensor, rng)
    # in-place float32 arithmetic: few full-size temporaries (this runs per camera frame)
    dn = radiance.astype(np.float32, copy=True)
    if sensor.gain != 1.0:
        dn *= np.float32(sensor.gain)
    np.clip(dn, 0.0, 1.0, out=dn)
    fw = np.float32(sensor.full_well_e)
    if sensor.noisy:
        if rng is None:
            raise ValueError("sensor noise is on: pass a numpy.random.Generator")
        dn *= fw                                         # mean signal e [e-]
        if sensor.shot_noise and sensor.shot_model == "poisson":
            dn = rng.poisson(dn).astype(np.float32)
            if sensor.read_noise_e > 0:
                z = rng.standard_normal(dn.shape, dtype=np.float32)
                z *= np.float32(sensor.read_noise_e)
                dn += z
        else:
            # one Gaussian draw for shot + read noise: var = e + read^2
            sd = dn + np.float32(sensor.read_noise_e**2) if sensor.shot_noise else \
                np.full_like(dn, np.float32(sensor.read_noise_e**2))
            np.sqrt(sd, out=sd)
            z = rng.standard_normal(dn.shape, dtype=np.float32)
            z *= sd
            dn += z
        dn *= np.float32(255.0) / fw
    else:
        dn *= np.float32(255.0)
    np.clip(dn, 0.0, 255.0, out=dn)
    if not sensor.quantize:
        return dn
    np.rint(dn, out=dn)
    out = dn.astype(np.uint8)
    if out.ndim == 3 and sensor.color == "rgb565":
        out = rgb565(out)
    return out


def _expose_compiled(rad: np.ndarray, sensor: SensorConfig, rng: np.random.Generator | None
                     ) -> np.ndarray:
    """:func:`expose` (quantised, Gaussian or no noise) in one compiled pass
    (:func:`rendering._kernels.expose_gauss`): the same draw from ``rng`` and bits."""
    from ._kernels import expose_gauss

    fw = np.float32(sensor.full_well_e)
    if sensor.noisy:
        if rng is None:
            raise ValueError("sensor noise is on: pass a numpy.random.Generator")
        z = rng.standard_normal(rad.shape, dtype=np.float32).reshape(-1)
        scale = np.float32(255.0) / fw
    else:
        z, scale = _EMPTY1, np.float32(255.0)
    out = np.empty(rad.shape, dtype=np.uint8)
    expose_gauss(np.ascontiguousarray(rad).reshape(-1), np.float32(sensor.gain), fw,
                 np.float32(sensor.read_noise_e ** 2), bool(sensor.shot_noise), z, scale,
                 bool(sensor.noisy), out.reshape(-1))
    if out.ndim == 3 and sensor.color == "rgb565":
        out = rgb565(out)
    return out
