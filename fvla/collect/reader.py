"""Reading recordings: the frame reader every stage uses, and the probe ingest validates with.

Decoding goes through FFmpeg (PyAV), with FFmpeg's own frame threads, and a read-ahead thread
that decodes and converts the next frames while the caller works on this one. Frames come as
RGB (H, W, 3) or grey (H, W) uint8 with their index and capture time stamp: the episode's
``frames.csv`` when given, else the container's presentation time.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import av
import numpy as np

from fvla.errors import FvlaError

COLOURS = ("rgb", "grey")
# FFmpeg prints every concealed macroblock of a damaged file; the probe reports what matters.
av.logging.set_level(av.logging.PANIC)


@dataclass(frozen=True)
class Frame:
    index: int  # 0-based position in the video
    t_ns: int  # capture time stamp
    image: np.ndarray | None  # (H, W, 3) RGB or (H, W) grey, uint8; None: not wanted (see FrameReader)


@dataclass(frozen=True)
class VideoProbe:
    """What decoding a whole video found: every frame's presentation time, and where it broke."""

    width: int
    height: int
    codec: str
    fps: float  # the container's average frame rate (0 when it does not say)
    pts_ns: np.ndarray  # (N,) int64 presentation times of the frames that decoded, in order
    declared_frames: int  # what the container claims (0 when it does not say)
    error: str  # why decoding stopped early, "" when it reached the end cleanly

    @property
    def frames(self) -> int:
        return len(self.pts_ns)


def _open(path: Path) -> tuple[av.container.InputContainer, av.video.stream.VideoStream]:
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as exc:
        raise FvlaError(f"{path}: cannot open as a video ({_reason(exc)}); is it a complete, "
                        "finished recording?") from None
    if not container.streams.video:
        container.close()
        raise FvlaError(f"{path}: holds no video stream")
    return container, container.streams.video[0]


def _reason(exc: Exception) -> str:
    return str(getattr(exc, "strerror", None) or exc).strip().rstrip(".")


def _ns(pts: int | None, time_base: Fraction, fallback: int) -> int:
    return fallback if pts is None else int(round(pts * time_base * 1_000_000_000))


def probe_video(path: str | Path) -> VideoProbe:
    """Decode every frame (no colour conversion) and note each one's presentation time; a
    decoding error stops the probe and is reported, with the frames before it kept."""
    path = Path(path)
    container, stream = _open(path)
    stream.thread_type = "AUTO"
    pts: list[int] = []
    error = ""
    rate = stream.average_rate
    period_ns = int(1e9 / float(rate)) if rate else 0
    meta = dict(width=stream.codec_context.width, height=stream.codec_context.height,
                codec=stream.codec_context.name, fps=float(rate) if rate else 0.0,
                declared_frames=int(stream.frames or 0))
    try:
        for frame in container.decode(stream):
            pts.append(_ns(frame.pts, frame.time_base or stream.time_base,
                           pts[-1] + period_ns if pts else 0))
    except av.error.FFmpegError as exc:
        error = f"decoding failed after frame {len(pts) - 1}: {_reason(exc)}"
    finally:
        container.close()
    return VideoProbe(pts_ns=np.asarray(pts, dtype=np.int64), error=error, **meta)


def _to_image(frame: av.VideoFrame, colour: str) -> np.ndarray:
    if colour == "rgb":
        return frame.to_ndarray(format="rgb24")
    if frame.format.name in ("yuv420p", "yuvj420p", "nv12", "yuv422p", "yuvj422p", "yuv444p", "gray"):
        # The luma plane is the grey image: copy it out, no conversion.
        plane = frame.planes[0]
        rows = np.frombuffer(plane, dtype=np.uint8).reshape(frame.height, plane.line_size)
        return rows[:, : frame.width].copy()
    return frame.to_ndarray(format="gray")


class FrameReader:
    """Frames of one video in order, decoded ahead on a thread; ``seek`` jumps to any frame.

    ``with FrameReader(path, stamps_ns=stamps) as reader: for frame in reader: ...``
    ``reader.read(k)`` returns frame k (seeking when it is not the next one).

    ``wanted`` (one bool per frame) names the frames whose pixels the caller needs: the others
    are still decoded (later frames are predicted from them) but not converted, and come with
    ``image=None``. Converting a 1944² frame to RGB costs about a tenth of decoding it.

    ``decode_threads`` sets FFmpeg's frame threads (0: FFmpeg's own choice).
    """

    def __init__(self, path: str | Path, colour: str = "rgb", stamps_ns: np.ndarray | None = None,
                 read_ahead: int = 8, wanted: np.ndarray | None = None, decode_threads: int = 0):
        if colour not in COLOURS:
            raise ValueError(f"colour must be one of {COLOURS}, got {colour!r}")
        self.path = Path(path)
        self.colour = colour
        self.read_ahead = read_ahead
        self._container, self._stream = _open(self.path)
        self._stream.thread_type = "AUTO"
        self._stream.thread_count = decode_threads
        if colour == "grey":  # FFmpeg then skips the chroma planes: the same luma, 3% less CPU at 1944²
            self._stream.codec_context.flags |= av.codec.context.Flags.gray
        self.width = self._stream.codec_context.width
        self.height = self._stream.codec_context.height
        self.fps = float(self._stream.average_rate) if self._stream.average_rate else 0.0
        self._stamps = None if stamps_ns is None else np.asarray(stamps_ns, dtype=np.int64)
        self._wanted = None if wanted is None else np.asarray(wanted, dtype=bool)
        self._frame_pts: list[int] | None = None  # presentation time of every frame, for seeking
        self._next = 0
        self._worker: threading.Thread | None = None
        self._queue: queue.Queue | None = None
        self._stop = threading.Event()

    # -- sequential reading ----------------------------------------------------------------

    def __iter__(self) -> Iterator[Frame]:
        while True:
            frame = self._take()
            if frame is None:
                return
            yield frame

    def _start(self) -> None:
        self._stop.clear()
        self._queue = queue.Queue(maxsize=self.read_ahead)
        self._worker = threading.Thread(target=self._decode, args=(self._next, self._queue),
                                        daemon=True, name=f"decode {self.path.name}")
        self._worker.start()

    def _decode(self, first: int, out: queue.Queue) -> None:
        """Decode from the current position, dropping frames before ``first`` (after a seek
        to the keyframe before it), and hand each frame on; None marks the end."""
        index = first
        target_pts = self._frame_pts[first] if self._frame_pts is not None and first > 0 else None
        try:
            for frame in self._container.decode(self._stream):
                if self._stop.is_set():
                    return
                if target_pts is not None:
                    if frame.pts is not None and frame.pts < target_pts:
                        continue
                    target_pts = None
                t_ns = self._stamp(index, frame)
                skip = self._wanted is not None and index < len(self._wanted) and not self._wanted[index]
                out.put(Frame(index, t_ns, None if skip else _to_image(frame, self.colour)))
                index += 1
        except av.error.FFmpegError as exc:
            out.put(FvlaError(f"{self.path}: decoding failed after frame {index - 1}: {_reason(exc)}"))
        out.put(None)

    def _stamp(self, index: int, frame: av.VideoFrame) -> int:
        if self._stamps is not None:
            if index >= len(self._stamps):
                raise FvlaError(f"{self.path}: frame {index} has no time stamp (the frames.csv "
                                f"lists {len(self._stamps)}); re-run fvla-collect ingest")
            return int(self._stamps[index])
        return _ns(frame.pts, frame.time_base or self._stream.time_base, 0)

    def _take(self) -> Frame | None:
        if self._worker is None:
            self._start()
        item = self._queue.get()
        if item is None:
            self._queue.put(None)  # stay at the end for later calls
            return None
        if isinstance(item, Exception):
            raise item
        self._next = item.index + 1
        return item

    # -- random access ---------------------------------------------------------------------

    def seek(self, index: int) -> None:
        """Make frame ``index`` the next one read: demux to the keyframe at or before it."""
        if index < 0:
            raise FvlaError(f"{self.path}: frame {index} does not exist")
        self._halt()
        if self._frame_pts is None:
            self._frame_pts = self._scan_pts()
        if index >= len(self._frame_pts):
            raise FvlaError(f"{self.path}: frame {index} does not exist (the video has "
                            f"{len(self._frame_pts)} frames)")
        self._container.seek(self._frame_pts[index], stream=self._stream, backward=True, any_frame=False)
        self._next = index

    def frame_count(self) -> int:
        """Frames in the video, counted from its packets (no decoding)."""
        if self._frame_pts is None:
            self._frame_pts = self._scan_pts()
        return len(self._frame_pts)

    def read(self, index: int) -> Frame:
        if index != self._next:
            self.seek(index)
        frame = self._take()
        if frame is None:
            raise FvlaError(f"{self.path}: frame {index} does not exist")
        return frame

    def _scan_pts(self) -> list[int]:
        """Every frame's pts from the packets alone (no decoding), sorted: decode order may
        differ from display order when the video has B-frames."""
        with av.open(str(self.path)) as container:
            stream = container.streams.video[0]
            pts = [p.pts for p in container.demux(stream) if p.pts is not None and p.size]
        return sorted(pts)

    def _halt(self) -> None:
        if self._worker is not None:
            self._stop.set()
            while self._worker.is_alive():
                try:
                    self._queue.get(timeout=0.05)  # unblock a worker waiting to put
                except queue.Empty:
                    pass
            self._worker = None

    def close(self) -> None:
        self._halt()
        self._container.close()

    def __enter__(self) -> FrameReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_frames(path: str | Path, colour: str = "rgb") -> Iterator[np.ndarray]:
    """The decoded images of a video, in order (for previews and tests)."""
    with FrameReader(path, colour) as reader:
        for frame in reader:
            yield frame.image
