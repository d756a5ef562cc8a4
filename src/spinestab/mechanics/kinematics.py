"""Trunk orientation and straight-line muscle geometry, with exact derivatives.

All functions are batched over frames: ``q`` has shape ``(n_frames, 3)`` (see
:mod:`spinestab.conventions` for the Z-X-Y Cardan angles). Derivatives are analytic; the
tests compare them with central finite differences.

For a muscle from pelvis point O (frame S) to trunk point I (frame T), with
``d = R_ST(q) p_TI - p_SO`` and ``L = |d|``:

.. math::
    \\frac{\\partial L}{\\partial q_k} = u \\cdot \\partial_k p, \\qquad
    \\frac{\\partial^2 L}{\\partial q_k \\partial q_j} =
    \\frac{\\partial_k p \\cdot \\partial_j p + d \\cdot \\partial_{kj} p
    - \\partial_k L\\, \\partial_j L}{L}

with ``u = d / L`` and ``p = R_ST p_TI``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

# Axis index (X=0, Y=1, Z=2) of each Cardan angle in the sequence Z-X-Y.
_AXES = (2, 0, 1)


def _axis_rotation(axis: int, angle: np.ndarray, order: int) -> np.ndarray:
    """Elementary rotation about ``axis`` (or its ``order``-th derivative), shape (n, 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out = np.zeros(angle.shape + (3, 3))
    if order == 0:
        out[..., axis, axis] = 1.0
        out[..., i, i] = c
        out[..., j, j] = c
        out[..., i, j] = -s
        out[..., j, i] = s
    elif order == 1:
        out[..., i, i] = -s
        out[..., j, j] = -s
        out[..., i, j] = -c
        out[..., j, i] = c
    else:  # second derivative
        out[..., i, i] = -c
        out[..., j, j] = -c
        out[..., i, j] = s
        out[..., j, i] = -s
    return out


def _as_frames(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"q must have shape (n_frames, 3), got {q.shape}")
    return q


def rotation(q) -> np.ndarray:
    """``R_ST`` for each frame, shape (n, 3, 3)."""
    q = _as_frames(q)
    R = [_axis_rotation(ax, q[:, k], 0) for k, ax in enumerate(_AXES)]
    return R[0] @ R[1] @ R[2]


def rotation_derivatives(q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R_ST``, its first and second derivatives with respect to q.

    Returns
    -------
    R : (n, 3, 3)
    dR : (n, 3, 3, 3)      dR[:, k] = dR/dq_k
    d2R : (n, 3, 3, 3, 3)  d2R[:, k, j] = d2R/dq_k dq_j
    """
    q = _as_frames(q)
    n = q.shape[0]
    E = [[_axis_rotation(ax, q[:, k], o) for o in range(3)] for k, ax in enumerate(_AXES)]
    R = E[0][0] @ E[1][0] @ E[2][0]
    dR = np.empty((n, 3, 3, 3))
    d2R = np.empty((n, 3, 3, 3, 3))
    for k in range(3):
        ok = [1 if i == k else 0 for i in range(3)]
        dR[:, k] = E[0][ok[0]] @ E[1][ok[1]] @ E[2][ok[2]]
        for j in range(k, 3):
            o = [(i == k) + (i == j) for i in range(3)]
            d2R[:, k, j] = E[0][o[0]] @ E[1][o[1]] @ E[2][o[2]]
            d2R[:, j, k] = d2R[:, k, j]
    return R, dR, d2R


def angular_velocity_map(q) -> np.ndarray:
    """``E(q)`` with body angular velocity ``W = E(q) @ qdot`` (T components), shape (n, 3, 3).

    For R = Rz(q0) Rx(q1) Ry(q2): W = q0' Ry^T Rx^T e_z + q1' Ry^T e_x + q2' e_y. The paper's
    B is E^-1; E is singular only at 90 deg of lateral bending.
    """
    q = _as_frames(q)
    c1, s1 = np.cos(q[:, 1]), np.sin(q[:, 1])
    c2, s2 = np.cos(q[:, 2]), np.sin(q[:, 2])
    E = np.zeros((q.shape[0], 3, 3))
    E[:, 0, 0], E[:, 1, 0], E[:, 2, 0] = -s2 * c1, s1, c1 * c2
    E[:, 0, 1], E[:, 2, 1] = c2, s2
    E[:, 1, 2] = 1.0
    return E


def angular_velocity_map_derivatives(q) -> np.ndarray:
    """Partial derivatives ``dE/dq_j``, shape (n, 3, 3, 3) with index [:, j]."""
    q = _as_frames(q)
    c1, s1 = np.cos(q[:, 1]), np.sin(q[:, 1])
    c2, s2 = np.cos(q[:, 2]), np.sin(q[:, 2])
    dE = np.zeros((q.shape[0], 3, 3, 3))
    dE[:, 1, 0, 0], dE[:, 1, 1, 0], dE[:, 1, 2, 0] = s2 * s1, c1, -s1 * c2
    dE[:, 2, 0, 0], dE[:, 2, 2, 0] = -c2 * c1, -c1 * s2
    dE[:, 2, 0, 1], dE[:, 2, 2, 1] = -s2, c2
    return dE


def angular_velocity_map_rate(q, qd) -> np.ndarray:
    """Time derivative ``dE/dt`` along (q, qdot), shape (n, 3, 3)."""
    q, qd = _as_frames(q), _as_frames(qd)
    c1, s1 = np.cos(q[:, 1]), np.sin(q[:, 1])
    c2, s2 = np.cos(q[:, 2]), np.sin(q[:, 2])
    d1, d2 = qd[:, 1], qd[:, 2]
    Ed = np.zeros((q.shape[0], 3, 3))
    Ed[:, 0, 0] = s2 * s1 * d1 - c2 * c1 * d2
    Ed[:, 1, 0] = c1 * d1
    Ed[:, 2, 0] = -s1 * c2 * d1 - c1 * s2 * d2
    Ed[:, 0, 1] = -s2 * d2
    Ed[:, 2, 1] = c2 * d2
    return Ed


@dataclass(frozen=True)
class MuscleGeometry:
    """Muscle path quantities at a batch of postures.

    Attributes
    ----------
    length : (n, m)            musculotendon length L. [m]
    moment_arm : (n, m, 3)     dL/dq (lengthening per radian of each coordinate). [m/rad]
    hessian : (n, m, 3, 3)     d2L/dq2. [m/rad^2]  (None when not requested)
    direction_T : (n, m, 3)    unit vector of the pull on the trunk, from I towards O, in T.
    insertion_S : (n, m, 3)    insertion point in S. [m]
    moment_arm_T : (n, m, 3)   body-frame moment about L5-S1 per unit tension,
        ``R^T (p x O) / L`` (equal to :func:`body_moment_arms` of ``moment_arm``). [m]
    """

    length: np.ndarray
    moment_arm: np.ndarray
    hessian: np.ndarray | None
    direction_T: np.ndarray
    insertion_S: np.ndarray
    moment_arm_T: np.ndarray


def _spatial_axes(q: np.ndarray) -> np.ndarray:
    """Rotation axes ``a_k`` of the Cardan angles in S, ``dR/dq_k = [a_k]x R``, (n, 3 k, 3).

    For R = Rz(q0) Rx(q1) Ry(q2): a0 = e_z, a1 = Rz e_x, a2 = Rz Rx e_y.
    """
    c0, s0 = np.cos(q[:, 0]), np.sin(q[:, 0])
    c1, s1 = np.cos(q[:, 1]), np.sin(q[:, 1])
    a = np.zeros((q.shape[0], 3, 3))
    a[:, 0, 2] = 1.0
    a[:, 1, 0], a[:, 1, 1] = c0, s0
    a[:, 2, 0], a[:, 2, 1], a[:, 2, 2] = -s0 * c1, c0 * c1, s1
    return a


def muscle_geometry(
    origin_S: np.ndarray, insertion_T: np.ndarray, q, *, second_derivatives: bool = True
) -> MuscleGeometry:
    """Lengths, moment arms and (optionally) second derivatives of straight-line muscles.

    First derivatives by the rotation axes (``dp/dq_k = a_k x p``, so
    ``dL/dq_k = a_k . (O x p) / L``), evaluated for all frames and muscles in one pass on
    component rows; the second derivatives (the stability analysis needs them) by the
    formula of the module docstring.

    Parameters
    ----------
    origin_S : (m, 3)  pelvis-side points in S. [m]
    insertion_T : (m, 3)  trunk-side points in T. [m]
    q : (n, 3)  postures. [rad]
    """
    q = _as_frames(q)
    n = q.shape[0]
    origin_S = np.asarray(origin_S, dtype=float)
    insertion_T = np.asarray(insertion_T, dtype=float)
    R = rotation(q)
    # Component rows (n, 3, m): p = R p_TI for every frame in one matrix product.
    p = (R.reshape(3 * n, 3) @ insertion_T.T).reshape(n, 3, -1)
    O = origin_S.T
    d = p - O
    L = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)
    inv_L = 1.0 / L
    # c = (O x p) / L: dL/dq_k = a_k . c.
    c = np.empty_like(p)
    c[:, 0] = (O[1] * p[:, 2] - O[2] * p[:, 1]) * inv_L
    c[:, 1] = (O[2] * p[:, 0] - O[0] * p[:, 2]) * inv_L
    c[:, 2] = (O[0] * p[:, 1] - O[1] * p[:, 0]) * inv_L
    a = _spatial_axes(q)[..., None]  # (n, 3k, 3, 1)
    J = np.empty((n, L.shape[1], 3))
    for k in range(3):
        J[:, :, k] = a[:, k, 0] * c[:, 0] + a[:, k, 1] * c[:, 1] + a[:, k, 2] * c[:, 2]
    Rc = R[..., None]  # (n, 3, 3, 1)
    u = d * inv_L[:, None, :]
    direction_T = np.empty_like(J)  # R^T (O - I) / L
    moment_arm_T = np.empty_like(J)  # R^T (p x O) / L = -R^T c
    for i in range(3):
        direction_T[:, :, i] = -(
            Rc[:, 0, i] * u[:, 0] + Rc[:, 1, i] * u[:, 1] + Rc[:, 2, i] * u[:, 2]
        )
        moment_arm_T[:, :, i] = -(
            Rc[:, 0, i] * c[:, 0] + Rc[:, 1, i] * c[:, 1] + Rc[:, 2, i] * c[:, 2]
        )
    p_nm = p.transpose(0, 2, 1)
    H = None
    if second_derivatives:
        H = _length_hessian(origin_S, insertion_T, q, p_nm, J, L)
    return MuscleGeometry(
        length=L,
        moment_arm=J,
        hessian=H,
        direction_T=direction_T,
        insertion_S=p_nm,
        moment_arm_T=moment_arm_T,
    )


def _length_hessian(origin_S, insertion_T, q, p, J, L) -> np.ndarray:
    """d2L/dq2 (n, m, 3, 3) from the module docstring's formula. [m/rad^2]"""
    _, dR, d2R = rotation_derivatives(q)
    d = p - origin_S[None]
    dp = np.einsum("nkab,mb->nmka", dR, insertion_T)  # (n, m, 3k, 3)
    d2p = np.einsum("nkjab,mb->nmkja", d2R, insertion_T)
    return (
        np.einsum("nmka,nmja->nmkj", dp, dp)
        + np.einsum("nma,nmkja->nmkj", d, d2p)
        - J[..., :, None] * J[..., None, :]
    ) / L[..., None, None]


def with_hessian(
    geometry: MuscleGeometry, origin_S: np.ndarray, insertion_T: np.ndarray, q
) -> MuscleGeometry:
    """``geometry`` with its second derivatives (computed only if missing)."""
    if geometry.hessian is not None:
        return geometry
    H = _length_hessian(
        np.asarray(origin_S, dtype=float),
        np.asarray(insertion_T, dtype=float),
        _as_frames(q),
        geometry.insertion_S,
        geometry.moment_arm,
        geometry.length,
    )
    return dataclasses.replace(geometry, hessian=H)


def body_moment_arms(moment_arm: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Body-frame moment per unit tension, ``-(dL/dq) E^-1``, shape (n, m, 3). [m]

    Row i is the moment about L5-S1 (T components X, Y, Z) of 1 N of tension in muscle i:
    the generalised force ``-dL/dq^T`` mapped to the body frame by ``E^-T`` (paper eq. 4,
    N = -B^T (dL/dq)^T F).
    """
    # (J B)_i with B = E^-1, solved rather than inverted.
    return -np.swapaxes(np.linalg.solve(np.swapaxes(E, 1, 2), np.swapaxes(moment_arm, 1, 2)), 1, 2)
