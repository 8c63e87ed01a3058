"""Execution backends: local processes and Ray give the same results; a trial whose worker
dies or that raises is retried once, then recorded as failed."""

import os
import signal
import sys
import time
from pathlib import Path

import pytest

from n2m_drake.backends import Backend, TaskFailed, run_tasks
from n2m_drake.cli import StopSignalError, UserError


def _square(x: int) -> int:
    return x * x


def _die_once(task: tuple[str, int]) -> int:
    """Kills its own worker process the first time it sees this task (a marker file)."""
    marker, x = task
    path = Path(f"{marker}.{x}")
    if x == 2 and not path.exists():
        path.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return x + 100


def _dies_always_beside_a_slow_sibling(x: int) -> int:
    """Task 0 always kills its worker; task 1 is slow, so it is in flight when that happens."""
    if x == 0:
        time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGKILL)
    if x == 1:
        time.sleep(2.0)
    return x


def _pid(x: int) -> int:
    return os.getpid()


def _always_raises(x: int) -> int:
    if x == 1:
        raise RuntimeError("simulation diverged")
    return x


def _collect(fn, tasks, backend) -> dict:
    """{task: result}; fails if a task is reported twice."""
    seen = []
    run_tasks(fn, tasks, lambda t, r: seen.append((t, r)), backend)
    out = dict(seen)
    assert len(out) == len(seen), f"a task was reported twice: {seen}"
    return out


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray")
    # This module is not installed: Ray's workers get its functions by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


@pytest.mark.parametrize("kind", ["local", "ray"])
def test_every_task_is_run_once(kind, request):
    if kind == "ray":
        request.getfixturevalue("ray_session")
    assert _collect(_square, range(6), Backend(kind, workers=2)) == {i: i * i for i in range(6)}


@pytest.mark.parametrize("kind", ["local", "ray"])
def test_a_killed_worker_is_retried_and_its_result_kept(kind, request, tmp_path):
    if kind == "ray":
        request.getfixturevalue("ray_session")
    marker = str(tmp_path / kind)
    tasks = [(marker, x) for x in range(4)]
    out = _collect(_die_once, tasks, Backend(kind, workers=2, retries=1))
    assert out == {(marker, x): x + 100 for x in range(4)}
    assert Path(f"{marker}.2").exists()  # it did die once


@pytest.mark.parametrize("kind", ["local", "ray"])
def test_a_task_failing_every_attempt_is_reported_not_raised(kind, request):
    if kind == "ray":
        request.getfixturevalue("ray_session")
    out = _collect(_always_raises, range(3), Backend(kind, workers=2, retries=1))
    assert out[0] == 0 and out[2] == 2
    assert isinstance(out[1], TaskFailed)
    assert out[1].attempts == 2
    assert "simulation diverged" in out[1].error


def test_a_killed_worker_without_retries_is_reported():
    out = _collect(_dies_always_beside_a_slow_sibling, range(2), Backend(workers=2, retries=0))
    assert out[1] == 1
    assert isinstance(out[0], TaskFailed) and "worker died" in out[0].error
    assert out[0].attempts == 1


def test_only_the_task_that_kills_its_worker_spends_attempts():
    out = _collect(_dies_always_beside_a_slow_sibling, range(3), Backend(workers=2, retries=1))
    assert out[1] == 1 and out[2] == 2  # in flight when the pool broke, yet not charged
    assert isinstance(out[0], TaskFailed) and out[0].attempts == 2


def test_in_process_errors_of_the_caller_propagate():
    """workers=0 runs in this process: an error of `on_result` (the caller's) is not a trial
    failure to retry."""

    def on_result(task, result):
        raise UserError("disk full")

    with pytest.raises(UserError, match="disk full"):
        run_tasks(_square, range(2), on_result, Backend(workers=0))


def test_a_stop_request_in_process_is_not_a_failed_trial():
    def stop(x):
        raise StopSignalError(signal.SIGTERM)

    seen = []
    with pytest.raises(StopSignalError):
        run_tasks(stop, range(2), lambda t, r: seen.append(r), Backend(workers=0, retries=0))
    assert seen == []


@pytest.mark.parametrize("kind", ["local", "ray"])
def test_workers_are_replaced_after_their_share_of_tasks(kind, request):
    """A worker process runs at most `max_tasks_per_worker` tasks (Drake's bindings leak every
    diagram a trial builds: a fresh process bounds it)."""
    if kind == "ray":
        request.getfixturevalue("ray_session")
    out = _collect(_pid, range(6), Backend(kind, workers=1, max_tasks_per_worker=2))
    pids = list(out.values())
    assert os.getpid() not in pids
    assert all(pids.count(p) <= 2 for p in pids) and len(set(pids)) >= 3, pids


def test_workers_zero_runs_in_this_process():
    assert set(_collect(_pid, range(3), Backend(workers=0)).values()) == {os.getpid()}


def test_bad_backend_is_a_clear_error():
    with pytest.raises(ValueError, match="choose one of local, ray"):
        Backend("slurm")
    with pytest.raises(ValueError, match="needs the ray backend"):
        Backend("local", address="auto")
    with pytest.raises(ValueError, match="workers must be >= 0"):
        Backend("local", workers=-1)
    with pytest.raises(ValueError, match="workers must be >= 0"):
        Backend("ray", workers=0)
    with pytest.raises(ValueError, match="max_tasks_per_worker"):
        Backend(max_tasks_per_worker=0)
