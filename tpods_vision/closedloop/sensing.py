"""The on-camera sensing path of a closed-loop run (a sensing profile with
``[sensing.camera] processing = "camera"``, e.g. ``openmv-h7``).

Each of the chaser's cameras free-runs on its own clock
(:class:`~tpods_vision.vision.sensing.link.LinkSimulator`): at each of its capture
instants (rounded to the loop's fine step, where the ground truth exists) the scene is
rendered, the camera's frame is processed on board
(:class:`~tpods_vision.vision.sensing.onboard.OnboardCamera`: detection, message
bytes), the message crosses the link (arrival time, or lost), and the Teensy decodes it
(:class:`~tpods_vision.vision.sensing.onboard.TeensyReader`: one PnP solve per camera
frame, or the firmware's poses), stamping each measurement with the capture time it
believes (true time plus the camera's clock offset). The runner hands a measurement to
the EKF at the first controller step at or after its arrival (the Teensy fuses at its
own rate what has arrived; the EKF replays it at its capture time).
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from tpods_vision.closedloop.vision import VisionInfo
from tpods_vision.vision.camera import RESOLUTIONS
from tpods_vision.vision.frames import FrameSource
from tpods_vision.vision.measurement import PoseMeasurement
from tpods_vision.vision.pnp import PnpConfig
from tpods_vision.vision.sensing.camera import onboard_intrinsics
from tpods_vision.vision.sensing.link import LinkSimulator
from tpods_vision.vision.sensing.onboard import OnboardCamera, TeensyCamera, TeensyReader
from tpods_vision.vision.sensing.profile import SensingProfile


def truth_corners(truth: Mapping | None, camera: str) -> dict[int, np.ndarray]:
    """Visible tags' true corners (4, 2) [px] of one camera from a FrameSet's truth."""
    if not truth:
        return {}
    for c in truth.get("cameras", []):
        if c.get("name") == camera:
            return {int(tg["id"]): np.asarray(tg["corners_px"], dtype=np.float64)
                    for tg in c.get("tags", []) if tg.get("visible", True)}
    return {}


class OnCameraSensor:
    """Callable ``(t, predicted) -> (measurements, VisionInfo)`` with ``due(t)``.

    Parameters
    ----------
    profile : SensingProfile
        An on-camera profile.
    source : FrameSource
        Renders every camera at the loop's present time (images at the sensor mode).
    observer : int
        The chaser's module index.
    cameras : sequence of str
        The chaser's camera names (each gets its own clock and link stream).
    tag_map : mapping
        id -> (module, TagSpec).
    seed : numpy.random.SeedSequence or int
        Clocks and link randomness.
    dt : float
        The loop's fine step [s].
    pnp : PnpConfig, optional
        The Teensy's PnP settings (its corner sigma is the profile's).
    """

    def __init__(self, profile: SensingProfile, source: FrameSource, observer: int,
                 cameras: Sequence[str], tag_map, seed, dt: float,
                 pnp: PnpConfig | None = None, keep_images: bool = True):
        self.profile = profile
        self.source = source
        self.observer = observer
        self.cameras = list(cameras)
        self.link = LinkSimulator(profile, self.cameras, seed)
        self.onboard = OnboardCamera(profile)
        self.reader = TeensyReader(profile, tag_map, observer, pnp)
        self.dt = float(dt)
        self.next_frame = {c: 0 for c in self.cameras}
        self.keep_images = keep_images
        self.lost: dict[str, int] = {}
        w, h = RESOLUTIONS[profile.sensor.resolution]
        ww, hh = profile.sensor.image_size
        self.offset = np.array([(w - ww) // 2, (h - hh) // 2], dtype=np.float64)
        # a source that can render a subset (RenderedFrameSource) renders only the
        # cameras whose capture is due (same bits as the full set); the frame plots
        # show each camera's latest capture
        try:
            self._subset = "cameras" in inspect.signature(source.frames_at).parameters
        except (TypeError, ValueError):
            self._subset = False
        self._latest: dict[str, np.ndarray] = {}

    def _step_of(self, cam: str, k: int) -> int:
        return int(round(self.link.clocks[cam].capture_time(k) / self.dt))

    def release(self) -> None:
        """Free the frame source's resources at the end of the run (the renderer's GL
        objects and threads: ``RenderedFrameSource.release``; ClosedLoopRunner.run
        calls it)."""
        release = getattr(self.source, "release", None)
        if release is not None:
            release()

    def due(self, t: float) -> bool:
        """Whether some camera captures at the fine step of ``t``."""
        step = int(round(t / self.dt))
        return any(self._step_of(c, self.next_frame[c]) <= step for c in self.cameras)

    def __call__(self, t: float, predicted: Mapping[int, np.ndarray] | None = None
                 ) -> tuple[list[PoseMeasurement], VisionInfo]:
        step = int(round(t / self.dt))
        due = [c for c in self.cameras if self._step_of(c, self.next_frame[c]) <= step]
        t0 = time.perf_counter()
        if not self._subset:
            fs = self.source.frames_at(t)
        else:
            want = due
            if self.keep_images and len(self._latest) < len(self.cameras):
                want = self.cameras             # the first frame plot shows all of them
            fs = self.source.frames_at(t, cameras=want)
        t1 = time.perf_counter()
        frames = {f.camera: f for f in fs.for_module(self.observer)}
        meas: list[PoseMeasurement] = []
        arrivals: list[float] = []
        corner_sq: list[float] = []
        dets: dict[str, int] = {}
        corners_seen: dict[str, list] = {}
        det_s = pnp_s = 0.0
        for cam in due:
            k = self.next_frame[cam]
            while self._step_of(cam, k + 1) <= step:      # frames the loop stepped over
                k += 1
            self.next_frame[cam] = k + 1
            f = frames[cam]
            intr = onboard_intrinsics(self.profile, f.intrinsics)
            a = time.perf_counter()
            res = self.onboard.process(f.image, intr, seq=k,
                                       t_cam_us=int(1e6 * self.link.clocks[cam].capture_time(k)),
                                       camera=cam)
            det_s += time.perf_counter() - a
            dets[cam] = len(res.detections)
            truth = truth_corners(fs.truth, cam)
            sent = {tg.tag_id: tg.corners for tg in res.message.tags}
            for d in res.detections:
                if d.tag_id not in truth:
                    continue
                c = sent.get(d.tag_id)
                c = (c - 0.5) if c is not None and res.message.message != "pose" \
                    else np.asarray(d.corners_px)
                corner_sq.extend(np.sum((c + self.offset - truth[d.tag_id]) ** 2, axis=1))
            if self.keep_images:
                corners_seen[cam] = [(d.tag_id, np.asarray(d.corners_px) + self.offset)
                                     for d in res.detections]
            dl = self.link.deliver(cam, k, len(res.message.tags))
            if dl.t_arrival is None:
                self.lost[dl.lost] = self.lost.get(dl.lost, 0) + 1
                continue
            if not res.message.tags:
                continue
            t_stamp = t + self.link.clocks[cam].offset_s
            a = time.perf_counter()
            obs, poses, _ = self.reader.observations(
                res.payload, TeensyCamera(cam, intr, np.asarray(f.T_b_c)))
            ms = self.reader.solve(obs, t_stamp) + [replace(p, t=t_stamp) for p in poses]
            pnp_s += time.perf_counter() - a
            meas.extend(ms)
            arrivals.extend([t + float(dl.latency_s)] * len(ms))
        # every camera's current image (the frame plots show all of them)
        images = None
        if self.keep_images:
            self._latest.update({c: f.image for c, f in frames.items()})
            images = dict(self._latest)
        return meas, VisionInfo(render_s=t1 - t0, detect_s=det_s, pnp_s=pnp_s,
                                detections=dets, images=images,
                                detection_corners=corners_seen if self.keep_images else None,
                                arrivals=tuple(arrivals), corner_sq=tuple(corner_sq))


def fusion_step(arrival_s: float, dt: float, every_control: int) -> int:
    """The first controller step (fine-step index) at or after ``arrival_s``."""
    k = int(math.ceil(arrival_s / dt - 1e-9))
    return int(math.ceil(k / every_control)) * every_control
