"""Compiled (numba) dual semismooth Newton of the chain's QP, one frame at a time.

The same method, starts, steps, line search and stopping tests as the numpy reference
:func:`spinestab.optimize.qp.solve_box_qp` (its module docstring: Qi & Sun 1993, Armijo
backtracking after Nocedal & Wright 2006 Alg. 3.1 with the rounding allowance of Hager &
Zhang 2005, the Farkas certificate of N&W Lemma 12.4), for the bounds ``0 <= a <= 1`` of
the static optimisation, written as loops over one frame's (k, m) matrix so that a frame
stays in cache for all its iterations instead of a pass over every frame's arrays per
operation. Only the plain path is here: a frame whose Newton matrix is singular (the
regularised step), that is certified infeasible or that does not converge is handed back
with :data:`HANDED_BACK`, and :mod:`spinestab.optimize.chain_static` solves it with the
numpy reference, which then takes exactly its own path for it.

Sums over muscles are reassociated by the compiler (vectorised), so results agree with the
reference to rounding, not bit for bit (``tests/test_chain_qp_kernels.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from spinestab.kernel_cache import enable_disk_cache

#: Outcome codes: the frame converged (OPTIMAL), or is left to the numpy reference.
CONVERGED, HANDED_BACK = 0, 1

# The reference's constants (spinestab.optimize.qp), repeated as literals for the compiler.
_ARMIJO = 1e-4
_MAX_BACKTRACK = 40
_ARMIJO_SLACK = 1e-13
_SINGULAR_RATIO = 1e-10
_EPS = float(np.finfo(float).eps)

_FAST = {"reassoc", "contract"}  # no change to NaN, infinity or division semantics


@njit(fastmath=_FAST, error_model="numpy")
def _at(A, lam, t):
    """``t = A^T lam`` (m,) (also ``s = A^T d``)."""
    k, m = A.shape
    for i in range(m):
        t[i] = 0.0
    for p in range(k):
        lp = lam[p]
        for i in range(m):
            t[i] += A[p, i] * lp


@njit(fastmath=_FAST, error_model="numpy")
def _residual(A, b, a, grad):
    """``grad = b - A a`` (k,)."""
    k, m = A.shape
    for p in range(k):
        s = 0.0
        for i in range(m):
            s += A[p, i] * a[i]
        grad[p] = b[p] - s


@njit(fastmath=_FAST, error_model="numpy")
def _gram(A, w, H, Aw):
    """``H = (1/2) A diag(w) A^T`` (k, k) for ``w`` of zeros and ones: the columns with
    ``w = 1`` gathered into ``Aw`` (k, m) work first, then their dot products."""
    k, m = A.shape
    nf = 0
    for i in range(m):
        if w[i] != 0.0:
            for p in range(k):
                Aw[p, nf] = A[p, i]
            nf += 1
    # Two rows at a time (each column of the other factor loaded once for both).
    for p in range(0, k - 1, 2):
        for q in range(p + 2):
            s0 = 0.0
            s1 = 0.0
            for j in range(nf):
                aq = Aw[q, j]
                s0 += Aw[p, j] * aq
                s1 += Aw[p + 1, j] * aq
            if q <= p:
                H[p, q] = 0.5 * s0
                H[q, p] = 0.5 * s0
            H[p + 1, q] = 0.5 * s1
            H[q, p + 1] = 0.5 * s1
    if k % 2:
        p = k - 1
        for q in range(k):
            s0 = 0.0
            for j in range(nf):
                s0 += Aw[p, j] * Aw[q, j]
            H[p, q] = 0.5 * s0
            H[q, p] = 0.5 * s0


@njit(error_model="numpy")
def _solve(H, r, d, L, sc, y):
    """``d = H^-1 r`` by the reference's scaled Cholesky factor (``qp._solve_sym``): the
    unit-diagonal scaled matrix plus eps I, forward and back substitution. False where
    the reference regularises instead (a zero diagonal or a squared pivot at most
    ``_SINGULAR_RATIO``)."""
    k = H.shape[0]
    for p in range(k):
        if not H[p, p] > 0.0:
            return False
        sc[p] = 1.0 / math.sqrt(H[p, p])
    for p in range(k):
        for q in range(p + 1):
            s = H[p, q] * sc[p] * sc[q]
            if p == q:
                s += _EPS
            for j in range(q):
                s -= L[p, j] * L[q, j]
            if p == q:
                if not s > 0.0:
                    return False
                L[p, p] = math.sqrt(s)
            else:
                L[p, q] = s / L[q, q]
    for p in range(k):
        if not L[p, p] * L[p, p] > _SINGULAR_RATIO:
            return False
    for p in range(k):
        s = r[p] * sc[p]
        for j in range(p):
            s -= L[p, j] * y[j]
        y[p] = s / L[p, p]
    for p in range(k - 1, -1, -1):
        s = y[p]
        for j in range(p + 1, k):
            s -= L[j, p] * d[j]
        d[p] = s / L[p, p]
    for p in range(k):
        d[p] *= sc[p]
    return True


@njit(fastmath=_FAST, error_model="numpy")
def _dual(t, s, alpha, lb, db, t_new, a_new):
    """``t_new = t + alpha s``, ``a_new = clip(t_new / 2, 0, 1)``; returns ``g`` there."""
    g = 0.0
    for i in range(t.shape[0]):
        ti = s[i] * alpha + t[i]
        ai = min(max(0.5 * ti, 0.0), 1.0)
        t_new[i] = ti
        a_new[i] = ai
        g += ai * (ai - ti)
    return g + (lb + alpha * db)


@njit(fastmath=_FAST, error_model="numpy")
def _frame(A, b, start, warm, tol, feas_tol, max_iter, lam, a, grad, Hw, Mw, Kw):
    """One frame (k, m) into ``lam``, ``a`` and ``grad = b - A a``; returns (code,
    iterations, capacity). Work: ``Hw`` (2, k, k), ``Mw`` (k + 5, m), ``Kw`` (4, k)."""
    k, m = A.shape
    H, L = Hw[0], Hw[1]
    Aw = Mw[:k]
    t, s, t_new, a_new, free = Mw[k], Mw[k + 1], Mw[k + 2], Mw[k + 3], Mw[k + 4]
    d, r, sc, y = Kw[0], Kw[1], Kw[2], Kw[3]
    capacity = 0.0  # max_j sum_i |A_ji| (bounds 0 and 1)
    finite = True
    for p in range(k):
        c = 0.0
        for i in range(m):
            c += abs(A[p, i])
        finite &= c < math.inf  # False for NaN too
        capacity = max(capacity, c)
    if not finite:  # a non-finite A: for the reference, which reports it
        return HANDED_BACK, 0, math.nan
    stop, certify = tol * capacity, feas_tol * capacity
    if warm:
        for p in range(k):
            lam[p] = start[p]
    else:
        # Least-norm start lam0 = 2 (A A^T)^-1 b, as the reference: (A A^T / 2) x = b / 2.
        for i in range(m):
            free[i] = 1.0
        _gram(A, free, H, Aw)
        for p in range(k):
            r[p] = 0.5 * b[p]
        if not _solve(H, r, d, L, sc, y):
            return HANDED_BACK, 0, capacity
        for p in range(k):
            lam[p] = 2.0 * d[p]
    _at(A, lam, t)
    g = 0.0
    for i in range(m):
        a[i] = min(max(0.5 * t[i], 0.0), 1.0)
        g += a[i] * (a[i] - t[i])
    _residual(A, b, a, grad)
    lb = 0.0
    for p in range(k):
        lb += lam[p] * b[p]
    g += lb
    for it in range(max_iter + 1):
        gnorm = 0.0
        for p in range(k):
            gnorm = max(gnorm, abs(grad[p]))
        if gnorm <= stop and not (warm and it == 0):  # a warm start takes one step
            return CONVERGED, it, capacity
        if it > 1:  # the Farkas margin along lam (the reference's farkas_margin, from step 2)
            support, norm = 0.0, 0.0
            for i in range(m):
                support += max(t[i], 0.0)
            for p in range(k):
                norm += lam[p] * lam[p]
            if norm > 0.0 and (lb - support) / math.sqrt(norm) > certify:
                return HANDED_BACK, it, capacity
        if it == max_iter:
            return HANDED_BACK, it, capacity
        # Generalised Hessian (1/2) A_F A_F^T over the strictly free muscles.
        for i in range(m):
            free[i] = 1.0 if (t[i] > 0.0 and t[i] < 2.0) else 0.0
        _gram(A, free, H, Aw)
        if not _solve(H, grad, d, L, sc, y):
            return HANDED_BACK, it, capacity
        _at(A, d, s)
        slope, db = 0.0, 0.0
        for p in range(k):
            slope += grad[p] * d[p]
            db += d[p] * b[p]
        # Armijo backtracking by halving (the reference's _line_search without expansion,
        # which only regularised steps take).
        slack = _ARMIJO_SLACK * (abs(g) + abs(lb))
        alpha = 1.0
        g_new = _dual(t, s, alpha, lb, db, t_new, a_new)
        for _ in range(_MAX_BACKTRACK):
            if not g_new < g + _ARMIJO * alpha * slope - slack:
                break
            alpha *= 0.5
            g_new = _dual(t, s, alpha, lb, db, t_new, a_new)
        for p in range(k):
            lam[p] += alpha * d[p]
        lb += alpha * db
        g = g_new
        for i in range(m):
            t[i] = t_new[i]
            a[i] = a_new[i]
        _residual(A, b, a, grad)
    return HANDED_BACK, max_iter, capacity


@njit(fastmath=_FAST, error_model="numpy")
def solve_frames(
    A,
    b,
    frames,
    start_row,
    tol,
    warm_tol,
    feas_tol,
    max_iter,
    lam,
    a,
    grad,
    code,
    iters,
    capacity,
    kkt,
):
    """Solve the frames ``frames`` of ``A`` (n, k, m), ``b`` (n, k) with bounds 0 and 1,
    writing rows of the outputs (n, ...): multipliers ``lam``, activations ``a``,
    ``grad = b - A a``, codes, iterations, capacities and the natural KKT residual
    ``max_i |a_i - clip(t_i / 2)|`` with ``t = A^T lam`` recomputed from the multipliers (as
    the reference reports it).

    A frame f with ``start_row[f] >= 0`` is warm started from ``lam[start_row[f]]`` and
    solved to ``warm_tol``, and from the least-norm start to ``tol`` if that does not
    converge; the others from the least-norm start to ``tol``. Frames left with code
    :data:`HANDED_BACK` are for the reference."""
    k, m = A.shape[1], A.shape[2]
    Hw, Mw, Kw = np.empty((2, k, k)), np.empty((k + 5, m)), np.empty((4, k))
    t = Mw[k]
    for e in range(frames.shape[0]):
        f = frames[e]
        c, it, cap = HANDED_BACK, 0, 0.0
        for attempt in range(2):  # warm (where a start is given), then cold
            warm = attempt == 0
            if c == CONVERGED or (warm and start_row[f] < 0):
                continue
            c, it, cap = _frame(
                A[f],
                b[f],
                lam[start_row[f]] if warm else lam[f],
                warm,
                warm_tol if warm else tol,
                feas_tol,
                max_iter,
                lam[f],
                a[f],
                grad[f],
                Hw,
                Mw,
                Kw,
            )
        code[f], iters[f], capacity[f] = c, it, cap
        _at(A[f], lam[f], t)
        worst = 0.0
        for i in range(m):
            worst = max(worst, abs(a[f, i] - min(max(0.5 * t[i], 0.0), 1.0)))
        kkt[f] = worst


KERNELS = (_at, _residual, _gram, _solve, _dual, _frame, solve_frames)


#: Why the kernels are not cached on disk, or None when they are.
CACHE_PROBLEM = enable_disk_cache(KERNELS)
