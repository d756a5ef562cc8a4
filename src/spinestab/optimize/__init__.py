"""Static optimisation of muscle activations."""

from spinestab.optimize.qp import BoxQPResult, solve_box_qp
from spinestab.status import Status

__all__ = ["BoxQPResult", "Status", "solve_box_qp"]
