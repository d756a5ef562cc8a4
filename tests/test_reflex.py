"""Spindle law (paper eq. 3, exponent 0.3), reflex parameters and the exact delay line."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import spinestab as ss
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.reflex import (
    PAPER_DELAY,
    SPINDLE_EXPONENT,
    STATIC_BRANCH_FACTOR,
    delay_taps,
    reflex_gains,
    spindle_rate,
)
from spinestab.forward.simulate import simulate

#: Branch meeting point of eq. 3: ldot^0.3 = 0.1. [m/s]
BRANCH_MEETING_VELOCITY = STATIC_BRANCH_FACTOR ** (1.0 / SPINDLE_EXPONENT)


def test_dynamic_branch_value():
    # g (l - l_d) ldot^0.3 with 2 mm of stretch at 10 mm/s and g = 300.
    r = spindle_rate(0.302, 0.01, 0.300, 300.0)
    assert r == pytest.approx(300.0 * 0.002 * 0.01**0.3, rel=1e-12)


def test_static_branch_value_when_shortening_or_isometric():
    for v in (0.0, -0.05):
        assert spindle_rate(0.302, v, 0.300, 300.0) == pytest.approx(0.1 * 300.0 * 0.002, rel=1e-12)


def test_no_rate_when_shorter_than_desired():
    assert spindle_rate(0.299, np.array([-0.1, 0.0, 0.1]), 0.300, 300.0).tolist() == [0.0, 0.0, 0.0]


def test_continuous_in_length_at_the_desired_length():
    for v in (-0.02, 0.0, 0.02):
        below = spindle_rate(0.3 - 1e-9, v, 0.3, 300.0)
        above = spindle_rate(0.3 + 1e-9, v, 0.3, 300.0)
        assert below == 0.0 and abs(above) < 1e-6


def test_paper_law_jumps_at_zero_plus_velocity_and_branches_meet_at_0_46_mm_s():
    stretch, g = 0.002, 100.0
    at_zero = spindle_rate(0.3 + stretch, 0.0, 0.3, g)
    just_above = spindle_rate(0.3 + stretch, 1e-15, 0.3, g)
    assert at_zero == pytest.approx(0.1 * g * stretch)
    assert just_above < 0.001 * at_zero  # the documented jump at ldot = 0+
    assert BRANCH_MEETING_VELOCITY == pytest.approx(4.64e-4, rel=1e-3)
    assert spindle_rate(0.3 + stretch, BRANCH_MEETING_VELOCITY, 0.3, g) == pytest.approx(
        at_zero, rel=1e-12
    )


def test_continuous_option_removes_the_jump_and_matches_above_the_meeting_velocity():
    l, ld, g = 0.303, 0.3, 200.0
    assert spindle_rate(l, 1e-12, ld, g, continuous=True) == pytest.approx(
        spindle_rate(l, 0.0, ld, g)
    )
    v = np.linspace(1.01 * BRANCH_MEETING_VELOCITY, 0.5, 50)
    np.testing.assert_array_equal(
        spindle_rate(l, v, ld, g, continuous=True), spindle_rate(l, v, ld, g)
    )


@settings(max_examples=200, deadline=None)
@given(st.floats(0.1, 0.5), st.floats(-0.5, 0.5), st.floats(0.1, 0.5), st.floats(0.0, 5000.0))
def test_rate_is_nonnegative_linear_in_gain_and_zero_when_short(l, v, ld, g):
    r = float(spindle_rate(l, v, ld, g))
    assert r >= 0.0
    assert float(spindle_rate(l, v, ld, 2.0 * g)) == pytest.approx(2.0 * r, rel=1e-12, abs=1e-300)
    if l < ld:
        assert r == 0.0


def test_reflex_gains_global_then_group_then_muscle(trunk48):
    rg = reflex_gains(
        trunk48,
        gain=300.0,
        activation_per_rate=0.5,
        delay=0.02,
        groups={"RA": {"gain": 0.0}, "IL": {"delay": 0.03}},
        muscles={"IL56_r": {"delay": 0.04, "gain": 10.0}},
    )
    names = trunk48.muscles.names
    assert rg.gain[names.index("RA_l")] == 0.0
    assert rg.gain[names.index("LT78_r")] == 300.0
    assert rg.delay[names.index("IL78_l")] == 0.03
    assert rg.delay[names.index("IL56_r")] == 0.04 and rg.gain[names.index("IL56_r")] == 10.0
    np.testing.assert_allclose(rg.effective_gain, rg.gain * 0.5)
    assert not rg.gain.flags.writeable


def test_reflex_gains_reject_bad_input(trunk48):
    with pytest.raises(ValueError, match="unknown keys"):
        reflex_gains(trunk48, groups={"RA": {"gian": 1.0}})
    with pytest.raises(KeyError, match="no muscle group"):
        reflex_gains(trunk48, groups={"XX": {"gain": 1.0}})
    with pytest.raises(KeyError, match="no muscle named"):
        reflex_gains(trunk48, muscles={"XX": {"gain": 1.0}})
    with pytest.raises(ValueError, match="finite and >= 0"):
        reflex_gains(trunk48, gain=-1.0)


def test_delay_taps_snap_whole_steps_and_interpolate_fractions():
    taps = delay_taps(0.020, 0.001, 0.0)  # 0.02 / 0.001 = 20.000000000000004
    assert int(taps.offset) == -20 and float(taps.weight) == 0.0
    half = delay_taps(0.020, 0.001, 0.5)
    assert int(half.offset) == -20 and float(half.weight) == pytest.approx(0.5)
    frac = delay_taps(0.0203, 0.001, 0.0)
    assert int(frac.offset) == -21 and float(frac.weight) == pytest.approx(0.7)
    with pytest.raises(ValueError, match="at least one integration step"):
        delay_taps(0.0005, 0.001, 1.0)


@pytest.fixture(scope="module")
def coarse_case2(trunk48):
    """The paper motion at 200 Hz (5 ms steps; 20 ms = 4 steps) and its feed-forward."""
    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=200)
    return ss.static_optimization(trunk48, task)


def test_feedback_is_the_rate_exactly_one_delay_earlier(trunk48, coarse_case2):
    # Per-muscle delays: 20 ms (4 steps) for most, 35 ms (7 steps) for the IL group.
    rg = reflex_gains(
        trunk48, gain=300.0, activation_per_rate=0.25, groups={"IL": {"delay": 0.035}}
    )
    res = simulate(trunk48, coarse_case2, reflex=rg, perturbation=Perturbation.paper())
    lag = np.rint(rg.delay / 0.005).astype(int)
    assert res.spindle_rate.max() > 0
    for i in range(trunk48.n_muscles):
        n = lag[i]
        # Bit for bit: a_fb(t_k) = c r(t_k - tau) on the step grid ...
        np.testing.assert_array_equal(
            res.feedback_activation[n:, i], 0.25 * res.spindle_rate[:-n, i]
        )
        # ... and nothing before the first delay has elapsed (rest before the start).
        assert np.all(res.feedback_activation[:n, i] == 0.0)
    # A step in the rate (its first non-zero sample) reaches the activation tau later.
    il = trunk48.muscle_index("IL56_r")
    first_r = int(np.flatnonzero(res.spindle_rate[:, il] > 0)[0])
    first_a = int(np.flatnonzero(res.feedback_activation[:, il] > 0)[0])
    assert first_a - first_r == 7


def test_delay_shorter_than_a_step_is_rejected(trunk48, coarse_case2):
    with pytest.raises(ValueError, match="at least one integration step"):
        simulate(trunk48, coarse_case2, reflex=reflex_gains(trunk48, gain=1.0, delay=0.002))
    assert PAPER_DELAY == 0.020
