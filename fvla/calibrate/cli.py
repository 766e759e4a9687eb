"""``fvla-calibrate``: the calibrations the system needs.

    fvla-calibrate camera INPUT --target target.json --out camera.json [--max-fov-deg F]
                          [--config F] [--set name=value ...]
    fvla-calibrate gripper VIDEO --camera camera.json --gripper gripper.json --out gripper.json
    fvla-calibrate arms ROBOT_EPISODES --out arms.json [--camera camera.json] [--gripper G.json ...]
    fvla-calibrate state CLIP --camera camera.json --gripper G.json --labels labels.csv --out G.state
                         [--work DIR] [--config F] [--set name=value ...]
    fvla-calibrate print target target.json --out target.pdf [--paper a4] [--landscape]
    fvla-calibrate print tags gripper.json --out tags.pdf [--paper a4]
    fvla-calibrate layout --body X,Y,Z --tag-size S --name NAME --out gripper.json [--faces -z:2,+y:2,+x:1,-x:1]
                          [--finger-tags SIZE[:FACE]] [--occluder X0,Y0,Z0,X1,Y1,Z1 ...]
    fvla-calibrate bench [--synthetic-frames N] [--gripper-frames N] [--arm-poses N]

``camera`` fits the fisheye's intrinsics to a video (a well-spread subset of frames is chosen)
or a folder of images of a checkerboard or AprilGrid, and writes camera.json and its report
(``camera.report.json``, ``camera.report.png``); ``gripper`` finds where the tags of a gripper really
sit from a video of it turned in front of the camera; ``arms`` finds each arm's base in the
camera and its gripper on the flange from robot episodes (video + MCAP); ``state`` trains a
gripper's open/closed classifier on a short clip of it with labelled frame ranges; ``bench`` compares the camera fit with
OpenCV on the shared real images and on a synthetic 220° AprilGrid recording, and checks the
gripper layout against a synthetic gripper whose tags were glued off their nominal poses.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from fvla.calibrate.arms import ArmsConfig
from fvla.calibrate.calibrate_arms import calibrate_arms
from fvla.calibrate.calibrate_camera import CameraCalibrationConfig, calibrate_camera
from fvla.calibrate.calibrate_gripper import calibrate_gripper
from fvla.calibrate.gripper import BodyBounds
from fvla.calibrate.layout import LayoutConfig
from fvla.config import add_config_arguments, load_config
from fvla.errors import FvlaError, run_command

PROG = "fvla-calibrate"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("camera", help="fit the fisheye's intrinsics to views of a target")
    c.add_argument("input", type=Path, help="a video, or a folder of images")
    c.add_argument("--target", type=Path, required=True, help="target.json (checkerboard or aprilgrid)")
    c.add_argument("--out", type=Path, required=True, help="camera.json to write")
    c.add_argument("--max-fov-deg", type=float, help="the valid field to write (default: as far "
                                                     "as corners were seen)")
    add_config_arguments(c, "CameraCalibrationConfig")
    g = sub.add_parser("gripper", help="the tags' true poses on a gripper, from a video of it turned")
    g.add_argument("video", type=Path, help="the gripper turned slowly in front of the camera")
    g.add_argument("--camera", type=Path, required=True, help="the calibrated camera.json")
    g.add_argument("--gripper", type=Path, required=True, help="the nominal gripper.json")
    g.add_argument("--out", type=Path, required=True, help="the as-built gripper.json to write")
    add_config_arguments(g, "LayoutConfig")
    a = sub.add_parser("arms", help="each arm's T_cam_base and T_ee_gripper from robot episodes")
    a.add_argument("episodes", type=Path, help="a folder of robot episodes: videos with .mcap beside them")
    a.add_argument("--out", type=Path, required=True, help="arms.json to write")
    a.add_argument("--camera", type=Path, help="camera.json (default: the folder's)")
    a.add_argument("--gripper", type=Path, action="append",
                   help="a gripper.json named after its arm (default: the folder's *.gripper.json)")
    add_config_arguments(a, "ArmsConfig")
    s = sub.add_parser("state", help="a gripper's open/closed classifier from a labelled clip")
    s.add_argument("clip", type=Path, help="a short video of the gripper opening and closing")
    s.add_argument("--camera", type=Path, required=True, help="the calibrated camera.json")
    s.add_argument("--gripper", type=Path, required=True, help="the gripper's gripper.json")
    s.add_argument("--labels", type=Path, required=True,
                   help="labels.csv: start_frame,end_frame,state (inclusive ranges, open or closed)")
    s.add_argument("--out", type=Path, required=True, help="the state model to write (G.state)")
    s.add_argument("--work", type=Path, help="keep the clip's tracking here (default: a temporary folder)")
    add_config_arguments(s, "StateConfig")
    pr = sub.add_parser("print", help="a target or a gripper's tags as a PDF at exact scale")
    pr.add_argument("what", choices=("target", "tags"))
    pr.add_argument("spec", type=Path, help="target.json (print target) or gripper.json (print tags)")
    pr.add_argument("--out", type=Path, required=True, help="the PDF")
    pr.add_argument("--paper", default="a4", help="a4, letter, a3, a2, a1, tabloid")
    pr.add_argument("--landscape", action="store_true")
    lay = sub.add_parser("layout", help="a nominal gripper.json for a box-shaped body")
    lay.add_argument("--body", required=True, help="the body's size in metres: X,Y,Z (jaw-opening, up, depth)")
    lay.add_argument("--faces", default="-z:2,+y:2,+x:1,-x:1", help="tags per face, as FACE:COUNT items")
    lay.add_argument("--tag-size", type=float, required=True, help="the tags' black square, metres")
    lay.add_argument("--family", default="tag36h11", help="the AprilTag family (tag36h11, tag25h9, tag16h5)")
    lay.add_argument("--first-id", type=int, default=0)
    lay.add_argument("--name", required=True, help="the gripper's name (the arm slot it fills)")
    lay.add_argument("--jaw", default="0.084,0.012,0.085",
                     help="open width, closed width, finger length (metres)")
    lay.add_argument("--finger-tags", default="",
                     help="a tag on each finger, SIZE (metres) or SIZE:FACE (-z: a fin above the body facing back, "
                          "the default; +y: on the finger's top), ids after the body's")
    lay.add_argument("--occluder", action="append", default=[], metavar="X0,Y0,Z0,X1,Y1,Z1",
                     help="a box from corner (X0,Y0,Z0) to (X1,Y1,Z1), metres in the gripper frame, that moves "
                          "with the gripper and can hide its fingers (the rail they slide on, the handle, the hand holding it); repeatable")
    lay.add_argument("--out", type=Path, required=True)
    b = sub.add_parser("bench", help="compare with cv2.fisheye.calibrate; prints JSON")
    b.add_argument("--synthetic-frames", type=int, default=240,
                   help="frames of the synthetic AprilGrid recording (0: skip it)")
    b.add_argument("--scale", type=float, default=1.0, help="synthetic image size relative to 1944²")
    b.add_argument("--gripper-frames", type=int, default=300,
                   help="frames of the synthetic gripper recording (0: skip it)")
    b.add_argument("--arm-poses", type=int, default=10,
                   help="wrist poses of the synthetic arm-calibration recording (0: skip it)")
    return parser


def run(args: argparse.Namespace) -> None:
    if args.command == "bench":
        from fvla.calibrate.bench import main_bench

        main_bench(args.synthetic_frames, args.scale, args.gripper_frames, args.arm_poses)
        return
    if args.command == "print":
        from fvla.calibrate.gripper import load_gripper
        from fvla.calibrate.printing import tags_pdf, target_pdf
        from fvla.calibrate.target import load_target

        printed = (target_pdf(load_target(args.spec), args.out, args.paper, args.landscape) if args.what == "target"
                   else tags_pdf(load_gripper(args.spec), args.out, args.paper))
        for warning in printed.warnings:
            print(f"{PROG}: warning: {warning}", file=sys.stderr)
        print(f"{PROG}: wrote {printed.path} ({printed.page_mm[0]:.0f} x {printed.page_mm[1]:.0f} mm page)")
        return
    if args.command == "layout":
        from fvla.calibrate.gripper import BoxBody, Jaw, box_tag_layout, finger_tag_layout

        body, jaw = (_numbers(v, 3, option) for v, option in ((args.body, "--body"), (args.jaw, "--jaw")))
        gripper = box_tag_layout(args.name, args.first_id, args.tag_size, BoxBody(*body), Jaw(*jaw), faces=args.faces,
                                 family=args.family)
        if args.finger_tags:
            size, _, face = args.finger_tags.partition(":")
            gripper = finger_tag_layout(gripper, max(gripper.tag_ids) + 1, _numbers(size, 1, "--finger-tags")[0],
                                        face or "-z", BoxBody(*body))
        if args.occluder:
            gripper = replace(gripper, occluders=tuple(_box(text) for text in args.occluder))
        gripper.save(args.out)
        ids = gripper.all_tag_ids()
        print(f"{PROG}: wrote {args.out}: {len(ids)} tags ({len(gripper.finger_tags)} on the fingers), "
              f"ids {ids[0]}..{ids[-1]}")
        return
    log = lambda m: print(f"{PROG} {m}", flush=True)  # noqa: E731
    overrides = list(args.set or [])
    if args.command == "arms":
        config = load_config(ArmsConfig, args.config, overrides)
        summary = calibrate_arms(args.episodes, args.out, args.camera, args.gripper, config, log=log)
    elif args.command == "state":
        from fvla.tracking.config import StateConfig
        from fvla.tracking.state_train import calibrate_state

        config = load_config(StateConfig, args.config, overrides)
        summary = calibrate_state(args.clip, args.camera, args.gripper, args.labels, args.out, config,
                                  work=args.work, log=log)
    elif args.command == "gripper":
        config = load_config(LayoutConfig, args.config, overrides)
        summary = calibrate_gripper(args.video, args.camera, args.gripper, args.out, config, log=log)
    else:
        if args.max_fov_deg is not None:
            overrides.append(f"max_fov_deg={args.max_fov_deg}")
        config = load_config(CameraCalibrationConfig, args.config, overrides)
        summary = calibrate_camera(args.input, args.target, args.out, config, log=log)
    print(f"{PROG}: {json.dumps(summary)}")


def _numbers(text: str, n: int, option: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n or min(values) <= 0:
        raise FvlaError(f"{option} {text!r}: give {n} positive numbers in metres, comma-separated")
    return values


def _box(text: str) -> BodyBounds:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 6:
        raise FvlaError(f"--occluder {text!r}: give six numbers in metres, X0,Y0,Z0,X1,Y1,Z1 (two opposite corners)")
    return BodyBounds(np.array(values[:3]), np.array(values[3:]), f"--occluder {text!r}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
