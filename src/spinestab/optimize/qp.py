r"""Exact static-optimisation QP, solved for all frames of a movement at once.

Problem (one per frame ``k``; Zeinali-Davarani et al. 2008, eq. (10) without the stability
constraint):

.. math::

    \min_a \sum_i a_i^2 \quad \text{s.t.} \quad A_k a = b_k, \qquad l_i \le a_i \le u_i,

with ``A_k`` (3, m) the moment per unit activation [N·m], ``b_k`` (3,) the required muscle
moment [N·m] and ``a`` the activations [-] (default bounds ``0 <= a <= 1``). A chain of
joints has three equations per joint: ``A_k`` (k, m) with any k works the same way, the
Newton systems then being k x k (:func:`_solve_sym`; the 3x3 case keeps its closed form).

Method: dual semismooth Newton
------------------------------
With the Lagrangian :math:`a^T a - \lambda^T (A a - b) - \mu_l^T (a - l) - \mu_u^T (u - a)`,
minimising over the box in closed form gives

.. math::

    a(\lambda) = \Pi_{[l, u]}\!\left(\tfrac12 A^T \lambda\right), \qquad
    g(\lambda) = \sum_i \left(a_i^2 - t_i a_i\right) + \lambda^T b, \quad t = A^T \lambda,

a concave, piecewise-quadratic dual with gradient :math:`\nabla g = b - A\,a(\lambda)`, which
is Lipschitz and piecewise linear (semismooth). A generalised Hessian is
:math:`-\tfrac12 A_F A_F^T`, ``F`` the muscles strictly inside their bounds. We maximise ``g``
by the semismooth Newton method (Qi & Sun 1993) with an Armijo backtracking line search on
``g`` (Nocedal & Wright 2006, Alg. 3.1), the globalisation used by Qi & Sun (2006) for the
same dual structure. When ``A_F A_F^T`` is (numerically) singular -- fewer than three free
muscles, or a rank-deficient ``A`` -- it is regularised by ``mu I`` with ``mu`` proportional
to the gradient norm (Li, Fukushima, Qi & Yamashita 2004), which keeps the direction an
ascent direction and the local rate superlinear; since the length of such a step is set by
the regulariser, not by curvature, the line search may also double it (the bracketing
phase of Nocedal & Wright 2006, Alg. 3.5) to cross linear pieces of the dual. Otherwise the
plain Newton step is taken, and it lands exactly on the maximiser of the quadratic piece:
once the free set is the optimal one, the method terminates in one step (finite
termination, as in the dual Newton strategy of Frasch, Sager & Diehl 2015).

For every iterate, ``a(lambda)`` satisfies stationarity and complementarity exactly, with
:math:`\mu_l = \max(0, 2a - A^T\lambda)` and :math:`\mu_u = \max(0, A^T\lambda - 2a)`; the
only KKT condition left is primal feasibility, which is the stopping test. The starting
point is the unconstrained least-norm solution, :math:`\lambda_0 = 2 (A A^T)^{-1} b`, or
given multipliers (``start``, a warm start from a neighbouring frame's solution: once its
free set is the optimal one, a single step finishes). A warm start always takes at least
one step, so that a start already within tolerance is still moved onto the optimum.

Why this method: the dual has only three unknowns per frame whatever the number of muscles,
so a Newton step is a 3x3 solve (closed form here) plus a few (frames x muscles) array
operations, and it vectorises over frames with no loop over muscles. With k equations
(a chain of joints) the step is a k x k solve by the Cholesky factor that the singularity
test computes anyway, in forward and back substitution vectorised over frames. A primal active-set
method (Goldfarb & Idnani 1983) also terminates finitely but adds or drops one bound per
iteration, so its iteration count grows with the number of saturated muscles and its
control flow differs from frame to frame. Frames that have converged are removed from the
working set.

Infeasibility
-------------
If ``b`` lies outside the set of achievable moments :math:`\{A a : l \le a \le u\}`, the
dual is unbounded above and the iterates diverge. This is certified, not inferred from an
iteration cap: a unit direction ``d`` with

.. math::

    d^T b - \sum_i \max(s_i l_i,\ s_i u_i) > \varepsilon_{feas}\, c_k, \qquad s = A^T d,

is a Farkas-type certificate (the left side is a lower bound on the distance from ``b`` to
the achievable set; Nocedal & Wright 2006, Lemma 12.4). It is checked along the current
``lambda`` after iterations 2, 4, 8, 16 and 32 (by then the multipliers of an infeasible
frame diverge along the separating direction, so its margin only grows; most feasible
frames are solved, and a feasible frame never passes the test). Such frames,
and frames that reach ``max_iter``, are then solved as the bounded least-squares problem
:math:`\min \lVert A a - b \rVert_2` within the bounds (BVLS, Stark & Parker 1995, via
:func:`scipy.optimize.lsq_linear`); a frame is INFEASIBLE when that distance exceeds
:math:`\varepsilon_{feas} c_k`. Here
:math:`c_k = \max_j \sum_i |A_{k,ji}| \max(|l_i|, |u_i|)` is the frame's moment capacity
[N·m], the scale of every tolerance.

References
----------
- Zeinali-Davarani S, Hemami H, Barin K, Shirazi-Adl A, Parnianpour M (2008). Dynamic
  stability of spine using stability-based optimization and muscle spindle reflex. IEEE
  Trans Neural Syst Rehabil Eng 16(1):106-118.
- Qi L, Sun J (1993). A nonsmooth version of Newton's method. Math Program 58:353-367.
  doi:10.1007/BF01581275
- Qi H, Sun D (2006). A quadratically convergent Newton method for computing the nearest
  correlation matrix. SIAM J Matrix Anal Appl 28(2):360-385. doi:10.1137/050624509
- Li D-H, Fukushima M, Qi L, Yamashita N (2004). Regularized Newton methods for convex
  minimization problems with singular solutions. Comput Optim Appl 28:131-147.
- Frasch JV, Sager S, Diehl M (2015). A parallel quadratic programming method for dynamic
  optimization problems. Math Program Comput 7:289-329. doi:10.1007/s12532-015-0076-8
- Nocedal J, Wright SJ (2006). Numerical Optimization, 2nd ed. Springer.
  doi:10.1007/978-0-387-40065-5
- Hager WW, Zhang H (2005). A new conjugate gradient method with guaranteed descent and an
  efficient line search. SIAM J Optim 16(1):170-192. doi:10.1137/030601880
- Facchinei F, Pang J-S (2003). Finite-Dimensional Variational Inequalities and
  Complementarity Problems. Springer. doi:10.1007/b97543
- Stark PB, Parker RL (1995). Bounded-variable least-squares: an algorithm and
  applications. Comput Stat 10:129-141.
- Goldfarb D, Idnani A (1983). A numerically stable dual method for solving strictly convex
  quadratic programs. Math Program 27:1-33. doi:10.1007/BF02591962
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.status import STATUS_DTYPE, Status

__all__ = [
    "INFEASIBILITY_TOL",
    "MAX_ITER",
    "BoxQPResult",
    "closest_achievable",
    "farkas_margin",
    "moment_capacity",
    "solve_box_qp",
]

#: Defaults of :func:`solve_box_qp`: the infeasibility test's distance, relative to the
#: moment capacity, and the Newton iterations per frame (the compiled twin and the LMI
#: solver's plain-QP phase use the same).
INFEASIBILITY_TOL = 1e-8
MAX_ITER = 50
#: Armijo sufficient-increase constant (Nocedal & Wright 2006, sec. 3.1: "quite small").
_ARMIJO = 1e-4
#: Halvings of the step before the line search gives up and takes the last trial step.
_MAX_BACKTRACK = 40
#: Doublings of a regularised step at most (2^40 covers any scale of the dual).
_MAX_EXPAND = 40
#: Allowance for rounding in the Armijo test, relative to |g| + |lambda.b|: near the optimum
#: the increase of g is below machine precision (approximate Armijo, Hager & Zhang 2005).
_ARMIJO_SLACK = 1e-13
#: A 3x3 generalised Hessian with det <= this * (product of its diagonal) is treated as
#: singular (Hadamard's inequality bounds the ratio by 1; it is invariant to axis scaling).
_SINGULAR_RATIO = 1e-10
#: Floor on the regulariser relative to h_ref, so that a zero gradient still gives a solve.
_EPS = np.finfo(float).eps
#: Cap on the regulariser, relative to the mean eigenvalue of (1/2) A A^T.
_MAX_REGULARISATION = 1e-3
#: The working set is compacted when fewer than this fraction of its frames are unsolved.
_COMPRESS_FRACTION = 0.75
#: A muscle within this fraction of its range of a bound is reported as saturated.
_SATURATION_RTOL = 1e-9

# Internal outcome codes of the Newton kernel.
_CONVERGED, _CERTIFIED_INFEASIBLE, _NOT_CONVERGED = 0, 1, 2


@dataclass(frozen=True)
class BoxQPResult:
    """Per-frame solution of the static-optimisation QP (arrays are read-only).

    Attributes
    ----------
    a : ndarray, shape (n_frames, n_muscles)
        Activations [-], always within the bounds. OPTIMAL: the minimiser. INFEASIBLE: a
        minimiser of ``||A a - b||`` within the bounds (closest achievable moment).
        NOT_CONVERGED: the last dual iterate ``clip(A^T lambda / 2)``.
    multipliers : ndarray, shape (n_frames, k)
        Lagrange multipliers ``lambda`` of ``A a = b`` [1/(N·m)], sign convention
        ``2 a - A^T lambda - mu_lo + mu_hi = 0``. NaN for INFEASIBLE frames.
    status : ndarray of :class:`~spinestab.status.Status` values, shape (n_frames,)
        OPTIMAL: the KKT conditions hold to ``tol``. INFEASIBLE: no activation within the
        bounds produces ``b``. NOT_CONVERGED: feasible to within ``infeasibility_tol`` but
        not solved to ``tol`` in ``max_iter`` iterations.
    residual : ndarray, shape (n_frames, k)
        ``A a - b`` [N·m].
    kkt_residual : ndarray, shape (n_frames,)
        Natural residual of stationarity and complementarity,
        ``max_i |a_i - clip(a_i - (2 a_i - (A^T lambda)_i) / 2, l_i, u_i)|`` [-] (zero iff
        both hold with the multipliers implied by ``lambda``; Facchinei & Pang 2003,
        Prop. 1.5.8). Primal feasibility is in ``residual``. NaN for INFEASIBLE frames.
    iterations : ndarray of int, shape (n_frames,)
        Newton iterations taken.
    missing_moment : ndarray, shape (n_frames, k)
        ``b - A a`` [N·m] for INFEASIBLE frames (per axis, the moment the muscles cannot
        supply); zero for the other frames.
    saturated_lower, saturated_upper : ndarray of bool, shape (n_frames, n_muscles)
        Muscles at their lower / upper bound.
    capacity : ndarray, shape (n_frames,)
        Moment capacity ``c_k`` [N·m], the scale of the tolerances.
    """

    a: np.ndarray
    multipliers: np.ndarray
    status: np.ndarray
    residual: np.ndarray
    kkt_residual: np.ndarray
    iterations: np.ndarray
    missing_moment: np.ndarray
    saturated_lower: np.ndarray
    saturated_upper: np.ndarray
    capacity: np.ndarray

    def __post_init__(self) -> None:
        for value in vars(self).values():
            value.flags.writeable = False

    @property
    def objective(self) -> np.ndarray:
        """``sum_i a_i^2`` per frame, shape (n_frames,) [-]."""
        return np.einsum("km,km->k", self.a, self.a)

    @property
    def infeasible_frames(self) -> np.ndarray:
        """Indices of the INFEASIBLE frames, shape (n_infeasible,)."""
        return np.flatnonzero(self.status == Status.INFEASIBLE)

    def take(self, rows) -> BoxQPResult:
        """The frames ``rows`` (indices or a mask) of this result."""
        return BoxQPResult(**{name: value[rows] for name, value in vars(self).items()})

    @classmethod
    def merged(cls, n: int, parts) -> BoxQPResult:
        """One result of ``n`` frames from ``parts``, pairs ``(frame indices or slice,
        result of those frames)`` that cover every frame once."""
        fields = {}
        for name in vars(parts[0][1]):
            sample = getattr(parts[0][1], name)
            out = np.empty((n,) + sample.shape[1:], dtype=sample.dtype)
            for index, part in parts:
                out[index] = getattr(part, name)
            fields[name] = out
        return cls(**fields)


def solve_box_qp(
    A: np.ndarray,
    b: np.ndarray,
    *,
    lower: float | np.ndarray = 0.0,
    upper: float | np.ndarray = 1.0,
    tol: float = 1e-11,
    infeasibility_tol: float = INFEASIBILITY_TOL,
    max_iter: int = MAX_ITER,
    start: np.ndarray | None = None,
) -> BoxQPResult:
    """Minimise ``sum(a**2)`` subject to ``A a = b`` and ``lower <= a <= upper``, per frame.

    Parameters
    ----------
    A : array_like, shape (n_frames, k, n_muscles)
        Moment per unit activation about each axis [N·m]: k = 3 for one joint, 3 per
        level for a chain of joints (any k >= 1).
    b : array_like, shape (n_frames, k)
        Required muscle moment [N·m].
    lower, upper : float or array_like, shape (n_muscles,) or (n_frames, n_muscles)
        Activation bounds [-], finite, ``lower <= upper``.
    tol : float
        A frame is OPTIMAL when ``max_j |(A a - b)_j| <= tol * capacity`` [-].
    infeasibility_tol : float
        A frame is INFEASIBLE when the distance from ``b`` to the achievable moments exceeds
        ``infeasibility_tol * capacity`` [-]. Must be >= ``tol``.
    max_iter : int
        Newton iterations per frame, >= 1.
    start : array_like, shape (n_frames, k), optional
        Multipliers to start from (a warm start, e.g. a neighbouring frame's solution) [1/(N·m)];
        finite. Default: the least-norm solution of ``A a = b`` without bounds.

    Returns
    -------
    BoxQPResult
        Per-frame activations, multipliers, status and diagnosis.

    Raises
    ------
    ValueError
        On wrong shapes, non-finite values, ``lower > upper`` or bad tolerances.
    """
    A, b, lo, hi = _validated(A, b, lower, upper)
    if not (0.0 < tol <= infeasibility_tol < 1.0):
        raise ValueError(
            f"need 0 < tol <= infeasibility_tol < 1, got tol={tol!r}, "
            f"infeasibility_tol={infeasibility_tol!r}"
        )
    if int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")

    if start is not None:
        start = np.asarray(start, dtype=float)
        if start.shape != b.shape or not np.all(np.isfinite(start)):
            raise ValueError(f"start must be finite with the shape of b, {b.shape}")
    capacity = moment_capacity(A, lo, hi)
    lam, a, grad, code, iterations = _dual_newton(
        A,
        b,
        lo,
        hi,
        capacity,
        tol=tol,
        feas_tol=infeasibility_tol,
        max_iter=int(max_iter),
        start=start,
    )
    status = np.where(code == _CONVERGED, Status.OPTIMAL, Status.NOT_CONVERGED).astype(STATUS_DTYPE)
    residual = -grad
    lo_full = np.broadcast_to(lo, a.shape)
    hi_full = np.broadcast_to(hi, a.shape)

    # Unconverged frames: certify (in)feasibility by the bounded least-squares distance.
    for k in np.flatnonzero(code != _CONVERGED):
        a_ls = closest_achievable(A[k], b[k], lo_full[k], hi_full[k])
        r_ls = A[k] @ a_ls - b[k]
        if np.linalg.norm(r_ls) > infeasibility_tol * capacity[k]:
            status[k] = Status.INFEASIBLE
            a[k], residual[k], lam[k] = a_ls, r_ls, np.nan

    # Recomputed from lambda rather than reusing the iterate's A^T lambda, so that the
    # measure also sees the drift of the incremental updates.
    t = np.einsum("kjm,kj->km", A, lam)
    # |a - clip(t / 2)| in place: the same arithmetic without its temporaries.
    np.multiply(t, 0.5, out=t)
    np.clip(t, lo, hi, out=t)
    np.subtract(a, t, out=t)
    kkt = np.abs(t, out=t).max(axis=1)
    infeasible = status == Status.INFEASIBLE
    if lo.size == 1 and hi.size == 1:  # bounds shared by every muscle and frame
        lo_full, hi_full = lo.flat[0], hi.flat[0]
    span = _SATURATION_RTOL * (hi_full - lo_full)
    return BoxQPResult(
        a=a,
        multipliers=lam,
        status=status,
        residual=residual,
        kkt_residual=kkt,
        iterations=iterations,
        missing_moment=np.where(infeasible[:, None], -residual, 0.0),
        saturated_lower=a <= lo_full + span,
        saturated_upper=a >= hi_full - span,
        capacity=capacity,
    )


def _validated(A, b, lower, upper):
    """Check shapes and values; return float arrays A, b and bounds of shape (1|n, m)."""
    # C order keeps the batched contractions on contiguous rows of A.
    A = np.ascontiguousarray(A, dtype=float)
    b = np.ascontiguousarray(b, dtype=float)
    if A.ndim != 3 or A.shape[1] < 1:
        raise ValueError(
            f"A must have shape (n_frames, n_equations, n_muscles), got {A.shape}; "
            "for a single frame pass A[None]"
        )
    n, k, m = A.shape
    if b.shape != (n, k):
        raise ValueError(f"b must have shape (n_frames, n_equations) = {(n, k)}, got {b.shape}")
    bounds = []
    for name, value in (("lower", lower), ("upper", upper)):
        v = np.asarray(value, dtype=float)
        if v.ndim == 0:
            v = v.reshape(1, 1)
        elif v.shape == (m,):
            v = v[None, :]
        elif v.shape != (n, m):
            raise ValueError(
                f"{name} must be a scalar or have shape (n_muscles,) = ({m},) or "
                f"(n_frames, n_muscles) = {(n, m)}, got {v.shape}"
            )
        bounds.append(v)
    for name, v in (("A", A), ("b", b), ("lower", bounds[0]), ("upper", bounds[1])):
        if not np.all(np.isfinite(v)):
            bad = np.argwhere(~np.isfinite(v))[0]
            raise ValueError(f"{name} must be finite, got {v[tuple(bad)]!r} at index {bad}")
    lo, hi = bounds
    crossed = np.broadcast_to(lo > hi, (n, m))
    if crossed.any():
        k, i = np.argwhere(crossed)[0]
        lo_ki, hi_ki = np.broadcast_to(lo, (n, m))[k, i], np.broadcast_to(hi, (n, m))[k, i]
        raise ValueError(
            f"lower must be <= upper: frame {k}, muscle {i} has lower={lo_ki!r} > upper={hi_ki!r}"
        )
    return A, b, lo, hi


def moment_capacity(A, lo, hi):
    """Moment capacity per frame, ``max_j sum_i |A_ji| max(|l_i|, |u_i|)``, shape (n,) [N·m]."""
    reach = np.maximum(np.abs(lo), np.abs(hi))
    if reach.size == 1:
        return row_max(np.einsum("kjm->kj", np.abs(A))) * reach[0, 0]
    return row_max(
        np.matmul(np.abs(A), np.broadcast_to(reach, (A.shape[0], A.shape[2]))[..., None])[..., 0]
    )


def row_max(x: np.ndarray) -> np.ndarray:
    """``x.max(axis=1)`` of an (n, k) array, the same values (NaN propagates alike): for a
    few columns, column by column, a tenth of the time of numpy's reduction over a short
    last axis (which pays per row: 37 against 4.5 us for 1001 frames of three moments)."""
    if x.shape[1] > 16 or x.shape[1] == 0:
        return x.max(axis=1)
    out = x[:, 0].copy()
    for j in range(1, x.shape[1]):
        np.maximum(out, x[:, j], out=out)
    return out


def _dual_newton(A, b, lo, hi, capacity, *, tol, feas_tol, max_iter, start=None):
    """Semismooth Newton ascent on the dual, vectorised over frames (see module docstring).

    Returns ``lam`` (n, k), ``a`` (n, m), ``b - A a`` (n, k), an outcome code (n,) and the
    iterations (n,).
    """
    n, k, m = A.shape
    lam_out, a_out, grad_out = np.empty((n, k)), np.empty((n, m)), np.empty((n, k))
    # Three equations (one joint) keep the closed-form 3x3 solve; other counts (a chain of
    # joints) use the batched factorisation of :func:`_solve_sym`.
    solve = _solve_sym3 if k == 3 else _solve_sym
    code_out = np.full(n, _NOT_CONVERGED, dtype=np.int8)
    it_out = np.zeros(n, dtype=np.int64)
    if lo.shape[0] > 1 or hi.shape[0] > 1:
        lo, hi = np.broadcast_to(lo, (n, m)), np.broadcast_to(hi, (n, m))

    # One joint: the six distinct products (1/2) A_i A_j per muscle, once, so that every
    # generalised Hessian (1/2) A_F A_F^T is one matrix-vector product with the free set
    # (a quarter of the batched matrix product's time, which pays a call per frame).
    P = _half_products3(A) if k == 3 else None
    if P is not None:
        G = np.einsum("kpm->kp", P)  # (1/2) A A^T, packed
        h_ref = (G[:, 0] + G[:, 3] + G[:, 5]) / k
    elif start is None:
        G = 0.5 * np.matmul(A, A.transpose(0, 2, 1))
        h_ref = np.trace(G, axis1=1, axis2=2) / k
    else:
        h_ref = np.einsum("kjm,kjm->k", A, A) / (2.0 * k)  # the same trace, without G
    # h_ref: the mean eigenvalue of (1/2) A A^T, the unit of the regulariser [(N·m)^2]. An
    # all-zero A gets 1 so that directions stay finite (any scale works there).
    h_ref[h_ref <= 0.0] = 1.0
    cap = np.where(capacity > 0.0, capacity, 1.0)
    stop, certify = tol * capacity, feas_tol * capacity

    if start is None:
        # Least-norm solution of A a = b without bounds, lam0 = 2 (A A^T)^-1 b.
        lam = 2.0 * solve(G, 0.5 * b, h_ref, row_max(np.abs(b)) / cap)[0]
    else:
        lam = start.copy()
    t = np.einsum("kjm,kj->km", A, lam)
    a = np.clip(0.5 * t, lo, hi)
    grad = b - np.einsum("kjm,km->kj", A, a)
    lb = np.einsum("kj,kj->k", lam, b)
    g = np.einsum("km,km->k", a, a - t) + lb

    idx = np.arange(n)
    live = np.ones(n, dtype=bool)  # frames of the working set still being solved
    for it in range(max_iter + 1):
        gnorm = row_max(np.abs(grad))
        code = np.where(gnorm <= stop, _CONVERGED, -1).astype(np.int8)
        if it == 0 and start is not None:
            # A warm start takes at least one Newton step: within tolerance of a
            # neighbour's optimum is not the optimum, the step lands on it.
            code[:] = -1
        if it > 1 and it & (it - 1) == 0:
            # The Farkas test of the frames still unsolved only (row by row: the same numbers),
            # after steps 2, 4, 8, 16 and 32: a feasible frame mostly finishes in two (the
            # test of all of them after the first cost 15 % of the solve) and never passes
            # it, and an infeasible frame's multipliers diverge along the separating
            # direction, so its margin only grows: a later test certifies it a few steps
            # later (testing after every step cost a tenth of the paper task's solve).
            open_ = np.flatnonzero(code < 0)
            if open_.size:
                margin = farkas_margin(lam[open_], t[open_], lb[open_], *_rows(open_, lo, hi))
                code[open_[margin > certify[open_]]] = _CERTIFIED_INFEASIBLE
        if it == max_iter:
            code[code < 0] = _NOT_CONVERGED
        done = (code >= 0) & live
        if done.any():
            j = idx[done]
            lam_out[j], a_out[j], grad_out[j] = lam[done], a[done], grad[done]
            code_out[j], it_out[j] = code[done], it
            live &= ~done
            n_live = np.count_nonzero(live)
            if n_live == 0:
                break
            # Copying the working set costs about one Newton step; do it when it pays.
            if n_live < _COMPRESS_FRACTION * idx.size:
                idx, A, b, lam, t, a, grad, g, lb, gnorm, h_ref, cap, stop, certify = (
                    x[live]
                    for x in (idx, A, b, lam, t, a, grad, g, lb, gnorm, h_ref, cap, stop, certify)
                )
                if P is not None:
                    P = P[live]
                if lo.shape[0] > 1:
                    lo, hi = lo[live], hi[live]
                live = np.ones(idx.size, dtype=bool)

        # Generalised Hessian of -g: (1/2) A_F A_F^T over the strictly free muscles.
        free = (t > 2.0 * lo) & (t < 2.0 * hi)
        if P is not None:
            # Every frame of the working set (at least 3/4 of them live): cheaper than
            # gathering the live frames' products. Row by row the same numbers.
            H = np.matmul(P, free.astype(float)[:, :, None])[:, :, 0]
        if live.all():
            if P is None:
                H = 0.5 * np.matmul(A * free[:, None, :], A.transpose(0, 2, 1))
            d, regularised = solve(H, grad, h_ref, gnorm / cap)
        else:
            # Finished frames still in the working set stay put (d = 0): the Newton system
            # of the others only, row by row the same numbers.
            j = np.flatnonzero(live)
            if P is None:
                Aj = A[j]
                H = 0.5 * np.matmul(Aj * free[j, None, :], Aj.transpose(0, 2, 1))
            else:
                H = H[j]
            d, regularised = np.zeros_like(grad), np.zeros(live.size, dtype=bool)
            d[j], regularised[j] = solve(H, grad[j], h_ref[j], gnorm[j] / cap[j])
        s = np.einsum("kjm,kj->km", A, d)
        slope = np.einsum("kj,kj->k", grad, d)
        lam, t, a, g, lb = _line_search(lam, t, g, lb, d, s, slope, b, lo, hi, regularised)
        grad = b - np.einsum("kjm,km->kj", A, a)
    return lam_out, a_out, grad_out, code_out, it_out


def _half_products3(A):
    """``(1/2) A_i A_j`` per frame and muscle for the six pairs ``i <= j`` of three rows, in
    the packed order 00, 01, 02, 11, 12, 22: shape (n, 6, m)."""
    # Gathered rows are contiguous: the products then run over whole frames, not row by row
    # (48 muscles per row, where numpy's per-row overhead is most of the work).
    P = np.take(A, _PAIR_ROWS3[0], axis=1)
    P *= 0.5  # exact: a power of two
    P *= np.take(A, _PAIR_ROWS3[1], axis=1)
    return P


#: The packed order of a symmetric 3x3 matrix's distinct entries: rows i and columns j.
_PAIR_ROWS3 = (np.array([0, 0, 0, 1, 1, 2]), np.array([0, 1, 2, 1, 2, 2]))


def _solve_sym3(H, r, h_ref, rel_grad):
    """Newton direction ``(H + mu I)^-1 r`` for stacks of symmetric PSD 3x3 matrices.

    Returns the directions (n, 3) and where ``mu > 0`` (n,) bool.

    ``H`` (n, 6), packed (00, 01, 02, 11, 12, 22), ``r`` (n, 3). Where ``H`` is
    well-conditioned, ``mu = 0`` (the exact step) and the adjugate formula is used. Where it
    is singular, ``mu = h_ref * min(1e-3, rel_grad)``, a regulariser that vanishes with the
    gradient (Li et al. 2004), and the solve goes through an eigendecomposition: the
    adjugate would cancel catastrophically.
    """
    h00, h01, h02, h11, h12, h22 = H.T
    c00 = h11 * h22 - h12 * h12
    c01 = h02 * h12 - h01 * h22
    c02 = h01 * h12 - h02 * h11
    c11 = h00 * h22 - h02 * h02
    c12 = h01 * h02 - h00 * h12
    c22 = h00 * h11 - h01 * h01
    det = h00 * c00 + h01 * c01 + h02 * c02
    singular = det <= _SINGULAR_RATIO * (h00 * h11 * h22)
    inv_det = 1.0 / np.where(singular, 1.0, det)
    r0, r1, r2 = r[:, 0], r[:, 1], r[:, 2]
    d = np.stack(
        (
            (c00 * r0 + c01 * r1 + c02 * r2) * inv_det,
            (c01 * r0 + c11 * r1 + c12 * r2) * inv_det,
            (c02 * r0 + c12 * r1 + c22 * r2) * inv_det,
        ),
        axis=1,
    )
    if singular.any():
        j = np.flatnonzero(singular)
        w, V = np.linalg.eigh(H[j][:, _UNPACK3])
        mu = h_ref[j] * np.maximum(np.minimum(_MAX_REGULARISATION, rel_grad[j]), _EPS)
        coeff = np.einsum("kab,ka->kb", V, r[j]) / (np.maximum(w, 0.0) + mu[:, None])
        d[j] = np.einsum("kab,kb->ka", V, coeff)
    return d, singular


#: Indices of the packed entries in the full symmetric 3x3 matrix.
_UNPACK3 = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])


def _solve_sym(H, r, h_ref, rel_grad):
    """:func:`_solve_sym3` for stacks of k x k matrices (any k): the same regularisation rule.

    Singularity is judged on the unit-diagonal scaled matrix by its smallest squared
    Cholesky pivot (a Schur complement: zero exactly when the matrix is singular), against
    ``_SINGULAR_RATIO``. For k = 3 the closed form tests the determinant, the product of
    the three squared pivots; for larger k that product shrinks geometrically with k for
    regular matrices, so the smallest pivot is the test that keeps its meaning. The
    factorisation is taken of the scaled matrix plus ``_EPS I`` so that it exists for every
    positive semidefinite frame (a failure would stop the whole batch); the regular frames
    are then solved exactly, the singular ones through the eigenvalue solve with ``mu > 0``.
    """
    k = H.shape[1]
    diag = np.einsum("nii->ni", H)
    scale = 1.0 / np.sqrt(np.where(diag > 0.0, diag, 1.0))
    Hs = H * scale[:, :, None] * scale[:, None, :]
    try:
        L = np.linalg.cholesky(Hs + _EPS * np.eye(k))
        pivots = np.einsum("nii->ni", L)
        singular = ~(np.min(pivots**2, axis=1) > _SINGULAR_RATIO) | np.any(diag <= 0.0, axis=1)
    except np.linalg.LinAlgError:  # not positive semidefinite to rounding: all regularised
        singular = np.ones(H.shape[0], dtype=bool)
    d = np.zeros_like(r)
    good = np.flatnonzero(~singular)
    if good.size:
        # The regular frames' factor (of Hs + eps I: a relative change of eps, below the
        # rounding of Hs itself) solves by forward and back substitution.
        Lg = L if good.size == L.shape[0] else L[good]
        d[good] = _cholesky_solve(Lg, r[good] * scale[good]) * scale[good]
    if singular.any():
        j = np.flatnonzero(singular)
        w, V = np.linalg.eigh(H[j])
        mu = h_ref[j] * np.maximum(np.minimum(_MAX_REGULARISATION, rel_grad[j]), _EPS)
        coeff = np.einsum("kab,ka->kb", V, r[j]) / (np.maximum(w, 0.0) + mu[:, None])
        d[j] = np.einsum("kab,kb->ka", V, coeff)
    return d, singular


def _cholesky_solve(L, r):
    """``x`` with ``L L^T x = r`` for stacks of lower-triangular ``L`` (n, k, k), ``r`` (n, k):
    forward then back substitution, one column at a time for all frames."""
    k = L.shape[1]
    y = np.empty_like(r)
    for i in range(k):
        y[:, i] = (r[:, i] - np.einsum("nj,nj->n", L[:, i, :i], y[:, :i])) / L[:, i, i]
    x = np.empty_like(r)
    for i in range(k - 1, -1, -1):
        x[:, i] = (y[:, i] - np.einsum("nj,nj->n", L[:, i + 1 :, i], x[:, i + 1 :])) / L[:, i, i]
    return x


def _line_search(lam, t, g, lb, d, s, slope, b, lo, hi, expand):
    """Armijo line search on the dual value along ``d`` (``s = A^T d``), per frame.

    Frames whose full step fails backtrack by halving (Nocedal & Wright 2006, Alg. 3.1).
    Frames in ``expand`` (regularised steps, whose length is set by the regulariser rather
    than by curvature) that accept the full step keep doubling it while the dual still
    rises at the Armijo rate, the bracketing phase of N&W Alg. 3.5; this crosses linear
    pieces of the dual in a few trials. Returns the accepted ``lam, t, a, g, lambda.b``.
    Only frames that need it are evaluated again, so the usual case costs one evaluation.
    """
    db = np.einsum("kj,kj->k", d, b)
    t_new, a_new, g_new, lb_new = _dual_at(t, s, lb, db, 1.0, lo, hi)
    alpha = np.ones(t.shape[0])
    slack = _ARMIJO_SLACK * (np.abs(g) + np.abs(lb))
    bad = np.flatnonzero(g_new < g + _ARMIJO * slope - slack)
    full = bad.size == 0 and not expand.any()  # every frame takes the full step: lam + d
    for _ in range(_MAX_BACKTRACK):
        if bad.size == 0:
            break
        alpha[bad] *= 0.5
        trial = _dual_at(t[bad], s[bad], lb[bad], db[bad], alpha[bad, None], *_rows(bad, lo, hi))
        t_new[bad], a_new[bad], g_new[bad], lb_new[bad] = trial
        bad = bad[trial[2] < g[bad] + _ARMIJO * alpha[bad] * slope[bad] - slack[bad]]
    grow = np.flatnonzero(expand & (alpha == 1.0)) if expand.any() else bad[:0]
    for _ in range(_MAX_EXPAND):
        if grow.size == 0:
            break
        step = 2.0 * alpha[grow]
        trial = _dual_at(t[grow], s[grow], lb[grow], db[grow], step[:, None], *_rows(grow, lo, hi))
        # A rise within rounding is no evidence of a linear piece: demand more than slack.
        gain = _ARMIJO * (step - alpha[grow]) * slope[grow] + slack[grow]
        better = trial[2] >= g_new[grow] + gain
        grow, step = grow[better], step[better]
        alpha[grow] = step
        t_new[grow], a_new[grow], g_new[grow], lb_new[grow] = (x[better] for x in trial)
    return (lam + d if full else lam + alpha[:, None] * d), t_new, a_new, g_new, lb_new


def _rows(rows, lo, hi):
    """Bounds of the frames ``rows`` (bounds shared by all frames pass through)."""
    return (lo, hi) if lo.shape[0] == 1 else (lo[rows], hi[rows])


def _dual_at(t, s, lb, db, alpha, lo, hi):
    """``t, a, g, lambda.b`` at ``lambda + alpha d``: ``g = sum(a^2 - t a) + lambda.b``.

    In place where it is the same arithmetic (``t + alpha s``, ``clip(t / 2)``), so that
    each trial allocates three (frames x muscles) arrays rather than five."""
    if isinstance(alpha, float) and alpha == 1.0:  # the full step: the same sums
        t_new, lb_new = np.add(t, s), lb + db
    else:
        t_new = np.multiply(s, alpha)
        t_new += t
        lb_new = lb + np.ravel(alpha) * db
    a_new = np.multiply(t_new, 0.5)
    np.clip(a_new, lo, hi, out=a_new)
    diff = np.subtract(a_new, t_new)
    return t_new, a_new, np.einsum("km,km->k", a_new, diff) + lb_new, lb_new


def farkas_margin(lam, t, lb, lo, hi):
    """``(d.b - max_{a in box} d.A a)`` for ``d = lam / |lam|``, shape (n,) [N·m].

    Positive means ``b`` is strictly separated from the achievable moments; the margin is
    a lower bound on their distance (Nocedal & Wright 2006, Lemma 12.4).
    """
    if lo.size == 1 and hi.size == 1 and lo.flat[0] == 0.0:
        # max(0 t, hi t) = max(hi t, 0), one temporary (the default bounds 0 <= a <= 1)
        scaled = np.multiply(t, hi.flat[0])
        support = np.maximum(scaled, 0.0, out=scaled).sum(axis=1)
    else:
        support = np.maximum(t * lo, t * hi).sum(axis=1)
    norm = np.sqrt(np.einsum("kj,kj->k", lam, lam))
    return np.divide(lb - support, norm, out=np.full(norm.shape, -np.inf), where=norm > 0.0)


def closest_achievable(A_k, b_k, lo_k, hi_k):
    """Activations within the bounds minimising ``|A_k a - b_k|`` (BVLS), shape (m,).

    Muscles with ``lo == hi`` are fixed first, since BVLS needs ``lo < hi``.
    """
    # Imported here, for the frames that need it: scipy.optimize takes about 0.35 s to
    # import, a share of every command's start.
    from scipy.optimize import lsq_linear

    a = lo_k.copy()
    movable = hi_k > lo_k
    if movable.any():
        target = b_k - A_k[:, ~movable] @ lo_k[~movable]
        fit = lsq_linear(
            A_k[:, movable], target, bounds=(lo_k[movable], hi_k[movable]), method="bvls"
        )
        a[movable] = np.clip(fit.x, lo_k[movable], hi_k[movable])
    return a
