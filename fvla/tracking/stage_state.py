"""A per-episode stage's record of what it last did (``WORK/<episode>/<stage>.json``): the
fingerprint of its inputs and its summary. Written last, after the stage's files, and removed
before they are rewritten, so an interrupted run is redone and an unchanged one is skipped.
:func:`run_episodes` is the batch loop every per-episode stage shares."""

from __future__ import annotations

import fnmatch
import json
import time
from pathlib import Path
from typing import Callable, Collection, Iterable

from fvla.collect.ingest import EpisodeRecord, episode_dir, read_index
from fvla.collect.raw import DOMAINS
from fvla.errors import FvlaError
from fvla.executor import Executor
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
                 key_of: Callable[[EpisodeRecord, Path], str], job: Callable[..., dict], args: tuple,
                 describe: Callable[[dict], str], log: Callable[[str], None],
                 executor: Executor | None = None, domains: Collection[str] = DOMAINS) -> tuple[dict, list[dict]]:
    """Run ``job(work, record, *args)`` (a module-level function, so that a process pool or Ray
    can run it) on every ingested episode of ``work`` matching ``episodes`` and of one of
    ``domains`` whose outputs (``files``) are not up to date with ``key_of``'s fingerprint; an
    episode whose fingerprint or processing raises FvlaError is reported and skipped. An episode
    is recorded as done once its job has returned, here, so an interrupted run redoes exactly
    what it did not finish. Returns the run's summary and the summaries of the episodes done."""
    started = time.perf_counter()
    matching = [r for r in read_index(work) if fnmatch.fnmatch(r.episode, episodes)]
    if not matching:
        raise FvlaError(f"{work}: no ingested episode matches {episodes!r}")
    records = [r for r in matching if r.domain in domains]
    files = tuple(files)
    done: dict[str, dict] = {}
    unchanged, failed, keys, jobs = 0, {}, {}, {}
    for rec in records:
        folder = episode_dir(work, rec.episode)
        try:
            key = key_of(rec, folder)
        except FvlaError as exc:
            failed[rec.episode] = str(exc)
            log(f"  {rec.episode}: failed: {exc}")
            continue
        if up_to_date(folder, stage, key, files):
            unchanged += 1
            continue
        forget(folder, stage)
        keys[rec.episode] = key
        jobs[rec.episode] = (str(work), rec, *args)
    executor = executor or Executor()
    for n, (episode, outcome) in enumerate(executor.map(job, jobs), 1):
        if isinstance(outcome, FvlaError):
            failed[episode] = str(outcome)
            log(f"  {episode}: failed: {outcome}")
            continue
        record(episode_dir(work, episode), stage, keys[episode], outcome)
        done[episode] = outcome
        log(f"[{n}/{len(jobs)}] {episode}: {describe(outcome)}")
    failed = dict(sorted(failed.items()))  # the order episodes finished in is the executor's
    done_list = [done[e] for e in jobs if e in done]
    return ({"episodes": len(records), "done": len(done), "unchanged": unchanged, "failed": len(failed),
             "failures": failed, "other_domains": len(matching) - len(records), "executor": executor.name,
             "seconds": round(time.perf_counter() - started, 2)}, done_list)
