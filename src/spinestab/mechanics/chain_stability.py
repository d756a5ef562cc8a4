r"""Stability of the lumbar chain: the Hessian of its potential energy (energy criterion).

Bergmark (1989) and Cholewicki & McGill (1996): at a static posture ``q*`` with muscle
tensions ``F_i``, each fascicle stores ``V_i = F_i dL_i + k_i dL_i^2 / 2`` with
``dL_i = L_i(q) - L_i(q*)`` and the stiffness ``k_i = q_B F_i / L_i`` (Bergmark's
dimensionless muscle stiffness ``q_B``); the discs and ligaments store ``K_j q_j^2 / 2``
per coordinate (with nonlinear curves their ``U(q)``, and ``diag(K)`` below is their
tangent ``-dQ/dq`` at ``q``), gravity ``U = -sum_b m_b g . x_b``. The chain is stable when
the Hessian

.. math::
    H = \sum_i \left(k_i\, \nabla L_i \nabla L_i^T + F_i \nabla^2 L_i\right)
        + \nabla^2 U + \mathrm{diag}(K)

is positive definite (15 x 15 in the level angles; ``C^T H C`` in a reduced mode
``q = C r``). Its smallest eigenvalue and eigenvector say how and where the chain buckles:
the level that carries most of the eigenvector's norm.

Second derivatives of the paths: for a serial chain of rotations, a point ``x`` on a body
above both coordinates ``p`` and ``s`` (``p`` not above ``s``: a lower level, or the same
level and an earlier Cardan angle) has

.. math::
    \partial_s x = a_s \times (x - c_s), \qquad
    \partial_p \partial_s x = a_p \times (a_s \times (x - c_s)),

(the axis ``a_s`` and centre ``c_s`` move rigidly with ``p``; Jacobi's identity collects
the terms), and a segment of length ``l = |d|``, ``d = x_hi - x_lo``, has
``l_ps = (d_p . d_s - (w . d_p)(w . d_s)) / l + w . d_ps``. The gravity Hessian uses the
same point derivatives at the centres of mass. The tests compare ``H`` with central
finite differences of the potential.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from spinestab.conventions import GRAVITY, GRAVITY_DIRECTION_S
from spinestab.mechanics.chain import LEVELS, N_CHAIN_DOF, N_LEVELS, ChainModel
from spinestab.mechanics.chain_dynamics import (
    gravity_potential,
    passive_potential,
    passive_tangent_stiffness,
)
from spinestab.mechanics.chain_kinematics import (
    ChainGeometry,
    ChainPose,
    _segments,
    as_chain_frames,
    body_points,
    chain_geometry,
    chain_pose,
)

_LEVEL_OF = np.repeat(np.arange(N_LEVELS), 3)  # level of each of the 15 coordinates


def _point_derivatives(pose: ChainPose, frame: int, x: np.ndarray, body: np.ndarray):
    """First (P, 15, 3) and second (P, 15, 15, 3) derivatives of points ``x`` (P, 3) fixed
    in ``body`` (P,), at one frame (module docstring)."""
    a = pose.axes_S[frame].reshape(N_CHAIN_DOF, 3)  # (15, 3)
    c = pose.centre_S[frame][_LEVEL_OF]  # (15, 3)
    moves = _LEVEL_OF[None, :] < body[:, None]  # (P, 15): coordinate below the point's body
    r = x[:, None, :] - c[None, :, :]  # (P, 15, 3)
    d1 = np.cross(a[None], r) * moves[..., None]
    # d2[p, s] = a_p x (a_s x r_s) for p not after s; symmetric fill.
    inner = d1  # a_s x r_s, (P, 15, 3)
    d2 = np.cross(a[None, :, None, :], inner[:, None, :, :])  # (P, p, s, 3)
    order = np.arange(N_CHAIN_DOF)
    upper = order[:, None] <= order[None, :]  # p <= s (coordinates are ordered bottom up)
    d2 = np.where(upper[None, :, :, None], d2, np.swapaxes(d2, 1, 2))
    both = moves[:, :, None] & moves[:, None, :]
    return d1, d2 * both[..., None]


@dataclass(frozen=True)
class _SegmentFrames:
    """A chunk of frames' segment kinematics (f frames, P points, S segments): point positions
    x (f, P, 3), level axes a and centres c per coordinate (f, 15, 3), segment unit vectors
    w (f, S, 3) and lengths (f, S), and the segments' ``d(x_hi - x_lo)/dq`` dp (f, S, 15, 3)."""

    x: np.ndarray
    a: np.ndarray
    c: np.ndarray
    w: np.ndarray
    length: np.ndarray
    dp: np.ndarray


def _segment_frames(model: ChainModel, q, chunk: int):
    """``(frame slice, _SegmentFrames)`` for ``q`` (n, 15) in chunks of ``chunk`` frames
    (the first derivatives of the module docstring, masked by the coordinates that move
    each point)."""
    s0, s1, _ = _segments(model)
    body = model.point_body
    moves = (_LEVEL_OF[None, :] < body[:, None]).astype(float)  # (P, 15)
    for lo in range(0, q.shape[0], chunk):
        sl = slice(lo, min(q.shape[0], lo + chunk))
        pose = chain_pose(model, q[sl])
        x = body_points(model, pose, body, model.point_S)  # (f, P, 3)
        a = pose.axes_S.reshape(-1, N_CHAIN_DOF, 3)
        c = pose.centre_S[:, _LEVEL_OF]
        d = x[:, s1] - x[:, s0]
        length = np.linalg.norm(d, axis=2)
        d1 = _cross(a[:, None], x[:, :, None, :] - c[:, None]) * moves[None, :, :, None]
        yield sl, _SegmentFrames(x, a, c, d / length[..., None], length, d1[:, s1] - d1[:, s0])


def length_hessian(model: ChainModel, q) -> np.ndarray:
    """``d2L/dq2`` of every fascicle, shape (n, m, 15, 15). [m/rad^2]

    Per segment (module docstring) ``l_ps = (d_p . d_s - (w . d_p)(w . d_s)) / l + w . d_ps``;
    the curvature term needs no (points, 15, 15, 3) array: for a point x moved by
    coordinate s (p <= s),
    ``w . (a_p x (a_s x (x - c_s))) = (w . a_s)(a_p . x) - (w . a_s)(a_p . c_s)
    - ((w . x) - (w . c_s))(a_p . a_s)``: outer products of 15-vectors and two 15 x 15
    matrices per frame, masked by the coordinates that move the point.
    """
    q = as_chain_frames(q)
    n = q.shape[0]
    s0, s1, owner = _segments(model)
    body = model.point_body
    first = np.searchsorted(owner, np.arange(model.n_muscles))  # segments are owner-sorted
    moves = (_LEVEL_OF[None, :] < body[:, None]).astype(float)  # (P, 15)
    order = np.arange(N_CHAIN_DOF)
    upper = order[:, None] <= order[None, :]
    out = np.empty((n, model.n_muscles, N_CHAIN_DOF, N_CHAIN_DOF))
    for sl, seg in _segment_frames(model, q, _CHUNK):
        x, a, c, w, length, dp = seg.x, seg.a, seg.c, seg.w, seg.length, seg.dp
        wp = np.einsum("fspa,fsa->fsp", dp, w)
        stretch = (dp @ np.swapaxes(dp, 2, 3) - wp[..., :, None] * wp[..., None, :]) / length[
            ..., None, None
        ]
        wa = np.einsum("fsa,fka->fsk", w, a)  # w . a_s
        wc = np.einsum("fsa,fka->fsk", w, c)  # w . c_s
        a_c = np.einsum("fpa,fka->fpk", a, c)  # a_p . c_s
        a_a = np.einsum("fpa,fka->fpk", a, a)  # a_p . a_s
        curv = np.zeros_like(stretch)
        for pts, sign in ((s1, 1.0), (s0, -1.0)):
            xp = x[:, pts]  # (f, S, 3)
            ax = np.einsum("fpa,fsa->fsp", a, xp)  # a_p . x
            wx = np.einsum("fsa,fsa->fs", w, xp)  # w . x
            term = (
                wa[:, :, None, :] * (ax[:, :, :, None] - a_c[:, None])
                - (wx[..., None] - wc)[:, :, None, :] * a_a[:, None]
            )
            curv += sign * term * moves[pts][None, :, None, :]
        curv = np.where(upper, curv, np.swapaxes(curv, 2, 3))
        out[sl] = np.add.reduceat(stretch + curv, first, axis=1)
    return out


_CHUNK = 16  # frames per pass of length_hessian

_FRAME_CHUNK = 64  # frames per pass of tension_hessian (bounds its (frames, points, 15, 3))


def tension_hessian(model: ChainModel, q, force) -> np.ndarray:
    """``sum_i F_i d2L_i/dq2`` (n, 15, 15) for tensions ``force`` (n, m) [N]. [N·m/rad^2]

    The same sum as ``einsum(force, length_hessian)`` without the per-fascicle Hessians:
    the curvature term ``sum_s F_s w_s . d_ps`` of the segments is gathered per point,
    ``u_P = sum F w`` over the segments ending at P minus those starting there, and with
    ``a_p x (a_s x r) = a_s (a_p . r) - r (a_p . a_s)`` (module docstring) it needs only
    ``X = sum_P u_P x_P^T`` and ``U = sum_P u_P`` over the points on the bodies above
    coordinate s's level. The tests compare it with the per-fascicle sum.
    """
    q = as_chain_frames(q)
    n = q.shape[0]
    force = np.broadcast_to(np.asarray(force, dtype=float), (n, model.n_muscles))
    s0, s1, owner = _segments(model)
    body = model.point_body
    above = body[None, :] > np.arange(N_LEVELS)[:, None]  # (5, P): point above level
    order = np.arange(N_CHAIN_DOF)
    upper = order[:, None] <= order[None, :]
    out = np.empty((n, N_CHAIN_DOF, N_CHAIN_DOF))
    for sl, seg in _segment_frames(model, q, _FRAME_CHUNK):
        x, a, c, w, length, J = seg.x, seg.a, seg.c, seg.w, seg.length, seg.dp
        fw = force[sl][:, owner, None] * w  # (f, S, 3)
        # Stretch term: sum_s F_s / l_s J_s (I - w w^T) J_s^T, J_s = dx_hi/dq - dx_lo/dq.
        Jw = np.einsum("fspa,fsa->fsp", J, w)
        g = force[sl][:, owner] / length
        Jt = np.moveaxis(J, 2, 1).reshape(J.shape[0], N_CHAIN_DOF, -1)  # (f, 15, S*3)
        gJ = np.moveaxis(J * g[..., None, None], 2, 1).reshape(Jt.shape)
        stretch = gJ @ np.swapaxes(Jt, 1, 2) - np.swapaxes(Jw * g[..., None], 1, 2) @ Jw
        # Curvature term from the per-point sums.
        u = np.zeros_like(x)
        u_by_point, fw_by_segment = np.swapaxes(u, 0, 1), np.swapaxes(fw, 0, 1)  # views
        np.add.at(u_by_point, s1, fw_by_segment)
        np.subtract.at(u_by_point, s0, fw_by_segment)
        X_lvl = np.einsum("lP,fPi,fPj->flij", above, u, x)  # (f, 5, 3, 3)
        U_lvl = np.einsum("lP,fPi->fli", above, u)  # (f, 5, 3)
        X, U = X_lvl[:, _LEVEL_OF], U_lvl[:, _LEVEL_OF]  # per coordinate s
        ap_as = np.einsum("fpi,fsi->fps", a, a)
        curv = (
            np.einsum("fsi,fsij,fpj->fps", a, X, a)
            - np.einsum("fsi,fsi->fs", U, a)[:, None, :] * np.einsum("fpi,fsi->fps", a, c)
            - (np.trace(X, axis1=2, axis2=3) - np.einsum("fsi,fsi->fs", U, c))[:, None, :] * ap_as
        )
        curv = np.where(upper[None], curv, np.swapaxes(curv, 1, 2))
        out[sl] = stretch + curv
    return out


def reduced_length_hessian(
    model: ChainModel, q, C: np.ndarray, pose: ChainPose | None = None
) -> np.ndarray:
    """``C^T (d2L/dq2) C`` of every fascicle, shape (n, m, d, d), for a mode ``q = C r``
    (C (15, d)), without forming the 15 x 15 Hessians. [m/rad^2]

    The derivatives of a point along the mode are affine in the point, one map per body
    (:func:`_body_maps`), so a segment's stretch and curvature terms (module docstring) are
    products of its endpoints' homogeneous coordinates with the maps of their bodies.
    ``pose``: the chain's pose at ``q``, if known.
    """
    return _mode_hessians(model, as_chain_frames(q), np.asarray(C, dtype=float), pose)[0]


def reduced_length_hessian_along(
    model: ChainModel, q, C: np.ndarray, v, pose: ChainPose | None = None
) -> np.ndarray:
    """``C^T (d2L/dq2) C v`` of every fascicle, shape (n, m, d): the Hessians of
    :func:`reduced_length_hessian` applied to one vector per frame, ``v`` (n, d) in the
    mode's coordinates (e.g. the rates, for ``d Ldot/dr`` at fixed rates), from the same
    per-body maps without forming any d x d matrix per segment: per segment
    ``Y (Y^T v) + (w . Q) v`` (module docstring), d times fewer products. [m/rad^2 · v]
    """
    q = as_chain_frames(q)
    C = np.asarray(C, dtype=float)
    v = np.asarray(v, dtype=float)
    n, d, m = q.shape[0], C.shape[1], model.n_muscles
    if v.shape != (n, d):
        raise ValueError(f"v must have shape ({n}, {d}), got {v.shape}")
    pose = chain_pose(model, q) if pose is None else pose
    (s0, s1, owner), f_hi, f_lo = _mode_layout(model)
    first = np.searchsorted(owner, np.arange(m))
    count = np.bincount(owner, minlength=m)
    n_seg = s0.size
    out = np.empty((n, m, d))
    for lo in range(0, n, _MODE_CHUNK):
        rows = np.arange(lo, min(n, lo + _MODE_CHUNK))
        sub = _pose_rows(pose, rows)
        a = sub.axes_S.reshape(-1, N_CHAIN_DOF, 3)
        k = a.shape[0]
        Dmap, coef = _body_maps(a, sub.centre_S[:, _LEVEL_OF], C)
        fs, length, w = _segment_features(model, sub, (s0, s1, f_hi, f_lo))
        D = np.matmul(fs, Dmap).reshape(k, n_seg, d, 3)
        wDs = np.einsum("ksdi,ksi->ksd", D, w)
        Y = (D - wDs[..., None] * w[:, :, None, :]) / np.sqrt(length)[..., None, None]
        Yv = np.einsum("ksei,ke->ksi", Y, v[rows])
        total = np.einsum("ksdi,ksi->ksd", Y, Yv)
        # (w . Q_seg) v = (w (x) f_seg) . (coef v): v contracted with the coefficients.
        psi = (w[:, :, :, None] * fs[:, :, None, :]).reshape(k, n_seg, -1)
        coef_v = np.einsum("kfide,ke->kfid", coef.reshape(k, 4 * N_LEVELS, 3, d, d), v[rows])
        coef_v = np.swapaxes(coef_v, 1, 2).reshape(k, -1, d)
        total += np.matmul(psi, coef_v)
        out[lo : lo + k] = _fascicle_sums(total, first, count)
    return out


_MODE_CHUNK = 32  # frames per pass of _mode_hessians (bounds its (frames, segments, d*d))


def _mode_layout(model: ChainModel):
    """The segments of :func:`_mode_hessians`, those between two bodies (a segment within one
    body keeps its length: its second derivatives vanish), as (start, end, fascicle), and
    their flat gather indices: for every such segment and moving body b = 1..5 the
    homogeneous coordinates ``(x, 1)`` of its upper point if that point is on b, minus those
    of its lower point if it is, from a (P + 1, 4) array whose last row is zero."""
    s0, s1, owner = _segments(model)
    body = model.point_body
    keep = body[s0] != body[s1]  # every fascicle crosses a level (ChainModel checks it)
    s0, s1, owner = s0[keep], s1[keep], owner[keep]
    slot = np.arange(1, N_LEVELS + 1)
    hi = np.where(body[s1][:, None] == slot, s1[:, None], body.size)
    lo = np.where(body[s0][:, None] == slot, s0[:, None], body.size)
    four = np.arange(4)
    return (s0, s1, owner), (hi[..., None] * 4 + four).ravel(), (lo[..., None] * 4 + four).ravel()


def _body_maps(a, c, C):
    r"""Per moving body b = 1..5, the derivatives along the mode ``q = C r`` of a point x
    fixed in b (moved by the coordinates s < 3b), for k frames with axes ``a`` and centres
    ``c`` (k, 15, 3) of the coordinates.

    First derivatives (the point derivatives of the module docstring, summed with C):
    ``D_d(x) = sum_{s<3b} C_sd a_s x (x - c_s) = alpha_bd x x - beta_bd``. Second: with
    ``cum_sd = sum_{p<=s} C_pd a_p``, ``Q_de(x) = sum_{p,s} C_pd C_se d2x_ps
    = T_de + T_ed - D_de``, ``T_de = sum_s C_se cum_sd x (a_s x (x - c_s))`` and
    ``D_de = sum_s C_sd C_se a_s x (a_s x (x - c_s))``; with
    ``u x (v x r) = v (u . r) - r (u . v)`` both are affine in x,
    ``Q_de(x) = M_bde x + v_bde``, and all the sums over s are prefix sums over the levels
    of products of per-coordinate rows: one small matrix product per frame and level.
    ``C`` (15, d), or (k, 15, d) for a basis per frame (the terms projected on it).

    Returns ``Dmap`` (k, 20, 3d): ``D_seg = f_seg Dmap`` with ``f_seg`` the segment's
    homogeneous coordinates per body (:func:`_mode_layout`), and ``coef`` (k, 20, 3 d^2):
    ``w . Q_seg = sum_i w_i (f_seg coef)_i``.
    """
    k, d = a.shape[0], C.shape[-1]
    L, t = N_LEVELS, 3 * d
    Cf = C if C.ndim == 3 else C[None]  # (k or 1, 15, d)
    Ca = Cf[:, :, :, None] * a[:, :, None, :]  # C_sd a_s (k, 15, d, 3)
    cum = np.cumsum(Ca, axis=1)
    aa = np.einsum("ksi,ksi->ks", a, a)
    ac = np.einsum("ksi,ksi->ks", a, c)
    ca = np.einsum("ksdi,ksi->ksd", cum, a)  # cum_sd . a_s
    cc = np.einsum("ksdi,ksi->ksd", cum, c)  # cum_sd . c_s
    Cc = Cf[:, :, :, None] * c[:, :, None, :]
    Cz = Cf[:, :, :, None] * (aa[..., None] * c - ac[..., None] * a)[:, :, None, :]
    Cb = np.broadcast_to(Cf, (k,) + Cf.shape[1:])
    # Every sum over s is sum_s left_s^T right_s, by blocks of these rows.
    left = np.concatenate([cum.reshape(k, 15, t), Ca.reshape(k, 15, t), ca, cc, Cb], axis=2)
    right = np.concatenate(
        [Ca.reshape(k, 15, t), Cc.reshape(k, 15, t), Cz.reshape(k, 15, t), Cb, Cb * aa[..., None]],
        axis=2,
    )
    lw, rw = left.shape[2], right.shape[2]
    P = np.matmul(np.swapaxes(left.reshape(k, L, 3, lw), 2, 3), right.reshape(k, L, 3, rw))
    for lv in range(1, L):  # body b = lv + 1 is moved by the levels 0..lv
        P[:, lv] += P[:, lv - 1]
    MT = P[:, :, :t, :t].reshape(k, L, d, 3, d, 3).transpose(0, 1, 2, 4, 5, 3)  # (d, e, i, j)
    MD = P[:, :, t : 2 * t, :t].reshape(k, L, d, 3, d, 3).transpose(0, 1, 2, 4, 3, 5)
    sT = P[:, :, 2 * t : 2 * t + d, 3 * t : 3 * t + d]  # identity parts (d, e)
    sD = P[:, :, 2 * t + 2 * d :, 3 * t + d :]
    vT = P[:, :, 2 * t : 2 * t + d, t : 2 * t].reshape(k, L, d, d, 3) - P[
        :, :, 2 * t + d : 2 * t + 2 * d, :t
    ].reshape(k, L, d, d, 3)
    vD = P[:, :, 2 * t + 2 * d :, 2 * t : 3 * t].reshape(k, L, d, d, 3)
    coef = np.empty((k, 3, L, 4, d, d))  # (w component i, body, (x_j, 1), d, e)
    coef[:, :, :, :3] = (MT + np.swapaxes(MT, 2, 3) - MD).transpose(0, 4, 1, 5, 2, 3)
    coef[:, [0, 1, 2], :, [0, 1, 2]] += (sD - sT - np.swapaxes(sT, 2, 3))[None]
    coef[:, :, :, 3] = (vT + np.swapaxes(vT, 2, 3) - vD).transpose(0, 4, 1, 2, 3)
    coef = np.ascontiguousarray(np.swapaxes(coef.reshape(k, 3, 4 * L, d * d), 1, 2))
    return _first_maps(a, c, C), coef.reshape(k, 4 * L, 3 * d * d)


def _first_maps(a, c, C):
    """``Dmap`` of :func:`_body_maps` alone (k, 20, 3d)."""
    k, d = a.shape[0], C.shape[-1]
    by_level = (k, N_LEVELS, 3, d, 3)
    Cf = C if C.ndim == 3 else C[None]
    Ca = Cf[:, :, :, None] * a[:, :, None, :]
    alpha = np.cumsum(Ca.reshape(by_level).sum(axis=2), axis=1)
    beta = np.cumsum(
        (Cf[:, :, :, None] * _cross(a, c)[:, :, None, :]).reshape(by_level).sum(axis=2), axis=1
    )
    Dmap = np.empty((k, N_LEVELS, 4, d, 3))  # (body, (x_j, 1), d, i): (alpha x x)_i
    Dmap[:, :, :3] = np.swapaxes(_skew(alpha), -1, -2).transpose(0, 1, 3, 2, 4)  # [alpha]x_ij
    Dmap[:, :, 3] = -beta
    return Dmap.reshape(k, 4 * N_LEVELS, 3 * d)


def _contracted_curvature(a, c, C, phi):
    r"""``sum_b sum_ij phi_b[i, j] coef_b[j, i]`` (k, d, d) for weights ``phi`` (k, 5, 3, 4)
    per moving body (w component i, homogeneous coordinate j) without the coefficients of
    :func:`_body_maps`: every one of their sums over s < 3b is linear in the per-coordinate
    rows, so the weights are summed over the bodies a coordinate moves first,
    ``Phi_s = sum_{b > level(s)} phi_b``, and the whole curvature is
    ``E^T C + C^T E - C^T diag(delta) C`` with
    ``E_sd = a_s . (Phi_s^x cum_sd) - tr(Phi_s^x) (cum_sd . a_s)
    + (Phi_s^1 . c_s)(cum_sd . a_s) - (Phi_s^1 . a_s)(cum_sd . c_s)`` and
    ``delta_s = a_s . Phi_s^x a_s - tr(Phi_s^x)(a_s . a_s) + Phi_s^1 . z_s``
    (``Phi^x`` its 3 x 3 part, ``Phi^1`` its last column, ``z_s`` as in :func:`_body_maps`).
    """
    suffix = np.cumsum(phi[:, ::-1], axis=1)[:, ::-1]  # sum over the bodies b >= l + 1
    Phi = suffix[:, _LEVEL_OF]  # (k, 15, 3, 4)
    Px, P1 = Phi[..., :3], Phi[..., 3]
    cum = np.cumsum(C[None, :, :, None] * a[:, :, None, :], axis=1)  # (k, 15, d, 3)
    aa = np.einsum("ksi,ksi->ks", a, a)
    ac = np.einsum("ksi,ksi->ks", a, c)
    ca = np.einsum("ksdi,ksi->ksd", cum, a)
    cc = np.einsum("ksdi,ksi->ksd", cum, c)
    tr = np.trace(Px, axis1=2, axis2=3)
    aP = np.einsum("ksi,ksij->ksj", a, Px)  # a_s^T Phi^x
    E = (
        np.einsum("ksj,ksdj->ksd", aP, cum)
        + (np.einsum("ksi,ksi->ks", P1, c) - tr)[..., None] * ca
        - np.einsum("ksi,ksi->ks", P1, a)[..., None] * cc
    )
    z = aa[..., None] * c - ac[..., None] * a
    delta = np.einsum("ksj,ksj->ks", aP, a) - tr * aa + np.einsum("ksi,ksi->ks", P1, z)
    ECt = np.einsum("ksd,se->kde", E, C)
    return ECt + np.swapaxes(ECt, 1, 2) - np.einsum("sd,ks,se->kde", C, delta, C)


def _mode_hessians(model: ChainModel, q, C, pose=None, frames=None, tension=None):
    """``C^T d2L C`` of every fascicle (n, m, d, d) and the gravity Hessian ``C^T (nabla^2 U)
    C`` (n, d, d) at postures ``q`` (n, 15) (or at the rows ``frames`` of q and pose), from
    the per-body maps of :func:`_body_maps`: per segment ``l_ps = (d_p . d_s - (w . d_p)
    (w . d_s)) / l + w . d_ps`` (module docstring) with ``d = D(x_hi) - D(x_lo)``, the stretch
    as ``Y Y^T``, ``Y = (I - w w^T) d / sqrt(l)``. With ``tension`` (n, m) [N] (rows as q)
    the first output is instead ``sum_i F_i C^T d2L_i C`` (n, d, d), summed over the
    segments before any per-fascicle matrix is formed."""
    pose = chain_pose(model, q) if pose is None else pose
    idx = np.arange(q.shape[0]) if frames is None else np.asarray(frames)
    n, d, m = idx.size, C.shape[1], model.n_muscles
    (s0, s1, owner), f_hi, f_lo = _mode_layout(model)
    first = np.searchsorted(owner, np.arange(m))  # segments are owner-sorted
    count = np.bincount(owner, minlength=m)
    n_seg = s0.size
    bodies = np.arange(1, N_LEVELS + 1)
    weight = -GRAVITY * GRAVITY_DIRECTION_S  # U = sum_b m_b weight . x_b
    out = np.empty((n, m, d, d) if tension is None else (n, d, d))
    grav = np.empty((n, d, d))
    for lo in range(0, n, _MODE_CHUNK):
        rows = idx[lo : lo + _MODE_CHUNK]
        sub = _pose_rows(pose, rows)
        a = sub.axes_S.reshape(-1, N_CHAIN_DOF, 3)
        k = a.shape[0]
        c = sub.centre_S[:, _LEVEL_OF]
        if tension is None:
            Dmap, coef = _body_maps(a, c, C)
        else:
            Dmap = _first_maps(a, c, C)
        fs, length, w = _segment_features(model, sub, (s0, s1, f_hi, f_lo))
        if tension is not None:  # sum_s F_s (stretch_s + sum_i w_si (f_s coef)_i)
            F = tension[rows][:, owner]  # (k, S)
            # d_s by columns (k, (d, i), S): the stretch sum is two weighted Gram products,
            # sum_s F_s / l_s (d_s d_s^T - (d_s w_s)(d_s w_s)^T).
            Dt = np.matmul(np.swapaxes(Dmap, 1, 2), np.swapaxes(fs, 1, 2)).reshape(k, d, 3, n_seg)
            wD = Dt[:, :, 0] * w[:, None, :, 0]
            for i in (1, 2):
                wD += Dt[:, :, i] * w[:, None, :, i]
            g = (F / length)[:, None, :]
            flat_D = Dt.reshape(k, d, 3 * n_seg)
            stretch = np.matmul((Dt * g[:, :, None]).reshape(k, d, -1), np.swapaxes(flat_D, 1, 2))
            stretch -= np.matmul(wD * g, np.swapaxes(wD, 1, 2))
            phi = np.einsum("ks,ksi,ksf->kif", F, w, fs).reshape(k, 3, N_LEVELS, 4)
            curv = _contracted_curvature(a, c, C, np.swapaxes(phi, 1, 2))
            out[lo : lo + k] = stretch + curv
        else:
            D = np.matmul(fs, Dmap).reshape(k, n_seg, d, 3)
            wDs = np.einsum("ksdi,ksi->ksd", D, w)
            Y = (D - wDs[..., None] * w[:, :, None, :]) / np.sqrt(length)[..., None, None]
            total = Y[..., :, None, 0] * Y[..., None, :, 0]
            for i in (1, 2):
                total += Y[..., :, None, i] * Y[..., None, :, i]
            # w . Q_seg = (w (x) f_seg) . coef: one product with the features (i, body, j).
            psi = (w[:, :, :, None] * fs[:, :, None, :]).reshape(k, n_seg, -1)
            coef_w = np.swapaxes(coef.reshape(k, -1, 3, d * d), 1, 2).reshape(k, -1, d * d)
            total = total.reshape(k, n_seg, d * d) + np.matmul(psi, coef_w)
            out[lo : lo + k] = _fascicle_sums(total, first, count).reshape(k, m, d, d)
        # Gravity: the same maps at the centres of mass, sum_b m_b weight . Q(x_b).
        com = body_points(model, sub, bodies, model.com_S)  # (k, 5, 3)
        fg = np.concatenate([com, np.ones((k, N_LEVELS, 1))], axis=2) * model.mass[:, None]
        phi_g = weight[None, None, :, None] * fg[:, :, None, :]  # (k, 5, 3, 4)
        grav[lo : lo + k] = _contracted_curvature(a, c, C, phi_g)
    return out, grav


def _pose_rows(pose: ChainPose, rows) -> ChainPose:
    """The pose at the frames ``rows``."""
    return ChainPose(
        R=pose.R[rows], centre_S=pose.centre_S[rows], axes_S=pose.axes_S[rows], E=pose.E[rows]
    )


def _segment_features(model: ChainModel, pose: ChainPose, layout):
    """For the segments of :func:`_mode_layout` (``layout``: start and end points and the
    gather indices ``f_hi``, ``f_lo``) at the frames of ``pose``: the homogeneous
    coordinates of their end points per body (k, S, 20), their lengths (k, S) and unit
    vectors (k, S, 3)."""
    s0, s1, f_hi, f_lo = layout
    k, n_pts = pose.R.shape[0], model.point_body.size
    X4 = np.zeros((k, n_pts + 1, 4))  # homogeneous coordinates, a zero row last
    X4[:, :n_pts, :3] = body_points(model, pose, model.point_body, model.point_S)
    X4[:, :n_pts, 3] = 1.0
    flat = X4.reshape(k, -1)
    fs = (np.take(flat, f_hi, axis=1) - np.take(flat, f_lo, axis=1)).reshape(k, s0.size, -1)
    seg = X4[:, s1, :3] - X4[:, s0, :3]
    length = np.sqrt(np.einsum("ksi,ksi->ks", seg, seg))
    return fs, length, seg / length[..., None]


def _fascicle_sums(total, first, count):
    """``np.add.reduceat(total, first, axis=1)`` (k, m, ...) for the owner-sorted segments of
    :func:`_mode_layout` (``count`` per fascicle, at least one), by gathers: one per
    segment rank rather than reduceat's loop over the fascicles. The same additions in the
    same order (the later segments first, then the first one), so the same rounding."""
    out = total[:, first]
    many = np.flatnonzero(count > 1)
    if many.size:
        rest = total[:, first[many] + 1]
        for j in range(2, int(count.max())):
            more = np.flatnonzero(count[many] > j)
            rest[:, more] += total[:, first[many[more]] + j]
        out[:, many] = rest + out[:, many]
    return out


def _skew(u):
    """``[u]x`` (..., 3, 3) with ``[u]x v = u x v``."""
    z = np.zeros(u.shape[:-1])
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    return np.stack(
        [np.stack([z, -u2, u1], -1), np.stack([u2, z, -u0], -1), np.stack([-u1, u0, z], -1)], -2
    )


def _cross(u, v):
    """``u x v`` over the last axis with broadcasting (np.cross without its axis moves)."""
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], axis=-1)


def gravity_hessian(model: ChainModel, q) -> np.ndarray:
    """Hessian (n, 15, 15) of ``U = -sum m g . x_com``. [N·m/rad^2]"""
    q = as_chain_frames(q)
    pose = chain_pose(model, q)
    bodies = np.arange(1, N_LEVELS + 1)
    com = body_points(model, pose, bodies, model.com_S)
    g = GRAVITY * GRAVITY_DIRECTION_S
    out = np.empty((q.shape[0], N_CHAIN_DOF, N_CHAIN_DOF))
    for f in range(q.shape[0]):
        _, d2 = _point_derivatives(pose, f, com[f], bodies)
        out[f] = -np.einsum("b,bpqa,a->pq", model.mass, d2, g)
    return out


@dataclass(frozen=True)
class ChainStiffness:
    """The potential-energy Hessian of the chain and its weakest mode (n frames).

    Attributes
    ----------
    hessian : (n, d, d)  in the mode's coordinates (d = 15 independent, 3 reduced). [N·m/rad]
    muscle, gravity, passive : (n, 15, 15)  the three parts in the level angles.
    min_eigenvalue : (n,)  smallest eigenvalue of ``hessian``. [N·m/rad]
    mode_shape : (n, d)  its unit eigenvector.
    level_share : (n, 5)  share of the weakest mode's squared norm at each level (the
        15-angle mode ``C v``), summing to 1.
    """

    hessian: np.ndarray
    muscle: np.ndarray
    gravity: np.ndarray
    passive: np.ndarray
    min_eigenvalue: np.ndarray
    mode_shape: np.ndarray
    level_share: np.ndarray

    def buckling_level(self, frame: int = 0) -> str:
        """The level that carries most of the weakest mode at ``frame``."""
        return LEVELS[int(np.argmax(self.level_share[frame]))]


def chain_stiffness(
    model: ChainModel, q, force, *, bergmark_q: float, C: np.ndarray | None = None
) -> ChainStiffness:
    """The energy criterion of the chain at postures ``q`` (n, 15) with tensions ``force``
    (n, m) [N] and Bergmark's ``q_B`` (module docstring). ``C`` (15, d): reduced mode."""
    q = as_chain_frames(q)
    force = np.broadcast_to(np.asarray(force, dtype=float), (q.shape[0], model.n_muscles))
    geom = chain_geometry(model, q)
    k = bergmark_q * force / geom.length
    g = geom.moment_arm
    # The tension-weighted length Hessian and the gravity Hessian from the per-body maps
    # (tension_hessian and gravity_hessian are their references in the tests).
    curv, grav = _mode_hessians(model, q, np.eye(N_CHAIN_DOF), geom.pose, tension=force)
    muscle = np.einsum("nm,nmp,nmq->npq", k, g, g) + curv
    if model.passive is None:
        passive = np.broadcast_to(np.diag(model.passive_stiffness.reshape(-1)), muscle.shape)
    else:  # the curves' tangent -dQ/dq at q (diagonal)
        passive = np.einsum("nk,kl->nkl", passive_tangent_stiffness(model, q), np.eye(N_CHAIN_DOF))
    total = muscle + grav + passive
    total = 0.5 * (total + np.swapaxes(total, 1, 2))
    Cm = np.eye(N_CHAIN_DOF) if C is None else np.asarray(C, dtype=float)
    H = np.einsum("pd,npq,qe->nde", Cm, total, Cm)
    w, V = np.linalg.eigh(H)
    v = V[:, :, 0]
    full = v @ Cm.T
    share = (full**2).reshape(-1, N_LEVELS, 3).sum(axis=2)
    share /= share.sum(axis=1, keepdims=True)
    return ChainStiffness(
        hessian=H,
        muscle=muscle,
        gravity=grav,
        passive=passive.copy(),
        min_eigenvalue=w[:, 0],
        mode_shape=v,
        level_share=share,
    )


@dataclass(frozen=True)
class ChainStiffnessTerms:
    """The potential Hessian of the chain as an affine function of the activations.

    With tensions ``F_i = a_i f_i + P_i`` (``f_i`` the active force at a = 1, ``P_i`` the
    passive force) every muscle term of :func:`chain_stiffness` is linear in ``F_i``:
    ``k_i g_i g_i^T + F_i d2L_i = F_i h_i`` with the Hessian per unit tension
    ``h_i = (q_B / L_i) g_i g_i^T + d2L_i`` (Bergmark 1989), so

    .. math:: H(a) = H_0 + \\sum_i a_i H_i, \\quad H_i = f_i C^T h_i C, \\quad
        H_0 = C^T \\left(\\sum_i P_i h_i + \nabla^2 U + \\mathrm{diag}(K)\right) C.

    Attributes
    ----------
    H0 : (n, d, d)  activation-independent part (passive tension, gravity, discs). [N·m/rad]
    H : (n, m, d, d)  Hessian per unit activation of every fascicle. [N·m/rad]
    per_tension : (n, m, d, d)  ``C^T h_i C``, the Hessian per unit tension. [m/rad^2]
    """

    H0: np.ndarray
    H: np.ndarray
    per_tension: np.ndarray

    def hessian(self, activation) -> np.ndarray:
        """``H0 + sum_i a_i H_i`` at activations (n, m)."""
        return self.H0 + np.einsum("nm,nmde->nde", np.atleast_2d(activation), self.H)


def chain_stiffness_terms(
    model: ChainModel,
    q,
    active_per_activation,
    passive_force,
    *,
    bergmark_q: float,
    C: np.ndarray | None = None,
    geometry: ChainGeometry | None = None,
    frames=None,
) -> ChainStiffnessTerms:
    """:func:`chain_stiffness` split into its parts affine in the activations
    (:class:`ChainStiffnessTerms`), at postures ``q`` (n, 15) with the active force per
    unit activation and the passive force (n, m) [N] of every fascicle (e.g. the
    ``MuscleState`` of :func:`spinestab.mechanics.chain_problem.chain_problems`, whose
    ``geometry`` at the same ``q`` may be passed to save its recomputation). ``frames``
    (indices into the n frames): the terms of those frames only, in that order.

    The length and gravity Hessians come in the mode's coordinates from the per-body maps
    of :func:`_mode_hessians` (C = I with independent levels); :func:`length_hessian` and
    :func:`gravity_hessian` are their references in the tests.
    """
    q = as_chain_frames(q)
    f = np.atleast_2d(np.asarray(active_per_activation, dtype=float))
    P = np.atleast_2d(np.asarray(passive_force, dtype=float))
    geom = chain_geometry(model, q) if geometry is None else geometry
    rows = np.arange(q.shape[0]) if frames is None else np.asarray(frames, dtype=np.int64)
    f, P = np.broadcast_to(f, (q.shape[0], model.n_muscles))[rows], P[rows]
    Cm = np.eye(N_CHAIN_DOF) if C is None else np.asarray(C, dtype=float)
    passive = _mode_passive(model, q[rows], Cm)
    h, grav = _mode_hessians(model, q, Cm, geom.pose, rows)
    g = geom.moment_arm[rows] @ Cm
    h += (bergmark_q / geom.length[rows])[..., None, None] * g[..., :, None] * g[..., None, :]
    h += np.swapaxes(h, -1, -2)
    h *= 0.5
    H0 = np.einsum("nm,nmpq->npq", P, h) + grav + passive
    H0 = 0.5 * (H0 + np.swapaxes(H0, 1, 2))
    return ChainStiffnessTerms(H0=H0, H=f[..., None, None] * h, per_tension=h)


def mode_hessian(
    model: ChainModel,
    q,
    force,
    *,
    bergmark_q: float,
    C: np.ndarray | None = None,
    geometry: ChainGeometry | None = None,
) -> np.ndarray:
    """``hessian`` of :func:`chain_stiffness` (n, d, d) alone, at postures ``q`` (n, 15)
    with tensions ``force`` (n, m) [N], in the mode's coordinates: the per-body maps of
    :func:`_mode_hessians` summed over the segments with the tensions as weights (no
    per-fascicle Hessian, no 15 x 15 one in a reduced mode). ``geometry``: the chain's at
    ``q``, if known. [N·m/rad]"""
    q = as_chain_frames(q)
    force = np.broadcast_to(np.asarray(force, dtype=float), (q.shape[0], model.n_muscles))
    geom = chain_geometry(model, q) if geometry is None else geometry
    Cm = np.eye(N_CHAIN_DOF) if C is None else np.asarray(C, dtype=float)
    curv, grav = _mode_hessians(model, q, Cm, geom.pose, tension=force)
    g = geom.moment_arm @ Cm
    k = bergmark_q * force / geom.length
    total = curv + grav + np.einsum("nm,nmd,nme->nde", k, g, g) + _mode_passive(model, q, Cm)
    return 0.5 * (total + np.swapaxes(total, 1, 2))


@dataclass(frozen=True)
class ModeFrames:
    """The posture-dependent parts of the chain's potential Hessian at k frames in the level
    angles (independent levels), kept so that the summed Hessian at any activations
    (:meth:`hessian`) and the per-fascicle terms projected on a basis per frame
    (:meth:`projected`) need neither the geometry again nor a 15 x 15 matrix per fascicle.
    Built by :func:`mode_frames`; S segments between two bodies (:func:`_mode_layout`).

    Attributes
    ----------
    frames : (k,)  indices of the frames into the postures they were built from.
    axes, centres : (k, 15, 3)  level axis and centre of every coordinate, S. [-, m]
    features : (k, S, 20)  homogeneous coordinates of each segment's end points per body.
    unit : (k, S, 3)  segment unit vectors; ``length`` (k, S) their lengths. [m]
    D : (k, 15, 3, S)  ``d(x_hi - x_lo)/dq`` of every segment; ``wD`` (k, 15, S) its
        component along the segment. [m/rad]
    fixed : (k, 15, 15)  gravity and passive joints. [N·m/rad]
    arm : (k, m, 15)  moment arms ``dL/dq``; ``stiffness`` (k, m) ``q_B / L``. [m, 1/m]
    active, passive : (k, m)  active force per unit activation and passive force. [N]
    """

    frames: np.ndarray
    axes: np.ndarray
    centres: np.ndarray
    features: np.ndarray
    unit: np.ndarray
    length: np.ndarray
    D: np.ndarray
    wD: np.ndarray
    fixed: np.ndarray
    arm: np.ndarray
    stiffness: np.ndarray
    active: np.ndarray
    passive: np.ndarray
    owner: np.ndarray
    first: np.ndarray
    count: np.ndarray

    def take(self, rows) -> ModeFrames:
        """The same for the frames ``rows`` (indices into these k)."""
        rows = np.asarray(rows, dtype=np.int64)
        per_frame = {
            f.name: getattr(self, f.name)[rows]
            for f in dataclasses.fields(self)
            if f.name not in ("owner", "first", "count")
        }
        return ModeFrames(**per_frame, owner=self.owner, first=self.first, count=self.count)

    @staticmethod
    def concatenate(parts: list[ModeFrames]) -> ModeFrames:
        """The frames of ``parts`` (of one model, at least one) in that order."""
        shared = ("owner", "first", "count")
        per_frame = {
            f.name: np.concatenate([getattr(part, f.name) for part in parts])
            for f in dataclasses.fields(ModeFrames)
            if f.name not in shared
        }
        return ModeFrames(**per_frame, **{name: getattr(parts[0], name) for name in shared})

    @functools.cached_property
    def curvature_weights(self) -> np.ndarray:
        """(k, m, 60) per fascicle the sum over its segments of ``w (x) f_seg``: with the
        body maps' coefficients the curvature ``w . Q`` (:meth:`projected`)."""
        k = self.frames.size
        psi = (self.unit[:, :, :, None] * self.features[:, :, None, :]).reshape(
            k, self.owner.size, -1
        )
        return _fascicle_sums(psi, self.first, self.count)

    def hessian(self, activation) -> np.ndarray:
        """The Hessian (k, 15, 15) at activations (k, m): :func:`mode_hessian` at the
        tensions ``a f + P``, from the kept parts. [N·m/rad]"""
        k = self.frames.size
        force = np.asarray(activation, dtype=float) * self.active + self.passive
        F = force[:, self.owner]  # (k, S)
        g = (F / self.length)[:, None, :]
        flat_D = self.D.reshape(k, N_CHAIN_DOF, -1)
        stretch = np.matmul(
            (self.D * g[:, :, None]).reshape(k, N_CHAIN_DOF, -1), np.swapaxes(flat_D, 1, 2)
        )
        stretch -= np.matmul(self.wD * g, np.swapaxes(self.wD, 1, 2))
        phi = np.matmul(np.swapaxes(F[..., None] * self.unit, 1, 2), self.features)  # (k, 3, 20)
        curv = _contracted_curvature(
            self.axes,
            self.centres,
            np.eye(N_CHAIN_DOF),
            np.swapaxes(phi.reshape(k, 3, N_LEVELS, 4), 1, 2),
        )
        ka = self.stiffness * force
        berg = np.matmul(np.swapaxes(self.arm * ka[..., None], 1, 2), self.arm)
        total = stretch + curv + berg + self.fixed
        return 0.5 * (total + np.swapaxes(total, 1, 2))

    def projected(self, U) -> tuple[np.ndarray, np.ndarray]:
        """``(U^T H0 U, U^T H_i U)`` (k, r, r), (k, m, r, r) of :func:`chain_stiffness_terms`
        for a basis ``U`` (k, 15, r) per frame, from the body maps along ``q = U r``
        (:func:`_body_maps`): the per-fascicle terms of the reduced mode U, ``r^2`` entries
        per segment instead of 225. [N·m/rad]"""
        U = np.asarray(U, dtype=float)
        k, r = U.shape[0], U.shape[2]
        n_seg = self.owner.size
        Dmap, coef = _body_maps(self.axes, self.centres, U)
        D = np.matmul(self.features, Dmap).reshape(k, n_seg, r, 3)
        wDs = np.einsum("ksdi,ksi->ksd", D, self.unit)
        Y = (D - wDs[..., None] * self.unit[:, :, None, :]) / np.sqrt(self.length)[..., None, None]
        stretch = np.matmul(Y, np.swapaxes(Y, 2, 3)).reshape(k, n_seg, r * r)
        coef_w = np.swapaxes(coef.reshape(k, -1, 3, r * r), 1, 2).reshape(k, -1, r * r)
        h = _fascicle_sums(stretch, self.first, self.count)
        h += np.matmul(self.curvature_weights, coef_w)
        h = h.reshape(k, -1, r, r)
        gU = np.matmul(self.arm, U)
        h += self.stiffness[..., None, None] * gU[..., :, None] * gU[..., None, :]
        h += np.swapaxes(h, -1, -2)
        h *= 0.5
        H0 = np.einsum("km,kmab->kab", self.passive, h) + np.swapaxes(U, 1, 2) @ self.fixed @ U
        H0 = 0.5 * (H0 + np.swapaxes(H0, 1, 2))
        return H0, self.active[..., None, None] * h


def mode_frames(
    model: ChainModel,
    q,
    active_per_activation,
    passive_force,
    *,
    bergmark_q: float,
    geometry: ChainGeometry | None = None,
    frames=None,
) -> ModeFrames:
    """:class:`ModeFrames` at postures ``q`` (n, 15), independent levels, with the forces
    (n, m) of :func:`chain_stiffness_terms` and, if known, the ``geometry`` at ``q``;
    ``frames``: of those frames only (indices into the n), in that order."""
    q = as_chain_frames(q)
    m = model.n_muscles
    geom = chain_geometry(model, q) if geometry is None else geometry
    rows = np.arange(q.shape[0]) if frames is None else np.asarray(frames, dtype=np.int64)
    n = rows.size
    pose = _pose_rows(geom.pose, rows)
    (s0, s1, owner), f_hi, f_lo = _mode_layout(model)
    first = np.searchsorted(owner, np.arange(m))
    count = np.bincount(owner, minlength=m)
    n_seg = s0.size
    bodies = np.arange(1, N_LEVELS + 1)
    weight = -GRAVITY * GRAVITY_DIRECTION_S
    eye = np.eye(N_CHAIN_DOF)
    a = pose.axes_S.reshape(-1, N_CHAIN_DOF, 3)
    c = pose.centre_S[:, _LEVEL_OF]
    Dmap = _first_maps(a, c, eye)
    fs, length, w = _segment_features(model, pose, (s0, s1, f_hi, f_lo))
    Dt = np.matmul(np.swapaxes(Dmap, 1, 2), np.swapaxes(fs, 1, 2)).reshape(n, N_CHAIN_DOF, 3, n_seg)
    wT = np.swapaxes(w, 1, 2)[:, None]  # (n, 1, 3, S)
    wD = Dt[:, :, 0] * wT[:, :, 0]
    for i in (1, 2):
        wD += Dt[:, :, i] * wT[:, :, i]
    com = body_points(model, pose, bodies, model.com_S)
    fg = np.concatenate([com, np.ones((n, N_LEVELS, 1))], axis=2) * model.mass[:, None]
    phi_g = weight[None, None, :, None] * fg[:, :, None, :]
    fixed = _contracted_curvature(a, c, eye, phi_g) + _mode_passive(model, q[rows], eye)
    f = np.broadcast_to(np.asarray(active_per_activation, dtype=float), (q.shape[0], m))[rows]
    P = np.broadcast_to(np.asarray(passive_force, dtype=float), (q.shape[0], m))[rows]
    return ModeFrames(
        frames=rows,
        axes=a,
        centres=c,
        features=fs,
        unit=w,
        length=length,
        D=Dt,
        wD=wD,
        fixed=np.broadcast_to(fixed, (n, N_CHAIN_DOF, N_CHAIN_DOF)),
        arm=_fascicle_sums(np.swapaxes(wD, 1, 2), first, count),  # dL/dq = sum_s w_s . D_s
        stiffness=bergmark_q / geom.length[rows],
        active=f,
        passive=P,
        owner=owner,
        first=first,
        count=count,
    )


def _mode_passive(model: ChainModel, q, C) -> np.ndarray:
    """``C^T diag(K) C`` of the passive joints, (d, d) or, with curves, (n, d, d) at ``q``
    (their tangent ``-dQ/dq``, diagonal)."""
    if model.passive is None:
        return (C.T * model.passive_stiffness.reshape(-1)) @ C
    return np.einsum("pd,np,pe->nde", C, passive_tangent_stiffness(model, q), C)


def chain_potential(model: ChainModel, q, q_ref, force, *, bergmark_q: float) -> np.ndarray:
    """The potential whose Hessian at ``q_ref`` :func:`chain_stiffness` gives, at ``q`` (n,).

    ``sum_i F_i dL_i + k_i dL_i^2 / 2`` with ``k_i = q_B F_i / L_i(q_ref)``, plus gravity
    and the passive joints (for the finite-difference check). [J]
    """
    L0 = chain_geometry(model, q_ref).length[0]
    force = np.asarray(force, dtype=float).reshape(-1)
    L = chain_geometry(model, q).length
    dL = L - L0
    k = bergmark_q * force / L0
    q = as_chain_frames(q)
    passive = passive_potential(model, q)
    return dL @ force + 0.5 * (dL**2) @ k + gravity_potential(model, q) + passive


def mass_matrix(model: ChainModel, q) -> np.ndarray:
    """Generalised mass matrix ``M(q)`` (n, 15, 15) with ``T = qdot^T M qdot / 2``. [kg m^2]

    ``M = sum_b m_b J_b^T J_b + G_b^T I_b G_b``: ``J_b`` the Jacobian of body b's centre of
    mass (the point derivatives of the module docstring), ``G_b`` its angular-velocity
    Jacobian (columns ``a_p`` for the coordinates below the body), ``I_b`` its inertia in S.
    """
    q = as_chain_frames(q)
    pose = chain_pose(model, q)
    bodies = np.arange(1, N_LEVELS + 1)
    com = body_points(model, pose, bodies, model.com_S)
    below = _LEVEL_OF[None, :] < bodies[:, None]  # (5, 15)
    out = np.empty((q.shape[0], N_CHAIN_DOF, N_CHAIN_DOF))
    for f in range(q.shape[0]):
        J, _ = _point_derivatives(pose, f, com[f], bodies)  # (5, 15, 3)
        a = pose.axes_S[f].reshape(N_CHAIN_DOF, 3)
        G = below[:, :, None] * a[None]  # (5, 15, 3)
        R = pose.R[f, 1:]
        I_S = np.einsum("bac,bcd,bed->bae", R, model.inertia_S, R)
        out[f] = np.einsum("b,bpa,bqa->pq", model.mass, J, J) + np.einsum(
            "bpa,bac,bqc->pq", G, I_S, G
        )
    return out


@dataclass(frozen=True)
class ChainLinearization:
    """Frozen-time linearisation of the chain at rest (n frames, d coordinates).

    ``M`` (n, d, d) mass, ``K`` (n, d, d) the potential Hessian, ``D`` (n, d, d) muscle
    damping ``sum_i dF_i/dLdot dL_i dL_i^T``; ``A`` (n, 2d, 2d) the state matrix
    ``[[0, I], [-M^-1 K, -M^-1 D]]``; ``eigenvalues`` (n, 2d) sorted by decreasing real
    part; ``max_real`` (n,). [1/s]
    """

    M: np.ndarray
    K: np.ndarray
    D: np.ndarray
    A: np.ndarray
    eigenvalues: np.ndarray
    max_real: np.ndarray


def chain_matrices(
    model: ChainModel,
    q,
    force,
    damping,
    *,
    bergmark_q: float,
    C: np.ndarray | None = None,
    stiffness: np.ndarray | None = None,
    geometry: ChainGeometry | None = None,
    mass: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mass, damping and stiffness matrices ``M``, ``D``, ``K`` (n, d, d) of
    :func:`chain_linearization` in the coordinates of ``C`` (15, d), without its state
    matrix and eigenvalues (for callers that build their own, e.g. the delayed loops).
    ``stiffness``: K when the caller has it (``chain_stiffness(model, q, force,
    bergmark_q=..., C=C).hessian``), not computed again; ``geometry``: the chain's at
    ``q``, if known (then K comes from :func:`mode_hessian`, the same matrix by the
    per-body maps); ``mass``: M, if known (``C^T mass_matrix C``)."""
    q = as_chain_frames(q)
    Cm = np.eye(N_CHAIN_DOF) if C is None else np.asarray(C, dtype=float)
    if stiffness is None and geometry is not None:
        K = mode_hessian(model, q, force, bergmark_q=bergmark_q, C=Cm, geometry=geometry)
    elif stiffness is None:
        K = chain_stiffness(model, q, force, bergmark_q=bergmark_q, C=Cm).hessian
    else:
        K = np.asarray(stiffness, dtype=float)
        if K.shape != (q.shape[0], Cm.shape[1], Cm.shape[1]):
            raise ValueError(
                f"stiffness must have shape {(q.shape[0], Cm.shape[1], Cm.shape[1])}, got {K.shape}"
            )
    g = (chain_geometry(model, q) if geometry is None else geometry).moment_arm
    D_full = np.einsum("nm,nmp,nmq->npq", np.atleast_2d(damping), g, g)
    M = np.einsum("pd,npq,qe->nde", Cm, mass_matrix(model, q), Cm) if mass is None else mass
    D = np.einsum("pd,npq,qe->nde", Cm, D_full, Cm)
    return M, D, K


def chain_state_matrix(M, D, K) -> np.ndarray:
    """The state matrix ``[[0, I], [-M^-1 K, -M^-1 D]]`` (n, 2d, 2d) of ``M x'' + D x' + K x
    = 0`` for M, D, K (n, d, d)."""
    n, d = K.shape[0], K.shape[1]
    A = np.zeros((n, 2 * d, 2 * d))
    A[:, :d, d:] = np.eye(d)
    A[:, d:, :d] = -np.linalg.solve(M, K)
    A[:, d:, d:] = -np.linalg.solve(M, D)
    return A


def chain_linearization(
    model: ChainModel,
    q,
    force,
    damping,
    *,
    bergmark_q: float,
    C: np.ndarray | None = None,
) -> ChainLinearization:
    """The state matrix of the chain at rest at postures ``q`` (n, 15).

    ``force`` (n, m) tensions [N], ``damping`` (n, m) ``dF/dLdot`` [N s/m] (e.g.
    :meth:`spinestab.mechanics.muscle.MuscleState.dforce_dvelocity`). At a static
    equilibrium with the activations frozen, ``M qddot + D qdot + K q = 0`` is the
    linearisation of Lagrange's equations (the velocity-quadratic terms vanish at rest).
    """
    q = as_chain_frames(q)
    M, D, K = chain_matrices(model, q, force, damping, bergmark_q=bergmark_q, C=C)
    A = chain_state_matrix(M, D, K)
    raw = np.linalg.eigvals(A)
    w = np.take_along_axis(raw, np.argsort(-raw.real, axis=1), axis=1)
    return ChainLinearization(M=M, K=K, D=D, A=A, eigenvalues=w, max_real=w[:, 0].real)


def critical_load(model: ChainModel, point_S, body: int = N_LEVELS) -> float:
    """Vertical load [N] at which the passive chain (no muscles, no body weight) buckles.

    A downward load P at ``point_S`` (reference pose, fixed in ``body``) adds ``P G`` to the
    Hessian, ``G`` the Hessian of the point's height times -1 per newton; the critical
    load is the smallest P with ``K + P G`` singular, the generalised eigenvalue problem
    ``K v = P (-G) v`` (Euler buckling of the chain). ``inf`` if no mode softens.
    """
    unit = model.replace(
        mass=np.eye(N_LEVELS)[body - 1] / GRAVITY,
        com_S=np.where(
            (np.arange(N_LEVELS) == body - 1)[:, None], np.asarray(point_S), model.com_S
        ),
    )
    G = gravity_hessian(unit, np.zeros(N_CHAIN_DOF))[0]
    # K is diagonal and positive: the symmetric form K^-1/2 (-G) K^-1/2.
    s = 1.0 / np.sqrt(model.passive_stiffness.reshape(-1))
    w = np.linalg.eigvalsh(-G * s[:, None] * s[None, :])
    return float(1.0 / w[-1]) if w[-1] > 0.0 else float("inf")
