"""The gripper's tag layout as built: every tag's ``T_gripper_tag`` from a video of the gripper
turned in front of the calibrated camera, by bundle adjustment in GTSAM.

The graph (in the style of GTSAM's SFM examples): one ``Pose3`` per frame, the camera in the
gripper frame, and one ``Point3`` per tag corner in the gripper frame; every detected corner is a
``BearingFactor3D`` from its frame's camera to its point, measured as the corner's ray through
the fisheye model (valid past 90°, unlike a projection factor with ``Cal3Fisheye``), with a
Huber-robust noise model. Bearings say nothing of scale, and the frame of the result is a
choice (the gauge): weak priors hold the corners near the nominal layout while the data moves
them; afterwards the scale is fixed by the known tag size, each tag's pose is fitted to its four
corners, and the whole layout is aligned to the nominal one (rigidly, least squares over all
corners), so that the result is expressed in the nominal gripper frame, whose TCP definition it
keeps. Tags are detected in the raw fisheye, then again in a rectified view around each one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import gtsam
import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper, tag_corners_tag
from fvla.calibrate.pnp import pose_from_rays
from fvla.errors import FvlaError


@dataclass(frozen=True)
class LayoutConfig:
    max_frames: int = 150  # frames (with two or more tags) used, evenly spread
    min_tags_per_frame: int = 2  # a frame with one tag says nothing about where tags sit
    corner_sigma_px: float = 0.3  # a corner's detection noise
    huber_k: float = 2.0  # in sigmas
    prior_sigma_m: float = 0.02  # how loosely the nominal layout holds the corners (the gauge)
    max_reproj_mrad: float = 20.0  # frames whose start (nominal layout) errs more are dropped:
    # a wrong detection; 20 mrad leaves room for tags glued ~6 mm off at 0.3 m


@dataclass(frozen=True)
class TagSighting:
    frame: int
    tag_id: int
    corners_px: np.ndarray  # (4, 2) fisheye pixels, pupil's order


@dataclass
class LayoutResult:
    gripper: Gripper  # the layout as built, in the nominal gripper frame
    corrections: dict[int, dict]  # tag id -> {"mm": ..., "deg": ..., "dx_mm": [...]}
    residual_px: dict[int, float]  # tag id -> RMS corner error
    frames_used: int
    sightings: dict[int, int]  # tag id -> frames it was used in
    warnings: list[str] = field(default_factory=list)


def _unit(v: np.ndarray) -> gtsam.Unit3:
    return gtsam.Unit3(gtsam.Point3(*v))


def _fit_tag(points_gripper: np.ndarray, tag_size_m: float) -> np.ndarray:
    """T_gripper_tag that best maps the tag's corner model onto four measured corners."""
    return _rigid(tag_corners_tag(tag_size_m), points_gripper)


def _rigid(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rigid T minimising |T a - b|² (Kabsch)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return se3.transform(R, cb - R @ ca)


def _check_connected(frames: dict[int, list[TagSighting]], ids: tuple[int, ...]) -> None:
    seen = {s.tag_id for sightings in frames.values() for s in sightings}
    if len(seen) < 2:
        raise FvlaError(f"only tag(s) {sorted(seen) or 'none'} of {list(ids)} were seen two at a time; "
                        "turn the gripper so that neighbouring faces show together")
    links = {i: set() for i in seen}
    for sightings in frames.values():
        tags = {s.tag_id for s in sightings}
        for i in tags:
            links[i] |= tags
    start = next(iter(seen))
    group, todo = {start}, [start]
    while todo:
        for j in links[todo.pop()] - group:
            group.add(j)
            todo.append(j)
    if group != seen:
        raise FvlaError(f"tags {sorted(group)} and {sorted(seen - group)} never appear in the same "
                        "frames, so nothing ties their positions together; turn the gripper so "
                        "that the faces between them show together")


def calibrate_layout(camera: FisheyeCamera, nominal: Gripper, sightings: list[TagSighting],
                     config: LayoutConfig = LayoutConfig()) -> LayoutResult:
    by_frame: dict[int, list[TagSighting]] = {}
    for s in sightings:
        if s.tag_id in nominal.tag_ids:
            by_frame.setdefault(s.frame, []).append(s)
    by_frame = {f: s for f, s in by_frame.items() if len(s) >= config.min_tags_per_frame}
    _check_connected(by_frame, nominal.tag_ids)
    frames = sorted(by_frame)
    if len(frames) > config.max_frames:
        frames = [frames[int(k)] for k in np.linspace(0, len(frames) - 1, config.max_frames)]
    nominal_corners = nominal.tag_corners_gripper()

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    f_px = float(camera.K[0, 0])
    bearing_noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(config.huber_k),
        gtsam.noiseModel.Isotropic.Sigma(2, config.corner_sigma_px / f_px))
    prior_noise = gtsam.noiseModel.Isotropic.Sigma(3, config.prior_sigma_m)
    L = lambda tag, c: gtsam.symbol("l", tag * 4 + c)  # noqa: E731
    used_tags: dict[int, int] = {}
    n_frames = 0
    for f in frames:
        rays = {s.tag_id: camera.unproject(s.corners_px)[0] for s in by_frame[f]}
        pts = np.concatenate([nominal_corners[i] for i in rays])
        T_cam_gripper = pose_from_rays(np.concatenate(list(rays.values())), pts)
        if T_cam_gripper is None:
            continue
        uv, _ = camera.project(pts @ T_cam_gripper[:3, :3].T + T_cam_gripper[:3, 3])
        measured = np.concatenate([s.corners_px for s in by_frame[f]])
        if np.sqrt(np.mean(np.sum((uv - measured) ** 2, axis=1))) > config.max_reproj_mrad * 1e-3 * f_px:
            continue  # a wrong detection or a layout far from nominal: the robust graph copes, a bad start not
        T_gripper_cam = se3.invert(T_cam_gripper)
        key = gtsam.symbol("c", f)
        values.insert(key, gtsam.Pose3(T_gripper_cam))
        for tag, r in rays.items():
            for c in range(4):
                graph.add(gtsam.BearingFactor3D(key, L(tag, c), _unit(r[c]), bearing_noise))
            used_tags[tag] = used_tags.get(tag, 0) + 1
        n_frames += 1
    if n_frames < 3:
        raise FvlaError(f"only {n_frames} frames show two or more tags in a consistent pose; record "
                        "the gripper turning slowly, close to the camera, with its faces in pairs")
    for tag in used_tags:
        for c in range(4):
            values.insert(L(tag, c), gtsam.Point3(*nominal_corners[tag][c]))
            graph.add(gtsam.PriorFactorPoint3(L(tag, c), gtsam.Point3(*nominal_corners[tag][c]), prior_noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()

    corners = {t: np.array([result.atPoint3(L(t, c)) for c in range(4)]) for t in used_tags}
    # the scale, from the known tag size; then the gauge, from the nominal layout
    edges = [np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).mean() for c in corners.values()]
    scale = nominal.tag_size_m / float(np.mean(edges))
    ids = sorted(corners)
    A = _rigid(np.concatenate([corners[t] * scale for t in ids]), np.concatenate([nominal_corners[t] for t in ids]))
    poses, corrections = [], {}
    for tag, T_nominal in zip(nominal.tag_ids, nominal.T_gripper_tag):
        if tag not in corners:
            poses.append(T_nominal)
            continue
        T = A @ _fit_tag(corners[tag] * scale, nominal.tag_size_m)
        poses.append(T)
        delta = se3.invert(T_nominal) @ T
        corrections[tag] = {"mm": round(float(np.linalg.norm(T[:3, 3] - T_nominal[:3, 3])) * 1000, 3),
                            "deg": round(math.degrees(float(np.linalg.norm(se3.rotvec_from_rotation(delta[:3, :3])))), 3),
                            "dx_mm": [round(float(v) * 1000, 3) for v in T[:3, 3] - T_nominal[:3, 3]]}
    built = replace(nominal, T_gripper_tag=tuple(poses))
    residual = _residuals(camera, built, by_frame, frames, result, scale, A)
    warnings = [f"tag {t} was never seen with another tag: it keeps its nominal pose"
                for t in nominal.tag_ids if t not in corners]
    return LayoutResult(built, corrections, residual, n_frames, used_tags, warnings)


def _residuals(camera: FisheyeCamera, built: Gripper, by_frame: dict, frames: list[int],
               result: gtsam.Values, scale: float, A: np.ndarray) -> dict[int, float]:
    """Per tag, the RMS corner error (px) of the final layout, with each frame's camera pose
    from the graph carried into the final frame (scaled, then aligned)."""
    corners = built.tag_corners_gripper()
    sq: dict[int, list[float]] = {}
    for f in frames:
        key = gtsam.symbol("c", f)
        if not result.exists(key):
            continue
        P = result.atPose3(key).matrix()  # T_gripper_cam in the graph's frame
        T_gripper_cam = A @ se3.transform(P[:3, :3], P[:3, 3] * scale)
        T_cam_gripper = se3.invert(T_gripper_cam)
        for s in by_frame[f]:
            uv, _ = camera.project(corners[s.tag_id] @ T_cam_gripper[:3, :3].T + T_cam_gripper[:3, 3])
            sq.setdefault(s.tag_id, []).extend(np.sum((uv - s.corners_px) ** 2, axis=1).tolist())
    return {t: round(float(np.sqrt(np.mean(v))), 4) for t, v in sorted(sq.items())}


def observe_tags(video, camera: FisheyeCamera, grippers: list[Gripper], max_candidates: int = 300,
                 log=lambda m: None) -> list[TagSighting]:
    """The grippers' tags in (evenly spaced frames of) a video: found in the fisheye image,
    then their corners again in a rectified view around each."""
    from fvla.collect.reader import FrameReader
    from fvla.render.renderer import Renderer
    from fvla.tracking.apriltag import TagDetector, detect_in_rectified_view

    family = grippers[0].tag_family
    coarse = TagDetector(family, quad_decimate=2.0 if max(camera.size) > 1500 else 1.0)
    fine = TagDetector(family)
    renderer = Renderer(camera)
    ids = {i for g in grippers for i in g.tag_ids}
    out: list[TagSighting] = []
    with FrameReader(video, "grey") as reader:
        camera.check_image_size(reader.width, reader.height, what=f"video {video}")
        step = max(1, math.ceil(reader.frame_count() / max_candidates))
        for frame in reader:
            if frame.index % step:
                continue
            for d in coarse.detect(frame.image):
                if d.tag_id not in ids or d.hamming:
                    continue
                rays = camera.unproject(d.corners_px)[0]
                better = detect_in_rectified_view(fine, frame.image, camera, rays, d.tag_id, renderer)
                out.append(TagSighting(frame.index, d.tag_id, (better or d).corners_px))
    names = ", ".join(repr(g.name) for g in grippers)
    log(f"{Path(video).name}: {len(out)} tag sightings of {names} in {len({s.frame for s in out})} frames")
    return out


def aligned_to(gripper: Gripper, reference: Gripper) -> Gripper:
    """``gripper`` moved rigidly onto ``reference`` (least squares over all tag corners): the
    gauge this module's results are given in, for comparing two layouts of one gripper."""
    ids = [i for i in gripper.tag_ids if i in reference.tag_ids]
    a, b = gripper.tag_corners_gripper(), reference.tag_corners_gripper()
    A = _rigid(np.concatenate([a[i] for i in ids]), np.concatenate([b[i] for i in ids]))
    return replace(gripper, T_gripper_tag=tuple(A @ T for T in gripper.T_gripper_tag))


def layout_errors(estimate: Gripper, truth: Gripper, nominal: Gripper) -> dict[int, tuple[float, float]]:
    """Per tag (mm, deg) between an estimate and the truth, both in the nominal-aligned gauge."""
    truth = aligned_to(truth, nominal)
    out = {}
    for i, Tt, Te in zip(truth.tag_ids, truth.T_gripper_tag, estimate.T_gripper_tag):
        d = se3.invert(Tt) @ Te
        out[i] = (float(np.linalg.norm(Te[:3, 3] - Tt[:3, 3])) * 1000,
                  math.degrees(float(np.linalg.norm(se3.rotvec_from_rotation(d[:3, :3])))))
    return out
