"""The placement diagnostic's parts: the anchor bank and snapping, the candidate sets, the
episode-clustered bootstrap (coverage on a known distribution), the pairing of conditions, and
the contrasts on rows with a known effect. The study end to end runs in tests/test_dataset.py."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from fvla.calibrate.camera import paper_camera
from fvla.calibrate.se3 import angle_from_axis
from fvla.train.config import ModelConfig
from fvla.train.placement.anchors import anchor_bank, snap
from fvla.train.placement.config import DiagnoseConfig
from fvla.train.placement.data import dropout_mask
from fvla.train.placement.study import clustered_bootstrap, contrasts, window_subsets
from fvla.train.placement.windows import MIN_RANDOM, window_candidates


def test_the_anchor_bank_spreads_over_the_field_and_snapping_takes_the_nearest():
    camera = paper_camera()
    anchors = anchor_bank(camera, 30, 25.0)
    assert anchors.shape == (30, 3)
    np.testing.assert_allclose(np.linalg.norm(anchors, axis=1), 1.0)
    assert angle_from_axis(anchors).max() <= camera.theta_max_rad - np.radians(25.0) + 1e-9
    cos = anchors @ anchors.T
    np.fill_diagonal(cos, -1.0)
    spacing = np.degrees(np.arccos(cos.max(axis=1)))
    # equal areas of the cap: every anchor's nearest neighbour about sqrt(area / M) away
    cap = 2 * np.pi * (1 - np.cos(camera.theta_max_rad - np.radians(25.0)))
    ideal = np.degrees(np.sqrt(cap / 30))
    assert spacing.min() > 0.8 * ideal and spacing.max() < 1.3 * ideal
    np.testing.assert_array_equal(snap(anchors * 3.0, anchors), np.arange(30))  # an anchor snaps to itself
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d[:, 2] = np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    brute = np.argmin(np.arccos(np.clip(d @ anchors.T, -1, 1)), axis=1)
    np.testing.assert_array_equal(snap(d, anchors), brute)


def test_candidates_merge_points_on_one_anchor_keep_random_ones_and_stay_within_k():
    anchors = anchor_bank(paper_camera(), 30, 25.0)
    near = anchors[4] + 0.01
    points = [("ee_current:left", anchors[4]), ("ee_future15:left", near)] + \
             [(f"object:{k}", anchors[10 + k]) for k in range(20)]
    for k in (6, 16):
        got = window_candidates(points, anchors, k, np.random.default_rng(1))
        ids = [a for a, _ in got]
        assert len(got) == k and len(set(ids)) == k
        assert got[0] == (4, ["ee_current:left", "ee_future15:left"])  # merged, in order
        assert sum(src == ["random"] for _, src in got) == MIN_RANDOM  # the points fill the rest
        assert got == window_candidates(points, anchors, k, np.random.default_rng(1))  # seeded


def test_the_clustered_bootstrap_covers_a_known_mean_where_frames_of_an_episode_are_correlated():
    rng = np.random.default_rng(0)
    covered, naive_covered, trials = 0, 0, 150
    for _ in range(trials):
        # 12 episodes, each an offset shared by its 20 frames (ICC about 0.8), true mean 1.0
        groups = {f"ep{e}": (1.0 + rng.normal(0, 2.0) + rng.normal(0, 1.0, 20))[:, None] for e in range(12)}
        low, high = clustered_bootstrap(groups, lambda x: float(np.mean(x)), resamples=400, seed=int(rng.integers(1e9)))
        covered += low <= 1.0 <= high
        frames = {f"f{k}": row[None] for k, row in enumerate(np.concatenate(list(groups.values())))}
        low, high = clustered_bootstrap(frames, lambda x: float(np.mean(x)), resamples=400, seed=1)
        naive_covered += low <= 1.0 <= high
    assert 0.88 <= covered / trials <= 0.99
    assert naive_covered / trials < 0.6  # resampling frames, as if independent, is far too sure


def labels_for(ee: dict[str, int], objects: list[int], randoms: list[int], n: int) -> list[dict]:
    labels = [{"kind": "global"}]
    for j in range(1, n + 1):
        sources = [f"ee_current:{s}" for s, k in ee.items() if k == j] + (["object:x"] if j in objects else [])
        labels.append({"kind": "candidate", "anchor": j, "sources": sources or (["random"] if j in randoms else ["ee_past:left"])})
    labels += [{"kind": "exact", "slot": s} for s in ee]
    return labels


def test_training_dropout_shows_every_number_of_views_alike():
    rng = random.Random(0)
    kept = [dropout_mask(11, 0.0, rng) for _ in range(20000)]
    assert all(k[0] for k in kept)  # the global view always
    counts = np.bincount([k[1:].sum() for k in kept], minlength=11) / len(kept)
    assert np.abs(counts - 1 / 11).max() < 0.01  # none, one crop, ..., all ten: each 1/11
    fixed = np.bincount([dropout_mask(11, 0.5, rng)[1:].sum() for _ in range(20000)], minlength=11) / 20000
    assert fixed[:2].sum() < 0.02 and abs(fixed[5] - 0.246) < 0.02  # binomial(10, 0.5): one crop almost never


def test_subsets_hold_the_global_view_and_the_views_their_names_say():
    labels = labels_for({"left": 1, "right": 2}, [3, 4, 5], [6, 7, 8, 9], 9)
    subsets, ee, objects, randoms = window_subsets(labels)
    assert ee == {"left": 1, "right": 2} and objects == [3, 4, 5] and randoms == [6, 7, 8, 9]
    assert all(m[0] for m in subsets.values())
    assert np.flatnonzero(subsets["ee2"]).tolist() == [0, 1, 2]
    assert np.flatnonzero(subsets["random3"]).tolist() == [0, 6, 7, 8]
    assert np.flatnonzero(subsets["object3"]).tolist() == [0, 3, 4, 5]
    assert np.flatnonzero(subsets["all"]).tolist() == list(range(10))  # candidates, not the exact views
    assert np.flatnonzero(subsets["exact:right"]).tolist() == [0, 11]
    assert subsets["global"].sum() == 1


def test_conditions_of_a_window_are_paired_on_the_same_noise():
    """Two candidates with the same view get the same error: the subsets of a window share the
    noise and nothing else in the batch leaks between them."""
    from fvla.train.placement.study import measure_window
    from fvla.train.policy import FisheyeVLA

    class Data:  # the WindowDataset's to_tensors without a dataset on disk
        from fvla.dataset.stats import Normaliser

        max_views = 8
        normaliser = Normaliser({"human": {k: {"mean": [0.0] * n, "std": [1.0] * n, "q01": [-1.0] * n, "q99": [1.0] * n,
                                               "count": [1] * n} for k, n in (("state", 20), ("actions", 14))}}, "none")

        def to_tensors(self, window, rng=None, keep=None):
            v = len(window["meta"]["labels"])
            images = np.zeros((self.max_views, 224, 224, 3), np.uint8)
            images[:v] = np.stack(window["images"])
            rays = np.zeros((self.max_views, 256, 3), np.float32)
            rays[..., 2] = 1
            rays[:v] = window["rays"]
            valid = np.zeros((self.max_views, 256), bool)
            valid[:v] = window["valid"] & keep[:, None]
            types = np.full(self.max_views, 3)
            types[0] = 0
            return {"images": torch.from_numpy(images), "token_rays": torch.from_numpy(rays),
                    "token_valid": torch.from_numpy(valid), "view_types": torch.from_numpy(types),
                    "state": torch.zeros(20), "state_mask": torch.ones(20, dtype=torch.bool),
                    "actions": torch.zeros(30, 14), "action_mask": torch.ones(30, 14, dtype=torch.bool),
                    "domain": torch.tensor(0), "instruction": "pick", "episode": "ep", "frame": torch.tensor(0)}

    torch.manual_seed(0)
    policy = FisheyeVLA(ModelConfig(width=32, vit_depth=1, vit_heads=2, expert_depth=1, ray_hidden=16, denoise_steps=3)).eval()
    torch.nn.init.normal_(policy.rays.w2.weight, std=0.1)  # the rays matter, so equal rays are a real test
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for _ in range(5)]
    images[4] = images[3]  # candidates 3 and 4: the same view
    rays = rng.normal(size=(5, 256, 3)).astype(np.float32)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    rays[4] = rays[3]
    labels = [{"kind": "global"}, {"kind": "candidate", "anchor": 0, "sources": ["ee_current:left"]},
              {"kind": "candidate", "anchor": 1, "sources": ["random"]},
              {"kind": "candidate", "anchor": 2, "sources": ["random"]},
              {"kind": "candidate", "anchor": 3, "sources": ["random"]}]
    actions = np.zeros((30, 14), np.float32)
    actions[:, 0] = np.linspace(0.01, 0.3, 30)
    window = {"meta": {"labels": labels, "episode": "ep", "frame": 0, "domain": "human", "slots": ["left", None],
                       "moved_mm": {"left": 300.0}, "ee_dirs": {"left": [0.0, 0.0, 1.0]},
                       "anchor_dirs": [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8], [-0.6, 0.0, 0.8]]},
              "images": images, "rays": rays, "valid": np.ones((5, 256), bool), "actions": actions,
              "action_mask": np.tile(np.repeat([True, False], 7), (30, 1))}
    config = DiagnoseConfig(draws=2, oracle_deg="20")
    a = measure_window(policy, Data(), window, config, "relative")
    assert a["E"]["single:3"] == pytest.approx(a["E"]["single:4"], abs=1e-3)
    assert a["E"]["single:1"] != pytest.approx(a["E"]["single:2"], abs=1e-3)
    b = measure_window(policy, Data(), window, config, "relative")
    assert a["E"] == b["E"]  # the same window, the same noise


def test_contrasts_recover_a_known_effect_and_the_oracle_counts_near_ee_hits():
    rng = np.random.default_rng(0)
    rows = []
    for e in range(10):
        offset = rng.normal(0, 1.0)
        for f in range(15):
            g = 10 + offset + rng.normal(0, 0.5)
            E = {"global": g}
            rows.append({"episode": f"ep{e}", "frame": f, "E": E, "global": g, "ee1": g - 2.0, "random1": g - 0.5,
                         "object1": g - 0.5, "ee2": g - 2.5, "all": g - 3.0, "random3": g - 1.0, "object3": g - 1.0,
                         "two_handed": True, "with_objects": True, "with_three_objects": True, "still": f < 3,
                         "exact_pairs": [(g - 2.1, g - 2.0)],
                         "oracle": {"20": (f % 3 != 0, 0.25)}})
    rows[0]["two_handed"] = False  # an episode with no two-handed window...
    rows = [r for r in rows if r["episode"] != "ep0" or r is rows[0]]  # ...and with one window only
    out = contrasts(rows, DiagnoseConfig(bootstrap=300, oracle_deg="20"))
    c = out["contrasts"]
    assert c["ee_vs_random_one"]["estimate"] == pytest.approx(1.5)
    assert c["ee_vs_random_one"]["ci95"][0] == pytest.approx(1.5) and c["ee_vs_random_one"]["windows"] == 136
    assert c["two_ee_vs_one_ee"]["estimate"] == pytest.approx(0.5)
    assert c["object_vs_random_one"]["estimate"] == pytest.approx(0.0)
    assert c["exact_vs_snapped_0_30"]["estimate"] == pytest.approx(0.1)
    assert c["ee_vs_random_one_still"]["windows"] == 28
    assert out["retention_two_ee"]["windows"] == 135 and out["retention_two_ee"]["episodes"] == 9
    assert out["gains"]["ee1"]["estimate"] == pytest.approx(2.0)
    assert out["retention_two_ee"]["estimate"] == pytest.approx(2.5 / 3.0, abs=1e-4)  # reported to 4 places
    oracle = out["oracle"]["20"]
    assert oracle["hit_rate"]["estimate"] == pytest.approx(90 / 136, abs=1e-4) and oracle["chance_rate"]["estimate"] == pytest.approx(0.25)
    assert oracle["hit_minus_chance"]["ci95"][0] > 0
