"""Where experiment trials run: local worker processes (default) or a Ray cluster.

:func:`run_tasks` calls ``on_result(task, fn(task))`` in this process for every task, on
either backend, with the same tasks giving the same results (each task carries its seeds;
workers run one torch thread each, `initializer`; wall-clock fields such as a prediction's
time of course differ):

- ``Backend("local", workers=W)``: W spawned processes (`pool.run_pool`, which stops cleanly
  on SIGTERM / Ctrl-C). With W = 0 the tasks run in this process (for a debugger): an
  exception is retried, but a crash in C++ code ends the run.
- ``Backend("ray", workers=W, address=A)``: Ray tasks, at most W in flight;
  ``ray.init(address=A)`` joins a running cluster (its nodes need this package installed and
  the repository's artifacts at the same paths), ``address=None`` starts a private local Ray
  with ``num_cpus=W`` (tests, a laptop). Ray is imported only here.

On both, a worker process is replaced after ``max_tasks_per_worker`` tasks (`pool`'s module
docstring: Drake's Python bindings leak every station a trial builds); on Ray this is the
remote function's ``max_calls``.

A task that raises, or whose worker dies (killed, out of memory, a crash in the simulator's C++
code), is retried ``retries`` times (default once); if it fails again ``on_result`` gets a
:class:`TaskFailed` naming the error instead of a result, so the caller records a failed trial
rather than losing the run. On the local backend a dying worker breaks the whole process pool
and takes the tasks in flight with it: when several were in flight none is charged, and each
is rerun alone in a fresh pool, so only the task that kills its worker spends its attempts.
There is no per-task timeout: the simulation's own time limits end a trial.
"""

from __future__ import annotations

import contextlib
import functools
import signal
import traceback
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from n2m_drake.cli import StopSignalError
from n2m_drake.pool import MAX_TASKS_PER_WORKER, STOP_SIGNALS, SignalStop, run_pool

BACKENDS = ("local", "ray")
_END = object()


@dataclass(frozen=True)
class Backend:
    """Attributes:
    kind: ``local`` (worker processes) or ``ray``.
    workers: processes (local; 0: this process) or tasks in flight (ray).
    address: Ray cluster address (``auto``, ``ray://host:10001``); None: a private local Ray.
    retries: extra attempts for a task that raised or whose worker died.
    max_tasks_per_worker: tasks a worker process runs before a fresh one replaces it (None:
        never); locally on average: the pool of W is replaced after W × this many.
    """

    kind: str = "local"
    workers: int = 2
    address: str | None = None
    retries: int = 1
    max_tasks_per_worker: int | None = MAX_TASKS_PER_WORKER

    def __post_init__(self):
        if self.kind not in BACKENDS:
            raise ValueError(f"backend {self.kind!r}: choose one of {', '.join(BACKENDS)}")
        if self.workers < (1 if self.kind == "ray" else 0) or self.retries < 0:
            raise ValueError(
                "backend: workers must be >= 0 (local; 0: this process) or >= 1 (ray), "
                "and retries >= 0"
            )
        if self.max_tasks_per_worker is not None and self.max_tasks_per_worker < 1:
            raise ValueError("backend: max_tasks_per_worker must be >= 1 or None")
        if self.address is not None and self.kind != "ray":
            raise ValueError("backend: a Ray address needs the ray backend")


@dataclass(frozen=True)
class TaskFailed:
    """What ``on_result`` gets for a task that failed on every attempt."""

    error: str
    attempts: int


@dataclass(frozen=True)
class _Error:
    message: str


def _first_line(e: BaseException) -> str:
    return f"{type(e).__name__}: {(str(e).splitlines() or [''])[0]}"


def _guarded(fn: Callable[[Any], Any], task: Any) -> Any:
    """``fn(task)``, or the error it raised as a value (so one bad trial cannot end a pool).
    A stop request (`StopSignalError`, raised in this process on the in-process path) is not
    a trial's failure: it propagates."""
    try:
        return fn(task)
    except StopSignalError:
        raise
    except Exception as e:  # noqa: BLE001 - every failure of a trial is recorded, then retried
        last = traceback.extract_tb(e.__traceback__)[-1]
        return _Error(f"{_first_line(e)} ({last.filename}:{last.lineno})")


class _Attempts:
    """The task queue with its retry bookkeeping, shared by both backends. Items are
    (key, task); a key counts the attempts of one task."""

    def __init__(self, tasks: Iterable[Any], retries: int, on_result):
        self._fresh = iter(tasks)
        self._retry: deque[tuple[int, Any]] = deque()
        self._count: dict[int, int] = {}
        self._next_key = 0
        self.retries = retries
        self.on_result = on_result

    def next(self) -> tuple[int, Any] | None:
        """The next item: a retry first, else a fresh task; None when none is left."""
        if self._retry:
            return self.start(self._retry.popleft())
        task = next(self._fresh, _END)
        if task is _END:
            return None
        self._next_key += 1
        return self.start((self._next_key - 1, task))

    def start(self, item: tuple[int, Any]) -> tuple[int, Any]:
        """Charges one attempt to ``item``."""
        self._count[item[0]] = self._count.get(item[0], 0) + 1
        return item

    def uncharge(self, item: tuple[int, Any]) -> None:
        self._count[item[0]] -= 1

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
        _run_local(fn, attempts, backend, initializer)


def _run_local(fn, attempts: _Attempts, backend: Backend, initializer) -> None:
    in_flight: dict[int, tuple[int, Any]] = {}
    suspects: deque[tuple[int, Any]] = deque()  # were in flight when a worker died

    def next_task(num_in_flight: int):
        if suspects:  # each alone in the pool, so a death names its task
            if num_in_flight:
                return None
            item = attempts.start(suspects.popleft())
        elif any(key in isolated for key in in_flight):
            return None
        else:
            item = attempts.next()
            if item is None:
                return None
        in_flight[item[0]] = item
        return item

    def record(item, value) -> None:
        in_flight.pop(item[0], None)
        isolated.discard(item[0])
        attempts.result(item, value)

    isolated: set[int] = set()
    call = functools.partial(_keyed, functools.partial(_guarded, fn))
    while True:
        try:
            run_pool(
                call,
                next_task,
                record,
                workers=backend.workers,
                initializer=initializer,
                max_tasks_per_worker=backend.max_tasks_per_worker,
            )
            return
        except BrokenProcessPool as e:
            # A worker died and the pool with it, taking every task in flight.
            items = list(in_flight.values())
            in_flight.clear()
            if len(items) == 1:
                isolated.discard(items[0][0])
                attempts.failed(items[0], f"worker died ({e})")
                continue
            for item in items:
                attempts.uncharge(item)
                isolated.add(item[0])
                suspects.append(item)


def _keyed(fn, item: tuple[int, Any]) -> Any:
    return fn(item[1])


_RAY_INITIALIZED: set[str] = set()


def _ray_call(fn, initializer, task):
    """A Ray task: each initializer once per worker process, then the guarded call."""
    if initializer is not None:
        name = f"{initializer.__module__}.{initializer.__qualname__}"
        if name not in _RAY_INITIALIZED:
            initializer()
            _RAY_INITIALIZED.add(name)
    return _guarded(fn, task)


def _run_ray(fn, attempts: _Attempts, backend: Backend, initializer) -> None:
    import ray
    from ray.exceptions import RayError

    started = not ray.is_initialized()
    if started:
        handlers = {s: signal.getsignal(s) for s in STOP_SIGNALS}  # ray.init replaces them
        try:
            ray.init(
                address=backend.address or "local",
                num_cpus=None if backend.address else backend.workers,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
            )
        finally:
            for s, handler in handlers.items():
                signal.signal(s, handler)
    remote = ray.remote(num_cpus=1, max_retries=0, max_calls=backend.max_tasks_per_worker or 0)(
        _ray_call
    )
    pending: dict[Any, tuple[int, Any]] = {}
    stop = SignalStop()
    try:
        with stop.installed():
            while True:
                while len(pending) < backend.workers and (item := attempts.next()) is not None:
                    pending[remote.remote(fn, initializer, item[1])] = item
                if not pending:
                    return
                # Ray's wait swallows exceptions raised by signal handlers: poll instead.
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    item = pending.pop(ref)
                    try:
                        value = ray.get(ref)
                    except RayError as e:  # the worker died, or Ray lost the task
                        attempts.failed(item, _first_line(e))
                    else:
                        attempts.result(item, value)
                stop.check()
    except StopSignalError:
        ready = []
        if pending:
            ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0,
                                fetch_local=False)  # fmt: skip
        for ref in ready:
            with contextlib.suppress(RayError):
                attempts.result(pending.pop(ref), ray.get(ref))
        raise
    finally:
        for ref in pending:
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
