"""``fvla-collect``: recordings in.

    fvla-collect synth --out DIR [--episodes N] [--seconds S] [--seed K] [--scale X]
                       [--camera camera.json] [--gripper G.json ...] [--config synth.json]
                       [--set name=value ...]
    fvla-collect bench [--camera camera.json] [--frames N] [--set name=value ...]
    fvla-collect ingest RAW --out WORK [--camera camera.json] [--instruction TEXT] [--domain D]
    fvla-collect record DEVICE --out RAW [--width W --height H --fps F] [--seconds S --episodes N]
    fvla-collect bench-read [VIDEO] [--frames N]

``synth`` writes a synthetic session (handheld episodes and calibration recordings, with
ground truth) laid out as DESIGN.md's raw folder; ``bench`` times its renderer on one core;
``ingest`` indexes and validates a raw folder's episodes into a work folder; ``record``
captures episodes from a camera (or a video file or image folder standing in for one);
``bench-read`` times the frame reader against OpenCV's VideoCapture.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper
from fvla.collect.bench import main_bench, main_bench_read
from fvla.collect.capture import CaptureConfig, TerminalKeys, open_source, record
from fvla.collect.ingest import IngestConfig, ingest
from fvla.collect.raw import DOMAINS
from fvla.collect.synth import SynthConfig, synth
from fvla.config import add_config_arguments, load_config, parse_overrides
from fvla.errors import run_command
from fvla.files import read_json
from fvla.executor import add_executor_arguments, executor_from_args

PROG = "fvla-collect"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("synth", help="write a synthetic session with ground truth")
    s.add_argument("--out", type=Path, required=True, help="folder to write the session into")
    s.add_argument("--episodes", type=int, help="handheld episodes (default 2)")
    s.add_argument("--seconds", type=float, help="episode length (default: as long as the task)")
    s.add_argument("--seed", type=int, help="random seed: same seed, same files")
    s.add_argument("--scale", type=float, help="image size relative to the camera's (e.g. 0.33)")
    s.add_argument("--gripper", type=Path, action="append", default=[],
                   help="gripper.json to draw instead of the nominal ones (once or twice)")
    b = sub.add_parser("bench", help="time the synthetic world's renderer on one core")
    b.add_argument("--frames", type=int, default=60)
    for p in (s, b):
        p.add_argument("--camera", type=Path, help="camera.json (default: the paper's camera)")
        add_config_arguments(p, "SynthConfig")
    i = sub.add_parser("ingest", help="index and validate a raw folder's videos")
    i.add_argument("raw", type=Path, help="the raw folder (videos, frames.csv, episodes.csv)")
    i.add_argument("--out", type=Path, required=True, help="the work folder")
    i.add_argument("--camera", type=Path,
                   help="camera.json to check resolutions against (default: a camera.json in the "
                        "video's folder or above it, if any)")
    i.add_argument("--instruction", help="instruction for videos episodes.csv does not describe")
    i.add_argument("--domain", choices=DOMAINS, help="domain for those videos (default human)")
    add_config_arguments(i, "IngestConfig")
    add_executor_arguments(i)
    r = sub.add_parser("record", help="record episodes from a UVC/V4L2 camera into a raw folder")
    r.add_argument("device", help="camera index (0), device path (/dev/video2), or a video file "
                                  "or image folder standing in for the camera")
    r.add_argument("--out", type=Path, required=True, help="the raw folder to record into")
    for name, kind, text in (("width", int, "requested width"), ("height", int, "requested height"),
                             ("fps", float, "requested frame rate"),
                             ("seconds", float, "fixed episode length (default: space starts and stops)"),
                             ("episodes", int, "episodes of fixed length to record"),
                             ("instruction", str, "instruction written to episodes.csv")):
        r.add_argument(f"--{name}", type=kind, help=text)
    r.add_argument("--domain", choices=DOMAINS)
    add_config_arguments(r, "CaptureConfig")
    br = sub.add_parser("bench-read", help="frame reader vs OpenCV VideoCapture, frames/s")
    br.add_argument("video", type=Path, nargs="?",
                    help="a video to read (default: a synthetic 1944x1944 recording made first)")
    br.add_argument("--frames", type=int, default=90, help="frames of the synthetic recording")
    return parser


def run_record(args: argparse.Namespace) -> None:
    overrides = list(args.set or [])
    for name in ("width", "height", "fps", "seconds", "episodes", "instruction", "domain"):
        if getattr(args, name) is not None:
            overrides.append(f"{name}={getattr(args, name)}")
    config = load_config(CaptureConfig, args.config, overrides)
    source = open_source(args.device, config)
    keys = None
    if config.seconds == 0 and sys.stdin.isatty():
        keys = TerminalKeys()
        print(f"{PROG} record: space starts and stops an episode, q finishes", flush=True)
    try:
        episodes = record(source, args.out, config, keys,
                          status=lambda line: print(f"\r{PROG} {line}", end="", file=sys.stderr, flush=True))
    finally:
        if keys is not None:
            keys.close()
    print(file=sys.stderr)
    print(f"{PROG}: {json.dumps({'episodes': len(episodes), 'recorded': episodes})}")


def log_line(message: str) -> None:
    print(f"{PROG} {message}", flush=True)


def run_ingest(args: argparse.Namespace) -> None:
    overrides = list(args.set or [])
    for name in ("instruction", "domain"):
        if getattr(args, name) is not None:
            overrides.append(f"{name}={getattr(args, name)}")
    config = load_config(IngestConfig, args.config, overrides)
    camera = load_camera(args.camera) if args.camera else None
    summary = ingest(args.raw, args.out, camera, config, camera_path=args.camera, log=log_line,
                     executor=executor_from_args(args))
    report = json.loads((args.out / "ingest.json").read_text())["report"]
    for source, reason in report["skipped"].items():
        print(f"{PROG} skipped {source}: {reason}")
    for line in report["ignored"] + report["notes"]:
        print(f"{PROG} note: {line}")
    print(f"{PROG}: {json.dumps(summary)}")


def run(args: argparse.Namespace) -> None:
    if args.command == "ingest":
        return run_ingest(args)
    if args.command == "record":
        return run_record(args)
    if args.command == "bench-read":
        return main_bench_read(args.video, args.frames)
    overrides = list(args.set or [])
    for name in ("episodes", "seconds", "seed", "scale"):
        value = getattr(args, name, None)
        if value is not None:
            overrides.append(f"{name}={value}")
    config = load_config(SynthConfig, args.config, overrides)
    camera = load_camera(args.camera) if args.camera else None
    if args.command == "synth":
        if not _set_by_user("workers", args.config, overrides):
            # This process has started no threads of its own, so forking workers from it is
            # safe: one per core unless told otherwise (the library's default is in-process).
            config = replace(config, workers=0)
        grippers = [load_gripper(p) for p in args.gripper]
        summary = synth(args.out, config, camera, log=log_line, grippers=grippers)
        print(f"{PROG}: {json.dumps(summary)}")
    else:
        main_bench(camera, config, args.frames)


def _set_by_user(name: str, config_path: str | None, overrides: list[str]) -> bool:
    """Whether ``--set`` or the ``--config`` file gives the setting ``name``."""
    in_file = config_path is not None and name in read_json(Path(config_path), f"config file not found: {config_path}")
    return name in parse_overrides(overrides) or in_file


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
