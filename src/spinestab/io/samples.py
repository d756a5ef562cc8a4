"""Motion-samples CSV files: time and clinical angles."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np

from spinestab.conventions import CLINICAL_ANGLE_NAMES
from spinestab.errors import InputError
from spinestab.io.text import read_text

_SAMPLE_TIME = "time_s"
_SAMPLE_ANGLES = tuple(f"{c}_deg" for c in CLINICAL_ANGLE_NAMES)


def read_samples(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a motion-samples CSV.

    Returns
    -------
    time : (n,) [s]
    angles : (n, 3) clinical angles (flexion, right bend, left rotation). [deg]
    """
    path = Path(path)
    rows = list(csv.reader(read_text(path, "samples file").splitlines()))
    header = [h.strip() for h in rows[0]] if rows else []
    allowed = (_SAMPLE_TIME, *_SAMPLE_ANGLES)
    unknown = [h for h in header if h not in allowed]
    if unknown or _SAMPLE_TIME not in header or len(set(header)) != len(header):
        raise InputError(
            f"{path}: header {header!r} must be {_SAMPLE_TIME} plus any of "
            f"{', '.join(_SAMPLE_ANGLES)}, each once"
        )
    data = np.zeros((len(rows) - 1, 4))
    for line_no, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise InputError(
                f"{path}, line {line_no}: expected {len(header)} fields, got {len(row)}"
            )
        for col, raw in zip(header, row):
            try:
                value = float(raw)
            except ValueError:
                raise InputError(
                    f"{path}, line {line_no}, column {col!r}: {raw.strip()!r} is not a number"
                ) from None
            if not math.isfinite(value):
                raise InputError(
                    f"{path}, line {line_no}, column {col!r}: {raw.strip()!r} is not finite"
                )
            data[line_no - 2, allowed.index(col)] = value
    _check_increasing(path, _SAMPLE_TIME, data[:, 0])
    return data[:, 0], data[:, 1:]


def _check_increasing(path: Path, column: str, time: np.ndarray) -> None:
    """Times strictly increasing, or an error naming the line (the first data line is 2)."""
    bad = np.flatnonzero(np.diff(time) <= 0)
    if bad.size:
        k = int(bad[0])
        raise InputError(
            f"{path}, line {k + 3}: {column} = {float(time[k + 1])!r} does not increase "
            f"(previous {float(time[k])!r})"
        )


_PROFILE_COLUMNS = ("time_s", "force_x_N", "force_y_N", "force_z_N")


def read_force_profile(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a force-profile CSV: header ``time_s,force_x_N,force_y_N,force_z_N`` (X anterior,
    Y superior, Z right of the load's frame), one row per sample, times strictly increasing.

    Returns
    -------
    time : (k,) [s]
    force : (k, 3) [N]
    """
    path = Path(path)
    rows = list(csv.reader(read_text(path, "force profile").splitlines()))
    header = [h.strip() for h in rows[0]] if rows else []
    if tuple(header) != _PROFILE_COLUMNS:
        raise InputError(f"{path}, line 1: header {header!r} must be {','.join(_PROFILE_COLUMNS)}")
    data = np.zeros((len(rows) - 1, 4))
    for line_no, row in enumerate(rows[1:], start=2):
        if len(row) != 4:
            raise InputError(f"{path}, line {line_no}: expected 4 fields, got {len(row)}")
        for k, raw in enumerate(row):
            try:
                value = float(raw)
            except ValueError:
                raise InputError(
                    f"{path}, line {line_no}, column {header[k]!r}: {raw.strip()!r} is not a number"
                ) from None
            if not math.isfinite(value):
                raise InputError(
                    f"{path}, line {line_no}, column {header[k]!r}: {raw.strip()!r} is not finite"
                )
            data[line_no - 2, k] = value
    if data.shape[0] < 2:
        raise InputError(f"{path}: a force profile needs at least 2 samples, got {data.shape[0]}")
    _check_increasing(path, "time_s", data[:, 0])
    return data[:, 0], data[:, 1:]
