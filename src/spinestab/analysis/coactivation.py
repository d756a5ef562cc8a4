"""The least co-activation that makes the delayed reflex loop stable with a delay margin.

Requirement at a static posture (or a frame): with the reflex's gains and one common delay
``tau`` for every muscle, the rightmost characteristic root of the delayed loop
(:mod:`spinestab.analysis.loop`) has real part at most ``-decay`` for every ``tau`` in
``[0, delay_margin]`` (checked at ``n_delays`` equally spaced delays, the ends included).

Method (an outer loop over one scalar co-activation level). The stability-constrained
static optimisation (:func:`spinestab.optimize.static.stable_static_optimization`, paper
eq. 10 with the energy LMI ``lambda_min(H(a)) >= mu``, solved to global optimality) gives
for each stiffness margin ``mu`` [N·m/rad] the least-``sum a^2`` activation ``a(mu)``;
``mu`` is the co-activation level. It runs from the plain solution's own
``lambda_min(H)`` (the constraint inactive: no co-activation) to the largest reachable
margin. Bisection finds the least ``mu`` whose ``a(mu)`` meets the requirement. ``mu`` may
be negative: the reflex supplies stiffness the intrinsic muscle stiffness does not, which
is how a reflex lowers the co-activation needed. The requirement is assumed monotone in
``mu`` along the bracket (more co-activation, more stiffness and damping); the result
records both ends of the final bracket. Without feedback (gain 0) the requirement is the
paper's eigenvalue criterion on A with a margin, reached through the energy LMI.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from spinestab.analysis.loop import DEFAULT_RECTIFICATION, delayed_loop
from spinestab.analysis.maps import abscissa
from spinestab.analysis.spectrum import DEFAULT_NODES
from spinestab.errors import InputError
from spinestab.forward.reflex import ReflexGains
from spinestab.mechanics.model import Model
from spinestab.mechanics.motion import Motion
from spinestab.mechanics.stability import StiffnessModel
from spinestab.optimize.static import StabilityConstraint, stable_static_optimization
from spinestab.status import Status

#: Bisection tolerance on the stiffness margin. [N·m/rad]
MARGIN_TOL = 0.05


class CoactivationOutcome:
    """What the single joint's and the chain's least co-activations share: the activation
    found, the plain one and the outcome."""

    outcome: str
    energy_margin: float
    activation: np.ndarray
    plain_activation: np.ndarray
    abscissa: float
    plain_abscissa: float

    @property
    def coactivation(self) -> np.ndarray:
        """The activation added to the plain recruitment (m,) [-]."""
        return self.activation - self.plain_activation

    @property
    def meets(self) -> bool:
        """The requirement holds (``"plain"`` or ``"found"``)."""
        return self.outcome in ("plain", "found")


@dataclass(frozen=True)
class Coactivation(CoactivationOutcome):
    """The least co-activation found at one posture.

    outcome : ``"plain"`` (the plain solution already meets the requirement), ``"found"``,
        ``"unreachable"`` (not even the largest reachable margin meets it),
        ``"infeasible"`` (no activation produces the required moment) or
        ``"not_converged"`` (the constrained optimisation stopped short of a certificate
        near the largest reachable margin: whether the requirement can be met is unknown;
        activation and compression are the plain solution's).
    energy_margin : mu of the solution [N·m/rad] (the plain solution's lambda_min(H) for
        ``"plain"``; NaN when not converged); energy_margin_failing : the largest mu
        certified to fail (NaN if none).
    activation, plain_activation : (m,) [-]; coactivation : their difference (m,) [-].
    abscissa : worst rightmost real part over the checked delays at the solution [1/s];
    plain_abscissa : the same for the plain solution [1/s].
    compression, plain_compression : L5-S1 compression [N].
    evaluations : optimisation solves used.
    """

    outcome: str
    energy_margin: float
    energy_margin_failing: float
    activation: np.ndarray
    plain_activation: np.ndarray
    abscissa: float
    plain_abscissa: float
    compression: float
    plain_compression: float
    evaluations: int


def worst_abscissa(
    model: Model,
    frames,
    activation,
    reflex: ReflexGains,
    delays: np.ndarray,
    *,
    stiffness: StiffnessModel,
    rectification: float,
    nodes: int = DEFAULT_NODES,
) -> float:
    """Largest rightmost real part of the rectified loop at frame 0 over the common
    ``delays`` (:func:`spinestab.analysis.maps.abscissa`: drift modes included). [1/s]"""
    loop = delayed_loop(
        model, frames, activation, reflex, stiffness=stiffness, rectification=rectification
    )
    return max(abscissa(loop, 0, 1.0, t, nodes=nodes) for t in delays)


def least_coactivation(
    model: Model,
    q,
    reflex: ReflexGains,
    delay_margin: float,
    *,
    decay: float = 0.0,
    stiffness: StiffnessModel | None = None,
    rectification: float = DEFAULT_RECTIFICATION,
    n_delays: int = 5,
    external_moment_T=None,
    margin_tol: float = MARGIN_TOL,
    max_evaluations: int = 40,
) -> Coactivation:
    """Least co-activation at the static posture ``q`` (3,) [rad] (see the module docstring).

    ``delay_margin`` [s] and ``decay`` [1/s] set the requirement; ``stiffness`` is used both
    by the LMI and by the loop's A0 (default :class:`StiffnessModel`).
    """
    stiffness = StiffnessModel() if stiffness is None else stiffness
    tau_m = float(delay_margin)
    if not (np.isfinite(tau_m) and tau_m >= 0):
        raise InputError(f"delay margin must be finite and >= 0 s, got {delay_margin!r}")
    if not (np.isfinite(decay) and decay >= 0):
        raise InputError(f"decay rate must be finite and >= 0 1/s, got {decay!r}")
    q = np.asarray(q, dtype=float).reshape(1, 3)
    if not np.all(np.isfinite(q)):
        raise InputError(f"posture must be finite angles in rad, got {q[0].tolist()}")
    motion = Motion(time=np.zeros(1), q=q, qd=np.zeros((1, 3)), qdd=np.zeros((1, 3)))
    delays = np.linspace(0.0, tau_m, max(2, int(n_delays))) if tau_m > 0 else np.zeros(1)
    evaluations = 0

    def solve(mu: float):
        nonlocal evaluations
        evaluations += 1
        return stable_static_optimization(
            model,
            motion,
            constraint=StabilityConstraint(
                criterion="energy", margin=mu, stiffness=stiffness, damping_margin=None
            ),
            external_moment_T=external_moment_T,
        )

    def alpha(res) -> float:
        return worst_abscissa(
            model,
            res.plain.frames,
            res.stable.activation,
            reflex,
            delays,
            stiffness=stiffness,
            rectification=rectification,
        )

    first = solve(0.0)
    plain = first.plain
    a_plain = plain.activation[0]
    c_plain = float(plain.joint_load.compression[0])

    def result(outcome, mu, mu_fail, res, alpha_value, alpha_plain):
        a = a_plain if res is None else res.stable.activation[0]
        c = c_plain if res is None else float(res.stable.joint_load.compression[0])
        return Coactivation(
            outcome=outcome,
            energy_margin=float(mu),
            energy_margin_failing=float(mu_fail),
            activation=np.array(a),
            plain_activation=np.array(a_plain),
            abscissa=float(alpha_value),
            plain_abscissa=float(alpha_plain),
            compression=c,
            plain_compression=c_plain,
            evaluations=evaluations,
        )

    if not plain.feasible:
        return result("infeasible", np.nan, np.nan, None, np.nan, np.nan)
    alpha_plain = worst_abscissa(
        model,
        plain.frames,
        plain.activation,
        reflex,
        delays,
        stiffness=stiffness,
        rectification=rectification,
    )
    mu_lo = float(first.plain_stability.energy_min_eigenvalue[0])
    if alpha_plain <= -decay:
        return result("plain", mu_lo, np.nan, None, alpha_plain, alpha_plain)
    out = bisect_margin(
        solve,
        alpha,
        mu_lo,
        decay=decay,
        margin_tol=margin_tol,
        max_evaluations=max_evaluations,
        evaluations=lambda: evaluations,
    )
    return result(
        out.outcome, out.margin, out.margin_failing, out.solution, out.abscissa, alpha_plain
    )


@dataclass(frozen=True)
class MarginBracket:
    """The end of :func:`bisect_margin`: ``outcome`` (``"found"``, ``"unreachable"`` or
    ``"not_converged"``: the optimisation stopped short of a certificate at the upper end,
    so that the reachable margin is unknown), the least margin found meeting the
    requirement (the largest tried when unreachable; NaN when not converged), the largest
    margin certified to fail, the solution at ``margin`` (None when not converged) and its
    worst abscissa [1/s]."""

    outcome: str
    margin: float
    margin_failing: float
    solution: object
    abscissa: float


def bisect_margin(
    solve: Callable[[float], Any],
    alpha: Callable[[Any], float],
    mu_lo: float,
    *,
    decay: float,
    margin_tol: float,
    max_evaluations: int,
    evaluations: Callable[[], int],
    span: float = 1e4,
    back_off: float = 0.0,
) -> MarginBracket:
    """The least stiffness margin ``mu`` in ``[mu_lo, reachable]`` whose recruitment
    ``solve(mu)`` has ``alpha(solve(mu)) <= -decay`` (module docstring), for any model whose
    certified recruitment of one frame has a ``status`` and, where the margin is infeasible,
    the largest reachable one as ``best_margin``; ``evaluations()`` counts the solves so far.
    The plain solution (``mu_lo``, its own smallest eigenvalue) is known to fail. The
    upper end starts ``margin_tol`` below the largest reachable margin, or ``back_off`` of
    the way from it towards ``mu_lo`` when larger (where the solver would stop short of a
    certificate right at the reachable margin, as the chain's does)."""

    def ok(res) -> bool:
        return bool(Status.ok_mask(res.status)[0])

    def unsolved(res) -> bool:
        """Neither certified nor proved infeasible: the solver stopped short."""
        return not ok(res) and res.status[0] != Status.INFEASIBLE

    # Upper end: the largest reachable margin (the LMI reports it where mu is infeasible).
    probe = solve(max(mu_lo, 0.0) + span)
    if probe.status[0] == Status.INFEASIBLE:
        reach = float(probe.best_margin[0])
        mu_hi = reach - max(margin_tol, back_off * (reach - mu_lo))
    else:
        mu_hi = max(mu_lo, 0.0) + span
    hi = solve(mu_hi)
    stopped_short = unsolved(probe) or unsolved(hi)
    # Right at the best margin the barrier solver may stop short of a certificate: step back.
    for _ in range(4):
        if ok(hi):
            break
        mu_hi = mu_lo + 0.9 * (mu_hi - mu_lo)
        hi = solve(mu_hi)
        stopped_short |= unsolved(hi)
    if not ok(hi) and stopped_short:
        # No certified upper end: the reachable margin is not known, so neither is whether
        # the requirement can be met. Reported as such, never as unreachable.
        return MarginBracket("not_converged", np.nan, mu_lo, None, np.nan)
    alpha_hi = alpha(hi) if ok(hi) else np.inf
    if alpha_hi > -decay:
        return MarginBracket("unreachable", mu_hi, mu_hi, hi, alpha_hi)
    best, best_alpha, mu_fail = hi, alpha_hi, mu_lo
    while mu_hi - mu_lo > margin_tol and evaluations() < max_evaluations:
        mid = 0.5 * (mu_lo + mu_hi)
        res = solve(mid)
        if not ok(res):
            # Not certified at mid: the bracket moves up past it (the margin found stays
            # a certified one), but mid is not recorded as failing.
            mu_lo = mid
            continue
        a_mid = alpha(res)
        if a_mid <= -decay:
            mu_hi, best, best_alpha = mid, res, a_mid
        else:
            mu_lo = mu_fail = mid
    return MarginBracket("found", mu_hi, mu_fail, best, best_alpha)
