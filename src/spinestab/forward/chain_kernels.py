"""Compiled forward run of the lumbar chain (numba), the twin of the numpy reference in
:mod:`spinestab.forward.chain_simulate`.

:func:`run_chain` integrates one run with the reference's RK4 loop, delayed spindle reflex,
feed-forward schedules and perturbation, on plain arrays that
:mod:`spinestab.forward.chain_simulate` prepares (the chain's geometry tables, the
feed-forward samples and where the fine grid reads them, the desired lengths, the delay
taps). What differs is the evaluation of the
equations of motion at a stage:

* Geometry as :func:`spinestab.mechanics.chain_kinematics.chain_geometry`: body rotations
  ``R_{j+1} = R_j R(q_j)`` (the angles' sines and cosines vectorised, :func:`_sincos`,
  within 1 ulp of libm), the spatial Cardan axes ``a_jk = R_j s_k(q_j)``, and per path
  segment its two end points, length and unit vector ``w``. The moment arms
  ``dL/dq_jk = a_jk . sum (x_hi - c_j) x w`` (segments spanning level j) are not tabulated:
  the lengthening velocity of a segment between bodies ``b_lo < b_hi`` is
  ``w . ((omega_hi - omega_lo) x x_hi - (V_hi - V_lo))`` with the body angular velocities
  ``omega`` and ``V_b = sum_{j<b} w_j x c_j`` (``w_j`` the level's relative angular
  velocity), and the tensions' generalised forces are
  ``Q_jk = -a_jk . (sum F x_hi x w - c_j x sum F w)`` over the segments spanning level j
  (the same sums, rearranged; a segment gets moment arms only from the levels it spans).
* Forces: the Thelen (2003) curves of :mod:`spinestab.mechanics.muscle` (the same formulas,
  with reciprocals for the constant divisors, the vectorised power of
  :mod:`spinestab.forward.kernels` and its exp's range reduction with a shorter chain of
  dependent operations, in fused multiply-adds, for the two exponentials per fascicle,
  within 1 ulp).
* Dynamics: the generalised bias forces (velocity products, gravity, discs, external
  moments) by the recursive Newton-Euler algorithm (Featherstone 2008, *Rigid Body
  Dynamics Algorithms*, §5.3) on the Cardan axes: outwards, the bodies' angular
  accelerations ``alpha_b = alpha_{b-1} + sum_p adot_p qd_p`` (``adot_jk = omega_j x a_jk +
  R_j ds_k/dt``) and the accelerations of the level centres and centres of mass of a rigid
  body, ``x'' = c'' + alpha x (x - c) + omega x (omega x (x - c))``; inwards, the moment about
  each level's centre of the bodies above it, ``N_j``, projected on the level's axes,
  ``tau_p = a_p . N_j``. The reference's inverse dynamics sums the same free-body balance
  over the bodies' accelerations from its own kinematics. The mass matrix
  ``M = sum_b m_b J_b^T J_b + G_b^T I_b G_b`` (``J_bp = a_p x (x_b - c_j(p))``,
  ``G_bp = a_p``) is assembled by composite rigid bodies
  (Featherstone 2008, §6.2): level j's coordinate p moves the bodies above j by the twist
  ``(a_p, c_j x a_p)``, and ``M[p, p2]`` is the twist of p2 dotted with the momentum of
  the composite of the bodies above j(p) >= j(p2) moving with the twist of p, where the
  reference takes M's columns from its inverse dynamics of unit accelerations. Then
  ``C^T M C r'' = C^T (Q_mus - tau0)`` is solved by an L D L^T factorisation (the products
  by C over its non-zero entries).

Layout (that of :mod:`spinestab.forward.kernels`): every work array is allocated once per
run (:func:`_work`), and the loop and every function of a stage are compiled without
reference counts (:data:`spinestab.kernel_cache.NO_REFCOUNT`; the counts took 18 to 28 %
of the run's time). The per-segment and per-fascicle quantities are rows of two flat
arrays with compile-time row strides (:data:`MAX_SPANNING_SEGMENTS`,
:data:`MAX_FASCICLES`), so that the compiler can prove that the rows do not overlap and
vectorise the loops over them; only the segments spanning a level are computed (a segment
within one body keeps its length, a constant per fascicle), in groups of segments joining
the same two bodies. A stage is a few flat loops (pose, segments, muscles, level moments,
dynamics, solve); the second mid-step stage reuses the first's delayed feedback and
activation (the same delayed rates and feed-forward), the delayed rates are read from two
rows of the history when every fascicle has the same delay (else fascicle by fascicle),
the level moments and the fascicles' lengths read the segment rows with unsigned indices
(no negative-index check per load), and the spindle power is evaluated only for the
stretched, lengthening fascicles (the others' rate does not use it). The feed-forward and
the planned moment are interpolated inside the run, at the points and with the weights of
:func:`spinestab.forward.engine.resample_points`.

The pose, the segments, the accelerations and the dynamics are compiled with fused
multiply-adds (numba's ``fastmath={"contract"}``, nothing else of fastmath: the products and
sums keep their order, each multiply-add rounds once instead of twice; about 5 % of a
run), as the exponentials; the muscles, the level moments and the solve are not (with
every stage function contracted the run was slower along the rhythm). Loops over segments
and fascicles run over whole vectors of 8 where they touch only the flat arrays (no scalar
remainder loop; :func:`_segments`, :func:`_muscle_pass`).

The two formulations agree to round-off (``tests/test_chain_forward.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from spinestab.forward.kernels import (
    _EXP_MAX,
    _EXP_MIN,
    _LN2_HI,
    _LN2_LO,
    _LOG2E,
    _ROUND,
    _TINY,
    MIN_ROW_STRIDE,
    _pow,
)
from spinestab.kernel_cache import CALLED_FROM_PYTHON, INTERNAL, NO_REFCOUNT, enable_disk_cache

N_LEVELS = 5
N_DOF = 15

#: Row stride of the flat segment array (at least the number of segments spanning a level;
#: an odd number of cache lines, as the single-joint kernel's rows). A compile-time stride
#: lets the compiler prove that rows do not overlap and vectorise the segment loop.
MAX_SPANNING_SEGMENTS = MIN_ROW_STRIDE
_SP = MAX_SPANNING_SEGMENTS
# Rows of the flat segment array: end-point offsets of the lower and upper end (constant),
# then per stage the length, lengthening velocity, unit vector w and x_hi x w.
_PX, _PY, _PZ, _UX, _UY, _UZ, _SL, _SLD, _SWX, _SWY, _SWZ, _SMX, _SMY, _SMZ = range(14)
_NSR = 14
# Rows' offsets as unsigned integers (unsigned indices skip numba's negative-index check).
_U_SL, _U_SLD, _U_SWX, _U_SWY, _U_SWZ, _U_SMX, _U_SMY, _U_SMZ = (
    np.uint64(r * _SP) for r in range(6, 14)
)
#: Row stride of the flat muscle array (at least the number of fascicles).
MAX_FASCICLES = MIN_ROW_STRIDE
_MP = MAX_FASCICLES
_U_MP = np.uint64(_MP)  # one row of the flat muscle array, unsigned
# Rows of the flat muscle array: constants (f_max, 1 / l0, slack length, 1 / v_max l0,
# spindle gain, activation per rate), then per stage the length, lengthening velocity,
# f_L (its exponent first), the passive law's exp (its exponent first), Ldot^exponent,
# spindle rate, feedback, activation, active, passive and total tension.
(
    _FMAX, _INV_L0, _SLACK, _INV_VS, _GAIN, _RATE_TO_ACT,
    _L, _LD, _FL, _EP, _POW, _RATE, _FB, _ACT, _ACTIVE, _PASSIVE, _F,
) = range(17)  # fmt: skip
_NMR = 17


@njit(error_model="numpy", inline="always")
def _exp_parts(x):
    """exp(x) = 2^k e^r split as in :func:`spinestab.forward.kernels._exp` (the same range
    reduction, |r| <= ln(2)/2, and the same degree-13 Taylor polynomial): ``(t, e^r)`` with k
    in the low bits of ``t``. The polynomial as 1 + (r + r^2 P(r^2)), P of the coefficient
    pairs c_2i + c_2i+1 r by Horner in r^2: half the chain of dependent operations of Horner
    in r (about 20 % faster vectorised), within 1 ulp of libm as ``_exp`` (measured on
    [-700, 700]). NaN gives NaN."""
    xc = min(max(x, _EXP_MIN), _EXP_MAX)
    t = xc * _LOG2E + _ROUND
    kf = t - _ROUND
    r = (xc - kf * _LN2_HI) - kf * _LN2_LO
    r2 = r * r
    P = (1.0 / 479001600.0 + r * (1.0 / 6227020800.0)) * r2
    P = (P + (1.0 / 3628800.0 + r * (1.0 / 39916800.0))) * r2
    P = (P + (1.0 / 40320.0 + r * (1.0 / 362880.0))) * r2
    P = (P + (1.0 / 720.0 + r * (1.0 / 5040.0))) * r2
    P = (P + (1.0 / 24.0 + r * (1.0 / 120.0))) * r2
    P = P + (0.5 + r * (1.0 / 6.0))
    p = 1.0 + (r + r2 * P)
    return t, (p if x == x else x)


@njit(error_model="numpy", fastmath={"contract"}, **CALLED_FROM_PYTHON, **NO_REFCOUNT)
def _exp_row(x, bits):
    """x = exp(x) in place (a 1-D view; :func:`_exp_parts`). bits: int64 scratch (>= x.size).

    Compiled with fused multiply-adds (``contract``: the range reduction and the polynomial
    in FMAs, 2-4 % of a run; within the same 1 ulp of libm, ``tests/test_simulate.py``).
    (Tests call it: it keeps its Python wrapper.)"""
    scale = bits.view(np.float64)
    for j in range(x.shape[0]):
        t, e = _exp_parts(x[j])
        x[j] = e
        scale[j] = t
    for j in range(x.shape[0]):  # low bits of t hold k: 2^k = (k + 1023) << 52
        bits[j] = (bits[j] + 1023) << 52
        x[j] = x[j] * scale[j]


# sin and cos of the joint angles: the reduction by pi/2 of musl's __rem_pio2 (pi/2 in a
# 33-bit head and its tail, exact products for |x| < 2^20) and the minimax kernels of
# fdlibm's __kernel_sin and __kernel_cos (Sun Microsystems 1993, as in musl's __sin.c and
# __cos.c, the reduced argument's tail dropped): within 1 ulp of libm, vectorised (the 30
# libm calls took 0.28 us per stage, nearly all of the pose).
_INVPIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00
_PIO2_1T = 6.07710050650619224932e-11
_TOINT = 6755399441055744.0  # 1.5 * 2^52: x + _TOINT - _TOINT rounds x to an integer
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
_SINCOS_MAX = 1e5  # larger |x|, infinities and NaN by libm


@njit(error_model="numpy", fastmath={"contract"}, **CALLED_FROM_PYTHON, **NO_REFCOUNT)
def _sincos(x, c, s):
    """``c = cos(x)``, ``s = sin(x)`` (1-D arrays; module comment above: within 1 ulp).

    With fused multiply-adds, as :func:`_pose` compiles it (numba compiles a callee
    without fastmath options of its own with its caller's): the tests call this very
    variant. (Tests call it: it keeps its Python wrapper.)"""
    for i in range(x.shape[0]):
        xi = x[i]
        fn = (xi * _INVPIO2 + _TOINT) - _TOINT  # the nearest multiple of pi/2, n pi/2
        r = (xi - fn * _PIO2_1) - fn * _PIO2_1T  # |r| <= pi/4
        z = r * r
        w = z * z
        rs = _S2 + z * (_S3 + z * _S4) + z * w * (_S5 + z * _S6)
        sr = r + (z * r) * (_S1 + z * rs)
        rc = z * (_C1 + z * (_C2 + z * _C3)) + w * w * (_C4 + z * (_C5 + z * _C6))
        hz = 0.5 * z
        w1 = 1.0 - hz
        cr = w1 + (((1.0 - w1) - hz) + z * rc)
        n = np.int64(fn) & 3  # sin x = sin r, cos r, -sin r, -cos r for n = 0 .. 3
        sv = cr if n & 1 else sr
        cv = sr if n & 1 else cr
        s[i] = -sv if n & 2 else sv
        c[i] = -cv if (n == 1 or n == 2) else cv
    for i in range(x.shape[0]):
        if not abs(x[i]) <= _SINCOS_MAX:
            c[i] = math.cos(x[i])
            s[i] = math.sin(x[i])


@njit(error_model="numpy", fastmath={"contract"}, **INTERNAL, **NO_REFCOUNT)
def _pose(q, qd, c0, R, cen, ax, adot, omega, V, cs, sn):
    """Body rotations ``R`` (6, 3, 3), level centres ``cen``, Cardan axes ``ax`` and their rates
    ``adot`` (5, 3, 3) in S, body angular velocities ``omega`` (6, 3) and the prefix sums
    ``V_b = sum_{j < b} w_j x c_j`` of the levels' relative angular velocities ``w_j`` about
    their centres (6, 3), for the lengthening velocities. ``cs``, ``sn``: scratch (15,), the
    angles' cosines and sines."""
    _sincos(q, cs, sn)
    for a in range(3):
        for b in range(3):
            R[0, a, b] = 1.0 if a == b else 0.0
        omega[0, a] = 0.0
        V[0, a] = 0.0
    for j in range(N_LEVELS):
        d0, d1 = qd[3 * j], qd[3 * j + 1]
        co0, si0 = cs[3 * j], sn[3 * j]
        co1, si1 = cs[3 * j + 1], sn[3 * j + 1]
        co2, si2 = cs[3 * j + 2], sn[3 * j + 2]
        # R(q) = Rz(q0) Rx(q1) Ry(q2), row by row.
        r00 = co0 * co2 - si0 * si1 * si2
        r01 = -si0 * co1
        r02 = co0 * si2 + si0 * si1 * co2
        r10 = si0 * co2 + co0 * si1 * si2
        r11 = co0 * co1
        r12 = si0 * si2 - co0 * si1 * co2
        r20 = -co1 * si2
        r21 = si1
        r22 = co1 * co2
        # Cardan axes s_k in the frame of body j and their rates ds_k/dt.
        s10, s11 = co0, si0
        s20, s21, s22 = -si0 * co1, co0 * co1, si1
        e10, e11 = -si0 * d0, co0 * d0
        e20 = -co0 * co1 * d0 + si0 * si1 * d1
        e21 = -si0 * co1 * d0 - co0 * si1 * d1
        e22 = co1 * d1
        o0, o1, o2 = omega[j, 0], omega[j, 1], omega[j, 2]
        for a in range(3):
            Ra0, Ra1, Ra2 = R[j, a, 0], R[j, a, 1], R[j, a, 2]
            ax[j, 0, a] = Ra2
            ax[j, 1, a] = Ra0 * s10 + Ra1 * s11
            ax[j, 2, a] = Ra0 * s20 + Ra1 * s21 + Ra2 * s22
            adot[j, 0, a] = 0.0
            adot[j, 1, a] = Ra0 * e10 + Ra1 * e11
            adot[j, 2, a] = Ra0 * e20 + Ra1 * e21 + Ra2 * e22
            R[j + 1, a, 0] = Ra0 * r00 + Ra1 * r10 + Ra2 * r20
            R[j + 1, a, 1] = Ra0 * r01 + Ra1 * r11 + Ra2 * r21
            R[j + 1, a, 2] = Ra0 * r02 + Ra1 * r12 + Ra2 * r22
        for kk in range(3):  # adot = omega_j x a + R_j ds/dt
            a0, a1, a2 = ax[j, kk, 0], ax[j, kk, 1], ax[j, kk, 2]
            adot[j, kk, 0] += o1 * a2 - o2 * a1
            adot[j, kk, 1] += o2 * a0 - o0 * a2
            adot[j, kk, 2] += o0 * a1 - o1 * a0
        for a in range(3):
            if j == 0:
                cen[0, a] = c0[0, a]
            else:
                cen[j, a] = cen[j - 1, a] + (
                    R[j, a, 0] * (c0[j, 0] - c0[j - 1, 0])
                    + R[j, a, 1] * (c0[j, 1] - c0[j - 1, 1])
                    + R[j, a, 2] * (c0[j, 2] - c0[j - 1, 2])
                )
        w0 = ax[j, 0, 0] * qd[3 * j] + ax[j, 1, 0] * qd[3 * j + 1] + ax[j, 2, 0] * qd[3 * j + 2]
        w1 = ax[j, 0, 1] * qd[3 * j] + ax[j, 1, 1] * qd[3 * j + 1] + ax[j, 2, 1] * qd[3 * j + 2]
        w2 = ax[j, 0, 2] * qd[3 * j] + ax[j, 1, 2] * qd[3 * j + 1] + ax[j, 2, 2] * qd[3 * j + 2]
        omega[j + 1, 0] = o0 + w0
        omega[j + 1, 1] = o1 + w1
        omega[j + 1, 2] = o2 + w2
        c_0, c_1, c_2 = cen[j, 0], cen[j, 1], cen[j, 2]
        V[j + 1, 0] = V[j, 0] + (w1 * c_2 - w2 * c_1)
        V[j + 1, 1] = V[j, 1] + (w2 * c_0 - w0 * c_2)
        V[j + 1, 2] = V[j, 2] + (w0 * c_1 - w1 * c_0)


@njit(error_model="numpy", **INTERNAL)
def _segment_table(rel):
    """The flat segment array (rows of :data:`_SP`): the spanning segments' end-point
    offsets ``rel`` (6, n) in rows ``_PX.._UZ``, the per-stage rows zero. The padding
    beyond the n segments, which the segment loop's last vector computes and nobody reads,
    is a segment of unit length (finite values there, not 0 / 0)."""
    SG = np.zeros(_NSR * _SP)
    for r in range(6):
        for sg in range(rel.shape[1]):
            SG[r * _SP + sg] = rel[r, sg]
    for sg in range(rel.shape[1], _SP):
        SG[_UX * _SP + sg] = 1.0
    return SG


@njit(error_model="numpy", nogil=True, **CALLED_FROM_PYTHON)
def path_lengths(q, c0, rel, groups, owner, fixed):
    """Path lengths (n, m) of the fascicles at the postures ``q`` (n, 15). [m]"""
    n = q.shape[0]
    n_m = fixed.shape[0]
    out = np.empty((n, n_m))
    R = np.empty((N_LEVELS + 1, 3, 3))
    cen = np.empty((N_LEVELS, 3))
    ax = np.empty((N_LEVELS, 3, 3))
    adot = np.empty((N_LEVELS, 3, 3))
    omega = np.empty((N_LEVELS + 1, 3))
    V = np.empty((N_LEVELS + 1, 3))
    SG = _segment_table(rel)
    MU = np.zeros(_NMR * _MP)
    qd = np.zeros(N_DOF)
    cs, sn = np.empty(N_DOF), np.empty(N_DOF)
    l_index = _fascicle_index(owner, _L)
    for f in range(n):
        _pose(q[f], qd, c0, R, cen, ax, adot, omega, V, cs, sn)
        _segments(groups, l_index, fixed, R, cen, omega, V, SG, MU, False)
        for i in range(n_m):
            out[f, i] = MU[_L * _MP + i]
    return out


@njit(error_model="numpy", **INTERNAL)
def _sparse_columns(C):
    """The non-zero rows of each column of ``C`` (d, n_max) and their count (d,)."""
    n, d = C.shape
    rows = np.zeros((d, n), dtype=np.int64)
    count = np.zeros(d, dtype=np.int64)
    for i in range(d):
        for p in range(n):
            if C[p, i] != 0.0:
                rows[i, count[i]] = p
                count[i] += 1
    return rows, count


@njit(error_model="numpy", **INTERNAL, **NO_REFCOUNT)
def _expand(C, rows, count, r, out):
    """``out = C r`` over the non-zero entries of ``C`` (the same sums as the dense product:
    the skipped terms are exact zeros)."""
    for p in range(out.shape[0]):
        out[p] = 0.0
    for i in range(r.shape[0]):
        ri = r[i]
        for n in range(count[i]):
            p = rows[i, n]
            out[p] += C[p, i] * ri


@njit(error_model="numpy", **INTERNAL, **NO_REFCOUNT)
def _muscle_pass(
    MU, m, a_ff, k, theta_i, first, same_activation, curve, l_d, tap_off, tap_w, buf,
    continuous, spindle_exponent, static_factor, bits, bits2, uniform_taps,
):  # fmt: skip
    """Spindle rate (stored on ``first``), delayed feedback, activation and the Thelen (2003)
    tensions of :mod:`spinestab.mechanics.muscle` (the same formulas) on the rows of the
    flat muscle array ``MU`` (lengths and lengthening velocities in, tensions out); the
    two exponentials per fascicle by the vectorised :func:`_exp_row` (within 1 ulp).
    ``same_activation``: the feedback and activation of the previous evaluation hold (the
    second mid-step stage reads the same delayed rates and feed-forward as the first).
    ``uniform_taps[theta_i]``: every fascicle has the same delay tap (:func:`_uniform_taps`)."""
    N = buf.shape[0]
    kN = k % N
    active_shape, passive_shape, passive_strain = curve[0], curve[1], curve[2]
    af, flen, expm1_k = curve[3], curve[4], curve[5]
    cfv = (2.0 + 2.0 / af) / (flen - 1.0)
    if first:
        # v ** exponent by the vectorised _pow of forward.kernels (a few ulp; libm below
        # the smallest normal double), only for the stretched, lengthening fascicles (a
        # fascicle not stretched has rate gain * 0 * factor), packed in _POW.
        n_pow = 0
        for i in range(m):
            v = MU[_LD * _MP + i]
            if v > 0.0 and MU[_L * _MP + i] - l_d[k, i] > 0.0:
                MU[_RATE * _MP + n_pow] = v
                bits2[n_pow] = i
                n_pow += 1
        _pow(MU[_RATE * _MP : _RATE * _MP + n_pow], spindle_exponent,
             MU[_POW * _MP : _POW * _MP + n_pow], bits, bits2[m:])  # fmt: skip
        for i in range(m):  # shortening or isometric: the static branch
            stretch = MU[_L * _MP + i] - l_d[k, i]
            stretch = stretch if stretch > 0.0 else 0.0
            fac = static_factor if MU[_LD * _MP + i] <= 0.0 else 0.0
            MU[_RATE * _MP + i] = MU[_GAIN * _MP + i] * stretch * fac
        for n in range(n_pow):
            i = bits2[n]
            v = MU[_LD * _MP + i]
            fac = MU[_POW * _MP + n] if v >= _TINY else math.pow(v, spindle_exponent)
            if continuous and fac < static_factor:
                fac = static_factor
            MU[_RATE * _MP + i] = MU[_GAIN * _MP + i] * (MU[_L * _MP + i] - l_d[k, i]) * fac
        for i in range(m):
            buf[kN, i] = MU[_RATE * _MP + i]
    # Reciprocals instead of divisions (the same formulas to about 1 ulp).
    inv_shape = 1.0 / active_shape
    k_p = passive_shape / passive_strain
    inv_expm1 = 1.0 / expm1_k
    inv_af = 1.0 / af
    # The loops on the muscle array alone run over whole vectors of 8 (the rows' padding
    # holds zero constants, so finite values): no scalar remainder.
    m8 = min((m + 7) & -8, _MP)
    for i in range(m8):
        Li = MU[_L * _MP + i]
        xl = Li * MU[_INV_L0 * _MP + i] - 1.0
        MU[_FL * _MP + i] = -xl * xl * inv_shape
        eps = (Li - MU[_SLACK * _MP + i]) * MU[_INV_L0 * _MP + i]
        MU[_EP * _MP + i] = k_p * eps if eps > 0.0 else 0.0
    _exp_row(MU[_FL * _MP : _FL * _MP + m8], bits)
    _exp_row(MU[_EP * _MP : _EP * _MP + m8], bits)
    if not same_activation and uniform_taps[theta_i]:
        # Every fascicle's delay the same (the usual case): two rows of buf, a vectorised
        # loop (the same formulas as below; the general loop reads buf one fascicle at a time).
        j0 = kN + tap_off[theta_i, 0]
        j0 = j0 + N if j0 < 0 else (j0 - N if j0 >= N else j0)
        j1 = j0 + 1 if j0 + 1 < N else 0
        w = tap_w[theta_i, 0]
        for i in range(m):
            delayed = (1.0 - w) * buf[j0, i] + w * buf[j1, i]
            fb = MU[_RATE_TO_ACT * _MP + i] * delayed
            act = a_ff[i] + fb
            MU[_FB * _MP + i] = fb
            MU[_ACT * _MP + i] = 0.0 if act < 0.0 else (1.0 if act > 1.0 else act)
    elif not same_activation:
        for i in range(m):
            # buf slot (k + j0) % N and the next one, j0 = tap_off > -N.
            j0 = kN + tap_off[theta_i, i]
            j0 = j0 + N if j0 < 0 else (j0 - N if j0 >= N else j0)
            j1 = j0 + 1 if j0 + 1 < N else 0
            w = tap_w[theta_i, i]
            delayed = (1.0 - w) * buf[j0, i] + w * buf[j1, i]
            fb = MU[_RATE_TO_ACT * _MP + i] * delayed
            act = a_ff[i] + fb
            MU[_FB * _MP + i] = fb
            MU[_ACT * _MP + i] = 0.0 if act < 0.0 else (1.0 if act > 1.0 else act)
    for i in range(m8):
        vn = MU[_LD * _MP + i] * MU[_INV_VS * _MP + i]
        vs = vn if vn > -1.0 else -1.0
        num = 1.0 + cfv * flen * vn if vn > 0.0 else 1.0 + vs
        den = 1.0 + cfv * vn if vn > 0.0 else 1.0 - vs * inv_af
        fv = num / den
        on = (MU[_L * _MP + i] - MU[_SLACK * _MP + i]) * MU[_INV_L0 * _MP + i] > 0.0
        fp = (MU[_EP * _MP + i] - 1.0) * inv_expm1 if on else 0.0
        f_max = MU[_FMAX * _MP + i]
        active = MU[_ACT * _MP + i] * f_max * MU[_FL * _MP + i] * fv
        passive = f_max * fp
        MU[_ACTIVE * _MP + i] = active
        MU[_PASSIVE * _MP + i] = passive
        MU[_F * _MP + i] = active + passive


@njit(error_model="numpy", fastmath={"contract"}, **INTERNAL, **NO_REFCOUNT)
def _segments(groups, l_index, fixed, R, cen, omega, V, SG, MU, full):
    """Path lengths and lengthening velocities (rows ``_L``, ``_LD`` of ``MU``) and, per
    spanning segment, its length, lengthening velocity, unit vector ``w`` and ``x_hi x w``
    (rows of ``SG``), group by group of segments joining the same bodies ``b_lo < b_hi``.

    Each end point is ``x = c_{b-1} + R_b p`` (``p`` its offset from its body b's proximal
    level centre; on the pelvis ``R_0 = I``, ``c_{-1} = 0``). A segment from x_lo to x_hi
    lengthens at ``w . sum_{b_lo <= j < b_hi} w_j x (x_hi - c_j) =
    w . ((omega_hi - omega_lo) x x_hi - (V_hi - V_lo))`` (``V`` of :func:`_pose`). The
    segments with both ends on one body keep their length (``fixed``, per fascicle). Not
    ``full``: the lengths only.

    The flat array with compile-time row offsets lets the compiler vectorise the segment
    loop (row views or a run-time stride keep it scalar, about 4 times slower)."""
    for g in range(groups.shape[0]):
        # (non-negative start: no negative-index wrap-around in the loop, which vectorises)
        g0, g1 = max(groups[g, 0], 0), groups[g, 1]
        bl, bh = groups[g, 2], groups[g, 3]
        A00, A01, A02 = R[bl, 0, 0], R[bl, 0, 1], R[bl, 0, 2]
        A10, A11, A12 = R[bl, 1, 0], R[bl, 1, 1], R[bl, 1, 2]
        A20, A21, A22 = R[bl, 2, 0], R[bl, 2, 1], R[bl, 2, 2]
        B00, B01, B02 = R[bh, 0, 0], R[bh, 0, 1], R[bh, 0, 2]
        B10, B11, B12 = R[bh, 1, 0], R[bh, 1, 1], R[bh, 1, 2]
        B20, B21, B22 = R[bh, 2, 0], R[bh, 2, 1], R[bh, 2, 2]
        a0 = a1 = a2 = 0.0
        if bl > 0:
            a0, a1, a2 = cen[bl - 1, 0], cen[bl - 1, 1], cen[bl - 1, 2]
        b0, b1, b2 = cen[bh - 1, 0], cen[bh - 1, 1], cen[bh - 1, 2]
        o0 = omega[bh, 0] - omega[bl, 0]
        o1 = omega[bh, 1] - omega[bl, 1]
        o2 = omega[bh, 2] - omega[bl, 2]
        V0 = V[bh, 0] - V[bl, 0]
        V1 = V[bh, 1] - V[bl, 1]
        V2 = V[bh, 2] - V[bl, 2]
        for i in range(g1 - g0 if not full else 0):  # lengths only (the same sums)
            sg = g0 + i
            x0, x1, x2 = SG[_PX * _SP + sg], SG[_PY * _SP + sg], SG[_PZ * _SP + sg]
            if bl > 0:  # (as below)
                p0, p1, p2 = x0, x1, x2
                x0 = a0 + (A00 * p0 + A01 * p1 + A02 * p2)
                x1 = a1 + (A10 * p0 + A11 * p1 + A12 * p2)
                x2 = a2 + (A20 * p0 + A21 * p1 + A22 * p2)
            u0, u1, u2 = SG[_UX * _SP + sg], SG[_UY * _SP + sg], SG[_UZ * _SP + sg]
            d0 = (b0 + (B00 * u0 + B01 * u1 + B02 * u2)) - x0
            d1 = (b1 + (B10 * u0 + B11 * u1 + B12 * u2)) - x1
            d2 = (b2 + (B20 * u0 + B21 * u1 + B22 * u2)) - x2
            SG[_SL * _SP + sg] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        # Whole vectors of 8: the run goes on into the next group's first segments (which
        # that group computes again after) or the table's padding, so that no scalar
        # remainder loop runs (its square roots and divisions cost as much as the vector loop).
        n_run = min((g1 - g0 + 7) & -8, _SP - g0)
        for i in range(n_run if full else 0):
            sg = g0 + i
            x0, x1, x2 = SG[_PX * _SP + sg], SG[_PY * _SP + sg], SG[_PZ * _SP + sg]
            if bl > 0:  # on the pelvis (R_0 = I, no centre below) the offset is the point
                p0, p1, p2 = x0, x1, x2
                x0 = a0 + (A00 * p0 + A01 * p1 + A02 * p2)
                x1 = a1 + (A10 * p0 + A11 * p1 + A12 * p2)
                x2 = a2 + (A20 * p0 + A21 * p1 + A22 * p2)
            u0, u1, u2 = SG[_UX * _SP + sg], SG[_UY * _SP + sg], SG[_UZ * _SP + sg]
            X0 = b0 + (B00 * u0 + B01 * u1 + B02 * u2)
            X1 = b1 + (B10 * u0 + B11 * u1 + B12 * u2)
            X2 = b2 + (B20 * u0 + B21 * u1 + B22 * u2)
            d0 = X0 - x0
            d1 = X1 - x1
            d2 = X2 - x2
            ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            inv = 1.0 / ln
            w0, w1, w2 = d0 * inv, d1 * inv, d2 * inv
            SG[_SL * _SP + sg] = ln
            SG[_SWX * _SP + sg] = w0
            SG[_SWY * _SP + sg] = w1
            SG[_SWZ * _SP + sg] = w2
            SG[_SMX * _SP + sg] = X1 * w2 - X2 * w1
            SG[_SMY * _SP + sg] = X2 * w0 - X0 * w2
            SG[_SMZ * _SP + sg] = X0 * w1 - X1 * w0
            v0 = o1 * X2 - o2 * X1 - V0
            v1 = o2 * X0 - o0 * X2 - V1
            v2 = o0 * X1 - o1 * X0 - V2
            SG[_SLD * _SP + sg] = w0 * v0 + w1 * v1 + w2 * v2
    for i in range(fixed.shape[0]):
        MU[_L * _MP + i] = fixed[i]
        MU[_LD * _MP + i] = 0.0
    # each segment's length and lengthening velocity added to its fascicle's (``l_index``:
    # where the fascicle's length is, unsigned; the velocity is in the next row)
    for sg in range(np.uint64(l_index.shape[0])):
        MU[l_index[sg]] += SG[sg + _U_SL]
    for sg in range(np.uint64(l_index.shape[0] if full else 0)):
        MU[l_index[sg] + _U_MP] += SG[sg + _U_SLD]


@njit(error_model="numpy", **INTERNAL, **NO_REFCOUNT)
def _level_moments(groups, fidx, SG, MU, ST, cen, ax, lev_n, lev_f, Q):
    """The tensions' generalised forces ``Q`` and their resultant ``lev_f`` per level:
    ``Q_jk = -a_jk . sum_s F (x_hi - c_j) x w = -a_jk . (lev_n_j - c_j x lev_f_j)`` over the
    segments spanning level j, summed per group of segments joining the same two bodies
    (``groups``: first and end segment, b_lo, b_hi).

    The segments' tensions are gathered first (``ST``, per segment), the sums then read
    the rows of ``SG`` with unsigned indices (:func:`_fascicle_index`): with signed ones,
    numba's check of each of the seven loads for a negative index took as long as the
    sums (they were read from a table copied side by side; the same sums, the same bits)."""
    for sg in range(fidx.shape[0]):  # each segment's tension (its fascicle's)
        ST[sg] = MU[fidx[sg]]
    for j in range(N_LEVELS):
        for c in range(3):
            lev_n[j, c] = 0.0
            lev_f[j, c] = 0.0
    for g in range(groups.shape[0]):
        n0 = n1 = n2 = f0 = f1 = f2 = 0.0
        # unsigned indices: no negative-index wrap-around on each of the seven loads
        for sg in range(np.uint64(max(groups[g, 0], 0)), np.uint64(groups[g, 1])):
            Fi = ST[sg]
            n0 += Fi * SG[sg + _U_SMX]
            n1 += Fi * SG[sg + _U_SMY]
            n2 += Fi * SG[sg + _U_SMZ]
            f0 += Fi * SG[sg + _U_SWX]
            f1 += Fi * SG[sg + _U_SWY]
            f2 += Fi * SG[sg + _U_SWZ]
        for j in range(groups[g, 2], groups[g, 3]):
            lev_n[j, 0] += n0
            lev_n[j, 1] += n1
            lev_n[j, 2] += n2
            lev_f[j, 0] += f0
            lev_f[j, 1] += f1
            lev_f[j, 2] += f2
    for j in range(N_LEVELS):
        c_0, c_1, c_2 = cen[j, 0], cen[j, 1], cen[j, 2]
        f0, f1, f2 = lev_f[j, 0], lev_f[j, 1], lev_f[j, 2]
        t0 = lev_n[j, 0] - (c_1 * f2 - c_2 * f1)
        t1 = lev_n[j, 1] - (c_2 * f0 - c_0 * f2)
        t2 = lev_n[j, 2] - (c_0 * f1 - c_1 * f0)
        for kk in range(3):
            Q[3 * j + kk] = -(ax[j, kk, 0] * t0 + ax[j, kk, 1] * t1 + ax[j, kk, 2] * t2)


@njit(error_model="numpy", fastmath={"contract"}, **INTERNAL, **NO_REFCOUNT)
def _accelerations(cen, xb, ax, adot, omega, qd, qdd, alpha, accb):
    """Angular accelerations ``alpha`` (5, 3) of the moving bodies and linear accelerations
    ``accb`` (5, 3) of their centres of mass ``xb`` for the rates ``qd`` and accelerations
    ``qdd``, outwards from the fixed pelvis (the forward pass of the recursive Newton-Euler
    algorithm, Featherstone 2008, §5.3): ``alpha_b = alpha_{b-1} + sum_p (adot_p qd_p + a_p
    qdd_p)`` over level b's coordinates, and a point x of body b, which turns about level b's
    centre, accelerates by ``c_b'' + alpha_b x (x - c_b) + omega_b x (omega_b x (x - c_b))``
    (the centre c_b a point of the body below, the pelvis's fixed)."""
    al0 = al1 = al2 = 0.0  # the body below's angular acceleration (the pelvis: 0)
    ac0 = ac1 = ac2 = 0.0  # the level centre's acceleration (L5-S1's: 0)
    for b in range(N_LEVELS):
        if b > 0:  # c_b on body b - 1 (rotation index b), from c_{b-1}
            r0 = cen[b, 0] - cen[b - 1, 0]
            r1 = cen[b, 1] - cen[b - 1, 1]
            r2 = cen[b, 2] - cen[b - 1, 2]
            w0, w1, w2 = omega[b, 0], omega[b, 1], omega[b, 2]
            u0 = w1 * r2 - w2 * r1
            u1 = w2 * r0 - w0 * r2
            u2 = w0 * r1 - w1 * r0
            ac0 += (al1 * r2 - al2 * r1) + (w1 * u2 - w2 * u1)
            ac1 += (al2 * r0 - al0 * r2) + (w2 * u0 - w0 * u2)
            ac2 += (al0 * r1 - al1 * r0) + (w0 * u1 - w1 * u0)
        for kk in range(3):
            p = 3 * b + kk
            d, dd = qd[p], qdd[p]
            al0 += adot[b, kk, 0] * d + ax[b, kk, 0] * dd
            al1 += adot[b, kk, 1] * d + ax[b, kk, 1] * dd
            al2 += adot[b, kk, 2] * d + ax[b, kk, 2] * dd
        alpha[b, 0], alpha[b, 1], alpha[b, 2] = al0, al1, al2
        r0 = xb[b, 0] - cen[b, 0]
        r1 = xb[b, 1] - cen[b, 1]
        r2 = xb[b, 2] - cen[b, 2]
        w0, w1, w2 = omega[b + 1, 0], omega[b + 1, 1], omega[b + 1, 2]
        u0 = w1 * r2 - w2 * r1
        u1 = w2 * r0 - w0 * r2
        u2 = w0 * r1 - w1 * r0
        accb[b, 0] = ac0 + ((al1 * r2 - al2 * r1) + (w1 * u2 - w2 * u1))
        accb[b, 1] = ac1 + ((al2 * r0 - al0 * r2) + (w2 * u0 - w0 * u2))
        accb[b, 2] = ac2 + ((al0 * r1 - al1 * r0) + (w0 * u1 - w1 * u0))


@njit(error_model="numpy", fastmath={"contract"}, **INTERNAL, **NO_REFCOUNT)
def _dynamics(
    q, qd, ext_S, pm_S, R, cen, ax, adot, omega, mass, com_rel, inertia, stiffness, g_S,
    alpha, xb, IS, comp, tw, no_qdd, accb, M, tau,
):  # fmt: skip
    """Mass matrix ``M`` (composite rigid bodies) and the generalised bias ``tau`` (velocity
    products, gravity, discs, external moments) by the recursive Newton-Euler algorithm
    (Featherstone 2008, §5.3; ``accb``: the velocity-product accelerations of the centres of
    mass, ``no_qdd`` zeros)."""
    for b in range(N_LEVELS):
        for a in range(3):
            xb[b, a] = cen[b, a] + (
                R[b + 1, a, 0] * com_rel[b, 0]
                + R[b + 1, a, 1] * com_rel[b, 1]
                + R[b + 1, a, 2] * com_rel[b, 2]
            )
        for a in range(3):  # IS = R I R^T
            t0 = R[b + 1, a, 0] * inertia[b, 0, 0] + R[b + 1, a, 1] * inertia[b, 1, 0]
            t0 += R[b + 1, a, 2] * inertia[b, 2, 0]
            t1 = R[b + 1, a, 0] * inertia[b, 0, 1] + R[b + 1, a, 1] * inertia[b, 1, 1]
            t1 += R[b + 1, a, 2] * inertia[b, 2, 1]
            t2 = R[b + 1, a, 0] * inertia[b, 0, 2] + R[b + 1, a, 1] * inertia[b, 1, 2]
            t2 += R[b + 1, a, 2] * inertia[b, 2, 2]
            for c in range(3):
                IS[b, a, c] = t0 * R[b + 1, c, 0] + t1 * R[b + 1, c, 1] + t2 * R[b + 1, c, 2]
    _accelerations(cen, xb, ax, adot, omega, qd, no_qdd, alpha, accb)
    # The backward pass: the force f_b = m_b (x_b'' - g) and moment I_b alpha_b + omega_b x
    # I_b omega_b (less the external moments on the top body) of each body, summed from the
    # top down; the moment about level j's centre of the bodies above it, N_j = sum_b x_b x f_b
    # + spin_b - c_j x sum_b f_b, gives tau_p = a_p . N_j for level j's coordinates.
    F0 = F1 = F2 = S0 = S1 = S2 = 0.0
    for b in range(N_LEVELS - 1, -1, -1):
        w0, w1, w2 = omega[b + 1, 0], omega[b + 1, 1], omega[b + 1, 2]
        al0, al1, al2 = alpha[b, 0], alpha[b, 1], alpha[b, 2]
        Iw0 = IS[b, 0, 0] * w0 + IS[b, 0, 1] * w1 + IS[b, 0, 2] * w2
        Iw1 = IS[b, 1, 0] * w0 + IS[b, 1, 1] * w1 + IS[b, 1, 2] * w2
        Iw2 = IS[b, 2, 0] * w0 + IS[b, 2, 1] * w1 + IS[b, 2, 2] * w2
        spin0 = IS[b, 0, 0] * al0 + IS[b, 0, 1] * al1 + IS[b, 0, 2] * al2 + w1 * Iw2 - w2 * Iw1
        spin1 = IS[b, 1, 0] * al0 + IS[b, 1, 1] * al1 + IS[b, 1, 2] * al2 + w2 * Iw0 - w0 * Iw2
        spin2 = IS[b, 2, 0] * al0 + IS[b, 2, 1] * al1 + IS[b, 2, 2] * al2 + w0 * Iw1 - w1 * Iw0
        if b == N_LEVELS - 1:
            spin0 -= ext_S[0] + pm_S[0]
            spin1 -= ext_S[1] + pm_S[1]
            spin2 -= ext_S[2] + pm_S[2]
        mb = mass[b]
        f0 = mb * (accb[b, 0] - g_S[0])
        f1 = mb * (accb[b, 1] - g_S[1])
        f2 = mb * (accb[b, 2] - g_S[2])
        x0, x1, x2 = xb[b, 0], xb[b, 1], xb[b, 2]
        F0 += f0
        F1 += f1
        F2 += f2
        S0 += (x1 * f2 - x2 * f1) + spin0
        S1 += (x2 * f0 - x0 * f2) + spin1
        S2 += (x0 * f1 - x1 * f0) + spin2
        c_0, c_1, c_2 = cen[b, 0], cen[b, 1], cen[b, 2]
        N0 = S0 - (c_1 * F2 - c_2 * F1)
        N1 = S1 - (c_2 * F0 - c_0 * F2)
        N2 = S2 - (c_0 * F1 - c_1 * F0)
        for kk in range(3):
            tau[3 * b + kk] = ax[b, kk, 0] * N0 + ax[b, kk, 1] * N1 + ax[b, kk, 2] * N2
    # The mass matrix by composite rigid bodies (Featherstone 2008, §6.2) in S about its
    # origin: level j's coordinate p moves the bodies above j by the twist (a_p, v_p =
    # c_j x a_p); the composite of the bodies b >= j (mass m, first moment h = sum m_b x_b,
    # rotational inertia I = sum IS_b + m_b (|x_b|^2 E - x_b x_b^T)) has the momentum
    # (L, P) = (I a_p + h x v_p, m v_p + a_p x h) per unit rate, and
    # M[p, p2] = a_p2 . L_p + v_p2 . P_p for the coordinates p2 of the levels <= j.
    axis = ax.reshape((N_DOF, 3))  # coordinate p = 3 j + k is level j's axis k
    mc = h0 = h1 = h2 = 0.0
    I00 = I01 = I02 = I11 = I12 = I22 = 0.0
    for j in range(N_LEVELS - 1, -1, -1):
        mb = mass[j]
        x0, x1, x2 = xb[j, 0], xb[j, 1], xb[j, 2]
        xx = x0 * x0 + x1 * x1 + x2 * x2
        mc += mb
        h0 += mb * x0
        h1 += mb * x1
        h2 += mb * x2
        I00 += IS[j, 0, 0] + mb * (xx - x0 * x0)
        I01 += IS[j, 0, 1] - mb * x0 * x1
        I02 += IS[j, 0, 2] - mb * x0 * x2
        I11 += IS[j, 1, 1] + mb * (xx - x1 * x1)
        I12 += IS[j, 1, 2] - mb * x1 * x2
        I22 += IS[j, 2, 2] + mb * (xx - x2 * x2)
        comp[j, 0], comp[j, 1], comp[j, 2] = I00, I01, I02
        comp[j, 3], comp[j, 4], comp[j, 5] = I11, I12, I22
        comp[j, 6], comp[j, 7], comp[j, 8], comp[j, 9] = mc, h0, h1, h2
    for j in range(N_LEVELS):
        c_0, c_1, c_2 = cen[j, 0], cen[j, 1], cen[j, 2]
        I00, I01, I02 = comp[j, 0], comp[j, 1], comp[j, 2]
        I11, I12, I22 = comp[j, 3], comp[j, 4], comp[j, 5]
        mc, h0, h1, h2 = comp[j, 6], comp[j, 7], comp[j, 8], comp[j, 9]
        for p in range(3 * j, 3 * j + 3):
            a0, a1, a2 = axis[p, 0], axis[p, 1], axis[p, 2]
            v0 = c_1 * a2 - c_2 * a1
            v1 = c_2 * a0 - c_0 * a2
            v2 = c_0 * a1 - c_1 * a0
            tw[0, p], tw[1, p], tw[2, p] = a0, a1, a2
            tw[3, p], tw[4, p], tw[5, p] = v0, v1, v2
            L0 = I00 * a0 + I01 * a1 + I02 * a2 + (h1 * v2 - h2 * v1)
            L1 = I01 * a0 + I11 * a1 + I12 * a2 + (h2 * v0 - h0 * v2)
            L2 = I02 * a0 + I12 * a1 + I22 * a2 + (h0 * v1 - h1 * v0)
            P0 = mc * v0 + (a1 * h2 - a2 * h1)
            P1 = mc * v1 + (a2 * h0 - a0 * h2)
            P2 = mc * v2 + (a0 * h1 - a1 * h0)
            for p2 in range(p + 1):
                M[p, p2] = (
                    tw[0, p2] * L0 + tw[1, p2] * L1 + tw[2, p2] * L2
                    + tw[3, p2] * P0 + tw[4, p2] * P1 + tw[5, p2] * P2
                )  # fmt: skip
    for p in range(N_DOF):
        tau[p] += stiffness[p] * q[p]
        for p2 in range(p):
            M[p2, p] = M[p, p2]


@njit(error_model="numpy", **INTERNAL, **NO_REFCOUNT)
def _reduced_solve(C, C_rows, C_count, M, Q, tau, MC, A, rhs, Lc, Dinv, y, rdd):
    """``rdd`` solving ``C^T M C rdd = C^T (Q - tau)`` (L D L^T)."""
    d = C.shape[1]
    # --- C^T M C r'' = C^T (Q - tau) over the non-zero entries of C, by L D L^T ---
    identity = d == N_DOF
    for i in range(d):
        if C_count[i] != 1 or C_rows[i, 0] != i or C[i, i] != 1.0:
            identity = False
    if identity:  # independent levels: the products by C are exact copies
        for i in range(d):
            rhs[i] = Q[i] - tau[i]
            for i2 in range(i + 1):
                A[i, i2] = M[i, i2]
    for i2 in range(d if not identity else 0):
        for p in range(N_DOF):
            v = 0.0
            for n in range(C_count[i2]):
                p2 = C_rows[i2, n]
                v += M[p, p2] * C[p2, i2]
            MC[p, i2] = v
    for i in range(d if not identity else 0):
        v = 0.0
        for n in range(C_count[i]):
            p = C_rows[i, n]
            v += C[p, i] * (Q[p] - tau[p])
        rhs[i] = v
        for i2 in range(i + 1):
            v = 0.0
            for n in range(C_count[i]):
                p = C_rows[i, n]
                v += C[p, i] * MC[p, i2]
            A[i, i2] = v
    # A = L D L^T column by column (Golub & Van Loan 2013, *Matrix Computations*, §4.1):
    # D_j = A_jj - sum_{k<j} L_jk (L D)_jk and (L D)_ij = A_ij - sum_{k<j} L_ik (L D)_jk,
    # L_ij = (L D)_ij / D_j; L below the diagonal of Lc, (L D)^T above it. No square root
    # on the chain from one column to the next (0.6-0.8 of the Cholesky solve's time alone).
    # M is positive definite (masses and inertias positive); a pivot that is not gives NaN.
    for j in range(d):
        v = A[j, j]
        for kk in range(j):
            v -= Lc[j, kk] * Lc[kk, j]
        dj = 1.0 / v if v > 0.0 else math.nan
        Dinv[j] = dj
        for i in range(j + 1, d):
            v = A[i, j]
            for kk in range(j):
                v -= Lc[i, kk] * Lc[kk, j]
            Lc[j, i] = v
            Lc[i, j] = v * dj
    for i in range(d):  # L y = rhs
        v = rhs[i]
        for kk in range(i):
            v -= Lc[i, kk] * y[kk]
        y[i] = v
    for i in range(d - 1, -1, -1):  # L^T rdd = D^-1 y
        v = y[i] * Dinv[i]
        for kk in range(i + 1, d):
            v -= Lc[kk, i] * rdd[kk]
        rdd[i] = v


@njit(error_model="numpy", **INTERNAL, **NO_REFCOUNT)
def _eval(
    q, qd, a_ff, ext_S, pulse_k, direction, body_frame, pm_S, k, theta_i, first,
    same_activation, geometry, bodies, muscles, reflex, l_d, work, C_rows, C_count,
    out_qdd, out_pull, out_reaction, rdd,
):  # fmt: skip
    """One evaluation of the equations of motion (module docstring) into ``rdd``. On
    ``first`` (a step point) the spindle rate is stored in ``buf`` slot ``k % N``, and the
    pull of the fascicles and the levels' reactions are written; the muscle states are
    left in the rows of the flat muscle array (``work``)."""
    c0, _, groups, _, fixed = geometry
    mass, com_rel, inertia, stiffness, g_S, C = bodies
    curve = muscles[4]
    gain, rate_to_act, tap_off, tap_w, buf, continuous, spindle_exponent, static_factor = reflex
    (
        R, cen, ax, adot, omega, V, SG, MU, bits, bits2, lev_n, lev_f,
        Q, alpha, xb, IS, comp, tw, no_qdd, accb, M, tau, MC, A, rhs, Lc, Dinv, y, ST,
        uniform_taps, cs, sn, fidx, l_index,
    ) = work  # fmt: skip
    _pose(q, qd, c0, R, cen, ax, adot, omega, V, cs, sn)
    # --- perturbation on the top body (its direction in that body or in S) ---
    for a in range(3):
        if body_frame:
            pm_S[a] = pulse_k * (
                R[N_LEVELS, a, 0] * direction[0]
                + R[N_LEVELS, a, 1] * direction[1]
                + R[N_LEVELS, a, 2] * direction[2]
            )
        else:
            pm_S[a] = pulse_k * direction[a]
    _segments(groups, l_index, fixed, R, cen, omega, V, SG, MU, True)
    _muscle_pass(
        MU, fixed.shape[0], a_ff, k, theta_i, first, same_activation, curve, l_d, tap_off,
        tap_w, buf, continuous, spindle_exponent, static_factor, bits, bits2,
        uniform_taps,
    )  # fmt: skip
    _level_moments(groups, fidx, SG, MU, ST, cen, ax, lev_n, lev_f, Q)
    if first:  # pull on the bodies above each level, -sum F w, in the disc frames R_{j+1}^T
        for j in range(N_LEVELS):
            for c in range(3):
                out_pull[j, c] = -(
                    R[j + 1, 0, c] * lev_f[j, 0]
                    + R[j + 1, 1, c] * lev_f[j, 1]
                    + R[j + 1, 2, c] * lev_f[j, 2]
                )
    _dynamics(
        q, qd, ext_S, pm_S, R, cen, ax, adot, omega, mass, com_rel, inertia, stiffness, g_S,
        alpha, xb, IS, comp, tw, no_qdd, accb, M, tau,
    )  # fmt: skip
    _reduced_solve(C, C_rows, C_count, M, Q, tau, MC, A, rhs, Lc, Dinv, y, rdd)
    _expand(C, C_rows, C_count, rdd, out_qdd)
    if first:  # joint reactions: R_{j+1}^T sum_{b >= j} m_b (x_b'' - g) - pull, disc frames
        _accelerations(cen, xb, ax, adot, omega, qd, out_qdd, alpha, accb)
        s0 = s1 = s2 = 0.0
        for j in range(N_LEVELS - 1, -1, -1):
            mb = mass[j]
            s0 += mb * (accb[j, 0] - g_S[0])
            s1 += mb * (accb[j, 1] - g_S[1])
            s2 += mb * (accb[j, 2] - g_S[2])
            for c in range(3):
                out_reaction[j, c] = (
                    R[j + 1, 0, c] * s0 + R[j + 1, 1, c] * s1 + R[j + 1, 2, c] * s2
                ) - out_pull[j, c]


@njit(error_model="numpy", **INTERNAL)
def _muscle_table(muscles, reflex):
    """The flat muscle array (rows of :data:`_MP`) with its constant rows filled."""
    f_max, l0, slack, vscale = muscles[0], muscles[1], muscles[2], muscles[3]
    gain, rate_to_act = reflex[0], reflex[1]
    MU = np.zeros(_NMR * _MP)
    for i in range(f_max.shape[0]):
        MU[_FMAX * _MP + i] = f_max[i]
        MU[_INV_L0 * _MP + i] = 1.0 / l0[i]
        MU[_SLACK * _MP + i] = slack[i]
        MU[_INV_VS * _MP + i] = 1.0 / vscale[i]
        MU[_GAIN * _MP + i] = gain[i]
        MU[_RATE_TO_ACT * _MP + i] = rate_to_act[i]
    return MU


@njit(error_model="numpy", **INTERNAL)
def _fascicle_index(owner, row):
    """Each spanning segment's fascicle's entry in row ``row`` of the flat muscle array, as
    unsigned integers: numba checks every signed index it cannot prove non-negative for a
    negative value and wraps it around (a compare and a conditional move per access; in
    the level sums, before each of a segment's seven loads, as long as the sums)."""
    out = np.empty(owner.shape[0], dtype=np.uint64)
    for sg in range(owner.shape[0]):
        out[sg] = row * _MP + owner[sg]
    return out


@njit(error_model="numpy", **INTERNAL)
def _uniform_taps(tap_off, tap_w):
    """Per stage position (row of the taps), 1 where every fascicle has the same delay tap
    (offset and weight), else 0."""
    out = np.zeros(tap_off.shape[0], dtype=np.int64)
    for t in range(tap_off.shape[0]):
        same = 1
        for i in range(1, tap_off.shape[1]):
            if tap_off[t, i] != tap_off[t, 0] or tap_w[t, i] != tap_w[t, 0]:
                same = 0
        out[t] = same
    return out


@njit(error_model="numpy", **INTERNAL)
def _work(geometry, muscles, reflex, d):
    """The work arrays of :func:`_eval`, allocated once per run."""
    m = muscles[0].shape[0]
    return (
        np.empty((N_LEVELS + 1, 3, 3)),  # R
        np.empty((N_LEVELS, 3)),  # cen
        np.empty((N_LEVELS, 3, 3)),  # ax
        np.empty((N_LEVELS, 3, 3)),  # adot
        np.empty((N_LEVELS + 1, 3)),  # omega
        np.empty((N_LEVELS + 1, 3)),  # V
        _segment_table(geometry[1]),  # SG
        _muscle_table(muscles, reflex),  # MU
        np.empty(_MP, dtype=np.int64),  # bits for _exp_row (whole vectors) and _pow
        np.empty(2 * m, dtype=np.int64),  # fascicles needing the power; bits for _pow
        np.empty((N_LEVELS, 3)),  # lev_n
        np.empty((N_LEVELS, 3)),  # lev_f
        np.empty(N_DOF),  # Q
        np.empty((N_LEVELS, 3)),  # alpha
        np.empty((N_LEVELS, 3)),  # xb
        np.empty((N_LEVELS, 3, 3)),  # IS
        np.empty((N_LEVELS, 10)),  # comp: composite inertia, mass, first moment per level
        np.empty((6, N_DOF)),  # tw: the coordinates' twists (a, v), rows
        np.zeros(N_DOF),  # no_qdd
        np.empty((N_LEVELS, 3)),  # accb
        np.zeros((N_DOF, N_DOF)),  # M
        np.empty(N_DOF),  # tau
        np.empty((N_DOF, d)),  # MC
        np.zeros((d, d)),  # A
        np.empty(d),  # rhs
        np.zeros((d, d)),  # Lc
        np.empty(d),  # reciprocal diagonal of Lc
        np.empty(d),  # y
        np.empty(geometry[1].shape[1]),  # ST: the spanning segments' tensions
        _uniform_taps(reflex[2], reflex[3]),
        np.empty(N_DOF),  # cos of the angles
        np.empty(N_DOF),  # sin of the angles
        _fascicle_index(geometry[3], _F),  # where each spanning segment's tension is
        _fascicle_index(geometry[3], _L),  # where its fascicle's length is
    )


@njit(error_model="numpy", **INTERNAL, **NO_REFCOUNT)
def _interpolate(samples, i, w, hold, out):
    """``out`` = the samples (n, c) at sample ``i`` held (``hold``) or interpolated linearly
    towards sample ``i + 1`` with weight ``w``: the formulas of
    :func:`spinestab.forward.engine.resample`."""
    if hold or w == 0.0:  # at a sample (w = 0): (1 - 0) s_i + 0 s_{i+1} = s_i (up to the sign of 0)
        for j in range(out.shape[0]):
            out[j] = samples[i, j]
    else:
        for j in range(out.shape[0]):
            out[j] = (1.0 - w) * samples[i, j] + w * samples[i + 1, j]


@njit(error_model="numpy", nogil=True, **CALLED_FROM_PYTHON)
def run_chain(
    geometry,
    bodies,
    muscles,
    reflex,
    schedule,
    out,
):
    """RK4 of one run over every step (the loop of the numpy reference). The tuples are
    those :func:`spinestab.forward.chain_simulate` builds (``_run_kernel``). Every work
    array is allocated here, once per run, and the interpreter lock is released (nothing
    is shared but the read-only tables): runs in threads of one process run side by side
    (:func:`spinestab.forward.chain_sweep.chain_sweep`)."""
    C = bodies[5]
    m = muscles[0].shape[0]
    d = C.shape[1]
    r0, rd0 = schedule[-2:]  # the start (the last two entries)
    C_rows, C_count = _sparse_columns(C)
    state = (
        r0.copy(), rd0.copy(), np.empty(d), np.empty(d), np.empty((4, d)), np.empty((4, d)),
        np.empty(N_DOF), np.empty(N_DOF), np.empty(N_DOF), np.zeros(3),
        np.empty((N_LEVELS, 3)), np.empty((N_LEVELS, 3)),
    )  # fmt: skip
    # Feed-forward activation and planned external moment at the step point, mid-step and
    # next step point.
    ff = (np.empty(m), np.empty(m), np.empty(m), np.empty(3), np.empty(3), np.empty(3))
    _steps(
        geometry, bodies, muscles, reflex, schedule, out, _work(geometry, muscles, reflex, d),
        C_rows, C_count, state, ff,
    )  # fmt: skip


# Without reference counts (kernel_cache.NO_REFCOUNT): numba compiles a function's callees
# with its own options, so everything a stage calls runs without them (forward.kernels._pow
# included); run_chain allocates.
@njit(error_model="numpy", **INTERNAL, **NO_REFCOUNT)
def _steps(geometry, bodies, muscles, reflex, schedule, out, work, C_rows, C_count, state, ff):
    """The RK4 loop of :func:`run_chain` on the arrays it allocated (the start is in
    ``state``)."""
    C = bodies[5]
    (
        h, stride, a_s, e_s, i_pts, w_pts, i_mid, w_mid, hold, l_d, pulse, direction,
        body_frame, _, _,
    ) = schedule  # fmt: skip
    o_q, o_qd, o_qdd, o_pert, o_rate, o_fb, o_act, o_active, o_passive, o_force, o_reaction = out
    r, rd, rs, rds, acc, vel, qs, qds, qdd, pm, pull, reaction = state
    a_now, a_half, a_next, e_now, e_half, e_next = ff
    m = muscles[0].shape[0]
    K = i_mid.shape[0]
    d = C.shape[1]
    MU = work[7]
    _interpolate(a_s, i_pts[0], w_pts[0], hold, a_next)
    _interpolate(e_s, i_pts[0], w_pts[0], hold, e_next)

    def evaluate(k, theta_i, rs, rds, a_f, ext, first, same_activation, rdd):
        _expand(C, C_rows, C_count, rs, qs)
        _expand(C, C_rows, C_count, rds, qds)
        pulse_k = 0.0
        if k < K:
            pulse_k = pulse[k]
        _eval(
            qs, qds, a_f, ext, pulse_k, direction, body_frame, pm, k, theta_i, first,
            same_activation, geometry, bodies, muscles, reflex, l_d, work, C_rows, C_count,
            qdd, pull, reaction, rdd,
        )  # fmt: skip

    # One call site of the evaluation, its stage, time and flags run-time values: each
    # call site with constant arguments made numba compile another specialisation of
    # _eval and of the functions below it (three of each, a third of the first compile).
    for k in range(K + 1):
        last = k == K
        a_now, a_next = a_next, a_now
        e_now, e_next = e_next, e_now
        if not last:
            _interpolate(a_s, i_mid[k], w_mid[k], hold, a_half)
            _interpolate(e_s, i_mid[k], w_mid[k], hold, e_half)
            _interpolate(a_s, i_pts[k + 1], w_pts[k + 1], hold, a_next)
            _interpolate(e_s, i_pts[k + 1], w_pts[k + 1], hold, e_next)
        for s in range(1 if last else 4):  # the stages at k, k + h/2, k + h/2 and k + h
            if s == 0:
                for i in range(d):
                    rs[i] = r[i]
                    rds[i] = rd[i]
                    vel[0, i] = rd[i]
            else:
                fac = h if s == 3 else 0.5 * h
                for i in range(d):
                    rs[i] = r[i] + fac * vel[s - 1, i]
                    rds[i] = rd[i] + fac * acc[s - 1, i]
                    vel[s, i] = rds[i]
            theta_i = 0 if s == 0 else (2 if s == 3 else 1)
            a_f = a_now if s == 0 else (a_next if s == 3 else a_half)
            ext = e_now if s == 0 else (e_next if s == 3 else e_half)
            # The second mid-step stage: the same feedback and activation as the first.
            evaluate(k, theta_i, rs, rds, a_f, ext, s == 0, s == 2, acc[s])
            if s > 0:
                continue
            if k % stride == 0:
                i = k // stride
                _expand(C, C_rows, C_count, r, qs)
                for p in range(N_DOF):
                    o_q[i, p] = qs[p]
                    o_qdd[i, p] = qdd[p]
                _expand(C, C_rows, C_count, rd, o_qd[i])
                for p in range(3):
                    o_pert[i, p] = pm[p]
                for j in range(N_LEVELS):
                    for c in range(3):
                        o_reaction[i, j, c] = reaction[j, c]
                for j in range(m):
                    o_rate[i, j] = MU[_RATE * _MP + j]
                    o_fb[i, j] = MU[_FB * _MP + j]
                    o_act[i, j] = MU[_ACT * _MP + j]
                    o_active[i, j] = MU[_ACTIVE * _MP + j]
                    o_passive[i, j] = MU[_PASSIVE * _MP + j]
                    o_force[i, j] = MU[_F * _MP + j]
        if last:
            break
        for i in range(d):
            r[i] = r[i] + (h / 6.0) * (vel[0, i] + 2.0 * vel[1, i] + 2.0 * vel[2, i] + vel[3, i])
            rd[i] = rd[i] + (h / 6.0) * (acc[0, i] + 2.0 * acc[1, i] + 2.0 * acc[2, i] + acc[3, i])


#: Why the compiled kernel is not cached on disk (the rule of
#: :func:`spinestab.kernel_cache.enable_disk_cache`), or None when it is.
CACHE_PROBLEM = enable_disk_cache(
    (
        _exp_parts, _exp_row, _sincos, _pose, _segment_table, _muscle_table, path_lengths,
        _sparse_columns, _expand, _muscle_pass, _segments, _level_moments, _dynamics,
        _reduced_solve, _accelerations, _eval, _uniform_taps, _fascicle_index, _work, _interpolate,
        run_chain, _steps,
    )
)  # fmt: skip
