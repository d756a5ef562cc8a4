"""Rigid-trunk dynamics about L5-S1 (paper eq. 1) and the L5-S1 joint reaction.

Euler's equation in the body frame T, about the fixed joint centre J:

.. math::
    J_1 \\dot W + W \\times J_1 W = \\tau_m + \\tau_g + \\tau_{ext}

with ``W = E(q) qdot`` (:func:`spinestab.mechanics.kinematics.angular_velocity_map`), so
``Wdot = E qddot + Edot qdot``. ``tau_g = m c_T x (R_ST^T g_S)`` is the gravity moment
(the paper's G is ``-tau_g``), ``tau_m`` the muscle moment and ``tau_ext`` any external
moment, all with T components [N·m].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.conventions import GRAVITY, GRAVITY_DIRECTION_S
from spinestab.mechanics import kinematics
from spinestab.mechanics.model import TrunkBody


def cross(a, b) -> np.ndarray:
    """``a x b`` over the last axis (broadcasting like :func:`numpy.cross`).

    The same products and differences in the same order as :func:`numpy.cross` (so the
    same bits) at about half its cost on (n, 3) arrays, whose per-call overhead dominates.
    """
    a, b = np.asarray(a), np.asarray(b)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


@dataclass(frozen=True)
class BodyKinematics:
    """What the trunk's motion implies for its dynamics, frame by frame, T components: the
    body angular velocity ``W = E qdot`` (n, 3) [rad/s], the body angular acceleration
    ``Wdot = E qddot + Edot qdot`` (n, 3) [rad/s^2], gravity ``R_ST^T g_S`` (n, 3) [m/s^2]
    and the rotation ``R_ST`` (n, 3, 3) itself. None depends on the body's mass properties
    or the muscles, so the geometry, the inverse dynamics and the joint load of any model
    along the motion share one."""

    angular_velocity_T: np.ndarray
    angular_acceleration_T: np.ndarray
    gravity_T: np.ndarray
    rotation_ST: np.ndarray


def body_kinematics(q, qd, qdd) -> BodyKinematics:
    """:class:`BodyKinematics` along (q, qdot, qddot), each map evaluated once."""
    R = kinematics.rotation(q)
    W, Wd = kinematics.body_rates(q, qd, qdd)
    return BodyKinematics(
        angular_velocity_T=W, angular_acceleration_T=Wd, gravity_T=_gravity_T(R), rotation_ST=R
    )


def _gravity_T(R) -> np.ndarray:
    """``R^T g_S``, (n, 3). [m/s^2]"""
    return np.einsum("nba,b->na", R, GRAVITY * GRAVITY_DIRECTION_S)


def gravity_moment(body: TrunkBody, q, *, gravity_T=None) -> np.ndarray:
    """Moment of gravity about L5-S1 in T, shape (n, 3). [N·m] ``gravity_T``: ``R^T g_S``
    along ``q`` (:attr:`BodyKinematics.gravity_T`) when the caller has it."""
    g_T = _gravity_T(kinematics.rotation(q)) if gravity_T is None else gravity_T
    return body.mass * cross(body.com_T, g_T)


def body_velocity(q, qd) -> np.ndarray:
    """Body angular velocity W, shape (n, 3). [rad/s]"""
    return kinematics.body_angular_velocity(q, qd)


def body_acceleration(q, qd, qdd) -> np.ndarray:
    """Body angular acceleration Wdot = E qddot + Edot qdot, shape (n, 3). [rad/s^2]"""
    return kinematics.body_rates(q, qd, qdd)[1]


def required_muscle_moment(
    body: TrunkBody, q, qd, qdd, external_moment_T=0.0, *, motion: BodyKinematics | None = None
) -> np.ndarray:
    """Inverse dynamics: the muscle moment that produces the motion, T components (n, 3). [N·m]

    ``tau_m = J Wdot + W x J W - tau_g - tau_ext`` (paper eq. 1 solved for N_input).
    ``motion``: :func:`body_kinematics` of (q, qd, qdd) when the caller has it.
    """
    kin = body_kinematics(q, qd, qdd) if motion is None else motion
    W, Wd = kin.angular_velocity_T, kin.angular_acceleration_T
    J = body.inertia_T
    return (
        Wd @ J.T
        + cross(W, W @ J.T)
        - gravity_moment(body, q, gravity_T=kin.gravity_T)
        - np.broadcast_to(external_moment_T, W.shape)
    )


def generalised_moment(q, moment_T) -> np.ndarray:
    """Generalised force conjugate to q of a body-frame moment, ``E(q)^T tau``, (n, 3). [N·m]

    Its power equals the moment's: ``tau . W = tau . E qdot = (E^T tau) . qdot``. This is
    what OpenSim's inverse dynamics reports for the coordinates of a Z-X-Y CustomJoint.
    """
    E = kinematics.angular_velocity_map(q)
    return np.einsum("nab,na->nb", E, np.atleast_2d(moment_T))


def generalised_acceleration(body: TrunkBody, q, qd, moment) -> np.ndarray:
    """Forward dynamics: qddot for total applied moment ``moment`` (muscle + external), (n, 3).

    ``moment`` excludes gravity, which is added here. [rad/s^2]
    """
    q, qd = np.atleast_2d(q), np.atleast_2d(qd)
    W = body_velocity(q, qd)
    J = body.inertia_T
    rhs = np.asarray(moment) + gravity_moment(body, q) - cross(W, W @ J.T)
    Wd = np.linalg.solve(J, rhs.T).T
    Ed = kinematics.angular_velocity_map_rate(q, qd)
    E = kinematics.angular_velocity_map(q)
    return np.linalg.solve(E, (Wd - np.einsum("nab,nb->na", Ed, qd))[..., None])[..., 0]


def mechanical_energy(body: TrunkBody, q, qd) -> np.ndarray:
    """Kinetic plus gravitational potential energy, shape (n,). [J]"""
    W = body_velocity(q, qd)
    kinetic = 0.5 * np.einsum("na,ab,nb->n", W, body.inertia_T, W)
    com_S = np.einsum("nab,b->na", kinematics.rotation(q), body.com_T)
    return kinetic - body.mass * GRAVITY * (com_S @ GRAVITY_DIRECTION_S)


@dataclass(frozen=True)
class JointLoad:
    """L5-S1 load: the force of the trunk on the sacrum, in trunk axes (n,). [N]

    ``compression`` is along -Y_T (positive when the trunk presses down on the sacrum),
    ``shear_anterior`` along +X_T (positive when the trunk pushes the sacrum forward,
    i.e. the trunk tends to slide anteriorly), ``shear_right`` along +Z_T.
    """

    compression: np.ndarray
    shear_anterior: np.ndarray
    shear_right: np.ndarray


def joint_load(
    body: TrunkBody,
    q,
    qd,
    qdd,
    muscle_force_T,
    external_force_T=None,
    *,
    motion: BodyKinematics | None = None,
) -> JointLoad:
    """Joint reaction from Newton's law on the trunk.

    The sacrum's force on the trunk is ``R_j = m a_c - m g - sum_i F_i u_i - F_ext`` with
    ``a_c = Wdot x c + W x (W x c)``; the trunk's load on the sacrum is ``-R_j``.

    Parameters
    ----------
    muscle_force_T : (n, 3)
        Sum of the muscle pulls on the trunk, ``sum_i F_i u_i`` in T. [N]
    external_force_T : broadcastable to (n, 3), optional
        Net external force on the trunk other than its weight (held loads, point forces;
        :attr:`spinestab.mechanics.loads.LoadFrames.force_T`), T components. [N]
    motion : :func:`body_kinematics` of (q, qd, qdd) when the caller has it.
    """
    kin = body_kinematics(q, qd, qdd) if motion is None else motion
    W, Wd = kin.angular_velocity_T, kin.angular_acceleration_T
    c = body.com_T
    a_c = cross(Wd, c) + cross(W, cross(W, c))
    reaction = body.mass * (a_c - kin.gravity_T) - muscle_force_T
    if external_force_T is not None:
        reaction = reaction - external_force_T
    return JointLoad(
        compression=reaction[:, 1], shear_anterior=-reaction[:, 0], shear_right=-reaction[:, 2]
    )


#: L5-S1 compression limits of the NIOSH lifting guides [N]: the action limit (3.4 kN) and
#: the maximum permissible limit (6.4 kN) of NIOSH (1981) Work Practices Guide for Manual
#: Lifting, DHHS (NIOSH) Publication 81-122; the 3.4 kN biomechanical criterion of the
#: revised equation: Waters TR, Putz-Anderson V, Garg A, Fine LJ (1993) Revised NIOSH
#: equation for the design and evaluation of manual lifting tasks. Ergonomics
#: 36(7):749-776, doi:10.1080/00140139308967940.
COMPRESSION_ACTION_LIMIT_N = 3400.0
COMPRESSION_MAXIMUM_PERMISSIBLE_LIMIT_N = 6400.0
#: L5-S1 shear limit [N]: 1000 N for occasional exposure, Gallagher S, Marras WS (2012)
#: Tolerance of the lumbar spine to shear: a review and recommended exposure limits. Clin
#: Biomech 27(10):973-978, doi:10.1016/j.clinbiomech.2012.08.009 (700 N for frequent
#: exposure); McGill SM (1997) The biomechanics of low back injury: implications on current
#: practice in industry and the clinic. J Biomech 30(5):465-475 gives 1000 N as well.
SHEAR_LIMIT_N = 1000.0


def total_shear(load: JointLoad) -> np.ndarray:
    """Magnitude of the shear in the trunk's transverse plane, (n,). [N]"""
    return np.hypot(load.shear_anterior, load.shear_right)


def limit_flags(load: JointLoad) -> dict[str, np.ndarray]:
    """Per frame (n,), booleans: compression above the NIOSH action limit and above the
    maximum permissible limit, total shear above :data:`SHEAR_LIMIT_N`."""
    return {
        "above_action_limit": load.compression > COMPRESSION_ACTION_LIMIT_N,
        "above_maximum_permissible_limit": load.compression
        > COMPRESSION_MAXIMUM_PERMISSIBLE_LIMIT_N,
        "above_shear_limit": total_shear(load) > SHEAR_LIMIT_N,
    }


def limit_summary(load: JointLoad, time) -> dict:
    """Peaks, limits and the number and first time of the frames above each limit."""
    time = np.asarray(time, dtype=float)
    out: dict = {
        "peak_compression_N": float(np.max(load.compression)),
        "peak_shear_N": float(np.max(total_shear(load))),
        "compression_action_limit_N": COMPRESSION_ACTION_LIMIT_N,
        "compression_maximum_permissible_limit_N": COMPRESSION_MAXIMUM_PERMISSIBLE_LIMIT_N,
        "shear_limit_N": SHEAR_LIMIT_N,
    }
    for name, flag in limit_flags(load).items():
        hit = np.flatnonzero(flag)
        out[f"frames_{name}"] = int(hit.size)
        out[f"first_time_{name}_s"] = float(time[hit[0]]) if hit.size else None
    return out
