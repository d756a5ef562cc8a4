"""Gain-delay maps of the delayed reflex loop: rightmost root, critical gains.

Gains are multipliers of the loop's per-muscle gain pattern (build the loop with
``reflex_gains(model, gain=1.0)`` to read them as the spindle gain g of eq. 3, or with a
group pattern to scale it); delays are one common delay for every muscle [s].

The rightmost root's real part ``alpha(g)`` is continuous in the gain, so a change of sign
between two gains of a grid brackets a crossing, which Brent's method
(:func:`scipy.optimize.brentq`) then locates. On the trunk the open loop near upright is
unstable (gravity beats the intrinsic stiffness), so a reflex gain first *stabilises* the
loop (the lower critical gain, where the length feedback supplies the missing stiffness,
the last drift mode of the rectified loop stopped: :mod:`spinestab.analysis.drift`) and,
with a delay, a larger gain destabilises it again
(the upper critical gain, an oscillatory crossing): the stable gains form an interval that
shrinks as the delay grows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.optimize import brentq

from spinestab.analysis.drift import DriftMode, drift_modes
from spinestab.analysis.spectrum import DEFAULT_NODES, DelaySystem, rightmost_roots
from spinestab.errors import InputError

#: Default gain grid of the critical-gain search: 0 and 1..10^4 log-spaced. [-]
DEFAULT_GAIN_GRID = np.concatenate([[0.0], np.geomspace(1.0, 1e4, 80)])


class Loop(Protocol):
    """A linearised reflex loop: the delay system at a frame for a gain multiplier and a
    common delay (:class:`spinestab.analysis.loop.DelayedLoop`,
    :class:`spinestab.analysis.chain_loop.ChainDelayedLoop`)."""

    def system(self, frame: int, *, gain_scale: float = 1.0, delay=None) -> DelaySystem: ...


def rightmost_mode(
    loop: Loop, frame: int, gain: float, delay: float, *, nodes: int = DEFAULT_NODES
) -> tuple[complex, DriftMode | None]:
    """The rightmost root of the rectified loop at ``gain`` (multiplier) and common
    ``delay`` [1/s]: that of the loop with the rectifier's slope rho (the oscillations), or
    a drift mode to the right of it (:mod:`spinestab.analysis.drift`, a real root; then
    returned too) where the loop provides its rank-one channels (``drift_channels``)."""
    root = rightmost_roots(
        loop.system(frame, gain_scale=gain, delay=delay), count=1, nodes=nodes
    ).rightmost
    channels = getattr(loop, "drift_channels", None)
    if channels is None:
        return root, None
    modes = drift_modes(channels(frame, gain_scale=gain, delay=delay), floor=root.real)
    if modes and modes[0].rate > root.real:
        return complex(modes[0].rate), modes[0]
    return root, None


def rightmost(
    loop: Loop, frame: int, gain: float, delay: float, *, nodes: int = DEFAULT_NODES
) -> complex:
    """The rightmost root of :func:`rightmost_mode`. [1/s]"""
    return rightmost_mode(loop, frame, gain, delay, nodes=nodes)[0]


def abscissa(
    loop: Loop, frame: int, gain: float, delay: float, *, nodes: int = DEFAULT_NODES
) -> float:
    """Real part of :func:`rightmost` at ``gain`` (multiplier) and common ``delay``. [1/s]"""
    return rightmost(loop, frame, gain, delay, nodes=nodes).real


def _checked(name: str, values, unit: str) -> np.ndarray:
    v = np.atleast_1d(np.asarray(values, dtype=float))
    if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise InputError(
            f"{name} must be a non-empty list of finite values >= 0 {unit}, got {v.tolist()}"
        )
    return v


def abscissa_map(
    loop: Loop,
    frame: int,
    gains,
    delays,
    *,
    nodes: int = DEFAULT_NODES,
) -> np.ndarray:
    """Rightmost root's real part over ``gains`` x ``delays``, shape (len(gains), len(delays)).

    One core: a cell costs about 1.4 ms (a 50 x 50 map about 3.5 s); threads do not help
    (the per-cell Python work holds the GIL).
    """
    g = _checked("gains", gains, "")
    tau = _checked("delays", delays, "s")
    return np.array([[abscissa(loop, frame, gi, t, nodes=nodes) for t in tau] for gi in g])


@dataclass(frozen=True)
class Crossing:
    """A gain where the rightmost root crosses the imaginary axis.

    gain : the multiplier [-]; stabilising : True when the loop is stable just above it;
    frequency : |Im| of the rightmost root at the crossing [rad/s] (0: a real root).
    """

    gain: float
    stabilising: bool
    frequency: float


def crossings(
    loop: Loop,
    frame: int,
    delay: float,
    *,
    gains=DEFAULT_GAIN_GRID,
    nodes: int = DEFAULT_NODES,
    xtol: float = 1e-6,
) -> list[Crossing]:
    """Every sign change of the rightmost root's real part along the gain grid, located by
    Brent's method to ``xtol`` relative."""
    g = np.unique(_checked("gains", gains, ""))
    tau = float(_checked("delay", delay, "s")[0])
    alpha = np.array([abscissa(loop, frame, gi, tau, nodes=nodes) for gi in g])
    out = []
    for i in np.flatnonzero(np.sign(alpha[:-1]) != np.sign(alpha[1:])):
        lo, hi = g[i], g[i + 1]
        if alpha[i] == 0.0:
            root = lo
        elif alpha[i + 1] == 0.0:
            root = hi
        else:
            root = brentq(
                lambda x: abscissa(loop, frame, x, tau, nodes=nodes), lo, hi, xtol=xtol * hi
            )
        r = rightmost(loop, frame, root, tau, nodes=nodes)
        out.append(Crossing(float(root), bool(alpha[i + 1] < alpha[i]), abs(r.imag)))
    return out


@dataclass(frozen=True)
class CriticalGains:
    """The stable gain interval at each delay: stable for ``lower < gain < upper``.

    delay : (n,) [s]; lower : (n,) the smallest stabilising crossing (0 when the open loop is
    stable, NaN when no gain of the grid stabilises); upper : (n,) the first destabilising
    crossing above ``lower`` (inf when the loop stays stable up to the grid's end, NaN when
    never stable); upper_frequency : (n,) |Im lambda| there [rad/s].
    """

    delay: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    upper_frequency: np.ndarray


def critical_gains(
    loop: Loop,
    frame: int,
    delays,
    *,
    gains=DEFAULT_GAIN_GRID,
    nodes: int = DEFAULT_NODES,
) -> CriticalGains:
    """Critical gains against delay at ``frame`` (see :class:`CriticalGains`)."""
    tau = _checked("delays", delays, "s")
    g = np.unique(_checked("gains", gains, ""))
    lower = np.full(tau.size, np.nan)
    upper = np.full(tau.size, np.nan)
    freq = np.full(tau.size, np.nan)
    for j, t in enumerate(tau):
        cs = crossings(loop, frame, t, gains=g, nodes=nodes)
        stable_at_start = abscissa(loop, frame, g[0], t, nodes=nodes) < 0
        if stable_at_start:
            lo = g[0]
        else:
            up = [c for c in cs if c.stabilising]
            if not up:
                continue
            lo = up[0].gain
        lower[j] = lo
        down = [c for c in cs if not c.stabilising and c.gain > lo]
        if down:
            upper[j], freq[j] = down[0].gain, down[0].frequency
        else:
            upper[j] = np.inf
    return CriticalGains(delay=tau, lower=lower, upper=upper, upper_frequency=freq)
