"""Laying several arrays out in one buffer, each start aligned (for the one shared-memory block
a batch crosses a process boundary in: the loader's batches, the deploy loop's observations)."""

from __future__ import annotations

from typing import Iterable


def packed_offsets(nbytes: Iterable[int], align: int = 64) -> tuple[list[int], int]:
    """The start of each of consecutive blocks of these sizes, each aligned to ``align`` bytes,
    and the buffer size that holds them all."""
    offsets, end = [], 0
    for n in nbytes:
        offsets.append(end)
        end += -(-n // align) * align
    return offsets, end
