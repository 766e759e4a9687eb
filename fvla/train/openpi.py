"""The pi0.5 route: this project's LeRobot export (v2.1, the layout openpi's LeRobot reads) into
openpi's input pipeline, with the token rays.

openpi is not a dependency (it is a JAX project with its own pins; it does not install beside
this one's torch). This module needs only numpy. When openpi is importable the transforms
subclass its ``transforms.DataTransformFn``, so they drop into a ``DataConfig``:

.. code-block:: python

    repack_transforms = _transforms.Group(inputs=[_transforms.RepackTransform(fvla_openpi.REPACK)])
    data_transforms = _transforms.Group(inputs=[fvla_openpi.FisheyeInputs()],
                                        outputs=[fvla_openpi.FisheyeOutputs()])
    # no delta-action transform: the export's actions are already deltas

- :data:`REPACK` names the export's features as openpi's ``RepackTransform`` expects.
- :class:`FisheyeInputs` maps the three views onto pi0.5's image slots (global → ``base_0_rgb``,
  local0 → ``left_wrist_0_rgb``, local1 → ``right_wrist_0_rgb``: openpi's random crop and rotation
  hit every image whose name lacks "wrist", so only the global view, whose rays then no longer
  match its pixels: turn that augmentation off, or re-render with the loader's jitter instead),
  masks the view of an empty arm slot, and adds ``ray_features``: per slot γ(r) (256, 27) of the
  view's token rays in SigLIP's patch order (a 16x16 grid, row-major), for the model's ray residual.
- :class:`FisheyeOutputs` keeps the 14 action numbers of openpi's padded action vector.

The model side (in openpi's PI0/PI0.5 ``embed_prefix``, after each image's SigLIP tokens are
projected to the language model's width and before they are concatenated): ``tokens + e(r)``
with ``e`` the two-layer MLP of :mod:`fvla.train.rays` (its output layer zero at the start; the
PyTorch model can use :class:`fvla.train.rays.RayEncoding` itself). openpi's checkpoint loader
accepts parameters the checkpoint lacks only where their names match ``.*lora.*``: name the
module so (``ray_lora``) or widen that pattern.
"""

from __future__ import annotations

import dataclasses

import numpy as np

try:  # the transforms become openpi's own when it is installed
    from openpi.transforms import DataTransformFn as _TransformBase
except ImportError:  # openpi is optional: plain callables then
    _TransformBase = object

VIEWS = ("global", "local0", "local1")
OPENPI_IMAGES = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")  # pi0.5's slots, in VIEWS' order
TOKENS = 256  # per view: 224 / 14 = 16x16 patches
ACTION_DIM = 14

REPACK = {
    "images": {view: f"observation.images.{view}" for view in VIEWS},
    "token_rays": "observation.token_rays",
    "token_valid": "observation.token_valid",
    "state": "observation.state",
    "actions": "action",
    "prompt": "task",
}


def ray_features(rays: np.ndarray, bands: int = 4) -> np.ndarray:
    """γ(r): (..., 3) unit rays to (..., 3 + 6 L), the same numbers as
    :func:`fvla.train.rays.fourier_features`."""
    rays = np.asarray(rays, dtype=np.float32)
    scales = (2.0 ** np.arange(bands, dtype=np.float32)) * np.float32(np.pi)
    angles = rays[..., None, :] * scales[:, None]  # (..., L, 3)
    flat = angles.reshape(*angles.shape[:-2], -1)
    return np.concatenate((rays, np.sin(flat), np.cos(flat)), axis=-1)


def _image_hwc_uint8(image) -> np.ndarray:
    """LeRobot gives (3, H, W) floats in [0, 1]; openpi's model wants (H, W, 3) uint8."""
    image = np.asarray(image)
    if np.issubdtype(image.dtype, np.floating):
        image = (255.0 * np.clip(image, 0.0, 1.0) + 0.5).astype(np.uint8)
    if image.ndim == 3 and image.shape[0] == 3 and image.shape[-1] != 3:
        image = np.transpose(image, (1, 2, 0))
    return image


@dataclasses.dataclass(frozen=True)
class FisheyeInputs(_TransformBase):
    """A repacked export sample to openpi's model inputs (see the module's docstring)."""

    ray_bands: int = 4  # L, as the policy's ray encoding

    def __call__(self, data: dict) -> dict:
        rays = np.asarray(data["token_rays"], dtype=np.float32).reshape(len(VIEWS), TOKENS, 3)
        valid = np.asarray(data["token_valid"]).reshape(len(VIEWS), TOKENS) > 0.5
        features = ray_features(rays, self.ray_bands)
        out = {
            "state": np.asarray(data["state"], dtype=np.float32),
            "image": {slot: _image_hwc_uint8(data["images"][view]) for slot, view in zip(OPENPI_IMAGES, VIEWS)},
            # a view with no valid token is an empty arm slot's (black): the model must not attend to it
            "image_mask": {slot: np.bool_(valid[k].any()) for k, slot in enumerate(OPENPI_IMAGES)},
            "ray_features": {slot: features[k] for k, slot in enumerate(OPENPI_IMAGES)},
        }
        if "actions" in data:
            out["actions"] = np.asarray(data["actions"], dtype=np.float32)
        if "prompt" in data:
            prompt = data["prompt"]
            out["prompt"] = prompt.decode() if isinstance(prompt, bytes) else str(prompt)
        return out


@dataclasses.dataclass(frozen=True)
class FisheyeOutputs(_TransformBase):
    """The model's (H, action_dim) actions, padded by openpi, back to this project's 14."""

    def __call__(self, data: dict) -> dict:
        return {"actions": np.asarray(data["actions"])[..., :ACTION_DIM]}
