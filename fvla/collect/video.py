"""Writing recordings as a camera does: H.264 through a real encoder (PyAV's libx264), the
capture time stamps in ``<stem>.frames.csv`` beside the video, both written atomically; and
re-encoding a recording at a camera's bit rate (the synthetic world's videos carry its sensor
noise at crf 18, about 65 Mbit/s at 1944², well above what a camera streams)."""

from __future__ import annotations

import os
import shutil
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from fvla.errors import FvlaError
from fvla.files import CommitOnSuccess, temp_file_beside, write_text_atomic


class VideoWriter(CommitOnSuccess):
    """``with VideoWriter(path, w, h, fps) as out: out.write(rgb, t_ns)``.

    The video goes to a temporary file and is renamed into place only when the writer closes
    without an error, together with the frames.csv; a failed recording leaves nothing behind.
    No B-frames and parameter sets in every keyframe, so that Foxglove and Rerun can play it.
    ``threads`` is fixed rather than automatic because x264's output depends on it: the same
    frames give the same bytes on any machine.
    """

    def __init__(self, path: str | Path, width: int, height: int, fps: float,
                 crf: int = 18, preset: str = "superfast", threads: int = 2):
        if width % 2 or height % 2:
            raise FvlaError(f"{path}: H.264 (4:2:0) needs an even image size, not {width}x{height}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = temp_file_beside(self.path, self.path.suffix)
        os.close(fd)
        self._tmp = Path(tmp)
        self._container = av.open(str(self._tmp), "w")
        self._stream = self._container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = "yuv420p"
        self._stream.options = {"crf": str(crf), "preset": preset, "bframes": "0",
                                "threads": str(threads), "x264-params": "repeat-headers=1"}
        self._stream.codec_context.time_base = Fraction(1, 90000)
        self._t0_ns: int | None = None
        self._stamps: list[int] = []

    def write(self, rgb: np.ndarray, t_ns: int) -> None:
        if self._t0_ns is None:
            self._t0_ns = t_ns
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = round((t_ns - self._t0_ns) * 90000 / 1e9)
        frame.time_base = Fraction(1, 90000)
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self._stamps.append(int(t_ns))

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        rows = "".join(f"{k},{t}\n" for k, t in enumerate(self._stamps))
        write_text_atomic(self.path.with_name(self.path.stem + ".frames.csv"), "frame,t_ns\n" + rows)
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        try:
            self._container.close()
        finally:
            self._tmp.unlink(missing_ok=True)


def reencode(source: str | Path, out: str | Path, mbps: float, preset: str = "veryfast", threads: int = 2) -> None:
    """The frames of ``source`` encoded again by x264 at about ``mbps`` megabits a second, as a
    camera that streams at that rate would have recorded them (same frames, same order; the
    capture stamps live in the frames.csv, which the caller copies). Written atomically."""
    if not mbps > 0:
        raise FvlaError(f"reencode: the bit rate must be positive, not {mbps} Mbit/s")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_file_beside(out, out.suffix)
    os.close(fd)
    try:
        with av.open(str(source)) as src, av.open(tmp, "w") as dst:
            video = src.streams.video[0]
            stream = dst.add_stream("libx264", rate=video.average_rate or 30)
            stream.width, stream.height, stream.pix_fmt = video.width, video.height, "yuv420p"
            stream.bit_rate = int(mbps * 1e6)
            stream.options = {"preset": preset, "bframes": "0", "threads": str(threads),
                              "x264-params": "repeat-headers=1"}
            for frame in src.decode(video):
                for packet in stream.encode(av.VideoFrame.from_ndarray(frame.to_ndarray(format="rgb24"), format="rgb24")):
                    dst.mux(packet)
            for packet in stream.encode():
                dst.mux(packet)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def reencode_folder(raw: str | Path, out: str | Path, mbps: float) -> Path:
    """A raw folder's videos re-encoded at ``mbps`` into ``out``, everything else (frames.csv,
    calibrations, truth) copied: the same session as a camera at that rate would give it.
    Made once: an ``out`` that already holds the episodes index is returned as it is."""
    raw, out = Path(raw), Path(out)
    if (out / "episodes.csv").exists():
        return out
    out.mkdir(parents=True, exist_ok=True)
    for path in sorted(raw.iterdir()):
        if path.suffix == ".mp4":
            reencode(path, out / path.name, mbps)
        elif path.is_dir():
            shutil.copytree(path, out / path.name, dirs_exist_ok=True)
        elif path.name != "episodes.csv":
            shutil.copy2(path, out / path.name)
    if (raw / "episodes.csv").exists():  # last: it marks the folder complete
        shutil.copy2(raw / "episodes.csv", out / "episodes.csv")
    return out
