r"""Stability-constrained static optimisation of the lumbar chain, certified per frame.

Per frame, with the kinematic mode's equations ``A a = b``
(:func:`spinestab.mechanics.chain_problem.chain_problems`),

.. math::

    \min_a \sum_i a_i^2 \quad \text{s.t.} \quad A a = b, \quad 0 \le a \le 1, \quad
    C^T K(a) C \succeq \mu I,

with ``K(a) = K_0 + \sum_i a_i K_i`` the potential Hessian of the chain
(:func:`spinestab.mechanics.chain_stability.chain_stiffness_terms`; Bergmark 1989,
Cholewicki & McGill 1996), 15 x 15 with independent levels and 3 x 3 along the rhythm. The
problem is a semidefinite program; it is solved by the dual barrier Newton method of
:func:`spinestab.optimize.lmi.solve_lmi_qp` (15 equations and a 15 x 15 LMI, or 3 and
3 x 3), which returns the activations, a duality gap and the multipliers (the dual point)
of every frame.

Certificates, recomputed here from the returned multipliers ``(lambda, Z)`` rather than
taken from the solver: the Lagrange dual function

.. math::

    g(\lambda, Z) = \min_{0 \le a \le 1} \sum_i a_i^2 - \lambda^T (A a - b)
        - \langle Z, K(a) - \mu I \rangle

is separable in the fascicles (``a_i = clip(c_i / 2, 0, 1)``,
``c_i = (A^T\lambda)_i + \langle Z, K_i \rangle``) and, for ``Z \succeq 0``, a lower bound on
the optimum (weak duality; Boyd & Vandenberghe 2004, §5.2 and §5.9). An OPTIMAL frame has
``sum a^2 - g <= tol (1 + sum a^2)``; an INFEASIBLE frame is *certified* when
``g > m`` (m fascicles: ``sum a^2 <= m`` for every feasible point), which proves that no
activation in the box meets both the equations and the margin. Every frame's status is
reported; an infeasible frame carries ``best_margin``, the largest margin its equations
allow, and the activations achieving it.

The damping LMI (``damping_margin``, off by default): ``D(a) = C^T (sum_i a_i f_i' b_i
b_i^T) C ⪰ nu I`` on the fascicles' damping (``f_i'`` = dF/dLdot per unit activation), a
second block of the same solver, as in the single-joint optimisation: with ``nu > 0`` the
Hessian criterion at a frame at rest is the state matrix's eigenvalue criterion
(Kelvin-Tait-Chetaev). Its multiplier ``Z_d`` enters the dual function as ``<Z_d, D_i>``
per fascicle and ``-nu tr Z_d``; the frames that need it are solved on both full LMIs.

Work per frame: the plain min sum a^2 recruitment is solved on every frame (with
independent levels warm started from neighbouring frames,
:func:`~spinestab.optimize.chain_static.solve_warm`); where it meets the margin it is the
optimum (``Z = 0`` completes its certificate) and the LMI solver is called only on the
other frames. With independent levels no 15 x 15 Hessian term of a fascicle is built where
a relaxation below gives the optimum: the posture-dependent parts of the Hessian are kept
per frame (:class:`~spinestab.mechanics.chain_stability.ModeFrames`), from which the summed
Hessian at any activations (the plain recruitment's check, each relaxation's test) and the
terms ``U^T K_i U`` of a relaxation (from the per-body maps along ``q = U r``) are
evaluated; the full terms are built only on the frames solved on the full LMI (the
result's ``terms`` of every frame on first access). Along the rhythm (3 x 3) all are built
at once, which costs less than the check.

Subspaces of the weakest modes (independent levels). For an orthonormal basis ``U`` (15 x
r) the LMI ``U^T K(a) U ⪰ mu I`` is a relaxation of ``K(a) ⪰ mu I`` (it asks the margin
only along the columns of U). Where its optimum ``a*`` also meets the full LMI (smallest
eigenvalue of ``K(a*)`` at least ``mu - 1e-2 tol max_i ||K_i||_F``, the LMI solver's own
test), ``a*`` is the full problem's optimum, and ``Z = U Z_r U^T`` is a full multiplier
with the same dual value (``<Z, K_i> = <Z_r, U^T K_i U>``), PSD of rank <= r: the
certificate below is recomputed from the terms ``U^T K_i U`` and ``U^T K_0 U`` the frame
was solved on, which is the same dual function as from the full terms (the tests check it
against the full terms). The test of the full LMI scales its tolerance by the largest
``||U^T K_i U||_F``, which is at most ``max_i ||K_i||_F``: at least as strict as with the
full terms. The Hessian at the plain recruitment has 1-2 negative eigenvalues, then a gap;
the first basis is its 3 weakest eigenvectors, solved to a loose tolerance (1e-3: only its
optimum's weak directions are used), and each following round enlarges the basis of the
frames that miss the full LMI by the 3 weakest eigenvectors of ``K`` at the previous
round's optimum (QR of ``[U, v1, v2, v3]``; 6, then 9 modes). For consecutive frames
each basis is rotated within its span to the previous frame's (orthogonal Procrustes), so
that the chained warm starts of the LMI solver (a neighbour's multiplier) are expressed
in matching coordinates; without it the eigenvectors' arbitrary signs and order made
those starts stall the barrier. Frames that are INFEASIBLE or NOT_CONVERGED on a
relaxation (its best margin is not the full problem's), or still miss the full LMI at 9
modes, are solved on the full 15 x 15 LMI. A relaxation has a
Newton system of 15 + r(r+1)/2 dual variables instead of 135. ``subspace_dim`` reports the
basis size that gave each frame's optimum.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import numpy as np

from spinestab.errors import InputError
from spinestab.mechanics.chain import MODES, N_CHAIN_DOF, ChainModel, mode_matrix
from spinestab.mechanics.chain_dynamics import LevelLoads, level_loads
from spinestab.mechanics.chain_problem import ChainProblems, chain_problems, level_tension_sums
from spinestab.mechanics.chain_stability import (
    ChainStiffnessTerms,
    ModeFrames,
    chain_stiffness_terms,
    mode_frames,
)
from spinestab.optimize.chain_static import solve_warm
from spinestab.optimize.lmi import LMIMultipliers, LMIQPResult, solve_lmi_qp
from spinestab.optimize.qp import BoxQPResult, solve_box_qp
from spinestab.status import Status


@dataclass(frozen=True)
class ChainStabilityResult:
    """The certified stability-constrained optimisation of the chain (n frames, m
    fascicles, d = 15 independent or 3 reduced coordinates).

    Attributes
    ----------
    mode : str  kinematic mode.
    margin : float  required smallest eigenvalue of the (reduced) Hessian. [N·m/rad]
    bergmark_q : float  Bergmark's dimensionless muscle stiffness.
    problems : ChainProblems  the per-frame equations.
    terms : ChainStiffnessTerms  ``K(a) = H0 + sum_i a_i H_i`` in the mode's coordinates, of
        every frame (with independent levels built on first access: the optimisation
        needs them only on the frames whose plain recruitment misses the margin).
    plain : BoxQPResult  the unconstrained min sum a^2 recruitment (the same equations).
    solution : LMIQPResult  the solver's outcome (multipliers, iterations, best margins) on
        the frames whose plain recruitment misses the margin (or is not OPTIMAL); on the
        others the plain recruitment itself, with ``Z = 0``, its QP multipliers, dual
        value and iterations.
    activation : (n, m)  [-]; on INFEASIBLE frames the activations of ``best_margin``.
    status : (n,)  :class:`~spinestab.status.Status` per frame: OPTIMAL (the certificate
        holds at ``tol``: duality gap, equation residual and margin, as in
        :func:`~spinestab.optimize.lmi.solve_lmi_qp`), INFEASIBLE (the equations are
        attainable but not with the margin), EQUALITY_INFEASIBLE (not even the equations),
        NOT_CONVERGED.
    objective : (n,)  ``sum a^2``. [-]
    dual_bound : (n,)  the dual function ``g(lambda, Z)`` at the returned multipliers,
        recomputed from the terms (module docstring): a lower bound on the optimum. [-]
    duality_gap : (n,)  ``objective - dual_bound`` (feasible frames; NaN elsewhere). [-]
    multiplier_min_eigenvalue : (n,)  smallest eigenvalue of ``Z`` (>= 0 up to rounding for
        the bound to hold). [rad/(N·m)]
    certified_infeasible : (n,) bool  ``dual_bound > m`` with ``Z ⪰ 0``: a proof that the
        frame has no feasible activation.
    min_eigenvalue : (n,)  smallest eigenvalue of ``K(a)`` at the returned activations, from
        the terms. [N·m/rad]
    plain_min_eigenvalue : (n,)  the same at the plain recruitment. [N·m/rad]
    best_margin : (n,)  on INFEASIBLE frames, the largest reachable smallest eigenvalue
        [N·m/rad]; NaN elsewhere.
    equality_residual : (n, k)  ``A a - b``. [N·m]
    force : (n, m)  total tension. [N]
    loads : LevelLoads  compression and shears of every level at ``activation``. [N]
    subspace_dim : (n,) int  the size r of the basis whose relaxation ``U^T K(a) U ⪰ margin
        I`` gave the frame's optimum (module docstring); 0 where the plain recruitment is
        the optimum, d where the LMI solver ran on the full d x d LMI.
    damping_margin : float or None  the required smallest eigenvalue of the muscle damping
        ``D(a) = C^T (sum_i a_i f_i' b_i b_i^T) C`` (the damping LMI), or None. [N·m·s/rad]
    damping_min_eigenvalue, plain_damping_min_eigenvalue : (n,)  its smallest eigenvalue
        at the returned and at the plain recruitment, with or without the damping LMI
        (computed on first access). [N·m·s/rad]
    """

    mode: str
    margin: float
    bergmark_q: float
    problems: ChainProblems
    _terms: object = field(repr=False, compare=False)  # the terms, or a builder of them
    plain: BoxQPResult
    solution: LMIQPResult
    activation: np.ndarray
    status: np.ndarray
    objective: np.ndarray
    dual_bound: np.ndarray
    duality_gap: np.ndarray
    multiplier_min_eigenvalue: np.ndarray
    certified_infeasible: np.ndarray
    min_eigenvalue: np.ndarray
    plain_min_eigenvalue: np.ndarray
    best_margin: np.ndarray
    equality_residual: np.ndarray
    force: np.ndarray
    loads: LevelLoads
    subspace_dim: np.ndarray
    damping_margin: float | None = None
    _damping: object = field(default=None, repr=False, compare=False)  # _Damping or builder

    @functools.cached_property
    def _damping_terms(self) -> _Damping:
        d = self._damping
        return d if isinstance(d, _Damping) else d()  # type: ignore[operator]

    @functools.cached_property
    def damping_min_eigenvalue(self) -> np.ndarray:
        """(n,) smallest eigenvalue of the fascicles' damping at ``activation`` (class
        docstring; computed on first access). [N·m·s/rad]"""
        return self._damping_terms.min_eigenvalue(self.activation)

    @functools.cached_property
    def plain_damping_min_eigenvalue(self) -> np.ndarray:
        """(n,) the same at the plain recruitment. [N·m·s/rad]"""
        return self._damping_terms.min_eigenvalue(np.clip(self.plain.a, 0.0, 1.0))

    @functools.cached_property
    def terms(self) -> ChainStiffnessTerms:
        """The Hessian terms of every frame (class docstring)."""
        t = self._terms
        return t if isinstance(t, ChainStiffnessTerms) else t()  # type: ignore[operator]

    @property
    def multipliers(self):
        """The dual point ``(lambda (n, k), Z (n, d, d))`` of every frame (the damping LMI's
        multiplier is ``solution.multipliers.damping``)."""
        m = self.solution.multipliers
        return m.equality, m.stiffness

    @property
    def coactivation(self) -> np.ndarray:
        """Activation added to the plain recruitment (n, m) [-] (negative where lowered)."""
        return self.activation - self.plain.a

    def report(self, frames=None) -> list[str]:
        """One line per frame: status, sum a^2, smallest eigenvalue, certificate."""
        frames = range(self.status.size) if frames is None else frames
        lines = []
        for f in frames:
            st = Status(int(self.status[f]))
            line = (
                f"frame {f}: {st.name}, sum a^2 {self.objective[f]:.6g}, "
                f"min eig {self.min_eigenvalue[f]:+.4g} N·m/rad (plain "
                f"{self.plain_min_eigenvalue[f]:+.4g}), dual bound {self.dual_bound[f]:.6g}"
            )
            if self.damping_margin is not None:
                line += f", damping min eig {self.damping_min_eigenvalue[f]:.4g} N·m·s/rad"
            if st == Status.INFEASIBLE:
                line += (
                    f", best margin {self.best_margin[f]:+.4g} N·m/rad, certified "
                    f"{bool(self.certified_infeasible[f])}"
                )
            lines.append(line)
        return lines


def _check_inputs(model, q, mode, margin, bergmark_q, tol, damping_margin=None) -> np.ndarray:
    if not isinstance(model, ChainModel):
        raise InputError(f"chain: must be a ChainModel, got {type(model).__name__}")
    if mode not in MODES:
        raise InputError(f"mode: {mode!r} is not a kinematic mode; allowed: {', '.join(MODES)}")
    for name, value, low in (("bergmark_q", bergmark_q, 0.0), ("tol", tol, 0.0)):
        if not (isinstance(value, (int, float)) and np.isfinite(value) and value > low):
            raise InputError(f"{name}: must be a finite number > {low:g}, got {value!r}")
    if not (isinstance(margin, (int, float)) and np.isfinite(margin)):
        raise InputError(f"margin: must be a finite number [N·m/rad], got {margin!r}")
    if damping_margin is not None and not (
        isinstance(damping_margin, (int, float)) and np.isfinite(damping_margin)
        and damping_margin >= 0
    ):  # fmt: skip
        raise InputError(
            f"damping_margin: must be None or a finite number >= 0 [N·m·s/rad], "
            f"got {damping_margin!r}"
        )
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != N_CHAIN_DOF or q.shape[0] < 1:
        raise InputError(f"q: must have shape (n_frames, {N_CHAIN_DOF}) [rad], got {q.shape}")
    if not np.all(np.isfinite(q)):
        f = int(np.flatnonzero(~np.isfinite(q).all(axis=1))[0])
        raise InputError(f"q: frame {f} holds NaN or inf; allowed: finite angles [rad]")
    if mode != "independent":
        C = mode_matrix(model, mode)
        off = np.abs(q - (q @ C) @ np.linalg.pinv(C.T @ C) @ C.T).max(axis=1)
        if np.any(off > 1e-9):
            f = int(np.argmax(off))
            raise InputError(
                f"q: frame {f} is {off[f]:.3g} rad off the {mode!r} mode's range q = C r; "
                "allowed: postures built as mode_matrix(chain, mode) @ r"
            )
    return q


def chain_stability_optimization(
    model: ChainModel,
    q,
    qd=None,
    qdd=None,
    *,
    bergmark_q: float,
    mode: str = "independent",
    margin: float = 0.0,
    external_moment_S=None,
    consecutive: bool = False,
    tol: float = 1e-7,
    max_iter: int = 1000,
    subspace: bool = True,
    damping_margin: float | None = None,
) -> ChainStabilityResult:
    """Minimum sum a^2 recruitment of the chain with its potential Hessian ``⪰ margin I``
    (and, with ``damping_margin``, its muscle damping ``⪰ damping_margin I``).

    Parameters
    ----------
    model : ChainModel
    q, qd, qdd : (n, 15)  level angles, rates, accelerations [rad, rad/s, rad/s^2]; in a
        reduced mode on the mode's range (``mode_matrix(model, mode) @ r``).
    bergmark_q : Bergmark's dimensionless muscle stiffness (> 0).
    mode : ``independent`` (15 equations, 15 x 15 LMI) | ``rhythm`` | ``l5s1`` (3 and 3 x 3).
    margin : required smallest eigenvalue of the Hessian in the mode's coordinates. [N·m/rad]
    external_moment_S : (n, 3) or (3,), optional  pure moment on the torso, S. [N·m]
    consecutive : the frames are consecutive samples of one movement (warm starts).
    tol : certificate tolerance of :func:`spinestab.optimize.lmi.solve_lmi_qp`.
    max_iter : Newton iteration limit per phase (that of
        :func:`~spinestab.optimize.lmi.solve_lmi_qp`: where the reachable margin is only a
        little above the required one the barrier takes several hundred steps; at 200,
        14 frames of three movements at q = 2 with 20 N·m/rad ended NOT_CONVERGED).
    subspace : with independent levels, solve the LMI first on the subspaces of the weakest
        modes (module docstring; the same optimum and certificate); False: on the full
        15 x 15 LMI at once.
    damping_margin : required smallest eigenvalue of the fascicles' damping in the mode's
        coordinates, ``D(a) = C^T (sum_i a_i f_i' b_i b_i^T) C`` (``f_i'`` the active
        force's derivative in the lengthening velocity at the motion's velocity, per unit
        activation), a second LMI [N·m·s/rad]; None: none. With it positive, at a frame at
        rest the Hessian criterion is the eigenvalue criterion of the state matrix
        (Kelvin-Tait-Chetaev), as in the single-joint optimisation
        (:class:`spinestab.optimize.static.StabilityConstraint`). The frames that need it are
        solved on the full LMIs (no subspace relaxation).
    """
    q = _check_inputs(model, q, mode, margin, bergmark_q, tol, damping_margin)
    problems = chain_problems(model, q, qd, qdd, mode=mode, external_moment_S=external_moment_S)
    C = None if mode == "independent" else mode_matrix(model, mode)
    muscle = problems.muscle
    args = (model, q, muscle.active_per_activation, muscle.passive)
    q_b, geometry = float(bergmark_q), problems.geometry
    build = functools.partial(chain_stiffness_terms, *args, bergmark_q=q_b, C=C, geometry=geometry)
    # With independent levels the 15 x 15 terms of every fascicle cost more than the LMI
    # solve: the plain recruitment is checked with the summed Hessian of the kept parts, the
    # relaxations' terms come from them, and the full terms are built only on the frames
    # solved on the full LMI. Along a reduced mode all are built at once (cheaper).
    frames = None
    if C is None:
        kept = functools.partial(mode_frames, *args, bergmark_q=q_b, geometry=geometry)
        frames = _KeptFrames(kept, q.shape[0])
    return _optimize(
        model,
        problems,
        build if C is None else build(),
        frames,
        bergmark_q=float(bergmark_q),
        margin=float(margin),
        consecutive=consecutive,
        tol=tol,
        max_iter=max_iter,
        subspace=subspace,
        damping_margin=damping_margin,
    )


def solve_chain_stability(
    model: ChainModel,
    problems: ChainProblems,
    terms: ChainStiffnessTerms,
    *,
    bergmark_q: float,
    margin: float,
    consecutive: bool = False,
    tol: float = 1e-7,
    max_iter: int = 1000,
    subspace: bool = True,
) -> ChainStabilityResult:
    """The optimisation of :func:`chain_stability_optimization` on equations and Hessian
    terms already built (e.g. to time the solver alone)."""
    return _optimize(
        model,
        problems,
        terms,
        None,
        bergmark_q=bergmark_q,
        margin=margin,
        consecutive=consecutive,
        tol=tol,
        max_iter=max_iter,
        subspace=subspace,
    )


def _terms_rows(terms: ChainStiffnessTerms, rows: np.ndarray) -> ChainStiffnessTerms:
    return ChainStiffnessTerms(
        H0=terms.H0[rows], H=terms.H[rows], per_tension=terms.per_tension[rows]
    )


@dataclass(frozen=True)
class _TermsFrames:
    """Prebuilt terms with the interface of :class:`ModeFrames` (``take``, ``hessian`` at
    activations, ``projected`` on a basis per frame)."""

    terms: ChainStiffnessTerms
    frames: np.ndarray

    def take(self, rows) -> _TermsFrames:
        return _TermsFrames(_terms_rows(self.terms, rows), self.frames[rows])

    def check(self, activation, margin, unsolved):
        """(the Hessian (n, d, d) and its smallest eigenvalue (n,) at ``activation``, the
        frames that miss ``margin`` or are ``unsolved``, their parts)."""
        K = self.hessian(activation)
        eig = np.linalg.eigvalsh(K)[:, 0]
        rows = np.flatnonzero(~(eig >= margin) | unsolved)
        return K, eig, rows, self if rows.size == eig.size else self.take(rows)

    def hessian(self, activation) -> np.ndarray:
        return self.terms.hessian(activation)

    def projected(self, U):
        Ut = np.swapaxes(U, 1, 2)
        H0r = Ut @ self.terms.H0 @ U
        Hr = Ut[:, None] @ (self.terms.H @ U[:, None])  # U^T H_i U, every fascicle at once
        return 0.5 * (H0r + np.swapaxes(H0r, 1, 2)), 0.5 * (Hr + np.swapaxes(Hr, 2, 3))


#: Frames per chunk of the kept Hessian parts of every frame: their memory (about 0.25 MB
#: per frame, 0.35 with the curvature weights of a relaxation; the full terms take 0.8) is
#: bounded by one chunk and the frames the LMI solver needs.
_KEPT_CHUNK = 128


@dataclass(frozen=True)
class _KeptFrames:
    """The kept Hessian parts (:class:`ModeFrames`) of n frames, built ``build(frames=...)``
    chunk by chunk: :meth:`check` keeps only those of the frames the LMI solver needs."""

    build: object
    n: int

    def check(self, activation, margin, unsolved):
        """As :meth:`_TermsFrames.check`."""
        K = np.empty((self.n, N_CHAIN_DOF, N_CHAIN_DOF))
        eig = np.empty(self.n)
        keep, rows = [], []
        for lo in range(0, self.n, _KEPT_CHUNK):
            idx = np.arange(lo, min(self.n, lo + _KEPT_CHUNK))
            part = self.build(frames=idx)  # type: ignore[operator]
            K[idx] = part.hessian(activation[idx])
            eig[idx] = np.linalg.eigvalsh(K[idx])[:, 0]
            need = np.flatnonzero(~(eig[idx] >= margin) | unsolved[idx])
            if need.size:
                keep.append(part if need.size == idx.size else part.take(need))
                rows.append(idx[need])
        if not keep:
            return K, eig, np.zeros(0, dtype=np.int64), None
        return K, eig, np.concatenate(rows), ModeFrames.concatenate(keep)


# Basis sizes of the subspace rounds (module docstring). The chain's Hessian at the plain
# recruitment has 1-2 negative eigenvalues, then a gap (12-18, then >= 80 N·m/rad); at the
# optimum of the 3-mode relaxation other modes reach the margin, so each round adds the 3
# weakest eigenvectors of the full Hessian at the previous round's optimum.
_SUBSPACE_DIMS = (3, 6, 9)
# The first round only finds those directions: it is solved to this looser tolerance.
_FIRST_TOL = 1e-3


@dataclass
class _Outcome:
    """What the LMI rounds leave per frame (n frames), and per solved group of frames the
    terms its certificate is recomputed from: ``(frames, H0, H, Z, h_scale)`` with the
    terms and multiplier in the basis of the group's LMI (d x d, or r x r on a
    relaxation; ``h_scale`` the largest ``||H_i||_F`` there)."""

    a: np.ndarray
    lam: np.ndarray
    Z: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    best: np.ndarray
    solver_dual: np.ndarray
    lmi_eig: np.ndarray
    dim: np.ndarray
    min_eig: np.ndarray
    groups: list = field(default_factory=list)
    #: With the damping LMI: its multiplier (n, d, d), the best damping margins (n,), and
    #: per solved group ``(frames, T, Zd, t_scale)`` for the certificate.
    Zd: np.ndarray | None = None
    best_damping: np.ndarray | None = None
    damping_groups: list = field(default_factory=list)

    def store_damping(self, f, sol, T) -> None:
        """The damping LMI's multiplier and best margin of the solver's outcome ``sol`` on
        the frames ``f``, with the damping terms ``T`` it solved."""
        assert self.Zd is not None and self.best_damping is not None
        Zd = sol.multipliers.damping
        self.Zd[f], self.best_damping[f] = Zd, sol.best_damping_margin
        scale = np.sqrt(np.sum(T**2, axis=(2, 3))).max(axis=1, initial=0.0)
        self.damping_groups.append((f, T, Zd, scale))

    def store(self, f, sol, H0, H, U, lmin, r) -> None:
        """The LMI solver's outcome ``sol`` on the frames ``f`` with the terms it solved
        (H0, H); ``U`` (f, d, r): the bases of a relaxation (its multiplier embedded as
        U Z_r U^T), or None; ``lmin`` the smallest eigenvalue of the full Hessian at the
        returned activations."""
        self.a[f], self.lam[f] = sol.a, sol.multipliers.equality
        Zr = sol.multipliers.stiffness
        self.Z[f] = Zr if U is None else U @ Zr @ np.swapaxes(U, 1, 2)
        self.status[f], self.best[f] = sol.status, sol.best_margin
        self.solver_dual[f] = sol.dual_objective
        self.lmi_eig[f], self.dim[f], self.min_eig[f] = lmin, r, lmin
        scale = np.sqrt(np.sum(H**2, axis=(2, 3))).max(axis=1, initial=0.0)
        self.groups.append((f, H0, H, Zr, scale))


def _subspace_solve(A, b, lam0, sub, U, rows, out, *, margin, chain, tol, max_iter):
    """The LMI on the subspaces of the weakest modes (module docstring), frames ``rows``
    with the equations ``A``, ``b``, the plain QP's multipliers ``lam0``, their Hessian
    parts ``sub`` (:class:`ModeFrames` or :class:`_TermsFrames`) and the first bases ``U``
    (rows, d, 3). Frames whose relaxed optimum meets the full LMI are stored in ``out``;
    returns the indices (into ``rows``) of the others.

    The relaxation's terms ``U^T H_i U`` come from ``sub.projected`` (no d x d term per
    fascicle), the full Hessian at its optimum from ``sub.hessian``. The tolerance of the
    full LMI's test is scaled by the largest ``||U^T H_i U||_F``, at most the largest
    ``||H_i||_F`` (a projection on orthonormal columns): the test is at least as strict
    as the solver's own on the full terms."""
    todo = np.arange(rows.size)
    left = []
    for k, r in enumerate(_SUBSPACE_DIMS):
        first = k == 0 and tol < _FIRST_TOL
        part = sub if todo.size == rows.size else sub.take(todo)
        if chain:
            U = _aligned(U)
        H0r, Hr = part.projected(U)
        sol = solve_lmi_qp(
            A[todo],
            b[todo],
            H0r,
            Hr,
            margin=margin,
            equality_multipliers=lam0[todo],
            chain=chain,
            check=False,  # projections of the model's symmetrised terms
            tol=_FIRST_TOL if first else tol,
            max_iter=max_iter,
        )
        out.iterations[rows[todo]] += sol.iterations
        # The relaxation's optimum is the full problem's where it meets the full LMI (as
        # strictly as the solver's own iterates: a hundredth of the certificate's tolerance).
        w, V = np.linalg.eigh(part.hessian(sol.a))
        solved = sol.status == Status.OPTIMAL
        h_scale = np.sqrt(np.sum(Hr**2, axis=(2, 3))).max(axis=1, initial=0.0)
        met = solved & (w[:, 0] >= margin - 1e-2 * tol * h_scale) & (not first)
        if met.any():
            out.store(rows[todo[met]], _rows_of(sol, met), H0r[met], Hr[met], U[met], w[met, 0], r)
        left.append(todo[~solved])  # INFEASIBLE / NOT_CONVERGED: the full LMI decides
        grow = solved & ~met
        if k + 1 == len(_SUBSPACE_DIMS):
            left.append(todo[grow])
            break
        add = _SUBSPACE_DIMS[k + 1] - r
        U = np.linalg.qr(np.concatenate([U[grow], V[grow, :, :add]], axis=2))[0]
        todo = todo[grow]
        if not todo.size:
            break
    return np.sort(np.concatenate(left))


def _aligned(U: np.ndarray) -> np.ndarray:
    """The bases ``U`` (k, d, r), each rotated within its span to the one before it:
    ``U_i Q_i`` with ``Q_i`` the orthogonal factor of the polar decomposition of
    ``U_i^T U_{i-1}`` (after its own rotation), the orthogonal Procrustes solution (Golub &
    Van Loan 2013, §6.4.1). A relaxation depends only on the span, so its optimum is the
    same; what changes is its multiplier's coordinates: eigenvectors come with arbitrary
    signs and order, and a neighbouring frame's ``Z_r`` seeds a chained solve
    (``solve_lmi_qp(chain=True)``) only where the two bases agree."""
    U = np.array(U, dtype=float)
    for i in range(1, U.shape[0]):
        W, _, Vt = np.linalg.svd(U[i].T @ U[i - 1])
        U[i] = U[i] @ (W @ Vt)
    return U


def _rows_of(sol: LMIQPResult, keep: np.ndarray) -> LMIQPResult:
    """The per-frame fields of ``sol`` on the frames ``keep`` (the ones _Outcome reads)."""
    m = sol.multipliers
    return dataclasses.replace(
        sol,
        a=sol.a[keep],
        status=sol.status[keep],
        dual_objective=sol.dual_objective[keep],
        best_margin=sol.best_margin[keep],
        multipliers=LMIMultipliers(
            equality=m.equality[keep], stiffness=m.stiffness[keep], damping=None
        ),
    )


def _plain_qp(A, b, max_iter) -> BoxQPResult:
    """The plain min sum a^2 recruitment of every frame (tolerance 1e-9): with more than
    three equations warm started from neighbouring frames (and compiled where numba is
    installed) by :func:`~spinestab.optimize.chain_static.solve_warm`, the frames it
    leaves not OPTIMAL again by :func:`~spinestab.optimize.qp.solve_box_qp` with
    ``max_iter``; the minimiser is unique, the start changes the path, not the solution."""
    if A.shape[1] <= 3:
        return solve_box_qp(A, b, lower=0.0, upper=1.0, tol=1e-9, max_iter=max_iter)
    plain = solve_warm(A, b, tol=1e-9)
    ok = plain.status == Status.OPTIMAL
    if ok.all():
        return plain
    redo = np.flatnonzero(~ok)
    again = solve_box_qp(A[redo], b[redo], lower=0.0, upper=1.0, tol=1e-9, max_iter=max_iter)
    return BoxQPResult.merged(A.shape[0], [(np.flatnonzero(ok), plain.take(ok)), (redo, again)])


@dataclass(frozen=True)
class _Damping:
    """The fascicles' damping per unit activation in the mode's coordinates,
    ``f_i' b_i b_i^T`` with ``b`` (n, m, d) the moment arms ``C^T dL/dq`` and ``fv`` (n, m)
    ``dF/dLdot`` per unit activation at the motion's lengthening velocities."""

    b: np.ndarray
    fv: np.ndarray

    @classmethod
    def of(cls, model: ChainModel, problems: ChainProblems) -> _Damping:
        C = mode_matrix(model, problems.mode)
        b = np.einsum("nmk,kd->nmd", problems.geometry.moment_arm, C)
        return cls(b=b, fv=problems.muscle.dforce_dvelocity(np.ones(model.n_muscles)))

    def min_eigenvalue(self, activation) -> np.ndarray:
        """Smallest eigenvalue of ``D(a)`` (n,) at activations (n, m). [N·m·s/rad]"""
        w = (np.asarray(activation) * self.fv)[..., None] * self.b
        return np.linalg.eigvalsh(np.swapaxes(w, 1, 2) @ self.b)[:, 0]

    def terms(self, rows) -> np.ndarray:
        """The per-fascicle damping (r, m, d, d) of the frames ``rows``."""
        b = self.b[rows]
        return self.fv[rows][..., None, None] * b[..., :, None] * b[..., None, :]


def _optimize(
    model,
    problems,
    terms,
    frames,
    *,
    bergmark_q,
    margin,
    consecutive,
    tol,
    max_iter,
    subspace,
    damping_margin=None,
) -> ChainStabilityResult:
    """The optimisation (module docstring): the plain QP on every frame, the LMI solver on
    the frames whose plain recruitment misses the margin, the certificates recomputed.
    ``terms``: the Hessian terms of every frame, or (with ``frames``, the kept Hessian
    parts of every frame, :class:`_KeptFrames`) a builder ``terms(frames=...)`` of those of
    some frames."""
    A, b = problems.A_eq, problems.b_eq
    n, _, m = A.shape
    plain = _plain_qp(A, b, max_iter)
    a_plain = np.clip(plain.a, 0.0, 1.0)
    muscle = problems.muscle
    if frames is None:
        frames = _TermsFrames(terms, np.arange(n))
    # The LMI solver on the frames the plain recruitment leaves unstable (or does not solve);
    # elsewhere that recruitment is the optimum, with Z = 0 completing its certificate.
    K_plain, plain_eig, rows, sub = frames.check(a_plain, margin, plain.status != Status.OPTIMAL)
    d = K_plain.shape[-1]
    damped = damping_margin is not None
    # The damping only where it is constrained (or, for the report, on first access).
    damping = _Damping.of(model, problems) if damped else None
    if damping is not None:  # the frames whose plain recruitment misses the damping margin
        plain_damping = damping.min_eigenvalue(a_plain)
        rows = np.union1d(rows, np.flatnonzero(~(plain_damping >= damping_margin)))
    out = _Outcome(
        a=np.array(plain.a, dtype=float),
        lam=np.array(plain.multipliers, dtype=float),
        Z=np.zeros((n, d, d)),
        status=np.full(n, Status.OPTIMAL, dtype=np.asarray(plain.status).dtype),
        iterations=np.array(plain.iterations),
        best=np.full(n, np.nan),
        solver_dual=np.full(n, np.nan),
        lmi_eig=plain_eig.copy(),
        dim=np.zeros(n, dtype=np.int64),
        min_eig=plain_eig.copy(),
        Zd=np.zeros((n, d, d)) if damped else None,
        best_damping=np.full(n, np.nan) if damped else None,
    )
    if rows.size:
        out.iterations[rows] = 0  # the solver's Newton iterations (summed over its rounds)
        opts = dict(chain=consecutive, tol=tol, max_iter=max_iter)
        left = np.arange(rows.size)
        if subspace and d > _SUBSPACE_DIMS[-1] and not damped:
            weakest = np.linalg.eigh(K_plain[rows])[1][:, :, : _SUBSPACE_DIMS[0]]
            left = _subspace_solve(
                A[rows], b[rows], plain.multipliers[rows], sub, weakest, rows, out,
                margin=margin, **opts,
            )  # fmt: skip
        if left.size:  # the full d x d LMI
            f = rows[left]
            if damped:  # ``sub`` holds the frames that miss the stiffness margin only
                built = isinstance(terms, ChainStiffnessTerms)
                part = _terms_rows(terms, f) if built else terms(frames=f)
                assert damping is not None
                T = damping.terms(f)
                extra = dict(T0=np.zeros((f.size, d, d)), T=T, damping_margin=damping_margin)
            elif isinstance(sub, _TermsFrames):
                part = sub.terms if left.size == rows.size else _terms_rows(sub.terms, left)
                extra = {}
            else:
                part = terms(frames=f)
                extra = {}
            sol = solve_lmi_qp(
                A[f],
                b[f],
                part.H0,
                part.H,
                margin=margin,
                equality_multipliers=plain.multipliers[f],
                check=False,  # built from the model: finite, symmetrised
                **extra,
                **opts,
            )
            out.iterations[f] += sol.iterations
            out.store(
                f, sol, part.H0, part.H, None, np.linalg.eigvalsh(part.hessian(sol.a))[:, 0], d
            )
            out.lmi_eig[f] = sol.lmi_min_eigenvalue
            if damped:
                out.store_damping(f, sol, T)
    a, lam, Z, status = out.a, out.lam, out.Z, out.status
    # The dual function at the returned multipliers (module docstring), from the terms each
    # frame was solved on: <Z, H_i> = <Z_r, U^T H_i U> for Z = U Z_r U^T.
    c = np.einsum("nkm,nk->nm", A, lam)
    h_scale = np.zeros(n)
    shift = np.zeros(n)
    for f, H0g, Hg, Zg, scale in out.groups:
        c[f] += np.einsum("nde,nmde->nm", Zg, Hg)
        shift[f] = np.einsum("nde,nde->n", Zg, H0g - margin * np.eye(Zg.shape[-1]))
        h_scale[f] = scale
    t_scale = np.zeros(n)
    for f, Tg, Zg, scale in out.damping_groups:  # <Zd, T(a) - nu I>, T_0 = 0
        c[f] += np.einsum("nde,nmde->nm", Zg, Tg)
        shift[f] -= damping_margin * np.trace(Zg, axis1=1, axis2=2)
        t_scale[f] = scale
    a_min = np.clip(0.5 * c, 0.0, 1.0)
    dual = np.einsum("nm,nm->n", a_min, a_min - c) + np.einsum("nk,nk->n", lam, b) - shift
    z_min = np.linalg.eigvalsh(0.5 * (Z + np.swapaxes(Z, 1, 2)))[:, 0]
    z_scale = 1.0 + np.abs(Z).max(axis=(1, 2))
    psd = z_min >= -1e-12 * z_scale
    Zd = out.Zd
    if Zd is not None:
        zd_min = np.linalg.eigvalsh(0.5 * (Zd + np.swapaxes(Zd, 1, 2)))[:, 0]
        psd &= zd_min >= -1e-12 * (1.0 + np.abs(Zd).max(axis=(1, 2)))
    objective = np.sum(a**2, axis=1)
    residual = np.einsum("nkm,nm->nk", A, a) - b
    min_eig = out.min_eig
    damping_eig = damping.min_eigenvalue(a) if damping is not None else None
    # The solver stops when its iterate meets the certificate a hundred times more tightly
    # than ``tol``; on 15 x 15 frames whose optimum makes the Hessian singular in several
    # directions its Newton steps can stall between the two. Such a frame is OPTIMAL when the
    # certificate of solve_lmi_qp holds at ``tol``, recomputed here from the terms.
    met = (
        psd
        & (objective - dual <= tol * (1.0 + objective))
        & np.all(
            np.abs(residual) <= tol * (np.abs(A).max(axis=(1, 2)) + np.abs(b).max(axis=1))[:, None],
            axis=1,
        )
        & (min_eig >= margin - tol * h_scale)
        & (damping_eig is None or (damping_eig >= damping_margin - tol * t_scale))
    )
    solver_status = status.copy()
    status[(status == Status.NOT_CONVERGED) & met] = Status.OPTIMAL
    feasible = (status == Status.OPTIMAL) | (status == Status.NOT_CONVERGED)
    certified = (status == Status.INFEASIBLE) & psd & (dual > m)
    force = a * muscle.active_per_activation + muscle.passive
    loads = level_loads(problems.dynamics, level_tension_sums(problems, force)[1])
    plain_rows = np.ones(n, dtype=bool)
    plain_rows[rows] = False
    solver_dual = out.solver_dual
    solver_dual[plain_rows] = dual[plain_rows]  # the QP's dual value (Z = 0)
    solution = LMIQPResult(
        a=a,
        status=solver_status,
        objective=objective,
        dual_objective=solver_dual,
        duality_gap=objective - solver_dual,
        equality_residual=residual,
        lmi_min_eigenvalue=out.lmi_eig,
        damping_min_eigenvalue=damping_eig,
        multipliers=LMIMultipliers(equality=lam, stiffness=Z, damping=Zd if damped else None),
        iterations=out.iterations,
        best_margin=out.best,
        best_damping_margin=out.best_damping if damped else None,
    )
    return ChainStabilityResult(
        mode=problems.mode,
        margin=margin,
        bergmark_q=bergmark_q,
        problems=problems,
        _terms=terms,
        plain=plain,
        solution=solution,
        activation=a,
        status=status,
        objective=objective,
        dual_bound=dual,
        duality_gap=np.where(feasible, objective - dual, np.nan),
        multiplier_min_eigenvalue=z_min,
        certified_infeasible=certified,
        min_eigenvalue=min_eig,
        plain_min_eigenvalue=plain_eig,
        best_margin=np.where(status == Status.INFEASIBLE, out.best, np.nan),
        equality_residual=residual,
        force=force,
        loads=loads,
        subspace_dim=out.dim,
        damping_margin=None if damping_margin is None else float(damping_margin),
        _damping=damping
        if damping is not None
        else functools.partial(_Damping.of, model, problems),
    )


def group_activation(model: ChainModel, activation) -> dict[str, np.ndarray]:
    """Sum of squared activations per anatomical group (n,) for each group of ``model``."""
    a = np.atleast_2d(np.asarray(activation, dtype=float))
    groups = np.array(model.groups)
    return {g: np.sum(a[:, groups == g] ** 2, axis=1) for g in dict.fromkeys(model.groups)}


__all__ = [
    "ChainStabilityResult",
    "chain_stability_optimization",
    "group_activation",
    "solve_chain_stability",
]
