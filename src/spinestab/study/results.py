"""Self-describing result folders of a feed-forward (static-optimisation) run.

:func:`write_run` writes, atomically (nothing is left behind if anything fails):

* ``scenario.toml``: the fully resolved scenario; ``spinestab run DIR/scenario.toml``
  reruns it.
* ``model.csv``: the muscle table used, in the input format.
* ``meta.json``: software versions, UTC start time, wall time, solver statistics.
* per-frame CSVs with the unit in every column name (or, for the one-column-per-muscle
  tables, in the file name), angles and moments with clinical signs from
  :mod:`spinestab.conventions`.
* ``stability.csv``: the stability measures of the solution (eigenvalues of the state
  matrix A and the energy criterion) with the scenario's ``[analysis]`` stiffness model.
* for a stability-constrained run (``[stability] enabled = true``): the constrained
  solution in the main files, the unconstrained one in ``plain/``, ``coactivation.csv``
  (what the constraint added) and ``stability_plain.csv``; ``status.csv`` then carries
  the per-frame stability status.
* for a run with a forward simulation (:class:`ForwardOutput`): ``forward/`` (actual and
  desired kinematics, errors, feedback and total activation, forces, joint load, a
  ``summary.json`` of the errors), ``forward/plain/`` for the unconstrained feed-forward of
  a constrained run, and ``sweep/`` (``sweep.csv``, one row per run, and per-run error
  series in ``sweep/errors/``).
* ``figures/*.png`` when a figure writer is passed (the CLI passes
  :func:`spinestab.plot.save_figures`).

``docs/outputs.md`` documents every file and column.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import hashlib
import json
import os
import platform
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from spinestab.conventions import (
    CLINICAL_ANGLE_NAMES,
    MOMENT_CLINICAL_NAMES,
    MOMENT_CLINICAL_SIGN,
    MS_TO_S,
    RAD_TO_DEG,
    moment_to_clinical,
    to_clinical_deg,
)
from spinestab.forward.chain_sweep import ChainSweepResult
from spinestab.forward.measures import ErrorMeasures
from spinestab.forward.simulate import SimulationResult
from spinestab.forward.sweep import SweepResult
from spinestab.io.bundled import bundled_path
from spinestab.io.folders import atomic_directory, write_table
from spinestab.io.muscle_table import BUNDLED_MODEL, load_model, write_muscle_table
from spinestab.io.osim import COORDINATE_NAMES
from spinestab.io.storage import write_storage
from spinestab.mechanics import dynamics, stability
from spinestab.mechanics.problem import frames_slice
from spinestab.mechanics.stability import Linearization, StiffnessModel
from spinestab.optimize.lmi import LMIQPResult
from spinestab.optimize.qp import BoxQPResult
from spinestab.optimize.static import StableOptimizationResult, StaticOptimizationResult
from spinestab.progress import Reporter, phase
from spinestab.scenario.document import Scenario, scenario_to_toml
from spinestab.scenario.loads import apply_subject
from spinestab.status import Status
from spinestab.version import __version__

#: Activations are written with 17 significant digits so that the CSV is exact.
_EXACT = "%.17g"

RunResult = StaticOptimizationResult | StableOptimizationResult


@dataclass(frozen=True)
class StabilityAnalysis:
    """Stability measures of a run's solution(s) with one stiffness model.

    Attributes
    ----------
    stiffness : the :class:`~spinestab.mechanics.stability.StiffnessModel` used.
    time : (n,) frame times. [s]
    solution : :class:`StabilityMeasures` of the run's solution (the constrained one for a
        stability-constrained run).
    equivalent : (n,) bool, frames where the Kelvin-Tait-Chetaev theorem makes the two
        criteria equivalent (symmetric q-form stiffness and positive definite damping; see
        :func:`spinestab.mechanics.stability.criteria_coincide`).
    plain, plain_equivalent : the same for the unconstrained solution of a constrained
        run; None otherwise.
    """

    stiffness: StiffnessModel
    time: np.ndarray
    solution: StabilityMeasures
    equivalent: np.ndarray
    plain: StabilityMeasures | None = None
    plain_equivalent: np.ndarray | None = None


@dataclass(frozen=True)
class StabilityMeasures:
    """The per-frame stability measures a run reports, shape (n,) each (the fields of
    :class:`~spinestab.mechanics.stability.Linearization` of the same names): what is kept
    of the linearisation of every frame (its matrices and eigenvectors, about 1.2 KB per
    frame, are not)."""

    max_real: np.ndarray
    energy_min_eigenvalue: np.ndarray
    energy_determinant: np.ndarray
    damping_min_eigenvalue: np.ndarray

    @classmethod
    def of(cls, lin: Linearization) -> StabilityMeasures:
        return cls(**{f: getattr(lin, f) for f in cls.__dataclass_fields__})


def _measures(model, frames, activation, stiffness) -> tuple[StabilityMeasures, np.ndarray]:
    """Measures and criteria equivalence of every frame, linearised in chunks of frames so
    that no linearisation of all frames exists at once (same numbers as in one piece)."""
    n = frames.motion.n_frames
    step = stability.FRAMES_PER_CHUNK
    parts, equivalent = [], []
    for start in range(0, n, step):
        stop = min(n, start + step)
        lin = stability.linearize(
            model, frames_slice(frames, start, stop), activation[start:stop], stiffness=stiffness
        )
        parts.append(StabilityMeasures.of(lin))
        equivalent.append(stability.criteria_coincide(lin))
    measures = StabilityMeasures(
        **{
            f: np.concatenate([getattr(p, f) for p in parts])
            for f in StabilityMeasures.__dataclass_fields__
        }
    )
    return measures, np.concatenate(equivalent)


def group_mean_activation(model, activation: np.ndarray, groups) -> np.ndarray:
    """PCSA-weighted mean activation over all muscles of ``groups`` (both sides), (n,). [-]

    ``sum_i PCSA_i a_i / sum_i PCSA_i``; groups absent from the model are ignored, and
    the result is NaN when none is present.
    """
    mask = np.isin(np.array(model.muscles.groups), list(groups))
    if not mask.any():
        return np.full(np.shape(activation)[0], np.nan)
    w = model.muscles.pcsa[mask]
    return np.asarray(activation)[:, mask] @ w / w.sum()


def main_solution(result: RunResult) -> StaticOptimizationResult:
    """The solution a run reports in its main files: the constrained one if there is one."""
    return result.stable if isinstance(result, StableOptimizationResult) else result


def _qp_solution(result: StaticOptimizationResult) -> BoxQPResult:
    """The QP solution of an unconstrained static optimisation (a plain run, or the ``plain``
    of a constrained one)."""
    sol = result.solution
    assert isinstance(sol, BoxQPResult)  # only a constrained solution holds an LMI result
    return sol


def _lmi_solution(result: StableOptimizationResult) -> LMIQPResult:
    """The LMI solver's result behind the constrained solution of a constrained run."""
    sol = result.stable.solution
    assert isinstance(sol, LMIQPResult)  # as stable_static_optimization assembles it
    return sol


#: The stiffness model of the reported stability measures unless a scenario says otherwise.
DEFAULT_STIFFNESS = StiffnessModel()


def stability_analysis(
    result: RunResult, stiffness: StiffnessModel = DEFAULT_STIFFNESS
) -> StabilityAnalysis:
    """Linearise the run's solution (and, if constrained, the unconstrained one) at every
    frame with ``stiffness`` (default: curve stiffness with all terms)."""
    main = main_solution(result)
    if isinstance(result, StableOptimizationResult) and stiffness == result.constraint.stiffness:
        lin, plain = result.stable_stability, result.plain_stability
        return StabilityAnalysis(
            stiffness=stiffness,
            time=main.motion.time,
            solution=StabilityMeasures.of(lin),
            equivalent=stability.criteria_coincide(lin),
            plain=StabilityMeasures.of(plain),
            plain_equivalent=stability.criteria_coincide(plain),
        )
    # Both with ``stiffness`` (the energy criterion too), in chunks of frames.
    solution, equivalent = _measures(main.model, main.frames, main.activation, stiffness)
    plain_measures = plain_equivalent = None
    if isinstance(result, StableOptimizationResult):
        plain_measures, plain_equivalent = _measures(
            main.model, main.frames, result.plain.activation, stiffness
        )
    return StabilityAnalysis(
        stiffness=stiffness,
        time=main.motion.time,
        solution=solution,
        equivalent=equivalent,
        plain=plain_measures,
        plain_equivalent=plain_equivalent,
    )


def _stability_columns(time: np.ndarray, lin: StabilityMeasures, equivalent: np.ndarray) -> dict:
    stable_eig = lin.max_real < 0
    stable_energy = lin.energy_min_eigenvalue > 0
    return {
        "time_s": time,
        "max_real_eig_per_s": lin.max_real,
        "energy_min_eig_Nm_per_rad": lin.energy_min_eigenvalue,
        "energy_det_N3m3_per_rad3": lin.energy_determinant,
        "damping_min_eig_Nms_per_rad": lin.damping_min_eigenvalue,
        "criteria_equivalent": equivalent.astype(float),
        "criteria_agree": (stable_eig == stable_energy).astype(float),
    }


FigureWriter = Callable[..., object]


def _clinical_columns(tau: np.ndarray, prefix: str, suffix: str) -> dict[str, np.ndarray]:
    """Body-frame moments (n, 3) -> columns in the order flexion, right bend, left rotation."""
    clinical = moment_to_clinical(tau) + 0.0  # + 0.0 turns -0.0 into 0.0
    return {
        f"{prefix}{name}{suffix}": clinical[..., MOMENT_CLINICAL_NAMES.index(name)]
        for name in CLINICAL_ANGLE_NAMES
    }


def _frame_table(
    path: Path, columns: dict[str, np.ndarray], fmt: str = "%.9g", *, in_degrees: bool = False
) -> None:
    """A per-frame table as ``path`` (CSV) and as the OpenSim storage file next to it
    (``.sto``, same columns, time first): both with the same digits."""
    write_table(path, columns, fmt=fmt)
    write_storage(path.with_suffix(".sto"), columns, in_degrees=in_degrees, fmt=fmt)


def _muscle_table(path: Path, time: np.ndarray, names, values: np.ndarray, fmt="%.9g") -> None:
    _frame_table(path, {"time_s": time, **{n: values[:, i] for i, n in enumerate(names)}}, fmt=fmt)


def _coordinates_columns(time: np.ndarray, q: np.ndarray) -> dict[str, np.ndarray]:
    """The generalised coordinates under the exported OpenSim model's names, in degrees
    (OpenSim's signs, not clinical ones: +extension, +right bending, +left rotation)."""
    return {"time_s": time, **{c: q[:, k] * RAD_TO_DEG for k, c in enumerate(COORDINATE_NAMES)}}


def _net_moment_columns(motion, moment_T: np.ndarray) -> dict[str, np.ndarray]:
    """Body-frame net moment (clinical directions) and, next to it, the generalised one
    conjugate to the coordinates, E^T tau (what OpenSim's inverse dynamics reports)."""
    generalised = dynamics.generalised_moment(motion.q, moment_T) + 0.0
    return {
        "time_s": motion.time,
        **_clinical_columns(moment_T, "moment_", "_Nm"),
        **{f"{c}_moment_Nm": generalised[:, k] for k, c in enumerate(COORDINATE_NAMES)},
    }


def _kinematics_columns(result: StaticOptimizationResult) -> dict[str, np.ndarray]:
    m = result.motion
    cols = {"time_s": m.time}
    for x, suffix in ((m.q, "_deg"), (m.qd, "_deg_per_s"), (m.qdd, "_deg_per_s2")):
        clinical = to_clinical_deg(x) + 0.0
        cols.update(
            {f"{name}{suffix}": clinical[:, k] for k, name in enumerate(CLINICAL_ANGLE_NAMES)}
        )
    return cols


def _write_status(path: Path, result: StaticOptimizationResult) -> None:
    sol, t = _qp_solution(result), result.motion.time
    names = np.array(result.model.muscles.names)
    residual = _clinical_columns(sol.residual, "residual_", "_Nm")
    missing = _clinical_columns(sol.missing_moment, "missing_", "_Nm")
    header = [
        "time_s",
        "frame",
        "status",
        *residual,
        "kkt_residual",
        "iterations",
        *missing,
        "saturated_upper",
        "n_saturated_lower",
    ]
    _write_csv(
        path,
        header,
        (
            [
                f"{t[k]:.9g}",
                k,
                Status(int(sol.status[k])).name,
                *(f"{c[k]:.6g}" for c in residual.values()),
                f"{sol.kkt_residual[k]:.6g}",
                int(sol.iterations[k]),
                *(f"{c[k]:.6g}" for c in missing.values()),
                ";".join(names[sol.saturated_upper[k]]),
                int(sol.saturated_lower[k].sum()),
            ]
            for k in range(t.size)
        ),
    )


def _write_csv(path: Path, header: list[str], rows) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def _write_stable_status(path: Path, result: StableOptimizationResult) -> None:
    stable, t = result.stable, result.stable.motion.time
    names = np.array(stable.model.muscles.names)
    p = stable.problems
    r = np.einsum("nkm,nm->nk", p.A_eq, stable.activation) - p.b_eq
    unmet = (result.status == Status.EQUALITY_INFEASIBLE)[:, None]
    residual = _clinical_columns(r, "residual_", "_Nm")
    missing = _clinical_columns(np.where(unmet, -r, 0.0), "missing_", "_Nm")
    sol = _lmi_solution(result)
    # The duality gap belongs to the LMI solution; frames refined by SLSQP (LOCAL) have none.
    lmi_point = np.isin(result.status, (Status.OPTIMAL, Status.FEASIBLE))
    gap = np.where(lmi_point, sol.duality_gap, np.nan)
    header = [
        "time_s",
        "frame",
        "status",
        *residual,
        "duality_gap",
        "best_margin_Nm_per_rad",
        "iterations",
        *missing,
        "plain_status",
        "saturated_upper",
        "n_saturated_lower",
    ]
    upper, lower = stable.activation >= 1.0, stable.activation <= 0.0
    _write_csv(
        path,
        header,
        (
            [
                f"{t[k]:.9g}",
                k,
                Status(int(result.status[k])).name,
                *(f"{c[k]:.6g}" for c in residual.values()),
                f"{gap[k]:.6g}",
                f"{result.best_margin[k]:.6g}",
                int(sol.iterations[k]),
                *(f"{c[k]:.6g}" for c in missing.values()),
                Status(int(result.plain.status[k])).name,
                ";".join(names[upper[k]]),
                int(lower[k].sum()),
            ]
            for k in range(t.size)
        ),
    )


def _write_joint_load(path: Path, time: np.ndarray, load) -> None:
    shear = dynamics.total_shear(load)
    _frame_table(
        path,
        {
            "time_s": time,
            "compression_N": load.compression,
            "shear_anterior_N": load.shear_anterior,
            "shear_lateral_right_N": load.shear_right,
            "shear_total_N": shear,
            # How far each frame is beyond a limit (0 within it): non-zero flags the frame.
            "compression_over_action_limit_N": np.maximum(
                load.compression - dynamics.COMPRESSION_ACTION_LIMIT_N, 0.0
            ),
            "compression_over_maximum_permissible_limit_N": np.maximum(
                load.compression - dynamics.COMPRESSION_MAXIMUM_PERMISSIBLE_LIMIT_N, 0.0
            ),
            "shear_over_limit_N": np.maximum(shear - dynamics.SHEAR_LIMIT_N, 0.0),
        },
    )


def _write_solution(folder: Path, so: StaticOptimizationResult) -> None:
    """The files that differ between two solutions of the same motion."""
    names, t = so.model.muscles.names, so.motion.time
    _muscle_table(folder / "activation.csv", t, names, so.activation, fmt=_EXACT)
    for label, values in (
        ("total", so.force),
        ("active", so.active_force),
        ("passive", so.passive_force),
    ):
        _muscle_table(folder / f"force_{label}_N.csv", t, names, values)
    _write_joint_load(folder / "joint_load.csv", t, so.joint_load)


def _stiffness_meta(stiffness: StiffnessModel) -> dict:
    return {
        "kind": stiffness.kind,
        "q": stiffness.q if stiffness.kind == "bergmark" else None,
        "geometric": stiffness.geometric,
        "velocity": stiffness.velocity,
    }


def _stability_meta(result: StableOptimizationResult) -> dict:
    c, sol = result.constraint, _lmi_solution(result)
    gap = sol.duality_gap[np.isin(result.status, (Status.OPTIMAL, Status.FEASIBLE))]
    return {
        "criterion": c.criterion,
        "margin": c.margin,
        "margin_unit": "N·m/rad" if c.criterion == "energy" else "1/s",
        "damping_margin_Nms_per_rad": c.damping_margin,
        "stiffness": _stiffness_meta(c.stiffness),
        "solver": "spinestab.optimize.lmi.solve_lmi_qp",
        "frames_per_status": Status.counts(result.status),
        "iterations_total": int(sol.iterations.sum()),
        "max_duality_gap": float(np.nanmax(np.abs(gap), initial=0.0)),
        "plain_feasible": result.plain.feasible,
    }


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _meta(
    result: RunResult,
    scenario: Scenario,
    analysis: StabilityAnalysis,
    started_utc: _dt.datetime,
    wall_time_s: float | None,
) -> dict:
    if isinstance(result, StableOptimizationResult):
        constrained, plain = True, result.plain
        stability_meta = {"stability": _stability_meta(result)}
    else:
        constrained, plain, stability_meta = False, result, {}
    sol = _qp_solution(plain)
    model_file = scenario.model.file or bundled_path(BUNDLED_MODEL)
    return {
        "spinestab_version": __version__,
        "numpy_version": np.__version__,
        "scipy_version": metadata.version("scipy"),
        "matplotlib_version": metadata.version("matplotlib"),
        "python_version": platform.python_version(),
        "started_utc": started_utc.astimezone(_dt.UTC).isoformat(timespec="seconds"),
        "wall_time_s": wall_time_s,
        "scenario": scenario.name,
        "model": {
            "source": "bundled" if scenario.model.file is None else str(model_file),
            "sha256": _sha256(Path(model_file)),
            "n_muscles": plain.model.n_muscles,
        },
        "n_frames": int(plain.motion.n_frames),
        "subject": subject_report(scenario),
        "loads": loads_report(main_solution(result), scenario),
        "joint_load": dynamics.limit_summary(main_solution(result).joint_load, plain.motion.time),
        "feasible": result.feasible,
        "constrained": constrained,
        "analysis_stiffness": _stiffness_meta(analysis.stiffness),
        **stability_meta,
        "solver": {
            "name": "spinestab.optimize.qp.solve_box_qp",
            "iterations_total": int(sol.iterations.sum()),
            "iterations_max": int(sol.iterations.max()),
            "iterations_mean": float(sol.iterations.mean()),
            "frames_per_status": Status.counts(sol.status),
            "max_abs_residual_Nm": float(np.abs(sol.residual).max()),
            "max_kkt_residual": float(np.nanmax(sol.kkt_residual, initial=0.0)),
        },
    }


def subject_report(scenario: Scenario) -> dict | None:
    """The values the subject scaling used (``[subject]``), or None without one."""
    if scenario.subject is None:
        return None
    model = load_model(scenario.model.file, params=scenario.muscle.params())
    return apply_subject(model, scenario.subject)[1].to_dict()  # type: ignore[union-attr]


def _plain(v):
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return str(v) if isinstance(v, Path) else v


def loads_report(solution: StaticOptimizationResult, scenario: Scenario) -> dict:
    """The ``[[load]]`` entries, the trunk the run used (trunk-frame held masses included)
    and the largest external moment and force."""
    body = solution.model.body
    frames = solution.frames
    out: dict = {
        "entries": [
            {f.name: _plain(getattr(e, f.name)) for f in dataclasses.fields(e)}
            for e in scenario.load
        ],
        "loaded_trunk_mass_kg": float(body.mass),
        "loaded_trunk_com_m": [float(x) for x in body.com_T],
        "loaded_trunk_inertia_kgm2": [[float(x) for x in row] for row in body.inertia_T],
        "external_moment_max_abs_Nm": float(np.abs(frames.external_moment_T).max()),
    }
    if frames.loads is not None:
        out["external_force_max_abs_N"] = float(np.abs(frames.loads.force_T).max())
    return out


def summary_lines(result: RunResult, scenario: Scenario) -> list[str]:
    """Lines for the terminal: the subject scaling used and the L5-S1 load against the
    NIOSH and shear limits."""
    lines = []
    sub = subject_report(scenario)
    if sub is not None:
        lines.append(
            f"subject: {sub['mass_kg']:g} kg, {sub['height_m']:g} m, {sub['sex']}: trunk "
            f"{sub['trunk_mass_kg']:.2f} kg, centre of mass {sub['trunk_com_m'][1]:.3f} m above "
            f"L5-S1, muscle geometry x{sub['length_scale']:.4f}, PCSA x{sub['pcsa_scale']:.4f}"
        )
    main = main_solution(result)
    lim = dynamics.limit_summary(main.joint_load, main.motion.time)
    lines.append(
        f"L5-S1: peak compression {lim['peak_compression_N']:.0f} N "
        f"({lim['frames_above_action_limit']} frames above the NIOSH action limit "
        f"{lim['compression_action_limit_N']:.0f} N, "
        f"{lim['frames_above_maximum_permissible_limit']} above the maximum permissible "
        f"{lim['compression_maximum_permissible_limit_N']:.0f} N), peak shear "
        f"{lim['peak_shear_N']:.0f} N ({lim['frames_above_shear_limit']} frames above "
        f"{lim['shear_limit_N']:.0f} N)"
    )
    return lines


#: Bytes per number in a result CSV (``%.9g`` and a separator), and per file (file-system
#: blocks), and for a run's figures; used to check the free space before a run.
_BYTES_PER_VALUE = 16
_BYTES_PER_FILE = 4096
_FIGURE_BYTES = 400_000


def estimate_run_bytes(
    scenario: Scenario, n_frames: int, n_muscles: int, *, figures: bool = True
) -> int:
    """About how many bytes :func:`write_run` writes for ``scenario`` (an upper estimate,
    checked against the free space before computing)."""
    constrained = scenario.stability.enabled
    forward = scenario.forward_enabled
    sweep_runs = scenario.sweep.n_runs
    tables = 9 * (2 if constrained else 1) + (6 if forward else 0) * (2 if constrained else 1)
    # Every per-frame table is written twice: CSV and OpenSim storage (.sto).
    values = 2 * (n_frames * (n_muscles * tables + 64) + sweep_runs * n_frames * 8)
    files = 80 + 4 * sweep_runs
    return (
        _BYTES_PER_VALUE * values
        + _BYTES_PER_FILE * files
        + (_FIGURE_BYTES * (3 if constrained else 1) if figures else 0)
    )


def write_run(
    result: RunResult,
    scenario: Scenario,
    out_dir: str | os.PathLike,
    *,
    overwrite: bool = False,
    figures: FigureWriter | None = None,
    forward: ForwardOutput | None = None,
    started_utc: _dt.datetime | None = None,
    wall_time_s: float | None = None,
    report: Reporter | None = None,
) -> Path:
    """Write a run's result folder atomically (see the module docstring and docs/outputs.md).

    Parameters
    ----------
    result : the static-optimisation result, or the stability-constrained result (then the
        constrained solution fills the main files and the unconstrained one ``plain/``).
    scenario : the scenario that produced it (written resolved as ``scenario.toml``); its
        ``[analysis]`` table chooses the stiffness model of ``stability.csv``.
    out_dir : folder to create.
    overwrite : replace an existing ``out_dir``; otherwise an existing folder is an error.
    figures : callable ``(result, folder, *, analysis)`` writing PNGs into ``folder``
        (``analysis`` is the :class:`StabilityAnalysis`), or None for none; with
        ``forward`` it is also passed ``forward=``.
    forward : the run's forward simulations (:class:`ForwardOutput`), written to
        ``forward/`` and ``sweep/``, or None.
    started_utc : start of the run, recorded in ``meta.json`` (default: now).
    wall_time_s : wall time recorded in ``meta.json`` [s] (default: from ``started_utc``
        to the end of writing).
    report : reporter of the phases (stability analysis, writing, figures), or None
        (:mod:`spinestab.progress`).

    Returns
    -------
    Path of the finished folder.

    Raises
    ------
    InputError
        When ``out_dir`` exists and ``overwrite`` is false.
    """
    started_utc = started_utc or _dt.datetime.now(_dt.UTC)
    main = main_solution(result)
    with phase(report, "stability analysis"):
        analysis = stability_analysis(result, scenario.analysis.stiffness_model())
    model, m, frames = main.model, main.motion, main.frames
    names, t = model.muscles.names, m.time
    with atomic_directory(out_dir, overwrite=overwrite) as tmp, phase(report, "writing"):
        (tmp / "scenario.toml").write_text(scenario_to_toml(scenario), encoding="utf-8")
        write_muscle_table(model, tmp / "model.csv")
        _frame_table(tmp / "kinematics.csv", _kinematics_columns(main), _EXACT, in_degrees=True)
        write_storage(
            tmp / "coordinates.mot", _coordinates_columns(t, m.q), in_degrees=True, fmt=_EXACT
        )
        _frame_table(tmp / "net_moment.csv", _net_moment_columns(m, frames.required_moment_T))
        _write_solution(tmp, main)
        _muscle_table(tmp / "muscle_length_m.csv", t, names, frames.geometry.length)
        _muscle_table(tmp / "muscle_velocity_m_per_s.csv", t, names, frames.velocity)
        for name in CLINICAL_ANGLE_NAMES:
            k = MOMENT_CLINICAL_NAMES.index(name)  # one component (n, m) at a time
            arm = frames.moment_arm_T[..., k] * MOMENT_CLINICAL_SIGN[k]
            _muscle_table(tmp / f"moment_arm_{name}_m.csv", t, names, arm)
        _frame_table(
            tmp / "stability.csv", _stability_columns(t, analysis.solution, analysis.equivalent)
        )
        if isinstance(result, StableOptimizationResult):
            # The analysis of a constrained result has the plain solution's measures too.
            plain_lin, plain_equivalent = analysis.plain, analysis.plain_equivalent
            assert plain_lin is not None and plain_equivalent is not None
            _write_stable_status(tmp / "status.csv", result)
            (tmp / "plain").mkdir()
            _write_solution(tmp / "plain", result.plain)
            _write_status(tmp / "plain" / "status.csv", result.plain)
            _muscle_table(tmp / "coactivation.csv", t, names, result.coactivation, fmt=_EXACT)
            _frame_table(
                tmp / "stability_plain.csv",
                _stability_columns(t, plain_lin, plain_equivalent),
            )
        else:
            _write_status(tmp / "status.csv", main)
        if forward is not None:
            write_forward_output(tmp, forward, scenario)
        if figures is not None:
            with phase(report, "figures"):
                figures(
                    result,
                    tmp / "figures",
                    analysis=analysis,
                    **({"forward": forward} if forward is not None else {}),
                )
        wall = (
            wall_time_s
            if wall_time_s is not None
            else (_dt.datetime.now(_dt.UTC) - started_utc).total_seconds()
        )
        meta = _meta(result, scenario, analysis, started_utc, wall)
        if forward is not None:
            meta["forward"] = {
                "finite": forward.finite,
                "step_s": forward.run.step,
                "plain_run": forward.plain is not None,
                "sweep_runs": 0 if forward.sweep is None else len(forward.sweep),
            }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return Path(out_dir)


# --------------------------------------------------------------------------- forward runs


@dataclass(frozen=True)
class ForwardOutput:
    """The forward simulations of a run (``[reflex]``, ``[perturbation]``, ``[sweep]``).

    Attributes
    ----------
    run : :class:`~spinestab.forward.simulate.SimulationResult` from the run's feed-forward solution
        (the constrained one in a stability-constrained run).
    plain : the same from the unconstrained solution of a constrained run, else None.
    sweep : :class:`~spinestab.forward.sweep.SweepResult` (with trajectories) or None.
    sweep_labels : one label per sweep row (``g300``, ``g300_delay40ms``, ...), or None.
    """

    run: SimulationResult
    plain: SimulationResult | None = None
    sweep: SweepResult | None = None
    sweep_labels: tuple[str, ...] | None = None

    @property
    def sweep_feedback(self) -> dict[str, np.ndarray] | None:
        """Group name -> (n_runs, n) PCSA-weighted mean feedback activation of the group per
        sweep row [-], as the integrator recorded it; None without it."""
        return None if self.sweep is None else self.sweep.group_feedback

    @property
    def finite(self) -> bool:
        """True when every simulated trajectory stayed finite."""
        trajectories = [self.run.q, self.run.qd]
        if self.plain is not None:
            trajectories += [self.plain.q, self.plain.qd]
        sw = self.sweep
        if sw is not None and sw.q is not None and sw.qd is not None:
            trajectories += [sw.q, sw.qd]
        return all(bool(np.all(np.isfinite(x))) for x in trajectories)


def measures_to_report(measures: ErrorMeasures) -> dict:
    """Error measures in degrees with unit-suffixed keys
    (:meth:`spinestab.forward.measures.ErrorMeasures.in_degrees`)."""
    return measures.in_degrees()


def _error_columns(time, position_error, velocity_error) -> dict[str, np.ndarray]:
    cols = {"time_s": time}
    for x, suffix in ((position_error, "_deg"), (velocity_error, "_deg_per_s")):
        clinical = to_clinical_deg(x) + 0.0
        cols.update(
            {f"error_{c}{suffix}": clinical[:, k] for k, c in enumerate(CLINICAL_ANGLE_NAMES)}
        )
    cols["position_error_deg"] = np.linalg.norm(position_error, axis=1) * RAD_TO_DEG
    cols["velocity_error_deg_per_s"] = np.linalg.norm(velocity_error, axis=1) * RAD_TO_DEG
    return cols


def peak_group_feedback(model, feedback_activation: np.ndarray) -> dict[str, float]:
    """Largest feedback activation over time and over the muscles of each group. [-]"""
    groups = np.array(model.muscles.groups)
    return {
        g: float(feedback_activation[:, groups == g].max(initial=0.0)) for g in model.group_names
    }


def forward_summary(sim: SimulationResult) -> dict:
    """End, mean and peak errors (deg, deg/s), overshoot, peak feedback activation per
    group and the time integral of the feedback activation summed over the muscles."""
    dt = float(sim.time[1] - sim.time[0]) if sim.time.size > 1 else 0.0
    return {
        **measures_to_report(sim.measures()),
        "peak_feedback_activation": peak_group_feedback(sim.model, sim.feedback_activation),
        "feedback_activation_integral_s": float(sim.feedback_activation.sum() * dt),
        "finite": bool(np.all(np.isfinite(sim.q)) and np.all(np.isfinite(sim.qd))),
    }


def _write_forward(folder: Path, sim: SimulationResult, setup: dict) -> None:
    folder.mkdir(parents=True)
    names, t = sim.model.muscles.names, sim.time
    cols = {"time_s": t}
    for x, suffix in (
        (sim.q, "_deg"),
        (sim.desired_q, "_deg"),
        (sim.qd, "_deg_per_s"),
        (sim.desired_qd, "_deg_per_s"),
    ):
        prefix = "desired_" if x is sim.desired_q or x is sim.desired_qd else ""
        clinical = to_clinical_deg(x) + 0.0
        cols.update(
            {f"{prefix}{c}{suffix}": clinical[:, k] for k, c in enumerate(CLINICAL_ANGLE_NAMES)}
        )
    _frame_table(folder / "kinematics.csv", cols, _EXACT, in_degrees=True)
    write_storage(
        folder / "coordinates.mot", _coordinates_columns(t, sim.q), in_degrees=True, fmt=_EXACT
    )
    _frame_table(folder / "error.csv", _error_columns(t, sim.position_error, sim.velocity_error))
    _muscle_table(folder / "feedback_activation.csv", t, names, sim.feedback_activation)
    _muscle_table(folder / "activation.csv", t, names, sim.activation)
    for label, values in (
        ("total", sim.force),
        ("active", sim.active_force),
        ("passive", sim.passive_force),
    ):
        _muscle_table(folder / f"force_{label}_N.csv", t, names, values)
    _write_joint_load(folder / "joint_load.csv", t, sim.joint_load)
    _frame_table(
        folder / "perturbation.csv",
        {"time_s": t, **_clinical_columns(sim.perturbation_moment_T, "perturbation_", "_Nm")},
    )
    summary = {**setup, "step_s": sim.step, **forward_summary(sim)}
    (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")


_SWEEP_COLUMNS = {
    "gain": ("gain", 1.0),
    "delay": ("delay_ms", 1.0 / MS_TO_S),
    "perturbation_magnitude": ("perturbation_magnitude_Nm", 1.0),
    "perturbation_onset": ("perturbation_onset_s", 1.0),
    "perturbation_duration": ("perturbation_duration_s", 1.0),
}


def sweep_labels(sweep: SweepResult | ChainSweepResult) -> tuple[str, ...]:
    """A short label per row from the parameters that vary (``g300_delay40ms``); ``run<i>``
    when none varies; made unique with the row index where values repeat."""
    short = {
        "gain": ("g", 1.0, ""),
        "delay": ("delay", 1.0 / MS_TO_S, "ms"),
        "perturbation_magnitude": ("p", 1.0, "Nm"),
        "perturbation_onset": ("onset", 1.0 / MS_TO_S, "ms"),
        "perturbation_duration": ("dur", 1.0 / MS_TO_S, "ms"),
    }
    varying = [k for k, v in sweep.parameters.items() if np.unique(v).size > 1]
    labels = [
        "_".join(
            f"{short[k][0]}{sweep.parameters[k][i] * short[k][1]:g}{short[k][2]}" for k in varying
        )
        or f"run{i}"
        for i in range(len(sweep))
    ]
    if len(set(labels)) < len(labels):
        labels = [f"{lab}_{i}" for i, lab in enumerate(labels)]
    return tuple(labels)


def sweep_table(forward: ForwardOutput) -> dict[str, list]:
    """The sweep as columns with units in the names (``sweep/sweep.csv``)."""
    sw, labels = forward.sweep, forward.sweep_labels
    if sw is None or labels is None:
        raise ValueError("the forward output has no sweep")
    cols: dict[str, list] = {"run": list(labels)}
    for key, (name, scale) in _SWEEP_COLUMNS.items():
        cols[name] = [float(v) * scale for v in sw.parameters[key]]
    for key, values in measures_to_report(sw.measures).items():
        cols[key] = [float(v) for v in values]
    for g, values in sw.group_peak_feedback().items():
        cols[f"peak_feedback_activation_{g}"] = [float(v) for v in values]
    return cols


def _write_sweep(folder: Path, forward: ForwardOutput, *, run_files: bool) -> None:
    sw, labels, feedback = forward.sweep, forward.sweep_labels, forward.sweep_feedback
    if sw is None or labels is None or feedback is None or sw.q is None or sw.qd is None:
        raise ValueError(
            "a sweep is written with its labels, feedback activation and trajectories "
            "(as run_scenario gives them)"
        )
    folder.mkdir(parents=True)
    cols = sweep_table(forward)
    _write_csv(
        folder / "sweep.csv",
        list(cols),
        ([v if isinstance(v, str) else f"{v:.9g}" for v in row] for row in zip(*cols.values())),
    )
    if not run_files:  # the table holds every run's measures; time courses on request
        return
    (folder / "errors").mkdir()
    motion_q = forward.run.desired_q
    motion_qd = forward.run.desired_qd
    for i, label in enumerate(labels):
        data = _error_columns(sw.time, sw.q[i] - motion_q, sw.qd[i] - motion_qd)
        data.update({f"feedback_activation_{g}": v[i] for g, v in feedback.items()})
        _frame_table(folder / "errors" / f"{label}.csv", data)


def _forward_setup_meta(scenario: Scenario, feedforward: str) -> dict:
    rx, pt = scenario.reflex, scenario.perturbation
    return {
        "feedforward": feedforward,
        "reflex_enabled": rx.enabled,
        "gain": rx.gain,
        "activation_per_rate": rx.activation_per_rate,
        "delay_ms": rx.delay_ms,
        "perturbation_enabled": pt.enabled,
        "perturbation_magnitude_Nm": pt.magnitude_Nm if pt.enabled else 0.0,
        "substeps": scenario.simulation.substeps,
        "interpolation": scenario.simulation.interpolation,
    }


def write_forward_output(folder: Path, forward: ForwardOutput, scenario: Scenario) -> None:
    """Write ``forward/`` (and ``forward/plain/``, ``sweep/``) into a result folder being
    written (see docs/outputs.md)."""
    constrained = forward.plain is not None or scenario.stability.enabled
    _write_forward(
        folder / "forward",
        forward.run,
        _forward_setup_meta(scenario, "constrained" if constrained else "plain"),
    )
    if forward.plain is not None:
        _write_forward(
            folder / "forward" / "plain", forward.plain, _forward_setup_meta(scenario, "plain")
        )
    if forward.sweep is not None:
        _write_sweep(folder / "sweep", forward, run_files=scenario.sweep.run_files)
