"""Normalisation statistics per domain (the paper's domain-specific action normalisation):
mean, std and the 1st/99th percentiles that pi0.5's quantile normalisation maps to [-1, 1], over
the numbers the masks mark as real. A number never real in a domain (the second slot of one-handed
demonstrations) gets the identity: mean 0, std 1, q01 -1, q99 1."""

from __future__ import annotations

import numpy as np

from fvla.errors import FvlaError


def feature_stats(values: np.ndarray, mask: np.ndarray) -> dict[str, list[float]]:
    """Per column of (M, D) values, over the rows whose mask is set."""
    v = np.where(mask, values.astype(np.float64), np.nan)
    count = mask.sum(axis=0)
    seen = count > 0
    out = {"mean": np.zeros(v.shape[1]), "std": np.ones(v.shape[1]), "q01": -np.ones(v.shape[1]),
           "q99": np.ones(v.shape[1]), "min": np.zeros(v.shape[1]), "max": np.zeros(v.shape[1])}
    if seen.any():
        s = v[:, seen]
        out["mean"][seen] = np.nanmean(s, axis=0)
        out["std"][seen] = np.nanstd(s, axis=0)
        out["q01"][seen] = np.nanquantile(s, 0.01, axis=0)
        out["q99"][seen] = np.nanquantile(s, 0.99, axis=0)
        out["min"][seen] = np.nanmin(s, axis=0)
        out["max"][seen] = np.nanmax(s, axis=0)
    result = {k: [round(float(x), 7) for x in a] for k, a in out.items()}
    result["count"] = [int(c) for c in count]
    return result


def domain_stats(state: np.ndarray, state_mask: np.ndarray, actions: np.ndarray,
                 action_mask: np.ndarray) -> dict:
    """(M, S) states and (M, H, A) chunks of one domain; action steps pooled over the chunk."""
    a = actions.reshape(-1, actions.shape[-1])
    return {"state": feature_stats(state, state_mask),
            "actions": feature_stats(a, action_mask.reshape(a.shape)), "samples": int(len(state))}


class Normaliser:
    """Applies a manifest's statistics by each sample's domain: ``quantile`` (q01..q99 to
    [-1, 1], pi0.5's), ``mean_std`` or ``none``; masked numbers become 0."""

    def __init__(self, stats: dict, mode: str) -> None:
        self.mode = mode
        self._by_domain = {}
        for domain, s in stats.items():
            self._by_domain[domain] = {key: {k: np.asarray(v, dtype=np.float32) for k, v in s[key].items()
                                             if k != "count"} for key in ("state", "actions")}

    def __call__(self, domain: str, key: str, values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        if self.mode == "none":
            return np.where(mask, values, 0.0).astype(np.float32)
        if domain not in self._by_domain:
            raise FvlaError(f"no normalisation statistics for domain {domain!r}; rebuild the dataset")
        s = self._by_domain[domain][key]
        if self.mode == "quantile":
            span = np.maximum(s["q99"] - s["q01"], 1e-6)
            out = 2.0 * (values - s["q01"]) / span - 1.0
        else:
            out = (values - s["mean"]) / np.maximum(s["std"], 1e-6)
        return np.where(mask, out, 0.0).astype(np.float32)

    def unnormalise(self, domain: str, key: str, values: np.ndarray) -> np.ndarray:
        """The inverse, for the policy's outputs (what a deployment loop sends)."""
        if self.mode == "none":
            return np.asarray(values, dtype=np.float32)
        s = self._by_domain[domain][key]
        if self.mode == "quantile":
            return ((values + 1.0) / 2.0 * np.maximum(s["q99"] - s["q01"], 1e-6) + s["q01"]).astype(np.float32)
        return (values * np.maximum(s["std"], 1e-6) + s["mean"]).astype(np.float32)
