"""The chain's segment layout, the QP's k x k solve and the warm-started optimisation.

The fast geometry is checked against a straightforward evaluation kept here (a loop over
fascicles, segments and levels with the public pose functions) and against finite
differences; the QP paths (Cholesky substitution, warm starts) against the cold solve and
against Clarabel through cvxpy.
"""

from __future__ import annotations

import numpy as np
import pytest

from spinestab.conventions import from_clinical_deg
from spinestab.io import christophy
from spinestab.mechanics.chain import N_LEVELS, mode_matrix
from spinestab.mechanics.chain_kinematics import body_points, chain_geometry, chain_pose
from spinestab.mechanics.chain_problem import chain_problems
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
