"""How numba compiles and keeps the kernels: one rule for every compiled module."""

from __future__ import annotations

from typing import Any

#: Compile options (numba's, which its type stubs do not list): no kernel is called through a
#: C pointer, so none gets the wrapper for it (:data:`CALLED_FROM_PYTHON`), and the functions
#: that only compiled code calls get no wrapper to call them from Python either
#: (:data:`INTERNAL`; called from Python, such a function crashes the interpreter). A wrapper
#: is code that numba writes and LLVM compiles at every first compile: 12 to 19 % of the
#: compile time of the single joint's serial kernel (measured), mostly the Python wrapper of
#: the run loop, which unpacks every array of its records.
CALLED_FROM_PYTHON: dict[str, Any] = {"no_cfunc_wrapper": True}
INTERNAL: dict[str, Any] = {"no_cpython_wrapper": True, "no_cfunc_wrapper": True}

#: Compile options for the functions of a kernel's inner loop that allocate nothing:
#: without numba's reference counts. Numba counts the references to every array a function
#: receives, unpacks from a tuple or slices, one atomic operation on entry and one on exit of
#: each call; in the chain's forward run they took 18 to 28 % of its time. Such a
#: function cannot allocate (numba refuses to compile it) and must not keep a reference to
#: an array past its call (``_nrt`` is numba's own switch for that).
NO_REFCOUNT: dict[str, Any] = {"_nrt": False}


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
