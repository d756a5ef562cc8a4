"""Compiled (numba) per-frame geometry, muscle state, inverse dynamics and equations of the
chain's static optimisation, the twin of the numpy reference in
:mod:`spinestab.mechanics.chain_kinematics`
(:func:`~spinestab.mechanics.chain_kinematics.chain_geometry`),
:mod:`spinestab.mechanics.muscle` (:func:`~spinestab.mechanics.muscle.muscle_state`) and
:mod:`spinestab.mechanics.chain_dynamics`
(:func:`~spinestab.mechanics.chain_dynamics.level_dynamics`, :func:`level_dynamics_frames`).

Per frame, from the pose (numpy, :func:`~spinestab.mechanics.chain_kinematics.chain_pose`)
and the model's path layout: the path points ``x = c_{b-1} + R_b (x° - c°_{b-1})``; every
segment's length and unit vector ``w`` (lower to higher body) and its moment
``x_hi x w``; for every level ``j`` and fascicle crossing it, ``v = (x_hi - c_j) x w`` of
the crossing segment(s), which gives the level moment arm ``-R_{j+1}^T v``, the
lengthening ``dL/dq_jk = a_jk . v`` and so the velocity ``sum_jk dL/dq_jk qd_jk``; then
the Thelen (2003) curves of :mod:`spinestab.mechanics.muscle` (the same formulas, with
their derivatives) and the equations ``A_level = r f`` and ``sum_i P_i r_i``. Nothing of
size (frames, fascicles, 15) is written but ``A_level``. :func:`level_sums` gives the
tension-weighted sums of a solution, ``sum_i F_i r_ij`` and ``sum_i F_i (-R_{j+1}^T w)``,
from the segments' sums ``sum F x_hi x w`` and ``sum F w`` per level (Featherstone 2008,
*Rigid Body Dynamics Algorithms*, §2: a force's moment about another point).

The formulas are those of the reference, evaluated in another order: results agree to
rounding (``tests/test_chain_problem_kernels.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from spinestab.kernel_cache import enable_disk_cache

N_LEVELS = 5


@njit(error_model="numpy", inline="always")
def _segments(R, centre, local, bounds, seg_lo, seg_hi, x, w, mom, seg_len):
    """Points ``x`` (P, 3) of one frame (body b's points are ``bounds[b]:bounds[b + 1]``), and
    per segment its length, unit vector ``w`` and moment ``x_hi x w`` about the origin."""
    for p in range(bounds[0], bounds[1]):  # body 0 is fixed: x = x°
        for a in range(3):
            x[p, a] = local[a, p]
    for bb in range(1, N_LEVELS + 1):
        c0, c1, c2 = centre[bb - 1, 0], centre[bb - 1, 1], centre[bb - 1, 2]
        for p in range(bounds[bb], bounds[bb + 1]):
            l0, l1, l2 = local[0, p], local[1, p], local[2, p]
            x[p, 0] = R[bb, 0, 0] * l0 + R[bb, 0, 1] * l1 + R[bb, 0, 2] * l2 + c0
            x[p, 1] = R[bb, 1, 0] * l0 + R[bb, 1, 1] * l1 + R[bb, 1, 2] * l2 + c1
            x[p, 2] = R[bb, 2, 0] * l0 + R[bb, 2, 1] * l1 + R[bb, 2, 2] * l2 + c2
    for s in range(seg_lo.shape[0]):
        lo, hi = seg_lo[s], seg_hi[s]
        h0, h1, h2 = x[hi, 0], x[hi, 1], x[hi, 2]
        d0, d1, d2 = h0 - x[lo, 0], h1 - x[lo, 1], h2 - x[lo, 2]
        ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        inv = 1.0 / ln  # one division, not three (within an ulp of d / ln)
        w0, w1, w2 = d0 * inv, d1 * inv, d2 * inv
        seg_len[s] = ln
        w[s, 0], w[s, 1], w[s, 2] = w0, w1, w2
        mom[s, 0] = h1 * w2 - h2 * w1
        mom[s, 1] = h2 * w0 - h0 * w2
        mom[s, 2] = h0 * w1 - h1 * w0


@njit(error_model="numpy", fastmath={"reassoc", "contract"})
def _scaled_rows(r, active, passive, A, pm):
    """``A[row] = r[row] * active`` (15, m) and ``pm[row] = sum_i passive_i r[row, i]``."""
    for row in range(r.shape[0]):
        s = 0.0
        for i in range(r.shape[1]):
            A[row, i] = r[row, i] * active[i]
            s += passive[i] * r[row, i]
        pm[row] = s


@njit(error_model="numpy")
def frames_equations(
    R,
    centre,
    axes,
    qd,
    local,
    bounds,
    seg_lo,
    seg_hi,
    first,
    level_ptr,
    level_seg,
    level_owner,
    muscle,
    curve,
):
    """Everything :func:`spinestab.mechanics.chain_problem.chain_problems` needs per frame.

    ``R`` (n, 6, 3, 3), ``centre`` (n, 5, 3), ``axes`` (n, 5, 3, 3) the pose; ``qd`` (n, 15);
    the layout (:func:`spinestab.mechanics.chain_kinematics.path_tables`); ``muscle``
    (3, m): f_max, optimal length, passive slack length; ``curve`` (6,): the Thelen
    constants gamma, k_PE, eps0, v_max, A_f, F_len.

    Returns length, velocity, the five muscle-state arrays (5, n, m) of
    :class:`~spinestab.mechanics.muscle.MuscleState`, ``A_level`` (n, 15, m) and the passive
    moment ``sum_i P_i r_i`` (n, 15).
    """
    n = R.shape[0]
    m = first.shape[0] - 1
    n_seg = seg_lo.shape[0]
    n_cross = level_seg.shape[0]
    length = np.empty((n, m))
    velocity = np.empty((n, m))
    state = np.empty((5, n, m))
    A_level = np.empty((n, 3 * N_LEVELS, m))
    passive_moment = np.empty((n, 3 * N_LEVELS))
    x = np.empty((local.shape[1], 3))
    w = np.empty((n_seg, 3))
    mom = np.empty((n_seg, 3))
    seg_len = np.empty(n_seg)
    # Level moment arms of one frame, level-major rows (15, m); zero where no crossing
    # (those entries are never written).
    r_fr = np.zeros((3 * N_LEVELS, m))
    # A crossing entry closes its (level, fascicle) pair when the next entry is another's
    # (a path's segments are consecutive, so the entries of one pair are adjacent).
    closes = np.empty(n_cross, dtype=np.bool_)
    for j in range(N_LEVELS):
        for e in range(level_ptr[j], level_ptr[j + 1]):
            closes[e] = e + 1 == level_ptr[j + 1] or level_owner[e + 1] != level_owner[e]
    gamma, k_pe, eps0, v_max, af, flen = curve[0], curve[1], curve[2], curve[3], curve[4], curve[5]
    c_len = (2.0 + 2.0 / af) / (flen - 1.0)
    p_scale = k_pe / eps0
    p_denom = math.expm1(k_pe)
    for f in range(n):
        Rf, cf = R[f], centre[f]
        _segments(Rf, cf, local, bounds, seg_lo, seg_hi, x, w, mom, seg_len)
        vel_f = velocity[f]
        for i in range(m):
            ln = 0.0
            for s in range(first[i], first[i + 1]):
                ln += seg_len[s]
            length[f, i] = ln
            vel_f[i] = 0.0
        for j in range(N_LEVELS):
            c0, c1, c2 = cf[j, 0], cf[j, 1], cf[j, 2]
            # u_j = sum_k qd_jk a_jk: the velocity is sum_j v_ij . u_j
            q0, q1, q2 = qd[f, 3 * j], qd[f, 3 * j + 1], qd[f, 3 * j + 2]
            ax = axes[f, j]
            u0 = q0 * ax[0, 0] + q1 * ax[1, 0] + q2 * ax[2, 0]
            u1 = q0 * ax[0, 1] + q1 * ax[1, 1] + q2 * ax[2, 1]
            u2 = q0 * ax[0, 2] + q1 * ax[1, 2] + q2 * ax[2, 2]
            Ru = Rf[j + 1]
            v0 = v1 = v2 = 0.0
            for e in range(level_ptr[j], level_ptr[j + 1]):
                s = level_seg[e]
                w0, w1, w2 = w[s, 0], w[s, 1], w[s, 2]
                # v = (x_hi - c_j) x w = x_hi x w - c_j x w, summed over the pair's segments
                v0 += mom[s, 0] - (c1 * w2 - c2 * w1)
                v1 += mom[s, 1] - (c2 * w0 - c0 * w2)
                v2 += mom[s, 2] - (c0 * w1 - c1 * w0)
                if closes[e]:
                    i = level_owner[e]
                    for a in range(3):
                        r_fr[3 * j + a, i] = -(v0 * Ru[0, a] + v1 * Ru[1, a] + v2 * Ru[2, a])
                    vel_f[i] += v0 * u0 + v1 * u1 + v2 * u2
                    v0 = v1 = v2 = 0.0
        active_f, passive_f = state[0, f], state[1, f]
        for i in range(m):
            # Thelen (2003) curves, as spinestab.mechanics.muscle.muscle_state.
            ln, vel = length[f, i], vel_f[i]
            f_max, l_opt, slack = muscle[0, i], muscle[1, i], muscle[2, i]
            xl = ln / l_opt - 1.0
            fl = math.exp(-xl * xl / gamma)
            dfl = -2.0 * xl / gamma * fl
            strain = (ln - slack) / l_opt
            if strain > 0.0:
                e_p = math.exp(p_scale * strain)
                fp, dfp = (e_p - 1.0) / p_denom, p_scale * e_p / p_denom
            else:
                fp, dfp = 0.0, 0.0
            vscale = v_max * l_opt
            vn = vel / vscale
            if vn > 0.0:
                den = 1.0 + c_len * vn
                fv = (1.0 + c_len * flen * vn) / den
                dfv = c_len * (flen - 1.0) / (den * den)
            else:
                vs = max(vn, -1.0)
                den = 1.0 - vs / af
                fv = (1.0 + vs) / den
                dfv = (1.0 + 1.0 / af) / (den * den) if vn > -1.0 else 0.0
            active_f[i] = f_max * fl * fv
            passive_f[i] = f_max * fp
            state[2, f, i] = f_max * fv * dfl / l_opt
            state[3, f, i] = f_max * dfp / l_opt
            state[4, f, i] = f_max * fl * dfv / vscale
        _scaled_rows(r_fr, active_f, passive_f, A_level[f], passive_moment[f])
    return length, velocity, state, A_level, passive_moment


@njit(error_model="numpy")
def level_sums(R, centre, local, bounds, seg_lo, seg_hi, level_ptr, level_seg, level_owner, force):
    """``sum_i F_i r_ij`` and ``sum_i F_i p_ij`` (n, 5, 3), disc frames: the moment and the
    force of the tensions ``force`` (n, m) on the bodies above every level."""
    n = force.shape[0]
    n_seg = seg_lo.shape[0]
    moment = np.empty((n, N_LEVELS, 3))
    pull = np.empty((n, N_LEVELS, 3))
    x = np.empty((local.shape[1], 3))
    w = np.empty((n_seg, 3))
    mom = np.empty((n_seg, 3))
    seg_len = np.empty(n_seg)
    for f in range(n):
        Rf, cf = R[f], centre[f]
        _segments(Rf, cf, local, bounds, seg_lo, seg_hi, x, w, mom, seg_len)
        for j in range(N_LEVELS):
            sm0 = sm1 = sm2 = sw0 = sw1 = sw2 = 0.0
            for e in range(level_ptr[j], level_ptr[j + 1]):
                s, F = level_seg[e], force[f, level_owner[e]]
                sm0 += F * mom[s, 0]
                sm1 += F * mom[s, 1]
                sm2 += F * mom[s, 2]
                sw0 += F * w[s, 0]
                sw1 += F * w[s, 1]
                sw2 += F * w[s, 2]
            c0, c1, c2 = cf[j, 0], cf[j, 1], cf[j, 2]
            v0 = sm0 - (c1 * sw2 - c2 * sw1)
            v1 = sm1 - (c2 * sw0 - c0 * sw2)
            v2 = sm2 - (c0 * sw1 - c1 * sw0)
            for a in range(3):
                Ra0, Ra1, Ra2 = Rf[j + 1, 0, a], Rf[j + 1, 1, a], Rf[j + 1, 2, a]
                moment[f, j, a] = -(v0 * Ra0 + v1 * Ra1 + v2 * Ra2)
                pull[f, j, a] = -(sw0 * Ra0 + sw1 * Ra1 + sw2 * Ra2)
    return moment, pull


@njit(error_model="numpy", inline="always")
def _cross_into(a0, a1, a2, b0, b1, b2, out):
    out[0] = a1 * b2 - a2 * b1
    out[1] = a2 * b0 - a0 * b2
    out[2] = a0 * b1 - a1 * b0


@njit(error_model="numpy")
def pose_and_motion(q, qd, qdd, c0, com_rel):
    """:func:`spinestab.mechanics.chain_kinematics.chain_pose` and
    :func:`~spinestab.mechanics.chain_kinematics.chain_motion_state` (its formulas: the
    closed-form Z-X-Y rotation, spatial axes, E and dE/dt of
    :mod:`spinestab.mechanics.kinematics`; the outward recursion of Featherstone 2008,
    ch. 3) for ``q``, ``qd``, ``qdd`` (n, 15), the reference level centres ``c0`` (5, 3)
    and the bodies' centres of mass relative to their origins ``com_rel`` (5, 3).

    Returns R (n, 6, 3, 3), centres (n, 5, 3), axes and E (n, 5, 3, 3), and omega, alpha,
    centre of mass, its acceleration (n, 5, 3)."""
    n = q.shape[0]
    R = np.empty((n, N_LEVELS + 1, 3, 3))
    centre = np.empty((n, N_LEVELS, 3))
    axes = np.empty((n, N_LEVELS, 3, 3))
    E = np.zeros((n, N_LEVELS, 3, 3))
    motion = np.empty((4, n, N_LEVELS, 3))
    Rl = np.empty((3, 3))
    Ed = np.zeros((3, 3))
    cr = np.empty(3)
    cr2 = np.empty(3)
    rel = np.empty(3)
    acc = np.empty(3)
    w = np.zeros(3)
    al = np.zeros(3)
    oa = np.zeros(3)
    for f in range(n):
        for a in range(3):
            for b in range(3):
                R[f, 0, a, b] = 1.0 if a == b else 0.0
            w[a] = 0.0
            al[a] = 0.0
            oa[a] = 0.0
        for j in range(N_LEVELS):
            Rj = R[f, j]
            if j == 0:
                for a in range(3):
                    centre[f, 0, a] = c0[0, a]
            else:
                d0, d1, d2 = (
                    c0[j, 0] - c0[j - 1, 0],
                    c0[j, 1] - c0[j - 1, 1],
                    c0[j, 2] - c0[j - 1, 2],
                )
                for a in range(3):
                    centre[f, j, a] = centre[f, j - 1, a] + (
                        Rj[a, 0] * d0 + Rj[a, 1] * d1 + Rj[a, 2] * d2
                    )
            q0, q1, q2 = q[f, 3 * j], q[f, 3 * j + 1], q[f, 3 * j + 2]
            co0, si0 = math.cos(q0), math.sin(q0)
            co1, si1 = math.cos(q1), math.sin(q1)
            co2, si2 = math.cos(q2), math.sin(q2)
            s0s1, c0s1 = si0 * si1, co0 * si1
            Rl[0, 0] = co0 * co2 - s0s1 * si2
            Rl[0, 1] = -si0 * co1
            Rl[0, 2] = co0 * si2 + s0s1 * co2
            Rl[1, 0] = si0 * co2 + c0s1 * si2
            Rl[1, 1] = co0 * co1
            Rl[1, 2] = si0 * si2 - c0s1 * co2
            Rl[2, 0] = -co1 * si2
            Rl[2, 1] = si1
            Rl[2, 2] = co1 * co2
            # Spatial axes (rows): e_z, Rz e_x, Rz Rx e_y, in the frame of body j; then S.
            for a in range(3):
                axes[f, j, 0, a] = Rj[a, 2]
                axes[f, j, 1, a] = Rj[a, 0] * co0 + Rj[a, 1] * si0
                axes[f, j, 2, a] = Rj[a, 0] * (-si0 * co1) + Rj[a, 1] * (co0 * co1) + Rj[a, 2] * si1
            for a in range(3):
                for b in range(3):
                    R[f, j + 1, a, b] = (
                        Rj[a, 0] * Rl[0, b] + Rj[a, 1] * Rl[1, b] + Rj[a, 2] * Rl[2, b]
                    )
            Ej = E[f, j]
            Ej[0, 0], Ej[1, 0], Ej[2, 0] = -si2 * co1, si1, co1 * co2
            Ej[0, 1], Ej[2, 1] = co2, si2
            Ej[1, 2] = 1.0
            v0, v1, v2 = qd[f, 3 * j], qd[f, 3 * j + 1], qd[f, 3 * j + 2]
            Ed[0, 0] = si2 * si1 * v1 - co2 * co1 * v2
            Ed[1, 0] = co1 * v1
            Ed[2, 0] = -si1 * co2 * v1 - co1 * si2 * v2
            Ed[0, 1] = -si2 * v2
            Ed[2, 1] = co2 * v2
            # Outward recursion (chain_motion_state).
            if j > 0:
                r0 = centre[f, j, 0] - centre[f, j - 1, 0]
                r1 = centre[f, j, 1] - centre[f, j - 1, 1]
                r2 = centre[f, j, 2] - centre[f, j - 1, 2]
                _cross_into(w[0], w[1], w[2], r0, r1, r2, cr)
                _cross_into(w[0], w[1], w[2], cr[0], cr[1], cr[2], cr2)
                _cross_into(al[0], al[1], al[2], r0, r1, r2, cr)
                for a in range(3):
                    oa[a] = oa[a] + cr[a] + cr2[a]
            Ru = R[f, j + 1]
            a0, a1, a2 = qdd[f, 3 * j], qdd[f, 3 * j + 1], qdd[f, 3 * j + 2]
            for a in range(3):
                rel[a] = Ej[a, 0] * v0 + Ej[a, 1] * v1 + Ej[a, 2] * v2
                acc[a] = (Ed[a, 0] * v0 + Ed[a, 1] * v1 + Ed[a, 2] * v2) + (
                    Ej[a, 0] * a0 + Ej[a, 1] * a1 + Ej[a, 2] * a2
                )
            e0 = Ru[0, 0] * rel[0] + Ru[0, 1] * rel[1] + Ru[0, 2] * rel[2]
            e1 = Ru[1, 0] * rel[0] + Ru[1, 1] * rel[1] + Ru[1, 2] * rel[2]
            e2 = Ru[2, 0] * rel[0] + Ru[2, 1] * rel[1] + Ru[2, 2] * rel[2]
            w[0], w[1], w[2] = w[0] + e0, w[1] + e1, w[2] + e2
            _cross_into(w[0], w[1], w[2], e0, e1, e2, cr)
            for a in range(3):
                al[a] = al[a] + cr[a] + (Ru[a, 0] * acc[0] + Ru[a, 1] * acc[1] + Ru[a, 2] * acc[2])
            m0, m1, m2 = com_rel[j, 0], com_rel[j, 1], com_rel[j, 2]
            rc0 = Ru[0, 0] * m0 + Ru[0, 1] * m1 + Ru[0, 2] * m2
            rc1 = Ru[1, 0] * m0 + Ru[1, 1] * m1 + Ru[1, 2] * m2
            rc2 = Ru[2, 0] * m0 + Ru[2, 1] * m1 + Ru[2, 2] * m2
            _cross_into(w[0], w[1], w[2], rc0, rc1, rc2, cr)
            _cross_into(w[0], w[1], w[2], cr[0], cr[1], cr[2], cr2)
            _cross_into(al[0], al[1], al[2], rc0, rc1, rc2, cr)
            motion[2, f, j, 0] = centre[f, j, 0] + rc0
            motion[2, f, j, 1] = centre[f, j, 1] + rc1
            motion[2, f, j, 2] = centre[f, j, 2] + rc2
            for a in range(3):
                motion[0, f, j, a] = w[a]
                motion[1, f, j, a] = al[a]
                motion[3, f, j, a] = oa[a] + cr[a] + cr2[a]
    return R, centre, axes, E, motion


@njit(error_model="numpy")
def _transposed_solve(M, r, out):
    """``out = M^-T r`` for one 3 x 3 ``M`` by the cofactors (``M`` is a level's ``E``, far
    from singular: it is singular only at 90 degrees of lateral bending)."""
    # x = C r / det with C the cofactor matrix of M ((M^-1)^T = C / det).
    c00 = M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]
    c01 = M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2]
    c02 = M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]
    c10 = M[0, 2] * M[2, 1] - M[0, 1] * M[2, 2]
    c11 = M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]
    c12 = M[0, 1] * M[2, 0] - M[0, 0] * M[2, 1]
    c20 = M[0, 1] * M[1, 2] - M[0, 2] * M[1, 1]
    c21 = M[0, 2] * M[1, 0] - M[0, 0] * M[1, 2]
    c22 = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    det = M[0, 0] * c00 + M[0, 1] * c01 + M[0, 2] * c02
    out[0] = (c00 * r[0] + c01 * r[1] + c02 * r[2]) / det
    out[1] = (c10 * r[0] + c11 * r[1] + c12 * r[2]) / det
    out[2] = (c20 * r[0] + c21 * r[1] + c22 * r[2]) / det


@njit(error_model="numpy")
def level_dynamics_frames(R, centre, E, omega, alpha, com, com_acc, Q, ext_S, mass, inertia, g_S):
    """The moments and forces of :func:`spinestab.mechanics.chain_dynamics.level_dynamics`
    from the pose (``R`` (n, 6, 3, 3), ``centre`` (n, 5, 3), ``E`` (n, 5, 3, 3)), the motion
    state (n, 5, 3) of :func:`spinestab.mechanics.chain_kinematics.chain_motion_state`, the
    passive generalised force ``Q`` (n, 15), the external moment ``ext_S`` (n, 3), the
    bodies' masses (5,) and inertias about their centres of mass at the reference pose
    (5, 3, 3), and gravity ``g_S`` (3,).

    For every level j, over the bodies b above it, in S: inertial
    ``sum (x_b x m_b x_b'' + I_b alpha_b + omega_b x I_b omega_b) - c_j x sum m_b x_b''``
    with ``I_b = R_b I°_b R_b^T``, gravity ``sum x_b x m_b g - c_j x sum m_b g``; in the disc
    frame (``R_{j+1}^T``); the passive moment ``E_j^-T Q_j``; the external moment.

    Returns inertial, gravity, passive, external, required muscle moment (n, 5, 3, disc
    frames) and ``sum m x''``, ``sum m g`` of the bodies above each level (n, 5, 3, S).
    """
    n = R.shape[0]
    out = np.empty((7, n, N_LEVELS, 3))
    IS = np.empty((3, 3))
    Iw = np.empty(3)
    tmp = np.empty(3)
    sol = np.empty(3)
    for f in range(n):
        # Suffix sums over the bodies above each level, from the top body down.
        fi0 = fi1 = fi2 = li0 = li1 = li2 = 0.0  # sum x x m x'' + spin; sum m x''
        fg0 = fg1 = fg2 = 0.0  # sum x x m g (the sum of m g is the weights' running total)
        wt = 0.0
        for b in range(N_LEVELS - 1, -1, -1):
            Rb = R[f, b + 1]
            for p in range(3):  # I_S = R I R^T
                for q in range(3):
                    s = 0.0
                    for c in range(3):
                        for d in range(3):
                            s += Rb[p, c] * inertia[b, c, d] * Rb[q, d]
                    IS[p, q] = s
            w0, w1, w2 = omega[f, b, 0], omega[f, b, 1], omega[f, b, 2]
            for p in range(3):
                Iw[p] = IS[p, 0] * w0 + IS[p, 1] * w1 + IS[p, 2] * w2
            sp0 = IS[0, 0] * alpha[f, b, 0] + IS[0, 1] * alpha[f, b, 1] + IS[0, 2] * alpha[f, b, 2]
            sp1 = IS[1, 0] * alpha[f, b, 0] + IS[1, 1] * alpha[f, b, 1] + IS[1, 2] * alpha[f, b, 2]
            sp2 = IS[2, 0] * alpha[f, b, 0] + IS[2, 1] * alpha[f, b, 1] + IS[2, 2] * alpha[f, b, 2]
            sp0 += w1 * Iw[2] - w2 * Iw[1]
            sp1 += w2 * Iw[0] - w0 * Iw[2]
            sp2 += w0 * Iw[1] - w1 * Iw[0]
            m = mass[b]
            l0, l1, l2 = m * com_acc[f, b, 0], m * com_acc[f, b, 1], m * com_acc[f, b, 2]
            g0, g1, g2 = m * g_S[0], m * g_S[1], m * g_S[2]
            x0, x1, x2 = com[f, b, 0], com[f, b, 1], com[f, b, 2]
            fi0 += (x1 * l2 - x2 * l1) + sp0
            fi1 += (x2 * l0 - x0 * l2) + sp1
            fi2 += (x0 * l1 - x1 * l0) + sp2
            li0 += l0
            li1 += l1
            li2 += l2
            fg0 += x1 * g2 - x2 * g1
            fg1 += x2 * g0 - x0 * g2
            fg2 += x0 * g1 - x1 * g0
            wt += m
            j = b  # level j: the bodies j + 1 ... 5, whose sums are complete here
            c0, c1, c2 = centre[f, j, 0], centre[f, j, 1], centre[f, j, 2]
            W0, W1, W2 = wt * g_S[0], wt * g_S[1], wt * g_S[2]
            in0 = fi0 - (c1 * li2 - c2 * li1)
            in1 = fi1 - (c2 * li0 - c0 * li2)
            in2 = fi2 - (c0 * li1 - c1 * li0)
            gr0 = fg0 - (c1 * W2 - c2 * W1)
            gr1 = fg1 - (c2 * W0 - c0 * W2)
            gr2 = fg2 - (c0 * W1 - c1 * W0)
            Ru = R[f, j + 1]
            for p in range(3):
                tmp[p] = Q[f, 3 * j + p]
            _transposed_solve(E[f, j], tmp, sol)
            e0, e1, e2 = ext_S[f, 0], ext_S[f, 1], ext_S[f, 2]
            for a in range(3):
                inertial = in0 * Ru[0, a] + in1 * Ru[1, a] + in2 * Ru[2, a]
                gravity = gr0 * Ru[0, a] + gr1 * Ru[1, a] + gr2 * Ru[2, a]
                external = e0 * Ru[0, a] + e1 * Ru[1, a] + e2 * Ru[2, a]
                out[0, f, j, a] = inertial
                out[1, f, j, a] = gravity
                out[2, f, j, a] = sol[a]
                out[3, f, j, a] = external
                out[4, f, j, a] = inertial - gravity - sol[a] - external
            out[5, f, j, 0], out[5, f, j, 1], out[5, f, j, 2] = li0, li1, li2
            out[6, f, j, 0], out[6, f, j, 1], out[6, f, j, 2] = W0, W1, W2
    return out


KERNELS = (
    _segments,
    _scaled_rows,
    frames_equations,
    level_sums,
    _transposed_solve,
    level_dynamics_frames,
    _cross_into,
    pose_and_motion,
)


#: Why the kernels are not cached on disk, or None when they are.
CACHE_PROBLEM = enable_disk_cache(KERNELS)
