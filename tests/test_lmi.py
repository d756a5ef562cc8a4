"""Tests of the stability-constrained static-optimisation SDP solver (optimize/lmi.py).

References are computed independently: cvxpy + Clarabel for the SDPs and the plain QP, and
SLSQP on the smallest-eigenvalue constraint as the generic local competitor.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spinestab.optimize.lmi import solve_lmi_qp
from spinestab.optimize.slsqp import _EigenConstraint, solve_eigenvalue_slsqp
from spinestab.status import Status

N_MUSCLES = 48
GRAVITY_STIFFNESS = 122.5  # m g d of the trunk [N·m/rad], destabilising in flexion and lateral bend

TOL = 1e-8  # solver certificate tolerance passed to solve_lmi_qp
RTOL_OBJ_REF = 1e-6  # Clarabel stops at ~1e-8 relative gap; objectives of two solvers agree to this
# Strong convexity (Hessian 2I): |a - a*|^2 <= gap, so activations agree to ~sqrt of the gaps.
ATOL_A_REF = 2e-3
RTOL_MARGIN_REF = 1e-6  # best margin vs Clarabel's max-t SDP, relative to max ||S_i||_F
FEAS_TOL_SLSQP = 1e-6  # what counts as a feasible SLSQP point (relative equality/eigen error)
# A point violating the constraints by FEAS_TOL_SLSQP can undercut the optimum by ~multiplier x
# violation; multipliers are O(1) in normalised units.
RTOL_OBJ_SLSQP = 1e-5
ATOL_QP = 1e-7  # plain-QP activations vs Clarabel run at tight tolerances (CLARABEL_TIGHT)
CLARABEL_TIGHT = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12}
RTOL_GAP_NOT_CONVERGED = 1e-5  # near-degenerate frames stall at gaps of ~1e-7 relative (see docs)
FD_STEP = 1e-6  # central differences on the eigenvalue gradient
RTOL_FD = 1e-5


@pytest.fixture(autouse=True)
def _raise_on_fp_errors():
    with np.errstate(all="raise"):
        yield


def realistic_frames(rng, n, m=N_MUSCLES, passive=20.0):
    """Random frames with the structure of the trunk model.

    ``A_i = f_max,i r_i`` (f_max 50-400 N, moment-arm entries ±0.01-0.1 m),
    ``S_i = k_i r_i r_i^T + f_max,i H_i`` with the Bergmark stiffness ``k_i = q f_max,i / L_i``
    (q 2-10, L 0.1-0.4 m) and a small, mostly destabilising, indefinite geometric term ``H_i``
    [m]; ``S0`` is gravity ``-m g d diag(1, 1, 0)`` plus a random passive PSD part [N·m/rad].
    The required moment is produced by a sparse activation pattern, so ``A a = b`` is feasible.
    """
    f_max = rng.uniform(50.0, 400.0, (n, m))
    r = rng.uniform(0.01, 0.1, (n, m, 3)) * rng.choice([-1.0, 1.0], (n, m, 3))
    length = rng.uniform(0.1, 0.4, (n, m))
    k = rng.uniform(2.0, 10.0, (n, m)) * f_max / length
    Hr = rng.normal(0.0, 0.02, (n, m, 3, 3))
    H = 0.5 * (Hr + np.swapaxes(Hr, -1, -2)) - 0.02 * np.eye(3)
    S = k[..., None, None] * r[..., :, None] * r[..., None, :] + f_max[..., None, None] * H
    A = np.swapaxes(f_max[..., None] * r, 1, 2)
    P = rng.normal(0.0, 1.0, (n, 3, 3))
    S0 = (
        -GRAVITY_STIFFNESS * np.diag([1.0, 1.0, 0.0])
        + passive * np.einsum("nij,nkj->nik", P, P) / 3
    )
    a_ref = rng.uniform(0.0, 0.3, (n, m)) * (rng.uniform(size=(n, m)) < 0.5)
    b = np.einsum("nim,nm->ni", A, a_ref)
    return A, b, S0, S


def stiffness(S0, S, a):
    return S0 + np.einsum("nm,nmij->nij", a, S)


def cvxpy_sdp(A, b, S0, S, margin, T0=None, T=None, damping_margin=None):
    """Reference optimum of one frame with Clarabel; returns (status, objective, a)."""
    m = A.shape[1]
    a = cp.Variable(m)
    K = S0 + sum(a[i] * S[i] for i in range(m))
    cons = [A @ a == b, a >= 0, a <= 1, 0.5 * (K + K.T) >> margin * np.eye(3)]
    if T0 is not None:
        D = T0 + sum(a[i] * T[i] for i in range(m))
        cons.append(0.5 * (D + D.T) >> damping_margin * np.eye(3))
    prob = cp.Problem(cp.Minimize(cp.sum_squares(a)), cons)
    prob.solve(solver=cp.CLARABEL)
    return prob.status, prob.value, a.value


def cvxpy_max_margin(A, b, S0, S):
    m = A.shape[1]
    a, t = cp.Variable(m), cp.Variable()
    K = S0 + sum(a[i] * S[i] for i in range(m))
    prob = cp.Problem(
        cp.Maximize(t), [A @ a == b, a >= 0, a <= 1, 0.5 * (K + K.T) >> t * np.eye(3)]
    )
    prob.solve(solver=cp.CLARABEL)
    return prob.value


def assert_certificate(res, A, b, S, margin, frames):
    s_scale = np.sqrt(np.sum(S**2, axis=(2, 3))).max(axis=1)
    eq_scale = np.abs(A).max(axis=(1, 2)) + np.abs(b).max(axis=1)
    margin = np.broadcast_to(margin, (A.shape[0],))
    for f in frames:
        assert res.status[f] == Status.OPTIMAL, f"frame {f}: status {res.status[f]}"
        assert res.duality_gap[f] <= TOL * (1 + res.objective[f]), f"frame {f}"
        assert res.duality_gap[f] >= -TOL * (1 + res.objective[f]), f"frame {f}: weak duality"
        assert np.all(np.abs(res.equality_residual[f]) <= TOL * eq_scale[f]), f"frame {f}"
        assert res.lmi_min_eigenvalue[f] >= margin[f] - TOL * s_scale[f], f"frame {f}"
        assert np.all((res.a[f] >= 0) & (res.a[f] <= 1)), f"frame {f}"


@pytest.mark.parametrize("margin", [1.0, 60.0, 200.0])
def test_agrees_with_clarabel_sdp(margin):
    rng = np.random.default_rng(11)
    A, b, S0, S = realistic_frames(rng, 8)
    res = solve_lmi_qp(A, b, S0, S, margin=margin, tol=TOL)
    assert_certificate(res, A, b, S, margin, range(8))
    for f in range(8):
        status, obj, a = cvxpy_sdp(A[f], b[f], S0[f], S[f], margin)
        assert status == "optimal"
        np.testing.assert_allclose(res.objective[f], obj, rtol=RTOL_OBJ_REF)
        np.testing.assert_allclose(res.a[f], a, atol=ATOL_A_REF)


def test_lmi_is_active_in_the_test_instances():
    # Guard: the instances must make the LMI bind, or the SDP tests would only test the QP.
    rng = np.random.default_rng(11)
    A, b, S0, S = realistic_frames(rng, 8)
    res = solve_lmi_qp(A, b, S0, S, margin=60.0, tol=TOL)
    z_norm = np.linalg.norm(res.multipliers.stiffness, axis=(1, 2))
    assert np.all(z_norm > 0)
    np.testing.assert_allclose(res.lmi_min_eigenvalue, 60.0, atol=1e-4)


def test_damping_lmi_agrees_with_clarabel():
    rng = np.random.default_rng(5)
    A, b, S0, S = realistic_frames(rng, 4)
    # Damping per unit activation ~ d_i r_i r_i^T (PSD), no passive damping.
    r = rng.uniform(0.01, 0.1, (4, N_MUSCLES, 3)) * rng.choice([-1.0, 1.0], (4, N_MUSCLES, 3))
    T = (
        rng.uniform(50.0, 300.0, (4, N_MUSCLES))[..., None, None]
        * r[..., :, None]
        * r[..., None, :]
    )
    T0 = np.zeros((4, 3, 3))
    nu = 0.5  # [N·m·s/rad]
    res = solve_lmi_qp(A, b, S0, S, margin=20.0, T0=T0, T=T, damping_margin=nu, tol=TOL)
    assert_certificate(res, A, b, S, 20.0, range(4))
    assert np.all(res.damping_min_eigenvalue >= nu - 1e-6)
    for f in range(4):
        status, obj, a = cvxpy_sdp(A[f], b[f], S0[f], S[f], 20.0, T0[f], T[f], nu)
        assert status == "optimal"
        np.testing.assert_allclose(res.objective[f], obj, rtol=RTOL_OBJ_REF)
        np.testing.assert_allclose(res.a[f], a, atol=ATOL_A_REF)


def test_lmi_met_by_the_plain_solution_but_not_by_the_constrained_one():
    """The solver leaves out an LMI the plain-QP solution meets; where the solution of the
    other LMI then violates it, the frame must be solved with both (cvxpy reference).

    The second LMI here is a budget on weighted activation, ``(beta - sum_i w_i a_i) I >= nu I``
    (T_i = -w_i I, T0 = beta I), set between what the plain solution and the solution of the
    stiffness LMI alone spend: the first meets it, the second does not.
    """
    rng = np.random.default_rng(11)
    n = 8
    A, b, S0, S = realistic_frames(rng, n)
    w = rng.uniform(0.1, 1.0, (n, N_MUSCLES))
    beta = 10.0
    T0 = np.broadcast_to(beta * np.eye(3), (n, 3, 3)).copy()
    T = -w[..., None, None] * np.eye(3)
    plain = solve_lmi_qp(A, b, S0, S, margin=-1e9, tol=TOL)
    stiff = solve_lmi_qp(A, b, S0, S, margin=20.0, tol=TOL)
    spent_plain, spent_stiff = np.sum(w * plain.a, axis=1), np.sum(w * stiff.a, axis=1)
    frames = np.flatnonzero(
        (plain.status == Status.OPTIMAL)
        & (stiff.status == Status.OPTIMAL)
        & (spent_stiff > spent_plain + 0.05)
    )
    assert frames.size >= 4, "the seed must give frames on this path"
    nu = np.full(n, 1.0)
    nu[frames] = beta - (spent_plain[frames] + 0.7 * (spent_stiff[frames] - spent_plain[frames]))
    res = solve_lmi_qp(A, b, S0, S, margin=20.0, T0=T0, T=T, damping_margin=nu, tol=TOL)
    for f in frames:
        status, obj, a = cvxpy_sdp(A[f], b[f], S0[f], S[f], 20.0, T0[f], T[f], nu[f])
        if status == "infeasible":
            assert res.status[f] == Status.INFEASIBLE
            continue
        assert status == "optimal"
        assert_certificate(res, A, b, S, 20.0, [f])
        assert res.damping_min_eigenvalue[f] >= nu[f] - 1e-6
        np.testing.assert_allclose(res.objective[f], obj, rtol=RTOL_OBJ_REF)
        np.testing.assert_allclose(res.a[f], a, atol=ATOL_A_REF)
        assert res.objective[f] > stiff.objective[f] + 1e-9  # the second LMI binds
    assert np.sum(res.status[frames] == Status.OPTIMAL) >= 3


def test_never_worse_than_slsqp_min_eigenvalue():
    rng = np.random.default_rng(3)
    n = 10
    A, b, S0, S = realistic_frames(rng, n)
    margin = 150.0
    res = solve_lmi_qp(A, b, S0, S, margin=margin, tol=TOL)
    sl = solve_eigenvalue_slsqp(
        A,
        b,
        S0,
        S,
        criterion="min_eigenvalue",
        threshold=margin,
        chain=False,
        feas_tol=FEAS_TOL_SLSQP,
    )
    assert sl.feasible.sum() >= n // 2, "reference too weak to compare against"
    for f in range(n):
        if sl.feasible[f]:
            assert res.objective[f] <= sl.objective[f] + RTOL_OBJ_SLSQP * (1 + sl.objective[f]), (
                f"frame {f}"
            )
        else:
            assert cvxpy_sdp(A[f], b[f], S0[f], S[f], margin)[0] != "optimal" or (
                res.status[f] == Status.OPTIMAL
            ), f"frame {f}: SLSQP failed and so did solve_lmi_qp"
    assert_certificate(res, A, b, S, margin, range(n))


def test_feasible_where_slsqp_started_far_away_fails():
    # SLSQP from a bad start with a small budget: a local method can stop infeasible, the SDP
    # solver has no start to get wrong.
    rng = np.random.default_rng(4)
    A, b, S0, S = realistic_frames(rng, 6)
    margin = 200.0
    sl = solve_eigenvalue_slsqp(
        A, b, S0, S, criterion="min_eigenvalue", threshold=margin, warm_start=np.ones(N_MUSCLES),
        chain=False, max_iter=5,
    )  # fmt: skip
    res = solve_lmi_qp(A, b, S0, S, margin=margin, tol=TOL)
    assert not sl.feasible.all()
    assert_certificate(res, A, b, S, margin, range(6))


def test_plain_qp_solution_returned_unchanged():
    rng = np.random.default_rng(8)
    n = 5
    A, b, S0, S = realistic_frames(rng, n, passive=400.0)  # stiff enough that the QP is stable
    a_qp = np.empty((n, N_MUSCLES))
    for f in range(n):
        a = cp.Variable(N_MUSCLES)
        cp.Problem(cp.Minimize(cp.sum_squares(a)), [A[f] @ a == b[f], a >= 0, a <= 1]).solve(
            solver=cp.CLARABEL, **CLARABEL_TIGHT
        )
        a_qp[f] = a.value
    lmin_qp = np.linalg.eigvalsh(stiffness(S0, S, a_qp))[:, 0]
    margin = lmin_qp - 1.0  # the QP optimum satisfies the LMI strictly
    res = solve_lmi_qp(A, b, S0, S, margin=margin, tol=TOL)
    np.testing.assert_allclose(res.a, a_qp, atol=ATOL_QP)
    assert np.all(res.status == Status.OPTIMAL)
    assert np.all(res.multipliers.stiffness == 0.0)  # LMI inactive: no barrier phase at all
    assert np.all(np.abs(res.duality_gap) <= TOL * (1 + res.objective))


def test_infeasible_margin_reports_best_margin():
    rng = np.random.default_rng(21)
    n = 4
    A, b, S0, S = realistic_frames(rng, n)
    t_ref = np.array([cvxpy_max_margin(A[f], b[f], S0[f], S[f]) for f in range(n)])
    margin = t_ref + 25.0  # beyond reach in every frame
    res = solve_lmi_qp(A, b, S0, S, margin=margin, tol=TOL)
    s_scale = np.sqrt(np.sum(S**2, axis=(2, 3))).max(axis=1)
    assert np.all(res.status == Status.INFEASIBLE)
    np.testing.assert_allclose(
        res.best_margin, t_ref, atol=0, rtol=0.0 + RTOL_MARGIN_REF * s_scale.max() / t_ref.min()
    )
    # The activations achieve it: A a = b, in the box, lambda_min(K(a)) = best_margin.
    np.testing.assert_allclose(res.lmi_min_eigenvalue, res.best_margin, rtol=1e-7)
    assert np.all(np.abs(res.equality_residual) <= 1e-6)
    assert np.all((res.a >= 0) & (res.a <= 1))
    assert np.all(np.isnan(res.duality_gap))


def test_nearly_infeasible_margin_is_solved():
    # 5 N·m/rad below the largest achievable margin (~1% of it): many muscles saturate.
    rng = np.random.default_rng(21)
    A, b, S0, S = realistic_frames(rng, 2)
    t_ref = np.array([cvxpy_max_margin(A[f], b[f], S0[f], S[f]) for f in range(2)])
    res = solve_lmi_qp(A, b, S0, S, margin=t_ref - 5.0, tol=TOL)
    assert_certificate(res, A, b, S, t_ref - 5.0, range(2))


def test_equality_infeasible_is_distinct():
    rng = np.random.default_rng(2)
    A, b, S0, S = realistic_frames(rng, 3)
    b[1] *= 100.0  # far beyond the moment capacity
    res = solve_lmi_qp(A, b, S0, S, margin=10.0, tol=TOL)
    assert res.status[1] == Status.EQUALITY_INFEASIBLE
    assert res.status[0] == res.status[2] == Status.OPTIMAL
    a = cp.Variable(N_MUSCLES)
    prob = cp.Problem(cp.Minimize(cp.norm(A[1] @ a - b[1])), [a >= 0, a <= 1])
    prob.solve(solver=cp.CLARABEL)
    np.testing.assert_allclose(np.linalg.norm(res.equality_residual[1]), prob.value, rtol=1e-6)


def test_warm_start_reproduces_the_solution():
    rng = np.random.default_rng(9)
    A, b, S0, S = realistic_frames(rng, 6)
    cold = solve_lmi_qp(A, b, S0, S, margin=80.0, tol=TOL)
    warm = solve_lmi_qp(A, b, S0, S, margin=85.0, tol=TOL, warm_start=cold)
    ref = solve_lmi_qp(A, b, S0, S, margin=85.0, tol=TOL)
    assert_certificate(warm, A, b, S, 85.0, range(6))
    np.testing.assert_allclose(warm.objective, ref.objective, rtol=10 * TOL)


def test_multipliers_are_a_valid_dual_point():
    # Recompute the dual function from the returned multipliers: it must match dual_objective
    # and Z must be PSD, so dual_objective is a true lower bound.
    rng = np.random.default_rng(13)
    A, b, S0, S = realistic_frames(rng, 4)
    mu = 100.0
    res = solve_lmi_qp(A, b, S0, S, margin=mu, tol=TOL)
    lam, Z = res.multipliers.equality, res.multipliers.stiffness
    assert np.all(np.linalg.eigvalsh(Z)[:, 0] >= 0)
    c = np.einsum("nim,ni->nm", A, lam) + np.einsum("nmij,nij->nm", S, Z)
    a = np.clip(c / 2, 0, 1)
    g = (
        np.sum(a**2 - c * a, axis=1)
        + np.sum(lam * b, axis=1)
        - np.einsum("nij,nij->n", Z, S0 - mu * np.eye(3))
    )
    np.testing.assert_allclose(g, res.dual_objective, rtol=1e-10)
    np.testing.assert_allclose(a, res.a, atol=1e-12)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    m=st.integers(12, 48),
    margin=st.floats(-50.0, 400.0),
    upper=st.floats(0.3, 1.0),
)
def test_property_certificate_or_certified_infeasibility(seed, m, margin, upper):
    rng = np.random.default_rng(seed)
    A, b, S0, S = realistic_frames(rng, 3, m=m)
    b *= upper  # keeps a_ref * upper inside the shrunken box
    res = solve_lmi_qp(A, b, S0, S, margin=margin, upper=upper, tol=TOL)
    assert np.all(res.status != Status.EQUALITY_INFEASIBLE)
    # NOT_CONVERGED is allowed only on near-degenerate frames (margin within reach, nearly optimal).
    for f in np.flatnonzero(res.status == Status.NOT_CONVERGED):
        assert res.best_margin[f] >= margin - 1e-6 * (1 + abs(margin))
        assert res.duality_gap[f] <= RTOL_GAP_NOT_CONVERGED * (1 + res.objective[f])
    assert np.all((res.a >= 0) & (res.a <= upper))
    opt = np.flatnonzero(res.status == Status.OPTIMAL)
    s_scale = np.sqrt(np.sum(S**2, axis=(2, 3))).max(axis=1)
    for f in opt:
        assert res.duality_gap[f] <= TOL * (1 + res.objective[f])
        assert res.lmi_min_eigenvalue[f] >= margin - TOL * s_scale[f]
    for f in np.flatnonzero(res.status == Status.INFEASIBLE):
        assert res.best_margin[f] < margin
        np.testing.assert_allclose(
            res.lmi_min_eigenvalue[f], res.best_margin[f], rtol=1e-6, atol=1e-6
        )
    # Raising the margin never lowers the optimum (nested feasible sets).
    harder = solve_lmi_qp(A, b, S0, S, margin=margin + 20.0, upper=upper, tol=TOL)
    both = (res.status == Status.OPTIMAL) & (harder.status == Status.OPTIMAL)
    assert np.all(
        harder.objective[both] >= res.objective[both] - 2 * TOL * (1 + harder.objective[both])
    )
    assert np.all(harder.status[res.status == Status.INFEASIBLE] == Status.INFEASIBLE)


@pytest.mark.parametrize("criterion", ["spectral_abscissa", "min_eigenvalue"])
def test_eigenvalue_gradient_matches_central_differences(criterion):
    rng = np.random.default_rng(17)
    m, k = 6, 6 if criterion == "spectral_abscissa" else 3
    M0 = rng.normal(size=(k, k))
    M = rng.normal(size=(m, k, k))
    if criterion == "min_eigenvalue":
        M0, M = M0 + M0.T, M + np.swapaxes(M, 1, 2)
    value_grad = _EigenConstraint(M0, M, criterion)
    a = rng.uniform(0.2, 0.8, m)
    fd = np.array(
        [
            (value_grad(a + FD_STEP * e)[0] - value_grad(a - FD_STEP * e)[0]) / (2 * FD_STEP)
            for e in np.eye(m)
        ]
    )
    np.testing.assert_allclose(value_grad(a)[1], fd, rtol=RTOL_FD, atol=RTOL_FD)


@pytest.mark.parametrize("criterion", ["spectral_abscissa", "min_eigenvalue"])
def test_eigen_constraint_keeps_only_the_last_points_decomposition(criterion):
    """SLSQP asks for the value and then the gradient at a point: the decomposition is kept
    between the two, never reused at another point (nor after the array is changed in
    place), and every value and gradient is that of a fresh evaluation, bit for bit."""
    rng = np.random.default_rng(8)
    m, k = 7, 4
    M0 = rng.normal(size=(k, k))
    M = rng.normal(size=(m, k, k))
    if criterion == "min_eigenvalue":
        M0, M = M0 + M0.T, M + np.swapaxes(M, 1, 2)
    kept = _EigenConstraint(M0, M, criterion)
    a, b = rng.uniform(size=m), rng.uniform(size=m)
    for x in (a, a, b, a):
        fresh = _EigenConstraint(M0, M, criterion)
        assert kept.value(x) == fresh.value(x)
        np.testing.assert_array_equal(kept.gradient(x), fresh(x)[1])
    x = a.copy()
    kept.value(x)
    x[:] = b  # the same array, another point
    assert kept.value(x) == _EigenConstraint(M0, M, criterion).value(b)
    np.testing.assert_array_equal(kept.gradient(x), _EigenConstraint(M0, M, criterion)(b)[1])


def test_slsqp_spectral_abscissa_meets_its_constraint():
    rng = np.random.default_rng(6)
    n, m = 3, N_MUSCLES
    A, b, S0, S = realistic_frames(rng, n)
    damp = rng.uniform(0.0, 1.0, (n, m))[..., None, None] * np.eye(3)  # [N·m·s/rad]
    M0 = np.zeros((n, 6, 6))
    M0[:, :3, 3:] = np.eye(3)  # unit trunk inertia [kg·m²]
    M0[:, 3:, :3] = -S0
    M0[:, 3:, 3:] = -0.1 * np.eye(3)
    M = np.zeros((n, m, 6, 6))
    M[:, :, 3:, :3] = -S
    M[:, :, 3:, 3:] = -damp
    sl = solve_eigenvalue_slsqp(A, b, M0, M, criterion="spectral_abscissa", threshold=1e-3)
    assert np.all(sl.feasible)
    assert np.all(sl.eigenvalue <= -1e-3 + 1e-6)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"A": np.zeros((3, 48))}, "A must have shape"),
        ({"b": np.zeros((2, 4))}, "b must have shape"),
        (
            {"S0": np.array([[[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]] * 2)},
            "S0 must be symmetric",
        ),
        ({"lower": 0.5, "upper": 0.2}, "lower must be <= upper"),
        ({"T0": np.zeros((2, 3, 3))}, "must be given together"),
        ({"tol": -1.0}, "tol must be a positive"),
        ({"margin": np.nan}, "margin must be finite"),
    ],
)
def test_bad_input_raises(kwargs, match):
    rng = np.random.default_rng(0)
    A, b, S0, S = realistic_frames(rng, 2)
    args = {"A": A, "b": b, "S0": S0, "S": S, "margin": 1.0} | kwargs
    with pytest.raises(ValueError, match=match):
        solve_lmi_qp(args.pop("A"), args.pop("b"), args.pop("S0"), args.pop("S"), **args)


@pytest.mark.xfail(
    strict=True,
    reason="known stall: the dual barrier Newton method stops at "
    "the iteration limit with a relative gap of 3e-4 on this synthetic frame; "
    "it is reported as NOT_CONVERGED with its gap, never as OPTIMAL",
)
def test_known_stall_on_a_synthetic_frame_is_reported_not_hidden():
    rng = np.random.default_rng(122758245)
    A, b, S0, S = realistic_frames(rng, 3, m=16)
    res = solve_lmi_qp(A, b, S0, S, margin=0.0, upper=1.0, tol=TOL)
    assert res.status[2] == Status.NOT_CONVERGED  # reported, with its gap
    assert res.duality_gap[2] > TOL * (1 + res.objective[2])
    # The property the solver aims for (and misses here): near-optimal when it stops.
    assert res.duality_gap[2] <= RTOL_GAP_NOT_CONVERGED * (1 + res.objective[2])


def test_large_lmi_newton_system_is_the_dense_one():
    """The per-frame system of LMIs above 3 x 3 (free rows, upper triangle, Cholesky) solves
    the same equations as the batched dense path of the 3 x 3 ones."""
    from spinestab.optimize.lmi import _large_newton_solve, _skron

    rng = np.random.default_rng(2)
    n, m, k_eq, d = 3, 40, 5, 6
    ns = d * (d + 1) // 2
    p = k_eq + 2 * ns
    G = rng.normal(size=(n, m, p))
    free = rng.random((n, m)) < 0.4
    inverses = []
    for _ in range(2):
        X = rng.normal(size=(n, d, d))
        inverses.append(X @ np.swapaxes(X, 1, 2) + d * np.eye(d))
    tau = rng.uniform(0.1, 1.0, n)
    rhs = rng.normal(size=(n, p, 2))
    H = 0.5 * np.einsum("nmp,nm,nmq->npq", G, free.astype(float), G)
    for k, Zi in enumerate(inverses):
        blk = slice(k_eq + ns * k, k_eq + ns * (k + 1))
        H[:, blk, blk] += tau[:, None, None] * _skron(Zi)
    ridge = 1e-12 * (1.0 + np.trace(H, axis1=1, axis2=2) / p)
    ref = np.linalg.solve(H + ridge[:, None, None] * np.eye(p), rhs)
    got = _large_newton_solve(G, free, inverses, tau, rhs, (k_eq, d, ns))
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())


def test_large_lmi_from_a_cold_start_agrees_with_clarabel():
    """A 5 x 5 LMI without equality multipliers to start from: the plain QP phase takes
    Newton steps (no LMI block yet), then the barrier phase the large-LMI system; every
    frame certified and equal to the Clarabel optimum."""
    rng = np.random.default_rng(5)
    n, m, d = 4, 30, 5
    A = rng.normal(size=(n, 3, m)) * 20.0
    b = np.einsum("nkm,nm->nk", A, rng.uniform(0.0, 0.5, (n, m)))
    R = rng.normal(size=(n, m, d))
    S = rng.uniform(1.0, 50.0, (n, m))[..., None, None] * R[..., :, None] * R[..., None, :]
    X = rng.normal(size=(n, d, d)) * 30.0
    S0 = 0.5 * (X + np.swapaxes(X, 1, 2)) - 40.0 * np.eye(d)
    res = solve_lmi_qp(A, b, S0, S, margin=10.0, tol=TOL)
    assert_certificate(res, A, b, S, 10.0, range(n))
    assert np.all(res.lmi_min_eigenvalue > np.linalg.eigvalsh(S0)[:, 0])  # the LMI acted
    for f in range(n):
        a = cp.Variable(m)
        K = S0[f] + sum(a[i] * S[f, i] for i in range(m))
        cons = [A[f] @ a == b[f], a >= 0, a <= 1, 0.5 * (K + K.T) >> 10.0 * np.eye(d)]
        prob = cp.Problem(cp.Minimize(cp.sum_squares(a)), cons)
        prob.solve(solver=cp.CLARABEL)
        assert prob.status == "optimal"
        np.testing.assert_allclose(res.objective[f], prob.value, rtol=RTOL_OBJ_REF)
        np.testing.assert_allclose(res.a[f], a.value, atol=ATOL_A_REF)
