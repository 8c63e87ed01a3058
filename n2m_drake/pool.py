"""Worker pools that stop cleanly: trials in spawned processes, stopped by SIGTERM or Ctrl-C
without losing a finished result or leaving a process behind.

:func:`run_pool` hands tasks to ``workers`` processes (``spawn``: safe with EGL and Meshcat in
the parent) and passes each result to ``on_result`` in the parent, which records it (a
manifest written atomically per result). On SIGTERM or SIGINT the parent stops submitting,
records the results that had already come back, terminates the workers (a task in flight is
lost; a finished one never is) and raises :class:`~n2m_drake.cli.StopSignalError`, which
``cli.run_main`` prints as one line. Workers ignore SIGINT: Ctrl-C reaches the whole process
group, and the parent alone decides how they stop. ``workers=0`` runs the tasks in this
process with the same signal handling (for a debugger; see below).

Workers are replaced every `MAX_TASKS_PER_WORKER` tasks. Drake 1.51.1's Python bindings never
free a Python ``LeafSystem`` that declares a port or is added to a ``DiagramBuilder`` (a C++
reference to the Python object that the garbage collector cannot see; found with
``gc.get_referrers``), so every station built for a trial stays in memory with its plant,
scene graph and renderer: ~28 MB a rollout, 19.9 GB after 2.5 h of an in-process benchmark.
A fresh process per batch of tasks bounds that: a pool of W workers is replaced as a whole
after W × `MAX_TASKS_PER_WORKER` tasks (which worker takes a task is the pool's choice, so one
may run up to W × that many; ``ProcessPoolExecutor(max_tasks_per_child=…)`` would be exact,
but it deadlocks when it replaces a worker before Python 3.13, CPython gh-115634). While a
pool's last tasks finish, its other workers wait.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import multiprocessing
import multiprocessing.connection
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from n2m_drake.cli import StopSignalError

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class SignalStop:
    """Turns SIGTERM and SIGINT into :class:`StopSignalError`: raised at once while ``armed``
    (the parent runs a task itself), else at the next ``check`` (the parent waiting on its
    workers checks every `WAIT_POLL_S`), so recording a result is never cut in half and no
    library lock is left held."""

    def __init__(self):
        self.signum: int | None = None
        self.armed = False

    def _handle(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
        if self.armed:
            self.armed = False
            raise StopSignalError(signum)

    def check(self) -> None:
        if self.signum is not None:
            raise StopSignalError(self.signum)

    @contextlib.contextmanager
    def installed(self) -> Iterator[SignalStop]:
        """Installs the handlers (main thread only: elsewhere signals cannot be handled)."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        previous = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
        try:
            yield self
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)

    @contextlib.contextmanager
    def armed_section(self) -> Iterator[None]:
        self.check()
        self.armed = True
        try:
            yield
        finally:
            self.armed = False


@contextlib.contextmanager
def _sigint_blocked() -> Iterator[None]:
    """Workers spawned inside start with SIGINT blocked (the mask survives fork and exec), so
    Ctrl-C cannot interrupt their start-up before `_init_worker` ignores it; in this process
    a SIGINT waits until the block ends, it is not lost."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _init_worker(initializer: Callable[[], None] | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    if initializer is not None:
        initializer()


#: Tasks a worker process runs, on average, before it is replaced (see the module docstring):
#: a benchmark trial (six rollouts) leaks ~170 MB in it, a collection or evaluation trial
#: ~28 MB; a fresh process costs a few seconds of start-up and its caches.
MAX_TASKS_PER_WORKER = 10
#: How long terminated workers get to exit before they are killed (SIGKILL).
TERMINATE_GRACE_S = 5.0
#: How often the parent, waiting on its workers, looks for a stop signal.
WAIT_POLL_S = 0.2


def _wait_first(pending, stop: SignalStop) -> set[concurrent.futures.Future]:
    """The futures done once at least one is, or StopSignalError once a signal came.

    Polls instead of letting the handler raise inside `concurrent.futures.wait`, which has no
    ``finally``: raised while it takes the futures' locks one by one, the exception leaves
    those taken held, the pool's manager thread then blocks setting a result, and the
    shutdown waits for that thread forever. (A SIGTERM once hung a collection's parent under
    load in `tests/test_cli_signals.py`; this is the one place the handler raised into
    library locking code.)"""
    while True:
        stop.check()
        done, _ = concurrent.futures.wait(
            pending, timeout=WAIT_POLL_S, return_when=concurrent.futures.FIRST_COMPLETED
        )
        if done:
            return done


def terminate_pool(
    pool: concurrent.futures.ProcessPoolExecutor, grace_s: float = TERMINATE_GRACE_S
) -> None:
    """Terminates the pool's workers now (their tasks are lost) and reaps them.

    Each worker gets SIGTERM, and SIGKILL if it has not exited `grace_s` later (a worker that
    ignores or defers SIGTERM, e.g. inside native code, must not hold the parent's exit: the
    pool's shutdown waits for every worker). ``ProcessPoolExecutor`` has no public way to stop
    a running task before Python 3.14 (``terminate_workers``); its ``_processes`` map is the
    documented-by-source way there. A process's sentinel, not ``is_alive``, tells its exit:
    the pool's own thread may reap it first.
    """
    processes = list((pool._processes or {}).values())
    for process in processes:
        process.terminate()
    alive = {process.sentinel: process for process in processes}
    deadline = time.monotonic() + grace_s
    while alive and (left := deadline - time.monotonic()) > 0:
        for sentinel in multiprocessing.connection.wait(list(alive), timeout=left):
            alive.pop(sentinel)
    for process in alive.values():
        process.kill()
    pool.shutdown(wait=True, cancel_futures=True)


def run_pool(
    fn: Callable[[Any], Any],
    next_task: Callable[[int], Any | None],
    on_result: Callable[[Any, Any], None],
    *,
    workers: int,
    initializer: Callable[[], None] | None = None,
    max_tasks_per_worker: int | None = MAX_TASKS_PER_WORKER,
) -> None:
    """Calls ``on_result(task, fn(task))`` in this process for every task, as tasks finish.

    ``next_task(in_flight)`` gives the next task, or None to submit nothing more (it is asked
    again after each result, so it can stop on what ``on_result`` recorded); at most
    ``workers`` tasks are in flight, in ``workers`` spawned processes (``workers=0``: in this
    process, one at a time). The pool is replaced by a fresh one after ``workers ×
    max_tasks_per_worker`` tasks (None: never). ``fn``, the tasks and the results must
    pickle; ``initializer`` runs once per worker process. Raises :class:`StopSignalError` on
    SIGTERM / SIGINT after recording what had finished; on any error the workers are
    terminated, not awaited.
    """
    if workers < 0:
        raise ValueError(f"workers must be >= 0, not {workers}")
    if max_tasks_per_worker is not None and max_tasks_per_worker < 1:
        raise ValueError(f"max_tasks_per_worker must be >= 1 or None, not {max_tasks_per_worker}")
    stop = SignalStop()
    with stop.installed():
        try:
            if workers == 0:
                if initializer is not None:
                    initializer()
                while (task := next_task(0)) is not None:
                    with stop.armed_section():
                        result = fn(task)
                    on_result(task, result)
                    stop.check()
                return
            quota = None if max_tasks_per_worker is None else workers * max_tasks_per_worker
            while _run_generation(fn, next_task, on_result, stop, workers, initializer, quota):
                pass  # the quota was spent and tasks may remain: a fresh pool takes them
        except StopSignalError:
            raise
        except Exception:
            # A stop signal that came with the failure wins: the signal sent to a process group
            # also kills its workers, and the broken pool must not be retried as a lost worker
            # (a study once ran its trials to the end through SIGTERM that way).
            stop.check()
            raise


def _run_generation(fn, next_task, on_result, stop: SignalStop, workers, initializer, quota):
    """One pool of ``workers`` processes, given at most ``quota`` tasks (None: no limit); True
    when it stopped on its quota (a fresh pool should ask for more), False when
    ``next_task`` had nothing more."""
    pool = concurrent.futures.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=functools.partial(_init_worker, initializer),
    )
    pending: dict[concurrent.futures.Future, Any] = {}
    submitted = 0
    finished = False
    try:
        while True:
            with _sigint_blocked():  # submit spawns the workers
                while len(pending) < workers and (quota is None or submitted < quota):
                    task = next_task(len(pending))
                    if task is None:
                        break
                    pending[pool.submit(fn, task)] = task
                    submitted += 1
            if not pending:
                break
            done = _wait_first(pending, stop)
            # Successes first: a failed future raises, and results beside it are kept.
            for future in sorted(done, key=lambda f: f.exception() is not None):
                on_result(pending.pop(future), future.result())
            stop.check()
        finished = True
    except StopSignalError:
        # Results that came back before the signal are recorded, not redone.
        for future, task in list(pending.items()):
            if future.done() and not future.cancelled() and future.exception() is None:
                on_result(task, future.result())
        raise
    finally:
        if finished:
            pool.shutdown(wait=True)
        else:
            terminate_pool(pool)
    return quota is not None and submitted >= quota
