"""Compiled (numba, ``nogil``) image formation after the distortion remap: the box
filter, vignetting and the sensor (gain, noise, 8-bit quantisation) in one pass each,
instead of NumPy's dozen full-size temporaries per camera frame.

Same bits as the NumPy path (:func:`rendering.imaging.form_image` after ``cv2.remap``
and :func:`rendering.imaging.expose`), by construction:

- every float32 operation of the NumPy path is done here as the float64 operation on
  the same float32 operands, rounded to float32 once. For +, -, x, / and sqrt that is
  the correctly rounded float32 result (float64 has 53 >= 2 x 24 + 2 bits, so the
  double rounding is innocuous: S. Figueroa, "When is double rounding innocuous?",
  SIGNUM Newsl. 30(3), 1995), i.e. what NumPy's float32 arithmetic gives;
- the box filter is only taken here for a ``uint8`` sub-sample image (one exposure
  instant: the remap of an 8-bit tile is 8-bit) and ``ss`` a power of two: the block
  sum of integers <= 255 ss^2 and its product with 1 / ss^2 are exact in float32,
  whatever the order of the additions in ``cv2.resize(INTER_AREA)``;
- ``np.rint`` rounds half to even, as NumPy's.

tests/test_render_kernels.py checks the bits against the NumPy path on random and
rendered images, with each sensor effect on and off.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def box_vignette(sub, ss, vig, scale, out):  # pragma: no cover - compiled
    """Radiance (H, W) float32 of a uint8 sub-sample image (H ss, W ss): the block mean
    of each ss x ss block, times ``vig[i, j]`` (vignetting with the 1/255 folded in)
    when ``vig`` has a row, else times ``scale`` (1/255 as float32)."""
    h, w = out.shape
    inv = 1.0 / (ss * ss)
    use_vig = vig.shape[0] > 0
    s64 = np.float64(scale)
    for i in range(h):
        for j in range(w):
            if ss == 2:
                r, c = 2 * i, 2 * j
                acc = (np.int32(sub[r, c]) + np.int32(sub[r, c + 1]) + np.int32(sub[r + 1, c])
                       + np.int32(sub[r + 1, c + 1]))
            else:
                acc = np.int32(0)
                for a in range(ss):
                    for b in range(ss):
                        acc += np.int32(sub[i * ss + a, j * ss + b])
            m = np.float64(acc) * inv            # exact: an integer / 2^k
            if use_vig:
                out[i, j] = np.float32(m * np.float64(vig[i, j]))
            else:
                out[i, j] = np.float32(m * s64)
    return out


@njit(cache=True, nogil=True)
def expose_gauss(rad, gain, fw, var_add, shot, z, scale, noisy, out):  # pragma: no cover
    """The sensor of :func:`rendering.imaging.expose` for the Gaussian model, flattened:
    ``e = clip(gain L, 0, 1) fw``; ``e + z sqrt(e + read^2)`` (``shot`` False: ``z
    read``); ``DN = rint(clip(e * (255 / fw), 0, 255))`` as uint8. Without noise
    (``noisy`` False) ``DN = rint(clip(255 clip(gain L, 0, 1), 0, 255))``. All
    scalars are float32 values (``gain`` 1: no multiply, as NumPy's path)."""
    n = rad.shape[0]
    g64 = np.float64(gain)
    mul = gain != np.float32(1.0)
    f64 = np.float64(fw)
    va = np.float64(var_add)
    s64 = np.float64(scale)
    for i in range(n):
        d = np.float32(rad[i])
        if mul:
            d = np.float32(np.float64(d) * g64)
        if d < 0.0:
            d = np.float32(0.0)
        elif d > 1.0:
            d = np.float32(1.0)
        if noisy:
            d = np.float32(np.float64(d) * f64)
            if shot:
                sd = np.float32(np.float64(d) + va)
            else:
                sd = np.float32(va)
            sd = np.float32(np.sqrt(np.float64(sd)))
            zz = np.float32(np.float64(z[i]) * np.float64(sd))
            d = np.float32(np.float64(d) + np.float64(zz))
        d = np.float32(np.float64(d) * s64)
        if d < 0.0:
            d = np.float32(0.0)
        elif d > 255.0:
            d = np.float32(255.0)
        out[i] = np.uint8(np.rint(np.float64(d)))
    return out
