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
error: an object held between the fingers keeps them apart, so ``w_open`` first sits above the widest
object's share of the travel (``StateConfig.finger_open_fraction``). That places a change where
the fingers cross it, early for a closing jaw and late for an opening one; once a first decoding
has found the closed stretches, each stretch's ``w_open`` comes down to where the change really
is (:func:`held_thresholds`): half the travel, or just above the width the fingers rest at
when they hold something wider than that, so the change lands where the fingers meet the object
or leave it.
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


def held_thresholds(is_open: np.ndarray, width_m: np.ndarray, sigma_m: np.ndarray, closed_below_m: float,
                    open_above_m: float, margin_sigma: float) -> np.ndarray:
    """(N,) per frame, the opening above which the jaw counts as open, from a first decoding's
    states ``is_open`` (N,) and the measured widths ``width_m`` with their standard errors
    ``sigma_m`` (NaN where none was measured). The jaw is closed below ``closed_below_m`` (half
    its travel) or resting on what it holds: each closed stretch's threshold is its held width
    (the median measured in it) plus ``margin_sigma`` standard errors, at least
    ``closed_below_m`` and at most ``open_above_m``. It applies to the measured frames that an
    unbroken run of measured frames joins to one where that stretch's fingers were seen at rest
    (at or below it): where the fingers were lost from sight while moving, the frames they were
    not seen in cannot say when they stopped, and the first threshold stays. Elsewhere
    ``open_above_m``."""
    closed = ~np.asarray(is_open, dtype=bool)
    width_m, sigma_m = np.asarray(width_m, dtype=np.float64), np.asarray(sigma_m, dtype=np.float64)
    out = np.full(len(closed), float(open_above_m))
    seen = np.isfinite(width_m)
    held_at, centres = [], []
    for a, b in _runs(closed):
        if seen[a:b].any():
            held = float(np.median(width_m[a:b][seen[a:b]])) + margin_sigma * float(np.median(sigma_m[a:b][seen[a:b]]))
            held_at.append((a, b, min(max(held, closed_below_m), open_above_m)))
            centres.append((a + b - 1) / 2)
    for a, b in _runs(seen):  # each unbroken run of measured frames
        joined = [j for j, (c, d, level) in enumerate(held_at)
                  if (width_m[max(a, c):min(b, d)] <= level).any()]
        if joined:
            k = np.arange(a, b)
            nearest = np.array(joined)[np.argmin(np.abs(k[:, None] - np.array(centres)[joined][None, :]), axis=1)]
            out[a:b] = np.array([held_at[j][2] for j in nearest])
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True in ``mask``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(mask, dtype=np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def open_probability(width: FingerWidth, open_above_m: float) -> float:
    """P(open) from a measured width: the chance that the true opening lies above ``open_above_m``."""
    return 0.5 * math.erfc(-(width.width_m - open_above_m) / (math.sqrt(2.0) * width.sigma_m))
