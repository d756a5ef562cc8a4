"""Benchmark: `spinestab run` of the lumbar chain's Case 1, end to end, with and without the
stability-constrained recruitment.

Run ``python benchmarks/bench_chain_run_cli.py [--eigenvalue]``. The bundled
``multilevel-case1`` (the paper's 0 -> 60 deg flexion in 1 s at 1 kHz on the five-level
chain, independent levels) as a real process, then the same scenario with ``[stability]``
(the certified recruitment under the energy criterion, margin 0), and with
``--eigenvalue`` also with ``criterion = "eigenvalue"`` (the paper's criterion along the
motion; about a minute or two). Printed per run (best of ``REPEATS`` wall times): wall
and CPU time, peak RSS of that process, and the ratio to the run without ``[stability]``
measured in the same invocation (the reference).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

REPEATS = 2


def scenario_text(criterion: str | None) -> str:
    """The bundled scenario's text, with a ``[stability]`` table for ``criterion``."""
    text = (resources.files("spinestab") / "data/scenarios/multilevel-case1.toml").read_text()
    if criterion is not None:
        text += (
            f'\n[stability]\nenabled = true\nmargin_Nm_per_rad = 0.0\ncriterion = "{criterion}"\n'
        )
    return text


def timed(cmd: list[str]) -> tuple[float, float, float]:
    """Wall and CPU time [s] and peak RSS [MB] of one process (os.wait4: its own rusage)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    assert proc.stderr is not None
    err = proc.stderr.read().decode()
    proc.stderr.close()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited with {proc.returncode}:\n{err}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def main(argv: list[str]) -> None:
    exe = Path(sys.executable).with_name("spinestab")
    base = [str(exe)] if exe.exists() else [sys.executable, "-m", "spinestab"]
    runs = [("without [stability]", None), ("certified (energy)", "energy")]
    if "--eigenvalue" in argv:
        runs.append(("eigenvalue criterion", "eigenvalue"))
    with tempfile.TemporaryDirectory() as tmp:
        reference = None
        for label, criterion in runs:
            path = Path(tmp) / f"{criterion or 'plain'}.toml"
            path.write_text(scenario_text(criterion), encoding="utf-8")
            cmd = [*base, "run", str(path), "--out", str(Path(tmp) / "out"), "--overwrite"]
            best = min((timed(cmd) for _ in range(REPEATS)), key=lambda r: r[0])
            reference = best[0] if reference is None else reference
            print(
                f"spinestab run multilevel-case1, {label:<20}: {best[0]:6.2f} s wall, "
                f"{best[1]:6.2f} s CPU, peak RSS {best[2]:5.0f} MB; "
                f"{best[0] / reference:4.2f} x the run without [stability]"
            )
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main(sys.argv[1:])
