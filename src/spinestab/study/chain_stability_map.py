"""``spinestab stability-map`` of a chain scenario: the delay-aware stability of the lumbar
chain along the scenario's motion, level by level.

At chosen times of the motion, the chain's closed loop with delayed spindle feedback is
linearised about the scenario's feed-forward solution with every velocity-dependent term
(:func:`spinestab.analysis.chain_motion.chain_motion_loop`; at a frame at rest it is the
rest loop of :mod:`spinestab.analysis.chain_loop`), mapped over reflex gain x common delay
(:func:`spinestab.analysis.chain_maps.chain_stability_map`: the rightmost root's real part
and the share of its mode at each level), its critical gains are located against delay,
and the rightmost roots at the scenario's own reflex are listed with their residuals and
level shares. The gain axis is that of the single-joint command
(:func:`spinestab.study.stability_map.gain_pattern`: the scenario's per-fascicle pattern
scaled by its largest gain, uniform without a ``[reflex]`` table). The feed-forward is the
chain's min sum a^2 recruitment of the scenario's mode, or its certified
stability-constrained one when ``[stability]`` is enabled. Files: ``docs/outputs.md``
(section ``stability-map``, chain scenarios); method and findings: ``docs/multilevel.md``.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinestab.analysis.chain_maps import ChainStabilityMap, chain_stability_map
from spinestab.analysis.chain_motion import chain_motion_loop
from spinestab.analysis.chain_postures import ChainPostureMap
from spinestab.analysis.loop import DEFAULT_RECTIFICATION
from spinestab.analysis.maps import CriticalGains
from spinestab.analysis.postures import PostureMap
from spinestab.analysis.spectrum import DEFAULT_NODES, Roots, rightmost_roots
from spinestab.forward.reflex import ReflexGains
from spinestab.mechanics.chain import LEVEL_KEYS, LEVELS, N_LEVELS
from spinestab.optimize.chain_lmi import ChainStabilityResult, chain_stability_optimization
from spinestab.optimize.chain_static import ChainStaticResult, chain_static_optimization
from spinestab.scenario.chain import ChainScenario, ChainTask
from spinestab.status import Status
from spinestab.study import stability_map
from spinestab.study.stability_map import frame_indices, gain_pattern

#: Values per axis of a chain map by default: a cell costs about 25 ms with independent
#: levels (the 270 x 270 collocation eigenvalue solve), 20 times a single-joint cell.
DEFAULT_CHAIN_RESOLUTION = 12


@dataclass(frozen=True)
class ChainMapStudy:
    """The chain's maps at each chosen frame.

    times : (k,) [s]; frames : (k,) frame indices; gains : (G,) the gain axis [-]; delays :
    (T,) [s]; abscissa : (k, G, T) the rightmost root's real part [1/s]; frequency : (k, G, T)
    its |Im| [rad/s]; shares : (k, G, T, 5) its mode's share per level (L5-S1 ... L1-L2);
    critical : :class:`CriticalGains` per frame; upper_shares : (k, T', 5) the shares of the
    mode crossing at each upper critical gain (NaN where there is none); roots :
    :class:`Roots` per frame at the scenario's reflex; root_shares : (k, r, 5) their shares;
    feedforward_status : (k,) the feed-forward's status at the frames; reflex : the gains of
    the scenario (or the uniform pattern); gain_axis : its largest gain (NaN without a
    ``[reflex]`` table); rectification : rho; bergmark_q : of the muscle stiffness; mode :
    the kinematic mode; stable_feedforward : whether the feed-forward is the certified
    stability-constrained one; seconds_per_cell : (k,) process time per map cell [s].
    """

    times: np.ndarray
    frames: np.ndarray
    gains: np.ndarray
    delays: np.ndarray
    abscissa: np.ndarray
    frequency: np.ndarray
    shares: np.ndarray
    critical: tuple[CriticalGains, ...]
    upper_shares: np.ndarray
    roots: tuple[Roots, ...]
    root_shares: np.ndarray
    feedforward_status: np.ndarray
    reflex: ReflexGains
    gain_axis: float
    rectification: float
    bergmark_q: float
    mode: str
    stable_feedforward: bool
    seconds_per_cell: np.ndarray

    @property
    def dominant_level(self) -> np.ndarray:
        """(k, G, T) index of the level with the largest share of each cell's mode."""
        return np.argmax(self.shares, axis=-1)


def chain_map_study(
    scenario: ChainScenario,
    task: ChainTask,
    *,
    times,
    gains,
    delays,
    critical_delays,
    rectification: float = DEFAULT_RECTIFICATION,
    nodes: int = DEFAULT_NODES,
    progress: Callable[[int, int], object] | None = None,
) -> ChainMapStudy:
    """The maps of the chain scenario's loop at the frames nearest to ``times`` [s]
    (module docstring); ``progress(done, total)`` is told after every gain of each map and
    after each frame's critical gains."""
    model, mode = task.model, scenario.chain.mode
    idx = frame_indices(task.motion.time, times)
    setup = task.forward
    unit, top = gain_pattern(model, None if setup is None else setup.reflex)
    bergmark_q = scenario.chain.bergmark_q
    # The recruitment of the chosen frames only (frames are independent).
    q, qd, qdd = task.q[idx], task.qd[idx], task.qdd[idx]
    ff: ChainStabilityResult | ChainStaticResult
    if scenario.stability.enabled:
        ff = chain_stability_optimization(
            model,
            q,
            qd,
            qdd,
            bergmark_q=bergmark_q,
            mode=mode,
            margin=scenario.stability.margin_Nm_per_rad,
        )
    else:
        ff = chain_static_optimization(model, q, qd, qdd, mode=mode)
    loop = chain_motion_loop(
        model,
        q,
        qd,
        qdd,
        ff.activation,
        unit,
        bergmark_q=bergmark_q,
        mode=mode,
        rectification=rectification,
    )
    own = 0.0 if not np.isfinite(top) else top
    maps: list[ChainStabilityMap] = []
    roots: list[Roots] = []
    root_shares = []
    for i in range(idx.size):

        def step(done, total, i=i):
            if progress is not None:
                progress(i * total + done, idx.size * total)

        maps.append(
            chain_stability_map(
                loop,
                i,
                gains,
                delays,
                critical_delays=critical_delays,
                nodes=nodes,
                progress=step,
            )  # fmt: skip
        )
        system = loop.system(i, gain_scale=own)
        r = rightmost_roots(system, count=6, nodes=nodes, check=True)
        roots.append(r)
        root_shares.append([loop.level_shares(i, lam, system) for lam in r.roots])
    return ChainMapStudy(
        times=task.motion.time[idx],
        frames=idx,
        gains=maps[0].gains,
        delays=maps[0].delays,
        abscissa=np.array([m.abscissa for m in maps]),
        frequency=np.array([m.frequency for m in maps]),
        shares=np.array([m.shares for m in maps]),
        critical=tuple(m.critical for m in maps),
        upper_shares=np.array([m.upper_shares for m in maps]),
        roots=tuple(roots),
        root_shares=np.array(root_shares).reshape(idx.size, -1, N_LEVELS),
        feedforward_status=np.asarray(ff.status),
        reflex=unit if setup is None or setup.reflex is None else setup.reflex,
        gain_axis=top,
        rectification=float(rectification),
        bergmark_q=float(bergmark_q),
        mode=mode,
        stable_feedforward=scenario.stability.enabled,
        seconds_per_cell=np.array([m.seconds_per_cell for m in maps]),
    )


def _share_columns(shares: np.ndarray, stem: str = "share") -> dict[str, np.ndarray]:
    """One column per level of (..., 5) shares, flattened, and the level with the largest."""
    flat = shares.reshape(-1, N_LEVELS)
    cols = {f"{stem}_{key}": flat[:, j] for j, key in enumerate(LEVEL_KEYS)}
    largest = np.where(np.all(np.isfinite(flat), axis=1), np.argmax(flat, axis=1), -1)
    cols[f"{stem}_largest_level"] = largest.astype(float)
    return cols


def map_columns(result: ChainMapStudy) -> dict[str, np.ndarray]:
    """``abscissa_map.csv``: one row per (time, gain, delay), with the mode's level shares."""
    t, g, d = np.meshgrid(result.times, result.gains, result.delays, indexing="ij")
    return {
        "time_s": t.ravel(),
        "gain": g.ravel(),
        "delay_ms": 1e3 * d.ravel(),
        "max_real_per_s": result.abscissa.ravel(),
        "frequency_rad_per_s": result.frequency.ravel(),
        "stable": (result.abscissa.ravel() < 0).astype(float),
        **_share_columns(result.shares),
    }


def critical_columns(result: ChainMapStudy) -> dict[str, np.ndarray]:
    """``critical_gains.csv``: the single-joint columns
    (:func:`spinestab.study.stability_map.critical_columns`) and the shares of the mode
    crossing at the upper critical gain."""
    return {
        **stability_map.critical_columns(result),
        **_share_columns(result.upper_shares, "upper_share"),
    }


def roots_columns(result: ChainMapStudy) -> dict[str, np.ndarray]:
    """``roots.csv``: the single-joint columns
    (:func:`spinestab.study.stability_map.roots_columns`) and the roots' level shares."""
    return {**stability_map.roots_columns(result), **_share_columns(result.root_shares)}


def write_chain_stability_map(
    result: ChainMapStudy,
    scenario: ChainScenario,
    out_dir: str | os.PathLike,
    *,
    overwrite: bool = False,
    figures: Callable[[ChainMapStudy, Path], object] | None = None,
    started_utc: _dt.datetime | None = None,
    postures: ChainPostureMap | None = None,
    posture_figures: Callable[[PostureMap, Path], object] | None = None,
) -> Path:
    """Write the result folder atomically: ``scenario.toml``, ``abscissa_map.csv``,
    ``critical_gains.csv``, ``roots.csv``, ``meta.json`` and ``figures/`` (when
    ``figures``, e.g. :func:`spinestab.plot.save_chain_stability_map_figures`, is given);
    with ``postures`` also ``posture_map.csv`` (the single joint's columns, compressions at
    L5-S1, then every level's) and its figure through ``posture_figures``."""
    return stability_map.write_map_folder(
        result,
        scenario,
        out_dir,
        {
            "abscissa_map.csv": map_columns(result),
            "critical_gains.csv": critical_columns(result),
            "roots.csv": roots_columns(result),
        },
        {
            "kind": "chain",
            "mode": result.mode,
            # The *_largest_level columns: the index of the level in this list, -1 for none.
            "largest_level_codes": list(LEVELS),
            "bergmark_q": result.bergmark_q,
            "feedforward": "stability-constrained" if result.stable_feedforward else "min sum a^2",
            "feedforward_status": [Status(int(s)).name for s in result.feedforward_status],
            "seconds_per_cell": result.seconds_per_cell.tolist(),
        },
        overwrite=overwrite,
        figures=figures,
        started_utc=started_utc,
        postures=None if postures is None else (postures.maps, chain_posture_columns(postures)),
        posture_figures=posture_figures,
    )


def chain_posture_columns(pm: ChainPostureMap) -> dict[str, np.ndarray]:
    """``posture_map.csv`` of the chain: the single joint's columns
    (:func:`spinestab.study.stability_map.posture_columns`) and every level's compression."""
    cols = stability_map.posture_columns(pm.maps)
    for side, values in (
        ("plain", pm.plain_compression),
        ("open", pm.open_compression),
        ("reflex", pm.reflex_compression),
    ):
        for j, key in enumerate(LEVEL_KEYS):
            cols[f"{side}_{key}_compression_N"] = values[..., j].ravel()
    return cols
