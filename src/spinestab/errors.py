"""The errors spinestab raises for bad input and for results it cannot deliver."""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input: a file, a row, a key or a value outside its allowed range."""


class InfeasibleFramesError(RuntimeError):
    """Raised under ``strict=True`` when some frame has no feasible activation."""


class OutputError(InputError):
    """The output location cannot take the results: not writable, too little space, a
    write that failed, or another run that published the same folder first. Like bad
    input, the user can fix it; nothing half-written is left behind."""


def os_error_text(exc: OSError) -> str:
    """An OSError in one line: its message and, when it has one, the file (a failed
    connection has none: it read ``...: None``)."""
    text = exc.strerror or str(exc)
    return text if exc.filename is None else f"{text}: {exc.filename}"


class SpinestabWarning(UserWarning):
    """Something the user should know that does not stop the run (the command line prints
    it as one line ``spinestab: warning: ...``)."""
