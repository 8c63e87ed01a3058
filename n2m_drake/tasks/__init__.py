"""Task registry: one module per task (scene, reference poses, success, expert)."""

from __future__ import annotations

from n2m_drake.tasks.base import SEQUENCES, Task, TaskMonitor, TaskStatus, stages


def _pick():
    from n2m_drake.tasks.pick import PickTask

    return PickTask()


def _drop():
    from n2m_drake.tasks.drop import DropTask

    return DropTask()


def _close_drawer():
    from n2m_drake.tasks.close_drawer import CloseDrawerTask

    return CloseDrawerTask()


def _close_door():
    from n2m_drake.tasks.close_door import CloseDoorTask

    return CloseDoorTask()


_TASKS = {"pick": _pick, "drop": _drop, "close_drawer": _close_drawer, "close_door": _close_door}


def task_names() -> list[str]:
    return sorted(_TASKS)


def make_task(name: str) -> Task:
    """The task called ``name``; a clear error lists the known ones."""
    try:
        factory = _TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(task_names())}") from None
    return factory()


__all__ = [
    "SEQUENCES",
    "Task",
    "TaskMonitor",
    "TaskStatus",
    "make_task",
    "stages",
    "task_names",
]
