"""The ``[study]`` table: the design of a parameter study run by ``spinestab study``
(:mod:`spinestab.study.engine`): the scenario's ``[sweep]`` grid, or a Monte-Carlo design
(number of runs, seed, sampling method and one distribution per parameter).

Parameters (file units, as in ``[reflex]`` and ``[perturbation]``): ``fmax_scale`` and
``fmax_scale_<GROUP>`` (PCSA, hence f_max, of every muscle or of one group),
``lopt_scale`` and ``lopt_scale_<GROUP>`` (optimal and passive slack lengths together),
``specific_tension_MPa``, ``trunk_mass_scale`` (mass and inertia together),
``com_height_scale`` (the COM along the trunk's long axis), ``inertia_scale`` (the inertia
about the COM; :func:`spinestab.study.design.model_for_run`), ``gain`` (the spindle
gain g of every muscle, keeping the per-group and per-muscle ratios of ``[reflex]``),
``gain_<GROUP>`` (the gain of one muscle group, e.g. ``gain_MF``), ``delay_ms`` (every
muscle), ``delay_ms_<GROUP>``, ``perturbation_magnitude_Nm``, ``perturbation_onset_s``,
``perturbation_duration_s`` and ``perturbation_direction_deg`` (the pulse's direction
turned about the long axis, flexion towards right bending). The model parameters change
each run's feed-forward solution (solved per run); the others only the forward
simulation. The group names are checked against the model in
:func:`spinestab.study.design.sample_design`.

Distributions (``[study.parameters.<name>]``): ``"uniform"`` (``low``, ``high``),
``"normal"`` (``mean``, ``sd``) and ``"lognormal"`` (``median``, ``sigma``: the standard
deviation of the logarithm), each optionally truncated to ``[low, high]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from spinestab.errors import InputError
from spinestab.scenario.keys import _NON_NEGATIVE, _key, _Named, _Range

#: Design kinds: the ``[sweep]`` grid or a Monte-Carlo sample; ``"auto"``: Monte-Carlo when
#: ``[study.parameters]`` is given, else the ``[sweep]`` grid.
DESIGNS = ("auto", "sweep", "monte_carlo")
#: Sampling of the unit cube of a Monte-Carlo design: scrambled Sobol' points,
#: Latin hypercube (both :mod:`scipy.stats.qmc`), independent pseudo-random numbers, or
#: Saltelli's matrices A, B and AB_i (Saltelli et al. 2010) for Sobol' indices, ``runs``
#: then being the base sample n (a power of 2) and the study n (d + 2) runs.
SAMPLINGS = ("sobol", "lhs", "random", "saltelli")
#: Fewest base samples of a Saltelli design: the bootstrap of the indices resamples the
#: n rows of A, B and AB_i, and its jackknife (BCa) needs n - 1 >= 2 of them.
MIN_SALTELLI_RUNS = 4
#: Distribution families of a Monte-Carlo parameter.
DISTRIBUTIONS = ("uniform", "normal", "lognormal")
#: Runs above which a study needs ``--force`` (10^7 Case 2 runs: about 4 h on 2 cores and
#: 2 GB of results).
MAX_STUDY_RUNS = 10_000_000
#: Most runs of one batch (one task): its arrays stay below about 200 MB per worker.
MAX_BATCH_SIZE = 20_000

_SPREAD = _Range(0.0, lo_open=True, why="a spread must be positive")


@dataclass(frozen=True)
class ParameterDistribution:
    """One ``[study.parameters.<name>]`` table: the distribution of a sampled parameter."""

    distribution: str = _key(
        None, kind="str", choices=DISTRIBUTIONS, required=True, doc="distribution family"
    )
    low: float | None = _key(
        None, kind="float", doc="lower bound (truncation for normal, lognormal)"
    )
    high: float | None = _key(
        None, kind="float", doc="upper bound (truncation for normal, lognormal)"
    )
    mean: float | None = _key(None, kind="float", doc="mean (normal)")
    sd: float | None = _key(None, kind="float", check=_SPREAD, doc="standard deviation (normal)")
    median: float | None = _key(
        None, kind="float", check=_Range(0.0, lo_open=True), doc="median (lognormal), > 0"
    )
    sigma: float | None = _key(
        None, kind="float", check=_SPREAD, doc="standard deviation of the logarithm (lognormal)"
    )

    _NEEDS = {
        "uniform": ("low", "high"),
        "normal": ("mean", "sd"),
        "lognormal": ("median", "sigma"),
    }
    _ALLOWED = {
        "uniform": ("low", "high"),
        "normal": ("mean", "sd", "low", "high"),
        "lognormal": ("median", "sigma", "low", "high"),
    }

    def _finish(self, where: str) -> ParameterDistribution:
        kind = self.distribution
        missing = [k for k in self._NEEDS[kind] if getattr(self, k) is None]
        if missing:
            raise InputError(f"{where}: a {kind} distribution needs {', '.join(missing)}")
        extra = [
            k
            for k in ("low", "high", "mean", "sd", "median", "sigma")
            if getattr(self, k) is not None and k not in self._ALLOWED[kind]
        ]
        if extra:
            raise InputError(
                f"{where}: {', '.join(extra)} do not apply to a {kind} distribution "
                f"(allowed: {', '.join(self._ALLOWED[kind])})"
            )
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise InputError(
                f"{where}: low = {self.low!r} must be below high = {self.high!r} "
                "(the bounds exclude every value)"
            )
        return self


@dataclass(frozen=True)
class StudySection:
    """``[study]``: the design of ``spinestab study``."""

    design: str = _key(
        "auto",
        kind="str",
        choices=DESIGNS,
        doc="the [sweep] grid, a Monte-Carlo sample, or auto: Monte-Carlo when "
        "[study.parameters] is given, else the [sweep] grid",
    )
    runs: int = _key(
        1000,
        kind="int",
        check=_NON_NEGATIVE,
        doc="runs of a Monte-Carlo design; with sampling = 'saltelli' the base sample n "
        "(a power of 2), the study running n (d + 2) runs for d parameters",
    )
    seed: int = _key(0, kind="int", check=_NON_NEGATIVE, doc="seed of the sampling")
    sampling: str = _key("sobol", kind="str", choices=SAMPLINGS, doc="sampling of the unit cube")
    batch_size: int = _key(
        2000,
        kind="int",
        check=_Range(1.0, MAX_BATCH_SIZE),
        doc="runs per task (fixed by the design: results do not depend on the workers)",
    )
    parameters: dict = _key(
        kind=_Named(ParameterDistribution),
        factory=dict,
        doc="distribution per parameter, e.g. { gain = { distribution = 'uniform', "
        "low = 0.0, high = 2000.0 } }",
    )
    trajectories: int = _key(
        0,
        kind="int",
        check=_NON_NEGATIVE,
        doc="samples of the position error trajectory kept per run (0: none)",
    )

    @property
    def kind(self) -> str:
        """The design kind, ``"auto"`` resolved: ``"sweep"`` or ``"monte_carlo"``."""
        if self.design != "auto":
            return self.design
        return "monte_carlo" if self.parameters else "sweep"

    def n_runs(self, sweep_runs: int) -> int:
        """Runs of the study (``sweep_runs``: the runs of the scenario's ``[sweep]``)."""
        if self.kind == "sweep":
            return sweep_runs
        if self.sampling == "saltelli":
            return self.runs * (len(self.parameters) + 2)
        return self.runs

    def check(self, sweep_runs: int, *, force: bool = False) -> None:
        """Reject a design that cannot run (before any work).

        Raises
        ------
        InputError
            Zero runs, a sweep design without a ``[sweep]`` list, a Monte-Carlo design
            without parameters, a Saltelli design whose base sample is not a power of 2 of
            at least :data:`MIN_SALTELLI_RUNS` or that is not a Monte-Carlo design, or more
            than :data:`MAX_STUDY_RUNS` runs in all without ``force``.
        """
        if self.sampling == "saltelli":
            self._check_saltelli()
        if self.kind == "sweep":
            if sweep_runs == 0:
                raise InputError(
                    "study: no design: the scenario has neither [study.parameters] "
                    "(a Monte-Carlo design) nor a [sweep] list (a grid); give one"
                    if self.design == "auto"
                    else "study.design = 'sweep': the scenario has no [sweep] list; give one "
                    "or use design = 'monte_carlo' with [study.parameters]"
                )
            if self.parameters:
                raise InputError(
                    "study.parameters: a sweep design takes its values from [sweep]; "
                    "remove [study.parameters] or use design = 'monte_carlo'"
                )
        else:
            if not self.parameters:
                raise InputError(
                    "study: a Monte-Carlo design needs at least one [study.parameters.<name>] "
                    "table, e.g. gain = { distribution = 'uniform', low = 0.0, high = 2000.0 }"
                )
        n = self.n_runs(sweep_runs)
        if n == 0:
            raise InputError("study.runs = 0: a study needs at least one run")
        if n > MAX_STUDY_RUNS and not force:
            what = (
                f"study.runs = {self.runs} base samples x ({len(self.parameters)} + 2) = {n} runs"
                if self.sampling == "saltelli"
                else f"study.runs = {n}"
            )
            raise InputError(
                f"{what}: more than {MAX_STUDY_RUNS} runs (about "
                f"{math.ceil(n / MAX_STUDY_RUNS) * 4} h on 2 cores); pass --force to run it"
            )

    def _check_saltelli(self) -> None:
        """A Saltelli design: a Monte-Carlo design whose base sample n is a power of 2 (the
        balance of the Sobol' points A and B; :func:`scipy.stats.sobol_indices`), never
        rounded: the next power costs up to twice the runs, so the user chooses."""
        if self.kind == "sweep":
            raise InputError(
                "study.sampling = 'saltelli': Sobol' indices need a Monte-Carlo design with "
                "[study.parameters]; a sweep design takes its values from [sweep]"
            )
        n = self.runs
        if n != 0 and (n < MIN_SALTELLI_RUNS or n & (n - 1)):
            lower = 1 << (n.bit_length() - 1)
            choices = (
                f"{lower} or {2 * lower}" if lower >= MIN_SALTELLI_RUNS else str(MIN_SALTELLI_RUNS)
            )
            raise InputError(
                f"study.runs = {n}: with sampling = 'saltelli' the base sample n must be a "
                f"power of 2, at least {MIN_SALTELLI_RUNS} (the study runs n (d + 2)); "
                f"use {choices}"
            )


#: Runs per task of a chain study by default: a chain run costs about twenty single-joint
#: runs (1 s at 1 kHz: 45 ms against 2.4 ms of one core), so that a task takes about the
#: time of a single-joint one and a study of a few thousand runs still spreads over the
#: workers.
CHAIN_BATCH_SIZE = 100


@dataclass(frozen=True)
class ChainStudySection(StudySection):
    """``[study]`` of a chain scenario (:mod:`spinestab.study.chain_study`): the same keys,
    a smaller default ``batch_size``."""

    batch_size: int = _key(
        CHAIN_BATCH_SIZE,
        kind="int",
        check=_Range(1.0, MAX_BATCH_SIZE),
        doc="runs per task (fixed by the design: results do not depend on the workers); "
        "a chain run takes about twenty single-joint runs' time",
    )
