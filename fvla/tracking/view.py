"""``fvla-track view``: one episode's tracking in Rerun, to see that a track is right before
trusting it (a ``.rrd`` file, or a live viewer).

On one time line (``frame``, and ``capture_time`` from the stamps):

- ``fisheye/image``: the frames (JPEG, scaled by ``image_scale``; every 2D overlay is in the
  scaled image's pixels), with ``fisheye/<gripper>/detected`` (each tag's quad and id as
  detected) and ``fisheye/<gripper>/reprojected`` (the tag outlines of the track's pose, coloured
  by its status);
- ``world/<gripper>/per_frame`` and ``world/<gripper>/track``: the per-frame and the smoothed
  (or tracked) ``T_cam_gripper`` as 3D frames in the camera frame, and ``world/<gripper>/trajectory``
  the track's TCP path coloured by status (measured green, interpolated amber, lost absent);
- ``views/<gripper>``: the perspective local view at the TCP that the renderer makes from the frame;
- ``plots/<gripper>/...``: reprojection error, position sigma, the open/closed state (when the
  track has one), and the state stage's per-frame P(open), decoded posterior and, where finger
  tags measured it, the opening in mm (``p_open``, ``p_decoded``, ``width_mm``) as time series.

Rerun has no fisheye camera model (its ``Pinhole`` is perspective only), so the image is a 2D
view with 2D overlays, and the poses live in a 3D view of the camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from fvla.calibrate import se3
from fvla.calibrate.camera import FisheyeCamera
from fvla.calibrate.gripper import Gripper
from fvla.collect.ingest import episode_dir, open_episode
from fvla.errors import FvlaError
from fvla.files import read_csv_rows
from fvla.render.renderer import Renderer
from fvla.render.views import point_view
from fvla.trackfile import read_track, row_pose
from fvla.tracking.detections import read_tags
from fvla.tracking.smooth import read_sigmas

STATUS_RGB = {"measured": (60, 200, 90), "interpolated": (240, 170, 40), "lost": (200, 60, 60)}


@dataclass(frozen=True)
class ViewConfig:
    image_scale: float = 0.5  # the frames' size in the recording, relative to the video's
    jpeg_quality: int = 80
    local_view_fov_deg: float = 50.0
    local_view_px: int = 224
    every: int = 1  # log every k-th frame's image (the poses and plots are logged for all)

    def __post_init__(self) -> None:
        if not 0 < self.image_scale <= 1 or not 1 <= self.jpeg_quality <= 100 or self.every < 1:
            raise ValueError("need 0 < image_scale <= 1, 1 <= jpeg_quality <= 100 and every >= 1")


def _poses(rows: list[dict[str, str]]) -> dict[tuple[int, str], tuple[np.ndarray | None, dict[str, str]]]:
    return {(int(r["frame"]), r["gripper"]): (row_pose(r), r) for r in rows}


def find_episode(path: str | Path) -> tuple[Path, str]:
    """(WORK, episode id) of an episode folder ``WORK/<episode>`` (ids may hold slashes)."""
    folder = Path(path).resolve()
    for work in folder.parents:
        if (work / "episodes.csv").exists() and (work / "ingest.json").exists():
            return work, folder.relative_to(work).as_posix()
    raise FvlaError(f"{path}: not an episode folder of an ingested work folder (WORK/<episode>)")


def write_view(work: str | Path, episode: str, camera: FisheyeCamera, grippers: list[Gripper],
               out: str | Path | None = None, config: ViewConfig = ViewConfig(),
               spawn: bool = False) -> Path | None:
    """Log one tracked episode to ``out`` (a .rrd file; default ``WORK/<episode>/track.rrd``),
    or to a live viewer when ``spawn``. Returns the file written."""
    work = Path(work)
    folder = episode_dir(work, episode)
    if not (folder / "track.csv").exists():
        raise FvlaError(f"{folder}: no track.csv; run fvla-track run (or detect) on this episode first")
    track = _poses(read_track(folder / "track.csv"))
    per_frame = _poses(read_track(folder / "poses.csv")) if (folder / "poses.csv").exists() else {}
    tags = read_tags(folder / "tags.csv", used_only=False) if (folder / "tags.csv").exists() else []
    sigma = {k: pos_mm for k, (pos_mm, _) in read_sigmas(folder / "track_sigma.csv").items()}
    states = _read_states(folder / "state.csv")
    by_frame: dict[int, list] = {}
    for t in tags:
        by_frame.setdefault(t.frame, []).append(t)
    corners = {g.name: g.tag_corners_gripper() for g in grippers}
    renderer = Renderer(camera)
    s = config.image_scale

    rec = rr.RecordingStream("fvla-track", recording_id=f"fvla-track/{episode}")
    path = None
    if spawn:
        rec.spawn()
    else:
        path = Path(out) if out is not None else folder / "track.rrd"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.part")
        rec.save(tmp)
    rec.log("world", rr.ViewCoordinates.RDF, static=True)  # OpenCV's camera frame: x right, y down, z forward
    for g in grippers:
        _log_trajectory(rec, g.name, track)
        for part in ("track", "per_frame"):
            rec.log(f"world/{g.name}/{part}", rr.TransformAxes3D(0.05 if part == "track" else 0.03), static=True)
    with open_episode(work, episode, colour="rgb") as reader:
        for frame in reader:
            k = frame.index
            rec.set_time("frame", sequence=k)
            rec.set_time("capture_time", timestamp=np.datetime64(int(frame.t_ns), "ns"))
            if k % config.every == 0:
                small = cv2.resize(frame.image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
                ok, jpeg = cv2.imencode(".jpg", small[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
                rec.log("fisheye/image", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
            for g in grippers:
                _log_frame(rec, g, k, frame.image, by_frame.get(k, []), track.get((k, g.name)),
                           per_frame.get((k, g.name)), sigma.get((k, g.name)), corners[g.name], camera,
                           renderer, config, log_view=k % config.every == 0)
                for column, value in states.get((k, g.name), {}).items():
                    rec.log(f"plots/{g.name}/{column}", rr.Scalars(value))
    if path is not None:
        rec.flush()
        rec.disconnect()
        tmp.replace(path)
    return path


def _read_states(path: Path) -> dict[tuple[int, str], dict[str, float]]:
    """(frame, gripper) -> the state stage's P(open), posterior and opening (mm), where it wrote
    them (a state.csv from before finger tags has no width_m)."""
    if not path.exists():
        return {}
    out = {}
    for r in read_csv_rows(path, ("frame", "gripper", "p_open", "p_decoded"), "state.csv", "run fvla-track state first"):
        values = {c: float(r[c]) for c in ("p_open", "p_decoded") if r[c]}
        if r.get("width_m"):
            values["width_mm"] = 1e3 * float(r["width_m"])
        out[(int(r["frame"]), r["gripper"])] = values
    return out


def _log_trajectory(rec: rr.RecordingStream, name: str, track: dict) -> None:
    points, colours = [], []
    for (k, g), (T, row) in sorted(track.items()):
        if g == name and T is not None:
            points.append(T[:3, 3])
            colours.append(STATUS_RGB[row["status"]])
    if points:
        rec.log(f"world/{name}/trajectory", rr.Points3D(np.array(points), colors=np.array(colours), radii=0.002),
                static=True)


def _log_frame(rec: rr.RecordingStream, g: Gripper, k: int, image: np.ndarray, tags: list, tracked, per_frame,
               sigma_mm: float | None, corners: dict[int, np.ndarray], camera: FisheyeCamera, renderer: Renderer,
               config: ViewConfig, log_view: bool) -> None:
    s = config.image_scale
    name = g.name
    mine = [t for t in tags if t.gripper == name]
    if mine:
        rec.log(f"fisheye/{name}/detected", rr.LineStrips2D(
            [np.vstack((t.corners_px, t.corners_px[:1])) * s for t in mine],
            labels=[f"{t.tag_id}{' (' + t.rejected + ')' if t.rejected else ''}" for t in mine],
            colors=[(230, 230, 60) if not t.rejected else (200, 60, 60) for t in mine]))
    else:
        rec.log(f"fisheye/{name}/detected", rr.Clear(recursive=False))
    T, row = tracked if tracked is not None else (None, None)
    if T is not None:
        strips = []
        for c in corners.values():
            uv, ok = camera.project(c @ T[:3, :3].T + T[:3, 3])
            if ok.all():
                strips.append(np.vstack((uv, uv[:1])) * s)
        rec.log(f"fisheye/{name}/reprojected", rr.LineStrips2D(strips, colors=STATUS_RGB[row["status"]]))
        rec.log(f"world/{name}/track", rr.Transform3D(translation=T[:3, 3],
                                                       quaternion=rr.Quaternion(xyzw=se3.quat_from_rotation(T[:3, :3]))))
        if row["reproj_px"]:
            rec.log(f"plots/{name}/reproj_px", rr.Scalars(float(row["reproj_px"])))
        if row["open"]:
            rec.log(f"plots/{name}/open", rr.Scalars(float(row["open"])))
        if log_view:
            view = point_view(T[:3, 3], config.local_view_fov_deg, config.local_view_px)
            rec.log(f"views/{name}", rr.Image(renderer.local_view(image, view)))
    else:
        rec.log(f"fisheye/{name}/reprojected", rr.Clear(recursive=False))
    if per_frame is not None and per_frame[0] is not None:
        P = per_frame[0]
        rec.log(f"world/{name}/per_frame", rr.Transform3D(translation=P[:3, 3],
                                                           quaternion=rr.Quaternion(xyzw=se3.quat_from_rotation(P[:3, :3]))))
    if sigma_mm is not None:
        rec.log(f"plots/{name}/pos_sigma_mm", rr.Scalars(sigma_mm))
