"""The linearised delayed reflex loop against finite differences of the nonlinear reflex law."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import spinestab as ss
from spinestab.analysis.loop import branch_factor, delayed_loop, posture_frames
from spinestab.analysis.spectrum import rightmost_roots
from spinestab.errors import InputError
from spinestab.forward.reflex import reflex_gains, spindle_rate
from spinestab.mechanics import kinematics

H_FD = 1e-7  # step of the delayed posture [rad]


@pytest.fixture(scope="module")
def task_so(trunk48):
    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=200)
    return ss.static_optimization(trunk48, task)


def reflex_acceleration(model, frames, k, a_ff, reflex, q_delayed):
    """Nonlinear angular acceleration added by the reflex at frame k when the posture a delay
    earlier was ``q_delayed`` (the rest of the state on the desired motion): eq. 3 at the
    delayed length and desired velocity, ``a = clip(a_ff + c r)``, force at the desired
    length and velocity, moment through the frame's body-frame moment arms."""
    geom = kinematics.muscle_geometry(
        model.muscles.origin_S, model.muscles.insertion_T, q_delayed[None], second_derivatives=False
    )
    r = spindle_rate(
        geom.length[0],
        frames.velocity[k],
        frames.geometry.length[k],
        reflex.gain,
        continuous=reflex.continuous,
    )
    a = np.clip(a_ff + reflex.activation_per_rate * r, 0.0, 1.0)
    da = a - np.clip(a_ff, 0.0, 1.0)
    tau = frames.moment_arm_T[k].T @ (da * frames.muscle.active_per_activation[k])
    return np.linalg.solve(model.body.inertia_T, tau)


@pytest.mark.parametrize("k", [0, 50, 120])
@pytest.mark.parametrize("continuous", [False, True])
def test_feedback_block_is_the_central_difference_of_the_nonlinear_reflex(
    trunk48, task_so, k, continuous
):
    """rho = 0.5: the mean of the two one-sided slopes of the rectified stretch."""
    frames = task_so.frames
    reflex = reflex_gains(
        trunk48, gain=300.0, groups={"RA": {"gain": 800.0}}, continuous=continuous
    )
    loop = delayed_loop(trunk48, frames, task_so.activation, reflex, rectification=0.5)
    q0 = frames.motion.q[k]
    a_ff = task_so.activation[k]
    fd = np.column_stack(
        [
            (
                reflex_acceleration(trunk48, frames, k, a_ff, reflex, q0 + H_FD * e)
                - reflex_acceleration(trunk48, frames, k, a_ff, reflex, q0 - H_FD * e)
            )
            / (2 * H_FD)
            for e in np.eye(3)
        ]
    )
    block = loop.feedback_matrix(k)
    np.testing.assert_allclose(block, fd, rtol=1e-5, atol=1e-6 * np.abs(block).max())
    # And it is what the delay system carries, delayed by the reflex's one delay.
    system = loop.system(k)
    np.testing.assert_array_equal(system.delays, [reflex.delay[0]])
    np.testing.assert_allclose(system.A[0][3:, :3], block, atol=1e-12 * np.abs(block).max())
    np.testing.assert_array_equal(system.A0, loop.A0[k])


def test_full_rectification_is_the_one_sided_slope_of_the_stretched_muscles(trunk48, task_so):
    """rho = 1 on the muscles a posture change stretches equals the forward difference (its
    O(h) error, from the curvature of the lengths, is ~1e-8 of the largest entry)."""
    frames, k = task_so.frames, 100
    reflex = reflex_gains(trunk48, gain=300.0)
    loop = delayed_loop(trunk48, frames, task_so.activation, reflex, rectification=1.0)
    q0, a_ff = frames.motion.q[k], task_so.activation[k]
    for e in np.eye(3):
        fwd = (reflex_acceleration(trunk48, frames, k, a_ff, reflex, q0 + H_FD * e)) / H_FD
        stretched = frames.geometry.moment_arm[k] @ e > 0
        g = np.where(stretched, reflex.gain, 0.0)
        np.testing.assert_allclose(
            loop.feedback_matrix(k, gain=g) @ e, fwd, rtol=1e-5, atol=1e-7 * np.abs(fwd).max()
        )


def test_branch_factor_is_the_dynamic_or_static_slope():
    v = np.array([-0.01, 0.0, 1e-5, 0.02])
    np.testing.assert_allclose(branch_factor(v), [0.1, 0.1, 1e-5**0.3, 0.02**0.3])
    np.testing.assert_allclose(branch_factor(v, continuous=True), [0.1, 0.1, 0.1, 0.02**0.3])


def test_delays_are_grouped_and_zero_gain_or_delay_gives_the_undelayed_matrix(trunk48):
    frames = posture_frames(trunk48, ss.from_clinical_deg([20, 5, 0]))
    so = ss.static_optimization(trunk48, frames.motion)
    reflex = reflex_gains(
        trunk48, gain=200.0, delay=0.02, groups={"RA": {"delay": 0.04}, "IL": {"delay": 0.06}}
    )
    loop = delayed_loop(trunk48, frames, so.activation, reflex)
    system = loop.system(0)
    np.testing.assert_allclose(system.delays, [0.02, 0.04, 0.06])
    np.testing.assert_allclose(system.A.sum(axis=0)[3:, :3], loop.feedback_matrix(0), rtol=1e-12)
    # No delay: the roots are exactly the eigenvalues of the undelayed closed loop.
    w = np.linalg.eigvals(loop.undelayed(0))
    w = w[np.argsort(-w.real, kind="stable")]
    np.testing.assert_allclose(
        rightmost_roots(loop.system(0, delay=0.0), count=6).roots, w, rtol=1e-12, atol=1e-12
    )
    # No gain: the open loop of paper eq. 8.
    w0 = np.linalg.eigvals(loop.A0[0])
    np.testing.assert_allclose(
        np.sort_complex(rightmost_roots(loop.system(0, gain_scale=0.0), count=6).roots),
        np.sort_complex(w0),
        atol=1e-9,
    )


def test_saturated_muscles_feed_nothing_back(trunk48):
    frames = posture_frames(trunk48, [0.0, 0.0, 0.0])
    a = np.full((1, trunk48.n_muscles), 1.0)
    loop = delayed_loop(trunk48, frames, a, reflex_gains(trunk48, gain=300.0))
    assert loop.saturated.all()
    np.testing.assert_array_equal(loop.feedback_matrix(0), 0.0)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda loop: loop.system(0, delay=-0.01), "delays must be finite"),
        (lambda loop: loop.system(0, delay=np.nan), "delays must be finite"),
        (lambda loop: loop.system(0, gain_scale=-1.0), "gain scale must be finite"),
        (lambda loop: loop.system(0, gain_scale=np.inf), "gain scale must be finite"),
        (lambda loop: loop.feedback_matrix(0, gain=np.nan), "gains must be finite"),
    ],
)
def test_bad_gains_and_delays_are_input_errors(trunk48, call, match):
    frames = posture_frames(trunk48, [0.0, 0.0, 0.0])
    loop = delayed_loop(trunk48, frames, np.zeros((1, 48)), reflex_gains(trunk48, gain=1.0))
    with pytest.raises(InputError, match=match):
        call(loop)


def test_bad_rectification_and_postures_are_input_errors(trunk48):
    frames = posture_frames(trunk48, [0.0, 0.0, 0.0])
    with pytest.raises(InputError, match="rectification"):
        delayed_loop(trunk48, frames, np.zeros((1, 48)), reflex_gains(trunk48), rectification=2)
    with pytest.raises(InputError, match="postures"):
        posture_frames(trunk48, [np.nan, 0.0, 0.0])


def test_muscles_without_feedback_add_no_delay(trunk48):
    frames = posture_frames(trunk48, [0.0, 0.0, 0.0])
    reflex = reflex_gains(
        trunk48, gain=300.0, delay=0.02, groups={"RA": {"gain": 0.0, "delay": 0.5}}
    )
    loop = delayed_loop(trunk48, frames, np.zeros((1, 48)), reflex)
    np.testing.assert_array_equal(loop.system(0).delays, [0.02])
    assert loop.system(0, gain_scale=0.0).delays.size == 0


@pytest.fixture(scope="module")
def flexed_34deg(trunk48):
    """A static posture at 34 deg flexion held 4 s (plain static optimisation), the
    continuous law (kappa = 0.1 is then the exact small-signal slope), 20 ms: the drift of
    the rectified loop. Returns the feed-forward, the stretch rates dL/dq and the unit
    reflex (g = 1 on every muscle)."""
    from spinestab.mechanics.motion import Motion

    n = 4001
    t = np.linspace(0.0, 4.0, n)
    q = np.tile([-0.6, 0.0, 0.0], (n, 1))
    so = ss.static_optimization(
        trunk48, Motion(time=t, q=q, qd=np.zeros_like(q), qdd=np.zeros_like(q))
    )
    return so, so.frames.geometry.moment_arm[0], reflex_gains(trunk48, gain=1.0, continuous=True)


def _simulated_flexion_growth(model, so, gain: float) -> float:
    """Growth rate [1/s] of the flexion error from 2 to 4 s after a 0.01 N·m flexion pulse."""
    from spinestab.forward.perturbation import Perturbation

    pulse = Perturbation(magnitude=0.01, onset=0.05, duration=0.01, direction=[0.0, 0.0, -1.0])
    sim = ss.simulate(
        model, so, reflex=reflex_gains(model, gain=gain, continuous=True), perturbation=pulse
    )
    e = sim.position_error[:, 0]
    assert e[2000] * e[4000] > 0  # a monotone drift, not an oscillation
    return float(np.log(e[4000] / e[2000]) / 2.0)


def test_a_flexed_posture_drifts_where_the_one_sided_loop_says(trunk48, flexed_34deg):
    """The rectifier's drift: a flexion stretches the 30 extensor-side muscles only, and
    the loop with the full slope on them and none on the others (the flexion drift's own
    loop) has a real root that the nonlinear simulation's drift follows: unstable at
    g = 600 (+1.69 1/s against +1.23 simulated: the linearisation's damping is the
    shortening side's, the lengthening muscles' is twice it), stable at g = 1000 in both."""
    so, R, unit = flexed_34deg
    stretched = R @ np.array([-1.0, 0.0, 0.0]) > 0
    assert stretched.sum() == 30
    one_sided = delayed_loop(
        trunk48,
        so.frames,
        so.activation,
        dataclasses.replace(unit, gain=stretched.astype(float)),
        rectification=1.0,
    )
    for gain, drifts in ((600.0, True), (1000.0, False)):
        roots = rightmost_roots(one_sided.system(0, gain_scale=gain), count=6).roots
        real = roots[np.abs(roots.imag) < 1e-9].real
        predicted = real.max() if real.size else -np.inf
        simulated = _simulated_flexion_growth(trunk48, so, gain)
        assert (predicted > 0) == drifts and (simulated > 0) == drifts, (gain, predicted, simulated)


def test_the_loop_calls_a_drifting_posture_unstable(trunk48, flexed_34deg):
    """At g = 600 the posture drifts (the test above): the rectified loop's rightmost root
    is that drift mode (analysis.maps.rightmost), where the loop with the rectifier's slope
    0.5 alone reports it stable (-0.40 +- 4.64i 1/s); its lower critical gain is the
    flexion drift's threshold (847, between the simulated 800 and 900), not that loop's 267."""
    from spinestab.analysis.maps import critical_gains, rightmost

    so, _, unit = flexed_34deg
    loop = delayed_loop(trunk48, so.frames, so.activation, unit)
    assert rightmost_roots(loop.system(0, gain_scale=600.0), count=1).abscissa < 0
    root = rightmost(loop, 0, 600.0, 0.02)
    assert root.imag == 0.0 and root.real == pytest.approx(1.69, abs=0.01)
    lower = critical_gains(loop, 0, [0.02]).lower[0]
    assert 800.0 < lower < 900.0
