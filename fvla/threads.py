"""Holding OpenCV's and BLAS's thread pools to one thread while other threads or processes
already fill the cores: their pools then only contend (and wake threads on busy cores)."""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import Iterator

import cv2
from threadpoolctl import threadpool_limits


@contextmanager
def one_thread(user_api: str | None = None) -> Iterator[None]:
    """OpenCV and the ``user_api`` pools of threadpoolctl (all when None) on one thread inside."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(1, user_api=user_api):
            yield
    finally:
        cv2.setNumThreads(threads)


THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def limit_process_threads(threads: int) -> None:
    """A worker process's share of the cores for good (a process pool's initializer): the thread
    pools already loaded (BLAS, OpenMP, OpenCV, torch) and, through the environment, those loaded
    later. Ray does the same for its workers; without it two workers on two cores each ran a
    pool per core and detect took 28 s where it takes 14.7 s with each held to its share."""
    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)
    threadpool_limits(threads)
    cv2.setNumThreads(threads)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)
