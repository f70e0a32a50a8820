"""Perspective-n-point solvers: single tag (IPPE pair), multi-tag and whole rig.

Frames (docs/conventions.md): observer body O, target body t, camera C, tag frame g.
``T_o_c`` is a camera of the observer (its T_b_c), ``T_t_g`` a tag on the target
(``TagSpec.T_b_g``). Every solver estimates ``T_o_t``; a single camera's multi-tag
solve is the whole-rig solve with one camera.

Measurement model. For a tag corner p_t (target frame) seen by camera c,

    p_c = R_c_o (T_o_t p_t) + t_c_o,      z = pi(p_c) + n,   n ~ N(0, sigma^2 I2),

with pi the OpenCV projection with the camera's distortion. The pose error is the
right perturbation of ``tpods_vision.vision.measurement``: T = T_hat exp(delta),
delta = (omega, rho), omega the rotation vector and rho the translation, both in the
target frame. To first order exp(delta) p = p + omega x p + rho, so

    d p_c / d delta = R_c_t [ -[p_t]_x , I3 ],   J = (d pi / d p_c) (d p_c / d delta),

where d pi / d p_c (with distortion) is the tvec block of ``cv2.projectPoints``'s
Jacobian evaluated with rvec = tvec = 0. Gauss-Newton / Levenberg-Marquardt steps
delta = -(J^T J + lambda diag(J^T J))^-1 J^T r update T <- T exp(delta) (SE(3) exp).

Covariance (``PnpConfig.covariance``). "fixed": cov6 = sigma^2 (J^T J)^-1 at the
solution, with sigma the configured corner noise or the residual estimate
sigma^2 = |r|^2 / (2N - 6). "measured": every tag's 8 residuals are whitened by the
covariance its detector measured (``TagObservation.corner_cov``, e.g. the PSF model
fit's Gauss-Newton covariance plus a floor; corner_sigma_px^2 I where there is none),
the solve is weighted least squares and cov6 = (J^T C^-1 J)^-1, scaled by
chi^2 / (2N - 6) when chi^2 exceeds its 95 % point with at least 4 degrees of freedom
(more residual than the corners' covariances explain: a model error the detector did
not see). Range,
view angle, blur, contrast and tag count all enter through J and C; nothing is a fixed
0.1 px. The Cramer-Rao lower bound
is the same expression at the true pose with the true corner noise
(:func:`cramer_rao_bound`); for Gaussian corner noise the ML estimate attains it to
first order.

Distortion is handled once (``PnpConfig.distortion``): "model" solves on the distorted
corners with the distortion coefficients inside pi; "undistort" maps the corners to
ideal pixels once (iterated to convergence) and then solves with zero distortion.

Planar reduction: (x, y, psi) = (t_x, t_y, atan2(R_10, R_00)) of T_o_t with
d(x, y)/d rho = R_o_t[:2, :], d(x, y)/d omega = 0, and
d psi / d omega_k = (R_00 (R [e_k]_x)_10 - R_10 (R [e_k]_x)_00) / (R_00^2 + R_10^2).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from tpods_vision.config import bounds, choices
from tpods_vision.evaluation.metrics import nees_values
from tpods_vision.evaluation.metrics import pose_error as pose_errors  # noqa: F401 (re-export)
from tpods_vision.geometry import invert
from tpods_vision.vision.camera import CameraIntrinsics
from tpods_vision.vision.measurement import PoseCandidate, PoseMeasurement
from tpods_vision.vision.rig import tag_corners_g

UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)


@dataclass(frozen=True)
class PnpConfig:
    """PnP settings (``[pose.pnp]``).

    Attributes
    ----------
    corner_sigma_px : float
        Corner noise standard deviation [px] used for the covariance.
    sigma_from_residuals : bool
        Estimate the corner noise from the residuals (sigma^2 = |r|^2 / (2N - 6)) when
        there are more than 6 residuals (else the configured value).
    distortion : str
        "model" (solve on distorted corners with the coefficients) or "undistort"
        (undistort the corners once, then solve with zero distortion).
    max_iterations : int
        Levenberg-Marquardt iterations.
    refine_single : bool
        Refine each IPPE solution with LM (keeps each in its own basin).
    max_tilt_deg : float
        Modules sit on the table, so the target's z axis is within this angle of the
        observer's. Multi-tag and whole-rig solves start from the best-reprojecting
        single-tag candidate that satisfies it (if any); the least-squares cost itself
        carries no prior, so its covariance and bound are pure vision. 180 disables it.
    covariance : str
        "fixed" (corner_sigma_px for every corner) or "measured" (each tag's measured
        corner covariance; module doc).
    """

    corner_sigma_px: float = field(default=0.1, metadata=bounds(0.0, 100.0, lo_open=True))
    sigma_from_residuals: bool = False
    distortion: str = field(default="model", metadata=choices("model", "undistort"))
    max_iterations: int = field(default=20, metadata=bounds(1, 1000))
    refine_single: bool = True
    max_tilt_deg: float = field(default=20.0, metadata=bounds(0.0, 180.0))
    covariance: str = field(default="fixed", metadata=choices("fixed", "measured"))


@dataclass(frozen=True)
class TagObservation:
    """One detected tag of a target, ready for PnP.

    Attributes
    ----------
    tag_id : int
        Tag id.
    camera : str
        Camera name.
    corners_px : ndarray (4, 2)
        Measured corners [px], OpenCV convention and ArUco order (distorted, unless
        ``intrinsics`` has zero distortion and they were undistorted).
    intrinsics : CameraIntrinsics
        The camera model the corners are expressed in.
    T_o_c : ndarray (4, 4)
        Camera pose in the observer body frame.
    T_t_g : ndarray (4, 4)
        Tag pose in the target body frame.
    edge_m : float
        Tag edge (black square) [m].
    corner_cov : ndarray (8, 8) or None
        Measured covariance of the corners [px^2] (u0, v0, u1, v1, ...; the detector's,
        ``Detection.corner_cov``); used with ``PnpConfig.covariance = "measured"``.
    """

    tag_id: int
    camera: str
    corners_px: np.ndarray
    intrinsics: CameraIntrinsics
    T_o_c: np.ndarray
    T_t_g: np.ndarray
    edge_m: float
    corner_cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.corners_px)
        if c.shape != (4, 2) or not np.all(np.isfinite(c)):
            raise ValueError(f"PnP: tag {self.tag_id} in camera {self.camera!r}: corners must "
                             f"be 4 finite (u, v) pairs, got {np.array2string(c, 60)}")

    @property
    def points_t(self) -> np.ndarray:
        """Corners (4, 3) in the target body frame [m]."""
        c = tag_corners_g(self.edge_m)
        return c @ self.T_t_g[:3, :3].T + self.T_t_g[:3, 3]


@dataclass(frozen=True)
class Solve:
    """A pose solution with the quantities behind its covariance.

    Attributes
    ----------
    T_o_t : ndarray (4, 4)
    residuals : ndarray (2N,)
        Reprojection residuals z_hat - z [px].
    jacobian : ndarray (2N, 6)
        d residual / d delta at the solution.
    sigma_px : float
        Corner noise used for ``cov6``.
    cov6 : ndarray (6, 6)
        sigma^2 (J^T J)^-1 (right perturbation, (omega, rho)).
    iterations : int
        LM iterations run.
    """

    T_o_t: np.ndarray
    residuals: np.ndarray
    jacobian: np.ndarray
    sigma_px: float
    cov6: np.ndarray
    iterations: int

    @property
    def rms_px(self) -> float:
        """RMS reprojection error per corner [px] (sqrt of mean squared 2-D error)."""
        return float(np.sqrt(np.mean(self.residuals ** 2) * 2.0))


def prepare(obs: Sequence[TagObservation], cfg: PnpConfig) -> list[TagObservation]:
    """Apply the configured distortion handling once.

    With ``distortion = "undistort"`` the corners become ideal pixels of the same K
    (``cv2.undistortPoints`` iterated to convergence) and the intrinsics lose their
    distortion; with "model" the observations are returned unchanged.
    """
    if cfg.distortion == "model":
        return list(obs)
    out = []
    for o in obs:
        if not np.any(o.intrinsics.D):
            out.append(o)
            continue
        und = cv2.undistortPoints(o.corners_px.reshape(-1, 1, 2).astype(np.float64),
                                  o.intrinsics.K, o.intrinsics.D, R=None, P=o.intrinsics.K,
                                  criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
        out.append(replace(o, corners_px=und, intrinsics=o.intrinsics.undistorted()))
    return out


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrix exp([w]_x) (Rodrigues' formula)."""
    th = float(np.sqrt(w @ w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) + W + 0.5 * (W @ W)
    return np.eye(3) + (np.sin(th) / th) * W + ((1.0 - np.cos(th)) / th ** 2) * (W @ W)


def se3_exp(delta: np.ndarray) -> np.ndarray:
    """exp of the twist delta = (omega, rho) as a 4x4 transform (SE(3) exponential).

    R = exp([omega]_x), t = V rho with V = I + (1 - cos th)/th^2 W + (th - sin th)/th^3 W^2.
    """
    delta = np.asarray(delta, dtype=np.float64)
    w, rho = delta[:3], delta[3:]
    th = float(np.sqrt(w @ w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-8:
        V = np.eye(3) + 0.5 * W
    else:
        V = (np.eye(3) + (1 - np.cos(th)) / th ** 2 * W
             + (th - np.sin(th)) / th ** 3 * (W @ W))
    T = np.eye(4)
    T[:3, :3] = _rodrigues(w)
    T[:3, 3] = V @ rho
    return T


def _whitener(o: TagObservation, sigma_px: float) -> np.ndarray:
    """L^-1 (8, 8) with L L^T the tag's corner covariance (sigma_px^2 I if unmeasured)."""
    C = o.corner_cov if o.corner_cov is not None else sigma_px ** 2 * np.eye(8)
    C = np.asarray(C, dtype=np.float64)
    if C.shape != (8, 8) or not np.all(np.isfinite(C)):
        raise ValueError(f"tag {o.tag_id}: corner_cov must be a finite (8, 8) matrix, "
                         f"got shape {C.shape}")
    return np.linalg.inv(np.linalg.cholesky(0.5 * (C + C.T)))


class _Problem:
    """Observations grouped by camera, stacked once for fast residual evaluation.

    With ``whiten_sigma`` (the "measured" covariance) each tag's 8 residuals and their
    Jacobian rows are whitened by its corner covariance (``_whitener``).
    """

    def __init__(self, obs: Sequence[TagObservation], whiten_sigma: float | None = None):
        groups: dict[str, list[TagObservation]] = {}
        for o in obs:
            groups.setdefault(o.camera, []).append(o)
        self.groups = []
        self.whitened = whiten_sigma is not None
        for g in groups.values():
            T_c_o = invert(g[0].T_o_c)
            P = np.concatenate([o.points_t for o in g])
            Z = np.concatenate([o.corners_px for o in g]).astype(np.float64)
            Wh = None
            if whiten_sigma is not None:
                Wh = np.zeros((8 * len(g), 8 * len(g)))
                for i, o in enumerate(g):
                    Wh[8 * i:8 * i + 8, 8 * i:8 * i + 8] = _whitener(o, whiten_sigma)
            self.groups.append((T_c_o, P, Z, g[0].intrinsics.K, g[0].intrinsics.D, Wh))
        self.n = sum(len(G[1]) for G in self.groups)

    def residuals(self, T_o_t: np.ndarray, jacobian: bool = True, raw: bool = False
                  ) -> tuple[np.ndarray, np.ndarray | None]:
        """Residuals (whitened, unless ``raw`` or not whitening) and their Jacobian."""
        rs, Js = [], []
        zero = np.zeros(3)
        for T_c_o, P, Z, K, D, Wh in self.groups:
            T_c_tm = T_c_o @ T_o_t              # camera <- target module
            R = T_c_tm[:3, :3]
            p_c = P @ R.T + T_c_tm[:3, 3]
            p_c[:, 2] = np.maximum(p_c[:, 2], 1e-6)
            if jacobian:
                uv, jac = cv2.projectPoints(p_c, zero, zero, K, D)
                A = jac[:, 3:6].reshape(-1, 2, 3) @ R          # (d uv / d p_c) R_c_t
                # row a of A [-[p]_x, I] = [p x a, a]  (cross product written out:
                # np.cross costs more than the whole projection here)
                px, py, pz = P[:, None, 0], P[:, None, 1], P[:, None, 2]
                ax, ay, az = A[..., 0], A[..., 1], A[..., 2]
                Jp = np.stack([py * az - pz * ay, pz * ax - px * az, px * ay - py * ax,
                               ax, ay, az], axis=2).reshape(-1, 6)
                Js.append(Jp if Wh is None or raw else Wh @ Jp)
            else:
                uv, _ = cv2.projectPoints(p_c, zero, zero, K, D)
            rg = (uv.reshape(-1, 2) - Z).reshape(-1)
            rs.append(rg if Wh is None or raw else Wh @ rg)
        return np.concatenate(rs), (np.concatenate(Js) if jacobian else None)


def residuals_and_jacobian(obs: Sequence[TagObservation],
                           T_o_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection residuals (2N,) [px] and their Jacobian (2N, 6) w.r.t. delta.

    Residual order: camera by camera (first appearance), then observation by
    observation, corner by corner, (u, v). Points behind a camera are projected at
    z = 1e-6 (huge but finite residuals).
    """
    r, J = _Problem(obs).residuals(np.asarray(T_o_t, dtype=np.float64))
    return r, J  # type: ignore[return-value]


def _chi2_95(dof: int) -> float:
    from scipy.stats import chi2

    return float(chi2.ppf(0.95, dof))


def _problem(obs: Sequence[TagObservation], cfg: PnpConfig) -> _Problem:
    return _Problem(obs, cfg.corner_sigma_px if cfg.covariance == "measured" else None)


def _solution(prob: _Problem, T: np.ndarray, r: np.ndarray, J: np.ndarray, cfg: PnpConfig,
              iterations: int) -> Solve:
    """The Solve at T from the (possibly whitened) residuals r and Jacobian J."""
    if not prob.whitened:
        sigma = _sigma(r, cfg)
        return Solve(T, r, J, sigma, information_cov(J, sigma), iterations)
    dof = r.size - 6
    chi2 = float(r @ r)
    # more residual than the corners' covariances explain (beyond the chi^2 95 % point:
    # inflating at every chi^2 > dof would make consistent covariances conservative)
    scale = chi2 / dof if dof >= 4 and chi2 > _chi2_95(dof) else 1.0
    cov = information_cov(J, 1.0) * scale
    r_raw, J_raw = prob.residuals(T, raw=True)
    # sigma_px: the isotropic corner noise that gives the same total covariance
    unit = float(np.trace(information_cov(J_raw, 1.0)))
    sig = float(np.sqrt(np.trace(cov) / unit)) if unit > 0 else float("nan")
    return Solve(T, r_raw, J_raw, sig, cov, iterations)


def _sigma(r: np.ndarray, cfg: PnpConfig) -> float:
    if cfg.sigma_from_residuals and r.size > 6:
        return float(np.sqrt(np.sum(r ** 2) / (r.size - 6)))
    return cfg.corner_sigma_px


def information_cov(J: np.ndarray, sigma_px: float) -> np.ndarray:
    """sigma^2 (J^T J)^-1, with a pseudo-inverse if J is rank deficient."""
    A = J.T @ J
    try:
        cov = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(A)
    cov = sigma_px ** 2 * cov
    return 0.5 * (cov + cov.T)


def levenberg_marquardt(x0, residuals, update, max_iterations: int, rel_tol: float,
                        step_tol: float):
    """Damped Gauss-Newton (Levenberg-Marquardt, Marquardt's diagonal scaling) from
    ``x0``: the one step loop of :func:`refine` and the Teensy's planar solve.

    ``residuals(x, jacobian)`` gives (r, J) at x (J may be None when ``jacobian`` is
    False: the trial points need only r; a J given anyway is taken as the accepted
    point's); ``update(x, step)`` the point moved by a step. Per iteration up to ten
    damping trials: the step solves (J^T J + lam (diag(J^T J) + 1e-12)) step = -J^T r;
    a trial that lowers the cost |r|^2 is taken (lam / 10, at least 1e-9), else lam x
    10. Stops after ``max_iterations``, when no trial lowers the cost, or when a taken
    step lowers it by less than ``rel_tol`` of the cost or is shorter than
    ``step_tol``. Returns (x, r, J, iterations run).
    """
    x = x0
    r, J = residuals(x, True)
    cost = float(r @ r)
    lam = 1e-3
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007
        A = J.T @ J
        g = J.T @ r
        improved = converged = False
        for _ in range(10):
            try:
                step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            x_new = update(x, step)
            r_new, J_new = residuals(x_new, False)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                improved = True
                converged = (cost - c_new < rel_tol * cost
                             or float(np.linalg.norm(step)) < step_tol)
                x, cost = x_new, c_new
                r, J = residuals(x, True) if J_new is None else (r_new, J_new)
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
        if not improved or converged:
            break
    return x, r, J, it


def refine(obs: Sequence[TagObservation], T0: np.ndarray, cfg: PnpConfig,
           _prob: _Problem | None = None) -> Solve:
    """Levenberg-Marquardt on SE(3) (right perturbation) from ``T0``
    (:func:`levenberg_marquardt`; stops at a relative cost decrease below 1e-6 or a
    step below 1e-9).

    Minimises sum |pi(T_c_o T_o_t p_t) - z|^2 over all corners of ``obs``.
    """
    prob = _prob or _problem(obs, cfg)
    T, r, J, it = levenberg_marquardt(
        np.array(T0, dtype=np.float64), lambda T, jac: prob.residuals(T, jacobian=jac),
        lambda T, step: T @ se3_exp(step), cfg.max_iterations, 1e-6, 1e-9)
    return _solution(prob, T, r, J, cfg, it)


def planar_jacobian(T_o_t: np.ndarray) -> np.ndarray:
    """d (x, y, psi) / d delta (3, 6) of T_o_t under the right perturbation."""
    R = T_o_t[:3, :3]
    J = np.zeros((3, 6))
    J[0:2, 3:6] = R[0:2, :]
    den = R[0, 0] ** 2 + R[1, 0] ** 2
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        dR = R @ np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
        J[2, k] = (R[0, 0] * dR[1, 0] - R[1, 0] * dR[0, 0]) / max(den, 1e-18)
    return J


def planar(T_o_t: np.ndarray, cov6: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, y, psi) of T_o_t and its 3x3 covariance J3 cov6 J3^T."""
    p = np.array([T_o_t[0, 3], T_o_t[1, 3], np.arctan2(T_o_t[1, 0], T_o_t[0, 0])])
    J3 = planar_jacobian(T_o_t)
    c3 = J3 @ cov6 @ J3.T
    return p, 0.5 * (c3 + c3.T)


def to_candidate(s: Solve) -> PoseCandidate:
    """The measurement-interface view of a solve."""
    p, c3 = planar(s.T_o_t, s.cov6)
    return PoseCandidate(T_o_t=s.T_o_t, cov6=s.cov6, planar=p, cov3=c3,
                         reproj_rms_px=s.rms_px)


#: Smallest corner quadrilateral PnP accepts [px^2] (coincident or collinear corners
#: have no pose; the detector's smallest tags are ~8 px a side, 64 px^2).
MIN_TAG_AREA_PX2 = 1.0


def ippe_pair(o: TagObservation) -> list[tuple[np.ndarray, float]]:
    """Both IPPE_SQUARE solutions of one tag as (T_o_t, reprojection RMS [px]), best first.

    ``cv2.solvePnPGeneric`` with ``SOLVEPNP_IPPE_SQUARE`` needs the corners in the order
    (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2): exactly ``tag_corners_g``.
    """
    obj = tag_corners_g(o.edge_m)
    x, y = o.corners_px[:, 0], o.corners_px[:, 1]
    area = 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))   # shoelace [px^2]
    if area < MIN_TAG_AREA_PX2:
        raise ValueError(f"PnP: tag {o.tag_id} in camera {o.camera!r}: degenerate corners "
                         f"(quadrilateral of {area:.3g} px^2 < {MIN_TAG_AREA_PX2} px^2)")
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        obj, o.corners_px.reshape(-1, 1, 2).astype(np.float64), o.intrinsics.K,
        o.intrinsics.D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    out = []
    T_g_t = invert(o.T_t_g)
    for i in range(int(n)):
        T_c_g = np.eye(4)
        T_c_g[:3, :3] = _rodrigues(np.asarray(rvecs[i], dtype=np.float64).reshape(3))
        T_c_g[:3, 3] = np.asarray(tvecs[i], dtype=np.float64).reshape(3)
        out.append((o.T_o_c @ T_c_g @ T_g_t, float(np.asarray(errs).reshape(-1)[i])))
    out.sort(key=lambda x: x[1])
    return out


def tilt_deg(T_o_t: np.ndarray) -> float:
    """Angle between the target's z axis and the observer's z axis [deg]."""
    return float(np.degrees(np.arccos(min(1.0, max(-1.0, float(T_o_t[2, 2]))))))


def solve_single(o: TagObservation, cfg: PnpConfig | None = None, t: float = 0.0,
                 target: int = -1) -> PoseMeasurement:
    """Single-tag solve keeping both IPPE solutions (kind "single").

    Each IPPE solution is (optionally) refined by LM on the 4 corners; the candidates are
    sorted by reprojection RMS, so ``ambiguity_ratio`` is best / second.
    """
    cfg = cfg or PnpConfig()
    (o,) = prepare([o], cfg)
    sols = []
    for T, _ in ippe_pair(o):
        if cfg.refine_single:
            s = refine([o], T, cfg)
        else:
            prob = _problem([o], cfg)
            r, J = prob.residuals(T)
            s = _solution(prob, T, r, J, cfg, 0)
        sols.append(s)
    if not sols:
        raise ValueError(f"PnP: tag {o.tag_id} in camera {o.camera!r}: degenerate corners "
                         "(no IPPE solution)")
    sols.sort(key=lambda s: s.rms_px)
    return PoseMeasurement(t=t, target=target, kind="single",
                           candidates=tuple(to_candidate(s) for s in sols), n_tags=1,
                           cameras=(o.camera,))


def solve_joint(obs: Sequence[TagObservation], cfg: PnpConfig | None = None, t: float = 0.0,
                target: int = -1, kind: str | None = None) -> tuple[PoseMeasurement, Solve]:
    """One least-squares solve over all corners of ``obs`` (multi-tag or whole rig).

    Initialisation: every IPPE candidate of every tag is scored by its reprojection
    RMS over *all* observations; the best one within ``max_tilt_deg`` (if any) seeds
    LM. ``kind`` defaults to "multi" for one camera and "rig" for several.

    Returns
    -------
    (PoseMeasurement, Solve)
        The measurement (one candidate) and the solve with residuals and Jacobian.
    """
    cfg = cfg or PnpConfig()
    if not obs:
        raise ValueError("solve_joint: no observations")
    obs = prepare(obs, cfg)
    cams = tuple(sorted({o.camera for o in obs}))
    kind = kind or ("multi" if len(cams) == 1 else "rig")
    scored = []
    prob = _problem(obs, cfg)
    for o in obs:
        for T, _ in ippe_pair(o):
            r, _ = prob.residuals(T, jacobian=False)
            scored.append((tilt_deg(T) > cfg.max_tilt_deg, float(r @ r), T))
    scored.sort(key=lambda x: (x[0], x[1]))
    s = refine(obs, scored[0][2], cfg, prob)
    m = PoseMeasurement(t=t, target=target, kind=kind, candidates=(to_candidate(s),),
                        n_tags=len(obs), cameras=cams)
    return m, s


def cramer_rao_bound(obs: Sequence[TagObservation], T_o_t_true: np.ndarray,
                     sigma_px: float, cfg: PnpConfig | None = None) -> np.ndarray:
    """Cramer-Rao lower bound (6, 6) of (omega, rho) for these corners at the true pose.

    For z = pi(T p) + n with n ~ N(0, sigma^2 I) the Fisher information is
    J^T J / sigma^2 with J evaluated at the truth, so the bound is sigma^2 (J^T J)^-1.
    """
    cfg = cfg or PnpConfig()
    _, J = residuals_and_jacobian(prepare(obs, cfg), np.asarray(T_o_t_true, dtype=np.float64))
    return information_cov(J, sigma_px)


def position_cov_observer(T_o_t: np.ndarray, cov6: np.ndarray) -> np.ndarray:
    """Covariance (3, 3) of the target position in the observer frame: R Sigma_rho R^T."""
    R = T_o_t[:3, :3]
    return R @ cov6[3:, 3:] @ R.T


def normalised_error(T_est: np.ndarray, T_true: np.ndarray, cov6: np.ndarray) -> float:
    """delta^T cov6^-1 delta with T_est = T_true exp(delta) (chi-square, 6 dof, if consistent).

    delta is computed to first order: omega = log(R_true^T R_est),
    rho = R_true^T (t_est - t_true).
    """
    dR = T_true[:3, :3].T @ T_est[:3, :3]
    w = Rotation.from_matrix(dR).as_rotvec()
    rho = T_true[:3, :3].T @ (T_est[:3, 3] - T_true[:3, 3])
    d = np.concatenate([w, rho])
    return float(nees_values(d[None], np.asarray(cov6, dtype=np.float64)[None])[0])
