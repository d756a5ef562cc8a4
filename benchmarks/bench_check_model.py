"""Benchmark: `spinestab check-model` on large muscle tables, end to end (a real process).

Run ``python benchmarks/bench_check_model.py [ROWS ...]`` (default 10^4, 10^5 and 10^6
rows). Prints, for each ``spinestab check-model FILE``, the wall time, the time per row and
the peak memory (of the largest run so far; the sizes grow), so that the growth with the
table's size can be read off: linear means a constant time per row (the duplicate-name
check and the per-row output once made it quadratic).
"""

from __future__ import annotations

import csv
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from spinestab.io.muscle_table import REQUIRED_COLUMNS


def write_table(path: Path, rows: int) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(REQUIRED_COLUMNS)
        for i in range(rows):
            z = 0.01 * (i % 7 + 1) * (1 if i % 2 else -1)
            w.writerow([f"m{i}", "ES", "lr"[i % 2], -0.05, 0.0, z, -0.05, 0.3, z, 5.0, 0.3, 0.27])


def main(sizes: list[int]) -> None:
    exe = Path(sys.executable).with_name("spinestab")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "spinestab"]
    print(f"{'rows':>9} {'wall_s':>8} {'us_per_row':>11} {'peak_MB':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            path = Path(tmp) / f"muscles_{n}.csv"
            write_table(path, n)
            t0 = time.perf_counter()
            done = subprocess.run(
                [*cmd, "check-model", str(path)],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            wall = time.perf_counter() - t0
            if done.returncode != 0:
                raise SystemExit(f"check-model failed on {n} rows: {done.stderr.strip()}")
            peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KB -> MB
            print(f"{n:>9} {wall:>8.2f} {wall / n * 1e6:>11.1f} {peak:>8.0f}")


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [10_000, 100_000, 1_000_000])
