"""The linearised trunk with delayed spindle feedback, as a system with discrete delays.

About a frame of the desired motion (or a static posture, a frame at rest) with
feed-forward activation ``a_ff``, the state ``x = (q - q_d, W - W_d)`` obeys

.. math::
    x'(t) = A_0 x(t) + \\sum_k A_k x(t - \\tau_k),\\qquad
    A_k = \\begin{bmatrix} 0 & 0 \\\\ J^{-1} \\sum_{i: \\tau_i = \\tau_k} g_i P_i & 0
          \\end{bmatrix}

where ``A_0`` is the open-loop state matrix of paper eq. 8
(:func:`spinestab.mechanics.stability.linearize`: intrinsic stiffness and damping at
``a_ff``) and each muscle i with feedback adds, delayed by its own ``tau_i``, the body-frame
moment per radian of delayed posture error

.. math::
    P_i = \\rho\\, \\kappa_i\\, c_i\\, u_i\\; r_i R_i^\\mathsf{T},

with ``R_i = dL_i/dq`` (its length change per radian), ``r_i`` its body-frame moment per
newton (``moment_arm_T``), ``u_i = f_max f_L f_V`` the active force per unit activation at
the desired length and velocity, ``c_i`` the activation per unit spindle rate and ``g_i``
its gain (``a = clip(a_ff + c r(t - tau))``, :mod:`spinestab.forward.reflex`).

The linearisation of eq. 3
--------------------------
* **Velocity term.** Along the desired motion the stretch ``l - l_d`` is zero, so the
  derivative of ``g (l - l_d) ldot^0.3`` with respect to ``ldot`` vanishes: to first order
  the reflex feeds back the delayed *length* error only, with the slope
  ``g kappa_i``, ``kappa_i = ldot_d^0.3`` (the desired lengthening rate of the frame) on the
  dynamic branch. No delayed velocity feedback appears.
* **Static branch.** A muscle that shortens or is isometric along the desired motion
  (``ldot_d <= 0``, every muscle at a static posture) is on the static branch:
  ``kappa_i = 0.1``. With ``continuous=True`` the law's ``max(ldot^0.3, 0.1)`` gives
  ``kappa_i = max(ldot_d^0.3, 0.1)``; this is also the exact small-amplitude slope of the
  continuous law at a posture. With the paper's law a muscle lengthening slower than
  0.46 mm/s gets ``ldot_d^0.3 < 0.1``.
* **Rectification.** ``max(l - l_d, 0)`` is not differentiable at the reference: the
  slope is ``g kappa`` for stretch and 0 for shortening. ``rho`` (``rectification``) is the
  slope taken: 1 treats every muscle as stretched (the largest loop gain, an upper bound),
  0.5 the mean of the two one-sided slopes (the central difference, and the describing
  function of a half-wave rectifier for the fundamental of a sinusoidal oscillation about
  the reference, whose other part is a bias). Default 0.5. It does not describe a
  monotone drift (a real root, the lower critical gain): that stretches one side only, so
  the rectified loop's real modes are those of one-sided loops (full slope on the muscles
  the drift stretches, none on the others), which :mod:`spinestab.analysis.drift` finds
  from :meth:`DelayedLoop.drift_channels`; :func:`spinestab.analysis.maps.rightmost` takes
  the rightmost of both (docs/delay-stability.md, §1: at 34° flexion a drift threshold of
  g = 847 against the ρ-loop's 267).
* **Saturation.** A muscle with ``a_ff >= 1`` cannot add activation: ``P_i = 0``.

Limits: it is a small-signal, frozen-time model. It misses the jump of the paper's law at
``ldot = 0+`` and the amplitude-dependent gain ``ldot^0.3`` of the dynamic branch about a
posture (the product ``(l - l_d) ldot^0.3`` of two small quantities, of order
amplitude^1.3), the bias of the rectifier, saturation of ``a_ff + a_fb`` at 1, the change
of ``R_i`` and ``u_i`` within a delay, and everything :mod:`spinestab.mechanics.stability`
drops (gyroscopic and ``d(B W)/dq`` terms). The delayed moment uses the moment arm at the
current time and the length error at the delayed one (both of the frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.analysis.drift import Channels
from spinestab.analysis.spectrum import DelaySystem
from spinestab.errors import InputError
from spinestab.forward.reflex import SPINDLE_EXPONENT, STATIC_BRANCH_FACTOR, ReflexGains
from spinestab.mechanics import stability
from spinestab.mechanics.model import Model
from spinestab.mechanics.motion import Motion
from spinestab.mechanics.problem import MotionFrames, evaluate_motion
from spinestab.mechanics.stability import StiffnessModel

#: Default slope of the rectified stretch (see the module docstring). [-]
DEFAULT_RECTIFICATION = 0.5


@dataclass(frozen=True)
class DelayedLoop:
    """The linearised closed loop at each of n frames, per unit gain of each muscle.

    A0 : (n, 6, 6) open-loop state matrix (eq. 8) at the feed-forward activation [1/s, 1/s^2].
    unit_feedback : (n, m, 3, 3) ``J^-1 P_i`` per unit gain: the angular acceleration per
        radian of delayed posture error of muscle i, to be multiplied by g_i [1/s^2 per rad].
    branch_factor : (n, m) kappa_i [(m/s)^0.3]; saturated : (n, m) muscles with a_ff >= 1.
    gain, delay : (m,) the reflex's g and tau [-, s]; rectification : rho [-].
    time : (n,) frame times [s].
    stretch : (n, m, 3) ``R_i = dL_i/dq`` [m/rad]; full_slope : (n, m, 3) ``J^-1 P_i / R_i``
        at the full slope (rho = 1) per unit gain: the angular acceleration per metre of
        delayed stretch [1/(s^2 m)], the rank-one factors of the drift analysis
        (:meth:`drift_channels`).
    """

    A0: np.ndarray
    unit_feedback: np.ndarray
    branch_factor: np.ndarray
    saturated: np.ndarray
    gain: np.ndarray
    delay: np.ndarray
    rectification: float
    time: np.ndarray
    stretch: np.ndarray
    full_slope: np.ndarray

    @property
    def n_frames(self) -> int:
        return self.A0.shape[0]

    def feedback_matrix(self, frame: int, gain=None) -> np.ndarray:
        """``J^-1 sum_i g_i P_i`` over every muscle (all delays together), (3, 3)."""
        g = self.gain if gain is None else _check_gain(gain, self.gain.shape)
        return np.tensordot(g, self.unit_feedback[frame], axes=1)

    def system(self, frame: int, *, gain_scale: float = 1.0, delay=None) -> DelaySystem:
        """The delay system at ``frame`` with every gain times ``gain_scale`` and, if given,
        ``delay`` [s] (a scalar for every muscle, or (m,)) instead of the reflex's."""
        scale = _check_scalar("gain scale", gain_scale)
        tau = self.delay if delay is None else _check_delay(delay, self.delay.shape)
        g = scale * self.gain
        # Muscles without feedback add no delayed term (nor stretch the delay interval).
        on = (g > 0) & ~self.saturated[frame]
        taus, inverse = np.unique(tau[on], return_inverse=True)
        blocks = np.zeros((taus.size, 3, 3))
        np.add.at(blocks, inverse, g[on, None, None] * self.unit_feedback[frame][on])
        A = np.zeros((taus.size, 6, 6))
        A[:, 3:, :3] = blocks
        return DelaySystem(A0=self.A0[frame], A=A, delays=taus)

    def drift_channels(self, frame: int, *, gain_scale: float = 1.0, delay=None) -> Channels:
        """The rectified feedback at ``frame`` as rank-one channels, for
        :mod:`spinestab.analysis.drift` (the muscles with feedback; gains and delays as in
        :meth:`system`)."""
        scale = _check_scalar("gain scale", gain_scale)
        tau = self.delay if delay is None else _check_delay(delay, self.delay.shape)
        g = scale * self.gain
        on = (g > 0) & ~self.saturated[frame]
        return Channels(
            A0=self.A0[frame],
            acceleration=g[on, None] * self.full_slope[frame][on],
            stretch=self.stretch[frame][on],
            delay=tau[on],
        )

    def undelayed(self, frame: int, *, gain_scale: float = 1.0) -> np.ndarray:
        """The state matrix with the same feedback and no delay, (6, 6)."""
        A = self.A0[frame].copy()
        A[3:, :3] += _check_scalar("gain scale", gain_scale) * self.feedback_matrix(frame)
        return A


def _check_scalar(what: str, value) -> float:
    v = float(value)
    if not np.isfinite(v) or v < 0:
        raise InputError(f"{what} must be finite and >= 0, got {value!r}")
    return v


def _check_gain(gain, shape) -> np.ndarray:
    g = np.broadcast_to(np.asarray(gain, dtype=float), shape)
    if not np.all(np.isfinite(g)) or np.any(g < 0):
        raise InputError(f"reflex gains must be finite and >= 0, got {np.unique(g).tolist()}")
    return g


def _check_delay(delay, shape) -> np.ndarray:
    t = np.broadcast_to(np.asarray(delay, dtype=float), shape)
    if not np.all(np.isfinite(t)) or np.any(t < 0):
        raise InputError(f"reflex delays must be finite and >= 0 s, got {np.unique(t).tolist()} s")
    return t


def loop_inputs(
    activation, reflex: ReflexGains, rectification, shape: tuple[int, int], owner: str
) -> tuple[np.ndarray, float]:
    """The checked feed-forward activation (n, m) and rectification of a loop; ``owner``
    names the m muscles in the error (``"the model has {} muscles"``)."""
    a = np.broadcast_to(np.asarray(activation, dtype=float), shape)
    if not np.all(np.isfinite(a)):
        raise InputError("feed-forward activation must be finite")
    m = shape[1]
    if reflex.gain.shape != (m,):
        raise InputError(f"reflex gains are for {reflex.gain.size} muscles, {owner.format(m)}")
    rho = float(rectification)
    if not (np.isfinite(rho) and 0.0 <= rho <= 1.0):
        raise InputError(f"rectification must be in [0, 1], got {rectification!r}")
    return a, rho


def branch_factor(desired_velocity, *, continuous: bool = False) -> np.ndarray:
    """kappa: the slope factor of eq. 3 at the desired lengthening rate (module docstring)."""
    v = np.asarray(desired_velocity, dtype=float)
    dyn = np.power(np.maximum(v, 0.0), SPINDLE_EXPONENT)
    if continuous:
        dyn = np.maximum(dyn, STATIC_BRANCH_FACTOR)
    return np.where(v > 0.0, dyn, STATIC_BRANCH_FACTOR)


def delayed_loop(
    model: Model,
    frames: MotionFrames,
    activation,
    reflex: ReflexGains,
    *,
    stiffness: StiffnessModel | None = None,
    rectification: float = DEFAULT_RECTIFICATION,
) -> DelayedLoop:
    """Linearise the reflex loop at every frame of ``frames`` (see the module docstring).

    ``activation`` (n, m) is the feed-forward activation; ``reflex`` the per-muscle gains,
    activation per rate and delays (:func:`spinestab.forward.reflex.reflex_gains`);
    ``stiffness`` the intrinsic stiffness model of ``A0`` (default :class:`StiffnessModel`).
    """
    stiffness = StiffnessModel() if stiffness is None else stiffness
    n, m = frames.motion.n_frames, model.n_muscles
    a, rho = loop_inputs(activation, reflex, rectification, (n, m), "the model has {} muscles")
    lin = stability.linearize(model, frames, a, stiffness=stiffness)
    kappa = branch_factor(frames.velocity, continuous=reflex.continuous)
    saturated = a >= 1.0
    u = frames.muscle.active_per_activation
    weight = np.where(saturated, 0.0, rho * kappa * u * reflex.activation_per_rate)
    r_T = frames.moment_arm_T  # (n, m, 3): body-frame moment per newton
    R = frames.geometry.moment_arm  # (n, m, 3): dL/dq
    P = weight[..., None, None] * (r_T[..., :, None] * R[..., None, :])
    Jinv = np.linalg.inv(model.body.inertia_T)
    full = np.where(saturated, 0.0, kappa * u * reflex.activation_per_rate)
    return DelayedLoop(
        A0=lin.A,
        unit_feedback=np.einsum("ab,nmbc->nmac", Jinv, P),
        branch_factor=kappa,
        saturated=saturated,
        gain=np.array(reflex.gain),
        delay=np.array(reflex.delay),
        rectification=rho,
        time=np.array(frames.motion.time),
        stretch=np.array(R),
        full_slope=full[..., None] * np.einsum("ab,nmb->nma", Jinv, r_T),
    )


def posture_frames(model: Model, q, *, external_moment_T=None) -> MotionFrames:
    """Frames of static postures ``q`` (n, 3) [rad] at rest, one per posture."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if q.shape[1] != 3 or not np.all(np.isfinite(q)):
        raise InputError(f"postures must be finite (n, 3) angles in rad, got shape {q.shape}")
    n = q.shape[0]
    motion = Motion(time=np.arange(n, dtype=float), q=q, qd=np.zeros_like(q), qdd=np.zeros_like(q))
    return evaluate_motion(model, motion, external_moment_T=external_moment_T)
