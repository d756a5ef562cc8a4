"""Scenario tables of the feed-forward run: model, trunk, muscle, motion, external,
optimisation, stability and analysis (see :mod:`spinestab.scenario.document` for the schema)."""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from spinestab.conventions import (
    CLINICAL_ANGLE_NAMES,
    DEG_TO_RAD,
    GRAVITY,
    MOMENT_CLINICAL_NAMES,
    from_clinical,
    from_clinical_deg,
    moment_from_clinical,
)
from spinestab.errors import InputError, SpinestabWarning
from spinestab.io.samples import read_samples
from spinestab.io.storage import coordinate_sum, read_storage
from spinestab.mechanics import motion as motion_mod
from spinestab.mechanics.model import MuscleParameters, TrunkBody
from spinestab.mechanics.stability import StiffnessModel
from spinestab.optimize.static import StabilityConstraint
from spinestab.scenario.keys import (
    _BERGMARK_Q,
    _NON_NEGATIVE,
    _POSITIVE,
    _RATE,
    MAX_SPECIFIC_TENSION_MPA,
    MPA_TO_PA,
    POSTURE_RANGE_DEG,
    _check_frames,
    _key,
    _Range,
)


def _angle_key(name: str, unit: str = "deg"):
    lo, hi = POSTURE_RANGE_DEG[name]
    why = (
        "the posture cannot be reached: it is outside the model's valid range, where "
        "the straight-line muscle paths and the Cardan map are trusted"
    )
    return _key(
        0.0,
        kind="float",
        unit=unit,
        doc=f"{name.replace('_', ' ')} angle",
        check=_Range(lo, hi, why=why),
    )


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class PostureDeg:
    """A trunk posture in clinical angles [deg]."""

    flexion: float = _angle_key("flexion")
    lateral_bend_right: float = _angle_key("lateral_bend_right")
    axial_rotation_left: float = _angle_key("axial_rotation_left")

    def q(self) -> np.ndarray:
        """Generalised coordinates (3,). [rad]"""
        return from_clinical_deg([getattr(self, c) for c in CLINICAL_ANGLE_NAMES])


def _clinical_to_axes(obj) -> np.ndarray:
    """(X, Y, Z) components (3,) of a table with clinical components (moment sign rules)."""
    return moment_from_clinical([getattr(obj, c) for c in MOMENT_CLINICAL_NAMES])


@dataclass(frozen=True)
class ClinicalMoment:
    """A moment in clinical directions [N·m]."""

    flexion: float = _key(0.0, kind="float", unit="N·m", doc="flexor moment")
    lateral_bend_right: float = _key(
        0.0, kind="float", unit="N·m", doc="moment bending the trunk to the right"
    )
    axial_rotation_left: float = _key(
        0.0, kind="float", unit="N·m", doc="moment turning the trunk to the left"
    )

    def body_frame(self) -> np.ndarray:
        """T components (X, Y, Z), shape (3,). [N·m]"""
        return _clinical_to_axes(self)


_BODY = TrunkBody()
_PARAMS = MuscleParameters()


@dataclass(frozen=True)
class PrincipalInertia:
    """Principal moments of inertia about L5-S1 along T's X, Y, Z. [kg m^2]"""

    lateral_bend: float = _key(
        float(_BODY.inertia_T[0, 0]),
        kind="float",
        unit="kg m^2",
        doc="about X (anterior)",
        check=_POSITIVE,
    )
    axial_rotation: float = _key(
        float(_BODY.inertia_T[1, 1]),
        kind="float",
        unit="kg m^2",
        doc="about Y (superior)",
        check=_POSITIVE,
    )
    flexion: float = _key(
        float(_BODY.inertia_T[2, 2]),
        kind="float",
        unit="kg m^2",
        doc="about Z (right)",
        check=_POSITIVE,
    )


@dataclass(frozen=True)
class ModelSection:
    """``[model]``: the muscle table."""

    file: Path | None = _key(
        None, kind="path", doc="muscle CSV, relative to the scenario file; omitted: bundled model"
    )


@dataclass(frozen=True)
class TrunkSection:
    """``[trunk]``: the rigid trunk above L5-S1 (defaults:
    :class:`~spinestab.mechanics.model.TrunkBody`)."""

    weight_N: float = _key(
        float(_BODY.mass * GRAVITY), kind="float", unit="N", doc="trunk weight", check=_POSITIVE
    )
    com_m: tuple[float, float, float] = _key(
        tuple(map(float, _BODY.com_T)), kind="vec3", unit="m", doc="centre of mass in T (X, Y, Z)"
    )
    inertia_kgm2: PrincipalInertia | None = _key(
        None, kind=PrincipalInertia, unit="kg m^2", doc="principal moments about T's axes"
    )
    inertia_matrix_kgm2: tuple | None = _key(
        None, kind="mat3", unit="kg m^2", doc="full inertia tensor about L5-S1, T axes"
    )

    def _finish(self, where: str) -> TrunkSection:
        if self.inertia_kgm2 is not None and self.inertia_matrix_kgm2 is not None:
            raise InputError(f"{where}: give inertia_kgm2 or inertia_matrix_kgm2, not both")
        if self.inertia_matrix_kgm2 is None:
            if self.inertia_kgm2 is None:
                return dataclasses.replace(self, inertia_kgm2=PrincipalInertia())
            return self
        J = np.array(self.inertia_matrix_kgm2)
        if not np.allclose(J, J.T, rtol=0, atol=1e-12) or np.linalg.eigvalsh(J).min() <= 0:
            raise InputError(
                f"{where}.inertia_matrix_kgm2 = {J.tolist()} kg m^2: must be "
                "symmetric positive definite"
            )
        return self

    def body(self) -> TrunkBody:
        """The SI :class:`~spinestab.mechanics.model.TrunkBody`."""
        if self.inertia_matrix_kgm2 is not None:
            inertia = np.array(self.inertia_matrix_kgm2, dtype=float)
        else:
            p = self.inertia_kgm2
            assert p is not None  # resolved by _finish
            inertia = np.diag([p.lateral_bend, p.axial_rotation, p.flexion])
        return TrunkBody(
            mass=self.weight_N / GRAVITY, com_T=np.array(self.com_m), inertia_T=inertia
        )


@dataclass(frozen=True)
class MuscleSection:
    """``[muscle]``: Hill-model constants (defaults:
    :class:`~spinestab.mechanics.model.MuscleParameters`)."""

    specific_tension_MPa: float = _key(
        _PARAMS.specific_tension / MPA_TO_PA,
        kind="float",
        unit="MPa",
        doc="maximum isometric stress",
        check=_Range(
            0.0,
            MAX_SPECIFIC_TENSION_MPA,
            lo_open=True,
            why="the stress of skeletal muscle is below about 1.5 MPa (Pa typed as MPa?)",
        ),
    )
    active_shape: float = _key(
        _PARAMS.active_shape,
        kind="float",
        unit="-",
        doc="width of the active force-length Gaussian",
        check=_POSITIVE,
    )
    passive_shape: float = _key(
        _PARAMS.passive_shape,
        kind="float",
        unit="-",
        doc="exponential shape of the passive curve",
        check=_POSITIVE,
    )
    passive_strain: float = _key(
        _PARAMS.passive_strain,
        kind="float",
        unit="-",
        doc="passive strain at which passive force reaches f_max",
        check=_POSITIVE,
    )
    max_velocity_per_s: float = _key(
        _PARAMS.max_velocity,
        kind="float",
        unit="1/s",
        doc="maximum shortening velocity, optimal lengths per second",
        check=_POSITIVE,
    )
    af: float = _key(
        _PARAMS.af,
        kind="float",
        unit="-",
        doc="concentric force-velocity shape factor",
        check=_POSITIVE,
    )
    flen: float = _key(
        _PARAMS.flen,
        kind="float",
        unit="-",
        doc="maximum normalised eccentric force",
        check=_Range(1.0, lo_open=True),
    )

    def params(self) -> MuscleParameters:
        """The SI :class:`~spinestab.mechanics.model.MuscleParameters`."""
        return MuscleParameters(
            specific_tension=self.specific_tension_MPa * MPA_TO_PA,
            active_shape=self.active_shape,
            passive_shape=self.passive_shape,
            passive_strain=self.passive_strain,
            max_velocity=self.max_velocity_per_s,
            af=self.af,
            flen=self.flen,
        )


@dataclass(frozen=True)
class PointToPointMotion:
    """``[motion]`` with ``type = "point_to_point"``: rest-to-rest, sinusoidal acceleration."""

    TYPE: ClassVar[str] = "point_to_point"
    type: str = _key(TYPE, kind="str", doc='"point_to_point"')
    start_deg: PostureDeg = _key(
        kind=PostureDeg, unit="deg", factory=PostureDeg, doc="start posture"
    )
    target_deg: PostureDeg = _key(
        kind=PostureDeg, unit="deg", factory=PostureDeg, required=True, doc="target posture"
    )
    duration_s: float = _key(
        1.0, kind="float", unit="s", doc="movement time", check=_POSITIVE, required=True
    )
    rate_hz: float = _key(1000.0, kind="float", unit="Hz", doc="sampling rate", check=_RATE)
    hold_before_s: float = _key(
        0.0, kind="float", unit="s", doc="rest at the start posture", check=_NON_NEGATIVE
    )
    hold_after_s: float = _key(
        0.0, kind="float", unit="s", doc="rest at the target", check=_NON_NEGATIVE
    )

    def _finish(self, where: str) -> PointToPointMotion:
        total = self.hold_before_s + self.duration_s + self.hold_after_s
        _check_frames(total * self.rate_hz + 1.0, where)
        if round(self.duration_s * self.rate_hz) < 1:
            raise InputError(
                f"{where}.duration_s = {self.duration_s!r} s is shorter than one sample "
                f"interval at rate_hz = {self.rate_hz:g} Hz; the movement needs "
                f"duration_s >= {1.0 / self.rate_hz:g} s"
            )
        return self

    def motion(self, where: str = "motion") -> motion_mod.Motion:
        """The sampled :class:`~spinestab.mechanics.motion.Motion` (SI)."""
        return motion_mod.point_to_point(
            self.start_deg.q(),
            self.target_deg.q(),
            duration=self.duration_s,
            rate_hz=self.rate_hz,
            hold_before=self.hold_before_s,
            hold_after=self.hold_after_s,
        )


def _sample_rate_key():
    return _key(
        None, kind="float", unit="Hz", check=_RATE, doc="output rate; omitted: the mean input rate"
    )


def _smoothing_key():
    return _key(
        None,
        kind="float",
        unit="rad^2 s^3",
        check=_NON_NEGATIVE,
        doc="spline penalty; omitted: generalised cross-validation",
    )


def _smoothed(section, time, q, where: str) -> motion_mod.Motion:
    """The spline-smoothed motion of sampled coordinates q [rad] (``[motion]`` types
    ``"samples"`` and ``"opensim"``), with the frame-count checks."""
    if section.rate_hz is not None:
        _check_frames((time[-1] - time[0]) * section.rate_hz + 1.0, where)
    try:
        m = motion_mod.from_samples(time, q, rate_hz=section.rate_hz, smoothing=section.smoothing)
    except ValueError as exc:
        raise InputError(f"{where}.file {str(section.file)!r}: {exc}") from None
    _check_frames(m.n_frames, where)
    return m


@dataclass(frozen=True)
class SampledMotion:
    """``[motion]`` with ``type = "samples"``: measured angles, spline-smoothed."""

    TYPE: ClassVar[str] = "samples"
    type: str = _key(TYPE, kind="str", doc='"samples"')
    file: Path | None = _key(
        None,
        kind="path",
        required=True,
        doc="CSV: time_s and flexion_deg, lateral_bend_right_deg, "
        "axial_rotation_left_deg (missing angle columns are 0)",
    )
    rate_hz: float | None = _sample_rate_key()
    smoothing: float | None = _smoothing_key()

    def motion(self, where: str = "motion") -> motion_mod.Motion:
        """Read the file; the smoothed :class:`~spinestab.mechanics.motion.Motion` (SI)."""
        assert self.file is not None  # a required key
        time, angles = read_samples(self.file)
        return _smoothed(self, time, from_clinical_deg(angles), where)


def _coordinate_key(default: str, what: str):
    return _key(
        default,
        kind="str",
        doc=f"{what}: a signed sum of the file's coordinate columns (levels of a "
        "multi-level lumbar model are added), '' for none",
    )


@dataclass(frozen=True)
class OpenSimMotion:
    """``[motion]`` with ``type = "opensim"``: coordinates of an OpenSim ``.mot``/``.sto``
    (inverse kinematics, or a model's coordinates), spline-smoothed as ``"samples"``.

    Each clinical angle is a signed sum of the file's coordinate columns: the defaults are
    the coordinates of ``spinestab export-osim`` (``lumbar_extension`` is extension, so
    flexion is its negative); for a model with an independent coordinate per lumbar level
    add the levels, e.g. ``flexion = "-L5_S1_flexion - L4_L5_flexion - ..."``, or name one
    coordinate (docs/interop.md).
    """

    TYPE: ClassVar[str] = "opensim"
    type: str = _key(TYPE, kind="str", doc='"opensim"')
    file: Path | None = _key(
        None, kind="path", required=True, doc="OpenSim .mot or .sto file (time and coordinates)"
    )
    flexion: str = _coordinate_key("-lumbar_extension", "flexion")
    lateral_bend_right: str = _coordinate_key("lumbar_bending", "right lateral bending")
    axial_rotation_left: str = _coordinate_key("lumbar_rotation", "left axial rotation")
    rate_hz: float | None = _sample_rate_key()
    smoothing: float | None = _smoothing_key()

    def motion(self, where: str = "motion") -> motion_mod.Motion:
        """Read the file; the smoothed :class:`~spinestab.mechanics.motion.Motion` (SI)."""
        assert self.file is not None  # a required key
        table = read_storage(self.file)
        if table.in_degrees is None:
            warnings.warn(
                f"{where}.file {str(self.file)!r}: the header has no inDegrees; its angles "
                "are read as radians, as OpenSim reads them",
                SpinestabWarning,
                stacklevel=2,
            )
        scale = DEG_TO_RAD if table.in_degrees else 1.0
        angles = np.stack(
            [
                coordinate_sum(table, getattr(self, c), f"{where}.{c}") * scale
                for c in CLINICAL_ANGLE_NAMES
            ],
            axis=1,
        )
        return _smoothed(self, table.time, from_clinical(angles), where)


@dataclass(frozen=True)
class ExternalSection:
    """``[external]``: loads other than gravity."""

    moment_Nm: ClinicalMoment = _key(
        kind=ClinicalMoment,
        unit="N·m",
        factory=ClinicalMoment,
        doc="constant external moment in the body frame",
    )


@dataclass(frozen=True)
class OptimizationSection:
    """``[optimization]``: static-optimisation options."""

    strict: bool = _key(False, kind="bool", doc="stop at the first failed frame")


#: Stiffness models of :class:`~spinestab.mechanics.stability.StiffnessModel`.
STIFFNESS_KINDS = ("curve", "bergmark")
#: Stability criteria of :class:`~spinestab.optimize.static.StabilityConstraint`.
CRITERIA = ("energy", "eigenvalue")
#: The margin key of each criterion, with its unit in the name.
MARGIN_KEYS = {"energy": "margin_Nm_per_rad", "eigenvalue": "margin_per_s"}
#: ``preset = "paper"``: the printed eq. 5 (material stiffness and gravity only) and the
#: paper's eq. 9 with margin 0 (``max Re eig(A) < 0``). Explicit keys override these.
PRESETS = {
    "paper": {"criterion": "eigenvalue", "margin_per_s": 0.0, "geometric": False, "velocity": False}
}
#: Defaults of the stability keys without a preset (those of the core dataclasses).
_CONSTRAINT = StabilityConstraint()
_STIFFNESS = StiffnessModel()
_STABILITY_DEFAULTS = {
    "criterion": _CONSTRAINT.criterion,
    "margin_Nm_per_rad": _CONSTRAINT.margin,
    "margin_per_s": 0.0,
    "damping_margin_Nms_per_rad": _CONSTRAINT.damping_margin,
    "stiffness": _STIFFNESS.kind,
    "q": _STIFFNESS.q,
    "geometric": _STIFFNESS.geometric,
    "velocity": _STIFFNESS.velocity,
}


def _stiffness_keys(where: str, kind: str | None, q: float | None, *, inherit: dict) -> dict:
    """Resolve ``stiffness`` and ``q``: ``q`` only belongs to Bergmark stiffness."""
    kind = kind if kind is not None else inherit["stiffness"]
    if kind != "bergmark":
        if q is not None:
            raise InputError(
                f"{where}.q = {q!r}: q is the Bergmark coefficient (k = q F / L) and "
                f"applies only with stiffness = 'bergmark' (got stiffness = {kind!r})"
            )
        return {"stiffness": kind, "q": None}
    inherited_q = inherit["q"] if inherit["stiffness"] == "bergmark" else _STIFFNESS.q
    return {"stiffness": kind, "q": q if q is not None else inherited_q}


def _stiffness_model(section) -> StiffnessModel:
    return StiffnessModel(
        kind=section.stiffness,
        q=section.q if section.q is not None else _STIFFNESS.q,
        geometric=section.geometric,
        velocity=section.velocity,
    )


_STIFFNESS_DOC = '"curve" (dF/dL of the muscle curves) or "bergmark" (k = q F / L)'


@dataclass(frozen=True)
class StabilitySection:
    """``[stability]``: the stability constraint of the static optimisation (paper eq. 10).

    Every key but ``enabled`` defaults to None ("not given") when parsed and is filled in
    by :meth:`_finish`: first from ``preset``, then from the core defaults, so that
    explicit keys always win.
    """

    enabled: bool = _key(False, kind="bool", doc="add the stability constraint")
    preset: str | None = _key(
        None,
        kind="str",
        choices=tuple(PRESETS),
        doc='"paper": the printed eq. 5 and eq. 9 with margin 0',
    )
    criterion: str | None = _key(
        None,
        kind="str",
        choices=CRITERIA,
        doc='"energy" (lambda_min of the q-form stiffness) or '
        '"eigenvalue" (max Re eig A, paper eq. 9)',
    )
    margin_Nm_per_rad: float | None = _key(
        None, kind="float", unit="N·m/rad", doc="energy criterion: lambda_min >= margin"
    )
    margin_per_s: float | None = _key(
        None, kind="float", unit="1/s", doc="eigenvalue criterion: max Re eig(A) <= -margin"
    )
    damping_margin_Nms_per_rad: float | bool | None = _key(
        None,
        kind="float_or_false",
        unit="N·m·s/rad",
        check=_NON_NEGATIVE,
        doc="required lambda_min of the damping V'; false: no damping requirement",
    )
    stiffness: str | None = _key(None, kind="str", choices=STIFFNESS_KINDS, doc=_STIFFNESS_DOC)
    q: float | None = _key(
        None,
        kind="float",
        unit="-",
        check=_BERGMARK_Q,
        doc="Bergmark coefficient (stiffness = 'bergmark' only)",
    )
    geometric: bool | None = _key(None, kind="bool", doc="include the geometric term F d2L/dq2")
    velocity: bool | None = _key(
        None, kind="bool", doc="include the velocity term dF/dLdot dLdot/dq"
    )

    def _finish(self, where: str) -> StabilitySection:
        given = {k: getattr(self, k) for k in _STABILITY_DEFAULTS if getattr(self, k) is not None}
        preset = PRESETS.get(self.preset, {}) if self.preset is not None else {}
        pick: dict[str, Any] = {
            k: given.get(k, preset.get(k, d)) for k, d in _STABILITY_DEFAULTS.items()
        }
        criterion: str = pick["criterion"]
        wanted, other = MARGIN_KEYS[criterion], MARGIN_KEYS[CRITERIA[1 - CRITERIA.index(criterion)]]
        if other in given:
            source = (
                ""
                if "criterion" in given
                else (
                    f" (from preset {self.preset!r})" if "criterion" in preset else " (the default)"
                )
            )
            unit = "1/s" if other == "margin_per_s" else "N·m/rad"
            raise InputError(
                f"{where}.{other}: this is the margin of the "
                f"{'eigenvalue' if criterion == 'energy' else 'energy'} criterion "
                f"[{unit}], but criterion = {criterion!r}{source}; give {wanted} "
                "instead, or change criterion"
            )
        stiff = _stiffness_keys(where, given.get("stiffness"), given.get("q"), inherit=pick)
        return dataclasses.replace(
            self,
            criterion=criterion,
            **{wanted: pick[wanted]},
            damping_margin_Nms_per_rad=pick["damping_margin_Nms_per_rad"],
            geometric=pick["geometric"],
            velocity=pick["velocity"],
            **stiff,
        )

    @property
    def margin(self) -> float:
        """The margin of the chosen criterion, SI (N·m/rad or 1/s)."""
        assert self.criterion is not None  # resolved by _finish
        return getattr(self, MARGIN_KEYS[self.criterion])

    def stiffness_model(self) -> StiffnessModel:
        """The :class:`~spinestab.mechanics.stability.StiffnessModel` of the constraint."""
        return _stiffness_model(self)

    def constraint(self) -> StabilityConstraint:
        """The :class:`~spinestab.optimize.static.StabilityConstraint` (SI)."""
        damping = self.damping_margin_Nms_per_rad
        assert self.criterion is not None  # resolved by _finish
        return StabilityConstraint(
            criterion=self.criterion,
            margin=self.margin,
            damping_margin=None if damping is False else damping,
            stiffness=self.stiffness_model(),
        )


@dataclass(frozen=True)
class AnalysisSection:
    """``[analysis]``: the stiffness model used to report every run's stability measures.

    Omitted keys take the ``[stability]`` values when the constraint is enabled, else the
    curve stiffness with all terms; resolved in :meth:`Scenario._finish`.
    """

    stiffness: str | None = _key(None, kind="str", choices=STIFFNESS_KINDS, doc=_STIFFNESS_DOC)
    q: float | None = _key(
        None,
        kind="float",
        unit="-",
        check=_BERGMARK_Q,
        doc="Bergmark coefficient (stiffness = 'bergmark' only)",
    )
    geometric: bool | None = _key(None, kind="bool", doc="include the geometric term")
    velocity: bool | None = _key(None, kind="bool", doc="include the velocity term")

    def resolve(self, where: str, stability: StabilitySection) -> AnalysisSection:
        """Fill omitted keys from ``stability`` (if enabled) or the curve-stiffness defaults."""
        inherit: dict[str, Any] = (
            {k: getattr(stability, k) for k in ("stiffness", "q", "geometric", "velocity")}
            if stability.enabled
            else {
                "stiffness": _STIFFNESS.kind,
                "q": None,
                "geometric": _STIFFNESS.geometric,
                "velocity": _STIFFNESS.velocity,
            }
        )
        stiff = _stiffness_keys(where, self.stiffness, self.q, inherit=inherit)
        return AnalysisSection(
            geometric=self.geometric if self.geometric is not None else inherit["geometric"],
            velocity=self.velocity if self.velocity is not None else inherit["velocity"],
            **stiff,
        )

    def stiffness_model(self) -> StiffnessModel:
        """The :class:`~spinestab.mechanics.stability.StiffnessModel` of the reported measures."""
        return _stiffness_model(self)


# --------------------------------------------------------------------------- feedback

#: Most runs of one ``[sweep]``: every run keeps its trajectories (about 48 kB per second
#: of motion at 1 kHz) for the per-run error files.
