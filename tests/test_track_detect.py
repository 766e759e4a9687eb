"""The detect stage on rendered frames with ground truth: a gripper past 90° off the axis, one
that leaves the field and comes back (and the reason recorded for every frame), and the
``fvla-track detect`` command on a small synthetic session (files, accuracy, re-runs,
unowned tags, bad input)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import small_camera
from fvla.calibrate import se3
from fvla.calibrate.gripper import box_tag_layout
from fvla.calibrate.tags import tag_cells
from fvla.collect.actors import HandheldGripper
from fvla.collect.synth import SynthConfig, synth
from fvla.collect.world import World
from fvla.errors import FvlaError
from fvla.trackfile import read_track, row_pose
from fvla.tracking.apriltag import TagDetector, ViewDetector
from fvla.tracking.cli import main
from fvla.tracking.config import DetectConfig
from fvla.tracking.detect import detect, track_frames
from fvla.tracking.detections import read_coverage, read_tags
from fvla.tracking.tracker import GripperTracker
from fvla.tracking.views import facing_tags

LEFT = box_tag_layout("left", 0)


def test_the_quad_threshold_reaches_pupils_detector_and_drops_only_faint_outlines():
    """``min_white_black_diff`` has no pupil-apriltags argument and is set on its C struct: a
    tag printed 10 grey levels deep is found at the library's 5 and not at 15, while a printed
    one under sensor noise is found at both with the same corners."""
    cells = np.kron(tag_cells("tag36h11", 3), np.ones((14, 14)))
    faint = np.pad(120 + 10 * cells, 30, constant_values=130).astype(np.uint8)
    rng = np.random.default_rng(0)
    printed = np.pad(30 + 190 * cells, 30, constant_values=220) + rng.normal(0, 3, (200, 200))
    printed = np.clip(printed, 0, 255).astype(np.uint8)
    library, ours = TagDetector(min_white_black_diff=5), TagDetector(min_white_black_diff=DetectConfig().min_white_black_diff)
    assert [d.tag_id for d in library.detect(faint)] == [3] and ours.detect(faint) == []
    a, b = library.detect(printed), ours.detect(printed)
    assert [d.tag_id for d in a] == [d.tag_id for d in b] == [3]
    assert np.abs(a[0].corners_px - b[0].corners_px).max() < 0.05
    with pytest.raises(FvlaError, match="min_white_black_diff"):
        TagDetector(min_white_black_diff=300)



def test_a_view_whose_tags_decimation_loses_is_searched_again_at_full_resolution(monkeypatch):
    """A tag 2 px a module is lost at quad_decimate 4; the view detector then finds it at full
    resolution, both where it finds nothing else and where it is one of the tags the gripper
    showed in the last frame (``expected``). Where the decimated pass finds what is looked for
    and expected, there is no second pass."""
    def printed(tag_id: int, module_px: int) -> np.ndarray:
        cells = np.kron(tag_cells("tag36h11", tag_id), np.ones((module_px, module_px)))
        return np.pad(30 + 190 * cells, 3 * module_px, constant_values=220).astype(np.uint8)

    small, large = printed(5, 2), printed(6, 8)
    both = np.full((large.shape[0], large.shape[1] + small.shape[1] + 20), 220, np.uint8)
    both[:, :large.shape[1]] = large
    both[:small.shape[0], -small.shape[1]:] = small
    detector = ViewDetector("tag36h11", 4.0, min_white_black_diff=15)
    assert detector.fast.detect(small) == [] and [d.tag_id for d in detector.full.detect(small)] == [5]
    assert [d.tag_id for d in detector.fast.detect(both)] == [6]
    assert [d.tag_id for d in detector.detect(small, wanted=[5])] == [5]
    assert sorted(d.tag_id for d in detector.detect(both, wanted=[5, 6], expected=[5, 6])) == [5, 6]
    assert detector.passes == {"fast": 2, "full": 2}
    monkeypatch.setattr(detector.full, "detect", lambda gray: pytest.fail("a second pass"))
    assert [d.tag_id for d in detector.detect(large, wanted=[6])] == [6]
    assert [d.tag_id for d in detector.detect(both, wanted=[5, 6], expected=[6])] == [6]
    undecimated = ViewDetector("tag36h11", 1.0)
    assert undecimated.full is undecimated.fast  # one pass
    with pytest.raises(ValueError, match="view_quad_decimate"):
        DetectConfig(view_quad_decimate=1.25)


def test_a_detector_laid_out_otherwise_is_refused_before_anything_is_written(monkeypatch):
    """The C struct is written through a ctypes view of apriltag.h: a library whose struct had
    one more field in front would be corrupted, so the view is checked against what was set."""
    import ctypes

    from fvla.tracking import apriltag

    class Shifted(ctypes.Structure):
        _fields_ = [("extra", ctypes.c_int), *apriltag._DetectorStruct._fields_]

    monkeypatch.setattr(apriltag, "_DetectorStruct", Shifted)
    with pytest.raises(FvlaError, match="lays out its detector unlike"):
        TagDetector(threads=1, quad_decimate=2.0)


def pose_at(theta_deg: float, phi_deg: float, distance_m: float) -> np.ndarray:
    """T_cam_gripper at a direction, its back turned toward the lens."""
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    position = distance_m * np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])
    R = se3.rotation_between([0.0, 0.0, -1.0], se3.normalize(-position))
    return se3.transform(R @ se3.rotation_from_rotvec(np.radians([25.0, 0.0, 15.0])), position)


def rendered(world: World, actor: HandheldGripper, T: np.ndarray) -> np.ndarray:
    shapes, _ = actor.shapes(T, 0.05)
    return world.render([shapes])[..., 1]


def errors(T_est, T_true):
    d = T_true[:3, :3].T @ T_est[:3, :3]
    return (np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1000,
            np.degrees(np.linalg.norm(se3.rotvec_from_rotation(d))))


@pytest.fixture(scope="module")
def scene():
    cam = small_camera()
    return cam, World(cam, [], supersample=2), HandheldGripper(LEFT)


def test_a_gripper_past_90_degrees_off_the_axis_is_found_and_posed(scene):
    cam, world, actor = scene
    for theta in (30.0, 98.0, 104.0):
        T = pose_at(theta, 200.0, 0.25)
        assert facing_tags(LEFT, T, cam)
        tracker = GripperTracker(cam, [LEFT], DetectConfig())
        result = tracker.process(0, rendered(world, actor, T))[0]
        assert result.reason == "measured", (theta, result.reason)
        mm, deg = errors(result.fit.T_cam_gripper, T)
        assert mm < 4.0 and deg < 1.5, (theta, mm, deg)
        assert {s.view for s in result.tags} == {"track:left"}  # corners from the rectified view


def test_leaving_the_field_and_coming_back(scene):
    """Out past the rim and back: 'not_in_view' while it is gone, found again on return."""
    cam, world, actor = scene
    thetas = np.concatenate((np.linspace(60, 135, 26), np.linspace(135, 60, 26)))
    tracker = GripperTracker(cam, [LEFT], DetectConfig())
    dt = 33_333_333
    reasons, visible = [], []
    for k, theta in enumerate(thetas):
        T = pose_at(theta, 10.0, 0.3)
        visible.append(bool(facing_tags(LEFT, T, cam)) and theta < 104)
        result = tracker.process(k * dt, rendered(world, actor, T))[0]
        reasons.append(result.reason)
        if result.fit is not None:
            assert errors(result.fit.T_cam_gripper, T)[0] < 8.0
    reasons, visible = np.array(reasons), np.array(visible)
    assert (reasons[visible] == "measured").mean() > 0.9
    gone = thetas > 115
    assert gone.any() and np.isin(reasons[gone], ["not_in_view", "nothing_found"]).all()
    assert (reasons[gone] == "not_in_view").mean() > 0.8  # once its predicted pose has left
    back = np.flatnonzero(visible & (np.arange(len(thetas)) > len(thetas) // 2))
    assert (reasons[back[2:]] == "measured").all()  # found again within a couple of frames


def test_frames_the_decoder_could_not_deliver_are_marked(scene):
    cam, world, actor = scene
    image = rendered(world, actor, pose_at(20.0, 0.0, 0.3))

    def frames():
        yield 0, 0, image
        yield 2, 66_000_000, image  # frame 1 never came
        raise FvlaError("decoding failed after frame 2: invalid data")

    stamps = np.arange(5) * 33_000_000
    results, _, error = track_frames(frames(), stamps, cam, [LEFT], DetectConfig())
    assert [r[0].reason for r in results] == ["measured", "decode_failed", "measured", "decode_failed",
                                             "decode_failed"]
    assert "decoding failed" in error


# -- the command on a synthetic session ----------------------------------------------------------

@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("track")
    synth(root / "s", SynthConfig(episodes=2, seconds=2.5, hands=2, scale=0.5, seed=11, calibration_frames=0,
                                  robot_episodes=0, leave_field_prob=0.0), log=lambda m: None)
    return root


def test_detect_writes_accurate_tracks_and_explains_every_frame(session, capsys):
    raw = session / "s" / "handheld"
    work = session / "work"
    args = ["detect", str(raw), "--camera", str(raw / "camera.json"), "--gripper", str(raw / "left.gripper.json"),
            "--gripper", str(raw / "right.gripper.json"), "--out", str(work)]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1].split(": ", 1)[1])
    assert summary["done"] == 2 and summary["failed"] == 0
    errs, posed, visible_frames, shares = [], 0, 0, []
    for ep in ("ep000", "ep001"):
        truth = {(r["frame"], r["gripper"]): r for r in read_track(raw / "truth" / f"{ep}.truth.csv")}
        track = read_track(work / ep / "track.csv")
        coverage = read_coverage(work / ep / "coverage.csv")
        assert len(track) == len(truth) == len(coverage)
        for row, cov in zip(track, coverage):
            t = truth[(row["frame"], row["gripper"])]
            assert row["t_ns"] == t["t_ns"] and cov["frame"] == row["frame"]
            assert (row["status"] == "measured") == (cov["reason"] == "measured")
            visible_frames += int(t["visible_tags"]) > 0
            if row["status"] == "measured":
                posed += int(t["visible_tags"]) > 0
                errs.append(errors(row_pose(row), row_pose(t)))
        tags = read_tags(work / ep / "tags.csv")
        assert tags and all(s.view.startswith(("track:", "tile:")) for s in tags)
        shares += _exposure_shares(tags, truth, raw)
    errs = np.array(errs)
    # The corner fits of moving tags find their blur along their motion, and as a share of it
    # near the synthetic camera's exposure (1/120 s, a quarter of the frame period; at these
    # half-size images, where the blur is about the image's own, the fits find it longer).
    shares = np.array(shares)
    assert len(shares) > 20 and np.median(shares[:, 1]) > 0.95
    assert 0.15 < np.median(shares[:, 0]) < 0.6
    assert posed / visible_frames > 0.93  # half-size images: tags of 10-20 px, blurred
    assert np.median(errs[:, 0]) < 2.5 and np.percentile(errs[:, 0], 95) < 12.0
    assert np.median(errs[:, 1]) < 0.6

    # Nothing changed: nothing is redone, no file is rewritten.
    before = {p: p.stat().st_mtime_ns for p in work.glob("ep*/*.csv")}
    summary = detect(work, *_rig(raw))
    assert summary["unchanged"] == 2 and summary["done"] == 0
    assert before == {p: p.stat().st_mtime_ns for p in work.glob("ep*/*.csv")}


def _exposure_shares(tags, truth, raw) -> list[tuple[float, float]]:
    """(length, |cosine of the angle| between) the blur the corner fit found and each fitted
    tag's true motion over one frame."""
    camera, grippers, _ = _rig(raw)
    corners = {i: c for g in grippers for i, c in g.tag_corners_gripper().items()}
    out = []
    for s in tags:
        before, after = truth.get((str(s.frame - 1), s.gripper)), truth.get((str(s.frame + 1), s.gripper))
        if s.blur_px is None or before is None or after is None:
            continue
        centre = corners[s.tag_id].mean(axis=0)
        uv, _ = camera.project(np.stack([row_pose(r)[:3, :3] @ centre + row_pose(r)[:3, 3] for r in (before, after)]))
        motion = (uv[1] - uv[0]) / 2
        blur = float(np.linalg.norm(s.blur_px))
        if np.linalg.norm(motion) > 3.0 and blur > 0:
            out.append((blur / float(np.linalg.norm(motion)), abs(float(s.blur_px @ motion)) / blur / float(np.linalg.norm(motion))))
    return out


def test_unowned_tags_are_reported_once_per_episode(session):
    raw = session / "s" / "handheld"
    work = session / "work-left"
    from fvla.collect.ingest import ingest
    cam, grippers, _ = _rig(raw)
    ingest(raw, work, cam)
    lines = []
    detect(work, cam, grippers[:1], DetectConfig(), episodes="ep000", log=lines.append)
    state = json.loads((work / "ep000" / "detect.json").read_text())["summary"]
    unowned = {int(k) for k in state["unowned_tag_ids"]}
    assert unowned and unowned <= set(range(6, 12))  # the right gripper's, which was not given
    assert sum("no gripper owns" in line for line in lines) == 1


def test_overlapping_tag_ids_stop_the_command_with_one_line(session, tmp_path, capsys):
    raw = session / "s" / "handheld"
    box_tag_layout("other", 3).save(tmp_path / "other.gripper.json")
    code = main(["detect", str(raw), "--camera", str(raw / "camera.json"), "--gripper",
                 str(raw / "left.gripper.json"), "--gripper", str(tmp_path / "other.gripper.json"),
                 "--out", str(tmp_path / "w")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "tag id 3 is on both" in err[0]
    assert not (tmp_path / "w").exists()


def _rig(raw):
    from fvla.calibrate.camera import load_camera
    from fvla.calibrate.gripper import load_gripper
    return load_camera(raw / "camera.json"), [load_gripper(raw / f"{n}.gripper.json") for n in ("left", "right")], DetectConfig()


def test_a_tags_csv_written_before_the_corner_fit_still_reads(tmp_path):
    from fvla.tracking.detections import TAG_COLUMNS
    path = tmp_path / "tags.csv"
    path.write_text(",".join(TAG_COLUMNS[:-2]) + "\n3,100,left,1,track:left,55.0,0,,1,2,3,4,5,6,7,8\n")
    (row,) = read_tags(path)
    assert row.blur_px is None and row.corners_px[3].tolist() == [7.0, 8.0]
