"""Where the batch stages' per-episode work runs: in this process, in a local process pool (the
default: every core), or as Ray tasks on a cluster (``--ray auto`` or an address).

Every stage hands the executor a module-level function and one argument tuple per episode; the
function reads the episode's inputs from the work folder and writes its outputs there,
atomically, and returns a summary. So outputs are the same bytes whichever executor ran them, and
a killed worker or run leaves no half-written file: the driver records an episode as done only
once its job has returned, and the next run redoes exactly the episodes without that record.
On Ray the work folder must be a path every node sees (a shared filesystem); each task declares
the CPUs it needs (``ray_cpus_per_task``) and is retried ``retries`` times if its worker dies.
An :class:`~fvla.errors.FvlaError` from a job (bad input) comes back as that episode's failure;
anything else is a bug and is raised.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Callable, Iterator

from fvla.errors import FvlaError

Outcome = object  # a job's summary, or the FvlaError it raised


@dataclass(frozen=True)
class ExecutorConfig:
    workers: int = 0  # local processes; 0: one per core, 1: in this process
    ray: str = ""  # "" local; "auto" (the running cluster) or a Ray address ("ray://head:10001")
    ray_cpus_per_task: float = 1.0  # what each episode's task asks Ray for
    retries: int = 2  # Ray: times a task is rerun after its worker died

    def __post_init__(self) -> None:
        if self.workers < 0 or self.ray_cpus_per_task <= 0 or self.retries < 0:
            raise ValueError("workers and retries must be non-negative, ray_cpus_per_task positive")


class Executor:
    name = "inline"

    def map(self, fn: Callable, jobs: dict[str, tuple]) -> Iterator[tuple[str, Outcome]]:
        """(key, outcome) of ``fn(*args)`` for every job, in the jobs' order."""
        for key, args in jobs.items():
            try:
                yield key, fn(*args)
            except FvlaError as exc:
                yield key, exc


class PoolExecutor(Executor):
    name = "local"

    def __init__(self, processes: int) -> None:
        self.processes = processes

    def map(self, fn: Callable, jobs: dict[str, tuple]) -> Iterator[tuple[str, Outcome]]:
        if len(jobs) <= 1 or self.processes == 1:
            yield from Executor.map(self, fn, jobs)
            return
        context = multiprocessing.get_context("spawn")  # the parent may hold decoder threads
        with ProcessPoolExecutor(min(self.processes, len(jobs)), mp_context=context) as pool:
            futures = {key: pool.submit(fn, *args) for key, args in jobs.items()}
            for key, future in futures.items():
                try:
                    yield key, future.result()
                except FvlaError as exc:
                    yield key, exc


class RayExecutor(Executor):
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
        remote = self.ray.remote(num_cpus=self.cpus, max_retries=self.retries)(fn)
        refs = {key: remote.remote(*args) for key, args in jobs.items()}
        for key, ref in refs.items():
            try:
                yield key, self.ray.get(ref)
            except self.ray.exceptions.RayTaskError as exc:
                if isinstance(exc.cause, FvlaError):
                    yield key, exc.cause
                else:
                    raise


def make_executor(config: ExecutorConfig = ExecutorConfig()) -> Executor:
    if config.ray:
        return RayExecutor(config.ray, config.ray_cpus_per_task, config.retries)
    processes = config.workers or os.cpu_count() or 1
    return Executor() if processes == 1 else PoolExecutor(processes)


def add_executor_arguments(parser) -> None:
    """``--workers N`` and ``--ray ADDRESS``: where a batch command's episodes run."""
    parser.add_argument("--workers", type=int, default=0, help="local processes (0: one per core, 1: this process)")
    parser.add_argument("--ray", default="", metavar="ADDRESS",
                        help="run episodes as Ray tasks: 'auto' (the running cluster), an address, or 'local'")
    parser.add_argument("--ray-cpus", type=float, default=1.0, help="CPUs each episode's Ray task asks for")


def executor_from_args(args) -> Executor:
    return make_executor(ExecutorConfig(workers=args.workers, ray=args.ray, ray_cpus_per_task=args.ray_cpus))
