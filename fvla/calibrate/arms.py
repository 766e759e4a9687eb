"""Each arm's place in the camera: ``T_cam_base`` (the arm's base in the camera frame) and
``T_ee_gripper`` (the tagged gripper frame on the arm's reported end effector), from robot
episodes in which the camera sees the arm's gripper while the arm moves.

Per video frame the gripper's tags give ``T_cam_gripper``; the robot recording, interpolated at
the frame's capture time, gives ``T_base_ee``; and for all frames

    T_cam_gripper(t) = T_cam_base · T_base_ee(t) · T_ee_gripper,

the robot-world/hand-eye problem. OpenCV's ``calibrateRobotWorldHandEye`` (Shah's closed form)
gives the start; GTSAM then refines both transforms on the tag corners themselves, each frame a
factor whose error is its corners' reprojection (through the fisheye model, so past 90° too),
Huber-robust so that a bad detection cannot drag the result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
import json
from pathlib import Path

import cv2
import gtsam
import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.calibrate.pnp import pose_from_rays
from fvla.calibrate.layout import TagSighting
from fvla.collect.recording import PoseTrack
from fvla.errors import FvlaError
from fvla.files import read_json, write_text_atomic

Z_KEY, X_KEY = gtsam.symbol("z", 0), gtsam.symbol("x", 0)


@dataclass(frozen=True)
class ArmsConfig:
    corner_sigma_px: float = 0.5
    huber_k: float = 2.0  # in sigmas
    max_pose_gap_s: float = 0.1  # robot samples further apart than this are not interpolated
    max_reproj_px: float = 2.0  # frames whose tag pose explains its corners worse are dropped
    min_frames: int = 10
    min_rotation_deg: float = 20.0  # the end effector must turn at least this much overall


@dataclass
class ArmPair:
    """One frame: the gripper's corners seen, and the arm's end effector at that instant."""

    frame: str  # "episode:frame", for reports
    T_cam_gripper: np.ndarray  # from the tags alone
    T_base_ee: np.ndarray  # from the robot, interpolated at the frame's capture time
    points_gripper: np.ndarray  # (N, 3) corners of the tags seen
    corners_px: np.ndarray  # (N, 2)


@dataclass
class ArmCalibration:
    arm: str
    T_cam_base: np.ndarray
    T_ee_gripper: np.ndarray
    frames: int
    residual_mm: float  # median gripper position error, tags vs robot through the calibration
    residual_deg: float  # median
    tcp_reproj_px: float  # median distance in the image between the two TCP projections
    corner_rms_px: float
    closed_form: tuple[np.ndarray, np.ndarray]  # OpenCV's (T_cam_base, T_ee_gripper), the start
    std_mm: dict[str, float]  # 1-sigma translation uncertainty of each transform
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        pose = lambda T: [round(float(v), 9) for v in se3.pose7_from_matrix(T)]  # noqa: E731
        return {"T_cam_base": pose(self.T_cam_base), "T_ee_gripper": pose(self.T_ee_gripper),
                "closed_form": {"T_cam_base": pose(self.closed_form[0]), "T_ee_gripper": pose(self.closed_form[1])},
                "frames": self.frames, "residual_mm": round(self.residual_mm, 3),
                "residual_deg": round(self.residual_deg, 3), "tcp_reproj_px": round(self.tcp_reproj_px, 3),
                "corner_rms_px": round(self.corner_rms_px, 3),
                "std_mm": {k: round(v, 3) for k, v in self.std_mm.items()}}


def interpolate_pose(track: PoseTrack, t_ns: int, max_gap_s: float) -> np.ndarray | None:
    """The pose at ``t_ns`` between its two neighbouring samples (lerp and slerp), or None
    outside the recording or across a gap."""
    t = track.t_ns
    k = int(np.searchsorted(t, t_ns))
    if k == 0 or k >= len(t):
        return track.T_base_ee[k].copy() if k < len(t) and t[k] == t_ns else None
    t0, t1 = int(t[k - 1]), int(t[k])
    if (t1 - t0) / 1e9 > max_gap_s:
        return None
    s = (t_ns - t0) / (t1 - t0)
    A, B = track.T_base_ee[k - 1], track.T_base_ee[k]
    return se3.transform(se3.slerp(A[:3, :3], B[:3, :3], s), A[:3, 3] * (1 - s) + B[:3, 3] * s)


def pair_frames(camera: FisheyeCamera, gripper: Gripper, sightings: list[TagSighting],
                stamps_ns: np.ndarray, track: PoseTrack, episode: str,
                config: ArmsConfig = ArmsConfig()) -> list[ArmPair]:
    corners = gripper.tag_corners_gripper()
    by_frame: dict[int, list[TagSighting]] = {}
    for s in sightings:
        if s.tag_id in corners:
            by_frame.setdefault(s.frame, []).append(s)
    pairs = []
    for f, seen in sorted(by_frame.items()):
        T_base_ee = interpolate_pose(track, int(stamps_ns[f]), config.max_pose_gap_s)
        if T_base_ee is None:
            continue
        pts = np.concatenate([corners[s.tag_id] for s in seen])
        uv = np.concatenate([s.corners_px for s in seen])
        T = pose_from_rays(camera.unproject(uv)[0], pts)
        if T is None:
            continue
        back, _ = camera.project(pts @ T[:3, :3].T + T[:3, 3])
        if np.sqrt(np.mean(np.sum((back - uv) ** 2, axis=1))) > config.max_reproj_px:
            continue
        pairs.append(ArmPair(f"{episode}:{f}", T, T_base_ee, pts, uv))
    return pairs


def closed_form(pairs: list[ArmPair]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's robot-world/hand-eye (Shah): its "world" is our gripper (the tagged target),
    its "gripper" our base and its "base" our end effector, so that its equation
    ᶜT_w = ᶜT_g ᵍT_b ᵇT_w reads T_cam_gripper = T_cam_base T_base_ee T_ee_gripper."""
    R_w2c = [p.T_cam_gripper[:3, :3] for p in pairs]
    t_w2c = [p.T_cam_gripper[:3, 3].reshape(3, 1) for p in pairs]
    R_b2g = [p.T_base_ee[:3, :3] for p in pairs]
    t_b2g = [p.T_base_ee[:3, 3].reshape(3, 1) for p in pairs]
    R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
        R_w2c, t_w2c, R_b2g, t_b2g, method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    T_cam_base = se3.transform(R_g2c, t_g2c.ravel())
    T_gripper_ee = se3.transform(R_b2w, t_b2w.ravel())
    return T_cam_base, se3.invert(T_gripper_ee)


def _frame_factor(camera: FisheyeCamera, pair: ArmPair, noise) -> gtsam.CustomFactor:
    """Reprojection of one frame's corners through Z · B · X, Jacobians by central differences
    in each pose's tangent space (the frame's error is small: 2N numbers, 12 unknowns)."""
    B = pair.T_base_ee
    pts, uv = pair.points_gripper, pair.corners_px

    def residual(Z: np.ndarray, X: np.ndarray) -> np.ndarray:
        T = Z @ B @ X
        proj, _ = camera.project(pts @ T[:3, :3].T + T[:3, 3])
        return (proj - uv).ravel()

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        Zp, Xp = values.atPose3(Z_KEY), values.atPose3(X_KEY)
        r = residual(Zp.matrix(), Xp.matrix())
        if H is not None:
            for j, (pose, which) in enumerate(((Zp, 0), (Xp, 1))):
                J = np.zeros((len(r), 6))
                for d in range(6):
                    step = np.zeros(6)
                    step[d] = 1e-6
                    plus, minus = pose.retract(step).matrix(), pose.retract(-step).matrix()
                    a = (plus, Xp.matrix()) if which == 0 else (Zp.matrix(), plus)
                    b = (minus, Xp.matrix()) if which == 0 else (Zp.matrix(), minus)
                    J[:, d] = (residual(*a) - residual(*b)) / 2e-6
                H[j] = J
        return r

    return gtsam.CustomFactor(noise, [Z_KEY, X_KEY], error)


def calibrate_arm(camera: FisheyeCamera, arm: str, pairs: list[ArmPair],
                  config: ArmsConfig = ArmsConfig()) -> ArmCalibration:
    if len(pairs) < config.min_frames:
        raise FvlaError(f"arm {arm}: only {len(pairs)} frames show its gripper's tags while the robot "
                        f"recording has a pose (need {config.min_frames}); record the arm moving in view")
    turn = max(math.degrees(float(np.linalg.norm(se3.rotvec_from_rotation(
        p.T_base_ee[:3, :3].T @ q.T_base_ee[:3, :3])))) for p in pairs[:: max(1, len(pairs) // 40)]
        for q in pairs[:: max(1, len(pairs) // 40)])
    if turn < config.min_rotation_deg:
        raise FvlaError(f"arm {arm}: the end effector turns only {turn:.0f}° over the recording; the "
                        "offset to the gripper cannot be told apart from the base: move the wrist through "
                        f"at least {config.min_rotation_deg:.0f}° about two axes")
    Z0, X0 = closed_form(pairs)
    graph = gtsam.NonlinearFactorGraph()
    for pair in pairs:
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(config.huber_k),
            gtsam.noiseModel.Isotropic.Sigma(2 * len(pair.corners_px), config.corner_sigma_px))
        graph.add(_frame_factor(camera, pair, noise))
    values = gtsam.Values()
    values.insert(Z_KEY, gtsam.Pose3(Z0))
    values.insert(X_KEY, gtsam.Pose3(X0))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    Z, X = result.atPose3(Z_KEY).matrix(), result.atPose3(X_KEY).matrix()
    # How well the data pins the answer: 1-sigma of each transform's translation (tangent
    # order is rotation, then translation), scaled by the corners' actual scatter.
    try:
        marginals = gtsam.Marginals(graph, result)
        std_mm = {k: float(np.sqrt(np.max(np.diag(marginals.marginalCovariance(key))[3:]))) * 1000
                  for k, key in (("T_cam_base", Z_KEY), ("T_ee_gripper", X_KEY))}
    except RuntimeError:
        std_mm = {"T_cam_base": math.inf, "T_ee_gripper": math.inf}
    pos, rot, tcp, corner = [], [], [], []
    for p in pairs:
        T = Z @ p.T_base_ee @ X
        pos.append(np.linalg.norm(T[:3, 3] - p.T_cam_gripper[:3, 3]) * 1000)
        rot.append(math.degrees(float(np.linalg.norm(se3.rotvec_from_rotation(T[:3, :3].T @ p.T_cam_gripper[:3, :3])))))
        a, _ = camera.project(T[:3, 3][None])
        b, _ = camera.project(p.T_cam_gripper[:3, 3][None])
        tcp.append(float(np.linalg.norm(a - b)))
        proj, _ = camera.project(p.points_gripper @ T[:3, :3].T + T[:3, 3])
        corner.extend(np.sum((proj - p.corners_px) ** 2, axis=1).tolist())
    med = lambda v: float(np.median(v))  # noqa: E731 (a few bad detections must not hide the fit)
    corner_rms = float(np.sqrt(np.mean(corner)))
    scatter = corner_rms / config.corner_sigma_px
    std_mm = {k: v * scatter for k, v in std_mm.items()}
    warnings = [f"arm {arm}: {k} is pinned only to ±{v:.1f} mm (1 sigma) by these motions; "
                "turn the wrist about more axes" for k, v in std_mm.items() if v > 1.0]
    return ArmCalibration(arm, Z, X, len(pairs), med(pos), med(rot), med(tcp), corner_rms, (Z0, X0),
                          std_mm, warnings)


@dataclass(frozen=True)
class ArmMount:
    """One arm's entry of ``arms.json``: where its base sits in the camera and where the tagged
    gripper frame (the TCP) sits on its reported end effector."""

    arm: str
    T_cam_base: np.ndarray
    T_ee_gripper: np.ndarray


def save_arms(path: str | Path, mounts: dict[str, ArmMount]) -> None:
    """Write ``arms.json``: per arm ``T_cam_base`` and ``T_ee_gripper`` as ``x y z qx qy qz qw``."""
    data = {arm: {"T_cam_base": [round(float(v), 9) for v in se3.pose7_from_matrix(m.T_cam_base)],
                  "T_ee_gripper": [round(float(v), 9) for v in se3.pose7_from_matrix(m.T_ee_gripper)]}
            for arm, m in mounts.items()}
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")


def load_arms(path: str | Path) -> dict[str, ArmMount]:
    """Read ``arms.json`` (what ``fvla-calibrate arms`` writes); one-line errors."""
    path = Path(path)
    data = read_json(path, f"{path}: no such arms file; run fvla-calibrate arms first")
    if not isinstance(data, dict) or not data:
        raise FvlaError(f"{path}: expected an object of arms, each with T_cam_base and T_ee_gripper")
    mounts = {}
    for arm, entry in data.items():
        try:
            mounts[arm] = ArmMount(arm, se3.matrix_from_pose7(np.array(entry["T_cam_base"], dtype=float)),
                                   se3.matrix_from_pose7(np.array(entry["T_ee_gripper"], dtype=float)))
        except (KeyError, TypeError, ValueError) as exc:
            raise FvlaError(f"{path}: arm {arm!r} needs T_cam_base and T_ee_gripper as seven numbers "
                            f"x y z qx qy qz qw ({exc})") from None
    return mounts
