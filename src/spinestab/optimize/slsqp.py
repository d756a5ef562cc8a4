"""Generic reference solver: SLSQP on min sum(a^2) with an eigenvalue stability constraint.

The "fmincon user" set-up of the paper's eq. 10 (Kraft 1988 SLSQP via scipy), used as the
competitor of :func:`spinestab.optimize.lmi.solve_lmi_qp` in tests and benchmarks and to
refine frames where the eigenvalue and energy criteria differ.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import scipy.linalg
import scipy.optimize

from spinestab.optimize.lmi import _as_frames

__all__ = ["SLSQPResult", "solve_eigenvalue_slsqp"]


@dataclasses.dataclass(frozen=True)
class SLSQPResult:
    """Result of :func:`solve_eigenvalue_slsqp`; every array has the frame axis first.

    Attributes
    ----------
    a : ndarray, shape (n_frames, n_muscles)
        Activations returned by SLSQP [-].
    success : ndarray of bool, shape (n_frames,)
        SLSQP's own convergence flag.
    feasible : ndarray of bool, shape (n_frames,)
        Independent check at ``a``: bounds, ``|A a - b| <= feas_tol*(max|A| + max|b|)`` and
        the eigenvalue constraint within ``feas_tol`` (relative to the matrix scale).
    objective : ndarray, shape (n_frames,)
        ``sum(a**2)`` [-].
    equality_residual : ndarray, shape (n_frames, k)
        ``A a - b``. [N·m]
    eigenvalue : ndarray, shape (n_frames,)
        ``max Re eig(M(a))`` [1/s] or ``lambda_min(M(a))`` [unit of M], per ``criterion``.
    iterations : ndarray, shape (n_frames,)
    message : tuple of str
    """

    a: np.ndarray
    success: np.ndarray
    feasible: np.ndarray
    objective: np.ndarray
    equality_residual: np.ndarray
    eigenvalue: np.ndarray
    iterations: np.ndarray
    message: tuple


class _EigenConstraint:
    """Value and gradient of the eigenvalue constraint for SLSQP at activations ``a``
    (``lambda_min`` of a symmetric, or ``max Re lambda`` of a general affine matrix).

    SLSQP asks for the value at every trial point of its line search and for the gradient
    only at the accepted ones, usually right after their value: the decomposition of the
    last point is kept, and the gradient (a contraction with every per-unit matrix) is
    formed only when asked. The values are those of one decomposition per point, as before.
    """

    def __init__(self, M0, M, criterion):
        self.M0, self.M, self.criterion = M0, M, criterion
        self._key: bytes | None = None
        self._parts: tuple = ()

    def _decompose(self, a) -> tuple:
        key = np.asarray(a, dtype=float).tobytes()
        if key != self._key:
            Ma = self.M0 + np.tensordot(a, self.M, axes=1)
            if self.criterion == "min_eigenvalue":
                w, V = np.linalg.eigh(Ma)
                parts: tuple = (w[0], V[:, 0], V[:, 0], None)
            else:
                w, vl, vr = scipy.linalg.eig(Ma, left=True, right=True)
                k = int(np.argmax(w.real))
                parts = (w[k].real, vl[:, k].conj(), vr[:, k], vl[:, k].conj() @ vr[:, k])
            self._key, self._parts = key, parts
        return self._parts

    def value(self, a) -> float:
        return self._decompose(a)[0]

    def gradient(self, a) -> np.ndarray:
        _, u, v, norm = self._decompose(a)
        if norm is None:  # d lambda_min / da_i = v^T S_i v
            return np.einsum("i,mij,j->m", u, self.M, v)
        # d lambda/da_i = u^H M_i v / (u^H v) for a simple eigenvalue (Wilkinson 1965).
        return (np.einsum("i,mij,j->m", u, self.M, v) / norm).real

    def __call__(self, a):
        """(value, gradient) at ``a``."""
        return self.value(a), self.gradient(a)


def solve_eigenvalue_slsqp(
    A,
    b,
    M0,
    M,
    *,
    criterion: str = "spectral_abscissa",
    threshold: float = 0.0,
    lower=0.0,
    upper=1.0,
    warm_start=None,
    chain: bool = True,
    ftol: float = 1e-10,
    max_iter: int = 200,
    feas_tol: float = 1e-6,
) -> SLSQPResult:
    r"""Reference solver: SLSQP on min sum(a^2) with an eigenvalue stability constraint.

    The paper-faithful "fmincon user" set-up: :math:`\min \sum_i a_i^2` s.t. :math:`Aa = b`,
    bounds, and either

    * ``criterion="spectral_abscissa"``: :math:`\max \operatorname{Re} \lambda(M(a)) \le
      -\text{threshold}` for a general (non-symmetric) affine matrix
      :math:`M(a) = M_0 + \sum_i a_i M_i`, e.g. the 6x6 state matrix (threshold = δ [1/s]);
    * ``criterion="min_eigenvalue"``: :math:`\lambda_{\min}(M(a)) \ge \text{threshold}` for a
      symmetric :math:`M(a)` such as the stiffness (threshold = μ [N·m/rad]).

    Frames are solved in order with SLSQP (Kraft 1988, DFVLR-FB 88-28, via
    :func:`scipy.optimize.minimize`), each warm-started from the previous frame's solution when
    ``chain`` is true. The equality rows are divided by max|A| so that SLSQP's internal
    feasibility test is in activation units. This is a local method on a non-smooth constraint
    (eigenvalue crossings), given as the generic competitor of :func:`solve_lmi_qp`.

    Parameters
    ----------
    A : array_like, shape (n_frames, k, n_muscles)
        Moment per unit activation (k equations: 3 for the single joint, 15 or 3 for the
        lumbar chain). [N·m]
    b : array_like, shape (n_frames, k)
        Required moment. [N·m]
    M0 : array_like, shape (n_frames, k, k)
        Activation-independent part of the constrained matrix.
    M : array_like, shape (n_frames, n_muscles, k, k)
        Matrix per unit activation.
    criterion : {"spectral_abscissa", "min_eigenvalue"}
    threshold : float
        δ for the spectral abscissa [1/s], μ for the smallest eigenvalue [unit of M].
    lower, upper : float or array_like, shape (n_muscles,)
        Activation bounds [-].
    warm_start : array_like, shape (n_muscles,) or (n_frames, n_muscles), optional
        Starting activations (for the first frame, or for every frame when 2-D). Default: the
        least-norm solution of ``A a = b`` clipped to the bounds.
    chain : bool
        Start each frame from the previous frame's solution (ignored for a 2-D ``warm_start``).
    ftol, max_iter : float, int
        SLSQP options.
    feas_tol : float
        Tolerance of the independent feasibility check reported in ``feasible``.

    Returns
    -------
    SLSQPResult
    """
    if criterion not in ("spectral_abscissa", "min_eigenvalue"):
        raise ValueError(
            f"criterion must be 'spectral_abscissa' or 'min_eigenvalue', got {criterion!r}"
        )
    A = np.asarray(A, dtype=float)
    if A.ndim != 3:
        raise ValueError(f"A must have shape (n_frames, k, n_muscles), got {A.shape}")
    n, k, m = A.shape
    b = _as_frames("b", b, n, (k,))
    M0 = np.asarray(M0, dtype=float)
    M = np.asarray(M, dtype=float)
    if M0.ndim != 3 or M0.shape[0] != n or M.shape != (n, m) + M0.shape[1:]:
        raise ValueError(
            "M0 must be (n_frames, k, k) and M (n_frames, n_muscles, k, k); "
            f"got {M0.shape}, {M.shape}"
        )
    lo = np.broadcast_to(np.asarray(lower, dtype=float), (m,))
    hi = np.broadcast_to(np.asarray(upper, dtype=float), (m,))
    x0_all = None if warm_start is None else np.asarray(warm_start, dtype=float)
    # SLSQP form c(a) >= 0: lambda_min - mu, or -max Re lambda - delta.
    sign = 1.0 if criterion == "min_eigenvalue" else -1.0
    out_a = np.empty((n, m))
    success = np.zeros(n, dtype=bool)
    eig = np.empty(n)
    iters = np.zeros(n, dtype=int)
    messages = []
    prev = None
    for f in range(n):
        sA = max(np.abs(A[f]).max(), 1e-300)
        Af, bf = A[f] / sA, b[f] / sA
        if x0_all is not None and x0_all.ndim == 2:
            x0 = x0_all[f]
        elif chain and prev is not None:
            x0 = prev
        elif x0_all is not None:
            x0 = x0_all
        else:
            x0 = np.linalg.lstsq(Af, bf, rcond=None)[0]
        value_grad = _EigenConstraint(M0[f], M[f], criterion)
        cons = [
            {"type": "eq", "fun": lambda a, Af=Af, bf=bf: Af @ a - bf, "jac": lambda a, Af=Af: Af},
            {
                "type": "ineq",
                "fun": lambda a, vg=value_grad: np.array([sign * vg.value(a) - threshold]),
                "jac": lambda a, vg=value_grad: sign * vg.gradient(a)[None, :],
            },
        ]
        with warnings.catch_warnings():
            # SLSQP warns when x0 is outside the bounds; clipping it is part of the set-up.
            warnings.simplefilter("ignore", RuntimeWarning)
            res = scipy.optimize.minimize(
                lambda a: (a @ a, 2.0 * a), np.clip(x0, lo, hi), jac=True, method="SLSQP",
                bounds=list(zip(lo, hi)), constraints=cons,
                options={"ftol": ftol, "maxiter": max_iter},
            )  # fmt: skip
        out_a[f] = np.clip(res.x, lo, hi)
        success[f] = res.success
        iters[f] = res.nit
        eig[f] = value_grad.value(out_a[f])
        messages.append(str(res.message))
        prev = out_a[f]
    resid = np.einsum("nim,nm->ni", A, out_a) - b
    eq_ok = np.all(
        np.abs(resid) <= feas_tol * (np.abs(A).max(axis=(1, 2)) + np.abs(b).max(axis=1))[:, None],
        axis=1,
    )
    scale = 1.0 + np.abs(M).max(axis=(1, 2, 3)) if criterion == "min_eigenvalue" else 1.0
    feasible = eq_ok & (sign * eig - threshold >= -feas_tol * scale)
    return SLSQPResult(
        a=out_a,
        success=success,
        feasible=feasible,
        objective=np.sum(out_a**2, axis=1),
        equality_residual=resid,
        eigenvalue=eig,
        iterations=iters,
        message=tuple(messages),
    )
