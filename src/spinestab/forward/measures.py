"""Error measures of a forward run against the desired motion: :class:`ErrorMeasures`, from
:func:`error_measures`."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from spinestab.conventions import RAD_TO_DEG

__all__ = ["OVERSHOOT_REFERENCE", "ErrorMeasures", "error_measures"]

#: Unit suffix of each kind of quantity in degrees, as result files name them.
_DEGREE_SUFFIX = {"position": "_deg", "velocity": "_deg_per_s"}


def _position():
    return field(metadata={"quantity": "position"})  # [rad]


def _velocity():
    return field(metadata={"quantity": "velocity"})  # [rad/s]


@dataclass(frozen=True)
class ErrorMeasures:
    """The error measures of :func:`error_measures`, SI, each an array of the batch shape
    (a float for one run, see :meth:`item`).

    Every field is a position [rad] or a velocity [rad/s] quantity (its ``quantity``
    metadata), which fixes its conversion to degrees (:meth:`in_degrees`).

    Attributes
    ----------
    end_position_error : norm of the position error at the last sample. [rad]
    end_velocity_error : norm of the velocity error at the last sample. [rad/s]
    mean_position_error : mean over the samples of the norm of the position error. [rad]
    mean_velocity_error : the same for the velocity error. [rad/s]
    peak_position_error : largest norm of the position error. [rad]
    overshoot : largest excursion to the opposite side of the first swing, after it. [rad]
    """

    end_position_error: np.ndarray | float = _position()
    end_velocity_error: np.ndarray | float = _velocity()
    mean_position_error: np.ndarray | float = _position()
    mean_velocity_error: np.ndarray | float = _velocity()
    peak_position_error: np.ndarray | float = _position()
    overshoot: np.ndarray | float = _position()

    def as_dict(self) -> dict:
        """Field name -> value, SI, in field order (the sweep table's columns)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def in_degrees(self) -> dict:
        """Unit-suffixed name -> value in degrees (positions) or degrees per second
        (velocities): ``end_position_error_deg``, ``end_velocity_error_deg_per_s``, ...,
        ``overshoot_deg``; the names of the result files and ``summary.json``."""
        return {
            f.name + _DEGREE_SUFFIX[f.metadata["quantity"]]: getattr(self, f.name) * RAD_TO_DEG
            for f in fields(self)
        }

    def item(self) -> ErrorMeasures:
        """The measures of a single run (batch shape ``()``) as Python floats."""
        return ErrorMeasures(**{k: float(v) for k, v in self.as_dict().items()})

    @classmethod
    def concatenate(cls, parts) -> ErrorMeasures:
        """The measures of consecutive batches (1-D each) as one batch."""
        return cls(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        )


#: Error norm that marks the first swing, the reference of the overshoot measure. [rad]
OVERSHOOT_REFERENCE = np.deg2rad(0.5)


def error_measures(time, position_error, velocity_error) -> ErrorMeasures:
    """The paper's error measures (Fig. 5c-d) and an overshoot, batched over leading axes.

    Parameters
    ----------
    time : (n,) [s]
    position_error, velocity_error : (..., n, 3)  actual minus desired. [rad], [rad/s]

    Returns
    -------
    :class:`ErrorMeasures` of arrays of shape (...):
    ``end_position_error`` [rad], ``end_velocity_error`` [rad/s] (norm at the last sample),
    ``mean_position_error``, ``mean_velocity_error`` (mean over the samples of the norm),
    ``peak_position_error`` [rad] (largest norm) and ``overshoot`` [rad]: the largest
    excursion to the opposite side of the first swing after it,
    ``max(0, -min_{t > t_1} e(t) . e_1/|e_1|)``, with ``t_1`` the first sample where the error
    norm is at least ``OVERSHOOT_REFERENCE`` (0.5 deg) and stops growing, ``e_1 = e(t_1)``
    (for a perturbation: the swing it causes); 0 when the error never reaches it.
    """
    eq = np.linalg.norm(position_error, axis=-1)
    ev = np.linalg.norm(velocity_error, axis=-1)
    # Reference excursion: the first swing above an absolute threshold (the one a perturbation
    # causes), so that a growing oscillation is measured against that first swing.
    big = eq >= OVERSHOOT_REFERENCE
    stops = np.concatenate(
        [eq[..., :-1] >= eq[..., 1:], np.ones(eq.shape[:-1] + (1,), bool)], axis=-1
    )
    ipk = np.argmax(big & stops, axis=-1)
    e_pk = np.take_along_axis(position_error, ipk[..., None, None], axis=-2)  # (..., 1, 3)
    unit = e_pk / np.maximum(np.linalg.norm(e_pk, axis=-1, keepdims=True), 1e-300)
    proj = np.einsum(
        "...ni,...ni->...n", position_error, np.broadcast_to(unit, position_error.shape)
    )
    after = np.arange(np.shape(time)[0]) > ipk[..., None]
    overshoot = np.maximum(0.0, -np.min(np.where(after, proj, np.inf), axis=-1))
    overshoot = np.where(np.isfinite(overshoot), overshoot, 0.0)
    return ErrorMeasures(
        end_position_error=eq[..., -1],
        end_velocity_error=ev[..., -1],
        mean_position_error=eq.mean(axis=-1),
        mean_velocity_error=ev.mean(axis=-1),
        peak_position_error=eq.max(axis=-1),
        overshoot=overshoot,
    )
