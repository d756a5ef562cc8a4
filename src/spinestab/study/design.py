"""Designs of parameter studies: the parameter values of every run, fixed before any run.

A :class:`Design` is a table of runs (``values``, one column per parameter, in file units)
with the fixed batches the engine runs them in (``batch_size`` runs each, the last one
shorter). It comes from the scenario's ``[sweep]`` grid or from a Monte-Carlo sample
(:func:`sample_design`): a point set in the unit cube -- scrambled Sobol' or Latin
hypercube from :mod:`scipy.stats.qmc` (Owen 1998; McKay et al. 1979), or pseudo-random
numbers from numpy's PCG64 -- mapped through each parameter's inverse distribution
function, truncated to its bounds: ``x = F^-1(F(low) + u (F(high) - F(low)))``.

A Saltelli design (``sampling = "saltelli"``, :func:`saltelli_values`) lays out the runs for
Sobol' indices (Saltelli et al. 2010, Comput. Phys. Commun. 181: 259-270, sec. 5): the
matrices A and B (n rows each: the two halves of one scrambled Sobol' point set in
(0, 1)^{2d}) and, for every parameter i, AB_i (A with column i taken from B), each
mapped through the same inverse distribution functions; the runs are the blocks
``A, B, AB_1, ..., AB_d`` of n rows, n (d + 2) in all.

The whole table is drawn here, once, from the seed: a run's values depend only on the
seed and the design, never on the number of workers or the order the batches finish.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass

import numpy as np
from scipy import stats
from scipy.stats import qmc

from spinestab.conventions import MS_TO_S
from spinestab.errors import InputError
from spinestab.mechanics.model import Model
from spinestab.mechanics.motion import Motion
from spinestab.scenario.chain import ChainScenario
from spinestab.scenario.document import Scenario
from spinestab.scenario.keys import MPA_TO_PA
from spinestab.scenario.study import ParameterDistribution

__all__ = [
    "Design",
    "allowed_parameters",
    "distribution_ppf",
    "central_inertia",
    "is_feedforward_parameter",
    "model_for_run",
    "sample_design",
    "saltelli_unit",
    "saltelli_values",
]

#: The run order of a Saltelli design, as the store records it.
SALTELLI_LAYOUT = (
    "blocks of n runs: A, B, then AB_i for each parameter i in the order of 'parameters' "
    "(A with parameter i from B)"
)

#: Smallest probability a truncated distribution must keep inside its bounds.
MIN_MASS = 1e-9

#: Sweep columns (SI, :data:`spinestab.forward.sweep.PARAMETERS`) -> study names and the
#: factor from SI to file units.
_SWEEP_NAMES = {
    "gain": ("gain", 1.0),
    "delay": ("delay_ms", 1.0 / MS_TO_S),
    "perturbation_magnitude": ("perturbation_magnitude_Nm", 1.0),
    "perturbation_onset": ("perturbation_onset_s", 1.0),
    "perturbation_duration": ("perturbation_duration_s", 1.0),
}


@dataclass(frozen=True)
class Design:
    """The runs of a study.

    Attributes
    ----------
    kind : ``"sweep"`` or ``"monte_carlo"``.
    names : parameter names (file units: ``gain``, ``delay_ms_MF``, ...), one per column.
    values : (n_runs, n_parameters) values in file units.
    batch_size : runs per batch; batch ``b`` holds runs ``[b * batch_size, (b+1) * batch_size)``.
    seed, sampling : of a Monte-Carlo design (``None`` for a sweep).
    description : JSON-ready description (distributions or grid lists).
    grid_shape : lengths of the grid lists of a sweep with ``grid = true``, else None.
    saltelli_n : the base sample n of a Saltelli design (runs ``A, B, AB_1 ... AB_d`` in
        blocks of n, :func:`saltelli_values`), else None.
    """

    kind: str
    names: tuple[str, ...]
    values: np.ndarray
    batch_size: int
    seed: int | None
    sampling: str | None
    description: dict
    grid_shape: tuple[int, ...] | None = None
    saltelli_n: int | None = None

    @property
    def n_runs(self) -> int:
        return int(self.values.shape[0])

    @property
    def n_batches(self) -> int:
        return math.ceil(self.n_runs / self.batch_size)

    def batch(self, b: int) -> slice:
        """Runs of batch ``b``."""
        return slice(b * self.batch_size, min(self.n_runs, (b + 1) * self.batch_size))

    def columns(self, sl: slice = slice(None)) -> dict[str, np.ndarray]:
        """Parameter name -> values of the runs ``sl``."""
        return {n: self.values[sl, i] for i, n in enumerate(self.names)}

    def fingerprint(self) -> str:
        """SHA-256 of the design's description and values (resuming checks it)."""
        h = hashlib.sha256(json.dumps(self.description, sort_keys=True).encode())
        h.update(json.dumps([self.kind, self.names, self.batch_size]).encode())
        h.update(np.ascontiguousarray(self.values).tobytes())
        return h.hexdigest()


# ------------------------------------------------------------------------- parameters


def allowed_parameters(model: Model) -> tuple[str, ...]:
    """Every parameter name a study of ``model`` may sample."""
    groups = model.group_names
    return (
        "fmax_scale",
        *(f"fmax_scale_{g}" for g in groups),
        "lopt_scale",
        *(f"lopt_scale_{g}" for g in groups),
        "specific_tension_MPa",
        "trunk_mass_scale",
        "com_height_scale",
        "inertia_scale",
        "gain",
        *(f"gain_{g}" for g in groups),
        "delay_ms",
        *(f"delay_ms_{g}" for g in groups),
        "perturbation_magnitude_Nm",
        "perturbation_onset_s",
        "perturbation_duration_s",
        "perturbation_direction_deg",
    )


def _admissible(name: str, motion: Motion, step_ms: float) -> tuple[float, float, str]:
    """Values a parameter may take: (low, high, reason), low inclusive."""
    start, end = float(motion.time[0]), float(motion.time[-1])
    if name.startswith("gain"):
        return 0.0, math.inf, "a gain is >= 0"
    if "scale" in name:
        return 0.0, math.inf, "a scale factor is > 0"
    if name == "specific_tension_MPa":
        return 0.0, math.inf, "a specific tension is > 0"
    if name == "perturbation_direction_deg":
        return -180.0, 180.0, "a direction angle lies in [-180, 180] degrees"
    if name.startswith("delay_ms"):
        return (
            step_ms,
            (end - start) / MS_TO_S,
            "a delay is at least one integration step and shorter than the motion",
        )
    if name == "perturbation_magnitude_Nm":
        return 0.0, math.inf, "a magnitude is >= 0"
    if name == "perturbation_onset_s":
        return start, end, "the pulse must start within the motion"
    return 0.0, math.inf, "a duration is > 0"


#: Model parameters that are not per-group scales.
_MODEL_PARAMETERS = (
    "specific_tension_MPa",
    "trunk_mass_scale",
    "com_height_scale",
    "inertia_scale",
)


def is_feedforward_parameter(name: str) -> bool:
    """Whether parameter ``name`` changes the model, hence each run's feed-forward solution."""
    return name.startswith(("fmax_scale", "lopt_scale")) or name in _MODEL_PARAMETERS


def _parallel_axis(mass: float, com: np.ndarray) -> np.ndarray:
    """Inertia of a point mass at ``com`` about the origin, m (|c|^2 E - c c^T). [kg m^2]"""
    return mass * (float(com @ com) * np.eye(3) - np.outer(com, com))


def central_inertia(model: Model) -> np.ndarray:
    """The trunk's inertia tensor about its centre of mass (T axes), from its inertia about
    L5-S1 by the parallel-axis theorem. [kg m^2]"""
    b = model.body
    return b.inertia_T - _parallel_axis(b.mass, b.com_T)


def model_for_run(model: Model, col: dict[str, float]) -> Model:
    """The model of one run: ``model`` with the run's model parameters ``col`` (file units)
    applied; a new validated model (``model`` is immutable).

    * ``fmax_scale``, ``fmax_scale_<GROUP>``: PCSA (hence f_max = sigma PCSA) of every
      muscle, then of one group;
    * ``lopt_scale``, ``lopt_scale_<GROUP>``: optimal length and passive slack length
      together (their ratio, hence the passive curve's shape, stays), of every muscle, then
      of one group;
    * ``specific_tension_MPa``: sigma itself (f_max = sigma PCSA: the same as
      ``fmax_scale = sigma / sigma_model``; both may be given, they multiply);
    * ``trunk_mass_scale``: mass and inertia about L5-S1 together (a uniformly denser
      trunk), applied first;
    * ``com_height_scale``: the COM's component along the trunk's long axis Y;
      ``inertia_scale``: the inertia about the COM (the squared radii of gyration). The
      inertia about L5-S1 follows by the parallel-axis theorem, with the central inertia
      kept (times ``inertia_scale``) and the mass unchanged.
    """
    m = model
    pcsa = np.array(m.muscles.pcsa, dtype=float)
    if "fmax_scale" in col:
        pcsa = pcsa * col["fmax_scale"]
    for g in m.group_names:
        if f"fmax_scale_{g}" in col:
            pcsa = np.where(m.group_mask(g), pcsa * col[f"fmax_scale_{g}"], pcsa)
    changes: dict = {"muscles": {"pcsa": pcsa}}
    lopt = [n for n in col if n.startswith("lopt_scale")]
    if lopt:
        f = np.full(m.n_muscles, col.get("lopt_scale", 1.0))
        for g in m.group_names:
            if f"lopt_scale_{g}" in col:
                f = np.where(m.group_mask(g), f * col[f"lopt_scale_{g}"], f)
        changes["muscles"]["optimal_length"] = m.muscles.optimal_length * f
        changes["muscles"]["passive_slack_length"] = m.muscles.passive_slack_length * f
    if "specific_tension_MPa" in col:
        changes["params"] = {"specific_tension": col["specific_tension_MPa"] * MPA_TO_PA}
    body: dict = {}
    mass, inertia = m.body.mass, m.body.inertia_T
    if "trunk_mass_scale" in col:
        s = col["trunk_mass_scale"]
        mass, inertia = mass * s, inertia * s
        body = {"mass": mass, "inertia_T": inertia}
    if "com_height_scale" in col or "inertia_scale" in col:
        com = np.array(m.body.com_T, dtype=float)
        central = inertia - _parallel_axis(mass, com)
        central = central * col.get("inertia_scale", 1.0)
        com[1] *= col.get("com_height_scale", 1.0)
        body.update(com_T=com, inertia_T=central + _parallel_axis(mass, com))
    if body:
        changes["body"] = body
    return m.replace(**changes)


def _frozen(d: ParameterDistribution):
    """The scipy distribution of ``d`` (untruncated)."""
    if d.distribution == "uniform":
        assert d.low is not None and d.high is not None
        return stats.uniform(loc=d.low, scale=d.high - d.low)
    if d.distribution == "normal":
        return stats.norm(loc=d.mean, scale=d.sd)
    return stats.lognorm(s=d.sigma, scale=d.median)


def distribution_ppf(d: ParameterDistribution, u: np.ndarray) -> np.ndarray:
    """Values of distribution ``d`` truncated to ``[low, high]`` at probabilities ``u`` in
    (0, 1): ``F^-1(F(low) + u (F(high) - F(low)))``."""
    dist = _frozen(d)
    lo = 0.0 if d.low is None else float(dist.cdf(d.low))
    hi = 1.0 if d.high is None else float(dist.cdf(d.high))
    x = dist.ppf(lo + np.asarray(u) * (hi - lo))
    if d.low is not None or d.high is not None:
        x = np.clip(x, -np.inf if d.low is None else d.low, np.inf if d.high is None else d.high)
    return x


def _check_distribution(name: str, d: ParameterDistribution, adm, where: str) -> None:
    dist = _frozen(d)
    lo = 0.0 if d.low is None else float(dist.cdf(d.low))
    hi = 1.0 if d.high is None else float(dist.cdf(d.high))
    if not hi - lo > MIN_MASS:
        raise InputError(
            f"{where}: the bounds [{d.low}, {d.high}] exclude (almost) every value of the "
            f"{d.distribution} distribution (probability {max(hi - lo, 0.0):.3g} inside); "
            "move the bounds or the distribution"
        )
    # The support after truncation must lie in the parameter's admissible range.
    support_lo = float(distribution_ppf(d, np.array([0.0]))[0])
    support_hi = float(distribution_ppf(d, np.array([1.0]))[0])
    a_lo, a_hi, why = adm
    strict_lo = name in ("perturbation_duration_s", "specific_tension_MPa") or "scale" in name
    bad_lo = support_lo <= a_lo if strict_lo else support_lo < a_lo - 1e-9 * abs(a_lo)
    closed_hi = name == "perturbation_direction_deg"  # +-180 deg: the same direction
    bad_hi = math.isfinite(a_hi) and not (support_hi <= a_hi if closed_hi else support_hi < a_hi)
    if bad_lo or bad_hi:
        close = "]" if closed_hi or not math.isfinite(a_hi) else ")"
        raise InputError(
            f"{where}: values from {support_lo:g} to {support_hi:g} leave the allowed range "
            f"{'(' if strict_lo else '['}{a_lo:g}, {a_hi:g}{close} "
            f"({why}); set low and high inside it"
        )


def _check_central_inertia(model: Model, names: list[str]) -> None:
    """Moving the COM or scaling the inertia keeps the central inertia, which must be that
    of a body (positive definite)."""
    if not names:
        return
    eig = np.linalg.eigvalsh(central_inertia(model))
    if eig.min() <= 0:
        raise InputError(
            f"study.parameters.{names[0]}: the trunk's inertia about its centre of mass "
            f"(inertia about L5-S1 minus m d^2) has eigenvalues {np.round(eig, 4).tolist()} "
            "kg m^2, not all > 0, so it is not that of a body; give a [trunk] inertia at least "
            "m d^2 about every axis"
        )


# ------------------------------------------------------------------------- sampling


def _unit_cube(sampling: str, n: int, d: int, seed: int) -> np.ndarray:
    """(n, d) points in (0, 1)^d."""
    if sampling == "sobol":
        # Scrambled Sobol' points keep their balance for any n; the warning about n not
        # being a power of 2 concerns the integration error bound only.
        eng = qmc.Sobol(d, scramble=True, seed=np.random.default_rng(seed))
        m = math.ceil(math.log2(max(n, 1)))
        u = eng.random_base2(m)[:n]
    elif sampling == "lhs":
        u = qmc.LatinHypercube(d, seed=np.random.default_rng(seed)).random(n)
    else:
        u = np.random.default_rng(seed).random((n, d))
    # Scrambled points are never exactly 0; guard the ends of the inverse CDFs anyway.
    return np.clip(u, np.finfo(float).tiny, 1.0 - np.finfo(float).eps)


def saltelli_unit(n: int, d: int, seed: int) -> np.ndarray:
    """Saltelli's layout in the unit cube: (n (d + 2), d) points, the blocks A, B, AB_1 ...
    AB_d of n rows (Saltelli et al. 2010, sec. 5).

    A and B are the first and last d columns of n scrambled Sobol' points in (0, 1)^{2d}
    (as :func:`scipy.stats.sobol_indices` draws them), so that they are independent and
    each balanced; AB_i is A with its column i from B. ``n`` must be a power of 2.
    """
    if n < 1 or n & (n - 1):
        raise ValueError(f"a Saltelli design needs n a power of 2, got {n}")
    eng = qmc.Sobol(2 * d, scramble=True, seed=np.random.default_rng(seed))
    u = eng.random_base2(int(n).bit_length() - 1)
    # Scrambled points are never exactly 0; guard the ends of the inverse CDFs anyway.
    u = np.clip(u, np.finfo(float).tiny, 1.0 - np.finfo(float).eps)
    a, b = u[:, :d], u[:, d:]
    blocks = [a, b]
    for i in range(d):
        ab = a.copy()
        ab[:, i] = b[:, i]
        blocks.append(ab)
    return np.concatenate(blocks)


def saltelli_values(dists: list[ParameterDistribution], n: int, seed: int) -> np.ndarray:
    """The runs of a Saltelli design of parameters with distributions ``dists`` (file
    units): :func:`saltelli_unit` through each parameter's truncated inverse distribution
    function (:func:`distribution_ppf`), (n (len(dists) + 2), len(dists))."""
    u = saltelli_unit(n, len(dists), seed)
    return np.column_stack([distribution_ppf(d, u[:, i]) for i, d in enumerate(dists)])


def sample_design(
    scenario: Scenario | ChainScenario,
    model: Model | None,
    motion: Motion,
    *,
    sweep_columns: dict[str, np.ndarray] | None = None,
    grid_shape: tuple[int, ...] | None = None,
    step_s: float,
    force: bool = False,
    allowed: tuple[str, ...] | None = None,
) -> Design:
    """The design of ``scenario``'s ``[study]`` table, checked before any run.

    ``scenario`` is a :class:`~spinestab.scenario.document.Scenario` or a chain scenario
    (both have ``[sweep]`` and ``[study]``); ``sweep_columns`` are the SI columns of its
    ``[sweep]`` (:meth:`spinestab.forward.sweep.SweepSpec.columns`), needed by a sweep
    design; ``step_s`` is the integration step (the shortest admissible delay);
    ``allowed`` the parameters a Monte-Carlo design may sample (default: those of the
    single-joint ``model``, :func:`allowed_parameters`).

    Raises
    ------
    InputError
        Unknown parameter, distribution outside the parameter's range, bounds that exclude
        every value, zero runs, or too many runs without ``force``
        (:meth:`spinestab.scenario.study.StudySection.check`).
    """
    st = scenario.study
    sweep_runs = 0 if sweep_columns is None else len(next(iter(sweep_columns.values())))
    st.check(sweep_runs, force=force)
    if st.kind == "sweep":
        assert sweep_columns is not None
        varied = [
            k for k in _SWEEP_NAMES if getattr(scenario.sweep, _SWEEP_NAMES[k][0]) is not None
        ]
        names = tuple(_SWEEP_NAMES[k][0] for k in varied)
        values = np.column_stack([sweep_columns[k] * _SWEEP_NAMES[k][1] for k in varied])
        description = {
            "kind": "sweep",
            "grid": scenario.sweep.grid,
            "lists": {n: list(getattr(scenario.sweep, n)) for n in names},
        }
        return Design("sweep", names, values, st.batch_size, None, None, description, grid_shape)
    if allowed is None:
        assert model is not None
        allowed = allowed_parameters(model)
    unknown = [n for n in st.parameters if n not in allowed]
    if unknown:
        raise InputError(
            f"study.parameters.{unknown[0]}: unknown parameter; allowed: {', '.join(allowed)}"
        )
    names = tuple(n for n in allowed if n in st.parameters)  # a fixed order
    step_ms = step_s / MS_TO_S
    inertial = [n for n in names if n in ("com_height_scale", "inertia_scale")]
    if inertial:
        assert model is not None  # only a single-joint model has these parameters
        _check_central_inertia(model, inertial)
    for n in names:
        _check_distribution(
            n, st.parameters[n], _admissible(n, motion, step_ms), f"study.parameters.{n}"
        )
    saltelli_n = None
    if st.sampling == "saltelli":
        saltelli_n = st.runs
        values = saltelli_values([st.parameters[n] for n in names], st.runs, st.seed)
    else:
        u = _unit_cube(st.sampling, st.runs, len(names), st.seed)
        values = np.column_stack(
            [distribution_ppf(st.parameters[n], u[:, i]) for i, n in enumerate(names)]
        )
    description = {
        "kind": "monte_carlo",
        "runs": st.runs,
        "seed": st.seed,
        "sampling": st.sampling,
        "parameters": {
            n: {k: v for k, v in vars(st.parameters[n]).items() if v is not None} for n in names
        },
    }
    if saltelli_n is not None:
        description["layout"] = SALTELLI_LAYOUT
    return Design(
        "monte_carlo",
        names,
        values,
        st.batch_size,
        st.seed,
        st.sampling,
        description,
        saltelli_n=saltelli_n,
    )
