"""The rendered swarm sensor's speed options give the same bits as the plain path.

Independent truth here is the plain path itself (one thread, RenderedFrameSource with
ground truth, the renderer's own API): the parallel pose stages, the batched frame
source without ground truth and the fit's cache sizes must not change one bit of the
measurements.
"""

from __future__ import annotations

import numpy as np
import pytest

from tpods_vision.swarm.assemble import build_vision
from tpods_vision.swarm.runner import initial_states
from tpods_vision.swarm.scenario import convoy_scenario


def _truth_fn(sc, t_of):
    s0 = initial_states(sc)

    def truth_at(t):
        s = s0.copy()
        k = np.arange(len(s))
        s[:, 0] += 0.01 * np.sin(3.0 * t + k)        # every module moves a little
        s[:, 1] += 0.004 * t * (k % 3 - 1)
        s[:, 2] += 0.02 * np.sin(2.0 * t + 0.5 * k)
        t_of.append(t)
        return s

    return truth_at


def _measure(sensor, epochs=4):
    out = []
    for e in range(epochs):
        t = 0.1 * e
        res = sensor(t, {})
        for o in sorted(res.measurements):
            for m in res.measurements[o]:
                out.append((o, m.target, m.kind, m.n_tags, m.cameras,
                            [c.T_o_t.tobytes() for c in m.candidates],
                            [np.asarray(c.cov6).tobytes() for c in m.candidates]))
        out.append(tuple(sorted(res.detections.items())))
    return out


def _sensor(sc, **kw):
    """The rendered sensor of ``sc`` (every module observing every other); culling and
    fit policy as the plain path unless given."""
    allowed = {i: set(range(len(sc.modules))) - {i} for i in range(len(sc.modules))}
    kw = {"cull": "none", "fit": "all", "batched_pnp": False, **kw}
    return build_vision(sc, **kw)(_truth_fn(sc, []), allowed)


@pytest.fixture(scope="module")
def convoy4():
    return convoy_scenario(4, mode="vision", duration_s=0.5, seed=3)


@pytest.fixture(scope="module")
def plain(convoy4):
    """The plain path: one thread, RenderedFrameSource with the renderer's truth."""
    from tpods_vision.rendering.source import RenderedFrameSource

    s = _sensor(convoy4, workers=1)
    r = s.source.batch
    s.source = RenderedFrameSource.from_poses(r.renderer, r.scene, s.source.poses_fn)
    return _measure(s)


def test_plain_path_measures(plain):
    """The reference run does measure (several observer-target pairs, detections)."""
    ms = [m for m in plain if len(m) == 7]
    assert len(ms) >= 8
    assert len({(m[0], m[1]) for m in ms}) >= 3      # several (observer, target) pairs
    assert sum(n for m in plain if len(m) != 7 for _, n in m) >= 10


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_workers_and_batch_source_same_bits(convoy4, plain, workers):
    """Parallel pose stages (any number of threads) on the batched source without
    ground truth: the measurements and detection counts are the plain path's bits."""
    s = _sensor(convoy4, workers=workers)
    try:
        assert s.source.truth is False
        assert _measure(s) == plain
    finally:
        s.close()


def test_render_without_truth_same_images(convoy4):
    """Renderer.render(truth=False): no ground truth, the same image bits."""
    s = _sensor(convoy4, workers=1)
    r, scene = s.source.batch.renderer, s.source.batch.scene
    st = _truth_fn(convoy4, [])(0.2)
    sc_t = scene.with_states(st)
    a = r.render(sc_t, 0.2)
    b = r.render(sc_t, 0.2, truth=False)
    cams = ["m0/+x", "m2/-y"]
    c = r.render(sc_t, 0.2, cameras=cams, truth=False)
    assert a.truth is not None and b.truth is None and b.frameset.truth is None
    assert list(a.images) == list(b.images)
    for k in a.images:
        np.testing.assert_array_equal(a.images[k], b.images[k])
    assert list(c.images) == cams
    for k in cams:
        np.testing.assert_array_equal(a.images[k], c.images[k])


def test_batch_source_refuses_bad_states(convoy4):
    """The batched source names the time and the problem (shape, non-finite)."""
    from tpods_vision.rendering.batch import BatchFrameSource

    s = _sensor(convoy4, workers=1)
    bad = BatchFrameSource(s.source.batch, lambda t: np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"t=0.1 s.*\(4, 6\)"):
        bad.frames_at(0.1)
    st = initial_states(convoy4)
    st[1, 2] = np.nan
    bad = BatchFrameSource(s.source.batch, lambda t: st)
    with pytest.raises(ValueError, match="non-finite"):
        bad.frames_at(0.1)


def test_workers_validated(convoy4):
    with pytest.raises(ValueError, match="workers"):
        build_vision(convoy4, workers=0)


def test_pupil_detector_instances(convoy4):
    """instance k > 0 is another native detector with the same settings and output;
    instance 0 is the process's existing one."""
    from tpods_vision.vision.detection.backends import AprilTagDetector, pupil_detector

    d0, d1 = pupil_detector(), pupil_detector(instance=1)
    assert d0 is pupil_detector(instance=0) and d1 is not d0
    assert d1 is pupil_detector(instance=1)
    s = _sensor(convoy4, workers=1)
    img = s.source.frames_at(0.0, cameras=["m0/+x"]).frames[0].image
    a = AprilTagDetector().detect(img)
    b = AprilTagDetector(instance=1).detect(img)
    assert a and [x.tag_id for x in a] == [x.tag_id for x in b]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.corners_px, y.corners_px)


def test_reserve_model_cache_grows_only():
    from tpods_vision.vision.detection import refine

    n0, p0 = refine._MODEL_PLANES_MAX, refine._UGRID_MAX_POINTS
    refine.reserve_model_cache(n0 + 7, grid_points=p0 + 11)
    assert (refine._MODEL_PLANES_MAX, refine._UGRID_MAX_POINTS) == (n0 + 7, p0 + 11)
    refine.reserve_model_cache(1, grid_points=1)
    assert (refine._MODEL_PLANES_MAX, refine._UGRID_MAX_POINTS) == (n0 + 7, p0 + 11)


def test_cull_no_modules_same_bits(convoy4, plain):
    """cull = "no-modules" (table-only cameras not drawn, flat placeholders): the
    measurements and detection counts are the plain path's bits, and cameras were
    culled (the convoy's side cameras see no module)."""
    s = _sensor(convoy4, workers=2, cull="no-modules")
    try:
        assert _measure(s) == plain
        assert len(s.source.last.culled) >= 6
        assert s.source.last.rendered + len(s.source.last.culled) == 16
    finally:
        s.close()


def _scenario(name):
    from tpods_vision.resources import config_path
    from tpods_vision.swarm.scenario import load_swarm

    return load_swarm(config_path("scenarios", f"{name}.toml"))


@pytest.mark.parametrize("case", ["convoy-16", "formation-4", "handoff", "relay-3",
                                  "assemble-3"])
def test_culled_cameras_real_images_have_no_detection(case):
    """The premise of "no-modules": every camera it culls would have shown the table
    alone, and the detector finds nothing in those real images (at the scenario's
    start and moved; full-frame search, as the ROI tracker's full search)."""
    from tpods_vision.rendering.batch import BatchRenderer

    from tpods_vision.vision.detection import make_detector

    sc = convoy_scenario(16, mode="vision") if case == "convoy-16" else _scenario(case)
    s = _sensor(sc, workers=1)
    b = s.source.batch
    cull = BatchRenderer(b.renderer, b.scene, cull="no-modules")
    det = make_detector(s.estimators[min(s.estimators)].cfg.detector)
    st0 = initial_states(sc)
    checked = 0
    for k, t in enumerate((0.0, 0.3)):
        st = st0.copy()
        st[:, 2] += 0.15 * k * np.sin(np.arange(len(st)))      # turned a little
        culled = cull._cameras_without_modules(st, None)
        full = b.render(st, t, truth=False).frameset
        for f in full.frames:
            if f.camera in culled:
                assert det.detect(f.image, f.camera, intrinsics=f.intrinsics) == [], f.camera
                checked += 1
    assert checked >= (20 if case == "convoy-16" else 1)


def test_goal_targets():
    """The goal frame, or for a goal via a neighbour that neighbour, and the sharer's
    track of the goal frame; passive modules and table goals: none."""
    from tpods_vision.swarm.assemble import goal_targets

    relay = _scenario("relay-3")
    g = goal_targets(relay)
    a, b, c = (relay.index(x) for x in ("A", "B", "C"))
    assert g[a] == {b} and g[b] == {c} and g[c] == set()
    conv = convoy_scenario(4)
    assert goal_targets(conv) == {0: {1}, 1: {2}, 2: {3}, 3: set()}
    f4 = _scenario("formation-4")
    hub = f4.index("hub")
    assert all(v == {hub} for k, v in goal_targets(f4).items() if k != hub)


def test_fit_goal_changes_only_other_tracks(convoy4, plain):
    """fit = "goal": the goal tracks' measurements keep the plain path's bits (the
    detections of other tags never enter a goal track's solve); the other tracks'
    change (edge-fit corners), and stay within 1 mm of the plain ones here."""
    from tpods_vision.swarm.assemble import goal_targets

    goals = goal_targets(convoy4)
    s = _sensor(convoy4, workers=2, fit="goal")
    try:
        got = _measure(s)
        assert s.estimators[0].detector.fit_only == frozenset(
            tid for tid, (mod, _) in s.estimators[0].tag_map.items() if mod == 1)
    finally:
        s.close()
    ms_p = [m for m in plain if len(m) == 7]
    ms_g = [m for m in got if len(m) == 7]
    assert [m[:5] for m in ms_p] == [m[:5] for m in ms_g]
    changed = 0
    for a, b in zip(ms_p, ms_g, strict=True):
        if a[1] in goals[a[0]]:
            assert a == b
        else:
            ta = np.frombuffer(a[5][0]).reshape(4, 4)
            tb = np.frombuffer(b[5][0]).reshape(4, 4)
            assert np.linalg.norm(ta[:3, 3] - tb[:3, 3]) < 1e-3
            changed += a != b
    assert changed >= 1


def test_fit_validated(convoy4):
    with pytest.raises(ValueError, match="fit"):
        build_vision(convoy4, fit="some")


def test_detector_fit_only(convoy4):
    """fit_only: listed tags get the default (whole-tag fit) corners, the others those of
    the detector with model_refine off (edge fit), bit for bit; None = every tag."""
    from dataclasses import replace

    from tpods_vision.vision.detection import DetectorConfig
    from tpods_vision.vision.detection.backends import AprilTagDetector

    s = _sensor(convoy4, workers=1)
    f = s.source.frames_at(0.0, cameras=["m0/+x"]).frames[0]
    base = AprilTagDetector().detect(f.image, intrinsics=f.intrinsics)
    edge = AprilTagDetector(replace(DetectorConfig(), model_refine=False)).detect(
        f.image, intrinsics=f.intrinsics)
    assert base and [d.tag_id for d in base] == [d.tag_id for d in edge]
    ids = {d.tag_id for d in base}
    for only, want in ((frozenset(ids), base), (frozenset(), edge), (None, base)):
        det = AprilTagDetector()
        det.fit_only = only
        got = det.detect(f.image, intrinsics=f.intrinsics)
        assert [d.tag_id for d in got] == [d.tag_id for d in want]
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a.corners_px, b.corners_px)
    assert not np.array_equal(base[0].corners_px, edge[0].corners_px)


def _exact_empty(batch, states):
    """Cameras whose tile holds no other module at every instant the renderer draws
    (its own motion-blur instants and poses; the reference for the grown-sphere test)."""
    from tpods_vision.rendering.scene import module_pose, propagate_planar

    from tpods_vision.geometry import invert

    r = batch.renderer
    scene = batch._scene(states)
    cams = r.cameras(scene)
    edge = r.module.edge_m
    T_w_b = np.array([module_pose(s, edge) for s in states])
    offsets = r._blur_instants(scene, cams, T_w_b)
    T_sub = np.array([[module_pose(propagate_planar(s, dt)[0], edge) for s in states]
                      for dt in offsets])
    x0, x1, y0, y1 = r._optics_for(r.intrinsics)[2]
    planes = np.array([[1.0, 0.0, -x0], [-1.0, 0.0, x1], [0.0, 1.0, -y0], [0.0, -1.0, y1]])
    planes /= np.linalg.norm(planes, axis=1, keepdims=True)
    radius = 0.5 * np.sqrt(3.0) * edge * 1.02 + 1e-3
    out = set()
    for cam in cams:
        clear = True
        for k in range(len(offsets)):
            T_c_w = invert(T_sub[k, cam.module] @ cam.T_b_c_true)
            for m in range(len(states)):
                if m == cam.module:
                    continue
                p = T_c_w[:3, :3] @ T_sub[k, m][:3, 3] + T_c_w[:3, 3]
                if not (p[2] < r.cfg.near_m - radius or np.any(planes @ p < -radius)):
                    clear = False
        if clear:
            out.add(cam.name)
    return out


def test_cull_no_modules_within_exact_instants(convoy4):
    """The grown-sphere test culls a subset of the cameras the exact per-instant test
    (the renderer's own instants) finds empty, also with fast moving, turning modules;
    and most of them at the scenario's speeds."""
    from tpods_vision.rendering.batch import BatchRenderer

    sc = convoy_scenario(8, mode="vision")
    s = _sensor(sc, workers=1)
    b = BatchRenderer(s.source.batch.renderer, s.source.batch.scene, cull="no-modules")
    rng = np.random.default_rng(5)
    st0 = initial_states(sc)
    total = 0
    for trial in range(6):
        st = st0.copy()
        st[:, 2] += rng.uniform(-0.6, 0.6, len(st))
        scale = 0.0 if trial == 0 else (0.05 if trial < 3 else 2.0)   # m/s; rad/s
        st[:, 3:5] = rng.uniform(-scale, scale, (len(st), 2))
        st[:, 5] = rng.uniform(-scale, scale, len(st)) * 3
        got = b._cameras_without_modules(st, None)
        exact = _exact_empty(b, st)
        assert got <= exact, sorted(got - exact)
        if scale <= 0.05:
            assert len(got) >= len(exact) - 2
        total += len(got)
    assert total >= 30


def test_detector_others_apriltag(convoy4):
    """others_edge False: tags outside fit_only keep AprilTag's own corners (those of
    the detector with edge_refine and model_refine off), listed ones the default's."""
    from dataclasses import replace

    from tpods_vision.vision.detection import DetectorConfig
    from tpods_vision.vision.detection.backends import AprilTagDetector

    s = _sensor(convoy4, workers=1)
    f = s.source.frames_at(0.0, cameras=["m0/+x"]).frames[0]
    raw = AprilTagDetector(replace(DetectorConfig(), model_refine=False,
                                   edge_refine=False)).detect(f.image, intrinsics=f.intrinsics)
    base = AprilTagDetector().detect(f.image, intrinsics=f.intrinsics)
    ids = frozenset(d.tag_id for d in base)
    for only, want in ((frozenset(), raw), (ids, base)):
        det = AprilTagDetector()
        det.fit_only, det.others_edge = only, False
        got = det.detect(f.image, intrinsics=f.intrinsics)
        assert [d.tag_id for d in got] == [d.tag_id for d in want]
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a.corners_px, b.corners_px)


def test_shipped_defaults(convoy4, plain):
    """build_vision's defaults: culling no-modules, fit goal, batched PnP, POSE_WORKERS
    threads; on the convoy the goal tracks keep the plain path's detections and, to
    rounding, its poses."""
    from tpods_vision.swarm.assemble import POSE_WORKERS, goal_targets

    allowed = {i: set(range(4)) - {i} for i in range(4)}
    s = build_vision(convoy4)(_truth_fn(convoy4, []), allowed)
    try:
        assert s.source.batch.cull == "no-modules" and s.workers == POSE_WORKERS
        assert not s.processes          # 4 observers: threads (PROCESS_MIN_OBSERVERS)
        assert s.estimators[0].detector.fit_only is not None and s.batched_pnp
        goals = goal_targets(convoy4)
        got = [m for m in _measure(s) if len(m) == 7 and m[1] in goals[m[0]]]
        want = [m for m in plain if len(m) == 7 and m[1] in goals[m[0]]]
        assert [m[:5] for m in got] == [m[:5] for m in want] and len(got) >= 3
        for a, b in zip(want, got, strict=True):      # batched PnP: equal to rounding
            for x, y in zip(a[5] + a[6], b[5] + b[6], strict=True):
                np.testing.assert_allclose(np.frombuffer(y), np.frombuffer(x), rtol=1e-7,
                                           atol=1e-9)
    finally:
        s.close()


def test_batched_pnp_equal_to_rounding(convoy4, plain):
    """batched_pnp: the same measurements (targets, kinds, cameras, detection counts)
    with poses and covariances equal to rounding (the batched solve's own tests hold it
    to solve_single), for one and two workers."""
    for workers in (1, 2):
        s = _sensor(convoy4, workers=workers, batched_pnp=True)
        try:
            got = _measure(s)
        finally:
            s.close()
        assert len(got) == len(plain)
        for a, b in zip(plain, got, strict=True):
            if len(a) != 7:
                assert a == b
                continue
            assert a[:5] == b[:5]
            for x, y in zip(a[5] + a[6], b[5] + b[6], strict=True):
                np.testing.assert_allclose(np.frombuffer(y), np.frombuffer(x), rtol=1e-7,
                                           atol=1e-9)


def test_processes_same_bits(convoy4, plain):
    """Pose stages in two worker processes: the plain path's bits."""
    s = _sensor(convoy4, workers=2, processes=True)
    procs = list(s._procs)
    try:
        assert s.processes and len(procs) == 1      # the first group in this thread
        assert _measure(s) == plain
        assert s.pool_cpu_sum_s >= s.pool_cpu_max_s > 0.0 and s.worker_cpu_s() > 0.0
    finally:
        s.close()
    assert all(p.proc.poll() is not None for p in procs)     # none left running


@pytest.mark.slow
@pytest.mark.parametrize("workers", [2, 3])
def test_processes_batched_same_bits(convoy4, workers):
    """With batched PnP (the solve in this process, the remembered poses sent to the
    workers): the threads' bits."""
    got = []
    for procs in (False, True):
        s = _sensor(convoy4, workers=workers, batched_pnp=True, processes=procs)
        try:
            got.append(_measure(s))
        finally:
            s.close()
    assert got[0] == got[1]


def test_process_worker_failure_is_reported(convoy4):
    """An exception in a worker comes back as a RuntimeError with its traceback, one
    in this thread's group as itself, and the workers' streams stay in step (the next
    epoch runs); close is idempotent and stops the workers."""
    s = _sensor(convoy4, workers=2, processes=True)
    procs = list(s._procs)
    try:
        assert procs[0].observers == [1, 3]
        with pytest.raises(RuntimeError, match=r"swarm pose worker .*failed"):
            s(0.0, {1: {0: np.zeros((3, 3))}})          # not a 4x4 pose
        with pytest.raises(ValueError):
            s(0.1, {0: {1: np.zeros((3, 3))}})          # in this thread's group
        assert sum(s(0.2, {}).detections.values()) > 0
    finally:
        s.close()
        s.close()
    assert all(p.proc.poll() is not None for p in procs)


def test_detectors_pickle_to_the_same_output(convoy4):
    """A pickled detector (sent to a worker process) detects the same corners."""
    import pickle

    from tpods_vision.vision.detection import DetectorConfig
    from tpods_vision.vision.detection.backends import AprilTagDetector, ArucoDetector

    s = _sensor(convoy4, workers=1)
    img = s.source.frames_at(0.0, cameras=["m0/+x"]).frames[0].image
    for det in (AprilTagDetector(instance=2), ArucoDetector(DetectorConfig(backend="aruco"))):
        copy = pickle.loads(pickle.dumps(det))
        a, b = det.detect(img), copy.detect(img)
        assert a and [x.tag_id for x in a] == [x.tag_id for x in b]
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x.corners_px, y.corners_px)
