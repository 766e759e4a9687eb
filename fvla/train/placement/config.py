"""The placement diagnostic's settings, with the paper's defaults (Sec. "Placement diagnostic")."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DiagnoseConfig:
    anchors: int = 30  # M, the anchor bank's directions
    anchor_margin_deg: float = 25.0  # anchors lie this far inside the valid field's edge
    max_candidates: int = 16  # K, candidate directions per window
    past_frames: int = 15  # the past tool point: this many frames before t
    future_frames: str = "15,30"  # future tool points (steps of the chunk): allowed here only, a retrospective study
    window_stride: int = 6  # every k-th sample of an episode is a window
    crop_fov_deg: float = 50.0  # the candidate views' field (the renderer's nominal focal)
    # training: each candidate view kept with this probability (independent Bernoulli); 0: the
    # probability drawn per window, uniform in [0, 1], so that every number of views, none to all,
    # is equally common in training (a fixed 0.5 over 18 views almost never shows the policy the
    # global view alone or one crop, the subsets the study measures)
    keep_prob: float = 0.0
    draws: int = 4  # chunks averaged per condition; every condition of a window gets the same noise
    still_mm: float = 20.0  # a hand whose chunk ends closer than this to where it starts is still
    exact_max_off_axis_deg: float = 30.0  # the exact-ray versus snapped contrast: EEs this close to the axis
    oracle_deg: str = "10,20,30"  # the oracle's best direction counted as near an EE within these angles
    bootstrap: int = 2000  # episode resamples per interval
    study_seed: int = 0  # the random candidates, the inference noise and the bootstrap

    def __post_init__(self) -> None:
        if self.anchors < 2 or self.max_candidates < 4 or self.max_candidates > self.anchors:
            raise ValueError("need anchors >= 2 and 4 <= max_candidates <= anchors")
        if self.window_stride < 1 or self.past_frames < 1 or self.draws < 1 or self.bootstrap < 100:
            raise ValueError("window_stride, past_frames and draws must be at least 1, bootstrap at least 100")
        if not 0.0 <= self.keep_prob <= 1.0:
            raise ValueError(f"keep_prob must lie in [0, 1] (0: drawn per window), got {self.keep_prob}")
        if not self.future_steps or min(self.future_steps) < 1:
            raise ValueError(f"future_frames must list steps >= 1, got {self.future_frames!r}")
        if not self.oracle_angles_deg:
            raise ValueError("oracle_deg must list at least one angle")

    @property
    def future_steps(self) -> tuple[int, ...]:
        return tuple(int(v) for v in self.future_frames.split(",") if v.strip())

    @property
    def oracle_angles_deg(self) -> tuple[float, ...]:
        return tuple(float(v) for v in self.oracle_deg.split(",") if v.strip())
