"""Settings and state layout of the relative-navigation EKF (:mod:`.filter`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from tpods_vision.config import bounds, choices

IDX_PX, IDX_PY, IDX_PSI, IDX_VX, IDX_VY, IDX_RO, IDX_RT, IDX_BG = range(8)
STATE_NAMES = ("px", "py", "psi", "vx", "vy", "r_o", "r_t", "b_g")
#: the mode names ``EstimatorConfig.imm_modes`` takes (:mod:`.imm`)
IMM_MODE_NAMES = ("quiet", "oscillator", "singer")


@dataclass(frozen=True)
class EstimatorConfig:
    """Tuning of :class:`RelativeEKF` (``[estimator]`` in ``configs/module.toml``; SI units).

    Attributes
    ----------
    q_target_accel : float
        Spectral density of the target's unknown acceleration, per axis [m^2/s^3].
    q_target_alpha : float
        Spectral density of the target's unknown angular acceleration [rad^2/s^3].
    q_observer_accel : float
        Spectral density of the error of the observer's commanded acceleration [m^2/s^3].
    q_observer_alpha : float
        Same for its angular acceleration [rad^2/s^3].
    max_dt_s : float
        Longest prediction sub-step [s].
    gate_prob : float
        Chi-square gate probability on the 3-dof normalised innovation (0.9973: 3 sigma).
    loss_timeout_s : float
        Without an accepted update for this long the track is lost [s].
    history_s : float
        Length of the state/covariance history for delayed measurements [s].
    init_confirm : int
        Number of mutually consistent measurements needed to (re)initialise.
    max_gated_run : int
        This many consecutive gated unambiguous ("rig"/"multi") measurements also end
        the track (the filter has locked onto a wrong hypothesis, e.g. a mirrored IPPE
        pose that single-tag measurements keep confirming).
    init_max_speed_mps, init_max_rate_radps : float
        Largest relative speed [m/s] / yaw rate [rad/s] allowed between two
        initialisation measurements (the consistency test's allowance).
    init_vel_std_mps : float
        Prior std of each relative velocity component at initialisation [m/s].
    init_rate_std_radps : float
        Prior std of r_o and r_t at initialisation [rad/s].
    gyro_enabled : bool
        Whether the state carries the gyro bias and gyro updates are used.
    gyro_noise_std_radps : float
        Gyro white noise per sample [rad/s] (L3G4200D: 0.03 dps/sqrt(Hz) over its
        ~12.5 Hz bandwidth at 100 Hz ODR, ~2.3e-3 rad/s).
    gyro_bias_std_radps : float
        Prior std of the gyro bias [rad/s] (L3G4200D zero-rate level +-10 dps: 0.17).
    q_gyro_bias : float
        Spectral density of the bias random walk [rad^2/s^3].
    gyro_gate_prob : float
        Chi-square (1 dof) gate for gyro samples.
    pose_bias_std_m, pose_bias_std_rad : float
        If either is > 0, three more states b = (b_x, b_y, b_psi) model a systematic
        error of the pose stage (z = pose + b + noise), with this prior std per axis
        [m] / [rad] and random-walk densities ``q_pose_bias_pos`` [m^2/s] and
        ``q_pose_bias_yaw`` [rad^2/s]. b is not observable from poses alone; it keeps the
        pose covariance from shrinking below the bias (a Schmidt-style consider state),
        so NEES stays honest when the pose stage has biases (``bench/estimate.py``).
    target_model : str
        The target's translational acceleration model. "cv" (default): constant velocity
        with white acceleration noise ``q_target_accel``. "singer": two more states, the
        target's inertial acceleration a = (a_x, a_y) expressed in O, a first-order
        Gauss-Markov process (Singer 1970) per inertial axis, a_W' = -a_W / tau + w with
        stationary std ``singer_accel_std_mps2`` (density of w: 2 sigma^2 / tau), plus a
        white residual acceleration of density ``singer_q_residual`` [m^2/s^3] (the
        table disturbance; replaces ``q_target_accel`` in this model). The states sit
        last (index :attr:`accel_index`). "imm": an interacting multiple model
        (:mod:`tpods_vision.estimation.imm`) of a quiet mode (the white residual
        ``singer_q_residual`` only, the acceleration state pinned near zero by
        ``imm_quiet_tau_s`` / ``imm_quiet_accel_std_mps2``) and the "singer" mode, in the
        Singer state layout. "oscillator" (:mod:`tpods_vision.estimation.oscillator`):
        five more states, the target's inertial acceleration a = (a_x, a_y) and its
        rate j = a' (both in O) and theta = ln omega [ln(rad/s)]: the acceleration is a
        damped harmonic oscillator driven by white noise (a second-order Gauss-Markov
        process with a resonance at omega, damping ratio ``osc_zeta``), a'' = -omega^2 a
        - 2 zeta omega a' + w, E[w w] = ``osc_q_snap``, plus a white jerk of density
        ``osc_q_jerk`` on a'; omega is estimated (a random walk of density
        ``osc_q_logfreq`` on theta from the prior ``osc_omega0_radps`` /
        ``osc_logfreq_std``), shared by both axes (an isotropic oscillator: the model
        does not depend on the rotating frame O). The white residual on v is
        ``singer_q_residual``.
    singer_tau_s : float
        Correlation time tau of the Singer acceleration [s].
    singer_accel_std_mps2 : float
        Stationary std sigma of each Singer acceleration component [m/s^2] (also its
        prior std at initialisation).
    singer_q_residual : float
        White acceleration density on the velocity in the Singer model [m^2/s^3].
    imm_quiet_tau_s, imm_quiet_accel_std_mps2 : float
        The IMM's quiet mode: Singer time constant [s] and std [m/s^2] (an acceleration
        mixed in from the manoeuvring mode is forgotten within ~tau).
    imm_p_stay : float
        Probability that the mode stays the same from one camera update to the next
        (both modes; mean sojourn 1 / (1 - p) updates).
    imm_p0_manoeuvre : float
        Manoeuvring mode's probability at (re)initialisation.
    imm_manoeuvre_model : str
        The IMM's manoeuvring mode: "singer" (default) or "oscillator" (then both modes
        carry the oscillator's states; the quiet mode is the oscillator with ``a`` and
        ``j`` decaying at 1 / ``imm_quiet_tau_s``, a white jerk of density 2
        ``imm_quiet_accel_std_mps2``^2 / ``imm_quiet_tau_s`` and no white snap: the
        Singer quiet mode's a, with theta carried unchanged).
    imm_modes : tuple of str
        The IMM's modes in order, each "quiet", "oscillator" or "singer" (at least two;
        ``tpods estimate --model imm3`` is ("quiet", "oscillator", "singer")). Empty
        (default): the two modes ("quiet", ``imm_manoeuvre_model``) with the Markov
        matrix of ``imm_p_stay`` (the bits of the two-mode IMM). Given, the Markov matrix
        follows from the mean sojourn times ``imm_sojourn_s`` (:mod:`.imm`). With an
        "oscillator" among them every mode carries the oscillator's layout: "quiet" as
        for ``imm_manoeuvre_model = "oscillator"``, "singer" the jump mode (a Singer
        acceleration of ``imm_jump_tau_s`` / ``imm_jump_accel_std_mps2`` in that layout,
        ``osc_spring`` off). Without one, the Singer layout: "quiet" as the two-mode
        IMM's, "singer" of ``imm_jump_tau_s`` / ``imm_jump_accel_std_mps2``.
    imm_sojourn_s : tuple of float
        Mean sojourn time of each mode of ``imm_modes`` [s] (empty: the default of each
        mode's name, quiet 20 s, oscillator 20 s, singer ``imm_jump_tau_s``). 20 s is the
        two-mode IMM's p = 0.995 per update at the 10 Hz camera (0.1 s / 0.005); the
        jump mode lasts as long as its acceleration's memory. Assumptions, not fitted to
        a scenario.
    imm_jump_tau_s : float
        The jump mode's Singer time constant [s] (1 s, an assumption: an acceleration
        step is followed within about a second).
    imm_jump_accel_std_mps2 : float
        The jump mode's stationary acceleration std per axis [m/s^2] (9e-3: two 10 mN
        thrusters pushing together, 2 x 4.4 mm/s^2 on the 2.268 kg module,
        HARDWARE-FACTS).
    osc_spring : bool
        Whether j' carries the oscillator's -omega^2 a - 2 zeta omega j (default True;
        the IMM's jump mode sets False, :class:`.oscillator.OscillatorTerms`).
    osc_decay_per_s : float
        A first-order decay [1/s] of the oscillator's a and j (0; the IMM's quiet mode
        sets it).
    osc_zeta : float
        Damping ratio zeta of the "oscillator" model's acceleration (an assumption; the
        default 0 is the undamped limit, a random-phase sinusoid whose amplitude the
        white snap lets drift; zeta = 0.1 gave the same sinusoid figures, 20 runs).
    osc_q_snap : float
        Density of the white noise driving a'' [m^2/s^7] (default 1e-8: of 1e-10 to
        1e-7 the best on the 15 / 30 / 60 s sinusoids together, 20 runs; a fixed-omega
        1-D analysis, ``bench/estimate_floor.py``, is flat from 1e-9 to 1e-8).
    osc_q_jerk : float
        Density of the white jerk on a' [m^2/s^5] (lets the acceleration step; 1e-6 did
        not help the steps scenario and cost the static ones, 20 runs: default 0).
    osc_omega0_radps : float
        Prior (geometric centre) of omega [rad/s]: 0.2, the geometric centre of the
        0.02-2 rad/s span the model is asked to cover (issue 22), not read from a
        scenario; it happens to lie 5 % below the 30 s sinusoid's 0.209 rad/s, so the
        15 s and 60 s variants (configs/estimate/sinusoid-15s.toml, -60s) are the test
        of not being tuned to it.
    osc_logfreq_std : float
        Prior std of theta = ln omega (1.15: +-2 sigma spans 0.02-2 rad/s).
    osc_q_logfreq : float
        Random-walk density of theta [1/s].
    osc_omega_min_radps, osc_omega_max_radps : float
        The estimate of omega is projected onto [min, max] after every prediction
        sub-step and update (a constrained estimate, estimate projection: Simon 2010,
        "Kalman filtering with state constraints"); the default 0.005-5 rad/s holds the
        0.02-2 rad/s span the model is meant for with a factor 4 to spare, and keeps
        omega h <= 0.25 at the 0.05 s sub-step (RK4 accurate).
    osc_accel_std_mps2 : float
        Prior std of each component of the oscillator's a at initialisation [m/s^2]
        (6 mm/s^2, the Singer model's default sigma; HARDWARE-FACTS: 10 mN gives
        4.4 mm/s^2 on the 2.268 kg module).
    osc_jerk_std_mps3 : float
        Prior std of each component of j = a' at initialisation [m/s^3]: the marginal
        std of j = omega a over the frequency prior, sigma_a omega0 e^{s^2} with
        s = ``osc_logfreq_std`` (E[omega^2] = omega0^2 e^{2 s^2}): 6e-3 x 0.2 x
        e^{1.32} = 4.5e-3.
    """

    q_target_accel: float = field(default=2.0e-7, metadata=bounds(0.0, None))
    q_target_alpha: float = field(default=1.0e-6, metadata=bounds(0.0, None))
    q_observer_accel: float = field(default=1.0e-8, metadata=bounds(0.0, None))
    q_observer_alpha: float = field(default=1.0e-6, metadata=bounds(0.0, None))
    max_dt_s: float = field(default=0.05, metadata=bounds(0.0, 1.0, lo_open=True))
    gate_prob: float = field(default=0.9973, metadata=bounds(0.5, 1.0, hi_open=True))
    loss_timeout_s: float = field(default=1.0, metadata=bounds(0.0, None, lo_open=True))
    history_s: float = field(default=1.0, metadata=bounds(0.0, 10.0))
    init_confirm: int = field(default=2, metadata=bounds(1, 10))
    max_gated_run: int = field(default=5, metadata=bounds(1, 1000))
    init_max_speed_mps: float = field(default=0.2, metadata=bounds(0.0, None))
    init_max_rate_radps: float = field(default=0.5, metadata=bounds(0.0, None))
    init_vel_std_mps: float = field(default=0.05, metadata=bounds(0.0, None, lo_open=True))
    init_rate_std_radps: float = field(default=0.02, metadata=bounds(0.0, None))
    gyro_enabled: bool = False
    gyro_noise_std_radps: float = field(default=2.3e-3, metadata=bounds(0.0, None, lo_open=True))
    gyro_bias_std_radps: float = field(default=0.17, metadata=bounds(0.0, None, lo_open=True))
    q_gyro_bias: float = field(default=1.0e-8, metadata=bounds(0.0, None))
    gyro_gate_prob: float = field(default=0.9999, metadata=bounds(0.5, 1.0, hi_open=True))
    pose_bias_std_m: float = field(default=0.0, metadata=bounds(0.0, None))
    pose_bias_std_rad: float = field(default=0.0, metadata=bounds(0.0, None))
    q_pose_bias_pos: float = field(default=0.0, metadata=bounds(0.0, None))
    q_pose_bias_yaw: float = field(default=0.0, metadata=bounds(0.0, None))
    target_model: str = field(default="cv", metadata=choices("cv", "singer", "imm",
                                                                 "oscillator"))
    singer_tau_s: float = field(default=10.0, metadata=bounds(0.01, 1.0e4))
    singer_accel_std_mps2: float = field(default=6.0e-3,
                                         metadata=bounds(0.0, 10.0, lo_open=True))
    singer_q_residual: float = field(default=2.0e-7, metadata=bounds(0.0, None))
    imm_quiet_tau_s: float = field(default=0.5, metadata=bounds(0.01, 1.0e4))
    imm_quiet_accel_std_mps2: float = field(default=1.0e-4,
                                            metadata=bounds(0.0, 10.0, lo_open=True))
    imm_p_stay: float = field(default=0.995, metadata=bounds(0.5, 1.0, hi_open=True))
    imm_p0_manoeuvre: float = field(default=0.1, metadata=bounds(0.0, 1.0,
                                                                  lo_open=True, hi_open=True))
    imm_manoeuvre_model: str = field(default="singer",
                                     metadata=choices("singer", "oscillator"))
    imm_modes: tuple[str, ...] = ()
    imm_sojourn_s: tuple[float, ...] = field(default=(), metadata=bounds(0.0, 1.0e6,
                                                                         lo_open=True))
    imm_jump_tau_s: float = field(default=1.0, metadata=bounds(0.01, 1.0e4))
    imm_jump_accel_std_mps2: float = field(default=9.0e-3,
                                           metadata=bounds(0.0, 10.0, lo_open=True))
    osc_spring: bool = True
    osc_decay_per_s: float = field(default=0.0, metadata=bounds(0.0, 1.0e3))
    osc_zeta: float = field(default=0.0, metadata=bounds(0.0, 1.0, hi_open=True))
    osc_q_snap: float = field(default=1.0e-8, metadata=bounds(0.0, None))
    osc_q_jerk: float = field(default=0.0, metadata=bounds(0.0, None))
    osc_omega0_radps: float = field(default=0.2, metadata=bounds(1.0e-4, 100.0))
    osc_logfreq_std: float = field(default=1.15, metadata=bounds(0.0, 10.0, lo_open=True))
    osc_q_logfreq: float = field(default=0.0, metadata=bounds(0.0, None))
    osc_omega_min_radps: float = field(default=0.005, metadata=bounds(1.0e-6, 100.0))
    osc_omega_max_radps: float = field(default=5.0, metadata=bounds(1.0e-6, 100.0))
    osc_accel_std_mps2: float = field(default=6.0e-3, metadata=bounds(0.0, 10.0, lo_open=True))
    osc_jerk_std_mps3: float = field(default=4.5e-3, metadata=bounds(0.0, 10.0, lo_open=True))

    def __post_init__(self) -> None:
        names = tuple(self.imm_modes)
        if names and (len(names) < 2 or len(set(names)) != len(names)
                      or any(n not in IMM_MODE_NAMES for n in names)):
            raise ValueError(f"estimator.imm_modes: expected two or more distinct of "
                             f"{list(IMM_MODE_NAMES)}, got {list(names)}")
        if self.imm_sojourn_s and len(self.imm_sojourn_s) != len(names):
            raise ValueError(f"estimator.imm_sojourn_s: expected one time per imm_modes "
                             f"({len(names)}), got {list(self.imm_sojourn_s)}")

    @property
    def pose_bias(self) -> bool:
        """Whether the state carries the measurement-bias states (either std > 0)."""
        return self.pose_bias_std_m > 0.0 or self.pose_bias_std_rad > 0.0

    @property
    def bias_index(self) -> int:
        """Index of the first pose-bias state (b_x, b_y, b_psi) (= 7 or 8)."""
        return 8 if self.gyro_enabled else 7

    @property
    def accel_index(self) -> int:
        """Index of the first Singer acceleration state (after the pose-bias states)."""
        return self.bias_index + (3 if self.pose_bias else 0)

    @property
    def singer(self) -> bool:
        """Whether the state carries the target's Gauss-Markov acceleration ("singer",
        and the IMM's modes)."""
        return self.target_model != "cv"

    @property
    def oscillator(self) -> bool:
        """Whether the state carries the oscillator's (a, j, theta) ("oscillator", or
        "imm" with ``imm_manoeuvre_model = "oscillator"``)."""
        if self.target_model != "imm":
            return self.target_model == "oscillator"
        if self.imm_modes:
            return "oscillator" in self.imm_modes
        return self.imm_manoeuvre_model == "oscillator"

    @property
    def dim_x(self) -> int:
        """State dimension: 7, +1 with the gyro bias, +3 with the pose-bias states, +2
        with the Singer acceleration, +5 with the oscillator's (a, j, theta)."""
        return self.accel_index + (5 if self.oscillator else 2 if self.singer else 0)
