"""``spinestab stability-map`` on a scenario of the lumbar chain: the delay-aware maps along
the motion, checked against the rest loop, the open-loop state matrix and direct root
evaluations; bad input exits 2 with nothing written."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from spinestab import cli
from spinestab.analysis.chain_coactivation import chain_least_coactivation
from spinestab.analysis.chain_loop import chain_delayed_loop, chain_reflex_gains
from spinestab.analysis.coactivation import MARGIN_TOL
from spinestab.analysis.maps import rightmost
from spinestab.analysis.postures import OUTCOMES
from spinestab.analysis.spectrum import rightmost_roots
from spinestab.conventions import from_clinical_deg
from spinestab.mechanics.chain import LEVELS, mode_matrix
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.scenario.chain import build_chain_task, load_chain_scenario

SCENARIO = """
name = "rhythm-map"
[chain]
mode = "rhythm"
[motion]
type = "point_to_point"
target_deg = {{ flexion = 30.0 }}
duration_s = 0.5
rate_hz = 100.0
[reflex]
enabled = true
gain = 300.0
{extra}
"""

UPRIGHT_LEVELS = np.zeros(15)
ARGS = ("--resolution", "3", "--delay-max-ms", "10", "--times", "0", "0.25")


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _rows(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def _scenario(tmp_path: Path, extra: str = "") -> Path:
    p = tmp_path / "rhythm-map.toml"
    p.write_text(SCENARIO.format(extra=extra), encoding="utf-8")
    return p


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    """One run of the command (figures included) and the scenario's task."""
    tmp = tmp_path_factory.mktemp("chain-map")
    s = _scenario(tmp)
    out = tmp / "out"
    assert cli.main(["stability-map", str(s), "--out", str(out), *ARGS]) == 0
    return out, load_chain_scenario(s)


def test_files_and_shapes(mapped):
    out, _ = mapped
    names = {p.name for p in out.iterdir()} - {".spinestab-result.json"}  # the folder marker
    assert names == {
        "scenario.toml", "abscissa_map.csv", "critical_gains.csv", "roots.csv", "meta.json",
        "figures",
    }  # fmt: skip
    figs = sorted(p.name for p in (out / "figures").iterdir())
    assert figs == ["stability_map_t0000ms.png", "stability_map_t0250ms.png"]
    assert all((out / "figures" / f).stat().st_size > 10_000 for f in figs)
    cells = _rows(out / "abscissa_map.csv")
    assert cells["time_s"].size == 2 * 3 * 3
    shares = np.column_stack([cells[f"share_{k.replace('-', '_')}"] for k in LEVELS])
    assert np.allclose(shares.sum(axis=1), 1.0, atol=1e-12)
    assert np.array_equal(cells["share_largest_level"], np.argmax(shares, axis=1))
    assert np.array_equal(cells["stable"], (cells["max_real_per_s"] < 0).astype(float))
    meta = json.loads((out / "meta.json").read_text())
    assert meta["kind"] == "chain" and meta["mode"] == "rhythm"
    assert meta["largest_level_codes"] == list(LEVELS)
    assert meta["gain_axis_of_scenario"] == 300.0
    assert meta["feedforward"] == "min sum a^2" and meta["feedforward_status"] == ["OPTIMAL"] * 2


def test_at_rest_the_roots_are_those_of_the_rest_loop(mapped):
    """t = 0 of a point-to-point motion is at rest: the command's loop along the motion is
    the rest loop of :func:`chain_delayed_loop` (another code path), at the scenario's
    reflex; the rhythm's upright root of docs/multilevel.md."""
    out, scenario = mapped
    task = build_chain_task(scenario)
    ff = chain_static_optimization(task.model, task.q[:1], mode="rhythm")
    assert task.forward is not None and task.forward.reflex is not None
    loop = chain_delayed_loop(
        task.model, task.q[:1], ff.activation, task.forward.reflex, bergmark_q=10.0, mode="rhythm"
    )
    ref = rightmost_roots(loop.system(0), count=6).roots
    roots = _rows(out / "roots.csv")
    at0 = roots["time_s"] == 0.0
    got = roots["real_per_s"][at0] + 1j * roots["imag_rad_per_s"][at0]
    assert np.abs(got - ref).max() <= 1e-9 * np.abs(ref).max()
    assert abs(got[0] - (0.784 + 20.12j)) < 5e-3
    share = [roots[f"share_{k.replace('-', '_')}"][at0][0] for k in LEVELS]
    assert np.allclose(share, loop.level_shares(0, ref[0], loop.system(0)), atol=1e-9)


def test_zero_gain_is_the_open_loop_and_the_critical_gain_is_a_crossing(mapped):
    """At zero gain no delayed term is left: every delay has the open loop's abscissa, the
    largest real part of the eigenvalues of the state matrix A0 (numpy's eigvals, not the
    collocation). The lower critical gain at zero delay separates unstable from stable
    gains, checked by the rightmost roots just below and above it."""
    out, scenario = mapped
    task = build_chain_task(scenario)
    ff = chain_static_optimization(task.model, task.q[:1], mode="rhythm")
    assert task.forward is not None and task.forward.reflex is not None
    unit = task.forward.reflex
    loop = chain_delayed_loop(
        task.model, task.q[:1], ff.activation, unit, bergmark_q=10.0, mode="rhythm"
    )
    cells = _rows(out / "abscissa_map.csv")
    open_loop = cells["max_real_per_s"][(cells["time_s"] == 0.0) & (cells["gain"] == 0.0)]
    assert open_loop.size == 3
    assert np.allclose(open_loop, np.linalg.eigvals(loop.A0[0]).real.max(), atol=1e-9)
    crit = _rows(out / "critical_gains.csv")
    row = (crit["time_s"] == 0.0) & (crit["delay_ms"] == 0.0)
    g_star = float(crit["lower_gain"][row][0])  # on the axis of the largest gain (300)
    assert 0.0 < g_star < 2000.0
    for scale, sign in ((0.99, 1.0), (1.01, -1.0)):
        # The rectified loop's rightmost root (drift modes included, analysis.drift).
        assert sign * rightmost(loop, 0, scale * g_star / 300.0, 0.0).real > 0.0


def test_stability_constrained_feedforward(tmp_path, capsys):
    """With ``[stability]``: the certified recruitment (potential Hessian >= 1 N·m/rad) makes
    the open loop at rest stable (positive damping, positive stiffness)."""
    s = _scenario(tmp_path, "[stability]\nenabled = true\nmargin_Nm_per_rad = 1.0")
    out = tmp_path / "out"
    code, stdout, err = _run(
        capsys, "stability-map", s, "--out", out, "--no-figures", "--resolution", "2",
        "--delay-max-ms", "5", "--times", "0",
    )  # fmt: skip
    assert code == 0, err
    assert not (out / "figures").exists()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["feedforward"] == "stability-constrained"
    cells = _rows(out / "abscissa_map.csv")
    assert np.all(cells["max_real_per_s"][cells["gain"] == 0.0] < 0.0)
    assert "largest share" in stdout and "wrote" in stdout


def test_posture_map_of_the_chain(tmp_path, capsys):
    """--flexion-deg / --lateral-bend-deg: at each posture (the trunk angles shared by the
    rhythm) the least co-activation without the reflex and with it for the delay margin,
    each cell equal to chain_least_coactivation called on its own."""
    s = _scenario(tmp_path)
    out = tmp_path / "out"
    code, _, err = _run(
        capsys, "stability-map", s, "--out", out, "--resolution", "2", "--delay-max-ms", "5",
        "--times", "0", "--flexion-deg", "0", "20", "--lateral-bend-deg", "5",
        "--delay-margin-ms", "10",
    )  # fmt: skip
    assert code == 0, err
    rows = _rows(out / "posture_map.csv")
    assert rows["flexion_deg"].tolist() == [0.0, 20.0]
    assert (out / "figures" / "posture_map.png").is_file()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["posture_map"]["delay_margin_s"] == pytest.approx(0.01)
    task = build_chain_task(load_chain_scenario(s))
    assert task.forward is not None and task.forward.reflex is not None
    C = mode_matrix(task.model, "rhythm")
    for i, flexion in enumerate((0.0, 20.0)):
        q = C @ from_clinical_deg([flexion, 5.0, 0.0])
        ref = chain_least_coactivation(task.model, q, task.forward.reflex, 0.01, mode="rhythm")
        assert OUTCOMES[int(rows["reflex_outcome"][i])] == ref.outcome
        assert rows["reflex_least_sum_sq"][i] == pytest.approx(np.sum(ref.activation**2))
        for j, key in enumerate(LEVELS):
            column = f"reflex_{key.replace('-', '_')}_compression_N"
            assert rows[column][i] == pytest.approx(ref.compression[j], rel=1e-8)
        assert rows["reflex_compression_N"][i] == rows["reflex_L5_S1_compression_N"][i]
    # Without the reflex: the energy criterion at rest, a margin of zero within tolerance.
    assert np.all(np.abs(rows["open_energy_margin_Nm_per_rad"]) <= MARGIN_TOL)


def test_posture_map_without_a_reflex_table_takes_the_papers(tmp_path, capsys):
    """Without [reflex] the posture map's reflex is the table's defaults (g = 300), as for
    [delay_coactivation], not the map's unit gain pattern."""
    s = tmp_path / "plain.toml"
    s.write_text(SCENARIO.format(extra="").replace("[reflex]\nenabled = true\ngain = 300.0\n", ""))
    out = tmp_path / "out"
    code, _, err = _run(
        capsys, "stability-map", s, "--out", out, "--resolution", "2", "--delay-max-ms", "5",
        "--times", "0", "--no-figures", "--flexion-deg", "0", "--lateral-bend-deg", "0",
    )  # fmt: skip
    assert code == 0, err
    rows = _rows(out / "posture_map.csv")
    task = build_chain_task(load_chain_scenario(s))
    assert task.forward is None
    paper = chain_reflex_gains(task.model, gain=300.0)
    ref = chain_least_coactivation(task.model, UPRIGHT_LEVELS, paper, 0.02, mode="rhythm")
    assert OUTCOMES[int(rows["reflex_outcome"][0])] == ref.outcome
    assert rows["reflex_least_sum_sq"][0] == pytest.approx(np.sum(ref.activation**2))


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (("--flexion-deg", "10"), "give both or neither"),
        (("--flexion-deg", "100", "--lateral-bend-deg", "0"), "within +-90 deg"),
        (("--flexion-deg", "0", "--lateral-bend-deg", "0", "--delay-margin-ms", "-1"), ">= 0"),
        (("--times", "2.0"), "--times"),
        (("--resolution", "1"), "--resolution"),
        (("--gain-max", "-5"), "--gain-max"),
        (("--rectification", "2"), "--rectification"),
    ],
)
def test_bad_input_exits_2_with_nothing_written(tmp_path, capsys, extra, match):
    s = _scenario(tmp_path)
    out = tmp_path / "out"
    code, _, err = _run(capsys, "stability-map", s, "--out", out, "--no-figures", *extra)
    assert code == 2, err
    assert match in err and "Traceback" not in err
    assert not out.exists()


def test_an_existing_folder_is_kept(tmp_path, capsys):
    s = _scenario(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    code, _, err = _run(capsys, "stability-map", s, "--out", out, *ARGS)
    assert code == 2 and "never replaces it" in err
    assert [p.name for p in out.iterdir()] == ["mine.txt"]
    (out / "mine.txt").unlink()
    out.rmdir()
    few = ("--no-figures", "--resolution", "2", "--delay-max-ms", "5", "--times", "0")
    assert _run(capsys, "stability-map", s, "--out", out, *few)[0] == 0
    code, _, err = _run(capsys, "stability-map", s, "--out", out, *few)
    assert code == 2 and "--overwrite" in err
    assert _run(capsys, "stability-map", s, "--out", out, "--overwrite", *few)[0] == 0


def test_progress_counts_every_gain_row_of_every_map(tmp_path):
    from spinestab.study.chain_stability_map import chain_map_study

    scenario = load_chain_scenario(_scenario(tmp_path))
    seen: list[tuple[int, int]] = []
    chain_map_study(
        scenario,
        build_chain_task(scenario),
        times=[0.0, 0.25],
        gains=[0.0, 100.0, 200.0],
        delays=[0.0, 0.01],
        critical_delays=[0.0],
        progress=lambda done, total: seen.append((done, total)),
    )
    assert [d for d, _ in seen] == list(range(1, 9)) and {t for _, t in seen} == {8}
