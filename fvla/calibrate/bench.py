"""``fvla-calibrate bench``: the camera calibration against ``cv2.fisheye.calibrate``, side by side.

1. The shared real images (``../shared/data/ocamcalib-fisheye1``): on the nine images where
   OpenCV's quick detector finds the full board, both fits get the same corners; then ours on
   every image where the project's detector finds the board, partial boards included.
2. A synthetic 220° AprilGrid recording from the synthetic world, whose true camera is known:
   our whole pipeline (frame selection, rectified re-detection), and OpenCV on the same corners.
3. A synthetic gripper with misplaced tags: the layout recovered against the truth (baseline:
   the nominal layout's own error).

Prints one JSON line.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from fvla.calibrate.board import BoardDetector, BoardView
from fvla.calibrate.camera import load_camera
from fvla.calibrate.intrinsics import calibrate_intrinsics
from fvla.calibrate.target import load_target
from fvla.calibrate.views import TargetInput, find_views, ViewSelection

FISHEYE1 = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ocamcalib-fisheye1"


def opencv_calibrate(views: list[BoardView], size: tuple[int, int]) -> dict:
    """``cv2.fisheye.calibrate`` as its documentation suggests for a fisheye (recompute
    extrinsics, fixed skew), started from an equidistant guess at the image centre."""
    obj = [v.points_target.reshape(-1, 1, 3).astype(np.float64) for v in views]
    img = [v.uv_px.reshape(-1, 1, 2).astype(np.float64) for v in views]
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    try:
        rms, K, D, _, _ = cv2.fisheye.calibrate(
            obj, img, size, None, None, flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10))
    except cv2.error as exc:
        return {"failed": str(exc).strip().splitlines()[-1][:160]}
    return {"rms_px": round(float(rms), 4), "fx": round(K[0, 0], 3), "fy": round(K[1, 1], 3),
            "cx": round(K[0, 2], 3), "cy": round(K[1, 2], 3)}


def _ours(calib) -> dict:
    K = calib.camera.K
    return {"rms_px": round(calib.rms_px, 4), "fx": round(K[0, 0], 3), "fy": round(K[1, 1], 3),
            "cx": round(K[0, 2], 3), "cy": round(K[1, 2], 3), "views": len(calib.views),
            "rejected_corners": calib.rejected_corners}


def bench_fisheye1(folder: Path = FISHEYE1) -> dict:
    target = load_target(folder / "target.json")
    source = TargetInput(folder)
    quick = find_views(source, BoardDetector(target, partial=False, exhaustive=False), ViewSelection())
    ours_nine = calibrate_intrinsics(quick, *source.size)
    cv_nine = opencv_calibrate(quick, source.size)
    every = find_views(source, BoardDetector(target), ViewSelection())
    ours_all = calibrate_intrinsics(every, *source.size)
    full = [v for v in every if not v.partial]
    out = {"images": source.count, "full_board_quick_detector": len(quick),
           "ours_same_views": _ours(ours_nine), "opencv_same_views": cv_nine,
           "ours_all_views": {**_ours(ours_all), "partial_views": sum(v.partial for v in every)},
           "opencv_full_boards_of_all": {**opencv_calibrate(full, source.size), "views": len(full)}}
    if "failed" not in cv_nine:
        out["same_views_diff_px"] = {k: round(abs(out["ours_same_views"][k] - cv_nine[k]), 3)
                                     for k in ("fx", "fy", "cx", "cy")}
    source.close()
    return out


def bench_synthetic(frames: int, scale: float) -> dict:
    from fvla.calibrate.calibrate_camera import fit_camera
    from fvla.collect.synth import SynthConfig, synth

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        config = SynthConfig(episodes=0, robot_episodes=0, calibration_frames=frames, scale=scale,
                             calibration_targets="aprilgrid")
        synth(tmp, config, log=lambda m: None)
        folder = tmp / "calibration" / "aprilgrid"
        truth = load_camera(folder / "camera.json")
        t0 = time.perf_counter()
        calib, _ = fit_camera(folder / "calib.mp4", folder / "target.json")
        seconds = time.perf_counter() - t0
    ours = calib.camera
    cv = opencv_calibrate(calib.views, (truth.width, truth.height))  # the very corners we fitted
    Kt, Ko = truth.K, ours.K
    result = {"camera": f"{truth.width}x{truth.height} {truth.max_fov_deg:g}deg", "frames": frames,
              "true": {"fx": Kt[0, 0], "fy": Kt[1, 1], "cx": Kt[0, 2], "cy": Kt[1, 2]},
              "ours": {"rms_px": round(calib.rms_px, 4), "views": len(calib.views),
                       "fx": round(Ko[0, 0], 3), "fy": round(Ko[1, 1], 3), "cx": round(Ko[0, 2], 3),
                       "cy": round(Ko[1, 2], 3), "max_fov_deg": ours.max_fov_deg, "seconds": round(seconds, 1)},
              "ours_focal_error_pct": round(100 * max(abs(Ko[0, 0] / Kt[0, 0] - 1), abs(Ko[1, 1] / Kt[1, 1] - 1)), 4),
              "ours_principal_point_error_px": round(float(np.hypot(Ko[0, 2] - Kt[0, 2], Ko[1, 2] - Kt[1, 2])), 3),
              "opencv": cv}
    if "failed" not in cv:
        result["opencv_focal_error_pct"] = round(100 * max(abs(cv["fx"] / Kt[0, 0] - 1), abs(cv["fy"] / Kt[1, 1] - 1)), 4)
        result["opencv_principal_point_error_px"] = round(float(np.hypot(cv["cx"] - Kt[0, 2], cv["cy"] - Kt[1, 2])), 3)
    return result


def bench_gripper(frames: int, scale: float) -> dict:
    """A gripper whose tags sit up to 3 mm and 2° off nominal, turned before the lens: the
    layout recovered from the nominal file, against the truth in the same gauge."""
    from fvla.calibrate.gripper import load_gripper
    from fvla.calibrate.calibrate_gripper import calibrate_gripper
    from fvla.calibrate.layout import layout_errors
    from fvla.collect.synth import SynthConfig, synth

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synth(tmp, SynthConfig(episodes=0, robot_episodes=0, calibration_frames=0, scale=scale,
                               gripper_calibration_frames=frames), log=lambda m: None)
        folder = tmp / "calibration" / "gripper"
        t0 = time.perf_counter()
        summary = calibrate_gripper(folder / "calib.mp4", folder / "camera.json",
                                    folder / "left.gripper.json", tmp / "ours.json")
        seconds = time.perf_counter() - t0
        nominal, truth = load_gripper(folder / "left.gripper.json"), load_gripper(folder / "truth" / "left.gripper.json")
        ours = load_gripper(tmp / "ours.json")
    before = layout_errors(nominal, truth, nominal)
    after = layout_errors(ours, truth, nominal)
    return {"frames": frames, "frames_used": summary["frames_used"], "seconds": round(seconds, 1),
            "nominal_error_mm_max": round(max(e[0] for e in before.values()), 3),
            "nominal_error_deg_max": round(max(e[1] for e in before.values()), 3),
            "error_mm_max": round(max(e[0] for e in after.values()), 3),
            "error_deg_max": round(max(e[1] for e in after.values()), 3),
            "error_mm_median": round(float(np.median([e[0] for e in after.values()])), 3),
            "error_deg_median": round(float(np.median([e[1] for e in after.values()])), 3),
            "max_residual_px": summary["max_residual_px"]}


def bench_arms(poses: int, scale: float) -> dict:
    """A synthetic arm-calibration recording (both arms take their grippers through ``poses``
    wrist poses; the flange 19 cm behind the gripper frame): both transforms per arm against
    the truth, and OpenCV's closed form alone as the baseline."""
    from fvla.calibrate.calibrate_arms import arms_errors, calibrate_arms
    from fvla.collect.synth import SynthConfig, synth

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synth(tmp, SynthConfig(episodes=0, robot_episodes=0, calibration_frames=0, scale=scale,
                               arm_calibration_poses=poses), log=lambda m: None)
        t0 = time.perf_counter()
        calibrate_arms(tmp / "robot", tmp / "arms.json")
        seconds_used = time.perf_counter() - t0
        truth = json.loads((tmp / "robot" / "truth" / "arms.json").read_text())
        ours = json.loads((tmp / "arms.json").read_text())
    return {"poses": poses, "seconds": round(seconds_used, 1),
            "frames": {a: ours[a]["frames"] for a in ours},
            "errors": arms_errors(ours, truth),
            "opencv_closed_form_errors": arms_errors({a: ours[a]["closed_form"] for a in ours}, truth),
            "residual_mm": {a: ours[a]["residual_mm"] for a in ours},
            "tcp_reproj_px": {a: ours[a]["tcp_reproj_px"] for a in ours},
            "std_mm": {a: ours[a]["std_mm"] for a in ours}}


def main_bench(synthetic_frames: int, scale: float, gripper_frames: int = 300,
               arm_poses: int = 10) -> dict:
    result: dict = {"bench": "calibrate"}
    if (FISHEYE1 / "target.json").exists():
        result["fisheye1"] = bench_fisheye1()
    if synthetic_frames:
        result["synthetic_aprilgrid"] = bench_synthetic(synthetic_frames, scale)
    if gripper_frames:
        result["synthetic_gripper"] = bench_gripper(gripper_frames, scale)
    if arm_poses:
        result["synthetic_arms"] = bench_arms(arm_poses, scale)
    result["targets"] = {"fisheye1_rms_no_worse_than_opencv": True, "fisheye1_within_px_of_opencv": 0.5,
                         "synthetic_focal_error_pct": 0.1, "synthetic_principal_point_error_px": 0.5,
                         "gripper_error_mm": 0.3, "gripper_error_deg": 0.2,
                         "arms_error_mm": 1.0, "arms_error_deg": 0.2}
    print(json.dumps(result))
    return result
