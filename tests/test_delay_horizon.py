"""The time-varying linearised response against the nonlinear simulation and the roots."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import spinestab as ss
from spinestab.analysis.horizon import linear_response, overshoot_onset
from spinestab.analysis.loop import delayed_loop, posture_frames
from spinestab.analysis.spectrum import rightmost_roots
from spinestab.errors import InputError
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.reflex import reflex_gains
from spinestab.forward.simulate import simulate
from spinestab.forward.sweep import SweepSpec, sweep


@pytest.fixture(scope="module")
def case2(trunk48):
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=1000
    )
    so = ss.static_optimization(trunk48, task)
    loop = delayed_loop(trunk48, so.frames, so.activation, reflex_gains(trunk48, gain=1.0))
    return so, loop


@pytest.mark.parametrize("magnitude, rtol", [(0.2, 3e-3), (1.0, 1.5e-2)])
def test_small_pulse_without_reflex_matches_the_nonlinear_simulation(
    trunk48, case2, magnitude, rtol
):
    """The deviation a small pulse causes in the nonlinear run (minus the run without it)
    equals the linear response to first order: the error shrinks with the amplitude."""
    so, loop = case2
    off = reflex_gains(trunk48, gain=0.0)
    base = simulate(trunk48, so, reflex=off, perturbation=Perturbation(magnitude=0.0))
    run = simulate(trunk48, so, reflex=off, perturbation=Perturbation(magnitude=magnitude))
    lin = linear_response(
        loop, Perturbation(magnitude=magnitude), [0.0], inertia_T=trunk48.body.inertia_T
    )
    dq = run.q - base.q  # flexion is q[0], the rotation about Z
    scale = np.abs(dq).max()
    np.testing.assert_allclose(lin.dq[0], dq, atol=rtol * scale)


def test_constant_loop_grows_at_the_rate_of_the_rightmost_root(trunk48):
    frames = posture_frames(trunk48, np.zeros(3))
    so = ss.static_optimization(trunk48, frames.motion)
    one = delayed_loop(trunk48, frames, so.activation, reflex_gains(trunk48, gain=300.0))
    n = 2001
    loop = dataclasses.replace(
        one,
        A0=np.repeat(one.A0, n, 0),
        unit_feedback=np.repeat(one.unit_feedback, n, 0),
        time=np.arange(n) * 1e-3,
    )
    root = rightmost_roots(one.system(0), count=1).rightmost
    assert root.imag == 0 and root.real > 0
    lin = linear_response(
        loop,
        Perturbation(magnitude=1.0, onset=0.0, duration=0.01),
        [1.0],
        inertia_T=trunk48.body.inertia_T,
    )
    e = np.linalg.norm(lin.dq[0], axis=1)
    rate = np.log(e[2000] / e[1500]) / 0.5
    assert rate == pytest.approx(root.real, rel=2e-3)
    assert lin.growth[0] == pytest.approx(
        np.linalg.norm([e[-1], 0.1 * np.linalg.norm(lin.dqd[0][-1])]) / _size(lin, 10), rel=1e-12
    )
    assert lin.growth[0] > 50


def _size(lin, k: int) -> float:
    return float(np.hypot(np.linalg.norm(lin.dq[0][k]), 0.1 * np.linalg.norm(lin.dqd[0][k])))


def test_predicted_overshoot_onset_is_within_fifteen_percent_of_the_simulated(trunk48, case2):
    so, loop = case2
    gains = np.arange(0.0, 801.0, 25.0)
    delays = [0.01, 0.02, 0.04, 0.06]
    res = sweep(trunk48, so, SweepSpec(gain=gains, delay=delays))
    simulated = np.asarray(res.measures.overshoot).reshape(gains.size, len(delays))
    for j, d in enumerate(delays):
        lin = linear_response(
            loop, Perturbation.paper(), gains, delay=d, inertia_T=trunk48.body.inertia_T
        )
        pred = overshoot_onset(gains, lin.measures.overshoot)
        sim = overshoot_onset(gains, simulated[:, j])
        assert np.isfinite(pred) and np.isfinite(sim)
        assert pred == pytest.approx(sim, rel=0.15)


def test_overshoot_onset_interpolates_between_grid_gains():
    thr = np.deg2rad(0.5)
    assert overshoot_onset([0, 100, 200], [0.0, 0.0, 2 * thr]) == pytest.approx(150.0)
    assert np.isnan(overshoot_onset([0, 100], [0.0, 0.1 * thr]))
    assert overshoot_onset([0, 100], [thr, thr]) == 0.0


def test_linear_response_rejects_bad_inputs(trunk48, case2):
    _, loop = case2
    J = trunk48.body.inertia_T
    with pytest.raises(InputError, match="gains must be finite"):
        linear_response(loop, Perturbation.paper(), [-1.0], inertia_T=J)
    with pytest.raises(InputError, match="delays must be finite"):
        linear_response(loop, Perturbation.paper(), [1.0], delay=-0.02, inertia_T=J)
    with pytest.raises(InputError, match="body frame"):
        linear_response(loop, Perturbation(magnitude=1.0, frame="pelvis"), [1.0], inertia_T=J)


@pytest.mark.parametrize("delay", [0.0, 0.0005])
def test_linear_response_refuses_delays_shorter_than_a_step(trunk48, case2, delay):
    """A delay below the motion's step (1 ms) would have the later stages of a step read
    the sample the step is computing, still zero: at 0.5 ms the response was 2.8 % off an
    integration with the exact delay, at 0 by 18 %. It is refused, as by the forward
    engine; one step exactly (a delay meant as whole steps) is taken."""
    _, loop = case2
    J = trunk48.body.inertia_T
    with pytest.raises(InputError, match=r"at least one step of the motion \(0\.001 s\)"):
        linear_response(loop, Perturbation.paper(), [1.0], delay=delay, inertia_T=J)
    linear_response(loop, Perturbation.paper(), [1.0], delay=0.001, inertia_T=J)
