"""Figures of a static-optimisation run, in the style of Zeinali-Davarani et al. (2008).

This is the only module that imports matplotlib. It uses the non-interactive Agg canvas and
builds :class:`matplotlib.figure.Figure` objects directly, so no pyplot state is created
or leaked: every function takes result objects and returns a Figure for the caller to
save or close. Angles and moments are plotted with clinical signs from
:mod:`spinestab.conventions` (flexion positive, right bending positive, left axial
rotation positive).

Figures
-------
``kinematics``  Fig. 2: desired position, velocity, acceleration (a) and net moment (b).
``activation``  Fig. 3 a/c: flexor (top) and extensor (bottom) group activations.
``force``       Fig. 4 a/c: total, active and passive muscle force summed over all
                muscles (top) and the active share of the total in percent (bottom).
``joint_load``  L5-S1 compression and shear over time.
``stability``   stability measures over time: max Re eig(A) and lambda_min of the q-form
                stiffness (the energy criterion), unconstrained next to constrained.

For a stability-constrained run (:class:`~spinestab.optimize.static.StableOptimizationResult`)
``activation``, ``force`` and ``joint_load`` show both solutions (paper Fig. 3 a-d,
Fig. 4 a-d) and ``coactivation`` adds the activation the constraint added, by group.
:func:`fig8_figure` and :func:`table2_figure` draw the q study (:mod:`spinestab.study.qstudy`).

A run with a forward simulation (:class:`~spinestab.study.results.ForwardOutput`) adds
``forward`` (errors and feedback activation of the run), with a sweep ``fig5_errors``
(paper Fig. 5: errors over time for each run, mean and final errors against g) and
``fig6_feedback`` (Fig. 6: IL and RA feedback activation for each g), and in a constrained
run ``fig7_case3`` (Fig. 7: feedback activation and errors with and without the
constraint).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Literal, TypeVar

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap, TwoSlopeNorm
from matplotlib.figure import Figure

from spinestab.conventions import (
    CLINICAL_ANGLE_NAMES,
    MOMENT_CLINICAL_NAMES,
    moment_to_clinical,
    to_clinical_deg,
)
from spinestab.forked import run_forked
from spinestab.mechanics import dynamics
from spinestab.mechanics.chain import LEVELS
from spinestab.optimize.static import StableOptimizationResult, StaticOptimizationResult
from spinestab.study.results import (
    ForwardOutput,
    RunResult,
    StabilityAnalysis,
    group_mean_activation,
    measures_to_report,
    stability_analysis,
    sweep_labels,
)

if TYPE_CHECKING:  # types of arguments only: a run's figures do not import every study
    from spinestab.analysis.postures import PostureMap
    from spinestab.forward.simulate import SimulationResult
    from spinestab.forward.sweep import SweepResult
    from spinestab.mechanics.model import Model
    from spinestab.study.chain_run import ChainRun
    from spinestab.study.chain_stability_map import ChainMapStudy
    from spinestab.study.qstudy import QStudyResult
    from spinestab.study.stability_map import StabilityMap
    from spinestab.study.summary import StudySummary

#: Flexor and extensor groups of paper Fig. 3; PL, QL and PS are added to the extensor
#: panel when ``include_minor`` is true.
FLEXOR_GROUPS = ("RA", "EO", "IO")
EXTENSOR_GROUPS = ("LT", "IL", "LD")
MINOR_GROUPS = ("PL", "QL", "PS")

_LABELS = {
    "flexion": "flexion",
    "lateral_bend_right": "lateral bending (right)",
    "axial_rotation_left": "axial rotation (left)",
}
_SIZE = (7.0, 6.0)  # inches; two stacked panels read well at this size
_DPI = 120

#: How panels share an axis (matplotlib's ``sharex``/``sharey`` of ``Figure.subplots``).
_Share = bool | Literal["none", "all", "row", "col"]


def _figure(n_rows: int) -> tuple[Figure, list]:
    fig = Figure(figsize=_SIZE, dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_rows, 1, sharex=True, squeeze=False)[:, 0]
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    return fig, list(axes)


def _grid(
    n_rows: int, n_cols: int, *, sharey: _Share = "row", sharex: _Share = True
) -> tuple[Figure, np.ndarray]:
    """A figure of ``n_rows x n_cols`` panels sharing the time axis (``sharex = "col"``: per
    column); axes (n_rows, n_cols)."""
    fig = Figure(
        figsize=(_SIZE[0] * (1.0 + 0.5 * (n_cols - 1)), _SIZE[1]), dpi=_DPI, layout="constrained"
    )
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_rows, n_cols, sharex=sharex, sharey=sharey, squeeze=False)
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    return fig, axes


def _moving(columns: np.ndarray) -> list[int]:
    """Indices of clinical components that are not identically zero (all if none moves)."""
    idx = [k for k in range(columns.shape[1]) if np.any(np.abs(columns[:, k]) > 1e-12)]
    return idx or list(range(columns.shape[1]))


def kinematics_figure(result: StaticOptimizationResult) -> Figure:
    """Paper Fig. 2: desired angle, rate and acceleration (a), and the net moment (b).

    The net moment is the muscle moment the motion requires, body frame, clinical signs
    (a positive flexion moment is flexor). [N·m]
    """
    m = result.motion
    q, qd, qdd = (to_clinical_deg(x) for x in (m.q, m.qd, m.qdd))
    fig, axes = _figure(4)
    moving = _moving(q)
    for ax, data, label in zip(
        axes[:3], (q, qd, qdd), ("angle [deg]", "rate [deg/s]", "accel. [deg/s²]")
    ):
        for k in moving:
            ax.plot(m.time, data[:, k], label=_LABELS[CLINICAL_ANGLE_NAMES[k]])
        ax.set_ylabel(label)
    axes[0].set_title("(a) desired position, velocity and acceleration")
    axes[0].legend(loc="best", fontsize="small")
    moment = moment_to_clinical(result.frames.required_moment_T)
    for k in _moving(moment):
        axes[3].plot(m.time, moment[:, k], label=_LABELS[MOMENT_CLINICAL_NAMES[k]])
    axes[3].axhline(0.0, color="k", lw=0.5)
    axes[3].set_ylabel("net moment [N·m]")
    axes[3].set_title("(b) net muscle moment (flexor positive)")
    axes[3].legend(loc="best", fontsize="small")
    return fig


def group_activation(model: Model, activation: np.ndarray, group: str) -> np.ndarray:
    """PCSA-weighted mean activation of a group's muscles on both sides, shape (n,). [-]

    ``sum_i PCSA_i a_i / sum_i PCSA_i`` over the muscles of ``group``.
    """
    return group_mean_activation(model, activation, (group,))


def _upright_flexor(model: Model) -> np.ndarray:
    """(m,) bool: muscles whose upright moment arm is flexor (clinical flexion > 0)."""
    from spinestab.mechanics import kinematics

    q0 = np.zeros((1, 3))
    geom = kinematics.muscle_geometry(
        model.muscles.origin_S, model.muscles.insertion_T, q0, second_derivatives=False
    )
    return moment_to_clinical(geom.moment_arm_T[0])[:, 2] > 0


def _portion_mean(model: Model, activation, group: str, mask) -> np.ndarray:
    sel = np.array([g == group for g in model.muscles.groups]) & mask
    w = model.muscles.pcsa[sel]
    return np.asarray(activation)[:, sel] @ w / w.sum()


def _activation_panels(
    top, bottom, model: Model, t, activation, *, include_minor: bool, letters: str, suffix: str = ""
) -> None:
    """Flexor groups on top, extensor groups below. A portion of a flexor group whose upright
    moment arm is extensor (the IO portion the paper also reports, §III) is drawn with the
    extensors, labelled "<group> ext."."""
    present = set(model.group_names)
    flexor = _upright_flexor(model)
    minor = MINOR_GROUPS if include_minor else ()
    for g in FLEXOR_GROUPS + minor:
        in_group = np.array([x == g for x in model.muscles.groups])
        if g in present and g in minor and np.sum(flexor & in_group) * 2 > in_group.sum():
            top.plot(t, 100.0 * group_activation(model, activation, g), label=g, ls="--")
        elif g in present and g in FLEXOR_GROUPS and np.any(flexor & in_group):
            top.plot(t, 100.0 * _portion_mean(model, activation, g, flexor), label=g)
    for g in EXTENSOR_GROUPS + minor:
        in_group = np.array([x == g for x in model.muscles.groups])
        if g in present and (
            g in EXTENSOR_GROUPS or np.sum(flexor & in_group) * 2 <= in_group.sum()
        ):
            bottom.plot(
                t,
                100.0 * group_activation(model, activation, g),
                label=g,
                ls="--" if g in MINOR_GROUPS else "-",
            )
    for g in FLEXOR_GROUPS:
        ext = ~flexor & np.array([x == g for x in model.muscles.groups])
        if g in present and ext.any():
            bottom.plot(
                t, 100.0 * _portion_mean(model, activation, g, ~flexor), label=f"{g} ext.", ls=":"
            )
    for ax, title in (
        (top, f"({letters[0]}) flexors{suffix}"),
        (bottom, f"({letters[1]}) extensors{suffix}"),
    ):
        ax.set_ylabel("activation [%]")
        ax.set_title(title, fontsize="medium")
        if ax.get_lines():
            ax.legend(loc="best", fontsize="small")


def activation_figure(result: StaticOptimizationResult, *, include_minor: bool = True) -> Figure:
    """Paper Fig. 3 a/c: flexor (top) and extensor (bottom) group activations in percent.

    Each curve is the PCSA-weighted mean activation of a group's muscles on both sides;
    in the flexor panel only over the group's lines that flex at upright, the others (IO56)
    drawn dotted with the extensors. Groups missing from the model are skipped. With
    ``include_minor``, PL, QL and PS are drawn dashed in the panel of their upright action
    (PS with the flexors).
    """
    fig, (top, bottom) = _figure(2)
    _activation_panels(
        top,
        bottom,
        result.model,
        result.motion.time,
        result.activation,
        include_minor=include_minor,
        letters="ac",
        suffix=": PCSA-weighted mean activation, both sides",
    )
    return fig


def activation_comparison_figure(
    result: StableOptimizationResult, *, include_minor: bool = True
) -> Figure:
    """Paper Fig. 3 a-d: group activations without (a, c) and with (b, d) the constraint."""
    fig, axes = _grid(2, 2)
    for col, (so, letters, label) in enumerate(
        ((result.plain, "ac", "without"), (result.stable, "bd", "with"))
    ):
        _activation_panels(
            axes[0, col],
            axes[1, col],
            so.model,
            so.motion.time,
            so.activation,
            include_minor=include_minor,
            letters=letters,
            suffix=f", {label} the stability constraint",
        )
    return fig


def _share(so: StaticOptimizationResult) -> np.ndarray:
    """Active force as percent of the total muscle force (NaN where the total is 0)."""
    total, active = so.force.sum(axis=1), so.active_force.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, 100.0 * active / np.where(total > 0, total, 1.0), np.nan)


def _force_panels(top, bottom, so: StaticOptimizationResult, letters: str, suffix: str) -> None:
    t = so.motion.time
    top.plot(t, so.force.sum(axis=1), label="total", color="k")
    top.plot(t, so.active_force.sum(axis=1), label="active")
    top.plot(t, so.passive_force.sum(axis=1), label="passive")
    top.set_ylabel("force [N]")
    top.set_title(f"({letters[0]}) muscle force summed over all muscles{suffix}", fontsize="medium")
    top.legend(loc="best", fontsize="small")
    bottom.plot(t, _share(so), color="C0")
    bottom.set_ylim(-5.0, 105.0)
    bottom.set_ylabel("active share [%]")
    bottom.set_title(f"({letters[1]}) active force as percent of total{suffix}", fontsize="medium")


def force_figure(result: StaticOptimizationResult) -> Figure:
    """Paper Fig. 4 a/c: summed total, active and passive force; active share in percent.

    The share is undefined (not drawn) where the total force is zero.
    """
    fig, (top, bottom) = _figure(2)
    _force_panels(top, bottom, result, "ac", "")
    return fig


def force_comparison_figure(result: StableOptimizationResult) -> Figure:
    """Paper Fig. 4 a-d: summed forces and active share without (a, c) and with (b, d) the
    constraint."""
    fig, axes = _grid(2, 2)
    for col, (so, letters, label) in enumerate(
        ((result.plain, "ac", "without"), (result.stable, "bd", "with"))
    ):
        _force_panels(
            axes[0, col], axes[1, col], so, letters, f",\n{label} the stability constraint"
        )
    return fig


def _joint_load_panels(
    top, bottom, so: StaticOptimizationResult, *, ls: str = "-", label: str = ""
) -> None:
    t, load = so.motion.time, so.joint_load
    top.plot(t, load.compression, color="k", ls=ls, label=label or None)
    bottom.plot(
        t, load.shear_anterior, ls=ls, color="C0", label=f"anterior{label and ', ' + label}"
    )
    bottom.plot(
        t, load.shear_right, ls=ls, color="C1", label=f"lateral (right){label and ', ' + label}"
    )


def _limit_lines(ax, limits) -> None:
    """Dotted lines at the load limits near the data (a limit far above it would squash
    the plot): those below 1.25 times the axis' current top."""
    top = ax.get_ylim()[1]
    for value, label in limits:
        if value <= 1.25 * top:
            ax.axhline(value, color="0.4", ls=":", lw=1.0)
            ax.annotate(
                label,
                (0.01, value),
                xycoords=("axes fraction", "data"),
                va="bottom",
                fontsize="x-small",
                color="0.3",
            )


def _joint_load_labels(top, bottom) -> None:
    _limit_lines(
        top,
        (
            (dynamics.COMPRESSION_ACTION_LIMIT_N, "NIOSH action limit 3.4 kN"),
            (dynamics.COMPRESSION_MAXIMUM_PERMISSIBLE_LIMIT_N, "NIOSH maximum permissible 6.4 kN"),
        ),
    )
    _limit_lines(bottom, ((dynamics.SHEAR_LIMIT_N, "shear limit 1 kN"),))
    top.set_ylabel("compression [N]")
    top.set_title("L5-S1 compression (along the trunk's long axis)")
    bottom.axhline(0.0, color="k", lw=0.5)
    bottom.set_ylabel("shear [N]")
    bottom.set_title("L5-S1 shear (trunk on sacrum)")
    bottom.legend(loc="best", fontsize="small")


def joint_load_figure(result: StaticOptimizationResult) -> Figure:
    """L5-S1 compression (top) and anterior and lateral shear (bottom), trunk axes. [N]"""
    fig, (top, bottom) = _figure(2)
    _joint_load_panels(top, bottom, result)
    _joint_load_labels(top, bottom)
    return fig


def joint_load_comparison_figure(result: StableOptimizationResult) -> Figure:
    """L5-S1 loads with the constraint (solid) and without (dashed). [N]"""
    fig, (top, bottom) = _figure(2)
    _joint_load_panels(top, bottom, result.plain, ls="--", label="without")
    _joint_load_panels(top, bottom, result.stable, label="with")
    _joint_load_labels(top, bottom)
    top.legend(loc="best", fontsize="small", title="stability constraint")
    return fig


def coactivation_figure(result: StableOptimizationResult) -> Figure:
    """Activation added by the stability constraint, PCSA-weighted mean per group. [%]

    Top: flexor groups; bottom: extensor and other groups. Positive where the
    constrained solution activates the group more than the unconstrained one.
    """
    model, t = result.stable.model, result.stable.motion.time
    fig, (top, bottom) = _figure(2)
    for g in model.group_names:
        ax = top if g in FLEXOR_GROUPS else bottom
        ax.plot(
            t,
            100.0 * group_activation(model, result.coactivation, g),
            label=g,
            ls="--" if g in MINOR_GROUPS else "-",
        )
    for ax, what in ((top, "flexors"), (bottom, "extensors and others")):
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel("added activation [%]")
        ax.set_title(
            f"co-activation (with minus without the constraint): {what}", fontsize="medium"
        )
        if ax.get_lines():
            ax.legend(loc="best", fontsize="small", ncol=2)
    return fig


def stability_figure(analysis: StabilityAnalysis) -> Figure:
    """Stability measures over time: max Re eig(A) [1/s] (top), lambda_min of the q-form
    stiffness [N·m/rad] (bottom); the unconstrained solution dashed when there are two."""
    t = analysis.time
    fig, (top, bottom) = _figure(2)
    curves = [(analysis.solution, "-", "with constraint" if analysis.plain is not None else None)]
    if analysis.plain is not None:
        curves.insert(0, (analysis.plain, "--", "without constraint"))
    for lin, ls, label in curves:
        top.plot(t, lin.max_real, ls=ls, color="C3", label=label)
        bottom.plot(t, lin.energy_min_eigenvalue, ls=ls, color="C0", label=label)
    s = analysis.stiffness
    model = (
        f"{s.kind}{f' q = {s.q:g}' if s.kind == 'bergmark' else ''}"
        + (", geometric" if s.geometric else "")
        + (", velocity" if s.velocity else "")
    )
    for ax, ylabel, title in (
        (top, "max Re eig(A) [1/s]", "eigenvalue criterion (stable < 0)"),
        (bottom, "λ_min [N·m/rad]", "energy criterion (stable > 0)"),
    ):
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title}; stiffness: {model}", fontsize="medium")
        if analysis.plain is not None:
            ax.legend(loc="best", fontsize="small")
    return fig


def fig8_figure(study: QStudyResult) -> Figure:
    """Paper Fig. 8: flexor (top) and extensor (bottom) activation without the constraint
    (black, independent of q) and with it for each q of the study. [%]

    Each curve is the PCSA-weighted mean over all muscles of the flexor groups (RA, EO,
    IO) or of the extensor groups (LT, IL, LD).
    """
    plain = study.plain
    t, model = plain.motion.time, plain.model
    fig, (top, bottom) = _figure(2)
    for ax, groups, what in (
        (top, FLEXOR_GROUPS, "flexors"),
        (bottom, EXTENSOR_GROUPS, "extensors"),
    ):
        ax.plot(
            t,
            100.0 * group_mean_activation(model, plain.activation, groups),
            color="k",
            lw=2.0,
            label="without constraint",
        )
        for q, res in zip(study.coactivation_q, study.stable):
            ax.plot(
                t,
                100.0 * group_mean_activation(model, res.stable.activation, groups),
                label=f"with, q = {q:g}",
            )
        ax.set_ylabel("activation [%]")
        ax.set_title(f"{what} ({', '.join(groups)}), PCSA-weighted mean", fontsize="medium")
        ax.legend(loc="best", fontsize="small", ncol=2)
    return fig


def table2_figure(study: QStudyResult) -> Figure:
    """Max Re eig(A) of the unconstrained solution over time for each q, without (top) and
    with (bottom) the geometric term; the paper's Table II values as markers (top). [1/s]"""
    t = study.plain.motion.time
    fig, axes = _figure(2)
    for ax, geometric in zip(axes, (False, True)):
        values = study.max_real_geometric if geometric else study.max_real
        for i, q in enumerate(study.q_values):
            (line,) = ax.plot(t, values[i], label=f"q = {q:g}")
            paper = study.paper_row(q)
            if paper is not None and not geometric:
                ax.plot(t[study.frames("time")], paper, "o", color=line.get_color(), ms=4)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel("max Re eig(A) [1/s]")
        ax.set_title(
            f"unconstrained solution, k = q F / L, {'with' if geometric else 'without'} "
            "the geometric term" + ("" if geometric else " (dots: paper Table II)"),
            fontsize="medium",
        )
        ax.legend(loc="best", fontsize="small", ncol=4)
    return fig


#: File stem -> figure function of a single solution, in the order they are written.
FIGURES: dict[str, Callable[[StaticOptimizationResult], Figure]] = {
    "kinematics": kinematics_figure,
    "activation": activation_figure,
    "force": force_figure,
    "joint_load": joint_load_figure,
}
#: The same for a stability-constrained result (both solutions in one figure).
STABLE_FIGURES: dict[str, Callable[[StableOptimizationResult], Figure]] = {
    "activation": activation_comparison_figure,
    "force": force_comparison_figure,
    "joint_load": joint_load_comparison_figure,
    "coactivation": coactivation_figure,
}


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path)
    return path


_R = TypeVar("_R")


def _make_and_save(make: Callable[[], Figure], path: Path) -> None:
    _save(make(), path)


def _draw(jobs: Mapping[str, Callable[[], Figure]], folder: Path, processes: int) -> list[Path]:
    """``folder/<name>.png`` of each figure ``make()`` of ``jobs``, made and saved one after
    another or, with ``processes`` > 1, side by side in forked children
    (:func:`spinestab.forked.run_forked`: the same files); a figure that fails raises,
    naming it."""
    paths = {name: folder / f"{name}.png" for name in jobs}
    failures = run_forked(
        [functools.partial(_make_and_save, make, paths[name]) for name, make in jobs.items()],
        processes,
    )
    bad = [f"{name}.png: {failure}" for name, failure in zip(jobs, failures) if failure]
    if bad:
        raise RuntimeError("figures not drawn: " + "; ".join(bad))
    return list(paths.values())


def _save_each(
    makers: Mapping[str, Callable[[_R], Figure]], result: _R, folder: Path, processes: int = 1
) -> list[Path]:
    """``folder/<name>.png`` of each figure ``make(result)`` of ``makers`` (:func:`_draw`)."""
    return _draw(
        {name: functools.partial(make, result) for name, make in makers.items()},
        folder,
        processes,
    )


def save_figures(
    result: RunResult,
    folder: str | os.PathLike,
    *,
    analysis: StabilityAnalysis | None = None,
    forward: ForwardOutput | None = None,
    processes: int = 1,
) -> list[Path]:
    """Write the figures of a run as ``folder/<name>.png``; return the paths.

    A plain result gets :data:`FIGURES`, a stability-constrained one ``kinematics`` and
    :data:`STABLE_FIGURES`; both get ``stability`` from ``analysis`` (default:
    :func:`spinestab.study.results.stability_analysis` with curve stiffness and all terms), and
    with ``forward`` those of :func:`save_forward_figures`. ``processes``: figures drawn
    side by side (:func:`_draw`).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    analysis = stability_analysis(result) if analysis is None else analysis
    jobs: dict[str, Callable[[], Figure]]
    if isinstance(result, StableOptimizationResult):
        stable = result
        jobs = {"kinematics": functools.partial(kinematics_figure, stable.stable)}
        jobs.update(
            {name: functools.partial(make, stable) for name, make in STABLE_FIGURES.items()}
        )
    else:
        jobs = {name: functools.partial(make, result) for name, make in FIGURES.items()}
    jobs["stability"] = functools.partial(stability_figure, analysis)
    if forward is not None:
        jobs.update(_forward_jobs(forward))
    return _draw(jobs, folder, processes)


# --------------------------------------------------------------------------- forward runs

#: Groups of paper Fig. 6 (a: an extensor, b: a flexor) and of Fig. 7 a-b.
FIG6_GROUPS = ("IL", "RA")
FIG7_GROUPS = ("LT", "IL", "LD", "RA", "EO", "IO")


def _main_component(*errors: np.ndarray) -> int:
    """Index of the clinical component with the largest error over all runs (flexion in
    a sagittal task)."""
    return int(np.argmax(np.max([np.abs(e).max(axis=0) for e in errors], axis=0)))


#: A sweep with more runs draws their time courses as quantile bands plus a few labelled
#: runs, so that its figures stay readable (and quick) for any number of runs.
MAX_DRAWN_RUNS = 12
#: Labelled runs drawn over the bands of a large sweep (evenly spread over the sweep).
EXAMPLE_RUNS = 5
#: Above this many runs the error-measure panels show markers without connecting lines.
MAX_JOINED_POINTS = 50


def _shown_runs(n: int) -> np.ndarray:
    """Indices of the runs drawn one by one: all of a small sweep, a few of a large one."""
    if n <= MAX_DRAWN_RUNS:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, EXAMPLE_RUNS).round().astype(int))


def _runs_panel(ax, time, values: np.ndarray, labels) -> None:
    """Time courses (runs, n) of a sweep: each run, or bands (range, 10-90 %, median) of
    all runs with a few labelled ones."""
    n = values.shape[0]
    if n > MAX_DRAWN_RUNS:
        lo, p10, med, p90, hi = np.nanquantile(values, [0.0, 0.1, 0.5, 0.9, 1.0], axis=0)
        ax.fill_between(time, lo, hi, color="0.85", lw=0, label=f"all {n} runs")
        ax.fill_between(time, p10, p90, color="0.65", lw=0, label="10-90 %")
        ax.plot(time, med, color="k", lw=1.0, label="median")
    for i in _shown_runs(n):
        ax.plot(time, values[i], lw=1.0 if n > MAX_DRAWN_RUNS else 1.5, label=labels[i])


def _error_panels(pos_ax, vel_ax, time, runs, *, component: int) -> None:
    """Signed error of one clinical component [deg, deg/s] for each (label, e_q, e_qd, ls)."""
    name = _LABELS[CLINICAL_ANGLE_NAMES[component]]
    for label, e_q, e_qd, ls in runs:
        pos_ax.plot(time, to_clinical_deg(e_q)[:, component], ls=ls, label=label)
        vel_ax.plot(time, to_clinical_deg(e_qd)[:, component], ls=ls, label=label)
    for ax, unit in ((pos_ax, "deg"), (vel_ax, "deg/s")):
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(f"{name} error [{unit}]")
        ax.legend(loc="best", fontsize="small", ncol=2)


def _feedback_panel(ax, model, time, feedback, groups, title, ls="-") -> None:
    for g in groups:
        if g in model.group_names:
            ax.plot(time, 100.0 * group_mean_activation(model, feedback, (g,)), ls=ls, label=g)
    ax.set_ylabel("feedback activation [%]")
    ax.set_title(title, fontsize="medium")
    if ax.get_lines():
        # Headroom above the curves for the legend, so it never hides a peak.
        peak = max(float(np.nanmax(line.get_ydata(), initial=0.0)) for line in ax.get_lines())
        ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]), top=1.45 * peak if peak > 0 else 1.0)
        ax.legend(loc="upper left", fontsize="small", ncol=6, columnspacing=1.0)


def forward_figure(sim: SimulationResult) -> Figure:
    """The forward run: position (a) and velocity (b) error, actual minus desired, per
    clinical component [deg, deg/s], and the feedback activation per group (c), the
    PCSA-weighted mean over the group's muscles [%]."""
    fig, axes = _figure(3)
    e_q, e_qd = to_clinical_deg(sim.position_error), to_clinical_deg(sim.velocity_error)
    for k in _moving(e_q):
        label = _LABELS[CLINICAL_ANGLE_NAMES[k]]
        axes[0].plot(sim.time, e_q[:, k], label=label)
        axes[1].plot(sim.time, e_qd[:, k], label=label)
    for ax, unit, letter in ((axes[0], "deg", "a"), (axes[1], "deg/s", "b")):
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(f"error [{unit}]")
        ax.set_title(f"({letter}) actual minus desired", fontsize="medium")
        ax.legend(loc="best", fontsize="small")
    _feedback_panel(
        axes[2],
        sim.model,
        sim.time,
        sim.feedback_activation,
        sim.model.group_names,
        "(c) feedback activation, PCSA-weighted group mean",
    )
    return fig


def _sweep_x(sweep: SweepResult) -> tuple[np.ndarray, str]:
    gain = sweep.parameters["gain"]
    if np.unique(gain).size == len(gain):
        return gain, "spindle gain g"
    return np.arange(len(gain), dtype=float), "run (see sweep.csv)"


def fig5_figure(forward: ForwardOutput) -> Figure:
    """Paper Fig. 5: position (a) and velocity (b) error over time for each sweep run, and
    the mean and final position (c) and velocity (d) error against g [deg, deg/s].

    (a, b) show the clinical component with the largest error, signed; (c, d) the norm of
    the error vector (mean over the samples, and at the last sample)."""
    sw, labels = forward.sweep, forward.sweep_labels
    if sw is None or labels is None or sw.q is None or sw.qd is None:
        raise ValueError("fig5 needs a sweep with its labels and trajectories")
    fig, axes = _grid(2, 2, sharey=False, sharex="col")
    e_q = sw.q - forward.run.desired_q
    e_qd = sw.qd - forward.run.desired_qd
    k = _main_component(*e_q)
    name = _LABELS[CLINICAL_ANGLE_NAMES[k]]
    for ax, err, unit in ((axes[0, 0], e_q, "deg"), (axes[1, 0], e_qd, "deg/s")):
        _runs_panel(ax, sw.time, to_clinical_deg(err)[..., k], labels)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(f"{name} error [{unit}]")
        ax.legend(loc="best", fontsize="small", ncol=2)
    axes[0, 0].set_title("(a) position error", fontsize="medium")
    axes[1, 0].set_title("(b) velocity error", fontsize="medium")
    x, xlabel = _sweep_x(sw)
    m = measures_to_report(sw.measures)
    for ax, what, unit, letter in (
        (axes[0, 1], "position", "deg", "c"),
        (axes[1, 1], "velocity", "deg/s", "d"),
    ):
        suffix = "deg" if unit == "deg" else "deg_per_s"
        many = len(x) > MAX_JOINED_POINTS
        ax.plot(
            x,
            m[f"mean_{what}_error_{suffix}"],
            "o" if many else "o-",
            ms=3 if many else 6,
            label="mean",
        )
        ax.plot(
            x,
            m[f"end_{what}_error_{suffix}"],
            "s" if many else "s--",
            ms=3 if many else 6,
            label="final",
        )
        ax.set_ylabel(f"{what} error [{unit}]")
        ax.set_title(f"({letter}) mean and final {what} error", fontsize="medium")
        ax.legend(loc="best", fontsize="small")
        ax.set_xlabel(xlabel)
    return fig


def fig6_figure(forward: ForwardOutput) -> Figure:
    """Paper Fig. 6: feedback activation of IL (a) and RA (b), PCSA-weighted group mean,
    for each sweep run [%]."""
    sw, labels, feedback = forward.sweep, forward.sweep_labels, forward.sweep_feedback
    if sw is None or labels is None or feedback is None:
        raise ValueError("fig6 needs a sweep with its labels and feedback activation")
    fig, axes = _figure(2)
    time = sw.time
    for ax, g, letter in zip(axes, FIG6_GROUPS, "ab"):
        values = feedback.get(g)
        if values is not None:
            _runs_panel(ax, time, 100.0 * values, labels)
            ax.legend(loc="best", fontsize="small", ncol=2)
        ax.set_ylabel("feedback activation [%]")
        ax.set_title(
            f"({letter}) {g}{'' if values is not None else ' (not in the model)'}",
            fontsize="medium",
        )
    return fig


def fig7_figure(forward: ForwardOutput) -> Figure:
    """Paper Fig. 7: feedback activation with (a) and without (b) the stability
    constraint, per group [%], and the position (c) and velocity (d) errors of both."""
    run, plain = forward.run, forward.plain
    if plain is None:
        raise ValueError("fig7 needs the forward run without the constraint (a constrained run)")
    fig, axes = _grid(2, 2, sharey=False)
    _feedback_panel(
        axes[0, 0],
        run.model,
        run.time,
        run.feedback_activation,
        FIG7_GROUPS,
        "(a) feedback activation, with the constraint",
    )
    _feedback_panel(
        axes[0, 1],
        plain.model,
        plain.time,
        plain.feedback_activation,
        FIG7_GROUPS,
        "(b) feedback activation, without the constraint",
    )
    axes[0, 1].sharey(axes[0, 0])
    k = _main_component(run.position_error, plain.position_error)
    _error_panels(
        axes[1, 0],
        axes[1, 1],
        run.time,
        [
            ("with constraint", run.position_error, run.velocity_error, "-"),
            ("without", plain.position_error, plain.velocity_error, "--"),
        ],
        component=k,
    )
    axes[1, 0].set_title("(c) position error", fontsize="medium")
    axes[1, 1].set_title("(d) velocity error", fontsize="medium")
    return fig


def _forward_jobs(forward: ForwardOutput) -> dict[str, Callable[[], Figure]]:
    jobs: dict[str, Callable[[], Figure]] = {
        "forward": functools.partial(forward_figure, forward.run)
    }
    if forward.sweep is not None:
        jobs["fig5_errors"] = functools.partial(fig5_figure, forward)
        jobs["fig6_feedback"] = functools.partial(fig6_figure, forward)
    if forward.plain is not None:
        jobs["fig7_case3"] = functools.partial(fig7_figure, forward)
    return jobs


def save_forward_figures(
    forward: ForwardOutput, folder: str | os.PathLike, processes: int = 1
) -> list[Path]:
    """Write ``forward.png`` and, as the run has them, ``fig5_errors.png``,
    ``fig6_feedback.png`` and ``fig7_case3.png`` into ``folder`` (``processes``:
    :func:`_draw`)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return _draw(_forward_jobs(forward), folder, processes)


def save_qstudy_figures(study: QStudyResult, folder: str | os.PathLike) -> list[Path]:
    """Write ``fig8.png`` and ``table2.png`` of a q study into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [
        _save(fig8_figure(study), folder / "fig8.png"),
        _save(table2_figure(study), folder / "table2.png"),
    ]


# ------------------------------------------------------------------- delay-aware stability


def _abscissa_panel(fig: Figure, ax, result: StabilityMap | ChainMapStudy, index: int) -> None:
    """The rightmost root's real part over delay x gain at one frame of a map, with the
    stability boundary (the zero contour), the critical gains found by root-finding and the
    scenario's own reflex."""
    alpha = result.abscissa[index]
    d_ms, g = 1e3 * result.delays, result.gains
    lo, hi = float(np.nanmin(alpha)), float(np.nanmax(alpha))
    # Blue stable, red unstable, white at the boundary, whatever the two ranges.
    norm = TwoSlopeNorm(0.0, min(lo, -1e-3), max(hi, 1e-3))
    mesh = ax.pcolormesh(d_ms, g, alpha, cmap="RdBu_r", norm=norm, shading="nearest")
    fig.colorbar(mesh, ax=ax, label="max Re λ [1/s]")
    if np.nanmin(alpha) < 0 < np.nanmax(alpha):
        ax.contour(d_ms, g, alpha, levels=[0.0], colors="k", linewidths=1.2)
    crit = result.critical[index]
    ax.plot(1e3 * crit.delay, crit.lower, "k--", lw=1, label="critical gain (lower)")
    upper = np.where(np.isfinite(crit.upper), crit.upper, np.nan)
    ax.plot(1e3 * crit.delay, upper, "k:", lw=1.5, label="critical gain (upper)")
    if np.isfinite(result.gain_axis):
        delay = float(np.max(result.reflex.delay))
        ax.plot([1e3 * delay], [result.gain_axis], "o", color="gold", mec="k", label="scenario")
    ax.set_ylim(g[0], g[-1])
    ax.set_xlabel("reflex delay [ms]")
    ax.set_ylabel("spindle gain g")
    ax.legend(loc="upper right", fontsize=8)


def stability_map_figure(result: StabilityMap, index: int) -> Figure:
    """Rightmost root's real part over delay x gain at one frame of a stability map
    (:func:`_abscissa_panel`)."""
    fig = Figure(figsize=_SIZE, dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    _abscissa_panel(fig, ax, result, index)
    ax.set_title(
        f"t = {result.times[index]:.3g} s: stable where max Re λ < 0 "
        f"(blue; rectification {result.rectification:g})"
    )
    return fig


def _save_per_time(figure: Callable, result, folder: str | os.PathLike) -> list[Path]:
    """``figure(result, i)`` as ``stability_map_t<ms>.png`` for every time of a map."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [
        _save(figure(result, i), folder / f"stability_map_t{int(round(1e3 * t)):04d}ms.png")
        for i, t in enumerate(result.times)
    ]


def save_stability_map_figures(result: StabilityMap, folder: str | os.PathLike) -> list[Path]:
    """Write ``stability_map_t<ms>.png`` for every frame of a stability map into ``folder``."""
    return _save_per_time(stability_map_figure, result, folder)


def chain_stability_map_figure(result: ChainMapStudy, index: int) -> Figure:
    """The chain's map at one frame: the rightmost root's real part over delay x gain
    (:func:`_abscissa_panel`) and, beside it, the level with the largest share of that
    root's mode in each cell, with the same stability boundary."""
    fig = Figure(figsize=(_SIZE[0] * 1.8, _SIZE[1]), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    left, right = fig.subplots(1, 2, sharey=True)
    _abscissa_panel(fig, left, result, index)
    left.set_title(f"max Re λ (blue: stable; rectification {result.rectification:g})")
    d_ms, g = 1e3 * result.delays, result.gains
    levels = ListedColormap(_level_colours(len(LEVELS)))
    mesh = right.pcolormesh(
        d_ms,
        g,
        result.dominant_level[index],
        cmap=levels,
        vmin=-0.5,
        vmax=len(LEVELS) - 0.5,
        shading="nearest",
    )
    bar = fig.colorbar(mesh, ax=right, ticks=range(len(LEVELS)))
    bar.ax.set_yticklabels(LEVELS)
    alpha = result.abscissa[index]
    if np.nanmin(alpha) < 0 < np.nanmax(alpha):
        right.contour(d_ms, g, alpha, levels=[0.0], colors="k", linewidths=1.2)
    right.set_xlabel("reflex delay [ms]")
    right.set_title("level with the largest share of the rightmost mode")
    fig.suptitle(
        f"lumbar chain ({result.mode}), t = {result.times[index]:.3g} s, "
        f"Bergmark q = {result.bergmark_q:g}"
    )
    return fig


def save_chain_stability_map_figures(
    result: ChainMapStudy, folder: str | os.PathLike
) -> list[Path]:
    """Write ``stability_map_t<ms>.png`` for every frame of a chain map into ``folder``."""
    return _save_per_time(chain_stability_map_figure, result, folder)


def posture_map_figure(pm: PostureMap) -> Figure:
    """Least co-activation (sum a^2) and its L5-S1 compression over flexion x lateral bend,
    without and with the delayed reflex (blank: no activation meets the requirement)."""
    fig = Figure(figsize=(_SIZE[0] * 1.5, _SIZE[1]), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True, sharey=True)
    b, f = np.rad2deg(pm.lateral_bend), np.rad2deg(pm.flexion)
    panels = (
        (pm.open_sum_sq, "least Σa², no reflex"),
        (pm.reflex_sum_sq, "least Σa², delayed reflex"),
        (pm.open_compression, "compression [N], no reflex"),
        (pm.reflex_compression, "compression [N], delayed reflex"),
    )
    for row in range(2):
        pair = [panels[2 * row][0], panels[2 * row + 1][0]]
        finite = np.concatenate([v[np.isfinite(v)] for v in pair])
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        for col in range(2):
            ax, (values, title) = axes[row, col], panels[2 * row + col]
            # One colour scale per row, so that the two columns compare directly.
            mesh = ax.pcolormesh(b, f, values, shading="nearest", cmap="viridis", vmin=lo, vmax=hi)
            fig.colorbar(mesh, ax=ax)
            ax.set_title(title + " (x: not reachable)", fontsize=9)
            for i, j in zip(*np.nonzero(~np.isfinite(values))):
                ax.text(b[j], f[i], "x", ha="center", va="center", color="0.4")
    for ax in axes[-1]:
        ax.set_xlabel("lateral bend (right) [deg]")
    for ax in axes[:, 0]:
        ax.set_ylabel("flexion [deg]")
    fig.suptitle(f"least co-activation for a {1e3 * pm.delay_margin:g} ms delay margin")
    return fig


def save_posture_map_figure(pm: PostureMap, folder: str | os.PathLike) -> list[Path]:
    """Write ``posture_map.png`` into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [_save(posture_map_figure(pm), folder / "posture_map.png")]


# --------------------------------------------------------------------------------------
# Parameter studies (spinestab.study.summary): every figure is drawn from fixed-size
# digests (quantiles, binned counts), so it reads the same at 10^3 and 10^7 runs.
# --------------------------------------------------------------------------------------


def _panels(n: int, *, width: float = 3.4, height: float = 2.6) -> tuple[Figure, list]:
    cols = min(3, n)
    rows = -(-n // cols)
    fig = Figure(figsize=(width * cols, height * rows), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(rows, cols, squeeze=False).flat)
    for ax in axes[n:]:
        ax.set_visible(False)
    for ax in axes[:n]:
        ax.grid(True, alpha=0.3)
    return fig, axes[:n]


def _label(name: str, units: Mapping[str, str]) -> str:
    u = units.get(name, "")
    return f"{name} [{u}]" if u and u != "1" else name


def _shown(summary: StudySummary) -> tuple[str, ...]:
    """The measures a study's figures show (its tables hold them all)."""
    return summary.figure_measures or summary.measures


def study_ecdf_figure(summary: StudySummary) -> Figure:
    """Empirical distribution of each measure over the finite runs."""
    names = [m for m in _shown(summary) if m in summary.ecdf]
    fig, axes = _panels(max(1, len(names)))
    for ax, m in zip(axes, names):
        x, p = summary.ecdf[m]
        ax.plot(x, p, color="k", lw=1.2)
        ax.set_xlabel(_label(m, summary.units), fontsize=8)
        ax.set_ylabel("fraction of runs <=")
    fig.suptitle(f"{summary.scenario}: {summary.n_finite} of {summary.n_runs} runs finite")
    return fig


def study_histogram_figure(summary: StudySummary) -> Figure:
    """Histograms of each measure (fixed bins) over the finite runs."""
    names = [m for m in _shown(summary) if m in summary.histogram]
    fig, axes = _panels(max(1, len(names)))
    for ax, m in zip(axes, names):
        edges, counts = summary.histogram[m]
        ax.stairs(counts, edges, fill=True, color="0.6")
        ax.set_xlabel(_label(m, summary.units), fontsize=8)
        ax.set_ylabel("runs")
    fig.suptitle(summary.scenario)
    return fig


def study_map_figure(summary: StudySummary) -> Figure:
    """The headline measure (the single joint's end position error, the chain's largest
    peak position error of any level) against each parameter: density of runs (log
    colour) and the median per parameter bin."""
    names = list(summary.maps)
    fig, axes = _panels(max(1, len(names)))
    for ax, p in zip(axes, names):
        xe, ye, counts, med = summary.maps[p]
        shown = np.where(counts > 0, counts, np.nan).T
        mesh = ax.pcolormesh(xe, ye, np.log10(shown), cmap="viridis", shading="flat")
        ax.plot(0.5 * (xe[1:] + xe[:-1]), med, color="r", lw=1.2, label="median")
        ax.set_xlabel(_label(p, summary.units), fontsize=8)
        ax.set_ylabel(_label(summary.headline, summary.units), fontsize=8)
        fig.colorbar(mesh, ax=ax, label="log10 runs")
    if names:
        axes[0].legend(fontsize=7)
    fig.suptitle(summary.scenario)
    return fig


def study_sensitivity_figure(summary: StudySummary) -> Figure:
    """Sensitivity of every measure to every parameter: Spearman rank correlation (left) and
    first-order index Var(E[Y | X]) / Var(Y) (right)."""
    shown = _shown(summary)
    cols = [summary.measures.index(m) for m in shown]
    n_p, n_m = len(summary.parameters), len(shown)
    fig = Figure(figsize=(2.2 * n_m + 4.0, 0.4 * n_p + 2.8), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharey=True)
    panels = (
        (summary.rank_correlation[:, cols], "RdBu_r", -1.0, "Spearman rank correlation"),
        (summary.first_order[:, cols], "Greys", 0.0, "first-order index"),
    )
    short = [m.replace("_error", "").replace("_deg", "").replace("_per_s", "/s") for m in shown]
    for ax, (values, cmap, lo, title) in zip(axes, panels):
        mesh = ax.imshow(values, cmap=cmap, vmin=lo, vmax=1.0, aspect="auto")
        ax.set_xticks(range(n_m), short, rotation=40, ha="right", fontsize=8)
        ax.set_yticks(range(n_p), summary.parameters, fontsize=8)
        for i in range(n_p):
            for j in range(n_m):
                v = values[i, j]
                if np.isfinite(v):
                    dark = abs(v) > 0.6
                    ax.text(
                        j,
                        i,
                        f"{v:.2f}",
                        ha="center",
                        va="center",
                        fontsize=6,
                        color="w" if dark else "k",
                    )
        fig.colorbar(mesh, ax=ax, shrink=0.8)
        ax.set_title(title, fontsize=9)
    fig.suptitle(f"{summary.scenario}: sensitivity")
    return fig


def study_sobol_figure(summary: StudySummary) -> Figure:
    """Sobol' first-order (S1) and total (ST) indices of a Saltelli design: one panel per
    measure, one pair of horizontal bars per parameter with its bootstrap confidence
    interval; a measure without indices says why."""
    so = summary.sobol
    assert so is not None
    shown = [m for m in _shown(summary) if m in so.measures]
    n_p, n_m = len(so.parameters), len(shown)
    cols = min(4, n_m)
    rows = -(-n_m // cols)
    fig = Figure(
        figsize=(3.3 * cols + 1.6, (0.24 * n_p + 1.2) * rows + 0.6),
        dpi=_DPI,
        layout="constrained",
    )
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(rows, cols, sharey=True, squeeze=False)).ravel()
    y = np.arange(n_p)
    h = 0.38
    for k, (ax, m) in enumerate(zip(axes, shown)):
        j = so.measures.index(m)
        ax.set_title(m.replace("_error", "").replace("_per_s", "/s"), fontsize=8)
        ax.set_yticks(y, so.parameters, fontsize=7)
        ax.set_ylim(n_p - 0.5, -0.5)
        ax.tick_params(axis="x", labelsize=7)
        if not np.isfinite(so.first[:, j]).any():
            ax.text(
                0.5,
                0.5,
                "not computed:\n" + _wrap(so.notes.get(m, "")),
                ha="center",
                va="center",
                fontsize=6,
                transform=ax.transAxes,
            )
            continue
        for off, (v, lo, hi, colour, label) in zip(
            (-h / 2, h / 2),
            (
                (so.first, so.first_low, so.first_high, "tab:blue", "S1 (first order)"),
                (so.total, so.total_low, so.total_high, "tab:orange", "ST (total)"),
            ),
        ):
            err = np.abs(np.stack([v[:, j] - lo[:, j], hi[:, j] - v[:, j]]))
            ax.barh(
                y + off,
                v[:, j],
                height=h,
                color=colour,
                label=label,
                xerr=err,
                error_kw={"elinewidth": 0.7, "capsize": 1.5},
            )
        ax.axvline(0.0, color="k", lw=0.5)
        ax.grid(axis="x", lw=0.3)
        if k == 0:
            ax.legend(fontsize=6, loc="lower right")
    for ax in axes[n_m:]:
        ax.set_visible(False)
    pct = int(round(100 * so.confidence))
    fig.suptitle(
        f"{summary.scenario}: Sobol' indices, n = {so.n} "
        f"({summary.n_runs} runs), {pct} % bootstrap intervals",
        fontsize=9,
    )
    return fig


def _wrap(text: str, width: int = 38) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width))


def study_grid_figure(summary: StudySummary) -> Figure:
    """The headline measure over a two-parameter grid."""
    assert summary.grid is not None
    (xn, yn), xs, ys, e = summary.grid
    fig = Figure(figsize=_SIZE, dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    mesh = ax.pcolormesh(xs, ys, e, shading="nearest", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label=_label(summary.headline, summary.units))
    ax.set_xlabel(_label(xn, summary.units))
    ax.set_ylabel(_label(yn, summary.units))
    ax.set_title(summary.scenario)
    return fig


def save_study_figures(summary: StudySummary, folder: str | os.PathLike) -> list[Path]:
    """Write the figures of a study into ``folder``: ``ecdf.png``, ``histograms.png``,
    ``end_error_maps.png``, ``sensitivity.png``, for a Saltelli design ``sobol.png`` and,
    for a two-list grid, ``grid.png``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = [
        _save(study_ecdf_figure(summary), folder / "ecdf.png"),
        _save(study_histogram_figure(summary), folder / "histograms.png"),
    ]
    if summary.maps:
        out.append(_save(study_map_figure(summary), folder / "end_error_maps.png"))
    if summary.parameters:
        out.append(_save(study_sensitivity_figure(summary), folder / "sensitivity.png"))
    if summary.sobol is not None:
        out.append(_save(study_sobol_figure(summary), folder / "sobol.png"))
    if summary.grid is not None:
        out.append(_save(study_grid_figure(summary), folder / "grid.png"))
    return out


# --------------------------------------------------------------------------- lumbar chain


def _level_colours(n: int) -> list:
    return [f"C{j}" for j in range(n)]


def chain_loads_figure(run: ChainRun) -> Figure:
    """Per-level compression (top) and anterior shear (bottom) over time, disc frames."""
    t, loads = run.task.motion.time, run.result.loads
    fig, (top, bottom) = _figure(2)
    for j, (level, colour) in enumerate(zip(LEVELS, _level_colours(len(LEVELS)))):
        top.plot(t, loads.compression[:, j], color=colour, label=level)
        bottom.plot(t, loads.shear_anterior[:, j], color=colour, label=level)
    top.set_ylabel("compression [N]")
    bottom.set_ylabel("anterior shear [N]")
    top.set_title(
        f"joint load at every level ({run.result.problems.mode} levels)", fontsize="medium"
    )
    top.legend(loc="best", fontsize="small", ncol=2)
    bottom.axhline(0.0, color="k", lw=0.5)
    return fig


def chain_moments_figure(run: ChainRun) -> Figure:
    """Flexion component of the required muscle moment at every level (top) and the part
    left to passive tissue: the disc moment, plus with the rhythm its residual (bottom)."""
    t, dyn = run.task.motion.time, run.result.problems.dynamics
    k = MOMENT_CLINICAL_NAMES.index("flexion")
    need = moment_to_clinical(dyn.required_muscle)[..., k]
    disc = moment_to_clinical(dyn.passive)[..., k]
    residual = moment_to_clinical(run.result.level_residual)[..., k]
    rhythm = run.result.problems.mode == "rhythm"
    fig, (top, bottom) = _figure(2)
    for j, (level, colour) in enumerate(zip(LEVELS, _level_colours(len(LEVELS)))):
        top.plot(t, need[:, j], color=colour, label=level)
        bottom.plot(t, disc[:, j], color=colour, label=f"{level} disc")
        if rhythm:
            bottom.plot(t, residual[:, j], color=colour, ls="--", label=f"{level} rhythm residual")
    top.set_ylabel("muscle moment, flexion + [N·m]")
    top.set_title("moment the muscles must supply at every level", fontsize="medium")
    bottom.set_ylabel("passive moment, flexion + [N·m]")
    for ax in (top, bottom):
        ax.axhline(0.0, color="k", lw=0.5)
        ax.legend(loc="best", fontsize="x-small", ncol=2)
    return fig


def chain_stability_figure(run: ChainRun) -> Figure:
    """Smallest eigenvalue of the chain's potential Hessian (top), the largest real part of
    the eigenvalues of the state matrix along the motion (middle) and the share of each
    level in the Hessian's weakest mode (bottom)."""
    t, st = run.task.motion.time, run.stiffness
    fig, (top, middle, bottom) = _figure(3)
    top.plot(t, st.min_eigenvalue, color="C0", label="min Σa² recruitment")
    middle.plot(t, run.state_abscissa, color="C0")
    if run.stable is not None:
        top.plot(t, run.stable.min_eigenvalue, color="C3", ls="--", label="stability-constrained")
        top.legend(loc="best", fontsize="small")
        if run.stable_state_abscissa is not None:
            middle.plot(t, run.stable_state_abscissa, color="C3", ls="--")
    for ax in (top, middle):
        ax.axhline(0.0, color="k", lw=0.5)
    top.set_ylabel("λ_min [N·m/rad]")
    top.set_title(
        "energy criterion of the chain (stable > 0), "
        f"Bergmark q = {run.scenario.chain.bergmark_q:g}",
        fontsize="medium",
    )
    middle.set_ylabel("max Re eig(A) [1/s]")
    middle.set_title("state matrix along the motion, no feedback (stable < 0)", fontsize="medium")
    bottom.stackplot(t, 100.0 * st.level_share.T, labels=LEVELS, alpha=0.8)
    bottom.set_ylim(0.0, 100.0)
    bottom.set_ylabel("share of the weakest mode [%]")
    bottom.legend(loc="upper right", fontsize="x-small", ncol=5)
    return fig


def chain_coactivation_figure(run: ChainRun) -> Figure:
    """Smallest Hessian eigenvalue against the uniform activation floor, one curve per
    Bergmark q and posture, the least stabilising floor marked."""
    fig = Figure(figsize=_SIZE, dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.grid(True, alpha=0.3)
    for i, a in enumerate(run.coactivation):
        floors = np.array([100.0 * p.floor for p in a.curve])
        lam = np.array([p.min_eigenvalue for p in a.curve])
        label = f"q = {a.bergmark_q:g}" + (
            f", t = {a.time:.2f} s" if len({c.time for c in run.coactivation}) > 1 else ""
        )
        ax.plot(floors, lam, marker="o", ms=3, color=f"C{i % 10}", label=label)
        if np.isfinite(a.minimum.coactivation) and a.minimum.coactivation > 0:
            ax.plot(
                100.0 * a.minimum.coactivation, a.minimum.min_eigenvalue, "x", color=f"C{i % 10}"
            )
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("uniform activation floor [% of maximum]")
    ax.set_ylabel("λ_min of the potential Hessian [N·m/rad]")
    ax.set_title("stability against co-activation (x: least stabilising floor)", fontsize="medium")
    ax.legend(loc="best", fontsize="small")
    return fig


def chain_forward_figure(run: ChainRun) -> Figure:
    """The forward run: each level's flexion error (top); the mean feedback activation over
    the fascicles and the perturbation's flexion component (bottom, two scales)."""
    sim = run.forward
    assert sim is not None
    t = sim.time
    k = CLINICAL_ANGLE_NAMES.index("flexion")
    fig, (top, bottom) = _figure(2)
    for j, level in enumerate(LEVELS):
        error = to_clinical_deg(sim.position_error[:, 3 * j : 3 * j + 3])[:, k]
        top.plot(t, error, color=f"C{j}", label=level)
    top.axhline(0.0, color="k", lw=0.5)
    top.set_ylabel("flexion error [deg]")
    top.set_title("forward run of the chain: actual minus desired", fontsize="medium")
    top.legend(loc="best", fontsize="small", ncol=2)
    bottom.plot(t, sim.feedback_activation.mean(axis=1), color="C0")
    bottom.set_ylabel("mean feedback activation [-]")
    twin = bottom.twinx()
    pulse = moment_to_clinical(sim.perturbation_moment_S)[:, MOMENT_CLINICAL_NAMES.index("flexion")]
    twin.plot(t, pulse, color="C3", ls="--")
    twin.set_ylabel("perturbation, flexion [N·m]", color="C3")
    return fig


def chain_sweep_figure(run: ChainRun) -> Figure:
    """The sweep of forward runs: every level's peak position error (left) and peak
    compression (right), one row per run (labelled by the parameters that vary; the labels
    are left out above 60 runs, where the rows still read as a map)."""
    sw = run.sweep
    assert sw is not None
    labels = sweep_labels(sw)
    peak = sw.level_measures.in_degrees()["peak_position_error_deg"]
    height = min(max(_SIZE[1], 0.22 * len(sw) + 1.5), 3 * _SIZE[1])
    fig = Figure(figsize=(_SIZE[0] * 1.6, height), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharey=True)
    rows = np.arange(len(sw))
    for ax, values, title, unit in (
        (axes[0], peak, "peak position error", "deg"),
        (axes[1], sw.peak_compression, "peak compression", "N"),
    ):
        mesh = ax.pcolormesh(np.arange(len(LEVELS)), rows, values, shading="nearest")
        fig.colorbar(mesh, ax=ax, label=f"{title} [{unit}]")
        ax.set_xticks(range(len(LEVELS)), LEVELS, fontsize=8)
        ax.set_title(title, fontsize=9)
    axes[0].invert_yaxis()
    if len(sw) <= 60:
        axes[0].set_yticks(rows, labels, fontsize=7)
    else:
        axes[0].set_ylabel("run")
    fig.suptitle(f"{run.scenario.name}: sweep of {len(sw)} forward runs of the chain", fontsize=9)
    return fig


#: How the sweep parameters are shown on the axes of the grid maps: label, factor from SI.
_SWEEP_AXES = {
    "gain": ("spindle gain g [-]", 1.0),
    "delay": ("delay [ms]", 1e3),
    "perturbation_magnitude": ("pulse [N·m]", 1.0),
    "perturbation_onset": ("pulse onset [ms]", 1e3),
    "perturbation_duration": ("pulse duration [ms]", 1e3),
}


def sweep_grid(parameters: dict) -> tuple | None:
    """For a sweep whose runs are a full grid of exactly two varying parameters (each
    combination once): ``((x_name, y_name), xs, ys, rows)`` with the sorted values and
    ``rows`` (ny, nx), the run of each cell; None otherwise."""
    varying = [k for k, v in parameters.items() if np.unique(v).size > 1]
    if len(varying) != 2:
        return None
    xn, yn = varying
    xs, ix = np.unique(parameters[xn], return_inverse=True)
    ys, iy = np.unique(parameters[yn], return_inverse=True)
    if xs.size * ys.size != ix.size:
        return None
    rows = np.full((ys.size, xs.size), -1)
    rows[iy, ix] = np.arange(ix.size)
    if np.any(rows < 0):
        return None
    return (xn, yn), xs, ys, rows


def chain_sweep_grid_figure(run: ChainRun) -> Figure:
    """A two-parameter grid sweep: every level's peak position error (top row) and peak
    compression (bottom row) over the two parameters, one colour scale per row."""
    sw = run.sweep
    assert sw is not None
    grid = sweep_grid(sw.parameters)
    assert grid is not None
    (xn, yn), xs, ys, rows = grid
    peak = sw.level_measures.in_degrees()["peak_position_error_deg"]
    fig = Figure(figsize=(_SIZE[0] * 2.0, _SIZE[1] * 1.1), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(LEVELS), sharex=True, sharey=True)
    (x_label, x_factor), (y_label, y_factor) = _SWEEP_AXES[xn], _SWEEP_AXES[yn]
    for r, (values, label) in enumerate(
        ((peak, "peak position error [deg]"), (sw.peak_compression, "peak compression [N]"))
    ):
        cells = values[rows]  # (ny, nx, 5)
        finite = cells[np.isfinite(cells)]
        lo, hi = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
        for j, level in enumerate(LEVELS):
            ax = axes[r, j]
            mesh = ax.pcolormesh(
                xs * x_factor, ys * y_factor, cells[:, :, j], shading="nearest", vmin=lo, vmax=hi
            )
            ax.set_title(level, fontsize=8)
            if r == 1:
                ax.set_xlabel(x_label, fontsize=8)
        axes[r, 0].set_ylabel(y_label, fontsize=8)
        fig.colorbar(mesh, ax=axes[r, :], label=label, shrink=0.9)
    fig.suptitle(
        f"{run.scenario.name}: {len(sw)} forward runs of the chain over "
        f"{xs.size} × {ys.size} values",
        fontsize=9,
    )
    return fig


def save_chain_figures(run: ChainRun, folder: str | os.PathLike, processes: int = 1) -> list[Path]:
    """The figures of a chain run as ``folder/<name>.png``: ``level_loads``,
    ``level_moments``, ``stability`` and, with a co-activation analysis, ``coactivation``,
    with a forward run ``forward``, with a sweep ``sweep`` and, for a grid of two varying
    parameters, ``sweep_maps`` (``processes``: :func:`_draw`)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    makers: dict[str, Callable[[ChainRun], Figure]] = {
        "level_loads": chain_loads_figure,
        "level_moments": chain_moments_figure,
        "stability": chain_stability_figure,
    }
    if run.coactivation:
        makers["coactivation"] = chain_coactivation_figure
    if run.forward is not None:
        makers["forward"] = chain_forward_figure
    if run.sweep is not None:
        makers["sweep"] = chain_sweep_figure
        if sweep_grid(run.sweep.parameters) is not None:
            makers["sweep_maps"] = chain_sweep_grid_figure
    return _save_each(makers, run, folder, processes)
