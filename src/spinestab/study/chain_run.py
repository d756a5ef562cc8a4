"""Running a scenario of the multi-level lumbar chain and writing its result folder.

A chain run (``spinestab run`` on a ``[chain]`` scenario, :mod:`spinestab.scenario.chain`):
the trunk motion spread over the five levels by the lumbar rhythm, the static optimisation
of the chosen mode (:func:`spinestab.optimize.chain_static.chain_static_optimization`), the
potential-energy Hessian of the chain at every frame (Bergmark q of ``[chain]``), and, with
``[coactivation]``, stability against a uniform activation floor at chosen postures
(Cholewicki & McGill 1996). The folder is written atomically like a single-joint run
(:func:`spinestab.io.folders.atomic_directory`); ``docs/multilevel.md`` lists its files.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from spinestab.analysis.chain_coactivation import ChainCoactivation, chain_least_coactivation
from spinestab.analysis.chain_eigenvalue import (
    SOURCES,
    ChainEigenvalueResult,
    chain_eigenvalue_optimization,
)
from spinestab.analysis.chain_motion import open_loop_abscissa
from spinestab.conventions import CLINICAL_ANGLE_NAMES, MS_TO_S, to_clinical_deg
from spinestab.forked import machine_cores
from spinestab.forward.chain_simulate import (
    ChainSimulationResult,
    compile_chain_forward,
    compile_chain_forward_in_background,
    simulate_chain,
)
from spinestab.forward.chain_sweep import ChainSweepResult, chain_sweep
from spinestab.io.folders import atomic_directory, write_table
from spinestab.mechanics.chain import LEVEL_KEYS, LEVELS, N_LEVELS, ChainModel, mode_matrix
from spinestab.mechanics.chain_problem import chain_problems
from spinestab.mechanics.chain_stability import ChainStiffness, chain_stiffness
from spinestab.optimize.chain_lmi import ChainStabilityResult, chain_stability_optimization
from spinestab.optimize.chain_stability import (
    CoactivationResult,
    floored_recruitment,
    minimum_stabilising_coactivation,
)
from spinestab.optimize.chain_static import (
    ChainStaticResult,
    chain_static_optimization,
    compile_chain_kernels,
)
from spinestab.progress import Reporter, phase
from spinestab.scenario.chain import ChainScenario, ChainTask, build_chain_task
from spinestab.scenario.document import scenario_to_toml
from spinestab.status import Status
from spinestab.study.results import (
    _EXACT,
    FigureWriter,
    _clinical_columns,
    _frame_table,
    _muscle_table,
    _write_csv,
    sweep_labels,
)
from spinestab.version import __version__


@dataclass(frozen=True)
class FloorPoint:
    """The recruitment with a uniform activation floor at one posture.

    floor : the floor [-]; feasible : the floored QP was solved; min_eigenvalue : smallest
    eigenvalue of the Hessian [N·m/rad] (NaN if infeasible); buckling_level : the level of
    the weakest mode; compression : (5,) per-level compression [N] (NaN if infeasible);
    sum_a2 : sum of squared activations.
    """

    floor: float
    feasible: bool
    min_eigenvalue: float
    buckling_level: str
    compression: np.ndarray
    sum_a2: float


@dataclass(frozen=True)
class PostureCoactivation:
    """Stability against co-activation at one posture, for one Bergmark q."""

    time: float
    frame: int
    bergmark_q: float
    curve: tuple[FloorPoint, ...]
    minimum: CoactivationResult


@dataclass(frozen=True)
class PostureDelayCoactivation:
    """The least co-activation for the delay margin at one posture, for one Bergmark q."""

    time: float
    frame: int
    bergmark_q: float
    least: ChainCoactivation


@dataclass(frozen=True)
class ChainRun:
    """A chain scenario's results: the task, the static optimisation, the frame-by-frame
    stiffness and the co-activation analyses (empty when not asked for)."""

    scenario: ChainScenario
    task: ChainTask
    result: ChainStaticResult
    stiffness: ChainStiffness
    #: (n,) the largest real part of the eigenvalues of the frozen-time state matrix along
    #: the motion, without feedback (:func:`~spinestab.analysis.chain_motion.
    #: open_loop_abscissa`), at the min sum a^2 recruitment. [1/s]
    state_abscissa: np.ndarray
    coactivation: tuple[PostureCoactivation, ...]
    stable: ChainStabilityResult | None = None
    #: With ``[stability]``: the same at the certified recruitment. [1/s]
    stable_state_abscissa: np.ndarray | None = None
    forward: ChainSimulationResult | None = None
    delay_coactivation: tuple[PostureDelayCoactivation, ...] = ()
    sweep: ChainSweepResult | None = None
    #: With ``[stability] criterion = "eigenvalue"``: the recruitment under the paper's
    #: criterion along the motion (its ``certified`` is ``stable``).
    eigenvalue: ChainEigenvalueResult | None = None

    @property
    def model(self) -> ChainModel:
        return self.task.model

    @property
    def finite(self) -> bool:
        """The forward run (if any) stayed finite."""
        return self.forward is None or bool(np.all(np.isfinite(self.forward.q)))

    @property
    def feasible(self) -> bool:
        """Every frame solved, and with ``[stability]`` every frame certified stable (with
        the eigenvalue criterion: every frame meeting it)."""
        if not self.result.feasible:
            return False
        if self.eigenvalue is not None:
            return bool(np.all(self.eigenvalue.meets_criterion))
        return self.stable is None or bool(np.all(self.stable.status == Status.OPTIMAL))


def floor_curve(
    model: ChainModel, q, floors, *, bergmark_q: float, mode: str
) -> tuple[FloorPoint, ...]:
    """The min sum a^2 recruitment with ``floor <= a <= 1`` at posture ``q`` (15,) for each
    floor, and the smallest eigenvalue of the chain's potential Hessian it gives."""
    q = np.asarray(q, dtype=float).reshape(1, -1)
    problems = chain_problems(model, q, mode=mode)
    C = mode_matrix(model, mode)
    out = []
    for c in floors:
        found = floored_recruitment(model, q, problems, float(c), bergmark_q=bergmark_q, C=C)
        if found is None:
            nan = np.full(N_LEVELS, np.nan)
            out.append(FloorPoint(float(c), False, float("nan"), "", nan, float("nan")))
            continue
        res, st = found
        out.append(
            FloorPoint(
                float(c),
                True,
                float(st.min_eigenvalue[0]),
                st.buckling_level(0),
                res.loads.compression[0].copy(),
                float(np.sum(res.activation[0] ** 2)),
            )
        )
    return tuple(out)


def run_chain_scenario(
    scenario: ChainScenario, *, report: Reporter | None = None, task: ChainTask | None = None
) -> ChainRun:
    """Solve a chain scenario (module docstring); ``report`` is told the phases; ``task``
    is :func:`~spinestab.scenario.chain.build_chain_task` of it when the caller has it."""
    task = build_chain_task(scenario) if task is None else task
    model, mode = task.model, scenario.chain.mode
    if task.forward is not None:
        # The forward kernel compiles in a child process beside the optimisation and the
        # stability analyses (after installation; it merely loads a warm cache).
        compile_chain_forward_in_background(model)
    with phase(report, "compiling the chain kernels (once after installation)"):
        # From numba's cache when it is there: quick, and a phase shorter than a second is
        # not announced.
        compile_chain_kernels(model, mode)
    with phase(report, "static optimisation of the chain"):
        result = chain_static_optimization(model, task.q, task.qd, task.qdd, mode=mode)
    C = mode_matrix(model, mode)

    def abscissa(activation, step, hessian=None) -> np.ndarray:
        """max Re eig of the open-loop state matrix along the motion at ``activation``
        (n, m), or at each of a stack of recruitments (s, n, m)."""
        return open_loop_abscissa(
            model,
            task.q,
            task.qd,
            task.qdd,
            activation,
            bergmark_q=scenario.chain.bergmark_q,
            mode=mode,
            potential_hessian=hessian,
            progress=step,
        )

    certified = scenario.stability.enabled and scenario.stability.criterion == "energy"
    with phase(report, "stability of the chain") as step:
        stiffness = chain_stiffness(
            model, task.q, result.force, bergmark_q=scenario.chain.bergmark_q, C=C
        )
        if not certified:  # else with the certified recruitment's, in one pass (below)
            state_abscissa = abscissa(result.activation, step, stiffness.hessian)
    stable = stable_abscissa = eigenvalue = None
    # What both stability-constrained optimisations are given.
    motion = (model, task.q, task.qd, task.qdd)
    shared: dict[str, Any] = dict(
        bergmark_q=scenario.chain.bergmark_q,
        mode=mode,
        damping_margin=scenario.stability.damping_margin,
        consecutive=True,
    )
    if scenario.stability.enabled and scenario.stability.criterion == "eigenvalue":
        title = "stability-constrained optimisation of the chain (eigenvalue criterion)"
        with phase(report, title) as step:
            eigenvalue = chain_eigenvalue_optimization(
                *motion,
                decay=scenario.stability.decay_per_s or 0.0,
                lmi_margin=scenario.stability.margin_Nm_per_rad,
                processes=machine_cores(),  # the same bits in any number of processes
                progress=step,
                **shared,
            )
            stable, stable_abscissa = eigenvalue.certified, eigenvalue.lmi_abscissa
    elif certified:
        with phase(report, "stability-constrained optimisation of the chain") as step:
            stable = chain_stability_optimization(
                *motion, margin=scenario.stability.margin_Nm_per_rad, **shared
            )
            both = np.stack([result.activation, stable.activation])
            state_abscissa, stable_abscissa = abscissa(both, step)
    forward = None
    if task.forward is not None:
        setup = task.forward
        with phase(report, "compiling the chain's forward kernel (once after installation)"):
            compile_chain_forward(model)
        with phase(report, "forward run of the chain"):
            forward = simulate_chain(
                model,
                result,
                task.motion.time,
                task.q,
                task.qd,
                reflex=setup.reflex,
                perturbation=setup.perturbation,
                options=setup.options,
            )
    sweep = None
    if task.forward is not None and task.forward.sweep is not None:
        spec = task.forward.sweep
        with phase(report, f"sweep of {len(spec)} forward runs of the chain") as step:
            sweep = chain_sweep(
                model,
                result,
                task.motion.time,
                task.q,
                task.qd,
                spec,
                options=task.forward.options,
                progress=step,
                threads=machine_cores(),  # the rows do not depend on it
                keep_time_courses=scenario.sweep.run_files,
            )
    t = task.motion.time
    analyses: list[PostureCoactivation] = []
    sec = scenario.coactivation
    if sec.enabled:
        with phase(report, "co-activation analysis") as step:
            for k, qb in _postures(t, sec.at_s, sec.bergmark_q, step):
                curve = floor_curve(
                    model,
                    task.q[k],
                    np.asarray(sec.floors_percent) / 100.0,
                    bergmark_q=qb,
                    mode=mode,
                )
                least = minimum_stabilising_coactivation(
                    model, task.q[k], bergmark_q=qb, mode=mode, margin=sec.margin_Nm_per_rad
                )
                analyses.append(PostureCoactivation(float(t[k]), k, qb, curve, least))
    delayed: list[PostureDelayCoactivation] = []
    dsec = scenario.delay_coactivation
    if dsec.enabled:
        gains = scenario.reflex.gains(model)
        with phase(report, "delay-margin co-activation analysis") as step:
            for k, qb in _postures(t, dsec.at_s, dsec.bergmark_q, step):
                found = chain_least_coactivation(
                    model,
                    task.q[k],
                    gains,
                    dsec.delay_margin_ms * MS_TO_S,
                    bergmark_q=qb,
                    mode=mode,
                    decay=dsec.decay_per_s,
                )
                delayed.append(PostureDelayCoactivation(float(t[k]), k, qb, found))
    return ChainRun(
        scenario=scenario,
        task=task,
        result=result,
        stiffness=stiffness,
        state_abscissa=state_abscissa,
        coactivation=tuple(analyses),
        stable=stable,
        stable_state_abscissa=stable_abscissa,
        forward=forward,
        delay_coactivation=tuple(delayed),
        sweep=sweep,
        eigenvalue=eigenvalue,
    )


def _postures(time, at_s, bergmark_q, step):
    """(frame nearest to each time, q) for every posture time and Bergmark q, telling
    ``step`` (a phase's progress, or None) after each."""
    total = len(at_s) * len(bergmark_q)
    done = 0
    for at in at_s:
        k = int(np.argmin(np.abs(time - at)))
        for qb in bergmark_q:
            yield k, qb
            done += 1
            if step is not None:
                step(done, total)


# --------------------------------------------------------------------------- writing


def _level_columns(values: np.ndarray, stem: str) -> dict[str, np.ndarray]:
    """(n, 5) per-level values -> ``<level>_<stem>`` columns."""
    return {f"{key}_{stem}": values[:, j] for j, key in enumerate(LEVEL_KEYS)}


def _level_moment_columns(moment: np.ndarray, stem: str) -> dict[str, np.ndarray]:
    """(n, 5, 3) disc-frame moments -> clinical columns ``<level>_<stem>_<direction>_Nm``."""
    cols: dict[str, np.ndarray] = {}
    for j, key in enumerate(LEVEL_KEYS):
        cols.update(_clinical_columns(moment[:, j], f"{key}_{stem}_", "_Nm"))
    return cols


def _kinematics_columns(task: ChainTask) -> dict[str, np.ndarray]:
    t = task.motion.time
    trunk = to_clinical_deg(task.motion.q) + 0.0
    cols = {"time_s": t}
    cols.update({f"trunk_{n}_deg": trunk[:, k] for k, n in enumerate(CLINICAL_ANGLE_NAMES)})
    for j, key in enumerate(LEVEL_KEYS):
        level = to_clinical_deg(task.q[:, 3 * j : 3 * j + 3]) + 0.0
        cols.update({f"{key}_{n}_deg": level[:, k] for k, n in enumerate(CLINICAL_ANGLE_NAMES)})
    return cols


def _write_status(path: Path, run: ChainRun) -> None:
    res, t = run.result, run.task.motion.time
    sol = res.solution
    deficit = np.abs(res.level_deficit).max(axis=2)  # (n, 5)
    header = [
        "time_s",
        "frame",
        "status",
        "iterations",
        "infeasible_levels",
        *(f"{key}_deficit_Nm" for key in LEVEL_KEYS),
        "saturated_upper",
    ]
    _write_csv(
        path,
        header,
        (
            [
                f"{t[k]:.9g}",
                k,
                Status(int(sol.status[k])).name,
                int(sol.iterations[k]),
                ";".join(res.infeasible_levels(k)),
                *(f"{deficit[k, j]:.6g}" for j in range(N_LEVELS)),
                ";".join(res.saturated(k)),
            ]
            for k in range(t.size)
        ),
    )


def _write_coactivation(folder: Path, analyses: tuple[PostureCoactivation, ...]) -> None:
    rows, least = [], []
    for a in analyses:
        for p in a.curve:
            rows.append(
                [
                    f"{a.time:.9g}",
                    f"{a.bergmark_q:g}",
                    f"{100.0 * p.floor:.6g}",
                    int(p.feasible),
                    f"{p.min_eigenvalue:.6g}",
                    p.buckling_level,
                    f"{p.sum_a2:.6g}",
                    *(f"{c:.6g}" for c in p.compression),
                ]
            )
        m = a.minimum
        comp = m.result.loads.compression[0] if m.result is not None else np.full(N_LEVELS, np.nan)
        least.append(
            [
                f"{a.time:.9g}",
                f"{a.bergmark_q:g}",
                f"{m.unassisted_min_eigenvalue:.6g}",
                m.buckling_level,
                f"{100.0 * m.coactivation:.6g}",
                f"{m.min_eigenvalue:.6g}",
                *(f"{c:.6g}" for c in comp),
            ]
        )
    compression = [f"{key}_compression_N" for key in LEVEL_KEYS]
    _write_csv(
        folder / "coactivation_curve.csv",
        [
            "time_s",
            "bergmark_q",
            "floor_percent",
            "feasible",
            "min_eig_Nm_per_rad",
            "weakest_level",
            "sum_a2",
            *compression,
        ],
        rows,
    )
    _write_csv(
        folder / "coactivation_minimum.csv",
        [
            "time_s",
            "bergmark_q",
            "min_eig_without_floor_Nm_per_rad",
            "weakest_level_without_floor",
            "least_stabilising_floor_percent",
            "min_eig_at_floor_Nm_per_rad",
            *compression,
        ],
        least,
    )


def _write_delay_coactivation(path: Path, run: ChainRun) -> None:
    """``coactivation_delay_margin.csv``: the least co-activation for the delay margin."""
    sec = run.scenario.delay_coactivation
    rows = []
    for d in run.delay_coactivation:
        c = d.least
        rows.append(
            [
                f"{d.time:.9g}",
                f"{d.bergmark_q:g}",
                f"{sec.delay_margin_ms:g}",
                f"{sec.decay_per_s:g}",
                c.outcome,
                f"{c.energy_margin:.6g}",
                f"{c.energy_margin_failing:.6g}",
                f"{np.sum(c.activation**2):.6g}",
                f"{np.sum(c.plain_activation**2):.6g}",
                f"{c.abscissa:.6g}",
                f"{c.plain_abscissa:.6g}",
                *(f"{x:.6g}" for x in c.shares),
                *(f"{x:.6g}" for x in c.compression),
                *(f"{x:.6g}" for x in c.plain_compression),
                c.evaluations,
            ]
        )
    _write_csv(
        path,
        [
            "time_s",
            "bergmark_q",
            "delay_margin_ms",
            "decay_per_s",
            "outcome",
            "energy_margin_Nm_per_rad",
            "energy_margin_failing_Nm_per_rad",
            "sum_a2",
            "plain_sum_a2",
            "worst_max_real_per_s",
            "plain_worst_max_real_per_s",
            *(f"{key}_mode_share" for key in LEVEL_KEYS),
            *(f"{key}_compression_N" for key in LEVEL_KEYS),
            *(f"{key}_plain_compression_N" for key in LEVEL_KEYS),
            "evaluations",
        ],
        rows,
    )


def _write_stable(folder: Path, run: ChainRun) -> None:
    """``stable/``: the certified stability-constrained recruitment, frame by frame."""
    st, t, names = run.stable, run.task.motion.time, run.model.names
    assert st is not None
    folder.mkdir()
    _muscle_table(folder / "activation.csv", t, names, st.activation, fmt=_EXACT)
    _muscle_table(folder / "coactivation.csv", t, names, st.coactivation, fmt=_EXACT)
    _frame_table(
        folder / "joint_load.csv",
        {
            "time_s": t,
            **_level_columns(st.loads.compression, "compression_N"),
            **_level_columns(st.loads.shear_anterior, "shear_anterior_N"),
            **_level_columns(st.loads.shear_right, "shear_lateral_right_N"),
        },
    )
    plain = np.sum(np.clip(st.plain.a, 0.0, 1.0) ** 2, axis=1)
    abscissa = run.stable_state_abscissa
    damping = st.damping_min_eigenvalue
    assert abscissa is not None and damping is not None
    _write_csv(
        folder / "status.csv",
        [
            "time_s",
            "frame",
            "status",
            "sum_a2",
            "plain_sum_a2",
            "min_eig_Nm_per_rad",
            "plain_min_eig_Nm_per_rad",
            "dual_bound",
            "duality_gap",
            "certified_infeasible",
            "best_margin_Nm_per_rad",
            "damping_min_eig_Nms_per_rad",
            "max_real_eig_per_s",
        ],
        (
            [
                f"{t[k]:.9g}",
                k,
                Status(int(st.status[k])).name,
                f"{st.objective[k]:.9g}",
                f"{plain[k]:.9g}",
                f"{st.min_eigenvalue[k]:.6g}",
                f"{st.plain_min_eigenvalue[k]:.6g}",
                f"{st.dual_bound[k]:.9g}",
                f"{st.duality_gap[k]:.3g}",
                int(st.certified_infeasible[k]),
                f"{st.best_margin[k]:.6g}",
                f"{damping[k]:.6g}",
                f"{abscissa[k]:.6g}",
            ]
            for k in range(t.size)
        ),
    )


def _write_eigenvalue(folder: Path, run: ChainRun) -> None:
    """``stable_eigenvalue/``: the recruitment under the paper's eigenvalue criterion."""
    ev, t, names = run.eigenvalue, run.task.motion.time, run.model.names
    assert ev is not None
    folder.mkdir()
    plain_a = np.clip(ev.certified.plain.a, 0.0, 1.0)
    _muscle_table(folder / "activation.csv", t, names, ev.activation, fmt=_EXACT)
    _muscle_table(folder / "coactivation.csv", t, names, ev.activation - plain_a, fmt=_EXACT)
    _frame_table(
        folder / "joint_load.csv",
        {
            "time_s": t,
            **_level_columns(ev.loads.compression, "compression_N"),
            **_level_columns(ev.loads.shear_anterior, "shear_anterior_N"),
            **_level_columns(ev.loads.shear_right, "shear_lateral_right_N"),
        },
    )
    iterations = np.zeros(t.size, dtype=np.int64)
    iterations[ev.slsqp_frames] = ev.slsqp_iterations
    plain = np.sum(plain_a**2, axis=1)
    _write_csv(
        folder / "status.csv",
        [
            "time_s",
            "frame",
            "status",
            "source",
            "sum_a2",
            "plain_sum_a2",
            "energy_lmi_sum_a2",
            "max_real_eig_per_s",
            "plain_max_real_eig_per_s",
            "energy_lmi_max_real_eig_per_s",
            "slsqp_iterations",
        ],
        (
            [
                f"{t[k]:.9g}",
                k,
                Status(int(ev.status[k])).name,
                ev.source[k],
                f"{ev.objective[k]:.9g}",
                f"{plain[k]:.9g}",
                f"{ev.certified.objective[k]:.9g}",
                f"{ev.abscissa[k]:.6g}",
                f"{ev.plain_abscissa[k]:.6g}",
                f"{ev.lmi_abscissa[k]:.6g}",
                int(iterations[k]),
            ]
            for k in range(t.size)
        ),
    )


def _eigenvalue_summary(run: ChainRun) -> dict:
    ev = run.eigenvalue
    assert ev is not None
    plain = np.sum(np.clip(ev.certified.plain.a, 0.0, 1.0) ** 2, axis=1)
    return {
        "decay_per_s": run.scenario.stability.decay_per_s,
        "threshold_per_s": ev.threshold,
        "energy_lmi_margin_Nm_per_rad": ev.lmi_margin,
        "frames_per_status": Status.counts(ev.status),
        "frames_per_source": {k: int(np.count_nonzero(ev.source == k)) for k in SOURCES},
        "largest_added_sum_a2": float(np.max(ev.objective - plain, initial=0.0)),
        "max_real_eig_per_s": _abscissa_summary(ev.abscissa, run.task.motion.time),
        "peak_compression_N": {
            LEVELS[j]: float(ev.loads.compression[:, j].max()) for j in range(N_LEVELS)
        },
    }


def _level_angle_columns(*named: tuple[str, np.ndarray]) -> dict[str, np.ndarray]:
    """(n, 15) level angles (or rates) as clinical columns in degrees, level by level, for
    each ``(template, values)`` in turn within a level (``template`` with ``{level}`` and
    ``{angle}``)."""
    cols: dict[str, np.ndarray] = {}
    for j, key in enumerate(LEVEL_KEYS):
        for template, x in named:
            clinical = to_clinical_deg(x[:, 3 * j : 3 * j + 3]) + 0.0
            cols.update(
                {
                    template.format(level=key, angle=n): clinical[:, k]
                    for k, n in enumerate(CLINICAL_ANGLE_NAMES)
                }
            )
    return cols


def _write_forward(folder: Path, run: ChainRun) -> None:
    """``forward/``: the forward run of the chain, sample by sample."""
    sim, names = run.forward, run.model.names
    assert sim is not None
    folder.mkdir()
    t = sim.time
    cols = {
        "time_s": t,
        **_level_angle_columns(
            ("{level}_{angle}_deg", sim.q), ("{level}_error_{angle}_deg", sim.position_error)
        ),
    }
    _frame_table(folder / "kinematics.csv", cols, _EXACT, in_degrees=True)
    _muscle_table(folder / "activation.csv", t, names, sim.activation, fmt=_EXACT)
    _muscle_table(folder / "feedback_activation.csv", t, names, sim.feedback_activation)
    _muscle_table(folder / "force_total_N.csv", t, names, sim.force)
    _frame_table(
        folder / "joint_load.csv",
        {
            "time_s": t,
            **_level_columns(sim.loads.compression, "compression_N"),
            **_level_columns(sim.loads.shear_anterior, "shear_anterior_N"),
            **_level_columns(sim.loads.shear_right, "shear_lateral_right_N"),
        },
    )
    m = sim.perturbation_moment_S
    _frame_table(
        folder / "perturbation.csv",
        {"time_s": t, **_clinical_columns(m, "perturbation_", "_Nm")},
    )


def _write_sweep(folder: Path, sweep: ChainSweepResult) -> None:
    """``sweep/``: one row per run, and with the time courses (``run_files``) every run's
    errors and group feedback in ``errors/<run>.csv``."""
    folder.mkdir()
    write_table(folder / "sweep.csv", sweep_columns(sweep))
    if sweep.time is None or sweep.position_error is None or sweep.velocity_error is None:
        return
    assert sweep.group_feedback is not None
    (folder / "errors").mkdir()
    for i, label in enumerate(sweep_labels(sweep)):
        cols = {
            "time_s": sweep.time,
            **_level_angle_columns(
                ("{level}_position_error_{angle}_deg", sweep.position_error[i]),
                ("{level}_velocity_error_{angle}_deg_per_s", sweep.velocity_error[i]),
            ),
        }
        cols.update({f"feedback_activation_{g}": v[i] for g, v in sweep.group_feedback.items()})
        _frame_table(folder / "errors" / f"{label}.csv", cols)


def sweep_columns(sweep: ChainSweepResult) -> dict[str, np.ndarray]:
    """``sweep/sweep.csv``: one row per run -- its parameters with units in the names, every
    level's error measures in degrees, peak compression per level, peak feedback activation
    per group, finite."""
    p = sweep.parameters
    cols: dict[str, np.ndarray] = {
        "run": np.arange(len(sweep), dtype=float),
        "gain": p["gain"],
        "delay_ms": p["delay"] / MS_TO_S,
        "perturbation_magnitude_Nm": p["perturbation_magnitude"],
        "perturbation_onset_s": p["perturbation_onset"],
        "perturbation_duration_s": p["perturbation_duration"],
    }
    cols.update(sweep.level_columns())
    cols.update(
        {f"peak_feedback_activation_{g}": v for g, v in sweep.group_peak_feedback().items()}
    )
    cols["finite"] = sweep.finite.astype(float)
    return cols


def _sweep_summary(run: ChainRun) -> dict:
    sw = run.sweep
    assert sw is not None
    peak = sw.level_measures.in_degrees()["peak_position_error_deg"]
    worst = np.nanargmax(np.where(np.isfinite(peak), peak, -np.inf), axis=0)
    return {
        "runs": len(sw),
        "finite_runs": int(np.count_nonzero(sw.finite)),
        "largest_peak_position_error_deg": {
            LEVELS[j]: {
                "value": float(peak[worst[j], j]),
                **{k: float(v[worst[j]]) for k, v in sw.parameters.items()},
            }
            for j in range(N_LEVELS)
        },
        "largest_peak_compression_N": {
            LEVELS[j]: float(np.max(sw.peak_compression[:, j])) for j in range(N_LEVELS)
        },
    }


def _forward_summary(run: ChainRun) -> dict:
    sim = run.forward
    assert sim is not None
    measures = sim.level_measures().in_degrees()
    out = {
        "finite": run.finite,
        "step_s": sim.step,
        "reflex": sim.reflex is not None and bool(np.any(sim.reflex.gain > 0)),
        "perturbation": sim.perturbation is not None,
        "levels": {
            LEVELS[j]: {k: float(v[j]) for k, v in measures.items()} for j in range(N_LEVELS)
        },
        "peak_feedback_activation": float(np.max(sim.feedback_activation, initial=0.0)),
        "peak_compression_N": {
            LEVELS[j]: float(np.max(sim.loads.compression[:, j])) for j in range(N_LEVELS)
        },
    }
    if sim.mode_matrix.shape[1] == 3:
        out["trunk"] = sim.mode_measures().in_degrees()
    return out


def _abscissa_summary(max_real: np.ndarray, t: np.ndarray) -> dict:
    """The largest real part of the state matrix's eigenvalues over the frames, when, and on
    how many frames it is >= 0 (the paper's criterion, eq. 9, not met)."""
    k = int(np.argmax(max_real))
    return {
        "max": float(max_real[k]),
        "at_s": float(t[k]),
        "frames_not_stable": int(np.count_nonzero(max_real >= 0.0)),
    }


def _stable_summary(run: ChainRun) -> dict:
    st = run.stable
    assert st is not None and run.stable_state_abscissa is not None
    damping = st.damping_min_eigenvalue
    assert damping is not None
    plain = np.sum(np.clip(st.plain.a, 0.0, 1.0) ** 2, axis=1)
    added = st.objective - plain
    active = added > 1e-9
    return {
        "margin_Nm_per_rad": st.margin,
        "damping_margin_Nms_per_rad": st.damping_margin,
        "frames_per_status": Status.counts(st.status),
        "frames_constraint_active": int(np.count_nonzero(active)),
        "largest_added_sum_a2": float(np.nanmax(added, initial=0.0)),
        "largest_duality_gap": float(np.nanmax(st.duality_gap, initial=0.0)),
        "smallest_certified_eigenvalue_Nm_per_rad": float(np.nanmin(st.min_eigenvalue)),
        "smallest_damping_eigenvalue_Nms_per_rad": float(np.min(damping)),
        "max_real_eig_per_s": _abscissa_summary(run.stable_state_abscissa, run.task.motion.time),
        "peak_compression_N": {
            LEVELS[j]: float(st.loads.compression[:, j].max()) for j in range(N_LEVELS)
        },
    }


def _summary(run: ChainRun) -> dict:
    res, t = run.result, run.task.motion.time
    comp = res.loads.compression
    dyn = res.problems.dynamics
    # Net moment: what the muscles and the passive joint together supply (module docs of
    # mechanics.chain_dynamics: required_muscle = inertial - gravity - passive - external).
    size = np.linalg.norm(dyn.required_muscle + dyn.passive, axis=2)
    muscle = np.linalg.norm(dyn.required_muscle, axis=2)
    k_peak = np.argmax(comp, axis=0)
    m_peak = np.argmax(size, axis=0)
    lam = run.stiffness.min_eigenvalue
    out = {
        "levels": {
            LEVELS[j]: {
                "peak_compression_N": float(comp[k_peak[j], j]),
                "peak_compression_time_s": float(t[k_peak[j]]),
                "peak_net_moment_Nm": float(size[m_peak[j], j]),
                "peak_net_moment_time_s": float(t[m_peak[j]]),
                "peak_muscle_moment_Nm": float(muscle[:, j].max()),
                "peak_abs_shear_anterior_N": float(np.abs(res.loads.shear_anterior[:, j]).max()),
                "peak_abs_shear_right_N": float(np.abs(res.loads.shear_right[:, j]).max()),
                "peak_abs_rhythm_residual_Nm": float(
                    np.abs(res.level_residual[:, j]).max() if res.problems.mode == "rhythm" else 0.0
                ),
            }
            for j in range(N_LEVELS)
        },
        "frames_per_status": Status.counts(res.status),
        "peak_sum_a2": float(np.max(np.sum(res.activation**2, axis=1))),
        "min_eigenvalue_Nm_per_rad": {
            "min": float(lam.min()),
            "at_s": float(t[int(np.argmin(lam))]),
            "weakest_level": run.stiffness.buckling_level(int(np.argmin(lam))),
            "frames_unstable": int(np.count_nonzero(lam < 0.0)),
        },
        "max_real_eig_per_s": _abscissa_summary(run.state_abscissa, t),
    }
    if run.stable is not None:
        out["stable"] = _stable_summary(run)
    if run.eigenvalue is not None:
        out["stable_eigenvalue"] = _eigenvalue_summary(run)
    if run.forward is not None:
        out["forward"] = _forward_summary(run)
    if run.coactivation:
        out["coactivation"] = [
            {
                "time_s": a.time,
                "bergmark_q": a.bergmark_q,
                "min_eig_without_floor_Nm_per_rad": a.minimum.unassisted_min_eigenvalue,
                "weakest_level_without_floor": a.minimum.buckling_level,
                "least_stabilising_floor_percent": 100.0 * a.minimum.coactivation,
            }
            for a in run.coactivation
        ]
    if run.sweep is not None:
        out["sweep"] = _sweep_summary(run)
    if run.delay_coactivation:
        sec = run.scenario.delay_coactivation
        out["delay_coactivation"] = [
            {
                "time_s": d.time,
                "bergmark_q": d.bergmark_q,
                "delay_margin_ms": sec.delay_margin_ms,
                "decay_per_s": sec.decay_per_s,
                "outcome": d.least.outcome,
                "energy_margin_Nm_per_rad": d.least.energy_margin,
                "sum_a2": float(np.sum(d.least.activation**2)),
                "plain_sum_a2": float(np.sum(d.least.plain_activation**2)),
                "worst_max_real_per_s": d.least.abscissa,
                "plain_worst_max_real_per_s": d.least.plain_abscissa,
                "L5-S1_compression_N": float(d.least.compression[0]),
            }
            for d in run.delay_coactivation
        ]
    return out


def summary_lines(run: ChainRun) -> list[str]:
    """A few lines for the terminal: per-level peaks, stability, co-activation."""
    s = _summary(run)
    lines = [
        f"{run.model.n_muscles} fascicles, mode {run.result.problems.mode}, "
        f"{run.task.motion.n_frames} frames, peak sum a^2 {s['peak_sum_a2']:.3g}"
    ]
    for level, v in s["levels"].items():
        lines.append(
            f"  {level}: peak compression {v['peak_compression_N']:.0f} N at "
            f"{v['peak_compression_time_s']:.2f} s, peak net moment "
            f"{v['peak_net_moment_Nm']:.1f} N·m"
        )
    e = s["min_eigenvalue_Nm_per_rad"]
    lines.append(
        f"  smallest Hessian eigenvalue {e['min']:.1f} N·m/rad at {e['at_s']:.2f} s "
        f"(weakest level {e['weakest_level']}; {e['frames_unstable']} frames < 0)"
    )
    r = s["max_real_eig_per_s"]
    lines.append(
        f"  state matrix along the motion: largest real part of its eigenvalues {r['max']:.3g} "
        f"1/s at "
        f"{r['at_s']:.2f} s ({r['frames_not_stable']} frames >= 0)"
    )
    if "stable" in s:
        st = s["stable"]
        counts = ", ".join(f"{v} {k}" for k, v in st["frames_per_status"].items() if v)
        damped = st["damping_margin_Nms_per_rad"]
        margins = f"margin {st['margin_Nm_per_rad']:g} N·m/rad" + (
            "" if damped is None else f", damping >= {damped:g} N·m·s/rad"
        )
        lines.append(
            f"  stability-constrained ({margins}): {counts}; "
            f"constraint active on {st['frames_constraint_active']} frames, adding at most "
            f"{st['largest_added_sum_a2']:.3g} to sum a^2; L5-S1 peak compression "
            f"{st['peak_compression_N']['L5-S1']:.0f} N; state matrix: largest real part "
            f"{st['max_real_eig_per_s']['max']:.3g} 1/s"
        )
    if "stable_eigenvalue" in s:
        ev = s["stable_eigenvalue"]
        counts = ", ".join(f"{v} {k}" for k, v in ev["frames_per_status"].items() if v)
        sources = ", ".join(f"{v} {k}" for k, v in ev["frames_per_source"].items() if v)
        lines.append(
            f"  eigenvalue criterion (max Re eig A <= -{ev['threshold_per_s']:g} 1/s): "
            f"{counts} (from {sources}); adding at most {ev['largest_added_sum_a2']:.3g} to "
            f"sum a^2; largest real part {ev['max_real_eig_per_s']['max']:.3g} 1/s; L5-S1 "
            f"peak compression {ev['peak_compression_N']['L5-S1']:.0f} N"
        )
    if "forward" in s:
        f = s["forward"]
        ends = ", ".join(
            f"{level} {v['end_position_error_deg']:.2f}" for level, v in f["levels"].items()
        )
        peaks = ", ".join(
            f"{level} {v['peak_position_error_deg']:.2f}" for level, v in f["levels"].items()
        )
        lines.append(f"  forward run: end position error [deg] {ends}")
        lines.append(
            f"  forward run: peak position error [deg] {peaks}; peak feedback activation "
            f"{f['peak_feedback_activation']:.3f}"
        )
    for c in s.get("coactivation", []):
        lines.append(
            f"  at {c['time_s']:.2f} s, Bergmark q {c['bergmark_q']:g}: "
            f"{c['min_eig_without_floor_Nm_per_rad']:.1f} N·m/rad without a floor "
            f"({c['weakest_level_without_floor']}), least stabilising floor "
            f"{c['least_stabilising_floor_percent']:.2f} %"
        )
    if "sweep" in s:
        sw = s["sweep"]
        worst = ", ".join(
            f"{level} {v['value']:.2f}"
            for level, v in sw["largest_peak_position_error_deg"].items()
        )
        lines.append(
            f"  sweep of {sw['runs']} forward runs ({sw['finite_runs']} finite): largest peak "
            f"position error [deg] {worst}"
        )
    for d in s.get("delay_coactivation", []):
        lines.append(
            f"  at {d['time_s']:.2f} s, Bergmark q {d['bergmark_q']:g}, reflex delays up to "
            f"{d['delay_margin_ms']:g} ms: {d['outcome']}, sum a^2 {d['sum_a2']:.3g} "
            f"(plain {d['plain_sum_a2']:.3g}), worst rightmost root "
            f"{d['worst_max_real_per_s']:.3g} 1/s (plain {d['plain_worst_max_real_per_s']:.3g})"
        )
    return lines


def write_chain_run(
    run: ChainRun,
    out_dir: str | os.PathLike,
    *,
    overwrite: bool = False,
    figures: FigureWriter | None = None,
    started_utc: _dt.datetime | None = None,
    report: Reporter | None = None,
) -> Path:
    """Write a chain run's result folder atomically (files: ``docs/multilevel.md``).

    ``figures`` is a callable ``(run, folder)`` writing PNGs, or None."""
    started_utc = started_utc or _dt.datetime.now(_dt.UTC)
    res, task = run.result, run.task
    t, names = task.motion.time, run.model.names
    dyn = res.problems.dynamics
    with atomic_directory(out_dir, overwrite=overwrite) as tmp, phase(report, "writing"):
        (tmp / "scenario.toml").write_text(scenario_to_toml(run.scenario), encoding="utf-8")
        _frame_table(tmp / "kinematics.csv", _kinematics_columns(task), _EXACT, in_degrees=True)
        _frame_table(
            tmp / "net_moment.csv",
            {
                "time_s": t,
                **_level_moment_columns(dyn.required_muscle, "muscle"),
                **_level_moment_columns(dyn.passive, "passive"),
                **_level_moment_columns(dyn.gravity, "gravity"),
                **_level_moment_columns(dyn.inertial, "inertial"),
            },
        )
        _frame_table(
            tmp / "level_residual.csv",
            {"time_s": t, **_level_moment_columns(res.level_residual, "residual")},
        )
        _frame_table(
            tmp / "joint_load.csv",
            {
                "time_s": t,
                **_level_columns(res.loads.compression, "compression_N"),
                **_level_columns(res.loads.shear_anterior, "shear_anterior_N"),
                **_level_columns(res.loads.shear_right, "shear_lateral_right_N"),
            },
        )
        _muscle_table(tmp / "activation.csv", t, names, res.activation, fmt=_EXACT)
        _muscle_table(tmp / "force_total_N.csv", t, names, res.force)
        _write_status(tmp / "status.csv", run)
        st = run.stiffness
        _frame_table(
            tmp / "stability.csv",
            {
                "time_s": t,
                "min_eig_Nm_per_rad": st.min_eigenvalue,
                **_level_columns(st.level_share, "mode_share"),
                "max_real_eig_per_s": run.state_abscissa,
            },
        )
        if run.coactivation:
            _write_coactivation(tmp, run.coactivation)
        if run.delay_coactivation:
            _write_delay_coactivation(tmp / "coactivation_delay_margin.csv", run)
        if run.stable is not None:
            _write_stable(tmp / "stable", run)
        if run.eigenvalue is not None:
            _write_eigenvalue(tmp / "stable_eigenvalue", run)
        if run.forward is not None:
            _write_forward(tmp / "forward", run)
        if run.sweep is not None:
            _write_sweep(tmp / "sweep", run.sweep)
        if figures is not None:
            with phase(report, "figures"):
                figures(run, tmp / "figures")
        meta = {
            "spinestab_version": __version__,
            "numpy_version": np.__version__,
            "scipy_version": metadata.version("scipy"),
            "python_version": platform.python_version(),
            "started_utc": started_utc.astimezone(_dt.UTC).isoformat(timespec="seconds"),
            "wall_time_s": (_dt.datetime.now(_dt.UTC) - started_utc).total_seconds(),
            "scenario": run.scenario.name,
            "kind": "chain",
            "chain": {
                "source": "bundled" if run.scenario.chain.skeleton_file is None else "files",
                "mode": res.problems.mode,
                "n_fascicles": run.model.n_muscles,
                "fascicles_left_out": list(task.source.dropped),
                "total_mass_kg": run.model.total_mass,
                "bergmark_q": run.scenario.chain.bergmark_q,
                "passive": run.scenario.chain.passive,
            },
            "n_frames": int(task.motion.n_frames),
            "feasible": run.feasible,
            "solver": {
                "name": "spinestab.optimize.qp.solve_box_qp",
                "iterations_max": int(res.solution.iterations.max()),
                "iterations_mean": float(res.solution.iterations.mean()),
            },
            "summary": _summary(run),
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return Path(out_dir)


def infeasible_report(run: ChainRun) -> str:
    """One line per frame the fascicles cannot balance: its levels and saturated fascicles."""
    res, t = run.result, run.task.motion.time
    bad = np.flatnonzero(res.status != Status.OPTIMAL)
    lines = [f"{bad.size} of {t.size} frames not optimal"]
    if run.eigenvalue is not None:
        ev = run.eigenvalue
        missed = np.flatnonzero(~ev.meets_criterion)
        lines.append(
            f"{missed.size} of {t.size} frames not meeting the eigenvalue criterion "
            "(stable_eigenvalue/status.csv)"
        )
        lines += ["  " + line for line in ev.report(missed[:20])]
    elif run.stable is not None:
        unstable = np.flatnonzero(run.stable.status != Status.OPTIMAL)
        lines.append(f"{unstable.size} of {t.size} frames not certified stable (stable/status.csv)")
        lines += ["  " + line for line in run.stable.report(unstable[:20])]
    for k in bad[:20]:
        lines.append(
            f"  t = {t[k]:.3f} s: {Status(int(res.status[k])).name}; levels "
            f"{', '.join(res.infeasible_levels(k)) or '-'}; saturated "
            f"{', '.join(res.saturated(k)) or '-'}"
        )
    if bad.size > 20:
        lines.append(f"  ... {bad.size - 20} more in status.csv")
    return "\n".join(lines)


#: Upper bound of the bytes per value of the written tables (a CSV and a .sto of each, at
#: most 24 bytes per 17-digit value in each; multilevel-case1's activation tables average
#: 7.3 bytes, most values being 0), and a fixed part for the figures. [bytes]
_BYTES_PER_VALUE = 48
_BYTES_FIXED = 3_000_000


def estimate_bytes(task: ChainTask, *, run_files: bool = False) -> int:
    """Upper estimate of a chain run's folder size, for the free-space check; ``run_files``:
    the sweep writes every run's time courses (``sweep/errors/``: time, 30 error columns
    and one per group at every sample)."""
    n, m = task.motion.n_frames, task.model.n_muscles
    runs = 0 if task.forward is None or task.forward.sweep is None else len(task.forward.sweep)
    per_run = 80 + (n * (31 + len(set(task.model.groups))) if run_files else 0)
    return int(_BYTES_FIXED + _BYTES_PER_VALUE * (n * (2 * m + 120) + per_run * runs))
