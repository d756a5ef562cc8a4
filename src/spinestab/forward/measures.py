"""Error measures of a forward run against the desired motion."""

from __future__ import annotations

import numpy as np

from spinestab.conventions import RAD_TO_DEG


def measures_in_degrees(measures: dict) -> dict:
    """:func:`error_measures` (rad, rad/s) in degrees with unit-suffixed keys:
    ``end_position_error_deg``, ``end_velocity_error_deg_per_s``, ``overshoot_deg``, ..."""
    return {
        k + ("_deg_per_s" if "velocity" in k else "_deg"): v * RAD_TO_DEG
        for k, v in measures.items()
    }


#: Error norm that marks the first swing, the reference of the overshoot measure. [rad]
OVERSHOOT_REFERENCE = np.deg2rad(0.5)


def error_measures(time, position_error, velocity_error) -> dict[str, np.ndarray]:
    """The paper's error measures (Fig. 5c-d) and an overshoot, batched over leading axes.

    Parameters
    ----------
    time : (n,) [s]
    position_error, velocity_error : (..., n, 3)  actual minus desired. [rad], [rad/s]

    Returns
    -------
    dict of arrays of shape (...):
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
    return {
        "end_position_error": eq[..., -1],
        "end_velocity_error": ev[..., -1],
        "mean_position_error": eq.mean(axis=-1),
        "mean_velocity_error": ev.mean(axis=-1),
        "peak_position_error": eq.max(axis=-1),
        "overshoot": overshoot,
    }
