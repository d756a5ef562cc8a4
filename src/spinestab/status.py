"""One status vocabulary for every solver: the outcome of one frame.

Every solver of spinestab (the box QP :func:`spinestab.optimize.qp.solve_box_qp`, the LMI
solver :func:`spinestab.optimize.lmi.solve_lmi_qp` and the static optimisations of
:mod:`spinestab.optimize.static`) reports, per frame, one :class:`Status` value in an
integer array of dtype :data:`STATUS_DTYPE`; ``status == Status.OPTIMAL`` works on such an
array, :meth:`Status.ok_mask` tells which frames can be used and :meth:`Status.counts`
counts the frames per status by name.

Each member has one meaning, stated relative to *the problem asked* of the solver: the
plain static optimisation (moment equations ``A a = b`` and the bounds ``l <= a <= u``)
or the stability-constrained one (the same plus the stability constraint). Not every
solver produces every member: the box QP gives OPTIMAL, INFEASIBLE or NOT_CONVERGED; the
LMI solver adds EQUALITY_INFEASIBLE; FEASIBLE and LOCAL come from the eigenvalue criterion
of the constrained static optimisation.

The ``ok`` rule: a frame is ok when its activations meet every constraint of the problem
asked (within the solver's tolerances), whether or not their optimality is certified:
OPTIMAL, FEASIBLE and LOCAL. INFEASIBLE, EQUALITY_INFEASIBLE and NOT_CONVERGED frames
carry a best-effort point (closest moment, largest margin, or the last iterate) that must
not be used as a solution.
"""

from __future__ import annotations

import enum

import numpy as np

__all__ = ["STATUS_DTYPE", "Status"]

#: dtype of the per-frame status arrays.
STATUS_DTYPE = np.dtype(np.int8)


class Status(enum.IntEnum):
    """Outcome of one frame of a solver; ``message`` says what it means, ``ok`` whether the
    frame's activations solve the problem asked (see the module docstring)."""

    OPTIMAL = 0
    LOCAL = 1
    INFEASIBLE = 2
    EQUALITY_INFEASIBLE = 3
    NOT_CONVERGED = 4
    FEASIBLE = 5

    @property
    def ok(self) -> bool:
        """True when the frame's activations meet every constraint of the problem asked
        (OPTIMAL, FEASIBLE, LOCAL)."""
        return self in _OK

    @property
    def message(self) -> str:
        """One line: what the status means for the frame."""
        return _MESSAGES[self]

    @classmethod
    def ok_mask(cls, status) -> np.ndarray:
        """Per-frame ``ok`` of an array of status values, a bool array of the same shape."""
        return np.isin(np.asarray(status), [int(s) for s in _OK])

    @classmethod
    def counts(cls, status) -> dict[str, int]:
        """Number of frames per status, by name, for every member (zero included)."""
        status = np.asarray(status)
        return {s.name: int(np.count_nonzero(status == s)) for s in cls}


#: The statuses whose activations meet every constraint of the problem asked.
_OK = frozenset((Status.OPTIMAL, Status.FEASIBLE, Status.LOCAL))

_MESSAGES = {
    Status.OPTIMAL: (
        "solved to optimality with a certificate (KKT conditions of the QP, duality gap of "
        "the LMI problem)"
    ),
    Status.LOCAL: (
        "stability constraint met after local refinement (SLSQP on the eigenvalue "
        "criterion); a local optimum, not certified"
    ),
    Status.INFEASIBLE: (
        "no activation within the bounds meets the constraints of the problem asked (the "
        "required moment, or with the stability constraint its margin); the activations "
        "are the best achievable (closest moment, or largest margin)"
    ),
    Status.EQUALITY_INFEASIBLE: (
        "stability-constrained problem: not even the required moment can be produced within "
        "the bounds, so the stability constraint was not tried; the activations give the "
        "closest moment"
    ),
    Status.NOT_CONVERGED: (
        "the solver stopped (iteration limit, or a failed refinement) before its tolerance "
        "or certificate was met; the activations are not a solution"
    ),
    Status.FEASIBLE: (
        "stability constraint met at the certified LMI point where the energy and "
        "eigenvalue criteria need not coincide; optimality not certified"
    ),
}
