"""Load an export with the real ``lerobot`` (run by tests/test_dataset.py with the Python of a
venv that ``tests/lerobot/setup.sh`` made): ``python load_export.py ROOT EXPECTED.json``.
Prints one JSON line: what loaded, whether it matched what the exporter wrote, and what the openpi
route's transforms (fvla.train.openpi) make of it."""

import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a missing file must fail, not reach for the hub
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

# PyPI's torchvision wheels are CUDA builds: beside a CPU torch their C++ ops don't load and the
# import dies registering fakes for two of them. LeRobot's dataset code uses only torchvision's
# Python parts, so declare the two op schemas and import again.
try:
    import torchvision  # noqa: F401
except RuntimeError:
    for name in [m for m in sys.modules if m.startswith("torchvision")]:
        del sys.modules[name]
    library = torch.library.Library("torchvision", "DEF")
    library.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    library.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    import torchvision  # noqa: F401

import lerobot  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

# The openpi route's transforms (numpy only), applied to what lerobot gives, as openpi would.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
from fvla.train.openpi import REPACK, FisheyeInputs, FisheyeOutputs  # noqa: E402


def repack(item: dict) -> dict:
    """openpi's RepackTransform: the structure of REPACK filled from the flat item."""
    def fill(spec):
        return {k: fill(v) for k, v in spec.items()} if isinstance(spec, dict) else item[spec]
    return fill(REPACK)


def to_openpi(item: dict) -> dict:
    numpy = {k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in item.items()}
    return FisheyeInputs()(repack(numpy))

root, expected_path = sys.argv[1], sys.argv[2]
expected = json.load(open(expected_path))
data = LeRobotDataset("local/fisheye-vla", root=root, video_backend="pyav")
report = {"lerobot": lerobot.__version__, "frames": len(data), "episodes": data.num_episodes, "fps": data.fps}
checks = []
for item_index, want in expected["items"].items():
    item = data[int(item_index)]
    image = item["observation.images.global"]
    example = to_openpi(item)
    checks.append({
        "openpi_images": {k: [list(v.shape), str(v.dtype)] for k, v in example["image"].items()},
        "openpi_image_mask": {k: bool(v) for k, v in example["image_mask"].items()},
        "openpi_ray_features_sum": {k: float(v.astype(np.float64).sum()) for k, v in example["ray_features"].items()},
        "openpi_ray_features_shape": [list(v.shape) for v in example["ray_features"].values()],
        "openpi_prompt_ok": example["prompt"] == want["task"],
        "openpi_global_mean_error": float(np.abs(example["image"]["base_0_rgb"].reshape(-1, 3).mean(0)
                                                 - np.array(want["global_mean_rgb"])).max()),
        "index": int(item_index),
        "image_shape": list(image.shape),
        "image_mean_error": float(np.abs(image.mean(dim=(1, 2)).numpy() * 255 - np.array(want["global_mean_rgb"])).max()),
        "action_ok": bool(np.allclose(item["action"].numpy(), want["action"], atol=1e-6)),
        "rays_ok": bool(np.allclose(item["observation.token_rays"].numpy()[:6], want["rays_head"], atol=1e-6)),
        "task_ok": item["task"] == want["task"],
        "episode": int(item["episode_index"]),
    })
chunk = LeRobotDataset("local/fisheye-vla", root=root, video_backend="pyav",
                       delta_timestamps={"action": [k / data.fps for k in range(expected["horizon"])]})
report["chunk_shape"] = list(chunk[0]["action"].shape)
padded = np.zeros((expected["horizon"], 32), np.float32)  # openpi pads actions to its model's width
padded[:, :14] = to_openpi(chunk[0])["actions"]
report["openpi_chunk_ok"] = bool(np.allclose(FisheyeOutputs()({"actions": padded})["actions"], chunk[0]["action"].numpy()))
report["checks"] = checks
print(json.dumps(report))
