"""``fvla-train``: policies from shards.

    fvla-train pretrain SHARDS --out RUN [--model NAME] [--config F] [--set name=value ...]
    fvla-train finetune SHARDS --init RUN --out RUN2 [--model NAME] [...]
    fvla-train eval RUN SHARDS [--split val] [--chunk-samples N]
    fvla-train diagnose SHARDS --work WORK --camera camera.json --out DIAG [--set name=value ...]
    fvla-train bench [--seeds 3] [--pretrain-steps N] [--robot-steps N]
    fvla-train bench-ablations [--seeds 3] [--steps N] [--configs NAMES]
    fvla-train diagnose-bench [--episodes 12] [--steps 1600]
    fvla-train deploy-bench [--seconds 10]
    fvla-train deploy --policy RUN|reach --robot sim|flexiv:left=SERIAL,right=SERIAL --out ROLLOUT [...]

``pretrain`` trains the built-in policy (``--model``: fisheye-vla or one of the paper's ablations,
see ``fvla.train.config.NAMED``; an ablation of the views checks that the shards were rendered
for it) on the shards' train split, or resumes the run in RUN exactly where its checkpoint left it;
``finetune`` starts from another run's EMA weights; ``eval`` prints the action-chunk endpoint
error on a split with an episode-clustered bootstrap 95% interval. Settings: ``ModelConfig`` and
``TrainConfig`` (``--set steps=... batch_size=... lr=...``).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from fvla.config import add_config_arguments, load_configs
from fvla.errors import FvlaError, run_command

PROG = "fvla-train"


def build_parser() -> argparse.ArgumentParser:
    from fvla.train.config import NAMED

    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("pretrain", "finetune"):
        p = sub.add_parser(name, help=f"{name} the policy on shards")
        p.add_argument("shards", type=Path, help="a dataset folder (fvla-dataset build)")
        p.add_argument("--out", type=Path, required=True, help="the run folder (resumed if it holds a checkpoint)")
        if name == "finetune":
            p.add_argument("--init", type=Path, required=True, help="the run to start from")
        p.add_argument("--model", default="fisheye-vla", choices=sorted(NAMED), help="a named model configuration")
        add_config_arguments(p, "ModelConfig and TrainConfig")
    b = sub.add_parser("bench", help="handheld pretraining and the ray encoding against robot-only training; JSON")
    b.add_argument("--seeds", type=int, default=3)
    b.add_argument("--pretrain-steps", type=int, default=800)
    b.add_argument("--robot-steps", type=int, default=200)
    b.add_argument("--human-episodes", type=int, default=8)
    b.add_argument("--robot-episodes", type=int, default=9)
    b.add_argument("--draws", type=int, default=8, help="chunks averaged for the expected chunk's error")
    b.add_argument("--seconds", type=float, default=6.0)
    b.add_argument("--cache", type=Path, default=Path("out/bench-train"))
    b.add_argument("--plot", type=Path, default=Path("docs/bench-train.png"))
    a = sub.add_parser("bench-ablations", help="the paper's interface ablations as offline endpoint error; JSON")
    a.add_argument("--seeds", type=int, default=3)
    a.add_argument("--steps", type=int, default=300, help="robot training steps per configuration")
    a.add_argument("--draws", type=int, default=4, help="chunks averaged for the expected chunk's error")
    a.add_argument("--configs", default=",".join(NAMED), help="named configurations, comma-separated")
    a.add_argument("--cache", type=Path, default=Path("out/bench-train"), help="shared with fvla-train bench")
    d = sub.add_parser("diagnose", help="the placement diagnostic: where local crops help, measured by re-rendering")
    d.add_argument("shards", type=Path, help="a dataset folder (fvla-dataset build) with a validation split")
    d.add_argument("--work", type=Path, required=True, help="the work folder the dataset was built from (its frames)")
    d.add_argument("--camera", type=Path, required=True, help="the dataset's camera.json")
    d.add_argument("--out", type=Path, required=True, help="the study's folder: windows, policy, placement.*")
    add_config_arguments(d, "DiagnoseConfig, ModelConfig and TrainConfig")
    db = sub.add_parser("diagnose-bench", help="the placement diagnostic on a synthetic world made for it; JSON")
    db.add_argument("--episodes", type=int, default=12)
    db.add_argument("--seconds", type=float, default=6.0)
    db.add_argument("--steps", type=int, default=1600, help="the diagnostic policy's training steps")
    db.add_argument("--cache", type=Path, default=Path("out/bench-placement"))
    db.add_argument("--report", type=Path, default=Path("docs"), help="where placement.{md,png,json} are copied")
    dp = sub.add_parser("deploy", help="run a policy on arms (or the simulated rig) at 30 Hz, recorded as a robot episode")
    dp.add_argument("--policy", required=True, help="a fine-tuned run folder, or 'reach' (scripted, simulation only)")
    dp.add_argument("--robot", default="sim", help="sim, or flexiv:ARM=SERIAL,ARM=SERIAL")
    dp.add_argument("--source", default="0", help="real robot: the camera (device index, /dev/videoN) or a recorded video")
    dp.add_argument("--arms", type=Path, help="real robot: arms.json (fvla-calibrate arms)")
    dp.add_argument("--camera", type=Path, help="real robot: camera.json")
    dp.add_argument("--workspace", type=Path, help="real robot: each arm's box in its base frame (workspace.json)")
    dp.add_argument("--out", type=Path, required=True, help="the rollout's folder (rollout.mp4, .mcap, episodes.csv)")
    dp.add_argument("--stall-after", type=float, help="simulation: the camera stops delivering after this many seconds")
    add_config_arguments(dp, "DeployConfig")
    dpb = sub.add_parser("deploy-bench", help="the loop's rate and latency breakdown in real time; JSON")
    dpb.add_argument("--seconds", type=float, default=10.0)
    dpb.add_argument("--scale", type=float, default=1.0, help="the camera's resolution against 1944²")
    e = sub.add_parser("eval", help="endpoint error on a split, with a bootstrap interval")
    e.add_argument("run", type=Path)
    e.add_argument("shards", type=Path)
    e.add_argument("--split", default="val")
    e.add_argument("--chunk-samples", type=int, default=1,
                   help="average this many drawn chunks (the expected chunk); 1: one draw, as deployed")
    return parser


def run(args: argparse.Namespace) -> None:
    if args.command == "bench":
        from fvla.train.bench import main_bench

        main_bench(args.seeds, args.pretrain_steps, args.robot_steps, args.human_episodes, args.robot_episodes,
                   args.seconds, args.cache, args.plot, args.draws)
        return
    if args.command == "bench-ablations":
        from fvla.train.bench_ablations import main_bench_ablations

        main_bench_ablations(args.seeds, args.steps, args.cache, args.draws,
                             names=tuple(n.strip() for n in args.configs.split(",") if n.strip()))
        return
    if args.command == "deploy-bench":
        from fvla.train.deploy.bench import main_bench as deploy_bench

        deploy_bench(args.seconds, args.scale)
        return
    if args.command == "deploy":
        from fvla.config import load_config
        from fvla.train.deploy.config import DeployConfig
        from fvla.train.deploy.session import deploy_robot, deploy_sim

        config = load_config(DeployConfig, args.config, args.set)
        log = lambda m: print(f"{PROG}: {m}", flush=True)  # noqa: E731
        if args.robot == "sim":
            summary = deploy_sim(args.policy, config, args.out, stall_after_s=args.stall_after, log=log)
        else:
            if not args.robot.startswith("flexiv:"):
                raise FvlaError(f"--robot {args.robot!r}: use sim or flexiv:ARM=SERIAL,ARM=SERIAL")
            if not (args.arms and args.camera and args.workspace):
                raise FvlaError("a real robot needs --arms arms.json, --camera camera.json and --workspace workspace.json")
            summary = deploy_robot(args.policy, args.robot, args.source, args.arms, args.camera, args.workspace,
                                   config, args.out, log)
        print(f"{PROG}: {json.dumps(summary)}")
        return
    if args.command == "diagnose-bench":
        from fvla.train.placement.bench import main_bench as placement_bench

        placement_bench(args.cache, args.report, args.episodes, args.seconds, args.steps)
        return
    if args.command == "diagnose":
        from fvla.calibrate.camera import load_camera
        from fvla.train.config import ModelConfig, TrainConfig
        from fvla.train.placement.config import DiagnoseConfig
        from fvla.train.placement.diagnose import diagnose

        study, model_config, train_config = load_configs((DiagnoseConfig, ModelConfig, TrainConfig), args.config, args.set)
        result = diagnose(args.shards, args.work, load_camera(args.camera), args.out, study, model_config, train_config,
                          log=lambda m: print(f"{PROG}: {m}", flush=True))
        print(f"{PROG}: {json.dumps({'bench': 'placement', 'contrasts': result['contrasts']})}")
        return
    if args.command == "eval":
        from fvla.train.evaluate import evaluate

        print(f"{PROG}: {json.dumps(evaluate(args.run, args.shards, args.split, chunk_samples=args.chunk_samples))}")
        return
    from fvla.dataset.manifest import read_manifest
    from fvla.train.config import NAMED, ModelConfig, TrainConfig
    from fvla.train.trainer import train

    model_defaults, train_config = load_configs((ModelConfig, TrainConfig), args.config, args.set)
    named = NAMED[args.model]
    unmet = named.unmet(read_manifest(args.shards))
    if unmet:
        raise FvlaError(f"{args.shards}: --model {args.model} needs shards built with {', '.join(unmet)}; "
                        "rebuild them with fvla-dataset run|build --set NAME=VALUE")
    changed = {k: v for k, v in model_defaults.__dict__.items() if v != getattr(ModelConfig(), k)}
    model_config = replace(named.model, **changed)
    init = getattr(args, "init", None)
    if init is not None and not init.exists():
        raise FvlaError(f"{init}: no such run to fine-tune from")
    summary = train(args.shards, args.out, model_config, train_config, init,
                    log=lambda m: print(f"{PROG}: {m}", flush=True))
    print(f"{PROG}: {json.dumps({k: v for k, v in summary.items() if k != 'losses'})}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
