"""The paper's eigenvalue criterion inside the chain's stability-constrained optimisation:
the affine state-matrix terms against the loop's own linearisation, the abscissa's gradient
against central differences, and the optimisation along the paper's Case 1 (statuses, the
criterion checked by the loop, the equations, local optimality, and at rest the certified
energy optimum as a lower bound)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from spinestab.analysis.chain_eigenvalue import (
    chain_eigenvalue_optimization,
    chain_state_matrix_terms,
)
from spinestab.analysis.chain_loop import chain_reflex_gains
from spinestab.analysis.chain_motion import chain_motion_loop, open_loop_abscissa
from spinestab.conventions import from_clinical_deg
from spinestab.errors import InputError
from spinestab.io.christophy import load_christophy_chain
from spinestab.mechanics.chain import mode_matrix
from spinestab.mechanics.chain_problem import chain_problems
from spinestab.mechanics.motion import point_to_point
from spinestab.optimize.slsqp import _EigenConstraint
from spinestab.status import Status


@pytest.fixture(scope="module")
def chain():
    return load_christophy_chain().model


def case1(chain, rate_hz: float):
    """The paper's Case 1 (0 -> 60 deg flexion in 1 s) spread over the levels by the
    rhythm: (q, qd, qdd) at ``rate_hz``."""
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=rate_hz
    )
    C = mode_matrix(chain, "rhythm")
    return tuple(x @ C.T for x in (motion.q, motion.qd, motion.qdd))


@pytest.mark.parametrize("mode", ["independent", "rhythm"])
def test_state_matrix_terms_are_the_loops_state_matrix_at_any_activation(chain, mode):
    q, qd, qdd = case1(chain, 1000.0)
    frames = np.array([0, 300, 380, 700])  # at rest, accelerating, fastest, decelerating
    ext = np.array([5.0, -3.0, 8.0])
    terms = chain_state_matrix_terms(
        chain, q, qd, qdd, bergmark_q=10.0, mode=mode, external_moment_S=ext, frames=frames
    )
    known = chain_problems(chain, q, qd, qdd, mode=mode)
    again = chain_state_matrix_terms(
        chain,
        q,
        qd,
        qdd,
        bergmark_q=10.0,
        mode=mode,
        external_moment_S=ext,
        frames=frames,
        problems=known,
    )
    np.testing.assert_array_equal(terms.frames, frames)
    rng = np.random.default_rng(7)
    for _ in range(2):
        a = np.zeros((q.shape[0], chain.n_muscles))
        a[frames] = rng.uniform(0.0, 0.4, (frames.size, chain.n_muscles))
        loop = chain_motion_loop(
            chain,
            q,
            qd,
            qdd,
            a,
            chain_reflex_gains(chain, gain=0.0),
            bergmark_q=10.0,
            mode=mode,
            external_moment_S=ext,
            frames=frames,
        )
        scale = np.abs(loop.A0).max()
        for got in (terms.state_matrix(a[frames]), again.state_matrix(a[frames])):
            np.testing.assert_allclose(got, loop.A0, rtol=0.0, atol=1e-13 * scale)


@pytest.mark.parametrize("mode", ["independent", "rhythm"])
def test_abscissa_gradient_is_the_central_difference_of_the_loops_abscissa(chain, mode):
    q, qd, qdd = case1(chain, 1000.0)
    frame = np.array([380])
    terms = chain_state_matrix_terms(chain, q, qd, qdd, bergmark_q=10.0, mode=mode, frames=frame)
    rng = np.random.default_rng(3)
    a = rng.uniform(0.05, 0.3, chain.n_muscles)
    w = np.sort(np.linalg.eigvals(terms.state_matrix(a[None])[0]).real)[::-1]
    distinct = w[0] - w[2] if abs(w[0] - w[1]) < 1e-12 * max(1.0, abs(w[0])) else w[0] - w[1]
    assert distinct > 1e-3  # a simple rightmost eigenvalue (or one complex pair)
    value, grad = _EigenConstraint(terms.A0[0], terms.A[0], "spectral_abscissa")(a)
    direction = rng.normal(size=a.size)
    direction /= np.linalg.norm(direction)
    h = 1e-6

    def loop_abscissa(x):
        return open_loop_abscissa(
            chain, q[frame], qd[frame], qdd[frame], x[None], bergmark_q=10.0, mode=mode
        )[0]

    assert value == pytest.approx(loop_abscissa(a), rel=1e-10, abs=1e-12)
    central = (loop_abscissa(a + h * direction) - loop_abscissa(a - h * direction)) / (2 * h)
    assert grad @ direction == pytest.approx(central, rel=1e-5, abs=1e-7)


@pytest.fixture(scope="module")
def rhythm_result(chain):
    """Case 1's first 0.7 s at 50 Hz along the rhythm: plain, energy-LMI and SLSQP frames."""
    q, qd, qdd = (x[:36] for x in case1(chain, 50.0))
    result = chain_eigenvalue_optimization(
        chain, q, qd, qdd, bergmark_q=10.0, mode="rhythm", consecutive=True
    )
    return (q, qd, qdd), result


def test_every_frame_meets_the_criterion_checked_by_the_loop(chain, rhythm_result):
    (q, qd, qdd), r = rhythm_result
    counts = Status.counts(r.status)
    assert counts["OPTIMAL"] > 0 and counts["FEASIBLE"] > 0 and counts["LOCAL"] > 0
    assert r.meets_criterion.all(), r.report(np.flatnonzero(~r.meets_criterion))
    check = open_loop_abscissa(chain, q, qd, qdd, r.activation, bergmark_q=10.0, mode="rhythm")
    np.testing.assert_allclose(r.abscissa, check, rtol=1e-10, atol=1e-12)
    assert np.all(r.abscissa < 0.0)
    assert np.all(r.abscissa <= -r.threshold + 1e-6)
    assert r.threshold == 1e-3  # decay 0: the strictness
    A, b = r.certified.problems.A_eq, r.certified.problems.b_eq
    scale = np.abs(A).max(axis=(1, 2)) + np.abs(b).max(axis=1)
    assert np.all(np.abs(r.equality_residual) <= 1e-6 * scale[:, None])
    np.testing.assert_allclose(np.einsum("nkm,nm->nk", A, r.activation) - b, r.equality_residual)
    assert r.activation.min() >= 0.0 and r.activation.max() <= 1.0
    np.testing.assert_allclose(r.objective, np.sum(r.activation**2, axis=1))
    # The plain recruitment where it meets the criterion; the certified point where that does.
    optimal = r.status == Status.OPTIMAL
    assert set(r.source[optimal]) == {"plain"}
    np.testing.assert_array_equal(
        r.activation[optimal], np.clip(r.certified.plain.a, 0, 1)[optimal]
    )
    assert np.all(r.plain_abscissa[optimal] <= -r.threshold)
    feasible = r.status == Status.FEASIBLE
    assert set(r.source[feasible]) == {"lmi"}
    np.testing.assert_array_equal(r.activation[feasible], r.certified.activation[feasible])
    assert np.all(r.plain_abscissa[feasible] > -r.threshold)
    local = r.status == Status.LOCAL
    assert set(r.source[local]) == {"slsqp"}
    np.testing.assert_array_equal(np.flatnonzero(~optimal & ~feasible), r.slsqp_frames)
    assert np.all(r.lmi_abscissa[local] > -r.threshold)
    assert len(r.report()) == q.shape[0]


def test_slsqp_frames_are_stationary_where_one_eigenvalue_is_at_the_threshold(chain, rhythm_result):
    """The first-order conditions, 2 a = A^T lambda - sum_j mu_j grad Re(lambda_j) on the
    free fascicles with mu_j >= 0, over the eigenvalues within 0.01 1/s of the abscissa:
    met where one eigenvalue (or one complex pair) is there. Where two are at the threshold
    (a kink of the abscissa) SLSQP, a method for smooth constraints, may stop short."""
    (q, qd, qdd), r = rhythm_result
    frames = r.slsqp_frames[r.status[r.slsqp_frames] == Status.LOCAL]
    terms = chain_state_matrix_terms(
        chain, q, qd, qdd, bergmark_q=10.0, mode="rhythm", frames=frames
    )
    smooth = kinks = 0
    for k, f in enumerate(frames):
        a = r.activation[f]
        state = terms.A0[k] + np.tensordot(a, terms.A[k], axes=1)
        w, vl, vr = scipy.linalg.eig(state, left=True)
        near = np.flatnonzero((w.real >= w.real.max() - 1e-2) & (w.imag >= 0.0))
        assert w.real.max() == pytest.approx(-r.threshold, abs=1e-6)  # the constraint is active
        grads = np.array(
            [
                (np.einsum("i,mij,j->m", vl[:, j].conj(), terms.A[k], vr[:, j])
                 / (vl[:, j].conj() @ vr[:, j])).real
                for j in near
            ]
        ).T  # fmt: skip
        free = (a > 1e-6) & (a < 1.0 - 1e-6)
        basis = np.linalg.qr(r.certified.problems.A_eq[f].T[free])[0]
        off = np.eye(basis.shape[0]) - basis @ basis.T  # lambda eliminated
        mu, residual = scipy.optimize.nnls(off @ -grads[free], off @ (2.0 * a[free]))
        relative = residual / np.linalg.norm(2.0 * a[free])
        if near.size == 1:
            smooth += 1
            assert relative < 1e-4, (f, relative)
            assert mu[0] > 0.0
        else:  # near a kink (measured: residuals 1e-3 to 0.13 on 4 frames of 25)
            kinks += 1
            assert relative < 0.2, (f, relative)
    assert smooth >= 15 and kinks <= 5


def test_independent_levels_at_rest_cost_at_least_the_certified_energy_optimum(chain):
    """At rest with positive definite damping the eigenvalue criterion implies the
    Hessian's (Kelvin-Tait-Chetaev): the certified optimum of the energy LMI at margin 0
    (a global optimum) bounds SLSQP's cost from below."""
    q, qd, qdd = (x[:4] for x in case1(chain, 20.0))
    r = chain_eigenvalue_optimization(chain, q, qd, qdd, bergmark_q=10.0, consecutive=True)
    assert r.meets_criterion.all(), r.report()
    assert np.all(r.abscissa <= -r.threshold + 1e-6)
    assert r.status[0] == Status.LOCAL and not np.any(qd[0])
    assert r.certified.status[0] == Status.OPTIMAL
    assert r.objective[0] >= r.certified.objective[0] * (1.0 - 1e-7)
    assert r.objective[0] <= r.certified.objective[0] * 1.05  # just past the marginal point
    check = open_loop_abscissa(chain, q, qd, qdd, r.activation, bergmark_q=10.0)
    np.testing.assert_allclose(r.abscissa, check, rtol=1e-10, atol=1e-12)


def test_refinement_in_forked_processes_gives_the_same_bits(chain, rhythm_result):
    """The blocks of frames SLSQP refines, side by side in two forked processes: every
    field as refined in turn, bit for bit (each block's result depends on it alone)."""
    (q, qd, qdd), r = rhythm_result
    two = chain_eigenvalue_optimization(
        chain, q, qd, qdd, bergmark_q=10.0, mode="rhythm", consecutive=True, processes=2
    )
    assert r.slsqp_frames.size > 16  # more than one block of frames
    for name in ("activation", "status", "source", "abscissa", "slsqp_frames"):
        np.testing.assert_array_equal(getattr(two, name), getattr(r, name))
    np.testing.assert_array_equal(two.slsqp_iterations, r.slsqp_iterations)
    assert two.slsqp_messages == r.slsqp_messages


def test_a_required_decay_raises_the_cost(chain, rhythm_result):
    (q, qd, qdd), r = rhythm_result
    frames = np.array([12, 33])  # energy-LMI point and plain recruitment with decay 0
    faster = chain_eigenvalue_optimization(
        chain, q[frames], qd[frames], qdd[frames], bergmark_q=10.0, mode="rhythm", decay=0.2
    )
    assert faster.threshold == 0.2
    assert faster.meets_criterion.all(), faster.report()
    assert np.all(faster.abscissa <= -0.2 + 1e-6)
    assert np.all(faster.objective > r.objective[frames])


def test_frames_slsqp_cannot_finish_are_reported_with_the_lmi_point(chain):
    """With one SLSQP iteration nothing converges: both starts (the LMI point, then a
    neighbour's point or the plain recruitment) are tried, and the frames say so."""
    q, qd, qdd = (x[:4] for x in case1(chain, 50.0))
    r = chain_eigenvalue_optimization(
        chain, q, qd, qdd, bergmark_q=10.0, mode="rhythm", consecutive=True, max_iter=1
    )
    np.testing.assert_array_equal(r.slsqp_frames, np.arange(4))
    assert np.all(r.status == Status.NOT_CONVERGED) and not r.meets_criterion.any()
    np.testing.assert_array_equal(r.activation, r.certified.activation)
    np.testing.assert_array_equal(r.abscissa, r.lmi_abscissa)
    assert set(r.source) == {"lmi"}
    assert np.all(r.slsqp_iterations == 2)  # one per start
    assert all("Iteration limit" in m for m in r.slsqp_messages)
    assert all("NOT_CONVERGED (lmi)" in line for line in r.report())


def test_bad_input_raises(chain):
    q = np.zeros((1, 15))
    for kwargs, match in (
        ({"decay": -1.0}, "decay"),
        ({"strictness": 0.0}, "strictness"),
        ({"strictness": float("nan")}, "strictness"),
        ({"lmi_margin": float("inf")}, "lmi_margin"),
    ):
        with pytest.raises(InputError, match=match):
            chain_eigenvalue_optimization(chain, q, bergmark_q=10.0, **kwargs)
