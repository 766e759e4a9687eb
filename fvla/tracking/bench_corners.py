"""``fvla-track bench-corners``: tag corners against ray-cast truth, pupil-apriltags' own and the
corner fit's (tag_fit.py), tag by tag, away from everything else the tracker does.

Single tag plates rendered by the synthetic world's ray caster (its anti-aliasing, its motion
blur over the exposure) through the paper's lens on a 1600² sensor: random distances, off-axis
angles out past 90°, tilts up to 65° and speeds up to 0.6 m/s, on a black, a grey and a white
surround (a larger plate right behind the tag). Each is detected in a perspective view around
it magnified as the tracker magnifies (``target_tag_px``), and both sets of corners are compared
with the true corners at mid-exposure projected into that view. The fit is given the true
motion over a frame at the synthetic camera's exposure share (a quarter) as its guess of b, as
the tracker's learned share would give it. Reported per surround, tilt and blur: the tag's
scale error (its mean side against the truth's; a scale error is a depth error) as a mean and
a 95th percentile, and the median corner error in view pixels. Prints one JSON line.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np

from fvla.calibrate import se3
from fvla.calibrate.camera import paper_camera
from fvla.calibrate.tags import black_square_modules, bordered_size_m
from fvla.collect.primitives import Quad
from fvla.collect.synth import scaled_camera
from fvla.collect.textures import tag_albedo
from fvla.collect.world import World
from fvla.render.renderer import Renderer
from fvla.render.views import view_around
from fvla.tracking.apriltag import ViewDetector
from fvla.tracking.config import DetectConfig
from fvla.tracking.tag_fit import fit_tag, mean_side_px

FAMILY = "tag36h11"
TAG_M = 0.026
EXPOSURE_S, FRAME_S = 1 / 120, 1 / 30
SURROUNDS = {"black": 0.04, "grey": 0.45, "white": 0.92}


def _pose(rng: np.random.Generator, tilt_deg: float) -> np.ndarray:
    """A tag 0.45-0.85 m away, up to 100° off the axis, turned ``tilt_deg`` from facing the lens."""
    off, az, distance = math.radians(rng.uniform(0, 100)), rng.uniform(0, 2 * math.pi), rng.uniform(0.45, 0.85)
    centre = distance * np.array([math.sin(off) * math.cos(az), math.sin(off) * math.sin(az), math.cos(off)])
    z = centre / np.linalg.norm(centre)  # the tag's z points away from the camera: it faces it
    side = np.cross(z, rng.normal(size=3))
    side /= np.linalg.norm(side)
    z = math.cos(math.radians(tilt_deg)) * z + math.sin(math.radians(tilt_deg)) * side
    x = np.cross(rng.normal(size=3), z)
    x /= np.linalg.norm(x)
    return se3.transform(np.stack([x, np.cross(z, x), z], axis=1), centre)


def measure(tags: int = 100, seed: int = 5, config: DetectConfig = DetectConfig()) -> dict:
    camera = replace(scaled_camera(paper_camera(), 1600 / paper_camera().width), max_fov_deg=210.0)
    world, renderer = World(camera, []), Renderer(camera)
    detector = ViewDetector(FAMILY, config.view_quad_decimate, min_white_black_diff=config.min_white_black_diff)
    rng = np.random.default_rng(seed)
    half = bordered_size_m(FAMILY, TAG_M) / 2
    corners_tag = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]]) * TAG_M / 2
    behind = se3.transform(np.eye(3), [0, 0, 0.002])  # the surround: 2 mm behind the tag, three times as wide
    rows = []
    for surround, albedo in SURROUNDS.items():
        backing = np.full((4, 4), albedo, np.float32)
        for _ in range(tags):
            tilt = float(rng.choice([0.0, 30.0, 50.0, 65.0]))
            T = _pose(rng, tilt)
            velocity = rng.normal(size=3) * rng.uniform(0.0, 0.6) / math.sqrt(3)
            tag_id = int(rng.integers(0, 30))
            plate = tag_albedo(FAMILY, tag_id)
            instants = []
            for s in np.linspace(-0.5, 0.5, 9) * EXPOSURE_S:
                Ts = se3.transform(T[:3, :3], T[:3, 3] + s * velocity)
                instants.append([Quad(Ts, half, half, plate), Quad(Ts @ behind, 3 * half, 3 * half, backing)])
            grey = world.render(instants).mean(axis=-1).round().astype(np.uint8)
            true_cam = corners_tag @ T[:3, :3].T + T[:3, 3]
            if not camera.project(true_cam)[1].all():
                continue
            probe = view_around(camera, true_cam, margin=config.track_margin, min_px=config.track_min_px)
            uv, _ = probe.project_to_view(true_cam)
            zoom = float(np.clip(config.target_tag_px / max(mean_side_px(uv), 1e-6), 1.0, config.max_zoom))
            view = view_around(camera, true_cam, margin=3.0, min_px=config.track_min_px, zoom=zoom)
            image = renderer.local_view(grey, view)
            found = [d for d in detector.detect(image, [tag_id]) if d.tag_id == tag_id]
            if not found:
                continue
            truth, _ = view.project_to_view(true_cam)
            moved, _ = view.project_to_view(true_cam + velocity * FRAME_S)
            guess = (moved - truth).mean(axis=0) * (EXPOSURE_S / FRAME_S)
            module = mean_side_px(truth) / black_square_modules(FAMILY)
            fit = fit_tag(image, found[0].corners_px, FAMILY, tag_id, guess if np.any(guess) else None, config=config)
            rows.append({"surround": surround, "tilt": tilt, "blur_modules": float(np.linalg.norm(guess) / module),
                         "pupil": found[0].corners_px, "fit": None if fit is None else fit.corners_px, "truth": truth})
    return _summary(rows)


def _stats(rows: list[dict], key: str) -> dict:
    got = [r for r in rows if r[key] is not None]
    if not got:
        return {"tags": 0}
    scale = np.array([mean_side_px(r[key]) / mean_side_px(r["truth"]) - 1 for r in got]) * 100
    err = np.array([np.abs(r[key] - r["truth"]).max() for r in got])
    return {"tags": len(got), "scale_mean_pct": round(float(scale.mean()), 3),
            "scale_p95_pct": round(float(np.percentile(np.abs(scale), 95)), 3),
            "corner_median_px": round(float(np.median(err)), 3)}


def _summary(rows: list[dict]) -> dict:
    groups = {f"surround={s}": [r for r in rows if r["surround"] == s] for s in SURROUNDS}
    groups.update({f"tilt={t:g}": [r for r in rows if r["tilt"] == t] for t in sorted({r["tilt"] for r in rows})})
    for lo, hi in ((0.0, 0.25), (0.25, 1.0), (1.0, math.inf)):
        groups[f"blur_modules={lo:g}-{hi:g}"] = [r for r in rows if lo <= r["blur_modules"] < hi]
    groups["all"] = rows
    # where the fit declines, the tracker keeps pupil's corners: that is what poses are made from
    kept = [{**r, "fit": r["fit"] if r["fit"] is not None else r["pupil"]} for r in rows]
    return {"bench": "track-corners", "tags": len(rows),
            "fitted": sum(r["fit"] is not None for r in rows),
            **{name: {"pupil": _stats(g, "pupil"), "fit": _stats(g, "fit")} for name, g in groups.items()},
            "as_used": _stats(kept, "fit")}


def main_bench_corners(tags: int, seed: int, config: DetectConfig) -> dict:
    result = measure(tags, seed, config)
    print(json.dumps(result), flush=True)
    return result
