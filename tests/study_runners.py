"""Runners that fail on purpose, for the study's failure handling (importable by workers)."""

from __future__ import annotations

import os

from cavcoord.study import RunTask, manifest_row, run_task

FAIL_POINT = ("low", 50.0)


def _hits(task: RunTask) -> bool:
    return (task.point.volume, task.point.penetration) == FAIL_POINT


def raising_runner(task: RunTask) -> dict:
    """The real run, except that one grid point's run raises inside the worker."""
    if _hits(task):
        raise RuntimeError("injected failure in the worker")
    return run_task(task)


def crashing_runner(task: RunTask) -> dict:
    """The real run, except that one grid point kills its worker process outright."""
    if _hits(task):
        os._exit(3)
    return run_task(task)


def silently_failing_runner(task: RunTask) -> dict:
    """A runner of someone else's that reports one grid point failed and writes no log."""
    if _hits(task):
        return manifest_row(task.point, task.run_dir, "failed", error="quietly refused")
    return run_task(task)


def hanging_runner(task: RunTask) -> dict:
    """The real run, except that one grid point never returns (a run that hangs)."""
    if _hits(task):
        import time

        time.sleep(3600.0)
    return run_task(task)


def child_pid(_: object) -> int:
    """The process it runs in (`cavcoord.children`)."""
    return os.getpid()


def child_raises(message: str) -> None:
    raise ValueError(message)


def child_dies(_: object) -> None:
    os._exit(5)
