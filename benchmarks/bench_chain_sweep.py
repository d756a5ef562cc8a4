"""Benchmark: a sweep of forward runs of the five-level lumbar chain, serial and threaded.

Run ``python benchmarks/bench_chain_sweep.py [runs] [rounds]`` (default 100 runs, 3 rounds).
The task is the bundled ``multilevel-case1`` (0 -> 60 deg flexion in 1 s at 1 kHz, the
lumbar rhythm's share at every level, independent levels, min sum a^2 feed-forward), the
paper's 30 N·m pulse at 0.15 s, the runs over ``runs`` gains of the chain's unit reflex
pattern (0 .. 400) at 20 ms. Printed, in the same process:

* :func:`spinestab.forward.chain_sweep.chain_sweep` with one thread and with one per core,
  timed in turn ``rounds`` times (wall and CPU time, the least disturbed round of each);
  the rows of both are checked to be the same bits;
* the threaded sweep's speed-up over the serial one (wall time), against the number of
  cores;
* ``spinestab run`` of the scenario with that ``[sweep]`` as a real process (wall time, once:
  the feed-forward, the forward run, the sweep, tables and figures), next to the serial
  sweep's time.

The machine is shared: compare the ratios, not the absolute times.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from spinestab.analysis.chain_loop import chain_reflex_gains
from spinestab.forked import machine_cores
from spinestab.forward.chain_sweep import chain_sweep
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.sweep import SweepSpec
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.scenario.chain import build_chain_task, load_chain_scenario, parse_chain_scenario
from spinestab.scenario.document import scenario_to_toml


def timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w, time.process_time() - c, out


def main() -> None:
    runs = int(sys.argv[1]) if len(sys.argv) > 1 else 100
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    cores = machine_cores()
    scenario = load_chain_scenario("multilevel-case1")
    task = build_chain_task(scenario)
    model = task.model
    ff = chain_static_optimization(model, task.q, task.qd, task.qdd, mode=scenario.chain.mode)
    spec = SweepSpec(
        gain=list(np.linspace(0.0, 400.0, runs)),
        delay=[0.02],
        perturbation=Perturbation.paper(),
        reflex=chain_reflex_gains(model, gain=1.0),
    )
    t = task.motion.time

    def run(threads):
        return chain_sweep(model, ff, t, task.q, task.qd, spec, threads=threads)

    run(1)  # compiles the kernel or loads it from the disk cache
    serial, threaded = [], []
    for _ in range(rounds):
        serial.append(timed(lambda: run(1)))
        threaded.append(timed(lambda: run(cores)))
    a, b = serial[0][2], threaded[0][2]
    same = np.array_equal(a.peak_compression, b.peak_compression) and np.array_equal(
        a.peak_feedback_activation, b.peak_feedback_activation
    )
    s_wall, s_cpu = min(x[0] for x in serial), min(x[1] for x in serial)
    p_wall, p_cpu = min(x[0] for x in threaded), min(x[1] for x in threaded)
    print(f"chain sweep, {runs} runs of 1 s at 1 kHz, {model.n_muscles} fascicles, {cores} cores")
    print(
        f"one thread     : {s_wall:6.2f} s wall ({1e3 * s_wall / runs:5.1f} ms per run), "
        f"{s_cpu:6.2f} s CPU"
    )
    print(
        f"{cores} threads      : {p_wall:6.2f} s wall ({1e3 * p_wall / runs:5.1f} ms per run), "
        f"{p_cpu:6.2f} s CPU; rows the same bits: {same}"
    )
    print(f"speed-up       : {s_wall / p_wall:.2f} x on {cores} cores (best round of {rounds})")

    data = tomllib.loads(scenario_to_toml(scenario))
    data["reflex"] = {"enabled": True}
    data["perturbation"] = {"enabled": True}
    data["sweep"] = {"gain": list(spec.gain), "delay_ms": [20.0]}
    for key in ("coactivation", "delay_coactivation", "stability"):
        data.pop(key, None)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "chain-sweep.toml"
        path.write_text(scenario_to_toml(parse_chain_scenario(data, base_dir=".")), "utf-8")
        exe = Path(sys.executable).with_name("spinestab")
        cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "spinestab"]
        t0 = time.perf_counter()
        subprocess.run(
            [*cmd, "run", str(path), "--out", str(Path(tmp) / "out")],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=dict(os.environ),
        )
        cli = time.perf_counter() - t0
    print(
        f"spinestab run  : {cli:6.2f} s wall end to end (feed-forward, forward run, the sweep "
        f"on {cores} threads, tables, figures); the serial sweep alone {s_wall:.2f} s"
    )


if __name__ == "__main__":
    main()
