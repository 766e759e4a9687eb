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
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import BinaryIO, Iterator

import cv2
import numpy as np

from fvla.errors import FvlaError
from fvla.files import CommitOnSuccess, temp_file_beside

IMAGE_KEYS = ("global", "local0", "local1")  # the views, global first
ARRAY_KEYS = ("rays", "token_valid", "views", "state", "state_mask", "actions", "action_mask")


def npy_bytes(array: np.ndarray) -> bytes:
    """The ``.npy`` file of an array, byte for byte what ``np.save`` writes; the header comes
    from a cache (a sample's arrays have a few fixed shapes): 5 µs an array against np.save's 19."""
    array = np.ascontiguousarray(array)
    return _npy_file_header(array.dtype.str, array.shape) + array.tobytes()


@lru_cache(maxsize=256)
def _npy_file_header(dtype: str, shape: tuple) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.zeros(shape, dtype=dtype), allow_pickle=False)
    return buf.getvalue()[:buf.tell() - math.prod(shape) * np.dtype(dtype).itemsize]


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
    """``with TarWriter(path) as tar: tar.add_sample(key, files)``; the file appears on success.

    The bytes are those of ``tarfile`` in GNU format (mode 644, no owner, time 0), but each
    member's header is filled into one template instead of going through ``tarfile.addfile``,
    which spent 0.15 ms a member (3 ms a sample, as much as rendering it); a name of 100 bytes
    or more (or not ASCII) takes ``tarfile``'s own GNU long-name header."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp = temp_file_beside(self.path)
        self._file = os.fdopen(fd, "wb")
        self.samples = 0

    def add(self, name: str, data: bytes) -> None:
        self._file.write(_member_header(name, len(data)))
        self._file.write(data)
        self._file.write(b"\0" * (-len(data) % tarfile.BLOCKSIZE))

    def add_sample(self, key: str, files: dict[str, bytes]) -> None:
        for suffix, data in files.items():
            self.add(f"{key}.{suffix}", data)
        self.samples += 1

    @property
    def bytes_written(self) -> int:
        return self._file.tell()

    def close(self) -> None:
        # The end of the archive as tarfile writes it: two empty blocks, then zeros to a whole record.
        self._file.write(b"\0" * (2 * tarfile.BLOCKSIZE))
        self._file.write(b"\0" * (-self._file.tell() % tarfile.RECORDSIZE))
        self._file.close()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        self._file.close()
        Path(self._tmp).unlink(missing_ok=True)


def _tar_info(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size, info.mode, info.mtime = size, 0o644, 0
    return info


# tarfile's GNU header of a regular member, name and size blank: filled in per member.
_HEADER = _tar_info("", 0).tobuf(tarfile.GNU_FORMAT, "utf-8", "surrogateescape")


def _member_header(name: str, size: int) -> bytes:
    if not name.isascii() or len(name) >= 100 or size >= 8 ** 11:
        return _tar_info(name, size).tobuf(tarfile.GNU_FORMAT, "utf-8", "surrogateescape")
    raw = name.encode("ascii")
    header = bytearray(_HEADER)
    header[:len(raw)] = raw
    header[124:136] = b"%011o\0" % size
    header[148:156] = b" " * 8  # the checksum counts its own field as spaces
    header[148:155] = b"%06o\0" % sum(header)
    return bytes(header)


def _octal(field: bytes) -> int:
    if field[:1] == b"\x80":  # GNU base-256, for members over 8 GB
        return int.from_bytes(field[1:], "big")
    return int(field.rstrip(b" \x00") or b"0", 8)


def tar_members(f: BinaryIO) -> Iterator[tuple[str, bytes]]:
    """``(name, data)`` of a tar's regular files, in order. ``tarfile`` spends about half a
    millisecond per sample on its general header handling, a quarter of the loader's budget; the
    format's blocks are simple enough to read directly. Handles ustar prefixes and GNU long names;
    a header whose checksum fails or a member cut short raises ``tarfile.ReadError``."""
    long_name = None
    while True:
        header = f.read(512)
        if len(header) < 512:
            if header:
                raise tarfile.ReadError("unexpected end of data in a header")
            return  # no end-of-archive blocks: tolerated, as tarfile does
        if header == b"\0" * 512:
            return
        stored = _octal(header[148:156])
        if stored != sum(header[:148]) + 256 + sum(header[156:]):
            raise tarfile.ReadError("bad header checksum")
        size, kind = _octal(header[124:136]), header[156:157]
        data = f.read(size)
        if len(data) < size:
            raise tarfile.ReadError("unexpected end of data")
        f.read((-size) % 512)
        if kind == b"L":
            long_name = data.rstrip(b"\0").decode()
            continue
        if kind == b"x":  # a pax header: only its path matters here
            for record in data.split(b"\n"):
                field = record.partition(b" ")[2]
                if field.startswith(b"path="):
                    long_name = field[5:].decode()
            continue
        name = long_name or header[:100].rstrip(b"\0").decode()
        if header[257:262] == b"ustar" and header[345:500].strip(b"\0") and long_name is None:
            name = header[345:500].rstrip(b"\0").decode() + "/" + name
        long_name = None
        if kind in (b"0", b"\0", b"7"):
            yield name, data


def iter_tar_samples(path: str | Path) -> Iterator[tuple[str, dict[str, bytes]]]:
    """``(key, {suffix: bytes})`` for every sample of a tar, in order, grouped as WebDataset
    groups them (the key is the name up to the first dot of its last part); a damaged or
    truncated file is an FvlaError that names it."""
    path = Path(path)
    key, files = None, {}
    try:
        with open(path, "rb", buffering=1 << 20) as f:
            for member_name, data in tar_members(f):
                folder, _, name = member_name.rpartition("/")
                base, _, suffix = name.partition(".")
                member_key = f"{folder}/{base}" if folder else base
                if member_key != key and key is not None:
                    yield key, files
                    files = {}
                key = member_key
                files[suffix] = data
    except FileNotFoundError:
        raise FvlaError(f"{path}: no such shard; rebuild the dataset with fvla-dataset build") from None
    except (tarfile.TarError, ValueError, UnicodeDecodeError, OSError) as exc:
        raise FvlaError(f"{path}: damaged or truncated shard ({exc}); rebuild it with fvla-dataset build") from None
    if key is not None:
        yield key, files


def decode_sample(key: str, files: dict[str, bytes], source: str, meta: dict | None = None) -> dict:
    """A sample's images (uint8 RGB), arrays and metadata (``meta``: its json, when already
    parsed); a missing or unreadable member is an FvlaError naming the shard and the sample."""
    sample = decode_arrays(key, files, source, meta)
    sample["images"] = decode_views(key, files, source, sample["meta"])
    return sample


def decode_arrays(key: str, files: dict[str, bytes], source: str, meta: dict | None = None) -> dict:
    """A sample's metadata and arrays, its views left encoded."""
    with _unreadable(key, source):
        sample = {"__key__": key, "meta": json.loads(files["json"]) if meta is None else meta}
        for name in ARRAY_KEYS:
            sample[name] = load_npy(files[f"{name}.npy"])
    return sample


def decode_views(key: str, files: dict[str, bytes], source: str, meta: dict) -> list[np.ndarray]:
    """A sample's views, global first, as uint8 RGB."""
    with _unreadable(key, source):
        return [decode_image(files[f"{k}.{meta['image_format']}"]) for k in IMAGE_KEYS]


@contextmanager
def _unreadable(key: str, source: str) -> Iterator[None]:
    try:
        yield
    except (KeyError, ValueError, json.JSONDecodeError) as exc:
        raise FvlaError(f"{source}: sample {key} is incomplete or unreadable ({exc}); rebuild the "
                        "dataset with fvla-dataset build") from None
