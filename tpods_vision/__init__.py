"""tpods-vision: simulation and evaluation of vision-based relative navigation for
TPODS satellite modules on a tabletop testbed.

Data flows one way: scene -> render -> detect -> PnP -> EKF -> control -> dynamics ->
scene. The public API, loaded lazily (``import tpods_vision`` imports no GL library,
no OpenCV and no renderer; each name is imported the first time it is used):

=========================  ==============================================================
``PoseEstimator``          camera frames of one module -> pose measurements per target
                           (AprilTag detection, PnP), :mod:`tpods_vision.vision.pose`
``RelativeEKF``            the relative-navigation EKF and its ``EstimatorConfig``,
``EstimatorConfig``        :mod:`tpods_vision.estimation.ekf`
``RenderedFrameSource``    the offscreen renderer as a frame source (``frames_at(t)``),
``Renderer``               :mod:`tpods_vision.rendering`
``load_scenario``          a closed-loop scenario TOML -> ``Scenario``, and the runner
``ClosedLoopRunner``       that flies it, :mod:`tpods_vision.closedloop`
``open_dataset``           a synthetic dataset directory -> ``Dataset``
                           (= ``tpods_vision.datasets.open``)
=========================  ==============================================================

``rendering``, ``calibration`` and ``datasets`` are subpackages of this one
(``tpods_vision.rendering`` ...); the core stages (``model``, ``vision``, ``estimation``,
``control``) never import them; ``closedloop.assemble`` (the composition root) and the
command layer wire them in, lazily.
"""

from __future__ import annotations

import importlib
from typing import Any

from tpods_vision.threads import one_blas_thread

__version__ = "0.1.0"

# one BLAS thread: the same bits in this process as in a campaign's workers
# (tpods_vision.threads)
one_blas_thread()

_API = {
    "PoseEstimator": ("tpods_vision.vision.pose", "PoseEstimator"),
    "RelativeEKF": ("tpods_vision.estimation.ekf", "RelativeEKF"),
    "EstimatorConfig": ("tpods_vision.estimation.ekf", "EstimatorConfig"),
    "RenderedFrameSource": ("tpods_vision.rendering.source", "RenderedFrameSource"),
    "Renderer": ("tpods_vision.rendering.renderer", "Renderer"),
    "load_scenario": ("tpods_vision.closedloop.scenario", "load_scenario"),
    "ClosedLoopRunner": ("tpods_vision.closedloop.runner", "ClosedLoopRunner"),
    "open_dataset": ("tpods_vision.datasets", "open"),
}

__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    try:
        module, attr = _API[name]
    except KeyError:
        raise AttributeError(f"module 'tpods_vision' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
