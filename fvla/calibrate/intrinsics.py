"""Fitting the fisheye's intrinsics (K, k1..k4) to views of a calibration target.

Robust nonlinear least squares (SciPy's trust-region solver) over the
intrinsics and one pose per view, through this project's model, so that corners past 90° count
like any other. Very wide lenses need a start near the answer; it comes from the data:

1. an equidistant lens (θd = θ) centred on the image, its focal searched on a log grid: for each
   candidate focal, every view's corners are unprojected to rays, the board pose is solved by
   planar PnP on those rays (rotated into a virtual pinhole around their mean direction, where
   ordinary PnP is well posed whatever the angle), and the candidate's score is the median
   reprojection error over views;
2. a robust fit (Huber loss) of everything from there;
3. corners farther than ``outlier_sigma`` robust standard deviations, and views whose error is
   ``view_outlier_ratio`` times the median, are rejected (and reported); a plain least-squares
   fit of the rest gives the result and, from its Jacobian, each parameter's standard deviation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from fvla.calibrate import se3
from fvla.calibrate.board import BoardView
from fvla.calibrate.camera import FisheyeCamera, kb_theta_d, project_kannala_brandt
from fvla.calibrate.pnp import pose_from_rays
from fvla.errors import FvlaError


@dataclass(frozen=True)
class IntrinsicsConfig:
    fix_skew: bool = True  # pixels are square-gridded on every sensor we know
    max_fov_deg: float = 0.0  # the valid field to write; 0: twice the widest corner angle seen
    loss_scale_px: float = 1.0  # Huber's threshold in the robust fit
    outlier_sigma: float = 5.0  # corners farther than this many robust sigmas are rejected
    outlier_min_px: float = 1.0  # ... but never those within this many pixels
    view_outlier_ratio: float = 3.0  # views whose RMS exceeds this times the median RMS
    min_view_points: int = 8  # views with fewer usable points are dropped
    min_views: int = 3
    focal_candidates: int = 60  # log grid of the equidistant focal search

    def __post_init__(self) -> None:
        if self.min_views < 2 or self.min_view_points < 4:
            raise ValueError("min_views must be >= 2 and min_view_points >= 4")
        if not 0.0 <= self.max_fov_deg < 360.0:
            raise ValueError(f"max_fov_deg must lie in [0, 360), got {self.max_fov_deg}")


@dataclass
class Calibration:
    camera: FisheyeCamera  # with rms_px, images_used and std in its extras
    rms_px: float
    std: dict[str, float]
    views: list[BoardView]  # the views used, in order
    T_cam_target: list[np.ndarray]  # (4, 4) per view used
    residuals_px: list[np.ndarray]  # (N, 2) per view used, after rejection (NaN where rejected)
    view_rms_px: list[float]
    rejected_views: dict[str, str] = field(default_factory=dict)  # name -> why
    rejected_corners: int = 0
    theta_max_seen_deg: float = 0.0
    warnings: list[str] = field(default_factory=list)


# -- parameters ------------------------------------------------------------------------------

def _names(fix_skew: bool) -> list[str]:
    return ["fx", "fy", "cx", "cy"] + ([] if fix_skew else ["skew"]) + ["k1", "k2", "k3", "k4"]


def _unpack_intrinsics(x: np.ndarray, fix_skew: bool) -> tuple[np.ndarray, np.ndarray]:
    fx, fy, cx, cy = x[:4]
    skew = 0.0 if fix_skew else x[4]
    D = x[4 if fix_skew else 5:][:4]
    K = np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, D


def _rotations(rvecs: np.ndarray) -> np.ndarray:
    """Rodrigues for (V, 3) rotation vectors at once: (V, 3, 3)."""
    angle = np.linalg.norm(rvecs, axis=1)
    safe = np.where(angle < 1e-12, 1.0, angle)
    k = rvecs / safe[:, None]
    K = np.zeros((len(rvecs), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(angle)[:, None, None], (1.0 - np.cos(angle))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


class _Problem:
    """All views' points stacked, with the view each belongs to."""

    def __init__(self, views: list[BoardView], fix_skew: bool):
        self.fix_skew = fix_skew
        self.n_intr = 8 if fix_skew else 9
        self.points = np.concatenate([v.points_target for v in views])
        self.uv = np.concatenate([v.uv_px for v in views])
        self.view_of = np.concatenate([np.full(len(v.uv_px), k) for k, v in enumerate(views)])
        self.n_views = len(views)

    def residuals(self, x: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        K, D = _unpack_intrinsics(x, self.fix_skew)
        poses = x[self.n_intr:].reshape(self.n_views, 6)
        R = _rotations(poses[:, :3])[self.view_of]
        p = np.einsum("nij,nj->ni", R, self.points) + poses[self.view_of, 3:]
        uv, _ = project_kannala_brandt(K, D, p)
        r = uv - self.uv
        if mask is not None:
            r = r[mask]
        return r.ravel()

    def jacobian(self, x: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Dense Jacobian by central differences, cheaply: a residual depends on one view's
        pose only, so one pose component of every view is stepped at once."""
        rows_view = np.repeat(self.view_of if mask is None else self.view_of[mask], 2)
        J = np.zeros((len(rows_view), len(x)))
        step = 1e-6 * np.maximum(1.0, np.abs(x))
        for j in range(self.n_intr):
            e = np.zeros_like(x)
            e[j] = step[j]
            J[:, j] = (self.residuals(x + e, mask) - self.residuals(x - e, mask)) / (2 * step[j])
        for c in range(6):
            cols = self.n_intr + 6 * np.arange(self.n_views) + c
            e = np.zeros_like(x)
            e[cols] = step[cols]
            d = (self.residuals(x + e, mask) - self.residuals(x - e, mask)) / (2 * step[cols][rows_view])
            J[np.arange(len(rows_view)), cols[rows_view]] = d
        return J


# -- the start ---------------------------------------------------------------------------------

def equidistant_rays(uv_px: np.ndarray, f: float, c: np.ndarray) -> np.ndarray:
    d = (uv_px - c) / f
    theta = np.linalg.norm(d, axis=1)
    s = np.where(theta > 1e-12, np.sin(theta) / np.maximum(theta, 1e-12), 1.0)
    return np.column_stack((d * s[:, None], np.cos(theta)))


def initial_guess(views: list[BoardView], width: int, height: int,
                  candidates: int) -> tuple[float, list[np.ndarray]]:
    """The equidistant focal that best explains the views, and each view's pose under it."""
    c = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    K0 = lambda f: np.array([[f, 0.0, c[0]], [0.0, f, c[1]], [0.0, 0.0, 1.0]])  # noqa: E731
    best = (math.inf, 0.0, [])
    # From a lens that maps 360° onto the image diagonal to one that maps ~60° onto its width.
    f_lo, f_hi = math.hypot(width, height) / (2.0 * math.pi), 1.0 * max(width, height)
    for f in np.geomspace(f_lo, f_hi, candidates):
        errors, poses = [], []
        for v in views:
            T = pose_from_rays(equidistant_rays(v.uv_px, f, c), v.points_target)
            if T is None:
                errors.append(math.inf)
                poses.append(None)
                continue
            p = v.points_target @ T[:3, :3].T + T[:3, 3]
            uv, _ = project_kannala_brandt(K0(f), np.zeros(4), p)
            errors.append(float(np.sqrt(np.mean(np.sum((uv - v.uv_px) ** 2, axis=1)))))
            poses.append(T)
        score = float(np.median(errors))
        if score < best[0]:
            best = (score, float(f), poses)
    if not math.isfinite(best[0]):
        raise FvlaError("no focal length explains the target views: check that target.json "
                        "describes the printed target (its size and type)")
    return best[1], best[2]


# -- the fit -------------------------------------------------------------------------------------

def calibrate_intrinsics(views: list[BoardView], width: int, height: int,
                         config: IntrinsicsConfig = IntrinsicsConfig(),
                         rejected: dict[str, str] | None = None) -> Calibration:
    """Fit the camera to the views; every rejection is reported (added to ``rejected``)."""
    rejected = {} if rejected is None else rejected
    views = [v for v in views if _enough(v, config, rejected)]
    if len(views) < config.min_views:
        raise FvlaError(f"only {len(views)} usable view(s) of the target (need {config.min_views}); "
                        "record more views with the whole target or most of it in sight")
    f0, poses0 = initial_guess(views, width, height, config.focal_candidates)
    keep = [k for k, T in enumerate(poses0) if T is not None]
    for k in sorted(set(range(len(views))) - set(keep)):
        rejected[views[k].name] = "no pose explains its corners"
    views = [views[k] for k in keep]
    poses0 = [poses0[k] for k in keep]
    intr0 = [f0, f0, (width - 1) / 2.0, (height - 1) / 2.0] + ([] if config.fix_skew else [0.0]) + [0.0] * 4
    x = np.concatenate([intr0] + [np.concatenate((se3.rotvec_from_rotation(T[:3, :3]), T[:3, 3]))
                                  for T in poses0])

    # Robust fit, reject, repeat: views that disagree go first (they drag every corner), then
    # single corners; a last plain least-squares fit over the inliers gives the answer.
    problem = _Problem(views, config.fix_skew)
    mask = np.ones(len(problem.uv), dtype=bool)
    for _ in range(6):
        x = _solve(problem, x, mask, "huber", config)
        err = np.linalg.norm(problem.residuals(x).reshape(-1, 2), axis=1)
        sigma = float(np.median(err[mask])) / 1.1774  # the median norm of a 2-D Gaussian
        inlier = err <= max(config.outlier_sigma * sigma, config.outlier_min_px)
        counts = np.bincount(problem.view_of[inlier], minlength=len(views))
        view_rms = np.array([_rms(err[(problem.view_of == k) & inlier]) for k in range(len(views))])
        limit = max(config.view_outlier_ratio * float(np.median(view_rms)), config.outlier_min_px)
        bad = [k for k in range(len(views)) if counts[k] < config.min_view_points or view_rms[k] > limit]
        if not bad:
            if np.array_equal(inlier, mask):
                break
            mask = inlier
            continue
        for k in bad:
            rejected[views[k].name] = f"reprojection error {view_rms[k]:.2f} px over {counts[k]} inlier corners"
        keep = [k for k in range(len(views)) if k not in bad]
        if len(keep) < config.min_views:
            raise FvlaError(f"only {len(keep)} view(s) agree with each other (need {config.min_views}); "
                            "check target.json against the printed target")
        n = problem.n_intr
        x = np.concatenate([x[:n]] + [x[n + 6 * k: n + 6 * k + 6] for k in keep])
        views = [views[k] for k in keep]
        problem = _Problem(views, config.fix_skew)
        mask = np.ones(len(problem.uv), dtype=bool)
    result = least_squares(problem.residuals, x, jac=problem.jacobian, args=(mask,),
                           x_scale="jac", method="trf", tr_solver="exact", max_nfev=100)
    return _finish(problem, result, mask, views, width, height, config, rejected, int((~mask).sum()))


def _solve(problem: _Problem, x: np.ndarray, mask: np.ndarray, loss: str,
           config: IntrinsicsConfig) -> np.ndarray:
    result = least_squares(problem.residuals, x, jac=problem.jacobian, args=(mask,), loss=loss,
                           f_scale=config.loss_scale_px, x_scale="jac", method="trf",
                           tr_solver="exact", max_nfev=200)
    return result.x


def _enough(view: BoardView, config: IntrinsicsConfig, rejected: dict[str, str]) -> bool:
    if len(view.uv_px) < config.min_view_points:
        rejected[view.name] = f"only {len(view.uv_px)} target points seen"
        return False
    return True


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(err ** 2))) if len(err) else math.inf


def _finish(problem: _Problem, result, mask: np.ndarray, views: list[BoardView],
            width: int, height: int, config: IntrinsicsConfig, rejected: dict[str, str],
            rejected_corners: int) -> Calibration:
    x = result.x
    K, D = _unpack_intrinsics(x, config.fix_skew)
    r = problem.residuals(x).reshape(-1, 2)
    err = np.linalg.norm(r, axis=1)
    rms = _rms(err[mask])
    if rms > 5.0:
        raise FvlaError(f"the fit did not converge (RMS {rms:.1f} px): check that target.json "
                        "matches the printed target and that the views show it sharply")
    # Standard deviations: σ² (JᵀJ)⁻¹ at the solution, σ² from the residuals.
    J = problem.jacobian(x, mask)
    dof = max(2 * int(mask.sum()) - len(x), 1)
    sigma2 = float(np.sum(r[mask] ** 2)) / dof
    cov = np.linalg.pinv(J.T @ J) * sigma2
    names = _names(config.fix_skew)
    std = {n: float(math.sqrt(max(cov[k, k], 0.0))) for k, n in enumerate(names)}

    poses = x[problem.n_intr:].reshape(-1, 6)
    T_cam_target = [se3.transform(se3.rotation_from_rotvec(p[:3]), p[3:]) for p in poses]
    theta_seen = 0.0
    for v, T in zip(views, T_cam_target):
        pc = v.points_target @ T[:3, :3].T + T[:3, 3]
        theta_seen = max(theta_seen, float(np.degrees(se3.angle_from_axis(pc).max())))
    fov = config.max_fov_deg or math.floor(20.0 * theta_seen) / 10.0
    extras = {"rms_px": round(rms, 4), "images_used": len(views),
              "std": {n: round(s, 6) for n, s in std.items()}}
    try:
        camera = FisheyeCamera(width=width, height=height, K=K.tolist(), D=D.tolist(),
                               max_fov_deg=fov, extras=extras)
    except FvlaError as exc:
        raise FvlaError(f"the fitted distortion is not usable over {fov:g}°: {exc}") from None
    residuals, view_rms = [], []
    for k in range(len(views)):
        sel = problem.view_of == k
        rv = r[sel].copy()
        rv[~mask[sel]] = np.nan
        residuals.append(rv)
        view_rms.append(_rms(err[sel & mask]))
    calib = Calibration(camera=camera, rms_px=rms, std=std, views=views, T_cam_target=T_cam_target,
                        residuals_px=residuals, view_rms_px=view_rms, rejected_views=rejected,
                        rejected_corners=rejected_corners, theta_max_seen_deg=theta_seen)
    calib.warnings.extend(coverage_warnings(calib))
    return calib


def coverage_warnings(calib: Calibration) -> list[str]:
    """Warn when the corners did not reach the edge of the image: the model is extrapolated
    beyond the widest angle seen."""
    cam = calib.camera
    K = cam.K
    edge_px = np.array([[0.0, K[1, 2]], [cam.width - 1.0, K[1, 2]], [K[0, 2], 0.0], [K[0, 2], cam.height - 1.0]])
    yd = (edge_px[:, 1] - K[1, 2]) / K[1, 1]
    xd = (edge_px[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    # Invert θd(θ) where it rises, not only inside the field written (that is the field seen).
    theta = np.linspace(0.0, math.pi, 4001)
    theta_d = kb_theta_d(theta, cam.D)
    rising = np.flatnonzero(np.diff(theta_d) <= 0)
    top = int(rising[0]) if len(rising) else len(theta) - 1
    theta_edge = float(np.degrees(np.interp(np.hypot(xd, yd).min(), theta_d[: top + 1], theta[: top + 1])))
    out = []
    if calib.theta_max_seen_deg < 0.85 * theta_edge:
        out.append(f"corners were seen only out to {calib.theta_max_seen_deg:.0f}° from the axis; the "
                   f"image reaches about {theta_edge:.0f}° at its edges: beyond that the model is "
                   "extrapolated, so record views with the target near the edge of the image")
    return out
