"""The renderer's settings, with the paper's defaults (Sec. "Rendering and token budget")."""

from __future__ import annotations

from dataclasses import dataclass

GLOBAL_FILTERS = ("bilinear", "area")
GLOBAL_FITS = ("pad", "stretch")


@dataclass(frozen=True)
class RenderConfig:
    """Everything the global/local renderer and focal tracking can be told.

    Load from a JSON file and override with ``--set name=value`` (see :mod:`fvla.config`).
    """

    view_size_px: int = 224  # global and local views are square, 224x224 in the paper
    patch_px: int = 14  # the encoder's patch: 224 / 14 = 16x16 = 256 tokens per view
    global_filter: str = "bilinear"  # "bilinear" as in the paper, or "area" (anti-aliased)
    global_fit: str = "pad"  # a non-square frame: "pad" keeps its aspect (black bars), "stretch" fills

    tau_s: float = 0.5  # τ, the motion-lead interval: the view looks at x + τ v
    beta: float = 0.5  # β, the expansion coefficient: α = 1 + β clip(|v| / v_ref, 0, 1)
    v_ref_mps: float = 0.204  # v_ref, the reference speed (the paper's high-percentile speed)
    nominal_fov_deg: float = 50.0  # f0 as a horizontal field of view; f = f0 / sqrt(α)
    velocity_window_s: float = 0.0  # backward difference over at least this span (0: one frame)
    edge_margin_deg: float = 0.0  # view directions clamp this far inside the valid field

    map_knot_step_deg: float = 4.0  # angle between knots of the coarse warp grid
    exact_map_min_focal_px: float = 120.0  # views with a shorter focal get an exact per-pixel map

    def __post_init__(self) -> None:
        if self.view_size_px <= 0 or self.patch_px <= 0 or self.view_size_px % self.patch_px:
            raise ValueError(
                f"view_size_px ({self.view_size_px}) must be a positive multiple of patch_px "
                f"({self.patch_px})"
            )
        if self.global_filter not in GLOBAL_FILTERS:
            raise ValueError(f"global_filter must be one of {GLOBAL_FILTERS}, got {self.global_filter!r}")
        if self.global_fit not in GLOBAL_FITS:
            raise ValueError(f"global_fit must be one of {GLOBAL_FITS}, got {self.global_fit!r}")
        if not 0.0 < self.nominal_fov_deg < 180.0:
            raise ValueError(f"nominal_fov_deg must lie in (0, 180), got {self.nominal_fov_deg}")
        if self.v_ref_mps <= 0.0 or self.tau_s < 0.0 or self.beta < 0.0:
            raise ValueError("v_ref_mps must be positive, tau_s and beta non-negative")
        if self.velocity_window_s < 0.0 or self.edge_margin_deg < 0.0:
            raise ValueError("velocity_window_s and edge_margin_deg must be non-negative")
        if not self.map_knot_step_deg > 0.0:
            raise ValueError(f"map_knot_step_deg must be positive, got {self.map_knot_step_deg}")
