"""Benchmark: the first `spinestab reproduce` after installation against a warm run.

Run ``python benchmarks/bench_first_run.py [EXTRA_ARGS ...]`` (e.g. ``--no-figures``).
Both runs are real processes of the same command writing into a temporary folder; the
first starts with an empty kernel cache, the second finds the cache the first wrote. The
cache is a fresh ``NUMBA_CACHE_DIR`` (numba prefers it to the ``__pycache__`` next to
``spinestab/forward/kernels.py``), so the installed cache is neither used nor touched.
Printed: the wall and CPU time of each run, the load average of the machine before each (the
ratio depends on what else runs on the cores: repeat and report the range), and their ratio
(target: first <= 1.5 x warm).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def timed(cmd: list[str], env: dict) -> tuple[float, float, float]:
    """Wall and CPU time [s] of one command (CPU of the process and its children), and the
    one-minute load average before it."""
    load = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, load


def main(extra: list[str]) -> None:
    exe = Path(sys.executable).with_name("spinestab")
    base = [str(exe)] if exe.exists() else [sys.executable, "-m", "spinestab"]
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba-cache"))
        cmd = [*base, "reproduce", "--out", str(Path(tmp) / "out"), "--overwrite", *extra]
        cold = timed(cmd, env)
        warm = timed(cmd, env)
    print(f"command: spinestab reproduce {' '.join(extra)}".rstrip())
    print(
        f"first run (empty kernel cache): {cold[0]:6.1f} s wall, {cold[1]:6.1f} s CPU "
        f"(load average before {cold[2]:.1f})"
    )
    print(
        f"warm run (cache from the first): {warm[0]:6.1f} s wall, {warm[1]:6.1f} s CPU "
        f"(load average before {warm[2]:.1f})"
    )
    print(
        f"ratio: {cold[0] / warm[0]:.2f} x wall (target 1.5), {cold[1] / warm[1]:.2f} x CPU; "
        f"load average now {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
