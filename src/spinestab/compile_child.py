"""Compiling numba kernels in a child process beside work that does not need them yet.

After installation the compiled kernels are not in numba's disk cache, and compiling one
takes seconds to tens of seconds of one core, mostly in Python code that holds the
interpreter lock (so a thread would not overlap it). A child interpreter compiles it
instead and writes the cache, while its parent goes on (e.g. with the static optimisation
that the forward run needs first); the parent later waits for the child and loads the
kernel from the cache. With a warm cache the child merely loads it and exits (about a
second).

The child is a fresh interpreter (its payload pickled to its standard input), not a fork
of the parent: a forked child copies on write every page of its parent's heap it
touches, and numba's compile touches many (measured for the single-joint kernel: 9.6-9.9 s
of wall time, 1.5-1.7 s of it in the system's page faults, against 8.6-8.8 s from a fresh
interpreter, its start and imports included).

Interruptions: a terminal's Ctrl-C reaches both processes, and the parent handles it, so
the child program ignores SIGINT; children still running when the parent exits are ended
(SIGTERM), as daemon processes would be.
"""

from __future__ import annotations

import atexit
import gc
import pickle
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["CompileChild", "child_program", "collector_paused", "start_child"]

#: Children started by this process that may still run (ended at exit).
_STARTED: list[CompileChild] = []


def child_program(module: str, function: str) -> str:
    """The child's program: ``module.function(payload)``, SIGINT ignored."""
    return (
        "import pickle, signal, sys\n"
        "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
        f"from {module} import {function}\n"
        f"{function}(pickle.load(sys.stdin.buffer))\n"
    )


class CompileChild:
    """A child interpreter running ``program`` with ``payload`` on its standard input."""

    def __init__(self, program: str, payload: object):
        self._proc = subprocess.Popen(
            [sys.executable, "-c", program],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        assert self._proc.stdin is not None
        try:
            self._proc.stdin.write(pickle.dumps(payload))
            self._proc.stdin.close()
        except OSError:  # the child has already gone: the parent compiles when it must
            pass

    def is_alive(self) -> bool:
        return self._proc.poll() is None

    def join(self) -> None:
        self._proc.wait()

    def terminate(self) -> None:
        if self.is_alive():
            self._proc.terminate()
            self._proc.wait()

    @property
    def exitcode(self) -> int | None:
        return self._proc.poll()


def _end_children() -> None:
    for child in _STARTED:
        child.terminate()


def start_child(program: str, payload: object) -> CompileChild | None:
    """Start a :class:`CompileChild`, ended at this process's exit if still running; None
    when no process could be started (the caller then compiles when it must)."""
    try:
        child = CompileChild(program, payload)
    except OSError:
        return None
    if not _STARTED:
        atexit.register(_end_children)
    _STARTED[:] = [c for c in _STARTED if c.is_alive()]
    _STARTED.append(child)
    return child


@contextmanager
def collector_paused() -> Iterator[None]:
    """The cyclic garbage collector off inside (as it was before, after): numba's compile
    makes millions of objects, and with the imports of a `spinestab reproduce` process the
    collector's passes over them took 0.76-0.85 s of CPU of the 10-s compile of the single
    joint's kernel (674 collections of the youngest generation, 62 of the middle one, 5 full
    ones); without, one pass of about 0.3 s afterwards collects the garbage left (about
    30 MB), none in a compile child, which exits."""
    collecting = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if collecting:
            gc.enable()
