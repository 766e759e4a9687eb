"""WebDataset-compatible tar files: a sample is the consecutive members that share a key
(``<key>.global.jpg``, ``<key>.state.npy``, ..., ``<key>.json``), as WebDataset groups them.

Written deterministically (members in a fixed order, no time stamps or owners), so that the same
samples give byte-identical files, and atomically (a temporary file renamed into place).
"""

from __future__ import annotations

import ast
import io
import json
import math
import os
import tarfile
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from fvla.errors import FvlaError
from fvla.files import CommitOnSuccess

IMAGE_KEYS = ("global", "local0", "local1")  # the views, global first
ARRAY_KEYS = ("rays", "token_valid", "views", "state", "state_mask", "actions", "action_mask")


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


@lru_cache(maxsize=64)
def _npy_header(header: bytes) -> tuple[np.dtype, tuple, bool]:
    fields = ast.literal_eval(header.decode("latin1"))
    return np.dtype(fields["descr"]), tuple(fields["shape"]), bool(fields["fortran_order"])


def load_npy(data: bytes) -> np.ndarray:
    """``np.load`` of an in-memory .npy, with its header parsed once per layout: the loader reads
    seven small arrays per sample, and ``np.load`` spends most of its time on the header."""
    if data[:6] != b"\x93NUMPY":
        raise ValueError("not a .npy array")
    wide = data[6] >= 2
    start = 12 if wide else 10
    length = int.from_bytes(data[8:start], "little")
    dtype, shape, fortran = _npy_header(bytes(data[start:start + length]))
    flat = np.frombuffer(data, dtype=dtype, count=math.prod(shape), offset=start + length)
    return flat.reshape(shape, order="F" if fortran else "C").copy()


def encode_image(rgb: np.ndarray, fmt: str, jpeg_quality: int) -> bytes:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if fmt == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, data = cv2.imencode(f".{fmt}", bgr, params)
    if not ok:
        raise FvlaError(f"could not encode a view as {fmt}")
    return data.tobytes()


def decode_image(data: bytes) -> np.ndarray:
    rgb = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR_RGB)
    if rgb is None:
        raise ValueError("not a decodable image")
    return rgb


class TarWriter(CommitOnSuccess):
    """``with TarWriter(path) as tar: tar.add_sample(key, files)``; the file appears on success."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        self._file = os.fdopen(fd, "wb")
        self._tar = tarfile.open(fileobj=self._file, mode="w", format=tarfile.GNU_FORMAT)
        self.samples = 0

    def add(self, name: str, data: bytes) -> None:
        info = tarfile.TarInfo(name)
        info.size, info.mode, info.mtime = len(data), 0o644, 0
        self._tar.addfile(info, io.BytesIO(data))

    def add_sample(self, key: str, files: dict[str, bytes]) -> None:
        for suffix, data in files.items():
            self.add(f"{key}.{suffix}", data)
        self.samples += 1

    @property
    def bytes_written(self) -> int:
        return self._file.tell()

    def close(self) -> None:
        self._tar.close()
        self._file.close()
        os.chmod(self._tmp, 0o644)  # mkstemp's 0600 would hide shards from the team
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        self._tar.close()
        self._file.close()
        Path(self._tmp).unlink(missing_ok=True)


def iter_tar_samples(path: str | Path) -> Iterator[tuple[str, dict[str, bytes]]]:
    """``(key, {suffix: bytes})`` for every sample of a tar, in order; a damaged or truncated
    file is an FvlaError that names it."""
    path = Path(path)
    key, files = None, {}
    try:
        with tarfile.open(path, mode="r|") as tar:
            for member in tar:
                if not member.isfile():
                    continue
                folder, _, name = member.name.rpartition("/")
                base, _, suffix = name.partition(".")
                member_key = f"{folder}/{base}" if folder else base
                data = tar.extractfile(member).read()
                if len(data) != member.size:
                    raise tarfile.ReadError("unexpected end of data")
                if member_key != key and key is not None:
                    yield key, files
                    files = {}
                key = member_key
                files[suffix] = data
    except FileNotFoundError:
        raise FvlaError(f"{path}: no such shard; rebuild the dataset with fvla-dataset build") from None
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise FvlaError(f"{path}: damaged or truncated shard ({exc}); rebuild it with fvla-dataset build") from None
    if key is not None:
        yield key, files


def decode_sample(key: str, files: dict[str, bytes], source: str) -> dict:
    """A sample's images (uint8 RGB), arrays and metadata; a missing or unreadable member is an
    FvlaError naming the shard and the sample."""
    try:
        sample = {"__key__": key, "meta": json.loads(files["json"])}
        sample["images"] = [decode_image(files[f"{k}.{sample['meta']['image_format']}"]) for k in IMAGE_KEYS]
        for name in ARRAY_KEYS:
            sample[name] = load_npy(files[f"{name}.npy"])
    except (KeyError, ValueError, json.JSONDecodeError) as exc:
        raise FvlaError(f"{source}: sample {key} is incomplete or unreadable ({exc}); rebuild the "
                        "dataset with fvla-dataset build") from None
    return sample
