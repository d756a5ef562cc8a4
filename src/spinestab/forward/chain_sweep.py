"""Sweeps of forward runs of the lumbar chain over reflex gain, delay and perturbation.

The chain's counterpart of :mod:`spinestab.forward.sweep`: the same
:class:`~spinestab.forward.sweep.SweepSpec` (values per parameter, grid or zipped, the
base reflex pattern whose gains each swept ``gain`` multiplies, one common delay, the pulse
template), every parameter set run by :func:`spinestab.forward.chain_simulate.simulate_chain`
(the chain's compiled kernel integrates one run, about 50 ms of one core for a 1-s motion
at 1 kHz, without the interpreter lock: with ``threads`` > 1 the runs are spread over that
many threads of this process), and one row of per-level results per run: the error
measures of every level's three angles, the peak compression at every level and the peak
feedback activation per fascicle. The runs' time courses are kept only when asked for
(``keep_time_courses``: every level's angle and rate errors and each group's mean feedback
activation at the samples, about 0.25 KB per sample and run plus 8 bytes per group). Each
run is computed on its own, so the rows do not depend on the number of threads.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields, replace

import numpy as np

from spinestab.forward.chain_simulate import simulate_chain
from spinestab.forward.engine import IntegratorOptions
from spinestab.forward.measures import ErrorMeasures
from spinestab.forward.reflex import ReflexGains
from spinestab.forward.sweep import SweepSpec, group_maxima
from spinestab.mechanics.chain import LEVEL_KEYS, N_CHAIN_DOF, N_LEVELS, ChainModel

#: The error measures' names in degrees (``end_position_error_deg`` ... ``overshoot_deg``).
_ERROR_NAMES = tuple(ErrorMeasures(*([0.0] * len(fields(ErrorMeasures)))).in_degrees())


def level_column_names() -> tuple[str, ...]:
    """``<level>_<measure>`` for every error measure in degrees, then
    ``<level>_peak_compression_N``, every level (L5-S1 first) within each."""
    stems = (*_ERROR_NAMES, "peak_compression_N")
    return tuple(f"{key}_{stem}" for stem in stems for key in LEVEL_KEYS)


@dataclass(frozen=True)
class ChainSweepResult:
    """A table of forward runs of the chain, one row per parameter set (B rows).

    parameters : dict name -> (B,)  the columns of
        :data:`spinestab.forward.sweep.PARAMETERS`: g [-], tau [s], pulse magnitude [N·m],
        onset [s], duration [s].
    level_measures : :class:`~spinestab.forward.measures.ErrorMeasures` of (B, 5) arrays,
        every level's three angles (L5-S1 first), SI (rad, rad/s).
    peak_compression : (B, 5)  largest compression at every level over the run. [N]
    peak_feedback_activation : (B, m)  largest c r(t - tau) over the run, per fascicle. [-]
    finite : (B,) bool  the run stayed finite.
    muscle_names, muscle_groups : tuple of str, length m.
    time : (n,)  the samples [s]; with ``keep_time_courses`` only (else None), as:
    position_error, velocity_error : (B, n, 15)  every run's level angle and rate errors,
        actual minus desired. [rad], [rad/s]
    group_feedback : dict group -> (B, n)  every run's mean feedback activation
        c r(t - tau) of the group's fascicles, weighted by their maximal forces (PCSA),
        groups in first-appearance order. [-]
    """

    parameters: dict
    level_measures: ErrorMeasures
    peak_compression: np.ndarray
    peak_feedback_activation: np.ndarray
    finite: np.ndarray
    muscle_names: tuple
    muscle_groups: tuple
    time: np.ndarray | None = None
    position_error: np.ndarray | None = None
    velocity_error: np.ndarray | None = None
    group_feedback: dict | None = None

    def __len__(self) -> int:
        return int(self.parameters["gain"].shape[0])

    def level_columns(self) -> dict[str, np.ndarray]:
        """Every level's error measures in degrees and peak compression, (B,) each, named
        by :func:`level_column_names` (the columns of a chain sweep's table and the
        measures of a chain study's store)."""
        errors = self.level_measures.in_degrees()
        values = [np.asarray(errors[name], dtype=float) for name in _ERROR_NAMES]
        values.append(self.peak_compression)
        names = iter(level_column_names())
        return {next(names): v[:, j] for v in values for j in range(N_LEVELS)}

    def group_peak_feedback(self) -> dict[str, np.ndarray]:
        """Largest peak feedback activation over the fascicles of each group, (B,) per group."""
        return group_maxima(self.peak_feedback_activation, self.muscle_groups)


def chain_sweep(
    model: ChainModel,
    feedforward,
    time,
    q,
    qd,
    spec: SweepSpec,
    *,
    mode: str | None = None,
    external_moment_S=None,
    options: IntegratorOptions | None = None,
    progress: Callable[[int, int], object] | None = None,
    engine: str | None = None,
    threads: int = 1,
    keep_time_courses: bool = False,
    desired_length=None,
) -> ChainSweepResult:
    """Forward runs of the chain for every parameter set of ``spec`` (module docstring).

    ``model``, ``feedforward``, ``time``, ``q``, ``qd``, ``mode``, ``external_moment_S``,
    ``options``, ``engine`` and ``desired_length`` as for
    :func:`~spinestab.forward.chain_simulate.simulate_chain`;
    ``spec.reflex`` the base pattern of the chain's fascicles (required: the default pattern of
    :class:`~spinestab.forward.sweep.SweepSpec` is built for a single-joint model);
    ``progress(done, total)`` is told after each run (in the order of the runs);
    ``threads``: runs at a time, each in a thread of its own (the compiled kernel releases
    the interpreter lock; the numpy engine mostly holds it and gains little);
    ``keep_time_courses``: also return every run's errors and group feedback at the samples
    (:class:`ChainSweepResult`).
    """
    if not isinstance(spec, SweepSpec):
        raise TypeError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    if not (isinstance(threads, (int, np.integer)) and threads >= 1):
        raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
    base = spec.reflex
    if base is None or base.gain.shape != (model.n_muscles,):
        got = "none" if base is None else f"{base.gain.shape[0]} fascicles"
        raise ValueError(
            f"chain sweep: give the base reflex of the chain's {model.n_muscles} fascicles "
            f"as spec.reflex, got {got}"
        )
    cols = spec.columns()
    total = cols["gain"].size
    m = model.n_muscles
    measures: list[ErrorMeasures] = []
    compression = np.empty((total, N_LEVELS))
    feedback = np.empty((total, m))
    finite = np.empty(total, dtype=bool)
    names = tuple(dict.fromkeys(model.groups))
    courses = None
    if keep_time_courses:
        # The samples as simulate_chain takes them (it checks them at the first run).
        n = np.shape(time)[0] if np.ndim(time) == 1 else 0
        groups = np.array(model.groups)
        weights = np.stack([np.where(groups == g, model.f_max, 0.0) for g in names], axis=1)
        weights /= weights.sum(axis=0)
        courses = (
            np.empty((total, n, N_CHAIN_DOF)),
            np.empty((total, n, N_CHAIN_DOF)),
            np.empty((total, n, len(names))),
        )

    def run(i: int):
        reflex = ReflexGains(
            gain=cols["gain"][i] * base.gain,
            activation_per_rate=base.activation_per_rate,
            delay=np.full(m, cols["delay"][i]),
            continuous=base.continuous,
        )
        pulse = replace(
            spec.template,
            magnitude=float(cols["perturbation_magnitude"][i]),
            onset=float(cols["perturbation_onset"][i]),
            duration=float(cols["perturbation_duration"][i]),
        )
        out = simulate_chain(
            model,
            feedforward,
            time,
            q,
            qd,
            reflex=reflex,
            perturbation=pulse,
            mode=mode,
            external_moment_S=external_moment_S,
            options=options,
            engine=engine,
            desired_length=desired_length,
        )
        # The row (and the time courses asked for): the run itself goes.
        row = (
            out.level_measures(),
            out.loads.compression.max(axis=0),
            out.feedback_activation.max(axis=0),
            bool(np.all(np.isfinite(out.q))),
        )
        if courses is None:
            return row, None
        return row, (out.position_error, out.velocity_error, out.feedback_activation @ weights)

    def store(i: int, result) -> None:
        row, course = result
        measures.append(row[0])
        compression[i], feedback[i], finite[i] = row[1:]
        if courses is not None:
            for target, value in zip(courses, course):
                target[i] = value
        if progress is not None:
            progress(i + 1, total)

    if threads == 1 or total == 1:
        for i in range(total):
            store(i, run(i))
    else:
        # The first run on its own builds the model's kernel tables (and compiles the
        # kernel) once; the others then share them, read-only.
        store(0, run(0))
        pool = ThreadPoolExecutor(max_workers=min(threads, total - 1))
        try:
            for i, row in enumerate(pool.map(run, range(1, total)), start=1):
                store(i, row)
        finally:
            # On an error or an interruption the runs not yet started are dropped (the
            # executor's own exit would run every one of them first).
            pool.shutdown(wait=True, cancel_futures=True)
    stacked = ErrorMeasures(
        **{f.name: np.array([getattr(x, f.name) for x in measures]) for f in fields(ErrorMeasures)}
    )
    return ChainSweepResult(
        parameters=cols,
        level_measures=stacked,
        peak_compression=compression,
        peak_feedback_activation=feedback,
        finite=finite,
        muscle_names=tuple(model.names),
        muscle_groups=tuple(model.groups),
        time=None if courses is None else np.array(time, dtype=float),
        position_error=None if courses is None else courses[0],
        velocity_error=None if courses is None else courses[1],
        group_feedback=None
        if courses is None
        else {g: courses[2][:, :, k] for k, g in enumerate(names)},
    )
