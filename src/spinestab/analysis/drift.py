"""Drift modes of the rectified reflex loop: monotone modes, which stretch one side only.

The spindle reflex is rectified (eq. 3: no response while a muscle is shorter than
desired). Its delayed feedback is a sum of rank-one channels, one per muscle: the
acceleration ``u_i max(v_i . x_q(t - tau_i), 0)`` with ``v_i`` the muscle's length change
per unit of the delayed coordinates ``x_q`` (its stretch row, ``dL_i/dq``) and ``u_i`` the
acceleration per unit stretch at the full slope (gain, branch factor, force per activation,
moment arm, inverse inertia). In a monotone mode ``x(t) = v exp(lambda t)`` (lambda real)
the delayed stretch ``v_i . v_q exp(lambda (t - tau_i))`` keeps its sign, so along it the
rectified loop is exactly linear: the muscles with ``v_i . v_q > 0`` feed back at the full
slope, the others not at all. A real root of the rectified loop is therefore a real root
of a *one-sided* loop (full slope on a set S of channels, none on the others) whose own
mode stretches exactly S. The loop of :mod:`spinestab.analysis.loop` takes one slope
``rho`` for every muscle; with ``rho = 0.5`` its static stiffness is the mean of the two
sides', which can call a drifting posture stable (docs/delay-stability.md, §1).

Method: from the sets that both signs of the open loop's weakest static directions (and of
any directions given) stretch, each set's largest real root above a floor is found on the
real axis, where
``Delta_S(lambda) = lambda I - A0 - sum_{i in S} exp(-lambda tau_i) E_i`` is real: the sign
of ``det Delta_S`` on a grid from the floor to twice the root bound
``|lambda| <= ||A0|| + sum_k ||B_k|| exp(-floor tau_k)`` (``B_k`` the set's blocks summed by
delay), geometric in the distance from the floor, the last sign change refined by Brent's
method. The root's mode (the null vector of ``Delta_S``) gives the set it
stretches; where that is S (either sign of the mode) the root is a drift mode of the
rectified loop, else the search goes on from the mode's own set (at most
:data:`MAX_SWITCHES` times). The largest self-consistent root is the drift abscissa.
Two roots within one grid cell (closer than about 12 % of their distance from the floor)
change no sign there: the grid's local minima of ``|det Delta_S|`` above the last sign
change are searched for a sign change at the dip (Brent's bounded minimisation), which
finds such a pair and a double root (a dip that touches zero). Limits: a pair whose dip
the grid does not show as a local minimum (next to a sign change, or at the grid's ends)
and sets that no start leads to are not searched (the weakest directions and the modes'
own sets cover the trunk's sagittal and coupled drifts).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, minimize_scalar

from spinestab.errors import InputError

#: Points of the real-axis grid on which the sign of ``det Delta_S`` is scanned.
GRID_POINTS = 160
#: Times the search moves on to the set a root's mode stretches, per start.
MAX_SWITCHES = 8
#: A channel whose stretch is below this share of the largest counts as on the boundary
#: (neither side) when a mode's set is compared with the set it came from.
NEUTRAL_SHARE = 1e-9


@dataclass(frozen=True)
class Channels:
    """The rectified delayed feedback of a loop at one frame, c channels (muscles).

    A0 : (d, d) the instantaneous state matrix; acceleration : (c, p) ``u_i``, the rate of
    change of state rows ``d - p ..`` (the velocities) per unit stretch at the full slope;
    stretch : (c, p) ``v_i``, the stretch per unit of the first p state components (the
    delayed coordinates); delay : (c,) [s], >= 0.
    """

    A0: np.ndarray
    acceleration: np.ndarray
    stretch: np.ndarray
    delay: np.ndarray

    def __post_init__(self):
        A0 = np.asarray(self.A0, dtype=float)
        u = np.asarray(self.acceleration, dtype=float)
        v = np.asarray(self.stretch, dtype=float)
        tau = np.asarray(self.delay, dtype=float).reshape(-1)
        d, p = A0.shape[0], v.shape[1] if v.ndim == 2 else -1
        if A0.shape != (d, d) or 2 * p != d or u.shape != v.shape or tau.shape != (v.shape[0],):
            raise InputError(
                f"drift channels: need A0 (2p, 2p), acceleration and stretch (c, p), delay "
                f"(c,); got {A0.shape}, {u.shape}, {v.shape}, {tau.shape}"
            )
        if not (np.all(np.isfinite(A0)) and np.all(np.isfinite(u)) and np.all(np.isfinite(v))):
            raise InputError("drift channels: the matrices must be finite")
        if np.any(~np.isfinite(tau) | (tau < 0)):
            raise InputError(f"drift channels: delays must be finite and >= 0 s, got {tau}")
        for name, value in (("A0", A0), ("acceleration", u), ("stretch", v), ("delay", tau)):
            object.__setattr__(self, name, value)

    @property
    def coordinates(self) -> int:
        """p, the number of delayed coordinates."""
        return self.stretch.shape[1]

    def one_sided(self, on: np.ndarray) -> OneSided:
        """The one-sided loop of the channels ``on`` (c,) bool: their blocks summed by
        delay."""
        taus, group = np.unique(self.delay[on], return_inverse=True)
        p = self.coordinates
        blocks = np.zeros((taus.size, p, p))
        np.add.at(blocks, group, self.acceleration[on][:, :, None] * self.stretch[on][:, None, :])
        return OneSided(A0=self.A0, blocks=blocks, delays=taus)


@dataclass(frozen=True)
class OneSided:
    """A one-sided loop: ``x' = A0 x + sum_k [0; B_k x_q(t - tau_k)]``."""

    A0: np.ndarray
    blocks: np.ndarray  # (K, p, p)
    delays: np.ndarray  # (K,)

    def characteristic(self, lam: np.ndarray) -> np.ndarray:
        """``Delta(lambda)`` at real ``lam`` (r,), (r, d, d)."""
        lam = np.atleast_1d(np.asarray(lam, dtype=float))
        p = self.blocks.shape[1] if self.blocks.size else self.A0.shape[0] // 2
        D = lam[:, None, None] * np.eye(2 * p) - self.A0
        if self.delays.size:
            e = np.exp(-lam[:, None] * self.delays[None, :])  # (r, K)
            D[:, p:, :p] -= (e @ self.blocks.reshape(self.delays.size, p * p)).reshape(-1, p, p)
        return D

    def bound(self, floor: float) -> float:
        """A bound on ``|lambda|`` of the roots with real part >= ``floor``:
        ``||A0|| + sum_k ||B_k|| exp(-floor tau_k)`` (Frobenius norms, which bound the
        spectral ones)."""
        norms = np.sqrt(np.einsum("kab,kab->k", self.blocks, self.blocks))
        return float(
            np.sqrt(np.einsum("ab,ab->", self.A0, self.A0))
            + np.sum(norms * np.exp(-min(floor, 0.0) * self.delays))
        )


@dataclass(frozen=True)
class DriftMode:
    """A monotone mode of the rectified loop: ``x(t) = mode exp(rate t)``.

    rate : the real root [1/s]; mode : (d,) unit null vector, oriented so that it stretches
    ``stretched``; stretched : (c,) bool, the channels it stretches (full slope).
    """

    rate: float
    mode: np.ndarray
    stretched: np.ndarray


def _largest_real_root(loop: OneSided, floor: float) -> float | None:
    """The largest real root of ``loop`` above ``floor``, or None: the last sign change of
    ``det Delta`` on a grid from the floor to the root bound, geometric in the distance from
    the floor (fine where the trunk's drift roots lie, within tens of 1/s of it), refined
    by Brent's method."""
    span = max(loop.bound(floor), abs(floor)) + 1.0
    grid = floor + np.concatenate([[0.0], np.geomspace(1e-6 * span, 2.0 * span, GRID_POINTS)])
    sign, logabs = np.linalg.slogdet(loop.characteristic(grid))
    change = np.flatnonzero(sign[:-1] * sign[1:] < 0)

    def det(x: float) -> float:
        s, logabs = np.linalg.slogdet(loop.characteristic(np.array([x]))[0])
        return float(s * np.exp(min(logabs, 700.0))) if np.isfinite(logabs) else 0.0

    # Two roots within one cell change no sign on the grid, but |det| dips between them:
    # the grid's local minima of |det| above the last sign change, from the top, are
    # searched for a sign change at the dip (a close pair of real roots, or a double one
    # where the dip touches zero). A dip without one (a complex pair near the axis) is
    # passed over.
    last = int(change[-1]) if change.size else -1
    first = max(last + 1, 1)  # the dips j in [first, size - 2], from the top
    mid, below, above = slice(first, -1), slice(first - 1, -2), slice(first + 1, None)
    dips = (
        (sign[mid] != 0)
        & (sign[below] == sign[mid])
        & (sign[above] == sign[mid])
        & (logabs[mid] < logabs[below])
        & (logabs[mid] <= logabs[above])
    )
    for j in first + np.flatnonzero(dips)[::-1]:
        s0 = sign[j]
        lo, hi = float(grid[j - 1]), float(grid[j + 1])
        dip = minimize_scalar(
            lambda x, s0=s0: s0 * det(x),
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-12 * max(1.0, abs(hi))},
        )
        if dip.fun < 0.0:  # the larger root of the pair, between the dip and the cell's top
            return float(brentq(det, float(dip.x), hi, xtol=1e-12, rtol=1e-12))
        if dip.fun == 0.0:
            return float(dip.x)
    if change.size == 0:
        zero = np.flatnonzero(sign == 0)  # a root exactly on a grid point
        return float(grid[zero[-1]]) if zero.size else None
    i = int(change[-1])
    return float(brentq(det, grid[i], grid[i + 1], xtol=1e-12, rtol=1e-12))


def _mode(loop: OneSided, rate: float) -> np.ndarray:
    _, _, vh = np.linalg.svd(loop.characteristic(np.array([rate]))[0])
    return vh[-1]


def _sides(ch: Channels, mode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The channels the mode stretches, and those on the boundary (neither side)."""
    s = ch.stretch @ mode[: ch.coordinates]
    scale = np.abs(s).max(initial=0.0)
    neutral = np.abs(s) <= NEUTRAL_SHARE * scale if scale > 0 else np.ones(s.size, dtype=bool)
    return (s > 0) & ~neutral, neutral


#: Weakest directions of the open loop's static stiffness that start the search.
START_DIRECTIONS = 4


def _start_directions(ch: Channels) -> list[np.ndarray]:
    """The eigenvectors of the symmetric part of the open loop's restoring matrix
    ``-A0[velocities, coordinates]`` with the smallest eigenvalues (the directions gravity
    tips the trunk or chain along), at most :data:`START_DIRECTIONS`."""
    p = ch.coordinates
    K = -ch.A0[p:, :p]
    _, U = np.linalg.eigh(0.5 * (K + K.T))
    return [U[:, j] for j in range(min(p, START_DIRECTIONS))]


def drift_modes(ch: Channels, *, floor: float = 0.0, directions=None) -> list[DriftMode]:
    """The self-consistent drift modes above ``floor`` [1/s] found from both signs of the
    start directions (:func:`_start_directions`) and of ``directions`` (k, p) (module
    docstring), largest first; each set of stretched channels once."""
    starts = [v * s for v in _start_directions(ch) for s in (1.0, -1.0)]
    if directions is not None:
        starts += [np.asarray(v, dtype=float) * s for v in directions for s in (1.0, -1.0)]
    found: dict[bytes, DriftMode] = {}
    tried: set[bytes] = set()
    for v0 in starts:
        on = ch.stretch @ v0 > 0
        for _ in range(MAX_SWITCHES + 1):
            key = on.tobytes()
            if key in tried:
                break
            tried.add(key)
            one_sided = ch.one_sided(on)
            rate = _largest_real_root(one_sided, floor)
            if rate is None:
                break
            mode = _mode(one_sided, rate)
            best = None
            for sign in (1.0, -1.0):
                stretched, neutral = _sides(ch, sign * mode)
                mismatch = int(np.count_nonzero((stretched != on) & ~neutral))
                if best is None or mismatch < best[0]:
                    best = (mismatch, sign, stretched)
            assert best is not None
            mismatch, sign, stretched = best
            if mismatch == 0:
                found[key] = DriftMode(rate=rate, mode=sign * mode, stretched=on.copy())
                break
            on = stretched
    return sorted(found.values(), key=lambda m: -m.rate)


def drift_abscissa(ch: Channels, *, floor: float = 0.0, directions=None) -> float:
    """The largest rate of :func:`drift_modes` above ``floor``, or ``floor`` when there is
    none (a continuous function of the loop's gains at and above the floor). [1/s]"""
    modes = drift_modes(ch, floor=floor, directions=directions)
    return modes[0].rate if modes else float(floor)
