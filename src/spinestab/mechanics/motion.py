"""Prescribed (desired) trunk kinematics.

A :class:`Motion` holds sampled generalised coordinates and their first two time
derivatives. Two constructors:

* :func:`point_to_point` -- rest-to-rest movement with the paper's one-period sinusoidal
  acceleration (paper §II.F, Fig. 2), applied to every coordinate at once, so any
  combination of flexion, lateral bending and axial rotation moves along a straight line
  in Cardan-angle space.
* :func:`from_samples` -- a measured or designed time series of angles, smoothed and
  differentiated with a cubic smoothing spline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Motion:
    """Desired kinematics sampled at ``time``.

    Attributes
    ----------
    time : (n,) [s], strictly increasing.
    q, qd, qdd : (n, 3)  Cardan angles [rad], rates [rad/s], accelerations [rad/s^2].
    """

    time: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray

    @property
    def n_frames(self) -> int:
        return self.time.shape[0]

    def __post_init__(self):
        for name in ("time", "q", "qd", "qdd"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        n = self.time.shape[0]
        for name in ("q", "qd", "qdd"):
            if getattr(self, name).shape != (n, 3):
                raise ValueError(
                    f"motion: {name} must have shape ({n}, 3), got {getattr(self, name).shape}"
                )


def sinusoidal_profile(tau):
    """Normalised rest-to-rest profile s(tau), s'(tau), s''(tau) for tau in [0, 1].

    ``s'' = 2 pi sin(2 pi tau)`` (one period of sinusoidal acceleration), integrated
    analytically: ``s = tau - sin(2 pi tau) / (2 pi)``, ``s' = 1 - cos(2 pi tau)``.
    Outside [0, 1] the profile holds still at 0 or 1.
    """
    tau = np.asarray(tau, dtype=float)
    inside = (tau >= 0.0) & (tau <= 1.0)
    t = np.clip(tau, 0.0, 1.0)
    w = 2.0 * np.pi
    s = t - np.sin(w * t) / w
    ds = np.where(inside, 1.0 - np.cos(w * t), 0.0)
    dds = np.where(inside, w * np.sin(w * t), 0.0)
    return s, ds, dds


def point_to_point(
    start_q,
    target_q,
    *,
    duration: float,
    rate_hz: float,
    hold_before: float = 0.0,
    hold_after: float = 0.0,
) -> Motion:
    """Rest-to-rest movement from ``start_q`` to ``target_q`` [rad] in ``duration`` [s].

    Sampled at ``rate_hz`` from 0 to ``hold_before + duration + hold_after`` inclusive;
    the movement starts at ``hold_before``. ``q(t) = q_start + (q_target - q_start) s(t/T)``.
    For 0 -> 60 deg in 1 s the peak rate is 120 deg/s at 0.5 s and the peak acceleration
    377 deg/s^2 at 0.25 s and 0.75 s (NOTES §4).
    """
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be > 0 s, got {duration!r}")
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
    for name, val in (("hold_before", hold_before), ("hold_after", hold_after)):
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"{name} must be >= 0 s, got {val!r}")
    q0 = np.asarray(start_q, dtype=float).reshape(3)
    dq = np.asarray(target_q, dtype=float).reshape(3) - q0
    total = hold_before + duration + hold_after
    # Whole sample intervals that fit in the span (rounding would overshoot the end by up
    # to half an interval); the 1e-6 absorbs round-off in total * rate_hz.
    n = int(np.floor(total * rate_hz + 1e-6)) + 1
    time = np.arange(n) / rate_hz
    s, ds, dds = sinusoidal_profile((time - hold_before) / duration)
    return Motion(
        time=time,
        q=q0 + s[:, None] * dq,
        qd=ds[:, None] * dq / duration,
        qdd=dds[:, None] * dq / duration**2,
    )


def from_samples(
    time, q, *, rate_hz: float | None = None, smoothing: float | None = None
) -> Motion:
    """Motion from sampled angles [rad], smoothed and differentiated.

    Each coordinate is fitted by a cubic smoothing spline
    (:func:`scipy.interpolate.make_smoothing_spline`; penalty ``smoothing`` on the
    integrated squared second derivative, chosen by generalised cross-validation when
    None), and q, qdot, qddot are the spline and its analytic derivatives, resampled at
    ``rate_hz`` (default: the mean input rate) over the input's time span.
    """
    from scipy.interpolate import make_smoothing_spline

    time = np.asarray(time, dtype=float)
    q = np.asarray(q, dtype=float)
    if time.ndim != 1 or time.size < 5:
        raise ValueError(f"time series needs at least 5 samples, got {time.size}")
    if q.shape != (time.size, 3):
        raise ValueError(f"angles must have shape ({time.size}, 3), got {q.shape}")
    if not np.all(np.isfinite(time)) or not np.all(np.isfinite(q)):
        bad = int(np.flatnonzero(~(np.isfinite(time) & np.all(np.isfinite(q), axis=1)))[0])
        raise ValueError(f"time series: sample {bad} is not finite")
    if np.any(np.diff(time) <= 0):
        bad = int(np.flatnonzero(np.diff(time) <= 0)[0]) + 1
        raise ValueError(
            f"time series: time must increase strictly, sample {bad} at {float(time[bad]):g} s "
            f"follows {float(time[bad - 1]):g} s"
        )
    if smoothing is not None and not (np.isfinite(smoothing) and smoothing >= 0):
        raise ValueError(f"smoothing must be >= 0, got {smoothing!r}")
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
    span = float(time[-1] - time[0])
    if rate_hz is None:
        rate_hz = (time.size - 1) / span
    if span * rate_hz < 1.0 - 1e-9:  # one interval, to the rounding of the times
        raise ValueError(
            f"time series: the samples span {span:g} s, less than one sample interval at "
            f"{rate_hz:g} Hz ({1.0 / rate_hz:g} s); are the times in seconds?"
        )
    n = int(round(span * rate_hz)) + 1
    t_out = time[0] + np.arange(n) / rate_hz
    t_out = t_out[t_out <= time[-1] + 1e-12]
    try:
        cols = [make_smoothing_spline(time, q[:, k], lam=smoothing) for k in range(3)]
    except ValueError as exc:  # scipy's own words ("the problem is ill-posed") name nothing
        steps = np.diff(time)
        raise ValueError(
            f"time series: no smoothing spline fits the samples ({exc}); their time steps are "
            f"{steps.min():g} to {steps.max():g} s: are the times in seconds?"
        ) from None
    q_out = np.stack([c(t_out) for c in cols], axis=1)
    qd_out = np.stack([c.derivative(1)(t_out) for c in cols], axis=1)
    qdd_out = np.stack([c.derivative(2)(t_out) for c in cols], axis=1)
    return Motion(time=t_out, q=q_out, qd=qd_out, qdd=qdd_out)
