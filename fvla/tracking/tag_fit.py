"""A tag's corners fitted to the image of its printed pattern (direct photometric alignment).

pupil-apriltags fits a quad's edges to the outlines of a thresholded image. Motion blur smears a
tag along its image motion, and the quad then shrinks, mostly along it: a pose from it lies too
far; and even a still tag's quad shrinks or grows with what surrounds its white border. Here the
image of the tag is modelled instead:

    I(p) ≈ mean over the samples of [g P(G_c(p + s b + t u)) + a O(G_c(p + s b + t u))] + o + o_x q_x + o_y q_y

P is the printed pattern (``tags.tag_cells``: the black square, its bits, the white border), O
where the tag ends (the surface around it, of unknown shade, bleeds into its border through the
blur: a = g (shade - 1)), both blurred on the tag; G_c the homography from pixels to module
coordinates q that the four corners c define; s runs over the exposure (-1/2..1/2) of the image
motion b; g and o the gain and offset (o sloping across the tag with the lighting). The image's
own blur σ (optics, sensor, resampling) is isotropic in the image, not on the tag: P and O are
blurred by σ / s_max modules (s_max the larger singular value of d pixel / d module), and what a
tilted tag's foreshortening leaves, σ sqrt(1 - (s_min / s_max)²), is sampled along its direction
u (t, Gauss-Hermite nodes). Corners, b and σ are fitted by Levenberg-Marquardt to the pixels
inside the white border, g, a and o solved in closed form at every step, until the next step
would move no corner a fiftieth of a pixel (tag_fit_kernel.py: the loop and the per-pixel work);
Cauchy's loss keeps a finger or a glint over part of a tag from pulling the corners. True blur
and modelled blur are both symmetric about the mid-exposure corners, so these come out where the
tag was at the frame's time stamp; σ is fitted because a wrong one scales the tag (a thin module
blurs wider).

The fit runs where a module spans about ``fit_module_px`` pixels: a view magnified for the
detector is area-averaged down first (magnification adds pixels, not information). It is kept
only when it explains the pixels better than pupil's corners do and moves no corner more than
``fit_max_shift`` of the tag's side; otherwise the caller keeps pupil's corners.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from fvla.calibrate.tags import black_square_modules, tag_cells
from fvla.tracking import tag_fit_kernel as kernel
from fvla.tracking.config import DetectConfig

_SUPERSAMPLE = 8  # template pixels per module
_SIGMA_STEP = 0.05  # modules between the blur levels of the templates ...
_SIGMA_LEVELS = 30  # ... of which there are this many (up to 1.45 modules)


def _hermite(points: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Hermite nodes and weights (summing to 1) of a unit Gaussian."""
    nodes, weights = np.polynomial.hermite_e.hermegauss(points)
    return nodes, weights / weights.sum()


_HERMITE3, _HERMITE5 = _hermite(3), _hermite(5)  # the image blur across a tilted tag's foreshortening
_CORNER_EPS = 1e-3  # pixels: each corner coordinate moved this much for the Jacobian
_CONVERGED_PX = 2e-2  # the fit ends where its next step would move no corner further (fit pixels)


def mean_side_px(corners_px: np.ndarray) -> float:
    """A quad's mean side (4, 2 corners in order), pixels."""
    c = np.asarray(corners_px, np.float64).tolist()  # four points: plain floats beat array calls
    return sum(math.dist(c[k], c[k - 1]) for k in range(4)) / 4


@dataclass(frozen=True, eq=False)
class TagFit:
    corners_px: np.ndarray  # (4, 2) the image's pixels, pupil's order
    blur_px: np.ndarray  # (2,) b, the image motion over the exposure, pixels
    sigma_px: float  # σ, the image's own blur, pixels
    rms: float  # RMS residual of the fit, grey levels
    rms_before: float  # at pupil's corners


_PAD = 2  # modules of padding around the tag in the templates (P and O are constant out there)
_DIRECT_LEVELS = 4  # blur levels blurred from the sharp pattern; each above, from the one below


@lru_cache(maxsize=64)
def _levels(family: str, tag_id: int) -> np.ndarray:
    """(L, h, w, 2), for the kernel: at each blur level k, P, the printed tag (1 white, 0 black;
    white beyond its border), and O, where the tag ends (1 beyond its white border, 0 on it: the
    unknown surface around the tag bleeds into its border through it), each blurred by a
    Gaussian of ``k * _SIGMA_STEP`` modules. ``_SUPERSAMPLE`` pixels per module, ``_PAD`` modules
    of padding: template pixel (i, j) lies at module coordinates ((j + 0.5) / S - _PAD,
    (i + 0.5) / S - _PAD). The wide blurs come from the level below (Gaussians compose: half
    the time of blurring each from the sharp pattern, within 1e-4 of it)."""
    s, pad = _SUPERSAMPLE, _PAD * _SUPERSAMPLE
    cells = tag_cells(family, tag_id).astype(np.float32)
    pattern = np.pad(np.kron(cells, np.ones((s, s), np.float32)), pad, constant_values=1.0)
    outside = np.pad(np.zeros((cells.shape[0] * s,) * 2, np.float32), pad, constant_values=1.0)
    sharp = np.dstack([pattern, outside])
    levels = [sharp]
    for k in range(1, _SIGMA_LEVELS):
        if k <= _DIRECT_LEVELS:
            levels.append(cv2.GaussianBlur(sharp, (0, 0), k * _SIGMA_STEP * s))
        else:
            levels.append(cv2.GaussianBlur(levels[-1], (0, 0), math.sqrt(2 * k - 1) * _SIGMA_STEP * s))
    return np.ascontiguousarray(np.stack(levels))


@dataclass(frozen=True, eq=False)
class _Crop:
    """The tag's surroundings at the fit's scale: ``image`` area-averaged by (sx, sy) from the
    source's pixels [x0, x1) x [y0, y1)."""

    image: np.ndarray
    x0: int
    y0: int
    sx: float
    sy: float

    @classmethod
    def around(cls, source: np.ndarray, rim_px: np.ndarray, scale: float) -> _Crop | None:
        x0, y0 = np.maximum(np.floor(rim_px.min(axis=0)).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(rim_px.max(axis=0)).astype(int) + 1, [source.shape[1], source.shape[0]])
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        image = source[y0:y1, x0:x1].astype(np.float32)
        if scale < 1.0:
            size = (max(4, round(image.shape[1] * scale)), max(4, round(image.shape[0] * scale)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        return cls(image, int(x0), int(y0), image.shape[1] / (x1 - x0), image.shape[0] / (y1 - y0))

    def to_crop(self, uv: np.ndarray) -> np.ndarray:
        return (uv - [self.x0 - 0.5, self.y0 - 0.5]) * [self.sx, self.sy] - 0.5

    def from_crop(self, uv: np.ndarray) -> np.ndarray:
        return (uv + 0.5) / [self.sx, self.sy] + [self.x0 - 0.5, self.y0 - 0.5]


@dataclass(frozen=True, eq=False)
class _Tag:
    """One tag to fit: its crop, the crop's pixels it is fitted on, and its starting point."""

    crop: _Crop
    p: np.ndarray  # (N, 2) crop pixels inside the white border
    values: np.ndarray  # (N,) their grey levels
    corners: np.ndarray  # (4, 2) pupil's, in the crop
    blur: np.ndarray  # (2,) b at the start, in the crop
    side_px: float  # the tag's side, crop pixels


def _prepare(image: np.ndarray, corners_px: np.ndarray, n: int, guess: np.ndarray,
             config: DetectConfig) -> _Tag | None:
    """The tag's crop at the fit's scale and the pixels whose blur stays inside its white border."""
    side = mean_side_px(corners_px)
    if not side > 2.0 * (n - 2):
        return None  # under 2 px a module: too few pixels to fit
    rim = kernel.outline(corners_px, float(n))
    if not np.all(np.isfinite(rim)):
        return None  # a degenerate quad
    reach = np.abs(guess) + 2
    crop = _Crop.around(image, np.concatenate([rim - reach, rim + reach]),
                        min(1.0, config.fit_module_px * (n - 2) / side))
    if crop is None:
        return None
    c0, b0 = crop.to_crop(corners_px), guess * [crop.sx, crop.sy]
    side_crop = side * crop.sx
    m = config.fit_border_margin + float(np.hypot(*b0)) * (n - 2) / side_crop  # + the blur's reach, twice the guess's
    p, values = kernel.pixels_inside(crop.image, kernel.homography(c0, float(n)), float(n), m)
    if len(p) < 32:
        return None
    b = b0 if np.any(b0) else np.array([1e-2, 0.0])  # off zero, where b has a gradient
    return _Tag(crop, p, values, c0, b, side_crop)


def fit_tag(image: np.ndarray, corners_px: np.ndarray, family: str, tag_id: int,
            blur_px: np.ndarray | None = None, sigma_px: float | None = None,
            config: DetectConfig = DetectConfig()) -> TagFit | None:
    """The corners (4, 2) of tag ``tag_id`` in ``image`` (2-D grey, OpenCV's pixel convention)
    fitted to its printed pattern, starting from pupil's ``corners_px``, from a guess of the
    image motion over the exposure ``blur_px`` (2,; None: a still tag) and of the image's own
    blur ``sigma_px`` (None: ``fit_sigma_px`` at the fit's scale). None when the fit does not
    beat pupil's corners."""
    n = black_square_modules(family) + 2  # modules across, the white border included
    corners = np.asarray(corners_px, np.float64)
    guess = np.zeros(2) if blur_px is None else np.asarray(blur_px, np.float64).reshape(2)
    tag = _prepare(image, corners, n, guess, config)
    if tag is None:
        return None
    sigma = config.fit_sigma_px if sigma_px is None else sigma_px * tag.crop.sx
    fitted, c, b, sigma, rms, rms_before = kernel.fit(
        tag.p, tag.values, tag.corners, tag.blur, sigma, _levels(family, tag_id), float(n), float(_SUPERSAMPLE),
        float(_PAD), _SIGMA_STEP, config.fit_blur_step_px, config.fit_blur_max_samples, config.fit_iterations,
        _CONVERGED_PX, tag.side_px, config.fit_outlier_scale, _CORNER_EPS, *_HERMITE3, *_HERMITE5)
    if not fitted:
        return None
    corners_fit = tag.crop.from_crop(c)
    if not np.all(np.isfinite(corners_fit)):
        return None
    side = tag.side_px / tag.crop.sx
    if np.abs(corners_fit - corners).max() > config.fit_max_shift * side:
        return None
    return TagFit(corners_fit, b / [tag.crop.sx, tag.crop.sy], sigma / tag.crop.sx, rms, rms_before)
