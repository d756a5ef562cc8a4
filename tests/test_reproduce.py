"""spinestab reproduce: the whole paper end to end at a coarse rate, report and summary
keys, stage failures, and the feedback recomputed from a sweep's trajectories."""

from __future__ import annotations

import json
import multiprocessing
import re
import time
from pathlib import Path

import numpy as np
import pytest

from spinestab import cli
from spinestab.scenario.document import load_scenario
from spinestab.study import paper, reproduce
from spinestab.study.results import group_mean_activation
from test_config import SMALL_MOTION, needs_bundled, write_scenario

#: Coarse rate of the end-to-end run: 10 ms steps, the 20 ms delay is 2 steps. [Hz]
COARSE_RATE_HZ = 100.0
#: The recomputed feedback and the integrator's agree to rounding (same states, same law).
ATOL_FEEDBACK = 1e-12
DOCS = Path(__file__).parents[1] / "docs" / "outputs.md"
TABLE2_KEY = re.compile(r"^table2\.q[0-9.]+\.(p[0-9.]+|sign_pattern)$")
#: Keys every full run reports (the paper's numbers, NOTES §8).
REQUIRED_KEYS = (
    "case1.peak_force_RA_N",
    "case1.peak_force_RA_time_s",
    "case1.peak_force_LT_N",
    "case1.stable_added_force_LT_start_N",
    "case1.coactivation_IL_start_percent",
    "case1.active_share_start_stable_percent",
    "case1.passive_share_end_percent",
    "case1.compression_peak_acceleration_N",
    "case1.compression_peak_braking_N",
    "case1.shear_peak_acceleration_N",
    "table2.q2.p5",
    "table2.q10.sign_pattern",
    "case2.end_position_error_g0_deg",
    "case2.end_velocity_error_g300_deg_per_s",
    "case2.best_gain",
    "case2.largest_gain_without_overshoot",
    "case3.end_position_error_deg",
    "case3.end_velocity_error_deg_per_s",
    "case3.peak_feedback_IL_ratio",
)


def _run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "rep"
    code = cli.main(["reproduce", "--out", str(out), "--rate-hz", str(COARSE_RATE_HZ)])
    return code, out


@needs_bundled
def test_reproduce_end_to_end_exits_0(coarse):
    code, out = coarse
    assert code == 0
    assert {"case1", "case1-stable", "qstudy", "case2", "case3", "report.md", "summary.json"} <= {
        p.name for p in out.iterdir()
    }
    assert (out / "case2" / "sweep" / "sweep.csv").is_file()
    assert (out / "case3" / "forward" / "plain" / "summary.json").is_file()
    figures = {
        "case1": "force.png",
        "case1-stable": "coactivation.png",
        "qstudy": "fig8.png",
        "case2": "fig5_errors.png",
        "case3": "fig7_case3.png",
    }
    for folder, name in figures.items():
        assert (out / folder / "figures" / name).stat().st_size > 0
    assert (out / "case2" / "figures" / "fig6_feedback.png").is_file()


@needs_bundled
def test_summary_keys_are_documented(coarse):
    _, out = coarse
    summary = json.loads((out / "summary.json").read_text())
    doc = DOCS.read_text(encoding="utf-8")
    assert summary["ok"] is True
    assert set(summary["stages"]) == {"case1", "case1-stable", "qstudy", "case2", "case3"}
    assert all(s["ok"] and s["rate_hz"] == COARSE_RATE_HZ for s in summary["stages"].values())
    values = summary["values"]
    assert set(REQUIRED_KEYS) <= set(values)
    for key, entry in values.items():
        assert TABLE2_KEY.match(key) or f"`{key}`" in doc, f"{key} is not in docs/outputs.md"
        assert set(entry) == {"ours", "paper", "difference", "unit", "description", "note"}
    for key in ("summary.json", "values", "stages"):
        assert key in doc
    e = values["case2.end_position_error_g300_deg"]
    assert e["paper"] == 4.0 and e["difference"] == pytest.approx(e["ours"] - 4.0)
    assert values["table2.q4.sign_pattern"]["paper"] == "+--+---"
    assert values["table2.q2.p5"]["paper"] == 21.33


@needs_bundled
def test_report_puts_the_paper_next_to_ours(coarse):
    _, out = coarse
    report = (out / "report.md").read_text(encoding="utf-8")
    summary = json.loads((out / "summary.json").read_text())
    assert "every stage ran" in report
    for title in ("## Case 1", "## Table II", "## Case 2", "## Case 3"):
        assert title in report
    assert "| quantity | unit | paper | ours | ours − paper | note |" in report
    for key in REQUIRED_KEYS:
        if not key.startswith("table2.q2.p"):
            assert f"`{key}`" in report
    assert "21.33" in report  # the Table II grid, ours (paper)
    ours = summary["values"]["case3.end_position_error_deg"]["ours"]
    assert f"{ours:.2f}" in report


@needs_bundled
@needs_bundled
def test_every_markdown_table_row_has_its_headers_cells(coarse):
    # An unescaped "|" in a cell (e.g. "peak |anterior shear|") would split it in two.
    _, out = coarse
    for name in ("report.md", "qstudy/table2.md"):
        width = None
        for line in (out / name).read_text(encoding="utf-8").splitlines():
            if not line.startswith("|"):
                width = None
                continue
            cells = len(re.split(r"(?<!\\)\|", line.strip())) - 2
            width = cells if width is None else width
            assert cells == width, (name, line)
    assert "peak \\|anterior shear\\|" in (out / "report.md").read_text(encoding="utf-8")


def test_a_failed_stage_exits_1_and_is_reported(tmp_path, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise FloatingPointError("overflow in the q study")

    monkeypatch.setattr(reproduce.qstudy_mod, "qstudy", broken)
    out = tmp_path / "rep"
    code, _, err = _run(capsys, "reproduce", "--out", out, "--rate-hz", 50, "--no-figures")
    assert code == 1
    assert "stage qstudy failed: FloatingPointError: overflow in the q study" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"] is False and summary["stages"]["qstudy"]["ok"] is False
    assert summary["stages"]["case2"]["ok"] is True
    assert not any(k.startswith("table2.") for k in summary["values"])
    assert "FAILED: FloatingPointError" in (out / "report.md").read_text()


def test_a_failed_write_in_the_child_fails_its_stage(tmp_path, capsys, monkeypatch):
    """Cases 2 and 3 write their folders in a forked child: a failure there fails the
    stage, names what failed, and the others are kept."""
    write_run = reproduce.write_run

    def broken(result, scenario, folder, **kwargs):
        if Path(folder).name == "case3":
            raise OSError(28, "No space left on device")
        return write_run(result, scenario, folder, **kwargs)

    monkeypatch.setattr(reproduce, "write_run", broken)
    out = tmp_path / "rep"
    code, _, err = _run(capsys, "reproduce", "--out", out, "--rate-hz", 50, "--no-figures")
    assert code == 1
    assert "stage case3 failed: writing: OSError" in err and "No space left" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stages"]["case3"]["ok"] is False
    assert summary["stages"]["case2"]["ok"] is True
    assert (out / "case2" / "meta.json").is_file()


def test_existing_folder_and_bad_rate_exit_2(tmp_path, capsys):
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "notes.txt").write_text("mine")
    code, _, err = _run(capsys, "reproduce", "--out", tmp_path / "rep", "--overwrite")
    assert code == 2 and "was not written by spinestab" in err
    assert (tmp_path / "rep" / "notes.txt").read_text() == "mine"
    code, _, err = _run(capsys, "reproduce", "--out", tmp_path / "new", "--rate-hz", 0)
    assert code == 2 and "--rate-hz: expected a rate in (0, 100000] Hz" in err
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("row, gain", [(0, 50.0), (1, 400.0)])
def test_sweep_feedback_equals_the_integrators(tmp_path, row, gain):
    """The group feedback a sweep row records equals the one the forward run applied at the
    same gain (substeps 2, delay of 2 samples)."""
    body = (
        SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = 200.0")
        + f"[reflex]\nenabled = true\ngain = {gain}\n[perturbation]\nenabled = true\n"
        "magnitude_Nm = 5.0\n[simulation]\nsubsteps = 2\n[sweep]\ngain = [50.0, 400.0]\n"
    )
    run = reproduce.run_scenario(load_scenario(write_scenario(tmp_path, body)))
    sim = run.forward.run
    assert run.forward.sweep_labels == ("g50", "g400")
    assert np.abs(sim.feedback_activation).max() > 1e-3
    for g in sim.model.group_names:
        np.testing.assert_allclose(
            run.forward.sweep_feedback[g][row],
            group_mean_activation(sim.model, sim.feedback_activation, (g,)),
            atol=ATOL_FEEDBACK,
        )


def _note_drawing(told, folder: Path) -> None:
    """A figure writer that notes that it draws, then waits until it is told to end
    (``told``: the receiving end of a pipe of its own; several processes reading one pipe
    at once can interleave its bytes)."""
    folder.mkdir(parents=True)
    (folder / "drawn.txt").write_text("drawn")
    told.recv()


def _drawing(tmp_path: Path, stages, at_least: int, timeout: float = 30.0) -> int:
    """How many of ``stages`` have started drawing, once at least ``at_least`` have or
    ``timeout`` seconds have passed."""
    end = time.monotonic() + timeout
    while True:
        n = sum((tmp_path / s / "drawn.txt").is_file() for s in stages)
        if n >= at_least or time.monotonic() > end:
            return n
        time.sleep(0.01)


def test_figures_wait_for_the_background_compile_then_draw_one_at_a_time(tmp_path, monkeypatch):
    # While the kernels compile in a child, a figure started during the stages before
    # Case 2 waits (taking no slot) until this process yields its core to wait for the
    # compile; the held figures then draw one at a time, and all of them once the compile
    # has ended. The compile child here is a process that waits until it is told to end.
    from spinestab.forward import engine

    drawing = reproduce._Figures()
    if drawing._ctx is None:
        pytest.skip("without fork the figures are drawn in this process")
    fork = multiprocessing.get_context("fork")
    recv, send = fork.Pipe(duplex=False)
    compiling = fork.Process(target=recv.recv, daemon=True)
    compiling.start()
    monkeypatch.setitem(engine._BACKGROUND, -1, compiling)
    pipes = {s: fork.Pipe(duplex=False) for s in ("one", "two", "three", "after")}
    try:
        drawing.hold()
        for stage in ("one", "two", "three"):
            drawing.defer(_note_drawing)(pipes[stage][0], None)
            drawing.start(stage, tmp_path / stage)
        held = ("one", "two", "three")
        assert drawing._busy() == []  # held: no slot taken
        assert _drawing(tmp_path, held, at_least=1, timeout=0.5) == 0
        drawing.yield_core()
        assert _drawing(tmp_path, held, at_least=1) == 1
        assert _drawing(tmp_path, held, at_least=2, timeout=0.5) == 1  # one at a time
    finally:
        send.send("end")
        compiling.join()
    drawing.defer(_note_drawing)(pipes["after"][0], None)
    drawing.start("after", tmp_path / "after")  # the compile has ended: the gate opens
    assert _drawing(tmp_path, (*held, "after"), at_least=4) == 4
    assert len(drawing._busy()) == 1  # only the one started after the compile takes a slot
    for _, tell in pipes.values():
        tell.send("end")
    drawing.finish()
    assert drawing.failures == {}


def test_quantity_difference():
    q = paper.Quantity("k", "d", "N", 10.0, 12.5)
    assert q.difference == 2.5
    assert paper.Quantity("k", "d", "", "+--", "++-").difference == 1
    assert paper.Quantity("k", "d", "-", None, 0.5).difference is None


def test_same_feedforward():
    c1, c2, c3 = (load_scenario(n) for n in ("case1", "case2", "case3"))
    assert reproduce.same_feedforward(c1, c2)
    assert reproduce.same_feedforward(load_scenario("case1-stable"), c3)
    assert not reproduce.same_feedforward(c1, c3)
