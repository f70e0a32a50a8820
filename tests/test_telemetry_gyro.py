"""An openmv-h7 run (the profile's gyro feeds the EKF) replays from its recording to
the live estimate bit for bit: the gyro samples are sent (GYRO) and ``scenario_ekf``
rebuilds the filter with the gyro state, as ``tpods run`` built it."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from test_groundstation import Running  # noqa: I001 - the loopback station helper

from tpods_vision.closedloop.assemble import execute, resolve_scenario
from tpods_vision.telemetry.loop import run_hooks
from tpods_vision.telemetry.replay import REL, replay, scenario_ekf


def test_openmv_recording_replays_with_the_gyro_bit_for_bit(tmp_path):
    sc = resolve_scenario("static-0.5m")
    sc = dataclasses.replace(sc, duration_s=1.5, sensing=dataclasses.replace(
        sc.sensing, mode="vision", profile="openmv-h7"))
    assert scenario_ekf(sc).cfg.gyro_enabled           # the live run's filter has it
    st = Running(tmp_path / "rec")
    hooks, close = run_hooks(f"udp://127.0.0.1:{st.port}", False, None, sc)
    live = execute(sc, tmp_path / "live", progress=False, plots=False, hooks=hooks)
    close()
    sent = None
    for _ in range(200):                  # wait until every datagram is in
        time.sleep(0.02)
        if sent == st.station.datagrams:
            break
        sent = st.station.datagrams
    s = st.close()
    c = s["modules"][str(sc.chaser)]
    assert c["lost"] == 0
    g = live.summary["gyro"]
    assert g["accepted"] > 0
    res = replay(tmp_path / "rec", scenario_ekf(sc))
    assert res.counts["gyro"] == c["by_type"]["gyro"] > 0
    b = live.log.columns()
    assert np.isfinite(b["est_px"]).sum() > len(live.log) // 2
    for s_ in REL:
        est = np.array([r[f"est_{s_}"] for r in res.rows])
        var = np.array([r[f"var_{s_}"] for r in res.rows])
        np.testing.assert_array_equal(est, b[f"est_{s_}"], err_msg=s_)
        np.testing.assert_array_equal(var, b[f"var_{s_}"], err_msg=s_)
