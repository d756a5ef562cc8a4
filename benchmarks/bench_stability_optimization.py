"""Benchmark: stability-constrained static optimisation of the paper's movement at 1 kHz.

Real frames: the bundled 48-muscle model, 0 -> 60 deg flexion in 1 s at 1 kHz (1001 frames),
Bergmark stiffness k = 10 F / L with the paper's eq. 5 terms, the paper's criterion
max Re eig(A) < 0 (margin 0) handled through the energy LMI (spinestab's
``stable_static_optimization``). Printed, in one run:

* ours: CPU time per frame of the whole constrained pipeline (plain QP, affine stiffness and
  damping terms, LMI solve with certificate, eigenvalue check of A), and of the LMI solve
  alone; statuses; largest duality gap;
* the pipeline's time against the number of frames (the movement at 250, 1000 and 4000
  Hz): its fixed cost per call and its cost per frame, fitted;
* the generic competitor: SLSQP with the eigenvalue constraint max Re eig(A(a)) <= 0 on the
  6x6 state matrix (as a MATLAB fmincon user would set it up, warm-started frame to frame)
  on a subset of 30 frames spread over the movement: time per frame and objective next to
  ours, the largest objective difference, and its feasibility.

BLAS threads are pinned to 1 before numpy is imported, and every figure is CPU time
(``time.process_time``) of this one-threaded process, ours and SLSQP's alike: on a shared
machine it is what the computation costs, whatever else runs.
Run: ``python benchmarks/bench_stability_optimization.py``
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

import spinestab as ss  # noqa: E402
from spinestab.mechanics import stability  # noqa: E402
from spinestab.optimize.lmi import solve_lmi_qp  # noqa: E402
from spinestab.optimize.slsqp import solve_eigenvalue_slsqp  # noqa: E402
from spinestab.optimize.static import StabilityConstraint, stable_static_optimization  # noqa: E402
from spinestab.status import Status  # noqa: E402

N_SLSQP = 30
REPEATS = 6  # calls of the pipeline, in ROUNDS rounds
ROUNDS = 3  # rounds of ours and SLSQP in turn


def main() -> None:
    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=1000
    )
    constraint = StabilityConstraint(
        criterion="eigenvalue",
        margin=0.0,
        stiffness=stability.StiffnessModel.paper("bergmark", 10.0),
    )
    res = stable_static_optimization(model, task, constraint=constraint)  # warm-up
    n = task.n_frames
    # The generic competitor on a subset, built from the warm-up's frames.
    P = res.plain.problems
    idx = np.linspace(0, n - 1, N_SLSQP).round().astype(int)
    body = stability.affine_terms(model, res.plain.frames, constraint.stiffness)
    M0, M = stability.state_matrix_terms(body, model.body.inertia_T)

    def competitor():
        return solve_eigenvalue_slsqp(
            P.A_eq[idx],
            P.b_eq[idx],
            M0[idx],
            M[idx],
            criterion="spectral_abscissa",
            threshold=constraint.eigenvalue_strictness,
            chain=True,
        )

    # Ours and SLSQP in turn, ROUNDS rounds, the least disturbed of each: a disturbance of
    # the shared machine then meets both sides, not one.
    times, slsqp_times = [], []
    for _ in range(ROUNDS):
        for _ in range(REPEATS // ROUNDS):
            t0 = time.process_time()
            res = stable_static_optimization(model, task, constraint=constraint)
            times.append(time.process_time() - t0)
        t0 = time.process_time()
        ref = competitor()
        slsqp_times.append((time.process_time() - t0) / idx.size)
    t_slsqp = min(slsqp_times)
    print(
        f"frames: bundled model, paper Case 1 (0 -> 60 deg in 1 s), {n} frames x "
        f"{model.n_muscles} muscles"
    )
    print(
        "stiffness: Bergmark q = 10, paper eq. 5 terms; criterion max Re eig(A) <= 0; "
        "BLAS threads: 1"
    )
    counts = {k: v for k, v in Status.counts(res.status).items() if v}
    print(f"statuses: {counts}")
    print(f"whole constrained pipeline : {min(times) / n * 1e3:7.3f} ms/frame (best of {REPEATS})")

    # The LMI solve alone, on the frames and terms the pipeline built, as the pipeline calls it.
    energy = stability.energy_terms(model, res.plain.frames, constraint.stiffness)
    V = stability.affine_terms(model, res.plain.frames, constraint.stiffness).q_form().V
    t_lmi = np.inf
    for _ in range(REPEATS):
        t0 = time.process_time()
        sol = solve_lmi_qp(
            P.A_eq,
            P.b_eq,
            energy.H0,
            energy.H,
            margin=constraint.lmi_margin,
            T0=np.zeros_like(energy.H0),
            T=V,
            damping_margin=constraint.damping_margin,
            equality_multipliers=res.plain.solution.multipliers,
            chain=True,
            check=False,
            tol=1e-7,
        )
        t_lmi = min(t_lmi, time.process_time() - t0)
    print(
        f"LMI solve alone            : {t_lmi / n * 1e3:7.3f} ms/frame (best of {REPEATS}); "
        f"{int(np.sum(np.any(sol.multipliers.stiffness != 0.0, axis=(1, 2))))} frames with the "
        "LMI binding; max duality gap "
        f"{np.nanmax(np.abs(sol.duality_gap)):.2e}, "
        f"max |A a - b| {np.abs(sol.equality_residual).max():.2e} N·m"
    )
    print(
        "max Re eig(A) at our solution: "
        f"{res.stable_stability.max_real.max():+.3e} 1/s (must be < 0)"
    )

    ours = np.sum(res.stable.activation[idx] ** 2, axis=1)
    theirs = np.sum(ref.a**2, axis=1)
    feasible = np.asarray(ref.feasible, dtype=bool)
    print(
        f"SLSQP + eigenvalue of A    : {t_slsqp * 1e3:7.3f} ms/frame on {idx.size} frames "
        f"(best of {ROUNDS}, in turn with ours); "
        f"feasible {int(feasible.sum())}/{idx.size}"
    )
    print(
        f"ratio                      : {t_slsqp / (min(times) / n):7.1f} x faster "
        "(whole pipeline vs SLSQP)"
    )
    if feasible.any():
        d = ours[feasible] - theirs[feasible]
        print(
            "objective ours - SLSQP on its feasible frames: "
            f"max {d.max():+.3e}, min {d.min():+.3e} (negative: ours lower)"
        )
    # Same frames with our SLSQP refinement of the non-symmetric frames switched on.
    sub = ss.Motion(time=task.time[idx], q=task.q[idx], qd=task.qd[idx], qdd=task.qdd[idx])
    refined = replace(constraint, refine=True)
    t0 = time.process_time()
    res_ref = stable_static_optimization(model, sub, constraint=refined)
    t_ref = (time.process_time() - t0) / idx.size
    ours_ref = np.sum(res_ref.stable.activation**2, axis=1)
    d = ours_ref[feasible] - theirs[feasible]
    print(
        f"ours with refinement       : {t_ref * 1e3:7.3f} ms/frame on the subset; "
        f"objective - SLSQP: max {d.max():+.3e}, min {d.min():+.3e}; "
        f"max Re eig(A) {res_ref.stable_stability.max_real.max():+.2e}"
    )

    scaling(model, constraint)

    # Energy criterion (a convex problem for both): ours certified vs SLSQP on lambda_min.
    energy_c = StabilityConstraint(criterion="energy", margin=5.0, stiffness=constraint.stiffness)
    t0 = time.process_time()
    res_e = stable_static_optimization(model, task, constraint=energy_c)
    t_e = (time.process_time() - t0) / n
    ref_e = solve_eigenvalue_slsqp(
        P.A_eq[idx],
        P.b_eq[idx],
        energy.H0[idx],
        energy.H[idx],
        criterion="min_eigenvalue",
        threshold=energy_c.margin,
        chain=True,
    )
    ok = np.asarray(ref_e.feasible, dtype=bool)
    d = np.sum(res_e.stable.activation[idx][ok] ** 2, axis=1) - np.sum(ref_e.a[ok] ** 2, axis=1)
    print(
        f"energy criterion (5 N·m/rad): ours {t_e * 1e3:.3f} ms/frame, statuses "
        f"{ {k: v for k, v in Status.counts(res_e.status).items() if v} }; "
        f"objective - SLSQP(lambda_min) on {int(ok.sum())} feasible frames: max {d.max():+.3e}"
    )


def scaling(model, constraint) -> None:
    """The pipeline's time against the number of frames: the same movement sampled at 250,
    1000 and 4000 Hz (the LMI binds on the same share of frames, 45 %), fitted by
    ``fixed + per_frame * n`` (least squares). What is per frame does not shrink with
    longer motions or larger batches; what is fixed (the Python and numpy calls, once per
    Newton step) does."""
    rates, n_frames, best = (250, 1000, 4000), [], []
    for rate in rates:
        task = ss.point_to_point(
            [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=rate
        )
        stable_static_optimization(model, task, constraint=constraint)  # warm-up
        t = np.inf
        for _ in range(REPEATS):
            t0 = time.process_time()
            stable_static_optimization(model, task, constraint=constraint)
            t = min(t, time.process_time() - t0)
        n_frames.append(task.n_frames)
        best.append(t)
    per_frame, fixed = np.polyfit(n_frames, best, 1)
    figures = ", ".join(f"{n} frames {t / n * 1e3:.3f}" for n, t in zip(n_frames, best))
    print(f"pipeline against frame count: {figures} ms/frame (best of {REPEATS})")
    print(
        f"  fitted: {fixed * 1e3:.1f} ms per call + {per_frame * 1e6:.1f} us per frame "
        f"(at {n_frames[1]} frames the per-frame part is "
        f"{per_frame * n_frames[1] / (fixed + per_frame * n_frames[1]):.0%} of the call)"
    )


if __name__ == "__main__":
    main()
