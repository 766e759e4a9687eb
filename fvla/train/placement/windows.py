"""The diagnostic's windows: for every ``window_stride``-th sample of a dataset, its candidate
directions and each candidate's view rendered again from the recorded fisheye frame.

Candidates (at most K): the tool points of every present arm slot now, at the chunk's future
steps and ``past_frames`` ago, and the episode's instruction-referenced objects
(``<stem>.objects.csv``), each snapped to the anchor bank (labels of points that snap to one
anchor are merged); then random anchors, at least ``MIN_RANDOM``, up to K. Future points are used
here only: this is a retrospective study, online focal tracking sees the present alone. Beside
the candidates, the exact (unsnapped) view of each slot's current tool point, for the
exact-versus-snapped contrast.

``DIAG/windows-<split>.tar``, one member set per window: ``v00.jpg`` (the global view),
``v01.jpg`` ... (candidates, then exact views), ``rays.npy`` (V, T, 3), ``valid.npy`` (V, T), the
sample's state, actions and masks (raw, as in the shards), and ``json``: the sample's metadata, per
view its label (kind ``global`` | ``candidate`` | ``exact``, anchor, the sources it stands for),
per slot the current tool point's direction, and the chunk's displacement per slot (mm).
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path
from typing import Callable

import numpy as np

from fvla.calibrate.camera import FisheyeCamera
from fvla.collect.ingest import load_record, open_episode, raw_folder
from fvla.collect.raw import objects_csv, read_objects_csv
from fvla.dataset.actions import ACTION_PER_SLOT, chunk_poses, state_pose
from fvla.dataset.manifest import read_manifest
from fvla.dataset.shards import TarWriter, decode_image, encode_image, iter_tar_samples, load_npy, npy_bytes
from fvla.errors import FvlaError
from fvla.files import write_text_atomic
from fvla.render.config import RenderConfig
from fvla.render.renderer import Renderer
from fvla.render.views import VirtualView
from fvla.train.placement.anchors import anchor_bank, snap
from fvla.train.placement.config import DiagnoseConfig

MIN_RANDOM = 3  # random candidates every window keeps (the one- and three-crop random baselines)
WINDOWS_INDEX = "windows.json"


def window_candidates(points: list[tuple[str, np.ndarray]], anchors: np.ndarray, k: int,
                      rng: np.random.Generator) -> list[tuple[int, list[str]]]:
    """(anchor, labels) of a window's candidates: the labelled points snapped and merged in order,
    at most ``k − MIN_RANDOM`` of them, then distinct random anchors up to ``k``."""
    chosen: dict[int, list[str]] = {}
    for label, point in points:
        a = int(snap(point, anchors)[0])
        if a in chosen:
            chosen[a].append(label)
        elif len(chosen) < k - MIN_RANDOM:
            chosen[a] = [label]
    free = np.array([a for a in range(len(anchors)) if a not in chosen])
    for a in rng.permutation(free)[: k - len(chosen)]:
        chosen[int(a)] = ["random"]
    return list(chosen.items())


def window_points(sample: dict, past: dict[int, np.ndarray], config: DiagnoseConfig, mode: str,
                  objects: list) -> tuple[list[tuple[str, np.ndarray]], dict[str, np.ndarray], dict[str, float]]:
    """The labelled points of a window, each present slot's current tool point, and how far each
    slot's chunk moves its tool point (mm)."""
    meta = sample["meta"]
    current, moved, futures, pasts = {}, {}, [], []
    for s, name in enumerate(meta["slots"]):
        if name is None:
            continue
        T0 = state_pose(sample["state"], s)
        current[name] = T0[:3, 3]
        real = sample["action_mask"][:, s * ACTION_PER_SLOT]
        steps = int(real.sum())
        poses = chunk_poses(T0, sample["actions"][:steps, s * ACTION_PER_SLOT:(s + 1) * ACTION_PER_SLOT].astype(np.float64),
                            mode) if steps else np.zeros((0, 4, 4))
        moved[name] = float(np.linalg.norm(poses[-1, :3, 3] - T0[:3, 3]) * 1000) if steps else 0.0
        futures += [(f"ee_future{k}:{name}", poses[k - 1, :3, 3]) for k in config.future_steps if k <= steps]
        earlier = past.get(meta["frame"] - config.past_frames)
        if earlier is not None and earlier[s] is not None:
            pasts.append((f"ee_past:{name}", earlier[s]))
    points = ([(f"ee_current:{n}", p) for n, p in current.items()] + [(f"object:{o.name}", o.p_cam) for o in objects]
              + futures + pasts)
    return points, current, moved


def window_seed(episode: str, frame: int, seed: int) -> int:
    return zlib.crc32(f"{episode}/{frame}/{seed}".encode())


def build_windows(dataset: str | Path, work: str | Path, camera: FisheyeCamera, out: str | Path,
                  config: DiagnoseConfig = DiagnoseConfig(), log: Callable[[str], None] = lambda m: None,
                  key: str = "") -> dict:
    """Write ``out/windows-train.tar`` and ``windows-val.tar``; returns the windows per split."""
    dataset, work, out = Path(dataset), Path(work), Path(out)
    manifest = read_manifest(dataset)
    render_config = RenderConfig(**manifest["render_config"])
    renderer = Renderer(camera, render_config)
    size = render_config.view_size_px
    anchors = anchor_bank(camera, config.anchors, config.anchor_margin_deg)
    mode = manifest["layout"]["action_mode"]
    counts = {}
    for split in ("train", "val"):
        n = 0
        with TarWriter(out / f"windows-{split}.tar") as tar:
            for episode, samples in _episodes(dataset, manifest, split):
                record = load_record(work, episode)
                found = objects_csv(raw_folder(work) / record.source)
                objects = read_objects_csv(found) if found.exists() else []
                past: dict[int, list] = {}
                with open_episode(work, episode, "rgb") as reader:
                    for k, sample in enumerate(samples):
                        frame = sample["meta"]["frame"]
                        past[frame] = [state_pose(sample["state"], s)[:3, 3] if name is not None else None
                                       for s, name in enumerate(sample["meta"]["slots"])]
                        if k % config.window_stride:
                            continue
                        image = reader.read(frame).image
                        rng = np.random.default_rng(window_seed(episode, frame, config.study_seed))
                        points, current, moved = window_points(sample, past, config, mode, objects)
                        candidates = window_candidates(points, anchors, config.max_candidates, rng)
                        views = [VirtualView.from_fov(anchors[a], config.crop_fov_deg, size, size) for a, _ in candidates]
                        views += [VirtualView.from_fov(p, config.crop_fov_deg, size, size) for p in current.values()]
                        labels = ([{"kind": "global"}] + [{"kind": "candidate", "anchor": a, "sources": src}
                                                          for a, src in candidates]
                                  + [{"kind": "exact", "slot": name} for name in current])
                        obs = renderer.observe(image, views)
                        images = [obs.global_image, *obs.local_images]
                        files = {f"v{j:02d}.jpg": encode_image(img, "jpg", 95) for j, img in enumerate(images)}
                        files["rays.npy"] = npy_bytes(obs.token_rays_cam.astype(np.float32))
                        files["valid.npy"] = npy_bytes(obs.token_valid)
                        for name in ("state", "state_mask", "actions", "action_mask"):
                            files[f"{name}.npy"] = npy_bytes(sample[name])
                        meta = {**sample["meta"], "labels": labels, "moved_mm": moved,
                                "ee_dirs": {s: list(p / np.linalg.norm(p)) for s, p in current.items()},
                                "anchor_dirs": [list(anchors[a]) for a, _ in candidates]}
                        files["json"] = json.dumps(meta, sort_keys=True).encode()
                        tar.add_sample(f"{episode.replace('.', '_')}/{frame:06d}", files)
                        n += 1
        counts[split] = n
        log(f"{split}: {n} windows")
    if not counts["val"]:
        raise FvlaError(f"{dataset}: no validation windows; build the dataset with val_fraction > 0")
    write_text_atomic(out / WINDOWS_INDEX, json.dumps({"windows": counts, "config": config.__dict__,
                                                        "dataset": str(dataset), "key": key}, indent=1) + "\n")
    return counts


def _episodes(dataset: Path, manifest: dict, split: str):
    """(episode, its samples in frame order) of a split, one episode at a time: each sample's
    metadata and numbers only, since the windows render their views again from the raw frames."""
    current, samples = None, []
    for shard in manifest["splits"][split]["shards"]:
        for key, files in iter_tar_samples(dataset / shard):
            try:
                sample = {"meta": json.loads(files["json"]),
                          **{name: load_npy(files[f"{name}.npy"]) for name in ("state", "state_mask", "actions", "action_mask")}}
            except (KeyError, ValueError) as exc:
                raise FvlaError(f"{dataset / shard}: sample {key} is incomplete or unreadable ({exc}); rebuild the "
                                "dataset with fvla-dataset build") from None
            episode = sample["meta"]["episode"]
            if episode != current and samples:
                yield current, samples
                samples = []
            current = episode
            samples.append(sample)
    if samples:
        yield current, samples


def read_windows(path: str | Path):
    """The windows of one tar: their images, arrays and metadata, in order."""
    path = Path(path)
    for key, files in iter_tar_samples(path):
        meta = json.loads(files["json"])
        yield {"key": key, "meta": meta,
               "images": [decode_image(files[f"v{j:02d}.jpg"]) for j in range(len(meta["labels"]))],
               **{name: load_npy(files[f"{name}.npy"]) for name in
                  ("rays", "valid", "state", "state_mask", "actions", "action_mask")}}
