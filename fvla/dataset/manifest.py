"""A dataset folder: shards per split and ``manifest.json``, the file a loader trusts.

The manifest holds the schema version, the settings and calibration hashes the samples were made
with, every shard (split, samples, bytes, sha256, episodes), the episodes (domain, instruction,
split, counts by reason) and the per-domain normalisation statistics. It is written last; shards
it does not list are removed after it, so a folder never mixes two builds.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from fvla.calibrate.arms import ArmMount
from fvla.calibrate.camera import FisheyeCamera
from fvla.collect.ingest import episode_dir, sha256_file
from fvla.dataset.actions import ACTION_NAMES, STATE_NAMES
from fvla.dataset.config import RUN_SETTINGS, DatasetConfig
from fvla.dataset.samples import REASONS, SAMPLES_FILE
from fvla.dataset.shards import IMAGE_KEYS, TarWriter, iter_tar_samples, load_npy
from fvla.dataset.stats import domain_stats
from fvla.errors import FvlaError
from fvla.files import read_json, write_text_atomic
from fvla.render.config import RenderConfig

SCHEMA = "fvla-dataset/1"
MANIFEST = "manifest.json"
SPLITS = ("train", "val")


def json_digest(obj) -> str:
    """The sha256 of an object's JSON with sorted keys: the fingerprints and hashes of the stage."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def arms_record(mounts: dict[str, ArmMount]) -> dict:
    return {a: [m.T_cam_base.round(9).tolist(), m.T_ee_gripper.round(9).tolist()] for a, m in sorted(mounts.items())}


def calibration_hashes(camera: FisheyeCamera, grippers: list | None, mounts: dict[str, ArmMount] | None) -> dict:
    """What the manifest records of the calibrations the samples were made with."""
    return {"camera": json_digest(camera.to_dict()),
            "grippers": {g.name: json_digest(g.to_dict()) for g in grippers or []},
            "arms": None if mounts is None else json_digest(arms_record(mounts))}


def split_of(episode: str, config: DatasetConfig) -> str:
    """Deterministic and independent of which other episodes exist: a hash of the id."""
    h = int(hashlib.sha256(f"{config.split_salt}:{episode}".encode()).hexdigest()[:12], 16) / 16**12
    return "val" if h < config.val_fraction else "train"


def assemble_shards(work: Path, out: Path, summaries: dict[str, dict], config: DatasetConfig,
                    render_config: RenderConfig, camera: FisheyeCamera, calibration: dict) -> dict:
    """Cut the episodes' samples into shards per split; write the manifest; return it."""
    out.mkdir(parents=True, exist_ok=True)
    target = int(config.shard_target_mb * 1e6)
    shards: list[dict] = []
    numbers: dict[str, dict[str, list]] = {}
    episodes = {}
    for split in SPLITS:
        members = [e for e in sorted(summaries) if split_of(e, config) == split]
        writer, listed = None, []

        def close() -> None:
            nonlocal writer
            if writer is not None:
                writer.close()
                shards[-1].update(samples=writer.samples, bytes=writer.path.stat().st_size,
                                  sha256=sha256_file(writer.path), episodes=sorted(set(listed)))
                writer = None

        for episode in members:
            for key, files in iter_tar_samples(episode_dir(work, episode) / SAMPLES_FILE):
                if writer is None:
                    name = f"{split}-{sum(s['split'] == split for s in shards):06d}.tar"
                    shards.append({"name": name, "split": split})
                    writer, listed = TarWriter(out / name), []
                writer.add_sample(key, files)
                listed.append(episode)
                domain = summaries[episode]["domain"]
                bucket = numbers.setdefault(domain, {k: [] for k in ("state", "state_mask", "actions", "action_mask")})
                for k in bucket:
                    bucket[k].append(load_npy(files[f"{k}.npy"]))
                if writer.bytes_written >= target:
                    close()
            s = summaries[episode]
            episodes[episode] = {"split": split, "domain": s["domain"], "instruction": s["instruction"],
                                 "frames": s["frames"], "samples": s["samples"], "slots": s["slots"],
                                 "source": s["source"], "reasons": s["reasons"]}
        close()
    stats = {d: domain_stats(*(np.array(b[k]) for k in ("state", "state_mask", "actions", "action_mask")))
             for d, b in sorted(numbers.items())}
    settings = {k: v for k, v in asdict(config).items() if k not in RUN_SETTINGS}
    manifest = {
        "schema": SCHEMA,
        "dataset_config": settings, "render_config": asdict(render_config),
        "config_sha256": json_digest([settings, asdict(render_config)]),
        "calibration": calibration, "camera": camera.to_dict(),
        "layout": {"images": list(IMAGE_KEYS), "image_format": config.image_format,
                   "view_size_px": render_config.view_size_px, "tokens_per_view": (render_config.view_size_px // render_config.patch_px) ** 2,
                   "slots": list(config.slots), "horizon": config.horizon, "action_rate_hz": config.action_rate_hz,
                   "action_mode": config.action_mode,
                   "state_names": [f"{slot}.{n}" for slot in config.slots for n in STATE_NAMES],
                   "action_names": [f"{slot}.{n}" for slot in config.slots for n in ACTION_NAMES],
                   "views": "per local view: direction x y z (camera frame), focal px, size px"},
        "splits": {split: {"samples": sum(s["samples"] for s in shards if s["split"] == split),
                           "episodes": sorted(e for e, v in episodes.items() if v["split"] == split),
                           "shards": [s["name"] for s in shards if s["split"] == split]} for split in SPLITS},
        "shards": shards, "episodes": episodes,
        "reasons": {r: sum(e["reasons"].get(r, 0) for e in episodes.values()) for r in REASONS},
        "stats": stats,
    }
    write_text_atomic(out / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    keep = {s["name"] for s in shards}
    for stale in out.glob("*.tar"):
        if stale.name not in keep:
            stale.unlink()
    return manifest


def read_manifest(folder: str | Path) -> dict:
    folder = Path(folder)
    path = folder / MANIFEST
    manifest = read_json(path, f"{folder}: not a dataset (no {MANIFEST}); build one with fvla-dataset build")
    if manifest.get("schema") != SCHEMA:
        raise FvlaError(f"{path}: schema {manifest.get('schema')!r}, this version reads {SCHEMA!r}; "
                        "rebuild the dataset with this version")
    return manifest


def check_calibration(manifest: dict, camera: FisheyeCamera | None = None, source: str = "the dataset") -> None:
    """A camera used with the dataset (to re-render its frames, or to deploy) must be the one it
    was built with."""
    if camera is None:
        return
    digest = json_digest(camera.to_dict())
    if digest != manifest["calibration"]["camera"]:
        raise FvlaError(f"{source} was built with another camera.json (hash {manifest['calibration']['camera'][:12]}, "
                        f"given {digest[:12]}); use the camera it was built with or rebuild it")


def check_shards(folder: str | Path, manifest: dict, verify_hash: bool = False) -> None:
    """Every listed shard exists with its size (and, if asked, its hash)."""
    folder = Path(folder)
    for shard in manifest["shards"]:
        path = folder / shard["name"]
        if not path.exists():
            raise FvlaError(f"{path}: missing shard; rebuild the dataset with fvla-dataset build")
        size = path.stat().st_size
        if size != shard["bytes"]:
            raise FvlaError(f"{path}: {size} bytes, the manifest says {shard['bytes']} (truncated or "
                            "replaced); rebuild the dataset with fvla-dataset build")
        if verify_hash and sha256_file(path) != shard["sha256"]:
            raise FvlaError(f"{path}: content differs from the manifest's hash; rebuild the dataset")
