"""``[sensing.imu] gyro``: the sensing profile's own gyro in the closed loop's EKF (on in
both shipped profiles), wired once by the assembly; off in mocap runs and in a profile
that switches it off; bad values refused by key."""

import dataclasses

import pytest

from tpods_vision.closedloop.assemble import build_runner, resolve_scenario
from tpods_vision.closedloop.state import Hooks
from tpods_vision.config import ConfigError
from tpods_vision.imu.closedloop_hooks import (
    GYRO_Q_OBSERVER_ALPHA,
    GyroFeed,
    gyro_estimator_keys,
    profile_gyro,
)
from tpods_vision.imu.config import load_imu_config
from tpods_vision.resources import config_path
from tpods_vision.vision.sensing.profile import load_profile


def _sc(profile, mode="vision", estimator=None):
    sc = resolve_scenario("static-0.5m")
    sc = dataclasses.replace(sc, duration_s=1.0, sensing=dataclasses.replace(
        sc.sensing, profile=profile, mode=mode))
    return dataclasses.replace(sc, estimator=estimator) if estimator is not None else sc


def _feeds(hooks):
    return [h for h in (hooks.advance if hooks else []) if isinstance(h, GyroFeed)]


def test_shipped_profiles():
    assert load_profile("openmv-h7").imu.gyro is True
    assert load_profile("ideal").imu.gyro is True
    assert load_profile("ideal").ideal          # camera effects neutral: the central path


def test_openmv_vision_gets_the_gyro():
    sc0 = _sc("openmv-h7")
    sc, hooks = profile_gyro(sc0, None)
    assert len(_feeds(hooks)) == 1
    assert sc.estimator == {**gyro_estimator_keys(load_imu_config(), 1.0), **sc0.estimator,
                            "q_observer_alpha": GYRO_Q_OBSERVER_ALPHA}
    assert sc0.estimator["q_observer_alpha"] < GYRO_Q_OBSERVER_ALPHA   # the mocap tuning
    assert sc.estimator["gyro_enabled"] is True
    # the scenario's own [estimator] keys win over the profile's
    sc2, _ = profile_gyro(_sc("openmv-h7", estimator={"gyro_noise_std_radps": 0.5}), None)
    assert sc2.estimator["gyro_noise_std_radps"] == 0.5
    # the caller's hooks are not mutated; a gyro already fed is not fed twice
    mine = Hooks()
    _, h2 = profile_gyro(sc0, mine)
    assert not mine.advance and len(_feeds(h2)) == 1
    sc3, h3 = profile_gyro(sc0, h2)
    assert h3 is h2 and sc3 is sc0


@pytest.mark.parametrize("profile,mode", [("ideal", "mocap"), ("openmv-h7", "mocap")])
def test_no_gyro_elsewhere(profile, mode):
    sc0 = _sc(profile, mode)
    sc, hooks = profile_gyro(sc0, None)
    assert sc is sc0 and hooks is None
    runner = build_runner(sc0, progress=False)
    assert not _feeds(runner.hooks)


def test_switched_off_alone(tmp_path):
    src = config_path("sensing", "openmv-h7.toml").read_text()
    assert "gyro = true" in src
    p = tmp_path / "no-gyro.toml"
    p.write_text(src.replace("gyro = true", "gyro = false"))
    prof = load_profile(p)
    assert prof.imu.gyro is False
    assert dataclasses.replace(prof, imu=load_profile("openmv-h7").imu) == \
        dataclasses.replace(load_profile("openmv-h7"), description=prof.description)
    sc0 = _sc(str(p))
    assert profile_gyro(sc0, None) == (sc0, None)


def test_bad_value_is_refused(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[sensing]\nprofile = "mine"\n[sensing.imu]\ngyro = "yes"\n')
    with pytest.raises(ConfigError, match="sensing.imu.gyro"):
        load_profile(p)
    p.write_text('[sensing]\nprofile = "mine"\n[sensing.imu]\naccel = true\n')
    with pytest.raises(ConfigError, match="sensing.imu.accel"):
        load_profile(p)
