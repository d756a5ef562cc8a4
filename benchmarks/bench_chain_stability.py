"""Benchmark: the certified stability-constrained optimisation of the lumbar chain.

Run ``python benchmarks/bench_chain_stability.py``. The paper's task (0 -> 60 deg flexion in
1 s, sinusoidal acceleration, 101 frames at 100 Hz) spread over the levels by the source's
lumbar rhythm, Bergmark q = 10, margin 0. Measured in one process with
``time.process_time`` (best of ``REPEATS``), per frame:

- the reference: the unconstrained chain QP (min sum a^2 with the same equations,
  :func:`spinestab.optimize.qp.solve_box_qp`);
- the whole call :func:`spinestab.optimize.chain_lmi.chain_stability_optimization`, with the
  rhythm (3 equations, 3 x 3 LMI) and with independent levels (15, 15 x 15) on the same
  postures;
- its parts: building the equations (``chain_problems``), the affine Hessian terms of every
  frame (``chain_stiffness_terms``), the summed Hessian at the plain recruitment
  (``mode_hessian``; with independent levels also the kept parts of every frame,
  ``mode_frames``, and their summed Hessian, with which the whole call checks the plain
  recruitment and builds the relaxations' terms, no 15 x 15 term per fascicle) and the
  constrained solve on prebuilt terms (plain QP, the LMI solver, the certificate
  recomputed: :func:`spinestab.optimize.chain_lmi.solve_chain_stability`);
- the same task at 1 kHz (1001 frames, independent levels: what ``spinestab run
  multilevel-case1`` solves), the whole call with the chained warm starts of consecutive
  frames and with the frames solved one by one;
- with independent levels, the whole call and the solve on prebuilt terms also without the
  subspace relaxations (``subspace=False``: the full 15 x 15 LMI at once), and the largest
  differences of the activations and objectives between the two.

The target is 2 ms per frame for the whole call, in both modes. BLAS threads are pinned to
one (environment variables set before numpy is imported).
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import time  # noqa: E402
import timeit  # noqa: E402

import numpy as np  # noqa: E402

from spinestab.conventions import from_clinical_deg  # noqa: E402
from spinestab.io.christophy import load_christophy_chain  # noqa: E402
from spinestab.mechanics.chain import mode_matrix  # noqa: E402
from spinestab.mechanics.chain_problem import chain_problems  # noqa: E402
from spinestab.mechanics.chain_stability import (  # noqa: E402
    chain_stiffness_terms,
    mode_frames,
    mode_hessian,
)
from spinestab.mechanics.motion import point_to_point  # noqa: E402
from spinestab.optimize.chain_lmi import (  # noqa: E402
    chain_stability_optimization,
    solve_chain_stability,
)
from spinestab.optimize.qp import solve_box_qp  # noqa: E402
from spinestab.status import Status  # noqa: E402

N_FRAMES = 101
REPEATS = 3
BERGMARK_Q = 10.0
TARGET_MS = 2.0


def best_of(fn, repeats=REPEATS):
    """(best CPU seconds of ``repeats`` calls, the result of one more)."""
    return min(timeit.repeat(fn, timer=time.process_time, number=1, repeat=repeats)), fn()


def main() -> None:
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=N_FRAMES - 1
    )
    chain = load_christophy_chain().model
    C = mode_matrix(chain, "rhythm")
    q, qd, qdd = (x @ C.T for x in (motion.q, motion.qd, motion.qdd))
    ms = 1e3 / N_FRAMES
    for mode in ("rhythm", "independent"):
        Cm = None if mode == "independent" else C
        t_build, p = best_of(lambda mode=mode: chain_problems(chain, q, qd, qdd, mode=mode))
        f, P = p.muscle.active_per_activation, p.muscle.passive
        t_terms, terms = best_of(
            lambda p=p, Cm=Cm, f=f, P=P: chain_stiffness_terms(
                chain, q, f, P, bergmark_q=BERGMARK_Q, C=Cm, geometry=p.geometry
            )
        )
        t_ref, plain = best_of(lambda p=p: solve_box_qp(p.A_eq, p.b_eq, tol=1e-9, max_iter=200))
        t_sum, _ = best_of(
            lambda p=p, Cm=Cm, f=f, P=P, a=plain.a: mode_hessian(
                chain, q, a * f + P, bergmark_q=BERGMARK_Q, C=Cm, geometry=p.geometry
            )
        )
        kept = ""
        if mode == "independent":
            t_kept, frames = best_of(
                lambda p=p, f=f, P=P: mode_frames(
                    chain, q, f, P, bergmark_q=BERGMARK_Q, geometry=p.geometry
                )
            )
            t_at, _ = best_of(lambda frames=frames, a=plain.a: frames.hessian(a))
            kept = f", kept parts {t_kept * ms:.3f} + their summed Hessian {t_at * ms:.3f}"
        t_lmi, res = best_of(
            lambda p=p, terms=terms: solve_chain_stability(
                chain, p, terms, bergmark_q=BERGMARK_Q, margin=0.0, consecutive=True
            )
        )
        t_all, whole = best_of(
            lambda mode=mode: chain_stability_optimization(
                chain, q, qd, qdd, bergmark_q=BERGMARK_Q, mode=mode, consecutive=True
            )
        )
        assert np.array_equal(whole.status, res.status)
        if mode == "independent":
            t_lmi_full, res_full = best_of(
                lambda p=p, terms=terms: solve_chain_stability(
                    chain, p, terms, bergmark_q=BERGMARK_Q, margin=0.0, consecutive=True,
                    subspace=False,
                )
            )  # fmt: skip
            t_all_full, whole_full = best_of(
                lambda: chain_stability_optimization(
                    chain, q, qd, qdd, bergmark_q=BERGMARK_Q, consecutive=True, subspace=False
                )
            )
            assert np.array_equal(whole_full.status, whole.status)
            dims = {
                int(r): int(c) for r, c in zip(*np.unique(whole.subspace_dim, return_counts=True))
            }
            print(
                f"independent without the subspace relaxations: whole call {t_all_full * ms:6.3f}"
                f" ms/frame, solve on prebuilt terms {t_lmi_full * ms:.3f} ms/frame; with them: "
                f"frames per basis size {dims}, max |da| "
                f"{np.abs(whole.activation - whole_full.activation).max():.2g}, max |d sum a^2| "
                f"{np.abs(whole.objective - whole_full.objective).max():.2g}"
            )
        counts = {
            Status(s).name: int(c) for s, c in zip(*np.unique(res.status, return_counts=True))
        }
        active = res.plain_min_eigenvalue < 0.0
        it = res.solution.iterations
        d = terms.H0.shape[1]
        print(
            f"{mode:11s} ({p.A_eq.shape[1]:2d} equations, {d:2d}x{d:<2d} LMI): QP "
            f"{t_ref * ms:6.3f} ms/frame (reference); whole call {t_all * ms:6.3f} ms/frame = "
            f"{t_all / t_ref:5.1f} x QP; parts: equations {t_build * ms:.3f}, Hessian terms "
            f"(every frame) {t_terms * ms:.3f}, summed Hessian {t_sum * ms:.3f}{kept}, solve on "
            f"prebuilt terms {t_lmi * ms:.3f} ms/frame; LMI active on {int(active.sum())}/"
            f"{N_FRAMES} frames, Newton iterations on those: median "
            f"{np.median(it[active]):.0f}, max {it[active].max()}; {counts}"
        )
        verdict = "meets" if t_all * ms <= TARGET_MS else "misses"
        print(f"  target {TARGET_MS:g} ms/frame for the whole call: {verdict} it")
    dense_task(chain, C)


def dense_task(chain, C) -> None:
    """The same task at 1 kHz (what ``spinestab run`` of ``multilevel-case1`` solves),
    independent levels: the whole call with the chained warm starts of consecutive frames
    against the frames solved one by one, and the plain QP as the reference."""
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=1000.0
    )
    q, qd, qdd = (x @ C.T for x in (motion.q, motion.qd, motion.qdd))
    ms = 1e3 / q.shape[0]
    p = chain_problems(chain, q, qd, qdd, mode="independent")
    t_ref, _ = best_of(lambda: solve_box_qp(p.A_eq, p.b_eq, tol=1e-9, max_iter=200))
    times = {}
    for chained in (True, False):
        times[chained], res = best_of(
            lambda chained=chained: chain_stability_optimization(
                chain, q, qd, qdd, bergmark_q=BERGMARK_Q, consecutive=chained
            )
        )
        dims = {int(r): int(c) for r, c in zip(*np.unique(res.subspace_dim, return_counts=True))}
        counts = {
            Status(s).name: int(c) for s, c in zip(*np.unique(res.status, return_counts=True))
        }
        print(
            f"independent, {q.shape[0]} frames (1 kHz), consecutive={chained}: whole call "
            f"{times[chained] * ms:6.3f} ms/frame = {times[chained] / t_ref:5.1f} x QP "
            f"({t_ref * ms:.3f} ms/frame); frames per basis size {dims}; {counts}"
        )
    print(f"  chained / one by one: {times[True] / times[False]:.2f}")


if __name__ == "__main__":
    main()
