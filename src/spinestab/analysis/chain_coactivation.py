"""The least co-activation that makes the chain's delayed reflex loop stable with a delay
margin: :mod:`spinestab.analysis.coactivation` applied to the lumbar chain.

Requirement at a static posture of the chain: with the reflex's gains and one common delay
``tau`` for every fascicle, the rightmost characteristic root of the chain's delayed loop
at rest (:func:`spinestab.analysis.chain_loop.chain_delayed_loop`) has real part at most
``-decay`` for every ``tau`` in ``[0, delay_margin]`` (checked at ``n_delays`` equally
spaced delays, the ends included).

Co-activation family: the certified stability-constrained recruitment of the chain
(:func:`spinestab.optimize.chain_lmi.chain_stability_optimization`: min sum a^2 with the
mode's equations and the potential Hessian ``K(a) ⪰ mu I``), whose stiffness margin ``mu``
[N·m/rad] is the co-activation level, from the plain recruitment's own smallest eigenvalue
(no co-activation) to the largest reachable margin; the same bisection as the single
joint (:func:`spinestab.analysis.coactivation.bisect_margin`), under the same assumption
that the requirement is monotone in ``mu`` along the bracket.

Without feedback (gain 0) the requirement at rest is the open loop's stability; with the
damping positive definite that holds exactly when the potential Hessian is positive
definite (the Kelvin-Tait-Chetaev theorem: Thomson & Tait 1879, *Treatise on Natural
Philosophy*; Chetaev 1961, *The Stability of Motion*), so the least margin found is 0 to
within the bisection tolerance -- the energy criterion of
:func:`spinestab.optimize.chain_stability.minimum_stabilising_coactivation` reached
through the LMI instead of a uniform floor (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.analysis.chain_loop import chain_delayed_loop
from spinestab.analysis.coactivation import MARGIN_TOL, CoactivationOutcome, bisect_margin
from spinestab.analysis.loop import DEFAULT_RECTIFICATION
from spinestab.analysis.maps import rightmost_mode
from spinestab.analysis.spectrum import DEFAULT_NODES
from spinestab.errors import InputError
from spinestab.forward.reflex import ReflexGains
from spinestab.mechanics.chain import N_CHAIN_DOF, N_LEVELS, ChainModel
from spinestab.optimize.chain_lmi import ChainStabilityResult, chain_stability_optimization
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.status import Status

#: Fraction of the span from the plain recruitment's margin to the largest reachable one by
#: which the bisection's upper end starts below the latter.
REACH_BACK_OFF = 0.1


@dataclass(frozen=True)
class ChainCoactivation(CoactivationOutcome):
    """The least co-activation found at one posture of the chain.

    outcome : ``"plain"`` (the plain recruitment already meets the requirement),
        ``"found"``, ``"unreachable"`` (not even the largest reachable margin meets it),
        ``"infeasible"`` (no activation satisfies the mode's equations) or
        ``"not_converged"`` (the certified optimisation stopped short near the largest
        reachable margin: unknown whether the requirement can be met; activation and
        compression are the plain recruitment's).
    energy_margin : mu of the solution [N·m/rad] (the plain recruitment's smallest Hessian
        eigenvalue for ``"plain"``; NaN when not converged); energy_margin_failing : the
        largest mu certified to fail (NaN if none).
    activation, plain_activation : (m,) [-]; coactivation : their difference (m,) [-].
    abscissa : worst rightmost real part over the checked delays at the solution [1/s];
    plain_abscissa : the same for the plain recruitment [1/s].
    shares : (5,) the level shares of the worst root at the solution (L5-S1 ... L1-L2).
    compression, plain_compression : (5,) disc compression per level [N].
    evaluations : optimisation solves used.
    """

    outcome: str
    energy_margin: float
    energy_margin_failing: float
    activation: np.ndarray
    plain_activation: np.ndarray
    abscissa: float
    plain_abscissa: float
    shares: np.ndarray
    compression: np.ndarray
    plain_compression: np.ndarray
    evaluations: int


def chain_worst_abscissa(
    model: ChainModel,
    q,
    activation,
    reflex: ReflexGains,
    delays,
    *,
    bergmark_q: float,
    mode: str,
    rectification: float = DEFAULT_RECTIFICATION,
    nodes: int = DEFAULT_NODES,
) -> tuple[float, np.ndarray]:
    """The largest rightmost real part of the chain's rest loop at the posture ``q`` (15,)
    with ``activation`` (m,) over the common ``delays`` [1/s], and that root's level shares."""
    loop = chain_delayed_loop(
        model,
        np.reshape(q, (1, N_CHAIN_DOF)),
        np.reshape(activation, (1, -1)),
        reflex,
        bergmark_q=bergmark_q,
        mode=mode,
        rectification=rectification,
    )
    worst, shares = -np.inf, np.full(N_LEVELS, np.nan)
    for tau in delays:
        root, drift = rightmost_mode(loop, 0, 1.0, tau, nodes=nodes)
        if root.real > worst:
            worst = root.real
            shares = (
                loop.mode_shares(drift.mode[: loop.dimension])
                if drift is not None
                else loop.level_shares(0, root, loop.system(0, delay=tau))
            )
    return float(worst), shares


def chain_least_coactivation(
    model: ChainModel,
    q,
    reflex: ReflexGains,
    delay_margin: float,
    *,
    bergmark_q: float = 10.0,
    mode: str = "independent",
    decay: float = 0.0,
    rectification: float = DEFAULT_RECTIFICATION,
    n_delays: int = 5,
    margin_tol: float = MARGIN_TOL,
    max_evaluations: int = 40,
) -> ChainCoactivation:
    """Least co-activation at the static posture ``q`` (15,) [rad] of the chain (module
    docstring); ``delay_margin`` [s] and ``decay`` [1/s] set the requirement, ``bergmark_q``
    the muscle stiffness of both the LMI and the loop."""
    tau_m = float(delay_margin)
    if not (np.isfinite(tau_m) and tau_m >= 0):
        raise InputError(f"delay margin must be finite and >= 0 s, got {delay_margin!r}")
    if not (np.isfinite(decay) and decay >= 0):
        raise InputError(f"decay rate must be finite and >= 0 1/s, got {decay!r}")
    q = np.asarray(q, dtype=float)
    if q.shape != (N_CHAIN_DOF,) or not np.all(np.isfinite(q)):
        raise InputError(
            f"chain posture must be {N_CHAIN_DOF} finite level angles in rad, got shape {q.shape}"
        )
    delays = np.linspace(0.0, tau_m, max(2, int(n_delays))) if tau_m > 0 else np.zeros(1)
    evaluations = 0

    def solve(mu: float) -> ChainStabilityResult:
        nonlocal evaluations
        evaluations += 1
        return chain_stability_optimization(
            model, q[None], bergmark_q=bergmark_q, mode=mode, margin=mu
        )

    def worst(activation) -> tuple[float, np.ndarray]:
        return chain_worst_abscissa(
            model,
            q,
            activation,
            reflex,
            delays,
            bergmark_q=bergmark_q,
            mode=mode,
            rectification=rectification,
        )

    # Each evaluated solution with its worst root's shares (at most max_evaluations).
    evaluated: list[tuple[ChainStabilityResult, np.ndarray]] = []

    def alpha(res: ChainStabilityResult) -> float:
        value, shares = worst(res.activation[0])
        evaluated.append((res, shares))
        return value

    plain = chain_static_optimization(model, q[None], mode=mode)
    a_plain = plain.activation[0]
    plain_loads = plain.loads.compression[0]

    def result(outcome, mu, mu_fail, res, alpha_value, alpha_plain, shares):
        return ChainCoactivation(
            outcome=outcome,
            energy_margin=float(mu),
            energy_margin_failing=float(mu_fail),
            activation=np.array(a_plain if res is None else res.activation[0]),
            plain_activation=np.array(a_plain),
            abscissa=float(alpha_value),
            plain_abscissa=float(alpha_plain),
            shares=np.asarray(shares, dtype=float),
            compression=np.array(plain_loads if res is None else res.loads.compression[0]),
            plain_compression=np.array(plain_loads),
            evaluations=evaluations,
        )

    nan = np.full(N_LEVELS, np.nan)
    if plain.status[0] != Status.OPTIMAL:
        return result("infeasible", np.nan, np.nan, None, np.nan, np.nan, nan)
    alpha_plain, plain_shares = worst(a_plain)
    # The plain recruitment's smallest eigenvalue: the margin at which the LMI is inactive.
    mu_lo = float(solve(0.0).plain_min_eigenvalue[0])
    if alpha_plain <= -decay:
        return result("plain", mu_lo, np.nan, None, alpha_plain, alpha_plain, plain_shares)
    out = bisect_margin(
        solve,
        alpha,
        mu_lo,
        decay=decay,
        margin_tol=margin_tol,
        max_evaluations=max_evaluations,
        evaluations=lambda: evaluations,
        # Right at the reachable margin the chain's barrier does not converge (it took 2.9 s
        # to say so on upright independent levels, then the step back): start 10 % below.
        back_off=REACH_BACK_OFF,
    )
    shares = next((sh for res, sh in evaluated if res is out.solution), nan)
    return result(
        out.outcome, out.margin, out.margin_failing, out.solution, out.abscissa, alpha_plain,
        shares,
    )  # fmt: skip
