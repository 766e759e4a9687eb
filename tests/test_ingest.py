"""Ingest on a fixture raw folder with good and bad videos; the frame reader."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

from fvla.calibrate.camera import paper_camera
from fvla.collect.cli import main
from fvla.collect.ingest import IngestConfig, find_drops, ingest, open_episode, read_index
from fvla.collect.reader import FrameReader, probe_video
from fvla.collect.synth import scaled_camera
from fvla.collect.video import VideoWriter, reencode, reencode_folder
from fvla.errors import FvlaError

SIZE = 64
T0 = 1_700_000_000_000_000_000
PERIOD = 33_333_333


def frame_image(k: int, size: int = SIZE) -> np.ndarray:
    """A frame that says its own index: a bright bar whose position and grey level move."""
    img = np.full((size, size, 3), 40, np.uint8)
    img[:, (3 * k) % size: (3 * k) % size + 6] = (200, 120 + k % 100, 60)
    img[(2 * k) % size, :] = 255
    return img


def write_video(path: Path, n: int, size: int = SIZE, stamps: list[int] | None = None,
                offset: int = 0) -> list[int]:
    stamps = stamps or [T0 + k * PERIOD for k in range(n)]
    with VideoWriter(path, size, size, 30.0) as out:
        for k, t in enumerate(stamps):
            out.write(frame_image(k + offset, size), t)
    return stamps


def rewrite_frames_csv(path: Path, stamps: list[int]) -> None:
    path.write_text("frame,t_ns\n" + "".join(f"{k},{t}\n" for k, t in enumerate(stamps)))


@pytest.fixture
def camera64():
    return scaled_camera(paper_camera(), SIZE / 1944)


@pytest.fixture
def raw(tmp_path, camera64) -> Path:
    """good, good without frames.csv (mkv), dropped frames, truncated mkv, truncated mp4,
    backward stamps, repeated stamps, wrong resolution, a stray file, a nested session."""
    raw = tmp_path / "raw"
    write_video(raw / "good.mp4", 20)
    write_video(raw / "nostamps.mkv", 15)
    (raw / "nostamps.frames.csv").unlink()
    stamps = [T0 + k * PERIOD for k in range(10)] + [T0 + (k + 13) * PERIOD for k in range(10)]
    write_video(raw / "drops.mp4", 20, stamps=stamps)
    write_video(raw / "cut.mkv", 60)
    data = (raw / "cut.mkv").read_bytes()
    (raw / "cut.mkv").write_bytes(data[: len(data) * 6 // 10])
    write_video(raw / "cutmp4.mp4", 20)
    data = (raw / "cutmp4.mp4").read_bytes()
    (raw / "cutmp4.mp4").write_bytes(data[: len(data) // 2])
    back = write_video(raw / "backwards.mp4", 12)
    back[7], back[8] = back[8], back[7]
    rewrite_frames_csv(raw / "backwards.frames.csv", back)
    rep = write_video(raw / "repeat.mp4", 12)
    rep[5] = rep[4]
    rewrite_frames_csv(raw / "repeat.frames.csv", rep)
    write_video(raw / "big.mp4", 8, size=96)
    (raw / "notes.txt").write_text("not a video")
    write_video(raw / "day2" / "ep000.mp4", 10)
    (raw / "episodes.csv").write_text("episode,instruction,domain\ngood,pick the cup,human\n"
                                      "drops,stack the blocks,robot\nghost,no such video,human\n")
    camera64.save(raw / "camera.json")
    return raw


def test_ingest_reports_each_problem_and_indexes_the_usable_videos(raw, tmp_path):
    work = tmp_path / "work"
    summary = ingest(raw, work, config=IngestConfig(instruction="do the task"))
    state = json.loads((work / "ingest.json").read_text())
    report = state["report"]
    records = {r.episode: r for r in read_index(work)}
    assert set(records) == {"good", "nostamps", "drops", "cut", "day2/ep000"}
    assert summary["episodes"] == 5 and summary["skipped"] == 4

    skipped = report["skipped"]
    assert "cannot open as a video" in skipped["cutmp4.mp4"]
    assert "go backwards at frame 8" in skipped["backwards.mp4"]
    assert "repeat at frame 5" in skipped["repeat.mp4"]
    assert "96x96" in skipped["big.mp4"] and "64x64" in skipped["big.mp4"]
    assert any(line.startswith("notes.txt: not a video") for line in report["ignored"])
    assert any("'ghost' names no video" in n for n in report["notes"])
    assert any("no row for nostamps" in n for n in report["notes"])

    good = records["good"]
    assert (good.frames, good.width, good.height, good.codec, good.status) == (20, 64, 64, "h264", "ok")
    assert good.instruction == "pick the cup" and good.domain == "human"
    assert good.stamps_from == "frames.csv" and good.t_start_ns == T0
    assert abs(good.fps - 30.0) < 0.01 and abs(good.duration_s - 20 / 30) < 1e-3
    assert records["nostamps"].stamps_from == "container"
    assert records["nostamps"].instruction == "do the task"  # the default
    assert any("no frames.csv" in n for n in records["nostamps"].notes)

    drops = records["drops"]
    assert drops.dropped_frames == 3 and drops.drops == [[9, 3]] and drops.domain == "robot"
    cut = records["cut"]
    assert cut.status == "truncated" and 0 < cut.frames < 60
    assert any("truncated" in n for n in cut.notes)
    with open(work / "episodes.csv", newline="") as f:
        rows = {r["episode"]: r for r in csv.DictReader(f)}
    assert rows["cut"]["status"] == "truncated" and rows["drops"]["dropped_frames"] == "3"
    # the usable frames of the truncated video are all readable, with their stamps
    with open_episode(work, "cut") as reader:
        got = list(reader)
    assert len(got) == cut.frames and got[-1].t_ns == T0 + (cut.frames - 1) * PERIOD


def test_reingest_is_a_no_op_and_only_new_or_changed_videos_are_processed(raw, tmp_path):
    work = tmp_path / "work"
    ingest(raw, work)
    stamp = (work / "good" / "episode.json").stat().st_mtime_ns
    again = ingest(raw, work)
    assert again["indexed"] == 0 and again["unchanged"] == 5 and again["skipped"] == 4
    assert (work / "good" / "episode.json").stat().st_mtime_ns == stamp

    write_video(raw / "new.mp4", 9)
    os.utime(raw / "good.mp4")  # touched, same bytes: still up to date
    third = ingest(raw, work)
    state = json.loads((work / "ingest.json").read_text())
    assert state["report"]["indexed"] == ["new"] and third["episodes"] == 6

    write_video(raw / "good.mp4", 25, offset=7)  # new content: a new hash
    fourth = ingest(raw, work)
    state = json.loads((work / "ingest.json").read_text())
    assert state["report"]["indexed"] == ["good"] and fourth["episodes"] == 6
    assert {r.episode: r.frames for r in read_index(work)}["good"] == 25


def test_ingest_cli_summarises_and_refuses_bad_arguments(raw, tmp_path, capsys):
    assert main(["ingest", str(raw), "--out", str(tmp_path / "w")]) == 0
    out = capsys.readouterr().out
    assert "skipped backwards.mp4: time stamps go backwards" in out and '"episodes": 5' in out
    assert main(["ingest", str(tmp_path / "nowhere"), "--out", str(tmp_path / "w")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert main(["ingest", str(raw), "--out", str(raw)]) == 2
    assert "is the raw folder itself" in capsys.readouterr().err


def test_camera_given_on_the_command_line_is_checked_against_every_video(raw, tmp_path):
    other = scaled_camera(paper_camera(), 96 / 1944)
    other.save(tmp_path / "cam96.json")
    summary = ingest(raw, tmp_path / "work", camera=other, camera_path=tmp_path / "cam96.json")
    assert summary["episodes"] == 1  # only big.mp4 matches


def test_find_drops_counts_missing_frames_per_gap():
    stamps = np.array([0, 10, 20, 50, 60, 70, 81, 151]) * 1_000_000  # jitter of 1 is no drop
    period, drops = find_drops(stamps, 1.5)
    assert period == 10e6 and drops == [[2, 2], [6, 6]]


def test_frame_reader_seeks_to_the_same_images_it_reads_in_order(tmp_path):
    path = tmp_path / "v.mp4"
    stamps = write_video(path, 40)
    with FrameReader(path, stamps_ns=np.array(stamps)) as reader:
        frames = list(reader)
        assert [f.index for f in frames] == list(range(40))
        assert [f.t_ns for f in frames] == stamps
        for k in (37, 3, 0, 20, 21):
            got = reader.read(k)
            assert got.index == k and np.array_equal(got.image, frames[k].image)
        with pytest.raises(FvlaError, match="has 40 frames"):
            reader.seek(40)
    # frames the caller does not want are decoded (the others need them) but come without pixels
    wanted = np.arange(40) % 3 == 0
    with FrameReader(path, stamps_ns=np.array(stamps), wanted=wanted, decode_threads=5) as sparse:
        got = list(sparse)
    assert [f.index for f in got] == list(range(40)) and [f.t_ns for f in got] == stamps
    assert all((f.image is None) != wanted[f.index] for f in got)
    assert all(np.array_equal(f.image, frames[f.index].image) for f in got if f.image is not None)
    with FrameReader(path, "grey") as grey:
        g = next(iter(grey))
    luma = frames[0].image.astype(float) @ [0.299, 0.587, 0.114]
    assert g.image.shape == (SIZE, SIZE) and np.abs(g.image - (16 + luma * 219 / 255)).mean() < 3
    # frames hold their index (the bar moves 3 px per frame): the seek landed on the right one
    for k in (5, 17):
        bar = np.argmax(frames[k].image[:, :, 0].mean(axis=0) > 120)
        assert abs(bar - (3 * k) % SIZE) <= 1


def test_probe_reports_where_a_damaged_video_stops(tmp_path):
    path = tmp_path / "v.mkv"
    write_video(path, 60)
    full = probe_video(path)
    assert full.frames == 60 and full.error == "" and full.codec == "h264"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    cut = probe_video(path)
    assert 0 < cut.frames < 60
    path.write_bytes(b"\x00" * 1000)
    with pytest.raises(FvlaError, match="cannot open as a video"):
        probe_video(path)


def test_ingest_on_a_process_pool_writes_the_same_bytes_and_a_killed_run_resumes(raw, tmp_path, monkeypatch):
    from fvla.collect import ingest as ingest_module
    from fvla.executor import PoolExecutor

    inline, pooled = tmp_path / "inline", tmp_path / "pooled"
    first = ingest(raw, inline)
    again = ingest(raw, pooled, executor=PoolExecutor(2))
    assert {k: v for k, v in again.items() if k != "seconds"} == {k: v for k, v in first.items() if k != "seconds"}
    for path in sorted(inline.rglob("*")):
        if path.is_file() and path.name != "ingest.json":  # (it holds the run's seconds)
            assert (pooled / path.relative_to(inline)).read_bytes() == path.read_bytes(), path
    assert json.loads((pooled / "ingest.json").read_text())["report"] == json.loads((inline / "ingest.json").read_text())["report"]

    killed = tmp_path / "killed"
    real_job, calls = ingest_module.ingest_job, []

    def dies_on_the_third(*args):
        calls.append(args[0].episode)
        if len(calls) == 3:
            raise KeyboardInterrupt  # the run is killed here, before ingest.json is written
        return real_job(*args)

    monkeypatch.setattr(ingest_module, "ingest_job", dies_on_the_third)
    with pytest.raises(KeyboardInterrupt):
        ingest(raw, killed)
    assert not (killed / "ingest.json").exists() and not list(killed.rglob("*.tmp"))
    finished = [e for e in calls[:2] if (killed / e / "episode.json").exists()]
    monkeypatch.undo()
    resumed = ingest(raw, killed)
    report = json.loads((killed / "ingest.json").read_text())["report"]
    assert set(finished) <= set(report["unchanged"]) and not set(finished) & set(report["indexed"])
    assert resumed["episodes"] == first["episodes"]
    assert (killed / "episodes.csv").read_bytes() == (inline / "episodes.csv").read_bytes()


def test_a_folder_reencoded_at_a_camera_rate_keeps_every_frame_and_stamp(tmp_path):
    raw = tmp_path / "raw"
    write_video(raw / "ep.mp4", 24, size=96)
    (raw / "episodes.csv").write_text("episode,instruction,domain\nep,pick,human\n")
    (raw / "truth").mkdir()
    (raw / "truth" / "ep.truth.csv").write_text("frame\n0\n")
    out = reencode_folder(raw, tmp_path / "slow", mbps=0.3)
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in raw.iterdir())
    assert (out / "ep.frames.csv").read_text() == (raw / "ep.frames.csv").read_text()
    assert (out / "truth" / "ep.truth.csv").read_text() == "frame\n0\n"
    with FrameReader(raw / "ep.mp4") as a, FrameReader(out / "ep.mp4") as b:
        pairs = list(zip(a, b, strict=True))
    assert len(pairs) == 24
    assert max(np.abs(x.image.astype(int) - y.image.astype(int)).mean() for x, y in pairs) < 6.0
    # Made once: a second call leaves the folder as it is; nothing temporary is left over.
    mtime = (out / "ep.mp4").stat().st_mtime_ns
    assert reencode_folder(raw, out, mbps=0.3) == out and (out / "ep.mp4").stat().st_mtime_ns == mtime
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    # staged files end with the mode a plain open() gives, not mkstemp's 0600: the team can read them
    umask = os.umask(0)
    os.umask(umask)
    for p in (raw / "ep.mp4", raw / "ep.frames.csv", out / "ep.mp4"):
        assert p.stat().st_mode & 0o777 == 0o666 & ~umask, p
    with pytest.raises(FvlaError, match="bit rate must be positive"):
        reencode(raw / "ep.mp4", tmp_path / "x.mp4", mbps=0)
    assert not (tmp_path / "x.mp4").exists()
