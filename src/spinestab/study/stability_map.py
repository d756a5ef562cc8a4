"""``spinestab stability-map``: delay-aware stability of a scenario's feed-forward solution.

At chosen times of the scenario's motion, the linearised closed loop with delayed spindle
feedback (:mod:`spinestab.analysis.loop`) is mapped over reflex gain x common delay (the
rightmost characteristic root's real part), its critical gains are found against delay,
and the rightmost roots at the scenario's own reflex are listed with their residuals and
the convergence check. Files: ``docs/outputs.md`` (section ``stability-map``); method:
``docs/delay-stability.md``.

Gain axis. The scenario's reflex fixes the per-muscle pattern of gains; the axis is the
largest per-muscle gain, the others scale with it (with one global gain, the axis is that
gain g). Without a ``[reflex]`` table the pattern is uniform and the delay, c and the
law's form are the defaults of :func:`spinestab.forward.reflex.reflex_gains`.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from spinestab.analysis.loop import DEFAULT_RECTIFICATION, DelayedLoop, delayed_loop
from spinestab.analysis.maps import CriticalGains, abscissa_map, critical_gains
from spinestab.analysis.postures import OUTCOMES, PostureMap
from spinestab.analysis.spectrum import DEFAULT_NODES, Roots, rightmost_roots
from spinestab.errors import InputError
from spinestab.forward.reflex import ReflexGains, reflex_gains
from spinestab.io.folders import atomic_directory, write_table
from spinestab.mechanics.chain import ChainModel
from spinestab.mechanics.model import Model
from spinestab.mechanics.problem import frames_slice
from spinestab.mechanics.stability import StiffnessModel
from spinestab.optimize.static import StaticOptimizationResult
from spinestab.scenario.document import Scenario, scenario_to_toml
from spinestab.version import __version__

#: Default axes of the map: gains 0-2000 and delays 0-100 ms, 50 values each.
DEFAULT_GAINS = np.linspace(0.0, 2000.0, 50)
DEFAULT_DELAYS = np.linspace(0.0, 0.1, 50)
#: Delays at which the critical gains are located by root-finding. [s]
CRITICAL_DELAYS = np.array([0.0, 0.005, 0.01, 0.02, 0.03, 0.04, 0.06, 0.08, 0.1])


@dataclass(frozen=True)
class StabilityMap:
    """Maps at each chosen frame.

    times : (k,) [s]; frames : (k,) frame indices; gains : (G,) the gain axis [-];
    delays : (T,) [s]; abscissa : (k, G, T) rightmost real part [1/s]; critical :
    :class:`CriticalGains` per frame (on the critical delays); roots : :class:`Roots` per frame at
    the scenario's reflex; reflex : the scenario's gains; gain_axis : its largest gain;
    pattern : (m,) gains per unit of the axis; rectification : rho; stiffness : of A0.
    """

    times: np.ndarray
    frames: np.ndarray
    gains: np.ndarray
    delays: np.ndarray
    abscissa: np.ndarray
    critical: tuple[CriticalGains, ...]
    roots: tuple[Roots, ...]
    reflex: ReflexGains
    gain_axis: float
    pattern: np.ndarray
    rectification: float
    stiffness: StiffnessModel


class MapFrames(Protocol):
    """What the critical-gain and root tables read of a map (single joint or chain)."""

    @property
    def times(self) -> np.ndarray: ...
    @property
    def critical(self) -> tuple[CriticalGains, ...]: ...
    @property
    def roots(self) -> tuple[Roots, ...]: ...


def gain_pattern(
    model: Model | ChainModel, reflex: ReflexGains | None
) -> tuple[ReflexGains, float]:
    """The reflex per unit of the gain axis (see the module docstring) and the axis value of
    the scenario's own reflex."""
    if reflex is None:
        reflex = reflex_gains(model, gain=1.0)
        return reflex, float("nan")
    top = float(np.max(reflex.gain))
    if top == 0.0:
        return replace(reflex, gain=np.ones(model.n_muscles)), 0.0
    return replace(reflex, gain=reflex.gain / top), top


def frame_indices(time: np.ndarray, times) -> np.ndarray:
    """The frames nearest to ``times`` [s]; each must lie within the motion."""
    t = np.atleast_1d(np.asarray(times, dtype=float))
    lo, hi = float(time[0]), float(time[-1])
    bad = ~np.isfinite(t) | (t < lo - 1e-12) | (t > hi + 1e-12)
    if t.size == 0 or np.any(bad):
        raise InputError(
            f"--times: every time must lie within the motion, {lo:g} to {hi:g} s; got {t.tolist()}"
        )
    return np.abs(time[None, :] - t[:, None]).argmin(axis=1)


def stability_map(
    model: Model,
    solution: StaticOptimizationResult,
    reflex: ReflexGains | None,
    *,
    times,
    gains=DEFAULT_GAINS,
    delays=DEFAULT_DELAYS,
    critical_delays=CRITICAL_DELAYS,
    stiffness: StiffnessModel | None = None,
    rectification: float = DEFAULT_RECTIFICATION,
    nodes: int = DEFAULT_NODES,
    progress: Callable[[int, int], object] | None = None,
) -> StabilityMap:
    """Maps of the delayed loop of ``solution`` at the frames nearest to ``times``;
    ``progress(done, total)`` is told after each frame."""
    stiffness = StiffnessModel() if stiffness is None else stiffness
    frames_all = solution.frames
    idx = frame_indices(frames_all.motion.time, times)
    unit, top = gain_pattern(model, reflex)
    gains = np.asarray(gains, dtype=float)
    delays = np.asarray(delays, dtype=float)
    maps, crit, roots = [], [], []
    for k in idx:
        frames = frames_slice(frames_all, int(k), int(k) + 1)
        loop: DelayedLoop = delayed_loop(
            model,
            frames,
            solution.activation[k : k + 1],
            unit,
            stiffness=stiffness,
            rectification=rectification,
        )
        maps.append(abscissa_map(loop, 0, gains, delays, nodes=nodes))
        crit.append(critical_gains(loop, 0, critical_delays, nodes=nodes))
        own = 0.0 if not np.isfinite(top) else top
        roots.append(
            rightmost_roots(loop.system(0, gain_scale=own), count=6, nodes=nodes, check=True)
        )
        if progress is not None:
            progress(len(roots), idx.size)
    return StabilityMap(
        times=frames_all.motion.time[idx],
        frames=idx,
        gains=gains,
        delays=delays,
        abscissa=np.array(maps),
        critical=tuple(crit),
        roots=tuple(roots),
        reflex=unit if reflex is None else reflex,
        gain_axis=top,
        pattern=np.array(unit.gain),
        rectification=float(rectification),
        stiffness=stiffness,
    )


def map_columns(result: StabilityMap) -> dict[str, np.ndarray]:
    """``abscissa_map.csv``: one row per (time, gain, delay)."""
    k, G, T = result.abscissa.shape
    t, g, d = np.meshgrid(result.times, result.gains, result.delays, indexing="ij")
    return {
        "time_s": t.ravel(),
        "gain": g.ravel(),
        "delay_ms": 1e3 * d.ravel(),
        "max_real_per_s": result.abscissa.ravel(),
        "stable": (result.abscissa.ravel() < 0).astype(float),
    }


def critical_columns(result: MapFrames) -> dict[str, np.ndarray]:
    """``critical_gains.csv``: the stable gain interval per (time, delay)."""
    rows = [
        (t, d, lo, up, f)
        for t, c in zip(result.times, result.critical)
        for d, lo, up, f in zip(c.delay, c.lower, c.upper, c.upper_frequency)
    ]
    a = np.array(rows, dtype=float).reshape(-1, 5)
    return {
        "time_s": a[:, 0],
        "delay_ms": 1e3 * a[:, 1],
        "lower_gain": a[:, 2],
        "upper_gain": a[:, 3],
        "upper_frequency_hz": a[:, 4] / (2 * np.pi),
    }


def roots_columns(result: MapFrames) -> dict[str, np.ndarray]:
    """``roots.csv``: the rightmost roots at the scenario's reflex, per time."""
    rows = [
        (t, i, lam.real, lam.imag, res, r.change, r.nodes)
        for t, r in zip(result.times, result.roots)
        for i, (lam, res) in enumerate(zip(r.roots, r.residual))
    ]
    a = np.array(rows, dtype=float).reshape(-1, 7)
    names = ("time_s", "rank", "real_per_s", "imag_rad_per_s", "residual", "change_2n", "nodes")
    return {n: a[:, i] for i, n in enumerate(names)}


def posture_columns(pm: PostureMap) -> dict[str, np.ndarray]:
    """``posture_map.csv``: one row per posture (clinical angles in degrees; outcome codes
    index ``plain, found, unreachable, infeasible``)."""
    f, b = np.meshgrid(np.rad2deg(pm.flexion), np.rad2deg(pm.lateral_bend), indexing="ij")
    cols = {"flexion_deg": f.ravel(), "lateral_bend_right_deg": b.ravel()}
    cols["plain_sum_sq"] = pm.plain_sum_sq.ravel()
    cols["plain_compression_N"] = pm.plain_compression.ravel()
    for side in ("open", "reflex"):
        cols[f"{side}_plain_max_real_per_s"] = getattr(pm, f"{side}_plain_abscissa").ravel()
        cols[f"{side}_outcome"] = getattr(pm, f"{side}_outcome").ravel().astype(float)
        cols[f"{side}_least_sum_sq"] = getattr(pm, f"{side}_sum_sq").ravel()
        cols[f"{side}_compression_N"] = getattr(pm, f"{side}_compression").ravel()
        cols[f"{side}_energy_margin_Nm_per_rad"] = getattr(pm, f"{side}_energy_margin").ravel()
    return cols


def write_stability_map(
    result: StabilityMap,
    scenario: Scenario,
    out_dir: str | os.PathLike,
    *,
    overwrite: bool = False,
    figures: Callable[[StabilityMap, Path], object] | None = None,
    started_utc: _dt.datetime | None = None,
    postures: PostureMap | None = None,
    posture_figures: Callable[[PostureMap, Path], object] | None = None,
) -> Path:
    """Write the result folder atomically: ``scenario.toml``, ``abscissa_map.csv``,
    ``critical_gains.csv``, ``roots.csv``, ``meta.json`` and ``figures/`` (when
    ``figures``, e.g. :func:`spinestab.plot.save_stability_map_figures`, is given); with
    ``postures`` also ``posture_map.csv`` (and its figure through ``posture_figures``)."""
    return write_map_folder(
        result,
        scenario,
        out_dir,
        {
            "abscissa_map.csv": map_columns(result),
            "critical_gains.csv": critical_columns(result),
            "roots.csv": roots_columns(result),
        },
        {
            "stiffness": {
                "kind": result.stiffness.kind,
                "q": result.stiffness.q,
                "geometric": result.stiffness.geometric,
                "velocity": result.stiffness.velocity,
            },
            "activation_per_rate": sorted(set(result.reflex.activation_per_rate.tolist())),
        },
        overwrite=overwrite,
        figures=figures,
        started_utc=started_utc,
        postures=None if postures is None else (postures, posture_columns(postures)),
        posture_figures=posture_figures,
    )


def write_map_folder(
    result,
    scenario,
    out_dir: str | os.PathLike,
    tables: dict[str, dict[str, np.ndarray]],
    meta: dict,
    *,
    overwrite: bool,
    figures: Callable | None,
    started_utc: _dt.datetime | None,
    postures: tuple[PostureMap, dict[str, np.ndarray]] | None,
    posture_figures: Callable[[PostureMap, Path], object] | None,
) -> Path:
    """The folder of a map command (a single-joint or a chain scenario), atomically:
    ``scenario.toml``, the ``tables``, ``figures(result, folder)``, with ``postures`` (the
    map and its table) ``posture_map.csv`` and its figure, and ``meta.json``: versions,
    times, the gain axis, rectification, the reflex law, then ``meta``."""
    started_utc = started_utc or _dt.datetime.now(_dt.UTC)
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        (tmp / "scenario.toml").write_text(scenario_to_toml(scenario), encoding="utf-8")
        for name, columns in tables.items():
            write_table(tmp / name, columns)
        if figures is not None:
            figures(result, tmp / "figures")
        if postures is not None:
            write_table(tmp / "posture_map.csv", postures[1])
            if posture_figures is not None:
                posture_figures(postures[0], tmp / "figures")
        full: dict = {
            "spinestab_version": __version__,
            "numpy_version": np.__version__,
            "started_utc": started_utc.astimezone(_dt.UTC).isoformat(timespec="seconds"),
            "wall_time_s": (_dt.datetime.now(_dt.UTC) - started_utc).total_seconds(),
            "scenario": scenario.name,
            "times_s": result.times.tolist(),
            "gain_axis_of_scenario": None if np.isnan(result.gain_axis) else result.gain_axis,
            "rectification": result.rectification,
            "continuous_law": bool(result.reflex.continuous),
            **meta,
        }
        if postures is not None:
            full["posture_map"] = {
                "delay_margin_s": postures[0].delay_margin,
                "outcome_codes": list(OUTCOMES),
            }
        (tmp / "meta.json").write_text(json.dumps(full, indent=2) + "\n", encoding="utf-8")
    return Path(out_dir)
