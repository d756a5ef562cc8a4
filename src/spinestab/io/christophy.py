"""The lumbar chain built from the Christophy et al. (2012) model's source files.

Sources (copied, unchanged, in ``spinestab/data/christophy2012``; provenance and licences in
its ``README.md``):

- the skeleton ``.osim``: bodies (mass, centre of mass, inertia), the five ``*_IVDjnt``
  joints (their centres and the Z-X-Y order of their rotation axes) and the lumbar rhythm:
  the L5-S1 joint's rotation functions of the three trunk coordinates and the coordinate
  couplers of the other four levels;
- ``ChristophyMuscle.txt``: 238 fascicles, each a list of path points fixed in a body.

Modelling rules (``docs/multilevel.md``):

- bodies: pelvis + sacrum fixed; L5 ... L2 each a body; L1 and the torso one rigid body (the
  source welds them). The humeri are fixed to the torso at the reference pose (the arms are
  not modelled); the abdominal-sheath helper body ``Abdomen`` (in the source it follows 64 %
  of the trunk's flexion) is fixed to L2, the body whose share of the rhythm's flexion
  (74.5 %) is closest. Humerus and sheath origins are the ArtiSynth port's
  (``LumbarSpineBaseModel.java``, as ``scripts/derive_trunk48.py``).
- paths: the polyline through the source's points (the via points are the source's own);
  fascicles whose points all end up on one body (e.g. torso to humerus) cross no level and
  are left out (:attr:`ChristophyChain.dropped`).
- erratum: ``LTpT_T12_l`` is a verbatim copy of the right one in the source and is replaced
  by its z-mirror (as for the bundled set).
- forces: PCSA = max force / 46 N/cm^2 (the source's specific tension), f_max = the model's
  specific tension (0.55 MPa, the paper's) x PCSA; lengths: optimal length = reference-pose
  path length, passive slack = 0.9 x that (the bundled set's calibration, ``docs/physics.md``).
- masses and inertias: the source's bodies (L1 and torso combined by the parallel-axis
  theorem); the pelvis and sacrum masses do not enter (fixed).
- passive stiffness: ``lumbar_stiffness.csv`` (linear, the default) or, with
  ``passive="nonlinear"``, the disc moment-rotation polynomials ``lumbar_disc_curves.csv``
  (:func:`read_disc_curves`); the data README cites both sources.
"""

from __future__ import annotations

import csv
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinestab.errors import InputError
from spinestab.io.bundled import bundled_path
from spinestab.io.text import read_text
from spinestab.mechanics.chain import LEVELS, N_LEVELS, ChainModel
from spinestab.mechanics.chain_passive import PassiveCurves
from spinestab.mechanics.model import MuscleParameters

#: The source's joint of every level, bottom up (the order of ``spinestab.mechanics.chain``).
LEVEL_JOINTS = ("L5_S1_IVDjnt", "L4_L5_IVDjnt", "L3_L4_IVDjnt", "L2_L3_IVDjnt", "L1_L2_IVDjnt")
#: Source body -> chain body index (0 pelvis/sacrum ... 5 L1 + torso).
BODY_INDEX = {
    "pelvis": 0,
    "sacrum": 0,
    "lumbar5": 1,
    "lumbar4": 2,
    "lumbar3": 3,
    "lumbar2": 4,
    "lumbar1": 5,
    "torso": 5,
    "r_humerus": 5,
    "l_humerus": 5,
    "Abdomen": 4,
}
#: Bodies the skeleton file lacks: origins in the source's ground frame [m] (ArtiSynth port,
#: amir-abdi/artisynth-rl ``LumbarSpineBaseModel.java``: ``addAbdomen``, ``addRigidBodies``).
EXTRA_BODY_ORIGINS_GROUND = {
    "Abdomen": (-0.008, 1.091, 0.0),
    "r_humerus": (-0.08049, 1.38654, 0.16907),
    "l_humerus": (-0.08049, 1.38654, -0.16907),
}
#: The source's specific tension, PCSA = max force / this [N/m^2] (46 N/cm^2).
SOURCE_SPECIFIC_TENSION = 46.0e4
#: Passive slack length / reference-pose path length (the bundled set's rule).
SLACK_RATIO = 0.9
#: Erratum of the source: fascicle -> fascicle whose z-mirror replaces it.
MIRRORED_ERRATUM = {"LTpT_T12_l": "LTpT_T12_r"}
#: Cardan angle index of each rotation axis (Z -> 0, X -> 1, Y -> 2) in the source joints.
_AXIS_TO_ANGLE = {(0.0, 0.0, 1.0): 0, (1.0, 0.0, 0.0): 1, (0.0, 1.0, 0.0): 2}

DATA_DIR = "christophy2012"
OSIM_FILE = "Christophy2012_axialRotationUpd_skeletonOnly.osim"
MUSCLE_FILE = "ChristophyMuscle.txt"
STIFFNESS_FILE = "lumbar_stiffness.csv"
STIFFNESS_COLUMNS = ("level", "moment_Nm", "fe_rom_deg", "lb_rom_deg", "ar_rom_deg")
CURVES_FILE = "lumbar_disc_curves.csv"
CURVE_COLUMNS = ("axis", "side", "c1_Nm_per_deg", "c2_Nm_per_deg2", "c3_Nm_per_deg3")
#: Axes of the curves file in the order of a level's coordinates (q0, q1, q2).
CURVE_AXES = ("extension", "lateral", "axial")
#: How the chain's passive joints are modelled (:func:`build_chain`).
PASSIVE_MODELS = ("linear", "nonlinear")


@dataclass(frozen=True)
class ChristophyChain:
    """The chain and what the loader left out.

    Attributes
    ----------
    model : ChainModel
    dropped : tuple of str  fascicles that cross no level once the bodies are merged.
    """

    model: ChainModel
    dropped: tuple[str, ...]


def _vector(text: str | None, where: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in (text or "").split()])
    except ValueError:
        raise InputError(f"{where}: expected numbers, got {text!r}") from None
    return v


@dataclass(frozen=True)
class _Skeleton:
    origin: dict  # body -> origin in the source ground frame (3,)
    mass: dict
    com: dict  # body -> centre of mass, ground frame (3,)
    inertia: dict  # body -> (3, 3) about the centre of mass
    centre: dict  # joint -> centre in ground (3,)
    axes: dict  # joint -> [(angle index, coordinate, coefficient)]
    couplers: dict  # dependent coordinate -> (independent coordinate, coefficient)


def read_skeleton(path: str | os.PathLike) -> _Skeleton:
    """Bodies, joints and couplers of an OpenSim 3.x skeleton file (module docstring).

    Raises
    ------
    InputError
        An unreadable file, or a needed body, joint or value missing, naming it.
    """
    path = Path(path)
    text = read_text(path, "skeleton file")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise InputError(f"{path}: not valid XML: {exc}") from None
    joints = {}
    mass, com_local, inertia = {}, {}, {}
    for body in root.iter("Body"):
        name = body.get("name", "")
        where = f"{path}: body {name!r}"
        mass[name] = float(_vector(body.findtext("mass"), where + " mass")[0])
        com_local[name] = _vector(body.findtext("mass_center"), where + " mass_center")
        parts = [
            float(_vector(body.findtext(f"inertia_{k}"), where)[0])
            for k in ("xx", "yy", "zz", "xy", "xz", "yz")
        ]
        xx, yy, zz, xy, xz, yz = parts
        inertia[name] = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        holder = body.find("Joint")
        for joint in [] if holder is None else list(holder):
            jname = joint.get("name", "")
            jw = f"{path}: joint {jname!r}"
            for tag in ("orientation_in_parent", "orientation"):
                if np.any(_vector(joint.findtext(tag), jw) != 0.0):
                    raise InputError(f"{jw}: rotated joint frames are not supported ({tag})")
            axes = []
            for axis in joint.iter("TransformAxis"):
                if not (axis.get("name") or "").startswith("rotation"):
                    continue
                coords = (axis.findtext("coordinates") or "").split()
                coeff = axis.find(".//LinearFunction/coefficients")
                if not coords:
                    continue
                if coeff is None:
                    raise InputError(f"{jw}: rotation axis of {coords} is not a linear function")
                a = tuple(float(v) for v in _vector(axis.findtext("axis"), jw))
                if a not in _AXIS_TO_ANGLE:
                    raise InputError(f"{jw}: rotation axis {a} is not X, Y or Z")
                axes.append((_AXIS_TO_ANGLE[a], coords[0], float(_vector(coeff.text, jw)[0])))
            joints[jname] = (
                (joint.findtext("parent_body") or "").strip(),
                name,
                _vector(joint.findtext("location_in_parent"), jw),
                _vector(joint.findtext("location"), jw),
                axes,
            )
    by_child = {j[1]: j for j in joints.values()}
    origin = {"ground": np.zeros(3)}

    def origin_of(body: str, depth: int = 0) -> np.ndarray:
        if body not in origin:
            if body not in by_child or depth > 50:
                raise InputError(f"{path}: body {body!r} is missing or not joined to ground")
            parent, _, in_parent, in_child, _ = by_child[body]
            origin[body] = origin_of(parent, depth + 1) + in_parent - in_child
        return origin[body]

    for child in by_child:
        origin_of(child)
    centre = {n: origin[j[0]] + j[2] for n, j in joints.items()}
    couplers = {}
    for c in root.iter("CoordinateCouplerConstraint"):
        dep = (c.findtext("dependent_coordinate_name") or "").strip()
        ind = (c.findtext("independent_coordinate_names") or "").strip()
        coeff = c.find(".//LinearFunction/coefficients")
        if coeff is None or not dep or not ind:
            raise InputError(f"{path}: coupler {c.get('name')!r} is not a linear coupling")
        couplers[dep] = (ind, float(_vector(coeff.text, f"{path}: coupler")[0]))
    return _Skeleton(
        origin=origin,
        mass=mass,
        com={b: origin[b] + com_local[b] for b in origin if b in com_local},
        inertia=inertia,
        centre=centre,
        axes={n: j[4] for n, j in joints.items()},
        couplers=couplers,
    )


@dataclass(frozen=True)
class SourceFascicle:
    name: str
    group: str
    points: tuple  # ((body, position in the body frame (3,)), ...)
    max_force: float
    #: The wrap objects the file names for the fascicle (their geometry is in neither source
    #: file; the chain does not model them, docs/multilevel.md).
    wrap_objects: tuple[str, ...] = ()


def read_fascicles(path: str | os.PathLike) -> list[SourceFascicle]:
    """The fascicles of an ArtiSynth-format muscle file (``beginmuscle`` ... ``endmuscle``).

    Raises
    ------
    InputError
        An unreadable file, no fascicles, a fascicle without two points or without a
        ``max_force``, naming the fascicle and its line.
    """
    path = Path(path)
    text = read_text(path, "muscle file")
    out = []
    blocks = list(re.finditer(r"beginmuscle (\S+)\n(.*?)endmuscle", text, re.S))
    closed = {m.start() for m in blocks}
    for start in (m.start() for m in re.finditer(r"beginmuscle\b", text)):
        # A block without its endmuscle (a cut file) is refused, not dropped.
        if start not in closed and not any(m.start() <= start < m.end() for m in blocks):
            line = text.count("\n", 0, start) + 1
            raise InputError(
                f"{path}, line {line}: a fascicle begins here and has no endmuscle "
                "(the file is cut short?)"
            )
    for match in blocks:
        name, body = match.group(1), match.group(2)
        line = text.count("\n", 0, match.start()) + 1
        try:
            points = tuple(
                (seg, np.array([float(x), float(y), float(z)]))
                for x, y, z, seg in re.findall(
                    r"^\s*(\S+)\s+(\S+)\s+(\S+)\s+segment\s+(\S+)", body, re.M
                )
            )
        except ValueError as exc:
            raise InputError(
                f"{path}, line {line}: fascicle {name!r}: a path point is not three numbers ({exc})"
            ) from None
        force = re.search(r"^max_force\s+(\S+)", body, re.M)
        group = re.search(r"begingroups\s*\n\s*(\S+)", body)
        if len(points) < 2 or force is None:
            raise InputError(
                f"{path}, line {line}: fascicle {name!r} needs two path points and a max_force"
            )
        bad = [p.tolist() for _, p in points if not np.all(np.isfinite(p))]
        if bad:
            raise InputError(
                f"{path}, line {line}: fascicle {name!r}: path point {bad[0]} is not finite"
            )
        try:
            max_force = float(force.group(1))
        except ValueError:
            max_force = float("nan")
        if not (np.isfinite(max_force) and max_force > 0):
            raise InputError(
                f"{path}, line {line}: fascicle {name!r}: max_force must be a number > 0 N, "
                f"got {force.group(1)!r}"
            )
        out.append(
            SourceFascicle(
                name=name,
                # The source's group, or (where it gives none) the name's prefix.
                group=group.group(1) if group else name.split("_")[0],
                points=points,
                max_force=max_force,
                wrap_objects=tuple(re.findall(r"^wrapobject\s+(\S+)", body, re.M)),
            )
        )
    if not out:
        raise InputError(f"{path}: no fascicles (beginmuscle ... endmuscle)")
    return out


def _csv_table(path: Path, what: str, columns) -> tuple[list[str], list]:
    """Header and ``(line, row)`` body of a CSV with ``#`` comments, checking ``columns``."""
    raw = list(csv.reader(read_text(path, what).splitlines()))
    rows = [(k + 1, r) for k, r in enumerate(raw) if r and not r[0].startswith("#")]
    if not rows:
        raise InputError(f"{path}: empty")
    (_, header), body = rows[0], rows[1:]
    missing = [c for c in columns if c not in header]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}")
    return header, body


def read_stiffness(path: str | os.PathLike) -> np.ndarray:
    """Per-level linear stiffness (5, 3) [N·m/rad] from ``lumbar_stiffness.csv``.

    Each row gives a level's range of motion under a pure moment: ``fe_rom_deg`` flexion
    plus extension, ``lb_rom_deg`` and ``ar_rom_deg`` one side; the secant stiffness is
    the moment over the one-sided rotation (half the flexion-extension range).

    Raises
    ------
    InputError
        A missing column, a missing or repeated level, a non-positive value.
    """
    path = Path(path)
    header, body = _csv_table(path, "stiffness file", STIFFNESS_COLUMNS)
    k = np.full((N_LEVELS, 3), np.nan)
    for line, row in body:
        cell = dict(zip(header, (v.strip() for v in row)))
        level = cell.get("level", "")
        if level not in LEVELS:
            raise InputError(f"{path}, line {line}: unknown level {level!r}; allowed: {LEVELS}")
        j = LEVELS.index(level)
        if not np.isnan(k[j, 0]):
            raise InputError(f"{path}, line {line}: level {level} given twice")
        try:
            moment, fe, lb, ar = (float(cell[c]) for c in STIFFNESS_COLUMNS[1:])
        except (KeyError, ValueError):
            raise InputError(f"{path}, line {line}: expected numbers in {row}") from None
        if min(moment, fe, lb, ar) <= 0.0:
            raise InputError(f"{path}, line {line}: values must be > 0, got {row}")
        k[j] = moment / np.radians([fe / 2.0, lb, ar])
    absent = [LEVELS[j] for j in range(N_LEVELS) if np.isnan(k[j, 0])]
    if absent:
        raise InputError(f"{path}: no passive stiffness for level(s) {', '.join(absent)}")
    return k


def read_disc_curves(path: str | os.PathLike) -> PassiveCurves:
    """Disc moment-rotation polynomials (``lumbar_disc_curves.csv``) for every level.

    One row per axis (``extension``, ``lateral``, ``axial``) and side (``positive``,
    ``negative``): ``M = c1 x + c2 x^2 + c3 x^3`` [N·m] with ``x`` in degrees, converted to
    radians (``c_p (180/pi)^p``) and repeated at the five levels.

    Raises
    ------
    InputError
        A missing column, an unknown or repeated axis/side, a missing one, a non-number.
    """
    path = Path(path)
    header, body = _csv_table(path, "disc curves file", CURVE_COLUMNS)
    sides = ("positive", "negative")
    coef: dict[tuple[str, str], np.ndarray] = {}
    for line, row in body:
        cell = dict(zip(header, (v.strip() for v in row)))
        key = (cell.get("axis", ""), cell.get("side", ""))
        if key[0] not in CURVE_AXES or key[1] not in sides:
            raise InputError(
                f"{path}, line {line}: unknown axis/side {key}; allowed axes {CURVE_AXES}, "
                f"sides {sides}"
            )
        if key in coef:
            raise InputError(f"{path}, line {line}: {key[0]} {key[1]} given twice")
        try:
            c_deg = np.array([float(cell[c]) for c in CURVE_COLUMNS[2:]])
        except (KeyError, ValueError):
            raise InputError(f"{path}, line {line}: expected numbers in {row}") from None
        coef[key] = c_deg * np.degrees(1.0) ** np.arange(1, 4)
    absent = [f"{a} {s}" for a in CURVE_AXES for s in sides if (a, s) not in coef]
    if absent:
        raise InputError(f"{path}: no curve for {', '.join(absent)}")
    pos, neg = (np.tile([coef[(a, s)] for a in CURVE_AXES], (N_LEVELS, 1)) for s in sides)
    try:
        return PassiveCurves(pos, neg, source=str(path.name))
    except ValueError as err:
        raise InputError(f"{path}: {err}") from None


def build_chain(
    skeleton_path: str | os.PathLike,
    muscle_path: str | os.PathLike,
    stiffness_path: str | os.PathLike,
    *,
    params: MuscleParameters | None = None,
    passive: str = "linear",
    curves_path: str | os.PathLike | None = None,
) -> ChristophyChain:
    """The lumbar chain from the three source files (module docstring for the rules).

    ``passive``: ``"linear"`` (default; the secant stiffness of ``stiffness_path``) or
    ``"nonlinear"`` (the disc curves of ``curves_path``, default the bundled
    ``lumbar_disc_curves.csv``; ``passive_stiffness`` is then their tangent at zero).

    Raises
    ------
    InputError
        Joints, bodies or couplers missing from the skeleton, fascicles attached to unknown
        bodies, levels without passive stiffness -- naming what is missing; an unknown
        ``passive``.
    """
    if passive not in PASSIVE_MODELS:
        raise InputError(f"passive model {passive!r} unknown; allowed: {', '.join(PASSIVE_MODELS)}")
    params = params or MuscleParameters()
    sk = read_skeleton(skeleton_path)
    missing = [j for j in LEVEL_JOINTS if j not in sk.centre]
    if missing:
        raise InputError(f"{skeleton_path}: joint(s) {', '.join(missing)} missing")
    need = [b for b in BODY_INDEX if b not in EXTRA_BODY_ORIGINS_GROUND]
    absent = [b for b in need if b not in sk.origin]
    if absent:
        raise InputError(f"{skeleton_path}: body(ies) {', '.join(absent)} missing")
    centre0 = sk.centre[LEVEL_JOINTS[0]]
    joint_centre = np.array([sk.centre[j] - centre0 for j in LEVEL_JOINTS])
    origin = {b: sk.origin[b] - centre0 for b in need}
    for b, pos in EXTRA_BODY_ORIGINS_GROUND.items():
        origin[b] = np.asarray(pos) - centre0

    rhythm = _rhythm(sk, skeleton_path)

    # Moving bodies: mass, centre of mass, inertia about it (bodies merged by parallel axes).
    mass = np.zeros(N_LEVELS)
    com = np.zeros((N_LEVELS, 3))
    inertia = np.zeros((N_LEVELS, 3, 3))
    members: dict[int, list[str]] = {}
    for b in need:
        if BODY_INDEX[b] > 0:
            members.setdefault(BODY_INDEX[b], []).append(b)
    for idx, bodies in members.items():
        ms = np.array([sk.mass[b] for b in bodies])
        cs = np.array([sk.com[b] - centre0 for b in bodies])
        total = ms.sum()
        c = (ms[:, None] * cs).sum(axis=0) / total if total > 0 else cs[0]
        J = np.zeros((3, 3))
        for mb, cb, b in zip(ms, cs, bodies):
            d = cb - c
            J += sk.inertia[b] + mb * (d @ d * np.eye(3) - np.outer(d, d))
        mass[idx - 1], com[idx - 1], inertia[idx - 1] = total, c, J

    fascicles = {f.name: f for f in read_fascicles(muscle_path)}
    for bad, good in MIRRORED_ERRATUM.items():
        if bad in fascicles and good in fascicles:
            src = fascicles[good]
            mirror = np.array([1.0, 1.0, -1.0])
            fascicles[bad] = SourceFascicle(
                name=bad,
                group=fascicles[bad].group,
                points=tuple((seg, p * mirror) for seg, p in src.points),
                max_force=fascicles[bad].max_force,
            )
    names: list[str] = []
    groups: list[str] = []
    dropped: list[str] = []
    bodies_list: list[int] = []
    points: list[np.ndarray] = []
    starts: list[int] = [0]
    fmax: list[float] = []
    for f in fascicles.values():
        unknown = [seg for seg, _ in f.points if seg not in BODY_INDEX]
        if unknown:
            raise InputError(
                f"{muscle_path}: fascicle {f.name!r} is attached to unknown segment(s) "
                f"{', '.join(sorted(set(unknown)))}; known: {', '.join(BODY_INDEX)}"
            )
        on = [BODY_INDEX[seg] for seg, _ in f.points]
        if len(set(on)) < 2:
            dropped.append(f.name)
            continue
        names.append(f.name)
        groups.append(f.group)
        bodies_list.extend(on)
        points.extend(origin[seg] + p for seg, p in f.points)
        starts.append(starts[-1] + len(f.points))
        fmax.append(params.specific_tension * f.max_force / SOURCE_SPECIFIC_TENSION)
    point_S = np.array(points)
    length = np.array(
        [
            np.linalg.norm(np.diff(point_S[a:b], axis=0), axis=1).sum()
            for a, b in zip(starts[:-1], starts[1:])
        ]
    )
    model = ChainModel(
        joint_centre_S=joint_centre,
        mass=mass,
        com_S=com,
        inertia_S=inertia,
        names=tuple(names),
        groups=tuple(groups),
        point_body=np.array(bodies_list),
        point_S=point_S,
        path_start=np.array(starts),
        f_max=np.array(fmax),
        optimal_length=length,
        passive_slack_length=SLACK_RATIO * length,
        params=params,
        passive_stiffness=read_stiffness(stiffness_path),
        rhythm=rhythm,
    )
    if passive == "nonlinear":
        curves = read_disc_curves(
            bundled_path(DATA_DIR) / CURVES_FILE if curves_path is None else curves_path
        )
        model = model.replace(
            passive_stiffness=curves.stiffness_at_zero.reshape(N_LEVELS, 3), passive=curves
        )
    return ChristophyChain(model=model, dropped=tuple(dropped))


def _rhythm(sk: _Skeleton, where) -> np.ndarray:
    """Shares (5, 3) of the three trunk coordinates taken by each level.

    The trunk coordinates are those of the L5-S1 joint's rotation functions; every other
    level's rotation is a coordinate coupled linearly to one of them.
    """
    base = sk.axes[LEVEL_JOINTS[0]]
    if sorted(a for a, _, _ in base) != [0, 1, 2]:
        raise InputError(f"{where}: {LEVEL_JOINTS[0]} needs rotations about Z, X and Y")
    master = {a: coord for a, coord, _ in base}
    shares = np.zeros((N_LEVELS, 3))
    for j, joint in enumerate(LEVEL_JOINTS):
        axes = sk.axes[joint]
        if [a for a, _, _ in axes] != [0, 1, 2]:
            raise InputError(f"{where}: joint {joint} must rotate in the order Z, X, Y")
        for a, coord, coeff in axes:
            if coord == master[a]:
                shares[j, a] = coeff
            elif coord in sk.couplers and sk.couplers[coord][0] == master[a]:
                shares[j, a] = coeff * sk.couplers[coord][1]
            else:
                raise InputError(
                    f"{where}: joint {joint}: coordinate {coord!r} is neither {master[a]!r} "
                    "nor coupled to it"
                )
    return shares


def load_christophy_chain(
    *, params: MuscleParameters | None = None, passive: str = "linear"
) -> ChristophyChain:
    """The bundled lumbar chain (``spinestab/data/christophy2012``); ``passive`` as in
    :func:`build_chain`."""
    base = bundled_path(DATA_DIR)
    return build_chain(
        base / OSIM_FILE, base / MUSCLE_FILE, base / STIFFNESS_FILE, params=params, passive=passive
    )
