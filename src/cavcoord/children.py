"""Simulations in child processes of a Dask worker that runs several threads.

libsumo holds one simulation per process, so a Dask worker with several threads cannot run
its tasks in its own process. Each of its threads hands its run to a child process of its
own, started with ``python -m cavcoord.children`` and kept for the worker's next runs (a
child pays its imports once). The worker talks to a child over its stdin and a pipe that
replaces the child's stdout: a pickled (runner, task) goes in, a pickled outcome comes back.
`multiprocessing` cannot do this job: a Dask worker is a daemonic process, and those may not
start multiprocessing children.

A child that dies (a crash in SUMO, killed for memory) fails only the run it was running: that
run is tried once more in a fresh child, and recorded as failed if it kills that one too. A
child exits when its worker goes away (its parent changes), even in the middle of a run.
"""

from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

_HEADER = struct.Struct("<Q")  # the length of the pickle that follows [bytes]


def _send(stream, obj: Any) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def _receive(stream) -> Any:
    """The next object on the stream; EOFError when the other end has gone."""
    header = stream.read(_HEADER.size)
    if len(header) < _HEADER.size:
        raise EOFError
    (size,) = _HEADER.unpack(header)
    data = stream.read(size)
    if len(data) < size:
        raise EOFError
    return pickle.loads(data)


class ChildDied(Exception):
    """A child process ended while it ran a task."""


class _Child:
    """One child process and its two pipes."""

    def __init__(self) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "cavcoord.children"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env={**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)},
        )

    def call(self, fn: Callable, arg: Any) -> tuple[bool, Any]:
        """fn(arg) in the child: (True, its value) or (False, the exception it raised);
        ChildDied if the child ended. Interrupted while it runs (the worker's thread gets an
        exception), the child is killed: its answer could no longer be matched to a call."""
        try:
            _send(self.process.stdin, (fn, arg))
            return _receive(self.process.stdout)
        except (EOFError, BrokenPipeError, OSError):
            code = self.process.wait()
            raise ChildDied(f"exit code {code}") from None
        except BaseException:
            self.process.kill()
            self.process.wait()
            raise

    def close(self) -> None:
        try:
            self.process.stdin.close()
            self.process.wait(timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            self.process.kill()


class Children:
    """A worker's idle children, handed one to each thread that runs a task."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._idle: list[_Child] = []

    def _take(self) -> _Child:
        with self._lock:
            if self._idle:
                return self._idle.pop()
        return _Child()

    def count(self) -> int:
        """How many child processes are alive and idle."""
        with self._lock:
            return sum(1 for c in self._idle if c.process.poll() is None)

    def call(self, fn: Callable, arg: Any) -> Any:
        """fn(arg) in a child (tried once more in a fresh child if the first one dies);
        ChildDied if the second one dies too."""
        for attempt in range(2):
            child = self._take() if attempt == 0 else _Child()  # the retry: a fresh one
            try:
                ok, value = child.call(fn, arg)
            except ChildDied as exc:
                if attempt == 1:
                    raise ChildDied(f"its simulation process died twice ({exc})") from None
                continue
            with self._lock:
                self._idle.append(child)  # (also when the task raised: the child is fine)
            if not ok:
                raise value
            return value
        raise AssertionError("unreachable")  # pragma: no cover

    def close(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
        for child in idle:
            child.close()


def _watch_parent() -> None:
    """Exit once the parent is gone (a killed or restarted worker leaves no simulation)."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="cavcoord-watch-parent", daemon=True).start()


def _serve() -> None:
    """The child's loop: run each (fn, arg) from stdin, answer on the original stdout. SUMO's
    own output (C++ writing to file descriptor 1) goes to stderr instead."""
    answers = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    requests = sys.stdin.buffer
    _watch_parent()
    while True:
        try:
            fn, arg = _receive(requests)
        except EOFError:
            return
        try:
            outcome = (True, fn(arg))
        except Exception as exc:  # the task's own failure: the worker raises it
            outcome = (False, exc)
        try:
            _send(answers, outcome)
        except (pickle.PicklingError, TypeError, AttributeError):
            failure = outcome[1] if not outcome[0] else "its result cannot be pickled"
            _send(answers, (False, RuntimeError(f"{type(failure).__name__}: {failure}")))


if __name__ == "__main__":
    _serve()
