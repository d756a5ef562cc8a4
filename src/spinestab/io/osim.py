"""OpenSim models (``.osim``): spinestab's model written as one, without OpenSim.

The exported model (OpenSim 4 XML, document version 40000) is spinestab's model, exactly:

* ``pelvis`` welded to ground, its frame = S (origin at the L5-S1 centre J);
* ``trunk`` with the trunk's mass, centre of mass and inertia (spinestab holds the inertia
  about J; OpenSim wants it about the COM: ``J_c = J_J - m (|c|^2 I - c c^T)``);
* a ``CustomJoint`` ``L5_S1`` whose spatial transform rotates about Z, then X, then Y of
  the rotated frame (body-fixed), i.e. ``R_ST = Rz(q0) Rx(q1) Ry(q2)``
  (:mod:`spinestab.conventions`), with the coordinates :data:`COORDINATE_NAMES` equal to
  q (radians; + extension, + right bending, + left rotation) -- the names and order of
  OpenSim's gait models' lumbar joint;
* every muscle a ``RigidTendonMuscle`` with a two-point path (origin on the pelvis in S,
  insertion on the trunk in T), ``max_isometric_force`` = sigma_max x PCSA,
  ``optimal_fiber_length`` = spinestab's optimal (musculotendon) length, ``tendon_slack_length``
  = 0 and no pennation, so that OpenSim's normalised fibre length is spinestab's
  ``L / l_opt`` and its normalised velocity ``Ldot / (v_max l_opt)``; the three curves
  are spinestab's (Thelen 2003 as :mod:`spinestab.mechanics.muscle` implements them)
  tabulated as ``PiecewiseLinearFunction`` s (:data:`CURVE_POINTS` knots; the passive
  curve of each muscle is shifted by its ``passive_slack_length / l_opt``, so the slack
  length is where that curve leaves zero);
* the muscle groups as ``ObjectGroup`` s of the ``ForceSet``.

docs/interop.md gives the mapping and how OpenSim's own muscle curves differ. The element
builders (:func:`model_root`, :func:`add_cardan_joint`, :func:`add_muscle`, ...) also write
the multi-level chain (:mod:`spinestab.io.osim_chain`).
"""

from __future__ import annotations

import io
import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from spinestab.conventions import GRAVITY
from spinestab.io.folders import write_file_atomically
from spinestab.mechanics import muscle as muscle_curves
from spinestab.mechanics.chain import ChainModel
from spinestab.mechanics.model import Model, MuscleParameters
from spinestab.version import __version__

#: Names of the exported coordinates, in q order (OpenSim's gait-model lumbar joint).
COORDINATE_NAMES = ("lumbar_extension", "lumbar_bending", "lumbar_rotation")
#: Axis (in the rotated frame) of each coordinate: Z, X, Y (the Cardan sequence Z-X-Y).
COORDINATE_AXES = ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
PELVIS_BODY = "pelvis"
TRUNK_BODY = "trunk"
JOINT_NAME = "L5_S1"
#: Knots of each tabulated muscle curve.
CURVE_POINTS = 401
#: Coordinate range written into the model (OpenSim does not clamp it). [rad]
COORDINATE_RANGE = (-math.pi / 2, math.pi / 2)
#: Mass and inertia of the welded pelvis (it never moves; OpenSim wants a body). [kg, kg m^2]
PELVIS_MASS = 1.0
PELVIS_INERTIA = 0.01


def number_text(x: float) -> str:
    """A float as XML text that reads back to the same double."""
    return repr(float(x))


def _vec(values) -> str:
    return " ".join(number_text(v) for v in values)


def sub_element(parent: ET.Element, tag: str, text: str | None = None, **attrib) -> ET.Element:
    """A child ``tag`` of ``parent`` with ``text`` and attributes."""
    el = ET.SubElement(parent, tag, attrib)
    if text is not None:
        el.text = text
    return el


def offset_frame(parent: ET.Element, name: str, socket: str, translation=None) -> None:
    """A ``PhysicalOffsetFrame`` on ``socket`` at ``translation`` (default: its origin),
    axes of its parent."""
    frame = sub_element(parent, "PhysicalOffsetFrame", name=name)
    sub_element(frame, "socket_parent", socket)
    sub_element(frame, "translation", "0 0 0" if translation is None else _vec(translation))
    sub_element(frame, "orientation", "0 0 0")


def add_body(parent: ET.Element, name: str, mass: float, com, inertia_com: np.ndarray) -> None:
    """A ``Body``; ``inertia_com`` about the centre of mass ``com``, body axes."""
    body = sub_element(parent, "Body", name=name)
    sub_element(body, "mass", number_text(mass))
    sub_element(body, "mass_center", _vec(com))
    I = inertia_com
    sub_element(body, "inertia", _vec([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]))


def model_root(
    name: str, credits: str, publications: str
) -> tuple[ET.Element, ET.Element, ET.Element]:
    """The document and its ``Model`` (SI units, spinestab's gravity along -Y, ground) with
    a ``BodySet`` holding the pelvis; returns (document, model, body objects)."""
    doc = ET.Element("OpenSimDocument", Version="40000")
    root = sub_element(doc, "Model", name=name)
    sub_element(root, "credits", credits)
    sub_element(root, "publications", publications)
    sub_element(root, "length_units", "meters")
    sub_element(root, "force_units", "N")
    sub_element(root, "gravity", _vec([0.0, -GRAVITY, 0.0]))
    sub_element(root, "Ground", name="ground")
    bodies = sub_element(sub_element(root, "BodySet", name="bodyset"), "objects")
    add_body(bodies, PELVIS_BODY, PELVIS_MASS, (0.0, 0.0, 0.0), PELVIS_INERTIA * np.eye(3))
    return doc, root, bodies


def add_joints(root: ET.Element) -> ET.Element:
    """The ``JointSet`` with the pelvis welded to ground (its frame = S); returns its objects."""
    joints = sub_element(sub_element(root, "JointSet", name="jointset"), "objects")
    weld = sub_element(joints, "WeldJoint", name="ground_pelvis")
    sub_element(weld, "socket_parent_frame", "ground_offset")
    sub_element(weld, "socket_child_frame", "pelvis_offset")
    frames = sub_element(weld, "frames")
    offset_frame(frames, "ground_offset", "/ground")
    offset_frame(frames, "pelvis_offset", f"/bodyset/{PELVIS_BODY}")
    return joints


def add_cardan_joint(
    joints: ET.Element,
    name: str,
    parent_body: str,
    child_body: str,
    coordinate_names,
    parent_translation=None,
    *,
    locked: bool = False,
) -> None:
    """A ``CustomJoint`` turning ``child_body`` relative to ``parent_body`` by
    ``Rz(q0) Rx(q1) Ry(q2)`` (body-fixed, :data:`COORDINATE_AXES`) about the point
    ``parent_translation`` of the parent (the child's origin), no translation; with
    ``locked`` its coordinates are locked at their default value 0."""
    joint = sub_element(joints, "CustomJoint", name=name)
    sub_element(joint, "socket_parent_frame", f"{parent_body}_offset")
    sub_element(joint, "socket_child_frame", f"{child_body}_offset")
    coordinates = sub_element(joint, "coordinates")
    for c in coordinate_names:
        coord = sub_element(coordinates, "Coordinate", name=c)
        sub_element(coord, "default_value", "0")
        sub_element(coord, "range", _vec(COORDINATE_RANGE))
        sub_element(coord, "clamped", "false")
        sub_element(coord, "locked", "true" if locked else "false")
    frames = sub_element(joint, "frames")
    offset_frame(frames, f"{parent_body}_offset", f"/bodyset/{parent_body}", parent_translation)
    offset_frame(frames, f"{child_body}_offset", f"/bodyset/{child_body}")
    transform = sub_element(joint, "SpatialTransform")
    for k, (c, axis) in enumerate(zip(coordinate_names, COORDINATE_AXES), start=1):
        ax = sub_element(transform, "TransformAxis", name=f"rotation{k}")
        sub_element(ax, "coordinates", c)
        sub_element(ax, "axis", _vec(axis))
        fn = sub_element(ax, "LinearFunction", name="function")
        sub_element(fn, "coefficients", "1 0")
    for k, axis in enumerate(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), start=1):
        ax = sub_element(transform, "TransformAxis", name=f"translation{k}")
        sub_element(ax, "coordinates")
        sub_element(ax, "axis", _vec(axis))
        fn = sub_element(ax, "Constant", name="function")
        sub_element(fn, "value", "0")


def inertia_about_com(model: Model) -> np.ndarray:
    """The trunk's inertia about its centre of mass in T axes (parallel-axis theorem). [kg m^2]"""
    b = model.body
    c = np.asarray(b.com_T, dtype=float)
    return np.asarray(b.inertia_T) - b.mass * (np.dot(c, c) * np.eye(3) - np.outer(c, c))


def curve_tables(model: Model | ChainModel) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """spinestab's curves as tables: ``active`` f_L(l~), ``velocity`` f_V(v~) and
    ``passive`` f_P(l~) for a slack length equal to the optimal length (shift it by
    ``l_slack / l_opt`` per muscle). Each (x, y) of :data:`CURVE_POINTS` knots; the
    knots include the peak of f_L (l~ = 1), the kink of f_V (v~ = 0) and the start of
    f_P (l~ = 1)."""
    p = model.params
    n = CURVE_POINTS
    half = n // 2
    # f_L = exp(-(l~ - 1)^2 / gamma) is above 1e-15 within this distance of its peak.
    width = math.sqrt(p.active_shape * 15.0 * math.log(10.0))
    x_a = np.concatenate(
        [np.linspace(1.0 - width, 1.0, half + 1), np.linspace(1.0, 1.0 + width, n - half)[1:]]
    )
    f_a, _ = muscle_curves.force_length(x_a, p)
    # f_V: zero below -1 (a knot at -2 keeps OpenSim's linear extrapolation flat), shortening
    # to -1, lengthening to +1 (the curve tends to flen).
    x_v = np.concatenate(
        [[-2.0], np.linspace(-1.0, 0.0, half), np.linspace(0.0, 1.0, n - half)[1:] ** 2]
    )
    f_v, _ = muscle_curves.force_velocity(x_v, p)
    # f_P: zero below its start, then up to twice f_max.
    strain_max = p.passive_strain / p.passive_shape * math.log1p(2.0 * math.expm1(p.passive_shape))
    x_p = np.concatenate([[0.0], np.linspace(1.0, 1.0 + strain_max, n - 1)])
    f_p, _ = muscle_curves.passive_force(x_p - 1.0, p)
    return {"active": (x_a, f_a), "velocity": (x_v, f_v), "passive": (x_p, f_p)}


def _function(parent: ET.Element, tag: str, name: str, x: np.ndarray, y: np.ndarray) -> None:
    holder = sub_element(parent, tag)
    fn = sub_element(holder, "PiecewiseLinearFunction", name=name)
    sub_element(fn, "x", _vec(x))
    sub_element(fn, "y", _vec(y))


def add_muscle(
    forces: ET.Element,
    name: str,
    points,
    *,
    f_max: float,
    optimal_length: float,
    passive_slack_length: float,
    params: MuscleParameters,
    tables: dict[str, tuple[np.ndarray, np.ndarray]],
) -> None:
    """A ``RigidTendonMuscle`` through ``points`` ((label, body, location in the body)
    pairs, in path order) with spinestab's curves ``tables`` (:func:`curve_tables`)."""
    mus = sub_element(forces, "RigidTendonMuscle", name=name)
    sub_element(mus, "min_control", "0")
    sub_element(mus, "max_control", "1")
    path = sub_element(mus, "GeometryPath", name="path")
    objects = sub_element(sub_element(path, "PathPointSet", name="pathpointset"), "objects")
    for label, body, loc in points:
        pp = sub_element(objects, "PathPoint", name=f"{name}_{label}")
        sub_element(pp, "socket_parent_frame", f"/bodyset/{body}")
        sub_element(pp, "location", _vec(loc))
    sub_element(mus, "max_isometric_force", number_text(f_max))
    sub_element(mus, "optimal_fiber_length", number_text(optimal_length))
    sub_element(mus, "tendon_slack_length", "0")
    sub_element(mus, "pennation_angle_at_optimal", "0")
    sub_element(mus, "max_contraction_velocity", number_text(params.max_velocity))
    shift = passive_slack_length / optimal_length - 1.0
    x_p, y_p = tables["passive"]
    _function(mus, "active_force_length_curve", "active_force_length", *tables["active"])
    _function(mus, "passive_force_length_curve", "passive_force_length", x_p + shift, y_p)
    _function(mus, "force_velocity_curve", "force_velocity", *tables["velocity"])


def add_groups(forceset: ET.Element, names, groups) -> None:
    """The muscle groups as ``ObjectGroup`` s of the ``ForceSet`` (first-seen order)."""
    holder = sub_element(forceset, "groups")
    for g in dict.fromkeys(groups):
        members = [n for n, gg in zip(names, groups) if gg == g]
        sub_element(sub_element(holder, "ObjectGroup", name=g), "members", " ".join(members))


def tree_bytes(doc: ET.Element) -> bytes:
    """A document's bytes (UTF-8 XML, tab-indented)."""
    ET.indent(doc, space="\t")
    buf = io.BytesIO()
    ET.ElementTree(doc).write(buf, encoding="UTF-8", xml_declaration=True)
    return buf.getvalue() + b"\n"


def _document(model: Model, name: str) -> ET.Element:
    """The exported model's ``OpenSimDocument`` element (see the module docstring)."""
    doc, root, bodies = model_root(
        name,
        f"Written by spinestab {__version__}: rigid trunk on a 3-DOF L5-S1 joint, "
        f"{model.n_muscles} straight-line Hill-type muscles.",
        "See spinestab's docs/interop.md and docs/physics.md.",
    )
    add_body(bodies, TRUNK_BODY, model.body.mass, model.body.com_T, inertia_about_com(model))
    joints = add_joints(root)
    add_cardan_joint(joints, JOINT_NAME, PELVIS_BODY, TRUNK_BODY, COORDINATE_NAMES)

    forceset = sub_element(root, "ForceSet", name="forceset")
    forces = sub_element(forceset, "objects")
    m, f_max = model.muscles, model.f_max
    tables = curve_tables(model)
    for i, mname in enumerate(m.names):
        add_muscle(
            forces,
            mname,
            (("origin", PELVIS_BODY, m.origin_S[i]), ("insertion", TRUNK_BODY, m.insertion_T[i])),
            f_max=f_max[i],
            optimal_length=m.optimal_length[i],
            passive_slack_length=m.passive_slack_length[i],
            params=model.params,
            tables=tables,
        )
    add_groups(forceset, m.names, m.groups)
    return doc


def osim_tree(model: Model, *, name: str = "spinestab_trunk") -> ET.ElementTree:
    """The exported model as an XML tree (see the module docstring)."""
    doc = _document(model, name)
    ET.indent(doc, space="\t")
    return ET.ElementTree(doc)


def osim_bytes(model: Model, *, name: str = "spinestab_trunk") -> bytes:
    """The exported model file's bytes (UTF-8 XML)."""
    return tree_bytes(_document(model, name))


def write_osim(
    model: Model, path: str | os.PathLike, *, name: str | None = None, overwrite: bool = True
) -> Path:
    """Write ``model`` as an OpenSim 4 model file (see the module docstring), atomically;
    an existing file is replaced only with ``overwrite``."""
    path = Path(path)
    return write_file_atomically(
        path, osim_bytes(model, name=name or path.stem), overwrite=overwrite
    )
