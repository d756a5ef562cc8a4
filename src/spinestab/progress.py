"""Progress of long phases (solving, sweeping, writing, drawing), reported to whoever asks.

The computing code names its phases and, where it can, counts their steps; it never prints.
A *reporter* is a callable ``report(name) -> Phase`` supplied by the caller (the command
line shows a bar on a terminal and one line per long phase elsewhere); without one,
nothing is reported. A :class:`Phase` is told ``phase(done, total)`` as work proceeds and
``phase.close()`` when the phase ends, whatever the outcome.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Protocol


class Phase(Protocol):
    """One running phase: ``phase(done, total)`` as steps finish, ``close()`` at the end."""

    def __call__(self, done: int, total: int) -> None: ...

    def close(self) -> None: ...


#: ``report(name)`` starts a phase called ``name`` and returns it.
Reporter = Callable[[str], Phase]


class _Silent:
    def __call__(self, done: int, total: int) -> None:
        pass

    def close(self) -> None:
        pass


@contextmanager
def phase(report: Reporter | None, name: str) -> Iterator[Phase]:
    """``with phase(report, "writing the result files") as step: ...`` -- the phase is
    closed when the block ends (also on an error or an interruption)."""
    current: Phase = report(name) if report is not None else _Silent()
    try:
        yield current
    finally:
        current.close()
