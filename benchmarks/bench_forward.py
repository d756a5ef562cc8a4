"""Benchmark: forward simulation with the delayed spindle reflex (paper Case 2).

* compile time of the numba kernels (first call in a fresh process; with ``cache=True``
  later processes load the compiled code from ``__pycache__``), measured apart from the
  steady state;
* one 1-s run at 1 kHz (RK4, 1 ms steps, 20 ms delay, 30 N·m pulse): numba serial kernel
  and the numpy reference in the same process, BLAS pinned to one thread
  (``*_NUM_THREADS=1`` set before numpy is imported), best of 20 (numba) and 3 (numpy);
* a batch of 1000 runs (10 gains x 10 delays x 10 perturbation magnitudes) through
  :func:`spinestab.forward.sweep.sweep`: numba with 2 threads and 1 thread, and the numpy
  reference with 1 thread.

Run: ``python benchmarks/bench_forward.py`` (``--no-numpy-batch`` skips the 20-s numpy
batch). Prints the figures; not part of the tests.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import spinestab as ss  # noqa: E402
from spinestab.forward.perturbation import Perturbation  # noqa: E402
from spinestab.forward.reflex import reflex_gains  # noqa: E402
from spinestab.forward.simulate import simulate  # noqa: E402
from spinestab.forward.sweep import SweepSpec, sweep  # noqa: E402


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=1000
    )
    so = ss.static_optimization(model, task)
    reflex = reflex_gains(model, gain=300.0)
    grid = SweepSpec(
        gain=np.linspace(0, 900, 10),
        delay=np.linspace(0.01, 0.055, 10),
        perturbation_magnitude=np.linspace(5, 50, 10),
    )
    small = SweepSpec(gain=[0.0, 300.0], delay=[0.02], perturbation_magnitude=[30.0])

    def single(engine):
        return simulate(model, so, reflex=reflex, perturbation=Perturbation.paper(), engine=engine)

    t_serial = best(lambda: single("numba"), 1)
    t_parallel = best(lambda: sweep(model, so, small, threads=2), 1)
    print(
        f"first call (compile, or load from the cache): serial kernel {t_serial:.2f} s, "
        f"parallel kernel {t_parallel:.2f} s"
    )

    t_fast = best(lambda: single("numba"), 20)
    t_ref = best(lambda: single("numpy"), 3)
    print(
        f"single run (1001 samples, 48 muscles, RK4 1 ms, 1 thread): numba {t_fast * 1e3:.1f} ms, "
        f"numpy {t_ref * 1e3:.0f} ms, speed-up {t_ref / t_fast:.0f}x (target 5 ms)"
    )

    batch = {}
    for threads in (2, 1):
        batch[threads] = best(lambda n=threads: sweep(model, so, grid, threads=n), 2)
        print(
            f"batch of 1000 runs, numba, {threads} thread(s): {batch[threads]:.2f} s "
            f"({batch[threads] / 1000 * 1e3:.2f} ms per run; target 2 s)"
        )
    print(f"  2 threads vs 1: {batch[1] / batch[2]:.2f}x")
    if "--no-numpy-batch" not in sys.argv:
        t_np = best(lambda: sweep(model, so, grid, threads=1, engine="numpy"), 1)
        print(
            f"batch of 1000 runs, numpy reference, 1 thread: {t_np:.1f} s; numba speed-up "
            f"{t_np / batch[1]:.0f}x (1 thread), {t_np / batch[2]:.0f}x (2 threads)"
        )


if __name__ == "__main__":
    main()
