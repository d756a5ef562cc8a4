"""The certified stability-constrained optimisation of the lumbar chain (optimize/chain_lmi.py).

The affine Hessian terms are checked against chain_stiffness and against second differences
of the potential; the optimum against cvxpy + Clarabel on the same SDP.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from spinestab.errors import InputError
from spinestab.io.christophy import load_christophy_chain
from spinestab.mechanics.chain import mode_matrix
from spinestab.mechanics.chain_problem import chain_problems
from spinestab.mechanics.chain_stability import (
    chain_matrices,
    chain_potential,
    chain_stiffness,
    chain_stiffness_terms,
    length_hessian,
    reduced_length_hessian,
)
from spinestab.optimize.chain_lmi import chain_stability_optimization, group_activation
from spinestab.optimize.chain_stability import minimum_stabilising_coactivation
from spinestab.status import Status

TOL = 1e-7  # certificate tolerance of the solver (its default)
#: Clarabel's own stopping tolerances set tight; its objective agrees with the certified one
#: to this (relative); activations (strongly convex objective: |a - a*|^2 <= gap) to ATOL_A
#: (measured: 1e-9 to 4e-6, the largest upright with independent levels and q = 5).
CLARABEL = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}
RTOL_OBJ = 1e-6
ATOL_A = 1e-5
AFFINE_ATOL = 1e-10  # [N·m/rad]: the affine terms vs chain_stiffness, rounding only


@pytest.fixture(scope="module")
def chain():
    return load_christophy_chain().model


def rhythm_posture(chain, flexion_deg, lateral_deg=0.0, axial_deg=0.0):
    return mode_matrix(chain, "rhythm") @ np.radians([-flexion_deg, lateral_deg, axial_deg])


@pytest.mark.parametrize("mode", ["independent", "rhythm"])
def test_hessian_is_affine_in_the_activations(chain, mode):
    rng = np.random.default_rng(3)
    C = mode_matrix(chain, mode)
    q = rng.normal(0.0, 0.1, (2, 15)) if mode == "independent" else rng.normal(0, 0.3, (2, 3)) @ C.T
    p = chain_problems(chain, q, mode=mode)
    f, P = p.muscle.active_per_activation, p.muscle.passive
    terms = chain_stiffness_terms(chain, q, f, P, bergmark_q=7.0, C=C)
    for _ in range(3):
        a = rng.uniform(0.0, 1.0, f.shape)
        ref = chain_stiffness(chain, q, a * f + P, bergmark_q=7.0, C=C).hessian
        np.testing.assert_allclose(terms.hessian(a), ref, rtol=0, atol=AFFINE_ATOL)
    # Each term is the change of the Hessian per unit activation of its fascicle alone.
    i = int(np.argmax(f[0]))
    e = np.zeros_like(f)
    e[:, i] = 1.0
    step = chain_stiffness(chain, q, e * f + P, bergmark_q=7.0, C=C).hessian
    base = chain_stiffness(chain, q, P, bergmark_q=7.0, C=C).hessian
    np.testing.assert_allclose(step - base, terms.H[:, i], rtol=0, atol=AFFINE_ATOL)
    np.testing.assert_allclose(base, terms.H0, rtol=0, atol=AFFINE_ATOL)


@pytest.mark.parametrize("mode", ["rhythm", "l5s1", "random"])
def test_reduced_length_hessian_is_the_projected_one(chain, mode):
    rng = np.random.default_rng(5)
    C = rng.normal(size=(15, 4)) if mode == "random" else mode_matrix(chain, mode)
    q = rng.normal(0.0, 0.15, (3, 15))
    full = length_hessian(chain, q)
    ref = np.einsum("pd,nmpq,qe->nmde", C, full, C)
    got = reduced_length_hessian(chain, q, C)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * (1 + np.abs(ref).max()))


@pytest.mark.parametrize("mode", ["rhythm", "independent", "random"])
def test_length_hessian_along_a_vector(chain, mode):
    """C^T d2L C v without the Hessians: the reduced Hessians applied to v, and central
    differences of the moment arms C^T dL/dq along C v."""
    from spinestab.mechanics.chain_kinematics import chain_geometry
    from spinestab.mechanics.chain_stability import reduced_length_hessian_along

    rng = np.random.default_rng(8)
    C = {"independent": np.eye(15), "random": rng.normal(size=(15, 4))}.get(mode)
    C = mode_matrix(chain, mode) if C is None else C
    q = rng.normal(0.0, 0.15, (40, 15))  # two chunks of frames
    v = rng.normal(size=(40, C.shape[1]))
    got = reduced_length_hessian_along(chain, q, C, v)
    ref = np.einsum("nmde,ne->nmd", reduced_length_hessian(chain, q, C), v)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
    h = 1e-6
    arm = [chain_geometry(chain, q + s * h * v @ C.T).moment_arm @ C for s in (1.0, -1.0)]
    np.testing.assert_allclose(
        got, (arm[0] - arm[1]) / (2 * h), rtol=0, atol=1e-7 * np.abs(ref).max()
    )
    with pytest.raises(ValueError, match="shape"):
        reduced_length_hessian_along(chain, q, C, v[:, :-1])


@pytest.mark.parametrize("mode", ["rhythm", "independent", "random"])
def test_mode_gravity_hessian_is_the_projected_one(chain, mode):
    """The gravity Hessian from the per-body maps against the 15 x 15 one, projected."""
    from spinestab.mechanics.chain_stability import _mode_hessians, gravity_hessian

    rng = np.random.default_rng(6)
    C = rng.normal(size=(15, 4)) if mode == "random" else mode_matrix(chain, mode)
    q = rng.normal(0.0, 0.15, (3, 15))
    ref = np.einsum("pd,npq,qe->nde", C, gravity_hessian(chain, q), C)
    _, got = _mode_hessians(chain, q, C)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("mode", ["rhythm", "independent"])
def test_terms_of_chosen_frames_are_those_of_every_frame(chain, mode):
    q = np.stack([rhythm_posture(chain, x, 0.2 * x) for x in np.linspace(0.0, 50.0, 40)])
    muscle = chain_problems(chain, q, mode=mode).muscle
    args = (chain, q, muscle.active_per_activation, muscle.passive)
    C = mode_matrix(chain, mode)
    every = chain_stiffness_terms(*args, bergmark_q=7.0, C=C)
    rows = [37, 2, 20]  # beyond one chunk of frames, out of order
    some = chain_stiffness_terms(*args, bergmark_q=7.0, C=C, frames=rows)
    for name in ("H0", "H", "per_tension"):
        ref = getattr(every, name)[rows]
        np.testing.assert_allclose(getattr(some, name), ref, rtol=0, atol=1e-13 * np.abs(ref).max())


@pytest.mark.parametrize("mode", ["rhythm", "independent"])
def test_mode_hessian_is_chain_stiffness(chain, mode):
    """The summed Hessian of the per-body maps (mode_hessian, and chain_stiffness, which
    sums the same maps) against the references in the level angles: tension_hessian, the
    Bergmark term, gravity_hessian and the discs, projected."""
    from spinestab.mechanics.chain_kinematics import chain_geometry
    from spinestab.mechanics.chain_stability import gravity_hessian, mode_hessian, tension_hessian

    rng = np.random.default_rng(12)
    q = np.stack([rhythm_posture(chain, x, 0.3 * x) for x in np.linspace(0.0, 60.0, 35)])
    C = mode_matrix(chain, mode)
    muscle = chain_problems(chain, q, mode=mode).muscle
    force = rng.uniform(0, 1, muscle.passive.shape) * muscle.active_per_activation + muscle.passive
    geom = chain_geometry(chain, q)
    g = geom.moment_arm
    berg = np.einsum("nm,nmp,nmq->npq", 6.0 * force / geom.length, g, g)
    muscle_ref = berg + tension_hessian(chain, q, force)
    full = muscle_ref + gravity_hessian(chain, q) + np.diag(chain.passive_stiffness.reshape(-1))
    ref = np.einsum("pd,npq,qe->nde", C, 0.5 * (full + np.swapaxes(full, 1, 2)), C)
    st = chain_stiffness(chain, q, force, bergmark_q=6.0, C=C)
    for got in (mode_hessian(chain, q, force, bergmark_q=6.0, C=C), st.hessian):
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    scale = np.abs(muscle_ref).max()
    np.testing.assert_allclose(st.muscle, muscle_ref, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(st.gravity, gravity_hessian(chain, q), rtol=0, atol=1e-12 * scale)


def test_kept_parts_give_the_hessian_and_the_projected_terms(chain):
    """ModeFrames (independent levels): the summed Hessian at activations equals
    chain_stiffness at the same tensions, the moment arms those of chain_geometry, and the
    terms projected on a basis per frame (the body maps along q = U r) the projections
    U^T H_i U, U^T H0 U of the full terms; U = I gives the full terms; a subset of frames
    (take, frames=) gives their rows."""
    from spinestab.mechanics.chain_kinematics import chain_geometry
    from spinestab.mechanics.chain_stability import mode_frames

    rng = np.random.default_rng(21)
    q = np.stack([rhythm_posture(chain, x, 0.3 * x) for x in np.linspace(0.0, 60.0, 7)])
    q += rng.normal(0.0, 0.03, q.shape)  # off the rhythm: every level on its own
    muscle = chain_problems(chain, q, mode="independent").muscle
    f, P = muscle.active_per_activation, muscle.passive
    kept = mode_frames(chain, q, f, P, bergmark_q=6.0)
    a = rng.uniform(0.0, 1.0, f.shape)
    ref = chain_stiffness(chain, q, a * f + P, bergmark_q=6.0).hessian
    np.testing.assert_allclose(kept.hessian(a), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    arm = chain_geometry(chain, q).moment_arm
    np.testing.assert_allclose(kept.arm, arm, rtol=0, atol=1e-12 * np.abs(arm).max())
    terms = chain_stiffness_terms(chain, q, f, P, bergmark_q=6.0)
    n = q.shape[0]
    for r in (3, 6, 9, 15):
        U = (
            np.linalg.qr(rng.normal(size=(n, 15, r)))[0]
            if r < 15
            else np.tile(np.eye(15), (n, 1, 1))
        )
        H0r, Hr = kept.projected(U)
        Ut = np.swapaxes(U, 1, 2)
        ref_H = Ut[:, None] @ terms.H @ U[:, None]
        ref_H0 = Ut @ terms.H0 @ U
        np.testing.assert_allclose(Hr, ref_H, rtol=0, atol=1e-12 * np.abs(ref_H).max())
        np.testing.assert_allclose(H0r, ref_H0, rtol=0, atol=1e-12 * np.abs(ref_H0).max())
        np.testing.assert_array_equal(Hr, np.swapaxes(Hr, 2, 3))
    rows = [5, 0, 3]
    for part in (kept.take(rows), mode_frames(chain, q, f, P, bergmark_q=6.0, frames=rows)):
        np.testing.assert_array_equal(part.frames, rows)
        np.testing.assert_allclose(part.hessian(a[rows]), kept.hessian(a)[rows], rtol=1e-13, atol=0)


def test_plain_recruitment_is_the_box_qp(chain, flexion_task):
    """The plain recruitment of the whole call (warm started from neighbouring frames,
    independent levels) is solve_box_qp's on every frame."""
    from spinestab.optimize.qp import solve_box_qp

    res = flexion_task
    ref = solve_box_qp(res.problems.A_eq, res.problems.b_eq, lower=0.0, upper=1.0, tol=1e-9)
    np.testing.assert_array_equal(res.plain.status, ref.status)
    np.testing.assert_allclose(res.plain.a, ref.a, rtol=0, atol=1e-10)
    scale = np.abs(ref.multipliers).max()
    np.testing.assert_allclose(res.plain.multipliers, ref.multipliers, rtol=0, atol=1e-9 * scale)


@pytest.fixture(scope="module")
def coarse_flexion(chain):
    """The paper's 0 -> 60 deg flexion in 1 s along the rhythm (coarse, 21 frames):
    (q, qd, qdd) (21, 15)."""
    from spinestab.conventions import from_clinical_deg
    from spinestab.mechanics.motion import point_to_point

    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=20.0
    )
    C = mode_matrix(chain, "rhythm")
    return tuple(x @ C.T for x in (motion.q, motion.qd, motion.qdd))


@pytest.fixture(scope="module")
def flexion_task(chain, coarse_flexion):
    """The coarse flexion, each level on its own (independent levels), q = 10."""
    return chain_stability_optimization(chain, *coarse_flexion, bergmark_q=10.0, consecutive=True)


def test_kept_parts_by_chunks_give_the_same_optimum(
    chain, coarse_flexion, flexion_task, monkeypatch
):
    """The kept Hessian parts are built chunk by chunk and kept only on the frames the LMI
    solver needs: chunks of 4 frames give the same result, to the bit."""
    import spinestab.optimize.chain_lmi as chain_lmi

    monkeypatch.setattr(chain_lmi, "_KEPT_CHUNK", 4)
    res = chain_stability_optimization(chain, *coarse_flexion, bergmark_q=10.0, consecutive=True)
    for name in ("status", "activation", "dual_bound", "min_eigenvalue", "subspace_dim"):
        np.testing.assert_array_equal(getattr(res, name), getattr(flexion_task, name))


def test_flexion_task_certificate_from_the_full_terms(flexion_task):
    """Independent levels over the coarse flexion: every frame OPTIMAL, and the certificate
    recomputed from the full 15 x 15 terms of every frame (built on first access) equals the
    reported one: the dual function at (lambda, Z) with Z = U Z_r U^T, the gap within the
    tolerance, the full LMI at the returned activations."""
    res = flexion_task
    assert np.all(res.status == Status.OPTIMAL), "\n".join(res.report())
    assert np.any(res.subspace_dim > 0) and np.all(res.subspace_dim < 15)
    lam, Z = res.multipliers
    A, b, H0, H = res.problems.A_eq, res.problems.b_eq, res.terms.H0, res.terms.H
    c = np.einsum("nkm,nk->nm", A, lam) + np.einsum("nde,nmde->nm", Z, H)
    a_min = np.clip(0.5 * c, 0.0, 1.0)
    dual = (
        np.einsum("nm,nm->n", a_min, a_min - c)
        + np.einsum("nk,nk->n", lam, b)
        - np.einsum("nde,nde->n", Z, H0 - res.margin * np.eye(15))
    )
    np.testing.assert_allclose(dual, res.dual_bound, rtol=1e-10, atol=1e-12)
    assert np.all(res.objective - dual <= TOL * (1.0 + res.objective))
    lmin = np.linalg.eigvalsh(res.terms.hessian(res.activation))[:, 0]
    np.testing.assert_allclose(res.min_eigenvalue, lmin, rtol=0, atol=1e-9)
    scale = np.sqrt(np.sum(H**2, axis=(2, 3))).max(axis=1)
    assert np.all(lmin >= res.margin - 1e-2 * TOL * scale)


def test_terms_built_where_needed_give_the_same_optimum(chain):
    """With independent levels the whole call builds the terms only where the plain
    recruitment misses the margin; on prebuilt terms of every frame the optimum is the same,
    and the result's terms are those of every frame."""
    from spinestab.optimize.chain_lmi import solve_chain_stability

    q = np.stack([rhythm_posture(chain, x) for x in np.linspace(0.0, 40.0, 9)])
    res = chain_stability_optimization(chain, q, bergmark_q=10.0, margin=5.0)
    assert 0 < np.sum(res.plain_min_eigenvalue < 5.0) < q.shape[0]
    p = res.problems
    terms = chain_stiffness_terms(
        chain, q, p.muscle.active_per_activation, p.muscle.passive, bergmark_q=10.0
    )
    ref = solve_chain_stability(chain, p, terms, bergmark_q=10.0, margin=5.0)
    np.testing.assert_array_equal(res.status, ref.status)
    np.testing.assert_allclose(res.activation, ref.activation, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.dual_bound, ref.dual_bound, rtol=1e-12)
    np.testing.assert_allclose(res.min_eigenvalue, ref.min_eigenvalue, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.terms.H, terms.H, rtol=0, atol=1e-13 * np.abs(terms.H).max())


def test_affine_hessian_matches_second_differences_of_the_potential(chain):
    from test_chain_stability import second_differences

    q = rhythm_posture(chain, 20.0, 5.0)
    rng = np.random.default_rng(11)
    p = chain_problems(chain, q[None])
    f, P = p.muscle.active_per_activation, p.muscle.passive
    a = rng.uniform(0.0, 0.2, f.shape)
    terms = chain_stiffness_terms(chain, q[None], f, P, bergmark_q=5.0)
    force = (a * f + P)[0]
    fd = second_differences(
        lambda x: chain_potential(chain, x, q, force, bergmark_q=5.0)[0], q, 1e-4
    )
    np.testing.assert_allclose(terms.hessian(a)[0], fd, atol=1e-4 * np.abs(fd).max())


def clarabel(res, frame):
    """The same SDP solved by Clarabel: (status, objective, activations)."""
    A, b = res.problems.A_eq[frame], res.problems.b_eq[frame]
    H0, H = res.terms.H0[frame], res.terms.H[frame]
    m, d = H.shape[0], H0.shape[0]
    a = cp.Variable(m)
    K = H0 + cp.reshape(H.reshape(m, d * d).T @ a, (d, d), order="C")
    cons = [A @ a == b, a >= 0, a <= 1, 0.5 * (K + K.T) >> res.margin * np.eye(d)]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(a)), cons)
    prob.solve(solver=cp.CLARABEL, **CLARABEL)
    return prob.status, prob.value, a.value


@pytest.mark.parametrize(
    ("mode", "bergmark_q", "flexion_deg", "margin"),
    [
        ("rhythm", 5.0, 0.0, 0.0),
        ("rhythm", 10.0, 10.0, 5.0),
        ("independent", 10.0, 0.0, 0.0),
        ("independent", 5.0, 0.0, 0.0),
        ("independent", 5.0, 10.0, 2.0),
    ],
)
def test_agrees_with_clarabel(chain, mode, bergmark_q, flexion_deg, margin):
    q = rhythm_posture(chain, flexion_deg)
    res = chain_stability_optimization(chain, q, mode=mode, bergmark_q=bergmark_q, margin=margin)
    assert res.status[0] == Status.OPTIMAL, res.report()
    # The constraint is active: the plain recruitment misses the margin.
    assert res.plain_min_eigenvalue[0] < margin
    status, value, a_ref = clarabel(res, 0)
    assert status == cp.OPTIMAL
    assert res.objective[0] == pytest.approx(value, rel=RTOL_OBJ)
    np.testing.assert_allclose(res.activation[0], a_ref, atol=ATOL_A)
    # The recomputed dual bound certifies the optimum.
    assert res.duality_gap[0] <= TOL * (1 + res.objective[0])
    assert res.multiplier_min_eigenvalue[0] >= -1e-12 * (1 + np.abs(res.multipliers[1]).max())


@pytest.mark.parametrize("mode", ["independent", "rhythm"])
def test_margin_is_respected(chain, mode):
    margin = 20.0
    res = chain_stability_optimization(
        chain, np.zeros(15), mode=mode, bergmark_q=10.0, margin=margin
    )
    assert res.status[0] == Status.OPTIMAL, res.report()
    scale = np.sqrt(np.sum(res.terms.H[0] ** 2, axis=(1, 2))).max()
    assert res.min_eigenvalue[0] >= margin - TOL * scale
    # Independently of the terms: the Hessian of the returned tensions.
    C = mode_matrix(chain, mode)
    st = chain_stiffness(chain, np.zeros((1, 15)), res.force, bergmark_q=10.0, C=C)
    assert st.min_eigenvalue[0] >= margin - TOL * scale
    A = res.problems.A_eq[0]
    assert np.abs(res.equality_residual[0]).max() <= TOL * (np.abs(A).max() + 1.0)
    assert np.all((res.activation >= 0.0) & (res.activation <= 1.0))


def test_certified_optimum_never_costs_more_than_the_uniform_floor(chain):
    """The floor recruitment of minimum_stabilising_coactivation is a feasible point of the
    same SDP, so the certified optimum can only be cheaper."""
    floor = minimum_stabilising_coactivation(chain, np.zeros(15), bergmark_q=10.0)
    res = chain_stability_optimization(chain, np.zeros(15), bergmark_q=10.0)
    assert res.status[0] == Status.OPTIMAL
    assert res.objective[0] <= np.sum(floor.result.activation[0] ** 2)
    assert res.objective[0] >= np.sum(res.plain.a[0] ** 2) - TOL


def test_group_activation_partitions_the_objective(chain):
    res = chain_stability_optimization(chain, np.zeros(15), mode="rhythm", bergmark_q=10.0)
    groups = group_activation(chain, res.activation)
    assert set(groups) == set(chain.groups)
    assert sum(v[0] for v in groups.values()) == pytest.approx(res.objective[0], rel=1e-12)


def test_infeasible_margin_has_a_certificate(chain):
    """No activation makes the upright chain this stiff along the rhythm: the frame is
    INFEASIBLE, the dual point proves it, and the best margin is Clarabel's."""
    margin = 1e5
    res = chain_stability_optimization(
        chain, np.zeros(15), mode="rhythm", bergmark_q=5.0, margin=margin
    )
    assert res.status[0] == Status.INFEASIBLE, res.report()
    assert res.certified_infeasible[0]
    assert res.dual_bound[0] > chain.n_muscles  # above any feasible sum a^2
    assert res.multiplier_min_eigenvalue[0] >= -1e-12 * np.abs(res.multipliers[1]).max()
    assert res.best_margin[0] < margin
    # The best margin against Clarabel's max-t SDP.
    A, b = res.problems.A_eq[0], res.problems.b_eq[0]
    H0, H = res.terms.H0[0], res.terms.H[0]
    m = H.shape[0]
    a, t = cp.Variable(m), cp.Variable()
    K = H0 + cp.reshape(H.reshape(m, 9).T @ a, (3, 3), order="C")
    prob = cp.Problem(
        cp.Maximize(t), [A @ a == b, a >= 0, a <= 1, 0.5 * (K + K.T) >> t * np.eye(3)]
    )
    prob.solve(solver=cp.CLARABEL, **CLARABEL)
    scale = np.sqrt(np.sum(H**2, axis=(1, 2))).max()
    assert res.best_margin[0] == pytest.approx(prob.value, abs=1e-6 * scale)
    # The reported activations achieve the reported margin.
    assert res.min_eigenvalue[0] == pytest.approx(res.best_margin[0], abs=1e-9 * scale)
    assert "INFEASIBLE" in res.report()[0]


@pytest.mark.parametrize(("mode", "nu"), [("independent", 0.01), ("rhythm", 0.5)])
def test_damping_lmi_agrees_with_clarabel(chain, mode, nu):
    """Upright, with a damping margin above what the certified Hessian recruitment gives
    (independent 0.0065, rhythm 0.28 N·m·s/rad): both LMIs, against Clarabel on the SDP, the
    damping from chain_matrices (the state matrix's D) at the returned tensions."""
    q = np.zeros((1, 15))
    res = chain_stability_optimization(chain, q, mode=mode, bergmark_q=10.0, damping_margin=nu)
    free = chain_stability_optimization(chain, q, mode=mode, bergmark_q=10.0)
    assert free.damping_min_eigenvalue[0] < nu and free.damping_margin is None
    assert res.status[0] == Status.OPTIMAL, res.report()
    assert res.damping_margin == nu
    C = mode_matrix(chain, mode)
    muscle, geom = res.problems.muscle, res.problems.geometry
    dv = muscle.dforce_dvelocity(np.ones(chain.n_muscles))[0]
    b = geom.moment_arm[0] @ C
    T = dv[:, None, None] * b[:, :, None] * b[:, None, :]
    A, bq = res.problems.A_eq[0], res.problems.b_eq[0]
    H0, H = res.terms.H0[0], res.terms.H[0]
    m, d = H.shape[0], H0.shape[0]
    a = cp.Variable(m)
    K = H0 + cp.reshape(H.reshape(m, d * d).T @ a, (d, d), order="C")
    D = cp.reshape(T.reshape(m, d * d).T @ a, (d, d), order="C")
    cons = [A @ a == bq, a >= 0, a <= 1, 0.5 * (K + K.T) >> 0, 0.5 * (D + D.T) >> nu * np.eye(d)]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(a)), cons)
    # Clarabel at its default tolerances: at 1e-10 it reports the 15 x 15 pair inaccurate.
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == cp.OPTIMAL
    assert res.objective[0] == pytest.approx(prob.value, rel=RTOL_OBJ)
    np.testing.assert_allclose(res.activation[0], a.value, atol=ATOL_A)
    assert res.objective[0] > free.objective[0]  # the damping LMI binds
    # Certificate: duality gap and both multipliers PSD.
    assert res.duality_gap[0] <= TOL * (1 + res.objective[0])
    Zd = res.solution.multipliers.damping[0]
    assert np.linalg.eigvalsh(Zd)[0] >= -1e-12 * (1 + np.abs(Zd).max())
    assert np.trace(Zd) > 0.0  # active
    # Both margins at the returned activations; D as the state matrix has it.
    scale = np.sqrt(np.sum(T**2, axis=(1, 2))).max()
    _, D_state, _ = chain_matrices(
        chain, q, res.force, muscle.dforce_dvelocity(res.activation), bergmark_q=10.0, C=C
    )
    lowest = np.linalg.eigvalsh(D_state[0])[0]
    assert lowest == pytest.approx(res.damping_min_eigenvalue[0], rel=1e-9)
    assert lowest >= nu - TOL * scale
    assert res.min_eigenvalue[0] >= -TOL * np.sqrt(np.sum(H**2, axis=(1, 2))).max()
    assert "damping min eig" in res.report()[0]


def test_damping_margin_the_recruitment_meets_changes_only_the_solver_path(chain):
    """Along the coarse flexion (rhythm), a damping margin below every frame's damping at
    the certified recruitment: the same optimum (the frames are solved on the full LMIs)."""
    from spinestab.conventions import from_clinical_deg
    from spinestab.mechanics.motion import point_to_point

    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=20.0
    )
    C = mode_matrix(chain, "rhythm")
    q, qd, qdd = (x @ C.T for x in (motion.q, motion.qd, motion.qdd))
    free = chain_stability_optimization(chain, q, qd, qdd, mode="rhythm", bergmark_q=10.0)
    nu = 0.5 * free.damping_min_eigenvalue.min()
    res = chain_stability_optimization(
        chain, q, qd, qdd, mode="rhythm", bergmark_q=10.0, damping_margin=nu
    )
    assert np.all(res.status == Status.OPTIMAL), res.report()
    np.testing.assert_allclose(res.activation, free.activation, atol=ATOL_A)
    np.testing.assert_allclose(res.objective, free.objective, rtol=RTOL_OBJ, atol=1e-9)
    assert np.all(res.damping_min_eigenvalue >= nu)
    np.testing.assert_allclose(res.plain_damping_min_eigenvalue, free.plain_damping_min_eigenvalue)
    assert np.all(np.trace(res.solution.multipliers.damping, axis1=1, axis2=2) < 1e-6)


def test_infeasible_damping_margin_has_a_certificate(chain):
    res = chain_stability_optimization(
        chain, np.zeros(15), mode="rhythm", bergmark_q=10.0, damping_margin=1e3
    )
    assert res.status[0] == Status.INFEASIBLE, res.report()
    assert res.certified_infeasible[0] and res.dual_bound[0] > chain.n_muscles
    best = res.solution.best_damping_margin[0]
    assert 0.0 < best < 1e3


def test_flexion_task_every_frame_certified(chain):
    """The paper's 0 -> 60 deg flexion in 1 s along the rhythm (coarse, 21 frames)."""
    from spinestab.conventions import from_clinical_deg
    from spinestab.mechanics.motion import point_to_point

    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=20.0
    )
    C = mode_matrix(chain, "rhythm")
    q, qd, qdd = (x @ C.T for x in (motion.q, motion.qd, motion.qdd))
    res = chain_stability_optimization(
        chain, q, qd, qdd, mode="rhythm", bergmark_q=10.0, consecutive=True
    )
    assert np.all(res.status == Status.OPTIMAL), "\n".join(res.report())
    assert np.all(res.min_eigenvalue >= -TOL * np.abs(res.terms.H).max() * 10)
    stable = res.plain_min_eigenvalue >= 0.0
    assert stable.any() and (~stable).any()
    # Where the plain recruitment is stable it is the optimum; elsewhere activation rises.
    np.testing.assert_allclose(res.activation[stable], res.plain.a[stable], atol=1e-9)
    assert np.all(res.objective[~stable] > np.sum(res.plain.a[~stable] ** 2, axis=1))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "free"}, "mode: 'free'"),
        ({"bergmark_q": -1.0}, "bergmark_q: must be"),
        ({"bergmark_q": float("nan")}, "bergmark_q: must be"),
        ({"margin": float("inf")}, "margin: must be"),
        ({"tol": 0.0}, "tol: must be"),
        ({"damping_margin": -1.0}, "damping_margin: must be"),
        ({"damping_margin": float("nan")}, "damping_margin: must be"),
        ({"q": np.zeros(14)}, r"q: must have shape"),
        ({"q": np.full(15, np.nan)}, "q: frame 0 holds NaN"),
        ({"q": np.r_[0.1, np.zeros(14)], "mode": "rhythm"}, "off the 'rhythm' mode"),
    ],
)
def test_bad_input_raises_input_error(chain, kwargs, match):
    args = {"q": np.zeros(15), "bergmark_q": 10.0} | kwargs
    with pytest.raises(InputError, match=match):
        chain_stability_optimization(chain, args.pop("q"), **args)


def test_not_a_chain_raises_input_error():
    with pytest.raises(InputError, match="chain: must be a ChainModel"):
        chain_stability_optimization(object(), np.zeros(15), bergmark_q=10.0)


def test_single_joint_limit_is_the_single_joint_stability_optimization(chain):
    """The bundled 48-line model as a chain, all levels locked but L5-S1: the certified chain
    optimisation is stable_static_optimization with the same energy criterion (Bergmark
    stiffness with the geometric term), on the paper's task (51 frames)."""
    from spinestab.io.muscle_table import load_model
    from spinestab.mechanics.chain import chain_from_single_joint
    from spinestab.mechanics.motion import point_to_point
    from spinestab.mechanics.stability import StiffnessModel
    from spinestab.optimize.static import StabilityConstraint, stable_static_optimization

    model = load_model()
    limit = chain_from_single_joint(model, chain)
    motion = point_to_point(np.zeros(3), np.radians([-60.0, 0.0, 0.0]), duration=1.0, rate_hz=50.0)
    stiffness = StiffnessModel(kind="bergmark", q=10.0, geometric=True, velocity=False)
    single = stable_static_optimization(
        model, motion, constraint=StabilityConstraint(margin=1.0, stiffness=stiffness)
    )

    def pad(x):
        out = np.zeros((x.shape[0], 15))
        out[:, :3] = x
        return out

    res = chain_stability_optimization(
        limit,
        pad(motion.q),
        pad(motion.qd),
        pad(motion.qdd),
        mode="l5s1",
        bergmark_q=10.0,
        margin=1.0,
        consecutive=True,
    )
    assert np.sum(res.plain_min_eigenvalue < 1.0) > 10  # the constraint is active
    np.testing.assert_array_equal(res.status, single.status)
    np.testing.assert_allclose(res.activation, single.stable.activation, atol=1e-9)


@pytest.fixture(scope="module")
def flexion_frames(chain):
    """Frames 0, 10 and 30 of the paper's 0 -> 60 deg flexion in 1 s (100 Hz) along the
    rhythm, with independent levels: the plain recruitment is unstable on all three."""
    from spinestab.conventions import from_clinical_deg
    from spinestab.mechanics.motion import point_to_point

    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=100.0
    )
    C = mode_matrix(chain, "rhythm")
    rows = [0, 10, 30]
    return tuple(x[rows] @ C.T for x in (motion.q, motion.qd, motion.qdd))


@pytest.fixture(scope="module")
def subspace_pair(chain, flexion_frames):
    """The optimisation on the subspaces of the weakest modes and on the full LMI."""
    return tuple(
        chain_stability_optimization(*(chain, *flexion_frames), bergmark_q=10.0, subspace=s)
        for s in (True, False)
    )


def test_subspace_optimum_is_the_full_one_and_clarabel(subspace_pair):
    """The relaxation U^T K U ⪰ 0 on the weakest modes: the first basis (3 modes) never
    gives the optimum, the enlarged ones (6, and 9 where 6 still misses the full LMI) do; it
    is Clarabel's optimum of the full 15 x 15 SDP and the full LMI solver's."""
    res, full = subspace_pair
    assert np.all(res.status == Status.OPTIMAL), "\n".join(res.report())
    np.testing.assert_array_equal(res.status, full.status)
    assert np.all(full.subspace_dim == 15)
    assert np.all(res.subspace_dim > 3) and np.all(res.subspace_dim < 15)
    assert {6, 9} <= set(res.subspace_dim.tolist())  # both enlargements occur
    np.testing.assert_allclose(res.activation, full.activation, rtol=0, atol=ATOL_A)
    np.testing.assert_allclose(res.objective, full.objective, rtol=RTOL_OBJ)
    for f in range(res.status.size):
        status, value, a_ref = clarabel(res, f)
        assert status == cp.OPTIMAL
        assert res.objective[f] == pytest.approx(value, rel=RTOL_OBJ)
        np.testing.assert_allclose(res.activation[f], a_ref, atol=ATOL_A)


def test_subspace_certificate_recomputed_by_hand(chain, subspace_pair, flexion_frames):
    """The certificate of a subspace frame from the full terms, written out: Z = U Z_r U^T
    is PSD of rank <= r, the Lagrange dual function at (lambda, Z) is within the tolerance
    of the objective, and the Hessian of the returned tensions (chain_stiffness, not the
    terms) meets the full LMI as strictly as the solver's own test."""
    res, _ = subspace_pair
    lam, Z = res.multipliers
    for f in range(res.status.size):
        A, b = res.problems.A_eq[f], res.problems.b_eq[f]
        H0, H = res.terms.H0[f], res.terms.H[f]
        z = np.linalg.eigvalsh(Z[f])
        scale_z = 1.0 + np.abs(Z[f]).max()
        assert z[0] >= -1e-12 * scale_z
        assert np.sum(z > 1e-9 * scale_z) <= res.subspace_dim[f]
        c = A.T @ lam[f] + np.einsum("de,mde->m", Z[f], H)
        a_min = np.clip(0.5 * c, 0.0, 1.0)
        dual = (
            a_min @ a_min - c @ a_min + lam[f] @ b - np.sum(Z[f] * (H0 - res.margin * np.eye(15)))
        )
        objective = res.activation[f] @ res.activation[f]
        assert objective - dual <= TOL * (1.0 + objective)
        assert dual == pytest.approx(res.dual_bound[f], rel=1e-10)
        scale = np.sqrt(np.sum(H**2, axis=(1, 2))).max()
        q = flexion_frames[0][f : f + 1]
        st = chain_stiffness(chain, q, res.force[f : f + 1], bergmark_q=10.0)
        assert st.min_eigenvalue[0] >= res.margin - 1e-2 * TOL * scale - AFFINE_ATOL


def test_subspace_falls_back_to_the_full_lmi_where_infeasible(chain):
    """No activation makes the upright chain this stiff with independent levels: the
    relaxations report INFEASIBLE (their best margin is not the full one), so the full
    15 x 15 LMI decides; the certificate and best margin are the full solver's."""
    kw = dict(bergmark_q=5.0, margin=1e4)
    res = chain_stability_optimization(chain, np.zeros(15), **kw)
    full = chain_stability_optimization(chain, np.zeros(15), subspace=False, **kw)
    assert res.status[0] == Status.INFEASIBLE, res.report()
    assert res.subspace_dim[0] == 15
    assert res.certified_infeasible[0]
    assert res.dual_bound[0] > chain.n_muscles
    assert res.best_margin[0] == full.best_margin[0]
    np.testing.assert_array_equal(res.activation, full.activation)
    assert res.best_margin[0] < kw["margin"]
    assert res.min_eigenvalue[0] == pytest.approx(res.best_margin[0], rel=1e-9)


def test_aligned_bases_keep_their_spans_and_follow_the_previous_frame():
    """Each basis rotated within its span to the one before it: orthonormal, the same
    projector, and a basis that is the previous one with columns permuted and signs
    flipped comes back as the previous one."""
    from spinestab.optimize.chain_lmi import _aligned

    rng = np.random.default_rng(3)
    U = np.linalg.qr(rng.standard_normal((6, 15, 6)))[0]
    U[3] = -U[2][:, [4, 0, 5, 1, 3, 2]]
    V = _aligned(U)
    eye = np.broadcast_to(np.eye(6), (6, 6, 6))
    np.testing.assert_allclose(np.swapaxes(V, 1, 2) @ V, eye, atol=1e-13)
    np.testing.assert_allclose(V @ np.swapaxes(V, 1, 2), U @ np.swapaxes(U, 1, 2), atol=1e-13)
    np.testing.assert_allclose(V[3], V[2], atol=1e-13)
    np.testing.assert_array_equal(V[0], U[0])


def test_consecutive_frames_solve_every_relaxation(chain):
    """The first 0.12 s of the paper's flexion at 1 kHz (every frame's plain recruitment
    unstable from the 9th on): with warm starts from neighbouring frames every relaxation
    converges (none ends on the full LMI or at the iteration limit), at the optimum of the
    frames solved one by one within the certificates: sum a^2 is 1-strongly convex, so a
    feasible point with duality gap g lies within sqrt(g) of the optimum."""
    from spinestab.conventions import from_clinical_deg
    from spinestab.mechanics.motion import point_to_point

    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=1000.0
    )
    C = mode_matrix(chain, "rhythm")
    q, qd, qdd = (x[:120] @ C.T for x in (motion.q, motion.qd, motion.qdd))
    res = chain_stability_optimization(chain, q, qd, qdd, bergmark_q=10.0, consecutive=True)
    alone = chain_stability_optimization(chain, q, qd, qdd, bergmark_q=10.0)
    assert np.all(res.status == Status.OPTIMAL), "\n".join(res.report())
    assert np.sum(res.subspace_dim > 0) >= 4 * 16  # enough frames for the chained solve
    assert np.all(res.subspace_dim < 15)
    assert res.solution.iterations.max() < 200
    np.testing.assert_allclose(res.objective, alone.objective, rtol=RTOL_OBJ)
    gaps = [np.sqrt(np.maximum(r.objective - r.dual_bound, 0.0)) for r in (res, alone)]
    distance = np.linalg.norm(res.activation - alone.activation, axis=1)
    assert np.all(distance <= gaps[0] + gaps[1] + 1e-9)


def test_frames_out_of_reach_are_equality_infeasible_to_the_last(chain):
    """30° of lateral bending in 1 s spread over the levels by the rhythm, solved with
    independent levels (100 Hz, q = 10):
    from 0.61 s the equations ask more than the fascicles can give. Every frame the plain QP
    proves out of reach is EQUALITY_INFEASIBLE for the certified optimisation, including
    the first, where the moments lie just outside the achievable set: neither Farkas' test
    nor the dual value decides it within the iteration limit, the distance to the
    achievable moments does (it ended NOT_CONVERGED)."""
    from spinestab.conventions import from_clinical_deg
    from spinestab.mechanics.motion import point_to_point

    motion = point_to_point(
        np.zeros(3), from_clinical_deg([0.0, 30.0, 0.0]), duration=1.0, rate_hz=100.0
    )
    C = mode_matrix(chain, "rhythm")
    q, qd, qdd = (x @ C.T for x in (motion.q, motion.qd, motion.qdd))
    res = chain_stability_optimization(chain, q, qd, qdd, bergmark_q=10.0, consecutive=True)
    out_of_reach = res.plain.status == Status.INFEASIBLE
    assert np.flatnonzero(out_of_reach)[0] == 61
    np.testing.assert_array_equal(res.status == Status.EQUALITY_INFEASIBLE, out_of_reach)
    assert np.all(res.status[~out_of_reach] == Status.OPTIMAL)


def test_frames_with_a_thin_stable_set_reach_their_certificate(chain):
    """30° of axial rotation in 1 s (spread by the rhythm, independent levels, 100 Hz), the
    softest stiffness (q = 2) and a margin of 20 N·m/rad: at 0.25-0.28 s the largest
    reachable margin is only a little above 20 and the barrier needs several hundred Newton
    steps (with a limit of 200 these frames ended NOT_CONVERGED). They are OPTIMAL, and one
    of them is Clarabel's optimum."""
    from spinestab.conventions import from_clinical_deg
    from spinestab.mechanics.motion import point_to_point

    motion = point_to_point(
        np.zeros(3), from_clinical_deg([0.0, 0.0, 30.0]), duration=1.0, rate_hz=100.0
    )
    C = mode_matrix(chain, "rhythm")
    q, qd, qdd = (x[25:29] @ C.T for x in (motion.q, motion.qd, motion.qdd))
    res = chain_stability_optimization(
        chain, q, qd, qdd, bergmark_q=2.0, margin=20.0, consecutive=True
    )
    assert np.all(res.status == Status.OPTIMAL), res.report()
    assert np.all(res.solution.iterations > 200)  # the case this test is about
    assert np.all(res.duality_gap <= TOL * (1 + res.objective))
    status, value, _ = clarabel(res, 3)
    assert status == cp.OPTIMAL
    assert res.objective[3] == pytest.approx(value, rel=RTOL_OBJ)
