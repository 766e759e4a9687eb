"""The control loop: at ``rate_hz``, read the camera and the arms, check the watchdog, hand a new
observation to the policy whenever it is free (on a robot the policy runs in its own process,
:mod:`.inference`), take the
target for this tick from the time-stamped chunks, make it safe, send it, and record it.

Per tick: ``capture`` (the camera read), ``observe`` (the observation: tracking, ``render`` (the
renderer's views and rays), state, batch), ``send`` (the safety filter and the robot's send) on
the control thread, ``inference`` (one chunk, in the policy's process) off it; their latencies
end in the summary as percentiles. The rollout is written as a robot episode: ``rollout.mp4`` with
its ``frames.csv``, ``rollout.mcap`` (the commanded end-effector poses and gripper commands) and
``episodes.csv``, a raw folder that ``fvla-dataset run`` accepts, so a deployment is also data.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from pathlib import Path
from typing import Callable

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.arms import save_arms
from fvla.collect.recording import RobotRecordingWriter
from fvla.collect.video import VideoWriter
from fvla.dataset.actions import ACTION_PER_SLOT, chunk_poses
from fvla.files import write_csv_atomic
from fvla.threads import one_thread
from fvla.train.deploy.chunks import Chunk, ChunkScheduler
from fvla.train.deploy.config import DeployConfig
from fvla.train.deploy.inference import InlineInference, PolicyError, PolicyFn, ProcessInference
from fvla.train.deploy.observe import ObservationBuilder
from fvla.train.deploy.robot import Camera, Clock, Robot
from fvla.train.deploy.safety import SafetyFilter, Watchdog

def chunk_from_actions(actions: np.ndarray, tcps: dict[str, np.ndarray], slots: list[str], t_obs_ns: int,
                       period_ns: int, mode: str) -> Chunk:
    """(H, 14) raw actions relative to the observation's tool points -> targets per step."""
    per_slot = {arm: chunk_poses(tcps[arm], actions[:, k * ACTION_PER_SLOT:k * ACTION_PER_SLOT + 6].astype(np.float64), mode)
                for k, arm in enumerate(slots)}
    steps = tuple({arm: (per_slot[arm][j], float(actions[j, k * ACTION_PER_SLOT + 6])) for k, arm in enumerate(slots)}
                  for j in range(len(actions)))
    return Chunk(t_obs_ns, period_ns, steps)


def percentiles(values_s: list[float]) -> dict:
    if not values_s:
        return {"count": 0}
    v = np.array(values_s) * 1000
    return {"count": len(v), "min_ms": round(float(v.min()), 3), "p50_ms": round(float(np.percentile(v, 50)), 3),
            "p90_ms": round(float(np.percentile(v, 90)), 3), "p99_ms": round(float(np.percentile(v, 99)), 3),
            "max_ms": round(float(v.max()), 3)}


def run_loop(policy: PolicyFn, robot: Robot, camera: Camera, clock: Clock, builder: ObservationBuilder,
             safety: SafetyFilter, config: DeployConfig, mode: str = "relative", out: Path | None = None,
             realtime: bool = False, stop_requested: Callable[[], bool] = lambda: False,
             log: Callable[[str], None] = lambda m: None) -> dict:
    period_ns = int(round(config.period_s * 1e9))
    watchdog = Watchdog(config)
    scheduler = ChunkScheduler(config.blend_steps)
    latency: dict[str, list[float]] = {"capture": [], "observe": [], "render": [], "inference": [], "send": [],
                                      "control": []}
    for arm, s in robot.read().items():
        safety.start(arm, s.T_base_ee, s.gripper)
    inference = ProcessInference(policy, config.inference_threads) if realtime else InlineInference(policy, clock)
    with ExitStack() as writers:  # committed when the rollout ends, discarded if the loop raises
        # The control thread's small matrix products and remaps are fastest on one thread; more
        # only fight the policy for the cores (a 224² map went from 10 to 0.2 ms here).
        writers.enter_context(one_thread())
        writers.callback(inference.close)
        recording = None
        if out is not None:
            recording = writers.enter_context(RobotRecordingWriter(
                out / "rollout.mcap", list(robot.arms), builder.renderer.camera,
                T_cam_base={a: m.T_cam_base for a, m in builder.mounts.items()}))
        video, written_ns = None, None
        t0 = clock.now_ns()
        tick, sent, last_frame_ns, reason, stopped_at = 0, 0, None, "duration", None
        try:
            while True:
                clock.sleep_until(t0 + tick * period_ns)
                now, work = clock.now_ns(), time.perf_counter()
                if now - t0 >= config.duration_s * 1e9:
                    break
                if stop_requested():
                    reason = "operator stop"
                    break
                w = time.perf_counter()
                image, frame_ns = camera.read()
                latency["capture"].append(time.perf_counter() - w)
                states = robot.read()
                why, result = watchdog.check(now, frame_ns, {a: s.t_ns for a, s in states.items()}), None
                if why is None:
                    try:
                        result = inference.poll(now)
                    except PolicyError as exc:
                        why = f"policy failed: {exc}"
                if why is not None:
                    reason = why
                    break
                if result is not None:
                    actions, tcps, t_obs, took = result
                    latency["inference"].append(took)
                    scheduler.add(chunk_from_actions(actions, tcps, builder.slots, t_obs, period_ns, mode), now)
                if not inference.busy and frame_ns != last_frame_ns:
                    w = time.perf_counter()
                    batch, tcps = builder(image, frame_ns, states)
                    latency["observe"].append(time.perf_counter() - w)
                    latency["render"].append(builder.render_s)
                    try:
                        inference.submit(batch, tcps, frame_ns)
                    except PolicyError as exc:
                        reason = f"policy failed: {exc}"
                        break
                    last_frame_ns = frame_ns
                target = scheduler.target(now)
                if target is not None:
                    w = time.perf_counter()
                    safe = safety({a: (se3.invert(builder.mounts[a].T_cam_base) @ T @ se3.invert(builder.mounts[a].T_ee_gripper), g)
                                   for a, (T, g) in target.items()})
                    robot.send(safe)
                    latency["send"].append(time.perf_counter() - w)
                    sent += 1
                    if recording is not None:
                        for a, (T, g) in safe.items():
                            recording.pose(a, now, T)
                            recording.gripper(a, now, g)
                if out is not None and frame_ns is not None and frame_ns != written_ns:
                    if video is None:
                        video = writers.enter_context(VideoWriter(out / "rollout.mp4", image.shape[1], image.shape[0],
                                                                  config.rate_hz))
                    video.write(image, frame_ns)
                    written_ns = frame_ns
                latency["control"].append(time.perf_counter() - work)  # the control thread's own work
                tick = max(tick + 1, (clock.now_ns() - t0) // period_ns + 1)  # an overrun skips the ticks it missed
        finally:
            if reason != "duration":
                robot.stop()
                stopped_at = clock.now_ns()
            ended = clock.now_ns()  # before the policy's process is shut down
    elapsed = (ended - t0) * 1e-9
    if out is not None:  # a raw folder with its rig: fvla-dataset run OUT --camera OUT/camera.json --arms OUT/arms.json
        write_csv_atomic(out / "episodes.csv", ["episode", "instruction", "domain"],
                         [["rollout", builder.instruction, "robot"]])
        builder.renderer.camera.save(out / "camera.json")
        save_arms(out / "arms.json", builder.mounts)
    summary = {"reason": reason, "ticks": tick, "sent": sent, "seconds": round(elapsed, 3),
               "achieved_hz": round(tick / elapsed, 2) if elapsed > 0 else 0.0,
               "stale_steps_dropped": scheduler.dropped, "clamps": dict(safety.counts),
               "latency": {k: percentiles(v) for k, v in latency.items()},
               "stopped_after_s": None if stopped_at is None else round((stopped_at - t0) * 1e-9, 4)}
    log(f"rollout ended ({reason}) after {summary['seconds']} s, {sent} targets sent")
    return summary
