"""Closed-loop telemetry: what the chaser's Teensy would send, as the run goes.

:func:`telemetry_hooks` returns :class:`~tpods_vision.closedloop.state.Hooks` for
``tpods run --telemetry udp://HOST:PORT [--no-pace]`` and ``--rerun FILE.rrd``: after
the stages of the runner they emit, from the chaser (the module that runs the EKF):

* per delivered measurement (deliver stage): MEASUREMENT (capture time, delivery time,
  the candidates' planar poses and covariances: everything the EKF uses of it);
* per vision epoch (sense stage): DETECTIONS, one per camera of the chaser; to the
  Rerun file only, the camera images of the epochs the runner keeps (its snapshots);
* per controller step (control stage), in this order: THRUST (command, the thrust the
  EKF was given as its known input, mean thrust, valve fraction and states), STATE
  (estimate and covariance diagonal), TRUTH (simulated module: true relative state and
  world poses), CONTROL (mode and set point);
* LINK once per simulated second.

The EKF's known thrust input is computed inside the control stage; to send it exactly,
the first sense hook wraps ``LoopParts.known_thrust`` with a callable that returns the
same value and keeps a copy (the documented way to extend the loop: replace a part).
The run's numbers do not change (tests/test_telemetry_loop.py checks the run's log bit
for bit with and without telemetry).

A module that flies under its own controller (a ``controlled`` target) sends, per
controller step, its own THRUST (the PWM command it runs, duty x Tmax; mean thrust and
valve fraction over the step; no EKF input: NaN), TRUTH (its world pose, the chaser's,
and the chaser's state relative to it) and CONTROL (its reference pose), under its own
module id and sequence numbers.

Emitters are callables ``(module, payload, t_capture)``: one :class:`TelemetrySender`
per module (UDP) and/or a :class:`RerunEmitter` (a Rerun file, through the same logger
as the live view).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from tpods_vision.telemetry import protocol as P

Emitter = Callable[[int, P.Payload, float], None]


class _KnownThrustTap:
    """Wraps LoopParts.known_thrust: same result, last value kept."""

    def __init__(self, fn):
        self.fn = fn
        self.last: np.ndarray | None = None

    def __call__(self, bank, cmd):
        out = self.fn(bank, cmd)
        self.last = np.array(out, dtype=np.float64, copy=True)
        return out


class _GyroTap:
    """Wraps a filter's ``update_gyro``: the same call and result, and each sample sent
    as a GYRO message (at the call, so that its place in the sequence is the place of
    the update among the filter's other inputs: replay applies it there)."""

    def __init__(self, fn, emit):
        self.fn, self.emit = fn, emit

    def __call__(self, t, rate):
        out = self.fn(t, rate)
        self.emit(P.Gyro(float(rate)), float(t))
        return out


class RerunEmitter:
    """Logs payloads into a Rerun recording saved to ``path`` (entities of the live view,
    tpods_vision.viewer.telemetry), as if the station had received them."""

    def __init__(self, path: str, module: int = 0):
        from tpods_vision.viewer.blueprint import default_blueprint
        from tpods_vision.viewer.serve import new_recording
        from tpods_vision.viewer.telemetry import TelemetryLogger

        self.path, self.module = path, module
        self.rec = self.logger = None
        self._imports = (default_blueprint, new_recording, TelemetryLogger)
        self.seq: dict[int, int] = {}

    def _open(self) -> None:
        default_blueprint, new_recording, TelemetryLogger = self._imports
        self.rec = new_recording("tpods-run")
        self.rec.save(self.path, default_blueprint=default_blueprint(self.module))
        self.logger = TelemetryLogger(self.rec)

    def __call__(self, module: int, payload: P.Payload, t_capture: float) -> None:
        if self.rec is None:       # the file is made on the first message
            self._open()
        seq = self.seq.get(module, 0)
        msg = P.decode(P.encode(payload, module, seq, t_capture, time.time(),
                                P.FLAG_SIMULATED))
        self.seq[module] = seq + 1
        self.logger.log(msg, time.time())

    def log_images(self, t: float, images: dict) -> None:
        """Camera images (name "m{i}/{face}" -> uint8 array) at capture time ``t``, in
        each camera's image plane under its detections."""
        import rerun as rr

        from tpods_vision.viewer.scene import FACE_ENTITY, camera_entity

        if self.rec is None:
            self._open()
        self.rec.set_time("sim_time", duration=t)
        for name, img in images.items():
            mod, _, face = name.partition("/")
            if face in FACE_ENTITY and mod[1:].isdigit():
                self.rec.log(f"{camera_entity(int(mod[1:]), face)}/image", rr.Image(img))

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()


def _detections(ls) -> list[P.Detections]:
    vision = ls.parts.vision
    est = getattr(vision, "estimator", None)
    dets = getattr(est, "last_detections", None) or {}
    out = []
    for cam, ds in sorted(dets.items()):
        tags = tuple(P.TagDetection(int(d.tag_id), tuple(float(v) for v in
                                                        np.asarray(d.corners_px).reshape(8)))
                     for d in ds[:P.MAX_TAGS])
        out.append(P.Detections(camera=cam[:15], tags=tags, truncated=len(ds) > P.MAX_TAGS))
    return out


def measurement_payload(mm, t_deliver: float) -> P.Measurement:
    """A PoseMeasurement as a MEASUREMENT payload (its EKF-facing part)."""
    cands = tuple(P.Candidate(tuple(float(v) for v in np.asarray(c.planar).reshape(3)),
                              tuple(float(v) for v in np.asarray(c.cov3).reshape(9)),
                              float(c.reproj_rms_px)) for c in mm.candidates[:8])
    return P.Measurement(target=int(mm.target), kind=mm.kind, n_tags=int(mm.n_tags),
                         t_deliver=float(t_deliver), candidates=cands)


def telemetry_hooks(emitters: list[Emitter], controller: str = "", hooks=None):
    """Hooks (new, or appended to ``hooks``) that send the chaser's telemetry."""
    from tpods_vision.closedloop.relative import desired_control_pose, relative_state
    from tpods_vision.closedloop.state import Hooks

    hooks = hooks if hooks is not None else Hooks()
    tap: dict[str, _KnownThrustTap] = {}
    next_link = [0.0]
    sent = [0]
    marks: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}
    chaser = [0]
    seen_snapshots = [0]

    def emit_to(module: int, p: P.Payload, t: float) -> None:
        for e in emitters:
            e(module, p, t)
        sent[0] += 1

    def emit(p: P.Payload, t: float) -> None:
        emit_to(chaser[0], p, t)

    def other_modules(ls, t: float) -> None:
        """Modules that fly under their own controller (a controlled target)."""
        for i, motion in enumerate(ls.parts.motions):
            bank = getattr(motion, "bank", None)
            if bank is None or i == ls.chaser:
                continue
            imp, vo = np.asarray(bank.impulse_Ns), np.asarray(bank.valve_open_s)
            t0, imp0, vo0 = marks.get(i, (0.0, np.zeros_like(imp), np.zeros_like(vo)))
            span = t - t0
            mean = (imp - imp0) / span if span > 0 else np.zeros_like(imp)
            frac = (vo - vo0) / span if span > 0 else np.zeros_like(vo)
            marks[i] = (t, imp.copy(), vo.copy())
            n = len(imp)
            cmd = np.asarray(bank.duty, dtype=float).reshape(-1) * float(bank.thrust_max)
            valves = int(sum(1 << j for j, v in enumerate(np.asarray(bank.valve_open)
                                                          .reshape(-1)) if v))
            emit_to(i, P.Thrust(cmd=tuple(map(float, cmd)), known=(float("nan"),) * n,
                                mean=tuple(map(float, mean)), valve_frac=tuple(map(float, frac)),
                                valves=valves), t)
            own, other = ls.states[i], ls.states[ls.chaser]
            emit_to(i, P.Truth(target=int(ls.chaser),
                               x=tuple(map(float, relative_state(own, other)[:7])),
                               observer_pose=tuple(map(float, own[:3])),
                               target_pose=tuple(map(float, other[:3]))), t)
            ref = getattr(motion, "ref", None)
            sp = np.asarray(ref.at(t)[0], dtype=float)[:3] if ref is not None else own[:3]
            name = type(getattr(motion, "ctrl", None)).__name__
            emit_to(i, P.Control(mode="track", controller=name[:16],
                                 setpoint=tuple(map(float, sp)), standoff_m=0.0), t)

    def install(ls) -> None:
        """The taps, at the first hook call (a sensor on its own clocks, openmv-h7,
        may first capture after the first controller step)."""
        if "k" in tap:
            return
        tap["k"] = _KnownThrustTap(ls.parts.known_thrust)
        ls.parts.known_thrust = tap["k"]
        ekf = ls.parts.ekf            # a gyro feeding the filter (GyroFeed) is sent
        if ekf is not None and hasattr(ekf, "update_gyro"):
            ekf.update_gyro = _GyroTap(ekf.update_gyro, emit)

    def on_sense(ls, meas) -> None:
        chaser[0] = int(ls.chaser)
        install(ls)
        for d in _detections(ls):
            emit(d, ls.t)
        if len(ls.snapshots) > seen_snapshots[0]:      # images kept this epoch
            seen_snapshots[0] = len(ls.snapshots)
            snap = ls.snapshots[-1]
            for e in emitters:
                if hasattr(e, "log_images"):
                    e.log_images(float(snap.t), snap.images)

    def on_deliver(ls, results) -> None:
        for mm, _res in results:
            emit(measurement_payload(mm, ls.t), float(mm.t))

    def on_control(ls, row) -> None:
        chaser[0] = int(ls.chaser)
        t = float(row.t)
        n = len(row.cmd)
        known = tap["k"].last if "k" in tap and tap["k"].last is not None \
            else np.full(n, np.nan)
        install(ls)
        valves = int(sum(1 << j for j, v in enumerate(np.asarray(row.valve).reshape(-1)) if v))
        emit(P.Thrust(cmd=tuple(map(float, row.cmd)), known=tuple(map(float, known)),
                      mean=tuple(map(float, row.thrust)),
                      valve_frac=tuple(map(float, row.valve_frac)), valves=valves), t)
        init = bool(np.all(np.isfinite(row.z_est)))
        emit(P.State(target=int(ls.target), initialised=init,
                     x=tuple(map(float, row.z_est[:7])),
                     var=tuple(float(row.P[j, j]) for j in range(7))), t)
        emit(P.Truth(target=int(ls.target), x=tuple(map(float, row.z_true[:7])),
                     observer_pose=tuple(map(float, row.chaser[:3])),
                     target_pose=tuple(map(float, row.target[:3]))), t)
        sp = desired_control_pose(row.goal_standoff_m, row.goal_rel_psi)
        emit(P.Control(mode="track" if init else "coast", controller=controller[:16],
                       setpoint=tuple(map(float, sp)), standoff_m=float(row.goal_standoff_m)),
             t)
        other_modules(ls, t)
        if t >= next_link[0]:
            next_link[0] = t + 1.0
            for m in sorted({chaser[0], *marks}):
                emit_to(m, P.Link(sent=sent[0] & 0xFFFFFFFF, bytes_sent=0, send_errors=0,
                                  max_datagram=0), t)

    hooks.sense.append(on_sense)
    hooks.deliver.append(on_deliver)
    hooks.control.append(on_control)
    return hooks


class SenderEmitter:
    """One :class:`TelemetrySender` per module, made on the module's first message; LINK
    messages carry each sender's own statistics."""

    def __init__(self, url: str, pace: bool):
        from tpods_vision.telemetry.sender import TelemetrySender, UrlError, parse_udp_url

        try:
            parse_udp_url(url)       # refuse a bad URL before the run starts
        except UrlError as e:
            raise UrlError(f"--telemetry: {e}") from None
        self.url, self.pace = url, pace
        self.senders: dict[int, TelemetrySender] = {}
        self._cls = TelemetrySender

    def __call__(self, module: int, p: P.Payload, t: float) -> None:
        snd = self.senders.get(module)
        if snd is None:
            snd = self.senders[module] = self._cls(self.url, module=module, pace=self.pace)
        if isinstance(p, P.Link):
            p = snd.link()
        snd.send(p, t)

    def close(self) -> None:
        for snd in self.senders.values():
            snd.close()


def run_hooks(telemetry: str | None, pace: bool, rerun_path: str | None, scenario):
    """``tpods run``'s hooks for ``--telemetry URL [--no-pace]`` and ``--rerun FILE.rrd``:
    (hooks or None, close function). Raises UrlError / InputError on a bad argument."""
    from tpods_vision.config import InputError

    emitters: list = []
    closers: list = []
    if telemetry is not None:
        snd = SenderEmitter(telemetry, pace)
        emitters.append(snd)
        closers.append(snd.close)
    if rerun_path is not None:
        if not str(rerun_path).endswith(".rrd"):
            raise InputError(f"--rerun {rerun_path}: the file name must end in .rrd")
        rr = RerunEmitter(str(rerun_path), module=scenario.chaser)
        emitters.append(rr)
        closers.append(rr.close)

    def close() -> None:
        for c in closers:
            c()

    if not emitters:
        return None, close
    return telemetry_hooks(emitters, controller=scenario.control.controller), close
