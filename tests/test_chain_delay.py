"""The lumbar chain's delayed reflex loop: single-joint limit, characteristic equation,
finite differences of the nonlinear reflex and an analytic critical gain."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from spinestab.analysis.chain_loop import (
    chain_delayed_loop,
    chain_reflex_gains,
    level_of_mode,
)
from spinestab.analysis.loop import delayed_loop, posture_frames
from spinestab.analysis.maps import crossings
from spinestab.analysis.spectrum import rightmost_roots
from spinestab.errors import InputError
from spinestab.forward.reflex import reflex_gains, spindle_rate
from spinestab.io.christophy import load_christophy_chain
from spinestab.io.muscle_table import load_model
from spinestab.mechanics.chain import chain_from_single_joint, mode_matrix
from spinestab.mechanics.chain_kinematics import chain_geometry
from spinestab.mechanics.chain_problem import chain_problems
from spinestab.mechanics.chain_stability import chain_linearization
from spinestab.mechanics.stability import StiffnessModel
from spinestab.optimize.chain_static import chain_static_optimization

GROUP_REFLEX = {"gain": 300.0, "groups": {"RA": {"gain": 800.0, "delay": 0.03}}}


@pytest.fixture(scope="module")
def chain():
    return load_christophy_chain().model


@pytest.fixture(scope="module", params=[False, True], ids=["paper-law", "continuous"])
def flexed(chain, request):
    """A flexed, bent rhythm posture, its min sum a^2 activation (a few fascicles forced to
    saturation) and a reflex with two delays."""
    q = mode_matrix(chain, "rhythm") @ np.radians([-25.0, 8.0, 0.0])
    a = chain_static_optimization(chain, q[None]).activation.copy()
    a[0, :3] = 1.0
    groups = sorted(set(chain.groups))
    reflex = chain_reflex_gains(
        chain,
        gain=200.0,
        groups={groups[0]: {"gain": 500.0, "delay": 0.035}},
        continuous=request.param,
    )
    return q, a, reflex


def _state_transform(B):
    """``T = diag(I, E)``, ``E = B^-1``: the single-joint state (q, W) = T (q, qdot)."""
    T = np.eye(6)
    T[3:, 3:] = np.linalg.inv(B)
    return T


def test_single_joint_limit_gives_the_single_joint_delay_system(chain):
    """``chain_from_single_joint`` in mode l5s1: the chain's delay system is the single-joint
    loop's in the coordinates (q, qdot) (W = E qdot), matrices and roots."""
    model = load_model()
    limit = chain_from_single_joint(model, chain)
    q3 = np.radians([-20.0, 3.0, 2.0])
    q = np.zeros(15)
    q[:3] = q3
    a = chain_static_optimization(limit, q[None], mode="l5s1").activation
    stiffness = StiffnessModel(kind="bergmark", q=5.0, geometric=True, velocity=False)
    single = delayed_loop(
        model,
        posture_frames(model, q3),
        a,
        reflex_gains(model, **GROUP_REFLEX),
        stiffness=stiffness,
    )
    loop = chain_delayed_loop(
        limit, q, a, chain_reflex_gains(limit, **GROUP_REFLEX), bergmark_q=5.0, mode="l5s1"
    )
    s, c = single.system(0), loop.system(0)
    T = _state_transform(s.A0[:3, 3:])
    Ti = np.linalg.inv(T)
    np.testing.assert_array_equal(c.delays, s.delays)
    assert c.delays.size == 2
    np.testing.assert_allclose(c.A0, Ti @ s.A0 @ T, rtol=0, atol=1e-8)
    for k in range(2):
        np.testing.assert_allclose(c.A[k], Ti @ s.A[k] @ T, rtol=0, atol=1e-8)
    rs, rc = rightmost_roots(s, count=6), rightmost_roots(c, count=6)
    assert np.all(rc.converged)
    np.testing.assert_allclose(rc.roots, rs.roots, rtol=0, atol=1e-8)
    # The undelayed closed loops agree too, and the mode lives at L5-S1 alone.
    w_s = np.sort_complex(np.linalg.eigvals(single.undelayed(0)))
    w_c = np.sort_complex(np.linalg.eigvals(loop.undelayed(0)))
    np.testing.assert_allclose(w_c, w_s, rtol=0, atol=1e-8)
    np.testing.assert_allclose(loop.level_shares(0, rc.rightmost, c), [1, 0, 0, 0, 0], atol=1e-12)


def test_feedback_is_the_central_difference_of_the_nonlinear_reflex(chain, flexed):
    """The delayed generalised force of eq. 3 (static branch at rest), ``clip``, the active
    force and the virtual work ``-F dL``, differentiated centrally in the delayed posture:
    rho = 0.5 (the mean of the two one-sided slopes of the rectified stretch)."""
    q, a, reflex = flexed
    loop = chain_delayed_loop(chain, q, a, reflex, bergmark_q=10.0, rectification=0.5)
    p = chain_problems(chain, q[None])
    L0, grad = p.geometry.length[0], p.geometry.moment_arm[0]
    u = p.muscle.active_per_activation[0]

    def generalised_force(q_delayed):
        L = chain_geometry(chain, q_delayed).length[0]
        r = spindle_rate(L, 0.0, L0, reflex.gain, continuous=reflex.continuous)
        da = np.clip(a[0] + reflex.activation_per_rate * r, 0.0, 1.0) - np.clip(a[0], 0.0, 1.0)
        return -grad.T @ (da * u)

    h = 1e-7
    fd = np.column_stack(
        [
            (generalised_force(q + h * e) - generalised_force(q - h * e)) / (2 * h)
            for e in np.eye(15)
        ]
    )
    G = loop.feedback_stiffness(0)
    np.testing.assert_allclose(-G, fd, rtol=1e-5, atol=1e-6 * np.abs(G).max())
    assert np.all(loop.weight[0, :3] == 0.0)  # saturated fascicles add nothing


@pytest.mark.parametrize("mode", ["independent", "rhythm"])
def test_roots_zero_the_second_order_characteristic_equation(chain, flexed, mode):
    """det(lambda^2 M + lambda D + K + sum_k exp(-lambda tau_k) G_k) = 0 at every resolved
    root, with M, D, K from the chain's linearisation and G_k assembled here."""
    q, a, reflex = flexed
    loop = chain_delayed_loop(chain, q, a, reflex, bergmark_q=10.0, mode=mode)
    C = mode_matrix(chain, mode)
    p = chain_problems(chain, q[None])
    lin = chain_linearization(
        chain,
        q[None],
        p.muscle.force(a),
        p.muscle.dforce_dvelocity(a),
        bergmark_q=10.0,
        C=C,
    )
    grad = p.geometry.moment_arm[0] @ C
    w = 0.5 * 0.1 * reflex.activation_per_rate * p.muscle.active_per_activation[0] * reflex.gain
    w[a[0] >= 1.0] = 0.0
    taus = np.unique(reflex.delay)
    G = [(grad * (w * (reflex.delay == t))[:, None]).T @ grad for t in taus]
    M, D, K = lin.M[0], lin.D[0], lin.K[0]
    roots = rightmost_roots(loop.system(0), count=6)
    assert roots.converged.sum() >= 4
    scale = np.linalg.norm(M, 2) + np.linalg.norm(D, 2) + np.linalg.norm(K, 2)
    for lam in roots.roots[roots.converged]:
        Q = lam**2 * M + lam * D + K + sum(np.exp(-lam * t) * g for t, g in zip(taus, G))
        smin = np.linalg.svd(Q, compute_uv=False)[-1]
        assert smin / (scale * max(1.0, abs(lam)) ** 2) < 1e-10
    # Zero delay: the eigenvalues of the undelayed state matrix, assembled here.
    d = C.shape[1]
    A = np.zeros((2 * d, 2 * d))
    A[:d, d:] = np.eye(d)
    A[d:, :d] = -np.linalg.solve(M, K + sum(G))
    A[d:, d:] = -np.linalg.solve(M, D)
    w0 = np.linalg.eigvals(A)
    w0 = w0[np.argsort(-w0.real)]
    r0 = rightmost_roots(loop.system(0, delay=0.0), count=4)
    np.testing.assert_allclose(r0.roots.real, w0[:4].real, rtol=1e-9, atol=1e-9)
    # A tiny delay moves the rightmost root continuously away from the undelayed one.
    small = rightmost_roots(loop.system(0, delay=1e-4), count=1)
    near = abs(small.abscissa - w0[0].real) + abs(abs(small.rightmost.imag) - abs(w0[0].imag))
    assert near < 0.05 * max(1.0, abs(w0[0]))
    shares = loop.level_shares(0, roots.rightmost, loop.system(0))
    assert shares.shape == (5,) and shares.sum() == pytest.approx(1.0)
    assert level_of_mode(shares) in ("L5-S1", "L4-L5", "L3-L4", "L2-L3", "L1-L2")


def _analytic_upper_gain(m, c, k, gamma, tau):
    """Upper critical gain of ``m s^2 + c s + k + g gamma exp(-s tau) = 0`` (k > 0, c > 0):
    at s = i w, ``g gamma cos(w tau) = m w^2 - k`` and ``g gamma sin(w tau) = c w``; the first
    crossing is the smallest w > 0 with ``w tau = atan2(c w, m w^2 - k)``."""
    phase = lambda w: w * tau - np.arctan2(c * w, m * w**2 - k)  # noqa: E731
    w = brentq(phase, 1e-9, 10.0 * np.pi / tau)
    return np.hypot(m * w**2 - k, c * w) / gamma, w


def test_one_level_one_dof_matches_the_analytic_critical_gain(chain):
    """L5-S1 flexion alone (a one-column mode matrix): the scalar equation
    ``m s^2 + c s + k + g gamma exp(-s tau)``; the mass is the inertia of everything above
    L5-S1 about its axis, and the destabilising crossing equals the analytic one."""
    C = np.zeros((15, 1))
    C[0, 0] = 1.0
    a = np.full((1, chain.n_muscles), 0.05)
    loop = chain_delayed_loop(
        chain, np.zeros(15), a, chain_reflex_gains(chain, gain=1.0), bergmark_q=10.0, mode=C
    )
    m, c, k = loop.M[0, 0, 0], loop.D[0, 0, 0], loop.K[0, 0, 0]
    gamma = loop.feedback_stiffness(0)[0, 0]
    assert k > 0.0 and c > 0.0 and gamma > 0.0
    # The mass by hand: sum over bodies of I_zz about the centre of mass + m (x^2 + y^2)
    # relative to the L5-S1 centre (parallel-axis theorem).
    r = chain.com_S - chain.joint_centre_S[0]
    m_hand = np.sum(chain.inertia_S[:, 2, 2] + chain.mass * (r[:, 0] ** 2 + r[:, 1] ** 2))
    assert m == pytest.approx(m_hand, rel=1e-12)
    for tau in (0.02, 0.05):
        expected, w = _analytic_upper_gain(m, c, k, gamma, tau)
        found = crossings(loop, 0, tau, gains=np.geomspace(1.0, 1e6, 60))
        assert len(found) >= 1 and not found[0].stabilising
        assert found[0].gain == pytest.approx(expected, rel=1e-5)
        assert found[0].frequency == pytest.approx(w, rel=1e-5)


def test_bad_input_raises(chain, flexed):
    q, a, reflex = flexed
    with pytest.raises(InputError, match="reflex gains are for"):
        chain_delayed_loop(chain, q, a, reflex_gains(load_model(), gain=1.0), bergmark_q=10.0)
    with pytest.raises(InputError, match="rectification"):
        chain_delayed_loop(chain, q, a, reflex, bergmark_q=10.0, rectification=1.5)
    with pytest.raises(InputError, match="kinematic mode"):
        chain_delayed_loop(chain, q, a, reflex, bergmark_q=10.0, mode="lumbar")
    with pytest.raises(InputError, match="mode matrix"):
        chain_delayed_loop(chain, q, a, reflex, bergmark_q=10.0, mode=np.zeros((15, 2)))
    loop = chain_delayed_loop(chain, q, a, reflex, bergmark_q=10.0, mode="rhythm")
    with pytest.raises(InputError, match="delays"):
        loop.system(0, delay=-0.01)
    with pytest.raises(KeyError, match="no fascicle group"):
        chain_reflex_gains(chain, groups={"nope": {"gain": 1.0}})


def test_lower_critical_gain_is_where_the_reflex_supplies_the_missing_stiffness(chain):
    """Upright, min sum a^2, independent levels: the open loop is unstable and the first
    stabilising gain (delay-independent, a real root through 0) is where the last drift
    mode (analysis.drift) is stabilised: a g > 0 with ``K + g G_S`` singular, ``G_S`` the
    reflex stiffness of the fascicles that mode stretches at the full slope, solved here
    as a generalised eigenvalue problem."""
    from spinestab.analysis.chain_maps import upright_loop
    from spinestab.analysis.maps import rightmost_mode

    up = upright_loop(chain, chain_reflex_gains(chain, gain=1.0), mode="independent")
    loop = up.loop
    assert up.floor == 0.0
    assert rightmost_roots(loop.system(0, gain_scale=0.0)).abscissa > 0.0
    found = [c for c in crossings(loop, 0, 0.0) if c.stabilising]
    assert found and found[0].frequency == 0.0
    g_star = found[0].gain
    root, drift = rightmost_mode(loop, 0, 0.999 * g_star, 0.0)
    assert drift is not None and 0.0 < root.real < 0.1
    b = loop.gradient[0]
    S = b @ drift.mode[: loop.dimension] > 0
    G_S = (b[S] * (loop.gain * loop.full_weight[0])[S][:, None]).T @ b[S]
    w = np.linalg.eigvals(np.linalg.solve(G_S, -loop.K[0]))
    real = w.real[(np.abs(w.imag) < 1e-9) & (w.real > 0)]
    assert np.min(np.abs(real - g_star)) < 1e-5 * g_star


def test_stability_map_with_the_floor_agrees_with_its_critical_gains(chain):
    """Rhythm, upright with the least stabilising floor: the open loop is stable (the floor
    makes the potential Hessian positive semidefinite), every map cell is stable exactly
    inside the critical interval, and at the upper critical gain the rightmost root sits on
    the imaginary axis with ``Delta(i w)`` singular."""
    from spinestab.analysis.chain_maps import chain_stability_map, upright_loop

    up = upright_loop(chain, chain_reflex_gains(chain, gain=1.0), mode="rhythm", floor=True)
    assert 0.0 < up.floor < 0.05
    gains, delays = [0.0, 100.0, 200.0, 400.0], [0.01, 0.02, 0.04]
    sm = chain_stability_map(up.loop, 0, gains, delays)
    assert sm.abscissa.shape == (4, 3) and sm.seconds_per_cell > 0.0
    np.testing.assert_allclose(sm.shares.sum(axis=2), 1.0)
    crit = sm.critical
    assert np.all(crit.lower == 0.0) and np.all(np.isfinite(crit.upper))
    assert np.all(np.diff(crit.upper) < 0.0)  # the stable interval shrinks with the delay
    inside = np.asarray(gains)[:, None] < crit.upper[None, :]
    assert np.array_equal(sm.abscissa < 0.0, inside)
    for t, g, f in zip(delays, crit.upper, crit.upper_frequency):
        system = up.loop.system(0, gain_scale=g, delay=t)
        assert abs(rightmost_roots(system).abscissa) < 1e-5
        assert system.residuals([1j * f])[0] < 1e-6
    np.testing.assert_allclose(sm.upper_shares.sum(axis=1), 1.0)
