"""Benchmark: peak memory of `spinestab run` against the number of frames, end to end.

Run ``python benchmarks/bench_memory.py [SECONDS ...]`` (default 1, 2.5, 5 and 10 s). Each
run is the paper's Case 1 movement stretched to that duration at 1 kHz (no figures), as a
real process; printed are the frames, the peak resident memory of the process and, from a
least-squares line through all points, the memory per frame and the fixed part (the
interpreter and libraries) — the figure to compare with a budget such as 5 KB per frame.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import numpy as np

from spinestab.scenario.document import load_scenario, parse_scenario, scenario_to_toml


def peak_rss_mb(cmd: list[str]) -> float:
    """Peak RSS of one command [MB] (the largest of its processes, as the kernel counts it)."""
    probe = (
        "import resource, subprocess, sys\n"
        "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL)\n"
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe, *cmd], capture_output=True, text=True, check=True
    )
    return float(done.stdout.split()[-1])


def main(durations: list[float]) -> None:
    exe = Path(sys.executable).with_name("spinestab")
    base = [str(exe)] if exe.exists() else [sys.executable, "-m", "spinestab"]
    frames, peaks = [], []
    with tempfile.TemporaryDirectory() as tmp:
        print(f"{'duration_s':>10} {'frames':>7} {'peak_MB':>8}")
        for duration in durations:
            data = tomllib.loads(scenario_to_toml(load_scenario("case1")))
            data["motion"]["duration_s"] = duration
            path = Path(tmp) / f"case1_{duration:g}s.toml"
            path.write_text(scenario_to_toml(parse_scenario(data, base_dir=".")))
            out = Path(tmp) / f"out_{duration:g}"
            peak = peak_rss_mb([*base, "run", str(path), "--out", str(out), "--no-figures"])
            n = int(round(duration * 1000)) + 1
            frames.append(n)
            peaks.append(peak)
            print(f"{duration:>10g} {n:>7} {peak:>8.0f}")
    if len(frames) < 2:
        return
    slope, fixed = np.polyfit(frames, peaks, 1)
    print(
        f"memory per frame: {slope * 1024:.1f} KB (fixed part {fixed:.0f} MB); "
        f"a 60-s motion at 1 kHz would need about {fixed + slope * 60001:.0f} MB"
    )


if __name__ == "__main__":
    main([float(a) for a in sys.argv[1:]] or [1.0, 2.5, 5.0, 10.0])
