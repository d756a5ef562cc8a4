r"""The lumbar chain with delayed spindle feedback, as a system with discrete delays.

At a static posture ``q*`` held at rest with the feed-forward activation ``a_ff`` frozen,
the chain's linearised Lagrange equations in the coordinates ``r`` of a kinematic mode
(``q = q* + C r``, :func:`spinestab.mechanics.chain.mode_matrix`) are

.. math::
    M \ddot r + D \dot r + K r = -\sum_k G_k\, r(t - \tau_k), \qquad
    G_k = C^\mathsf{T} \Big(\sum_{i:\, \tau_i = \tau_k} g_i\, w_i\,
          \nabla L_i \nabla L_i^\mathsf{T}\Big) C, \qquad
    w_i = \rho\, \kappa\, c_i\, u_i,

with ``M``, ``D``, ``K`` the mass matrix, muscle damping and potential Hessian of
:func:`spinestab.mechanics.chain_stability.chain_linearization` (intrinsic Bergmark
stiffness at ``a_ff``, discs, gravity), ``nabla L_i = dL_i/dq`` the fascicle's length change
per radian (:func:`spinestab.mechanics.chain_kinematics.chain_geometry`), ``u_i = f_max f_L
f_V`` its active force per unit activation (``dF/da``), ``c_i`` the activation per unit
spindle rate and ``g_i`` its gain.

Derivation (the single-joint law of :mod:`spinestab.forward.reflex` and its linearisation in
:mod:`spinestab.analysis.loop`, unchanged): the spindle drives
``a_i = clip(a_ff,i + c_i r_i(t - tau_i), 0, 1)`` with ``r_i = g_i kappa (L_i - L_i*)`` on
stretch. At rest every fascicle is isometric, so it is on the static branch,
``kappa = 0.1`` with either form of the law (:func:`spinestab.analysis.loop.branch_factor`
at zero velocity), and the velocity term of eq. 3 does not enter to first order. The
rectified stretch has the slope ``rho`` (``rectification``, default 0.5 as the single-joint
loop); a fascicle with ``a_ff >= 1`` adds nothing. The extra tension
``u_i c_i r_i(t - tau_i)`` does the virtual work ``-F dL``: its generalised force is
``-nabla L_i F_i`` -- a delayed spring of stiffness ``g_i w_i`` along ``nabla L_i``, which
restores the posture (the sign of the single-joint loop: there the body-frame moment per
newton is ``r_T = -B^T nabla L``, so ``J W' = ... - sum g w B^T nabla L nabla L^T q(t -
tau)``, and with ``W = E qdot``, ``M = E^T J E`` this is the equation above).

State ``x = (r, rdot)``: ``A0 = [[0, I], [-M^-1 K, -M^-1 D]]``,
``A_k = [[0, 0], [-M^-1 G_k, 0]]`` (:class:`spinestab.analysis.spectrum.DelaySystem`).

Limits: as :mod:`spinestab.analysis.loop` (small-signal, frozen activation, rectifier as a
describing-function slope), at rest only (the chain's linearisation drops velocity terms),
every fascicle homonymous (its own spindle), and the reduced modes impose their constraint
on the perturbation too (the rhythm's fixed shares, or locked levels).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.analysis.drift import Channels
from spinestab.analysis.loop import (
    DEFAULT_RECTIFICATION,
    _check_delay,
    _check_gain,
    _check_scalar,
    branch_factor,
    loop_inputs,
)
from spinestab.analysis.spectrum import DelaySystem
from spinestab.errors import InputError
from spinestab.forward.reflex import ReflexGains, reflex_gains
from spinestab.mechanics.chain import LEVELS, N_CHAIN_DOF, N_LEVELS, ChainModel, mode_matrix
from spinestab.mechanics.chain_kinematics import as_chain_frames
from spinestab.mechanics.chain_problem import chain_problems
from spinestab.mechanics.chain_stability import chain_matrices, chain_state_matrix


@dataclass(frozen=True)
class ChainDelayedLoop:
    """The chain's linearised closed loop at n postures, d mode coordinates, m fascicles.

    A0 : (n, 2d, 2d) open-loop state matrix at rest [1/s, 1/s^2].
    M, D, K : (n, d, d) mass [kg m^2], damping [N·m·s/rad], stiffness [N·m/rad].
    gradient : (n, m, d) ``C^T dL_i/dq`` [m/rad]; weight : (n, m) ``w_i`` [N/m per unit
        gain] (0 where saturated); saturated : (n, m) fascicles with ``a_ff >= 1``.
    gain, delay : (m,) the reflex's g and tau [-, s]; rectification : rho [-].
    C : (15, d) the mode matrix; q : (n, 15) the postures [rad].
    full_weight : (n, m) the weight at the full slope, ``w_i`` without rho (the drift
        analysis, :meth:`drift_channels`).
    """

    A0: np.ndarray
    M: np.ndarray
    D: np.ndarray
    K: np.ndarray
    gradient: np.ndarray
    weight: np.ndarray
    saturated: np.ndarray
    gain: np.ndarray
    delay: np.ndarray
    rectification: float
    full_weight: np.ndarray
    C: np.ndarray
    q: np.ndarray

    @property
    def n_frames(self) -> int:
        return self.A0.shape[0]

    @property
    def dimension(self) -> int:
        """d, the number of mode coordinates."""
        return self.C.shape[1]

    def feedback_stiffness(self, frame: int, gain=None) -> np.ndarray:
        """``sum_i g_i w_i b_i b_i^T`` over every fascicle (all delays together), (d, d),
        ``b_i = C^T dL_i/dq``: the reflex's stiffness at zero frequency. [N·m/rad]"""
        g = self.gain if gain is None else _check_gain(gain, self.gain.shape)
        b = self.gradient[frame]
        return (b * (g * self.weight[frame])[:, None]).T @ b

    def system(self, frame: int, *, gain_scale: float = 1.0, delay=None) -> DelaySystem:
        """The delay system at ``frame`` with every gain times ``gain_scale`` and, if given,
        ``delay`` [s] (a scalar for every fascicle, or (m,)) instead of the reflex's."""
        scale = _check_scalar("gain scale", gain_scale)
        tau = self.delay if delay is None else _check_delay(delay, self.delay.shape)
        gw = scale * self.gain * self.weight[frame]
        on = gw > 0.0  # fascicles without feedback add no delayed term
        taus, group = np.unique(tau[on], return_inverse=True)
        b = self.gradient[frame][on]
        d = self.dimension
        A = np.zeros((taus.size, 2 * d, 2 * d))
        for k in range(taus.size):
            bk = b[group == k]
            G = (bk * gw[on][group == k][:, None]).T @ bk
            A[k, d:, :d] = -np.linalg.solve(self.M[frame], G)
        return DelaySystem(A0=self.A0[frame], A=A, delays=taus)

    def drift_channels(self, frame: int, *, gain_scale: float = 1.0, delay=None) -> Channels:
        """The rectified feedback at ``frame`` as rank-one channels for
        :mod:`spinestab.analysis.drift`: fascicle i adds ``-M^-1 b_i g_i w_i`` per metre of
        delayed stretch ``b_i . x`` at the full slope (gains and delays as in :meth:`system`)."""
        scale = _check_scalar("gain scale", gain_scale)
        tau = self.delay if delay is None else _check_delay(delay, self.delay.shape)
        gw = scale * self.gain * self.full_weight[frame]
        on = gw > 0.0
        b = self.gradient[frame][on]
        return Channels(
            A0=self.A0[frame],
            acceleration=-np.linalg.solve(self.M[frame], (b * gw[on][:, None]).T).T,
            stretch=b,
            delay=tau[on],
        )

    def mode_shares(self, v) -> np.ndarray:
        """Share of a mode with mode-coordinate part ``v`` (d,) at each level, (5,)."""
        share = (np.abs(self.C @ np.asarray(v)) ** 2).reshape(N_LEVELS, 3).sum(axis=1)
        return share / share.sum()

    def undelayed(self, frame: int, *, gain_scale: float = 1.0) -> np.ndarray:
        """The state matrix with the same feedback and no delay, (2d, 2d)."""
        d = self.dimension
        A = self.A0[frame].copy()
        G = _check_scalar("gain scale", gain_scale) * self.feedback_stiffness(frame)
        A[d:, :d] -= np.linalg.solve(self.M[frame], G)
        return A

    def level_shares(self, frame: int, root: complex, system: DelaySystem) -> np.ndarray:
        """Share of the mode of ``root`` (a root of ``system``, this loop's at ``frame``) at
        each level: ``|(C v)_j|^2`` summed over the level's three angles, normalised, (5,),
        with ``v`` the angle part of the null vector of ``Delta(root)``."""
        if system.dimension != 2 * self.dimension:
            raise InputError(
                f"level shares: the system has dimension {system.dimension}, this loop's "
                f"systems have {2 * self.dimension}"
            )
        return self.mode_shares(system.null_vector(root)[: self.dimension])


def level_of_mode(shares) -> str:
    """The level that carries most of a mode with per-level ``shares`` (5,)."""
    return LEVELS[int(np.argmax(shares))]


@dataclass(frozen=True)
class _Fascicles:
    """The chain's fascicle names and groups as :func:`reflex_gains` reads a model."""

    names: tuple[str, ...]
    groups: tuple[str, ...]

    @property
    def n_muscles(self) -> int:
        return len(self.names)

    def group_mask(self, group: str) -> np.ndarray:
        mask = np.asarray(self.groups) == group
        if not mask.any():
            known = ", ".join(dict.fromkeys(self.groups))
            raise KeyError(f"no fascicle group {group!r}; known: {known}")
        return mask

    def muscle_index(self, name: str) -> int:
        if name not in self.names:
            raise KeyError(f"no fascicle named {name!r} in the chain")
        return self.names.index(name)


def chain_reflex_gains(model: ChainModel, **options) -> ReflexGains:
    """:func:`spinestab.forward.reflex.reflex_gains` for the chain's fascicles (the same
    keywords: global values, then the chain's groups, then fascicle names)."""
    return reflex_gains(_Fascicles(model.names, model.groups), **options)


def _mode(model: ChainModel, mode) -> np.ndarray:
    if isinstance(mode, str):
        try:
            return mode_matrix(model, mode)
        except ValueError as err:
            raise InputError(str(err)) from None
    C = np.asarray(mode, dtype=float)
    if C.ndim != 2 or C.shape[0] != N_CHAIN_DOF or not 1 <= C.shape[1] <= N_CHAIN_DOF:
        raise InputError(f"mode matrix must have shape ({N_CHAIN_DOF}, d), got {C.shape}")
    if not np.all(np.isfinite(C)) or np.linalg.matrix_rank(C) < C.shape[1]:
        raise InputError("mode matrix must be finite with independent columns")
    return C


def chain_delayed_loop(
    model: ChainModel,
    q,
    activation,
    reflex: ReflexGains,
    *,
    bergmark_q: float,
    mode="independent",
    rectification: float = DEFAULT_RECTIFICATION,
) -> ChainDelayedLoop:
    """Linearise the chain's reflex loop at the static postures ``q`` (n, 15) [rad].

    ``activation`` (n, m) the feed-forward activation (e.g. of
    :func:`spinestab.optimize.chain_static.chain_static_optimization`); ``reflex`` per
    fascicle (:func:`chain_reflex_gains`); ``bergmark_q`` the intrinsic stiffness of ``K``;
    ``mode`` a kinematic mode name or a (15, d) mode matrix ``C`` (module docstring).
    """
    q = as_chain_frames(q)
    n, m = q.shape[0], model.n_muscles
    C = _mode(model, mode)
    a, rho = loop_inputs(activation, reflex, rectification, (n, m), "the chain has {} fascicles")
    problems = chain_problems(model, q)  # geometry and muscle state at rest
    muscle = problems.muscle
    M, D, K = chain_matrices(
        model,
        q,
        muscle.force(a),
        muscle.dforce_dvelocity(a),
        bergmark_q=bergmark_q,
        C=C,
        geometry=problems.geometry,
    )
    # At rest every fascicle is isometric: the static branch of eq. 3.
    kappa = branch_factor(np.zeros((n, m)), continuous=reflex.continuous)
    b = np.einsum("nmk,kd->nmd", problems.geometry.moment_arm, C)
    return ChainDelayedLoop(
        **loop_fields(M, D, K, b, muscle.active_per_activation, kappa, a, reflex, rho),
        C=C,
        q=q,
    )


def loop_fields(M, D, K, gradient, active, kappa, a, reflex: ReflexGains, rho: float) -> dict:
    """The fields of :class:`ChainDelayedLoop` but the mode matrix and postures, from the
    linearisation ``M``, ``D``, ``K`` (n, d, d), the gradients ``C^T dL/dq`` (n, m, d), the
    active force per activation ``u`` (n, m), the branch factor ``kappa`` (n, m), the
    feed-forward ``a`` (n, m), the reflex and the rectifier's slope (module docstring)."""
    A = chain_state_matrix(M, D, K)
    saturated = a >= 1.0
    weight = np.where(saturated, 0.0, rho * kappa * active * reflex.activation_per_rate)
    full = np.where(saturated, 0.0, kappa * active * reflex.activation_per_rate)
    return dict(
        A0=A,
        M=M,
        D=D,
        K=K,
        gradient=gradient,
        weight=weight,
        saturated=saturated,
        gain=np.array(reflex.gain),
        delay=np.array(reflex.delay),
        rectification=rho,
        full_weight=full,
    )
