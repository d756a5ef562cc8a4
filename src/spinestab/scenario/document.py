"""Scenario files: a strict TOML schema loaded into typed, frozen dataclasses.

A scenario describes one feed-forward run: which model, which trunk and muscle constants,
which desired motion and which external moment. :func:`load_scenario` reads a file (or a
bundled scenario by name), :func:`build` turns it into SI objects for the core, and
:func:`scenario_to_toml` writes it back fully resolved (every default filled in, every
path absolute), so that the written file reruns the same computation bit for bit.

Values in the file carry their unit in the key name (``duration_s``, ``target_deg``);
degrees and MPa exist only here and are converted once, in :func:`build`, with the
constants and sign rules of :mod:`spinestab.conventions`. Angles and moments are given in
clinical directions: flexion positive, lateral bending to the right positive, axial
rotation to the left positive.

Schema (``docs/scenario.md`` has the same list with examples)
-------------------------------------------------------------
Top level
    ``name`` (str, default: the file's stem; letters, digits, ``_``, ``-``, ``.``),
    ``description`` (str, default ``""``).
``[model]``
    ``file`` (path to a muscle CSV, relative to the scenario file's folder; default: the
    bundled 48-muscle model).
``[trunk]``
    ``weight_N`` (> 0, default 350 N), ``com_m`` (3 numbers in T, default [0, 0.35, 0] m),
    ``inertia_kgm2`` (table ``{lateral_bend, axial_rotation, flexion}``, principal moments
    about T's X, Y, Z, each > 0, default 5.5, 0.3, 5.3 kg m^2) or ``inertia_matrix_kgm2``
    (3x3 symmetric positive definite, kg m^2, about L5-S1 in T axes); not both.
``[muscle]``
    ``specific_tension_MPa`` (> 0, default 0.55), ``active_shape`` (> 0, 0.45),
    ``passive_shape`` (> 0, 5.0), ``passive_strain`` (> 0, 0.6), ``max_velocity_per_s``
    (> 0, 10 optimal lengths per second), ``af`` (> 0, 0.25), ``flen`` (> 1, 1.4).
``[motion]`` with ``type = "point_to_point"`` (required table)
    ``start_deg`` and ``target_deg`` (tables ``{flexion, lateral_bend_right,
    axial_rotation_left}`` [deg], missing components 0; ``target_deg`` is required;
    flexion in [-30, 90], the others in [-45, 45]), ``duration_s`` (> 0, required),
    ``rate_hz`` (in (0, 100000], default 1000), ``hold_before_s`` and ``hold_after_s``
    (>= 0, default 0).
``[motion]`` with ``type = "samples"``
    ``file`` (CSV with ``time_s`` and any of ``flexion_deg``, ``lateral_bend_right_deg``,
    ``axial_rotation_left_deg``; missing angle columns are 0; required), ``rate_hz``
    (optional, default: the mean input rate), ``smoothing`` (optional, >= 0; default:
    generalised cross-validation; see :func:`spinestab.mechanics.motion.from_samples`).
``[motion]`` with ``type = "opensim"``
    ``file`` (OpenSim ``.mot``/``.sto``, :mod:`spinestab.io.storage`; required),
    ``flexion``, ``lateral_bend_right``, ``axial_rotation_left`` (signed sums of the file's
    coordinate columns, defaults ``"-lumbar_extension"``, ``"lumbar_bending"``,
    ``"lumbar_rotation"``: the coordinates of ``spinestab export-osim``), ``rate_hz`` and
    ``smoothing`` as for ``"samples"``.
``[external]``
    ``moment_Nm`` (table ``{flexion, lateral_bend_right, axial_rotation_left}`` [N·m],
    constant in the body frame T, default all 0).
``[optimization]``
    ``strict`` (bool, default false: failed frames are reported, not raised).
``[stability]``
    ``enabled`` (bool, default false), ``preset`` (``"paper"``: criterion eigenvalue,
    margin 0, no geometric or velocity term; explicit keys override), ``criterion``
    (``"energy"`` | ``"eigenvalue"``, default energy), ``margin_Nm_per_rad`` (energy only,
    default 1) or ``margin_per_s`` (eigenvalue only, default 0) -- the other criterion's
    key is an error --, ``damping_margin_Nms_per_rad`` (>= 0 or ``false`` for none,
    default 1e-3), ``stiffness`` (``"curve"`` | ``"bergmark"``, default curve), ``q``
    (> 0, Bergmark only, default 10), ``geometric`` and ``velocity`` (bool, default true).
``[analysis]``
    ``stiffness``, ``q``, ``geometric``, ``velocity``: the stiffness model of the
    stability measures every run reports; omitted keys take ``[stability]``'s values when
    it is enabled, else curve stiffness with both terms.
``[reflex]``
    ``enabled`` (bool, default false), ``gain`` (>= 0, default 300), ``activation_per_rate``
    (>= 0, default :data:`spinestab.forward.reflex.ACTIVATION_PER_RATE`), ``delay_ms`` (> 0, default
    20), ``continuous`` (bool, default false), ``groups`` and ``muscles`` (tables of
    overrides ``{ IL = { gain = 500.0, delay_ms = 30.0 } }`` by group or muscle name).
``[perturbation]``
    ``enabled`` (bool, default false), ``magnitude_Nm`` (>= 0, default 30), ``direction``
    (table ``{flexion, lateral_bend_right, axial_rotation_left}``, clinical signs, default
    ``{ flexion = 1 }``), ``frame`` (``"body"`` | ``"pelvis"``), ``onset_s`` (>= 0, default
    0.15), ``duration_s`` (> 0, default 0.07), ``shape`` (``"rectangular"`` |
    ``"half_sine"``).
``[simulation]``
    ``substeps`` (integer >= 1, default 1), ``interpolation`` (``"linear"`` | ``"zoh"``).
``[subject]``
    ``mass_kg`` (> 0, required), ``height_m`` (in [1.0, 2.3], required), ``sex``
    (``"male"`` | ``"female"``, default male): the model scaled to the subject
    (:mod:`spinestab.mechanics.subject`); excludes non-default ``[trunk]`` values.
``[[load]]`` (array of tables)
    ``type = "mass"``: ``mass_kg`` (in (0, 100], required), ``position_m`` (3 numbers from
    L5-S1, required), ``frame`` (``"trunk"`` | ``"ground"``, default trunk), ``name``;
    ``type = "force"``: ``point_m`` (trunk frame, required), ``force_N`` (3 numbers) or
    ``file`` (CSV ``time_s,force_x_N,force_y_N,force_z_N``), ``frame`` (``"ground"`` |
    ``"trunk"``, default ground), ``name``. Points must be within the subject's reach.
``[sweep]``
    lists ``gain``, ``delay_ms``, ``perturbation_magnitude_Nm``, ``perturbation_onset_s``,
    ``perturbation_duration_s`` and ``grid`` (bool, default true: every combination).
``[study]``
    the design of ``spinestab study`` (:mod:`spinestab.scenario.study`): ``design``
    (``"auto"`` | ``"monte_carlo"`` | ``"sweep"``), ``runs``, ``seed``, ``sampling`` (``"sobol"`` |
    ``"lhs"`` | ``"random"``), ``batch_size``, ``trajectories`` and
    ``[study.parameters.<name>]`` distributions; used by ``spinestab study`` only.

A scenario with ``[reflex]`` or ``[perturbation]`` enabled, or with a ``[sweep]`` list, also
runs the forward simulation from its feed-forward solution (:func:`build_forward`).

Extending the schema
--------------------
A new table is one frozen dataclass whose fields are declared with :func:`_key` (type,
unit, default, allowed range, description) plus one field of :class:`Scenario`; parsing,
the error messages, the resolved TOML and :func:`schema_keys` follow from the
declarations.
"""

from __future__ import annotations

import dataclasses
import os
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from spinestab.errors import InputError
from spinestab.io.text import read_text
from spinestab.scenario.forward import (
    PerturbationSection,
    ReflexSection,
    SimulationSection,
    SweepSection,
)
from spinestab.scenario.keys import (
    _check_name,
    _items,
    _key,
    _Named,
    _parse_table,
    _TableList,
)
from spinestab.scenario.loads import LOAD_TYPES, SubjectSection
from spinestab.scenario.sections import (
    AnalysisSection,
    ExternalSection,
    ModelSection,
    MuscleSection,
    OpenSimMotion,
    OptimizationSection,
    PointToPointMotion,
    SampledMotion,
    StabilitySection,
    TrunkSection,
)
from spinestab.scenario.study import StudySection

_MOTION_TYPES = {c.TYPE: c for c in (PointToPointMotion, SampledMotion, OpenSimMotion)}


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario (file units, as written in the TOML)."""

    name: str = _key("scenario", kind="str", doc="run name (default: the file's stem)")
    description: str = _key("", kind="str", doc="free text")
    model: ModelSection = _key(kind=ModelSection, factory=ModelSection, doc="muscle table")
    trunk: TrunkSection = _key(kind=TrunkSection, factory=TrunkSection, doc="rigid trunk")
    muscle: MuscleSection = _key(
        kind=MuscleSection, factory=MuscleSection, doc="Hill-model constants"
    )
    motion: PointToPointMotion | SampledMotion | OpenSimMotion = _key(
        None, kind=_MOTION_TYPES, required=True, doc="desired kinematics"
    )
    external: ExternalSection = _key(
        kind=ExternalSection, factory=ExternalSection, doc="external loads"
    )
    optimization: OptimizationSection = _key(
        kind=OptimizationSection, factory=OptimizationSection, doc="static-optimisation options"
    )
    stability: StabilitySection = _key(
        kind=StabilitySection, factory=StabilitySection, doc="stability constraint"
    )
    analysis: AnalysisSection = _key(
        kind=AnalysisSection,
        factory=AnalysisSection,
        doc="stiffness model of the reported stability measures",
    )
    reflex: ReflexSection = _key(
        kind=ReflexSection, factory=ReflexSection, doc="spindle feedback of the forward run"
    )
    perturbation: PerturbationSection = _key(
        kind=PerturbationSection, factory=PerturbationSection, doc="moment pulse of the forward run"
    )
    simulation: SimulationSection = _key(
        kind=SimulationSection, factory=SimulationSection, doc="forward integrator"
    )
    sweep: SweepSection = _key(
        kind=SweepSection, factory=SweepSection, doc="forward runs over lists of values"
    )
    subject: SubjectSection | None = _key(
        None, kind=SubjectSection, doc="subject the model is scaled to (omitted: none)"
    )
    load: tuple = _key((), kind=_TableList(LOAD_TYPES), doc="held masses and point forces")
    study: StudySection = _key(
        kind=StudySection, factory=StudySection, doc="design of a parameter study (spinestab study)"
    )

    @property
    def forward_enabled(self) -> bool:
        """True when the run includes the forward simulation: ``[reflex]`` or
        ``[perturbation]`` enabled, or a ``[sweep]`` list given."""
        return self.reflex.enabled or self.perturbation.enabled or self.sweep.active

    def _finish(self, where: str) -> Scenario:
        _check_name(self.name)
        if self.subject is not None and self.trunk != TrunkSection()._finish("trunk"):
            raise InputError(
                "[subject] sets the trunk from the subject's mass and height; remove the "
                "[trunk] values (or [subject])"
            )
        return dataclasses.replace(self, analysis=self.analysis.resolve("analysis", self.stability))


# --------------------------------------------------------------------------- parsing


def bundled_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``spinestab/data/scenarios``."""
    folder = resources.files("spinestab") / "data" / "scenarios"
    if not folder.is_dir():
        return []
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def scenario_file(path_or_name: str | os.PathLike) -> Path:
    """The file :func:`load_scenario` reads for ``path_or_name`` (a bundled scenario's
    inside the package); the same errors when there is none."""
    return _scenario_path(path_or_name)


def _scenario_path(path_or_name: str | os.PathLike) -> Path:
    p = Path(path_or_name)
    if p.is_file():
        return p
    name = str(path_or_name)
    if p.suffix == "" and os.sep not in name and "/" not in name:
        bundled = Path(str(resources.files("spinestab") / "data" / "scenarios" / f"{name}.toml"))
        if bundled.is_file():
            return bundled
    if p.is_dir():
        raise InputError(f"scenario {name!r} is a folder, not a scenario file (.toml)")
    raise InputError(
        f"no scenario file {name!r} (bundled scenarios: {', '.join(bundled_scenarios()) or 'none'})"
    )


def parse_scenario(
    data: dict, *, base_dir: str | os.PathLike, default_name: str = "scenario"
) -> Scenario:
    """Validate a scenario given as a dict (as from :func:`tomllib.loads`).

    Relative paths are resolved against ``base_dir``; a missing ``name`` becomes
    ``default_name``.
    """
    if "name" not in data:
        data = {"name": default_name, **data}
    return _parse_table(Scenario, data, "", Path(base_dir).resolve())


def with_motion_rate(scenario: Scenario, rate_hz: float) -> Scenario:
    """The same scenario with the motion sampled at ``rate_hz`` [Hz], validated as if the
    file had said so."""
    data = tomllib.loads(scenario_to_toml(scenario))
    data["motion"]["rate_hz"] = rate_hz
    return parse_scenario(data, base_dir="/")


def load_scenario(path_or_name: str | os.PathLike) -> Scenario:
    """Read and validate a scenario file, or a bundled scenario by name (e.g. ``"case1"``).

    Raises
    ------
    InputError
        On a missing file, TOML syntax errors, unknown keys (listing the allowed ones),
        wrong types and out-of-range values (naming the key path, value and range).
    """
    path = _scenario_path(path_or_name)
    text = read_text(path, "scenario file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML: {exc}") from None
    if "chain" in data:
        raise InputError(
            f"{path}: a scenario of the multi-level lumbar chain ([chain] table); "
            "`spinestab run` runs it, this command takes single-joint scenarios"
        )
    try:
        return parse_scenario(data, base_dir=path.parent, default_name=path.stem)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


# --------------------------------------------------------------------------- writing


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # repr round-trips exactly and is valid TOML
    if isinstance(value, int):
        return str(value)
    if isinstance(value, dict):
        if not value:
            return "{}"
        return (
            "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
        )
    if isinstance(value, (str, Path)):
        s = str(value)
        escaped = "".join(
            {'"': '\\"', "\\": "\\\\", "\n": "\\n", "\t": "\\t", "\r": "\\r"}.get(
                ch, ch if ch >= " " and ch != "\x7f" else f"\\u{ord(ch):04x}"
            )
            for ch in s
        )
        return f'"{escaped}"'
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if dataclasses.is_dataclass(value):
        items = _items(value)
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in items) + " }"
    raise TypeError(f"cannot write {value!r} as TOML")


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_value(key)


def scenario_to_toml(scenario) -> str:
    """The scenario (a :class:`Scenario` or a chain scenario) as TOML, fully resolved:
    defaults filled in, paths absolute.

    Loading the text back gives an equal scenario (floats are written with
    ``repr``, which round-trips exactly).
    """
    lines = ["# spinestab scenario, fully resolved (every default written out)."]
    tables = []
    for key, value in _items(scenario):
        if dataclasses.is_dataclass(value):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for key, table in tables:
        fields = dataclasses.fields(scenario)
        doc = fields[[f.name for f in fields].index(key)].metadata["doc"]
        lines += ["", f"[{key}]  # {doc}"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in _items(table)]
        if isinstance(table, ModelSection) and table.file is None:
            lines.append("# file omitted: the bundled model")
    return "\n".join(lines) + "\n"


def schema_keys() -> list[dict]:
    """Every scenario key: path, unit, default, allowed range and description (for docs)."""
    out = []

    def walk(cls, prefix):
        for f in dataclasses.fields(cls):
            meta = f.metadata
            path = f"{prefix}.{f.name}" if prefix else f.name
            kind = meta["kind"]
            kinds = (
                kind.values()
                if isinstance(kind, dict)
                else [kind]
                if isinstance(kind, type)
                else [kind.cls]
                if isinstance(kind, _Named)
                else kind.variants.values()
                if isinstance(kind, _TableList)
                else []
            )
            out.append(
                {
                    "path": path,
                    "unit": meta["unit"],
                    "doc": meta["doc"],
                    "required": meta["required"],
                    "range": str(meta["check"]) if meta["check"] else "",
                    "default": (None if f.default is dataclasses.MISSING else f.default),
                }
            )
            for sub in kinds:
                walk(sub, f"{path}.<name>" if isinstance(kind, _Named) else path)

    walk(Scenario, "")
    return out
