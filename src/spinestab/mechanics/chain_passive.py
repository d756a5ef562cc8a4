r"""Nonlinear passive moment-rotation curves of the intervertebral joints (discs).

Each of the 15 level coordinates ``q_k`` (Z-X-Y Cardan angles of the five levels,
:mod:`spinestab.mechanics.chain`) has its own restoring generalised force, a polynomial
without constant term on each side of the reference pose:

.. math::
    Q_k(q) = \sum_{p=1}^{3} c^{\pm}_{k,p}\, q^p, \qquad
    c^{+} \text{ for } q \ge 0,\; c^{-} \text{ for } q < 0,

in SI units (``c_p`` in N·m/rad^p). Its potential is ``U_k(q) = -sum_p c_p q^{p+1}/(p+1)``
so that ``Q = -dU/dq``; the tangent stiffness is ``-dQ/dq`` and enters the potential
Hessian diagonally. Both sides share ``c_1`` (checked), so ``Q`` and the tangent
stiffness are continuous at ``q = 0``; the second derivative may jump there.

The bundled curves (:func:`spinestab.io.christophy.read_disc_curves`) are the nonlinear
intervertebral disc option of the AnyBody Managed Model Repository, which attributes them
to Han et al. (2010), in N·m per degree (``spinestab/data/christophy2012/README.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinestab.mechanics.model import ReadOnlyArrays, _frozen

#: Number of level coordinates (5 levels x 3 angles); equal to chain.N_CHAIN_DOF.
N_COORDINATES = 15
#: Highest power of the polynomials.
DEGREE = 3


@dataclass(frozen=True)
class PassiveCurves(ReadOnlyArrays):
    """Per-coordinate restoring polynomials (module docstring), immutable.

    Attributes
    ----------
    positive, negative : (15, 3)  coefficients ``c_1, c_2, c_3`` of ``Q(q)`` for ``q >= 0``
        and ``q < 0``. [N·m/rad^p]
    source : str  where the curves come from (for reports).
    """

    positive: np.ndarray
    negative: np.ndarray
    source: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "positive", _frozen(self.positive, (N_COORDINATES, DEGREE)))
        object.__setattr__(self, "negative", _frozen(self.negative, (N_COORDINATES, DEGREE)))
        both = np.concatenate([self.positive, self.negative])
        if not np.all(np.isfinite(both)):
            raise ValueError("passive curve coefficients must be finite")
        if not np.array_equal(self.positive[:, 0], self.negative[:, 0]):
            raise ValueError("both sides of a passive curve must share the linear coefficient")
        if np.any(self.positive[:, 0] >= 0.0):
            raise ValueError("passive curves must restore: linear coefficient < 0")

    @property
    def stiffness_at_zero(self) -> np.ndarray:
        """Tangent stiffness (15,) at the reference pose, ``-c_1``. [N·m/rad]"""
        return -self.positive[:, 0].copy()

    def _coefficients(self, q: np.ndarray) -> np.ndarray:
        """(..., 15, 3) coefficients of the side each angle lies on."""
        return np.where((q >= 0.0)[..., None], self.positive, self.negative)

    def force(self, q) -> np.ndarray:
        """Generalised restoring force ``Q(q)`` (..., 15) at angles ``q`` (..., 15). [N·m]"""
        q = np.asarray(q, dtype=float)
        c = self._coefficients(q)
        return q * (c[..., 0] + q * (c[..., 1] + q * c[..., 2]))

    def stiffness(self, q) -> np.ndarray:
        """Tangent stiffness ``-dQ/dq`` (..., 15). [N·m/rad]"""
        q = np.asarray(q, dtype=float)
        c = self._coefficients(q)
        return -(c[..., 0] + q * (2.0 * c[..., 1] + 3.0 * q * c[..., 2]))

    def stiffness_derivative(self, q) -> np.ndarray:
        """``-d^2Q/dq^2`` (..., 15), one-sided at ``q = 0`` (the ``q >= 0`` side). [N·m/rad^2]"""
        q = np.asarray(q, dtype=float)
        c = self._coefficients(q)
        return -(2.0 * c[..., 1] + 6.0 * q * c[..., 2])

    def energy(self, q) -> np.ndarray:
        """Potential ``U(q) = -int_0^q Q`` (...,) summed over the coordinates. [J]"""
        q = np.asarray(q, dtype=float)
        c = self._coefficients(q)
        u = -(q**2) * (c[..., 0] / 2.0 + q * (c[..., 1] / 3.0 + q * c[..., 2] / 4.0))
        return u.sum(axis=-1)

    def is_monotone(self, q_max: float) -> bool:
        """Whether ``Q`` decreases strictly on ``[-q_max, q_max]`` for every coordinate.

        The tangent stiffness is a quadratic on each side; it is positive on the interval
        if it is at both ends and at its vertex (when the vertex lies inside).
        """
        probe = [np.zeros(N_COORDINATES), np.full(N_COORDINATES, q_max)]
        probe.append(np.full(N_COORDINATES, -q_max))
        for c, sign in ((self.positive, 1.0), (self.negative, -1.0)):
            with np.errstate(divide="ignore", invalid="ignore"):
                vertex = np.where(c[:, 2] != 0.0, -c[:, 1] / (3.0 * c[:, 2]), 0.0)
            inside = (sign * vertex >= 0.0) & (np.abs(vertex) <= q_max)
            probe.append(np.where(inside, vertex, 0.0))
        return bool(all(np.all(self.stiffness(p) > 0.0) for p in probe))
