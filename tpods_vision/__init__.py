"""tpods-vision: simulation and evaluation of vision-based relative navigation for
TPODS satellite modules on a tabletop testbed.

Data flows one way: scene -> render -> detect -> PnP -> EKF -> control -> dynamics.
The core (this package) never imports ``rendering``, ``calibration`` or ``datasets``.
"""

__version__ = "0.1.0"
