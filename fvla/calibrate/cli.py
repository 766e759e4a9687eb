"""``fvla-calibrate``: the calibrations the system needs.

    fvla-calibrate camera INPUT --target target.json --out camera.json [--max-fov-deg F]
                          [--config F] [--set name=value ...]
    fvla-calibrate bench [--synthetic-frames N]

``camera`` fits the fisheye's intrinsics to a video (a well-spread subset of frames is chosen)
or a folder of images of a checkerboard or AprilGrid, and writes camera.json and its report
(``camera.report.json``, ``camera.report.png``); ``bench`` compares it with OpenCV on the
shared real images and on a synthetic 220° AprilGrid recording.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, fields
from pathlib import Path

from fvla.calibrate.board import BoardDetector, detect_rectified
from fvla.calibrate.intrinsics import IntrinsicsConfig, calibrate_intrinsics
from fvla.calibrate.report import write_report
from fvla.calibrate.target import load_target
from fvla.calibrate.views import TargetInput, ViewSelection, find_views
from fvla.config import add_config_arguments, load_config
from fvla.errors import run_command

PROG = "fvla-calibrate"


@dataclass(frozen=True)
class CameraCalibrationConfig(IntrinsicsConfig, ViewSelection):
    partial_boards: bool = True  # in image folders: checkerboards cut off by the edge too
    refine_passes: int = 2  # re-detect in rectified views with the last fit, then fit again
    search_max_px: int = 1200  # videos: search frames shrunk to this size (0: full size)


def calibrate_camera(input_path: Path, target_path: Path, out: Path,
                     config: CameraCalibrationConfig = CameraCalibrationConfig(),
                     log=lambda m: None) -> dict:
    """The ``camera`` command as a function: writes camera.json and its report.

    Views are found in the input (in a video: quickly, at reduced size, in evenly spaced
    frames), fitted, then detected again at full resolution in rectified views made with that
    fit, where the target's edges are straight, and fitted again."""
    target = load_target(target_path)
    source = TargetInput(Path(input_path))
    try:
        width, height = source.size
        full = BoardDetector(target, partial=config.partial_boards and not source.is_video)
        search = full
        if source.is_video and config.search_max_px and max(width, height) > config.search_max_px:
            shrink = max(width, height) / config.search_max_px
            search = full.with_options(exhaustive=False, max_detect_px=config.search_max_px,
                                       quad_decimate=float(min(3, max(1, round(shrink)))))
        views = find_views(source, search, _part(config, ViewSelection), log)
        intrinsics = _part(config, IntrinsicsConfig)
        calib = calibrate_intrinsics(views, width, height, intrinsics)
        images = source.images([v.frame for v in calib.views]) if config.refine_passes else {}
        for n in range(config.refine_passes):
            refined, kept = [], 0
            for view, T in zip(calib.views, calib.T_cam_target):
                better = detect_rectified(full, images[view.frame], calib.camera, T, view)
                if better is not None and len(better.uv_px) >= 0.8 * len(view.uv_px):
                    refined.append(better)
                else:
                    refined.append(view)
                    kept += 1
            previous = calib
            calib = calibrate_intrinsics(refined, width, height, intrinsics, dict(previous.rejected_views))
            log(f"pass {n + 2}: RMS {previous.rms_px:.3f} -> {calib.rms_px:.3f} px with corners found "
                f"in rectified views ({kept} view(s) kept their first corners)")
    finally:
        source.close()
    calib.camera.save(out)
    json_path, png_path = write_report(calib, out)
    for name, why in calib.rejected_views.items():
        log(f"rejected {name}: {why}")
    for warning in calib.warnings:
        log(f"warning: {warning}")
    K = calib.camera.K
    return {"out": str(out), "rms_px": round(calib.rms_px, 4), "images_used": len(calib.views),
            "input_images": source.count, "rejected_views": len(calib.rejected_views),
            "rejected_corners": calib.rejected_corners, "fx": round(K[0, 0], 3), "fy": round(K[1, 1], 3),
            "cx": round(K[0, 2], 3), "cy": round(K[1, 2], 3),
            "max_fov_deg": calib.camera.max_fov_deg, "report": str(png_path), "warnings": len(calib.warnings)}


def _part(config, cls):
    return cls(**{f.name: getattr(config, f.name) for f in fields(cls)})


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("camera", help="fit the fisheye's intrinsics to views of a target")
    c.add_argument("input", type=Path, help="a video, or a folder of images")
    c.add_argument("--target", type=Path, required=True, help="target.json (checkerboard or aprilgrid)")
    c.add_argument("--out", type=Path, required=True, help="camera.json to write")
    c.add_argument("--max-fov-deg", type=float, help="the valid field to write (default: as far "
                                                     "as corners were seen)")
    add_config_arguments(c, "CameraCalibrationConfig")
    b = sub.add_parser("bench", help="compare with cv2.fisheye.calibrate; prints JSON")
    b.add_argument("--synthetic-frames", type=int, default=240,
                   help="frames of the synthetic AprilGrid recording (0: skip it)")
    b.add_argument("--scale", type=float, default=1.0, help="synthetic image size relative to 1944²")
    return parser


def run(args: argparse.Namespace) -> None:
    if args.command == "bench":
        from fvla.calibrate.bench import main_bench

        main_bench(args.synthetic_frames, args.scale)
        return
    overrides = list(args.set or [])
    if args.max_fov_deg is not None:
        overrides.append(f"max_fov_deg={args.max_fov_deg}")
    config = load_config(CameraCalibrationConfig, args.config, overrides)
    summary = calibrate_camera(args.input, args.target, args.out, config,
                               log=lambda m: print(f"{PROG} {m}", flush=True))
    print(f"{PROG}: {json.dumps(summary)}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
