"""Linearisation (K, V, A) against finite differences of the nonlinear equations of motion."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import spinestab as ss
from spinestab.mechanics import dynamics, kinematics, stability
from spinestab.mechanics.model import ModelSpec, MuscleSet, TrunkBody, build_model
from spinestab.mechanics.motion import Motion
from spinestab.mechanics.muscle import muscle_state
from spinestab.mechanics.problem import evaluate_motion

H_FD = 1e-6  # central-difference step [rad, rad/s]
ATOL_FD = 1e-5  # absolute error of central differences on O(100-1000) N·m/rad entries
N_MUSCLES = 12


def _random_model(seed: int):
    rng = np.random.default_rng(seed)
    side = rng.choice([-1.0, 1.0], N_MUSCLES)
    origin = np.column_stack(
        [
            rng.uniform(-0.08, 0.1, N_MUSCLES),
            rng.uniform(-0.1, 0.05, N_MUSCLES),
            side * rng.uniform(0.01, 0.12, N_MUSCLES),
        ]
    )
    insertion = np.column_stack(
        [
            rng.uniform(-0.09, 0.1, N_MUSCLES),
            rng.uniform(0.05, 0.35, N_MUSCLES),
            side * rng.uniform(0.01, 0.12, N_MUSCLES),
        ]
    )
    upright = np.linalg.norm(insertion - origin, axis=1)
    muscles = MuscleSet(
        tuple(f"m{i}" for i in range(N_MUSCLES)),
        ("G",) * N_MUSCLES,
        tuple("r" if s > 0 else "l" for s in side),
        origin,
        insertion,
        rng.uniform(1e-4, 6e-4, N_MUSCLES),
        upright,
        0.85 * upright,
    )
    body = TrunkBody(inertia_T=np.array([[5.5, 0.2, 0.1], [0.2, 0.4, -0.05], [0.1, -0.05, 5.3]]))
    return build_model(ModelSpec(muscles=muscles, body=body))


def _moment(model, a, q, W):
    """Nonlinear body-frame moment of muscles + gravity at posture q, body velocity W."""
    E = kinematics.angular_velocity_map(q[None])[0]
    qd = np.linalg.solve(E, W)
    g = kinematics.muscle_geometry(
        model.muscles.origin_S, model.muscles.insertion_T, q[None], second_derivatives=False
    )
    ms = muscle_state(
        g.length[0],
        g.moment_arm[0] @ qd,
        f_max=model.f_max,
        optimal_length=model.muscles.optimal_length,
        passive_slack_length=model.muscles.passive_slack_length,
        params=model.params,
    )
    tau_m = -np.linalg.solve(E.T, g.moment_arm[0].T @ ms.force(a))
    return tau_m + dynamics.gravity_moment(model.body, q[None])[0]


def _frames(model, q, qd):
    return evaluate_motion(model, Motion(time=[0.0], q=q[None], qd=qd[None], qdd=np.zeros((1, 3))))


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("kind", ["curve", "bergmark"])
def test_full_stiffness_and_damping_match_finite_differences(seed, kind):
    model = _random_model(seed)
    rng = np.random.default_rng(100 + seed)
    q, qd, a = rng.uniform(-0.5, 0.5, 3), rng.uniform(-1.0, 1.0, 3), rng.uniform(0, 1, N_MUSCLES)
    lin = stability.linearize(
        model, _frames(model, q, qd), a[None], stiffness=stability.StiffnessModel(kind=kind, q=4.0)
    )
    W = kinematics.angular_velocity_map(q[None])[0] @ qd
    eye = np.eye(3)
    K_fd = np.column_stack(
        [
            -(_moment(model, a, q + H_FD * e, W) - _moment(model, a, q - H_FD * e, W)) / (2 * H_FD)
            for e in eye
        ]
    )
    V_fd = np.column_stack(
        [
            -(_moment(model, a, q, W + H_FD * e) - _moment(model, a, q, W - H_FD * e)) / (2 * H_FD)
            for e in eye
        ]
    )
    if kind == "curve":
        np.testing.assert_allclose(lin.K[0], K_fd, atol=ATOL_FD)
    np.testing.assert_allclose(lin.V[0], V_fd, atol=ATOL_FD)


@pytest.mark.parametrize("seed", range(3))
def test_state_matrix_matches_finite_difference_of_state_equations_at_rest(seed):
    """At W = 0 the frozen-time A is the exact Jacobian of (q', W') = (B W, J^-1(tau - W x J W))."""
    model = _random_model(seed)
    rng = np.random.default_rng(200 + seed)
    q, a = rng.uniform(-0.5, 0.5, 3), rng.uniform(0, 1, N_MUSCLES)
    J = model.body.inertia_T

    def f(x):
        qq, W = x[:3], x[3:]
        B = np.linalg.inv(kinematics.angular_velocity_map(qq[None])[0])
        return np.concatenate(
            [B @ W, np.linalg.solve(J, _moment(model, a, qq, W) - np.cross(W, J @ W))]
        )

    x0 = np.concatenate([q, np.zeros(3)])
    # Posture columns only: the force-velocity curve has a kink at zero velocity (eccentric
    # slope twice the concentric one), so a central difference in W straddles it; the
    # damping block is checked away from rest in the test above.
    A_fd = np.column_stack(
        [(f(x0 + H_FD * e) - f(x0 - H_FD * e)) / (2 * H_FD) for e in np.eye(6)[:3]]
    )
    lin = stability.linearize(model, _frames(model, q, np.zeros(3)), a[None])
    np.testing.assert_allclose(lin.A[0][:, :3], A_fd, atol=ATOL_FD)
    B = np.linalg.inv(kinematics.angular_velocity_map(q[None])[0])
    np.testing.assert_allclose(lin.A[0][:3, 3:], B, atol=1e-12)


def test_geometric_term_matches_finite_difference_of_moment_at_fixed_force():
    """The geometric term alone is the posture derivative of -B^T R^T F with F held fixed.

    Gravity is made negligible: without the geometric term its frame-rotation term is
    dropped too (tested separately below).
    """
    model = _random_model(7).replace(body={"mass": 1e-9})
    rng = np.random.default_rng(7)
    q, a = rng.uniform(-0.4, 0.4, 3), rng.uniform(0, 1, N_MUSCLES)
    frames = _frames(model, q, np.zeros(3))
    F = frames.muscle.force(a)[0]

    def tau(qq):
        E = kinematics.angular_velocity_map(qq[None])[0]
        g = kinematics.muscle_geometry(
            model.muscles.origin_S, model.muscles.insertion_T, qq[None], second_derivatives=False
        )
        return -np.linalg.solve(E.T, g.moment_arm[0].T @ F)

    K_geo_fd = np.column_stack(
        [-(tau(q + H_FD * e) - tau(q - H_FD * e)) / (2 * H_FD) for e in np.eye(3)]
    )
    full = stability.linearize(
        model, frames, a[None], stiffness=stability.StiffnessModel(velocity=False)
    )
    material = stability.linearize(
        model, frames, a[None], stiffness=stability.StiffnessModel(geometric=False, velocity=False)
    )
    np.testing.assert_allclose(full.K[0] - material.K[0], K_geo_fd, atol=ATOL_FD)


def test_gravity_stiffness_at_upright_is_minus_mgd_in_flexion_and_lateral_bending():
    model = _random_model(0)
    Kg = stability.gravity_stiffness(model, np.zeros((1, 3)))[0]
    mgd = model.body.mass * 9.81 * 0.35
    # Rows: body moment X, Y, Z; columns: q0 (about Z), q1 (about X), q2 (about Y).
    expected = np.zeros((3, 3))
    expected[2, 0] = -mgd
    expected[0, 1] = -mgd
    np.testing.assert_allclose(Kg, expected, atol=1e-9)


def test_zero_activation_at_upright_is_unstable_and_undamped():
    model = _random_model(1)
    frames = _frames(model, np.zeros(3), np.zeros(3))
    lin = stability.linearize(model, frames, np.zeros((1, N_MUSCLES)))
    assert lin.energy_min_eigenvalue[0] < 0
    assert lin.max_real[0] > 0
    assert lin.damping_min_eigenvalue[0] == pytest.approx(0.0, abs=1e-12)


def test_affine_decomposition_is_exact():
    model = _random_model(2)
    rng = np.random.default_rng(2)
    frames = _frames(model, rng.uniform(-0.3, 0.3, 3), rng.uniform(-1, 1, 3))
    terms = stability.affine_terms(model, frames, stability.StiffnessModel(kind="bergmark", q=5.0))
    a1, a2 = rng.uniform(0, 1, (2, 1, N_MUSCLES))
    # Affine: K(a1) + K(a2) = K(a1 + a2) + K(0).
    np.testing.assert_allclose(
        terms.stiffness(a1) + terms.stiffness(a2),
        terms.stiffness(a1 + a2) + terms.stiffness(0 * a1),
        atol=1e-9,
    )


def test_q_form_eigenvalues_equal_body_form():
    """A (in q, W) is similar to the q-form state matrix [[0, I], [-M^-1 K', -M^-1 V']]."""
    model = _random_model(3)
    rng = np.random.default_rng(3)
    frames = _frames(model, rng.uniform(-0.4, 0.4, 3), rng.uniform(-1, 1, 3))
    a = rng.uniform(0, 1, (1, N_MUSCLES))
    lin = stability.linearize(model, frames, a)
    E = kinematics.angular_velocity_map(frames.motion.q)[0]
    M = E.T @ model.body.inertia_T @ E
    Kq, Vq = E.T @ lin.K[0], E.T @ lin.V[0] @ E
    Aq = np.block(
        [[np.zeros((3, 3)), np.eye(3)], [-np.linalg.solve(M, Kq), -np.linalg.solve(M, Vq)]]
    )
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(Aq)), np.sort_complex(lin.eigenvalues[0]), atol=1e-8
    )


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_sign_of_max_real_eigenvalue_matches_definiteness_of_symmetric_stiffness(seed):
    """Kelvin-Tait-Chetaev: M > 0, V > 0, K symmetric: stable iff K > 0."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(3, 3))
    M = X @ X.T + 0.5 * np.eye(3)
    Y = rng.normal(size=(3, 3))
    V = Y @ Y.T + 0.05 * np.eye(3)
    Z = rng.normal(size=(3, 3))
    K = 0.5 * (Z + Z.T)
    lam = np.linalg.eigvalsh(K)
    if np.min(np.abs(lam)) < 1e-3:  # too close to the boundary to decide numerically
        return
    A = stability.state_matrix(K[None], V[None], np.eye(3)[None], M)
    max_real = np.linalg.eigvals(A[0]).real.max()
    assert (max_real < 0) == (lam.min() > 0)


def test_q_form_stiffness_is_symmetric_once_the_net_moment_term_is_removed():
    """E^T K differs from the symmetric -dQ/dq = E^T K - [dE_j^T tau]_j only by the net moment.

    So the eigenvalue and energy criteria coincide at a static equilibrium (net moment 0),
    and in a moving 3-D frame they can differ.
    """
    model = _random_model(4).replace(body={"mass": 1e-9})  # muscles only: conservative
    rng = np.random.default_rng(4)
    a = rng.uniform(0.2, 1, (1, N_MUSCLES))
    q = np.array([-0.5, 0.2, 0.1])
    frames = _frames(model, q, np.zeros(3))
    lin = stability.linearize(model, frames, a, stiffness=stability.StiffnessModel(velocity=False))
    E = kinematics.angular_velocity_map(q[None])[0]
    dE = kinematics.angular_velocity_map_derivatives(q[None])[0]
    tau = np.einsum("nm,nmk->nk", frames.muscle.force(a), frames.moment_arm_T)[0]
    Kq = E.T @ lin.K[0]
    hessian_like = Kq - np.column_stack([dE[j].T @ tau for j in range(3)])
    # Material stiffness k R R^T is symmetric, F d2L/dq2 is symmetric: the rest is the tau term.
    np.testing.assert_allclose(hessian_like, hessian_like.T, atol=1e-6)
    assert np.abs(Kq - Kq.T).max() > 1e-3
    assert not stability.criteria_coincide(lin, sym_tol=1e-9)[0]


def test_linearize_posture_matches_linearize_on_a_motion():
    model = _random_model(5)
    rng = np.random.default_rng(5)
    q, a = rng.uniform(-0.4, 0.4, 3), rng.uniform(0, 1, N_MUSCLES)
    direct = stability.linearize_posture(model, q, a)
    via = stability.linearize(model, _frames(model, q, np.zeros(3)), a[None])
    np.testing.assert_allclose(direct.A, via.A, atol=1e-12)


def test_strong_symmetric_coactivation_stabilises_the_bundled_model_upright():
    """Paper §IV: co-activation stiffens the spine; with Bergmark stiffness (q = 10) full
    symmetric activation beats gravity at upright, zero activation does not."""
    from spinestab.io.muscle_table import load_model

    model = load_model()
    st = stability.StiffnessModel(kind="bergmark", q=10.0)
    on = stability.linearize_posture(model, np.zeros(3), np.ones(model.n_muscles), stiffness=st)
    off = stability.linearize_posture(model, np.zeros(3), np.zeros(model.n_muscles), stiffness=st)
    assert on.energy_min_eigenvalue[0] > 0 and on.max_real[0] < 0
    assert off.max_real[0] > 0


@pytest.mark.parametrize("seed", range(3))
def test_energy_stiffness_is_the_symmetric_hessian_of_the_potential(seed):
    """H = -d(E^T tau)/dq without velocity terms: symmetric, and equal to finite differences
    of the generalised force E^T tau(q) at fixed activation, at rest."""
    model = _random_model(seed)
    rng = np.random.default_rng(300 + seed)
    q, a = rng.uniform(-0.5, 0.5, 3), rng.uniform(0, 1, N_MUSCLES)

    def Q(qq):
        E = kinematics.angular_velocity_map(qq[None])[0]
        return E.T @ _moment(model, a, qq, np.zeros(3))

    H_fd = np.column_stack([-(Q(q + H_FD * e) - Q(q - H_FD * e)) / (2 * H_FD) for e in np.eye(3)])
    lin = stability.linearize(model, _frames(model, q, np.zeros(3)), a[None])
    np.testing.assert_allclose(lin.K_energy[0], H_fd, atol=ATOL_FD)
    np.testing.assert_allclose(lin.K_energy[0], lin.K_energy[0].T, atol=1e-9)


def test_paper_stiffness_is_symmetric_in_q_form():
    """Without the geometric term, E^T K = gravity potential Hessian + sum k R R^T."""
    model = _random_model(8)
    rng = np.random.default_rng(8)
    q, a = rng.uniform(-0.5, 0.5, 3), rng.uniform(0, 1, (1, N_MUSCLES))
    lin = stability.linearize(
        model,
        _frames(model, q, np.zeros(3)),
        a,
        stiffness=stability.StiffnessModel.paper("bergmark", 5.0),
    )
    E = kinematics.angular_velocity_map(q[None])[0]
    Kq = E.T @ lin.K[0]
    np.testing.assert_allclose(Kq, Kq.T, atol=1e-9)
    np.testing.assert_allclose(Kq, lin.K_energy[0], atol=1e-9)
    assert stability.criteria_coincide(lin, sym_tol=1e-12, damping_tol=-np.inf)[0]


def test_a_runs_stability_analysis_uses_its_stiffness_model_for_every_measure(trunk48):
    # The energy criterion of stability.csv once used the default curve stiffness whatever
    # the [analysis] stiffness (only the state matrix used the one asked for).
    from spinestab.study.results import stability_analysis

    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=50)
    so = ss.static_optimization(trunk48, task)
    bergmark = stability.StiffnessModel.paper(kind="bergmark", q=10.0)
    got = stability_analysis(so, bergmark).solution
    want = stability.linearize(trunk48, so.frames, so.activation, stiffness=bergmark)
    for name in (
        "max_real",
        "energy_min_eigenvalue",
        "energy_determinant",
        "damping_min_eigenvalue",
    ):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


def test_linearising_in_chunks_of_frames_changes_nothing(trunk48, monkeypatch):
    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=100)
    so = ss.static_optimization(trunk48, task)
    whole = stability.linearize(trunk48, so.frames, so.activation)
    monkeypatch.setattr(stability, "FRAMES_PER_CHUNK", 17)  # 101 frames: 6 chunks, ragged
    chunked = stability.linearize(trunk48, so.frames, so.activation)
    for f in dataclasses.fields(whole):
        np.testing.assert_array_equal(
            getattr(chunked, f.name), getattr(whole, f.name), err_msg=f.name
        )


def test_a_known_linearisation_is_reused_only_where_the_activations_are_equal(trunk48):
    """Frames with the known activations take its spectra, the others are solved: the result
    equals a fresh linearisation bit for bit, and a wrong reuse would show on every changed
    frame (the known spectra there belong to other activations)."""
    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=100)
    so = ss.static_optimization(trunk48, task)
    stiff = stability.StiffnessModel.paper("bergmark", 10.0)
    terms = stability.affine_terms(trunk48, so.frames, stiff)
    energy = stability.energy_terms(trunk48, so.frames, stiff)
    kw = dict(stiffness=stiff, terms=terms, energy=energy)
    base = stability.linearize(trunk48, so.frames, so.activation, **kw)
    a = so.activation.copy()
    changed = np.arange(0, a.shape[0], 3)
    a[changed] = np.minimum(a[changed] + 0.05, 1.0)
    reused = stability.linearize(trunk48, so.frames, a, **kw, known=(base, so.activation))
    fresh = stability.linearize(trunk48, so.frames, a, **kw)
    for f in dataclasses.fields(fresh):
        np.testing.assert_array_equal(
            getattr(reused, f.name), getattr(fresh, f.name), err_msg=f.name
        )
    assert np.all(fresh.max_real[changed] != base.max_real[changed])
    # The known activations themselves: the known linearisation, which equals a fresh one.
    same = stability.linearize(
        trunk48, so.frames, so.activation.copy(), **kw, known=(base, so.activation)
    )
    assert same is base
    again = stability.linearize(trunk48, so.frames, so.activation, **kw)
    for f in dataclasses.fields(again):
        np.testing.assert_array_equal(getattr(same, f.name), getattr(again, f.name), err_msg=f.name)
    with pytest.raises(ValueError, match="known needs"):
        stability.linearize(trunk48, so.frames, a, stiffness=stiff, known=(base, so.activation))


@pytest.mark.parametrize("geometric", [False, True])
def test_factored_terms_combine_as_their_dense_stacks(trunk48, geometric):
    """The per-muscle terms kept as outer-product factors give the stiffness and damping of
    their dense (n, m, 3, 3) stacks to rounding, and the dense stacks are the outer products
    themselves (moment arm times B^T moment arm, scaled by the muscle's coefficient)."""
    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([40, 10, 5]), duration=0.5, rate_hz=40)
    so = ss.static_optimization(trunk48, task)
    st = stability.StiffnessModel(kind="bergmark", q=10.0, geometric=geometric, velocity=False)
    terms = stability.affine_terms(trunk48, so.frames, st)
    a = np.random.default_rng(3).uniform(0, 1, so.activation.shape)
    for name, got in (("K", terms.stiffness(a)), ("V", terms.damping(a))):
        dense = getattr(terms, name)
        want = np.einsum("nm,nmab->nab", a, dense) + (terms.K0 if name == "K" else 0.0)
        scale = np.abs(want).max()
        assert np.abs(got - want).max() <= 1e-14 * scale, name
    R = so.frames.geometry.moment_arm  # the rows dL/dq that affine_terms uses
    BtR = np.einsum("nba,nmb->nma", terms.B, R)
    assert isinstance(terms.per_muscle_V, stability.OuterTerms)
    c = terms.per_muscle_V.coefficient
    np.testing.assert_allclose(
        terms.V, c[..., None, None] * BtR[..., :, None] * BtR[..., None, :], rtol=1e-13, atol=0
    )
    assert isinstance(terms.per_muscle_K, stability.OuterTerms) != geometric


def test_eigenvectors_are_the_modes_of_the_listed_eigenvalues(trunk48):
    """Eigenvalues come from the eigenvalue-only routine, the modes on first use: each column
    must satisfy A v = lambda v for the eigenvalue in the same position, and the eigenvalues
    equal those computed with the vectors."""
    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=100)
    so = ss.static_optimization(trunk48, task)
    lin = stability.linearize(trunk48, so.frames, so.activation)
    vec = lin.eigenvectors
    residual = np.einsum("nij,njk->nik", lin.A, vec) - vec * lin.eigenvalues[:, None, :]
    scale = np.abs(lin.A).max(axis=(1, 2))[:, None, None]
    assert np.abs(residual).max() <= 1e-12 * scale.max()
    assert np.allclose(np.linalg.norm(vec, axis=1), 1.0)
    w = np.linalg.eig(lin.A)[0]
    w = np.take_along_axis(w, np.argsort(-w.real, axis=1), axis=1)
    np.testing.assert_allclose(
        np.sort_complex(lin.eigenvalues), np.sort_complex(w), rtol=1e-12, atol=1e-12
    )
    assert np.all(np.diff(lin.eigenvalues.real, axis=1) <= 0)


@pytest.mark.parametrize("kind", ["bergmark", "curve"])
def test_q_form_built_with_the_terms_equals_the_general_one(trunk48, kind):
    """Without geometric and velocity terms affine_terms builds the q-form as outer products
    of the moment arms; it must equal E^T K and E^T V E to rounding."""
    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([40, 10, 5]), duration=1.0, rate_hz=50)
    so = ss.static_optimization(trunk48, task)
    st = stability.StiffnessModel(kind=kind, q=10.0, geometric=False, velocity=False)
    terms = stability.affine_terms(trunk48, so.frames, st)
    assert terms.known_q_form is not None
    general = dataclasses.replace(terms, known_q_form=None).q_form()
    fast = terms.q_form()
    for name in ("K0", "K", "V"):
        ref = getattr(general, name)
        np.testing.assert_allclose(getattr(fast, name), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
