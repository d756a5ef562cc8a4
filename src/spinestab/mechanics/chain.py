"""The immutable multi-level lumbar chain: five 3-DOF intervertebral joints.

Bodies (bottom up): 0 the pelvis and sacrum (ground, frame S), 1 L5, 2 L4, 3 L3, 4 L2,
5 L1 with the rigid torso above it. Level ``j`` (0 = L5-S1, ..., 4 = L1-L2) joins body
``j`` (below) and body ``j + 1`` (above); its centre is the origin of body ``j + 1``. Each
level has three Cardan angles in spinestab's Z-X-Y sequence (``spinestab.conventions``),
relative to the body below: ``R_{j+1} = R_j Rz(q_j0) Rx(q_j1) Ry(q_j2)``. All body frames
are parallel to S at the reference pose (all angles zero).

A fascicle is the polyline through its path points, each fixed in one body (the source's
points, see :mod:`spinestab.io.christophy`). Geometry, dynamics and loads are in
:mod:`spinestab.mechanics.chain_kinematics` and :mod:`spinestab.mechanics.chain_dynamics`.

Kinematic modes (:func:`mode_matrix`): the 15 level angles are ``q = C r`` for reduced
coordinates ``r``: ``independent`` (C = I, 15 DOF), ``rhythm`` (the source's lumbar rhythm:
every level takes a fixed share of the three trunk angles, 3 DOF) and ``l5s1`` (all levels
locked but L5-S1, 3 DOF: the single-joint limit).
"""

from __future__ import annotations

import dataclasses
import functools
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import TypeVar

import numpy as np

from spinestab.mechanics.chain_passive import PassiveCurves
from spinestab.mechanics.model import (
    Model,
    MuscleParameters,
    ReadOnlyArrays,
    _frozen,
    group_mask,
    name_index,
)

#: Intervertebral levels, bottom up.
LEVELS = ("L5-S1", "L4-L5", "L3-L4", "L2-L3", "L1-L2")
N_LEVELS = len(LEVELS)
#: The level names as prefixes of table columns and store variables (``L5_S1`` ... ``L1_L2``).
LEVEL_KEYS = tuple(name.replace("-", "_") for name in LEVELS)
#: Generalised coordinates of the chain with independent levels.
N_CHAIN_DOF = 3 * N_LEVELS
#: Moving bodies, bottom up (body index 1..5; 0 is the pelvis/sacrum, fixed).
BODIES = ("lumbar5", "lumbar4", "lumbar3", "lumbar2", "lumbar1+torso")
#: The kinematic modes of :func:`mode_matrix`.
MODES = ("independent", "rhythm", "l5s1")


@dataclass(frozen=True)
class ChainModel(ReadOnlyArrays):
    """A validated, immutable lumbar chain (SI units, frame S at the reference pose).

    Attributes
    ----------
    joint_centre_S : (5, 3)  centre of each level (L5-S1 first) at the reference pose. [m]
    mass : (5,)  mass of each moving body. [kg]
    com_S : (5, 3)  centre of mass of each moving body at the reference pose. [m]
    inertia_S : (5, 3, 3)  inertia tensor of each moving body about its centre of mass,
        S axes at the reference pose (= body axes). [kg m^2]
    names, groups : tuple of str, length m  fascicle names and anatomical groups.
    point_body : (P,) int  body of every path point (0 pelvis/sacrum ... 5 L1+torso).
    point_S : (P, 3)  path points at the reference pose. [m]
    path_start : (m + 1,) int  fascicle i owns points ``path_start[i]:path_start[i+1]``.
    f_max : (m,)  maximum isometric force. [N]
    optimal_length, passive_slack_length : (m,)  musculotendon lengths of peak active force
        and of passive onset (rigid tendon, as the single-joint model). [m]
    params : MuscleParameters  curve constants (Thelen 2003).
    passive_stiffness : (5, 3)  linear rotational stiffness of disc and ligaments of each
        level about its three Cardan coordinates (extension, lateral bending, axial). The
        passive generalised force is ``-k q``. [N·m/rad] With ``passive`` curves, their
        tangent stiffness at the reference pose (checked).
    rhythm : (5, 3)  share of each trunk angle taken by each level in the ``rhythm`` mode
        (columns sum to 1). [-]
    passive : PassiveCurves or None  nonlinear moment-rotation curves of the levels
        (:mod:`spinestab.mechanics.chain_passive`) in place of ``-k q``; None: linear.
    """

    joint_centre_S: np.ndarray
    mass: np.ndarray
    com_S: np.ndarray
    inertia_S: np.ndarray
    names: tuple[str, ...]
    groups: tuple[str, ...]
    point_body: np.ndarray
    point_S: np.ndarray
    path_start: np.ndarray
    f_max: np.ndarray
    optimal_length: np.ndarray
    passive_slack_length: np.ndarray
    params: MuscleParameters
    passive_stiffness: np.ndarray
    rhythm: np.ndarray
    passive: PassiveCurves | None = None

    def __post_init__(self) -> None:
        n = N_LEVELS
        m = len(self.names)
        set_ = object.__setattr__
        set_(self, "joint_centre_S", _frozen(self.joint_centre_S, (n, 3)))
        set_(self, "mass", _frozen(self.mass, (n,)))
        set_(self, "com_S", _frozen(self.com_S, (n, 3)))
        set_(self, "inertia_S", _frozen(self.inertia_S, (n, 3, 3)))
        set_(self, "names", tuple(self.names))
        set_(self, "groups", tuple(self.groups))
        set_(self, "point_body", _frozen(self.point_body, None, np.int64))
        p = self.point_body.shape[0]
        set_(self, "point_S", _frozen(self.point_S, (p, 3)))
        set_(self, "path_start", _frozen(self.path_start, (m + 1,), np.int64))
        for name in ("f_max", "optimal_length", "passive_slack_length"):
            set_(self, name, _frozen(getattr(self, name), (m,)))
        set_(self, "passive_stiffness", _frozen(self.passive_stiffness, (n, 3)))
        set_(self, "rhythm", _frozen(self.rhythm, (n, 3)))
        self._validate()

    def _validate(self) -> None:
        if len(self.groups) != len(self.names) or len(set(self.names)) != len(self.names):
            raise ValueError("fascicle names must be unique and match the groups")
        if self.path_start[0] != 0 or self.path_start[-1] != self.point_body.shape[0]:
            raise ValueError("path_start must run from 0 to the number of points")
        if np.any(np.diff(self.path_start) < 2):
            bad = int(np.flatnonzero(np.diff(self.path_start) < 2)[0])
            raise ValueError(f"fascicle {self.names[bad]!r} has fewer than two path points")
        if np.any((self.point_body < 0) | (self.point_body > N_LEVELS)):
            raise ValueError(f"point_body must be in 0..{N_LEVELS}")
        for name in ("mass", "f_max", "optimal_length", "passive_slack_length"):
            v = getattr(self, name)
            if not np.all(np.isfinite(v)) or np.any(v < 0.0):
                raise ValueError(f"{name} must be finite and >= 0")
        if np.any(self.optimal_length <= 0.0):
            raise ValueError("optimal_length must be > 0")
        if not np.all(np.isfinite(self.passive_stiffness)) or np.any(self.passive_stiffness < 0):
            raise ValueError("passive_stiffness must be finite and >= 0")
        if self.passive is not None and not np.allclose(
            self.passive_stiffness.reshape(-1), self.passive.stiffness_at_zero, rtol=1e-12
        ):
            raise ValueError("passive_stiffness must be the passive curves' tangent at q = 0")
        # The source's lateral-bending shares sum to 1.00015 (rounded coefficients).
        if not np.allclose(self.rhythm.sum(axis=0), 1.0, atol=1e-3):
            raise ValueError(f"rhythm shares must sum to 1 per angle, got {self.rhythm.sum(0)}")
        ends = self.point_body[self.path_start[:-1]], self.point_body[self.path_start[1:] - 1]
        spans = [
            set(self.point_body[a:b].tolist())
            for a, b in zip(self.path_start[:-1], self.path_start[1:])
        ]
        for i, span in enumerate(spans):
            if len(span) < 2:
                raise ValueError(
                    f"fascicle {self.names[i]!r} has all its points on body "
                    f"{int(ends[0][i])}: it crosses no level"
                )

    @property
    def n_muscles(self) -> int:
        return len(self.names)

    @property
    def total_mass(self) -> float:
        return float(self.mass.sum())

    @cached_property
    def path_segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Consecutive point pairs of every path, (S,) each: start point, end point and
        fascicle (computed once per model: the geometry of every frame uses them)."""
        starts, ends, owner = [], [], []
        for i, (a, b) in enumerate(zip(self.path_start[:-1], self.path_start[1:])):
            idx = np.arange(a, b)
            starts.append(idx[:-1])
            ends.append(idx[1:])
            owner.append(np.full(b - a - 1, i))
        out = tuple(np.concatenate(x) for x in (starts, ends, owner))
        for x in out:
            x.setflags(write=False)
        return out  # type: ignore[return-value]

    def muscle_index(self, name: str) -> int:
        """Row index of the fascicle called ``name``."""
        return name_index(self.names, name)

    def group_mask(self, group: str) -> np.ndarray:
        """Boolean mask (n_muscles,) of the fascicles in ``group``."""
        return group_mask(self.groups, group)

    def replace(self, **changes) -> ChainModel:
        """A copy with ``changes`` applied (re-validated)."""
        return dataclasses.replace(self, **changes)

    def crossed_levels(self) -> np.ndarray:
        """(m, 5) bool: the levels each fascicle spans (between its lowest and highest body)."""
        out = np.zeros((self.n_muscles, N_LEVELS), dtype=bool)
        for i, (a, b) in enumerate(zip(self.path_start[:-1], self.path_start[1:])):
            bodies = self.point_body[a:b]
            out[i, bodies.min() : bodies.max()] = True
        return out


_T = TypeVar("_T")


def per_model(build: Callable[[ChainModel], _T]) -> Callable[[ChainModel], _T]:
    """``build(model)`` computed once per model object and kept while the model lives.

    Models are immutable, so a value derived from one never goes stale; they hold arrays,
    so they are not hashable: the cache is keyed by identity, and an entry leaves with its
    model (a weak reference's callback).
    """
    store: dict[int, tuple[weakref.ref, _T]] = {}

    @functools.wraps(build)
    def get(model: ChainModel) -> _T:
        key = id(model)
        hit = store.get(key)
        if hit is not None and hit[0]() is model:
            return hit[1]
        value = build(model)

        def forget(_ref: weakref.ref, key: int = key) -> None:
            store.pop(key, None)

        store[key] = (weakref.ref(model, forget), value)
        return value

    return get


def mode_matrix(model: ChainModel, mode: str) -> np.ndarray:
    """``C`` (15, d) with level angles ``q = C r`` for the kinematic ``mode`` (:data:`MODES`).

    ``independent``: C = I (d = 15). ``rhythm``: ``q_{j,k} = rhythm[j, k] r_k`` (d = 3),
    ``r`` the trunk's total angles. ``l5s1``: only L5-S1 moves, ``q_0 = r`` (d = 3).
    """
    if mode == "independent":
        return np.eye(N_CHAIN_DOF)
    C = np.zeros((N_CHAIN_DOF, 3))
    if mode == "rhythm":
        for j in range(N_LEVELS):
            C[3 * j : 3 * j + 3] = np.diag(model.rhythm[j])
    elif mode == "l5s1":
        C[:3] = np.eye(3)
    else:
        raise ValueError(f"unknown kinematic mode {mode!r}; allowed: {', '.join(MODES)}")
    return C


def chain_from_single_joint(model: Model, like: ChainModel) -> ChainModel:
    """The single-joint ``model`` as a chain: the single-joint limit of the chain.

    Every muscle is a two-point path from the pelvis to the top body (L1 + torso); the
    trunk's mass, centre of mass and inertia go to the top body, the vertebrae L5-L2 get
    none; no passive joint stiffness. Joint centres and rhythm are ``like``'s. With all
    levels locked but L5-S1 (mode ``l5s1``, ``q = (q_L5S1, 0, ..., 0)``) the top body
    turns about the L5-S1 centre with ``R_ST(q_L5S1)``, so geometry, inverse dynamics and
    static optimisation are those of the single-joint model, term by term.
    """
    body = model.body
    c = np.asarray(body.com_T, dtype=float)
    # Inertia about the centre of mass from the one about L5-S1 (parallel-axis theorem).
    J_com = np.asarray(body.inertia_T) - body.mass * (c @ c * np.eye(3) - np.outer(c, c))
    mass = np.zeros(N_LEVELS)
    mass[-1] = body.mass
    com = np.array(like.joint_centre_S, dtype=float)
    com[-1] = c
    inertia = np.zeros((N_LEVELS, 3, 3))
    inertia[-1] = J_com
    mus = model.muscles
    m = mus.n
    points = np.empty((2 * m, 3))
    points[0::2], points[1::2] = mus.origin_S, mus.insertion_T
    bodies = np.tile([0, N_LEVELS], m)
    return ChainModel(
        joint_centre_S=like.joint_centre_S,
        mass=mass,
        com_S=com,
        inertia_S=inertia,
        names=mus.names,
        groups=mus.groups,
        point_body=bodies,
        point_S=points,
        path_start=np.arange(0, 2 * m + 1, 2),
        f_max=model.f_max,
        optimal_length=mus.optimal_length,
        passive_slack_length=mus.passive_slack_length,
        params=model.params,
        passive_stiffness=np.zeros((N_LEVELS, 3)),
        rhythm=like.rhythm,
    )


def straight_line_chain(model: ChainModel) -> tuple[ChainModel, np.ndarray]:
    """The chain with every path reduced to its first and last point (no via points).

    Returns the reduced model and the mask (m,) of the fascicles kept: those whose end
    points lie on different bodies (a line between two points of one body spans no level).
    Comparing its moment arms with ``model``'s measures what the via points do.
    """
    first, last = model.path_start[:-1], model.path_start[1:] - 1
    keep = model.point_body[first] != model.point_body[last]
    ends = np.stack([first[keep], last[keep]], axis=1).reshape(-1)
    k = int(keep.sum())
    reduced = model.replace(
        names=tuple(n for n, s in zip(model.names, keep) if s),
        groups=tuple(g for g, s in zip(model.groups, keep) if s),
        point_body=model.point_body[ends],
        point_S=model.point_S[ends],
        path_start=np.arange(0, 2 * k + 1, 2),
        f_max=model.f_max[keep],
        optimal_length=model.optimal_length[keep],
        passive_slack_length=model.passive_slack_length[keep],
    )
    return reduced, keep
