"""Load an export with the real ``lerobot`` (run by tests/test_dataset.py with the Python of a
venv that ``tests/lerobot/setup.sh`` made): ``python load_export.py ROOT EXPECTED.json``.
Prints one JSON line: what loaded and whether it matched what the exporter wrote."""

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

root, expected_path = sys.argv[1], sys.argv[2]
expected = json.load(open(expected_path))
data = LeRobotDataset("local/fisheye-vla", root=root, video_backend="pyav")
report = {"lerobot": lerobot.__version__, "frames": len(data), "episodes": data.num_episodes, "fps": data.fps}
checks = []
for item_index, want in expected["items"].items():
    item = data[int(item_index)]
    image = item["observation.images.global"]
    checks.append({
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
report["checks"] = checks
print(json.dumps(report))
