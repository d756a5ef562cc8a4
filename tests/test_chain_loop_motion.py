"""The lumbar chain's delayed loop along a motion: the rest limit, central differences of
the equations of motion and of the reflex law, the inertial differences' truncation error,
the linear response against two forward runs (second order in the pulse), the frozen-time
roots, and bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spinestab.analysis.chain_loop import chain_delayed_loop, chain_reflex_gains
from spinestab.analysis.chain_maps import chain_stability_map
from spinestab.analysis.chain_motion import (
    _kinematic_vectors,
    chain_linear_response,
    chain_motion_loop,
    inertial_derivatives,
    newton_euler_force,
    open_loop_abscissa,
)
from spinestab.analysis.spectrum import rightmost_roots
from spinestab.conventions import from_clinical_deg
from spinestab.errors import InputError
from spinestab.forward.chain_simulate import chain_acceleration, simulate_chain
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.reflex import spindle_rate
from spinestab.io.christophy import load_christophy_chain
from spinestab.mechanics.chain import mode_matrix
from spinestab.mechanics.chain_dynamics import generalised_moment, level_dynamics
from spinestab.mechanics.chain_kinematics import chain_geometry
from spinestab.mechanics.chain_problem import chain_problems
from spinestab.mechanics.chain_stability import chain_linearization, chain_stiffness, mode_hessian
from spinestab.mechanics.motion import point_to_point
from spinestab.mechanics.muscle import muscle_state
from spinestab.optimize.chain_static import chain_static_optimization


@pytest.fixture(scope="module")
def chain():
    return load_christophy_chain().model


def case1(chain, n: int):
    """The first n frames of the paper's Case 1 (0 -> 60 deg flexion in 1 s, 1 kHz) spread
    over the levels by the rhythm: (time, q, qd, qdd)."""
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=1000.0
    )
    C = mode_matrix(chain, "rhythm")
    return (motion.time[:n], *(x[:n] @ C.T for x in (motion.q, motion.qd, motion.qdd)))


@pytest.fixture(scope="module")
def rhythm_run(chain):
    """Case 1's first 0.25 s in the rhythm, its feed-forward, and the open-loop forward run
    (the reference motion: a solution of the chain's equations)."""
    time, q, qd, qdd = case1(chain, 251)
    ff = chain_static_optimization(chain, q, qd, qdd, mode="rhythm")
    assert ff.feasible
    base = simulate_chain(chain, ff, time, q, qd, reflex=chain_reflex_gains(chain, gain=0.0))
    return time, ff, base


def _moving_state(chain, mode, seed):
    """A flexed, bent posture of ``mode`` with random rates, a random activation and an
    external moment, and the acceleration the chain's equations give there."""
    rng = np.random.default_rng(seed)
    C = mode_matrix(chain, mode)
    r = np.linalg.pinv(C) @ (mode_matrix(chain, "rhythm") @ np.radians([-30.0, 5.0, 3.0]))
    rd = rng.normal(0.0, 0.8, C.shape[1])
    a = rng.uniform(0.0, 0.2, chain.n_muscles)
    ext = np.array([5.0, -3.0, 8.0])
    return C, r, rd, a, ext, _acceleration(chain, mode, C, r, rd, a, ext)


def _acceleration(chain, mode, C, r, rd, a, ext):
    """``r''`` of the chain's equations of motion (the numpy reference of the forward
    simulation) with the Hill tensions at the frozen activation ``a``."""
    q, qd = C @ r, C @ rd
    geom = chain_geometry(chain, q[None])
    state = muscle_state(
        geom.length[0],
        geom.moment_arm[0] @ qd,
        f_max=chain.f_max,
        optimal_length=chain.optimal_length,
        passive_slack_length=chain.passive_slack_length,
        params=chain.params,
        derivatives=False,
    )
    force = a * state.active_per_activation + state.passive
    qdd = chain_acceleration(chain, q, qd, force, mode=mode, external_moment_S=ext)
    return np.linalg.pinv(C) @ qdd


# --- the rest limit and the linearisation ------------------------------------------------


@pytest.mark.parametrize("mode", ["rhythm", "independent"])
def test_at_rest_the_motion_loop_is_the_static_loop(chain, mode):
    q = (mode_matrix(chain, "rhythm") @ np.radians([-25.0, 8.0, 0.0]))[None]
    a = chain_static_optimization(chain, q, mode=mode).activation
    reflex = chain_reflex_gains(chain, gain=300.0, groups={chain.groups[0]: {"delay": 0.035}})
    rest = chain_delayed_loop(chain, q, a, reflex, bergmark_q=10.0, mode=mode)
    zero = np.zeros_like(q)
    moving = chain_motion_loop(chain, q, zero, zero, a, reflex, bergmark_q=10.0, mode=mode)
    for name in ("A0", "M", "D", "K", "gradient", "weight", "saturated", "delay"):
        x, y = getattr(rest, name), getattr(moving, name)
        np.testing.assert_allclose(y, x, rtol=0.0, atol=1e-12 * max(np.abs(x).max(), 1.0))
    s0, s1 = rest.system(0), moving.system(0)
    np.testing.assert_array_equal(s0.delays, s1.delays)
    np.testing.assert_allclose(s1.A, s0.A, rtol=0.0, atol=1e-12 * np.abs(s0.A).max())


def test_open_loop_abscissa_along_a_motion(chain, rhythm_run):
    """Per frame, in blocks of frames: the largest real part of A0's eigenvalues without
    feedback; at rest that of chain_linearization's state matrix (the fascicles' damping,
    the potential Hessian: Kelvin-Tait-Chetaev gives it the Hessian's sign)."""
    _, ff, _ = rhythm_run
    _, q, qd, qdd = case1(chain, 251)  # the fixture's motion
    seen = []
    got = open_loop_abscissa(
        chain,
        q,
        qd,
        qdd,
        ff.activation,
        bergmark_q=10.0,
        mode="rhythm",
        progress=lambda done, total: seen.append((done, total)),
    )
    assert seen == [(100, 251), (200, 251), (251, 251)]
    frames = np.array([0, 99, 100, 101, 250])
    loop = chain_motion_loop(
        chain,
        q,
        qd,
        qdd,
        ff.activation,
        chain_reflex_gains(chain, gain=0.0),
        bergmark_q=10.0,
        mode="rhythm",
        frames=frames,
    )
    np.testing.assert_allclose(
        got[frames], np.linalg.eigvals(loop.A0).real.max(axis=1), rtol=1e-12, atol=1e-12
    )
    assert not np.any(qd[0])  # the first frame is at rest
    C = mode_matrix(chain, "rhythm")
    damping = ff.problems.muscle.dforce_dvelocity(ff.activation)
    rest = chain_linearization(chain, q[:1], ff.force[:1], damping[:1], bergmark_q=10.0, C=C)
    assert got[0] == pytest.approx(rest.max_real[0], rel=1e-9, abs=1e-9)
    hessian = np.linalg.eigvalsh(rest.K[0])[0]
    assert (got[0] < 0.0) == (hessian > 0.0)
    # The potential Hessian handed over gives the same bits where it is the loop's own
    # (mode_hessian at the motion's geometry), the same to rounding from chain_stiffness.
    geometry = chain_problems(chain, q, qd, qdd).geometry
    own = mode_hessian(chain, q, ff.force, bergmark_q=10.0, C=C, geometry=geometry)
    known = chain_stiffness(chain, q, ff.force, bergmark_q=10.0, C=C).hessian
    for hessian, exact in ((own, True), (known, False)):
        again = open_loop_abscissa(
            chain, q, qd, qdd, ff.activation, bergmark_q=10.0, mode="rhythm",
            potential_hessian=hessian,
        )  # fmt: skip
        if exact:
            np.testing.assert_array_equal(again, got)
        else:
            np.testing.assert_allclose(again, got, rtol=0, atol=1e-12)
    with pytest.raises(InputError, match="needs bergmark_q"):
        open_loop_abscissa(
            chain,
            q,
            qd,
            qdd,
            ff.activation,
            bergmark_q=None,
            mode="rhythm",
            potential_hessian=known,
        )


def test_open_loop_abscissa_of_several_recruitments(chain, rhythm_run):
    """A stack of recruitments of one motion: each row the same bits as its own call (the
    motion's parts are shared, the arithmetic per recruitment is the same), with and
    without the potential Hessians handed over; a stack of the wrong shape is refused."""
    _, ff, _ = rhythm_run
    _, q, qd, qdd = case1(chain, 251)
    q, qd, qdd = q[:130], qd[:130], qdd[:130]  # two blocks of frames
    a1 = ff.activation[:130]
    a2 = np.clip(a1 + 0.02, 0.0, 1.0)
    kw = dict(bergmark_q=10.0, mode="rhythm")
    both = open_loop_abscissa(chain, q, qd, qdd, np.stack([a1, a2]), **kw)
    assert both.shape == (2, 130)
    for row, a in zip(both, (a1, a2)):
        np.testing.assert_array_equal(row, open_loop_abscissa(chain, q, qd, qdd, a, **kw))
    assert np.all(both[1] != both[0])
    C = mode_matrix(chain, "rhythm")
    geometry = chain_problems(chain, q, qd, qdd).geometry
    muscle = ff.problems.muscle
    forces = [a * muscle.active_per_activation[:130] + muscle.passive[:130] for a in (a1, a2)]
    hess = np.stack(
        [mode_hessian(chain, q, f, bergmark_q=10.0, C=C, geometry=geometry) for f in forces]
    )
    given = open_loop_abscissa(chain, q, qd, qdd, np.stack([a1, a2]), potential_hessian=hess, **kw)
    np.testing.assert_array_equal(given, both)
    with pytest.raises(InputError, match="activation must have shape"):
        open_loop_abscissa(chain, q, qd, qdd, np.stack([a1[:-1], a2[:-1]]), **kw)


@pytest.mark.parametrize("mode", ["rhythm", "independent"])
def test_state_matrix_is_the_central_difference_of_the_equations_of_motion(chain, mode):
    """With the Hill stiffness, A0 at a moving state (random rates, an external moment, the
    acceleration of the equations there) equals the central difference of the chain's own
    equations of motion in (r, rdot): every velocity, inertial and external term."""
    C, r, rd, a, ext, rdd = _moving_state(chain, mode, 1)
    loop = chain_motion_loop(
        chain,
        C @ r,
        C @ rd,
        C @ rdd,
        a[None],
        chain_reflex_gains(chain, gain=0.0),
        bergmark_q=None,
        mode=mode,
        external_moment_S=ext,
    )
    d, h = C.shape[1], 1e-5
    J = np.zeros((d, 2 * d))
    for j in range(2 * d):
        e = np.zeros(2 * d)
        e[j] = h
        plus = _acceleration(chain, mode, C, r + e[:d], rd + e[d:], a, ext)
        minus = _acceleration(chain, mode, C, r - e[:d], rd - e[d:], a, ext)
        J[:, j] = (plus - minus) / (2.0 * h)
    A = loop.A0[0, d:]
    # Measured 7e-11 (rhythm) and 4e-9 (independent) relative.
    np.testing.assert_allclose(A[:, :d], J[:, :d], rtol=0, atol=1e-7 * np.abs(A[:, :d]).max())
    np.testing.assert_allclose(A[:, d:], J[:, d:], rtol=0, atol=1e-7 * np.abs(A[:, d:]).max())
    # The added terms matter: the rest linearisation at the same posture differs.
    rest = chain_motion_loop(
        chain, C @ r, 0 * r @ C.T, 0 * r @ C.T, a[None], chain_reflex_gains(chain, gain=0.0),
        bergmark_q=None, mode=mode,
    )  # fmt: skip
    assert np.abs(rest.A0[0, d:] - A).max() > 1e-3 * np.abs(A).max()


def _central_differences(chain, q, qd, qdd, C, step, rate_step):
    """``C^T d tau/dq C`` (steps ``step`` and ``step / 2``) and ``C^T d tau/dqd C`` of
    ``tau = M qdd + h`` of the inverse dynamics (``level_dynamics``, the numpy reference),
    central differences at one state (15,)."""

    def tau(q_, qd_):
        dyn = level_dynamics(chain, q_[None], qd_[None], qdd[None])
        return C.T @ generalised_moment(dyn.pose, dyn.inertial)[0]

    cols = C.T
    Jq = [
        np.stack([(tau(q + s * e, qd) - tau(q - s * e, qd)) / (2 * s) for e in cols], 1)
        for s in (step, step / 2)
    ]
    s = rate_step
    Jd = np.stack([(tau(q, qd + s * e) - tau(q, qd - s * e)) / (2 * s) for e in cols], 1)
    return Jq[0], Jq[1], Jd


@pytest.mark.parametrize("mode", ["rhythm", "independent"])
def test_inertial_derivatives_are_those_of_the_inverse_dynamics(chain, mode):
    """The Newton-Euler polynomials equal level_dynamics' inertial forces; their
    complex-step derivatives equal central differences of level_dynamics: in the rates
    exactly (a quadratic form, any step), in the posture within the differences' own
    truncation error (Richardson's estimate), and the Richardson extrapolation to 1e-10."""
    rng = np.random.default_rng(7)
    q = rng.normal(0.0, 0.1, (3, 15))
    qd = rng.normal(0.0, 1.0, (3, 15))
    qdd = rng.normal(0.0, 5.0, (3, 15))
    dyn = level_dynamics(chain, q, qd, qdd)
    ref = generalised_moment(dyn.pose, dyn.inertial)
    value = newton_euler_force(*_kinematic_vectors(chain, q), chain.mass, qd, qdd)
    np.testing.assert_allclose(value, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    C = mode_matrix(chain, mode)
    Kq, Dq = inertial_derivatives(chain, q, qd, qdd, C)
    for i in range(q.shape[0]):
        coarse, half, Jd = _central_differences(chain, q[i], qd[i], qdd[i], C, 1e-2, 1.0)
        scale = np.abs(Kq[i]).max()
        np.testing.assert_allclose(Dq[i], Jd, rtol=0, atol=1e-12 * np.abs(Jd).max())
        estimate = np.abs(coarse - half).max() * 4.0 / 3.0
        assert 0.5 < np.abs(coarse - Kq[i]).max() / estimate < 2.0
        np.testing.assert_allclose(Kq[i], (4 * half - coarse) / 3, rtol=0, atol=1e-7 * scale)
        fine, finer, _ = _central_differences(chain, q[i], qd[i], qdd[i], C, 2e-4, 1.0)
        np.testing.assert_allclose(Kq[i], (4 * finer - fine) / 3, rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("continuous", [False, True], ids=["paper-law", "continuous"])
def test_reflex_gain_is_the_central_difference_of_eq3_on_the_dynamic_branch(
    chain, rhythm_run, continuous
):
    """At a frame of Case 1 (flexing at its peak rate, many fascicles lengthening), the
    generalised force of eq. 3 at the reference lengthening velocity, clipped activation
    and -dL/dq F, differenced centrally in the delayed posture, is -sum g w b b^T with the
    mean slope rho = 0.5 of the rectifier and kappa = ldot^0.3 of the dynamic branch."""
    time, ff, base = rhythm_run
    k = 200
    reflex = chain_reflex_gains(chain, gain=300.0, continuous=continuous)
    loop = chain_motion_loop(
        chain, base.q, base.qd, base.qdd, ff.activation, reflex, bergmark_q=10.0,
        mode="rhythm", frames=[k],
    )  # fmt: skip
    lengthening = loop.velocity[0] > 0.0
    assert lengthening.sum() > 20
    dynamic = loop.velocity[0][lengthening] ** 0.3
    expected = np.maximum(dynamic, 0.1) if continuous else dynamic
    np.testing.assert_allclose(loop.branch_factor[0][lengthening], expected, rtol=1e-14)
    assert dynamic.max() > 0.3  # well above the static branch's 0.1
    C = loop.C
    geom = chain_geometry(chain, base.q[k][None])
    state = muscle_state(
        geom.length[0], loop.velocity[0], f_max=chain.f_max,
        optimal_length=chain.optimal_length, passive_slack_length=chain.passive_slack_length,
        params=chain.params, derivatives=False,
    )  # fmt: skip

    def generalised(dr):
        L = chain_geometry(chain, (base.q[k] + C @ dr)[None]).length[0]
        rate = spindle_rate(L, loop.velocity[0], geom.length[0], reflex.gain, continuous=continuous)
        a = np.clip(ff.activation[k] + reflex.activation_per_rate * rate, 0.0, 1.0)
        return -C.T @ (geom.moment_arm[0].T @ (a * state.active_per_activation))

    h = 1e-7
    J = np.stack(
        [(generalised(h * e) - generalised(-h * e)) / (2 * h) for e in np.eye(C.shape[1])], 1
    )
    G = loop.feedback_stiffness(0)
    np.testing.assert_allclose(-J, G, rtol=0, atol=1e-5 * np.abs(G).max())


# --- the linear response against the forward simulation --------------------------------


def _relative_discrepancies(chain, ff, time, ref, loop, reflex, magnitudes, onset, duration):
    out = []
    base = simulate_chain(chain, ff, time, ref.q, ref.qd, reflex=reflex)
    for magnitude in magnitudes:
        p = Perturbation(magnitude=magnitude, onset=onset, duration=duration)
        run = simulate_chain(chain, ff, time, ref.q, ref.qd, reflex=reflex, perturbation=p)
        dq = run.q - base.q
        lin = chain_linear_response(loop, p, time)
        out.append(np.abs(lin.dq - dq).max() / np.abs(dq).max())
    return np.array(out), base


def test_open_loop_response_matches_two_forward_runs_to_second_order(chain, rhythm_run):
    """Case 1's first 0.25 s, rhythm, open loop, a 50 ms flexion pulse at 0.1 s: the linear
    response along the reference matches the difference of the forward runs with and
    without the pulse, and halving the pulse halves the relative discrepancy."""
    time, ff, base = rhythm_run
    off = chain_reflex_gains(chain, gain=0.0)
    loop = chain_motion_loop(
        chain, base.q, base.qd, base.qdd, ff.activation, off, bergmark_q=None, mode="rhythm"
    )
    rel, _ = _relative_discrepancies(chain, ff, time, base, loop, off, (2.0, 1.0), 0.1, 0.05)
    # Measured 1.12e-4 and 5.6e-5 (peak deviation 3.2 and 1.6 mrad).
    assert rel[0] < 3e-4
    assert 1.8 < rel[0] / rel[1] < 2.2, rel


def test_closed_loop_response_matches_two_forward_runs_to_second_order(chain, rhythm_run):
    """The same with the reflex at g = 300 (20 ms) on the fascicles the pulse stretches
    (the rectifier is then on its slope-1 side, rho = 1). The desired motion of the runs
    is the reference itself, so the unperturbed run has no stretch and no feedback."""
    time, ff, base = rhythm_run
    off = chain_reflex_gains(chain, gain=0.0)
    open_loop = chain_motion_loop(
        chain, base.q, base.qd, base.qdd, ff.activation, off, bergmark_q=None, mode="rhythm"
    )
    p = Perturbation(magnitude=1.0, onset=0.1, duration=0.05)
    stretch = np.einsum(
        "nmd,nd->nm", open_loop.gradient, chain_linear_response(open_loop, p, time).dr
    )
    after = time >= 0.1
    on = np.all(stretch[after] >= 0.0, axis=0) & (stretch.max(axis=0) > 0.2 * stretch.max())
    assert on.sum() > 50
    reflex = dataclasses.replace(
        chain_reflex_gains(chain, gain=300.0, delay=0.02), gain=np.where(on, 300.0, 0.0)
    )
    loop = chain_motion_loop(
        chain, base.q, base.qd, base.qdd, ff.activation, reflex, bergmark_q=None,
        mode="rhythm", rectification=1.0,
    )  # fmt: skip
    rel, closed = _relative_discrepancies(
        chain, ff, time, base, loop, reflex, (2.0, 1.0), 0.1, 0.05
    )
    assert np.abs(closed.feedback_activation).max() == 0.0  # the reference: no stretch
    # Every fed-back fascicle stays stretched in the perturbed run (rho = 1 holds).
    run = simulate_chain(chain, ff, time, base.q, base.qd, reflex=reflex, perturbation=p)
    s = chain_geometry(chain, run.q).length - chain_geometry(chain, base.q).length
    assert s[:, on].min() > -1e-12
    # Measured 1.22e-2 and 6.2e-3; without the reflex the response is off by 26 %, with the
    # static branch (kappa = 0.1 instead of ldot^0.3) by 18 %.
    assert rel[0] < 3e-2
    assert 1.8 < rel[0] / rel[1] < 2.2, rel
    dq = run.q - base.q
    static = dataclasses.replace(loop, weight=loop.weight * 0.1 / loop.branch_factor)
    for other in (open_loop, static):
        lin = chain_linear_response(other, p, time)
        assert np.abs(lin.dq - dq).max() > 10 * rel[1] * np.abs(dq).max()


def test_independent_levels_response_matches_two_forward_runs(chain):
    """Independent levels, Case 1 from 0.4 to 0.5 s (near its peak rate: no fascicle's
    lengthening velocity changes sign under the pulse, where f_V has a kink), open loop, a
    30 ms pulse 20 ms after the start."""
    time, q, qd, qdd = (x[400:] for x in case1(chain, 501))
    ff = chain_static_optimization(chain, q, qd, qdd, mode="independent")
    assert ff.feasible
    off = chain_reflex_gains(chain, gain=0.0)
    base = simulate_chain(chain, ff, time, q, qd, reflex=off)
    loop = chain_motion_loop(
        chain, base.q, base.qd, base.qdd, ff.activation, off, bergmark_q=None,
        mode="independent",
    )  # fmt: skip
    onset = time[0] + 0.02
    rel, _ = _relative_discrepancies(chain, ff, time, base, loop, off, (0.5, 0.25), onset, 0.03)
    # Measured 6.4e-3 and 3.2e-3.
    assert rel[0] < 2e-2
    assert 1.8 < rel[0] / rel[1] < 2.2, rel


# --- frozen-time roots, frames and bad input ---------------------------------------------


def test_frozen_time_roots_solve_the_characteristic_equation_of_the_moving_frame(chain, rhythm_run):
    time, ff, base = rhythm_run
    reflex = chain_reflex_gains(chain, gain=300.0, delay=0.02)
    args = (chain, base.q, base.qd, base.qdd, ff.activation, reflex)
    loop = chain_motion_loop(*args, bergmark_q=10.0, mode="rhythm", frames=[100, 200])
    every = chain_motion_loop(*args, bergmark_q=10.0, mode="rhythm")
    np.testing.assert_allclose(
        loop.A0, every.A0[[100, 200]], rtol=0, atol=1e-12 * np.abs(loop.A0).max()
    )
    np.testing.assert_array_equal(loop.frames, [100, 200])
    assert not np.allclose(loop.K[1], loop.K[1].T)  # not symmetric along a motion
    for i in range(2):
        roots = rightmost_roots(loop.system(i), count=3).roots
        G = loop.feedback_stiffness(i)
        for lam in roots:
            Delta = lam**2 * loop.M[i] + lam * loop.D[i] + loop.K[i] + np.exp(-lam * 0.02) * G
            s = np.linalg.svd(Delta, compute_uv=False)
            assert s[-1] < 1e-9 * s[0]
    sm = chain_stability_map(loop, 1, [0.0, 300.0], [0.02], critical_delays=[0.02])
    assert sm.abscissa.shape == (2, 1) and np.isfinite(sm.abscissa).all()


def test_bad_input_raises(chain, rhythm_run):
    time, ff, base = rhythm_run
    reflex = chain_reflex_gains(chain, gain=300.0)
    args = (base.q, base.qd, base.qdd, ff.activation, reflex)
    kw = dict(bergmark_q=10.0, mode="rhythm")
    with pytest.raises(InputError, match="out of range"):
        chain_motion_loop(chain, *args, frames=[0, base.q.shape[0]], **kw)
    with pytest.raises(InputError, match="out of range"):
        chain_motion_loop(chain, *args, frames=[-1], **kw)
    with pytest.raises(InputError, match="qd has"):
        chain_motion_loop(chain, base.q, base.qd[:-1], base.qdd, ff.activation, reflex, **kw)
    with pytest.raises(InputError, match="activation must have shape"):
        chain_motion_loop(chain, base.q, base.qd, base.qdd, ff.activation[:, :-1], reflex, **kw)
    with pytest.raises(InputError, match="shape"):
        chain_motion_loop(chain, base.q[:, :14], base.qd, base.qdd, ff.activation, reflex, **kw)
    off = base.qd.copy()
    off[3, 0] += 1e-3
    with pytest.raises(InputError, match="qd at frame 3 is not in the mode's range"):
        chain_motion_loop(chain, base.q, off, base.qdd, ff.activation, reflex, **kw)
    with pytest.raises(InputError, match="external_moment_S"):
        chain_motion_loop(chain, *args, external_moment_S=np.zeros((2, 3)), **kw)
    short = dataclasses.replace(
        reflex,
        gain=reflex.gain[:-1],
        activation_per_rate=reflex.activation_per_rate[:-1],
        delay=reflex.delay[:-1],
    )
    with pytest.raises(InputError, match="reflex gains are for"):
        chain_motion_loop(chain, *args[:-1], short, **kw)
    loop = chain_motion_loop(chain, *args, frames=[3, 5], **kw)
    p = Perturbation(magnitude=1.0)
    with pytest.raises(InputError, match="consecutive"):
        chain_linear_response(loop, p, time[:2])
    loop = chain_motion_loop(chain, *args, frames=[3, 4, 5], **kw)
    with pytest.raises(InputError, match="time must have shape"):
        chain_linear_response(loop, p, time[:2])
    rest = chain_delayed_loop(chain, base.q[:3], ff.activation[:3], reflex, **kw)
    with pytest.raises(InputError, match="ChainMotionLoop"):
        chain_linear_response(rest, p, time[:3])
