"""Sensing profiles: shipped tables load; bad input is refused naming the file and key."""

import dataclasses
import math

import pytest

from tpods_vision.config import ConfigError
from tpods_vision.resources import config_path
from tpods_vision.vision.sensing.profile import (
    ROUNDING_SIGMA_PX,
    ImuFeed,
    SensingProfile,
    load_profile,
)


def write(tmp_path, text):
    p = tmp_path / "prof.toml"
    p.write_text(text)
    return p


def test_shipped_profiles_load():
    ideal = load_profile("ideal")
    assert ideal.ideal and ideal == load_profile(None)
    # every camera effect neutral; the measurement model and the gyro are its own keys
    assert ideal == SensingProfile(profile="ideal", description=ideal.description,
                                   imu=ImuFeed(gyro=True),
                                   pose={"corner_covariance": "fit", "corner_floor_px": 0.015})
    omv = load_profile("openmv-h7")
    assert not omv.ideal and omv.on_camera
    # the 240 x 240 window of the QVGA readout (75 fps), the Teensy's planar solve
    assert omv.sensor.image_size == (240, 240) and omv.sensor.fps == 75.0
    assert omv.sensor.image_size[0] * omv.sensor.image_size[1] <= omv.sensor.max_pixels
    assert omv.camera.solver == "planar"
    assert omv.optics.rolling_shutter.enabled
    assert omv.camera.message == "corners-int"
    # integer corners: the Teensy's corner sigma includes 1/sqrt(12) in quadrature
    # (white), inflated for the frame-to-frame correlation (test_sensing_consistency)
    white = dataclasses.replace(omv.camera, rounding_correlation="white")
    assert white.corner_sigma_px == pytest.approx(math.hypot(0.1, 1 / math.sqrt(12)))
    assert omv.camera.corner_sigma_px > white.corner_sigma_px
    assert ROUNDING_SIGMA_PX == pytest.approx(0.288675, abs=1e-6)


def test_copy_and_edit(tmp_path):
    src = load_profile("openmv-h7")
    text = config_path("sensing", "openmv-h7.toml").read_text()
    p = write(tmp_path, text.replace('message = "corners-int"', 'message = "pose"'))
    prof = load_profile(p)
    assert prof.camera.message == "pose" and prof.sensor == src.sensor


@pytest.mark.parametrize("body, key", [
    ('[sensing]\nprofile = "x"\n[sensing.sensor]\nresolution = "QVGA"\nmax_pixels = 65535\n',
     "sensing.sensor.resolution"),
    ('[sensing]\nprofile = "x"\n[sensing.sensor]\nresolution = "VGA"\nwindow = [256, 256]\n'
     'max_pixels = 65535\n', "sensing.sensor.window"),
    ('[sensing]\nprofile = "x"\n[sensing.camera]\nprocessing_s = -0.01\n',
     "sensing.camera.processing_s"),
    ('[sensing]\nprofile = "x"\n[sensing.camera]\nprocessing_s = 0.01\n'
     'processing_jitter_s = 0.02\n', "sensing.camera"),
    ('[sensing]\nprofile = "x"\n[sensing.link]\nmodel = "uart"\nbaud = 9600.0\n',
     "sensing.link.baud"),
    ('[sensing]\nprofile = "x"\n[sensing.link]\nretry_timeout_s = -1.0\n',
     "sensing.link.retry_timeout_s"),
    ('[sensing]\nprofile = "x"\n[sensing.link]\ncrc_error_rate = nan\n',
     "sensing.link"),
    ('[sensing]\nprofile = "x"\n[sensing.camera]\nprocessing_s = inf\n',
     "sensing.camera"),
    ('[sensing]\nprofile = "x"\n[sensing.link]\nbogus = 1\n', "sensing.link.bogus"),
    ('[sensing]\nprofile = "x"\n[sensing.camera]\nmessage = "jpeg"\n',
     "sensing.camera.message"),
    ('[sensing]\nprofile = "x"\n[sensing.optics]\npsf_sigma_px = -1.0\n',
     "sensing.optics.psf_sigma_px"),
])
def test_bad_input_names_file_and_key(tmp_path, body, key):
    p = write(tmp_path, body)
    with pytest.raises(ConfigError) as e:
        load_profile(p)
    msg = str(e.value)
    assert str(p) in msg and f"'{key}" in msg


def test_baud_closed_form(tmp_path):
    # 4 corners-int tags: payload 8 + 4 * 18 = 80 B, call framing 44 B -> 124 B = 1240
    # bits; at 10 Hz one message per frame needs more than 12400 baud.
    base = '[sensing]\nprofile = "x"\n[sensing.link]\nmodel = "uart"\nbaud = {}\n'
    load_profile(write(tmp_path, base.format(12500.0)))
    with pytest.raises(ConfigError, match="sensing.link.baud"):
        load_profile(write(tmp_path, base.format(12300.0)))
    assert load_profile("openmv-h7").wire_bytes(4) == 124


def test_window_240_fits_and_256_does_not(tmp_path):
    ok = load_profile(write(tmp_path, '[sensing]\nprofile = "x"\n[sensing.sensor]\n'
                                      'resolution = "QVGA"\nwindow = [240, 240]\n'
                                      'max_pixels = 65535\n'))
    assert ok.sensor.image_size == (240, 240) and ok.sensor.fps == 75.0


def test_unknown_profile_name():
    with pytest.raises(ValueError, match="no shipped sensing profile"):
        load_profile("gopro")


def test_pose_overrides_are_validated(tmp_path):
    from tpods_vision.vision.pose import PoseConfig
    from tpods_vision.vision.sensing.profile import pose_overrides

    p = write(tmp_path, '[sensing]\nprofile = "mine"\n[sensing.pose]\n'
                        'corner_covariance = "guess"\n')
    with pytest.raises(ConfigError, match="sensing.pose.corner_covariance"):
        load_profile(p)
    p = write(tmp_path, '[sensing]\nprofile = "mine"\n[sensing.pose]\ncorner_floor_px = nan\n')
    with pytest.raises(ConfigError, match="sensing.pose.corner_floor_px"):
        load_profile(p)
    p = write(tmp_path, '[sensing]\nprofile = "mine"\n[sensing.pose.pnp]\nbogus = 1\n')
    with pytest.raises(ConfigError, match="sensing.pose.pnp.bogus"):
        load_profile(p)
    base = PoseConfig()
    fit = load_profile("ideal")          # the shipped measurement model: the fit's own
    assert fit.ideal                     # covariance; still the central path
    out = pose_overrides(fit, base)
    assert out.corner_covariance == "fit" and out.corner_floor_px == 0.015
    assert out.pnp == base.pnp and out.detector == base.detector
    # switched off alone: back to the fixed corner sigma of [pose.pnp]
    src = config_path("sensing", "ideal.toml").read_text()
    assert src.count('corner_covariance = "fit"') == 1
    p = write(tmp_path, src.replace('corner_covariance = "fit"', 'corner_covariance = "fixed"'))
    off = pose_overrides(load_profile(p), base)
    assert off.corner_covariance == "fixed" and off.pnp == base.pnp
    assert pose_overrides(load_profile("openmv-h7"), base) is base
