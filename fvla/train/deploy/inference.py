"""Where the policy runs while the control loop ticks.

On a robot (wall clock) the policy runs in its own process, as openpi's policy server does: the
control loop hands it an observation through a pipe and polls for the chunk each tick. A thread
would not do: at the sizes a CPU runs, inference is mostly Python holding the GIL, and the
control thread's render waited on it (1.4 ms alone became 5-6 ms beside an inference thread on
this machine; beside an inference process it stays 1.4 ms). In simulation (virtual clock) the
policy runs inline and its chunk becomes usable after the wall time it took.

A policy is any picklable callable ``(batch, T_cam_tcp per slot) -> (H, 14) raw actions``; one
with a ``load()`` method gets it called once in the policy's process before the loop starts, so
that weights load there rather than being pickled across.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from multiprocessing import shared_memory
from typing import Callable

import numpy as np
import torch

from fvla.buffers import packed_offsets
from fvla.errors import FvlaError
from fvla.train.deploy.robot import Clock

PolicyFn = Callable[[dict, dict], np.ndarray]  # (batch, T_cam_tcp per slot) -> (H, 14) raw actions


class PolicyError(RuntimeError):
    """The policy failed; the message names the original exception."""


class InlineInference:
    """Inference in the control thread's place for a virtual clock: the chunk is computed at once
    and becomes usable at the observation's time plus the wall time it took, as a dedicated
    inference process's chunk would."""

    def __init__(self, fn: PolicyFn, clock: Clock) -> None:
        getattr(fn, "load", lambda: None)()
        self.fn, self.clock, self.pending = fn, clock, None

    @property
    def busy(self) -> bool:
        return self.pending is not None

    def submit(self, batch: dict, tcps: dict, t_obs_ns: int) -> None:
        start = time.perf_counter()
        try:
            out, error = self.fn(batch, tcps), None
        except Exception as exc:  # noqa: BLE001 (the watchdog reports it and stops the arms)
            out, error = None, exc
        took = time.perf_counter() - start
        self.pending = (out, error, tcps, t_obs_ns, self.clock.now_ns() + int(took * 1e9), took)

    def poll(self, now_ns: int):
        if self.pending is None or now_ns < self.pending[4]:
            return None
        out, error, tcps, t_obs, _, took = self.pending
        self.pending = None
        if error is not None:
            raise PolicyError(f"{type(error).__name__}: {error}") from error
        return out, tcps, t_obs, took

    def close(self) -> None:
        pass


class SharedArrays:
    """The batch's arrays in one shared-memory block, laid out by the first batch; the pipe carries
    only the block's name (and the layout when it changes) and the small items. Pickled through
    the pipe, the ~0.6 MB of views would be copied twice more, and the control thread's send
    would block until the policy's process had drained the 64 kB pipe."""

    def __init__(self, batch: dict) -> None:
        arrays = {key: value.numpy() for key, value in batch.items() if isinstance(value, torch.Tensor)}
        offsets, size = packed_offsets(a.nbytes for a in arrays.values())
        self.layout = [(key, a.shape, a.dtype.str, offset) for (key, a), offset in zip(arrays.items(), offsets)]
        self.block = shared_memory.SharedMemory(create=True, size=max(size, 1))

    def fits(self, batch: dict) -> bool:
        return all(tuple(batch[k].shape) == shape and batch[k].numpy().dtype.str == dtype
                   for k, shape, dtype, _ in self.layout)

    def write(self, batch: dict) -> dict:
        """Copy the tensors in; the rest of the batch (what the pipe carries)."""
        for key, shape, dtype, offset in self.layout:
            np.ndarray(shape, dtype, self.block.buf, offset)[...] = batch[key].numpy()
        keys = {k for k, *_ in self.layout}
        return {k: v for k, v in batch.items() if k not in keys}

    def close(self) -> None:
        self.block.close()
        self.block.unlink()


def read_shared(block: shared_memory.SharedMemory, layout: list, rest: dict) -> dict:
    """The batch as tensors over the shared block (valid until the control process writes the next)."""
    batch = dict(rest)
    for key, shape, dtype, offset in layout:
        batch[key] = torch.from_numpy(np.ndarray(shape, dtype, block.buf, offset))
    return batch


def serve(fn: PolicyFn, conn, threads: int) -> None:
    """The policy process: load, say ready, then answer every observation until the pipe closes."""
    torch.set_num_threads(threads)
    try:
        getattr(fn, "load", lambda: None)()
    except Exception as exc:  # noqa: BLE001 (reported to the control process, which refuses to start)
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", None))
    block, layout = None, None
    try:
        while True:
            name, new_layout, rest, tcps = conn.recv()
            if new_layout is not None:
                if block is not None:
                    block.close()
                # A spawned child shares the parent's resource tracker, so attaching here does not
                # make the block outlive (or die with) this process: the control process unlinks it.
                block, layout = shared_memory.SharedMemory(name=name), new_layout
            start = time.perf_counter()
            try:
                reply = ("ok", (np.asarray(fn(read_shared(block, layout, rest), tcps)), time.perf_counter() - start))
            except Exception as exc:  # noqa: BLE001 (the control process stops the arms)
                reply = ("error", f"{type(exc).__name__}: {exc}")
            conn.send(reply)
    except (EOFError, OSError):  # the control process closed the pipe: the rollout is over
        pass
    finally:
        if block is not None:
            block.close()


class ProcessInference:
    """The policy in its own (spawned) process; ``threads`` torch threads there (0: all cores but
    the one the control loop needs)."""

    def __init__(self, fn: PolicyFn, threads: int = 0, start_timeout_s: float = 300.0) -> None:
        context = mp.get_context("spawn")
        self.conn, child = context.Pipe()
        threads = threads or max(1, (os.cpu_count() or 2) - 1)
        self.process = context.Process(target=serve, args=(fn, child, threads), name="fvla-policy", daemon=True)
        self.process.start()
        child.close()
        self.meta: tuple | None = None
        self.shared: SharedArrays | None = None
        if not self.conn.poll(start_timeout_s):
            self.close()
            raise FvlaError(f"the policy process did not start within {start_timeout_s:.0f} s")
        try:
            kind, message = self.conn.recv()
        except EOFError:
            self.close()
            raise FvlaError("the policy process died while loading; run the policy once outside the loop "
                            "to see its error") from None
        if kind != "ready":
            self.close()
            raise FvlaError(f"the policy failed to load: {message}")

    @property
    def busy(self) -> bool:
        return self.meta is not None

    def submit(self, batch: dict, tcps: dict, t_obs_ns: int) -> None:
        self.meta = (tcps, t_obs_ns)
        layout = None
        if self.shared is None or not self.shared.fits(batch):
            if self.shared is not None:
                self.shared.close()
            self.shared = SharedArrays(batch)
            layout = self.shared.layout
        rest = self.shared.write(batch)
        try:
            self.conn.send((self.shared.block.name, layout, rest, tcps))
        except (BrokenPipeError, OSError):
            raise PolicyError(f"the policy process is gone (exit code {self.process.exitcode})") from None

    def poll(self, now_ns: int):
        if self.meta is None:
            return None
        try:
            if not self.conn.poll():
                if not self.process.is_alive():
                    raise PolicyError(f"the policy process died (exit code {self.process.exitcode})")
                return None
            kind, payload = self.conn.recv()
        except (EOFError, OSError):
            raise PolicyError(f"the policy process died (exit code {self.process.exitcode})") from None
        (tcps, t_obs), self.meta = self.meta, None
        if kind == "error":
            raise PolicyError(payload)
        out, took = payload
        return out, tcps, t_obs, took

    def close(self) -> None:
        self.conn.close()
        self.process.join(timeout=5.0)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join()
        if self.shared is not None:
            self.shared.close()
            self.shared = None
