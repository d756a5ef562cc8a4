"""Command-line interface: ``spinestab run | reproduce | qstudy | study | check-model |
scenarios | stability-map | --version``.

The CLI only parses arguments, loads the scenario, calls the public API and writes the
results; it holds no physics. It is the only module that prints.

Exit codes: 0 success; 1 a run that completed but has frames not solved to optimality,
or, with the stability constraint, frames INFEASIBLE, EQUALITY_INFEASIBLE or
NOT_CONVERGED (the result folder is still written, ``status.csv`` says which; with
``[optimization] strict = true`` nothing is written), or an unexpected internal error;
2 bad input or usage, reported as one line ``spinestab: error: ...`` on stderr (the
traceback only with ``--debug``). A run whose forward simulation leaves the finite range
also exits with 1 (folder written). ``spinestab reproduce`` exits with 0 when every stage
ran (whatever the numbers), 1 when a stage failed numerically (the report says which).
Ctrl-C (SIGINT) and SIGTERM remove the run's temporary folder and exit with 130 and 143
after one line on stderr; nothing is published (also when the signal's exception met a
finalizer or a weakref callback, where Python drops it: the signal is noted and raised
again before anything is published). ``spinestab study`` keeps the batches
it wrote (its folder is resumable) and says how to continue with ``--resume``; it exits
with 1 when some run is not finite.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import functools
import io
import os
import re
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

# BLAS on one thread unless the environment says otherwise, set before numpy loads it.
# spinestab's matrices are small and its parallelism is its own (numba threads, figure
# processes, study workers): on two cores threaded BLAS gave a chain run the same wall
# time for 30 % more CPU (its threads spin), and with one core taken by another process
# 1.2-1.3 times the wall time. The results do not depend on it (spinestab.blas).
for _blas_threads in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ.setdefault(_blas_threads, "1")
# ruff: noqa: E402  (the imports below come after that setting on purpose)

import numpy as np

from spinestab.conventions import (
    CLINICAL_ANGLE_NAMES,
    CM2_TO_M2,
    MOMENT_CLINICAL_NAMES,
    moment_to_clinical,
)
from spinestab.errors import InputError, OutputError, SpinestabWarning, os_error_text
from spinestab.io.christophy import load_christophy_chain
from spinestab.io.folders import (
    check_output,
    check_output_file,
    clear_signals,
    note_signal,
    published,
    write_files_atomically,
)
from spinestab.io.muscle_table import load_model, muscle_table_text, parse_muscle_table
from spinestab.io.osim import COORDINATE_NAMES as OSIM_COORDINATES
from spinestab.io.osim import write_osim
from spinestab.io.osim_chain import COORDINATE_NAMES as CHAIN_COORDINATES
from spinestab.io.osim_chain import EXPORT_MODES, write_chain_osim
from spinestab.io.osim_import import (
    REPORT_COLUMNS,
    path_moment_arm_errors,
    read_osim_muscles,
    report_rows,
)
from spinestab.mechanics import kinematics
from spinestab.mechanics.model import ModelSpec, build_model
from spinestab.mechanics.muscle import muscle_state
from spinestab.scenario.keys import MAX_BERGMARK_Q, MAX_RATE_HZ, MPA_TO_PA
from spinestab.status import Status
from spinestab.version import __version__

_PROG = "spinestab"
#: Free space a q study and a reproduction need at most (measured: 1.5 MB and 14 MB). [bytes]
_QSTUDY_BYTES = 5_000_000
_REPRODUCE_BYTES = 40_000_000
_CM_PER_M = 100.0  # display only: moment arms are printed in cm


_python_showwarning = warnings.showwarning


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that every ``finally`` and context manager on
    the way out runs (temporary folders are removed)."""


def _unraisable_hook(previous):
    """A ``sys.unraisablehook`` that keeps quiet about a signal's exception Python dropped
    (noted by :func:`_on_signal`, it is raised again before anything is published: no
    traceback for it) and passes everything else to ``previous``."""

    def hook(unraisable):
        if unraisable.exc_type is KeyboardInterrupt:  # (noted again: whoever raised it)
            note_signal(signal.SIGINT)
        elif unraisable.exc_type is Terminated:
            note_signal(signal.SIGTERM)
        else:
            previous(unraisable)

    return hook


def _on_signal(signum, frame):
    # Noted first: raised inside a finalizer or a weakref callback, the exception is dropped
    # by Python, and the publish then raises the signal again (io.folders.note_signal).
    note_signal(signum)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated


class _UsageError(Exception):
    """Raised by the parser instead of exiting, so that main() owns the exit code."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _UsageError(f"{message} (see '{self.prog} --help')")


def _error(message: str) -> None:
    print(f"{_PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """spinestab's own warnings as one line; others in Python's format."""
    if issubclass(category, SpinestabWarning):
        print(f"{_PROG}: warning: {' '.join(str(message).split())}", file=sys.stderr)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


def _parser() -> argparse.ArgumentParser:
    debug = _Parser(add_help=False)
    debug.add_argument(
        "--debug",
        action="store_true",
        default=argparse.SUPPRESS,
        help="show the full traceback on errors",
    )
    p = _Parser(
        prog=_PROG,
        parents=[debug],
        description="3-D trunk movement about L5-S1 with 48 Hill-type muscles and its "
        "stability: inverse dynamics, static optimisation with or without a stability "
        "constraint, the linearised stability analysis, and forward simulation with delayed "
        "spindle reflexes under perturbations; reproduces the paper end to end.",
    )
    p.add_argument("--version", action="version", version=f"{_PROG} {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    run = sub.add_parser(
        "run",
        parents=[debug],
        help="run a scenario and write a result folder",
        description="Run a scenario (a TOML file or a bundled name such as "
        "'case1') and write a self-describing result folder.",
    )
    run.add_argument("scenario", metavar="SCENARIO", help="scenario file or bundled name")
    run.add_argument(
        "--out",
        metavar="DIR",
        type=Path,
        default=None,
        help="output folder (default: out/<scenario name>)",
    )
    run.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    run.add_argument("--no-figures", action="store_true", help="do not write figures/*.png")
    check = sub.add_parser(
        "check-model",
        parents=[debug],
        help="validate a muscle table and print a summary",
        description="Validate a muscle CSV (default: the bundled model) and "
        "print per-muscle data, group totals and the maximum "
        "moments at upright.",
    )
    check.add_argument(
        "file",
        metavar="FILE",
        nargs="?",
        default=None,
        help="muscle CSV (default: the bundled model)",
    )
    sub.add_parser("scenarios", parents=[debug], help="list the bundled scenarios")
    _osim_parsers(sub, debug)
    rep = sub.add_parser(
        "reproduce",
        parents=[debug],
        help="run the whole paper and write a report next to its numbers",
        description="Run Case 1 without and with the stability constraint, "
        "the q study (Table II, Fig. 8), Case 2 (gain sweep, "
        "Figs. 5-6) and Case 3 (Fig. 7); write every result "
        "folder, figure and table, report.md (the paper's numbers "
        "next to ours) and summary.json.",
    )
    rep.add_argument(
        "--out",
        metavar="DIR",
        type=Path,
        default=Path("out") / "reproduce",
        help="output folder (default: out/reproduce)",
    )
    rep.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    rep.add_argument(
        "--rate-hz",
        metavar="HZ",
        type=float,
        default=None,
        help="sample every motion at this rate instead of the scenarios' own "
        "(quick checks; the numbers then differ from the full run)",
    )
    rep.add_argument("--no-figures", action="store_true", help="do not write figures")
    qs = sub.add_parser(
        "qstudy",
        parents=[debug],
        help="recompute the paper's q study (Table II, Fig. 8)",
        description="Recompute Table II (max Re eig(A) of the unconstrained "
        "solution with k = q F / L) and the Fig. 8 co-activation "
        "with the stability constraint, for each q, on a scenario's "
        "motion (default: case1). Writes CSV, Markdown and figures.",
    )
    qs.add_argument(
        "scenario",
        metavar="SCENARIO",
        nargs="?",
        default="case1",
        help="scenario file or bundled name (default: case1); its [stability] table is not used",
    )
    qs.add_argument(
        "--out",
        metavar="DIR",
        type=Path,
        default=Path("out") / "qstudy",
        help="output folder (default: out/qstudy)",
    )
    qs.add_argument(
        "--q",
        metavar="Q",
        type=float,
        nargs="+",
        default=None,
        help="Bergmark coefficients (default: the paper's 2 4 5 6 7 8 10)",
    )
    qs.add_argument(
        "--rate-hz",
        metavar="HZ",
        type=float,
        default=None,
        help="resample the scenario's motion at this rate (default: its own)",
    )
    qs.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    qs.add_argument("--no-figures", action="store_true", help="do not write figures/*.png")
    _stability_map_parser(sub, debug)
    _add_study_parser(sub, debug)
    return p


class ProgressBar:
    """A one-line text progress bar on stderr, ``progress(done, total)``-compatible.

    Redrawn only when the shown percentage changes; a newline ends it at 100 %.
    """

    def __init__(self, label: str, width: int = 30, stream=None):
        self.label, self.width, self.stream = label, width, stream
        self._shown = -1

    def __call__(self, done: int, total: int) -> None:
        stream = self.stream or sys.stderr
        pct = 100 if total <= 0 else min(100, int(100 * done / total))
        if pct == self._shown:
            return
        self._shown = pct
        filled = self.width * pct // 100
        stream.write(f"\r  {self.label} [{'#' * filled}{' ' * (self.width - filled)}] {pct:3d} %")
        if pct == 100:
            stream.write("\n")
        stream.flush()


class PhaseReporter:
    """Progress of a command's phases on stderr (a :data:`spinestab.progress.Reporter`).

    A phase that counts its steps (the sweep) draws a :class:`ProgressBar` on a terminal.
    Any phase still running after ``after_s`` seconds is announced with one line, on a
    terminal or in a log, so that a long silence always has a name; short phases print
    nothing.
    """

    def __init__(self, stream=None, *, tty: bool | None = None, after_s: float = 1.0):
        self.stream = stream
        self.tty = (stream or sys.stderr).isatty() if tty is None else tty
        self.after_s = after_s

    def __call__(self, name: str) -> _PhaseLine:
        return _PhaseLine(self, name)


class _PhaseLine:
    def __init__(self, reporter: PhaseReporter, name: str):
        self.name, self.stream = name, reporter.stream or sys.stderr
        self.bar = ProgressBar(name, stream=self.stream) if reporter.tty else None
        self.counting = False
        self.timer = threading.Timer(reporter.after_s, self._announce)
        self.timer.daemon = True
        self.timer.start()

    def _announce(self) -> None:
        if not self.counting:  # a bar already says what is running
            print(f"  {self.name} ...", file=self.stream, flush=True)

    def __call__(self, done: int, total: int) -> None:
        if self.bar is not None:
            self.counting = True
            self.bar(done, total)

    def close(self) -> None:
        self.timer.cancel()


def _plot():
    """The figure module, imported only when figures are drawn (matplotlib is heavy and
    wants a writable configuration folder)."""
    from spinestab import plot

    return plot


def _figures_on_every_core(save: Callable[..., Any]) -> Callable[..., Any]:
    """A figure writer of ``spinestab run`` that draws its figures side by side, one forked
    process per core (:func:`spinestab.forked.run_forked`; the same files)."""
    from spinestab.forked import machine_cores

    return functools.partial(save, processes=machine_cores())


def _run(args) -> int:
    from spinestab.scenario.build import build
    from spinestab.scenario.chain import is_chain_scenario
    from spinestab.scenario.document import load_scenario
    from spinestab.study import reproduce, results

    if is_chain_scenario(args.scenario):
        return _run_chain(args)
    started = _dt.datetime.now(_dt.UTC)
    t0 = time.perf_counter()
    scenario = load_scenario(args.scenario)
    out = args.out if args.out is not None else Path("out") / scenario.name
    built = build(scenario)  # validates the scenario before any work; reused by the run
    model, motion, _ = built
    forward = _forward_setup(scenario, model, motion, args.scenario)  # the same, its runs
    check_output(
        out,
        overwrite=args.overwrite,
        need_bytes=results.estimate_run_bytes(
            scenario, motion.n_frames, model.n_muscles, figures=not args.no_figures
        ),
    )
    report = PhaseReporter()
    run = reproduce.run_scenario(scenario, report=report, built=built, forward=(forward,))
    result = run.result
    n = results.main_solution(result).motion.n_frames
    constrained = scenario.stability.enabled
    if scenario.optimization.strict and not result.feasible:
        print(result.report(), file=sys.stderr)
        _error(
            "strict run stopped: some frames have no feasible activation"
            f"{' under the stability constraint' if constrained else ''}; nothing written"
        )
        return 1
    results.write_run(
        result,
        scenario,
        out,
        overwrite=args.overwrite,
        figures=None if args.no_figures else _figures_on_every_core(_plot().save_figures),
        forward=run.forward,
        started_utc=started,
        report=report,
    )
    summary = "\n".join(results.summary_lines(result, scenario))
    forward = ""
    if run.forward is not None:
        m = results.measures_to_report(run.forward.run.measures())
        forward = (
            f"; forward run: end error {m['end_position_error_deg']:.2f} deg, "
            f"{m['end_velocity_error_deg_per_s']:.2f} deg/s"
            + (f", sweep of {len(run.forward.sweep)} runs" if run.forward.sweep is not None else "")
        )
    if not result.feasible:
        print(result.report(), file=sys.stderr)
        bad = int(np.count_nonzero(~Status.ok_mask(result.status)))
        print(
            f"wrote {out} ({n} frames, {bad} "
            f"{'not stabilised' if constrained else 'not optimal'}; see {out / 'status.csv'})"
        )
        print(summary)
        return 1
    if run.forward is not None and not run.forward.finite:
        _error(
            f"the forward simulation left the finite range (see {out / 'forward'}); "
            "lower the gain or refine the step ([simulation] substeps)"
        )
        return 1
    what = result.report().splitlines()[0] if constrained else "all optimal"
    print(f"wrote {out} ({n} frames, {what}{forward}, {time.perf_counter() - t0:.2f} s)")
    print(summary)
    return 0


def _run_chain(args) -> int:
    """``spinestab run`` on a scenario of the multi-level lumbar chain."""
    from spinestab.scenario.chain import build_chain_task, load_chain_scenario
    from spinestab.study import chain_run

    started = _dt.datetime.now(_dt.UTC)
    t0 = time.perf_counter()
    scenario = load_chain_scenario(args.scenario)
    out = args.out if args.out is not None else Path("out") / scenario.name
    task = build_chain_task(scenario)  # validates the sources and postures before any work
    need = chain_run.estimate_bytes(task, run_files=scenario.sweep.run_files)
    check_output(out, overwrite=args.overwrite, need_bytes=need)
    report = PhaseReporter()
    run = chain_run.run_chain_scenario(scenario, report=report, task=task)
    chain_run.write_chain_run(
        run,
        out,
        overwrite=args.overwrite,
        figures=None if args.no_figures else _figures_on_every_core(_plot().save_chain_figures),
        started_utc=started,
        report=report,
    )
    n = run.task.motion.n_frames
    lines = "\n".join(chain_run.summary_lines(run))
    if not run.feasible:
        print(chain_run.infeasible_report(run), file=sys.stderr)
        print(f"wrote {out} ({n} frames, some infeasible; see {out / 'status.csv'})")
        print(lines)
        return 1
    if not run.finite:
        print(lines)
        _error(
            f"the forward simulation left the finite range (see {out / 'forward'}); "
            "lower the gain or refine the step ([simulation] substeps)"
        )
        return 1
    print(f"wrote {out} ({n} frames, all optimal, {time.perf_counter() - t0:.2f} s)")
    print(lines)
    return 0


def _forward_setup(scenario, model, motion, source):
    """:func:`~spinestab.scenario.build.build_forward`, its input errors naming the
    scenario's file (its reflex and perturbation timing is checked against the model and
    the motion, after the file was read)."""
    from spinestab.scenario.build import build_forward

    return _naming_the_file(source, build_forward, scenario, model, motion)


def _naming_the_file(source, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, its input errors prefixed with the scenario's file (where
    they do not name it already)."""
    from spinestab.scenario.document import scenario_file

    try:
        return fn(*args, **kwargs)
    except InputError as exc:
        path = str(scenario_file(source))
        if str(exc).startswith(path):
            raise
        raise InputError(f"{path}: {exc}") from None


def _check_rate_option(rate_hz: float | None) -> None:
    """``--rate-hz``, named as the user typed it (the scenario's own check would name
    ``motion.rate_hz``)."""
    if rate_hz is not None and not (np.isfinite(rate_hz) and 0 < rate_hz <= MAX_RATE_HZ):
        raise InputError(f"--rate-hz: expected a rate in (0, {MAX_RATE_HZ:g}] Hz, got {rate_hz!r}")


def _reproduce(args) -> int:
    # The forward kernels' module is light to import (the optimisation is not), so the
    # compile child below starts before the rest of spinestab is imported.
    from spinestab.forward.engine import compile_kernels_in_background

    _check_rate_option(args.rate_hz)
    check_output(args.out, overwrite=args.overwrite, need_bytes=_REPRODUCE_BYTES)
    # The forward kernels compile in a child process from here (after installation only; it
    # merely loads a warm cache), beside the import of the plotting and the stages that do
    # not need them; the stages find it running.
    compile_kernels_in_background(load_model())
    from spinestab.study import reproduce

    figures: dict[str, Callable[..., Any]] = (
        {}
        if args.no_figures
        else {
            "run_figures": _plot().save_figures,
            "qstudy_figures": _plot().save_qstudy_figures,
            "forward_figures": _plot().save_forward_figures,
        }
    )
    res = reproduce.reproduce(
        args.out,
        overwrite=args.overwrite,
        rate_hz=args.rate_hz,
        progress=lambda msg: print(f"  {msg}", flush=True),
        need_bytes=_REPRODUCE_BYTES,
        report=PhaseReporter(),
        **figures,
    )
    for s in res.stages:
        if not s.ok:
            _error(f"stage {s.name} failed: {s.message}")
    print(
        f"wrote {args.out} ({len(res.stages)} stages, "
        f"{sum(s.ok for s in res.stages)} ok, {len(res.quantities)} numbers compared, "
        f"{res.wall_time_s:.1f} s; see {args.out / 'report.md'})"
    )
    return 0 if res.ok else 1


def _qstudy(args) -> int:
    from spinestab.scenario.build import build, scenario_loads
    from spinestab.scenario.document import load_scenario, with_motion_rate
    from spinestab.study import qstudy

    started = _dt.datetime.now(_dt.UTC)
    t0 = time.perf_counter()
    scenario = load_scenario(args.scenario)
    if args.rate_hz is not None:
        _check_rate_option(args.rate_hz)
        scenario = with_motion_rate(scenario, args.rate_hz)
    check_output(args.out, overwrite=args.overwrite, need_bytes=_QSTUDY_BYTES)
    q_values = tuple(args.q) if args.q else qstudy.PAPER_Q
    if any(not (np.isfinite(q) and 0 < q <= MAX_BERGMARK_Q) for q in q_values):
        raise InputError(
            f"--q: every Bergmark coefficient must be in (0, {MAX_BERGMARK_Q:g}] (published "
            f"values are 1-50), got {list(q_values)}"
        )
    model, motion, external = build(scenario)
    loads = scenario_loads(scenario, motion)
    study = qstudy.qstudy(
        model,
        motion,
        q_values=q_values,
        external_moment_T=None if loads is not None else external,
        loads=loads,
    )
    qstudy.write_qstudy(
        study,
        scenario,
        args.out,
        overwrite=args.overwrite,
        figures=None if args.no_figures else _plot().save_qstudy_figures,
        started_utc=started,
    )
    print(
        "max Re eig(A) [1/s] of the unconstrained solution, percent of the movement time; "
        "sign patterns (- stable), ours vs paper:"
    )
    for r in qstudy.sign_summary(study):
        if r["reading"] == "time":
            print(
                f"  q = {r['q']:<4g} {'with' if r['geometric'] else 'without'} geometric term: "
                f"{r['pattern']}  paper {r['paper_pattern'] or '-'}"
            )
    # Frames that did not solve are reported, as by run: the plain solution's, then each
    # constrained solution's (its q named).
    failed = 0
    if not study.plain.feasible:
        print(study.plain.report(), file=sys.stderr)
        failed += int(np.count_nonzero(~Status.ok_mask(study.plain.status)))
    for q, res in zip(study.coactivation_q, study.stable):
        bad = int(np.count_nonzero(~res.meets_constraint))
        if bad:
            print(f"q = {q:g}: {res.report()}", file=sys.stderr)
            failed += bad
    print(
        f"wrote {args.out} ({motion.n_frames} frames, {len(q_values)} q values, "
        f"{time.perf_counter() - t0:.1f} s"
        + (f"; {failed} frame solutions not optimal or not stabilised" if failed else "")
        + f"; see {args.out / 'table2.md'} and {args.out / 'status.csv'})"
    )
    return 1 if failed else 0


def _check_model(args) -> int:
    model = load_model(args.file)
    m = model.muscles
    geom = kinematics.muscle_geometry(
        m.origin_S, m.insertion_T, np.zeros((1, 3)), second_derivatives=False
    )
    arms = moment_to_clinical(geom.moment_arm_T[0])  # (m, 3)
    order = [MOMENT_CLINICAL_NAMES.index(c) for c in CLINICAL_ANGLE_NAMES]
    arms = arms[:, order] + 0.0  # flexion, right bend, left rotation [m]
    length = geom.length[0]
    state = muscle_state(
        length,
        np.zeros_like(length),
        f_max=model.f_max,
        optimal_length=m.optimal_length,
        passive_slack_length=m.passive_slack_length,
        params=model.params,
    )
    source = args.file or "bundled model"
    print(
        f"{source}: {m.n} muscles, specific tension "
        f"{model.params.specific_tension / MPA_TO_PA:g} MPa"
    )
    print(
        f"{'name':<12}{'group':<7}{'side':<5}{'PCSA_cm2':>9}{'f_max_N':>9}{'length_m':>10}"
        f"{'arm_flex_cm':>12}{'arm_latR_cm':>12}{'arm_axL_cm':>12}"
    )
    f_max = model.f_max  # computed once: a property over every muscle
    for i, name in enumerate(m.names):
        print(
            f"{name:<12}{m.groups[i]:<7}{m.sides[i]:<5}{m.pcsa[i] / CM2_TO_M2:>9.3f}"
            f"{f_max[i]:>9.1f}{length[i]:>10.4f}"
            + "".join(f"{arms[i, k] * _CM_PER_M:>12.2f}" for k in range(3))
        )
    print()
    print(f"{'group':<7}{'n':>4}{'PCSA_cm2':>10}{'f_max_N':>10}")
    for g in model.group_names:
        mask = model.group_mask(g)
        print(
            f"{g:<7}{int(mask.sum()):>4}{m.pcsa[mask].sum() / CM2_TO_M2:>10.2f}"
            f"{f_max[mask].sum():>10.1f}"
        )
    print()
    print(
        "maximum moments at upright (agonists at full activation with f_L at upright "
        "length and f_V = 1, plus the passive moment of all muscles):"
    )
    active, passive = state.active_per_activation, state.passive
    for label, k, sign in (
        ("flexion", 0, 1.0),
        ("extension", 0, -1.0),
        ("lateral bending (right)", 1, 1.0),
        ("axial rotation (left)", 2, 1.0),
    ):
        r = sign * arms[:, k]
        moment = float(np.sum(np.where(r > 0, r * active, 0.0)) + np.sum(r * passive))
        print(f"  {label:<25}{moment:>9.1f} N·m  ({int(np.sum(r > 0))} muscles)")
    return 0


def _scenarios(args) -> int:
    from spinestab.scenario.chain import is_chain_scenario, load_chain_scenario
    from spinestab.scenario.document import bundled_scenarios, load_scenario

    names = bundled_scenarios()
    width = max(map(len, names), default=0) + 2
    for name in names:
        if is_chain_scenario(name):
            print(f"{name:<{width}}{load_chain_scenario(name).description} [lumbar chain]")
        else:
            print(f"{name:<{width}}{load_scenario(name).description}")
    return 0


def _stability_map_parser(sub, debug) -> None:
    sm = sub.add_parser(
        "stability-map",
        parents=[debug],
        help="delay-aware stability: gain x delay maps and critical gains",
        description="Linearise the closed loop with delayed spindle feedback about the "
        "scenario's feed-forward solution at chosen times, map the rightmost characteristic "
        "root over spindle gain x reflex delay, locate the critical gains against delay and "
        "list the rightmost roots at the scenario's reflex (docs/delay-stability.md). For a "
        "scenario of the lumbar chain, the loop of the chain along its motion, with the "
        "share of each level in the rightmost mode (docs/multilevel.md).",
    )
    sm.add_argument("scenario", metavar="SCENARIO", help="scenario file or bundled name")
    sm.add_argument(
        "--out",
        metavar="DIR",
        type=Path,
        default=None,
        help="output folder (default: out/<scenario name>-stability-map)",
    )
    sm.add_argument(
        "--times",
        metavar="S",
        type=float,
        nargs="+",
        default=None,
        help="times of the motion to analyse [s] (default: its start and a quarter of it)",
    )
    sm.add_argument(
        "--gain-max", metavar="G", type=float, default=2000.0, help="largest gain (default 2000)"
    )
    sm.add_argument(
        "--delay-max-ms",
        metavar="MS",
        type=float,
        default=100.0,
        help="largest delay of the map [ms] (default 100)",
    )
    sm.add_argument(
        "--resolution",
        metavar="N",
        type=int,
        default=None,
        help="values per axis (default 50; 12 for a chain scenario, whose cells cost about "
        "25 ms each with independent levels)",
    )
    sm.add_argument(
        "--rectification",
        metavar="RHO",
        type=float,
        default=0.5,
        help="slope taken of the rectified stretch, 0-1 (default 0.5, the central difference)",
    )
    sm.add_argument(
        "--flexion-deg",
        metavar="DEG",
        type=float,
        nargs="+",
        default=None,
        help="with --lateral-bend-deg: also map static postures (clinical flexion angles)",
    )
    sm.add_argument(
        "--lateral-bend-deg",
        metavar="DEG",
        type=float,
        nargs="+",
        default=None,
        help="right lateral bend angles of the posture map",
    )
    sm.add_argument(
        "--delay-margin-ms",
        metavar="MS",
        type=float,
        default=None,
        help="delay margin of the posture map's least co-activation [ms] (default: the "
        "scenario's largest reflex delay)",
    )
    sm.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    sm.add_argument("--no-figures", action="store_true", help="do not write figures/*.png")


def _check_map_axes(args, resolution: int) -> int:
    """The map options shared by single-joint and chain scenarios; the resolution used."""
    for name, value, low in (
        ("--gain-max", args.gain_max, 0.0),
        ("--delay-max-ms", args.delay_max_ms, 0.0),
    ):
        if not (np.isfinite(value) and value > low):
            raise InputError(f"{name}: must be a finite number > 0, got {value!r}")
    n = resolution if args.resolution is None else args.resolution
    if not 2 <= n <= 400:
        raise InputError(f"--resolution: must be between 2 and 400, got {n}")
    if not (np.isfinite(args.rectification) and 0.0 <= args.rectification <= 1.0):
        raise InputError(f"--rectification: must be in [0, 1], got {args.rectification!r}")
    return n


def _check_posture_options(args) -> float | None:
    """The posture map's options (single-joint and chain scenarios); the delay margin asked
    for [s], or None (the scenario's largest reflex delay)."""
    if (args.flexion_deg is None) != (args.lateral_bend_deg is None):
        raise InputError("--flexion-deg and --lateral-bend-deg: give both or neither")
    for name, values in (
        ("--flexion-deg", args.flexion_deg),
        ("--lateral-bend-deg", args.lateral_bend_deg),
    ):
        if values is not None and not all(np.isfinite(v) and abs(v) <= 90 for v in values):
            raise InputError(f"{name}: angles must be finite, within +-90 deg, got {values}")
    ms = args.delay_margin_ms
    if ms is not None and not (np.isfinite(ms) and ms >= 0):
        raise InputError(f"--delay-margin-ms: must be >= 0, got {ms!r}")
    return None if ms is None else 1e-3 * ms


def _stability_map(args) -> int:
    from spinestab.optimize.static import stable_static_optimization, static_optimization
    from spinestab.progress import phase
    from spinestab.scenario.build import build
    from spinestab.scenario.chain import is_chain_scenario
    from spinestab.scenario.document import load_scenario
    from spinestab.study import stability_map as smap

    if is_chain_scenario(args.scenario):
        return _chain_stability_map(args)
    started = _dt.datetime.now(_dt.UTC)
    t0 = time.perf_counter()
    scenario = load_scenario(args.scenario)
    out = args.out or Path("out") / f"{scenario.name}-stability-map"
    # The folder of a 50 x 50 map at two times is about 0.3 MB with its figures.
    check_output(out, overwrite=args.overwrite, need_bytes=2_000_000)
    n = _check_map_axes(args, 50)
    _check_posture_options(args)
    model, motion, external = build(scenario)
    setup = _forward_setup(scenario, model, motion, args.scenario)
    if scenario.stability.enabled:
        ff = stable_static_optimization(
            model, motion, constraint=scenario.stability.constraint(), external_moment_T=external
        ).stable
    else:
        ff = static_optimization(model, motion, external_moment_T=external)
    t = motion.time
    times = args.times or [float(t[0]), float(t[0] + 0.25 * (t[-1] - t[0]))]
    report = PhaseReporter()
    with phase(report, "stability maps") as step:
        result = smap.stability_map(
            model,
            ff,
            None if setup is None else setup.reflex,
            times=times,
            gains=np.linspace(0.0, args.gain_max, n),
            delays=np.linspace(0.0, 1e-3 * args.delay_max_ms, n),
            critical_delays=smap.CRITICAL_DELAYS[smap.CRITICAL_DELAYS <= 1e-3 * args.delay_max_ms],
            stiffness=scenario.analysis.stiffness_model(),
            rectification=args.rectification,
            progress=step,
        )
    postures = None
    if args.flexion_deg is not None:
        from spinestab.analysis.postures import posture_map

        # The values of [reflex] whether or not the forward run uses them (without the
        # table its defaults, the paper's g = 300).
        reflex = scenario.reflex.gains(model)
        margin = (
            float(np.max(reflex.delay))
            if args.delay_margin_ms is None
            else 1e-3 * args.delay_margin_ms
        )
        with phase(report, "posture map") as step:
            postures = posture_map(
                model,
                np.deg2rad(args.flexion_deg),
                np.deg2rad(args.lateral_bend_deg),
                reflex,
                margin,
                stiffness=scenario.analysis.stiffness_model(),
                rectification=args.rectification,
                external_moment_T=external,
                progress=step,
            )
    smap.write_stability_map(
        result,
        scenario,
        out,
        overwrite=args.overwrite,
        figures=None if args.no_figures else _plot().save_stability_map_figures,
        started_utc=started,
        postures=postures,
        posture_figures=None if args.no_figures else _plot().save_posture_map_figure,
    )
    _print_maps(result, [""] * len(result.times))
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)")
    return _feedforward_exit(result.times, ff.status[result.frames])


def _print_maps(result, notes: list[str]) -> None:
    """Per analysed time: the rightmost root at the scenario's reflex (with ``notes``) and
    the stable gain interval at each critical delay."""
    for tk, r, c, note in zip(result.times, result.roots, result.critical, notes):
        print(
            f"t = {tk:.3g} s: rightmost root at the scenario's reflex {r.rightmost:.4g} 1/s "
            f"(residual {r.residual[0]:.1e}{note}); stable gains by delay:"
        )
        for d, lo, up in zip(c.delay, c.lower, c.upper):
            span = "none" if np.isnan(lo) else f"{lo:.4g} < g < {up:.4g}"
            print(f"  {1e3 * d:5.1f} ms: {span}")


def _feedforward_exit(times, status) -> int:
    """1 (with a message) when the feed-forward is not ok at an analysed time, else 0."""
    unsolved = ~Status.ok_mask(status)
    if np.any(unsolved):
        _error(
            f"the feed-forward solution is not ok at t = {np.asarray(times)[unsolved].tolist()} "
            "s (see 'spinestab run'); the maps there linearise it as it is"
        )
        return 1
    return 0


def _chain_stability_map(args) -> int:
    from spinestab.mechanics.chain import LEVELS
    from spinestab.progress import phase
    from spinestab.scenario.chain import build_chain_task, load_chain_scenario
    from spinestab.study import chain_stability_map as cmap
    from spinestab.study.stability_map import CRITICAL_DELAYS

    started = _dt.datetime.now(_dt.UTC)
    t0 = time.perf_counter()
    scenario = load_chain_scenario(args.scenario)
    margin = _check_posture_options(args)
    out = args.out or Path("out") / f"{scenario.name}-stability-map"
    # A 12 x 12 map at two times is about 0.1 MB with its figures; 400 x 400 about 20 MB.
    check_output(out, overwrite=args.overwrite, need_bytes=25_000_000)
    n = _check_map_axes(args, cmap.DEFAULT_CHAIN_RESOLUTION)
    task = build_chain_task(scenario)
    t = task.motion.time
    times = args.times or [float(t[0]), float(t[0] + 0.25 * (t[-1] - t[0]))]
    delay_max = 1e-3 * args.delay_max_ms
    report = PhaseReporter()
    with phase(report, "chain stability maps") as step:
        result = cmap.chain_map_study(
            scenario,
            task,
            times=times,
            gains=np.linspace(0.0, args.gain_max, n),
            delays=np.linspace(0.0, delay_max, n),
            critical_delays=CRITICAL_DELAYS[CRITICAL_DELAYS <= delay_max],
            rectification=args.rectification,
            progress=step,
        )
    postures = None
    if args.flexion_deg is not None:
        from spinestab.analysis.chain_postures import chain_posture_map

        # The values of [reflex] whether or not the forward run uses them (without the
        # table its defaults, the paper's g = 300), as [delay_coactivation] takes them.
        reflex = scenario.reflex.gains(task.model)
        with phase(report, "chain posture map") as step:
            postures = chain_posture_map(
                task.model,
                np.deg2rad(args.flexion_deg),
                np.deg2rad(args.lateral_bend_deg),
                reflex,
                float(np.max(reflex.delay)) if margin is None else margin,
                bergmark_q=scenario.chain.bergmark_q,
                mode=scenario.chain.mode,
                rectification=args.rectification,
                progress=step,
            )
    cmap.write_chain_stability_map(
        result,
        scenario,
        out,
        overwrite=args.overwrite,
        figures=None if args.no_figures else _plot().save_chain_stability_map_figures,
        started_utc=started,
        postures=postures,
        posture_figures=None if args.no_figures else _plot().save_posture_map_figure,
    )
    notes = [
        f"; largest share {100 * sh.max():.0f} % at {LEVELS[int(np.argmax(sh))]}"
        for sh in result.root_shares[:, 0]
    ]
    _print_maps(result, notes)
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)")
    return _feedforward_exit(result.times, result.feedforward_status)


# --------------------------------------------------------------- OpenSim interoperability


def _osim_parsers(sub, debug) -> None:
    exp = sub.add_parser(
        "export-osim",
        parents=[debug],
        help="write the model as an OpenSim model (.osim)",
        description="Write a muscle table (default: the bundled model) with the default trunk "
        "as an OpenSim 4 model: pelvis welded to ground, trunk on a Z-X-Y CustomJoint "
        "(lumbar_extension, lumbar_bending, lumbar_rotation), every muscle a two-point "
        "RigidTendonMuscle with spinestab's curves (docs/interop.md). With --chain: the "
        "multi-level lumbar chain (docs/multilevel.md), five Z-X-Y CustomJoints L5_S1 ... "
        "L1_L2 (coordinates <joint>_extension, _bending, _rotation), fascicles through their "
        "via points, the discs as SpringGeneralizedForces.",
    )
    source = exp.add_mutually_exclusive_group()
    source.add_argument(
        "--model", metavar="FILE", default=None, help="muscle CSV (default: bundled)"
    )
    source.add_argument(
        "--scenario",
        metavar="SCENARIO",
        default=None,
        help="the model of a scenario (file or bundled name): its muscle table, [trunk] "
        "and [muscle] tables",
    )
    source.add_argument(
        "--chain",
        action="store_true",
        help="the multi-level lumbar chain (Christophy et al. 2012) instead of the single joint",
    )
    exp.add_argument(
        "--chain-mode",
        choices=EXPORT_MODES,
        default=None,
        help="with --chain or a [chain] scenario: independent levels (15 coordinates; default: "
        "the scenario's mode, else independent) or the lumbar rhythm "
        "(coordinate couplers driven by the three L5_S1 coordinates)",
    )
    exp.add_argument("--out", metavar="FILE", type=Path, required=True, help="the .osim to write")
    exp.add_argument("--overwrite", action="store_true", help="replace an existing file")

    imp = sub.add_parser(
        "import-osim",
        parents=[debug],
        help="straight-line muscles from an OpenSim model (.osim) as a muscle CSV",
        description="Reduce every muscle of an OpenSim model (2, 3 or 4) that crosses L5-S1 to the "
        "straight line of its crossing segment, in spinestab's frames (origin at the L5-S1 "
        "joint centre, ground axes at the default pose), with PCSA from the max isometric "
        "force and the optimal and slack lengths; write the muscle CSV and a per-muscle "
        "report of what was simplified (docs/interop.md).",
    )
    imp.add_argument("model", metavar="MODEL", type=Path, help="the .osim file")
    imp.add_argument(
        "--pelvis-bodies", metavar="BODY", nargs="+", required=True, help="pelvis-side bodies"
    )
    imp.add_argument(
        "--joint",
        metavar="NAME",
        default=None,
        help="the L5-S1 joint (default: the only "
        "joint with coordinates from a pelvis body to another body)",
    )
    imp.add_argument(
        "--specific-tension-MPa",
        metavar="MPA",
        type=float,
        default=None,
        help="PCSA = max isometric force / this (default: spinestab's 0.55)",
    )
    imp.add_argument("--out", metavar="FILE", type=Path, required=True, help="muscle CSV to write")
    imp.add_argument(
        "--report",
        metavar="FILE",
        type=Path,
        default=None,
        help="per-muscle report CSV (default: OUT with .report.csv)",
    )
    imp.add_argument("--overwrite", action="store_true", help="replace existing files")


def _is_import_report(path: Path) -> bool:
    """Whether ``path`` starts with the header of :func:`_import_osim`'s report."""
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            first = next(csv.reader(fh), None)
    except (OSError, UnicodeDecodeError):
        return False
    return first == list(REPORT_COLUMNS)


def _import_osim(args) -> int:
    tension = args.specific_tension_MPa
    if tension is not None and not (np.isfinite(tension) and tension > 0):
        raise InputError(f"--specific-tension-MPa must be > 0, got {tension!r}")
    report_path = args.report or args.out.with_name(args.out.stem + ".report.csv")
    check_output_file(args.out, overwrite=args.overwrite, inputs=[args.model])
    check_output_file(report_path, overwrite=args.overwrite, inputs=[args.model], others=[args.out])
    if args.report is None and report_path.exists() and not _is_import_report(report_path):
        # --overwrite names the files the user gave; the default report is not one of them.
        raise InputError(
            f"{str(report_path)!r} (the default --report of --out {str(args.out)!r}) exists "
            "and is not a report spinestab wrote; spinestab does not touch it: pass --report"
        )
    result = read_osim_muscles(
        args.model,
        args.pelvis_bodies,
        joint=args.joint,
        **({} if tension is None else {"specific_tension": tension * 1e6}),
    )
    try:
        model = build_model(ModelSpec(muscles=result.muscles))
    except ValueError as exc:
        raise InputError(f"{args.model}: the imported lines are not a valid model: {exc}") from None
    try:
        errors = path_moment_arm_errors(result)
        measured = f"largest moment-arm error of the reduction {max(errors.values()) * 1e3:.3g} mm"
    except ModuleNotFoundError:
        errors = None
        measured = "moment-arm errors not measured (the opensim package is not installed)"
    text = muscle_table_text(model)
    try:  # what is written must load: the table's physical ranges, not only the model's
        parse_muscle_table(text, args.out)
    except InputError as exc:
        # Named by the muscle (row k of the table is muscle k - 2), not by a line of a
        # table that is not written.
        text_exc = str(exc).removeprefix(f"{args.out}, ")
        found = re.match(r"line (\d+), (.*)", text_exc, re.DOTALL)
        imported = result.muscles.names
        if found and 2 <= int(found.group(1)) < 2 + len(imported):
            row = int(found.group(1)) - 2
            what = f"muscle {imported[row]!r} as a table row: {found.group(2)}"
        else:
            what = text_exc
        raise InputError(
            f"{args.model}: the imported table would not load ({what}); nothing was written"
        ) from None
    buf = io.StringIO(newline="")
    writer = csv.writer(buf)
    writer.writerow(REPORT_COLUMNS)
    writer.writerows(report_rows(result, errors))
    write_files_atomically(
        [(args.out, text.encode("utf-8")), (report_path, buf.getvalue().encode("utf-8"))],
        overwrite=args.overwrite,
    )
    skipped = result.skipped
    wraps = sum(len(r.wrap_objects) for r in result.reports if r.imported)
    print(
        f"wrote {args.out} ({model.n_muscles} muscles crossing {result.joint}; "
        f"{len(skipped)} skipped, {wraps} wrapping surfaces dropped; {measured}) "
        f"and {report_path}"
    )
    if skipped:
        names = ", ".join(r.name for r in skipped[:8])
        print(f"  skipped: {names}{' ...' if len(skipped) > 8 else ''} (reasons in {report_path})")
    return 0


def _export_osim(args) -> int:
    from spinestab.scenario.build import build
    from spinestab.scenario.chain import build_chain_task, is_chain_scenario, load_chain_scenario
    from spinestab.scenario.document import load_scenario

    if (
        args.chain_mode is not None
        and not args.chain
        and not (args.scenario is not None and is_chain_scenario(args.scenario))
    ):
        raise InputError(f"--chain-mode {args.chain_mode}: only with --chain or a [chain] scenario")
    chain_scenario = args.scenario is not None and is_chain_scenario(args.scenario)
    if args.chain or chain_scenario:
        if chain_scenario:
            # The scenario's chain (its source files and muscle constants) in its mode.
            scenario = load_chain_scenario(args.scenario)
            chain = build_chain_task(scenario).model
            mode = args.chain_mode or scenario.chain.mode
        else:
            chain = load_christophy_chain().model
            mode = args.chain_mode or "independent"
        check_output_file(args.out, overwrite=args.overwrite, inputs=[args.scenario])
        path = write_chain_osim(chain, args.out, mode=mode, overwrite=args.overwrite)
        print(
            f"wrote {path} (lumbar chain, {mode} mode: {chain.n_muscles} fascicles; "
            f"coordinates {CHAIN_COORDINATES[0]} ... {CHAIN_COORDINATES[-1]} in radians)"
        )
        return 0
    model = build(load_scenario(args.scenario))[0] if args.scenario else load_model(args.model)
    check_output_file(args.out, overwrite=args.overwrite, inputs=[args.model, args.scenario])
    path = write_osim(model, args.out, overwrite=args.overwrite)
    print(
        f"wrote {path} ({model.n_muscles} muscles; coordinates "
        f"{', '.join(OSIM_COORDINATES)} in radians)"
    )
    return 0


# ----------------------------------------------------------------------------- study


def _add_study_parser(sub, debug) -> None:
    st = sub.add_parser(
        "study",
        parents=[debug],
        help="run a parameter study (the [study] design) into a zarr store",
        description="Run the [study] design of a scenario (its [sweep] grid or a Monte-Carlo "
        "sample; of a chain scenario, over the forward run's gain, delay and pulse and the "
        "chain's strength and disc stiffness) on a "
        "Dask cluster, in batches, into DIR/study.zarr, then write "
        "summary.md, summary.csv, sensitivity.csv and figures/. An interrupted study "
        "continues with --resume.",
    )
    st.add_argument("scenario", metavar="SCENARIO", help="scenario file or bundled name")
    st.add_argument(
        "--out",
        metavar="DIR",
        type=Path,
        default=None,
        help="study folder (default: out/<name>-study)",
    )
    st.add_argument(
        "--workers",
        metavar="N",
        type=int,
        default=None,
        help="worker processes of the embedded Dask cluster (default: one per core; "
        "0: run in this process without Dask)",
    )
    where = st.add_mutually_exclusive_group()
    where.add_argument(
        "--scheduler", metavar="ADDRESS", default=None, help="run on an existing Dask scheduler"
    )
    where.add_argument(
        "--scheduler-file", metavar="FILE", default=None, help="the scheduler file of one"
    )
    st.add_argument("--resume", action="store_true", help="continue an interrupted study in DIR")
    st.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a study folder spinestab wrote (a complete one is kept in "
        "DIR/.spinestab-replaced until the new study is complete)",
    )
    st.add_argument("--force", action="store_true", help="allow more runs than the safety limit")
    st.add_argument("--no-figures", action="store_true", help="do not write figures/*.png")


class _StudyBar:
    """One line for the whole study: runs done of total, rate and time left (redrawn on a
    terminal; elsewhere a line at most every 10 % of the runs)."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = time.perf_counter()
        self.start: int | None = None
        self.shown = -1

    def __call__(self, done: int, total: int) -> None:
        if self.start is None:
            self.start, self.t0 = done, time.perf_counter()
        dt = time.perf_counter() - self.t0
        rate = (done - self.start) / dt if dt > 0 else 0.0
        left = (total - done) / rate if rate > 0 else float("nan")
        pct = 100 if total <= 0 else int(100 * done / total)
        if not self.tty and pct // 10 == self.shown // 10 and done < total:
            return
        self.shown = pct
        eta = f"{left:.0f} s left" if np.isfinite(left) else "time left unknown"
        line = f"  study {done}/{total} runs ({pct:3d} %), {rate:.0f} runs/s, {eta}"
        if self.tty:
            self.stream.write(f"\r{line}   " + ("\n" if done >= total else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        pass


def _study_left(left: tuple[str, str], out: Path, scenario) -> str:
    """What a study that ended with an exception left in its folder (``on_stop``'s words)."""
    from spinestab.study.store import MARKER, REPLACED

    what, problem = left
    kept = Path(out) / REPLACED
    if what == "complete":
        return f"the study in {out} had been written (complete) before it"
    if what == "restored":  # the study --overwrite was to replace, put back
        return f"the study in {out} is as it was"
    if what == "back":  # the study in progress it replaced is gone; the kept one is back
        return (
            f"the complete study kept in {kept} is back in {out} (the study in progress "
            "this one replaced is removed)"
        )
    if what == "removed":  # the study removed what it had begun
        return "nothing was kept"
    if what == "stuck":
        return (
            f"the study it replaced could not be put back ({problem}): it is kept, whole, in "
            f"{kept}, beside this study's start without batches; to take it back, remove "
            f"this study's entries from {out} and move those of {kept} up ('--resume' would "
            "run this study and then remove it)"
        )
    if what == "unremoved":
        return (
            f"what it had begun in {out} could not be removed ({problem}): a study in "
            "progress without batches"
        )
    beside = {
        "kept": f" (the study it replaces stays in {kept} until this one is complete)",
        "kept-earlier": f" (the complete study an earlier --overwrite kept stays in {kept} "
        "until this one is complete)",
    }
    return (
        f"the batches written so far are kept in {out}"
        f"{beside[what] if (kept / MARKER).exists() else ''}: "
        f"continue with 'spinestab study {scenario} --out {out} --resume'"
    )


def _study(args) -> int:
    from spinestab.scenario.chain import is_chain_scenario, load_chain_scenario
    from spinestab.scenario.document import load_scenario
    from spinestab.study import engine, summary

    t0 = time.perf_counter()
    report = PhaseReporter()
    if is_chain_scenario(args.scenario):
        chain = load_chain_scenario(args.scenario)
        out = args.out if args.out is not None else Path("out") / f"{chain.name}-study"
        prepare = functools.partial(engine.prepare_chain_study, chain)
    else:
        scenario = load_scenario(args.scenario)
        out = args.out if args.out is not None else Path("out") / f"{scenario.name}-study"
        prepare = functools.partial(engine.prepare_study, scenario)
    # Its checks against the model and the motion, named by the scenario's file.
    prep = _naming_the_file(args.scenario, prepare, force=args.force, report=report)
    name = prep.scenario.name
    bar = _StudyBar()
    design = prep.design
    kind = (
        f"Saltelli design of base sample {design.saltelli_n}" if design.saltelli_n else design.kind
    )
    print(
        f"{name}: {design.n_runs} runs ({kind}, {len(design.names)} "
        f"parameters: {', '.join(design.names)}) in {design.n_batches} batches of "
        f"{design.batch_size}",
        file=sys.stderr,
    )
    digest = None
    stopped: list[tuple[str, str]] = []  # what a study ended by an exception left (run_study)

    def finish(store: Path) -> None:
        nonlocal digest
        digest = summary.summarize(store)
        summary.write_summary(digest, out)
        if not args.no_figures:
            _plot().save_study_figures(digest, out / "figures")

    try:
        outcome = engine.run_study(
            prep,
            out,
            finish=finish,
            workers=args.workers,
            scheduler=args.scheduler,
            scheduler_file=args.scheduler_file,
            resume=args.resume,
            overwrite=args.overwrite,
            # The study's own bar for its runs; its other phases (the kernels' compile
            # after installation) one line each, as before the study.
            report=lambda name: bar if name == "study" else report(name),
            on_stop=lambda what, problem: stopped.append((what, problem)),
            on_dashboard=lambda link: print(
                f"  dashboard: {link}"
                if link
                else "  dashboard: not served (pip install 'spinestab[dashboard]' adds bokeh)",
                file=sys.stderr,
            ),
        )
    except (InputError, OSError) as exc:
        if not stopped:  # the folder as it was: the error says it all
            raise
        # A full disk, a lost cluster, ...: the error, and what the folder holds now.
        text = str(exc) if isinstance(exc, InputError) else os_error_text(exc)
        raise OutputError(f"{text}; {_study_left(stopped[0], out, args.scenario)}") from exc
    except (KeyboardInterrupt, Terminated) as exc:
        if args.debug if hasattr(args, "debug") else False:
            raise
        sig = "SIGINT" if isinstance(exc, KeyboardInterrupt) else "SIGTERM"
        verb = "interrupted" if sig == "SIGINT" else "terminated"
        if not stopped:  # before its folder was claimed, or while (then put back)
            _error(f"{verb} ({sig}) before the study began; nothing was written")
        elif stopped[0][0] in ("kept", "kept-earlier", "complete"):
            _error(f"{verb} ({sig}); {_study_left(stopped[0], out, args.scenario)}")
        else:
            _error(
                f"{verb} ({sig}) before the first batch was written; "
                f"{_study_left(stopped[0], out, args.scenario)}"
            )
        return 130 if sig == "SIGINT" else 143
    if digest is None:  # batches left undone: the summary of those written, as before
        finish(outcome.store)
    assert digest is not None
    print(
        f"wrote {out} ({outcome.n_runs} runs, {digest.n_finite} finite; "
        f"{outcome.batches_run} of {outcome.n_batches} batches run now in "
        f"{outcome.wall_s:.1f} s on {outcome.workers or 'no'} workers; "
        f"{time.perf_counter() - t0:.1f} s in all; see {out / 'summary.md'})"
    )
    return 0 if digest.n_finite == digest.n_runs else 1


_COMMANDS = {
    "run": _run,
    "reproduce": _reproduce,
    "qstudy": _qstudy,
    "check-model": _check_model,
    "scenarios": _scenarios,
    "study": _study,
    "stability-map": _stability_map,
    "export-osim": _export_osim,
    "import-osim": _import_osim,
}


def _stdout_to_devnull() -> None:
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # no file descriptor behind sys.stdout (captured)
        pass


def what_was_published() -> str:
    """What an interrupted command had published, for its message."""
    done = published()
    if not done:
        return "no results were published"
    return f"{', '.join(map(str, done))} had been written (complete) before it"


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``spinestab`` command; returns the exit code."""
    # The handlers first, so that a signal while the arguments are parsed is reported too.
    main_thread = threading.current_thread() is threading.main_thread()
    clear_signals()
    signals = (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.signal(sig, _on_signal) for sig in signals} if main_thread else {}
    hook = sys.unraisablehook
    sys.unraisablehook = _unraisable_hook(hook)
    shown, warnings.showwarning = warnings.showwarning, _show_warning
    debug = "--debug" in (sys.argv[1:] if argv is None else argv)
    try:
        parser = _parser()
        try:
            args = parser.parse_args(argv)
        except _UsageError as exc:
            _error(str(exc))
            return 2
        except SystemExit as exc:  # --help and --version
            return int(exc.code or 0)
        debug = getattr(args, "debug", False)
        return _COMMANDS[args.command](args)
    except KeyboardInterrupt:
        if debug:
            raise
        _error(f"interrupted (SIGINT); {what_was_published()}")
        return 130
    except Terminated:
        if debug:
            raise
        _error(f"terminated (SIGTERM); {what_was_published()}")
        return 143
    except BrokenPipeError:
        # The reader of our standard output left (``| head``): what was written stands, and
        # the exit status is a SIGPIPE's, as for any command of a pipeline; the output
        # still buffered goes nowhere instead of failing again at exit.
        _stdout_to_devnull()
        return 128 + signal.SIGPIPE
    except (InputError, OSError) as exc:
        if debug:
            raise
        _error(str(exc) if isinstance(exc, InputError) else os_error_text(exc))
        return 2
    except Exception as exc:  # anything else is a bug: one line, traceback under --debug
        if debug:
            raise
        _error(
            f"internal error ({type(exc).__name__}: {exc}); rerun with --debug for the traceback"
        )
        return 1
    finally:
        warnings.showwarning = shown
        sys.unraisablehook = hook
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
