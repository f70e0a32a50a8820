"""Assembly of a swarm run: scenario -> plant, controllers, filters, sensor -> runner.

The swarm's composition root (the only place that wires the renderer into the N-module
loop, imported lazily for ``sensing.mode = "vision"``). ``tpods run`` dispatches a
``format = "swarm"`` scenario here (:func:`execute`).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from tpods_vision.swarm.runner import SensorFactory, SwarmOutcome, SwarmRunner
from tpods_vision.swarm.scenario import TABLE, SwarmScenario
from tpods_vision.swarm.sensors import MocapSwarmSensor, RenderedSwarmSensor

#: threads of the observers' pose stages (RenderedSwarmSensor ``workers``; the results
#: are the same bits for any number): one per core, at most 4
POSE_WORKERS = max(1, min(4, os.cpu_count() or 1))


#: observers from which build_vision runs the pose stages in worker processes by default
PROCESS_MIN_OBSERVERS = 8

#: which tags get the whole-tag fit in swarm runs (``build_vision(fit=...)``)
FIT = ("all", "goal", "goal-apriltag")


def goal_targets(sc: SwarmScenario) -> dict[int, set[int]]:
    """Per module, the targets its control depends on: its goal's frame (or, for a goal
    ``via`` a neighbour, that neighbour), and the targets whose estimate it shares to a
    module whose goal goes through it."""
    out: dict[int, set[int]] = {i: set() for i in range(len(sc.modules))}
    for i, m in enumerate(sc.modules):
        g = m.goal
        if not g.relative_to or g.relative_to == TABLE:
            continue
        if g.via:
            out[i].add(sc.index(g.via))
            out[sc.index(g.via)].add(sc.index(g.relative_to))
        else:
            out[i].add(sc.index(g.relative_to))
    return out


def build_vision(sc: SwarmScenario, workers: int | None = None,
                 cull: str = "no-modules", fit: str = "goal",
                 batched_pnp: bool = True, processes: bool | None = None,
                 edge_compiled: bool | None = None) -> SensorFactory:
    """The rendered sensor of a swarm scenario: one renderer over all modules (the
    module config's rig and camera at ``sensing.resolution``), one pose stage per
    observer (the two-module path's settings, closedloop.assemble.build_vision), run in
    ``workers`` threads (default :data:`POSE_WORKERS`; same bits for any number).
    The whole-tag fit's caches are sized for every tag id of the scenario and the
    camera's undistortion maps up to 8 x 8 sub-samples (refine.reserve_model_cache:
    only the cost changes). The observers' cameras are rendered in one
    :class:`~tpods_vision.rendering.batch.BatchRenderer` call per epoch without the
    renderer's ground truth (the loop never reads it; same images).

    ``cull``: the batch renderer's culling ("none"; "no-modules": cameras whose view
    provably holds no other module are not drawn, same bits; "no-tags": see
    rendering.batch). ``fit``: "all" (every detected tag gets the whole-tag fit, as the
    two-module path), "goal" (only the tags of the observer's :func:`goal_targets`; its
    other tracks, e.g. neighbours seen for keep-out, get edge-fit corners:
    ``_RoiDetector.fit_only``) or "goal-apriltag" (those other tracks get AprilTag's
    own corners: ``_RoiDetector.others_edge`` False). ``batched_pnp``: see
    :class:`~tpods_vision.swarm.sensors.RenderedSwarmSensor` (equal to rounding).
    ``processes``: the pose stages' ``workers`` in worker processes instead of threads
    (RenderedSwarmSensor ``processes``: the same bits); None (default): processes from
    :data:`PROCESS_MIN_OBSERVERS` observers on (below, the workers' start-up, about 2 s,
    costs more than the interpreter lock does). ``edge_compiled``: the detectors' edge
    fit compiled or not (``DetectorConfig.edge_compiled``, the same bits); None: the
    module config's."""
    from tpods_vision.module_config import load_module_config, load_section
    from tpods_vision.rendering.batch import BatchFrameSource, BatchRenderer
    from tpods_vision.rendering.renderer import RenderConfig, Renderer
    from tpods_vision.rendering.scene import ModuleState, SceneConfig
    from tpods_vision.vision.detection import make_tracker
    from tpods_vision.vision.detection.refine import reserve_model_cache
    from tpods_vision.vision.pose import PoseConfig, PoseEstimator, build_tag_map
    from tpods_vision.vision.rig import SIDE_FACES

    path = sc.module_config
    mcfg = load_module_config(path)
    rcfg = load_section(RenderConfig, "render", path)
    rcfg = dataclasses.replace(rcfg, camera=dataclasses.replace(
        rcfg.camera or mcfg.camera, resolution=sc.sensing.resolution))
    pcfg = load_section(PoseConfig, "pose", path)
    pcfg = dataclasses.replace(pcfg, detector=dataclasses.replace(
        pcfg.detector, backend=sc.sensing.detector))
    if edge_compiled is not None:
        pcfg = dataclasses.replace(pcfg, detector=dataclasses.replace(
            pcfg.detector, edge_compiled=bool(edge_compiled)))
    mods = tuple(ModuleState(m.state[0], m.state[1], m.state[2]) for m in sc.modules)
    scene = SceneConfig(seed=sc.seed, modules=mods)
    tag_map = build_tag_map(len(mods), mcfg.rig, mcfg.module.edge_m)
    n_workers = POSE_WORKERS if workers is None else int(workers)
    if n_workers < 1:
        raise ValueError(f"workers: expected at least 1, got {workers!r}")
    if fit not in FIT:
        raise ValueError(f"fit: expected one of {FIT}, got {fit!r}")
    goals = goal_targets(sc)

    def factory(truth_at, allowed: dict[int, set[int]]) -> RenderedSwarmSensor:
        renderer = Renderer(rcfg, mcfg)
        intr = renderer.intrinsics
        reserve_model_cache(len(tag_map), grid_points=intr.width * intr.height * 64)
        source = BatchFrameSource(BatchRenderer(renderer, scene, cull=cull), truth_at,
                                  truth=False)
        ests = {}
        for k, o in enumerate(sorted(allowed)):
            est = PoseEstimator(pcfg, tag_map)
            w = k % n_workers
            if w:       # this worker's own native detectors (see RenderedSwarmSensor)
                est.tracker = make_tracker(pcfg.detector, pcfg.roi, instance=w)
                est.detector = est.tracker.detector
            if fit != "all":
                est.detector.fit_only = frozenset(
                    tid for tid, (mod, _) in tag_map.items() if mod in goals[o])
                est.detector.others_edge = fit == "goal"
            ests[o] = est
        cams = [f"m{o}/{face}" for o in sorted(allowed) for face in SIDE_FACES]
        procs = len(ests) >= PROCESS_MIN_OBSERVERS if processes is None else processes
        return RenderedSwarmSensor(source, ests, cams, allowed, workers=n_workers,
                                   batched_pnp=batched_pnp, processes=procs)

    return factory


def build_mocap(sc: SwarmScenario, seed: np.random.SeedSequence) -> SensorFactory:
    """The motion-capture sensor (``sensing.mocap_*``) over every allowed pair."""
    s = sc.sensing

    def factory(truth_at, allowed):
        return MocapSwarmSensor(truth_at, {o: sorted(v) for o, v in allowed.items()},
                                s.mocap_pos_std_mm / 1000.0, np.radians(s.mocap_yaw_std_deg),
                                np.random.default_rng(seed))

    return factory


def build_runner(sc: SwarmScenario, progress: bool = False,
                 sensor_factory: SensorFactory | None = None) -> SwarmRunner:
    """The runner of a swarm scenario. ``sensor_factory`` replaces the scenario's own
    sensor (e.g. the corner-projection sensor); default: rendered for "vision",
    motion capture for "mocap", none for "truth"."""
    from tpods_vision.config import from_dict
    from tpods_vision.control.config import ControllerConfig
    from tpods_vision.control.controllers import make_controller
    from tpods_vision.estimation.ekf import EstimatorConfig
    from tpods_vision.estimation.imm import make_filter
    from tpods_vision.module_config import load_module_config, load_section

    mcfg = load_module_config(sc.module_config)
    plant = mcfg.plant()
    ccfg = load_section(ControllerConfig, "controller", sc.module_config)
    ecfg = load_section(EstimatorConfig, "estimator", sc.module_config)
    if sc.estimator:
        ecfg = from_dict(EstimatorConfig, sc.estimator, source=f"scenario {sc.name!r}",
                         prefix="estimator", base=ecfg)
    if sc.control.controller == "mpc":
        from tpods_vision.config import ConfigError

        raise ConfigError(f"scenario {sc.name!r}", "control.controller", "a state-feedback "
                          "controller (tracker, sdr, pinzsp, dlqr) in multi-module runs",
                          "mpc")

    def controller_factory(name, plant_, period):
        return make_controller(name, plant_, period, ccfg, actuators=mcfg.actuators)

    root = np.random.SeedSequence(sc.seed)
    s_sensor, s_runner = root.spawn(2)
    if sensor_factory is None:
        if sc.sensing.mode == "vision":
            sensor_factory = build_vision(sc)
        elif sc.sensing.mode == "mocap":
            sensor_factory = build_mocap(sc, s_sensor)
    return SwarmRunner(sc, plant, mcfg.actuators, controller_factory,
                       lambda: make_filter(ecfg, plant), sensor_factory, dt_s=mcfg.sim.dt_s,
                       seed_sequence=s_runner, edge_m=mcfg.module.edge_m, progress=progress)


def execute(sc: SwarmScenario, out: Path | None, progress: bool = False, plots: bool = True,
            sensor_factory: SensorFactory | None = None) -> SwarmOutcome:
    """Run a swarm scenario (and write its directory when ``out`` is given)."""
    from tpods_vision.io import to_jsonable
    from tpods_vision.swarm.output import write_header, write_run

    sc_dict = to_jsonable(dataclasses.asdict(sc))
    runner = build_runner(sc, progress=progress, sensor_factory=sensor_factory)
    if out is not None:
        write_header(out, sc_dict, sc.seed)
    outcome = runner.run()
    if out is not None:
        write_run(out, outcome, sc_dict, plots=plots)
    return outcome
