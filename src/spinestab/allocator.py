"""The C allocator's top pad, set once when spinestab is imported (glibc only).

numpy takes the memory of every array but the smallest from the C library's ``malloc``.
glibc gives memory freed at the top of its heap back to the system as soon as more than its
trim threshold is free there, and takes it back at the next large allocation, page by page:
every page of a fresh temporary then costs a page fault and the kernel's zeroing of it. A
motion's evaluation makes dozens of (frames x muscles) temporaries per call. On the paper's
task (1001 frames) the pad saves 2-4 % of the whole static optimisation on a quiet machine
or one whose other core computes, and about a quarter of it (an eighth of the
stability-constrained pipeline) while other processes allocate and free memory at the same
time, where page faults cost most (``benchmarks/bench_allocator.py`` measures it in fresh
processes with and without the pad). With a top pad (``M_TOP_PAD``, mallopt(3))
glibc grows the heap by that much more at a time and keeps as much when it trims, so the
temporaries of one call reuse the pages of the previous one; the memory kept is at most the
pad (touched pages only), the results are the same bits.

``SPINESTAB_MALLOC_TOP_PAD``: the pad in bytes (default 64 MiB); 0 leaves the allocator as
it is. Other C libraries (macOS, Windows, musl) are left alone.
"""

from __future__ import annotations

import ctypes
import os
import platform

#: Default top pad [bytes].
DEFAULT_TOP_PAD = 64 * 2**20
#: mallopt's parameter number of the top pad (glibc's malloc.h).
_M_TOP_PAD = -2


def set_top_pad(pad: int | None = None) -> bool:
    """Set glibc's top pad to ``pad`` bytes (default: ``SPINESTAB_MALLOC_TOP_PAD`` or
    :data:`DEFAULT_TOP_PAD`); returns whether it was set (False elsewhere than glibc, for a
    pad of 0 or a value that is not a whole number of bytes)."""
    if pad is None:
        text = os.environ.get("SPINESTAB_MALLOC_TOP_PAD", str(DEFAULT_TOP_PAD)).strip()
        if not text.isdigit():
            return False
        pad = int(text)
    if pad <= 0 or platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_TOP_PAD, min(pad, 2**31 - 1)))


#: Whether importing spinestab set the pad.
TOP_PAD_SET = set_top_pad()
