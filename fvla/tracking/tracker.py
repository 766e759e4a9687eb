"""Frame-by-frame detection of the grippers' tags and their poses.

Per frame and gripper: predict its pose from its last two measurements, render one magnified
perspective view around it with the project's renderer, and detect there; each tag's corners
are fitted to its printed pattern in that view (tag_fit.py: motion blur, the surround and the
tilt modelled, where pupil-apriltags' quads shrink or grow), then go back to fisheye pixels
exactly through the view's rays. A gripper that is lost (or not yet found) is
searched for in crops tiling the fisheye's image circle, a few crops per frame in turn (all of
them in an episode's first frame); what the search finds seeds a pose, around which the
gripper's view is rendered and its tags detected again. Every frame gets, per gripper, either a
pose or the reason it has none.
"""

from __future__ import annotations

import math
import statistics
from collections import Counter, deque
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass, field, replace

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.calibrate.tags import black_square_modules
from fvla.errors import FvlaError
from fvla.render.renderer import Renderer
from fvla.render.views import VirtualView
from fvla.tracking.apriltag import TagDetection, TagDetector, ViewDetector
from fvla.tracking.config import DetectConfig
from fvla.tracking.pose import PoseFit, fit_gripper_pose
from fvla.tracking.tag_fit import TagFit, fit_tag, mean_side_px
from fvla.tracking.views import gripper_view, predict_pose, search_tiles

_SHARE_WINDOW = 64  # corner fits whose exposure share makes the median the next ones start from

# Why a gripper has no pose in a frame (coverage.csv's ``reason``; "measured" when it has one).
REASONS = ("measured", "not_in_view", "rejected", "nothing_found", "decode_failed")


@dataclass(frozen=True, eq=False)
class TagSeen:
    """One detection of a gripper's tag, in fisheye pixels."""

    tag_id: int
    corners_px: np.ndarray  # (4, 2), OpenCV's pixel convention, pupil's corner order
    decision_margin: float
    hamming: int
    view: str  # "track:<gripper>" (the magnified view) or "tile:<k>" (a search crop)
    rejected: str = ""  # "", "margin", "hamming", "layout" or "ambiguous" (a flip nothing settles)
    blur_px: np.ndarray | None = None  # (2,) the exposure's motion the corner fit found, fisheye
    # pixels; None where the corners are pupil's


@dataclass(frozen=True, eq=False)
class GripperFrame:
    gripper: str
    reason: str  # one of REASONS
    fit: PoseFit | None
    tags: tuple[TagSeen, ...]  # every detection of this gripper's tags, kept or not
    views: tuple[str, ...]  # the views searched for it


def check_disjoint(grippers: list[Gripper]) -> None:
    """Two grippers in one scene must not share a tag id (nor a name)."""
    owner: dict[int, str] = {}
    names = [g.name for g in grippers]
    if len(set(names)) != len(names):
        raise FvlaError(f"two gripper.json files share the name {Counter(names).most_common(1)[0][0]!r}; "
                        "give each gripper its own name")
    families = {g.tag_family for g in grippers}
    if len(families) > 1:
        raise FvlaError(f"the grippers use different tag families ({', '.join(sorted(families))}); "
                        "one detector family per scene is supported")
    for g in grippers:
        for tag_id in g.all_tag_ids():
            if tag_id in owner:
                raise FvlaError(f"tag id {tag_id} is on both gripper {owner[tag_id]!r} and {g.name!r}; "
                                "grippers in one scene need disjoint tag ids (fix their gripper.json)")
            owner[tag_id] = g.name


@dataclass(eq=False)
class _Track:
    gripper: Gripper
    history: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (t_ns, T_cam_gripper)
    out_of_view: bool = False  # its last prediction left the valid field
    sigma_px: float | None = None  # the image's own blur in its view, as its tags' last fit found it
    last_ids: frozenset[int] = frozenset()  # its tags that passed screening in the last frame

    def unseen_s(self, t_ns: int) -> float:
        """Seconds since its last measurement (inf before the first)."""
        return (t_ns - self.history[-1][0]) * 1e-9 if self.history else math.inf


class GripperTracker:
    """Tracks the grippers of one episode: ``process(frame, t_ns, grey)`` per frame, in order."""

    def __init__(self, camera: FisheyeCamera, grippers: list[Gripper],
                 config: DetectConfig = DetectConfig(), renderer: Renderer | None = None):
        check_disjoint(grippers)
        self.camera = camera
        self.config = config
        self.renderer = renderer or Renderer(camera)
        settings = dict(decode_sharpening=config.decode_sharpening, threads=config.detector_threads,
                        min_white_black_diff=config.min_white_black_diff)
        self.detector = TagDetector(grippers[0].tag_family, **settings)  # the search crops: never decimated
        self.view_detector = ViewDetector(grippers[0].tag_family, config.view_quad_decimate, **settings)
        self.tracks = [_Track(g) for g in grippers]
        self.owner = {i: t for t in self.tracks for i in t.gripper.all_tag_ids()}
        self.tiles = search_tiles(camera, config.search_tile_px, config.search_overlap_px)
        self._next_tile = 0
        self._first = True
        self._last_t_ns: int | None = None
        self._frame_dt_ns: int | None = None  # the latest frame period
        self.unowned: Counter[int] = Counter()  # tag ids seen that no gripper owns, per frame seen
        # The exposure's share of the frame period, as the corner fits of moving tags found it
        # (their blur over their motion): the next fits start from its median.
        self._shares: deque[float] = deque(maxlen=_SHARE_WINDOW)
        self._exposure_share = config.fit_exposure_guess

    # -- one frame ---------------------------------------------------------------------------

    def process(self, t_ns: int, grey: np.ndarray) -> list[GripperFrame]:
        if self._last_t_ns is not None and t_ns > self._last_t_ns:
            self._frame_dt_ns = t_ns - self._last_t_ns
        self._last_t_ns = t_ns
        seen: dict[str, list[TagSeen]] = {t.gripper.name: [] for t in self.tracks}
        views: dict[str, list[str]] = {t.gripper.name: [] for t in self.tracks}
        predictions: dict[str, np.ndarray | None] = {}
        for track in self.tracks:
            name = track.gripper.name
            P = self._prediction(track, t_ns)
            predictions[name] = P
            if P is None:
                continue
            view = gripper_view(self.camera, track.gripper, P, self.config, self._pad_rad(track, t_ns))
            track.out_of_view = view is None
            if view is not None:
                views[name].append(f"track:{name}")
                seen[name] += self._detect_view(grey, view, f"track:{name}", track, t_ns, P, track.last_ids)

        missing = [t for t in self.tracks if not _usable(seen[t.gripper.name], t.gripper)]
        if missing:
            found = self._search(grey, missing, t_ns)
            for track in missing:
                views[track.gripper.name].append("search")
            for track, tags in found.items():
                name = track.gripper.name
                seed = fit_gripper_pose(self.camera, track.gripper,
                                        {s.tag_id: s.corners_px for s in tags if not s.rejected},
                                        predictions[name], self.config)
                if seed is None:
                    seen[name] += tags
                    continue
                view = gripper_view(self.camera, track.gripper, seed.T_cam_gripper, self.config)
                found_ids = {s.tag_id for s in tags if not s.rejected}
                again = (self._detect_view(grey, view, f"track:{name}", track, t_ns, None, found_ids)
                         if view is not None else [])
                views[name].append(f"track:{name}")
                seen[name] += again if _usable(again, track.gripper) else tags
        self._first = False
        return [self._finish(track, t_ns, seen[track.gripper.name], views[track.gripper.name],
                             predictions[track.gripper.name]) for track in self.tracks]

    def _prediction(self, track: _Track, t_ns: int) -> np.ndarray | None:
        """Where to look for a gripper: its predicted pose while it is tracked or was lost only
        a moment ago; None once it has been gone longer than ``reacquire_s``."""
        if track.unseen_s(t_ns) > self.config.reacquire_s:
            return None
        return predict_pose(track.history, t_ns, self.config.max_prediction_s)

    def _flip_prior(self, track: _Track, t_ns: int, prediction: np.ndarray | None
                    ) -> tuple[np.ndarray | None, float | None]:
        """The pose that may settle a planar flip, and (for an older one) how far the gripper
        can have turned since: a gripper lost for a moment has turned little, so its last pose
        still tells the true pose from a flip that lies further away than that."""
        unseen = track.unseen_s(t_ns)
        if unseen <= self.config.max_prediction_s:
            return prediction, None
        if unseen <= self.config.reacquire_s:
            return track.history[-1][1], math.radians(self.config.lost_turn_deg_per_s * unseen)
        return None, None

    def _pad_rad(self, track: _Track, t_ns: int) -> float:
        """Extra half-angle for a gripper not seen for a while: it may have moved anywhere within
        its reach at a hand's speed."""
        c = self.config
        lost_s = max(0.0, track.unseen_s(t_ns) - c.unseen_grace_s)
        return math.radians(min(c.unseen_pad_deg_per_s * lost_s, c.unseen_pad_max_deg))

    def _detect_view(self, grey: np.ndarray, view: VirtualView, name: str, track: _Track, t_ns: int,
                     prediction: np.ndarray | None, expected: Collection[int]) -> list[TagSeen]:
        """The gripper's tags in one view, in fisheye pixels; ``expected``: the tags it should
        show (a view's decimated pass that misses one is searched again at full resolution)."""
        image = self.renderer.local_view(grey, view)
        mine = []
        for d in self.view_detector.detect(image, track.gripper.all_tag_ids(), self.config.min_decision_margin,
                                           self.config.max_hamming, expected):
            if self.owner.get(d.tag_id) is not track:
                if d.tag_id not in self.owner:
                    self.unowned[d.tag_id] += 1
                continue  # another gripper's tag: its own view measures it
            mine.append(d)
        if not mine:
            return []
        fits = self._fit_corners(image, view, mine, track, t_ns, prediction)
        corners = np.stack([d.corners_px if f is None else f.corners_px for d, f in zip(mine, fits)])
        # each tag's blur as a segment through its centre, in the same projection (its cost is per call)
        blur = np.stack([np.zeros(2) if f is None else f.blur_px for f in fits])[:, None] * [[-0.5], [0.5]]
        points = np.concatenate([corners, corners.mean(axis=1, keepdims=True) + blur], axis=1)  # (T, 6, 2)
        uv, valid = self.camera.project(view.rays_cam(points))
        out = []
        for k, (d, f) in enumerate(zip(mine, fits)):
            if valid[k, :4].all():
                blur_px = None if f is None else uv[k, 5] - uv[k, 4]
                out.append(self._screened(d, uv[k, :4], name, blur_px))
        return out

    def _fit_corners(self, image: np.ndarray, view: VirtualView, found: list[TagDetection], track: _Track,
                     t_ns: int, prediction: np.ndarray | None) -> list[TagFit | None]:
        """The corner fit (tag_fit.py) of each tag that moves at least ``fit_min_motion_modules``
        a frame across the view; None for the others and where a fit declines (their corners
        stay pupil's)."""
        fits: list[TagFit | None] = [None] * len(found)
        if not self.config.fit_corners:
            return fits
        motion = self._corner_motion(track, t_ns, prediction, [d.tag_id for d in found],
                                     lambda p: view.project_to_view(p)[0]) or {}
        modules = black_square_modules(track.gripper.tag_family)
        for k, d in enumerate(found):
            if d.hamming > self.config.max_hamming:
                continue
            # without a recent prediction the tag is taken to be still (the fit finds its blur)
            frame_motion = motion[d.tag_id].mean(axis=0) if d.tag_id in motion else np.zeros(2)
            moved = math.hypot(*frame_motion)
            module_px = mean_side_px(d.corners_px) / modules
            if moved < self.config.fit_min_motion_modules * module_px:
                continue
            fits[k] = fit = fit_tag(image, d.corners_px, track.gripper.tag_family, d.tag_id,
                                    self._exposure_share * frame_motion, track.sigma_px, self.config)
            if fit is not None:
                track.sigma_px = fit.sigma_px
                if moved >= 2 * module_px:  # long enough for its blur to tell the exposure's share
                    self._shares.append(math.hypot(*fit.blur_px) / moved)
                    self._exposure_share = statistics.median(self._shares)
        return fits

    def _search(self, grey: np.ndarray, missing: list[_Track], t_ns: int) -> dict[_Track, list[TagSeen]]:
        """Detect in the search crops due this frame; the tags found, per missing gripper."""
        if self._first:
            tiles = self.tiles
        else:
            recent = any(t.unseen_s(t_ns) < self.config.idle_after_s for t in missing)
            k = self.config.search_tiles_per_frame if recent else self.config.idle_search_tiles_per_frame
            k = min(k, len(self.tiles))
            tiles = [self.tiles[(self._next_tile + j) % len(self.tiles)] for j in range(k)]
            self._next_tile = (self._next_tile + k) % len(self.tiles)
        found: dict[_Track, dict[int, TagSeen]] = {}
        for tile in tiles:
            for d in self.detector.detect(grey[tile.y0:tile.y1, tile.x0:tile.x1]):
                track = self.owner.get(d.tag_id)
                if track is None:
                    self.unowned[d.tag_id] += 1
                    continue
                if track not in missing:
                    continue
                s = self._screened(d, d.corners_px + [tile.x0, tile.y0], tile.name)
                best = found.setdefault(track, {}).get(d.tag_id)
                if best is None or (not s.rejected and s.decision_margin > best.decision_margin):
                    found[track][d.tag_id] = s
        return {t: list(tags.values()) for t, tags in found.items()}

    def _screened(self, d: TagDetection, uv: np.ndarray, view: str, blur_px: np.ndarray | None = None) -> TagSeen:
        rejected = ("hamming" if d.hamming > self.config.max_hamming else
                    "margin" if d.decision_margin < self.config.min_decision_margin else "")
        return TagSeen(d.tag_id, uv, d.decision_margin, d.hamming, view, rejected, blur_px)

    def _finish(self, track: _Track, t_ns: int, seen: list[TagSeen], views: list[str],
                prediction: np.ndarray | None) -> GripperFrame:
        """The pose from the body's tags; the fingers' tags ride along (they measure the opening
        once the pose is known) with only their own screening's verdict."""
        name = track.gripper.name
        track.last_ids = frozenset(s.tag_id for s in seen if not s.rejected)
        body = set(track.gripper.tag_ids)
        tags = [s for s in seen if s.tag_id in body]
        finger = [s for s in seen if s.tag_id not in body]
        good = {s.tag_id: s.corners_px for s in tags if not s.rejected}
        prior, turn = self._flip_prior(track, t_ns, prediction)
        fit = None
        if good:
            # The blur weighting is for pupil's shrunk quads: a fitted tag's corners need none.
            unfitted = [s.tag_id for s in tags if not s.rejected and s.blur_px is None]
            motion = self._corner_motion(track, t_ns, prediction, unfitted) if self.config.blur_ref_px > 0 else None
            fit = fit_gripper_pose(self.camera, track.gripper, good, prior, self.config, turn, motion)
        if fit is not None and fit.ambiguity == "unresolved":
            tags = [s if s.rejected else _mark(s, "ambiguous") for s in tags]
            fit = None  # a planar flip nothing can settle: no pose beats a wrong one
        if fit is not None:
            tags = [s if s.tag_id not in fit.rejected_ids or s.rejected else _mark(s, "layout") for s in tags]
            track.history = [*track.history[-1:], (t_ns, fit.T_cam_gripper)]
            track.out_of_view = False
            reason = "measured"
        elif tags:
            tags = [s if s.rejected else _mark(s, "layout") for s in tags]
            reason = "rejected"
        else:
            reason = "not_in_view" if track.out_of_view else "nothing_found"
        return GripperFrame(name, reason, fit, (*tags, *finger), tuple(dict.fromkeys(views)))

    def _corner_motion(self, track: _Track, t_ns: int, prediction: np.ndarray | None, tag_ids: Iterable[int],
                       project: Callable[[np.ndarray], np.ndarray] | None = None) -> dict[int, np.ndarray] | None:
        """Each tag's corners' image motion over one frame period (4, 2), from the prediction's
        velocity, in fisheye pixels (or in those of ``project``: camera-frame points to pixels);
        None without a recent prediction."""
        if (prediction is None or self._frame_dt_ns is None or not track.history
                or track.unseen_s(t_ns) > self.config.max_prediction_s):
            return None
        t1, T1 = track.history[-1]
        obj = track.gripper.tag_corners_gripper()
        ids = [i for i in tag_ids if i in obj]
        if t_ns <= t1 or not ids:
            return None
        points = np.concatenate([obj[i] for i in ids])
        both = np.concatenate((points @ prediction[:3, :3].T + prediction[:3, 3], points @ T1[:3, :3].T + T1[:3, 3]))
        uv = self.camera.project(both)[0] if project is None else project(both)  # one call: the cost is per call
        now, before = uv[:len(points)], uv[len(points):]
        motion = (now - before) * (self._frame_dt_ns / (t_ns - t1))
        return {i: motion[4 * k:4 * k + 4] for k, i in enumerate(ids)}


def _usable(tags: list[TagSeen], gripper: Gripper) -> bool:
    """Whether any of the body's tags passed screening (finger tags alone give no pose)."""
    return any(not s.rejected and s.tag_id in gripper.tag_ids for s in tags)


def _mark(s: TagSeen, why: str) -> TagSeen:
    return replace(s, rejected=why)
