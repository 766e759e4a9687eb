"""``fvla-dataset``: training data from tracked episodes.

    fvla-dataset run RAW --camera camera.json --gripper G.json [--gripper G2.json] --out WORK
                     [--state-model G.state ...] [--arms arms.json] [--dataset DIR] [--episodes PATTERN]
                     [--no-view] [--config F] [--set name=value ...]
    fvla-dataset build WORK --camera camera.json [--gripper G.json ...] [--arms arms.json] [--out DIR]
    fvla-dataset view DATASET [--split train] [--samples N] [--out sheet.png]
    fvla-dataset export-lerobot DATASET --out DIR [--format v2.1|v3.0|both] [--frames-from WORK]
    fvla-dataset bench [--seconds S] [--loader-samples N] [--loader-runs K]

``run`` does everything from a raw folder: ingest, detect, smooth, state (given state models),
then ``build``: every episode's samples (the global view and one focal-tracked local view per
arm slot with their token rays, the state, the 30-step action chunk and its masks), cut into
WebDataset shards per split under ``WORK/dataset`` with ``manifest.json`` (settings, calibration
hashes, counts, per-domain statistics). Robot episodes (a video with its .mcap) take their poses
from the recording through ``--arms``. ``view`` draws samples as a contact sheet; ``bench``
measures build and loader throughput and prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fvla.config import add_config_arguments, load_configs
from fvla.executor import add_executor_arguments, executor_from_args
from fvla.errors import run_command

PROG = "fvla-dataset"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="ingest, track and build, skipping what is up to date")
    r.add_argument("raw", type=Path, help="the raw folder of videos")
    r.add_argument("--camera", type=Path, required=True, help="the calibrated camera.json")
    r.add_argument("--gripper", type=Path, action="append", required=True, help="a gripper.json (once per gripper)")
    r.add_argument("--out", type=Path, required=True, help="the work folder")
    r.add_argument("--state-model", type=Path, action="append", default=[], help="a gripper's state model")
    r.add_argument("--arms", type=Path, help="arms.json, for robot episodes")
    r.add_argument("--dataset", type=Path, help="where the shards go (default WORK/dataset)")
    r.add_argument("--episodes", default="*", help="only episodes whose id matches this pattern")
    r.add_argument("--no-view", action="store_true", help="skip the Rerun recording of one episode")
    add_executor_arguments(r)
    add_config_arguments(r, "DetectConfig, SmoothConfig, StateConfig, RenderConfig and DatasetConfig")
    b = sub.add_parser("build", help="samples and shards from a tracked work folder")
    b.add_argument("work", type=Path, help="the work folder (fvla-track run's --out)")
    b.add_argument("--camera", type=Path, required=True, help="the calibrated camera.json")
    b.add_argument("--gripper", type=Path, action="append", default=[], help="gripper.json files (their hashes go in the manifest)")
    b.add_argument("--arms", type=Path, help="arms.json, for robot episodes")
    b.add_argument("--out", type=Path, help="the dataset folder (default WORK/dataset)")
    b.add_argument("--episodes", default="*", help="only episodes whose id matches this pattern")
    add_executor_arguments(b)
    add_config_arguments(b, "RenderConfig and DatasetConfig")
    v = sub.add_parser("view", help="samples as a contact sheet: views, rays, the chunk's future tool points")
    v.add_argument("dataset", type=Path, help="the dataset folder")
    v.add_argument("--split", default="train")
    v.add_argument("--samples", type=int, default=4, help="how many samples, spread over the split")
    v.add_argument("--out", type=Path, default=Path("dataset-sheet.png"))
    e = sub.add_parser("export-lerobot", help="the dataset in the LeRobot format (v2.1 for openpi, v3.0)")
    e.add_argument("dataset", type=Path, help="the dataset folder")
    e.add_argument("--out", type=Path, required=True, help="the LeRobot dataset folder to write")
    e.add_argument("--format", choices=("v2.1", "v3.0", "both"), default="both",
                   help="both: OUT/v2.1 and OUT/v3.0")
    e.add_argument("--repo-id", default="local/fisheye-vla", help="the dataset's name in info.json")
    bench = sub.add_parser("bench", help="build and loader throughput; prints JSON")
    bench.add_argument("--seconds", type=float, default=6.0, help="length of each synthetic episode")
    bench.add_argument("--episodes", type=int, default=2, help="synthetic handheld episodes")
    bench.add_argument("--loader-samples", type=int, default=3000, help="samples the loader benchmark reads")
    bench.add_argument("--loader-runs", type=int, default=5, help="runs of each loader figure (their median is reported)")
    bench.add_argument("--cache", type=Path, default=Path("out/bench-dataset"),
                       help="where the synthetic session is kept between runs")
    scale = sub.add_parser("bench-scale", help="episodes per minute on 1, 2 and N workers and on Ray; prints JSON")
    scale.add_argument("--episodes", type=int, default=4)
    scale.add_argument("--seconds", type=float, default=3.0, help="length of each synthetic episode")
    scale.add_argument("--scale", type=float, default=0.5, help="the camera's resolution against the paper's 1944²")
    scale.add_argument("--cache", type=Path, default=Path("out/bench-scale"))
    return parser


def run(args: argparse.Namespace) -> None:
    log = lambda m: print(f"{PROG}: {m}", flush=True)  # noqa: E731
    if args.command == "run":
        from fvla.dataset.pipeline import CONFIGS, PipelineInputs, run_pipeline

        configs = load_configs(CONFIGS, args.config, args.set)
        result = run_pipeline(PipelineInputs(args.raw, args.camera, args.gripper, args.out, args.state_model,
                                             args.arms, args.dataset, args.episodes, not args.no_view,
                                             executor_from_args(args)),
                              configs, log=log)
        print(result["table"])
        print(f"{PROG}: {json.dumps({k: v for k, v in result.items() if k != 'table'})}")
    elif args.command == "build":
        from fvla.calibrate.camera import load_camera
        from fvla.calibrate.gripper import load_gripper
        from fvla.dataset.build import build
        from fvla.dataset.config import DatasetConfig
        from fvla.render.config import RenderConfig

        render_config, dataset_config = load_configs((RenderConfig, DatasetConfig), args.config, args.set)
        summary = build(args.work, load_camera(args.camera), args.out, render_config, dataset_config, args.arms,
                        [load_gripper(g) for g in args.gripper], args.episodes, log=log,
                        executor=executor_from_args(args))
        print(f"{PROG}: {json.dumps(summary)}")
    elif args.command == "view":
        from fvla.dataset.sheet import write_sheet

        print(f"{PROG}: wrote {write_sheet(args.dataset, args.out, args.split, args.samples)}")
    elif args.command == "export-lerobot":
        from fvla.dataset.lerobot import export_lerobot

        print(f"{PROG}: {json.dumps(export_lerobot(args.dataset, args.out, args.format, args.repo_id, log=log))}")
    elif args.command == "bench":
        from fvla.dataset.bench import main_bench

        main_bench(args.episodes, args.seconds, args.loader_samples, args.cache, args.loader_runs)
    elif args.command == "bench-scale":
        from fvla.dataset.bench_scale import main_bench as scale_bench

        scale_bench(args.cache, args.episodes, args.seconds, args.scale)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
