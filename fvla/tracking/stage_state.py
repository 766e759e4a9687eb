"""A per-episode stage's record of what it last did (``WORK/<episode>/<stage>.json``): the
fingerprint of its inputs and its summary. Written last, after the stage's files, and removed
before they are rewritten, so an interrupted run is redone and an unchanged one is skipped."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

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
