"""Static optimisation of the lumbar chain: min sum a^2 with every level's moment equations.

The equations of the kinematic mode (:mod:`spinestab.mechanics.chain_problem`) are solved
by the box QP of :mod:`spinestab.optimize.qp` (15 equations per frame with independent
levels), the frames between anchor frames warm started from their nearest anchor
(:func:`solve_warm`): with numba installed, frame by frame by its compiled twin
(:mod:`spinestab.optimize.chain_qp_kernels`), else vectorised over frames by the
reference itself (``engine=``). Infeasible frames get the bounded least-squares
activations; their missing moment is reported per level and axis, with the fascicles at
their upper bound. The muscle moments and pulls of the solution are summed per level by
:func:`spinestab.mechanics.chain_problem.level_tension_sums`.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np

from spinestab.errors import InputError
from spinestab.mechanics.chain import LEVELS, N_CHAIN_DOF, N_LEVELS, ChainModel
from spinestab.mechanics.chain_dynamics import LevelLoads, level_loads
from spinestab.mechanics.chain_problem import ChainProblems, chain_problems, level_tension_sums
from spinestab.mechanics.model import ReadOnlyArrays
from spinestab.optimize.qp import (
    _SATURATION_RTOL,
    INFEASIBILITY_TOL,
    MAX_ITER,
    BoxQPResult,
    solve_box_qp,
)
from spinestab.status import STATUS_DTYPE, Status

_qp_kernels: ModuleType | None
try:
    from spinestab.optimize import chain_qp_kernels as _qp_kernels
except ImportError:  # numba not installed: the numpy reference only
    _qp_kernels = None


@dataclass(frozen=True)
class ChainStaticResult(ReadOnlyArrays):
    """The chain's static optimisation, per frame (n frames, m fascicles, 5 levels).

    Attributes
    ----------
    model : ChainModel
    problems : ChainProblems
    solution : BoxQPResult  the QP's outcome (status per frame, multipliers, saturation).
    activation : (n, m)  [-]
    force : (n, m)  total tension (active + passive). [N]
    muscle_moment : (n, 5, 3)  moment of the fascicles about every level, disc frames. [N·m]
    level_residual : (n, 5, 3)  required minus muscle moment at every level [N·m]: zero
        (to the tolerance) for the levels the mode balances; with the rhythm, the moment the
        muscles leave to passive tissue at each level.
    level_deficit : (n, 5, 3)  for INFEASIBLE frames in the independent mode, the moment the
        fascicles cannot supply (= ``level_residual``); zero elsewhere. [N·m]
    loads : LevelLoads  compression and shears at every level, disc frames. [N]

    ``activation``, ``force``, ``muscle_moment``, ``level_residual`` and ``level_deficit`` are
    read-only (an unpickled result's as well).
    """

    model: ChainModel
    problems: ChainProblems
    solution: BoxQPResult
    activation: np.ndarray
    force: np.ndarray
    muscle_moment: np.ndarray
    level_residual: np.ndarray
    level_deficit: np.ndarray
    loads: LevelLoads

    def __post_init__(self):
        # Read-only, as the model: what keeps a result (a forward run keeps its activations
        # as the feed-forward) sees it unchanged.
        for x in (
            self.activation, self.force, self.muscle_moment, self.level_residual,
            self.level_deficit,
        ):  # fmt: skip
            x.setflags(write=False)

    @property
    def status(self) -> np.ndarray:
        return self.solution.status

    @property
    def feasible(self) -> bool:
        return bool(np.all(self.solution.status == Status.OPTIMAL))

    def infeasible_levels(self, frame: int, *, tol_Nm: float = 1e-6) -> tuple[str, ...]:
        """Levels whose moment the fascicles cannot supply at ``frame``."""
        bad = np.abs(self.level_deficit[frame]).max(axis=1) > tol_Nm
        return tuple(LEVELS[j] for j in range(N_LEVELS) if bad[j])

    def saturated(self, frame: int) -> tuple[str, ...]:
        """Fascicles at full activation at ``frame``."""
        return tuple(
            name for name, s in zip(self.model.names, self.solution.saturated_upper[frame]) if s
        )


def chain_static_optimization(
    model: ChainModel,
    q,
    qd=None,
    qdd=None,
    *,
    mode: str = "independent",
    external_moment_S=None,
    tol: float = 1e-9,
    engine: str | None = None,
) -> ChainStaticResult:
    """Minimum sum-of-squared-activation recruitment of the chain at the postures ``q``.

    Parameters
    ----------
    model : ChainModel
    q, qd, qdd : (n, 15)  level angles, rates and accelerations (rates default to zero).
    mode : ``independent`` | ``rhythm`` | ``l5s1`` (:mod:`spinestab.mechanics.chain_problem`).
    external_moment_S : (n, 3) or (3,), optional  pure moment on the torso, S. [N·m]
    tol : solver tolerance on the moment residual, relative to the moment capacity.
    engine : ``"numba"`` (compiled equations and QP), ``"numpy"`` (the reference), or None
        (default: compiled when numba is installed); :func:`chain_problems` and
        :func:`solve_warm`. The results agree to rounding.
    """
    problems = chain_problems(
        model, q, qd, qdd, mode=mode, external_moment_S=external_moment_S, engine=engine
    )
    solution = solve_warm(problems.A_eq, problems.b_eq, tol=tol, engine=engine)
    return assemble(model, problems, solution)


def compile_chain_kernels(model: ChainModel, mode: str = "independent") -> None:
    """Compile the kernels of :func:`chain_static_optimization` for ``mode`` (or load them
    from numba's disk cache: quick); nothing without numba. A caller that announces phases
    runs this as its own one, so that the compile after installation (about ten seconds)
    is not silent inside the optimisation."""
    if _qp_kernels is None:
        return
    # Two frames: an anchor and a frame warm started from it, the two paths of solve_warm.
    chain_static_optimization(model, np.zeros((2, N_CHAIN_DOF)), mode=mode)


#: Every ``_ANCHOR_STRIDE``-th frame is solved from the QP's own (least-norm) start; each
#: frame between starts from the multipliers of the nearest of them.
_ANCHOR_STRIDE = 8
#: Warm-started frames are solved to this fraction of ``tol``: from a cold start the last
#: Newton step lands on the optimum (to rounding) once the free set is right, and the
#: tighter test makes the warm path take that step too rather than stop at an iterate
#: within ``tol`` of it. Frames it does not converge are solved cold.
_WARM_TOL_FACTOR = 1e-3


def solve_warm(
    A: np.ndarray, b: np.ndarray, *, tol: float, engine: str | None = None
) -> BoxQPResult:
    """:func:`~spinestab.optimize.qp.solve_box_qp` (bounds 0 and 1) of every frame, more
    than three equations warm started from neighbouring frames.

    The frames of a movement change little from one to the next, nor does the set of
    fascicles at their bounds: started from a solved neighbour's multipliers, most frames
    converge in one Newton step (the step lands on the optimum once the free set is right)
    instead of four from the least-norm start (with three equations, one from either, and
    the least-norm start is kept). Warm-started frames are solved to
    ``_WARM_TOL_FACTOR * tol``, and cold if they do not converge. The minimiser is unique
    (strictly convex objective), so the start changes the path, not the solution.
    Anchor frames (every ``_ANCHOR_STRIDE``-th) are solved first; a frame whose nearest
    anchor is not OPTIMAL starts cold.

    ``engine``: ``"numba"`` solves frame by frame with the compiled twin of the reference
    (:mod:`spinestab.optimize.chain_qp_kernels`, the same starts and steps; the frames it
    hands back -- a singular Newton matrix, infeasible, not converged -- are solved by the
    reference from the least-norm start), ``"numpy"`` with the reference alone (vectorised
    over frames), None (default) the compiled one when numba is installed.
    """
    if engine is not None and engine not in ENGINES:
        raise InputError(f"solve_warm: engine must be one of {ENGINES} or None, got {engine!r}")
    if engine == "numba" and _qp_kernels is None:
        raise InputError("solve_warm: engine 'numba' needs numba (pip install numba)")
    n, k = np.shape(b)
    if n <= _ANCHOR_STRIDE or k <= 3:  # three equations converge in about one step cold
        return solve_box_qp(A, b, lower=0.0, upper=1.0, tol=tol)
    anchors = np.arange(0, n, _ANCHOR_STRIDE)
    rest = np.flatnonzero(np.arange(n) % _ANCHOR_STRIDE)
    near = np.minimum(np.rint(rest / _ANCHOR_STRIDE).astype(np.int64), anchors.size - 1)
    if engine != "numpy" and _qp_kernels is not None:
        A = np.ascontiguousarray(A, dtype=float)
        b = np.ascontiguousarray(b, dtype=float)
        valid = 0.0 < tol <= INFEASIBILITY_TOL and np.all(
            np.isfinite(b)
        )  # else the reference says why
        if valid and A.ndim == 3 and A.shape[:2] == (n, k):
            return _solve_compiled(A, b, tol, anchors, rest, anchors[near])
    first = solve_box_qp(A[anchors], b[anchors], lower=0.0, upper=1.0, tol=tol)
    usable = first.status[near] == Status.OPTIMAL
    parts = [(anchors, first)]
    cold = rest[~usable]
    if usable.any():
        warm = rest[usable]
        start = first.multipliers[near[usable]]
        tight = tol * _WARM_TOL_FACTOR
        second = solve_box_qp(A[warm], b[warm], tol=tight, start=start)
        ok = second.status == Status.OPTIMAL
        parts.append((warm[ok], second.take(ok)))
        cold = np.sort(np.concatenate([cold, warm[~ok]]))
    if cold.size:
        parts.append((cold, solve_box_qp(A[cold], b[cold], tol=tol)))
    return BoxQPResult.merged(n, parts)


#: Engines of :func:`solve_warm`.
ENGINES = ("numba", "numpy")


def _solve_compiled(A, b, tol, anchors, rest, nearest) -> BoxQPResult:
    """:func:`solve_warm` by the compiled kernel: the anchors, those it hands back by the
    reference, then the other frames from their ``nearest`` anchor where it is OPTIMAL
    (those handed back by the reference, cold). The kernel checks no input: a non-finite
    ``A`` shows as a non-finite capacity, and the reference reports it."""
    assert _qp_kernels is not None
    n, k, m = A.shape
    lam, a, grad = np.empty((n, k)), np.empty((n, m)), np.empty((n, k))
    code = np.full(n, _qp_kernels.HANDED_BACK, dtype=np.int8)
    iters, capacity, kkt = np.zeros(n, dtype=np.int64), np.empty(n), np.empty(n)
    status = np.full(n, Status.OPTIMAL, dtype=STATUS_DTYPE)
    out = (lam, a, grad, code, iters, capacity, kkt)
    start_row = np.full(n, -1, dtype=np.int64)
    fields = dict(
        a=a,
        multipliers=lam,
        status=status,
        residual=grad,  # b - A a until the end
        kkt_residual=kkt,
        iterations=iters,
        missing_moment=np.zeros((n, k)),
        capacity=capacity,
    )
    warm_tol = tol * _WARM_TOL_FACTOR

    def by_reference(frames: np.ndarray) -> None:
        ref = solve_box_qp(A[frames], b[frames], lower=0.0, upper=1.0, tol=tol)
        for name, value in fields.items():
            value[frames] = getattr(ref, name) if name != "residual" else -ref.residual
        code[frames] = np.where(ref.status == Status.OPTIMAL, _qp_kernels.CONVERGED, -1)

    kernel_args = (tol, warm_tol, INFEASIBILITY_TOL, MAX_ITER, *out)  # solve_box_qp's defaults
    _qp_kernels.solve_frames(A, b, anchors, start_row, *kernel_args)
    back = anchors[(code[anchors] != _qp_kernels.CONVERGED) | ~np.isfinite(capacity[anchors])]
    if back.size:
        by_reference(back)
    usable = code[nearest] == _qp_kernels.CONVERGED
    start_row[rest[usable]] = nearest[usable]
    _qp_kernels.solve_frames(A, b, rest, start_row, *kernel_args)
    back = rest[(code[rest] != _qp_kernels.CONVERGED) | ~np.isfinite(capacity[rest])]
    if back.size:
        by_reference(back)
    np.negative(grad, out=grad)
    span = _SATURATION_RTOL  # times (upper - lower) = 1
    return BoxQPResult(**fields, saturated_lower=a <= span, saturated_upper=a >= 1.0 - span)


def assemble(model: ChainModel, problems: ChainProblems, solution: BoxQPResult):
    """The per-level moments, residuals and loads of a solution of ``problems``."""
    a = np.clip(solution.a, 0.0, 1.0)
    n = a.shape[0]
    force = a * problems.muscle.active_per_activation + problems.muscle.passive
    muscle_moment, pull = level_tension_sums(problems, force)
    residual = problems.dynamics.required_muscle - muscle_moment
    infeasible = solution.status == Status.INFEASIBLE
    deficit = np.zeros((n, N_LEVELS, 3))
    if problems.mode == "independent":
        deficit[infeasible] = residual[infeasible]
    elif problems.mode == "l5s1":
        deficit[infeasible, 0] = residual[infeasible, 0]
    loads = level_loads(problems.dynamics, pull)
    return ChainStaticResult(
        model=model,
        problems=problems,
        solution=solution,
        activation=a,
        force=force,
        muscle_moment=muscle_moment,
        level_residual=residual,
        level_deficit=deficit,
        loads=loads,
    )
