"""Frames, axes, sign rules and unit constants: defined here and nowhere else.

Frames
------
``S``  pelvis/sacrum frame, fixed to ground (the pelvis does not move in this model).
``T``  trunk frame, fixed to the rigid trunk (thorax and L1-L5 together).

Both have their origin at the L5-S1 joint centre ``J``. Axes follow OpenSim/ISB:
X anterior, Y superior, Z to the right; right-handed. At ``q = 0`` (upright neutral) T
coincides with S.

Generalised coordinates
-----------------------
``q = (q0, q1, q2)`` are intrinsic (body-fixed) Cardan angles of T in S in the sequence
Z-X-Y, so that ``R_ST = Rz(q0) @ Rx(q1) @ Ry(q2)`` (``scipy``'s ``from_euler("ZXY", q)``).
Flexion-extension comes first, then lateral bending, then axial rotation, as in OpenSim
lumbar joints. By the right-hand rule:

* ``+q0`` about Z (right): **extension**; flexion is negative,
* ``+q1`` about X (anterior): right lateral bending,
* ``+q2`` about Y (superior): axial rotation turning the front of the trunk to the left.

Moments and angular velocities are vectors with components on the X, Y, Z axes (in this
order) of the frame that is named: "body frame" means T. A positive moment about Z is
extensor. Body angular velocity ``W = E(q) @ qdot`` (see :func:`spinestab.mechanics.kinematics`),
and the paper's B is ``E^-1``.

Clinical sign conventions (flexion positive, degrees) appear only at the edges (scenario
files, CSV columns, figures) and are produced by :func:`to_clinical_deg` and
:func:`from_clinical_deg`; nowhere else is a sign flipped.

Muscles
-------
Tension ``F >= 0`` [N]. Musculotendon path length ``L(q) > 0`` [m]. Lengthening velocity
is positive. The moment-arm Jacobian is ``dL/dq``, shape ``(n_muscles, 3)`` [m/rad]; the
generalised muscle force is ``-dL/dq.T @ F`` (a muscle that shortens when q grows pulls
q up).

Units
-----
SI everywhere inside: m, kg, s, N, N·m, rad, Pa. A name without a unit suffix is SI.
Non-SI values carry their unit in the name (``pcsa_cm2``, ``flexion_deg``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

#: Gravitational acceleration [m/s^2], rounded (standard gravity is 9.80665 m/s^2).
GRAVITY = 9.81
#: Gravity direction in S (pointing down, -Y).
GRAVITY_DIRECTION_S = np.array([0.0, -1.0, 0.0])

CM2_TO_M2 = 1e-4
DEG_TO_RAD = np.pi / 180.0
RAD_TO_DEG = 180.0 / np.pi
MM_TO_M = 1e-3
MS_TO_S = 1e-3

#: Indices of the generalised coordinates.
Q_EXTENSION = 0
Q_LATERAL_RIGHT = 1
Q_AXIAL_LEFT = 2

#: Axes (X, Y, Z) of the generalised coordinates in the sequence Z-X-Y.
CARDAN_SEQUENCE = "ZXY"

#: Clinical names of the three coordinates / moment directions, in q order.
CLINICAL_ANGLE_NAMES = ("flexion", "lateral_bend_right", "axial_rotation_left")
#: Sign that turns (q0, q1, q2) into the clinical (flexion, right bend, left rotation).
CLINICAL_SIGN = np.array([-1.0, 1.0, 1.0])

#: Body-frame moment components (X, Y, Z) as clinical directions: +X is right lateral
#: bending, +Y is left axial rotation, -Z is flexion.
MOMENT_CLINICAL_NAMES = ("lateral_bend_right", "axial_rotation_left", "flexion")
MOMENT_CLINICAL_SIGN = np.array([1.0, 1.0, -1.0])


def to_clinical(q: ArrayLike) -> np.ndarray:
    """Generalised coordinates [rad] -> clinical angles [rad] (flexion, right bend, left
    rotation), same shape ``(..., 3)``; rates and accelerations too."""
    return np.asarray(q, dtype=float) * CLINICAL_SIGN


def from_clinical(angles: ArrayLike) -> np.ndarray:
    """Clinical angles [rad] (flexion, right bend, left rotation) -> q [rad]."""
    return np.asarray(angles, dtype=float) * CLINICAL_SIGN


def to_clinical_deg(q: ArrayLike) -> np.ndarray:
    """Generalised coordinates [rad] -> clinical angles [deg], same shape ``(..., 3)``.

    Columns: flexion (+ forward), lateral bending to the right, axial rotation to the left.
    Works for angle rates and accelerations too (deg/s, deg/s^2).
    """
    return np.asarray(q, dtype=float) * CLINICAL_SIGN * RAD_TO_DEG


def from_clinical_deg(angles_deg: ArrayLike) -> np.ndarray:
    """Clinical angles [deg] (flexion, right bend, left rotation) -> q [rad]."""
    return np.asarray(angles_deg, dtype=float) * CLINICAL_SIGN * DEG_TO_RAD


def moment_to_clinical(tau: ArrayLike) -> np.ndarray:
    """Body-frame moment (X, Y, Z) [N·m] -> (lateral bend right, axial left, flexion) [N·m]."""
    return np.asarray(tau, dtype=float) * MOMENT_CLINICAL_SIGN


def moment_from_clinical(moment: ArrayLike) -> np.ndarray:
    """(lateral bend right, axial left, flexion) [N·m] -> body-frame moment (X, Y, Z) [N·m]."""
    return np.asarray(moment, dtype=float) * MOMENT_CLINICAL_SIGN
