"""``fvla-collect record``: live capture from a UVC/V4L2 fisheye camera into the raw layout.

One H.264 video per episode plus its ``frames.csv`` of capture time stamps (``time.time_ns()``
taken right after the driver hands over the frame, the clock robot recordings use too), and a
row per episode in ``episodes.csv``. Episodes start and stop from the keyboard (space, or q to
finish) or run for a fixed duration. The encoder runs on its own thread behind a queue, so a slow
encoder drops frames rather than stalling the capture; drops show as gaps in ``frames.csv``,
which ingest counts.

Any video file or folder of images stands in for the device (played at its own frame rate, or as
fast as it decodes), so that everything here is testable without a camera.
"""

from __future__ import annotations

import csv
import queue
import re
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from fvla.collect.raw import DOMAINS, IMAGE_SUFFIXES, VIDEO_SUFFIXES, image_files
from fvla.collect.reader import FrameReader
from fvla.collect.video import VideoWriter
from fvla.errors import FvlaError
from fvla.files import write_csv_atomic

@dataclass(frozen=True)
class CaptureConfig:
    width: int = 0  # requested resolution (0: the camera's default)
    height: int = 0
    fps: float = 0.0  # requested frame rate (0: the camera's default; 30 for image folders)
    fourcc: str = "MJPG"  # pixel format to ask the camera for (MJPG reaches full rate over USB 2)
    seconds: float = 0.0  # length of each episode; 0: start and stop from the keyboard
    episodes: int = 1  # episodes to record with a fixed length
    instruction: str = ""
    domain: str = "human"
    crf: int = 18
    preset: str = "ultrafast"  # x264 speed: live encoding must keep up with the camera
    queue_frames: int = 64  # frames waiting for the encoder before new ones are dropped
    realtime: bool = True  # a stand-in file plays at its own rate (False: as fast as it decodes)
    preview: bool = True  # show a window when OpenCV has a GUI and a display exists

    def __post_init__(self) -> None:
        if self.domain not in DOMAINS:
            raise ValueError(f"domain must be one of {DOMAINS}, got {self.domain!r}")
        if len(self.fourcc) != 4:
            raise ValueError(f"fourcc must be four characters, got {self.fourcc!r}")
        if self.seconds < 0 or self.episodes < 1 or self.queue_frames < 1:
            raise ValueError("seconds must be >= 0, episodes and queue_frames >= 1")


# -- sources ---------------------------------------------------------------------------------

class Source:
    """Frames with capture time stamps: ``next_frame()`` returns (t_ns, rgb) or None at the end."""

    width: int
    height: int
    fps: float
    name: str

    def next_frame(self) -> tuple[int, np.ndarray] | None:
        raise NotImplementedError

    def close(self) -> None:
        pass


class CameraSource(Source):
    """A UVC/V4L2 camera through OpenCV (device index or ``/dev/videoN``)."""

    def __init__(self, device: int | str, config: CaptureConfig):
        backend = cv2.CAP_V4L2 if sys.platform.startswith("linux") else cv2.CAP_ANY
        self.name = str(device)
        self._cap = cv2.VideoCapture(device, backend)
        if not self._cap.isOpened():
            raise FvlaError(f"cannot open camera {device}: no such device, or it is in use; "
                            "list devices with `v4l2-ctl --list-devices`")
        self._cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*config.fourcc))
        if config.width and config.height:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, config.width)
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, config.height)
        if config.fps:
            self._cap.set(cv2.CAP_PROP_FPS, config.fps)
        self.width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.fps = float(self._cap.get(cv2.CAP_PROP_FPS)) or 30.0
        if config.width and (self.width, self.height) != (config.width, config.height):
            raise FvlaError(f"camera {device} gives {self.width}x{self.height}, not the requested "
                            f"{config.width}x{config.height}; ask for a mode it lists "
                            "(`v4l2-ctl --list-formats-ext`)")

    def next_frame(self) -> tuple[int, np.ndarray] | None:
        if not self._cap.grab():
            return None
        t_ns = time.time_ns()  # before decoding the MJPG, as close to the exposure as we get
        ok, bgr = self._cap.retrieve()
        if not ok:
            return None
        return t_ns, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self._cap.release()


class FileSource(Source):
    """A video file or an image folder standing in for the camera. Time stamps are the wall
    clock at the start plus the file's own times, so the spacing is the file's."""

    def __init__(self, path: Path, config: CaptureConfig):
        self.name = str(path)
        self._realtime = config.realtime
        if path.is_dir():
            images = image_files(path)
            if not images:
                raise FvlaError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) to stand in for a camera")
            self.fps = config.fps or 30.0
            first = cv2.imread(str(images[0]), cv2.IMREAD_COLOR)
            self.height, self.width = first.shape[:2]
            self._frames = self._images(images)
        else:
            reader = FrameReader(path)
            self.fps, self.width, self.height = reader.fps or 30.0, reader.width, reader.height
            self._frames = ((f.t_ns, f.image) for f in reader)
        self._t0_file: int | None = None
        self._t0_wall = 0

    def _images(self, images: list[Path]) -> Iterator[tuple[int, np.ndarray]]:
        for k, p in enumerate(images):
            bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if bgr is None:
                raise FvlaError(f"{p}: not an image OpenCV reads")
            if bgr.shape[:2] != (self.height, self.width):
                raise FvlaError(f"{p}: {bgr.shape[1]}x{bgr.shape[0]}, unlike the first image "
                                f"({self.width}x{self.height})")
            yield int(round(k * 1e9 / self.fps)), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def next_frame(self) -> tuple[int, np.ndarray] | None:
        item = next(self._frames, None)
        if item is None:
            return None
        t_file, rgb = item
        if self._t0_file is None:
            self._t0_file, self._t0_wall = t_file, time.time_ns()
        t_ns = self._t0_wall + (t_file - self._t0_file)
        if self._realtime:
            wait = (t_ns - time.time_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
        return t_ns, rgb


def open_source(spec: str, config: CaptureConfig) -> Source:
    """A device index (``0``), a device path (``/dev/video2``), a video file or an image folder."""
    if re.fullmatch(r"\d+", spec):
        return CameraSource(int(spec), config)
    if spec.startswith("/dev/"):
        return CameraSource(spec, config)
    path = Path(spec)
    if path.is_dir() or (path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES):
        return FileSource(path, config)
    raise FvlaError(f"{spec}: not a camera (index or /dev/video path), a video file "
                    f"({', '.join(VIDEO_SUFFIXES)}) or an image folder")


# -- the encoder thread ----------------------------------------------------------------------

class EpisodeRecorder:
    """Encodes one episode on a thread; ``push`` never blocks (a full queue drops the frame)."""

    def __init__(self, path: Path, width: int, height: int, fps: float, config: CaptureConfig):
        self.path = path
        self.frames = 0
        self.dropped = 0
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_frames)
        self._writer = VideoWriter(path, width, height, fps, crf=config.crf, preset=config.preset)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"encode {path.name}")
        self._thread.start()

    def _run(self) -> None:
        try:
            while (item := self._queue.get()) is not None:
                self._writer.write(item[1], item[0])
        except BaseException as exc:  # reported by finish(), on the caller's thread
            self._error = exc

    def push(self, t_ns: int, rgb: np.ndarray) -> None:
        try:
            self._queue.put_nowait((t_ns, rgb))
            self.frames += 1
        except queue.Full:
            self.dropped += 1

    def finish(self, keep: bool = True) -> None:
        self._queue.put(None)
        self._thread.join()
        if self._error is not None or not keep or self.frames == 0:
            self._writer.abort()
            if self._error is not None:
                raise FvlaError(f"{self.path}: encoding failed: {self._error}")
        else:
            self._writer.close()


# -- keys and the status line ------------------------------------------------------------------

class TerminalKeys:
    """Single key presses from a terminal, read on a thread (no Enter needed)."""

    def __init__(self) -> None:
        import termios
        import tty
        self._keys: queue.Queue = queue.Queue()
        self._fd = sys.stdin.fileno()
        self._saved = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while True:
            ch = sys.stdin.read(1)
            if not ch:
                return
            self._keys.put(ch)

    def __call__(self) -> str | None:
        try:
            return self._keys.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        import termios
        termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)


class Preview:
    """A live window when OpenCV has a GUI backend and there is a display, else nothing."""

    def __init__(self, enabled: bool) -> None:
        self.shown = False
        if not enabled:
            return
        try:
            cv2.namedWindow("fvla-collect record", cv2.WINDOW_NORMAL)
            self.shown = True
        except cv2.error:
            pass  # headless OpenCV or no display: the terminal line does the job

    def show(self, rgb: np.ndarray, recording: bool) -> str | None:
        if not self.shown:
            return None
        small = cv2.resize(rgb, (640, int(640 * rgb.shape[0] / rgb.shape[1])))
        bgr = cv2.cvtColor(small, cv2.COLOR_RGB2BGR)
        if recording:
            cv2.circle(bgr, (20, 20), 8, (0, 0, 255), -1)
        cv2.imshow("fvla-collect record", bgr)
        key = cv2.waitKey(1) & 0xFF
        return None if key == 255 else chr(key)

    def close(self) -> None:
        if self.shown:
            cv2.destroyAllWindows()


# -- recording ---------------------------------------------------------------------------------

def next_episode_names(out: Path, n: int) -> Iterator[str]:
    """ep000, ep001, ... skipping names whose video already exists."""
    taken = {p.stem for p in out.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES} if out.exists() else set()
    k = 0
    while n > 0:
        name = f"ep{k:03d}"
        if name not in taken:
            n -= 1
            yield name
        k += 1


def append_episode_rows(out: Path, rows: list[tuple[str, str, str]]) -> None:
    path = out / "episodes.csv"
    existing: list[list[str]] = []
    if path.exists():
        with open(path, newline="") as f:
            existing = [[r.get("episode", ""), r.get("instruction", ""), r.get("domain", "")]
                        for r in csv.DictReader(f)]
    write_csv_atomic(path, ["episode", "instruction", "domain"], existing + [list(r) for r in rows])


def record(source: Source, out: str | Path, config: CaptureConfig = CaptureConfig(),
           keys: Callable[[], str | None] | None = None,
           status: Callable[[str], None] = lambda line: None) -> list[dict]:
    """Record episodes from ``source`` into the raw folder ``out``; one dict per episode
    written (name, frames, dropped, seconds). With ``config.seconds`` 0, ``keys`` drives it:
    space starts and stops an episode, q ends the session."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if (source.width % 2) or (source.height % 2):
        raise FvlaError(f"{source.name} gives {source.width}x{source.height}; H.264 needs even sizes")
    if config.seconds == 0 and keys is None:
        raise FvlaError("no keyboard to start and stop episodes: give --seconds for fixed-length episodes")
    names = next_episode_names(out, 10**6 if config.seconds == 0 else config.episodes)
    preview = Preview(config.preview)
    done: list[dict] = []
    current: EpisodeRecorder | None = None
    started_ns = 0
    last_status = 0.0
    seen = 0

    def stop(keep: bool = True) -> None:
        nonlocal current
        if current is None:
            return
        current.finish(keep)
        if keep and current.frames:
            done.append({"episode": current.path.stem, "frames": current.frames,
                         "dropped": current.dropped, "seconds": round((last_ns - started_ns) / 1e9, 3)})
            append_episode_rows(out, [(current.path.stem, config.instruction, config.domain)])
            status(f"saved {current.path.name}: {current.frames} frames, {current.dropped} dropped")
        current = None

    last_ns = 0
    try:
        if config.seconds > 0:
            name = next(names, None)
            current = EpisodeRecorder(out / f"{name}.mp4", source.width, source.height, source.fps, config)
        while True:
            item = source.next_frame()
            if item is None:
                break
            t_ns, rgb = item
            seen += 1
            if current is not None and started_ns == 0:
                started_ns = t_ns
            if current is not None and config.seconds > 0 and t_ns - started_ns >= config.seconds * 1e9:
                stop()
                name = next(names, None)
                if name is None:
                    break
                current = EpisodeRecorder(out / f"{name}.mp4", source.width, source.height, source.fps, config)
                started_ns = t_ns
            if current is not None:
                current.push(t_ns, rgb)
                last_ns = t_ns
            key = preview.show(rgb, current is not None) or (keys() if keys else None)
            if key in ("q", "Q", "\x1b"):
                break
            if key == " " and config.seconds == 0:
                if current is None:
                    current = EpisodeRecorder(out / f"{next(names)}.mp4", source.width, source.height,
                                              source.fps, config)
                    started_ns = t_ns
                else:
                    stop()
            now = time.monotonic()
            if now - last_status >= 1.0:
                last_status = now
                state = (f"recording {current.path.stem} {(t_ns - started_ns) / 1e9:5.1f} s, "
                         f"{current.frames} frames, {current.dropped} dropped") if current else "waiting (space starts)"
                status(f"{source.name}: {seen} frames seen; {state}")
        stop()
    except BaseException:
        stop(keep=False)  # nothing half-written: an interrupted episode is discarded
        raise
    finally:
        preview.close()
        source.close()
    return done
