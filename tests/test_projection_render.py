"""The corner-projection sensor against the rendered path (issue 14's validation).

On the states of the 2-module ``sine`` scenario (flown with motion-capture feedback so
that the trajectory does not depend on the sensor under test; ``static-0.5m`` holds one
pose for most of its run, so its per-measurement errors are one rounding draw repeated
and say nothing about a distribution), the rendered path (renderer -> AprilTag -> pose
stage) and the projection path (camera model -> noise / rounding -> the same pose
stage) measure the same instants.
Their per-measurement error distributions (position and yaw error of the single-tag
poses against the true relative pose) must agree: median and 95th percentile within
15 %, and the two paths detect about as many tags. The corner-noise levels of the
projection path were fitted on this scenario (projection.IDEAL_CORNER_SIGMA_PX,
ONBOARD_CORNER_SIGMA_PX); the detection model, geometry and rounding are not. Needs EGL
(the renderer); slow (about 40 s a profile on a quiet 2-core machine).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tpods_vision.closedloop.assemble import build_vision, execute, resolve_scenario
from tpods_vision.closedloop.state import Hooks
from tpods_vision.geometry import invert, planar_transform
from tpods_vision.vision.sensing.projection import build_projection_vision

TOL = 0.15


def scenario_states(name: str, every: int = 5) -> list[np.ndarray]:
    """Module states (2, 6) at the 10 Hz camera epochs of a mocap-feedback run."""
    sc = resolve_scenario(name)
    sc = dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing, mode="mocap"))
    out: list[np.ndarray] = []

    def grab(ls, meas):
        if ls.counts.epochs % every == 1:
            out.append(ls.states.copy())

    execute(sc, None, progress=False, plots=False, hooks=Hooks(sense=[grab]))
    return out


class _ObserverOnly:
    """A frame source that renders only the observer's cameras (each image the same
    bits as in the full render, ``Renderer.render(cameras=...)``)."""

    def __init__(self, source, observer: int):
        self.source, self.cams = source, [f"m{observer}/{f}" for f in ("+x", "+y", "-x",
                                                                        "-y")]

    def frames_at(self, t):
        return self.source.frames_at(t, cameras=self.cams)


def _true_planar(states: np.ndarray, observer: int, target: int) -> np.ndarray:
    T = invert(planar_transform(*states[observer, :3])) @ planar_transform(*states[target, :3])
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def per_tag_errors(sensor, states: list[np.ndarray], cur: dict, dt: float = 1e-3
                   ) -> tuple[np.ndarray, float]:
    """(position error [m], |yaw error| [rad]) rows of the single-tag measurements, and
    the RMS corner error [px]."""
    rows, csq = [], []
    for k, s in enumerate(states):
        cur["s"] = s
        if hasattr(sensor, "due"):             # on-camera: the step where all are due
            step = max(sensor._step_of(c, k_) for c, k_ in sensor.next_frame.items())
            t = step * dt
        else:
            t = 0.1 * k
        meas, info = sensor(t, None)
        csq.extend(info.corner_sq)
        truth = _true_planar(s, 0, 1)
        for m in meas:
            if m.n_tags != 1 or m.target != 1:
                continue
            e = np.asarray(m.best.planar) - truth
            e[2] = (e[2] + np.pi) % (2 * np.pi) - np.pi
            rows.append((float(np.hypot(e[0], e[1])), abs(float(e[2]))))
    return np.array(rows).reshape(-1, 2), float(np.sqrt(np.mean(csq))) if csq else 0.0


def compare(profile: str, names=("sine",)) -> dict:
    out: dict = {}
    for path in ("render", "projection"):
        errs = []
        for name in names:
            sc = resolve_scenario(name)
            sc = dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing,
                                                                     profile=profile))
            cur: dict = {}
            states = STATES.setdefault(name, scenario_states(name))
            if path == "render":
                sensor = build_vision(sc, None)(lambda t, cur=cur: cur["s"])
                if hasattr(sensor, "estimator"):          # the central path
                    sensor.source = _ObserverOnly(sensor.source, sc.chaser)
                    sensor.keep_images = False
            else:
                sensor = build_projection_vision(sc, None)(lambda t, cur=cur: cur["s"])
            e, _ = per_tag_errors(sensor, states, cur)
            errs.append(e)
        e = np.concatenate(errs)
        out[path] = {"n": len(e), "pos_med": np.median(e[:, 0]),
                     "pos_p95": np.percentile(e[:, 0], 95), "yaw_med": np.median(e[:, 1]),
                     "yaw_p95": np.percentile(e[:, 1], 95)}
    return out


STATES: dict[str, list[np.ndarray]] = {}


def _check(res: dict) -> None:
    r, p = res["render"], res["projection"]
    assert r["n"] > 100 and p["n"] > 100, res
    # detection model: the two paths detect the target's tags about equally often
    assert abs(p["n"] - r["n"]) <= 0.15 * r["n"], res
    for k in ("pos_med", "pos_p95", "yaw_med", "yaw_p95"):
        assert abs(p[k] - r[k]) <= TOL * r[k], (k, res)


@pytest.mark.slow
@pytest.mark.parametrize("profile,scenario", [
    ("ideal", "sine"), ("openmv-h7", "sine"),
    # out of sample for the noise level (fitted on sine at QQVGA before the profile
    # moved to the 240 x 240 QVGA window)
    ("openmv-h7", "rendezvous"), ("openmv-h7", "controlled-sine")])
def test_projection_matches_rendered_error_distribution(profile, scenario):
    _check(compare(profile, names=(scenario,)))

