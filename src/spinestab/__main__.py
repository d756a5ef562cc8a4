"""The ``spinestab`` command (also ``python -m spinestab``).

The command-line module loads numpy and most of the package before its own signal handling
can start; it is imported here, under a handler of SIGINT and SIGTERM, so that a Ctrl-C or
a ``kill`` in that first fraction of a second ends like one later on: a one-line message,
exit status 130 or 143, nothing written. The command's handlers take over while it runs
(:func:`spinestab.cli.main`) and hand back to these when it ends.
"""

from __future__ import annotations

import signal
import sys


class _Stopped(BaseException):
    """SIGINT or SIGTERM outside the command's own handling."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _on_signal(signum, frame):
    raise _Stopped(signum)


def _report(signum: int, what: str) -> int:
    verb = "interrupted" if signum == signal.SIGINT else "terminated"
    print(f"spinestab: error: {verb} ({signal.Signals(signum).name}); {what}", file=sys.stderr)
    return 128 + signum


def main() -> int:
    """Entry point of the ``spinestab`` command; returns the exit code."""
    signals = (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.signal(sig, _on_signal) for sig in signals}
    try:
        try:
            from spinestab.cli import Terminated, what_was_published
            from spinestab.cli import main as run
        except _Stopped as stop:
            return _report(stop.signum, "nothing was written")
        try:
            return run()
        except (_Stopped, KeyboardInterrupt, Terminated) as exc:
            # A signal just before the command's handlers took over, or while they hand back
            # (its own exception, raised in the command's last lines): what it published
            # stands, and is said.
            if isinstance(exc, _Stopped):
                signum = exc.signum
            else:
                signum = signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM
            return _report(signum, what_was_published())
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
