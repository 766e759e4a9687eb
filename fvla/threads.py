"""Holding OpenCV's and BLAS's thread pools to one thread while other threads or processes
already fill the cores: their pools then only contend (and wake threads on busy cores)."""

from __future__ import annotations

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
