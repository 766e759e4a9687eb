"""What a real sensor adds: auto-exposure changes and read noise."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SensorConfig:
    noise_sigma: float = 2.0  # read noise, grey levels (of 255)
    gain_wander: float = 0.04  # slow exposure drift, relative
    gain_step: float = 0.15  # size of an auto-exposure step, relative
    gain_steps_per_min: float = 2.0
    gain_step_s: float = 0.4  # how long the auto-exposure takes to settle


class Sensor:
    """Applies a per-frame exposure gain and Gaussian read noise to rendered frames. The noise
    comes from a pre-drawn field sampled at a random offset per frame (drawing 11 M normal
    numbers per 1944² frame would cost more than the rendering)."""

    _PAD = 64

    def __init__(self, config: SensorConfig, width: int, height: int, duration_s: float,
                 rng: np.random.Generator):
        self.config = config
        self.rng = rng
        noise = rng.normal(0.0, config.noise_sigma, (height + self._PAD, width + self._PAD, 3))
        self.noise = np.round(noise).astype(np.int16)
        n = rng.poisson(config.gain_steps_per_min * duration_s / 60.0)
        self.steps = sorted(zip(rng.uniform(0, duration_s, n),
                                rng.choice([-1.0, 1.0], n) * config.gain_step))
        self.phase = rng.uniform(0, 2 * np.pi, 2)

    def gain(self, t_s: float) -> float:
        c = self.config
        g = 1.0 + c.gain_wander * (np.sin(0.7 * t_s + self.phase[0]) + np.sin(0.23 * t_s + self.phase[1])) / 2
        for t0, step in self.steps:
            g *= 1.0 + step * float(np.clip((t_s - t0) / c.gain_step_s, 0.0, 1.0))
        return g

    def apply(self, rgb: np.ndarray, t_s: float) -> np.ndarray:
        h, w = rgb.shape[:2]
        out = cv2.convertScaleAbs(rgb, alpha=self.gain(t_s))
        if self.config.noise_sigma > 0:
            dy, dx = self.rng.integers(0, self._PAD, 2)
            out = cv2.add(out, self.noise[dy:dy + h, dx:dx + w], dtype=cv2.CV_8U)
        return out
