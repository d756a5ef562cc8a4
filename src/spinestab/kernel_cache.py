"""Where numba keeps the compiled kernels: one rule for every compiled module."""

from __future__ import annotations


def enable_disk_cache(kernels) -> str | None:
    """Cache the compiled ``kernels`` on disk (next to their file, in ``NUMBA_CACHE_DIR`` or
    in the user's cache folder, whichever numba finds writable); None on success, else why
    not.

    Decided here rather than by ``cache=True`` in the decorators, which raises at import when
    no location is writable (a read-only install, a service account without a home): the
    kernels are then compiled in every process instead, and their callers say so once when
    they are first used.
    """
    for kernel in kernels:
        try:
            kernel.enable_caching()
        except RuntimeError as exc:
            return str(exc)
    return None
