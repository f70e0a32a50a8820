"""Assembly of a closed-loop run: scenario -> plant, controllers, EKF, vision -> runner.

The composition root of the closed loop, and the only place in the core that wires in
the renderer (imported lazily, for ``sensing.mode = "vision"``). ``tpods run``,
``tpods eval``, the tests and the benches call :func:`execute`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from tpods_vision.closedloop.runner import ClosedLoopRunner, RunOutcome, VisionFactory
from tpods_vision.closedloop.scenario import Scenario, load_scenario, shipped_scenario
from tpods_vision.closedloop.state import Hooks, TruthFn

DEFAULT_SCENARIO = "static-0.5m"
#: load the whole-tag fit's compiled kernels while a vision run is set up (the same
#: bits; False: in its first epoch, as before)
WARM_UP_DETECTION = True


def resolve_scenario(arg: str | None) -> Scenario:
    """A scenario from a file path or a shipped name (default: static-0.5m)."""
    if arg is None:
        return load_scenario(shipped_scenario(DEFAULT_SCENARIO))
    p = Path(arg)
    return load_scenario(p if p.suffix == ".toml" or p.exists() else shipped_scenario(arg))


def build_vision(sc: Scenario, module_cfg_path: str | None) -> VisionFactory:
    """The vision sensor of a scenario, as a factory of the loop's ground truth:
    ``truth_at -> VisionSensor`` over the renderer (all cameras of all modules, drawn
    at the states ``truth_at(t)``) and the pose stage (imports the renderer)."""
    from tpods_vision.closedloop.vision import VisionSensor
    from tpods_vision.module_config import load_module_config, load_section
    from tpods_vision.rendering.renderer import RenderConfig, Renderer
    from tpods_vision.rendering.scene import ModuleState, SceneConfig
    from tpods_vision.rendering.source import RenderedFrameSource
    from tpods_vision.vision.pose import PoseConfig, PoseEstimator, build_tag_map

    mcfg = load_module_config(module_cfg_path)
    rcfg = load_section(RenderConfig, "render", module_cfg_path)
    rcfg = dataclasses.replace(rcfg, camera=dataclasses.replace(
        rcfg.camera or mcfg.camera, resolution=sc.sensing.resolution))
    pcfg = load_section(PoseConfig, "pose", module_cfg_path)
    pcfg = dataclasses.replace(pcfg, detector=dataclasses.replace(
        pcfg.detector, backend=sc.sensing.detector))
    mods = tuple(ModuleState(m.state[0], m.state[1], m.state[2]) for m in sc.modules)
    scene = SceneConfig(seed=sc.seed, modules=mods)
    from tpods_vision.vision.sensing.profile import load_profile, pose_overrides

    profile = load_profile(sc.sensing.profile)
    # the profile's measurement model of the central pose stage ([sensing.pose])
    pcfg = pose_overrides(profile, pcfg, source=str(sc.sensing.profile))
    if not profile.ideal:
        return _build_profile_vision(sc, profile, mcfg, rcfg, pcfg, scene)

    def factory(truth_at: TruthFn) -> VisionSensor:
        source = RenderedFrameSource.from_poses(Renderer(rcfg, mcfg), scene, truth_at)
        # the module config's rig (tag sizes, layout), as the renderer draws it
        est = PoseEstimator(pcfg, build_tag_map(len(mods), mcfg.rig, mcfg.module.edge_m))
        # the whole-tag fit's compiled kernels loaded now, not in the first epoch
        # (its detector on a synthetic tag: no state kept, only the cost moves)
        if WARM_UP_DETECTION:
            est.warm_up()
        return VisionSensor(source, est, sc.chaser)

    return factory


def _build_profile_vision(sc: Scenario, profile, mcfg, rcfg, pcfg, scene) -> VisionFactory:
    """The vision factory of a non-ideal sensing profile: the renderer at the profile's
    sensor mode, noise and optics; on-camera processing and link
    (:class:`~tpods_vision.closedloop.sensing.OnCameraSensor`), or the central pose
    stage on the profile's images (host processing, fixed latency)."""
    from tpods_vision.closedloop.sensing import OnCameraSensor
    from tpods_vision.closedloop.vision import VisionSensor
    from tpods_vision.config import ConfigError
    from tpods_vision.rendering.renderer import Renderer
    from tpods_vision.rendering.source import RenderedFrameSource
    from tpods_vision.vision.pose import PoseEstimator, build_tag_map
    from tpods_vision.vision.rig import SIDE_FACES
    from tpods_vision.vision.sensing.profile import render_sensor_overrides

    src = sc.sensing.profile
    if profile.link.model != "fixed" and not profile.on_camera:
        raise ConfigError(src, "sensing.camera.processing", "'camera' with "
                          "sensing.link.model = 'uart'", profile.camera.processing)
    rcfg = dataclasses.replace(
        rcfg, camera=dataclasses.replace(rcfg.camera or mcfg.camera,
                                         resolution=profile.sensor.resolution
                                         if profile.on_camera else sc.sensing.resolution),
        sensor=render_sensor_overrides(profile, rcfg.sensor, source=src),
        optics=profile.optics)
    n = len(scene.modules)
    tag_map = build_tag_map(n, mcfg.rig, mcfg.module.edge_m)   # the rig rendered
    cams = [f"m{sc.chaser}/{face}" for face in SIDE_FACES]
    seed = np.random.SeedSequence(sc.seed, spawn_key=(7,))     # clocks and link

    def factory(truth_at: TruthFn):
        source = RenderedFrameSource.from_poses(Renderer(rcfg, mcfg), scene, truth_at)
        if not profile.on_camera:
            return VisionSensor(source, PoseEstimator(pcfg, tag_map), sc.chaser)
        return OnCameraSensor(profile, source, sc.chaser, cams, tag_map, seed,
                              mcfg.sim.dt_s, pnp=pcfg.pnp)

    return factory


def build_runner(sc: Scenario, progress: bool = True,
                 hooks: Hooks | None = None, pipeline: bool = True) -> ClosedLoopRunner:
    """The runner of a scenario: plant (with the scenario's thrust limit), controllers
    (with the allocator the failed thrusters need), EKF, vision sensor, noise streams.
    ``pipeline``: overlap detection with the next epoch's rendering where it gives the
    same bits (:class:`~tpods_vision.closedloop.runner.ClosedLoopRunner`)."""
    from tpods_vision.config import from_dict
    from tpods_vision.control.allocation import Allocator, LeastSquaresAllocator
    from tpods_vision.control.config import ControllerConfig
    from tpods_vision.control.controllers import make_controller
    from tpods_vision.estimation.ekf import EstimatorConfig
    from tpods_vision.estimation.imm import make_filter  # RelativeEKF or the IMM
    from tpods_vision.imu.closedloop_hooks import profile_gyro
    from tpods_vision.module_config import load_module_config, load_section

    # the sensing profile's own gyro ([sensing.imu] gyro: openmv-h7) into the EKF
    sc, hooks = profile_gyro(sc, hooks)
    mcfg = load_module_config(sc.module_config)
    plant = mcfg.plant()
    if sc.thrusters.thrust_max_N:
        plant = dataclasses.replace(plant, params=dataclasses.replace(
            plant.params, thrust_max_N=sc.thrusters.thrust_max_N))
    ccfg = load_section(ControllerConfig, "controller", sc.module_config)
    ecfg = load_section(EstimatorConfig, "estimator", sc.module_config)
    if sc.estimator:
        ecfg = from_dict(EstimatorConfig, sc.estimator, source=f"scenario {sc.name!r}",
                         prefix="estimator", base=ecfg)

    def controller_factory(name, plant_, period, failed):
        if name == "mpc":       # MPC options from the scenario (closedloop.failures)
            from tpods_vision.closedloop.failures import scenario_mpc_config
            from tpods_vision.control.mpc import make_mpc

            return make_mpc(plant_, period, ccfg, mcfg.actuators, scenario_mpc_config(sc),
                            tuple(f - 1 for f in failed))
        c = make_controller(name, plant_, period, ccfg, actuators=mcfg.actuators)
        ls = sc.thrusters.allocation == "least-squares"
        if failed or ls:   # the allocator must know the failed thrusters (0-based)
            cls = LeastSquaresAllocator if ls else Allocator
            c.allocator = cls(plant_.B, plant_.params.thrust_max_N,
                              tuple(f - 1 for f in failed))
        return c

    vision = build_vision(sc, sc.module_config) if sc.sensing.mode == "vision" else None
    seeds = np.random.SeedSequence(sc.seed).spawn(2)
    if sc.thrusters.fails:      # thrusters lost during the run (closedloop.failures)
        from tpods_vision.closedloop.failures import MidRunFailure

        hooks = hooks if hooks is not None else Hooks()
        hooks.advance.append(MidRunFailure(sc.thrusters.fail_at_s, sc.thrusters.fails,
                                           sc.thrusters.fault_detect_s))
    shared = None
    if sc.shared_command.enabled:   # the target's command over the link (shared_command)
        from tpods_vision.closedloop.shared_command import SharedCommandLink

        shared = SharedCommandLink(sc.shared_command, plant, mcfg.actuators,
                                   plant.params.thrust_max_N,
                                   sc.target.controller_period_s, sc.seed)
        hooks = hooks if hooks is not None else Hooks()
        hooks.advance.append(shared)
    return ClosedLoopRunner(sc, plant, mcfg.actuators, controller_factory,
                            lambda: make_filter(ecfg, plant), vision=vision,
                            dt_s=mcfg.sim.dt_s, rng=np.random.default_rng(seeds[0]),
                            progress=progress, hooks=hooks, pipeline=pipeline,
                            shared_command=shared)


def execute(sc: Scenario, out: Path | None, progress: bool = True,
            plots: bool = True, hooks: Hooks | None = None,
            pipeline: bool = True) -> RunOutcome:
    """Run a scenario (and write its directory when ``out`` is given); ``pipeline``:
    see :func:`build_runner` (the same bits either way)."""
    from tpods_vision.closedloop.output import write_run, write_run_header
    from tpods_vision.io import to_jsonable

    runner = build_runner(sc, progress=progress, hooks=hooks, pipeline=pipeline)
    sc_dict = to_jsonable(dataclasses.asdict(sc))
    if out is not None:
        write_run_header(out, sc_dict, sc.seed)
    outcome = runner.run()
    from tpods_vision.imu.closedloop_hooks import GyroFeed

    feeds = [h for h in runner.hooks.advance if isinstance(h, GyroFeed)]
    if feeds:       # the module's gyro fed the EKF (samples taken, updates accepted)
        outcome.summary["gyro"] = {"samples": feeds[0].samples,
                                   "accepted": feeds[0].accepted}
    if runner.shared_command is not None:
        outcome.summary["shared_command"] = runner.shared_command.summary()
    if sc.thrusters.fails and outcome.log:
        from tpods_vision.closedloop.failures import failure_summary

        outcome.summary["failure"] = failure_summary(outcome.log, sc.thrusters.fail_at_s)
    if out is not None:
        write_run(out, outcome, sc_dict, plots=plots)
    return outcome
