"""The policy side: the ray encoding's properties (the paper's Eq. 2), the policy's shapes and
masks, overfitting a handful of samples, exact resume, and the errors bad input gets."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from fvla.calibrate.camera import FisheyeCamera
from fvla.collect.ingest import episode_dir
from fvla.dataset.config import DatasetConfig
from fvla.dataset.manifest import assemble_shards, json_digest
from fvla.dataset.samples import SAMPLES_FILE, sample_key
from fvla.dataset.shards import TarWriter, encode_image, npy_bytes
from fvla.errors import FvlaError
from fvla.render.config import RenderConfig
from fvla.train.config import ModelConfig, TrainConfig
from fvla.train.evaluate import episode_errors, episode_errors_by_draws, evaluate, paired_difference, seed_averaged
from fvla.train.policy import FisheyeVLA
from fvla.train.rays import RayEncoding, fourier_features
from fvla.train.trainer import train

TINY = ModelConfig(width=32, vit_depth=1, vit_heads=2, expert_depth=1, ray_hidden=32)


def unit(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.normalize(x, dim=-1)


# -- the ray encoding ---------------------------------------------------------------------------

def test_the_ray_encoding_is_zero_at_init_and_a_function_of_the_ray_alone():
    torch.manual_seed(0)
    enc = RayEncoding(width=64, bands=4)
    rays = unit(torch.randn(2, 3, 256, 3))
    assert fourier_features(rays, 4).shape[-1] == 27  # the ray, then sin and cos of 2^k π r, k < 4
    assert torch.count_nonzero(enc(rays)) == 0  # W2 = 0: a pretrained encoder's features unchanged
    with torch.no_grad():
        enc.w2.weight.normal_()
    codes = enc(rays)
    # A direction seen by the global view and by a local view (any pixel) gets the same code.
    rays2 = rays.clone()
    rays2[1, 2, 17] = rays[0, 0, 200]
    np.testing.assert_allclose(enc(rays2)[1, 2, 17].detach(), codes[0, 0, 200].detach(), atol=1e-6)
    assert not torch.allclose(codes[0, 0, 200], codes[0, 0, 201])


def test_gradients_reach_w1_once_w2_moves():
    torch.manual_seed(0)
    enc = RayEncoding(width=16, bands=4, hidden=8)
    opt = torch.optim.SGD(enc.parameters(), lr=0.1)
    rays = unit(torch.randn(64, 3))
    target = torch.randn(64, 16)
    loss = ((enc(rays) - target) ** 2).mean()
    loss.backward()
    assert torch.count_nonzero(enc.w1.weight.grad) == 0 and torch.count_nonzero(enc.w2.weight.grad) > 0
    opt.step()
    opt.zero_grad()
    ((enc(rays) - target) ** 2).mean().backward()
    assert torch.count_nonzero(enc.w1.weight.grad) > 0


# -- the policy ---------------------------------------------------------------------------------

def fake_batch(b: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    valid = torch.ones(b, 3, 256, dtype=torch.bool)
    valid[0, 2] = False  # an empty slot: its view has no valid token
    mask = torch.ones(b, 30, 14, dtype=torch.bool)
    mask[0, :, 7:] = False
    mask[1, 20:] = False  # steps past the end of the track
    return {"images": torch.randint(0, 255, (b, 3, 224, 224, 3), dtype=torch.uint8, generator=g),
            "token_rays": unit(torch.randn(b, 3, 256, 3, generator=g)), "token_valid": valid,
            "state": torch.randn(b, 20, generator=g), "state_mask": torch.ones(b, 20, dtype=torch.bool),
            "actions": torch.randn(b, 30, 14, generator=g).clamp(-1, 1) * mask, "action_mask": mask,
            "instruction": [f"put the cube {k} in the bowl" for k in range(b)]}


def test_the_openpi_inputs_carry_the_policys_ray_features_and_pi05s_image_slots():
    from fvla.train.openpi import OPENPI_IMAGES, FisheyeInputs, FisheyeOutputs, ray_features

    rng = np.random.default_rng(0)
    rays = rng.normal(size=(3, 256, 3))
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    np.testing.assert_allclose(ray_features(rays), fourier_features(torch.from_numpy(rays).float(), 4).numpy(), atol=1e-5)
    valid = np.ones((3, 256), np.float32)
    valid[2] = 0.0  # an empty right slot
    chw = rng.uniform(size=(3, 3, 224, 224)).astype(np.float32)  # LeRobot's (3, H, W) in [0, 1]
    out = FisheyeInputs()({"images": dict(zip(("global", "local0", "local1"), chw)), "token_rays": rays.reshape(-1),
                           "token_valid": valid.reshape(-1), "state": np.zeros(20), "actions": np.ones((30, 14)),
                           "prompt": b"put the lime on the left box"})
    assert list(out["image"]) == list(OPENPI_IMAGES)
    assert out["image"]["base_0_rgb"].shape == (224, 224, 3) and out["image"]["base_0_rgb"].dtype == np.uint8
    assert abs(int(out["image"]["left_wrist_0_rgb"][5, 7, 1]) - 255 * chw[1, 1, 5, 7]) <= 1
    assert [bool(v) for v in out["image_mask"].values()] == [True, True, False]
    np.testing.assert_allclose(out["ray_features"]["left_wrist_0_rgb"], ray_features(rays[1]))
    assert out["prompt"] == "put the lime on the left box" and out["actions"].shape == (30, 14)
    assert FisheyeOutputs()({"actions": np.zeros((30, 32))})["actions"].shape == (30, 14)


def test_shapes_and_masks_end_to_end():
    torch.manual_seed(0)
    policy = FisheyeVLA(TINY)
    batch = fake_batch(3)
    loss = policy.loss(batch, torch.Generator().manual_seed(1))
    assert loss.ndim == 0 and torch.isfinite(loss)
    chunk = policy.sample_actions(batch, torch.Generator().manual_seed(2))
    assert chunk.shape == (3, 30, 14) and torch.isfinite(chunk).all()
    # What the masks hide does not count: masked targets changed, same loss.
    other = dict(batch, actions=torch.where(batch["action_mask"], batch["actions"], torch.full_like(batch["actions"], 9.0)))
    again = policy.loss(other, torch.Generator().manual_seed(1))
    assert float(again.detach()) == pytest.approx(float(loss.detach()), rel=1e-6)
    # Masked tokens do not reach the chunk: scrambling the empty slot's pixels changes nothing.
    scrambled = dict(batch, images=batch["images"].clone())
    scrambled["images"][0, 2] = 255 - scrambled["images"][0, 2]
    a = policy.sample_actions(batch, torch.Generator().manual_seed(3))
    b = policy.sample_actions(scrambled, torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)
    # The global-only and no-ray ablations run on the same batches.
    for config in (replace(TINY, views="global"), replace(TINY, ray_encoding=False)):
        assert FisheyeVLA(config).sample_actions(batch).shape == (3, 30, 14)


def test_with_and_without_the_ray_encoding_a_policy_starts_as_the_same_function():
    # What a paired no-rays ablation needs: the rest of the policy draws the same initial weights,
    # so that the two differ by what the rays add once trained, not by their initialisations.
    torch.manual_seed(0)
    with_rays = FisheyeVLA(TINY)
    torch.manual_seed(0)
    without = FisheyeVLA(replace(TINY, ray_encoding=False))
    shared = without.state_dict()
    assert set(shared) < set(with_rays.state_dict())
    for name, value in shared.items():
        torch.testing.assert_close(with_rays.state_dict()[name], value, rtol=0, atol=0)
    batch = fake_batch(2)
    noise = torch.randn(1, 2, 30, 14, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(with_rays.sample_action_draws(batch, 1, noise=noise),
                               without.sample_action_draws(batch, 1, noise=noise), rtol=0, atol=0)
    # Once W2 moves, the rays change the chunk.
    with torch.no_grad():
        with_rays.rays.w2.weight.normal_()
    assert not torch.allclose(with_rays.sample_action_draws(batch, 1, noise=noise),
                              without.sample_action_draws(batch, 1, noise=noise))


def test_a_handful_of_samples_is_overfitted():
    torch.manual_seed(0)
    policy = FisheyeVLA(TINY)
    batch = fake_batch(4, seed=5)
    batch["token_valid"][:] = True
    batch["action_mask"][:] = True
    optimiser = torch.optim.AdamW(policy.parameters(), lr=5e-3)
    generator = torch.Generator().manual_seed(0)
    first = None
    for _ in range(400):
        loss = policy.loss(batch, generator)
        first = first or float(loss.detach())
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert float(loss.detach()) < 0.2 * first
    chunk = policy.eval().sample_actions(batch, torch.Generator().manual_seed(1))
    assert float((chunk - batch["actions"]).abs().mean()) < 0.35 * float(batch["actions"].abs().mean())


# -- training on shards -------------------------------------------------------------------------

def fake_shards(root: Path, episodes: int = 2, frames: int = 20, domain: str = "human",
                slots: tuple[str, str] = ("left", "right"), velocity_mps: np.ndarray | None = None) -> Path:
    """A dataset folder written by the dataset stage's own writer from made-up samples; with
    ``velocity_mps``, both tool points move at that constant velocity (state and chunks alike)."""
    rng = np.random.default_rng(0)
    work = root / "work"
    summaries = {}
    for e in range(episodes):
        name = f"ep{e:03d}"
        with TarWriter(episode_dir(work, name) / SAMPLES_FILE) as tar:
            for t in range(frames):
                image = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
                files = {f"{v}.jpg": encode_image(image, "jpg", 90) for v in ("global", "local0", "local1")}
                rays = rng.normal(size=(3, 256, 3)).astype(np.float32)
                files["rays.npy"] = npy_bytes(rays / np.linalg.norm(rays, axis=-1, keepdims=True))
                files["token_valid.npy"] = npy_bytes(np.ones((3, 256), bool))
                files["views.npy"] = npy_bytes(np.zeros((2, 5), np.float32))
                state, actions = rng.normal(size=20), rng.normal(size=(30, 14)) * 0.01
                if velocity_mps is not None:  # frames 33 ms apart, chunk steps at 30 Hz
                    for slot in (0, 10):
                        state[slot:slot + 3] = 0.3 + velocity_mps * t * 0.033
                    for slot in (0, 7):
                        actions[:, slot:slot + 3] = velocity_mps * np.arange(1, 31)[:, None] / 30.0
                files["state.npy"] = npy_bytes(state.astype(np.float32))
                files["state_mask.npy"] = npy_bytes(np.ones(20, bool))
                files["actions.npy"] = npy_bytes(actions.astype(np.float32))
                files["action_mask.npy"] = npy_bytes(np.ones((30, 14), bool))
                files["json"] = json.dumps({"episode": name, "frame": t, "t_ns": t * 33_000_000, "domain": domain,
                                            "instruction": "pick", "image_format": "jpg",
                                            "slots": list(slots), "slots_present": [True, True]}).encode()
                tar.add_sample(sample_key(name, t), files)
        summaries[name] = {"domain": domain, "instruction": "pick", "frames": frames, "samples": frames,
                           "slots": list(slots), "source": "track.csv", "reasons": {}}
    camera = FisheyeCamera(width=640, height=640, K=[[180.0, 0, 319.5], [0, 180.0, 319.5], [0, 0, 1]],
                           D=[0.0, 0.0, 0.0, 0.0], max_fov_deg=200.0)
    assemble_shards(work, root / "dataset", summaries, DatasetConfig(val_fraction=0.0, arm_slots=",".join(slots)),
                    RenderConfig(), camera,
                    {"camera": json_digest(camera.to_dict()), "grippers": {}, "arms": None})
    return root / "dataset"


def test_evaluation_sets_the_policy_against_no_motion_and_constant_velocity(tmp_path):
    velocity = np.array([0.05, -0.02, 0.01])
    shards = fake_shards(tmp_path, velocity_mps=velocity)
    train(shards, tmp_path / "run", TINY, TrainConfig(steps=2, batch_size=8, workers=0, warmup_steps=1, shuffle_buffer=16))
    result = evaluate(tmp_path / "run", shards, split="train")
    assert result["samples"] == 40 and result["episodes"] == 2 and result["endpoint_error_mm"] > 0
    moved_mm = 1000 * np.linalg.norm(velocity)  # in the chunk's 1 s
    assert result["no_motion_mm"] == pytest.approx(moved_mm, rel=1e-4)
    # exact but for each episode's first sample, which has no previous frame and predicts no motion
    assert result["constant_velocity_mm"] == pytest.approx(moved_mm * 2 / 40, rel=1e-3)
    # One pass for several chunk sizes: the same errors as a pass for each (the first n of the
    # same draws), and the expected chunk errs less than a single draw of it.
    by_draws, _, _ = episode_errors_by_draws(tmp_path / "run", shards, (1, 4), split="train", seed=3)
    assert by_draws[4] == episode_errors(tmp_path / "run", shards, split="train", seed=3, chunk_samples=4)[0]
    one = [v for vs in by_draws[1].values() for v in vs]
    four = [v for vs in by_draws[4].values() for v in vs]
    assert len(one) == len(four) == 40 * 2 and np.mean(four) < np.mean(one)


def test_a_gain_pooled_over_seeds_is_the_mean_of_the_seeds_paired_gains():
    rng = np.random.default_rng(0)
    runs = [{e: list(rng.uniform(50, 150, n)) for e, n in (("ep0", 30), ("ep1", 20), ("ep2", 25))} for _ in range(6)]
    worse, better = runs[:3], runs[3:]
    pooled = paired_difference(seed_averaged(worse), seed_averaged(better))
    per_seed = [paired_difference(w, b)["mean_mm"] for w, b in zip(worse, better)]
    assert pooled["mean_mm"] == pytest.approx(np.mean(per_seed), abs=2e-3)
    low, high = pooled["ci95_mm"]
    assert low <= pooled["mean_mm"] <= high
    with pytest.raises(FvlaError, match="same samples"):
        seed_averaged([runs[0], {**runs[1], "ep2": runs[1]["ep2"][:-1]}])


def test_a_resumed_run_takes_the_uninterrupted_runs_next_steps(tmp_path):
    shards = fake_shards(tmp_path)
    config = TrainConfig(steps=6, batch_size=8, workers=0, log_every=1, checkpoint_every=3, warmup_steps=2,
                         shuffle_buffer=16)
    whole = train(shards, tmp_path / "whole", TINY, config)["losses"]
    train(shards, tmp_path / "parts", TINY, replace(config, steps=3))
    rest = train(shards, tmp_path / "parts", TINY, config)["losses"]
    assert len(whole) == 6 and len(rest) == 3
    np.testing.assert_allclose(rest, whole[3:], rtol=1e-5)  # 40 samples: the resume crosses an epoch end
    lines = [json.loads(x) for x in (tmp_path / "parts" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3, 4, 5, 6]
    from rerun.chunk import RrdReader

    summary = RrdReader(tmp_path / "parts" / "metrics.rrd").store().summary()
    assert "/train/loss" in summary and "rows=6" in summary.split("/train/loss")[1].splitlines()[0]


def test_a_trained_policy_is_dry_run_in_the_simulator_through_its_own_camera_and_arm_names(tmp_path):
    from fvla.train.deploy.config import DeployConfig
    from fvla.train.deploy.session import deploy_sim

    shards = fake_shards(tmp_path, episodes=1, frames=12, domain="robot", slots=("arm_a", "arm_b"))
    train(shards, tmp_path / "run", TINY, TrainConfig(steps=2, batch_size=4, workers=0, warmup_steps=1))
    summary = deploy_sim(str(tmp_path / "run"), DeployConfig(duration_s=0.3), tmp_path / "roll")
    assert summary["reason"] == "duration" and summary["sent"] > 0
    camera = json.loads((tmp_path / "roll" / "camera.json").read_text())
    assert (camera["width"], camera["height"], camera["max_fov_deg"]) == (640, 640, 200.0)  # the shards' camera
    assert set(json.loads((tmp_path / "roll" / "arms.json").read_text())) == {"arm_a", "arm_b"}
    # its chunks' steps came at 30 Hz: a loop at another rate would play them too fast or slow
    with pytest.raises(FvlaError, match="learnt chunks of 30 Hz steps.*set rate_hz=30"):
        deploy_sim(str(tmp_path / "run"), DeployConfig(duration_s=0.3, rate_hz=15), tmp_path / "roll15")


def test_bad_runs_get_one_line_errors(tmp_path):
    shards = fake_shards(tmp_path, episodes=1, frames=10)
    with pytest.raises(FvlaError, match="no such vision checkpoint"):
        FisheyeVLA(replace(TINY, vit_checkpoint=str(tmp_path / "missing.pt")))
    with pytest.raises(FvlaError, match="chunks of 30x14.*expects 20x14"):
        train(shards, tmp_path / "r", replace(TINY, horizon=20), TrainConfig(steps=1, workers=0))
    manifest = json.loads((shards / "manifest.json").read_text())
    manifest["schema"] = "fvla-dataset/0"
    (shards / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(FvlaError, match="schema 'fvla-dataset/0'"):
        train(shards, tmp_path / "r", TINY, TrainConfig(steps=1, workers=0))
    from fvla.train.cli import main

    assert main(["finetune", str(shards), "--init", str(tmp_path / "nothing"), "--out", str(tmp_path / "r2")]) == 2
