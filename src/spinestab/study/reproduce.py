"""The whole paper in one call: Case 1 with and without the stability constraint, the q
study (Table II, Fig. 8), Case 2 (gain sweep, Figs. 5-6) and Case 3 (Fig. 7), with a report
that puts every number the paper gives next to ours.

Zeinali-Davarani et al. (2008), doi:10.1109/TNSRE.2007.906963. :func:`run_scenario` runs one
scenario (feed-forward, then the forward simulations its ``[reflex]``, ``[perturbation]``
and ``[sweep]`` tables ask for); :func:`reproduce` runs the bundled ``case1``,
``case1-stable``, ``case2`` and ``case3`` and the q study on the ``case1`` motion, and
writes, atomically, one result folder per stage, ``report.md`` and ``summary.json``
(``docs/reproduce.md``, ``docs/outputs.md``).

Choices
-------
* The q study runs at :data:`QSTUDY_RATE_HZ` (100 Hz), not at the 1 kHz of ``case1``: the
  static optimisation is solved frame by frame, so the Table II cells (at 5 %, 15 %, ...
  of the movement time, all on the 10 ms grid) are the same numbers as at 1 kHz; only the
  time resolution of Fig. 8 and of the stable-frame fractions is coarser. At 1 kHz the
  constrained q = 2 solve alone takes about a minute.
* Case 2 and Case 3 reuse the feed-forward solutions of Case 1 (plain) and Case 1 with
  the constraint when their scenarios describe the same feed-forward problem.
* Numbers read off the paper's text (NOTES §8) are compared with the quantities of
  :mod:`spinestab.study.paper` (e.g. the force of a muscle group is the summed
  tension of its right-side fascicles, since the paper's groups are one muscle per side);
  one scenario is run by :func:`spinestab.study.run.run_scenario`.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import functools
import json
import multiprocessing
import multiprocessing.connection
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

from spinestab.forked import failure_text
from spinestab.forward.engine import compile_kernels_in_background, compiling_in_background
from spinestab.io.folders import atomic_directory
from spinestab.optimize.static import StableOptimizationResult
from spinestab.progress import Reporter
from spinestab.scenario.build import build
from spinestab.scenario.document import Scenario, load_scenario, with_motion_rate
from spinestab.study import qstudy as qstudy_mod
from spinestab.study.paper import (
    ReproduceResult,
    StageOutcome,
    _quantities,
    report_markdown,
    summary_dict,
)
from spinestab.study.results import write_run
from spinestab.study.run import ScenarioRun, run_scenario, same_feedforward

#: Rate of the q study's motion (see the module docstring). [Hz]
QSTUDY_RATE_HZ = 100.0
#: Stages of :func:`reproduce`, in order: (folder, bundled scenario).
STAGES = (
    ("case1", "case1"),
    ("case1-stable", "case1-stable"),
    ("qstudy", "case1"),
    ("case2", "case2"),
    ("case3", "case3"),
)


def _scenarios(rate_hz: float | None) -> dict[str, Scenario]:
    out = {}
    for folder, name in STAGES:
        s = load_scenario(name)
        rate = rate_hz if rate_hz is not None else s.motion.rate_hz
        if rate is None:
            raise ValueError(f"bundled scenario {name!r} has no motion.rate_hz")
        if folder == "qstudy":
            rate = min(rate, QSTUDY_RATE_HZ)
        if rate != s.motion.rate_hz:
            s = with_motion_rate(s, rate)
        out[folder] = s
    return out


def _problem(run: ScenarioRun) -> str:
    if not run.result.feasible:
        return (
            "some frames do not meet the stability constraint"
            if isinstance(run.result, StableOptimizationResult)
            else "some frames are not optimal"
        )
    if run.forward is not None and not run.forward.finite:
        return "a forward simulation left the finite range"
    return ""


def _forward_only(forward_figures):
    """A run figure writer that draws only the forward-run figures (the feed-forward ones
    of Cases 2 and 3 are those of Case 1 with and without the constraint)."""
    if forward_figures is None:
        return None

    def write(result, folder, *, analysis=None, forward=None):
        return forward_figures(forward, folder) if forward is not None else []

    return write


def _draw(conn, job, gate) -> None:
    """A figure job in a child process: run ``job()``, send back "" or the failure. With a
    ``gate`` (a semaphore), draw only while holding one of its tokens."""
    try:
        if gate is None:
            job()
        else:
            with gate:
                job()
        conn.send("")
    except BaseException as exc:  # reported as the stage's failure by the parent
        conn.send(failure_text(exc))
    finally:
        conn.close()


class _Figures:
    """Figure writers of the stages, run after a stage's folder is in place.

    Drawing is most of the wall time of :func:`reproduce` and a stage's figures depend on
    nothing that follows, so where ``fork`` is available each stage's writer runs in a
    forked child (which inherits the results, so nothing is pickled) while the next stage
    computes, at most one child per core at a time. Elsewhere the writers run in turn. The
    figures are the same either way; a failure of a writer fails its stage.

    While the forward kernels compile in a child of their own (the first run after
    installation, :meth:`hold`), Case 2 waits for the compile and for no figure: a figure
    child started then waits, taking no slot, for a token of a gate (a semaphore) before it
    draws. This process holds the only token while it computes the stages before Case 2, so
    that it and the compile have a core each; it gives the token up when it comes to wait
    for the compile (:meth:`yield_core`: the figures are then drawn one at a time beside the
    compile), and opens the gate once the compile has ended (:meth:`open`). With a warm
    kernel cache the compile child has ended before the first figure starts.

    The stages with forward runs (Cases 2 and 3) hand the child their whole result folder
    (:meth:`later`: the tables and the figures), so that this process computes Case 3 while
    Case 2 is written: on the paper's task the first run took 13.1-15.0 s instead of
    15.2-15.6 and the warm run 8.9-9.8 s instead of 9.4-10.7 (three runs each, in turn).
    """

    def __init__(self):
        methods = multiprocessing.get_all_start_methods()
        self._ctx = multiprocessing.get_context("fork") if "fork" in methods else None
        self._slots = max(1, os.cpu_count() or 1)
        self._pending = None
        self._jobs = []  # (stage, process, connection)
        self._gate = None  # while the kernels compile: a semaphore, or None
        self._gated: set = set()  # children started behind the gate
        self._yielded = False
        self.failures: dict[str, str] = {}

    def defer(self, writer):
        """A stand-in for ``writer`` that records its call (None stays None)."""
        if writer is None:
            return None

        def record(target, folder, *args, **kwargs):
            # The figures go into the stage's final folder, known at start().
            self._pending = (
                lambda final: writer(target, final, *args, **kwargs),
                "figures",
            )

        return record

    def later(self, job) -> None:
        """Record a whole job (a callable without arguments) for :meth:`start`: a stage's
        result files and figures, written in the child while this process goes on."""
        self._pending = (lambda final: job(), "writing")

    def start(self, stage: str, folder: Path) -> None:
        """Run the recorded writer of ``stage`` into ``folder`` (its final figures folder),
        or the recorded job (:meth:`later`)."""
        pending, self._pending = self._pending, None
        if pending is None:
            return
        call, what = pending
        job = functools.partial(call, folder)
        if self._ctx is None:
            try:
                job()
            except Exception as exc:
                self.failures[stage] = failure_text(exc)
            return
        while len(busy := [p.sentinel for p in self._busy()]) >= self._slots:
            multiprocessing.connection.wait(busy)
        sys.stdout.flush()  # the child must not write the parent's buffers again
        sys.stderr.flush()
        recv, send = self._ctx.Pipe(duplex=False)
        if not compiling_in_background():
            self.open()
        gate = self._gate
        proc = self._ctx.Process(target=_draw, args=(send, job, gate), daemon=True)
        proc.start()
        send.close()
        self._jobs.append((stage, proc, recv, what))
        if gate is not None:
            self._gated.add(proc)

    def _busy(self) -> list:
        """The children that take a slot: those running, not those started behind the gate
        (they wait for the compile, and no stage waits for them)."""
        return [p for _, p, _, _ in self._jobs if p.is_alive() and p not in self._gated]

    def hold(self) -> None:
        """The forward kernels compile in the background: hold the figures started from now
        on until :meth:`yield_core` (nothing without fork or without a compile child)."""
        if self._ctx is not None and compiling_in_background():
            try:
                self._gate = self._ctx.Semaphore(0)
            except (ImportError, OSError):  # no working POSIX semaphores: figures as usual
                self._gate = None

    def yield_core(self) -> None:
        """This process is to wait for the compile: one held figure at a time may draw."""
        if self._gate is not None and not self._yielded:
            self._yielded = True
            self._gate.release()

    def open(self) -> None:
        """The compile has ended: every held figure may draw."""
        gate, self._gate = self._gate, None
        if gate is not None:
            for _ in range(len(self._jobs) + 1):
                gate.release()

    def discard(self) -> None:
        self._pending = None

    def finish(self) -> None:
        """Wait for every child; record the failures."""
        self.open()
        for stage, proc, recv, what in self._jobs:
            message = recv.recv() if recv.poll(None) else ""
            proc.join()
            if not message and proc.exitcode != 0:
                message = f"the {what} process exited with code {proc.exitcode}"
            if message:
                self.failures[stage] = f"{what}: {message}"
            recv.close()
        self._jobs = []

    def stop(self) -> None:
        """End the children still running (after an interruption)."""
        self.open()
        for _, proc, recv, _ in self._jobs:
            if proc.is_alive():
                proc.terminate()
            proc.join()
            recv.close()
        self._jobs = []


def _run_stages(tmp: Path, scenarios: dict, figures: dict, progress, report):
    runs: dict[str, ScenarioRun] = {}
    study = None
    stages = []
    reuse = {"case2": "case1", "case3": "case1-stable"}
    drawing = _Figures()
    forward = [scenarios[f] for f, _ in STAGES if scenarios[f].forward_enabled]
    if forward:
        # Compile the forward kernels beside the stages that do not need them (a child
        # process; after installation only, since it merely loads a warm cache).
        compile_kernels_in_background(build(forward[0])[0])
        drawing.hold()
    try:
        for folder, _ in STAGES:
            scenario = scenarios[folder]
            if not compiling_in_background():
                drawing.open()
            elif scenario.forward_enabled:
                drawing.yield_core()  # this stage waits for the compile
            if progress is not None:
                progress(f"{folder}: running at {scenario.motion.rate_hz:g} Hz")
            t0 = time.perf_counter()
            try:
                if folder == "qstudy":
                    model, motion, external = build(scenario)
                    study = qstudy_mod.qstudy(model, motion, external_moment_T=external)
                    qstudy_mod.write_qstudy(
                        study, scenario, tmp / folder, figures=drawing.defer(figures["qstudy"])
                    )
                    problem = (
                        "" if study.plain.feasible else "some unconstrained frames are not optimal"
                    )
                else:
                    source = runs.get(reuse.get(folder, ""))
                    ff = (
                        source.result
                        if source is not None and same_feedforward(source.scenario, scenario)
                        else None
                    )
                    run = run_scenario(scenario, feedforward=ff, report=report)
                    runs[folder] = run
                    if folder in ("case1", "case1-stable"):
                        write_run(
                            run.result,
                            scenario,
                            tmp / folder,
                            figures=drawing.defer(figures["run"]),
                            forward=run.forward,
                        )
                    else:
                        # After the stages that wait for the kernels nothing is left to draw
                        # beside them: the result files are written with the figures, in the
                        # figure child, while this process computes the next stage.
                        drawing.later(
                            functools.partial(
                                write_run,
                                run.result,
                                scenario,
                                tmp / folder,
                                figures=figures["forward"],
                                forward=run.forward,
                            )
                        )
                    problem = _problem(run)
                drawing.start(folder, tmp / folder / "figures")
            except Exception as exc:  # a failed stage is reported; the others still run
                drawing.discard()
                problem = failure_text(exc)
            stages.append(
                StageOutcome(
                    folder,
                    not problem,
                    problem or "ok",
                    time.perf_counter() - t0,
                    scenario.motion.rate_hz,
                )
            )
        drawing.finish()
    finally:
        drawing.stop()
    stages = [
        dataclasses.replace(s, ok=False, message=drawing.failures[s.name])
        if s.name in drawing.failures and s.ok
        else s
        for s in stages
    ]
    return runs, study, tuple(stages)


def reproduce(
    out_dir: str | os.PathLike,
    *,
    overwrite: bool = False,
    rate_hz: float | None = None,
    run_figures: Callable | None = None,
    qstudy_figures: Callable | None = None,
    forward_figures: Callable | None = None,
    progress: Callable[[str], None] | None = None,
    need_bytes: int = 0,
    report: Reporter | None = None,
) -> ReproduceResult:
    """Run every stage of the paper and write ``out_dir`` atomically.

    Parameters
    ----------
    out_dir : folder to create: ``case1/``, ``case1-stable/``, ``qstudy/``, ``case2/``,
        ``case3/`` (result folders as of ``spinestab run`` and ``spinestab qstudy``),
        ``report.md`` and ``summary.json`` (docs/outputs.md).
    overwrite : replace an existing ``out_dir``.
    rate_hz : sample every motion at this rate instead of the scenarios' own (quick checks;
        the q study runs at the smaller of this and :data:`QSTUDY_RATE_HZ`). [Hz]
    run_figures, qstudy_figures, forward_figures : figure writers of a run (passed to
        :func:`spinestab.study.results.write_run`), of the q study (to
        :func:`spinestab.study.qstudy.write_qstudy`) and of a forward run
        (``(forward, folder)``; Cases 2 and 3 get only these, their feed-forward figures
        being those of Case 1); the CLI passes those of :mod:`spinestab.plot`. None: no
        figures.
    progress : called with a one-line message when a stage starts.
    need_bytes : free space the results need [bytes]; less fails before any stage runs.
    report : reporter of the long phases inside the stages (:mod:`spinestab.progress`).

    Returns
    -------
    ReproduceResult
        Its ``stages`` say which stage failed; the folder is written in any case.

    Raises
    ------
    InputError
        ``out_dir`` exists and ``overwrite`` is false, or ``rate_hz`` is out of range.
    """
    started = _dt.datetime.now(_dt.UTC)
    t0 = time.perf_counter()
    out = Path(out_dir)
    scenarios = _scenarios(rate_hz)
    with atomic_directory(out, overwrite=overwrite, need_bytes=need_bytes) as tmp:
        figures = {
            "run": run_figures,
            "qstudy": qstudy_figures,
            "forward": _forward_only(forward_figures),
        }
        runs, study, stages = _run_stages(tmp, scenarios, figures, progress, report)
        quantities = tuple(_quantities(runs, study))
        wall = time.perf_counter() - t0
        result = ReproduceResult(out, stages, quantities, wall)
        summary = summary_dict(result, started)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
        (tmp / "report.md").write_text(report_markdown(result, study), encoding="utf-8")
    return dataclasses.replace(result, wall_time_s=time.perf_counter() - t0)
