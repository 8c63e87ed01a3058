"""Where experiment trials run: local worker processes (default) or a Ray cluster.

:func:`run_tasks` calls ``on_result(task, fn(task))`` in this process for every task, on
either backend, with the same tasks giving the same results (each task carries its seeds;
workers run one thread each, `initializer`):

- ``Backend("local", workers=W)``: W spawned processes (`pool.run_pool`, which stops cleanly
  on SIGTERM / Ctrl-C);
- ``Backend("ray", workers=W, address=A)``: Ray tasks, at most W in flight;
  ``ray.init(address=A)`` joins a running cluster, ``address=None`` starts a local Ray with
  ``num_cpus=W`` (tests, a laptop). Ray is imported only here.

A task that raises, or whose worker dies (killed, out of memory, a crash in the simulator's C++
code), is retried ``retries`` times (default once); if it fails again ``on_result`` gets a
:class:`TaskFailed` naming the error instead of a result, so the caller records a failed trial
rather than losing the run. On the local backend a dying worker breaks the whole process pool:
every task in flight then counts one attempt and is resubmitted to a fresh pool.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import traceback
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from n2m_drake.cli import StopSignalError
from n2m_drake.pool import SignalStop, run_pool

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class Backend:
    """Attributes:
    kind: ``local`` (worker processes) or ``ray``.
    workers: processes (local) or tasks in flight (ray).
    address: Ray cluster address (``auto``, ``ray://host:10001``); None: a local Ray.
    retries: extra attempts for a task that raised or whose worker died.
    """

    kind: str = "local"
    workers: int = 2
    address: str | None = None
    retries: int = 1

    def __post_init__(self):
        if self.kind not in BACKENDS:
            raise ValueError(f"backend {self.kind!r}: choose one of {', '.join(BACKENDS)}")
        if self.workers < 1 or self.retries < 0:
            raise ValueError("backend: workers must be >= 1 and retries >= 0")


@dataclass(frozen=True)
class TaskFailed:
    """What ``on_result`` gets for a task that failed on every attempt."""

    error: str
    attempts: int


@dataclass(frozen=True)
class _Error:
    message: str


def _guarded(fn: Callable[[Any], Any], task: Any) -> Any:
    """``fn(task)``, or the error it raised as a value (so one bad trial cannot end a pool)."""
    try:
        return fn(task)
    except Exception as e:  # noqa: BLE001 - every failure of a trial is recorded, then retried
        last = traceback.extract_tb(e.__traceback__)[-1]
        return _Error(f"{type(e).__name__}: {e} ({last.filename}:{last.lineno})")


class _Attempts:
    """The task queue with its retry bookkeeping, shared by both backends."""

    def __init__(self, tasks: Iterable[Any], retries: int, on_result):
        self._fresh = iter(tasks)
        self._retry: deque[tuple[int, Any]] = deque()
        self._count: dict[int, int] = {}
        self._next_key = 0
        self.retries = retries
        self.on_result = on_result

    def next(self) -> tuple[int, Any] | None:
        """The next (key, task): a retry first, else a fresh task; None when none is left."""
        if self._retry:
            item = self._retry.popleft()
        else:
            task = next(self._fresh, None)
            if task is None:
                return None
            item = (self._next_key, task)
            self._next_key += 1
        self._count[item[0]] = self._count.get(item[0], 0) + 1
        return item

    def failed(self, item: tuple[int, Any], message: str) -> None:
        """Retries ``item`` or, its attempts spent, reports it as a `TaskFailed`."""
        key, task = item
        if self._count[key] <= self.retries:
            self._retry.append(item)
        else:
            self.on_result(task, TaskFailed(message, self._count[key]))

    def result(self, item: tuple[int, Any], value: Any) -> None:
        if isinstance(value, _Error):
            self.failed(item, value.message)
        else:
            self.on_result(item[1], value)


def run_tasks(
    fn: Callable[[Any], Any],
    tasks: Iterable[Any],
    on_result: Callable[[Any, Any], None],
    backend: Backend | None = None,
    *,
    initializer: Callable[[], None] | None = None,
) -> None:
    """Runs ``fn`` on every task of ``tasks`` (consumed lazily) on ``backend``; see the module
    docstring. ``fn``, the tasks and the results must pickle. Raises `StopSignalError` on
    SIGTERM / SIGINT after passing on every result that had come back."""
    backend = backend or Backend()
    attempts = _Attempts(tasks, backend.retries, on_result)
    if backend.kind == "ray":
        _run_ray(fn, attempts, backend, initializer)
    else:
        _run_local(fn, attempts, backend.workers, initializer)


def _run_local(fn, attempts: _Attempts, workers: int, initializer) -> None:
    in_flight: dict[int, tuple[int, Any]] = {}

    def next_task(_: int):
        item = attempts.next()
        if item is not None:
            in_flight[item[0]] = item
        return item

    def record(item, value) -> None:
        in_flight.pop(item[0], None)
        attempts.result(item, value)

    call = functools.partial(_keyed, functools.partial(_guarded, fn))
    while True:
        try:
            run_pool(call, next_task, record, workers=workers, initializer=initializer)
            return
        except concurrent.futures.process.BrokenProcessPool as e:
            # A worker died: the pool is gone with every task in flight; each counts an attempt.
            for item in list(in_flight.values()):
                attempts.failed(item, f"worker died ({e})")
            in_flight.clear()


def _keyed(fn, item: tuple[int, Any]) -> Any:
    return fn(item[1])


_RAY_INITIALIZED = False


def _ray_call(fn, initializer, task):
    """A Ray task: the initializer once per worker process, then the guarded call."""
    global _RAY_INITIALIZED
    if initializer is not None and not _RAY_INITIALIZED:
        initializer()
        _RAY_INITIALIZED = True
    return _guarded(fn, task)


def _run_ray(fn, attempts: _Attempts, backend: Backend, initializer) -> None:
    import ray
    from ray.exceptions import RayError

    started = not ray.is_initialized()
    if started:
        kwargs = {"address": backend.address} if backend.address else {"num_cpus": backend.workers}
        ray.init(**kwargs, include_dashboard=False, log_to_driver=False, configure_logging=False)
    remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call)
    pending: dict[Any, tuple[int, Any]] = {}
    stop = SignalStop()
    try:
        with stop.installed():
            while True:
                while len(pending) < backend.workers and (item := attempts.next()) is not None:
                    pending[remote.remote(fn, initializer, item[1])] = item
                if not pending:
                    return
                with stop.armed_section():
                    (ref,), _ = ray.wait(list(pending), num_returns=1)
                item = pending.pop(ref)
                try:
                    value = ray.get(ref)
                except RayError as e:  # the worker died, or Ray lost the task
                    attempts.failed(item, f"{type(e).__name__}: {str(e).splitlines()[0]}")
                else:
                    attempts.result(item, value)
                stop.check()
    except StopSignalError:
        for ref, item in list(pending.items()):
            with contextlib.suppress(RayError):
                if ray.wait([ref], timeout=0)[0]:
                    attempts.result(item, ray.get(ref))
                    continue
                ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
