"""Fisheye-VLA: one fixed 220° fisheye camera as a robot-learning camera rig.

Stages, one package each (see DESIGN.md): ``calibrate`` (camera model, rig geometry),
``collect`` (recordings), ``tracking`` (gripper poses), ``render`` (global/local views and
token rays), ``dataset`` (training shards) and ``train`` (policies, deployment).
"""

__version__ = "0.1.0"
