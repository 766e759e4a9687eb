"""Writing recordings as a camera does: H.264 through a real encoder (PyAV's libx264), the
capture time stamps in ``<stem>.frames.csv`` beside the video, both written atomically."""

from __future__ import annotations

import os
import tempfile
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from fvla.errors import FvlaError
from fvla.files import CommitOnSuccess, write_text_atomic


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
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.stem}.",
                                   suffix=self.path.suffix)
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

