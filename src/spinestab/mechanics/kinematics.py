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

from spinestab.blas import one_blas_thread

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
    """``R_ST = Rz(q0) Rx(q1) Ry(q2)`` for each frame, shape (n, 3, 3).

    Entries in closed form (the product ``(Rz Rx) Ry`` written out), which every frame of
    a motion evaluates several times.
    """
    q = _as_frames(q)
    c, s = np.cos(q), np.sin(q)
    c0, c1, c2 = c[:, 0], c[:, 1], c[:, 2]
    s0, s1, s2 = s[:, 0], s[:, 1], s[:, 2]
    s0s1, c0s1 = s0 * s1, c0 * s1
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = c0 * c2 - s0s1 * s2
    R[:, 0, 1] = -s0 * c1
    R[:, 0, 2] = c0 * s2 + s0s1 * c2
    R[:, 1, 0] = s0 * c2 + c0s1 * s2
    R[:, 1, 1] = c0 * c1
    R[:, 1, 2] = s0 * s2 - c0s1 * c2
    R[:, 2, 0] = -c1 * s2
    R[:, 2, 1] = s1
    R[:, 2, 2] = c1 * c2
    return R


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


def rotation_hessian_form(q, u_S, v_T) -> np.ndarray:
    """``u_S . (d2R_ST/dq_k dq_j) v_T`` for each frame, (n, 3 k, 3 j), symmetric.

    ``u_S`` and ``v_T``: (3,) or (n, 3). The same factors as :func:`rotation_derivatives`
    (``R = Rz(q0) Rx(q1) Ry(q2)`` differentiated factor by factor), contracted with the two
    vectors from both ends, so that no (n, 3, 3, 3, 3) stack of second derivatives is
    formed (a twentieth of the cost where only such a form is needed, e.g. the Hessian of
    a potential ``-m g . R c``).
    """
    q = _as_frames(q)
    n = q.shape[0]
    u = np.broadcast_to(np.asarray(u_S, dtype=float), (n, 3))
    v = np.broadcast_to(np.asarray(v_T, dtype=float), (n, 3))
    E = [[_axis_rotation(ax, q[:, k], o) for o in range(3)] for k, ax in enumerate(_AXES)]
    left = [np.einsum("na,nab->nb", u, E[0][o]) for o in range(3)]  # u^T d^o Rz
    right = [np.einsum("nab,nb->na", E[2][o], v) for o in range(3)]  # d^o Ry v
    H = np.empty((n, 3, 3))
    for k in range(3):
        for j in range(k, 3):
            o = [(i == k) + (i == j) for i in range(3)]
            H[:, k, j] = np.einsum("na,nab,nb->n", left[o[0]], E[1][o[1]], right[o[2]])
            H[:, j, k] = H[:, k, j]
    return H


def spatial_axes(q) -> np.ndarray:
    """Rotation axes ``a_k`` of the Cardan angles in S, ``dR/dq_k = [a_k]x R``, (n, 3 k, 3).

    For R = Rz(q0) Rx(q1) Ry(q2): a0 = e_z, a1 = Rz e_x, a2 = Rz Rx e_y (equivalently
    ``a_k = R E[:, k]``, the angular velocity map's columns in S).
    """
    q = _as_frames(q)
    c0, s0 = np.cos(q[:, 0]), np.sin(q[:, 0])
    c1, s1 = np.cos(q[:, 1]), np.sin(q[:, 1])
    a = np.zeros((q.shape[0], 3, 3))
    a[:, 0, 2] = 1.0
    a[:, 1, 0], a[:, 1, 1] = c0, s0
    a[:, 2, 0], a[:, 2, 1], a[:, 2, 2] = -s0 * c1, c0 * c1, s1
    return a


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


def body_rates(q, qd, qdd) -> tuple[np.ndarray, np.ndarray]:
    """Body angular velocity ``W = E qdot`` and acceleration ``Wdot = E qddot + Edot qdot``,
    each (n, 3): :func:`angular_velocity_map` and :func:`angular_velocity_map_rate`
    multiplied out, without forming the matrices (the products of stacks of 3x3 matrices
    cost a call per frame). The compiled forward kernel writes ``W`` the same way."""
    q, qd, qdd = _as_frames(q), _as_frames(qd), _as_frames(qdd)
    c1, s1, c2, s2, W = _velocity(q, qd)
    d0, d1, d2 = qd[:, 0], qd[:, 1], qd[:, 2]
    a0, a1, a2 = qdd[:, 0], qdd[:, 1], qdd[:, 2]
    Wd = np.empty_like(W)
    Wd[:, 0] = (-s2 * c1 * a0 + c2 * a1) + ((s2 * s1 * d1 - c2 * c1 * d2) * d0 - s2 * d2 * d1)
    Wd[:, 1] = (s1 * a0 + a2) + c1 * d1 * d0
    Wd[:, 2] = (c1 * c2 * a0 + s2 * a1) + ((-s1 * c2 * d1 - c1 * s2 * d2) * d0 + c2 * d2 * d1)
    return W, Wd


def body_angular_velocity(q, qd) -> np.ndarray:
    """``W = E qdot`` (n, 3), as :func:`body_rates`."""
    return _velocity(_as_frames(q), _as_frames(qd))[4]


def _velocity(q, qd):
    c1, s1 = np.cos(q[:, 1]), np.sin(q[:, 1])
    c2, s2 = np.cos(q[:, 2]), np.sin(q[:, 2])
    d0, d1, d2 = qd[:, 0], qd[:, 1], qd[:, 2]
    W = np.empty((q.shape[0], 3))
    W[:, 0] = -s2 * c1 * d0 + c2 * d1
    W[:, 1] = s1 * d0 + d2
    W[:, 2] = c1 * c2 * d0 + s2 * d1
    return c1, s1, c2, s2, W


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


#: Field metadata of arrays that do not run along the frames (a muscle set's points): a
#: per-frame slice (:func:`spinestab.mechanics.problem.frames_slice`) leaves them whole.
NOT_PER_FRAME = {"per_frame": False}


@dataclass(frozen=True)
class MuscleGeometry:
    """Muscle path quantities at a batch of postures.

    Stored (what the static optimisation needs):

    length : (n, m)            musculotendon length L. [m]
    moment_arm_T : (n, m, 3)   body-frame moment about L5-S1 per unit tension,
        ``R^T (p x O) / L`` (equal to :func:`body_moment_arms` of ``moment_arm``). [m]
        From :func:`muscle_geometry` a view of component rows (n, 3, m):
        ``np.swapaxes(moment_arm_T, 1, 2)`` is contiguous, the layout the per-frame
        contractions over muscles want.
    hessian : (n, m, 3, 3)     d2L/dq2. [m/rad^2]  (None when not requested)
    q : (n, 3)                 the postures. [rad]
    origin_S, insertion_T : (m, 3)  the muscles' points. [m]

    Computed when asked for (each access computes them again; none is kept per frame):

    moment_arm : (n, m, 3)     dL/dq (lengthening per radian of each coordinate). [m/rad]
    direction_T : (n, m, 3)    unit vector of the pull on the trunk, from I towards O, in T.
    insertion_S : (n, m, 3)    insertion point in S. [m]
    """

    length: np.ndarray
    moment_arm_T: np.ndarray
    q: np.ndarray
    origin_S: np.ndarray = dataclasses.field(metadata=NOT_PER_FRAME)
    insertion_T: np.ndarray = dataclasses.field(metadata=NOT_PER_FRAME)
    hessian: np.ndarray | None = None

    @property
    def moment_arm(self) -> np.ndarray:
        """dL/dq = -(moment_arm_T) E (paper eq. 4 with B = E^-1), (n, m, 3). [m/rad]"""
        E = angular_velocity_map(self.q)
        rows = np.matmul(np.swapaxes(E, 1, 2), np.swapaxes(self.moment_arm_T, 1, 2))
        np.negative(rows, out=rows)
        return rows.transpose(0, 2, 1)

    @property
    def direction_T(self) -> np.ndarray:
        """(R^T O - I) / L, the unit pull on the trunk in T, (n, m, 3)."""
        O_T = np.einsum("nji,mj->nmi", rotation(self.q), self.origin_S)
        return (O_T - self.insertion_T) / self.length[..., None]

    @property
    def insertion_S(self) -> np.ndarray:
        """Insertion points ``R p_TI`` in S, (n, m, 3). [m]"""
        return _insertion_S(rotation(self.q), self.insertion_T)

    def pull_T(self, force: np.ndarray, *, rotation_ST: np.ndarray | None = None) -> np.ndarray:
        """Sum of the muscle pulls on the trunk ``sum_i F_i u_i``, T components (n, 3). [N]

        ``force`` (n, m) [N]; ``rotation_ST`` (n, 3, 3): :func:`rotation` of ``q`` when the
        caller has it. With ``u_i = (R^T O_i - I_i) / L_i`` the sum is
        ``R^T (sum_i w_i O_i) - sum_i w_i I_i`` for ``w = F / L``: two products with the
        muscles' points, no per-muscle vectors.
        """
        w = force / self.length
        R = rotation(self.q) if rotation_ST is None else rotation_ST
        with one_blas_thread():  # products over all frames (spinestab.blas)
            at_origin, at_insertion = w @ self.origin_S, w @ self.insertion_T
        return np.einsum("nji,nj->ni", R, at_origin) - at_insertion


def _line_maps(origin_S: np.ndarray, insertion_T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients ``W_line, W_arm`` (10, 3 m) of the muscle lines, linear in ``R_ST``.

    With ``x = [R_00, R_01, ..., R_22, 1]`` of a frame, ``x @ W_line`` is the component rows
    (3, m) of ``R^T O - I`` (the line from the insertion to the origin, in T) and
    ``x @ W_arm`` those of ``I x R^T O`` (L times the body-frame moment arm). Both are
    linear in the entries of R, so all frames take one matrix product each.
    """
    m = origin_S.shape[0]
    W_line = np.zeros((10, 3, m))
    W_arm = np.zeros((10, 3, m))
    for j in range(3):
        for c in range(3):
            # (R^T O)_c = sum_j R_jc O_j
            W_line[3 * j + c, c] = origin_S[:, j]
            # (I x R^T O)_a = sum_{b,c} eps_abc I_b (R^T O)_c
            a, b = (c + 1) % 3, (c + 2) % 3  # eps_abc = +1, eps_bac = -1
            W_arm[3 * j + c, a] += insertion_T[:, b] * origin_S[:, j]
            W_arm[3 * j + c, b] -= insertion_T[:, a] * origin_S[:, j]
    W_line[9] = -insertion_T.T
    return W_line.reshape(10, 3 * m), W_arm.reshape(10, 3 * m)


def muscle_geometry(
    origin_S: np.ndarray,
    insertion_T: np.ndarray,
    q,
    *,
    second_derivatives: bool = True,
    rotation_ST: np.ndarray | None = None,
) -> MuscleGeometry:
    """Lengths, moment arms and (optionally) second derivatives of straight-line muscles.

    Everything of first order is taken in the body frame T, where the insertion is fixed:
    the line ``R^T O - I`` and the moment ``I x R^T O`` are linear in the entries of R, so
    all frames and muscles come from two matrix products (:func:`_line_maps`), with
    ``L = |R^T O - I|`` and the moment arm ``I x R^T O / L``. The first derivatives of the
    lengths follow without a solve, ``dL/dq = -(moment arm) E`` (paper eq. 4,
    ``N = -B^T (dL/dq)^T F`` with ``B = E^-1``), when they are asked for
    (:attr:`MuscleGeometry.moment_arm`). The second derivatives (the stability analysis
    needs them) by the formula of the module docstring.

    Parameters
    ----------
    origin_S : (m, 3)  pelvis-side points in S. [m]
    insertion_T : (m, 3)  trunk-side points in T. [m]
    q : (n, 3)  postures. [rad]
    rotation_ST : (n, 3, 3)  :func:`rotation` of ``q`` when the caller has it.
    """
    q = _as_frames(q)
    n = q.shape[0]
    origin_S = np.asarray(origin_S, dtype=float)
    insertion_T = np.asarray(insertion_T, dtype=float)
    m = origin_S.shape[0]
    R = rotation(q) if rotation_ST is None else rotation_ST
    x = np.empty((n, 10))
    x[:, :9] = R.reshape(n, 9)
    x[:, 9] = 1.0
    W_line, W_arm = _line_maps(origin_S, insertion_T)
    with one_blas_thread():  # products over all frames (spinestab.blas)
        line = (x @ W_line).reshape(n, 3, m)  # R^T O - I, component rows
        arm = (x @ W_arm).reshape(n, 3, m)  # I x R^T O
    line *= line
    L = line[:, 0] + line[:, 1]
    L += line[:, 2]
    np.sqrt(L, out=L)
    del line
    arm /= L[:, None, :]  # the body-frame moment arm
    geometry = MuscleGeometry(
        length=L,
        moment_arm_T=arm.transpose(0, 2, 1),
        q=q,
        origin_S=origin_S,
        insertion_T=insertion_T,
    )
    if second_derivatives:
        geometry = with_hessian(geometry, origin_S, insertion_T, q)
    return geometry


def _insertion_S(R: np.ndarray, insertion_T: np.ndarray) -> np.ndarray:
    """Insertion points ``R p_TI`` in S, (n, m, 3). [m]"""
    n = R.shape[0]
    with one_blas_thread():  # a product over all frames (spinestab.blas)
        p = R.reshape(3 * n, 3) @ insertion_T.T
    return p.reshape(n, 3, -1).transpose(0, 2, 1)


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
    q = _as_frames(q)
    insertion_T = np.asarray(insertion_T, dtype=float)
    H = _length_hessian(
        np.asarray(origin_S, dtype=float),
        insertion_T,
        q,
        _insertion_S(rotation(q), insertion_T),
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
