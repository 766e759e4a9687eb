"""The ``fvla-calibrate camera`` job: views found in the input, fitted, found again in
rectified views with that fit, fitted again; camera.json and its report written."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from fvla.calibrate.board import BoardDetector, detect_rectified
from fvla.calibrate.intrinsics import Calibration, IntrinsicsConfig, calibrate_intrinsics
from fvla.calibrate.report import write_report
from fvla.calibrate.target import load_target
from fvla.calibrate.views import TargetInput, ViewSelection, find_views


@dataclass(frozen=True)
class CameraCalibrationConfig(IntrinsicsConfig, ViewSelection):
    partial_boards: bool = True  # in image folders: checkerboards cut off by the edge too
    refine_passes: int = 2  # re-detect in rectified views with the last fit, then fit again
    search_max_px: int = 1200  # videos: search frames shrunk to this size (0: full size)


def fit_camera(input_path: Path, target_path: Path,
               config: CameraCalibrationConfig = CameraCalibrationConfig(),
               log=lambda m: None) -> tuple[Calibration, int]:
    """The calibration and the number of images (or frames) in the input.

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
    return calib, source.count


def calibrate_camera(input_path: Path, target_path: Path, out: Path,
                     config: CameraCalibrationConfig = CameraCalibrationConfig(),
                     log=lambda m: None) -> dict:
    """The ``camera`` command as a function: writes camera.json and its report."""
    calib, n_input = fit_camera(input_path, target_path, config, log)
    calib.camera.save(out)
    json_path, png_path = write_report(calib, out)
    for name, why in calib.rejected_views.items():
        log(f"rejected {name}: {why}")
    for warning in calib.warnings:
        log(f"warning: {warning}")
    K = calib.camera.K
    return {"out": str(out), "rms_px": round(calib.rms_px, 4), "images_used": len(calib.views),
            "input_images": n_input, "rejected_views": len(calib.rejected_views),
            "rejected_corners": calib.rejected_corners, "fx": round(K[0, 0], 3), "fy": round(K[1, 1], 3),
            "cx": round(K[0, 2], 3), "cy": round(K[1, 2], 3),
            "max_fov_deg": calib.camera.max_fov_deg, "report": str(png_path), "warnings": len(calib.warnings)}


def _part(config, cls):
    return cls(**{f.name: getattr(config, f.name) for f in fields(cls)})
