"""``fvla-render``: render what the policy sees of a frame, and time it.

    fvla-render sheet [IMAGE|VIDEO --camera camera.json [--frame N] [--track track.csv]]
                      [--point X,Y,Z ...] [--direction X,Y,Z ...]
                      [--front] [--random N] [--fov-deg F] [--config render.json]
                      [--set name=value ...] --out sheet.png
    fvla-render bench [--camera camera.json] [--repeats N] [--torch-device cpu|cuda]

Without an IMAGE, ``sheet`` renders the embedded default: a ray-cast tabletop frame of the
paper's camera with two tool points, each followed by a local view.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from fvla.calibrate.camera import FisheyeCamera, load_camera, paper_camera
from fvla.collect.scene import Sphere, TabletopScene, render_fisheye
from fvla.collect.raw import VIDEO_SUFFIXES
from fvla.collect.reader import FrameReader
from fvla.config import add_config_arguments, load_config
from fvla.errors import FvlaError, run_command
from fvla.files import write_bytes_atomic
from fvla.render.bench import BENCH_TOOLS, main_bench
from fvla.render.config import RenderConfig
from fvla.render.focal import lead_view
from fvla.render.renderer import Renderer
from fvla.render.sheet import COLOURS, contact_sheet
from fvla.render.views import VirtualView, front_camera_view, random_view
from fvla.trackfile import read_track, tool_points_at

PROG = "fvla-render"


def parse_vector(text: str) -> np.ndarray:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z (three numbers), got {text!r}")
    return np.array(values)


def default_frame(camera: FisheyeCamera) -> tuple[np.ndarray, list[np.ndarray]]:
    """The embedded default: a tabletop frame with a coloured sphere at each bench tool point."""
    points = [np.array(x) for x, _ in BENCH_TOOLS]
    spheres = tuple(Sphere(tuple(p), 0.03, tuple(c / 255 for c in COLOURS[k]))
                    for k, p in enumerate(points))
    scene = TabletopScene(spheres=spheres, pixel_rad=1.0 / camera.K[0, 0])
    return render_fisheye(camera, scene.shade), points


def read_image(path: Path, camera: FisheyeCamera, frame: int = 0) -> np.ndarray:
    """An RGB frame: the image at ``path``, or frame ``frame`` of the video at ``path``."""
    if path.suffix.lower() in VIDEO_SUFFIXES:
        if not path.exists():
            raise FvlaError(f"cannot read video {path}: no such file")
        with FrameReader(path) as reader:
            image = reader.read(frame).image
        camera.check_image_size(image.shape[1], image.shape[0], what=f"video {path}")
        return image
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FvlaError(f"cannot read image {path}: not found or not an image format OpenCV reads")
    camera.check_image_size(image.shape[1], image.shape[0], what=f"image {path}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def render_sheet(out: Path, image_path: Path | None = None, camera_path: Path | None = None,
                 points: list[np.ndarray] = (), directions: list[np.ndarray] = (),
                 front: bool = False, n_random: int = 0, seed: int = 0,
                 fov_deg: float | None = None, config: RenderConfig = RenderConfig(),
                 frame: int = 0, track_path: Path | None = None) -> list[VirtualView]:
    """Render the global view and local views of a frame (an image, or frame ``frame`` of a
    video) to a PNG contact sheet; returns the local views drawn. A track.csv adds a view at
    each tracked gripper's tool point in that frame."""
    if image_path is not None and camera_path is None:
        raise FvlaError(f"{image_path} needs the camera that took it: pass --camera camera.json")
    camera = load_camera(camera_path) if camera_path else paper_camera()
    points = list(points)
    if image_path is None:
        image, default_points = default_frame(camera)
        if not (points or directions or front or n_random):
            points = default_points
    else:
        image = read_image(image_path, camera, frame)
        if track_path is not None:
            tracked = tool_points_at(read_track(track_path), frame)
            if not tracked:
                raise FvlaError(f"{track_path} has no gripper with a pose in frame {frame}")
            points += list(tracked.values())
        if not (points or directions or front or n_random):
            raise FvlaError("say what to look at: --point X,Y,Z, --direction X,Y,Z, --front or --random N")
    fov = fov_deg if fov_deg is not None else config.nominal_fov_deg
    size = config.view_size_px
    views = [lead_view(camera, p, np.zeros(3), config) if fov_deg is None
             else VirtualView.from_fov(p, fov, size, size) for p in points]
    views += [VirtualView.from_fov(d, fov, size, size) for d in directions]
    if front:
        views.append(front_camera_view(size_px=size))
    rng = np.random.default_rng(seed)
    views += [random_view(camera, rng, fov, size) for _ in range(n_random)]
    renderer = Renderer(camera, config)
    obs = renderer.observe(image, views)
    if image_path is None:
        title = "synthetic tabletop, paper camera"
    elif image_path.suffix.lower() in VIDEO_SUFFIXES:
        title = f"{image_path.name}, frame {frame}"
    else:
        title = image_path.name
    sheet = contact_sheet(renderer, obs, title)
    ok, png = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if not ok:
        raise FvlaError(f"could not encode the contact sheet for {out}")
    write_bytes_atomic(out, png.tobytes())
    return views


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    sheet = sub.add_parser("sheet", help="render a frame's views to a PNG contact sheet")
    sheet.add_argument("image", nargs="?", type=Path,
                       help="fisheye image or video (default: a synthetic frame)")
    sheet.add_argument("--frame", type=int, default=0, help="which frame of a video (default 0)")
    sheet.add_argument("--track", type=Path, help="track.csv: a local view per tracked tool point")
    sheet.add_argument("--camera", type=Path, help="camera.json of the camera that took IMAGE")
    sheet.add_argument("--point", type=parse_vector, action="append", default=[],
                       help="3D tool point X,Y,Z (m, camera frame) to centre a local view on")
    sheet.add_argument("--direction", type=parse_vector, action="append", default=[],
                       help="viewing direction X,Y,Z (camera frame)")
    sheet.add_argument("--front", action="store_true", help="add the 90° front-camera view")
    sheet.add_argument("--random", type=int, default=0, metavar="N", help="add N random views")
    sheet.add_argument("--seed", type=int, default=0)
    sheet.add_argument("--fov-deg", type=float, help="local views' field of view (default: nominal_fov_deg)")
    sheet.add_argument("--out", type=Path, required=True, help="PNG to write")

    bench = sub.add_parser("bench", help="time the observation against the OpenCV baseline")
    bench.add_argument("--camera", type=Path, help="camera.json (default: the paper's camera)")
    bench.add_argument("--repeats", type=int, default=300)
    bench.add_argument("--torch-device", help="also time the batched torch path on this device")

    for p in (sheet, bench):
        add_config_arguments(p, "RenderConfig")
    return parser


def run(args: argparse.Namespace) -> None:
    config = load_config(RenderConfig, args.config, args.set)
    if args.command == "sheet":
        views = render_sheet(args.out, args.image, args.camera, args.point, args.direction,
                             args.front, args.random, args.seed, args.fov_deg, config,
                             args.frame, args.track)
        print(f"{PROG}: wrote {args.out} (global view + {len(views)} local views)")
    else:
        camera = load_camera(args.camera) if args.camera else paper_camera()
        image, _ = default_frame(camera)
        main_bench(camera, image, config, args.repeats, args.torch_device)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
