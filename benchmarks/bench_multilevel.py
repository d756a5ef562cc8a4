"""Benchmark: static optimisation of the five-level lumbar chain (218 fascicles).

Run ``python benchmarks/bench_multilevel.py [--baseline REV]``. The paper's movement (0 -> 60
deg flexion in 1 s, sinusoidal acceleration, 1001 frames at 1 kHz) distributed over the
levels by the source's lumbar rhythm, in independent mode (15 equations per frame) and with
the rhythm (3). Per frame: building the equations (geometry, muscle state, inverse dynamics:
:func:`chain_problems`), the QP (:func:`solve_warm`), and the whole
:func:`chain_static_optimization` call; measured in the same process, the single-joint QP
of the bundled 48-line model on the same movement (the reference) and, from the git
revision ``REV`` (default :data:`BASELINE`, the numpy implementation before the compiled
kernels), the same three figures of that revision's code and the largest differences of
the results (activations, net and muscle moments, joint loads). Today's code runs with
its default engine (compiled when numba is installed; ``--engine numpy`` for the numpy
reference). Best of ``REPEATS`` in CPU time (``time.process_time``; the compiled kernels
are loaded from numba's disk cache, or compiled, before timing). The target for the whole
independent call is 50 µs per frame.

BLAS threads are pinned to one (environment variables set before numpy is imported).
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from spinestab.conventions import from_clinical_deg  # noqa: E402
from spinestab.io.christophy import load_christophy_chain  # noqa: E402
from spinestab.io.muscle_table import load_model  # noqa: E402
from spinestab.mechanics.chain import mode_matrix  # noqa: E402
from spinestab.mechanics.chain_problem import chain_problems  # noqa: E402
from spinestab.mechanics.motion import point_to_point  # noqa: E402
from spinestab.mechanics.problem import evaluate_motion, frame_problems  # noqa: E402
from spinestab.optimize.chain_static import chain_static_optimization, solve_warm  # noqa: E402
from spinestab.optimize.qp import solve_box_qp  # noqa: E402
from spinestab.status import Status  # noqa: E402

N_FRAMES = 1001
REPEATS = 5
TARGET_US = 50.0
#: The revision of the numpy implementation (segment layout, warm starts), before the
#: compiled kernels.
BASELINE = "7d1b1d3"
#: Modules of the chain's static optimisation, in import order (each imports the former).
_MODULES = (
    "mechanics/chain_kinematics",
    "mechanics/chain_dynamics",
    "mechanics/chain_problem",
    "optimize/qp",
    "optimize/chain_static",
)


def best_of(fn):
    best, out = np.inf, None
    for _ in range(REPEATS):
        out = None  # the previous result's memory is free for the next call
        t = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t)
    return 1e6 * best / N_FRAMES, out


def largest_differences(res, old) -> str:
    """Largest differences of ``res`` from ``old``: activations, net moments (the required
    muscle moment), muscle moments, joint loads (compression, both shears)."""

    def diff(a, b):
        return float(np.abs(np.asarray(a) - np.asarray(b)).max())

    loads = max(
        diff(getattr(res.loads, name), getattr(old.loads, name))
        for name in ("compression", "shear_anterior", "shear_right")
    )
    return (
        f"activations {diff(res.activation, old.activation):.1e}, net moments "
        f"{diff(res.problems.dynamics.required_muscle, old.problems.dynamics.required_muscle):.1e}"
        f" N·m, muscle moments {diff(res.muscle_moment, old.muscle_moment):.1e} N·m, joint "
        f"loads {loads:.1e} N (peak compression {np.abs(old.loads.compression).max():.0f} N)"
    )


def baseline_modules(rev: str):
    """The chain modules of git revision ``rev``, importable side by side with today's
    (imports among them redirected to each other); None where git cannot give them."""
    root = Path(__file__).resolve().parents[1]
    tmp = Path(tempfile.mkdtemp(prefix="spinestab-baseline-"))
    loaded = {}
    for path in _MODULES:
        try:
            text = subprocess.run(
                ["git", "-C", str(root), "show", f"{rev}:src/spinestab/{path}.py"],
                check=True,
                capture_output=True,
                text=True,
            ).stdout
        except (OSError, subprocess.CalledProcessError):
            return None
        name = "baseline_" + path.replace("/", "_")
        for other in _MODULES:
            dotted = "spinestab." + other.replace("/", ".")
            text = text.replace(
                f"from {dotted} import", f"from baseline_{other.replace('/', '_')} import"
            )
        (tmp / f"{name}.py").write_text(text)
        spec = importlib.util.spec_from_file_location(name, tmp / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        loaded[path] = module
    return loaded


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default=BASELINE, help="git revision to compare with")
    parser.add_argument("--engine", default=None, choices=("numba", "numpy"), help="today's engine")
    args = parser.parse_args()
    engine = args.engine
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=N_FRAMES - 1
    )
    single = frame_problems(evaluate_motion(load_model(), motion, second_derivatives=False))
    ref_us, _ = best_of(lambda: solve_box_qp(single.A_eq, single.b_eq))
    print(f"single joint, 48 lines, 3 equations: QP {ref_us:7.1f} µs/frame (reference)")

    chain = load_christophy_chain().model
    C = mode_matrix(chain, "rhythm")
    q, qd, qdd = (x @ C.T for x in (motion.q, motion.qd, motion.qdd))
    t = time.perf_counter()
    for mode in ("independent", "rhythm"):  # load (or compile) the kernels before timing
        chain_static_optimization(chain, q[:20], qd[:20], qdd[:20], mode=mode, engine=engine)
    print(f"kernels loaded or compiled in {time.perf_counter() - t:.1f} s (wall clock)")
    old = baseline_modules(args.baseline)
    if old is None:
        print(f"  (revision {args.baseline!r} not available from git: no baseline figures)")
    for mode in ("independent", "rhythm"):
        build_us, p = best_of(
            lambda mode=mode: chain_problems(chain, q, qd, qdd, mode=mode, engine=engine)
        )
        qp_us, sol = best_of(lambda p=p: solve_warm(p.A_eq, p.b_eq, tol=1e-9, engine=engine))
        call_us, res = best_of(
            lambda mode=mode: chain_static_optimization(chain, q, qd, qdd, mode=mode, engine=engine)
        )
        counts = {
            Status(s).name: int(c) for s, c in zip(*np.unique(res.status, return_counts=True))
        }
        it = sol.iterations
        print(
            f"chain, {chain.n_muscles} fascicles, {p.A_eq.shape[1]:2d} equations ({mode}): "
            f"equations {build_us:6.1f}, QP {qp_us:6.1f} ({qp_us / ref_us:4.1f} x reference), "
            f"whole call {call_us:6.1f} µs/frame; iterations median {np.median(it):.0f}, "
            f"max {it.max()}; {counts}"
        )
        if old is not None:
            ob_us, op = best_of(
                lambda mode=mode: old["mechanics/chain_problem"].chain_problems(
                    chain, q, qd, qdd, mode=mode
                )
            )
            oq_us, osol = best_of(
                lambda op=op: old["optimize/chain_static"].solve_warm(op.A_eq, op.b_eq, tol=1e-9)
            )
            oc_us, ores = best_of(
                lambda mode=mode: old["optimize/chain_static"].chain_static_optimization(
                    chain, q, qd, qdd, mode=mode
                )
            )
            same = "equal" if np.array_equal(res.status, ores.status) else "DIFFER"
            print(
                f"  {args.baseline}: equations {ob_us:6.1f}, QP {oq_us:6.1f}, whole call "
                f"{oc_us:6.1f} µs/frame ({oc_us / call_us:.1f} x today); iterations median "
                f"{np.median(osol.iterations):.0f}; statuses {same}\n  largest differences: "
                + largest_differences(res, ores)
            )
        if mode == "independent":
            verdict = "meets" if call_us <= TARGET_US else "misses"
            print(f"  target {TARGET_US:.0f} µs/frame for the whole call: {verdict} it")


if __name__ == "__main__":
    main()
