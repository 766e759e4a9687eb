"""Where the batch stages' per-episode work runs: in this process, in a local process pool (the
default: every core), or as Ray tasks on a cluster (``--ray auto`` or an address).

Every stage hands the executor a module-level function and one argument tuple per episode; the
function reads the episode's inputs from the work folder and writes its outputs there,
atomically, and returns a summary. So outputs are the same bytes whichever executor ran them, and
a killed worker or run leaves no half-written file: the driver records an episode as done as soon
as its job has returned, and the next run redoes exactly the episodes without that record. A job
whose worker dies is retried ``retries`` times (a fresh local pool, or Ray's own retry), then
reported as that episode's failure. On Ray the work folder must be a path every node sees (a
shared filesystem), and each task declares the CPUs it needs (``ray_cpus_per_task``).
An :class:`~fvla.errors.FvlaError` from a job (bad input) comes back as that episode's failure;
anything else is a bug and is raised.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Callable, Iterator

from fvla.errors import FvlaError
from fvla.threads import limit_process_threads

Outcome = object  # a job's summary, or the FvlaError it raised


@dataclass(frozen=True)
class ExecutorConfig:
    workers: int = 0  # local processes; 0: one per core, 1: in this process
    ray: str = ""  # "" local; "auto" (the running cluster) or a Ray address ("ray://head:10001")
    ray_cpus_per_task: float = 1.0  # what each episode's task asks Ray for
    retries: int = 2  # times an episode is rerun after its worker process died

    def __post_init__(self) -> None:
        if self.workers < 0 or self.ray_cpus_per_task <= 0 or self.retries < 0:
            raise ValueError("workers and retries must be non-negative, ray_cpus_per_task positive")


class WorkerDied(FvlaError):
    """The process running an episode died (killed, out of memory) more often than retried."""


class Executor:
    """Runs jobs in this process."""

    name = "inline"

    def map(self, fn: Callable, jobs: dict[str, tuple]) -> Iterator[tuple[str, Outcome]]:
        """(key, outcome) of ``fn(*args)`` for every job, each as soon as it is done, so that the
        caller records every finished episode before a later one can bring the run down."""
        for key, args in jobs.items():
            try:
                yield key, fn(*args)
            except FvlaError as exc:
                yield key, exc


class PoolExecutor(Executor):
    """A local process pool (spawned: the parent may hold decoder threads), each worker held to
    its share of the cores' threads (:func:`~fvla.threads.limit_process_threads`). A worker that dies
    breaks the whole pool, and every episode still in it fails with it; those episodes run again
    in a fresh pool, up to ``retries`` times, and then come back as :class:`WorkerDied`."""

    name = "local"

    def __init__(self, processes: int, retries: int = 2) -> None:
        self.processes, self.retries = processes, retries

    def map(self, fn: Callable, jobs: dict[str, tuple]) -> Iterator[tuple[str, Outcome]]:
        if len(jobs) <= 1 or self.processes == 1:
            yield from Executor.map(self, fn, jobs)
            return
        context = multiprocessing.get_context("spawn")
        remaining, deaths = dict(jobs), 0
        while remaining:
            broken: dict[str, tuple] = {}
            processes = min(self.processes, len(remaining))
            share = max(1, (os.cpu_count() or 1) // processes)
            with ProcessPoolExecutor(processes, mp_context=context, initializer=limit_process_threads,
                                     initargs=(share,)) as pool:
                futures = {pool.submit(fn, *args): key for key, args in remaining.items()}
                for future in as_completed(futures):
                    key = futures[future]
                    try:
                        yield key, future.result()
                    except FvlaError as exc:
                        yield key, exc
                    except BrokenProcessPool:
                        broken[key] = remaining[key]
            remaining = broken
            if remaining:
                deaths += 1
                if deaths > self.retries:
                    for key in remaining:
                        yield key, WorkerDied(f"its worker process died {deaths} times (killed, or out of memory?); "
                                              "run again with fewer --workers, or alone")
                    return


class RayExecutor(Executor):
    """Episodes as Ray tasks; Ray reruns a task whose worker died ``retries`` times, then it
    comes back as :class:`WorkerDied`."""

    name = "ray"

    def __init__(self, address: str, cpus_per_task: float = 1.0, retries: int = 2, **init) -> None:
        try:
            import ray
        except ImportError:
            raise FvlaError("--ray needs Ray: pip install 'ray[default]' (or fisheye-vla[ray])") from None
        self.ray = ray
        if not ray.is_initialized():
            ray.init(address=None if address == "local" else address, include_dashboard=False,
                     log_to_driver=False, **init)
        self.cpus, self.retries = cpus_per_task, retries

    def map(self, fn: Callable, jobs: dict[str, tuple]) -> Iterator[tuple[str, Outcome]]:
        ray = self.ray
        remote = ray.remote(num_cpus=self.cpus, max_retries=self.retries)(fn)
        keys = {remote.remote(*args): key for key, args in jobs.items()}
        pending = list(keys)
        while pending:
            # Up to a batch of finished tasks per call: one ray.wait scans the whole pending
            # list, so one task per call would cost quadratic time on a 100,000-episode run.
            ready, pending = ray.wait(pending, num_returns=min(len(pending), 256), timeout=0.5)
            for ref in ready:
                yield keys[ref], self._outcome(ref)

    def _outcome(self, ref) -> Outcome:
        ray = self.ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:
            if not isinstance(exc.cause, FvlaError):
                raise
            return exc.cause
        except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                ray.exceptions.OutOfMemoryError) as exc:
            return WorkerDied(f"its Ray worker died {self.retries + 1} times ({type(exc).__name__}); "
                              "give its task more memory (--ray-cpus) or run it alone")


def make_executor(config: ExecutorConfig = ExecutorConfig()) -> Executor:
    if config.ray:
        return RayExecutor(config.ray, config.ray_cpus_per_task, config.retries)
    processes = config.workers or os.cpu_count() or 1
    return Executor() if processes == 1 else PoolExecutor(processes, config.retries)


def add_executor_arguments(parser) -> None:
    """``--workers N`` and ``--ray ADDRESS``: where a batch command's episodes run."""
    parser.add_argument("--workers", type=int, default=0, help="local processes (0: one per core, 1: this process)")
    parser.add_argument("--ray", default="", metavar="ADDRESS",
                        help="run episodes as Ray tasks: 'auto' (the running cluster), an address, or 'local'")
    parser.add_argument("--ray-cpus", type=float, default=1.0, help="CPUs each episode's Ray task asks for")


def executor_from_args(args) -> Executor:
    return make_executor(ExecutorConfig(workers=args.workers, ray=args.ray, ray_cpus_per_task=args.ray_cpus))
