"""Independent jobs side by side in forked child processes (figures of a run, the frames of
a refinement).

A forked child inherits the parent's memory, so a job is any callable over results already
computed: nothing is pickled on the way in (:func:`map_forked` pickles each job's return
value on the way back); each child computes on one BLAS thread, the children sharing the
cores. Where ``fork`` is not available (Windows, or a caller asking for one process) the
jobs run in turn in this process, with the same results. A job's
failure is reported back as one line (its exception and where it was raised) rather than
as a traceback on the shared stderr; an interruption of the parent (SIGINT, SIGTERM
raised as an exception) ends the children before it propagates, so that no child goes on
writing into a folder its parent is removing.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import os
import signal
import traceback
from collections.abc import Callable, Generator, Iterator, Sequence
from pathlib import Path
from typing import TypeVar, cast

__all__ = ["failure_text", "machine_cores", "map_forked", "run_forked"]

T = TypeVar("T")


def machine_cores() -> int:
    """The cores this process may run on (its CPU affinity where the system tells it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def failure_text(exc: BaseException) -> str:
    """``Type: message (at file.py:line)``: an exception in one line."""
    problem = f"{type(exc).__name__}: {exc}"
    last = traceback.extract_tb(exc.__traceback__)[-1:]
    if last:
        problem += f" (at {Path(last[0].filename).name}:{last[0].lineno})"
    return problem


def _portable(exc: OSError) -> OSError:
    """``exc`` as an OSError that pickles with its errno, message and file names (the
    subclass follows from the errno, e.g. a full disk stays ``OSError(ENOSPC, ...)``)."""
    if exc.errno is None:
        return OSError(failure_text(exc))
    return OSError(exc.errno, exc.strerror, exc.filename, None, exc.filename2)


def _child(conn, job: Callable[[], object]) -> None:
    """Run ``job`` and send ``(True, its value)`` or ``(False, its failure in one line)``.

    The parent ends its children with SIGTERM and handles Ctrl-C itself: a child ignores
    SIGINT (sent to the whole process group) and dies of SIGTERM at once. With the parent's
    handlers inherited, a SIGTERM that came while the child reported a failure raised the
    command's exception there, and multiprocessing printed its traceback on the shared
    stderr after the command's one-line error."""
    from spinestab.blas import one_blas_thread

    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        # The children share the cores: BLAS threads in each (OpenBLAS spins while it
        # waits) made two children 40 times slower than one process on two cores.
        with one_blas_thread():
            value = job()
        conn.send((True, value))
    except OSError as exc:  # raised again in the parent, as a job run there would raise it
        conn.send((False, _portable(exc)))
    except BaseException as exc:  # the parent reports or raises it
        conn.send((False, failure_text(exc)))
    finally:
        conn.close()


def _in_children(
    jobs: Sequence[Callable[[], object]], processes: int
) -> Generator[tuple[int, bool, object], None, None]:
    """``(index, ok, value or failure)`` of every job as its forked child finishes, at most
    ``processes`` children at a time; leaving the iteration early ends the running ones."""
    ctx = multiprocessing.get_context("fork")
    running: dict = {}  # connection -> (index, process)
    todo = list(range(len(jobs)))
    try:
        while todo or running:
            while todo and len(running) < processes:
                i = todo.pop(0)
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_child, args=(send, jobs[i]), daemon=True)
                proc.start()
                send.close()  # so that a child's death ends the pipe
                running[recv] = (i, proc)
            # Wait on the pipes, not the processes: a value larger than the pipe's buffer
            # keeps its child from exiting until it is read.
            for ready in multiprocessing.connection.wait(list(running)):
                pipe = cast(multiprocessing.connection.Connection, ready)
                i, proc = running.pop(pipe)
                try:
                    ok, value = pipe.recv()
                except EOFError:  # it died before it could say
                    ok, value = False, None
                pipe.close()
                proc.join()
                if not ok and value is None:
                    value = f"the process exited with code {proc.exitcode}"
                yield i, ok, value
    finally:
        for pipe, (_, proc) in running.items():  # only after an exception or an early exit
            proc.terminate()
            proc.join()
            pipe.close()


def _here(processes: int, n_jobs: int) -> bool:
    """Whether the jobs run in turn in this process (one process, one job, or no fork)."""
    return processes <= 1 or n_jobs <= 1 or "fork" not in multiprocessing.get_all_start_methods()


def run_forked(jobs: Sequence[Callable[[], object]], processes: int) -> list[str]:
    """Run every job; with ``processes`` > 1 (and ``fork``) each in a forked child on one
    BLAS thread, at most ``processes`` at a time, else in turn here (where an exception
    propagates as raised). Returns, per job, "" or its failure in one line; an OSError in a
    child (a full disk, a read-only folder) is raised here as it was raised there, so that
    the caller's handling of output errors sees it."""
    if _here(processes, len(jobs)):
        for job in jobs:
            job()
        return [""] * len(jobs)
    out = [""] * len(jobs)
    with contextlib.closing(_in_children(jobs, processes)) as results:
        for i, ok, value in results:
            if not ok and isinstance(value, OSError):  # the file system's, as raised there
                raise value
            out[i] = "" if ok else str(value)
    return out


def map_forked(jobs: Sequence[Callable[[], T]], processes: int) -> Iterator[tuple[int, T]]:
    """``(index, value)`` of every job as it finishes; with ``processes`` > 1 (and
    ``fork``) each job in a forked child on one BLAS thread, at most ``processes`` at a
    time, its value pickled back, else in turn here, in order. A job that raises in a
    child raises ``RuntimeError`` here with its failure in one line (:func:`failure_text`),
    an OSError as it was raised there; one that dies raises ``RuntimeError`` with its exit
    code. Leaving the iteration early (an exception, an interruption, ``close``) ends the
    running children."""
    if _here(processes, len(jobs)):
        for i, job in enumerate(jobs):
            yield i, job()
        return
    with contextlib.closing(_in_children(jobs, processes)) as results:
        for i, ok, value in results:
            if not ok and isinstance(value, OSError):
                raise value
            if not ok:
                raise RuntimeError(f"job {i}: {value}")
            yield i, cast(T, value)
