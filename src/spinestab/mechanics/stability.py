"""Linearised trunk dynamics about a frame of a motion: stiffness, damping, state matrix.

Paper §II.D (eqs. 4-9), with the corrections of NOTES §0 and §6. The body-frame muscle
moment is ``tau_m(q, W, a) = -B^T (dL/dq)^T F(L(q), Ldot, a)`` with ``Ldot = (dL/dq) B W``.
At each frame (frozen time: the ``W x J W`` and acceleration terms are dropped, as in the
paper) we form

* ``K = -d(tau_m + tau_g)/dq``  stiffness in body-frame moment per radian of q [N·m/rad],
* ``V = -d tau_m / dW = B^T R^T diag(dF/dLdot) R B``  damping [N·m·s/rad],
* ``A = [[0, B], [-J^-1 K, -J^-1 V]]``  state matrix of ``(q - q_e, W)`` (eq. 8).

``K`` is the sum of the gravity term, the material muscle stiffness
``B^T R^T diag(k) R`` (``k = dF/dL`` from the muscle curves, or Bergmark's ``q F / L``), and
two terms the printed eq. 5 leaves out, each behind a switch:

* the geometric term: ``B^T sum_i F_i d2L_i/dq2`` plus the change of ``B^T`` with posture,
  ``(B^T dE_j^T tau_m)`` for column j (not zero in the sagittal plane: dE/dq1 and dE/dq2
  do not vanish at q1 = q2 = 0); with it off, gravity also loses its frame-rotation term;
* the velocity term: ``B^T R^T diag(dF/dLdot) dLdot/dq`` (the muscle damping times the change
  of lengthening rate with posture at fixed W; zero at rest).

The energy (Bergmark 1989; Cholewicki & McGill 1996) criterion uses the q-form. With
``dq/dt = B W`` the linear system is ``M q'' + V' q' + K' q = 0`` with ``M = E^T J E``,
``V' = R^T diag(dF/dLdot) R`` and ``K' = E^T K``; A is similar to the q-form state matrix,
so both have the same eigenvalues. The energy stiffness H (:func:`energy_terms`) is the
Hessian of the muscle and gravity potential, ``H = E^T K - [dE_j^T tau]_j`` without the
velocity term, exactly symmetric. By the Kelvin-Tait-Chetaev theorem, if ``K' = H`` and
``V'`` is positive definite, ``max Re eig(A) < 0`` iff ``H > 0``. ``K' = H`` needs the
frame-rotation term of the net moment ``tau`` to vanish -- it does not along a moving
trunk: with the geometric term on, ``E^T K - H`` equals the net (inertial) moment placed
in the lateral-axial coupling, even in the sagittal task, because dE/dq is not zero at
q1 = q2 = 0 -- and no velocity term. Without the geometric term (the printed eq. 5, where
gravity is also taken through its potential Hessian) ``K' = H`` always.
:func:`criteria_coincide` reports it per frame.

The linearisation is frozen-time: besides ``W x J W`` and the acceleration, it drops the
kinematic term ``d(B(q) W)/dq`` and the gyroscopic linearisation, both of the order of
the angular velocity (up to ~2 1/s on the paper's task), while keeping the velocity
stiffness term. Frozen-time eigenvalues of a time-varying linearisation along a
non-equilibrium trajectory do not by themselves guarantee stability; they are the paper's
measure, reproduced.

Every per-muscle term is linear in the activations at fixed lengths and velocities, so
:func:`affine_terms` returns ``K(a) = K0 + sum_i a_i K_i`` and ``V(a) = sum_i a_i V_i``;
the stability-constrained optimisation uses these.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import numpy as np

from spinestab.conventions import GRAVITY, GRAVITY_DIRECTION_S
from spinestab.mechanics import dynamics, kinematics
from spinestab.mechanics.loads import load_stiffness, posture_moment
from spinestab.mechanics.model import Model
from spinestab.mechanics.problem import (
    MotionFrames,
    frames_slice,
    with_force_derivatives,
    with_second_derivatives,
)


@dataclass(frozen=True)
class StiffnessModel:
    """How muscle stiffness is computed.

    Attributes
    ----------
    kind : ``"curve"`` (dF/dL from the muscle's force-length curves) or ``"bergmark"``
        (k = q F / L, Bergmark 1989, Acta Orthop Scand Suppl 230:1-54).
    q : dimensionless Bergmark coefficient (used when kind is "bergmark"; the paper's
        study uses 2-10, the literature 0.2-40, mean 10).
    geometric : include the geometric term (F d2L/dq2 and the posture dependence of B).
    velocity : include the velocity term (dF/dLdot times dLdot/dq at fixed W).
    """

    kind: str = "curve"
    q: float = 10.0
    geometric: bool = True
    velocity: bool = True

    def __post_init__(self):
        if self.kind not in ("curve", "bergmark"):
            raise ValueError(f"stiffness kind must be 'curve' or 'bergmark', got {self.kind!r}")
        if self.kind == "bergmark" and not (np.isfinite(self.q) and self.q > 0):
            raise ValueError(f"Bergmark q must be > 0, got {self.q!r}")

    @classmethod
    def paper(cls, kind: str = "curve", q: float = 10.0) -> StiffnessModel:
        """The printed eq. 5: material stiffness and gravity only."""
        return cls(kind=kind, q=q, geometric=False, velocity=False)


@dataclass(frozen=True)
class OuterTerms:
    """Per-muscle matrices ``c_i u_i v_i^T`` (n, m, 3, 3) kept as their factors.

    coefficient : (n, m); left, right : (n, m, 3). The stiffness and damping of the paper's
    eq. 5 are of this form (``k_i B^T r_i r_i^T``, ``c_i B^T r_i r_i^T B``): combining them
    with the activations needs the factors only, and the dense (n, m, 3, 3) stack, 3.5 KB per
    frame and muscle set, is built for the callers that ask for it.
    """

    coefficient: np.ndarray
    left: np.ndarray
    right: np.ndarray

    def dense(self) -> np.ndarray:
        return self.coefficient[..., None, None] * (
            self.left[..., :, None] * self.right[..., None, :]
        )

    def combine(self, activation) -> np.ndarray:
        """``sum_i a_i c_i u_i v_i^T`` per frame, (n, 3, 3)."""
        w = np.asarray(activation) * self.coefficient
        # (n, 3, m) @ (n, m, 3): one small matrix product per frame.
        return np.matmul(np.swapaxes(w[..., None] * self.left, -1, -2), self.right)


def _dense(x: np.ndarray | OuterTerms) -> np.ndarray:
    return x.dense() if isinstance(x, OuterTerms) else x


def _combine(x: np.ndarray | OuterTerms, activation) -> np.ndarray:
    if isinstance(x, OuterTerms):
        return x.combine(activation)
    return np.einsum("nm,nmab->nab", activation, x)


@dataclass(frozen=True)
class AffineTerms:
    """``K(a) = K0 + sum_i a_i K[:, i]``, ``V(a) = sum_i a_i V[:, i]`` per frame.

    K0 : (n, 3, 3); K : (n, m, 3, 3) [N·m/rad]; V : (n, m, 3, 3) [N·m·s/rad]; body-frame
    moment rows, q columns. E : (n, 3, 3), B : (n, 3, 3) the velocity maps. The per-muscle
    terms are given dense or as :class:`OuterTerms` (``per_muscle_K``, ``per_muscle_V``);
    ``K`` and ``V`` are the dense stacks, built on first use.
    """

    K0: np.ndarray
    per_muscle_K: np.ndarray | OuterTerms = field(repr=False)
    per_muscle_V: np.ndarray | OuterTerms = field(repr=False)
    E: np.ndarray
    B: np.ndarray
    #: The q-form when :func:`affine_terms` could build it more cheaply than :meth:`q_form`.
    known_q_form: AffineTerms | None = field(default=None, repr=False, compare=False)

    @functools.cached_property
    def K(self) -> np.ndarray:
        return _dense(self.per_muscle_K)

    @functools.cached_property
    def V(self) -> np.ndarray:
        return _dense(self.per_muscle_V)

    def stiffness(self, activation) -> np.ndarray:
        return self.K0 + _combine(self.per_muscle_K, activation)

    def damping(self, activation) -> np.ndarray:
        return _combine(self.per_muscle_V, activation)

    def q_form(self) -> AffineTerms:
        """The same terms premultiplied by ``E^T`` (K') and congruent for V (V' = E^T V E)."""
        if self.known_q_form is not None:
            return self.known_q_form
        Et = np.swapaxes(self.E, 1, 2)
        return AffineTerms(
            K0=Et @ self.K0,
            per_muscle_K=Et[:, None] @ self.K,
            per_muscle_V=Et[:, None] @ self.V @ self.E[:, None],
            E=self.E,
            B=self.B,
        )


def gravity_stiffness(model: Model, q) -> np.ndarray:
    """``-d tau_g / dq`` (n, 3, 3); at upright ``-m g d`` for flexion and lateral bending."""
    _, dR, _ = kinematics.rotation_derivatives(q)
    g = GRAVITY * GRAVITY_DIRECTION_S
    dg_T = np.einsum("njba,b->nja", dR, g)  # dR_j^T g_S
    return -model.body.mass * np.swapaxes(np.cross(model.body.com_T, dg_T), 1, 2)


def gravity_potential_hessian(model: Model, q) -> np.ndarray:
    """Hessian of the gravitational potential ``U = -m g_S . (R_ST c)`` in q, (n, 3, 3).

    Symmetric; equals ``E^T (-d tau_g/dq) - [dE_j^T tau_g]_j`` (the frame-rotation term
    removed). At upright ``-m g d`` for flexion and lateral bending.
    """
    g = GRAVITY * GRAVITY_DIRECTION_S
    return -model.body.mass * kinematics.rotation_hessian_form(q, g, model.body.com_T)


def affine_terms(model: Model, frames: MotionFrames, stiffness: StiffnessModel) -> AffineTerms:
    """Per-frame affine decomposition of K and V in the activations."""
    if stiffness.geometric or stiffness.velocity:
        frames = with_second_derivatives(model, frames)
    else:
        frames = with_force_derivatives(model, frames)
    geom, ms = frames.geometry, frames.muscle
    q, qd = frames.motion.q, frames.motion.qd
    hessian = geom.hessian
    E = kinematics.angular_velocity_map(q)
    B = np.linalg.inv(E)
    Bt = np.swapaxes(B, 1, 2)
    R = geom.moment_arm  # (n, m, 3)
    BtR = np.matmul(R, B)  # rows B^T R_i
    u, p = ms.active_per_activation, ms.passive
    assert ms.dactive_dlength is not None and ms.dpassive_dlength is not None
    assert ms.dactive_dvelocity is not None  # with_force_derivatives above
    if stiffness.kind == "curve":
        ku, kp = ms.dactive_dlength, ms.dpassive_dlength
    else:
        ku, kp = stiffness.q * u / geom.length, stiffness.q * p / geom.length
    cu = ms.dactive_dvelocity
    # Dense on first use only: the paper's terms combine from their factors.
    K_unit: np.ndarray | OuterTerms = OuterTerms(ku, BtR, R)
    # Without the geometric term every posture dependence of the lines of action and of the
    # frame is dropped, for gravity too (B^T times its potential Hessian), so that the
    # q-form stiffness is symmetric as in the printed eq. 5; with it, gravity is exact.
    K_g = (
        gravity_stiffness(model, q)
        if stiffness.geometric
        else Bt @ gravity_potential_hessian(model, q)
    )
    if frames.loads is not None:
        # Loads outside the body (mechanics.loads): the same choice as for gravity.
        K_g = K_g + load_stiffness(frames.loads, q, geometric=stiffness.geometric)
    K0 = K_g + OuterTerms(kp, BtR, R).combine(1.0)
    if stiffness.geometric:
        G = BtR[..., :, None] * R[..., None, :]  # B^T R_i R_i^T, as an outer product
        dE = kinematics.angular_velocity_map_derivatives(q)  # (n, j, 3, 3)
        # Column j of the B-derivative term per unit tension: -B^T dE_j^T B^T R_i.
        dB_term = -np.einsum("nab,njcb,nmc->nmaj", Bt, dE, BtR)
        assert hessian is not None
        P = Bt[:, None] @ hessian + dB_term
        K_unit = ku[..., None, None] * G + u[..., None, None] * P
        K0 = K0 + np.einsum("nm,nmab->nab", p, P)
    if stiffness.velocity:
        dE = kinematics.angular_velocity_map_derivatives(q)
        Bdq = np.einsum("nab,njbc,nc->nja", B, dE, qd)  # B dE_j qdot, (n, j, 3)
        assert hessian is not None
        dLdot = np.einsum("nmjk,nk->nmj", hessian, qd) - np.einsum("nmk,njk->nmj", R, Bdq)
        C = np.einsum("nab,nmb,nmj->nmaj", Bt, R, dLdot)
        K_unit = _dense(K_unit) + cu[..., None, None] * C
    V_unit = OuterTerms(cu, BtR, BtR)  # G B
    known = None
    if not (stiffness.geometric or stiffness.velocity):
        # E^T B^T = I: the q-forms of k B^T R R^T and c B^T R R^T B are k R R^T and c R R^T,
        # outer products instead of stacked 3x3 products (equal to rounding).
        known = AffineTerms(
            K0=np.swapaxes(E, 1, 2) @ K0,
            per_muscle_K=OuterTerms(ku, R, R),
            per_muscle_V=OuterTerms(cu, R, R),
            E=E,
            B=B,
        )
    return AffineTerms(
        K0=K0, per_muscle_K=K_unit, per_muscle_V=V_unit, E=E, B=B, known_q_form=known
    )


@dataclass(frozen=True)
class EnergyTerms:
    """``H(a) = H0 + sum_i a_i H[:, i]``: the stiffness of the energy criterion, (n, 3, 3).

    ``H = -d(E^T (tau_m + tau_g))/dq`` without the velocity term: the Hessian of the muscle
    and gravity potential in q (Bergmark 1989; Cholewicki & McGill 1996), exactly symmetric.
    It equals ``E^T K - [dE_j^T tau]_j``: the q-form stiffness minus the frame-rotation term
    of the net moment tau, which the state matrix A carries and the energy does not. Without
    the geometric term there is no frame-rotation term and ``H = E^T K``.
    """

    H0: np.ndarray
    H: np.ndarray

    def matrix(self, activation) -> np.ndarray:
        Hm = self.H0 + np.einsum("nm,nmab->nab", activation, self.H)
        return 0.5 * (Hm + np.swapaxes(Hm, 1, 2))


def energy_terms(
    model: Model,
    frames: MotionFrames,
    stiffness: StiffnessModel,
    *,
    q_terms: AffineTerms | None = None,
) -> EnergyTerms:
    """Affine decomposition of the energy-criterion stiffness (see :class:`EnergyTerms`).

    ``q_terms`` may pass the q-form (:meth:`AffineTerms.q_form`) of
    ``affine_terms(model, frames, stiffness)`` when ``stiffness.velocity`` is off, so that a
    caller who needs both computes the per-muscle terms once.
    """
    from dataclasses import replace

    if q_terms is not None and stiffness.velocity:
        raise ValueError("q_terms must come from a stiffness model without the velocity term")
    t = (
        affine_terms(model, frames, replace(stiffness, velocity=False)).q_form()
        if q_terms is None
        else q_terms
    )
    if not stiffness.geometric:
        return EnergyTerms(H0=t.K0, H=t.K)
    dE = kinematics.angular_velocity_map_derivatives(frames.motion.q)  # (n, j, 3, 3)
    r = frames.moment_arm_T  # (n, m, 3)
    tau0 = np.einsum("nm,nmk->nk", frames.muscle.passive, r) + dynamics.gravity_moment(
        model.body, frames.motion.q, gravity_T=frames.body_motion.gravity_T
    )
    if frames.loads is not None:  # the posture-dependent load moments, like gravity's
        tau0 = tau0 + posture_moment(frames.loads, frames.motion.q)
    C0 = np.einsum("njba,nb->naj", dE, tau0)
    C = np.einsum("njba,nmb->nmaj", dE, frames.muscle.active_per_activation[..., None] * r)
    return EnergyTerms(H0=t.K0 - C0, H=t.K - C)


@dataclass(frozen=True)
class Linearization:
    """Linearised system at each frame.

    K, V : (n, 3, 3) body-frame stiffness and damping; A : (n, 6, 6) state matrix;
    eigenvalues : (n, 6) complex, sorted by decreasing real part; max_real : (n,) [1/s];
    K_energy : (n, 3, 3) energy-criterion stiffness H (:class:`EnergyTerms`) [N·m/rad];
    energy_min_eigenvalue : (n,) [N·m/rad]; energy_determinant : (n,) [(N·m/rad)^3];
    damping_min_eigenvalue : (n,) of V' [N·m·s/rad].
    """

    K: np.ndarray
    V: np.ndarray
    A: np.ndarray
    eigenvalues: np.ndarray
    max_real: np.ndarray
    K_energy: np.ndarray
    energy_min_eigenvalue: np.ndarray
    energy_determinant: np.ndarray
    damping_min_eigenvalue: np.ndarray

    @functools.cached_property
    def eigenvectors(self) -> np.ndarray:
        """(n, 6, 6) complex: column k of frame i is the mode of ``eigenvalues[i, k]``.

        Computed on first use (the eigenvalues alone cost about 60 % of eigenvalues and
        vectors), matched to ``eigenvalues`` by nearest eigenvalue so that the order agrees.
        """
        w, vec = np.linalg.eig(self.A)
        match = np.argmin(np.abs(self.eigenvalues[:, :, None] - w[:, None, :]), axis=2)
        return np.take_along_axis(vec, match[:, None, :], axis=2)


#: Frames linearised at once by :func:`linearize` (memory: about 20 KB per frame each).
FRAMES_PER_CHUNK = 1000


def state_matrix(K, V, B, inertia) -> np.ndarray:
    """``A = [[0, B], [-J^-1 K, -J^-1 V]]`` per frame, shape (n, 6, 6)."""
    n = K.shape[0]
    Jinv = np.linalg.inv(inertia)
    A = np.zeros((n, 6, 6))
    A[:, :3, 3:] = B
    A[:, 3:, :3] = -Jinv @ K
    A[:, 3:, 3:] = -Jinv @ V
    return A


def linearize(
    model: Model,
    frames: MotionFrames,
    activation,
    *,
    stiffness: StiffnessModel = StiffnessModel(),
    terms: AffineTerms | None = None,
    energy: EnergyTerms | None = None,
    known: tuple[Linearization, np.ndarray] | None = None,
) -> Linearization:
    """Stiffness, damping, state matrix and stability measures at every frame.

    ``activation`` (n, m) is the muscle activation at each frame [-]. ``terms`` and
    ``energy`` may be passed to reuse :func:`affine_terms` / :func:`energy_terms`; without
    them a long motion is linearised in chunks of :data:`FRAMES_PER_CHUNK` frames, so that
    the per-muscle terms ((n, m, 3, 3) arrays) never exist for all frames at once.

    ``known = (lin, activation_known)``: a linearisation of the same frames with the same
    ``terms`` and ``energy`` at ``activation_known`` (n, m); frames whose activations equal
    it exactly take its eigenvalues instead of solving again (the eigenvalue solves are
    per matrix, so the result is the same to the bit); where every frame's activations equal
    it, ``lin`` itself is returned.
    """
    n = frames.motion.n_frames
    if known is not None and (terms is None or energy is None):
        raise ValueError("known needs the terms and energy its linearisation was made with")
    if terms is None and energy is None and n > FRAMES_PER_CHUNK:
        a = np.broadcast_to(np.asarray(activation, dtype=float), (n, model.n_muscles))
        parts = [
            linearize(
                model,
                frames_slice(frames, s, min(n, s + FRAMES_PER_CHUNK)),
                a[s : s + FRAMES_PER_CHUNK],
                stiffness=stiffness,
            )
            for s in range(0, n, FRAMES_PER_CHUNK)
        ]
        return Linearization(
            *(
                np.concatenate([getattr(p, f.name) for p in parts])
                for f in dataclasses.fields(Linearization)
            )
        )
    terms = affine_terms(model, frames, stiffness) if terms is None else terms
    energy = energy_terms(model, frames, stiffness) if energy is None else energy
    a = np.asarray(activation, dtype=float)
    if known is not None:
        ref, a_ref = known
        new = np.flatnonzero(np.any(np.broadcast_to(a, (n, model.n_muscles)) != a_ref, axis=1))
        if new.size == 0:  # the same activations, terms and energy: the same linearisation
            return ref
    K, V = terms.stiffness(a), terms.damping(a)
    A = state_matrix(K, V, terms.B, model.body.inertia_T)
    Et = np.swapaxes(terms.E, 1, 2)
    Ks = energy.matrix(a)
    Vq = Et @ V @ terms.E
    Vs = 0.5 * (Vq + np.swapaxes(Vq, 1, 2))
    if known is None:
        w, ev, evd = _spectra(A, Ks, Vs)
        ev_min, det = ev[:, 0], np.prod(ev, axis=1)
    else:
        w, ev_min = ref.eigenvalues.copy(), ref.energy_min_eigenvalue.copy()
        det, evd = ref.energy_determinant.copy(), ref.damping_min_eigenvalue.copy()
        w[new], ev, evd[new] = _spectra(A[new], Ks[new], Vs[new])
        ev_min[new], det[new] = ev[:, 0], np.prod(ev, axis=1)
    return Linearization(
        K=K,
        V=V,
        A=A,
        eigenvalues=w,
        max_real=w[:, 0].real,
        K_energy=Ks,
        energy_min_eigenvalue=ev_min,
        energy_determinant=det,
        damping_min_eigenvalue=evd,
    )


def _spectra(A, Ks, Vs):
    """Eigenvalues of the state matrices by decreasing real part (n, 6), of the energy
    stiffnesses (n, 3, ascending) and the smallest of the damping matrices (n,)."""
    w = np.linalg.eigvals(A)
    w = np.take_along_axis(w, np.argsort(-w.real, axis=1), axis=1)
    return w, np.linalg.eigvalsh(Ks), np.linalg.eigvalsh(Vs)[:, 0]


def criteria_coincide(
    lin: Linearization, *, sym_tol: float = 1e-9, damping_tol: float = 0.0
) -> np.ndarray:
    """Frames where Kelvin-Tait-Chetaev makes the two criteria equivalent.

    ``max Re eig(A) < 0  <=>  H > 0`` holds where the q-form stiffness ``E^T K`` of the
    state matrix equals the symmetric energy stiffness H (relative difference below
    ``sym_tol``: no net-moment frame-rotation term and no velocity term) and the damping
    ``V'`` is positive definite (smallest eigenvalue above ``damping_tol``).
    """
    E = np.linalg.inv(_b_from_a(lin.A))
    Kq = np.swapaxes(E, 1, 2) @ lin.K
    diff = np.linalg.norm(Kq - lin.K_energy, axis=(1, 2))
    scale = np.maximum(np.linalg.norm(Kq, axis=(1, 2)), 1e-300)
    return (diff / scale <= sym_tol) & (lin.damping_min_eigenvalue > damping_tol)


def _b_from_a(A: np.ndarray) -> np.ndarray:
    return A[:, :3, 3:]


def state_matrix_terms(terms: AffineTerms, inertia) -> tuple[np.ndarray, np.ndarray]:
    """Affine decomposition ``A(a) = M0 + sum_i a_i M[:, i]`` of the state matrix (eq. 8).

    Returns M0 (n, 6, 6) and M (n, m, 6, 6), from the body-frame ``terms`` (not the q-form).
    """
    Jinv = np.linalg.inv(inertia)
    n, m = terms.K.shape[:2]
    M0 = state_matrix(terms.K0, np.zeros_like(terms.K0), terms.B, inertia)
    M = np.zeros((n, m, 6, 6))
    M[:, :, 3:, :3] = -Jinv @ terms.K
    M[:, :, 3:, 3:] = -Jinv @ terms.V
    return M0, M


def linearize_posture(
    model: Model, q, activation, *, qd=None, stiffness: StiffnessModel = StiffnessModel()
) -> Linearization:
    """Linearise at given postures and activations (no motion needed).

    Parameters
    ----------
    q : (n, 3) or (3,)  postures [rad]; qd : same shape, angle rates [rad/s] (default rest).
    activation : (n, m) or (m,)  muscle activations [-].
    """
    from spinestab.mechanics.motion import Motion
    from spinestab.mechanics.problem import evaluate_motion

    q = np.atleast_2d(np.asarray(q, dtype=float))
    n = q.shape[0]
    qd = np.zeros_like(q) if qd is None else np.broadcast_to(np.asarray(qd, dtype=float), q.shape)
    a = np.broadcast_to(np.asarray(activation, dtype=float), (n, model.n_muscles))
    frames = evaluate_motion(
        model, Motion(time=np.arange(n, dtype=float), q=q, qd=qd, qdd=np.zeros_like(q))
    )
    return linearize(model, frames, a, stiffness=stiffness)
