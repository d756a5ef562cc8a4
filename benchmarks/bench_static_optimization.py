"""Benchmark: static optimisation, 1001 frames x 48 muscles, against SLSQP.

Run ``python benchmarks/bench_static_optimization.py``. Prints, for the same frames:

* µs per frame of the whole call :func:`spinestab.optimize.static.static_optimization`
  (model and motion in; geometry, muscle terms, the QP and the forces, loads and statuses
  out) on the paper's task (best of several repeats), when the bundled model is there,
* µs per frame of :func:`spinestab.optimize.solve_box_qp` on all 1001 frames (best of
  several repeats),
* µs per frame of :func:`scipy.optimize.minimize` (SLSQP, one call per frame, the same
  problem with analytic gradients) on a subset of the frames, the best of three passes,
  each after a round of ours (the least disturbed of each side, measured in turn),
* their ratios and the largest absolute difference of the activations on the subset,
* OpenSim 4.6 StaticOptimization on the same model and motion, 12-17 ms per frame with
  ideal actuators, as quoted (measured once on this machine, not in this run: OpenSim's
  tool writes files and takes seconds per run).

Frames. The paper's movement (0 -> 60 deg flexion in 1 s, sinusoidal acceleration, 1001
frames at 1 kHz). When the bundled model and
:func:`spinestab.mechanics.problem.frame_problems` are available, the real ``A_eq, b_eq`` are used.
Otherwise the script builds synthetic but realistic frames from the reference muscle table
(``trunk48_reference.csv``: straight lines, f_max = 0.55 MPa x PCSA, rigid trunk of
40 kg with its centre of mass 0.25 m above L5-S1 and 5.3 kg·m^2 about Z, no passive
force) with a few lines of geometry below. The output says which frames were used.

BLAS threads are pinned to one through environment variables set before numpy is imported
(threadpoolctl is used instead when it is installed), so the figures are for one core; all
of them, ours and SLSQP's, are CPU time (``time.process_time``): on a shared machine that is
what the computation costs, whatever else runs.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import pathlib  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

from spinestab.optimize.qp import solve_box_qp  # noqa: E402
from spinestab.status import Status  # noqa: E402

try:
    from threadpoolctl import threadpool_limits
except ImportError:
    threadpool_limits = None

N_FRAMES = 1001
PEAK_FLEXION = np.deg2rad(60.0)  # [rad]
DURATION = 1.0  # [s]
N_SLSQP = 50  # frames solved by SLSQP (evenly spaced)
SLSQP_PASSES = 3  # rounds of ours and SLSQP in turn; the fastest of each is printed
REPEATS = 21  # calls of ours, in SLSQP_PASSES rounds
SPECIFIC_TENSION = 0.55e6  # [Pa], paper §II
_REPO = pathlib.Path(__file__).resolve().parents[1]
_REFERENCE_TABLES = (
    _REPO / "data" / "trunk48_reference.csv",
    pathlib.Path("/work/shared/data/trunk48_reference.csv"),
)


#: OpenSim 4.6 StaticOptimization, same model and motion, ideal actuators [ms/frame] (quoted).
OPENSIM_MS_PER_FRAME = (12.0, 17.0)


def paper_task():
    """The bundled model and the paper's movement, or None with the reason."""
    try:
        from spinestab.conventions import from_clinical_deg
        from spinestab.io.muscle_table import load_model
        from spinestab.mechanics.motion import point_to_point

        model = load_model()
        motion = point_to_point(
            np.zeros(3),
            from_clinical_deg([60.0, 0.0, 0.0]),
            duration=DURATION,
            rate_hz=(N_FRAMES - 1) / DURATION,
        )
    except (ImportError, OSError, ValueError) as exc:
        return None, f"{type(exc).__name__}: {exc}"
    return (model, motion), ""


def real_frames(task):
    """``A (n, 3, m)``, ``b (n, 3)`` from the package's model and motion, or None."""
    if task is None:
        return None, "no bundled model"
    from spinestab.mechanics.problem import evaluate_motion, frame_problems

    model, motion = task
    problems = frame_problems(evaluate_motion(model, motion, second_derivatives=False))
    return (
        problems.A_eq,
        problems.b_eq,
    ), "bundled model, spinestab.mechanics.problem.frame_problems"


def synthetic_frames():
    """Straight-line muscles of the reference table, rigid trunk, paper's flexion."""
    path = next(p for p in _REFERENCE_TABLES if p.exists())
    table = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    p_SO = np.column_stack([table[f"origin_{c}"] for c in "xyz"])  # pelvis-fixed [m]
    p_TI = np.column_stack([table[f"insertion_{c}"] for c in "xyz"])  # trunk-fixed [m]
    f_max = table["pcsa_cm2"] * 1e-4 * SPECIFIC_TENSION  # [N]

    tau = np.linspace(0.0, 1.0, N_FRAMES)
    q_z = -PEAK_FLEXION * (tau - np.sin(2 * np.pi * tau) / (2 * np.pi))  # flexion is -q_z
    qdd_z = -PEAK_FLEXION * 2 * np.pi * np.sin(2 * np.pi * tau) / DURATION**2
    c, s = np.cos(q_z), np.sin(q_z)
    R_ST = np.zeros((N_FRAMES, 3, 3))
    R_ST[:, 0, 0], R_ST[:, 0, 1], R_ST[:, 1, 0], R_ST[:, 1, 1] = c, -s, s, c
    R_ST[:, 2, 2] = 1.0

    # Unit pull on the trunk at I, towards O, in T; body-frame moment about J = p_TI x u_T.
    p_SI = np.einsum("kab,mb->kma", R_ST, p_TI)
    u_S = p_SO[None] - p_SI
    u_S /= np.linalg.norm(u_S, axis=2, keepdims=True)
    u_T = np.einsum("kba,kmb->kma", R_ST, u_S)
    A = np.cross(p_TI[None], u_T).transpose(0, 2, 1) * f_max  # (n, 3, m) [N·m]

    mass, p_TC, inertia_z = 40.0, np.array([0.0, 0.25, 0.0]), 5.3
    weight_S = np.array([0.0, -mass * 9.81, 0.0])  # [N]
    gravity_T = np.cross(p_TC, np.einsum("kba,b->ka", R_ST, weight_S))  # [N·m]
    b = -gravity_T
    b[:, 2] += inertia_z * qdd_z  # muscles supply I qdd minus the gravity moment
    return (A, b), f"synthetic: straight lines from {path.name} rotated through flexion"


def slsqp(A_k, b_k):
    """One frame with SLSQP from a = 0, analytic gradients (the generic baseline)."""
    m = A_k.shape[1]
    out = minimize(
        lambda a: a @ a,
        np.zeros(m),
        jac=lambda a: 2.0 * a,
        method="SLSQP",
        bounds=[(0.0, 1.0)] * m,
        constraints=[{"type": "eq", "fun": lambda a: A_k @ a - b_k, "jac": lambda a: A_k}],
        options={"ftol": 1e-12, "maxiter": 500},
    )
    return out.x


def best_time(fn, repeats):
    """Smallest CPU time (``time.process_time``) of ``repeats`` calls [s].

    Each result is kept until the next one exists, as a caller that holds its result does
    (dropping it first lets the allocator hand the pages back to the system, and the next
    call pays a page fault per 4 KiB of its output: about 1 us/frame more here).
    """
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.process_time()
        new = fn()
        times.append(time.process_time() - t0)
        out = new
    del out
    return min(times)


def main():
    task, _ = paper_task()
    frames, source = real_frames(task)
    if frames is None:
        note = source
        frames, source = synthetic_frames()
        source += f" (real frames unavailable: {note})"
    A, b = frames
    n, _, m = A.shape

    result = solve_box_qp(A, b)
    whole = None
    if task is not None:
        from spinestab.optimize.static import static_optimization

        static_optimization(*task)  # first call: imports and caches out of the timing

        def whole():
            return static_optimization(*task)

    subset = np.linspace(0, n - 1, N_SLSQP).round().astype(int)
    # Ours and SLSQP in turn, SLSQP_PASSES rounds, the least disturbed of each: a
    # disturbance of the shared machine then meets both sides, not one.
    ours, ours_whole, theirs = [], [], []
    for _ in range(SLSQP_PASSES):
        ours.append(best_time(lambda: solve_box_qp(A, b), REPEATS // SLSQP_PASSES) / n)
        if whole is not None:
            ours_whole.append(best_time(whole, REPEATS // SLSQP_PASSES) / n)
        theirs.append(best_time(lambda: [slsqp(A[k], b[k]) for k in subset], 1) / subset.size)
    t_ours, t_slsqp = min(ours), min(theirs)
    t_whole = min(ours_whole) if ours_whole else None
    a_ref = np.array([slsqp(A[k], b[k]) for k in subset])

    print(f"frames: {source}")
    print(f"size: {n} frames x {m} muscles; max |b| = {np.abs(b).max():.1f} N·m")
    print(f"BLAS threads: pinned to 1 ({'threadpoolctl' if threadpool_limits else 'env vars'})")
    print("status: " + ", ".join(f"{k} {v}" for k, v in Status.counts(result.status).items() if v))
    print(f"iterations: mean {result.iterations.mean():.2f}, max {result.iterations.max()}")
    print(f"max |A a - b|: {np.abs(result.residual).max():.2e} N·m")
    print(f"dual Newton : {t_ours * 1e6:9.2f} us/frame (best of {REPEATS}, all {n} frames)")
    print(
        f"SLSQP loop  : {t_slsqp * 1e6:9.2f} us/frame "
        f"({subset.size} frames, best of {SLSQP_PASSES})"
    )
    print(f"ratio       : {t_slsqp / t_ours:9.0f} x faster")
    print(f"max |a - a_SLSQP| on the subset: {np.abs(result.a[subset] - a_ref).max():.2e}")
    if t_whole is not None:
        lo, hi = OPENSIM_MS_PER_FRAME
        print(
            f"whole static_optimization(model, motion): {t_whole * 1e6:.2f} us/frame "
            f"(best of {REPEATS}, target 10) = {t_slsqp / t_whole:.0f} x the SLSQP solve "
            f"alone (target 200); OpenSim StaticOptimization {lo:g}-{hi:g} ms/frame "
            f"(quoted): {lo * 1e-3 / t_whole:.0f}-{hi * 1e-3 / t_whole:.0f} x"
        )


if __name__ == "__main__":
    if threadpool_limits is not None:
        with threadpool_limits(limits=1):
            main()
    else:
        main()
