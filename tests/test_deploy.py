"""The deployment loop in the simulated rig: a scripted policy reaches its targets, adversarial
actions are clamped and never leave the workspace, a stalled camera or a failing policy stops the
arms within two control periods, chunks are timed and blended, the rollout is a robot episode."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fvla.calibrate import se3
from fvla.collect.raw import scan_raw
from fvla.collect.recording import read_robot_recording
from fvla.dataset.stats import Normaliser
from fvla.render.config import RenderConfig
from fvla.train.deploy.chunks import Chunk, ChunkScheduler
from fvla.train.deploy.config import DeployConfig
from fvla.train.deploy.observe import KalmanLead
from fvla.train.deploy.scripted import WildPolicy
from fvla.train.deploy.session import PolicySetup, deploy_sim, reach_policy, run_session
from fvla.train.deploy.sim import SimCamera, SimClock, SimRig, SimRobot


class LoggingRobot(SimRobot):
    def __init__(self, rig):
        super().__init__(rig)
        self.sent = []

    def send(self, targets):
        self.sent.append({a: (T.copy(), g) for a, (T, g) in targets.items()})
        super().send(targets)


def session(policy_setup, rig, config, robot=None, **camera):
    robot = robot or SimRobot(rig)
    return run_session(policy_setup, robot, SimCamera(rig, **camera), SimClock(rig), rig.camera, rig.mounts,
                       rig.workspaces(), config, None, realtime=False, log=lambda m: None)


def test_a_scripted_reach_gets_there_and_the_rollout_is_a_robot_episode(tmp_path):
    config = DeployConfig(duration_s=3.0)
    summary = deploy_sim("reach", config, tmp_path / "roll")
    assert summary["reason"] == "duration" and summary["sent"] > 80 and summary["achieved_hz"] == 30.0
    rig = SimRig()
    tcps = {a: rig.tcp_in_camera(a, rig.pose[a]) for a in rig.mounts}
    goals = reach_policy(rig.mounts, tcps, config).fn.goals
    recording = read_robot_recording(tmp_path / "roll" / "rollout.mcap")
    for arm, goal in goals.items():
        T_base_ee = recording.poses[arm].T_base_ee[-1]
        reached = rig.tcp_in_camera(arm, T_base_ee)[:3, 3]
        assert np.linalg.norm(reached - goal) < 0.005  # the last command sits on the goal
    scan = scan_raw(tmp_path / "roll")
    assert [v.episode for v in scan.videos] == ["rollout"] and scan.videos[0].robot_log is not None
    assert (tmp_path / "roll" / "rollout.frames.csv").exists() and not scan.ignored
    for part in ("render", "control", "inference"):
        assert summary["latency"][part]["count"] > 0


def test_adversarial_actions_are_clamped_and_never_leave_the_workspace():
    rig = SimRig()
    robot = LoggingRobot(rig)
    config = DeployConfig(duration_s=2.0)
    slots = list(rig.mounts)
    wild = PolicySetup(WildPolicy(slots), slots, "relative", RenderConfig(), Normaliser({}, "none"), "chaos")
    summary = session(wild, rig, config, robot)
    assert summary["reason"] == "duration" and len(robot.sent) > 50
    boxes = rig.workspaces()
    dt = config.period_s
    previous = None
    for targets in robot.sent:
        for arm, (T, g) in targets.items():
            assert boxes[arm].contains(T[:3, 3]) and 0.0 <= g <= 1.0
            if previous is not None:
                T0, g0 = previous[arm]
                assert np.linalg.norm(T[:3, 3] - T0[:3, 3]) <= config.max_speed_mps * dt * (1 + 1e-6)
                assert np.degrees(np.linalg.norm(se3.rotvec_from_rotation(T[:3, :3] @ T0[:3, :3].T))) <= \
                    config.max_angular_speed_dps * dt * (1 + 1e-6)
                assert abs(g - g0) <= config.max_gripper_rate * dt + 1e-9
        tcp = [rig.tcp_in_camera(a, T)[:3, 3] for a, (T, _) in targets.items()]
        assert np.linalg.norm(tcp[0] - tcp[1]) >= config.min_gripper_distance_m - 1e-9
        previous = targets
    for kind in ("speed", "rotation", "gripper_rate"):
        assert summary["clamps"][kind] > 0, summary["clamps"]


def test_two_arms_driven_together_stop_short_of_the_minimum_distance():
    rig = SimRig()
    robot = LoggingRobot(rig)
    config = DeployConfig(duration_s=3.0, min_gripper_distance_m=0.25)
    tcps = {a: rig.tcp_in_camera(a, rig.pose[a]) for a in rig.mounts}
    setup = reach_policy(rig.mounts, tcps, config)
    middle = np.mean([t[:3, 3] for t in tcps.values()], axis=0)
    setup.fn.goals = {a: middle for a in setup.slots}  # both at one point
    summary = session(setup, rig, config, robot)
    assert summary["clamps"]["min_distance"] > 0
    final = [rig.tcp_in_camera(a, rig.pose[a])[:3, 3] for a in rig.mounts]
    assert np.linalg.norm(final[0] - final[1]) >= 0.25 - 1e-6


def test_a_stalled_camera_or_a_failing_policy_stops_the_arms_within_two_periods():
    config = DeployConfig(duration_s=3.0)
    rig = SimRig()
    tcps = {a: rig.tcp_in_camera(a, rig.pose[a]) for a in rig.mounts}
    summary = session(reach_policy(rig.mounts, tcps, config), rig, config, stall_after_s=1.0)
    assert summary["reason"] == "camera frames stale"
    assert 1.0 <= summary["stopped_after_s"] <= 1.0 + 2 * config.period_s + 1e-4  # (reported to 0.1 ms)
    held = {a: T.copy() for a, T in rig.pose.items()}
    rig.advance(0.5)  # stopped arms hold where they were
    for a in held:
        np.testing.assert_allclose(rig.pose[a], held[a], atol=1e-9)

    def broken(batch, tcps):
        raise RuntimeError("CUDA error: device-side assert")

    rig = SimRig()
    slots = list(rig.mounts)
    summary = session(PolicySetup(broken, slots, "relative", RenderConfig(), Normaliser({}, "none"), "x"), rig, config)
    assert summary["reason"].startswith("policy failed: RuntimeError: CUDA error")
    assert summary["stopped_after_s"] <= 2 * config.period_s + 1e-4


def test_chunks_are_timed_by_their_observation_drop_stale_steps_and_blend_without_jumps():
    period = 33_333_333
    pose = lambda x: se3.transform(np.eye(3), [x, 0.0, 0.5])  # noqa: E731
    old = Chunk(0, period, tuple({"a": (pose(0.0 + 0.01 * k), 1.0)} for k in range(1, 31)))
    new = Chunk(5 * period, period, tuple({"a": (pose(0.2 + 0.01 * k), 0.0)} for k in range(1, 31)))
    scheduler = ChunkScheduler(blend_steps=4)
    scheduler.add(old, 0)
    assert scheduler.target(3 * period)["a"][0][0, 3] == pytest.approx(0.03)  # step 3 is for t_obs + 3 periods
    scheduler.add(new, 9 * period)  # arrives 4 periods after its observation
    assert scheduler.dropped == 3  # steps 1..3 of it were already in the past
    xs = [scheduler.target(t * period)["a"][0][0, 3] for t in range(9, 16)]
    assert xs[-1] == pytest.approx(0.2 + 0.01 * 10) and xs[0] < xs[-1]
    assert xs[0] == pytest.approx(0.8 * 0.09 + 0.2 * 0.24)  # one fifth of the way at the first tick
    assert scheduler.target(5 * period + 31 * period) is None  # the newest chunk ran out: hold


def test_the_kalman_lead_recovers_a_constant_velocity():
    rig = SimRig()
    lead = KalmanLead(rig.camera, RenderConfig(), accel_sigma=2.0)
    v = np.array([0.1, -0.05, 0.02])
    for k in range(40):
        lead.update(k * 33_333_333, np.array([0.0, 0.1, 0.5]) + v * k / 30)
    np.testing.assert_allclose(lead.kf.x[3:], v, atol=0.003)


def test_the_deploy_command_runs_the_simulation_and_refuses_bad_arguments(tmp_path, capsys):
    from fvla.train.cli import main

    assert main(["deploy", "--robot", "sim", "--policy", "reach", "--out", str(tmp_path / "r"),
                 "--set", "duration_s=0.5"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1].split(": ", 1)[1])
    assert summary["reason"] == "duration"
    assert main(["deploy", "--robot", "ur5", "--policy", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "use sim or flexiv" in capsys.readouterr().err
    assert main(["deploy", "--robot", "sim", "--policy", str(tmp_path), "--out", str(tmp_path / "y")]) == 2
    assert "not a training run" in capsys.readouterr().err


class Broken:
    """Fails on its second chunk, in whichever process runs it."""

    def __init__(self):
        self.calls = 0

    def __call__(self, batch, tcps):
        self.calls += 1
        if self.calls > 1:
            raise RuntimeError("CUDA error: device-side assert")
        return np.zeros((30, 14), np.float32)


class Stuck:
    """Never answers."""

    def __call__(self, batch, tcps):
        import time

        time.sleep(600)


class Unloadable:
    def load(self):
        raise FileNotFoundError("ema.pt")

    def __call__(self, batch, tcps):
        return np.zeros((30, 14), np.float32)


def observation(rig):
    from fvla.train.deploy.observe import ObservationBuilder

    builder = ObservationBuilder(rig.camera, RenderConfig(), rig.mounts, list(rig.mounts), Normaliser({}, "none"),
                                 "x", DeployConfig())
    return builder(rig.render(), 1_000_000_000, SimRobot(rig).read())


def wait_for(inference, timeout_s=60.0):
    import time

    deadline = time.time() + timeout_s
    while time.time() < deadline:
        result = inference.poll(time.time_ns())
        if result is not None:
            return result
        time.sleep(0.005)
    raise AssertionError("no chunk from the policy process")


def test_the_policy_process_answers_like_the_policy_and_reports_its_failures():
    import os
    import signal

    from fvla.errors import FvlaError
    from fvla.train.deploy.inference import PolicyError, ProcessInference

    rig = SimRig()
    batch, tcps = observation(rig)
    reach = reach_policy(rig.mounts, tcps, DeployConfig()).fn
    inference = ProcessInference(reach, threads=1)
    try:
        for t_obs in (1, 2):  # the second batch reuses the shared block
            inference.submit(batch, tcps, t_obs)
            assert inference.busy
            actions, got_tcps, got_t, took = wait_for(inference)
            assert got_t == t_obs and took >= 0 and not inference.busy
            np.testing.assert_array_equal(actions, reach(batch, tcps))
    finally:
        inference.close()

    inference = ProcessInference(Broken(), threads=1)
    try:
        inference.submit(batch, tcps, 1)
        wait_for(inference)
        inference.submit(batch, tcps, 2)
        with pytest.raises(PolicyError, match="RuntimeError: CUDA error"):
            wait_for(inference)
    finally:
        inference.close()

    inference = ProcessInference(Stuck(), threads=1)  # killed mid-chunk, so it cannot answer first
    try:
        inference.submit(batch, tcps, 1)
        os.kill(inference.process.pid, signal.SIGKILL)
        with pytest.raises(PolicyError, match="died"):
            wait_for(inference)
    finally:
        inference.close()

    with pytest.raises(FvlaError, match="failed to load: FileNotFoundError: ema.pt"):
        ProcessInference(Unloadable(), threads=1)


def test_a_real_time_rollout_runs_the_policy_in_its_own_process():
    from fvla.train.deploy.robot import WallClock

    from fvla.train.deploy.bench import RealTimeSimRobot, ReplayCamera

    import time

    config = DeployConfig(duration_s=1.5, inference_threads=1)
    rig = SimRig()
    tcps = {a: rig.tcp_in_camera(a, rig.pose[a]) for a in rig.mounts}
    start = {a: T[:3, 3].copy() for a, T in tcps.items()}
    setup = reach_policy(rig.mounts, tcps, config)
    rig.t_ns = time.time_ns()
    summary = run_session(setup, RealTimeSimRobot(rig), ReplayCamera(rig.render(), 30.0), WallClock(), rig.camera,
                          rig.mounts, rig.workspaces(), config, None, realtime=True, log=lambda m: None)
    assert summary["reason"] == "duration"
    assert summary["latency"]["inference"]["count"] >= 10 and summary["sent"] >= 30
    assert summary["achieved_hz"] >= 25.0  # two busy test workers may share these cores
    moved = [np.linalg.norm(rig.tcp_in_camera(a, rig.pose[a])[:3, 3] - start[a]) for a in rig.mounts]
    assert min(moved) > 0.05  # on the way to the goals 10 cm off

    rig = SimRig()
    slots = list(rig.mounts)
    rig.t_ns = time.time_ns()
    summary = run_session(PolicySetup(Broken(), slots, "relative", RenderConfig(), Normaliser({}, "none"), "x"),
                          RealTimeSimRobot(rig), ReplayCamera(rig.render(), 30.0), WallClock(), rig.camera,
                          rig.mounts, rig.workspaces(), config, None, realtime=True, log=lambda m: None)
    assert summary["reason"] == "policy failed: RuntimeError: CUDA error: device-side assert"


def test_the_wall_clock_waits_for_the_tick_sleeping_or_spinning():
    import time

    from fvla.train.deploy.robot import WallClock

    for clock in (WallClock(), WallClock(spin=True)):
        deadline = time.time_ns() + 20_000_000
        clock.sleep_until(deadline)
        assert clock.now_ns() >= deadline
        start = time.perf_counter()
        clock.sleep_until(deadline - 10**9)  # a tick already past: no wait
        assert time.perf_counter() - start < 0.005
