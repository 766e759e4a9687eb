"""Atomic file writes (readers see the old file or the whole new one, never half of it), CSV
files read back with their columns checked, and JSON files read with one-line errors."""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Iterable, Sequence

from fvla.errors import FvlaError

# The process's umask (read once: setting it is the only way to read it), so that staged files
# end with the mode a plain open() gives: mkstemp's 0600 and mkdtemp's 0700 would hide a lab's
# tracks and datasets from everyone but their writer.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def temp_file_beside(path: Path, suffix: str = ".tmp") -> tuple[int, str]:
    """A new hidden temporary file in ``path``'s folder, to be renamed onto ``path``: its open
    descriptor and name, with the mode ``open`` would give it."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.fchmod(fd, 0o666 & ~_UMASK)
    return fd, tmp


def temp_dir_beside(path: Path) -> Path:
    """A new hidden temporary folder beside ``path``, to be renamed onto it, with the mode
    ``mkdir`` would give it."""
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    tmp.chmod(0o777 & ~_UMASK)
    return tmp


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to a temporary file beside ``path``, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_file_beside(path)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def write_csv_atomic(path: str | Path, columns: Sequence[str], rows: Iterable[Sequence]) -> None:
    """A CSV file with a header row, quoted as the csv module does, written atomically."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows(rows)
    write_text_atomic(path, buf.getvalue())


class CommitOnSuccess:
    """For writers that stage their output: ``with`` commits (``close``) when the block ends
    cleanly and discards (``abort``) when it raises, so nothing half-written is left."""

    def close(self) -> None:
        raise NotImplementedError

    def abort(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def read_csv_rows(path: str | Path, columns: Sequence[str], kind: str, if_missing: str) -> list[dict[str, str]]:
    """The rows of a CSV file that must have ``columns`` (a ``kind`` such as "track.csv");
    ``if_missing`` ends the message when the file does not exist (what to run first)."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in columns if c not in (reader.fieldnames or [])]
            if missing:
                raise FvlaError(f"{path}: not a {kind}, missing column(s) {', '.join(missing)}")
            return list(reader)
    except FileNotFoundError:
        raise FvlaError(f"{path}: no such file; {if_missing}") from None
    except UnicodeDecodeError:
        raise FvlaError(f"{path}: not a text CSV file") from None


def read_json(path: str | Path, if_missing: str):
    """A JSON file's contents; ``if_missing`` is the whole message when it does not exist (what
    the file is and how to make it), and text that is not JSON says where it breaks."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FvlaError(if_missing) from None
    except UnicodeDecodeError:
        raise FvlaError(f"{path}: not a text file, so not valid JSON") from None
    except json.JSONDecodeError as exc:
        raise FvlaError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
