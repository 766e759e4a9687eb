"""The study's measurements: the frozen diagnostic policy's endpoint error E(S) for subsets S of
each validation window's views, and the paper's contrasts with episode-clustered intervals.

Every subset holds the global view. Per window: ``global`` alone; every candidate alone
(``single:j``); both hands' current EE crops (``ee2``); all candidates (``all``); three object
crops and three random ones (``object3``, ``random3``); each slot's exact (unsnapped) EE view
(``exact:<slot>``). All subsets of a window are one batch with the same noise (the same source
frame and the same inference randomness, as the paper pairs them), and E is the mean over the
present slots of the endpoint error of the expected chunk (``draws`` chunks averaged).

Derived per window: ``ee1`` (mean over slots of the slot's current-EE crop alone), ``random1``
(mean over the random crops alone), ``object1`` (mean over the object crops alone). Gains are
g(S) = E(global) − E(S); a contrast A − B is g(A) − g(B) = E(B) − E(A), positive when A is better.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from fvla.calibrate.se3 import angle_between
from fvla.collect.raw import DOMAINS
from fvla.train.evaluate import endpoint_errors_mm
from fvla.train.placement.config import DiagnoseConfig
from fvla.train.placement.data import WindowDataset
from fvla.train.placement.windows import read_windows, window_seed
from fvla.train.policy import Policy

# contrast: (better, worse, which windows count)
CONTRASTS = {
    "ee_vs_random_one": ("ee1", "random1", "all"),
    "two_ee_vs_one_ee": ("ee2", "ee1", "two_handed"),
    "all_vs_one_ee": ("all", "ee1", "all"),
    "object_vs_random_one": ("object1", "random1", "with_objects"),
    "object_vs_random_three": ("object3", "random3", "with_three_objects"),
    "ee_vs_random_one_still": ("ee1", "random1", "still"),
}
GAIN_CONDITIONS = ("random1", "ee1", "ee2", "all", "object1", "random3", "object3")


def clustered_bootstrap(groups: dict[str, np.ndarray], statistic: Callable[[np.ndarray], float],
                        resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% percentile interval of ``statistic`` over rows, resampling whole episodes (the groups)
    with replacement: frames of one episode are far from independent."""
    episodes = [e for e in groups if len(groups[e])]
    if not episodes:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(resamples):
        pick = rng.integers(0, len(episodes), len(episodes))
        values.append(statistic(np.concatenate([groups[episodes[k]] for k in pick])))
    values = np.array(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if not len(values):
        return float("nan"), float("nan")
    return float(np.percentile(values, 2.5)), float(np.percentile(values, 97.5))


def window_subsets(labels: list[dict]) -> tuple[dict[str, np.ndarray], dict[str, int], list[int], list[int]]:
    """The subsets (view masks) of a window, each slot's current-EE candidate, the object and the
    random candidates."""
    v = len(labels)

    def mask(views) -> np.ndarray:
        m = np.zeros(v, bool)
        m[0] = True
        m[list(views)] = True
        return m

    candidates = [j for j, lab in enumerate(labels) if lab["kind"] == "candidate"]
    ee = {src.split(":", 1)[1]: j for j in candidates for src in labels[j]["sources"] if src.startswith("ee_current:")}
    objects = [j for j in candidates if any(src.startswith("object:") for src in labels[j]["sources"])]
    randoms = [j for j in candidates if labels[j]["sources"] == ["random"]]
    subsets = {"global": mask([])}
    subsets.update({f"single:{j}": mask([j]) for j in candidates})
    if len(ee) == 2:
        subsets["ee2"] = mask(set(ee.values()))
    subsets["all"] = mask(candidates)
    subsets["random3"] = mask(randoms[:3])
    if len(objects) >= 3:
        subsets["object3"] = mask(objects[:3])
    subsets.update({f"exact:{lab['slot']}": mask([j]) for j, lab in enumerate(labels) if lab["kind"] == "exact"})
    return subsets, ee, objects, randoms


def collate(items: list[dict]) -> dict:
    return {k: (torch.stack([i[k] for i in items]) if torch.is_tensor(items[0][k]) else [i[k] for i in items])
            for k in items[0]}


@torch.no_grad()
def measure_window(policy: Policy, data: WindowDataset, window: dict, config: DiagnoseConfig, mode: str) -> dict:
    """E(S) for every subset of one window, and what the contrasts need of it."""
    meta = window["meta"]
    subsets, ee, objects, randoms = window_subsets(meta["labels"])
    names = list(subsets)
    batch = collate([data.to_tensors(window, keep=subsets[n]) for n in names])
    generator = torch.Generator().manual_seed(window_seed(meta["episode"], meta["frame"], config.study_seed))
    h, a = window["actions"].shape
    noise = torch.randn((config.draws, 1, h, a), generator=generator).expand(-1, len(names), -1, -1)
    predicted = policy.sample_action_draws(batch, config.draws, noise=noise).mean(0).numpy()
    domain = DOMAINS[int(batch["domain"][0])]
    normaliser = data.normaliser
    true = window["actions"].astype(np.float64)
    E, E_slots = {}, {}
    for k, name in enumerate(names):
        p = normaliser.unnormalise(domain, "actions", predicted[k])
        E_slots[name] = endpoint_errors_mm(p, true, window["action_mask"], mode)
        E[name] = float(np.mean(E_slots[name]))
    single = lambda j: E[f"single:{j}"]  # noqa: E731
    row = {"episode": meta["episode"], "frame": meta["frame"], "E": E, "E_per_slot": E_slots,
           "ee1": float(np.mean([single(j) for j in ee.values()])) if ee else np.nan,
           "random1": float(np.mean([single(j) for j in randoms])) if randoms else np.nan,
           "object1": float(np.mean([single(j) for j in objects])) if objects else np.nan,
           "ee2": E.get("ee2", np.nan), "all": E["all"], "random3": E["random3"], "object3": E.get("object3", np.nan),
           "global": E["global"], "two_handed": len(ee) == 2, "with_objects": bool(objects),
           "with_three_objects": len(objects) >= 3,
           "still": bool(meta["moved_mm"]) and all(m < config.still_mm for m in meta["moved_mm"].values())}
    # exact-ray versus anchor-snapped, per slot near the axis
    row["exact_pairs"] = []
    for slot, j in ee.items():
        direction = np.array(meta["ee_dirs"][slot])
        off_axis = float(np.degrees(angle_between(direction, np.array([0.0, 0.0, 1.0]))))
        if f"exact:{slot}" in E and off_axis <= config.exact_max_off_axis_deg:
            row["exact_pairs"].append((E[f"exact:{slot}"], single(j)))
    # the oracle: the best single candidate, and how near an EE it and the window's candidates lie
    candidates = [j for j, lab in enumerate(meta["labels"]) if lab["kind"] == "candidate"]
    anchor_dirs = np.array(meta["anchor_dirs"])
    ee_dirs = np.array(list(meta["ee_dirs"].values()))
    deg = np.degrees(np.arccos(np.clip(anchor_dirs @ ee_dirs.T, -1.0, 1.0)))  # (candidates, EEs)
    nearest_deg = deg.min(axis=1)
    best = int(np.argmin([single(j) for j in candidates]))
    row["candidate_deg"] = {f"single:{j}": [float(a) for a in deg[i]] for i, j in enumerate(candidates)}
    row["oracle"] = {f"{t:g}": (bool(nearest_deg[best] <= t), float(np.mean(nearest_deg <= t)))
                     for t in config.oracle_angles_deg}
    return row


def measure(policy: Policy, data: WindowDataset, config: DiagnoseConfig, mode: str,
            log: Callable[[str], None] = lambda m: None) -> list[dict]:
    rows = []
    for k, window in enumerate(read_windows(data.path)):
        if not window["meta"]["ee_dirs"]:
            continue  # no arm in view: nothing to place a crop on
        rows.append(measure_window(policy, data, window, config, mode))
        if (k + 1) % 25 == 0:
            log(f"measured {k + 1}/{len(data)} windows")
    return rows


def _groups(rows: list[dict], values: Callable[[dict], list]) -> dict[str, np.ndarray]:
    groups: dict[str, list] = {}
    for r in rows:
        groups.setdefault(r["episode"], []).extend(values(r))
    arrays = {e: np.array(v, dtype=np.float64) for e, v in groups.items() if v}  # episodes without a row drop out
    return {e: a[:, None] if a.ndim == 1 else a for e, a in arrays.items()}


def _estimate(groups: dict[str, np.ndarray], statistic: Callable[[np.ndarray], float], config: DiagnoseConfig) -> dict:
    rows = np.concatenate(list(groups.values())) if groups else np.zeros((0, 1))
    low, high = clustered_bootstrap(groups, statistic, config.bootstrap, config.study_seed)
    value = statistic(rows) if len(rows) else float("nan")
    number = lambda x: round(float(x), 4) if np.isfinite(x) else None  # noqa: E731  (JSON has no NaN)
    return {"estimate": number(value), "ci95": [number(low), number(high)],
            "windows": int(len(rows)), "episodes": int(sum(1 for g in groups.values() if len(g)))}


def contrasts(rows: list[dict], config: DiagnoseConfig) -> dict:
    """Every contrast, gain, the retention and the oracle's rates, with their intervals."""
    mean_first = lambda x: float(np.mean(x[:, 0]))  # noqa: E731
    out: dict = {"windows": len(rows), "episodes": len({r["episode"] for r in rows}), "contrasts": {}, "gains": {}}
    for name, (better, worse, which) in CONTRASTS.items():
        groups = _groups(rows, lambda r: [r[worse] - r[better]] if (which == "all" or r[which]) and
                         np.isfinite(r[worse] - r[better]) else [])
        out["contrasts"][name] = _estimate(groups, mean_first, config)
    groups = _groups(rows, lambda r: [snapped - exact for exact, snapped in r["exact_pairs"]])
    out["contrasts"]["exact_vs_snapped_0_30"] = _estimate(groups, mean_first, config)
    for condition in GAIN_CONDITIONS:
        groups = _groups(rows, lambda r: [r["global"] - r[condition]] if np.isfinite(r[condition]) else [])
        out["gains"][condition] = _estimate(groups, mean_first, config)
    groups = _groups(rows, lambda r: [[r["global"] - r["ee2"], r["global"] - r["all"]]] if r["two_handed"] else [])
    ratio = lambda x: float(np.mean(x[:, 0]) / np.mean(x[:, 1])) if np.mean(x[:, 1]) > 0 else float("nan")  # noqa: E731
    out["retention_two_ee"] = _estimate(groups, ratio, config)
    out["oracle"] = {}
    for t in config.oracle_angles_deg:
        key = f"{t:g}"
        groups = _groups(rows, lambda r: [[float(r["oracle"][key][0]), r["oracle"][key][1]]])
        hit = _estimate(groups, mean_first, config)
        chance = _estimate(groups, lambda x: float(np.mean(x[:, 1])), config)
        enrichment = _estimate(groups, lambda x: float(np.mean(x[:, 0] - x[:, 1])), config)
        # the hit rate's ceiling: windows with any candidate that near an EE (an angle below the
        # anchor bank's spacing leaves many windows none)
        reachable = _estimate(groups, lambda x: float(np.mean(x[:, 1] > 0)), config)
        out["oracle"][key] = {"hit_rate": hit, "chance_rate": chance, "hit_minus_chance": enrichment,
                              "reachable_rate": reachable}
    out["still_windows"] = sum(1 for r in rows if r["still"])
    return out
