"""Tests of the frame-vectorised static-optimisation QP (spinestab.optimize.qp)."""

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from spinestab.optimize.qp import BoxQPResult, solve_box_qp
from spinestab.status import Status

N_MUSCLES = 48
#: Stationarity 2a - A^T lam - mu_lo + mu_hi = 0 in activation units [-]: A^T lam is a sum
#: of 3 terms of size <= ~10, so rounding is ~1e-14; 1e-9 leaves room yet catches any
#: wrong factor or sign (those give O(1) errors).
ATOL_STATIONARITY = 1e-9
#: Equality residual relative to the frame's moment capacity; the solver stops at 1e-11.
RTOL_MOMENT = 1e-10
#: Agreement with Clarabel run at gap/feasibility tolerances 1e-10: an interior-point
#: iterate that close to the optimum of a 2-strongly-convex objective is within ~1e-7.
ATOL_CLARABEL = 1e-6
#: Agreement with SLSQP at ftol 1e-12 (an active-set SQP: exact on a QP once its active set
#: settles, up to its own linear-algebra tolerance).
ATOL_SLSQP = 1e-6
#: Tolerance on a moment compared with a hand-derived or reference value [N·m]: references
#: are exact sums of ~50 terms of size <= 40 N·m.
ATOL_MOMENT_NM = 1e-6
#: Closest achievable moment vs Clarabel's least-squares solution [N·m]: with a relative
#: gap of 1e-10 on a squared distance of ~1e4 (N·m)^2, the moment is good to ~1e-3 N·m.
ATOL_CLOSEST_NM = 1e-2


def realistic_A(rng, n, m=N_MUSCLES):
    """Moment per unit activation: f_max (50..400 N) x moment arms (+-0.01..0.1 m)."""
    f_max = rng.uniform(50.0, 400.0, size=(n, 1, m))
    arm = rng.uniform(0.01, 0.1, size=(n, 3, m)) * rng.choice([-1.0, 1.0], size=(n, 3, m))
    return f_max * arm


def sparse_activation(rng, n, m=N_MUSCLES, fraction=0.3):
    """Activations in [0, 1] with most muscles silent, as in a recruitment pattern."""
    return rng.uniform(0.0, 1.0, size=(n, m)) * (rng.random((n, m)) < fraction)


def feasible_instance(seed, n=40, m=N_MUSCLES):
    rng = np.random.default_rng(seed)
    A = realistic_A(rng, n, m)
    a_true = sparse_activation(rng, n, m)
    return A, np.einsum("kjm,km->kj", A, a_true), a_true


def clarabel_solution(A_k, b_k, lo, hi):
    a = cp.Variable(A_k.shape[1])
    problem = cp.Problem(cp.Minimize(cp.sum_squares(a)), [A_k @ a == b_k, a >= lo, a <= hi])
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert problem.status == cp.OPTIMAL
    return a.value


def clarabel_closest_moment(A_k, b_k, lo, hi):
    """Achievable moment closest to b_k (unique: a projection onto a convex set)."""
    a = cp.Variable(A_k.shape[1])
    problem = cp.Problem(cp.Minimize(cp.sum_squares(A_k @ a - b_k)), [a >= lo, a <= hi])
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert problem.status == cp.OPTIMAL
    return A_k @ a.value


def assert_kkt(A, b, res, lo=0.0, hi=1.0):
    """Check the KKT conditions from the returned a and lambda alone."""
    n, _, m = A.shape
    lo = np.broadcast_to(lo, (n, m))
    hi = np.broadcast_to(hi, (n, m))
    a, lam = res.a, res.multipliers
    assert np.all(a >= lo) and np.all(a <= hi)
    cap = res.capacity[:, None]
    assert np.all(np.abs(np.einsum("kjm,km->kj", A, a) - b) <= RTOL_MOMENT * cap)
    # mu = mu_lo - mu_hi = 2a - A^T lam; mu_lo >= 0 only at the lower bound, mu_hi >= 0 only
    # at the upper bound, both zero strictly inside.
    mu = 2.0 * a - np.einsum("kjm,kj->km", A, lam)
    at_lo = a <= lo
    at_hi = a >= hi
    inside = ~(at_lo | at_hi)
    assert np.all(np.abs(mu[inside]) <= ATOL_STATIONARITY)
    assert np.all(mu[at_lo & ~at_hi] >= -ATOL_STATIONARITY)
    assert np.all(mu[at_hi & ~at_lo] <= ATOL_STATIONARITY)
    assert np.all(res.kkt_residual <= ATOL_STATIONARITY)


def test_kkt_conditions_hold_on_random_instances():
    A, b, _ = feasible_instance(seed=1, n=200)
    with np.errstate(all="raise"):
        res = solve_box_qp(A, b)
    assert np.all(res.status == Status.OPTIMAL)
    assert_kkt(A, b, res)
    # Some bounds must be active, or the test would not exercise complementarity.
    assert res.saturated_lower.mean() > 0.2


def test_agrees_with_clarabel():
    A, b, _ = feasible_instance(seed=2, n=15)
    res = solve_box_qp(A, b)
    for k in range(A.shape[0]):
        np.testing.assert_allclose(
            res.a[k], clarabel_solution(A[k], b[k], 0.0, 1.0), atol=ATOL_CLARABEL
        )


def test_agrees_with_slsqp():
    A, b, _ = feasible_instance(seed=3, n=10)
    res = solve_box_qp(A, b)
    for k in range(A.shape[0]):
        out = minimize(
            lambda a: a @ a,
            np.full(N_MUSCLES, 0.5),
            jac=lambda a: 2 * a,
            method="SLSQP",
            bounds=[(0.0, 1.0)] * N_MUSCLES,
            constraints=[
                {"type": "eq", "fun": lambda a, k=k: A[k] @ a - b[k], "jac": lambda a, k=k: A[k]}
            ],
            options={"ftol": 1e-12, "maxiter": 500},
        )
        assert out.success
        np.testing.assert_allclose(res.a[k], out.x, atol=ATOL_SLSQP)


def decoupled_instance():
    """Muscles acting about one axis each: capacities are sums of positive entries."""
    arm = np.zeros((3, 12))
    arm[0, 0:4] = [0.05, 0.03, -0.04, -0.02]
    arm[1, 4:8] = [0.02, 0.01, -0.03, -0.01]
    arm[2, 8:12] = [0.06, 0.05, -0.07, -0.03]
    f_max = np.array([300.0, 200.0, 250.0, 100.0] * 3)
    return arm * f_max  # (3, 12) [N·m]


def test_infeasible_extension_is_flagged_with_axis_and_missing_moment():
    A_k = decoupled_instance()
    extensor_capacity = A_k[2, A_k[2] > 0].sum()  # 28 N·m
    b = np.array(
        [
            [5.0, -2.0, extensor_capacity + 40.0],  # 40 N·m short about Z
            [5.0, -2.0, 10.0],
        ]
    )  # feasible
    A = np.stack([A_k, A_k])
    res = solve_box_qp(A, b)
    assert list(res.status) == [Status.INFEASIBLE, Status.OPTIMAL]
    np.testing.assert_allclose(res.missing_moment[0], [0.0, 0.0, 40.0], atol=ATOL_MOMENT_NM)
    np.testing.assert_allclose(res.missing_moment[1], 0.0)
    np.testing.assert_allclose(res.missing_moment[0], -res.residual[0])
    z_muscles = np.arange(8, 12)
    np.testing.assert_array_equal(res.saturated_upper[0, z_muscles], A_k[2, 8:12] > 0)
    np.testing.assert_array_equal(res.saturated_lower[0, z_muscles], A_k[2, 8:12] < 0)
    assert np.isnan(res.multipliers[0]).all() and np.isnan(res.kkt_residual[0])
    # Certified by the Farkas test, not by running out of iterations.
    assert res.iterations[0] < 50
    np.testing.assert_array_equal(res.infeasible_frames, [0])


def test_infeasible_realistic_frames_give_the_closest_moment():
    A, b, _ = feasible_instance(seed=4, n=12)
    rng = np.random.default_rng(40)
    beyond = rng.random(12) < 0.5
    # Demand 30 % beyond the capacity h(u) = max_a u.A a along a random direction u.
    u = rng.normal(size=(12, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    h = np.maximum(np.einsum("kjm,kj->km", A, u), 0.0).sum(axis=1)
    b[beyond] = 1.3 * h[beyond, None] * u[beyond]
    res = solve_box_qp(A, b)
    np.testing.assert_array_equal(res.status == Status.INFEASIBLE, beyond)
    assert np.all(res.status[~beyond] == Status.OPTIMAL)
    assert np.all(res.iterations[beyond] < 50)
    for k in np.flatnonzero(beyond):
        achieved = A[k] @ res.a[k]
        np.testing.assert_allclose(
            achieved, clarabel_closest_moment(A[k], b[k], 0.0, 1.0), atol=ATOL_CLOSEST_NM
        )
        assert np.all((res.a[k] >= 0.0) & (res.a[k] <= 1.0))
        np.testing.assert_allclose(res.missing_moment[k], b[k] - achieved)
        # Along u at least the 30 % excess is missing (u.A a <= h for every a in the box).
        assert u[k] @ res.missing_moment[k] >= 0.3 * h[k] * (1 - 1e-12)


def test_zero_moment_arms_about_one_axis():
    """Rank-deficient A: no muscle acts about Y (e.g. a planar model), b_y = 0."""
    A, b, _ = feasible_instance(seed=5, n=10)
    A[:, 1, :] = 0.0
    b[:, 1] = 0.0
    b[:, [0, 2]] = np.einsum("kjm,km->kj", A, sparse_activation(np.random.default_rng(6), 10))[
        :, [0, 2]
    ]
    with np.errstate(all="raise"):
        res = solve_box_qp(A, b)
    assert np.all(res.status == Status.OPTIMAL)
    assert_kkt(A, b, res)
    for k in range(3):
        np.testing.assert_allclose(
            res.a[k], clarabel_solution(A[k], b[k], 0.0, 1.0), atol=ATOL_CLARABEL
        )


def test_dependent_rows_and_zero_matrix():
    A, b, a_true = feasible_instance(seed=7, n=6)
    A[:, 2] = A[:, 0] - 0.5 * A[:, 1]  # rank 2, b consistent
    b = np.einsum("kjm,km->kj", A, a_true)
    A[5] = 0.0
    b[5] = 0.0
    with np.errstate(all="raise"):
        res = solve_box_qp(A, b)
    assert np.all(res.status == Status.OPTIMAL)
    np.testing.assert_array_equal(res.a[5], 0.0)
    for k in range(2):
        np.testing.assert_allclose(
            res.a[k], clarabel_solution(A[k], b[k], 0.0, 1.0), atol=ATOL_CLARABEL
        )


def test_moment_about_an_axis_no_muscle_acts_on_is_infeasible():
    A, b, _ = feasible_instance(seed=8, n=3)
    A[:, 1, :] = 0.0
    b = np.einsum("kjm,km->kj", A, sparse_activation(np.random.default_rng(9), 3))
    b[1, 1] = 12.5
    with np.errstate(all="raise"):
        res = solve_box_qp(A, b)
    assert list(res.status) == [Status.OPTIMAL, Status.INFEASIBLE, Status.OPTIMAL]
    np.testing.assert_allclose(res.missing_moment[1], [0.0, 12.5, 0.0], atol=ATOL_MOMENT_NM)


@pytest.mark.parametrize("per_frame", [False, True])
def test_bounds_per_muscle_and_per_frame(per_frame):
    rng = np.random.default_rng(10)
    n = 8
    A = realistic_A(rng, n)
    shape = (n, N_MUSCLES) if per_frame else (N_MUSCLES,)
    lo = rng.uniform(0.0, 0.2, size=shape) * (rng.random(shape) < 0.5)
    hi = rng.uniform(0.4, 1.0, size=shape)
    hi[..., 0] = lo[..., 0]  # a muscle with a fixed activation
    a_true = lo + (hi - lo) * rng.random((n, N_MUSCLES))
    b = np.einsum("kjm,km->kj", A, a_true)
    with np.errstate(all="raise"):
        res = solve_box_qp(A, b, lower=lo, upper=hi)
    assert np.all(res.status == Status.OPTIMAL)
    assert_kkt(A, b, res, lo, hi)
    lo_n, hi_n = np.broadcast_to(lo, (n, N_MUSCLES)), np.broadcast_to(hi, (n, N_MUSCLES))
    for k in range(3):
        np.testing.assert_allclose(
            res.a[k], clarabel_solution(A[k], b[k], lo_n[k], hi_n[k]), atol=ATOL_CLARABEL
        )
    # The same frames beyond capacity, with a fixed muscle, are reported infeasible.
    res_bad = solve_box_qp(A, 1e3 * b, lower=lo, upper=hi)
    assert np.all(res_bad.status == Status.INFEASIBLE)
    assert np.all((res_bad.a >= lo_n) & (res_bad.a <= hi_n))
    np.testing.assert_allclose(res_bad.a[:, 0], lo_n[:, 0])


def test_iteration_cap_is_reported_as_not_converged_not_infeasible():
    A, b, _ = feasible_instance(seed=11, n=50)
    res = solve_box_qp(A, b, max_iter=1)
    capped = res.status == Status.NOT_CONVERGED
    assert capped.any()
    assert not np.any(res.status == Status.INFEASIBLE)
    assert np.all((res.a >= 0.0) & (res.a <= 1.0))
    np.testing.assert_allclose(res.residual, np.einsum("kjm,km->kj", A, res.a) - b, atol=1e-9)


def test_zero_demand_gives_zero_activation():
    A, _, _ = feasible_instance(seed=12, n=3)
    res = solve_box_qp(A, np.zeros((3, 3)))
    assert np.all(res.status == Status.OPTIMAL)
    np.testing.assert_array_equal(res.a, 0.0)


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    m=st.integers(1, N_MUSCLES),
    fraction=st.floats(0.0, 1.0),
    saturate=st.floats(0.0, 1.0),
)
def test_property_feasible_by_construction_is_solved(seed, m, fraction, saturate):
    rng = np.random.default_rng(seed)
    n = 5
    A = realistic_A(rng, n, m)
    a_true = sparse_activation(rng, n, m, fraction)
    a_true[rng.random((n, m)) < saturate * fraction] = 1.0
    b = np.einsum("kjm,km->kj", A, a_true)
    with np.errstate(all="raise"):
        res = solve_box_qp(A, b)
    # A feasible point exists, so the dual maximiser exists too (linear constraints need no
    # Slater point), even when b lies on the boundary of the achievable moments.
    assert np.all(res.status == Status.OPTIMAL)
    # a_true is feasible, so the minimum cannot exceed its cost; the allowance is the
    # cost of the residual (<= 1e-11 of capacity) spread over the activations.
    assert np.all(res.objective <= (a_true**2).sum(axis=1) + 1e-9)
    assert np.all(np.abs(res.residual) <= RTOL_MOMENT * res.capacity[:, None])


def test_result_is_read_only():
    A, b, _ = feasible_instance(seed=13, n=2)
    res = solve_box_qp(A, b)
    assert isinstance(res, BoxQPResult)
    with pytest.raises(ValueError, match="read-only"):
        res.a[0, 0] = 1.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"A": np.zeros((3, 48))}, "A must have shape"),
        ({"b": np.zeros((2, 3))}, "b must have shape"),
        ({"lower": np.zeros(47)}, "lower must be a scalar"),
        ({"upper": np.ones((4, 48))}, "upper must be a scalar"),
        ({"lower": 2.0}, "lower must be <= upper"),
        ({"b": np.full((3, 3), np.nan)}, "b must be finite"),
        ({"upper": np.inf}, "upper must be finite"),
        ({"tol": 0.0}, "tol"),
        ({"tol": 1e-6, "infeasibility_tol": 1e-9}, "tol <= infeasibility_tol"),
        ({"max_iter": 0}, "max_iter"),
    ],
)
def test_bad_input_is_rejected(kwargs, match):
    args = {"A": np.ones((3, 3, 48)), "b": np.zeros((3, 3))} | kwargs
    with pytest.raises(ValueError, match=match):
        solve_box_qp(args.pop("A"), args.pop("b"), **args)
