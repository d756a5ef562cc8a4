"""The scenario schema machinery: keys, ranges, limits and conversion of TOML values.

Every scenario table is a frozen dataclass whose fields are declared with :func:`_key`
(default, kind, unit, allowed range, documentation); :func:`_parse_table` checks a TOML
table against it (unknown keys, missing keys, types, ranges) and builds the dataclass.
Also the reader of motion-sample CSV files. Used by :mod:`spinestab.scenario.document`.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spinestab.conventions import CLINICAL_ANGLE_NAMES
from spinestab.errors import InputError

#: MPa -> Pa. Only specific tension is given in MPa, and only in scenario files.
MPA_TO_PA = 1e6
#: Highest sampling rate accepted. [Hz]
MAX_RATE_HZ = 1e5
#: Most frames per run: every frame holds ~3.5 kB of muscle Hessians (48 muscles).
MAX_FRAMES = 200_001
#: Shortest musculotendon path accepted along a motion: below it the line of action is
#: undefined. [m]
#: Largest specific tension a scenario takes [MPa]: the values used for skeletal muscle lie
#: below about 1.5 MPa (the bundled default 0.55); far above, the number is a unit error
#: (Pa typed as MPa), not a muscle.
MAX_SPECIFIC_TENSION_MPA = 10.0
#: Largest Bergmark coefficient accepted (k = q F / L; published values 1-50, the paper's 2-10):
#: beyond it a typing error (1e300 gave overflowing stiffness and numpy's warnings).
MAX_BERGMARK_Q = 1000.0
#: Most RK4 steps per motion sample a scenario takes: the reflex history grows with them
#: (10^9 asked for 745 GiB); 1000 refines a 1 kHz motion to 1 us steps.
MAX_SUBSTEPS = 1000
MIN_MUSCLE_LENGTH = 1e-6
#: Valid posture range per clinical angle [deg]: beyond it the straight-line muscle paths
#: are not trusted, and the Z-X-Y Cardan map nears its singularity at 90 deg bending.
POSTURE_RANGE_DEG = {
    "flexion": (-30.0, 90.0),
    "lateral_bend_right": (-45.0, 45.0),
    "axial_rotation_left": (-45.0, 45.0),
}

_NAME_PATTERN = re.compile(r"^[A-Za-z0-9_.-]+$")
_SAMPLE_TIME = "time_s"
_SAMPLE_ANGLES = tuple(f"{c}_deg" for c in CLINICAL_ANGLE_NAMES)


# --------------------------------------------------------------------------- key specs


@dataclass(frozen=True)
class _Range:
    """Allowed interval of a number; open ends are exclusive."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    why: str = ""

    def contains(self, x: float) -> bool:
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def __str__(self) -> str:
        if math.isinf(self.hi) and not math.isinf(self.lo):
            return f"{'>' if self.lo_open else '>='} {self.lo:g}"
        return (
            f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        )


_POSITIVE = _Range(0.0, lo_open=True)
_NON_NEGATIVE = _Range(0.0)
_RATE = _Range(0.0, MAX_RATE_HZ, lo_open=True)
_BERGMARK_Q = _Range(0.0, MAX_BERGMARK_Q, lo_open=True, why="published values are 1-50")


def _key(
    default: Any = dataclasses.MISSING,
    *,
    kind: Any,
    doc: str,
    unit: str = "",
    check: _Range | None = None,
    required: bool = False,
    factory=None,
    choices: tuple[str, ...] | None = None,
):
    """A scenario key: its kind (``"float"``, ``"float_or_false"``, ``"int"``,
    ``"float_list"``, ``"str"``, ``"bool"``, ``"path"``, ``"vec3"``, ``"mat3"``, a nested
    table class, a ``dict`` of variant classes, :class:`_Named` tables or a
    :class:`_TableList` of variant tables), unit, allowed
    range (of each element, for lists) or string choices, and description."""
    meta = {
        "kind": kind,
        "doc": doc,
        "unit": unit,
        "check": check,
        "required": required,
        "choices": choices,
    }
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class _Named:
    """Key kind of a table of tables keyed by free names (muscle or group names), each
    parsed as ``cls``; the names are checked against the model in :func:`build_forward`."""

    cls: type


@dataclass(frozen=True)
class _TableList:
    """Key kind of an array of tables (``[[load]]``), each selected by its ``type`` among
    ``variants`` and parsed as that class; the value is a tuple."""

    variants: dict


def _check_name(name: str) -> None:
    """A run name names the output folder: letters, digits, ``_``, ``-``, ``.``."""
    if not _NAME_PATTERN.match(name) or not any(ch.isalnum() for ch in name):
        raise InputError(
            f"name = {name!r}: use letters, digits, '_', '-' and '.' only "
            "and at least one letter or digit (it names the output folder)"
        )


def _check_frames(n: float, where: str) -> None:
    """``n`` frames (duration x rate + 1, a float: rounded only when printed, so that a
    product beyond the float range is the same error) within :data:`MAX_FRAMES`."""
    if not n <= MAX_FRAMES + 0.5:
        count = f"{round(n)}" if n < 1e15 else f"{n:.3g}"
        raise InputError(
            f"{where}: {count} frames exceed the limit of {MAX_FRAMES}; lower rate_hz "
            "or shorten the motion"
        )


def _type_name(value) -> str:
    return {
        bool: "boolean",
        int: "integer",
        float: "float",
        str: "string",
        list: "array",
        dict: "table",
    }.get(type(value), type(value).__name__)


def _number(value, path: str, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(
            f"{path}: expected a number{f' [{unit}]' if unit else ''}, got "
            f"{_type_name(value)} {value!r}"
        )
    value = float(value)
    if not math.isfinite(value):
        raise InputError(f"{path}: expected a finite number, got {value!r}")
    return value


def _matrix(value, path: str, shape: tuple[int, ...], unit: str) -> tuple:
    if not isinstance(value, list) or len(value) != shape[0]:
        raise InputError(
            f"{path}: expected an array of {shape[0]} "
            f"{'numbers' if len(shape) == 1 else 'arrays'} [{unit}], got {value!r}"
        )
    if len(shape) == 1:
        return tuple(_number(v, f"{path}[{i}]", unit) for i, v in enumerate(value))
    return tuple(_matrix(v, f"{path}[{i}]", shape[1:], unit) for i, v in enumerate(value))


def _convert(meta: Mapping[str, Any], value, path: str, base: Path):
    kind, unit = meta["kind"], meta["unit"]
    if isinstance(kind, dict):
        if not isinstance(value, dict):
            raise InputError(f"{path}: expected a table, got {_type_name(value)} {value!r}")
        tag = value.get("type")
        if tag is None:
            raise InputError(
                f"{path}.type: missing; allowed types: {', '.join(repr(t) for t in kind)}"
            )
        if tag not in kind:
            raise InputError(
                f"{path}.type = {tag!r}: allowed types: {', '.join(repr(t) for t in kind)}"
            )
        return _parse_table(kind[tag], value, path, base)
    if isinstance(kind, type):
        return _parse_table(kind, value, path, base)
    if isinstance(kind, _Named):
        if not isinstance(value, dict):
            raise InputError(
                f"{path}: expected a table of names, got {_type_name(value)} {value!r}"
            )
        return {
            name: _parse_table(kind.cls, entry, f"{path}.{name}", base)
            for name, entry in value.items()
        }
    if isinstance(kind, _TableList):
        if not isinstance(value, list):
            raise InputError(
                f"{path}: expected an array of tables ([[{path}]]), got {_type_name(value)} "
                f"{value!r}"
            )
        variants = {**meta, "kind": kind.variants}
        return tuple(_convert(variants, v, f"{path}[{i}]", base) for i, v in enumerate(value))
    if kind == "float_list":
        if not isinstance(value, list) or not value:
            raise InputError(
                f"{path}: expected a non-empty array of numbers"
                f"{f' [{unit}]' if unit not in ('', '-') else ''}, got "
                f"{_type_name(value)} {value!r}"
            )
        return tuple(
            _convert({**meta, "kind": "float"}, v, f"{path}[{i}]", base)
            for i, v in enumerate(value)
        )
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{path}: expected an integer, got {_type_name(value)} {value!r}")
        check = meta["check"]
        if check is not None and not check.contains(value):
            raise InputError(f"{path} = {value!r} is outside the allowed range {check}")
        return value
    if kind == "float_or_false":
        if value is False:
            return False
        if isinstance(value, bool):
            raise InputError(f"{path}: expected a number [{unit}] or false, got true")
        kind = "float"
    if kind == "float":
        value = _number(value, path, unit)
        check = meta["check"]
        if check is not None and not check.contains(value):
            raise InputError(
                f"{path} = {value!r}{f' {unit}' if unit not in ('', '-') else ''} is "
                f"outside the allowed range {check}"
                f"{f'; {check.why}' if check.why else ''}"
            )
        return value
    if kind in ("str", "path"):
        if not isinstance(value, str):
            raise InputError(f"{path}: expected a string, got {_type_name(value)} {value!r}")
        if kind == "str":
            if meta["choices"] is not None and value not in meta["choices"]:
                raise InputError(
                    f"{path} = {value!r}: allowed values: "
                    f"{', '.join(repr(c) for c in meta['choices'])}"
                )
            return value
        p = Path(value).expanduser()
        p = (p if p.is_absolute() else base / p).resolve()
        if p.is_dir():
            raise InputError(f"{path} = {value!r}: {str(p)!r} is a folder, not a file")
        if not p.is_file():
            raise InputError(f"{path} = {value!r}: no such file {str(p)!r}")
        return p
    if kind == "bool":
        if not isinstance(value, bool):
            raise InputError(f"{path}: expected true or false, got {_type_name(value)} {value!r}")
        return value
    if kind == "vec3":
        return _matrix(value, path, (3,), unit)
    if kind == "mat3":
        return _matrix(value, path, (3, 3), unit)
    raise AssertionError(f"unknown key kind {kind!r}")


def _parse_table(cls, data, where: str, base: Path):
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a table, got {_type_name(data)} {data!r}")
    specs = dataclasses.fields(cls)
    allowed = [f.name for f in specs]
    unknown = [k for k in data if k not in allowed]
    if unknown:
        label = f"[{where}]" if where else "top level"
        raise InputError(
            f"{label}: unknown key(s) {', '.join(map(repr, unknown))}; "
            f"allowed keys: {', '.join(allowed)}"
        )
    values = {}
    for f in specs:
        path = f"{where}.{f.name}" if where else f.name
        if f.name in data:
            values[f.name] = _convert(f.metadata, data[f.name], path, base)
        elif f.metadata["required"]:
            what = "table" if isinstance(f.metadata["kind"], (dict, type)) else "key"
            raise InputError(f"{path}: missing required {what}")
        elif isinstance(f.metadata["kind"], type) and f.default_factory is not dataclasses.MISSING:
            # an omitted table is an empty one, so that its cross-key checks still run
            values[f.name] = _parse_table(f.metadata["kind"], {}, path, base)
    obj = cls(**values)
    finish = getattr(cls, "_finish", None)
    return finish(obj, where or "scenario") if finish else obj


def _items(obj) -> list[tuple[str, Any]]:
    return [
        (f.name, getattr(obj, f.name))
        for f in dataclasses.fields(obj)
        if getattr(obj, f.name) is not None
    ]
