"""``fvla-render`` as a user runs it: the embedded default, real images, bad input, config."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from conftest import FISHEYE1
from fvla.config import changed_settings, load_config
from fvla.errors import FvlaError
from fvla.render import RenderConfig
from fvla.render.cli import main


def test_default_sheet_is_written_whole(tmp_path, capsys):
    out = tmp_path / "sheet.png"
    assert main(["sheet", "--out", str(out)]) == 0
    sheet = cv2.imread(str(out))
    assert sheet is not None and sheet.shape[0] >= 448 and sheet.shape[1] >= 4 * 448
    assert [p.name for p in tmp_path.iterdir()] == ["sheet.png"]  # no temporary left behind
    assert "2 local views" in capsys.readouterr().out


@pytest.mark.skipif(not FISHEYE1.exists(), reason="shared/data is not beside this checkout")
def test_sheet_of_a_real_image(tmp_path):
    out = tmp_path / "real.png"
    assert main(["sheet", str(FISHEYE1 / "Fisheye1_1.jpg"), "--camera", str(FISHEYE1 / "opencv-camera.json"),
                 "--front", "--direction=-1,0.2,0.4", "--random", "2", "--out", str(out)]) == 0
    assert cv2.imread(str(out)).shape[1] >= 6 * 448


@pytest.mark.parametrize("args, message", [
    (["sheet", "SMALL_IMAGE", "--out", "OUT"], "needs the camera"),
    (["sheet", "SMALL_IMAGE", "--camera", "CAMERA", "--out", "OUT"], "calibrated at 640x600"),
    (["sheet", "IMAGE", "--camera", "CAMERA", "--out", "OUT"], "say what to look at"),
    (["sheet", "--camera", "BAD_CAMERA", "--out", "OUT"], "missing 'K'"),
    (["sheet", "--set", "patch_px=15", "--out", "OUT"], "multiple of patch_px"),
    (["sheet", "--set", "tau=0.3", "--out", "OUT"], "unknown setting"),
])
def test_bad_input_gives_one_line_errors(tmp_path, capsys, cam_small, args, message):
    files = {"SMALL_IMAGE": tmp_path / "small.png", "IMAGE": tmp_path / "frame.png",
             "CAMERA": tmp_path / "camera.json", "BAD_CAMERA": tmp_path / "bad.json",
             "OUT": tmp_path / "out.png"}
    cv2.imwrite(str(files["SMALL_IMAGE"]), np.zeros((100, 120, 3), np.uint8))
    cv2.imwrite(str(files["IMAGE"]), np.zeros((600, 640, 3), np.uint8))
    cam_small.save(files["CAMERA"])
    files["BAD_CAMERA"].write_text(json.dumps({k: v for k, v in cam_small.to_dict().items() if k != "K"}))
    assert main([str(files.get(a, a)) for a in args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and err.startswith("fvla-render: error:")
    assert not files["OUT"].exists()


def test_config_file_then_overrides(tmp_path):
    path = tmp_path / "render.json"
    path.write_text(json.dumps({"tau_s": 0.3, "global_filter": "area"}))
    config = load_config(RenderConfig, path, ["beta=0.25", "view_size_px=448"])
    assert (config.tau_s, config.beta, config.global_filter, config.view_size_px) == (0.3, 0.25, "area", 448)
    assert load_config(RenderConfig) == RenderConfig()
    assert changed_settings(config) == {"tau_s": 0.3, "beta": 0.25, "global_filter": "area", "view_size_px": 448}
    assert changed_settings(RenderConfig()) == {}
    with pytest.raises(FvlaError, match="must be a number"):
        load_config(RenderConfig, None, ["tau_s=soon"])
    with pytest.raises(FvlaError, match="global_filter"):
        load_config(RenderConfig, None, ["global_filter=lanczos"])


def test_set_takes_several_settings_at_once_or_one_at_a_time():
    import argparse

    from fvla.config import add_config_arguments

    parser = argparse.ArgumentParser()
    add_config_arguments(parser, "RenderConfig")
    together = parser.parse_args(["--set", "tau_s=0.3", "beta=0.25"]).set
    apart = parser.parse_args(["--set", "tau_s=0.3", "--set", "beta=0.25"]).set
    assert together == apart == ["tau_s=0.3", "beta=0.25"]
    config = load_config(RenderConfig, None, together)
    assert (config.tau_s, config.beta) == (0.3, 0.25)
    with pytest.raises(FvlaError, match="before --set"):
        load_config(RenderConfig, None, ["tau_s=0.3", "shards/"])
