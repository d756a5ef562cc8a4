"""Drift modes of the rectified reflex (analysis.drift) against a hand-solved pendulum."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from spinestab.analysis.drift import Channels, drift_abscissa, drift_modes
from spinestab.errors import InputError

A, C, TAU = 10.0, 1.0, 0.02  # gravity over inertia [1/s^2], damping [1/s], delay [s]


def pendulum(k_forward: float, k_back: float) -> Channels:
    """An inverted pendulum ``q'' = A q - C q' + reflex``: one muscle stretched by q > 0
    that pulls back with ``k_forward`` per unit stretch, one stretched by q < 0 with
    ``k_back``; each responds only while stretched, ``tau`` later."""
    return Channels(
        A0=np.array([[0.0, 1.0], [A, -C]]),
        acceleration=np.array([[-k_forward], [k_back]]),
        stretch=np.array([[1.0], [-1.0]]),
        delay=np.array([TAU, TAU]),
    )


def test_a_drift_takes_only_the_muscle_it_stretches():
    """Forward drift (q > 0) stretches the first muscle only: its real root solves
    ``l^2 + C l - A + k e^(-l tau) = 0`` (brentq here), whatever the other muscle's gain.
    The mean of the two (the slope 0.5 on both, 12.5 > A) would call it stable."""
    k_forward, k_back = 5.0, 20.0
    modes = drift_modes(pendulum(k_forward, k_back))
    assert len(modes) == 1
    rate = brentq(lambda s: s * s + C * s - A + k_forward * np.exp(-s * TAU), 0.0, 10.0)
    assert modes[0].rate == pytest.approx(rate, rel=1e-10)
    assert modes[0].stretched.tolist() == [True, False] and modes[0].mode[0] > 0
    back = drift_modes(pendulum(k_back, k_forward))[0]  # the same drift backwards
    assert back.rate == pytest.approx(rate, rel=1e-10) and back.stretched.tolist() == [False, True]


def test_no_drift_where_each_side_alone_holds_and_the_floor_is_returned():
    """Each muscle stiffer than gravity (k > A): no real root at or above 0 on either side;
    the abscissa is the floor. Below 0 a muscle barely stiffer than gravity
    (k = 10.1) has a decaying drift (its largest real root near -0.16) while a stiff one's
    characteristic function has no real root at all (its modes oscillate)."""
    ch = pendulum(15.0, 20.0)
    assert drift_modes(ch) == [] and drift_abscissa(ch) == 0.0
    s = np.linspace(-50.0, 0.0, 200001)
    assert np.min(s * s + C * s - A + 15.0 * np.exp(-s * TAU)) > 0  # no real root: none found
    assert drift_modes(ch, floor=-50.0) == []
    # Its two real roots (-0.16, -0.64) are 0.5 apart: within one cell of the grid from a
    # floor of -50 (geometric in the distance from the floor), found there by the dip of
    # |det| between them, as from -1.
    rate = brentq(lambda x: x * x + C * x - A + 10.1 * np.exp(-x * TAU), -0.4, -0.01)
    for floor in (-1.0, -50.0):
        weak = drift_modes(pendulum(10.1, 20.0), floor=floor)
        assert weak and weak[0].rate == pytest.approx(rate, rel=1e-9) and rate < 0


@pytest.mark.parametrize("split", [1e-4, 1e-7, 1e-10])
def test_two_real_roots_closer_than_the_grid_are_found(split):
    """Just below the gain of a double real root (f = f' = 0 for
    ``f = l^2 + C l - A + k e^(-l tau)``, solved here), the drift's two real roots are
    ``~sqrt(split)`` apart, inside one grid cell: the larger is found (it was missed, and the
    drift taken for none), to the flatness of det there."""
    from scipy.optimize import fsolve

    def double(v):
        x, k = v
        e = np.exp(-x * TAU)
        return [x * x + C * x - A + k * e, 2 * x + C - k * TAU * e]

    x0, k0 = fsolve(double, [-0.4, 10.1], xtol=1e-14)
    k = k0 * (1 - split)
    larger = brentq(lambda x: x * x + C * x - A + k * np.exp(-x * TAU), x0, x0 + 1.0)
    for floor in (-1.0, -50.0):
        modes = drift_modes(pendulum(k, 20.0), floor=floor)
        assert modes and modes[0].rate == pytest.approx(larger, abs=1e-9)


def test_bad_channels_are_input_errors():
    with pytest.raises(InputError, match="need A0"):
        Channels(A0=np.eye(3), acceleration=np.ones((1, 1)), stretch=np.ones((1, 1)), delay=[0.1])
    with pytest.raises(InputError, match="delays must be finite"):
        Channels(A0=np.eye(2), acceleration=np.ones((1, 1)), stretch=np.ones((1, 1)), delay=[-1])
