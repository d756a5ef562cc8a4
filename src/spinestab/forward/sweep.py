"""Batches of forward simulations over reflex gain, delay and perturbation, in one call.

A :class:`SweepSpec` names the values of each swept parameter, whether to take every
combination or zip them, and the base reflex pattern and perturbation. :func:`sweep` runs
every parameter set through the same integrator as
:func:`spinestab.forward.simulate.simulate`, with the runs on a leading batch axis of every
array (no Python loop over runs; large batches are split into chunks of ``chunk_size`` runs
to bound memory), and returns one labelled table: :class:`SweepResult`, whose
:meth:`~SweepResult.table` is a dict of equal-length columns (parameters, then the error
measures of :func:`spinestab.forward.measures.error_measures`, then peak feedback activations
per muscle group).

Example: the paper's Case 2 gain study (Fig. 5c-d)::

    from spinestab.forward.sweep import SweepSpec, sweep
    res = sweep(model, so, SweepSpec(gain=[0, 100, 200, 300, 450, 600, 1000, 2000]))
    res.measures.end_position_error           # (8,) [rad]
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from spinestab.forward.engine import (
    Batch,
    IntegratorOptions,
    Plant,
    integrate,
    resolve_engine,
    schedule,
)
from spinestab.forward.measures import ErrorMeasures, error_measures
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.reflex import (
    ACTIVATION_PER_RATE,
    PAPER_DELAY,
    PAPER_GAIN,
    ReflexGains,
    reflex_gains,
)
from spinestab.mechanics.model import Model
from spinestab.optimize.static import StaticOptimizationResult

#: Names of the swept parameter columns, in table order (all SI: -, s, N·m, s, s).
PARAMETERS = (
    "gain",
    "delay",
    "perturbation_magnitude",
    "perturbation_onset",
    "perturbation_duration",
)


@dataclass(frozen=True)
class SweepResult:
    """A table of forward simulations, one row per parameter set (B rows).

    Attributes
    ----------
    parameters : dict name -> (B,)  the columns of :data:`PARAMETERS`: g [-], tau [s],
        perturbation magnitude [N·m], onset [s], duration [s].
    measures : :class:`~spinestab.forward.measures.ErrorMeasures` of (B,) arrays (rad, rad/s).
    peak_feedback_activation : (B, m)  largest c r(t - tau) over the run, per muscle. [-]
    muscle_names, muscle_groups : tuple of str, length m.
    time : (n,) [s]
    q, qd : (B, n, 3) or None  trajectories, when ``keep_trajectories``. [rad], [rad/s]
    group_feedback : dict group -> (B, n), or None  PCSA-weighted group mean of the feedback
        activation ``c r(t - tau)`` the integrator applied, at the samples, when
        ``keep_group_feedback``. [-]
    peak_compression, peak_shear : (B,)  largest L5-S1 compression and total shear
        ``hypot(anterior, right)`` over the run's step points, the loads' force included
        (:func:`spinestab.mechanics.dynamics.joint_load`); not columns of :meth:`table`. [N]
    """

    parameters: dict
    measures: ErrorMeasures
    peak_feedback_activation: np.ndarray
    muscle_names: tuple
    muscle_groups: tuple
    time: np.ndarray
    q: np.ndarray | None = None
    qd: np.ndarray | None = None
    group_feedback: dict[str, np.ndarray] | None = None
    peak_compression: np.ndarray | None = None
    peak_shear: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.parameters["gain"].shape[0])

    def group_peak_feedback(self) -> dict[str, np.ndarray]:
        """Largest peak feedback activation over the muscles of each group, (B,) per group."""
        return group_maxima(self.peak_feedback_activation, self.muscle_groups)

    def table(self) -> dict[str, np.ndarray]:
        """All columns: parameters, measures, ``peak_feedback_<group>``; each (B,)."""
        cols = dict(self.parameters)
        cols.update(self.measures.as_dict())
        cols.update({f"peak_feedback_{g}": v for g, v in self.group_peak_feedback().items()})
        return cols

    def row(self, i: int) -> dict[str, float]:
        """Row ``i`` of :meth:`table` as plain floats."""
        return {k: float(v[i]) for k, v in self.table().items()}


def group_maxima(values: np.ndarray, groups: Sequence[str]) -> dict[str, np.ndarray]:
    """The largest of ``values`` (B, m) over the muscles of each group, (B,) per group, in
    the groups' first-appearance order."""
    labels = np.array(groups)
    return {g: values[:, labels == g].max(axis=1) for g in dict.fromkeys(groups)}


def _columns(values: dict[str, Sequence[float]], grid: bool) -> dict[str, np.ndarray]:
    arrays = {name: np.asarray(v, dtype=float) for name, v in values.items()}
    if grid:
        rows = list(itertools.product(*arrays.values()))
        return {name: np.array([r[i] for r in rows]) for i, name in enumerate(arrays)}
    sizes = {name: a.size for name, a in arrays.items() if a.size != 1}
    if len(set(sizes.values())) > 1:
        raise ValueError(
            f"sweep with grid=False: columns must have one common length (or 1), got {sizes}"
        )
    n = max([a.size for a in arrays.values()])
    return {name: np.broadcast_to(a, (n,)).copy() for name, a in arrays.items()}


#: Lower bounds of the swept values: (bound, strict).
_BOUNDS = {
    "gain": (0.0, False),
    "delay": (0.0, True),
    "perturbation_magnitude": (0.0, False),
    "perturbation_duration": (0.0, True),
}


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep varies: values of each parameter of :data:`PARAMETERS`, combined as a
    grid or zipped, around a base reflex pattern and perturbation (validated here).

    Attributes
    ----------
    gain : values of g [-]. Each multiplies the per-muscle gains of ``reflex`` (default 1 for
        every muscle, so the value is g itself).
    delay : values of tau [s], applied to every muscle.
    perturbation_magnitude, perturbation_onset, perturbation_duration : values [N·m], [s],
        [s]; None: the single value of ``perturbation``.
    perturbation : template for the direction, frame and shape (and default values); None:
        :meth:`Perturbation.paper`. Use ``perturbation_magnitude=[0]`` for none.
    reflex : base per-muscle pattern: its gains are multiplied by ``gain``, its c and
        ``continuous`` flag are used, its delays are replaced by ``delay``. None: gain 1 and
        :data:`~spinestab.forward.reflex.ACTIVATION_PER_RATE` for every muscle.
    grid : True for the Cartesian product of the value lists, False to zip them (lists of
        one common length, or length 1).

    The value lists are stored as tuples of floats.
    """

    gain: Sequence[float] = (PAPER_GAIN,)
    delay: Sequence[float] = (PAPER_DELAY,)
    perturbation_magnitude: Sequence[float] | None = None
    perturbation_onset: Sequence[float] | None = None
    perturbation_duration: Sequence[float] | None = None
    perturbation: Perturbation | None = None
    reflex: ReflexGains | None = None
    grid: bool = True

    def __post_init__(self):
        for name in PARAMETERS:
            v = getattr(self, name)
            if v is None:
                continue
            arr = np.atleast_1d(np.asarray(v, dtype=float))
            if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
                raise ValueError(
                    f"sweep {name}: give a non-empty 1-D list of finite numbers, got {v!r}"
                )
            object.__setattr__(self, name, tuple(float(x) for x in arr))
        if self.perturbation is not None and not isinstance(self.perturbation, Perturbation):
            raise TypeError(
                f"sweep perturbation must be a Perturbation, got {type(self.perturbation).__name__}"
            )
        if self.reflex is not None and not isinstance(self.reflex, ReflexGains):
            raise TypeError(f"sweep reflex must be ReflexGains, got {type(self.reflex).__name__}")
        cols = self.columns()
        for name, (lo, strict) in _BOUNDS.items():
            bad = (cols[name] <= lo) if strict else (cols[name] < lo)
            if np.any(bad):
                raise ValueError(
                    f"sweep {name} must be {'>' if strict else '>='} {lo}, "
                    f"got {cols[name][bad][0]!r}"
                )

    @property
    def template(self) -> Perturbation:
        """The perturbation the swept values modify."""
        return Perturbation.paper() if self.perturbation is None else self.perturbation

    def base_reflex(self, model: Model) -> ReflexGains:
        """The base per-muscle reflex pattern for ``model``."""
        if self.reflex is None:
            return reflex_gains(model, gain=1.0, activation_per_rate=ACTIVATION_PER_RATE)
        if self.reflex.gain.shape != (model.n_muscles,):
            raise ValueError(
                f"sweep reflex has {self.reflex.gain.shape[0]} muscles, the model {model.n_muscles}"
            )
        return self.reflex

    def columns(self) -> dict[str, np.ndarray]:
        """The parameter columns, name -> (B,), in the order of :data:`PARAMETERS`."""
        p = self.template
        single = {
            "perturbation_magnitude": p.magnitude,
            "perturbation_onset": p.onset,
            "perturbation_duration": p.duration,
        }
        values = {
            name: getattr(self, name) if getattr(self, name) is not None else [single[name]]
            for name in PARAMETERS
        }
        return _columns(values, self.grid)

    def __len__(self) -> int:
        """The number of runs."""
        sizes = [len(getattr(self, n)) for n in PARAMETERS if getattr(self, n) is not None]
        return math.prod(sizes) if self.grid else max(sizes, default=1)


def sweep(
    model: Model,
    feedforward: StaticOptimizationResult,
    spec: SweepSpec | None = None,
    *,
    options: IntegratorOptions | None = None,
    chunk_size: int = 250,
    threads: int = 1,
    keep_trajectories: bool = False,
    keep_group_feedback: bool = False,
    progress: Callable[[int, int], None] | None = None,
    engine: str | None = None,
) -> SweepResult:
    """Forward simulations for many reflex and perturbation parameter sets at once.

    Parameters
    ----------
    model, feedforward : as for :func:`spinestab.forward.simulate.simulate`.
    spec : the parameter sets (:class:`SweepSpec`); default ``SweepSpec()``: the paper's
        gain, delay and pulse.
    options : :class:`~spinestab.forward.engine.IntegratorOptions`, as for
        :func:`~spinestab.forward.simulate.simulate`.
    chunk_size : runs integrated together (bounds memory; about 250 is fastest here).
    threads : threads (results do not depend on it): with numba, the runs of a chunk are
        spread over that many threads; with numpy, chunks are integrated concurrently.
    keep_trajectories : also return q and qd of every run.
    keep_group_feedback : also return the group means of the feedback activation of every
        run at the samples (recorded by the integrator; no per-muscle records are kept).
    progress : called as ``progress(done, total)`` after every integration step (numpy) or
        block of steps (numba), counting run-steps over all chunks.
    engine : ``"numba"``, ``"numpy"`` or None, as for :func:`~spinestab.forward.simulate.simulate`.

    Returns
    -------
    SweepResult
    """
    spec = SweepSpec() if spec is None else spec
    if not isinstance(spec, SweepSpec):
        raise TypeError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    options = IntegratorOptions() if options is None else options
    for name, val in (("chunk_size", chunk_size), ("threads", threads)):
        if not (isinstance(val, (int, np.integer)) and val >= 1):
            raise ValueError(f"{name} must be an integer >= 1, got {val!r}")
    template = spec.template
    base = spec.base_reflex(model)
    cols = spec.columns()
    engine = resolve_engine(engine)
    sched = schedule(model, feedforward, options)
    plant = Plant.from_model(model)
    total_runs = cols["gain"].size
    K = sched.a_ff_half.shape[0]
    m = model.n_muscles
    motion = feedforward.motion
    lock = threading.Lock()
    done = [0]
    weights = model.group_weights() if keep_group_feedback else None

    def run(start):
        sl = slice(start, min(start + chunk_size, total_runs))
        b = sl.stop - sl.start
        batch = Batch(
            gain=cols["gain"][sl, None] * base.gain,
            activation_per_rate=np.broadcast_to(base.activation_per_rate, (b, m)),
            delay=np.broadcast_to(cols["delay"][sl, None], (b, m)),
            continuous=base.continuous,
            pert_magnitude=cols["perturbation_magnitude"][sl],
            pert_onset=cols["perturbation_onset"][sl],
            pert_duration=cols["perturbation_duration"][sl],
            pert_direction=np.broadcast_to(template.direction, (b, 3)),
            pert_shape=template.shape,
            pert_frame=template.frame,
        )
        step_cb = None
        if progress is not None:
            last = [0]

            def step_cb(k, _K):
                with lock:
                    done[0] += b * (k - last[0])
                    last[0] = k
                    progress(done[0], total_runs * K)

        traj = integrate(
            plant,
            sched,
            batch,
            engine=engine,
            progress=step_cb,
            threads=threads,
            group_weights=weights,
        )
        # Measures per chunk (row by row, so the same numbers): no (B, n, 3) temporaries
        # over the whole sweep unless the trajectories are kept.
        measures = error_measures(motion.time, traj.q - motion.q, traj.qd - motion.qd)
        kept = (traj.q, traj.qd) if keep_trajectories else None
        loads = (traj.peak_compression, traj.peak_shear)
        return measures, traj.peak_feedback, kept, traj.group_feedback, loads

    starts = range(0, total_runs, chunk_size)
    if engine == "numpy" and threads > 1 and len(starts) > 1:
        # numpy releases the GIL inside its array loops, so chunks overlap on several cores.
        with ThreadPoolExecutor(max_workers=threads) as pool:
            parts = list(pool.map(run, starts))
    else:
        parts = [run(start) for start in starts]
    q = qd = None
    groups = None
    if keep_group_feedback:
        means = np.concatenate([p[3] for p in parts])
        groups = {g: means[:, :, k] for k, g in enumerate(model.group_names)}
    if keep_trajectories:
        q = np.concatenate([p[2][0] for p in parts])
        qd = np.concatenate([p[2][1] for p in parts])
    return SweepResult(
        parameters=cols,
        measures=ErrorMeasures.concatenate([p[0] for p in parts]),
        peak_feedback_activation=np.concatenate([p[1] for p in parts]),
        muscle_names=model.muscles.names,
        muscle_groups=model.muscles.groups,
        time=np.array(motion.time),
        q=q,
        qd=qd,
        group_feedback=groups,
        peak_compression=np.concatenate([p[4][0] for p in parts]),
        peak_shear=np.concatenate([p[4][1] for p in parts]),
    )
