"""Per-frame quantities of a prescribed motion: geometry, muscle terms, required moment.

:func:`evaluate_motion` computes once, for every frame of a
:class:`~spinestab.mechanics.motion.Motion`, everything the static optimisation, the loads
and the stability analysis need, and :func:`frame_problems` turns it into the equality
constraint of the static optimisation (paper eq. 10): with muscle lengths and velocities
fixed by the desired kinematics, the muscle moment is affine in the activations,

.. math::
    \\tau_m(a) = -B^T (\\partial L/\\partial q)^T F(a) = A_{eq}\\, a + \\tau_{passive},

so ``A_eq a = b_eq`` with ``b_eq = tau_required - tau_passive`` (T components).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from spinestab.mechanics import dynamics, kinematics
from spinestab.mechanics.loads import LoadFrames, Loads, check_loaded, evaluate_loads
from spinestab.mechanics.model import Model
from spinestab.mechanics.motion import Motion
from spinestab.mechanics.muscle import MuscleState, muscle_state


@dataclass(frozen=True)
class MotionFrames:
    """Everything a motion implies, frame by frame (n frames, m muscles).

    Attributes
    ----------
    motion : the desired kinematics.
    geometry : :class:`~spinestab.mechanics.kinematics.MuscleGeometry` at the desired postures.
    velocity : (n, m)  lengthening velocity dL/dt = (dL/dq) qdot. [m/s]
    moment_arm_T : (n, m, 3)  body-frame moment per unit tension. [m]
    muscle : :class:`~spinestab.mechanics.muscle.MuscleState` at the desired lengths/velocities.
    required_moment_T : (n, 3)  muscle moment the motion needs, T components. [N·m]
    external_moment_T : (n, 3)  external moment applied, T components. [N·m]
    loads : :class:`~spinestab.mechanics.loads.LoadFrames` of the loads that are not part
        of the body (their moment is included in ``external_moment_T``), or None.
    body_motion : :class:`~spinestab.mechanics.dynamics.BodyKinematics` along the motion
        (angular velocity and acceleration, gravity in T), for the joint load and the
        gravity terms.
    """

    motion: Motion
    geometry: kinematics.MuscleGeometry
    velocity: np.ndarray
    moment_arm_T: np.ndarray
    muscle: MuscleState
    required_moment_T: np.ndarray
    external_moment_T: np.ndarray
    body_motion: dynamics.BodyKinematics
    loads: LoadFrames | None = None

    @property
    def external_force_T(self) -> np.ndarray | None:
        """Net external force on the trunk besides its weight, (n, 3) T, or None. [N]"""
        return None if self.loads is None else self.loads.force_T


def evaluate_motion(
    model: Model,
    motion: Motion,
    *,
    external_moment_T=None,
    loads: Loads | None = None,
    second_derivatives: bool = True,
) -> MotionFrames:
    """Geometry, muscle force terms and inverse dynamics along ``motion``.

    ``external_moment_T`` [N·m], T components, broadcastable to (n, 3); default none.
    ``loads``: held masses and point forces (:mod:`spinestab.mechanics.loads`); its
    trunk-frame masses must already be in ``model``'s body
    (:func:`~spinestab.mechanics.loads.loaded_model`; an error otherwise), the other loads
    are evaluated along the motion and added to the external moment.
    ``second_derivatives=False`` leaves out what only the stability analysis needs (the
    second derivatives of the lengths, the derivatives of the muscle forces);
    :func:`with_second_derivatives` adds them later.
    """
    check_loaded(model, loads, "evaluate_motion")
    n = motion.n_frames
    ext = (
        np.zeros((n, 3))
        if external_moment_T is None
        else np.broadcast_to(np.asarray(external_moment_T, dtype=float), (n, 3)).copy()
    )
    load_frames = None if loads is None else evaluate_loads(loads, motion.q, motion.time)
    if load_frames is not None:
        ext = ext + load_frames.moment_T
    body_motion, geom, velocity = motion_geometry(
        model.muscles, motion, second_derivatives=second_derivatives
    )
    state = model_muscle_state(model, geom.length, velocity, derivatives=second_derivatives)
    required = dynamics.required_muscle_moment(
        model.body, motion.q, motion.qd, motion.qdd, ext, motion=body_motion
    )
    return MotionFrames(
        motion=motion,
        geometry=geom,
        velocity=velocity,
        moment_arm_T=geom.moment_arm_T,
        muscle=state,
        required_moment_T=required,
        external_moment_T=ext,
        body_motion=body_motion,
        loads=load_frames,
    )


def motion_geometry(
    muscles, motion: Motion, *, second_derivatives: bool, geometry=None
) -> tuple[dynamics.BodyKinematics, kinematics.MuscleGeometry, np.ndarray]:
    """The trunk's :func:`~spinestab.mechanics.dynamics.body_kinematics`, the muscle
    geometry of ``muscles`` (their ``origin_S``, ``insertion_T``; ``geometry`` when the
    caller has it) and the lengthening velocities (n, m) [m/s] along ``motion``: the
    rotation evaluated once for both."""
    body_motion = dynamics.body_kinematics(motion.q, motion.qd, motion.qdd)
    geom = geometry or kinematics.muscle_geometry(
        muscles.origin_S,
        muscles.insertion_T,
        motion.q,
        second_derivatives=second_derivatives,
        rotation_ST=body_motion.rotation_ST,
    )
    return (
        body_motion,
        geom,
        lengthening_velocity(geom.moment_arm_T, body_motion.angular_velocity_T),
    )


def model_muscle_state(
    model: Model, length: np.ndarray, velocity: np.ndarray, *, derivatives: bool = True
) -> MuscleState:
    """:func:`~spinestab.mechanics.muscle.muscle_state` of ``model``'s muscles (its f_max,
    optimal and slack lengths and curve constants)."""
    return muscle_state(
        length,
        velocity,
        f_max=model.f_max,
        optimal_length=model.muscles.optimal_length,
        passive_slack_length=model.muscles.passive_slack_length,
        params=model.params,
        derivatives=derivatives,
    )


def lengthening_velocity(moment_arm_T: np.ndarray, W: np.ndarray) -> np.ndarray:
    """``dL/dt = (dL/dq) qdot = -r . W`` (n, m), ``r`` the body-frame moment arms and ``W``
    the body angular velocity (``dL/dq = -r E``, ``W = E qdot``), on component rows."""
    rows = np.swapaxes(moment_arm_T, 1, 2)  # (n, 3, m), contiguous from muscle_geometry
    # The same three products and sums as the matmul (bit for bit), without its per-frame calls.
    v = np.einsum("na,nam->nm", W, rows)
    return np.negative(v, out=v)


def _frames_slice(obj, start: int, stop: int, n: int):
    """``obj`` with every per-frame array (leading axis n) cut to frames [start, stop),
    nested records included."""
    if isinstance(obj, np.ndarray):
        return obj[start:stop] if obj.ndim and obj.shape[0] == n else obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        changes = {
            f.name: _frames_slice(getattr(obj, f.name), start, stop, n)
            for f in dataclasses.fields(obj)
            if f.metadata.get("per_frame", True)
            and (
                isinstance(getattr(obj, f.name), np.ndarray)
                or dataclasses.is_dataclass(getattr(obj, f.name))
            )
        }
        return dataclasses.replace(obj, **changes)
    return obj


def frames_slice(frames: MotionFrames, start: int, stop: int) -> MotionFrames:
    """Frames [start, stop) of ``frames`` (views, no copies): to work on a long motion in
    chunks of frames."""
    return _frames_slice(frames, start, stop, frames.motion.n_frames)


def with_force_derivatives(model: Model, frames: MotionFrames) -> MotionFrames:
    """``frames`` with the derivatives of the muscle forces in length and velocity (the
    stiffness and damping need them; the static optimisation does not), computed only when
    missing."""
    if frames.muscle.has_derivatives:
        return frames
    state = model_muscle_state(model, frames.geometry.length, frames.velocity)
    return dataclasses.replace(frames, muscle=state)


def with_second_derivatives(model: Model, frames: MotionFrames) -> MotionFrames:
    """``frames`` with the second derivatives of the muscle lengths and the derivatives of
    the muscle forces (the stability analysis needs them; the static optimisation does
    not), computed only when missing."""
    frames = with_force_derivatives(model, frames)
    if frames.geometry.hessian is not None:
        return frames
    geometry = kinematics.with_hessian(
        frames.geometry, model.muscles.origin_S, model.muscles.insertion_T, frames.motion.q
    )
    return dataclasses.replace(frames, geometry=geometry)


@dataclass(frozen=True)
class FrameProblems:
    """Equality constraints of the per-frame static optimisation.

    Attributes
    ----------
    A_eq : (n, 3, m)  body-frame moment per unit activation, ``r_i f_max f_L f_V`` [N·m];
        computed from the two arrays below each time it is asked for (contiguous, the
        layout :func:`~spinestab.optimize.qp.solve_box_qp` takes), not kept per frame.
    b_eq : (n, 3)     required moment minus the passive muscle moment. [N·m]
    passive_moment_T : (n, 3)  moment of the passive muscle forces. [N·m]
    moment_arm_T : (n, m, 3)  body-frame moment per unit tension (the frames' own). [m]
    active_per_activation : (n, m)  active force at full activation (the frames' own). [N]
    """

    b_eq: np.ndarray
    passive_moment_T: np.ndarray
    moment_arm_T: np.ndarray
    active_per_activation: np.ndarray

    @property
    def A_eq(self) -> np.ndarray:
        return self.A_eq_frames(0, self.b_eq.shape[0])

    def A_eq_frames(self, start: int, stop: int) -> np.ndarray:
        """``A_eq`` of frames [start, stop) only, (stop - start, 3, m). [N·m]"""
        rows = np.swapaxes(self.moment_arm_T[start:stop], 1, 2)  # (k, 3, m)
        return rows * self.active_per_activation[start:stop, None, :]


def frame_problems(frames: MotionFrames) -> FrameProblems:
    """Build ``A_eq a = b_eq`` for every frame from :func:`evaluate_motion` output."""
    # Component rows (n, 3, m): contiguous from muscle_geometry.
    rows = np.swapaxes(frames.moment_arm_T, 1, 2)
    passive = np.matmul(rows, frames.muscle.passive[..., None])[..., 0]
    return FrameProblems(
        b_eq=frames.required_moment_T - passive,
        passive_moment_T=passive,
        moment_arm_T=frames.moment_arm_T,
        active_per_activation=frames.muscle.active_per_activation,
    )
