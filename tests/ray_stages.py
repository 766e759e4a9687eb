"""Run detect, smooth and build of a work folder's handheld episodes as Ray tasks on a local Ray
instance (run by tests/test_dataset.py in a fresh Python: forking a test process that already
holds other libraries' threads, as ``ray.init`` does, can deadlock). ``python ray_stages.py
WORK SPEC.json``; prints one JSON line of the stages' summaries and of a job whose Ray worker is
killed (retried by Ray) and one whose worker always dies (reported as its episode's failure)."""

import json
import os
import signal
import sys
from pathlib import Path

from fvla.calibrate.camera import load_camera
from fvla.calibrate.gripper import load_gripper
from fvla.dataset.build import build
from fvla.dataset.config import DatasetConfig
from fvla.executor import RayExecutor, WorkerDied
from fvla.render.config import RenderConfig
from fvla.tracking.config import DetectConfig
from fvla.tracking.detect import detect
from fvla.tracking.smooth import smooth
from fvla.tracking.smoother import SmoothConfig



def dies(folder: str, key: str, times: int) -> str:
    """Kills its own worker the first ``times`` times it runs (counted in files)."""
    runs = len(list(Path(folder).glob(f"{key}.run*")))
    Path(folder, f"{key}.run{runs}").touch()
    if runs < times:
        os.kill(os.getpid(), signal.SIGKILL)
    return key


work, spec = Path(sys.argv[1]), json.loads(Path(sys.argv[2]).read_text())
marks = work.parent / "marks"
marks.mkdir()
camera = load_camera(spec["camera"])
grippers = [load_gripper(p) for p in spec["grippers"]]
executor = RayExecutor("local", num_cpus=2)
try:
    out = {"detect": detect(work, camera, grippers, DetectConfig(**spec["detect"]), "*/handheld/*", executor=executor),
           "smooth": smooth(work, camera, grippers, SmoothConfig(**spec["smooth"]), "*/handheld/*", executor=executor),
           "build": build(work, camera, work / "dataset", RenderConfig(**spec["render"]), DatasetConfig(**spec["dataset"]),
                          None, grippers, "*/handheld/*", executor=executor)}
    killed = dict(executor.map(dies, {"once": (str(marks), "once", 1), "never": (str(marks), "never", 0)}))
    executor.retries = 1
    always = dict(executor.map(dies, {"always": (str(marks), "always", 99)}))
finally:
    executor.ray.shutdown()
summary = {k: {f: v.get(f) for f in ("done", "unchanged", "failed", "rendered", "executor")} for k, v in out.items()}
summary["killed"] = {**killed, "runs": {k: len(list(marks.glob(f"{k}.run*"))) for k in ("once", "never", "always")},
                     "always": str(always["always"]) if isinstance(always["always"], WorkerDied) else always["always"]}
print(json.dumps(summary))
