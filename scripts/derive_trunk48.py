#!/usr/bin/env python
"""Derive spinestab's bundled 48-line trunk muscle set from the Christophy (2012) model.

Run from the repository root::

    python scripts/derive_trunk48.py           # writes src/spinestab/data/trunk48.csv
    python scripts/derive_trunk48.py --check   # only verifies; exits 1 on any mismatch

Stages
------
1. **Parse** the source: the 238 fascicles of ``ChristophyMuscle.txt`` (path points in
   each body's frame) and the body origins from the joint offsets of the skeleton
   ``.osim``. Every point is expressed in the pelvis frame S (origin at the L5-S1 joint
   centre, X anterior, Y superior, Z right; see ``spinestab.conventions``) at upright
   (all source coordinates zero).
2. **Reproduce** ``data/source/trunk48_reference.csv``: select the fascicles that cross
   L5-S1, apply the source errata, lump them into the 48 lines of the reference table
   (``data/source/README.md``) and check the result against the reference (points 1 mm,
   PCSA 0.5 %, fibre lengths 1 mm). This is the independent check of stages 1-2.
3. **Correct** the lines for the bundled default: the pelvis-side attachment of the
   oblique abdominal lines (:func:`correct_obliques`).
4. **Write** the CSV, with the per-line lengths a length-normalisation rule needs
   (:func:`normalisation_lengths`).

Only numpy and the standard library are used, so the derivation reruns anywhere.
"""

from __future__ import annotations

import argparse
import csv
import io
import re
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from spinestab.conventions import CLINICAL_SIGN, from_clinical_deg
from spinestab.io.muscle_table import INFO_COLUMNS, REQUIRED_COLUMNS

REPO = Path(__file__).resolve().parents[1]
SOURCE_DIR = REPO / "data" / "source"
MUSCLE_FILE = SOURCE_DIR / "christophy2012" / "ChristophyMuscle.txt"
OSIM_FILE = SOURCE_DIR / "christophy2012" / "Christophy2012_axialRotationUpd_skeletonOnly.osim"
REFERENCE_CSV = SOURCE_DIR / "trunk48_reference.csv"
OUTPUT_CSV = REPO / "src" / "spinestab" / "data" / "trunk48.csv"

#: The joint whose child-frame location is the L5-S1 centre J (origin of frames S and T).
L5S1_JOINT = "L5_S1_IVDjnt"

#: Specific tension the source used to turn PCSA into max isometric force [N/cm^2]
#: (the value stated with the reference CSV; ``data/source/README.md``).
SOURCE_SPECIFIC_TENSION_N_PER_CM2 = 46.0

#: Bodies fixed to the pelvis (ground) in spinestab.
PELVIS_BODIES = frozenset({"pelvis", "sacrum"})
#: Bodies fixed to the rigid trunk (thorax and L1-L5 together; the arms are not modelled).
TRUNK_BODIES = frozenset(
    {"lumbar1", "lumbar2", "lumbar3", "lumbar4", "lumbar5", "torso", "r_humerus", "l_humerus"}
)
#: The abdominal-sheath helper body of the source, absent from the skeleton .osim.
SHEATH_BODY = "Abdomen"

#: Body origins that the skeleton .osim does not contain, in the source's ground frame [m].
#: Taken from the ArtiSynth port that distributes ChristophyMuscle.txt (amir-abdi/artisynth-rl,
#: ``LumbarSpineBaseModel.java``: ``addAbdomen`` places the sheath at (-0.008, 1.091, 0), and
#: ``addRigidBodies`` places the humeri at (-0.08049, 1.38654, +/-0.16907)). Relative to L5-S1
#: the sheath is at (0.090, 0.090, 0), as ``data/source/README.md`` states.
EXTRA_BODY_ORIGINS_GROUND = {
    SHEATH_BODY: (-0.008, 1.091, 0.0),
    "r_humerus": (-0.08049, 1.38654, 0.16907),
    "l_humerus": (-0.08049, 1.38654, -0.16907),
}

#: Erratum: the rectus abdominis optimal fibre length [m] (Christophy 2012's own formula and
#: table; one copy of the source file has 0.2238 m).
RA_OPTIMAL_FIBRE_LENGTH_M = 0.2986
RA_FASCICLES = ("rect_abd_r", "rect_abd_l")
#: Erratum: the source's left T12 longissimus fascicle is a verbatim copy of the right one;
#: it is replaced by the z-mirror of the right one.
MIRRORED_ERRATUM = {"LTpT_T12_l": "LTpT_T12_r"}

#: Fascicles whose sheath point is trunk-fixed in the reproduction (README: IO1-3); the sheath
#: points of all other fascicles (EO1-4) are pelvis-fixed there.
SHEATH_TRUNK_FIXED = frozenset({"IO1", "IO2", "IO3"})

#: The 24 lines per side: (line name without side, group, member fascicles without side).
#: The table of ``data/source/README.md``; the paper's groups (Zeinali-Davarani 2008 §II-A).
LINES = (
    ("RA", "RA", ("rect_abd",)),
    ("EO12", "EO", ("EO1", "EO2")),
    ("EO34", "EO", ("EO3", "EO4")),
    ("EO56", "EO", ("EO5", "EO6")),
    ("IO123", "IO", ("IO1", "IO2", "IO3")),
    ("IO4", "IO", ("IO4",)),
    ("IO56", "IO", ("IO5", "IO6")),
    ("LT78", "LT", ("LTpT_T7", "LTpT_R7", "LTpT_T8", "LTpT_R8")),
    ("LT910", "LT", ("LTpT_T9", "LTpT_R9", "LTpT_T10", "LTpT_R10")),
    ("LT1112", "LT", ("LTpT_T11", "LTpT_R11", "LTpT_T12", "LTpT_R12")),
    ("IL56", "IL", ("IL_R5", "IL_R6")),
    ("IL78", "IL", ("IL_R7", "IL_R8")),
    ("IL910", "IL", ("IL_R9", "IL_R10")),
    ("IL1112", "IL", ("IL_R11", "IL_R12")),
    ("LD", "LD", ("LD_Il",)),
    ("PL_IL12", "PL", ("IL_L1", "IL_L2")),
    ("PL_IL34", "PL", ("IL_L3", "IL_L4")),
    ("PL_LT123", "PL", ("LTpL_L1", "LTpL_L2", "LTpL_L3")),
    ("PL_LT45", "PL", ("LTpL_L4", "LTpL_L5")),
    ("PS_up", "PS", ("Ps_L1_VB", "Ps_L1_TP", "Ps_L1_L2_IVD", "Ps_L2_TP")),
    ("PS_mid", "PS", ("Ps_L2_L3_IVD", "Ps_L3_TP", "Ps_L3_L4_IVD")),
    ("PS_low", "PS", ("Ps_L4_TP", "Ps_L4_L5_IVD", "Ps_L5_TP", "Ps_L5_VB")),
    (
        "QL_post",
        "QL",
        (
            "QL_post_I.1-L3",
            "QL_post_I.2-L4",
            "QL_post_I.2-L3",
            "QL_post_I.2-L2",
            "QL_post_I.3-L1",
            "QL_post_I.3-L2",
            "QL_post_I.3-L3",
        ),
    ),
    (
        "QL_ant",
        "QL",
        (
            "QL_ant_I.2-T12",
            "QL_ant_I.3-T12",
            "QL_ant_I.2-12.1",
            "QL_ant_I.3-12.1",
            "QL_ant_I.3-12.2",
            "QL_ant_I.3-12.3",
        ),
    ),
)
SIDES = ("r", "l")
#: Source fascicles that cross L5-S1 but belong to none of the paper's groups.
EXCLUDED_CROSSING_PREFIXES = ("MF_",)  # lumbar multifidus (see data/source/README.md)

#: Reproduction tolerances (the brief of the reference: 1 mm, 0.5 %, 1 mm).
POINT_TOL_M = 1e-3
PCSA_REL_TOL = 5e-3
LENGTH_TOL_M = 1e-3

# --- Oblique correction (stage 3); see correct_obliques() for the rule and its sources. ---
#: Sheath-borne oblique lines -> (end replaced, end of the same-side rectus abdominis line
#: that replaces it). EO1-4 run inferomedially into the aponeurosis, so their force reaches
#: bone caudally at the pubic crest (RA's pelvic attachment); IO1-3 run superomedially into
#: it, so theirs reaches bone cranially at the costal cartilages (RA's thoracic attachment).
SHEATH_REATTACHMENT = {
    "EO12": ("origin", "origin"),
    "EO34": ("origin", "origin"),
    "IO123": ("insertion", "insertion"),
}
#: Iliac-crest lines whose pelvic point lies above L5-S1 -> the line whose pelvic point
#: (the most anterior iliac-crest point of the source, level with L5-S1) replaces it.
ILIAC_CREST_REATTACHMENT = {
    "EO56": "IO123",
    "IO4": "IO123",
}
#: The line whose attachments are the skeletal ends of the rectus sheath.
RECTUS_SHEATH_LINE = "RA"

#: Postures of the moment-arm tables [deg of flexion].
FLEXION_TABLE_DEG = (0.0, 15.0, 30.0, 45.0, 60.0)
#: Central-difference step for moment arms [rad]; the error is O(h^2 * L''') << 0.1 mm.
MOMENT_ARM_STEP_RAD = 1e-5

CSV_COLUMNS = REQUIRED_COLUMNS + INFO_COLUMNS  # the package's muscle-table format


@dataclass(frozen=True)
class Fascicle:
    """One source fascicle.

    Attributes
    ----------
    name : str
        Source name, e.g. ``"EO1_r"``.
    points : tuple of (str, numpy.ndarray)
        Path points in file order: (body, position in the body frame [m]).
    max_force : float
        Maximum isometric force [N].
    optimal_fibre_length : float
        Optimal fibre length [m].
    tendon_slack_length : float
        Tendon slack length [m].
    """

    name: str
    points: tuple
    max_force: float
    optimal_fibre_length: float
    tendon_slack_length: float

    @property
    def pcsa_cm2(self) -> float:
        """Physiological cross-sectional area [cm^2] implied by the source's specific tension."""
        return self.max_force / SOURCE_SPECIFIC_TENSION_N_PER_CM2


@dataclass(frozen=True)
class Line:
    """One straight-line muscle of the bundled set, upright, in frame S.

    Attributes
    ----------
    name, group, side : str
        Line name (e.g. ``"EO12_r"``), paper group, ``"r"`` or ``"l"``.
    origin : numpy.ndarray
        Pelvis-side end [m], fixed in S.
    insertion : numpy.ndarray
        Trunk-side end [m] at upright, fixed in T.
    pcsa_cm2 : float
        Summed PCSA [cm^2].
    fibre_optimal_length, tendon_slack_length : float
        PCSA-weighted optimal fibre length and tendon slack length [m].
    """

    name: str
    group: str
    side: str
    origin: np.ndarray
    insertion: np.ndarray
    pcsa_cm2: float
    fibre_optimal_length: float
    tendon_slack_length: float

    @property
    def upright_length(self) -> float:
        """Straight-line length at q = 0 [m]."""
        return float(np.linalg.norm(self.insertion - self.origin))


# ----------------------------------------------------------------------------------------
# Stage 1: parsing
# ----------------------------------------------------------------------------------------
def _vector(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split()])


def read_body_origins(osim_path: Path = OSIM_FILE) -> dict[str, np.ndarray]:
    """Body-frame origins relative to the L5-S1 centre, upright [m].

    Each body's origin in ground is its parent's origin + ``location_in_parent`` -
    ``location`` (the joint frame's position in parent and child). All joint orientations
    are zero in the source (asserted), so every body frame is parallel to ground. The
    bodies the skeleton file lacks come from :data:`EXTRA_BODY_ORIGINS_GROUND`.

    Parameters
    ----------
    osim_path : Path
        The skeleton-only OpenSim model.

    Returns
    -------
    dict
        Body name -> origin (3,) in frame S [m].
    """
    root = ET.parse(osim_path).getroot()
    joints = {}  # child body -> (parent, location_in_parent, location, joint name)
    for body in root.iter("Body"):
        holder = body.find("Joint")
        for joint in [] if holder is None else list(holder):
            parent = joint.findtext("parent_body").strip()
            for tag in ("orientation_in_parent", "orientation"):
                if np.any(_vector(joint.findtext(tag)) != 0.0):
                    raise ValueError(f"{joint.get('name')}: rotated joint frames are not handled")
            joints[body.get("name")] = (
                parent,
                _vector(joint.findtext("location_in_parent")),
                _vector(joint.findtext("location")),
                joint.get("name"),
            )

    ground = {"ground": np.zeros(3)}

    def origin_in_ground(name: str) -> np.ndarray:
        if name not in ground:
            parent, in_parent, in_child, _ = joints[name]
            ground[name] = origin_in_ground(parent) + in_parent - in_child
        return ground[name]

    for name in joints:
        origin_in_ground(name)
    (l5s1_child,) = [c for c, j in joints.items() if j[3] == L5S1_JOINT]
    centre = ground[l5s1_child] + joints[l5s1_child][2]  # joint frame in the child body
    origins = {name: pos - centre for name, pos in ground.items() if name != "ground"}
    for name, pos in EXTRA_BODY_ORIGINS_GROUND.items():
        origins[name] = np.asarray(pos) - centre
    return origins


def read_fascicles(path: Path = MUSCLE_FILE) -> dict[str, Fascicle]:
    """Parse ``ChristophyMuscle.txt``.

    Parameters
    ----------
    path : Path
        The artisynth-rl text export of the Christophy (2012) model.

    Returns
    -------
    dict
        Fascicle name -> :class:`Fascicle`, in file order.
    """
    text = path.read_text()
    fascicles = {}
    for name, body in re.findall(r"beginmuscle (\S+)\n(.*?)endmuscle", text, re.S):
        points = tuple(
            (seg, np.array([float(x), float(y), float(z)]))
            for x, y, z, seg in re.findall(
                r"^\s*(\S+)\s+(\S+)\s+(\S+)\s+segment\s+(\S+)", body, re.M
            )
        )

        def number(key: str, body: str = body) -> float:  # this muscle's block
            return float(re.search(rf"^{key}\s+(\S+)", body, re.M).group(1))

        fascicles[name] = Fascicle(
            name=name,
            points=points,
            max_force=number("max_force"),
            optimal_fibre_length=number("optimal_fiber_length"),
            tendon_slack_length=number("tendon_slack_length"),
        )
    return fascicles


def _is_trunk_fixed(body: str, fascicle_name: str) -> bool:
    """Whether a path point's body moves with the trunk (reproduction-stage sheath rule)."""
    if body == SHEATH_BODY:
        return fascicle_name.rsplit("_", 1)[0] in SHEATH_TRUNK_FIXED
    if body in TRUNK_BODIES:
        return True
    if body in PELVIS_BODIES:
        return False
    raise ValueError(f"{fascicle_name}: unknown body {body!r}")


def path_in_s(fascicle: Fascicle, origins: dict[str, np.ndarray]) -> list[tuple[bool, np.ndarray]]:
    """The fascicle's path from its pelvis side, points in S at upright.

    Returns
    -------
    list of (bool, numpy.ndarray)
        (trunk-fixed?, position [m]) from the pelvis-side end to the trunk-side end. The
        source lists some paths from the trunk side (e.g. EO2-6); they are reversed.
    """
    pts = [(_is_trunk_fixed(b, fascicle.name), origins[b] + p) for b, p in fascicle.points]
    if pts[0][0] and not pts[-1][0]:
        pts.reverse()
    return pts


def crosses_l5s1(fascicle: Fascicle, origins: dict[str, np.ndarray]) -> bool:
    """True if the path runs from a pelvis-fixed end to a trunk-fixed end exactly once."""
    flags = [t for t, _ in path_in_s(fascicle, origins)]
    return (not flags[0]) and flags[-1] and flags == sorted(flags)


def fascicle_line(
    fascicle: Fascicle, origins: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Straight line of a crossing fascicle: (pelvis-side end, trunk-side end) in S [m].

    Via points and wrap surfaces are dropped (the paper's lines are straight, §II-A).
    For psoas the pelvis-side end is the source's pelvic-brim point (the femur is not
    modelled).
    """
    pts = path_in_s(fascicle, origins)
    return pts[0][1], pts[-1][1]


# ----------------------------------------------------------------------------------------
# Stage 2: reproduction of the reference
# ----------------------------------------------------------------------------------------
def mirror_z(v: np.ndarray) -> np.ndarray:
    """Mirror a point or array of points through the sagittal plane (z -> -z)."""
    return np.asarray(v) * np.array([1.0, 1.0, -1.0])


def apply_errata(
    fascicles: dict[str, Fascicle], origins: dict[str, np.ndarray]
) -> dict[str, tuple[Fascicle, np.ndarray, np.ndarray]]:
    """Crossing fascicles with the source errata applied, keyed by their true side.

    Errata (``data/source/README.md``): the left T12 longissimus is the mirror of the right
    one; the rectus abdominis side labels are swapped (side taken from the sign of z);
    the rectus abdominis optimal fibre length is :data:`RA_OPTIMAL_FIBRE_LENGTH_M`.

    Returns
    -------
    dict
        ``"<fascicle>_<side>"`` -> (fascicle, pelvis-side end, trunk-side end), for every
        fascicle crossing L5-S1 except :data:`EXCLUDED_CROSSING_PREFIXES`.
    """
    out = {}
    for name, fas in fascicles.items():
        if name.startswith(EXCLUDED_CROSSING_PREFIXES) or not crosses_l5s1(fas, origins):
            continue
        origin, insertion = fascicle_line(fas, origins)
        if name in MIRRORED_ERRATUM:
            origin, insertion = (
                mirror_z(p) for p in fascicle_line(fascicles[MIRRORED_ERRATUM[name]], origins)
            )
        base, side = name.rsplit("_", 1)
        if name in RA_FASCICLES:
            side = "r" if origin[2] > 0 else "l"
            fas = replace(fas, optimal_fibre_length=RA_OPTIMAL_FIBRE_LENGTH_M)
        key = f"{base}_{side}"
        if key in out:
            raise ValueError(f"two fascicles map to {key}")
        out[key] = (fas, origin, insertion)
    return out


def lump(
    name: str, group: str, side: str, members: list[tuple[Fascicle, np.ndarray, np.ndarray]]
) -> Line:
    """Lump fascicles into one line: PCSA summed; points and lengths PCSA-weighted."""
    w = np.array([f.pcsa_cm2 for f, _, _ in members])
    wn = w / w.sum()
    return Line(
        name=name,
        group=group,
        side=side,
        origin=wn @ np.array([o for _, o, _ in members]),
        insertion=wn @ np.array([i for _, _, i in members]),
        pcsa_cm2=float(w.sum()),
        fibre_optimal_length=float(wn @ [f.optimal_fibre_length for f, _, _ in members]),
        tendon_slack_length=float(wn @ [f.tendon_slack_length for f, _, _ in members]),
    )


def reproduce(fascicles: dict[str, Fascicle], origins: dict[str, np.ndarray]) -> list[Line]:
    """The 48 lines of the reference, in reference order (right side, then left).

    Raises
    ------
    ValueError
        If the crossing fascicles and the members of :data:`LINES` differ, so that no
        crossing fascicle is silently dropped or counted twice.
    """
    crossing = apply_errata(fascicles, origins)
    used = {f"{m}_{s}" for _, _, members in LINES for m in members for s in SIDES}
    if used != set(crossing):
        raise ValueError(
            f"line members != crossing fascicles: missing {sorted(set(crossing) - used)}, "
            f"unknown {sorted(used - set(crossing))}"
        )
    return [
        lump(f"{base}_{side}", group, side, [crossing[f"{m}_{side}"] for m in members])
        for side in SIDES
        for base, group, members in LINES
    ]


def read_reference(path: Path = REFERENCE_CSV) -> list[dict[str, str]]:
    """Rows of the reference CSV as dictionaries of strings."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def reference_deviations(
    lines: list[Line], reference: list[dict[str, str]]
) -> dict[str, tuple[float, str]]:
    """Worst deviation of the reproduction from the reference, per quantity.

    Returns
    -------
    dict
        ``"point_m"``, ``"pcsa_rel"``, ``"optimal_length_m"`` -> (worst value, line name).
        Also raises ``ValueError`` if names, groups or sides differ.
    """
    if [(l.name, l.group, l.side) for l in lines] != [
        (r["name"], r["group"], r["side"]) for r in reference
    ]:
        raise ValueError("line names, groups or sides differ from the reference")
    worst = {"point_m": (0.0, ""), "pcsa_rel": (0.0, ""), "optimal_length_m": (0.0, "")}
    for line, ref in zip(lines, reference):
        ref_o = np.array([float(ref[f"origin_{a}"]) for a in "xyz"])
        ref_i = np.array([float(ref[f"insertion_{a}"]) for a in "xyz"])
        values = {
            "point_m": max(np.abs(line.origin - ref_o).max(), np.abs(line.insertion - ref_i).max()),
            "pcsa_rel": abs(line.pcsa_cm2 / float(ref["pcsa_cm2"]) - 1.0),
            "optimal_length_m": abs(line.fibre_optimal_length - float(ref["optimal_length_m"])),
        }
        for key, value in values.items():
            if value > worst[key][0]:
                worst[key] = (float(value), line.name)
    return worst


def check_reproduction(
    lines: list[Line], reference: list[dict[str, str]]
) -> dict[str, tuple[float, str]]:
    """Raise ``AssertionError`` unless the reproduction is within tolerance of the reference."""
    worst = reference_deviations(lines, reference)
    limits = {"point_m": POINT_TOL_M, "pcsa_rel": PCSA_REL_TOL, "optimal_length_m": LENGTH_TOL_M}
    bad = {k: v for k, v in worst.items() if v[0] > limits[k]}
    if bad:
        raise AssertionError(f"reproduction differs from {REFERENCE_CSV.name}: {bad}")
    return worst


# ----------------------------------------------------------------------------------------
# Moment arms (straight lines, for the checks and the README tables)
# ----------------------------------------------------------------------------------------
def rotation_st(q: np.ndarray) -> np.ndarray:
    """``R_ST = Rz(q0) Rx(q1) Ry(q2)`` (``spinestab.conventions``)."""
    c0, s0 = np.cos(q[0]), np.sin(q[0])
    c1, s1 = np.cos(q[1]), np.sin(q[1])
    c2, s2 = np.cos(q[2]), np.sin(q[2])
    rz = np.array([[c0, -s0, 0.0], [s0, c0, 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c1, -s1], [0.0, s1, c1]])
    ry = np.array([[c2, 0.0, s2], [0.0, 1.0, 0.0], [-s2, 0.0, c2]])
    return rz @ rx @ ry


def line_length(line: Line, q: np.ndarray) -> float:
    """Straight-line length [m] at posture q [rad]."""
    return float(np.linalg.norm(rotation_st(q) @ line.insertion - line.origin))


def clinical_moment_arms(
    line: Line, flexion_deg: float, bend_right_deg: float = 0.0, axial_left_deg: float = 0.0
) -> np.ndarray:
    """Moment arms [m] as (flexion, right lateral bending, left axial rotation), + = that action.

    A line that shortens when the posture moves in a clinical direction has a positive
    moment arm in that direction: ``r = -dL/d(clinical angle)``, by central differences.
    """
    q0 = from_clinical_deg([flexion_deg, bend_right_deg, axial_left_deg])
    sign = CLINICAL_SIGN  # clinical angle = sign * q
    h = MOMENT_ARM_STEP_RAD
    out = np.empty(3)
    for k in range(3):
        dq = np.zeros(3)
        dq[k] = h
        out[k] = -sign[k] * (line_length(line, q0 + dq) - line_length(line, q0 - dq)) / (2 * h)
    return out


def flexion_table_cm(lines: list[Line], names: tuple[str, ...]) -> dict[str, list[float]]:
    """Flexion moment arms [cm] at :data:`FLEXION_TABLE_DEG` for the named lines."""
    by_name = {l.name: l for l in lines}
    return {
        n: [100 * clinical_moment_arms(by_name[n], a)[0] for a in FLEXION_TABLE_DEG] for n in names
    }


# ----------------------------------------------------------------------------------------
# Stage 3: corrections for the bundled default
# ----------------------------------------------------------------------------------------
def correct_obliques(lines: list[Line]) -> list[Line]:
    """Carry the sheath-borne oblique lines to their skeletal attachments.

    Rule (the bundled default): an oblique fascicle that ends in the abdominal aponeurosis
    (the source's ``Abdomen`` sheath body: EO1-4 and IO1-3) transmits its force along the
    rectus sheath / linea semilunaris to the sheath's skeletal attachment, and its straight
    line is drawn to that attachment instead of to the sheath point. McGill (1996) showed
    that this reinterpretation of the obliques' line of action, "through the linea
    semilunaris ... to eventual skeletal attachment", is what lets a model reach measured
    trunk flexion moments (J Biomech 29(7):973-977, doi:10.1016/0021-9290(95)00148-4). The
    aponeurosis of the external oblique ends on the linea alba, pubic crest and pubic
    tubercle; that of the internal oblique on the linea alba and, through the rectus sheath,
    on the lower costal cartilages (standard anatomy, e.g. Gray's Anatomy; for the external
    oblique also https://anatomy.app/article/39/488). The
    source has exactly one skeletal point on each end of the rectus sheath, the attachments
    of rectus abdominis (pubic crest; costal cartilages 5-7 and xiphoid), so:

    * EO12, EO34 (fibres running inferomedially): origin := the same side's RA origin;
    * IO123 (fibres running superomedially from the iliac crest): insertion := the same
      side's RA insertion.

    Why: with the sheath pelvis-fixed, EO12/EO34 swing behind L5-S1 in flexion and become
    the strongest "extensors" (-15 cm at 60 deg); with it trunk-fixed, IO123 does the same
    beyond 40 deg.

    Second rule, for the fleshy iliac-crest lines EO56 and IO4: their pelvic points lie
    4 cm above L5-S1 on the lateral crest, and in a single-joint model 60 deg of flexion
    swings the lower ribs down to that level, so the lines pass behind the joint and turn
    extensor beyond about 40 deg (EO56) and 22 deg (IO4), which these muscles are not. Both
    muscles also arise from the anterior iliac crest (external oblique: anterior half of the
    outer lip; internal oblique: anterior two-thirds of the crest and the lateral inguinal
    ligament; standard anatomy, e.g. Gray's Anatomy), so their pelvic end is moved to the
    source's most anterior crest point, the same side's IO1-3 pelvic point, level with
    L5-S1. In the real trunk about a third of a 60 deg trunk flexion is pelvic rotation,
    which keeps the ribs above the crest; this rule stands in for it. IO5-6 are left as
    they are: the paper itself reports one IO portion acting as an extensor (§III).

    PCSA and the source's fibre and tendon lengths are kept; the new upright length includes
    the aponeurotic path.

    Parameters
    ----------
    lines : list of Line
        The reproduction (stage 2).

    Returns
    -------
    list of Line
        The same lines, in the same order, with the three sheath-borne lines per side moved.
    """
    by_name = {line.name: line for line in lines}
    out = []
    for line in lines:
        base = line.name.rsplit("_", 1)[0]
        if base in SHEATH_REATTACHMENT:
            end, rectus_end = SHEATH_REATTACHMENT[base]
            rectus = by_name[f"{RECTUS_SHEATH_LINE}_{line.side}"]
            line = replace(line, **{end: getattr(rectus, rectus_end).copy()})
        elif base in ILIAC_CREST_REATTACHMENT:
            crest = by_name[f"{ILIAC_CREST_REATTACHMENT[base]}_{line.side}"]
            line = replace(line, origin=crest.origin.copy())
        out.append(line)
    return out


# ----------------------------------------------------------------------------------------
# Stage 4: lengths and output
# ----------------------------------------------------------------------------------------
#: Passive slack length as a fraction of the upright length (see normalisation_lengths).
PASSIVE_SLACK_FRACTION = 0.9


def normalisation_lengths(line: Line) -> tuple[float, float]:
    """Optimal length and passive slack length [m] that the muscle model normalises by.

    The paper's muscle has no tendon (Zeinali-Davarani 2008 §IV) and takes lengths from the
    upright origin-insertion coordinates (§II.E), so the optimal length of every line is
    its upright straight-line length: each muscle is at the peak of its active
    force-length curve upright (NOTES §2). Using the source's fibre lengths with a rigid
    tendon instead would stretch the short lumbar fibres (2-7 cm) by 100-200 % at 60 deg
    and is not usable in a single-joint model.

    The passive slack length is ``PASSIVE_SLACK_FRACTION`` = 0.9 of the upright length, a
    calibration of one global number, chosen because:

    * with slack at upright length the set cannot brake the paper's movement: the
      extension capacity at 0.8 s is 115 N·m against the 136 N·m needed;
    * with 0.9 the movement is feasible at every frame (narrowly: extension capacity
      138.7 N·m at 0.8 s, smallest margin 2.2 N·m), the passive share of the total muscle
      force at 60 deg is 46 % (paper Fig. 4c: about 60 %), and the upright resting tension
      is 0.9 % of f_max per muscle; the PL group then carries 1.1 f_max of passive force at
      60 deg (its shortest line 2.4 f_max);
    * 0.85 would give 70 % but the PL group would carry 1.7 f_max (one line 3.7 f_max).

    Parameters
    ----------
    line : Line
        One line of the bundled set.

    Returns
    -------
    (float, float)
        ``(optimal_length_m, passive_slack_length_m)``.
    """
    return line.upright_length, PASSIVE_SLACK_FRACTION * line.upright_length


def to_csv_text(lines: list[Line]) -> str:
    """The bundled CSV as text (fixed formatting, so reruns are byte-identical)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for line in lines:
        optimal, slack = normalisation_lengths(line)
        writer.writerow(
            [line.name, line.group, line.side]
            + [f"{v:.5f}" for v in (*line.origin, *line.insertion)]
            + [f"{line.pcsa_cm2:.3f}"]
            + [f"{v:.5f}" for v in (optimal, slack, line.upright_length)]
            + [f"{line.fibre_optimal_length:.4f}", f"{line.tendon_slack_length:.4f}"]
        )
    return buf.getvalue()


def derive() -> tuple[list[Line], list[Line], dict[str, tuple[float, str]]]:
    """Run stages 1-3.

    Returns
    -------
    (list of Line, list of Line, dict)
        The reproduction, the corrected bundled set, and the worst reproduction deviations.
    """
    origins = read_body_origins()
    fascicles = read_fascicles()
    reproduction = reproduce(fascicles, origins)
    worst = check_reproduction(reproduction, read_reference())
    bundled = correct_obliques(reproduction)
    return reproduction, bundled, worst


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="verify only; write nothing")
    args = parser.parse_args(argv)

    reproduction, bundled, worst = derive()
    print(
        "reproduction vs reference, worst: "
        f"point {1e3 * worst['point_m'][0]:.3f} mm ({worst['point_m'][1]}), "
        f"PCSA {100 * worst['pcsa_rel'][0]:.3f} % ({worst['pcsa_rel'][1]}), "
        f"optimal fibre length {1e3 * worst['optimal_length_m'][0]:.3f} mm "
        f"({worst['optimal_length_m'][1]})"
    )
    names = tuple(f"{b}_r" for b, g, _ in LINES if g in ("EO", "IO", "RA"))
    before, after = flexion_table_cm(reproduction, names), flexion_table_cm(bundled, names)
    print("flexion moment arm [cm] at " + "/".join(f"{a:g}" for a in FLEXION_TABLE_DEG) + " deg:")
    for n in names:
        fmt = "/".join(f"{v:+.1f}" for v in before[n])
        fmt_after = "/".join(f"{v:+.1f}" for v in after[n])
        print(f"  {n:8s} reference {fmt:32s} bundled {fmt_after}")

    text = to_csv_text(bundled)
    if args.check:
        if not OUTPUT_CSV.exists() or OUTPUT_CSV.read_text() != text:
            print(
                f"{OUTPUT_CSV.relative_to(REPO)} is not the output of this script", file=sys.stderr
            )
            return 1
        print(f"{OUTPUT_CSV.relative_to(REPO)} is up to date")
        return 0
    OUTPUT_CSV.parent.mkdir(parents=True, exist_ok=True)
    OUTPUT_CSV.write_text(text)
    print(f"wrote {OUTPUT_CSV.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
