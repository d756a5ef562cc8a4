"""Compiled forward-simulation kernels (numba), the accelerated twin of the numpy integrator.

:func:`integrate_serial` and :func:`integrate_parallel` do the same arithmetic as the
reference, ``spinestab.forward.engine._integrate_numpy`` (``engine="numpy"``): the RK4 loop
with the delayed spindle reflex of :mod:`spinestab.forward.simulate`, one run after another
or with the runs spread over threads (``prange``, each thread calling
:func:`integrate_serial` for one run); each run is independent, so the results do not
depend on the number of threads.

A stage of :func:`integrate_serial` takes the steps of the reference's stage in its order, each a
block headed by the reference function it mirrors, so that the two read side by side:
geometry (``engine._geometry``), spindle (:func:`spinestab.forward.reflex.spindle_rate`, at
step points), feedback (the delayed rate read from the history, ``c r(t - tau)`` and the
clipped total activation), forces (``engine._forces``), perturbation, acceleration
(``engine._acceleration``), then the record at the recorded samples. The blocks are not
helper functions because helpers cost a fifth of the run (see :func:`integrate_serial`).
Only the order of a few sums differs from the reference (the muscle moment is summed in
vector lanes, 3x3 systems are solved by elimination), and the exponentials and the spindle
power are this module's own (within about 1 ulp of libm's, a few ulp for the power): a
relative difference of about 1e-15 per step.

Speed: the per-muscle work of a stage is a few loops over structure-of-arrays scratch
(one array per quantity) without calls or branches, which the compiler vectorises; this
is why :func:`_exp` and :func:`_pow` exist (libm's exp and pow are scalar calls, and no
vector math library is assumed).

Records
-------
The drivers take the step range ``[k0, k1)`` and four records, which
:mod:`spinestab.forward.engine` builds (B runs, m muscles, K steps, N history slots,
n recorded samples; every array C-contiguous and writable, so that one compiled signature
serves every call):

:class:`Constants`
    the per-muscle table (:func:`muscle_table`), the Thelen curve parameters, the trunk's
    mass, centre of mass and inertia, gravity, and the spindle law's exponent and
    static-branch factor. The spindle constants are values of the record, not module
    globals: numba freezes globals into the cached machine code and does not notice a
    change in another file, so :mod:`spinestab.forward.reflex` stays their one definition.
:class:`Inputs`
    what the integrator reads by time index or run: feed-forward schedules, planned
    external moment, desired lengths, gains, c, delay taps, perturbation pulses and
    directions, and flags.
:class:`State`
    ``q``, ``qd``, the rate history ``buf`` and the running peaks ``peak`` (feedback) and
    ``peak_load`` (L5-S1 compression and total shear), updated in place,
    so that a run can be integrated in segments of steps ``[k0, k1)``; the segment that
    ends at ``k1 = K`` also records the last sample.
:class:`Outputs`
    the recorded samples (every ``stride`` steps; the muscle records have ``n = 0`` samples
    when not recorded).
"""

from __future__ import annotations

import inspect
import textwrap
from typing import Any, NamedTuple

import numpy as np
from numba import config, get_num_threads, njit, prange, set_num_threads

from spinestab.kernel_cache import CALLED_FROM_PYTHON, INTERNAL, enable_disk_cache

#: Threads numba may use (``NUMBA_NUM_THREADS``, by default the number of cores). numba's
#: config module puts its settings into its namespace at import time (``globals()[name]``),
#: so they are not attributes a type checker can see; read the namespace.
MAX_THREADS: int = vars(config)["NUMBA_NUM_THREADS"]
__all__ = [
    "MIN_ROW_STRIDE",
    "kernels_for",
    "row_stride",
    "MAX_THREADS",
    "Constants",
    "Inputs",
    "Outputs",
    "State",
    "get_num_threads",
    "integrate_parallel",
    "integrate_serial",
    "muscle_table",
    "set_num_threads",
]

# exp(x) = 2^k e^r, k = round(x / ln 2), r = x - k ln 2 (Cody-Waite: ln 2 = hi + lo, hi with
# trailing zero bits so that k hi is exact), |r| <= ln(2)/2.
_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
#: 1.5 * 2^52: x / ln 2 + _ROUND rounds to an integer k held in the low bits.
_ROUND = 6755399441055744.0
#: Arguments beyond these would leave the normal range of 2^k (exp is 0 or inf there anyway).
_EXP_MIN, _EXP_MAX = -708.0, 709.0
# fdlibm's log: log(1 + f) = f - f^2/2 + s (f^2/2 + R(s^2)), s = f / (2 + f).
_LG1, _LG2, _LG3, _LG4 = (
    6.666666666666735130e-01,
    3.999999999940941908e-01,
    2.857142874366239149e-01,
    2.222219843214978396e-01,
)
_LG5, _LG6, _LG7 = 1.818357216161805012e-01, 1.531383769920937332e-01, 1.479819860511658591e-01
_MANTISSA = 0x000FFFFFFFFFFFFF
_ONE_BITS = 0x3FF0000000000000  # 1.0
_HALF_BITS = 0x3FE0000000000000  # 0.5
_SQRT2_MANTISSA = 0x6A09E667F3BCD  # mantissa bits of sqrt(2)
_TINY = 2.2250738585072014e-308  # smallest normal double

# Compile options: spinestab.kernel_cache (the tests call _exp and _pow from Python).


#: The row stride of the per-muscle table and scratch of every model of up to this many
#: muscles (one layout, one compiled and cached kernel). A compile-time stride lets the
#: compiler prove that rows do not overlap and vectorise the muscle loops without run-time
#: alias checks (a run-time stride costs about 6 %); rows are an odd number of cache lines
#: apart, so that they do not compete for the same cache sets. A larger model gets the next
#: such stride and its own kernel (:func:`kernels_for`).
MIN_ROW_STRIDE = 520
_MP = MIN_ROW_STRIDE
#: Doubles per cache line (64 bytes).
_LINE = 8


def row_stride(m: int) -> int:
    """Row stride of the per-muscle arrays for m muscles: at least :data:`MIN_ROW_STRIDE`,
    an odd number of cache lines."""
    lines = -(-max(int(m), MIN_ROW_STRIDE) // _LINE)
    return _LINE * (lines if lines % 2 else lines + 1)


# Rows of the constant per-muscle table P (row r at r * stride).
_I0, _I1, _I2, _O0, _O1, _O2, _INV_L0, _INV_VS, _SLACK, _FMAX = range(10)
_NP = 10
# Rows of the per-stage scratch S: moment directions n_S, insertions p in S, L, Ldot, f_V,
# f_L (its exponent first), exp of the passive law (its exponent first), strained past slack
# (1 or 0), feedback activation, activation, active, passive and total tension, Ldot^0.3.
(
    _NX,
    _NY,
    _NZ,
    _PX,
    _PY,
    _PZ,
    _L,
    _LD,
    _FV,
    _FL,
    _EP,
    _ON,
    _FB,
    _ACT,
    _ACTIVE,
    _PASSIVE,
    _F,
    _POW,
) = range(18)
_NS = 18

#: The row offsets at the stride ``_MP`` (row r at ``r * _MP``) that the kernels index by:
#: a constant per access rather than a product, which numba would type and lower at every
#: access (the machine code is the same; :func:`kernels_for` scales them to another stride).
_I0_AT, _I1_AT, _I2_AT, _O0_AT, _O1_AT, _O2_AT, _INV_L0_AT, _INV_VS_AT, _SLACK_AT, _FMAX_AT = (
    r * _MP for r in range(_NP)
)
(
    _NX_AT,
    _NY_AT,
    _NZ_AT,
    _PX_AT,
    _PY_AT,
    _PZ_AT,
    _L_AT,
    _LD_AT,
    _FV_AT,
    _FL_AT,
    _EP_AT,
    _ON_AT,
    _FB_AT,
    _ACT_AT,
    _ACTIVE_AT,
    _PASSIVE_AT,
    _F_AT,
    _POW_AT,
) = (r * _MP for r in range(_NS))


@njit(error_model="numpy", **CALLED_FROM_PYTHON)
def _exp(x, bits):
    """x = exp(x) in place (a 1-D view), within about 1 ulp of libm.

    bits: int64 scratch (>= x.size). Range reduction, a degree-13 Taylor polynomial (truncation
    4e-18 on |r| <= ln(2)/2), and 2^k built in the exponent bits: three loops of plain
    arithmetic, which the compiler vectorises. NaN gives NaN.
    """
    n = x.shape[0]
    scale = bits.view(np.float64)
    for j in range(n):
        xj = x[j]
        xc = min(max(xj, _EXP_MIN), _EXP_MAX)
        t = xc * _LOG2E + _ROUND
        kf = t - _ROUND
        r = (xc - kf * _LN2_HI) - kf * _LN2_LO
        p = 1.0 / 6227020800.0
        p = p * r + 1.0 / 479001600.0
        p = p * r + 1.0 / 39916800.0
        p = p * r + 1.0 / 3628800.0
        p = p * r + 1.0 / 362880.0
        p = p * r + 1.0 / 40320.0
        p = p * r + 1.0 / 5040.0
        p = p * r + 1.0 / 720.0
        p = p * r + 1.0 / 120.0
        p = p * r + 1.0 / 24.0
        p = p * r + 1.0 / 6.0
        p = p * r + 0.5
        p = p * r + 1.0
        p = p * r + 1.0
        x[j] = p if xj == xj else xj
        scale[j] = t
    for j in range(n):  # low bits of t hold k: 2^k = (k + 1023) << 52
        bits[j] = (bits[j] + 1023) << 52
    for j in range(n):
        x[j] = x[j] * scale[j]


@njit(error_model="numpy", **CALLED_FROM_PYTHON)
def _pow(x, e, out, bits, mbits):
    """out = x ** e where x is at least the smallest normal double (else 1), as
    exp(e log x): a few ulp. x and out: 1-D views of one size.

    bits, mbits: int64 scratch (>= x.size). log as in fdlibm (within 1 ulp), vectorised: x = 2^k m
    with m in [sqrt(1/2), sqrt(2)) taken from the bits.
    """
    n = x.shape[0]
    m_f = mbits.view(np.float64)
    for j in range(n):
        xj = x[j]
        m_f[j] = xj if xj >= _TINY else 1.0
    for j in range(n):
        b = mbits[j]
        mant = b & _MANTISSA
        big = mant > _SQRT2_MANTISSA
        bits[j] = (b >> 52) - (1022 if big else 1023)  # k
        mbits[j] = mant | (_HALF_BITS if big else _ONE_BITS)
    for j in range(n):
        dk = float(bits[j])
        f = m_f[j] - 1.0
        s = f / (2.0 + f)
        z = s * s
        w = z * z
        t1 = w * (_LG2 + w * (_LG4 + w * _LG6))
        t2 = z * (_LG1 + w * (_LG3 + w * (_LG5 + w * _LG7)))
        R = t2 + t1
        hfsq = 0.5 * f * f
        out[j] = e * (dk * _LN2_HI - ((hfsq - (s * (hfsq + R) + dk * _LN2_LO)) - f))
    _exp(out, bits)


@njit(error_model="numpy", fastmath={"reassoc", "nsz"}, **INTERNAL)
def _moment(S, n):
    """sum_j n_j F_j, (3,): reassociation lets the compiler sum in vector lanes."""
    t0 = t1 = t2 = 0.0
    for j in range(n):
        F = S[_F_AT + j]
        t0 += S[_NX_AT + j] * F
        t1 += S[_NY_AT + j] * F
        t2 += S[_NZ_AT + j] * F
    return t0, t1, t2


@njit(error_model="numpy", **INTERNAL)
def _pull(S, P, n):
    """sum_j F_j (O_j - p_j) / L_j, (3,) in S: the muscles' pull on the trunk for the running
    load peaks (the recorded pull keeps the reference's order).

    Four explicit partial sums per component, combined in a fixed order: the compiler can
    run them in vector lanes without reassociating anything (no fastmath), so every
    compilation of the kernel — serial, parallel, any machine — gives the same bits, which
    the study's bit-identity between engines and worker counts relies on.
    """
    a0 = a1 = a2 = a3 = 0.0
    b0 = b1 = b2 = b3 = 0.0
    c0 = c1 = c2 = c3 = 0.0
    n4 = n - n % 4
    for j in range(0, n4, 4):
        w0 = S[_F_AT + j] / S[_L_AT + j]
        w1 = S[_F_AT + j + 1] / S[_L_AT + j + 1]
        w2 = S[_F_AT + j + 2] / S[_L_AT + j + 2]
        w3 = S[_F_AT + j + 3] / S[_L_AT + j + 3]
        a0 += (P[_O0_AT + j] - S[_PX_AT + j]) * w0
        a1 += (P[_O0_AT + j + 1] - S[_PX_AT + j + 1]) * w1
        a2 += (P[_O0_AT + j + 2] - S[_PX_AT + j + 2]) * w2
        a3 += (P[_O0_AT + j + 3] - S[_PX_AT + j + 3]) * w3
        b0 += (P[_O1_AT + j] - S[_PY_AT + j]) * w0
        b1 += (P[_O1_AT + j + 1] - S[_PY_AT + j + 1]) * w1
        b2 += (P[_O1_AT + j + 2] - S[_PY_AT + j + 2]) * w2
        b3 += (P[_O1_AT + j + 3] - S[_PY_AT + j + 3]) * w3
        c0 += (P[_O2_AT + j] - S[_PZ_AT + j]) * w0
        c1 += (P[_O2_AT + j + 1] - S[_PZ_AT + j + 1]) * w1
        c2 += (P[_O2_AT + j + 2] - S[_PZ_AT + j + 2]) * w2
        c3 += (P[_O2_AT + j + 3] - S[_PZ_AT + j + 3]) * w3
    t0 = (a0 + a1) + (a2 + a3)
    t1 = (b0 + b1) + (b2 + b3)
    t2 = (c0 + c1) + (c2 + c3)
    for j in range(n4, n):
        w = S[_F_AT + j] / S[_L_AT + j]
        t0 += (P[_O0_AT + j] - S[_PX_AT + j]) * w
        t1 += (P[_O1_AT + j] - S[_PY_AT + j]) * w
        t2 += (P[_O2_AT + j] - S[_PZ_AT + j]) * w
    return t0, t1, t2


@njit(error_model="numpy", **INTERNAL)
def _solve3(A, b, x, M):
    """x = A^-1 b for a 3x3 A by Gaussian elimination with partial pivoting (M: (3, 4) scratch)."""
    for i in range(3):
        for j in range(3):
            M[i, j] = A[i, j]
        M[i, 3] = b[i]
    for col in range(3):
        piv = col
        for i in range(col + 1, 3):
            if abs(M[i, col]) > abs(M[piv, col]):
                piv = i
        if piv != col:
            for j in range(4):
                M[col, j], M[piv, j] = M[piv, j], M[col, j]
        for i in range(col + 1, 3):
            f = M[i, col] / M[col, col]
            for j in range(col, 4):
                M[i, j] -= f * M[col, j]
    for i in range(2, -1, -1):
        s = M[i, 3]
        for j in range(i + 1, 3):
            s -= M[i, j] * x[j]
        x[i] = s / M[i, i]


@njit(error_model="numpy", **INTERNAL)
def _uniform_taps(tap_offset, tap_weight, t, i, m):
    """True when every muscle of run i has the same tap at stage position t."""
    for j in range(1, m):
        if tap_offset[t, i, j] != tap_offset[t, i, 0] or tap_weight[t, i, j] != tap_weight[t, i, 0]:
            return False
    return True


# --------------------------------------------------------------------------------------
# The records the drivers take.
# --------------------------------------------------------------------------------------


class Constants(NamedTuple):
    """State-independent constants of the model and of the spindle law."""

    table: np.ndarray  # (10 * stride,)  per-muscle constants, from muscle_table
    n_muscles: int  # m
    curve: np.ndarray  # (7,)  gamma, k_PE, eps0, v_max, A_f, F_len, expm1(k_PE) (Thelen)
    mass_com: np.ndarray  # (4,)  trunk mass [kg] and centre of mass c_T [m]
    inertia: np.ndarray  # (3, 3)  J about L5-S1, T [kg m^2]
    gravity_S: np.ndarray  # (3,)  g in S [m/s^2]
    spindle_exponent: float  # velocity exponent of eq. 3 (0.3)
    static_branch_factor: float  # factor of its static branch (0.1)
    group_weights: np.ndarray  # (m, G)  PCSA weights of the group means (G = 0: none)


class Inputs(NamedTuple):
    """What the integrator reads by time index (step k) or by run (i)."""

    h: float  # step [s]
    stride: int  # steps per recorded sample
    a_ff: np.ndarray  # (K + 1, m)  feed-forward at step points
    a_ff_half: np.ndarray  # (K, m)  and at mid-steps
    ext_T: np.ndarray  # (K + 1, 3) planned external moment, T [N·m], or (K + 1, 15) with
    #                    the posture-dependent loads' P (9, row-major) and M_S (3) after it
    ext_half_T: np.ndarray  # (K, 3) or (K, 15)
    l_d: np.ndarray  # (K + 1, m)  desired lengths at step points [m]
    gain: np.ndarray  # (B, m)  g
    rate_to_act: np.ndarray  # (B, m)  c
    tap_offset: np.ndarray  # (3, B, m) int64  delay taps for theta = 0, 1/2, 1
    tap_weight: np.ndarray  # (3, B, m)
    continuous: bool  # max(ldot^0.3, 0.1) in the dynamic branch
    pulse: np.ndarray  # (B, K)  step averages of the perturbation times its magnitude [N·m]
    direction: np.ndarray  # (B, 3)  unit direction of the perturbation
    body_frame: bool  # direction in T (else in S)
    record: bool  # record the muscle quantities
    load_force: np.ndarray  # (K + 1, 6)  the loads' force on the trunk besides its weight at
    #                         step points: the part fixed in S (S components), then in T [N]


class State(NamedTuple):
    """The integration state, updated in place."""

    q: np.ndarray  # (B, 3) [rad]
    qd: np.ndarray  # (B, 3) [rad/s]
    buf: np.ndarray  # (B, N, m)  spindle rates at the last N step points, slot k % N
    peak: np.ndarray  # (B, m)  running maximum of the feedback activation
    peak_load: np.ndarray  # (B, 2)  running maxima of the L5-S1 compression and total shear [N]


class Outputs(NamedTuple):
    """The recorded samples (n of them, or 0 for the muscle records when not recorded)."""

    q: np.ndarray  # (B, n, 3)
    qd: np.ndarray  # (B, n, 3)
    qdd: np.ndarray  # (B, n, 3)
    perturbation: np.ndarray  # (B, n, 3)  moment over the step from each sample, T [N·m]
    spindle_rate: np.ndarray  # (B, n, m)
    feedback_activation: np.ndarray  # (B, n, m)
    activation: np.ndarray  # (B, n, m)
    active_force: np.ndarray  # (B, n, m) [N]
    passive_force: np.ndarray  # (B, n, m) [N]
    pull_T: np.ndarray  # (B, n, 3)  sum of the muscle pulls on the trunk, T [N]
    reaction_T: np.ndarray  # (B, n, 3)  reaction of the sacrum on the trunk, T [N]:
    #     m (Wdot x c + W x (W x c) - g_T) - pull (spinestab.mechanics.dynamics.joint_load)
    group_feedback: np.ndarray  # (B, n or 0, G)  group means of the feedback activation


def muscle_table(origin, insertion, f_max, l_opt, l_slack, v_max) -> np.ndarray:
    """The per-muscle constants of :class:`Constants`: rows of stride :func:`row_stride`.

    origin (m, 3) O in S, insertion (m, 3) I in T [m]; f_max, l_opt, l_slack (m,) [N], [m],
    [m]; v_max the maximum shortening velocity [optimal lengths / s].
    """
    m = l_opt.shape[0]
    P = np.zeros((_NP, row_stride(m)))
    P[_I0 : _I2 + 1, :m] = insertion.T
    P[_O0 : _O2 + 1, :m] = origin.T
    P[_INV_L0, :m] = 1.0 / l_opt
    P[_INV_VS, :m] = 1.0 / (v_max * l_opt)
    P[_SLACK, :m] = l_slack
    P[_FMAX, :m] = f_max
    return P.reshape(-1)


# --------------------------------------------------------------------------------------
# One run, and the drivers.
# --------------------------------------------------------------------------------------


@njit(inline="always")
def _to_T(R, v0, v1, v2):
    """R^T v: T components of a vector given in S (R row-major, 9 values)."""
    R00, R01, R02, R10, R11, R12, R20, R21, R22 = R
    return (
        R00 * v0 + R10 * v1 + R20 * v2,
        R01 * v0 + R11 * v1 + R21 * v2,
        R02 * v0 + R12 * v1 + R22 * v2,
    )


@njit(inline="always")
def _body_rates(c1, c2, s1, s2, qd0, qd1, qd2):
    """Body-frame angular velocity W = E(q) qdot."""
    return -s2 * c1 * qd0 + c2 * qd1, s1 * qd0 + 1.0 * qd2, c1 * c2 * qd0 + s2 * qd1


@njit(error_model="numpy", **CALLED_FROM_PYTHON)
def integrate_serial(i0, i1, k0, k1, const, inp, state, out):
    """Steps k0 <= k < k1 of runs i0 <= i < i1, one after another (and the last sample
    when k1 = K).

    The four RK4 stages of a step are one loop (``st`` = 0..3 at theta = 0, 1/2, 1/2, 1);
    the last sample is a step of stage 0 only. A stage takes the steps of the reference's
    ``stage`` in its order, each a block headed by the reference function it mirrors:
    geometry, spindle (step points only), feedback, forces, perturbation, acceleration,
    record.

    Why one function: written as helper functions, the steps cost about a fifth of the run
    (2.9 instead of 2.4 ms per run on the 1-s Case 2 task, measured both ways). As separate
    compiled functions LLVM does not inline them (five calls per stage, each passing some
    twenty array structs, and the muscle loops can no longer rely on the scratch ``S``
    being a fresh local array); inlined by numba (``inline="always"``), every array bound
    to a helper's parameter takes a reference count per stage. The records are unpacked
    here, once per call, for the same reason (an array taken from a record inside the loop
    is counted too). Helpers on scalars (:func:`_to_T`, :func:`_body_rates`) cost nothing.

    Why the loop over runs is here rather than in a driver calling a run function: numba
    compiles every function into a library of its own and optimises and emits the machine
    code of the functions it calls again inside the caller's, so a driver around a run
    function compiled the run twice (0.4-0.8 s of the 8-s first compile, measured in turn;
    the results are the same bits).
    """
    P, m, curve, mass_com, inertia, gravity_S, exponent, static, group_weights = const
    (
        h,
        stride,
        a_ff,
        a_ff_half,
        ext_T,
        ext_half_T,
        l_d,
        gain,
        rate_to_act,
        tap_offset,
        tap_weight,
        continuous,
        pulse,
        direction,
        body_frame,
        record,
        load_force,
    ) = inp
    q, qd, buf, peak, peak_load = state
    (
        out_q,
        out_qd,
        out_qdd,
        out_pert,
        rec_r,
        rec_fb,
        rec_a,
        rec_active,
        rec_passive,
        rec_pull,
        rec_load,
        rec_group,
    ) = out
    n_groups = group_weights.shape[1] if rec_group.shape[1] > 0 else 0
    K = a_ff_half.shape[0]
    N = buf.shape[1]
    mass, cx, cy, cz = mass_com[0], mass_com[1], mass_com[2], mass_com[3]
    gx, gy, gz = gravity_S[0], gravity_S[1], gravity_S[2]
    gamma, k_pe, eps0, a_f, f_len, pe_denom = (
        curve[0],
        curve[1],
        curve[2],
        curve[4],
        curve[5],
        curve[6],
    )
    pe_scale = k_pe / eps0
    fv_c = (2.0 + 2.0 / a_f) / (f_len - 1.0)
    fv_cf = fv_c * f_len
    inv_gamma = 1.0 / gamma
    inv_af = 1.0 / a_f
    E = np.empty((3, 3))
    rhs = np.empty(3)
    Wd = np.empty(3)
    M = np.empty((3, 4))
    acc = np.empty(3)
    y = np.empty((4, 6))  # stage states (q, qd)
    ka = np.empty((4, 3))  # stage accelerations
    S = np.empty(_NS * _MP)  # per-muscle values of the stage, row r at r * _MP
    ibits = np.empty(m, np.int64)
    mbits = np.empty(m, np.int64)
    uniform = np.empty(3, np.bool_)
    for i in range(i0, i1):
        for t in range(3):
            uniform[t] = _uniform_taps(tap_offset, tap_weight, t, i, m)
        for a_ in range(3):
            y[0, a_] = q[i, a_]
            y[0, 3 + a_] = qd[i, a_]
        hh = 0.5 * h
        h6 = h / 6.0
        k_end = k1 + 1 if k1 == K else k1
        for k in range(k0, k_end):
            now = k % N  # history slot of step k
            n_stages = 4 if k < K else 1
            for st in range(n_stages):
                if st == 0:
                    t, a_src, a_row, ext_src = 0, a_ff, k, ext_T
                elif st == 3:
                    t, a_src, a_row, ext_src = 2, a_ff, k + 1, ext_T
                else:
                    t, a_src, a_row, ext_src = 1, a_ff_half, k, ext_half_T
                if st > 0:  # RK4 stage state
                    c = h if st == 3 else hh
                    for a_ in range(3):
                        y[st, a_] = y[0, a_] + c * (y[0, 3 + a_] if st == 1 else y[st - 1, 3 + a_])
                        y[st, 3 + a_] = y[0, 3 + a_] + c * ka[st - 1, a_]
                first = st == 0
                q0, q1, q2 = y[st, 0], y[st, 1], y[st, 2]
                qd0, qd1, qd2 = y[st, 3], y[st, 4], y[st, 5]

                # -- geometry (engine._geometry): rotation, muscle lengths, lengthening
                #    velocities and moment directions n_S = (p x O) / L.
                c0, c1, c2 = np.cos(q0), np.cos(q1), np.cos(q2)
                s0, s1, s2 = np.sin(q0), np.sin(q1), np.sin(q2)
                R00 = c0 * c2 - s0 * s1 * s2  # R = Rz(q0) Rx(q1) Ry(q2), written out
                R01 = -s0 * c1
                R02 = c0 * s2 + s0 * s1 * c2
                R10 = s0 * c2 + c0 * s1 * s2
                R11 = c0 * c1
                R12 = s0 * s2 - c0 * s1 * c2
                R20 = -c1 * s2
                R21 = s1
                R22 = c1 * c2
                R = (R00, R01, R02, R10, R11, R12, R20, R21, R22)
                w0 = c0 * qd1 - s0 * c1 * qd2  # spatial angular velocity
                w1 = s0 * qd1 + c0 * c1 * qd2
                w2 = qd0 + s1 * qd2
                for j in range(m):
                    I0, I1, I2 = P[_I0_AT + j], P[_I1_AT + j], P[_I2_AT + j]
                    O0, O1, O2 = P[_O0_AT + j], P[_O1_AT + j], P[_O2_AT + j]
                    p0 = R00 * I0 + R01 * I1 + R02 * I2
                    p1 = R10 * I0 + R11 * I1 + R12 * I2
                    p2 = R20 * I0 + R21 * I1 + R22 * I2
                    d0, d1, d2 = p0 - O0, p1 - O1, p2 - O2
                    Lj = np.sqrt(d0**2 + d1**2 + d2**2)
                    inv_L = 1.0 / Lj
                    n0 = (p1 * O2 - p2 * O1) * inv_L
                    n1 = (p2 * O0 - p0 * O2) * inv_L
                    n2 = (p0 * O1 - p1 * O0) * inv_L
                    S[_NX_AT + j], S[_NY_AT + j], S[_NZ_AT + j] = n0, n1, n2
                    S[_PX_AT + j], S[_PY_AT + j], S[_PZ_AT + j] = p0, p1, p2
                    S[_L_AT + j] = Lj
                    S[_LD_AT + j] = -(n0 * w0 + n1 * w1 + n2 * w2)

                # -- spindle (reflex.spindle_rate, paper eq. 3), at step points: the rate of
                #    every muscle into the history slot of step k.
                if first:
                    _pow(
                        S[_LD_AT : _LD_AT + m],
                        exponent,
                        S[_POW_AT : _POW_AT + m],
                        ibits,
                        mbits,
                    )
                    for j in range(m):
                        stretch = S[_L_AT + j] - l_d[k, j]
                        Ldot = S[_LD_AT + j]
                        f = S[_POW_AT + j] if Ldot >= _TINY else 0.0  # below: < 1e-92
                        f = max(f, static) if continuous else f
                        f = f if Ldot > 0.0 else static
                        buf[i, now, j] = gain[i, j] * stretch * f if stretch > 0.0 else 0.0

                # -- feedback (the reference's tap readers): c r(t - tau) from the history and
                #    the activation clip(a_ff + a_fb, 0, 1). Stage 2 is at the time of stage 1.
                if st != 2:
                    if uniform[t]:  # one tap: rows of the history
                        slot = now + tap_offset[t, i, 0]  # (k + j) mod N, as 0 >= j > -N
                        slot = slot + N if slot < 0 else slot
                        nxt = slot + 1 if slot + 1 < N else 0
                        wt = tap_weight[t, i, 0]
                        for j in range(m):
                            b0 = buf[i, slot, j]
                            delayed = b0 if wt == 0.0 else (1.0 - wt) * b0 + wt * buf[i, nxt, j]
                            a_fb = rate_to_act[i, j] * delayed
                            S[_FB_AT + j] = a_fb
                            S[_ACT_AT + j] = min(max(a_src[a_row, j] + a_fb, 0.0), 1.0)
                    else:
                        for j in range(m):
                            slot = now + tap_offset[t, i, j]
                            slot = slot + N if slot < 0 else slot
                            nxt = slot + 1 if slot + 1 < N else 0
                            wt = tap_weight[t, i, j]
                            b0 = buf[i, slot, j]
                            delayed = b0 if wt == 0.0 else (1.0 - wt) * b0 + wt * buf[i, nxt, j]
                            a_fb = rate_to_act[i, j] * delayed
                            S[_FB_AT + j] = a_fb
                            S[_ACT_AT + j] = min(max(a_src[a_row, j] + a_fb, 0.0), 1.0)
                if first:  # running peak of the feedback, as np.maximum: NaN propagates
                    for j in range(m):
                        pk = peak[i, j]
                        a_fb = S[_FB_AT + j]
                        peak[i, j] = pk if (pk >= a_fb or pk != pk) else a_fb

                # -- forces (engine._forces, paper eq. 2): the curves of
                #    spinestab.mechanics.muscle (divisions by constants as products with their
                #    reciprocals, a 1-ulp change), their exponentials in two vector passes, and
                #    the active, passive and total tensions.
                for j in range(m):
                    inv_l0 = P[_INV_L0_AT + j]
                    Lj = S[_L_AT + j]
                    x = Lj * inv_l0 - 1.0
                    v = S[_LD_AT + j] * P[_INV_VS_AT + j]
                    vs = min(max(v, -1.0), 0.0)
                    lengthening = v > 0.0  # one division for either branch
                    num = 1.0 + fv_cf * v if lengthening else 1.0 + vs
                    den = 1.0 + fv_c * v if lengthening else 1.0 - vs * inv_af
                    strain = (Lj - P[_SLACK_AT + j]) * inv_l0
                    S[_FV_AT + j] = num / den
                    S[_FL_AT + j] = -x * x * inv_gamma
                    S[_EP_AT + j] = pe_scale * max(strain, 0.0)
                    S[_ON_AT + j] = 1.0 if strain > 0.0 else 0.0
                _exp(S[_FL_AT : _FL_AT + m], ibits)  # f_L
                _exp(S[_EP_AT : _EP_AT + m], ibits)  # exp(k_PE eps / eps0)
                for j in range(m):
                    f_max = P[_FMAX_AT + j]
                    fp = (S[_EP_AT + j] - 1.0) / pe_denom
                    fp = fp if S[_ON_AT + j] != 0.0 else 0.0
                    a_j = S[_ACT_AT + j] * (f_max * S[_FL_AT + j] * S[_FV_AT + j])
                    p_j = f_max * fp
                    S[_ACTIVE_AT + j] = a_j
                    S[_PASSIVE_AT + j] = p_j
                    S[_F_AT + j] = a_j + p_j

                # -- perturbation (the reference's pert_T): the moment over step k, T.
                pm0 = pm1 = pm2 = 0.0
                if k < K:
                    v0 = pulse[i, k] * direction[i, 0]
                    v1 = pulse[i, k] * direction[i, 1]
                    v2 = pulse[i, k] * direction[i, 2]
                    pm0, pm1, pm2 = (v0, v1, v2) if body_frame else _to_T(R, v0, v1, v2)

                # -- acceleration (engine._acceleration): the applied moment in T (muscles,
                #    R^T tau_S; planned external; perturbation) and Euler's equation
                #    (spinestab.mechanics.dynamics.generalised_acceleration).
                tau0, tau1, tau2 = _moment(S, m)  # S
                tau0, tau1, tau2 = _to_T(R, tau0, tau1, tau2)
                mom0 = tau0 + (ext_src[a_row, 0] + pm0)
                mom1 = tau1 + (ext_src[a_row, 1] + pm1)
                mom2 = tau2 + (ext_src[a_row, 2] + pm2)
                if ext_src.shape[1] > 3:
                    # Posture-dependent loads (spinestab.mechanics.loads.posture_moment):
                    # eps_abc (P R)_bc + R^T M_S, P row-major in columns 3-11, M_S in 12-14.
                    P00, P01, P02 = ext_src[a_row, 3], ext_src[a_row, 4], ext_src[a_row, 5]
                    P10, P11, P12 = ext_src[a_row, 6], ext_src[a_row, 7], ext_src[a_row, 8]
                    P20, P21, P22 = ext_src[a_row, 9], ext_src[a_row, 10], ext_src[a_row, 11]
                    gm0, gm1, gm2 = _to_T(
                        R, ext_src[a_row, 12], ext_src[a_row, 13], ext_src[a_row, 14]
                    )
                    mom0 += (P10 * R02 + P11 * R12 + P12 * R22) - (
                        P20 * R01 + P21 * R11 + P22 * R21
                    )
                    mom1 += (P20 * R00 + P21 * R10 + P22 * R20) - (
                        P00 * R02 + P01 * R12 + P02 * R22
                    )
                    mom2 += (P00 * R01 + P01 * R11 + P02 * R21) - (
                        P10 * R00 + P11 * R10 + P12 * R20
                    )
                    mom0 += gm0
                    mom1 += gm1
                    mom2 += gm2
                W0, W1, W2 = _body_rates(c1, c2, s1, s2, qd0, qd1, qd2)
                JW0 = W0 * inertia[0, 0] + W1 * inertia[0, 1] + W2 * inertia[0, 2]
                JW1 = W0 * inertia[1, 0] + W1 * inertia[1, 1] + W2 * inertia[1, 2]
                JW2 = W0 * inertia[2, 0] + W1 * inertia[2, 1] + W2 * inertia[2, 2]
                g0, g1, g2 = _to_T(R, gx, gy, gz)
                rhs[0] = mom0 + mass * (cy * g2 - cz * g1) - (W1 * JW2 - W2 * JW1)
                rhs[1] = mom1 + mass * (cz * g0 - cx * g2) - (W2 * JW0 - W0 * JW2)
                rhs[2] = mom2 + mass * (cx * g1 - cy * g0) - (W0 * JW1 - W1 * JW0)
                _solve3(inertia, rhs, Wd, M)
                # qddot = E^-1 (Wdot - Edot qdot), E(q) the map W = E qdot.
                rhs[0] = Wd[0] - ((s2 * s1 * qd1 - c2 * c1 * qd2) * qd0 + (-s2 * qd2) * qd1)
                rhs[1] = Wd[1] - (c1 * qd1) * qd0
                rhs[2] = Wd[2] - ((-s1 * c2 * qd1 - c1 * s2 * qd2) * qd0 + (c2 * qd2) * qd1)
                E[0, 0], E[0, 1], E[0, 2] = -s2 * c1, c2, 0.0
                E[1, 0], E[1, 1], E[1, 2] = s1, 0.0, 1.0
                E[2, 0], E[2, 1], E[2, 2] = c1 * c2, s2, 0.0
                _solve3(E, rhs, acc, M)
                for a_ in range(3):
                    ka[st, a_] = acc[a_]

                # -- joint load (spinestab.mechanics.dynamics.joint_load), at step points: the
                #    muscle pull on the trunk, the reaction of the sacrum and the running peaks
                #    of the compression and of the total shear with the loads' force.
                if not first:
                    continue
                u0, u1, u2 = _pull(S, P, m)  # muscle pull, S
                u0, u1, u2 = _to_T(R, u0, u1, u2)
                # a_c = Wdot x c + W x (W x c), body frame.
                wc0 = W1 * cz - W2 * cy
                wc1 = W2 * cx - W0 * cz
                wc2 = W0 * cy - W1 * cx
                ac0 = (Wd[1] * cz - Wd[2] * cy) + (W1 * wc2 - W2 * wc1)
                ac1 = (Wd[2] * cx - Wd[0] * cz) + (W2 * wc0 - W0 * wc2)
                ac2 = (Wd[0] * cy - Wd[1] * cx) + (W0 * wc1 - W1 * wc0)
                re0 = mass * (ac0 - g0) - u0
                re1 = mass * (ac1 - g1) - u1
                re2 = mass * (ac2 - g2) - u2
                fe0, fe1, fe2 = _to_T(R, load_force[k, 0], load_force[k, 1], load_force[k, 2])
                compression = re1 - (fe1 + load_force[k, 4])
                shear = np.hypot(re0 - (fe0 + load_force[k, 3]), re2 - (fe2 + load_force[k, 5]))
                pk = peak_load[i, 0]  # as np.maximum: NaN propagates
                peak_load[i, 0] = pk if (pk >= compression or pk != pk) else compression
                pk = peak_load[i, 1]
                peak_load[i, 1] = pk if (pk >= shear or pk != pk) else shear

                # -- record: the sample's state, acceleration and perturbation and, when
                #    recorded, the muscle quantities, the muscle pull on the trunk and the
                #    reaction of the sacrum (spinestab.mechanics.dynamics.joint_load).
                if k % stride != 0:
                    continue
                r = k // stride
                out_q[i, r, 0], out_q[i, r, 1], out_q[i, r, 2] = q0, q1, q2
                out_qd[i, r, 0], out_qd[i, r, 1], out_qd[i, r, 2] = qd0, qd1, qd2
                for a_ in range(3):
                    out_qdd[i, r, a_] = acc[a_]
                out_pert[i, r, 0], out_pert[i, r, 1], out_pert[i, r, 2] = pm0, pm1, pm2
                for g in range(n_groups):  # group means of the feedback activation
                    mean = 0.0
                    for j in range(m):
                        mean += group_weights[j, g] * S[_FB_AT + j]
                    rec_group[i, r, g] = mean
                if not record:
                    continue
                pull0 = pull1 = pull2 = 0.0  # muscle pull, S, in the reference's order
                for j in range(m):
                    rec_r[i, r, j] = buf[i, now, j]
                    rec_fb[i, r, j] = S[_FB_AT + j]
                    rec_a[i, r, j] = S[_ACT_AT + j]
                    rec_active[i, r, j] = S[_ACTIVE_AT + j]
                    rec_passive[i, r, j] = S[_PASSIVE_AT + j]
                    Lj, F = S[_L_AT + j], S[_F_AT + j]
                    pull0 += (P[_O0_AT + j] - S[_PX_AT + j]) / Lj * F
                    pull1 += (P[_O1_AT + j] - S[_PY_AT + j]) / Lj * F
                    pull2 += (P[_O2_AT + j] - S[_PZ_AT + j]) / Lj * F
                u0, u1, u2 = _to_T(R, pull0, pull1, pull2)
                rec_pull[i, r, 0], rec_pull[i, r, 1], rec_pull[i, r, 2] = u0, u1, u2
                rec_load[i, r, 0] = mass * (ac0 - g0) - u0
                rec_load[i, r, 1] = mass * (ac1 - g1) - u1
                rec_load[i, r, 2] = mass * (ac2 - g2) - u2
            if k < K:  # RK4 update
                for a_ in range(3):
                    dq = y[0, 3 + a_] + 2.0 * y[1, 3 + a_] + 2.0 * y[2, 3 + a_] + y[3, 3 + a_]
                    dqd = ka[0, a_] + 2.0 * ka[1, a_] + 2.0 * ka[2, a_] + ka[3, a_]
                    y[0, a_] = y[0, a_] + h6 * dq
                    y[0, 3 + a_] = y[0, 3 + a_] + h6 * dqd
        for a_ in range(3):
            q[i, a_] = y[0, a_]
            qd[i, a_] = y[0, 3 + a_]


@njit(parallel=True, error_model="numpy", **CALLED_FROM_PYTHON)
def integrate_parallel(i0, i1, k0, k1, const, inp, state, out):
    """:func:`integrate_serial` with the runs spread over numba's threads."""
    for i in prange(i0, i1):
        integrate_serial(i, i + 1, k0, k1, const, inp, state, out)


#: Why the compiled kernels are not cached on disk, or None when they are.
CACHE_PROBLEM = enable_disk_cache(
    (
        _exp,
        _pow,
        _moment,
        _pull,
        _solve3,
        _uniform_taps,
        integrate_serial,
        integrate_parallel,
    )
)


class Kernels(NamedTuple):
    """The compiled drivers for one row stride of the per-muscle arrays."""

    serial: Any  # integrate_serial(k0, k1, const, inp, state, out)
    parallel: Any  # integrate_parallel(...): the runs spread over numba's threads


_BY_STRIDE: dict[int, Kernels] = {}


def kernels_for(n_muscles: int) -> Kernels:
    """The drivers for a model of ``n_muscles`` muscles.

    Every model of up to :data:`MIN_ROW_STRIDE` muscles uses this module's drivers
    (compiled once and cached on disk). A larger model gets drivers compiled for its own row
    stride on first use in the process: this module's source of the stride-dependent
    functions, run again with that stride as the constant (not cached on disk, since numba
    caches only functions defined in a file; about 10 s per process for such a model).
    """
    stride = row_stride(n_muscles)
    if stride == MIN_ROW_STRIDE:
        return Kernels(integrate_serial, integrate_parallel)
    if stride not in _BY_STRIDE:
        namespace = dict(globals(), _MP=stride)
        namespace.update(
            (name, value // _MP * stride)
            for name, value in globals().items()
            if name.endswith("_AT")
        )
        source = "\n\n".join(
            textwrap.dedent(inspect.getsource(f))
            for f in (
                _moment.py_func,
                _pull.py_func,
                integrate_serial.py_func,
                integrate_parallel.py_func,
            )
        )
        exec(compile(source, f"<spinestab kernels, row stride {stride}>", "exec"), namespace)
        _BY_STRIDE[stride] = Kernels(namespace["integrate_serial"], namespace["integrate_parallel"])
    return _BY_STRIDE[stride]
