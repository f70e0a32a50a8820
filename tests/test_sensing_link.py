"""The link model against closed forms: latency distribution (KS), losses, clocks."""

from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from tpods_vision.vision.sensing.link import LinkSimulator
from tpods_vision.vision.sensing.profile import load_profile

CAMS = ["m0/+x", "m0/+y", "m0/-x", "m0/-y"]


def _profile(**link):
    p = load_profile("openmv-h7")
    return replace(p, link=replace(p.link, **link))


def _latencies(p, n_frames, n_tags=2, seed=3):
    sim = LinkSimulator(p, CAMS, seed=seed)
    lat, lost = [], []
    for cam in CAMS:
        for k in range(n_frames):
            d = sim.deliver(cam, k, n_tags)
            lost.append(d.lost)
            if d.t_arrival is not None:
                lat.append(d.latency_s)
    return np.array(lat), lost, sim


def _geom(p):
    lk = p.link
    q, R = lk.crc_error_rate, lk.max_retries
    pk = np.array([q ** k * (1 - q) for k in range(R + 1)])
    return pk / pk.sum()


def test_stream_latency_matches_model():
    p = _profile(transport="stream", crc_error_rate=0.2, drop_rate=0.0)
    lat, lost, sim = _latencies(p, 2500)
    # closed form: L0 + U(-j, j) + k (Tx + timeout) + Tx, k truncated geometric
    L0 = p.sensor.exposure_s / 2 + 1 / p.sensor.fps + p.camera.processing_s
    j = p.camera.processing_jitter_s
    tx = (8 + 8 + 2 * 18 + 1) * 10 / p.link.baud          # stream header + payload + ack
    d = tx + p.link.retry_timeout_s
    pk = _geom(p)

    def cdf(x):
        x = np.asarray(x)[..., None]
        k = np.arange(pk.size)
        return np.sum(pk * np.clip((x - L0 - tx - k * d + j) / (2 * j), 0, 1), axis=-1)
    assert stats.kstest(lat, cdf).pvalue > 0.01
    assert np.mean(lat) == pytest.approx(L0 + tx + d * np.sum(np.arange(pk.size) * pk),
                                         rel=2e-3)
    # CRC losses: all max_retries + 1 attempts failed
    frac = np.mean([x == "crc" for x in lost])
    expect = 0.2 ** (p.link.max_retries + 1)
    assert stats.binomtest(int(round(frac * len(lost))), len(lost), expect).pvalue > 0.01


def test_call_latency_matches_model():
    # each camera's frame phase and the Teensy's poll phase are independent and uniform:
    # the wait for the next poll is uniform on [0, 1 / poll_hz). One frame per camera of
    # many independent systems (consecutive frames of one camera share their phase).
    p = _profile(transport="call", crc_error_rate=0.0, drop_rate=0.0)
    lat = np.array([LinkSimulator(p, CAMS, seed=s).deliver(c, s % 7, 2).latency_s
                    for s in range(1500) for c in CAMS])
    L0 = p.sensor.exposure_s / 2 + 1 / p.sensor.fps + p.camera.processing_s
    j, P = p.camera.processing_jitter_s, 1.0 / p.link.poll_hz
    tx = (44 + 8 + 2 * 18) * 10 / p.link.baud

    u = np.linspace(-j, j, 4001)          # numerical convolution of the two uniforms

    def cdf(x):
        x = np.asarray(x)[..., None]
        return np.mean(np.clip((x - L0 - tx - u) / P, 0, 1), axis=-1)
    assert stats.kstest(lat, cdf).pvalue > 0.01
    assert np.mean(lat) == pytest.approx(L0 + tx + P / 2, rel=5e-3)
    assert np.var(lat) == pytest.approx(j ** 2 / 3 + P ** 2 / 12, rel=0.05)
    # the shipped profile (240 x 240 window: 2.5 ms exposure half + 13.3 ms readout at
    # 75 fps + ~50 ms detection + 5 ms mean poll wait + 7.6 ms on the wire: ~80 ms) and
    # its QQVGA variant, whose latency sits in the 25-40 ms range
    q = load_profile("openmv-h7")
    lat_q, _, _ = _latencies(q, 500)
    assert 0.07 < np.median(lat_q) < 0.09
    qq = replace(q, sensor=replace(q.sensor, resolution="QQVGA", window=(0, 0)),
                 camera=replace(q.camera, processing_s=0.018, processing_jitter_s=0.002))
    lat_qq, _, _ = _latencies(qq, 500)
    assert 0.025 < np.median(lat_qq) < 0.045


def test_drops_and_determinism():
    p = _profile(drop_rate=0.1, crc_error_rate=0.0)
    _, lost, _ = _latencies(p, 2000)
    n = sum(x == "drop" for x in lost)
    assert stats.binomtest(n, len(lost), 0.1).pvalue > 0.01
    a, _, _ = _latencies(p, 200, seed=9)
    b, _, _ = _latencies(p, 200, seed=9)
    np.testing.assert_array_equal(a, b)


def test_clocks_free_and_syn():
    p = _profile(sync="free", clock_offset_std_s=0.002, clock_drift_ppm=50.0)
    sims = [LinkSimulator(p, CAMS, seed=s) for s in range(200)]
    ph = np.array([s.clocks[c].phase_s for s in sims for c in CAMS])
    period = 1 / p.camera.output_rate_hz
    assert stats.kstest(ph, stats.uniform(0, period).cdf).pvalue > 0.01
    off = np.array([s.clocks[c].offset_s for s in sims for c in CAMS])
    assert np.std(off) == pytest.approx(0.002, rel=0.1)
    rates = np.array([s.clocks[c].rate_hz for s in sims for c in CAMS])
    assert np.std(rates / 10.0 - 1) * 1e6 == pytest.approx(50.0, rel=0.1)
    q = _profile(sync="syn", clock_offset_std_s=0.0)
    s = LinkSimulator(q, CAMS, seed=1)
    assert {s.clocks[c].phase_s for c in CAMS} == {0.0}
    assert {s.clocks[c].rate_hz for c in CAMS} == {10.0}
    d = s.deliver("m0/+x", 3, 1)
    assert d.t_stamp == d.t_capture == pytest.approx(0.3)
    clk = s.clocks["m0/+x"]
    assert list(clk.frames_between(0.0, 0.35)) == [0, 1, 2, 3]


def test_seed_sequence_not_advanced():
    p = load_profile("openmv-h7")
    ss = np.random.SeedSequence(4)
    a, b = LinkSimulator(p, CAMS, ss), LinkSimulator(p, CAMS, ss)
    assert a.clocks == b.clocks
