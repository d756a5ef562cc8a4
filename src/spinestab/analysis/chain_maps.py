"""Gain-delay stability maps of the lumbar chain's delayed reflex loop, with the level at
which the rightmost mode lives.

The map is that of :mod:`spinestab.analysis.maps` (gains multiply the loop's per-fascicle
gain pattern, one common delay; critical gains by sign changes on a gain grid and Brent's
method) applied to :class:`spinestab.analysis.chain_loop.ChainDelayedLoop`; each cell also
keeps the rightmost root's mode shares per level (``ChainDelayedLoop.level_shares``), and
the critical gains keep the shares of the mode that crosses.

:func:`upright_loop` builds the loop of the posture studied in ``docs/multilevel.md``:
upright standing with the min sum a^2 recruitment of the mode, optionally raised by the
least stabilising uniform floor of
:func:`spinestab.optimize.chain_stability.minimum_stabilising_coactivation`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from spinestab.analysis.chain_loop import ChainDelayedLoop, chain_delayed_loop
from spinestab.analysis.maps import (
    DEFAULT_GAIN_GRID,
    CriticalGains,
    _checked,
    critical_gains,
    rightmost_mode,
)
from spinestab.analysis.spectrum import DEFAULT_NODES
from spinestab.errors import InputError
from spinestab.forward.reflex import ReflexGains
from spinestab.mechanics.chain import N_CHAIN_DOF, N_LEVELS, ChainModel
from spinestab.optimize.chain_stability import minimum_stabilising_coactivation
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.status import Status


@dataclass(frozen=True)
class UprightLoop:
    """The chain's loop at upright standing.

    loop : ChainDelayedLoop (one frame); floor : the uniform activation floor used (0:
    the plain min sum a^2 recruitment) [-]; sum_sq : sum a^2 of the recruitment [-];
    compression : (5,) disc compression at each level, independent-level loads [N].
    """

    loop: ChainDelayedLoop
    floor: float
    sum_sq: float
    compression: np.ndarray


def upright_loop(
    model: ChainModel,
    reflex: ReflexGains,
    *,
    mode: str = "independent",
    bergmark_q: float = 10.0,
    floor: bool = False,
) -> UprightLoop:
    """The loop at upright standing (module docstring); ``floor`` adds the least uniform
    co-activation that makes the mode's potential Hessian positive semidefinite."""
    q = np.zeros((1, N_CHAIN_DOF))
    if floor:
        co = minimum_stabilising_coactivation(model, q[0], bergmark_q=bergmark_q, mode=mode)
        if co.result is None:
            raise InputError(f"no uniform activation floor stabilises the upright chain ({mode})")
        res, c = co.result, float(co.coactivation)
    else:
        res, c = chain_static_optimization(model, q, mode=mode), 0.0
    if res.status[0] != Status.OPTIMAL:
        raise InputError(f"the upright recruitment is not optimal ({mode}): {res.status[0]}")
    loop = chain_delayed_loop(model, q, res.activation, reflex, bergmark_q=bergmark_q, mode=mode)
    return UprightLoop(
        loop=loop,
        floor=c,
        sum_sq=float(np.sum(res.activation**2)),
        compression=np.array(res.loads.compression[0]),
    )


@dataclass(frozen=True)
class ChainStabilityMap:
    """The rightmost root over gains x delays, and the critical gains, at one frame.

    gains : (G,) multipliers [-]; delays : (T,) [s]; abscissa : (G, T) real part of the
    rightmost root [1/s]; frequency : (G, T) its |Im| [rad/s]; shares : (G, T, 5) its mode's
    share per level; critical : CriticalGains at ``critical_delays``; upper_shares : (T', 5)
    the shares of the mode at each upper critical gain (NaN where there is none);
    seconds_per_cell : process time per map cell [s].
    """

    gains: np.ndarray
    delays: np.ndarray
    abscissa: np.ndarray
    frequency: np.ndarray
    shares: np.ndarray
    critical: CriticalGains
    upper_shares: np.ndarray
    seconds_per_cell: float


def _root_and_shares(loop, frame, gain, delay, nodes) -> tuple[complex, np.ndarray]:
    """The rectified loop's rightmost root (:func:`~spinestab.analysis.maps.rightmost_mode`)
    and its mode's level shares."""
    root, drift = rightmost_mode(loop, frame, gain, delay, nodes=nodes)
    if drift is not None:
        return root, loop.mode_shares(drift.mode[: loop.dimension])
    return root, loop.level_shares(frame, root, loop.system(frame, gain_scale=gain, delay=delay))


def chain_stability_map(
    loop: ChainDelayedLoop,
    frame: int,
    gains,
    delays,
    *,
    critical_delays=None,
    critical_grid=DEFAULT_GAIN_GRID,
    nodes: int = DEFAULT_NODES,
    progress: Callable[[int, int], object] | None = None,
) -> ChainStabilityMap:
    """The map of ``loop`` at ``frame`` (module docstring); critical gains at
    ``critical_delays`` (default ``delays``) on the gain grid ``critical_grid``;
    ``progress(done, total)`` is told after every gain of the map and at the end."""
    g = _checked("gains", gains, "")
    tau = _checked("delays", delays, "s")
    alpha = np.empty((g.size, tau.size))
    freq = np.empty_like(alpha)
    shares = np.empty((g.size, tau.size, N_LEVELS))
    t0 = time.process_time()
    for i, gi in enumerate(g):
        for j, t in enumerate(tau):
            root, shares[i, j] = _root_and_shares(loop, frame, gi, t, nodes)
            alpha[i, j], freq[i, j] = root.real, abs(root.imag)
        if progress is not None:
            progress(i + 1, g.size + 1)
    per_cell = (time.process_time() - t0) / alpha.size
    ct = tau if critical_delays is None else _checked("critical delays", critical_delays, "s")
    crit = critical_gains(loop, frame, ct, gains=critical_grid, nodes=nodes)
    upper = np.full((ct.size, N_LEVELS), np.nan)
    for j, (t, gu) in enumerate(zip(ct, crit.upper)):
        if np.isfinite(gu):
            upper[j] = _root_and_shares(loop, frame, gu, t, nodes)[1]
    if progress is not None:
        progress(g.size + 1, g.size + 1)
    return ChainStabilityMap(
        gains=g,
        delays=tau,
        abscissa=alpha,
        frequency=freq,
        shares=shares,
        critical=crit,
        upper_shares=upper,
        seconds_per_cell=per_cell,
    )
