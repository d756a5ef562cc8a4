"""Benchmark: a 1000-run sweep from the command line, end to end, against the kernel alone.

Run ``python benchmarks/bench_sweep_cli.py``. The sweep is the paper's Case 2 (bundled
model, 0 -> 60 deg in 1 s at 1 kHz, 30 N·m pulse) over 100 gains x 10 delays. Printed, in
the same run:

* the kernel's own time: :func:`spinestab.forward.sweep.sweep` on the same 1000 runs (the
  feed-forward solved beforehand, best of two, one thread as the CLI uses),
* ``spinestab run`` of the same scenario as a real process, with and without figures
  (wall time, peak memory, bytes written, best of two each),
* the ratios of the end-to-end times to the kernel's (target: <= 3 with figures).
"""

from __future__ import annotations

import resource
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from spinestab.forward.sweep import sweep
from spinestab.scenario.build import build, build_forward
from spinestab.scenario.document import load_scenario, parse_scenario, scenario_to_toml
from spinestab.study.run import run_scenario

GAINS = [20.0 * k for k in range(100)]
DELAYS_MS = [10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 60.0]


def scenario_text() -> str:
    data = tomllib.loads(scenario_to_toml(load_scenario("case2")))
    data["sweep"] = {"gain": GAINS, "delay_ms": DELAYS_MS, "grid": True}
    return scenario_to_toml(parse_scenario(data, base_dir="."))


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "sweep1000.toml"
        path.write_text(scenario_text(), encoding="utf-8")
        scenario = load_scenario(path)
        model, motion, _ = build(scenario)
        setup = build_forward(scenario, model, motion)
        assert setup is not None and setup.sweep is not None and len(setup.sweep) == 1000
        feedforward = run_scenario(load_scenario("case1")).result  # compiles the kernels
        kernel = []
        for _ in range(2):
            t0 = time.perf_counter()
            sweep(model, feedforward, setup.sweep, options=setup.options)
            kernel.append(time.perf_counter() - t0)
        k = min(kernel)
        print(f"sweep of {len(setup.sweep)} runs, kernel alone (sweep()): {k:.2f} s")
        exe = Path(sys.executable).with_name("spinestab")
        cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "spinestab"]
        for extra, label in (([], "with figures"), (["--no-figures"], "without figures")):
            walls = []
            for i in range(2):
                out = Path(tmp) / f"out_{label.split()[0]}_{i}"
                t0 = time.perf_counter()
                done = subprocess.run(
                    [*cmd, "run", str(path), "--out", str(out), *extra],
                    capture_output=True,
                    text=True,
                )
                walls.append(time.perf_counter() - t0)
                if done.returncode != 0:
                    raise SystemExit(done.stderr)
            peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
            wall = min(walls)
            print(
                f"spinestab run, {label:<16}: {wall:6.2f} s wall, {wall / k:4.1f} x the "
                f"kernel; {folder_bytes(out) / 1e6:6.1f} MB written; peak RSS so far "
                f"{peak:.0f} MB"
            )


if __name__ == "__main__":
    main()
