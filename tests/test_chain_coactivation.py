"""The least co-activation of the chain for a delay margin (``analysis.chain_coactivation``):
its bracket checked by independent evaluations of the loop, the Kelvin-Tait-Chetaev limit
without feedback, and the plain, unreachable and bad-input cases."""

from __future__ import annotations

import numpy as np
import pytest

from spinestab.analysis.chain_coactivation import chain_least_coactivation
from spinestab.analysis.chain_loop import chain_delayed_loop, chain_reflex_gains
from spinestab.analysis.coactivation import MARGIN_TOL
from spinestab.analysis.spectrum import rightmost_roots
from spinestab.errors import InputError
from spinestab.io.christophy import load_christophy_chain
from spinestab.optimize.chain_lmi import chain_stability_optimization

UPRIGHT = np.zeros(15)


@pytest.fixture(scope="module")
def chain():
    return load_christophy_chain().model


def _loop(chain, activation, reflex):
    return chain_delayed_loop(
        chain, UPRIGHT[None], activation[None], reflex, bergmark_q=10.0, mode="rhythm"
    )


def test_without_feedback_the_least_margin_is_zero(chain):
    """Gain 0 at rest: the open loop with positive definite damping is stable exactly when
    the potential Hessian is positive definite (Kelvin-Tait-Chetaev), so the bisection's
    final bracket holds mu = 0; the open loop's eigenvalues (numpy's eig of A0, not the
    collocation) confirm both ends."""
    silent = chain_reflex_gains(chain, gain=0.0)
    res = chain_least_coactivation(chain, UPRIGHT, silent, 0.0, mode="rhythm")
    assert res.outcome == "found"
    assert res.energy_margin_failing < 0.0 <= res.energy_margin
    assert res.energy_margin - res.energy_margin_failing <= MARGIN_TOL
    loop = _loop(chain, res.activation, silent)
    assert np.linalg.eigvals(loop.A0[0]).real.max() <= 0.0
    assert res.abscissa == pytest.approx(np.linalg.eigvals(loop.A0[0]).real.max(), abs=1e-8)
    failing = chain_stability_optimization(
        chain, UPRIGHT[None], bergmark_q=10.0, mode="rhythm", margin=res.energy_margin_failing
    )
    assert np.linalg.eigvals(_loop(chain, failing.activation[0], silent).A0[0]).real.max() > 0.0
    assert res.plain_abscissa > 3.0  # the plain recruitment: +3.16 1/s (docs/multilevel.md)


def test_delay_margin_bracket_by_independent_evaluations(chain):
    """g = 300 with a 20 ms margin: at the solution every delay of [0, 20] ms (a finer
    check than the five the search used) has its rightmost root in the left half-plane;
    at the largest failing margin some delay does not."""
    rx = chain_reflex_gains(chain, gain=300.0)
    res = chain_least_coactivation(chain, UPRIGHT, rx, 0.02, mode="rhythm")
    assert res.outcome == "found" and res.meets
    assert res.energy_margin - res.energy_margin_failing <= MARGIN_TOL
    assert np.sum(res.coactivation**2) > 0.0
    assert np.allclose(res.shares.sum(), 1.0)

    def worst(activation, delays):
        loop = _loop(chain, activation, rx)
        return max(rightmost_roots(loop.system(0, delay=t), count=1).abscissa for t in delays)

    assert worst(res.activation, np.linspace(0.0, 0.02, 5)) == pytest.approx(res.abscissa)
    assert worst(res.activation, np.linspace(0.0, 0.02, 9)) <= 1e-3
    failing = chain_stability_optimization(
        chain, UPRIGHT[None], bergmark_q=10.0, mode="rhythm", margin=res.energy_margin_failing
    )
    assert worst(failing.activation[0], np.linspace(0.0, 0.02, 5)) > 0.0
    # The compression the co-activation costs, level by level.
    assert np.all(res.compression > res.plain_compression)


def test_plain_and_unreachable(chain):
    rx = chain_reflex_gains(chain, gain=300.0)
    # Without delay the reflex alone stabilises the upright chain above g = 80 (rhythm).
    plain = chain_least_coactivation(chain, UPRIGHT, rx, 0.0, mode="rhythm")
    assert plain.outcome == "plain" and plain.evaluations == 1
    assert np.array_equal(plain.activation, plain.plain_activation)
    assert plain.abscissa < 0.0
    # No reachable stiffness margin gives a decay rate of 20 1/s with a 20 ms reflex.
    far = chain_least_coactivation(chain, UPRIGHT, rx, 0.02, decay=20.0, mode="rhythm")
    assert far.outcome == "unreachable" and not far.meets
    assert far.abscissa > -20.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"delay_margin": -0.01}, "delay margin"),
        ({"delay_margin": 0.02, "decay": -1.0}, "decay"),
        ({"delay_margin": 0.02, "q": np.zeros(3)}, "15 finite level angles"),
        ({"delay_margin": 0.02, "q": np.full(15, np.nan)}, "15 finite level angles"),
    ],
)
def test_bad_input(chain, kwargs, match):
    kwargs = {"q": UPRIGHT, **kwargs}
    with pytest.raises(InputError, match=match):
        chain_least_coactivation(
            chain, kwargs.pop("q"), chain_reflex_gains(chain, gain=300.0), **kwargs
        )


def test_posture_map_cells_and_progress(chain):
    """The chain's posture map (rhythm) is the least co-activation at each posture of the
    grid, told posture by posture; its L5-S1 compressions are the first of every level's."""
    from spinestab.analysis.chain_postures import chain_posture_map

    seen = []
    rx = chain_reflex_gains(chain, gain=300.0)
    pm = chain_posture_map(
        chain,
        np.radians([0.0, 20.0]),
        np.radians([0.0]),
        rx,
        0.01,
        mode="rhythm",
        progress=lambda done, total: seen.append((done, total)),
    )
    assert seen == [(1, 2), (2, 2)]
    upright = chain_least_coactivation(chain, UPRIGHT, rx, 0.01, mode="rhythm")
    assert pm.maps.reflex_sum_sq[0, 0] == pytest.approx(np.sum(upright.activation**2))
    np.testing.assert_array_equal(pm.reflex_compression[0, 0], upright.compression)
    np.testing.assert_array_equal(pm.maps.reflex_compression, pm.reflex_compression[..., 0])
    np.testing.assert_array_equal(pm.maps.plain_compression, pm.plain_compression[..., 0])
