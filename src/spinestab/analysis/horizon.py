"""Finite-horizon response of the linearised delayed loop along the moving trajectory.

A frozen-time root with a small positive real part need not grow visibly within a 1-s
movement, and a stable one does not preclude transient growth of a time-varying system.
This module integrates the *time-varying* linearised loop along the desired motion,

.. math::
    x'(t) = A_0(t)\\,x(t) + \\sum_k \\begin{bmatrix}0\\\\ g F_k(t)\\,q(t - \\tau_k)\\end{bmatrix}
            + \\begin{bmatrix}0\\\\ J^{-1} m(t)\\end{bmatrix},\\qquad x(t \\le 0) = 0,

(``A_0(t)``, ``F_k(t)`` the frozen-time matrices of :mod:`spinestab.analysis.loop` at each
frame, ``m(t)`` the perturbation moment), for a batch of gain multipliers at once, and
measures its response over the rest of the movement with the forward simulation's own
error measures (:func:`spinestab.forward.measures.error_measures`), among them the
overshoot (the largest excursion to the opposite side of the first swing), and the growth
``max_{t >= t_e} s(t) / s(t_e)`` of the response size ``s = sqrt(|dq|^2 + (0.1 s |dqd|)^2)``
over the rest of the movement after the end of the pulse ``t_e``. The gain at which the
linear overshoot first reaches :data:`~spinestab.forward.measures.OVERSHOOT_REFERENCE`
(0.5 deg) predicts where the nonlinear simulation starts to overshoot.

Discretisation: classical RK4 with the motion's step h; the matrices are taken at the
step's start, the mean of both ends at the half step, and the end; the delayed angles are
interpolated linearly between stored steps (as in the forward engine); the pulse enters as
its exact mean over each step (the exact impulse).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.analysis.loop import DelayedLoop
from spinestab.errors import InputError
from spinestab.forward.measures import OVERSHOOT_REFERENCE, ErrorMeasures, error_measures
from spinestab.forward.perturbation import Perturbation, step_average


@dataclass(frozen=True)
class HorizonResponse:
    """Linearised responses to a pulse for B gain multipliers.

    gains : (B,) [-]; time : (n,) [s]; dq : (B, n, 3) angle deviation [rad]; dqd : (B, n, 3)
    its rate ``B(t) dW`` [rad/s]; measures : :class:`ErrorMeasures` of (B,) arrays;
    growth : (B,) largest response size after the pulse over its size at the pulse's end
    (module docstring; NaN when the motion ends before the pulse).
    """

    gains: np.ndarray
    time: np.ndarray
    dq: np.ndarray
    dqd: np.ndarray
    measures: ErrorMeasures
    growth: np.ndarray


def _delayed_blocks(loop: DelayedLoop, delay) -> tuple[np.ndarray, np.ndarray]:
    """Per distinct delay, ``sum_i g_i J^-1 P_i`` at every frame: (K,) delays, (K, n, 3, 3)."""
    tau = (
        loop.delay if delay is None else np.broadcast_to(np.asarray(delay, float), loop.delay.shape)
    )
    if not np.all(np.isfinite(tau)) or np.any(tau < 0):
        raise InputError(f"reflex delays must be finite and >= 0 s, got {np.unique(tau).tolist()}")
    taus, inverse = np.unique(tau, return_inverse=True)
    blocks = np.stack(
        [
            np.einsum("m,nmab->nab", np.where(inverse == k, loop.gain, 0.0), loop.unit_feedback)
            for k in range(taus.size)
        ]
    )
    return taus, blocks


def linear_response(
    loop: DelayedLoop,
    perturbation: Perturbation,
    gains,
    *,
    delay=None,
    inertia_T: np.ndarray,
) -> HorizonResponse:
    """Integrate the time-varying linearised loop for each gain multiplier in ``gains``.

    ``loop`` holds every frame of a motion on a uniform time grid (its ``time``);
    ``delay`` [s] replaces the reflex's delays (scalar or per muscle); ``inertia_T`` is the
    trunk's body-frame inertia (``model.body.inertia_T``) that turns the pulse into an
    angular acceleration. The pulse must be given in the body frame.
    """
    g = np.atleast_1d(np.asarray(gains, dtype=float))
    if g.ndim != 1 or not np.all(np.isfinite(g)) or np.any(g < 0):
        raise InputError(f"gains must be finite and >= 0, got {g.tolist()}")
    if perturbation.frame != "body":
        raise InputError("linear_response: give the perturbation in the body frame")
    t = loop.time
    h = float(t[1] - t[0])
    if not np.allclose(np.diff(t), h, rtol=1e-9, atol=0.0):
        raise InputError("linear_response: the motion's time grid must be uniform")
    taus, F = _delayed_blocks(loop, delay)
    lag = taus / h
    # As the forward engine (forward.reflex.delay_taps): a stage needs the delayed angles
    # from samples already integrated, so no delay below one step (a delay meant as a whole
    # number of steps is snapped first).
    whole = np.round(lag)
    lag = np.where(np.abs(lag - whole) < 1e-9, whole, lag)
    if np.any(lag < 1.0 - 1e-12):
        raise InputError(
            f"linear_response: reflex delay must be at least one step of the motion "
            f"({h:g} s), got min {float(taus.min()):g} s"
        )
    n, B = t.size, g.size
    A0 = loop.A0
    Jinv = np.linalg.inv(inertia_T)
    u = (
        perturbation.magnitude
        * step_average(perturbation.shape, perturbation.onset, perturbation.duration, t[:-1], t[1:])
    )[:, None] * (Jinv @ perturbation.direction)[None, :]  # (n - 1, 3)
    x = np.zeros((B, n, 6))

    def q_at(k: int, theta: float) -> np.ndarray:
        """Delayed angles (K, B, 3) at t_k + theta h - tau (zero before the start)."""
        s = k + theta - lag
        j = np.floor(s + 1e-9).astype(int)
        w = s - j
        out = np.zeros((taus.size, B, 3))
        for i in range(taus.size):
            if j[i] >= 0:
                lo = x[:, j[i], :3]
                hi = x[:, min(j[i] + 1, k + 1), :3] if w[i] > 1e-12 else lo
                out[i] = (1.0 - w[i]) * lo + w[i] * hi
        return out

    def rhs(A, Fk, xs, qdel, uk):
        dx = xs @ A.T
        dx[:, 3:] += g[:, None] * np.einsum("kab,kBb->Ba", Fk, qdel) + uk
        return dx

    for k in range(n - 1):
        A_mid = 0.5 * (A0[k] + A0[k + 1])
        F_mid = 0.5 * (F[:, k] + F[:, k + 1])
        xk = x[:, k]
        # With a delay of at least one step every stage reads samples already stored.
        k1 = rhs(A0[k], F[:, k], xk, q_at(k, 0.0), u[k])
        k2 = rhs(A_mid, F_mid, xk + 0.5 * h * k1, q_at(k, 0.5), u[k])
        k3 = rhs(A_mid, F_mid, xk + 0.5 * h * k2, q_at(k, 0.5), u[k])
        k4 = rhs(A0[k + 1], F[:, k + 1], xk + h * k3, q_at(k, 1.0), u[k])
        x[:, k + 1] = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    dq = x[..., :3]
    dqd = np.einsum("nab,Bnb->Bna", A0[:, :3, 3:], x[..., 3:])
    measures = error_measures(t, dq, dqd)
    return HorizonResponse(
        gains=g,
        time=t,
        dq=dq,
        dqd=dqd,
        measures=measures,
        growth=_growth(t, dq, dqd, perturbation.onset + perturbation.duration),
    )


#: Time scale that puts the rate into the response size of the growth measure. [s]
GROWTH_TIME_SCALE = 0.1


def _growth(time: np.ndarray, dq: np.ndarray, dqd: np.ndarray, end: float) -> np.ndarray:
    """``max_{t >= t_e} s(t) / s(t_e)``, ``s = sqrt(|dq|^2 + (0.1 s |dqd|)^2)``, t_e the
    first sample at or after the end of the pulse (NaN when the motion ends first)."""
    size = np.hypot(np.linalg.norm(dq, axis=-1), GROWTH_TIME_SCALE * np.linalg.norm(dqd, axis=-1))
    k = int(np.searchsorted(time, end - 1e-12))
    if k >= time.size:
        return np.full(dq.shape[0], np.nan)
    return size[:, k:].max(axis=1) / np.maximum(size[:, k], 1e-300)


def overshoot_onset(gains, overshoot, threshold: float = OVERSHOOT_REFERENCE) -> float:
    """The smallest gain at which ``overshoot`` (ascending ``gains``) reaches ``threshold``
    [rad], by linear interpolation between the grid's gains; NaN when it never does, the
    first gain when it does there already."""
    g = np.asarray(gains, dtype=float)
    o = np.asarray(overshoot, dtype=float)
    above = np.flatnonzero(o >= threshold)
    if above.size == 0:
        return float("nan")
    i = int(above[0])
    if i == 0:
        return float(g[0])
    f = (threshold - o[i - 1]) / (o[i] - o[i - 1])
    return float(g[i - 1] + f * (g[i] - g[i - 1]))
