"""External loads on the trunk: masses held in the hands and forces at points.

Three kinds, all in SI, all immutable:

* :class:`HeldMass` in the **trunk** frame: a point mass fixed in T (carried rigidly with
  the trunk). It is exactly a change of the rigid body -- mass ``m_b + m``, centre of mass
  ``(m_b c + m p) / (m_b + m)``, inertia about L5-S1 ``J + m (|p|^2 I - p p^T)`` -- so
  :func:`loaded_body` merges it and the inverse and forward dynamics, the gravity stiffness
  and the joint reaction all follow from the body without further terms.
* :class:`HeldMass` in the **ground** frame: the load stays at a point fixed in S (the arms
  hold it still in space). It does not accelerate, so only its weight ``m g`` reaches the
  trunk, with the constant moment ``M_S = p_S x m g_S`` about L5-S1: in T it is
  ``tau = R^T M_S`` and depends on the posture through R only.
* :class:`PointForce`: a force at a point ``p`` fixed in T, with components constant in T
  (``frame = "trunk"``, a follower load: constant moment ``p x F_T``, no stiffness) or in S
  (``frame = "ground"``: ``tau = p x R^T F_S``), constant or sampled in time.

Stiffness (``K = -d tau / dq``, body-frame rows, q columns, as in
:mod:`spinestab.mechanics.stability`):

* a force of fixed ground direction at a trunk point has the potential
  ``U = -F_S . (R p) = -tr(R P)`` with ``P = p F_S^T``, the same form as gravity
  (``m c`` and ``g`` replaced by ``p`` and ``F_S``). Exactly,
  ``dtau_a/dq_j = eps_abc (dR_j)_dc P_bd``; its potential Hessian is
  ``d2U/dq_k dq_j = -(d2R_kj)_ab P_ba``; the stability analysis uses either, as it does for
  gravity (:func:`load_stiffness`).
* a ground-fixed mass: ``dtau/dq_j = dR_j^T M_S``. A constant spatial moment on a body
  rotating in 3-D has no potential, so this term is used as it is, with or without the
  geometric term.

Every derivative is checked against central finite differences in ``tests/test_loads.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spinestab.conventions import GRAVITY, GRAVITY_DIRECTION_S
from spinestab.errors import InputError
from spinestab.mechanics import kinematics
from spinestab.mechanics.model import Model, TrunkBody

#: Frames a load's position or force components may be given in.
LOAD_FRAMES = ("trunk", "ground")

_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0


def _vec(x, name: str) -> np.ndarray:
    v = np.array(x, dtype=float, copy=True)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    v.setflags(write=False)
    return v


def _frame(frame: str) -> str:
    if frame not in LOAD_FRAMES:
        raise ValueError(f"frame must be one of {LOAD_FRAMES}, got {frame!r}")
    return frame


@dataclass(frozen=True)
class HeldMass:
    """A point mass held in the hands.

    Attributes
    ----------
    mass : [kg], > 0.
    position : (3,) [m] in T (``frame = "trunk"``) or in S (``frame = "ground"``), from L5-S1.
    frame : ``"trunk"`` (carried with the trunk) or ``"ground"`` (fixed in space).
    name : label for reports.
    """

    mass: float
    position: np.ndarray
    frame: str = "trunk"
    name: str = "mass"

    def __post_init__(self):
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise ValueError(f"load {self.name!r}: mass must be > 0 kg, got {self.mass!r}")
        object.__setattr__(self, "mass", float(self.mass))
        object.__setattr__(self, "position", _vec(self.position, f"load {self.name!r} position"))
        object.__setattr__(self, "frame", _frame(self.frame))


@dataclass(frozen=True)
class PointForce:
    """A force applied at a point fixed on the trunk.

    Attributes
    ----------
    point_T : (3,) application point in T, from L5-S1. [m]
    force : (3,) constant force, or (k, 3) samples at ``time`` [N]; components in T
        (``frame = "trunk"``) or in S (``frame = "ground"``).
    time : (k,) strictly increasing sample times [s], or None for a constant force.
        Between samples the force is linearly interpolated; it is not defined outside them.
    frame : frame of the force components.
    name : label for reports.
    """

    point_T: np.ndarray
    force: np.ndarray
    time: np.ndarray | None = None
    frame: str = "ground"
    name: str = "force"

    def __post_init__(self):
        object.__setattr__(self, "point_T", _vec(self.point_T, f"load {self.name!r} point"))
        object.__setattr__(self, "frame", _frame(self.frame))
        f = np.array(self.force, dtype=float, copy=True)
        if self.time is None:
            f = _vec(f, f"load {self.name!r} force")
        else:
            t = np.array(self.time, dtype=float, copy=True)
            if t.ndim != 1 or t.size < 2 or f.shape != (t.size, 3):
                raise ValueError(
                    f"load {self.name!r}: a force profile needs >= 2 times and one (3,) force "
                    f"per time, got times {t.shape} and forces {f.shape}"
                )
            if not (np.all(np.isfinite(t)) and np.all(np.isfinite(f))):
                raise ValueError(f"load {self.name!r}: force profile must be finite")
            if np.any(np.diff(t) <= 0):
                k = int(np.flatnonzero(np.diff(t) <= 0)[0])
                raise ValueError(
                    f"load {self.name!r}: profile times must increase strictly; sample {k + 1} "
                    f"(t = {t[k + 1]!r} s) follows t = {t[k]!r} s"
                )
            t.setflags(write=False)
            object.__setattr__(self, "time", t)
        f.setflags(write=False)
        object.__setattr__(self, "force", f)

    def at(self, time) -> np.ndarray:
        """Force at ``time`` (n,), shape (n, 3). [N] ValueError outside the profile."""
        time = np.atleast_1d(np.asarray(time, dtype=float))
        if self.time is None:
            return np.broadcast_to(self.force, (time.size, 3)).copy()
        lo, hi = float(self.time[0]), float(self.time[-1])
        tol = 1e-9 * max(1.0, abs(hi - lo))
        if time.min() < lo - tol or time.max() > hi + tol:
            raise ValueError(
                f"load {self.name!r}: the force profile covers [{lo:g}, {hi:g}] s, the motion "
                f"[{time.min():g}, {time.max():g}] s"
            )
        return np.stack([np.interp(time, self.time, self.force[:, k]) for k in range(3)], 1)


@dataclass(frozen=True)
class Loads:
    """Every external load of a run.

    Attributes
    ----------
    masses, forces : the held masses and point forces.
    moment_T : (3,) constant moment in T (the scenario's ``[external]``). [N·m]
    """

    masses: tuple[HeldMass, ...] = ()
    forces: tuple[PointForce, ...] = ()
    moment_T: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        object.__setattr__(self, "masses", tuple(self.masses))
        object.__setattr__(self, "forces", tuple(self.forces))
        object.__setattr__(self, "moment_T", _vec(self.moment_T, "external moment"))

    @property
    def trunk_masses(self) -> tuple[HeldMass, ...]:
        return tuple(m for m in self.masses if m.frame == "trunk")

    @property
    def ground_masses(self) -> tuple[HeldMass, ...]:
        return tuple(m for m in self.masses if m.frame == "ground")


def held_record(loads: Loads | None) -> tuple:
    """The trunk-frame held masses of ``loads`` as :attr:`TrunkBody.held` records them."""
    if loads is None:
        return ()
    return tuple((m.mass, tuple(map(float, m.position)), m.name) for m in loads.trunk_masses)


def loaded_body(body: TrunkBody, loads: Loads) -> TrunkBody:
    """The trunk with its trunk-frame held masses merged into one rigid body.

    A body that holds these masses already (``body.held``: a loaded model passed again with
    its loads) is returned as it is; one that holds other masses is refused, since merging
    would count them twice.
    """
    record = held_record(loads)
    if body.held:
        if body.held == record:
            return body
        raise InputError(
            f"the model's body already holds the masses {_names(body.held)}; the loads hold "
            f"{_names(record)}: pass the model without held masses and all the loads"
        )
    m, mc = body.mass, body.mass * np.asarray(body.com_T)
    J = np.array(body.inertia_T, dtype=float)
    for lm in loads.trunk_masses:
        p = lm.position
        m += lm.mass
        mc = mc + lm.mass * p
        J = J + lm.mass * (p @ p * np.eye(3) - np.outer(p, p))
    return TrunkBody(mass=m, com_T=mc / m, inertia_T=J, held=record)


def _names(record: tuple) -> str:
    return ", ".join(f"{name!r} ({mass:g} kg)" for mass, _, name in record) or "none"


def loaded_model(model: Model, loads: Loads | None) -> Model:
    """``model`` with the trunk-frame held masses of ``loads`` in its body (a new Model);
    ``model`` itself when it holds them already (:func:`loaded_body`)."""
    if loads is None or not loads.trunk_masses:
        return model
    body = loaded_body(model.body, loads)
    return model if body is model.body else model.replace(body=body)


def check_loaded(model: Model, loads: Loads | None, where: str) -> None:
    """Raise :class:`InputError` unless ``model``'s body holds exactly the trunk-frame held
    masses of ``loads`` (the inverse dynamics takes them from the body, not from the
    loads: a model without them would leave them out)."""
    record = held_record(loads)
    if record and model.body.held != record:
        raise InputError(
            f"{where}: the loads hold the trunk-frame masses {_names(record)}, the model's "
            f"body holds {_names(model.body.held)}; pass loaded_model(model, loads) "
            "(static_optimization does this itself)"
        )


@dataclass(frozen=True)
class LoadFrames:
    """The loads that are not part of the body, frame by frame (n frames).

    Attributes
    ----------
    moment_T : (n, 3) their moment about L5-S1, T components, including the constant
        moment ``Loads.moment_T``. [N·m]
    force_T : (n, 3) their net force on the trunk, T components (the weight of the
        ground-fixed masses and the point forces). [N]
    lever : (n, 3, 3) ``P = sum_i p_i F_S,i^T`` of the ground-direction point forces
        (their moment is ``eps_abc (P R)_bc``). [N m]
    ground_moment_S : (n, 3) ``sum p_S x m g_S`` of the ground-fixed masses. [N·m]
    ground_force_S : (n, 3) the part of the force fixed in S (ground-direction forces and
        the weights of ground-fixed masses), S components. [N]
    trunk_force_T : (n, 3) the part fixed in T (follower forces), T components. [N]
    """

    moment_T: np.ndarray
    force_T: np.ndarray
    lever: np.ndarray
    ground_moment_S: np.ndarray
    ground_force_S: np.ndarray
    trunk_force_T: np.ndarray

    def force_at(self, q) -> np.ndarray:
        """The loads' net force on the trunk at postures ``q`` (n, 3), T components. [N]"""
        return np.einsum("nba,nb->na", kinematics.rotation(q), self.ground_force_S) + (
            self.trunk_force_T
        )


def evaluate_loads(loads: Loads, q, time) -> LoadFrames:
    """:class:`LoadFrames` at postures ``q`` (n, 3) and times ``time`` (n,).

    Trunk-frame masses are not included (they belong to the body, :func:`loaded_body`).
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    n = q.shape[0]
    R = kinematics.rotation(q)
    g_S = GRAVITY * GRAVITY_DIRECTION_S
    moment_T = np.broadcast_to(loads.moment_T, (n, 3)).copy()
    force_T = np.zeros((n, 3))
    lever = np.zeros((n, 3, 3))
    M_S = np.zeros(3)
    F_S_mass = np.zeros(3)
    for lm in loads.ground_masses:
        M_S = M_S + np.cross(lm.position, lm.mass * g_S)
        F_S_mass = F_S_mass + lm.mass * g_S
    ground_moment_S = np.broadcast_to(M_S, (n, 3)).copy()
    ground_force_S = np.broadcast_to(F_S_mass, (n, 3)).copy()
    trunk_force_T = np.zeros((n, 3))
    moment_T += np.einsum("nba,b->na", R, M_S)
    force_T += np.einsum("nba,b->na", R, F_S_mass)
    for pf in loads.forces:
        F = pf.at(time)
        F_T = F if pf.frame == "trunk" else np.einsum("nba,nb->na", R, F)
        moment_T += np.cross(pf.point_T, F_T)
        force_T += F_T
        if pf.frame == "ground":
            lever += pf.point_T[None, :, None] * F[:, None, :]
            ground_force_S += F
        else:
            trunk_force_T += F
    return LoadFrames(
        moment_T=moment_T,
        force_T=force_T,
        lever=lever,
        ground_moment_S=ground_moment_S,
        ground_force_S=ground_force_S,
        trunk_force_T=trunk_force_T,
    )


def posture_moment(frames: LoadFrames, q) -> np.ndarray:
    """The posture-dependent part of the load moment at postures ``q`` with the loads of
    ``frames`` held fixed: ``eps_abc (P R)_bc + R^T M_S``, (n, 3). [N·m]"""
    R = kinematics.rotation(q)
    return np.einsum("abc,nbd,ndc->na", _EPS, frames.lever, R) + np.einsum(
        "nba,nb->na", R, frames.ground_moment_S
    )


def load_stiffness(frames: LoadFrames, q, *, geometric: bool = True) -> np.ndarray:
    """``K`` of the loads, (n, 3, 3) [N·m/rad]: ``-d tau/dq``, body-frame rows.

    With ``geometric`` the exact derivative; without it the ground-direction forces enter
    through their potential Hessian mapped by ``B^T`` (the choice the stability analysis
    makes for gravity) and the ground-fixed masses through their exact derivative (they
    have no potential).
    """
    _, dR, _ = kinematics.rotation_derivatives(q)
    K_mass = -np.einsum("njba,nb->naj", dR, frames.ground_moment_S)
    if geometric:
        K_force = -np.einsum("abc,njdc,nbd->naj", _EPS, dR, frames.lever)
    else:
        B = np.linalg.inv(kinematics.angular_velocity_map(q))
        K_force = np.swapaxes(B, 1, 2) @ load_potential_hessian(frames, q)
    return K_mass + K_force


def load_potential_hessian(frames: LoadFrames, q) -> np.ndarray:
    """Hessian in q of ``U = -tr(R P)``, the potential of the ground-direction point forces
    (n, 3, 3), symmetric. [N·m/rad]"""
    _, _, d2R = kinematics.rotation_derivatives(q)
    return -np.einsum("nkjab,nba->nkj", d2R, frames.lever)
