"""``fvla-collect ingest RAW --out WORK``: index a raw folder's episodes, validated.

For every video (the rule for nested folders is in :mod:`fvla.collect.raw`) ingest decodes every
frame once, checks it against the camera and its sidecars, and writes

- ``WORK/<episode>/episode.json``: the episode's record (below) and what was found wrong;
- ``WORK/<episode>/frames.csv``: ``frame,t_ns`` for every usable frame, the time stamps every
  later stage reads (the raw ``<stem>.frames.csv`` when there is one, else the container's
  presentation times);
- ``WORK/episodes.csv``: the index, one row per usable episode;
- ``WORK/ingest.json``: the last run's report, including the videos it skipped and why.

Re-running is incremental: a video whose size, modification time and sidecars are unchanged is
not opened again; one whose bytes changed (a new content hash) is indexed again.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np

from fvla.calibrate.camera import FisheyeCamera, load_camera
from fvla.collect.raw import DOMAINS, RawScan, RawVideo, read_episodes_csv, read_frames_csv, scan_raw
from fvla.collect.reader import FrameReader, probe_video
from fvla.collect.recording import read_robot_recording
from fvla.errors import FvlaError
from fvla.executor import Executor
from fvla.files import write_text_atomic

INDEX_COLUMNS = ("episode", "source", "sha256", "frames", "fps", "duration_s", "width", "height",
                 "codec", "instruction", "domain", "status", "dropped_frames", "robot_log")
STATE_VERSION = 1


@dataclass(frozen=True)
class IngestConfig:
    instruction: str = ""  # for videos that episodes.csv does not describe
    domain: str = "human"  # likewise; a video with an .mcap beside it is a robot episode
    drop_gap_periods: float = 1.5  # a gap longer than this many frame periods drops frames

    def __post_init__(self) -> None:
        if self.domain not in DOMAINS:
            raise ValueError(f"domain must be one of {DOMAINS}, got {self.domain!r}")
        if self.drop_gap_periods <= 1.0:
            raise ValueError(f"drop_gap_periods must exceed 1, got {self.drop_gap_periods}")


@dataclass(frozen=True)
class EpisodeRecord:
    """One ingested episode, as ``episode.json`` holds it."""

    episode: str
    source: str  # the video's path relative to RAW
    sha256: str
    frames: int  # usable frames (all of them unless the video is truncated)
    fps: float  # from the time stamps: 1 / median frame period
    duration_s: float
    width: int
    height: int
    codec: str
    instruction: str
    domain: str
    status: str  # "ok" or "truncated" (frames after a decoding error are dropped)
    stamps_from: str  # "frames.csv" or "container"
    t_start_ns: int
    t_end_ns: int
    dropped_frames: int  # frames missing inside gaps longer than drop_gap_periods
    drops: list[list[int]]  # [frame before the gap, frames missing] per gap
    robot_log: str  # the .mcap's path relative to RAW, or ""
    notes: list[str]  # everything a user should know about this episode
    camera: str  # the camera.json it was checked against, or ""

    def index_row(self) -> dict:
        return {k: getattr(self, k) for k in INDEX_COLUMNS}


@dataclass
class IngestReport:
    indexed: list[str] = field(default_factory=list)  # new or changed, processed this run
    unchanged: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)  # source -> reason
    removed: list[str] = field(default_factory=list)  # indexed before, gone from RAW now
    ignored: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # about the folder, not one episode

    def summary(self, records: dict[str, EpisodeRecord], seconds: float) -> dict:
        return {"episodes": len(records), "indexed": len(self.indexed),
                "unchanged": len(self.unchanged), "skipped": len(self.skipped),
                "removed": len(self.removed), "ignored": len(self.ignored),
                "frames": sum(r.frames for r in records.values()),
                "dropped_frames": sum(r.dropped_frames for r in records.values()),
                "seconds": round(seconds, 2)}


def sha256_file(path: Path, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


# -- checks on one episode --------------------------------------------------------------------

def check_stamps(stamps_ns: np.ndarray, what: str) -> None:
    """Time stamps must rise strictly: raise naming the first frames where they do not."""
    step = np.diff(stamps_ns)
    bad = np.flatnonzero(step <= 0)
    if len(bad):
        k = int(bad[0]) + 1
        verb = "repeat" if step[bad[0]] == 0 else "go backwards"
        more = f" (and at {len(bad) - 1} more frames)" if len(bad) > 1 else ""
        raise FvlaError(f"time stamps {verb} at frame {k}: t_ns {stamps_ns[k]} after "
                        f"{stamps_ns[k - 1]}{more}; fix {what} or re-record")


def find_drops(stamps_ns: np.ndarray, gap_periods: float) -> tuple[float, list[list[int]]]:
    """The nominal frame period (median step) and, per gap longer than ``gap_periods``
    periods, [frame before the gap, frames missing in it]."""
    step = np.diff(stamps_ns).astype(np.float64)
    if not len(step):
        return 0.0, []
    period = float(np.median(step))
    gaps = np.flatnonzero(step > gap_periods * period)
    return period, [[int(k), int(round(step[k] / period)) - 1] for k in gaps]


def _camera_for(video: RawVideo, raw: Path, camera: FisheyeCamera | None,
                camera_path: Path | None) -> tuple[FisheyeCamera | None, str]:
    """The given camera, else the nearest camera.json from the video's folder up to RAW."""
    if camera is not None:
        return camera, str(camera_path or "")
    folder = video.session
    while True:
        candidate = folder / "camera.json"
        if candidate.exists():
            return load_camera(candidate), candidate.relative_to(raw).as_posix()
        if folder == raw:
            return None, ""
        folder = folder.parent


def index_episode(video: RawVideo, raw: Path, sha: str, info_instruction: str, info_domain: str,
                  camera: FisheyeCamera | None, camera_name: str,
                  config: IngestConfig) -> tuple[EpisodeRecord, np.ndarray]:
    """Decode and check one video; its record and usable stamps, or FvlaError saying why it
    cannot be used."""
    probe = probe_video(video.video)
    if probe.frames == 0:
        raise FvlaError(f"no frame decodes ({probe.error or 'empty video'}); re-export or re-record it")
    if camera is not None and (probe.width, probe.height) != (camera.width, camera.height):
        raise FvlaError(f"the video is {probe.width}x{probe.height} but {camera_name or 'camera.json'} "
                        f"was calibrated at {camera.width}x{camera.height}; give the camera.json "
                        "of the camera that recorded it")
    notes: list[str] = []
    usable = probe.frames
    status = "ok"
    if probe.error:
        status = "truncated"
        notes.append(f"truncated: {probe.error}; keeping frames 0..{usable - 1}")
    elif probe.declared_frames > usable:
        status = "truncated"
        notes.append(f"truncated: the container declares {probe.declared_frames} frames, "
                     f"{usable} decode; keeping frames 0..{usable - 1}")
    if video.frames_csv is not None:
        stamps = read_frames_csv(video.frames_csv)
        stamps_from = "frames.csv"
        if len(stamps) < usable:
            raise FvlaError(f"{video.frames_csv.name} lists {len(stamps)} time stamps for "
                            f"{usable} frames; it belongs to another recording?")
        if len(stamps) > usable:
            if status == "ok":
                status = "truncated"
                notes.append(f"truncated: {video.frames_csv.name} lists {len(stamps)} frames, the "
                             f"video holds {usable}; keeping frames 0..{usable - 1}")
            stamps = stamps[:usable]
        check_stamps(stamps, video.frames_csv.name)
    else:
        stamps = probe.pts_ns[:usable]
        stamps_from = "container"
        notes.append("no frames.csv: time stamps from the container's presentation times")
        check_stamps(stamps, "the container's time stamps (re-mux the video)")
    period_ns, drops = find_drops(stamps, config.drop_gap_periods)
    dropped = sum(n for _, n in drops)
    if drops:
        listed = ", ".join(f"{n} after frame {k}" for k, n in drops[:5])
        notes.append(f"{dropped} dropped frame(s) in {len(drops)} gap(s): {listed}"
                     + (" ..." if len(drops) > 5 else ""))
    fps = 1e9 / period_ns if period_ns else probe.fps
    domain = info_domain or ("robot" if video.robot_log is not None else config.domain)
    robot_log = ""
    if video.robot_log is not None:
        robot_log = video.robot_log.relative_to(raw).as_posix()
        notes.extend(_check_robot_log(video.robot_log, stamps))
    elif domain == "robot":
        notes.append(f"robot episode without {Path(video.video.stem).name}.mcap: no end-effector poses")
    record = EpisodeRecord(
        episode=video.episode, source=video.video.relative_to(raw).as_posix(), sha256=sha,
        frames=usable, fps=round(fps, 4), duration_s=round((stamps[-1] - stamps[0]) / 1e9 + (period_ns / 1e9), 4),
        width=probe.width, height=probe.height, codec=probe.codec,
        instruction=info_instruction or config.instruction, domain=domain, status=status,
        stamps_from=stamps_from, t_start_ns=int(stamps[0]), t_end_ns=int(stamps[-1]),
        dropped_frames=dropped, drops=drops, robot_log=robot_log, notes=notes, camera=camera_name)
    return record, stamps


def _check_robot_log(path: Path, stamps: np.ndarray) -> list[str]:
    try:
        recording = read_robot_recording(path)
    except FvlaError as exc:
        return [f"robot log unusable: {exc}"]
    notes = []
    if not recording.complete:
        notes.append(f"{path.name} is an unfinished recording: {recording.messages} messages "
                     "up to its last complete chunk")
    for arm in recording.arms:
        t = recording.poses[arm].t_ns
        if len(t) and (t[-1] < stamps[0] or t[0] > stamps[-1]):
            notes.append(f"{path.name}: arm {arm}'s poses do not overlap the video in time; "
                         "are they on the camera's clock?")
    return notes


# -- the folder -------------------------------------------------------------------------------

def _fingerprint(video: RawVideo, info: tuple[str, str], camera_name: str,
                 camera: FisheyeCamera | None, config: IngestConfig) -> dict:
    """What, besides the video's bytes, the record depends on."""
    stat = video.video.stat()
    return {
        "size": stat.st_size, "mtime_ns": stat.st_mtime_ns,
        "frames_csv": sha256_file(video.frames_csv) if video.frames_csv else "",
        "robot_log": sha256_file(video.robot_log) if video.robot_log else "",
        "episodes_csv": list(info), "camera": camera_name,
        "camera_size": [camera.width, camera.height] if camera else None,
        "config": asdict(config), "version": STATE_VERSION,
    }


def _same_but_stat(a: dict, b: dict) -> bool:
    keys = set(a) | set(b)
    return all(a.get(k) == b.get(k) for k in keys - {"size", "mtime_ns"})


def episode_dir(work: Path, episode: str) -> Path:
    return work.joinpath(*episode.split("/"))


def load_record(work: Path, episode: str) -> EpisodeRecord:
    path = episode_dir(work, episode) / "episode.json"
    try:
        data = json.loads(path.read_text())
        return EpisodeRecord(**{f.name: data["record"][f.name] for f in fields(EpisodeRecord)})
    except (OSError, ValueError, KeyError, TypeError):
        raise FvlaError(f"{path}: missing or not written by this version; re-run "
                        "fvla-collect ingest") from None


def ingest_job(video: RawVideo, raw: Path, instruction: str, domain: str, camera: FisheyeCamera | None,
               camera_name: str, config: IngestConfig, work: Path, fingerprint: dict) -> dict:
    """One video, hashed, decoded, checked and written (in a worker: everything comes as
    arguments): ``{"sha256", "record"}``, or ``{"sha256", "reason"}`` when it cannot be used."""
    sha = sha256_file(video.video)
    try:
        record, stamps = index_episode(video, raw, sha, instruction, domain, camera, camera_name, config)
    except FvlaError as exc:
        return {"sha256": sha, "reason": str(exc)}
    _write_episode(work, record, stamps, {"fingerprint": fingerprint, "sha256": sha})
    return {"sha256": sha, "record": record}


def ingest(raw: str | Path, work: str | Path, camera: FisheyeCamera | None = None,
           config: IngestConfig = IngestConfig(), camera_path: Path | None = None,
           log: Callable[[str], None] = lambda message: None, executor: Executor | None = None) -> dict:
    """Index ``raw`` into ``work`` (the videos on ``executor``; in this process by default);
    returns the summary (also the end of ``ingest.json``)."""
    started = time.perf_counter()
    raw, work = Path(raw), Path(work)
    if raw.resolve() == work.resolve():
        raise FvlaError(f"--out {work} is the raw folder itself; give a separate work folder")
    scan: RawScan = scan_raw(raw, work)
    report = IngestReport(ignored=list(scan.ignored))
    for message in scan.duplicates:
        source, reason = message.split(": ", 1)
        report.skipped[source] = reason
    state_path = work / "ingest.json"
    previous = _read_state(state_path)
    infos = _session_infos(scan, raw, report)
    records: dict[str, EpisodeRecord] = {}
    state_episodes: dict[str, dict] = {}
    state_skipped: dict[str, dict] = {}
    jobs: dict[str, tuple] = {}
    for video in scan.videos:
        source = video.video.relative_to(raw).as_posix()
        try:
            info = infos.get(video.session, {}).get(video.video.stem)
            instruction, domain = (info.instruction, info.domain) if info else ("", "")
            cam, camera_name = _camera_for(video, raw, camera, camera_path)
            fingerprint = _fingerprint(video, (instruction, domain), camera_name, cam, config)
        except FvlaError as exc:
            report.skipped[source] = str(exc)
            log(f"skip {source}: {exc}")
            continue
        before = (previous.get("episodes", {}).get(video.episode) or previous.get("skipped", {}).get(source)
                  or _written_before(work, video.episode))
        outcome = _up_to_date(before, fingerprint, video, work)
        if outcome is not None:
            kind, payload = outcome
            if kind == "episode":
                records[video.episode] = payload
                state_episodes[video.episode] = {**before, "fingerprint": fingerprint}
                report.unchanged.append(video.episode)
            else:
                report.skipped[source] = payload + " (unchanged since the last run)"
                state_skipped[source] = {**before, "fingerprint": fingerprint}
                log(f"skip {source}: {report.skipped[source]}")
            continue
        jobs[video.episode] = (video, raw, instruction, domain, cam, camera_name, config, work, fingerprint)
    sources = {v.episode: v.video.relative_to(raw).as_posix() for v in scan.videos}
    results: dict[str, dict] = {}
    for n, (episode, outcome) in enumerate((executor or Executor()).map(ingest_job, jobs), 1):
        if isinstance(outcome, FvlaError):  # the worker died: nothing was written, and nothing recorded
            outcome = {"reason": str(outcome)}
        results[episode] = outcome
        if "record" in outcome:
            record = outcome["record"]
            detail = "; ".join(record.notes)
            log(f"[{n}/{len(jobs)}] {episode}: {record.frames} frames, {record.fps:g} fps, {record.duration_s:g} s, "
                f"{record.domain}" + (f" ({detail})" if detail else ""))
        else:
            log(f"[{n}/{len(jobs)}] skip {sources[episode]}: {outcome['reason']}")
    for episode, (*_, fingerprint) in jobs.items():  # in the scan's order, whoever finished first
        outcome = results[episode]
        if "record" in outcome:
            records[episode] = outcome["record"]
            state_episodes[episode] = {"fingerprint": fingerprint, "sha256": outcome["sha256"]}
            report.indexed.append(episode)
        else:
            report.skipped[sources[episode]] = outcome["reason"]
            if "sha256" in outcome:
                state_skipped[sources[episode]] = {"fingerprint": fingerprint, "sha256": outcome["sha256"],
                                                   "reason": outcome["reason"]}
    report.removed = sorted(set(previous.get("episodes", {})) - {v.episode for v in scan.videos})
    _write_index(work, records)
    summary = report.summary(records, time.perf_counter() - started)
    state = {"version": STATE_VERSION, "raw": str(raw.resolve()), "episodes": state_episodes,
             "skipped": state_skipped, "report": asdict(report), "summary": summary}
    write_text_atomic(state_path, json.dumps(state, indent=1) + "\n")
    return summary


def _read_state(path: Path) -> dict:
    if not path.exists():
        return {}
    try:
        state = json.loads(path.read_text())
    except ValueError:
        return {}  # a damaged state only costs a full re-run
    return state if state.get("version") == STATE_VERSION else {}


def _up_to_date(before: dict | None, fingerprint: dict, video: RawVideo,
                work: Path) -> tuple[str, object] | None:
    """("episode", record) or ("skipped", reason) when nothing the result depends on changed;
    a changed size or time stamp alone triggers a re-hash, and equal bytes still count."""
    if not before or not _same_but_stat(before.get("fingerprint", {}), fingerprint):
        return None
    old = before["fingerprint"]
    if (old.get("size"), old.get("mtime_ns")) != (fingerprint["size"], fingerprint["mtime_ns"]):
        if sha256_file(video.video) != before.get("sha256"):
            return None
    if "reason" in before:
        return "skipped", before["reason"]
    try:
        record = load_record(work, video.episode)
    except FvlaError:
        return None
    if not (episode_dir(work, video.episode) / "frames.csv").exists():
        return None
    return "episode", record


def _session_infos(scan: RawScan, raw: Path, report: IngestReport) -> dict[Path, dict]:
    """Each session's episodes.csv, with rows naming no video and videos it misses noted."""
    infos: dict[Path, dict] = {}
    sessions = sorted({v.session for v in scan.videos})
    for session in sessions:
        path = session / "episodes.csv"
        if not path.exists():
            continue
        rel = path.relative_to(raw).as_posix()
        try:
            info = read_episodes_csv(path)
        except FvlaError as exc:
            report.notes.append(f"{exc}; using the defaults for its videos")
            continue
        infos[session] = info
        stems = {v.video.stem for v in scan.videos if v.session == session}
        for stem in sorted(set(info) - stems):
            report.notes.append(f"{rel}: row {stem!r} names no video in {session.relative_to(raw).as_posix() or '.'}")
        for stem in sorted(stems - set(info)):
            report.notes.append(f"{rel}: no row for {stem}; it gets the default instruction and domain")
    return infos


def _write_episode(work: Path, record: EpisodeRecord, stamps: np.ndarray, state: dict) -> None:
    """frames.csv, then episode.json with the record and the ingest state it was made under (so a
    run killed before ingest.json was written still knows this episode is done)."""
    folder = episode_dir(work, record.episode)
    rows = "".join(f"{k},{t}\n" for k, t in enumerate(stamps.tolist()))
    write_text_atomic(folder / "frames.csv", "frame,t_ns\n" + rows)
    write_text_atomic(folder / "episode.json", json.dumps({"record": asdict(record), "ingest": state}, indent=1) + "\n")


def _written_before(work: Path, episode: str) -> dict | None:
    """The ingest state an episode's own episode.json holds (None if it holds none)."""
    try:
        return json.loads((episode_dir(work, episode) / "episode.json").read_text()).get("ingest")
    except (OSError, ValueError, AttributeError):
        return None


def _write_index(work: Path, records: dict[str, EpisodeRecord]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=INDEX_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for episode in sorted(records):
        writer.writerow(records[episode].index_row())
    write_text_atomic(work / "episodes.csv", buf.getvalue())


# -- what later stages use ----------------------------------------------------------------------

def read_index(work: str | Path) -> list[EpisodeRecord]:
    """The ingested episodes of a work folder, in id order."""
    work = Path(work)
    path = work / "episodes.csv"
    if not path.exists():
        raise FvlaError(f"{work}: not an ingested work folder (no episodes.csv); run "
                        "fvla-collect ingest RAW --out WORK first")
    with open(path, newline="") as f:
        return [load_record(work, row["episode"]) for row in csv.DictReader(f)]


def raw_folder(work: str | Path) -> Path:
    """The raw folder a work folder was ingested from (``ingest.json`` records it)."""
    work = Path(work)
    try:
        return Path(json.loads((work / "ingest.json").read_text())["raw"])
    except (OSError, ValueError, KeyError):
        raise FvlaError(f"{work}: no ingest.json; run fvla-collect ingest (or fvla-dataset run) first") from None


def open_episode(work: str | Path, episode: str, colour: str = "rgb", raw: str | Path | None = None) -> FrameReader:
    """A frame reader over an ingested episode's usable frames, with its time stamps."""
    work = Path(work)
    record = load_record(work, episode)
    stamps = read_frames_csv(episode_dir(work, episode) / "frames.csv")
    raw = Path(raw) if raw is not None else raw_folder(work)
    return FrameReader(raw / record.source, colour, stamps_ns=stamps)
