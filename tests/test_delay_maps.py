"""Gain-delay maps, critical gains and the least co-activation for a delay margin."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import spinestab as ss
from spinestab.analysis.coactivation import least_coactivation, worst_abscissa
from spinestab.analysis.loop import delayed_loop, posture_frames
from spinestab.analysis.maps import abscissa, abscissa_map, critical_gains, crossings
from spinestab.errors import InputError
from spinestab.forward.reflex import reflex_gains
from spinestab.mechanics.stability import StiffnessModel


@pytest.fixture(scope="module")
def task_loop(trunk48):
    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=100)
    so = ss.static_optimization(trunk48, task)
    return delayed_loop(trunk48, so.frames, so.activation, reflex_gains(trunk48, gain=1.0))


FRAME = 25  # t = 0.25 s of the paper's flexion task


def _one_sided_static_gains(loop, frame):
    """Gains where a one-sided loop of a sagittal drift (full slope on the muscles a flexion,
    or an extension, stretches; none on the others) has a root at lambda = 0, where the
    delay drops out: det(A0 + g F_S) = 0, a generalised eigenvalue problem solved
    independently of the drift search and of the collocation."""
    R, U = loop.stretch[frame], loop.full_slope[frame]
    out = []
    for side in (-1.0, 1.0):
        S = R @ np.array([side, 0.0, 0.0]) > 0
        F = np.zeros((6, 6))
        F[3:, :3] = np.einsum("ma,mb->ab", U[S] * loop.gain[S, None], R[S])
        g = scipy.linalg.eigvals(-loop.A0[frame], F)
        out.append(g[np.isfinite(g) & (np.abs(g.imag) < 1e-9) & (g.real > 0)].real)
    return np.sort(np.concatenate(out))


def test_lower_critical_gain_is_the_delay_independent_real_crossing(task_loop):
    """The loop is stabilised where its last drift mode (a real root of a one-sided loop,
    analysis.drift) crosses lambda = 0: a root of the static one-sided problem, the same at
    every delay (at 20 ms an oscillation is unstable before it: no stable gain there)."""
    g = _one_sided_static_gains(task_loop, FRAME)
    cg = critical_gains(task_loop, FRAME, [0.0, 0.005, 0.01])
    assert np.all(np.isfinite(cg.lower))
    np.testing.assert_allclose(cg.lower, cg.lower[0], rtol=1e-5)
    assert np.min(np.abs(g - cg.lower[0])) < 1e-4 * cg.lower[0]
    for t in cg.delay:
        assert abscissa(task_loop, FRAME, 0.99 * cg.lower[0], t) > 0
        assert abscissa(task_loop, FRAME, 1.01 * cg.lower[0], t) < 0


def test_upper_critical_gain_is_an_imaginary_root_and_falls_with_delay(task_loop):
    cg = critical_gains(task_loop, FRAME, [0.0, 0.005, 0.0075, 0.01])
    assert cg.upper[0] == np.inf  # no delay: a larger gain only stiffens
    finite = cg.upper[1:]
    assert np.all(np.isfinite(finite)) and np.all(np.diff(finite) < 0)
    assert np.all(cg.upper_frequency[1:] > 0)
    for t, g, w in zip(cg.delay[1:], finite, cg.upper_frequency[1:]):
        system = task_loop.system(FRAME, gain_scale=g, delay=t)
        # The characteristic matrix at the purely imaginary lambda = i w is singular.
        assert system.residuals([1j * w])[0] < 1e-7
        assert abscissa(task_loop, FRAME, 0.98 * g, t) < 0 < abscissa(task_loop, FRAME, 1.02 * g, t)


def test_a_long_delay_leaves_no_stable_gain(task_loop):
    cg = critical_gains(task_loop, FRAME, [0.1])
    assert np.isnan(cg.lower[0]) and np.isnan(cg.upper[0])
    # Before the real root crosses, an oscillatory one is already unstable: no crossing,
    # and every gain of a fine scan is unstable.
    assert crossings(task_loop, FRAME, 0.1) == []
    scan = abscissa_map(task_loop, FRAME, np.linspace(0.0, 2000.0, 81), [0.1])
    assert np.all(scan > 0)


def test_abscissa_map_cells_are_the_single_abscissas(task_loop):
    gains, delays = [0.0, 200.0, 500.0], [0.0, 0.02]
    M = abscissa_map(task_loop, FRAME, gains, delays)
    assert M.shape == (3, 2)
    for i, g in enumerate(gains):
        for j, t in enumerate(delays):
            assert M[i, j] == abscissa(task_loop, FRAME, g, t)
    assert M[0, 0] == M[0, 1]  # no gain: the delay is irrelevant


@pytest.mark.parametrize("bad", [[-1.0], [np.nan], [np.inf], []])
def test_bad_gains_and_delays_of_maps_are_input_errors(task_loop, bad):
    with pytest.raises(InputError, match="gains must be"):
        abscissa_map(task_loop, FRAME, bad, [0.02])
    with pytest.raises(InputError, match="delays must be"):
        abscissa_map(task_loop, FRAME, [1.0], bad)
    with pytest.raises(InputError):
        critical_gains(task_loop, FRAME, bad)


def test_least_coactivation_without_reflex_meets_kelvin_tait_chetaev(trunk48):
    """Printed eq. 5 with Bergmark stiffness: symmetric q-form stiffness and positive damping,
    so max Re eig(A) < 0 iff H > 0, and the least stiffness margin is 0."""
    stiff = StiffnessModel.paper("bergmark", 10.0)
    res = least_coactivation(trunk48, [0.0, 0.0, 0.0], reflex_gains(trunk48), 0.02, stiffness=stiff)
    assert res.outcome == "found"
    assert res.plain_abscissa > 0 and res.abscissa <= 0
    assert -0.1 <= res.energy_margin_failing < res.energy_margin <= 0.1


def test_a_reflex_lowers_the_least_coactivation_and_the_bracket_is_honest(trunk48):
    stiff = StiffnessModel.paper("bergmark", 10.0)
    q = np.zeros(3)
    without = least_coactivation(trunk48, q, reflex_gains(trunk48), 0.02, stiffness=stiff)
    reflex = reflex_gains(trunk48, gain=300.0)
    with_reflex = least_coactivation(trunk48, q, reflex, 0.02, stiffness=stiff)
    assert with_reflex.outcome == "found"
    assert np.sum(with_reflex.activation**2) < np.sum(without.activation**2)
    assert with_reflex.compression < without.compression
    assert with_reflex.energy_margin < 0  # the reflex supplies the missing stiffness
    frames = posture_frames(trunk48, q)
    delays = np.linspace(0.0, 0.02, 5)
    alpha = worst_abscissa(
        trunk48,
        frames,
        with_reflex.activation[None],
        reflex,
        delays,
        stiffness=stiff,
        rectification=0.5,
    )
    assert alpha == pytest.approx(with_reflex.abscissa, abs=1e-9) and alpha <= 0


def test_a_posture_the_plain_solution_already_stabilises_needs_no_coactivation(trunk48):
    q = ss.from_clinical_deg([30, 0, 0])
    res = least_coactivation(
        trunk48, q, reflex_gains(trunk48), 0.02, stiffness=StiffnessModel.paper("bergmark", 10.0)
    )
    assert res.outcome == "plain" and res.evaluations == 1
    np.testing.assert_array_equal(res.coactivation, 0.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(delay_margin=-0.01), "delay margin"),
        (dict(delay_margin=np.nan), "delay margin"),
        (dict(delay_margin=0.02, decay=-1.0), "decay"),
    ],
)
def test_bad_requirements_are_input_errors(trunk48, kwargs, match):
    with pytest.raises(InputError, match=match):
        least_coactivation(trunk48, np.zeros(3), reflex_gains(trunk48), **kwargs)


def test_posture_map_cells_are_the_least_coactivation_at_each_posture(trunk48):
    from spinestab.analysis.postures import OUTCOMES, posture_map
    from spinestab.conventions import from_clinical

    stiff = StiffnessModel.paper("bergmark", 10.0)
    reflex = reflex_gains(trunk48, gain=300.0)
    fl, lb = np.deg2rad([0.0, 30.0]), np.deg2rad([10.0])
    pm = posture_map(trunk48, fl, lb, reflex, 0.02, stiffness=stiff)
    assert pm.open_outcome.shape == (2, 1)
    for i, f in enumerate(fl):
        q = from_clinical([f, lb[0], 0.0])
        for rx, outcome, sum_sq, comp in (
            (reflex_gains(trunk48), pm.open_outcome, pm.open_sum_sq, pm.open_compression),
            (reflex, pm.reflex_outcome, pm.reflex_sum_sq, pm.reflex_compression),
        ):
            res = least_coactivation(trunk48, q, rx, 0.02, stiffness=stiff)
            assert OUTCOMES[outcome[i, 0]] == res.outcome
            assert sum_sq[i, 0] == pytest.approx(np.sum(res.activation**2), rel=1e-9)
            assert comp[i, 0] == pytest.approx(res.compression, rel=1e-9)
    # Upright with a bend needs co-activation without the reflex, less with it; at 30 deg of
    # flexion the plain solution is already stable.
    assert pm.reflex_sum_sq[0, 0] < pm.open_sum_sq[0, 0]
    assert OUTCOMES[pm.open_outcome[1, 0]] == "plain"
    assert pm.open_sum_sq[1, 0] == pytest.approx(pm.plain_sum_sq[1, 0])


class _Solve:
    """A certified recruitment of one frame as the LMI reports it: OPTIMAL up to the
    reachable margin ``reach``, INFEASIBLE (with ``best_margin``) above it, NOT_CONVERGED at
    the margins in ``stalls`` (a predicate); the requirement's abscissa falls linearly with
    the margin and reaches ``-decay`` at ``needed``."""

    def __init__(self, reach, needed, stalls):
        self.reach, self.needed, self.stalls, self.calls = reach, needed, stalls, []

    def __call__(self, mu):
        from types import SimpleNamespace

        from spinestab.status import Status

        self.calls.append(mu)
        if self.stalls(mu):
            status = Status.NOT_CONVERGED
        else:
            status = Status.OPTIMAL if mu <= self.reach else Status.INFEASIBLE
        return SimpleNamespace(status=np.array([status]), best_margin=np.array([self.reach]), mu=mu)

    def alpha(self, res):
        return -1.0 + (self.needed - res.mu)  # -decay (1) at needed


def _bisect(solver, **kw):
    from spinestab.analysis.coactivation import bisect_margin

    return bisect_margin(
        solver,
        solver.alpha,
        mu_lo=-5.0,
        decay=1.0,
        margin_tol=0.01,
        max_evaluations=100,
        evaluations=lambda: len(solver.calls),
        **kw,
    )


def test_bisection_finds_the_least_margin_of_a_certified_solver():
    out = _bisect(_Solve(reach=40.0, needed=12.0, stalls=lambda mu: False))
    assert out.outcome == "found"
    assert 12.0 <= out.margin <= 12.01 and 11.99 <= out.margin_failing < 12.0


def test_a_reachable_margin_never_certified_is_not_converged_not_unreachable():
    """The upper end's solves all stop short (the largest reachable margin stays unknown):
    before, the bracket took that as a failing upper end and said "unreachable"."""
    out = _bisect(_Solve(reach=40.0, needed=12.0, stalls=lambda mu: mu > 20.0))
    assert out.outcome == "not_converged"
    assert np.isnan(out.margin) and out.solution is None and out.margin_failing == -5.0


def test_an_unsolved_probe_inside_the_bracket_is_not_recorded_as_failing():
    solver = _Solve(reach=40.0, needed=12.0, stalls=lambda mu: 9.0 < mu < 12.0)
    out = _bisect(solver)
    assert sum(9.0 < mu < 12.0 for mu in solver.calls) >= 3  # the bracket met the stalls
    assert out.outcome == "found" and 12.0 <= out.margin <= 12.01
    # The largest margin certified to fail is below the stalled ones.
    assert out.margin_failing <= 9.0


def test_a_requirement_beyond_the_certified_reach_is_unreachable():
    out = _bisect(_Solve(reach=40.0, needed=50.0, stalls=lambda mu: False))
    assert out.outcome == "unreachable" and out.margin < 40.0
