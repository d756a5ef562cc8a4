"""The lumbar chain written as an OpenSim model (``.osim``), without OpenSim.

The exported model (OpenSim 4 XML, document version 40000) is spinestab's
:class:`~spinestab.mechanics.chain.ChainModel`, exactly:

* ``pelvis`` (the pelvis and sacrum) welded to ground, its frame = S;
* the moving bodies :data:`BODY_NAMES` (L5, L4, L3, L2, L1 with the torso), each with its
  origin at the centre of the level below it (the chain's body frames, axes parallel to S at
  the reference pose), its mass, centre of mass and inertia about the centre of mass;
* one ``CustomJoint`` per level (:data:`JOINT_NAMES`) from the body below to the body above,
  at the level's centre, rotating about Z, then X, then Y of the rotated frame (body-fixed):
  ``R_{j+1} = R_j Rz(q_j0) Rx(q_j1) Ry(q_j2)``, the chain's Cardan angles
  (:mod:`spinestab.mechanics.chain_kinematics`); its coordinates :data:`COORDINATE_NAMES`
  (``<joint>_extension``, ``_bending``, ``_rotation``, as the single-joint export's
  ``lumbar_*``) equal q in radians, in q's order;
* the passive discs and ligaments as one ``SpringGeneralizedForce`` per level and axis
  (``<coordinate>_disc``): its generalised force on its coordinate is
  ``-stiffness (q - rest_length) - viscosity qdot`` (OpenSim's definition), here
  ``-K_jk q_jk``, the chain's ``-K q`` term by term. A ``BushingForce`` acts through its
  own X-Y-Z angles of the relative rotation and a ``CoordinateLimitForce`` is piecewise,
  so neither gives ``-K q`` in the chain's coordinates;
* every fascicle a ``RigidTendonMuscle`` whose ``GeometryPath`` runs through the chain's
  path points, each on its body (location relative to the body's origin), with the single-
  joint export's parameters and tabulated curves (:func:`spinestab.io.osim.add_muscle`);
* in the ``rhythm`` mode, ``CoordinateCouplerConstraint`` s: the three L5-S1 coordinates
  are independent and level j's angle k is ``rhythm[j, k] / rhythm[0, k]`` times L5-S1's
  (``q = C r`` of :func:`spinestab.mechanics.chain.mode_matrix` with
  ``r_k = q_0k / rhythm[0, k]``, the trunk angle);
* in the ``l5s1`` mode, the twelve coordinates above L5-S1 locked at 0 (``q = C r`` with
  ``r`` the L5-S1 angles): the chain's single-joint limit.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from spinestab.errors import InputError
from spinestab.io.folders import write_file_atomically
from spinestab.io.osim import (
    PELVIS_BODY,
    add_body,
    add_cardan_joint,
    add_groups,
    add_joints,
    add_muscle,
    curve_tables,
    model_root,
    number_text,
    sub_element,
    tree_bytes,
)
from spinestab.mechanics.chain import N_LEVELS, ChainModel
from spinestab.version import __version__

#: Moving bodies, bottom up (the chain's bodies 1..5).
BODY_NAMES = ("lumbar5", "lumbar4", "lumbar3", "lumbar2", "lumbar1_torso")
#: Joints, one per level (L5-S1 first): between body j (pelvis for j = 0) and body j + 1.
JOINT_NAMES = ("L5_S1", "L4_L5", "L3_L4", "L2_L3", "L1_L2")
#: Coordinate suffixes in each level's q order (Z, X, Y: extension, right bending, left rotation).
AXIS_NAMES = ("extension", "bending", "rotation")
#: The 15 coordinates in q order.
COORDINATE_NAMES = tuple(f"{j}_{a}" for j in JOINT_NAMES for a in AXIS_NAMES)
#: Kinematic modes the export writes (``rhythm`` adds the coupler constraints, ``l5s1`` locks
#: the levels above L5-S1).
EXPORT_MODES = ("independent", "rhythm", "l5s1")


def _body_names() -> tuple[str, ...]:
    return (PELVIS_BODY,) + BODY_NAMES


def _point_location(chain: ChainModel, body: int, point_S) -> np.ndarray:
    """A reference-pose point in the frame of ``body`` (origin: the level below it)."""
    origin = np.zeros(3) if body == 0 else chain.joint_centre_S[body - 1]
    return np.asarray(point_S, dtype=float) - origin


def _couplers(root: ET.Element, chain: ChainModel) -> None:
    shares = chain.rhythm
    for k, axis in enumerate(AXIS_NAMES):
        if not shares[0, k] > 0.0:
            raise InputError(
                f"chain rhythm: the L5-S1 share of {axis} must be > 0 to drive the couplers, "
                f"got {shares[0, k]!r}"
            )
    objects = sub_element(sub_element(root, "ConstraintSet", name="constraintset"), "objects")
    for j in range(1, N_LEVELS):
        for k, axis in enumerate(AXIS_NAMES):
            con = sub_element(
                objects, "CoordinateCouplerConstraint", name=f"{JOINT_NAMES[j]}_{axis}_rhythm"
            )
            sub_element(con, "isEnforced", "true")
            fn = sub_element(
                sub_element(con, "coupled_coordinates_function"), "LinearFunction", name="function"
            )
            # q_jk = rhythm[j, k] r_k with r_k = q_0k / rhythm[0, k] (mode_matrix).
            sub_element(fn, "coefficients", f"{number_text(shares[j, k] / shares[0, k])} 0")
            sub_element(con, "independent_coordinate_names", COORDINATE_NAMES[k])
            sub_element(con, "dependent_coordinate_name", COORDINATE_NAMES[3 * j + k])
            sub_element(con, "scale_factor", "1")


def chain_osim_bytes(
    chain: ChainModel, *, mode: str = "independent", name: str = "spinestab_lumbar_chain"
) -> bytes:
    """The exported chain's file bytes (UTF-8 XML; see the module docstring)."""
    if mode not in EXPORT_MODES:
        raise InputError(f"chain export mode: got {mode!r}; allowed: {', '.join(EXPORT_MODES)}")
    if chain.passive is not None:
        # A linear spring would misstate the nonlinear discs away from upright.
        raise InputError(
            "chain export: the chain has nonlinear disc curves ([chain] passive = "
            '"nonlinear"), which the export does not write (its discs are linear '
            "SpringGeneralizedForces); export the linear chain"
        )
    doc, root, bodies = model_root(
        name,
        f"Written by spinestab {__version__}: lumbar chain of five 3-DOF intervertebral "
        f"joints (Christophy et al. 2012), {chain.n_muscles} Hill-type fascicles through "
        f"their via points, linear disc stiffness, {mode} levels.",
        "See spinestab's docs/multilevel.md and docs/interop.md.",
    )
    names = _body_names()
    for b in range(N_LEVELS):
        com = _point_location(chain, b + 1, chain.com_S[b])
        add_body(bodies, BODY_NAMES[b], chain.mass[b], com, chain.inertia_S[b])
    joints = add_joints(root)
    for j in range(N_LEVELS):
        add_cardan_joint(
            joints,
            JOINT_NAMES[j],
            names[j],
            names[j + 1],
            COORDINATE_NAMES[3 * j : 3 * j + 3],
            _point_location(chain, j, chain.joint_centre_S[j]),
            locked=mode == "l5s1" and j > 0,
        )
    if mode == "rhythm":
        _couplers(root, chain)

    forceset = sub_element(root, "ForceSet", name="forceset")
    forces = sub_element(forceset, "objects")
    tables = curve_tables(chain)
    for i, mname in enumerate(chain.names):
        a, b = chain.path_start[i], chain.path_start[i + 1]
        points = [
            (
                f"p{k}",
                names[chain.point_body[p]],
                _point_location(chain, chain.point_body[p], chain.point_S[p]),
            )
            for k, p in enumerate(range(a, b))
        ]
        add_muscle(
            forces,
            mname,
            points,
            f_max=chain.f_max[i],
            optimal_length=chain.optimal_length[i],
            passive_slack_length=chain.passive_slack_length[i],
            params=chain.params,
            tables=tables,
        )
    for c, k in zip(COORDINATE_NAMES, chain.passive_stiffness.reshape(-1)):
        spring = sub_element(forces, "SpringGeneralizedForce", name=f"{c}_disc")
        sub_element(spring, "coordinate", c)
        sub_element(spring, "stiffness", number_text(k))
        sub_element(spring, "rest_length", "0")
        sub_element(spring, "viscosity", "0")
    add_groups(forceset, chain.names, chain.groups)
    return tree_bytes(doc)


def write_chain_osim(
    chain: ChainModel,
    path: str | os.PathLike,
    *,
    mode: str = "independent",
    name: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``chain`` as an OpenSim 4 model file (module docstring), atomically; an existing
    file is replaced only with ``overwrite``."""
    path = Path(path)
    data = chain_osim_bytes(chain, mode=mode, name=name or path.stem)
    return write_file_atomically(path, data, overwrite=overwrite)
