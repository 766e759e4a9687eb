"""Run detect, smooth and build of a work folder's handheld episodes as Ray tasks on a local Ray
instance (run by tests/test_dataset.py in a fresh Python: forking a test process that already
holds other libraries' threads, as ``ray.init`` does, can deadlock). ``python ray_stages.py
WORK SPEC.json``; prints one JSON line of the stages' summaries."""

import json
import sys
from pathlib import Path

from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper
from fvla.dataset.build import build
from fvla.dataset.config import DatasetConfig
from fvla.executor import RayExecutor
from fvla.render.config import RenderConfig
from fvla.tracking.config import DetectConfig
from fvla.tracking.detect import detect
from fvla.tracking.smooth import smooth
from fvla.tracking.smoother import SmoothConfig

work, spec = Path(sys.argv[1]), json.loads(Path(sys.argv[2]).read_text())
camera = load_camera(spec["camera"])
grippers = [load_gripper(p) for p in spec["grippers"]]
executor = RayExecutor("local", num_cpus=2)
try:
    out = {"detect": detect(work, camera, grippers, DetectConfig(**spec["detect"]), "*/handheld/*", executor=executor),
           "smooth": smooth(work, camera, grippers, SmoothConfig(**spec["smooth"]), "*/handheld/*", executor=executor),
           "build": build(work, camera, work / "dataset", RenderConfig(**spec["render"]), DatasetConfig(**spec["dataset"]),
                          None, grippers, "*/handheld/*", executor=executor)}
finally:
    executor.ray.shutdown()
print(json.dumps({k: {f: v.get(f) for f in ("done", "unchanged", "failed", "rendered", "executor")} for k, v in out.items()}))
