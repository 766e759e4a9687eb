"""One gripper's pose in one frame, ``T_cam_gripper``, from the corners of its tags.

PnP runs on bearing vectors: the corners' rays through the fisheye model, put into a virtual
pinhole that looks along their mean direction (a gripper spans a few degrees, so this holds for
tags past 90° off the axis, where undistort-to-pinhole PnP breaks). Candidate poses come from
all corners together (SQPnP; IPPE's two solutions when every tag seen lies in one plane), from
each tag alone (IPPE's two), and from the previous frame's prediction; the one most tags agree
with is refined by Levenberg-Marquardt on the corners' reprojection error in fisheye pixels
(Huber-weighted), tags that still disagree with the body are dropped, and a planar flip whose
error is as small as the chosen pose's is settled by the prediction (without one, the fit says
so, and the tracker does not trust it). A recent prediction that every tag agrees with and that
refines to within the corners' noise is taken without PnP: no other candidate could win then,
and most frames of a tracked gripper are such frames.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.calibrate.pnp import pnp_on_rays
from fvla.tracking import pose_kernel
from fvla.tracking.config import DetectConfig



@dataclass(frozen=True, eq=False)
class PoseFit:
    T_cam_gripper: np.ndarray
    tag_ids: tuple[int, ...]  # the tags the pose rests on
    rejected_ids: tuple[int, ...]  # tags whose corners disagree with the body
    reproj_px: float  # RMS corner error of the kept tags, fisheye pixels
    ambiguity: str = ""  # a planar flip fits as well: "resolved" by the prediction, or "unresolved";
    # "predicted": the prediction alone explained every tag, so no flip was looked for


@dataclass(frozen=True, eq=False)
class _Corners:
    """The tags of one gripper seen in a frame, stacked: corner k of tag ``ids[k // 4]``."""

    ids: tuple[int, ...]
    points_gripper: np.ndarray  # (4n, 3)
    uv_px: np.ndarray  # (4n, 2)
    rays_cam: np.ndarray  # (4n, 3) the corners' unit rays
    centres_gripper: np.ndarray  # (n, 3)
    normals_gripper: np.ndarray  # (n, 3) outward: toward whoever sees the tag's front
    weights: np.ndarray | None = None  # (4n, 2, 2) each corner's residual weighting (blur)

    def subset(self, ids: tuple[int, ...]) -> _Corners:
        k = [self.ids.index(i) for i in ids]
        c = np.concatenate([np.arange(4 * j, 4 * j + 4) for j in k])
        return _Corners(ids, self.points_gripper[c], self.uv_px[c], self.rays_cam[c],
                        self.centres_gripper[k], self.normals_gripper[k],
                        None if self.weights is None else self.weights[c])


def blur_weights(motion_px: np.ndarray, blur_ref_px: float) -> np.ndarray:
    """(N, 2, 2) weights for the residuals of corners that move ``motion_px`` (N, 2) a frame.

    Motion blur smears a tag along its motion, and pupil-apriltags' corners then sit inside the
    true ones along it (the quad shrinks, and a pose from it lies too far): the error along the
    motion counts 1 / sqrt(1 + (m / blur_ref_px)²) as much, the error across it in full."""
    m = np.linalg.norm(motion_px, axis=1)
    d = motion_px / np.maximum(m, 1e-12)[:, None]
    k = 1.0 - 1.0 / np.sqrt(1.0 + (m / blur_ref_px) ** 2)
    return np.eye(2) - k[:, None, None] * d[:, :, None] * d[:, None, :]


def _tag_rms(camera: FisheyeCamera, poses: np.ndarray, corners: _Corners) -> np.ndarray:
    """(C, n) RMS corner error of each tag under each of C poses (inf for a tag behind the
    lens, outside its field, or turned away from it); compiled (pose_kernel.py)."""
    return pose_kernel.tag_rms(np.ascontiguousarray(poses, dtype=np.float64), corners.points_gripper,
                               corners.uv_px, corners.centres_gripper, corners.normals_gripper, camera.K,
                               np.asarray(camera.D, dtype=np.float64), camera.theta_max_rad)


# A refinement step this small (1e-6 rad, 1 µm) moves no corner by more than a few
# thousandths of a pixel: the pose has converged.
_STEP_TOLERANCE = 1e-6


def refine_pose(camera: FisheyeCamera, T: np.ndarray, points_obj: np.ndarray, uv_px: np.ndarray,
                huber_px: float, iterations: int, weights: np.ndarray | None = None) -> np.ndarray:
    """Levenberg-Marquardt on the fisheye reprojection error, the pose perturbed on the left
    (``exp(δ) T``, δ = (ω, v) in the camera frame), Huber-weighted; ``weights`` (N, 2, 2), if
    given, multiply each corner's residual first (:func:`blur_weights`). It stops once a step
    moves the pose by less than ``_STEP_TOLERANCE`` (radians, metres) or the cost stalls. The
    loop is compiled (pose_kernel.py)."""
    points = np.ascontiguousarray(points_obj, dtype=np.float64)
    if weights is None:
        weights = np.broadcast_to(np.eye(2), (len(points), 2, 2))
    R, t = pose_kernel.refine(points, np.ascontiguousarray(uv_px, dtype=np.float64),
                              np.ascontiguousarray(weights, dtype=np.float64), np.ascontiguousarray(T[:3, :3]),
                              np.ascontiguousarray(T[:3, 3]), camera.K, np.asarray(camera.D, dtype=np.float64),
                              float(huber_px), int(iterations), _STEP_TOLERANCE)
    return se3.transform(R, t)


def _rotation_gap(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.linalg.norm(se3.rotvec_from_rotation(A[:3, :3].T @ B[:3, :3])))


def fit_gripper_pose(camera: FisheyeCamera, gripper: Gripper, corners_px: dict[int, np.ndarray],
                     prior: np.ndarray | None, config: DetectConfig,
                     prior_turn_rad: float | None = None,
                     motion_px: dict[int, np.ndarray] | None = None) -> PoseFit | None:
    """The gripper's pose from its tags' corners (fisheye pixels, pupil's order); ``prior``, the
    predicted pose, settles planar flips: the flip nearest to it in rotation wins. An older prior
    (the gripper was lost a while) comes with ``prior_turn_rad``, how far the gripper can have
    turned since: it settles a flip only when one candidate lies that near and the others over
    twice as far. ``motion_px``: per tag, its corners' expected image motion a frame (4, 2),
    which weights their errors down along it (``config.blur_ref_px``). None when no pose
    explains the corners."""
    corners = _stacked_corners(camera, gripper, corners_px, motion_px if config.blur_ref_px > 0 else None,
                               config.blur_ref_px)
    if corners is None:
        return None
    chosen = _refined_prediction(camera, corners, prior, config) if prior_turn_rad is None else None
    if chosen is None:
        chosen = _best_candidate(camera, corners, prior, prior_turn_rad, config)
    if chosen is None:
        return None
    T, inliers, ambiguity, tag_rms = chosen

    # Tags that still disagree with the body once it is fitted: dropped, the rest refitted.
    sub = corners.subset(inliers)
    if len(inliers) > 1:
        errs = tag_rms.tolist()  # a handful of tags: Python's median costs less than numpy's
        keep = tuple(i for k, i in enumerate(inliers)
                     if errs[k] <= max(config.max_tag_reproj_px,
                                       config.reject_ratio * statistics.median(errs[:k] + errs[k + 1:])))
        if keep and keep != inliers:
            inliers, sub = keep, corners.subset(keep)
            T = refine_pose(camera, T, sub.points_gripper, sub.uv_px, config.huber_px, config.refine_iterations,
                            sub.weights)
            tag_rms = _tag_rms(camera, T[None], sub)[0]
    if not np.isfinite(tag_rms).all():
        return None
    rejected = tuple(i for i in corners.ids if i not in inliers)
    return PoseFit(T, inliers, rejected, float(np.sqrt(np.mean(tag_rms ** 2))), ambiguity)


def _stacked_corners(camera: FisheyeCamera, gripper: Gripper, corners_px: dict[int, np.ndarray],
                     motion_px: dict[int, np.ndarray] | None = None, blur_ref_px: float = 0.0
                     ) -> _Corners | None:
    """The body's tags among ``corners_px`` whose corners all lie in the valid field, stacked
    with their rays (and their blur weights, for the tags ``motion_px`` has)."""
    obj = gripper.tag_corners_gripper()
    frames = dict(zip(gripper.tag_ids, gripper.T_gripper_tag))
    ids = tuple(sorted(i for i in corners_px if i in obj))
    if not ids:
        return None
    uv = np.array([corners_px[i] for i in ids], dtype=np.float64).reshape(len(ids), 4, 2)
    rays, valid = camera.unproject(uv)  # one call for all tags: the model's cost is per call
    keep = valid.all(axis=1)
    if not keep.any():
        return None
    ids = tuple(i for i, ok in zip(ids, keep) if ok)
    uv, rays = uv[keep], rays[keep]
    weights = None
    if motion_px:
        motion = np.concatenate([motion_px.get(i, np.zeros((4, 2))) for i in ids])
        weights = blur_weights(motion, blur_ref_px)
    return _Corners(ids, np.concatenate([obj[i] for i in ids]), uv.reshape(-1, 2), rays.reshape(-1, 3),
                    np.array([frames[i][:3, 3] for i in ids]), np.array([-frames[i][:3, 2] for i in ids]),
                    weights)


def _refined_prediction(camera: FisheyeCamera, corners: _Corners, prior: np.ndarray | None,
                        config: DetectConfig) -> tuple[np.ndarray, tuple[int, ...], str, np.ndarray] | None:
    """A recent prediction that every tag agrees with, refined on all of them, when its error
    ends below the corners' noise (``ambiguity_px``): no other candidate could then be chosen
    (any flip fits worse than that plus the noise, or is settled by this same prediction), so
    PnP is not run: (T, the tags, "predicted", their RMS errors). None otherwise."""
    if prior is None or not (_tag_rms(camera, prior[None], corners)[0] < config.inlier_px).all():
        return None
    T = refine_pose(camera, prior, corners.points_gripper, corners.uv_px, config.huber_px, config.refine_iterations,
                    corners.weights)
    tag_rms = _tag_rms(camera, T[None], corners)[0]
    err = float(np.sqrt(np.mean(tag_rms ** 2)))
    return (T, corners.ids, "predicted", tag_rms) if err < config.ambiguity_px else None


def _best_candidate(camera: FisheyeCamera, corners: _Corners, prior: np.ndarray | None,
                    prior_turn_rad: float | None, config: DetectConfig
                    ) -> tuple[np.ndarray, tuple[int, ...], str, np.ndarray] | None:
    """The pose most tags agree with among the candidates (the prior, PnP on all corners, and
    each tag's own PnP when neither explains every tag), refined, with its planar flips settled
    by the prior where it can: (T, the tags it rests on, ambiguity, their RMS errors)."""
    ids = corners.ids
    # Candidates: the prediction and PnP on all corners; each tag's own solutions as well when
    # neither explains every tag (one of them may be a wrong detection).
    candidates = [prior] if prior is not None else []
    candidates += pnp_on_rays(corners.rays_cam, corners.points_gripper)
    if len(ids) > 1 and not (candidates and
                             (_tag_rms(camera, np.stack(candidates), corners) < config.inlier_px).all(axis=1).any()):
        for tag_id in ids:
            tag = corners.subset((tag_id,))
            candidates += pnp_on_rays(tag.rays_cam, tag.points_gripper)
    if not candidates:
        return None

    # The candidates most tags agree with, refined on those tags.
    poses = np.stack(candidates)
    rms = _tag_rms(camera, poses, corners)
    inlier = rms < config.inlier_px
    n_in = inlier.sum(axis=1)
    if n_in.max() == 0:
        return None
    score = np.sum(np.minimum(rms, config.inlier_px) ** 2, axis=1)
    refined: list[tuple[np.ndarray, tuple[int, ...], float, np.ndarray]] = []
    for c in np.flatnonzero(n_in == n_in.max())[np.argsort(score[n_in == n_in.max()])]:
        inliers = tuple(i for i, ok in zip(ids, inlier[c]) if ok)
        if any(ins == inliers and _rotation_gap(poses[c], T) < np.radians(5.0) for T, ins, _, _ in refined):
            continue  # the same solution again
        sub = corners.subset(inliers)
        T = refine_pose(camera, poses[c], sub.points_gripper, sub.uv_px, config.huber_px, config.refine_iterations,
                        sub.weights)
        tag_rms = _tag_rms(camera, T[None], sub)[0]
        refined.append((T, inliers, float(np.sqrt(np.mean(tag_rms ** 2))), tag_rms))
        if len(refined) == 3:
            break
    refined.sort(key=lambda s: s[2])
    T, inliers, err, tag_rms = refined[0]
    flips = [s for s in refined[1:] if _rotation_gap(s[0], T) > np.radians(10.0)
             and s[2] < config.ambiguity_ratio * err + config.ambiguity_px]
    ambiguity = ""
    if flips:
        ambiguity = "unresolved"
        if prior is not None:
            ranked = sorted([refined[0], *flips], key=lambda s: _rotation_gap(s[0], prior))
            near, rival = (_rotation_gap(s[0], prior) for s in ranked[:2])
            # An older prior: the true pose lies within the turn of it, and a flip that can be
            # told from it despite the tag's own noise lies beyond twice that.
            if prior_turn_rad is None or (near <= prior_turn_rad and rival > 2 * prior_turn_rad):
                T, inliers, err, tag_rms = ranked[0]
                ambiguity = "resolved"
    return T, inliers, ambiguity, tag_rms
