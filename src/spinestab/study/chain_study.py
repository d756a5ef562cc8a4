"""Parameter studies of the lumbar chain, at scale: ``spinestab study`` on a chain
scenario.

The chain's counterpart of the single-joint study (:mod:`spinestab.study.engine`, which
runs both): the scenario's ``[sweep]`` grid (or zipped lists) or a Monte-Carlo design of
``[study.parameters]`` (:func:`chain_parameters`), cut into batches that run in this
process or as tasks on a Dask cluster, into the same ``study.zarr`` store and summaries.

Parameters: those of the forward run (:data:`FORWARD_PARAMETERS`: the gain multiplying the
``[reflex]`` pattern, one delay for every fascicle, the pulse's magnitude, onset and
duration; the names, units and checks of the single-joint study), and those of the chain
(:func:`chain_for_run`): ``fmax_scale`` and ``fmax_scale_<GROUP>`` (the maximal isometric
force of every fascicle, or of one group's; both may be given, they multiply) and
``passive_stiffness_scale`` (the linear rotational stiffness of every level's disc and
ligaments). Without chain parameters the feed-forward is the chain's static optimisation
along the motion in the scenario's kinematic mode, solved once by the client, and a batch
is :func:`~spinestab.forward.chain_sweep.chain_sweep` of its rows (in ``threads`` threads
of the worker: the compiled chain kernel releases the interpreter lock). With them each run
solves its own static optimisation of its own chain first (runs in ``threads`` threads);
a run whose optimisation leaves frames unsolved is not integrated: NaN measures,
``finite`` and ``feedforward_ok`` false.

Measures per run (:func:`chain_measures`): every level's six error measures (the
single-joint names prefixed by the level, ``L5_S1_end_position_error_deg`` ...; a level's
angle error is the norm of its three angles' errors), every level's peak compression
``<level>_peak_compression_N`` (disc frames) and ``max_level_peak_position_error_deg``,
the largest peak position error of any level, which the maps and the grid figure draw;
``peak_feedback`` per group and ``finite``, as for the single joint. Each run is
integrated on its own, so the store holds the same numbers whatever the workers, threads
or batch order.

Not in a chain study: the fascicles' lengths, the segments' masses, the nonlinear disc
curves' scale, per-group gains and delays, the pulse direction, and kept trajectories
(``[study] trajectories``); the time courses of a chain sweep are written by
``spinestab run`` with ``[sweep] run_files = true``.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from spinestab.conventions import MS_TO_S
from spinestab.errors import InputError
from spinestab.forward.chain_simulate import (
    compile_chain_forward,
    compile_chain_forward_in_background,
    planned_moment_S,
)
from spinestab.forward.chain_sweep import ChainSweepResult, chain_sweep, level_column_names
from spinestab.forward.engine import IntegratorOptions, resolve_engine
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.reflex import ReflexGains
from spinestab.forward.sweep import SweepSpec
from spinestab.mechanics.chain import LEVEL_KEYS, ChainModel
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.progress import Reporter, phase
from spinestab.scenario.chain import ChainScenario, build_chain_task
from spinestab.study.design import sample_design

__all__ = [
    "FORWARD_PARAMETERS",
    "ChainStudyContext",
    "chain_for_run",
    "chain_measures",
    "chain_parameters",
    "prepare_chain_context",
]

#: Parameters of the forward run a chain study may sample (file units).
FORWARD_PARAMETERS = (
    "gain",
    "delay_ms",
    "perturbation_magnitude_Nm",
    "perturbation_onset_s",
    "perturbation_duration_s",
)
#: Study parameter -> the chain sweep's SI column and the factor from file units to SI.
_SWEEP_COLUMNS = {
    "gain": ("gain", 1.0),
    "delay_ms": ("delay", MS_TO_S),
    "perturbation_magnitude_Nm": ("perturbation_magnitude", 1.0),
    "perturbation_onset_s": ("perturbation_onset", 1.0),
    "perturbation_duration_s": ("perturbation_duration", 1.0),
}
#: The measure the maps and the grid figure of a chain study draw.
HEADLINE = "max_level_peak_position_error_deg"


def chain_parameters(model: ChainModel) -> tuple[str, ...]:
    """Every parameter a Monte-Carlo design of a chain study of ``model`` may sample."""
    groups = tuple(dict.fromkeys(model.groups))
    return (
        *FORWARD_PARAMETERS,
        "fmax_scale",
        *(f"fmax_scale_{g}" for g in groups),
        "passive_stiffness_scale",
    )


def is_chain_parameter(name: str) -> bool:
    """Whether ``name`` changes the chain, hence each run's static optimisation."""
    return name.startswith("fmax_scale") or name == "passive_stiffness_scale"


def chain_for_run(model: ChainModel, col: dict[str, float]) -> ChainModel:
    """The chain of one run's values: ``fmax_scale`` times every fascicle's maximal
    isometric force, ``fmax_scale_<GROUP>`` times its group's (the two multiply),
    ``passive_stiffness_scale`` times every level's linear passive stiffness; the rest of
    the chain unchanged."""
    f_max = model.f_max * col.get("fmax_scale", 1.0)
    groups = np.asarray(model.groups)
    for name, value in col.items():
        if name.startswith("fmax_scale_"):
            f_max = np.where(groups == name[len("fmax_scale_") :], f_max * value, f_max)
    stiffness = model.passive_stiffness * col.get("passive_stiffness_scale", 1.0)
    return replace(model, f_max=f_max, passive_stiffness=stiffness)


def chain_measures() -> tuple[str, ...]:
    """Every per-run measure of a chain study (module docstring), in store order: the
    columns of a chain sweep's table (:func:`~spinestab.forward.chain_sweep.level_column_names`)
    and the headline."""
    return (*level_column_names(), HEADLINE)


def _figure_measures() -> tuple[str, ...]:
    """What the study's figures show: every level's peak position error and peak
    compression, and the headline (the tables hold every measure)."""
    return (
        *(f"{key}_peak_position_error_deg" for key in LEVEL_KEYS),
        *(f"{key}_peak_compression_N" for key in LEVEL_KEYS),
        HEADLINE,
    )


@dataclass(frozen=True)
class ChainStudyContext:
    """What every batch of a chain study shares (pickled once per worker).

    Attributes
    ----------
    model : the chain.
    activation : (n, m)  the feed-forward of every run: the chain's static optimisation
        along the motion (its activations only: the result's per-frame equations, 40 of
        its 48 MB for the paper's movement, are not sent to the workers). [-]
    mode : its kinematic mode.
    external_moment_S : (n, 3)  the pure moment on the torso it planned for, S. [N·m]
    time, q, qd : the samples [s] and the level angles [rad] and rates [rad/s] (n, 15).
    options : the integrator's options.
    pattern : per-fascicle gains relative to the global gain, the activation per rate, the
        scenario's delays and spindle law (a run's ``gain`` multiplies the pattern).
    defaults : the values of the unsampled parameters, SI, by chain sweep column
        (``gain``, ``delay``, ``perturbation_magnitude``, ``perturbation_onset``,
        ``perturbation_duration``; gain and magnitude 0 when ``[reflex]`` or
        ``[perturbation]`` is disabled).
    template : the pulse (shape, direction, frame) whose timing and size the runs set.
    groups : the fascicle groups, in first-appearance order.
    engine : ``"numba"`` or ``"numpy"``.
    qdd : (n, 15)  the level accelerations, for the runs that solve their own static
        optimisation. [rad/s^2]
    solves_feedforward : whether the design has chain parameters (:func:`chain_for_run`):
        each run then solves its own static optimisation, and the store has
        ``feedforward_ok``.
    desired_length : (n, m)  the fascicles' path lengths at ``q`` that the static
        optimisation holds (the spindles' reference: the runs then need not compute them,
        and give the bits of the scenario's own runs, which read them from the result), or
        None. [m]
    """

    model: ChainModel
    activation: np.ndarray
    mode: str
    external_moment_S: np.ndarray
    time: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    options: IntegratorOptions
    pattern: ReflexGains
    defaults: dict
    template: Perturbation
    groups: tuple[str, ...]
    engine: str
    qdd: np.ndarray
    solves_feedforward: bool = False
    desired_length: np.ndarray | None = None

    # The interface spinestab.study.engine uses (as spinestab.study.batches.StudyContext).
    measures: ClassVar[tuple[str, ...]] = chain_measures()
    headline_measure: ClassVar[str] = HEADLINE
    figure_measures: ClassVar[tuple[str, ...]] = _figure_measures()

    def trajectory_time(self) -> None:
        """No trajectories are kept by a chain study."""
        return None

    def compile_kernels(self, threads: int) -> None:
        """Compile the chain's forward kernel or load it from numba's cache (waiting for the
        compile child of :func:`prepare_chain_context` first); the static optimisation's
        kernels the feed-forward has compiled already."""
        if self.engine == "numba":
            compile_chain_forward(self.model)

    def spec(self, names: tuple[str, ...], values: np.ndarray) -> SweepSpec:
        """The chain sweep of design rows ``values`` (b, len(names)), file units."""
        b = values.shape[0]
        cols = {k: np.full(b, v, dtype=float) for k, v in self.defaults.items()}
        for i, name in enumerate(names):
            if name in _SWEEP_COLUMNS:
                column, factor = _SWEEP_COLUMNS[name]
                cols[column] = values[:, i] * factor
        return SweepSpec(
            **{k: list(v) for k, v in cols.items()},
            perturbation=self.template,
            reflex=self.pattern,
            grid=False,
        )

    def run(self, names: tuple[str, ...], values: np.ndarray, threads: int) -> dict:
        """Integrate the runs of one batch and return their measures (as
        :func:`spinestab.study.batches.run_batch`: the measures (b,), ``peak_feedback``
        (b, G), ``finite`` (b,), with chain parameters ``feedforward_ok`` (b,), and the
        timings ``kernel_s`` and ``batch_s``). [s]"""
        t0 = time.perf_counter()
        names = tuple(names)
        if self.solves_feedforward:
            out = self._own_chain_runs(names, values, max(1, int(threads)))
        else:
            result = chain_sweep(
                self.model,
                self.activation,
                self.time,
                self.q,
                self.qd,
                self.spec(names, values),
                mode=self.mode,
                external_moment_S=self.external_moment_S,
                options=self.options,
                engine=self.engine,
                threads=max(1, int(threads)),
                desired_length=self.desired_length,
            )
            out = _measures(result, self.groups)
        wall = time.perf_counter() - t0
        # The sweep is the kernel's runs and their row reductions: one figure for both.
        out["kernel_s"] = np.array(wall)
        out["batch_s"] = np.array(wall)
        return out

    def _own_chain_runs(self, names: tuple[str, ...], values: np.ndarray, threads: int) -> dict:
        """Runs with chain parameters: each its own chain, static optimisation and forward
        run, ``threads`` runs at a time (each computed on its own: the rows do not depend on
        the threads); NaN measures and ``feedforward_ok`` false for a run whose static
        optimisation leaves frames unsolved."""

        def one(i: int) -> dict[str, np.ndarray] | None:
            model = chain_for_run(self.model, {n: float(v) for n, v in zip(names, values[i])})
            ff = chain_static_optimization(model, self.q, self.qd, self.qdd, mode=self.mode)
            if not ff.feasible:
                return None
            result = chain_sweep(
                model,
                ff,
                self.time,
                self.q,
                self.qd,
                self.spec(names, values[i : i + 1]),
                options=self.options,
                engine=self.engine,
            )
            return _measures(result, self.groups)

        b = values.shape[0]
        pool = ThreadPoolExecutor(max_workers=min(threads, b))
        try:
            parts = list(pool.map(one, range(b)))
        finally:
            # An interruption drops the runs not yet started (as chain_sweep does).
            pool.shutdown(wait=True, cancel_futures=True)
        nan = {
            **{m: np.full(1, np.nan) for m in self.measures},
            "peak_feedback": np.full((1, len(self.groups)), np.nan),
            "finite": np.zeros(1, dtype=bool),
        }
        rows = [nan if p is None else p for p in parts]
        out = {k: np.concatenate([r[k] for r in rows]) for k in nan}
        out["feedforward_ok"] = np.array([p is not None for p in parts])
        return out


def _measures(result: ChainSweepResult, groups: tuple[str, ...]) -> dict[str, np.ndarray]:
    """A chain sweep's rows as the store's per-run arrays."""
    out = {name: v.copy() for name, v in result.level_columns().items()}
    peak = result.level_measures.in_degrees()["peak_position_error_deg"]
    # max, not nanmax: a run with a NaN level is not finite, and its headline stays NaN.
    out[HEADLINE] = np.max(np.asarray(peak, dtype=float), axis=1)
    feedback = result.group_peak_feedback()
    out["peak_feedback"] = np.stack([feedback[g] for g in groups], axis=1)
    out["finite"] = np.asarray(result.finite, dtype=bool)
    return out


def prepare_chain_context(
    scenario: ChainScenario, *, force: bool = False, report: Reporter | None = None
):
    """The design and the batch context of a chain scenario's study, checked before any
    run: ``(design, context)``.

    Raises
    ------
    InputError
        A scenario without a forward run, a design of parameters a chain study does not
        vary, kept trajectories, a bad design (:func:`~spinestab.study.design.sample_design`),
        or a feed-forward with frames that did not solve.
    """
    task = build_chain_task(scenario)
    setup = task.forward
    if setup is None:
        raise InputError(
            "study: a chain study varies the forward run; the scenario has none "
            "(enable [reflex] or [perturbation], or give a [sweep] list)"
        )
    st = scenario.study
    if st.trajectories:
        raise InputError(
            f"study.trajectories = {st.trajectories}: a chain study keeps no trajectories "
            "(use 0; `spinestab run` with [sweep] run_files = true writes every run's level "
            "errors)"
        )
    if scenario.reflex.delay_overridden():
        raise InputError(
            "reflex: per-group or per-muscle delay_ms cannot be used in a chain study (its "
            "runs set one delay for every fascicle); remove them"
        )
    model, mode = task.model, scenario.chain.mode
    allowed = chain_parameters(model)
    unsupported = [n for n in st.parameters if n not in allowed]
    if unsupported:
        raise InputError(
            f"study.parameters.{unsupported[0]}: not a parameter of a chain study; allowed: "
            f"{', '.join(allowed)}"
        )
    if "passive_stiffness_scale" in st.parameters and model.passive is not None:
        raise InputError(
            "study.parameters.passive_stiffness_scale: scales the levels' linear stiffness; "
            "this chain uses the nonlinear disc curves ([chain] passive = 'nonlinear'): use "
            "passive = 'linear'"
        )
    motion = task.motion
    options = setup.options
    step_s = options.step(float(motion.time[1] - motion.time[0]))
    cols = grid = None
    if setup.sweep is not None:
        cols, grid = setup.sweep.columns(), scenario.sweep.grid_shape
    design = sample_design(
        scenario,
        None,
        motion,
        sweep_columns=cols,
        grid_shape=grid,
        step_s=step_s,
        force=force,
        allowed=allowed,
    )
    engine = resolve_engine(None)
    if engine == "numba":
        # The forward kernel compiles in a child process beside the static optimisation
        # (after installation; it merely loads a warm cache).
        compile_chain_forward_in_background(model)
    with phase(report, "static optimisation of the chain"):
        solution = chain_static_optimization(model, task.q, task.qd, task.qdd, mode=mode)
    if not solution.feasible:
        raise InputError(
            "the chain's feed-forward solution has frames that did not solve; a study needs a "
            "feasible feed-forward (see spinestab run)"
        )
    rx, pt = scenario.reflex, scenario.perturbation
    context = ChainStudyContext(
        model=model,
        activation=solution.activation,
        mode=mode,
        external_moment_S=planned_moment_S(solution),
        time=np.asarray(motion.time, dtype=float),
        q=task.q,
        qd=task.qd,
        options=options,
        pattern=rx.gains(model, pattern=True),
        defaults={
            "gain": rx.gain if rx.enabled else 0.0,
            "delay": rx.delay_ms * MS_TO_S,  # as the scenario's own sweep
            "perturbation_magnitude": pt.magnitude_Nm if pt.enabled else 0.0,
            "perturbation_onset": pt.onset_s,
            "perturbation_duration": pt.duration_s,
        },
        template=pt.perturbation(),
        groups=tuple(dict.fromkeys(model.groups)),
        engine=engine,
        qdd=task.qdd,
        solves_feedforward=any(is_chain_parameter(n) for n in design.names),
        desired_length=solution.problems.geometry.length,
    )
    return design, context
