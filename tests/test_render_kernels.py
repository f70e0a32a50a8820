"""The compiled image formation (rendering._kernels): the same bits as the NumPy path
(``imaging.COMPILED = False``) for every sensor switch, on random radiance and on
rendered frames, and the same draw from the noise generator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from tpods_vision.rendering import imaging
from tpods_vision.rendering.imaging import (
    SensorConfig,
    expose,
    form_image,
    pinhole_cover,
    resample_map,
)

from tpods_vision.vision.camera import CameraConfig


@pytest.fixture
def numpy_path():
    """Run a callable with the NumPy path, then restore the switch."""
    def run(f, *a, **k):
        saved = imaging.COMPILED
        imaging.COMPILED = False
        try:
            return f(*a, **k)
        finally:
            imaging.COMPILED = saved
    return run


SENSORS = {
    "default": SensorConfig(),
    "gain": SensorConfig(gain=1.7),
    "gain-low-well": SensorConfig(gain=0.6, full_well_e=123.0),
    "read-only": SensorConfig(shot_noise=False),
    "shot-only": SensorConfig(read_noise_e=0.0),
    "no-noise": SensorConfig().effects_off(),
    "rgb565": SensorConfig(color="rgb565"),
}


@pytest.mark.parametrize("name", sorted(SENSORS))
@pytest.mark.parametrize("shape", [(240, 320), (60, 80, 3)])
def test_expose_compiled_is_the_numpy_bits(name, shape, numpy_path) -> None:
    sensor = SENSORS[name]
    g = np.random.default_rng(7)
    rad = (g.random(shape, dtype=np.float32) * 1.4 - 0.2).astype(np.float32)
    # values on the rounding boundaries (half DN) and the clip limits
    rad.flat[:8] = np.array([0.5, 1.5, 2.5, 127.5, 254.5, 0.0, 255.0, 256.0]) / 255.0
    ref_rng, rng = np.random.default_rng(3), np.random.default_rng(3)
    ref = numpy_path(expose, rad, sensor, ref_rng)
    out = expose(rad, sensor, rng)
    assert out.dtype == ref.dtype == np.uint8 and out.shape == ref.shape
    np.testing.assert_array_equal(out, ref)
    # the generator was used the same way: the next number is the same
    assert ref_rng.standard_normal() == rng.standard_normal()
    # an independent check of one closed form: no noise, gain g: DN = rint(255 clip(g L))
    if not sensor.noisy:
        want = np.rint(np.clip(np.clip(rad.astype(np.float64) * sensor.gain, 0, 1) * 255,
                               0, 255))
        assert np.max(np.abs(out.astype(np.float64) - want)) <= 1.0


def test_expose_compiled_needs_a_generator_with_noise() -> None:
    with pytest.raises(ValueError, match="numpy.random.Generator"):
        expose(np.zeros((4, 4), dtype=np.float32), SensorConfig(), None)


@pytest.mark.parametrize("ss", [1, 2, 4])
@pytest.mark.parametrize("vignetting", [0.0, 0.3])
@pytest.mark.parametrize("distortion", [True, False])
def test_form_image_compiled_is_the_numpy_bits(ss, vignetting, distortion, numpy_path):
    intr = CameraConfig(resolution="QQVGA", distortion=distortion).intrinsics()
    tile = pinhole_cover(intr, ss)
    rmap = resample_map(intr, tile, vignetting)
    g = np.random.default_rng(ss)
    src = g.integers(0, 256, (tile.height, tile.width), dtype=np.uint8)
    for tiles in ([src], [src[:, :]], [src, src[::-1].copy()]):   # one instant, blurred
        ref = numpy_path(form_image, tiles, rmap)
        out = form_image(tiles, rmap)
        assert out.dtype == ref.dtype == np.float32
        np.testing.assert_array_equal(out, ref)
    # closed form: a uniform tile of value a without distortion gives a V / 255 ... here
    # with the vignette off: exactly a / 255 everywhere
    if vignetting == 0 and not distortion:
        flat = np.full((tile.height, tile.width), 200, dtype=np.uint8)
        np.testing.assert_array_equal(form_image([flat], rmap),
                                      np.float32(200) * np.float32(1 / 255))


def test_rendered_frames_are_the_numpy_bits(numpy_path) -> None:
    """Whole renders (distortion, vignetting, noise, a moving module: blurred instants
    for some cameras) with the compiled path and with the NumPy path."""
    from tpods_vision.rendering.renderer import Renderer
    from tpods_vision.rendering.scene import ModuleState, SceneConfig

    r = Renderer()
    r.reuse_still = False
    moving = SceneConfig(seed=4, modules=(ModuleState(0.0, 0.0, 0.0, u_mps=0.05, r_dps=20.0),
                                          ModuleState(0.45, 0.02, 3.0)))
    still = SceneConfig(seed=5, modules=(ModuleState(0.0, 0.0, 0.0),
                                         ModuleState(0.45, 0.02, 3.0)))
    instants = []
    for scene in (moving, still):
        for t in (0.1, 0.2):
            a = r.render(scene, t)
            instants.append(r.last_timing["blur_instants"])
            b = numpy_path(r.render, scene, t)
            assert a.images.keys() == b.images.keys()
            for k in a.images:
                np.testing.assert_array_equal(a.images[k], b.images[k], err_msg=k)
    assert max(instants) > 1 and min(instants) == 1     # blurred (float) and 8-bit paths


def test_sensor_config_fields_are_all_handled() -> None:
    """A new SensorConfig field must be looked at by the compiled path too: this lists
    the fields it was written for."""
    names = {f.name for f in dataclasses.fields(SensorConfig)}
    assert names == {"color", "exposure_s", "gain", "motion_blur", "blur_samples_max",
                     "blur_step_px", "vignetting", "shot_noise", "shot_model",
                     "full_well_e", "read_noise_e", "quantize"}
