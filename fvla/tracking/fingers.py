"""The jaw's opening measured from tags on the fingers (as UMI measures its gripper's width).

Once the body's tags have given ``T_cam_gripper``, a finger tag has one unknown left: how far
its finger has travelled. The opening w is fitted by Gauss-Newton on the fisheye reprojection
error of the finger tags' corners, each at ``T_cam_gripper · Trans(w · travel) · T_gripper_tag_shut``
(:class:`fvla.calibrate.gripper.FingerTag`): one number from eight residuals a tag, through the
fisheye model, so it holds anywhere in the 220° field. A tag whose corners the fit cannot
explain (a wrong detection, a finger tag glued elsewhere than gripper.json says) is dropped; a
width outside the jaw's travel is no measurement.

The width becomes evidence for the open/closed decoder as ``P(open) = Φ((w - w_open) / σ_w)``,
where ``w_open`` is the width above which the jaw counts as open and σ_w the fit's standard
error: an object held between the fingers keeps them apart, so ``w_open`` sits above the widest
object's share of the travel (``StateConfig.finger_open_fraction``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fvla.calibrate.camera import FisheyeCamera, project_jacobian
from fvla.calibrate.gripper import Gripper


@dataclass(frozen=True)
class FingerWidth:
    width_m: float  # w, the fingers' opening
    sigma_m: float  # its standard error (from the corners' residuals, at least the config's floor)
    tag_ids: tuple[int, ...]  # the finger tags it rests on
    rms_px: float  # their corners' RMS reprojection error at the fitted width


def _fit(camera: FisheyeCamera, T_cam_gripper: np.ndarray, shut_g: np.ndarray, travel_g: np.ndarray,
         uv_px: np.ndarray, width0_m: float, iterations: int = 8) -> tuple[float, float, float] | None:
    """Gauss-Newton for w: corners (M, 3) at w = 0 in the gripper frame moving by ``travel_g``
    (M, 3) per metre. Returns (w, RMS px, sqrt of the normal equation's weight) or None when a
    corner leaves the field."""
    R, t = T_cam_gripper[:3, :3], T_cam_gripper[:3, 3]
    dp_dw = travel_g @ R.T  # (M, 3): the corners' motion in the camera frame per metre

    def linearised(w: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(residuals (2M,), their derivative in w (2M,)) at opening w."""
        p = (shut_g + w * travel_g) @ R.T + t
        if not camera.project(p)[1].all():
            return None
        uv, J = project_jacobian(camera.K, camera.D, p)
        return (uv - uv_px).ravel(), np.einsum("nij,nj->ni", J, dp_dw).ravel()

    w = width0_m
    for _ in range(iterations):
        lin = linearised(w)
        if lin is None:
            return None
        r, dr_dw = lin
        h = float(dr_dw @ dr_dw)
        if h <= 0:
            return None
        step = -float(dr_dw @ r) / h
        w += step
        if abs(step) < 1e-7:
            break
    lin = linearised(w)
    if lin is None:
        return None
    r, dr_dw = lin
    return w, float(np.sqrt(np.mean(np.sum(r.reshape(-1, 2) ** 2, axis=1)))), math.sqrt(float(dr_dw @ dr_dw))


def measure_width(camera: FisheyeCamera, gripper: Gripper, T_cam_gripper: np.ndarray,
                  corners_px: dict[int, np.ndarray], max_rms_px: float, noise_px: float,
                  sigma_floor_m: float, slack_m: float) -> FingerWidth | None:
    """The opening from the finger tags seen (``corners_px``: tag id -> (4, 2) fisheye pixels,
    OpenCV's convention) at the body's pose; None when no finger tag gives a width inside the
    jaw's travel (widened by ``slack_m``) with corners within ``max_rms_px``. ``noise_px`` is the
    least corner noise assumed for the standard error."""
    by_id = {f.tag_id: f for f in gripper.finger_tags}
    seen = [by_id[i] for i in sorted(corners_px) if i in by_id]
    if not seen:
        return None
    jaw = gripper.jaw
    start = (jaw.open_width_m + jaw.closed_width_m) / 2

    def attempt(tags: list) -> FingerWidth | None:
        shut = np.concatenate([f.corners_gripper(0.0) for f in tags])
        travel = np.repeat(np.stack([f.travel_gripper for f in tags]), 4, axis=0)
        uv = np.concatenate([np.asarray(corners_px[f.tag_id], dtype=np.float64) for f in tags])
        fit = _fit(camera, T_cam_gripper, shut, travel, uv, start)
        if fit is None:
            return None
        w, rms, info = fit
        if rms > max_rms_px or not jaw.closed_width_m - slack_m <= w <= jaw.open_width_m + slack_m:
            return None
        dof = max(uv.size - 1, 1)
        sigma_px = max(rms * math.sqrt(uv.size / dof), noise_px)
        return FingerWidth(w, max(sigma_px / info, sigma_floor_m), tuple(f.tag_id for f in tags), rms)

    together = attempt(seen)
    if together is not None or len(seen) == 1:
        return together
    alone = [m for m in (attempt([f]) for f in seen) if m is not None]  # one of them is wrong
    return min(alone, key=lambda m: m.rms_px) if alone else None


def open_probability(width: FingerWidth, open_above_m: float) -> float:
    """P(open) from a measured width: the chance that the true opening lies above ``open_above_m``."""
    return 0.5 * math.erfc(-(width.width_m - open_above_m) / (math.sqrt(2.0) * width.sigma_m))
