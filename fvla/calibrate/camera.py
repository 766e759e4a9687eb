"""The calibrated fisheye: OpenCV's fisheye (Kannala-Brandt) model, valid past 90°.

For a ray at angle θ from the optical axis the model places the pixel at radius

    θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)

(times fx, fy) from the principal point (cx, cy). OpenCV computes θ = atan(r) from x/z, which
folds every ray past 90° onto the front hemisphere; here θ = atan2(|(x, y)|, z), so a 220° lens
projects and unprojects correctly over its whole image circle. Wherever OpenCV is right
(θ < 90°) the numbers are the same as ``cv2.fisheye.projectPoints``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fvla.errors import FvlaError
from fvla.files import read_json, write_text_atomic

MODEL_NAME = "opencv_fisheye"
REQUIRED_KEYS = ("model", "width", "height", "K", "D", "max_fov_deg")

# Newton steps after the table lookup; two already reach 1e-15 rad, the third is a margin.
_NEWTON_STEPS = 3
_INVERSE_TABLE_SIZE = 4097


def kb_theta_d(theta: np.ndarray, D: np.ndarray) -> np.ndarray:
    t2 = theta * theta
    return theta * (1.0 + t2 * (D[0] + t2 * (D[1] + t2 * (D[2] + t2 * D[3]))))


def kb_dtheta_d(theta: np.ndarray, D: np.ndarray) -> np.ndarray:
    t2 = theta * theta
    return 1.0 + t2 * (3 * D[0] + t2 * (5 * D[1] + t2 * (7 * D[2] + t2 * 9 * D[3])))


def project_kannala_brandt(K: np.ndarray, D: np.ndarray, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The model itself, for any K and D (calibration varies them): pixels (..., 2) and each
    point's angle θ from the optical axis, θ = atan2(|(x, y)|, z), so valid past 90°."""
    x, y, z = points_cam[..., 0], points_cam[..., 1], points_cam[..., 2]
    r = np.sqrt(x * x + y * y)
    theta = np.arctan2(r, z)
    # θd / r, and 0 on the axis where x = y = 0 anyway (the floor only avoids 0 / 0).
    scale = kb_theta_d(theta, D) / np.maximum(r, 1e-300)
    u = (K[0, 0] * x + K[0, 1] * y) * scale + K[0, 2]
    v = K[1, 1] * y * scale + K[1, 2]
    return np.stack((u, v), axis=-1), theta


def project_jacobian(K: np.ndarray, D: np.ndarray, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and their derivative with respect to the point, (N, 2, 3), analytically
    (for pose refinement on many small problems, where numeric differences cost too much; the
    arithmetic is spelled out per component because numpy's per-call cost dominates at N ~ 20)."""
    p = np.asarray(points_cam, dtype=np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    r2 = np.maximum(x * x + y * y, 1e-24)
    r = np.sqrt(r2)
    rho2 = r2 + z * z
    theta = np.arctan2(r, z)
    k1, k2, k3, k4 = np.asarray(D, dtype=np.float64).tolist()
    t2 = theta * theta
    s = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) / r  # θd / r
    dtd = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
    # s(r, z) through θ = atan2(r, z): dθ/dr = z / ρ², dθ/dz = -r / ρ²; ds/dp = (a x, a y, b)
    a = (dtd * z / rho2 - s) / r2
    b = -dtd / rho2
    fx, k01, cx, fy, cy = float(K[0, 0]), float(K[0, 1]), float(K[0, 2]), float(K[1, 1]), float(K[1, 2])
    ax, ay = a * x, a * y
    # m = s (x, y): dm_x/dp = s e_x + x ds/dp, dm_y/dp = s e_y + y ds/dp; uv = A m + c
    dmx = (s + x * ax, x * ay, x * b)
    dmy = (y * ax, s + y * ay, y * b)
    uv = np.empty((len(p), 2))
    uv[:, 0] = fx * (x * s) + k01 * (y * s) + cx
    uv[:, 1] = fy * (y * s) + cy
    J = np.empty((len(p), 2, 3))
    for i in range(3):
        J[:, 0, i] = fx * dmx[i] + k01 * dmy[i]
        J[:, 1, i] = fy * dmy[i]
    return uv, J


def _first_non_monotonic_theta(D: np.ndarray, theta_max: float) -> float | None:
    """Smallest θ in [0, theta_max] where dθd/dθ <= 0, or None if θd(θ) rises throughout.

    The derivative is a quartic in s = θ², so its real roots are found exactly; a dense
    sample guards against double roots that only touch zero.
    """
    coeffs = [9 * D[3], 7 * D[2], 5 * D[1], 3 * D[0], 1.0]
    while coeffs and coeffs[0] == 0.0:
        coeffs.pop(0)
    candidates = []
    if len(coeffs) > 1:
        for s in np.roots(coeffs):
            if abs(s.imag) < 1e-12 and 0.0 <= s.real <= theta_max**2:
                candidates.append(math.sqrt(s.real))
    theta = np.linspace(0.0, theta_max, 2049)
    bad = theta[kb_dtheta_d(theta, D) <= 0.0]
    if bad.size:
        candidates.append(float(bad[0]))
    return min(candidates) if candidates else None


@dataclass(frozen=True, eq=False)
class FisheyeCamera:
    """A calibrated fisheye camera (DESIGN.md's ``camera.json``).

    ``K`` is the 3x3 intrinsic matrix (``K[0, 1]`` is OpenCV's skew, fx times alpha), ``D`` the
    four Kannala-Brandt coefficients, ``max_fov_deg`` the full angle of the valid image circle.
    ``extras`` keeps fields that calibration added (``rms_px``, ``images_used``, ...) so that a
    load-save round trip loses nothing.
    """

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    max_fov_deg: float
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        D = np.array(self.D, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise FvlaError(f"camera K must be a finite 3x3 matrix, got {self.K!r}")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise FvlaError(f"camera K has non-positive focal lengths fx={K[0, 0]}, fy={K[1, 1]}")
        if D.shape != (4,) or not np.all(np.isfinite(D)):
            raise FvlaError(f"camera D must be four finite numbers k1..k4, got {self.D!r}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise FvlaError(f"camera size must be positive, got {self.width}x{self.height}")
        if not 0.0 < float(self.max_fov_deg) < 360.0:
            raise FvlaError(f"camera max_fov_deg must lie in (0, 360), got {self.max_fov_deg}")
        theta_max = math.radians(float(self.max_fov_deg)) / 2.0
        bad = _first_non_monotonic_theta(D, theta_max)
        if bad is not None:
            raise FvlaError(
                f"camera distortion D={D.tolist()} is not monotonic: θd(θ) stops rising at "
                f"θ={math.degrees(bad):.1f}° inside the valid field (max_fov_deg="
                f"{self.max_fov_deg}); recalibrate or lower max_fov_deg below {2 * math.degrees(bad):.0f}"
            )
        theta_table = np.linspace(0.0, theta_max, _INVERSE_TABLE_SIZE)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "max_fov_deg", float(self.max_fov_deg))
        object.__setattr__(self, "_theta_table", theta_table)
        object.__setattr__(self, "_theta_d_table", kb_theta_d(theta_table, D))

    # -- geometry --------------------------------------------------------------------------

    @property
    def theta_max_rad(self) -> float:
        """Half the valid field: the largest angle from the optical axis the lens sees."""
        return math.radians(self.max_fov_deg) / 2.0

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels, as OpenCV orders image sizes."""
        return self.width, self.height

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points or rays in the camera frame (..., 3) to pixels (..., 2) and a validity mask.

        Valid means inside the calibrated field (θ <= max_fov_deg / 2) and not the origin.
        Pixels use OpenCV's convention: (0, 0) is the centre of the top-left pixel.
        """
        p = np.asarray(points_cam, dtype=np.float64)
        uv, theta = project_kannala_brandt(self.K, self.D, p)
        r = np.hypot(p[..., 0], p[..., 1])
        valid = (theta <= self.theta_max_rad + 1e-12) & ((r > 0.0) | (p[..., 2] > 0.0))
        valid &= np.all(np.isfinite(uv), axis=-1)
        return uv, valid

    def theta_from_theta_d(self, theta_d: np.ndarray) -> np.ndarray:
        """Invert θd(θ) on [0, θmax]: table lookup, then Newton steps (θd rises monotonically
        there, checked when the camera was made). Values past the rim clamp to θmax."""
        theta_d = np.asarray(theta_d, dtype=np.float64)
        theta = np.interp(theta_d, self._theta_d_table, self._theta_table)
        for _ in range(_NEWTON_STEPS):
            theta = theta - (kb_theta_d(theta, self.D) - theta_d) / kb_dtheta_d(theta, self.D)
        return np.clip(theta, 0.0, self.theta_max_rad)

    def unproject(self, uv_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) to unit rays in the camera frame (..., 3) and a validity mask.

        Pixels outside the valid image circle are marked invalid; their ray is the one on the
        rim in the same azimuth, so that callers always get a finite unit vector.
        """
        uv = np.asarray(uv_px, dtype=np.float64)
        K = self.K
        yd = (uv[..., 1] - K[1, 2]) / K[1, 1]
        xd = (uv[..., 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        theta_d = np.hypot(xd, yd)
        theta = self.theta_from_theta_d(theta_d)
        s = np.divide(np.sin(theta), theta_d, out=np.zeros_like(theta_d), where=theta_d > 0.0)
        rays = np.stack((xd * s, yd * s, np.cos(theta)), axis=-1)
        valid = (theta_d <= self._theta_d_table[-1] * (1.0 + 1e-12)) & np.all(np.isfinite(uv), axis=-1)
        return rays, valid

    def in_image(self, uv_px: np.ndarray) -> np.ndarray:
        """Whether pixels (..., 2) fall on the sensor (OpenCV convention: its edges at -0.5 and
        width - 0.5)."""
        uv = np.asarray(uv_px, dtype=np.float64)
        return ((uv[..., 0] >= -0.5) & (uv[..., 0] <= self.width - 0.5)
                & (uv[..., 1] >= -0.5) & (uv[..., 1] <= self.height - 0.5))

    def field_inside_image(self, azimuths: int = 720) -> bool:
        """Whether the whole valid field lands on the sensor (its rim inside the image), as on a
        circular fisheye; a sensor that crops the image circle (a full-frame fisheye) does not."""
        phi = np.linspace(0.0, 2.0 * math.pi, azimuths, endpoint=False)
        t = self.theta_max_rad
        rim = np.stack((math.sin(t) * np.cos(phi), math.sin(t) * np.sin(phi), np.full_like(phi, math.cos(t))), axis=-1)
        return bool(self.in_image(self.project(rim)[0]).all())

    def check_image_size(self, width: int, height: int, what: str = "image") -> None:
        """Raise a one-line error if an image does not have the calibrated size."""
        if (int(width), int(height)) != (self.width, self.height):
            raise FvlaError(
                f"{what} is {width}x{height} but the camera was calibrated at "
                f"{self.width}x{self.height}; use the camera.json of this camera and resolution"
            )

    # -- files -----------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, data: Any, source: str = "camera.json") -> FisheyeCamera:
        """Build from the ``camera.json`` mapping, with one-line errors naming the problem."""
        if not isinstance(data, dict):
            raise FvlaError(f"{source}: expected a JSON object with keys {', '.join(REQUIRED_KEYS)}")
        missing = [k for k in REQUIRED_KEYS if k not in data]
        if missing:
            raise FvlaError(
                f"{source} is missing {', '.join(repr(k) for k in missing)} "
                f"(a camera.json needs {', '.join(REQUIRED_KEYS)})"
            )
        if data["model"] != MODEL_NAME:
            raise FvlaError(
                f"{source}: camera model {data['model']!r} is not supported; "
                f"use {MODEL_NAME!r} (OpenCV's fisheye, Kannala-Brandt, k1..k4)"
            )
        extras = {k: v for k, v in data.items() if k not in REQUIRED_KEYS}
        try:
            return cls(width=data["width"], height=data["height"], K=data["K"], D=data["D"],
                       max_fov_deg=data["max_fov_deg"], extras=extras)
        except FvlaError as exc:
            raise FvlaError(f"{source}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise FvlaError(f"{source}: malformed value ({exc})") from None

    def to_dict(self) -> dict[str, Any]:
        return {"model": MODEL_NAME, "width": self.width, "height": self.height,
                "K": self.K.tolist(), "D": self.D.tolist(), "max_fov_deg": self.max_fov_deg,
                **self.extras}

    def save(self, path: str | Path) -> None:
        """Write ``camera.json`` atomically (temporary file, then rename)."""
        write_text_atomic(Path(path), json.dumps(self.to_dict(), indent=1) + "\n")


def load_camera(path: str | Path) -> FisheyeCamera:
    """Read a ``camera.json``; every problem is a one-line :class:`FvlaError`."""
    path = Path(path)
    data = read_json(path, f"camera file not found: {path}; pass --camera camera.json")
    return FisheyeCamera.from_dict(data, source=str(path))


def paper_camera() -> FisheyeCamera:
    """The embedded default: a 1944x1944, 220° camera like the paper's (a nominal lens; the
    paper publishes no calibration). Used until a real ``camera.json`` is given."""
    return load_camera(Path(__file__).parent / "data" / "paper_camera.json")
