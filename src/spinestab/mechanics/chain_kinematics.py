"""Poses of the lumbar chain and the polyline geometry of its fascicles.

Batched over frames: ``q`` has shape (n, 15), level ``j``'s Z-X-Y Cardan angles in
``q[:, 3j:3j+3]`` (:mod:`spinestab.mechanics.chain`).

Forward kinematics: body 0 is fixed (R_0 = I); ``R_{j+1} = R_j R(q_j)`` and the centre of
level ``j`` moves with body ``j``: ``c_0`` fixed, ``c_j = c_{j-1} + R_j (c°_j - c°_{j-1})``
(° the reference pose). A point fixed in body ``b`` is ``x = c_{b-1} + R_b (x° - c°_{b-1})``.

Moment arms: rotating level ``j``'s angle ``k`` turns every body above it about the axis
``a_jk`` (in S) through ``c_j``, with ``a_jk = R_j s_k(q_j)`` and ``s_k`` the Cardan axes of
:func:`spinestab.mechanics.kinematics._spatial_axes` in the frame of body ``j``. A path
segment from a point on a lower body to a point ``x_hi`` on a higher body, with unit vector
``w`` from the lower to the higher point, lengthens by
``dl/dq_jk = a_jk . ((x_hi - c_j) x w)`` for every level ``j`` it spans, zero otherwise;
a fascicle's ``dL/dq`` is the sum over its segments. The tests check it against central
finite differences of the lengths.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from spinestab.mechanics import kinematics
from spinestab.mechanics.chain import N_CHAIN_DOF, N_LEVELS, ChainModel, per_model


def as_chain_frames(q) -> np.ndarray:
    """``q`` as float (n, 15) (a single posture (15,) becomes (1, 15))."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2 or q.shape[1] != N_CHAIN_DOF:
        raise ValueError(f"q must have shape (n_frames, {N_CHAIN_DOF}), got {q.shape}")
    return q


@dataclass(frozen=True)
class ChainPose:
    """Body orientations and level centres at a batch of postures.

    Attributes
    ----------
    R : (n, 6, 3, 3)  rotation of every body (index 0 the fixed pelvis, identity) to S.
    centre_S : (n, 5, 3)  centre of every level in S (= origin of the body above it). [m]
    axes_S : (n, 5, 3, 3)  ``axes_S[:, j, k]`` the rotation axis of level j's angle k, S. [-]
    E : (n, 5, 3, 3)  ``E(q_j)``: relative angular velocity of level j in the frame of the
        body above it, ``w_j = E(q_j) qdot_j``.
    """

    R: np.ndarray
    centre_S: np.ndarray
    axes_S: np.ndarray
    E: np.ndarray


def chain_pose(model: ChainModel, q) -> ChainPose:
    """Forward kinematics of the chain (module docstring)."""
    q = as_chain_frames(q)
    n = q.shape[0]
    # The per-level maps of all levels at once (elementwise in the frames): (n, 5, 3, 3).
    q_levels = q.reshape(n * N_LEVELS, 3)
    rel = kinematics.rotation(q_levels).reshape(n, N_LEVELS, 3, 3)
    local_axes = kinematics.spatial_axes(q_levels).reshape(n, N_LEVELS, 3, 3)
    E = kinematics.angular_velocity_map(q_levels).reshape(n, N_LEVELS, 3, 3)
    R = np.empty((n, N_LEVELS + 1, 3, 3))
    R[:, 0] = np.eye(3)
    centre = np.empty((n, N_LEVELS, 3))
    c0 = model.joint_centre_S
    for j in range(N_LEVELS):
        if j == 0:
            centre[:, 0] = c0[0]
        else:
            centre[:, j] = centre[:, j - 1] + R[:, j] @ (c0[j] - c0[j - 1])
        R[:, j + 1] = R[:, j] @ rel[:, j]
    axes = np.einsum("njab,njkb->njka", R[:, :N_LEVELS], local_axes)
    return ChainPose(R=R, centre_S=centre, axes_S=axes, E=E)


def body_points(model: ChainModel, pose: ChainPose, body: np.ndarray, point_ref_S) -> np.ndarray:
    """Positions in S (n, P, 3) of points fixed in ``body`` (P,), given at the reference pose."""
    point_ref_S = np.asarray(point_ref_S, dtype=float)
    body = np.asarray(body)
    n = pose.R.shape[0]
    out = np.broadcast_to(point_ref_S, (n,) + point_ref_S.shape).copy()
    for b in range(1, N_LEVELS + 1):  # one matrix product per body
        on = np.flatnonzero(body == b)
        if on.size:
            local = point_ref_S[on] - model.joint_centre_S[b - 1]
            out[:, on] = pose.centre_S[:, b - 1, None, :] + local @ np.swapaxes(pose.R[:, b], 1, 2)
    return out


@dataclass(frozen=True)
class ChainGeometry:
    """Fascicle paths at a batch of postures (n frames, m fascicles).

    Attributes
    ----------
    pose : ChainPose
    length : (n, m)  path length L. [m]
    moment_arm : (n, m, 15)  dL/dq. [m/rad]
    level_moment_arm : (n, m, 5, 3)  moment about each level's centre, per unit tension,
        on the bodies above it, in the frame of the body above the level (the level's disc
        frame); zero for levels the fascicle does not cross. [m]
    level_pull : (n, m, 5, 3)  force per unit tension on the bodies above each level, in
        that level's disc frame (sum over the segments that cross it). [-]
    model : ChainModel  the model whose paths these are.

    The three (n, m, 15) arrays of :func:`chain_geometry` are evaluated with the lengths; a
    geometry of :func:`lazy_chain_geometry` evaluates them (by the same code) when one of
    them is first read.
    """

    pose: ChainPose
    length: np.ndarray
    model: ChainModel = field(repr=False)
    _given: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @cached_property
    def _dense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._given is not None:
            return self._given
        return _path_geometry(self.model, self.pose)[1:]

    @property
    def moment_arm(self) -> np.ndarray:
        return self._dense[0]

    @property
    def level_moment_arm(self) -> np.ndarray:
        return self._dense[1]

    @property
    def level_pull(self) -> np.ndarray:
        return self._dense[2]


def lazy_chain_geometry(model: ChainModel, pose: ChainPose, length: np.ndarray) -> ChainGeometry:
    """The :class:`ChainGeometry` of ``pose`` with the path lengths ``length`` (n, m) already
    known (e.g. from a compiled evaluation); its moment arms and pulls are evaluated by
    :func:`chain_geometry`'s code when first read."""
    return ChainGeometry(pose=pose, length=length, model=model)


def _segments(model: ChainModel):
    """Consecutive point pairs of every path: (start point, end point, fascicle) (S,)
    (:attr:`~spinestab.mechanics.chain.ChainModel.path_segments`, computed once per model)."""
    return model.path_segments


@dataclass(frozen=True)
class _PathLayout:
    """Index arrays of a model's paths for :func:`chain_geometry` (computed once per model).

    Points are sorted by body, so that each body's points are one contiguous slice
    (``body_slices[b]``) evaluated by one matrix product; ``local`` (3, P) are their
    coordinates relative to the origin of their body at the reference pose. Segments join
    ``seg_lo`` to ``seg_hi`` (positions in the sorted points, lower body first); a
    fascicle's segments are consecutive from ``first``. ``crossing[r]`` (5, m) is the
    segment of fascicle i that crosses level j (the r-th such segment of the path, for
    paths that cross a level more than once), or ``S`` (zero coordinates) where there is
    none.
    """

    body_slices: tuple[slice, ...]
    local: np.ndarray
    seg_lo: np.ndarray
    seg_hi: np.ndarray
    first: np.ndarray
    crossing: tuple[np.ndarray, ...]
    tables: tuple[np.ndarray, ...] = ()


@per_model
def _path_layout(model: ChainModel) -> _PathLayout:
    """The :class:`_PathLayout` of ``model``, cached for the model's lifetime (models are
    immutable, so the layout never goes stale)."""
    layout = _build_layout(model)
    return replace(layout, tables=_tables(model, layout))


def _build_layout(model: ChainModel) -> _PathLayout:
    body = model.point_body
    m = model.n_muscles
    order = np.argsort(body, kind="stable")
    position = np.empty_like(order)
    position[order] = np.arange(order.size)
    bounds = np.searchsorted(body[order], np.arange(N_LEVELS + 2))
    body_slices = tuple(slice(int(bounds[b]), int(bounds[b + 1])) for b in range(N_LEVELS + 1))
    origin = np.vstack([np.zeros(3), model.joint_centre_S])  # body 0 is fixed: x = x°
    local = (model.point_S[order] - origin[body[order]]).T.copy()
    s0, s1, owner = _segments(model)
    b0, b1 = body[s0], body[s1]
    flip = b0 > b1
    lo_pt, hi_pt = position[np.where(flip, s1, s0)], position[np.where(flip, s0, s1)]
    lo_b, hi_b = np.minimum(b0, b1), np.maximum(b0, b1)
    n_seg = s0.size
    crossing: list[np.ndarray] = []
    for j in range(N_LEVELS):
        for r, seg in enumerate(_by_rank(np.flatnonzero((lo_b <= j) & (j < hi_b)), owner)):
            if r == len(crossing):
                crossing.append(np.full((N_LEVELS, m), n_seg))
            crossing[r][j, owner[seg]] = seg
    return _PathLayout(
        body_slices=body_slices,
        local=local,
        seg_lo=lo_pt,
        seg_hi=hi_pt,
        first=np.searchsorted(owner, np.arange(m)),
        crossing=tuple(crossing),
    )


def path_tables(model: ChainModel) -> tuple[np.ndarray, ...]:
    """The model's path layout as plain arrays, for the compiled twin of
    :func:`chain_geometry` (:mod:`spinestab.mechanics.chain_problem_kernels`): point
    coordinates ``local`` (3, P) sorted by body, body b's points ``bounds[b]:bounds[b + 1]``
    (7,), segment end points ``seg_lo``, ``seg_hi`` (S,), fascicle i's segments
    ``first[i]:first[i + 1]`` (m + 1,), and the segments that cross level j,
    ``level_seg[level_ptr[j]:level_ptr[j + 1]]``, with their fascicles ``level_owner``
    (computed once per model, with its layout)."""
    return _path_layout(model).tables


def _tables(model: ChainModel, lay: _PathLayout) -> tuple[np.ndarray, ...]:
    """:func:`path_tables` from the layout ``lay`` of ``model``."""
    bounds = [sl.start for sl in lay.body_slices] + [lay.body_slices[-1].stop]
    n_seg = lay.seg_lo.size
    seg = [
        np.sort(np.concatenate([c[j][c[j] < n_seg] for c in lay.crossing])) for j in range(N_LEVELS)
    ]
    level_seg = np.concatenate(seg)
    as_int = np.int64
    tables = (
        lay.local,
        np.asarray(bounds, dtype=as_int),
        lay.seg_lo.astype(as_int),
        lay.seg_hi.astype(as_int),
        np.append(lay.first, n_seg).astype(as_int),
        np.cumsum([0] + [s.size for s in seg]).astype(as_int),
        level_seg.astype(as_int),
        model.path_segments[2][level_seg].astype(as_int),
    )
    for t in tables:
        t.flags.writeable = False
    return tables


def _by_rank(seg: np.ndarray, owner: np.ndarray) -> list[np.ndarray]:
    """``seg`` split by the rank of each segment among its fascicle's (sorted) segments."""
    rank = np.zeros(seg.size, dtype=np.int64)
    for e in range(1, seg.size):
        if owner[seg[e]] == owner[seg[e - 1]]:
            rank[e] = rank[e - 1] + 1
    return [seg[rank == r] for r in range(int(rank.max()) + 1 if seg.size else 0)]


#: Frames evaluated together by :func:`chain_geometry`: the chunk's arrays stay in cache.
_CHUNK = 16


def chain_geometry(model: ChainModel, q) -> ChainGeometry:
    """Lengths, moment arms and per-level moment arms of every fascicle (module docstring).

    Evaluated in chunks of frames (the chunk's arrays stay in cache) from the index arrays
    of :func:`_path_layout`: the points body by body; every segment's length, direction
    ``w`` and moment ``x_hi x w`` (its Plücker coordinates); then, for every level j and
    fascicle at once, the coordinates of the segment that crosses the level (zero where
    none does) times one (6, 9) matrix per frame and level: with row vectors, the moment
    about the level's centre is ``(x_hi - c_j) x w = x_hi x w + w [c_j]x``, the disc-frame
    components are ``v R_{j+1}`` and ``dL/dq_jk = a_jk . moment`` (module docstring).
    """
    pose = chain_pose(model, q)
    length, *dense = _path_geometry(model, pose)
    return ChainGeometry(pose=pose, length=length, model=model, _given=tuple(dense))


def _path_geometry(model: ChainModel, pose: ChainPose):
    """Length (n, m), dL/dq (n, m, 15), level moment arm and level pull (n, m, 5, 3) at
    ``pose`` (:func:`chain_geometry`)."""
    n = pose.R.shape[0]
    m = model.n_muscles
    lay = _path_layout(model)
    length = np.empty((n, m))
    # Outputs (n, m, 15), written through views (n, 5, m, 3) by the products below.
    out = [np.empty((n, m, N_CHAIN_DOF)) for _ in range(3)]
    views = [o.reshape(n, m, N_LEVELS, 3).transpose(0, 2, 1, 3) for o in out]
    n_points = lay.local.shape[1]
    n_seg = lay.seg_lo.size
    fixed = lay.body_slices[0]
    for start in range(0, n, _CHUNK):
        sl = slice(start, min(start + _CHUNK, n))
        R, centre = pose.R[sl], pose.centre_S[sl]
        nc = R.shape[0]
        # x = c_{b-1} + R_b (x° - c°_{b-1}) (module docstring), body by body: (nc, 3, P)
        x = np.empty((nc, 3, n_points))
        x[:, :, fixed] = lay.local[:, fixed]
        for b in range(1, N_LEVELS + 1):
            on = lay.body_slices[b]
            x[:, :, on] = np.matmul(R[:, b], lay.local[:, on])
            x[:, :, on] += centre[:, b - 1, :, None]
        d = x[:, :, lay.seg_hi] - x[:, :, lay.seg_lo]  # (nc, 3, S)
        seg_len = np.sqrt(np.einsum("nas,nas->ns", d, d))
        length[sl] = np.add.reduceat(seg_len, lay.first, axis=1)
        w = d / seg_len[:, None, :]
        xh = x[:, :, lay.seg_hi]
        # Plücker coordinates (x_hi x w, w) per segment, rows; the last row: no crossing.
        plk = np.zeros((nc, n_seg + 1, 6))
        plk[:, :n_seg, 0] = xh[:, 1] * w[:, 2] - xh[:, 2] * w[:, 1]
        plk[:, :n_seg, 1] = xh[:, 2] * w[:, 0] - xh[:, 0] * w[:, 2]
        plk[:, :n_seg, 2] = xh[:, 0] * w[:, 1] - xh[:, 1] * w[:, 0]
        plk[:, :n_seg, 3:] = np.swapaxes(w, 1, 2)
        coords = plk[:, lay.crossing[0]]  # (nc, 5, m, 6)
        for extra in lay.crossing[1:]:
            coords += plk[:, extra]
        block = np.matmul(coords, _level_maps(pose, sl))  # (nc, 5, m, 9)
        for q_, view in enumerate(views):
            view[sl] = block[..., 3 * q_ : 3 * q_ + 3]
    return (
        length,
        out[2],
        out[0].reshape(n, m, N_LEVELS, 3),
        out[1].reshape(n, m, N_LEVELS, 3),
    )


def _level_maps(pose: ChainPose, sl: slice) -> np.ndarray:
    """The (6, 9) maps of :func:`_chain_geometry` for the frames ``sl``, (nc, 5, 6, 9).

    Row vectors (moment ``M = x_hi x w``, direction ``w``) to (level moment arm
    ``-(M + w [c]x) R``, level pull ``-w R``, dL/dq ``(M + w [c]x) a^T``), with ``R`` the
    body above the level and ``a`` (3 x 3, rows the axes) its three rotation axes in S.
    """
    R_up = pose.R[sl, 1:]
    c = pose.centre_S[sl]
    axes_T = np.swapaxes(pose.axes_S[sl], 2, 3)
    cx = np.zeros(c.shape + (3,))  # [c]x
    cx[..., 0, 1], cx[..., 0, 2] = -c[..., 2], c[..., 1]
    cx[..., 1, 0], cx[..., 1, 2] = c[..., 2], -c[..., 0]
    cx[..., 2, 0], cx[..., 2, 1] = -c[..., 1], c[..., 0]
    T = np.zeros(c.shape[:2] + (6, 9))
    T[..., :3, 0:3] = -R_up
    T[..., :3, 6:9] = axes_T
    T[..., 3:, 0:3] = -(cx @ R_up)
    T[..., 3:, 3:6] = -R_up
    T[..., 3:, 6:9] = cx @ axes_T
    return T


@dataclass(frozen=True)
class ChainMotionState:
    """Angular velocities and accelerations of the moving bodies, and of their centres of
    mass, in S (n, 5, 3): body ``b + 1`` at index ``b``.

    omega_S [rad/s], alpha_S [rad/s^2], com_S [m], com_acc_S [m/s^2].
    """

    omega_S: np.ndarray
    alpha_S: np.ndarray
    com_S: np.ndarray
    com_acc_S: np.ndarray


def chain_motion_state(model: ChainModel, pose: ChainPose, q, qd, qdd) -> ChainMotionState:
    """Body velocities and accelerations by the outward recursion of a serial chain.

    ``omega_{j+1} = omega_j + R_{j+1} E_j qdot_j``;
    ``alpha_{j+1} = alpha_j + omega_{j+1} x (R_{j+1} E_j qdot_j) + R_{j+1}(Edot_j qdot_j
    + E_j qddot_j)``; a point r fixed in body b (origin c_{b-1}) accelerates by
    ``a_origin + alpha x r + omega x (omega x r)``, the origins by the same rule along
    the chain (Featherstone 2008, Rigid Body Dynamics Algorithms, ch. 3).
    """
    q, qd, qdd = (as_chain_frames(v) for v in (q, qd, qdd))
    n = q.shape[0]
    omega = np.zeros((n, N_LEVELS, 3))
    alpha = np.zeros((n, N_LEVELS, 3))
    com = np.zeros((n, N_LEVELS, 3))
    com_acc = np.zeros((n, N_LEVELS, 3))
    w_prev = np.zeros((n, 3))
    a_prev = np.zeros((n, 3))
    origin_acc = np.zeros((n, 3))  # acceleration of the centre of level j (origin of body j+1)
    # The levels' relative rates in the frames of the bodies above them, all levels at once:
    # R_{j+1} of E_j qdot_j and of Edot_j qdot_j + E_j qddot_j.
    qd_l, qdd_l = qd.reshape(n, N_LEVELS, 3, 1), qdd.reshape(n, N_LEVELS, 3, 1)
    Ed = kinematics.angular_velocity_map_rate(
        q.reshape(n * N_LEVELS, 3), qd.reshape(n * N_LEVELS, 3)
    ).reshape(n, N_LEVELS, 3, 3)
    R_up = pose.R[:, 1:]
    rel_all = np.matmul(R_up, np.matmul(pose.E, qd_l))[..., 0]
    acc_all = np.matmul(R_up, np.matmul(Ed, qd_l) + np.matmul(pose.E, qdd_l))[..., 0]
    r_com_all = np.matmul(R_up, (model.com_S - model.joint_centre_S)[None, :, :, None])[..., 0]
    for j in range(N_LEVELS):
        if j > 0:
            r = pose.centre_S[:, j] - pose.centre_S[:, j - 1]
            origin_acc = origin_acc + _cross(a_prev, r) + _cross(w_prev, _cross(w_prev, r))
        rel = rel_all[:, j]
        w = w_prev + rel
        a = a_prev + _cross(w, rel) + acc_all[:, j]
        r_com = r_com_all[:, j]
        com[:, j] = pose.centre_S[:, j] + r_com
        com_acc[:, j] = origin_acc + _cross(a, r_com) + _cross(w, _cross(w, r_com))
        omega[:, j], alpha[:, j] = w, a
        w_prev, a_prev = w, a
    return ChainMotionState(omega_S=omega, alpha_S=alpha, com_S=com, com_acc_S=com_acc)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` of stacks of 3-vectors (n, 3): :func:`numpy.cross`'s arithmetic without its
    axis handling, which costs more than the products on arrays this small."""
    out = np.empty(a.shape)
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    np.subtract(a1 * b2, a2 * b1, out=out[:, 0])
    np.subtract(a2 * b0, a0 * b2, out=out[:, 1])
    np.subtract(a0 * b1, a1 * b0, out=out[:, 2])
    return out
