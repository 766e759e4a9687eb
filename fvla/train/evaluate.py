"""``fvla-train eval RUN SHARDS``: the action-chunk endpoint error on held-out episodes.

For every sample of the split, the policy's chunk (EMA weights, the samples' own domain's
statistics undone) against the recorded one: per present arm slot, the distance in mm between
the predicted and the true tool-point displacement at the chunk's last real step (in ``per_step``
mode the steps' sum). The mean comes with an episode-clustered bootstrap 95% interval: episodes,
not frames, are resampled, since frames of one episode are far from independent. For scale, the
error of predicting no motion at all (``no_motion_mm``) and of carrying each tool point on at its
current velocity (``constant_velocity_mm``: the backward difference of the sample's state and the
previous frame's, no motion where the previous frame has no sample): a policy that beats the
first but not the second has not learned even the hands' momentum.

A flow-matching policy draws its chunk from a distribution: one draw (``chunk_samples=1``, what a
deployed policy executes) scatters around the policy's expected chunk, and that scatter alone
can put a policy's error above predicting no motion even when its expected chunk is far better.
``chunk_samples`` > 1 averages that many draws to measure the expected chunk. Two runs evaluated
with the same seed see the same samples in the same order with the same noise, so their errors
pair: :func:`paired_difference` gives the mean difference with its episode-clustered interval.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from fvla.collect.raw import DOMAINS
from fvla.dataset.actions import ACTION_PER_SLOT, STATE_PER_SLOT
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
    sums = np.array([np.sum(per_episode[e]) for e in episodes])
    counts = np.array([len(per_episode[e]) for e in episodes])
    pick = rng.integers(0, len(episodes), (resamples, len(episodes)))
    means = sums[pick].sum(1) / np.maximum(counts[pick].sum(1), 1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def paired_difference(a: dict[str, list[float]], b: dict[str, list[float]], seed: int = 0) -> dict:
    """Mean of a − b over paired errors (the same samples, the same noise, in the same order)
    with its episode-clustered bootstrap 95% interval."""
    if a.keys() != b.keys() or any(len(a[e]) != len(b[e]) for e in a):
        raise FvlaError("paired errors must come from the same samples of the same episodes")
    diff = {e: list(np.subtract(a[e], b[e])) for e in a}
    low, high = bootstrap_interval(diff, seed=seed)
    mean = float(np.mean([v for vs in diff.values() for v in vs]))
    return {"mean_mm": round(mean, 3), "ci95_mm": [round(low, 3), round(high, 3)]}


def seed_averaged(errors: Sequence[dict[str, list[float]]]) -> dict[str, list[float]]:
    """Per sample, the mean of several runs' errors (seeds) on the same samples in the same order:
    a paired difference of two conditions' seed averages is the gain over the seeds, with an
    interval from its episodes."""
    first = errors[0]
    if any(e.keys() != first.keys() or any(len(e[k]) != len(first[k]) for k in first) for e in errors):
        raise FvlaError("seed-averaged errors must come from the same samples of the same episodes")
    return {k: [float(v) for v in np.mean([e[k] for e in errors], axis=0)] for k in first}


def episode_errors(run: str | Path, shards: str | Path, split: str = "val", batch_size: int = 32,
                   workers: int = 0, seed: int = 0, chunk_samples: int = 1) -> tuple[dict, dict, int]:
    """Per episode, the endpoint errors (mm) of the policy's chunks, in the split's fixed order;
    the same of the references (``no_motion`` and ``constant_velocity``, see the module's
    docstring), in frame order; and the number of samples. With ``chunk_samples`` > 1 the chunk is the mean of
    that many draws (the policy's expected chunk rather than one draw of it)."""
    errors, references, count = episode_errors_by_draws(run, shards, (chunk_samples,), split, batch_size, workers, seed)
    return errors[chunk_samples], references, count


def episode_errors_by_draws(run: str | Path, shards: str | Path, draws: Sequence[int], split: str = "val",
                            batch_size: int = 32, workers: int = 0, seed: int = 0) -> tuple[dict, dict, int]:
    """:func:`episode_errors` for several chunk sizes in one pass: for each n of ``draws``, the
    errors of the mean of the first n of the same max(draws) draws ({n: per-episode errors})."""
    if not draws or min(draws) < 1:
        raise FvlaError(f"chunk_samples must be at least 1, got {min(draws, default=0)}")
    policy = load_policy(run)
    data = ShardDataset(shards, split, LoaderConfig(shuffle_buffer=0))
    if not len(data):
        raise FvlaError(f"{shards}: the {split} split holds no samples; build with val_fraction > 0 or pass --split")
    normaliser = Normaliser(data.manifest["stats"], data.config.normalisation)
    layout = data.manifest["layout"]
    mode, step_s = layout["action_mode"], 1.0 / layout["action_rate_hz"]
    generator = torch.Generator().manual_seed(seed)
    errors: dict[int, dict[str, list[float]]] = {n: {} for n in draws}
    truths: dict[str, list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]]] = {}  # frame, t_ns, state, chunk, mask
    for batch in make_loader(data, batch_size, workers):
        chunks = policy.sample_action_draws(batch, max(draws), generator)
        predicted = {n: chunks[:n].mean(0).numpy() for n in draws}
        for k in range(len(batch["frame"])):
            domain, episode = DOMAINS[int(batch["domain"][k])], batch["episode"][k]
            t = normaliser.unnormalise(domain, "actions", batch["actions"][k].numpy())
            m = batch["action_mask"][k].numpy()
            for n in draws:
                p = normaliser.unnormalise(domain, "actions", predicted[n][k])
                errors[n].setdefault(episode, []).extend(endpoint_errors_mm(p, t, m, mode))
            state = normaliser.unnormalise(domain, "state", batch["state"][k].numpy())
            truths.setdefault(episode, []).append((int(batch["frame"][k]), int(batch["t_ns"][k]), state, t, m))
    references: dict[str, dict[str, list[float]]] = {"no_motion": {}, "constant_velocity": {}}
    for episode, samples in truths.items():
        samples.sort(key=lambda sample: sample[0])
        for j, (frame, t_ns, state, t, m) in enumerate(samples):
            before = samples[j - 1] if j else None
            velocity = ((state - before[2]) / ((t_ns - before[1]) * 1e-9) if before is not None and before[0] == frame - 1
                        else np.zeros_like(state))
            for name, chunk in (("no_motion", np.zeros_like(t)),
                                ("constant_velocity", constant_velocity_chunk(velocity, t.shape, step_s, mode))):
                references[name].setdefault(episode, []).extend(endpoint_errors_mm(chunk, t, m, mode))
    return errors, references, len(data)


def constant_velocity_chunk(state_velocity: np.ndarray, shape: tuple[int, int], step_s: float, mode: str) -> np.ndarray:
    """(H, 14) actions that carry every slot's tool point on at its velocity (from the state's
    rate of change, per second), steps ``step_s`` apart; no rotation, gripper 0."""
    chunk = np.zeros(shape)
    steps = np.arange(1, shape[0] + 1)[:, None] if mode == "relative" else np.ones((shape[0], 1))
    for s in range(shape[1] // ACTION_PER_SLOT):
        v = state_velocity[s * STATE_PER_SLOT: s * STATE_PER_SLOT + 3]
        chunk[:, s * ACTION_PER_SLOT: s * ACTION_PER_SLOT + 3] = v * step_s * steps
    return chunk


def summarise(errors: dict[str, list[float]], seed: int = 0) -> dict:
    values = [v for vs in errors.values() for v in vs]
    low, high = bootstrap_interval(errors, seed=seed)
    return {"endpoint_error_mm": round(float(np.mean(values)), 3), "ci95_mm": [round(low, 3), round(high, 3)]}


def evaluate(run: str | Path, shards: str | Path, split: str = "val", batch_size: int = 32, workers: int = 0,
             seed: int = 0, chunk_samples: int = 1) -> dict:
    errors, references, n = episode_errors(run, shards, split, batch_size, workers, seed, chunk_samples)
    return {"run": str(run), "split": split, "samples": n, "episodes": len(errors), "chunk_samples": chunk_samples,
            **summarise(errors, seed), **reference_errors(references, seed)}


def reference_errors(references: dict[str, dict[str, list[float]]], seed: int = 0) -> dict[str, float]:
    """``no_motion_mm`` and ``constant_velocity_mm``: the references' mean endpoint errors."""
    return {f"{name}_mm": summarise(e, seed)["endpoint_error_mm"] for name, e in references.items()}
