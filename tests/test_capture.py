"""Live capture with a video file or image folder standing in for the camera."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from fvla.collect.capture import CaptureConfig, FileSource, open_source, record
from fvla.collect.cli import main
from fvla.collect.ingest import ingest, read_index
from fvla.collect.raw import read_frames_csv
from fvla.errors import FvlaError
from tests.test_ingest import frame_image, write_video


def test_fixed_length_episodes_from_a_video_stand_in_make_a_raw_folder_ingest_accepts(tmp_path):
    write_video(tmp_path / "source.mp4", 45)
    config = CaptureConfig(seconds=0.5, episodes=2, instruction="wave", realtime=False, preview=False)
    raw = tmp_path / "raw"
    episodes = record(FileSource(tmp_path / "source.mp4", config), raw, config)
    assert [e["episode"] for e in episodes] == ["ep000", "ep001"]
    assert [e["frames"] for e in episodes] == [15, 15] and all(e["dropped"] == 0 for e in episodes)
    stamps = read_frames_csv(raw / "ep001.frames.csv")
    assert np.allclose(np.diff(stamps), 1e9 / 30, atol=1e3)  # the source's own spacing
    assert stamps[0] - read_frames_csv(raw / "ep000.frames.csv")[0] == pytest.approx(0.5e9, abs=1e3)
    with open(raw / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["episode"], r["instruction"], r["domain"]) for r in rows] == [
        ("ep000", "wave", "human"), ("ep001", "wave", "human")]
    summary = ingest(raw, tmp_path / "work")
    assert summary["episodes"] == 2 and summary["skipped"] == 0 and summary["dropped_frames"] == 0
    assert all(r.instruction == "wave" and r.frames == 15 for r in read_index(tmp_path / "work"))
    # recording again appends new episodes, never overwrites
    record(FileSource(tmp_path / "source.mp4", config), raw, config)
    assert sorted(p.name for p in raw.glob("*.mp4")) == [f"ep00{k}.mp4" for k in range(4)]


def test_keys_start_and_stop_episodes_from_an_image_folder(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for k in range(30):
        cv2.imwrite(str(images / f"{k:04d}.png"), cv2.cvtColor(frame_image(k), cv2.COLOR_RGB2BGR))
    presses = iter([None] * 4 + [" "] + [None] * 9 + [" "] + [None] * 5 + [" "] + [None] * 3 + ["q"])
    config = CaptureConfig(fps=10.0, realtime=False, preview=False)
    episodes = record(open_source(str(images), config), tmp_path / "raw", config,
                      keys=lambda: next(presses, None))
    # keys are read after each frame: space at frame 4 starts with frame 5, space at frame 14
    # stops after it; space at frame 20 starts again, and q at frame 24 ends keeping 21-24
    assert [(e["episode"], e["frames"]) for e in episodes] == [("ep000", 10), ("ep001", 4)]
    stamps = read_frames_csv(tmp_path / "raw" / "ep000.frames.csv")
    assert np.allclose(np.diff(stamps), 1e8, atol=1e3)  # 10 fps, as configured


def test_bad_sources_and_settings_get_one_line_errors(tmp_path, capsys):
    with pytest.raises(FvlaError, match="not a camera"):
        open_source(str(tmp_path / "missing.mp4"), CaptureConfig())
    (tmp_path / "empty").mkdir()
    with pytest.raises(FvlaError, match="no images"):
        open_source(str(tmp_path / "empty"), CaptureConfig())
    write_video(tmp_path / "s.mp4", 5)
    with pytest.raises(FvlaError, match="give --seconds"):
        record(FileSource(tmp_path / "s.mp4", CaptureConfig()), tmp_path / "raw", CaptureConfig(preview=False))
    assert main(["record", str(tmp_path / "s.mp4"), "--out", str(tmp_path / "r"), "--seconds", "-1"]) == 2
    assert "seconds must be >= 0" in capsys.readouterr().err
    assert main(["record", "/dev/video99", "--out", str(tmp_path / "r"), "--seconds", "1"]) == 2
    assert "cannot open camera /dev/video99" in capsys.readouterr().err


def test_record_cli_with_a_stand_in(tmp_path, capsys):
    write_video(tmp_path / "s.mp4", 12)
    assert main(["record", str(tmp_path / "s.mp4"), "--out", str(tmp_path / "raw"), "--seconds", "10",
                 "--set", "realtime=false", "--instruction", "pour"]) == 0
    assert '"episodes": 1' in capsys.readouterr().out
    assert len(read_frames_csv(tmp_path / "raw" / "ep000.frames.csv")) == 12
