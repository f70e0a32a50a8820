"""Relative-navigation EKF: the target module's planar pose and velocity in the observer frame.

Frames
------
O is the observer module's body frame (its B: origin at the cube centre, x to the +x face,
z up); W is the table (inertial). The target's body frame is B_t. All state entries are
expressed in O.

State (``x``, float64, length 7, +1 with the gyro, +3 with the pose-bias states, +2 with
the Singer acceleration)
-----------------------------------------------------------------------------------------
====  ======  =====================================================================
idx   name    meaning
====  ======  =====================================================================
0     px      target origin in O, x [m]:  p = R(psi_o)^T (p_t^W - p_o^W)
1     py      target origin in O, y [m]
2     psi     relative yaw psi_t - psi_o [rad], wrapped to [-pi, pi)
3     vx      relative *inertial* velocity expressed in O, x [m/s]:
              v = R(psi_o)^T (v_t^W - v_o^W)   (not the apparent rate dp/dt)
4     vy      same, y [m/s]
5     r_o     observer yaw rate [rad/s]
6     r_t     target yaw rate [rad/s]
7     b_g     gyro bias [rad/s] (only with ``gyro_enabled``)
7/8+  b_x..   pose-stage bias (b_x, b_y [m], b_psi [rad]) in O, after b_g if present
              (only with ``pose_bias_std_m`` / ``_rad`` > 0); h(x) = pose + b
last  a_x,a_y target's inertial acceleration in O [m/s^2] (only with
              ``target_model = "singer"`` / "imm" / "oscillator"; index
              ``cfg.accel_index``); "oscillator" adds j_x, j_y = a' [m/s^3] and
              theta = ln omega after them
====  ======  =====================================================================

Why these velocities: only *relative* translational velocity is observable from
relative poses (a common inertial velocity of both modules is invisible), so the
absolute body velocities (u, v) of each module that :class:`~tpods_vision.model.dynamics.Plant`
uses would make an unobservable, ever-growing subspace. The relative velocity is kept
*inertial* (rotated into O) rather than the apparent rate dp/dt in the rotating frame
because both accelerations enter it directly: the observer's known thrust acceleration
F_o/m_o and the target's unknown one (the process noise) add to dv/dt with no
Coriolis or centripetal coupling other than the frame rotation term. The two yaw rates
are separate because the rotating-frame kinematics need r_o itself (the gyro measures
it) while the target's rate is only seen through psi.

Continuous model (derived here: R_o' = R_o [r_o]x, J = [[0, -1], [1, 0]])::

    p'   = v - r_o J p           = (vx + r_o py, vy - r_o px)
    v'   = R(psi) a_t - a_o - r_o J v
         = (a_tx^O - a_ox + r_o vy, a_ty^O - a_oy - r_o vx)
    psi' = r_t - r_o
    r_o' = alpha_o
    r_t' = alpha_t
    b_g' = 0

Target-acceleration model (``target_model``): "cv" as above (a_t zero mean, white noise
``q_target_accel``). "singer": a = R(psi_o)^T a_t^W is a state, v' gains + a, and the
inertial acceleration is first-order Gauss-Markov, a_W' = -a_W / tau + w, seen from the
rotating O::

    a'   = -a / tau - r_o J a + w,   E[w w^T] = 2 sigma^2 / tau I

(the white part of the target's acceleration is then ``singer_q_residual``).
"oscillator": five states (a, j = a', theta = ln omega), a damped harmonic oscillator in
the acceleration with its frequency estimated, a'' = -omega^2 a - 2 zeta omega a' + w
(:mod:`tpods_vision.estimation.oscillator`, equations in its docstring). A shared
command ut adds R(psi) ut to v' in any model. "imm": the interacting multiple model of
a quiet and this manoeuvring mode, or of the modes ``imm_modes`` (quiet / oscillator /
a Singer jump mode, :mod:`tpods_vision.estimation.imm`). The closed form of
the one-axis Singer Phi and Q is :func:`~tpods_vision.estimation.model.singer_discrete`
(the independent check of the RK4 / Van Loan discretisation below).

Known input ``u = (a_ox, a_oy, alpha_o) = (Fx/m, Fy/m, Mz/Izz)`` of the observer (its body
wrench from :meth:`Plant.wrench` over mass and inertia; the body-frame *inertial*
acceleration is F/m, the ``r v`` terms of the Plant's u', v' are frame rotation).
Optionally the target's own commanded ``(a_tx, a_ty, alpha_t)`` in B_t (if the modules
share their commands); otherwise zero mean.

Process noise (continuous white, spectral densities): target acceleration ``q_target_accel``
[m^2/s^3] per axis (isotropic, so the frame does not matter), target angular acceleration
``q_target_alpha`` [rad^2/s^3], the error of the observer's commanded acceleration
``q_observer_accel`` [m^2/s^3] and ``q_observer_alpha`` [rad^2/s^3], gyro bias random walk
``q_gyro_bias`` [rad^2/s^3]. Discretisation per sub-step h (<= ``max_dt_s``): the state by
classical RK4 with the input held, the transition matrix F as the exact Jacobian of that
RK4 step (chain rule through the four stages), Q_d by Van Loan's matrix exponential of the
Jacobian A at the start of the sub-step.

Measurements: the pose stage's planar (x, y, psi) with its covariance; the model is
h(x) = x[0:3] (H = [I 0]) with the yaw residual wrapped. Gyro: z = r_o + b_g.

Robustness: for a "single" measurement (the IPPE pair) the candidate nearest to the
prediction in Mahalanobis distance d^2 = y^T S^-1 y is taken; the update is gated by
d^2 <= chi2.ppf(gate_prob, 3). Rejections are counted (``counters["gated"]``) and logged
(``rejections``); every update returns a :class:`Reason` (``ok``, ``init``,
``init_pending``, ``gated``, ``too_old``, ``no_candidates``, ``not_initialised``).
The track is lost after ``loss_timeout_s`` without an accepted update or
after ``max_gated_run`` gated unambiguous ("rig"/"multi") measurements in a row (a lock on
a mirrored pose that single-tag measurements keep confirming); (re)initialisation needs
``init_confirm`` mutually consistent measurements (their poses within the chi-square gate
of R1 + R2 + a motion allowance), preferring the pose stage's best-ranked candidates.

Timing: measurements are applied at their capture time. A short log of events (predicts
with their inputs, camera and gyro updates) and a snapshot after each is kept for
``history_s``; a measurement older than the filter time restores the last snapshot at or
before its capture time and replays the log with it inserted, which gives bit-for-bit
the estimate of on-time arrival (the same sub-steps in the same order).

Filterpy: :class:`filterpy.kalman.ExtendedKalmanFilter` does the covariance prediction
(its ``predict`` with ``predict_x`` overridden for the nonlinear state) and the update
(its ``update``: Joseph form ``(I-KH) P (I-KH)^T + K R K^T``, residual function for the
wrapped angle; its ``y`` and ``S`` are exposed as :attr:`RelativeEKF.y`, ``.S``).

The paper has no estimator (it uses the IMU's AHRS for attitude only); nothing here is
taken from it.
"""

# The EKF lives in the modules below; this module keeps the documented maths above and
# the import path ``tpods_vision.estimation.ekf`` for every public name.
from tpods_vision.estimation.config import (  # noqa: E402
    IDX_BG,
    IDX_PSI,
    IDX_PX,
    IDX_PY,
    IDX_RO,
    IDX_RT,
    IDX_VX,
    IDX_VY,
    STATE_NAMES,
    EstimatorConfig,
)
from tpods_vision.estimation.filter import RelativeEKF  # noqa: E402
from tpods_vision.estimation.model import (  # noqa: E402
    f_cont,
    jac_cont,
    observer_accel_from_thrust,
    q_cont,
    rk4_step,
    singer_discrete,
    van_loan,
)
from tpods_vision.estimation.records import Reason, Rejection, UpdateResult  # noqa: E402
from tpods_vision.estimation.track import nearest_candidate  # noqa: E402

__all__ = [
    "IDX_BG", "IDX_PSI", "IDX_PX", "IDX_PY", "IDX_RO", "IDX_RT", "IDX_VX", "IDX_VY",
    "STATE_NAMES", "EstimatorConfig", "Reason", "Rejection", "RelativeEKF", "UpdateResult",
    "f_cont", "jac_cont", "nearest_candidate", "observer_accel_from_thrust", "q_cont",
    "rk4_step", "singer_discrete", "van_loan",
]
