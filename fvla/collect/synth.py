"""``fvla-collect synth``: recordings of the synthetic world, exactly as a real session writes
them (DESIGN.md's raw folder), with the ground truth beside them.

Layout of ``--out DIR``::

    DIR/handheld/              a raw folder: ep000.mp4, ep000.frames.csv, ep000.objects.csv,
                               episodes.csv, camera.json, left.gripper.json, right.gripper.json,
                               truth/ep000.truth.csv
    DIR/robot/                 ep000.mp4, ep000.frames.csv, ep000.mcap (end-effector poses and
                               gripper commands, 30 Hz), episodes.csv, camera.json, gripper files,
                               truth/ep000.truth.csv, truth/arms.json (T_cam_base and
                               T_ee_gripper per arm; the MCAP holds the flange's pose); with
                               arm_calibration_poses, armcal.mp4/.mcap: the wrists turned in view
    DIR/calibration/aprilgrid/     calib.mp4, calib.frames.csv, target.json, camera.json,
    DIR/calibration/checkerboard/  truth/calib.truth.csv (T_cam_target per frame)
    DIR/calibration/gripper/   calib.mp4 of the first gripper turned before the lens, its nominal
                               <name>.gripper.json, camera.json, truth/<name>.gripper.json (the
                               tags as built) and truth/calib.truth.csv (T_cam_gripper per frame)
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.arms import ArmMount, save_arms
from fvla.calibrate.camera import FisheyeCamera, paper_camera
from fvla.calibrate.gripper import BoxBody, Gripper, Jaw, box_tag_layout, finger_tag_layout
from fvla.calibrate.target import AprilGrid, Checkerboard, Target
from fvla.collect.actors import Arm, HandheldGripper, Occluder
from fvla.collect.furniture import REGIONS_M, Tabletop, printed_box, room
from fvla.collect.motion import HandPlan, Waypoint, grasp_rotation, min_jerk
from fvla.collect.primitives import Box, Ellipsoid, Quad, Shape
from fvla.collect.raw import OBJECTS_COLUMNS, objects_csv
from fvla.collect.recording import RobotRecordingWriter
from fvla.collect.sensor import Sensor, SensorConfig
from fvla.collect.textures import aprilgrid_image, checkerboard_image, clutter_image
from fvla.collect.video import VideoWriter
from fvla.collect.workers import run_recordings
from fvla.collect.world import World
from fvla.errors import FvlaError
from fvla.files import write_csv_atomic, write_text_atomic
from fvla.trackfile import TRACK_COLUMNS

TRUTH_COLUMNS = [*TRACK_COLUMNS, "visible_tags", "visible_ids", "width_m"]  # width_m: the fingers' gap
EPOCH_NS = 1_767_225_600_000_000_000  # 2026-01-01: synthetic sessions start on this day


@dataclass(frozen=True)
class SynthConfig:
    episodes: int = 2
    seconds: float = 0.0  # 0: each episode lasts as long as its task takes
    seed: int = 0
    fps: float = 30.0
    scale: float = 1.0  # image size relative to the camera's (0.33: 640² for quick sessions)
    hands: int = 0  # grippers per episode: 1, 2, or 0 to draw it per episode
    region: str = "R2"  # the paper's placement extent the tool points cover: R1, R2, R3
    camera_height_m: float = 0.65
    peak_speed_min_mps: float = 0.2
    peak_speed_max_mps: float = 0.5
    exposure_s: float = 1.0 / 120.0  # motion blur integrates over this (0: none) ...
    blur_step_px: float = 0.33  # ... at instants this far apart for the fastest tracked point
    # (a pixel apart, the copies, each with a share of an edge pixel's sub-pixel rays, striped
    # the tags, which pupil-apriltags then could not read) ...
    blur_max_instants: int = 16  # ... and at most this many
    occluder_prob: float = 0.5  # per episode: a pole crosses the line of sight to a gripper
    leave_field_prob: float = 0.3  # per hand: it leaves the field of view for a while
    supersample: int = 3  # sub-pixel rays per edge pixel: supersample²
    noise_sigma: float = 2.0
    gain_step: float = 0.15
    crf: int = 18
    preset: str = "superfast"  # x264's speed/size trade-off
    stamp_jitter_s: float = 0.0002  # capture time stamps jitter like a real camera's
    calibration_frames: int = 60  # per target; 0: no calibration recordings
    calibration_targets: str = "aprilgrid,checkerboard"  # which boards to record, comma-separated
    gripper_calibration_frames: int = 0  # a gripper turned before the lens (its tags misplaced)
    tag_misplacement_mm: float = 3.0  # how far the as-built tags sit from the nominal layout
    tag_misplacement_deg: float = 2.0
    robot_episodes: int = 1  # two-arm robot episodes with their MCAP logs
    arm_calibration_poses: int = 0  # > 0: one more robot episode, "armcal", that turns the wrists
    tag_size_m: float = 0.03
    jaw_open_width_m: float = 0.084  # the default grippers' jaw (gripper.json's "jaw")
    jaw_closed_width_m: float = 0.012
    finger_length_m: float = 0.085
    finger_tag_size_m: float = 0.0  # > 0: the default grippers carry a tag this big on each finger
    declare_hand: bool = True  # the handheld gripper.json files declare the grip and hand as occluders ...
    declare_rail: bool = True  # ... and (every gripper.json) the rail the fingers slide on
    # > 0: each hand carries a small light (a sphere this big, a little in front of its tool point)
    # whose colour tells which way the tool point will have moved cue_lead_s later: a world where
    # only the hand's neighbourhood carries the detail a policy needs (the placement diagnostic's)
    cue_radius_m: float = 0.0
    cue_lead_s: float = 1.0
    workers: int = 1  # recordings made at once, each in a forked process (0: one per core); the
    # bytes are the same for any number. Fork only from a process that has started no threads
    # of its own (a library or test process may have: FFmpeg's, Rerun's); fvla-collect synth does

    def sensor(self) -> SensorConfig:
        return SensorConfig(noise_sigma=self.noise_sigma, gain_step=self.gain_step)

    def __post_init__(self) -> None:
        if min(self.episodes, self.robot_episodes, self.calibration_frames, self.gripper_calibration_frames,
               self.workers) < 0 or self.seconds < 0 or self.fps <= 0:
            raise FvlaError("synth: episode and frame counts, workers and seconds must be >= 0, fps > 0")
        if self.region not in REGIONS_M:
            raise FvlaError(f"synth: region must be one of {', '.join(REGIONS_M)}, not {self.region!r}")
        if self.hands not in (0, 1, 2):
            raise FvlaError(f"synth: hands must be 1, 2 or 0 (drawn per episode), not {self.hands}")
        if not self.blur_step_px > 0 or self.blur_max_instants < 1:
            raise FvlaError("synth: blur_step_px must be positive and blur_max_instants at least 1")
        if self.cue_radius_m < 0 or self.cue_lead_s <= 0:
            raise FvlaError("synth: cue_radius_m must be >= 0 and cue_lead_s > 0")
        if not 0.05 <= self.scale <= 4:
            raise FvlaError(f"synth: scale must lie in [0.05, 4], not {self.scale}")
        unknown = {k.strip() for k in self.calibration_targets.split(",")} - {"aprilgrid", "checkerboard", ""}
        if unknown:
            raise FvlaError(f"synth: calibration_targets names {', '.join(sorted(unknown))}; "
                            "use aprilgrid and/or checkerboard")


def scaled_camera(camera: FisheyeCamera, scale: float) -> FisheyeCamera:
    """The same lens on a sensor about ``scale`` times the size (rounded to even sizes, which
    H.264's 4:2:0 needs): focal lengths scale, and the principal point scales about the image
    corner (pixel centres, OpenCV's convention)."""
    if scale == 1.0:
        return camera
    w, h = (2 * int(round(n * scale / 2)) for n in (camera.width, camera.height))  # H.264 4:2:0: even
    sx, sy = w / camera.width, h / camera.height
    (fx, skew, cx), (_, fy, cy) = np.asarray(camera.K, dtype=np.float64)[:2]
    K = [[fx * sx, skew * sx, (cx + 0.5) * sx - 0.5], [0.0, fy * sy, (cy + 0.5) * sy - 0.5],
         [0.0, 0.0, 1.0]]
    return FisheyeCamera(width=w, height=h, K=K, D=list(camera.D), max_fov_deg=camera.max_fov_deg)


# -- episodes ---------------------------------------------------------------------------------

@dataclass
class HeldObject:
    shape_at: Callable[[np.ndarray], Shape]  # T_cam_object -> shape
    T_cam_object: np.ndarray  # where it rests before the grasp
    radius_m: float


@dataclass
class Hand:
    actor: HandheldGripper
    plan: HandPlan
    obj: HeldObject
    grasp_s: float = 0.0
    release_s: float = 0.0
    T_gripper_object: np.ndarray = field(default_factory=lambda: np.eye(4))
    # what the instruction names: the object to pick and where it goes (objects.csv)
    referenced: list[tuple[str, np.ndarray]] = field(default_factory=list)

    def object_pose(self, t_s: float) -> np.ndarray:
        if t_s < self.grasp_s:
            return self.obj.T_cam_object
        if t_s < self.release_s:
            return self.plan.pose(t_s) @ self.T_gripper_object
        return self.plan.pose(self.release_s) @ self.T_gripper_object

    def gap_m(self, t_s: float) -> float:
        jaw = self.actor.gripper.jaw
        gap = jaw.width_m(self.plan.open_fraction(t_s))
        near = np.linalg.norm(self.object_pose(t_s)[:3, 3] - self.plan.pose(t_s)[:3, 3]) < 0.01
        return max(gap, 2 * self.obj.radius_m) if near else gap


def gripper_shapes(actor: HandheldGripper, arm: Arm | None, T_cam_gripper: np.ndarray,
                   gap_m: float) -> tuple[list[Shape], list[Quad]]:
    """A gripper at a pose (held by a hand, or on a robot arm's flange) and its tag plates."""
    shapes, plates = actor.shapes(T_cam_gripper, gap_m)
    if arm is not None:
        centre, half = actor.body_box_gripper()
        flange = T_cam_gripper[:3, :3] @ (centre - [0.0, 0.0, half[2] + 0.01]) + T_cam_gripper[:3, 3]
        shapes += arm.shapes(flange)
    return shapes, plates


@dataclass
class Episode:
    name: str
    instruction: str
    duration_s: float
    hands: list[Hand]
    static: list[Shape]
    occluders: list[Occluder]
    arms: list[Arm] = field(default_factory=list)  # robot episodes: one arm per hand
    cue_radius_m: float = 0.0  # SynthConfig's cue light (0: none)
    cue_lead_s: float = 1.0

    def tool_points(self, t_s: float) -> np.ndarray:
        """(hands, 3) TCP positions at time t: what motion blur follows."""
        return np.array([h.plan.pose(t_s)[:3, 3] for h in self.hands])

    def shapes(self, t_s: float) -> tuple[list[Shape], list[list[Quad]]]:
        """Every moving shape at time t, and each hand's tag plates among them."""
        shapes: list[Shape] = []
        plates = []
        for k, hand in enumerate(self.hands):
            s, p = gripper_shapes(hand.actor, self.arms[k] if self.arms else None, hand.plan.pose(t_s), hand.gap_m(t_s))
            shapes += s
            plates.append(p)
            shapes.append(hand.obj.shape_at(hand.object_pose(t_s)))
            if self.cue_radius_m > 0:
                shapes.append(self.cue(hand, t_s))
        shapes += [o.shape(t_s) for o in self.occluders]
        return shapes, plates


    def cue(self, hand: Hand, t_s: float) -> Shape:
        """The hand's cue light: 5 cm in front of the tool point (toward the lens), coloured by the
        direction, in the camera's x-y plane, of the tool point's displacement over the next
        ``cue_lead_s``: white while it moves less than 2 cm."""
        p = hand.plan.pose(t_s)[:3, 3]
        d = hand.plan.pose(min(t_s + self.cue_lead_s, hand.plan.end_s))[:3, 3] - p
        colour = CUE_STILL if np.hypot(d[0], d[1]) < 0.02 else CUE_COLOURS[
            int(np.round(np.arctan2(d[1], d[0]) / (np.pi / 2))) % 4]
        centre = p - 0.05 * p / np.linalg.norm(p)
        return Ellipsoid(se3.transform(np.eye(3), centre), (self.cue_radius_m,) * 3, colour)


CUE_COLOURS = ((0.95, 0.1, 0.1), (0.1, 0.85, 0.1), (0.1, 0.2, 0.95), (0.95, 0.85, 0.1))  # +x, +y, -x, -y
CUE_STILL = (0.95, 0.95, 0.95)

FRUITS = {"orange": (0.93, 0.52, 0.12), "apple": (0.75, 0.12, 0.12), "lime": (0.45, 0.72, 0.20),
          "plum": (0.38, 0.14, 0.40)}


def plan_episode(name: str, rng: np.random.Generator, config: SynthConfig, top: Tabletop,
                 actors: Sequence[HandheldGripper]) -> Episode:
    """A pick-and-place task per hand: reach the fruit, grasp, carry it onto the box, release,
    retreat; optionally a detour out of the field of view and a pole that crosses the view."""
    n_hands = config.hands or int(rng.integers(1, 3))
    width, depth = REGIONS_M[config.region]
    hands, static, verbs = [], [], []
    sides = [1.0, -1.0] if n_hands == 2 else [float(rng.choice([-1.0, 1.0]))]
    for k, side in enumerate(sides):
        actor = actors[0 if side < 0 or len(actors) == 1 else 1]
        fruit = list(FRUITS)[rng.integers(len(FRUITS))]
        radius = float(rng.uniform(0.022, 0.03))

        def spot(lo: float, hi: float) -> tuple[float, float]:
            x = side * rng.uniform(lo, hi) * width / 2
            y = top.region_centre_y_m + rng.uniform(-0.45, 0.45) * depth
            return float(x), float(y)

        px, py = spot(0.15, 1.0)
        for _ in range(20):
            qx, qy = spot(0.1, 1.0)
            if np.hypot(qx - px, qy - py) > 0.2:
                break
        box_half = np.array([0.07, 0.06, rng.uniform(0.02, 0.06)])
        box_R = se3.rotation_about_z(rng.uniform(0, np.pi))
        static.append(Box(se3.transform(box_R, top.on_table(qx, qy, box_half[2])), box_half,
                          texture=printed_box(clutter_image(rng, 32), box_half)))
        colour = FRUITS[fruit]
        obj = HeldObject(lambda T, r=radius, c=colour: Ellipsoid(T, (r, r, r * 0.95), c),
                         se3.transform(np.eye(3), top.on_table(px, py, radius)), radius)

        def waypoint(p, open_fraction=1.0, dwell=0.0):
            R = grasp_rotation(np.radians(rng.uniform(15, 40)), np.radians(rng.uniform(-35, 35)),
                               np.radians(side * rng.uniform(0, 20)))
            return Waypoint(np.asarray(p, float), R, open_fraction, dwell)

        rest = top.on_table(side * rng.uniform(0.2, 0.35), rng.uniform(0.0, 0.12), rng.uniform(0.15, 0.22))
        grasp = top.on_table(px, py, radius)
        place = top.on_table(qx, qy, 2 * box_half[2] + radius + 0.003)
        wps = [waypoint(rest, dwell=rng.uniform(0.2, 0.6)),
               waypoint(grasp + [0, 0, -0.10]), waypoint(grasp, 0.0, 0.15),
               waypoint(grasp + [0, 0, -0.12], 0.0), waypoint(place + [0, 0, -0.10], 0.0),
               waypoint(place, 1.0, 0.15), waypoint(place + [0, 0, -0.10])]
        if rng.random() < config.leave_field_prob:  # the arm swings up past the lens's rim
            out = np.array([side * rng.uniform(0.55, 0.7), rng.uniform(0.1, 0.3), -rng.uniform(0.25, 0.35)])
            wps.append(waypoint(out, dwell=rng.uniform(0.5, 1.2)))
        wps.append(waypoint(rest, dwell=0.3))
        # the tool point's ends keep its orientation while the jaw works
        for i in (2, 5):
            wps[i] = replace(wps[i], R_cam_gripper=wps[i - 1].R_cam_gripper)
        speeds = list(rng.uniform(config.peak_speed_min_mps, config.peak_speed_max_mps, len(wps) - 1))
        plan = HandPlan(wps, speeds, up_cam=np.array([0.0, 0.0, -1.0]),
                        start_s=k * float(rng.uniform(0.0, 0.8)))
        hand = Hand(actor, plan, obj)
        (t_close, _, _), (t_open, _, _) = plan.jaw_events[:2]
        hand.grasp_s = t_close + plan.jaw_time_s / 2
        hand.release_s = t_open + plan.jaw_time_s / 2
        hand.T_gripper_object = se3.invert(plan.pose(hand.grasp_s)) @ obj.T_cam_object
        box = f"{'left' if side < 0 else 'right'} box"
        hand.referenced = [(fruit, obj.T_cam_object[:3, 3]), (box, top.on_table(qx, qy, 2 * box_half[2]))]
        hands.append(hand)
        verbs.append(f"put the {fruit} on the {box}")
    duration = config.seconds or max(h.plan.end_s for h in hands)
    occluders = []
    if rng.random() < config.occluder_prob:
        hand = hands[int(rng.integers(len(hands)))]
        t_mid = float(rng.uniform(0.25, 0.75) * duration)
        target = hand.plan.pose(t_mid)[:3, 3]
        centre = target * rng.uniform(0.45, 0.65)
        across = se3.normalize(np.cross(target, [0.0, 0.0, 1.0]) + [1e-6, 0, 0])
        half_t = float(rng.uniform(0.5, 0.9)) / 2
        occluders.append(Occluder(t_mid - half_t, t_mid + half_t,
                                  tuple(centre - across * 0.35), tuple(centre + across * 0.35),
                                  tuple(se3.normalize(np.cross(across, target)))))
    return Episode(name, " and ".join(verbs), float(duration), hands, static, occluders,
                   cue_radius_m=config.cue_radius_m, cue_lead_s=config.cue_lead_s)

def plan_arm_calibration(rng: np.random.Generator, config: SynthConfig, top: Tabletop,
                         actors: Sequence[HandheldGripper]) -> Episode:
    """What a user records for ``fvla-calibrate arms``: each arm holds its gripper at
    ``arm_calibration_poses`` places near its base, turned so that the tags face the lens from
    ever different sides (behind, either side, over the top) and rolled about that direction,
    dwelling briefly at each."""
    hands = []
    for actor, side in zip(actors, (-1.0, 1.0)):
        wps = []
        for _ in range(config.arm_calibration_poses):
            p = top.on_table(side * rng.uniform(0.12, 0.32), rng.uniform(-0.15, 0.1), rng.uniform(0.12, 0.28))
            az, el = np.radians(rng.uniform(-70, 70)), np.radians(rng.uniform(10, 55))
            to_lens_g = np.array([np.sin(az) * np.cos(el), np.sin(el), -np.cos(az) * np.cos(el)])
            R = se3.rotation_between(to_lens_g, se3.normalize(-p)) @ se3.rotation_from_rotvec(
                to_lens_g * np.radians(rng.uniform(-60, 60)))
            wps.append(Waypoint(np.asarray(p, float), R, 1.0, float(rng.uniform(0.3, 0.5))))
        plan = HandPlan(wps, list(rng.uniform(0.15, 0.3, len(wps) - 1)), up_cam=np.array([0.0, 0.0, -1.0]))
        spot = top.on_table(side * 0.45, top.region_centre_y_m, 0.02)  # a fruit nobody picks
        obj = HeldObject(lambda T: Ellipsoid(T, (0.02, 0.02, 0.019), FRUITS["lime"]),
                         se3.transform(np.eye(3), spot), 0.02)
        hand = Hand(actor, plan, obj)
        hand.T_gripper_object = se3.invert(plan.pose(0.0)) @ obj.T_cam_object
        hands.append(hand)
    duration = config.seconds or max(h.plan.end_s for h in hands)
    return Episode("armcal", "move the wrists for the arm calibration", float(duration), hands, [], [])


# -- rendering ----------------------------------------------------------------------------------

def frame_times_s(duration_s: float, fps: float, jitter_s: float, rng: np.random.Generator) -> np.ndarray:
    """Capture times (mid-exposure) of the frames of a recording ``duration_s`` long."""
    n = int(np.floor(duration_s * fps + 1e-9)) + 1
    t = np.arange(n) / fps
    if jitter_s > 0:
        t = t + np.clip(rng.normal(0.0, jitter_s, n), -0.25 / fps, 0.25 / fps)
    return np.maximum(t, 0.0)  # the recording starts at its first frame


def exposure_instants(camera: FisheyeCamera, t_s: float, points_at: Callable[[float], np.ndarray],
                      config: SynthConfig) -> list[float]:
    """Instants over the exposure that motion blur averages: enough that the fastest tracked
    point moves at most ``blur_step_px`` between two of them (up to ``blur_max_instants``)."""
    if config.exposure_s <= 0:
        return [t_s]
    a, b = t_s - config.exposure_s / 2, t_s + config.exposure_s / 2
    uv_a, ok_a = camera.project(points_at(a))
    uv_b, ok_b = camera.project(points_at(b))
    ok = ok_a & ok_b
    motion = float(np.linalg.norm(uv_b - uv_a, axis=1)[ok].max()) if ok.any() else 0.0
    n = int(np.clip(np.ceil(motion / config.blur_step_px), 1, config.blur_max_instants))
    return [t_s] if n == 1 else list(np.linspace(a, b, n))


def visible_tags(world: World, hand: Hand, T_cam_gripper: np.ndarray, moving: Sequence[Shape],
                 plates: Sequence[Quad]) -> list[int]:
    """Tags the lens sees whole: facing the camera, inside the valid field, and with their
    centre and four (slightly inset) corners hidden by nothing, moving or static."""
    g = hand.actor.gripper
    corners = g.tag_corners_gripper()
    seen = []
    for tag_id, T_gripper_tag, plate in zip(g.tag_ids, g.T_gripper_tag, plates):
        T = T_cam_gripper @ T_gripper_tag
        if T[:3, 3] @ T[:3, 2] <= 0:  # seen from behind
            continue
        c = corners[tag_id] @ T_cam_gripper[:3, :3].T + T_cam_gripper[:3, 3]
        points = np.vstack((c.mean(axis=0), 0.9 * c + 0.1 * c.mean(axis=0)))
        uv, ok = world.camera.project(points)
        if not ok.all():
            continue
        dist = np.linalg.norm(points, axis=1)
        rays = points / dist[:, None]
        others = [s for s in moving if s is not plate]
        px = np.clip(np.round(uv).astype(int), 0, [world.camera.width - 1, world.camera.height - 1])
        background = world.background_depth[px[:, 1], px[:, 0]]
        if np.all(world.depth_along(rays, others) > dist - 1e-4) and np.all(background > dist):
            seen.append(tag_id)
    return seen


def record_video(world: World, config: SynthConfig, path: Path, times_s: np.ndarray, t0_ns: int,
                 shapes_at: Callable[[float], Sequence[Shape]],
                 points_at: Callable[[float], np.ndarray], sensor: Sensor,
                 on_frame: Callable[[int, float, int], None]) -> None:
    """Render, expose and encode a frame per capture time; ``on_frame(k, t_s, t_ns)`` follows
    each (for its truth). ``points_at`` gives the points whose motion sets the blur."""
    cam = world.camera
    with VideoWriter(path, cam.width, cam.height, config.fps, config.crf, config.preset) as video:
        for k, t in enumerate(float(t) for t in times_s):
            instants = exposure_instants(cam, t, points_at, config)
            frame = world.render([shapes_at(ti) for ti in instants])
            t_ns = t0_ns + int(round(t * 1e9))
            video.write(sensor.apply(frame, t), t_ns)
            on_frame(k, t, t_ns)


def render_episode(world: World, episode: Episode, config: SynthConfig, video_path: Path,
                   t0_ns: int, rng: np.random.Generator) -> list[list]:
    """Render and encode one episode; returns its truth rows (TRUTH_COLUMNS)."""
    cam = world.camera
    world = world.with_static(episode.static)
    sensor = Sensor(config.sensor(), cam.width, cam.height, episode.duration_s, rng)
    times = frame_times_s(episode.duration_s, config.fps, config.stamp_jitter_s, rng)
    rows = []

    def truth(k: int, t: float, t_ns: int) -> None:
        moving, plates = episode.shapes(t)
        for hand, hand_plates in zip(episode.hands, plates):
            T = hand.plan.pose(t)
            seen = visible_tags(world, hand, T, moving, hand_plates)
            pose = se3.pose7_from_matrix(T)
            rows.append([k, t_ns, hand.actor.gripper.name, *(f"{v:.9f}" for v in pose),
                         "measured", int(hand.plan.is_open(t)), len(seen), "0.0",
                         len(seen), ";".join(map(str, seen)), f"{hand.gap_m(t):.6f}"])

    record_video(world, config, video_path, times, t0_ns, lambda t: episode.shapes(t)[0],
                 episode.tool_points, sensor, truth)
    return rows


# -- calibration recordings ---------------------------------------------------------------------

def board_quad(target: Target, px_per_m: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(albedo image, T_target_quad, half width, half height) of a printed target."""
    if isinstance(target, AprilGrid):
        image, margin = aprilgrid_image(target, px_per_m)
    else:
        image, margin = checkerboard_image(target, px_per_m)
    w, h = target.size_m()
    T_target_quad = se3.transform(np.eye(3), [w / 2, h / 2, 0.0])
    return image, T_target_quad, w / 2 + margin, h / 2 + margin


def board_poses(camera: FisheyeCamera, target: Target, n_key: int, rng: np.random.Generator,
                attempts: int = 200) -> list[np.ndarray]:
    """Key poses T_cam_target that together cover the image: directions spread by solid angle
    out to 95% of the rim, distances where the board spans a fair part of the view, tilts up
    to 50° so that the focal length and distortion separate. No part of a board inside the valid
    field falls off the sensor (a sensor that crops the image circle, as a full-frame fisheye
    does, loses the directions off its edges), and a checkerboard, which is found only whole,
    lies wholly inside the field; a stratum with no such pose gives way to any direction."""
    whole = isinstance(target, Checkerboard)
    w, h = target.size_m()
    # a grid over the board: the fisheye bends its edges, so the corners alone do not bound it
    grid_target = np.array([[x * w, y * h, 0.0] for x in np.linspace(0, 1, 9) for y in np.linspace(0, 1, 9)])
    cos_max = np.cos(0.95 * camera.theta_max_rad)
    poses = []
    for k in range(n_key):
        for attempt in range(attempts):
            stratum = (k + rng.uniform()) / n_key if attempt < attempts // 2 else rng.uniform()
            theta = np.arccos(1 - stratum * (1 - cos_max))  # stratified in cos θ: even cover
            phi = rng.uniform(0, 2 * np.pi)
            d = np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
            dist = rng.uniform(1.3, 2.2) * max(w, h)
            z = se3.normalize(d + se3.normalize(rng.normal(size=3)) * np.tan(np.radians(rng.uniform(0, 50))))
            R = se3.rotation_between([0.0, 0.0, 1.0], z) @ se3.rotation_about_z(rng.uniform(0, 2 * np.pi))
            T = se3.transform(R, d * dist - R @ np.array([w / 2, h / 2, 0.0]))
            uv, valid = camera.project(grid_target @ R.T + T[:3, 3])
            if camera.in_image(uv[valid]).all() and (valid.all() or not whole):
                break
        else:
            raise FvlaError(f"synth: found no pose of the {type(target).__name__} that this camera sees "
                            f"on its {camera.width}x{camera.height} sensor; use a smaller target or a wider image")
        poses.append(T)
    return poses


def record_calibration(world: World, target: Target, config: SynthConfig, folder: Path,
                       rng: np.random.Generator) -> int:
    """A board waved in front of the lens: it dwells at key poses (sharp frames) and moves
    between them (blurred frames). Writes the raw folder and truth/calib.truth.csv."""
    cam = world.camera
    image, T_target_quad, half_w, half_h = board_quad(target, px_per_m=cam.K[0][0] * 4)
    n_key = max(config.calibration_frames // 15, 2)
    keys = board_poses(cam, target, n_key, rng)
    period = config.calibration_frames / config.fps / n_key  # per key: dwell, then move
    times = frame_times_s((config.calibration_frames - 1) / config.fps, config.fps, 0.0, rng)

    def pose_at(t: float) -> np.ndarray:
        k = min(int(t // period), n_key - 1)
        s = float(np.clip((t - k * period) / period * 2 - 1, 0.0, 1.0))  # first half dwells
        b = keys[min(k + 1, n_key - 1)]
        m = float(min_jerk(np.array(s)))
        R = se3.slerp(keys[k][:3, :3], b[:3, :3], m)
        return se3.transform(R, keys[k][:3, 3] * (1 - m) + b[:3, 3] * m)

    def shapes_at(t: float) -> list[Shape]:
        return [Quad(pose_at(t) @ T_target_quad, half_w, half_h, image)]

    def corners_at(t: float) -> np.ndarray:
        T = pose_at(t)
        return np.array([T[:3, 3], T[:3, 3] + T[:3, :3] @ [2 * half_w, 2 * half_h, 0]])

    sensor = Sensor(replace(config.sensor(), gain_step=0.0), cam.width, cam.height,
                    times[-1] + 1, rng)
    rows = []

    def truth(k: int, t: float, t_ns: int) -> None:
        rows.append([k, t_ns, *(f"{v:.9f}" for v in se3.pose7_from_matrix(pose_at(t)))])

    record_video(world, config, folder / "calib.mp4", times, EPOCH_NS, shapes_at, corners_at,
                 sensor, truth)
    write_text_atomic(folder / "target.json", json.dumps(target.to_dict()) + "\n")
    cam.save(folder / "camera.json")
    write_csv_atomic(folder / "truth" / "calib.truth.csv",
                     ["frame", "t_ns", "x", "y", "z", "qx", "qy", "qz", "qw"], rows)
    return len(rows)


def misplaced_tags(gripper: Gripper, rng: np.random.Generator, mm: float, deg: float) -> Gripper:
    """The gripper as built: each tag glued up to ``mm`` and ``deg`` off its nominal pose."""
    poses = []
    for T in gripper.T_gripper_tag:
        shift = se3.normalize(rng.normal(size=3)) * rng.uniform(0.5, 1.0) * mm / 1000
        angle = np.radians(rng.uniform(0.5, 1.0) * deg)
        turn = se3.rotation_from_rotvec(se3.normalize(rng.normal(size=3)) * angle)
        # a sticker sits on the body, never in it: lift it by what the tilt would sink its edge
        out = -T[:3, 2]  # the tag's face normal (z points into the tag)
        shift += out * (max(0.0, -shift @ out) * 2 + gripper.tag_size_m * 0.7 * np.sin(angle) + 2e-4)
        poses.append(se3.transform(T[:3, :3] @ turn, T[:3, 3] + shift))
    return replace(gripper, T_gripper_tag=tuple(poses))


def record_gripper_calibration(world: World, config: SynthConfig, nominal: Gripper, body: BoxBody | None,
                               folder: Path, rng: np.random.Generator) -> int:
    """The gripper turned in front of the lens about 0.3 m away, showing every face with its
    neighbours; its tags sit where ``misplaced_tags`` put them. Writes the video, the nominal
    gripper.json a user starts from, and the as-built layout in truth/."""
    cam = world.camera
    as_built = misplaced_tags(nominal, rng, config.tag_misplacement_mm, config.tag_misplacement_deg)
    actor = HandheldGripper(as_built, body, held_by_hand=False)
    duration = config.gripper_calibration_frames / config.fps
    times = frame_times_s(duration - 1.0 / config.fps, config.fps, config.stamp_jitter_s, rng)
    phase = rng.uniform(0, 2 * np.pi, size=4)

    def pose_at(t: float) -> np.ndarray:
        s = 2 * np.pi * t / max(duration, 1e-6)
        # where the lens sits as seen from the gripper: behind it (-z, two tags) and swinging
        # round to either side (±x) and over the top (+y, two tags), so faces show in pairs
        az = np.radians(75.0) * np.sin(s + phase[0])
        el = np.radians(15.0 + 20.0 * (1 + np.sin(2 * s + phase[1])))
        to_lens_g = np.array([np.sin(az) * np.cos(el), np.sin(el), -np.cos(az) * np.cos(el)])
        d = se3.normalize([0.3 * np.sin(s + phase[3]), 0.2 * np.cos(2 * s), 1.0])
        R = se3.rotation_between(to_lens_g, -d) @ se3.rotation_from_rotvec(to_lens_g * 0.5 * np.sin(3 * s + phase[2]))
        return se3.transform(R, d * 0.32)

    def shapes_at(t: float) -> list[Shape]:
        return actor.shapes(pose_at(t), nominal.jaw.open_width_m)[0]

    def points_at(t: float) -> np.ndarray:
        return np.array([(pose_at(t) @ T)[:3, 3] for T in as_built.T_gripper_tag])

    sensor = Sensor(replace(config.sensor(), gain_step=0.0), cam.width, cam.height, duration + 1, rng)
    rows = []
    record_video(world, config, folder / "calib.mp4", times, EPOCH_NS, shapes_at, points_at, sensor,
                 lambda k, t, t_ns: rows.append([k, t_ns, *(f"{v:.9f}" for v in se3.pose7_from_matrix(pose_at(t)))]))
    cam.save(folder / "camera.json")
    nominal.save(folder / f"{nominal.name}.gripper.json")
    as_built.save(folder / "truth" / f"{nominal.name}.gripper.json")
    write_csv_atomic(folder / "truth" / "calib.truth.csv",
                     ["frame", "t_ns", "x", "y", "z", "qx", "qy", "qz", "qw"], rows)
    return len(rows)


# -- handheld and robot recordings ---------------------------------------------------------------

def write_rig(folder: Path, camera: FisheyeCamera, grippers: Sequence[Gripper]) -> None:
    """The files a raw folder carries beside its videos: camera.json and the gripper files."""
    camera.save(folder / "camera.json")
    for g in grippers:
        g.save(folder / f"{g.name}.gripper.json")


def write_episode(world: World, episode: Episode, config: SynthConfig, folder: Path, t0_ns: int,
                  rng: np.random.Generator) -> int:
    """An episode's video, frames.csv, objects.csv (what its instruction names, where it rests
    at the start) and truth; returns its frame count."""
    rows = render_episode(world, episode, config, folder / f"{episode.name}.mp4", t0_ns, rng)
    write_csv_atomic(folder / "truth" / f"{episode.name}.truth.csv", TRUTH_COLUMNS, rows)
    objects = [(name, hand.actor.gripper.name, *(f"{v:.6f}" for v in p))
               for hand in episode.hands for name, p in hand.referenced]
    if objects:
        write_csv_atomic(objects_csv(folder / f"{episode.name}.mp4"), OBJECTS_COLUMNS, objects)
    return len({r[0] for r in rows})


def write_index(folder: Path, rows: Sequence[Sequence[str]]) -> None:
    write_csv_atomic(folder / "episodes.csv", ["episode", "instruction", "domain"], rows)


Recording = Callable[[], int]  # makes one recording, returns its frame count (workers.py runs them)


def handheld_recordings(world: World, config: SynthConfig, top: Tabletop, grippers: Sequence[Gripper],
                        body: BoxBody | None, folder: Path, log: Callable[[str], None]
                        ) -> tuple[list[Recording], list[list[str]]]:
    """Handheld episodes (a person's hands holding the grippers), each planned here on its own
    random stream; the recordings that render them, and their rows of episodes.csv."""
    actors = [HandheldGripper(g, body) for g in grippers]
    declared = [a.declared_gripper(config.declare_hand, config.declare_rail) for a in actors]
    write_rig(folder, world.camera, declared)
    recordings, index, t0_ns = [], [], EPOCH_NS
    for e in range(config.episodes):
        rng = np.random.default_rng([config.seed, 1, e])
        episode = plan_episode(f"ep{e:03d}", rng, config, top, actors)
        recordings.append(partial(_handheld_episode, world, episode, config, folder, t0_ns, rng, log))
        index.append([episode.name, episode.instruction, "human"])
        t0_ns += int((episode.duration_s + 5.0) * 1e9)
    return recordings, index


def _handheld_episode(world: World, episode: Episode, config: SynthConfig, folder: Path, t0_ns: int,
                      rng: np.random.Generator, log: Callable[[str], None]) -> int:
    t = time.perf_counter()
    n = write_episode(world, episode, config, folder, t0_ns, rng)
    log(f"synth: {episode.name}: {n} frames, {len(episode.hands)} gripper(s), "
        f"{len(episode.occluders)} occluder(s), {n / (time.perf_counter() - t):.1f} frames/s")
    return n


# -- robot recordings ------------------------------------------------------------------------------

def arm_bases(top: Tabletop, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """T_cam_base of the two arms: on the table's camera-side edge either side of the lens,
    z up (toward the camera's -z), x forward across the table (the camera's -y)."""
    R = np.column_stack(([0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]))  # right-handed
    bases = {}
    for name, side in (("left", -1.0), ("right", 1.0)):
        yaw = se3.rotation_about_z(rng.uniform(-0.1, 0.1))
        p = top.on_table(side * rng.uniform(0.33, 0.4), rng.uniform(0.18, 0.24))
        bases[name] = se3.transform(R @ yaw, p)
    return bases


# The robot reports its flange, not the gripper frame: the gripper sits 19 cm out along the
# flange's axis, turned 30° about it (the arm calibration has to find this offset too).
T_EE_GRIPPER = se3.transform(se3.rotation_about_z(np.radians(30.0)), np.array([0.0, 0.0, 0.19]))


def robot_recordings(world: World, config: SynthConfig, top: Tabletop, grippers: Sequence[Gripper],
                     body: BoxBody | None, folder: Path, log: Callable[[str], None]
                     ) -> tuple[list[Recording], list[list[str]]]:
    """Two-arm robot episodes: the grippers (same tags, no hand) on arms, the video, the
    end-effector poses and gripper commands at the robot's 30 Hz in an MCAP beside it, and the
    true base-to-camera transforms in truth/arms.json (written here, with the rig); the
    recordings, planned here, and their rows of episodes.csv."""
    cam = world.camera
    sides = arm_bases(top, np.random.default_rng([config.seed, 3]))
    bases = {g.name: sides[side] for g, side in zip(grippers, ("left", "right"))}
    actors = [HandheldGripper(g, body, held_by_hand=False) for g in grippers]
    declared = [a.declared_gripper(hand=False, rail=config.declare_rail) for a in actors]
    robot_config = replace(config, hands=config.hands or 2, leave_field_prob=0.0)
    write_rig(folder, cam, declared)
    save_arms(folder / "truth" / "arms.json", {name: ArmMount(name, T, T_EE_GRIPPER) for name, T in bases.items()})
    recordings, index, t0_ns = [], [], EPOCH_NS + 10**12
    plans = [(f"ep{e:03d}", np.random.default_rng([config.seed, 4, e])) for e in range(config.robot_episodes)]
    if config.arm_calibration_poses > 0:
        plans.append(("armcal", np.random.default_rng([config.seed, 6])))
    for name, rng in plans:
        episode = (plan_arm_calibration(rng, robot_config, top, actors) if name == "armcal"
                   else plan_episode(name, rng, robot_config, top, actors))
        episode.arms = [Arm(bases[h.actor.gripper.name]) for h in episode.hands]
        recordings.append(partial(_robot_episode, world, episode, config, bases, folder, t0_ns, rng, log))
        index.append([name, episode.instruction, "robot"])
        t0_ns += int((episode.duration_s + 5.0) * 1e9)
    return recordings, index


def _robot_episode(world: World, episode: Episode, config: SynthConfig, bases: dict[str, np.ndarray],
                   folder: Path, t0_ns: int, rng: np.random.Generator, log: Callable[[str], None]) -> int:
    n = write_episode(world, episode, config, folder, t0_ns, rng)
    offset_s = float(rng.uniform(0.0, 1.0 / config.fps))  # the robot's own 30 Hz clock
    arms = [h.actor.gripper.name for h in episode.hands]
    with RobotRecordingWriter(folder / f"{episode.name}.mcap", arms, world.camera, t0_ns=t0_ns) as recording:
        for t in np.arange(offset_s, episode.duration_s, 1.0 / 30.0):
            t_ns = t0_ns + int(round(t * 1e9))
            for hand in episode.hands:
                arm = hand.actor.gripper.name
                T_base_gripper = se3.invert(bases[arm]) @ hand.plan.pose(float(t))
                recording.pose(arm, t_ns, T_base_gripper @ se3.invert(T_EE_GRIPPER))
                recording.gripper(arm, t_ns, hand.plan.open_fraction(float(t)), hand.gap_m(float(t)))
    log(f"synth: robot/{episode.name}: {n} frames, {len(episode.hands)} arm(s)")
    return n


# -- the session ----------------------------------------------------------------------------------

def default_grippers(tag_size_m: float, jaw: Jaw = Jaw(), finger_tag_size_m: float = 0.0) -> tuple[Gripper, Gripper]:
    """Two GN01-like grippers with disjoint tag ids (0-5 left, 6-11 right; with finger tags, 12-13
    on the left's fingers and 14-15 on the right's)."""
    grippers = (box_tag_layout("left", 0, tag_size_m, jaw=jaw), box_tag_layout("right", 6, tag_size_m, jaw=jaw))
    if finger_tag_size_m > 0:
        grippers = tuple(finger_tag_layout(g, 12 + 2 * k, finger_tag_size_m) for k, g in enumerate(grippers))
    return grippers


def _logged(what: str, log: Callable[[str], None], record: Recording) -> int:
    n = record()
    log(f"{what}: {n} frames")
    return n


def synth(out_dir: str | Path, config: SynthConfig = SynthConfig(),
          camera: FisheyeCamera | None = None, log: Callable[[str], None] = print,
          grippers: Sequence[Gripper] | None = None) -> dict:
    """Write a synthetic session under ``out_dir`` (layout in the module docstring); returns a
    summary. Each file is written atomically; running again overwrites the session.

    ``grippers``: one or two of the user's own gripper.json layouts (default: two nominal
    GN01-like ones); their body is drawn as the box around their tags' plates.
    """
    if grippers:
        if len(grippers) > 2:
            raise FvlaError(f"synth draws one or two grippers, not {len(grippers)}")
        ids = [i for g in grippers for i in g.all_tag_ids()]
        if len(set(ids)) != len(ids) or len({g.name for g in grippers}) != len(grippers):
            raise FvlaError("two grippers in one scene need different names and disjoint tag ids")
        if len(grippers) == 1:
            config = replace(config, hands=1)
    start = time.perf_counter()
    out = Path(out_dir)
    cam = scaled_camera(camera or paper_camera(), config.scale)
    top = Tabletop(camera_height_m=config.camera_height_m)
    world = World(cam, room(top, np.random.default_rng([config.seed, 0])), supersample=config.supersample)
    log(f"synth: {cam.width}x{cam.height} {cam.max_fov_deg:.0f}° camera; background cast in "
        f"{time.perf_counter() - start:.1f} s")
    body = None if grippers else BoxBody()
    jaw = Jaw(config.jaw_open_width_m, config.jaw_closed_width_m, config.finger_length_m)
    grippers = list(grippers or default_grippers(config.tag_size_m, jaw, config.finger_tag_size_m))
    handheld, handheld_index = handheld_recordings(world, config, top, grippers, body, out / "handheld", log)
    robot, robot_index = [], []
    if config.robot_episodes > 0 or config.arm_calibration_poses > 0:
        robot, robot_index = robot_recordings(world, config, top, grippers, body, out / "robot", log)
    calibration: dict[str, Recording] = {}
    if config.calibration_frames > 0:
        boards = {"aprilgrid": AprilGrid(), "checkerboard": Checkerboard(rows=6, cols=8, square_m=0.04)}
        for kind in filter(None, (k.strip() for k in config.calibration_targets.split(","))):
            rng = np.random.default_rng([config.seed, 2, len(calibration)])
            calibration[kind] = partial(_logged, f"synth: calibration/{kind}", log, partial(
                record_calibration, world, boards[kind], config, out / "calibration" / kind, rng))
    if config.gripper_calibration_frames > 0:
        calibration["gripper"] = partial(_logged, "synth: calibration/gripper", log, partial(
            record_gripper_calibration, world, config, grippers[0], body, out / "calibration" / "gripper",
            np.random.default_rng([config.seed, 5])))
    frames = run_recordings([*handheld, *robot, *calibration.values()], config.workers)
    write_index(out / "handheld", handheld_index)
    if robot:
        write_index(out / "robot", robot_index)
    calib = dict(zip(calibration, frames[len(handheld) + len(robot):]))
    summary = {"out": str(out), "episodes": config.episodes, "frames": sum(frames[:len(handheld)]),
               "robot_episodes": config.robot_episodes,
               "robot_frames": sum(frames[len(handheld):len(handheld) + len(robot)]),
               "calibration_frames": calib, "seconds": round(time.perf_counter() - start, 1)}
    write_text_atomic(out / "synth.json", json.dumps({"config": config.__dict__, "summary": summary},
                                                     indent=1) + "\n")
    return summary
