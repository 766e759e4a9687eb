"""``fvla-track``: the grippers' tracks from the episodes' videos.

    fvla-track detect|smooth|run RAW --camera camera.json --gripper G.json [--gripper G2.json] --out WORK
                      [--state-model G.state ...] [--episodes PATTERN] [--config F] [--set name=value ...]
    fvla-track state RAW --camera camera.json --gripper G.json [...] --out WORK [--state-model G.state ...]
    fvla-track bench [--episodes N] [--seconds S] [--setups NAMES] [--baseline-every K] [--camera-mbps M] [--config F] [--set name=value ...]
    fvla-track view WORK/EPISODE --camera camera.json --gripper G.json [...] [--out F.rrd | --spawn]
    fvla-track bench-smooth [--episodes N] [--seconds S] [--setups NAMES] [--config F] [--set name=value ...]
    fvla-track bench-state [--episodes N] [--setups NAMES] [--jaws NAMES] [--methods NAMES] [--seed S] [--config F] [--set name=value ...]
    fvla-track bench-corners [--tags N] [--seed S] [--config F] [--set name=value ...]

``detect`` ingests RAW into WORK on the way (only what changed), then finds every gripper's tags
in each episode (in magnified rectified views around the predicted gripper, searching the whole
image when one is lost) and writes per episode ``tags.csv``, ``coverage.csv``, ``track.csv`` and
``detect.json`` under ``WORK/<episode>/``; ``smooth`` fuses each gripper's detections over the
episode in a GTSAM smoother (gaps interpolated, a sigma per frame) and rewrites ``track.csv``;
``state`` finds each gripper's open/closed state, from the opening its finger tags measure where
its gripper.json has them and from jaw views with its state model (``fvla-calibrate state``)
elsewhere, and fills ``track.csv``'s ``open``; ``run`` does detect, smooth and, given
``--state-model`` or finger tags, state in order; ``view`` writes one
episode's frames, detections, poses and plots to a Rerun recording. ``bench`` measures accuracy and speed on synthetic
episodes with ground truth against the naive full-frame baseline, and prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fvla.config import add_config_arguments, load_configs
from fvla.executor import add_executor_arguments, executor_from_args
from fvla.errors import FvlaError, run_command

PROG = "fvla-track"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, helptext, settings in (("detect", "tag detections and per-frame gripper poses", "DetectConfig"),
                                     ("smooth", "the detections fused over each episode (GTSAM)", "SmoothConfig"),
                                     ("state", "the open/closed state from finger tags and jaw views", "StateConfig"),
                                     ("run", "detect, smooth, then state (given --state-model or finger tags)",
                                      "DetectConfig, SmoothConfig and StateConfig")):
        d = sub.add_parser(name, help=helptext)
        d.add_argument("raw", type=Path, help="the raw folder (ingested into WORK on the way)")
        d.add_argument("--camera", type=Path, required=True, help="the calibrated camera.json")
        d.add_argument("--gripper", type=Path, action="append", required=True,
                       help="a gripper.json (once per gripper in the scene)")
        d.add_argument("--out", type=Path, required=True, help="the work folder")
        d.add_argument("--episodes", default="*", help="only episodes whose id matches this pattern")
        d.add_argument("--state-model", type=Path, action="append", default=[],
                       help="a gripper's state model (fvla-calibrate state), once per gripper "
                            "(a gripper with finger tags needs none)")
        add_config_arguments(d, settings)
        add_executor_arguments(d)
    b = sub.add_parser("bench", help="accuracy and speed against the naive baseline; prints JSON")
    b.add_argument("--episodes", type=int, default=2, help="synthetic handheld episodes")
    b.add_argument("--seconds", type=float, default=8.0, help="length of each")
    b.add_argument("--setups", default="all", help="comma-separated setup names (default: all)")
    b.add_argument("--baseline-every", type=int, default=1,
                   help="run the (slow) baseline on every k-th frame only")
    b.add_argument("--cache", type=Path, default=Path("out/bench-track"),
                   help="where the synthetic episodes are kept between runs")
    b.add_argument("--camera-mbps", type=float, default=20.0,
                   help="also run on the videos re-encoded at this camera bit rate (0: skip)")
    add_config_arguments(b, "DetectConfig (ours)")
    v = sub.add_parser("view", help="an episode's tracking in Rerun (a .rrd file or a live viewer)")
    v.add_argument("episode", type=Path, help="the episode's folder, WORK/<episode>")
    v.add_argument("--camera", type=Path, required=True, help="the calibrated camera.json")
    v.add_argument("--gripper", type=Path, action="append", required=True, help="a gripper.json (once per gripper)")
    v.add_argument("--out", type=Path, help="the .rrd file to write (default WORK/<episode>/track.rrd)")
    v.add_argument("--spawn", action="store_true", help="stream to a Rerun viewer instead of a file")
    add_config_arguments(v, "ViewConfig")
    s = sub.add_parser("bench-smooth", help="the smoother against per-frame poses and a Kalman/RTS filter")
    s.add_argument("--episodes", type=int, default=2, help="synthetic handheld episodes")
    s.add_argument("--seconds", type=float, default=8.0, help="length of each")
    s.add_argument("--setups", default="all", help="comma-separated setup names (default: all)")
    s.add_argument("--cache", type=Path, default=Path("out/bench-track"),
                   help="where the synthetic episodes are kept between runs")
    add_config_arguments(s, "SmoothConfig")
    t = sub.add_parser("bench-state", help="the open/closed state against plain crops; prints JSON")
    t.add_argument("--episodes", type=int, default=4, help="synthetic two-handed episodes (the first is the clip)")
    t.add_argument("--setups", default="1944px-220deg-30mm", help="comma-separated camera setups, or all")
    t.add_argument("--jaws", default="all", help="comma-separated synthetic jaws (default-jaw, wide-jaw, finger-tags), or all")
    t.add_argument("--label-gap", type=int, default=2, help="clip frames left unlabelled either side of a change")
    t.add_argument("--methods", default="all",
                   help="comma-separated methods to train and test (ours, baseline, ours_tag_box, ours_body_only), or all; "
                        "the oracle always runs")
    t.add_argument("--cache", type=Path, default=Path("out/bench-state"),
                   help="where the synthetic episodes are kept between runs")
    t.add_argument("--seed", type=int, default=None,
                   help="the synthetic session's seed (default: the bench's own, 13; another gives a session no "
                        "setting was tuned on, cached beside it)")
    add_config_arguments(t, "StateConfig")
    c = sub.add_parser("bench-corners", help="tag corners, pupil's and fitted, against ray-cast truth; prints JSON")
    c.add_argument("--tags", type=int, default=100, help="tags per surround (black, grey, white)")
    c.add_argument("--seed", type=int, default=5)
    add_config_arguments(c, "DetectConfig")
    return parser


def run_stages(args: argparse.Namespace) -> None:
    from fvla.calibrate.camera import load_camera
    from fvla.collect.ingest import ingest
    from fvla.tracking.config import DetectConfig, StateConfig
    from fvla.tracking.detect import detect, load_grippers
    from fvla.tracking.state import load_models, state
    from fvla.tracking.smooth import smooth
    from fvla.tracking.smoother import SmoothConfig

    log = lambda m: print(f"{PROG}: {m}", flush=True)  # noqa: E731
    detect_config, smooth_config, state_config = load_configs((DetectConfig, SmoothConfig, StateConfig),
                                                              args.config, args.set)
    camera = load_camera(args.camera)
    grippers = load_grippers(args.gripper)
    if args.command == "detect" and args.state_model:
        raise FvlaError("--state-model is for fvla-track state or run; detect does not classify")
    load_models(args.state_model, grippers)  # a wrong model fails before hours of detection
    summary = {}
    executor = executor_from_args(args)
    if args.command in ("detect", "run"):
        ingested = ingest(args.raw, args.out, camera, camera_path=args.camera, log=log, executor=executor)
        log(f"ingest: {json.dumps(ingested)}")
        summary["detect"] = detect(args.out, camera, grippers, detect_config, args.episodes, log=log, executor=executor)
    if args.command in ("smooth", "run"):
        summary["smooth"] = smooth(args.out, camera, grippers, smooth_config, args.episodes, log=log, executor=executor)
    if args.command == "state" or (args.command == "run" and (args.state_model or any(g.finger_tags for g in grippers))):
        summary["state"] = state(args.out, camera, grippers, args.state_model, state_config, args.episodes, log=log,
                                 executor=executor)
    print(f"{PROG}: {json.dumps(summary[args.command] if args.command != 'run' else summary)}")


def run(args: argparse.Namespace) -> None:
    if args.command == "bench":
        from fvla.config import load_config
        from fvla.tracking.bench import main_bench
        from fvla.tracking.config import DetectConfig

        main_bench(args.episodes, args.seconds, args.baseline_every, args.cache, args.setups,
                   load_config(DetectConfig, args.config, args.set), args.camera_mbps)
    elif args.command == "view":
        from fvla.calibrate.camera import load_camera
        from fvla.config import load_config
        from fvla.tracking.detect import load_grippers
        from fvla.tracking.view import ViewConfig, find_episode, write_view

        work, episode = find_episode(args.episode)
        path = write_view(work, episode, load_camera(args.camera), load_grippers(args.gripper), args.out,
                          load_config(ViewConfig, args.config, args.set), spawn=args.spawn)
        print(f"{PROG}: wrote {path} (open it with: rerun {path})" if path else f"{PROG}: streamed to the viewer")
    elif args.command == "bench-smooth":
        from fvla.config import load_config
        from fvla.tracking.bench_smooth import main_bench_smooth
        from fvla.tracking.smoother import SmoothConfig

        main_bench_smooth(args.episodes, args.seconds, args.cache, args.setups,
                          load_config(SmoothConfig, args.config, args.set))
    elif args.command == "bench-state":
        from fvla.config import load_config
        from fvla.tracking.bench_state import SEED, main_bench_state
        from fvla.tracking.config import StateConfig

        main_bench_state(args.episodes, args.cache, args.setups, args.jaws,
                         load_config(StateConfig, args.config, args.set), args.label_gap, args.methods,
                         SEED if args.seed is None else args.seed)
    elif args.command == "bench-corners":
        from fvla.config import load_config
        from fvla.tracking.bench_corners import main_bench_corners
        from fvla.tracking.config import DetectConfig

        main_bench_corners(args.tags, args.seed, load_config(DetectConfig, args.config, args.set))
    else:
        run_stages(args)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
