"""The openmv-h7 sensing profile in the closed loop: per-camera free-running capture,
link delivery at the Teensy's 10 Hz, integer corners, summary keys; the ideal profile
is the original path."""

import dataclasses

import numpy as np
import pytest

from tpods_vision.closedloop.assemble import build_runner, resolve_scenario
from tpods_vision.closedloop.sensing import OnCameraSensor, fusion_step
from tpods_vision.config import ConfigError


def _scenario(profile, duration=1.2, seed=None):
    sc = resolve_scenario("static-0.5m")
    sc = dataclasses.replace(sc, duration_s=duration,
                             sensing=dataclasses.replace(sc.sensing, profile=profile))
    return dataclasses.replace(sc, seed=seed) if seed is not None else sc


def test_fusion_step():
    # arrival 0.1234 s, dt 1 ms, controller every 100 steps: fused at step 200 (0.2 s)
    assert fusion_step(0.1234, 1e-3, 100) == 200
    assert fusion_step(0.2, 1e-3, 100) == 200
    assert fusion_step(0.2004, 1e-3, 100) == 300


@pytest.fixture(scope="module")
def openmv_run():
    runner = build_runner(_scenario("openmv-h7"), progress=False)
    captured, delivered = [], []
    runner.hooks.sense.append(lambda ls, meas: captured.append((ls.k, list(meas),
                                                               list(ls.pending))))
    runner.hooks.deliver.append(lambda ls, res: delivered.append((ls.k, [m for m, _ in res])))
    outcome = runner.run()
    return runner, outcome, captured, delivered


def test_openmv_profile_in_the_loop(openmv_run):
    runner, outcome, captured, delivered = openmv_run
    s = outcome.summary
    assert s["sensing_profile"] == "openmv-h7"
    # the Teensy receives integer corners (a near-static tag samples few sub-pixel
    # phases, so the 1/sqrt(12) floor holds only over random poses: test_sensing_camera)
    assert 0.05 < s["corner_rms_px"] < 1.5
    lo, hi = s["nees_bounds"]
    assert 0 < lo < 3 < hi
    every = runner.schedule().every_control
    # each camera captures on its own clock: capture steps are not the 10 Hz grid
    steps = sorted({k for k, _, _ in captured})
    assert any(k % every for k in steps)
    # measurements are stamped at their capture time (plus the clock offset, < 5 ms)
    # and fused at a controller step after their arrival
    for k, ms in delivered:
        assert k % every == 0
        for m in ms:
            assert 0.0 < k * 1e-3 - m.t < 0.25
    assert sum(len(ms) for _, ms in delivered) >= 5
    assert any(m.kind in ("multi", "single") for _, ms in delivered for m in ms)
    # the profile's gyro ([sensing.imu] gyro) fed the EKF at its output rate
    from tpods_vision.imu.closedloop_hooks import GyroFeed

    feeds = [h for h in runner.hooks.advance if isinstance(h, GyroFeed)]
    assert len(feeds) == 1 and feeds[0].samples >= int(1.2 / feeds[0].period) - 1
    assert feeds[0].accepted > 0
    # snapshots carry every camera's image (frames.png draws all four)
    assert outcome.snapshots and sorted(outcome.snapshots[0].images) == \
        sorted(f"m0/{f}" for f in ("+x", "+y", "-x", "-y"))


def test_openmv_capture_times_follow_the_clocks(openmv_run):
    runner, _, captured, _ = openmv_run
    # rebuild the sensor's clocks: the same seed gives the same capture instants
    ls = runner.setup()
    sensor = ls.parts.vision
    assert isinstance(sensor, OnCameraSensor)
    want = sorted({int(round(clk.capture_time(k) / 1e-3)) for clk in sensor.link.clocks.values()
                   for k in range(20) if clk.capture_time(k) <= 1.2 + 1e-9})
    assert sorted({k for k, _, _ in captured}) == want


def test_bad_profile_is_refused(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[sensing]\nprofile = "mine"\n[sensing.camera]\nprocessing = "camera"\n'
                 '[sensing.link]\nmodel = "uart"\nbaud = 1200.0\n')
    with pytest.raises(ConfigError, match="sensing.link.baud"):
        build_runner(_scenario(str(p)), progress=False)


@pytest.mark.slow
def test_openmv_run_is_deterministic():
    a = build_runner(_scenario("openmv-h7", 0.8), progress=False).run()
    b = build_runner(_scenario("openmv-h7", 0.8), progress=False).run()
    ca, cb = a.log.columns(), b.log.columns()
    for k in ca:
        np.testing.assert_array_equal(ca[k], cb[k])
