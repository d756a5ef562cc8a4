"""Running one scenario: its feed-forward solution and, when it asks for them, its forward
runs and parameter sweep (used by ``spinestab run`` and
:func:`spinestab.study.reproduce.reproduce`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.forward.engine import compile_kernels
from spinestab.forward.reflex import spindle_rate
from spinestab.forward.simulate import simulate
from spinestab.forward.sweep import SweepResult, SweepSpec, sweep
from spinestab.mechanics.kinematics import muscle_geometry
from spinestab.optimize.static import (
    StableOptimizationResult,
    StaticOptimizationResult,
    stable_static_optimization,
    static_optimization,
)
from spinestab.progress import Reporter, phase
from spinestab.scenario.build import build, build_forward
from spinestab.scenario.document import Scenario
from spinestab.study.results import (
    ForwardOutput,
    RunResult,
    group_mean_activation,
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


def sweep_feedback(
    model, feedforward: StaticOptimizationResult, res: SweepResult, spec: SweepSpec
) -> dict[str, np.ndarray]:
    """PCSA-weighted mean feedback activation per group and sweep row, (n_runs, n) each. [-]

    The integrator's record when the sweep kept it (``keep_group_feedback``, as
    :func:`run_scenario` asks); otherwise recomputed from the sampled trajectories:
    ``c r(t - tau)`` with the spindle rate of the actual lengths and velocities at the
    samples (rates before the start are 0), equal to the integrator's when ``tau`` is a
    whole number of sample intervals (linear interpolation between samples otherwise).
    ``spec`` is the sweep's :class:`~spinestab.forward.sweep.SweepSpec` (its base reflex
    pattern).
    """
    if res.group_feedback is not None:  # recorded by the integrator: nothing to recompute
        return res.group_feedback
    base = spec.base_reflex(model)
    m = model.muscles
    l_d = feedforward.frames.geometry.length
    q, qd = res.q, res.qd
    if q is None or qd is None:
        raise ValueError("sweep_feedback needs the sweep's trajectories (keep_trajectories=True)")
    dt = float(res.time[1] - res.time[0])
    out = {g: np.zeros((len(res), res.time.size)) for g in model.group_names}
    for i in range(len(res)):
        geom = muscle_geometry(m.origin_S, m.insertion_T, q[i], second_derivatives=False)
        ldot = np.einsum("nmk,nk->nm", geom.moment_arm, qd[i])
        r = spindle_rate(
            geom.length,
            ldot,
            l_d,
            res.parameters["gain"][i] * base.gain,
            continuous=base.continuous,
        )
        lag = res.parameters["delay"][i] / dt
        r_pad = np.vstack([np.zeros((int(np.ceil(lag)) + 1, r.shape[1])), r])
        x = np.arange(r.shape[0]) + (r_pad.shape[0] - r.shape[0]) - lag
        j = np.floor(x + 1e-9).astype(int)
        w = np.clip(x - j, 0.0, 1.0)[:, None]
        delayed = (1.0 - w) * r_pad[j] + w * r_pad[np.minimum(j + 1, r_pad.shape[0] - 1)]
        a_fb = base.activation_per_rate * delayed
        for g in model.group_names:
            out[g][i] = group_mean_activation(model, a_fb, (g,))
    return out


def run_scenario(
    scenario: Scenario,
    *,
    feedforward: RunResult | None = None,
    report: Reporter | None = None,
) -> ScenarioRun:
    """Feed-forward solution of ``scenario`` and, when it asks for them, its forward runs.

    ``feedforward`` is a result of the same feed-forward problem to reuse (see
    :func:`same_feedforward`); otherwise it is solved here. ``report`` is told the
    phases (static optimisation, forward runs, the sweep run by run), see
    :mod:`spinestab.progress`.
    """
    model, motion, external = build(scenario)
    setup = build_forward(scenario, model, motion)
    if feedforward is None:
        with phase(report, "static optimisation"):
            if scenario.stability.enabled:
                feedforward = stable_static_optimization(
                    model,
                    motion,
                    constraint=scenario.stability.constraint(),
                    external_moment_T=external,
                )
            else:
                feedforward = static_optimization(model, motion, external_moment_T=external)
    if setup is None:
        return ScenarioRun(scenario, feedforward, None)
    model = main_solution(feedforward).model
    main = main_solution(feedforward)
    reflex, perturbation, options = setup.reflex, setup.perturbation, setup.options
    with phase(report, "compiling the forward kernels (once after installation)"):
        compile_kernels(model)  # from numba's cache when it is there: quick, no message
    with phase(report, "forward run"):
        run = simulate(model, main, reflex=reflex, perturbation=perturbation, options=options)
        plain = (
            simulate(
                model, feedforward.plain, reflex=reflex, perturbation=perturbation, options=options
            )
            if isinstance(feedforward, StableOptimizationResult)
            else None
        )
    res = labels = feedback = None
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
        with phase(report, "sweep feedback"):
            feedback = sweep_feedback(model, main, res, setup.sweep)
    return ScenarioRun(
        scenario,
        feedforward,
        ForwardOutput(
            run=run, plain=plain, sweep=res, sweep_labels=labels, sweep_feedback=feedback
        ),
    )
