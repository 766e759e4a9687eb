"""``fvla-train deploy``: a policy, a robot and a camera wired into the control loop.

The policy is a trained run (its EMA weights; observations rendered with the settings its shards
were rendered with and normalised with their robot statistics; its arm slots are the arms' names)
or a scripted one (``reach``: each tool point 10 cm toward the other and 5 cm up, the demo's).
The robot is the simulated bimanual arm of :mod:`.sim` with its rendered fisheye, or Flexiv Rizon
arms (:mod:`.flexiv`) with a UVC camera or a recorded episode played back in real time.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from fvla.calibrate.arms import ArmMount, load_arms
from fvla.calibrate.camera import FisheyeCamera, load_camera
from fvla.dataset.config import LoaderConfig
from fvla.dataset.manifest import check_calibration, read_manifest
from fvla.dataset.stats import Normaliser
from fvla.errors import FvlaError
from fvla.files import read_json
from fvla.render.config import RenderConfig
from fvla.train.deploy.config import DeployConfig
from fvla.train.deploy.inference import PolicyFn
from fvla.train.deploy.loop import run_loop
from fvla.train.deploy.observe import ObservationBuilder
from fvla.train.deploy.robot import Camera, Clock, LatestFrameCamera, Robot, WallClock
from fvla.train.deploy.safety import SafetyFilter, Workspace, load_workspaces
from fvla.train.deploy.scripted import ReachPolicy
from fvla.train.deploy.sim import SimCamera, SimClock, SimConfig, SimRig, SimRobot


@dataclass(frozen=True)
class PolicySetup:
    fn: PolicyFn  # picklable: on a robot it runs in its own process
    slots: list[str]  # the arms, in the actions' slot order
    mode: str  # the actions' anchoring (relative or per_step)
    render_config: RenderConfig
    normaliser: Normaliser
    instruction: str


class TrainedPolicy:
    """A trained run's EMA policy as a picklable callable: the weights load in whichever process
    runs it (:mod:`.inference`), and chunks come out in the robot's units."""

    def __init__(self, run: Path, normaliser: Normaliser, seed: int = 0) -> None:
        self.run, self.normaliser, self.seed = run, normaliser, seed
        self.policy, self.generator = None, None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "policy": None, "generator": None}

    def load(self) -> None:
        from fvla.train.trainer import load_policy

        if self.policy is None:
            self.policy = load_policy(self.run)
            self.generator = torch.Generator().manual_seed(self.seed)

    def __call__(self, batch: dict, tcps: dict) -> np.ndarray:
        self.load()
        with torch.no_grad():
            actions = self.policy.sample_actions(batch, self.generator)[0].numpy()
        return self.normaliser.unnormalise("robot", "actions", actions)


def run_manifest(run: str | Path) -> tuple[Path, dict]:
    """The shards a training run learnt from, and their manifest."""
    from fvla.train.trainer import RUN

    run = Path(run)
    shards = Path(read_json(run / RUN, f"{run}: not a training run (no {RUN}); train one with fvla-train")["shards"])
    return shards, read_manifest(shards)


def trained_policy(run: str | Path, camera: FisheyeCamera, config: DeployConfig = DeployConfig(),
                   seed: int = 0) -> PolicySetup:
    run = Path(run)
    shards, manifest = run_manifest(run)
    check_calibration(manifest, camera, str(shards))
    # A chunk's steps are played one per control period: at another rate every motion would
    # run faster or slower than the demonstrations it was learnt from.
    trained_hz = manifest["layout"].get("action_rate_hz", 0.0)
    if trained_hz and abs(trained_hz - config.rate_hz) > 1e-6 * trained_hz:
        raise FvlaError(f"{run} learnt chunks of {trained_hz:g} Hz steps, the loop runs at rate_hz={config.rate_hz:g}: "
                        f"set rate_hz={trained_hz:g} (or rebuild the shards with action_rate_hz={config.rate_hz:g})")
    if "robot" not in manifest["stats"]:
        raise FvlaError(f"{shards}: no robot samples, so no robot statistics to act with; fine-tune on robot "
                        "shards (fvla-train finetune) and deploy that run")
    normaliser = Normaliser(manifest["stats"], LoaderConfig().normalisation)
    robot_episodes = [e for e in manifest["episodes"].values() if e["domain"] == "robot"]
    prompt = config.instruction or (robot_episodes[0]["instruction"] if robot_episodes else "")
    return PolicySetup(TrainedPolicy(run, normaliser, seed), list(manifest["layout"]["slots"]),
                       manifest["layout"]["action_mode"], RenderConfig(**manifest["render_config"]), normaliser, prompt)


def policy_rig(run: str | Path) -> tuple[FisheyeCamera, tuple[str, str]]:
    """The camera a run's shards were built with and its two arm slots."""
    shards, manifest = run_manifest(run)
    slots = tuple(manifest["layout"]["slots"])
    if len(slots) != 2:
        raise FvlaError(f"{shards}: the simulated rig has two arms, the policy {len(slots)} slot(s)")
    return FisheyeCamera.from_dict(manifest["camera"]), slots


def reach_policy(mounts: dict[str, ArmMount], tcps: dict[str, np.ndarray], config: DeployConfig) -> PolicySetup:
    slots = list(mounts)
    centre = np.mean([t[:3, 3] for t in tcps.values()], axis=0)
    goals = {a: tcps[a][:3, 3] + 0.1 * (centre - tcps[a][:3, 3]) / max(np.linalg.norm(centre - tcps[a][:3, 3]), 1e-9)
             + np.array([0.0, 0.0, -0.05]) for a in slots}
    return PolicySetup(ReachPolicy(goals, slots, period_s=config.period_s), slots, "relative", RenderConfig(),
                       Normaliser({}, "none"), config.instruction or "reach")


def operator_stop() -> tuple[Callable[[], bool], Callable[[], None]]:
    """'q' or Esc on the terminal stops the rollout (when there is a terminal)."""
    if not sys.stdin.isatty():
        return (lambda: False), (lambda: None)
    from fvla.collect.capture import TerminalKeys

    keys = TerminalKeys()
    pressed = []

    def stop() -> bool:
        key = keys()
        if key in ("q", "\x1b"):
            pressed.append(key)
        return bool(pressed)

    return stop, keys.close


def run_session(setup: PolicySetup, robot: Robot, camera: Camera, clock: Clock, fisheye: FisheyeCamera,
                mounts: dict[str, ArmMount], workspaces: dict[str, Workspace], config: DeployConfig,
                out: Path | None, realtime: bool, log: Callable[[str], None]) -> dict:
    missing = [a for a in setup.slots if a not in workspaces]
    if missing:
        raise FvlaError(f"no workspace box for arm(s) {', '.join(missing)}; every arm needs one")
    builder = ObservationBuilder(fisheye, setup.render_config, mounts, setup.slots, setup.normaliser,
                                 setup.instruction, config)
    safety = SafetyFilter(config, workspaces, mounts)
    stop, release = operator_stop() if realtime else ((lambda: False), (lambda: None))
    try:
        return run_loop(setup.fn, robot, camera, clock, builder, safety, config, setup.mode, out, realtime, stop, log)
    finally:
        release()
        camera.close()
        robot.close()


def deploy_sim(policy: str, config: DeployConfig = DeployConfig(), out: Path | None = None,
               sim: SimConfig = SimConfig(), stall_after_s: float | None = None,
               log: Callable[[str], None] = lambda m: None) -> dict:
    """A rollout in the simulated rig (virtual time): ``policy`` is ``reach`` or a run folder.
    A trained policy sees the world through the camera its data was built with, at that size,
    and the rig's arms take its arm slots' names: a dry run of the user's own policy."""
    if policy == "reach":
        rig = SimRig(sim)
        setup = reach_policy(rig.mounts, {a: rig.tcp_in_camera(a, rig.pose[a]) for a in rig.mounts}, config)
    else:
        camera, slots = policy_rig(policy)
        rig = SimRig(replace(sim, scale=1.0), camera, slots)
        setup = trained_policy(policy, rig.camera, config)
    robot = SimRobot(rig)
    return run_session(setup, robot, SimCamera(rig, stall_after_s), SimClock(rig), rig.camera, rig.mounts,
                       rig.workspaces(), config, out, realtime=False, log=log)


def parse_flexiv(spec: str) -> dict[str, str]:
    """``flexiv:left=Rizon4-XXXXXX,right=Rizon4-YYYYYY`` -> serial per arm."""
    try:
        pairs = dict(item.split("=", 1) for item in spec.split(":", 1)[1].split(","))
    except (IndexError, ValueError):
        raise FvlaError(f"--robot {spec!r}: give flexiv:ARM=SERIAL,ARM=SERIAL") from None
    return {arm.strip(): serial.strip() for arm, serial in pairs.items()}


def deploy_robot(policy: str, robot_spec: str, source: str, arms: Path, camera_json: Path, workspace: Path,
                 config: DeployConfig = DeployConfig(), out: Path | None = None,
                 log: Callable[[str], None] = lambda m: None) -> dict:
    """A rollout on real arms in real time."""
    from fvla.collect.capture import CaptureConfig, open_source
    from fvla.train.deploy.flexiv import FlexivArms

    if not robot_spec.startswith("flexiv:"):
        raise FvlaError(f"--robot {robot_spec!r}: use sim or flexiv:ARM=SERIAL,ARM=SERIAL")
    fisheye, mounts = load_camera(camera_json), load_arms(arms)
    setup = trained_policy(policy, fisheye, config) if policy != "reach" else None
    if setup is None:
        raise FvlaError("the scripted reach policy runs in simulation only (--robot sim)")
    workspaces = load_workspaces(workspace, setup.slots)
    serials = parse_flexiv(robot_spec)
    robot = FlexivArms(serials)
    camera = LatestFrameCamera(open_source(source, CaptureConfig()))
    return run_session(setup, robot, camera, WallClock(config.spin_wait), fisheye, mounts, workspaces, config, out, True, log)
