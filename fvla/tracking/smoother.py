"""The gripper's track over a whole episode: one GTSAM factor graph per gripper and segment.

The graph, in the style of GTSAM's SFM examples:

- per frame time stamp k a ``Pose3`` ``X(k)``, the camera in the gripper frame (``T_gripper_cam``),
  and its body velocity ``V(k)`` (a 6-vector, rotation first, as GTSAM orders Pose3's tangent);
- per tag corner a ``Point3`` ``L(c)``, its place in the gripper frame from ``gripper.json``, held
  there by a tight prior;
- per detected corner a ``BearingFactor3D`` from ``X(k)`` to ``L(c)``, measured as the corner's
  ray through the fisheye model (valid past 90°; a projection factor with ``Cal3Fisheye`` is
  not), its noise the corner's pixel covariance (grown with the tag's image motion, more along
  it than across: blur smears edges along the motion) carried into the ray's tangent plane by
  the fisheye model's Jacobian there, Cauchy-robust so that a wrong detection cannot drag the
  track (its pull fades as it grows);
- between consecutive stamps a ``WnoaMotionFactorPose3``: white noise on acceleration, whose
  covariance follows from the time step (dropped frames and uneven stamps need nothing else).

The camera-in-gripper pose is the variable because the bearing factor measures a point's
direction in the pose's own frame: here the camera's. Frames without detections inside a gap of
at most ``max_gap_s`` keep their variables and come out interpolated; longer gaps split the
episode into segments, each its own graph. Marginal covariances give every frame a position and
rotation sigma; a frame whose sigma exceeds the bounds is not trusted (``lost`` in track.csv).
The batch solve over the whole episode is the default; ``track_gripper_fixed_lag`` runs the same
graph causally through GTSAM's incremental fixed-lag smoother, for live use.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera, project_jacobian
from fvla.calibrate.gripper import Gripper

X = gtsam.symbol_shorthand.X
V = gtsam.symbol_shorthand.V
L = gtsam.symbol_shorthand.L


ROBUST_LOSSES = {"cauchy": gtsam.noiseModel.mEstimator.Cauchy, "huber": gtsam.noiseModel.mEstimator.Huber}


@dataclass(frozen=True)
class SmoothConfig:
    corner_sigma_px: float = 0.25  # a still corner's detection noise ...
    motion_ref_px: float = 3.5  # ... grown along the motion by sqrt(1 + (m / this)²) for a tag
    # that moves m px a frame: motion blur smears its edges along it (0: off; for a short
    # exposure, raise it) ...
    across_motion_ref_px: float = 5.0  # ... and across it by sqrt(1 + (m / this)²), less (equal
    # to motion_ref_px: the same both ways)
    robust_loss: str = "cauchy"  # "cauchy" (a wrong detection's pull fades) or "huber" (bounded)
    robust_k: float = 2.0  # the loss's knee, in sigmas
    q_rot: float = 20.0  # white-noise power of angular acceleration, rad²/s³
    q_trans: float = 2.0  # ... and of linear acceleration (of the camera seen from the gripper), m²/s³
    max_gap_s: float = 0.5  # gaps up to this long are interpolated; longer ones split the track
    max_sigma_mm: float = 5.0  # frames whose position sigma exceeds this are not trusted
    max_sigma_deg: float = 3.0  # ... nor those whose rotation sigma exceeds this
    iterations: int = 30
    mode: str = "batch"  # "batch": the whole episode at once; "fixed_lag": causal, for live use
    lag_s: float = 1.0  # the fixed-lag smoother's window

    def __post_init__(self) -> None:
        if self.motion_ref_px < 0 or self.across_motion_ref_px < 0:
            raise ValueError("motion_ref_px and across_motion_ref_px must be >= 0 "
                             "(0: corner noise independent of motion)")
        if min(self.corner_sigma_px, self.robust_k, self.q_rot, self.q_trans) <= 0:
            raise ValueError("corner_sigma_px, robust_k, q_rot and q_trans must be positive")
        if self.robust_loss not in ROBUST_LOSSES:
            raise ValueError(f"robust_loss must be one of {', '.join(ROBUST_LOSSES)}, not {self.robust_loss!r}")
        if self.mode not in ("batch", "fixed_lag") or self.lag_s <= 0:
            raise ValueError(f"mode must be batch or fixed_lag (not {self.mode!r}) and lag_s positive")
        if self.max_gap_s < 0 or min(self.max_sigma_mm, self.max_sigma_deg) <= 0:
            raise ValueError("max_gap_s must be >= 0 and the sigma bounds positive")

    @property
    def q_psd(self) -> np.ndarray:
        """The motion prior's white-noise power, in GTSAM's Pose3 tangent order (rotation first)."""
        return np.array([self.q_rot] * 3 + [self.q_trans] * 3)


@dataclass(frozen=True, eq=False)
class FrameCorners:
    """One frame's detected corners of one gripper: ``rays_cam[k]`` sees corner ``index[k]``
    (tag ``tag_id`` of the gripper's layout, corner ``k % 4``), ``uv_px[k]`` where it was seen."""

    frame: int
    tag_ids: tuple[int, ...]
    uv_px: np.ndarray  # (4n, 2)
    rays_cam: np.ndarray  # (4n, 3)


@dataclass(frozen=True, eq=False)
class SmoothedFrame:
    frame: int
    status: str  # "measured", "interpolated" or "lost"
    T_cam_gripper: np.ndarray | None
    pos_sigma_mm: float
    rot_sigma_deg: float
    trusted: bool
    n_tags: int
    reproj_px: float | None  # RMS of this frame's corners under the smoothed pose


@dataclass
class SmoothResult:
    frames: list[SmoothedFrame]
    segments: int
    seconds: float
    failures: list[str] = field(default_factory=list)  # segments GTSAM could not solve (left lost)


def segments_of(observed: list[int], stamps_ns: np.ndarray, max_gap_s: float) -> list[tuple[int, int]]:
    """(first, last) frame of each run of observed frames whose gaps are at most ``max_gap_s``."""
    out: list[tuple[int, int]] = []
    for k in observed:
        if out and (stamps_ns[k] - stamps_ns[out[-1][1]]) * 1e-9 <= max_gap_s:
            out[-1] = (out[-1][0], k)
        else:
            out.append((k, k))
    return out


def _initial_poses(first: int, last: int, stamps_ns: np.ndarray,
                   seeds: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """T_cam_gripper per frame of a segment: the per-frame poses where there are any, and
    between them interpolated in time (lerp and slerp)."""
    known = sorted(k for k in seeds if first <= k <= last)
    out = {}
    for k in range(first, last + 1):
        if k in seeds:
            out[k] = seeds[k]
            continue
        before = max((j for j in known if j < k), default=None)
        after = min((j for j in known if j > k), default=None)
        if before is None or after is None:
            out[k] = seeds[before if after is None else after]
            continue
        s = (stamps_ns[k] - stamps_ns[before]) / max(stamps_ns[after] - stamps_ns[before], 1)
        A, B = seeds[before], seeds[after]
        out[k] = se3.transform(se3.slerp(A[:3, :3], B[:3, :3], float(s)), (1 - s) * A[:3, 3] + s * B[:3, 3])
    return out


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3])


def _corner_keys(gripper: Gripper) -> tuple[dict[int, int], list[tuple[int, np.ndarray]]]:
    """Each tag's first corner index, and (key, point in the gripper frame) of every corner."""
    index = {tag_id: 4 * k for k, tag_id in enumerate(gripper.tag_ids)}
    corners = gripper.tag_corners_gripper()
    return index, [(L(index[tag_id] + j), c[j]) for tag_id, c in corners.items() for j in range(4)]


def _start_segment(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                   landmarks: list[tuple[int, np.ndarray]], k: int, T_cam_gripper: np.ndarray) -> None:
    """The corners, held at their layout, and frame k's state, its velocity weakly held at zero
    (which keeps a one-frame segment well posed)."""
    for key, c in landmarks:
        graph.add(gtsam.PriorFactorPoint3(key, c, gtsam.noiseModel.Isotropic.Sigma(3, 1e-7)))
        values.insert(key, c)
    values.insert(X(k), _pose3(se3.invert(T_cam_gripper)))
    values.insert(V(k), np.zeros(6))
    graph.add(gtsam.PriorFactorVector(V(k), np.zeros(6), gtsam.noiseModel.Isotropic.Sigma(6, 10.0)))


def _motion(k: int, t_prev_s: float, t_s: float, config: SmoothConfig) -> gtsam.WnoaMotionFactorPose3:
    """The motion prior from frame k - 1 to frame k."""
    return gtsam.WnoaMotionFactorPose3(gtsam.StateData(X(k - 1), V(k - 1), t_prev_s),
                                       gtsam.StateData(X(k), V(k), t_s), config.q_psd)


def _lost(k: int) -> SmoothedFrame:
    return SmoothedFrame(k, "lost", None, math.inf, math.inf, False, 0, None)


def _solved(camera: FisheyeCamera, k: int, T_gripper_cam: np.ndarray, cov: np.ndarray, c: FrameCorners | None,
            points: dict[int, np.ndarray], config: SmoothConfig) -> SmoothedFrame:
    """A frame's result from its solved camera-in-gripper pose and that pose's covariance."""
    T_cg = se3.invert(T_gripper_cam)
    pos_mm, rot_deg = _sigmas(cov, T_cg)
    trusted = pos_mm <= config.max_sigma_mm and rot_deg <= config.max_sigma_deg
    if c is None:
        return SmoothedFrame(k, "interpolated", T_cg, pos_mm, rot_deg, trusted, 0, None)
    return SmoothedFrame(k, "measured", T_cg, pos_mm, rot_deg, trusted, len(c.tag_ids), _reproj_px(camera, T_cg, c, points))


def smooth_gripper(camera: FisheyeCamera, gripper: Gripper, stamps_ns: np.ndarray,
                   corners: dict[int, FrameCorners], seeds: dict[int, np.ndarray],
                   config: SmoothConfig = SmoothConfig()) -> SmoothResult:
    """The smoothed track of one gripper over an episode's frames. ``corners``: the frames
    with detections; ``seeds``: per-frame poses (T_cam_gripper) to start from, at least one per
    segment (frames with corners but no seed start from their neighbours)."""
    started = time.perf_counter()
    frames = [_lost(k) for k in range(len(stamps_ns))]
    points = gripper.tag_corners_gripper()
    index, landmarks = _corner_keys(gripper)
    t_s = (stamps_ns - stamps_ns[0]) * 1e-9
    used_spans, failures = 0, []
    for first, last in segments_of(sorted(corners), stamps_ns, config.max_gap_s):
        if not any(first <= k <= last for k in seeds):
            continue  # nothing to start from: a segment of rejected detections only
        init = _initial_poses(first, last, stamps_ns, seeds)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        _start_segment(graph, values, landmarks, first, init[first])
        for k in range(first, last + 1):
            if k > first:
                values.insert(X(k), _pose3(se3.invert(init[k])))
                values.insert(V(k), np.zeros(6))
                graph.add(_motion(k, t_s[k - 1], t_s[k], config))
            if k in corners:
                _add_bearings(graph, camera, corners, k, index, config, X(k), causal=False)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(config.iterations)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
            marginals = gtsam.Marginals(graph, result)
        except RuntimeError as exc:  # a degenerate segment (GTSAM's indeterminant system): lost
            failures.append(f"frames {first}-{last}: {_gtsam_error(exc)}")
            continue
        used_spans += 1
        for k in range(first, last + 1):
            frames[k] = _solved(camera, k, result.atPose3(X(k)).matrix(), marginals.marginalCovariance(X(k)),
                                corners.get(k), points, config)
    return SmoothResult(frames, used_spans, time.perf_counter() - started, failures)


def track_gripper_fixed_lag(camera: FisheyeCamera, gripper: Gripper, stamps_ns: np.ndarray,
                            corners: dict[int, FrameCorners], seeds: dict[int, np.ndarray],
                            config: SmoothConfig = SmoothConfig()) -> SmoothResult:
    """The same graph, causally, through GTSAM's incremental fixed-lag smoother (for live use):
    each frame's pose is the estimate once that frame is the newest, from it and the frames
    before. A frame without detections up to ``max_gap_s`` after the last one is predicted by
    the motion model (status ``interpolated``); after that the track is lost and a new segment
    starts at the next frame with detections and a per-frame pose."""
    started = time.perf_counter()
    points = gripper.tag_corners_gripper()
    index, landmarks = _corner_keys(gripper)
    t_s = (stamps_ns - stamps_ns[0]) * 1e-9
    frames: list[SmoothedFrame] = []
    smoother, last_seen, segments, failures = None, None, 0, []
    for k in range(len(stamps_ns)):
        if smoother is not None and k not in corners and t_s[k] - t_s[last_seen] > config.max_gap_s:
            smoother = None  # gone too long: the track is lost until a new start
        if smoother is None and (k not in seeds or k not in corners):
            frames.append(_lost(k))
            continue
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        new_segment = smoother is None
        if new_segment:
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(1e-3)  # relinearize what moved, at every update
            params.relinearizeSkip = 1
            smoother, segments = gtsam.IncrementalFixedLagSmoother(config.lag_s, params), segments + 1
            _start_segment(graph, values, landmarks, k, seeds[k])
        else:
            estimate = smoother.calculateEstimate()
            v = estimate.atVector(V(k - 1))
            values.insert(X(k), estimate.atPose3(X(k - 1)).compose(gtsam.Pose3.Expmap(v * (t_s[k] - t_s[k - 1]))))
            values.insert(V(k), v)
            graph.add(_motion(k, t_s[k - 1], t_s[k], config))
        if k in corners:
            _add_bearings(graph, camera, corners, k, index, config, X(k), causal=True)
            last_seen = k
        stamps = {X(k): t_s[k], V(k): t_s[k], **{key: t_s[k] for key, _ in landmarks}}
        try:
            smoother.update(graph, values, stamps)
            for _ in range(3 if new_segment else 0):  # iSAM2 takes one step a call: let a new start settle
                smoother.update()
            frames.append(_solved(camera, k, smoother.calculateEstimate().atPose3(X(k)).matrix(),
                                  smoother.marginalCovariance(X(k)), corners.get(k), points, config))
        except RuntimeError as exc:  # GTSAM's indeterminant system: lose the track, start again
            failures.append(f"frame {k}: {_gtsam_error(exc)}")
            smoother = None
            frames.append(_lost(k))
    return SmoothResult(frames, segments, time.perf_counter() - started, failures)


def _gtsam_error(exc: Exception) -> str:
    return " ".join(str(exc).split())[:160] or type(exc).__name__


def tag_motion_px(corners: dict[int, FrameCorners], k: int, tag_id: int, causal: bool) -> np.ndarray:
    """How a tag's centre moves in the image per frame about frame k, (2,) px: the shorter of its
    steps from the frame before and (unless ``causal``) to the frame after, where the tag was
    seen too; zero where it was seen in neither. Blur's yardstick: a blurred tag moves both
    ways, while a tag misread in a neighbouring frame jumps in one step only, and must not cost
    this frame's good corners their weight."""
    def centre(j: int) -> np.ndarray | None:
        c = corners.get(j)
        if c is None or tag_id not in c.tag_ids:
            return None
        i = c.tag_ids.index(tag_id)
        return c.uv_px[4 * i: 4 * i + 4].mean(axis=0)

    here = centre(k)
    steps = [here - before for before in (centre(k - 1),) if before is not None]
    if not causal:
        steps += [after - here for after in (centre(k + 1),) if after is not None]
    return min(steps, key=np.linalg.norm) if steps else np.zeros(2)


def corner_covariance_px(motion_px: np.ndarray, config: SmoothConfig) -> np.ndarray:
    """(2, 2) a corner's detection noise in pixels, for a tag that moves ``motion_px`` a frame:
    ``corner_sigma_px`` when still, grown along the motion (``motion_ref_px``) and, less,
    across it (``across_motion_ref_px``)."""
    m = float(np.linalg.norm(motion_px))
    if config.motion_ref_px <= 0 or m == 0.0:
        return config.corner_sigma_px ** 2 * np.eye(2)
    d = motion_px / m
    along = 1.0 + (m / config.motion_ref_px) ** 2
    across = 1.0 + (m / config.across_motion_ref_px) ** 2 if config.across_motion_ref_px > 0 else 1.0
    return config.corner_sigma_px ** 2 * (across * np.eye(2) + (along - across) * np.outer(d, d))


def _add_bearings(graph: gtsam.NonlinearFactorGraph, camera: FisheyeCamera, corners: dict[int, FrameCorners],
                  k: int, index: dict[int, int], config: SmoothConfig, pose_key: int, causal: bool) -> None:
    """A bearing factor per corner of frame k, its noise the corner's pixel covariance carried
    into the tangent plane of its measured ray (the bearing's error lives there)."""
    c = corners[k]
    _, J_px = project_jacobian(camera.K, camera.D, c.rays_cam)  # (4n, 2, 3) pixels per unit of ray
    loss = ROBUST_LOSSES[config.robust_loss].Create(config.robust_k)
    for i, tag_id in enumerate(c.tag_ids):
        cov_px = corner_covariance_px(tag_motion_px(corners, k, tag_id, causal), config)
        for j in range(4):
            m = 4 * i + j
            bearing = gtsam.Unit3(c.rays_cam[m])
            to_tangent = np.linalg.inv(J_px[m] @ bearing.basis())  # pixels to the bearing's 2 coordinates
            noise = gtsam.noiseModel.Robust.Create(
                loss, gtsam.noiseModel.Gaussian.Covariance(to_tangent @ cov_px @ to_tangent.T))
            graph.add(gtsam.BearingFactor3D(pose_key, L(index[tag_id] + j), bearing, noise))


def _sigmas(cov: np.ndarray, T_cam_gripper: np.ndarray) -> tuple[float, float]:
    """(position sigma in mm, rotation sigma in degrees) of the TCP in the camera frame, from the
    marginal covariance of ``T_gripper_cam`` (GTSAM's tangent: rotation, then translation, in
    the camera's own frame). Inverting the pose turns that perturbation into a left one of
    ``T_cam_gripper``, under which the TCP at p moves by v - p x ω."""
    p = T_cam_gripper[:3, 3]
    J = np.hstack((-se3.skew(p), np.eye(3)))
    cov_p = J @ cov @ J.T
    return (float(np.sqrt(max(np.trace(cov_p), 0.0))) * 1000,
            math.degrees(float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0)))))


def _reproj_px(camera: FisheyeCamera, T_cam_gripper: np.ndarray, c: FrameCorners,
               points: dict[int, np.ndarray]) -> float:
    p = np.concatenate([points[i] for i in c.tag_ids]) @ T_cam_gripper[:3, :3].T + T_cam_gripper[:3, 3]
    uv, _ = camera.project(p)
    return float(np.sqrt(np.mean(np.sum((uv - c.uv_px) ** 2, axis=1))))
