"""Moment capacity of the muscle set: what the model can produce at a posture.

For a body-frame direction ``e`` the largest moment along ``e`` that the muscles can
produce with ``0 <= a <= 1`` is reached by fully activating every muscle whose active
moment along ``e`` is positive (the problem is a linear programme separable by muscle):

.. math::
    M_{max}(e) = \\sum_i \\max(0, f_{max,i} f_L f_V\\, r_i \\cdot e)
                 + \\sum_i f_{max,i} f_P\\, r_i \\cdot e

where ``r_i`` is the body-frame moment per unit tension. The passive part is not
optional: it acts whatever the activations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.mechanics.model import Model
from spinestab.mechanics.motion import Motion
from spinestab.mechanics.problem import evaluate_motion


@dataclass(frozen=True)
class MomentCapacity:
    """Capacity along one direction, per frame (n,). [N·m]

    active_max : largest active moment along the direction (a = 1 where it helps).
    active_min : most negative active moment (a = 1 where it opposes).
    passive : moment of the passive forces along the direction.
    """

    active_max: np.ndarray
    active_min: np.ndarray
    passive: np.ndarray

    @property
    def max_total(self) -> np.ndarray:
        return self.active_max + self.passive

    @property
    def min_total(self) -> np.ndarray:
        return self.active_min + self.passive


def moment_capacity(model: Model, motion: Motion, direction_T) -> MomentCapacity:
    """Capacity along the body-frame unit ``direction_T`` (3,) at every frame of ``motion``.

    Lengths and lengthening velocities come from ``motion`` (a static posture: qd = 0).
    """
    e = np.asarray(direction_T, dtype=float)
    e = e / np.linalg.norm(e)
    frames = evaluate_motion(model, motion, second_derivatives=False)
    arm = frames.moment_arm_T @ e  # (n, m)
    active = frames.muscle.active_per_activation * arm
    return MomentCapacity(
        active_max=np.clip(active, 0, None).sum(axis=1),
        active_min=np.clip(active, None, 0).sum(axis=1),
        passive=(frames.muscle.passive * arm).sum(axis=1),
    )


def static_postures(q) -> Motion:
    """A Motion of static postures ``q`` (n, 3) [rad] (zero velocity and acceleration)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    n = q.shape[0]
    return Motion(time=np.arange(n, dtype=float), q=q, qd=np.zeros((n, 3)), qdd=np.zeros((n, 3)))
