"""The ``fvla-calibrate arms`` job: every robot episode of a folder (video + MCAP), the tagged
grippers observed, paired with the arms' recorded poses, each arm solved; arms.json written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fvla.calibrate.arms import ArmsConfig, calibrate_arm, pair_frames
from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper
from fvla.calibrate.layout import observe_tags
from fvla.collect.raw import read_frames_csv, scan_raw
from fvla.collect.reader import probe_video
from fvla.collect.recording import read_robot_recording
from fvla.errors import FvlaError
from fvla.files import write_text_atomic


def calibrate_arms(robot_dir: Path, out: Path, camera_path: Path | None = None,
                   gripper_paths: list[Path] | None = None, config: ArmsConfig = ArmsConfig(),
                   max_frames_per_episode: int = 300, log=lambda m: None) -> dict:
    robot_dir = Path(robot_dir)
    camera = load_camera(camera_path or robot_dir / "camera.json")
    paths = gripper_paths or sorted(robot_dir.glob("*.gripper.json"))
    if not paths:
        raise FvlaError(f"{robot_dir}: no *.gripper.json; give each arm's gripper with --gripper")
    grippers = {g.name: g for g in (load_gripper(p) for p in paths)}
    episodes = [v for v in scan_raw(robot_dir).videos if v.robot_log is not None]
    if not episodes:
        raise FvlaError(f"{robot_dir}: no robot episodes (a video with an .mcap beside it)")
    pairs: dict[str, list] = {}
    skipped: dict[str, str] = {}
    for video in episodes:
        try:
            recording = read_robot_recording(video.robot_log)
            arms = [a for a in recording.arms if len(recording.poses[a].t_ns)]
            missing = [a for a in arms if a not in grippers]
            if missing:
                raise FvlaError(f"arm(s) {', '.join(missing)} have no gripper.json of that name; "
                                "name each gripper after its arm")
            stamps = (read_frames_csv(video.frames_csv) if video.frames_csv is not None
                      else probe_video(video.video).pts_ns)
            sightings = observe_tags(video.video, camera, [grippers[a] for a in arms],
                                     max_frames_per_episode, log=log)
            for arm in arms:
                found = pair_frames(camera, grippers[arm], sightings, stamps, recording.poses[arm],
                                    video.episode, config)
                pairs.setdefault(arm, []).extend(found)
        except FvlaError as exc:
            skipped[video.episode] = str(exc)
            log(f"skip {video.episode}: {exc}")
    if not pairs:
        raise FvlaError(f"{robot_dir}: no episode gave usable frames ({'; '.join(skipped.values())})")
    results = {arm: calibrate_arm(camera, arm, p, config) for arm, p in sorted(pairs.items())}
    for r in results.values():
        for warning in r.warnings:
            log(f"warning: {warning}")
    arms_json = {arm: r.to_dict() for arm, r in results.items()}
    write_text_atomic(out, json.dumps(arms_json, indent=1) + "\n")
    report = {"arms": arms_json, "episodes": len(episodes), "skipped": skipped,
              "warnings": [w for r in results.values() for w in r.warnings]}
    write_text_atomic(Path(f"{Path(out).with_suffix('')}.report.json"), json.dumps(report, indent=1) + "\n")
    return {"out": str(out), "episodes": len(episodes), "skipped": len(skipped),
            **{f"{arm}_{k}": v for arm, r in arms_json.items()
               for k, v in r.items() if k in ("frames", "residual_mm", "tcp_reproj_px")}}


def arms_errors(estimate: dict, truth: dict) -> dict[str, dict[str, float]]:
    """Per arm, translation (mm) and rotation (deg) errors of both transforms."""
    from fvla.calibrate import se3

    out = {}
    for arm, t in truth.items():
        e = estimate[arm]
        row = {}
        for key in ("T_cam_base", "T_ee_gripper"):
            A, B = se3.matrix_from_pose7(np.array(e[key])), se3.matrix_from_pose7(np.array(t[key]))
            d = se3.invert(B) @ A
            row[f"{key}_mm"] = round(float(np.linalg.norm(A[:3, 3] - B[:3, 3])) * 1000, 3)
            row[f"{key}_deg"] = round(float(np.degrees(np.linalg.norm(se3.rotvec_from_rotation(d[:3, :3])))), 3)
        out[arm] = row
    return out
