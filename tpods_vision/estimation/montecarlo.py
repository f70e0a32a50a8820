"""Seeded Monte Carlo consistency harness for :class:`~tpods_vision.estimation.ekf.RelativeEKF`.

One run: truth for an observer and a target module from the planar dynamics
(:meth:`Plant.f_wrench`, RK4 at ``truth_dt_s``, all runs integrated together as a batch),
measurements from :mod:`tpods_vision.estimation.measmodel`, the filter fed in arrival order
(so delayed measurements exercise the replay), and the estimate compared with the truth
on a common grid (the capture instants t_k + 1/rate, i.e. just as the next frame is captured).

Truth. The observer sits at the table origin (heading 0, optional constant yaw rate); the
target starts at (``target_x_m``, ``target_y_m``) with heading ``target_yaw_deg``.
``motion = "sinusoid"`` adds the paper's tracking signal x = y = A sin(2 pi t / T)
(A = 0.2 m, T = 30 s; the paper's figures of the SDR / PI-NZSP-SDR controllers) flown by
the target by inverse dynamics: its body wrench is F = m R(psi_t)^T a_W (no thrust limit
or PWM here; 8.8 mN peak per axis, within the X configuration's 35 mN). ``motion =
"steps"`` is a target that starts and stops abruptly: per ``step_period_s`` it
accelerates at ``step_accel_mps2`` along ``step_dir_deg`` (table frame) for
``step_on_s``, coasts, brakes as hard for ``step_on_s`` from half the period (at rest
again), rests, and the next period goes back the other way (acceleration steps of
2 ``step_accel_mps2`` peak to peak, no ramp). Both modules
also feel white disturbance accelerations (air bearing, table tilt) with the spectral
densities ``truth_q_*``, realised as piecewise-constant accelerations of variance q / dt.

Figures (N runs, K grid steps, pose error e = (x, y, psi) estimate - truth, psi wrapped):

* NEES_k,r = e^T P_pose^-1 e (3 dof). ANEES_k = mean over runs; its two-sided 95 % bounds
  for N runs are chi2.ppf(0.025 / 0.975, 3 N) / N. ``nees_mean`` is the time average of
  ANEES_k after ``settle_s``; ``nees_inside`` the fraction of steps with ANEES_k inside.
* NIS of accepted camera updates (3 dof), same construction with the per-step number of
  accepted updates.
* RMSE over runs per step; ``rmse_pos_mm`` / ``rmse_yaw_deg`` the root of the mean square
  over runs and steps after ``settle_s``. ``raw_rmse_pos_mm``: the same for the
  single-frame PnP solution (the correct candidate, injected faults excluded) at the
  same instants.
* Fraction of (run, step, component) with |e_i| <= 3 sqrt(P_ii).
* ``rmse_rate_o_dps``: RMSE of the observer's own yaw-rate estimate r_o (what the gyro
  improves most).
* ``diverged``: runs whose position error exceeds 50 mm at any step after ``settle_s``.
* ``gated``: camera measurements the filter rejected at its chi-square gate, over all
  runs (the IMM's: rejected by every mode); ``gated_modes`` (IMM only, else ``None``):
  the count of each mode's own gate (quiet, manoeuvring), a measurement one mode gates
  while the other accepts it is still used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from tpods_vision.config import ConfigError, InputError, bounds, from_dict, read_toml
from tpods_vision.estimation.ekf import EstimatorConfig
from tpods_vision.estimation.imm import make_filter
from tpods_vision.estimation.measmodel import (
    KIND_FLIP,
    KIND_OUTLIER,
    MeasModelConfig,
    generate,
    gyro_samples,
)
from tpods_vision.evaluation import ANEES, chi2_mean_bounds
from tpods_vision.model.dynamics import Plant, wrap_angle


@dataclass(frozen=True)
class ScenarioConfig:
    """A Monte Carlo scenario (``[scenario]`` of ``configs/estimate/*.toml``).

    Attributes
    ----------
    name : str
        Label in reports.
    duration_s : float
        Length of each run [s].
    runs : int
        Default number of runs.
    seed : int
        Root of the SeedSequence (one child per run, spawned again per part).
    settle_s : float
        Steps before this time are left out of the averaged figures [s].
    truth_dt_s : float
        Truth integration step [s]; must divide 1 / rate_hz and 1 / gyro_rate_hz.
    target_x_m, target_y_m, target_yaw_deg : float
        Target start pose in the table frame (the observer starts at the origin, heading 0).
    observer_yaw_rate_dps : float
        Observer's initial yaw rate [deg/s] (kept up to the disturbance).
    motion : str
        "static", "sinusoid" (the paper's signal in x and y) or "steps" (abrupt starts
        and stops, see the module docstring).
    sin_amplitude_m, sin_period_s : float
        Amplitude [m] and period [s] of the sinusoid.
    step_accel_mps2, step_on_s, step_period_s, step_dir_deg : float
        The "steps" profile: acceleration magnitude [m/s^2], length of each start / stop
        pulse [s] (at most a quarter period), period [s] and direction [deg] in W.
    target_accel_known : bool
        Whether the filter is given the target's commanded acceleration.
    truth_q_target_accel, truth_q_target_alpha, truth_q_observer_accel,
    truth_q_observer_alpha : float
        Disturbance spectral densities of the truth [m^2/s^3, rad^2/s^3].
    """

    name: str = "static-0.5m"
    duration_s: float = field(default=30.0, metadata=bounds(0.5, 3600.0))
    runs: int = field(default=20, metadata=bounds(1, 100000))
    seed: int = field(default=7, metadata=bounds(0, None))
    settle_s: float = field(default=3.0, metadata=bounds(0.0, None))
    truth_dt_s: float = field(default=0.01, metadata=bounds(1e-4, 0.1))
    target_x_m: float = 0.5
    target_y_m: float = 0.0
    target_yaw_deg: float = 150.0
    observer_yaw_rate_dps: float = 0.0
    motion: Literal["static", "sinusoid", "steps"] = "static"
    sin_amplitude_m: float = field(default=0.2, metadata=bounds(0.0, 2.0))
    sin_period_s: float = field(default=30.0, metadata=bounds(0.1, None))
    step_accel_mps2: float = field(default=0.01, metadata=bounds(0.0, 1.0))
    step_on_s: float = field(default=2.0, metadata=bounds(0.0, None, lo_open=True))
    step_period_s: float = field(default=10.0, metadata=bounds(0.1, None))
    step_dir_deg: float = 45.0
    target_accel_known: bool = False
    truth_q_target_accel: float = field(default=2.0e-7, metadata=bounds(0.0, None))
    truth_q_target_alpha: float = field(default=1.0e-6, metadata=bounds(0.0, None))
    truth_q_observer_accel: float = field(default=1.0e-8, metadata=bounds(0.0, None))
    truth_q_observer_alpha: float = field(default=1.0e-6, metadata=bounds(0.0, None))


@dataclass(frozen=True)
class Scenario:
    """A scenario file: ``[scenario]``, ``[estimator]`` and ``[measurement]`` tables."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    measurement: MeasModelConfig = field(default_factory=MeasModelConfig)


def load_scenario(path: str | None, estimator_base: EstimatorConfig | None = None) -> Scenario:
    """Load a scenario TOML (``None``: the defaults); ``[estimator]`` overrides ``estimator_base``.

    Raises
    ------
    ConfigError
        Naming the file, the key path and the expectation.
    """
    base = Scenario(estimator=estimator_base or EstimatorConfig())
    if path is None:
        return base
    data = read_toml(path)
    sc = from_dict(Scenario, data, source=str(path), base=base)
    _check_grid(sc, str(path))
    e = sc.estimator
    if e.osc_omega_min_radps >= e.osc_omega_max_radps:
        raise ConfigError(str(path), "estimator.osc_omega_max_radps", "more than "
                          f"estimator.osc_omega_min_radps = {e.osc_omega_min_radps}",
                          e.osc_omega_max_radps)
    if sc.scenario.motion == "steps" and sc.scenario.step_on_s > 0.25 * sc.scenario.step_period_s:
        raise ConfigError(str(path), "scenario.step_on_s", "at most a quarter of "
                          f"scenario.step_period_s = {sc.scenario.step_period_s}",
                          sc.scenario.step_on_s)
    return sc


#: the three-mode IMM of ``tpods estimate --model imm3`` (issue 22)
IMM3_MODES = ("quiet", "oscillator", "singer")


def model_label(cfg: EstimatorConfig) -> str:
    """The target model's name in reports: ``target_model``, "imm-oscillator" for the IMM
    whose manoeuvring mode is the oscillator, "imm3" for the modes :data:`IMM3_MODES`,
    "imm:a+b+..." for other ``imm_modes`` (``tpods estimate --model`` takes the same)."""
    if cfg.target_model == "imm" and cfg.imm_modes:
        names = tuple(cfg.imm_modes)
        return "imm3" if names == IMM3_MODES else "imm:" + "+".join(names)
    if cfg.target_model == "imm" and cfg.imm_manoeuvre_model == "oscillator":
        return "imm-oscillator"
    return cfg.target_model


def step_accel(sc: ScenarioConfig, t: np.ndarray | float) -> np.ndarray:
    """World acceleration (..., 2) [m/s^2] of the "steps" profile at times ``t`` [s]."""
    t = np.asarray(t, dtype=np.float64)
    P, on, a = sc.step_period_s, sc.step_on_s, sc.step_accel_mps2
    k = np.floor(t / P)
    tau = t - k * P
    sign = np.where(k % 2 == 0, 1.0, -1.0)
    mag = np.where(tau < on, a, 0.0) - np.where((tau >= 0.5 * P) & (tau < 0.5 * P + on), a, 0.0)
    d = np.deg2rad(sc.step_dir_deg)
    return (sign * mag)[..., None] * np.array([math.cos(d), math.sin(d)])


def _check_grid(sc: Scenario, source: str) -> None:
    dt = sc.scenario.truth_dt_s
    for key, rate in (("measurement.rate_hz", sc.measurement.rate_hz),
                      ("measurement.gyro_rate_hz", sc.measurement.gyro_rate_hz)):
        ratio = 1.0 / (rate * dt)
        if abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(source, key, f"a rate whose period is a multiple of "
                              f"scenario.truth_dt_s = {dt}", rate)


@dataclass(frozen=True)
class Truth:
    """Batch truth of R runs on the truth grid (J+1 samples).

    Attributes
    ----------
    t : ndarray (J+1,)
        Times [s].
    observer, target : ndarray (R, J+1, 6)
        Plant states (x, y, psi, u, v, r) in W.
    target_cmd : ndarray (J, 3)
        Target's commanded body acceleration (a_x, a_y [m/s^2] in B_t, alpha [rad/s^2])
        per truth step (the nominal part, known to the filter if shared), per run (R, J, 3).
    """

    t: np.ndarray
    observer: np.ndarray
    target: np.ndarray
    target_cmd: np.ndarray

    def relative(self) -> np.ndarray:
        """Relative state (R, J+1, 7): (px, py, psi, vx, vy, r_o, r_t) as in :mod:`ekf`."""
        o, g = self.observer, self.target
        co, so = np.cos(o[..., 2]), np.sin(o[..., 2])
        dx, dy = g[..., 0] - o[..., 0], g[..., 1] - o[..., 1]
        ct, st = np.cos(g[..., 2]), np.sin(g[..., 2])
        vtx = ct * g[..., 3] - st * g[..., 4]
        vty = st * g[..., 3] + ct * g[..., 4]
        vox = co * o[..., 3] - so * o[..., 4]
        voy = so * o[..., 3] + co * o[..., 4]
        out = np.empty(o.shape[:-1] + (7,))
        out[..., 0] = co * dx + so * dy
        out[..., 1] = -so * dx + co * dy
        out[..., 2] = wrap_angle(g[..., 2] - o[..., 2])
        out[..., 3] = co * (vtx - vox) + so * (vty - voy)
        out[..., 4] = -so * (vtx - vox) + co * (vty - voy)
        out[..., 5] = o[..., 5]
        out[..., 6] = g[..., 5]
        return out


def _rk4_wrench(plant: Plant, s: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
    k1 = plant.f_wrench(s, w)
    k2 = plant.f_wrench(s + 0.5 * dt * k1, w)
    k3 = plant.f_wrench(s + 0.5 * dt * k2, w)
    k4 = plant.f_wrench(s + dt * k3, w)
    return s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def simulate_truth(sc: ScenarioConfig, plant: Plant, rngs: list[np.random.Generator]) -> Truth:
    """Integrate R = len(rngs) runs of observer and target together (vectorised over runs)."""
    R = len(rngs)
    dt = sc.truth_dt_s
    J = int(round(sc.duration_s / dt))
    m, izz = plant.params.mass_kg, plant.params.izz
    noise = np.empty((R, J, 6))
    for r, g in enumerate(rngs):
        noise[r] = g.standard_normal((J, 6))
    sq = np.sqrt(np.array([sc.truth_q_target_accel, sc.truth_q_target_accel,
                           sc.truth_q_target_alpha, sc.truth_q_observer_accel,
                           sc.truth_q_observer_accel, sc.truth_q_observer_alpha]) / dt)
    noise *= sq
    A, w_ = sc.sin_amplitude_m, 2.0 * np.pi / sc.sin_period_s
    o = np.zeros((R, 6))
    o[:, 5] = np.deg2rad(sc.observer_yaw_rate_dps)
    g = np.zeros((R, 6))
    g[:, 0], g[:, 1], g[:, 2] = sc.target_x_m, sc.target_y_m, np.deg2rad(sc.target_yaw_deg)
    if sc.motion == "sinusoid":
        # x = x0 + A sin(w t): initial world velocity A w in x and y, rotated into B_t
        c, s = np.cos(g[:, 2]), np.sin(g[:, 2])
        g[:, 3] = c * A * w_ + s * A * w_
        g[:, 4] = -s * A * w_ + c * A * w_
    obs = np.empty((R, J + 1, 6))
    tgt = np.empty((R, J + 1, 6))
    cmd = np.zeros((R, J, 3))
    obs[:, 0], tgt[:, 0] = o, g
    for j in range(J):
        t_mid = (j + 0.5) * dt
        aw = np.zeros((R, 2))
        if sc.motion == "sinusoid":
            aw[:] = -A * w_**2 * np.sin(w_ * t_mid)
        elif sc.motion == "steps":
            aw[:] = step_accel(sc, t_mid)
        c, s = np.cos(g[:, 2]), np.sin(g[:, 2])
        cmd[:, j, 0] = c * aw[:, 0] + s * aw[:, 1]
        cmd[:, j, 1] = -s * aw[:, 0] + c * aw[:, 1]
        wt = np.stack([m * (cmd[:, j, 0] + noise[:, j, 0]), m * (cmd[:, j, 1] + noise[:, j, 1]),
                       izz * noise[:, j, 2]], axis=-1)
        wo = np.stack([m * noise[:, j, 3], m * noise[:, j, 4], izz * noise[:, j, 5]], axis=-1)
        g = _rk4_wrench(plant, g, wt, dt)
        o = _rk4_wrench(plant, o, wo, dt)
        obs[:, j + 1], tgt[:, j + 1] = o, g
    return Truth(np.arange(J + 1) * dt, obs, tgt, cmd)


@dataclass(frozen=True)
class MCResult:
    """Monte Carlo figures (see the module docstring for the definitions).

    Per-step arrays have length K (the evaluation grid ``t``); ``valid`` marks the steps
    where every run was initialised.
    """

    name: str
    runs: int
    t: np.ndarray
    valid: np.ndarray
    anees: np.ndarray
    nees_bounds: tuple[float, float]
    nees_mean: float
    nees_inside: float
    nis_mean: float
    nis_bounds: tuple[float, float]
    rmse_pos_mm_t: np.ndarray
    rmse_yaw_deg_t: np.ndarray
    rmse_pos_mm: float
    rmse_yaw_deg: float
    raw_rmse_pos_mm: float
    raw_rmse_yaw_deg: float
    frac_3sigma: tuple[float, float, float]
    err_example: np.ndarray
    sigma_mean: np.ndarray
    gated: int
    accepted: int
    reinit: int
    injected: int
    diverged: int
    rmse_rate_o_dps: float = math.nan
    model: str = "cv"
    gated_modes: tuple[int, ...] | None = None

    def summary(self) -> dict:
        """The ``tpods estimate --json`` object."""
        return {
            "scenario": self.name, "target_model": self.model, "runs": self.runs,
            "nees_mean": self.nees_mean, "nees_bounds": list(self.nees_bounds),
            "nees_inside": self.nees_inside,
            "nis_mean": self.nis_mean, "nis_bounds": list(self.nis_bounds),
            "rmse_pos_mm": self.rmse_pos_mm, "rmse_yaw_deg": self.rmse_yaw_deg,
            "raw_rmse_pos_mm": self.raw_rmse_pos_mm, "raw_rmse_yaw_deg": self.raw_rmse_yaw_deg,
            "frac_3sigma": list(self.frac_3sigma), "gated": self.gated,
            "accepted": self.accepted, "reinit": self.reinit, "injected": self.injected,
            "diverged": self.diverged, "rmse_rate_o_dps": self.rmse_rate_o_dps,
            "gated_modes": None if self.gated_modes is None else list(self.gated_modes),
        }


def run_montecarlo(sc: Scenario, runs: int | None = None, plant: Plant | None = None,
                   progress: bool = False) -> MCResult:
    """Run the scenario ``runs`` times (default ``sc.scenario.runs``) and compute the figures.

    Runs are seeded by ``SeedSequence(seed).spawn(runs)``, each spawned into truth,
    camera and gyro streams, so run r is identical whatever ``runs`` is.
    """
    scn, mcfg, ecfg = sc.scenario, sc.measurement, sc.estimator
    plant = plant or Plant()
    R = int(runs or scn.runs)
    children = np.random.SeedSequence(scn.seed).spawn(R)
    parts = [c.spawn(3) for c in children]
    g_truth = [np.random.default_rng(p[0]) for p in parts]
    g_cam = [np.random.default_rng(p[1]) for p in parts]
    g_gyro = [np.random.default_rng(p[2]) for p in parts]
    truth = simulate_truth(scn, plant, g_truth)
    rel = truth.relative()
    dt = scn.truth_dt_s
    cam_step = int(round(1.0 / (mcfg.rate_hz * dt)))
    K = (len(truth.t) - 1) // cam_step
    cap_idx = np.arange(K) * cam_step
    t_cap = truth.t[cap_idx]
    batch = generate(rel[:, cap_idx, :3], t_cap, mcfg, g_cam)
    eval_idx = cap_idx + cam_step
    t_eval = truth.t[eval_idx]
    use_gyro = ecfg.gyro_enabled
    if use_gyro:
        g_step = int(round(1.0 / (mcfg.gyro_rate_hz * dt)))
        gyro_idx = np.arange(0, len(truth.t), g_step)
        gyro_z, _ = gyro_samples(rel[:, gyro_idx, 5], g_step * dt, mcfg, g_gyro)
    est = np.full((R, K, 3), np.nan)
    cov = np.full((R, K, 3, 3), np.nan)
    nis = np.full((R, K), np.nan)
    rate_o = np.full((R, K), np.nan)
    counters = np.zeros(3, dtype=np.int64)
    gated_modes = None
    bar = None
    if progress:
        from tpods_vision.report import progress as progress_bar
        bar = progress_bar(total=R, desc=f"estimate {scn.name}", unit="run", leave=False)
    for r in range(R):
        f = make_filter(ecfg, plant)     # RelativeEKF, or the IMM for "imm"
        events = [(batch.arrival[r, k], 1, k) for k in range(K)]
        events += [(t_eval[k], 2, k) for k in range(K)]
        if use_gyro:
            events += [(truth.t[j], 0, i) for i, j in enumerate(gyro_idx)]
        events.sort()
        for t_ev, typ, k in events:
            j = min(int(math.floor(t_ev / dt + 1e-9)), len(truth.t) - 2)
            ut = truth.target_cmd[r, j] if scn.target_accel_known else None
            f.predict_to(t_ev, np.zeros(3), ut)
            if typ == 1:
                res = f.update(batch.measurement(r, k))
                if res.reason == "ok":
                    nis[r, k] = res.nis
            elif typ == 0:
                f.update_gyro(t_ev, gyro_z[r, k])
            elif f.initialised:
                est[r, k] = f.relative_pose()
                cov[r, k] = f.relative_pose_cov()
                rate_o[r, k] = f.x[5]
        counters += [f.counters["accepted"], f.counters["gated"], f.counters["reinit"]]
        modes = getattr(f, "modes", None)       # the IMM: each mode's own gate
        if modes is not None:
            g = np.array([m.counters["gated"] for m in modes], dtype=np.int64)
            gated_modes = g if gated_modes is None else gated_modes + g
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    res = _figures(scn, R, t_eval, est, cov, nis, rel[:, eval_idx], batch, rel[:, cap_idx],
                   counters)
    settled = res.valid & (t_eval >= scn.settle_s)
    e_ro = rate_o[:, settled] - rel[:, eval_idx][:, settled, 5]
    return replace(res, rmse_rate_o_dps=float(np.rad2deg(np.sqrt(np.mean(e_ro**2)))),
                   model=model_label(ecfg),
                   gated_modes=None if gated_modes is None else tuple(int(v) for v in
                                                                      gated_modes))


def _figures(scn: ScenarioConfig, R: int, t_eval, est, cov, nis, truth_eval, batch,
             truth_cap, counters) -> MCResult:
    e = est - truth_eval[..., :3]
    e[..., 2] = wrap_angle(e[..., 2])
    m_nees = ANEES(3).process(e, cov)          # NaN estimates: runs not initialised
    valid, anees = m_nees.valid, m_nees.anees
    settled = valid & (t_eval >= scn.settle_s)
    if not settled.any():
        raise InputError(f"scenario {scn.name!r}: no step after settle_s = {scn.settle_s} s "
                         "with every run initialised")
    st = m_nees.get_statistics(settled)
    b, nees_mean, nees_inside = st["bounds"], st["mean"], st["fraction_inside"]
    nis_s = nis[:, settled]
    n_nis = np.sum(np.isfinite(nis_s), axis=0)
    nis_mean = float(np.nanmean(nis_s))
    n_typ = max(1, int(np.median(n_nis)))
    nb = chi2_mean_bounds(3, n_typ)
    pos2 = e[..., 0] ** 2 + e[..., 1] ** 2
    rmse_pos_t = 1e3 * np.sqrt(np.mean(pos2, axis=0))
    rmse_yaw_t = np.rad2deg(np.sqrt(np.mean(e[..., 2] ** 2, axis=0)))
    rmse_pos = float(1e3 * np.sqrt(np.mean(pos2[:, settled])))
    rmse_yaw = float(np.rad2deg(np.sqrt(np.mean(e[:, settled, 2] ** 2))))
    clean = (batch.kind != KIND_FLIP) & (batch.kind != KIND_OUTLIER)
    raw_e = batch.z_clean - truth_cap[..., :3]
    raw_e[..., 2] = wrap_angle(raw_e[..., 2])
    sel = clean & (batch.t >= scn.settle_s)[None, :]
    raw_pos = float(1e3 * np.sqrt(np.mean(raw_e[..., 0][sel] ** 2 + raw_e[..., 1][sel] ** 2)))
    raw_yaw = float(np.rad2deg(np.sqrt(np.mean(raw_e[..., 2][sel] ** 2))))
    sig = np.sqrt(np.stack([cov[..., 0, 0], cov[..., 1, 1], cov[..., 2, 2]], axis=-1))
    sig_mean = np.full((len(t_eval), 3), np.nan)
    sig_mean[valid] = np.mean(sig[:, valid], axis=0)
    inside = np.abs(e[:, settled]) <= 3.0 * sig[:, settled]
    frac = tuple(float(v) for v in inside.reshape(-1, 3).mean(axis=0))
    diverged = int(np.sum(np.any(np.sqrt(pos2[:, settled]) > 0.05, axis=1)))
    injected = int(np.sum(~clean))
    return MCResult(scn.name, R, t_eval, valid, anees, b, nees_mean, nees_inside, nis_mean, nb,
                    rmse_pos_t, rmse_yaw_t, rmse_pos, rmse_yaw, raw_pos, raw_yaw, frac,
                    e[0].copy(), sig_mean, int(counters[1]), int(counters[0]),
                    int(counters[2]), injected, diverged)
