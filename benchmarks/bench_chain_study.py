"""Benchmark: a parameter study of the lumbar chain's forward run (``spinestab study`` on a
chain scenario) against the chain sweep of the same runs in the same process.

The task: the paper's movement (0 -> 60 deg flexion in 1 s at 1 kHz) over the rhythm's
angles with independent levels, the paper's pulse, a Monte-Carlo design of ``RUNS`` runs
over gain (0-400), delay (10-40 ms) and pulse magnitude (20-40 N·m), batches of
``BATCH``. Printed, wall time (``time.perf_counter``; the machine is shared: compare the
ratios of one run of this script):

* the reference: :func:`~spinestab.forward.chain_sweep.chain_sweep` of the design's rows,
  one thread and one thread per core;
* the study in this process (``workers=0``: the batches in turn, each on a thread per
  core), end to end with the store;
* ``spinestab study --workers 0`` of the same scenario in a real process (the command a
  user runs, with its summaries and figures, from the interpreter's start), its peak
  memory, and that its store holds run_study's numbers;
* the study on an embedded Dask LocalCluster of one worker per core (the cluster's start,
  each worker's load of the compiled kernels and the store included);
* that every store holds the same numbers as the reference (bit for bit);
* a tenth of the runs with the chain's strength and disc stiffness sampled too (each run
  its own chain and static optimisation), in this process, against the same design
  without them.

Run ``python benchmarks/bench_chain_study.py [RUNS]`` (``--only-chain-parameters``: only
the last part, with ``RUNS`` runs).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

SCENARIO = """
name = "chain-study-bench"
[chain]
mode = "independent"
[motion]
type = "point_to_point"
target_deg = {{ flexion = 60.0 }}
duration_s = 1.0
rate_hz = 1000.0
[reflex]
enabled = true
[perturbation]
enabled = true
[study]
runs = {runs}
seed = 1
batch_size = {batch}
[study.parameters.gain]
distribution = "uniform"
low = 0.0
high = 400.0
[study.parameters.delay_ms]
distribution = "uniform"
low = 10.0
high = 40.0
[study.parameters.perturbation_magnitude_Nm]
distribution = "uniform"
low = 20.0
high = 40.0
"""


def main(runs: int) -> None:
    import xarray as xr

    from spinestab.forked import machine_cores
    from spinestab.forward.chain_sweep import chain_sweep
    from spinestab.scenario.chain import load_chain_scenario
    from spinestab.study.engine import prepare_chain_study, run_study

    cores = machine_cores()
    batch = max(1, runs // 8)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "chain-study.toml"
        path.write_text(SCENARIO.format(runs=runs, batch=batch))
        t0 = time.perf_counter()
        prep = prepare_chain_study(load_chain_scenario(path))
        print(
            f"prepare (chain static optimisation of 1001 frames, design): "
            f"{time.perf_counter() - t0:.2f} s"
        )
        ctx = prep.context
        spec = ctx.spec(prep.design.names, prep.design.values)
        ctx.run(prep.design.names, prep.design.values[:1], 1)  # the kernels loaded first
        ref = {}
        for threads in (1, cores):
            t0 = time.perf_counter()
            ref[threads] = chain_sweep(
                ctx.model,
                ctx.activation,
                ctx.time,
                ctx.q,
                ctx.qd,
                spec,
                mode=ctx.mode,
                external_moment_S=ctx.external_moment_S,
                options=ctx.options,
                threads=threads,
                desired_length=ctx.desired_length,  # the study's runs take the feed-forward's
            )
            wall = time.perf_counter() - t0
            ref[(threads, "s")] = wall
            print(
                f"chain_sweep, {threads} thread(s): {wall:6.2f} s "
                f"({1e3 * wall / runs:5.1f} ms per run)"
            )
        out = {}

        def report(where: str, wall: float) -> None:
            print(
                f"{where}: {wall:6.2f} s end to end ({runs / wall:5.1f} runs/s; "
                f"{wall / ref[(cores, 's')]:.2f} x chain_sweep on {cores} threads, "
                f"{wall / ref[(1, 's')]:.2f} x on 1)"
            )

        for workers in (0, cores):
            t0 = time.perf_counter()
            outcome = run_study(prep, Path(tmp) / f"study-{workers}", workers=workers)
            out[workers] = outcome.store
            where = "this process" if workers == 0 else f"LocalCluster of {workers} workers"
            report(f"study in {where}", time.perf_counter() - t0)
            if workers == 0:
                # The command a user runs: the study with the summaries and figures, from
                # the start of the interpreter; its own peak memory (wait4's usage of it).
                t0 = time.perf_counter()
                proc = subprocess.Popen(
                    [sys.executable, "-m", "spinestab", "study", str(path), "--out",
                     str(Path(tmp) / "cli"), "--workers", "0"],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                )  # fmt: skip
                _, status, usage = os.wait4(proc.pid, 0)
                proc.returncode = os.waitstatus_to_exitcode(status)
                assert proc.returncode == 0, proc.returncode
                report("spinestab study --workers 0", time.perf_counter() - t0)
                print(f"  its peak memory: {usage.ru_maxrss / 1024:.0f} MB")
                with xr.open_zarr(Path(tmp) / "cli" / "study.zarr", chunks=None) as a:
                    with xr.open_zarr(outcome.store, chunks=None) as b:
                        same = all(np.array_equal(a[m].values, b[m].values) for m in ctx.measures)
                print(f"  its store the same numbers as run_study's: {same}")
        expected = ref[1].level_measures.in_degrees()["end_position_error_deg"][:, 0]
        for workers, store in out.items():
            with xr.open_zarr(store, chunks=None) as ds:
                got = np.asarray(ds["L5_S1_end_position_error_deg"].values)
            same = np.array_equal(got.view(np.int64), expected.view(np.int64))
            print(f"  workers={workers}: L5-S1 end errors the same bits as chain_sweep: {same}")
        chain_parameters(Path(tmp), max(2, runs // 10), cores)


#: The chain's strength and disc stiffness sampled too: every run solves its own chain.
#: Within these ranges every run's static optimisation solves every frame; a weaker or
#: stiffer chain leaves frames of the paper's flexion unsolved at some level (the run is
#: then reported with NaN measures, after the optimiser's slower path on those frames:
#: 0.3-3.3 s per run here instead of 0.06).
CHAIN_PARAMETERS = """
[study.parameters.fmax_scale]
distribution = "uniform"
low = 1.0
high = 1.2
[study.parameters.passive_stiffness_scale]
distribution = "uniform"
low = 0.5
high = 1.0
"""


def chain_parameters(tmp: Path, runs: int, cores: int) -> None:
    """The same design with the chain's parameters, in this process: each run's static
    optimisation of 1001 frames and forward run, against the forward runs alone."""
    from spinestab.scenario.chain import load_chain_scenario
    from spinestab.study.engine import prepare_chain_study, run_study

    preps = {}
    for label, extra in (("forward only", ""), ("with chain parameters", CHAIN_PARAMETERS)):
        path = tmp / f"chain-parameters-{len(extra)}.toml"
        path.write_text(SCENARIO.format(runs=runs, batch=max(1, runs // 2)) + extra)
        preps[label] = prepare_chain_study(load_chain_scenario(path))
    # The store's libraries imported and both paths' kernels loaded before the timings.
    for prep in preps.values():
        run_study(prep, tmp / f"warm-{id(prep)}", workers=0)
    timings: dict[str, float] = {}
    for repeat in range(2):  # alternated; the best of two each
        for label, prep in preps.items():
            t0 = time.perf_counter()
            run_study(prep, tmp / f"study-{id(prep)}-{repeat}", workers=0)
            timings[label] = min(timings.get(label, np.inf), time.perf_counter() - t0)
    for label, wall in timings.items():
        print(
            f"{runs} runs {label} in this process ({cores} threads): {wall:6.2f} s "
            f"({1e3 * wall / runs:5.1f} ms per run, best of 2)"
        )
    ratio = timings["with chain parameters"] / timings["forward only"]
    print(f"  each run's own chain and static optimisation: {ratio:.2f} x the forward runs")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    n = int(args[0]) if args else 200
    if "--only-chain-parameters" in sys.argv:
        from spinestab.forked import machine_cores

        with tempfile.TemporaryDirectory() as tmp:
            chain_parameters(Path(tmp), n, machine_cores())
    else:
        main(n)
