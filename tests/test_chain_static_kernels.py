"""The compiled static optimisation of the chain against its numpy reference.

``engine="numba"`` (:mod:`spinestab.mechanics.chain_problem_kernels`,
:mod:`spinestab.optimize.chain_qp_kernels`) and ``engine="numpy"`` evaluate the same
formulas in another order: equations, inverse dynamics, muscle state, QP solutions and
loads agree to rounding, statuses exactly. The QP kernel is also checked against Clarabel
and on frames it hands to the reference (singular Newton matrices, infeasible frames).
"""

from __future__ import annotations

import numpy as np
import pytest

from spinestab.conventions import from_clinical_deg
from spinestab.errors import InputError
from spinestab.io import christophy
from spinestab.mechanics.chain import mode_matrix
from spinestab.mechanics.chain_kinematics import chain_geometry
from spinestab.mechanics.chain_problem import chain_problems, level_tension_sums
from spinestab.mechanics.motion import point_to_point
from spinestab.optimize.chain_static import chain_static_optimization, solve_warm
from spinestab.optimize.qp import solve_box_qp
from spinestab.status import Status

pytest.importorskip("numba")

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


@pytest.fixture(scope="module")
def chain():
    return christophy.load_christophy_chain().model


@pytest.fixture(scope="module")
def paper_task(chain):
    """The paper's movement (0 -> 60 deg flexion in 1 s) over the rhythm, every 5 ms."""
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=200
    )
    C = mode_matrix(chain, "rhythm")
    return tuple(x @ C.T for x in (motion.q, motion.qd, motion.qdd))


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
    close(fast.geometry.length, slow.geometry.length, what="length")
    # The dense moment arms and pulls, evaluated when read, are the reference's.
    for name in ("moment_arm", "level_moment_arm", "level_pull"):
        np.testing.assert_array_equal(getattr(fast.geometry, name), getattr(slow.geometry, name))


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


def clarabel(A, b):
    cvxpy = pytest.importorskip("cvxpy")
    a = cvxpy.Variable(A.shape[1])
    prob = cvxpy.Problem(cvxpy.Minimize(cvxpy.sum_squares(a)), [A @ a == b, a >= 0, a <= 1])
    prob.solve(solver=cvxpy.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return a.value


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


def test_unknown_engines_are_refused(chain):
    q = np.zeros((1, 15))
    with pytest.raises(InputError, match="engine"):
        chain_problems(chain, q, engine="fortran")
    with pytest.raises(InputError, match="engine"):
        solve_warm(np.ones((10, 6, 4)), np.ones((10, 6)), tol=1e-9, engine="fortran")
