"""The bundled muscle set: its derivation from the source data and its anatomical actions.

The moment arms here come from a small straight-line helper of this file (central
differences of the line length, rotation from scipy), independent of both the package's
kinematics and the derivation script's own helper.
"""

from __future__ import annotations

import csv
import importlib.util
import itertools
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "derive_trunk48.py"
BUNDLED_CSV = REPO / "src" / "spinestab" / "data" / "trunk48.csv"

#: Central-difference step [rad]: truncation error ~ h^2 L''' / 6 < 1e-12 m and rounding
#: ~ 1e-16 m / h ~ 1e-10 m, both far below MOMENT_ARM_TOL_M.
FD_STEP_RAD = 1e-6
#: A moment arm must exceed -1 um to count as having the expected sign: the bundled
#: coordinates are rounded to 10 um, and a moment arm within 1 um of zero has no sign.
MOMENT_ARM_TOL_M = 1e-6
#: Left lines are derived from the source's own left fascicles, whose coordinates are
#: rounded to 10 um in the source (e.g. 0.030893730 right vs -0.03089 left).
MIRROR_TOL_M = 2e-5

FLEXION_RANGE_DEG = np.arange(0.0, 60.0 + 1e-9, 5.0)
BEND_RANGE_DEG = (-20.0, -10.0, 0.0, 10.0, 20.0)
AXIAL_RANGE_DEG = (-20.0, -10.0, 0.0, 10.0, 20.0)

FLEXOR_GROUPS = ("RA", "EO", "IO")
EXTENSOR_GROUPS = ("LT", "IL", "LD", "PL")
#: The IO portion that the paper itself says acts as an extensor (Zeinali-Davarani 2008 §III).
EXTENSOR_PORTIONS = ("IO56",)

#: No line loses its anatomical flexion action inside 0-60 deg once the obliques are
#: re-attached (see derive_trunk48.correct_obliques); kept as a table so that a future
#: exception must be stated with its reason.
FLEXION_LIMITED: dict[str, str] = {}
#: Lines that keep their flexion action in the sagittal task but not everywhere in the
#: combined 3-D range (60 deg flexion with 20 deg bending and rotation).
FLEXION_3D_LIMITED = {
    "IO4": "flexion moment arm only +0.2 cm at 60 deg; combined bending/rotation tips it over",
}
#: Near-midline lines whose trunk end crosses the midline when the trunk bends 10-20 deg
#: to the opposite side about the single L5-S1 joint, so that their lateral moment arm
#: changes sign there.
LATERAL_LIMITED = {
    "RA": "insertion 3.4 cm from the midline, 26 cm above L5-S1",
    "LT78": "lateral moment arm 0.2 cm at upright",
    "LT910": "lateral moment arm 1.0 cm at upright",
}


def _load_script():
    spec = importlib.util.spec_from_file_location("derive_trunk48", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up here
    spec.loader.exec_module(module)
    return module


derive_trunk48 = _load_script()


@pytest.fixture(scope="module")
def derived():
    """(reproduction, bundled lines, worst deviations) from the script."""
    return derive_trunk48.derive()


def _read_bundled() -> dict[str, dict[str, object]]:
    with open(BUNDLED_CSV, newline="") as fh:
        rows = list(csv.DictReader(fh))
    out = {}
    for row in rows:
        out[row["name"]] = {
            "group": row["group"],
            "side": row["side"],
            "origin": np.array([float(row[f"origin_{a}_m"]) for a in "xyz"]),
            "insertion": np.array([float(row[f"insertion_{a}_m"]) for a in "xyz"]),
        }
    return out


BUNDLED = _read_bundled()
RIGHT_LINES = [name for name, row in BUNDLED.items() if row["side"] == "r"]


def _length(row: dict, q: np.ndarray) -> float:
    rot = Rotation.from_euler("ZXY", q).as_matrix()  # R_ST, spinestab.conventions
    return float(np.linalg.norm(rot @ row["insertion"] - row["origin"]))


def clinical_moment_arms(
    row: dict, flexion_deg: float, bend_right_deg: float, axial_left_deg: float
) -> np.ndarray:
    """(flexion, right bend, left axial) moment arms [m]: r = -dL/d(clinical angle)."""
    sign = np.array([-1.0, 1.0, 1.0])  # clinical angle = sign * q
    q = np.deg2rad([flexion_deg, bend_right_deg, axial_left_deg]) * sign
    out = np.empty(3)
    for k in range(3):
        dq = np.zeros(3)
        dq[k] = FD_STEP_RAD
        out[k] = -sign[k] * (_length(row, q + dq) - _length(row, q - dq)) / (2 * FD_STEP_RAD)
    return out


def _base(name: str) -> str:
    return name.rsplit("_", 1)[0]


def _expected_flexion_sign(name: str, three_d: bool) -> int:
    """+1 flexor, -1 extensor, 0 no required sagittal action (PS, QL).

    The extensor IO portion is checked in the paper's sagittal task only: its moment arm is
    -0.5 cm at upright, and lateral bending or axial rotation can make it a weak flexor.
    """
    group = BUNDLED[name]["group"]
    if _base(name) in EXTENSOR_PORTIONS:
        return 0 if three_d else -1
    if group in EXTENSOR_GROUPS:
        return -1
    return 1 if group in FLEXOR_GROUPS else 0


def _postures(three_d: bool):
    if not three_d:
        return [(f, 0.0, 0.0) for f in FLEXION_RANGE_DEG]
    return list(itertools.product(FLEXION_RANGE_DEG, BEND_RANGE_DEG, AXIAL_RANGE_DEG))


def _xfail_if(name: str, table: dict[str, str]):
    if _base(name) in table:
        return pytest.param(name, marks=pytest.mark.xfail(strict=True, reason=table[_base(name)]))
    return name


# ----------------------------------------------------------------------------------------
def test_reproduction_matches_reference(derived):
    _, _, worst = derived
    assert worst["point_m"][0] <= 1e-3
    assert worst["pcsa_rel"][0] <= 5e-3
    assert worst["optimal_length_m"][0] <= 1e-3


def test_reproduction_moment_arms_match_source_readme(derived):
    """The documented flexion moment arms of the reference lines (data/source README)."""
    reproduction, _, _ = derived
    table = derive_trunk48.flexion_table_cm(reproduction, ("EO12_r", "IO4_r", "RA_r"))
    np.testing.assert_allclose(table["EO12_r"], [8.6, -1.7, -10.7, -14.4, -15.3], atol=0.051)
    np.testing.assert_allclose(table["IO4_r"], [3.0, 1.1, -1.1, -3.0, -4.4], atol=0.051)
    np.testing.assert_allclose(table["RA_r"], [6.4, 8.4, 10.2, 11.6, 12.6], atol=0.051)


def test_committed_csv_is_the_script_output(derived):
    _, bundled, _ = derived
    assert BUNDLED_CSV.read_text() == derive_trunk48.to_csv_text(bundled), (
        "src/spinestab/data/trunk48.csv differs from `python scripts/derive_trunk48.py`"
    )


def test_csv_columns_in_order():
    with open(BUNDLED_CSV, newline="") as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == derive_trunk48.CSV_COLUMNS
    assert len(BUNDLED) == 48 and len(RIGHT_LINES) == 24


def test_only_the_oblique_rule_changes_the_reproduction(derived):
    reproduction, bundled, _ = derived
    changed = {
        a.name
        for a, b in zip(reproduction, bundled)
        if not (np.array_equal(a.origin, b.origin) and np.array_equal(a.insertion, b.insertion))
    }
    rules = {**derive_trunk48.SHEATH_REATTACHMENT, **derive_trunk48.ILIAC_CREST_REATTACHMENT}
    expected = {f"{base}_{s}" for base in rules for s in "rl"}
    assert changed == expected


@pytest.mark.parametrize("name", RIGHT_LINES)
def test_left_line_is_mirror_of_right(name):
    right, left = BUNDLED[name], BUNDLED[_base(name) + "_l"]
    mirror = np.array([1.0, 1.0, -1.0])
    assert left["group"] == right["group"]
    np.testing.assert_allclose(left["origin"], right["origin"] * mirror, atol=MIRROR_TOL_M, rtol=0)
    np.testing.assert_allclose(
        left["insertion"], right["insertion"] * mirror, atol=MIRROR_TOL_M, rtol=0
    )


@pytest.mark.parametrize(
    "name, three_d",
    [
        pytest.param(
            n,
            d,
            id=f"{n}-{'3d' if d else 'flexion'}",
            marks=(
                [
                    pytest.mark.xfail(
                        strict=True, reason=(FLEXION_3D_LIMITED if d else FLEXION_LIMITED)[_base(n)]
                    )
                ]
                if _base(n) in (FLEXION_3D_LIMITED if d else FLEXION_LIMITED)
                else []
            ),
        )
        for n in RIGHT_LINES
        for d in (False, True)
        if _expected_flexion_sign(n, d) != 0
    ],
)
def test_sagittal_action_kept(name, three_d):
    """Flexors stay flexors and extensors stay extensors over 0-60 deg (and the 3-D range).

    Lines with no required sagittal action (PS, QL: lateral benders; IO56 in 3-D) are not
    parametrised."""
    sign = _expected_flexion_sign(name, three_d)
    worst = min(sign * clinical_moment_arms(BUNDLED[name], *p)[0] for p in _postures(three_d))
    assert worst > -MOMENT_ARM_TOL_M, f"{name}: wrong-sign flexion moment arm {worst:.4f} m"


@pytest.mark.parametrize("name", [_xfail_if(n, LATERAL_LIMITED) for n in RIGHT_LINES])
def test_right_lines_bend_right_3d(name):
    """Every right-side line bends the trunk to the right over the 3-D range."""
    worst = min(clinical_moment_arms(BUNDLED[name], *p)[1] for p in _postures(True))
    assert worst > -MOMENT_ARM_TOL_M, f"{name}: left-bending moment arm {worst:.4f} m"


@pytest.mark.parametrize("name", RIGHT_LINES)
def test_right_lines_bend_right_in_sagittal_flexion(name):
    """Every right-side line bends the trunk to the right over 0-60 deg of flexion."""
    worst = min(clinical_moment_arms(BUNDLED[name], *p)[1] for p in _postures(False))
    assert worst > -MOMENT_ARM_TOL_M, f"{name}: left-bending moment arm {worst:.4f} m"


@pytest.mark.parametrize("name", ["EO12_r", "EO34_r", "IO123_r"])
def test_corrected_obliques_are_flexors_and_right_benders(name):
    """The lines the oblique rule moved pass the full 3-D check (the rule's purpose)."""
    arms = np.array([clinical_moment_arms(BUNDLED[name], *p) for p in _postures(True)])
    assert arms[:, 0].min() > 0.005  # stays a flexor by more than 0.5 cm
    assert arms[:, 1].min() > 0.0
