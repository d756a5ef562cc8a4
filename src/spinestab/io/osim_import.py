"""Straight-line muscles from an OpenSim model (``.osim``), read with the standard library.

The model's XML (OpenSim 2, 3 and 4 documents) is read with :mod:`xml.parsers.expat`
(so that every message can name a line); OpenSim itself is not needed. The reduction:

1. **Reference pose.** Every body is placed in ground with the coordinates at their
   ``default_value``, the dependent coordinates of ``CoordinateCouplerConstraint`` s set
   from their independent one. Models of OpenSim 2 and 3 (joints inside bodies) and 4
   (``JointSet``, sockets) are read. Joints: ``CustomJoint`` (its ``SpatialTransform``:
   rotations 1-3 about successive body-fixed axes, then translations along the parent
   frame's axes),
   ``WeldJoint``, ``PinJoint`` (Z), ``SliderJoint`` (X), ``BallJoint`` / ``GimbalJoint`` /
   ``FreeJoint`` (body-fixed X-Y-Z), ``UniversalJoint`` (X, Y); offset frames with
   body-fixed X-Y-Z orientations; functions ``Constant``, ``LinearFunction``,
   ``PolynomialFunction``, ``PiecewiseLinearFunction``, ``MultiplierFunction``, and
   ``SimmSpline`` / ``NaturalCubicSpline`` (exact at knots, a natural cubic spline between).
2. **Frames.** The L5-S1 joint is the joint from a pelvis-side body to another body (or the
   one named). Frames S and T: origin at that joint's centre, axes those of ground at the
   reference pose (X anterior, Y superior, Z right in OpenSim models), T = S there.
   Trunk-side bodies are the bodies above that joint; other bodies are neither.
3. **Paths.** The points active at the reference pose: every ``PathPoint``, a
   ``ConditionalPathPoint`` while its coordinate's default is inside its range, a
   ``MovingPathPoint`` at its location functions' values. A muscle whose points run from
   pelvis-side bodies to trunk-side bodies once (either way round) becomes the straight line
   of the segment that crosses L5-S1: origin = its pelvis-side point (S), insertion = its
   trunk-side point (T). With a rigid pelvis and a rigid trunk and fixed path points that
   segment is the only one whose length changes, so the line's moment arms are the path's,
   exactly; the other segments add a constant ``rest_length`` that is subtracted from the
   lengths below. Wrapping surfaces (``PathWrap``) are reported and dropped; they, moving
   points and conditional points are what :func:`path_moment_arm_errors` measures.
4. **Parameters.** PCSA = ``max_isometric_force`` / specific tension (spinestab's 0.55 MPa
   unless given); the musculotendon length of peak active force
   ``optimal_length = tendon_slack_length + optimal_fiber_length cos(pennation) x_peak -
   rest_length`` and the length where passive force starts ``passive_slack_length =
   tendon_slack_length + optimal_fiber_length cos(pennation) x_0 - rest_length``, with
   ``x_peak = x_0 = 1`` for OpenSim's fibre models (Thelen 2003, Millard 2012, ...) and, for a
   ``RigidTendonMuscle``, the peak of its active curve and the start of its passive curve
   (so a model spinestab exported comes back unchanged). Group: the muscle's ``ForceSet``
   group (not one that holds every muscle), else its name up to the first ``_``; side: a
   name ending in ``_r`` / ``_l``, else the side of the line's midpoint.

Muscles that do not cross L5-S1, cross it more than once or touch a body on neither side
are skipped and listed. :func:`path_moment_arm_errors` (OpenSim needed) measures what the
reduction costs at the reference pose.
"""

from __future__ import annotations

import math
import os
import xml.parsers.expat
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spinestab.errors import InputError
from spinestab.mechanics.model import MuscleParameters, MuscleSet

#: Oldest OpenSim document version read (OpenSim 2: joints nested in bodies until 4.0).
MIN_VERSION = 20000
#: First document version with a JointSet and sockets (OpenSim 4.0).
SOCKET_VERSION = 40000
_PARAMS = MuscleParameters()


# ------------------------------------------------------------------------------ XML


@dataclass
class _Node:
    tag: str
    attrib: dict[str, str]
    line: int
    children: list[_Node] = field(default_factory=list)
    text: str = ""

    def find(self, tag: str) -> _Node | None:
        return next((c for c in self.children if c.tag == tag), None)

    def findall(self, tag: str) -> list[_Node]:
        return [c for c in self.children if c.tag == tag]

    def path(self, *tags: str) -> _Node | None:
        node: _Node | None = self
        for t in tags:
            node = None if node is None else node.find(t)
        return node

    @property
    def name(self) -> str:
        return self.attrib.get("name", "")


def _parse(path: Path) -> _Node:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"no OpenSim model {str(path)!r}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"OpenSim model {str(path)!r} is a folder, not a file") from None
    except OSError as exc:
        raise InputError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    parser = xml.parsers.expat.ParserCreate()
    stack: list[_Node] = []
    holder: list[_Node] = []

    def start(tag, attrib):
        node = _Node(tag, dict(attrib), parser.CurrentLineNumber)
        (stack[-1].children if stack else holder).append(node)
        stack.append(node)

    def end(tag):
        stack.pop()

    def chars(text):
        if stack:
            stack[-1].text += text

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.CharacterDataHandler = chars
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as exc:
        raise InputError(
            f"{path}, line {exc.lineno}, column {exc.offset + 1}: not well-formed XML "
            f"({xml.parsers.expat.errors.messages.get(exc.code, exc)})"
        ) from None
    return holder[0]


class _Reader:
    """Numbers and names of one file, with errors that name it and the line."""

    def __init__(self, path: Path):
        self.path = path

    def error(self, node: _Node, message: str) -> InputError:
        return InputError(f"{self.path}, line {node.line}: {message}")

    def floats(self, node: _Node | None, tag: str, n: int | None, where: _Node) -> np.ndarray:
        el = None if node is None else node.find(tag)
        if el is None:
            raise self.error(where, f"<{where.tag} name={where.name!r}> has no <{tag}>")
        try:
            values = np.array([float(v) for v in el.text.split()], dtype=float)
        except ValueError:
            raise self.error(el, f"<{tag}> {el.text.strip()!r} is not a list of numbers") from None
        if n is not None and values.size != n:
            raise self.error(el, f"<{tag}> needs {n} numbers, got {values.size}")
        if not np.all(np.isfinite(values)):
            raise self.error(el, f"<{tag}> {el.text.strip()!r} is not finite")
        return values

    def number(self, node: _Node, tag: str, default: float | None = None) -> float:
        if node.find(tag) is None and default is not None:
            return default
        return float(self.floats(node, tag, 1, node)[0])

    def bounded(
        self, node: _Node, tag: str, lo: float, hi: float, *, low_open: bool, default=None
    ) -> float:
        """:meth:`number` within ``lo < x <= hi`` (``lo <= x`` unless ``low_open``)."""
        value = self.number(node, tag, default)
        if not ((value > lo if low_open else value >= lo) and value <= hi):
            el = node.find(tag)
            raise self.error(
                node if el is None else el,
                f"<{node.tag} name={node.name!r}>: <{tag}> {value!r} is outside the allowed "
                f"range {'(' if low_open else '['}{lo:g}, {hi:g}]",
            )
        return value

    def text(self, node: _Node, tag: str) -> str:
        el = node.find(tag)
        return "" if el is None else el.text.strip()


# ---------------------------------------------------------------------------- geometry


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


_E = np.eye(3)


def _xyz(angles: Iterable[float]) -> np.ndarray:
    """Body-fixed X-Y-Z rotation (OpenSim's frame orientations and Ball/Free joints)."""
    ax, ay, az = angles
    return _axis_rotation(_E[0], ax) @ _axis_rotation(_E[1], ay) @ _axis_rotation(_E[2], az)


@dataclass(frozen=True)
class _Pose:
    R: np.ndarray
    p: np.ndarray

    def __matmul__(self, other: _Pose) -> _Pose:
        return _Pose(self.R @ other.R, self.R @ other.p + self.p)

    def inverse(self) -> _Pose:
        return _Pose(self.R.T, -self.R.T @ self.p)

    def point(self, x: np.ndarray) -> np.ndarray:
        return self.R @ x + self.p


_IDENTITY = _Pose(np.eye(3), np.zeros(3))


_FUNCTIONS = (
    "Constant",
    "LinearFunction",
    "PolynomialFunction",
    "PiecewiseLinearFunction",
    "MultiplierFunction",
    "SimmSpline",
    "NaturalCubicSpline",
)


def _function_node(reader: _Reader, holder: _Node) -> _Node:
    fn = next((c for c in holder.children if c.tag in _FUNCTIONS), None)
    if fn is None:
        kinds = [c.tag for c in holder.children] or ["nothing"]
        raise reader.error(
            holder,
            f"<{holder.tag}> holds {', '.join(kinds)}; functions read: {', '.join(_FUNCTIONS)}",
        )
    return fn


def _evaluate(reader: _Reader, fn: _Node, x: float) -> float:
    if fn.tag == "Constant":
        return reader.number(fn, "value")
    if fn.tag == "LinearFunction":
        a, b = reader.floats(fn, "coefficients", 2, fn)
        return float(a * x + b)
    if fn.tag == "PolynomialFunction":  # highest order first (SimTK::Function::Polynomial)
        return float(np.polyval(reader.floats(fn, "coefficients", None, fn), x))
    if fn.tag == "MultiplierFunction":
        inner = fn.find("function")
        scale = reader.number(fn, "scale", 1.0)
        if inner is None:
            raise reader.error(fn, "<MultiplierFunction> has no <function>")
        return scale * _evaluate(reader, _function_node(reader, inner), x)
    xs = reader.floats(fn, "x", None, fn)
    ys = reader.floats(fn, "y", None, fn)
    if xs.size != ys.size or xs.size < 2 or np.any(np.diff(xs) <= 0):
        raise reader.error(
            fn, f"<{fn.tag}>: x must increase and match y ({xs.size} x, {ys.size} y)"
        )
    if fn.tag == "PiecewiseLinearFunction" or xs.size == 2:
        return float(np.interp(x, xs, ys))
    hit = np.flatnonzero(xs == x)
    if hit.size:
        return float(ys[hit[0]])
    from scipy.interpolate import CubicSpline

    return float(CubicSpline(xs, ys, bc_type="natural")(x))


def curve_points(reader: _Reader, holder: _Node | None) -> tuple[np.ndarray, np.ndarray] | None:
    """(x, y) knots of a tabulated curve property, or None when it is not a table."""
    if holder is None:
        return None
    fn = next((c for c in holder.children if c.tag in _FUNCTIONS[3:]), None)
    if fn is None or fn.tag == "MultiplierFunction":
        return None
    return reader.floats(fn, "x", None, fn), reader.floats(fn, "y", None, fn)


# ------------------------------------------------------------------------------ model


@dataclass(frozen=True)
class _Joint:
    name: str
    kind: str
    parent: str  # body
    child: str
    X_parent: _Pose  # joint frame F in the parent body
    X_child: _Pose  # joint frame M in the child body
    coordinates: tuple[str, ...]
    node: _Node


class _Model:
    """Bodies, joints and coordinates of an OpenSim 2, 3 or 4 model at its reference pose."""

    def __init__(self, path: Path):
        self.path = path
        self.reader = _Reader(path)
        doc = _parse(path)
        r = self.reader
        if doc.tag != "OpenSimDocument" or doc.find("Model") is None:
            raise r.error(doc, f"not an OpenSim model: root <{doc.tag}> without <Model>")
        try:
            version = int(doc.attrib.get("Version", "0"))
        except ValueError:
            version = 0
        if version < MIN_VERSION:
            raise r.error(
                doc,
                f"OpenSim document Version={doc.attrib.get('Version')!r}: spinestab reads "
                f"OpenSim 2, 3 and 4 models (Version >= {MIN_VERSION}); open the model in "
                "OpenSim 4 and save it",
            )
        model = doc.find("Model")
        assert model is not None
        self.node = model
        bodies = model.path("BodySet", "objects")
        # OpenSim 2 and 3 list ground as a body too.
        listed = [b.name for b in bodies.findall("Body")] if bodies else []
        self.bodies = ["ground"] + [b for b in listed if b != "ground"]
        self.coordinate_values: dict[str, float] = {}
        self.coordinate_nodes: dict[str, _Node] = {}
        self.joints: list[_Joint] = []
        if version >= SOCKET_VERSION:
            objects = model.path("JointSet", "objects")
            for node in [] if objects is None else objects.children:
                self.joints.append(self._joint(node))
        else:  # OpenSim 2 and 3: each body holds the joint to its parent
            for body in [] if bodies is None else bodies.findall("Body"):
                holder = body.find("Joint")
                for node in [] if holder is None else holder.children:
                    self.joints.append(self._legacy_joint(body.name, node))
        self.couplers = self._couple(model)
        self.pose = self._poses()

    def _couple(self, model: _Node) -> int:
        """Dependent coordinates of enforced CoordinateCouplerConstraints set from their
        independent coordinate (``dependent = scale_factor x f(independent)``); returns
        how many were applied."""
        r, values = self.reader, self.coordinate_values
        objects = model.path("ConstraintSet", "objects")
        applied = 0
        for c in [] if objects is None else objects.findall("CoordinateCouplerConstraint"):
            if r.text(c, "isEnforced").lower() == "false" or r.text(c, "isDisabled") == "true":
                continue
            independent = r.text(c, "independent_coordinate_names").split()
            dependent = r.text(c, "dependent_coordinate_name")
            for n in [*independent, dependent]:
                if n not in values:
                    raise r.error(c, f"coupler {c.name!r} names an unknown coordinate {n!r}")
            if len(independent) != 1:
                raise r.error(c, f"coupler {c.name!r}: one independent coordinate is read")
            holder = c.find("coupled_coordinates_function")
            if holder is None:
                raise r.error(c, f"coupler {c.name!r} has no <coupled_coordinates_function>")
            value = _evaluate(r, _function_node(r, holder), values[independent[0]])
            values[dependent] = r.number(c, "scale_factor", 1.0) * value
            applied += 1
        return applied

    def _legacy_joint(self, child: str, node: _Node) -> _Joint:
        r = self.reader
        parent = r.text(node, "parent_body")
        if parent not in self.bodies:
            raise r.error(node, f"joint {node.name!r}: parent_body {parent!r} is not a body")
        X_parent = _Pose(
            _xyz(r.floats(node, "orientation_in_parent", 3, node)),
            r.floats(node, "location_in_parent", 3, node),
        )
        X_child = _Pose(
            _xyz(r.floats(node, "orientation", 3, node)), r.floats(node, "location", 3, node)
        )
        names = []
        coords = node.path("CoordinateSet", "objects")
        for c in [] if coords is None else coords.findall("Coordinate"):
            self.coordinate_values[c.name] = r.number(c, "default_value", 0.0)
            self.coordinate_nodes[c.name] = c
            names.append(c.name)
        return _Joint(node.name, node.tag, parent, child, X_parent, X_child, tuple(names), node)

    def _frame(self, joint: _Node, socket: str) -> tuple[str, _Pose]:
        """The body and pose (in that body) of a joint's socket frame."""
        r = self.reader
        target = r.text(joint, socket)
        if not target:
            raise r.error(joint, f"joint {joint.name!r} has no <{socket}>")
        frames = joint.find("frames")
        offsets = {f.name: f for f in ([] if frames is None else frames.children)}
        pose = _IDENTITY
        for _ in range(10):  # an offset frame may sit on another one
            if target in offsets:
                f = offsets[target]
                local = _Pose(
                    _xyz(r.floats(f, "orientation", 3, f)), r.floats(f, "translation", 3, f)
                )
                pose = local @ pose
                target = r.text(f, "socket_parent")
                if not target:
                    raise r.error(f, f"offset frame {f.name!r} has no <socket_parent>")
                continue
            body = target.rstrip("/").split("/")[-1]
            if body not in self.bodies:
                raise r.error(
                    joint,
                    f"joint {joint.name!r}: {socket} {target!r} is neither one of its frames "
                    f"nor a body ({', '.join(self.bodies)})",
                )
            return body, pose
        raise r.error(joint, f"joint {joint.name!r}: offset frames nested too deep")

    def _joint(self, node: _Node) -> _Joint:
        parent, X_parent = self._frame(node, "socket_parent_frame")
        child, X_child = self._frame(node, "socket_child_frame")
        names = []
        coords = node.find("coordinates")
        for c in [] if coords is None else coords.findall("Coordinate"):
            self.coordinate_values[c.name] = self.reader.number(c, "default_value", 0.0)
            self.coordinate_nodes[c.name] = c
            names.append(c.name)
        return _Joint(node.name, node.tag, parent, child, X_parent, X_child, tuple(names), node)

    def _motion(self, joint: _Joint) -> _Pose:
        """The joint's transform from F to M at the reference pose."""
        r, values = self.reader, self.coordinate_values
        q = [values[c] for c in joint.coordinates]
        kind = joint.kind
        if kind == "WeldJoint":
            return _IDENTITY
        if kind == "PinJoint":
            return _Pose(_axis_rotation(_E[2], q[0]), np.zeros(3))
        if kind == "SliderJoint":
            return _Pose(np.eye(3), _E[0] * q[0])
        if kind in ("BallJoint", "GimbalJoint"):
            return _Pose(_xyz(q[:3]), np.zeros(3))
        if kind == "FreeJoint":
            return _Pose(_xyz(q[:3]), np.array(q[3:6]))
        if kind == "UniversalJoint":
            return _Pose(_axis_rotation(_E[0], q[0]) @ _axis_rotation(_E[1], q[1]), np.zeros(3))
        if kind != "CustomJoint":
            raise r.error(joint.node, f"joint {joint.name!r}: joint type <{kind}> is not read")
        transform = joint.node.find("SpatialTransform")
        if transform is None:
            raise r.error(joint.node, f"CustomJoint {joint.name!r} has no <SpatialTransform>")
        axes = {a.name: a for a in transform.findall("TransformAxis")}
        R = np.eye(3)
        t = np.zeros(3)
        for label in (
            "rotation1",
            "rotation2",
            "rotation3",
            "translation1",
            "translation2",
            "translation3",
        ):
            ax = axes.get(label)
            if ax is None:
                continue
            axis = r.floats(ax, "axis", 3, ax)
            names = r.text(ax, "coordinates").split()
            for n in names:
                if n not in values:
                    raise r.error(
                        ax, f"{label} of {joint.name!r} names an unknown coordinate {n!r}"
                    )
            x = values[names[0]] if names else 0.0
            fn_holder = ax.find("function")
            fn = _function_node(r, fn_holder if fn_holder is not None else ax)
            value = _evaluate(r, fn, x)
            if label.startswith("rotation"):
                R = R @ _axis_rotation(axis, value)
            else:
                t = t + axis / np.linalg.norm(axis) * value
        return _Pose(R, t)

    def _poses(self) -> dict[str, _Pose]:
        pose = {"ground": _IDENTITY}
        pending = list(self.joints)
        while pending:
            ready = [j for j in pending if j.parent in pose]
            if not ready:
                j = pending[0]
                raise self.reader.error(
                    j.node, f"joint {j.name!r}: its parent {j.parent!r} is not connected to ground"
                )
            for j in ready:
                X_F = pose[j.parent] @ j.X_parent
                pose[j.child] = X_F @ self._motion(j) @ j.X_child.inverse()
                pending.remove(j)
        missing = [b for b in self.bodies if b not in pose]
        if missing:
            raise InputError(f"{self.path}: bodies without a joint to ground: {', '.join(missing)}")
        return pose

    def descendants(self, body: str) -> set[str]:
        out, frontier = {body}, [body]
        while frontier:
            b = frontier.pop()
            for j in self.joints:
                if j.parent == b and j.child not in out:
                    out.add(j.child)
                    frontier.append(j.child)
        return out


# ------------------------------------------------------------------------------ muscles


@dataclass(frozen=True)
class MuscleReport:
    """What the reduction did to one muscle of the source model.

    Attributes
    ----------
    name, kind : the muscle and its OpenSim class.
    imported : whether it became a line of the table.
    reason : why it was skipped ("" when imported).
    n_points : active path points at the reference pose.
    via_points_dropped : active points other than the crossing segment's two.
    conditional_inactive : ConditionalPathPoints left out (coordinate outside their range).
    moving_evaluated : MovingPathPoints placed at the reference pose.
    wrap_objects : the wrapping surfaces dropped.
    rest_length_m : length of the path's segments that do not cross L5-S1. [m]
    moment_arm_error_m : largest |dL/dq| difference, path minus line, over the L5-S1
        coordinates at the reference pose (None unless measured with OpenSim). [m/rad]
    """

    name: str
    kind: str
    imported: bool
    reason: str = ""
    n_points: int = 0
    via_points_dropped: int = 0
    conditional_inactive: int = 0
    moving_evaluated: int = 0
    wrap_objects: tuple[str, ...] = ()
    rest_length_m: float = 0.0
    moment_arm_error_m: float | None = None


@dataclass(frozen=True)
class OsimImport:
    """The straight-line muscles of an OpenSim model and what the reduction did.

    ``muscles`` holds the imported lines (SI, spinestab's frames); ``points`` maps each
    imported muscle to the OpenSim (body, location) of its crossing segment's two points,
    for :func:`path_moment_arm_errors`.
    """

    path: Path
    joint: str
    coordinates: tuple[str, ...]
    pelvis_bodies: tuple[str, ...]
    trunk_bodies: tuple[str, ...]
    muscles: MuscleSet
    reports: tuple[MuscleReport, ...]
    points: dict[str, tuple[tuple[str, np.ndarray], tuple[str, np.ndarray]]]

    @property
    def skipped(self) -> tuple[MuscleReport, ...]:
        return tuple(r for r in self.reports if not r.imported)


def _point_body(reader: _Reader, point: _Node, bodies: list[str]) -> str:
    target = reader.text(point, "socket_parent_frame") or reader.text(point, "body")
    body = target.rstrip("/").split("/")[-1]
    if body not in bodies:
        raise reader.error(
            point, f"path point {point.name!r}: its frame {target!r} is not a body of the model"
        )
    return body


def _socket_coordinate(reader: _Reader, node: _Node, tag: str, model: _Model) -> str | None:
    # OpenSim 2 and 3 name the coordinate directly (``coordinate``, ``x_coordinate``).
    target = reader.text(node, tag) or reader.text(node, tag.removeprefix("socket_"))
    if not target:
        return None
    name = target.rstrip("/").split("/")[-1]
    if name not in model.coordinate_values:
        raise reader.error(node, f"{node.tag} {node.name!r}: unknown coordinate {target!r}")
    return name


def _active_points(reader: _Reader, muscle: _Node, model: _Model):
    """[(body, location, node)], n conditional inactive, n moving evaluated."""
    objects = muscle.path("GeometryPath", "PathPointSet", "objects")
    if objects is None:
        raise reader.error(muscle, f"muscle {muscle.name!r} has no GeometryPath/PathPointSet")
    points, inactive, moving = [], 0, 0
    for pt in objects.children:
        body = _point_body(reader, pt, model.bodies)
        if pt.tag == "PathPoint":
            points.append((body, reader.floats(pt, "location", 3, pt), pt))
        elif pt.tag == "ConditionalPathPoint":
            coord = _socket_coordinate(reader, pt, "socket_coordinate", model)
            if coord is None:
                raise reader.error(pt, f"ConditionalPathPoint {pt.name!r} has no socket_coordinate")
            lo, hi = reader.floats(pt, "range", 2, pt)
            if lo <= model.coordinate_values[coord] <= hi:
                points.append((body, reader.floats(pt, "location", 3, pt), pt))
            else:
                inactive += 1
        elif pt.tag == "MovingPathPoint":
            loc = np.zeros(3)
            for k, axis in enumerate("xyz"):
                holder = pt.find(f"{axis}_location")
                if holder is None:
                    raise reader.error(pt, f"MovingPathPoint {pt.name!r} has no {axis}_location")
                coord = _socket_coordinate(reader, pt, f"socket_{axis}_coordinate", model)
                x = 0.0 if coord is None else model.coordinate_values[coord]
                loc[k] = _evaluate(reader, _function_node(reader, holder), x)
            points.append((body, loc, pt))
            moving += 1
        else:
            raise reader.error(pt, f"path point type <{pt.tag}> is not read")
    return points, inactive, moving


def _curve_start(reader: _Reader, muscle: _Node) -> tuple[float, float]:
    """(x_peak, x_0): normalised fibre lengths of peak active force and passive onset."""
    if muscle.tag != "RigidTendonMuscle":
        return 1.0, 1.0
    x_peak = x_0 = 1.0
    active = curve_points(reader, muscle.find("active_force_length_curve"))
    if active is not None:
        x_peak = float(active[0][int(np.argmax(active[1]))])
    passive = curve_points(reader, muscle.find("passive_force_length_curve"))
    if passive is not None:
        x, y = passive
        on = np.flatnonzero(y > 0.0)
        if on.size and on[0] > 0:
            x_0 = float(x[on[0] - 1])
    return x_peak, x_0


def _groups(reader: _Reader, model: _Model, names: list[str]) -> dict[str, str]:
    groups = model.node.path("ForceSet", "groups")
    out: dict[str, str] = {}
    for g in [] if groups is None else groups.findall("ObjectGroup"):
        members = reader.text(g, "members").split()
        if len(set(members) & set(names)) == len(names):
            continue  # a group of every muscle says nothing
        for m in members:
            out.setdefault(m, g.name)
    return out


def read_osim_muscles(
    path: str | os.PathLike,
    pelvis_bodies: Iterable[str],
    *,
    joint: str | None = None,
    specific_tension: float = _PARAMS.specific_tension,
) -> OsimImport:
    """Reduce an OpenSim model's muscles to spinestab's straight lines (module docstring).

    Raises
    ------
    InputError
        Malformed XML or an unread construct (naming the file and line), an unknown pelvis
        body or joint, no single L5-S1 joint, or no muscle that crosses L5-S1 (the skipped
        ones are named with their reasons).
    """
    path = Path(path)
    model = _Model(path)
    r = model.reader
    pelvis = tuple(dict.fromkeys(pelvis_bodies))
    unknown = [b for b in pelvis if b not in model.bodies]
    if not pelvis or unknown:
        raise InputError(
            f"{path}: pelvis bodies {', '.join(unknown) or '(none given)'} not in the model; "
            f"its bodies: {', '.join(model.bodies)}"
        )
    if joint is None:
        found = [j for j in model.joints if j.parent in pelvis and j.child not in pelvis]
        found = [j for j in found if j.coordinates]
        if len(found) != 1:
            raise InputError(
                f"{path}: {len(found)} joints with coordinates lead from the pelvis bodies "
                f"({', '.join(pelvis)}) to another body"
                f"{': ' + ', '.join(j.name for j in found) if found else ''}; name the L5-S1 "
                "joint"
            )
        l5s1 = found[0]
    else:
        named = [j for j in model.joints if j.name == joint]
        if not named:
            raise InputError(
                f"{path}: no joint {joint!r}; its joints: {', '.join(j.name for j in model.joints)}"
            )
        l5s1 = named[0]
    trunk = model.descendants(l5s1.child) - set(pelvis)
    centre = (model.pose[l5s1.child] @ l5s1.X_child).p

    forces = model.node.path("ForceSet", "objects")
    # Muscles: forces with a path, a maximum force and an optimal fibre length.
    muscles = [
        f
        for f in ([] if forces is None else forces.children)
        if f.find("max_isometric_force") is not None
        and f.find("optimal_fiber_length") is not None
        and f.find("GeometryPath") is not None
    ]
    names = [m.name for m in muscles]
    group_of = _groups(r, model, names)
    rows: dict[str, list] = {
        k: [] for k in ("name", "group", "side", "origin", "insertion", "pcsa", "l_opt", "l_slack")
    }
    reports, points = [], {}
    for mus in muscles:
        active, inactive, moving = _active_points(r, mus, model)
        wraps = mus.path("GeometryPath", "PathWrapSet", "objects")
        wrap_names = tuple(
            r.text(w, "wrap_object") or w.name for w in ([] if wraps is None else wraps.children)
        )
        base = dict(
            name=mus.name,
            kind=mus.tag,
            n_points=len(active),
            conditional_inactive=inactive,
            moving_evaluated=moving,
            wrap_objects=wrap_names,
        )
        side_of = ["p" if b in pelvis else "t" if b in trunk else "o" for b, _, _ in active]
        if len(active) < 2:
            reports.append(
                MuscleReport(imported=False, reason=f"{len(active)} active path points", **base)
            )
            continue
        other = [b for (b, _, _), s in zip(active, side_of) if s == "o"]
        if other:
            reports.append(
                MuscleReport(
                    imported=False,
                    reason=f"path point on {other[0]!r}, a body on neither side of {l5s1.name}",
                    **base,
                )
            )
            continue
        changes = [k for k in range(1, len(active)) if side_of[k] != side_of[k - 1]]
        if not changes:
            where = "pelvis-side" if side_of[0] == "p" else "trunk-side"
            reports.append(
                MuscleReport(
                    imported=False,
                    reason=f"does not cross {l5s1.name}: every point is on {where} bodies",
                    **base,
                )
            )
            continue
        if len(changes) > 1:
            reports.append(
                MuscleReport(
                    imported=False, reason=f"crosses {l5s1.name} {len(changes)} times", **base
                )
            )
            continue
        k = changes[0]
        ground = [model.pose[b].point(loc) for b, loc, _ in active]
        a, b = (k - 1, k) if side_of[k - 1] == "p" else (k, k - 1)
        origin, insertion = ground[a] - centre, ground[b] - centre
        total = sum(float(np.linalg.norm(ground[i] - ground[i - 1])) for i in range(1, len(ground)))
        rest = total - float(np.linalg.norm(ground[k] - ground[k - 1]))
        # Physical ranges (OpenSim itself fails inside initSystem() on a zero fibre length):
        # a force up to 1e5 N, fibre and tendon lengths up to 10 m, pennation below 90 deg.
        f_max = r.bounded(mus, "max_isometric_force", 0.0, 1e5, low_open=True)
        l_fo = r.bounded(mus, "optimal_fiber_length", 0.0, 10.0, low_open=True)
        l_ts = r.bounded(mus, "tendon_slack_length", 0.0, 10.0, low_open=False, default=0.0)
        cos_a = math.cos(
            r.bounded(mus, "pennation_angle_at_optimal", 0.0, 1.5, low_open=False, default=0.0)
        )
        x_peak, x_0 = _curve_start(r, mus)
        rows["name"].append(mus.name)
        rows["group"].append(group_of.get(mus.name, mus.name.split("_")[0]))
        lower = mus.name.lower()
        side = "r" if lower.endswith("_r") else "l" if lower.endswith("_l") else None
        rows["side"].append(side or ("r" if (origin[2] + insertion[2]) >= 0 else "l"))
        rows["origin"].append(origin)
        rows["insertion"].append(insertion)
        rows["pcsa"].append(f_max / specific_tension)
        rows["l_opt"].append(l_ts + l_fo * cos_a * x_peak - rest)
        rows["l_slack"].append(l_ts + l_fo * cos_a * x_0 - rest)
        points[mus.name] = ((active[a][0], active[a][1]), (active[b][0], active[b][1]))
        reports.append(
            MuscleReport(
                imported=True, via_points_dropped=len(active) - 2, rest_length_m=rest, **base
            )
        )
    if not rows["name"]:
        why = "; ".join(f"{x.name}: {x.reason}" for x in reports[:5]) or "the model has no muscles"
        raise InputError(
            f"{path}: no muscle crosses {l5s1.name} from the pelvis bodies "
            f"({', '.join(pelvis)}) to the bodies above it ({why})"
        )
    muscle_set = MuscleSet(
        names=tuple(rows["name"]),
        groups=tuple(rows["group"]),
        sides=tuple(rows["side"]),
        origin_S=np.array(rows["origin"]),
        insertion_T=np.array(rows["insertion"]),
        pcsa=np.array(rows["pcsa"]),
        optimal_length=np.array(rows["l_opt"]),
        passive_slack_length=np.array(rows["l_slack"]),
    )
    return OsimImport(
        path=path,
        joint=l5s1.name,
        coordinates=l5s1.coordinates,
        pelvis_bodies=pelvis,
        trunk_bodies=tuple(b for b in model.bodies if b in trunk),
        muscles=muscle_set,
        reports=tuple(reports),
        points=points,
    )


def path_moment_arm_errors(result: OsimImport, *, step: float = 1e-6) -> dict[str, float]:
    """What the reduction costs, measured with OpenSim (imported only here): for every
    imported muscle, the largest difference over the L5-S1 coordinates, at the reference
    pose, between the OpenSim path's dL/dq (via points, wrapping, conditional and moving
    points included) and that of the straight line between the crossing segment's points,
    both by central differences of ``step`` rad with only the L5-S1 coordinate changed
    (so the trunk-side bodies move rigidly, as spinestab's trunk). [m/rad]

    Raises
    ------
    ModuleNotFoundError
        Without the ``opensim`` package.
    """
    import opensim

    # OpenSim logs to ./opensim.log by default: never write into the user's folder.
    opensim.Logger.removeFileSink()
    om = opensim.Model(str(result.path))
    state = om.initSystem()
    coords = om.getCoordinateSet()
    bodies = om.getBodySet()
    forces = om.getForceSet()

    def ground(body: str, loc: np.ndarray) -> np.ndarray:
        frame = om.getGround() if body == "ground" else bodies.get(body)
        p = frame.findStationLocationInGround(state, opensim.Vec3(*map(float, loc)))
        return np.array([p.get(i) for i in range(3)])

    def lengths() -> np.ndarray:
        om.realizePosition(state)
        out = []
        for name, ((b1, l1), (b2, l2)) in result.points.items():
            path = opensim.Muscle.safeDownCast(forces.get(name)).getGeometryPath()
            out.append(
                (path.getLength(state), float(np.linalg.norm(ground(b2, l2) - ground(b1, l1))))
            )
        return np.array(out)

    worst = np.zeros(len(result.points))
    for c in result.coordinates:
        coord = coords.get(c)
        q0 = coord.getValue(state)
        coord.setValue(state, q0 + step, False)
        up = lengths()
        coord.setValue(state, q0 - step, False)
        down = lengths()
        coord.setValue(state, q0, False)
        d = (up - down) / (2.0 * step)
        worst = np.maximum(worst, np.abs(d[:, 0] - d[:, 1]))
    return dict(zip(result.points, worst.tolist()))


REPORT_COLUMNS = (
    "name",
    "opensim_class",
    "imported",
    "reason",
    "active_points",
    "via_points_dropped",
    "conditional_points_inactive",
    "moving_points_evaluated",
    "wrap_objects_dropped",
    "rest_length_m",
    "moment_arm_error_m",
)


def report_rows(result: OsimImport, errors: dict[str, float] | None = None) -> list[list[str]]:
    """The per-muscle simplification report as CSV rows (header :data:`REPORT_COLUMNS`)."""
    rows = []
    for rep in result.reports:
        err = None if errors is None else errors.get(rep.name)
        rows.append(
            [
                rep.name,
                rep.kind,
                "yes" if rep.imported else "no",
                rep.reason,
                str(rep.n_points),
                str(rep.via_points_dropped),
                str(rep.conditional_inactive),
                str(rep.moving_evaluated),
                ";".join(rep.wrap_objects),
                f"{rep.rest_length_m:.9g}" if rep.imported else "",
                "" if err is None else f"{err:.6g}",
            ]
        )
    return rows
