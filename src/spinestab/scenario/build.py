"""A validated scenario turned into the SI objects of the core: model, motion, external
moment and the inputs of the forward simulation."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from spinestab.conventions import CLINICAL_ANGLE_NAMES, MS_TO_S, to_clinical_deg
from spinestab.errors import InputError, SpinestabWarning
from spinestab.forward.engine import IntegratorOptions
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.reflex import ReflexGains
from spinestab.forward.sweep import SweepSpec
from spinestab.io.muscle_table import load_model
from spinestab.mechanics import kinematics
from spinestab.mechanics.loads import Loads
from spinestab.mechanics.model import Model
from spinestab.mechanics.motion import Motion
from spinestab.scenario.document import Scenario
from spinestab.scenario.forward import PerturbationSection, ReflexSection, SweepSection
from spinestab.scenario.keys import MIN_MUSCLE_LENGTH, POSTURE_RANGE_DEG
from spinestab.scenario.loads import apply_subject, build_loads


def _check_postures(motion: Motion, where: str) -> None:
    angles = to_clinical_deg(motion.q)
    for k, name in enumerate(CLINICAL_ANGLE_NAMES):
        lo, hi = POSTURE_RANGE_DEG[name]
        bad = np.flatnonzero((angles[:, k] < lo) | (angles[:, k] > hi))
        if bad.size:
            i = int(bad[0])
            raise InputError(
                f"{where}: at t = {motion.time[i]:.6g} s {name} = "
                f"{angles[i, k]:.6g} deg is outside the model's valid range "
                f"[{lo:g}, {hi:g}] deg; the motion cannot be reached with this model"
            )


def _check_lengths(model: Model, motion: Motion) -> None:
    # Lengths only (no derivatives): the geometry kernel divides by L, and L = 0 is the
    # case to report.
    p_SI = np.einsum("nab,mb->nma", kinematics.rotation(motion.q), model.muscles.insertion_T)
    length = np.linalg.norm(p_SI - model.muscles.origin_S[None], axis=-1)
    k, i = np.unravel_index(np.argmin(length), length.shape)
    if length[k, i] <= MIN_MUSCLE_LENGTH:
        raise InputError(
            f"motion: muscle {model.muscles.names[i]!r} has length "
            f"{length[k, i]:.3g} m at t = {motion.time[k]:.6g} s; every "
            f"muscle must stay longer than {MIN_MUSCLE_LENGTH:g} m"
        )


def checked_motion(section) -> Motion:
    """The ``[motion]`` table's sampled motion, its failures and out-of-range postures as
    InputError naming ``motion``."""
    try:
        motion = section.motion("motion")
    except ValueError as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"motion: {exc}") from None
    _check_postures(motion, "motion")
    return motion


def build(scenario: Scenario) -> tuple[Model, Motion, np.ndarray]:
    """SI objects for the core: the model, the desired motion and the external moment.

    Returns
    -------
    model : :class:`~spinestab.mechanics.model.Model`
    motion : :class:`~spinestab.mechanics.motion.Motion`
    external_moment_T : ndarray, shape (3,)
        Constant external moment, T components (X, Y, Z). [N·m]

    Raises
    ------
    InputError
        Bad model file, postures outside the valid range, or a muscle path of zero length.

    With ``[subject]`` the model is scaled to the subject
    (:func:`spinestab.mechanics.subject.scale_model`); the ``[[load]]`` entries come from
    :func:`scenario_loads`.
    """
    model = load_model(
        scenario.model.file, body=scenario.trunk.body(), params=scenario.muscle.params()
    )
    model, _ = apply_subject(model, scenario.subject)
    motion = checked_motion(scenario.motion)
    _check_lengths(model, motion)
    scenario_loads(scenario, motion)  # reach and profile checks, before any work
    return model, motion, scenario.external.moment_Nm.body_frame()


def scenario_loads(scenario: Scenario, motion: Motion) -> Loads | None:
    """The ``[[load]]`` entries with the ``[external]`` moment as SI
    :class:`~spinestab.mechanics.loads.Loads`, or None when there are no entries (then the
    external moment of :func:`build` is all there is).

    Raises
    ------
    InputError
        A load out of the subject's reach, or a force profile that misses part of the motion.
    """
    if not scenario.load:
        return None
    return build_loads(
        scenario.load, scenario.external.moment_Nm.body_frame(), motion, scenario.subject
    )


@dataclass(frozen=True)
class ForwardSetup:
    """SI inputs of a scenario's forward simulation (from :func:`build_forward`).

    Attributes
    ----------
    reflex : :class:`~spinestab.forward.reflex.ReflexGains` of the run, or None (``[reflex]``
        disabled: open loop).
    perturbation : :class:`~spinestab.forward.perturbation.Perturbation`, or None.
    options : :class:`~spinestab.forward.engine.IntegratorOptions` of ``[simulation]``.
    sweep : :class:`~spinestab.forward.sweep.SweepSpec` (SI) when ``[sweep]`` has a list,
        else None.
    """

    reflex: ReflexGains | None
    perturbation: Perturbation | None
    options: IntegratorOptions
    sweep: SweepSpec | None


def sweep_spec(scenario, model) -> SweepSpec:
    """The :class:`SweepSpec` of a scenario's ``[sweep]``, ``[reflex]`` and ``[perturbation]``
    (a single-joint or a chain scenario, with its model)."""
    sw, rx, pt = scenario.sweep, scenario.reflex, scenario.perturbation
    if sw.delay_ms is not None and rx.delay_overridden():
        raise InputError(
            "sweep.delay_ms: the sweep sets one delay for every muscle, so it "
            "cannot be combined with per-group or per-muscle delay_ms in [reflex]"
        )
    if sw.delay_ms is None and rx.delay_overridden():
        raise InputError(
            "sweep: per-group or per-muscle delay_ms in [reflex] cannot be used in "
            "a sweep (it sets one delay for every muscle); remove them"
        )

    def values(key, single, scale=1.0):
        given = getattr(sw, key)
        return [v * scale for v in (given if given is not None else (single,))]

    return SweepSpec(
        gain=values("gain", rx.gain if rx.enabled else 0.0),
        delay=values("delay_ms", rx.delay_ms, MS_TO_S),
        perturbation_magnitude=values(
            "perturbation_magnitude_Nm", pt.magnitude_Nm if pt.enabled else 0.0
        ),
        perturbation_onset=values("perturbation_onset_s", pt.onset_s),
        perturbation_duration=values("perturbation_duration_s", pt.duration_s),
        perturbation=pt.perturbation(),
        reflex=rx.gains(model, pattern=True),
        grid=sw.grid,
    )


def check_forward_timing(
    rx: ReflexSection,
    pt: PerturbationSection,
    sw: SweepSection,
    motion: Motion,
    delays_ms: list[float],
    step_ms: float,
) -> None:
    """Reject a reflex delay shorter than one integration step (``step_ms``) or that the
    motion never reaches, or a pulse onset outside it (the run would silently be open loop
    or unperturbed); warn when a pulse is cut by the end."""
    if rx.enabled or sw.active:
        shortest = min(delays_ms)
        if shortest < step_ms * (1.0 - 1e-9):
            raise InputError(
                f"reflex: a delay of {shortest:g} ms is shorter than one integration "
                f"step ({step_ms:g} ms = 1 / motion.rate_hz / simulation.substeps); "
                "raise simulation.substeps or motion.rate_hz"
            )
    start, end = float(motion.time[0]), float(motion.time[-1])
    if rx.enabled or sw.active:
        longest = max(delays_ms)
        if longest * MS_TO_S >= end - start:
            raise InputError(
                f"reflex: a delay of {longest:g} ms is not shorter than the motion "
                f"({end - start:g} s): the reflex would never act; shorten delay_ms or "
                "lengthen the motion"
            )
    if not (pt.enabled or sw.perturbation_magnitude_Nm is not None):
        return
    onsets = sw.perturbation_onset_s or (pt.onset_s,)
    durations = sw.perturbation_duration_s or (pt.duration_s,)
    for onset in onsets:
        if not start <= onset < end:
            raise InputError(
                f"perturbation: an onset of {onset:g} s is outside the motion "
                f"[{start:g}, {end:g}) s: the pulse would never act"
            )
    cut = [(o, d) for o in onsets for d in durations if o + d > end]
    if cut:
        onset, duration = cut[0]
        warnings.warn(
            f"perturbation: the pulse from {onset:g} s for {duration:g} s ends after the "
            f"motion ({end:g} s); only its first {end - onset:g} s act",
            SpinestabWarning,
            stacklevel=3,
        )


def build_forward(scenario: Scenario, model: Model, motion: Motion) -> ForwardSetup | None:
    """SI inputs of the forward simulation, or None when the scenario has none
    (:attr:`Scenario.forward_enabled`).

    Raises
    ------
    InputError
        Unknown group or muscle names in ``[reflex]``, a delay shorter than one integration
        step, or a sweep that cannot be built (see :class:`SweepSection`).
    """
    if not scenario.forward_enabled:
        return None
    rx = scenario.reflex
    options = scenario.simulation.options()
    dt = float(motion.time[1] - motion.time[0]) if motion.n_frames > 1 else math.inf
    step_ms = options.step(dt) / MS_TO_S
    gains = rx.gains(model)
    delays_ms = list(gains.delay / MS_TO_S) + list(scenario.sweep.delay_ms or ())
    check_forward_timing(rx, scenario.perturbation, scenario.sweep, motion, delays_ms, step_ms)
    return ForwardSetup(
        reflex=gains if rx.enabled else None,
        perturbation=scenario.perturbation.perturbation()
        if scenario.perturbation.enabled
        else None,
        options=options,
        sweep=sweep_spec(scenario, model) if scenario.sweep.active else None,
    )
