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


class SpinestabWarning(UserWarning):
    """Something the user should know that does not stop the run (the command line prints
    it as one line ``spinestab: warning: ...``)."""
