"""A swarm run frees its rendered sensor's resources when it ends: the worker processes
stop (their CPU still counted by ``worker_cpu_s``) and the renderer's GL objects are
released (moderngl keeps them otherwise: ~45 MB a run in a process that runs many,
tests/test_memory_renderer.py for the two-module loop)."""

from __future__ import annotations

import pytest

from tpods_vision.swarm import assemble
from tpods_vision.swarm.runner import initial_states
from tpods_vision.swarm.scenario import convoy_scenario


def test_swarm_run_releases_its_renderer_and_workers():
    sc = convoy_scenario(4, mode="vision", duration_s=0.2, seed=3)
    runner = assemble.build_runner(sc)
    sensor = runner.sensor
    renderer = sensor.source.batch.renderer
    runner.run()
    assert renderer._released and sensor._procs == [] and sensor._pool is None
    with pytest.raises(RuntimeError):
        sensor.source.frames_at(runner.t)        # a released renderer cannot render


def test_stopped_workers_keep_their_cpu():
    sc = convoy_scenario(4, mode="vision", duration_s=0.2, seed=3)
    allowed = {i: set(range(4)) - {i} for i in range(4)}
    s = assemble.build_vision(sc, workers=2, processes=True)(
        lambda t: initial_states(sc),
        allowed)
    procs = list(s._procs)
    s(0.0, {})
    live = s.worker_cpu_s()
    s.release()
    assert live > 0.0 and s.worker_cpu_s() >= live
    assert all(p.proc.poll() is not None for p in procs)
