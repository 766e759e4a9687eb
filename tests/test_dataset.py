"""The dataset stage: samples against the synthetic world's ground truth, masks and reasons,
byte-identical rebuilds, per-domain statistics, the loader, and the errors bad input gets."""

from __future__ import annotations

import io
import json
import os
import shutil
import tarfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from fvla.calibrate import se3
from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper
from fvla.collect.ingest import episode_dir
from fvla.collect.synth import SynthConfig, synth
from fvla.dataset.actions import chunk_poses, frame_numbers, sample_reason, slot_chunk
from fvla.dataset.build import build
from fvla.dataset.config import DatasetConfig, LoaderConfig
from fvla.dataset.manifest import read_manifest
from fvla.dataset.pipeline import PipelineInputs, run_pipeline
from fvla.dataset.shards import TarWriter, decode_sample, iter_tar_samples, load_npy, npy_bytes, tar_members
from fvla.dataset.stats import Normaliser
from fvla.dataset.trajectories import EpisodeTracks, SlotTrack
from fvla.errors import FvlaError
from fvla.render.config import RenderConfig
from fvla.tracking.config import DetectConfig, StateConfig
from fvla.tracking.smoother import SmoothConfig
from fvla.trackfile import read_track, row_pose

H = 30


# -- the numbers, on hand-made tracks ---------------------------------------------------------

def moving_slot(n: int, has: np.ndarray | None = None, name: str = "left") -> SlotTrack:
    """A TCP moving along x and turning about z, with known poses."""
    T = np.array([se3.transform(se3.rotation_about_z(0.02 * k), [0.01 * k, 0.0, 0.5]) for k in range(n)])
    has = np.ones(n, bool) if has is None else has
    T[~has] = np.nan
    return SlotTrack(name, T, has, np.where(np.arange(n) < n // 2, 1.0, 0.0))


def test_relative_and_per_step_chunks_give_back_the_future_poses():
    slot = moving_slot(50)
    for mode in ("relative", "per_step"):
        actions, mask = slot_chunk(slot, 5, H, mode)
        assert mask.all()
        poses = chunk_poses(slot.T_cam_tcp[5], actions, mode)
        np.testing.assert_allclose(poses, slot.T_cam_tcp[6:6 + H], atol=1e-12)
    relative, _ = slot_chunk(slot, 5, H, "relative")
    np.testing.assert_allclose(relative[:, 0], 0.01 * np.arange(1, H + 1), atol=1e-12)  # against t
    np.testing.assert_allclose(relative[:, 5], 0.02 * np.arange(1, H + 1), atol=1e-12)
    per_step, _ = slot_chunk(slot, 5, H, "per_step")
    np.testing.assert_allclose(per_step[:, 0], 0.01, atol=1e-12)  # against the step before
    np.testing.assert_allclose(relative[:, 6], slot.gripper[6:6 + H])  # the gripper is absolute


def test_a_faster_camera_gives_the_same_chunks_at_the_action_rate():
    # the same motion seen at 60 fps: its chunks at 30 Hz steps are the 30 fps camera's chunks
    n = 200
    T60 = np.array([se3.transform(se3.rotation_about_z(0.3 * np.sin(k / 40)), [0.1 * np.sin(k / 25), 0.0, 0.5])
                    for k in range(n)])
    grip = (np.arange(n) > 90).astype(float)
    slot60 = SlotTrack("left", T60, np.ones(n, bool), grip)
    slot30 = SlotTrack("left", T60[::2], np.ones(n // 2, bool), grip[::2])
    tracks60 = EpisodeTracks(np.arange(n) * 16_666_667 + 7, (slot60, None), "track.csv")
    tracks30 = EpisodeTracks(np.arange(n // 2) * 33_333_333, (slot30, None), "track.csv")
    assert tracks60.frames_per_step(30.0) == 2 and tracks30.frames_per_step(30.0) == 1
    assert tracks60.frames_per_step(0.0) == 1  # a step per frame
    for mode in ("relative", "per_step"):
        for t in (0, 10, 70, 85):  # 85: the chunk runs past the last frame and is masked there
            a60 = frame_numbers(tracks60, 2 * t, H, mode, stride=2)
            a30 = frame_numbers(tracks30, t, H, mode, stride=1)
            for key in a30:
                np.testing.assert_allclose(a60[key], a30[key], atol=1e-6, err_msg=f"{key} {mode} t={t}")
    # a frame lost between two steps still breaks the chunk
    has = np.ones(n, bool)
    has[41] = False
    gappy = SlotTrack("left", T60, has, grip)
    assert sample_reason(gappy, 20, H, stride=2) == "chunk_crosses_lost"
    assert sample_reason(gappy, 42, H, stride=2) is None
    # rates that are no whole multiple, or a camera slower than the action rate: a clear error
    for fps in (25.0, 15.0, 45.0):
        tracks = EpisodeTracks((np.arange(50) * 1e9 / fps).astype(np.int64), (slot30, None), "track.csv")
        with pytest.raises(FvlaError, match=f"{fps:.3g} fps is not a whole multiple of action_rate_hz=30.*action_rate_hz={fps:.3g}"):
            tracks.frames_per_step(30.0)
    assert EpisodeTracks((np.arange(50) * 1e9 / 29.97).astype(np.int64), (slot30, None), "").frames_per_step(30.0) == 1


def test_lost_frames_and_chunks_that_cross_them_are_not_samples_but_a_track_ending_is_masked():
    has = np.ones(100, bool)
    has[40:45] = False  # a gap the track comes back from
    has[80:] = False  # the hand leaves for good
    slot = moving_slot(100, has)
    assert sample_reason(slot, 42, H) == "lost"
    assert sample_reason(slot, 20, H) == "chunk_crosses_lost"  # 21..50 reaches the gap
    assert sample_reason(slot, 9, H) is None  # 10..39 stops short of it
    assert sample_reason(slot, 60, H) is None  # 61..90 runs past the last pose at 79: masked
    _, mask = slot_chunk(slot, 60, H, "relative")
    assert mask[:19].all() and not mask[19:].any()


def test_an_empty_slot_is_masked_whole_and_an_unknown_gripper_masks_its_numbers_only():
    slot = moving_slot(60)
    slot = SlotTrack(slot.name, slot.T_cam_tcp, slot.has_pose, np.full(60, np.nan))
    tracks = EpisodeTracks(np.arange(60) * 33_333_333, (slot, None), "track.csv")
    numbers = frame_numbers(tracks, 10, H, "relative")
    assert numbers["actions"].shape == (H, 14) and numbers["state"].shape == (20,)
    assert numbers["action_mask"][:, :6].all() and not numbers["action_mask"][:, 6].any()
    assert not numbers["action_mask"][:, 7:].any() and not numbers["state_mask"][10:].any()
    assert numbers["state_mask"][:9].all() and not numbers["state_mask"][9]


def test_quantile_normalisation_maps_q01_q99_to_the_unit_interval_and_back():
    stats = {"human": {k: {"mean": [1.0, 2.0], "std": [2.0, 4.0], "q01": [0.0, -1.0], "q99": [4.0, 3.0], "count": [5, 5]}
                       for k in ("state", "actions")}}
    n = Normaliser(stats, "quantile")
    x = np.array([[0.0, 3.0], [4.0, -1.0]], dtype=np.float32)
    y = n("human", "actions", x, np.ones_like(x, bool))
    np.testing.assert_allclose(y, [[-1, 1], [1, -1]])
    np.testing.assert_allclose(n.unnormalise("human", "actions", y), x, atol=1e-6)
    assert n("human", "actions", x, np.zeros_like(x, bool)).sum() == 0  # masked numbers are 0
    with pytest.raises(FvlaError, match="domain 'robot'"):
        n("robot", "actions", x, np.ones_like(x, bool))


# -- a built dataset from the synthetic world ---------------------------------------------------

@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Two-handed and one-handed handheld episodes and a robot episode, through the pipeline."""
    root = tmp_path_factory.mktemp("dataset")
    raw = root / "raw"
    small = dict(seconds=2.5, scale=0.45, calibration_frames=0, seed=3, tag_size_m=0.038)  # tags big enough at 875 px
    synth(raw / "two", SynthConfig(episodes=1, hands=2, robot_episodes=1, **small), log=lambda m: None)
    synth(raw / "one", SynthConfig(episodes=1, hands=1, robot_episodes=0, **small), log=lambda m: None)
    hand = raw / "two" / "handheld"
    shutil.rmtree(raw / "one" / "robot", ignore_errors=True)
    inputs = PipelineInputs(raw, hand / "camera.json", [hand / "left.gripper.json", hand / "right.gripper.json"],
                            root / "work", arms=raw / "two" / "robot" / "truth" / "arms.json", view=False)
    # At 875 px a tag's depth is uncertain by more than the default 5 mm: trust a little more.
    configs = (DetectConfig(), SmoothConfig(max_sigma_mm=15.0), StateConfig(), RenderConfig(),
               DatasetConfig(val_fraction=0.0, workers=2))
    result = run_pipeline(inputs, configs)
    return {"root": root, "raw": raw, "work": root / "work", "dataset": root / "work" / "dataset",
            "camera": load_camera(hand / "camera.json"), "result": result, "inputs": inputs, "configs": configs}


def samples_of(dataset: Path) -> list[dict]:
    manifest = read_manifest(dataset)
    return [decode_sample(k, f, s["name"]) for s in manifest["shards"] for k, f in iter_tar_samples(dataset / s["name"])]


def truth_poses(raw: Path, episode: str) -> dict[tuple[int, str], np.ndarray]:
    session, _, name = episode.rpartition("/")
    return {(int(r["frame"]), r["gripper"]): row_pose(r) for r in read_track(raw / session / "truth" / f"{name}.truth.csv")}


def test_the_pipeline_counts_every_frame_and_fills_the_slots(built):
    manifest = read_manifest(built["dataset"])
    episodes = manifest["episodes"]
    assert set(episodes) == {"one/handheld/ep000", "two/handheld/ep000", "two/robot/ep000"}
    for e in episodes.values():
        assert e["samples"] + sum(e["reasons"].values()) == e["frames"]
        assert e["samples"] > 0.3 * e["frames"]
    assert episodes["two/robot/ep000"]["source"] == "mcap" and episodes["two/robot/ep000"]["domain"] == "robot"
    # The robot episode's poses come from its MCAP: no time is spent detecting its tags.
    assert built["result"]["detect"]["other_domains"] == 1 and built["result"]["detect"]["episodes"] == 2
    assert not (episode_dir(built["work"], "two/robot/ep000") / "detect.json").exists()
    assert (episode_dir(built["work"], "two/handheld/ep000") / "detect.json").exists()
    assert episodes["one/handheld/ep000"]["slots"].count(None) == 1
    assert "coverage" in built["result"]["table"] and "build" in built["result"]["seconds"]
    for s in samples_of(built["dataset"]):
        assert [im.shape for im in s["images"]] == [(224, 224, 3)] * 3
        assert s["rays"].shape == (3, 256, 3) and s["actions"].shape == (H, 14)
        np.testing.assert_allclose(np.linalg.norm(s["rays"], axis=-1), 1.0, atol=1e-5)
        present = s["meta"]["slots_present"]
        for k, here in enumerate(present):
            assert s["token_valid"][1 + k].any() == here
            assert s["action_mask"][:, 7 * k].any() == here
        if not all(present):
            assert s["images"][1 + present.index(False)].max() == 0


def test_actions_reproduce_the_true_motion_within_the_tracking_error(built):
    mode = built["configs"][4].action_mode
    errors = {"human": [], "robot": []}
    tracking = []
    for s in samples_of(built["dataset"]):
        meta = s["meta"]
        truth = truth_poses(built["raw"], meta["episode"])
        for k, name in enumerate(meta["slots"]):
            if name is None:
                continue
            state = s["state"][10 * k: 10 * k + 10].astype(np.float64)
            T0 = se3.transform(np.column_stack((state[3:6], state[6:9], np.cross(state[3:6], state[6:9]))), state[:3])
            tracking.append(np.linalg.norm(T0[:3, 3] - truth[(meta["frame"], name)][:3, 3]))
            steps = s["action_mask"][:, 7 * k]
            poses = chunk_poses(T0, s["actions"][steps, 7 * k: 7 * k + 7].astype(np.float64), mode)
            for j, T in zip(np.flatnonzero(steps) + 1, poses):
                errors[meta["domain"]].append(np.linalg.norm(T[:3, 3] - truth[(meta["frame"] + j, name)][:3, 3]))
    human, robot = (np.array(errors[d]) * 1000 for d in ("human", "robot"))
    assert len(human) > 1000 and len(robot) > 1000
    # Human actions come from the tags: as far from the truth as the track itself is.
    track_mm = np.array(tracking) * 1000
    assert np.median(human) < 2.0 * np.median(track_mm) + 1.0 and np.median(human) < 15.0
    # Robot actions come from the robot through arms.json: exact up to float32 and interpolation.
    assert np.percentile(robot, 99) < 0.5


def test_rebuilding_gives_byte_identical_shards_and_manifest(built, tmp_path):
    work, camera = built["work"], built["camera"]
    config = built["configs"][4]
    for record_file in work.glob("*/*/ep000/samples.json"):
        record_file.unlink()  # force every episode to be rendered again
    again = tmp_path / "again"
    grippers = [load_gripper(p) for p in built["inputs"].grippers]
    # how the build runs (processes, decoder threads) changes nothing it writes
    build(work, camera, again, RenderConfig(), replace(config, workers=1, decode_threads=1), built["inputs"].arms, grippers)
    first = sorted(p.name for p in built["dataset"].iterdir())
    assert first == sorted(p.name for p in again.iterdir())
    for name in first:
        assert (built["dataset"] / name).read_bytes() == (again / name).read_bytes(), name


def test_array_members_are_the_files_np_save_writes():
    # npy_bytes caches headers by dtype and shape: its bytes must stay np.save's
    arrays = [np.zeros((3, 256, 3), np.float32) + 0.5, np.ones((30, 14), bool), np.arange(20, dtype=np.float32),
              np.zeros((0, 3)), np.arange(12, dtype=">i4").reshape(3, 4), np.asfortranarray(np.ones((3, 4))),
              np.arange(24.0).reshape(4, 6)[:, ::2]]
    for a in arrays * 2:  # the second time from the cache
        expected = io.BytesIO()
        np.save(expected, np.ascontiguousarray(a), allow_pickle=False)
        assert npy_bytes(a) == expected.getvalue()
        assert np.array_equal(load_npy(npy_bytes(a)), a)


def test_shards_are_the_tar_files_tarfile_writes_and_read_back_whole(tmp_path):
    # The writer fills headers itself (tarfile's addfile is slow): the bytes must stay tarfile's,
    # for short names, names past the 100-byte field (GNU long names), non-ASCII and empty members.
    rng = np.random.default_rng(0)
    members = [(f"ep_{k}/{k:06d}.{suffix}", rng.bytes(int(rng.integers(1, 3000))))
               for k in range(5) for suffix in ("global.jpg", "rays.npy", "json")]
    members += [("a" * 99, b"x"), ("b" * 100, b"yy"), ("c" * 150 + ".npy", b"z" * 700), ("é.json", b"{}"), ("empty", b"")]
    expected = io.BytesIO()
    with tarfile.open(fileobj=expected, mode="w", format=tarfile.GNU_FORMAT) as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size, info.mode, info.mtime = len(data), 0o644, 0
            tar.addfile(info, io.BytesIO(data))
    with TarWriter(tmp_path / "s.tar") as writer:
        for name, data in members:
            writer.add(name, data)
    assert (tmp_path / "s.tar").read_bytes() == expected.getvalue()
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "s.tar").stat().st_mode & 0o777 == 0o666 & ~umask  # readable by the team, as open() makes it
    with open(tmp_path / "s.tar", "rb") as f:
        assert list(tar_members(f)) == members
    with tarfile.open(tmp_path / "s.tar") as tar:  # and the standard reader agrees
        assert [(m.name, tar.extractfile(m).read()) for m in tar.getmembers()] == members


def test_statistics_are_per_domain_and_the_loader_applies_each_domains_own(built):
    manifest = read_manifest(built["dataset"])
    stats = manifest["stats"]
    assert set(stats) == {"human", "robot"}
    samples = samples_of(built["dataset"])
    for domain in ("human", "robot"):
        mine = [s for s in samples if s["meta"]["domain"] == domain]
        actions = np.concatenate([s["actions"] for s in mine])
        mask = np.concatenate([s["action_mask"] for s in mine])
        col = actions[mask[:, 0], 0]
        assert stats[domain]["actions"]["count"][0] == len(col)
        np.testing.assert_allclose(stats[domain]["actions"]["mean"][0], col.mean(), rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(stats[domain]["actions"]["q99"][0], np.quantile(col, 0.99), rtol=1e-4, atol=1e-7)
    assert stats["human"]["actions"]["std"][0] != stats["robot"]["actions"]["std"][0]
    from fvla.dataset.loader import ShardDataset

    data = ShardDataset(built["dataset"], "train", LoaderConfig(shuffle_buffer=0))
    normaliser = Normaliser(stats, "quantile")
    by_key = {(s["meta"]["episode"], s["meta"]["frame"]): s for s in samples}
    for item in data:
        raw = by_key[(item["episode"], int(item["frame"]))]
        domain = raw["meta"]["domain"]
        back = normaliser.unnormalise(domain, "actions", item["actions"].numpy())
        m = raw["action_mask"]
        np.testing.assert_allclose(back[m], raw["actions"][m], atol=2e-5)


def test_the_loader_splits_shards_across_workers_and_ranks_and_shuffles_by_epoch(built):
    from fvla.dataset.loader import ShardDataset, make_loader

    total = read_manifest(built["dataset"])["splits"]["train"]["samples"]
    seen = []
    for batch in make_loader(ShardDataset(built["dataset"], "train", LoaderConfig(shuffle_buffer=64)), 16, workers=2):
        assert batch["images"].dtype == torch.uint8 and batch["images"].shape[1:] == (3, 224, 224, 3)
        assert batch["token_rays"].shape[1:] == (3, 256, 3) and batch["actions"].shape[1:] == (H, 14)
        seen += [(e, int(f)) for e, f in zip(batch["episode"], batch["frame"])]
    assert len(seen) == total and len(set(seen)) == total  # every sample once
    parts = [[(s["episode"], int(s["frame"])) for s in ShardDataset(built["dataset"], "train", LoaderConfig(shuffle_buffer=0), rank=r, world_size=2)]
             for r in range(2)]
    assert not set(parts[0]) & set(parts[1]) and len(parts[0]) + len(parts[1]) == total
    assert [len(ShardDataset(built["dataset"], "train", rank=r, world_size=2)) for r in range(2)] == [len(p) for p in parts]
    data = ShardDataset(built["dataset"], "train", LoaderConfig(shuffle_buffer=64, seed=1))
    order = lambda: [int(s["frame"]) for s in data]  # noqa: E731
    first = order()
    assert first == order()  # same seed and epoch, same order
    data.set_epoch(1)
    assert first != order()


def test_batches_collated_in_the_workers_hold_the_samples_in_one_shared_buffer(built):
    from fvla.dataset.loader import ShardDataset, make_loader

    data = ShardDataset(built["dataset"], "train", LoaderConfig(shuffle_buffer=0))
    one_by_one = list(data)
    batches = list(make_loader(data, 7, workers=0))
    assert [len(b["frame"]) for b in batches] == [7] * (len(one_by_one) // 7) + ([len(one_by_one) % 7] if len(one_by_one) % 7 else [])
    k = 0
    for batch in batches:
        for b in range(len(batch["frame"])):
            sample = one_by_one[k]
            for key, value in sample.items():
                if isinstance(value, torch.Tensor):
                    assert batch[key].dtype == value.dtype and torch.equal(batch[key][b], value), key
                else:
                    assert batch[key][b] == value, key
            k += 1
    assert k == len(one_by_one)
    assert all(len(b["frame"]) == 7 for b in make_loader(data, 7, workers=0, drop_last=True))
    batch = next(iter(make_loader(data, 7, workers=1)))
    tensors = [v for v in batch.values() if isinstance(v, torch.Tensor)]
    assert len({t.untyped_storage().data_ptr() for t in tensors}) == 1  # one storage: one hand-over
    assert all(torch.equal(batch[key], torch.stack([s[key] for s in one_by_one[:7]])) for key in ("images", "actions", "t_ns"))


def test_a_truncated_shard_is_named_by_the_loader(built, tmp_path):
    from fvla.dataset.loader import ShardDataset

    copy = tmp_path / "ds"
    shutil.copytree(built["dataset"], copy)
    shard = copy / read_manifest(copy)["shards"][0]["name"]
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    with pytest.raises(FvlaError, match=f"{shard.name}.*truncated"):
        ShardDataset(copy, "train")
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["shards"][0]["bytes"] = len(data) // 2  # a manifest that agrees on the size
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(FvlaError, match=f"{shard.name}.*(truncated|damaged)"):
        list(ShardDataset(copy, "train", LoaderConfig(shuffle_buffer=0)))


def test_a_camera_other_than_the_datasets_is_refused(built):
    from fvla.dataset.loader import ShardDataset

    other = replace(built["camera"], max_fov_deg=200.0)
    with pytest.raises(FvlaError, match="another camera.json"):
        ShardDataset(built["dataset"], "train", camera=other)


def test_rerendering_with_no_jitter_reproduces_the_stored_views_and_with_jitter_moves_images_and_rays_together(built):
    from fvla.dataset.loader import ShardDataset
    from fvla.render.renderer import Renderer
    from fvla.render.views import VirtualView

    camera = built["camera"]
    tiny = LoaderConfig(shuffle_buffer=0, jitter_direction_deg=1e-9)
    plain = {(s["episode"], int(s["frame"])): s for s in ShardDataset(built["dataset"], "train", LoaderConfig(shuffle_buffer=0))}
    for k, s in enumerate(ShardDataset(built["dataset"], "train", tiny, camera=camera, frames_from=built["work"])):
        if k % 25:
            continue
        p = plain[(s["episode"], int(s["frame"]))]
        np.testing.assert_allclose(s["token_rays"], p["token_rays"], atol=1e-6)
        diff = (s["images"][1:].float() - p["images"][1:].float()).abs().mean()
        assert diff < 4.0  # the stored views went through JPEG
    jitter = LoaderConfig(shuffle_buffer=0, jitter_direction_deg=3.0, jitter_focal=0.1)
    s = next(iter(ShardDataset(built["dataset"], "train", jitter, camera=camera, frames_from=built["work"])))
    p = plain[(s["episode"], int(s["frame"]))]
    k = int(np.flatnonzero([bool(p["token_valid"][1 + j].any()) for j in range(2)])[0])  # a present slot
    g = s["view_geometry"][k].numpy().astype(np.float64)
    view = VirtualView(g[:3], float(g[3]), int(g[4]), int(g[4]))
    rays, _ = Renderer(camera).local_token_rays(view)
    np.testing.assert_allclose(s["token_rays"][1 + k].numpy(), rays, atol=1e-6)  # the rays are the new view's
    assert not np.allclose(s["token_rays"][1 + k], p["token_rays"][1 + k], atol=1e-3)
    with pytest.raises(FvlaError, match="camera.json and the work folder"):
        ShardDataset(built["dataset"], "train", jitter)


def test_bad_episodes_are_reported_and_skipped(built, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(built["work"], work, ignore=shutil.ignore_patterns("dataset", "samples.*"))
    track = work / "two" / "handheld" / "ep000" / "track.csv"
    lines = track.read_text().splitlines()
    lines.append(lines[-1].replace(lines[-1].split(",")[0], "9999", 1))
    track.write_text("\n".join(lines) + "\n")
    arms = json.loads(built["inputs"].arms.read_text())
    del arms["right"]
    (tmp_path / "arms.json").write_text(json.dumps(arms))
    summary = build(work, built["camera"], tmp_path / "ds", RenderConfig(), replace(built["configs"][4], workers=1),
                    tmp_path / "arms.json")
    assert summary["failed"] == 2
    assert "frame 9999 is not in the video" in summary["failures"]["two/handheld/ep000"]
    assert "arms.json lacks" in summary["failures"]["two/robot/ep000"] and "right" in summary["failures"]["two/robot/ep000"]
    assert read_manifest(tmp_path / "ds")["splits"]["train"]["episodes"] == ["one/handheld/ep000"]
    assert not list((tmp_path / "ds").glob(".*.tmp"))


def test_the_random_rule_holds_a_direction_per_chunk_inside_the_field_and_redraws_it_the_same(built):
    from fvla.calibrate.se3 import angle_from_axis
    from fvla.dataset.placement import ViewPlacer

    n = 100
    tracks = EpisodeTracks(np.arange(n) * 33_333_333, (moving_slot(n), None), "track.csv")
    render = RenderConfig(edge_margin_deg=20.0)
    runs = [[ViewPlacer("random", built["camera"], render, tracks, "ep", H).views_at(t) for t in range(n)] for _ in range(2)]
    runs.append([ViewPlacer("random", built["camera"], render, tracks, "ep2", H).views_at(t) for t in range(n)])
    d = np.array([[v[0].direction_cam for v in run] for run in runs])
    assert all(v[1] is None for v in runs[0])  # an empty slot gets no view
    np.testing.assert_array_equal(d[0], d[1])  # the same episode draws the same views
    assert not np.allclose(d[0], d[2])  # another episode draws others
    for w in range(0, n, H):
        assert np.allclose(d[0, w:w + H], d[0, w])  # held for a chunk
    assert len({tuple(np.round(d[0, w], 6)) for w in range(0, n, H)}) == len(range(0, n, H))
    assert angle_from_axis(d[0]).max() <= built["camera"].theta_max_rad - np.radians(20.0) + 1e-9


def test_view_rules_render_random_object_and_front_views_and_named_ablations_check_them(built, tmp_path, capsys):
    from fvla.collect.ingest import open_episode
    from fvla.collect.raw import objects_csv, read_objects_csv
    from fvla.dataset.placement import slot_object
    from fvla.render.renderer import Renderer
    from fvla.render.views import front_camera_view
    from fvla.train.cli import main as train_main
    from fvla.train.config import NAMED

    work = tmp_path / "work"
    shutil.copytree(built["work"], work, ignore=shutil.ignore_patterns("dataset", "samples.*"))
    camera, base = built["camera"], replace(built["configs"][4], workers=1)
    grippers = [load_gripper(p) for p in built["inputs"].grippers]
    episode = "two/handheld/ep000"
    got = {}
    for rule in ("random", "front"):
        build(work, camera, tmp_path / rule, RenderConfig(), replace(base, view_rule=rule), episodes=episode)
        got[rule] = samples_of(tmp_path / rule)
    # object: the robot episode's objects.csv is gone, so it is reported and skipped
    robot_objects = objects_csv(built["raw"] / "two" / "robot" / "ep000.mp4")
    hidden = robot_objects.with_name("hidden.csv")
    robot_objects.rename(hidden)
    try:
        summary = build(work, camera, tmp_path / "object", RenderConfig(), replace(base, view_rule="object"),
                        built["inputs"].arms, grippers, episodes="two/*")
    finally:
        hidden.rename(robot_objects)
    assert summary["failed"] == 1 and "ep000.objects.csv" in summary["failures"]["two/robot/ep000"]
    got["object"] = samples_of(tmp_path / "object")
    objects = read_objects_csv(objects_csv(built["raw"] / "two" / "handheld" / "ep000.mp4"))
    assert {o.slot for o in objects} == {"left", "right"}
    for s in got["object"]:
        for k, name in enumerate(s["meta"]["slots"]):
            want = slot_object(objects, name).p_cam
            np.testing.assert_allclose(s["views"][k][:3], want / np.linalg.norm(want), atol=1e-6)
    windows = {(s["meta"]["frame"] // H, tuple(np.round(s["views"][0][:3], 5))) for s in got["random"]}
    assert len(windows) == len({w for w, _ in windows}) > 1  # one direction per chunk window
    renderer = Renderer(camera)
    front = front_camera_view(90.0)
    reader = open_episode(work, episode, "rgb")
    for s in got["front"][::20]:
        assert s["meta"]["slots_present"] == [True, True] and s["meta"]["local_views"] == [False, False]
        assert s["action_mask"][:, [0, 7]].any(axis=0).all()  # both arms' actions stay
        assert not s["token_valid"][1:].any() and max(im.max() for im in s["images"][1:]) == 0
        np.testing.assert_allclose(s["rays"][0], renderer.local_token_rays(front)[0], atol=1e-6)
        want = renderer.local_view(reader.read(s["meta"]["frame"]).image, front)
        assert np.abs(s["images"][0].astype(float) - want).mean() < 3.0  # the same view, through JPEG
    reader.close()
    assert NAMED["random-crops"].unmet(read_manifest(tmp_path / "random")) == []
    assert NAMED["front-camera"].unmet(read_manifest(tmp_path / "front")) == []
    assert "view_rule=random" in NAMED["random-crops"].unmet(read_manifest(built["dataset"]))[0]
    assert [u.split("=")[0] for u in NAMED["no-motion-lead"].unmet(read_manifest(built["dataset"]))] == ["tau_s", "beta"]
    assert train_main(["pretrain", str(tmp_path / "random"), "--out", str(tmp_path / "run")]) == 2
    assert "needs shards built with view_rule=focal (built with random)" in capsys.readouterr().err


def test_the_placement_diagnostic_runs_end_to_end_on_re_rendered_candidate_views(built, tmp_path):
    from fvla.dataset.manifest import split_of
    from fvla.render.renderer import Renderer
    from fvla.render.views import VirtualView
    from fvla.train.config import ModelConfig, TrainConfig
    from fvla.train.placement.anchors import anchor_bank, snap
    from fvla.train.placement.config import DiagnoseConfig
    from fvla.train.placement.diagnose import diagnose
    from fvla.train.placement.report import ROWS
    from fvla.train.placement.windows import read_windows

    camera, config = built["camera"], built["configs"][4]
    episodes = sorted(read_manifest(built["dataset"])["episodes"])
    salt = next(f"s{k}" for k in range(100) if [split_of(e, replace(config, val_fraction=0.5, split_salt=f"s{k}"))
                                                for e in episodes].count("val") == 1)
    grippers = [load_gripper(p) for p in built["inputs"].grippers]
    dataset = tmp_path / "ds"
    build(built["work"], camera, dataset, RenderConfig(), replace(config, val_fraction=0.5, split_salt=salt),
          built["inputs"].arms, grippers)
    study = DiagnoseConfig(window_stride=25, draws=1, bootstrap=200)
    tiny = ModelConfig(width=32, vit_depth=1, vit_heads=2, expert_depth=1, ray_hidden=16, denoise_steps=2)
    result = diagnose(dataset, built["work"], camera, tmp_path / "diag", study, tiny,
                      TrainConfig(steps=2, batch_size=2, workers=0, warmup_steps=1, checkpoint_every=10))
    assert result["windows"] >= 1 and set(result["contrasts"]) == {k for k, _ in ROWS}
    table = (tmp_path / "diag" / "placement.md").read_text()
    assert all(label in table for _, label in ROWS) and (tmp_path / "diag" / "placement.png").stat().st_size > 0
    assert json.loads((tmp_path / "diag" / "placement.json").read_text())["windows"] == result["windows"]
    # the candidate views are the anchors' views, and each current EE sits on its nearest anchor
    anchors = anchor_bank(camera, study.anchors, study.anchor_margin_deg)
    renderer = Renderer(camera)
    window = next(read_windows(tmp_path / "diag" / "windows-val.tar"))
    labels = window["meta"]["labels"]
    assert labels[0]["kind"] == "global" and len([lab for lab in labels if lab["kind"] == "candidate"]) == 16
    for j, lab in enumerate(labels):
        if lab["kind"] != "candidate":
            continue
        view = VirtualView.from_fov(anchors[lab["anchor"]], study.crop_fov_deg, 224, 224)
        np.testing.assert_allclose(window["rays"][j], renderer.local_token_rays(view)[0], atol=1e-6)
        for src in lab["sources"]:
            if src.startswith("ee_current:"):
                assert snap(np.array(window["meta"]["ee_dirs"][src.split(":")[1]]), anchors)[0] == lab["anchor"]
    # the per-window record: each subset's error per hand (their mean is E) and each candidate's angle to each EE
    row = json.loads((tmp_path / "diag" / "placement-windows.json").read_text())[0]
    hands = len(row["candidate_deg"]["single:1"])
    assert all(len(e) == hands and np.isclose(np.mean(e), row["E"][k]) for k, e in row["E_per_slot"].items())
    assert set(row["candidate_deg"]) == {k for k in row["E"] if k.startswith("single:")}
    with pytest.raises(FvlaError, match="no validation windows"):
        diagnose(built["dataset"], built["work"], camera, tmp_path / "none", study, tiny, TrainConfig(steps=1))


def test_the_contact_sheet_and_the_command_line(built, tmp_path, capsys):
    from fvla.dataset.cli import main

    out = tmp_path / "sheet.png"
    assert main(["view", str(built["dataset"]), "--out", str(out), "--samples", "3"]) == 0
    import cv2

    assert cv2.imread(str(out)).shape[1] == 3 * 448 + 12
    assert main(["view", str(tmp_path), "--out", str(out)]) == 2
    assert "not a dataset" in capsys.readouterr().err


# -- the LeRobot export -------------------------------------------------------------------------

LEROBOT_VENVS = Path(__file__).resolve().parents[1] / ".lerobot-venvs"


def video_frames(path: Path) -> int:
    import av

    with av.open(str(path)) as c:
        return sum(1 for _ in c.decode(video=0))


def check_layout(root: Path, version: str, samples: list[dict]) -> None:
    """The export against the format's specification (what each LeRobot version reads)."""
    import pyarrow.parquet as pq

    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == version and info["total_frames"] == len(samples)
    feats = info["features"]
    videos = [k for k, f in feats.items() if f["dtype"] == "video"]
    columns = sorted(k for k, f in feats.items() if f["dtype"] != "video")
    fps = info["fps"]
    if version == "v2.1":
        episodes = [json.loads(line) for line in (root / "meta" / "episodes.jsonl").read_text().splitlines()]
        stats = [json.loads(line) for line in (root / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
        assert len(stats) == len(episodes) == info["total_episodes"]
        for e, s in zip(episodes, stats):
            chunk = e["episode_index"] // info["chunks_size"]
            table = pq.read_table(root / info["data_path"].format(episode_chunk=chunk, episode_index=e["episode_index"]))
            assert sorted(table.column_names) == columns and table.num_rows == e["length"]
            np.testing.assert_allclose(table["timestamp"].to_numpy(), np.arange(e["length"]) / fps, atol=1e-4)
            for key in videos:
                path = root / info["video_path"].format(episode_chunk=chunk, video_key=key, episode_index=e["episode_index"])
                assert video_frames(path) == e["length"]
                assert np.array(s["stats"][key]["mean"]).shape == (3, 1, 1)
            assert set(s["stats"]) == set(feats)
        rows = [r for e in episodes for r in pq.read_table(root / info["data_path"].format(
            episode_chunk=e["episode_index"] // info["chunks_size"], episode_index=e["episode_index"])).to_pylist()]
    else:
        import pandas as pd

        episodes = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
        assert [e["episode_index"] for e in episodes] == list(range(info["total_episodes"]))
        table = pq.read_table(root / info["data_path"].format(chunk_index=0, file_index=0))
        assert sorted(table.column_names) == columns and table.num_rows == len(samples)
        for key in videos:
            assert video_frames(root / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)) == len(samples)
        start = 0
        for e in episodes:
            assert (e["dataset_from_index"], e["dataset_to_index"]) == (start, start + e["length"])
            assert e[f"videos/{videos[0]}/from_timestamp"] == pytest.approx(start / fps)
            start += e["length"]
        tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
        assert set(tasks.index) == {s["meta"]["instruction"] for s in samples}
        rows = table.to_pylist()
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert {"q01", "q99"} <= set(stats["action"]) and np.array(stats[videos[0]]["std"]).shape == (3, 1, 1)
    for row, s in zip(rows, samples):
        np.testing.assert_allclose(row["action"], s["actions"][0], atol=1e-6)
        np.testing.assert_allclose(row["action_chunk"], s["actions"].reshape(-1), atol=1e-6)
        assert row["source_frame"] == s["meta"]["frame"] and row["t_ns"] == s["meta"]["t_ns"]
    by_domain = json.loads((root / "meta" / "fvla.json").read_text())["stats_by_domain"]
    assert set(by_domain) == {"human", "robot"}


def test_the_lerobot_export_follows_both_layouts_and_loads_in_lerobot(built, tmp_path):
    import subprocess

    from fvla.dataset.lerobot import export_lerobot
    from fvla.train.openpi import OPENPI_IMAGES

    out = tmp_path / "lerobot"
    summary = export_lerobot(built["dataset"], out, "both")
    manifest = read_manifest(built["dataset"])
    samples = [decode_sample(k, f, s) for split in ("train", "val") for s in manifest["splits"][split]["shards"]
               for k, f in iter_tar_samples(built["dataset"] / s)]
    # Runs of consecutive frames become LeRobot episodes: at least one per source episode.
    assert summary["v2.1"]["episodes"] == summary["v3.0"]["episodes"] >= len(manifest["episodes"])
    for version in ("v2.1", "v3.0"):
        check_layout(out / version, version, samples)
    umask = os.umask(0)
    os.umask(umask)
    assert (out / "v2.1").stat().st_mode & 0o777 == 0o777 & ~umask  # a folder anyone may read, not mkdtemp's 0700
    picks = (0, len(samples) // 2, len(samples) - 1)
    from fvla.train.rays import fourier_features

    def feature_sums(sample):
        features = fourier_features(torch.from_numpy(sample["rays"]).double(), 4)
        return dict(zip(OPENPI_IMAGES, features.sum(dim=(1, 2)).tolist()))

    expected = {"horizon": H, "items": {str(i): {
        "ray_feature_sums": feature_sums(samples[i]),
        "views_present": dict(zip(OPENPI_IMAGES, samples[i]["token_valid"].any(axis=1).tolist())),
        "global_mean_rgb": samples[i]["images"][0].reshape(-1, 3).mean(0).tolist(),
        "action": samples[i]["actions"][0].tolist(), "rays_head": samples[i]["rays"].reshape(-1)[:6].tolist(),
        "task": samples[i]["meta"]["instruction"]} for i in picks}}
    (tmp_path / "expected.json").write_text(json.dumps(expected))
    # Both lerobot releases load at once (each import is one core's work for several seconds).
    loads = {version: subprocess.Popen([str(python), str(Path(__file__).parent / "lerobot" / "load_export.py"),
                                        str(out / version), str(tmp_path / "expected.json")],
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                       env={"HF_HOME": str(tmp_path / f"hf-{version}"), "PATH": "/usr/bin:/bin"})
             for version in ("v2.1", "v3.0")
             if (python := LEROBOT_VENVS / version / "bin" / "python").exists()}  # tests/lerobot/setup.sh makes them
    ran = []
    outputs = {}
    try:
        for version, load in loads.items():
            outputs[version] = load.communicate(timeout=300)
    finally:
        for load in loads.values():
            load.kill()  # a no-op for those that finished
    for version, load in loads.items():
        stdout, stderr = outputs[version]
        assert load.returncode == 0, stderr[-2000:]
        report = json.loads(stdout.strip().splitlines()[-1])
        assert report["frames"] == len(samples) and report["episodes"] == summary[version]["episodes"]
        assert report["chunk_shape"] == [H, 14]
        for check in report["checks"]:
            assert check["action_ok"] and check["rays_ok"] and check["task_ok"], check
            assert check["image_shape"] == [3, 224, 224] and check["image_mean_error"] < 3.0, check
            # the openpi route: pi0.5's image slots, masks, and γ(r) equal to the policy's own
            want = expected["items"][str(check["index"])]
            assert check["openpi_images"] == {k: [[224, 224, 3], "uint8"] for k in OPENPI_IMAGES}, check
            assert check["openpi_image_mask"] == want["views_present"] and check["openpi_prompt_ok"], check
            assert check["openpi_global_mean_error"] < 3.0 and check["openpi_ray_features_shape"] == [[256, 27]] * 3
            for slot in OPENPI_IMAGES:
                assert abs(check["openpi_ray_features_sum"][slot] - want["ray_feature_sums"][slot]) < 1e-2, (slot, check)
        assert report["openpi_chunk_ok"]
        ran.append(report["lerobot"])
    if not ran:
        pytest.skip("layouts checked against the specification; run tests/lerobot/setup.sh to load them in lerobot")


# -- executors: a local pool and Ray give the same bytes; an interrupted run resumes ------------

def test_ray_gives_the_same_bytes_as_the_local_run(built, tmp_path):
    """Tracks and samples made by Ray tasks (a local Ray instance, in a fresh Python: see
    ray_stages.py) equal the fixture's, which the pipeline made in this process (tracking) and in
    a local process pool (samples)."""
    pytest.importorskip("ray")
    import subprocess
    import sys
    from dataclasses import asdict

    work = tmp_path / "work"
    shutil.copytree(built["work"], work, ignore=shutil.ignore_patterns("dataset", "samples.*", "smooth.json"))
    for name in ("detect.json", "track.csv", "tags.csv"):
        (work / "one/handheld/ep000" / name).unlink()
    configs = built["configs"]
    spec = {"camera": str(built["inputs"].camera), "grippers": [str(p) for p in built["inputs"].grippers],
            "detect": asdict(configs[0]), "smooth": asdict(configs[1]), "render": asdict(configs[3]),
            "dataset": {**asdict(configs[4]), "workers": 1}}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    done = subprocess.run([sys.executable, str(Path(__file__).parent / "ray_stages.py"), str(work), str(tmp_path / "spec.json")],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    runs = json.loads(done.stdout.strip().splitlines()[-1])
    assert runs["detect"] == {"done": 1, "unchanged": 1, "failed": 0, "rendered": None, "executor": "ray"}
    assert runs["smooth"]["done"] == 2 and runs["build"]["rendered"] == 2 and runs["build"]["failed"] == 0
    killed = runs["killed"]  # a task whose worker is killed once is rerun; one that always dies fails alone
    assert killed["once"] == "once" and killed["never"] == "never"
    assert killed["runs"] == {"once": 2, "never": 1, "always": 2}
    assert killed["always"].startswith("its Ray worker died 2 times")
    for name in ("one/handheld/ep000/tags.csv", "one/handheld/ep000/track.csv", "two/handheld/ep000/track.csv",
                 "one/handheld/ep000/samples.tar", "two/handheld/ep000/samples.tar"):
        assert (work / name).read_bytes() == (built["work"] / name).read_bytes(), name


def test_an_interrupted_stage_leaves_no_partial_output_and_resumes_where_it_stopped(built, tmp_path, monkeypatch):
    from fvla.tracking import smooth as smooth_module
    from fvla.tracking.smooth import smooth

    work = tmp_path / "work"
    shutil.copytree(built["work"], work, ignore=shutil.ignore_patterns("dataset", "samples.*", "smooth.json", "track.csv"))
    camera, grippers = built["camera"], [load_gripper(p) for p in built["inputs"].grippers]
    real_job = smooth_module.smooth_job

    def interrupted(work, record, *args):  # the run is killed when it reaches the second episode
        if record.episode == "two/handheld/ep000":
            raise KeyboardInterrupt
        return real_job(work, record, *args)

    monkeypatch.setattr(smooth_module, "smooth_job", interrupted)
    with pytest.raises(KeyboardInterrupt):
        smooth(work, camera, grippers, built["configs"][1], "*/handheld/*")
    assert (work / "one/handheld/ep000/smooth.json").exists() and (work / "one/handheld/ep000/track.csv").exists()
    assert not (work / "two/handheld/ep000/smooth.json").exists()
    assert not list(work.rglob("*.tmp")) and not list(work.rglob(".*.part"))
    monkeypatch.undo()
    again = smooth(work, camera, grippers, built["configs"][1], "*/handheld/*")
    assert again["unchanged"] == 1 and again["done"] == 1  # the finished episode is not redone
    assert (work / "two/handheld/ep000/track.csv").read_bytes() == (built["work"] / "two/handheld/ep000/track.csv").read_bytes()
