"""``fvla-train pretrain|finetune``: a policy trained on shards, resumable exactly.

AdamW with linear warm-up and cosine decay, gradient clipping, EMA weights (the ones evaluated and
deployed), bf16 autocast on a GPU. The run folder holds ``run.json`` (the settings, the shards and
their manifest's hash, what it was initialised from), ``checkpoint.pt`` (every
``checkpoint_every`` steps and at the end: model, EMA, optimiser, schedule, step, the data
position and the noise generator, so that a resumed run takes the same steps the uninterrupted
one would have), ``metrics.jsonl`` (one line per ``log_every`` steps: step, loss, lr, samples/s),
the same as plots in ``metrics.rrd`` (open it with ``rerun``) and ``policy.pt`` (the EMA weights
and the model settings, for ``eval`` and deployment).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from torch.utils.data import IterableDataset

from fvla.dataset.config import LoaderConfig
from fvla.dataset.loader import ShardDataset, make_loader
from fvla.dataset.manifest import read_manifest
from fvla.errors import FvlaError
from fvla.files import write_bytes_atomic, write_text_atomic
from fvla.train.config import ModelConfig, TrainConfig
from fvla.train.policy import FisheyeVLA

CHECKPOINT, POLICY, RUN, METRICS, PLOTS = "checkpoint.pt", "policy.pt", "run.json", "metrics.jsonl", "metrics.rrd"


def check_layout(manifest: dict, config: ModelConfig, shards: Path) -> None:
    layout = manifest["layout"]
    have = (layout["horizon"], len(layout["action_names"]), len(layout["state_names"]), layout["view_size_px"])
    want = (config.horizon, config.action_dim, config.state_dim, config.image_px)
    if have != want:
        raise FvlaError(f"{shards}: chunks of {have[0]}x{have[1]}, state {have[2]}, views {have[3]} px; the "
                        f"policy expects {want[0]}x{want[1]}, {want[2]}, {want[3]} px: set horizon, action_dim, "
                        "state_dim, image_px to match or rebuild the shards")


def schedule(config: TrainConfig) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if step < config.warmup_steps:
            return (step + 1) / config.warmup_steps
        progress = (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps)
        return config.lr_min_ratio + (1 - config.lr_min_ratio) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return factor


def _save(path: Path, obj: dict) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    write_bytes_atomic(path, buf.getvalue())


def write_plots(run: Path) -> Path:
    """``metrics.rrd`` from ``metrics.jsonl`` (the file of record; a resumed run appends to it)."""
    import rerun as rr

    path = run / PLOTS
    tmp = path.with_name(f".{path.name}.part")
    rec = rr.RecordingStream("fvla-train", recording_id=f"fvla-train/{run.name}")
    rec.save(tmp)
    for line in (run / METRICS).read_text().splitlines():
        row = json.loads(line)
        rec.set_time("step", sequence=row["step"])
        for key in ("loss", "lr", "samples_per_s"):
            rec.log(f"train/{key}", rr.Scalars(float(row[key])))
    rec.flush()
    rec.disconnect()
    tmp.replace(path)
    return path


def load_policy(run: str | Path) -> FisheyeVLA:
    """A run's EMA policy (``policy.pt``, or the EMA of its last checkpoint)."""
    run = Path(run)
    for name in (POLICY, CHECKPOINT):
        if (run / name).exists():
            saved = torch.load(run / name, map_location="cpu", weights_only=True)
            model = FisheyeVLA(ModelConfig(**saved["model_config"]))
            model.load_state_dict(saved["ema"])
            return model.eval()
    raise FvlaError(f"{run}: no {POLICY} or {CHECKPOINT}; train one with fvla-train pretrain first")


def train(shards: str | Path, out: str | Path, model_config: ModelConfig = ModelConfig(),
          config: TrainConfig = TrainConfig(), init: str | Path | None = None,
          log: Callable[[str], None] = lambda m: None, data: IterableDataset | None = None) -> dict:
    """Train (or resume) the run in ``out`` on the shards' train split; returns a summary.

    ``data`` replaces the shards' loader with another dataset of the same batches drawn from
    those shards (it needs ``__len__`` and ``set_epoch``: the placement diagnostic's windows)."""
    shards, out = Path(shards), Path(out)
    manifest = read_manifest(shards)
    check_layout(manifest, model_config, shards)
    digest = hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    bf16 = config.precision == "bf16" or (config.precision == "auto" and device.type == "cuda")

    torch.manual_seed(config.seed)
    model = FisheyeVLA(model_config).to(device)
    if init is not None:
        start = load_policy(init)
        if start.config != model_config:
            raise FvlaError(f"{init}: its policy has other settings than this run's; fine-tune with the same model settings")
        model.load_state_dict(start.state_dict())
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, schedule(config))
    ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay), use_buffers=True)
    generator = torch.Generator().manual_seed(config.seed)
    step, epoch, consumed = 0, 0, 0

    run_file = {"model_config": asdict(model_config), "train_config": asdict(config), "shards": str(shards),
                "manifest_sha256": digest, "init": str(init) if init else None}
    if (out / CHECKPOINT).exists():
        saved = torch.load(out / CHECKPOINT, map_location="cpu", weights_only=True)
        if saved["model_config"] != asdict(model_config) or saved["manifest_sha256"] != digest:
            raise FvlaError(f"{out}: holds a run with other model settings or other shards; use a new --out")
        model.load_state_dict(saved["model"])
        ema.load_state_dict(saved["ema_module"])
        optimiser.load_state_dict(saved["optimiser"])
        scheduler.load_state_dict(saved["scheduler"])
        generator.set_state(saved["generator"])
        step, epoch, consumed = saved["step"], saved["epoch"], saved["consumed"]
        # The schedule is this run's: a run resumed with more steps continues its cosine over them.
        for group, base in zip(optimiser.param_groups, scheduler.base_lrs):
            group["lr"] = base * schedule(config)(step)
        log(f"resumed at step {step}")
    write_text_atomic(out / RUN, json.dumps(run_file, indent=1) + "\n")

    def checkpoint() -> None:
        _save(out / CHECKPOINT, {"model": model.state_dict(), "ema_module": ema.state_dict(),
                                 "ema": ema.module.state_dict(), "optimiser": optimiser.state_dict(),
                                 "scheduler": scheduler.state_dict(), "generator": generator.get_state(),
                                 "step": step, "epoch": epoch, "consumed": consumed,
                                 "model_config": asdict(model_config), "manifest_sha256": digest})

    if data is None:
        data = ShardDataset(shards, "train", LoaderConfig(shuffle_buffer=config.shuffle_buffer, seed=config.seed))
    if len(data) < config.batch_size:
        raise FvlaError(f"{shards}: {len(data)} training samples, fewer than one batch of {config.batch_size}")
    losses: list[float] = []
    window_start, window_samples = time.perf_counter(), 0
    with open(out / METRICS, "a") as metrics:
        while step < config.steps:
            data.set_epoch(epoch)
            loader = make_loader(data, config.batch_size, config.workers, drop_last=True)
            for k, batch in enumerate(loader):
                if k < consumed:  # resuming inside an epoch: the same batches, skipped
                    continue
                model.train()
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                    loss = model.loss(batch, generator)
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                optimiser.step()
                scheduler.step()
                ema.update_parameters(model)
                step, consumed = step + 1, k + 1
                losses.append(float(loss.detach()))
                window_samples += len(batch["frame"])
                if step % config.log_every == 0 or step == config.steps:
                    rate = window_samples / (time.perf_counter() - window_start)
                    line = {"step": step, "epoch": epoch, "loss": round(sum(losses[-config.log_every:]) /
                            len(losses[-config.log_every:]), 6), "lr": scheduler.get_last_lr()[0],
                            "samples_per_s": round(rate, 1)}
                    metrics.write(json.dumps(line) + "\n")
                    metrics.flush()
                    log(f"step {step}/{config.steps}: loss {line['loss']:.4f}, {rate:.0f} samples/s")
                    window_start, window_samples = time.perf_counter(), 0
                if step % config.checkpoint_every == 0 or step == config.steps:
                    checkpoint()
                if step >= config.steps:
                    break
            else:
                epoch, consumed = epoch + 1, 0
    _save(out / POLICY, {"ema": ema.module.state_dict(), "model_config": asdict(model_config)})
    write_plots(out)
    return {"out": str(out), "steps": step, "losses": losses, "final_loss": losses[-1] if losses else None}
