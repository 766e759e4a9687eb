"""The open/closed classifier of one gripper (``G.state``): a few small CNNs on jaw views (an
ensemble, their logits averaged), the views' settings they were trained with, and the gripper
they belong to.

``G.state`` is a torch file holding only tensors and plain values (it loads with
``weights_only=True``): the format and version, the gripper's name, tag ids and jaw, the
boxes (body, occluders) its views were masked with, the
:class:`~fvla.tracking.jaw.JawViewConfig`, the networks' count and weights, the training summary and the
directions the clip's labelled frames were seen from (:mod:`fvla.tracking.coverage`) and the
share of the open fingers' place showing the scene above which a frame is not open
(:mod:`fvla.tracking.background`); models saved before those two were kept load without them.
"""

from __future__ import annotations

import io
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from fvla.calibrate.gripper import Gripper
from fvla.errors import FvlaError
from fvla.files import write_bytes_atomic
from fvla.tracking.config import StateConfig
from fvla.tracking.coverage import ClipViews
from fvla.tracking.jaw import JawViewConfig

FORMAT = "fvla-state"
VERSION = 7  # 2: jaw views masked to the pixels that can show the fingers; 3: the fingers' places as channels;
# 4: features pooled inside those places; 5: the scene threshold over the open place's pixels clear of the gripper;
# 6: an ensemble of networks; 7: the occupied threshold


class JawNet(nn.Module):
    """P(open) from one jaw view: its grey image, then the geometric channels (where the closed
    and the open fingers would show). Three conv blocks give features on a 12x12 grid; the head
    sees them pooled (mean and max, and the area) inside each geometric region and outside them
    all, never where those regions fall in the view. So it learns what fills the place the open
    fingers would take, and the closed ones', which the pose sets, not a layout of the viewpoints
    the labelled clip happened to have (pooling the grid itself, the network's errors on the
    bench swung with the training seed). Without geometric channels (the plain crops) the one
    region is the whole view. The grey image is standardised first, so exposure and gain do not
    matter."""

    def __init__(self, width: int = 16, channels: int = 1) -> None:
        super().__init__()
        w = width

        def conv(c_in: int, c_out: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.BatchNorm2d(c_out), nn.ReLU())

        self.pool = 2 * 2  # the two max-pools: the features' grid is the view's size over this
        self.features = nn.Sequential(conv(channels, w), nn.MaxPool2d(2), conv(w, 2 * w), nn.MaxPool2d(2),
                                      conv(2 * w, 2 * w))
        regions = channels  # one per geometric channel, and the rest
        self.head = nn.Sequential(nn.Linear(regions * (2 * 2 * w + 1), 32), nn.ReLU(), nn.Dropout(0.2),
                                  nn.Linear(32, 1))

    def forward(self, views: torch.Tensor) -> torch.Tensor:
        """(N, C, S, S) views in [0, 1] to (N,) logits of P(open)."""
        grey = views[:, :1]
        mean = grey.mean(dim=(2, 3), keepdim=True)
        std = grey.std(dim=(2, 3), keepdim=True).clamp_min(0.02)
        places = views[:, 1:]
        f = self.features(torch.cat(((grey - mean) / std, places), dim=1))  # (N, F, G, G), >= 0
        if places.shape[1]:
            shares = nn.functional.avg_pool2d(places, self.pool)  # each cell's share of each place
            regions = [*shares.split(1, dim=1), 1.0 - shares.amax(dim=1, keepdim=True)]
        else:
            regions = [torch.ones_like(f[:, :1])]
        pooled = []
        for r in regions:
            area = r.sum(dim=(2, 3))
            pooled += [(f * r).sum(dim=(2, 3)) / area.clamp_min(1.0),
                       # the max over the cells wholly inside the region (0 for an empty one)
                       (f * r - (1.0 - r) * 1e3).amax(dim=(2, 3)).clamp_min(0.0) * (area > 0),
                       area / r[0].numel()]
        return self.head(torch.cat(pooled, dim=1))[:, 0]


class JawEnsemble(nn.Module):
    """Several :class:`JawNet` trained from different seeds, their logits averaged. On frames seen
    from sides the labelled clip did not show, one network's errors depend on its seed (on one
    bench session 9, 57 and 9 frame errors for seeds 0-2); the average makes no such draw."""

    def __init__(self, members: list[JawNet]) -> None:
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one network")
        self.members = nn.ModuleList(members)

    def forward(self, views: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(views) for m in self.members]).mean(dim=0)


@dataclass(frozen=True, eq=False)
class StateModel:
    """A trained classifier and what it was trained for."""

    gripper: str
    tag_ids: tuple[int, ...]
    jaw: dict
    view: JawViewConfig
    net: JawEnsemble = field(repr=False)
    summary: dict = field(default_factory=dict)
    # The body's and the occluders' boxes the views were masked with, [[lo, hi], ...] in metres
    # (None: not recorded, and not checked against the gripper's).
    blocking_m: list | None = None
    clip_views: ClipViews | None = None  # the clip's labelled views (None: not known, no frame counts as outside)
    # A classified frame whose open fingers' place shows the scene behind the grippers on more than
    # this share is not open (tracking/background.py; None: the clip had no background, or too few open frames)
    scene_threshold: float | None = None
    # ... and one whose share is under this is not closed: something stands in the open fingers' place
    # (None: no background, too few closed frames judged, or the clip's closed frames showed too little scene)
    occupied_threshold: float | None = None

    @classmethod
    def for_gripper(cls, gripper: Gripper, view: JawViewConfig, net: JawEnsemble, summary: dict,
                    clip_views: ClipViews | None = None, scene_threshold: float | None = None,
                    occupied_threshold: float | None = None) -> StateModel:
        return cls(gripper.name, tuple(gripper.tag_ids), asdict(gripper.jaw), view, net, summary, _blocking_m(gripper),
                   clip_views, scene_threshold, occupied_threshold)

    def check_gripper(self, gripper: Gripper, source: str = "the state model") -> None:
        """A clear error unless this model was trained for ``gripper``."""
        if gripper.name != self.gripper or tuple(gripper.tag_ids) != self.tag_ids:
            raise FvlaError(f"{source} was trained for gripper {self.gripper!r} (tags {list(self.tag_ids)}), "
                            f"not for {gripper.name!r} (tags {list(gripper.tag_ids)}); give each gripper its "
                            "own model (fvla-calibrate state ... --gripper that gripper's json)")
        if asdict(gripper.jaw) != self.jaw:
            raise FvlaError(f"{source}: gripper {gripper.name!r}'s jaw in its gripper.json ({asdict(gripper.jaw)}) "
                            f"differs from the one the model was trained with ({self.jaw}); recalibrate the state model")
        blocking = _blocking_m(gripper)
        if self.blocking_m is not None and (len(blocking) != len(self.blocking_m)
                                            or not np.allclose(blocking, self.blocking_m, rtol=0.0, atol=1e-9)):
            raise FvlaError(f"{source}: gripper {gripper.name!r}'s body or occluders in its gripper.json differ from "
                            "those the model was trained with, and the jaw views are masked by them; recalibrate the "
                            "state model")

    def predict(self, views: np.ndarray, batch: int = 256) -> np.ndarray:
        """P(open) of each of the (N, C, S, S) views."""
        self.net.eval()
        out = []
        with torch.inference_mode():
            for k in range(0, len(views), batch):
                out.append(torch.sigmoid(self.net(torch.from_numpy(np.ascontiguousarray(views[k:k + batch])))))
        return torch.cat(out).numpy().astype(np.float64) if out else np.zeros(0)

    def save(self, path: str | Path) -> None:
        buf = io.BytesIO()
        torch.save({"format": FORMAT, "version": VERSION, "gripper": self.gripper, "tag_ids": list(self.tag_ids),
                    "jaw": self.jaw, "view": asdict(self.view), "members": len(self.net.members),
                    "weights": self.net.state_dict(),
                    "summary": self.summary, "blocking_m": self.blocking_m,
                    "clip_views": self.clip_views.to_dict() if self.clip_views is not None else None,
                    "scene_threshold": self.scene_threshold, "occupied_threshold": self.occupied_threshold}, buf)
        write_bytes_atomic(path, buf.getvalue())


def load_state_model(path: str | Path) -> StateModel:
    path = Path(path)
    if not path.is_file():
        raise FvlaError(f"{path}: no such state model; make one with fvla-calibrate state")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a file that is not its own
        raise FvlaError(f"{path}: not a state model ({type(exc).__name__}); make one with fvla-calibrate state") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise FvlaError(f"{path}: not a state model; make one with fvla-calibrate state")
    if data.get("version") != VERSION:
        raise FvlaError(f"{path}: state model version {data.get('version')} is not {VERSION}; recalibrate it")
    try:
        view = JawViewConfig(**data["view"])
        net = JawEnsemble([JawNet(channels=view.channels) for _ in range(int(data["members"]))])
        net.load_state_dict(data["weights"])
        clip_views = None if data["clip_views"] is None else ClipViews.from_dict(data["clip_views"])
        scene_threshold = None if data["scene_threshold"] is None else float(data["scene_threshold"])
        occupied_threshold = None if data["occupied_threshold"] is None else float(data["occupied_threshold"])
        return StateModel(str(data["gripper"]), tuple(int(i) for i in data["tag_ids"]), dict(data["jaw"]), view, net,
                          dict(data["summary"]), data["blocking_m"], clip_views, scene_threshold, occupied_threshold)
    except (RuntimeError, TypeError, ValueError, KeyError) as exc:
        raise FvlaError(f"{path}: a damaged state model ({exc}); recalibrate it") from None


def _blocking_m(gripper: Gripper) -> list:
    return [[[float(v) for v in box.lo_gripper], [float(v) for v in box.hi_gripper]] for box in gripper.blocking_boxes()]


def _augment(views: torch.Tensor, config: StateConfig, generator: torch.Generator) -> torch.Tensor:
    """Brightness, contrast and noise on the grey image, and a left-right flip of every channel
    (the jaw is symmetric in x)."""
    n = views.shape[0]
    g = config.augment_gain
    gain = 1.0 + (torch.rand(n, 1, 1, generator=generator) * 2 - 1) * g
    offset = (torch.rand(n, 1, 1, generator=generator) * 2 - 1) * g * 0.5
    out = views.clone()
    out[:, 0] = views[:, 0] * gain + offset + torch.randn(views[:, 0].shape, generator=generator) * config.augment_noise
    flip = torch.rand(n, generator=generator) < 0.5
    out[flip] = out[flip].flip(-1)
    return out


def train_net(views: np.ndarray, labels: np.ndarray, config: StateConfig) -> tuple[JawNet, dict]:
    """Fit a :class:`JawNet` to (N, C, S, S) views and their 0/1 labels (1: open)."""
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    net = JawNet(channels=views.shape[1])
    x = torch.from_numpy(np.ascontiguousarray(views, dtype=np.float32))
    y = torch.from_numpy(np.asarray(labels, dtype=np.float32))
    optimiser = torch.optim.AdamW(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    steps = config.epochs * max(1, int(np.ceil(len(x) / config.batch_size)))
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.learning_rate, total_steps=steps)
    # Weigh the states equally: a clip is mostly open.
    pos = float(y.mean())
    weight = torch.where(y > 0.5, 0.5 / max(pos, 1e-6), 0.5 / max(1 - pos, 1e-6))
    loss_fn = nn.BCEWithLogitsLoss(reduction="none")
    started = time.perf_counter()
    net.train()
    loss = torch.zeros(())
    for _ in range(config.epochs):
        order = torch.randperm(len(x), generator=generator)
        for k in range(0, len(x), config.batch_size):
            idx = order[k:k + config.batch_size]
            if len(idx) < 2:  # batch norm needs two
                continue
            logits = net(_augment(x[idx], config, generator))
            loss = (loss_fn(logits, y[idx]) * weight[idx]).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
    net.eval()
    return net, {"train_views": len(x), "epochs": config.epochs, "final_loss": round(float(loss.detach()), 4),
                 "train_seconds": round(time.perf_counter() - started, 1)}
