"""Feed-forward static optimisation along a prescribed motion (paper §II.E, eq. 10).

At every frame: minimise ``sum(a^2)`` subject to the equations of motion
(muscle moment = required moment, three body-frame components) and ``0 <= a <= 1``, with
the muscle lengths and velocities of the desired motion. The per-frame QP is solved
exactly by :func:`spinestab.optimize.qp.solve_box_qp`, vectorised over frames.

A frame where no activation within bounds produces the required moment is reported, with
the missing moment per axis and the saturated muscles; it is never silently wrong.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spinestab.conventions import MOMENT_CLINICAL_NAMES, MOMENT_CLINICAL_SIGN
from spinestab.errors import InfeasibleFramesError
from spinestab.mechanics import dynamics, kinematics
from spinestab.mechanics.loads import Loads, loaded_model
from spinestab.mechanics.model import Model
from spinestab.mechanics.motion import Motion
from spinestab.mechanics.muscle import MuscleState, muscle_state
from spinestab.mechanics.problem import (
    FrameProblems,
    MotionFrames,
    evaluate_motion,
    frame_problems,
    model_muscle_state,
    motion_geometry,
)
from spinestab.mechanics.stability import Linearization, StiffnessModel
from spinestab.optimize.lmi import LMIQPResult
from spinestab.optimize.qp import BoxQPResult, solve_box_qp
from spinestab.status import STATUS_DTYPE, Status


@dataclass(frozen=True)
class StaticOptimizationResult:
    """Activations, forces and loads of a static optimisation, frame by frame.

    Attributes
    ----------
    model : the model used.
    frames : :class:`~spinestab.mechanics.problem.MotionFrames` (motion, geometry, muscle terms).
    problems : :class:`~spinestab.mechanics.problem.FrameProblems` (A_eq, b_eq).
    solution : :class:`~spinestab.optimize.qp.BoxQPResult` (status, residuals, multipliers); for
        the constrained solution of :func:`stable_static_optimization`, the
        :class:`~spinestab.optimize.lmi.LMIQPResult` of the LMI solver.
    activation : (n, m) [-]
    joint_load : :class:`~spinestab.mechanics.dynamics.JointLoad` at L5-S1, computed on first
        access and kept (a caller that needs only the recruitment does not pay for it).
    active_force, passive_force, force : (n, m) [N], computed from the activations and the
        muscle terms when asked for (not kept: a long motion would pay for them per frame).
    """

    model: Model
    frames: MotionFrames
    problems: FrameProblems
    solution: BoxQPResult | LMIQPResult
    activation: np.ndarray

    @functools.cached_property
    def joint_load(self) -> dynamics.JointLoad:
        """The L5-S1 load of the solution's forces (Newton's law on the trunk)."""
        frames, m = self.frames, self.frames.motion
        return dynamics.joint_load(
            self.model.body,
            m.q,
            m.qd,
            m.qdd,
            frames.geometry.pull_T(self.force, rotation_ST=frames.body_motion.rotation_ST),
            frames.external_force_T,
            motion=frames.body_motion,
        )

    @property
    def motion(self) -> Motion:
        return self.frames.motion

    @property
    def active_force(self) -> np.ndarray:
        """``a f_max f_L f_V`` (n, m). [N]"""
        return self.activation * self.frames.muscle.active_per_activation

    @property
    def passive_force(self) -> np.ndarray:
        """``f_max f_P`` (n, m). [N]"""
        return np.asarray(self.frames.muscle.passive)

    @property
    def force(self) -> np.ndarray:
        """Total tension ``a f_max f_L f_V + f_max f_P`` (n, m). [N]"""
        return self.frames.muscle.force(self.activation)

    @property
    def status(self) -> np.ndarray:
        """(n,) :class:`~spinestab.status.Status` per frame: OPTIMAL, INFEASIBLE or
        NOT_CONVERGED."""
        return self.solution.status

    @property
    def feasible(self) -> bool:
        """True when every frame is ok, i.e. (for this problem) solved to optimality."""
        return bool(np.all(Status.ok_mask(self.solution.status)))

    @property
    def muscle_moment(self) -> np.ndarray:
        """Moment produced by the solution's muscle forces, T components (n, 3). [N·m]"""
        return np.einsum("nm,nmk->nk", self.force, self.frames.moment_arm_T)

    def failed_frames(self) -> np.ndarray:
        """Indices of the frames that are not ok (not OPTIMAL)."""
        return np.flatnonzero(~Status.ok_mask(self.solution.status))

    def report(self, max_frames: int = 10) -> str:
        """Human-readable summary of failed frames (missing moment, saturated muscles)."""
        sol = self.solution
        if isinstance(sol, BoxQPResult):
            residual, missing, saturated = sol.residual, sol.missing_moment, sol.saturated_upper
        else:
            # The LMI result behind a constrained solution has neither the missing moment nor
            # the saturated muscles, and its residual is that of its own activations (before
            # any eigenvalue refinement): all three from this result's activations.
            p = self.problems
            residual = np.einsum("nkm,nm->nk", p.A_eq, self.activation) - p.b_eq
            unmet = (sol.status == Status.EQUALITY_INFEASIBLE)[:, None]
            missing = np.where(unmet, -residual, 0.0)
            saturated = self.activation >= 1.0
        bad = self.failed_frames()
        n = self.motion.n_frames
        if bad.size == 0:
            worst = float(np.abs(residual).max())
            return f"all {n} frames optimal; largest moment residual {worst:.3g} N·m"
        lines = [f"{bad.size} of {n} frames not solved to optimality:"]
        names = self.model.muscles.names
        for k in bad[:max_frames]:
            status = Status(int(sol.status[k])).name
            miss = missing[k] * MOMENT_CLINICAL_SIGN
            axes = (
                ", ".join(
                    f"{name} {val:+.3g} N·m"
                    for name, val in zip(MOMENT_CLINICAL_NAMES, miss)
                    if abs(val) > 1e-6
                )
                or "none"
            )
            sat = [names[i] for i in np.flatnonzero(saturated[k])]
            lines.append(
                f"  frame {k} (t = {self.motion.time[k]:.4g} s): {status}; missing moment: "
                f"{axes}; muscles at full activation: {', '.join(sat) or 'none'}"
            )
        if bad.size > max_frames:
            lines.append(f"  ... and {bad.size - max_frames} more")
        return "\n".join(lines)


def static_optimization(
    model: Model,
    motion: Motion,
    *,
    external_moment_T=None,
    loads: Loads | None = None,
    strict: bool = False,
    tol: float = 1e-9,
) -> StaticOptimizationResult:
    """Minimum sum-of-squared-activation muscle recruitment along ``motion``.

    Parameters
    ----------
    model, motion : the trunk model and the desired kinematics.
    external_moment_T : broadcastable to (n, 3), optional
        External moment on the trunk, T components. [N·m]
    loads : :class:`~spinestab.mechanics.loads.Loads`, optional
        Held masses and point forces. Trunk-frame masses are merged into the body
        (:func:`~spinestab.mechanics.loads.loaded_model`): the result's ``model`` is the
        loaded model, which the stability analysis and the forward simulation then use.
    strict : bool
        Raise :class:`InfeasibleFramesError` if any frame is not optimal.
    tol : float
        Solver tolerance on the moment residual, relative to the moment scale.
    """
    model = loaded_model(model, loads)
    # First derivatives only: the stability analysis adds the second ones when it needs them.
    frames = evaluate_motion(
        model, motion, external_moment_T=external_moment_T, loads=loads, second_derivatives=False
    )
    problems = frame_problems(frames)
    solution = _solve_in_chunks(problems, tol)
    result = _assemble(model, frames, problems, solution)
    if strict and not result.feasible:
        raise InfeasibleFramesError(result.report())
    return result


#: Frames per QP solve: a long motion never holds more than one chunk's A_eq and working
#: arrays (frames are independent: the same numbers). Each solve costs about 0.9 ms of
#: fixed work (its Newton steps run until its slowest frame is done, the late ones on a few
#: frames), so larger chunks are cheaper per frame: the paper's 1001 frames in one solve
#: take 7 % less time than in two of 512 (8.5 against 9.2 us/frame), with the same peak
#: memory of a 10-s motion (``benchmarks/bench_memory.py``; 4096 raised it by 7 MB).
QP_FRAMES_PER_CHUNK = 2048


def _solve_in_chunks(problems: FrameProblems, tol: float) -> BoxQPResult:
    """:func:`solve_box_qp` (bounds 0 and 1) of every frame, chunk by chunk."""
    n = problems.b_eq.shape[0]
    if n <= QP_FRAMES_PER_CHUNK:
        return solve_box_qp(problems.A_eq, problems.b_eq, lower=0.0, upper=1.0, tol=tol)
    parts = []
    for start in range(0, n, QP_FRAMES_PER_CHUNK):
        stop = min(n, start + QP_FRAMES_PER_CHUNK)
        A = problems.A_eq_frames(start, stop)
        part = solve_box_qp(A, problems.b_eq[start:stop], lower=0.0, upper=1.0, tol=tol)
        parts.append((slice(start, stop), part))
    return BoxQPResult.merged(n, parts)


def static_optimizations(
    models: Sequence[Model],
    motion: Motion,
    *,
    external_moment_T=None,
    tol: float = 1e-9,
    geometry: kinematics.MuscleGeometry | None = None,
) -> list[StaticOptimizationResult]:
    """:func:`static_optimization` of each of ``models`` along one ``motion`` (no loads),
    with the frames of every model stacked into the frame-vectorised QP.

    ``geometry``: the muscle geometry along ``motion`` of the models' attachment points
    (:func:`~spinestab.mechanics.kinematics.muscle_geometry` without second derivatives),
    when the caller has it; a study computes it once, in its client, so that every
    worker uses the same bits (the matrix product behind it follows the number of BLAS
    threads in its last bits, and a Dask worker runs one).

    The same numbers as one :func:`static_optimization` per model, bit for bit (tested):
    :func:`~spinestab.optimize.qp.solve_box_qp` solves every frame independently of the
    others in its call, and what is shared is computed by the same operations:

    * the muscle geometry and lengthening velocities, once, when the models share their
      attachment points (no study parameter moves them);
    * the required muscle moment, once per distinct trunk body (mass, COM, inertia);
    * the muscle force terms in one broadcast evaluation over the models when they share
      the curve constants apart from the specific tension (f_max, optimal and slack
      lengths may differ per model: elementwise, so the same values as per model).

    Models that share nothing are still solved in one stacked QP.
    """
    models = list(models)
    if not models:
        return []
    first = models[0]
    same_points = all(
        np.array_equal(m.muscles.origin_S, first.muscles.origin_S)
        and np.array_equal(m.muscles.insertion_T, first.muscles.insertion_T)
        for m in models
    )
    if not same_points:
        frames = [
            evaluate_motion(
                m, motion, external_moment_T=external_moment_T, second_derivatives=False
            )
            for m in models
        ]
    else:
        frames = _shared_geometry_frames(models, motion, external_moment_T, geometry)
    problems = [frame_problems(f) for f in frames]
    stacked = FrameProblems(
        b_eq=np.concatenate([p.b_eq for p in problems]),
        passive_moment_T=np.concatenate([p.passive_moment_T for p in problems]),
        moment_arm_T=np.concatenate([p.moment_arm_T for p in problems]),
        active_per_activation=np.concatenate([p.active_per_activation for p in problems]),
    )
    solution = _solve_in_chunks(stacked, tol)
    n = motion.n_frames
    out = []
    for k, (m, f, p) in enumerate(zip(models, frames, problems)):
        out.append(_assemble(m, f, p, solution.take(slice(k * n, (k + 1) * n))))
    return out


def _shared_geometry_frames(
    models: list[Model], motion: Motion, external_moment_T, geometry
) -> list[MotionFrames]:
    """:func:`~spinestab.mechanics.problem.evaluate_motion` (first derivatives only, no
    loads) of models sharing their attachment points: the geometry once, the inverse
    dynamics once per body, the muscle terms broadcast over the models."""
    first = models[0]
    n = motion.n_frames
    ext = (
        np.zeros((n, 3))
        if external_moment_T is None
        else np.broadcast_to(np.asarray(external_moment_T, dtype=float), (n, 3)).copy()
    )
    body_motion, geom, velocity = motion_geometry(
        first.muscles, motion, second_derivatives=False, geometry=geometry
    )
    required: list[tuple[Any, np.ndarray]] = []

    def required_for(body) -> np.ndarray:
        for b, r in required:
            if (
                b.mass == body.mass
                and np.array_equal(b.com_T, body.com_T)
                and np.array_equal(b.inertia_T, body.inertia_T)
            ):
                return r
        r = dynamics.required_muscle_moment(
            body, motion.q, motion.qd, motion.qdd, ext, motion=body_motion
        )
        required.append((body, r))
        return r

    curves = {dataclasses.replace(m.params, specific_tension=1.0) for m in models}
    if len(curves) == 1:  # one broadcast evaluation over (model, frame, muscle)
        state = muscle_state(
            geom.length[None],
            velocity[None],
            f_max=np.stack([m.f_max for m in models])[:, None, :],
            optimal_length=np.stack([m.muscles.optimal_length for m in models])[:, None, :],
            passive_slack_length=np.stack([m.muscles.passive_slack_length for m in models])[
                :, None, :
            ],
            params=first.params,
            derivatives=False,
        )
        states = [
            MuscleState(
                active_per_activation=state.active_per_activation[k], passive=state.passive[k]
            )
            for k in range(len(models))
        ]
    else:
        states = [model_muscle_state(m, geom.length, velocity, derivatives=False) for m in models]
    return [
        MotionFrames(
            motion=motion,
            geometry=geom,
            velocity=velocity,
            moment_arm_T=geom.moment_arm_T,
            muscle=st,
            required_moment_T=required_for(m.body),
            external_moment_T=ext,
            body_motion=body_motion,
        )
        for m, st in zip(models, states)
    ]


def _assemble(
    model: Model, frames: MotionFrames, problems: FrameProblems, solution, activation=None
) -> StaticOptimizationResult:
    a = solution.a if activation is None else activation
    if not (isinstance(solution, BoxQPResult) and a is solution.a):
        a = np.clip(a, 0.0, 1.0)  # the QP's own activations are within the bounds already
    return StaticOptimizationResult(
        model=model, frames=frames, problems=problems, solution=solution, activation=a
    )


@dataclass(frozen=True)
class StabilityConstraint:
    """Stability requirement added to the static optimisation (paper eq. 10, last line).

    Attributes
    ----------
    criterion : ``"energy"`` -- ``lambda_min(H(a)) >= margin`` [N·m/rad], with H the
        Hessian of the muscle and gravity potential in q
        (:class:`~spinestab.mechanics.stability.EnergyTerms`): the energy criterion of
        Bergmark (1989) and Cholewicki & McGill (1996), a linear matrix inequality in a; or
        ``"eigenvalue"`` -- the paper's ``max Re eig(A(a)) <= -margin`` [1/s] (eq. 9), solved
        through the energy LMI (with ``lmi_margin``) and checked on A; frames where A still
        misses the margin are refined by SLSQP on the eigenvalue constraint, starting from
        the LMI solution.
    margin : see ``criterion``; N·m/rad (energy, default 1) or 1/s (eigenvalue, default 0,
        i.e. the paper's strict ``max Re eig(A) < 0``).
    lmi_margin : stiffness margin of the LMI used for the eigenvalue criterion. [N·m/rad]
    refine : for the eigenvalue criterion, refine by SLSQP the frames where the LMI is
        active but the criteria do not coincide (non-symmetric q-form stiffness: net moment
        not zero, B != I, velocity terms), keeping the refinement only if it meets the
        eigenvalue criterion and lowers the objective (off by default: on the paper's task
        it lowers the objective by at most about 3 % at a cost of ~30 ms per refined frame).
    eigenvalue_strictness : with ``margin = 0`` the refinement asks for
        ``max Re eig(A) <= -eigenvalue_strictness`` [1/s], so that "< 0" stays strict.
    damping_margin : required smallest eigenvalue of the q-form damping ``V'(a)``
        [N·m·s/rad]; with it positive the Kelvin-Tait-Chetaev theorem makes the energy
        criterion equivalent to the paper's ``max Re eig(A) < 0`` wherever ``E^T K`` is
        symmetric (see :mod:`spinestab.mechanics.stability`). None: no damping requirement.
    stiffness : how muscle stiffness is computed (curves or Bergmark q F / L; geometric and
        velocity terms).
    """

    criterion: str = "energy"
    margin: float | None = None
    damping_margin: float | None = 1e-3
    stiffness: StiffnessModel = field(default_factory=StiffnessModel)
    lmi_margin: float = 1e-3
    refine: bool = False
    eigenvalue_strictness: float = 1e-3

    def __post_init__(self):
        if self.criterion not in ("energy", "eigenvalue"):
            raise ValueError(
                f"stability criterion must be 'energy' or 'eigenvalue', got {self.criterion!r}"
            )
        if self.stiffness is None:
            object.__setattr__(self, "stiffness", StiffnessModel())
        margin = self.margin
        if margin is None:
            margin = 1.0 if self.criterion == "energy" else 0.0
            object.__setattr__(self, "margin", margin)
        if not np.isfinite(margin):
            raise ValueError(f"stability margin must be finite, got {self.margin!r} N·m/rad")
        if self.damping_margin is not None and not (
            np.isfinite(self.damping_margin) and self.damping_margin >= 0
        ):
            raise ValueError(f"damping margin must be >= 0, got {self.damping_margin!r} N·m·s/rad")


@dataclass(frozen=True)
class StableOptimizationResult:
    """Stability-constrained static optimisation next to the plain one.

    Attributes
    ----------
    plain : the unconstrained (plain) :class:`StaticOptimizationResult`.
    stable : the constrained result (its ``solution`` is the LMI solver's result).
    constraint : the :class:`StabilityConstraint` used.
    status : (n,) :class:`~spinestab.status.Status` per frame: OPTIMAL (global optimum of the
        convex LMI problem, duality-gap certificate), FEASIBLE, LOCAL, INFEASIBLE (see
        ``best_margin``), EQUALITY_INFEASIBLE or NOT_CONVERGED.
    best_margin : (n,) where the energy LMI is infeasible, the largest stiffness margin reachable
        [N·m/rad] (NaN elsewhere).
    coactivation : (n, m) ``a_stable - a_plain``: what the constraint added per muscle.
    plain_stability, stable_stability : :class:`~spinestab.mechanics.stability.Linearization` of
        each solution (eigenvalues of A, energy criterion).
    """

    plain: StaticOptimizationResult
    stable: StaticOptimizationResult
    constraint: StabilityConstraint
    status: np.ndarray
    best_margin: np.ndarray
    coactivation: np.ndarray
    plain_stability: Linearization
    stable_stability: Linearization

    @property
    def meets_constraint(self) -> np.ndarray:
        """(n,) bool: frames whose activations meet the stability constraint, the ok
        statuses (OPTIMAL, FEASIBLE or LOCAL)."""
        return Status.ok_mask(self.status)

    @property
    def feasible(self) -> bool:
        return bool(np.all(self.meets_constraint))

    def report(self, max_frames: int = 10) -> str:
        """Summary of the frames that did not meet the stability constraint."""
        n = self.status.size
        counts = ", ".join(f"{name} {c}" for name, c in Status.counts(self.status).items() if c)
        lines = [f"stability-constrained optimisation, {n} frames: {counts}"]
        bad = np.flatnonzero(~self.meets_constraint)
        t = self.plain.motion.time
        for k in bad[:max_frames]:
            extra = (
                f"; best reachable stiffness margin {self.best_margin[k]:+.4g} N·m/rad"
                if np.isfinite(self.best_margin[k])
                else ""
            )
            lines.append(
                f"  frame {k} (t = {t[k]:.4g} s): {Status(int(self.status[k])).name}{extra}"
            )
        if bad.size > max_frames:
            lines.append(f"  ... and {bad.size - max_frames} more")
        return "\n".join(lines)


def stable_static_optimization(
    model: Model,
    motion: Motion,
    *,
    constraint: StabilityConstraint = StabilityConstraint(),
    external_moment_T=None,
    loads: Loads | None = None,
    tol: float = 1e-7,
) -> StableOptimizationResult:
    """Minimum sum-of-squared-activation recruitment under a stability constraint.

    Per frame: ``min sum(a^2)`` s.t. the moment equations, ``0 <= a <= 1``,
    ``H(a) >= mu I`` (H the Hessian of the muscle and gravity potential in q,
    :class:`~spinestab.mechanics.stability.EnergyTerms`) and optionally
    ``V'(a) >= damping_margin I``, solved to global optimality with a duality-gap certificate by
    :func:`spinestab.optimize.lmi.solve_lmi_qp` (``mu`` is ``margin`` for the energy
    criterion, ``lmi_margin`` for the eigenvalue criterion). For the eigenvalue criterion
    the state matrix A is then checked at the solution; frames where
    ``max Re eig(A) > -margin`` (non-symmetric stiffness, B != I, or a margin that needs
    more damping) are refined by SLSQP on the eigenvalue constraint from the LMI solution
    and marked LOCAL when that succeeds.
    """
    from spinestab.mechanics import stability
    from spinestab.optimize.lmi import solve_lmi_qp

    plain = static_optimization(model, motion, external_moment_T=external_moment_T, loads=loads)
    model = plain.model  # with the trunk-frame held masses in its body
    frames, problems = plain.frames, plain.problems
    body_terms = stability.affine_terms(model, frames, constraint.stiffness)
    q_terms = body_terms.q_form()
    energy = stability.energy_terms(
        model,
        frames,
        constraint.stiffness,
        q_terms=None if constraint.stiffness.velocity else q_terms,
    )
    damping: dict[str, Any] = {}
    if constraint.damping_margin is not None:
        V = q_terms.V
        damping = dict(
            T0=np.zeros_like(energy.H0),
            T=V,
            damping_margin=constraint.damping_margin,
        )
    mu = constraint.margin if constraint.criterion == "energy" else constraint.lmi_margin
    # H and V' are symmetric up to rounding; the solver checks that and symmetrises them.
    sol = solve_lmi_qp(
        problems.A_eq,
        problems.b_eq,
        energy.H0,
        energy.H,
        margin=mu,
        tol=tol,
        equality_multipliers=plain.solution.multipliers,
        chain=True,  # the frames of a motion, in time order
        check=False,  # built here from the model: finite, and symmetric to rounding
        **damping,
    )
    # The LMI solver speaks the same vocabulary: its statuses are the frames' statuses until
    # the eigenvalue criterion (if asked) revises them.
    status = np.array(sol.status, dtype=STATUS_DTYPE)
    lin_at = functools.partial(
        stability.linearize,
        model,
        frames,
        stiffness=constraint.stiffness,
        terms=body_terms,
        energy=energy,
    )
    lin_plain = lin_at(plain.activation)
    a = _plain_where_not_binding(np.array(sol.a), sol, plain, lin_plain, damping, mu)
    # Frames where the constraint is not binding keep the plain activations: their
    # linearisation is the plain one (same terms, same activations) and is not solved again.
    known = (lin_plain, plain.activation)
    if constraint.criterion == "eigenvalue":
        a, status, known = _eigenvalue_refinement(
            model, frames, problems, plain, body_terms, energy, constraint, a, status, known
        )
    stable = _assemble(model, frames, problems, sol, activation=a)
    best = np.where(sol.status == Status.INFEASIBLE, sol.best_margin, np.nan)
    return StableOptimizationResult(
        plain=plain,
        stable=stable,
        constraint=constraint,
        status=status,
        best_margin=best,
        coactivation=stable.activation - plain.activation,
        plain_stability=lin_plain,
        stable_stability=lin_at(stable.activation, known=known),
    )


def _plain_where_not_binding(a, sol, plain, lin_plain, damping, mu):
    """The plain optimum on the frames where the LMI solver found the constraint inactive.

    There the solver returns its own solution of the plain QP (multipliers Z = 0), equal to
    ``plain.activation`` to rounding (about 1e-13). Where the plain optimum itself meets the
    LMI(s) it is the optimum of the constrained problem, so it is returned as it is: the
    co-activation is exactly zero and the plain linearisation serves for the frame.
    """
    Z = sol.multipliers
    inactive = (sol.status == Status.OPTIMAL) & (plain.solution.status == Status.OPTIMAL)
    inactive &= ~np.any(Z.stiffness != 0.0, axis=(1, 2))
    if Z.damping is not None:
        inactive &= ~np.any(Z.damping != 0.0, axis=(1, 2))
    rows = np.flatnonzero(inactive)
    if rows.size == 0:
        return a
    a_plain = plain.activation[rows]
    # The smallest eigenvalue of H(a_plain), symmetrised, as the LMI constrains it.
    meets = lin_plain.energy_min_eigenvalue[rows] >= mu
    if damping:
        Vd = np.einsum("nm,nmab->nab", a_plain, damping["T"][rows])
        Vd = 0.5 * (Vd + np.swapaxes(Vd, 1, 2))
        meets &= np.linalg.eigvalsh(Vd)[:, 0] >= damping["damping_margin"]
    a[rows[meets]] = a_plain[meets]
    return a


def _meets_eigenvalue_criterion(max_real, margin):
    """max Re eig(A) <= -margin, and strictly < 0 when margin is 0 (paper eq. 9)."""
    return max_real < 0.0 if margin == 0 else max_real <= -margin


def _eigenvalue_refinement(
    model, frames, problems, plain, body_terms, energy, constraint, a, status, known
):
    """Check the paper's criterion on A at the LMI solution; go further where it is not exact.

    Returns the activations, the statuses and ``(linearisation, activations)`` at the LMI
    solution (the ``known`` of :func:`stability.linearize` for the returned activations).

    Where the criteria coincide (Kelvin-Tait-Chetaev; :func:`stability.criteria_coincide`) the
    LMI result stands: OPTIMAL, or INFEASIBLE with its best margin. Elsewhere the LMI point is
    a certified feasible point of the energy criterion, so:

    * a frame where the LMI is binding and A meets the criterion is FEASIBLE (optimality for
      the eigenvalue criterion not certified), optionally refined by SLSQP (LOCAL when lower);
    * a frame where A misses the criterion, or where the LMI is infeasible (the eigenvalue
      criterion may still be reachable: H indefinite with a stable non-symmetric K'), goes
      to SLSQP on max Re eig(A) from the plain solution or the LMI point: LOCAL when it
      succeeds, NOT_CONVERGED (or INFEASIBLE where the criteria coincide) when not.
    """
    from spinestab.mechanics import stability
    from spinestab.optimize.slsqp import solve_eigenvalue_slsqp

    a_lmi, a, status = a, a.copy(), status.copy()
    lin = stability.linearize(
        model,
        frames,
        a,
        stiffness=constraint.stiffness,
        terms=body_terms,
        energy=energy,
        known=known,
    )
    exact = stability.criteria_coincide(lin, sym_tol=1e-9, damping_tol=0.0)
    meets = _meets_eigenvalue_criterion(lin.max_real, constraint.margin)
    solved = status == Status.OPTIMAL
    active = np.sum(a**2, axis=1) > np.sum(plain.activation**2, axis=1) + 1e-9
    undecided = (status == Status.INFEASIBLE) & ~exact
    misses = solved & ~meets
    status[solved & meets & ~exact & active] = Status.FEASIBLE
    status[misses | undecided] = Status.NOT_CONVERGED
    must = misses | undecided
    todo = np.flatnonzero(must | (constraint.refine & (status == Status.FEASIBLE)))
    if todo.size == 0:
        return a, status, (lin, a)
    M0, M = stability.state_matrix_terms(body_terms, model.body.inertia_T)
    threshold = max(constraint.margin, constraint.eigenvalue_strictness)
    start = np.where(undecided[todo, None], plain.activation[todo], a[todo])
    ref = solve_eigenvalue_slsqp(
        problems.A_eq[todo],
        problems.b_eq[todo],
        M0[todo],
        M[todo],
        criterion="spectral_abscissa",
        threshold=threshold,
        warm_start=start,
        chain=False,
    )
    ok = np.asarray(ref.feasible, dtype=bool)
    better = ok & ((np.sum(ref.a**2, axis=1) < np.sum(a[todo] ** 2, axis=1)) | must[todo])
    a[todo[better]] = ref.a[better]
    status[todo[better]] = Status.LOCAL
    return a, status, (lin, a_lmi)
