r"""Stability-constrained static optimisation: a small SDP per frame, solved through its dual.

Problem
-------
With the desired kinematics fixed, muscle force, stiffness and damping are affine in the
activations ``a`` (see the paper notes, §6), so the energy stability criterion is a 3x3 linear
matrix inequality (LMI). Per frame we solve

.. math::

    \min_a \; \sum_i a_i^2 \quad \text{s.t.} \quad A a = b,\quad l \le a \le u,\quad
    K(a) = S_0 + \sum_i a_i S_i \succeq \mu I \quad
    [\,D(a) = T_0 + \sum_i a_i T_i \succeq \nu I\,].

Method: Lagrange dual + log-det barrier, damped (semismooth) Newton
--------------------------------------------------------------------
With multipliers :math:`\lambda \in \mathbb{R}^3` (equality) and :math:`Z \succeq 0` (each LMI)
the Lagrangian is separable in the muscles, so its minimiser over the box is explicit,

.. math::

    a_i(\lambda, Z) = \operatorname{clip}\big((A^T\lambda)_i + \langle S_i, Z\rangle,
    2l_i, 2u_i\big)/2,

and the dual function :math:`g(\lambda, Z) = L(a(\lambda,Z), \lambda, Z)` is concave,
continuously differentiable and piecewise quadratic in only 9 variables (15 with damping),
whatever the number of muscles (Boyd & Vandenberghe 2004, *Convex Optimization*, §5.1-5.3).
We maximise :math:`g + \tau \log\det Z` for a decreasing barrier weight :math:`\tau`
(dual barrier path following; Vandenberghe & Boyd 1996, "Semidefinite programming",
SIAM Rev. 38:49, doi:10.1137/1038003) with damped Newton steps that use the generalised
Hessian :math:`-\tfrac12 G^T \mathrm{diag}(\text{free}) G` of the clipped part (semismooth
Newton; Qi & Sun 1993, doi:10.1007/BF01581275) plus the barrier Hessian
:math:`\tau Z^{-1} \otimes_s Z^{-1}`, an Armijo back-tracking line search and a step cap that
keeps :math:`Z \succ 0` (Nocedal & Wright 2006, *Numerical Optimization*, §3.1, §19.2).

Why this method: each Newton system is 9x9 (or 15x15) instead of the ~50x50 KKT system of a
primal interior point, the iteration is vectorised over frames, and every iterate carries its
own certificate:

* weak duality: :math:`g(\lambda, Z) \le p^\star` for every :math:`\lambda` and
  :math:`Z \succeq 0`, so ``duality_gap = objective - dual_objective`` bounds the
  sub-optimality of the returned activations;
* on the central path :math:`K(a) - \mu I = \tau Z^{-1} \succ 0`, so the returned activations
  satisfy the LMI strictly, and the equality residual is the dual gradient, driven to zero;
* a dual value above :math:`\sum_i \max(l_i^2, u_i^2)` (an upper bound on the objective of
  any feasible point) proves infeasibility.

Sizes: the single-joint problem has 3 moment equations and 3x3 LMIs (the figures above);
the solver takes any number k of equations and any LMI size d (all blocks the same size),
e.g. the lumbar chain's 15 equations and 15x15 Hessian: the dual then has
k + d(d+1)/2 variables per block, and the 3x3 case runs the same arithmetic as before.
Above 3x3 the Newton system (135 x 135 for the chain) is formed frame by frame from the
rows of the free muscles only (a quarter of the chain's fascicles on its barrier path) and
one triangle (BLAS dsyrk), and solved by Cholesky (LAPACK dposv).

The plain QP (no LMI, :math:`Z = 0`) is solved first by the same Newton iteration; when its
solution already satisfies the LMI it is returned as it is (with :math:`Z = 0`), which is the
common case away from upright postures and costs a few 3x3 Newton steps.

What keeps the barrier phase short:

* an LMI that the plain solution meets is left out until the solution of the others violates
  it (then the frame is solved again with all of them): its multiplier would only shrink
  towards zero, and with it out the Newton system is 9x9 instead of 15x15;
* after each decrease of :math:`\tau` the step is the predictor, the tangent of the central
  path, computed from the same factorisation as the Newton step; a plain Newton step for the
  new weight overshoots the inactive directions of :math:`Z` and is cut back by the line
  search, costing two or three steps per decrease;
* the step length maximises the barrier function along the step (element-wise on the
  frames x muscles arrays, no matrix product), instead of halving from 1;
* with ``chain=True`` (consecutive frames of a movement) every 16th frame is solved first and
  the others start from their nearest solved frame; the patterns of violated LMIs are
  solved in order of how many they hold, and a pattern of too few frames to chain (the
  paper's task at 1 kHz: one frame where both LMIs bind) starts from the nearest frame
  solved before it (8 Newton steps instead of 16).

On the paper's movement (1001 frames, 447 of them in the barrier phase) this takes about 8
Newton steps per barrier frame, from 24.

Where one 3 x 3 LMI is active, the barrier stops at a duality gap of 1e-4 and
:mod:`spinestab.optimize.lmi_polish` finishes the frame: two Newton steps on the optimality
conditions of the rank-one face (a simple smallest eigenvalue at the margin,
:math:`Z = z\,v v^\mathsf{T}`) reach them to rounding, so the optimum is exact rather than
within the barrier's tolerance, in about half the barrier's steps (3 instead of 8 on the
paper's movement). The polished point must pass the barrier's own certificate test at the
requested tolerance; a frame that does not (two eigenvalues at the margin, a free set that
changes on the way) is solved by the barrier at that tolerance from its start, and frames
with two active LMIs are never polished. With ``chain=True`` only every 16th frame takes the
barrier before its polish; the others go to the polish straight from the nearest of those
(a neighbour's optimum is nearer to a frame's optimum than the barrier's point at a gap of
1e-4), and the barrier takes the frames whose polish is rejected there (on the paper's task
93 of 421, mostly a muscle reaching a bound between the two frames, which the polish's fixed
free set cannot follow). A barrier started from a neighbour that has not converged in
``_SEEDED_MAX_ITER`` steps (a neighbour far away in time, whose optimum lies near the
boundary of this frame's cone) starts again from the frame's cold start.

Infeasible frames
-----------------
When no activation in the box satisfies both :math:`Aa = b` and the LMI, the frame is
``INFEASIBLE`` and ``best_margin`` holds :math:`t^\star = \max\{t : K(a) \succeq tI, Aa = b,
l \le a \le u\}`, with the activations achieving it in ``a``. This max-margin SDP has a linear
objective (its dual is not strongly concave), so it is solved by the primal form of the same
machinery: a log-det/log barrier on ``(a, t)`` with infeasible-start equality-constrained
Newton steps (Boyd & Vandenberghe 2004, §10.3 and §11.3), started next to the plain QP's
solution (which meets the moment equations in the box). It also runs on a frame the
barrier did not finish; there only a converged best margin below the requirement makes the
frame ``INFEASIBLE``; one that stopped at its iteration limit is a lower bound (the margin
its activations achieve), reported with the frame ``NOT_CONVERGED``. When even
:math:`Aa = b` cannot be met in the box (proved in the plain QP phase by a dual value above
the objective's bound or, for a moment just out of reach, by Farkas' lemma as in
:func:`spinestab.optimize.qp.solve_box_qp`) the status is ``EQUALITY_INFEASIBLE`` and ``a``
is the box-constrained least-squares activation (smallest moment error).

The generic reference, SLSQP (Kraft 1988) on the eigenvalue constraint of the paper, is
:func:`spinestab.optimize.slsqp.solve_eigenvalue_slsqp`.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from spinestab.optimize.lmi_polish import POLISH_STEPS, polish_rank_one
from spinestab.optimize.qp import (
    INFEASIBILITY_TOL,
    closest_achievable,
    farkas_margin,
    moment_capacity,
)
from spinestab.status import STATUS_DTYPE, Status

__all__ = [
    "LMIMultipliers",
    "LMIQPResult",
    "solve_lmi_qp",
]

# svec: symmetric d x d <-> R^(d(d+1)/2) with sqrt(2) on off-diagonals, so
# <X, Y> = svec(X) . svec(Y): the diagonal first, then the upper triangle row by row
# (for d = 3: (0,0) (1,1) (2,2) (0,1) (0,2) (1,2)).


@functools.cache
def _sv(d: int):
    """Index tables of svec for d x d matrices: rows I, columns J, weights W, and the flat
    indices of the two triangles."""
    iu, ju = np.triu_indices(d, 1)
    I = np.concatenate([np.arange(d), iu])
    J = np.concatenate([np.arange(d), ju])
    W = np.concatenate([np.ones(d), np.full(iu.size, np.sqrt(2.0))])
    return I, J, W, d * I + J, d * J + I


@functools.cache
def _sv_dim(n_sv: int) -> int:
    """d with d(d+1)/2 = n_sv."""
    d = int(round((np.sqrt(8 * n_sv + 1) - 1) / 2))
    if d * (d + 1) // 2 != n_sv:
        raise ValueError(f"{n_sv} is not the length of an svec")
    return d


_SV_I, _SV_J, _SV_W, _, _ = _sv(3)


def _svec(X: np.ndarray) -> np.ndarray:
    I, J, W, _, _ = _sv(X.shape[-1])
    return X[..., I, J] * W


def _smat(v: np.ndarray) -> np.ndarray:
    d = _sv_dim(v.shape[-1])
    I, J, W, _, _ = _sv(d)
    X = np.zeros(v.shape[:-1] + (d, d))
    X[..., I, J] = v / W
    X[..., J, I] = v / W
    return X


@dataclasses.dataclass(frozen=True)
class LMIMultipliers:
    """Lagrange multipliers of the stability-constrained QP, per frame.

    Attributes
    ----------
    equality : ndarray, shape (n_frames, k)
        Multiplier of ``A a = b``. [1/(N·m)]
    stiffness : ndarray, shape (n_frames, d, d)
        PSD multiplier of ``K(a) ⪰ μ I``; zero when the LMI is inactive. [rad/(N·m)]
    damping : ndarray, shape (n_frames, d, d) or None
        PSD multiplier of ``D(a) ⪰ ν I``. [rad/(N·m·s)]
    """

    equality: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray | None


@dataclasses.dataclass(frozen=True)
class LMIQPResult:
    """Result of :func:`solve_lmi_qp`; every array has the frame axis first.

    Attributes
    ----------
    a : ndarray, shape (n_frames, n_muscles)
        Activations [-]. For ``INFEASIBLE`` frames: the activations that achieve
        ``best_margin``; for ``EQUALITY_INFEASIBLE`` frames: the box-constrained
        least-squares activations (smallest moment error).
    status : ndarray of :class:`~spinestab.status.Status` values, shape (n_frames,)
        OPTIMAL: certificate met (duality gap, equality residual and LMI within ``tol``).
        INFEASIBLE: ``A a = b`` is attainable in the box, but not with the required
        margin(s). EQUALITY_INFEASIBLE: no activation in the box produces the required
        moment. NOT_CONVERGED: iteration limit reached before the certificate was met.
    objective : ndarray, shape (n_frames,)
        ``sum(a**2)`` at the returned ``a`` [-].
    dual_objective : ndarray, shape (n_frames,)
        Dual function value, a lower bound on the optimum [-] (NaN where not applicable).
    duality_gap : ndarray, shape (n_frames,)
        ``objective - dual_objective`` [-] (NaN for infeasible frames).
    equality_residual : ndarray, shape (n_frames, k)
        ``A a - b``. [N·m]
    lmi_min_eigenvalue : ndarray, shape (n_frames,)
        Smallest eigenvalue of ``S0 + sum_i a_i S_i`` at the returned ``a``. [N·m/rad]
    damping_min_eigenvalue : ndarray, shape (n_frames,) or None
        Smallest eigenvalue of ``T0 + sum_i a_i T_i``. [N·m·s/rad]
    multipliers : LMIMultipliers
    iterations : ndarray, shape (n_frames,)
        Newton iterations (QP phase + barrier phase).
    best_margin : ndarray, shape (n_frames,)
        For ``INFEASIBLE`` frames, the largest ``t`` with ``K(a) ⪰ t I``, ``A a = b`` in the
        box [N·m/rad]; for ``NOT_CONVERGED`` frames that violated an LMI at the start, the
        ``t`` the max-margin search reached (a lower bound on the largest); NaN elsewhere.
    best_damping_margin : ndarray, shape (n_frames,) or None
        The same for the damping LMI alone [N·m·s/rad]. If both best margins exceed the
        required ones on an ``INFEASIBLE`` frame, the two LMIs conflict with each other.
    """

    a: np.ndarray
    status: np.ndarray
    objective: np.ndarray
    dual_objective: np.ndarray
    duality_gap: np.ndarray
    equality_residual: np.ndarray
    lmi_min_eigenvalue: np.ndarray
    damping_min_eigenvalue: np.ndarray | None
    multipliers: LMIMultipliers
    iterations: np.ndarray
    best_margin: np.ndarray
    best_damping_margin: np.ndarray | None


# --------------------------------------------------------------------------------------
# Batched dual Newton kernel
# --------------------------------------------------------------------------------------


def _dual_eval(G, h, lo, hi, y):
    """c = G y, a = clip(c/2), dual value g(y) (without barrier)."""
    c = np.matmul(G, y[:, :, None])[:, :, 0]
    a = np.minimum(np.maximum(0.5 * c, lo), hi)  # clip, without np.clip's overhead
    g = np.einsum("nm,nm->n", a, a - c) + np.einsum("np,np->n", h, y)
    return c, a, g


@functools.cache
def _kr(d: int):
    """Flat index grids (into a d x d matrix) for the symmetric Kronecker product in svec
    coordinates, s x s with s = d(d+1)/2 each, and its weights."""
    I, J, W, _, _ = _sv(d)
    KI, KK = np.meshgrid(I, I, indexing="ij")
    KJ, KL = np.meshgrid(J, J, indexing="ij")
    return d * KI + KK, d * KJ + KL, d * KI + KL, d * KJ + KK, 0.5 * np.outer(W, W)


def _skron(Zi):
    """Matrix of X -> Zi X Zi in svec coordinates, (n, s, s) with s = d(d+1)/2: the log-det
    Hessian (one flat gather per factor: indexing the two trailing axes at once is several
    times slower on 15 x 15 blocks)."""
    n, d = Zi.shape[0], Zi.shape[-1]
    ik, jl, il, jk, KW = _kr(d)
    flat = Zi.reshape(n, d * d)
    s = ik.shape[0]

    def take(idx):
        return np.take(flat, idx.ravel(), axis=1).reshape(n, s, s)

    return KW * (take(ik) * take(jl) + take(il) * take(jk))


def _det3(v):
    """Determinant of smat(v) for v (n, 6); cheap log-det once Z is known to stay PD."""
    x00, x11, x22 = v[:, 0], v[:, 1], v[:, 2]
    x01, x02, x12 = v[:, 3] / _SV_W[3], v[:, 4] / _SV_W[4], v[:, 5] / _SV_W[5]
    return (
        x00 * (x11 * x22 - x12**2) - x01 * (x01 * x22 - x12 * x02) + x02 * (x01 * x12 - x11 * x02)
    )


def _newton_direction(Gr, c, lor, hir, yr, taur, grad, n_blocks, tau_min, dims):
    """Step d (n, p) for g + tau log det, its decrement, the barrier weights for the line
    search and, per LMI block, the eigenvalues mu (n, n_blocks, d) of Z^-1/2 dZ Z^-1/2
    (log det along the step: sum log(1 + alpha mu)).

    Where the point is centred for the current weight (scale-free Newton decrement
    ``grad . d <= centre tau``) the weight drops to ``shrink tau`` and the step becomes the
    predictor: the tangent of the central path, the new weight in the gradient and the old in
    the curvature (Nesterov & Nemirovskii 1994, §3.2; Boyd & Vandenberghe 2004, §11.3). On the
    path the multiplier of each slack direction of an LMI scales with tau
    (K(a) - mu I = tau Z^-1), which the tangent follows exactly, whereas a Newton step for the
    new weight overshoots it 1/shrink-fold. Both steps share one factorisation:
    ``d(tau') = d(tau) + (tau' - tau) H^-1 svec(Z^-1)``.
    """
    r, _, p = Gr.shape
    k_eq, d_lmi, n_sv = dims
    # The plain QP phase (no block) keeps the batched system of its k_eq x k_eq dual.
    large = d_lmi > _SMALL_LMI and n_blocks > 0
    if not large:
        free = ((0.5 * c > lor) & (0.5 * c < hir)).astype(float)
        H = 0.5 * np.matmul((Gr * free[:, :, None]).transpose(0, 2, 1), Gr)
    roots, inverses = [], []
    zrhs = np.zeros((r, p))
    for k in range(n_blocks):
        blk = slice(k_eq + n_sv * k, k_eq + n_sv * (k + 1))
        w, U = np.linalg.eigh(_smat(yr[:, blk]))
        roots.append(U / np.sqrt(w)[:, None, :])
        Zi = np.matmul(U / w[:, None, :], U.transpose(0, 2, 1))
        zrhs[:, blk] = _svec(Zi)
        inverses.append(Zi)
        if not large:
            H[:, blk, blk] += taur[:, None, None] * _skron(Zi)
    grad = grad + taur[:, None] * zrhs
    rhs = np.stack([grad, zrhs], axis=2)
    if large:
        sol = _large_newton_solve(Gr, (0.5 * c > lor) & (0.5 * c < hir), inverses, taur, rhs, dims)
    else:
        # Tiny ridge: directions of zero curvature (all muscles clipped) must stay solvable.
        ridge = 1e-12 * (1.0 + np.trace(H, axis1=1, axis2=2) / p)
        sol = np.linalg.solve(H + ridge[:, None, None] * np.eye(p), rhs)
    d, e = sol[:, :, 0], sol[:, :, 1]
    dec = np.einsum("np,np->n", grad, d)
    tau = taur
    if n_blocks:
        tau = np.where(dec <= _CENTRE * taur, np.maximum(_SHRINK * taur, tau_min), taur)
        step = tau - taur
        d = d + step[:, None] * e
        dec = np.einsum("np,np->n", grad + step[:, None] * zrhs, d)
    mu = np.zeros((r, n_blocks, d_lmi))
    for k, R in enumerate(roots):
        dZ = _smat(d[:, k_eq + n_sv * k : k_eq + n_sv * (k + 1)])
        mu[:, k] = np.linalg.eigvalsh(np.matmul(np.matmul(R.transpose(0, 2, 1), dZ), R))
    return d, dec, tau, mu


#: LMIs up to this size (the single joint's 3 x 3) take the batched dense Newton system;
#: larger ones (the chain's 15 x 15) :func:`_large_newton_solve`.
_SMALL_LMI = 3


@functools.cache
def _skron_lower(d: int, p: int, offsets: tuple[int, ...]):
    """For :func:`_large_newton_solve`: the lower triangle (a >= b) of the svec Kronecker
    grids of :func:`_kr` (flat indices into Z^-1, weights) and the flat positions of those
    entries in a p x p matrix (C order), for the LMI blocks starting at ``offsets`` of the
    dual vector, concatenated."""
    ik, jl, il, jk, KW = _kr(d)
    a, b = np.tril_indices(ik.shape[0])
    grids = tuple(g[a, b] for g in (ik, jl, il, jk, KW))
    return grids, np.concatenate([(o + a) * p + (o + b) for o in offsets])


def _large_newton_solve(Gr, free, inverses, tau, rhs, dims):
    """The Newton system of :func:`_newton_direction` for large LMIs, frame by frame:
    ``(G^T diag(free) G / 2 + tau sum_k Z_k^-1 (x)_s Z_k^-1 + ridge I) x = rhs``.

    Only the rows of the free muscles enter (a quarter of the chain's fascicles on its
    barrier path) and only one triangle is formed: the symmetric Kronecker blocks for every
    frame at once, then per frame BLAS dsyrk adds the muscles' part and LAPACK dposv
    (Cholesky) solves, both on the transposed (Fortran-order) view; a frame whose
    factorisation fails (numerically not positive definite) falls back to the LU solve of the
    full matrix. The same matrix and ridge as the dense path, summed in another order.
    """
    r, _, p = Gr.shape
    k_eq, d_lmi, n_sv = dims
    (ik, jl, il, jk, kw), where = _skron_lower(
        d_lmi, p, tuple(k_eq + n_sv * k for k in range(len(inverses)))
    )
    H = np.zeros((r, p, p))
    if inverses:
        vals = [
            tau[:, None] * kw * (z[:, ik] * z[:, jl] + z[:, il] * z[:, jk])
            for z in (Zi.reshape(r, -1) for Zi in inverses)
        ]
        H.reshape(r, p * p)[:, where] = np.concatenate(vals, axis=1)
    import scipy.linalg.blas  # here: scipy.linalg's import is a share of every command's start
    import scipy.linalg.lapack

    diag = np.arange(p)
    out = np.empty_like(rhs)
    for f in range(r):
        Hf = H[f].T  # Fortran order: its upper triangle is the lower one filled above
        Gf = Gr[f][free[f]]
        if Gf.shape[0]:
            Hf = scipy.linalg.blas.dsyrk(0.5, Gf.T, beta=1.0, c=Hf, overwrite_c=1)
        Hf[diag, diag] += 1e-12 * (1.0 + np.trace(Hf) / p)  # the ridge of the dense path
        _, x, info = scipy.linalg.lapack.dposv(Hf, rhs[f], lower=0)
        if info != 0:
            x = np.linalg.solve(np.triu(Hf) + np.triu(Hf, 1).T, rhs[f])
        out[f] = x
    return out


def _line_search(c, cd, g, hy, hd, lo, hi, mu, tau, dec, *, iterations=12):
    r"""Step length along d that maximises phi(alpha) = F(y + alpha d), batched over frames.

    ``F = g + tau sum log det Z`` is concave along the line and cheap to evaluate there:
    with ``c(alpha) = c + alpha G d`` the Lagrangian minimiser is ``clip(c(alpha)/2)``, so
    phi and phi' cost a few (frames x muscles) element-wise operations, no matrix product,
    and log det Z(alpha) = log det Z + sum log(1 + alpha mu) with the eigenvalues mu of the
    step in Z's metric (mu < 0 bounds alpha: Z stays positive definite). phi' is decreasing
    and piecewise smooth (kinks where a muscle reaches a bound), so a safeguarded Newton
    iteration on phi' = 0 inside the bracket [phi' > 0, phi' < 0] finds the maximiser
    (Nocedal & Wright 2006, §3.1 and §3.5: the strong Wolfe conditions with c2 = 0.9, their
    choice for Newton steps, as the stop);
    the returned step is the best trial point, never a decrease of F.
    """
    n = c.shape[0]
    neg = mu < 0
    with np.errstate(divide="ignore"):
        amax = np.where(neg, -1.0 / np.where(neg, mu, -1.0), np.inf).min(
            axis=(1, 2), initial=np.inf
        )
    # At most a thousand Newton steps: along a direction of unbounded ascent (an infeasible
    # frame) the dual value then passes its bound in a few iterations without overflowing.
    high = np.minimum(0.999 * amax, 1e3)
    alpha = np.minimum(1.0, 0.9 * amax)
    low, best_alpha, best_gain = np.zeros(n), np.zeros(n), np.zeros(n)
    out = np.zeros(n)
    # The frames still searching (original indices idx): every array below holds their rows
    # only, in order, compacted when some finish (the same arithmetic as indexing the full
    # arrays at every trial).
    idx = np.arange(n)
    # Underflow of tiny barrier terms is harmless here.
    with np.errstate(under="ignore"):
        for _ in range(iterations):
            ca = c + alpha[:, None] * cd
            a = np.minimum(np.maximum(0.5 * ca, lo), hi)
            free = (0.5 * ca > lo) & (0.5 * ca < hi)
            den = 1.0 + alpha[:, None, None] * mu
            gain = (
                np.einsum("nm,nm->n", a, a - ca)
                + hy
                + alpha * hd
                - g
                + tau * np.log(den).sum(axis=(1, 2))
            )
            q = mu / den
            dphi = hd - np.einsum("nm,nm->n", a, cd) + tau * q.sum(axis=(1, 2))
            d2 = -0.5 * np.einsum("nm,nm->n", free * cd, cd) - tau * (q * q).sum(axis=(1, 2))
            better = gain > best_gain
            best_alpha = np.where(better, alpha, best_alpha)
            best_gain = np.where(better, gain, best_gain)
            up = dphi > 0
            low = np.where(up, alpha, low)
            high = np.where(up, high, alpha)
            done = (np.abs(dphi) <= 0.9 * dec) & (gain >= 1e-4 * alpha * dec)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                nxt = alpha - dphi / d2
            inside = np.isfinite(nxt) & (nxt > low) & (nxt < high)
            fallback = np.where(np.isfinite(high), 0.5 * (low + high), 2.0 * np.maximum(low, alpha))
            alpha = np.where(inside, nxt, fallback)
            if done.any():
                out[idx[done]] = best_alpha[done]
                keep = ~done
                idx = idx[keep]
                if idx.size == 0:
                    return out
                c, cd, lo, hi, mu, hy, hd, g, tau, dec = (
                    x[keep] for x in (c, cd, lo, hi, mu, hy, hd, g, tau, dec)
                )
                low, high, alpha, best_alpha, best_gain = (
                    x[keep] for x in (low, high, alpha, best_alpha, best_gain)
                )
    out[idx] = best_alpha
    return out


_CENTRE, _SHRINK = 1.0, 0.03
_WARM_TAU, _WARM_Z = 1e-3, 1e-3
#: Duality gap at which the barrier hands a 3 x 3 LMI's frames to the Newton polish.
_POLISH_FROM = 1e-4
_CHAIN_STRIDE = 16
#: Newton steps after which a barrier started from a neighbour's optimum is given up for
#: the cold start: what the cold start takes at most on the bundled tasks (13 steps with
#: a 3 x 3 LMI, 24 with the chain's), and three times what a seeded start takes there
#: with a 3 x 3 LMI (up to 8). The chain's seeded starts beyond it (up to 66 steps, a few
#: frames) finish from the cold start in fewer batched steps in all (528 against 616 on
#: `bench_chain_stability.py`).
_SEEDED_MAX_ITER = 24


def _certified(G, h, lo, hi, y, n_blocks, dims, tol, tol_eq):
    """The dual map at ``y`` (c, a, g), the dual gradient and where the point is certified:
    duality gap, moment equations and LMIs within the tolerances."""
    k_eq, _, n_sv = dims
    c, a, g = _dual_eval(G, h, lo, hi, y)
    grad = h - np.matmul(a[:, None, :], G)[:, 0, :]
    # Certificate at the current dual point (a is the Lagrangian minimiser): gap = -y.grad.
    gap = -np.einsum("np,np->n", y, grad)
    # The moment equations and the LMIs are asked a hundred times more than the tolerance
    # the result promises: a predictor step can end slightly off them, and a caller
    # reading the residual or the smallest eigenvalue expects them met to rounding.
    ok = np.all(np.abs(grad[:, :k_eq]) <= 1e-2 * tol_eq[:, None], axis=1) & (
        gap <= tol * (1 + np.abs(g))
    )
    for k in range(n_blocks):
        q = np.flatnonzero(ok)
        slack = -_smat(grad[q, k_eq + n_sv * k : k_eq + n_sv * (k + 1)])  # K(a) - mu I
        ok[q] = np.linalg.eigvalsh(slack)[:, 0] >= -1e-2 * tol
    return c, a, g, grad, ok


def _dual_newton(
    G, h, lo, hi, y, n_blocks, tau, *, dims, tol, tol_eq, p_ub, max_iter, farkas_tol=None
):
    """Damped Newton ascent on ``g(y) + tau * sum_k log det Z_k``, batched over frames.

    ``G`` (n, m, p) maps y to c = A^T lambda + sum_k s(Z_k); ``h`` (n, p) is the linear term.
    With ``n_blocks = 0`` this is the dual of the plain QP (semismooth Newton, exact after the
    active set settles). Returns y, status, iterations; status codes: 0 converged,
    1 dual above ``p_ub`` (primal infeasible), 3 iteration limit. ``dims``: the number of
    equations, the LMI size d and the svec length d(d+1)/2.

    ``farkas_tol`` (n,), plain QP only: a frame is also infeasible (1) where the multipliers
    separate ``b`` from the moments the box can produce by more than it,
    ``(lambda.b - max_{a in box} lambda.A a) / |lambda| > farkas_tol`` (Farkas' lemma; the
    test of :func:`spinestab.optimize.qp.solve_box_qp`). Where ``b`` lies just outside
    them the dual value grows too slowly to pass ``p_ub`` within the iteration limit,
    while the multipliers point along the separating direction from the first steps.
    """
    k_eq, d_lmi, n_sv = dims
    n = G.shape[0]
    y = y.copy()
    status = np.full(n, 3)
    iters = np.zeros(n, dtype=int)
    r = np.arange(n)
    Gr, hr, lor, hir, yr, taur = G, h, lo, hi, y.copy(), tau.copy()
    for _ in range(max_iter):
        c, a, g, grad, ok = _certified(Gr, hr, lor, hir, yr, n_blocks, dims, tol, tol_eq[r])
        infeasible = g > p_ub[r]
        if farkas_tol is not None:  # c = A^T lambda, h.y = lambda.b
            margin = farkas_margin(yr, c, np.einsum("np,np->n", hr, yr), lor, hir)
            infeasible |= ~ok & (margin > farkas_tol[r])
        done = ok | infeasible
        if done.any():
            y[r] = yr
            status[r[ok]] = 0
            status[r[infeasible & ~ok]] = 1
            keep = ~done
            if not keep.any():
                return y, status, iters
            r, Gr, hr, lor, hir, yr, taur, c, g, grad = (
                v[keep] for v in (r, Gr, hr, lor, hir, yr, taur, c, g, grad)
            )
        iters[r] += 1
        # Barrier weights below this leave the duality gap (d tau per block on the path) far
        # under the tolerance.
        tau_min = 1e-2 * tol * (1 + np.abs(g)) / (d_lmi * max(n_blocks, 1))
        d, dec, taur, mu = _newton_direction(
            Gr, c, lor, hir, yr, taur, grad, n_blocks, tau_min, dims
        )
        cd = np.matmul(Gr, d[:, :, None])[:, :, 0]
        hy = np.einsum("np,np->n", hr, yr)
        hd = np.einsum("np,np->n", hr, d)
        alpha = _line_search(c, cd, g, hy, hd, lor, hir, mu, taur, dec)
        yr += alpha[:, None] * d
    y[r] = yr
    return y, status, iters


# --------------------------------------------------------------------------------------
# Max-margin SDP (primal barrier, infeasible-start Newton), one frame at a time
# --------------------------------------------------------------------------------------


def _max_margin(A, b, S0, S, lo, hi, *, tol, max_iter=200, start=None):
    """Largest t with S0 + sum a_i S_i ⪰ t I, A a = b, lo <= a <= hi (normalised inputs).

    Barrier ``-t + tau*phi(a, t)`` with phi = -log det(K(a) - tI) - sum log(a-lo) - sum
    log(hi-a); infeasible-start Newton on the KKT system (Boyd & Vandenberghe 2004,
    Alg. 10.2), then feasible-start path following. Muscles with lo == hi are eliminated.
    ``start``: activations that meet ``A a = b`` in the box (the plain QP's solution),
    clipped to a hundredth of the box's width inside it; without it the box centre, from
    which the moment equations can take most of the iteration limit: the full Newton step
    leaves the box, and each cut step removes a small share of the residual (on the paper's
    task with
    curve stiffness 28 of 176 runs stopped at the limit, up to 0.4 off in the normalised
    margin; from the QP's solution all 176 converged, in at most 99 steps, within 5e-8 of
    Clarabel's).
    Returns (t, a, converged).
    """
    k_eq, d_lmi = A.shape[0], S0.shape[0]
    fixed = hi - lo <= 0.0
    b_f = b - A[:, fixed] @ lo[fixed]
    S0_f = S0 + np.tensordot(lo[fixed], S[fixed], axes=1)
    Af, Sf, lf, hf = A[:, ~fixed], S[~fixed], lo[~fixed], hi[~fixed]
    mf = Af.shape[1]
    St = np.concatenate([Sf, -np.eye(d_lmi)[None]], axis=0)  # t: a "muscle" with S = -I
    Abar = np.hstack([Af, np.zeros((k_eq, 1))])
    x = np.append(0.5 * (lf + hf), 0.0)
    if start is not None:
        inset = _MARGIN_START_INSET * (hf - lf)
        x[:mf] = np.clip(start[~fixed], lf + inset, hf - inset)
    # The margin starts below the smallest eigenvalue by 1 (the inputs are normalised) or,
    # where that is lost in its rounding, by a millionth of it.
    lam_min = np.linalg.eigvalsh(S0_f + np.tensordot(x[:mf], Sf, axes=1))[0]
    x[-1] = lam_min - max(1.0, 1e-6 * abs(lam_min))
    nu = np.zeros(k_eq)
    theta = 2 * mf + d_lmi  # barrier parameter: duality-gap bound is theta * tau
    tau = 1.0
    cvec = np.zeros(mf + 1)
    cvec[-1] = -1.0

    St_flat = St.reshape(mf + 1, d_lmi * d_lmi)
    diag = np.arange(mf)

    def parts(x):
        """Barrier value, gradient and a function giving its Hessian (only the Newton step
        needs it; the line search evaluates value and gradient alone)."""
        X = S0_f + (x @ St_flat).reshape(d_lmi, d_lmi)
        w, U = np.linalg.eigh(X)
        if w[0] <= 0 or np.any(x[:mf] <= lf) or np.any(x[:mf] >= hf):
            return None
        dl, du = x[:mf] - lf, hf - x[:mf]
        phi = -np.log(w).sum() - np.log(dl).sum() - np.log(du).sum()
        Xinv = (U / w) @ U.T
        gphi = -(St_flat @ Xinv.reshape(-1))  # -tr(X^-1 S_j)
        gphi[:mf] += -1.0 / dl + 1.0 / du

        def hessian():
            Xih = (U / np.sqrt(w)) @ U.T
            Y = (Xih @ St @ Xih).reshape(mf + 1, -1)  # tr(X^-1 S_j X^-1 S_k) = Y_j . Y_k
            H = Y @ Y.T
            H[diag, diag] += 1.0 / dl**2 + 1.0 / du**2
            return H

        return phi, gphi, hessian

    def residual(x, nu, tau):
        pr = parts(x)
        if pr is None:
            return None, np.inf
        rd = cvec + tau * pr[1] + Abar.T @ nu
        return pr, np.sqrt(rd @ rd + np.sum((Abar @ x - b_f) ** 2))

    KKT = np.zeros((mf + 1 + k_eq, mf + 1 + k_eq))
    KKT[: mf + 1, mf + 1 :] = Abar.T
    KKT[mf + 1 :, : mf + 1] = Abar
    pr, rnorm = residual(x, nu, tau)
    if pr is None:  # no interior start (a degenerate frame): not certified, as at the limit
        return x[-1], _expand(x[:mf], fixed, lo), False
    for _ in range(max_iter):
        _phi, gphi, hessian = pr
        Hphi = hessian()
        rp = Abar @ x - b_f
        KKT[: mf + 1, : mf + 1] = tau * Hphi
        rhs = -np.concatenate([cvec + tau * gphi, rp])
        try:
            sol = np.linalg.solve(KKT, rhs)
        except np.linalg.LinAlgError:
            sol = np.linalg.lstsq(KKT, rhs, rcond=None)[0]
        dx, nu_new = sol[: mf + 1], sol[mf + 1 :]
        dnu = nu_new - nu
        dec = dx @ (tau * Hphi) @ dx
        alpha = 1.0
        for _ in range(60):
            pr_t, rn_t = residual(x + alpha * dx, nu + alpha * dnu, tau)
            if pr_t is not None and rn_t <= (1 - 0.01 * alpha) * rnorm:
                break
            alpha *= 0.5
        else:
            return x[-1], _expand(x[:mf], fixed, lo), False
        x, nu, pr, rnorm = x + alpha * dx, nu + alpha * dnu, pr_t, rn_t
        rp = Abar @ x - b_f
        if np.max(np.abs(rp)) <= tol and dec <= 1e-3 * tau:
            if theta * tau <= tol:
                return x[-1], _expand(x[:mf], fixed, lo), True
            tau *= 0.1
            rd = cvec + tau * pr[1] + Abar.T @ nu  # the residual for the new weight
            rnorm = np.sqrt(rd @ rd + rp @ rp)
    return x[-1], _expand(x[:mf], fixed, lo), False


#: How far inside the box (a share of its width) the max-margin search starts from the
#: plain QP's solution: 1e-3 and 1e-1 converged as well on the paper's task (at most 102
#: and 96 steps against 99).
_MARGIN_START_INSET = 1e-2


def _expand(a_free, fixed, lo):
    a = lo.copy()
    a[~fixed] = a_free
    return a


# --------------------------------------------------------------------------------------
# Public solver
# --------------------------------------------------------------------------------------


def _as_frames(name, x, n, shape, *, allow_scalar=False, finite=True):
    """Broadcast x to (n, *shape) as float; raise a ValueError naming the parameter
    (``finite``: also when it holds NaN or inf)."""
    arr = np.asarray(x, dtype=float)
    if allow_scalar and (arr.ndim == 0 or arr.shape == shape):
        arr = np.broadcast_to(arr, (n,) + shape).copy()
    if arr.shape != (n,) + shape:
        raise ValueError(
            f"{name} must have shape {(n,) + shape}"
            + (" (or be a scalar / per-muscle vector)" if allow_scalar else "")
            + f", got {arr.shape}"
        )
    if finite and not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr).reshape(n, -1).all(axis=1))[0, 0])
        raise ValueError(f"{name} must be finite; frame {bad} holds NaN or inf")
    return arr


def _check_symmetric(name, X):
    """Raise unless X (..., d, d) is symmetric to rounding. The solver uses only the
    symmetric part (svec of the mean of the two triangles; contractions symmetrised), so
    the per-muscle arrays are never copied."""
    d = X.shape[-1]
    iu, ju = np.triu_indices(d, 1)
    flat = X.reshape(X.shape[:-2] + (d * d,))
    upper = np.take(flat, d * iu + ju, axis=-1)
    lower = np.take(flat, d * ju + iu, axis=-1)
    asym = np.abs(upper - lower).max(axis=-1)
    scale = 1.0 + np.abs(X).max(axis=(-1, -2))
    bad = np.argwhere(asym > 1e-9 * scale)
    if bad.size:
        raise ValueError(
            f"{name} must be symmetric; index {tuple(int(i) for i in bad[0])} has "
            f"|X - X.T| = {asym[tuple(bad[0])]:.3g}; pass the symmetric part 0.5*(X + X.T)"
        )
    return X


def _sym(X):
    return 0.5 * (X + np.swapaxes(X, -1, -2))


def _svec_flat(X):
    """svec of a stack of symmetric X (..., d, d) by one flat gather (indexing the two
    trailing axes at once is several times slower on big stacks). Of ``_sym(X)`` it is
    the same to the bit as the svec of X's symmetric part, ``(W / 2) (X_ij + X_ji)``: the
    halving is exact."""
    d = X.shape[-1]
    _, _, W, flat_ij, _ = _sv(d)
    return np.take(X.reshape(X.shape[:-2] + (d * d,)), flat_ij, axis=-1) * W


def solve_lmi_qp(
    A,
    b,
    S0,
    S,
    *,
    margin,
    lower=0.0,
    upper=1.0,
    T0=None,
    T=None,
    damping_margin=None,
    warm_start: LMIQPResult | None = None,
    equality_multipliers=None,
    chain: bool = False,
    check: bool = True,
    tol: float = 1e-8,
    max_iter: int = 1000,
) -> LMIQPResult:
    r"""Minimum-activation static optimisation with stiffness (and damping) LMI constraints.

    Solves, independently for every frame,
    :math:`\min \sum_i a_i^2` s.t. :math:`Aa = b`, ``lower <= a <= upper``,
    :math:`S_0 + \sum_i a_i S_i \succeq \mu I` and optionally
    :math:`T_0 + \sum_i a_i T_i \succeq \nu I`, by dual barrier Newton (module docstring),
    vectorised over frames.

    Parameters
    ----------
    A : array_like, shape (n_frames, k, n_muscles)
        Joint moment per unit activation (k = 3 for the single joint). [N·m]
    b : array_like, shape (n_frames, k)
        Required muscle moment. [N·m]
    S0 : array_like, shape (n_frames, d, d)
        Activation-independent stiffness (gravity, passive), symmetric (d = 3 for the single
        joint). [N·m/rad]
    S : array_like, shape (n_frames, n_muscles, d, d)
        Stiffness per unit activation, symmetric (may be indefinite). [N·m/rad]
    margin : float or array_like, shape (n_frames,)
        Required smallest stiffness eigenvalue μ. [N·m/rad]
    lower, upper : float or array_like, shape (n_muscles,) or (n_frames, n_muscles)
        Activation bounds, ``lower <= upper``. [-]
    T0 : array_like, shape (n_frames, d, d), optional
        Activation-independent damping, symmetric. [N·m·s/rad]
    T : array_like, shape (n_frames, n_muscles, d, d), optional
        Damping per unit activation, symmetric. [N·m·s/rad]
    damping_margin : float or array_like, shape (n_frames,), optional
        Required smallest damping eigenvalue ν. [N·m·s/rad]; required with ``T0``, ``T``.
    warm_start : LMIQPResult, optional
        Result of a previous call with the same number of frames (e.g. a neighbouring case
        of a parameter sweep); its multipliers seed the Newton iterations.
    equality_multipliers : array_like, shape (n_frames, k), optional
        Multipliers of ``A a = b`` to start the plain-QP phase from, e.g. those of the plain
        QP of the same frames (:attr:`spinestab.optimize.qp.BoxQPResult.multipliers`, the same
        convention); non-finite rows are ignored. [1/(N·m)]
    chain : bool
        The frames are consecutive samples of one movement: the LMI phase solves every
        16th frame first and starts each of the others from its nearest solved frame.
    check : bool
        Check that the arrays are finite and the matrices symmetric (to 1e-9 relative). A
        caller that builds them itself (``stable_static_optimization``) may skip it; shapes
        are always checked, and only the symmetric parts are used.
    tol : float
        Certificate tolerance (> 0). A frame is OPTIMAL when ``duality_gap <=
        tol*(1 + objective)``, ``|A a - b| <= tol*(max|A| + max|b|)`` per axis, and
        ``lmi_min_eigenvalue >= margin - tol*max_i ||S_i||_F`` (likewise for damping).
    max_iter : int
        Newton iteration limit per phase. Most frames take under 30; where the largest
        reachable margin is only a little above the required one the barrier can take
        several hundred (on the bundled model's movements at the softest Bergmark
        stiffness, q = 2: 1033 of 25319 converged runs took more than 200 steps, the
        longest 766), and only those frames keep iterating.

    Returns
    -------
    LMIQPResult
    """
    A = np.asarray(A, dtype=float)
    if A.ndim != 3 or A.shape[1] < 1:
        raise ValueError(
            f"A must have shape (n_frames, n_equations, n_muscles), got {A.shape}; "
            "for one frame pass A[None]"
        )
    n, k_eq, m = A.shape
    S0 = np.asarray(S0, dtype=float)
    if S0.ndim != 3 or S0.shape[0] != n or S0.shape[1] != S0.shape[2] or S0.shape[1] < 1:
        raise ValueError(f"S0 must have shape (n_frames, d, d) = ({n}, d, d), got {S0.shape}")
    d_lmi = S0.shape[1]
    symmetric = _check_symmetric if check else (lambda _name, X: X)
    A = _as_frames("A", A, n, (k_eq, m), finite=check)
    b = _as_frames("b", b, n, (k_eq,), finite=check)
    S0 = _sym(symmetric("S0", _as_frames("S0", S0, n, (d_lmi, d_lmi), finite=check)))
    S = symmetric("S", _as_frames("S", S, n, (m, d_lmi, d_lmi), finite=check))
    mu = _as_frames("margin", margin, n, (), allow_scalar=True)
    lo = _as_frames("lower", lower, n, (m,), allow_scalar=True)
    hi = _as_frames("upper", upper, n, (m,), allow_scalar=True)
    if np.any(lo > hi):
        f, i = np.argwhere(lo > hi)[0]
        raise ValueError(f"lower must be <= upper; frame {f}, muscle {i}: {lo[f, i]} > {hi[f, i]}")
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive finite float, got {tol!r}")
    damped = T0 is not None or T is not None or damping_margin is not None
    if damped and (T0 is None or T is None or damping_margin is None):
        raise ValueError("T0, T and damping_margin must be given together (damping LMI)")
    blocks = [(S0, S, mu)]
    if damped:
        T0 = _sym(symmetric("T0", _as_frames("T0", T0, n, (d_lmi, d_lmi), finite=check)))
        T = symmetric("T", _as_frames("T", T, n, (m, d_lmi, d_lmi), finite=check))
        nu = _as_frames("damping_margin", damping_margin, n, (), allow_scalar=True)
        blocks.append((T0, T, nu))
    if equality_multipliers is not None:
        equality_multipliers = np.asarray(equality_multipliers, dtype=float)
        if equality_multipliers.shape != (n, k_eq):
            raise ValueError(
                f"equality_multipliers must have shape {(n, k_eq)}, "
                f"got {equality_multipliers.shape}"
            )
    if warm_start is not None and warm_start.a.shape != (n, m):
        raise ValueError(
            f"warm_start must come from a problem of shape (n_frames, n_muscles) = {(n, m)}, "
            f"got {warm_start.a.shape}"
        )
    return _solve(
        A,
        b,
        blocks,
        lo,
        hi,
        warm_start=warm_start,
        equality_multipliers=equality_multipliers,
        chain=chain,
        tol=tol,
        max_iter=max_iter,
    )


def _solve(A, b, blocks, lo, hi, *, warm_start, equality_multipliers, chain, tol, max_iter):
    """:func:`solve_lmi_qp` on validated inputs: ``blocks`` is a list of ``(B0, B, required)``
    with B0 (n, d, d) symmetric, B (n, m, d, d) symmetric to rounding (only its symmetric part
    is used) and required (n,); lo, hi (n, m). A has k equations (n, k, m)."""
    n, ke, m = A.shape
    d = blocks[0][0].shape[-1]
    ns = d * (d + 1) // 2
    dims = (ke, d, ns)
    nb = len(blocks)
    p = ke + ns * nb
    damped = nb > 1

    def blk(k):
        """Columns of LMI block k in the dual vector y."""
        return slice(ke + ns * k, ke + ns * (k + 1))

    # Scale rows so that multipliers are O(1): max|A| -> 1, max ||S_i||_F -> 1 per block (the
    # LMI's G and h, below, exist only for the frames that need phase 2).
    sA = np.maximum(np.abs(A).max(axis=(1, 2)), 1e-300)
    Geq = np.swapaxes(A, 1, 2) / sA[:, None, None]
    heq = b / sA[:, None]
    scales = [np.ones(n) for _ in blocks]
    eq_scale = 1.0 + np.abs(b).max(axis=1) / sA
    tol_eq = tol * eq_scale
    # Any feasible a has sum(a^2) <= p_ub, so a dual value above it certifies infeasibility.
    p_ub = np.sum(np.maximum(lo**2, hi**2), axis=1) * (1 + 1e-9) + 1e-12
    opts = dict(dims=dims, max_iter=max_iter)
    # Frames with one active LMI of the single joint's size (3 x 3: the trunk, the chain's
    # rhythm): the barrier stops at a duality gap of _POLISH_FROM and Newton's method on the
    # rank-one optimality conditions (optimize.lmi_polish) finishes each frame to rounding; a
    # frame it does not finish is solved by the barrier at ``tol``.
    polishing = d <= _SMALL_LMI and tol < _POLISH_FROM

    # Phase 1: the plain QP (Z = 0), from the least-norm point lambda = 2 (A A^T)^-1 b (as
    # optimize.qp) unless the caller knows better multipliers.
    y = np.zeros((n, p))
    known = np.zeros(n, dtype=bool)
    if equality_multipliers is not None:
        known = np.all(np.isfinite(equality_multipliers), axis=1)
    cold = np.flatnonzero(~known) if warm_start is None else np.arange(0)
    if cold.size:  # each frame's solve is its own: the same numbers on any subset
        Gc = Geq[cold]
        y[cold, :ke] = (
            2.0
            * np.linalg.solve(
                np.matmul(Gc.transpose(0, 2, 1), Gc) + 1e-12 * np.eye(ke), heq[cold, :, None]
            )[:, :, 0]
        )
    if equality_multipliers is not None:
        y[known, :ke] = equality_multipliers[known] * sA[known, None]
    if warm_start is not None:
        y[:, :ke] = warm_start.multipliers.equality * sA[:, None]
    # Farkas' test at solve_box_qp's default tolerance, relative to the moment capacity
    # (normalised as A and b).
    capacity = moment_capacity(np.swapaxes(Geq, 1, 2), lo, hi)
    yq, st_q, iters = _dual_newton(
        Geq,
        heq,
        lo,
        hi,
        y[:, :ke],
        0,
        np.zeros(n),
        tol=tol,
        tol_eq=tol_eq,
        p_ub=p_ub,
        farkas_tol=INFEASIBILITY_TOL * capacity,  # Farkas' test as solve_box_qp's
        **opts,
    )
    # A moment just out of reach can stay below Farkas' threshold for the whole iteration
    # limit (the separation grows slowly); as in solve_box_qp, such a frame is decided by
    # its distance from the achievable moments (bounded least squares).
    closest = {}  # the frames decided so: their closest activations, for the result
    for f in np.flatnonzero(st_q == 3):
        a_ls = closest_achievable(Geq[f].T, heq[f], lo[f], hi[f])
        if np.linalg.norm(Geq[f].T @ a_ls - heq[f]) > INFEASIBILITY_TOL * capacity[f]:
            st_q[f], closest[f] = 1, a_ls
    y[:, :ke] = yq
    a = np.minimum(np.maximum(0.5 * np.einsum("nmp,np->nm", Geq, yq), lo), hi)
    status = np.select(
        [st_q == 1, st_q == 3],
        [Status.EQUALITY_INFEASIBLE, Status.NOT_CONVERGED],
        Status.OPTIMAL,
    )

    def smallest(a, k, frames):
        """Smallest eigenvalue of LMI k's matrix at the activations a of ``frames``."""
        B0, B, _ = blocks[k]
        if frames.size == n:  # every frame (frames is then arange(n)): no copy of B
            Ka = B0 + _sym(np.matmul(a[:, None, :], B.reshape(n, m, d * d))[:, 0].reshape(n, d, d))
        else:
            Ka = B0[frames] + _sym(np.einsum("nm,nmij->nij", a, B[frames]))
        return np.linalg.eigvalsh(Ka)[:, 0]

    def violated(a, k, frames):
        """LMI k not met by the activations a of ``frames``."""
        return smallest(a, k, frames) < blocks[k][2][frames]

    every = np.arange(n)
    a_qp = a
    lmin_qp = [smallest(a, k, every) for k in range(nb)]
    viol = np.stack(
        [lmin_qp[k] < blocks[k][2] for k in range(nb)], axis=1
    )  # (n, nb) at the QP solution
    stable = ~viol.any(axis=1)
    ws = (None, None) if warm_start is None else (
        warm_start.multipliers.stiffness, warm_start.multipliers.damping
    )  # fmt: skip

    def barrier(frames, ks, neighbours=None, *, to=tol):
        """Phase 2 on ``frames`` with the LMI blocks ``ks`` only; the others keep Z = 0.
        ``neighbours``: solved frames (one per frame) whose multipliers seed the iteration;
        ``to``: the tolerance it stops at."""
        cols = np.concatenate([np.arange(ke)] + [np.arange(p)[blk(k)] for k in ks])
        y_in = None if neighbours is None else y[frames]  # the cold start, if it stalls
        # Z0 = 0.1 I moves c by ~0.1 (unit-normalised S_i); tau0 puts the start near the path.
        zeta, tau0 = 0.1, np.full(frames.size, 1e-2)
        yb = np.zeros((frames.size, p))
        yb[:, :ke] = y[frames, :ke]
        if neighbours is not None:
            yb[:, :ke] = y[neighbours, :ke] / sA[neighbours, None] * sA[frames, None]
        for k in ks:
            Zk = zeta * np.eye(d)
            warm = ws[k]
            if neighbours is not None:
                ratio = scales[k][frames] / scales[k][neighbours]
                Zk = _smat(y[neighbours, blk(k)]) * ratio[:, None, None] + _WARM_Z * Zk
            elif warm is not None:
                Zk = warm[frames] * scales[k][frames, None, None] + _WARM_Z * Zk
            yb[:, blk(k)] = _svec(Zk)
        if warm_start is not None or neighbours is not None:
            tau0 *= _WARM_TAU
        ys, st_b, it_b = _dual_newton(
            G[need_row(frames)][:, :, cols],
            h[need_row(frames)][:, cols],
            lo[frames],
            hi[frames],
            yb[:, cols],
            len(ks),
            tau0,
            tol=to,
            tol_eq=to * eq_scale[frames],
            p_ub=p_ub[frames],
            dims=dims,
            max_iter=max_iter if neighbours is None else min(max_iter, _SEEDED_MAX_ITER),
        )
        yb[:, cols] = ys
        y[frames] = yb
        iters[frames] += it_b
        status[frames] = np.select(
            [st_b == 1, st_b == 3],
            [Status.INFEASIBLE, Status.NOT_CONVERGED],
            Status.OPTIMAL,
        )
        # A neighbour's optimum far from this frame's (a muscle or an eigenvector that has
        # moved on, frames far apart in time) can start the barrier next to the cone's
        # boundary, where its steps stall: such a frame gets the cold start it had without
        # a neighbour.
        stalled = st_b == 3
        if y_in is not None and stalled.any():
            y[frames[stalled]] = y_in[stalled]
            barrier(frames[stalled], ks, to=to)

    def polished(rows, k):
        """:func:`~spinestab.optimize.lmi_polish.polish_rank_one` of ``rows`` (solved with LMI
        k alone) from their barrier points; where it converged and its point is certified at
        ``tol`` (the barrier's test), that point replaces the barrier's. Returns where it did."""
        if rows.size == 0:
            return np.ones(0, dtype=bool)
        B0, B, req = blocks[k]
        sA_r, sB_r = sA[rows], scales[k][rows]
        cols = np.concatenate([np.arange(ke), np.arange(p)[blk(k)]])
        r = need_row(rows)
        Gr, hr, yr = G[r][:, :, cols], h[r][:, cols], y[rows][:, cols]
        _, a_r, _ = _dual_eval(Gr, hr, lo[rows], hi[rows], yr)
        Z = _smat(yr[:, ke:]) / sB_r[:, None, None]
        new = polish_rank_one(
            A[rows],
            b[rows],
            B0[rows],
            sym_terms[k][r],
            req[rows],
            lo[rows],
            hi[rows],
            a_r,
            yr[:, :ke] / sA_r[:, None],
            np.trace(Z, axis1=1, axis2=2),
        )
        yn = np.empty_like(yr)
        yn[:, :ke] = new.equality * sA_r[:, None]
        vv = new.v[:, :, None] * new.v[:, None, :]
        yn[:, ke:] = _svec((new.z * sB_r)[:, None, None] * vv)
        *_, ok = _certified(Gr, hr, lo[rows], hi[rows], yn, 1, dims, tol, tol_eq[rows])
        ok &= new.converged
        y[rows[ok][:, None], cols] = yn[ok]
        iters[rows[ok]] += POLISH_STEPS
        return ok

    # Phase 2: barrier path following where the QP solution violates an LMI. An LMI that the
    # QP solution meets is left out at first (on the path its multiplier only shrinks towards
    # zero, at the cost of a larger Newton system); where the solution then violates it, the
    # frame is solved again with every LMI. Nothing is lost by leaving it out: an optimum of
    # the other constraints that meets it is the optimum of the whole problem, and Z = 0 for
    # the left-out block completes its certificate.
    def nearest(solved, frames):
        """The nearest frame of ``solved`` (sorted, not empty) to each of ``frames``."""
        right = np.clip(np.searchsorted(solved, frames), 0, solved.size - 1)
        left = np.clip(right - 1, 0, solved.size - 1)
        return np.where(
            np.abs(solved[left] - frames) <= np.abs(solved[right] - frames),
            solved[left],
            solved[right],
        )

    # Frames the barrier has solved so far (with any set of LMIs): seeds for the few frames
    # of a pattern solved later.
    seeds = np.zeros(n, dtype=bool)

    def chained(frames, ks, to):
        """``barrier`` on every _CHAIN_STRIDE-th frame, then on the others from the nearest
        solved one: consecutive frames of a movement have nearby optima, and a start near
        the end of the path saves about a third of the iterations. A pattern of too few
        frames for that starts from the nearest frame solved before it, if any (e.g. the odd
        frame where both LMIs bind, next to frames where one does: 16 Newton steps from
        the cold start, each costing the batch's fixed overhead)."""
        if not chain or frames.size < 4 * _CHAIN_STRIDE:
            known = np.flatnonzero(seeds)
            if not chain or known.size == 0:
                barrier(frames, ks, to=to)
            else:
                barrier(frames, ks, neighbours=nearest(known, frames), to=to)
        else:
            coarse = frames[::_CHAIN_STRIDE]
            barrier(coarse, ks, to=to)
            rest = np.setdiff1d(frames, coarse)
            solved = coarse[status[coarse] == Status.OPTIMAL]
            if solved.size == 0:
                barrier(rest, ks, to=to)
            else:
                barrier(rest, ks, neighbours=nearest(solved, rest), to=to)
        seeds[frames[status[frames] == Status.OPTIMAL]] = True

    need = (st_q != 1) & ~stable
    rows = np.flatnonzero(need)
    # The symmetric parts of the LMI terms on these frames, formed once: the svec columns
    # and every polish take them (each polish formed its frames' own before).
    at_row = np.full(n, -1)
    at_row[rows] = np.arange(rows.size)

    def need_row(frames):
        """Rows of G and h (and of the symmetrised terms) of ``frames``, which phase 2 only
        ever takes among the frames that need it (-1 would index another frame's row)."""
        r = at_row[frames]
        assert np.all(r >= 0), "phase 2 on a frame that does not need it"
        return r

    G = np.zeros((rows.size, m, p))
    h = np.zeros((rows.size, p))
    G[:, :, :ke] = Geq[rows]
    h[:, :ke] = heq[rows]
    sym_terms = []
    for k, (B0, B, req) in enumerate(blocks):
        Bs = _sym(B[rows])
        sym_terms.append(Bs)
        Bv = _svec_flat(Bs)  # ||svec X|| = ||X||_F
        sB = np.maximum(np.sqrt(np.sum(Bv**2, axis=2)).max(axis=1), 1e-300)
        scales[k][rows] = sB
        G[:, :, blk(k)] = Bv / sB[:, None, None]
        h[:, blk(k)] = -_svec((B0[rows] - req[rows, None, None] * np.eye(d)) / sB[:, None, None])

    def seeded(near, frames, k):
        """The multipliers of the solved frames ``near`` as a start for ``frames`` (each
        in its frames' own scaling; LMI k's block, the others zero)."""
        ys = np.zeros((frames.size, p))
        ys[:, :ke] = y[near, :ke] / sA[near, None] * sA[frames, None]
        ratio = scales[k][frames] / scales[k][near]
        ys[:, blk(k)] = y[near, blk(k)] * ratio[:, None]
        return ys

    def barrier_and_polish(frames, k, neighbours=None):
        """LMI k alone on ``frames``: the barrier to a duality gap of _POLISH_FROM, the
        polish, and where the polish is rejected the barrier to ``tol`` from the start."""
        if frames.size == 0:
            return
        start = y[frames]
        barrier(frames, [k], neighbours, to=_POLISH_FROM)
        rows = frames[status[frames] == Status.OPTIMAL]
        done = polished(rows, k)
        if not done.all():  # from the start the barrier had, to ``tol``
            again = rows[~done]
            y[again] = start[np.searchsorted(frames, again)]
            barrier(again, [k])
        seeds[frames[status[frames] == Status.OPTIMAL]] = True

    # Patterns with fewer violated LMIs first (the most frames): they seed the others.
    for pattern in sorted({tuple(row) for row in viol[need]}, key=lambda pat: (sum(pat), pat)):
        frames = np.flatnonzero(need & np.all(viol == pattern, axis=1))
        ks = [k for k in range(nb) if pattern[k]]
        if not (polishing and len(ks) == 1):
            chained(frames, ks, tol)
        elif not chain or frames.size < 4 * _CHAIN_STRIDE:
            barrier_and_polish(frames, ks[0])
        else:
            # The coarse frames by the barrier and the polish; the others by the polish
            # alone from the nearest of them (a neighbour's optimum is nearer to a frame's
            # than the barrier's point at the polish's start), the barrier where it fails.
            coarse = frames[::_CHAIN_STRIDE]
            barrier_and_polish(coarse, ks[0])
            rest = np.setdiff1d(frames, coarse)
            solved = coarse[status[coarse] == Status.OPTIMAL]
            if solved.size == 0:
                barrier_and_polish(rest, ks[0])
                continue
            near = nearest(solved, rest)
            start = y[rest]
            y[rest] = seeded(near, rest, ks[0])
            done = polished(rest, ks[0])
            status[rest[done]] = Status.OPTIMAL
            seeds[rest[done]] = True
            # A rejected polish (mostly a muscle that reaches a bound between the two
            # frames: the polish keeps the free set of its start) leaves the frame to the
            # barrier, from the same neighbour where the neighbours finished most frames
            # (they are near: the paper's task at 1 kHz, 328 of 421), else from the cold
            # start (frames far apart in time: at 100 Hz and q = 2, 27 of 94; there the
            # neighbours' starts took twice the barrier's steps). A second round from the
            # nearest polished frame finishes a quarter of those and costs more than it
            # saves.
            left = ~done
            y[rest[left]] = start[left]
            near_enough = np.count_nonzero(done) >= 0.5 * done.size
            barrier_and_polish(rest[left], ks[0], near[left] if near_enough else None)
    if nb > 1 and need.any():
        _, a_b, _ = _dual_eval(G, h, lo[rows], hi[rows], y[rows])
        left_out = need & ~viol.all(axis=1) & (status == Status.OPTIMAL)
        again = np.zeros(n, dtype=bool)
        for k in range(nb):
            check = np.flatnonzero(left_out & ~viol[:, k])
            again[check] |= violated(a_b[need_row(check)], k, check)
        if again.any():
            y[again, ke:] = 0.0
            barrier(np.flatnonzero(again), list(range(nb)))

    # Frames without phase 2 keep the QP phase's activations, to the bit; the others take
    # the dual map at their final multipliers.
    a = a_qp.copy()
    _, _, dual = _dual_eval(Geq, heq, lo, hi, y[:, :ke])
    if rows.size:
        _, a[rows], dual[rows] = _dual_eval(G, h, lo[rows], hi[rows], y[rows])
    best = [np.full(n, np.nan) for _ in blocks]
    # Frames that failed in phase 2 get the max-margin SDP: it certifies (or rules out)
    # infeasibility.
    for f in np.flatnonzero(
        (status == Status.INFEASIBLE) | ((status == Status.NOT_CONVERGED) & ~stable)
    ):
        a_best = None
        for k, (B0, B, req) in enumerate(blocks):
            sB, Bf = scales[k][f], _sym(B[f])
            _t, a_k, converged = _max_margin(
                A[f] / sA[f],
                b[f] / sA[f],
                B0[f] / sB,
                Bf / sB,
                lo[f],
                hi[f],
                tol=tol,
                start=a_qp[f] if st_q[f] == 0 else None,
            )
            # Report the margin the returned activations achieve: exact at convergence, and a
            # valid lower bound on the best margin if the barrier stopped early.
            t = np.linalg.eigvalsh(B0[f] + np.tensordot(a_k, Bf, axes=1))[0] / sB
            best[k][f] = t * sB
            # Only a converged best margin below the requirement rules the frame out; a
            # lower bound below it does not (a frame the barrier did not finish stays
            # NOT_CONVERGED).
            if converged and t * sB < req[f] - tol * sB:
                status[f] = Status.INFEASIBLE
            if k == 0:
                a_best = a_k
        if status[f] == Status.INFEASIBLE:
            a[f] = a_best
    for f in np.flatnonzero(status == Status.EQUALITY_INFEASIBLE):
        a[f] = closest[f] if f in closest else closest_achievable(A[f], b[f], lo[f], hi[f])
    feasible_frames = (status == Status.OPTIMAL) | (status == Status.NOT_CONVERGED)
    dual[~feasible_frames] = np.nan
    objective = np.sum(a**2, axis=1)
    # Where the activations are still the plain QP's, their eigenvalues are known.
    changed = np.flatnonzero(np.any(a != a_qp, axis=1))
    lmin = [m.copy() for m in lmin_qp]
    for k in range(nb):
        lmin[k][changed] = smallest(a[changed], k, changed)
    Z = [_smat(y[:, blk(k)]) / scales[k][:, None, None] for k in range(nb)]
    return LMIQPResult(
        a=a,
        status=status.astype(STATUS_DTYPE),
        objective=objective,
        dual_objective=dual,
        duality_gap=objective - dual,
        equality_residual=np.einsum("nim,nm->ni", A, a) - b,
        lmi_min_eigenvalue=lmin[0],
        damping_min_eigenvalue=lmin[1] if damped else None,
        multipliers=LMIMultipliers(
            equality=y[:, :ke] / sA[:, None], stiffness=Z[0], damping=Z[1] if damped else None
        ),
        iterations=iters,
        best_margin=best[0],
        best_damping_margin=best[1] if damped else None,
    )
