"""Result files: CSV tables and result folders published atomically."""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from spinestab.errors import InputError


def write_table(path: str | os.PathLike, columns: dict[str, np.ndarray], fmt: str = "%.9g") -> None:
    """Write equal-length 1-D arrays as a CSV with the dict keys as header."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[k], dtype=float) for k in names])
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt=fmt)


@contextmanager
def atomic_directory(out_dir: str | os.PathLike, *, overwrite: bool = False):
    """Yield a temporary folder next to ``out_dir``; move it into place only on success.

    If the block raises, nothing is left behind, so a result folder is never half written.
    An existing ``out_dir`` is replaced only when ``overwrite`` is true.
    """
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise InputError(
            f"output folder {str(out)!r} already exists (use --overwrite to replace it)"
        )
    if out.exists() and not out.is_dir():
        raise InputError(f"output path {str(out)!r} exists and is not a folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        old = out.with_name(f".{out.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(out)
