"""Worker pools stop on SIGTERM without waiting for a worker that ignores it."""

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
