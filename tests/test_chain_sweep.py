"""Sweeps of the chain's forward runs (``forward.chain_sweep`` and ``[sweep]`` in chain
scenarios): every row equals the run built and simulated on its own, the scenario's base
row equals its ``forward/`` run, and bad input exits 2."""

from __future__ import annotations

import csv
import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from spinestab import cli
from spinestab.analysis.chain_loop import chain_reflex_gains
from spinestab.conventions import CLINICAL_ANGLE_NAMES, from_clinical_deg, to_clinical_deg
from spinestab.forward.chain_simulate import simulate_chain
from spinestab.forward.chain_sweep import chain_sweep
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.sweep import SweepSpec
from spinestab.io.christophy import load_christophy_chain
from spinestab.mechanics.chain import LEVELS, mode_matrix
from spinestab.mechanics.motion import point_to_point
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.plot import sweep_grid

SCENARIO = """
name = "chain-sweep"
[chain]
mode = "rhythm"
[motion]
type = "point_to_point"
target_deg = {{ flexion = 30.0 }}
duration_s = 0.4
rate_hz = 200.0
[reflex]
enabled = true
[perturbation]
enabled = true
[sweep]
{sweep}
"""


def _rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def task():
    chain = load_christophy_chain().model
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([30.0, 0.0, 0.0]), duration=0.4, rate_hz=200.0
    )
    C = mode_matrix(chain, "rhythm")
    q, qd, qdd = (x @ C.T for x in (motion.q, motion.qd, motion.qdd))
    ff = chain_static_optimization(chain, q, qd, qdd, mode="rhythm")
    return chain, motion.time, q, qd, ff


def test_every_row_is_the_run_on_its_own(task):
    chain, t, q, qd, ff = task
    pattern = chain_reflex_gains(chain, gain=1.0)
    template = Perturbation.paper()
    spec = SweepSpec(
        gain=[0.0, 300.0],
        delay=[0.02, 0.04],
        perturbation_magnitude=[10.0],
        perturbation=template,
        reflex=pattern,
    )
    seen = []
    res = chain_sweep(chain, ff, t, q, qd, spec, progress=lambda i, n: seen.append((i, n)))
    assert len(res) == 4 and seen[-1] == (4, 4) and res.finite.all()
    assert res.level_measures.peak_position_error.shape == (4, 5)
    for i in range(4):
        g, tau = res.parameters["gain"][i], res.parameters["delay"][i]
        alone = simulate_chain(
            chain,
            ff,
            t,
            q,
            qd,
            reflex=chain_reflex_gains(chain, gain=g, delay=tau),
            perturbation=dataclasses.replace(template, magnitude=10.0),
        )
        measures = alone.level_measures()
        np.testing.assert_array_equal(
            res.level_measures.peak_position_error[i], measures.peak_position_error
        )
        np.testing.assert_array_equal(
            res.level_measures.end_velocity_error[i], measures.end_velocity_error
        )
        np.testing.assert_array_equal(res.peak_compression[i], alone.loads.compression.max(axis=0))
        np.testing.assert_array_equal(
            res.peak_feedback_activation[i], alone.feedback_activation.max(axis=0)
        )
    # Without feedback the delay changes nothing; with it, the longer delay errs more.
    np.testing.assert_array_equal(res.peak_compression[0], res.peak_compression[1])
    assert np.all(res.peak_feedback_activation[:2] == 0.0)
    peak = res.level_measures.peak_position_error
    assert np.all(peak[2] < peak[0]) and np.all(peak[3] > peak[2])
    groups = res.group_peak_feedback()
    assert set(groups) == set(chain.groups) and all(v.shape == (4,) for v in groups.values())


def test_threads_give_the_same_rows_in_the_same_order(task):
    chain, t, q, qd, ff = task
    spec = SweepSpec(
        gain=[50.0, 100.0, 200.0, 300.0, 400.0],
        delay=[0.02, 0.03],
        perturbation_magnitude=[10.0],
        reflex=chain_reflex_gains(chain, gain=1.0),
    )
    serial = chain_sweep(chain, ff, t, q, qd, spec, engine="numba")
    seen = []
    threaded = chain_sweep(
        chain, ff, t, q, qd, spec, engine="numba", threads=3, progress=lambda i, n: seen.append(i)
    )
    assert seen == list(range(1, 11))
    for f in dataclasses.fields(serial.level_measures):
        np.testing.assert_array_equal(
            getattr(threaded.level_measures, f.name), getattr(serial.level_measures, f.name)
        )
    np.testing.assert_array_equal(threaded.peak_compression, serial.peak_compression)
    np.testing.assert_array_equal(
        threaded.peak_feedback_activation, serial.peak_feedback_activation
    )
    np.testing.assert_array_equal(threaded.finite, serial.finite)
    # The rows differ from each other: the order is checked, not only the set.
    assert np.unique(serial.peak_compression[:, 0]).size == 10


@pytest.mark.parametrize("threads", [0, 1.5, "2"])
def test_bad_thread_counts_are_refused(task, threads):
    chain, t, q, qd, ff = task
    spec = SweepSpec(gain=[100.0], reflex=chain_reflex_gains(chain, gain=1.0))
    with pytest.raises(ValueError, match="threads must be an integer >= 1"):
        chain_sweep(chain, ff, t, q, qd, spec, threads=threads)


def test_the_base_pattern_is_required(task):
    chain, t, q, qd, ff = task
    with pytest.raises(ValueError, match="base reflex"):
        chain_sweep(chain, ff, t, q, qd, SweepSpec(gain=[100.0]))


def test_scenario_sweep_rows_and_the_forward_run(tmp_path, capsys):
    s = tmp_path / "s.toml"
    s.write_text(SCENARIO.format(sweep="gain = [0.0, 300.0]\ndelay_ms = [20.0]"))
    out = tmp_path / "out"
    code = cli.main(["run", str(s), "--out", str(out)])
    stdout, err = capsys.readouterr()
    assert code == 0, err
    rows = _rows(out / "sweep" / "sweep.csv")
    assert [float(r["gain"]) for r in rows] == [0.0, 300.0]
    assert all(r["finite"] == "1" for r in rows)
    keys = [name.replace("-", "_") for name in LEVELS]
    # The [reflex] defaults (g = 300, 20 ms) and the pulse: the sweep's second row is the
    # scenario's own forward run.
    loads = _rows(out / "forward" / "joint_load.csv")
    for key in keys:
        peak = max(float(r[f"{key}_compression_N"]) for r in loads)
        assert float(rows[1][f"{key}_peak_compression_N"]) == pytest.approx(peak, rel=1e-8)
    summary = json.loads((out / "meta.json").read_text())["summary"]["sweep"]
    assert summary["runs"] == 2 and summary["finite_runs"] == 2
    assert set(summary["largest_peak_position_error_deg"]) == set(LEVELS)
    assert (out / "figures" / "sweep.png").stat().st_size > 10_000
    assert not (out / "figures" / "sweep_maps.png").exists()  # one parameter varies
    assert "sweep of 2 forward runs" in stdout


def test_a_two_parameter_grid_gets_its_maps(tmp_path, capsys):
    s = tmp_path / "s.toml"
    s.write_text(SCENARIO.format(sweep="gain = [0.0, 150.0, 300.0]\ndelay_ms = [20.0, 40.0]"))
    out = tmp_path / "out"
    assert cli.main(["run", str(s), "--out", str(out)]) == 0, capsys.readouterr().err
    assert (out / "figures" / "sweep_maps.png").stat().st_size > 10_000


def test_sweep_grid_finds_the_cells_of_a_full_grid_only():
    g = np.array([0.0, 100.0, 0.0, 100.0, 0.0, 100.0])
    d = np.array([0.02, 0.02, 0.03, 0.03, 0.04, 0.04])
    one = np.full(6, 10.0)
    (names, xs, ys, rows) = sweep_grid({"gain": g, "delay": d, "perturbation_magnitude": one})
    assert names == ("gain", "delay")
    np.testing.assert_array_equal(xs, [0.0, 100.0])
    np.testing.assert_array_equal(ys, [0.02, 0.03, 0.04])
    np.testing.assert_array_equal(g[rows], np.tile(xs, (3, 1)))
    np.testing.assert_array_equal(d[rows], np.tile(ys[:, None], (1, 2)))
    assert sweep_grid({"gain": g, "delay": np.full(6, 0.02)}) is None  # one varies
    zipped = {"gain": g[:2], "delay": d[1:3]}  # two runs: not the 2 x 2 cells
    assert sweep_grid(zipped) is None
    repeated = {"gain": np.r_[g, 0.0], "delay": np.r_[d, 0.02]}
    assert sweep_grid(repeated) is None


def test_run_files_hold_every_runs_time_courses(tmp_path, capsys, task):
    chain, t, q, qd, ff = task
    s = tmp_path / "s.toml"
    s.write_text(SCENARIO.format(sweep="gain = [0.0, 300.0]\ndelay_ms = [20.0]\nrun_files = true"))
    out = tmp_path / "out"
    code = cli.main(["run", str(s), "--out", str(out), "--no-figures"])
    _, err = capsys.readouterr()
    assert code == 0, err
    files = sorted(p.name for p in (out / "sweep" / "errors").glob("*.csv"))
    assert files == ["g0.csv", "g300.csv"]
    rows = _rows(out / "sweep" / "errors" / "g300.csv")
    alone = simulate_chain(
        chain,
        ff,
        t,
        q,
        qd,
        reflex=chain_reflex_gains(chain, gain=300.0, delay=0.02),
        perturbation=Perturbation.paper(),
    )
    assert len(rows) == t.size
    # L4-L5 is coordinates 3..5, written as clinical angles.
    err_deg = to_clinical_deg(alone.position_error[:, 3:6])
    got = np.array(
        [[float(r[f"L4_L5_position_error_{n}_deg"]) for n in CLINICAL_ANGLE_NAMES] for r in rows]
    )
    np.testing.assert_allclose(got, err_deg, rtol=1e-8, atol=1e-9)
    weights = np.where(np.array(chain.groups) == chain.groups[0], chain.f_max, 0.0)
    mean = alone.feedback_activation @ (weights / weights.sum())
    got = np.array([float(r[f"feedback_activation_{chain.groups[0]}"]) for r in rows])
    np.testing.assert_allclose(got, mean, rtol=1e-8, atol=1e-12)
    assert float(rows[-1]["time_s"]) == pytest.approx(t[-1])
    # Without feedback none reaches the fascicles.
    assert all(
        float(v) == 0.0
        for r in _rows(out / "sweep" / "errors" / "g0.csv")
        for k, v in r.items()
        if k.startswith("feedback_activation_")
    )


@pytest.mark.parametrize(
    ("sweep", "match"),
    [
        ("gain = [100.0]\nrun_files = 1", "run_files"),
        ("delay_ms = [2.0]", "shorter than one integration step"),
        ("gain = [-1.0]", "gain"),
    ],
)
def test_bad_sweeps_exit_2(tmp_path, capsys, sweep, match):
    s = tmp_path / "s.toml"
    s.write_text(SCENARIO.format(sweep=sweep))
    out = tmp_path / "out"
    code = cli.main(["run", str(s), "--out", str(out)])
    _, err = capsys.readouterr()
    assert code == 2 and match in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.slow
def test_an_interrupted_threaded_sweep_stops_without_running_the_rest(tmp_path):
    """SIGINT during a threaded sweep of a thousand 1-s runs (about 20 s of work on two
    cores): the runs not yet started are dropped, so the command ends within seconds with
    the interruption's exit code and nothing published."""
    gains = ", ".join(str(10.0 * k) for k in range(20))
    delays = ", ".join(str(10.0 + 2.0 * k) for k in range(50))
    text = SCENARIO.format(sweep=f"gain = [{gains}]\ndelay_ms = [{delays}]")
    text = text.replace("duration_s = 0.4", "duration_s = 1.0").replace(
        "rate_hz = 200.0", "rate_hz = 1000.0"
    )
    (tmp_path / "s.toml").write_text(text)
    exe = Path(sys.executable).with_name("spinestab")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "spinestab"]
    proc = subprocess.Popen(
        [*cmd, "run", "s.toml", "--out", "out", "--no-figures"],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    seen = []
    for line in proc.stderr:  # the phase lines, as they start (stderr is not a terminal)
        seen.append(line)
        if "sweep of 1000 forward runs" in line:
            break
    else:
        pytest.fail(f"the sweep never started: {''.join(seen)}")
    time.sleep(1.0)  # some runs done, most to come
    proc.send_signal(signal.SIGINT)
    try:
        rest = proc.communicate(timeout=15)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail("the sweep went on after the interruption")
    assert proc.returncode == 130, rest
    assert "interrupted (SIGINT); no results were published" in rest
    assert "Traceback" not in rest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]
