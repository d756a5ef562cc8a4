r"""Newton polish of a stability-constrained optimum on its rank-one face.

At an optimum of :func:`spinestab.optimize.lmi.solve_lmi_qp` where the LMI binds, the
smallest eigenvalue of :math:`K(a) = S_0 + \sum_i a_i S_i` usually sits at the margin
:math:`\mu` with multiplicity one, and the multiplier is :math:`Z = z\,v v^\mathsf{T}`
(``v`` its unit eigenvector, ``z > 0``). The optimum is then the solution of

.. math::
    2 a_F = (A^\mathsf{T}\lambda + z\,g(a))_F, \qquad A a = b, \qquad
    \lambda_1(K(a)) = \mu, \qquad g_i(a) = v^\mathsf{T} S_i v = \partial\lambda_1/\partial a_i,

with the muscles off the free set ``F`` at their bounds (``a = clip(c / 2)`` with
``c = A^T lambda + z g``, the dual map of the solver). Newton's method on these equations
(Overton 1992) converges quadratically from the barrier's point; two steps from a barrier
stopped at a duality gap of 1e-4 reach the equations to rounding (about 1e-14), so the
barrier can stop early and the optimum is exact instead of within the barrier's tolerance.

The Jacobian of the first equation in ``a_F`` is
:math:`Q = 2I - z \nabla^2\lambda_1 = 2I + z \sum_{k>1} c_k w_k w_k^\mathsf{T}`, with
:math:`w_{k,i} = v^\mathsf{T} S_i u_k` and :math:`c_k = 2/(\lambda_k - \lambda_1)`
(the second derivative of a simple eigenvalue, Magnus 1985, Theorem 4), positive definite
for ``z >= 0``. The step eliminates ``a_F`` by the Woodbury identity (Golub & Van Loan 2013,
§2.1.4): everything comes from the Gram matrix of the rows ``A_F``, ``g_F``,
``sqrt(z c_k) w_k`` and the residual, and a (k + 1)-square system for the changes of
``lambda`` and ``z``.

The polish only proposes: it reports whether its point met the equations to rounding with
``z > 0`` and a simple eigenvalue; the caller checks the certificate (duality gap, equations,
LMI) and solves the frames it rejects by the barrier at full tolerance.

References: Overton ML (1992) Large-scale optimization of eigenvalues. SIAM J Optim
2(1):88-120. Magnus JR (1985) On differentiating eigenvalues and eigenvectors. Econometric
Theory 1(2):179-191. Golub GH, Van Loan CF (2013) Matrix Computations, 4th ed.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: Newton steps from a barrier point at a duality gap of about 1e-4 (measured: the residuals
#: fall 1e-4 -> 1e-8 -> 1e-14 on the paper's task).
POLISH_STEPS = 2


class Polished(NamedTuple):
    """The polished point of every frame given to :func:`polish_rank_one` (n frames)."""

    a: np.ndarray  # (n, m) activations, clip(c / 2) at the final multipliers [-]
    equality: np.ndarray  # (n, k) multipliers of A a = b, the solver's convention [1/(N·m)]
    z: np.ndarray  # (n,) weight of the multiplier Z = z v v^T [rad/(N·m)]
    v: np.ndarray  # (n, d) unit eigenvector of the smallest eigenvalue of K(a)
    converged: np.ndarray  # (n,) bool: the equations met to rounding, z > 0, simple eigenvalue


def eigen_terms(S0, Sf, a):
    """Eigenvalues ``w`` (n, d, ascending) and eigenvectors ``U`` (n, d, d) of
    ``K(a) = S0 + sum_i a_i S_i`` and ``P[:, i, j] = u_1^T S_i u_j`` (n, m, d): column 0 is
    the gradient of the smallest eigenvalue in ``a``, the others its couplings ``w_k``
    (module docstring). ``Sf``: ``S`` (n, m, d, d) flattened to (n, m, d * d)."""
    n, _, dd = Sf.shape
    d = S0.shape[-1]
    w, U = np.linalg.eigh(S0 + np.matmul(a[:, None, :], Sf)[:, 0].reshape(n, d, d))
    # P[i, j] = v^T S_i u_j, one product with the flattened v u_j^T.
    outer = (U[:, :, 0, None, None] * U[:, None, :, :]).reshape(n, dd, d)
    return w, U, np.matmul(Sf, outer)


def eigen_curvature(w, weight=1.0):
    """``weight c_k`` with ``c_k = 2 / (lambda_k - lambda_1)`` (n, d - 1): the Hessian of a
    simple smallest eigenvalue in ``a`` is ``-sum_k c_k w_k w_k^T`` (Magnus 1985, Theorem 4).
    ``weight`` broadcastable to (n, d - 1) (the polish's multiplier weight ``z``)."""
    return weight * 2.0 / (w[:, 1:] - w[:, :1])


def polish_rank_one(A, b, S0, S, margin, lo, hi, a, equality, z, *, steps=POLISH_STEPS):
    """Newton steps on the rank-one optimality conditions (module docstring).

    ``A`` (n, k, m), ``b`` (n, k), ``S0`` (n, d, d) and ``S`` (n, m, d, d) symmetric,
    ``margin`` (n,), ``lo``, ``hi`` broadcastable to (n, m); the start ``a`` (n, m),
    ``equality`` (n, k) and ``z`` (n,) (e.g. the trace of the barrier's Z).
    """
    n, k, m = A.shape
    d = S0.shape[-1]
    Sf = S.reshape(n, m, d * d)
    lo, hi = np.broadcast_to(lo, (n, m)), np.broadcast_to(hi, (n, m))
    a, lam, z = a.copy(), np.array(equality, dtype=float), np.array(z, dtype=float)
    Y = np.empty((n, k + d + 1, m))  # rows A_F (k), g_F, sqrt(z c) w_F (d - 1), residual
    free: np.ndarray | None = None
    fr = np.zeros((n, m))
    with np.errstate(all="ignore"):  # a degenerate frame gives non-finite values: rejected
        for step in range(steps + 1):
            w, U, P = eigen_terms(S0, Sf, a)
            c = np.matmul(lam[:, None, :], A)[:, 0] + z[:, None] * P[:, :, 0]
            if free is None:
                free = (c > 2.0 * lo) & (c < 2.0 * hi)
                fr = free.astype(float)
                a = np.where(free, a, np.clip(0.5 * c, lo, hi))
            if step == steps:
                break
            curvature = np.sqrt(np.maximum(eigen_curvature(w, z[:, None]), 0.0))
            Y[:, :k] = A * fr[:, None, :]
            Y[:, k] = P[:, :, 0] * fr
            Y[:, k + 1 : k + d] = np.swapaxes(P[:, :, 1:], 1, 2) * (
                fr[:, None, :] * curvature[:, :, None]
            )
            Y[:, -1] = fr * (2.0 * a - c)
            G = np.matmul(Y, np.swapaxes(Y, 1, 2))
            e = k + 1  # the constraints: A a = b and lambda_1 = mu
            BB, BV, VV = G[:, :e, :e], G[:, :e, e:-1], G[:, e:-1, e:-1]
            Br, Vr = G[:, :e, -1], G[:, e:-1, -1]
            Mi = np.linalg.inv(np.eye(d - 1) + 0.5 * VV)
            BVM = np.matmul(BV, Mi)
            # B Q^-1 B^T and B Q^-1 r with Q^-1 = I/2 - V (I + V^T V / 2)^-1 V^T / 4.
            schur = 0.5 * BB - 0.25 * np.matmul(BVM, np.swapaxes(BV, 1, 2))
            rhs = 0.5 * Br - 0.25 * np.matmul(BVM, Vr[:, :, None])[:, :, 0]
            rhs[:, :k] -= np.matmul(A, a[:, :, None])[:, :, 0] - b
            rhs[:, k] -= w[:, 0] - margin
            ridge = 1e-14 * np.abs(np.trace(schur, axis1=1, axis2=2)) + 1e-300
            nu = np.linalg.solve(schur + ridge[:, None, None] * np.eye(e), rhs[:, :, None])[:, :, 0]
            # da = Q^-1 (B^T nu - r): a combination of the rows of Y.
            Vx = np.matmul(np.swapaxes(BV, 1, 2), nu[:, :, None])[:, :, 0] - Vr
            coef = np.concatenate(
                [0.5 * nu, -0.25 * np.matmul(Mi, Vx[:, :, None])[:, :, 0], -0.5 * np.ones((n, 1))],
                axis=1,
            )
            a = a + np.matmul(coef[:, None, :], Y)[:, 0]
            lam = lam + nu[:, :k]
            z = z + nu[:, k]
        a_dual = np.clip(0.5 * c, lo, hi)
        converged = (
            np.all(np.isfinite(a_dual), axis=1)
            & np.all(np.isfinite(lam), axis=1)
            & (z > 0.0)
            & (w[:, 1] > w[:, 0])
            # The Newton point is the dual map's point: the free set held, no bound is crossed.
            & np.all(np.abs(a - a_dual) <= 1e-10, axis=1)
        )
    return Polished(a=a_dual, equality=lam, z=z, v=U[:, :, 0], converged=converged)
