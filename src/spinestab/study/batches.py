"""One batch of a parameter study: the design's values of its runs -> per-run measures.

Parameters that change the model (muscle strength, optimal length, specific tension,
trunk mass, COM and inertia: :func:`spinestab.study.design.model_for_run`) change the
feed-forward solution:
for those, each run's static optimisation is solved again -- the plain ones of
:attr:`FeedforwardProblem.samples_per_solve` runs together, their frames stacked into
one frame-vectorised QP with the muscle geometry shared
(:func:`~spinestab.optimize.static.static_optimizations`, the same numbers as one run at
a time), the stability-constrained one (when the scenario asks for it) run by run -- and
each run is integrated on its own (B = 1; the kernel's per-muscle constants are shared
by the runs of a call). A run whose feed-forward has unsolved frames is not integrated:
its measures are NaN, ``finite`` false and ``feedforward_ok`` false.

:class:`StudyContext` is everything a batch needs besides its values (model, the
feed-forward schedule on the fine grid, the base reflex pattern and perturbation, the
desired motion); it is built once per study and sent once to each worker.
:func:`run_batch` turns a batch's values into a :class:`~spinestab.forward.engine.Batch`
and integrates it with the compiled kernel in one call. Every run of a batch is
integrated independently of the others (:mod:`spinestab.forward.kernels`), so a run's
numbers do not depend on the batch it is in, the worker or the number of threads.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from spinestab.conventions import DEG_TO_RAD, MS_TO_S, RAD_TO_DEG
from spinestab.forward.engine import (
    Batch,
    IntegratorOptions,
    Plant,
    Schedule,
    compile_kernels,
    integrate,
    schedule,
)
from spinestab.forward.measures import ErrorMeasures, error_measures
from spinestab.forward.perturbation import Perturbation, turned_about_long_axis
from spinestab.forward.reflex import ReflexGains
from spinestab.mechanics.kinematics import MuscleGeometry
from spinestab.mechanics.model import Model
from spinestab.mechanics.motion import Motion
from spinestab.optimize.static import (
    StabilityConstraint,
    stable_static_optimization,
    static_optimization,
    static_optimizations,
)
from spinestab.study.design import is_feedforward_parameter, model_for_run

__all__ = ["MEASURES", "StudyContext", "run_batch"]

#: Per-run scalar measures a batch returns: the error measures in degrees (file names of
#: :meth:`~spinestab.forward.measures.ErrorMeasures.in_degrees`), then the largest L5-S1
#: compression and total shear over the run's step points in newtons
#: (:attr:`~spinestab.forward.engine.Trajectories.peak_compression`, ``peak_shear``).
MEASURES = (*ErrorMeasures(*([0.0] * 6)).in_degrees(), "peak_compression_N", "peak_shear_N")

#: Runs integrated together inside a batch: larger chunks leave the cache (1000 runs take
#: twice as long per run as 250 here, measured).
KERNEL_CHUNK = 250

#: Runs whose plain feed-forward problems are solved together by default
#: (:attr:`FeedforwardProblem.samples_per_solve`): 16 runs of a 1-s motion at 1 kHz are
#: 16016 frames in QP chunks of :data:`~spinestab.optimize.static.QP_FRAMES_PER_CHUNK`,
#: with a peak of about 50 MB above the process's (measured).
FEEDFORWARD_SAMPLES = 16

#: Processes in which the kernels have been compiled (or loaded from numba's cache).
_compiled: set[tuple[int, bool]] = set()


@dataclass(frozen=True)
class FeedforwardProblem:
    """What a run needs to solve its own feed-forward (model-changing parameters):
    the scenario's model before any solution, the motion, the external moment (T) and
    the stability constraint (None: the plain static optimisation).

    ``samples_per_solve``: runs whose plain static optimisations are solved together
    (:meth:`solve_many`); 1 solves them one run at a time, each by
    :func:`~spinestab.optimize.static.static_optimization`. The results do not depend on
    it (tested bit for bit). With 1, ``geometry`` is not used: each run computes its own.

    ``geometry``: the muscle geometry along the motion, the same for every run (no
    parameter moves an attachment point), computed once by the client
    (:func:`~spinestab.mechanics.kinematics.muscle_geometry`): its matrix product follows
    the number of BLAS threads in its last bits, so a geometry computed on each worker
    (one BLAS thread) would differ from the in-process engine's.
    """

    model: Model
    motion: Motion
    external_moment_T: np.ndarray
    constraint: StabilityConstraint | None
    options: IntegratorOptions
    samples_per_solve: int = FEEDFORWARD_SAMPLES
    geometry: MuscleGeometry | None = None

    def model_for(self, col: dict[str, float]) -> Model:
        """The model of one run's values (:func:`~spinestab.study.design.model_for_run`)."""
        return model_for_run(self.model, col)

    def solve(self, model: Model):
        """The feed-forward solution of ``model`` (the constrained one when asked)."""
        if self.constraint is None:
            return static_optimization(model, self.motion, external_moment_T=self.external_moment_T)
        return stable_static_optimization(
            model, self.motion, constraint=self.constraint, external_moment_T=self.external_moment_T
        ).stable

    def solve_many(self, models: list[Model]) -> list:
        """The feed-forward solutions of ``models``: the plain ones in one stacked QP
        (:func:`~spinestab.optimize.static.static_optimizations`), the constrained ones
        (and every one when ``samples_per_solve`` is 1) one by one."""
        if self.constraint is not None or self.samples_per_solve == 1:
            return [self.solve(m) for m in models]
        return static_optimizations(
            models, self.motion, external_moment_T=self.external_moment_T, geometry=self.geometry
        )


@dataclass(frozen=True)
class StudyContext:
    """What every batch of a study shares (pickled once per worker).

    Attributes
    ----------
    model, plant, schedule : the model, its constants and the feed-forward inputs on the
        fine time grid (:func:`spinestab.forward.engine.schedule`).
    reflex : per-muscle reflex of the scenario (gains 0 when ``[reflex]`` is disabled).
    pattern : per-muscle gains relative to the global gain (a sampled ``gain`` multiplies
        it, as in a sweep).
    perturbation : the pulse template (magnitude 0 when ``[perturbation]`` is disabled).
    group_masks : (G, m) muscles of each group, in ``groups`` order.
    time, q, qd : the desired motion at its samples. [s], [rad], [rad/s]
    engine : ``"numba"`` or ``"numpy"``.
    trajectory_samples : samples of the position error kept per run (0: none).
    """

    model: Model
    plant: Plant
    schedule: Schedule
    reflex: ReflexGains
    pattern: np.ndarray
    perturbation: Perturbation
    groups: tuple[str, ...]
    group_masks: np.ndarray
    time: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    engine: str
    trajectory_samples: int = 0
    feedforward: FeedforwardProblem | None = None

    #: What :mod:`spinestab.study.engine` asks of a study's context (this one and
    #: :class:`spinestab.study.chain_study.ChainStudyContext`): the per-run measures the
    #: store holds, the one its maps draw, those its figures show, whether runs solve their
    #: own feed-forward, the kept trajectory samples, :meth:`compile_kernels` and :meth:`run`.
    measures: ClassVar[tuple[str, ...]] = MEASURES
    headline_measure: ClassVar[str] = "end_position_error_deg"
    figure_measures: ClassVar[tuple[str, ...]] = MEASURES

    @property
    def solves_feedforward(self) -> bool:
        return self.feedforward is not None

    def trajectory_index(self) -> np.ndarray:
        """Indices of the kept samples of the position error."""
        n = self.time.shape[0]
        return np.unique(np.linspace(0, n - 1, min(self.trajectory_samples, n)).round().astype(int))

    def trajectory_time(self) -> np.ndarray | None:
        """Times of the kept samples of the position error [s] (None when none are kept)."""
        return self.time[self.trajectory_index()] if self.trajectory_samples > 0 else None

    def compile_kernels(self, threads: int) -> None:
        """Compile the forward kernels that batches on ``threads`` threads run, or load them
        from numba's cache (waiting for a compile child of :func:`prepare_study` first)."""
        key = (self.model.n_muscles, threads > 1)
        if self.engine == "numba" and key not in _compiled:
            compile_kernels(self.model, parallel=threads > 1)
            _compiled.add(key)

    def run(self, names: tuple[str, ...], values: np.ndarray, threads: int) -> dict:
        """One batch (:func:`run_batch`)."""
        return run_batch(self, names, values, threads=threads)


def make_batch(ctx: StudyContext, names: tuple[str, ...], values: np.ndarray) -> Batch:
    """The kernel's per-run parameters for the design rows ``values`` (b, len(names)),
    file units (``delay_ms`` in ms)."""
    b = values.shape[0]
    m = ctx.model.n_muscles
    col = {n: values[:, i] for i, n in enumerate(names)}
    gain = np.broadcast_to(ctx.reflex.gain, (b, m)).copy()
    if "gain" in col:
        gain = col["gain"][:, None] * ctx.pattern
    delay = np.broadcast_to(ctx.reflex.delay, (b, m)).copy()
    if "delay_ms" in col:
        delay[:] = col["delay_ms"][:, None] * MS_TO_S
    for g, mask in zip(ctx.groups, ctx.group_masks):
        if f"gain_{g}" in col:
            gain[:, mask] = col[f"gain_{g}"][:, None]
        if f"delay_ms_{g}" in col:
            delay[:, mask] = col[f"delay_ms_{g}"][:, None] * MS_TO_S
    p = ctx.perturbation

    def pulse(name, default):
        return col[name].copy() if name in col else np.full(b, default)

    return Batch(
        gain=gain,
        activation_per_rate=np.broadcast_to(ctx.reflex.activation_per_rate, (b, m)),
        delay=delay,
        continuous=ctx.reflex.continuous,
        pert_magnitude=pulse("perturbation_magnitude_Nm", p.magnitude),
        pert_onset=pulse("perturbation_onset_s", p.onset),
        pert_duration=pulse("perturbation_duration_s", p.duration),
        pert_direction=(
            turned_about_long_axis(p.direction, col["perturbation_direction_deg"] * DEG_TO_RAD)
            if "perturbation_direction_deg" in col
            else np.broadcast_to(p.direction, (b, 3))
        ),
        pert_shape=p.shape,
        pert_frame=p.frame,
    )


def run_batch(
    ctx: StudyContext, names: tuple[str, ...], values: np.ndarray, *, threads: int = 1
) -> dict[str, np.ndarray]:
    """Integrate the runs of one batch and return their measures.

    Returns
    -------
    dict with the :data:`MEASURES` (b,) [deg, deg/s, N], ``peak_feedback`` (b, G) (largest
    feedback activation ``c r(t - tau)`` of any muscle of each group) [-], ``finite`` (b,)
    (every sample of q and qd finite), ``position_error`` (b, n_kept) [deg] when
    trajectories are kept, and the timings ``kernel_s`` and ``batch_s`` (0-d). [s]
    """
    t0 = time.perf_counter()
    ctx.compile_kernels(threads)  # once per process
    parts: list[dict[str, np.ndarray]] = []
    kernel = 0.0
    ff = ctx.feedforward
    if ff is not None and any(is_feedforward_parameter(n) for n in names):
        step = max(1, ff.samples_per_solve)
        for start in range(0, values.shape[0], step):
            rows = values[start : start + step]
            models = [ff.model_for({n: float(v) for n, v in zip(names, row)}) for row in rows]
            for row, so in zip(rows, ff.solve_many(models)):
                part, k = _own_feedforward_run(ctx, ff, names, row[None, :], so)
                kernel += k
                parts.append(part)
        out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        out["kernel_s"] = np.array(kernel)
        out["batch_s"] = np.array(time.perf_counter() - t0)
        return out
    for start in range(0, values.shape[0], KERNEL_CHUNK):
        batch = make_batch(ctx, names, values[start : start + KERNEL_CHUNK])
        t1 = time.perf_counter()
        traj = integrate(ctx.plant, ctx.schedule, batch, engine=ctx.engine, threads=threads)
        kernel += time.perf_counter() - t1
        parts.append(_measures(ctx, traj))
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["kernel_s"] = np.array(kernel)
    out["batch_s"] = np.array(time.perf_counter() - t0)
    return out


def _own_feedforward_run(ctx, ff: FeedforwardProblem, names, row: np.ndarray, so):
    """One run whose model differs from the scenario's, given its own static optimisation
    ``so``: its schedule and plant, then the kernel; NaN measures when the feed-forward
    fails."""
    if not so.feasible:
        b = 1
        nan = np.full(b, np.nan)
        part = {k: nan.copy() for k in MEASURES}
        part["peak_feedback"] = np.full((b, len(ctx.groups)), np.nan)
        part["finite"] = np.zeros(b, bool)
        part["feedforward_ok"] = np.zeros(b, bool)
        if ctx.trajectory_samples > 0:
            part["position_error"] = np.full((b, ctx.trajectory_index().size), np.nan)
        return part, 0.0
    own = dataclasses.replace(
        ctx,
        model=so.model,
        plant=Plant.from_model(so.model),
        schedule=schedule(so.model, so, ff.options),
    )
    batch = make_batch(own, names, row)
    t1 = time.perf_counter()
    traj = integrate(own.plant, own.schedule, batch, engine=ctx.engine, threads=1)
    k = time.perf_counter() - t1
    part = _measures(own, traj)
    part["feedforward_ok"] = np.ones(1, bool)
    return part, k


def _measures(ctx: StudyContext, traj) -> dict[str, np.ndarray]:
    eq = traj.q - ctx.q
    measures = error_measures(ctx.time, eq, traj.qd - ctx.qd).in_degrees()
    out = {k: np.asarray(v, dtype=float) for k, v in measures.items()}
    out["peak_compression_N"] = np.asarray(traj.peak_compression, dtype=float)
    out["peak_shear_N"] = np.asarray(traj.peak_shear, dtype=float)
    out["peak_feedback"] = np.stack(
        [traj.peak_feedback[:, mask].max(axis=1) for mask in ctx.group_masks], axis=1
    )
    out["finite"] = np.isfinite(traj.q).all(axis=(1, 2)) & np.isfinite(traj.qd).all(axis=(1, 2))
    if ctx.trajectory_samples > 0:
        idx = ctx.trajectory_index()
        out["position_error"] = np.linalg.norm(eq[:, idx], axis=-1) * RAD_TO_DEG
    return out
