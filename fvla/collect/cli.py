"""``fvla-collect``: recordings in.

    fvla-collect synth --out DIR [--episodes N] [--seconds S] [--seed K] [--scale X]
                       [--camera camera.json] [--gripper G.json ...] [--config synth.json]
                       [--set name=value ...]
    fvla-collect bench [--camera camera.json] [--frames N] [--set name=value ...]

``synth`` writes a synthetic session (handheld episodes and calibration recordings, with
ground truth) laid out as DESIGN.md's raw folder; ``bench`` times its renderer on one core.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper
from fvla.collect.bench import main_bench
from fvla.collect.synth import SynthConfig, synth
from fvla.config import add_config_arguments, load_config
from fvla.errors import run_command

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
    return parser


def run(args: argparse.Namespace) -> None:
    overrides = list(args.set or [])
    for name in ("episodes", "seconds", "seed", "scale"):
        value = getattr(args, name, None)
        if value is not None:
            overrides.append(f"{name}={value}")
    config = load_config(SynthConfig, args.config, overrides)
    camera = load_camera(args.camera) if args.camera else None
    if args.command == "synth":
        grippers = [load_gripper(p) for p in args.gripper]
        summary = synth(args.out, config, camera, log=lambda m: print(f"{PROG} {m}", flush=True),
                        grippers=grippers)
        print(f"{PROG}: {json.dumps(summary)}")
    else:
        main_bench(camera, config, args.frames)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
