"""Parallel episode runner (vaicam.runner).

The worker functions live at module level: the ``spawn`` start method pickles
them by reference and re-imports this module in each worker.
"""

from __future__ import annotations

import importlib.util
import os
import time

import numpy as np
import pytest

from vaicam.errors import MissingExtraError, VaicamError
from vaicam.runner import (
    Executor,
    LocalExecutor,
    TaskFailedError,
    get_executor,
    run_tasks,
)


def slow_square(task: tuple[int, float]) -> tuple[int, int]:
    """Later tasks finish first, so completion order differs from task order."""
    index, delay_s = task
    time.sleep(delay_s)
    return index, index * index


def seeded_sum(seed: int) -> float:
    return float(np.random.default_rng(seed).normal(size=1000).sum())


def fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError(f"bad value {x}")
    return x


def worker_thread_settings(_: int) -> dict:
    out = {"omp": os.environ.get("OMP_NUM_THREADS"), "pid": os.getpid()}
    if importlib.util.find_spec("torch") is not None:
        import torch

        out["torch_threads"] = torch.get_num_threads()
    return out


def test_order_is_preserved_with_two_workers():
    tasks = [(i, 0.05 * (5 - i)) for i in range(6)]
    results = run_tasks(slow_square, tasks, workers=2, progress=False)
    assert results == [(i, i * i) for i in range(6)]


def test_results_identical_inline_and_pooled():
    seeds = list(range(8))
    inline = run_tasks(seeded_sum, seeds, workers=1, progress=False)
    pooled = run_tasks(seeded_sum, seeds, workers=2, progress=False)
    assert inline == pooled == [seeded_sum(s) for s in seeds]


def test_workers_are_processes_capped_at_one_thread():
    results = run_tasks(worker_thread_settings, [0, 1, 2, 3], workers=2, progress=False)
    assert all(r["omp"] == "1" for r in results)
    assert all(r["pid"] != os.getpid() for r in results)
    if "torch_threads" in results[0]:
        assert all(r["torch_threads"] == 1 for r in results)


def test_parent_environment_is_restored():
    before = os.environ.get("MKL_NUM_THREADS")
    run_tasks(seeded_sum, [0, 1], workers=2, progress=False)
    assert os.environ.get("MKL_NUM_THREADS") == before


def test_inline_runs_in_this_process():
    (result,) = run_tasks(worker_thread_settings, [0], workers=1, progress=False)
    assert result["pid"] == os.getpid()


@pytest.mark.parametrize("workers", [1, 2])
def test_exception_names_the_task_index(workers):
    with pytest.raises(TaskFailedError, match=r"task 3 failed: ValueError: bad value 3") as info:
        run_tasks(fail_on_three, [0, 1, 2, 3, 4], workers=workers, progress=False)
    assert info.value.task_index == 3
    assert isinstance(info.value, VaicamError)
    assert isinstance(info.value.__cause__, ValueError)


def sleep_or_fail(delay_s: float) -> float:
    if delay_s < 0:
        raise RuntimeError("failed at once")
    time.sleep(delay_s)
    return delay_s


def test_failure_stops_running_tasks_without_waiting_for_them():
    start = time.perf_counter()
    with pytest.raises(TaskFailedError, match="task 1 failed: RuntimeError: failed at once"):
        run_tasks(sleep_or_fail, [30.0, -1.0, 30.0, 30.0], workers=2, progress=False)
    assert time.perf_counter() - start < 15.0


def test_empty_and_invalid_inputs():
    assert run_tasks(seeded_sum, [], workers=2) == []
    with pytest.raises(VaicamError, match="positive integer"):
        run_tasks(seeded_sum, [1], workers=0)


def test_get_executor():
    local = get_executor("local", workers=2)
    assert isinstance(local, LocalExecutor) and isinstance(local, Executor)
    assert local.workers == 2
    assert get_executor("local").workers == (os.cpu_count() or 1)
    assert run_tasks(seeded_sum, [5], executor=local) == [seeded_sum(5)]
    with pytest.raises(VaicamError, match="unknown executor 'dask'.*local, ray"):
        get_executor("dask")
    with pytest.raises(VaicamError, match="address"):
        get_executor("local", address="auto")


def test_ray_executor_needs_the_extra():
    if importlib.util.find_spec("ray") is not None:
        pytest.skip("ray is installed")
    with pytest.raises(MissingExtraError) as info:
        get_executor("ray", workers=2)
    assert str(info.value) == "Ray is not installed: pip install 'vaicam[ray]'"
