"""Benchmark: forward simulation of the five-level lumbar chain (15 DOF, 218 fascicles).

Run ``python benchmarks/bench_chain_forward.py [seconds] [repeats]``. The paper's movement
(0 -> 60 deg flexion in 1 s, sinusoidal acceleration) spread over the levels by the
source's lumbar rhythm (all of it at L5-S1 for the mode "l5s1"), at 1 kHz with one RK4 step
per sample, the min sum a^2 feed-forward of the mode (independent levels, the rhythm, L5-S1
alone), spindle reflexes (g = 300) and the paper's 30 N·m flexion pulse at 0.15 s.

Printed per mode, in ms of CPU time per 1-s run, against the target of 20 ms:

* the compiled kernel alone (``chain_kernels.run_chain`` on the inputs that
  ``simulate_chain`` prepared, recorded during a first call, which also compiles it or
  loads it from the disk cache; the same argument types as in the call, hence the same
  compiled specialisation);
* the whole public call ``simulate_chain(..., engine="numba")`` (input checks, the tables,
  the desired lengths, the kernel and the result);
* the numpy reference over the first ``seconds`` (default 0.1 s; ``1`` for the whole run),
  scaled to a 1-s run (the cost per step is uniform).

In the same process, as the reference: the single-joint forward run of the bundled 48-line
model on the same 1-s task (numba kernel, and numpy engine once). The kernel, the call and
the single joint are timed in turn ``repeats`` times (default 30, about 4 s) and the
minimum is printed: the machine is shared, the minimum is the least disturbed run (its slow
spells last seconds; with 5 repeats a whole run could fall in one). CPU time
(``time.process_time``); BLAS threads pinned to one. The modes are timed in turn within each
repeat, so that a slow spell of the shared machine meets all of them.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from spinestab.conventions import from_clinical_deg  # noqa: E402
from spinestab.forward import chain_simulate  # noqa: E402
from spinestab.forward.chain_simulate import simulate_chain  # noqa: E402
from spinestab.forward.engine import compile_kernels  # noqa: E402
from spinestab.forward.perturbation import Perturbation  # noqa: E402
from spinestab.forward.reflex import reflex_gains  # noqa: E402
from spinestab.forward.simulate import simulate  # noqa: E402
from spinestab.io.christophy import load_christophy_chain  # noqa: E402
from spinestab.io.muscle_table import load_model  # noqa: E402
from spinestab.mechanics.chain import N_CHAIN_DOF, mode_matrix  # noqa: E402
from spinestab.mechanics.motion import point_to_point  # noqa: E402
from spinestab.optimize.chain_static import chain_static_optimization  # noqa: E402
from spinestab.optimize.static import static_optimization  # noqa: E402

RATE_HZ = 1000.0
TARGET_MS = 20.0


def cpu(fn):
    t = time.process_time()
    out = fn()
    return time.process_time() - t, out


def recorded_kernel_inputs(run):
    """The arguments ``simulate_chain`` passes to the compiled kernel during ``run()``, as
    passed (the cached tables stay read-only: a copy would make them writeable arrays, another
    type, which numba compiles into another specialisation of the kernel whose speed can
    differ from the call's by up to 40 %)."""
    kernels = chain_simulate._chain_kernels
    assert kernels is not None, "numba is not installed"
    kernel = kernels.run_chain
    seen = []

    def record(*args):
        seen.append(args)
        return kernel(*args)

    kernels.run_chain = record
    try:
        run()
    finally:
        kernels.run_chain = kernel
    return kernel, seen[-1]


def fresh_inputs(args):
    """``args`` with a new reflex history and new records (what the kernel writes)."""
    geometry, bodies, muscles, reflex, schedule, out = args
    reflex = (*reflex[:4], np.zeros_like(reflex[4]), *reflex[5:])
    return geometry, bodies, muscles, reflex, schedule, tuple(np.empty_like(x) for x in out)


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 0.1
    repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 30
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=RATE_HZ
    )
    pert = Perturbation.paper()

    model = load_model()
    so = static_optimization(model, motion)
    kw = dict(reflex=reflex_gains(model, gain=300.0), perturbation=pert)
    compile_kernels(model)

    def single():
        return simulate(model, so, engine="numba", **kw)

    single()
    t_numpy, _ = cpu(lambda: simulate(model, so, engine="numpy", **kw))
    print(f"single joint, 48 lines, numpy engine: {1e3 * t_numpy:9.1f} ms per 1-s run")

    chain = load_christophy_chain().model
    C = mode_matrix(chain, "rhythm")
    n = int(round(seconds * RATE_HZ)) + 1
    time_s = motion.time[:n]
    reflex = reflex_gains(chain, gain=300.0)
    on_l5s1 = np.zeros((3, N_CHAIN_DOF))
    on_l5s1[:, :3] = np.eye(3)
    cases = {}
    for mode in ("independent", "rhythm", "l5s1"):
        # The movement spread over the levels by the rhythm, or all of it at L5-S1.
        P = on_l5s1.T if mode == "l5s1" else C
        q1, qd1, qdd1 = (x @ P.T for x in (motion.q, motion.qd, motion.qdd))
        q, qd, qdd = q1[:n], qd1[:n], qdd1[:n]
        ffm = chain_static_optimization(chain, q, qd, qdd, mode=mode)
        t, res = cpu(
            lambda ffm=ffm, q=q, qd=qd: simulate_chain(
                chain, ffm, time_s, q, qd, reflex=reflex, perturbation=pert, engine="numpy"
            )
        )
        numpy_ms = 1e3 * t * (RATE_HZ / (n - 1))
        full = chain_static_optimization(chain, q1, qd1, qdd1, mode=mode)

        def run(full=full, q1=q1, qd1=qd1):
            return simulate_chain(
                chain, full, motion.time, q1, qd1, reflex=reflex, perturbation=pert, engine="numba"
            )

        kernel, args = recorded_kernel_inputs(run)  # compiles, or loads from the disk cache
        cases[mode] = (run, kernel, args, numpy_ms)
    # The modes in turn within each repeat: a slow spell of the shared machine meets every
    # mode, not the one measured then.
    times = {mode: ([], [], []) for mode in cases}
    for _ in range(repeats):
        for mode, (run, kernel, args, _) in cases.items():
            t_kernel, t_call, t_single = times[mode]
            inputs = fresh_inputs(args)  # the kernel writes its history and records
            t_kernel.append(cpu(lambda k=kernel, inputs=inputs: k(*inputs))[0])
            t_c, res_k = cpu(run)
            t_call.append(t_c)
            t_single.append(cpu(single)[0])
    for mode, (run, _, _, numpy_ms) in cases.items():
        kernel_ms, call_ms, single_ms = (1e3 * min(x) for x in times[mode])
        res_k = run()
        print(
            f"chain, {chain.n_muscles} fascicles, {mode:11s}: kernel {kernel_ms:6.1f} ms, "
            f"simulate_chain {call_ms:6.1f} ms per 1-s run (target {TARGET_MS:g} ms); "
            f"single joint in the same loop {single_ms:5.1f} ms (kernel "
            f"{kernel_ms / single_ms:.1f} x, call {call_ms / single_ms:.1f} x); "
            f"numpy {numpy_ms:8.1f} ms per 1-s run "
            f"(measured over {seconds:g} s, {numpy_ms / call_ms:.0f} x the call); peak L5-S1 "
            f"compression {res_k.loads.compression[:, 0].max():.0f} N"
        )


if __name__ == "__main__":
    main()
