"""``fvla-track``: the grippers' tracks from the episodes' videos.

    fvla-track detect RAW --camera camera.json --gripper G.json [--gripper G2.json] --out WORK
                      [--episodes PATTERN] [--config F] [--set name=value ...]
    fvla-track bench [--episodes N] [--seconds S] [--setups NAMES] [--baseline-every K]

``detect`` ingests RAW into WORK on the way (only what changed), then finds every gripper's tags
in each episode (in magnified rectified views around the predicted gripper, searching the whole
image when one is lost) and writes per episode ``tags.csv``, ``coverage.csv``, ``track.csv`` and
``detect.json`` under ``WORK/<episode>/``. ``bench`` measures accuracy and speed on synthetic
episodes with ground truth against the naive full-frame baseline, and prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fvla.config import add_config_arguments, load_config
from fvla.errors import run_command

PROG = "fvla-track"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("detect", help="tag detections and per-frame gripper poses")
    d.add_argument("raw", type=Path, help="the raw folder (ingested into WORK on the way)")
    d.add_argument("--camera", type=Path, required=True, help="the calibrated camera.json")
    d.add_argument("--gripper", type=Path, action="append", required=True,
                   help="a gripper.json (once per gripper in the scene)")
    d.add_argument("--out", type=Path, required=True, help="the work folder")
    d.add_argument("--episodes", default="*", help="only episodes whose id matches this pattern")
    add_config_arguments(d, "DetectConfig")
    b = sub.add_parser("bench", help="accuracy and speed against the naive baseline; prints JSON")
    b.add_argument("--episodes", type=int, default=2, help="synthetic handheld episodes")
    b.add_argument("--seconds", type=float, default=8.0, help="length of each")
    b.add_argument("--setups", default="all", help="comma-separated setup names (default: all)")
    b.add_argument("--baseline-every", type=int, default=1,
                   help="run the (slow) baseline on every k-th frame only")
    b.add_argument("--cache", type=Path, default=Path("out/bench-track"),
                   help="where the synthetic episodes are kept between runs")
    return parser


def run_detect(args: argparse.Namespace) -> None:
    from fvla.calibrate.camera import load_camera
    from fvla.collect.ingest import ingest
    from fvla.tracking.config import DetectConfig
    from fvla.tracking.detect import detect, load_grippers

    log = lambda m: print(f"{PROG}: {m}", flush=True)  # noqa: E731
    config = load_config(DetectConfig, args.config, args.set)
    camera = load_camera(args.camera)
    grippers = load_grippers(args.gripper)
    ingested = ingest(args.raw, args.out, camera, camera_path=args.camera, log=log)
    log(f"ingest: {json.dumps(ingested)}")
    summary = detect(args.out, camera, grippers, config, args.episodes, log=log)
    print(f"{PROG}: {json.dumps(summary)}")


def run(args: argparse.Namespace) -> None:
    if args.command == "bench":
        from fvla.tracking.bench import main_bench

        main_bench(args.episodes, args.seconds, args.baseline_every, args.cache, args.setups)
    else:
        run_detect(args)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
