"""Files in and out: the muscle-table CSV and atomic result folders.

This is where units are converted (cm^2 -> m^2); everything returned is SI.

Muscle-table CSV (one row per muscle; the row order is the model's canonical order)
-----------------------------------------------------------------------------------
=========================  ==========================================================
column                     meaning
=========================  ==========================================================
name, group, side          unique name; anatomical group (RA, EO, ...); ``l`` or ``r``
origin_{x,y,z}_m           pelvis-side attachment in S (X anterior, Y superior, Z right) [m]
insertion_{x,y,z}_m        trunk-side attachment in T, upright posture [m]
pcsa_cm2                   physiological cross-sectional area [cm^2]
optimal_length_m           musculotendon length of peak active force [m]
passive_slack_length_m     musculotendon length where passive force starts [m]
=========================  ==========================================================

Optional informational columns (read and ignored): ``upright_length_m``,
``fibre_optimal_length_m``, ``tendon_slack_length_m``.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np

from spinestab.conventions import CM2_TO_M2
from spinestab.errors import InputError
from spinestab.io.bundled import bundled_path
from spinestab.mechanics.model import (
    Model,
    ModelSpec,
    MuscleParameters,
    MuscleSet,
    TrunkBody,
    build_model,
)

REQUIRED_COLUMNS = (
    "name",
    "group",
    "side",
    "origin_x_m",
    "origin_y_m",
    "origin_z_m",
    "insertion_x_m",
    "insertion_y_m",
    "insertion_z_m",
    "pcsa_cm2",
    "optimal_length_m",
    "passive_slack_length_m",
)
INFO_COLUMNS = ("upright_length_m", "fibre_optimal_length_m", "tendon_slack_length_m")
_NUMERIC = REQUIRED_COLUMNS[3:]
_SIDES = ("l", "r")

BUNDLED_MODEL = "trunk48.csv"


def read_muscle_table(path: str | os.PathLike) -> MuscleSet:
    """Read and validate a muscle-table CSV (see the module docstring).

    Raises
    ------
    InputError
        Naming the file, line, column and value.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(f"cannot read model file {str(path)!r}: {exc.strerror}") from None
    reader = csv.DictReader(text.splitlines())
    header = reader.fieldnames or []
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise InputError(
            f"{path}: missing column(s) {', '.join(missing)}; required: "
            f"{', '.join(REQUIRED_COLUMNS)}"
        )
    unknown = [c for c in header if c not in REQUIRED_COLUMNS + INFO_COLUMNS]
    if unknown:
        raise InputError(
            f"{path}: unknown column(s) {', '.join(unknown)}; allowed: "
            f"{', '.join(REQUIRED_COLUMNS + INFO_COLUMNS)}"
        )
    names: list[str] = []
    groups: list[str] = []
    sides: list[str] = []
    numbers: list[list[float]] = []
    for line_no, row in enumerate(reader, start=2):
        where = f"{path}, line {line_no}"
        if None in row or any(row[c] is None for c in header):
            raise InputError(f"{where}: expected {len(header)} fields")
        name = row["name"].strip()
        if not name:
            raise InputError(f"{where}, column 'name': empty name")
        if name in names:
            raise InputError(
                f"{where}, column 'name': duplicate muscle name {name!r} "
                f"(first on line {names.index(name) + 2})"
            )
        side = row["side"].strip()
        if side not in _SIDES:
            raise InputError(f"{where}, column 'side': {side!r} is not one of l, r")
        values = []
        for col in _NUMERIC:
            raw = row[col].strip()
            try:
                value = float(raw)
            except ValueError:
                raise InputError(f"{where}, column {col!r}: {raw!r} is not a number") from None
            if not math.isfinite(value):
                raise InputError(f"{where}, column {col!r}: {raw!r} is not finite")
            if col in ("pcsa_cm2", "optimal_length_m", "passive_slack_length_m") and value <= 0:
                raise InputError(f"{where}, column {col!r}: must be > 0, got {raw!r}")
            values.append(value)
        if np.allclose(values[0:3], values[3:6], atol=1e-6, rtol=0):
            raise InputError(
                f"{where}: muscle {name!r} has its origin equal to its insertion ({values[0:3]} m)"
            )
        names.append(name)
        groups.append(row["group"].strip())
        sides.append(side)
        numbers.append(values)
    if not names:
        raise InputError(f"{path}: no muscle rows")
    arr = np.array(numbers)
    return MuscleSet(
        names=tuple(names),
        groups=tuple(groups),
        sides=tuple(sides),
        origin_S=arr[:, 0:3],
        insertion_T=arr[:, 3:6],
        pcsa=arr[:, 6] * CM2_TO_M2,
        optimal_length=arr[:, 7],
        passive_slack_length=arr[:, 8],
    )


def load_model(
    path: str | os.PathLike | None = None,
    *,
    body: TrunkBody | None = None,
    params: MuscleParameters | None = None,
) -> Model:
    """Load a muscle table (default: the bundled 48-fascicle set) into a validated Model."""
    muscles = read_muscle_table(bundled_path(BUNDLED_MODEL) if path is None else path)
    try:
        return build_model(
            ModelSpec(
                muscles=muscles, body=body or TrunkBody(), params=params or MuscleParameters()
            )
        )
    except ValueError as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path or 'bundled model'}: {exc}") from None


def write_muscle_table(model: Model, path: str | os.PathLike) -> None:
    """Write the model's muscles in the input CSV format (SI except pcsa_cm2)."""
    m = model.muscles
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(REQUIRED_COLUMNS)
        for i, name in enumerate(m.names):
            w.writerow(
                [
                    name,
                    m.groups[i],
                    m.sides[i],
                    *(repr(float(v)) for v in m.origin_S[i]),
                    *(repr(float(v)) for v in m.insertion_T[i]),
                    repr(float(m.pcsa[i] / CM2_TO_M2)),
                    repr(float(m.optimal_length[i])),
                    repr(float(m.passive_slack_length[i])),
                ]
            )
