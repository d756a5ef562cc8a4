r"""The lumbar chain's delayed reflex loop along the frames of a motion.

At frame k of a motion with reference state ``(q, qdot, qddot)`` (in the range of a kinematic
mode, ``q = C r``) and the frame's feed-forward activation ``a_ff`` frozen, the chain's
equations of motion (:mod:`spinestab.forward.chain_simulate`)

.. math::
    C^\mathsf{T}\big[M(q)\ddot q + h(q, \dot q) - Q_g(q) - Q_{pas}(q) - Q_{ext}(q)\big]
    = C^\mathsf{T} Q_{mus}, \qquad Q_{mus} = -\sum_i F_i(L_i, \dot L_i, a_i)\, \nabla L_i(q),

linearised in ``q = q_ref + C dr`` (the frozen-time linearisation of
:mod:`spinestab.analysis.chain_loop`, now about a moving state) read

.. math::
    M\, \ddot{dr} + D\, \dot{dr} + K\, dr = -\sum_k G_k\, dr(t - \tau_k),

with (all projected on the mode, ``X -> C^T X C``; ``b_i = nabla L_i``, ``H_i = nabla^2
L_i``, ``v_i = b_i . qdot`` the lengthening velocity):

* ``M = M(q)``, the mass matrix (:func:`spinestab.mechanics.chain_stability.mass_matrix`).
* ``D = sum_i dF_i/dLdot b_i b_i^T + d h/d qdot``: muscle damping with ``f_V'`` at the
  actual lengthening velocity ``v_i``, and the Coriolis and gyroscopic terms.
* ``K = K_pot + sum_i dF_i/dLdot b_i (H_i qdot)^T + d(M(q) qddot_ref + h)/dq + K_ext``:
  the potential Hessian of :func:`~spinestab.mechanics.chain_stability.chain_linearization`
  (``sum F_i H_i + k_i b_i b_i^T``, gravity, discs; tensions with ``f_V`` at ``v_i``), the
  change of the lengthening velocity with the posture at fixed rates
  (``d Ldot / dq = H qdot``), the posture dependence of the inertial forces along the
  reference motion, and that of the planned external moment fixed in S (below). ``K`` is
  not symmetric along a motion.
* ``G_k`` as at rest, with the spindle on the dynamic branch: ``w_i = rho kappa_i c_i u_i``,
  ``kappa_i = branch_factor(v_i)`` (``v_i^0.3`` when the fascicle lengthens, 0.1 otherwise;
  :func:`spinestab.analysis.loop.branch_factor`, the single-joint loop's linearisation of
  eq. 3: along the reference the stretch is zero, so the velocity factor enters at its
  reference value only), ``u_i = f_max f_L f_V`` at ``(L_i, v_i)``.

Material stiffness ``k_i``: Bergmark's ``q_B F_i / L_i`` (``bergmark_q``, as at rest) or,
with ``bergmark_q=None``, the Hill model's own ``dF_i/dL`` at ``(L_i, v_i, a_ff)`` -- the
stiffness of the forward simulation, for comparisons with it.

Derivatives (Lagrange's equations; the muscle terms are those of the single-joint
linearisation, :mod:`spinestab.mechanics.stability`, with ``dF = F_L dL + F_V dLdot``,
``dL = b . dq``, ``dLdot = b . dqdot + (H qdot) . dq``):

* ``d(M qddot + h)/dq`` and ``dh/dqdot``: the chain's inverse dynamics written as
  polynomials of its kinematic vectors (axes, level centres, centres of mass, inertia
  tensors; :func:`newton_euler_force`, equal to
  :func:`spinestab.mechanics.chain_dynamics.level_dynamics`, the equations
  :func:`spinestab.forward.chain_simulate.simulate_chain` integrates, to rounding) and
  differentiated along the tangents of those vectors by complex steps, exact to rounding
  (:func:`inertial_derivatives`). The tests compare them with central differences of
  ``level_dynamics`` (and their Richardson extrapolation).
* The planned external moment ``m`` on the top body, fixed in S, has the generalised force
  ``Q_ext,s = a_s . m`` (``a_s`` the axis of coordinate s, every coordinate moves the top
  body); the axis turns rigidly with every coordinate before it in the chain (a lower
  level, or an earlier Cardan angle of the same level: the point derivatives of
  :mod:`spinestab.mechanics.chain_stability`), ``d a_s / d q_p = a_p x a_s`` for such
  ``p`` and 0 otherwise, so ``K_ext[s, p] = -(a_p x a_s) . m``.

At rest (``qdot = qddot = 0``, no external moment) every added term is exactly zero and
the loop is :func:`~spinestab.analysis.chain_loop.chain_delayed_loop`'s (the tests compare
them).

:func:`chain_linear_response` integrates the time-varying linearisation along consecutive
frames (the finite-horizon response of :mod:`spinestab.analysis.horizon` for the chain), with
the forward simulation's discretisation: RK4 at the motion's step, the matrices at a step's
start, the mean of both ends at the half step, and the end; the delayed stretch of every
fascicle (``kappa_i b_i . dq`` at the step points) read by the simulation's linear
interpolation (:func:`spinestab.forward.reflex.delay_taps`, zero before the start), and
the pulse on the top body at its exact step average. The delayed stretch uses the
fascicle's gradient and branch factor of the delayed time, the force its ``u_i`` and
gradient of the current time (the time-varying linearisation of eq. 3, not the frozen
one). The tests compare it with the difference of two forward runs.

Limits: those of :mod:`spinestab.analysis.chain_loop` (small signal, frozen activation,
the rectifier as a slope ``rho``, homonymous feedback); the frozen-time roots
(:meth:`ChainMotionLoop.system`) hold the frame's matrices fixed over the delay.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.analysis.chain_loop import (
    ChainDelayedLoop,
    _mode,
    chain_reflex_gains,
    loop_fields,
)
from spinestab.analysis.loop import (
    DEFAULT_RECTIFICATION,
    _check_scalar,
    branch_factor,
    loop_inputs,
)
from spinestab.errors import InputError
from spinestab.forward.perturbation import Perturbation, step_average
from spinestab.forward.reflex import ReflexGains, delay_taps
from spinestab.mechanics.chain import N_CHAIN_DOF, N_LEVELS, ChainModel
from spinestab.mechanics.chain_kinematics import body_points, chain_pose
from spinestab.mechanics.chain_problem import ChainProblems, chain_problems
from spinestab.mechanics.chain_stability import (
    chain_matrices,
    chain_state_matrix,
    mass_matrix,
    reduced_length_hessian_along,
)

#: Frames per pass of the fascicles' length Hessians (bounds their (frames, m, d, d)).
_HESSIAN_CHUNK = 16
#: Largest distance of a reference state from the mode's range (q = C r). [rad, rad/s]
_RANGE_TOL = 1e-9


@dataclass(frozen=True)
class ChainMotionLoop(ChainDelayedLoop):
    """:class:`~spinestab.analysis.chain_loop.ChainDelayedLoop` at n frames of a motion
    (module docstring); its ``system``, ``undelayed`` and ``level_shares`` are the frozen-time
    ones, usable by :func:`~spinestab.analysis.spectrum.rightmost_roots` and
    :func:`~spinestab.analysis.chain_maps.chain_stability_map`.

    qd, qdd : (n, 15) the reference rates [rad/s] and accelerations [rad/s^2].
    frames : (n,) the frames' indices into the motion given.
    velocity : (n, m) reference lengthening velocities [m/s]; branch_factor : (n, m) kappa
        [(m/s)^0.3].
    moment_map : (n, d, 3) generalised force per N·m of moment on the top body, S
        components [N·m per N·m]; top_rotation : (n, 3, 3) the top body's rotation to S.
    """

    qd: np.ndarray
    qdd: np.ndarray
    frames: np.ndarray
    velocity: np.ndarray
    branch_factor: np.ndarray
    moment_map: np.ndarray
    top_rotation: np.ndarray


def _states(q, qd, qdd, activation, m: int):
    """The checked reference states ``[q, qd, qdd]`` (n, 15) and activation (n, m)."""
    out = []
    for name, x in (("q", q), ("qd", qd), ("qdd", qdd)):
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != N_CHAIN_DOF:
            raise InputError(
                f"chain_motion_loop: {name} must have shape (n, {N_CHAIN_DOF}), got {x.shape}"
            )
        if not np.all(np.isfinite(x)):
            raise InputError(f"chain_motion_loop: {name} must be finite")
        out.append(x)
    n = out[0].shape[0]
    for name, x in zip(("qd", "qdd"), out[1:]):
        if x.shape[0] != n:
            raise InputError(
                f"chain_motion_loop: {name} has {x.shape[0]} frames, q has {n}; allowed: equal"
            )
    a = np.asarray(activation, dtype=float)
    if a.ndim != 2 or a.shape != (n, m):
        raise InputError(
            f"chain_motion_loop: activation must have shape ({n}, {m}) (frames, fascicles), "
            f"got {a.shape}"
        )
    return out, a


def _frame_rows(frames, n: int) -> np.ndarray:
    """The checked frame indices (all n when ``frames`` is None)."""
    if frames is None:
        return np.arange(n)
    rows = np.atleast_1d(np.asarray(frames))
    if rows.ndim != 1 or rows.size == 0 or not np.issubdtype(rows.dtype, np.integer):
        raise InputError(
            f"chain_motion_loop: frames must be a non-empty list of integers, got {frames!r}"
        )
    bad = (rows < 0) | (rows >= n)
    if bad.any():
        raise InputError(
            f"chain_motion_loop: frame {int(rows[bad][0])} is out of range; allowed: 0 to {n - 1}"
        )
    return rows.astype(np.int64)


def _check_range(name: str, x: np.ndarray, C: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``x`` (k, 15) at the frames ``rows`` in mode coordinates (k, d); InputError off the
    mode's range."""
    pinv = np.linalg.pinv(C)
    r = x @ pinv.T
    off = np.abs(x - r @ C.T).max(axis=1)
    if off.size and off.max() > _RANGE_TOL:
        i = int(np.argmax(off))
        raise InputError(
            f"chain_motion_loop: {name} at frame {rows[i]} is not in the mode's range "
            f"(q = C r): off by {off[i]:.3g}; allowed: at most {_RANGE_TOL:g}"
        )
    return r


_LEVEL_OF = np.repeat(np.arange(N_LEVELS), 3)  # level of each of the 15 coordinates
#: Imaginary step of the complex-step derivatives (Squire & Trapp 1998, SIAM Rev. 40:110;
#: Martins, Sturdza & Alonso 2003, ACM TOMS 29:245): exact to rounding for any step small
#: enough, there being no subtraction. [rad, rad/s]
_COMPLEX_STEP = 1e-30


def newton_euler_force(a, c, x, inertia, mass, qd, qdd) -> np.ndarray:
    r"""``tau = M(q) qdd + h(q, qd)`` (B, 15) from the chain's kinematic vectors in S: the
    coordinates' axes ``a`` (B, 15, 3), the level centres ``c`` (B, 5, 3), the bodies'
    centres of mass ``x`` (B, 5, 3) and inertia tensors ``inertia`` (B, 5, 3, 3) about them,
    masses ``mass`` (5,), rates ``qd`` and accelerations ``qdd`` (B, 15).

    The sums of :func:`spinestab.mechanics.chain_dynamics.level_dynamics` written as
    polynomials of these vectors (Featherstone 2008, Rigid Body Dynamics Algorithms, ch. 3
    and 5; the tests compare them): with ``W_p = sum_{r<p} a_r qd_r`` the angular velocity
    of the frame that carries axis p, ``adot_p = W_p x a_p``; body b (moved by the
    coordinates p < 3b) has ``omega_b = sum_p a_p qd_p``, ``alpha_b = sum_p a_p qdd_p +
    qd_p adot_p``, ``xdot_b = sum_p qd_p a_p x (x_b - c_p)``, ``xddot_b = sum_p qdd_p a_p x
    (x_b - c_p) + qd_p (adot_p x (x_b - c_p) + a_p x (xdot_b - cdot_p))`` (``c_p`` the centre
    of p's level, ``cdot`` its velocity by the same sum); the moment about level j's centre
    of the bodies above it, ``N_j = sum_{b>j} (x_b - c_j) x m_b xddot_b + I_b alpha_b +
    omega_b x I_b omega_b``; and ``tau_p = a_p . N_{level(p)}``. Real or complex inputs.
    """
    rate = a * qd[..., None]
    cum = np.cumsum(rate, axis=1)
    adot = np.cross(cum - rate, a)  # W_p x a_p
    g = a * qdd[..., None] + adot * qd[..., None]
    acc = np.cumsum(g, axis=1)
    last = 3 * np.arange(1, N_LEVELS + 1) - 1  # the last coordinate moving body b
    omega, alpha = cum[:, last], acc[:, last]  # (B, 5, 3)
    cp = c[:, _LEVEL_OF]  # (B, 15, 3)
    # The sums over the coordinates below a body or a centre are prefix sums (coordinates
    # ordered bottom up), and sum_p u_p x (y - c_p) = (sum_p u_p) x y - sum_p u_p x c_p: every
    # cross product is of (B, 15, 3) or (B, 5, 3) vectors.
    zero = np.zeros_like(omega[:, :1])
    # Centre velocities: cdot_j = sum_{level(r) < j} qd_r a_r x (c_j - c_r).
    rc = np.cumsum(np.cross(rate, cp), axis=1)
    below_rate = np.concatenate([zero, omega[:, :-1]], axis=1)
    below_rc = np.concatenate([zero, rc[:, last[:-1]]], axis=1)
    cdot = np.cross(below_rate, c) - below_rc
    xdot = np.cross(omega, x) - rc[:, last]
    gc = np.cumsum(np.cross(g, cp), axis=1)[:, last]
    rcd = np.cumsum(np.cross(rate, cdot[:, _LEVEL_OF]), axis=1)[:, last]
    xddot = np.cross(alpha, x) - gc + np.cross(omega, xdot) - rcd
    Iw = np.einsum("Bbij,Bbj->Bbi", inertia, omega)
    spin = np.einsum("Bbij,Bbj->Bbi", inertia, alpha) + np.cross(omega, Iw)
    lin = mass[None, :, None] * xddot
    # N_j = sum_{b >= j} x_b x f_b + spin_b - c_j x sum_{b >= j} f_b (body index b from 0).
    above = np.arange(N_LEVELS)[None, :] >= np.arange(N_LEVELS)[:, None]  # (j, b)
    N = np.einsum("jb,Bba->Bja", above, np.cross(x, lin) + spin) - np.cross(
        c, np.einsum("jb,Bba->Bja", above, lin)
    )
    return np.einsum("Bpa,Bpa->Bp", a, N[:, _LEVEL_OF])


def _kinematic_vectors(model: ChainModel, q):
    """(a (n, 15, 3), c (n, 5, 3), x (n, 5, 3), inertia (n, 5, 3, 3)) at postures q (n, 15)."""
    pose = chain_pose(model, q)
    bodies = np.arange(1, N_LEVELS + 1)
    x = body_points(model, pose, bodies, model.com_S)
    R = pose.R[:, 1:]
    inertia = np.einsum("nbac,bcd,nbed->nbae", R, model.inertia_S, R)
    return pose.axes_S.reshape(-1, N_CHAIN_DOF, 3), pose.centre_S, x, inertia


def inertial_derivatives(model: ChainModel, q, qd, qdd, C: np.ndarray):
    """``C^T d tau/dq C`` and ``C^T d tau/dqd C`` (n, d, d) of ``tau = M(q) qdd + h(q, qd)``
    at the states (n, 15), exact to rounding: complex-step derivatives
    (:data:`_COMPLEX_STEP`) of :func:`newton_euler_force` along the tangents of its vectors.
    A change ``dq = C e_k`` turns everything above coordinate s rigidly about ``(a_s,
    c_s)`` by ``C_sk`` (the point derivatives of :mod:`spinestab.mechanics.chain_stability`):
    the tangent of a vector v above s is ``C_sk a_s x v`` (of a point ``a_s x (x - c_s)``,
    of an inertia tensor ``[w]x I - I [w]x``), summed over the coordinates below it.
    [N·m/rad, N·m·s/rad]"""
    n, d = q.shape[0], C.shape[1]
    a, c, x, inertia = _kinematic_vectors(model, q)
    Ca = C.T[None, :, :, None] * a[:, None]  # (n, d, 15, 3): C_sk a_s
    cum = np.cumsum(Ca, axis=2)
    w_axis = cum - Ca  # sum_{s<p} C_sk a_s (axes turn with the coordinates before them)
    ta = np.cross(w_axis, a[:, None])
    cp = c[:, _LEVEL_OF]
    below = _LEVEL_OF[None, :] < np.arange(N_LEVELS)[:, None]  # (5 centres, 15)
    tc = np.einsum(
        "js,nksja->nkja", below, np.cross(Ca[:, :, :, None], (c[:, None] - cp[:, :, None])[:, None])
    )
    moves = _LEVEL_OF[None, :] < np.arange(1, N_LEVELS + 1)[:, None]
    tx = np.einsum(
        "bs,nksba->nkba", moves, np.cross(Ca[:, :, :, None], (x[:, None] - cp[:, :, None])[:, None])
    )
    w_body = cum[:, :, 3 * np.arange(1, N_LEVELS + 1) - 1]  # (n, d, 5, 3)
    W = _skew(w_body)
    tI = W @ inertia[:, None] - inertia[:, None] @ W
    h = _COMPLEX_STEP
    flat = (n * d,)

    def rows(v, t):
        return (v[:, None] + 1j * h * t).reshape(flat + v.shape[1:])

    def same(v):
        return np.repeat(v[:, None], d, axis=1).reshape(flat + v.shape[1:])

    tau_q = newton_euler_force(
        rows(a, ta), rows(c, tc), rows(x, tx), rows(inertia, tI), model.mass, same(qd), same(qdd)
    )
    tau_qd = newton_euler_force(
        same(a), same(c), same(x), same(inertia), model.mass,
        rows(qd, np.broadcast_to(C.T[None], (n, d, N_CHAIN_DOF))), same(qdd),
    )  # fmt: skip
    Kq = np.einsum("se,nks->nek", C, tau_q.imag.reshape(n, d, N_CHAIN_DOF)) / h
    Dq = np.einsum("se,nks->nek", C, tau_qd.imag.reshape(n, d, N_CHAIN_DOF)) / h
    return Kq, Dq


def _skew(w):
    """``[w]x`` (..., 3, 3) of vectors (..., 3)."""
    out = np.zeros(w.shape + (3,), dtype=w.dtype)
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def external_stiffness(model: ChainModel, q, moment_S, C: np.ndarray) -> np.ndarray:
    """``-C^T dQ_ext/dq C`` (n, d, d) of a moment ``moment_S`` (n, 3) fixed in S on the top
    body (module docstring). [N·m/rad]"""
    pose = chain_pose(model, q)
    a = pose.axes_S.reshape(-1, N_CHAIN_DOF, 3)
    # dQ_s/dq_p = (a_p x a_s) . m for p < s (coordinates ordered bottom up, Cardan order).
    cross = np.cross(a[:, :, None, :], a[:, None, :, :])  # (n, p, s, 3)
    dQ = np.einsum("npsa,na->nsp", cross, moment_S)
    order = np.arange(N_CHAIN_DOF)
    dQ = np.where((order[None, :] < order[:, None])[None], dQ, 0.0)  # [s, p]: p < s
    return -np.einsum("sd,nsp,pe->nde", C, dQ, C)


def chain_motion_loop(
    model: ChainModel,
    q,
    qd,
    qdd,
    activation,
    reflex: ReflexGains,
    *,
    bergmark_q: float | None,
    mode="independent",
    external_moment_S=None,
    frames=None,
    rectification: float = DEFAULT_RECTIFICATION,
    potential_hessian=None,
) -> ChainMotionLoop:
    """Linearise the chain's reflex loop at the frames of a motion (module docstring).

    ``q``, ``qd``, ``qdd`` (n, 15) the reference motion [rad, rad/s, rad/s^2], in the range
    of ``mode`` (a mode name or a (15, d) mode matrix); ``activation`` (n, m) the
    feed-forward activation (e.g. of
    :func:`~spinestab.optimize.chain_static.chain_static_optimization` of that motion);
    ``reflex`` per fascicle (:func:`~spinestab.analysis.chain_loop.chain_reflex_gains`);
    ``bergmark_q`` the Bergmark coefficient of the material stiffness, or None for the
    Hill model's ``dF/dL``; ``external_moment_S`` (n, 3) or (3,) the planned moment on the
    top body, fixed in S [N·m]; ``frames`` the frames to linearise (indices, default all);
    ``potential_hessian`` (n, d, d) the potential Hessian of every frame when the caller has
    it (:func:`~spinestab.mechanics.chain_stability.chain_stiffness` at these tensions and
    ``bergmark_q``), not computed again.
    """
    parts, a = _motion_parts(
        model, q, qd, qdd, activation, bergmark_q, mode, external_moment_S, frames
    )
    a, rho = loop_inputs(a, reflex, rectification, a.shape, "the chain has {} fascicles")
    M, D, K = _motion_matrices(model, parts, a, bergmark_q, potential_hessian)
    problems, geom, k = parts.problems, parts.problems.geometry, parts.q.shape[0]
    kappa = branch_factor(problems.velocity, continuous=reflex.continuous)
    axes = geom.pose.axes_S.reshape(k, N_CHAIN_DOF, 3)
    return ChainMotionLoop(
        **loop_fields(
            M, D, K, parts.b, problems.muscle.active_per_activation, kappa, a, reflex, rho
        ),
        C=parts.C,
        q=parts.q,
        qd=parts.qd,
        qdd=parts.qdd,
        frames=parts.frames,
        velocity=np.array(problems.velocity),
        branch_factor=kappa,
        moment_map=np.einsum("pd,npa->nda", parts.C, axes),
        top_rotation=np.array(geom.pose.R[:, N_LEVELS]),
    )


@dataclass(frozen=True)
class _MotionParts:
    """What the loop along a motion owes to the reference motion alone, whatever the
    activations (k frames): the geometry and muscle state, the mass matrix ``M`` (k, d, d),
    the gradients ``b = C^T dL/dq`` (k, m, d), ``H v = C^T d2L C rd`` (the fascicles'
    ``d Ldot/dr`` at fixed rates) on the ``moving`` frames, the inertial ``Kq``, ``Dq`` on
    the ``inertial`` ones and the external moment's stiffness on the ``loaded`` ones."""

    C: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    frames: np.ndarray
    problems: ChainProblems
    M: np.ndarray
    b: np.ndarray
    moving: np.ndarray
    Hv: np.ndarray
    inertial: np.ndarray
    Kq: np.ndarray
    Dq: np.ndarray
    loaded: np.ndarray
    K_ext: np.ndarray


def _motion_parts(model, q, qd, qdd, activation, bergmark_q, mode, external_moment_S, frames):
    """The checked inputs of :func:`chain_motion_loop` at its frames: the
    :class:`_MotionParts` and the activations (k, m) of those frames."""
    C = _mode(model, mode)
    m = model.n_muscles
    (q, qd, qdd), a = _states(q, qd, qdd, activation, m)
    n = q.shape[0]
    rows = _frame_rows(frames, n)
    if bergmark_q is not None:
        _check_scalar("Bergmark q", bergmark_q)  # a number >= 0, or InputError
    ext = np.zeros((n, 3)) if external_moment_S is None else np.asarray(external_moment_S, float)
    if ext.shape == (3,):
        ext = np.broadcast_to(ext, (n, 3))
    if ext.shape != (n, 3) or not np.all(np.isfinite(ext)):
        raise InputError(
            f"chain_motion_loop: external_moment_S must be finite, shape ({n}, 3) or (3,), "
            f"got {ext.shape}"
        )
    q, qd, qdd, a, ext = q[rows], qd[rows], qdd[rows], a[rows], ext[rows]
    _check_range("q", q, C, rows)
    rd = _check_range("qd", qd, C, rows)
    _check_range("qdd", qdd, C, rows)
    problems = chain_problems(model, q, qd, qdd)  # geometry and muscle state at (L, Ldot)
    geom = problems.geometry
    M = np.einsum("pd,npq,qe->nde", C, mass_matrix(model, q), C)
    b = np.einsum("nmk,kd->nmd", geom.moment_arm, C)  # C^T dL/dq
    moving = np.flatnonzero(np.any(qd != 0.0, axis=1))
    Hv = np.empty((moving.size, m, C.shape[1]))
    for lo in range(0, moving.size, _HESSIAN_CHUNK):  # d Ldot / dq = H qdot at fixed rates
        sl = moving[lo : lo + _HESSIAN_CHUNK]
        Hv[lo : lo + sl.size] = reduced_length_hessian_along(model, q[sl], C, rd[sl])
    inertial = np.flatnonzero(np.any(qd != 0.0, axis=1) | np.any(qdd != 0.0, axis=1))
    Kq = np.empty((inertial.size,) + M.shape[1:])
    Dq = np.empty_like(Kq)
    for lo in range(0, inertial.size, _HESSIAN_CHUNK):  # Coriolis, gyroscopic, inertial
        sl = inertial[lo : lo + _HESSIAN_CHUNK]
        Kq[lo : lo + sl.size], Dq[lo : lo + sl.size] = inertial_derivatives(
            model, q[sl], qd[sl], qdd[sl], C
        )
    loaded = np.flatnonzero(np.any(ext != 0.0, axis=1))
    K_ext = external_stiffness(model, q[loaded], ext[loaded], C) if loaded.size else M[:0]
    parts = _MotionParts(
        C=C, q=q, qd=qd, qdd=qdd, frames=rows, problems=problems, M=M, b=b, moving=moving,
        Hv=Hv, inertial=inertial, Kq=Kq, Dq=Dq, loaded=loaded, K_ext=K_ext,
    )  # fmt: skip
    return parts, a


def _motion_matrices(model, parts: _MotionParts, a, bergmark_q, potential_hessian):
    """``M``, ``D``, ``K`` (k, d, d) of the loop along the motion at activations ``a``
    (k, m) of its frames (module docstring)."""
    muscle = parts.problems.muscle
    force, damping = muscle.force(a), muscle.dforce_dvelocity(a)
    known = None
    if potential_hessian is not None:
        if bergmark_q is None:
            raise InputError("chain_motion_loop: a known potential Hessian needs bergmark_q")
        known = np.asarray(potential_hessian, dtype=float)[parts.frames]
    M, D, K = chain_matrices(
        model,
        parts.q,
        force,
        damping,
        bergmark_q=0.0 if bergmark_q is None else bergmark_q,
        C=parts.C,
        stiffness=known,
        geometry=parts.problems.geometry,
        mass=parts.M,
    )
    b = parts.b
    if bergmark_q is None:  # the Hill model's material stiffness dF/dL
        K += np.einsum("nm,nmd,nme->nde", muscle.dforce_dlength(a), b, b)
    sl = parts.moving
    K[sl] += np.einsum("nm,nmd,nme->nde", damping[sl], b[sl], parts.Hv)
    K[parts.inertial] += parts.Kq
    D[parts.inertial] += parts.Dq
    K[parts.loaded] += parts.K_ext
    return M, D, K


#: Frames per call of :func:`chain_motion_loop` in :func:`open_loop_abscissa` (its
#: (frames, m, d, d) work stays near 100 MB with independent levels).
_ABSCISSA_CHUNK = 100


def open_loop_abscissa(
    model: ChainModel,
    q,
    qd,
    qdd,
    activation,
    *,
    bergmark_q: float | None,
    mode="independent",
    external_moment_S=None,
    potential_hessian=None,
    progress=None,
) -> np.ndarray:
    """The largest real part of the eigenvalues of the chain's frozen-time state matrix
    along a motion, without feedback, at every frame (n,) [1/s].

    ``A0`` of :func:`chain_motion_loop` (every velocity-dependent term; at a frame at rest
    the state matrix of :func:`~spinestab.mechanics.chain_stability.chain_linearization`),
    the paper's criterion (eq. 9: stable when negative) with the activations frozen; the
    arguments as there. ``activation`` may also be a stack (s, n, m) of recruitments of
    the same motion (then the result is (s, n), and ``potential_hessian``, if given,
    (s, n, d, d)): what depends on the motion alone (geometry, mass matrix, the length
    Hessians along the rates, the inertial terms) is computed once for all of them.
    ``progress(done, total)`` is told after each block of frames.
    """
    n = np.shape(q)[0] if np.ndim(q) == 2 else 0
    stack = np.ndim(activation) == 3
    acts = activation if stack else [activation]
    hessians = potential_hessian if stack or potential_hessian is None else [potential_hessian]
    open_loop = chain_reflex_gains(model, gain=0.0)
    out = np.empty((len(acts), n))
    for lo in range(0, n, _ABSCISSA_CHUNK):
        rows = np.arange(lo, min(n, lo + _ABSCISSA_CHUNK))
        for s, act in enumerate(acts):
            if s == 0:
                parts, a = _motion_parts(
                    model, q, qd, qdd, act, bergmark_q, mode, external_moment_S, rows
                )
            else:
                a = _states(q, qd, qdd, act, model.n_muscles)[1][rows]
            owner = "the chain has {} fascicles"
            a = loop_inputs(a, open_loop, DEFAULT_RECTIFICATION, a.shape, owner)[0]
            hessian = None if hessians is None else hessians[s]
            M, D, K = _motion_matrices(model, parts, a, bergmark_q, hessian)
            out[s, rows] = np.linalg.eigvals(chain_state_matrix(M, D, K)).real.max(axis=1)
        if progress is not None:
            progress(int(rows[-1]) + 1, n)
    return out if stack else out[0]


@dataclass(frozen=True)
class ChainLinearResponse:
    """The linearised response of the chain to a pulse along n consecutive frames.

    time : (n,) [s]; dr, drd : (n, d) mode coordinates and rates [rad, rad/s];
    dq, dqd : (n, 15) the level angles' deviations ``C dr`` and their rates.
    """

    time: np.ndarray
    dr: np.ndarray
    drd: np.ndarray
    dq: np.ndarray
    dqd: np.ndarray


def chain_linear_response(
    loop: ChainMotionLoop, perturbation: Perturbation, time, *, gain_scale: float = 1.0
) -> ChainLinearResponse:
    """Integrate the time-varying linearised loop along its frames (module docstring).

    ``loop`` of consecutive frames of a motion sampled at ``time`` (n,) (uniform; the frames'
    own times); ``perturbation`` on the top body as :func:`~spinestab.forward.chain_simulate.
    simulate_chain` applies it; every gain times ``gain_scale``. The state starts at zero.
    """
    if not isinstance(loop, ChainMotionLoop):
        raise InputError(
            f"chain_linear_response: loop must be a ChainMotionLoop, got {type(loop).__name__}"
        )
    if not isinstance(perturbation, Perturbation):
        raise InputError(
            "chain_linear_response: perturbation must be a Perturbation, got "
            f"{type(perturbation).__name__}"
        )
    n, d = loop.n_frames, loop.dimension
    if n < 2 or np.any(np.diff(loop.frames) != 1):
        raise InputError("chain_linear_response: the loop's frames must be consecutive (>= 2)")
    t = np.asarray(time, dtype=float)
    if t.shape != (n,):
        raise InputError(f"chain_linear_response: time must have shape ({n},), got {t.shape}")
    h = float(t[1] - t[0])
    if not (h > 0 and np.allclose(np.diff(t), h, rtol=1e-9, atol=0.0)):
        raise InputError("chain_linear_response: time must increase uniformly")
    g = _check_scalar("gain scale", gain_scale) * loop.gain
    # Per frame: the delayed stretch per unit dr (without g), S (n, m, d); the acceleration
    # per unit delayed stretch, P (n, d, m); the acceleration per unit pulse, U (n, d).
    S = loop.branch_factor[..., None] * loop.gradient
    per_stretch = np.where(loop.branch_factor > 0, loop.weight / loop.branch_factor, 0.0)
    P = -np.linalg.solve(loop.M, np.swapaxes(loop.gradient, 1, 2) * (g * per_stretch)[:, None, :])
    direction = perturbation.direction
    if perturbation.frame == "body":
        moment = np.einsum("nab,b->na", loop.top_rotation, direction)
    else:
        moment = np.broadcast_to(direction, (n, 3))
    U = np.linalg.solve(loop.M, np.einsum("nda,na->nd", loop.moment_map, moment)[..., None])[..., 0]
    pulse = perturbation.magnitude * step_average(
        perturbation.shape, perturbation.onset, perturbation.duration, t[:-1], t[1:]
    )
    # A fascicle without feedback has no delay to honour (as the forward simulation).
    delay = np.where(g == 0.0, np.maximum(loop.delay, h), loop.delay)
    try:
        taps = [delay_taps(delay, h, theta) for theta in (0.0, 0.5, 1.0)]
    except ValueError as exc:
        raise InputError(f"chain_linear_response: {exc}") from None
    m = g.size
    pad = int(np.max(-taps[0].offset)) + 1
    hist = np.zeros((n + pad, m))  # stretch at the step points, zero before the start
    cols = np.arange(m)

    def delayed(k: int, i: int) -> np.ndarray:
        j, w = taps[i].offset + k + pad, taps[i].weight
        return (1.0 - w) * hist[j, cols] + w * hist[np.minimum(j + 1, n + pad - 1), cols]

    A0 = loop.A0
    x = np.zeros((n, 2 * d))

    def rhs(A, Pk, Uk, xs, sig, uk):
        dx = A @ xs
        dx[d:] += Pk @ sig + uk * Uk
        return dx

    for k in range(n - 1):
        hist[k + pad] = S[k] @ x[k, :d]
        A_mid, P_mid, U_mid = (0.5 * (X[k] + X[k + 1]) for X in (A0, P, U))
        xk, uk = x[k], pulse[k]
        k1 = rhs(A0[k], P[k], U[k], xk, delayed(k, 0), uk)
        k2 = rhs(A_mid, P_mid, U_mid, xk + 0.5 * h * k1, delayed(k, 1), uk)
        k3 = rhs(A_mid, P_mid, U_mid, xk + 0.5 * h * k2, delayed(k, 1), uk)
        k4 = rhs(A0[k + 1], P[k + 1], U[k + 1], xk + h * k3, delayed(k, 2), uk)
        x[k + 1] = xk + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    dr, drd = x[:, :d], x[:, d:]
    return ChainLinearResponse(time=t, dr=dr, drd=drd, dq=dr @ loop.C.T, dqd=drd @ loop.C.T)
