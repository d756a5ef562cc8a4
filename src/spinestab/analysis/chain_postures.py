"""Stability of the lumbar chain over static postures: the flexion x lateral-bend maps of
:mod:`spinestab.analysis.postures` for the chain.

At each posture (clinical trunk flexion and right lateral bend, no axial rotation, held
still) the trunk angles are shared among the levels by the source's lumbar rhythm
(``q = C r``, in both kinematic modes, as in chain scenarios) and the least co-activation
of :func:`spinestab.analysis.chain_coactivation.chain_least_coactivation` is found without
the reflex (gain 0: the open loop, the energy criterion at rest) and with it for the delay
margin; the maps are a :class:`~spinestab.analysis.postures.PostureMap` (its compressions
are those of L5-S1) with the compression of every level beside it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from spinestab.analysis.chain_coactivation import chain_least_coactivation
from spinestab.analysis.loop import DEFAULT_RECTIFICATION
from spinestab.analysis.postures import PostureMap, checked_angles, posture_grid
from spinestab.forward.reflex import ReflexGains
from spinestab.mechanics.chain import N_LEVELS, ChainModel, mode_matrix


@dataclass(frozen=True)
class ChainPostureMap:
    """The chain's posture maps.

    maps : :class:`~spinestab.analysis.postures.PostureMap` (compressions at L5-S1);
    open_compression, reflex_compression : (F, L, 5) every level's compression of the least
    co-activated recruitment without and with the reflex (NaN unless it meets the
    requirement) [N]; plain_compression : (F, L, 5) the plain recruitment's [N].
    """

    maps: PostureMap
    open_compression: np.ndarray
    reflex_compression: np.ndarray
    plain_compression: np.ndarray


def chain_posture_map(
    model: ChainModel,
    flexion,
    lateral_bend,
    reflex: ReflexGains,
    delay_margin: float,
    *,
    bergmark_q: float = 10.0,
    mode: str = "independent",
    rectification: float = DEFAULT_RECTIFICATION,
    decay: float = 0.0,
    progress: Callable[[int, int], object] | None = None,
) -> ChainPostureMap:
    """The maps of :class:`ChainPostureMap` (trunk angles clinical, in rad: flexion forward
    positive, lateral bend to the right positive); ``progress(done, total)`` is told after
    each posture."""
    fl, lb = checked_angles(flexion, lateral_bend)
    C = mode_matrix(model, "rhythm")
    off = replace(reflex, gain=np.zeros_like(reflex.gain))
    levels = {k: np.full((fl.size, lb.size, N_LEVELS), np.nan) for k in ("open", "reflex", "plain")}

    def least(i, j, q, with_reflex):
        res = chain_least_coactivation(
            model,
            C @ q,
            reflex if with_reflex else off,
            delay_margin if with_reflex else 0.0,
            bergmark_q=bergmark_q,
            mode=mode,
            decay=decay,
            rectification=rectification,
        )
        side = "reflex" if with_reflex else "open"
        if res.meets:
            levels[side][i, j] = res.compression
        if res.outcome != "infeasible":
            levels["plain"][i, j] = res.plain_compression
        return res, float(res.compression[0]), float(res.plain_compression[0])

    maps = posture_grid(fl, lb, delay_margin, least, progress)
    return ChainPostureMap(
        maps=maps,
        open_compression=levels["open"],
        reflex_compression=levels["reflex"],
        plain_compression=levels["plain"],
    )
