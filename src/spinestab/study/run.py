"""Running one scenario: its feed-forward solution and, when it asks for them, its forward
runs and parameter sweep (used by ``spinestab run`` and
:func:`spinestab.study.reproduce.reproduce`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.forward.engine import compile_kernels, compile_kernels_in_background
from spinestab.forward.simulate import simulate
from spinestab.forward.sweep import sweep
from spinestab.mechanics.model import Model
from spinestab.mechanics.motion import Motion
from spinestab.optimize.static import (
    StableOptimizationResult,
    stable_static_optimization,
    static_optimization,
)
from spinestab.progress import Reporter, phase
from spinestab.scenario.build import ForwardSetup, build, build_forward, scenario_loads
from spinestab.scenario.document import Scenario
from spinestab.study.results import (
    ForwardOutput,
    RunResult,
    main_solution,
    sweep_labels,
)

_FEEDFORWARD_TABLES = (
    "model",
    "trunk",
    "muscle",
    "motion",
    "external",
    "optimization",
    "stability",
    "subject",
    "load",
)


# --------------------------------------------------------------------------- one scenario


@dataclass(frozen=True)
class ScenarioRun:
    """A scenario run: its feed-forward result and its forward simulations (or None)."""

    scenario: Scenario
    result: RunResult
    forward: ForwardOutput | None

    @property
    def ok(self) -> bool:
        """Every frame solved (or stabilised) and every trajectory finite."""
        return self.result.feasible and (self.forward is None or self.forward.finite)


def same_feedforward(a: Scenario, b: Scenario) -> bool:
    """True when both scenarios pose the same feed-forward problem."""
    return all(getattr(a, k) == getattr(b, k) for k in _FEEDFORWARD_TABLES)


def run_scenario(
    scenario: Scenario,
    *,
    feedforward: RunResult | None = None,
    report: Reporter | None = None,
    built: tuple[Model, Motion, np.ndarray] | None = None,
    forward: tuple[ForwardSetup | None] | None = None,
) -> ScenarioRun:
    """Feed-forward solution of ``scenario`` and, when it asks for them, its forward runs.

    ``feedforward`` is a result of the same feed-forward problem to reuse (see
    :func:`same_feedforward`); otherwise it is solved here. ``report`` is told the
    phases (static optimisation, forward runs, the sweep run by run), see
    :mod:`spinestab.progress`. ``built`` is :func:`~spinestab.scenario.build.build` of
    ``scenario`` when the caller has it already, ``forward`` the one-tuple of
    :func:`~spinestab.scenario.build.build_forward` of it (its checks done, its warnings
    given).
    """
    model, motion, external = build(scenario) if built is None else built
    loads = scenario_loads(scenario, motion)
    moment = None if loads is not None else external  # else part of the loads
    setup = build_forward(scenario, model, motion) if forward is None else forward[0]
    if setup is not None:
        # The forward runs need the compiled kernels: compiled beside the static optimisation
        # after installation, loaded from the disk cache afterwards.
        compile_kernels_in_background(model)
    if feedforward is None:
        with phase(report, "static optimisation"):
            if scenario.stability.enabled:
                feedforward = stable_static_optimization(
                    model,
                    motion,
                    constraint=scenario.stability.constraint(),
                    external_moment_T=moment,
                    loads=loads,
                )
            else:
                feedforward = static_optimization(
                    model, motion, external_moment_T=moment, loads=loads
                )
    if setup is None:
        return ScenarioRun(scenario, feedforward, None)
    model = main_solution(feedforward).model
    main = main_solution(feedforward)
    reflex, perturbation, options = setup.reflex, setup.perturbation, setup.options
    with phase(report, "compiling the forward kernels (once after installation)"):
        # From numba's cache when it is there: quick, and a phase shorter than a second is
        # not announced.
        compile_kernels(model)
    with phase(report, "forward run"):
        run = simulate(model, main, reflex=reflex, perturbation=perturbation, options=options)
        plain = (
            simulate(
                model, feedforward.plain, reflex=reflex, perturbation=perturbation, options=options
            )
            if isinstance(feedforward, StableOptimizationResult)
            else None
        )
    res = labels = None
    if setup.sweep is not None:
        with phase(report, "sweep") as step:
            res = sweep(
                model,
                main,
                setup.sweep,
                options=setup.options,
                keep_trajectories=True,
                keep_group_feedback=True,
                progress=step,
            )
        labels = sweep_labels(res)
    return ScenarioRun(
        scenario,
        feedforward,
        ForwardOutput(run=run, plain=plain, sweep=res, sweep_labels=labels),
    )
