"""Parameter studies (spinestab.study.engine): designs, the zarr store, the engines and their
faults, with a real Dask LocalCluster of worker processes, real subprocesses and signals.

The reference of every engine and fault test is the in-process engine (``workers=0``):
every other way of running the same design must give the same store bit for bit.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from conftest import drop_in_weakref_callback, raise_interrupt
from spinestab.cli import main
from spinestab.scenario.document import load_scenario
from spinestab.scenario.study import ParameterDistribution
from spinestab.study import store as store_mod
from spinestab.study.design import distribution_ppf
from spinestab.study.engine import prepare_study, run_study

xr = pytest.importorskip("xarray")
distributed = pytest.importorskip("distributed")

SRC = Path(__file__).resolve().parents[1] / "src"

#: A short Case 2 (0.5 s flexion, 1 kHz) with a 30 N·m pulse: about 1 ms per run.
BASE = """
name = "mini"
[motion]
type = "point_to_point"
target_deg = {{ flexion = 30.0 }}
duration_s = 0.5
[reflex]
enabled = true
gain = 300.0
delay_ms = 20.0
[perturbation]
enabled = true
magnitude_Nm = 30.0
onset_s = 0.1
[study]
runs = {runs}
seed = 3
sampling = "{sampling}"
batch_size = {batch}
[study.parameters.gain]
distribution = "uniform"
low = 0.0
high = 2000.0
[study.parameters.delay_ms_LT]
distribution = "lognormal"
median = 20.0
sigma = 0.3
low = 5.0
high = 60.0
[study.parameters.perturbation_magnitude_Nm]
distribution = "normal"
mean = 30.0
sd = 5.0
low = 0.0
{extra}
"""


def scenario_file(tmp_path, *, runs=600, batch=100, sampling="sobol", extra="", name="s.toml"):
    path = tmp_path / name
    path.write_text(BASE.format(runs=runs, batch=batch, sampling=sampling, extra=extra))
    return path


def arrays(store: Path) -> dict[str, np.ndarray]:
    with xr.open_zarr(store, chunks=None) as ds:
        return {k: np.asarray(ds[k].values) for k in ds.variables}


def assert_identical(a: Path, b: Path) -> None:
    x, y = arrays(a), arrays(b)
    assert sorted(x) == sorted(y)
    for k in x:
        assert x[k].dtype == y[k].dtype and x[k].shape == y[k].shape, k
        if x[k].dtype.kind == "f":
            assert np.array_equal(x[k].view(np.int64), y[k].view(np.int64)), k  # bit for bit
        else:
            assert np.array_equal(x[k], y[k]), k


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The in-process study of the default design (600 runs, 6 batches)."""
    tmp = tmp_path_factory.mktemp("ref")
    prep = prepare_study(load_scenario(scenario_file(tmp)))
    out = run_study(prep, tmp / "serial", workers=0)
    return prep, out.store


# ----------------------------------------------------------------------------- designs


@pytest.mark.parametrize(
    "spec, scipy_dist",
    [
        (dict(distribution="uniform", low=2.0, high=5.0), stats.uniform(2.0, 3.0)),
        (
            dict(distribution="normal", mean=1.0, sd=2.0, low=0.0, high=4.0),
            stats.truncnorm(-0.5, 1.5, loc=1.0, scale=2.0),
        ),
    ],
)
def test_truncated_ppf_matches_scipy(spec, scipy_dist):
    u = np.linspace(0.001, 0.999, 101)
    got = distribution_ppf(ParameterDistribution(**spec), u)
    np.testing.assert_allclose(got, scipy_dist.ppf(u), rtol=1e-10, atol=1e-12)


def test_truncated_lognormal_stays_in_bounds_and_keeps_the_median_order():
    d = ParameterDistribution(distribution="lognormal", median=20.0, sigma=0.5, low=10.0, high=30.0)
    x = distribution_ppf(d, np.linspace(0.0, 1.0, 1001))
    assert x[0] == pytest.approx(10.0) and x[-1] == pytest.approx(30.0)
    assert np.all(np.diff(x) >= 0)
    # the truncated CDF at the median: (F(20) - F(10)) / (F(30) - F(10))
    f = stats.lognorm(s=0.5, scale=20.0).cdf
    p = (f(20.0) - f(10.0)) / (f(30.0) - f(10.0))
    assert distribution_ppf(d, np.array([p]))[0] == pytest.approx(20.0, rel=1e-9)


@pytest.mark.parametrize("sampling", ["sobol", "lhs", "random"])
def test_design_is_fixed_by_the_seed(tmp_path, sampling):
    a = prepare_study(load_scenario(scenario_file(tmp_path, sampling=sampling))).design
    b = prepare_study(load_scenario(scenario_file(tmp_path, sampling=sampling))).design
    assert a.fingerprint() == b.fingerprint() and np.array_equal(a.values, b.values)
    assert a.values.shape == (600, 3)
    lo = a.values.min(axis=0)
    hi = a.values.max(axis=0)
    assert lo[0] >= 0.0 and hi[0] <= 2000.0 and lo[1] >= 5.0 and hi[1] <= 60.0 and lo[2] >= 0
    if sampling == "lhs":  # one point in each of the 600 strata of every column
        for j, (l, h) in enumerate([(0.0, 2000.0)]):
            strata = np.floor((a.values[:, j] - l) / (h - l) * 600).astype(int)
            assert sorted(strata) == list(range(600))


BAD = {
    "unknown parameter": (
        "[study.parameters.gain_XX]\ndistribution = 'uniform'\nlow = 0.0\nhigh = 1.0\n",
        "unknown parameter",
    ),
    "negative spread": (
        "[study.parameters.delay_ms]\ndistribution = 'normal'\nmean = 20.0\nsd = -1.0\n"
        "low = 5.0\nhigh = 50.0\n",
        "a spread must be positive",
    ),
    "bounds exclude everything": (
        "[study.parameters.delay_ms]\ndistribution = 'normal'\nmean = 20.0\nsd = 0.1\n"
        "low = 40.0\nhigh = 50.0\n",
        "exclude (almost) every value",
    ),
    "crossed bounds": (
        "[study.parameters.delay_ms]\ndistribution = 'uniform'\nlow = 50.0\nhigh = 40.0\n",
        "must be below high",
    ),
    "negative gains": (
        "[study.parameters.gain_IL]\ndistribution = 'normal'\nmean = 300.0\nsd = 100.0\n",
        "a gain is >= 0",
    ),
    "delay shorter than a step": (
        "[study.parameters.delay_ms_RA]\ndistribution = 'uniform'\nlow = 0.1\nhigh = 40.0\n",
        "at least one integration step",
    ),
    "optimal length scale down to 0": (
        "[study.parameters.lopt_scale_IL]\ndistribution = 'normal'\nmean = 1.0\nsd = 0.2\n",
        "a scale factor is > 0",
    ),
    "zero specific tension": (
        "[study.parameters.specific_tension_MPa]\ndistribution = 'uniform'\nlow = 0.0\n"
        "high = 1.0\n",
        "a specific tension is > 0",
    ),
    "COM at the joint": (
        "[study.parameters.com_height_scale]\ndistribution = 'uniform'\nlow = 0.0\nhigh = 1.2\n",
        "a scale factor is > 0",
    ),
    "negative inertia scale": (
        "[study.parameters.inertia_scale]\ndistribution = 'normal'\nmean = 1.0\nsd = 0.5\n",
        "a scale factor is > 0",
    ),
    "central inertia of no body": (
        "[study.parameters.inertia_scale]\ndistribution = 'uniform'\nlow = 0.5\nhigh = 2.0\n"
        "[trunk]\ninertia_kgm2 = { lateral_bend = 1.0, axial_rotation = 0.3, flexion = 5.3 }\n",
        "not that of a body",
    ),
    "direction beyond half a turn": (
        "[study.parameters.perturbation_direction_deg]\ndistribution = 'uniform'\n"
        "low = -270.0\nhigh = 0.0\n",
        "[-180, 180] degrees",
    ),
}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_bad_designs_exit_2_before_any_work(tmp_path, capsys, kind):
    extra, message = BAD[kind]
    path = scenario_file(tmp_path, extra=extra)
    out = tmp_path / "out"
    assert main(["study", str(path), "--out", str(out), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize(
    "runs, args, message",
    [
        (0, [], "at least one run"),
        (20_000_000, [], "pass --force"),
    ],
)
def test_zero_and_absurd_run_counts_exit_2(tmp_path, capsys, runs, args, message):
    path = scenario_file(tmp_path, runs=runs)
    out = tmp_path / "out"
    assert main(["study", str(path), "--out", str(out), "--workers", "0", *args]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_folder_spinestab_did_not_create_is_never_touched(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    path = scenario_file(tmp_path, runs=10, batch=10)
    for extra in ([], ["--overwrite"], ["--resume"]):
        assert main(["study", str(path), "--out", str(out), "--workers", "0", *extra]) == 2
        assert "not a spinestab study folder" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


# ----------------------------------------------------------------------------- store


def test_store_layout_and_a_complete_study_needs_overwrite(reference, tmp_path, capsys):
    prep, store = reference
    with xr.open_zarr(store, chunks=None) as ds:
        assert ds.sizes["run"] == 600 and ds.sizes["group"] == 9
        assert bool(ds["batch_done"].all()) and bool(ds["finite"].all())
        assert ds.attrs["seed"] == 3 and ds.attrs["sampling"] == "sobol"
        assert "[study]" in ds.attrs["scenario_toml"]
        assert set(json.loads(ds.attrs["versions"])) >= {"spinestab", "dask", "xarray", "zarr"}
        np.testing.assert_array_equal(ds["gain"].values, prep.design.columns()["gain"])
        assert ds["delay_ms_LT"].attrs["units"] == "ms"
        assert ds["peak_compression_N"].attrs["units"] == ds["peak_shear_N"].attrs["units"] == "N"
    marker = json.loads((store.parent / store_mod.MARKER).read_text())
    assert marker["status"] == "complete"


def test_the_kernels_compile_as_their_own_phase_before_the_runs(tmp_path):
    # After installation the compile is the silence before the first batch: named (the CLI
    # prints a phase still running after a second), and done before the batches rather
    # than by each worker; a resumed study with nothing left compiles nothing.
    prep = prepare_study(load_scenario(scenario_file(tmp_path, runs=20, batch=10)))
    names: list[str] = []

    class Recorder:
        def __init__(self, name):
            names.append(name)

        def __call__(self, done, total):
            pass

        def close(self):
            pass

    run_study(prep, tmp_path / "out", workers=0, report=Recorder)
    assert names == ["compiling the forward kernels (once after installation)", "study"]
    names.clear()
    run_study(prep, tmp_path / "out", workers=0, resume=True, report=Recorder)
    assert names == ["study"]


def test_a_study_that_runs_no_batch_leaves_no_folder(tmp_path, monkeypatch, capsys):
    """No scheduler at the address (a real connection refused, its timeout shortened): the
    study folder the claim made is gone; a user's empty folder given as --out stays, empty;
    a study stopped after a finished batch is kept for --resume."""
    import dask

    from conftest import tree
    from spinestab.study import store

    prep = prepare_study(load_scenario(scenario_file(tmp_path, runs=20, batch=10)))
    mine = tmp_path / "mine"
    mine.mkdir()
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        for out in (tmp_path / "new" / "study", mine):
            with pytest.raises(OSError, match="127.0.0.1:1"):
                run_study(prep, out, scheduler="tcp://127.0.0.1:1")
        # The command: one line without a file name (a connection has none).
        from spinestab import cli

        path = scenario_file(tmp_path, runs=20, batch=10)
        code = cli.main(
            ["study", str(path), "--out", str(tmp_path / "c"), "--scheduler", "tcp://127.0.0.1:1"]
        )
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and err[-1].startswith("spinestab: error: Timed out trying to connect")
        assert not err[-1].endswith("None") and not (tmp_path / "c").exists()
    assert not (tmp_path / "new").exists()  # the parent the claim made too
    assert mine.is_dir() and list(mine.iterdir()) == []

    # --overwrite of a complete study with a mistyped address: the cluster is reached
    # before the folder is claimed, so the old study is there as it was.
    done = run_study(prep, tmp_path / "complete", workers=0)
    before = tree(tmp_path / "complete")
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        with pytest.raises(OSError, match="127.0.0.1:1"):
            run_study(prep, tmp_path / "complete", scheduler="tcp://127.0.0.1:1", overwrite=True)
    assert tree(tmp_path / "complete") == before and store.done_batches(done.store).all()

    # A file the user puts into the folder while the study starts stays, with the folder
    # (here the study then fails before its first batch).
    real_create = store.create_store

    def create_then_user_file(path, **kw):
        real_create(path, **kw)
        (path.parent / "notes.txt").write_text("the user's notes")
        raise RuntimeError("a failure before the first batch")

    monkeypatch.setattr(store, "create_store", create_then_user_file)
    with pytest.raises(RuntimeError, match="before the first batch"):
        run_study(prep, tmp_path / "noted", workers=0)
    assert [p.name for p in (tmp_path / "noted").iterdir()] == ["notes.txt"]
    assert (tmp_path / "noted" / "notes.txt").read_text() == "the user's notes"
    monkeypatch.setattr(store, "create_store", real_create)

    written = []
    real = store.write_batch

    def write_then_stop(path, b, sl, res):
        real(path, b, sl, res)
        written.append(b)
        raise KeyboardInterrupt

    monkeypatch.setattr(store, "write_batch", write_then_stop)
    out = tmp_path / "kept"
    with pytest.raises(KeyboardInterrupt):
        run_study(prep, out, workers=0)
    assert written == [0] and store.done_batches(out / store.STORE).sum() == 1
    monkeypatch.setattr(store, "write_batch", real)
    outcome = run_study(prep, out, workers=0, resume=True)
    assert outcome.batches_run == 1 and store.done_batches(outcome.store).all()


def test_a_run_into_a_study_folder_is_refused_as_a_study(reference, capsys):
    """``run --overwrite`` onto a study folder: refused, naming it a study and the command
    that replaces one (it said 'was not written by spinestab'); nothing changed."""
    from conftest import tree
    from spinestab import cli

    folder = reference[1].parent
    before = tree(folder)
    code = cli.main(["run", "case1", "--out", str(folder), "--overwrite", "--no-figures"])
    err = capsys.readouterr().err
    assert code == 2 and "holds a study of `spinestab study`" in err, err
    assert "`spinestab study --overwrite` does" in err and tree(folder) == before


def test_one_run_matches_the_forward_simulation(reference):
    """A study run equals simulate() of the same parameters (the study adds no physics)."""
    import dataclasses

    from spinestab.forward.measures import error_measures
    from spinestab.forward.reflex import reflex_gains
    from spinestab.forward.simulate import simulate
    from spinestab.optimize.static import static_optimization
    from spinestab.scenario.build import build

    prep, store = reference
    i = 17
    gain, delay_lt, magnitude = prep.design.values[i]
    model, motion, ext = build(prep.scenario)
    so = static_optimization(model, motion, external_moment_T=ext)
    rx = reflex_gains(model, gain=gain, delay=0.020)
    delay = np.where(model.group_mask("LT"), delay_lt * 1e-3, 0.020)
    rx = dataclasses.replace(rx, delay=delay)
    pert = prep.scenario.perturbation.perturbation(magnitude=magnitude)
    res = simulate(model, so, reflex=rx, perturbation=pert)
    e = error_measures(motion.time, res.q - motion.q, res.qd - motion.qd).in_degrees()
    got = arrays(store)
    for k, v in e.items():
        assert got[k][i] == pytest.approx(float(v), rel=1e-9, abs=1e-12), k
    # The peak L5-S1 load over the run (one RK4 step per sample: the step points are the
    # samples) is the largest of the joint load simulate() reports.
    assert got["peak_compression_N"][i] == pytest.approx(res.joint_load.compression.max(), rel=1e-9)
    shear = np.hypot(res.joint_load.shear_anterior, res.joint_load.shear_right)
    assert got["peak_shear_N"][i] == pytest.approx(shear.max(), rel=1e-9)


# ----------------------------------------------------------------------------- engines


@pytest.mark.slow
def test_local_cluster_is_bit_identical_to_the_serial_engine(reference, tmp_path):
    prep, ref = reference
    out = run_study(prep, tmp_path / "cluster", workers=2)
    assert out.workers == 2 and out.batches_run == 6
    assert_identical(ref, out.store)


def _killer(store: Path, address: str, pids: dict, killed: list, stop: threading.Event):
    """SIGKILL a worker process that holds a batch, as soon as a first batch is written."""
    from distributed import Client

    with Client(address, set_as_default=False) as client:
        while not stop.is_set():
            try:
                done = store_mod.done_batches(store).sum() if store.exists() else 0
            except Exception:  # the store is being created
                done = 0
            if done >= 1:
                busy = [w for w, keys in client.processing().items() if keys]
                if busy:
                    os.kill(pids[busy[0]], signal.SIGKILL)
                    killed.append(pids[busy[0]])
                    return
            time.sleep(0.02)


@pytest.mark.slow
def test_a_killed_worker_loses_nothing(tmp_path):
    from distributed import Client, LocalCluster

    # 8 batches of 1500 runs (about 1 s each): the kill lands while both workers compute.
    prep = prepare_study(load_scenario(scenario_file(tmp_path, runs=12000, batch=1500)))
    ref = run_study(prep, tmp_path / "serial", workers=0).store
    cluster = LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    )
    try:
        with Client(cluster, set_as_default=False) as client:
            pids = client.run(os.getpid)
        killed: list[int] = []
        stop = threading.Event()
        out_dir = tmp_path / "killed"
        t = threading.Thread(
            target=_killer,
            args=(out_dir / "study.zarr", cluster.scheduler_address, pids, killed, stop),
        )
        t.start()
        try:
            out = run_study(prep, out_dir, scheduler=cluster.scheduler_address)
        finally:
            stop.set()
            t.join()
        assert killed, "no worker was killed: the study ended before the first batch"
        with Client(cluster, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=60)
            after = set(client.run(os.getpid).values())
        assert killed[0] not in after  # the worker really died (its nanny started another)
        # ... in the middle of a batch, which the scheduler then ran again elsewhere.
        fp = prep.fingerprint()[:12]
        keys = [f"spinestab-batch-{b}-{fp}" for b in range(prep.design.n_batches)]
        starts = {
            k: sum(1 for ev in cluster.scheduler.story(k) if ev[0] == k and ev[2] == "processing")
            for k in keys
        }
        assert max(starts.values()) >= 2, starts
    finally:
        cluster.close()
    assert out.batches_run == 8
    assert_identical(ref, out.store)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "spinestab.cli", "study", *args]


#: The environment this process started with. A LocalCluster started in a process sets
#: OMP_NUM_THREADS, MKL_NUM_THREADS and OPENBLAS_NUM_THREADS to 1 in its os.environ (the
#: nanny's pre-spawn environment for its workers), and a `spinestab study` started with one
#: BLAS thread computes the scenario's feed-forward with other last bits than this process,
#: whose BLAS started with its default: the subprocesses get the environment of this one.
_START_ENV = dict(os.environ)


def _env() -> dict[str, str]:
    env = dict(_START_ENV)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.mark.slow
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupt_then_resume_completes_the_same_study(tmp_path, sig, code):
    # 40 batches of 100 runs: several seconds, so that the signal lands mid-study.
    path = scenario_file(tmp_path, runs=4000, batch=100)
    out = tmp_path / "study"
    proc = subprocess.Popen(
        _cli(str(path), "--out", str(out), "--workers", "2", "--no-figures"),
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    store = out / "study.zarr"
    deadline = time.monotonic() + 240
    done = 0
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            done = int(store_mod.done_batches(store).sum()) if store.exists() else 0
        except Exception:  # metadata being written
            done = 0
        if done >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code, stderr
    assert "--resume" in stderr
    written = store_mod.done_batches(store)
    assert 0 < written.sum() < 40, written.sum()
    assert json.loads((out / store_mod.MARKER).read_text())["status"] == "in_progress"
    # Without --resume the interrupted study is refused, untouched.
    again = subprocess.run(
        _cli(str(path), "--out", str(out), "--workers", "0"),
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert again.returncode == 2 and "--resume" in again.stderr
    assert np.array_equal(store_mod.done_batches(store), written)
    resumed = subprocess.run(
        _cli(str(path), "--out", str(out), "--workers", "1", "--resume", "--no-figures"),
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr
    left = 40 - int(written.sum())
    assert f"{left} of 40 batches run now" in resumed.stdout
    ref = run_study(prep := prepare_study(load_scenario(path)), tmp_path / "ref", workers=0)
    assert prep.design.n_runs == 4000
    assert_identical(ref.store, store)
    with xr.open_zarr(store, chunks=None) as ds:
        assert ds.sizes["run"] == 4000 and np.array_equal(ds["run"].values, np.arange(4000))


# ----------------------------------------------------------------------------- sweep designs

SWEEP = """
name = "grid"
[motion]
type = "point_to_point"
target_deg = { flexion = 30.0 }
duration_s = 0.5
[reflex]
enabled = true
gain = 300.0
delay_ms = 20.0
[reflex.groups]
IL = { gain = 600.0 }
[perturbation]
enabled = true
magnitude_Nm = 30.0
onset_s = 0.1
[sweep]
gain = [0.0, 150.0, 300.0, 1000.0]
delay_ms = [10.0, 20.0, 30.0]
[study]
design = "sweep"
batch_size = 5
"""


def test_a_sweep_design_equals_the_sweep(tmp_path, capsys):
    """The [sweep] grid run as a study gives the numbers of spinestab.forward.sweep."""
    from spinestab.forward.sweep import sweep
    from spinestab.optimize.static import static_optimization
    from spinestab.scenario.build import build, build_forward

    path = tmp_path / "grid.toml"
    path.write_text(SWEEP)
    out = tmp_path / "out"
    assert main(["study", str(path), "--out", str(out), "--workers", "0"]) == 0
    scenario = load_scenario(path)
    model, motion, ext = build(scenario)
    spec = build_forward(scenario, model, motion).sweep
    res = sweep(model, static_optimization(model, motion, external_moment_T=ext), spec)
    got = arrays(out / "study.zarr")
    np.testing.assert_array_equal(got["gain"], spec.columns()["gain"])
    np.testing.assert_allclose(got["delay_ms"], spec.columns()["delay"] * 1e3, rtol=1e-12)
    for k, v in res.measures.in_degrees().items():
        np.testing.assert_allclose(got[k], v, rtol=1e-9, atol=1e-12, err_msg=k)
    peaks = res.group_peak_feedback()
    for j, g in enumerate(model.group_names):
        np.testing.assert_allclose(got["peak_feedback"][:, j], peaks[g], rtol=1e-12, atol=0)
    assert (out / "figures" / "grid.png").stat().st_size > 0


def test_summary_quantiles_are_those_of_the_store(reference, tmp_path):
    from spinestab.study.summary import QUANTILES, summarize, write_summary

    _, store = reference
    s = summarize(store)
    write_summary(s, tmp_path)
    rows = [r.split(",") for r in (tmp_path / "summary.csv").read_text().splitlines()]
    head, body = rows[0], {r[0]: r for r in rows[1:]}
    got = arrays(store)
    for m in s.measures:
        q = np.quantile(got[m][got["finite"]], QUANTILES)
        vals = [float(body[m][head.index(f"q{int(round(p * 100)):02d}")]) for p in QUANTILES]
        np.testing.assert_allclose(vals, q, rtol=1e-5)
    rho = stats.spearmanr(got["gain"], got["end_position_error_deg"]).statistic
    assert s.rank_correlation[0, 0] == pytest.approx(rho, rel=1e-12)
    assert "Spearman" in (tmp_path / "summary.md").read_text()


def test_a_store_without_its_measure_attributes_is_read_as_a_single_joint_study(
    reference, tmp_path
):
    """Stores written before the measures were recorded in their attributes (every
    single-joint store of earlier versions) summarise as before."""
    import shutil

    import zarr

    from spinestab.study.batches import MEASURES
    from spinestab.study.summary import summarize

    _, store = reference
    old = tmp_path / "old.zarr"
    shutil.copytree(store, old)
    group = zarr.open_group(str(old), mode="r+")
    assert tuple(group.attrs["measures"]) == MEASURES
    assert group.attrs["headline_measure"] == "end_position_error_deg"
    for key in ("measures", "headline_measure", "figure_measures"):
        del group.attrs[key]
    zarr.consolidate_metadata(str(old), zarr_format=2)
    a, b = summarize(store), summarize(old)
    assert b.measures == a.measures == MEASURES and b.headline == a.headline
    assert b.figure_measures == MEASURES
    for m in MEASURES:
        np.testing.assert_array_equal(a.quantiles[m], b.quantiles[m])
    np.testing.assert_array_equal(a.rank_correlation, b.rank_correlation)
    for p in a.maps:
        np.testing.assert_array_equal(a.maps[p][3], b.maps[p][3])


def test_figures_are_written(reference, tmp_path):
    from spinestab.plot import save_study_figures
    from spinestab.study.summary import summarize

    paths = save_study_figures(summarize(reference[1]), tmp_path)
    names = sorted(p.name for p in paths)
    assert names == ["ecdf.png", "end_error_maps.png", "histograms.png", "sensitivity.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_kept_trajectories_end_at_the_end_error(tmp_path):
    path = scenario_file(tmp_path, runs=50, batch=20, extra="")
    text = path.read_text().replace("batch_size = 20", "batch_size = 20\ntrajectories = 6")
    path.write_text(text)
    prep = prepare_study(load_scenario(path))
    out = run_study(prep, tmp_path / "traj", workers=0)
    with xr.open_zarr(out.store, chunks=None) as ds:
        e = ds["position_error"].values
        t = ds["sample_time_s"].values
        assert e.shape == (50, 6) and t[0] == 0.0 and t[-1] == pytest.approx(0.5)
        np.testing.assert_array_equal(e[:, -1], ds["end_position_error_deg"].values)
        assert np.all(e <= ds["peak_position_error_deg"].values[:, None] * (1 + 1e-12))


def test_first_order_index_of_known_functions(rng):
    from spinestab.study.summary import first_order_index

    x1, x2 = rng.uniform(-1, 1, 40_000), rng.uniform(-1, 1, 40_000)
    # Y = X1^2: all of Var(Y) from X1 although its rank correlation with X1 is 0.
    assert first_order_index(x1, x1**2) == pytest.approx(1.0, abs=0.01)
    assert first_order_index(x2, x1**2) == pytest.approx(0.0, abs=0.01)
    # Y = X1 + 2 X2: S1 = 1/5 and 4/5 (Sobol 1993).
    y = x1 + 2 * x2
    assert first_order_index(x1, y) == pytest.approx(0.2, abs=0.01)
    assert first_order_index(x2, y) == pytest.approx(0.8, abs=0.01)


# ------------------------------------------------------------------ feed-forward parameters

FF_EXTRA = """
[study.parameters.fmax_scale_LT]
distribution = "uniform"
low = 0.9
high = 1.5
[study.parameters.trunk_mass_scale]
distribution = "normal"
mean = 1.0
sd = 0.1
low = 0.8
high = 1.1
"""


def test_feedforward_parameters_resolve_each_run(tmp_path):
    """A run with a scaled LT strength and trunk mass equals simulate() on that model with
    its own static optimisation (and differs from the scenario's feed-forward)."""
    import dataclasses

    from spinestab.forward.measures import error_measures
    from spinestab.forward.reflex import reflex_gains
    from spinestab.forward.simulate import simulate
    from spinestab.optimize.static import static_optimization
    from spinestab.scenario.build import build

    path = scenario_file(tmp_path, runs=6, batch=4, extra=FF_EXTRA)
    prep = prepare_study(load_scenario(path))
    assert prep.design.names == (
        "fmax_scale_LT",
        "trunk_mass_scale",
        "gain",
        "delay_ms_LT",
        "perturbation_magnitude_Nm",
    )
    out = run_study(prep, tmp_path / "ff", workers=0)
    got = arrays(out.store)
    assert got["feedforward_ok"].all() and got["finite"].all()
    model, motion, ext = build(prep.scenario)
    for i in (0, 5):
        s_lt, s_mass, gain, delay_lt, magnitude = prep.design.values[i]
        pcsa = np.where(model.group_mask("LT"), model.muscles.pcsa * s_lt, model.muscles.pcsa)
        mod = model.replace(
            muscles={"pcsa": pcsa},
            body={"mass": model.body.mass * s_mass, "inertia_T": model.body.inertia_T * s_mass},
        )
        so = static_optimization(mod, motion, external_moment_T=ext)
        rx = reflex_gains(mod, gain=gain, delay=0.020)
        rx = dataclasses.replace(rx, delay=np.where(mod.group_mask("LT"), delay_lt * 1e-3, 0.020))
        pert = prep.scenario.perturbation.perturbation(magnitude=magnitude)
        res = simulate(mod, so, reflex=rx, perturbation=pert)
        e = error_measures(motion.time, res.q - motion.q, res.qd - motion.qd).in_degrees()
        for k, v in e.items():
            assert got[k][i] == pytest.approx(float(v), rel=1e-9, abs=1e-12), (i, k)
        peak = res.joint_load.compression.max()
        assert got["peak_compression_N"][i] == pytest.approx(peak, rel=1e-9), i


def test_a_run_whose_feedforward_fails_is_reported_not_hidden(tmp_path, capsys):
    extra = "[study.parameters.fmax_scale]\ndistribution = 'uniform'\nlow = 0.001\nhigh = 0.002\n"
    path = scenario_file(tmp_path, runs=3, batch=2, extra=extra)
    out = tmp_path / "weak"
    assert main(["study", str(path), "--out", str(out), "--workers", "0", "--no-figures"]) == 1
    got = arrays(out / "study.zarr")
    assert not got["feedforward_ok"].any() and not got["finite"].any()
    assert np.isnan(got["end_position_error_deg"]).all()
    assert "3 runs, 0 finite" in capsys.readouterr().out


MODEL_EXTRA = """
[study.parameters.lopt_scale]
distribution = "uniform"
low = 0.97
high = 1.03
[study.parameters.lopt_scale_IL]
distribution = "uniform"
low = 0.9
high = 1.1
[study.parameters.specific_tension_MPa]
distribution = "uniform"
low = 0.6
high = 0.8
[study.parameters.com_height_scale]
distribution = "uniform"
low = 0.85
high = 1.1
[study.parameters.inertia_scale]
distribution = "lognormal"
median = 1.0
sigma = 0.4
low = 0.5
high = 2.0
"""


def test_length_tension_com_and_inertia_parameters_resolve_each_run(tmp_path):
    """A run with scaled optimal (and slack) lengths, its own specific tension, a moved COM
    and a scaled central inertia equals simulate() on that model, built here by hand, with
    its own static optimisation, and differs from the scenario's model."""
    import dataclasses

    from spinestab.forward.measures import error_measures
    from spinestab.forward.reflex import reflex_gains
    from spinestab.forward.simulate import simulate
    from spinestab.optimize.static import static_optimization
    from spinestab.scenario.build import build

    path = scenario_file(tmp_path, runs=4, batch=3, extra=MODEL_EXTRA)
    prep = prepare_study(load_scenario(path))
    assert prep.design.names[:5] == (
        "lopt_scale",
        "lopt_scale_IL",
        "specific_tension_MPa",
        "com_height_scale",
        "inertia_scale",
    )
    out = run_study(prep, tmp_path / "ff", workers=0)
    got = arrays(out.store)
    assert got["feedforward_ok"].all() and got["finite"].all()
    with xr.open_zarr(out.store, chunks=None) as ds:
        assert ds["specific_tension_MPa"].attrs["units"] == "MPa"
    model, motion, ext = build(prep.scenario)
    m, c, J = model.body.mass, np.array(model.body.com_T), np.array(model.body.inertia_T)
    for i in (0, 3):
        s_l, s_il, sigma, s_com, s_in, gain, delay_lt, magnitude = prep.design.values[i]
        f = np.where(model.group_mask("IL"), s_l * s_il, s_l)
        c2 = c * np.array([1.0, s_com, 1.0])
        point = lambda x: m * (np.dot(x, x) * np.eye(3) - np.outer(x, x))  # noqa: E731
        mod = model.replace(
            muscles={
                "optimal_length": model.muscles.optimal_length * f,
                "passive_slack_length": model.muscles.passive_slack_length * f,
            },
            params={"specific_tension": sigma * 1e6},
            body={"com_T": c2, "inertia_T": (J - point(c)) * s_in + point(c2)},
        )
        rx = reflex_gains(mod, gain=gain, delay=0.020)
        rx = dataclasses.replace(rx, delay=np.where(mod.group_mask("LT"), delay_lt * 1e-3, 0.020))
        pert = prep.scenario.perturbation.perturbation(magnitude=magnitude)
        so = static_optimization(mod, motion, external_moment_T=ext)
        res = simulate(mod, so, reflex=rx, perturbation=pert)
        e = error_measures(motion.time, res.q - motion.q, res.qd - motion.qd).in_degrees()
        for k, v in e.items():
            assert got[k][i] == pytest.approx(float(v), rel=1e-9, abs=1e-12), (i, k)
        base = simulate(
            model,
            static_optimization(model, motion, external_moment_T=ext),
            reflex=dataclasses.replace(rx, gain=reflex_gains(model, gain=gain).gain),
            perturbation=pert,
        )
        e0 = error_measures(motion.time, base.q - motion.q, base.qd - motion.qd).in_degrees()
        assert abs(got["peak_position_error_deg"][i] - e0["peak_position_error_deg"]) > 1e-6


def test_model_parameters_by_hand():
    """specific_tension_MPa is fmax_scale by another name; COM and inertia follow the
    parallel-axis theorem; scales of 1 give the model back."""
    from spinestab.io.muscle_table import load_model
    from spinestab.study.design import central_inertia, model_for_run

    model = load_model()
    a = model_for_run(model, {"specific_tension_MPa": 0.55 * 1.3})
    b = model_for_run(model, {"fmax_scale": 1.3})
    np.testing.assert_allclose(a.f_max, b.f_max, rtol=1e-15)
    same = model_for_run(model, {"com_height_scale": 1.0, "inertia_scale": 1.0, "lopt_scale": 1.0})
    np.testing.assert_allclose(same.body.inertia_T, model.body.inertia_T, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(same.muscles.optimal_length, model.muscles.optimal_length)
    # COM 0.35 m -> 0.28 m on Y: I_X and I_Z about L5-S1 lose m (0.35^2 - 0.28^2), I_Y keeps.
    low = model_for_run(model, {"com_height_scale": 0.8})
    d = model.body.mass * (0.35**2 - 0.28**2)
    np.testing.assert_allclose(
        np.diag(low.body.inertia_T), np.diag(model.body.inertia_T) - [d, 0.0, d], rtol=1e-12
    )
    np.testing.assert_allclose(low.body.com_T, [0.0, 0.28, 0.0], rtol=1e-15)
    np.testing.assert_allclose(central_inertia(low), central_inertia(model), atol=1e-12)
    two = model_for_run(model, {"inertia_scale": 2.0, "trunk_mass_scale": 1.5})
    np.testing.assert_allclose(central_inertia(two), 3.0 * central_inertia(model), rtol=1e-12)
    assert two.body.mass == pytest.approx(1.5 * model.body.mass, rel=1e-15)
    lo = model_for_run(model, {"lopt_scale_IL": 1.1})
    il = model.group_mask("IL")
    np.testing.assert_allclose(
        lo.muscles.passive_slack_length / lo.muscles.optimal_length,
        model.muscles.passive_slack_length / model.muscles.optimal_length,
        rtol=1e-15,
    )
    np.testing.assert_allclose(
        lo.muscles.optimal_length[il], 1.1 * model.muscles.optimal_length[il], rtol=1e-15
    )
    np.testing.assert_array_equal(lo.muscles.optimal_length[~il], model.muscles.optimal_length[~il])


def test_perturbation_direction_is_a_forward_parameter(tmp_path):
    """A sampled pulse direction turns the [perturbation] flexion pulse about the trunk's
    long axis (90 deg: right lateral bending); the runs share the scenario's feed-forward
    and equal simulate() with that direction."""
    import dataclasses

    from spinestab.forward.measures import error_measures
    from spinestab.forward.reflex import reflex_gains
    from spinestab.forward.simulate import simulate
    from spinestab.optimize.static import static_optimization
    from spinestab.scenario.build import build

    extra = (
        "[study.parameters.perturbation_direction_deg]\ndistribution = 'uniform'\n"
        "low = -180.0\nhigh = 180.0\n"
    )
    prep = prepare_study(load_scenario(scenario_file(tmp_path, runs=5, batch=2, extra=extra)))
    assert prep.context.feedforward is None
    out = run_study(prep, tmp_path / "dir", workers=0)
    got = arrays(out.store)
    model, motion, ext = build(prep.scenario)
    so = static_optimization(model, motion, external_moment_T=ext)
    for i in range(5):
        gain, delay_lt, magnitude, angle = prep.design.values[i]
        rx = reflex_gains(model, gain=gain, delay=0.020)
        rx = dataclasses.replace(rx, delay=np.where(model.group_mask("LT"), delay_lt * 1e-3, 0.020))
        a = np.deg2rad(angle)
        pert = dataclasses.replace(
            prep.scenario.perturbation.perturbation(magnitude=magnitude),
            direction=np.array([np.sin(a), 0.0, -np.cos(a)]),
        )
        res = simulate(model, so, reflex=rx, perturbation=pert)
        e = error_measures(motion.time, res.q - motion.q, res.qd - motion.qd).in_degrees()
        for k, v in e.items():
            assert got[k][i] == pytest.approx(float(v), rel=1e-9, abs=1e-12), (i, k)
    with xr.open_zarr(out.store, chunks=None) as ds:
        assert ds["perturbation_direction_deg"].attrs["units"] == "deg"


@pytest.mark.slow
def test_feedforward_runs_on_the_cluster_are_bit_identical(tmp_path):
    prep = prepare_study(load_scenario(scenario_file(tmp_path, runs=8, batch=3, extra=FF_EXTRA)))
    a = run_study(prep, tmp_path / "serial", workers=0).store
    b = run_study(prep, tmp_path / "cluster", workers=2).store
    assert_identical(a, b)


def test_the_current_folder_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = scenario_file(tmp_path, runs=10, batch=10)
    before = sorted(p.name for p in tmp_path.iterdir())
    for out in (".", str(tmp_path), ".."):
        assert main(["study", str(path), "--out", out, "--workers", "0"]) == 2
        assert "output folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.slow
def test_an_existing_cluster_by_its_scheduler_file(reference, tmp_path):
    from distributed import LocalCluster

    prep, ref = reference
    sched = tmp_path / "scheduler.json"
    cluster = LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=":0",
        scheduler_kwargs={"scheduler_file": str(sched)},
    )
    try:
        assert sched.exists()
        out = run_study(prep, tmp_path / "file", scheduler_file=str(sched))
    finally:
        cluster.close()
    assert out.workers == 2
    assert_identical(ref, out.store)


def test_auto_design_runs_the_sweep_of_case2_and_needs_one(tmp_path, capsys):
    out = tmp_path / "case2"
    assert main(["study", "case2", "--out", str(out), "--workers", "0", "--no-figures"]) == 0
    got = arrays(out / "study.zarr")
    np.testing.assert_array_equal(got["gain"], [0, 100, 200, 300, 450, 600, 1000, 2000])
    capsys.readouterr()
    bare = tmp_path / "bare.toml"
    bare.write_text(BASE.split("[study]")[0].format())
    assert main(["study", str(bare), "--out", str(tmp_path / "b"), "--workers", "0"]) == 2
    assert "no design" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_resume_after_an_interrupted_creation_starts_the_store_again(reference, tmp_path):
    """A study stopped while its store was being created (the marker written, the store
    only a temporary leftover) resumes from scratch, and the leftover goes."""
    prep, ref = reference
    out = tmp_path / "early"
    folder = store_mod.claim_folder(out, prep.fingerprint())
    folder.release()
    leftover = out / ".study.zarr.999999.tmp"
    leftover.mkdir()
    (leftover / ".zgroup").write_text("{}")
    res = run_study(prep, out, workers=0, resume=True)
    assert res.batches_run == prep.design.n_batches and not leftover.exists()
    assert_identical(ref, res.store)


@pytest.mark.slow
def test_length_inertia_and_direction_runs_on_the_cluster_are_bit_identical(tmp_path):
    extra = MODEL_EXTRA + (
        "[study.parameters.perturbation_direction_deg]\ndistribution = 'uniform'\n"
        "low = -180.0\nhigh = 180.0\n"
    )
    prep = prepare_study(load_scenario(scenario_file(tmp_path, runs=6, batch=4, extra=extra)))
    a = run_study(prep, tmp_path / "serial", workers=0).store
    b = run_study(prep, tmp_path / "cluster", workers=2).store
    assert_identical(a, b)


class _SignalsWhenRead:
    """Values that send a real SIGINT to this process when they are read (in the middle of
    a batch's write, as an interruption can)."""

    ndim = 1

    def __init__(self, values):
        self.values = values

    def __array__(self, dtype=None, copy=None):
        signal.raise_signal(signal.SIGINT)
        return np.asarray(self.values, dtype=dtype)


def test_a_study_whose_interrupt_python_dropped_stops_after_its_batch(
    tmp_path, capsys, monkeypatch
):
    # A Ctrl-C whose KeyboardInterrupt came while the main thread ran a weakref callback or
    # a finalizer was dropped by Python, and the study went on to its end. The command
    # notes it, and the study stops after the batch it was writing: exit 130, its one
    # line, no traceback, that batch kept; --resume runs the others.
    real = store_mod.write_batch
    calls = []

    def interrupted_on_the_way(*args, **kwargs):
        calls.append(args[1])
        if len(calls) == 1:
            drop_in_weakref_callback(raise_interrupt)  # the exception: dropped by Python
        return real(*args, **kwargs)

    monkeypatch.setattr(store_mod, "write_batch", interrupted_on_the_way)
    scenario = scenario_file(tmp_path, runs=6, batch=2)
    out = tmp_path / "out"
    argv = ["study", str(scenario), "--out", str(out), "--workers", "0", "--no-figures"]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert (
        err.strip()
        .splitlines()[-1]
        .startswith(
            "spinestab: error: interrupted (SIGINT); the batches written so far are kept in"
        )
    )
    assert "Traceback" not in err and "Exception ignored" not in err
    assert store_mod.done_batches(out / "study.zarr").tolist() == [True, False, False]
    assert main([*argv, "--resume"]) == 0  # nothing left pending
    assert store_mod.done_batches(out / "study.zarr").tolist() == [True, True, True]
    assert calls == [0, 1, 2]


def test_a_study_whose_pulse_misses_the_motion_names_its_file(tmp_path, capsys):
    """The forward part's checks (here a pulse onset after the motion) name the scenario
    file, as the command's other scenario errors do."""
    path = scenario_file(tmp_path, runs=6, batch=2)
    path.write_text(path.read_text().replace("onset_s = 0.1", "onset_s = 5.0"))
    code = main(["study", str(path), "--out", str(tmp_path / "out"), "--workers", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err[-1].startswith(f"spinestab: error: {path}: perturbation: an onset")
    assert not (tmp_path / "out").exists()


def test_a_dangling_link_as_the_study_folder_is_named(tmp_path, capsys):
    link = tmp_path / "out"
    link.symlink_to("nowhere")
    argv = ["study", str(scenario_file(tmp_path, runs=6, batch=2)), "--out", str(link)]
    assert main([*argv, "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert "is a symbolic link to" in err and "which does not exist" in err, err
    assert link.is_symlink() and not (tmp_path / "nowhere").exists()


def test_an_interrupt_before_the_first_batch_says_nothing_was_kept(tmp_path, capsys, monkeypatch):
    """Ctrl-C before any batch was written: the new folder is gone, and the message does
    not send the user to a --resume of it (it said the batches were kept there)."""

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(store_mod, "write_batch", interrupted)
    out = tmp_path / "out"
    argv = ["study", str(scenario_file(tmp_path, runs=6, batch=2)), "--out", str(out)]
    assert main([*argv, "--workers", "0", "--no-figures"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (
        "spinestab: error: interrupted (SIGINT) before the first batch was written; "
        "nothing was kept"
    )
    assert not out.exists()


def _gain_sweep(n: int, *, batch_size: int):
    """A sweep design of ``n`` gains 0, 1, ... in batches of ``batch_size``."""
    from spinestab.study.design import Design

    return Design(
        kind="sweep",
        names=("gain",),
        values=np.arange(float(n))[:, None],
        batch_size=batch_size,
        seed=None,
        sampling=None,
        description={},
    )


class _SignalsWhenEncoded(np.ndarray):
    """An attribute value that sends a real SIGINT to this process when the store's metadata
    is encoded (inside the store's creation, as an interruption can come)."""

    def tolist(self):
        signal.raise_signal(signal.SIGINT)
        return super().tolist()


def test_a_signal_while_the_store_is_created_leaves_neither_store_nor_leftover(tmp_path):
    # The signal waits for the write (zarr's writes are not cut) and comes right after it:
    # the store written aside went unrenamed and stayed as a hidden leftover until the next
    # start. Now it goes with the interruption.
    design = _gain_sweep(4, batch_size=2)
    path = tmp_path / "study.zarr"
    attrs = {"marker": np.arange(3.0).view(_SignalsWhenEncoded)}
    with pytest.raises(KeyboardInterrupt):
        store_mod.create_store(path, design=design, groups=("ES",), measures=("rms",), attrs=attrs)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    store_mod.create_store(path, design=design, groups=("ES",), measures=("rms",), attrs={})
    assert store_mod.done_batches(path).tolist() == [False, False]


def test_a_signal_during_a_batch_write_waits_until_the_batch_is_marked_done(tmp_path):
    # Cut in the middle, zarr's writes went on in its I/O thread while the interpreter shut
    # down, and `spinestab study` printed their failure with a traceback after Ctrl-C. The
    # batch is now written and marked done first; the KeyboardInterrupt comes after.
    import xarray as xr

    design = _gain_sweep(6, batch_size=3)
    path = tmp_path / "study.zarr"
    store_mod.create_store(path, design=design, groups=("ES",), measures=("rms_error",), attrs={})
    result = {
        "rms_error": _SignalsWhenRead([1.0, 2.0, 3.0]),
        "peak_feedback": np.full((3, 1), 0.5),
        "finite": np.ones(3, dtype=bool),
        "kernel_s": 0.0,
        "batch_s": 0.0,
    }
    with pytest.raises(KeyboardInterrupt):
        store_mod.write_batch(path, 0, design.batch(0), result)
    assert store_mod.done_batches(path).tolist() == [True, False]
    with xr.open_zarr(path, consolidated=True) as ds:
        np.testing.assert_array_equal(ds.rms_error.values[:3], [1.0, 2.0, 3.0])
        assert np.isnan(ds.rms_error.values[3:]).all()


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        ("figures/my_notes.txt", "figures/my_notes.txt"),
        ("study.zarr/mine/keep.txt", "study.zarr/mine"),
        (".study.zarr.backup-notes", ".study.zarr.backup-notes"),
    ],
)
def test_overwrite_refuses_a_study_folder_with_a_users_file_inside(tmp_path, extra, named):
    """--overwrite replaces a study folder only when everything in it is the study's: a
    user's note in figures/, a folder of their own in the store, or a top-level name that
    merely starts like the store's temporary were deleted with the old study. Now the
    study is refused, naming the file, and nothing is touched; without it the folder is
    replaced."""
    from spinestab.errors import InputError

    prep = prepare_study(load_scenario(scenario_file(tmp_path, runs=20, batch=10)))
    out = tmp_path / "st"
    run_study(prep, out, workers=0)
    user = out / extra
    user.parent.mkdir(parents=True, exist_ok=True)
    user.write_text("mine")
    with pytest.raises(InputError, match=f"did not write \\({named}\\)"):
        run_study(prep, out, workers=0, overwrite=True)
    assert user.read_text() == "mine"
    assert json.loads((out / store_mod.MARKER).read_text())["status"] == "complete"
    user.unlink()
    if user.parent != out and not any(user.parent.iterdir()):
        user.parent.rmdir()
    run_study(prep, out, workers=0, overwrite=True)
    assert json.loads((out / store_mod.MARKER).read_text())["status"] == "complete"


def test_a_study_interrupted_while_its_figures_are_drawn_is_finished_by_resume(
    tmp_path, capsys, monkeypatch
):
    """The summaries and figures are written before the study is marked complete and while
    its folder is held: a Ctrl-C (a real SIGINT) while the figures are drawn said "no
    results were published" over a complete store and one figure of four, and the folder
    was free for another process to replace mid-write. Now the study says what is kept and
    how to go on, stays in progress, and --resume writes every figure."""
    from spinestab import plot

    real = plot.save_study_figures

    def interrupted(digest, folder):
        folder.mkdir(parents=True, exist_ok=True)
        real(digest, folder)  # the figures, then Ctrl-C before the command reports
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)  # the signal's KeyboardInterrupt arrives here

    monkeypatch.setattr(plot, "save_study_figures", interrupted)
    scenario = scenario_file(tmp_path, runs=6, batch=2)
    out = tmp_path / "out"
    argv = ["study", str(scenario), "--out", str(out), "--workers", "0"]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "the batches written so far are kept" in err and "--resume" in err
    assert json.loads((out / store_mod.MARKER).read_text())["status"] == "in_progress"
    monkeypatch.setattr(plot, "save_study_figures", real)
    assert main([*argv, "--resume"]) == 0
    assert json.loads((out / store_mod.MARKER).read_text())["status"] == "complete"
    assert (out / "summary.md").is_file() and (out / "figures" / "histograms.png").is_file()


# ----------------------------------------------------------- --overwrite keeps the old study


def _complete_study(tmp_path, out, *, runs=6, batch=2, seed_text=None):
    """A complete study in ``out`` from the CLI (figures off), and its files' bytes."""
    from conftest import tree

    scenario = scenario_file(tmp_path, runs=runs, batch=batch)
    if seed_text is not None:
        scenario.write_text(scenario.read_text().replace("seed = 3", seed_text))
    argv = ["study", str(scenario), "--out", str(out), "--workers", "0", "--no-figures"]
    assert main(argv) == 0
    return argv, tree(out)


def _interrupt_first_batch(monkeypatch):
    """``write_batch`` interrupted (KeyboardInterrupt) at its first call."""

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(store_mod, "write_batch", interrupted)


def _stop_at_the_second_batch(monkeypatch):
    """``write_batch`` interrupted (KeyboardInterrupt) at each second call, counted in the
    list returned with the real one."""
    real = store_mod.write_batch
    calls: list[int] = []

    def stopping(*args, **kwargs):
        calls.append(args[1])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(store_mod, "write_batch", stopping)
    return real, calls


def test_overwrite_keeps_the_complete_study_until_the_new_one_is_complete(
    tmp_path, capsys, monkeypatch
):
    """The study --overwrite replaces is moved aside into .spinestab-replaced, whole, while
    the new one runs (it was deleted as the new study started), and goes once the new
    study is complete: the folder then holds the new study alone."""
    from conftest import tree

    out = tmp_path / "st"
    argv, old = _complete_study(tmp_path, out)
    seen = []
    real = store_mod.write_batch

    def looking(*args, **kwargs):
        seen.append(tree(out / store_mod.REPLACED))
        return real(*args, **kwargs)

    monkeypatch.setattr(store_mod, "write_batch", looking)
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 0
    assert len(seen) == 3 and all(kept == old for kept in seen)
    assert not (out / store_mod.REPLACED).exists()
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(old_name for old_name in {n.split("/")[0] for n in old})
    marker = json.loads((out / store_mod.MARKER).read_text())
    assert marker["status"] == "complete"
    # A fresh marker: the new study's creation time, not the replaced one's.
    assert marker["created_utc"] >= json.loads(old[store_mod.MARKER])["updated_utc"]


def test_an_overwrite_interrupted_before_its_first_batch_puts_the_old_study_back(
    tmp_path, capsys, monkeypatch
):
    from conftest import tree

    out = tmp_path / "st"
    argv, old = _complete_study(tmp_path, out)
    _interrupt_first_batch(monkeypatch)
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (
        f"spinestab: error: interrupted (SIGINT) before the first batch was written; "
        f"the study in {out} is as it was"
    )
    assert tree(out) == old


def test_an_overwrite_interrupted_after_a_batch_keeps_both_until_resume_completes(
    tmp_path, capsys, monkeypatch
):
    """Stopped after its first batch, the new study is resumable and the old one is still
    whole in .spinestab-replaced (the message says where); --resume completes the new
    study and removes the old one."""
    from conftest import tree

    out = tmp_path / "st"
    argv, old = _complete_study(tmp_path, out, seed_text="seed = 4")
    real, calls = _stop_at_the_second_batch(monkeypatch)
    new_argv = list(argv)
    new_argv[1] = str(scenario_file(tmp_path, runs=6, batch=2, name="new.toml"))
    capsys.readouterr()
    assert main([*new_argv, "--overwrite"]) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    kept = out / store_mod.REPLACED
    assert f"kept in {out} (the study it replaces stays in {kept} until this one" in err
    assert tree(kept) == old
    assert store_mod.folder_status(out) == "in_progress"
    monkeypatch.setattr(store_mod, "write_batch", real)
    assert main([*new_argv, "--resume"]) == 0
    assert not kept.exists() and store_mod.folder_status(out) == "complete"
    assert store_mod.done_batches(out / "study.zarr").all()


def test_overwriting_a_study_in_progress_keeps_the_complete_one_it_replaced(
    tmp_path, capsys, monkeypatch
):
    """A second --overwrite while the first one's study is in progress removes that
    partial study, not the complete study kept from before it."""
    from conftest import tree

    out = tmp_path / "st"
    argv, old = _complete_study(tmp_path, out)
    real, calls = _stop_at_the_second_batch(monkeypatch)
    assert main([*argv, "--overwrite"]) == 130
    calls.clear()
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 130  # stopped after its first batch again
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"(the complete study an earlier --overwrite kept stays in {out}" in err, err
    assert tree(out / store_mod.REPLACED) == old
    first = tmp_path / "first.zarr"
    shutil.copytree(out / store_mod.REPLACED / "study.zarr", first)
    monkeypatch.setattr(store_mod, "write_batch", real)
    assert main([*argv, "--overwrite"]) == 0
    assert not (out / store_mod.REPLACED).exists()
    assert_identical(first, out / "study.zarr")  # the same scenario and seed


@pytest.mark.parametrize("marker_moved", [False, True])
def test_a_move_cut_part_way_is_finished_by_the_next_claim(tmp_path, marker_moved):
    """A SIGKILL part-way through the move into .spinestab-replaced (signals wait; a kill
    does not) leaves some entries in the kept folder: without its marker they belong to
    the study at the top; with it and no marker at the top the new study never began.
    The next claim moves them back, and the study is as it was."""
    from conftest import tree
    from spinestab.errors import InputError

    out = tmp_path / "st"
    _, old = _complete_study(tmp_path, out)
    kept = out / store_mod.REPLACED
    kept.mkdir()
    os.rename(out / "study.zarr", kept / "study.zarr")
    if marker_moved:
        for name in ("summary.md", "summary.csv", "sensitivity.csv", "scenario.toml"):
            if (out / name).exists():
                os.rename(out / name, kept / name)
        os.rename(out / store_mod.MARKER, kept / store_mod.MARKER)
    prep = prepare_study(load_scenario(tmp_path / "s.toml"))
    with pytest.raises(InputError, match="holds a complete study; pass --overwrite"):
        store_mod.claim_folder(out, prep.fingerprint())
    assert tree(out) == old


def test_a_users_file_in_the_kept_study_is_never_deleted(tmp_path, capsys, monkeypatch):
    """A file the user puts into .spinestab-replaced while the new study runs stays (with
    the kept study) when the new one completes; and a folder holding one is refused by a
    later --overwrite, naming it."""
    out = tmp_path / "st"
    argv, _ = _complete_study(tmp_path, out)
    note = out / store_mod.REPLACED / "notes.txt"
    real = store_mod.write_batch

    def adding(*args, **kwargs):
        if not note.exists():
            note.write_text("mine")
        return real(*args, **kwargs)

    monkeypatch.setattr(store_mod, "write_batch", adding)
    import warnings

    from spinestab.errors import SpinestabWarning

    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("always", SpinestabWarning)  # shown by the command, as run
        assert main([*argv, "--overwrite"]) == 0
    assert (
        f"spinestab: warning: the study this one replaced stays in {note.parent}: it holds "
        "files a study did not write (notes.txt); remove it when it is no longer needed"
    ) in capsys.readouterr().err.splitlines()
    assert note.read_text() == "mine"
    assert (note.parent / store_mod.MARKER).exists()
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 2
    assert f"({store_mod.REPLACED}/notes.txt)" in capsys.readouterr().err
    assert note.read_text() == "mine"


def test_a_signal_while_the_folder_is_claimed_puts_the_old_study_back(tmp_path, monkeypatch):
    """A real SIGINT while --overwrite moves the old study aside waits for the claim, then
    puts the study back as it was and frees the folder (no half-moved study, no lock left)."""
    from conftest import tree

    out = tmp_path / "st"
    _, old = _complete_study(tmp_path, out)
    real = store_mod._move_study

    def signalled(src, dst, *, marker_last):
        real(src, dst, marker_last=marker_last)
        if marker_last:  # the move aside, not the move back
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(store_mod, "_move_study", signalled)
    prep = prepare_study(load_scenario(tmp_path / "s.toml"))
    with pytest.raises(KeyboardInterrupt):
        store_mod.claim_folder(out, prep.fingerprint(), overwrite=True)
    assert tree(out) == old
    monkeypatch.setattr(store_mod, "_move_study", real)
    store_mod.claim_folder(out, prep.fingerprint(), overwrite=True).release()  # not held


def test_a_study_that_fails_says_what_its_folder_holds(tmp_path, capsys, monkeypatch):
    """A full disk while a batch is written: the error, and what the folder holds now (the
    batches kept for --resume, or the replaced study put back); it said only "No space
    left on device"."""
    import errno

    from conftest import tree

    out = tmp_path / "st"
    argv, old = _complete_study(tmp_path, out)
    real = store_mod.write_batch
    calls = []

    def full(*args, **kwargs):
        calls.append(args[1])
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(out / "study.zarr"))
        return real(*args, **kwargs)

    monkeypatch.setattr(store_mod, "write_batch", full)
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(
        f"spinestab: error: No space left on device: {out / 'study.zarr'}; the batches "
        f"written so far are kept in {out} (the study it replaces stays in"
    ), err
    assert err.endswith(f"--out {out} --resume'")
    assert tree(out / store_mod.REPLACED) == old
    calls[:] = [0]  # the next write fails: before the first batch of this study
    assert main([*argv, "--overwrite"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    # The study in progress it replaced is gone (as asked); the one kept before is back.
    assert err == (
        f"spinestab: error: No space left on device: {out / 'study.zarr'}; "
        f"the complete study kept in {out / store_mod.REPLACED} is back in {out} (the study "
        "in progress this one replaced is removed)"
    )
    assert tree(out) == old
    calls[:] = [0]  # and when that complete study is the one replaced: as it was
    assert main([*argv, "--overwrite"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.endswith(f"; the study in {out} is as it was")
    assert tree(out) == old


def test_leftovers_of_a_cut_removal_or_marker_write_are_the_studys_own(tmp_path, capsys):
    """What a SIGKILL or a full disk leaves while a study folder is tidied, a folder being
    removed (renamed aside first) or the marker's temporary, is the study's own: the next
    --overwrite goes ahead and removes it. The marker's temporary was refused as a user's
    file (its pattern had one dot, the file two), so a full disk during --overwrite left a
    folder spinestab refused from then on."""
    out = tmp_path / "st"
    argv, _ = _complete_study(tmp_path, out)
    aside = out / ".spinestab-removing.4242.17"
    (aside / "gain").mkdir(parents=True)
    (aside / "gain" / "0").write_bytes(b"chunk")  # a store array that lost its .zarray
    (out / f".{store_mod.MARKER}.tmp").write_text("")
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 0, capsys.readouterr().err
    assert not aside.exists() and not (out / f".{store_mod.MARKER}.tmp").exists()


def test_a_put_back_that_cannot_be_done_keeps_the_interrupt_and_says_where(
    tmp_path, capsys, monkeypatch
):
    """A file of the user's in the new study's store (so the store stays) blocks putting
    the old study back: the interrupt stays an interrupt (exit 130; the clash replaced it,
    exit 2), nothing moves (the old study whole in .spinestab-replaced; half of it went up
    before), the message says so, and the next run names what is in the way."""
    from conftest import tree

    out = tmp_path / "st"
    argv, old = _complete_study(tmp_path, out)
    real = store_mod.write_batch

    def user_file_then_interrupt(path, *args, **kwargs):
        (path / "mine").mkdir()
        (path / "mine" / "keep.txt").write_text("mine")
        raise KeyboardInterrupt

    monkeypatch.setattr(store_mod, "write_batch", user_file_then_interrupt)
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    kept = out / store_mod.REPLACED
    assert "before the first batch was written; the study it replaced could not be put" in err
    assert f"({str(out / 'study.zarr')!r} in the way): it is kept, whole, in {kept}" in err, err
    assert tree(kept) == old
    assert (out / "study.zarr" / "mine" / "keep.txt").read_text() == "mine"
    monkeypatch.setattr(store_mod, "write_batch", real)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.endswith(
        f"cannot go back there: {str(out / 'study.zarr')!r} in the way; spinestab left both "
        "as they are: move that away and run the command again"
    ), err
    assert tree(kept) == old


def test_an_interrupt_after_the_study_completed_says_it_is_complete(tmp_path, capsys, monkeypatch):
    """A Ctrl-C while the complete study removes the one it replaced waits for the removal
    and comes after the study was complete: the message says so (it sent the user to a
    --resume of a study in progress)."""
    out = tmp_path / "st"
    argv, _ = _complete_study(tmp_path, out)
    real = store_mod._remove

    def signalled(entry, room):
        real(entry, room)
        if entry.name == store_mod.REPLACED:
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(store_mod, "_remove", signalled)
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == (
        f"spinestab: error: interrupted (SIGINT); the study in {out} had been written "
        "(complete) before it"
    )
    assert store_mod.folder_status(out) == "complete"
    assert not (out / store_mod.REPLACED).exists()


@pytest.mark.parametrize("complete", [True, False])
def test_a_file_named_as_the_kept_study_is_the_users(tmp_path, capsys, monkeypatch, complete):
    out = tmp_path / "st"
    if complete:
        argv, _ = _complete_study(tmp_path, out)
    else:
        _stop_at_the_second_batch(monkeypatch)
        argv, _ = (
            ["study", str(scenario_file(tmp_path, runs=6, batch=2)), "--out", str(out)]
            + ["--workers", "0", "--no-figures"],
            None,
        )
        assert main(argv) == 130
    (out / store_mod.REPLACED).write_text("mine")
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 2
    assert f"did not write ({store_mod.REPLACED})" in capsys.readouterr().err
    assert (out / store_mod.REPLACED).read_text() == "mine"


def test_a_claim_that_fails_on_a_full_disk_puts_the_study_back_and_says_so(
    tmp_path, capsys, monkeypatch
):
    import errno

    from conftest import tree

    out = tmp_path / "st"
    argv, old = _complete_study(tmp_path, out)

    def full(self, status, **extra):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path / "x.tmp"))

    monkeypatch.setattr(store_mod.StudyFolder, "_write_marker", full)
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"spinestab: error: cannot claim the study folder {str(out)!r}: No space left on "
        f"device: {out / 'x.tmp'}; it is as it was"
    )
    assert tree(out) == old

    def cannot(self):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self.path))

    monkeypatch.setattr(store_mod.StudyFolder, "abandon", cannot)  # the undo fails too
    assert main([*argv, "--overwrite"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "; undoing it failed too: part of the study may be in" in err, err
    assert "it is as it was" not in err


def test_a_users_file_in_the_kept_folder_stays_when_the_study_is_put_back(
    tmp_path, capsys, monkeypatch
):
    """The old study goes back whole and the message says so; the user's file stays in the
    kept folder (it said the study could not be put back: the folder was not empty)."""
    from conftest import tree

    out = tmp_path / "st"
    argv, old = _complete_study(tmp_path, out)
    real = store_mod.create_store

    def with_a_note(path, **kwargs):
        (path.parent / store_mod.REPLACED / "notes.txt").write_text("mine")
        return real(path, **kwargs)

    monkeypatch.setattr(store_mod, "create_store", with_a_note)
    _interrupt_first_batch(monkeypatch)
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 130
    assert (
        capsys.readouterr()
        .err.strip()
        .splitlines()[-1]
        .endswith(f"the study in {out} is as it was")
    )
    left = tree(out)
    assert left.pop(f"{store_mod.REPLACED}/notes.txt") == b"mine"
    assert left.pop(f"{store_mod.REPLACED}/") == b"" and left == old


def test_a_put_back_or_clean_up_that_fails_is_told_as_it_is(tmp_path, capsys, monkeypatch):
    """When the replaced study cannot be moved back, the message says where it is, whole,
    and how to take it back (it promised that the next run would); when a new study in a
    new folder cannot remove its start, the message names no replaced study."""
    import errno

    from conftest import tree

    out = tmp_path / "st"
    argv, old = _complete_study(tmp_path, out)
    real_move = store_mod._move_study

    def read_only_back(src, dst, *, marker_last):
        if not marker_last:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(dst))
        return real_move(src, dst, marker_last=marker_last)

    monkeypatch.setattr(store_mod, "_move_study", read_only_back)
    _interrupt_first_batch(monkeypatch)
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    kept = out / store_mod.REPLACED
    assert f"could not be put back (Read-only file system: {out}): it is kept, whole, in" in err
    assert "puts it back" not in err and "remove this study's entries" in err, err
    assert tree(kept) == old

    monkeypatch.setattr(store_mod, "_move_study", real_move)

    def cannot_remove(folder, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(folder))

    monkeypatch.setattr(store_mod, "_remove_own", cannot_remove)
    fresh = tmp_path / "fresh"
    argv2 = [argv[0], argv[1], "--out", str(fresh), *argv[4:]]
    assert main(argv2) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.endswith(
        f"what it had begun in {fresh} could not be removed (Read-only file system: {fresh}): "
        "a study in progress without batches"
    ), err


def test_a_second_interrupt_while_the_study_is_tidied_keeps_the_true_message(
    tmp_path, capsys, monkeypatch
):
    """A second Ctrl-C right after the first, while the ended study looks at what it left:
    it waits, and the message is still what the folder holds (it said "before the study
    began; nothing was written" over a kept batch)."""
    out = tmp_path / "st"
    _stop_at_the_second_batch(monkeypatch)
    real_done = store_mod.done_batches
    signalled = []

    def done_then_signal(path):
        if signalled == [] and store_mod.folder_status(out) == "in_progress":
            signalled.append(True)
            signal.raise_signal(signal.SIGINT)
        return real_done(path)

    scenario = scenario_file(tmp_path, runs=6, batch=2)
    argv = ["study", str(scenario), "--out", str(out), "--workers", "0", "--no-figures"]
    real_stop = store_mod.write_batch
    calls = []

    def stop_then_arm(*args, **kwargs):
        calls.append(args[1])
        if len(calls) == 2:
            monkeypatch.setattr(store_mod, "done_batches", done_then_signal)
        return real_stop(*args, **kwargs)

    monkeypatch.setattr(store_mod, "write_batch", stop_then_arm)
    assert main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert signalled and "the batches written so far are kept in" in err, err


def test_a_folder_named_like_a_study_file_is_the_users(tmp_path, capsys):
    """A folder of the user's named like a summary file (sensitivity.csv/) was taken for
    the study's and deleted by --overwrite; and a folder with a removal leftover's name in
    a folder that is not a study's is never touched."""
    out = tmp_path / "st"
    argv, _ = _complete_study(tmp_path, out)
    (out / "sensitivity.csv").unlink(missing_ok=True)
    (out / "sensitivity.csv").mkdir()
    (out / "sensitivity.csv" / "mine.txt").write_text("mine")
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 2
    assert "did not write (sensitivity.csv)" in capsys.readouterr().err
    assert (out / "sensitivity.csv" / "mine.txt").read_text() == "mine"

    other = tmp_path / "other"
    (other / ".spinestab-removing.1.2").mkdir(parents=True)
    (other / ".spinestab-removing.1.2" / "mine.txt").write_text("mine")
    argv2 = [argv[0], argv[1], "--out", str(other), *argv[4:]]
    assert main(argv2) == 2
    assert "not a spinestab study folder" in capsys.readouterr().err
    assert (other / ".spinestab-removing.1.2" / "mine.txt").read_text() == "mine"
