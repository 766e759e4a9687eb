"""The shared global/local renderer: views, the inverse warp, focal tracking, token rays."""

from fvla.render.config import RenderConfig
from fvla.render.focal import FocalTracker, lead_view, track_views
from fvla.render.renderer import Observation, Renderer
from fvla.render.views import (VirtualView, front_camera_view, point_view, random_view,
                               token_centres_px)

__all__ = ["FocalTracker", "Observation", "RenderConfig", "Renderer", "VirtualView",
           "front_camera_view", "lead_view", "point_view", "random_view", "token_centres_px",
           "track_views"]
