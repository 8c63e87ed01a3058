"""Worker pools stop on SIGTERM without waiting for a worker that ignores it, and replace
their processes after a number of tasks."""

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from n2m_drake.cli import StopSignalError
from n2m_drake.pool import run_pool


def stubborn_task(flag: str) -> int:
    """A worker task that ignores SIGTERM (as native code may defer it), says so, and sleeps."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    Path(flag).write_text("ignoring SIGTERM")
    time.sleep(120)
    return 1


def test_sigterm_stops_the_pool_even_when_a_worker_ignores_it(tmp_path):
    flags = [str(tmp_path / f"task{i}") for i in range(2)]
    tasks = iter(flags)

    def signal_once_a_task_runs():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(os.path.exists(f) for f in flags):
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=signal_once_a_task_runs, daemon=True).start()
    results = []
    t0 = time.monotonic()
    with pytest.raises(StopSignalError):
        run_pool(
            stubborn_task,
            lambda in_flight: next(tasks, None),
            lambda task, result: results.append(result),
            workers=2,
        )
    elapsed = time.monotonic() - t0
    assert any(os.path.exists(f) for f in flags)  # the signal came while a task ran
    assert results == []  # nothing finished, nothing recorded
    assert elapsed < 45, f"the pool waited {elapsed:.0f} s for a worker that ignored SIGTERM"


def _pid_of(task: int) -> tuple[int, int]:
    return task, os.getpid()


@pytest.mark.parametrize("workers", [1, 2])
def test_worker_processes_are_replaced_every_few_tasks(workers):
    """Every task runs once; a pool of W processes is replaced by a fresh one after
    W × `max_tasks_per_worker` tasks (which of its processes takes a task is the pool's
    choice), so no process runs more than that."""
    tasks = iter(range(7))
    seen: dict[int, int] = {}
    run_pool(_pid_of, lambda _: next(tasks, None), lambda t, r: seen.update([r]),
             workers=workers, max_tasks_per_worker=2)  # fmt: skip
    assert sorted(seen) == list(range(7))
    pids = list(seen.values())
    assert os.getpid() not in pids
    assert max(pids.count(p) for p in pids) <= 2 * workers, pids
    assert len(set(pids)) >= -(-7 // (2 * workers)), pids  # a pool per quota at least


def test_workers_zero_runs_in_this_process_and_bad_counts_are_errors():
    tasks = iter(range(3))
    seen = []
    run_pool(_pid_of, lambda _: next(tasks, None), lambda t, r: seen.append(r[1]), workers=0)
    assert seen == [os.getpid()] * 3
    with pytest.raises(ValueError, match="workers must be >= 0"):
        run_pool(_pid_of, lambda _: None, lambda t, r: None, workers=-1)
    with pytest.raises(ValueError, match="max_tasks_per_worker"):
        run_pool(_pid_of, lambda _: None, lambda t, r: None, workers=1, max_tasks_per_worker=0)


def signal_parent_then_die(task: int) -> int:
    """A worker task that does what SIGTERM to the process group does: stops the parent and
    dies at the same moment."""
    os.kill(os.getppid(), signal.SIGTERM)
    os._exit(1)


def test_a_stop_signal_wins_over_the_worker_it_killed():
    tasks = iter(range(3))
    started = []

    def next_task(in_flight):
        task = next(tasks, None)
        started.append(task)
        return task

    with pytest.raises(StopSignalError):  # not BrokenProcessPool, which callers retry
        run_pool(signal_parent_then_die, next_task, lambda task, result: None, workers=1)
    assert started[:1] == [0] and None not in started
