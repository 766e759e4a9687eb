"""The gripper's tag layout as built: bundle adjustment in GTSAM against synthetic truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fvla.calibrate import se3
from fvla.calibrate.cli import main
from fvla.calibrate.gripper import box_tag_layout, load_gripper
from fvla.calibrate.layout import TagSighting, calibrate_layout, layout_errors
from fvla.collect.synth import SynthConfig, misplaced_tags, scaled_camera, synth
from fvla.calibrate.camera import paper_camera
from fvla.errors import FvlaError


def sightings_of(camera, gripper, poses, noise_px, rng, visible=lambda pose, tag: True):
    out = []
    corners = gripper.tag_corners_gripper()
    for f, T in enumerate(poses):
        for tag, c in corners.items():
            p = c @ T[:3, :3].T + T[:3, 3]
            normal = T[:3, :3] @ -gripper.T_gripper_tag[gripper.tag_ids.index(tag)][:3, 2]
            if normal @ se3.normalize(p.mean(0)) < -0.2 and visible(f, tag):  # facing the lens
                uv, ok = camera.project(p)
                if ok.all():
                    out.append(TagSighting(f, tag, uv + rng.normal(0, noise_px, uv.shape)))
    return out


def turning_poses(n, rng):
    poses = []
    for k in range(n):
        to_lens = se3.normalize([rng.uniform(-1, 1), rng.uniform(0.1, 0.9), -rng.uniform(0.4, 1.0)])
        d = se3.normalize([rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), 1.0])
        R = se3.rotation_between(to_lens, -d) @ se3.rotation_from_rotvec(to_lens * rng.uniform(-0.6, 0.6))
        poses.append(se3.transform(R, d * 0.3))
    return poses


def test_layout_is_recovered_from_ideal_sightings_to_a_tenth_of_a_millimetre():
    rng = np.random.default_rng(0)
    camera = scaled_camera(paper_camera(), 0.5)
    nominal = box_tag_layout("g", 0, 0.03)
    truth = misplaced_tags(nominal, rng, 3.0, 2.0)
    sightings = sightings_of(camera, truth, turning_poses(120, rng), 0.1, rng)
    result = calibrate_layout(camera, nominal, sightings)
    errors = layout_errors(result.gripper, truth, nominal)
    before = layout_errors(nominal, truth, nominal)
    assert max(e[0] for e in before.values()) > 2.0  # the nominal layout is millimetres off
    assert max(e[0] for e in errors.values()) < 0.1 and max(e[1] for e in errors.values()) < 0.15
    assert max(result.residual_px.values()) < 0.2 and set(result.corrections) == set(nominal.tag_ids)
    assert result.gripper.jaw == nominal.jaw and result.gripper.tag_ids == nominal.tag_ids


def test_tags_never_seen_together_are_refused():
    rng = np.random.default_rng(1)
    camera = scaled_camera(paper_camera(), 0.5)
    nominal = box_tag_layout("g", 0, 0.03)
    # frames show either the back pair (0, 1) or the top pair (2, 3), never a mix
    sightings = sightings_of(camera, nominal, turning_poses(80, rng), 0.1, rng,
                             visible=lambda f, tag: tag in ((0, 1) if f % 2 else (2, 3)))
    with pytest.raises(FvlaError, match="never appear in the same frames"):
        calibrate_layout(camera, nominal, sightings)
    with pytest.raises(FvlaError, match="two at a time"):
        calibrate_layout(camera, nominal, [s for s in sightings if s.tag_id == 0])


def test_cli_recovers_a_rendered_grippers_misplaced_tags(tmp_path, capsys):
    synth(tmp_path / "s", SynthConfig(episodes=0, robot_episodes=0, calibration_frames=0, scale=0.5,
                                      gripper_calibration_frames=150), log=lambda m: None)
    folder = tmp_path / "s" / "calibration" / "gripper"
    out = tmp_path / "left.gripper.json"
    assert main(["gripper", str(folder / "calib.mp4"), "--camera", str(folder / "camera.json"),
                 "--gripper", str(folder / "left.gripper.json"), "--out", str(out)]) == 0
    nominal, truth = load_gripper(folder / "left.gripper.json"), load_gripper(folder / "truth" / "left.gripper.json")
    errors = layout_errors(load_gripper(out), truth, nominal)
    # half-size images (tags ~25 px); the benchmark's full-size recording does better
    assert max(e[0] for e in errors.values()) < 0.3 and max(e[1] for e in errors.values()) < 0.3
    report = json.loads((tmp_path / "left.gripper.report.json").read_text())
    assert set(report["corrections"]) == {str(i) for i in nominal.tag_ids}
    assert (tmp_path / "left.gripper.report.png").exists()
    # a camera that does not match the video
    other = scaled_camera(paper_camera(), 0.25)
    other.save(tmp_path / "other.json")
    assert main(["gripper", str(folder / "calib.mp4"), "--camera", str(tmp_path / "other.json"),
                 "--gripper", str(folder / "left.gripper.json"), "--out", str(tmp_path / "x.json")]) == 2
    assert "calibrated at 486x486" in capsys.readouterr().err and not (tmp_path / "x.json").exists()
