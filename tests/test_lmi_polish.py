"""The Newton polish of the stability-constrained optimum (optimize/lmi_polish.py).

The barrier of :func:`spinestab.optimize.lmi.solve_lmi_qp` stops early on a 3 x 3 LMI and the
polish finishes each frame: its optimum must meet the optimality conditions to rounding
(checked here from the returned activations and multipliers alone), agree with Clarabel run
at tight tolerances, and a start the polish cannot finish must be reported, not returned.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from spinestab.optimize import lmi
from spinestab.optimize.lmi import solve_lmi_qp
from spinestab.optimize.lmi_polish import eigen_curvature, eigen_terms, polish_rank_one
from spinestab.status import Status
from test_lmi import CLARABEL_TIGHT, realistic_frames

TOL = 1e-8
MARGIN = 60.0  # [N·m/rad]: binds on every frame of the instances (test_lmi's guard)
RTOL_KKT = 1e-10  # optimality residuals of a polished optimum (the barrier's are ~1e-8)


def _kkt(res, A, b, S0, S, margin):
    """Relative optimality residuals of every frame from the result alone: stationarity of
    the free muscles 2a = A^T lambda + <Z, S_i>, the moment equations, complementarity
    <Z, K(a) - mu I> and the LMI itself."""
    Z = res.multipliers.stiffness
    c = np.einsum("nkm,nk->nm", A, res.multipliers.equality) + np.einsum("nab,nmab->nm", Z, S)
    free = (res.a > 1e-9) & (res.a < 1 - 1e-9)
    scale = np.abs(c).max(axis=1)
    stationarity = np.where(free, np.abs(2 * res.a - c), 0.0).max(axis=1) / scale
    K = S0 + np.einsum("nm,nmab->nab", res.a, S)
    slack = K - margin * np.eye(3)
    s_scale = np.sqrt(np.sum(S**2, axis=(2, 3))).max(axis=1)
    complementarity = np.abs(np.einsum("nab,nab->n", Z, slack)) / (1 + res.objective)
    lmin = np.linalg.eigvalsh(0.5 * (K + np.swapaxes(K, 1, 2)))[:, 0]
    # Relative to the sum of the terms' sizes, the scale of their rounding.
    terms = np.einsum("nkm,nm->nk", np.abs(A), res.a).max(axis=1)
    equations = np.abs(np.einsum("nkm,nm->nk", A, res.a) - b).max(axis=1) / terms
    return stationarity, equations, complementarity, (lmin - margin) / s_scale


@pytest.fixture(scope="module")
def paper_frames(trunk48):
    """The LMI of the paper's Case 1 (0 -> 60 deg flexion in 1 s, 101 frames), Bergmark
    q = 10, margin 1e-3 N·m/rad: (A, b, S0, S, margin, plain QP multipliers)."""
    import spinestab as ss
    from spinestab.mechanics import stability

    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=100)
    plain = ss.static_optimization(trunk48, task)
    stiff = stability.StiffnessModel.paper("bergmark", 10.0)
    terms = stability.affine_terms(trunk48, plain.frames, stiff)
    energy = stability.energy_terms(trunk48, plain.frames, stiff, q_terms=terms.q_form())
    S = 0.5 * (energy.H + np.swapaxes(energy.H, 2, 3))
    return plain.problems.A_eq, plain.problems.b_eq, energy.H0, S, 1e-3, plain.solution.multipliers


def _solve(frames, **kw):
    A, b, S0, S, margin, lam = frames
    return solve_lmi_qp(
        A, b, S0, S, margin=margin, tol=TOL, equality_multipliers=lam, chain=True, **kw
    )


def test_polished_optimum_meets_the_optimality_conditions_to_rounding(paper_frames):
    A, b, S0, S, margin, _ = paper_frames
    res = _solve(paper_frames)
    assert np.all(res.status == Status.OPTIMAL)
    w = np.linalg.eigvalsh(res.multipliers.stiffness)
    binding = w[:, -1] > 0
    assert 30 <= binding.sum() < A.shape[0]  # the LMI binds on part of the movement
    stationarity, equations, complementarity, lmi_slack = _kkt(res, A, b, S0, S, margin)
    # The barrier alone stops at 1e-8 of the gap; two Newton steps from its point at 1e-4
    # leave residuals of rounding size.
    assert stationarity[binding].max() < RTOL_KKT, stationarity
    assert equations.max() < RTOL_KKT, equations
    assert complementarity[binding].max() < RTOL_KKT, complementarity
    assert np.abs(lmi_slack[binding]).max() < RTOL_KKT  # binding: at the margin
    assert np.all(np.abs(res.duality_gap[binding]) <= RTOL_KKT * (1 + res.objective[binding]))
    # Z = z v v^T: rank one, v the eigenvector of the smallest eigenvalue of K(a).
    assert np.all(np.abs(w[binding, :2]) <= 1e-12 * w[binding, -1:])


def test_polished_optimum_agrees_with_clarabel_at_tight_tolerances(paper_frames):
    A, b, S0, S, margin, _ = paper_frames
    res = _solve(paper_frames)
    binding = np.flatnonzero(np.linalg.norm(res.multipliers.stiffness, axis=(1, 2)) > 0)
    for f in binding[:: max(1, binding.size // 4)][:4]:
        a = cp.Variable(A.shape[2])
        K = S0[f] + sum(a[i] * S[f, i] for i in range(A.shape[2]))
        cons = [A[f] @ a == b[f], a >= 0, a <= 1, 0.5 * (K + K.T) >> margin * np.eye(3)]
        prob = cp.Problem(cp.Minimize(cp.sum_squares(a)), cons)
        prob.solve(solver=cp.CLARABEL, **CLARABEL_TIGHT)
        assert prob.status == "optimal"
        # Clarabel's own accuracy at these settings (an interior point: ~1e-6 in a).
        np.testing.assert_allclose(res.objective[f], prob.value, rtol=1e-8)
        np.testing.assert_allclose(res.a[f], a.value, atol=1e-5)


def test_the_barrier_alone_gives_the_same_optimum_within_its_tolerance(paper_frames, monkeypatch):
    """Without the polish (the barrier to ``tol``, as for frames it rejects) the result is the
    same optimum within the barrier's tolerance: the polish moves only the last digits."""
    polished = _solve(paper_frames)
    monkeypatch.setattr(lmi, "_POLISH_FROM", TOL)  # tol < _POLISH_FROM fails: no polish
    barrier = _solve(paper_frames)
    assert np.all(barrier.status == Status.OPTIMAL)
    assert barrier.iterations.sum() > 1.3 * polished.iterations.sum()
    np.testing.assert_allclose(polished.objective, barrier.objective, rtol=10 * TOL)
    assert np.abs(polished.a - barrier.a).max() < 1e-3  # the sqrt of the barrier's gap
    A, b, S0, S, margin, _ = paper_frames
    # The barrier's activations are the dual map's (stationary by construction); its point
    # is off the optimum in complementarity: the check can fail.
    _, _, complementarity, _ = _kkt(barrier, A, b, S0, S, margin)
    assert complementarity.max() > RTOL_KKT


def test_a_rank_two_optimum_is_left_to_the_barrier(monkeypatch):
    """Where two eigenvalues of K sit at the margin (these instances: gravity destabilises
    two axes alike) the optimum has no rank-one face: the polish reports it unfinished and
    the frame is solved by the barrier at ``tol`` from its start, bit for bit as without the
    polish (a batch this short is not chained)."""
    rng = np.random.default_rng(11)
    A, b, S0, S = realistic_frames(rng, 8)
    res = solve_lmi_qp(A, b, S0, S, margin=MARGIN, tol=TOL)
    w = np.linalg.eigvalsh(res.multipliers.stiffness)
    rank_two = w[:, 1] > 1e-6 * w[:, 2]
    assert rank_two.sum() >= 5
    trace = np.trace(res.multipliers.stiffness, axis1=1, axis2=2)
    attempt = polish_rank_one(
        A, b, S0, S, np.full(8, MARGIN), 0.0, 1.0, res.a, res.multipliers.equality, trace
    )
    assert not attempt.converged[rank_two].any()
    assert np.all(res.status == Status.OPTIMAL)
    monkeypatch.setattr(lmi, "_POLISH_FROM", TOL)
    barrier = solve_lmi_qp(A, b, S0, S, margin=MARGIN, tol=TOL)
    np.testing.assert_array_equal(res.a[rank_two], barrier.a[rank_two])


@pytest.mark.parametrize("seed", [3, 4])
def test_frames_with_two_active_lmis_keep_the_barrier(seed):
    """A frame where the stiffness and the damping LMI both bind has no rank-one face: it is
    solved by the barrier at ``tol`` and certified as before."""
    rng = np.random.default_rng(seed)
    A, b, S0, S = realistic_frames(rng, 3)
    r = rng.uniform(0.01, 0.1, (3, A.shape[2], 3))
    T = r[..., :, None] * r[..., None, :]
    T0 = np.zeros((3, 3, 3))
    plain = solve_lmi_qp(A, b, S0, S, margin=-1e9, tol=TOL)
    D = np.einsum("nm,nmab->nab", plain.a, T)
    nu = np.linalg.eigvalsh(D)[:, 0] * 1.5  # the plain optimum misses the damping margin too
    res = solve_lmi_qp(A, b, S0, S, margin=MARGIN, T0=T0, T=T, damping_margin=nu, tol=TOL)
    assert np.all(res.status == Status.OPTIMAL)
    assert np.all(res.duality_gap <= TOL * (1 + res.objective))
    assert np.all(res.damping_min_eigenvalue >= nu - 1e-6)


def test_the_eigenvalue_derivatives_of_the_newton_step_match_finite_differences():
    """The gradient ``u_1^T S_i u_1`` and the Hessian ``-sum_k c_k w_k w_k^T`` of the smallest
    eigenvalue that the polish's Newton matrix is built from, against central differences
    of the eigenvalue (``numpy.linalg.eigvalsh``) and of that gradient."""
    rng = np.random.default_rng(7)
    _, _, S0, S = realistic_frames(rng, 3)
    n, m = S.shape[:2]
    Sf = S.reshape(n, m, 9)
    a = rng.uniform(0.0, 0.5, (n, m))
    w, _, P = eigen_terms(S0, Sf, a)
    hessian = -np.einsum("nk,nik,njk->nij", eigen_curvature(w), P[:, :, 1:], P[:, :, 1:])
    h = 1e-6
    for i in (0, 17, 40):
        e = np.zeros(m)
        e[i] = h
        up, down = eigen_terms(S0, Sf, a + e), eigen_terms(S0, Sf, a - e)
        fd_grad = (up[0][:, 0] - down[0][:, 0]) / (2 * h)
        np.testing.assert_allclose(P[:, i, 0], fd_grad, rtol=1e-6, atol=1e-6)
        fd_hess = (up[2][:, :, 0] - down[2][:, :, 0]) / (2 * h)
        scale = np.abs(hessian[:, i]).max()
        np.testing.assert_allclose(hessian[:, i], fd_hess, rtol=0, atol=1e-5 * scale)
