"""The chain's segment layout, the QP's k x k solve, the warm-started optimisation and
its compiled engine.

The fast geometry is checked against a straightforward evaluation kept here (a loop over
fascicles, segments and levels with the public pose functions) and against finite
differences; the QP paths (Cholesky substitution, warm starts) against the cold solve and
against Clarabel through cvxpy. ``engine="numba"``
(:mod:`spinestab.mechanics.chain_problem_kernels`, :mod:`spinestab.optimize.chain_qp_kernels`)
against ``engine="numpy"``, which evaluates the same formulas in another order: equations,
inverse dynamics, muscle state, QP solutions and loads agree to rounding, statuses exactly;
the QP kernel also against Clarabel and on the frames it hands to the reference (singular
Newton matrices, infeasible frames).
"""

from __future__ import annotations

import numpy as np
import pytest

from spinestab.conventions import from_clinical_deg
from spinestab.errors import InputError
from spinestab.io import christophy
from spinestab.mechanics.chain import N_LEVELS, mode_matrix
from spinestab.mechanics.chain_kinematics import body_points, chain_geometry, chain_pose
from spinestab.mechanics.chain_problem import chain_problems, level_tension_sums
from spinestab.mechanics.motion import point_to_point
from spinestab.optimize.chain_static import chain_static_optimization, solve_warm
from spinestab.optimize.qp import solve_box_qp
from spinestab.status import Status


@pytest.fixture(scope="module")
def chain():
    return christophy.load_christophy_chain().model


@pytest.fixture(scope="module")
def paper_task(chain):
    """The paper's movement (0 -> 60 deg flexion in 1 s) over the rhythm, every 10 ms."""
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=100
    )
    C = mode_matrix(chain, "rhythm")
    return tuple(x @ C.T for x in (motion.q, motion.qd, motion.qdd))


def reference_geometry(model, q):
    """Length, dL/dq, level moment arm and level pull, fascicle by fascicle and segment by
    segment: a segment from a lower to a higher body, unit vector w upwards, lengthens by
    ``a_jk . ((x_hi - c_j) x w)`` for every level j it spans, and pulls the bodies above
    the level by ``-w`` at ``x_hi`` (disc frame: ``R_{j+1}^T``)."""
    pose = chain_pose(model, q)
    x = body_points(model, pose, model.point_body, model.point_S)  # (n, P, 3)
    n, m = q.shape[0], model.n_muscles
    length = np.zeros((n, m))
    arm = np.zeros((n, m, N_LEVELS, 3))
    lma = np.zeros((n, m, N_LEVELS, 3))
    pull = np.zeros((n, m, N_LEVELS, 3))
    for i in range(m):
        for p in range(model.path_start[i], model.path_start[i + 1] - 1):
            lo, hi = p, p + 1
            if model.point_body[lo] > model.point_body[hi]:
                lo, hi = hi, lo
            d = x[:, hi] - x[:, lo]
            seg = np.linalg.norm(d, axis=1)
            length[:, i] += seg
            w = d / seg[:, None]
            for j in range(model.point_body[lo], model.point_body[hi]):
                moment = np.cross(x[:, hi] - pose.centre_S[:, j], w)
                arm[:, i, j] += np.einsum("nka,na->nk", pose.axes_S[:, j], moment)
                R_up = pose.R[:, j + 1]
                lma[:, i, j] -= np.einsum("nab,na->nb", R_up, moment)
                pull[:, i, j] -= np.einsum("nab,na->nb", R_up, w)
    return length, arm.reshape(n, m, 3 * N_LEVELS), lma, pull


def assert_same_geometry(model, q):
    g = chain_geometry(model, q)
    ref = reference_geometry(model, q)
    for name, fast, slow in zip(
        ("length", "moment_arm", "level_moment_arm", "level_pull"),
        (g.length, g.moment_arm, g.level_moment_arm, g.level_pull),
        ref,
    ):
        assert fast.shape == slow.shape, name
        scale = np.abs(slow).max()
        assert np.abs(fast - slow).max() <= 1e-12 * scale, name
        # Levels a fascicle does not cross stay exactly zero.
        assert np.all(fast[slow == 0.0] == 0.0), name


def test_geometry_matches_the_reference_over_the_paper_task(chain, paper_task):
    assert_same_geometry(chain, paper_task[0])


def test_geometry_matches_the_reference_at_random_postures(chain):
    # 70 frames: several chunks of frames, the last one partial.
    q = np.random.default_rng(11).normal(0.0, 0.15, (70, 15))
    assert_same_geometry(chain, q)


def zigzag_chain(chain):
    """The chain with one fascicle's path rerouted pelvis -> L3 -> L5 -> L1: it crosses
    L4-L5 three times (up, down, up) and L3-L4 twice."""
    i = chain.names.index("LTpT_T12_r")
    a, b = chain.path_start[i], chain.path_start[i + 1]
    body = chain.point_body.copy()
    point = chain.point_S.copy()
    order = [0, 3, 1, 5]  # bodies of the new path's points
    new_body = np.array(order)
    new_point = np.stack([chain.joint_centre_S[max(k - 1, 0)] + [0.04, 0.01, 0.03] for k in order])
    body = np.concatenate([body[:a], new_body, body[b:]])
    point = np.concatenate([point[:a], new_point, point[b:]])
    start = chain.path_start.copy()
    start[i + 1 :] += len(order) - (b - a)
    return chain.replace(point_body=body, point_S=point, path_start=start), i


def test_paths_that_cross_a_level_more_than_once(chain):
    model, i = zigzag_chain(chain)
    q = np.random.default_rng(12).normal(0.0, 0.15, (5, 15))
    assert_same_geometry(model, q)
    # dL/dq of the rerouted fascicle against central finite differences of its length.
    h = 1e-6
    g = chain_geometry(model, q[:1])
    fd = np.empty(15)
    for k in range(15):
        e = np.zeros(15)
        e[k] = h
        fd[k] = (
            chain_geometry(model, q[:1] + e).length[0, i]
            - chain_geometry(model, q[:1] - e).length[0, i]
        ) / (2 * h)
    np.testing.assert_allclose(g.moment_arm[0, i], fd, atol=1e-9)
    # The unmodified model, evaluated after the modified one, keeps its own layout.
    assert_same_geometry(chain, q)


def test_equations_are_the_geometry_times_the_muscle_forces(chain, paper_task):
    q, qd, qdd = paper_task
    p = chain_problems(chain, q, qd, qdd)
    n, m = q.shape[0], chain.n_muscles
    r = p.geometry.level_moment_arm.reshape(n, m, 15)
    f = p.muscle.active_per_activation
    np.testing.assert_allclose(p.A_level, np.swapaxes(r * f[..., None], 1, 2), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(p.A_eq, p.A_level)
    v = np.einsum("nmk,nk->nm", p.geometry.moment_arm, qd)
    np.testing.assert_allclose(p.velocity, v, rtol=0, atol=1e-15)
    passive = np.einsum("nm,nmk->nk", p.muscle.passive, r)
    b = p.dynamics.required_muscle.reshape(n, 15) - passive
    np.testing.assert_allclose(p.b_level, b, rtol=0, atol=1e-10)


# --- the QP ---------------------------------------------------------------------------


def clarabel(A, b):
    cvxpy = pytest.importorskip("cvxpy")
    a = cvxpy.Variable(A.shape[1])
    prob = cvxpy.Problem(cvxpy.Minimize(cvxpy.sum_squares(a)), [A @ a == b, a >= 0, a <= 1])
    prob.solve(solver=cvxpy.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return a.value


def test_warm_started_chain_optimisation_against_a_generic_solver(chain, paper_task):
    res = chain_static_optimization(chain, *paper_task)
    assert res.feasible
    p = res.problems
    # Anchor frames (0, 8, ...) and warm-started frames between them.
    for k in (0, 5, 37, 64, 99):
        ref = clarabel(p.A_eq[k], p.b_eq[k])
        np.testing.assert_allclose(res.activation[k], ref, atol=1e-5)
        assert np.sum(res.activation[k] ** 2) <= np.sum(ref**2) + 1e-7
    # Warm starts change the path, not the solution: the cold solve of every frame.
    cold = solve_box_qp(p.A_eq, p.b_eq, tol=1e-9)
    np.testing.assert_array_equal(res.status, cold.status)
    np.testing.assert_allclose(res.activation, cold.a, rtol=0, atol=1e-10)
    assert np.median(res.solution.iterations) < np.median(cold.iterations)


@pytest.mark.parametrize("engine", ["numpy", "numba"])
def test_warm_starts_keep_infeasible_and_cold_frames(chain, paper_task, engine):
    # Independent axial rotation at L5-S1 in some frames: INFEASIBLE anchors, so their
    # neighbours start cold; the statuses and activations are those of the cold solve.
    q, qd, qdd = (x.copy() for x in paper_task)
    q[16:40, 2] = np.radians(2.0)
    p = chain_problems(chain, q, qd, qdd)
    warm = solve_warm(p.A_eq, p.b_eq, tol=1e-9, engine=engine)
    cold = solve_box_qp(p.A_eq, p.b_eq, tol=1e-9)
    assert np.any(warm.status == Status.INFEASIBLE)
    np.testing.assert_array_equal(warm.status, cold.status)
    np.testing.assert_allclose(warm.a, cold.a, rtol=0, atol=1e-9)
    for name in ("saturated_lower", "saturated_upper"):
        np.testing.assert_array_equal(getattr(warm, name), getattr(cold, name))
    # The compiled kernel sums |A| in another order than the reference.
    rtol = 0.0 if engine == "numpy" else 1e-14
    np.testing.assert_allclose(warm.capacity, cold.capacity, rtol=rtol, atol=0)


def test_six_equations_against_a_generic_solver():
    # Six equations (two levels), random feasible problems whose free sets change over
    # several Newton iterations: the Cholesky substitution reaches Clarabel's minimisers,
    # from the least-norm start and warm started from another frame's multipliers.
    rng = np.random.default_rng(13)
    n, k, m = 12, 6, 40
    A = rng.normal(0.0, 1.0, (n, k, m)) * (rng.random((1, k, m)) < 0.7)
    b = np.einsum("nkm,nm->nk", A, rng.uniform(0.0, 1.0, (n, m)) ** 3)
    sol = solve_box_qp(A, b, max_iter=200)
    assert np.all(sol.status == Status.OPTIMAL)
    assert sol.iterations.max() >= 3
    warm = solve_box_qp(A, b, max_iter=200, start=np.roll(sol.multipliers, 1, axis=0))
    assert np.all(warm.status == Status.OPTIMAL)
    for f in range(n):
        ref = clarabel(A[f], b[f])
        np.testing.assert_allclose(sol.a[f], ref, atol=1e-6)
        np.testing.assert_allclose(warm.a[f], ref, atol=1e-6)
        assert np.sum(sol.a[f] ** 2) <= np.sum(ref**2) + 1e-8


def test_start_is_validated():
    A = np.ones((2, 6, 4))
    b = np.ones((2, 6))
    with pytest.raises(ValueError, match="start"):
        solve_box_qp(A, b, start=np.ones((2, 5)))
    with pytest.raises(ValueError, match="start"):
        solve_box_qp(A, b, start=np.full((2, 6), np.nan))


# --- the compiled engine ---------------------------------------------------------------

MUSCLE_FIELDS = (
    "active_per_activation",
    "passive",
    "dactive_dlength",
    "dpassive_dlength",
    "dactive_dvelocity",
)
DYNAMICS_FIELDS = (
    "inertial",
    "gravity",
    "passive",
    "external",
    "required_muscle",
    "inertial_force_S",
    "weight_S",
)


def close(fast, slow, rtol=1e-12, what=""):
    """Equal to ``rtol`` of the largest magnitude (rounding of sums in another order)."""
    fast, slow = np.asarray(fast), np.asarray(slow)
    assert fast.shape == slow.shape, what
    scale = max(np.abs(slow).max(), 1e-300)
    assert np.abs(fast - slow).max() <= rtol * scale, (what, np.abs(fast - slow).max(), scale)


def assert_same_problems(fast, slow):
    assert fast.engine == "numba" and slow.engine == "numpy"
    for name in ("A_level", "b_level", "A_eq", "b_eq", "velocity"):
        close(getattr(fast, name), getattr(slow, name), what=name)
    # Levels a fascicle does not cross stay exactly zero.
    assert np.all(fast.A_level[slow.A_level == 0.0] == 0.0)
    for name in MUSCLE_FIELDS:
        close(getattr(fast.muscle, name), getattr(slow.muscle, name), what=name)
    for name in DYNAMICS_FIELDS:
        close(getattr(fast.dynamics, name), getattr(slow.dynamics, name), what=name)
    for name in ("R", "centre_S", "axes_S", "E"):
        close(getattr(fast.geometry.pose, name), getattr(slow.geometry.pose, name), what=name)
    close(fast.geometry.length, slow.geometry.length, what="length")
    # The dense moment arms and pulls, evaluated when read (by the reference's code).
    for name in ("moment_arm", "level_moment_arm", "level_pull"):
        close(getattr(fast.geometry, name), getattr(slow.geometry, name), what=name)
        assert np.all(getattr(fast.geometry, name)[getattr(slow.geometry, name) == 0.0] == 0.0)


@pytest.mark.parametrize("mode", ["independent", "rhythm", "l5s1"])
def test_equations_match_the_reference_over_the_paper_task(chain, paper_task, mode):
    q, qd, qdd = paper_task
    fast = chain_problems(chain, q, qd, qdd, mode=mode, engine="numba")
    slow = chain_problems(chain, q, qd, qdd, mode=mode, engine="numpy")
    assert_same_problems(fast, slow)


def rerouted_chain(chain):
    """The chain with one fascicle rerouted pelvis -> L2 -> L4 -> torso: it crosses L3-L4
    and L2-L3 three times each (up, down, up) and L4-L5 and L1-L2 once."""
    i = chain.names.index("LTpL_L5_r")
    a, b = chain.path_start[i], chain.path_start[i + 1]
    bodies = [0, 4, 2, 5]
    new_point = np.stack(
        [chain.joint_centre_S[max(k - 1, 0)] + [-0.05, 0.02, 0.02 * k] for k in bodies]
    )
    start = chain.path_start.copy()
    start[i + 1 :] += len(bodies) - (b - a)
    model = chain.replace(
        point_body=np.concatenate([chain.point_body[:a], bodies, chain.point_body[b:]]),
        point_S=np.concatenate([chain.point_S[:a], new_point, chain.point_S[b:]]),
        path_start=start,
    )
    return model, i


def test_equations_match_the_reference_at_random_states(chain):
    # Random postures, rates and accelerations, an external moment, and a model with a
    # path that crosses levels more than once (several segments per level and fascicle).
    model, i = rerouted_chain(chain)
    rng = np.random.default_rng(21)
    n = 40
    q, qd, qdd = rng.normal(0, 0.1, (n, 15)), rng.normal(0, 1.0, (n, 15)), rng.normal(0, 4, (n, 15))
    ext = rng.normal(0.0, 5.0, (n, 3))
    for m in (chain, model):
        fast = chain_problems(m, q, qd, qdd, external_moment_S=ext, engine="numba")
        slow = chain_problems(m, q, qd, qdd, external_moment_S=ext, engine="numpy")
        assert_same_problems(fast, slow)
    # The rerouted fascicle does cross L3-L4 with several segments: its moment arm there
    # is the sum over them (the reference's), and not zero.
    assert np.abs(fast.geometry.level_moment_arm[:, i, 2]).min() > 0.0


def test_level_sums_match_the_dense_products(chain, paper_task):
    q, qd, qdd = paper_task
    fast = chain_problems(chain, q, qd, qdd, engine="numba")
    slow = chain_problems(chain, q, qd, qdd, engine="numpy")
    force = np.random.default_rng(5).uniform(0.0, 300.0, fast.velocity.shape)
    for got, want in zip(level_tension_sums(fast, force), level_tension_sums(slow, force)):
        close(got, want)
    # The numpy engine's sums are the products with the dense arrays.
    g = chain_geometry(chain, q)
    np.testing.assert_array_equal(
        level_tension_sums(slow, force)[1], np.einsum("nm,nmjk->njk", force, g.level_pull)
    )


@pytest.mark.parametrize("mode", ["independent", "rhythm"])
def test_static_optimisation_matches_the_reference(chain, paper_task, mode):
    fast = chain_static_optimization(chain, *paper_task, mode=mode, engine="numba")
    slow = chain_static_optimization(chain, *paper_task, mode=mode, engine="numpy")
    # The compiled path evaluates no dense (frames, fascicles, 15) geometry; its arrays are
    # evaluated when first read.
    assert "_dense" not in vars(fast.problems.geometry)
    close(fast.problems.geometry.level_pull, slow.problems.geometry.level_pull)
    assert "_dense" in vars(fast.problems.geometry)
    np.testing.assert_array_equal(fast.status, slow.status)
    np.testing.assert_array_equal(fast.solution.iterations, slow.solution.iterations)
    for name in ("activation", "force", "muscle_moment"):
        close(getattr(fast, name), getattr(slow, name), rtol=1e-11, what=name)
    # What is left of the required moment (rounding, with independent levels): to the
    # rounding of the muscle moment.
    scale = np.abs(slow.muscle_moment).max()
    for name in ("level_residual", "level_deficit"):
        diff = np.abs(getattr(fast, name) - getattr(slow, name)).max()
        assert diff <= 1e-12 * scale, name
    # Loads to the rounding of the force balance (terms of the order of the compression).
    scale = np.abs(slow.loads.compression).max()
    for name in ("compression", "shear_anterior", "shear_right"):
        diff = np.abs(getattr(fast.loads, name) - getattr(slow.loads, name)).max()
        assert diff <= 1e-14 * scale, name
    for name in ("saturated_lower", "saturated_upper"):
        np.testing.assert_array_equal(getattr(fast.solution, name), getattr(slow.solution, name))


def random_problems(rng, n, k, m):
    """Feasible problems whose free sets change over several Newton iterations, similar
    from frame to frame (so that warm starts are used)."""
    base = rng.normal(0.0, 1.0, (k, m)) * (rng.random((k, m)) < 0.7)
    A = base + 0.05 * rng.normal(0.0, 1.0, (n, k, m)) * (base != 0.0)
    b = np.einsum("nkm,nm->nk", A, rng.uniform(0.0, 1.0, (n, m)) ** 3)
    return A, b


def test_compiled_qp_against_a_generic_solver_and_the_reference():
    rng = np.random.default_rng(8)
    A, b = random_problems(rng, 20, 9, 40)
    fast = solve_warm(A, b, tol=1e-9, engine="numba")
    slow = solve_warm(A, b, tol=1e-9, engine="numpy")
    assert np.all(fast.status == Status.OPTIMAL)
    assert fast.iterations.max() >= 3  # the cold anchors take several steps
    np.testing.assert_array_equal(fast.iterations, slow.iterations)
    np.testing.assert_allclose(fast.a, slow.a, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.multipliers, slow.multipliers, rtol=1e-10, atol=0)
    np.testing.assert_allclose(fast.residual, slow.residual, rtol=0, atol=1e-12)
    for f in (0, 3, 8, 13):  # anchors and warm-started frames
        np.testing.assert_allclose(fast.a[f], clarabel(A[f], b[f]), atol=1e-6)


def test_frames_the_kernel_hands_back_are_the_reference_solution():
    # Rank-deficient frames (a repeated equation: a singular Newton matrix, regularised
    # by the reference) and infeasible frames (moments beyond the fascicles' capacity)
    # between regular ones: the compiled path gives the reference's statuses and results.
    rng = np.random.default_rng(9)
    A, b = random_problems(rng, 24, 6, 30)
    A[[4, 9, 16], 5] = A[[4, 9, 16], 4]
    b[[4, 9, 16], 5] = b[[4, 9, 16], 4]
    b[[11, 12]] *= 50.0
    fast = solve_warm(A, b, tol=1e-9, engine="numba")
    slow = solve_warm(A, b, tol=1e-9, engine="numpy")
    assert np.count_nonzero(slow.status == Status.INFEASIBLE) == 2
    np.testing.assert_array_equal(fast.status, slow.status)
    np.testing.assert_allclose(fast.a, slow.a, rtol=0, atol=1e-9)
    bad = slow.status == Status.INFEASIBLE
    np.testing.assert_allclose(fast.missing_moment[bad], slow.missing_moment[bad], atol=1e-9)
    assert np.all(np.isnan(fast.multipliers[bad])) and np.all(fast.missing_moment[~bad] == 0)
    for f in (4, 9, 16):
        np.testing.assert_allclose(fast.a[f], clarabel(A[f], b[f]), atol=1e-6)


def test_a_non_finite_matrix_is_reported_as_by_the_reference():
    rng = np.random.default_rng(10)
    A, b = random_problems(rng, 12, 6, 20)
    A[7, 2, 3] = np.nan
    with pytest.raises(ValueError, match="A must be finite"):
        solve_warm(A, b, tol=1e-9, engine="numba")
    with pytest.raises(ValueError, match="A must be finite"):
        solve_box_qp(A, b)
    # Tolerances and right-hand sides are checked as by the reference.
    with pytest.raises(ValueError, match="tol"):
        solve_warm(np.nan_to_num(A), b, tol=1e-6, engine="numba")
    b[3, 1] = np.inf
    with pytest.raises(ValueError, match="b must be finite"):
        solve_warm(np.nan_to_num(A), b, tol=1e-9, engine="numba")


def test_unknown_engines_are_refused(chain):
    q = np.zeros((1, 15))
    with pytest.raises(InputError, match="engine"):
        chain_problems(chain, q, engine="fortran")
    with pytest.raises(InputError, match="engine"):
        solve_warm(np.ones((10, 6, 4)), np.ones((10, 6)), tol=1e-9, engine="fortran")
