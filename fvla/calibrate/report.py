"""The camera calibration's report: the numbers (JSON) and a picture a user reads at a glance.

The picture has the coverage map on the left (every corner used, where it was seen in the
image, coloured by its reprojection error; rejected corners as crosses; circles at 90° from the
axis and at the valid field's rim) and the per-view errors on the right.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from fvla.calibrate.intrinsics import Calibration
from fvla.files import write_bytes_atomic, write_text_atomic

MAP_PX = 720
BAR_W = 520
COLD, WARM, HOT = (80, 200, 80), (40, 200, 230), (60, 60, 230)  # BGR: < 0.5, < 1, >= 1 px


def coverage_by_angle(calib: Calibration, bin_deg: float = 10.0) -> dict[str, int]:
    counts: dict[str, int] = {}
    for v, T in zip(calib.views, calib.T_cam_target):
        p = v.points_target @ T[:3, :3].T + T[:3, 3]
        theta = np.degrees(np.arctan2(np.hypot(p[:, 0], p[:, 1]), p[:, 2]))
        for b in (theta // bin_deg).astype(int):
            key = f"{b * bin_deg:.0f}-{(b + 1) * bin_deg:.0f}"
            counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: float(kv[0].split("-")[0])))


def report_dict(calib: Calibration) -> dict:
    cam = calib.camera
    return {
        "rms_px": round(calib.rms_px, 4), "images_used": len(calib.views),
        "K": np.round(cam.K, 4).tolist(), "D": [round(float(d), 8) for d in cam.D],
        "std": {k: round(v, 6) for k, v in calib.std.items()}, "max_fov_deg": cam.max_fov_deg,
        "theta_max_seen_deg": round(calib.theta_max_seen_deg, 2),
        "views": [{"name": v.name, "points": int(len(v.uv_px)), "partial": v.partial,
                   "rms_px": round(r, 4)} for v, r in zip(calib.views, calib.view_rms_px)],
        "rejected_views": calib.rejected_views, "rejected_corners": calib.rejected_corners,
        "corners_by_angle_deg": coverage_by_angle(calib), "warnings": calib.warnings,
    }


def _colour(err: float) -> tuple[int, int, int]:
    return COLD if err < 0.5 else WARM if err < 1.0 else HOT


def report_image(calib: Calibration) -> np.ndarray:
    cam = calib.camera
    scale = MAP_PX / max(cam.width, cam.height)
    canvas = np.full((MAP_PX + 60, MAP_PX + BAR_W, 3), 255, np.uint8)
    left = canvas[60:60 + int(cam.height * scale), : int(cam.width * scale)]
    left[:] = 40
    centre = (int(cam.K[0, 2] * scale), int(cam.K[1, 2] * scale))
    for theta_deg, colour in ((90.0, (150, 150, 150)), (cam.max_fov_deg / 2, (220, 220, 220))):
        if theta_deg <= cam.max_fov_deg / 2 + 1e-9:
            ray = np.array([[math.sin(math.radians(theta_deg)) * math.cos(a),
                             math.sin(math.radians(theta_deg)) * math.sin(a),
                             math.cos(math.radians(theta_deg))] for a in np.linspace(0, 2 * math.pi, 181)])
            uv, _ = cam.project(ray)
            cv2.polylines(left, [np.round(uv * scale).astype(np.int32)], True, colour, 1, cv2.LINE_AA)
    for v, r in zip(calib.views, calib.residuals_px):
        for (u, w), e in zip(v.uv_px * scale, r):
            p = (int(round(u)), int(round(w)))
            if np.isnan(e).any():
                cv2.drawMarker(left, p, HOT, cv2.MARKER_TILTED_CROSS, 7, 1)
            else:
                cv2.circle(left, p, 2, _colour(float(np.hypot(*e))), -1)
    cv2.circle(left, centre, 3, (255, 255, 255), -1)
    title = (f"RMS {calib.rms_px:.3f} px, {len(calib.views)} views, {len(calib.rejected_views)} rejected, "
             f"{calib.rejected_corners} corners rejected; fx {cam.K[0, 0]:.2f} fy {cam.K[1, 1]:.2f} "
             f"cx {cam.K[0, 2]:.2f} cy {cam.K[1, 2]:.2f}")
    cv2.putText(canvas, title, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, f"corners out to {calib.theta_max_seen_deg:.0f} deg; circles: 90 deg and the "
                f"valid field ({cam.max_fov_deg:.0f} deg); green < 0.5 px, yellow < 1 px, red >= 1 px, x rejected",
                (8, 46), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    # per-view RMS bars
    x0, top = MAP_PX + 110, 70
    worst = max(calib.view_rms_px + [1.0])
    row_h = max(6, min(18, (MAP_PX - 20) // max(len(calib.views), 1)))
    for k, (v, r) in enumerate(zip(calib.views, calib.view_rms_px)):
        y = top + k * row_h
        length = int((BAR_W - 130) * r / worst)
        cv2.rectangle(canvas, (x0, y), (x0 + length, y + row_h - 2), _colour(r), -1)
        if row_h >= 10:
            cv2.putText(canvas, v.name[-14:], (MAP_PX + 8, y + row_h - 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.33, (0, 0, 0), 1, cv2.LINE_AA)
            cv2.putText(canvas, f"{r:.2f}", (x0 + length + 4, y + row_h - 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.33, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def write_report(calib: Calibration, camera_json: Path) -> tuple[Path, Path]:
    """``<name>.report.json`` and ``<name>.report.png`` beside the camera.json."""
    stem = camera_json.with_suffix("")
    json_path, png_path = Path(f"{stem}.report.json"), Path(f"{stem}.report.png")
    write_text_atomic(json_path, json.dumps(report_dict(calib), indent=1) + "\n")
    ok, png = cv2.imencode(".png", report_image(calib))
    write_bytes_atomic(png_path, png.tobytes())
    return json_path, png_path
