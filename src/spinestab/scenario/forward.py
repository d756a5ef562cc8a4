"""Scenario tables of the feedback process: reflex, perturbation, simulation and sweep,
which :func:`spinestab.scenario.build.build_forward` turns into the arguments of
:func:`spinestab.forward.simulate.simulate` and :func:`spinestab.forward.sweep.sweep`."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from spinestab.conventions import MS_TO_S
from spinestab.errors import InputError
from spinestab.forward import perturbation as perturbation_mod
from spinestab.forward import reflex as reflex_mod
from spinestab.forward.engine import INTERPOLATIONS, IntegratorOptions
from spinestab.mechanics.chain import ChainModel
from spinestab.mechanics.model import Model
from spinestab.scenario.keys import (
    _NON_NEGATIVE,
    _POSITIVE,
    MAX_SUBSTEPS,
    _items,
    _key,
    _Named,
    _Range,
)
from spinestab.scenario.sections import _clinical_to_axes

if TYPE_CHECKING:
    pass

MAX_SWEEP_RUNS = 1000
_SWEEP_DOC = "values; omitted: the single value of the scenario"


@dataclass(frozen=True)
class ReflexOverride:
    """One entry of ``[reflex.groups]`` or ``[reflex.muscles]``: the keys it overrides."""

    gain: float | None = _key(
        None, kind="float", unit="-", check=_NON_NEGATIVE, doc="spindle gain g"
    )
    activation_per_rate: float | None = _key(
        None,
        kind="float",
        unit="1/(m (m/s)^0.3)",
        check=_NON_NEGATIVE,
        doc="feedback activation per unit spindle rate c",
    )
    delay_ms: float | None = _key(
        None, kind="float", unit="ms", check=_POSITIVE, doc="reflex delay"
    )


@dataclass(frozen=True)
class ReflexSection:
    """``[reflex]``: delayed spindle feedback (paper eq. 3; :mod:`spinestab.forward.reflex`)."""

    enabled: bool = _key(False, kind="bool", doc="add the spindle feedback to the forward run")
    gain: float = _key(
        reflex_mod.PAPER_GAIN,
        kind="float",
        unit="-",
        check=_NON_NEGATIVE,
        doc="spindle gain g of every muscle",
    )
    activation_per_rate: float = _key(
        reflex_mod.ACTIVATION_PER_RATE,
        kind="float",
        unit="1/(m (m/s)^0.3)",
        check=_NON_NEGATIVE,
        doc="feedback activation per unit spindle rate c",
    )
    delay_ms: float = _key(
        reflex_mod.PAPER_DELAY / MS_TO_S,
        kind="float",
        unit="ms",
        check=_POSITIVE,
        doc="reflex delay tau of every muscle",
    )
    continuous: bool = _key(
        False,
        kind="bool",
        doc="max(ldot^0.3, 0.1): no jump of eq. 3 at ldot = 0+ (not the paper's)",
    )
    groups: dict = _key(
        kind=_Named(ReflexOverride),
        factory=dict,
        doc="overrides by muscle group, e.g. { IL = { gain = 500.0 } }",
    )
    muscles: dict = _key(
        kind=_Named(ReflexOverride),
        factory=dict,
        doc="overrides by muscle name, applied after the groups",
    )

    def gains(self, model: Model | ChainModel, *, pattern: bool = False) -> reflex_mod.ReflexGains:
        """Per-muscle :class:`~spinestab.forward.reflex.ReflexGains` (SI), whether or not enabled.

        With ``pattern``, every gain is divided by the global ``gain`` (a sweep multiplies
        this pattern by its gain values, so group and muscle gains keep their ratio).

        Raises
        ------
        InputError
            A group or muscle name the model does not have; ``pattern`` with ``gain = 0``
            and gain overrides (the ratio is undefined).
        """
        tables = {}
        if isinstance(model, ChainModel):
            group_names, muscle_names = tuple(dict.fromkeys(model.groups)), model.names
        else:
            group_names, muscle_names = model.group_names, model.muscles.names
        for kind, entries, known in (
            ("groups", self.groups, group_names),
            ("muscles", self.muscles, muscle_names),
        ):
            for name in entries:
                if name not in known:
                    raise InputError(
                        f"reflex.{kind}.{name}: the model has no "
                        f"{kind[:-1]} {name!r}; {kind}: {', '.join(known)}"
                    )
            tables[kind] = {
                name: {
                    k.replace("delay_ms", "delay"): v * (MS_TO_S if k == "delay_ms" else 1.0)
                    for k, v in _items(entry)
                }
                for name, entry in entries.items()
            }
        gains = reflex_mod.reflex_gains(
            model,
            gain=self.gain,
            activation_per_rate=self.activation_per_rate,
            delay=self.delay_ms * MS_TO_S,
            groups=tables["groups"],
            muscles=tables["muscles"],
            continuous=self.continuous,
        )
        if not pattern:
            return gains
        if self.gain == 0.0:
            if np.any(gains.gain != 0.0):
                raise InputError(
                    "reflex.gain = 0 with gain overrides: a [sweep] gain list "
                    "scales the per-group and per-muscle gains by their ratio to "
                    "reflex.gain, which needs reflex.gain > 0"
                )
            relative = np.ones(model.n_muscles)
        else:
            relative = gains.gain / self.gain
        return dataclasses.replace(gains, gain=relative)

    def delay_overridden(self) -> bool:
        """Whether some group or muscle has its own delay."""
        return any(e.delay_ms is not None for e in (*self.groups.values(), *self.muscles.values()))


@dataclass(frozen=True)
class ClinicalDirection:
    """A direction of moment in clinical components (normalised when used). [-]"""

    flexion: float = _key(0.0, kind="float", unit="-", doc="flexor component")
    lateral_bend_right: float = _key(
        0.0, kind="float", unit="-", doc="component bending the trunk to the right"
    )
    axial_rotation_left: float = _key(
        0.0, kind="float", unit="-", doc="component turning the trunk to the left"
    )

    def axes(self) -> np.ndarray:
        """(X, Y, Z) components, shape (3,), in the frame the direction is given in. [-]"""
        return _clinical_to_axes(self)


@dataclass(frozen=True)
class PerturbationSection:
    """``[perturbation]``: a moment pulse on the trunk in the forward run only
    (:class:`~spinestab.forward.perturbation.Perturbation`; default the paper's Case 2 pulse)."""

    enabled: bool = _key(False, kind="bool", doc="apply the pulse in the forward run")
    magnitude_Nm: float = _key(
        30.0, kind="float", unit="N·m", check=_NON_NEGATIVE, doc="peak moment"
    )
    direction: ClinicalDirection | None = _key(
        None,
        kind=ClinicalDirection,
        unit="-",
        doc="direction in clinical components; omitted: { flexion = 1 }",
    )
    frame: str = _key(
        "body",
        kind="str",
        choices=perturbation_mod.FRAMES,
        doc='"body": fixed in the trunk; "pelvis": fixed in space',
    )
    onset_s: float = _key(0.15, kind="float", unit="s", check=_NON_NEGATIVE, doc="start time")
    duration_s: float = _key(0.07, kind="float", unit="s", check=_POSITIVE, doc="pulse length")
    shape: str = _key("rectangular", kind="str", choices=perturbation_mod.SHAPES, doc="pulse shape")

    def _finish(self, where: str) -> PerturbationSection:
        if self.direction is None:
            return dataclasses.replace(self, direction=ClinicalDirection(flexion=1.0))
        if not np.any(self.direction.axes()):
            raise InputError(
                f"{where}.direction: every component is 0; give a direction "
                "such as { flexion = 1 }"
            )
        return self

    def perturbation(self, *, magnitude: float | None = None) -> perturbation_mod.Perturbation:
        """The SI :class:`~spinestab.forward.perturbation.Perturbation` (``magnitude`` [N·m]
        replaces ``magnitude_Nm``)."""
        assert self.direction is not None  # resolved by _finish
        return perturbation_mod.Perturbation(
            magnitude=self.magnitude_Nm if magnitude is None else magnitude,
            direction=self.direction.axes(),
            frame=self.frame,
            onset=self.onset_s,
            duration=self.duration_s,
            shape=self.shape,
        )


@dataclass(frozen=True)
class SimulationSection:
    """``[simulation]``: the forward integrator
    (:class:`~spinestab.forward.engine.IntegratorOptions`)."""

    substeps: int = _key(
        1,
        kind="int",
        unit="-",
        check=_Range(1.0, MAX_SUBSTEPS, why="finer steps need more memory than any machine has"),
        doc="RK4 steps per motion sample interval",
    )
    interpolation: str = _key(
        "linear", kind="str", choices=INTERPOLATIONS, doc="feed-forward activation between samples"
    )

    def options(self) -> IntegratorOptions:
        """The :class:`~spinestab.forward.engine.IntegratorOptions` of this table."""
        return IntegratorOptions(substeps=self.substeps, interpolation=self.interpolation)


@dataclass(frozen=True)
class SweepSection:
    """``[sweep]``: forward runs over lists of values (:func:`spinestab.forward.sweep.sweep`)."""

    gain: tuple | None = _key(
        None, kind="float_list", unit="-", check=_NON_NEGATIVE, doc=f"spindle gain g {_SWEEP_DOC}"
    )
    delay_ms: tuple | None = _key(
        None, kind="float_list", unit="ms", check=_POSITIVE, doc=f"reflex delay {_SWEEP_DOC}"
    )
    perturbation_magnitude_Nm: tuple | None = _key(
        None,
        kind="float_list",
        unit="N·m",
        check=_NON_NEGATIVE,
        doc=f"pulse magnitude {_SWEEP_DOC}",
    )
    perturbation_onset_s: tuple | None = _key(
        None, kind="float_list", unit="s", check=_NON_NEGATIVE, doc=f"pulse onset {_SWEEP_DOC}"
    )
    perturbation_duration_s: tuple | None = _key(
        None, kind="float_list", unit="s", check=_POSITIVE, doc=f"pulse duration {_SWEEP_DOC}"
    )
    grid: bool = _key(
        True, kind="bool", doc="true: every combination of the lists; false: zip them"
    )
    run_files: bool = _key(
        False,
        kind="bool",
        doc="also write each run's error and feedback time courses (sweep/errors/<run>.csv)",
    )

    LISTS: ClassVar[tuple[str, ...]] = (
        "gain",
        "delay_ms",
        "perturbation_magnitude_Nm",
        "perturbation_onset_s",
        "perturbation_duration_s",
    )

    @property
    def active(self) -> bool:
        """True when some list is given."""
        return any(getattr(self, k) is not None for k in self.LISTS)

    @property
    def n_runs(self) -> int:
        """Runs of the sweep (0 when no list is given)."""
        sizes = self._sizes()
        if not sizes:
            return 0
        return math.prod(sizes) if self.grid else max(sizes)

    @property
    def grid_shape(self) -> tuple[int, ...] | None:
        """The lengths of the given lists of a grid, in :data:`LISTS` order (None when the
        lists are zipped)."""
        return tuple(self._sizes()) if self.grid else None

    def _sizes(self) -> list[int]:
        return [len(getattr(self, k)) for k in self.LISTS if getattr(self, k) is not None]

    def _finish(self, where: str) -> SweepSection:
        sizes = {k: len(getattr(self, k)) for k in self.LISTS if getattr(self, k) is not None}
        if not self.grid and len({v for v in sizes.values() if v != 1}) > 1:
            raise InputError(
                f"{where}: with grid = false every list needs the same length "
                f"(or length 1), got {sizes}"
            )
        n = self.n_runs
        if n > MAX_SWEEP_RUNS:
            raise InputError(
                f"{where}: {n} runs exceed the limit of {MAX_SWEEP_RUNS}; shorten the lists"
            )
        return self
