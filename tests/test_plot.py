"""Figures: built from result objects, no pyplot state, files written and non-empty."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from spinestab import plot
from spinestab.conventions import to_clinical_deg
from spinestab.mechanics.stability import StiffnessModel
from spinestab.optimize.static import (
    StabilityConstraint,
    stable_static_optimization,
    static_optimization,
)
from spinestab.scenario.build import build
from spinestab.scenario.document import load_scenario
from spinestab.study import qstudy, results
from test_config import SMALL_MOTION, write_scenario

#: The share curve is computed in float64 from the same sums. [%]
ATOL_SHARE = 1e-9


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plot")
    model, motion, ext = build(load_scenario(write_scenario(folder, SMALL_MOTION)))
    return static_optimization(model, motion, external_moment_T=ext)


@pytest.mark.parametrize("make", list(plot.FIGURES.values()), ids=list(plot.FIGURES))
def test_figure_functions_return_figures_with_data(result, make):
    fig = make(result)
    assert isinstance(fig, Figure)
    lines = [line for ax in fig.axes for line in ax.get_lines()]
    assert lines and all(
        len(line.get_xdata()) == result.motion.n_frames
        for line in lines
        if len(line.get_xdata()) > 2
    )


def test_no_pyplot_state(result):
    for make in plot.FIGURES.values():
        make(result)
    plot.stability_figure(results.stability_analysis(result))
    if "matplotlib.pyplot" in sys.modules:  # another test may have imported it
        assert sys.modules["matplotlib.pyplot"].get_fignums() == []


def test_group_activation_is_pcsa_weighted(result):
    model = result.model
    activation = np.zeros((2, model.n_muscles))
    activation[:, model.muscle_index("LT_r")] = 1.0  # one side of a symmetric pair
    np.testing.assert_allclose(plot.group_activation(model, activation, "LT"), 0.5)
    activation[:, model.muscle_index("RA_l")] = 0.4
    np.testing.assert_allclose(plot.group_activation(model, activation, "RA"), 0.2)


def test_activation_figure_groups(result):
    fig = plot.activation_figure(result)
    top, bottom = fig.axes
    # the small model has no IO, LD, PL, QL or PS: those are skipped
    assert [line.get_label() for line in top.get_lines()] == ["RA", "EO"]
    assert [line.get_label() for line in bottom.get_lines()] == ["LT", "IL"]
    np.testing.assert_allclose(
        top.get_lines()[0].get_ydata(),
        100.0 * plot.group_activation(result.model, result.activation, "RA"),
    )


def test_force_figure_active_share(result):
    fig = plot.force_figure(result)
    total = result.force.sum(axis=1)
    share = fig.axes[1].get_lines()[0].get_ydata()
    ok = total > 0
    np.testing.assert_allclose(
        share[ok], 100.0 * result.active_force.sum(axis=1)[ok] / total[ok], atol=ATOL_SHARE
    )
    assert np.all(np.isnan(share[~ok]))


def test_kinematics_figure_uses_clinical_signs(result):
    fig = plot.kinematics_figure(result)
    angle = fig.axes[0].get_lines()[0]
    assert angle.get_label() == "flexion" and angle.get_ydata()[-1] == pytest.approx(20.0)


def _assert_png(paths):
    for p in paths:
        assert p.is_file() and p.stat().st_size > 1000
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_save_figures_writes_png_files(result, tmp_path):
    paths = plot.save_figures(result, tmp_path / "figures")
    assert [p.name for p in paths] == [f"{name}.png" for name in plot.FIGURES] + ["stability.png"]
    _assert_png(paths)


# --------------------------------------------------------------------------- stability


@pytest.fixture(scope="module")
def stable(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plot_stable")
    model, motion, ext = build(load_scenario(write_scenario(folder, SMALL_MOTION)))
    constraint = StabilityConstraint(
        criterion="eigenvalue", margin=0.0, stiffness=StiffnessModel.paper("bergmark", 10.0)
    )
    return stable_static_optimization(model, motion, constraint=constraint, external_moment_T=ext)


@pytest.mark.parametrize("make", list(plot.STABLE_FIGURES.values()), ids=list(plot.STABLE_FIGURES))
def test_stable_figures_return_figures_with_data(stable, make):
    fig = make(stable)
    lines = [line for ax in fig.axes for line in ax.get_lines() if len(line.get_xdata()) > 2]
    assert lines and all(len(line.get_xdata()) == stable.stable.motion.n_frames for line in lines)


def test_activation_comparison_is_fig3_a_to_d(stable):
    fig = plot.activation_comparison_figure(stable)
    a, b, c, d = fig.axes  # row-major: flexors without, with; extensors without, with
    assert a.get_title().startswith("(a) flexors, without") and b.get_title().startswith(
        "(b) flexors, with"
    )
    assert c.get_title().startswith("(c) extensors") and d.get_title().startswith(
        "(d) extensors, with"
    )
    np.testing.assert_allclose(
        d.get_lines()[0].get_ydata(),
        100.0 * plot.group_activation(stable.stable.model, stable.stable.activation, "LT"),
    )
    np.testing.assert_allclose(
        c.get_lines()[0].get_ydata(),
        100.0 * plot.group_activation(stable.plain.model, stable.plain.activation, "LT"),
    )


def test_force_comparison_active_share_with_constraint(stable):
    fig = plot.force_comparison_figure(stable)
    share = fig.axes[3].get_lines()[0].get_ydata()  # (d): with the constraint
    so = stable.stable
    total = so.force.sum(axis=1)
    np.testing.assert_allclose(share, 100.0 * so.active_force.sum(axis=1) / total, atol=ATOL_SHARE)


def test_coactivation_figure_is_added_group_activation(stable):
    fig = plot.coactivation_figure(stable)
    lt = next(line for ax in fig.axes for line in ax.get_lines() if line.get_label() == "LT")
    np.testing.assert_allclose(
        lt.get_ydata(),
        100.0 * plot.group_activation(stable.stable.model, stable.coactivation, "LT"),
    )


def test_stability_figure_plain_vs_constrained(stable):
    analysis = results.stability_analysis(stable, stable.constraint.stiffness)
    fig = plot.stability_figure(analysis)
    top, bottom = fig.axes
    labels = [line.get_label() for line in top.get_lines()[:2]]
    assert labels == ["without constraint", "with constraint"]
    np.testing.assert_allclose(top.get_lines()[1].get_ydata(), stable.stable_stability.max_real)
    np.testing.assert_allclose(
        bottom.get_lines()[0].get_ydata(), stable.plain_stability.energy_min_eigenvalue
    )


def test_save_figures_of_a_constrained_run(stable, tmp_path):
    paths = plot.save_figures(stable, tmp_path / "figures")
    assert [p.name for p in paths] == [
        "kinematics.png",
        *(f"{n}.png" for n in plot.STABLE_FIGURES),
        "stability.png",
    ]
    _assert_png(paths)


def test_qstudy_figures(result, tmp_path):
    study = qstudy.qstudy(result.model, result.motion, q_values=(4.0, 10.0), coactivation_q=(10.0,))
    fig = plot.fig8_figure(study)
    assert [line.get_label() for line in fig.axes[0].get_lines()] == [
        "without constraint",
        "with, q = 10",
    ]
    fig = plot.table2_figure(study)
    np.testing.assert_allclose(fig.axes[0].get_lines()[0].get_ydata(), study.max_real[0])
    _assert_png(plot.save_qstudy_figures(study, tmp_path / "q"))


# --------------------------------------------------------------------------- forward runs


@pytest.fixture(scope="module")
def forward(tmp_path_factory):
    """A constrained small-model run with the reflex, a pulse and a three-gain sweep."""
    from spinestab.study import reproduce

    folder = tmp_path_factory.mktemp("plot_forward")
    body = (
        SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = 200.0")
        + '[stability]\nenabled = true\nstiffness = "bergmark"\nq = 10.0\n'
        "[reflex]\nenabled = true\ngain = 100.0\n[perturbation]\nenabled = true\n"
        "magnitude_Nm = 5.0\n[sweep]\ngain = [0.0, 100.0, 300.0]\n"
    )
    return reproduce.run_scenario(load_scenario(write_scenario(folder, body))).forward


@pytest.mark.parametrize(
    "make",
    [plot.forward_figure, plot.fig5_figure, plot.fig6_figure, plot.fig7_figure],
    ids=["forward", "fig5", "fig6", "fig7"],
)
def test_forward_figures_return_figures_with_data(forward, make):
    fig = make(forward.run if make is plot.forward_figure else forward)
    assert isinstance(fig, Figure)
    assert any(len(line.get_xdata()) > 2 for ax in fig.axes for line in ax.get_lines())


def test_fig5_plots_the_sweep_errors_against_g(forward):
    fig = plot.fig5_figure(forward)
    a, c, b, d = fig.axes  # row-major: (a) (c) / (b) (d)
    assert [line.get_label() for line in a.get_lines()[:3]] == ["g0", "g100", "g300"]
    final = next(line for line in c.get_lines() if line.get_label() == "final")
    np.testing.assert_allclose(final.get_xdata(), [0.0, 100.0, 300.0])
    np.testing.assert_allclose(
        final.get_ydata(), np.degrees(forward.sweep.measures.end_position_error)
    )
    np.testing.assert_allclose(
        a.get_lines()[1].get_ydata(),
        to_clinical_deg(forward.sweep.q[1] - forward.run.desired_q)[:, 0],
    )


def test_fig6_is_the_group_feedback_of_each_run(forward):
    fig = plot.fig6_figure(forward)
    il = fig.axes[0].get_lines()
    assert len(il) == 3 and fig.axes[0].get_title() == "(a) IL"
    np.testing.assert_allclose(il[2].get_ydata(), 100.0 * forward.sweep_feedback["IL"][2])
    np.testing.assert_allclose(il[0].get_ydata(), 0.0)


def test_fig7_compares_with_and_without_the_constraint(forward):
    fig = plot.fig7_figure(forward)
    a, b, c, d = fig.axes
    il = next(line for line in a.get_lines() if line.get_label() == "IL")
    np.testing.assert_allclose(
        il.get_ydata(),
        100.0 * plot.group_activation(forward.run.model, forward.run.feedback_activation, "IL"),
    )
    assert [line.get_label() for line in c.get_lines()[:2]] == ["with constraint", "without"]


def _legend_hides(ax) -> list[str]:
    box = ax.get_legend().get_window_extent()
    hidden = []
    for line in ax.get_lines():
        xy = ax.transData.transform(np.column_stack([line.get_xdata(), line.get_ydata()]))
        if any(box.contains(x, y) for x, y in xy):
            hidden.append(line.get_label())
    return hidden


def test_feedback_legends_never_hide_a_curve(trunk48):
    # Curves everywhere in the panel (flat at the top and bottom, rising, falling): a legend
    # placed "best" inside the data would cover one (it hid the LT peak of Fig. 7a).
    t = np.linspace(0.0, 1.0, 201)
    shapes = {
        "LT": 0.10 + 0 * t,
        "IL": 0 * t,
        "LD": 0.10 * t,
        "EO": 0.10 * (1 - t),
        "RA": 0.05 + 0 * t,
        "IO": 0.05 + 0.05 * np.sin(6 * t),
    }
    feedback = np.zeros((t.size, trunk48.n_muscles))
    for g, y in shapes.items():
        feedback[:, trunk48.group_mask(g)] = y[:, None]
    fig = Figure(figsize=(6, 3.5))
    ax = fig.add_subplot()
    plot._feedback_panel(ax, trunk48, t, feedback, tuple(shapes), "feedback")
    FigureCanvasAgg(fig).draw()
    assert _legend_hides(ax) == []


def test_fig7_legends_leave_the_curves_visible(forward):
    fig = plot.fig7_figure(forward)
    FigureCanvasAgg(fig).draw()
    for ax in fig.axes[:2]:
        assert _legend_hides(ax) == [], ax.get_title()


def test_save_forward_figures(forward, tmp_path):
    paths = plot.save_forward_figures(forward, tmp_path / "f")
    assert [p.name for p in paths] == [
        "forward.png",
        "fig5_errors.png",
        "fig6_feedback.png",
        "fig7_case3.png",
    ]
    _assert_png(paths)


@pytest.fixture(scope="module")
def large_sweep(tmp_path_factory):
    """The small model with a 40-run gain sweep (more runs than are drawn one by one)."""
    from spinestab.study import reproduce

    folder = tmp_path_factory.mktemp("plot_large_sweep")
    gains = ", ".join(str(10.0 * k) for k in range(40))
    body = (
        SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = 100.0")
        + "[reflex]\nenabled = true\n[perturbation]\nenabled = true\nmagnitude_Nm = 5.0\n"
        f"[sweep]\ngain = [{gains}]\n"
    )
    return reproduce.run_scenario(load_scenario(write_scenario(folder, body))).forward


@pytest.mark.parametrize("make", [plot.fig5_figure, plot.fig6_figure], ids=["fig5", "fig6"])
def test_large_sweeps_draw_bands_and_a_few_labelled_runs(large_sweep, make):
    fig = make(large_sweep)
    panel = fig.axes[0]
    labels = [line.get_label() for line in panel.get_lines()]
    runs = [lab for lab in labels if lab.startswith("g")]
    assert len(runs) == plot.EXAMPLE_RUNS and runs[0] == "g0" and runs[-1] == "g390"
    assert "median" in labels
    assert len(panel.collections) >= 2  # the range and 10-90 % bands
    legend = [t.get_text() for t in panel.get_legend().get_texts()]
    assert "all 40 runs" in legend and len(legend) <= plot.EXAMPLE_RUNS + 3
    FigureCanvasAgg(fig).draw()


def test_a_band_spans_every_run(large_sweep):
    fig = plot.fig6_figure(large_sweep)
    panel = fig.axes[0]
    il = 100.0 * large_sweep.sweep_feedback["IL"]
    band = panel.collections[0].get_paths()[0].vertices[:, 1]
    assert band.max() == pytest.approx(il.max()) and band.min() == pytest.approx(il.min())
