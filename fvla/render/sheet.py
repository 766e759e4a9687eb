"""A contact sheet of one observation: what the policy will see, at a glance.

Panels: the global view with each local view's footprint drawn on it; each local view with its
direction, field of view and a small inset of where it looks in the fisheye's field; and a
polar plot of every token's ray (equidistant: radius ∝ angle from the optical axis) with the
90° circle and the edge of the valid field.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from fvla.calibrate.se3 import angle_from_axis
from fvla.render.renderer import Observation, Renderer
from fvla.render.views import VirtualView

COLOURS = [(230, 60, 60), (60, 110, 235), (60, 190, 90), (235, 170, 40), (170, 80, 220),
           (40, 200, 200)]
GREY = (150, 150, 150)
SCALE = 2  # panels are drawn at twice the view size so that the overlays stay legible


def colour(k: int) -> tuple[int, int, int]:
    return COLOURS[k % len(COLOURS)]


def view_outline_rays(view: VirtualView, samples_per_edge: int = 32) -> np.ndarray:
    """Rays (4 * samples, 3) along the border of a view, in order around it."""
    w, h = view.width_px - 1, view.height_px - 1
    s = np.linspace(0.0, 1.0, samples_per_edge, endpoint=False)
    border = np.concatenate((
        np.stack((s * w, np.zeros_like(s)), 1), np.stack((np.full_like(s, w), s * h), 1),
        np.stack(((1 - s) * w, np.full_like(s, h)), 1), np.stack((np.zeros_like(s), (1 - s) * h), 1),
    ))
    return view.rays_cam(border)


def _polar_px(rays: np.ndarray, centre: float, radius: float, theta_max: float) -> np.ndarray:
    """Equidistant polar plot coordinates of rays (N, 3): radius ∝ θ, θmax on the rim."""
    theta = angle_from_axis(rays)
    phi = np.arctan2(rays[:, 1], rays[:, 0])
    r = theta / theta_max * radius
    return np.stack((centre + r * np.cos(phi), centre + r * np.sin(phi)), axis=1)


def _polar_axes(size: int, theta_max: float) -> np.ndarray:
    panel = np.full((size, size, 3), 24, np.uint8)
    c, radius = size / 2.0, size / 2.0 - 6
    cv2.circle(panel, (int(c), int(c)), int(radius), (200, 200, 200), 1, cv2.LINE_AA)
    r90 = int(radius * (math.pi / 2) / theta_max)
    if r90 < radius:
        cv2.circle(panel, (int(c), int(c)), r90, (110, 110, 110), 1, cv2.LINE_AA)
    return panel


def _label(panel: np.ndarray, lines: list[str], rgb: tuple[int, int, int]) -> np.ndarray:
    strip = np.full((16 * len(lines) + 6, panel.shape[1], 3), 255, np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(strip, text, (4, 14 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, rgb, 1, cv2.LINE_AA)
    return np.concatenate((panel, strip))


def _describe(view: VirtualView) -> str:
    d = view.direction_cam
    theta = math.degrees(float(angle_from_axis(d)))
    phi = math.degrees(math.atan2(d[1], d[0]))
    return f"theta {theta:.1f} phi {phi:.0f} fov {view.hfov_deg:.1f} deg"  # Hershey fonts are ASCII


def contact_sheet(renderer: Renderer, obs: Observation, title: str = "") -> np.ndarray:
    """An RGB image (uint8) of the observation with geometry overlays."""
    camera = renderer.camera
    size = renderer.config.view_size_px * SCALE

    def up(image: np.ndarray) -> np.ndarray:
        rgb = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_NEAREST)

    glob = up(obs.global_image)
    for k, view in enumerate(obs.views):
        src, valid = camera.project(view_outline_rays(view))
        pts = renderer.source_to_global_px(src[valid]) * SCALE + (SCALE - 1) / 2
        cv2.polylines(glob, [np.round(pts).astype(np.int32)], True, colour(k), 2, cv2.LINE_AA)
    panels = [_label(glob, ["global view", title[:40]], (0, 0, 0))]

    inset_size = size // 4
    for k, (view, image) in enumerate(zip(obs.views, obs.local_images)):
        panel = up(image)
        cv2.rectangle(panel, (0, 0), (size - 1, size - 1), colour(k), 3)
        inset = _polar_axes(inset_size, camera.theta_max_rad)
        c, radius = inset_size / 2.0, inset_size / 2.0 - 6
        outline = _polar_px(view_outline_rays(view), c, radius, camera.theta_max_rad)
        cv2.polylines(inset, [np.round(outline).astype(np.int32)], True, colour(k), 1, cv2.LINE_AA)
        panel[4:4 + inset_size, 4:4 + inset_size] = inset
        panels.append(_label(panel, [f"local view {k + 1}", _describe(view)], colour(k)))

    rays_panel = _polar_axes(size, camera.theta_max_rad)
    c, radius = size / 2.0, size / 2.0 - 6
    for k in range(obs.token_rays_cam.shape[0]):
        rgb = GREY if k == 0 else colour(k - 1)
        rays = obs.token_rays_cam[k][obs.token_valid[k]]
        for x, y in np.round(_polar_px(rays, c, radius, camera.theta_max_rad)).astype(int):
            cv2.circle(rays_panel, (int(x), int(y)), 1 if k == 0 else 2, rgb, -1)
    panels.append(_label(rays_panel, ["token rays (polar, r ~ angle)",
                                      f"inner circle 90 deg, rim {camera.max_fov_deg / 2:.0f} deg"], (0, 0, 0)))
    height = max(p.shape[0] for p in panels)
    panels = [np.pad(p, ((0, height - p.shape[0]), (0, 4), (0, 0)), constant_values=255) for p in panels]
    return np.concatenate(panels, axis=1)
