"""Closed-loop controllers of a TPODS module (the paper's "Design of Closed-loop Controller").

Public entry points::

    from tpods_vision.control import make_controller, Reference, ControllerConfig
    ctrl = make_controller("sdr", plant, 0.1, ControllerConfig())
    thrust_cmd = ctrl.update(t, state, Reference.constant((0.1, 0.0, 0.0)))

Modules: design (c2d, Van Loan, SDR, DLQR, LQR, Bryson), pinzsp (Algorithm 2),
allocation (unidirectional thrust allocation), modulation (PWM compensation),
controllers (the regulators), tracker (2-DOF tracker), reference, sim (closed loop),
metrics, scenarios.
"""

from tpods_vision.control.config import ControllerConfig
from tpods_vision.control.controllers import CONTROLLER_NAMES, make_controller
from tpods_vision.control.reference import Reference

__all__ = ["CONTROLLER_NAMES", "ControllerConfig", "Reference", "make_controller"]
