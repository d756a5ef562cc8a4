"""Scenario files of the multi-level lumbar chain (``[chain]`` scenarios).

A file with a ``[chain]`` table describes a run of the five-level lumbar chain of
:mod:`spinestab.mechanics.chain` instead of the single-joint trunk; ``spinestab run``
tells the two apart by that table. The schema shares the single-joint sections where the
meaning is the same (``[motion]``, ``[muscle]``) and parses with the same machinery
(:mod:`spinestab.scenario.keys`), so errors name the key path, value and allowed range.

Schema (``docs/multilevel.md`` has it with examples)
----------------------------------------------------
Top level
    ``name``, ``description`` as for single-joint scenarios.
``[chain]`` (required table)
    ``mode`` (``"independent"``: 15 level angles, every level's moment equations;
    ``"rhythm"``: the source's lumbar rhythm, 3 DOF; default independent),
    ``skeleton_file``, ``muscle_file``, ``stiffness_file`` (source files relative to the
    scenario file; omitted: the bundled Christophy et al. 2012 files),
    ``bergmark_q`` (> 0, default 10: the muscle stiffness ``k = q F / L`` of the reported
    stability measures, Bergmark 1989).
``[muscle]``
    the Hill-model constants, as for single-joint scenarios.
``[motion]``
    the desired *trunk* motion (``point_to_point``, ``samples`` or ``opensim``, as for
    single-joint scenarios); the trunk angles are shared among the levels by the lumbar
    rhythm (``q = C r``), in both modes -- with independent levels that is the desired
    posture of every level, whose own moment equations then hold.
``[stability]``
    ``enabled`` (bool, default false): also the certified stability-constrained recruitment
    (:func:`spinestab.optimize.chain_lmi.chain_stability_optimization`: min sum a^2 with the
    mode's equations and the potential Hessian ``>= margin_Nm_per_rad`` (>= 0, default 0),
    Bergmark q of ``[chain]``), written to ``stable/``; ``damping_margin_Nms_per_rad``
    (>= 0 or false, the default: the fascicles' damping ``>= margin`` as a second LMI);
    ``criterion`` (``"energy"``, the default, or ``"eigenvalue"``: also the paper's
    criterion ``max Re eig A <= -decay_per_s`` along the motion,
    :func:`spinestab.analysis.chain_eigenvalue.chain_eigenvalue_optimization`, written to
    ``stable_eigenvalue/``; ``decay_per_s`` >= 0, default 0, eigenvalue only).
``[reflex]``, ``[perturbation]``, ``[simulation]``, ``[sweep]``
    as for single-joint scenarios: with either of the first two enabled (or a ``[sweep]``
    list), the forward run of the chain
    (:func:`spinestab.forward.chain_simulate.simulate_chain`) from the feed-forward
    activations, the reflex on every fascicle (``groups`` and ``muscles`` name the chain's
    groups and fascicles), the pulse on the torso; written to ``forward/``. A ``[sweep]``
    list adds the runs over its values (:func:`spinestab.forward.chain_sweep.chain_sweep`),
    one row each in ``sweep/sweep.csv``; ``run_files = true`` adds every run's time courses
    (``sweep/errors/<run>.csv``).
``[coactivation]``
    ``enabled`` (bool, default false): the stability-versus-co-activation analysis at
    the postures ``at_s`` (times [s] of the motion, default ``[0]``): the smallest
    eigenvalue of the potential Hessian for the min sum a^2 recruitment with a uniform
    activation floor ``floors_percent`` (default 0, 0.5, 1, 2, 3, 4, 5 %) and the least
    stabilising floor (:func:`spinestab.optimize.chain_stability.minimum_stabilising_coactivation`),
    for every Bergmark ``bergmark_q`` (default 5, 10, 20, 40); ``margin_Nm_per_rad``
    (>= 0, default 0).
``[delay_coactivation]``
    ``enabled`` (bool, default false): the least co-activation that keeps the chain's
    delayed reflex loop at rest stable for every common delay from 0 to
    ``delay_margin_ms`` (>= 0, default 20) with rightmost real part <= ``-decay_per_s``
    (>= 0, default 0), at the postures ``at_s`` (default ``[0]``) for every ``bergmark_q``
    (default ``[10]``) (:func:`spinestab.analysis.chain_coactivation.chain_least_coactivation`;
    the reflex gains of ``[reflex]``, its defaults -- the paper's g = 300 -- without the table).
``[study]``
    the design of ``spinestab study`` on the chain (:mod:`spinestab.study.chain_study`):
    the single-joint keys (:class:`~spinestab.scenario.study.ChainStudySection`; default
    ``batch_size`` 100), over the forward run's and the chain's parameters; ``spinestab
    run`` ignores it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinestab.conventions import MS_TO_S
from spinestab.errors import InputError
from spinestab.forward.engine import IntegratorOptions
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.reflex import ReflexGains
from spinestab.forward.sweep import SweepSpec
from spinestab.io.christophy import (
    PASSIVE_MODELS,
    ChristophyChain,
    build_chain,
    load_christophy_chain,
)
from spinestab.io.text import read_text
from spinestab.mechanics.chain import ChainModel, mode_matrix
from spinestab.mechanics.motion import Motion
from spinestab.scenario.build import check_forward_timing, checked_motion, sweep_spec
from spinestab.scenario.document import _MOTION_TYPES, _scenario_path
from spinestab.scenario.forward import (
    PerturbationSection,
    ReflexSection,
    SimulationSection,
    SweepSection,
)
from spinestab.scenario.keys import _NON_NEGATIVE, _POSITIVE, _check_name, _key, _parse_table
from spinestab.scenario.sections import (
    MuscleSection,
    OpenSimMotion,
    PointToPointMotion,
    SampledMotion,
)
from spinestab.scenario.study import ChainStudySection

#: The chain's kinematic modes a scenario may ask for (``l5s1`` is the single-joint limit,
#: for tests of the API, not a scenario's task).
CHAIN_MODES = ("independent", "rhythm")


@dataclass(frozen=True)
class ChainSection:
    """``[chain]``: the source files of the chain and its kinematic mode."""

    mode: str = _key("independent", kind="str", choices=CHAIN_MODES, doc="kinematic mode")
    skeleton_file: Path | None = _key(
        None, kind="path", doc="OpenSim skeleton (.osim) with the *_IVDjnt joints; omitted: bundled"
    )
    muscle_file: Path | None = _key(
        None, kind="path", doc="fascicle file (ChristophyMuscle.txt format); omitted: bundled"
    )
    stiffness_file: Path | None = _key(
        None, kind="path", doc="per-level passive stiffness CSV; omitted: bundled"
    )
    bergmark_q: float = _key(
        10.0, kind="float", unit="-", check=_POSITIVE, doc="Bergmark muscle stiffness q"
    )
    passive: str = _key(
        "linear",
        kind="str",
        choices=PASSIVE_MODELS,
        doc="passive joints: linear (secant stiffness) or nonlinear (disc curves)",
    )

    def _finish(self, where: str) -> ChainSection:
        files = (self.skeleton_file, self.muscle_file, self.stiffness_file)
        if any(f is not None for f in files) and any(f is None for f in files):
            raise InputError(
                f"[{where}]: give all three of skeleton_file, muscle_file and stiffness_file, "
                "or none (the bundled Christophy et al. 2012 files)"
            )
        return self


_FLOORS_PERCENT = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0)
_BERGMARK_Q = (5.0, 10.0, 20.0, 40.0)
_FLOOR_RANGE = dataclasses.replace(_NON_NEGATIVE, hi=100.0)


@dataclass(frozen=True)
class CoactivationSection:
    """``[coactivation]``: stability against a uniform activation floor."""

    enabled: bool = _key(False, kind="bool", doc="run the co-activation analysis")
    at_s: tuple = _key(
        (0.0,), kind="float_list", unit="s", check=_NON_NEGATIVE, doc="posture times"
    )
    floors_percent: tuple = _key(
        _FLOORS_PERCENT,
        kind="float_list",
        unit="%",
        check=_FLOOR_RANGE,
        doc="uniform activation floors of the eigenvalue curve",
    )
    bergmark_q: tuple = _key(
        _BERGMARK_Q, kind="float_list", unit="-", check=_POSITIVE, doc="Bergmark q values"
    )
    margin_Nm_per_rad: float = _key(
        0.0, kind="float", unit="N·m/rad", check=_NON_NEGATIVE, doc="required smallest eigenvalue"
    )


@dataclass(frozen=True)
class DelayCoactivationSection:
    """``[delay_coactivation]``: the least co-activation for a reflex delay margin."""

    enabled: bool = _key(False, kind="bool", doc="run the delay-margin co-activation analysis")
    at_s: tuple = _key(
        (0.0,), kind="float_list", unit="s", check=_NON_NEGATIVE, doc="posture times"
    )
    bergmark_q: tuple = _key(
        (10.0,), kind="float_list", unit="-", check=_POSITIVE, doc="Bergmark q values"
    )
    delay_margin_ms: float = _key(
        20.0,
        kind="float",
        unit="ms",
        check=_NON_NEGATIVE,
        doc="every common reflex delay from 0 to this must be stable",
    )
    decay_per_s: float = _key(
        0.0,
        kind="float",
        unit="1/s",
        check=_NON_NEGATIVE,
        doc="required decay rate: rightmost real part <= -decay",
    )


#: The chain's stability criteria (:class:`ChainStabilitySection`).
CHAIN_CRITERIA = ("energy", "eigenvalue")


@dataclass(frozen=True)
class ChainStabilitySection:
    """``[stability]``: the certified stability-constrained recruitment of the chain."""

    enabled: bool = _key(False, kind="bool", doc="also solve with the stability constraint")
    margin_Nm_per_rad: float = _key(
        0.0,
        kind="float",
        unit="N·m/rad",
        check=_NON_NEGATIVE,
        doc="required smallest eigenvalue of the potential Hessian",
    )
    damping_margin_Nms_per_rad: float | bool = _key(
        False,
        kind="float_or_false",
        unit="N·m·s/rad",
        check=_NON_NEGATIVE,
        doc="required smallest eigenvalue of the fascicles' damping (a second LMI); false: none",
    )
    criterion: str = _key(
        "energy",
        kind="str",
        choices=CHAIN_CRITERIA,
        doc='"energy": the certified potential-Hessian constraint; "eigenvalue": also '
        "the paper's max Re eig A <= -decay along the motion (eq. 9)",
    )
    decay_per_s: float | None = _key(
        None,
        kind="float",
        unit="1/s",
        check=_NON_NEGATIVE,
        doc="eigenvalue criterion: max Re eig A <= -decay (default 0: < 0, by 1e-3)",
    )

    @property
    def damping_margin(self) -> float | None:
        """The damping LMI's margin, SI [N·m·s/rad], or None without one."""
        m = self.damping_margin_Nms_per_rad
        return None if m is False else float(m)

    def _finish(self, where: str) -> ChainStabilitySection:
        if self.criterion == "energy" and self.decay_per_s is not None:
            raise InputError(
                f"{where}.decay_per_s: the decay rate of the eigenvalue criterion [1/s], but "
                'criterion = "energy"; give criterion = "eigenvalue", or leave decay_per_s out'
            )
        if self.criterion == "eigenvalue" and self.decay_per_s is None:
            return dataclasses.replace(self, decay_per_s=0.0)
        return self


@dataclass(frozen=True)
class ChainScenario:
    """A complete, validated chain scenario (file units, as written in the TOML)."""

    name: str = _key("scenario", kind="str", doc="run name (default: the file's stem)")
    description: str = _key("", kind="str", doc="free text")
    chain: ChainSection = _key(
        None, kind=ChainSection, required=True, doc="lumbar chain and kinematic mode"
    )
    muscle: MuscleSection = _key(
        kind=MuscleSection, factory=MuscleSection, doc="Hill-model constants"
    )
    motion: PointToPointMotion | SampledMotion | OpenSimMotion = _key(
        None, kind=_MOTION_TYPES, required=True, doc="desired trunk kinematics"
    )
    stability: ChainStabilitySection = _key(
        kind=ChainStabilitySection,
        factory=ChainStabilitySection,
        doc="stability-constrained recruitment",
    )
    reflex: ReflexSection = _key(
        kind=ReflexSection, factory=ReflexSection, doc="spindle feedback of the forward run"
    )
    perturbation: PerturbationSection = _key(
        kind=PerturbationSection,
        factory=PerturbationSection,
        doc="moment pulse on the torso in the forward run",
    )
    simulation: SimulationSection = _key(
        kind=SimulationSection, factory=SimulationSection, doc="forward integrator"
    )
    sweep: SweepSection = _key(
        kind=SweepSection,
        factory=SweepSection,
        doc="forward runs of the chain over gain, delay and pulse values",
    )
    coactivation: CoactivationSection = _key(
        kind=CoactivationSection,
        factory=CoactivationSection,
        doc="stability against a uniform co-activation",
    )
    delay_coactivation: DelayCoactivationSection = _key(
        kind=DelayCoactivationSection,
        factory=DelayCoactivationSection,
        doc="least co-activation for a reflex delay margin",
    )
    study: ChainStudySection = _key(
        kind=ChainStudySection,
        factory=ChainStudySection,
        doc="design of a parameter study of the forward run (spinestab study)",
    )

    def _finish(self, where: str) -> ChainScenario:
        _check_name(self.name)
        return self

    @property
    def forward_enabled(self) -> bool:
        """True when the run includes the forward simulation (``[reflex]`` or
        ``[perturbation]`` enabled, or a ``[sweep]`` list)."""
        return self.reflex.enabled or self.perturbation.enabled or self.sweep.active


def is_chain_data(data: dict) -> bool:
    """True when a parsed scenario file describes the lumbar chain (it has ``[chain]``)."""
    return isinstance(data, dict) and "chain" in data


def _read(path_or_name) -> tuple[Path, dict]:
    path = _scenario_path(path_or_name)
    text = read_text(path, "scenario file")
    try:
        return path, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML: {exc}") from None


def is_chain_scenario(path_or_name: str | os.PathLike) -> bool:
    """True when the scenario file (or bundled name) is a chain scenario.

    Raises InputError on a missing file or invalid TOML."""
    return is_chain_data(_read(path_or_name)[1])


def parse_chain_scenario(
    data: dict, *, base_dir: str | os.PathLike, default_name: str = "scenario"
) -> ChainScenario:
    """Validate a chain scenario given as a dict; relative paths against ``base_dir``."""
    if "name" not in data:
        data = {"name": default_name, **data}
    return _parse_table(ChainScenario, data, "", Path(base_dir).resolve())


def load_chain_scenario(path_or_name: str | os.PathLike) -> ChainScenario:
    """Read and validate a chain scenario file, or a bundled one by name."""
    path, data = _read(path_or_name)
    try:
        return parse_chain_scenario(data, base_dir=path.parent, default_name=path.stem)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


@dataclass(frozen=True)
class ChainForwardSetup:
    """SI inputs of a chain scenario's forward run: the reflex (None: open loop), the pulse on
    the torso (None: none) and the integrator options."""

    reflex: ReflexGains | None
    perturbation: Perturbation | None
    options: IntegratorOptions
    sweep: SweepSpec | None = None


@dataclass(frozen=True)
class ChainTask:
    """A chain scenario in SI: the chain, the trunk motion and the level kinematics.

    source : the loaded chain with the fascicles left out; motion : the desired trunk
    motion (3 trunk angles, single-joint conventions); q, qd, qdd : (n, 15) level angles
    [rad], rates [rad/s] and accelerations [rad/s^2] (``q = C r`` with the rhythm's C).
    """

    source: ChristophyChain
    motion: Motion
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    forward: ChainForwardSetup | None = None

    @property
    def model(self) -> ChainModel:
        return self.source.model


def build_chain_task(scenario: ChainScenario) -> ChainTask:
    """SI objects for the core; raises InputError on bad source files or postures."""
    params = scenario.muscle.params()
    sec = scenario.chain
    if sec.skeleton_file is None:
        source = load_christophy_chain(params=params, passive=sec.passive)
    else:
        assert sec.muscle_file is not None and sec.stiffness_file is not None
        source = build_chain(
            sec.skeleton_file,
            sec.muscle_file,
            sec.stiffness_file,
            params=params,
            passive=sec.passive,
        )
    motion = checked_motion(scenario.motion)
    _check_posture_times(scenario, motion)
    C = mode_matrix(source.model, "rhythm")
    q, qd, qdd = (np.ascontiguousarray(x @ C.T) for x in (motion.q, motion.qd, motion.qdd))
    return ChainTask(
        source=source,
        motion=motion,
        q=q,
        qd=qd,
        qdd=qdd,
        forward=_forward_setup(scenario, source.model, motion),
    )


def _check_posture_times(scenario: ChainScenario, motion: Motion) -> None:
    """The posture times of the co-activation analyses must lie within the motion (a time
    outside it would silently be its nearest end)."""
    lo, hi = float(motion.time[0]), float(motion.time[-1])
    for table, section in (
        ("coactivation", scenario.coactivation),
        ("delay_coactivation", scenario.delay_coactivation),
    ):
        if not section.enabled:
            continue
        outside = [t for t in section.at_s if not lo - 1e-12 <= t <= hi + 1e-12]
        if outside:
            raise InputError(
                f"[{table}] at_s: {outside[0]:g} s is outside the motion; allowed "
                f"{lo:g} to {hi:g} s"
            )


def _forward_setup(scenario: ChainScenario, model: ChainModel, motion: Motion):
    """The forward run's SI inputs (None without one); the single-joint checks of names,
    delays and pulse timing."""
    if not scenario.forward_enabled:
        return None
    rx, pt = scenario.reflex, scenario.perturbation
    options = scenario.simulation.options()
    dt = float(motion.time[1] - motion.time[0]) if motion.n_frames > 1 else math.inf
    gains = rx.gains(model)
    sw = scenario.sweep
    delays_ms = list(gains.delay / MS_TO_S) + list(sw.delay_ms or ())
    check_forward_timing(rx, pt, sw, motion, delays_ms, options.step(dt) / MS_TO_S)
    return ChainForwardSetup(
        reflex=gains if rx.enabled else None,
        perturbation=pt.perturbation() if pt.enabled else None,
        options=options,
        sweep=sweep_spec(scenario, model) if sw.active else None,
    )
