"""A per-episode stage's record of what it last did (``WORK/<episode>/<stage>.json``): the
fingerprint of its inputs and its summary. Written last, after the stage's files, and removed
before they are rewritten, so an interrupted run is redone and an unchanged one is skipped.
:func:`run_episodes` is the batch loop every per-episode stage shares."""

from __future__ import annotations

import fnmatch
import json
import time
from pathlib import Path
from typing import Callable, Iterable

from fvla.collect.ingest import EpisodeRecord, episode_dir, read_index
from fvla.errors import FvlaError
from fvla.files import write_text_atomic


def fingerprint_of(folder: Path, stage: str) -> str | None:
    try:
        return json.loads((folder / f"{stage}.json").read_text())["fingerprint"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def up_to_date(folder: Path, stage: str, key: str, files: Iterable[str]) -> bool:
    return fingerprint_of(folder, stage) == key and all((folder / f).exists() for f in files)


def forget(folder: Path, stage: str) -> None:
    (folder / f"{stage}.json").unlink(missing_ok=True)


def record(folder: Path, stage: str, key: str, summary: dict) -> None:
    write_text_atomic(folder / f"{stage}.json", json.dumps({"fingerprint": key, "summary": summary}, indent=1) + "\n")


def run_episodes(work: Path, stage: str, episodes: str, files: Iterable[str],
                 key_of: Callable[[EpisodeRecord, Path], str], process: Callable[[EpisodeRecord, Path], dict],
                 describe: Callable[[dict], str], log: Callable[[str], None]) -> tuple[dict, list[dict]]:
    """Run ``process`` on every ingested episode of ``work`` matching ``episodes`` whose
    outputs (``files``) are not up to date with ``key_of``'s fingerprint; an episode whose
    fingerprint or processing raises FvlaError is reported and skipped. Returns the run's
    summary and the summaries of the episodes done."""
    started = time.perf_counter()
    records = [r for r in read_index(work) if fnmatch.fnmatch(r.episode, episodes)]
    if not records:
        raise FvlaError(f"{work}: no ingested episode matches {episodes!r}")
    files = tuple(files)
    done: list[dict] = []
    unchanged, failed = 0, {}
    for n, rec in enumerate(records, 1):
        folder = episode_dir(work, rec.episode)
        try:
            key = key_of(rec, folder)
            if up_to_date(folder, stage, key, files):
                unchanged += 1
                continue
            forget(folder, stage)
            summary = process(rec, folder)
        except FvlaError as exc:
            failed[rec.episode] = str(exc)
            log(f"  {rec.episode}: failed: {exc}")
            continue
        record(folder, stage, key, summary)
        done.append(summary)
        log(f"[{n}/{len(records)}] {rec.episode}: {describe(summary)}")
    return ({"episodes": len(records), "done": len(done), "unchanged": unchanged, "failed": len(failed),
             "failures": failed, "seconds": round(time.perf_counter() - started, 2)}, done)
