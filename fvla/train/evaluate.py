"""``fvla-train eval RUN SHARDS``: the action-chunk endpoint error on held-out episodes.

For every sample of the split, the policy's chunk (EMA weights, the samples' own domain's
statistics undone) against the recorded one: per present arm slot, the distance in mm between
the predicted and the true tool-point displacement at the chunk's last real step (in ``per_step``
mode the steps' sum). The mean comes with an episode-clustered bootstrap 95% interval: episodes,
not frames, are resampled, since frames of one episode are far from independent. For scale, the
error of predicting no motion at all (``no_motion_mm``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from fvla.collect.raw import DOMAINS
from fvla.dataset.actions import ACTION_PER_SLOT
from fvla.dataset.config import LoaderConfig
from fvla.dataset.loader import ShardDataset, make_loader
from fvla.dataset.stats import Normaliser
from fvla.errors import FvlaError
from fvla.train.trainer import load_policy

def endpoint_errors_mm(predicted: np.ndarray, true: np.ndarray, mask: np.ndarray, mode: str) -> list[float]:
    """Per present slot of one sample ((H, 14) raw actions each), the endpoint error in mm."""
    out = []
    for s in range(true.shape[1] // ACTION_PER_SLOT):
        cols = slice(s * ACTION_PER_SLOT, s * ACTION_PER_SLOT + 3)
        real = np.flatnonzero(mask[:, s * ACTION_PER_SLOT])
        if not len(real):
            continue
        last = real[-1]
        if mode == "per_step":
            p, t = predicted[: last + 1, cols].sum(0), true[: last + 1, cols].sum(0)
        else:
            p, t = predicted[last, cols], true[last, cols]
        out.append(float(np.linalg.norm(p - t)) * 1000.0)
    return out


def bootstrap_interval(per_episode: dict[str, list[float]], resamples: int = 1000, seed: int = 0) -> tuple[float, float]:
    """95% interval of the mean error, resampling episodes with replacement."""
    episodes = list(per_episode)
    rng = np.random.default_rng(seed)
    means = []
    for _ in range(resamples):
        pick = rng.integers(0, len(episodes), len(episodes))
        values = [v for k in pick for v in per_episode[episodes[k]]]
        means.append(np.mean(values))
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def evaluate(run: str | Path, shards: str | Path, split: str = "val", batch_size: int = 32, workers: int = 0,
             seed: int = 0) -> dict:
    policy = load_policy(run)
    data = ShardDataset(shards, split, LoaderConfig(shuffle_buffer=0))
    if not len(data):
        raise FvlaError(f"{shards}: the {split} split holds no samples; build with val_fraction > 0 or pass --split")
    normaliser = Normaliser(data.manifest["stats"], data.config.normalisation)
    mode = data.manifest["layout"]["action_mode"]
    generator = torch.Generator().manual_seed(seed)
    per_episode: dict[str, list[float]] = {}
    still: list[float] = []  # the reference a policy must beat: predicting no motion at all
    for batch in make_loader(data, batch_size, workers):
        predicted = policy.sample_actions(batch, generator).numpy()
        for k in range(len(batch["frame"])):
            domain = DOMAINS[int(batch["domain"][k])]
            p = normaliser.unnormalise(domain, "actions", predicted[k])
            t = normaliser.unnormalise(domain, "actions", batch["actions"][k].numpy())
            m = batch["action_mask"][k].numpy()
            per_episode.setdefault(batch["episode"][k], []).extend(endpoint_errors_mm(p, t, m, mode))
            still.extend(endpoint_errors_mm(np.zeros_like(t), t, m, mode))
    values = [v for vs in per_episode.values() for v in vs]
    low, high = bootstrap_interval(per_episode, seed=seed)
    return {"run": str(run), "split": split, "samples": len(data), "episodes": len(per_episode),
            "endpoint_error_mm": round(float(np.mean(values)), 3), "ci95_mm": [round(low, 3), round(high, 3)],
            "no_motion_mm": round(float(np.mean(still)), 3)}
