"""Parameter studies at scale: a scenario's feed-forward solution plus a design
(:mod:`spinestab.study.design`), run in batches on a Dask cluster (or in this process) into
one zarr store (:mod:`spinestab.study.store`).

:func:`prepare_study` solves the feed-forward problem once, draws the design and checks
it before any run; :func:`run_study` claims the folder, creates (or reopens, to resume)
the store and runs the batches not yet done:

* ``workers=0``: in this process, one batch after another;
* otherwise on Dask distributed: an embedded ``LocalCluster`` of ``workers`` processes
  (default: one per core), started with ``spawn`` (never ``fork``: numba's threading
  layer and the scheduler's threads do not survive a fork), one task thread each and
  ``cores // workers`` numba threads per batch, so that numba threads x processes <=
  cores; or an existing cluster (``scheduler`` address or ``scheduler_file``), unchanged.
  The :class:`~spinestab.study.batches.StudyContext` (model and feed-forward) is
  scattered to every worker once; the client compiles the forward kernels (or loads
  them from numba's cache) before the batches, so that workers on this machine load them
  from the cache (a worker elsewhere compiles them once); each task is one batch of the
  design (10^3-10^4 runs). A worker that dies loses only its running batch, which the
  scheduler runs again elsewhere; the client writes each finished batch's region of the
  store.

The batches are fixed by the design and every run is integrated independently, so the
store holds the same numbers bit for bit whatever the engine, the number of workers or
the order in which batches finish.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinestab.errors import InputError, os_error_text
from spinestab.forked import machine_cores
from spinestab.forward.engine import (
    Plant,
    compile_kernels_in_background,
    resolve_engine,
    schedule,
)
from spinestab.io.folders import raise_pending_signal, signals_deferred
from spinestab.mechanics.kinematics import muscle_geometry
from spinestab.optimize.static import stable_static_optimization, static_optimization
from spinestab.progress import Reporter, phase
from spinestab.scenario.build import build, build_forward
from spinestab.scenario.chain import ChainScenario
from spinestab.scenario.document import Scenario, scenario_to_toml
from spinestab.study import store as store_mod
from spinestab.study.batches import FeedforwardProblem, StudyContext
from spinestab.study.chain_study import ChainStudyContext, prepare_chain_context
from spinestab.study.design import (
    SALTELLI_LAYOUT,
    Design,
    is_feedforward_parameter,
    sample_design,
)
from spinestab.study.results import RunResult, main_solution
from spinestab.version import __version__

__all__ = ["PreparedStudy", "StudyOutcome", "prepare_chain_study", "prepare_study", "run_study"]


@dataclass(frozen=True)
class PreparedStudy:
    """A checked study: its scenario, design and the context every batch shares (of the
    single joint or of the lumbar chain, :mod:`spinestab.study.chain_study`)."""

    scenario: Scenario | ChainScenario
    design: Design
    context: StudyContext | ChainStudyContext

    def fingerprint(self) -> str:
        """Design and scenario together (a resumed study must match both)."""
        import hashlib

        h = hashlib.sha256(scenario_to_toml(self.scenario).encode())
        h.update(self.design.fingerprint().encode())
        return h.hexdigest()


@dataclass(frozen=True)
class StudyOutcome:
    """What :func:`run_study` did.

    Attributes
    ----------
    store : path of the zarr store.
    n_runs, n_batches : of the design.
    batches_run : batches integrated by this call (the others were done before).
    wall_s : wall time of the batches. [s]
    kernel_s : time spent in the kernel, summed over the batches of this call. [s]
    task_s : time spent in the tasks (kernel, batch set-up, measures, the first
        compilation), summed over the batches of this call. [s]
    workers : worker processes (0: this process).
    dashboard : the cluster's dashboard address, or None.
    """

    store: Path
    n_runs: int
    n_batches: int
    batches_run: int
    wall_s: float
    kernel_s: float
    task_s: float
    workers: int
    dashboard: str | None


def prepare_study(
    scenario: Scenario, *, force: bool = False, report: Reporter | None = None
) -> PreparedStudy:
    """Solve the feed-forward problem of ``scenario``, draw its design and check it.

    Raises
    ------
    InputError
        A bad design (:func:`~spinestab.study.design.sample_design`) or scenario. The design
        is checked before the static optimisation.
    """
    model, motion, external = build(scenario)
    base_model = model
    setup = build_forward(scenario, model, motion)
    options = scenario.simulation.options()
    step_s = options.step(float(motion.time[1] - motion.time[0]))
    cols = grid = None
    if setup is not None and setup.sweep is not None:
        cols, grid = setup.sweep.columns(), scenario.sweep.grid_shape
    design = sample_design(
        scenario, model, motion, sweep_columns=cols, grid_shape=grid, step_s=step_s, force=force
    )
    engine = resolve_engine(None)
    if setup is not None and engine == "numba":
        # The forward kernel compiles in a child process beside the static optimisation
        # (after installation; it merely loads a warm cache).
        compile_kernels_in_background(model)
    with phase(report, "static optimisation"):
        if scenario.stability.enabled:
            ff: RunResult = stable_static_optimization(
                model,
                motion,
                constraint=scenario.stability.constraint(),
                external_moment_T=external,
            )
        else:
            ff = static_optimization(model, motion, external_moment_T=external)
    main = main_solution(ff)
    if not main.feasible:
        raise InputError(
            "the feed-forward solution has frames that did not solve; a study needs a "
            "feasible feed-forward (see spinestab run)"
        )
    model = main.model
    rx, pt = scenario.reflex, scenario.perturbation
    base = rx.gains(model)
    if not rx.enabled:
        base = type(base)(
            np.zeros(model.n_muscles), base.activation_per_rate, base.delay, base.continuous
        )
    pattern = rx.gains(model, pattern=True).gain
    template = pt.perturbation(magnitude=None if pt.enabled else 0.0)
    groups = model.group_names
    ctx = StudyContext(
        model=model,
        plant=Plant.from_model(model),
        schedule=schedule(model, main, options),
        reflex=base,
        pattern=np.asarray(pattern),
        perturbation=template,
        groups=groups,
        group_masks=np.stack([model.group_mask(g) for g in groups]),
        time=np.array(main.motion.time),
        q=np.array(main.motion.q),
        qd=np.array(main.motion.qd),
        engine=engine,
        trajectory_samples=scenario.study.trajectories,
        feedforward=FeedforwardProblem(
            model=base_model,
            motion=motion,
            external_moment_T=np.asarray(external),
            constraint=scenario.stability.constraint() if scenario.stability.enabled else None,
            options=options,
            geometry=muscle_geometry(
                base_model.muscles.origin_S,
                base_model.muscles.insertion_T,
                motion.q,
                second_derivatives=False,
            ),
        )
        if any(is_feedforward_parameter(n) for n in design.names)
        else None,
    )
    return PreparedStudy(scenario, design, ctx)


def prepare_chain_study(
    scenario: ChainScenario, *, force: bool = False, report: Reporter | None = None
) -> PreparedStudy:
    """:func:`prepare_study` of a chain scenario (:mod:`spinestab.study.chain_study`)."""
    design, context = prepare_chain_context(scenario, force=force, report=report)
    return PreparedStudy(scenario, design, context)


def _versions() -> dict[str, str]:
    """Versions of what computed the study (the engine's libraries by their metadata)."""
    from importlib import metadata

    out = {"spinestab": __version__, "python": platform.python_version()}
    for lib in ("numpy", "scipy", "numba", "dask", "distributed", "xarray", "zarr"):
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:  # numba absent: the numpy engine
            pass
    return out


def _attrs(prep: PreparedStudy) -> dict:
    import json

    d = prep.design
    return {
        "title": f"spinestab parameter study of scenario {prep.scenario.name!r}",
        "scenario_toml": scenario_to_toml(prep.scenario),
        "design": json.dumps(d.description, sort_keys=True),
        "design_kind": d.kind,
        "seed": -1 if d.seed is None else d.seed,
        "sampling": d.sampling or "grid",
        "parameters": list(d.names),
        "batch_size": d.batch_size,
        "grid_shape": list(d.grid_shape) if d.grid_shape else [],
        # A Saltelli design: the base sample n and the order of its blocks, from which the
        # Sobol' indices are recomputed (spinestab.study.summary.sobol_from_store).
        "saltelli_n": d.saltelli_n or 0,
        "saltelli_layout": SALTELLI_LAYOUT if d.saltelli_n else "",
        "versions": json.dumps(_versions(), sort_keys=True),
        "engine": prep.context.engine,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "fingerprint": prep.fingerprint(),
        # What the summary reads and draws (spinestab.study.summary.summarize).
        "measures": list(prep.context.measures),
        "headline_measure": prep.context.headline_measure,
        "figure_measures": list(prep.context.figure_measures),
    }


def _batch_task(ctx: StudyContext | ChainStudyContext, names, values, threads):
    """A task: one batch (top level, so that it pickles by reference)."""
    return ctx.run(tuple(names), values, threads)


def run_study(
    prep: PreparedStudy,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    scheduler_file: str | None = None,
    resume: bool = False,
    overwrite: bool = False,
    report: Reporter | None = None,
    on_dashboard: Callable[[str | None], None] | None = None,
    finish: Callable[[Path], object] | None = None,
    on_stop: Callable[[str, str], None] | None = None,
) -> StudyOutcome:
    """Run the batches of ``prep`` not yet done into ``out/study.zarr``; ``finish(store)``,
    once every batch is done, writes what is made from the store (the command's summaries
    and figures) before the folder is marked complete and released.

    Parameters
    ----------
    workers : worker processes of the embedded LocalCluster (default: one per core); 0
        runs every batch in this process (no Dask).
    scheduler, scheduler_file : an existing Dask cluster's address or scheduler file,
        instead of an embedded one.
    resume : continue the study in ``out`` (same scenario and design) from the batches
        already written.
    overwrite : replace a study folder spinestab wrote.
    report : told the phases: the forward kernels' compile (after installation), then
        ``"study"`` with ``(runs done, runs total)``.
    on_dashboard : called once a cluster is up with its dashboard address, or with None
        when the dashboard is not served (distributed serves it only with bokeh).
    on_stop : told ``(what, problem)`` when the study ends with an exception once its
        folder was claimed, ``what`` the folder holds: ``"kept"`` (the batches written, for
        ``resume``, and the study ``overwrite`` replaced, if one, kept beside them),
        ``"kept-earlier"`` (the same, the study kept beside them an earlier ``overwrite``'s),
        ``"complete"`` (the study had just been completed), ``"restored"`` (no batch was
        written; the complete study ``overwrite`` was replacing is back), ``"back"`` (no
        batch was written; the study in progress it replaced is gone, and the complete
        study an earlier ``overwrite`` kept is back), ``"removed"`` (no batch was written;
        nothing of the study is left), ``"stuck"`` (no batch was written, and putting back the
        replaced study failed: ``problem`` says why) or ``"unremoved"`` (no batch was
        written, and removing what the study had begun failed).
    """
    if workers is not None and workers < 0:
        raise InputError(f"--workers must be >= 0, got {workers}")
    if (scheduler or scheduler_file) and workers is not None:
        raise InputError("--workers sizes the embedded cluster; it cannot be used with --scheduler")
    # An existing cluster is reached before the folder is claimed: an address that answers
    # nothing (a typing error) then fails with the folder as it was, an old study that
    # --overwrite would replace included.
    existing = _connect(scheduler, scheduler_file) if (scheduler or scheduler_file) else None
    try:
        return _run_in_folder(
            prep,
            out,
            existing,
            workers=workers,
            resume=resume,
            overwrite=overwrite,
            report=report,
            finish=finish,
            on_dashboard=on_dashboard,
            on_stop=on_stop,
        )
    finally:
        if existing is not None:
            existing.close()


def _run_in_folder(
    prep: PreparedStudy,
    out,
    existing,
    *,
    workers,
    resume,
    overwrite,
    report,
    finish,
    on_dashboard,
    on_stop,
) -> StudyOutcome:
    """:func:`run_study` once its cluster (if an existing one) is reached."""
    design = prep.design
    folder = store_mod.claim_folder(
        Path(out), prep.fingerprint(), resume=resume, overwrite=overwrite
    )
    path = folder.store
    try:
        if not (folder.resumed and path.exists()):
            ctx = prep.context
            store_mod.create_store(
                path,
                design=design,
                groups=ctx.groups,
                measures=ctx.measures,
                attrs=_attrs(prep),
                trajectory_time=ctx.trajectory_time(),
                feedforward=ctx.solves_feedforward,
            )
            (folder.path / "scenario.toml").write_text(scenario_to_toml(prep.scenario))
        done = store_mod.done_batches(path)
        todo = [b for b in range(design.n_batches) if not done[b]]
        runs_done = sum(
            design.batch(b).stop - design.batch(b).start for b in map(int, np.flatnonzero(done))
        )
        t0 = time.perf_counter()
        kernel = task = 0.0
        dashboard = None
        n_workers = 0
        if todo:
            # Here rather than in the first batch: announced, and the workers of a cluster
            # on this machine load them from the disk cache instead of each compiling them.
            with phase(report, "compiling the forward kernels (once after installation)"):
                prep.context.compile_kernels(machine_cores() if workers == 0 else 1)
        with phase(report, "study") as step:
            step(runs_done, design.n_runs)

            def finished(b, res):
                nonlocal runs_done, kernel, task
                sl = design.batch(b)
                store_mod.write_batch(path, b, sl, res)
                kernel += float(res["kernel_s"])
                task += float(res["batch_s"])
                runs_done += sl.stop - sl.start
                step(runs_done, design.n_runs)
                # A command's Ctrl-C or SIGTERM whose exception Python dropped (raised in a
                # finalizer or weakref callback) stops the study here, its batch kept.
                raise_pending_signal()

            if todo and workers == 0:
                threads = machine_cores()
                for b in todo:
                    sl = design.batch(b)
                    finished(b, prep.context.run(design.names, design.values[sl], threads))
            elif todo:
                n_workers, dashboard = _run_distributed(
                    prep,
                    todo,
                    finished,
                    workers=workers,
                    existing=existing,
                    on_dashboard=on_dashboard,
                )
        wall = time.perf_counter() - t0
        if store_mod.done_batches(path).all():
            # The summaries and figures are written while the folder is still held and
            # before it says complete: an interrupted or failed write leaves a study to
            # finish with --resume, and no other process can claim the folder meanwhile.
            if finish is not None:
                finish(path)
            folder.complete()
        return StudyOutcome(
            store=path,
            n_runs=design.n_runs,
            n_batches=design.n_batches,
            batches_run=len(todo),
            wall_s=wall,
            kernel_s=kernel,
            task_s=task,
            workers=n_workers,
            dashboard=dashboard,
        )
    except BaseException:
        # Tidied and told as one step: a second Ctrl-C meanwhile comes after both.
        with signals_deferred():
            left = _what_is_left(folder, path)
            if on_stop is not None:
                on_stop(*left)
        raise
    finally:
        folder.release()


def _what_is_left(folder: store_mod.StudyFolder, path: Path) -> tuple[str, str]:
    """Tidy a study folder after the study ended with an exception, and say what it holds
    (``on_stop``'s words, with the error that kept a replaced study from being put back).

    A new study that ends before its first batch (no cluster at the address, an interrupt,
    a failure) leaves no folder to resume: it has nothing to keep, and the study it was to
    replace is put back."""
    if folder.completed:  # the signal came as the last step ended
        return "complete", ""
    try:
        written = path.exists() and bool(store_mod.done_batches(path).any())
    except Exception:  # a store that cannot be read: kept, never removed unseen
        written = path.exists()
    if folder.resumed or written:
        if folder.replaced is None:
            return "kept", ""
        return ("kept" if folder.kept_here else "kept-earlier"), ""
    replaced = folder.replaced
    try:
        folder.abandon()
    except Exception as exc:  # the first error stands; this one is told with it
        text = os_error_text(exc) if isinstance(exc, OSError) else str(exc)
        return ("stuck" if replaced is not None else "unremoved"), text
    if replaced is None:
        return "removed", ""
    # The claim's own move undone, or a study kept by an earlier one back.
    return ("restored" if folder.kept_here else "back"), ""


def _connect(scheduler: str | None, scheduler_file: str | None):
    """A client of an existing Dask cluster (its address or scheduler file)."""
    from distributed import Client

    return Client(address=scheduler, scheduler_file=scheduler_file, set_as_default=False)


def _run_distributed(prep: PreparedStudy, todo, finished, *, workers, existing, on_dashboard):
    """Run batches ``todo`` on a Dask cluster, ``existing`` (a client, left open) or a
    LocalCluster of ``workers``; ``finished(b, result)`` as each completes."""
    import logging

    import dask
    from distributed import Client, LocalCluster, as_completed

    design = prep.design
    cluster = None
    cores = machine_cores()
    # The nanny of a LocalCluster sets these in this process's environment for its workers
    # (distributed's pre-spawn environment); the caller's are put back at the end, so that
    # what it starts afterwards (a BLAS of its own threads) is not changed by the study.
    saved_env = {k: os.environ.get(k) for k in _WORKER_ENVIRON}
    with dask.config.set(
        {
            "distributed.worker.multiprocessing-method": "spawn",
            # A killed worker's batch is run again; a batch that kills three workers is a bug.
            "distributed.scheduler.allowed-failures": 3,
        }
    ):
        if existing is not None:
            client = existing
            threads = 1
        else:
            n = workers or cores
            threads = max(1, cores // n)
            cluster = LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",
                silence_logs=logging.ERROR,
            )
            client = Client(cluster, set_as_default=False)
        try:
            dashboard = client.dashboard_link if _has_dashboard(client) else None
            if on_dashboard is not None:
                on_dashboard(dashboard)
            n_workers = len(client.scheduler_info()["workers"])
            ctx = client.scatter(prep.context, broadcast=True, hash=False)
            futures = {}
            for b in todo:
                sl = design.batch(b)
                fut = client.submit(
                    _batch_task,
                    ctx,
                    list(design.names),
                    design.values[sl],
                    threads,
                    key=f"spinestab-batch-{b}-{prep.fingerprint()[:12]}",
                    pure=False,
                    retries=2,
                )
                futures[fut.key] = (b, fut)
            # The client is current here only (not the process's default: the store's own
            # reads stay local, and a caller's dask configuration is left alone).
            with client.as_current():
                done = as_completed([f for _, f in futures.values()], with_results=True)
                for fut, res in done:
                    finished(futures[fut.key][0], res)
                    fut.release()
        finally:
            if existing is None:  # the caller closes a cluster it connected to
                client.close()
            if cluster is not None:
                cluster.close()
            for k, v in saved_env.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    return n_workers, dashboard


#: What the nanny of a LocalCluster sets in the process that starts it.
_WORKER_ENVIRON = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _has_dashboard(client) -> bool:
    try:
        import bokeh  # type: ignore[import-not-found,unused-ignore]  # noqa: F401  (the dashboard needs it)
    except ImportError:
        return False
    return True
