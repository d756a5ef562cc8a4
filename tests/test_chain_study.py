"""Parameter studies of the lumbar chain (spinestab.study.chain_study through the study
engine): a [sweep] grid run as a study equals the chain sweep of the scenario, a real Dask
LocalCluster gives the in-process store bit for bit, the store's measures are the chain's,
and what a chain study cannot vary is refused before any work."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from spinestab.cli import main
from spinestab.forward.chain_sweep import chain_sweep
from spinestab.mechanics.chain import LEVEL_KEYS
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.scenario.chain import build_chain_task, load_chain_scenario
from spinestab.scenario.study import CHAIN_BATCH_SIZE
from spinestab.study.chain_study import (
    HEADLINE,
    chain_for_run,
    chain_measures,
    chain_parameters,
)
from spinestab.study.engine import prepare_chain_study, run_study
from spinestab.study.summary import summarize

xr = pytest.importorskip("xarray")
pytest.importorskip("distributed")

#: A short flexion along the rhythm (0.3 s at 1 kHz) with the pulse: about 15 ms per run.
BASE = """
name = "chain-mini"
[chain]
mode = "rhythm"
[motion]
type = "point_to_point"
target_deg = {{ flexion = 30.0 }}
duration_s = 0.3
rate_hz = 1000.0
[reflex]
enabled = true
[perturbation]
enabled = true
onset_s = 0.1
duration_s = 0.05
{extra}
"""

GRID = """
[sweep]
gain = [0.0, 150.0, 300.0]
delay_ms = [10.0, 20.0]
grid = true
[study]
batch_size = 4
"""

MONTE_CARLO = """
[study]
runs = 8
seed = 5
batch_size = 3
[study.parameters.gain]
distribution = "uniform"
low = 0.0
high = 600.0
[study.parameters.delay_ms]
distribution = "uniform"
low = 5.0
high = 40.0
[study.parameters.perturbation_magnitude_Nm]
distribution = "normal"
mean = 30.0
sd = 10.0
low = 0.0
"""


#: The environment this process started with, for the subprocesses: a LocalCluster started
#: by an earlier test sets the BLAS thread variables in os.environ (restored when it
#: closes), and the feed-forward's last bits follow the BLAS threads of the process.
_START_ENV = dict(os.environ)


def scenario_file(tmp_path: Path, extra: str, name: str = "chain.toml") -> Path:
    path = tmp_path / name
    path.write_text(BASE.format(extra=extra))
    return path


def arrays(store: Path) -> dict[str, np.ndarray]:
    with xr.open_zarr(store, chunks=None) as ds:
        return {k: np.asarray(ds[k].values) for k in ds.variables}


def assert_same_store(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    """Two stores' arrays: the same variables and the same bits."""
    assert sorted(a) == sorted(b)
    for k in a:
        if a[k].dtype.kind == "f":
            assert np.array_equal(a[k].view(np.int64), b[k].view(np.int64)), k
        else:
            assert np.array_equal(a[k], b[k]), k


def forward_by_hand(prep, chain, gain: float, delay_ms=None, magnitude=None):
    """The scenario's forward run of ``chain`` (its own static optimisation) with the
    gain, and the delay and pulse magnitude when given, set by hand."""
    from dataclasses import replace

    from spinestab.forward.chain_simulate import simulate_chain
    from spinestab.forward.reflex import ReflexGains

    task = build_chain_task(prep.scenario)
    assert task.forward is not None and task.forward.reflex is not None
    assert task.forward.perturbation is not None
    base = task.forward.reflex
    reflex = ReflexGains(
        gain=gain * base.gain / base.gain.max(),  # no per-group gains: every fascicle's is g
        activation_per_rate=base.activation_per_rate,
        delay=base.delay if delay_ms is None else np.full(chain.n_muscles, delay_ms * 1e-3),
        continuous=base.continuous,
    )
    pulse = task.forward.perturbation
    if magnitude is not None:
        pulse = replace(pulse, magnitude=float(magnitude))
    ff = chain_static_optimization(chain, task.q, task.qd, task.qdd, mode="rhythm")
    return simulate_chain(
        chain,
        ff,
        task.motion.time,
        task.q,
        task.qd,
        reflex=reflex,
        perturbation=pulse,
        options=task.forward.options,
    )


def assert_row_is_run(got: dict[str, np.ndarray], i: int, run) -> None:
    """Row ``i`` of a batch's measures against a forward run (1e-12)."""
    measures = run.level_measures().in_degrees()
    for name in ("end_position_error_deg", "peak_position_error_deg"):
        for j, key in enumerate(LEVEL_KEYS):
            assert got[f"{key}_{name}"][i] == pytest.approx(measures[name][j], rel=1e-12)
    for j, key in enumerate(LEVEL_KEYS):
        assert got[f"{key}_peak_compression_N"][i] == pytest.approx(
            run.loads.compression[:, j].max(), rel=1e-12
        )


def test_a_chain_sweep_design_equals_the_scenarios_chain_sweep(tmp_path, capsys):
    path = scenario_file(tmp_path, GRID)
    out = tmp_path / "out"
    assert main(["study", str(path), "--out", str(out), "--workers", "0"]) == 0
    assert "6 runs (sweep, 2 parameters: gain, delay_ms) in 2 batches" in capsys.readouterr().err
    scenario = load_chain_scenario(path)
    task = build_chain_task(scenario)
    assert task.forward is not None and task.forward.sweep is not None
    spec = task.forward.sweep
    ff = chain_static_optimization(task.model, task.q, task.qd, task.qdd, mode="rhythm")
    ref = chain_sweep(
        task.model, ff, task.motion.time, task.q, task.qd, spec, options=task.forward.options
    )
    got = arrays(out / "study.zarr")
    np.testing.assert_array_equal(got["gain"], spec.columns()["gain"])
    np.testing.assert_allclose(got["delay_ms"], spec.columns()["delay"] * 1e3, rtol=1e-12)
    # The same runs as the scenario's own sweep (`spinestab run`'s sweep.csv): the same bits.
    for name, values in ref.level_measures.in_degrees().items():
        for j, key in enumerate(LEVEL_KEYS):
            np.testing.assert_array_equal(got[f"{key}_{name}"], values[:, j], err_msg=name)
    for j, key in enumerate(LEVEL_KEYS):
        np.testing.assert_array_equal(got[f"{key}_peak_compression_N"], ref.peak_compression[:, j])
    peak = ref.level_measures.in_degrees()["peak_position_error_deg"]
    np.testing.assert_array_equal(got[HEADLINE], peak.max(axis=1))
    groups = list(got["group"])
    for g, v in ref.group_peak_feedback().items():
        np.testing.assert_array_equal(got["peak_feedback"][:, groups.index(g)], v)
    assert got["finite"].all()
    # The gain that the sweep varies moves the errors (not a constant store).
    assert np.ptp(got[HEADLINE]) > 0.1
    for figure in ("grid.png", "end_error_maps.png", "sensitivity.png", "ecdf.png"):
        assert (out / "figures" / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = (out / "summary.csv").read_text()
    assert all(m in text for m in chain_measures())


def test_a_chain_study_on_a_local_cluster_is_bit_identical(tmp_path):
    prep = prepare_chain_study(load_chain_scenario(scenario_file(tmp_path, MONTE_CARLO)))
    assert prep.design.names == ("gain", "delay_ms", "perturbation_magnitude_Nm")
    assert prep.design.n_batches == 3  # 8 runs in batches of 3
    # A chain scenario's own default: tasks of seconds (a chain run is ~20 single-joint ones).
    default = load_chain_scenario(scenario_file(tmp_path, "", name="default.toml")).study
    assert default.batch_size == CHAIN_BATCH_SIZE == 100
    serial = run_study(prep, tmp_path / "serial", workers=0).store
    outcome = run_study(prep, tmp_path / "cluster", workers=2)
    assert outcome.workers == 2 and outcome.batches_run == 3
    a = arrays(serial)
    assert_same_store(a, arrays(outcome.store))
    assert a["finite"].all() and np.ptp(a["L5_S1_peak_compression_N"]) > 1.0
    s = summarize(serial)
    assert s.measures == chain_measures() and s.headline == HEADLINE
    assert s.figure_measures[-1] == HEADLINE and len(s.figure_measures) == 11
    assert set(s.maps) == {"gain", "delay_ms", "perturbation_magnitude_Nm"}


def test_one_chain_study_run_is_the_scenarios_forward_run(tmp_path):
    """A design row of the study is the scenario's own forward run with those values."""
    prep = prepare_chain_study(load_chain_scenario(scenario_file(tmp_path, MONTE_CARLO)))
    row = prep.design.values[4:5]
    got = prep.context.run(prep.design.names, row, 1)
    gain, delay_ms, magnitude = row[0]
    run = forward_by_hand(prep, prep.context.model, gain, delay_ms, magnitude)
    assert_row_is_run(got, 0, run)


@pytest.mark.parametrize(
    "extra, message",
    [
        (
            MONTE_CARLO.replace("perturbation_magnitude_Nm", "lopt_scale"),
            "study.parameters.lopt_scale: not a parameter of a chain study; allowed: gain, "
            "delay_ms, perturbation_magnitude_Nm, perturbation_onset_s, "
            "perturbation_duration_s, fmax_scale, fmax_scale_",
        ),
        (GRID + "trajectories = 5\n", "study.trajectories = 5: a chain study keeps no"),
        (
            MONTE_CARLO + "[reflex.groups.Psoas_major]\ndelay_ms = 30.0\n",
            "reflex: per-group or per-muscle delay_ms cannot be used in a chain study",
        ),
    ],
)
def test_what_a_chain_study_cannot_vary_exits_2(tmp_path, capsys, extra, message):
    path = scenario_file(tmp_path, extra)
    out = tmp_path / "out"
    assert main(["study", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()


def test_a_chain_scenario_without_a_forward_run_exits_2(tmp_path, capsys):
    path = tmp_path / "still.toml"
    text = BASE.format(extra="").replace("enabled = true", "enabled = false")
    path.write_text(
        text + "[study]\nruns = 4\n[study.parameters.gain]\n"
        'distribution = "uniform"\nlow = 0.0\nhigh = 1.0\n'
    )
    assert main(["study", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "a chain study varies the forward run; the scenario has none" in capsys.readouterr().err


@pytest.mark.slow
def test_an_interrupted_chain_study_resumes_to_the_same_store(tmp_path):
    """SIGINT to a real `spinestab study` process mid-study: exit 130, the batches written
    kept; `--resume` runs the others, and the store equals an uninterrupted study's."""
    import json
    import signal
    import subprocess
    import sys
    import time

    from spinestab.study import store as store_mod

    design = MONTE_CARLO.replace("runs = 8", "runs = 400").replace(
        "batch_size = 3", "batch_size = 10"
    )
    path = scenario_file(tmp_path, design)
    out = tmp_path / "study"
    cli = [sys.executable, "-m", "spinestab", "study", str(path), "--out", str(out)]
    env = dict(_START_ENV)
    proc = subprocess.Popen(
        [*cli, "--workers", "0", "--no-figures"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    store = out / "study.zarr"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            done = int(store_mod.done_batches(store).sum()) if store.exists() else 0
        except Exception:  # metadata being written
            done = 0
        if done >= 2:
            break
        time.sleep(0.02)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "--resume" in stderr and "Traceback" not in stderr
    written = store_mod.done_batches(store)
    assert 0 < written.sum() < 40, written.sum()
    assert json.loads((out / store_mod.MARKER).read_text())["status"] == "in_progress"
    resumed = subprocess.run(
        [*cli, "--workers", "0", "--resume", "--no-figures"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"{40 - int(written.sum())} of 40 batches run now" in resumed.stdout
    prep = prepare_chain_study(load_chain_scenario(path))
    ref = run_study(prep, tmp_path / "ref", workers=0).store
    assert_same_store(arrays(ref), arrays(store))


def test_a_saltelli_chain_study_gives_sobol_indices_of_the_chain_measures(tmp_path):
    from spinestab.plot import save_study_figures
    from spinestab.study.summary import write_summary

    design = MONTE_CARLO.replace("runs = 8", 'runs = 4\nsampling = "saltelli"')
    prep = prepare_chain_study(load_chain_scenario(scenario_file(tmp_path, design)))
    assert prep.design.n_runs == 4 * (3 + 2)
    s = summarize(run_study(prep, tmp_path / "sobol", workers=0).store)
    assert s.sobol is not None and s.sobol.measures == chain_measures()
    assert s.sobol.first.shape == (3, len(chain_measures()))
    # The pulse's magnitude drives the L5-S1 compression: the largest total index of the three.
    j = chain_measures().index("L5_S1_peak_compression_N")
    assert int(np.argmax(s.sobol.total[:, j])) == 2
    write_summary(s, tmp_path / "sobol")
    assert "L5_S1_peak_compression_N" in (tmp_path / "sobol" / "sobol.csv").read_text()
    names = sorted(p.name for p in save_study_figures(s, tmp_path / "sobol" / "figures"))
    assert "sobol.png" in names


def test_the_stiffness_scale_of_nonlinear_disc_curves_exits_2(tmp_path, capsys):
    path = tmp_path / "nonlinear.toml"
    design = MONTE_CARLO.replace("perturbation_magnitude_Nm", "passive_stiffness_scale")
    text = BASE.format(extra=design).replace(
        'mode = "rhythm"', 'mode = "rhythm"\npassive = "nonlinear"'
    )
    path.write_text(text)
    assert main(["study", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "passive_stiffness_scale: scales the levels' linear stiffness; this chain uses" in err
    assert not (tmp_path / "out").exists()


#: Chain parameters: the strength of every fascicle, of the psoas, and the discs' stiffness.
MODEL_DESIGN = """
[study]
runs = 4
seed = 2
batch_size = 2
[study.parameters.fmax_scale]
distribution = "uniform"
low = 0.8
high = 1.2
[study.parameters.fmax_scale_Psoas_major]
distribution = "uniform"
low = 0.5
high = 1.5
[study.parameters.passive_stiffness_scale]
distribution = "lognormal"
median = 1.0
sigma = 0.5
low = 0.2
high = 5.0
[study.parameters.gain]
distribution = "uniform"
low = 100.0
high = 400.0
"""


def test_chain_parameters_solve_each_runs_own_chain(tmp_path):
    """A run with chain parameters is the scenario's forward run of its own chain after its
    own static optimisation; a chain too weak to hold the motion is reported, not hidden."""
    prep = prepare_chain_study(load_chain_scenario(scenario_file(tmp_path, MODEL_DESIGN)))
    ctx = prep.context
    names = prep.design.names
    assert names == ("gain", "fmax_scale", "fmax_scale_Psoas_major", "passive_stiffness_scale")
    assert ctx.solves_feedforward
    weak = prep.design.values[:1].copy()
    weak[0, 1] = 0.01  # a hundredth of the strength: the motion cannot be held
    rows = np.vstack([prep.design.values[1:2], weak])
    got = ctx.run(names, rows, 2)
    assert got["feedforward_ok"].tolist() == [True, False]
    assert got["finite"].tolist() == [True, False]
    assert all(np.isnan(got[m][1]) for m in chain_measures())
    assert np.isnan(got["peak_feedback"][1]).all()
    # The first row by hand.
    col = dict(zip(names, rows[0]))
    chain = chain_for_run(ctx.model, col)
    psoas = np.array([g == "Psoas_major" for g in chain.groups])
    np.testing.assert_allclose(
        chain.f_max,
        ctx.model.f_max * col["fmax_scale"] * np.where(psoas, col["fmax_scale_Psoas_major"], 1),
        rtol=1e-15,
    )
    np.testing.assert_array_equal(
        chain.passive_stiffness, ctx.model.passive_stiffness * col["passive_stiffness_scale"]
    )
    assert_row_is_run(got, 0, forward_by_hand(prep, chain, col["gain"]))
    # The base chain gives other numbers (the parameters are applied).
    base_run = ctx.run(("gain",), rows[:1, :1], 1)
    assert base_run["L5_S1_peak_compression_N"][0] != got["L5_S1_peak_compression_N"][0]


def test_chain_parameter_studies_on_a_local_cluster_are_bit_identical(tmp_path):
    prep = prepare_chain_study(load_chain_scenario(scenario_file(tmp_path, MODEL_DESIGN)))
    serial = run_study(prep, tmp_path / "serial", workers=0).store
    cluster = run_study(prep, tmp_path / "cluster", workers=2).store
    a = arrays(serial)
    assert "feedforward_ok" in a and a["feedforward_ok"].all()
    assert_same_store(a, arrays(cluster))
    assert "fmax_scale_Psoas_major" in chain_parameters(prep.context.model)


def test_the_bundled_chain_study_prepares_and_runs_a_row():
    prep = prepare_chain_study(load_chain_scenario("multilevel-sensitivity"))
    d = prep.design
    assert d.n_runs == 512 and d.n_batches == 16
    assert d.names == (
        "gain",
        "perturbation_magnitude_Nm",
        "fmax_scale",
        "passive_stiffness_scale",
    )
    assert prep.context.solves_feedforward and prep.context.mode == "independent"
    got = prep.context.run(d.names, d.values[:1], 1)
    assert got["feedforward_ok"].all() and got["finite"].all()
    # The pulse folds the chain at its base (docs/study.md): L5-S1 has the largest peak error.
    peaks = [got[f"{key}_peak_position_error_deg"][0] for key in LEVEL_KEYS]
    assert got[HEADLINE][0] == max(peaks) == peaks[0]


def test_the_chain_sobol_study_of_the_docs_prepares():
    """docs/figures/multilevel-sobol/multilevel-sobol.toml, whose indices docs/study.md
    reports: the bundled study as a Saltelli design of n = 512."""
    path = (
        Path(__file__).resolve().parents[1]
        / "docs"
        / "figures"
        / "multilevel-sobol"
        / "multilevel-sobol.toml"
    )
    prep = prepare_chain_study(load_chain_scenario(path))
    assert prep.design.saltelli_n == 512 and prep.design.n_runs == 512 * (4 + 2)
    bundled = prepare_chain_study(load_chain_scenario("multilevel-sensitivity"))
    assert prep.design.names == bundled.design.names
