"""Per-frame data of the chain's static optimisation: geometry, muscle state, equations.

Equations per kinematic mode (:func:`spinestab.mechanics.chain.mode_matrix`):

- ``independent`` (15 DOF): the three moment equations of every level in its disc frame,
  ``sum_i a_i f_i r_ij = M^req_j - sum_i P_i r_ij`` (``r_ij`` the moment per unit tension
  of fascicle i about level j, ``f_i`` its active force at a = 1, ``P_i`` its passive
  force, ``M^req_j`` the required muscle moment of
  :func:`spinestab.mechanics.chain_dynamics.level_dynamics`): 15 equations.
- ``l5s1`` (all levels locked but L5-S1): the three L5-S1 equations only; the locked
  levels carry whatever moment is left (the single-joint model's assumption).
- ``rhythm`` (3 DOF): the generalised equations of the three trunk angles, ``C^T`` of the
  15 generalised ones (``E_j^T`` of each level's moment equations): the rhythm balances
  the virtual work of the whole lumbar spine, not each level. The per-level moment the
  muscles leave is reported as the residual that the rhythm leaves to passive tissue.

Evaluation: with numba installed, geometry, muscle state, inverse dynamics and ``A_level``
are evaluated frame by frame by :mod:`spinestab.mechanics.chain_problem_kernels` (the
pose, motion state and passive generalised forces by the numpy reference), without the
(frames, fascicles, 15) moment arms and pulls, which ``geometry`` evaluates by
:func:`~spinestab.mechanics.chain_kinematics.chain_geometry`'s code when first read;
``engine="numpy"`` evaluates everything by the numpy reference. Both agree to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np

from spinestab.conventions import GRAVITY, GRAVITY_DIRECTION_S
from spinestab.errors import InputError
from spinestab.mechanics.chain import N_CHAIN_DOF, N_LEVELS, ChainModel, mode_matrix
from spinestab.mechanics.chain_dynamics import (
    LevelDynamics,
    level_dynamics,
    passive_generalised_force,
)
from spinestab.mechanics.chain_kinematics import (
    ChainGeometry,
    ChainPose,
    as_chain_frames,
    chain_geometry,
    lazy_chain_geometry,
    path_tables,
)
from spinestab.mechanics.model import _frozen
from spinestab.mechanics.muscle import MuscleState, muscle_state

_kernels: ModuleType | None
try:
    from spinestab.mechanics import chain_problem_kernels as _kernels
except ImportError:  # numba not installed: the numpy reference only
    _kernels = None

#: Engines of :func:`chain_problems`: the compiled per-frame evaluation or the numpy one.
ENGINES = ("numba", "numpy")


@dataclass(frozen=True)
class ChainProblems:
    """Everything the chain's static optimisation needs, per frame (n frames, m fascicles).

    Attributes
    ----------
    mode : str  kinematic mode.
    geometry : ChainGeometry
    velocity : (n, m)  lengthening velocity. [m/s]
    muscle : MuscleState
    dynamics : LevelDynamics
    A_level : (n, 15, m)  moment per unit activation about every level, disc frames. [N·m]
    b_level : (n, 15)  required muscle moment minus the passive muscle moment. [N·m]
    A_eq, b_eq : the equations of ``mode`` (module docstring), (n, k, m) and (n, k).
    engine : ``numba`` or ``numpy``, the evaluation that built them (:func:`chain_problems`).
    q : (n, 15)  the postures they were built at (read-only), or None. [rad]
    """

    mode: str
    geometry: ChainGeometry
    velocity: np.ndarray
    muscle: MuscleState
    dynamics: LevelDynamics
    A_level: np.ndarray
    b_level: np.ndarray
    A_eq: np.ndarray
    b_eq: np.ndarray
    engine: str = "numpy"
    q: np.ndarray | None = None


def chain_problems(
    model: ChainModel,
    q,
    qd=None,
    qdd=None,
    *,
    mode: str = "independent",
    external_moment_S=None,
    engine: str | None = None,
) -> ChainProblems:
    """Build the equations of ``mode`` at the postures ``q`` (n, 15) (velocities and
    accelerations default to zero). In the reduced modes ``q`` should lie in the mode's
    range, ``q = C r`` (:func:`spinestab.mechanics.chain.mode_matrix`).

    ``engine``: ``"numba"`` evaluates the geometry, muscle state and equations frame by
    frame with :mod:`spinestab.mechanics.chain_problem_kernels` (the dense moment arms
    and pulls of ``geometry`` are then evaluated by the reference when first read),
    ``"numpy"`` by the reference alone; None (default) the compiled one when numba is
    installed. Both give the same values to rounding.
    """
    if engine is not None and engine not in ENGINES:
        raise InputError(f"chain_problems: engine must be one of {ENGINES} or None, got {engine!r}")
    if engine == "numba" and _kernels is None:
        raise InputError("chain_problems: engine 'numba' needs numba (pip install numba)")
    q = as_chain_frames(q)
    qd = np.zeros_like(q) if qd is None else as_chain_frames(qd)
    qdd = np.zeros_like(q) if qdd is None else as_chain_frames(qdd)
    C = mode_matrix(model, mode)
    n = q.shape[0]
    if engine != "numpy" and _kernels is not None:
        dyn = _level_dynamics_compiled(model, q, qd, qdd, external_moment_S)
        pose = dyn.pose
        length, velocity, terms, A_level, passive = _kernels.frames_equations(
            pose.R,
            pose.centre_S,
            pose.axes_S,
            np.ascontiguousarray(qd),
            *path_tables(model),
            np.stack([model.f_max, model.optimal_length, model.passive_slack_length]),
            _curve_constants(model),
        )
        geom = lazy_chain_geometry(model, pose, length)
        state = MuscleState(*terms)
        engine = "numba"
    else:
        geom = chain_geometry(model, q)
        velocity = np.matmul(geom.moment_arm, qd[:, :, None])[..., 0]
        state = muscle_state(
            geom.length,
            velocity,
            f_max=model.f_max,
            optimal_length=model.optimal_length,
            passive_slack_length=model.passive_slack_length,
            params=model.params,
        )
        dyn = level_dynamics(model, q, qd, qdd, external_moment_S=external_moment_S)
        r = geom.level_moment_arm.reshape(n, model.n_muscles, N_CHAIN_DOF)
        # A_level[:, k, i] = r[:, i, k] f_i, written level-major in one pass.
        A_level = np.empty((n, N_CHAIN_DOF, model.n_muscles))
        np.multiply(np.swapaxes(r, 1, 2), state.active_per_activation[:, None, :], out=A_level)
        passive = np.matmul(state.passive[:, None, :], r)[:, 0]
        engine = "numpy"
    b_level = dyn.required_muscle.reshape(n, N_CHAIN_DOF) - passive
    if mode == "independent":
        A_eq, b_eq = A_level, b_level
    elif mode == "l5s1":
        A_eq, b_eq = A_level[:, :3], b_level[:, :3]
    else:
        # Generalised equations E_j^T (per level), then C^T, as one (3, 15) map per frame:
        # W[d, (j, a)] = sum_b C[(j, b), d] E_j[a, b].
        W = np.einsum("njab,jbd->ndja", geom.pose.E, C.reshape(N_LEVELS, 3, -1))
        W = W.reshape(n, -1, N_CHAIN_DOF)
        A_eq = np.matmul(W, A_level)
        b_eq = np.matmul(W, b_level[:, :, None])[:, :, 0]
    return ChainProblems(
        mode=mode,
        geometry=geom,
        velocity=velocity,
        muscle=state,
        dynamics=dyn,
        A_level=np.ascontiguousarray(A_level),
        b_level=b_level,
        A_eq=np.ascontiguousarray(A_eq),
        b_eq=np.ascontiguousarray(b_eq),
        engine=engine,
        q=_frozen(q),  # a read-only copy: the caller's array may change
    )


def _level_dynamics_compiled(model: ChainModel, q, qd, qdd, external_moment_S):
    """:func:`~spinestab.mechanics.chain_dynamics.level_dynamics` by the compiled kernels
    (pose, motion state and the levels' moments; the passive generalised force by the
    reference)."""
    assert _kernels is not None
    n = q.shape[0]
    c0 = np.ascontiguousarray(model.joint_centre_S)
    R, centre, axes, E, motion = _kernels.pose_and_motion(
        np.ascontiguousarray(q),
        np.ascontiguousarray(qd),
        np.ascontiguousarray(qdd),
        c0,
        np.ascontiguousarray(model.com_S - c0),
    )
    pose = ChainPose(R=R, centre_S=centre, axes_S=axes, E=E)
    ext = np.zeros((n, 3)) if external_moment_S is None else external_moment_S
    ext = np.ascontiguousarray(np.broadcast_to(np.asarray(ext, dtype=float), (n, 3)))
    out = _kernels.level_dynamics_frames(
        R,
        centre,
        E,
        *motion,
        np.ascontiguousarray(passive_generalised_force(model, q)),
        ext,
        model.mass,
        np.ascontiguousarray(model.inertia_S),
        GRAVITY * GRAVITY_DIRECTION_S,
    )
    return LevelDynamics(
        pose=pose,
        inertial=out[0],
        gravity=out[1],
        passive=out[2],
        external=out[3],
        required_muscle=out[4],
        inertial_force_S=out[5],
        weight_S=out[6],
    )


def _curve_constants(model: ChainModel) -> np.ndarray:
    """The Thelen constants in the order of the compiled kernel."""
    p = model.params
    return np.array(
        [p.active_shape, p.passive_shape, p.passive_strain, p.max_velocity, p.af, p.flen]
    )


def level_tension_sums(problems: ChainProblems, force) -> tuple[np.ndarray, np.ndarray]:
    """The moment ``sum_i F_i r_ij`` and the force ``sum_i F_i p_ij`` (n, 5, 3) of the
    tensions ``force`` (n, m) on the bodies above every level, disc frames (level moment
    arms ``r`` and pulls ``p`` of ``problems.geometry``), by the engine that built
    ``problems``. [N·m], [N]"""
    force = np.ascontiguousarray(force, dtype=float)
    geom = problems.geometry
    if problems.engine == "numba" and _kernels is not None:
        local, bounds, seg_lo, seg_hi, _, *levels = path_tables(geom.model)
        pose = geom.pose
        return _kernels.level_sums(
            pose.R, pose.centre_S, local, bounds, seg_lo, seg_hi, *levels, force
        )
    moment = np.einsum("nm,nmjk->njk", force, geom.level_moment_arm)
    return moment, np.einsum("nm,nmjk->njk", force, geom.level_pull)
