r"""The paper's eigenvalue criterion inside the chain's stability-constrained optimisation.

The certified optimisation of :mod:`spinestab.optimize.chain_lmi` constrains the potential
Hessian (the energy criterion of Bergmark 1989 and Cholewicki & McGill 1996). The paper's
own constraint (eq. 9) is on the eigenvalues of the linearised system: ``max Re eig A(a) <
0`` for the frozen-time state matrix with every velocity-dependent term along the motion
(``A0`` of :func:`spinestab.analysis.chain_motion.chain_motion_loop`, no feedback). At a
frame at rest with positive definite damping the two criteria are the same (Kelvin-Tait-
Chetaev); along a motion they are not (``docs/multilevel.md``: on ``multilevel-case1`` the
two differ by up to 0.61 1/s and, at one frame of 51, in sign).

**The state matrix is affine in the activations.** With the kinematics fixed, the tensions
``F_i = a_i f_i + P_i`` and the damping ``dF_i/dLdot = a_i f_i'`` (``f_i'`` the active
force's derivative in the lengthening velocity per unit activation) are affine in ``a``,
and so are the chain's stiffness and damping along the motion,

.. math::
    K(a) = K_0 + \sum_i a_i \big(K^{pot}_i + f_i' b_i (H_i \dot r)^T\big), \qquad
    D(a) = D_0 + \sum_i a_i f_i' b_i b_i^T,

(``K^pot_i = f_i C^T h_i C`` of :func:`~spinestab.mechanics.chain_stability.
chain_stiffness_terms`, Bergmark's muscle stiffness; ``b_i = C^T nabla L_i``, ``H_i = C^T
nabla^2 L_i C``; ``K_0``, ``D_0`` the passive, gravity, disc, inertial and external-moment
parts, those of the loop at ``a = 0``), with the mass matrix ``M`` independent of ``a``:

.. math::
    A(a) = A_0 + \sum_i a_i A_i, \qquad
    A_i = \begin{pmatrix} 0 & 0 \\ -M^{-1} K_i & -M^{-1} D_i \end{pmatrix}.

:func:`chain_state_matrix_terms` builds them (its test: ``A_0 + sum a_i A_i`` equals the
loop's ``A0`` at random activations to rounding).

**The optimisation** (:func:`chain_eigenvalue_optimization`), per frame:

1. the plain min sum a^2 recruitment, and the certified optimum of the energy LMI at the
   stiffness margin ``lmi_margin`` (:func:`~spinestab.optimize.chain_lmi.
   chain_stability_optimization`);
2. where the plain recruitment meets the eigenvalue criterion it is the optimum (the
   unconstrained minimiser is feasible): OPTIMAL;
3. where the certified LMI point meets it, that point: FEASIBLE (a certified point of the
   energy criterion that also meets the eigenvalue criterion; its optimality for the
   eigenvalue criterion is not certified, since that constraint is not convex);
4. elsewhere (the LMI point misses the criterion, or the energy LMI has no solution while
   the eigenvalue criterion, with a non-symmetric stiffness along the motion, may still be
   met) SLSQP on ``max Re eig A(a) <= -threshold`` (Kraft 1988, the paper's "fmincon"
   set-up, :func:`~spinestab.optimize.slsqp.solve_eigenvalue_slsqp`, with the gradient
   ``Re(u^H A_i v) / (u^H v)`` of a simple eigenvalue, Wilkinson 1965) from the LMI point
   or, where the LMI failed, from the plain recruitment: LOCAL when its result meets the
   equations and the criterion (checked by the loop itself). A frame SLSQP does not finish
   gets a second start, a neighbouring frame's point that meets the criterion (within five
   frames of a motion), else the plain recruitment; NOT_CONVERGED if that fails too (the
   frame then keeps the LMI point, or the plain recruitment, and says so).

Every frame's status and the largest real part at the returned activations are reported;
nothing is hidden. The threshold is ``decay`` [1/s] (``max Re <= -decay``), or
``strictness`` when ``decay`` is 0, so that "< 0" stays strict as in the single-joint
optimisation (:class:`spinestab.optimize.static.StabilityConstraint`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.analysis.chain_loop import chain_reflex_gains
from spinestab.analysis.chain_motion import chain_motion_loop, open_loop_abscissa
from spinestab.blas import one_blas_thread
from spinestab.errors import InputError
from spinestab.forked import map_forked
from spinestab.mechanics.chain import ChainModel, mode_matrix
from spinestab.mechanics.chain_dynamics import LevelLoads, level_loads
from spinestab.mechanics.chain_problem import ChainProblems, chain_problems, level_tension_sums
from spinestab.mechanics.chain_stability import chain_stiffness_terms, reduced_length_hessian_along
from spinestab.optimize.chain_lmi import ChainStabilityResult, chain_stability_optimization
from spinestab.status import Status

__all__ = [
    "SOURCES",
    "ChainEigenvalueResult",
    "ChainStateMatrixTerms",
    "chain_eigenvalue_optimization",
    "chain_state_matrix_terms",
]


@dataclass(frozen=True)
class ChainStateMatrixTerms:
    """``A(a) = A0 + sum_i a_i A[:, i]`` at k frames (module docstring).

    A0 : (k, 2d, 2d)  the state matrix at zero activation. [1/s, 1/s^2]
    A : (k, m, 2d, 2d)  its change per unit activation of each fascicle.
    frames : (k,)  the frames (indices into the motion) they belong to.
    """

    A0: np.ndarray
    A: np.ndarray
    frames: np.ndarray

    def state_matrix(self, activation) -> np.ndarray:
        """``A(a)`` (k, 2d, 2d) at activations (k, m)."""
        return self.A0 + np.einsum("nm,nmij->nij", np.asarray(activation, dtype=float), self.A)


def chain_state_matrix_terms(
    model: ChainModel,
    q,
    qd,
    qdd,
    *,
    bergmark_q: float,
    mode="independent",
    external_moment_S=None,
    frames=None,
    problems: ChainProblems | None = None,
) -> ChainStateMatrixTerms:
    """The affine parts of the chain's open-loop state matrix along a motion.

    Arguments as :func:`~spinestab.analysis.chain_motion.chain_motion_loop` (whose ``A0``
    at activations ``a`` is ``A0 + sum_i a_i A_i`` of the result); ``frames`` the frames
    to build (default all; the per-fascicle parts take ``m (2d)^2`` values per frame, 1.6
    MB with independent levels); ``problems`` the motion's :func:`chain_problems` in the
    mode (with ``qd``, ``qdd``), if known.
    """
    C = mode_matrix(model, mode) if isinstance(mode, str) else np.asarray(mode, dtype=float)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    n, m, d = q.shape[0], model.n_muscles, C.shape[1]
    rows = np.arange(n) if frames is None else np.asarray(frames, dtype=np.int64)
    zero = chain_motion_loop(
        model,
        q,
        qd,
        qdd,
        np.zeros((n, m)),
        chain_reflex_gains(model, gain=0.0),
        bergmark_q=bergmark_q,
        mode=C,
        external_moment_S=external_moment_S,
        frames=rows,
    )
    qr, qdr = (np.atleast_2d(np.asarray(x, dtype=float))[rows] for x in (q, qd))
    if problems is None:  # the muscle state at (L, Ldot) of the built frames only
        problems = chain_problems(model, qr, qdr, np.atleast_2d(np.asarray(qdd, float))[rows])
        q_all, sel = qr, np.arange(rows.size)
    else:
        q_all, sel = q, rows
    muscle, geom = problems.muscle, problems.geometry
    f = np.asarray(muscle.active_per_activation)
    fv = np.asarray(muscle.dforce_dvelocity(np.ones(m)))[sel]  # per unit activation
    terms = chain_stiffness_terms(
        model,
        q_all,
        f,
        np.zeros_like(f),
        bergmark_q=bergmark_q,
        C=C,
        geometry=geom,
        frames=sel,
    )
    b = np.einsum("nmk,kd->nmd", np.asarray(geom.moment_arm)[sel], C)
    rd = qdr @ np.linalg.pinv(C).T
    K = np.array(terms.H)
    moving = np.flatnonzero(np.any(qdr != 0.0, axis=1))
    if moving.size:  # d Ldot / dq = H qdot at fixed rates
        Hr = reduced_length_hessian_along(model, qr[moving], C, rd[moving])
        K[moving] += fv[moving, :, None, None] * b[moving, :, :, None] * Hr[:, :, None, :]
    D = fv[..., None, None] * b[..., :, None] * b[..., None, :]
    Minv = np.linalg.inv(zero.M)
    A = np.zeros((rows.size, m, 2 * d, 2 * d))
    A[:, :, d:, :d] = -np.einsum("nde,nmef->nmdf", Minv, K)
    A[:, :, d:, d:] = -np.einsum("nde,nmef->nmdf", Minv, D)
    return ChainStateMatrixTerms(A0=np.array(zero.A0), A=A, frames=rows)


#: Where a frame's activations come from (:attr:`ChainEigenvalueResult.source`).
SOURCES = ("plain", "lmi", "slsqp")
#: SLSQP's feasibility tolerance on the largest real part (its ``feas_tol``). [1/s]
_FEAS_TOL = 1e-6
#: How far (in frames) a second start for SLSQP may be taken from.
_NEIGHBOUR = 5
#: Frames per block of state-matrix terms in the refinement (1.6 MB each with independent
#: levels).
_TERMS_CHUNK = 16


@dataclass(frozen=True)
class ChainEigenvalueResult:
    """The chain's recruitment under the paper's eigenvalue criterion (n frames, m
    fascicles; module docstring).

    Attributes
    ----------
    certified : ChainStabilityResult  the certified energy-LMI optimisation at
        ``lmi_margin`` (with the plain recruitment as ``certified.plain``).
    threshold : float  the criterion ``max Re eig A <= -threshold``. [1/s]
    lmi_margin : float  the stiffness margin of the energy LMI. [N·m/rad]
    activation : (n, m)  [-]
    status : (n,)  :class:`~spinestab.status.Status`: OPTIMAL (the plain recruitment meets
        the criterion), FEASIBLE (the certified LMI point does), LOCAL (SLSQP's), or
        NOT_CONVERGED (none found: the frame keeps the LMI point, or the plain recruitment
        where the LMI has none).
    source : (n,) str  which of ``plain``, ``lmi``, ``slsqp`` the activations are.
    abscissa : (n,)  ``max Re eig A`` at ``activation``, from the loop itself
        (:func:`~spinestab.analysis.chain_motion.open_loop_abscissa`). [1/s]
    plain_abscissa, lmi_abscissa : (n,)  the same at the plain and the LMI recruitment.
    objective : (n,)  ``sum a^2``. [-]
    equality_residual : (n, k)  ``A a - b``. [N·m]
    force : (n, m)  total tension. [N]
    loads : LevelLoads  compression and shears of every level. [N]
    slsqp_frames : (r,)  the frames SLSQP was run on; ``slsqp_iterations`` (r,) its
        iterations there (of both starts where a second was needed), ``slsqp_messages``
        its (last) messages.
    """

    certified: ChainStabilityResult
    threshold: float
    lmi_margin: float
    activation: np.ndarray
    status: np.ndarray
    source: np.ndarray
    abscissa: np.ndarray
    plain_abscissa: np.ndarray
    lmi_abscissa: np.ndarray
    objective: np.ndarray
    equality_residual: np.ndarray
    force: np.ndarray
    loads: LevelLoads
    slsqp_frames: np.ndarray
    slsqp_iterations: np.ndarray
    slsqp_messages: tuple

    @property
    def meets_criterion(self) -> np.ndarray:
        """(n,) bool: ``abscissa <= -threshold`` (the statuses OPTIMAL, FEASIBLE, LOCAL)."""
        return Status.ok_mask(self.status)

    def report(self, frames=None) -> list[str]:
        """One line per frame: status, source, sum a^2, the largest real parts."""
        frames = range(self.status.size) if frames is None else frames
        return [
            f"frame {f}: {Status(int(self.status[f])).name} ({self.source[f]}), sum a^2 "
            f"{self.objective[f]:.6g}, max Re eig {self.abscissa[f]:+.4g} 1/s (plain "
            f"{self.plain_abscissa[f]:+.4g}, energy LMI {self.lmi_abscissa[f]:+.4g})"
            for f in frames
        ]


def _check_criterion(decay, strictness, lmi_margin) -> None:
    for name, value in (("decay", decay), ("strictness", strictness)):
        if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
            raise InputError(f"{name}: must be a finite number >= 0 [1/s], got {value!r}")
    if decay == 0 and strictness == 0:
        raise InputError("strictness: must be > 0 [1/s] when decay is 0 (max Re eig A < 0)")
    if not (isinstance(lmi_margin, (int, float)) and np.isfinite(lmi_margin)):
        raise InputError(f"lmi_margin: must be a finite number [N·m/rad], got {lmi_margin!r}")


def chain_eigenvalue_optimization(
    model: ChainModel,
    q,
    qd=None,
    qdd=None,
    *,
    bergmark_q: float,
    mode: str = "independent",
    decay: float = 0.0,
    lmi_margin: float = 0.0,
    damping_margin: float | None = None,
    external_moment_S=None,
    consecutive: bool = False,
    tol: float = 1e-7,
    strictness: float = 1e-3,
    max_iter: int = 200,
    processes: int = 1,
    progress=None,
) -> ChainEigenvalueResult:
    """Minimum sum a^2 recruitment of the chain with ``max Re eig A(a) <= -decay`` along
    the motion (module docstring).

    Parameters as :func:`~spinestab.optimize.chain_lmi.chain_stability_optimization`
    (``lmi_margin`` its ``margin``; ``damping_margin`` its damping LMI's), and
    decay : required decay rate of the open loop, ``max Re eig A <= -decay`` [1/s]; with 0,
        ``max Re eig A <= -strictness`` (strict, as the paper's ``< 0``).
    max_iter : SLSQP's iteration limit per frame.
    processes : blocks of frames refined side by side in this many forked processes
        (:func:`spinestab.forked.map_forked`; SLSQP holds the GIL, so threads would not
        help); the results are the same for any number.
    progress : ``progress(done, total)`` after each block of refined frames.
    """
    _check_criterion(decay, strictness, lmi_margin)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    zeros = np.zeros_like(q)
    qd = zeros if qd is None else np.atleast_2d(np.asarray(qd, dtype=float))
    qdd = zeros if qdd is None else np.atleast_2d(np.asarray(qdd, dtype=float))
    certified = chain_stability_optimization(
        model,
        q,
        qd,
        qdd,
        bergmark_q=bergmark_q,
        mode=mode,
        margin=lmi_margin,
        external_moment_S=external_moment_S,
        consecutive=consecutive,
        tol=tol,
        damping_margin=damping_margin,
    )
    problems = certified.problems
    threshold = float(decay) if decay > 0 else float(strictness)

    def abscissa(activation, rows=None):
        take = slice(None) if rows is None else rows
        return open_loop_abscissa(
            model,
            q[take],
            qd[take],
            qdd[take],
            activation,
            bergmark_q=bergmark_q,
            mode=mode,
            external_moment_S=_ext_rows(external_moment_S, take, q.shape[0]),
        )

    plain_a = np.clip(certified.plain.a, 0.0, 1.0)
    plain_ok = certified.plain.status == Status.OPTIMAL
    plain_abs = abscissa(plain_a)
    lmi_ok = certified.status == Status.OPTIMAL
    lmi_abs = np.where(
        certified.subspace_dim == 0, plain_abs, np.nan
    )  # where the LMI kept the plain recruitment
    moved = np.flatnonzero(np.isnan(lmi_abs))
    if moved.size:
        lmi_abs[moved] = abscissa(certified.activation[moved], moved)
    n = q.shape[0]
    activation = np.array(certified.activation)
    status = np.full(n, Status.NOT_CONVERGED, dtype=np.asarray(certified.status).dtype)
    source = np.full(n, "lmi", dtype=object)
    use_plain = plain_ok & (plain_abs <= -threshold)
    activation[use_plain] = plain_a[use_plain]
    status[use_plain], source[use_plain] = Status.OPTIMAL, "plain"
    lmi_meets = ~use_plain & lmi_ok & (lmi_abs <= -threshold)
    status[lmi_meets] = Status.FEASIBLE
    # Not even the equations: nothing to refine (the certified result says so).
    no_equations = certified.status == Status.EQUALITY_INFEASIBLE
    status[no_equations] = Status.EQUALITY_INFEASIBLE
    todo = np.flatnonzero(~use_plain & ~lmi_meets & ~no_equations)
    no_lmi = ~lmi_ok
    activation[no_lmi & ~use_plain] = plain_a[no_lmi & ~use_plain]
    source[no_lmi & ~use_plain] = "plain"
    result_abs = np.where(source == "plain", plain_abs, lmi_abs)
    iterations = np.zeros(n, dtype=np.int64)
    messages = np.full(n, "", dtype=object)

    def refined(f, start) -> tuple[np.ndarray, np.ndarray, list, np.ndarray, np.ndarray]:
        """SLSQP on the frames ``f`` from ``start`` (the paper's set-up on the affine
        terms), and the loop's own abscissa at the points SLSQP calls feasible; on one
        BLAS thread, so that a block gives the same bits in any process and on any
        number of cores (:mod:`spinestab.blas`)."""
        # Here: scipy.optimize's import would be a share of every chain run's start.
        from spinestab.optimize.slsqp import solve_eigenvalue_slsqp

        with one_blas_thread():
            terms = chain_state_matrix_terms(
                model,
                q,
                qd,
                qdd,
                bergmark_q=bergmark_q,
                mode=mode,
                external_moment_S=external_moment_S,
                frames=f,
                problems=problems,
            )
            ref = solve_eigenvalue_slsqp(
                problems.A_eq[f],
                problems.b_eq[f],
                terms.A0,
                terms.A,
                criterion="spectral_abscissa",
                threshold=threshold,
                warm_start=start,
                chain=False,
                max_iter=max_iter,
            )
            ok = np.asarray(ref.feasible, dtype=bool)
            value = abscissa(ref.a[ok], f[ok]) if ok.any() else np.zeros(0)
        return ref.a, np.asarray(ref.iterations), list(ref.message), ok, value

    def refine(frames, starts, told: bool) -> None:
        """SLSQP on ``frames`` from ``starts``, blocks of frames side by side in
        ``processes`` forked children (each block's result is the same in any process); a
        point the loop confirms is kept (LOCAL). ``told``: report progress (the first pass
        over every frame to refine)."""
        blocks = [
            (frames[lo : lo + _TERMS_CHUNK], starts[lo : lo + _TERMS_CHUNK])
            for lo in range(0, frames.size, _TERMS_CHUNK)
        ]
        jobs = [lambda f=f, start=start: refined(f, start) for f, start in blocks]
        done = 0
        for i, (a_ref, iters, message, ok, value) in map_forked(jobs, processes):
            f = blocks[i][0]
            iterations[f] += iters
            messages[f] = message
            # SLSQP checks its point on the terms; the loop itself decides (the two agree
            # to rounding), strictly negative and within SLSQP's feasibility tolerance.
            good = (value < 0.0) & (value <= -threshold + _FEAS_TOL)
            keep = f[ok][good]
            activation[keep], result_abs[keep] = a_ref[ok][good], value[good]
            status[keep], source[keep] = Status.LOCAL, "slsqp"
            done += f.size
            if progress is not None and told:
                progress(done, todo.size)

    refine(todo, activation[todo], True)
    # A frame SLSQP could not finish from the LMI point (or the plain recruitment) gets a
    # second start: a neighbouring frame's point that meets the criterion (consecutive
    # frames of a motion), else the plain recruitment.
    failed = todo[status[todo] == Status.NOT_CONVERGED]
    if failed.size:
        starts = np.array(plain_a[failed])
        if consecutive:
            good = np.flatnonzero(Status.ok_mask(status))
            if good.size:
                near = good[np.abs(good[None, :] - failed[:, None]).argmin(axis=1)]
                starts = np.where(
                    (np.abs(near - failed) <= _NEIGHBOUR)[:, None], activation[near], starts
                )
        refine(failed, starts, False)
    residual = np.einsum("nkm,nm->nk", problems.A_eq, activation) - problems.b_eq
    muscle = problems.muscle
    force = activation * muscle.active_per_activation + muscle.passive
    loads = level_loads(problems.dynamics, level_tension_sums(problems, force)[1])
    return ChainEigenvalueResult(
        certified=certified,
        threshold=threshold,
        lmi_margin=float(lmi_margin),
        activation=activation,
        status=status,
        source=source.astype(str),
        abscissa=result_abs,
        plain_abscissa=plain_abs,
        lmi_abscissa=lmi_abs,
        objective=np.sum(activation**2, axis=1),
        equality_residual=residual,
        force=force,
        loads=loads,
        slsqp_frames=todo,
        slsqp_iterations=iterations[todo],
        slsqp_messages=tuple(messages[todo]),
    )


def _ext_rows(external_moment_S, take, n):
    if external_moment_S is None:
        return None
    ext = np.asarray(external_moment_S, dtype=float)
    return ext if ext.shape == (3,) else np.broadcast_to(ext, (n, 3))[take]
