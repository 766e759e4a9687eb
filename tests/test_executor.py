"""The executors: a worker killed mid-job is retried in a fresh pool, one that always dies is
reported as that episode's failure, and nothing half-written is left; results come as they finish."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from fvla.errors import FvlaError
from fvla.executor import Executor, PoolExecutor, WorkerDied
from fvla.files import write_text_atomic


def dies(folder: str, key: str, times: int) -> dict:
    """Kills its own worker the first ``times`` times it runs ``key`` (counted in files), then
    writes ``key.out``; a module-level job, so a spawned worker can import it."""
    runs = len(list(Path(folder).glob(f"{key}.run*")))
    Path(folder, f"{key}.run{runs}").touch()
    if runs < times:
        os.kill(os.getpid(), signal.SIGKILL)
    if key == "bad":
        raise FvlaError("bad input")
    write_text_atomic(Path(folder, f"{key}.out"), key)
    return {"key": key}


def test_a_killed_worker_is_retried_and_the_results_are_complete(tmp_path):
    jobs = {k: (str(tmp_path), k, 1 if k == "b" else 0) for k in ("a", "b", "c", "d", "bad")}
    outcomes = dict(PoolExecutor(2, retries=1).map(dies, jobs))
    assert {k: v for k, v in outcomes.items() if k != "bad"} == {k: {"key": k} for k in "abcd"}
    assert isinstance(outcomes["bad"], FvlaError) and str(outcomes["bad"]) == "bad input"
    assert sorted(p.name for p in tmp_path.glob("*.out")) == ["a.out", "b.out", "c.out", "d.out"]
    assert len(list(tmp_path.glob("b.run*"))) == 2


def test_a_worker_that_always_dies_fails_its_episode_and_leaves_nothing_half_written(tmp_path):
    jobs = {k: (str(tmp_path), k, 99 if k == "b" else 0) for k in ("a", "b", "c")}
    outcomes = dict(PoolExecutor(2, retries=1).map(dies, jobs))
    assert isinstance(outcomes["b"], WorkerDied) and "died 2 times" in str(outcomes["b"])
    assert len(list(tmp_path.glob("b.run*"))) == 2
    for key in ("a", "c"):  # done, or died beside b in its pool
        assert outcomes[key] == {"key": key} or isinstance(outcomes[key], WorkerDied)
    assert not (tmp_path / "b.out").exists() and not list(tmp_path.glob("*.tmp"))


def test_the_inline_executor_runs_in_order_and_returns_bad_input_as_the_outcome(tmp_path):
    jobs = {k: (str(tmp_path), k, 0) for k in ("c", "bad", "a")}
    outcomes = list(Executor().map(dies, jobs))
    assert [k for k, _ in outcomes] == ["c", "bad", "a"]
    assert isinstance(outcomes[1][1], FvlaError)
    with pytest.raises(ValueError):
        from fvla.executor import ExecutorConfig

        ExecutorConfig(retries=-1)
