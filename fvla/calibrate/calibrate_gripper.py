"""The ``fvla-calibrate gripper`` job: tags observed in the video, the layout solved, the
as-built gripper.json and its report written."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper
from fvla.calibrate.layout import LayoutConfig, LayoutResult, calibrate_layout, observe_tags
from fvla.files import write_bytes_atomic, write_text_atomic


def calibrate_gripper(video: Path, camera_path: Path, gripper_path: Path, out: Path,
                      config: LayoutConfig = LayoutConfig(), log=lambda m: None) -> dict:
    """The ``gripper`` command as a function: writes the as-built gripper.json and its report."""
    camera = load_camera(camera_path)
    nominal = load_gripper(gripper_path)
    sightings = observe_tags(Path(video), camera, [nominal], log=log)
    result = calibrate_layout(camera, nominal, sightings, config)
    result.gripper.save(out)
    report = {"gripper": nominal.name, "frames_used": result.frames_used,
              "sightings": {str(k): v for k, v in sorted(result.sightings.items())},
              "corrections": {str(k): v for k, v in result.corrections.items()},
              "residual_px": {str(k): v for k, v in result.residual_px.items()}, "warnings": result.warnings}
    stem = out.with_suffix("")
    write_text_atomic(Path(f"{stem}.report.json"), json.dumps(report, indent=1) + "\n")
    ok, png = cv2.imencode(".png", layout_image(result))
    write_bytes_atomic(Path(f"{stem}.report.png"), png.tobytes())
    for warning in result.warnings:
        log(f"warning: {warning}")
    worst = max(result.residual_px.values())
    return {"out": str(out), "frames_used": result.frames_used, "tags": len(result.corrections),
            "max_correction_mm": max(c["mm"] for c in result.corrections.values()),
            "max_correction_deg": max(c["deg"] for c in result.corrections.values()),
            "max_residual_px": worst, "report": f"{stem}.report.png"}


def layout_image(result: LayoutResult) -> np.ndarray:
    """Per tag: its correction (mm, degrees) and its corner residual (px), as bars."""
    rows = sorted(result.corrections)
    canvas = np.full((60 + 28 * len(rows), 760, 3), 255, np.uint8)
    cv2.putText(canvas, f"gripper {result.gripper.name}: tag corrections from nominal and corner residuals "
                f"({result.frames_used} frames)", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    scales = (("mm", 5.0, 120), ("deg", 5.0, 330), ("px", 1.0, 540))
    for x0, name in ((120, "correction mm"), (330, "correction deg"), (540, "residual px")):
        cv2.putText(canvas, name, (x0, 44), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for k, tag in enumerate(rows):
        y = 56 + 28 * k
        cv2.putText(canvas, f"tag {tag}", (10, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        values = (result.corrections[tag]["mm"], result.corrections[tag]["deg"], result.residual_px.get(tag, 0.0))
        for (unit, top, x0), value in zip(scales, values):
            length = int(180 * min(value / top, 1.0))
            colour = (80, 200, 80) if unit != "px" or value < 0.5 else (40, 200, 230) if value < 1 else (60, 60, 230)
            cv2.rectangle(canvas, (x0, y), (x0 + length, y + 18), colour, -1)
            cv2.putText(canvas, f"{value:.2f}", (x0 + length + 4, y + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (0, 0, 0), 1, cv2.LINE_AA)
    return canvas
