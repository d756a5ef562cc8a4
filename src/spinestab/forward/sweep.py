"""Batches of forward simulations over reflex gain, delay and perturbation, in one call.

:func:`sweep` runs every parameter set through the same integrator as
:func:`spinestab.forward.simulate.simulate`, with the runs on a leading batch axis of every array
(no Python loop over runs; large batches are split into chunks of ``chunk_size`` runs to
bound memory), and returns one labelled table: :class:`SweepResult`, whose
:meth:`~SweepResult.table` is a dict of equal-length columns (parameters, then the error
measures of :func:`spinestab.forward.measures.error_measures`, then peak feedback activations per
muscle group).

Example: the paper's Case 2 gain study (Fig. 5c-d)::

    from spinestab.forward.sweep import sweep
    res = sweep(model, so, gain=[0, 100, 200, 300, 450, 600, 1000, 2000])
    res.table()["end_position_error"]           # (8,) [rad]
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from spinestab.forward.engine import _Batch, _engine, _integrate, _integrate_numba, _plant
from spinestab.forward.measures import error_measures
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.reflex import (
    ACTIVATION_PER_RATE,
    PAPER_DELAY,
    PAPER_GAIN,
    ReflexGains,
    reflex_gains,
)
from spinestab.forward.simulate import _schedule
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
    measures : dict name -> (B,)  :func:`~spinestab.forward.measures.error_measures` (rad, rad/s).
    peak_feedback_activation : (B, m)  largest c r(t - tau) over the run, per muscle. [-]
    muscle_names, muscle_groups : tuple of str, length m.
    time : (n,) [s]
    q, qd : (B, n, 3) or None  trajectories, when ``keep_trajectories``. [rad], [rad/s]
    """

    parameters: dict
    measures: dict
    peak_feedback_activation: np.ndarray
    muscle_names: tuple
    muscle_groups: tuple
    time: np.ndarray
    q: np.ndarray | None = None
    qd: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.parameters["gain"].shape[0])

    def group_peak_feedback(self) -> dict[str, np.ndarray]:
        """Largest peak feedback activation over the muscles of each group, (B,) per group."""
        groups = np.array(self.muscle_groups)
        return {
            g: self.peak_feedback_activation[:, groups == g].max(axis=1)
            for g in dict.fromkeys(self.muscle_groups)
        }

    def table(self) -> dict[str, np.ndarray]:
        """All columns: parameters, measures, ``peak_feedback_<group>``; each (B,)."""
        cols = dict(self.parameters)
        cols.update(self.measures)
        cols.update({f"peak_feedback_{g}": v for g, v in self.group_peak_feedback().items()})
        return cols

    def row(self, i: int) -> dict[str, float]:
        """Row ``i`` of :meth:`table` as plain floats."""
        return {k: float(v[i]) for k, v in self.table().items()}


def _columns(values: dict[str, Sequence[float]], grid: bool) -> dict[str, np.ndarray]:
    arrays = {}
    for name, v in values.items():
        arr = np.atleast_1d(np.asarray(v, dtype=float))
        if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
            raise ValueError(
                f"sweep {name}: give a non-empty 1-D list of finite numbers, got {v!r}"
            )
        arrays[name] = arr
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


def sweep(
    model: Model,
    feedforward: StaticOptimizationResult,
    *,
    gain: Sequence[float] = (PAPER_GAIN,),
    delay: Sequence[float] = (PAPER_DELAY,),
    perturbation_magnitude: Sequence[float] | None = None,
    perturbation_onset: Sequence[float] | None = None,
    perturbation_duration: Sequence[float] | None = None,
    perturbation: Perturbation | None = None,
    reflex: ReflexGains | None = None,
    grid: bool = True,
    substeps: int = 1,
    interpolation: str = "linear",
    chunk_size: int = 250,
    workers: int = 1,
    keep_trajectories: bool = False,
    progress: Callable[[int, int], None] | None = None,
    engine: str | None = None,
) -> SweepResult:
    """Forward simulations for many reflex and perturbation parameter sets at once.

    Parameters
    ----------
    model, feedforward : as for :func:`spinestab.forward.simulate.simulate`.
    gain : values of g [-]. Each multiplies the per-muscle gains of ``reflex`` (default 1 for
        every muscle, so the value is g itself).
    delay : values of tau [s], applied to every muscle.
    perturbation_magnitude, perturbation_onset, perturbation_duration : values [N·m], [s],
        [s]; default: the single value of ``perturbation``.
    perturbation : template for the direction, frame and shape (and default values);
        default :meth:`Perturbation.paper`. Use ``perturbation_magnitude=[0]`` for none.
    reflex : base per-muscle pattern: its gains are multiplied by ``gain``, its c and
        ``continuous`` flag are used, its delays are replaced by ``delay``. Default: gain 1
        and :data:`~spinestab.forward.reflex.ACTIVATION_PER_RATE` for every muscle.
    grid : True for the Cartesian product of the value lists, False to zip them (lists of
        one common length, or length 1).
    substeps, interpolation : as for :func:`~spinestab.forward.simulate.simulate`.
    chunk_size : runs integrated together (bounds memory; about 250 is fastest here).
    workers : threads (results do not depend on it): with numba, the runs of a chunk are
        spread over that many threads; with numpy, chunks are integrated concurrently.
    keep_trajectories : also return q and qd of every run.
    progress : called as ``progress(done, total)`` after every integration step (numpy) or
        block of steps (numba), counting run-steps over all chunks.
    engine : ``"numba"``, ``"numpy"`` or None, as for :func:`~spinestab.forward.simulate.simulate`.

    Returns
    -------
    SweepResult
    """
    template = Perturbation.paper() if perturbation is None else perturbation
    base = (
        reflex_gains(model, gain=1.0, activation_per_rate=ACTIVATION_PER_RATE)
        if reflex is None
        else reflex
    )
    for name, val in (("chunk_size", chunk_size), ("workers", workers)):
        if not (isinstance(val, (int, np.integer)) and val >= 1):
            raise ValueError(f"{name} must be an integer >= 1, got {val!r}")
    cols = _columns(
        {
            "gain": gain,
            "delay": delay,
            "perturbation_magnitude": [template.magnitude]
            if perturbation_magnitude is None
            else perturbation_magnitude,
            "perturbation_onset": [template.onset]
            if perturbation_onset is None
            else perturbation_onset,
            "perturbation_duration": [template.duration]
            if perturbation_duration is None
            else perturbation_duration,
        },
        grid,
    )
    for name, lo, strict in (
        ("gain", 0.0, False),
        ("delay", 0.0, True),
        ("perturbation_magnitude", 0.0, False),
        ("perturbation_duration", 0.0, True),
    ):
        bad = (cols[name] <= lo) if strict else (cols[name] < lo)
        if np.any(bad):
            raise ValueError(
                f"sweep {name} must be {'>' if strict else '>='} {lo}, got {cols[name][bad][0]!r}"
            )
    engine = _engine(engine)
    sched = _schedule(model, feedforward, substeps, interpolation)
    plant = _plant(model)
    total_runs = cols["gain"].size
    K = sched.a_ff_half.shape[0]
    m = model.n_muscles
    motion = feedforward.motion
    lock = threading.Lock()
    done = [0]

    def run(start):
        sl = slice(start, min(start + chunk_size, total_runs))
        b = sl.stop - sl.start
        batch = _Batch(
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

        if engine == "numba":
            traj = _integrate_numba(
                plant, sched, batch, record_muscles=False, progress=step_cb, threads=workers
            )
        else:
            traj = _integrate(plant, sched, batch, record_muscles=False, progress=step_cb)
        # Measures per chunk (row by row, so the same numbers): no (B, n, 3) temporaries
        # over the whole sweep unless the trajectories are kept.
        measures = error_measures(motion.time, traj.q - motion.q, traj.qd - motion.qd)
        return measures, traj.peak_feedback, (traj.q, traj.qd) if keep_trajectories else None

    starts = range(0, total_runs, chunk_size)
    if engine == "numpy" and workers > 1 and len(starts) > 1:
        # numpy releases the GIL inside its array loops, so chunks overlap on several cores.
        with ThreadPoolExecutor(max_workers=workers) as pool:
            parts = list(pool.map(run, starts))
    else:
        parts = [run(start) for start in starts]
    measures = {k: np.concatenate([p[0][k] for p in parts]) for k in parts[0][0]}
    q = qd = None
    if keep_trajectories:
        q = np.concatenate([p[2][0] for p in parts])
        qd = np.concatenate([p[2][1] for p in parts])
    return SweepResult(
        parameters=cols,
        measures=measures,
        peak_feedback_activation=np.concatenate([p[1] for p in parts]),
        muscle_names=model.muscles.names,
        muscle_groups=model.muscles.groups,
        time=np.array(motion.time),
        q=q,
        qd=qd,
    )
