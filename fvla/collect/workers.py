"""The recordings of one synthetic session made side by side, one per worker process.

Each recording (an episode, a calibration clip) depends only on the world, which all share, and
on its own random stream, so they can be made in any order and at once, with the same bytes.
The workers are forked: they inherit the world (its ray table alone is 45 MB at 1944²) rather
than receive it, and an episode's plan (it holds closures, which pickling cannot send). A child
forked from a process whose other threads hold locks can deadlock on one of them, so only a
process that has started none of its own should ask for workers (``fvla-collect synth`` does
by default; the library runs in-process unless told). Where fork is not available, or with one
worker, the recordings are made here in turn.
"""

from __future__ import annotations

import multiprocessing
import os
from typing import Callable, Sequence

# The jobs of the pool being run: set before the workers fork, so each inherits them and is
# sent only an index (a job is a closure over the world, which pickling would copy).
_jobs: Sequence[Callable[[], int]] = ()


def _run_job(index: int) -> int:
    return _jobs[index]()


def run_recordings(jobs: Sequence[Callable[[], int]], workers: int = 0) -> list[int]:
    """Run every job (each makes one recording and returns its frame count); their results in
    order. ``workers``: processes at once, 0 for one per core."""
    global _jobs
    n = min(len(jobs), workers or os.cpu_count() or 1)
    if n <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        return [job() for job in jobs]
    _jobs = jobs
    try:
        with multiprocessing.get_context("fork").Pool(n) as pool:
            return pool.map(_run_job, range(len(jobs)), chunksize=1)
    finally:
        _jobs = ()
