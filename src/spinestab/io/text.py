"""Reading the text files users give (muscle tables, motion samples, scenarios) with errors
that name the file and the position of what is wrong."""

from __future__ import annotations

import os
from pathlib import Path

from spinestab.errors import InputError


def read_text(path: str | os.PathLike, what: str) -> str:
    """The UTF-8 text of a user's file (a leading byte-order mark is dropped).

    ``what`` names the file's role in messages ("model file", "samples file", ...).

    Raises
    ------
    InputError
        A missing file, a folder, an unreadable file, a binary file (NUL bytes) or bytes
        that are not UTF-8, naming the file, line, column and byte offset.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} {str(path)!r} is a folder, not a file")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"no {what} {str(path)!r}: no such file") from None
    except OSError as exc:
        raise InputError(f"cannot read {what} {str(path)!r}: {exc.strerror or exc}") from None
    nul = data.find(b"\0")
    if nul >= 0:
        line, col = _position(data, nul)
        raise InputError(
            f"{path}, line {line}, column {col}: a NUL byte at byte {nul}: this is a binary "
            f"file, not a text {what}"
        )
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line, col = _position(data, exc.start)
        raise InputError(
            f"{path}, line {line}, column {col}: byte 0x{data[exc.start]:02x} at byte "
            f"{exc.start} is not UTF-8; save the {what} as UTF-8 text"
        ) from None


def _position(data: bytes, offset: int) -> tuple[int, int]:
    """1-based line and column (in bytes) of a byte offset."""
    start = data.rfind(b"\n", 0, offset) + 1
    return data.count(b"\n", 0, offset) + 1, offset - start + 1
